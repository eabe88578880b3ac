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
use stereonav_proto::{FrameAnswer, FrameRequest};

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

/// The `why` of a run stopped by SIGTERM or Ctrl-C.
pub const INTERRUPTED: &str = "interrupted";
/// The `why` of a run whose frame source ran out (a recording streamed to its end).
pub const NO_MORE_FRAMES: &str = "the frame source has no more frames";

impl Outcome {
    /// The agent's exit status for this outcome (documented in the README):
    /// 0 the goal reached, or without a goal every frame streamed; 3 stopped for safety
    /// (or out of frames before the goal); 4 timed out; 5 collided (a simulated base);
    /// 6 interrupted (SIGTERM, Ctrl-C). Errors exit with 2.
    pub fn exit_status(&self, had_goal: bool) -> u8 {
        match self {
            Outcome::Reached => 0,
            Outcome::StoppedSafe { why } if why == NO_MORE_FRAMES && !had_goal => 0,
            Outcome::StoppedSafe { why } if why == INTERRUPTED => 6,
            Outcome::StoppedSafe { .. } => 3,
            Outcome::Timeout => 4,
            Outcome::Collided { .. } => 5,
        }
    }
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
    /// The fleet replica that computed the result (empty from a single service).
    pub replica_id: String,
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
    /// Frames the service answered with an error `[t, reason]` (the run goes on).
    pub rejections: Vec<(f64, String)>,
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
    /// The odometry pose `[x, y, theta]` sent with the frame; `None` when the base had no
    /// current odometry (the frame then went without a pose and without a goal).
    pub odom: Option<[f64; 3]>,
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

/// The connection to the service: opened with backoff, dropped when its results stop.
struct LinkState {
    link: Option<Link>,
    backoff: Duration,
    next_connect: Instant,
}

/// The first wait before reconnecting, doubled at each failure up to [`MAX_BACKOFF`].
const FIRST_BACKOFF: Duration = Duration::from_millis(200);
const MAX_BACKOFF: Duration = Duration::from_secs(3);

impl LinkState {
    fn new() -> Self {
        Self {
            link: None,
            backoff: FIRST_BACKOFF,
            next_connect: Instant::now(),
        }
    }

    /// Opens the link when there is none and its retry time has come.
    async fn keep_up(&mut self, transport: &dyn Transport, robot: &str, now: Instant) {
        if self.link.is_some() || now < self.next_connect {
            return;
        }
        match transport.open().await {
            Ok(l) => {
                tracing::info!(robot = %robot, "connected to the service");
                self.link = Some(l);
                self.backoff = FIRST_BACKOFF;
            }
            Err(e) => {
                tracing::warn!(robot = %robot, error = %format!("{e:#}"), retry_in_s = self.backoff.as_secs_f64(), "cannot reach the service");
                self.next_connect = now + self.backoff;
                self.backoff = (self.backoff * 2).min(MAX_BACKOFF);
            }
        }
    }

    /// Drops the link (its results stopped); the next try waits the current backoff.
    fn lost(&mut self, robot: &str, now: Instant) {
        tracing::warn!(robot = %robot, "lost the link to the service; stopped, reconnecting");
        self.link = None;
        self.next_connect = now + self.backoff;
    }
}

/// The look-around of a robot held without a way: how far it has turned in place, the
/// heading it had at the last tick of it, the side it turns to, where it began, and a
/// pending request to forget the blind zone.
#[derive(Default)]
struct LookAround {
    looked_rad: f64,
    heading: Option<f64>,
    side: Option<f64>,
    from: Option<[f64; 2]>,
    forget_pending: bool,
}

impl LookAround {
    /// The robot drives: the look-around so far counts until it has got somewhere (a path
    /// that comes and goes while it creeps past what holds it must not restart it).
    fn driving(&mut self, odom: Pose2) {
        if self
            .from
            .is_none_or(|p| (odom.x - p[0]).hypot(odom.y - p[1]) > LOOK_RESET_M)
        {
            self.looked_rad = 0.0;
            self.side = None;
            self.from = None;
        }
    }

    /// One tick of turning in place: counts the turn, logs a new look-around, and asks to
    /// forget the blind zone after a full turn.
    fn turning(&mut self, odom: Pose2, now_t: f64, traj: &mut Trajectory) {
        match self.heading {
            Some(h) => {
                self.looked_rad +=
                    stereonav_pipeline::geometry::heading_change(h, odom.theta).abs();
            }
            // A new look-around (not one resumed after a stale result).
            None if self.looked_rad == 0.0 => {
                tracing::info!(t = now_t, "held without a way: turning in place to look");
                traj.recoveries.push((now_t, TURN_TO_LOOK.to_owned()));
                self.from.get_or_insert([odom.x, odom.y]);
            }
            None => {}
        }
        self.heading = Some(odom.theta);
        if self.looked_rad >= LOOK_AROUND_RAD {
            self.looked_rad = 0.0;
            self.forget_pending = true;
            tracing::info!(
                t = now_t,
                "turned all round: asking the service to forget the blind zone"
            );
            traj.recoveries.push((now_t, FORGET_BLIND_ZONE.to_owned()));
        }
    }

    /// The turn direction (+1 left, −1 right): towards the goal's side, chosen once per
    /// look-around (a goal straight ahead would otherwise flip the side at every tick and
    /// the robot would shake in place, seen in a cluttered room).
    fn side(&mut self, goal: Option<[f64; 2]>, odom: Pose2) -> f64 {
        *self.side.get_or_insert_with(|| {
            goal.map_or(1.0, |g| {
                if odom.inverse_apply(g)[1] < 0.0 {
                    -1.0
                } else {
                    1.0
                }
            })
        })
    }
}

/// Frames sent and not yet answered that are remembered, with the pose at their capture.
const CAPTURES_KEPT: usize = 64;

/// The state of one run between control ticks.
struct RunState<'a> {
    opts: &'a AgentOptions,
    start: Instant,
    traj: Trajectory,
    link: LinkState,
    /// Frames sent: sequence, odometry at capture (if the base had it), capture time.
    captures: VecDeque<(u64, Option<Pose2>, Instant)>,
    seq: u64,
    next_capture: Instant,
    next_progress: Instant,
    /// The path being followed, in the odometry frame.
    plan: Vec<[f64; 2]>,
    /// The latest map and the odometry pose of its frame.
    latest_map: Option<(OccupancyGrid, Pose2)>,
    last_result: Option<Instant>,
    untrusted_path: bool,
    last_stop_reason: String,
    no_path_since: Option<Instant>,
    look: LookAround,
}

impl<'a> RunState<'a> {
    fn new(opts: &'a AgentOptions) -> Self {
        let now = Instant::now();
        Self {
            opts,
            start: now,
            traj: Trajectory::default(),
            link: LinkState::new(),
            captures: VecDeque::new(),
            seq: 0,
            next_capture: now,
            next_progress: now + PROGRESS_EVERY,
            plan: Vec::new(),
            latest_map: None,
            last_result: None,
            untrusted_path: false,
            last_stop_reason: String::new(),
            no_path_since: None,
            look: LookAround::default(),
        }
    }

    /// Seconds since the start of the run.
    fn t(&self, at: Instant) -> f64 {
        (at - self.start).as_secs_f64()
    }

    /// Takes every result that has arrived; a closed results channel drops the link.
    fn take_results(&mut self, now: Instant, base: &mut dyn Base) {
        let Some(link) = self.link.link.as_mut() else {
            return;
        };
        let mut answers = Vec::new();
        let mut rejections = Vec::new();
        let dropped = loop {
            match link.results.try_recv() {
                Ok(Ok(r)) => answers.push(r),
                Ok(Err(reason)) => rejections.push(reason),
                Err(tokio::sync::mpsc::error::TryRecvError::Empty) => break false,
                Err(tokio::sync::mpsc::error::TryRecvError::Disconnected) => break true,
            }
        };
        for answer in answers {
            self.take_answer(answer, base);
        }
        for reason in rejections {
            tracing::warn!(robot = %self.opts.robot_id, %reason, "the service rejected a frame");
            let t = self.t(Instant::now());
            self.traj.rejections.push((t, reason));
        }
        if dropped {
            self.link.lost(&self.opts.robot_id, now);
        }
    }

    /// One result: logged, its map kept, its path placed with its frame's pose and taken
    /// when the service trusts it.
    fn take_answer(&mut self, mut r: FrameAnswer, base: &mut dyn Base) {
        let arrived = Instant::now();
        let Some(&(_, pose, captured)) = self.captures.iter().find(|c| c.0 == r.sequence) else {
            return;
        };
        if let Some(pose) = pose {
            base.result_received(&r, pose);
        }
        let path = r.report.path.as_ref();
        self.traj.results.push(ResultLog {
            t: self.t(arrived),
            sequence: r.sequence,
            latency_ms: (arrived - captured).as_secs_f64() * 1e3,
            path_status: path.map_or("none".into(), |p| format!("{:?}", p.status)),
            mount: mount_of(&r.report.calibration),
            trusted: path.is_some_and(|p| p.trusted),
            replica_id: r.replica_id.clone(),
        });
        self.last_result = Some(arrived);
        // A path planned on a frame whose perception the service does not trust (weak
        // calibration, swapped images, ...) is not driven on; nor is one of a frame sent
        // without a pose (it cannot be placed).
        self.untrusted_path = path.is_some_and(|p| !p.trusted);
        match (
            pose,
            path.filter(|p| {
                p.trusted && matches!(p.status, PlanStatus::Found | PlanStatus::TowardGoal)
            }),
        ) {
            (Some(pose), Some(p)) => {
                self.plan = p.waypoints_m.iter().map(|&w| pose.apply(w)).collect();
                self.traj.paths.push(self.plan.clone());
            }
            _ => self.plan.clear(),
        }
        self.latest_map = pose.and_then(|pose| r.report.map.take().map(|m| (m, pose)));
    }

    /// Captures and sends a frame when one is due and the link is up (rendering blocks
    /// this task: the sim runs in lock step with its camera). `Err` ends the run.
    fn capture(
        &mut self,
        base: &mut dyn Base,
        source: &mut dyn FrameSource,
        now: Instant,
    ) -> Result<(), Outcome> {
        if self.link.link.is_none() || now < self.next_capture {
            return Ok(());
        }
        self.next_capture = now + Duration::from_secs_f64(1.0 / self.opts.capture_hz);
        // No pose until the base has odometry: a made-up one would be fused into the
        // service's memory. Without a pose the goal has no place in the frame either.
        let odom = base.odometry_fresh().then(|| base.odometry());
        let goal_local = odom.and_then(|o| self.opts.goal.map(|g| o.inverse_apply(g)));
        let images = match source.capture(base.ground_truth().map(|g| g.pose)) {
            Ok(Some(pair)) => pair,
            Ok(None) => {
                base.stop();
                return Err(Outcome::StoppedSafe {
                    why: NO_MORE_FRAMES.into(),
                });
            }
            // A frame that could not be taken is skipped; the stale-result stop covers a
            // source that keeps failing.
            Err(_) => return Ok(()),
        };
        self.seq += 1;
        let frame = FrameRequest {
            robot_id: self.opts.robot_id.clone(),
            sequence: self.seq,
            capture_time_ns: now_ns(),
            camera: Some(source.camera().clone()),
            images,
            goal: goal_local,
            odom,
            forget_blind_zone: std::mem::take(&mut self.look.forget_pending),
        };
        self.traj.captures.push(CaptureLog {
            t: self.t(now),
            sequence: self.seq,
            truth: base
                .ground_truth()
                .map(|g| [g.pose.x, g.pose.y, g.pose.theta]),
            odom: odom.map(|o| [o.x, o.y, o.theta]),
            goal: goal_local,
            forget_blind_zone: frame.forget_blind_zone,
        });
        self.captures.push_back((self.seq, odom, now));
        while self.captures.len() > CAPTURES_KEPT {
            self.captures.pop_front();
        }
        if let Some(link) = self.link.link.as_ref() {
            // The link holds at most one frame: a newer one is worth more than an old one.
            let _ = link.frames.try_send(frame);
        }
        Ok(())
    }

    /// Advances a simulated base's physics and records the pose; `Some` ends the run (a
    /// collision, the goal reached).
    fn step_base(&mut self, base: &mut dyn Base, dt: f64) -> Option<Outcome> {
        base.tick(dt);
        let truth = base.ground_truth();
        let recorded = truth.as_ref().map_or_else(|| base.odometry(), |g| g.pose);
        let now_t = self.t(Instant::now());
        self.traj
            .poses
            .push([now_t, recorded.x, recorded.y, recorded.theta]);
        if let Some(why) = truth.and_then(|g| g.collision) {
            return Some(Outcome::Collided { why });
        }
        let odom = base.odometry();
        if let Some(goal) = self.opts.goal
            && (odom.x - goal[0]).hypot(odom.y - goal[1]) < self.opts.goal_tolerance_m
        {
            base.stop();
            return Some(Outcome::Reached);
        }
        if Instant::now() >= self.next_progress {
            self.next_progress += PROGRESS_EVERY;
            log_progress(self.t(Instant::now()), odom, self.opts.goal, &self.traj);
        }
        None
    }

    /// Why the robot must not drive on now, if it must not.
    fn stop_reason(&self, base: &dyn Base, odom: Pose2) -> Option<StopReason> {
        let (v, _) = base.speeds();
        let stopping = v * v / (2.0 * base.max_linear_accel()) + 0.15;
        let radius = base.radius_m();
        if !base.odometry_fresh() {
            Some(StopReason::NoOdometry)
        } else if self.link.link.is_none() {
            Some(StopReason::NoConnection)
        } else if self
            .last_result
            .is_none_or(|r| Instant::now() - r > self.opts.result_timeout)
        {
            Some(StopReason::NoFreshResult)
        } else if self.latest_map.as_ref().is_some_and(|(m, at)| {
            // The corridor is the footprint's sweep: the planner keeps its clearance (less
            // in a tight gap, see `robot.min_clearance_m`), this only catches what the path
            // would hit.
            obstacle_ahead(m, *at, odom, stopping + radius, radius)
        }) {
            Some(StopReason::ObstacleAhead)
        } else if self.opts.goal.is_none() {
            Some(StopReason::NoGoal)
        } else if self.plan.is_empty() && self.untrusted_path {
            Some(StopReason::UntrustedPath)
        } else if self.plan.is_empty() {
            Some(StopReason::NoPath)
        } else {
            None
        }
    }

    /// Whether the robot turns in place to look around at this tick.
    ///
    /// Recovery applies to a robot held for a while for want of a path (none, or one not
    /// trusted) or by an obstacle ahead, with or without a path: an obstacle it cannot see
    /// any more (at its feet, below the camera's view) would otherwise hold it for good —
    /// seen both without a path and with one that squeezed past what was left of a
    /// phantom, straight ahead, which the robot turned to and from. Stale results, a lost
    /// link or odometry stop it completely.
    fn recovering(&mut self, stop_reason: Option<StopReason>, odom: Pose2, now_t: f64) -> bool {
        // How long the robot has been without a path it can drive on (none, or one it is
        // blocked on): only driving restarts it, other stops in between (a late result) do
        // not.
        let held = self.plan.is_empty() || stop_reason == Some(StopReason::ObstacleAhead);
        if held {
            self.no_path_since.get_or_insert_with(Instant::now);
        } else if stop_reason.is_none() {
            self.no_path_since = None;
            self.look.driving(odom);
        }
        let no_path_for = self
            .no_path_since
            .map_or(Duration::ZERO, |since| since.elapsed());
        let wait = if self.plan.is_empty() {
            NO_PATH_RECOVERY
        } else {
            // With a path the robot first turns towards it (up to half a turn at half the
            // base's rate: about 5 s).
            BLOCKED_WITH_PATH_RECOVERY
        };
        let recovering =
            held && no_path_for > wait && stop_reason.is_some_and(StopReason::recoverable);
        if recovering {
            self.look.turning(odom, now_t, &mut self.traj);
        } else {
            self.look.heading = None;
        }
        recovering
    }

    /// Commands the base for this tick and records the command.
    fn command(
        &mut self,
        base: &mut dyn Base,
        stop_reason: Option<StopReason>,
        recovering: bool,
        odom: Pose2,
        now_t: f64,
    ) {
        let speeds = match stop_reason {
            Some(reason) => {
                self.record_stop(reason, now_t);
                self.held_command(reason, recovering, odom)
            }
            None => {
                self.last_stop_reason.clear();
                // A path exists only with a goal.
                let goal = self.opts.goal.unwrap_or([odom.x, odom.y]);
                let follower = &self.opts.follower;
                let target = follower.target(odom, &self.plan).unwrap_or(goal);
                let to_goal = (odom.x - goal[0]).hypot(odom.y - goal[1]);
                Some(follower.command(odom, target, to_goal))
            }
        };
        let (lin, ang) = match speeds {
            Some((lin, ang)) => {
                base.command(lin, ang);
                (lin, ang)
            }
            None => {
                base.stop();
                (0.0, 0.0)
            }
        };
        self.traj.commands.push([now_t, lin, ang]);
    }

    /// Logs a stop when its reason changes.
    fn record_stop(&mut self, reason: StopReason, now_t: f64) {
        let why = reason.as_str();
        if why != self.last_stop_reason {
            tracing::debug!(t = now_t, why, "stopped");
            self.traj.stops.push((now_t, why.to_owned()));
            self.last_stop_reason = why.to_owned();
        }
    }

    /// The command of a stopped robot: a turn in place, or `None` to stand still.
    ///
    /// An obstacle ahead stops forward motion only: the robot may still turn in place
    /// towards its path (the corridor ahead then clears); any other reason stops it
    /// completely. Recovery: a robot without a path for a while turns in place (a round
    /// base sweeps nothing) to see its surroundings anew; fresh sightings clear remembered
    /// obstacles that were not there and show the way. A path the service does not trust
    /// is no path: new views may give it back its floor.
    fn held_command(
        &mut self,
        reason: StopReason,
        recovering: bool,
        odom: Pose2,
    ) -> Option<(f64, f64)> {
        if recovering {
            let side = self.look.side(self.opts.goal, odom);
            return Some((0.0, side * RECOVERY_TURN_RAD_S));
        }
        let follower = &self.opts.follower;
        let target = follower.target(odom, &self.plan);
        match (reason, target) {
            (StopReason::ObstacleAhead, Some(target)) => {
                let local = odom.inverse_apply(target);
                let heading = local[1].atan2(local[0]);
                // Straight at the obstacle: turn towards where the path goes beyond it (the
                // last waypoint), or left, until the corridor clears.
                let side = if heading.abs() > 0.05 {
                    heading.signum()
                } else {
                    let far = self
                        .plan
                        .last()
                        .map_or([0.0, 1.0], |&p| odom.inverse_apply(p));
                    if far[1] < 0.0 { -1.0 } else { 1.0 }
                };
                Some((0.0, side * follower.max_angular * 0.5))
            }
            _ => None,
        }
    }

    /// Stops the base, lets a simulated one come to rest in the record (its deceleration
    /// is limited), and closes the record with the outcome.
    fn finish(mut self, base: &mut dyn Base, outcome: Outcome, dt: f64) -> Trajectory {
        base.stop();
        let t_end = self.t(Instant::now());
        for k in 0..(self.opts.control_hz as usize) {
            base.tick(dt);
            if let Some(g) = base.ground_truth() {
                let at = t_end + (k + 1) as f64 * dt;
                self.traj.poses.push([at, g.pose.x, g.pose.y, g.pose.theta]);
            }
        }
        let outcome = match outcome {
            Outcome::Timeout if !self.last_stop_reason.is_empty() => Outcome::StoppedSafe {
                why: format!("timed out while stopped: {}", self.last_stop_reason),
            },
            o => o,
        };
        self.traj.outcome = Some(outcome);
        self.traj
    }
}

/// Runs the robot to the goal over `transport`, with frames from `source`: at each control
/// tick it keeps the link up, takes the results that arrived, captures a frame when one is
/// due, advances the base, and drives along the path unless safety stops it.
pub async fn run(
    opts: &AgentOptions,
    base: &mut dyn Base,
    source: &mut dyn FrameSource,
    transport: &dyn Transport,
    mut stop_signal: tokio::sync::watch::Receiver<bool>,
) -> Trajectory {
    let mut state = RunState::new(opts);
    let control_dt = 1.0 / opts.control_hz;
    let mut control = tokio::time::interval(Duration::from_secs_f64(control_dt));
    control.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let outcome = loop {
        tokio::select! {
            _ = control.tick() => {}
            _ = stop_signal.changed() => {
                base.stop();
                break Outcome::StoppedSafe { why: INTERRUPTED.into() };
            }
        }
        let now = Instant::now();
        if now - state.start > opts.max_duration {
            break Outcome::Timeout;
        }
        state.link.keep_up(transport, &opts.robot_id, now).await;
        state.take_results(now, base);
        if let Err(outcome) = state.capture(base, source, now) {
            break outcome;
        }
        if let Some(outcome) = state.step_base(base, control_dt) {
            break outcome;
        }
        let odom = base.odometry();
        let stop_reason = state.stop_reason(base, odom);
        let now_t = state.t(Instant::now());
        let recovering = state.recovering(stop_reason, odom, now_t);
        state.command(base, stop_reason, recovering, odom, now_t);
    };
    state.finish(base, outcome, control_dt)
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
            replica_id: String::new(),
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
