//! The Zenoh transport: the same protobuf bytes as gRPC on the key expressions of
//! [`stereonav_common::zenoh_link`] — frames subscribed, results published (congestion
//! control `Block` so large results are never silently dropped), errors as text, and a
//! calibration queryable.
//!
//! Peer or client mode with explicit endpoints; multicast scouting is off unless configured.

use crate::sessions::{Engine, FrameError};
use prost::Message;
use serde::Deserialize;
use stereonav_common::zenoh_link::{
    RobotKeys, ZenohEndpoints, ZenohLinkError, check_prefix, robot_of,
};
use stereonav_proto::pb;

/// Frames buffered by the subscriber before the engine takes them; the engine keeps at
/// most one waiting frame per robot.
const SUBSCRIBER_BUFFER: usize = 16;

/// `[zenoh]` of the service configuration.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZenohConfig {
    pub enabled: bool,
    /// "peer" or "client".
    pub mode: String,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    pub multicast_scouting: bool,
    pub key_prefix: String,
    /// Zenoh's access control, a JSON5 file of its `access_control` object (see
    /// `deploy/zenoh/`, or the one `stereonav certs` writes for its robots).
    pub access_control_file: Option<std::path::PathBuf>,
    /// TLS of `tls/` endpoints: the service's `--tls-cert`/`--tls-key`, and with
    /// `--client-ca` mTLS (a robot's certificate common name is its access-control subject).
    #[serde(skip)]
    pub tls: Option<stereonav_common::zenoh_link::ZenohTls>,
    /// The text of `access_control_file`, read at load.
    #[serde(skip)]
    pub access_control: Option<String>,
    /// Zenoh's link lease, milliseconds (`None`: Zenoh's 10 000): a replica that crashes is
    /// noticed by its router after this long, and its robots move then.
    pub lease_ms: Option<u64>,
}

impl Default for ZenohConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            mode: "peer".into(),
            listen: vec!["tcp/0.0.0.0:7447".into()],
            connect: Vec::new(),
            multicast_scouting: false,
            key_prefix: "stereonav".into(),
            access_control_file: None,
            tls: None,
            access_control: None,
            lease_ms: None,
        }
    }
}

impl ZenohConfig {
    /// The zenoh session configuration (the same settings as the agent's).
    pub fn session_config(&self) -> Result<zenoh::Config, ZenohLinkError> {
        check_prefix(&self.key_prefix)?;
        ZenohEndpoints {
            mode: self.mode.clone(),
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            multicast_scouting: self.multicast_scouting,
            tls: self.tls.clone(),
            access_control: self.access_control.clone(),
            lease_ms: self.lease_ms,
        }
        .session_config()
    }
}

/// The fleet part of a replica's Zenoh transport: its id and configuration, and the
/// queue of robot states its engine saves.
#[derive(Debug)]
pub struct FleetSetup {
    pub replica_id: String,
    pub config: crate::fleet::FleetConfig,
    pub states: tokio::sync::mpsc::Receiver<crate::state_dir::RobotState>,
}

/// The Zenoh transport, started: its session open, its subscriber and queryable declared.
#[derive(Debug)]
pub struct ZenohService {
    engine: Engine,
    prefix: String,
    session: zenoh::Session,
    /// Frames from the subscriber (every robot's), or from the fleet's subscribers (the
    /// owned robots').
    frames: tokio::sync::mpsc::Receiver<zenoh::sample::Sample>,
    /// Outside a fleet: the subscriber of every robot's frames.
    _all_frames: Option<zenoh::pubsub::Subscriber<()>>,
    fleet: Option<crate::fleet::Fleet>,
    fleet_view: Option<crate::fleet::FleetView>,
    ingress: Option<crate::fleet::Ingress>,
    queries: Queries,
    /// In a fleet: calibration resets asked of this replica as a robot's owner.
    resets: Option<Queries>,
    /// In a fleet: console pictures asked of this replica as a robot's owner.
    views: Option<Queries>,
}

type Queries = zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>;

/// A queryable on `key`; `what` names it in the error.
async fn queryable(
    session: &zenoh::Session,
    key: String,
    what: &str,
) -> Result<Queries, ZenohLinkError> {
    session
        .declare_queryable(key)
        .await
        .map_err(|e| zenoh_error(&format!("queryable for {what}"), e))
}

impl ZenohService {
    /// Opens the session and declares the keys; fails when Zenoh cannot start (a listen
    /// endpoint in use, say), so that the service fails its start. With `fleet`, frames
    /// are subscribed robot by robot as the fleet gives them to this replica.
    pub async fn start(
        engine: Engine,
        config: &ZenohConfig,
        fleet: Option<FleetSetup>,
    ) -> Result<Self, ZenohLinkError> {
        let session = zenoh::open(config.session_config()?)
            .await
            .map_err(|e| zenoh_error("session", e))?;
        let prefix = config.key_prefix.clone();
        let (frames_tx, frames) = tokio::sync::mpsc::channel(SUBSCRIBER_BUFFER);
        let (all_frames, fleet) = match fleet {
            None => {
                let sub = session
                    .declare_subscriber(format!("{prefix}/*/frames"))
                    .callback(move |sample| {
                        if frames_tx.try_send(sample).is_err() {
                            tracing::debug!("a frame was dropped: the frame queue is full");
                        }
                    })
                    .await
                    .map_err(|e| zenoh_error("subscriber for the frames", e))?;
                (Some(sub), None)
            }
            Some(f) => (
                None,
                Some(crate::fleet::Fleet::new(
                    &f.replica_id,
                    f.config,
                    &prefix,
                    engine.clone(),
                    session.clone(),
                    frames_tx,
                    f.states,
                )),
            ),
        };
        let fleet_view = fleet.as_ref().map(crate::fleet::Fleet::view);
        let queries = queryable(&session, format!("{prefix}/*/calibration"), "calibration").await?;
        // What a replica answers as a robot's owner: calibration resets, console pictures.
        let (resets, views) = match &fleet {
            Some(_) => {
                let reset_key = crate::fleet::reset_key(&prefix, "*");
                let resets = queryable(&session, reset_key, "calibration resets").await?;
                let view_key = crate::fleet::view_key(&prefix, "*");
                let views = queryable(&session, view_key, "console pictures").await?;
                (Some(resets), Some(views))
            }
            None => (None, None),
        };
        let ingress = fleet
            .as_ref()
            .map(|_| crate::fleet::Ingress::new(session.clone(), &prefix));
        tracing::info!(
            mode = %config.mode,
            listen = ?config.listen,
            connect = ?config.connect,
            "zenoh up, keys {prefix}/<robot>/frames|results|errors|calibration"
        );
        Ok(Self {
            engine,
            prefix,
            session,
            frames,
            _all_frames: all_frames,
            fleet,
            fleet_view,
            ingress,
            queries,
            resets,
            views,
        })
    }

    /// The fleet's membership and ingress, when this service is a replica.
    pub fn fleet(&self) -> Option<crate::fleet::FleetHandle> {
        Some(crate::fleet::FleetHandle {
            view: self.fleet_view.clone()?,
            ingress: self.ingress.clone()?,
        })
    }

    /// Serves frames and calibration queries until `stop` turns true.
    pub async fn serve(
        self,
        mut stop: tokio::sync::watch::Receiver<bool>,
    ) -> Result<(), ZenohLinkError> {
        let ZenohService {
            engine,
            prefix,
            session,
            mut frames,
            _all_frames,
            fleet,
            fleet_view,
            ingress: _,
            queries,
            resets,
            views,
        } = self;
        let fleet_task = fleet.map(|f| tokio::spawn(f.run(stop.clone())));
        let mut outboxes = Outboxes::default();
        loop {
            tokio::select! {
                sample = frames.recv() => {
                    let Some(sample) = sample else { break };
                    let key = sample.key_expr().as_str().to_owned();
                    let Some(robot) = robot_of(&key, &prefix) else { continue };
                    let bytes = sample.payload().to_bytes();
                    let frame = match pb::StereoFrame::decode(bytes.as_ref()) {
                        Ok(mut f) => {
                            if f.robot_id.is_empty() {
                                f.robot_id = robot.clone();
                            }
                            if f.robot_id != robot {
                                Err(format!("robot_id {:?} does not match key {key}", f.robot_id))
                            } else {
                                Ok(f)
                            }
                        }
                        Err(e) => Err(format!("malformed StereoFrame on {key}: {e}")),
                    };
                    let session = session.clone();
                    let Ok(keys) = RobotKeys::new(&prefix, &robot) else { continue };
                    match frame {
                        Err(message) => {
                            engine.metrics().frame_failed();
                            let _ = session.put(keys.errors(), message).await;
                        }
                        Ok(frame) => {
                            let rx = crate::grpc::submit(&engine, frame);
                            let outbox = outboxes.for_robot(&engine, &session, &robot, &keys);
                            tokio::spawn(async move {
                                match rx.await {
                                    Ok(Ok(answer)) => {
                                        outbox.post(pb::FrameResult::from(&answer).encode_to_vec());
                                    }
                                    Ok(Err(FrameError::Dropped { .. })) | Err(_) => {}
                                    Ok(Err(e)) => {
                                        let _ = session.put(keys.errors(), crate::error_chain(&e)).await;
                                    }
                                }
                            });
                        }
                    }
                }
                query = queries.recv_async() => {
                    let Ok(query) = query else { break };
                    let key = query.key_expr().as_str().to_owned();
                    let robot = robot_of(&key, &prefix);
                    // In a fleet only the owner answers (the others would say "no session").
                    if let (Some(view), Some(r)) = (&fleet_view, &robot)
                        && !view.owns(r)
                    {
                        continue;
                    }
                    let reply = robot.and_then(|r| engine.session(&r));
                    let _ = match reply {
                        Some(s) => query.reply(query.key_expr().clone(), crate::grpc::calibration_state(&s).encode_to_vec()).await,
                        None => query.reply_err(format!("no session for {key}")).await,
                    };
                }
                query = next_query(resets.as_ref()) => {
                    let Some(query) = query else { break };
                    let key = query.key_expr().as_str().to_owned();
                    let robot = key.rsplit('/').next().unwrap_or_default().to_owned();
                    if !fleet_view.as_ref().is_some_and(|v| v.owns(&robot)) {
                        continue;
                    }
                    let reply = engine.reset_calibration(&robot);
                    let _ = match reply {
                        Some(s) => query.reply(query.key_expr().clone(), crate::grpc::calibration_state(&s).encode_to_vec()).await,
                        None => query.reply_err(format!("no session for robot {robot:?}")).await,
                    };
                }
                query = next_query(views.as_ref()) => {
                    let Some(query) = query else { break };
                    let key = query.key_expr().as_str().to_owned();
                    let robot = key.rsplit('/').next().unwrap_or_default().to_owned();
                    if !fleet_view.as_ref().is_some_and(|v| v.owns(&robot)) {
                        continue;
                    }
                    let view = engine.console().and_then(|c| c.relay(&robot));
                    let _ = match view {
                        Some(v) => query.reply(query.key_expr().clone(), crate::console::relay_bytes(&v)).await,
                        None => query.reply_err(format!("no picture of robot {robot:?} yet")).await,
                    };
                }
                changed = stop.changed() => {
                    if changed.is_err() || *stop.borrow() {
                        break;
                    }
                }
            }
        }
        if let Some(task) = fleet_task {
            match task.await {
                Ok(Err(e)) => tracing::warn!(error = %e, "the fleet ended with an error"),
                Err(e) => tracing::warn!(error = %e, "the fleet task failed"),
                Ok(Ok(())) => {}
            }
        }
        tracing::info!("zenoh down");
        session
            .close()
            .await
            .map_err(|e| zenoh_error("closing the session", e))
    }
}

/// One robot's results on their way out: at most one `put` in flight; a result that comes
/// while one is being sent waits, and a newer one replaces it (counted as dropped). `Block`
/// congestion control then never piles up work for a congested robot link.
#[derive(Clone)]
struct Outbox {
    latest: tokio::sync::watch::Sender<(u64, Vec<u8>)>,
}

impl Outbox {
    fn start(engine: &Engine, session: &zenoh::Session, key: String) -> Self {
        let (latest, mut rx) = tokio::sync::watch::channel((0u64, Vec::new()));
        let (engine, session) = (engine.clone(), session.clone());
        tokio::spawn(async move {
            let mut sent = 0u64;
            while rx.changed().await.is_ok() {
                let (n, bytes) = rx.borrow_and_update().clone();
                engine.metrics().results_dropped(n.saturating_sub(sent + 1));
                sent = n;
                let _ = session
                    .put(&key, bytes)
                    .congestion_control(zenoh::qos::CongestionControl::Block)
                    .await;
            }
        });
        Self { latest }
    }

    /// Queues `bytes` to be sent, replacing a result still waiting.
    fn post(&self, bytes: Vec<u8>) {
        self.latest.send_modify(|(n, b)| {
            *n += 1;
            *b = bytes;
        });
    }
}

/// The robots' outboxes; an entry goes when its robot's session does.
#[derive(Default)]
struct Outboxes {
    by_robot: std::collections::HashMap<String, Outbox>,
}

impl Outboxes {
    fn for_robot(
        &mut self,
        engine: &Engine,
        session: &zenoh::Session,
        robot: &str,
        keys: &RobotKeys,
    ) -> Outbox {
        if let Some(o) = self.by_robot.get(robot) {
            return o.clone();
        }
        // Robots whose sessions have gone (evicted): their senders drop, their tasks end.
        self.by_robot.retain(|id, _| engine.session(id).is_some());
        let outbox = Outbox::start(engine, session, keys.results());
        self.by_robot.insert(robot.to_owned(), outbox.clone());
        outbox
    }
}

/// The next query of `queries`; never, without one.
async fn next_query(queries: Option<&Queries>) -> Option<zenoh::query::Query> {
    match queries {
        Some(q) => q.recv_async().await.ok(),
        None => std::future::pending().await,
    }
}

/// Zenoh's own errors are boxed trait objects: kept as their message.
fn zenoh_error(what: &str, e: impl std::fmt::Display) -> ZenohLinkError {
    ZenohLinkError::Zenoh {
        what: what.to_owned(),
        message: e.to_string(),
    }
}
