//! On-line ground re-calibration (paper 2.2–2.3) with a verdict, and the floor model.
//!
//! **Finding the floor** ([`search`]): the paper's ground points — row-histogram peaks in
//! the bottom rows, one per column band so that roll is seen (Fig. 6), RANSAC over pairs
//! (eq. 2) or triples and a least-squares refit (eq. 3–4), in [`histogram`] — are a seed,
//! not the answer: on real images the bottom rows often show furniture. The floor is the
//! *lowest large plausible plane*: a dense LO-RANSAC over (u, v, d) samples scores each
//! plane by its support minus what lies below it, and the winner is refined by least
//! squares over thousands of pixels, which also measures the matcher's noise on the floor.
//!
//! **How sure** ([`FloorSupport`], [`Verdict`]): support in pixels and image rows, spread
//! across the image, residual and the share of samples below the plane. A `weak` estimate
//! never becomes the reference; without any reference it is used for its frame only, with
//! a warning.
//!
//! **Sanity check** (paper 2.2.2): a strong estimate that jumps by more than the jump limits
//! from the reference (the last accepted estimate, else the nominal mount of camera.json),
//! or lies beyond the tighter anchor limits from the anchor (the nominal mount, else the
//! first accepted estimate), is rejected for its frame: small steps cannot walk the
//! reference away. Strong estimates that keep disagreeing — `override_frames` frames in a
//! row that agree with the first of them within the anchor limits and, with odometry, come
//! from views `override_turn_deg` or `override_travel_m` apart — replace the reference and
//! the anchor (for the nominal mount with a
//! `nominal_mount_disagrees` warning naming both): the floor is the same plane from every
//! view, a wall that fills the view is not. Without odometry one frame with overwhelming
//! support replaces a nominal mount at once (a single pair can say so). But a lower floor
//! beyond a drop is the same plane from many views too: a strong plane lower than the
//! reference, in a frame that still shows the reference floor nearer the robot (the
//! reference refined on the frame keeps strong support there), is a drop — rejected as
//! such, it breaks any run, and the mount in use counts as confirmed by the frame. A plane
//! parallel to an accepted reference and more than the height jump limit below it never
//! overrides it, even with the reference out of view (a robot facing a stair's edge sees
//! the lower floor only): a camera does not rise on its robot while it drives.
//!
//! **Learned mode** (paper 2.2.1, "direct learning"): a per-row floor-disparity profile is
//! learned from the row histograms of frames, for floors that are not planar.

mod histogram;
mod search;

use crate::camera::{CameraModel, Mount};
use crate::geometry::{FloorDisparityPlane, GroundFrame, Pose2, mount_from_plane};
use crate::stereo::DisparityImage;
use histogram::HistogramFloor;
use search::FloorSearch;
pub use search::fit_floor_in_box;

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
    /// Plausible mounts only: pitch range, degrees (a robot camera sees ahead, not its feet;
    /// a wall taken for the floor would look up by 90° less the camera's pitch).
    pub pitch_range_deg: [f64; 2],
    /// Part of the image, from the bottom, searched densely for the floor plane (0–1].
    pub search_fraction: f64,
    /// Hypotheses of the dense floor search.
    pub search_iterations: u32,
    /// Strong verdict: least floor support, share of the image's pixels.
    pub strong_min_pixels_fraction: f64,
    /// Strong verdict: least share of the image's rows the support spans.
    pub strong_min_rows_fraction: f64,
    /// Strong verdict: least share of the image width between the support's 5th and 95th
    /// percentile columns.
    pub strong_min_spread: f64,
    /// Strong verdict: largest robust disparity scatter on the floor, pixels.
    pub strong_max_noise_px: f64,
    /// Strong verdict: largest share of the in-view samples lying below the floor
    /// (mismatches and drops; a wrong plane has the floor below it).
    pub strong_max_below_fraction: f64,
    /// Strong estimates in a row, agreeing with the first of them within the anchor's
    /// tolerance (`anchor_max_*`), that replace a reference they all disagree with.
    pub override_frames: u32,
    /// A strong estimate with this many times the strong support (pixels and rows, and
    /// twice the spread, at most 1.0) replaces a disagreeing nominal mount in one frame;
    /// only for frames without odometry (a lone pair has no next frame to agree with).
    pub single_frame_override: f64,
    /// With odometry, the disagreeing frames of an override must also have been taken
    /// from views this far apart in heading, degrees, or [`Self::override_travel_m`]
    /// apart in position: the floor is the same plane from everywhere, a wall filling the
    /// view looks the same only from one place (seen: a robot facing a wall 0.45 m away
    /// replaced a 20° mount by 55° on three frames of the wall).
    pub override_turn_deg: f64,
    /// See [`Self::override_turn_deg`], metres.
    pub override_travel_m: f64,
    /// A strong estimate further than this from the anchored mount (the nominal one, else
    /// the first accepted) in pitch, degrees, is a disagreement (only an override replaces
    /// the reference with it), even within the jump limits of the last accepted one: a
    /// rigid mount moves by a degree or so on a bump, and a walk of small steps is how a
    /// wall near the camera drags the estimate off (strong estimates of 22–24° on a true
    /// 20° facing a wall 0.56 m away).
    pub anchor_max_pitch_deg: f64,
    /// See [`Self::anchor_max_pitch_deg`], metres of height.
    pub anchor_max_height_m: f64,
    /// See [`Self::anchor_max_pitch_deg`], degrees of roll.
    pub anchor_max_roll_deg: f64,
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
            pitch_range_deg: [-10.0, 60.0],
            search_fraction: 0.75,
            search_iterations: 300,
            strong_min_pixels_fraction: 0.02,
            strong_min_rows_fraction: 0.10,
            strong_min_spread: 0.20,
            strong_max_noise_px: 1.0,
            strong_max_below_fraction: 0.10,
            override_frames: 3,
            single_frame_override: 3.0,
            override_turn_deg: 25.0,
            override_travel_m: 0.3,
            anchor_max_pitch_deg: 2.5,
            anchor_max_height_m: 0.04,
            anchor_max_roll_deg: 2.5,
        }
    }
}

/// How sure an estimate is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    /// Enough floor, spread over the image, fitting well: fit to be the reference.
    Strong,
    /// Too little floor or a poor fit: never the reference.
    Weak,
}

/// The quality figures of a floor estimate (the dense refinement's support).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FloorSupport {
    /// Floor pixels of the dense refinement (every second pixel of every second row
    /// counted, ×4).
    pub pixels: usize,
    /// Share of the image's rows holding floor support.
    pub rows_fraction: f64,
    /// Share of the image width between the support's 5th and 95th percentile columns.
    pub spread: f64,
    /// Robust scatter of the floor's disparity about the fit (σ from the median absolute
    /// residual), pixels.
    pub noise_px: f64,
    /// Share of the in-view search samples below the plane.
    pub below_fraction: f64,
}

/// Why an estimate was not accepted.
#[derive(Debug, Clone, PartialEq)]
pub enum RejectReason {
    /// No plausible floor plane was found (`sampled`: the paper's ground points found).
    NoFloorPlane { sampled: usize },
    /// The estimate jumped too far from the reference.
    Jump {
        what: &'static str,
        change: f64,
        limit: f64,
        unit: &'static str,
    },
    /// The estimate is weak: `why` names the first figure short of a strong verdict.
    Weak { why: String },
    /// The estimate lies too far from the anchored mount (the nominal one, else the first
    /// accepted), though within the jump limits of the last.
    Drift {
        what: &'static str,
        change: f64,
        limit: f64,
        unit: &'static str,
    },
    /// The estimate is a plane `below_m` metres below the floor in use, which this frame
    /// still shows nearer the robot (`floor_share` of the image): a drop, not a changed
    /// mount. The mount in use stands, confirmed by this frame.
    LowerFloor { below_m: f64, floor_share: f64 },
    /// The estimate is a plane parallel to the accepted floor and `below_m` metres below it,
    /// beyond the height jump limit: a lower floor beyond a drop (or a camera moved up on
    /// its robot, for a calibration reset); it never replaces the floor.
    BelowAcceptedFloor { below_m: f64 },
}

impl std::fmt::Display for RejectReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RejectReason::NoFloorPlane { sampled } => write!(
                f,
                "no floor plane found ({sampled} row-histogram ground points, no plausible plane over the view)"
            ),
            RejectReason::Jump {
                what,
                change,
                limit,
                unit,
            } => write!(
                f,
                "{what} changed by {change:.3} {unit} from the reference, limit {limit:.3} {unit}"
            ),
            RejectReason::Weak { why } => write!(f, "weak estimate: {why}"),
            RejectReason::Drift {
                what,
                change,
                limit,
                unit,
            } => write!(
                f,
                "{what} is {change:.3} {unit} from the anchored mount (the nominal one, else the first accepted), limit {limit:.3} {unit}"
            ),
            RejectReason::LowerFloor {
                below_m,
                floor_share,
            } => write!(
                f,
                "a plane {below_m:.3} m below the floor in use, which still fills {:.1} % of the image nearer the robot: a drop beyond the floor, the mount in use stands",
                100.0 * floor_share
            ),
            RejectReason::BelowAcceptedFloor { below_m } => write!(
                f,
                "a plane {below_m:.3} m below the accepted floor and parallel to it: a lower floor beyond a drop, never taken as the floor (if the camera was moved on the robot, reset the calibration)"
            ),
        }
    }
}

/// Something about the reference that the frame's user must hear.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CalibrationNotice {
    /// Strong estimates disagree with the nominal mount of camera.json beyond the sanity
    /// limits; `replaced` once the nominal gave way (after `seen` of `needed` frames, or at
    /// once on overwhelming support).
    NominalDisagrees {
        nominal: Mount,
        measured: Mount,
        seen: u32,
        needed: u32,
        replaced: bool,
    },
    /// Strong estimates kept disagreeing with the last accepted reference and replaced it.
    ReferenceReplaced { previous: Mount, current: Mount },
}

/// The outcome of one frame's re-calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundEstimate {
    /// The mount the rest of the pipeline uses for this frame: this frame's estimate when
    /// accepted (or, weak, when there is no reference), else the reference; `None` when there
    /// is neither.
    pub mount: Option<Mount>,
    /// This frame's measurement, accepted or not.
    pub measured: Option<Mount>,
    /// Inliers of the paper's row-histogram RANSAC (its ground points).
    pub inliers: usize,
    /// `None` when accepted.
    pub rejected: Option<RejectReason>,
    /// The measurement's quality figures.
    pub support: Option<FloorSupport>,
    /// The measurement's verdict.
    pub verdict: Option<Verdict>,
    /// Whether the mount in use is a weak estimate (no reference to fall back on).
    pub weak_in_use: bool,
    /// Whether the mount in use was found by a strong estimate (this frame's or an earlier
    /// one), not only the nominal mount or a weak estimate.
    pub confirmed: bool,
    pub notice: Option<CalibrationNotice>,
}

impl GroundEstimate {
    pub fn accepted(&self) -> bool {
        self.rejected.is_none()
    }

    /// Whether this frame's floor confirms the mount in use: its strong estimate accepted,
    /// or the floor in use seen nearer than a lower plane beyond it.
    pub fn floor_in_use_seen(&self) -> bool {
        (self.accepted() && !self.weak_in_use)
            || matches!(self.rejected, Some(RejectReason::LowerFloor { .. }))
    }
}

/// On-line ground re-calibration with its state across frames.
#[derive(Debug)]
pub struct GroundCalibrator {
    config: GroundConfig,
    camera: CameraModel,
    nominal: Option<Mount>,
    last_accepted: Option<Mount>,
    /// The mount the reference may not drift away from in small steps: the nominal one,
    /// else the first accepted, until an override replaces it.
    anchor: Option<Mount>,
    /// Strong estimates in a row that disagree with the reference.
    disagreeing: Option<Disagreement>,
    histogram: HistogramFloor,
    search: FloorSearch,
    learned: Vec<f32>,
}

/// A run of strong estimates that disagree with the reference and agree with the first of
/// them, and how far apart the views they came from lie.
#[derive(Debug, Clone, Copy)]
struct Disagreement {
    first: Mount,
    seen: u32,
    first_pose: Option<Pose2>,
    /// Largest heading change (radians) and distance (metres) from the first view.
    turned_rad: f64,
    travelled_m: f64,
}

impl Disagreement {
    fn new(first: Mount, pose: Option<Pose2>) -> Self {
        Self {
            first,
            seen: 1,
            first_pose: pose,
            turned_rad: 0.0,
            travelled_m: 0.0,
        }
    }

    /// Counts one more agreeing frame, taken at `pose`.
    fn add(&mut self, pose: Option<Pose2>) {
        self.seen += 1;
        if let (Some(a), Some(b)) = (self.first_pose, pose) {
            let turn = crate::geometry::heading_change(a.theta, b.theta);
            self.turned_rad = self.turned_rad.max(turn.abs());
            self.travelled_m = self.travelled_m.max((b.x - a.x).hypot(b.y - a.y));
        }
    }

    /// Whether the views differ enough (always, for frames without odometry).
    fn views_differ(&self, config: &GroundConfig) -> bool {
        self.first_pose.is_none()
            || self.turned_rad >= config.override_turn_deg.to_radians()
            || self.travelled_m >= config.override_travel_m
    }
}

/// A strong estimate of this frame, as the sanity check judges it.
#[derive(Debug, Clone, Copy)]
struct Measured {
    mount: Mount,
    support: FloorSupport,
    /// See [`search::FloorFound::median_row`].
    median_row: f64,
    /// The frame's odometry pose, if known.
    pose: Option<Pose2>,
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

/// Floors a robot camera can face: pitch, roll and height within the config.
fn plausible_mount(config: &GroundConfig, m: &Mount) -> bool {
    let [h0, h1] = config.height_range_m;
    let [p0, p1] = config.pitch_range_deg;
    (p0..=p1).contains(&m.pitch_rad.to_degrees())
        && m.roll_rad.to_degrees().abs() <= config.max_abs_roll_deg
        && (h0..=h1).contains(&m.height_m)
}

/// [`plausible_mount`] of the camera-frame plane `n · P + h = 0`.
fn plausible_plane(config: &GroundConfig, n: &nalgebra::Vector3<f64>, h: f64) -> bool {
    plausible_mount(config, &mount_from_plane((*n).into(), h))
}

/// The first sanity limit `m` breaks against `reference`.
fn jump(config: &GroundConfig, reference: &Mount, m: &Mount) -> Option<RejectReason> {
    let limits = [
        config.max_pitch_jump_deg,
        config.max_height_jump_m,
        config.max_roll_jump_deg,
    ];
    beyond(reference, m, limits).map(|(what, change, limit, unit)| RejectReason::Jump {
        what,
        change,
        limit,
        unit,
    })
}

/// The first anchor limit `m` breaks against `anchor`.
fn drift(config: &GroundConfig, anchor: &Mount, m: &Mount) -> Option<RejectReason> {
    let limits = [
        config.anchor_max_pitch_deg,
        config.anchor_max_height_m,
        config.anchor_max_roll_deg,
    ];
    beyond(anchor, m, limits).map(|(what, change, limit, unit)| RejectReason::Drift {
        what,
        change,
        limit,
        unit,
    })
}

/// The first of pitch, height, roll (limits in degrees, metres, degrees) in which `m`
/// differs from `reference` by more than its limit: name, change, limit, unit.
fn beyond(
    reference: &Mount,
    m: &Mount,
    [pitch_deg, height_m, roll_deg]: [f64; 3],
) -> Option<(&'static str, f64, f64, &'static str)> {
    [
        (
            "pitch",
            (m.pitch_rad - reference.pitch_rad).to_degrees().abs(),
            pitch_deg,
            "deg",
        ),
        (
            "height",
            (m.height_m - reference.height_m).abs(),
            height_m,
            "m",
        ),
        (
            "roll",
            (m.roll_rad - reference.roll_rad).to_degrees().abs(),
            roll_deg,
            "deg",
        ),
    ]
    .into_iter()
    .find(|&(_, change, limit, _)| change > limit)
}

impl GroundConfig {
    fn validate(&self, camera: &CameraModel) -> Result<(), GroundError> {
        let c = self;
        if c.sample_rows < 2 || c.sample_rows > camera.height {
            return Err(config_error(
                "sample_rows",
                f64::from(c.sample_rows),
                "2 to the image height",
            ));
        }
        for (field, v) in [
            ("bottom_fraction", c.bottom_fraction),
            ("search_fraction", c.search_fraction),
        ] {
            if !(v > 0.0 && v <= 1.0) {
                return Err(config_error(field, v, "in (0, 1]"));
            }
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
        for (field, v) in [
            ("min_peak_share", c.min_peak_share),
            ("strong_min_pixels_fraction", c.strong_min_pixels_fraction),
            ("strong_min_rows_fraction", c.strong_min_rows_fraction),
            ("strong_min_spread", c.strong_min_spread),
            ("strong_max_below_fraction", c.strong_max_below_fraction),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(config_error(field, v, "0 to 1"));
            }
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
            ("strong_max_noise_px", c.strong_max_noise_px),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(config_error(field, v, "a positive number"));
            }
        }
        if !(c.single_frame_override.is_finite() && c.single_frame_override >= 1.0) {
            return Err(config_error(
                "single_frame_override",
                c.single_frame_override,
                "at least 1",
            ));
        }
        for (field, v) in [
            ("override_turn_deg", c.override_turn_deg),
            ("override_travel_m", c.override_travel_m),
            ("anchor_max_pitch_deg", c.anchor_max_pitch_deg),
            ("anchor_max_height_m", c.anchor_max_height_m),
            ("anchor_max_roll_deg", c.anchor_max_roll_deg),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(config_error(field, v, "a non-negative number"));
            }
        }
        if c.override_frames == 0 || c.search_iterations == 0 {
            return Err(config_error(
                if c.override_frames == 0 {
                    "override_frames"
                } else {
                    "search_iterations"
                },
                0.0,
                "at least 1",
            ));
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
        Ok(())
    }

    /// The verdict on `s` for an image of `pixels` pixels and `rows` rows, with the first
    /// figure that falls short of a strong one.
    fn verdict(&self, s: &FloorSupport, pixels: usize) -> (Verdict, Option<String>) {
        let need_pixels = self.strong_min_pixels_fraction * pixels as f64;
        let why = if (s.pixels as f64) < need_pixels {
            Some(format!(
                "{} floor pixels, {need_pixels:.0} needed ({:.1} % of the image)",
                s.pixels,
                100.0 * self.strong_min_pixels_fraction
            ))
        } else if s.rows_fraction < self.strong_min_rows_fraction {
            Some(format!(
                "floor in {:.1} % of the rows, {:.1} % needed",
                100.0 * s.rows_fraction,
                100.0 * self.strong_min_rows_fraction
            ))
        } else if s.spread < self.strong_min_spread {
            Some(format!(
                "floor spread over {:.1} % of the width, {:.1} % needed",
                100.0 * s.spread,
                100.0 * self.strong_min_spread
            ))
        } else if s.noise_px > self.strong_max_noise_px {
            Some(format!(
                "floor disparity scatter {:.2} px, at most {:.2} px",
                s.noise_px, self.strong_max_noise_px
            ))
        } else if s.below_fraction > self.strong_max_below_fraction {
            Some(format!(
                "{:.1} % of the view lies below the floor, at most {:.1} %",
                100.0 * s.below_fraction,
                100.0 * self.strong_max_below_fraction
            ))
        } else {
            None
        };
        (
            if why.is_some() {
                Verdict::Weak
            } else {
                Verdict::Strong
            },
            why,
        )
    }

    /// Whether `s` is overwhelming: `single_frame_override` times the strong support.
    fn overwhelming(&self, s: &FloorSupport, pixels: usize) -> bool {
        let k = self.single_frame_override;
        s.pixels as f64 >= k * self.strong_min_pixels_fraction * pixels as f64
            && s.rows_fraction >= (k * self.strong_min_rows_fraction).min(1.0)
            && s.spread >= (2.0 * self.strong_min_spread).min(1.0)
    }
}

impl GroundCalibrator {
    /// A calibrator for `camera`, starting from its nominal mount if it has one.
    pub fn new(config: GroundConfig, camera: &CameraModel) -> Result<Self, GroundError> {
        Self::for_binned_images(config, camera, 1)
    }

    /// A calibrator for the images of `camera` binned `binning` × `binning` (`camera` is
    /// the binned camera, see [`CameraModel::binned`]). The search's plane tolerances,
    /// set for full-resolution pixels, shrink by `binning`, and the strong verdict's floor
    /// scatter limit (`strong_max_noise_px`) by √`binning`: a binned pixel's disparity is
    /// the match of blocks of `binning`² pixels, which scatters less than `binning` full
    /// pixels (on the `cycles` floor 0.55 binned pixels against 0.85 at full resolution,
    /// 2 × 2 binning), and a scatter limit of half a binned pixel made that floor weak.
    pub fn for_binned_images(
        mut config: GroundConfig,
        camera: &CameraModel,
        binning: u32,
    ) -> Result<Self, GroundError> {
        config.validate(camera)?;
        config.strong_max_noise_px /= f64::from(binning.max(1)).sqrt();
        Ok(Self {
            nominal: camera.mount,
            last_accepted: None,
            anchor: camera.mount,
            disagreeing: None,
            histogram: HistogramFloor::new(&config, camera),
            search: FloorSearch::new(&config, camera, binning),
            learned: vec![-1.0; camera.height as usize],
            camera: camera.clone(),
            config,
        })
    }

    /// The mount in use before this frame: last accepted estimate, else the nominal one.
    pub fn reference(&self) -> Option<Mount> {
        self.last_accepted.or(self.nominal)
    }

    /// The nominal mount of camera.json, if any.
    pub fn nominal(&self) -> Option<Mount> {
        self.nominal
    }

    /// The state a restart keeps (see [`crate::state`]).
    pub fn state(&self) -> crate::state::CalibrationState {
        crate::state::CalibrationState {
            last_accepted: self.last_accepted.map(Into::into),
            anchor: self.anchor.map(Into::into),
            learned: self.learned.clone(),
            disagreeing: self.disagreeing.map(|d| crate::state::DisagreementState {
                first: d.first.into(),
                seen: d.seen,
                first_pose: d.first_pose,
                turned_rad: d.turned_rad,
                travelled_m: d.travelled_m,
            }),
            sampler_rng: Some([self.search.rng_state(), self.histogram.rng_state()]),
        }
    }

    /// Takes up a state saved by [`Self::state`] for the same camera; on an error nothing
    /// changes. The calibrator then goes on as the saved one would have, to the bit: the
    /// same run of disagreeing estimates, the same random samples.
    pub fn restore(
        &mut self,
        state: &crate::state::CalibrationState,
    ) -> Result<(), crate::state::StateError> {
        use crate::state::StateError;
        if state.learned.len() != self.learned.len() {
            return Err(StateError::ProfileRows {
                rows: state.learned.len(),
                expected: self.learned.len(),
            });
        }
        let max = self.camera.width as f32;
        if let Some((row, &value)) = state
            .learned
            .iter()
            .enumerate()
            .find(|&(_, &d)| !(d == -1.0 || (d.is_finite() && d >= 0.0 && d <= max)))
        {
            return Err(StateError::ProfileValue { row, value });
        }
        let last_accepted = state
            .last_accepted
            .map(|m| m.to_mount("last accepted"))
            .transpose()?;
        let anchor = state.anchor.map(|m| m.to_mount("anchor")).transpose()?;
        let disagreeing = state
            .disagreeing
            .map(|d| -> Result<Disagreement, StateError> {
                Ok(Disagreement {
                    first: d.first.to_mount("disagreeing")?,
                    seen: d.seen,
                    first_pose: d.first_pose,
                    turned_rad: d.turned_rad,
                    travelled_m: d.travelled_m,
                })
            })
            .transpose()?;
        self.last_accepted = last_accepted;
        self.anchor = anchor;
        self.disagreeing = disagreeing;
        self.learned.copy_from_slice(&state.learned);
        if let Some([search, histogram]) = state.sampler_rng {
            self.search.set_rng_state(search);
            self.histogram.set_rng_state(histogram);
        }
        Ok(())
    }

    /// Forgets the estimates and returns to the nominal mount.
    pub fn reset(&mut self) {
        self.last_accepted = None;
        self.anchor = self.nominal;
        self.disagreeing = None;
        self.learned.fill(-1.0);
    }

    /// Estimates the mount from this frame's disparity and updates the state.
    pub fn estimate(&mut self, disparity: &DisparityImage) -> Result<GroundEstimate, GroundError> {
        self.estimate_at(disparity, None)
    }

    /// Like [`Self::estimate`], for a frame taken at the odometry pose `pose`: an override
    /// of the reference then also needs views that differ (see
    /// [`GroundConfig::override_turn_deg`]), and no single frame overrides a nominal mount.
    pub fn estimate_at(
        &mut self,
        disparity: &DisparityImage,
        pose: Option<Pose2>,
    ) -> Result<GroundEstimate, GroundError> {
        let pose = pose.filter(|p| p.is_finite());
        if disparity.width() != self.camera.width || disparity.height() != self.camera.height {
            return Err(GroundError::Size {
                width: disparity.width(),
                height: disparity.height(),
                expected_width: self.camera.width,
                expected_height: self.camera.height,
            });
        }
        let histogram = self.histogram.fit(&self.config, &self.camera, disparity);
        let inliers = histogram.map_or(0, |f| f.inliers);
        let seeds = [
            histogram.map(|f| GroundFrame::new(&self.camera, &f.mount).floor_plane()),
            self.reference()
                .map(|m| GroundFrame::new(&self.camera, &m).floor_plane()),
        ];
        let seeds: Vec<FloorDisparityPlane> = seeds.into_iter().flatten().collect();
        let found = self
            .search
            .find(&self.config, &self.camera, disparity, &seeds)
            .and_then(|f| Some((f.plane.to_mount(&self.camera)?, f.support, f.median_row)));
        if self.config.model == FloorModelKind::Learned {
            self.learn_profile(disparity);
        }
        let Some((measured, support, median_row)) = found else {
            return Ok(GroundEstimate {
                mount: self.reference(),
                measured: None,
                inliers,
                rejected: Some(RejectReason::NoFloorPlane {
                    sampled: self.histogram.sampled(),
                }),
                support: None,
                verdict: None,
                weak_in_use: false,
                confirmed: self.last_accepted.is_some(),
                notice: None,
            });
        };
        let pixels = self.camera.width as usize * self.camera.height as usize;
        let (verdict, why) = self.config.verdict(&support, pixels);
        let mut out = GroundEstimate {
            mount: self.reference(),
            measured: Some(measured),
            inliers,
            rejected: None,
            support: Some(support),
            verdict: Some(verdict),
            weak_in_use: false,
            confirmed: false,
            notice: None,
        };
        if let Some(why) = why {
            // Weak: never the reference; alone it is all there is for this frame.
            self.disagreeing = None;
            out.rejected = Some(RejectReason::Weak { why });
            if out.mount.is_none() {
                out.mount = Some(measured);
                out.weak_in_use = true;
            }
        } else {
            let seen = Measured {
                mount: measured,
                support,
                median_row,
                pose,
            };
            self.judge_strong(&seen, pixels, disparity, &mut out);
        }
        out.confirmed =
            !out.weak_in_use && self.last_accepted.is_some() && out.mount == self.last_accepted;
        Ok(out)
    }

    /// The sanity check of a strong estimate (of a frame taken at `pose`, if known) against
    /// the reference and the anchor, and the override of a reference that strong estimates
    /// keep disagreeing with.
    fn judge_strong(
        &mut self,
        seen: &Measured,
        pixels: usize,
        disparity: &DisparityImage,
        out: &mut GroundEstimate,
    ) {
        let (measured, support, pose) = (seen.mount, &seen.support, seen.pose);
        let Some(reference) = self.reference() else {
            self.accept(measured, out);
            return;
        };
        // Against the reference and the anchor: small steps, each within the limits of the
        // last, must not walk the reference away (seen: 21.6° → 24.2° → 34.2° … 49° on
        // frames of a wall, true 20°).
        let reason = jump(&self.config, &reference, &measured)
            .or_else(|| self.anchor.and_then(|a| drift(&self.config, &a, &measured)));
        let Some(reason) = reason else {
            self.accept(measured, out);
            return;
        };
        let lower = self
            .lower_floor_beyond(&reference, seen, pixels, disparity)
            .or_else(|| self.below_accepted_floor(&reference, &measured));
        if let Some(lower) = lower {
            // A view over a drop says nothing against the mount: it breaks a run.
            self.disagreeing = None;
            out.rejected = Some(lower);
            return;
        }
        let run = match self.disagreeing.as_mut() {
            // Agreeing within the anchor's tolerance: the floor from another view gives the
            // same mount within the noise; a wall's foot seen while turning does not (within
            // the jump limits it did, and replaced a 20° mount by 23.7°).
            Some(run) if drift(&self.config, &run.first, &measured).is_none() => {
                run.add(pose);
                *run
            }
            _ => Disagreement::new(measured, pose),
        };
        self.disagreeing = Some(run);
        let (seen, needed) = (run.seen, self.config.override_frames);
        let nominal_only = self.last_accepted.is_none();
        let replace = (seen >= needed && run.views_differ(&self.config))
            || (nominal_only && pose.is_none() && self.config.overwhelming(support, pixels));
        out.notice = Some(if nominal_only {
            CalibrationNotice::NominalDisagrees {
                nominal: reference,
                measured,
                seen,
                needed,
                replaced: replace,
            }
        } else {
            CalibrationNotice::ReferenceReplaced {
                previous: reference,
                current: measured,
            }
        });
        if replace {
            self.accept(measured, out);
            self.anchor = Some(measured);
        } else {
            if !nominal_only {
                // Not replaced yet: a jump, reported as such.
                out.notice = None;
            }
            out.rejected = Some(reason);
        }
    }

    /// A strong plane found lower than the reference (by more than the anchor's height
    /// tolerance) while this frame still shows the reference floor nearer the robot: the
    /// reference refined on this frame's pixels stays within the anchor's tolerance of it,
    /// with strong support (the share below it aside: the lower plane lies there) whose
    /// middle row lies nearer than the lower plane's. The robot stands on the floor it sees
    /// nearest, so the lower plane lies beyond a drop. Seen: a robot turning by a stair's
    /// edge had its 0.45 m mount replaced by 0.66 m, the lower floor's (three frames over
    /// the drop, views 25° apart), and took the floor it stood on for an obstacle.
    fn lower_floor_beyond(
        &mut self,
        reference: &Mount,
        measured: &Measured,
        pixels: usize,
        disparity: &DisparityImage,
    ) -> Option<RejectReason> {
        let below_m = measured.mount.height_m - reference.height_m;
        if below_m <= self.config.anchor_max_height_m {
            return None;
        }
        let seed = GroundFrame::new(&self.camera, reference).floor_plane();
        let floor = self
            .search
            .refine_and_measure(&self.config, &self.camera, disparity, seed)?;
        let floor_mount = floor.plane.to_mount(&self.camera)?;
        let support = FloorSupport {
            below_fraction: 0.0,
            ..floor.support
        };
        let strong = self.config.verdict(&support, pixels).1.is_none();
        let same = drift(&self.config, reference, &floor_mount).is_none();
        (strong && same && floor.median_row > measured.median_row).then(|| {
            RejectReason::LowerFloor {
                below_m,
                floor_share: floor.support.pixels as f64 / pixels.max(1) as f64,
            }
        })
    }

    /// A strong plane parallel to an accepted reference (within the jump limits in pitch
    /// and roll) but lower by more than the height jump limit: never an override, even
    /// where the reference floor is out of view. A camera does not rise on its robot by a
    /// tenth of a metre while it drives; a lower floor beyond a drop looks like that from
    /// everywhere near it. A robot stopped at a stair's edge, facing it, sees only the lower
    /// floor (its nearest floor ray reaches 0.4 m ahead); taken as the floor, it would
    /// clear the stair from the memory and plan over the edge. A camera really moved is
    /// for a calibration reset; a nominal mount (nothing accepted yet) still gives way.
    fn below_accepted_floor(&self, reference: &Mount, measured: &Mount) -> Option<RejectReason> {
        let below_m = measured.height_m - reference.height_m;
        let c = &self.config;
        // Within the jump limits in pitch and roll, the height left free.
        let parallel_limits = [c.max_pitch_jump_deg, f64::INFINITY, c.max_roll_jump_deg];
        let parallel = beyond(reference, measured, parallel_limits).is_none();
        (self.last_accepted.is_some() && parallel && below_m > c.max_height_jump_m)
            .then_some(RejectReason::BelowAcceptedFloor { below_m })
    }

    fn accept(&mut self, measured: Mount, out: &mut GroundEstimate) {
        self.last_accepted = Some(measured);
        self.anchor.get_or_insert(measured);
        self.disagreeing = None;
        out.mount = Some(measured);
        out.rejected = None;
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

    /// Learned mode: updates the per-row floor disparity with this frame's row peaks.
    fn learn_profile(&mut self, disparity: &DisparityImage) {
        let (w, h) = (self.camera.width, self.camera.height);
        let rate = self.config.learn_rate as f32;
        for v in 0..h {
            if let Some((d, _)) = self.histogram.peak(&self.config, disparity, v, (0, w)) {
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
