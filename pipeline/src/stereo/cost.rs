//! Matching costs: Hamming distances of census signatures, and the kernel that computes
//! them and the census (portable, or AVX-512 with VPOPCNTDQ chosen at run time).

use super::*;

/// How the census and the matching costs are computed: the Hamming distances are a third
/// of the one-pass aggregation's time with one scalar `popcnt` per cost; AVX-512's
/// `vpopcntq` counts eight at once, and the census's row loops run 64 pixels wide. With
/// AVX2 but no AVX-512 the census's row loops run 32 pixels wide; the costs stay portable
/// (an AVX2 Hamming kernel, nibble look-ups and `vpsadbw`, was 13 % faster alone and gave
/// nothing in the aggregation, which then waits on memory).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum CostKernel {
    /// Portable code (x86-64-v2: one `popcnt` per cost).
    Portable,
    /// AVX-512 code (with VPOPCNTDQ and VBMI), chosen when the CPU has it.
    #[cfg(target_arch = "x86_64")]
    Avx512,
    /// The census compiled for AVX2 (Haswell, Zen and later), the costs portable.
    #[cfg(target_arch = "x86_64")]
    Avx2,
}

impl CostKernel {
    /// The fastest kernel this CPU runs.
    pub(super) fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        if avx512::available() {
            return Self::Avx512;
        }
        #[cfg(target_arch = "x86_64")]
        if avx2::available() {
            return Self::Avx2;
        }
        Self::Portable
    }

    pub(super) fn name(self) -> &'static str {
        match self {
            Self::Portable => "portable",
            #[cfg(target_arch = "x86_64")]
            Self::Avx512 => "avx512-vpopcntdq",
            #[cfg(target_arch = "x86_64")]
            Self::Avx2 => "avx2-census",
        }
    }

    /// One row of the census transform (see [`census_row`]).
    #[inline(always)]
    pub(super) fn census_row<P: CensusPixel>(
        self,
        img: &[P],
        w: usize,
        h: usize,
        y: usize,
        words: &mut [P::Word],
        row: &mut [u64],
    ) {
        match self {
            Self::Portable => census_row(img, w, h, y, words, row),
            #[cfg(target_arch = "x86_64")]
            Self::Avx512 => avx512::census_row(img, w, h, y, words, row),
            #[cfg(target_arch = "x86_64")]
            Self::Avx2 => avx2::census_row(img, w, h, y, words, row),
        }
    }

    /// The matching costs of one row (see [`costs_of_row`]).
    #[inline(always)]
    pub(super) fn costs_of_row(
        self,
        left: &[u64],
        right: &[u64],
        d: impl DisparityCount,
        out: &mut [u8],
    ) {
        match self {
            Self::Portable => costs_of_row(left, right, d, out),
            #[cfg(target_arch = "x86_64")]
            Self::Avx512 => avx512::costs_of_row(left, right, d, out),
            #[cfg(target_arch = "x86_64")]
            Self::Avx2 => costs_of_row(left, right, d, out),
        }
    }
}

/// A kernel module's `census_row`: the plain loop of [`census_row`] compiled for the CPU
/// features `$features` (the compiler vectorises it as wide as they allow). Only
/// `CostKernel::detect` makes the kernel that calls it, and only when the module's
/// `available()` said the CPU has them.
#[cfg(target_arch = "x86_64")]
macro_rules! census_row_compiled_for {
    ($features:literal) => {
        /// [`super::census_row`] compiled for this module's CPU features.
        #[inline(always)]
        pub(super) fn census_row<P: super::CensusPixel>(
            img: &[P],
            w: usize,
            h: usize,
            y: usize,
            words: &mut [P::Word],
            row: &mut [u64],
        ) {
            #[target_feature(enable = $features)]
            fn compiled<P: super::CensusPixel>(
                img: &[P],
                w: usize,
                h: usize,
                y: usize,
                words: &mut [P::Word],
                row: &mut [u64],
            ) {
                super::census_row(img, w, h, y, words, row);
            }
            // SAFETY: the one precondition of a `target_feature` function is that the CPU
            // has the features; the kernel that calls this exists only after `available()`
            // said so.
            unsafe { compiled(img, w, h, y, words, row) }
        }
    };
}

/// The census and cost kernels for AVX-512 with VPOPCNTDQ and VBMI (Ice Lake, Sapphire
/// Rapids, Zen 4 and later): the plain loop of [`census_row`] compiled for it (the
/// compiler vectorises it 512 bits wide), and the costs written with intrinsics.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod avx512 {
    use super::DisparityCount;
    use core::arch::x86_64::{
        __m512i, _mm512_or_si512, _mm512_permutexvar_epi8, _mm512_popcnt_epi64, _mm512_set1_epi64,
        _mm512_slli_epi64, _mm512_xor_si512,
    };

    /// Whether this CPU has the features [`costs_of_row`] is compiled for.
    pub(super) fn available() -> bool {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx512vpopcntdq")
            && std::arch::is_x86_feature_detected!("avx512vbmi")
    }

    /// [`super::costs_of_row`] on a CPU with the features of [`available`]. Only
    /// `CostKernel::detect` makes the kernel that calls this, and only when `available()`.
    #[inline(always)]
    pub(super) fn costs_of_row(
        left: &[u64],
        right: &[u64],
        d: impl DisparityCount,
        out: &mut [u8],
    ) {
        // SAFETY: the one precondition of a `target_feature` function is that the CPU has
        // the features; `CostKernel::Avx512` exists only after `available()` said so.
        unsafe { costs_of_row_avx512(left, right, d, out) }
    }

    census_row_compiled_for!("avx2,avx512f,avx512bw,avx512vl,avx512vpopcntdq,avx512vbmi");

    /// Disparities per 512-bit register of costs.
    const GROUP: usize = 64;

    /// The costs of 64 disparities at a time: eight registers of eight Hamming distances
    /// (`vpopcntq`) merged into one by shifts (disparity 8k + j lands in byte 8j + k), put
    /// in order by one byte permutation and stored at once. The compiler's code for the plain
    /// loop stored the eight registers' low bytes one by one (`vpmovqb`): the kernel's share
    /// of the matcher's profile was ~32 %, now ~12 %.
    #[target_feature(enable = "avx2,avx512f,avx512bw,avx512vl,avx512vpopcntdq,avx512vbmi")]
    fn costs_of_row_avx512(left: &[u64], right: &[u64], d: impl DisparityCount, out: &mut [u8]) {
        let (w, d) = (left.len(), d.get());
        let groups = d / GROUP;
        let order: [u8; GROUP] = std::array::from_fn(|q| (8 * (q % 8) + q / 8) as u8);
        let order: __m512i = bytemuck::cast(order);
        let load =
            |s: &[u64]| -> __m512i { bytemuck::pod_read_unaligned(bytemuck::cast_slice(&s[..8])) };
        for (x, px) in out.chunks_exact_mut(d).enumerate() {
            let k0 = w - 1 - x;
            if x + 1 < d {
                super::costs_near_left_edge(left[x], &right[k0..k0 + x + 1], px);
                continue;
            }
            let l = _mm512_set1_epi64(left[x] as i64);
            let right = &right[k0..k0 + d];
            for g in 0..groups {
                let r = &right[g * GROUP..(g + 1) * GROUP];
                let mut merged = _mm512_popcnt_epi64(_mm512_xor_si512(load(&r[56..]), l));
                for k in (0..7).rev() {
                    let v = _mm512_popcnt_epi64(_mm512_xor_si512(load(&r[8 * k..]), l));
                    merged = _mm512_or_si512(_mm512_slli_epi64::<8>(merged), v);
                }
                let costs = _mm512_permutexvar_epi8(order, merged);
                px[g * GROUP..(g + 1) * GROUP].copy_from_slice(bytemuck::bytes_of(&costs));
            }
            // The rest of a range that is not a multiple of 64 (16, 32 or 48).
            let done = groups * GROUP;
            super::hamming_distances(left[x], &right[done..], &mut px[done..]);
        }
    }
}

/// The census for AVX2 CPUs: the plain loop of [`census_row`] compiled for it.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod avx2 {

    /// Whether this CPU has AVX2.
    pub(super) fn available() -> bool {
        std::arch::is_x86_feature_detected!("avx2")
    }

    census_row_compiled_for!("avx2");
}

/// The matching costs of one row (W × D) from the census rows of both images: the Hamming
/// distance of the signatures of left pixel x and right pixel x − d.
#[inline(always)]
pub(super) fn costs_of_row(left: &[u64], right: &[u64], d: impl DisparityCount, out: &mut [u8]) {
    let (w, d) = (left.len(), d.get());
    // The right census row is stored mirrored: right pixel x − d sits at w − 1 − x + d, so
    // the disparity loop reads forwards and vectorises.
    for (x, px) in out.chunks_exact_mut(d).enumerate() {
        let k0 = w - 1 - x;
        if x + 1 >= d {
            // Every disparity in view: a loop of the kernel's fixed length.
            hamming_distances(left[x], &right[k0..k0 + d], px);
        } else {
            costs_near_left_edge(left[x], &right[k0..k0 + x + 1], px);
        }
    }
}

/// `out[k] = popcount(left ^ right[k])`, over `out.len()` signatures.
#[inline(always)]
pub(super) fn hamming_distances(left: u64, right: &[u64], out: &mut [u8]) {
    for (c, &r) in out.iter_mut().zip(right) {
        *c = (left ^ r).count_ones() as u8;
    }
}

/// The costs of a pixel that sees only `right.len()` disparities (the rest are beyond the
/// right image's left edge: [`COST_OUT_OF_VIEW`]).
#[inline(always)]
pub(super) fn costs_near_left_edge(left: u64, right: &[u64], out: &mut [u8]) {
    let reach = right.len();
    hamming_distances(left, right, &mut out[..reach]);
    out[reach..].fill(COST_OUT_OF_VIEW);
}
