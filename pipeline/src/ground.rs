//! On-line ground re-calibration (paper 2.2–2.3) and the floor model.
//!
//! **Plane mode** (paper 2.2.2, extended to roll): histograms over `sample_rows` rows in the
//! bottom of the image give each row's peak disparity, the floor's; the paper takes one
//! peak per row, we take one per column band so that a rolled camera (whose floor
//! disparity changes along a row, paper Fig. 6) is handled. Each peak is reconstructed to a
//! camera-frame point. RANSAC then fits the floor: without roll over point pairs, whose
//! difference vector with the baseline direction spans the floor (the paper's angle μ_ij,
//! eq. 2); with roll over point triples. The inliers' least-squares plane gives the normal,
//! pitch = π/2 − Θ (eq. 3), roll, and the height as the mean projection of the inliers on the
//! normal (eq. 4). A sanity check rejects estimates that jump too far from the reference (the
//! last accepted estimate, else the nominal mount); with no nominal mount the first good
//! estimate becomes the reference.
//!
//! **Learned mode** (paper 2.2.1, "direct learning"): a per-row floor-disparity profile is
//! learned from the row histograms of frames, for floors that are not planar.

use crate::camera::{CameraModel, Mount};
use crate::geometry::{GroundFrame, mount_from_plane};
use crate::stereo::DisparityImage;

/// Errors of the ground stage.
#[derive(Debug, thiserror::Error)]
pub enum GroundError {
    #[error("ground config {field} = {value} is out of range: {expected}")]
    Config {
        field: &'static str,
        value: f64,
        expected: &'static str,
    },
    #[error(
        "disparity image is {width}x{height}, the camera is {expected_width}x{expected_height}"
    )]
    Size {
        width: u32,
        height: u32,
        expected_width: u32,
        expected_height: u32,
    },
}

/// Which floor model the pipeline uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FloorModelKind {
    /// A plane from the on-line calibration (paper 2.2.2).
    Plane,
    /// A per-row disparity profile learned from frames (paper 2.2.1).
    Learned,
}

/// Configuration of [`GroundCalibrator`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GroundConfig {
    pub model: FloorModelKind,
    /// Rows sampled for floor points (the paper uses 10).
    pub sample_rows: u32,
    /// Part of the image, from the bottom, the rows are taken from (0–1].
    pub bottom_fraction: f64,
    /// Column bands per row; 1 is the paper's whole-row histogram.
    pub column_bands: u32,
    /// Histogram bin width, pixels of disparity.
    pub bin_px: f64,
    /// Least share of a band's pixels that its peak (±1 bin) must hold.
    pub min_peak_share: f64,
    /// Estimate roll too (needs `column_bands` ≥ 2).
    pub estimate_roll: bool,
    /// RANSAC hypotheses.
    pub ransac_iterations: u32,
    /// Inlier distance to the plane at 1 m depth, metres; grows with depth squared like
    /// the disparity error does.
    pub inlier_distance_m: f64,
    /// Least number of inlier points for an estimate.
    pub min_inliers: u32,
    /// Sanity check: largest pitch change from the reference, degrees.
    pub max_pitch_jump_deg: f64,
    /// Sanity check: largest height change from the reference, metres.
    pub max_height_jump_m: f64,
    /// Sanity check: largest roll change from the reference, degrees.
    pub max_roll_jump_deg: f64,
    /// Learned mode: weight of a new frame in the per-row running mean (0–1].
    pub learn_rate: f64,
    /// Plausible mounts only: largest roll magnitude, degrees (robots mount cameras level).
    pub max_abs_roll_deg: f64,
    /// Plausible mounts only: camera height range, metres.
    pub height_range_m: [f64; 2],
    /// Plausible mounts only: pitch range, degrees (a robot camera sees ahead, not its feet).
    pub pitch_range_deg: [f64; 2],
}

impl Default for GroundConfig {
    fn default() -> Self {
        Self {
            model: FloorModelKind::Plane,
            sample_rows: 10,
            bottom_fraction: 0.45,
            column_bands: 6,
            bin_px: 0.5,
            min_peak_share: 0.15,
            estimate_roll: true,
            ransac_iterations: 300,
            inlier_distance_m: 0.01,
            min_inliers: 8,
            // Wide enough that a nominal mount off by 8° and 8 cm is corrected.
            max_pitch_jump_deg: 10.0,
            max_height_jump_m: 0.10,
            max_roll_jump_deg: 10.0,
            learn_rate: 0.2,
            max_abs_roll_deg: 15.0,
            height_range_m: [0.05, 2.5],
            pitch_range_deg: [-30.0, 70.0],
        }
    }
}

/// Why an estimate was not accepted.
#[derive(Debug, Clone, PartialEq)]
pub enum RejectReason {
    /// Too few floor points or inliers were found.
    TooFewPoints { found: usize, needed: usize },
    /// The estimate jumped too far from the reference.
    Jump {
        what: &'static str,
        change: f64,
        limit: f64,
        unit: &'static str,
    },
}

impl std::fmt::Display for RejectReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RejectReason::TooFewPoints { found, needed } => {
                write!(f, "too few floor points: {found} inliers, {needed} needed")
            }
            RejectReason::Jump {
                what,
                change,
                limit,
                unit,
            } => write!(
                f,
                "{what} changed by {change:.3} {unit} from the reference, limit {limit:.3} {unit}"
            ),
        }
    }
}

/// The outcome of one frame's re-calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundEstimate {
    /// The mount the rest of the pipeline uses for this frame: this frame's estimate when
    /// accepted, else the reference; `None` when there is neither.
    pub mount: Option<Mount>,
    /// This frame's measurement, accepted or not.
    pub measured: Option<Mount>,
    /// RANSAC inliers behind the measurement.
    pub inliers: usize,
    /// `None` when accepted.
    pub rejected: Option<RejectReason>,
    /// The dense refinement: its floor pixels and the matcher's noise on this frame's floor.
    pub dense: Option<DenseFit>,
}

/// The dense least-squares refinement of the floor over many pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DenseFit {
    /// Pixels of the last least-squares pass.
    pub pixels: usize,
    /// Robust scatter of the floor's disparity about the fit (σ from the median absolute
    /// residual), pixels.
    pub noise_px: f64,
}

impl GroundEstimate {
    pub fn accepted(&self) -> bool {
        self.rejected.is_none()
    }
}

/// A floor point sampled from a row histogram.
#[derive(Debug, Clone, Copy)]
struct FloorSample {
    point: [f64; 3],
    depth: f64,
}

/// On-line ground re-calibration with its state across frames.
#[derive(Debug)]
pub struct GroundCalibrator {
    config: GroundConfig,
    camera: CameraModel,
    nominal: Option<Mount>,
    last_accepted: Option<Mount>,
    rows: Vec<u32>,
    bins: usize,
    histogram: Vec<u32>,
    samples: Vec<FloorSample>,
    inlier_mask: Vec<bool>,
    best_mask: Vec<bool>,
    learned: Vec<f32>,
    rng: u64,
}

/// The floor as the pipeline sees it for one frame.
#[derive(Debug, Clone, Copy)]
pub enum FloorModel<'a> {
    Plane(GroundFrame),
    /// Per-row floor disparity (negative = unknown) and the geometry for heights.
    Learned {
        profile: &'a [f32],
        frame: GroundFrame,
    },
}

impl FloorModel<'_> {
    /// The geometry used to turn pixels into ground-frame points.
    pub fn frame(&self) -> &GroundFrame {
        match self {
            FloorModel::Plane(f) | FloorModel::Learned { frame: f, .. } => f,
        }
    }
}

fn config_error(field: &'static str, value: f64, expected: &'static str) -> GroundError {
    GroundError::Config {
        field,
        value,
        expected,
    }
}

impl GroundCalibrator {
    /// A calibrator for `camera`, starting from its nominal mount if it has one.
    pub fn new(config: GroundConfig, camera: &CameraModel) -> Result<Self, GroundError> {
        let c = &config;
        if c.sample_rows < 2 || c.sample_rows > camera.height {
            return Err(config_error(
                "sample_rows",
                f64::from(c.sample_rows),
                "2 to the image height",
            ));
        }
        if !(c.bottom_fraction > 0.0 && c.bottom_fraction <= 1.0) {
            return Err(config_error(
                "bottom_fraction",
                c.bottom_fraction,
                "in (0, 1]",
            ));
        }
        if c.column_bands == 0 || c.column_bands > camera.width / 8 {
            return Err(config_error(
                "column_bands",
                f64::from(c.column_bands),
                "1 to width/8",
            ));
        }
        if c.estimate_roll && c.column_bands < 2 {
            return Err(config_error(
                "column_bands",
                f64::from(c.column_bands),
                "at least 2 to estimate roll",
            ));
        }
        if !(c.bin_px > 0.01 && c.bin_px <= 8.0) {
            return Err(config_error("bin_px", c.bin_px, "0.01 to 8 pixels"));
        }
        if !(0.0..=1.0).contains(&c.min_peak_share) {
            return Err(config_error("min_peak_share", c.min_peak_share, "0 to 1"));
        }
        if !(c.inlier_distance_m > 0.0 && c.inlier_distance_m < 1.0) {
            return Err(config_error(
                "inlier_distance_m",
                c.inlier_distance_m,
                "0 to 1 metre",
            ));
        }
        if c.min_inliers < 3 {
            return Err(config_error(
                "min_inliers",
                f64::from(c.min_inliers),
                "at least 3",
            ));
        }
        for (field, v) in [
            ("max_pitch_jump_deg", c.max_pitch_jump_deg),
            ("max_height_jump_m", c.max_height_jump_m),
            ("max_roll_jump_deg", c.max_roll_jump_deg),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(config_error(field, v, "a positive number"));
            }
        }
        if !(c.max_abs_roll_deg > 0.0 && c.max_abs_roll_deg <= 60.0) {
            return Err(config_error(
                "max_abs_roll_deg",
                c.max_abs_roll_deg,
                "0 to 60 degrees",
            ));
        }
        let [p0, p1] = c.pitch_range_deg;
        if !(p0.is_finite() && p1.is_finite() && p0 >= -89.0 && p0 < p1 && p1 <= 89.0) {
            return Err(config_error(
                "pitch_range_deg",
                p0,
                "-89 <= min < max <= 89 degrees",
            ));
        }
        let [h0, h1] = c.height_range_m;
        if !(h0.is_finite() && h1.is_finite() && h0 > 0.0 && h0 < h1) {
            return Err(config_error("height_range_m", h0, "0 < min < max metres"));
        }
        if !(c.learn_rate > 0.0 && c.learn_rate <= 1.0) {
            return Err(config_error("learn_rate", c.learn_rate, "in (0, 1]"));
        }
        let h = camera.height;
        let top = (f64::from(h) * (1.0 - c.bottom_fraction)) as u32;
        let bottom = h.saturating_sub(1 + crate::stereo::CENSUS_MARGIN_ROWS);
        let n = c.sample_rows;
        let rows = (0..n)
            .map(|i| top + (bottom.saturating_sub(top)) * i / (n - 1).max(1))
            .collect();
        let bins = (f64::from(camera.disparity_range()) / c.bin_px).ceil() as usize + 2;
        let max_samples = (c.sample_rows * c.column_bands) as usize;
        Ok(Self {
            nominal: camera.mount,
            last_accepted: None,
            rows,
            bins,
            histogram: vec![0; bins],
            samples: Vec::with_capacity(max_samples),
            inlier_mask: vec![false; max_samples],
            best_mask: vec![false; max_samples],
            learned: vec![-1.0; camera.height as usize],
            rng: 0x9e37_79b9_7f4a_7c15,
            camera: camera.clone(),
            config,
        })
    }

    /// The mount in use before this frame: last accepted estimate, else the nominal one.
    pub fn reference(&self) -> Option<Mount> {
        self.last_accepted.or(self.nominal)
    }

    /// Forgets the estimates and returns to the nominal mount.
    pub fn reset(&mut self) {
        self.last_accepted = None;
        self.learned.fill(-1.0);
    }

    /// Estimates the mount from this frame's disparity and updates the state.
    pub fn estimate(&mut self, disparity: &DisparityImage) -> Result<GroundEstimate, GroundError> {
        if disparity.width() != self.camera.width || disparity.height() != self.camera.height {
            return Err(GroundError::Size {
                width: disparity.width(),
                height: disparity.height(),
                expected_width: self.camera.width,
                expected_height: self.camera.height,
            });
        }
        self.collect_samples(disparity);
        let (measured, inliers) = match self.fit_plane() {
            Some(fit) => fit,
            None => {
                let reference = self.reference();
                return Ok(GroundEstimate {
                    mount: reference,
                    measured: None,
                    inliers: 0,
                    rejected: Some(RejectReason::TooFewPoints {
                        found: self.samples.len(),
                        needed: self.config.min_inliers as usize,
                    }),
                    dense: None,
                });
            }
        };
        let (measured, dense) = match self.refine_dense(disparity, &measured) {
            Some((m, fit)) => (m, Some(fit)),
            None => (measured, None),
        };
        let rejected = self
            .reference()
            .and_then(|r| self.sanity_check(&r, &measured));
        if rejected.is_none() {
            self.last_accepted = Some(measured);
        }
        if self.config.model == FloorModelKind::Learned {
            self.learn_profile(disparity);
        }
        Ok(GroundEstimate {
            mount: self.reference(),
            measured: Some(measured),
            inliers,
            rejected,
            dense,
        })
    }

    /// Refines the RANSAC floor with every second pixel of every second row of the bottom
    /// region: the floor is a plane `d = a·u + b·v + c` in (u, v, d), fitted by least squares
    /// to the pixels near the current prediction, three times with a shrinking tolerance.
    /// Thousands of pixels average the matcher's noise far better than the row peaks.
    fn refine_dense(&self, disparity: &DisparityImage, start: &Mount) -> Option<(Mount, DenseFit)> {
        /// Tolerances of the three passes, pixels of disparity; the last is also bounded by
        /// 3× the scatter of the pass before.
        const PASS_TOLERANCE_PX: [f64; 3] = [2.0, 1.0, 0.75];
        /// Fewer floor pixels than this and the refinement is not trusted.
        const MIN_DENSE_PIXELS: usize = 400;
        let cam = &self.camera;
        let frame = GroundFrame::new(cam, start);
        let mut plane = frame.floor_plane();
        let (w, h) = (cam.width, cam.height);
        let top = self.rows.first().copied().unwrap_or(0);
        let bottom = h.saturating_sub(1 + crate::stereo::CENSUS_MARGIN_ROWS);
        let mut rms = f64::INFINITY;
        let mut count = 0;
        for (pass, &base_tol) in PASS_TOLERANCE_PX.iter().enumerate() {
            let tol = if pass == 0 {
                base_tol
            } else {
                base_tol.min(3.0 * rms).max(0.3)
            };
            // Normal equations of d = a u + b v + c (centred coordinates for conditioning).
            let (uc, vc) = (f64::from(w) / 2.0, f64::from(h) / 2.0);
            let mut m = [[0.0f64; 3]; 3];
            let mut r = [0.0f64; 3];
            let (mut n, mut sq) = (0usize, 0.0);
            for v in (top..=bottom).step_by(2) {
                for u in (0..w).step_by(2) {
                    let Some(d) = disparity.get(u, v) else {
                        continue;
                    };
                    let (uf, vf, d) = (f64::from(u), f64::from(v), f64::from(d));
                    let pred = plane.at(uf, vf);
                    if pred <= 0.5 || uf < pred || (d - pred).abs() > tol {
                        continue;
                    }
                    let x = [
                        if self.config.estimate_roll {
                            uf - uc
                        } else {
                            0.0
                        },
                        vf - vc,
                        1.0,
                    ];
                    for i in 0..3 {
                        for j in 0..3 {
                            m[i][j] += x[i] * x[j];
                        }
                        r[i] += x[i] * d;
                    }
                    n += 1;
                    sq += (d - pred).powi(2);
                }
            }
            if n < MIN_DENSE_PIXELS {
                return None;
            }
            if !self.config.estimate_roll {
                m[0][0] = 1.0;
            }
            let [a, b, c] = solve3(m, r)?;
            plane = crate::geometry::FloorDisparityPlane {
                du: a,
                dv: b,
                d0: c - a * uc - b * vc,
            };
            rms = (sq / n as f64).sqrt();
            count = n;
        }
        let noise_px = self.floor_noise(disparity, &plane, top, bottom)?;
        // Back from the disparity plane to the mount: m = (du·fx, dv·fy, d0 + doffs + du·cx
        // + dv·cy) = −(fx·B/H)·n.
        let mv = [
            plane.du * cam.fx,
            plane.dv * cam.fy,
            plane.d0 + cam.doffs_px + plane.du * cam.cx + plane.dv * cam.cy,
        ];
        let norm = dot(mv, mv).sqrt();
        if norm < 1e-9 {
            return None;
        }
        let height = cam.fx * cam.baseline_m / norm;
        let normal = orient_up([-mv[0] / norm, -mv[1] / norm, -mv[2] / norm])?;
        if !self.plausible(&normal, height) {
            return None;
        }
        Some((
            mount_from_plane(normal, height),
            DenseFit {
                pixels: count,
                noise_px,
            },
        ))
    }

    /// Robust disparity scatter about the floor plane: 1.4826 × the median absolute residual
    /// of the pixels within 2 px of it (a Gaussian's σ), from a histogram of 0.02 px bins.
    fn floor_noise(
        &self,
        disparity: &DisparityImage,
        plane: &crate::geometry::FloorDisparityPlane,
        top: u32,
        bottom: u32,
    ) -> Option<f64> {
        const BIN_PX: f64 = 0.02;
        const BINS: usize = 100;
        let mut hist = [0u32; BINS];
        let mut n = 0u32;
        for v in (top..=bottom).step_by(2) {
            for u in (0..self.camera.width).step_by(2) {
                let Some(d) = disparity.get(u, v) else {
                    continue;
                };
                let (uf, vf) = (f64::from(u), f64::from(v));
                let pred = plane.at(uf, vf);
                if pred <= 0.5 || uf < pred {
                    continue;
                }
                let bin = ((f64::from(d) - pred).abs() / BIN_PX) as usize;
                if bin < BINS {
                    hist[bin] += 1;
                    n += 1;
                }
            }
        }
        let mut seen = 0;
        for (i, &c) in hist.iter().enumerate() {
            seen += c;
            if 2 * seen >= n && n > 0 {
                return Some(1.4826 * (i as f64 + 0.5) * BIN_PX);
            }
        }
        None
    }

    /// The floor model for this frame, given the estimate's mount.
    pub fn floor_model(&self, mount: &Mount) -> FloorModel<'_> {
        let frame = GroundFrame::new(&self.camera, mount);
        match self.config.model {
            FloorModelKind::Plane => FloorModel::Plane(frame),
            FloorModelKind::Learned => FloorModel::Learned {
                profile: &self.learned,
                frame,
            },
        }
    }

    fn sanity_check(&self, reference: &Mount, m: &Mount) -> Option<RejectReason> {
        let c = &self.config;
        let checks = [
            (
                "pitch",
                (m.pitch_rad - reference.pitch_rad).to_degrees().abs(),
                c.max_pitch_jump_deg,
                "deg",
            ),
            (
                "height",
                (m.height_m - reference.height_m).abs(),
                c.max_height_jump_m,
                "m",
            ),
            (
                "roll",
                (m.roll_rad - reference.roll_rad).to_degrees().abs(),
                c.max_roll_jump_deg,
                "deg",
            ),
        ];
        checks
            .into_iter()
            .find(|&(_, change, limit, _)| change > limit)
            .map(|(what, change, limit, unit)| RejectReason::Jump {
                what,
                change,
                limit,
                unit,
            })
    }

    /// Peak of the histogram of `values`, refined to the mean of the values within ±1 bin;
    /// with its share of the values and the mean column.
    fn histogram_peak(
        &mut self,
        disparity: &DisparityImage,
        v: u32,
        u0: u32,
        u1: u32,
    ) -> Option<(f64, f64)> {
        self.histogram.fill(0);
        let bin = self.config.bin_px;
        let mut count = 0u32;
        for u in u0..u1 {
            if let Some(d) = disparity.get(u, v) {
                let b = (f64::from(d) / bin) as usize;
                if b < self.bins {
                    self.histogram[b] += 1;
                    count += 1;
                }
            }
        }
        let (peak, _) = self
            .histogram
            .iter()
            .enumerate()
            .skip(1)
            .max_by_key(|&(_, &n)| n)?;
        let lo = (peak.saturating_sub(1)) as f64 * bin;
        let hi = (peak + 2) as f64 * bin;
        let (mut sum_d, mut sum_u, mut n) = (0.0, 0.0, 0u32);
        for u in u0..u1 {
            if let Some(d) = disparity.get(u, v) {
                let d = f64::from(d);
                if d >= lo && d < hi {
                    sum_d += d;
                    sum_u += f64::from(u);
                    n += 1;
                }
            }
        }
        let share = f64::from(n) / f64::from(u1 - u0);
        (n >= 8 && count > 0 && share >= self.config.min_peak_share)
            .then(|| (sum_d / f64::from(n), sum_u / f64::from(n)))
    }

    fn collect_samples(&mut self, disparity: &DisparityImage) {
        self.samples.clear();
        let bands = self.config.column_bands;
        let w = self.camera.width;
        for i in 0..self.rows.len() {
            let v = self.rows[i];
            for b in 0..bands {
                let (u0, u1) = (w * b / bands, w * (b + 1) / bands);
                if let Some((d, u)) = self.histogram_peak(disparity, v, u0, u1)
                    && d > 0.5
                {
                    let point = self.camera.point_from_pixel(u, f64::from(v), d);
                    self.samples.push(FloorSample {
                        point,
                        depth: point[2],
                    });
                }
            }
        }
    }

    fn next_index(&mut self, n: usize) -> usize {
        // xorshift64*: deterministic, so results repeat frame for frame.
        self.rng ^= self.rng >> 12;
        self.rng ^= self.rng << 25;
        self.rng ^= self.rng >> 27;
        (self.rng.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 33) as usize % n
    }

    /// RANSAC over pairs (no roll) or triples (roll), then least squares on the inliers.
    fn fit_plane(&mut self) -> Option<(Mount, usize)> {
        let n = self.samples.len();
        let needed = self.config.min_inliers as usize;
        if n < needed.max(3) {
            return None;
        }
        let mut best = 0usize;
        self.best_mask[..n].fill(false);
        for _ in 0..self.config.ransac_iterations {
            let i = self.next_index(n);
            let j = self.next_index(n);
            let k = self.next_index(n);
            let (a, b) = (self.samples[i].point, self.samples[j].point);
            let normal = if self.config.estimate_roll {
                if i == j || j == k || i == k {
                    continue;
                }
                cross(sub(b, a), sub(self.samples[k].point, a))
            } else {
                if i == j {
                    continue;
                }
                // The paper's pair: the difference vector and the baseline span the floor.
                cross(sub(b, a), [1.0, 0.0, 0.0])
            };
            let Some(normal) = orient_up(normal) else {
                continue;
            };
            let h = -dot(normal, a);
            if !self.plausible(&normal, h) {
                continue;
            }
            let count = self.mark_inliers(normal, h);
            if count > best {
                best = count;
                self.best_mask[..n].copy_from_slice(&self.inlier_mask[..n]);
            }
        }
        if best < needed {
            return None;
        }
        // Least squares on the inliers, twice: the refit may admit or drop a few points.
        let mut mask_count = best;
        let mut fit = None;
        for _ in 0..2 {
            let (normal, h) = self.least_squares(mask_count)?;
            fit = Some((normal, h));
            mask_count = self.mark_inliers(normal, h);
            if mask_count < needed {
                return None;
            }
            self.best_mask[..n].copy_from_slice(&self.inlier_mask[..n]);
        }
        let (normal, h) = fit?;
        Some((mount_from_plane(normal, h), mask_count))
    }

    /// Floors a robot camera can face: pitch, roll and height within the config.
    fn plausible(&self, n: &[f64; 3], h: f64) -> bool {
        let m = mount_from_plane(*n, h);
        let [h0, h1] = self.config.height_range_m;
        let [p0, p1] = self.config.pitch_range_deg;
        (p0..=p1).contains(&m.pitch_rad.to_degrees())
            && m.roll_rad.to_degrees().abs() <= self.config.max_abs_roll_deg
            && h >= h0
            && h <= h1
    }

    fn mark_inliers(&mut self, normal: [f64; 3], h: f64) -> usize {
        let tol = self.config.inlier_distance_m;
        let mut count = 0;
        for (s, m) in self.samples.iter().zip(self.inlier_mask.iter_mut()) {
            let dist = (dot(normal, s.point) + h).abs();
            *m = dist <= tol * s.depth.max(1.0).powi(2);
            count += usize::from(*m);
        }
        count
    }

    /// Plane through the inliers of `best_mask`: centroid and the normal that minimises the
    /// squared distances (with zero roll: constrained to contain the baseline direction).
    fn least_squares(&self, count: usize) -> Option<([f64; 3], f64)> {
        if count < 3 {
            return None;
        }
        let pts = self
            .samples
            .iter()
            .zip(&self.best_mask)
            .filter(|(_, m)| **m)
            .map(|(s, _)| s.point);
        let mut c = [0.0; 3];
        let mut k = 0.0;
        for p in pts.clone() {
            c = [c[0] + p[0], c[1] + p[1], c[2] + p[2]];
            k += 1.0;
        }
        let c = [c[0] / k, c[1] / k, c[2] / k];
        let mut cov = [[0.0; 3]; 3];
        for p in pts {
            let q = sub(p, c);
            for (i, row) in cov.iter_mut().enumerate() {
                for (j, cell) in row.iter_mut().enumerate() {
                    *cell += q[i] * q[j];
                }
            }
        }
        let normal = if self.config.estimate_roll {
            smallest_eigenvector(&cov)
        } else {
            // Normal in the y–z plane: smallest eigenvector of the 2×2 block.
            let (a, b, d) = (cov[1][1], cov[1][2], cov[2][2]);
            let lambda = 0.5 * (a + d - ((a - d).powi(2) + 4.0 * b * b).sqrt());
            let v = if b.abs() > 1e-12 {
                [0.0, b, lambda - a]
            } else if a < d {
                [0.0, 1.0, 0.0]
            } else {
                [0.0, 0.0, 1.0]
            };
            normalize(v)?
        };
        let normal = orient_up(normal)?;
        let h = -dot(normal, c);
        self.plausible(&normal, h).then_some((normal, h))
    }

    /// Learned mode: updates the per-row floor disparity with this frame's row peaks.
    fn learn_profile(&mut self, disparity: &DisparityImage) {
        let (w, h) = (self.camera.width, self.camera.height);
        let rate = self.config.learn_rate as f32;
        for v in 0..h {
            if let Some((d, _)) = self.histogram_peak(disparity, v, 0, w) {
                let slot = &mut self.learned[v as usize];
                *slot = if *slot < 0.0 {
                    d as f32
                } else {
                    *slot + rate * (d as f32 - *slot)
                };
            }
        }
    }
}

/// Solves the 3×3 system `m · x = r` (Gaussian elimination, partial pivoting).
#[allow(clippy::needless_range_loop)] // index form mirrors the elimination
fn solve3(mut m: [[f64; 3]; 3], mut r: [f64; 3]) -> Option<[f64; 3]> {
    for col in 0..3 {
        let pivot = (col..3).max_by(|&a, &b| m[a][col].abs().total_cmp(&m[b][col].abs()))?;
        if m[pivot][col].abs() < 1e-12 {
            return None;
        }
        m.swap(col, pivot);
        r.swap(col, pivot);
        for row in col + 1..3 {
            let f = m[row][col] / m[col][col];
            for k in col..3 {
                m[row][k] -= f * m[col][k];
            }
            r[row] -= f * r[col];
        }
    }
    let mut x = [0.0; 3];
    for row in (0..3).rev() {
        let s: f64 = (row + 1..3).map(|k| m[row][k] * x[k]).sum();
        x[row] = (r[row] - s) / m[row][row];
    }
    Some(x)
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn normalize(v: [f64; 3]) -> Option<[f64; 3]> {
    let n = dot(v, v).sqrt();
    (n > 1e-12).then(|| [v[0] / n, v[1] / n, v[2] / n])
}

/// Unit normal pointing up (towards −y in the camera frame).
fn orient_up(v: [f64; 3]) -> Option<[f64; 3]> {
    let n = normalize(v)?;
    Some(if n[1] > 0.0 { [-n[0], -n[1], -n[2]] } else { n })
}

/// Eigenvector of the smallest eigenvalue of a symmetric 3×3 matrix (cyclic Jacobi).
#[allow(clippy::needless_range_loop)] // index form mirrors the rotation formulas
fn smallest_eigenvector(m: &[[f64; 3]; 3]) -> [f64; 3] {
    let mut a = *m;
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for _ in 0..32 {
        let off = a[0][1].abs() + a[0][2].abs() + a[1][2].abs();
        if off < 1e-15 {
            break;
        }
        for (p, q) in [(0, 1), (0, 2), (1, 2)] {
            if a[p][q].abs() < 1e-18 {
                continue;
            }
            let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
            let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
            let t = if theta == 0.0 { 1.0 } else { t };
            let c = 1.0 / (t * t + 1.0).sqrt();
            let s = t * c;
            for k in 0..3 {
                let (akp, akq) = (a[k][p], a[k][q]);
                a[k][p] = c * akp - s * akq;
                a[k][q] = s * akp + c * akq;
            }
            for k in 0..3 {
                let (apk, aqk) = (a[p][k], a[q][k]);
                a[p][k] = c * apk - s * aqk;
                a[q][k] = s * apk + c * aqk;
            }
            for row in v.iter_mut() {
                let (vp, vq) = (row[p], row[q]);
                row[p] = c * vp - s * vq;
                row[q] = s * vp + c * vq;
            }
        }
    }
    let i = (0..3)
        .min_by(|&x, &y| a[x][x].total_cmp(&a[y][y]))
        .unwrap_or(0);
    [v[0][i], v[1][i], v[2][i]]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jacobi_finds_the_normal() {
        // Points spread in x and z, thin in y: the normal is y.
        let cov = [[4.0, 0.1, 0.2], [0.1, 0.01, 0.05], [0.2, 0.05, 3.0]];
        let n = smallest_eigenvector(&cov);
        assert!(n[1].abs() > 0.99, "{n:?}");
    }
}
