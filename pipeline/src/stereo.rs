//! Dense stereo: census transform, semi-global matching, sub-pixel refinement and checks.
//!
//! The paper (section 2, ref. [7]) uses a correlation stereo machine; we use the census /
//! semi-global matching family (Zabih & Woodfill's census cost, Hirschmüller's SGM
//! aggregation), which is the dense, robust matcher of today:
//!
//! 1. 9×7 census transform of both images (a 62-bit signature per pixel);
//! 2. matching cost `C(p, d)` = Hamming distance of the signatures of `p` and `p − d`;
//! 3. SGM aggregation along 3, 5, 4 or 8 image paths ([`SgmPaths`]),
//!    `L_r(p, d) = C(p, d) + min(L_r(p−r, d), L_r(p−r, d±1) + P1, min_k L_r(p−r, k) + P2)
//!    − min_k L_r(p−r, k)`, summed over the paths;
//! 4. winner-take-all with a uniqueness test, parabola sub-pixel fit, a left-right
//!    consistency check (the right view's disparity from the same aggregated volume), and
//!    removal of small speckles. Invalid pixels are marked, never guessed.
//!
//! Speed, one-pass schemes (three paths, the default, and five): every path runs along the
//! row or downwards, so one top-down pass aggregates with row buffers only: per row the
//! costs, both horizontal paths, the downward paths with the sum, and the winner-take-all.
//! Strips of rows run in parallel, each starting its downward paths a few rows above
//! itself. The kernels are compiled for the common disparity ranges as constants
//! (`DisparityCount`). The winner-take-all packs each aggregated cost with its
//! disparity's index into one `u16` (`pack_cost`), so one unsigned minimum finds both.
//! On a CPU with AVX-512 VPOPCNTDQ the census and the matching costs run in code compiled
//! for it (`CostKernel`, chosen at run time: eight Hamming distances an instruction instead
//! of one). On x86-64 the horizontal paths and the three-path scheme's downward path with
//! its sums are written with SSSE3/SSE4.1 intrinsics (`sse_paths`: path costs kept in
//! registers, neighbours by byte shifts). The output is the same bit for bit either way
//! (the tests compare each kernel with the portable code).
//!
//! Speed, two-pass schemes (four and eight paths): the forward paths (top-left to
//! bottom-right) and the backward paths run on two threads over a stored cost volume.
//! With four paths the horizontal paths need no previous row, so each thread's
//! first half runs only its vertical path and stores it (`u8`, one byte per cost); its
//! second half runs its own vertical path and both horizontal paths of each row, adds the
//! other thread's stored vertical path and runs the winner-take-all at once, finding each
//! pixel's minimum on the way. With eight paths the diagonals need the previous row too: each
//! thread stores the `i16` sums of its first half instead. Inner loops run over the
//! disparity axis on contiguous slices, which the compiler vectorises: each path's costs in
//! `u8` lanes (16 per SSE register; `L_r` never exceeds 64 + P2 ≤ 255), the sums in `i16`.

use crate::image::GrayImage;

/// Census window half-width (9 columns) and half-height (7 rows): 62 comparison bits.
const CENSUS_HALF_W: usize = 4;
const CENSUS_HALF_H: usize = 3;
/// Rows at the top and bottom whose census window is clipped by the border.
pub const CENSUS_MARGIN_ROWS: u32 = CENSUS_HALF_H as u32;
/// Cost of a disparity with no matching pixel in the right image (off its left edge): above
/// any Hamming distance of the 62-bit census.
const COST_OUT_OF_VIEW: u8 = 64;

/// Largest P2: one path's cost `L_r` is at most the largest matching cost (64) + P2, which
/// must fit a `u8` lane.
pub const MAX_P2: u16 = 255 - COST_OUT_OF_VIEW as u16;

/// Padding value around path-cost vectors: no path cost exceeds it (P1 is added to it
/// with saturation).
const PATH_SENTINEL: u8 = u8::MAX;

/// Bits of a disparity index in packed `cost << DISPARITY_BITS | d` values (range ≤ 1024).
const DISPARITY_BITS: u32 = 10;
const DISPARITY_MASK: i32 = (1 << DISPARITY_BITS) - 1;

/// Marks a pixel without disparity in [`DisparityImage`].
pub const INVALID_DISPARITY: f32 = -1.0;

/// Errors of the stereo matcher.
#[derive(Debug, thiserror::Error)]
pub enum StereoError {
    #[error("image size {width}x{height} is too small for the {window} census window")]
    TooSmall {
        width: u32,
        height: u32,
        window: &'static str,
    },
    #[error(
        "max_disparity {max_disparity} px must be a positive multiple of 16, at most 1024 and below the image width {width} px"
    )]
    Range { max_disparity: u32, width: u32 },
    #[error("penalties must satisfy 0 < p1 < p2 <= {MAX_P2}, got p1 = {p1}, p2 = {p2}")]
    Penalties { p1: u16, p2: u16 },
    #[error("{field} = {value} is out of range: {expected}")]
    Config {
        field: &'static str,
        value: f64,
        expected: &'static str,
    },
    #[error(
        "{which} image is {width}x{height}, the matcher was built for {expected_width}x{expected_height}"
    )]
    Size {
        which: &'static str,
        width: u32,
        height: u32,
        expected_width: u32,
        expected_height: u32,
    },
}

/// Which aggregation paths SGM sums.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SgmPaths {
    /// Left, right and down (top to bottom), in one top-down pass over the image (the
    /// paths of OpenCV's 3-way SGBM): no cost volume is stored.
    Three,
    /// Left, right, down and the two downward diagonals, in one top-down pass (the paths
    /// of OpenCV's default SGBM mode): no cost volume is stored.
    Five,
    /// Left, right, up, down: two passes over a stored cost volume.
    Four,
    /// The four axes and the four diagonals: two passes over a stored cost volume.
    Eight,
}

/// Configuration of [`StereoMatcher`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StereoConfig {
    /// Disparity search range, pixels (0..max_disparity); a multiple of 16.
    pub max_disparity: u32,
    /// SGM penalty for a disparity step of one pixel, in census cost units (bits).
    pub p1: u16,
    /// SGM penalty for larger disparity jumps, in census cost units (bits).
    pub p2: u16,
    /// Aggregation paths.
    pub paths: SgmPaths,
    /// Uniqueness margin, percent: the best cost must beat every non-neighbouring
    /// disparity's cost by this much.
    pub uniqueness_percent: u16,
    /// Largest left-right disagreement accepted, pixels.
    pub lr_max_diff_px: f32,
    /// Connected regions of similar disparity smaller than this many pixels are removed.
    pub speckle_max_pixels: u32,
    /// Disparity step that still joins two neighbours into one speckle region, pixels.
    pub speckle_max_step_px: f32,
    /// Least texture for a match: mean absolute horizontal intensity step over the 9×7
    /// census window, in 8-bit grey levels. Below it a pixel is marked invalid instead of
    /// being filled in by the aggregation (the paper's "white plane").
    pub min_texture: f32,
}

impl Default for StereoConfig {
    fn default() -> Self {
        Self {
            max_disparity: 64,
            p1: 10,
            p2: 80,
            // Three paths in one pass score within 0.2 points of four and eight on the
            // motorcycle pair (bad-2 15.6 % against 15.5 %) at three quarters of the time.
            paths: SgmPaths::Three,
            uniqueness_percent: 5,
            lr_max_diff_px: 1.0,
            speckle_max_pixels: 100,
            speckle_max_step_px: 1.0,
            min_texture: 0.5,
        }
    }
}

/// A disparity image: `f32` pixels, [`INVALID_DISPARITY`] where there is none.
#[derive(Debug, Clone, PartialEq)]
pub struct DisparityImage {
    width: u32,
    height: u32,
    data: Vec<f32>,
}

impl DisparityImage {
    /// An image with every pixel invalid.
    pub fn new_invalid(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            data: vec![INVALID_DISPARITY; width as usize * height as usize],
        }
    }

    /// An image from raw values (negative = invalid).
    pub fn from_vec(width: u32, height: u32, data: Vec<f32>) -> Option<Self> {
        (data.len() == width as usize * height as usize).then_some(Self {
            width,
            height,
            data,
        })
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    /// Raw values, row-major (negative = invalid).
    pub fn values(&self) -> &[f32] {
        &self.data
    }

    /// Mutable raw values, row-major.
    pub fn values_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }

    /// Disparity at (u, v), `None` where invalid.
    #[inline]
    pub fn get(&self, u: u32, v: u32) -> Option<f32> {
        let d = self.data[v as usize * self.width as usize + u as usize];
        (d >= 0.0).then_some(d)
    }

    /// Fraction of valid pixels.
    pub fn valid_fraction(&self) -> f64 {
        let n = self.data.iter().filter(|&&d| d >= 0.0).count();
        n as f64 / self.data.len().max(1) as f64
    }

    /// KITTI 16-bit encoding: disparity × 256, 0 = invalid.
    pub fn to_kitti_u16(&self) -> Vec<u16> {
        self.data
            .iter()
            .map(|&d| {
                if d >= 0.0 {
                    (d * 256.0).round().clamp(1.0, 65535.0) as u16
                } else {
                    0
                }
            })
            .collect()
    }
}

/// Per-sweep scratch: the previous row's path costs and the current row's.
#[derive(Debug)]
struct SweepState {
    /// Path costs of the previous row for the vertical path and the two diagonals, W × D each.
    prev: [Vec<u8>; 3],
    cur: [Vec<u8>; 3],
    /// Minimum over d of each pixel's path cost, for `prev` and `cur`.
    prev_min: [Vec<u8>; 3],
    cur_min: [Vec<u8>; 3],
    /// Horizontal path cost of the previous pixel in the row.
    horiz: Vec<u8>,
    horiz_next: Vec<u8>,
    /// Total aggregated cost of a row, W × D, packed for the winner-take-all (see
    /// [`pack_cost`]).
    total: Vec<u16>,
    /// With 8 paths: the row's sums before packing, W × D.
    sums: Vec<i16>,
    /// Each disparity's index within its chunk of 64 (`d & 63`), D: the low bits of a packed
    /// cost.
    chunk_index: Vec<u16>,
    /// With 4 paths: the row's horizontal path costs, left to right and right to left,
    /// W × D each, and the second horizontal path's previous pixel.
    left_to_right: Vec<u8>,
    right_to_left: Vec<u8>,
    horiz_back: Vec<u8>,
    horiz_back_next: Vec<u8>,
    /// Right-image packed best cost and disparity of the row.
    right: Vec<i32>,
    /// Each pixel's minimum packed total cost, found by the aggregation.
    best: Vec<u16>,
    /// 3 × D lanes, all zero but D − 1, D, D + 1 (all ones): the slice from D − d masks the
    /// disparities d − 1 ..= d + 1 of a pixel's costs (see `select_pixel`).
    neighbour_mask: Vec<u16>,
    /// The path costs a path starts from: zeros, padded with [`PATH_SENTINEL`].
    zero: Vec<u8>,
    /// With the one-pass schemes: the row's matching costs, W × D.
    cost: Vec<u8>,
}

/// Which of a [`SweepState`]'s buffers beyond the common ones a scheme uses (the others
/// stay empty).
#[derive(Debug, Clone, Copy)]
struct SweepBuffers {
    /// The two diagonal paths' row buffers (five and eight paths).
    diagonals: bool,
    /// The `i16` sums of a two-pass sweep.
    sums: bool,
    /// One row of matching costs (the one-pass schemes compute each row's costs).
    row_costs: bool,
}

impl SweepState {
    /// A state the configured scheme never runs: no row buffers.
    fn unused() -> Self {
        let none = SweepBuffers {
            diagonals: false,
            sums: false,
            row_costs: false,
        };
        Self::new(0, 0, none)
    }

    fn new(width: usize, d: usize, buffers: SweepBuffers) -> Self {
        // Path-cost vectors are padded by one sentinel on each side (see `path_step`).
        let padded = |used: bool| {
            if used {
                vec![PATH_SENTINEL; width * (d + 2)]
            } else {
                Vec::new()
            }
        };
        let mins = |used: bool| if used { vec![0u8; width] } else { Vec::new() };
        let (all, diagonals) = (true, buffers.diagonals);
        Self {
            prev: [padded(all), padded(diagonals), padded(diagonals)],
            cur: [padded(all), padded(diagonals), padded(diagonals)],
            prev_min: [mins(all), mins(diagonals), mins(diagonals)],
            cur_min: [mins(all), mins(diagonals), mins(diagonals)],
            horiz: vec![PATH_SENTINEL; d + 2],
            horiz_next: vec![PATH_SENTINEL; d + 2],
            total: vec![0; width * d],
            sums: if buffers.sums {
                vec![0; width * d]
            } else {
                Vec::new()
            },
            chunk_index: (0..d).map(|k| (k % WTA_CHUNK) as u16).collect(),
            left_to_right: vec![0; width * d],
            right_to_left: vec![0; width * d],
            horiz_back: vec![PATH_SENTINEL; d + 2],
            horiz_back_next: vec![PATH_SENTINEL; d + 2],
            right: vec![0; width],
            best: vec![0; width],
            neighbour_mask: (0..3 * d)
                .map(|k| {
                    if k + 1 >= d && k <= d + 1 {
                        u16::MAX
                    } else {
                        0
                    }
                })
                .collect(),
            zero: {
                let mut z = vec![0; d + 2];
                z[0] = PATH_SENTINEL;
                z[d + 1] = PATH_SENTINEL;
                z
            },
            cost: if buffers.row_costs {
                vec![0; width * d]
            } else {
                Vec::new()
            },
        }
    }
}

/// Census/SGM stereo matcher for one image size and disparity range; buffers are allocated
/// once in [`StereoMatcher::new`].
#[derive(Debug)]
pub struct StereoMatcher {
    config: StereoConfig,
    width: usize,
    height: usize,
    d: usize,
    census_left: Vec<u64>,
    census_right: Vec<u64>,
    /// Census comparison bits of the left and right image, per band of
    /// [`CENSUS_BAND_ROWS`] rows: 16-bit words (4 × W per band) for 16-bit images, 8-bit
    /// words (8 × W per band) for 8-bit ones.
    census_words16: [Vec<u16>; 2],
    census_words8: [Vec<u8>; 2],
    /// The images as 8-bit grey when both are 8-bit (every pixel a multiple of 257).
    luma8: [Vec<u8>; 2],
    /// Matching cost volume, H × W × D (the two-pass schemes only).
    cost: Vec<u8>,
    /// With 8 paths: path-cost sums of the half each sweep covers first, H × W × D.
    stored: Vec<i16>,
    /// With 4 paths: the vertical path cost of the half each sweep covers first, H × W × D.
    stored_vertical: Vec<u8>,
    forward: SweepState,
    backward: SweepState,
    /// With the one-pass schemes: one state per strip of [`STRIP_ROWS`] rows.
    strips: Vec<SweepState>,
    disparity: DisparityImage,
    /// Speckle filter: run id of each pixel, and per run its union-find parent and pixel
    /// count (at most one run per pixel).
    speckle_run: Vec<u32>,
    speckle_parent: Vec<u32>,
    speckle_count: Vec<u32>,
    /// Row-wise window sums of the left image's absolute horizontal steps, W × H.
    texture_rows: Vec<u32>,
    /// Column window sums of `texture_rows`, W × H.
    texture_window: Vec<u32>,
    /// How the matching costs are computed on this CPU.
    kernel: CostKernel,
    timing: StereoTiming,
}

/// Milliseconds spent in each step of one disparity computation.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct StereoTiming {
    pub census_ms: f64,
    pub cost_ms: f64,
    /// SGM aggregation, winner-take-all and left-right check.
    pub aggregate_ms: f64,
    /// Texture filter.
    pub texture_ms: f64,
    /// Speckle filter.
    pub speckle_ms: f64,
}

impl StereoMatcher {
    /// A matcher for `width` × `height` images.
    pub fn new(width: u32, height: u32, config: StereoConfig) -> Result<Self, StereoError> {
        if (width as usize) < 2 * CENSUS_HALF_W + 2 || (height as usize) < 2 * CENSUS_HALF_H + 2 {
            return Err(StereoError::TooSmall {
                width,
                height,
                window: "9x7",
            });
        }
        if config.max_disparity == 0
            || !config.max_disparity.is_multiple_of(16)
            || config.max_disparity >= width
            || config.max_disparity > 1 << DISPARITY_BITS
        {
            return Err(StereoError::Range {
                max_disparity: config.max_disparity,
                width,
            });
        }
        if config.p1 == 0 || config.p1 >= config.p2 || config.p2 > MAX_P2 {
            return Err(StereoError::Penalties {
                p1: config.p1,
                p2: config.p2,
            });
        }
        if !(config.lr_max_diff_px.is_finite() && config.lr_max_diff_px >= 0.0) {
            return Err(StereoError::Config {
                field: "lr_max_diff_px",
                value: f64::from(config.lr_max_diff_px),
                expected: "a finite value >= 0",
            });
        }
        if !(config.speckle_max_step_px.is_finite() && config.speckle_max_step_px >= 0.0) {
            return Err(StereoError::Config {
                field: "speckle_max_step_px",
                value: f64::from(config.speckle_max_step_px),
                expected: "a finite value >= 0",
            });
        }
        if !(config.min_texture.is_finite() && config.min_texture >= 0.0) {
            return Err(StereoError::Config {
                field: "min_texture",
                value: f64::from(config.min_texture),
                expected: "a finite value >= 0 grey levels",
            });
        }
        if config.uniqueness_percent > 100 {
            return Err(StereoError::Config {
                field: "uniqueness_percent",
                value: f64::from(config.uniqueness_percent),
                expected: "0 to 100",
            });
        }
        let (w, h, d) = (
            width as usize,
            height as usize,
            config.max_disparity as usize,
        );
        let one_pass = matches!(config.paths, SgmPaths::Three | SgmPaths::Five);
        // The two sweeps of the two-pass schemes (with the one-pass ones, unused).
        let two_pass = || {
            if one_pass {
                return SweepState::unused();
            }
            let buffers = SweepBuffers {
                diagonals: config.paths == SgmPaths::Eight,
                sums: true,
                row_costs: false,
            };
            SweepState::new(w, d, buffers)
        };
        Ok(Self {
            width: w,
            height: h,
            d,
            kernel: CostKernel::detect(),
            census_left: vec![0; w * h],
            census_right: vec![0; w * h],
            census_words16: {
                let n = h.div_ceil(CENSUS_BAND_ROWS) * <u16 as CensusPixel>::GROUPS * w;
                [vec![0; n], vec![0; n]]
            },
            census_words8: {
                let n = h.div_ceil(CENSUS_BAND_ROWS) * <u8 as CensusPixel>::GROUPS * w;
                [vec![0; n], vec![0; n]]
            },
            luma8: [vec![0; w * h], vec![0; w * h]],
            cost: if one_pass {
                Vec::new()
            } else {
                vec![0; w * h * d]
            },
            stored: if config.paths == SgmPaths::Eight {
                vec![0; w * h * d]
            } else {
                Vec::new()
            },
            stored_vertical: if config.paths == SgmPaths::Four {
                vec![0; w * h * d]
            } else {
                Vec::new()
            },
            forward: two_pass(),
            backward: two_pass(),
            strips: if one_pass {
                let buffers = SweepBuffers {
                    diagonals: config.paths == SgmPaths::Five,
                    sums: false,
                    row_costs: true,
                };
                (0..h.div_ceil(STRIP_ROWS))
                    .map(|_| SweepState::new(w, d, buffers))
                    .collect()
            } else {
                Vec::new()
            },
            disparity: DisparityImage::new_invalid(width, height),
            speckle_run: vec![0; w * h],
            speckle_parent: vec![0; w * h],
            speckle_count: vec![0; w * h],
            texture_rows: vec![0; w * h],
            texture_window: vec![0; w * h],
            timing: StereoTiming::default(),
            config,
        })
    }

    /// The disparity image of the last [`Self::disparity_from_stereo`] call.
    pub fn disparity_image(&self) -> &DisparityImage {
        &self.disparity
    }

    /// Time spent in each step of the last [`Self::disparity_from_stereo`] call.
    pub fn timing(&self) -> StereoTiming {
        self.timing
    }

    /// The matching-cost kernel this CPU runs: `"avx512-vpopcntdq"` or `"portable"`.
    pub fn cost_kernel(&self) -> &'static str {
        self.kernel.name()
    }

    /// The configuration the matcher was built with.
    pub fn config(&self) -> &StereoConfig {
        &self.config
    }

    /// Dense disparity of the left image from a rectified pair.
    pub fn disparity_from_stereo(
        &mut self,
        left: &GrayImage,
        right: &GrayImage,
    ) -> Result<&DisparityImage, StereoError> {
        for (which, img) in [("left", left), ("right", right)] {
            if img.width() as usize != self.width || img.height() as usize != self.height {
                return Err(StereoError::Size {
                    which,
                    width: img.width(),
                    height: img.height(),
                    expected_width: self.width as u32,
                    expected_height: self.height as u32,
                });
            }
        }
        let (w, h) = (self.width, self.height);
        let t0 = std::time::Instant::now();
        // 8-bit images (the usual camera) are compared in 8-bit lanes, twice as many per
        // vector; the signatures differ in bit order only, which no Hamming distance sees.
        let eight_bit = |img: &GrayImage| {
            img.pixels()
                .iter()
                .fold(0u16, |a, &p| a | ((p >> 8) ^ (p & 0xff)))
                == 0
        };
        if eight_bit(left) && eight_bit(right) {
            let [l8, r8] = &mut self.luma8;
            for (dst, img) in [(&mut *l8, left), (&mut *r8, right)] {
                for (d, &p) in dst.iter_mut().zip(img.pixels()) {
                    *d = (p >> 8) as u8;
                }
            }
            let out = [&mut self.census_left, &mut self.census_right];
            census_pair(self.kernel, [l8, r8], w, h, &mut self.census_words8, out);
        } else {
            let out = [&mut self.census_left, &mut self.census_right];
            census_pair(
                self.kernel,
                [left.pixels(), right.pixels()],
                w,
                h,
                &mut self.census_words16,
                out,
            );
        }
        let t1 = std::time::Instant::now();
        self.compute_costs();
        let t2 = std::time::Instant::now();
        self.aggregate_and_select();
        let t3 = std::time::Instant::now();
        self.remove_untextured(left.pixels());
        let t4 = std::time::Instant::now();
        self.remove_speckles();
        let t5 = std::time::Instant::now();
        let ms = |a: std::time::Instant, b: std::time::Instant| (b - a).as_secs_f64() * 1e3;
        self.timing = StereoTiming {
            census_ms: ms(t0, t1),
            // The one-pass schemes compute the costs inside the aggregation.
            cost_ms: if self.cost.is_empty() {
                0.0
            } else {
                ms(t1, t2)
            },
            aggregate_ms: ms(t2, t3),
            texture_ms: ms(t3, t4),
            speckle_ms: ms(t4, t5),
        };
        Ok(&self.disparity)
    }

    /// Marks pixels whose census window has too little horizontal texture to match.
    fn remove_untextured(&mut self, left: &[u16]) {
        use rayon::prelude::*;
        if self.config.min_texture <= 0.0 {
            return;
        }
        let (w, h) = (self.width, self.height);
        // Separable box sum of |I(x+1) − I(x)| over the census window, rows in parallel:
        // a running sum along each row, then whole-row sums down the columns.
        let hsum = &mut self.texture_rows;
        hsum.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
            let row = &left[y * w..(y + 1) * w];
            // step(k) = |I(k+1) − I(k)| for k in 0..w−1; the window of x covers the steps
            // k in x−4 .. min(x+5, w−1).
            let step = |k: usize| u32::from(row[k + 1].abs_diff(row[k]));
            let mut sum: u32 = (0..CENSUS_HALF_W.min(w - 1)).map(step).sum();
            for (x, o) in out.iter_mut().enumerate() {
                let enter = x + CENSUS_HALF_W;
                if enter < w - 1 {
                    sum += step(enter);
                }
                if x > CENSUS_HALF_W {
                    sum -= step(x - CENSUS_HALF_W - 1);
                }
                *o = sum;
            }
        });
        // Threshold in 16-bit units summed over the window.
        let area = ((2 * CENSUS_HALF_W + 1) * (2 * CENSUS_HALF_H + 1)) as f64;
        let limit = f64::from(self.config.min_texture) * 257.0 * area;
        let hsum = &self.texture_rows;
        self.disparity
            .data
            .par_chunks_mut(w)
            .zip(self.texture_window.par_chunks_mut(w))
            .enumerate()
            .for_each(|(y, (drow, vsum))| {
                let y0 = y.saturating_sub(CENSUS_HALF_H);
                let y1 = (y + CENSUS_HALF_H + 1).min(h);
                vsum.copy_from_slice(&hsum[y0 * w..(y0 + 1) * w]);
                for yy in y0 + 1..y1 {
                    for (s, &r) in vsum.iter_mut().zip(&hsum[yy * w..(yy + 1) * w]) {
                        *s += r;
                    }
                }
                // Windows clipped at the border are scaled to the full window's area.
                let rows = (y1 - y0) as f64;
                // `sum < x` for an integer sum is `sum < ceil(x)`.
                let interior = (limit * rows * (2 * CENSUS_HALF_W + 1) as f64 / area).ceil() as u64;
                for (x, (d, &sum)) in drow.iter_mut().zip(vsum.iter()).enumerate() {
                    let below = if x >= CENSUS_HALF_W && x + CENSUS_HALF_W < w {
                        u64::from(sum) < interior
                    } else {
                        let x0 = x.saturating_sub(CENSUS_HALF_W);
                        let x1 = (x + CENSUS_HALF_W + 1).min(w);
                        let n = rows * (x1 - x0) as f64;
                        f64::from(sum) * area / n < limit
                    };
                    if below {
                        *d = INVALID_DISPARITY;
                    }
                }
            });
    }

    /// The cost volume of the two-pass schemes (the one-pass ones compute each row's
    /// costs when they reach it).
    fn compute_costs(&mut self) {
        use rayon::prelude::*;
        if self.cost.is_empty() {
            return;
        }
        let (w, d) = (self.width, self.d);
        let (cl, cr, kernel) = (&self.census_left, &self.census_right, self.kernel);
        self.cost
            .par_chunks_mut(w * d)
            .enumerate()
            .for_each(|(y, row)| {
                let (l, r) = (&cl[y * w..(y + 1) * w], &cr[y * w..(y + 1) * w]);
                kernel.costs_of_row(l, r, Runtime(d), row);
            });
    }

    fn sweep_params(&self, diagonals: bool) -> SweepParams {
        SweepParams {
            width: self.width,
            d: self.d,
            p1: self.config.p1 as u8,
            p2: self.config.p2 as u8,
            diagonals,
            uniqueness: self.config.uniqueness_percent,
            lr_max_diff: self.config.lr_max_diff_px,
            kernel: self.kernel,
        }
    }

    fn aggregate_and_select(&mut self) {
        match self.config.paths {
            SgmPaths::Three => self.aggregate_downward_and_select(false),
            SgmPaths::Five => self.aggregate_downward_and_select(true),
            SgmPaths::Four => self.aggregate_four_and_select(),
            SgmPaths::Eight => self.aggregate_sums_and_select(true),
        }
    }

    /// The one-pass schemes: every path runs left to right, right to left or downwards, so
    /// one top-down pass over the rows aggregates, with only row buffers (no cost volume).
    /// The image is cut into strips of [`STRIP_ROWS`] rows that run in parallel; a strip's
    /// downward paths start [`STRIP_WARM_UP_ROWS`] rows above it (costs and downward paths
    /// only, no selection), so they arrive with the image's content above the strip, as
    /// OpenCV's 3-way SGBM does with overlapping stripes. The strips are fixed by the
    /// image, so the result does not depend on the number of threads.
    fn aggregate_downward_and_select(&mut self, diagonals: bool) {
        use rayon::prelude::*;
        let w = self.width;
        let params = self.sweep_params(diagonals);
        let (cl, cr) = (&self.census_left, &self.census_right);
        self.disparity
            .data
            .par_chunks_mut(STRIP_ROWS * w)
            .zip(self.strips.par_iter_mut())
            .enumerate()
            .for_each(|(s, (out, st))| {
                let census = (&cl[..], &cr[..]);
                // The common ranges get code of their own (see `DisparityCount`).
                match params.d {
                    64 => downward_strip(&params, Fixed::<64>, st, census, s * STRIP_ROWS, out),
                    80 => downward_strip(&params, Fixed::<80>, st, census, s * STRIP_ROWS, out),
                    96 => downward_strip(&params, Fixed::<96>, st, census, s * STRIP_ROWS, out),
                    128 => downward_strip(&params, Fixed::<128>, st, census, s * STRIP_ROWS, out),
                    d => downward_strip(&params, Runtime(d), st, census, s * STRIP_ROWS, out),
                }
            });
    }

    /// Both sweeps store the path-cost sums of their first half (`i16`, two bytes per cost)
    /// for the other's second half. With 8 paths the diagonals need the previous row too, so
    /// this is their scheme; with `diagonals` false it sums the same four paths as
    /// [`Self::aggregate_four_and_select`] (the tests check that the two agree).
    fn aggregate_sums_and_select(&mut self, diagonals: bool) {
        let (w, h, d) = (self.width, self.height, self.d);
        let mid = h / 2;
        let params = self.sweep_params(diagonals);
        let cost = &self.cost;
        let (stored_top, stored_bottom) = self.stored.split_at_mut(mid * w * d);
        let (disp_top, disp_bottom) = self.disparity.data.split_at_mut(mid * w);
        let (fwd, bwd) = (&mut self.forward, &mut self.backward);
        // First halves: forward sweeps rows 0..mid, backward sweeps rows h-1..mid; each
        // stores its sums.
        rayon::join(
            || {
                for y in 0..mid {
                    let out = &mut stored_top[y * w * d..(y + 1) * w * d];
                    sweep_row(
                        &params,
                        fwd,
                        cost_row(cost, y, w, d),
                        y == 0,
                        false,
                        RowSink::Store(out),
                    );
                }
            },
            || {
                for y in (mid..h).rev() {
                    let o = (y - mid) * w * d;
                    let out = &mut stored_bottom[o..o + w * d];
                    sweep_row(
                        &params,
                        bwd,
                        cost_row(cost, y, w, d),
                        y == h - 1,
                        true,
                        RowSink::Store(out),
                    );
                }
            },
        );
        // Second halves: each adds the other's stored sums and selects disparities.
        rayon::join(
            || {
                for y in mid..h {
                    let o = (y - mid) * w * d;
                    let other = &stored_bottom[o..o + w * d];
                    let out = &mut disp_bottom[(y - mid) * w..(y - mid + 1) * w];
                    sweep_row(
                        &params,
                        fwd,
                        cost_row(cost, y, w, d),
                        y == 0,
                        false,
                        RowSink::Select { other, out },
                    );
                }
            },
            || {
                for y in (0..mid).rev() {
                    let other = &stored_top[y * w * d..(y + 1) * w * d];
                    let out = &mut disp_top[y * w..(y + 1) * w];
                    sweep_row(
                        &params,
                        bwd,
                        cost_row(cost, y, w, d),
                        y == h - 1,
                        true,
                        RowSink::Select { other, out },
                    );
                }
            },
        );
    }

    /// Four paths with less memory traffic than [`Self::aggregate_sums_and_select`]: the
    /// horizontal paths need no previous row, so each sweep's first half runs only its
    /// vertical path and stores it as `u8` (one byte per cost instead of a two-byte sum).
    /// Each second half then runs both horizontal paths of a row (into row buffers) and its
    /// own vertical path, adds the other sweep's stored vertical path and selects the row's
    /// disparities. The sums are the same four paths, so the result is identical.
    fn aggregate_four_and_select(&mut self) {
        let (w, h, d) = (self.width, self.height, self.d);
        let mid = h / 2;
        let params = self.sweep_params(false);
        let cost = &self.cost;
        let (stored_top, stored_bottom) = self.stored_vertical.split_at_mut(mid * w * d);
        let (disp_top, disp_bottom) = self.disparity.data.split_at_mut(mid * w);
        let (fwd, bwd) = (&mut self.forward, &mut self.backward);
        let row = w * d;
        rayon::join(
            || {
                for y in 0..mid {
                    let out = &mut stored_top[y * row..(y + 1) * row];
                    vertical_row(&params, fwd, cost_row(cost, y, w, d), y == 0, out);
                }
            },
            || {
                for y in (mid..h).rev() {
                    let o = (y - mid) * row;
                    let out = &mut stored_bottom[o..o + row];
                    vertical_row(&params, bwd, cost_row(cost, y, w, d), y == h - 1, out);
                }
            },
        );
        rayon::join(
            || {
                for y in mid..h {
                    let o = (y - mid) * row;
                    let other = &stored_bottom[o..o + row];
                    let out = &mut disp_bottom[(y - mid) * w..(y - mid + 1) * w];
                    let c = cost_row(cost, y, w, d);
                    horizontal_rows(&params, Runtime(d), fwd, c);
                    total_row(&params, fwd, c, y == 0, other);
                    select_row(
                        &params,
                        Runtime(d),
                        &fwd.total,
                        (&fwd.best, &fwd.neighbour_mask),
                        &mut fwd.right,
                        out,
                    );
                }
            },
            || {
                for y in (0..mid).rev() {
                    let other = &stored_top[y * row..(y + 1) * row];
                    let out = &mut disp_top[y * w..(y + 1) * w];
                    let c = cost_row(cost, y, w, d);
                    horizontal_rows(&params, Runtime(d), bwd, c);
                    total_row(&params, bwd, c, y == h - 1, other);
                    select_row(
                        &params,
                        Runtime(d),
                        &bwd.total,
                        (&bwd.best, &bwd.neighbour_mask),
                        &mut bwd.right,
                        out,
                    );
                }
            },
        );
    }

    /// Invalidates connected regions of similar disparity smaller than the configured size
    /// (4-connected, neighbours within `speckle_max_step_px`). Regions are labelled with
    /// union-find over horizontal runs: each row is split into runs of joined neighbours,
    /// and vertically joined pixels unite their runs. Bands of rows are labelled in parallel
    /// (a band's run ids start at its first pixel's index, so they never collide and stay
    /// ordered), then the bands' seams are united; the regions do not depend on the bands.
    fn remove_speckles(&mut self) {
        self.remove_speckles_in_bands(rayon::current_num_threads().clamp(1, SPECKLE_MAX_BANDS));
    }

    /// [`Self::remove_speckles`] with the rows cut into `bands` bands.
    fn remove_speckles_in_bands(&mut self, bands: usize) {
        use rayon::prelude::*;
        let max_size = self.config.speckle_max_pixels;
        if max_size == 0 {
            return;
        }
        let step = self.config.speckle_max_step_px;
        let (w, h) = (self.width, self.height);
        let joined = move |a: f32, b: f32| a >= 0.0 && b >= 0.0 && (a - b).abs() <= step;
        let band_rows = h.div_ceil(bands.max(1));
        let band = band_rows * w;
        let data = &mut self.disparity.data;
        let run = &mut self.speckle_run;
        let parent = &mut self.speckle_parent;
        let count = &mut self.speckle_count;
        let used: Vec<usize> = data
            .par_chunks(band)
            .zip(run.par_chunks_mut(band))
            .zip(parent.par_chunks_mut(band))
            .zip(count.par_chunks_mut(band))
            .enumerate()
            .map(|(b, (((data, run), parent), count))| {
                label_runs(data, w, (b * band) as u32, joined, run, parent, count)
            })
            .collect();
        // Seams: the first row of each band against the last row of the band above.
        for b in 1..used.len() {
            let o = b * band;
            let mut last_union = (NO_RUN, NO_RUN);
            for x in 0..w {
                if joined(data[o + x], data[o + x - w]) {
                    let pair = (run[o + x], run[o + x - w]);
                    if pair != last_union {
                        last_union = pair;
                        union_runs(parent, pair.0, pair.1);
                    }
                }
            }
        }
        // Region sizes: every root has a lower id than its runs, so one ascending pass adds
        // each run's pixels to its root (the root's own count is final by then), and a
        // second one flattens the parents.
        let ids = || {
            used.iter()
                .enumerate()
                .flat_map(move |(b, &n)| b * band..b * band + n)
        };
        for r in ids() {
            let root = find_run(parent, r as u32) as usize;
            if root != r {
                count[root] += count[r];
            }
        }
        for r in ids() {
            parent[r] = find_run(parent, r as u32);
        }
        let (parent, count) = (&*parent, &*count);
        data.par_chunks_mut(w)
            .zip(run.par_chunks(w))
            .for_each(|(data, run)| {
                for (d, &r) in data.iter_mut().zip(run) {
                    if r != NO_RUN && count[parent[r as usize] as usize] < max_size {
                        *d = INVALID_DISPARITY;
                    }
                }
            });
    }
}

/// Most bands the speckle labelling is split into (more threads than that gain little).
const SPECKLE_MAX_BANDS: usize = 16;

/// Labels the runs of one band of rows (`data`, whole rows of width `w`): `run` gets each
/// pixel's run id (`first_id` + index into `parent` / `count`), `parent` the band's
/// union-find forest (roots have the lowest id of their tree), `count` each run's own pixels.
/// Returns the number of runs.
fn label_runs(
    data: &[f32],
    w: usize,
    first_id: u32,
    joined: impl Fn(f32, f32) -> bool,
    run: &mut [u32],
    parent: &mut [u32],
    count: &mut [u32],
) -> usize {
    let mut runs: usize = 0;
    for y in 0..data.len() / w {
        let o = y * w;
        // The last (run, run above) pair united, to skip repeats along a run.
        let mut last_union = (NO_RUN, NO_RUN);
        for x in 0..w {
            let dv = data[o + x];
            if dv < 0.0 {
                run[o + x] = NO_RUN;
                continue;
            }
            let r = if x > 0 && joined(dv, data[o + x - 1]) {
                run[o + x - 1]
            } else {
                parent[runs] = runs as u32;
                count[runs] = 0;
                runs += 1;
                (runs - 1) as u32
            };
            run[o + x] = r;
            // Pixels of the run itself; regions are summed at the end.
            count[r as usize] += 1;
            if y > 0 && joined(dv, data[o + x - w]) {
                let above = run[o + x - w];
                if (r, above) != last_union {
                    last_union = (r, above);
                    union_runs(parent, r, above);
                }
            }
        }
    }
    // Local ids to the image's: parents and runs shift by the band's first id.
    for p in &mut parent[..runs] {
        *p += first_id;
    }
    for r in run.iter_mut().filter(|r| **r != NO_RUN) {
        *r += first_id;
    }
    runs
}

/// Marks a pixel without a speckle run.
const NO_RUN: u32 = u32::MAX;

/// Root of run `r`, halving the path on the way.
#[inline]
fn find_run(parent: &mut [u32], mut r: u32) -> u32 {
    while parent[r as usize] != r {
        let grand = parent[parent[r as usize] as usize];
        parent[r as usize] = grand;
        r = grand;
    }
    r
}

/// Unites the regions of runs `a` and `b`: the higher root joins the lower one, so a run's
/// root never has a higher id than the run.
#[inline]
fn union_runs(parent: &mut [u32], a: u32, b: u32) {
    let (ra, rb) = (find_run(parent, a), find_run(parent, b));
    parent[ra.max(rb) as usize] = ra.min(rb);
}

#[inline]
fn cost_row(cost: &[u8], y: usize, w: usize, d: usize) -> &[u8] {
    &cost[y * w * d..(y + 1) * w * d]
}

/// The number of disparities the per-pixel kernels run over: a constant for the common
/// ranges (their loops then have a known length: they unroll and lose their bounds checks
/// and remainders, ~10 % less time) or the matcher's range.
trait DisparityCount: Copy {
    fn get(self) -> usize;
}

/// A disparity range known at compile time.
#[derive(Debug, Clone, Copy)]
struct Fixed<const D: usize>;

impl<const D: usize> DisparityCount for Fixed<D> {
    #[inline(always)]
    fn get(self) -> usize {
        D
    }
}

/// A disparity range known at run time.
#[derive(Debug, Clone, Copy)]
struct Runtime(usize);

impl DisparityCount for Runtime {
    #[inline(always)]
    fn get(self) -> usize {
        self.0
    }
}

/// One strip of the one-pass schemes (see `aggregate_downward_and_select`): rows `y0` ..
/// `y0 + out.len() / W` into `out`, after the warm-up rows above.
fn downward_strip(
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
                &mut st.right,
                out,
            );
        }
    }
    st.cost = cost;
}

/// Rows of a strip of the one-pass schemes (see `aggregate_downward_and_select`).
const STRIP_ROWS: usize = 256;
/// Rows above a strip that its downward paths run through first: far enough that a
/// path's start (zeros) is forgotten almost everywhere (OpenCV overlaps its stripes by a
/// tenth of a stripe and the window).
const STRIP_WARM_UP_ROWS: usize = 32;

/// How the census and the matching costs are computed: the Hamming distances are a third
/// of the one-pass aggregation's time with one scalar `popcnt` per cost; AVX-512's
/// `vpopcntq` counts eight at once, and the census's row loops run 64 pixels wide.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum CostKernel {
    /// Portable code (x86-64-v2: one `popcnt` per cost).
    Portable,
    /// The same code compiled for AVX-512 with VPOPCNTDQ, chosen when the CPU has it.
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

impl CostKernel {
    /// The fastest kernel this CPU runs.
    fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        if avx512::available() {
            return Self::Avx512;
        }
        Self::Portable
    }

    fn name(self) -> &'static str {
        match self {
            Self::Portable => "portable",
            #[cfg(target_arch = "x86_64")]
            Self::Avx512 => "avx512-vpopcntdq",
        }
    }

    /// One row of the census transform (see [`census_row`]).
    #[inline(always)]
    fn census_row<P: CensusPixel>(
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
        }
    }

    /// The matching costs of one row (see [`costs_of_row`]).
    #[inline(always)]
    fn costs_of_row(self, left: &[u64], right: &[u64], d: impl DisparityCount, out: &mut [u8]) {
        match self {
            Self::Portable => costs_of_row(left, right, d, out),
            #[cfg(target_arch = "x86_64")]
            Self::Avx512 => avx512::costs_of_row(left, right, d, out),
        }
    }
}

/// The census and cost kernels compiled for AVX-512 with VPOPCNTDQ (Ice Lake, Sapphire
/// Rapids, Zen 4 and later): the plain loops of [`census_row`] and [`costs_of_row`], which
/// the compiler then vectorises 512 bits wide, the costs with `vpopcntq`.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod avx512 {
    use super::{CensusPixel, DisparityCount};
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

    /// [`super::census_row`] on a CPU with the features of [`available`].
    #[inline(always)]
    pub(super) fn census_row<P: CensusPixel>(
        img: &[P],
        w: usize,
        h: usize,
        y: usize,
        words: &mut [P::Word],
        row: &mut [u64],
    ) {
        // SAFETY: as in `costs_of_row`.
        unsafe { census_row_avx512(img, w, h, y, words, row) }
    }

    #[target_feature(enable = "avx2,avx512f,avx512bw,avx512vl,avx512vpopcntdq,avx512vbmi")]
    fn census_row_avx512<P: CensusPixel>(
        img: &[P],
        w: usize,
        h: usize,
        y: usize,
        words: &mut [P::Word],
        row: &mut [u64],
    ) {
        super::census_row(img, w, h, y, words, row);
    }

    /// Disparities per 512-bit register of costs.
    const GROUP: usize = 64;

    /// The costs of 64 disparities at a time: eight registers of eight Hamming distances
    /// (`vpopcntq`) merged into one by shifts (disparity 8k + j lands in byte 8j + k), put
    /// in order by one byte permutation and stored at once. Storing the eight registers'
    /// low bytes one by one (`vpmovqb`, what the compiler makes of the plain loop) took
    /// twice as long.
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

/// The matching costs of one row (W × D) from the census rows of both images: the Hamming
/// distance of the signatures of left pixel x and right pixel x − d.
#[inline(always)]
fn costs_of_row(left: &[u64], right: &[u64], d: impl DisparityCount, out: &mut [u8]) {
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
fn hamming_distances(left: u64, right: &[u64], out: &mut [u8]) {
    for (c, &r) in out.iter_mut().zip(right) {
        *c = (left ^ r).count_ones() as u8;
    }
}

/// The costs of a pixel that sees only `right.len()` disparities (the rest are beyond the
/// right image's left edge: [`COST_OUT_OF_VIEW`]).
#[inline(always)]
fn costs_near_left_edge(left: u64, right: &[u64], out: &mut [u8]) {
    let reach = right.len();
    hamming_distances(left, right, &mut out[..reach]);
    out[reach..].fill(COST_OUT_OF_VIEW);
}

/// Rows per band of the census transform (each band reuses one row of words).
const CENSUS_BAND_ROWS: usize = 16;
/// Comparison bits of the 9×7 census window (all but the centre).
const CENSUS_BITS: usize = (2 * CENSUS_HALF_W + 1) * (2 * CENSUS_HALF_H + 1) - 1;

/// A pixel type the census compares, and the words its comparison bits are gathered in:
/// words as wide as the pixels, so the row loops need no widening and run as many lanes
/// as the pixels fill.
trait CensusPixel: Copy + PartialOrd + Send + Sync {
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
fn census_transform<P: CensusPixel>(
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
fn census_pair<P: CensusPixel>(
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
fn census_row<P: CensusPixel>(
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

#[derive(Debug, Clone, Copy)]
struct SweepParams {
    width: usize,
    d: usize,
    p1: u8,
    p2: u8,
    diagonals: bool,
    uniqueness: u16,
    lr_max_diff: f32,
    kernel: CostKernel,
}

/// The other sweep's stored sums and the output row, when a row is selected.
type SelectTarget<'a> = Option<(&'a [i16], &'a mut [f32])>;

/// What a sweep does with a finished row's path sums.
enum RowSink<'a> {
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
fn path_cost(cost: u8, [lo, here, hi]: [u8; 3], p1: u8, cap: u8, prev_min: u8) -> u8 {
    cost + (here.min(lo.min(hi).saturating_add(p1)).min(cap) - prev_min)
}

/// One SGM path step over exactly `out.len()` disparities:
/// `out(d) = C(d) + min(prev(d), prev(d±1) + P1, min prev + P2) − min prev`, folded into the
/// pixel's sum `acc` (set when `START`, else added). `prev` is padded: `prev[0]` and
/// `prev[D + 1]` hold [`PATH_SENTINEL`], disparity `d` sits at `prev[d + 1]`, so the loop has
/// no edge cases and vectorises without a remainder. Returns `min_d out(d)`.
#[inline(always)]
fn path_step<const START: bool>(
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
fn path_pair_step<const ADD_OTHER: bool>(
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
fn sweep_row(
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
            &mut st.right,
            out,
        );
    }
}

/// The vertical path of one row (from the previous row's, a path starting from zeros on
/// the first row), written to `out` (W × D) as well as kept for the next row.
fn vertical_row(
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
fn horizontal_rows(p: &SweepParams, d: impl DisparityCount, st: &mut SweepState, cost: &[u8]) {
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
fn horizontal_rows_portable(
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
                let jump = _mm_adds_epu8(_mm_min_epu8(lo, hi), p1);
                let best = _mm_min_epu8(_mm_min_epu8(here, jump), cap);
                let v = _mm_add_epi8(load(&cost[k * LANES..]), _mm_sub_epi8(best, prev_min));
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
                let (lo, here, hi) = (load(&pv[o..]), load(&pv[o + 1..]), load(&pv[o + 2..]));
                let jump = _mm_adds_epu8(_mm_min_epu8(lo, hi), p1);
                let best = _mm_min_epu8(_mm_min_epu8(here, jump), cap);
                let v = _mm_add_epi8(load(&c[o..]), _mm_sub_epi8(best, prev_min));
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
fn total_row(p: &SweepParams, st: &mut SweepState, cost: &[u8], first_row: bool, other: &[u8]) {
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
fn downward_row<const SUM: bool>(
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
fn downward_row_portable<const SUM: bool>(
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
fn path_steps_sum<const P: usize, const SUM: bool>(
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
fn sum_and_pack<const K: usize, const P: usize>(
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
fn path_step_copy(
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
fn path_step_total(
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

/// Winner-take-all with uniqueness, sub-pixel parabola and left-right check for one row:
/// [`select_pixel`] for each pixel, then [`check_row`]. `total` holds the row's packed
/// aggregated costs ([`pack_cost`]), `pixel_min` each pixel's minimum of them (over all D;
/// near the left edge, where only the first x + 1 disparities are in view, it is found
/// again here).
fn select_row(
    p: &SweepParams,
    d: impl DisparityCount,
    total: &[u16],
    (pixel_min, neighbour_mask): (&[u16], &[u16]),
    right: &mut [i32],
    out: &mut [f32],
) {
    let d = d.get();
    right.fill(i32::MAX);
    for (x, o) in out.iter_mut().enumerate() {
        let s = &total[x * d..(x + 1) * d];
        *o = select_pixel(p, d, x, s, pixel_min[x], neighbour_mask, right);
    }
    check_row(p, right, out);
}

/// Winner-take-all of pixel `x` from its packed aggregated costs `s`: the sub-pixel
/// disparity, or [`INVALID_DISPARITY`] when the uniqueness test fails. Also enters the
/// winner into `right`, the right image's best match per pixel (packed as
/// `cost << DISPARITY_BITS | d`), for [`check_row`]: the right image's disparity comes from
/// the left winners (as OpenCV's SGBM does): the right pixel x − d keeps the cheapest left
/// pixel that chose it. That is O(W) per row instead of a second O(W·D) search.
#[inline(always)]
fn select_pixel(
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

/// The left-right check and the border rule over a row of [`select_pixel`] results.
#[inline(always)]
fn check_row(p: &SweepParams, right: &[i32], out: &mut [f32]) {
    let width = out.len();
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
            r != i32::MAX && ((r & DISPARITY_MASK) as f32 - disp).abs() <= p.lr_max_diff + 0.5
        };
        if !consistent {
            *o = INVALID_DISPARITY;
        }
    }
}

/// Lanes of the per-pixel searches: fixed-size chunks that the compiler keeps in vector
/// registers (every full disparity range is a multiple of 16).
const LANES: usize = 16;

/// Disparities per chunk of packed costs: the index within a chunk takes the low 6 bits.
const WTA_CHUNK: usize = 64;
const WTA_INDEX_BITS: u32 = 6;
/// Largest aggregated cost a packed cost holds (the 10 bits above the index): three or
/// four paths never exceed it (4 × 255); with five or eight, costs above it saturate, and a
/// pixel whose best cost does is left without disparity.
const WTA_MAX_COST: u16 = (1 << (16 - WTA_INDEX_BITS)) - 1;
/// A disparity no pixel has: `masked_min` with it skips nothing but the out-of-view ones.
const NO_DISPARITY: usize = 1 << 15;

/// An aggregated cost packed with its disparity's index within its chunk of 64,
/// `min(cost, 1023) << 6 | d & 63`: one unsigned minimum over packed costs finds the
/// cheapest disparity's cost and index, the first among equal costs in a chunk.
#[inline(always)]
fn pack_cost(sum: i16, chunk_index: u16) -> u16 {
    ((sum as u16).min(WTA_MAX_COST) << WTA_INDEX_BITS) | chunk_index
}

/// Minimum of a pixel's packed costs `s` (D of them, a multiple of 16) among the first
/// `reach` (the disparities in view near the left edge) away from disparity `skip` and
/// its neighbours (`u16::MAX` when nothing is left).
#[inline(always)]
fn masked_min(s: &[u16], skip: usize, reach: usize) -> u16 {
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A random-dot pair with a known constant disparity.
    fn shifted_pair(w: u32, h: u32, shift: usize) -> (GrayImage, GrayImage) {
        let mut seed = 12345u32;
        let mut rnd = || {
            seed ^= seed << 13;
            seed ^= seed >> 17;
            seed ^= seed << 5;
            (seed >> 16) as u16
        };
        let wide = w as usize + shift;
        let base: Vec<u16> = (0..wide * h as usize).map(|_| rnd()).collect();
        let mut l = Vec::new();
        let mut r = Vec::new();
        for y in 0..h as usize {
            for x in 0..w as usize {
                l.push(base[y * wide + x]);
                // left x sees scene point x; right sees it at x - shift.
                r.push(base[y * wide + x + shift]);
            }
        }
        (
            GrayImage::from_vec(w, h, l).expect("size"),
            GrayImage::from_vec(w, h, r).expect("size"),
        )
    }

    #[test]
    fn recovers_constant_shift() -> Result<(), StereoError> {
        let (l, r) = shifted_pair(160, 60, 9);
        let mut m = StereoMatcher::new(
            160,
            60,
            StereoConfig {
                max_disparity: 32,
                ..Default::default()
            },
        )?;
        let disp = m.disparity_from_stereo(&l, &r)?;
        let mut good = 0;
        let mut valid = 0;
        for v in 0..60 {
            for u in 40..160 {
                if let Some(d) = disp.get(u, v) {
                    valid += 1;
                    if (d - 9.0).abs() < 0.5 {
                        good += 1;
                    }
                }
            }
        }
        assert!(valid > 120 * 60 * 9 / 10, "valid {valid}");
        assert!(good as f64 > 0.99 * valid as f64, "good {good} of {valid}");
        Ok(())
    }

    /// A random-dot pair (150 × 40) with a slanted step in disparity: 7 px left of the
    /// step (x < 60 + y), 12 px right of it, so that every path matters; with `eight_bit`
    /// the dots are 8-bit values scaled to 16 bits (the 8-bit census).
    fn step_pair(eight_bit: bool) -> (GrayImage, GrayImage) {
        let (w, h) = (150usize, 40usize);
        let (l, _) = shifted_pair(w as u32 + 12, h as u32, 0);
        let scene: Vec<u16> = l
            .pixels()
            .iter()
            .map(|&p| if eight_bit { (p >> 8) * 257 } else { p })
            .collect();
        let left: Vec<u16> = (0..h)
            .flat_map(|y| scene[y * (w + 12)..y * (w + 12) + w].iter().copied())
            .collect();
        // Right pixel x sees the scene point of left pixel x + d.
        let right: Vec<u16> = (0..h)
            .flat_map(|y| (0..w).map(move |x| (y, x)))
            .map(|(y, x)| scene[y * (w + 12) + x + if x < 60 + y { 7 } else { 12 }])
            .collect();
        (
            GrayImage::from_vec(w as u32, h as u32, left).expect("size"),
            GrayImage::from_vec(w as u32, h as u32, right).expect("size"),
        )
    }

    #[test]
    fn every_scheme_finds_the_step() -> Result<(), StereoError> {
        for eight_bit in [false, true] {
            let (l, r) = step_pair(eight_bit);
            for paths in [
                SgmPaths::Three,
                SgmPaths::Five,
                SgmPaths::Four,
                SgmPaths::Eight,
            ] {
                let config = StereoConfig {
                    max_disparity: 32,
                    paths,
                    ..Default::default()
                };
                let mut m = StereoMatcher::new(150, 40, config)?;
                let disp = m.disparity_from_stereo(&l, &r)?;
                // Right of the left margin (the first 12 columns see no match), away from
                // the step's occlusion: the true disparity within half a pixel (all four
                // schemes: 95-96 % of the valid pixels).
                let (mut good, mut valid, mut total) = (0, 0, 0);
                for v in 0..40u32 {
                    for u in 16..150u32 {
                        let step = 60 + v;
                        if u + 14 > step && u < step + 2 {
                            continue;
                        }
                        total += 1;
                        let truth = if u < step { 7.0 } else { 12.0 };
                        if let Some(d) = disp.get(u, v) {
                            valid += 1;
                            good += usize::from((d - truth).abs() < 0.5);
                        }
                    }
                }
                assert!(
                    valid * 10 > total * 9 && good * 100 > valid * 94,
                    "{paths:?} (8-bit {eight_bit}): {good} good of {valid} valid, {total} pixels"
                );
            }
        }
        Ok(())
    }

    #[test]
    fn matches_need_both_census_windows_inside() -> Result<(), StereoError> {
        // Constant shift 9: left pixel x matches right pixel x − 9. No disparity where
        // either window is clamped (x < 4 + 9, or within 4 px of the right edge); found
        // just inside.
        let (l, r) = shifted_pair(160, 60, 9);
        let config = StereoConfig {
            max_disparity: 32,
            ..Default::default()
        };
        let mut m = StereoMatcher::new(160, 60, config)?;
        let disp = m.disparity_from_stereo(&l, &r)?;
        for v in 4..56 {
            for u in (0..13).chain(156..160) {
                assert_eq!(disp.get(u, v), None, "({u}, {v})");
            }
        }
        let inside = (4..56).filter(|&v| disp.get(14, v).is_some()).count();
        assert!(inside > 40, "{inside} rows matched at u = 14");
        Ok(())
    }

    #[test]
    fn four_path_schemes_agree() -> Result<(), StereoError> {
        let (w, h) = (150usize, 40usize);
        let (l, right) = step_pair(false);
        let config = StereoConfig {
            max_disparity: 32,
            paths: SgmPaths::Four,
            ..Default::default()
        };
        let mut m = StereoMatcher::new(w as u32, h as u32, config)?;
        let four = m.disparity_from_stereo(&l, &right)?.clone();
        m.stored = vec![0; w * h * 32];
        m.aggregate_sums_and_select(false);
        let sums = m.disparity.clone();
        // The filters after the selection run in `disparity_from_stereo` only; compare the
        // selections (the four-path result before its filters equals `sums`).
        m.aggregate_four_and_select();
        assert_eq!(m.disparity.values(), sums.values());
        // Not a vacuous comparison: both disparities are found.
        let near = |v: f32| {
            sums.values()
                .iter()
                .filter(|&&d| (d - v).abs() < 0.5)
                .count()
        };
        assert!(
            near(7.0) > 1000 && near(12.0) > 1000,
            "{} {}",
            near(7.0),
            near(12.0)
        );
        assert!(four.valid_fraction() > 0.3, "{}", four.valid_fraction());
        Ok(())
    }

    #[test]
    fn rejects_wrong_size_and_bad_config() {
        assert!(
            StereoMatcher::new(
                100,
                50,
                StereoConfig {
                    max_disparity: 20,
                    ..Default::default()
                }
            )
            .is_err()
        );
        assert!(
            StereoMatcher::new(
                100,
                50,
                StereoConfig {
                    p1: 50,
                    p2: 40,
                    ..Default::default()
                }
            )
            .is_err()
        );
        // One path's cost must fit a u8 lane: P2 = 192 would overflow it, 191 does not.
        let with_p2 = |p2| {
            StereoMatcher::new(
                100,
                50,
                StereoConfig {
                    max_disparity: 32,
                    p2,
                    ..Default::default()
                },
            )
        };
        assert!(matches!(
            with_p2(MAX_P2 + 1),
            Err(StereoError::Penalties { p2: 192, .. })
        ));
        assert!(with_p2(MAX_P2).is_ok());
        // Packed winners hold disparities below 1024.
        assert!(matches!(
            StereoMatcher::new(
                2000,
                50,
                StereoConfig {
                    max_disparity: 1040,
                    ..Default::default()
                }
            ),
            Err(StereoError::Range { .. })
        ));
        let mut m = StereoMatcher::new(
            100,
            50,
            StereoConfig {
                max_disparity: 32,
                ..Default::default()
            },
        )
        .expect("valid");
        let a = GrayImage::from_vec(100, 50, vec![0; 5000]).expect("size");
        let b = GrayImage::from_vec(90, 50, vec![0; 4500]).expect("size");
        let err = m.disparity_from_stereo(&a, &b).expect_err("size mismatch");
        assert!(err.to_string().contains("right image is 90x50"), "{err}");
    }

    #[test]
    fn textureless_pair_is_marked_invalid() -> Result<(), StereoError> {
        let img = GrayImage::from_vec(120, 40, vec![30000; 4800]).expect("size");
        let mut m = StereoMatcher::new(
            120,
            40,
            StereoConfig {
                max_disparity: 32,
                ..Default::default()
            },
        )?;
        let disp = m.disparity_from_stereo(&img, &img)?;
        assert!(disp.valid_fraction() < 0.01, "{}", disp.valid_fraction());
        Ok(())
    }

    #[test]
    fn speckles_are_whole_regions() -> Result<(), StereoError> {
        let (w, h) = (40usize, 20usize);
        let mut m = StereoMatcher::new(
            w as u32,
            h as u32,
            StereoConfig {
                max_disparity: 16,
                speckle_max_pixels: 20,
                speckle_max_step_px: 1.0,
                ..Default::default()
            },
        )?;
        let mut data = vec![INVALID_DISPARITY; w * h];
        // A U of 10 + 10 + 4 = 24 pixels whose arms (12 and 12 with the bottom's corners)
        // meet only in the bottom row: one region, kept.
        for y in 0..10 {
            data[y * w + 2] = 5.0;
            data[y * w + 5] = 5.5;
        }
        for x in 2..=5 {
            data[10 * w + x] = 5.0 + 0.1 * x as f32;
        }
        // An island of 6 pixels: removed.
        for x in 20..26 {
            data[3 * w + x] = 9.0;
        }
        // Two touching rows of 15 whose values differ by 3 px: two regions of 15, removed
        // (as one region of 30 they would stay).
        for x in 10..25 {
            data[15 * w + x] = 2.0;
            data[16 * w + x] = 5.0;
        }
        m.disparity.data.copy_from_slice(&data);
        m.remove_speckles();
        let out = m.disparity.values();
        assert_eq!(out[2], 5.0, "U arm kept");
        assert_eq!(out[9 * w + 5], 5.5, "other U arm kept");
        assert_eq!(out[10 * w + 3], 5.0 + 0.3, "U bottom kept");
        assert_eq!(out[3 * w + 22], INVALID_DISPARITY, "island removed");
        assert_eq!(out[15 * w + 12], INVALID_DISPARITY, "step splits regions");
        assert_eq!(out[16 * w + 12], INVALID_DISPARITY, "step splits regions");
        let kept = out.iter().filter(|&&d| d >= 0.0).count();
        assert_eq!(kept, 24, "exactly the U survives");
        Ok(())
    }

    /// A xorshift64 sequence from `seed` (test data without a dependency).
    fn xorshift(mut state: u64) -> impl FnMut() -> u64 {
        move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        }
    }

    /// A sweep state with every buffer the kernel comparisons touch.
    const ROW_TEST_BUFFERS: SweepBuffers = SweepBuffers {
        diagonals: false,
        sums: false,
        row_costs: true,
    };

    /// Path parameters of a three-path row of `w` pixels, `d` disparities.
    fn row_params(w: usize, d: usize, p1: u8, p2: u8) -> SweepParams {
        SweepParams {
            width: w,
            d,
            p1,
            p2,
            diagonals: false,
            uniqueness: 10,
            lr_max_diff: 1.0,
            kernel: CostKernel::Portable,
        }
    }

    /// Both cost kernels give every pixel's Hamming distances against the right pixel
    /// x − d (stored mirrored) and the out-of-view cost beyond the image's left edge. On a
    /// CPU without AVX-512 VPOPCNTDQ both runs take the portable kernel.
    #[test]
    fn cost_kernels_match_the_definition() {
        let w = 300;
        let mut random = xorshift(0x9e37_79b9_7f4a_7c15);
        let mut next = move || random() & ((1 << CENSUS_BITS) - 1);
        let left: Vec<u64> = (0..w).map(|_| next()).collect();
        let right: Vec<u64> = (0..w).map(|_| next()).collect();
        let mirrored: Vec<u64> = right.iter().rev().copied().collect();
        for kernel in [CostKernel::Portable, CostKernel::detect()] {
            // Whole registers of 64 (64, 128), a remainder (80), none whole (48).
            for d in [64, 128, 80, 48] {
                let mut out = vec![0u8; w * d];
                match d {
                    64 => kernel.costs_of_row(&left, &mirrored, Fixed::<64>, &mut out),
                    128 => kernel.costs_of_row(&left, &mirrored, Fixed::<128>, &mut out),
                    _ => kernel.costs_of_row(&left, &mirrored, Runtime(d), &mut out),
                }
                for x in 0..w {
                    for k in 0..d {
                        let want = match x.checked_sub(k) {
                            Some(xr) => (left[x] ^ right[xr]).count_ones() as u8,
                            None => COST_OUT_OF_VIEW,
                        };
                        assert_eq!(out[x * d + k], want, "{kernel:?}, D {d}, x {x}, d {k}");
                    }
                }
            }
        }
    }

    /// The SSE horizontal paths equal the portable ones, lane for lane, on random costs
    /// (every cost 0..=64 as the census gives, with P1 and P2 at the extremes).
    #[test]
    fn horizontal_path_kernels_agree() {
        let w = 97;
        let mut next = xorshift(0x2545_f491_4f6c_dd1d);
        for (d, p1, p2) in [
            (64, 7, 86),
            (128, 1, 2),
            (48, 30, MAX_P2 as u8),
            (16, 5, 40),
        ] {
            let cost: Vec<u8> = (0..w * d).map(|_| (next() % 65) as u8).collect();
            let p = row_params(w, d, p1, p2);
            let mut portable = SweepState::new(w, d, ROW_TEST_BUFFERS);
            horizontal_rows_portable(&p, Runtime(d), &mut portable, &cost);
            let mut chosen = SweepState::new(w, d, ROW_TEST_BUFFERS);
            match d {
                64 => horizontal_rows(&p, Fixed::<64>, &mut chosen, &cost),
                128 => horizontal_rows(&p, Fixed::<128>, &mut chosen, &cost),
                _ => horizontal_rows(&p, Runtime(d), &mut chosen, &cost),
            }
            assert_eq!(chosen.left_to_right, portable.left_to_right, "D {d}");
            assert_eq!(chosen.right_to_left, portable.right_to_left, "D {d}");
            // Not all costs the same: the paths did aggregate.
            assert_ne!(portable.left_to_right[w * d - d..], cost[w * d - d..]);
        }
    }

    /// The SSE downward path with its packed sums equals the portable one over a few rows
    /// (the first from zeros), with and without the sum.
    #[test]
    fn downward_path_kernels_agree() {
        let w = 61;
        let mut random = xorshift(0x6a09_e667_f3bc_c909);
        let mut next = move |below: u64| (random() % below) as u8;
        for (d, p1, p2) in [(64, 7, 86), (128, 1, 2), (48, 30, MAX_P2 as u8)] {
            let p = row_params(w, d, p1, p2);
            let (mut portable, mut chosen) = (
                SweepState::new(w, d, ROW_TEST_BUFFERS),
                SweepState::new(w, d, ROW_TEST_BUFFERS),
            );
            for row in 0..4 {
                let cost: Vec<u8> = (0..w * d).map(|_| next(65)).collect();
                let path_max = 65 + u64::from(p2);
                let l2r: Vec<u8> = (0..w * d).map(|_| next(path_max)).collect();
                let r2l: Vec<u8> = (0..w * d).map(|_| next(path_max)).collect();
                for st in [&mut portable, &mut chosen] {
                    st.left_to_right.clone_from(&l2r);
                    st.right_to_left.clone_from(&r2l);
                }
                let first = row == 0;
                if row == 2 {
                    downward_row_portable::<false>(&p, Runtime(d), &mut portable, &cost, first);
                    downward_row::<false>(&p, Runtime(d), &mut chosen, &cost, first);
                } else {
                    downward_row_portable::<true>(&p, Runtime(d), &mut portable, &cost, first);
                    match d {
                        64 => downward_row::<true>(&p, Fixed::<64>, &mut chosen, &cost, first),
                        128 => downward_row::<true>(&p, Fixed::<128>, &mut chosen, &cost, first),
                        _ => downward_row::<true>(&p, Runtime(d), &mut chosen, &cost, first),
                    }
                    assert_eq!(chosen.total, portable.total, "D {d}, row {row}");
                    assert_eq!(chosen.best, portable.best, "D {d}, row {row}");
                }
                assert_eq!(chosen.prev[0], portable.prev[0], "D {d}, row {row}");
                assert_eq!(chosen.prev_min[0], portable.prev_min[0], "D {d}, row {row}");
            }
        }
    }

    #[test]
    fn eight_bit_census_matches_sixteen_bit() {
        // Same comparisons in either lane width: every Hamming distance agrees (the bit
        // orders differ), interior and border pixels alike.
        let (w, h) = (37usize, 21usize);
        let (l, _) = shifted_pair(w as u32, h as u32, 0);
        let img8: Vec<u8> = l.pixels().iter().map(|&p| (p >> 8) as u8).collect();
        let img16: Vec<u16> = img8.iter().map(|&p| u16::from(p) * 257).collect();
        let mut sig8 = vec![0u64; w * h];
        let mut sig16 = vec![0u64; w * h];
        let bands = h.div_ceil(CENSUS_BAND_ROWS);
        let mut words8 = vec![0u8; bands * <u8 as CensusPixel>::GROUPS * w];
        let mut words16 = vec![0u16; bands * <u16 as CensusPixel>::GROUPS * w];
        // The 8-bit census in the kernel this CPU runs, the 16-bit one in both.
        let kernel = CostKernel::detect();
        census_transform(kernel, &img8, w, h, false, &mut words8, &mut sig8);
        census_transform(kernel, &img16, w, h, false, &mut words16, &mut sig16);
        let mut portable16 = vec![0u64; w * h];
        let portable = CostKernel::Portable;
        census_transform(portable, &img16, w, h, false, &mut words16, &mut portable16);
        assert_eq!(sig16, portable16);
        let mut differing = 0;
        for i in 0..w * h {
            assert_eq!(sig8[i].count_ones(), sig16[i].count_ones(), "pixel {i}");
            for j in [0, w / 2, w * h / 2, w * h - 1, (i * 7 + 3) % (w * h)] {
                let (a, b) = (
                    (sig8[i] ^ sig8[j]).count_ones(),
                    (sig16[i] ^ sig16[j]).count_ones(),
                );
                assert_eq!(a, b, "pixels {i} and {j}");
                differing += usize::from(a > 0);
            }
        }
        assert!(differing > 4 * w * h, "{differing} pairs differ");
    }

    #[test]
    fn speckle_bands_match_a_flood_fill() -> Result<(), StereoError> {
        // Random blobs of a few disparity levels with holes: many regions of all sizes,
        // most of them crossing the bands' seams.
        let (w, h) = (64usize, 45usize);
        let mut seed = 99u32;
        let mut rnd = move || {
            seed ^= seed << 13;
            seed ^= seed >> 17;
            seed ^= seed << 5;
            seed
        };
        // Blocks of 4 × 3 pixels (12: at the size limit) at one of four levels, of which
        // two are joined (0.5 px apart), with one pixel in eight missing.
        let levels = [0.0, 0.5, 2.0, 4.0];
        let block: Vec<f32> = (0..(w / 4) * (h / 3))
            .map(|_| levels[(rnd() % 4) as usize])
            .collect();
        let data: Vec<f32> = (0..w * h)
            .map(|i| match rnd() % 8 {
                0 => INVALID_DISPARITY,
                _ => block[(i / w / 3) * (w / 4) + (i % w) / 4] + 10.0,
            })
            .collect();
        let config = StereoConfig {
            max_disparity: 16,
            speckle_max_pixels: 12,
            speckle_max_step_px: 1.0,
            ..Default::default()
        };
        // Reference: 4-connected flood fill.
        let mut expected = data.clone();
        let mut seen = vec![false; w * h];
        for start in 0..w * h {
            if seen[start] || data[start] < 0.0 {
                continue;
            }
            let (mut region, mut stack) = (vec![start], vec![start]);
            seen[start] = true;
            while let Some(i) = stack.pop() {
                let (x, y) = (i % w, i / w);
                let mut near = Vec::new();
                if x > 0 {
                    near.push(i - 1);
                }
                if x + 1 < w {
                    near.push(i + 1);
                }
                if y > 0 {
                    near.push(i - w);
                }
                if y + 1 < h {
                    near.push(i + w);
                }
                for j in near {
                    if !seen[j] && data[j] >= 0.0 && (data[j] - data[i]).abs() <= 1.0 {
                        seen[j] = true;
                        region.push(j);
                        stack.push(j);
                    }
                }
            }
            if region.len() < 12 {
                for i in region {
                    expected[i] = INVALID_DISPARITY;
                }
            }
        }
        let removed = data.iter().zip(&expected).filter(|(a, b)| a != b).count();
        assert!(
            removed > 200 && removed < w * h / 2,
            "{removed} pixels removed"
        );
        for bands in [1, 2, 3, 7, 45] {
            let mut m = StereoMatcher::new(w as u32, h as u32, config.clone())?;
            m.disparity.data.copy_from_slice(&data);
            m.remove_speckles_in_bands(bands);
            let wrong = (m.disparity.values().iter())
                .zip(&expected)
                .filter(|(a, b)| a != b)
                .count();
            assert_eq!(wrong, 0, "{bands} bands: pixels unlike the flood fill");
        }
        Ok(())
    }
}
