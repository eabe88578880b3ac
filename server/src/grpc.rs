//! The gRPC adapter: `stereonav.v1.Perception` over the session engine.

use crate::auth::{Action, Auth, Denied, Identity};
use crate::fleet::{FleetHandle, ForwardError, ForwardLink};
use crate::sessions::{Engine, FrameAnswer, FrameError, SessionInfo};
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;
use stereonav_proto::pb::perception_server::Perception;
use stereonav_proto::{FrameRejection, FrameRequest, pb};
use tokio::sync::oneshot;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

/// Results buffered per stream towards a slow client; beyond it the oldest results wait
/// (and newer frames replace waiting ones in the engine), so nothing grows without bound.
const STREAM_RESULT_BUFFER: usize = 4;

#[derive(Debug, Clone)]
pub struct PerceptionService {
    engine: Engine,
    auth: Arc<Auth>,
    /// In a fleet: frames go to each robot's owner over Zenoh, and calibration calls too.
    fleet: Option<FleetHandle>,
}

impl PerceptionService {
    pub fn new(engine: Engine, auth: Arc<Auth>, fleet: Option<FleetHandle>) -> Self {
        Self {
            engine,
            auth,
            fleet,
        }
    }
}

/// A forwarding failure as a gRPC status.
fn forward_status(e: ForwardError) -> Status {
    let message = crate::error_chain(&e);
    match e {
        ForwardError::Refused { .. } => Status::not_found(message),
        ForwardError::NoAnswer { .. } => Status::unavailable(message),
        ForwardError::RobotId(_) => Status::invalid_argument(message),
        _ => Status::internal(message),
    }
}

/// Relays a robot's results from its owner into a stream, until the stream closes; each
/// one counts a forwarded frame answered off `unanswered`.
fn relay(
    mut results: tokio::sync::broadcast::Receiver<pb::FrameResult>,
    tx: tokio::sync::mpsc::Sender<Result<pb::FrameResult, Status>>,
    unanswered: Arc<tokio::sync::watch::Sender<usize>>,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        loop {
            match results.recv().await {
                Ok(r) => {
                    if tx.send(Ok(r)).await.is_err() {
                        break;
                    }
                    unanswered.send_modify(|n| *n = n.saturating_sub(1));
                }
                // A slow stream skips results, as the engine skips frames.
                Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => continue,
                Err(tokio::sync::broadcast::error::RecvError::Closed) => break,
            }
        }
    })
}

/// How long a stream in a fleet still relays the answers of frames it forwarded after the
/// client ended its side: the owner answers within ~0.2 s even when saturated, so 2 s loses
/// none; without it the last frame's answer was lost (`fleet_bench.sh hop`: 39 of 40).
const ANSWERS_AFTER_CLOSE: Duration = Duration::from_secs(2);

/// A stream's frames in a fleet: each robot's link to its owner, with its relay, and the
/// frames forwarded and not yet answered.
#[derive(Default)]
struct Forwarding {
    links: std::collections::HashMap<String, (Arc<ForwardLink>, tokio::task::JoinHandle<()>)>,
    unanswered: Arc<tokio::sync::watch::Sender<usize>>,
}

impl Forwarding {
    async fn send(
        &mut self,
        fleet: &FleetHandle,
        frame: &pb::StereoFrame,
        tx: &tokio::sync::mpsc::Sender<Result<pb::FrameResult, Status>>,
    ) -> Result<(), ForwardError> {
        if !self.links.contains_key(&frame.robot_id) {
            let link = fleet.ingress.link(&frame.robot_id).await?;
            let task = relay(link.subscribe(), tx.clone(), self.unanswered.clone());
            self.links.insert(frame.robot_id.clone(), (link, task));
        }
        match self.links.get(&frame.robot_id) {
            Some((link, _)) => {
                // Counted first: the owner's answer may come back before `send` returns.
                self.unanswered.send_modify(|n| *n += 1);
                let sent = link.send(frame).await;
                if sent.is_err() {
                    self.unanswered.send_modify(|n| *n = n.saturating_sub(1));
                }
                sent
            }
            None => Ok(()),
        }
    }

    /// Waits until every forwarded frame is answered, or [`ANSWERS_AFTER_CLOSE`] passed.
    async fn drain(&self) {
        let mut unanswered = self.unanswered.subscribe();
        let _ = tokio::time::timeout(ANSWERS_AFTER_CLOSE, unanswered.wait_for(|n| *n == 0)).await;
    }
}

impl Drop for Forwarding {
    fn drop(&mut self) {
        for (_, task) in self.links.values() {
            task.abort();
        }
    }
}

/// Who makes a request: its token, or the robot its verified client certificate names.
fn caller<T>(auth: &Auth, request: &Request<T>) -> Result<Option<Identity>, Denied> {
    let certificate_name = request
        .peer_certs()
        .and_then(|certs| certs.first().and_then(|c| crate::tls::common_name(c)));
    auth.caller(authorization(request), certificate_name)
}

/// Checks that the caller of `request` may do `action`.
fn allow<T>(auth: &Auth, request: &Request<T>, action: Action<'_>) -> Result<(), Status> {
    match caller(auth, request).map_err(denied)? {
        None => Ok(()),
        Some(identity) => auth.check_identity(&identity, action).map_err(denied),
    }
}

/// A request's `authorization` metadata.
fn authorization<T>(request: &Request<T>) -> Option<&str> {
    request
        .metadata()
        .get("authorization")
        .and_then(|v| v.to_str().ok())
}

fn denied(d: Denied) -> Status {
    match d {
        Denied::Unauthenticated(_) => Status::unauthenticated(d.to_string()),
        Denied::Forbidden { .. } => Status::permission_denied(d.to_string()),
    }
}

/// The gRPC code of a frame's error, and its name in `FrameResult.error.code`.
fn error_code(e: &FrameError) -> (tonic::Code, &'static str) {
    match e {
        _ if e.is_bad_input() => (tonic::Code::InvalidArgument, "invalid_argument"),
        FrameError::Dropped { .. } => (tonic::Code::Aborted, "aborted"),
        FrameError::TooManySessions { .. } => {
            (tonic::Code::ResourceExhausted, "resource_exhausted")
        }
        FrameError::ShuttingDown => (tonic::Code::Unavailable, "unavailable"),
        _ => (tonic::Code::Internal, "internal"),
    }
}

fn status(e: FrameError) -> Status {
    Status::new(error_code(&e).0, crate::error_chain(&e))
}

/// A frame's error as a stream answers it: inside the stream, which goes on.
pub(crate) fn rejection(robot_id: String, sequence: u64, e: &FrameError) -> pb::FrameResult {
    pb::FrameResult::from(&FrameRejection {
        robot_id,
        sequence,
        code: error_code(e).1.to_owned(),
        message: crate::error_chain(e),
    })
}

/// A session's calibration state on the wire.
pub fn calibration_state(s: &SessionInfo) -> pb::CalibrationState {
    pb::CalibrationState {
        robot_id: s.robot_id.clone(),
        current: s.current.as_ref().map(stereonav_proto::calibration),
        source: s.source.to_owned(),
        history: s
            .history
            .iter()
            .map(|e| pb::CalibrationEvent {
                time_ns: e.time_ns,
                calibration: Some(stereonav_proto::calibration(&e.calibration)),
            })
            .collect(),
    }
}

/// A frame's answer to come.
pub type Pending = oneshot::Receiver<Result<FrameAnswer, FrameError>>;

/// Decodes a wire frame and queues it; a frame that does not decode is refused at once.
pub fn submit(engine: &Engine, frame: pb::StereoFrame) -> Pending {
    match FrameRequest::try_from(frame) {
        Ok(f) => engine.submit(f),
        Err(e) => engine.refuse(e.into()),
    }
}

type ResultStream = Pin<Box<dyn Stream<Item = Result<pb::FrameResult, Status>> + Send>>;

#[tonic::async_trait]
impl Perception for PerceptionService {
    type StreamStream = ResultStream;

    async fn stream(
        &self,
        request: Request<Streaming<pb::StereoFrame>>,
    ) -> Result<Response<ResultStream>, Status> {
        // Who streams is known at the stream's start; each frame's robot id is then checked.
        let identity: Option<Identity> = caller(&self.auth, &request).map_err(denied)?;
        let auth = self.auth.clone();
        let mut frames = request.into_inner();
        let (tx, rx) = tokio::sync::mpsc::channel(STREAM_RESULT_BUFFER);
        let engine = self.engine.clone();
        if let Some(fleet) = self.fleet.clone() {
            tokio::spawn(forward_stream(fleet, identity, auth, frames, tx));
            let out = tokio_stream::wrappers::ReceiverStream::new(rx);
            return Ok(Response::new(Box::pin(out)));
        }
        tokio::spawn(async move {
            // Results of one session come back in order: its frames run one after another.
            // Bounded: a client that sends but never reads is slowed down, not buffered.
            let (rtx, mut rrx) =
                tokio::sync::mpsc::channel::<(String, u64, Pending)>(STREAM_RESULT_BUFFER);
            let forward = {
                let tx = tx.clone();
                tokio::spawn(async move {
                    while let Some((robot_id, sequence, pending)) = rrx.recv().await {
                        let sent = match pending.await {
                            Ok(Ok(answer)) => tx.send(Ok(pb::FrameResult::from(&answer))).await,
                            // Replaced by a newer frame: counted, not an error for the robot.
                            Ok(Err(FrameError::Dropped { .. })) => Ok(()),
                            // Answered inside the stream: one bad frame does not end it.
                            Ok(Err(e)) => tx.send(Ok(rejection(robot_id, sequence, &e))).await,
                            Err(_) => Ok(()),
                        };
                        if sent.is_err() {
                            break;
                        }
                    }
                })
            };
            let mut robot: Option<String> = None;
            while let Some(frame) = frames.next().await {
                match frame {
                    Ok(frame) => {
                        if let Some(who) = &identity
                            && let Err(d) =
                                auth.check_identity(who, Action::Stream(&frame.robot_id))
                        {
                            // Another robot's id: the stream ends with PERMISSION_DENIED.
                            tracing::warn!(robot = %frame.robot_id, caller = %who.name, "frames refused: not this caller's robot");
                            let _ = tx.send(Err(denied(d))).await;
                            break;
                        }
                        if robot.is_none() {
                            tracing::info!(robot = %frame.robot_id, "robot connected (gRPC stream)");
                            robot = Some(frame.robot_id.clone());
                        }
                        let (id, sequence) = (frame.robot_id.clone(), frame.sequence);
                        if rtx
                            .send((id, sequence, submit(&engine, frame)))
                            .await
                            .is_err()
                        {
                            break;
                        }
                    }
                    Err(e) => {
                        let _ = tx.send(Err(e)).await;
                        break;
                    }
                }
            }
            drop(rtx);
            let _ = forward.await;
            if let Some(robot) = robot {
                tracing::info!(%robot, "robot disconnected (gRPC stream closed)");
            }
        });
        let out = tokio_stream::wrappers::ReceiverStream::new(rx);
        Ok(Response::new(Box::pin(out)))
    }

    async fn process(
        &self,
        request: Request<pb::StereoFrame>,
    ) -> Result<Response<pb::FrameResult>, Status> {
        let frame = request.get_ref();
        allow(&self.auth, &request, Action::Stream(&frame.robot_id))?;
        if let Some(fleet) = &self.fleet {
            return forward_unary(fleet, request.into_inner())
                .await
                .map(Response::new);
        }
        let rx = submit(&self.engine, request.into_inner());
        match rx.await {
            Ok(Ok(answer)) => Ok(Response::new(pb::FrameResult::from(&answer))),
            Ok(Err(e)) => Err(status(e)),
            Err(_) => Err(Status::unavailable("the service is shutting down")),
        }
    }

    async fn get_calibration(
        &self,
        request: Request<pb::CalibrationRequest>,
    ) -> Result<Response<pb::CalibrationState>, Status> {
        allow(
            &self.auth,
            &request,
            Action::ReadRobot(&request.get_ref().robot_id),
        )?;
        let id = request.into_inner().robot_id;
        if let Some(fleet) = FleetHandle::elsewhere(self.fleet.as_ref(), &id) {
            return fleet
                .ingress
                .calibration(&id)
                .await
                .map(Response::new)
                .map_err(forward_status);
        }
        self.engine
            .session(&id)
            .map(|s| Response::new(calibration_state(&s)))
            .ok_or_else(|| Status::not_found(format!("no session for robot {id:?}")))
    }

    async fn reset_calibration(
        &self,
        request: Request<pb::CalibrationRequest>,
    ) -> Result<Response<pb::CalibrationState>, Status> {
        allow(&self.auth, &request, Action::Reset)?;
        let id = request.into_inner().robot_id;
        if let Some(fleet) = FleetHandle::elsewhere(self.fleet.as_ref(), &id) {
            return fleet
                .ingress
                .reset(&id)
                .await
                .map(Response::new)
                .map_err(forward_status);
        }
        self.engine
            .reset_calibration(&id)
            .map(|s| Response::new(calibration_state(&s)))
            .ok_or_else(|| Status::not_found(format!("no session for robot {id:?}")))
    }
}

/// A stream in a fleet: each frame (its robot checked as in a single service) goes to its
/// robot's owner over Zenoh; the owner's results come back on the stream.
async fn forward_stream(
    fleet: FleetHandle,
    identity: Option<Identity>,
    auth: Arc<Auth>,
    mut frames: Streaming<pb::StereoFrame>,
    tx: tokio::sync::mpsc::Sender<Result<pb::FrameResult, Status>>,
) {
    let mut forwarding = Forwarding::default();
    while let Some(frame) = frames.next().await {
        let frame = match frame {
            Ok(f) => f,
            Err(e) => {
                let _ = tx.send(Err(e)).await;
                return;
            }
        };
        if let Some(who) = &identity
            && let Err(d) = auth.check_identity(who, Action::Stream(&frame.robot_id))
        {
            tracing::warn!(robot = %frame.robot_id, caller = %who.name, "frames refused: not this caller's robot");
            let _ = tx.send(Err(denied(d))).await;
            return;
        }
        if let Err(e) = forwarding.send(&fleet, &frame, &tx).await {
            let rejection = pb::FrameResult::from(&FrameRejection {
                robot_id: frame.robot_id.clone(),
                sequence: frame.sequence,
                code: "unavailable".into(),
                message: crate::error_chain(&e),
            });
            if tx.send(Ok(rejection)).await.is_err() {
                return;
            }
        }
    }
    forwarding.drain().await;
}

/// A unary call in a fleet: the frame to its owner, and the owner's result for it (or an
/// error the owner reported meanwhile).
async fn forward_unary(
    fleet: &FleetHandle,
    frame: pb::StereoFrame,
) -> Result<pb::FrameResult, Status> {
    let link = fleet
        .ingress
        .link(&frame.robot_id)
        .await
        .map_err(forward_status)?;
    let mut results = link.subscribe();
    link.send(&frame).await.map_err(forward_status)?;
    let answer = async {
        loop {
            match results.recv().await {
                Ok(r) if r.sequence == frame.sequence && r.error.is_none() => return Ok(r),
                Ok(r) if r.error.is_some() && (r.sequence == frame.sequence || r.sequence == 0) => {
                    let message = r.error.map(|e| e.message).unwrap_or_default();
                    return Err(Status::internal(message));
                }
                Ok(_) | Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => continue,
                Err(tokio::sync::broadcast::error::RecvError::Closed) => {
                    return Err(Status::unavailable("the link to the robot's owner closed"));
                }
            }
        }
    };
    tokio::time::timeout(crate::fleet::FORWARD_TIMEOUT, answer)
        .await
        .map_err(|_| {
            Status::deadline_exceeded(format!(
                "no result from the owner of robot {:?} within {} s",
                frame.robot_id,
                crate::fleet::FORWARD_TIMEOUT.as_secs()
            ))
        })?
}
