//! How frames reach the service: behind [`Transport`], so the agent's loop does not care.
//! [`GrpcTransport`] streams over `Perception.Stream`.

use std::future::Future;
use std::pin::Pin;
use stereonav_proto::pb::perception_client::PerceptionClient;
use stereonav_proto::{FrameAnswer, FrameRejection, FrameRequest, pb};
use tokio::sync::mpsc;
use tokio_stream::StreamExt as _;

/// An open link: frames out (one waits at most), results in. The results channel closes
/// when the connection drops.
#[derive(Debug)]
pub struct Link {
    pub frames: mpsc::Sender<FrameRequest>,
    pub results: mpsc::Receiver<Result<FrameAnswer, String>>,
}

/// A wire result as the agent takes it: the service's rejection of a frame, or a result
/// that does not decode, is an `Err` with the reason.
fn answer(r: &pb::FrameResult) -> Result<FrameAnswer, String> {
    if let Some(rejected) = FrameRejection::of(r) {
        return Err(format!(
            "frame {} rejected ({}): {}",
            rejected.sequence, rejected.code, rejected.message
        ));
    }
    FrameAnswer::try_from(r).map_err(|e| {
        format!(
            "malformed FrameResult: {}",
            stereonav_common::cli::error_chain(&e)
        )
    })
}

/// A way to open a [`Link`] to the service.
pub trait Transport: Send + Sync {
    fn open(&self) -> Pin<Box<dyn Future<Output = anyhow::Result<Link>> + Send + '_>>;
}

/// gRPC, `http://host:port`, with the robot's bearer token when the service asks for one.
#[derive(Clone)]
pub struct GrpcTransport {
    /// `http://HOST:PORT`, or `https://HOST:PORT` with `ca_pem`.
    pub url: String,
    pub token: Option<String>,
    /// The CA that signed the service's certificate (PEM): TLS is on with it.
    pub ca_pem: Option<Vec<u8>>,
    /// The robot's client certificate and key (PEM), for a service with `--client-ca`.
    pub identity_pem: Option<(Vec<u8>, Vec<u8>)>,
}

impl std::fmt::Debug for GrpcTransport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // The token is a secret: never in logs.
        f.debug_struct("GrpcTransport")
            .field("url", &self.url)
            .field("token", &self.token.as_ref().map(|_| "…"))
            .field("tls", &self.ca_pem.is_some())
            .finish()
    }
}

/// Results buffered from the service before the loop reads them.
const RESULT_BUFFER: usize = 4;
/// How long a Zenoh link still awaits the answers of the frames it sent after the agent
/// dropped it: a frame is answered within ~0.2 s even on a saturated 2-core service (p99
/// at 8 robots × 10 Hz), so 2 s loses none; without it the last frame's answer was lost
/// (`stereonav load --zenoh` counted 39 of 40).
const ANSWERS_AFTER_CLOSE: std::time::Duration = std::time::Duration::from_secs(2);

impl GrpcTransport {
    /// A client of the service, over TLS with `ca_pem`.
    async fn connect(&self) -> anyhow::Result<PerceptionClient<tonic::transport::Channel>> {
        let mut endpoint = tonic::transport::Endpoint::from_shared(self.url.clone())?;
        if let Some(ca) = &self.ca_pem {
            let mut tls = tonic::transport::ClientTlsConfig::new()
                .ca_certificate(tonic::transport::Certificate::from_pem(ca));
            if let Some((cert, key)) = &self.identity_pem {
                tls = tls.identity(tonic::transport::Identity::from_pem(cert, key));
            }
            endpoint = endpoint.tls_config(tls)?;
        }
        Ok(PerceptionClient::new(endpoint.connect().await?)
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20))
    }

    /// `request` with the robot's bearer token, if it has one.
    fn authorized<T>(&self, mut request: tonic::Request<T>) -> anyhow::Result<tonic::Request<T>> {
        if let Some(token) = &self.token {
            let value = format!("Bearer {token}")
                .parse()
                .map_err(|_| anyhow::anyhow!("the token is not a valid header value"))?;
            request.metadata_mut().insert("authorization", value);
        }
        Ok(request)
    }
}

impl Transport for GrpcTransport {
    fn open(&self) -> Pin<Box<dyn Future<Output = anyhow::Result<Link>> + Send + '_>> {
        Box::pin(async move {
            let mut client = self.connect().await?;
            let (ftx, frx) = mpsc::channel(1);
            let (rtx, rrx) = mpsc::channel(RESULT_BUFFER);
            let frames =
                tokio_stream::wrappers::ReceiverStream::new(frx).map(pb::StereoFrame::from);
            let request = self.authorized(tonic::Request::new(frames))?;
            let mut stream = client.stream(request).await?.into_inner();
            tokio::spawn(async move {
                loop {
                    match stream.message().await {
                        Ok(Some(r)) => {
                            if rtx.send(answer(&r)).await.is_err() {
                                break;
                            }
                        }
                        Ok(None) => break,
                        // The service answers a rejected frame inside the stream, which
                        // goes on; a status ends it (the link is then lost and reopened).
                        Err(_) => break,
                    }
                }
            });
            Ok(Link {
                frames: ftx,
                results: rrx,
            })
        })
    }
}

/// gRPC with one unary `Process` call per frame instead of the stream (a client that
/// cannot stream, or to measure the unary path): a frame waits for the one before it.
#[derive(Debug, Clone)]
pub struct UnaryGrpcTransport(pub GrpcTransport);

impl Transport for UnaryGrpcTransport {
    fn open(&self) -> Pin<Box<dyn Future<Output = anyhow::Result<Link>> + Send + '_>> {
        Box::pin(async move {
            let mut client = self.0.connect().await?;
            let (ftx, mut frx) = mpsc::channel::<FrameRequest>(1);
            let (rtx, rrx) = mpsc::channel(RESULT_BUFFER);
            let transport = self.0.clone();
            tokio::spawn(async move {
                while let Some(frame) = frx.recv().await {
                    let request = match transport
                        .authorized(tonic::Request::new(pb::StereoFrame::from(frame)))
                    {
                        Ok(r) => r,
                        Err(e) => {
                            let _ = rtx.send(Err(e.to_string())).await;
                            break;
                        }
                    };
                    let result = match client.process(request).await {
                        Ok(r) => answer(&r.into_inner()),
                        Err(status) => Err(format!("{} ({:?})", status.message(), status.code())),
                    };
                    if rtx.send(result).await.is_err() {
                        break;
                    }
                }
            });
            Ok(Link {
                frames: ftx,
                results: rrx,
            })
        })
    }
}

/// Zenoh: frames published on `<prefix>/<robot>/frames`, results read from
/// `<prefix>/<robot>/results` and rejections from `<prefix>/<robot>/errors` (the service's
/// key expressions, the same protobuf bytes as gRPC). Zenoh reconnects by itself, so a
/// lost router shows as results that stop coming (the agent's stale-result stop), and
/// `open` fails while a client cannot reach any endpoint.
#[derive(Debug, Clone)]
pub struct ZenohTransport {
    pub endpoints: stereonav_common::zenoh_link::ZenohEndpoints,
    pub key_prefix: String,
    pub robot_id: String,
}

impl Transport for ZenohTransport {
    fn open(&self) -> Pin<Box<dyn Future<Output = anyhow::Result<Link>> + Send + '_>> {
        Box::pin(async move {
            use prost::Message;
            let keys =
                stereonav_common::zenoh_link::RobotKeys::new(&self.key_prefix, &self.robot_id)?;
            let session = self.endpoints.open().await?;
            let publisher = session
                .declare_publisher(keys.frames())
                // A frame that cannot go out now is stale by the next one: drop it.
                .congestion_control(zenoh::qos::CongestionControl::Drop)
                .await
                .map_err(|e| anyhow::anyhow!("zenoh publisher {}: {e}", keys.frames()))?;
            let results = session
                .declare_subscriber(keys.results())
                .with(zenoh::handlers::FifoChannel::new(RESULT_BUFFER))
                .await
                .map_err(|e| anyhow::anyhow!("zenoh subscriber {}: {e}", keys.results()))?;
            let errors = session
                .declare_subscriber(keys.errors())
                .with(zenoh::handlers::FifoChannel::new(RESULT_BUFFER))
                .await
                .map_err(|e| anyhow::anyhow!("zenoh subscriber {}: {e}", keys.errors()))?;
            // Announces the robot to a fleet of replicas (see the service's `fleet`): the
            // replica that owns it then subscribes to its frames.
            let token_key =
                stereonav_common::zenoh_link::robot_token(&self.key_prefix, &self.robot_id);
            let token = session
                .liveliness()
                .declare_token(&token_key)
                .await
                .map_err(|e| anyhow::anyhow!("zenoh liveliness token {token_key}: {e}"))?;
            let (ftx, mut frx) = mpsc::channel::<FrameRequest>(1);
            let (rtx, rrx) = mpsc::channel(RESULT_BUFFER);
            tokio::spawn(async move {
                // Frames put and not yet answered; once the agent drops its end of the link,
                // their answers are still awaited (as a gRPC stream's are) until
                // `draining_until`, then the session closes.
                let mut unanswered = 0usize;
                let mut draining_until: Option<tokio::time::Instant> = None;
                loop {
                    let drain_over = async {
                        match draining_until {
                            Some(t) => tokio::time::sleep_until(t).await,
                            None => std::future::pending().await,
                        }
                    };
                    let answered = tokio::select! {
                        frame = frx.recv(), if draining_until.is_none() => {
                            match frame {
                                Some(frame) => {
                                    let bytes = pb::StereoFrame::from(frame).encode_to_vec();
                                    unanswered += usize::from(publisher.put(bytes).await.is_ok());
                                }
                                None if unanswered == 0 => break,
                                None => {
                                    draining_until =
                                        Some(tokio::time::Instant::now() + ANSWERS_AFTER_CLOSE);
                                }
                            }
                            continue;
                        }
                        sample = results.recv_async() => {
                            let Ok(sample) = sample else { break };
                            let bytes = sample.payload().to_bytes();
                            pb::FrameResult::decode(bytes.as_ref())
                                .map_err(|e| format!("malformed FrameResult: {e}"))
                                .and_then(|r| answer(&r))
                        }
                        sample = errors.recv_async() => {
                            let Ok(sample) = sample else { break };
                            Err(String::from_utf8_lossy(&sample.payload().to_bytes()).into_owned())
                        }
                        () = drain_over => break,
                    };
                    unanswered = unanswered.saturating_sub(1);
                    if rtx.send(answered).await.is_err()
                        || (draining_until.is_some() && unanswered == 0)
                    {
                        break;
                    }
                }
                drop(token);
                let _ = session.close().await;
            });
            Ok(Link {
                frames: ftx,
                results: rrx,
            })
        })
    }
}

/// Several services, tried in turn (`--server URL,URL,...`): a link opens to the service
/// that answered last, and when that one cannot be reached, to the next that can. A fleet
/// of replicas behind several addresses: a robot whose replica dies goes on with another.
pub struct FailoverTransport {
    transports: Vec<Box<dyn Transport>>,
    /// The transport that opened the last link.
    current: std::sync::atomic::AtomicUsize,
}

impl std::fmt::Debug for FailoverTransport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FailoverTransport")
            .field("transports", &self.transports.len())
            .field("current", &self.current)
            .finish()
    }
}

impl FailoverTransport {
    /// Tries `transports` in their order first; `None` when there is none.
    pub fn new(transports: Vec<Box<dyn Transport>>) -> Option<Self> {
        (!transports.is_empty()).then(|| Self {
            transports,
            current: std::sync::atomic::AtomicUsize::new(0),
        })
    }
}

impl Transport for FailoverTransport {
    fn open(&self) -> Pin<Box<dyn Future<Output = anyhow::Result<Link>> + Send + '_>> {
        use std::sync::atomic::Ordering;
        Box::pin(async move {
            let n = self.transports.len();
            let first = self.current.load(Ordering::Relaxed);
            let mut failures = Vec::new();
            for k in 0..n {
                let i = (first + k) % n;
                match self.transports[i].open().await {
                    Ok(link) => {
                        if i != first {
                            tracing::info!(from = first, to = i, "failed over to another service");
                        }
                        self.current.store(i, Ordering::Relaxed);
                        return Ok(link);
                    }
                    Err(e) => failures.push(format!("#{i}: {e:#}")),
                }
            }
            anyhow::bail!("no service could be reached: {}", failures.join("; "))
        })
    }
}
