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
use stereonav_pipeline::ground::Verdict;
use stereonav_proto::{FrameAnswer, FrameRequest};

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
        let Some(images) = source.capture(Some(Pose2 { x, y, theta }))? else {
            bail!("the frame source ran out at frame {}", capture.sequence);
        };
        let sent_odom = capture.odom.map(|[x, y, theta]| Pose2 { x, y, theta });
        // A frame sent without a pose: its path is placed at the origin.
        let odom = sent_odom.unwrap_or_default();
        let frame = FrameRequest {
            robot_id: robot_id.to_owned(),
            sequence: capture.sequence,
            capture_time_ns: (capture.t * 1e9) as i64,
            camera: Some(source.camera().clone()),
            images,
            goal: capture.goal,
            odom: sent_odom,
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

fn line(capture: &CaptureLog, odom: Pose2, answer: &FrameAnswer) -> ReplayLine {
    let r = &answer.report;
    let cal = &r.calibration;
    let path = r.path.as_ref();
    ReplayLine {
        sequence: capture.sequence,
        t: capture.t,
        truth: capture.truth,
        pitch_deg: cal.pitch_deg.unwrap_or(0.0),
        height_m: cal.height_m.unwrap_or(0.0),
        roll_deg: cal.roll_deg.unwrap_or(0.0),
        calibration_accepted: cal.accepted,
        verdict: cal
            .verdict
            .map_or("", |v| match v {
                Verdict::Strong => "strong",
                Verdict::Weak => "weak",
            })
            .to_owned(),
        calibration_reason: cal.reason.clone().unwrap_or_default(),
        path_status: path.map_or("Unspecified".to_owned(), |p| format!("{:?}", p.status)),
        path_trusted: path.is_some_and(|p| p.trusted),
        path_length_m: path.map_or(0.0, |p| p.length_m),
        path_m: path.map_or_else(Vec::new, |p| {
            p.waypoints_m.iter().map(|&w| odom.apply(w)).collect()
        }),
        warnings: r.warnings.iter().map(|w| w.kind.clone()).collect(),
        occupied_cells: r.map.as_ref().map_or(0, |m| {
            m.data
                .iter()
                .filter(|&&v| v >= stereonav_pipeline::map::OCCUPIED_THRESHOLD)
                .count()
        }),
        clusters: r.clusters.len(),
    }
}
