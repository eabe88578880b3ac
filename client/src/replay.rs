//! Replays a recorded simulated run through a service, frame by frame: every frame of
//! TRAJ.json's `captures` is rendered again at its true pose and sent with its odometry
//! pose, goal and requests, in order, one at a time (each waits for its result). A fresh
//! service then sees what the run's service saw, so a failure of the run can be looked at
//! frame by frame, or with a changed service. A developer's tool: `stereonav-agent
//! --replay TRAJ.json --sim-scene SCENE --server URL`.

use crate::agent::CaptureLog;
use crate::base::Pose2;
use crate::frames::FrameSource;
use crate::transport::Transport;
use anyhow::{Context, Result, bail};
use serde::Serialize;
use std::time::Duration;
use stereonav_proto::pb;

/// How long one frame's result may take.
const RESULT_WAIT: Duration = Duration::from_secs(30);

/// What the service answered to one replayed frame (a line of the replay's output).
#[derive(Debug, Clone, Serialize)]
pub struct ReplayLine {
    pub sequence: u64,
    /// Time of the capture in the recorded run, seconds.
    pub t: f64,
    pub truth: Option<[f64; 3]>,
    /// The mount in use: pitch and roll in degrees, height in metres.
    pub pitch_deg: f64,
    pub height_m: f64,
    pub roll_deg: f64,
    pub calibration_accepted: bool,
    pub verdict: String,
    pub calibration_reason: String,
    pub path_status: String,
    pub path_trusted: bool,
    pub path_length_m: f64,
    /// The path's waypoints in the world frame (placed with the frame's odometry pose).
    pub path_m: Vec<[f64; 2]>,
    pub warnings: Vec<String>,
    /// Occupied cells in the result's map.
    pub occupied_cells: usize,
    pub clusters: usize,
}

/// Replays `captures` (in order) rendered by `source` over `transport` as `robot_id`;
/// each answer goes to `out` as it comes.
pub async fn replay(
    captures: &[CaptureLog],
    source: &mut dyn FrameSource,
    transport: &dyn Transport,
    robot_id: &str,
    mut out: impl FnMut(ReplayLine) -> Result<()>,
) -> Result<()> {
    let mut link = transport.open().await.context("cannot reach the service")?;
    for capture in captures {
        let Some([x, y, theta]) = capture.truth else {
            bail!(
                "frame {} has no true pose: only simulated runs can be replayed",
                capture.sequence
            );
        };
        let Some((left, right)) = source.capture(Some(Pose2 { x, y, theta }))? else {
            bail!("the frame source ran out at frame {}", capture.sequence);
        };
        let [ox, oy, otheta] = capture.odom;
        let odom = Pose2 {
            x: ox,
            y: oy,
            theta: otheta,
        };
        let frame = pb::StereoFrame {
            robot_id: robot_id.to_owned(),
            sequence: capture.sequence,
            capture_time_ns: (capture.t * 1e9) as i64,
            camera: Some(pb::Camera::from(source.camera())),
            left: Some(left),
            right: Some(right),
            goal: capture.goal.map(|g| pb::Point2 { x: g[0], y: g[1] }),
            odom_pose: Some(stereonav_proto::encode_pose(odom)),
            forget_blind_zone: capture.forget_blind_zone,
        };
        link.frames
            .send(frame)
            .await
            .map_err(|_| anyhow::anyhow!("the service closed the stream"))?;
        let result = loop {
            let answer = tokio::time::timeout(RESULT_WAIT, link.results.recv())
                .await
                .with_context(|| {
                    format!(
                        "no result for frame {} within {RESULT_WAIT:?}",
                        capture.sequence
                    )
                })?
                .context("the service closed the stream")?;
            match answer {
                Ok(r) if r.sequence == capture.sequence => break r,
                Ok(_) => continue,
                Err(why) => bail!("the service rejected frame {}: {why}", capture.sequence),
            }
        };
        out(line(capture, odom, &result))?;
    }
    Ok(())
}

fn line(capture: &CaptureLog, odom: Pose2, r: &pb::FrameResult) -> ReplayLine {
    let cal = r.calibration.clone().unwrap_or_default();
    let path = r.path.clone().unwrap_or_default();
    ReplayLine {
        sequence: capture.sequence,
        t: capture.t,
        truth: capture.truth,
        pitch_deg: cal.pitch_deg,
        height_m: cal.height_m,
        roll_deg: cal.roll_deg,
        calibration_accepted: cal.accepted,
        verdict: cal.verdict,
        calibration_reason: cal.reason,
        path_status: format!(
            "{:?}",
            pb::PathStatus::try_from(path.status).unwrap_or(pb::PathStatus::Unspecified)
        ),
        path_trusted: path.trusted,
        path_length_m: path.length_m,
        path_m: path
            .waypoints_m
            .iter()
            .map(|w| odom.apply([w.x, w.y]))
            .collect(),
        warnings: r.warnings.iter().map(|w| w.kind.clone()).collect(),
        occupied_cells: r
            .map
            .as_ref()
            .map_or(0, |m| m.data.iter().filter(|&&v| (v as i8) >= 50).count()),
        clusters: r.clusters.len(),
    }
}
