//! What of a pipeline outlives a process: the ground re-calibration's state (the last
//! accepted mount, the anchor the sanity check holds it to, the learned per-row floor
//! profile) and the obstacle memory (evidence per cell, where the memory lies in the
//! odometry frame, the last pose). The service keeps one per robot in its state directory
//! so that a restart does not send every robot back to its nominal mount and an empty map.
//!
//! A state is checked against the pipeline it is restored into (the camera's rows, the
//! memory's cell size and side, value ranges) and refused whole with a [`StateError`] when
//! it does not fit: half a state is worse than none.

use crate::camera::{CameraError, CameraModel, Mount};
use crate::geometry::Pose2;
use serde::{Deserialize, Serialize};

/// Why a state cannot be restored into this pipeline.
#[derive(Debug, thiserror::Error)]
pub enum StateError {
    #[error("the learned floor profile has {rows} rows, the camera has {expected}")]
    ProfileRows { rows: usize, expected: usize },
    #[error("learned floor disparity {value} px in row {row} is not a disparity (or −1)")]
    ProfileValue { row: usize, value: f32 },
    #[error(
        "{what} mount (pitch {pitch_rad} rad, height {height_m} m, roll {roll_rad} rad) is not a sensible mount"
    )]
    Mount {
        what: &'static str,
        pitch_rad: f64,
        height_m: f64,
        roll_rad: f64,
    },
    #[error(
        "the memory was saved with {resolution_m} m cells, {side} per side; this pipeline's has {expected_resolution_m} m, {expected_side}"
    )]
    MemoryGeometry {
        resolution_m: f64,
        side: usize,
        expected_resolution_m: f64,
        expected_side: usize,
    },
    #[error("the memory's evidence runs cover {cells} cells, not {expected}")]
    MemoryCells { cells: u64, expected: u64 },
    #[error("evidence {value} is outside −1..={max} (the memory's max_evidence)")]
    Evidence { value: i8, max: i8 },
    #[error("the memory's {what} is not finite")]
    NotFinite { what: &'static str },
    #[error("the state has {found} obstacle memory but this pipeline {expected}")]
    MemoryPresence {
        found: &'static str,
        expected: &'static str,
    },
}

/// A mount in radians and metres, as the state file stores it (exactly, unlike the degrees
/// of camera.json).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MountState {
    pub pitch_rad: f64,
    pub height_m: f64,
    pub roll_rad: f64,
}

impl From<Mount> for MountState {
    fn from(m: Mount) -> Self {
        Self {
            pitch_rad: m.pitch_rad,
            height_m: m.height_m,
            roll_rad: m.roll_rad,
        }
    }
}

impl MountState {
    /// The mount, when it lies in the range camera.json accepts.
    pub fn to_mount(self, what: &'static str) -> Result<Mount, StateError> {
        let m = Mount {
            pitch_rad: self.pitch_rad,
            height_m: self.height_m,
            roll_rad: self.roll_rad,
        };
        if m.validate().is_ok() {
            Ok(m)
        } else {
            Err(StateError::Mount {
                what,
                pitch_rad: self.pitch_rad,
                height_m: self.height_m,
                roll_rad: self.roll_rad,
            })
        }
    }
}

/// A camera as the state file stores it: camera.json's fields with the mount in radians,
/// so that the camera a robot sends after a restart compares equal to the saved one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraState {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub baseline_m: f64,
    pub doffs_px: f64,
    pub max_disparity: Option<u32>,
    pub mount: Option<MountState>,
}

impl From<&CameraModel> for CameraState {
    fn from(c: &CameraModel) -> Self {
        Self {
            width: c.width,
            height: c.height,
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
            baseline_m: c.baseline_m,
            doffs_px: c.doffs_px,
            max_disparity: c.max_disparity,
            mount: c.mount.map(Into::into),
        }
    }
}

impl CameraState {
    /// The camera, checked as camera.json is.
    pub fn to_camera(&self) -> Result<CameraModel, CameraError> {
        let camera = CameraModel {
            width: self.width,
            height: self.height,
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
            baseline_m: self.baseline_m,
            doffs_px: self.doffs_px,
            max_disparity: self.max_disparity,
            mount: self.mount.map(|m| Mount {
                pitch_rad: m.pitch_rad,
                height_m: m.height_m,
                roll_rad: m.roll_rad,
            }),
        };
        camera.validate()?;
        Ok(camera)
    }
}

/// The ground re-calibration's state across frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationState {
    /// The last accepted estimate (`None`: the nominal mount is in use).
    pub last_accepted: Option<MountState>,
    /// The mount the sanity check holds the reference to.
    pub anchor: Option<MountState>,
    /// Learned floor disparity per image row, pixels (−1: unknown).
    pub learned: Vec<f32>,
    /// A run of strong estimates disagreeing with the reference (the sanity check's count
    /// towards replacing it); `None`: none, and in states saved before it was kept.
    #[serde(default)]
    pub disagreeing: Option<DisagreementState>,
    /// Where the RANSAC samplers' random sequences stand (floor search, row histograms),
    /// so that a restored calibrator draws what this one would have drawn next; `None` in
    /// states saved before they were kept (the samplers then start from their seeds).
    #[serde(default)]
    pub sampler_rng: Option<[u64; 2]>,
}

/// A run of strong estimates that disagree with the reference.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DisagreementState {
    /// The first estimate of the run.
    pub first: MountState,
    /// Estimates in the run.
    pub seen: u32,
    /// The odometry pose of the first.
    pub first_pose: Option<Pose2>,
    /// Largest heading change (radians) and distance (metres) from the first view.
    pub turned_rad: f64,
    pub travelled_m: f64,
}

/// The obstacle memory: evidence per cell, run-length coded in row-major order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MemoryState {
    pub resolution_m: f64,
    /// Cells per side.
    pub side: usize,
    /// Odometry-frame corner of cell (0, 0), metres.
    pub origin_m: [f64; 2],
    /// `(evidence, count)` runs (−1: never observed).
    pub evidence_runs: Vec<(i8, u32)>,
    /// The pose of the last fused frame.
    pub last_pose: Option<Pose2>,
}

impl MemoryState {
    /// Run-length codes `cells`.
    pub fn encode(cells: &[i8]) -> Vec<(i8, u32)> {
        let mut runs: Vec<(i8, u32)> = Vec::new();
        for &v in cells {
            match runs.last_mut() {
                Some((last, n)) if *last == v && *n < u32::MAX => *n += 1,
                _ => runs.push((v, 1)),
            }
        }
        runs
    }

    /// Decodes the runs into `out` (which must have exactly as many cells), checking every
    /// value against `max_evidence`.
    pub fn decode_into(&self, out: &mut [i8], max_evidence: i8) -> Result<(), StateError> {
        let cells: u64 = self.evidence_runs.iter().map(|&(_, n)| u64::from(n)).sum();
        if cells != out.len() as u64 {
            return Err(StateError::MemoryCells {
                cells,
                expected: out.len() as u64,
            });
        }
        let mut at = 0;
        for &(v, n) in &self.evidence_runs {
            if !(-1..=max_evidence).contains(&v) {
                return Err(StateError::Evidence {
                    value: v,
                    max: max_evidence,
                });
            }
            let n = n as usize;
            out[at..at + n].fill(v);
            at += n;
        }
        Ok(())
    }
}

/// Everything of a pipeline that a restart keeps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineState {
    pub calibration: CalibrationState,
    /// `None` when the pipeline keeps no memory (`local_map.enabled = false`).
    pub memory: Option<MemoryState>,
    /// The route the robot was last given, kept while no clearly better one appears (the
    /// route commitment); `None` before the first path, and in states saved before it was
    /// kept (a restored robot then takes the next frame's plan, as a new one does).
    #[serde(default)]
    pub route: Option<RouteState>,
}

/// The route commitment of a pipeline with the obstacle memory, in the odometry frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouteState {
    /// The route's waypoints, metres.
    pub waypoints_m: Vec<[f64; 2]>,
    /// The goal it leads to, metres.
    pub goal_m: [f64; 2],
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_round_trip_and_are_checked() {
        let cells = [-1i8, -1, -1, 0, 0, 6, -1];
        let runs = MemoryState::encode(&cells);
        assert_eq!(runs, vec![(-1, 3), (0, 2), (6, 1), (-1, 1)]);
        let state = MemoryState {
            resolution_m: 0.05,
            side: 7,
            origin_m: [0.0, 0.0],
            evidence_runs: runs,
            last_pose: None,
        };
        let mut out = [0i8; 7];
        assert!(state.decode_into(&mut out, 6).is_ok());
        assert_eq!(out, cells);
        assert!(matches!(
            state.decode_into(&mut out, 5),
            Err(StateError::Evidence { value: 6, max: 5 })
        ));
        let mut short = [0i8; 6];
        assert!(matches!(
            state.decode_into(&mut short, 6),
            Err(StateError::MemoryCells {
                cells: 7,
                expected: 6
            })
        ));
    }

    #[test]
    fn a_mount_beyond_the_camera_ranges_is_refused() {
        let good = MountState {
            pitch_rad: 0.35,
            height_m: 0.45,
            roll_rad: 0.0,
        };
        assert!(good.to_mount("anchor").is_ok());
        for bad in [
            MountState {
                pitch_rad: 2.0,
                ..good
            },
            MountState {
                height_m: -1.0,
                ..good
            },
            MountState {
                roll_rad: f64::NAN,
                ..good
            },
        ] {
            assert!(bad.to_mount("anchor").is_err(), "{bad:?}");
        }
    }
}
