//! The 9×7 census transform (62 comparison bits per pixel), in 8- or 16-bit lanes.

use super::*;

/// Rows per band of the census transform (each band reuses one row of words).
pub(super) const CENSUS_BAND_ROWS: usize = 16;
/// Comparison bits of the 9×7 census window (all but the centre).
pub(super) const CENSUS_BITS: usize = (2 * CENSUS_HALF_W + 1) * (2 * CENSUS_HALF_H + 1) - 1;

/// A pixel type the census compares, and the words its comparison bits are gathered in:
/// words as wide as the pixels, so the row loops need no widening and run as many lanes
/// as the pixels fill.
pub(super) trait CensusPixel: Copy + PartialOrd + Send + Sync {
    type Word: Copy
        + Send
        + Sync
        + std::ops::Shl<u32, Output = Self::Word>
        + std::ops::BitOr<Output = Self::Word>
        + From<bool>
        + Into<u64>;
    /// Bits per word and words per signature.
    const WORD_BITS: usize;
    const GROUPS: usize = CENSUS_BITS.div_ceil(Self::WORD_BITS);
    /// Interior signatures of one row from the row's word planes (`GROUPS` planes of
    /// `out.len()` words, the first word in the highest bits).
    fn combine(planes: &[Self::Word], stride: usize, out: &mut [u64]);
}

impl CensusPixel for u16 {
    type Word = u16;
    const WORD_BITS: usize = 16;
    #[inline(always)]
    fn combine(planes: &[u16], stride: usize, out: &mut [u64]) {
        // Four planes zipped into one: the compiler widens and merges them in vector
        // registers (indexing four planes per pixel stays scalar).
        let n = out.len();
        let p = |g: usize| &planes[g * stride..g * stride + n];
        for ((((o, &a), &b), &c), &e) in out.iter_mut().zip(p(0)).zip(p(1)).zip(p(2)).zip(p(3)) {
            *o = (u64::from(a) << 48) | (u64::from(b) << 32) | (u64::from(c) << 16) | u64::from(e);
        }
    }
}

impl CensusPixel for u8 {
    type Word = u8;
    const WORD_BITS: usize = 8;
    #[inline(always)]
    fn combine(planes: &[u8], stride: usize, out: &mut [u64]) {
        let n = out.len();
        let p = |g: usize| &planes[g * stride..g * stride + n];
        let (p0, p1, p2, p3, p4, p5, p6, p7) = (p(0), p(1), p(2), p(3), p(4), p(5), p(6), p(7));
        for (i, o) in out.iter_mut().enumerate() {
            *o = u64::from_be_bytes([p0[i], p1[i], p2[i], p3[i], p4[i], p5[i], p6[i], p7[i]]);
        }
    }
}

/// Census transform with a 9×7 window, borders clamped. Interior pixels are built one
/// window offset at a time across the whole row, which vectorises; `words` holds the
/// comparison words of one row per band of [`CENSUS_BAND_ROWS`] rows. With `mirror`, each
/// output row is stored right to left.
pub(super) fn census_transform<P: CensusPixel>(
    kernel: CostKernel,
    img: &[P],
    w: usize,
    h: usize,
    mirror: bool,
    words: &mut [P::Word],
    out: &mut [u64],
) {
    use rayon::prelude::*;
    let groups = P::GROUPS;
    out.par_chunks_mut(CENSUS_BAND_ROWS * w)
        .zip(words.par_chunks_mut(groups * w))
        .enumerate()
        .for_each(|(band, (rows_out, words))| {
            for (k, row) in rows_out.chunks_exact_mut(w).enumerate() {
                kernel.census_row(img, w, h, band * CENSUS_BAND_ROWS + k, words, row);
                if mirror {
                    row.reverse();
                }
            }
        });
}

/// The census of both images at once, the right one mirrored (see [`costs_of_row`]).
pub(super) fn census_pair<P: CensusPixel>(
    kernel: CostKernel,
    [left, right]: [&[P]; 2],
    w: usize,
    h: usize,
    [words_left, words_right]: &mut [Vec<P::Word>; 2],
    [out_left, out_right]: [&mut Vec<u64>; 2],
) {
    rayon::join(
        || census_transform(kernel, left, w, h, false, words_left, out_left),
        || census_transform(kernel, right, w, h, true, words_right, out_right),
    );
}

/// One row of [`census_transform`].
#[inline(always)]
pub(super) fn census_row<P: CensusPixel>(
    img: &[P],
    w: usize,
    h: usize,
    y: usize,
    words: &mut [P::Word],
    row: &mut [u64],
) {
    let word_bits = P::WORD_BITS;
    let zero = P::Word::from(false);
    let rows: [&[P]; 2 * CENSUS_HALF_H + 1] = std::array::from_fn(|k| {
        let yy = (y + k).saturating_sub(CENSUS_HALF_H).min(h - 1);
        &img[yy * w..(yy + 1) * w]
    });
    let centre_row = rows[CENSUS_HALF_H];
    let (x0, x1) = (CENSUS_HALF_W, w - CENSUS_HALF_W);
    let n = x1 - x0;
    words.fill(zero);
    let centre = &centre_row[x0..x1];
    let mut offset = 0;
    for (k, r) in rows.iter().enumerate() {
        for j in 0..=2 * CENSUS_HALF_W {
            if k == CENSUS_HALF_H && j == CENSUS_HALF_W {
                continue;
            }
            let g = offset / word_bits;
            offset += 1;
            let sig = &mut words[g * w..g * w + n];
            let nb = &r[j..j + n];
            for ((s, &p), &c) in sig.iter_mut().zip(nb).zip(centre) {
                *s = (*s << 1) | P::Word::from(p < c);
            }
        }
    }
    // The last word holds the remaining bits (14 or 6) in its low bits; the border pixels
    // below are built in the same layout.
    P::combine(words, w, &mut row[x0..x1]);
    // Border columns, with clamped coordinates, in the same bit layout.
    for x in (0..x0).chain(x1..w) {
        let c = centre_row[x];
        let mut sig = 0u64;
        let mut word = zero;
        let mut offset = 0;
        for (k, r) in rows.iter().enumerate() {
            for j in 0..=2 * CENSUS_HALF_W {
                if k == CENSUS_HALF_H && j == CENSUS_HALF_W {
                    continue;
                }
                let xx = (x + j).saturating_sub(CENSUS_HALF_W).min(w - 1);
                word = (word << 1) | P::Word::from(r[xx] < c);
                offset += 1;
                if offset % word_bits == 0 || offset == CENSUS_BITS {
                    sig = (sig << word_bits) | word.into();
                    word = zero;
                }
            }
        }
        row[x] = sig;
    }
}
