//! The REST adapter (axum): health, sessions, calibration, Prometheus metrics, and the web
//! console (`GET /`, its event stream and pictures: see [`crate::console`]). JSON field
//! names follow the CLI contract; angles in degrees.
//!
//! In a fleet (`serve --replica-id`) any replica answers for the whole fleet: `/v1/robots`
//! lists every robot with its `owner`, `/v1/replicas` the membership with each replica's
//! load, and a robot's calibration and reset are asked of its owner over Zenoh.

use crate::auth::{Action, Auth, Denied};
use crate::fleet::{FleetHandle, ForwardError};
use crate::sessions::{Engine, SessionInfo};
use axum::Json;
use axum::Router;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use serde_json::{Value, json};
use std::sync::Arc;
use stereonav_pipeline::pipeline::CalibrationReport;

/// What the handlers share.
#[derive(Debug, Clone)]
struct Rest {
    engine: Engine,
    auth: Arc<Auth>,
    fleet: Option<FleetHandle>,
}

/// The REST routes over `engine`; every route but `/healthz` and `/readyz` (open for
/// probes) asks `auth`.
pub fn router(engine: Engine, auth: Arc<Auth>, fleet: Option<FleetHandle>) -> Router {
    Router::new()
        .route("/", get(console_page))
        .route("/console.js", get(console_script))
        .route("/v1/console/events", get(console_events))
        .route("/v1/robots/{id}/view.png", get(robot_view))
        .route("/healthz", get(|| async { "ok\n" }))
        .route("/readyz", get(readyz))
        .route("/v1/robots", get(robots))
        .route("/v1/replicas", get(replicas))
        .route("/v1/robots/{id}/calibration", get(calibration))
        .route("/v1/robots/{id}/calibration/reset", post(reset))
        .route("/metrics", get(metrics))
        .with_state(Rest {
            engine,
            auth,
            fleet,
        })
}

/// `Err` with the 401 or 403 answer when the caller may not do `action`.
fn allow(rest: &Rest, headers: &HeaderMap, action: Action<'_>) -> Result<(), Response> {
    let authorization = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok());
    rest.auth.check(authorization, action).map_err(|d| {
        let body = Json(json!({ "error": d.to_string() }));
        match d {
            Denied::Unauthenticated(_) => (
                StatusCode::UNAUTHORIZED,
                [(header::WWW_AUTHENTICATE, "Bearer")],
                body,
            )
                .into_response(),
            Denied::Forbidden { .. } => (StatusCode::FORBIDDEN, body).into_response(),
        }
    })
}

async fn readyz(State(Rest { engine, .. }): State<Rest>) -> Response {
    match engine.not_ready_reason() {
        None => (StatusCode::OK, "ready\n").into_response(),
        Some(why) => (StatusCode::SERVICE_UNAVAILABLE, format!("{why}\n")).into_response(),
    }
}

/// A calibration as RESULT.json's `calibration` gives it (the same keys, rounding and
/// units).
fn calibration_json(c: &CalibrationReport) -> Value {
    serde_json::to_value(c.clone().rounded()).unwrap_or(Value::Null)
}

fn robot_json(s: &SessionInfo) -> Value {
    json!({
        "robot_id": s.robot_id,
        "frames": s.frames,
        "errors": s.errors,
        "dropped_frames": s.dropped,
        "last_sequence": s.last_sequence,
        "last_frame_age_s": s.last_frame_age_s,
        "rate_hz": s.rate_hz,
        "calibration": s.current.as_ref().map(calibration_json),
    })
}

fn calibration_state_json(s: &SessionInfo) -> Value {
    json!({
        "robot_id": s.robot_id,
        "source": s.source,
        "current": s.current.as_ref().map(calibration_json),
        "history": s.history.iter().map(|e| json!({
            "time_ns": e.time_ns,
            "calibration": calibration_json(&e.calibration),
        })).collect::<Vec<_>>(),
    })
}

async fn robots(State(rest): State<Rest>, headers: HeaderMap) -> Response {
    if let Err(refused) = allow(&rest, &headers, Action::ReadAll) {
        return refused;
    }
    Json(robots_body(&rest)).into_response()
}

/// `/v1/robots`'s body: every robot held here, or in a fleet every robot of the fleet.
fn robots_body(rest: &Rest) -> Value {
    let sessions = rest.engine.sessions();
    let Some(fleet) = &rest.fleet else {
        let robots: Vec<Value> = sessions.iter().map(robot_json).collect();
        return json!({ "robots": robots });
    };
    // Every robot of the fleet (a token alive) or held here, with its owner; the figures
    // of those held here.
    let membership = fleet.view.membership();
    let mut ids: std::collections::BTreeSet<&str> =
        membership.robots.iter().map(String::as_str).collect();
    ids.extend(sessions.iter().map(|s| s.robot_id.as_str()));
    let robots: Vec<Value> = ids
        .into_iter()
        .map(|id| {
            let mut v = sessions
                .iter()
                .find(|s| s.robot_id == id)
                .map_or_else(|| json!({ "robot_id": id }), robot_json);
            v["owner"] = json!(membership.owner(id));
            v["streaming"] = json!(membership.robots.contains(id));
            v
        })
        .collect();
    json!({ "replica_id": fleet.view.replica_id, "robots": robots })
}

/// What the console's page and script may load: only this origin (the pictures as blobs
/// fetched from it); no inline script.
const CONSOLE_POLICY: &str = "default-src 'none'; script-src 'self'; connect-src 'self'; \
img-src 'self' blob: data:; style-src 'unsafe-inline'; base-uri 'none'; form-action 'none'; \
frame-ancestors 'none'";

/// The web console's page: open, as it holds no data (every request it makes asks).
async fn console_page() -> Response {
    (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (header::CONTENT_SECURITY_POLICY, CONSOLE_POLICY),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        crate::console::PAGE,
    )
        .into_response()
}

async fn console_script() -> Response {
    (
        [
            (header::CONTENT_TYPE, "text/javascript; charset=utf-8"),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        crate::console::SCRIPT,
    )
        .into_response()
}

fn not_here(what: String) -> Response {
    (StatusCode::NOT_FOUND, Json(json!({ "error": what }))).into_response()
}

/// A robot's newest console picture (PNG), drawn while a console watches.
async fn robot_view(
    State(rest): State<Rest>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> Response {
    if let Err(refused) = allow(&rest, &headers, Action::ReadRobot(&id)) {
        return refused;
    }
    if let Some(fleet) = FleetHandle::elsewhere(rest.fleet.as_ref(), &id) {
        return match fleet.ingress.view(&id).await {
            Ok((sequence, png)) => picture_response(sequence, png),
            Err(ForwardError::Refused { message, .. }) => not_here(message),
            Err(e) => (
                StatusCode::BAD_GATEWAY,
                Json(json!({ "error": crate::error_chain(&e) })),
            )
                .into_response(),
        };
    }
    match rest.engine.console().and_then(|c| c.view(&id)) {
        Some(view) => picture_response(view.sequence, view.png.as_ref().clone()),
        None => not_here(format!("no picture of robot {id} yet")),
    }
}

fn picture_response(sequence: u64, png: Vec<u8>) -> Response {
    (
        [
            (header::CONTENT_TYPE, "image/png".to_owned()),
            (header::CACHE_CONTROL, "no-store".to_owned()),
            (
                header::HeaderName::from_static("x-stereonav-sequence"),
                sequence.to_string(),
            ),
        ],
        png,
    )
        .into_response()
}

/// The console's server-sent events: `view` (a robot's new picture; first one per robot
/// with a picture) and `robots` (the list, every [`crate::console::ROBOTS_INTERVAL`]).
/// Pictures are drawn while at least one stream is open.
async fn console_events(State(rest): State<Rest>, headers: HeaderMap) -> Response {
    use axum::response::sse::{Event, KeepAlive, Sse};
    if let Err(refused) = allow(&rest, &headers, Action::ReadAll) {
        return refused;
    }
    let Some(console) = rest.engine.console().cloned() else {
        return not_here("this service draws no console pictures".to_owned());
    };
    // Bounded: a page that reads slowly holds this task up, and the notices it missed
    // meanwhile are skipped (`Lagged`): it fetches only the newest picture anyway.
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<Event, std::convert::Infallible>>(8);
    let (watching, mut notices) = console.watch();
    let view = |n: &Value| Event::default().event("view").data(n.to_string());
    tokio::spawn(async move {
        let _watching = watching;
        for n in console.latest_notices() {
            if tx.send(Ok(view(&n))).await.is_err() {
                return;
            }
        }
        let mut tick = tokio::time::interval(crate::console::ROBOTS_INTERVAL);
        loop {
            let event = tokio::select! {
                _ = tick.tick() => Event::default().event("robots").data(robots_body(&rest).to_string()),
                n = notices.recv() => match n {
                    Ok(n) => view(&n),
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => continue,
                    Err(tokio::sync::broadcast::error::RecvError::Closed) => return,
                },
                () = tx.closed() => return,
                () = console.stopped() => return,
            };
            if tx.send(Ok(event)).await.is_err() {
                return;
            }
        }
    });
    Sse::new(tokio_stream::wrappers::ReceiverStream::new(rx))
        .keep_alive(KeepAlive::default())
        .into_response()
}

/// The fleet's replicas with their load (404 outside a fleet).
async fn replicas(State(rest): State<Rest>, headers: HeaderMap) -> Response {
    if let Err(refused) = allow(&rest, &headers, Action::ReadAll) {
        return refused;
    }
    let Some(fleet) = &rest.fleet else {
        return (
            StatusCode::NOT_FOUND,
            Json(json!({ "error": "this service is not part of a fleet (no --replica-id)" })),
        )
            .into_response();
    };
    let membership = fleet.view.membership();
    let replicas: Vec<Value> = membership
        .replicas
        .iter()
        .map(|(id, load)| {
            let owned = membership
                .robots
                .iter()
                .filter(|r| membership.owner(r) == Some(id.as_str()))
                .count();
            json!({ "replica_id": id, "robots_owned": owned, "load": load })
        })
        .collect();
    Json(json!({ "replica_id": fleet.view.replica_id, "replicas": replicas })).into_response()
}

/// A robot's calibration state as its owner answered it, in the JSON of
/// [`calibration_state_json`].
fn wire_calibration_json(s: &stereonav_proto::pb::CalibrationState) -> Value {
    let report = |c: &Option<stereonav_proto::pb::Calibration>| {
        c.as_ref()
            .and_then(|c| stereonav_proto::calibration_report(c).ok())
            .map(|r| calibration_json(&r))
    };
    json!({
        "robot_id": s.robot_id,
        "source": s.source,
        "current": report(&s.current),
        "history": s.history.iter().map(|e| json!({
            "time_ns": e.time_ns,
            "calibration": report(&e.calibration),
        })).collect::<Vec<_>>(),
    })
}

/// The owner's answer, or why there is none.
fn forwarded(
    answer: Result<stereonav_proto::pb::CalibrationState, ForwardError>,
    id: &str,
) -> Response {
    match answer {
        Ok(s) => Json(wire_calibration_json(&s)).into_response(),
        Err(ForwardError::Refused { .. }) => not_found(id),
        Err(e) => (
            StatusCode::BAD_GATEWAY,
            Json(json!({ "error": crate::error_chain(&e) })),
        )
            .into_response(),
    }
}

fn not_found(id: &str) -> Response {
    not_here(format!("no session for robot {id:?}"))
}

async fn calibration(
    State(rest): State<Rest>,
    headers: HeaderMap,
    Path(id): Path<String>,
) -> Response {
    if let Err(refused) = allow(&rest, &headers, Action::ReadRobot(&id)) {
        return refused;
    }
    if let Some(fleet) = FleetHandle::elsewhere(rest.fleet.as_ref(), &id) {
        return forwarded(fleet.ingress.calibration(&id).await, &id);
    }
    match rest.engine.session(&id) {
        Some(s) => Json(calibration_state_json(&s)).into_response(),
        None => not_found(&id),
    }
}

async fn reset(State(rest): State<Rest>, headers: HeaderMap, Path(id): Path<String>) -> Response {
    if let Err(refused) = allow(&rest, &headers, Action::Reset) {
        return refused;
    }
    if let Some(fleet) = FleetHandle::elsewhere(rest.fleet.as_ref(), &id) {
        return forwarded(fleet.ingress.reset(&id).await, &id);
    }
    match rest.engine.reset_calibration(&id) {
        Some(s) => Json(calibration_state_json(&s)).into_response(),
        None => not_found(&id),
    }
}

async fn metrics(State(rest): State<Rest>, headers: HeaderMap) -> Response {
    if let Err(refused) = allow(&rest, &headers, Action::ReadAll) {
        return refused;
    }
    let engine = &rest.engine;
    let text = engine.metrics().render(&engine.robot_samples());
    ([(header::CONTENT_TYPE, crate::metrics::CONTENT_TYPE)], text).into_response()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sessions::{EngineConfig, testing};
    use axum::body::Body;
    use axum::http::Request;
    use http_body_util::BodyExt as _;
    use std::time::Duration;
    use stereonav_pipeline::PipelineConfig;
    use tower::ServiceExt as _;

    type TestResult = Result<(), Box<dyn std::error::Error>>;

    fn engine() -> Engine {
        Engine::start(engine_config()).0
    }

    fn engine_config() -> EngineConfig {
        EngineConfig {
            workers: 1,
            max_sessions: 4,
            session_idle: Duration::from_secs(60),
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

    fn engine_with_console() -> Engine {
        Engine::start(EngineConfig {
            console: Some(Arc::new(crate::console::Console::default())),
            ..engine_config()
        })
        .0
    }

    /// A TOKENS.toml text with an operator token `ops-secret` and a robot token
    /// `robot-secret` for `scout-1`.
    fn tokens() -> Result<Auth, Box<dyn std::error::Error>> {
        let digest = crate::auth::token_digest;
        let text = format!(
            "[[token]]\nname = \"ops\"\nrole = \"operator\"\nsha256 = \"{}\"\n\n\
             [[token]]\nname = \"scout\"\nrole = \"robot\"\nrobot_id = \"scout-1\"\nsha256 = \"{}\"\n",
            digest("ops-secret"),
            digest("robot-secret")
        );
        Ok(Auth::from_tokens_text(
            &text,
            std::path::Path::new("TOKENS.toml"),
        )?)
    }

    /// The console's page and script come from the binary, open (they hold no data), with
    /// a policy that allows only this origin; its events and pictures ask for the operator
    /// role when auth is on.
    #[tokio::test]
    async fn the_console_page_is_open_and_its_data_asks_for_the_operator() -> TestResult {
        let e = engine_with_console();
        let auth = Arc::new(tokens()?);
        let send = |uri: &str, token: Option<&str>| {
            let mut request = Request::builder().uri(uri);
            if let Some(t) = token {
                request = request.header(header::AUTHORIZATION, format!("Bearer {t}"));
            }
            let app = router(e.clone(), auth.clone(), None);
            async move {
                Ok::<_, Box<dyn std::error::Error>>(
                    app.oneshot(request.body(Body::empty())?).await?,
                )
            }
        };
        let page = send("/", None).await?;
        assert_eq!(page.status(), StatusCode::OK);
        let policy = page
            .headers()
            .get(header::CONTENT_SECURITY_POLICY)
            .ok_or("no policy")?
            .to_str()?
            .to_owned();
        assert!(policy.contains("script-src 'self'"), "{policy}");
        let body = page.into_body().collect().await?.to_bytes();
        assert!(std::str::from_utf8(&body)?.contains("<script src=\"/console.js\">"));
        let script = send("/console.js", None).await?;
        assert_eq!(script.status(), StatusCode::OK);
        for (token, status) in [
            (None, StatusCode::UNAUTHORIZED),
            (Some("robot-secret"), StatusCode::FORBIDDEN),
        ] {
            assert_eq!(send("/v1/console/events", token).await?.status(), status);
        }
        assert_eq!(
            send("/v1/robots/scout-1/view.png", None).await?.status(),
            StatusCode::UNAUTHORIZED
        );
        let events = send("/v1/console/events", Some("ops-secret")).await?;
        assert_eq!(events.status(), StatusCode::OK);
        Ok(())
    }

    /// While an event stream is open, a robot's frame is drawn: its picture is served as
    /// a PNG and announced on the stream; once the stream is gone nothing is drawn.
    #[tokio::test]
    async fn an_open_console_gets_each_robots_picture() -> TestResult {
        let e = engine_with_console();
        let console = e.console().ok_or("no console")?.clone();
        let app = router(e.clone(), Arc::new(Auth::open()), None);
        let (status, _, _) = call(&e, "GET", "/v1/robots/scout-1/view.png").await?;
        assert_eq!(status, StatusCode::NOT_FOUND);
        let events = app
            .clone()
            .oneshot(
                Request::builder()
                    .uri("/v1/console/events")
                    .body(Body::empty())?,
            )
            .await?;
        assert_eq!(
            events
                .headers()
                .get(header::CONTENT_TYPE)
                .ok_or("no type")?,
            "text/event-stream"
        );
        let mut body = events.into_body();
        // The first robot list arrives at once.
        let first = tokio::time::timeout(Duration::from_secs(5), body.frame())
            .await?
            .ok_or("stream ended")??;
        let text = String::from_utf8(first.into_data().map_err(|_| "not data")?.to_vec())?;
        assert!(text.starts_with("event: robots"), "{text}");
        assert!(console.watched());
        e.submit(testing::frame("scout-1", 1)?).await??;
        let mut seen = String::new();
        while !seen.contains("event: view") {
            let f = tokio::time::timeout(Duration::from_secs(5), body.frame())
                .await?
                .ok_or("stream ended")??;
            if let Ok(data) = f.into_data() {
                seen.push_str(std::str::from_utf8(&data)?);
            }
        }
        assert!(seen.contains(r#""robot_id":"scout-1""#), "{seen}");
        assert!(seen.contains(r#""sequence":1"#), "{seen}");
        let response = app
            .oneshot(
                Request::builder()
                    .uri("/v1/robots/scout-1/view.png")
                    .body(Body::empty())?,
            )
            .await?;
        assert_eq!(response.status(), StatusCode::OK);
        assert_eq!(
            response
                .headers()
                .get("x-stereonav-sequence")
                .ok_or("no sequence")?,
            "1"
        );
        let png = response.into_body().collect().await?.to_bytes();
        assert!(png.starts_with(b"\x89PNG"));
        drop(body);
        // The stream's task sees the body gone at its next send or check.
        let deadline = std::time::Instant::now() + Duration::from_secs(5);
        while console.watched() && std::time::Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        assert!(!console.watched(), "still watched after the stream closed");
        Ok(())
    }

    /// One request through the router, no socket: (status, content type, body).
    async fn call(
        engine: &Engine,
        method: &str,
        uri: &str,
    ) -> Result<(StatusCode, String, String), Box<dyn std::error::Error>> {
        let request = Request::builder()
            .method(method)
            .uri(uri)
            .body(Body::empty())?;
        let response = router(engine.clone(), Arc::new(Auth::open()), None)
            .oneshot(request)
            .await?;
        let status = response.status();
        let content_type = response
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .unwrap_or_default()
            .to_owned();
        let body = response.into_body().collect().await?.to_bytes();
        Ok((status, content_type, String::from_utf8(body.to_vec())?))
    }

    #[tokio::test]
    async fn health_and_readiness_follow_the_engine() -> TestResult {
        let e = engine();
        assert_eq!(call(&e, "GET", "/healthz").await?.0, StatusCode::OK);
        assert_eq!(call(&e, "GET", "/readyz").await?.0, StatusCode::OK);
        e.shutdown();
        let (status, _, body) = call(&e, "GET", "/readyz").await?;
        assert_eq!(status, StatusCode::SERVICE_UNAVAILABLE);
        assert_eq!(body, "shutting down\n");
        Ok(())
    }

    #[tokio::test]
    async fn a_dead_transport_makes_the_service_unready() -> TestResult {
        let e = engine();
        e.transport_down("Zenoh");
        let (status, _, body) = call(&e, "GET", "/readyz").await?;
        assert_eq!(status, StatusCode::SERVICE_UNAVAILABLE);
        assert_eq!(body, "transport down: Zenoh\n");
        // Liveness is not readiness: the process is alive.
        assert_eq!(call(&e, "GET", "/healthz").await?.0, StatusCode::OK);
        Ok(())
    }

    #[tokio::test]
    async fn an_unknown_robot_is_404_with_a_json_error() -> TestResult {
        let e = engine();
        let (status, content_type, body) = call(&e, "GET", "/v1/robots/ghost/calibration").await?;
        assert_eq!(status, StatusCode::NOT_FOUND);
        assert_eq!(content_type, "application/json");
        let v: Value = serde_json::from_str(&body)?;
        assert_eq!(v["error"], "no session for robot \"ghost\"");
        let (status, _, _) = call(&e, "POST", "/v1/robots/ghost/calibration/reset").await?;
        assert_eq!(status, StatusCode::NOT_FOUND);
        // GET on the reset route is not allowed.
        let (status, _, _) = call(&e, "GET", "/v1/robots/ghost/calibration/reset").await?;
        assert_eq!(status, StatusCode::METHOD_NOT_ALLOWED);
        Ok(())
    }

    #[tokio::test]
    async fn a_robot_reports_its_calibration_as_result_json_does_and_in_metrics() -> TestResult {
        let e = engine();
        for seq in 1..=2 {
            e.submit(testing::frame("scout-1", seq)?).await??;
        }
        let (status, _, body) = call(&e, "GET", "/v1/robots").await?;
        assert_eq!(status, StatusCode::OK);
        let v: Value = serde_json::from_str(&body)?;
        let robot = &v["robots"][0];
        assert_eq!(robot["robot_id"], "scout-1");
        assert_eq!(robot["frames"], 2);
        assert_eq!(robot["last_sequence"], 2);
        // The calibration has RESULT.json's keys (the nominal mount is in use).
        let c = &robot["calibration"];
        assert!(c["accepted"].is_boolean(), "{c}");
        assert!(c["confirmed"].is_boolean(), "{c}");
        assert!(c.get("inliers").is_some(), "{c}");
        let (_, _, body) = call(&e, "GET", "/v1/robots/scout-1/calibration").await?;
        let v: Value = serde_json::from_str(&body)?;
        assert_eq!(v["source"], "nominal");
        assert_eq!(v["history"].as_array().map(Vec::len), Some(2));
        let (_, _, body) = call(&e, "POST", "/v1/robots/scout-1/calibration/reset").await?;
        let v: Value = serde_json::from_str(&body)?;
        assert_eq!(v["history"][2]["calibration"]["reason"], "reset");
        let (status, content_type, text) = call(&e, "GET", "/metrics").await?;
        assert_eq!(status, StatusCode::OK);
        assert!(
            content_type.starts_with("application/openmetrics-text"),
            "{content_type}"
        );
        assert!(text.contains("stereonav_frames_total 2"), "{text}");
        assert!(
            text.contains("stereonav_robot_frames{robot=\"scout-1\"} 2"),
            "{text}"
        );
        assert!(text.contains("stereonav_sessions 1"), "{text}");
        Ok(())
    }
}
