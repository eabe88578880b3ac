//! Robot sessions and the worker pool that runs the pipeline for them.
//!
//! Each robot id is a session with its own camera, pipeline (and so its own re-calibration
//! state and history), sequence tracking and statistics. Pipeline work runs on a fixed pool
//! of worker threads, never on the async runtime. Per session at most one frame waits: a
//! newer frame replaces a waiting one (latest wins, counted as dropped), so latency does not
//! grow under overload; a session is queued for the workers at most once at a time.
//!
//! The table holds at most `max_sessions` robots. When it is full, a new robot takes the
//! place of the session idle longest (no frame for `session_idle` or more, none waiting or
//! in work); with every session busier than that, the new robot is refused. Robots come and
//! go on a shared server (renamed, replaced, restarted with a new id): without this, the
//! table would fill up once and refuse every new robot until a restart.
//!
//! With a state directory ([`crate::state_dir`]) each session's camera, calibration and
//! obstacle memory are saved by a thread of their own (at most every [`SAVE_INTERVAL`]
//! while frames come, at once after a reset, and for every session at shutdown), and taken
//! up again at start or when the robot's first frame comes with the camera it had.

use crate::lock;
use crate::now_ns;
use crate::record::{Outcome, Recorder, Start, Turn};
use crate::state_dir::{RobotState, StateDir};
use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, mpsc};
use std::time::{Duration, Instant};
use stereonav_pipeline::camera::CameraModel;
use stereonav_pipeline::image::GrayImage;
use stereonav_pipeline::pipeline::{CalibrationReport, FrameReport};
use stereonav_pipeline::{Pipeline, PipelineConfig};
pub use stereonav_proto::FrameAnswer;
use stereonav_proto::{FrameRequest, ProtoError};
use tokio::sync::oneshot;

pub use crate::metrics::Metrics;
use crate::metrics::RobotSample;

/// Calibration events kept per session.
const HISTORY_LEN: usize = 50;
/// A streaming robot's state is saved at most this often: a restart loses at most this
/// much of its calibration and memory, and a fleet of robots at 10 Hz writes a few files
/// a second rather than one per frame.
pub const SAVE_INTERVAL: Duration = Duration::from_secs(2);
/// Why a frame got no result.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    #[error("malformed frame")]
    Wire(#[from] ProtoError),
    #[error("the session's first frame must carry the camera")]
    NoCamera,
    #[error("robot_id must be 1 to 128 characters, not {length}")]
    RobotId { length: usize },
    #[error("{which} image has {pixels} pixels, the limit is {limit}")]
    ImageTooLarge {
        which: &'static str,
        pixels: u64,
        limit: u64,
    },
    #[error("left image is {}x{} but right is {}x{}", left[0], left[1], right[0], right[1])]
    PairSizes { left: [u32; 2], right: [u32; 2] },
    #[error("images are {}x{}, the camera is {}x{}", image[0], image[1], camera[0], camera[1])]
    CameraSize { image: [u32; 2], camera: [u32; 2] },
    #[error("the camera or the service's pipeline configuration cannot be used")]
    Setup(#[source] stereonav_pipeline::pipeline::PipelineError),
    #[error("frame {sequence} was replaced by a newer frame before it was processed")]
    Dropped { sequence: u64 },
    #[error(
        "too many robot sessions ({count}), none idle for {idle_s} s to make room; raise max_sessions"
    )]
    TooManySessions { count: usize, idle_s: f64 },
    #[error("the service is shutting down")]
    ShuttingDown,
    #[error("the service failed on this frame (a bug; the frame was dropped): {message}")]
    Panicked { message: String },
    #[error("pipeline")]
    Pipeline(#[source] stereonav_pipeline::pipeline::PipelineError),
}

impl FrameError {
    /// Whether the robot sent something wrong (rather than the service failing).
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            Self::Wire(_)
                | Self::RobotId { .. }
                | Self::ImageTooLarge { .. }
                | Self::PairSizes { .. }
                | Self::CameraSize { .. }
                | Self::NoCamera
                | Self::Setup(_)
        )
    }
}

/// Limits and pipeline configuration of the engine.
#[derive(Clone)]
pub struct EngineConfig {
    pub workers: usize,
    pub max_sessions: usize,
    /// A full table gives a new robot the place of a session without a frame for this long.
    pub session_idle: Duration,
    /// Largest image accepted, pixels (width × height).
    pub max_image_pixels: u64,
    pub pipeline: PipelineConfig,
    /// Where each robot's state is kept across restarts (`--state-dir`); `None`: nowhere.
    pub state_dir: Option<StateDir>,
    /// The fleet replica this engine is (`--replica-id`; empty outside a fleet): put in
    /// every answer.
    pub replica_id: String,
    /// Called with each robot's state when it is saved (as often as a state directory
    /// is written): the fleet publishes it. `None`: nobody.
    pub publish_state: Option<StatePublisher>,
    /// Where each turn (frame, result, and the state when due) is recorded (`--record`);
    /// `None`: nowhere.
    pub recorder: Option<Recorder>,
    /// The live Foxglove view (`--foxglove`); `None`: none.
    pub live: Option<Arc<crate::foxglove_live::LiveView>>,
    /// The web console's pictures (drawn only while a console watches); `None`: none.
    pub console: Option<Arc<crate::console::Console>>,
}

/// Takes a robot's state as it is saved (see [`EngineConfig::publish_state`]); it must
/// not block: it runs on the engine's saver thread.
pub type StatePublisher = Arc<dyn Fn(RobotState) + Send + Sync>;

impl std::fmt::Debug for EngineConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EngineConfig")
            .field("workers", &self.workers)
            .field("max_sessions", &self.max_sessions)
            .field("state_dir", &self.state_dir)
            .field("replica_id", &self.replica_id)
            .field("publish_state", &self.publish_state.is_some())
            .field("recorder", &self.recorder)
            .finish_non_exhaustive()
    }
}

/// A calibration event of a session (also as the state directory saves it).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationEvent {
    pub time_ns: i64,
    pub calibration: CalibrationReport,
}

/// What REST and gRPC report about a session.
#[derive(Debug, Clone)]
pub struct SessionInfo {
    pub robot_id: String,
    pub frames: u64,
    pub errors: u64,
    pub dropped: u64,
    pub last_sequence: Option<u64>,
    pub last_frame_age_s: Option<f64>,
    pub rate_hz: f64,
    pub current: Option<CalibrationReport>,
    pub source: &'static str,
    pub history: Vec<CalibrationEvent>,
}

/// What a worker's turn hands on besides its answer: the state the frame started from
/// (for the recorder), and the live view and console picture it owes (sent once the
/// answer is).
#[derive(Default)]
struct TurnExtras {
    start: Option<Start>,
    view: Option<crate::foxglove_live::PendingView>,
    picture: Option<crate::console::PendingPicture>,
}

/// Where a frame's answer goes.
type Reply = oneshot::Sender<Result<FrameAnswer, FrameError>>;

struct Job {
    frame: FrameRequest,
    reply: Reply,
    /// When the frame arrived, nanoseconds since the Unix epoch.
    received_ns: i64,
}

#[derive(Default)]
struct Waiting {
    job: Option<Job>,
    queued: bool,
    /// When the last frame arrived.
    last_frame: Option<Instant>,
}

#[derive(Default)]
struct Work {
    camera: Option<CameraModel>,
    pipeline: Option<Pipeline>,
    /// Whether the state directory was asked for this robot's saved state (once per
    /// session, with its first camera).
    restore_checked: bool,
}

#[derive(Default)]
struct Stats {
    frames: u64,
    errors: u64,
    dropped: u64,
    last_sequence: Option<u64>,
    last_frame: Option<Instant>,
    /// Exponential moving average of the frame rate.
    rate_hz: f64,
    current: Option<CalibrationReport>,
    estimated: bool,
    nominal: bool,
    history: VecDeque<CalibrationEvent>,
    /// When the session was last handed to the saver.
    save_requested: Option<Instant>,
}

struct Session {
    id: String,
    waiting: Mutex<Waiting>,
    work: Mutex<Work>,
    stats: Mutex<Stats>,
    /// Whether the recorder needs the session's state with its next turn: the state does
    /// not follow from the turns recorded before (a new session, one restored or taken
    /// over, a reset, a turn the recorder dropped).
    record_state: AtomicBool,
}

impl Session {
    /// An empty session; `last_frame` as if a frame had come then (evictable once idle).
    fn new(id: &str, last_frame: Option<Instant>) -> Self {
        Session {
            id: id.to_owned(),
            waiting: Mutex::new(Waiting {
                last_frame,
                ..Default::default()
            }),
            work: Mutex::new(Work::default()),
            stats: Mutex::new(Stats::default()),
            record_state: AtomicBool::new(true),
        }
    }
}

/// A session's state now, as a state file keeps it (`None` before its first frame).
fn snapshot(session: &Session) -> Option<RobotState> {
    snapshot_of(session, &lock(&session.work))
}

/// [`snapshot`] with the session's work already locked.
fn snapshot_of(session: &Session, work: &Work) -> Option<RobotState> {
    let (Some(camera), Some(pipeline)) = (work.camera.as_ref(), work.pipeline.as_ref()) else {
        return None;
    };
    let (camera, pipeline) = (camera.into(), pipeline.state());
    let st = lock(&session.stats);
    Some(RobotState {
        format: crate::state_dir::FORMAT.to_owned(),
        version: crate::state_dir::VERSION,
        robot_id: session.id.clone(),
        saved_unix_ns: now_ns(),
        camera,
        estimated: st.estimated,
        current: st.current.clone(),
        history: st.history.iter().cloned().collect(),
        pipeline,
    })
}

struct Inner {
    config: EngineConfig,
    sessions: Mutex<HashMap<String, Arc<Session>>>,
    ready: Mutex<Option<mpsc::SyncSender<Arc<Session>>>>,
    /// Transports that died while the service ran.
    down: Mutex<Vec<&'static str>>,
    metrics: Metrics,
    saver: Saver,
    /// Workers running a frame now.
    busy: AtomicUsize,
}

/// The sessions waiting to be saved, and whether the service stops.
#[derive(Default)]
struct Saver {
    due: Mutex<(HashMap<String, Arc<Session>>, bool)>,
    wake: Condvar,
}

/// The sessions and the worker pool. Cheap to clone.
#[derive(Clone)]
pub struct Engine {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine")
            .field("sessions", &lock(&self.inner.sessions).len())
            .finish()
    }
}

impl Engine {
    /// Starts the worker threads.
    pub fn start(config: EngineConfig) -> (Self, Vec<std::thread::JoinHandle<()>>) {
        let (tx, rx) = mpsc::sync_channel::<Arc<Session>>(config.max_sessions.max(1));
        let rx = Arc::new(Mutex::new(rx));
        let workers = config.workers.max(1);
        let engine = Engine {
            inner: Arc::new(Inner {
                config,
                sessions: Mutex::new(HashMap::new()),
                ready: Mutex::new(Some(tx)),
                down: Mutex::new(Vec::new()),
                metrics: Metrics::default(),
                saver: Saver::default(),
                busy: AtomicUsize::new(0),
            }),
        };
        engine.restore_saved_sessions();
        let mut handles: Vec<_> = (0..workers)
            .map(|i| {
                let (engine, rx) = (engine.clone(), rx.clone());
                std::thread::Builder::new()
                    .name(format!("stereonav-worker-{i}"))
                    .spawn(move || engine.worker(&rx))
                    .unwrap_or_else(|e| panic!("cannot start a worker thread: {e}"))
            })
            .collect();
        if engine.keeps_state() {
            let saver = engine.clone();
            handles.push(
                std::thread::Builder::new()
                    .name("stereonav-state-saver".into())
                    .spawn(move || saver.saver())
                    .unwrap_or_else(|e| panic!("cannot start the state saver thread: {e}")),
            );
        }
        (engine, handles)
    }

    /// The web console's pictures, when the engine draws them.
    pub fn console(&self) -> Option<&Arc<crate::console::Console>> {
        self.inner.config.console.as_ref()
    }

    /// Stops taking frames; workers finish what they have and exit, and so does the saver.
    /// Call [`Self::save_all`] once the workers are done.
    pub fn shutdown(&self) {
        lock(&self.inner.ready).take();
        lock(&self.inner.saver.due).1 = true;
        self.inner.saver.wake.notify_all();
    }

    /// Saves every session's state now (at shutdown, after the workers finished); a no-op
    /// without a state directory.
    pub fn save_all(&self) {
        let list: Vec<Arc<Session>> = lock(&self.inner.sessions).values().cloned().collect();
        for s in list {
            self.save(&s);
        }
    }

    /// Whether robot states are kept anywhere: a state directory or the fleet.
    fn keeps_state(&self) -> bool {
        self.inner.config.state_dir.is_some() || self.inner.config.publish_state.is_some()
    }

    /// Whether a session that just processed a frame should be saved.
    fn save_due(&self, session: &Session) -> bool {
        self.keeps_state()
            && lock(&session.stats)
                .save_requested
                .is_none_or(|t| t.elapsed() >= SAVE_INTERVAL)
    }

    /// Hands a session to the saver thread.
    fn request_save(&self, session: &Arc<Session>) {
        if !self.keeps_state() {
            return;
        }
        lock(&session.stats).save_requested = Some(Instant::now());
        lock(&self.inner.saver.due)
            .0
            .insert(session.id.clone(), session.clone());
        self.inner.saver.wake.notify_one();
    }

    /// The saver thread: writes the sessions handed to it until the service stops.
    fn saver(&self) {
        loop {
            let batch = {
                let mut due = lock(&self.inner.saver.due);
                while due.0.is_empty() && !due.1 {
                    due = self
                        .inner
                        .saver
                        .wake
                        .wait(due)
                        .unwrap_or_else(|e| e.into_inner());
                }
                if due.1 {
                    return;
                }
                std::mem::take(&mut due.0)
            };
            for s in batch.values() {
                self.save(s);
            }
        }
    }

    /// Writes one session's state to the state directory and hands it to the fleet (a
    /// session without a pipeline yet has nothing to save).
    fn save(&self, session: &Session) {
        let Some(state) = snapshot(session) else {
            return;
        };
        if let Some(dir) = &self.inner.config.state_dir
            && let Err(e) = dir.save(&state)
        {
            tracing::warn!(robot = %session.id, error = %crate::error_chain(&e), "robot state not saved");
        }
        if let Some(publish) = &self.inner.config.publish_state {
            publish(state);
        }
    }

    /// A robot's state now (`None`: no such session, or no frame processed yet).
    pub fn state_of(&self, robot_id: &str) -> Option<RobotState> {
        let s = lock(&self.inner.sessions).get(robot_id).cloned()?;
        snapshot(&s)
    }

    /// Takes a robot over from another replica: its session is made (or made anew) from
    /// `state` before its first frame here. Whether it was taken up (a full table, or a
    /// state that does not fit this service's pipeline, is logged and refused).
    pub fn adopt(&self, state: RobotState) -> bool {
        let camera = match state.camera.to_camera() {
            Ok(c) => c,
            Err(e) => {
                tracing::warn!(robot = %state.robot_id, error = %crate::error_chain(&e), "robot state not taken over: its camera is not valid");
                return false;
            }
        };
        let session = Arc::new(Session::new(&state.robot_id, Some(Instant::now())));
        if !self.take_up(&session, &camera, state) {
            return false;
        }
        let mut sessions = lock(&self.inner.sessions);
        if !sessions.contains_key(&session.id)
            && sessions.len() >= self.inner.config.max_sessions
            && !self.evict_idle(&mut sessions)
        {
            tracing::warn!(robot = %session.id, "robot state not taken over: the session table is full");
            return false;
        }
        sessions.insert(session.id.clone(), session);
        true
    }

    /// Gives a robot away (another replica owns it now): its session goes, and its last
    /// state is returned for the new owner. A frame in work finishes; one waiting is
    /// answered "dropped".
    pub fn release(&self, robot_id: &str) -> Option<RobotState> {
        let s = lock(&self.inner.sessions).remove(robot_id)?;
        if let Some(job) = lock(&s.waiting).job.take() {
            let sequence = job.frame.sequence;
            let _ = job.reply.send(Err(FrameError::Dropped { sequence }));
        }
        let state = snapshot(&s);
        tracing::info!(robot = %robot_id, "robot handed over to another replica");
        state
    }

    /// A new session's saved state, taken up when it was saved for the camera the robot
    /// now sends (another camera starts afresh).
    fn restore_for_camera(&self, session: &Session, camera: &CameraModel) {
        let Some(state) = self
            .inner
            .config
            .state_dir
            .as_ref()
            .and_then(|d| d.load(&session.id))
        else {
            return;
        };
        match state.camera.to_camera() {
            Ok(saved) if saved == *camera => {
                self.take_up(session, camera, state);
            }
            _ => {
                tracing::info!(robot = %session.id, "saved robot state not used: it was saved for another camera")
            }
        }
    }

    /// At start: a session for each robot saved in the state directory, newest first, up
    /// to `max_sessions`.
    fn restore_saved_sessions(&self) {
        let Some(dir) = &self.inner.config.state_dir else {
            return;
        };
        let saved = match dir.load_all() {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!(error = %crate::error_chain(&e), "no robot state restored");
                return;
            }
        };
        let mut sessions = lock(&self.inner.sessions);
        for state in saved {
            if sessions.len() >= self.inner.config.max_sessions {
                tracing::info!(robot = %state.robot_id, "robot state left in the state directory: the session table is full");
                continue;
            }
            // Evictable once idle as long as a session that streamed.
            let session = Arc::new(Session::new(&state.robot_id, Some(Instant::now())));
            let camera = match state.camera.to_camera() {
                Ok(c) => c,
                Err(e) => {
                    tracing::warn!(robot = %state.robot_id, error = %crate::error_chain(&e), "robot state ignored: its camera is not valid");
                    continue;
                }
            };
            if self.take_up(&session, &camera, state) {
                sessions.insert(session.id.clone(), session);
            }
        }
    }

    /// Builds the session's pipeline for `camera` from its saved state; whether it was
    /// taken up (a state that does not fit the pipeline is logged and left).
    fn take_up(&self, session: &Session, camera: &CameraModel, state: RobotState) -> bool {
        let mut pipeline = match Pipeline::new(camera, &self.inner.config.pipeline) {
            Ok(p) => p,
            Err(e) => {
                tracing::warn!(robot = %session.id, error = %crate::error_chain(&e), "robot state ignored: no pipeline for its camera");
                return false;
            }
        };
        if let Err(e) = pipeline.restore(&state.pipeline) {
            tracing::warn!(robot = %session.id, error = %crate::error_chain(&e), "robot state ignored: it does not fit this service's pipeline");
            return false;
        }
        {
            let mut work = lock(&session.work);
            work.camera = Some(camera.clone());
            work.pipeline = Some(pipeline);
            work.restore_checked = true;
        }
        let mut st = lock(&session.stats);
        st.estimated = state.estimated;
        st.nominal = camera.mount.is_some();
        st.current = state.current;
        st.history = state.history.into();
        while st.history.len() > HISTORY_LEN {
            st.history.pop_front();
        }
        tracing::info!(robot = %session.id, estimated = st.estimated, "robot state restored");
        true
    }

    pub fn metrics(&self) -> &Metrics {
        &self.inner.metrics
    }

    /// Pipeline worker threads.
    pub fn workers(&self) -> usize {
        self.inner.config.workers.max(1)
    }

    pub fn session_count(&self) -> usize {
        lock(&self.inner.sessions).len()
    }

    /// Whether frames are being taken and every transport is up.
    pub fn ready(&self) -> bool {
        lock(&self.inner.ready).is_some() && lock(&self.inner.down).is_empty()
    }

    /// Why the service is not ready, when it is not.
    pub fn not_ready_reason(&self) -> Option<String> {
        let down = lock(&self.inner.down);
        if !down.is_empty() {
            return Some(format!("transport down: {}", down.join(", ")));
        }
        lock(&self.inner.ready)
            .is_none()
            .then(|| "shutting down".to_owned())
    }

    /// Marks a transport as dead: the service is no longer ready.
    pub fn transport_down(&self, name: &'static str) {
        lock(&self.inner.down).push(name);
    }

    /// Queues a frame; the result (or why there is none) arrives on the returned channel.
    pub fn submit(
        &self,
        frame: FrameRequest,
    ) -> oneshot::Receiver<Result<FrameAnswer, FrameError>> {
        let (reply, rx) = oneshot::channel();
        match self.enqueue(frame, reply) {
            Ok(()) => rx,
            Err(e) => self.refuse(e),
        }
    }

    /// Counts a frame that cannot be taken (it did not decode, say) and answers it at once.
    pub fn refuse(&self, e: FrameError) -> oneshot::Receiver<Result<FrameAnswer, FrameError>> {
        self.inner.metrics.frame_failed();
        tracing::warn!(error = %crate::error_chain(&e), "frame rejected");
        let (reply, rx) = oneshot::channel();
        let _ = reply.send(Err(e));
        rx
    }

    fn enqueue(&self, frame: FrameRequest, reply: Reply) -> Result<(), FrameError> {
        if frame.robot_id.is_empty() || frame.robot_id.len() > 128 {
            return Err(FrameError::RobotId {
                length: frame.robot_id.len(),
            });
        }
        let session = {
            let mut sessions = lock(&self.inner.sessions);
            if let Some(s) = sessions.get(&frame.robot_id) {
                s.clone()
            } else {
                if sessions.len() >= self.inner.config.max_sessions
                    && !self.evict_idle(&mut sessions)
                {
                    return Err(FrameError::TooManySessions {
                        count: sessions.len(),
                        idle_s: self.inner.config.session_idle.as_secs_f64(),
                    });
                }
                let s = Arc::new(Session::new(&frame.robot_id, None));
                sessions.insert(frame.robot_id.clone(), s.clone());
                tracing::info!(robot = %frame.robot_id, sessions = sessions.len(), "new robot session");
                s
            }
        };
        let ready = lock(&self.inner.ready)
            .clone()
            .ok_or(FrameError::ShuttingDown)?;
        let mut w = lock(&session.waiting);
        w.last_frame = Some(Instant::now());
        let job = Job {
            frame,
            reply,
            received_ns: now_ns(),
        };
        if let Some(old) = w.job.replace(job) {
            self.inner.metrics.frame_dropped();
            lock(&session.stats).dropped += 1;
            let sequence = old.frame.sequence;
            let _ = old.reply.send(Err(FrameError::Dropped { sequence }));
            if let Some(recorder) = &self.inner.config.recorder {
                // Replaced before it ran: the state did not change, a lost record costs
                // nothing but the record.
                let turn = Turn {
                    frame: old.frame,
                    received_ns: old.received_ns,
                    outcome: Outcome::Replaced,
                    start: None,
                };
                if !recorder.record(turn) {
                    self.inner.metrics.turn_not_recorded();
                }
            }
        }
        if !w.queued {
            w.queued = true;
            drop(w);
            // The queue holds each session at most once: its capacity is max_sessions.
            ready
                .try_send(session)
                .map_err(|_| FrameError::ShuttingDown)?;
        }
        Ok(())
    }

    /// Removes the session idle longest if it has had no frame for `session_idle` and has
    /// none waiting or in work; whether one was removed.
    fn evict_idle(&self, sessions: &mut HashMap<String, Arc<Session>>) -> bool {
        let idle = self.inner.config.session_idle;
        let oldest = sessions
            .iter()
            .filter_map(|(id, s)| {
                let w = lock(&s.waiting);
                let last = w.last_frame?;
                (!w.queued && w.job.is_none() && last.elapsed() >= idle).then_some((last, id))
            })
            .min()
            .map(|(last, id)| (last, id.clone()));
        let Some((last, id)) = oldest else {
            return false;
        };
        sessions.remove(&id);
        if let Some(console) = &self.inner.config.console {
            console.forget(&id);
        }
        self.inner.metrics.session_evicted();
        tracing::info!(
            robot = %id,
            idle_s = last.elapsed().as_secs_f64(),
            "session removed to make room for a new robot"
        );
        true
    }

    fn worker(&self, rx: &Mutex<mpsc::Receiver<Arc<Session>>>) {
        // With one worker no other is ever busy: no thread of its own.
        let alone = (self.inner.config.workers > 1)
            .then(|| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(1)
                    .thread_name(|_| "stereonav-worker-alone".into())
                    .build()
                    .inspect_err(|e| tracing::warn!(error = %e, "cannot start a worker's own thread: its frames share rayon's pool under load too"))
                    .ok()
            })
            .flatten();
        loop {
            let next = lock(rx).recv();
            let Ok(session) = next else { return };
            let job = lock(&session.waiting).job.take();
            if let Some(job) = job {
                let mut extras = TurnExtras::default();
                let result = self.run_turn(alone.as_ref(), &session, &job.frame, &mut extras);
                if result.is_ok() && self.save_due(&session) {
                    self.request_save(&session);
                }
                if let Err(e) = &result {
                    self.inner.metrics.frame_failed();
                    lock(&session.stats).errors += 1;
                    tracing::warn!(robot = %session.id, sequence = job.frame.sequence, error = %crate::error_chain(e), "frame rejected");
                }
                let outcome = self.inner.config.recorder.as_ref().map(|_| match &result {
                    Ok(answer) => Outcome::Answered(Box::new(answer.clone())),
                    Err(e) => Outcome::Rejected(Box::new(crate::grpc::rejection(
                        session.id.clone(),
                        job.frame.sequence,
                        e,
                    ))),
                });
                let _ = job.reply.send(result);
                // The live view after the answer: a viewer does not hold the robot up.
                if let (Some(live), Some(view)) = (&self.inner.config.live, extras.view.take()) {
                    live.publish(&job.frame, view);
                }
                if let (Some(console), Some(picture)) =
                    (&self.inner.config.console, extras.picture.take())
                {
                    console.publish(&session.id, picture);
                }
                if let (Some(recorder), Some(outcome)) = (&self.inner.config.recorder, outcome) {
                    let turn = Turn {
                        frame: job.frame,
                        received_ns: job.received_ns,
                        outcome,
                        start: extras.start,
                    };
                    if !recorder.record(turn) {
                        self.inner.metrics.turn_not_recorded();
                        session.record_state.store(true, Ordering::SeqCst);
                    }
                }
            }
            // One frame per turn: a session whose next frame arrived meanwhile goes to the
            // back of the queue, behind every robot that waited. (Running it again at once
            // starved the others: a robot streaming faster than its pipeline runs always
            // has a frame waiting, and at 4 robots × 10 Hz on 2 workers two robots got
            // 105 answers in 20 s and two got 1.)
            let mut w = lock(&session.waiting);
            if w.job.is_some() {
                drop(w);
                if let Some(tx) = lock(&self.inner.ready).clone() {
                    let _ = tx.try_send(session);
                }
            } else {
                w.queued = false;
            }
        }
    }

    /// Runs one frame: on a thread of its own (`alone`, a one-thread pool) while another
    /// worker is running a frame too, else spread over rayon's global pool. N workers
    /// each spreading their stereo strips over the global pool kept 2N threads runnable
    /// on N cores; under load each frame now keeps to one core, and a robot alone still
    /// gets them all.
    fn run_turn(
        &self,
        alone: Option<&rayon::ThreadPool>,
        session: &Session,
        frame: &FrameRequest,
        extras: &mut TurnExtras,
    ) -> Result<FrameAnswer, FrameError> {
        let others = self.inner.busy.fetch_add(1, Ordering::SeqCst);
        let result = match alone {
            Some(pool) if others > 0 => {
                self.inner.metrics.frame_alone();
                pool.install(|| self.run_contained(session, frame, extras))
            }
            _ => self.run_contained(session, frame, extras),
        };
        self.inner.busy.fetch_sub(1, Ordering::SeqCst);
        result
    }

    /// [`Self::run_frame`], a panic caught: that frame is answered with an internal error,
    /// the worker goes on, and the session's pipeline (which may be left half-way through
    /// a frame) is rebuilt from the camera of its next frame.
    fn run_contained(
        &self,
        session: &Session,
        frame: &FrameRequest,
        extras: &mut TurnExtras,
    ) -> Result<FrameAnswer, FrameError> {
        let run = std::panic::AssertUnwindSafe(|| self.run_frame(session, frame, extras));
        std::panic::catch_unwind(run).unwrap_or_else(|panic| {
            let message = panic
                .downcast_ref::<&str>()
                .map(|s| (*s).to_owned())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "no message".to_owned());
            let mut work = lock(&session.work);
            work.pipeline = None;
            work.camera = None;
            session.record_state.store(true, Ordering::SeqCst);
            Err(FrameError::Panicked { message })
        })
    }

    fn run_frame(
        &self,
        session: &Session,
        frame: &FrameRequest,
        extras: &mut TurnExtras,
    ) -> Result<FrameAnswer, FrameError> {
        #[cfg(test)]
        if tests::panics_on(&frame.robot_id) {
            panic!("fault injected for {}", frame.robot_id);
        }
        let limit = self.inner.config.max_image_pixels;
        let decode_start = Instant::now();
        let (left, right) = frame.images.decode()?;
        let decode_ms = decode_start.elapsed().as_secs_f64() * 1e3;
        for (what, img) in [("left", &left), ("right", &right)] {
            let px = u64::from(img.width()) * u64::from(img.height());
            if px > limit {
                return Err(FrameError::ImageTooLarge {
                    which: what,
                    pixels: px,
                    limit,
                });
            }
        }
        if (left.width(), left.height()) != (right.width(), right.height()) {
            return Err(FrameError::PairSizes {
                left: [left.width(), left.height()],
                right: [right.width(), right.height()],
            });
        }
        let (goal, odom) = (frame.goal, frame.odom);
        let mut work = lock(&session.work);
        if let Some(cam) = frame.camera.as_ref()
            && !work.restore_checked
        {
            work.restore_checked = true;
            drop(work);
            self.restore_for_camera(session, cam);
            work = lock(&session.work);
        }
        if let Some(cam) = frame.camera.as_ref()
            && work.camera.as_ref() != Some(cam)
        {
            let pipeline =
                Pipeline::new(cam, &self.inner.config.pipeline).map_err(FrameError::Setup)?;
            work.pipeline = Some(pipeline);
            work.camera = Some(cam.clone());
        }
        if let Some(recorder) = &self.inner.config.recorder
            && (session.record_state.swap(false, Ordering::SeqCst)
                || recorder.wants_state(&session.id))
        {
            extras.start = Some(match snapshot_of(session, &work) {
                Some(state) => Start::From(Box::new(state)),
                None => Start::Fresh,
            });
        }
        let Work {
            camera, pipeline, ..
        } = &mut *work;
        let (Some(camera), Some(pipeline)) = (camera.as_ref(), pipeline.as_mut()) else {
            return Err(FrameError::NoCamera);
        };
        check_size(&left, camera)?;
        if frame.forget_blind_zone
            && let Some(pose) = odom
        {
            let forgotten = pipeline.forget_blind_zone(pose);
            tracing::info!(robot = %session.id, forgotten, "forgot the obstacles remembered in the camera's blind zone, as the robot asked");
        }
        let out = pipeline
            .process_at(&left, &right, goal, odom)
            .map_err(FrameError::Pipeline)?;
        let mut report = out.values();
        report.timing_ms.decode_ms = decode_ms;
        // The colour scale's top of both views, pixels.
        let range = self
            .inner
            .config
            .pipeline
            .max_disparity
            .unwrap_or_else(|| camera.disparity_range());
        if let Some(live) = &self.inner.config.live
            && live.due(&session.id)
        {
            extras.view = Some(crate::foxglove_live::PendingView {
                left: left.clone(),
                disparity: out.disparity.clone(),
                max_disparity: range,
                report: report.clone(),
            });
        }
        if let Some(console) = &self.inner.config.console
            && console.due(&session.id)
        {
            let step = crate::console::picture_step(left.width());
            let panels = crate::console::PANELS;
            match crate::picture::FrameCopy::of(&left, &out, step, panels) {
                Ok(copy) => {
                    extras.picture = Some(crate::console::PendingPicture {
                        copy,
                        max_disparity: range,
                        goal,
                        sequence: frame.sequence,
                        notice: crate::console::notice(&session.id, frame.sequence, &report),
                    });
                }
                Err(e) => {
                    tracing::warn!(robot = %session.id, error = %e, "console picture not copied")
                }
            }
        }
        let nominal = camera.mount.is_some();
        drop(work);
        self.inner.metrics.frame_processed(&report.timing_ms);
        let mut st = lock(&session.stats);
        st.frames += 1;
        let now = Instant::now();
        if let Some(prev) = st.last_frame {
            let dt = (now - prev).as_secs_f64().max(1e-6);
            st.rate_hz = if st.rate_hz == 0.0 {
                1.0 / dt
            } else {
                0.8 * st.rate_hz + 0.2 / dt
            };
        }
        st.last_frame = Some(now);
        st.last_sequence = Some(frame.sequence);
        st.nominal = nominal;
        let c = &report.calibration;
        log_calibration(&session.id, st.current.as_ref(), &report);
        st.estimated |= c.accepted;
        st.current = Some(c.clone());
        st.history.push_back(CalibrationEvent {
            time_ns: now_ns(),
            calibration: c.clone(),
        });
        while st.history.len() > HISTORY_LEN {
            st.history.pop_front();
        }
        Ok(FrameAnswer {
            robot_id: session.id.clone(),
            sequence: frame.sequence,
            capture_time_ns: frame.capture_time_ns,
            dropped_frames: st.dropped,
            replica_id: self.inner.config.replica_id.clone(),
            report,
        })
    }

    /// Every session's report.
    pub fn sessions(&self) -> Vec<SessionInfo> {
        let list: Vec<Arc<Session>> = lock(&self.inner.sessions).values().cloned().collect();
        let mut out: Vec<SessionInfo> = list.iter().map(|s| info(s)).collect();
        out.sort_by(|a, b| a.robot_id.cmp(&b.robot_id));
        out
    }

    /// Every session as the metrics report it.
    pub fn robot_samples(&self) -> Vec<RobotSample> {
        self.sessions()
            .into_iter()
            .map(|s| RobotSample {
                mount: s.current.as_ref().and_then(|c| {
                    Some([
                        c.pitch_deg?.to_radians(),
                        c.height_m?,
                        c.roll_deg?.to_radians(),
                    ])
                }),
                robot_id: s.robot_id,
                frames: s.frames,
                dropped: s.dropped,
                errors: s.errors,
                rate_hz: s.rate_hz,
                last_frame_age_s: s.last_frame_age_s,
            })
            .collect()
    }

    /// One session's report, `None` for an unknown robot.
    pub fn session(&self, robot_id: &str) -> Option<SessionInfo> {
        let s = lock(&self.inner.sessions).get(robot_id).cloned()?;
        Some(info(&s))
    }

    /// Forgets a session's calibration estimates; `None` for an unknown robot.
    pub fn reset_calibration(&self, robot_id: &str) -> Option<SessionInfo> {
        let s = lock(&self.inner.sessions).get(robot_id).cloned()?;
        if let Some(p) = lock(&s.work).pipeline.as_mut() {
            p.calibrator().reset();
        }
        s.record_state.store(true, Ordering::SeqCst);
        {
            let mut st = lock(&s.stats);
            st.estimated = false;
            st.current = None;
            st.history.push_back(CalibrationEvent {
                time_ns: now_ns(),
                calibration: CalibrationReport {
                    reason: Some("reset".into()),
                    ..Default::default()
                },
            });
        }
        self.request_save(&s);
        Some(info(&s))
    }
}

/// Logs what an operator needs of a frame's calibration: accepted after none or a rejection,
/// rejected after an accepted one (each cause once, not every frame), and the mount replaced.
fn log_calibration(robot: &str, previous: Option<&CalibrationReport>, report: &FrameReport) {
    let c = &report.calibration;
    let was_accepted = previous.is_some_and(|p| p.accepted);
    let fmt = |v: Option<f64>| v.map_or("-".to_owned(), |v| format!("{v:.2}"));
    if c.accepted && !was_accepted {
        tracing::info!(
            robot,
            pitch_deg = fmt(c.pitch_deg),
            height_m = fmt(c.height_m),
            roll_deg = fmt(c.roll_deg),
            "calibration accepted"
        );
    } else if !c.accepted && was_accepted {
        tracing::info!(
            robot,
            reason = c.reason.as_deref().unwrap_or("-"),
            "calibration rejected"
        );
    }
    for w in &report.warnings {
        if w.kind == "calibration_replaced" || w.kind == "nominal_mount_disagrees" {
            tracing::info!(robot, kind = %w.kind, "{}", w.message);
        }
    }
}

fn check_size(img: &GrayImage, camera: &CameraModel) -> Result<(), FrameError> {
    if (img.width(), img.height()) != (camera.width, camera.height) {
        return Err(FrameError::CameraSize {
            image: [img.width(), img.height()],
            camera: [camera.width, camera.height],
        });
    }
    Ok(())
}

fn info(s: &Session) -> SessionInfo {
    let st = lock(&s.stats);
    SessionInfo {
        robot_id: s.id.clone(),
        frames: st.frames,
        errors: st.errors,
        dropped: st.dropped,
        last_sequence: st.last_sequence,
        last_frame_age_s: st.last_frame.map(|t| t.elapsed().as_secs_f64()),
        rate_hz: st.rate_hz,
        current: st.current.clone(),
        source: if st.estimated {
            "estimated"
        } else if st.nominal {
            "nominal"
        } else {
            "none"
        },
        history: st.history.iter().cloned().collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    type TestResult = Result<(), Box<dyn std::error::Error>>;

    fn config(max_sessions: usize, session_idle: Duration) -> EngineConfig {
        EngineConfig {
            workers: 1,
            max_sessions,
            session_idle,
            max_image_pixels: 1 << 22,
            pipeline: PipelineConfig::default(),
            state_dir: None,
            replica_id: String::new(),
            publish_state: None,
            recorder: None,
            live: None,
            console: None,
        }
    }

    fn engine(max_sessions: usize, session_idle: Duration) -> Engine {
        Engine::start(config(max_sessions, session_idle)).0
    }

    fn engine_saving_in(dir: &std::path::Path) -> Result<Engine, Box<dyn std::error::Error>> {
        Ok(Engine::start(EngineConfig {
            state_dir: Some(StateDir::open(dir)?),
            ..config(4, Duration::from_secs(3600))
        })
        .0)
    }

    fn saved_pipeline_state(
        engine: &Engine,
        robot: &str,
    ) -> Option<stereonav_pipeline::state::PipelineState> {
        let s = lock(&engine.inner.sessions).get(robot).cloned()?;
        let work = lock(&s.work);
        work.pipeline.as_ref().map(Pipeline::state)
    }

    #[test]
    fn the_next_engine_takes_up_the_saved_state_and_skips_bad_files() -> TestResult {
        let dir = std::env::temp_dir().join(format!("stereonav-state-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let first = engine_saving_in(&dir)?;
        let mut frame = testing::frame("scout-1", 1)?;
        frame.odom = Some(stereonav_pipeline::geometry::Pose2 {
            x: 0.5,
            y: -0.25,
            theta: 0.3,
        });
        first.submit(frame).blocking_recv()??;
        let saved = saved_pipeline_state(&first, "scout-1").ok_or("no pipeline")?;
        let memory = saved.memory.as_ref().ok_or("no memory")?;
        assert!(
            memory.evidence_runs.iter().any(|&(v, _)| v > 0),
            "the wall ahead should be in the memory"
        );
        first.shutdown();
        first.save_all();
        // Beside it: not JSON, another format, another robot's state under this name.
        std::fs::write(dir.join("robot-junk.json"), "not json {")?;
        std::fs::write(
            dir.join("robot-other.json"),
            r#"{"format": "something-else", "version": 1}"#,
        )?;
        let text = std::fs::read_to_string(dir.join("robot-scout-1.json"))?;
        std::fs::write(dir.join("robot-scout-2.json"), &text)?;
        std::fs::write(dir.join("notes.txt"), "not a state file")?;
        let second = engine_saving_in(&dir)?;
        assert_eq!(robots(&second), ["scout-1"]);
        assert_eq!(saved_pipeline_state(&second, "scout-1"), Some(saved));
        let (a, b) = (
            first.session("scout-1").ok_or("gone")?,
            second.session("scout-1").ok_or("not restored")?,
        );
        assert_eq!((a.source, a.current), (b.source, b.current));
        assert_eq!(a.history.len(), b.history.len());
        // The robot's next frame, with the same camera, goes on from the restored state.
        second
            .submit(testing::frame("scout-1", 2)?)
            .blocking_recv()??;
        let after = saved_pipeline_state(&second, "scout-1").ok_or("no pipeline")?;
        assert!(
            after
                .memory
                .is_some_and(|m| m.evidence_runs.iter().any(|&(v, _)| v > 0))
        );
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }

    #[test]
    fn a_released_robot_is_taken_up_by_another_engine_with_its_memory() -> TestResult {
        let (published, received) = mpsc::channel();
        let published = Mutex::new(published);
        let first = Engine::start(EngineConfig {
            replica_id: "replica-a".into(),
            publish_state: Some(Arc::new(move |state| {
                let _ = lock(&published).send(state);
            })),
            ..config(4, Duration::from_secs(3600))
        })
        .0;
        let mut frame = testing::frame("scout-1", 1)?;
        frame.odom = Some(stereonav_pipeline::geometry::Pose2 {
            x: 0.5,
            y: -0.25,
            theta: 0.3,
        });
        let answer = first.submit(frame).blocking_recv()??;
        assert_eq!(answer.replica_id, "replica-a");
        // The first frame's state goes to the fleet's publisher.
        let published = received.recv_timeout(Duration::from_secs(10))?;
        assert_eq!(published.robot_id, "scout-1");
        let before = saved_pipeline_state(&first, "scout-1").ok_or("no pipeline")?;
        let state = first.release("scout-1").ok_or("nothing released")?;
        assert!(first.session("scout-1").is_none(), "the session stayed");
        assert_eq!(first.release("scout-1").map(|s| s.robot_id), None);
        let second = Engine::start(EngineConfig {
            replica_id: "replica-b".into(),
            ..config(4, Duration::from_secs(3600))
        })
        .0;
        assert!(second.adopt(state));
        assert_eq!(saved_pipeline_state(&second, "scout-1"), Some(before));
        let memory = second
            .state_of("scout-1")
            .and_then(|s| s.pipeline.memory)
            .ok_or("no memory taken up")?;
        assert!(memory.evidence_runs.iter().any(|&(v, _)| v > 0));
        let next = second
            .submit(testing::frame("scout-1", 2)?)
            .blocking_recv()??;
        assert_eq!(next.replica_id, "replica-b");
        Ok(())
    }

    fn run(engine: &Engine, robot: &str) -> Result<FrameAnswer, Box<dyn std::error::Error>> {
        Ok(engine.submit(testing::frame(robot, 1)?).blocking_recv()??)
    }

    fn robots(engine: &Engine) -> Vec<String> {
        engine.sessions().into_iter().map(|s| s.robot_id).collect()
    }

    /// The fault injected into `run_frame`: frames of robots with this prefix panic.
    const PANIC_PREFIX: &str = "panic-";

    pub(super) fn panics_on(robot_id: &str) -> bool {
        robot_id.starts_with(PANIC_PREFIX)
    }

    #[test]
    fn a_panic_answers_its_frame_with_an_error_and_the_worker_goes_on() -> TestResult {
        // One worker: had the panic killed it, nothing after would be processed.
        let e = engine(4, Duration::from_secs(3600));
        let robot = format!("{PANIC_PREFIX}a");
        match run(&e, &robot) {
            Err(err) => assert!(
                err.to_string().contains("fault injected for panic-a"),
                "{err}"
            ),
            Ok(r) => return Err(format!("the faulty frame got a result: {r:?}").into()),
        }
        // The same robot's session is not stuck: its next frame is taken (and fails the
        // same way), and another robot is served by the same worker.
        assert!(run(&e, &robot).is_err());
        assert_eq!(run(&e, "b")?.robot_id, "b");
        let info = e.session(&robot).ok_or("the session is gone")?;
        assert_eq!(info.errors, 2);
        Ok(())
    }

    /// Robots that always have a frame waiting take turns: one worker, two robots whose
    /// frames come faster than they are processed, and each gets about half the answers.
    #[test]
    fn robots_that_always_have_a_frame_waiting_take_turns() -> TestResult {
        let e = engine(4, Duration::from_secs(3600));
        let mut pending = Vec::new();
        let until = Instant::now() + Duration::from_secs(2);
        let mut seq = 0;
        while Instant::now() < until {
            seq += 1;
            for robot in ["a", "b"] {
                pending.push((robot, e.submit(testing::frame(robot, seq)?)));
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        let mut answered = HashMap::new();
        for (robot, rx) in pending {
            if let Ok(Ok(_)) = rx.blocking_recv() {
                *answered.entry(robot).or_insert(0u32) += 1;
            }
        }
        let (a, b) = (
            answered.get("a").copied().unwrap_or(0),
            answered.get("b").copied().unwrap_or(0),
        );
        assert!(a + b >= 10, "too few answers to tell: {a} and {b}");
        assert!(
            a.min(b) * 3 >= a.max(b),
            "one robot starves the other: {a} and {b} answers"
        );
        Ok(())
    }

    /// Issue 16, 6: while another worker is running a frame, a frame keeps to its worker's
    /// own thread; a robot alone is spread over rayon's pool.
    #[test]
    fn frames_keep_to_one_core_while_another_worker_is_busy() -> TestResult {
        let e = Engine::start(EngineConfig {
            workers: 2,
            ..config(4, Duration::from_secs(3600))
        })
        .0;
        for _ in 0..4 {
            run(&e, "a")?;
        }
        assert_eq!(
            e.metrics().frames_alone(),
            0,
            "one robot, one frame at a time"
        );
        for seq in 1..=8 {
            let both = [
                e.submit(testing::frame("a", seq)?),
                e.submit(testing::frame("b", seq)?),
            ];
            for rx in both {
                rx.blocking_recv()??;
            }
        }
        assert!(
            e.metrics().frames_alone() > 0,
            "two robots at once on two workers: no frame ran alone"
        );
        Ok(())
    }

    /// PNG decoding is timed as its own stage, outside the pipeline's total.
    #[test]
    fn png_decoding_is_its_own_stage() -> TestResult {
        use stereonav_pipeline::image::{PngPixels, encode_png};
        let e = engine(4, Duration::from_secs(3600));
        let mut frame = testing::frame("a", 1)?;
        let (camera, left, right) = testing::textured_pair();
        let png = |px: &[u8]| encode_png(camera.width, camera.height, PngPixels::Gray8(px));
        frame.images = stereonav_proto::EncodedPair::png(png(&left)?, png(&right)?);
        let timing = e.submit(frame).blocking_recv()??.report.timing_ms;
        assert!(timing.decode_ms > 0.0, "{timing:?}");
        let raw = e
            .submit(testing::frame("a", 2)?)
            .blocking_recv()??
            .report
            .timing_ms;
        assert!(
            raw.decode_ms < timing.decode_ms,
            "raw {raw:?} vs PNG {timing:?}"
        );
        Ok(())
    }

    #[test]
    fn a_full_table_refuses_a_new_robot_while_every_session_is_recent() -> TestResult {
        let e = engine(2, Duration::from_secs(3600));
        run(&e, "a")?;
        run(&e, "b")?;
        match run(&e, "c") {
            Err(err) => assert!(
                err.to_string().contains("too many robot sessions (2)"),
                "{err}"
            ),
            Ok(r) => return Err(format!("a third robot was served: {r:?}").into()),
        }
        assert_eq!(robots(&e), ["a", "b"]);
        // The known robots keep being served.
        assert_eq!(run(&e, "a")?.robot_id, "a");
        assert_eq!(e.metrics().evicted(), 0);
        Ok(())
    }

    #[test]
    fn a_new_robot_takes_the_place_of_the_session_idle_longest() -> TestResult {
        let e = engine(2, Duration::ZERO);
        run(&e, "a")?;
        run(&e, "b")?;
        assert_eq!(run(&e, "c")?.robot_id, "c");
        assert_eq!(robots(&e), ["b", "c"]);
        // "a" comes back: "b" has been idle longest now.
        assert_eq!(run(&e, "a")?.robot_id, "a");
        assert_eq!(robots(&e), ["a", "c"]);
        assert_eq!(e.metrics().evicted(), 2);
        assert!(
            e.metrics()
                .render(&e.robot_samples())
                .contains("stereonav_sessions_evicted_total 2")
        );
        Ok(())
    }
}

/// Frames for the crate's unit tests.
#[cfg(test)]
pub(crate) mod testing {
    use stereonav_pipeline::camera::{CameraModel, Mount};
    use stereonav_pipeline::image::GrayImage;
    use stereonav_proto::{EncodedPair, FrameRequest};

    /// A small rectified pair of random texture at a constant 8 px disparity (a wall
    /// ahead): any frame serves for the session table and the REST routes.
    pub(crate) fn textured_pair() -> (CameraModel, Vec<u8>, Vec<u8>) {
        let (w, h, shift) = (160usize, 120usize, 8usize);
        let mut state = 0x2545_f491_u32;
        let mut noise = || {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            (state >> 24) as u8
        };
        let left: Vec<u8> = (0..w * h).map(|_| noise()).collect();
        let right: Vec<u8> = (0..w * h)
            .map(|i| left[(i / w) * w + ((i % w) + shift).min(w - 1)])
            .collect();
        let camera = CameraModel {
            width: w as u32,
            height: h as u32,
            fx: 120.0,
            fy: 120.0,
            cx: 79.5,
            cy: 59.5,
            baseline_m: 0.075,
            doffs_px: 0.0,
            max_disparity: Some(32),
            mount: Some(Mount::from_degrees(20.0, 0.45, 0.0)),
        };
        (camera, left, right)
    }

    /// Frame `sequence` of `robot`, as the service takes it off the wire.
    pub(crate) fn frame(
        robot: &str,
        sequence: u64,
    ) -> Result<FrameRequest, Box<dyn std::error::Error>> {
        let (camera, left, right) = textured_pair();
        let image = |px: &[u8]| GrayImage::from_u8(camera.width, camera.height, px);
        Ok(FrameRequest {
            robot_id: robot.into(),
            sequence,
            capture_time_ns: 0,
            images: EncodedPair::mono8(&image(&left)?, &image(&right)?),
            camera: Some(camera),
            goal: None,
            odom: None,
            forget_blind_zone: false,
        })
    }
}
