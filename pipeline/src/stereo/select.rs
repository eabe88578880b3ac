//! Winner-take-all: packed costs, the uniqueness test, the sub-pixel parabola, the
//! left-right check, the border rule and the left edge's occlusion rule.

use super::*;

/// Winner-take-all with uniqueness, sub-pixel parabola and left-right check for one row:
/// [`select_pixel`] for each pixel, then [`check_row`]. `total` holds the row's packed
/// aggregated costs ([`pack_cost`]), `pixel_min` each pixel's minimum of them (over all D;
/// near the left edge, where only the first x + 1 disparities are in view, it is found
/// again here). `right` and `nearest` are the row's scratch for [`check_row`].
pub(super) fn select_row(
    p: &SweepParams,
    d: impl DisparityCount,
    total: &[u16],
    (pixel_min, neighbour_mask): (&[u16], &[u16]),
    (right, nearest): (&mut [i32], &mut [i32]),
    out: &mut [f32],
) {
    let d = d.get();
    right.fill(i32::MAX);
    for (x, o) in out.iter_mut().enumerate() {
        let s = &total[x * d..(x + 1) * d];
        *o = select_pixel(p, d, x, s, pixel_min[x], neighbour_mask, right);
    }
    check_row(p, right, nearest, out);
}

/// Winner-take-all of pixel `x` from its packed aggregated costs `s`: the sub-pixel
/// disparity, or [`INVALID_DISPARITY`] when the uniqueness test fails. Also enters the
/// winner into `right`, the right image's best match per pixel (packed as
/// `cost << DISPARITY_BITS | d`), for [`check_row`]: the right image's disparity comes from
/// the left winners (as OpenCV's SGBM does): the right pixel x − d keeps the cheapest left
/// pixel that chose it. That is O(W) per row instead of a second O(W·D) search.
#[inline(always)]
pub(super) fn select_pixel(
    p: &SweepParams,
    d: usize,
    x: usize,
    s: &[u16],
    pixel_min: u16,
    neighbour_mask: &[u16],
    right: &mut [i32],
) -> f32 {
    let reach = d.min(x + 1);
    let m = if reach == d {
        pixel_min
    } else {
        masked_min(s, NO_DISPARITY, reach)
    };
    // The packed minimum gives the cost and the disparity's index within its chunk of 64;
    // the first chunk that holds it is the disparity (the first among equal costs).
    let within = usize::from(m) & (WTA_CHUNK - 1);
    let bd = (within..reach)
        .step_by(WTA_CHUNK)
        .find(|&k| s[k] == m)
        .unwrap_or(within);
    let best = i32::from(m >> WTA_INDEX_BITS);
    let xr = x - bd.min(x);
    right[xr] = right[xr].min((best << DISPARITY_BITS) | bd as i32);
    let cost_of = |v: u16| f32::from(v >> WTA_INDEX_BITS);
    let mut disp = bd as f32;
    if bd > 0 && bd + 1 < reach {
        let (a, b, c) = (cost_of(s[bd - 1]), cost_of(s[bd]), cost_of(s[bd + 1]));
        let denom = a - 2.0 * b + c;
        if denom > 0.0 {
            disp += (a - c) / (2.0 * denom);
        }
    }
    // Second best away from the winner's neighbours; a winner whose cost saturated the
    // packed cost has no meaningful margin.
    let second = if reach == d {
        // Each cost or'ed with the mask's lane: all ones on the winner's neighbours, which
        // then never win (a shifted constant row: cheaper than masking by index).
        let mask = &neighbour_mask[d - bd..2 * d - bd];
        s.iter()
            .zip(mask)
            .fold(u16::MAX, |m, (&c, &k)| m.min(c | k))
    } else {
        masked_min(s, bd, reach)
    };
    let second = i32::from(second >> WTA_INDEX_BITS);
    let u = i32::from(p.uniqueness);
    if best >= i32::from(WTA_MAX_COST) || second * 100 <= best * (100 + u) {
        INVALID_DISPARITY
    } else {
        disp
    }
}

/// The left-right check, the border rule and the left edge's occlusion rule over a row of
/// [`select_pixel`] results.
///
/// The occlusion rule: at column x only disparities up to x − [`CENSUS_HALF_W`] are searched
/// (the right image ends there), so near the left edge a surface nearer than that (a box at
/// the edge of the view) cannot be matched; its pixels then pair with right pixels that
/// show the floor behind it, which the box hides from the left camera, and both sides of
/// the left-right check agree on the wrong match. Such a right pixel is also chosen by a
/// pixel of the box where it can be matched, with the box's disparity. A winner is dropped
/// when its right pixel is chosen by another left pixel with a disparity larger than the
/// winner's column could search (and than the winner's, beyond the left-right tolerance):
/// the right pixel shows that nearer surface, so the winner is that surface matched too far.
/// Only winners left of D − 1 + [`CENSUS_HALF_W`] can meet it, and only right pixels there
/// and left pixels up to D further are looked at. Applied everywhere (to
/// the nearest of any two winners sharing a right pixel) it removed more good matches at
/// depth edges than bad ones: the motorcycle's bad-2 rose from 16.4 % to 17.7 %.
#[inline(always)]
pub(super) fn check_row(p: &SweepParams, right: &[i32], nearest: &mut [i32], out: &mut [f32]) {
    let width = out.len();
    // Columns that could not search the whole range, and the largest winning disparity that
    // chose each right pixel there (from left pixels at most D further).
    let band = full_range_column(p.d, width);
    nearest[..band].fill(-1);
    for (x, &o) in out.iter().enumerate().take((band + p.d).min(width)) {
        if o != INVALID_DISPARITY {
            let d = o.round() as usize;
            let xr = x - d.min(x);
            if xr < band {
                nearest[xr] = nearest[xr].max(d as i32);
            }
        }
    }
    for (x, o) in out.iter_mut().enumerate() {
        let disp = *o;
        if disp == INVALID_DISPARITY {
            continue;
        }
        // Both census windows must lie inside their images: a window clamped at the border
        // compares repeated pixels, and its matches are guesses (seen: floor 2 m away
        // matched against the right image's first columns, off by pixels, became a
        // 0.25 m tall obstacle).
        let xr = x as isize - disp.round() as isize;
        let inside =
            |x: isize| x >= CENSUS_HALF_W as isize && x + (CENSUS_HALF_W as isize) < width as isize;
        let consistent = inside(x as isize) && inside(xr) && {
            let r = right[xr as usize];
            r != i32::MAX
                && ((r & DISPARITY_MASK) as f32 - disp).abs() <= p.lr_max_diff + 0.5
                && (x >= band || {
                    let n = nearest[xr as usize];
                    n <= x as i32 - CENSUS_HALF_W as i32 || n as f32 - disp <= p.lr_max_diff + 0.5
                })
        };
        if !consistent {
            *o = INVALID_DISPARITY;
        }
    }
}

/// Lanes of the per-pixel searches: fixed-size chunks that the compiler keeps in vector
/// registers (every full disparity range is a multiple of 16).
pub(super) const LANES: usize = 16;

/// Disparities per chunk of packed costs: the index within a chunk takes the low 6 bits.
pub(super) const WTA_CHUNK: usize = 64;
pub(super) const WTA_INDEX_BITS: u32 = 6;
/// Largest aggregated cost a packed cost holds (the 10 bits above the index): three or
/// four paths never exceed it (4 × 255); with five or eight, costs above it saturate, and a
/// pixel whose best cost does is left without disparity.
pub(super) const WTA_MAX_COST: u16 = (1 << (16 - WTA_INDEX_BITS)) - 1;
/// A disparity no pixel has: `masked_min` with it skips nothing but the out-of-view ones.
pub(super) const NO_DISPARITY: usize = 1 << 15;

/// An aggregated cost packed with its disparity's index within its chunk of 64,
/// `min(cost, 1023) << 6 | d & 63`: one unsigned minimum over packed costs finds the
/// cheapest disparity's cost and index, the first among equal costs in a chunk.
#[inline(always)]
pub(super) fn pack_cost(sum: i16, chunk_index: u16) -> u16 {
    ((sum as u16).min(WTA_MAX_COST) << WTA_INDEX_BITS) | chunk_index
}

/// Minimum of a pixel's packed costs `s` (D of them, a multiple of 16) among the first
/// `reach` (the disparities in view near the left edge) away from disparity `skip` and
/// its neighbours (`u16::MAX` when nothing is left).
#[inline(always)]
pub(super) fn masked_min(s: &[u16], skip: usize, reach: usize) -> u16 {
    // Disparities skip − 1 ..= skip + 1 are left out: `k − lo ≤ span` (wrapping) marks
    // them; an all-ones mask turns a cost into u16::MAX, which never wins.
    let (lo, span) = if skip == NO_DISPARITY {
        (u16::MAX, 0)
    } else {
        let lo = skip.saturating_sub(1);
        (lo as u16, (skip + 1 - lo) as u16)
    };
    let reach = (reach & 0xffff) as u16;
    let mut m = [u16::MAX; LANES];
    // Each lane's disparity, advanced by a whole vector per chunk.
    let mut k: [u16; LANES] = std::array::from_fn(|j| j as u16);
    for lanes in s.chunks_exact(LANES) {
        for j in 0..LANES {
            let out = u16::from(k[j].wrapping_sub(lo) <= span) | u16::from(k[j] >= reach);
            m[j] = m[j].min(lanes[j] | out.wrapping_neg());
            k[j] += LANES as u16;
        }
    }
    m.iter().copied().fold(u16::MAX, u16::min)
}
