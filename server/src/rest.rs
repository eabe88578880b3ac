//! The REST adapter (axum): health, sessions, calibration, Prometheus metrics. JSON field
//! names follow the CLI contract; angles in degrees.

use crate::sessions::{Engine, SessionInfo};
use axum::Json;
use axum::Router;
use axum::extract::{Path, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use serde_json::{Value, json};

/// The REST routes over `engine`.
pub fn router(engine: Engine) -> Router {
    Router::new()
        .route("/healthz", get(|| async { "ok\n" }))
        .route("/readyz", get(readyz))
        .route("/v1/robots", get(robots))
        .route("/v1/robots/{id}/calibration", get(calibration))
        .route("/v1/robots/{id}/calibration/reset", post(reset))
        .route("/metrics", get(metrics))
        .with_state(engine)
}

async fn readyz(State(engine): State<Engine>) -> Response {
    if engine.ready() {
        (StatusCode::OK, "ready\n").into_response()
    } else {
        (StatusCode::SERVICE_UNAVAILABLE, "shutting down\n").into_response()
    }
}

fn calibration_json(c: &stereonav_proto::pb::Calibration) -> Value {
    let mount = c.has_mount;
    json!({
        "pitch_deg": mount.then_some(c.pitch_deg),
        "height_m": mount.then_some(c.height_m),
        "roll_deg": mount.then_some(c.roll_deg),
        "accepted": c.accepted,
        "inliers": c.inliers,
        "reason": (!c.reason.is_empty()).then(|| c.reason.clone()),
        "verdict": (!c.verdict.is_empty()).then(|| c.verdict.clone()),
        "confirmed": c.confirmed,
        "floor_pixels": (c.floor_pixels > 0).then_some(c.floor_pixels),
        "floor_rows_fraction": (c.floor_pixels > 0).then_some(c.floor_rows_fraction),
        "floor_spread": (c.floor_pixels > 0).then_some(c.floor_spread),
        "floor_noise_px": (c.floor_pixels > 0).then_some(c.floor_noise_px),
        "below_floor_fraction": (c.floor_pixels > 0).then_some(c.below_floor_fraction),
    })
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

async fn robots(State(engine): State<Engine>) -> Json<Value> {
    Json(json!({ "robots": engine.sessions().iter().map(robot_json).collect::<Vec<_>>() }))
}

fn not_found(id: &str) -> Response {
    (
        StatusCode::NOT_FOUND,
        Json(json!({ "error": format!("no session for robot {id:?}") })),
    )
        .into_response()
}

async fn calibration(State(engine): State<Engine>, Path(id): Path<String>) -> Response {
    match engine.session(&id) {
        Some(s) => Json(calibration_state_json(&s)).into_response(),
        None => not_found(&id),
    }
}

async fn reset(State(engine): State<Engine>, Path(id): Path<String>) -> Response {
    match engine.reset_calibration(&id) {
        Some(s) => Json(calibration_state_json(&s)).into_response(),
        None => not_found(&id),
    }
}

async fn metrics(State(engine): State<Engine>) -> Response {
    let text = engine.metrics().render(engine.session_count());
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text).into_response()
}
