//! SGM path aggregation: the one-pass strips (three and five paths), the two-pass sweeps
//! (four and eight), the per-row path steps and sums, and their SSE kernels (`sse_paths`).

use super::*;

/// One strip of the one-pass schemes (see `aggregate_downward_and_select`): rows `y0` ..
/// `y0 + out.len() / W` into `out`, after the warm-up rows above.
pub(super) fn downward_strip(
    p: &SweepParams,
    d: impl DisparityCount,
    st: &mut SweepState,
    (cl, cr): (&[u64], &[u64]),
    y0: usize,
    out: &mut [f32],
) {
    let w = p.width;
    let y1 = y0 + out.len() / w;
    let start = y0.saturating_sub(STRIP_WARM_UP_ROWS);
    let mut cost = std::mem::take(&mut st.cost);
    for y in start..y1 {
        let row = y * w..(y + 1) * w;
        p.kernel
            .costs_of_row(&cl[row.clone()], &cr[row], d, &mut cost);
        if y < y0 {
            downward_row::<false>(p, d, st, &cost, y == start);
        } else {
            horizontal_rows(p, d, st, &cost);
            downward_row::<true>(p, d, st, &cost, y == start);
            let out = &mut out[(y - y0) * w..(y - y0 + 1) * w];
            select_row(
                p,
                d,
                &st.total,
                (&st.best, &st.neighbour_mask),
                (&mut st.right, &mut st.nearest),
                out,
            );
        }
    }
    st.cost = cost;
}

/// Rows of a strip of the one-pass schemes (see `aggregate_downward_and_select`).
pub(super) const STRIP_ROWS: usize = 256;
/// Rows above a strip that its downward paths run through first: far enough that a
/// path's start (zeros) is forgotten almost everywhere (OpenCV overlaps its stripes by a
/// tenth of a stripe and the window).
pub(super) const STRIP_WARM_UP_ROWS: usize = 32;

/// The other sweep's stored sums and the output row, when a row is selected.
pub(super) type SelectTarget<'a> = Option<(&'a [i16], &'a mut [f32])>;

/// What a sweep does with a finished row's path sums.
pub(super) enum RowSink<'a> {
    /// Store them for the other sweep.
    Store(&'a mut [i16]),
    /// Add the other sweep's stored sums and select the row's disparities.
    Select {
        other: &'a [i16],
        out: &'a mut [f32],
    },
}

/// One lane of a path step: `C + min(L(d), L(d±1) + P1, cap) − min L` from the previous
/// path costs `[L(d − 1), L(d), L(d + 1)]`, with `cap = min L + P2` (bounds in [`path_step`]).
#[inline(always)]
pub(super) fn path_cost(cost: u8, [lo, here, hi]: [u8; 3], p1: u8, cap: u8, prev_min: u8) -> u8 {
    cost + (here.min(lo.min(hi).saturating_add(p1)).min(cap) - prev_min)
}

/// One SGM path step over exactly `out.len()` disparities:
/// `out(d) = C(d) + min(prev(d), prev(d±1) + P1, min prev + P2) − min prev`, folded into the
/// pixel's sum `acc` (set when `START`, else added). `prev` is padded: `prev[0]` and
/// `prev[D + 1]` hold [`PATH_SENTINEL`], disparity `d` sits at `prev[d + 1]`, so the loop has
/// no edge cases and vectorises without a remainder. Returns `min_d out(d)`.
#[inline(always)]
pub(super) fn path_step<const START: bool>(
    cost: &[u8],
    prev: &[u8],
    prev_min: u8,
    p1: u8,
    p2: u8,
    out: &mut [u8],
    acc: &mut [i16],
) -> u8 {
    // Index loops over slices cut to one length: the bounds checks vanish and the loop
    // vectorises (a six-way `zip` chain does not).
    let n = out.len();
    let (cost, acc) = (&cost[..n], &mut acc[..n]);
    let (lo, here, hi) = (&prev[..n], &prev[1..n + 1], &prev[2..n + 2]);
    // No overflow: prev_min ≤ 64 (the cheapest disparity of a path costs at most its
    // matching cost), so cap ≤ 64 + P2 ≤ 255; every term of the minimum is ≥ prev_min, so
    // the difference is in 0..=P2 and v ≤ 64 + P2 ≤ 255. Only the padding (255) + P1 can
    // exceed a lane, hence the saturating add.
    let cap = prev_min + p2;
    let mut m = u8::MAX;
    for i in 0..n {
        let v = path_cost(cost[i], [lo[i], here[i], hi[i]], p1, cap, prev_min);
        out[i] = v;
        m = m.min(v);
        acc[i] = if START {
            i16::from(v)
        } else {
            acc[i] + i16::from(v)
        };
    }
    m
}

/// The horizontal and the vertical path step of one pixel in one pass (see [`path_step`]):
/// `acc(d) = Lh(d) + Lv(d)`, plus `other(d)` when `ADD_OTHER`. A path starts with a zero
/// `prev` and `prev_min = 0`, which makes the step return the matching cost. Returns the
/// minima of the two new path-cost vectors.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(super) fn path_pair_step<const ADD_OTHER: bool>(
    cost: &[u8],
    p1: u8,
    p2: u8,
    (h_prev, h_min, h_out): (&[u8], u8, &mut [u8]),
    (v_prev, v_min, v_out): (&[u8], u8, &mut [u8]),
    other: &[i16],
    acc: &mut [i16],
) -> (u8, u8) {
    let n = acc.len();
    let cost = &cost[..n];
    let (h_out, v_out) = (&mut h_out[..n], &mut v_out[..n]);
    let (h_lo, h_here, h_hi) = (&h_prev[..n], &h_prev[1..n + 1], &h_prev[2..n + 2]);
    let (v_lo, v_here, v_hi) = (&v_prev[..n], &v_prev[1..n + 1], &v_prev[2..n + 2]);
    let other = if ADD_OTHER { &other[..n] } else { &[][..] };
    // Bounds as in `path_step`: no lane overflows.
    let (h_cap, v_cap) = (h_min + p2, v_min + p2);
    let (mut hm, mut vm) = (u8::MAX, u8::MAX);
    for i in 0..n {
        let h = path_cost(cost[i], [h_lo[i], h_here[i], h_hi[i]], p1, h_cap, h_min);
        let v = path_cost(cost[i], [v_lo[i], v_here[i], v_hi[i]], p1, v_cap, v_min);
        h_out[i] = h;
        v_out[i] = v;
        hm = hm.min(h);
        vm = vm.min(v);
        let sum = i16::from(h) + i16::from(v);
        acc[i] = if ADD_OTHER { sum + other[i] } else { sum };
    }
    (hm, vm)
}

/// Runs one row of a sweep: the horizontal path along the row (left to right for the
/// forward sweep, right to left for the backward one), the vertical path from the previous
/// row, and with 8 paths the two diagonals from the previous row.
pub(super) fn sweep_row(
    p: &SweepParams,
    st: &mut SweepState,
    cost: &[u8],
    first_row: bool,
    reverse: bool,
    sink: RowSink<'_>,
) {
    let (w, d) = (p.width, p.d);
    let dp = d + 2;
    let n_vertical = if p.diagonals { 3 } else { 1 };
    let mut horiz_min = 0u8;
    let (dest, select): (&mut [i16], SelectTarget<'_>) = match sink {
        RowSink::Store(out) => (out, None),
        RowSink::Select { other, out } => (&mut st.sums[..], Some((other, out))),
    };
    for i in 0..w {
        let x = if reverse { w - 1 - i } else { i };
        let c = &cost[x * d..(x + 1) * d];
        let acc = &mut dest[x * d..(x + 1) * d];
        // Horizontal path from the previous pixel of the row and vertical path from the
        // row above, in one pass; a path starts from the zero vector.
        let (h_prev, h_min) = if i == 0 {
            (&st.zero[..], 0)
        } else {
            (&st.horiz[..], horiz_min)
        };
        let (v_prev, v_min) = if first_row {
            (&st.zero[..], 0)
        } else {
            (&st.prev[0][x * dp..(x + 1) * dp], st.prev_min[0][x])
        };
        let h_out = &mut st.horiz_next[1..d + 1];
        let v_out = &mut st.cur[0][x * dp + 1..x * dp + 1 + d];
        let (hm, vm) = match &select {
            Some((other, _)) => path_pair_step::<true>(
                c,
                p.p1,
                p.p2,
                (h_prev, h_min, h_out),
                (v_prev, v_min, v_out),
                &other[x * d..(x + 1) * d],
                acc,
            ),
            None => path_pair_step::<false>(
                c,
                p.p1,
                p.p2,
                (h_prev, h_min, h_out),
                (v_prev, v_min, v_out),
                &[],
                acc,
            ),
        };
        horiz_min = hm;
        st.cur_min[0][x] = vm;
        std::mem::swap(&mut st.horiz, &mut st.horiz_next);
        // Diagonals with 8 paths (k = 1: from x−1, k = 2: from x+1).
        for k in 1..n_vertical {
            let src = match k {
                1 => x.checked_sub(1),
                _ => (x + 1 < w).then_some(x + 1),
            };
            let out = &mut st.cur[k][x * dp + 1..x * dp + 1 + d];
            st.cur_min[k][x] = match (first_row, src) {
                (false, Some(sx)) => {
                    let prev = &st.prev[k][sx * dp..(sx + 1) * dp];
                    path_step::<false>(c, prev, st.prev_min[k][sx], p.p1, p.p2, out, acc)
                }
                _ => path_step::<false>(c, &st.zero, 0, p.p1, p.p2, out, acc),
            };
        }
    }
    for k in 0..n_vertical {
        std::mem::swap(&mut st.prev[k], &mut st.cur[k]);
        std::mem::swap(&mut st.prev_min[k], &mut st.cur_min[k]);
    }
    if let Some((_, out)) = select {
        // Pack the sums for the winner-take-all, each pixel's minimum on the way.
        for (x, best) in st.best.iter_mut().enumerate() {
            let cells = x * d..(x + 1) * d;
            let (sums, total) = (&st.sums[cells.clone()], &mut st.total[cells]);
            let mut m = u16::MAX;
            for ((t, &sum), &k) in total.iter_mut().zip(sums).zip(&st.chunk_index) {
                *t = pack_cost(sum, k);
                m = m.min(*t);
            }
            *best = m;
        }
        select_row(
            p,
            Runtime(p.d),
            &st.total,
            (&st.best, &st.neighbour_mask),
            (&mut st.right, &mut st.nearest),
            out,
        );
    }
}

/// The vertical path of one row (from the previous row's, a path starting from zeros on
/// the first row), written to `out` (W × D) as well as kept for the next row.
pub(super) fn vertical_row(
    p: &SweepParams,
    st: &mut SweepState,
    cost: &[u8],
    first_row: bool,
    out: &mut [u8],
) {
    let (w, d) = (p.width, p.d);
    let dp = d + 2;
    for x in 0..w {
        let (v_prev, v_min) = if first_row {
            (&st.zero[..], 0)
        } else {
            (&st.prev[0][x * dp..(x + 1) * dp], st.prev_min[0][x])
        };
        let v_out = &mut st.cur[0][x * dp + 1..x * dp + 1 + d];
        st.cur_min[0][x] = path_step_copy(
            &cost[x * d..(x + 1) * d],
            v_prev,
            v_min,
            p.p1,
            p.p2,
            v_out,
            &mut out[x * d..(x + 1) * d],
        );
    }
    std::mem::swap(&mut st.prev[0], &mut st.cur[0]);
    std::mem::swap(&mut st.prev_min[0], &mut st.cur_min[0]);
}

/// Both horizontal paths of one row, into `st.left_to_right` and `st.right_to_left`. The
/// two run in one loop, one pixel of each per step: each path depends on its previous
/// pixel's result, and two independent chains keep the core busy while each waits for the
/// last.
pub(super) fn horizontal_rows(
    p: &SweepParams,
    d: impl DisparityCount,
    st: &mut SweepState,
    cost: &[u8],
) {
    #[cfg(all(
        target_arch = "x86_64",
        target_feature = "ssse3",
        target_feature = "sse4.1"
    ))]
    if d.get() <= sse_paths::MAX_DISPARITIES {
        let (l, r) = (&mut st.left_to_right, &mut st.right_to_left);
        return sse_paths::horizontal_rows(p, d, cost, l, r);
    }
    horizontal_rows_portable(p, d, st, cost);
}

/// [`horizontal_rows`] in portable code: each step reads its previous pixel's path costs
/// at byte offsets −1, 0, +1 from memory.
pub(super) fn horizontal_rows_portable(
    p: &SweepParams,
    d: impl DisparityCount,
    st: &mut SweepState,
    cost: &[u8],
) {
    let (w, d) = (p.width, d.get());
    let (mut a_min, mut b_min) = (0u8, 0u8);
    for i in 0..w {
        let (xa, xb) = (i, w - 1 - i);
        let (a_prev, b_prev) = if i == 0 {
            (&st.zero[..], &st.zero[..])
        } else {
            (&st.horiz[..], &st.horiz_back[..])
        };
        a_min = path_step_copy(
            &cost[xa * d..(xa + 1) * d],
            a_prev,
            a_min,
            p.p1,
            p.p2,
            &mut st.horiz_next[1..d + 1],
            &mut st.left_to_right[xa * d..(xa + 1) * d],
        );
        b_min = path_step_copy(
            &cost[xb * d..(xb + 1) * d],
            b_prev,
            b_min,
            p.p1,
            p.p2,
            &mut st.horiz_back_next[1..d + 1],
            &mut st.right_to_left[xb * d..(xb + 1) * d],
        );
        std::mem::swap(&mut st.horiz, &mut st.horiz_next);
        std::mem::swap(&mut st.horiz_back, &mut st.horiz_back_next);
    }
}

/// The horizontal paths with SSSE3/SSE4.1 (part of the x86-64-v2 baseline the workspace
/// builds for): a pixel's path costs stay in registers for the next pixel, and the
/// neighbours `L(d ± 1)` are byte shifts across registers (`palignr`). The portable code
/// reads them from memory at offsets −1 and +1 right after storing them, which the CPU
/// cannot forward from the store: every step of the chain waited for it.
#[cfg(all(
    target_arch = "x86_64",
    target_feature = "ssse3",
    target_feature = "sse4.1"
))]
#[allow(unsafe_code)]
mod sse_paths {
    use super::{DisparityCount, SweepParams, SweepState};
    use core::arch::x86_64::{
        __m128i, _mm_add_epi8, _mm_add_epi16, _mm_adds_epu8, _mm_alignr_epi8, _mm_and_si128,
        _mm_cvtsi128_si32, _mm_maddubs_epi16, _mm_min_epu8, _mm_min_epu16, _mm_minpos_epu16,
        _mm_or_si128, _mm_set1_epi8, _mm_set1_epi16, _mm_setzero_si128, _mm_slli_epi16,
        _mm_srli_epi16, _mm_sub_epi8, _mm_unpackhi_epi8, _mm_unpacklo_epi8,
    };

    /// Bytes per register.
    const LANES: usize = 16;
    /// Registers per path-cost vector at most.
    const MAX_VECTORS: usize = 8;
    /// Largest disparity range this code takes (larger ones run the portable code).
    pub(super) const MAX_DISPARITIES: usize = LANES * MAX_VECTORS;

    #[inline]
    #[target_feature(enable = "sse2,ssse3,sse4.1")]
    fn load(s: &[u8]) -> __m128i {
        bytemuck::pod_read_unaligned(&s[..LANES])
    }

    #[inline]
    #[target_feature(enable = "sse2,ssse3,sse4.1")]
    fn store(s: &mut [u8], v: __m128i) {
        s[..LANES].copy_from_slice(bytemuck::bytes_of(&v));
    }

    /// The smallest of 16 bytes.
    #[inline]
    #[target_feature(enable = "sse2,ssse3,sse4.1")]
    fn min_byte(v: __m128i) -> u8 {
        // Pairs of bytes to one 16-bit lane each, then the SSE4.1 minimum of eight lanes.
        let pairs = _mm_and_si128(
            _mm_min_epu8(v, _mm_srli_epi16::<8>(v)),
            _mm_set1_epi16(0xff),
        );
        (_mm_cvtsi128_si32(_mm_minpos_epu16(pairs)) & 0xff) as u8
    }

    /// 16 lanes of `super::path_cost`: `C + min(L(d), L(d±1) + P1, cap) − min L` from the
    /// previous path costs `[L(d − 1), L(d), L(d + 1)]`.
    #[inline]
    #[target_feature(enable = "sse2,ssse3,sse4.1")]
    fn path_cost(
        cost: __m128i,
        [lo, here, hi]: [__m128i; 3],
        p1: __m128i,
        cap: __m128i,
        prev_min: __m128i,
    ) -> __m128i {
        let jump = _mm_adds_epu8(_mm_min_epu8(lo, hi), p1);
        let best = _mm_min_epu8(_mm_min_epu8(here, jump), cap);
        _mm_add_epi8(cost, _mm_sub_epi8(best, prev_min))
    }

    /// One path's state: its last pixel's path costs (`n` registers) and their minimum.
    struct Path {
        costs: [__m128i; MAX_VECTORS],
        min: u8,
    }

    impl Path {
        #[inline]
        #[target_feature(enable = "sse2,ssse3,sse4.1")]
        fn start() -> Self {
            // A path starts from zeros (its first step returns the matching cost).
            Self {
                costs: [_mm_setzero_si128(); MAX_VECTORS],
                min: 0,
            }
        }

        /// One step (as `path_cost`, lane by lane) onto the pixel with matching costs
        /// `cost`, written to `out`.
        #[inline]
        #[target_feature(enable = "sse2,ssse3,sse4.1")]
        fn step(&mut self, n: usize, cost: &[u8], p1: u8, p2: u8, out: &mut [u8]) {
            let sentinel = _mm_set1_epi8(-1);
            let p1 = _mm_set1_epi8(p1 as i8);
            let prev_min = _mm_set1_epi8(self.min as i8);
            // No lane overflows (see `path_step`).
            let cap = _mm_set1_epi8(self.min.wrapping_add(p2) as i8);
            let prev = self.costs;
            let mut mins = sentinel;
            for k in 0..n {
                let here = prev[k];
                let below = if k == 0 { sentinel } else { prev[k - 1] };
                let above = if k + 1 == n { sentinel } else { prev[k + 1] };
                // L(d − 1) and L(d + 1): the byte shifts across the registers.
                let lo = _mm_alignr_epi8::<15>(here, below);
                let hi = _mm_alignr_epi8::<1>(above, here);
                let c = load(&cost[k * LANES..]);
                let v = path_cost(c, [lo, here, hi], p1, cap, prev_min);
                store(&mut out[k * LANES..], v);
                self.costs[k] = v;
                mins = _mm_min_epu8(mins, v);
            }
            self.min = min_byte(mins);
        }
    }

    #[inline]
    #[target_feature(enable = "sse2,ssse3,sse4.1")]
    fn load_u16(s: &[u16]) -> __m128i {
        bytemuck::pod_read_unaligned(bytemuck::cast_slice(&s[..LANES / 2]))
    }

    #[inline]
    #[target_feature(enable = "sse2,ssse3,sse4.1")]
    fn store_u16(s: &mut [u16], v: __m128i) {
        bytemuck::cast_slice_mut(&mut s[..LANES / 2]).copy_from_slice(bytemuck::bytes_of(&v));
    }

    /// The vertical path of one row of the three-path scheme and, with `SUM`, its sum with
    /// both horizontal paths, packed for the winner-take-all (see `super::downward_row`).
    #[inline(always)]
    pub(super) fn downward_row<const SUM: bool>(
        p: &SweepParams,
        d: impl DisparityCount,
        st: &mut SweepState,
        cost: &[u8],
        first_row: bool,
    ) {
        // SAFETY: as in `horizontal_rows`.
        unsafe { downward_row_sse::<SUM>(p, d, st, cost, first_row) }
    }

    #[inline]
    #[target_feature(enable = "sse2,ssse3,sse4.1")]
    fn downward_row_sse<const SUM: bool>(
        p: &SweepParams,
        d: impl DisparityCount,
        st: &mut SweepState,
        cost: &[u8],
        first_row: bool,
    ) {
        let (w, d) = (p.width, d.get());
        let (dp, n) = (d + 2, d / LANES);
        let (p1, ones, zero) = (
            _mm_set1_epi8(p.p1 as i8),
            _mm_set1_epi8(1),
            _mm_setzero_si128(),
        );
        let (prev, prev_mins) = (&st.prev[0], &st.prev_min[0]);
        let (cur, cur_mins) = (&mut st.cur[0], &mut st.cur_min[0]);
        let chunk_index = &st.chunk_index[..d];
        for x in 0..w {
            let (pv, m) = if first_row {
                (&st.zero[..], 0)
            } else {
                (&prev[x * dp..(x + 1) * dp], prev_mins[x])
            };
            let prev_min = _mm_set1_epi8(m as i8);
            // No lane overflows (see `path_step`).
            let cap = _mm_set1_epi8(m.wrapping_add(p.p2) as i8);
            let cells = x * d..(x + 1) * d;
            let c = &cost[cells.clone()];
            let out = &mut cur[x * dp + 1..x * dp + 1 + d];
            let (ha, hb) = (
                &st.left_to_right[cells.clone()],
                &st.right_to_left[cells.clone()],
            );
            let total = &mut st.total[cells];
            let mut mins = _mm_set1_epi8(-1);
            let mut sum_mins = _mm_set1_epi16(-1);
            for k in 0..n {
                let o = k * LANES;
                let neighbours = [load(&pv[o..]), load(&pv[o + 1..]), load(&pv[o + 2..])];
                let v = path_cost(load(&c[o..]), neighbours, p1, cap, prev_min);
                store(&mut out[o..], v);
                mins = _mm_min_epu8(mins, v);
                if SUM {
                    // The three paths' sum in 16-bit lanes: the horizontal pair by a
                    // multiply-add of interleaved bytes with ones, plus the vertical one.
                    // Each path is ≤ 255, so the sum (≤ 765) needs no clamp to
                    // `WTA_MAX_COST` (1023) before `pack_cost`'s shift.
                    let (a, b) = (load(&ha[o..]), load(&hb[o..]));
                    let sum_lo = _mm_add_epi16(
                        _mm_maddubs_epi16(_mm_unpacklo_epi8(a, b), ones),
                        _mm_unpacklo_epi8(v, zero),
                    );
                    let sum_hi = _mm_add_epi16(
                        _mm_maddubs_epi16(_mm_unpackhi_epi8(a, b), ones),
                        _mm_unpackhi_epi8(v, zero),
                    );
                    let packed_lo =
                        _mm_or_si128(_mm_slli_epi16::<6>(sum_lo), load_u16(&chunk_index[o..]));
                    let packed_hi = _mm_or_si128(
                        _mm_slli_epi16::<6>(sum_hi),
                        load_u16(&chunk_index[o + LANES / 2..]),
                    );
                    store_u16(&mut total[o..], packed_lo);
                    store_u16(&mut total[o + LANES / 2..], packed_hi);
                    sum_mins = _mm_min_epu16(sum_mins, _mm_min_epu16(packed_lo, packed_hi));
                }
            }
            cur_mins[x] = min_byte(mins);
            if SUM {
                st.best[x] = (_mm_cvtsi128_si32(_mm_minpos_epu16(sum_mins)) & 0xffff) as u16;
            }
        }
        std::mem::swap(&mut st.prev[0], &mut st.cur[0]);
        std::mem::swap(&mut st.prev_min[0], &mut st.cur_min[0]);
    }

    /// Both horizontal paths of one row (see `super::horizontal_rows`).
    #[inline(always)]
    pub(super) fn horizontal_rows(
        p: &SweepParams,
        d: impl DisparityCount,
        cost: &[u8],
        left_to_right: &mut [u8],
        right_to_left: &mut [u8],
    ) {
        // SAFETY: the one precondition of a `target_feature` function is that the CPU has
        // the features; this module is compiled only where the build enables them for
        // every function (x86-64-v2), so the whole program already requires them.
        unsafe { horizontal_rows_sse(p, d, cost, left_to_right, right_to_left) }
    }

    #[inline]
    #[target_feature(enable = "sse2,ssse3,sse4.1")]
    fn horizontal_rows_sse(
        p: &SweepParams,
        d: impl DisparityCount,
        cost: &[u8],
        left_to_right: &mut [u8],
        right_to_left: &mut [u8],
    ) {
        let (w, d) = (p.width, d.get());
        let n = d / LANES;
        let (mut a, mut b) = (Path::start(), Path::start());
        for i in 0..w {
            let (xa, xb) = (i, w - 1 - i);
            let (ca, cb) = (xa * d..(xa + 1) * d, xb * d..(xb + 1) * d);
            a.step(n, &cost[ca.clone()], p.p1, p.p2, &mut left_to_right[ca]);
            b.step(n, &cost[cb.clone()], p.p1, p.p2, &mut right_to_left[cb]);
        }
    }
}

/// The sweep's vertical path of one row (see [`path_step`]), summed with both horizontal
/// paths ([`horizontal_rows`]) and the other sweep's vertical path (`other`) into
/// `st.total`, each pixel's minimum into `st.best`.
pub(super) fn total_row(
    p: &SweepParams,
    st: &mut SweepState,
    cost: &[u8],
    first_row: bool,
    other: &[u8],
) {
    let (w, d) = (p.width, p.d);
    let dp = d + 2;
    for x in 0..w {
        let (v_prev, v_min) = if first_row {
            (&st.zero[..], 0)
        } else {
            (&st.prev[0][x * dp..(x + 1) * dp], st.prev_min[0][x])
        };
        let cells = x * d..(x + 1) * d;
        let (vm, best) = path_step_total(
            &cost[cells.clone()],
            (v_prev, v_min, &mut st.cur[0][x * dp + 1..x * dp + 1 + d]),
            p.p1,
            p.p2,
            [
                &st.left_to_right[cells.clone()],
                &st.right_to_left[cells.clone()],
                &other[cells.clone()],
            ],
            &st.chunk_index,
            &mut st.total[cells],
        );
        st.cur_min[0][x] = vm;
        st.best[x] = best;
    }
    std::mem::swap(&mut st.prev[0], &mut st.cur[0]);
    std::mem::swap(&mut st.prev_min[0], &mut st.cur_min[0]);
}

/// The downward paths of one row of the one-pass schemes, from the previous row's: the
/// vertical path, and with diagonals the two diagonal ones (from x − 1 and x + 1); paths
/// start from zeros on `first_row` and at the image's sides. With `SUM`, they are summed
/// with both horizontal paths ([`horizontal_rows`]) into `st.total`, each pixel's minimum
/// into `st.best`; without (the warm-up rows above a strip) they are only advanced.
#[inline(always)]
pub(super) fn downward_row<const SUM: bool>(
    p: &SweepParams,
    d: impl DisparityCount,
    st: &mut SweepState,
    cost: &[u8],
    first_row: bool,
) {
    #[cfg(all(
        target_arch = "x86_64",
        target_feature = "ssse3",
        target_feature = "sse4.1"
    ))]
    if !p.diagonals && d.get() <= sse_paths::MAX_DISPARITIES {
        return sse_paths::downward_row::<SUM>(p, d, st, cost, first_row);
    }
    downward_row_portable::<SUM>(p, d, st, cost, first_row);
}

/// [`downward_row`] in portable code.
pub(super) fn downward_row_portable<const SUM: bool>(
    p: &SweepParams,
    d: impl DisparityCount,
    st: &mut SweepState,
    cost: &[u8],
    first_row: bool,
) {
    let (w, d) = (p.width, d.get());
    let dp = d + 2;
    let zero = &st.zero[..];
    let [prev0, prev1, prev2] = &st.prev;
    let [min0, min1, min2] = &st.prev_min;
    let [cur0, cur1, cur2] = &mut st.cur;
    let [cmin0, cmin1, cmin2] = &mut st.cur_min;
    // A path from source pixel `sx` of the previous row (zeros where there is none).
    fn path_from<'a>(
        zero: &'a [u8],
        prev: &'a [u8],
        mins: &[u8],
        sx: Option<usize>,
        dp: usize,
    ) -> (&'a [u8], u8) {
        match sx {
            Some(sx) => (&prev[sx * dp..(sx + 1) * dp], mins[sx]),
            None => (zero, 0),
        }
    }
    let from =
        |prev, mins, sx: Option<usize>| path_from(zero, prev, mins, sx.filter(|_| !first_row), dp);
    for x in 0..w {
        let cells = x * d..(x + 1) * d;
        let padded = x * dp + 1..x * dp + 1 + d;
        let horizontal = [
            &st.left_to_right[cells.clone()],
            &st.right_to_left[cells.clone()],
        ];
        let acc = &mut st.total[cells.clone()];
        let chunk_index = &st.chunk_index[..];
        let vertical = from(prev0, min0, Some(x));
        let (mins, best) = if p.diagonals {
            let left = from(prev1, min1, x.checked_sub(1));
            let right = from(prev2, min2, (x + 1 < w).then_some(x + 1));
            let (m, best) = path_steps_sum::<3, SUM>(
                &cost[cells],
                [vertical, left, right],
                [
                    &mut cur0[padded.clone()],
                    &mut cur1[padded.clone()],
                    &mut cur2[padded],
                ],
                p,
                horizontal,
                (chunk_index, acc),
            );
            cmin1[x] = m[1];
            cmin2[x] = m[2];
            (m[0], best)
        } else {
            let (m, best) = path_steps_sum::<1, SUM>(
                &cost[cells],
                [vertical],
                [&mut cur0[padded]],
                p,
                horizontal,
                (chunk_index, acc),
            );
            (m[0], best)
        };
        cmin0[x] = mins;
        if SUM {
            st.best[x] = best;
        }
    }
    let n = if p.diagonals { 3 } else { 1 };
    for k in 0..n {
        std::mem::swap(&mut st.prev[k], &mut st.cur[k]);
        std::mem::swap(&mut st.prev_min[k], &mut st.cur_min[k]);
    }
}

/// `P` path steps of one pixel (see [`path_step`]) in one pass over the disparities; with
/// `SUM`, their costs and the two `horizontal` paths' are summed into `acc`. Returns the
/// minima of the new path-cost vectors and of the sum.
#[inline(always)]
pub(super) fn path_steps_sum<const P: usize, const SUM: bool>(
    cost: &[u8],
    prev: [(&[u8], u8); P],
    out: [&mut [u8]; P],
    p: &SweepParams,
    horizontal: [&[u8]; 2],
    (chunk_index, acc): (&[u16], &mut [u16]),
) -> ([u8; P], u16) {
    let n = cost.len();
    let (acc, [ha, hb]) = (&mut acc[..n], horizontal.map(|h| &h[..n]));
    let chunk_index = &chunk_index[..n];
    let lo = prev.map(|(v, _)| &v[..n]);
    let here = prev.map(|(v, _)| &v[1..n + 1]);
    let hi = prev.map(|(v, _)| &v[2..n + 2]);
    let prev_min = prev.map(|(_, m)| m);
    let out = out.map(|o| &mut o[..n]);
    // Bounds as in `path_step`: no lane overflows.
    let cap = prev_min.map(|m| m + p.p2);
    let mut mins = [u8::MAX; P];
    // The path steps in `u8` lanes, then the sum in 16-bit lanes: in one loop the
    // compiler would run the steps at the sum's width too.
    for i in 0..n {
        for k in 0..P {
            let v = path_cost(
                cost[i],
                [lo[k][i], here[k][i], hi[k][i]],
                p.p1,
                cap[k],
                prev_min[k],
            );
            out[k][i] = v;
            mins[k] = mins[k].min(v);
        }
    }
    if !SUM {
        return (mins, u16::MAX);
    }
    let out = out.map(|o| &*o);
    (mins, sum_and_pack([ha, hb], out, chunk_index, acc))
}

/// The sums of `K + P` paths' costs, packed ([`pack_cost`]) into `acc`; returns their
/// minimum.
#[inline(always)]
pub(super) fn sum_and_pack<const K: usize, const P: usize>(
    parts: [&[u8]; K],
    more: [&[u8]; P],
    chunk_index: &[u16],
    acc: &mut [u16],
) -> u16 {
    let n = acc.len();
    let (parts, more) = (parts.map(|p| &p[..n]), more.map(|p| &p[..n]));
    let chunk_index = &chunk_index[..n];
    let mut m = u16::MAX;
    for i in 0..n {
        let mut sum = 0i16;
        for part in &parts {
            sum += i16::from(part[i]);
        }
        for part in &more {
            sum += i16::from(part[i]);
        }
        let packed = pack_cost(sum, chunk_index[i]);
        acc[i] = packed;
        m = m.min(packed);
    }
    m
}

/// One path step (see [`path_step`]) that writes the new path costs to `out` and `copy`.
#[inline(always)]
pub(super) fn path_step_copy(
    cost: &[u8],
    prev: &[u8],
    prev_min: u8,
    p1: u8,
    p2: u8,
    out: &mut [u8],
    copy: &mut [u8],
) -> u8 {
    let n = out.len();
    let (cost, copy) = (&cost[..n], &mut copy[..n]);
    let (lo, here, hi) = (&prev[..n], &prev[1..n + 1], &prev[2..n + 2]);
    // Bounds as in `path_step`: no lane overflows.
    let cap = prev_min + p2;
    let mut m = u8::MAX;
    for i in 0..n {
        let v = path_cost(cost[i], [lo[i], here[i], hi[i]], p1, cap, prev_min);
        out[i] = v;
        copy[i] = v;
        m = m.min(v);
    }
    m
}

/// One path step (see [`path_step`]) whose sum `acc` also takes three other paths' costs
/// (`u8` each); returns the minima of the new path-cost vector and of the sum.
#[inline(always)]
pub(super) fn path_step_total(
    cost: &[u8],
    (prev, prev_min, out): (&[u8], u8, &mut [u8]),
    p1: u8,
    p2: u8,
    others: [&[u8]; 3],
    chunk_index: &[u16],
    acc: &mut [u16],
) -> (u8, u16) {
    let n = acc.len();
    let (cost, out, chunk_index) = (&cost[..n], &mut out[..n], &chunk_index[..n]);
    let [a, b, c] = others.map(|o| &o[..n]);
    let (lo, here, hi) = (&prev[..n], &prev[1..n + 1], &prev[2..n + 2]);
    // Bounds as in `path_step`: no lane overflows.
    let cap = prev_min + p2;
    let mut m = u8::MAX;
    // The step in `u8` lanes, then the sum in 16-bit lanes (see `path_steps_sum`).
    for i in 0..n {
        let v = path_cost(cost[i], [lo[i], here[i], hi[i]], p1, cap, prev_min);
        out[i] = v;
        m = m.min(v);
    }
    (m, sum_and_pack([out, a, b, c], [], chunk_index, acc))
}
