//! The fleet (issue 17): replicas of the service behind Zenoh routers, each robot owned
//! by exactly one replica, handed over with its state when the membership changes.
//!
//! - **Membership** is Zenoh's liveliness: each replica declares the token
//!   `<prefix>/@replica/<replica-id>`, each streaming robot `<prefix>/@robot/<robot-id>`
//!   (declared by a Zenoh agent itself, or by the replica whose gRPC ingress the robot
//!   streams to). Every replica subscribes to both with history, so all of them see the
//!   same sets once Zenoh has propagated a change (a crashed replica's token goes when its
//!   router's link lease runs out: `lease_ms`).
//! - **Ownership** is rendezvous (highest-random-weight) hashing: the owner of robot `b` is
//!   the replica `r` with the largest [`weight`]`(r, b)`, the first 8 bytes (big-endian) of
//!   SHA-256(`r` ‖ 0x00 ‖ `b`), ties broken by the larger replica id. Every replica
//!   computes it from the same membership without talking; when a replica joins or goes,
//!   only the robots whose owner is the joining or leaving replica move.
//! - A replica **subscribes only to the frames of the robots it owns** (one subscriber per
//!   robot on `<prefix>/<robot>/frames`).
//! - **State**: the owner publishes each robot's state (what `--state-dir` keeps) as a
//!   `RobotStateSnapshot` on `<prefix>/<robot>/state` whenever it is saved (at most every
//!   [`crate::sessions::SAVE_INTERVAL`] while frames come). Every replica keeps the newest
//!   snapshot of every robot and answers queries on `<prefix>/*/state` from it (a zenohd
//!   storage on the same keys does the same, see `deploy/zenoh/`). A replica taking a robot
//!   over queries its state, takes the newest reply up, and only then subscribes to its
//!   frames. A replica that stops (SIGTERM) publishes its robots' final state before its
//!   token goes.

use crate::lock;
use crate::sessions::{Engine, StatePublisher};
use crate::state_dir::RobotState;
use prost::Message;
use serde::{Deserialize, Serialize};
use sha2::Digest;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use stereonav_common::zenoh_link::{RobotKeys, ZenohLinkError, replica_token, robot_of};
use stereonav_proto::pb;

/// States waiting to be published: the engine's saver hands them over without waiting;
/// when the queue is full a state is skipped (the next save carries a newer one).
const STATE_QUEUE: usize = 64;
/// Membership changes buffered (a fleet's robots all announcing themselves at once).
const MEMBERSHIP_BUFFER: usize = 1024;
/// How long a stopping replica answers state queries after its token went: the new
/// owners' queries come within milliseconds.
const HANDOVER_ANSWERS: Duration = Duration::from_millis(300);
/// How often a replica publishes its load.
const LOAD_INTERVAL: Duration = Duration::from_secs(1);

/// The newest snapshot of every robot known: robot id → (its `saved_unix_ns`, the
/// encoded `RobotStateSnapshot`).
type StateCache = HashMap<String, (i64, Vec<u8>)>;

/// `[fleet]` of the service configuration.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FleetConfig {
    /// This replica's id (`--replica-id`); `None`: the service is not part of a fleet.
    pub replica_id: Option<String>,
    /// How long a replica taking a robot over waits for the replies to its state query,
    /// milliseconds.
    pub state_query_timeout_ms: u64,
}

impl Default for FleetConfig {
    fn default() -> Self {
        Self {
            replica_id: None,
            state_query_timeout_ms: 1000,
        }
    }
}

/// The rendezvous weight of `replica` for `robot`: the first 8 bytes, big-endian, of
/// SHA-256 over the replica id's bytes, one zero byte and the robot id's bytes.
pub fn weight(replica: &str, robot: &str) -> u64 {
    let mut h = sha2::Sha256::new();
    h.update(replica.as_bytes());
    h.update([0u8]);
    h.update(robot.as_bytes());
    let digest = h.finalize();
    let mut first = [0u8; 8];
    first.copy_from_slice(&digest[..8]);
    u64::from_be_bytes(first)
}

/// The replica owning `robot` among `replicas`: the highest [`weight`], ties to the larger
/// id; `None` without replicas.
pub fn owner_of<'a>(robot: &str, replicas: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    replicas.into_iter().max_by_key(|r| (weight(r, robot), *r))
}

/// A replica's load, as it publishes it every second.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ReplicaLoad {
    /// Robot sessions it holds.
    pub sessions: usize,
    /// Robots it owns by the hashing.
    pub owned: usize,
    /// Frames it processed since it started.
    pub frames: u64,
    /// Frames a second over its sessions (each session's moving average, summed).
    pub rate_hz: f64,
    pub workers: usize,
}

/// What a replica knows of the fleet.
#[derive(Debug, Clone, Default)]
pub struct Membership {
    /// Live replicas and the load each last published.
    pub replicas: BTreeMap<String, Option<ReplicaLoad>>,
    /// Robots with a live token.
    pub robots: BTreeSet<String>,
}

impl Membership {
    /// The owner of `robot` in this membership.
    pub fn owner(&self, robot: &str) -> Option<&str> {
        owner_of(robot, self.replicas.keys().map(String::as_str))
    }
}

/// A shared, read-only view of the membership (for REST).
#[derive(Debug, Clone)]
pub struct FleetView {
    pub replica_id: String,
    membership: Arc<Mutex<Membership>>,
}

impl FleetHandle {
    /// The fleet, when `robot` is owned by another replica (`None`: this one answers).
    pub fn elsewhere<'a>(fleet: Option<&'a Self>, robot: &str) -> Option<&'a Self> {
        fleet.filter(|f| !f.view.owns(robot))
    }
}

impl FleetView {
    pub fn membership(&self) -> Membership {
        lock(&self.membership).clone()
    }

    /// Whether this replica owns `robot` in the membership it sees now.
    pub fn owns(&self, robot: &str) -> bool {
        lock(&self.membership).owner(robot) == Some(self.replica_id.as_str())
    }
}

/// The engine's side of state publication: a [`StatePublisher`] for the engine's
/// configuration, and the queue the fleet reads.
pub fn state_queue() -> (StatePublisher, tokio::sync::mpsc::Receiver<RobotState>) {
    let (tx, rx) = tokio::sync::mpsc::channel(STATE_QUEUE);
    let publish: StatePublisher = Arc::new(move |state| {
        if tx.try_send(state).is_err() {
            tracing::debug!("robot state not published: the queue is full");
        }
    });
    (publish, rx)
}

/// The fleet's view and its Zenoh declarations.
pub struct Fleet {
    view: FleetView,
    config: FleetConfig,
    prefix: String,
    engine: Engine,
    session: zenoh::Session,
    /// Where the owned robots' frame subscribers put their samples.
    frames: tokio::sync::mpsc::Sender<zenoh::sample::Sample>,
    states: tokio::sync::mpsc::Receiver<RobotState>,
    /// The newest snapshot of every robot (encoded `RobotStateSnapshot`), by robot.
    cache: Arc<Mutex<StateCache>>,
    /// The owned robots' frame subscribers.
    owned: HashMap<String, zenoh::pubsub::Subscriber<()>>,
}

impl std::fmt::Debug for Fleet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Fleet")
            .field("replica_id", &self.view.replica_id)
            .field("owned", &self.owned.len())
            .finish_non_exhaustive()
    }
}

impl Fleet {
    pub fn new(
        replica_id: &str,
        config: FleetConfig,
        prefix: &str,
        engine: Engine,
        session: zenoh::Session,
        frames: tokio::sync::mpsc::Sender<zenoh::sample::Sample>,
        states: tokio::sync::mpsc::Receiver<RobotState>,
    ) -> Self {
        let mut membership = Membership::default();
        membership.replicas.insert(replica_id.to_owned(), None);
        Self {
            view: FleetView {
                replica_id: replica_id.to_owned(),
                membership: Arc::new(Mutex::new(membership)),
            },
            config,
            prefix: prefix.to_owned(),
            engine,
            session,
            frames,
            states,
            cache: Arc::default(),
            owned: HashMap::new(),
        }
    }

    pub fn view(&self) -> FleetView {
        self.view.clone()
    }

    /// Joins the fleet and keeps the robots it owns until `stop` turns true; then hands
    /// them over (final states published) and leaves.
    pub async fn run(
        mut self,
        mut stop: tokio::sync::watch::Receiver<bool>,
    ) -> Result<(), ZenohLinkError> {
        let p = self.prefix.clone();
        let me = self.view.replica_id.clone();
        let token = self
            .session
            .liveliness()
            .declare_token(replica_token(&p, &me))
            .await
            .map_err(|e| zenoh_error("replica token", e))?;
        let replicas = self
            .membership_subscriber(&format!("{p}/@replica/*"))
            .await?;
        let robots = self.membership_subscriber(&format!("{p}/@robot/*")).await?;
        let cache = self.cache.clone();
        let _state_sub = self
            .session
            .declare_subscriber(format!("{p}/*/state"))
            .callback(move |sample| keep_newest(&cache, &sample))
            .await
            .map_err(|e| zenoh_error("state subscriber", e))?;
        let state_queries = self
            .session
            .declare_queryable(format!("{p}/*/state"))
            .with(zenoh::handlers::FifoChannel::new(64))
            .await
            .map_err(|e| zenoh_error("state queryable", e))?;
        // Answered on a task of its own: a replica waiting for its own takeover's query
        // answers the others' meanwhile.
        let answers = tokio::spawn(self.state_answerer().serve(state_queries));
        let view = self.view.clone();
        let loads_prefix = format!("{p}/@fleet/load/");
        let _loads = self
            .session
            .declare_subscriber(format!("{p}/@fleet/load/*"))
            .callback(move |sample| {
                let key = sample.key_expr().as_str();
                let Some(id) = key.strip_prefix(&loads_prefix) else {
                    return;
                };
                let Ok(load) = serde_json::from_slice::<ReplicaLoad>(&sample.payload().to_bytes())
                else {
                    return;
                };
                if let Some(slot) = lock(&view.membership).replicas.get_mut(id) {
                    *slot = Some(load);
                }
            })
            .await
            .map_err(|e| zenoh_error("load subscriber", e))?;
        tracing::info!(replica = %me, "joined the fleet");
        let mut load_tick = tokio::time::interval(LOAD_INTERVAL);
        loop {
            tokio::select! {
                change = replicas.recv_async() => {
                    let Ok(change) = change else { break };
                    self.membership_changed(&change);
                    self.rebalance().await;
                }
                change = robots.recv_async() => {
                    let Ok(change) = change else { break };
                    self.membership_changed(&change);
                    self.rebalance().await;
                }
                state = self.states.recv() => {
                    let Some(state) = state else { break };
                    if self.owned.contains_key(&state.robot_id) {
                        self.publish_state(state).await;
                    }
                }
                _ = load_tick.tick() => self.publish_load().await,
                changed = stop.changed() => {
                    if changed.is_err() || *stop.borrow() {
                        break;
                    }
                }
            }
        }
        self.leave().await;
        // The token goes: the new owners query the states just published; this replica
        // answers them a little longer.
        drop(token);
        tokio::time::sleep(HANDOVER_ANSWERS).await;
        answers.abort();
        tracing::info!(replica = %me, "left the fleet");
        Ok(())
    }

    /// A liveliness subscriber with history: the tokens alive now, then every change.
    async fn membership_subscriber(
        &self,
        key: &str,
    ) -> Result<
        zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
        ZenohLinkError,
    > {
        self.session
            .liveliness()
            .declare_subscriber(key)
            .history(true)
            .with(zenoh::handlers::FifoChannel::new(MEMBERSHIP_BUFFER))
            .await
            .map_err(|e| zenoh_error("membership subscriber", e))
    }

    /// A token came or went.
    fn membership_changed(&self, sample: &zenoh::sample::Sample) {
        let key = sample.key_expr().as_str();
        let Some(rest) = key
            .strip_prefix(&self.prefix)
            .and_then(|r| r.strip_prefix('/'))
        else {
            return;
        };
        let Some((kind, id)) = rest.split_once('/') else {
            return;
        };
        let alive = sample.kind() == zenoh::sample::SampleKind::Put;
        let mut m = lock(&self.view.membership);
        match (kind, alive) {
            ("@replica", true) => {
                m.replicas.entry(id.to_owned()).or_insert(None);
            }
            ("@replica", false) if id != self.view.replica_id => {
                m.replicas.remove(id);
            }
            ("@robot", true) => {
                m.robots.insert(id.to_owned());
            }
            ("@robot", false) => {
                m.robots.remove(id);
            }
            _ => return,
        }
        tracing::info!(%kind, %id, alive, replicas = m.replicas.len(), robots = m.robots.len(), "fleet membership changed");
    }

    /// Takes the robots this replica now owns (their state first), gives away the others.
    async fn rebalance(&mut self) {
        let (mine, theirs): (Vec<String>, Vec<String>) = {
            let m = lock(&self.view.membership);
            let me = self.view.replica_id.as_str();
            let mine = m
                .robots
                .iter()
                .filter(|r| m.owner(r) == Some(me) && !self.owned.contains_key(*r))
                .cloned()
                .collect();
            let theirs = self
                .owned
                .keys()
                .filter(|r| m.robots.contains(*r) && m.owner(r) != Some(me))
                .cloned()
                .collect();
            (mine, theirs)
        };
        for robot in theirs {
            self.owned.remove(&robot);
            self.hand_over(robot, Engine::release).await;
        }
        for robot in mine {
            self.take_over(&robot).await;
        }
    }

    /// Takes `robot` over: its newest state (queried), then its frames.
    async fn take_over(&mut self, robot: &str) {
        let Ok(keys) = RobotKeys::new(&self.prefix, robot) else {
            return;
        };
        let newest = self.newest_state(robot, &keys).await;
        let had = self.engine.session(robot).is_some();
        if let Some(state) = newest {
            let engine = self.engine.clone();
            let saved = state.saved_unix_ns;
            let adopted = tokio::task::spawn_blocking(move || engine.adopt(state))
                .await
                .unwrap_or(false);
            tracing::info!(%robot, adopted, saved_unix_ns = saved, "robot taken over with its state");
        } else if !had {
            tracing::info!(%robot, "robot taken over: no state known yet, it starts afresh");
        }
        let frames = self.frames.clone();
        match self
            .session
            .declare_subscriber(keys.frames())
            .callback(move |sample| {
                if frames.try_send(sample).is_err() {
                    tracing::debug!("a frame was dropped: the frame queue is full");
                }
            })
            .await
        {
            Ok(sub) => {
                self.owned.insert(robot.to_owned(), sub);
            }
            Err(e) => {
                tracing::error!(%robot, error = %e, "cannot subscribe to the frames of a robot this replica owns")
            }
        }
    }

    /// The newest state of a robot among the replies to a query and this replica's cache.
    async fn newest_state(&self, robot: &str, keys: &RobotKeys) -> Option<RobotState> {
        let timeout = Duration::from_millis(self.config.state_query_timeout_ms);
        let mut best: Option<(i64, Vec<u8>)> = None;
        match self
            .session
            .get(keys.state())
            .target(zenoh::query::QueryTarget::All)
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(timeout)
            .await
        {
            Ok(replies) => {
                while let Ok(reply) = replies.recv_async().await {
                    if let Ok(sample) = reply.result() {
                        let bytes = sample.payload().to_bytes().to_vec();
                        if let Ok(s) = pb::RobotStateSnapshot::decode(bytes.as_slice())
                            && best.as_ref().is_none_or(|(t, _)| s.saved_unix_ns > *t)
                        {
                            best = Some((s.saved_unix_ns, bytes));
                        }
                    }
                }
            }
            Err(e) => tracing::warn!(key = %keys.state(), error = %e, "state query failed"),
        }
        if let Some((t, bytes)) = lock(&self.cache).get(robot)
            && best.as_ref().is_none_or(|(b, _)| t > b)
        {
            best = Some((*t, bytes.clone()));
        }
        let (_, bytes) = best?;
        decode_state(&bytes, robot)
    }

    /// Publishes a robot's state (and keeps it in the cache).
    async fn publish_state(&self, state: RobotState) {
        let Ok(keys) = RobotKeys::new(&self.prefix, &state.robot_id) else {
            return;
        };
        let robot_id = state.robot_id.clone();
        let replica = self.view.replica_id.clone();
        let encoded = tokio::task::spawn_blocking(move || encode_state(&state, &replica)).await;
        let Ok(Some((saved, bytes))) = encoded else {
            return;
        };
        keep_if_newer(&self.cache, &robot_id, saved, &bytes);
        if let Err(e) = self
            .session
            .put(keys.state(), bytes)
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .await
        {
            tracing::warn!(key = %keys.state(), error = %e, "robot state not published");
        }
    }

    fn state_answerer(&self) -> StateAnswerer {
        StateAnswerer {
            prefix: self.prefix.clone(),
            replica_id: self.view.replica_id.clone(),
            engine: self.engine.clone(),
            cache: self.cache.clone(),
            view: self.view.clone(),
        }
    }

    /// Publishes this replica's load.
    async fn publish_load(&self) {
        let sessions = self.engine.sessions();
        let load = ReplicaLoad {
            sessions: sessions.len(),
            owned: self.owned.len(),
            frames: sessions.iter().map(|s| s.frames).sum(),
            rate_hz: sessions.iter().map(|s| s.rate_hz).sum(),
            workers: self.engine.workers(),
        };
        {
            let mut m = lock(&self.view.membership);
            if let Some(slot) = m.replicas.get_mut(&self.view.replica_id) {
                *slot = Some(load.clone());
            }
        }
        let key = format!("{}/@fleet/load/{}", self.prefix, self.view.replica_id);
        if let Ok(json) = serde_json::to_vec(&load) {
            let _ = self.session.put(key, json).await;
        }
    }

    /// Leaving: every owned robot's final state published, then the subscribers go.
    async fn leave(&mut self) {
        let robots: Vec<String> = self.owned.keys().cloned().collect();
        self.owned.clear();
        for robot in robots {
            self.hand_over(robot, Engine::state_of).await;
        }
    }

    /// Publishes the last state of a robot this replica gives up: what `take` (the
    /// session released, or only read at shutdown) returns, off the async runtime.
    async fn hand_over(&self, robot: String, take: fn(&Engine, &str) -> Option<RobotState>) {
        let engine = self.engine.clone();
        let state = tokio::task::spawn_blocking(move || take(&engine, &robot))
            .await
            .ok()
            .flatten();
        if let Some(state) = state {
            self.publish_state(state).await;
        }
    }
}

/// Answers the fleet's state queries.
struct StateAnswerer {
    prefix: String,
    replica_id: String,
    engine: Engine,
    cache: Arc<Mutex<StateCache>>,
    view: FleetView,
}

impl StateAnswerer {
    async fn serve(
        self,
        queries: zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
    ) {
        while let Ok(query) = queries.recv_async().await {
            self.answer(&query).await;
        }
    }

    /// The live state of a robot this replica owns and holds, else the newest kept; an
    /// error reply when it knows none, so that the query ends without waiting for its
    /// timeout.
    async fn answer(&self, query: &zenoh::query::Query) {
        let key = query.key_expr().as_str().to_owned();
        let Some(robot) = robot_of(&key, &self.prefix) else {
            return;
        };
        let live = if self.view.owns(&robot) {
            let engine = self.engine.clone();
            let (id, replica) = (robot.clone(), self.replica_id.clone());
            tokio::task::spawn_blocking(move || {
                engine
                    .state_of(&id)
                    .and_then(|s| encode_state(&s, &replica))
            })
            .await
            .ok()
            .flatten()
        } else {
            None
        };
        let bytes = live
            .map(|(_, b)| b)
            .or_else(|| lock(&self.cache).get(&robot).map(|(_, b)| b.clone()));
        let _ = match bytes {
            Some(bytes) => query.reply(query.key_expr().clone(), bytes).await,
            None => query.reply_err(format!("no state of {robot} known")).await,
        };
    }
}

/// A robot's state as a `RobotStateSnapshot` (the bytes on `<prefix>/<robot>/state`),
/// with its time; `None` when it cannot be encoded (logged).
pub fn encode_state(state: &RobotState, replica: &str) -> Option<(i64, Vec<u8>)> {
    let json = match serde_json::to_vec(state) {
        Ok(j) => j,
        Err(e) => {
            tracing::warn!(robot = %state.robot_id, error = %e, "robot state not encoded");
            return None;
        }
    };
    let snapshot = pb::RobotStateSnapshot {
        robot_id: state.robot_id.clone(),
        replica_id: replica.to_owned(),
        saved_unix_ns: state.saved_unix_ns,
        state_json: json,
    };
    Some((state.saved_unix_ns, snapshot.encode_to_vec()))
}

/// A `RobotStateSnapshot`'s state, when it is one of `robot`'s in this build's format
/// (anything else is logged and `None`: snapshots come from the network).
pub fn decode_state(bytes: &[u8], robot: &str) -> Option<RobotState> {
    let snapshot = pb::RobotStateSnapshot::decode(bytes).ok()?;
    match crate::state_dir::parse_state(&snapshot.state_json, robot) {
        Ok(state) => Some(state),
        Err(e) => {
            tracing::warn!(%robot, from = %snapshot.replica_id, error = %crate::error_chain(&e), "robot state snapshot ignored");
            None
        }
    }
}

/// A `RobotStateSnapshot`'s state, whichever robot it names (the fuzz target's way in).
pub fn decode_any_state(bytes: &[u8]) -> Option<RobotState> {
    let robot = pb::RobotStateSnapshot::decode(bytes).ok()?.robot_id;
    decode_state(bytes, &robot)
}

/// Keeps a published snapshot when it is newer than the one kept.
fn keep_newest(cache: &Mutex<StateCache>, sample: &zenoh::sample::Sample) {
    keep_newest_bytes(cache, sample.payload().to_bytes().to_vec());
}

/// [`keep_newest`] of an encoded `RobotStateSnapshot`.
fn keep_newest_bytes(cache: &Mutex<StateCache>, bytes: Vec<u8>) {
    let Ok(snapshot) = pb::RobotStateSnapshot::decode(bytes.as_slice()) else {
        return;
    };
    keep_if_newer(cache, &snapshot.robot_id, snapshot.saved_unix_ns, &bytes);
}

/// Keeps `bytes`, the snapshot of `robot` taken at `saved_unix_ns`, unless a newer one is
/// kept.
fn keep_if_newer(cache: &Mutex<StateCache>, robot: &str, saved_unix_ns: i64, bytes: &[u8]) {
    let mut cache = lock(cache);
    if cache.get(robot).is_none_or(|(t, _)| saved_unix_ns >= *t) {
        cache.insert(robot.to_owned(), (saved_unix_ns, bytes.to_vec()));
    }
}

fn zenoh_error(what: &str, e: impl std::fmt::Display) -> ZenohLinkError {
    ZenohLinkError::Zenoh {
        what: what.to_owned(),
        message: e.to_string(),
    }
}

/// How long a forwarding link waits for its robot's owner to subscribe before its first
/// frame goes out (the owner sees the robot's token, fetches its state, subscribes).
const OWNER_WAIT: Duration = Duration::from_secs(3);
/// How often a forwarding link looks for the owner's subscriber while it waits.
const OWNER_POLL: Duration = Duration::from_millis(20);
/// A forwarding link no stream or call used for this long is closed (its robot token goes).
const LINK_IDLE: Duration = Duration::from_secs(30);
/// Results a forwarding link buffers per listener: a slow listener skips old ones.
const RELAY_BUFFER: usize = 8;
/// How long a forwarded unary call or query waits for the owner.
pub const FORWARD_TIMEOUT: Duration = Duration::from_secs(10);

/// Why a frame or query could not be forwarded to a robot's owner.
#[derive(Debug, thiserror::Error)]
pub enum ForwardError {
    #[error(transparent)]
    Zenoh(#[from] ZenohLinkError),
    #[error("robot id {0:?} cannot be a Zenoh key chunk")]
    RobotId(String),
    #[error("no replica answered for robot {robot:?} within {timeout_ms} ms")]
    NoAnswer { robot: String, timeout_ms: u128 },
    #[error("the owner of robot {robot:?} answered: {message}")]
    Refused { robot: String, message: String },
    #[error("the owner's answer for robot {robot:?} does not decode")]
    Decode {
        robot: String,
        #[source]
        source: prost::DecodeError,
    },
}

/// What gRPC and REST need of the fleet: the membership and the way to the owners.
#[derive(Debug, Clone)]
pub struct FleetHandle {
    pub view: FleetView,
    pub ingress: Ingress,
}

/// The gRPC and REST ingress of a replica: frames of a robot that streams here go over
/// Zenoh to its owner (this replica too: Zenoh delivers to its own subscribers), and the
/// owner's results come back the same way. While a robot streams here, this replica holds
/// its token `<prefix>/@robot/<robot>`.
#[derive(Clone)]
pub struct Ingress {
    session: zenoh::Session,
    prefix: String,
    links: Arc<Mutex<Links>>,
}

impl std::fmt::Debug for Ingress {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ingress")
            .field("prefix", &self.prefix)
            .field("links", &lock(&self.links).len())
            .finish()
    }
}

/// The open forwarding links by robot, with when each was last used.
type Links = HashMap<String, (Arc<ForwardLink>, std::time::Instant)>;

/// One robot's way to its owner.
pub struct ForwardLink {
    robot: String,
    _token: zenoh::liveliness::LivelinessToken,
    frames: zenoh::pubsub::Publisher<'static>,
    results: tokio::sync::broadcast::Sender<pb::FrameResult>,
    _results: zenoh::pubsub::Subscriber<()>,
    _errors: zenoh::pubsub::Subscriber<()>,
    owner_seen: std::sync::atomic::AtomicBool,
}

impl std::fmt::Debug for ForwardLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ForwardLink")
            .field("robot", &self.robot)
            .finish_non_exhaustive()
    }
}

impl Ingress {
    pub fn new(session: zenoh::Session, prefix: &str) -> Self {
        let ingress = Self {
            session,
            prefix: prefix.to_owned(),
            links: Arc::default(),
        };
        let links = Arc::downgrade(&ingress.links);
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(LINK_IDLE / 3);
            loop {
                tick.tick().await;
                let Some(links) = links.upgrade() else { break };
                // A link in use by a stream is held by it as well as here.
                lock(&links).retain(|_, (link, used)| {
                    Arc::strong_count(link) > 1 || used.elapsed() < LINK_IDLE
                });
            }
        });
        ingress
    }

    /// The link of `robot`, opened (token declared, results subscribed) if need be.
    pub async fn link(&self, robot: &str) -> Result<Arc<ForwardLink>, ForwardError> {
        if let Some((link, used)) = lock(&self.links).get_mut(robot) {
            *used = std::time::Instant::now();
            return Ok(link.clone());
        }
        let link = Arc::new(self.open(robot).await?);
        let mut links = lock(&self.links);
        let entry = links
            .entry(robot.to_owned())
            .or_insert_with(|| (link, std::time::Instant::now()));
        Ok(entry.0.clone())
    }

    async fn open(&self, robot: &str) -> Result<ForwardLink, ForwardError> {
        stereonav_common::zenoh_link::check_chunk("robot id", robot)
            .map_err(|_| ForwardError::RobotId(robot.to_owned()))?;
        let keys = RobotKeys::new(&self.prefix, robot)?;
        let (results, _) = tokio::sync::broadcast::channel(RELAY_BUFFER);
        let relay = results.clone();
        let results_sub = self
            .session
            .declare_subscriber(keys.results())
            .callback(move |sample| {
                if let Ok(r) = pb::FrameResult::decode(sample.payload().to_bytes().as_ref()) {
                    let _ = relay.send(r);
                }
            })
            .await
            .map_err(|e| zenoh_error("results subscriber", e))?;
        let (relay, id) = (results.clone(), robot.to_owned());
        let errors_sub = self
            .session
            .declare_subscriber(keys.errors())
            .callback(move |sample| {
                let message = String::from_utf8_lossy(&sample.payload().to_bytes()).into_owned();
                let _ = relay.send(pb::FrameResult::from(&stereonav_proto::FrameRejection {
                    robot_id: id.clone(),
                    sequence: 0,
                    code: "internal".into(),
                    message,
                }));
            })
            .await
            .map_err(|e| zenoh_error("errors subscriber", e))?;
        let frames = self
            .session
            .declare_publisher(keys.frames())
            // A frame that cannot go out now is stale by the next one.
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .await
            .map_err(|e| zenoh_error("frames publisher", e))?;
        let token = self
            .session
            .liveliness()
            .declare_token(stereonav_common::zenoh_link::robot_token(
                &self.prefix,
                robot,
            ))
            .await
            .map_err(|e| zenoh_error("robot token", e))?;
        tracing::info!(%robot, "robot streams here: forwarding its frames to its owner");
        Ok(ForwardLink {
            robot: robot.to_owned(),
            _token: token,
            frames,
            results,
            _results: results_sub,
            _errors: errors_sub,
            owner_seen: std::sync::atomic::AtomicBool::new(false),
        })
    }

    /// A robot's calibration from its owner (`<prefix>/<robot>/calibration`).
    pub async fn calibration(&self, robot: &str) -> Result<pb::CalibrationState, ForwardError> {
        let keys = RobotKeys::new(&self.prefix, robot)?;
        self.ask(robot, keys.calibration()).await
    }

    /// A robot's newest console picture from its owner (`<prefix>/@fleet/view/<robot>`):
    /// its sequence and PNG bytes. Asking makes the owner draw for a while (see
    /// [`crate::console::Console::relay`]).
    pub async fn view(&self, robot: &str) -> Result<(u64, Vec<u8>), ForwardError> {
        stereonav_common::zenoh_link::check_chunk("robot id", robot)
            .map_err(|_| ForwardError::RobotId(robot.to_owned()))?;
        let bytes = self.ask_bytes(robot, view_key(&self.prefix, robot)).await?;
        crate::console::from_relay_bytes(&bytes).ok_or_else(|| ForwardError::Refused {
            robot: robot.to_owned(),
            message: "the owner's picture is malformed".to_owned(),
        })
    }

    /// Resets a robot's calibration at its owner (`<prefix>/@fleet/reset/<robot>`).
    pub async fn reset(&self, robot: &str) -> Result<pb::CalibrationState, ForwardError> {
        stereonav_common::zenoh_link::check_chunk("robot id", robot)
            .map_err(|_| ForwardError::RobotId(robot.to_owned()))?;
        self.ask(robot, reset_key(&self.prefix, robot)).await
    }

    /// The first successful reply to a query, as a `CalibrationState`.
    async fn ask(&self, robot: &str, key: String) -> Result<pb::CalibrationState, ForwardError> {
        let bytes = self.ask_bytes(robot, key).await?;
        pb::CalibrationState::decode(bytes.as_slice()).map_err(|source| ForwardError::Decode {
            robot: robot.to_owned(),
            source,
        })
    }

    /// The first successful reply to a query, its bytes.
    async fn ask_bytes(&self, robot: &str, key: String) -> Result<Vec<u8>, ForwardError> {
        let replies = self
            .session
            .get(key)
            .timeout(FORWARD_TIMEOUT)
            .await
            .map_err(|e| zenoh_error("query", e))?;
        let mut refused = None;
        while let Ok(reply) = replies.recv_async().await {
            match reply.result() {
                Ok(sample) => return Ok(sample.payload().to_bytes().into_owned()),
                Err(e) => {
                    refused = Some(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned())
                }
            }
        }
        Err(match refused {
            Some(message) => ForwardError::Refused {
                robot: robot.to_owned(),
                message,
            },
            None => ForwardError::NoAnswer {
                robot: robot.to_owned(),
                timeout_ms: FORWARD_TIMEOUT.as_millis(),
            },
        })
    }
}

impl ForwardLink {
    /// The owner's results (and errors) from now on.
    pub fn subscribe(&self) -> tokio::sync::broadcast::Receiver<pb::FrameResult> {
        self.results.subscribe()
    }

    /// Sends a frame to the owner; the first waits (up to [`OWNER_WAIT`]) for the owner to
    /// subscribe, so that a robot's first frame is not lost to the handover.
    pub async fn send(&self, frame: &pb::StereoFrame) -> Result<(), ForwardError> {
        use std::sync::atomic::Ordering;
        if !self.owner_seen.load(Ordering::Relaxed) {
            let deadline = tokio::time::Instant::now() + OWNER_WAIT;
            while tokio::time::Instant::now() < deadline {
                let matched = self
                    .frames
                    .matching_status()
                    .await
                    .is_ok_and(|m| m.matching());
                if matched {
                    break;
                }
                tokio::time::sleep(OWNER_POLL).await;
            }
            self.owner_seen.store(true, Ordering::Relaxed);
        }
        self.frames
            .put(frame.encode_to_vec())
            .await
            .map_err(|e| ForwardError::Zenoh(zenoh_error(&format!("frame of {}", self.robot), e)))
    }
}

/// The key of a robot's console picture, asked of its owner.
pub fn view_key(prefix: &str, robot: &str) -> String {
    format!("{prefix}/@fleet/view/{robot}")
}

/// The key of a robot's calibration reset, asked of its owner.
pub fn reset_key(prefix: &str, robot: &str) -> String {
    format!("{prefix}/@fleet/reset/{robot}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_weight_is_sha256_of_replica_zero_robot() {
        // Python: int.from_bytes(hashlib.sha256(b"a\0b").digest()[:8], "big"), and the same
        // for b"replica-0\0robot-1".
        assert_eq!(weight("a", "b"), 0x59b2_71ae_1bbc_b1d3);
        assert_eq!(weight("replica-0", "robot-1"), 8_862_112_899_057_445_237);
        assert_ne!(weight("a", "b"), weight("b", "a"));
    }

    #[test]
    fn a_snapshot_is_taken_up_only_when_it_is_this_robots_state() {
        assert!(decode_state(b"not protobuf at all \xff\xff", "scout-1").is_none());
        let snapshot = |robot: &str, json: &[u8]| {
            pb::RobotStateSnapshot {
                robot_id: robot.into(),
                replica_id: "replica-a".into(),
                saved_unix_ns: 1,
                state_json: json.to_vec(),
            }
            .encode_to_vec()
        };
        assert!(decode_state(&snapshot("scout-1", b"{not json"), "scout-1").is_none());
        let foreign = br#"{"format": "something-else", "version": 1}"#;
        assert!(decode_state(&snapshot("scout-1", foreign), "scout-1").is_none());
        // Newest wins in the cache, whatever the order they come in.
        let cache = Mutex::new(StateCache::new());
        let put = |t: i64| {
            let mut s = pb::RobotStateSnapshot::decode(snapshot("scout-1", b"{}").as_slice())
                .expect("decodes");
            s.saved_unix_ns = t;
            keep_newest_bytes(&cache, s.encode_to_vec());
        };
        put(5);
        put(3);
        assert_eq!(lock(&cache).get("scout-1").map(|(t, _)| *t), Some(5));
        put(9);
        assert_eq!(lock(&cache).get("scout-1").map(|(t, _)| *t), Some(9));
    }

    #[test]
    fn every_robot_has_one_owner_and_only_the_leavers_robots_move() {
        let replicas = ["replica-0", "replica-1", "replica-2"];
        let robots: Vec<String> = (0..300).map(|i| format!("robot-{i}")).collect();
        let owners: Vec<&str> = robots
            .iter()
            .map(|r| owner_of(r, replicas).expect("an owner"))
            .collect();
        for r in replicas {
            let n = owners.iter().filter(|o| **o == r).count();
            assert!((70..=130).contains(&n), "{r} owns {n} of 300");
        }
        let after: Vec<&str> = robots
            .iter()
            .map(|r| owner_of(r, ["replica-0", "replica-2"]).expect("an owner"))
            .collect();
        for (before, after) in owners.iter().zip(&after) {
            if *before != "replica-1" {
                assert_eq!(before, after, "a robot of a replica that stayed moved");
            }
        }
        let joined: Vec<&str> = robots
            .iter()
            .map(|r| {
                owner_of(r, ["replica-0", "replica-1", "replica-2", "replica-3"]).expect("an owner")
            })
            .collect();
        let moved = owners.iter().zip(&joined).filter(|(a, b)| a != b).count();
        assert!(
            joined
                .iter()
                .zip(&owners)
                .all(|(j, o)| j == o || *j == "replica-3")
        );
        assert!(
            (50..=100).contains(&moved),
            "{moved} of 300 moved to the fourth replica"
        );
        assert_eq!(owner_of("robot", std::iter::empty()), None);
    }
}
