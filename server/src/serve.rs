//! `stereonav serve`: the gRPC and REST service over the session engine.
//!
//! Configuration: a TOML file, overridden by environment (`STEREONAV_GRPC_ADDR`,
//! `STEREONAV_HTTP_ADDR`, `STEREONAV_WORKERS`), overridden by flags.

use crate::grpc::PerceptionService;
use crate::sessions::{Engine, EngineConfig};
use serde::Deserialize;
use std::future::Future;
use std::net::SocketAddr;
use std::time::Duration;
use stereonav_pipeline::PipelineConfig;
use stereonav_proto::pb::perception_server::PerceptionServer;

/// How long in-flight work may take to finish after SIGTERM before the process exits.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(5);
/// HTTP/2 keepalive towards robots: a vanished robot is noticed within ~2 intervals.
const KEEPALIVE: Duration = Duration::from_secs(10);

/// A robot that sent no frame for this long may give its session to a new robot when the
/// table is full, seconds: a running agent streams several frames a second, even stopped
/// and without a goal, so a minute of silence means it is gone.
const DEFAULT_SESSION_IDLE_S: f64 = 60.0;

/// The service's configuration (`serve --config FILE`).
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServeConfig {
    pub grpc_addr: SocketAddr,
    pub http_addr: SocketAddr,
    /// A plaintext gRPC port serving only `grpc.health.v1.Health` (for Kubernetes' native
    /// gRPC probe, which speaks no TLS); `None`: none. It tells whether the service is
    /// serving, nothing else, so it may listen beyond loopback without authentication.
    pub grpc_health_addr: Option<SocketAddr>,
    /// Pipeline worker threads; 0 = one per core.
    pub workers: usize,
    pub max_sessions: usize,
    /// With `max_sessions` robots known, a new robot takes the place of one that sent no
    /// frame for this long, seconds.
    pub session_idle_s: f64,
    /// Largest gRPC message accepted, bytes.
    pub max_frame_bytes: usize,
    /// Largest image accepted, pixels.
    pub max_image_pixels: u64,
    pub pipeline: PipelineConfig,
    pub zenoh: crate::zenoh_transport::ZenohConfig,
    /// TOKENS.toml: callers must authenticate (see [`crate::auth`]).
    pub tokens_file: Option<std::path::PathBuf>,
    /// Listen on addresses other than loopback without authentication.
    pub allow_unauthenticated: bool,
    /// TLS for gRPC and REST: the service's certificate chain and key, PEM.
    pub tls_cert: Option<std::path::PathBuf>,
    pub tls_key: Option<std::path::PathBuf>,
    /// mTLS: robots may authenticate with a client certificate signed by this CA (PEM),
    /// its common name the robot id.
    pub client_ca: Option<std::path::PathBuf>,
    /// Each robot's camera, calibration and obstacle memory are kept here across restarts
    /// (see [`crate::state_dir`]); `None`: nowhere.
    pub state_dir: Option<std::path::PathBuf>,
    /// The fleet: this service as one replica of several (see [`crate::fleet`]).
    pub fleet: crate::fleet::FleetConfig,
    /// Recording every robot's frames and results to MCAP (see [`crate::record`]).
    pub record: crate::record::RecordConfig,
    /// The live Foxglove view's WebSocket address (see [`crate::foxglove_live`]); `None`:
    /// none. It has no authentication: loopback unless `allow_unauthenticated`.
    pub foxglove_addr: Option<SocketAddr>,
    /// The access rule read from `tokens_file`.
    #[serde(skip)]
    pub auth: crate::auth::Auth,
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            // A laptop on the robot's network: listen on every interface.
            grpc_addr: SocketAddr::from(([0, 0, 0, 0], 50051)),
            http_addr: SocketAddr::from(([0, 0, 0, 0], 8080)),
            grpc_health_addr: None,
            workers: 0,
            max_sessions: 32,
            session_idle_s: DEFAULT_SESSION_IDLE_S,
            max_frame_bytes: 16 << 20,
            max_image_pixels: 2048 * 2048,
            pipeline: PipelineConfig::default(),
            zenoh: crate::zenoh_transport::ZenohConfig::default(),
            tokens_file: None,
            allow_unauthenticated: false,
            tls_cert: None,
            tls_key: None,
            client_ca: None,
            state_dir: None,
            fleet: crate::fleet::FleetConfig::default(),
            record: crate::record::RecordConfig::default(),
            foxglove_addr: None,
            auth: crate::auth::Auth::open(),
        }
    }
}

/// Why the service cannot start.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("cannot read config {}", path.display())]
    ReadConfig {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{} is not a valid serve config", path.display())]
    ParseConfig {
        path: std::path::PathBuf,
        #[source]
        source: toml::de::Error,
    },
    #[error("{var}={value:?} is not {expected}")]
    Environment {
        var: &'static str,
        value: String,
        expected: &'static str,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error("max_sessions must be at least 1")]
    MaxSessions,
    #[error("session_idle_s must be 0 or more seconds, not {0}")]
    SessionIdle(f64),
    #[error("max_frame_bytes must be at least 1024, not {0}")]
    MaxFrameBytes(usize),
    #[error("cannot listen for gRPC health checks on {addr}")]
    HealthListen {
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot read the address a listener is bound to")]
    LocalAddr(#[source] std::io::Error),
    #[error("cannot read the tokens")]
    Tokens(#[from] crate::auth::TokensError),
    #[error(
        "{what} would listen on {addr} without authentication: give --tokens TOKENS.toml, listen on loopback, or pass --allow-unauthenticated"
    )]
    Unauthenticated { what: &'static str, addr: String },
    #[error("TLS needs both --tls-cert and --tls-key (and --client-ca needs them)")]
    TlsPair,
    #[error("TLS cannot be set up")]
    Tls(#[from] crate::tls::TlsError),
    #[error("cannot read the Zenoh access control file {}", path.display())]
    ReadAcl {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the state directory cannot be used")]
    StateDir(#[from] crate::state_dir::StateDirError),
    #[error("the pipeline workers cannot start")]
    Workers(#[source] tokio::task::JoinError),
    #[error("Zenoh cannot start")]
    Zenoh(#[from] stereonav_common::zenoh_link::ZenohLinkError),
    #[error("--replica-id needs Zenoh (the fleet runs over it): drop --no-zenoh")]
    FleetWithoutZenoh,
    #[error("recording cannot start")]
    Record(#[from] crate::record::RecordError),
    #[error("the pipeline configuration cannot be written into the recordings")]
    RecordConfig(#[source] toml::ser::Error),
    #[error(
        "the Foxglove view has no authentication: give it a loopback address (127.0.0.1:8765), not {addr}, or pass --allow-unauthenticated"
    )]
    FoxgloveUnauthenticated { addr: SocketAddr },
    #[error("the Foxglove live view cannot start")]
    Foxglove(#[from] crate::foxglove_live::LiveError),
}

/// Reads environment variable `var`, when set and not empty, as a `T`.
fn from_env<T>(var: &'static str, expected: &'static str) -> Result<Option<T>, ServeError>
where
    T: std::str::FromStr,
    T::Err: std::error::Error + Send + Sync + 'static,
{
    let Some(value) = std::env::var(var).ok().filter(|v| !v.is_empty()) else {
        return Ok(None);
    };
    value
        .parse()
        .map(Some)
        .map_err(|e: T::Err| ServeError::Environment {
            var,
            value,
            expected,
            source: Box::new(e),
        })
}

/// Flag overrides of `serve`.
#[derive(Debug, Default, Clone)]
pub struct Overrides {
    pub grpc_addr: Option<SocketAddr>,
    pub http_addr: Option<SocketAddr>,
    pub grpc_health_addr: Option<SocketAddr>,
    pub workers: Option<usize>,
    /// Listen for Zenoh peers on this endpoint (enables Zenoh).
    pub zenoh_endpoint: Option<String>,
    pub no_zenoh: bool,
    /// TOKENS.toml.
    pub tokens: Option<std::path::PathBuf>,
    pub allow_unauthenticated: bool,
    pub tls_cert: Option<std::path::PathBuf>,
    pub tls_key: Option<std::path::PathBuf>,
    pub client_ca: Option<std::path::PathBuf>,
    pub state_dir: Option<std::path::PathBuf>,
    /// Zenoh's access control file (JSON5).
    pub zenoh_acl: Option<std::path::PathBuf>,
    /// This service's id as a fleet replica.
    pub replica_id: Option<String>,
    /// Zenoh's mode, "peer" or "client" (a replica is a client of its routers).
    pub zenoh_mode: Option<String>,
    /// Zenoh routers or peers to connect to.
    pub zenoh_connect: Vec<String>,
    /// Record every robot's frames and results into this folder (MCAP).
    pub record: Option<std::path::PathBuf>,
    /// Serve the live Foxglove view on this address.
    pub foxglove: Option<SocketAddr>,
}

impl ServeConfig {
    /// File (optional), then environment, then flags.
    pub fn load(path: Option<&std::path::Path>, flags: &Overrides) -> Result<Self, ServeError> {
        let mut c = match path {
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|source| ServeError::ReadConfig {
                    path: p.to_owned(),
                    source,
                })?;
                toml::from_str(&text).map_err(|source| ServeError::ParseConfig {
                    path: p.to_owned(),
                    source,
                })?
            }
            None => ServeConfig::default(),
        };
        if let Some(a) = from_env("STEREONAV_GRPC_ADDR", "an address")? {
            c.grpc_addr = a;
        }
        if let Some(a) = from_env("STEREONAV_HTTP_ADDR", "an address")? {
            c.http_addr = a;
        }
        if let Some(n) = from_env("STEREONAV_WORKERS", "a number")? {
            c.workers = n;
        }
        c.grpc_addr = flags.grpc_addr.unwrap_or(c.grpc_addr);
        c.http_addr = flags.http_addr.unwrap_or(c.http_addr);
        c.workers = flags.workers.unwrap_or(c.workers);
        c.grpc_health_addr = flags.grpc_health_addr.or(c.grpc_health_addr);
        if let Some(e) = &flags.zenoh_endpoint {
            c.zenoh.enabled = true;
            c.zenoh.listen = vec![e.clone()];
        }
        if let Some(mode) = &flags.zenoh_mode {
            c.zenoh.enabled = true;
            c.zenoh.mode = mode.clone();
            // A client reaches its routers; it listens only where told to.
            if mode == "client" && flags.zenoh_endpoint.is_none() {
                c.zenoh.listen.clear();
            }
        }
        if !flags.zenoh_connect.is_empty() {
            c.zenoh.enabled = true;
            c.zenoh.connect = flags.zenoh_connect.clone();
        }
        if flags.no_zenoh {
            c.zenoh.enabled = false;
        }
        c.fleet.replica_id = flags.replica_id.clone().or(c.fleet.replica_id);
        if let Some(id) = &c.fleet.replica_id {
            stereonav_common::zenoh_link::check_chunk("replica id", id)?;
            if !c.zenoh.enabled {
                return Err(ServeError::FleetWithoutZenoh);
            }
        }
        if let Some(t) = &flags.tokens {
            c.tokens_file = Some(t.clone());
        }
        c.allow_unauthenticated |= flags.allow_unauthenticated;
        c.tls_cert = flags.tls_cert.clone().or(c.tls_cert);
        c.tls_key = flags.tls_key.clone().or(c.tls_key);
        c.client_ca = flags.client_ca.clone().or(c.client_ca);
        c.state_dir = flags.state_dir.clone().or(c.state_dir);
        c.record.dir = flags.record.clone().or(c.record.dir);
        c.foxglove_addr = flags.foxglove.or(c.foxglove_addr);
        c.zenoh.access_control_file = flags.zenoh_acl.clone().or(c.zenoh.access_control_file);
        c.zenoh_security()?;
        if c.tls_cert.is_some() != c.tls_key.is_some()
            || (c.client_ca.is_some() && c.tls_cert.is_none())
        {
            return Err(ServeError::TlsPair);
        }
        if let Some(t) = &c.tokens_file {
            c.auth = crate::auth::Auth::from_tokens_file(t)?;
        }
        if c.client_ca.is_some() {
            c.auth = std::mem::take(&mut c.auth).with_client_certificates();
        }
        c.secure_listen(flags)?;
        if c.max_sessions == 0 {
            return Err(ServeError::MaxSessions);
        }
        if !(c.session_idle_s.is_finite() && c.session_idle_s >= 0.0) {
            return Err(ServeError::SessionIdle(c.session_idle_s));
        }
        if c.max_frame_bytes < 1024 {
            return Err(ServeError::MaxFrameBytes(c.max_frame_bytes));
        }
        Ok(c)
    }
}

impl ServeConfig {
    /// Zenoh's TLS (from the service's certificate, and mTLS with `client_ca`) and its
    /// access control file's text.
    fn zenoh_security(&mut self) -> Result<(), ServeError> {
        if let (Some(cert), Some(key)) = (&self.tls_cert, &self.tls_key) {
            self.zenoh.tls = Some(stereonav_common::zenoh_link::ZenohTls {
                root_ca: self.client_ca.clone(),
                certificate: Some(cert.clone()),
                private_key: Some(key.clone()),
                mtls: self.client_ca.is_some(),
            });
        }
        if let Some(path) = &self.zenoh.access_control_file {
            let text = std::fs::read_to_string(path).map_err(|source| ServeError::ReadAcl {
                path: path.clone(),
                source,
            })?;
            self.zenoh.access_control = Some(text);
        }
        Ok(())
    }

    /// Whether Zenoh authenticates its peers: every listen endpoint is `tls/`, robots
    /// present certificates the client CA signed, and access control confines them.
    fn zenoh_authenticated(&self) -> bool {
        self.zenoh.tls.as_ref().is_some_and(|t| t.mtls)
            && self.zenoh.access_control.is_some()
            && self.zenoh.listen.iter().all(|e| e.starts_with("tls/"))
    }

    /// The TLS files, when TLS is on.
    pub fn tls(&self) -> Option<crate::tls::TlsFiles> {
        Some(crate::tls::TlsFiles {
            cert: self.tls_cert.clone()?,
            key: self.tls_key.clone()?,
            client_ca: self.client_ca.clone(),
        })
    }

    /// Secure by default: without authentication the service listens on loopback only.
    /// The built-in any-interface addresses move to loopback (and it is logged); another
    /// address that is not loopback, or one given as a flag or in the environment, is an
    /// error unless `allow_unauthenticated`. Zenoh has no tokens: its listen endpoints are held
    /// to loopback unless it authenticates (see [`Self::zenoh_authenticated`]).
    fn secure_listen(&mut self, flags: &Overrides) -> Result<(), ServeError> {
        if self.allow_unauthenticated {
            return Ok(());
        }
        let defaults = ServeConfig::default();
        if !self.auth.enabled() {
            let env_set = |k: &str| std::env::var(k).is_ok_and(|v| !v.is_empty());
            let explicit_grpc = flags.grpc_addr.is_some() || env_set("STEREONAV_GRPC_ADDR");
            let explicit_http = flags.http_addr.is_some() || env_set("STEREONAV_HTTP_ADDR");
            loopback_or(
                &mut self.grpc_addr,
                defaults.grpc_addr,
                explicit_grpc,
                "gRPC",
            )?;
            loopback_or(
                &mut self.http_addr,
                defaults.http_addr,
                explicit_http,
                "REST",
            )?;
        }
        if let Some(addr) = self.foxglove_addr
            && !addr.ip().is_loopback()
        {
            // Foxglove's protocol has no authentication of its own, tokens or not.
            return Err(ServeError::FoxgloveUnauthenticated { addr });
        }
        if self.zenoh.enabled && !self.zenoh_authenticated() {
            for endpoint in &mut self.zenoh.listen {
                if defaults.zenoh.listen.contains(endpoint) && flags.zenoh_endpoint.is_none() {
                    *endpoint = endpoint.replace("0.0.0.0", "127.0.0.1");
                    tracing::warn!(%endpoint, "Zenoh frames are not authenticated: listening on loopback only (tls/ endpoints with --client-ca and --zenoh-acl, or --allow-unauthenticated, to listen wider)");
                } else if !zenoh_endpoint_is_loopback(endpoint) {
                    return Err(ServeError::Unauthenticated {
                        what: "Zenoh",
                        addr: endpoint.clone(),
                    });
                }
            }
        }
        Ok(())
    }
}

/// Keeps `addr` when it is loopback; moves the built-in default to loopback; refuses any
/// other address.
fn loopback_or(
    addr: &mut SocketAddr,
    default: SocketAddr,
    explicit: bool,
    what: &'static str,
) -> Result<(), ServeError> {
    if addr.ip().is_loopback() {
        return Ok(());
    }
    if *addr == default && !explicit {
        addr.set_ip(std::net::Ipv4Addr::LOCALHOST.into());
        tracing::warn!(%addr, transport = what, "no authentication configured: listening on loopback only (give --tokens TOKENS.toml, or --allow-unauthenticated)");
        return Ok(());
    }
    Err(ServeError::Unauthenticated {
        what,
        addr: addr.to_string(),
    })
}

/// Whether a Zenoh endpoint (`tcp/HOST:PORT`) names a loopback address.
fn zenoh_endpoint_is_loopback(endpoint: &str) -> bool {
    let address = endpoint.split_once('/').map_or(endpoint, |(_, a)| a);
    address
        .parse::<SocketAddr>()
        .is_ok_and(|a| a.ip().is_loopback())
        || address.starts_with("localhost:")
}

/// The worker threads for a configured count: 0 means one per core.
fn worker_count(configured: usize) -> usize {
    if configured == 0 {
        std::thread::available_parallelism().map_or(2, |n| n.get())
    } else {
        configured
    }
}

/// Serves gRPC on `grpc` and REST on `http` until `shutdown` resolves, then finishes the
/// frames in flight (at most [`SHUTDOWN_GRACE`]).
pub async fn run(
    grpc: tokio::net::TcpListener,
    http: tokio::net::TcpListener,
    mut config: ServeConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    config.workers = worker_count(config.workers);
    let state_dir = config
        .state_dir
        .as_deref()
        .map(crate::state_dir::StateDir::open)
        .transpose()?;
    let (publish_state, fleet) = match &config.fleet.replica_id {
        Some(id) => {
            let (publish, states) = crate::fleet::state_queue();
            let setup = crate::zenoh_transport::FleetSetup {
                replica_id: id.clone(),
                config: config.fleet.clone(),
                states,
            };
            (Some(publish), Some(setup))
        }
        None => (None, None),
    };
    let info = crate::record::RecordingInfo {
        replica_id: config.fleet.replica_id.clone().unwrap_or_default(),
        pipeline_toml: toml::to_string(&config.pipeline).map_err(ServeError::RecordConfig)?,
    };
    let (recorder, recorder_thread) = match crate::record::Recorder::start(&config.record, info)? {
        Some((recorder, thread)) => (Some(recorder), Some(thread)),
        None => (None, None),
    };
    let live = match config.foxglove_addr {
        Some(addr) => Some(crate::foxglove_live::LiveView::start(addr).await?),
        None => None,
    };
    let console = std::sync::Arc::new(crate::console::Console::default());
    let engine_config = EngineConfig {
        workers: config.workers,
        max_sessions: config.max_sessions,
        session_idle: std::time::Duration::from_secs_f64(config.session_idle_s),
        max_image_pixels: config.max_image_pixels,
        pipeline: config.pipeline.clone(),
        state_dir,
        replica_id: config.fleet.replica_id.clone().unwrap_or_default(),
        publish_state,
        recorder: recorder.clone(),
        live: live.clone(),
        console: Some(console.clone()),
    };
    // Reading the saved robot states is file work: off the async runtime.
    let (engine, workers) = tokio::task::spawn_blocking(move || Engine::start(engine_config))
        .await
        .map_err(ServeError::Workers)?;
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter
        .set_serving::<PerceptionServer<PerceptionService>>()
        .await;
    let auth = std::sync::Arc::new(config.auth.clone());
    let grpc_addr = grpc.local_addr().map_err(ServeError::LocalAddr)?;
    let http_addr = http.local_addr().map_err(ServeError::LocalAddr)?;
    // Zenoh first: it is the transport that can fail to start (a listen port in use).
    let zenoh = if config.zenoh.enabled {
        Some(
            crate::zenoh_transport::ZenohService::start(engine.clone(), &config.zenoh, fleet)
                .await?,
        )
    } else {
        None
    };
    let fleet = zenoh
        .as_ref()
        .and_then(crate::zenoh_transport::ZenohService::fleet);
    let perception = PerceptionServer::new(PerceptionService::new(
        engine.clone(),
        auth.clone(),
        fleet.clone(),
    ))
    .max_decoding_message_size(config.max_frame_bytes)
    .max_encoding_message_size(config.max_frame_bytes);
    let tls = config.tls();
    let mut grpc_builder = tonic::transport::Server::builder();
    if let Some(files) = &tls {
        grpc_builder = grpc_builder
            .tls_config(crate::tls::grpc_config(files)?)
            .map_err(crate::tls::TlsError::from)?;
    }
    let mut grpc_stop = stop_rx.clone();
    let grpc_task = tokio::spawn(supervised(
        engine.clone(),
        "gRPC",
        stop_rx.clone(),
        grpc_builder
            .http2_keepalive_interval(Some(KEEPALIVE))
            .http2_keepalive_timeout(Some(KEEPALIVE))
            .max_frame_size(Some(HTTP2_MAX_FRAME_BYTES))
            .add_service(health_service.clone())
            .add_service(perception)
            .serve_with_incoming_shutdown(
                no_delay(tokio_stream::wrappers::TcpListenerStream::new(grpc)),
                async move {
                    let _ = grpc_stop.wait_for(|s| *s).await;
                },
            ),
    ));
    // The plaintext health port: `grpc.health.v1.Health` alone.
    let health_task = match config.grpc_health_addr {
        Some(addr) => {
            let listener = tokio::net::TcpListener::bind(addr)
                .await
                .map_err(|source| ServeError::HealthListen { addr, source })?;
            let mut health_stop = stop_rx.clone();
            Some(tokio::spawn(supervised(
                engine.clone(),
                "gRPC health",
                stop_rx.clone(),
                tonic::transport::Server::builder()
                    .add_service(health_service.clone())
                    .serve_with_incoming_shutdown(
                        tokio_stream::wrappers::TcpListenerStream::new(listener),
                        async move {
                            let _ = health_stop.wait_for(|s| *s).await;
                        },
                    ),
            )))
        }
        None => None,
    };
    let mut http_stop = stop_rx.clone();
    let http_shutdown = async move {
        let _ = http_stop.wait_for(|s| *s).await;
    };
    let router = crate::rest::router(engine.clone(), auth.clone(), fleet);
    let http_task = match &tls {
        Some(files) => {
            let listener = crate::tls::TlsListener::new(http, crate::tls::rest_config(files)?)
                .map_err(ServeError::LocalAddr)?;
            tokio::spawn(supervised(
                engine.clone(),
                "REST",
                stop_rx.clone(),
                axum::serve(listener, router)
                    .with_graceful_shutdown(http_shutdown)
                    .into_future(),
            ))
        }
        None => tokio::spawn(supervised(
            engine.clone(),
            "REST",
            stop_rx.clone(),
            axum::serve(
                axum::serve::ListenerExt::tap_io(http, |tcp| set_no_delay(tcp)),
                router,
            )
            .with_graceful_shutdown(http_shutdown)
            .into_future(),
        )),
    };
    let zenoh_task = zenoh.map(|z| {
        tokio::spawn(supervised(
            engine.clone(),
            "Zenoh",
            stop_rx.clone(),
            z.serve(stop_rx.clone()),
        ))
    });
    let (scheme, tls_note) = if tls.is_some() {
        ("https", " (TLS)")
    } else {
        ("http", "")
    };
    eprintln!(
        "stereonav serve: gRPC on {grpc_addr}{tls_note}, REST on {scheme}://{http_addr}, {} workers",
        config.workers
    );
    if let Some(live) = &live {
        eprintln!("stereonav serve: Foxglove view on ws://{}", live.addr());
    }
    shutdown.await;
    tracing::info!("shutting down: finishing the frames in flight");
    if let Some(live) = &live {
        live.stop();
    }
    console.stop();
    engine.shutdown();
    health_reporter
        .set_not_serving::<PerceptionServer<PerceptionService>>()
        .await;
    let _ = stop_tx.send(true);
    let finish = async {
        let _ = grpc_task.await;
        let _ = http_task.await;
        if let Some(t) = zenoh_task {
            let _ = t.await;
        }
        if let Some(t) = health_task {
            let _ = t.await;
        }
    };
    if tokio::time::timeout(SHUTDOWN_GRACE, finish).await.is_err() {
        tracing::warn!(grace = ?SHUTDOWN_GRACE, "streams still open after the grace period, exiting");
    }
    // Workers exit once the engine's queue is closed and their frame is done; wait for
    // them within what is left of the grace period, then save every robot's state.
    let joined = tokio::task::spawn_blocking(move || {
        for w in workers {
            let _ = w.join();
        }
        engine.save_all();
        // Every turn is in by now: the recordings get their summaries.
        if let (Some(recorder), Some(thread)) = (recorder, recorder_thread) {
            recorder.stop();
            let _ = thread.join();
        }
    });
    let _ = tokio::time::timeout(SHUTDOWN_GRACE, joined).await;
    Ok(())
}

/// The largest HTTP/2 frame the service lets a client send, bytes (the protocol's default
/// is 16 KiB, its limit 16 MiB). At 16 KiB a 600 KB raw frame came as 38 DATA frames, each
/// taken on its own by both ends' HTTP/2 tasks; with 1 MiB it comes in one or two. Measured (one
/// robot at 2 Hz, raw 640×480, loopback, "outside the pipeline" p50, two runs each): unary
/// 2.34, 3.45 → 1.75, 1.71 ms, stream 2.06, 2.36 → 1.42, 1.59 ms (docs/BENCHMARKS.md).
/// Larger receive windows on top did not help.
const HTTP2_MAX_FRAME_BYTES: u32 = 1 << 20;

/// The accepted gRPC connections with `TCP_NODELAY` (see [`set_no_delay`]). tonic's own
/// `tcp_nodelay` applies only to listeners it binds itself, not to an incoming stream.
fn no_delay(
    incoming: tokio_stream::wrappers::TcpListenerStream,
) -> impl tokio_stream::Stream<Item = std::io::Result<tokio::net::TcpStream>> {
    use tokio_stream::StreamExt as _;
    incoming.map(|accepted| accepted.inspect(set_no_delay))
}

/// Sets `TCP_NODELAY` on an accepted connection: without it an answer written as two
/// segments (HTTP/2 data, then trailers) waits for the peer's delayed ACK, 40 ms on Linux,
/// before its second part leaves (issue 16: a `GetCalibration` took 44 ms, not 0.2).
pub fn set_no_delay(tcp: &tokio::net::TcpStream) {
    if let Err(e) = tcp.set_nodelay(true) {
        tracing::debug!(error = %e, "cannot set TCP_NODELAY on a connection");
    }
}

/// Runs a transport; when it ends before the service stops (an error, or a server task
/// that returned), the service is marked not ready (`/readyz` 503) and it is logged.
async fn supervised<E>(
    engine: Engine,
    name: &'static str,
    stop: tokio::sync::watch::Receiver<bool>,
    transport: impl Future<Output = Result<(), E>>,
) where
    E: std::error::Error + 'static,
{
    let result = transport.await;
    let stopping = *stop.borrow();
    match result {
        Err(e) => {
            tracing::error!(transport = name, error = %crate::error_chain(&e), "transport failed");
        }
        Ok(()) if stopping => return,
        Ok(()) => tracing::error!(transport = name, "transport stopped by itself"),
    }
    if !stopping {
        engine.transport_down(name);
    }
}

/// SIGTERM or Ctrl-C.
pub use stereonav_common::signal::shutdown_signal;
