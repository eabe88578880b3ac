//! The stereo camera model: pinhole intrinsics of the rectified left camera, the baseline,
//! and the nominal mount on the robot.
//!
//! Disparity and depth follow the rectified-pair relation `Z = fx · B / (d + doffs)` (paper
//! eq. 1 with `f / p_x = fx`); `doffs` is the principal-point offset between the two
//! rectified images (Middlebury convention, 0 for most cameras).
//!
//! Units: pixels for intrinsics, metres for lengths, radians inside. The JSON form
//! (`camera.json`) carries the mount in degrees, as the CLI contract says.

use serde::{Deserialize, Serialize};

/// Largest image side accepted, in pixels: keeps buffers bounded on absurd input.
pub const MAX_IMAGE_SIDE_PX: u32 = 8192;
/// Largest disparity search range accepted, in pixels.
pub const MAX_DISPARITY_LIMIT: u32 = 512;
/// The search must step in these units: the SGM kernels are unrolled by 16.
pub const DISPARITY_STEP: u32 = 16;

/// The largest disparity search range for an image `width` pixels wide: min(512, width/2),
/// down to a multiple of 16 (at least 16). A range over half the width leaves most columns
/// unable to search it.
pub fn disparity_limit(width: u32) -> u32 {
    let limit = MAX_DISPARITY_LIMIT.min(width / 2);
    (limit - limit % DISPARITY_STEP).max(DISPARITY_STEP)
}

/// Errors of the camera model.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("camera file {path} is not valid camera JSON")]
    Parse {
        path: String,
        source: serde_json::Error,
    },
    #[error("camera field `{field}` = {value} is out of range: {expected}")]
    OutOfRange {
        field: &'static str,
        value: f64,
        expected: &'static str,
    },
}

/// How the camera sits on the robot, relative to the floor.
///
/// Ground frame (REP 103): origin on the floor below the left optical centre, x forward (the
/// optical axis projected on the floor), y left, z up.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mount {
    /// Optical axis below the horizontal, radians (the paper's Θ is π/2 − pitch).
    pub pitch_rad: f64,
    /// Height of the left optical centre above the floor, metres (the paper's H).
    pub height_m: f64,
    /// Rotation about the forward axis, radians, positive when the camera's right side is
    /// lower (right-hand rule about x forward).
    pub roll_rad: f64,
}

impl Mount {
    /// A mount from degrees and metres, as written in JSON.
    pub fn from_degrees(pitch_deg: f64, height_m: f64, roll_deg: f64) -> Self {
        Self {
            pitch_rad: pitch_deg.to_radians(),
            height_m,
            roll_rad: roll_deg.to_radians(),
        }
    }

    pub(crate) fn validate(&self) -> Result<(), CameraError> {
        check(
            "mount.pitch_deg",
            self.pitch_rad.to_degrees(),
            (-89.0, 89.0),
            "between -89 and 89 degrees",
        )?;
        check(
            "mount.roll_deg",
            self.roll_rad.to_degrees(),
            (-60.0, 60.0),
            "between -60 and 60 degrees",
        )?;
        check(
            "mount.height_m",
            self.height_m,
            (0.01, 10.0),
            "between 0.01 and 10 metres",
        )
    }
}

/// The rectified stereo camera.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraModel {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Distance between the optical centres, metres.
    pub baseline_m: f64,
    /// Principal-point offset between the rectified images, pixels (`Z = fx·B/(d+doffs)`).
    pub doffs_px: f64,
    /// Disparity search range, pixels; `None` derives it from the mount.
    pub max_disparity: Option<u32>,
    /// Nominal mount that re-calibration starts from and checks against.
    pub mount: Option<Mount>,
}

/// `camera.json` as written on disk (degrees at the edge).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraJson {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub baseline_m: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub doffs_px: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_disparity: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mount: Option<MountJson>,
}

/// The mount in `camera.json`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MountJson {
    pub pitch_deg: f64,
    pub height_m: f64,
    #[serde(default)]
    pub roll_deg: f64,
}

impl From<Mount> for MountJson {
    fn from(m: Mount) -> Self {
        Self {
            pitch_deg: m.pitch_rad.to_degrees(),
            height_m: m.height_m,
            roll_deg: m.roll_rad.to_degrees(),
        }
    }
}

fn check(
    field: &'static str,
    value: f64,
    (lo, hi): (f64, f64),
    expected: &'static str,
) -> Result<(), CameraError> {
    if value.is_finite() && value >= lo && value <= hi {
        Ok(())
    } else {
        Err(CameraError::OutOfRange {
            field,
            value,
            expected,
        })
    }
}

impl TryFrom<CameraJson> for CameraModel {
    type Error = CameraError;

    fn try_from(j: CameraJson) -> Result<Self, CameraError> {
        let cam = CameraModel {
            width: j.width,
            height: j.height,
            fx: j.fx,
            fy: j.fy,
            cx: j.cx,
            cy: j.cy,
            baseline_m: j.baseline_m,
            doffs_px: j.doffs_px.unwrap_or(0.0),
            max_disparity: j.max_disparity,
            mount: j
                .mount
                .map(|m| Mount::from_degrees(m.pitch_deg, m.height_m, m.roll_deg)),
        };
        cam.validate()?;
        Ok(cam)
    }
}

impl From<&CameraModel> for CameraJson {
    fn from(c: &CameraModel) -> Self {
        Self {
            width: c.width,
            height: c.height,
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
            baseline_m: c.baseline_m,
            doffs_px: (c.doffs_px != 0.0).then_some(c.doffs_px),
            max_disparity: c.max_disparity,
            mount: c.mount.map(MountJson::from),
        }
    }
}

impl CameraModel {
    /// Parses and validates the text of `camera.json`; `path` names it in errors.
    pub fn from_json(text: &str, path: &str) -> Result<Self, CameraError> {
        let json: CameraJson = serde_json::from_str(text).map_err(|source| CameraError::Parse {
            path: path.to_owned(),
            source,
        })?;
        Self::try_from(json)
    }

    /// Checks every field for a finite, physically sensible value.
    pub fn validate(&self) -> Result<(), CameraError> {
        let side = (1.0, f64::from(MAX_IMAGE_SIDE_PX));
        check("width", f64::from(self.width), side, "1 to 8192 pixels")?;
        check("height", f64::from(self.height), side, "1 to 8192 pixels")?;
        check(
            "fx",
            self.fx,
            (1.0, 1e6),
            "a focal length of 1 to 1e6 pixels",
        )?;
        check(
            "fy",
            self.fy,
            (1.0, 1e6),
            "a focal length of 1 to 1e6 pixels",
        )?;
        check(
            "cx",
            self.cx,
            (-f64::from(self.width), 2.0 * f64::from(self.width)),
            "within one image width of the image",
        )?;
        check(
            "cy",
            self.cy,
            (-f64::from(self.height), 2.0 * f64::from(self.height)),
            "within one image height of the image",
        )?;
        check(
            "baseline_m",
            self.baseline_m,
            (1e-3, 10.0),
            "between 0.001 and 10 metres",
        )?;
        check(
            "doffs_px",
            self.doffs_px,
            (-f64::from(self.width), f64::from(self.width)),
            "smaller than the image width in magnitude",
        )?;
        if let Some(d) = self.max_disparity {
            check(
                "max_disparity",
                f64::from(d),
                (1.0, f64::from(disparity_limit(self.width))),
                "1 to min(512, width/2) pixels, rounded down to a multiple of 16",
            )?;
        }
        if let Some(m) = &self.mount {
            m.validate()?;
        }
        Ok(())
    }

    /// Depth of a point seen with disparity `d`, metres.
    #[inline]
    pub fn depth_from_disparity(&self, d: f64) -> f64 {
        self.fx * self.baseline_m / (d + self.doffs_px)
    }

    /// Disparity of a point at depth `z` metres.
    #[inline]
    pub fn disparity_from_depth(&self, z: f64) -> f64 {
        self.fx * self.baseline_m / z - self.doffs_px
    }

    /// Point in the camera frame (x right, y down, z forward) of pixel `(u, v)` at disparity `d`.
    #[inline]
    pub fn point_from_pixel(&self, u: f64, v: f64, d: f64) -> [f64; 3] {
        let z = self.depth_from_disparity(d);
        [
            z * (u - self.cx) * self.fx.recip(),
            z * (v - self.cy) * self.fy.recip(),
            z,
        ]
    }

    /// The camera of its images binned `n` × `n` (each pixel the mean of an `n` × `n` block,
    /// the columns and rows that fill no block dropped; ROS `CameraInfo`'s binning): focal
    /// lengths, principal point, disparity offset and range in binned pixels. Depth is
    /// unchanged: `Z = fx·B / (d + doffs)` scales top and bottom alike. `n` = 1 is the camera.
    pub fn binned(&self, n: u32) -> CameraModel {
        let k = f64::from(n.max(1));
        // Block b covers pixels n·b .. n·b + n − 1, whose centre is n·b + (n − 1)/2.
        let to_binned = |c: f64| (c - (k - 1.0) / 2.0) / k;
        CameraModel {
            width: self.width / n.max(1),
            height: self.height / n.max(1),
            fx: self.fx / k,
            fy: self.fy / k,
            cx: to_binned(self.cx),
            cy: to_binned(self.cy),
            baseline_m: self.baseline_m,
            doffs_px: self.doffs_px / k,
            max_disparity: self.max_disparity.map(|d| d.div_ceil(n.max(1))),
            mount: self.mount,
        }
    }

    /// The disparity search range: `max_disparity` when given, else derived from the mount
    /// (disparity of the nearest floor point in view, the bottom image row), rounded up to a
    /// multiple of 16. Without either, a default of 64 (a 0.075 m-baseline camera sees from
    /// about 0.5 m). At most [`disparity_limit`] (validation refuses a larger `max_disparity`;
    /// a derived range is capped).
    pub fn disparity_range(&self) -> u32 {
        /// Used when neither `max_disparity` nor a mount is known.
        const FALLBACK_DISPARITIES: u32 = 64;
        let raw = match (self.max_disparity, &self.mount) {
            (Some(d), _) => d,
            (None, Some(m)) => {
                let frame = crate::geometry::GroundFrame::new(self, m);
                // Nearest floor point: the bottom row at the image corner that is lowest.
                let v = f64::from(self.height) - 1.0;
                let d = [0.0, f64::from(self.width) - 1.0]
                    .iter()
                    .filter_map(|&u| frame.floor_disparity(u, v))
                    .fold(0.0_f64, f64::max);
                if d > 0.0 {
                    // Margin: a mount off by a few degrees or centimetres sees the floor nearer.
                    (d * 1.25).ceil() as u32
                } else {
                    FALLBACK_DISPARITIES
                }
            }
            (None, None) => FALLBACK_DISPARITIES,
        };
        raw.div_ceil(DISPARITY_STEP)
            .saturating_mul(DISPARITY_STEP)
            .clamp(DISPARITY_STEP, disparity_limit(self.width))
    }
}

/// The OAK-D's rectified camera (640 × 480, 7.5 cm baseline) with a 20° / 0.4 m mount, for
/// the crate's unit tests.
#[cfg(test)]
pub(crate) fn oakd_test_camera() -> CameraModel {
    CameraModel {
        width: 640,
        height: 480,
        fx: 451.0,
        fy: 451.0,
        cx: 299.0,
        cy: 255.0,
        baseline_m: 0.075,
        doffs_px: 0.0,
        max_disparity: None,
        mount: Some(Mount::from_degrees(20.0, 0.4, 0.0)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn oakd() -> CameraModel {
        oakd_test_camera()
    }

    #[test]
    fn derives_range_from_mount() {
        let cam = oakd();
        let r = cam.disparity_range();
        assert_eq!(r % 16, 0);
        // The bottom row sees the floor at 0.49 m depth -> 68.4 px, x1.25 = 85.5 -> 96.
        assert_eq!(r, 96);
    }

    #[test]
    fn rejects_nan_focal_length() {
        let mut cam = oakd();
        cam.fx = f64::NAN;
        let err = cam.validate().expect_err("NaN must be rejected");
        assert!(err.to_string().contains("fx"), "{err}");
    }

    #[test]
    fn json_round_trip() -> Result<(), Box<dyn std::error::Error>> {
        let cam = oakd();
        let text = serde_json::to_string(&CameraJson::from(&cam))?;
        let back = CameraModel::try_from(serde_json::from_str::<CameraJson>(&text)?)?;
        assert_eq!(back.width, 640);
        let m = back.mount.ok_or("mount lost")?;
        assert!((m.pitch_rad - 20f64.to_radians()).abs() < 1e-12);
        Ok(())
    }
}
