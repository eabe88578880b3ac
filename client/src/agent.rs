//! The agent's loop: capture frames, stream them, place each planned path with the pose at
//! its frame's capture time, follow it, and stop whenever safety asks for it.
//!
//! Safety first: the base stops when no fresh result arrived within `result_timeout`, when
//! the connection drops, or when the latest result shows an obstacle inside the stopping
//! distance ahead. The link reconnects with backoff and the run resumes by itself.

use crate::base::{Base, Pose2};
use crate::follow::PurePursuit;
pub use crate::frames::{FrameSource, SimCamera};
use crate::transport::{Link, Transport};
use serde::Serialize;
use std::collections::VecDeque;
use std::time::{Duration, Instant};
use stereonav_pipeline::map::{OCCUPIED_THRESHOLD, OccupancyGrid};
use stereonav_pipeline::pipeline::CalibrationReport;
use stereonav_pipeline::plan::PlanStatus;
use stereonav_proto::FrameRequest;

/// Options of one run.
#[derive(Debug, Clone)]
pub struct AgentOptions {
    pub robot_id: String,
    /// Goal in the world (odometry) frame, metres; without one the agent streams frames
    /// and keeps the base stopped.
    pub goal: Option<[f64; 2]>,
    pub capture_hz: f64,
    pub control_hz: f64,
    pub result_timeout: Duration,
    pub goal_tolerance_m: f64,
    /// Give up after this long.
    pub max_duration: Duration,
    pub follower: PurePursuit,
}

impl Default for AgentOptions {
    fn default() -> Self {
        Self {
            robot_id: "scout".into(),
            goal: None,
            capture_hz: 5.0,
            control_hz: 20.0,
            result_timeout: Duration::from_millis(300),
            goal_tolerance_m: 0.2,
            max_duration: Duration::from_secs(120),
            follower: PurePursuit::default(),
        }
    }
}

/// How a run ended (TRAJ.json `outcome`).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum Outcome {
    Reached,
    Collided { why: String },
    StoppedSafe { why: String },
    Timeout,
}

/// One result's arrival (TRAJ.json `results`).
#[derive(Debug, Clone, Serialize)]
pub struct ResultLog {
    pub t: f64,
    pub sequence: u64,
    pub latency_ms: f64,
    pub path_status: String,
    /// The mount the service used for the frame: `[pitch_deg, height_m, roll_deg]`.
    pub mount: Option<[f64; 3]>,
    /// Whether the service trusted the frame's path.
    pub trusted: bool,
}

/// The run's record (TRAJ.json).
#[derive(Debug, Clone, Default, Serialize)]
pub struct Trajectory {
    /// True poses `[t, x, y, theta]` in the scene's world frame (a real base, which knows
    /// no truth, records its odometry).
    pub poses: Vec<[f64; 4]>,
    /// Commands sent `[t, linear, angular]`.
    pub commands: Vec<[f64; 3]>,
    pub results: Vec<ResultLog>,
    /// Safety stops `[t, reason]`.
    pub stops: Vec<(f64, String)>,
    /// Paths planned, in the world frame, as they arrived.
    pub paths: Vec<Vec<[f64; 2]>>,
    /// Ways out taken while stopped without a path `[t, what]`: `turn_to_look` (turning in
    /// place to see the surroundings anew), `forget_blind_zone` (after a full turn without
    /// a path, the service was asked to forget what it remembers where the camera cannot
    /// look: closer than the nearest floor in view).
    pub recoveries: Vec<(f64, String)>,
    /// Every frame sent, with the poses needed to replay the run (`stereonav-agent
    /// --replay`).
    pub captures: Vec<CaptureLog>,
    pub outcome: Option<Outcome>,
}

impl Trajectory {
    /// Whether the robot was ever stopped for `why`.
    pub fn stopped_for(&self, why: &str) -> bool {
        self.stops.iter().any(|s| s.1 == why)
    }

    /// The ways out taken, in order.
    pub fn recoveries_taken(&self) -> Vec<&str> {
        self.recoveries.iter().map(|r| r.1.as_str()).collect()
    }
}

/// One frame sent (TRAJ.json `captures`).
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct CaptureLog {
    pub t: f64,
    pub sequence: u64,
    /// A simulated base's true pose `[x, y, theta]` at capture (what the camera rendered).
    pub truth: Option<[f64; 3]>,
    /// The odometry pose `[x, y, theta]` sent with the frame.
    pub odom: [f64; 3],
    /// The goal sent with the frame, in its ground frame.
    pub goal: Option<[f64; 2]>,
    /// The frame asked the service to forget its blind zone.
    #[serde(default)]
    pub forget_blind_zone: bool,
}

/// The recovery names of TRAJ.json `recoveries`.
pub const TURN_TO_LOOK: &str = "turn_to_look";
pub const FORGET_BLIND_ZONE: &str = "forget_blind_zone";

/// Why the robot is stopped at a control tick (TRAJ.json `stops` gives [`Self::as_str`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum StopReason {
    NoOdometry,
    NoConnection,
    NoFreshResult,
    /// Forward motion only: the robot may still turn in place.
    ObstacleAhead,
    NoGoal,
    /// A path planned on a frame the service does not trust.
    UntrustedPath,
    NoPath,
}

impl StopReason {
    /// The words of TRAJ.json `stops` (a contract: scripts and tests read them).
    fn as_str(self) -> &'static str {
        match self {
            Self::NoOdometry => "no odometry from the base",
            Self::NoConnection => "no connection to the service",
            Self::NoFreshResult => "no fresh result",
            Self::ObstacleAhead => "obstacle inside the stopping distance",
            Self::NoGoal => "no goal",
            Self::UntrustedPath => "path untrusted (perception warnings)",
            Self::NoPath => "no path",
        }
    }

    /// Whether the look-around may get the robot out (not a stale link or odometry).
    fn recoverable(self) -> bool {
        matches!(
            self,
            Self::NoPath | Self::UntrustedPath | Self::ObstacleAhead
        )
    }
}

/// Without a path for this long, the robot turns in place to look around.
const NO_PATH_RECOVERY: Duration = Duration::from_secs(3);
/// Turning this far in place without finding a path (a full turn: everything the camera
/// can see from here has been seen) asks the service to forget its blind zone, radians.
const LOOK_AROUND_RAD: f64 = std::f64::consts::TAU;
/// A look-around is over once the robot has driven this far from where it began, metres.
const LOOK_RESET_M: f64 = 0.3;
/// Held by an obstacle ahead for this long though a path exists, the robot does the same.
const BLOCKED_WITH_PATH_RECOVERY: Duration = Duration::from_secs(8);
/// Turn rate of that recovery, rad/s: slow enough for sharp frames.
const RECOVERY_TURN_RAD_S: f64 = 0.3;

fn now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i64)
}

/// The mount a result's calibration used: `[pitch_deg, height_m, roll_deg]`.
fn mount_of(c: &CalibrationReport) -> Option<[f64; 3]> {
    Some([c.pitch_deg?, c.height_m?, c.roll_deg?])
}

/// Whether an occupied cell of the latest map lies in the corridor the robot sweeps over
/// `distance` ahead (the map is in the ground frame of its frame, taken at `map_pose`).
fn obstacle_ahead(
    map: &OccupancyGrid,
    map_pose: Pose2,
    pose: Pose2,
    distance: f64,
    half_width: f64,
) -> bool {
    /// Corridor sampling step, metres: finer than the map's cells.
    const STEP_M: f64 = 0.025;
    let origin = map.origin_m;
    let res = map.resolution_m;
    if res <= 0.0 || map.data.len() != map.width as usize * map.height as usize {
        return false;
    }
    let occupied = |world: [f64; 2]| {
        let g = map_pose.inverse_apply(world);
        let (c, r) = (
            ((g[0] - origin[0]) / res).floor(),
            ((g[1] - origin[1]) / res).floor(),
        );
        if c < 0.0 || r < 0.0 || c >= f64::from(map.width) || r >= f64::from(map.height) {
            return false;
        }
        map.data[r as usize * map.width as usize + c as usize] >= OCCUPIED_THRESHOLD
    };
    let (nx, ny) = (
        (distance / STEP_M).ceil() as i32,
        (half_width / STEP_M).ceil() as i32,
    );
    (0..=nx).any(|i| {
        (-ny..=ny).any(|j| occupied(pose.apply([f64::from(i) * STEP_M, f64::from(j) * STEP_M])))
    })
}

/// How often the loop logs where the robot is.
const PROGRESS_EVERY: Duration = Duration::from_secs(3);

/// One progress line: time, odometry pose, distance to the goal, the last result's path.
fn log_progress(t: f64, odom: Pose2, goal: Option<[f64; 2]>, traj: &Trajectory) {
    let to_goal = goal.map(|g| (odom.x - g[0]).hypot(odom.y - g[1]));
    let path = traj.results.last().map(|r| r.path_status.clone());
    tracing::info!(
        t = format!("{t:.1}"),
        x = format!("{:.2}", odom.x),
        y = format!("{:.2}", odom.y),
        to_goal_m = to_goal.map(|d| format!("{d:.2}")),
        path,
        results = traj.results.len(),
        "driving"
    );
}

/// Runs the robot to the goal over `transport`, with frames from `source`.
pub async fn run(
    opts: &AgentOptions,
    base: &mut dyn Base,
    source: &mut dyn FrameSource,
    transport: &dyn Transport,
    mut stop_signal: tokio::sync::watch::Receiver<bool>,
) -> Trajectory {
    let start = Instant::now();
    let t = |i: Instant| (i - start).as_secs_f64();
    let mut traj = Trajectory::default();
    let mut link: Option<Link> = None;
    let mut backoff = Duration::from_millis(200);
    let mut next_connect = Instant::now();
    let mut captures: VecDeque<(u64, Pose2, Instant)> = VecDeque::new();
    let mut seq = 0u64;
    let mut plan: Vec<[f64; 2]> = Vec::new();
    let mut latest_map: Option<(OccupancyGrid, Pose2)> = None;
    let mut last_result: Option<Instant> = None;
    let mut last_stop_reason = String::new();
    let mut no_path_since: Option<Instant> = None;
    let mut untrusted_path = false;
    // The look-around: how far the robot has turned in place without a path, the heading
    // it had at the last tick of it, and a pending request to forget the blind zone.
    let mut looked_rad = 0.0_f64;
    let mut look_heading: Option<f64> = None;
    let mut forget_pending = false;
    let mut look_side: Option<f64> = None;
    let mut look_from: Option<[f64; 2]> = None;
    let control_dt = 1.0 / opts.control_hz;
    let capture_every = Duration::from_secs_f64(1.0 / opts.capture_hz);
    let mut next_capture = Instant::now();
    let mut next_progress = Instant::now() + PROGRESS_EVERY;
    let mut control = tokio::time::interval(Duration::from_secs_f64(control_dt));
    control.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let outcome = loop {
        tokio::select! {
            _ = control.tick() => {}
            _ = stop_signal.changed() => {
                base.stop();
                break Outcome::StoppedSafe { why: "interrupted".into() };
            }
        }
        let now = Instant::now();
        if now - start > opts.max_duration {
            break Outcome::Timeout;
        }
        // The link: connect with backoff, drain results.
        if link.is_none() && now >= next_connect {
            match transport.open().await {
                Ok(l) => {
                    tracing::info!(robot = %opts.robot_id, "connected to the service");
                    link = Some(l);
                    backoff = Duration::from_millis(200);
                }
                Err(e) => {
                    tracing::warn!(robot = %opts.robot_id, error = %format!("{e:#}"), retry_in_s = backoff.as_secs_f64(), "cannot reach the service");
                    next_connect = now + backoff;
                    backoff = (backoff * 2).min(Duration::from_secs(3));
                }
            }
        }
        let mut dropped = false;
        if let Some(l) = link.as_mut() {
            loop {
                match l.results.try_recv() {
                    Ok(Ok(mut r)) => {
                        let arrived = Instant::now();
                        let Some(&(_, pose, captured)) =
                            captures.iter().find(|c| c.0 == r.sequence)
                        else {
                            continue;
                        };
                        traj.results.push(ResultLog {
                            t: t(arrived),
                            sequence: r.sequence,
                            latency_ms: (arrived - captured).as_secs_f64() * 1e3,
                            path_status: r
                                .report
                                .path
                                .as_ref()
                                .map_or("none".into(), |p| format!("{:?}", p.status)),
                            mount: mount_of(&r.report.calibration),
                            trusted: r.report.path.as_ref().is_some_and(|p| p.trusted),
                        });
                        last_result = Some(arrived);
                        latest_map = r.report.map.take().map(|m| (m, pose));
                        // A path planned on a frame whose perception the service does not
                        // trust (weak calibration, swapped images, ...) is not driven on.
                        untrusted_path = r.report.path.as_ref().is_some_and(|p| !p.trusted);
                        if let Some(p) = r.report.path.as_ref().filter(|p| {
                            p.trusted
                                && matches!(p.status, PlanStatus::Found | PlanStatus::TowardGoal)
                        }) {
                            plan = p.waypoints_m.iter().map(|&w| pose.apply(w)).collect();
                            traj.paths.push(plan.clone());
                        } else {
                            plan.clear();
                        }
                    }
                    Ok(Err(_)) => {}
                    Err(tokio::sync::mpsc::error::TryRecvError::Empty) => break,
                    Err(tokio::sync::mpsc::error::TryRecvError::Disconnected) => {
                        dropped = true;
                        break;
                    }
                }
            }
        }
        if dropped {
            tracing::warn!(robot = %opts.robot_id, "lost the link to the service; stopped, reconnecting");
            link = None;
            next_connect = now + backoff;
        }
        // Capture (rendering blocks this task: the sim runs in lock step with its camera).
        if let Some(l) = link.as_ref()
            && now >= next_capture
        {
            next_capture = now + capture_every;
            let odom = base.odometry();
            let goal_local = opts.goal.map(|g| odom.inverse_apply(g));
            let captured = match source.capture(base.ground_truth().map(|g| g.pose)) {
                Ok(Some(pair)) => Some(pair),
                Ok(None) => {
                    base.stop();
                    break Outcome::StoppedSafe {
                        why: "the frame source has no more frames".into(),
                    };
                }
                // A frame that could not be taken is skipped; the stale-result stop
                // covers a source that keeps failing.
                Err(_) => None,
            };
            if let Some(images) = captured {
                seq += 1;
                let frame = FrameRequest {
                    robot_id: opts.robot_id.clone(),
                    sequence: seq,
                    capture_time_ns: now_ns(),
                    camera: Some(source.camera().clone()),
                    images,
                    goal: goal_local,
                    odom: Some(odom),
                    forget_blind_zone: std::mem::take(&mut forget_pending),
                };
                traj.captures.push(CaptureLog {
                    t: t(now),
                    sequence: seq,
                    truth: base
                        .ground_truth()
                        .map(|g| [g.pose.x, g.pose.y, g.pose.theta]),
                    odom: [odom.x, odom.y, odom.theta],
                    goal: goal_local,
                    forget_blind_zone: frame.forget_blind_zone,
                });
                captures.push_back((seq, odom, now));
                while captures.len() > 64 {
                    captures.pop_front();
                }
                // The link holds at most one frame: a newer one is worth more than an old one.
                let _ = l.frames.try_send(frame);
            }
        }
        // A simulated base advances its physics.
        base.tick(control_dt);
        let truth = base.ground_truth();
        let recorded = truth.as_ref().map_or_else(|| base.odometry(), |g| g.pose);
        traj.poses
            .push([t(Instant::now()), recorded.x, recorded.y, recorded.theta]);
        if let Some(why) = truth.and_then(|g| g.collision) {
            break Outcome::Collided { why };
        }
        let odom = base.odometry();
        if let Some(goal) = opts.goal
            && (odom.x - goal[0]).hypot(odom.y - goal[1]) < opts.goal_tolerance_m
        {
            base.stop();
            break Outcome::Reached;
        }
        if Instant::now() >= next_progress {
            next_progress += PROGRESS_EVERY;
            log_progress(t(Instant::now()), odom, opts.goal, &traj);
        }
        // Safety.
        let (v, _) = base.speeds();
        let stopping = v * v / (2.0 * base.max_linear_accel()) + 0.15;
        let radius = base.radius_m();
        let stop_reason = if !base.odometry_fresh() {
            Some(StopReason::NoOdometry)
        } else if link.is_none() {
            Some(StopReason::NoConnection)
        } else if last_result.is_none_or(|r| Instant::now() - r > opts.result_timeout) {
            Some(StopReason::NoFreshResult)
        } else if latest_map.as_ref().is_some_and(|(m, at)| {
            // The corridor is the footprint's sweep: the planner keeps its clearance (less
            // in a tight gap, see `robot.min_clearance_m`), this only catches what the path
            // would hit.
            obstacle_ahead(m, *at, odom, stopping + radius, radius)
        }) {
            Some(StopReason::ObstacleAhead)
        } else if opts.goal.is_none() {
            Some(StopReason::NoGoal)
        } else if plan.is_empty() && untrusted_path {
            Some(StopReason::UntrustedPath)
        } else if plan.is_empty() {
            Some(StopReason::NoPath)
        } else {
            None
        };
        let now_t = t(Instant::now());
        let blocked_ahead = stop_reason == Some(StopReason::ObstacleAhead);
        // How long the robot has been without a path it can drive on (none, or one it is
        // blocked on): only driving restarts it, other stops in between (a late result) do
        // not.
        let held = plan.is_empty() || blocked_ahead;
        if held {
            no_path_since.get_or_insert_with(Instant::now);
        } else if stop_reason.is_none() {
            no_path_since = None;
            // The look-around so far counts until the robot has got somewhere: a path that
            // comes and goes while it creeps past what holds it must not restart it.
            if look_from
                .is_none_or(|p: [f64; 2]| (odom.x - p[0]).hypot(odom.y - p[1]) > LOOK_RESET_M)
            {
                looked_rad = 0.0;
                look_side = None;
                look_from = None;
            }
        }
        let no_path_for = no_path_since.map_or(Duration::ZERO, |since| since.elapsed());
        // Recovery applies to a robot held for a while for want of a path (none, or one not
        // trusted) or by an obstacle ahead, with or without a path: an obstacle it cannot
        // see any more (at its feet, below the camera's view) would otherwise hold it for
        // good — seen both without a path and with one that squeezed past what was left of
        // a phantom, straight ahead, which the robot turned to and from. Stale results, a
        // lost link or odometry stop it completely.
        let wait = if plan.is_empty() {
            NO_PATH_RECOVERY
        } else {
            // With a path the robot first turns towards it (up to half a turn at half the
            // base's rate: about 5 s).
            BLOCKED_WITH_PATH_RECOVERY
        };
        let recovering =
            held && no_path_for > wait && stop_reason.is_some_and(StopReason::recoverable);
        if recovering {
            match look_heading {
                Some(h) => {
                    looked_rad += stereonav_pipeline::geometry::heading_change(h, odom.theta).abs()
                }
                // A new look-around (not one resumed after a stale result).
                None if looked_rad == 0.0 => {
                    tracing::info!(t = now_t, "held without a way: turning in place to look");
                    traj.recoveries.push((now_t, TURN_TO_LOOK.to_owned()));
                    look_from.get_or_insert([odom.x, odom.y]);
                }
                None => {}
            }
            look_heading = Some(odom.theta);
            if looked_rad >= LOOK_AROUND_RAD {
                looked_rad = 0.0;
                forget_pending = true;
                tracing::info!(
                    t = now_t,
                    "turned all round: asking the service to forget the blind zone"
                );
                traj.recoveries.push((now_t, FORGET_BLIND_ZONE.to_owned()));
            }
        } else {
            look_heading = None;
        }
        match stop_reason {
            Some(reason) => {
                let why = reason.as_str();
                if why != last_stop_reason {
                    tracing::debug!(t = now_t, why, "stopped");
                    traj.stops.push((now_t, why.to_owned()));
                    last_stop_reason = why.to_owned();
                }
                // An obstacle ahead stops forward motion only: the robot may still turn in
                // place towards its path (the corridor ahead then clears); any other reason
                // stops it completely.
                let target = opts.follower.target(odom, &plan);
                match (blocked_ahead, target) {
                    // Recovery: a robot without a path for a while turns in place (a round
                    // base sweeps nothing) to see its surroundings anew; fresh sightings
                    // clear remembered obstacles that were not there and show the way.
                    // A path the service does not trust is no path: new views may give it
                    // back its floor.
                    _ if recovering => {
                        // Towards the goal's side, chosen once per look-around: a goal
                        // straight ahead would otherwise flip the side at every tick and
                        // the robot would shake in place (seen in a cluttered room).
                        let side = *look_side.get_or_insert_with(|| {
                            opts.goal.map_or(1.0, |g| {
                                if odom.inverse_apply(g)[1] < 0.0 {
                                    -1.0
                                } else {
                                    1.0
                                }
                            })
                        });
                        let ang = side * RECOVERY_TURN_RAD_S;
                        base.command(0.0, ang);
                        traj.commands.push([now_t, 0.0, ang]);
                    }
                    (true, Some(target)) => {
                        let local = odom.inverse_apply(target);
                        let heading = local[1].atan2(local[0]);
                        // Straight at the obstacle: turn towards where the path goes beyond
                        // it (the last waypoint), or left, until the corridor clears.
                        let side = if heading.abs() > 0.05 {
                            heading.signum()
                        } else {
                            let far = plan.last().map_or([0.0, 1.0], |&p| odom.inverse_apply(p));
                            if far[1] < 0.0 { -1.0 } else { 1.0 }
                        };
                        let ang = side * opts.follower.max_angular * 0.5;
                        base.command(0.0, ang);
                        traj.commands.push([now_t, 0.0, ang]);
                    }
                    _ => {
                        base.stop();
                        traj.commands.push([now_t, 0.0, 0.0]);
                    }
                }
            }
            None => {
                last_stop_reason.clear();
                // A path exists only with a goal.
                let goal = opts.goal.unwrap_or([odom.x, odom.y]);
                let target = opts.follower.target(odom, &plan).unwrap_or(goal);
                let to_goal = (odom.x - goal[0]).hypot(odom.y - goal[1]);
                let (lin, ang) = opts.follower.command(odom, target, to_goal);
                base.command(lin, ang);
                traj.commands.push([now_t, lin, ang]);
            }
        }
    };
    base.stop();
    // Let a simulated base come to rest in the record (its deceleration is limited).
    let t_end = t(Instant::now());
    for k in 0..(opts.control_hz as usize) {
        base.tick(control_dt);
        if let Some(g) = base.ground_truth() {
            let at = t_end + (k + 1) as f64 * control_dt;
            traj.poses.push([at, g.pose.x, g.pose.y, g.pose.theta]);
        }
    }
    let outcome = match outcome {
        Outcome::Timeout if !last_stop_reason.is_empty() => Outcome::StoppedSafe {
            why: format!("timed out while stopped: {last_stop_reason}"),
        },
        o => o,
    };
    traj.outcome = Some(outcome);
    traj
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::base::{ScoutLimits, SimScout};
    use std::future::Future;
    use std::pin::Pin;
    use stereonav_pipeline::camera::CameraModel;
    use stereonav_pipeline::pipeline::{FrameReport, StageTiming};
    use stereonav_pipeline::plan::{Plan, PlanTiming};
    use stereonav_proto::FrameAnswer;
    use tokio::sync::mpsc;

    /// A service that answers every frame "goal blocked", the even ones `late`; with
    /// `wall_ahead`, its map has an obstacle 0.25 m ahead of the robot's pose at capture.
    struct GoalBlocked {
        late: Duration,
        wall_ahead: bool,
    }

    /// A 1 m square map (5 cm cells, the robot at its centre) with a row of occupied cells
    /// across x = 0.25 m.
    fn wall_ahead_map() -> OccupancyGrid {
        let mut data = vec![0i8; 20 * 20];
        for r in 0..20 {
            data[r * 20 + 15] = 100;
        }
        OccupancyGrid {
            resolution_m: 0.05,
            origin_m: [-0.5, -0.5],
            width: 20,
            height: 20,
            data,
        }
    }

    /// An answer "goal blocked" to frame `sequence`, with `map`.
    fn goal_blocked(sequence: u64, map: Option<OccupancyGrid>) -> FrameAnswer {
        FrameAnswer {
            robot_id: "test".into(),
            sequence,
            capture_time_ns: 0,
            dropped_frames: 0,
            report: FrameReport {
                calibration: CalibrationReport::default(),
                map,
                path: Some(Plan {
                    status: PlanStatus::GoalBlocked,
                    waypoints_m: Vec::new(),
                    length_m: 0.0,
                    lee_length_cells: None,
                    iterations: 0,
                    trusted: true,
                    timing_ms: PlanTiming::default(),
                }),
                clusters: Vec::new(),
                warnings: Vec::new(),
                floor_residual_fraction: 0.0,
                timing_ms: StageTiming::default(),
            },
        }
    }

    impl Transport for GoalBlocked {
        fn open(&self) -> Pin<Box<dyn Future<Output = anyhow::Result<Link>> + Send + '_>> {
            let (late, wall_ahead) = (self.late, self.wall_ahead);
            Box::pin(async move {
                let (frames, mut incoming) = mpsc::channel::<FrameRequest>(1);
                let (answers, results) = mpsc::channel(4);
                tokio::spawn(async move {
                    while let Some(f) = incoming.recv().await {
                        if f.sequence.is_multiple_of(2) {
                            tokio::time::sleep(late).await;
                        }
                        let r = goal_blocked(f.sequence, wall_ahead.then(wall_ahead_map));
                        if answers.send(Ok(r)).await.is_err() {
                            break;
                        }
                    }
                });
                Ok(Link { frames, results })
            })
        }
    }

    /// Blank 32 × 24 pairs (the fake service looks at none of them).
    struct Blank(CameraModel);

    impl Blank {
        fn new() -> Self {
            Blank(CameraModel {
                width: 32,
                height: 24,
                fx: 30.0,
                fy: 30.0,
                cx: 15.5,
                cy: 11.5,
                baseline_m: 0.075,
                doffs_px: 0.0,
                max_disparity: None,
                mount: None,
            })
        }
    }

    impl FrameSource for Blank {
        fn camera(&self) -> &CameraModel {
            &self.0
        }

        fn capture(
            &mut self,
            _truth: Option<Pose2>,
        ) -> anyhow::Result<Option<stereonav_proto::EncodedPair>> {
            let img = stereonav_pipeline::image::GrayImage::from_vec(32, 24, vec![0; 32 * 24])?;
            Ok(Some(stereonav_proto::EncodedPair::mono8(&img, &img)))
        }
    }

    /// Without a path the robot turns in place after [`NO_PATH_RECOVERY`], even when late
    /// results stop it in between ("no fresh result" must not restart the wait).
    #[tokio::test]
    async fn without_a_path_it_turns_to_look_even_with_late_results() -> anyhow::Result<()> {
        let scene = stereonav_sim::scenes::empty_floor();
        let mut base = SimScout::new(&scene, ScoutLimits::default());
        let mut source = Blank::new();
        let opts = AgentOptions {
            goal: Some([3.0, 1.0]),
            capture_hz: 5.0,
            result_timeout: Duration::from_millis(150),
            max_duration: NO_PATH_RECOVERY + Duration::from_secs(2),
            ..Default::default()
        };
        let service = GoalBlocked {
            late: Duration::from_millis(400),
            wall_ahead: false,
        };
        let (_stop, stop_rx) = tokio::sync::watch::channel(false);
        let traj = run(&opts, &mut base, &mut source, &service, stop_rx).await;
        let reasons = |why: &str| traj.stops.iter().filter(|s| s.1 == why).count();
        // The late results did interleave stops for stale results with the no-path stops.
        assert!(
            reasons("no fresh result") > 2 && reasons("no path") > 2,
            "{:?}",
            traj.stops
        );
        // Turning left (the goal is to the left), in place.
        let turning = traj
            .commands
            .iter()
            .filter(|c| c[1] == 0.0 && c[2] == RECOVERY_TURN_RAD_S)
            .count();
        assert!(turning > 0, "never turned: {:?}", traj.stops);
        let first = traj
            .commands
            .iter()
            .find(|c| c[2] == RECOVERY_TURN_RAD_S)
            .map_or(f64::NAN, |c| c[0]);
        assert!(
            first > NO_PATH_RECOVERY.as_secs_f64(),
            "turned at {first} s"
        );
        Ok(())
    }

    /// Issue 13: an obstacle inside the stopping distance (one the robot may no longer see)
    /// and no path do not hold the robot for good: after the usual wait it turns in place
    /// one way, all round, and then asks the service to forget its blind zone.
    #[tokio::test]
    async fn blocked_ahead_without_a_path_it_looks_all_round_then_asks_to_forget()
    -> anyhow::Result<()> {
        let scene = stereonav_sim::scenes::empty_floor();
        let mut base = SimScout::new(&scene, ScoutLimits::default());
        let mut source = Blank::new();
        // A full turn at 0.3 rad/s takes 21 s of simulated time (20 Hz ticks, lock step).
        let opts = AgentOptions {
            goal: Some([3.0, 0.1]),
            capture_hz: 5.0,
            result_timeout: Duration::from_millis(400),
            max_duration: NO_PATH_RECOVERY + Duration::from_secs(30),
            ..Default::default()
        };
        let service = GoalBlocked {
            late: Duration::ZERO,
            wall_ahead: true,
        };
        let (_stop, stop_rx) = tokio::sync::watch::channel(false);
        let traj = run(&opts, &mut base, &mut source, &service, stop_rx).await;
        assert!(
            traj.stopped_for("obstacle inside the stopping distance"),
            "{:?}",
            traj.stops
        );
        let taken = traj.recoveries_taken();
        assert_eq!(taken.first(), Some(&TURN_TO_LOOK), "{taken:?}");
        assert!(taken.contains(&FORGET_BLIND_ZONE), "{taken:?}");
        // Always the same way (the goal is to the left), never forwards.
        let turns: Vec<&[f64; 3]> = traj.commands.iter().filter(|c| c[2] != 0.0).collect();
        assert!(turns.iter().all(|c| c[2] > 0.0 && c[1] == 0.0), "{turns:?}");
        // The request went out on a frame.
        assert!(traj.captures.iter().any(|c| c.forget_blind_zone));
        Ok(())
    }
}
