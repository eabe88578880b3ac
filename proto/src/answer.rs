//! A frame's answer as both sides work with it ([`FrameAnswer`]: the pipeline's report for
//! one robot's frame) and its wire form `FrameResult`, both ways: the service encodes it,
//! the agent decodes it and steers on the pipeline's own map and path types.

use crate::{ProtoError, pb};
use stereonav_pipeline::ground::Verdict;
use stereonav_pipeline::map::OccupancyGrid;
use stereonav_pipeline::pipeline::{
    CalibrationReport, ClusterReport, FrameReport, StageTiming, WarningReport,
};
use stereonav_pipeline::plan::{Plan, PlanStatus, PlanTiming};
use stereonav_pipeline::segment::ClusterKind;

/// One robot's frame answered: the pipeline's results at full precision.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameAnswer {
    pub robot_id: String,
    pub sequence: u64,
    pub capture_time_ns: i64,
    /// The robot's frames dropped so far by the service.
    pub dropped_frames: u64,
    /// The fleet replica that computed it (empty outside a fleet).
    pub replica_id: String,
    pub report: FrameReport,
}

/// A frame that got no result, as a stream answers it (`FrameResult.error`): the frame's
/// robot and sequence, a code (see the .proto) and the reason.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameRejection {
    pub robot_id: String,
    pub sequence: u64,
    pub code: String,
    pub message: String,
}

impl From<&FrameRejection> for pb::FrameResult {
    fn from(r: &FrameRejection) -> Self {
        pb::FrameResult {
            robot_id: r.robot_id.clone(),
            sequence: r.sequence,
            error: Some(pb::FrameError {
                code: r.code.clone(),
                message: r.message.clone(),
            }),
            ..pb::FrameResult::default()
        }
    }
}

impl FrameRejection {
    /// The rejection a wire result carries, if it is one.
    pub fn of(r: &pb::FrameResult) -> Option<Self> {
        r.error.as_ref().map(|e| FrameRejection {
            robot_id: r.robot_id.clone(),
            sequence: r.sequence,
            code: e.code.clone(),
            message: e.message.clone(),
        })
    }
}

impl From<&FrameAnswer> for pb::FrameResult {
    fn from(a: &FrameAnswer) -> Self {
        pb::FrameResult {
            robot_id: a.robot_id.clone(),
            sequence: a.sequence,
            capture_time_ns: a.capture_time_ns,
            dropped_frames: a.dropped_frames,
            replica_id: a.replica_id.clone(),
            ..pb::FrameResult::from(&a.report)
        }
    }
}

impl TryFrom<&pb::FrameResult> for FrameAnswer {
    type Error = ProtoError;

    fn try_from(r: &pb::FrameResult) -> Result<Self, ProtoError> {
        Ok(FrameAnswer {
            robot_id: r.robot_id.clone(),
            sequence: r.sequence,
            capture_time_ns: r.capture_time_ns,
            dropped_frames: r.dropped_frames,
            replica_id: r.replica_id.clone(),
            report: FrameReport {
                calibration: r
                    .calibration
                    .as_ref()
                    .map(calibration_report)
                    .transpose()?
                    .ok_or(ProtoError::Missing("calibration"))?,
                map: r.map.as_ref().map(grid).transpose()?,
                path: r.path.as_ref().map(plan).transpose()?,
                clusters: r.clusters.iter().map(cluster).collect::<Result<_, _>>()?,
                warnings: r
                    .warnings
                    .iter()
                    .map(|w| WarningReport {
                        kind: w.kind.clone(),
                        bbox_px: bbox(&w.bbox_px),
                        message: w.message.clone(),
                    })
                    .collect(),
                floor_residual_fraction: r.floor_residual_fraction,
                timing_ms: timing(&r.timing_ms),
            },
        })
    }
}

/// A wire calibration as the pipeline reports it.
pub fn calibration_report(c: &pb::Calibration) -> Result<CalibrationReport, ProtoError> {
    let mount = c.has_mount;
    let floor = c.floor_pixels > 0;
    Ok(CalibrationReport {
        pitch_deg: mount.then_some(c.pitch_deg),
        height_m: mount.then_some(c.height_m),
        roll_deg: mount.then_some(c.roll_deg),
        accepted: c.accepted,
        inliers: c.inliers as usize,
        reason: (!c.reason.is_empty()).then(|| c.reason.clone()),
        // The wire does not carry the rejected measurement.
        measured: None,
        verdict: match c.verdict.as_str() {
            "" => None,
            "strong" => Some(Verdict::Strong),
            "weak" => Some(Verdict::Weak),
            other => {
                return Err(ProtoError::OutOfRange {
                    field: "calibration.verdict",
                    value: other.to_owned(),
                    expected: "\"strong\", \"weak\" or empty",
                });
            }
        },
        confirmed: c.confirmed,
        floor_pixels: floor.then_some(c.floor_pixels as usize),
        floor_rows_fraction: floor.then_some(c.floor_rows_fraction),
        floor_spread: floor.then_some(c.floor_spread),
        floor_noise_px: floor.then_some(c.floor_noise_px),
        below_floor_fraction: floor.then_some(c.below_floor_fraction),
    })
}

fn grid(g: &pb::OccupancyGrid) -> Result<OccupancyGrid, ProtoError> {
    let origin = g
        .origin_m
        .as_ref()
        .ok_or(ProtoError::Missing("map.origin_m"))?;
    let cells = g.width as usize * g.height as usize;
    if g.data.len() != cells || g.resolution_m.is_nan() || g.resolution_m <= 0.0 {
        return Err(ProtoError::OutOfRange {
            field: "map",
            value: format!(
                "{}x{} cells of {} m with {} values",
                g.width,
                g.height,
                g.resolution_m,
                g.data.len()
            ),
            expected: "width × height values and a positive resolution",
        });
    }
    Ok(OccupancyGrid {
        resolution_m: g.resolution_m,
        origin_m: [origin.x, origin.y],
        width: g.width,
        height: g.height,
        // The wire carries the signed cell values as bytes (−1 unknown is 255).
        data: g.data.iter().map(|&v| v as i8).collect(),
    })
}

fn plan(p: &pb::Path) -> Result<Plan, ProtoError> {
    let status = match pb::PathStatus::try_from(p.status) {
        Ok(pb::PathStatus::Found) => PlanStatus::Found,
        Ok(pb::PathStatus::NoPath) => PlanStatus::NoPath,
        Ok(pb::PathStatus::StartBlocked) => PlanStatus::StartBlocked,
        Ok(pb::PathStatus::GoalBlocked) => PlanStatus::GoalBlocked,
        Ok(pb::PathStatus::GoalOutside) => PlanStatus::GoalOutside,
        Ok(pb::PathStatus::TowardGoal) => PlanStatus::TowardGoal,
        Ok(pb::PathStatus::Unspecified) | Err(_) => {
            return Err(ProtoError::OutOfRange {
                field: "path.status",
                value: p.status.to_string(),
                expected: "a PathStatus other than UNSPECIFIED",
            });
        }
    };
    Ok(Plan {
        status,
        waypoints_m: p.waypoints_m.iter().map(|w| [w.x, w.y]).collect(),
        length_m: p.length_m,
        lee_length_cells: (p.lee_length_cells > 0).then_some(p.lee_length_cells),
        iterations: p.iterations,
        trusted: p.trusted,
        timing_ms: PlanTiming::default(),
    })
}

fn vec3(v: Option<&pb::Vec3>, field: &'static str) -> Result<[f64; 3], ProtoError> {
    v.map(|v| [v.x, v.y, v.z]).ok_or(ProtoError::Missing(field))
}

fn bbox(b: &[u32]) -> Option<[u32; 4]> {
    <[u32; 4]>::try_from(b).ok()
}

fn cluster(k: &pb::Cluster) -> Result<ClusterReport, ProtoError> {
    Ok(ClusterReport {
        id: k.id,
        kind: if k.kind == pb::ClusterKind::Negative as i32 {
            ClusterKind::Negative
        } else {
            ClusterKind::Positive
        },
        centroid_m: vec3(k.centroid_m.as_ref(), "cluster.centroid_m")?,
        min_m: vec3(k.min_m.as_ref(), "cluster.min_m")?,
        max_m: vec3(k.max_m.as_ref(), "cluster.max_m")?,
        nearest_m: k.nearest_m,
        pixels: k.pixels,
        bbox_px: bbox(&k.bbox_px).ok_or(ProtoError::Missing("cluster.bbox_px"))?,
        disparity_range: [k.disparity_min, k.disparity_max],
        unsafe_min_m: k.unsafe_min_m.as_ref().map(|p| [p.x, p.y]),
        unsafe_max_m: k.unsafe_max_m.as_ref().map(|p| [p.x, p.y]),
    })
}

fn timing(t: &std::collections::HashMap<String, f64>) -> StageTiming {
    let ms = |k: &str| t.get(k).copied().unwrap_or(0.0);
    StageTiming {
        stereo_ms: ms("stereo"),
        census_ms: ms("census"),
        cost_ms: ms("cost"),
        aggregate_ms: ms("aggregate"),
        texture_ms: ms("texture"),
        speckle_ms: ms("speckle"),
        ground_ms: ms("ground"),
        floor_ms: ms("floor"),
        segment_ms: ms("segment"),
        map_ms: ms("map"),
        plan_ms: ms("plan"),
        checks_ms: ms("checks"),
        total_ms: ms("total"),
        decode_ms: ms("decode"),
        binning_ms: ms("binning"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A report with every part, through the wire and back.
    #[test]
    fn an_answer_survives_the_wire() -> Result<(), ProtoError> {
        let report = FrameReport {
            calibration: CalibrationReport {
                pitch_deg: Some(20.123456789),
                height_m: Some(0.451234),
                roll_deg: Some(-0.5),
                accepted: true,
                inliers: 812,
                verdict: Some(Verdict::Strong),
                confirmed: true,
                floor_pixels: Some(40_000),
                floor_rows_fraction: Some(0.6),
                floor_spread: Some(0.7),
                floor_noise_px: Some(0.31),
                below_floor_fraction: Some(0.01),
                ..Default::default()
            },
            map: Some(OccupancyGrid {
                resolution_m: 0.05,
                origin_m: [-1.0, -2.5],
                width: 2,
                height: 2,
                data: vec![0, 100, -1, 0],
            }),
            path: Some(Plan {
                status: PlanStatus::TowardGoal,
                waypoints_m: vec![[0.0, 0.0], [1.5, -0.25]],
                length_m: 1.52,
                lee_length_cells: Some(31),
                iterations: 93,
                trusted: false,
                timing_ms: PlanTiming::default(),
            }),
            clusters: vec![ClusterReport {
                id: 3,
                kind: ClusterKind::Negative,
                centroid_m: [2.0, 0.5, -0.1],
                min_m: [1.8, 0.3, -0.2],
                max_m: [2.2, 0.7, 0.0],
                nearest_m: 1.8,
                pixels: 500,
                bbox_px: [10, 20, 30, 40],
                disparity_range: [12.5, 14.0],
                unsafe_min_m: Some([1.7, 0.3]),
                unsafe_max_m: Some([2.3, 0.7]),
            }],
            warnings: vec![WarningReport {
                kind: "texture_gap".into(),
                bbox_px: Some([1, 2, 3, 4]),
                message: "no disparity".into(),
            }],
            floor_residual_fraction: 0.02,
            timing_ms: StageTiming {
                stereo_ms: 12.0,
                plan_ms: 3.0,
                checks_ms: 0.5,
                total_ms: 20.0,
                decode_ms: 4.0,
                ..Default::default()
            },
        };
        let answer = FrameAnswer {
            robot_id: "scout".into(),
            sequence: 7,
            capture_time_ns: 1_000,
            dropped_frames: 2,
            replica_id: "replica-b".into(),
            report,
        };
        let back = FrameAnswer::try_from(&pb::FrameResult::from(&answer))?;
        assert_eq!(back, answer);
        let mut bad = pb::FrameResult::from(&answer);
        if let Some(p) = bad.path.as_mut() {
            p.status = pb::PathStatus::Unspecified as i32;
        }
        assert!(FrameAnswer::try_from(&bad).is_err());
        Ok(())
    }
}
