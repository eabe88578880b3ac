//! The floor as the lowest large plane in front of the robot, found in clutter.
//!
//! The floor is a plane in (u, v, d) (see [`crate::geometry`]), so candidate floors are
//! fitted to (u, v, d) samples of the disparity image directly. On a real indoor image the
//! largest plane is often not the floor: a table top, a bed or a sofa seat fills the bottom
//! rows of a camera 1–2 m up, and a wall fills the view of a robot facing it. Two facts tell
//! the floor apart:
//!
//! - it is **lowest**: nothing the camera sees lies below it (a point beyond the floor along
//!   its ray would be underground), except through a drop or by mismatch, while a table
//!   top has the floor, the table's legs and every chair seat's front below it;
//! - a robot camera's floor is **plausible**: pitch, roll and height within the config's
//!   ranges, which rules out walls (pitch ≈ −90° + the camera's) and most furniture faces.
//!
//! So every hypothesis is scored `inliers − BELOW_WEIGHT · below` over a grid of samples,
//! and the best plausible one wins. Hypotheses come from RANSAC over *local* triples of
//! samples (a first sample anywhere, two more near it: a small surface is then as likely to
//! be hit as a large one, so a floor seen in 10 % of the image is still sampled), locally
//! optimised by least squares on their inliers (LO-RANSAC, Chum et al. 2003), and from the
//! seeds: the paper's row-histogram fit and the reference mount.
//!
//! The winner is refined by least squares over every second pixel of every second row
//! near it (three passes with a shrinking tolerance), which also gives the figures the
//! verdict rests on ([`super::FloorSupport`]).

use super::{FloorSupport, GroundConfig, plausible_mount};
use crate::camera::CameraModel;
use crate::geometry::FloorDisparityPlane;
use crate::stereo::DisparityImage;
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};

/// A sample is on the plane within this many pixels of disparity (or `INLIER_REL` of the
/// plane's disparity, whichever is larger): real matchers scatter ~0.5–1 px on floors.
const INLIER_PX: f64 = 1.0;
const INLIER_REL: f64 = 0.03;
/// A sample is below the plane when its disparity is smaller than the plane's by more than
/// this (or `BELOW_REL` of it): well outside the matcher's noise, so a true floor collects
/// only mismatches and drops.
const BELOW_PX: f64 = 3.0;
const BELOW_REL: f64 = 0.12;
/// Weight of a sample below the plane against one on it. Points below the floor are
/// impossible but for drops and mismatches; a table top has the whole floor below it.
const BELOW_WEIGHT: f64 = 2.0;
/// Samples of the search grid, scored for every hypothesis (a strided subset of the grid;
/// the winner is rescored on all).
const SCORING_SAMPLES: usize = 1500;
/// The second and third points of a hypothesis lie within this many grid steps of the
/// first.
const LOCAL_STEPS: i64 = 12;
/// Least-squares refits of a hypothesis that improves on the best (LO-RANSAC's local step).
const LOCAL_REFITS: usize = 2;
/// Tolerances of the dense refinement's three passes, pixels of disparity; the later ones
/// are also bounded by 3× the scatter of the pass before.
const PASS_TOLERANCE_PX: [f64; 3] = [1.5, 1.0, 0.75];
/// The least tolerance of a refinement pass, however small the scatter before it.
const LEAST_PASS_TOLERANCE_PX: f64 = 0.3;
/// Fewer refinement pixels (sampled) than this and the refinement is not trusted.
const MIN_DENSE_SAMPLES: usize = 100;
/// The dense refinement reads every `DENSE_STEP`-th pixel of every `DENSE_STEP`-th row.
pub(super) const DENSE_STEP: u32 = 2;

/// A (u, v, d) sample of the disparity image.
#[derive(Debug, Clone, Copy)]
struct Sample {
    u: f32,
    v: f32,
    d: f32,
    /// Grid column and row, for local sampling.
    col: u16,
    row: u16,
    /// Whether the match here searched the whole disparity range (see
    /// [`DisparityImage::full_range_from_u`]): only such samples count as below a plane.
    full_range: bool,
}

/// How a plane fits the samples.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(super) struct PlaneScore {
    pub inliers: usize,
    pub below: usize,
    /// Samples where the plane is in view (its disparity positive and searchable).
    pub in_view: usize,
}

impl PlaneScore {
    #[inline(always)]
    fn add(&mut self, fit: Fit) {
        self.in_view += usize::from(fit.in_view);
        self.inliers += usize::from(fit.inlier);
        self.below += usize::from(fit.below);
    }

    fn value(&self) -> f64 {
        self.inliers as f64 - BELOW_WEIGHT * self.below as f64
    }
}

/// The sampler's first state: any fixed non-zero value (xorshift), so that a run is
/// repeatable.
const RNG_SEED: u64 = 0x2545_f491_4f6c_dd1d;

/// The dense floor search with its buffers.
#[derive(Debug)]
pub(super) struct FloorSearch {
    step: u32,
    top_row: u32,
    bottom_row: u32,
    grid_cols: usize,
    grid_rows: usize,
    /// Grid cell → index into `samples`, or `u32::MAX`.
    grid: Vec<u32>,
    samples: Vec<Sample>,
    scoring: Vec<u32>,
    inliers: Vec<u32>,
    /// Support per image row and per column of the last refinement (sampled pixels).
    row_support: Vec<u32>,
    col_support: Vec<u32>,
    max_disparity: f64,
    rng: u64,
    /// The pixel tolerances above in this image's pixels: `INLIER_PX`, `BELOW_PX` and
    /// `PASS_TOLERANCE_PX` are given for full-resolution images and shrink with binning.
    tolerances: Tolerances,
}

/// The search's tolerances in the pixels of the image searched, pixels of disparity.
#[derive(Debug, Clone, Copy)]
struct Tolerances {
    inlier_px: f64,
    below_px: f64,
    pass_px: [f64; 3],
    /// Least tolerance of a refinement pass.
    least_pass_px: f64,
}

impl Tolerances {
    /// For images binned `binning` × `binning`. A pixel of disparity there is `binning`
    /// full-resolution pixels, so the same tolerances in full-resolution pixels keep two
    /// floor planes as far apart in depth as they were: with the tolerances in binned
    /// pixels, a plane 11° steeper than the `cycles` floor (34.6° against the 22.9° of a
    /// fit over its annotated floor, on images binned 2 × 2) took the floor's place.
    fn binned(binning: u32) -> Self {
        let k = f64::from(binning.max(1)).recip();
        Self {
            inlier_px: INLIER_PX * k,
            below_px: BELOW_PX * k,
            pass_px: PASS_TOLERANCE_PX.map(|t| t * k),
            least_pass_px: LEAST_PASS_TOLERANCE_PX * k,
        }
    }
}

/// The search's answer: the refined plane, its support and its score on the grid.
#[derive(Debug, Clone, Copy)]
pub(super) struct FloorFound {
    pub plane: FloorDisparityPlane,
    pub support: FloorSupport,
    /// The image row halfway through the support (counting its pixels from the bottom):
    /// rows grow downwards, so a larger row lies nearer the robot.
    pub median_row: f64,
}

impl FloorSearch {
    /// Where the sampler's random sequence stands (a calibrator's saved state).
    pub(super) fn rng_state(&self) -> u64 {
        self.rng
    }

    /// Goes on from a saved sequence; 0 (which xorshift never reaches) keeps the seed.
    pub(super) fn set_rng_state(&mut self, state: u64) {
        self.rng = if state == 0 { RNG_SEED } else { state };
    }

    /// A search over the disparity images of `camera`, which are binned `binning` ×
    /// `binning` (1: full resolution).
    pub fn new(config: &GroundConfig, camera: &CameraModel, binning: u32) -> Self {
        let (w, h) = (camera.width, camera.height);
        // About 160 samples across: ~14 000 on a 640×480 image's lower 3/4.
        let step = (w / 160).max(2);
        let top_row = (f64::from(h) * (1.0 - config.search_fraction)) as u32;
        let bottom_row = h.saturating_sub(1 + crate::stereo::CENSUS_MARGIN_ROWS);
        let grid_cols = w.div_ceil(step) as usize;
        let grid_rows = (bottom_row.saturating_sub(top_row) / step + 1) as usize;
        Self {
            step,
            top_row,
            bottom_row,
            grid_cols,
            grid_rows,
            grid: vec![u32::MAX; grid_cols * grid_rows],
            samples: Vec::with_capacity(grid_cols * grid_rows),
            scoring: Vec::with_capacity(SCORING_SAMPLES),
            inliers: Vec::with_capacity(grid_cols * grid_rows),
            row_support: vec![0; h as usize],
            col_support: vec![0; w as usize],
            max_disparity: f64::from(camera.disparity_range()),
            rng: RNG_SEED,
            tolerances: Tolerances::binned(binning),
        }
    }

    fn collect(&mut self, disparity: &DisparityImage) {
        self.samples.clear();
        self.grid.fill(u32::MAX);
        let full_from = disparity.full_range_from_u();
        for row in 0..self.grid_rows {
            let v = self.top_row + row as u32 * self.step;
            for col in 0..self.grid_cols {
                let u = col as u32 * self.step;
                if let Some(d) = disparity.get(u, v) {
                    self.grid[row * self.grid_cols + col] = self.samples.len() as u32;
                    self.samples.push(Sample {
                        u: u as f32,
                        v: v as f32,
                        d,
                        col: col as u16,
                        row: row as u16,
                        full_range: u >= full_from,
                    });
                }
            }
        }
        self.scoring.clear();
        let stride = self.samples.len().div_ceil(SCORING_SAMPLES).max(1);
        self.scoring
            .extend((0..self.samples.len()).step_by(stride).map(|i| i as u32));
    }

    fn next(&mut self) -> u64 {
        // xorshift64*: deterministic, so results repeat frame for frame.
        self.rng ^= self.rng >> 12;
        self.rng ^= self.rng << 25;
        self.rng ^= self.rng >> 27;
        self.rng.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 33
    }

    /// A sample within `LOCAL_STEPS` grid steps of `s`, if the cell drawn holds one.
    fn local_sample(&mut self, s: &Sample) -> Option<Sample> {
        let span = 2 * LOCAL_STEPS as u64 + 1;
        let dc = (self.next() % span) as i64 - LOCAL_STEPS;
        let dr = (self.next() % span) as i64 - LOCAL_STEPS;
        let (c, r) = (i64::from(s.col) + dc, i64::from(s.row) + dr);
        if c < 0 || r < 0 || c >= self.grid_cols as i64 || r >= self.grid_rows as i64 {
            return None;
        }
        let i = self.grid[r as usize * self.grid_cols + c as usize];
        (i != u32::MAX && (dc, dr) != (0, 0)).then(|| self.samples[i as usize])
    }

    /// How `plane` fits all the samples.
    fn score(&self, plane: &FloorDisparityPlane) -> PlaneScore {
        let mut score = PlaneScore::default();
        for s in &self.samples {
            score.add(self.fit(plane, s));
        }
        score
    }

    /// [`PlaneScore::value`] of `plane` on the samples of `subset` when it is above
    /// `floor`, else `None`, found as soon as it can no longer be: after each chunk of
    /// samples, a plane that would stay at or below `floor` even were every sample left an
    /// inlier is given up (most RANSAC hypotheses are, after a few chunks). The bound only
    /// adds to the inliers and leaves the below count as it is, both of which can only grow:
    /// the verdict is the full score's.
    fn value_above(
        &self,
        plane: &FloorDisparityPlane,
        subset: &[u32],
        floor: Option<f64>,
    ) -> Option<f64> {
        /// Samples between two looks at the bound.
        const CHUNK: usize = 128;
        let mut score = PlaneScore::default();
        for (k, chunk) in subset.chunks(CHUNK).enumerate() {
            for &i in chunk {
                score.add(self.fit(plane, &self.samples[i as usize]));
            }
            let left = subset.len().saturating_sub((k + 1) * CHUNK);
            let best_possible = PlaneScore {
                inliers: score.inliers + left,
                ..score
            };
            if floor.is_some_and(|f| best_possible.value() <= f) {
                return None;
            }
        }
        let value = score.value();
        (!floor.is_some_and(|f| value <= f)).then_some(value)
    }

    /// How sample `s` fits `plane`, computed without a branch: RANSAC scores every
    /// hypothesis on every scoring sample, and the verdicts vary from sample to sample.
    #[inline(always)]
    fn fit(&self, plane: &FloorDisparityPlane, s: &Sample) -> Fit {
        let p = plane.at(f64::from(s.u), f64::from(s.v));
        // Out of view here: the plane above its horizon, or nearer than the range searched.
        let in_view = !(p <= 0.5 || p >= self.max_disparity - 1.0);
        let d = f64::from(s.d);
        let t = &self.tolerances;
        let near = (d - p).abs() <= t.inlier_px.max(INLIER_REL * p);
        let below = !near & s.full_range & (d < p - t.below_px.max(BELOW_REL * p));
        Fit {
            in_view,
            inlier: in_view & near,
            below: in_view & below,
        }
    }

    /// Least squares over the samples that are inliers of `plane`.
    fn refit(
        &mut self,
        config: &GroundConfig,
        plane: &FloorDisparityPlane,
    ) -> Option<FloorDisparityPlane> {
        self.inliers.clear();
        for (i, s) in self.samples.iter().enumerate() {
            if self.fit(plane, s).inlier {
                self.inliers.push(i as u32);
            }
        }
        let mut fit = PlaneAccumulator::new(config.estimate_roll);
        for &i in &self.inliers {
            let s = &self.samples[i as usize];
            fit.add(f64::from(s.u), f64::from(s.v), f64::from(s.d));
        }
        fit.solve()
    }

    /// The best plausible floor plane of `disparity`, from RANSAC and the `seeds`.
    fn best_plane(
        &mut self,
        config: &GroundConfig,
        camera: &CameraModel,
        seeds: &[FloorDisparityPlane],
    ) -> Option<FloorDisparityPlane> {
        let scoring = std::mem::take(&mut self.scoring);
        let mut best: Option<(FloorDisparityPlane, f64)> = None;
        // A hypothesis, then its least-squares refits on its inliers (local optimisation),
        // each kept while plausible and better than the best so far.
        let mut consider = |this: &mut Self, mut plane: FloorDisparityPlane| {
            for _ in 0..=LOCAL_REFITS {
                if !plausible_plane_of(config, camera, &plane) {
                    return;
                }
                let Some(value) = this.value_above(&plane, &scoring, best.map(|(_, b)| b)) else {
                    return;
                };
                best = Some((plane, value));
                match this.refit(config, &plane) {
                    Some(refit) => plane = refit,
                    None => return,
                }
            }
        };
        for &seed in seeds {
            consider(self, seed);
        }
        if self.samples.len() >= 3 {
            for _ in 0..config.search_iterations {
                let pick = self.next() as usize % self.samples.len();
                let first = self.samples[pick];
                let (Some(second), Some(third)) =
                    (self.local_sample(&first), self.local_sample(&first))
                else {
                    continue;
                };
                if let Some(plane) = plane_through(config.estimate_roll, &[first, second, third]) {
                    consider(self, plane);
                }
            }
        }
        self.scoring = scoring;
        best.map(|(plane, _)| plane)
    }

    /// Finds the floor: the best plane of the grid search, refined densely.
    pub fn find(
        &mut self,
        config: &GroundConfig,
        camera: &CameraModel,
        disparity: &DisparityImage,
        seeds: &[FloorDisparityPlane],
    ) -> Option<FloorFound> {
        self.collect(disparity);
        let found = self.best_plane(config, camera, seeds)?;
        // The dense refinement may drift onto other surfaces where the floor is a small part
        // of the view; an implausible refinement leaves the search's plane.
        let plane = self
            .refine_dense(config, disparity, found)
            .filter(|p| plausible_plane_of(config, camera, p))
            .unwrap_or(found);
        self.measure(camera, disparity, plane)
    }

    /// `plane` refined on this frame's pixels (by [`Self::find`]'s dense refinement) and
    /// measured, for a plane known beforehand (the reference floor): `None` when too few
    /// pixels lie near it to refine it. Call after [`Self::find`] on the same frame (its
    /// samples give the share below).
    pub fn refine_and_measure(
        &mut self,
        config: &GroundConfig,
        camera: &CameraModel,
        disparity: &DisparityImage,
        plane: FloorDisparityPlane,
    ) -> Option<FloorFound> {
        let refined = self.refine_dense(config, disparity, plane)?;
        self.measure(camera, disparity, refined)
    }

    /// The support figures of `plane` on this frame.
    fn measure(
        &mut self,
        camera: &CameraModel,
        disparity: &DisparityImage,
        plane: FloorDisparityPlane,
    ) -> Option<FloorFound> {
        let pixels = self.measure_support(disparity, &plane);
        let grid_score = self.score(&plane);
        let noise_px = self.floor_noise(disparity, &plane)?;
        let h = f64::from(camera.height);
        let rows = self.row_support.iter().filter(|&&n| n > 0).count() as u32 * DENSE_STEP;
        Some(FloorFound {
            plane,
            support: FloorSupport {
                pixels: pixels * (DENSE_STEP * DENSE_STEP) as usize,
                rows_fraction: f64::from(rows) / h,
                spread: self.column_spread(camera.width),
                noise_px,
                below_fraction: grid_score.below as f64 / grid_score.in_view.max(1) as f64,
            },
            median_row: self.support_median_row(),
        })
    }

    /// The row halfway through the last measured support, counted from the bottom.
    fn support_median_row(&self) -> f64 {
        let total: u32 = self.row_support.iter().sum();
        let mut seen = 0;
        for (v, &n) in self.row_support.iter().enumerate().rev() {
            seen += n;
            if 2 * seen >= total && total > 0 {
                return v as f64;
            }
        }
        0.0
    }

    /// Calls `visit(u, v, d)` on every `DENSE_STEP`-th pixel with a disparity of every
    /// `DENSE_STEP`-th row of the searched region, row by row.
    #[inline(always)]
    fn for_each_dense_sample(
        &self,
        disparity: &DisparityImage,
        mut visit: impl FnMut(u32, u32, f32),
    ) {
        let (w, step) = (disparity.width() as usize, DENSE_STEP as usize);
        let rows = disparity.values().chunks_exact(w);
        let rows = rows.enumerate().skip(self.top_row as usize).step_by(step);
        for (v, row) in rows.take_while(|&(v, _)| v <= self.bottom_row as usize) {
            for (u, &d) in row.iter().enumerate().step_by(step) {
                if crate::stereo::is_valid_disparity(d) {
                    visit(u as u32, v as u32, d);
                }
            }
        }
    }

    /// Counts the (sampled) pixels within the final tolerance of `plane`, per row and column.
    fn measure_support(
        &mut self,
        disparity: &DisparityImage,
        plane: &FloorDisparityPlane,
    ) -> usize {
        let pass = &self.tolerances.pass_px;
        let tol = pass[pass.len() - 1];
        self.row_support.fill(0);
        self.col_support.fill(0);
        let mut n = 0;
        let (mut rows, mut cols) = (
            std::mem::take(&mut self.row_support),
            std::mem::take(&mut self.col_support),
        );
        self.for_each_dense_sample(disparity, |u, v, d| {
            let pred = plane.at(f64::from(u), f64::from(v));
            if pred <= 0.5 || f64::from(u) < pred || (f64::from(d) - pred).abs() > tol {
                return;
            }
            rows[v as usize] += 1;
            cols[u as usize] += 1;
            n += 1;
        });
        (self.row_support, self.col_support) = (rows, cols);
        n
    }

    /// Share of the image width between the 5th and the 95th percentile column of the last
    /// refinement's support.
    fn column_spread(&self, width: u32) -> f64 {
        let total: u32 = self.col_support.iter().sum();
        if total == 0 {
            return 0.0;
        }
        let (lo, hi) = (total / 20, total - total / 20);
        let (mut seen, mut first, mut last) = (0u32, None, 0usize);
        for (u, &n) in self.col_support.iter().enumerate() {
            seen += n;
            if first.is_none() && seen > lo {
                first = Some(u);
            }
            if seen <= hi {
                last = u;
            }
        }
        (last.saturating_sub(first.unwrap_or(0)) + 1) as f64 / f64::from(width)
    }

    /// Least squares of `d = a·u + b·v + c` over every second pixel of every second row of
    /// the searched region near the current plane, three passes with shrinking tolerance.
    /// Thousands of pixels average the matcher's noise far better than any sample set.
    fn refine_dense(
        &self,
        config: &GroundConfig,
        disparity: &DisparityImage,
        mut plane: FloorDisparityPlane,
    ) -> Option<FloorDisparityPlane> {
        let mut rms = f64::INFINITY;
        let t = self.tolerances;
        for (pass, &base_tol) in t.pass_px.iter().enumerate() {
            let tol = if pass == 0 {
                base_tol
            } else {
                base_tol.min(3.0 * rms).max(t.least_pass_px)
            };
            let mut fit = PlaneAccumulator::new(config.estimate_roll);
            let mut sq = 0.0;
            self.for_each_dense_sample(disparity, |u, v, d| {
                let (uf, vf, d) = (f64::from(u), f64::from(v), f64::from(d));
                let pred = plane.at(uf, vf);
                if pred <= 0.5 || uf < pred || (d - pred).abs() > tol {
                    return;
                }
                fit.add(uf, vf, d);
                sq += (d - pred).powi(2);
            });
            if fit.count < MIN_DENSE_SAMPLES {
                return None;
            }
            plane = fit.solve()?;
            rms = (sq / fit.count as f64).sqrt();
        }
        Some(plane)
    }

    /// Robust disparity scatter about the floor plane: 1.4826 × the median absolute residual
    /// of the pixels within 2 px of it (a Gaussian's σ), from a histogram of 0.02 px bins.
    fn floor_noise(&self, disparity: &DisparityImage, plane: &FloorDisparityPlane) -> Option<f64> {
        const BIN_PX: f64 = 0.02;
        const BINS: usize = 100;
        let mut hist = [0u32; BINS];
        let mut n = 0u32;
        self.for_each_dense_sample(disparity, |u, v, d| {
            let (uf, vf) = (f64::from(u), f64::from(v));
            let pred = plane.at(uf, vf);
            if pred <= 0.5 || uf < pred {
                return;
            }
            let bin = ((f64::from(d) - pred).abs() / BIN_PX) as usize;
            if bin < BINS {
                hist[bin] += 1;
                n += 1;
            }
        });
        let mut seen = 0;
        for (i, &c) in hist.iter().enumerate() {
            seen += c;
            if 2 * seen >= n && n > 0 {
                return Some(1.4826 * (i as f64 + 0.5) * BIN_PX);
            }
        }
        None
    }
}

/// How one sample fits a plane.
#[derive(Debug, Clone, Copy)]
struct Fit {
    /// The plane's disparity there is positive and inside the range searched.
    in_view: bool,
    /// In view, within `INLIER_PX` or `INLIER_REL` of the plane.
    inlier: bool,
    /// In view and below the plane beyond `BELOW_PX` or `BELOW_REL`, where the match
    /// searched the whole range.
    below: bool,
}

fn plausible_plane_of(
    config: &GroundConfig,
    camera: &CameraModel,
    plane: &FloorDisparityPlane,
) -> bool {
    plane
        .to_mount(camera)
        .is_some_and(|m| plausible_mount(config, &m))
}

/// The plane `d = a·u + b·v + c` through three samples (with `roll` false: `a = 0`, through
/// the first two).
fn plane_through(roll: bool, s: &[Sample; 3]) -> Option<FloorDisparityPlane> {
    let f = |x: f32| f64::from(x);
    if roll {
        let m = Matrix3::new(
            f(s[0].u),
            f(s[0].v),
            1.0,
            f(s[1].u),
            f(s[1].v),
            1.0,
            f(s[2].u),
            f(s[2].v),
            1.0,
        );
        let x = m
            .lu()
            .solve(&Vector3::new(f(s[0].d), f(s[1].d), f(s[2].d)))?;
        Some(FloorDisparityPlane {
            du: x[0],
            dv: x[1],
            d0: x[2],
        })
    } else {
        let m = Matrix2::new(f(s[0].v), 1.0, f(s[1].v), 1.0);
        let x = m.lu().solve(&Vector2::new(f(s[0].d), f(s[1].d)))?;
        Some(FloorDisparityPlane {
            du: 0.0,
            dv: x[0],
            d0: x[1],
        })
    }
}

/// Normal equations of `d = a·u + b·v + c`, in coordinates centred on the first point for
/// conditioning; with `roll` false `a` is held at 0.
#[derive(Debug)]
struct PlaneAccumulator {
    roll: bool,
    origin: Option<(f64, f64)>,
    normal: Matrix3<f64>,
    rhs: Vector3<f64>,
    count: usize,
}

impl PlaneAccumulator {
    fn new(roll: bool) -> Self {
        Self {
            roll,
            origin: None,
            normal: Matrix3::zeros(),
            rhs: Vector3::zeros(),
            count: 0,
        }
    }

    fn add(&mut self, u: f64, v: f64, d: f64) {
        let (u0, v0) = *self.origin.get_or_insert((u, v));
        let x = Vector3::new(if self.roll { u - u0 } else { 0.0 }, v - v0, 1.0);
        self.normal += x * x.transpose();
        self.rhs += x * d;
        self.count += 1;
    }

    fn solve(&self) -> Option<FloorDisparityPlane> {
        let (u0, v0) = self.origin?;
        let mut m = self.normal;
        if !self.roll {
            m[(0, 0)] = 1.0;
        }
        let x = m.cholesky()?.solve(&self.rhs);
        x.iter()
            .all(|c| c.is_finite())
            .then(|| FloorDisparityPlane {
                du: x[0],
                dv: x[1],
                d0: x[2] - x[0] * u0 - x[1] * v0,
            })
    }
}

/// Least squares of the floor's disparity plane over the valid pixels of the image box
/// `[u0, v0, u1, v1)` alone (a region known to be floor, e.g. marked by hand), with two
/// refits that drop pixels more than `RESIDUAL_CUT_PX` off; the mount and the pixels used.
pub fn fit_floor_in_box(
    camera: &CameraModel,
    disparity: &DisparityImage,
    [u0, v0, u1, v1]: [u32; 4],
    estimate_roll: bool,
) -> Option<(crate::camera::Mount, usize)> {
    /// Pixels this far off the previous fit are outliers (mismatches, things on the floor).
    const RESIDUAL_CUT_PX: f64 = 1.5;
    let mut plane: Option<FloorDisparityPlane> = None;
    let mut used = 0;
    for _ in 0..3 {
        let mut fit = PlaneAccumulator::new(estimate_roll);
        for v in v0..v1.min(disparity.height()) {
            for u in u0..u1.min(disparity.width()) {
                let Some(d) = disparity.get(u, v) else {
                    continue;
                };
                let (uf, vf, d) = (f64::from(u), f64::from(v), f64::from(d));
                if plane.is_some_and(|p| (p.at(uf, vf) - d).abs() > RESIDUAL_CUT_PX) {
                    continue;
                }
                fit.add(uf, vf, d);
            }
        }
        used = fit.count;
        plane = Some(fit.solve()?);
    }
    Some((plane?.to_mount(camera)?, used))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 640×480 disparity image: a floor `d = 0.12 v − 20` with a ripple, a box standing on
    /// it (constant disparity) and a patch below it.
    fn floor_with_a_box() -> DisparityImage {
        let (w, h) = (640u32, 480u32);
        let mut data = Vec::with_capacity((w * h) as usize);
        for v in 0..h {
            for u in 0..w {
                let floor = 0.12 * f64::from(v) - 20.0 + 0.4 * (f64::from(u) * 0.37).sin();
                let d = if (200..320).contains(&u) && (250..400).contains(&v) {
                    30.0
                } else if (450..520).contains(&u) && v > 420 {
                    floor - 8.0
                } else {
                    floor
                };
                data.push(if d > 0.0 { d as f32 } else { -1.0 });
            }
        }
        DisparityImage::from_vec(w, h, data).expect("sizes match")
    }

    /// The early-exit score gives the full score's verdict against any best so far (the
    /// full score: with no best, nothing is given up): its value when above it, `None` when
    /// at or below it.
    #[test]
    fn value_above_is_the_full_scores_verdict() {
        let camera = CameraModel {
            width: 640,
            height: 480,
            fx: 450.0,
            fy: 450.0,
            cx: 319.5,
            cy: 239.5,
            baseline_m: 0.075,
            doffs_px: 0.0,
            max_disparity: Some(64),
            mount: None,
        };
        let mut search = FloorSearch::new(&GroundConfig::default(), &camera, 1);
        search.collect(&floor_with_a_box());
        let scoring = std::mem::take(&mut search.scoring);
        assert!(scoring.len() > 1000, "{} scoring samples", scoring.len());
        let mut values = Vec::new();
        for (du, dv, d0) in [
            (0.0, 0.12, -20.0),
            (0.001, 0.12, -20.5),
            (0.0, 0.10, -15.0),
            (0.0, 0.0, 30.0),
            (0.02, 0.05, -3.0),
        ] {
            let plane = FloorDisparityPlane { du, dv, d0 };
            let full = search
                .value_above(&plane, &scoring, None)
                .expect("without a best so far every plane has a value");
            values.push(full);
            for floor in [None, Some(f64::NEG_INFINITY), Some(full - 1.0), Some(full)]
                .into_iter()
                .chain([Some(full + 0.5), Some(full + 500.0), Some(1e9)])
            {
                let expected = floor.is_none_or(|f| full > f).then_some(full);
                assert_eq!(
                    search.value_above(&plane, &scoring, floor),
                    expected,
                    "plane {plane:?}, best so far {floor:?}, full score {full}"
                );
            }
        }
        // The true floor scores best, the box's plane and a tilted one far lower.
        assert!(values[0] > values[2] && values[0] > values[3] && values[0] > values[4]);
        assert!(values[0] > 1000.0, "{values:?}");
    }
}
