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
//! of one); on one with AVX2 only, the census does. On x86-64 the horizontal paths and the three-path scheme's downward path with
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
//!
//! Layout: this file holds the configuration, the matcher and its per-frame steps and
//! filters; `census` (step 1), `cost` (step 2 and the run-time kernel choice), `sgm`
//! (step 3), `select` (step 4 but the speckles), `speckle`; `tests`.

use crate::image::GrayImage;

mod census;
mod cost;
mod select;
mod sgm;
mod speckle;
#[cfg(test)]
mod tests;

use census::*;
use cost::*;
use select::*;
use sgm::*;
use speckle::*;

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

/// Whether a raw disparity value is a disparity (not negative, not NaN).
#[inline]
pub fn is_valid_disparity(d: f32) -> bool {
    d >= 0.0
}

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
    /// In a pipeline config file this is derived (`[robot]`, `max_disparity`): setting it
    /// there is an error.
    #[serde(deserialize_with = "crate::pipeline::derived_field", skip_serializing)]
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

/// The first column of a `width`-pixel row that searches all `d` disparities: the largest,
/// d − 1, has both census windows inside from this column on.
fn full_range_column(d: usize, width: usize) -> usize {
    (d - 1 + CENSUS_HALF_W).min(width)
}

/// A disparity image: `f32` pixels, [`INVALID_DISPARITY`] where there is none.
#[derive(Debug, Clone, PartialEq)]
pub struct DisparityImage {
    width: u32,
    height: u32,
    data: Vec<f32>,
    /// The first column whose match searched the whole disparity range (see
    /// [`Self::full_range_from_u`]).
    full_range_from_u: u32,
}

impl DisparityImage {
    /// An image with every pixel invalid.
    pub fn new_invalid(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            data: vec![INVALID_DISPARITY; width as usize * height as usize],
            full_range_from_u: 0,
        }
    }

    /// An image from raw values (negative = invalid), every column searched over the whole
    /// range (a ground-truth or externally computed image).
    pub fn from_vec(width: u32, height: u32, data: Vec<f32>) -> Option<Self> {
        (data.len() == width as usize * height as usize).then_some(Self {
            width,
            height,
            data,
            full_range_from_u: 0,
        })
    }

    /// The first column whose match searched the whole disparity range. Left of it the
    /// right image ends before the range does: at column u only disparities up to
    /// u − 4 (the census window's half-width) have both census windows inside, so a surface nearer than
    /// that (a box at the left edge of the view) cannot be found there, and a match that
    /// passes the checks anyway is necessarily too far away. 0 for an image that comes
    /// with no such limit.
    pub fn full_range_from_u(&self) -> u32 {
        self.full_range_from_u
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
        is_valid_disparity(d).then_some(d)
    }

    /// This image, computed on images binned `n` × `n`, at the full resolution in `out`
    /// (its size kept): each pixel takes its block's disparity in full-resolution pixels
    /// (`n` × the value); pixels beyond the last whole block are invalid.
    pub fn upsample_into(&self, n: u32, out: &mut DisparityImage) {
        let scale = n.max(1) as f32;
        crate::binning::upsample_by_blocks(
            &self.data,
            self.width as usize,
            n.max(1) as usize,
            INVALID_DISPARITY,
            &mut out.data,
            out.width as usize,
            |d| {
                if d >= 0.0 {
                    d * scale
                } else {
                    INVALID_DISPARITY
                }
            },
        );
        out.full_range_from_u = self.full_range_from_u * n.max(1);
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
    /// Right-image largest winning disparity of the row (the occlusion rule, `check_row`).
    nearest: Vec<i32>,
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
            nearest: vec![0; width],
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
    /// With the one-pass schemes: one state per strip of `strip_rows` rows.
    strips: Vec<SweepState>,
    /// Rows of a strip of the one-pass schemes ([`strip_rows`]).
    strip_rows: usize,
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

impl StereoConfig {
    /// Checks the configuration for `width` × `height` images.
    fn check(&self, width: u32, height: u32) -> Result<(), StereoError> {
        if (width as usize) < 2 * CENSUS_HALF_W + 2 || (height as usize) < 2 * CENSUS_HALF_H + 2 {
            return Err(StereoError::TooSmall {
                width,
                height,
                window: "9x7",
            });
        }
        if self.max_disparity == 0
            || !self.max_disparity.is_multiple_of(16)
            || self.max_disparity >= width
            || self.max_disparity > 1 << DISPARITY_BITS
        {
            return Err(StereoError::Range {
                max_disparity: self.max_disparity,
                width,
            });
        }
        if self.p1 == 0 || self.p1 >= self.p2 || self.p2 > MAX_P2 {
            return Err(StereoError::Penalties {
                p1: self.p1,
                p2: self.p2,
            });
        }
        non_negative("lr_max_diff_px", self.lr_max_diff_px, "a finite value >= 0")?;
        non_negative(
            "speckle_max_step_px",
            self.speckle_max_step_px,
            "a finite value >= 0",
        )?;
        non_negative(
            "min_texture",
            self.min_texture,
            "a finite value >= 0 grey levels",
        )?;
        if self.uniqueness_percent > 100 {
            return Err(StereoError::Config {
                field: "uniqueness_percent",
                value: f64::from(self.uniqueness_percent),
                expected: "0 to 100",
            });
        }
        Ok(())
    }
}

/// `Ok` when `value` is finite and not negative; else the error naming `field`.
fn non_negative(
    field: &'static str,
    value: f32,
    expected: &'static str,
) -> Result<(), StereoError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(StereoError::Config {
            field,
            value: f64::from(value),
            expected,
        })
    }
}

/// Rows of a strip of the one-pass schemes for `h`-row images: [`STRIP_ROWS`], or half the
/// image when it has no more, so that a small image (a binned one: 240 rows for a 480-row
/// camera) still runs on two threads. Fixed by the image, never by the threads.
fn strip_rows(h: usize) -> usize {
    if h > STRIP_ROWS {
        STRIP_ROWS
    } else {
        h.div_ceil(2).max(1)
    }
}

/// The sweep states of the one-pass schemes: one per strip of [`strip_rows`] rows.
fn one_pass_strips(w: usize, h: usize, d: usize, paths: SgmPaths) -> Vec<SweepState> {
    let buffers = SweepBuffers {
        diagonals: paths == SgmPaths::Five,
        sums: false,
        row_costs: true,
    };
    (0..h.div_ceil(strip_rows(h)))
        .map(|_| SweepState::new(w, d, buffers))
        .collect()
}

impl StereoMatcher {
    /// A matcher for `width` × `height` images.
    pub fn new(width: u32, height: u32, config: StereoConfig) -> Result<Self, StereoError> {
        config.check(width, height)?;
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
            strip_rows: strip_rows(h),
            strips: if one_pass {
                one_pass_strips(w, h, d, config.paths)
            } else {
                Vec::new()
            },
            disparity: DisparityImage {
                full_range_from_u: full_range_column(d, w) as u32,
                ..DisparityImage::new_invalid(width, height)
            },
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

    /// The census signatures of the left and the right image of the last
    /// [`Self::disparity_from_stereo`] call (row-major, one per pixel; the right image's
    /// rows mirrored, its pixel x at width − 1 − x, as the matching costs read them).
    pub fn census(&self) -> [&[u64]; 2] {
        [&self.census_left, &self.census_right]
    }

    /// Time spent in each step of the last [`Self::disparity_from_stereo`] call.
    pub fn timing(&self) -> StereoTiming {
        self.timing
    }

    /// The census and matching-cost kernel this CPU runs: `"avx512-vpopcntdq"`,
    /// `"avx2-census"` or `"portable"`.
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
        if left.is_eight_bit() && right.is_eight_bit() {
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
    /// The image is cut into strips of [`strip_rows`] rows that run in parallel; a strip's
    /// downward paths start [`STRIP_WARM_UP_ROWS`] rows above it (costs and downward paths
    /// only, no selection), so they arrive with the image's content above the strip, as
    /// OpenCV's 3-way SGBM does with overlapping stripes. The strips are fixed by the
    /// image, so the result does not depend on the number of threads.
    fn aggregate_downward_and_select(&mut self, diagonals: bool) {
        use rayon::prelude::*;
        let w = self.width;
        let params = self.sweep_params(diagonals);
        let (cl, cr) = (&self.census_left, &self.census_right);
        let rows = self.strip_rows;
        self.disparity
            .data
            .par_chunks_mut(rows * w)
            .zip(self.strips.par_iter_mut())
            .enumerate()
            .for_each(|(s, (out, st))| {
                let census = (&cl[..], &cr[..]);
                // The common ranges get code of their own (see `DisparityCount`).
                let first = s * rows;
                match params.d {
                    32 => downward_strip(&params, Fixed::<32>, st, census, first, out),
                    64 => downward_strip(&params, Fixed::<64>, st, census, first, out),
                    80 => downward_strip(&params, Fixed::<80>, st, census, first, out),
                    96 => downward_strip(&params, Fixed::<96>, st, census, first, out),
                    128 => downward_strip(&params, Fixed::<128>, st, census, first, out),
                    d => downward_strip(&params, Runtime(d), st, census, first, out),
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
                        (&mut fwd.right, &mut fwd.nearest),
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
                        (&mut bwd.right, &mut bwd.nearest),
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
