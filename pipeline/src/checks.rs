//! Self-checks: when not to trust a frame's output.
//!
//! The pipeline's answers rest on three things it can check about itself: that the images
//! matched (a low share of matched pixels means a blank view, a fault or a wrong pair; with
//! the images swapped, the swapped order matches far better), that the floor is known well
//! (the ground stage's verdict), and that the world it reports is plausible (a drop or an
//! obstacle that covers most of the floor the mount predicts means the mount is wrong, not
//! the world: the paper's floor suppression assumes a right mount). Each failed check is a
//! warning with a kind and a plain message; any of them makes the frame's path untrusted.

use crate::floor::PixelClass;
use crate::geometry::FloorDisparityPlane;
use crate::image::GrayImage;
use crate::stereo::{StereoConfig, StereoError, StereoMatcher};

/// A frame's warning kinds (RESULT.json's `warnings[].kind`, a contract).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WarningKind {
    /// No disparity over floor larger than the robot's footprint (paper's white plane).
    TextureGap,
    /// No floor found and no nominal mount.
    NoCalibration,
    /// The calibration in use is a weak estimate.
    WeakCalibration,
    /// Strong estimates disagree with camera.json's nominal mount.
    NominalMountDisagrees,
    /// Strong estimates kept disagreeing with the accepted reference and replaced it.
    CalibrationReplaced,
    /// Few pixels matched.
    LowMatchRate,
    /// The images match far better in the other order.
    LeftRightSwapped,
    /// An obstacle or a drop covers most of the floor the mount predicts.
    ImplausibleGeometry,
}

impl WarningKind {
    /// Its name in RESULT.json.
    pub fn as_str(&self) -> &'static str {
        match self {
            WarningKind::TextureGap => "texture_gap",
            WarningKind::NoCalibration => "no_calibration",
            WarningKind::WeakCalibration => "weak_calibration",
            WarningKind::NominalMountDisagrees => "nominal_mount_disagrees",
            WarningKind::CalibrationReplaced => "calibration_replaced",
            WarningKind::LowMatchRate => "low_match_rate",
            WarningKind::LeftRightSwapped => "left_right_swapped",
            WarningKind::ImplausibleGeometry => "implausible_geometry",
        }
    }

    /// Whether a frame with this warning gives an untrusted path, as a rule. A texture gap
    /// is a local hole in the map (its cells stay unknown); a replaced reference is now
    /// right.
    pub fn distrusts_frame(&self) -> bool {
        !matches!(
            self,
            WarningKind::TextureGap | WarningKind::CalibrationReplaced
        )
    }
}

/// One warning of a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Warning {
    pub kind: WarningKind,
    /// Image box, pixels: [u0, v0, u1, v1] inclusive, where the warning has a place.
    pub bbox_px: Option<[u32; 4]>,
    pub message: String,
    /// Whether it makes the frame's path untrusted.
    pub distrusts: bool,
}

impl Warning {
    /// A warning without a place, distrusting as its kind does as a rule.
    pub fn new(kind: WarningKind, message: String) -> Self {
        Self {
            kind,
            bbox_px: None,
            message,
            distrusts: kind.distrusts_frame(),
        }
    }
}

/// Configuration of the self-checks.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ChecksConfig {
    /// Below this share of matched pixels the frame warns `low_match_rate` (and the swapped
    /// order is tried).
    pub min_match_rate: f64,
    /// The swapped order must match this many times as many pixels to warn
    /// `left_right_swapped`.
    pub swap_ratio: f64,
    /// Share of the floor's expected view (pixels with disparity where the mount predicts
    /// floor) that one kind of obstacle may cover before the geometry is implausible: drops.
    pub max_drop_share: f64,
    /// The same for positive obstacles, judged only when this frame's strong floor
    /// disagrees with the mount in use (the floor seen with a wrong mount rises as a slope;
    /// a wall in front of the robot may fill the view rightly).
    pub max_obstacle_share: f64,
}

impl Default for ChecksConfig {
    fn default() -> Self {
        Self {
            // Real indoor pairs match 25–95 % (a blank corridor 25 %); swapped pairs ~5 %.
            min_match_rate: 0.15,
            swap_ratio: 1.5,
            // A stair going down 1.5 m ahead covers ~10 % of a 0.45 m camera's floor view.
            max_drop_share: 0.4,
            max_obstacle_share: 0.5,
        }
    }
}

/// Errors of the self-checks.
#[derive(Debug, thiserror::Error)]
pub enum ChecksError {
    #[error("checks config {field} = {value} is out of range: {expected}")]
    Config {
        field: &'static str,
        value: f64,
        expected: &'static str,
    },
    #[error("swap check matcher")]
    Stereo(#[from] StereoError),
}

/// Half-resolution matcher that compares the given and the swapped order of a pair.
#[derive(Debug)]
pub struct SwapCheck {
    matcher: StereoMatcher,
    left: Vec<u16>,
    right: Vec<u16>,
    width: u32,
    height: u32,
}

/// Least image side for the half-resolution swap check, pixels.
const MIN_SWAP_CHECK_SIDE: u32 = 64;

impl SwapCheck {
    /// A check for `width`×`height` pairs searched over `max_disparity` pixels; `None` when
    /// the images are too small to halve.
    pub fn new(
        width: u32,
        height: u32,
        max_disparity: u32,
        stereo: &StereoConfig,
    ) -> Result<Option<Self>, ChecksError> {
        let (w, h) = (width / 2, height / 2);
        if w < MIN_SWAP_CHECK_SIDE || h < MIN_SWAP_CHECK_SIDE {
            return Ok(None);
        }
        let d = (max_disparity / 2).div_ceil(16).max(1) * 16;
        if d >= w {
            return Ok(None);
        }
        let config = StereoConfig {
            max_disparity: d,
            ..stereo.clone()
        };
        Ok(Some(Self {
            matcher: StereoMatcher::new(w, h, config)?,
            left: vec![0; (w * h) as usize],
            right: vec![0; (w * h) as usize],
            width: w,
            height: h,
        }))
    }

    /// Share of matched pixels at half resolution in the given order and swapped.
    pub fn match_rates(
        &mut self,
        left: &GrayImage,
        right: &GrayImage,
    ) -> Result<(f64, f64), ChecksError> {
        halve(left, &mut self.left, self.width, self.height);
        halve(right, &mut self.right, self.width, self.height);
        let (w, h) = (self.width, self.height);
        let as_image = |px: &[u16]| GrayImage::from_vec(w, h, px.to_vec());
        let (l, r) = match (as_image(&self.left), as_image(&self.right)) {
            (Ok(l), Ok(r)) => (l, r),
            _ => return Ok((0.0, 0.0)),
        };
        let given = self.matcher.disparity_from_stereo(&l, &r)?.valid_fraction();
        let swapped = self.matcher.disparity_from_stereo(&r, &l)?.valid_fraction();
        Ok((given, swapped))
    }
}

/// 2×2 box average of `img` into `out` (`w`×`h`, half the image's size).
fn halve(img: &GrayImage, out: &mut [u16], w: u32, h: u32) {
    for v in 0..h {
        for u in 0..w {
            let s: u32 = [(0, 0), (1, 0), (0, 1), (1, 1)]
                .iter()
                .map(|&(du, dv)| u32::from(img.get(2 * u + du, 2 * v + dv)))
                .sum();
            out[(v * w + u) as usize] = (s / 4) as u16;
        }
    }
}

/// Votes of the sign test ([`disparity_sign_votes`]): textured points whose best census
/// match lies clearly at a positive disparity (the given order is right) or clearly at a
/// negative one (the images are swapped).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SignVotes {
    pub positive: u32,
    pub negative: u32,
}

/// Grid step of the sign test's points, pixels: ~1200 points on a 320 × 240 image.
const SIGN_TEST_STEP: usize = 8;
/// Disparities nearer zero than this are left out of both signs: a far surface matches
/// about as well either way there.
const SIGN_TEST_MIN_DISPARITY: usize = 2;
/// A point votes when its best match differs from no match at all: census Hamming distance
/// at most this many of the 62 bits (unrelated windows differ in about 31).
const SIGN_TEST_MAX_MATCH_BITS: u32 = 16;
/// ... and beats the best of the other sign by at least this many bits.
const SIGN_TEST_MARGIN_BITS: u32 = 4;

/// The sign test: at points of a grid, the best census match (Hamming distance of the
/// left signature to the right's at `u − d`) over positive disparities `d` in
/// `SIGN_TEST_MIN_DISPARITY .. max_disparity` against the best over the same negative
/// ones (`right` with its rows mirrored, as [`StereoMatcher::census`] gives them). A
/// rectified pair in the right order puts every surface at positive disparity; in
/// the swapped order at negative ones, which the matcher never searches. No aggregation:
/// ~1200 points × 2 × 30 distances, a small fraction of a frame. The matcher's own match
/// rate tells a swapped pair at full resolution (≤ 12 % matched on the OAK-D pairs), not on
/// binned images (18–40 %: a binned pixel is twice the disparity, more of the view lies
/// near zero where either order matches), which is what this test is for.
pub fn disparity_sign_votes(
    [left, right]: [&[u64]; 2],
    width: usize,
    height: usize,
    max_disparity: usize,
) -> SignVotes {
    let mut votes = SignVotes::default();
    let (lo, hi) = (SIGN_TEST_MIN_DISPARITY, max_disparity.min(width / 2));
    if lo >= hi || left.len() < width * height || right.len() < width * height {
        return votes;
    }
    for v in (SIGN_TEST_STEP..height.saturating_sub(SIGN_TEST_STEP)).step_by(SIGN_TEST_STEP) {
        let (l, r) = (
            &left[v * width..(v + 1) * width],
            &right[v * width..(v + 1) * width],
        );
        for u in (hi..width - hi).step_by(SIGN_TEST_STEP) {
            // The right image's rows are stored mirrored: pixel x at width − 1 − x.
            let cost = |x: usize| (l[u] ^ r[width - 1 - x]).count_ones();
            let best_positive = (lo..hi).map(|d| cost(u - d)).min().unwrap_or(u32::MAX);
            let best_negative = (lo..hi).map(|d| cost(u + d)).min().unwrap_or(u32::MAX);
            let (best, other) = (
                best_positive.min(best_negative),
                best_positive.max(best_negative),
            );
            if best > SIGN_TEST_MAX_MATCH_BITS || other < best + SIGN_TEST_MARGIN_BITS {
                continue;
            }
            if best_positive < best_negative {
                votes.positive += 1;
            } else {
                votes.negative += 1;
            }
        }
    }
    votes
}

impl ChecksConfig {
    pub fn validate(&self) -> Result<(), ChecksError> {
        for (field, v, lo, hi, expected) in [
            ("min_match_rate", self.min_match_rate, 0.0, 1.0, "0 to 1"),
            ("swap_ratio", self.swap_ratio, 1.0, 100.0, "1 to 100"),
            ("max_drop_share", self.max_drop_share, 0.0, 1.0, "0 to 1"),
            (
                "max_obstacle_share",
                self.max_obstacle_share,
                0.0,
                1.0,
                "0 to 1",
            ),
        ] {
            if !(v.is_finite() && v >= lo && v <= hi) {
                return Err(ChecksError::Config {
                    field,
                    value: v,
                    expected,
                });
            }
        }
        Ok(())
    }
}

/// Shares of the floor's expected view (pixels with disparity where the floor plane
/// predicts floor) that are floor, positive and negative.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FloorViewShares {
    pub pixels: usize,
    pub floor: f64,
    pub positive: f64,
    pub negative: f64,
}

/// Counts the classes of the pixels where `plane` predicts floor.
pub fn floor_view_shares(
    classes: &[PixelClass],
    width: u32,
    plane: &FloorDisparityPlane,
) -> FloorViewShares {
    let (mut n, mut floor, mut pos, mut neg) = (0usize, 0usize, 0usize, 0usize);
    for (i, c) in classes.iter().enumerate() {
        let (u, v) = ((i % width as usize) as f64, (i / width as usize) as f64);
        if plane.at(u, v) <= 0.5 {
            continue;
        }
        match c {
            PixelClass::NoData | PixelClass::Ignored => continue,
            PixelClass::Floor => floor += 1,
            PixelClass::Positive => pos += 1,
            PixelClass::Negative => neg += 1,
        }
        n += 1;
    }
    let share = |k: usize| k as f64 / n.max(1) as f64;
    FloorViewShares {
        pixels: n,
        floor: share(floor),
        positive: share(pos),
        negative: share(neg),
    }
}
