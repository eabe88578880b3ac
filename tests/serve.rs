//! `stereonav serve` as a real process on 127.0.0.1: gRPC streams and unary calls, REST,
//! bad input, graceful shutdown.

use std::process::Command;
use std::time::{Duration, Instant};
use stereonav_e2e::{
    Service, TestError, TestResult, answers_after_the_last_frame, binary, free_port,
    grpc_client as client, serve,
};
use stereonav_pipeline::image::{PngPixels, encode_png};
use stereonav_proto::pb;
use stereonav_proto::pb::perception_client::PerceptionClient;

/// The service, ready: `/readyz` answers 200.
fn start() -> Result<Service, TestError> {
    start_with(&["--no-zenoh"])
}

fn start_with(extra: &[&str]) -> Result<Service, TestError> {
    let svc = serve(extra)?;
    let deadline = Instant::now() + Duration::from_secs(30);
    while Instant::now() < deadline {
        if let Ok((200, _)) = http_request(svc.http, "GET", "/readyz") {
            return Ok(svc);
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    Err("the service did not become ready in 30 s".into())
}

/// A minimal HTTP/1.1 request: (status, body).
fn http_request(port: u16, method: &str, path: &str) -> Result<(u16, String), TestError> {
    stereonav_e2e::http(port, method, path, None)
}

fn room() -> Result<
    (
        stereonav_pipeline::camera::CameraModel,
        stereonav_sim::Rendered,
    ),
    TestError,
> {
    let scene = stereonav_sim::scenes::room();
    Ok((scene.camera_model()?, stereonav_sim::render(&scene)?))
}

fn frame(
    robot: &str,
    seq: u64,
    cam: &stereonav_pipeline::camera::CameraModel,
    r: &stereonav_sim::Rendered,
) -> pb::StereoFrame {
    pb::StereoFrame {
        robot_id: robot.into(),
        sequence: seq,
        capture_time_ns: 1_000_000 * seq as i64,
        camera: Some(pb::Camera::from(cam)),
        left: Some(stereonav_proto::raw_mono8(&r.left)),
        right: Some(stereonav_proto::raw_mono8(&r.right)),
        goal: Some(pb::Point2 { x: 3.2, y: -1.0 }),
        odom_pose: None,
        forget_blind_zone: false,
    }
}

/// `stereonav process` on the same pair, for comparison.
fn process_cli(
    cam: &stereonav_pipeline::camera::CameraModel,
    r: &stereonav_sim::Rendered,
) -> Result<serde_json::Value, TestError> {
    let dir = std::env::temp_dir().join(format!("stereonav-serve-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let (w, h) = (cam.width, cam.height);
    std::fs::write(
        dir.join("left.png"),
        encode_png(w, h, PngPixels::Gray8(&r.left.to_u8()))?,
    )?;
    std::fs::write(
        dir.join("right.png"),
        encode_png(w, h, PngPixels::Gray8(&r.right.to_u8()))?,
    )?;
    std::fs::write(
        dir.join("camera.json"),
        serde_json::to_string(&stereonav_pipeline::camera::CameraJson::from(cam))?,
    )?;
    let p = |f: &str| dir.join(f).display().to_string();
    let out = Command::new(binary("stereonav")?)
        .args([
            "process",
            "--camera",
            &p("camera.json"),
            "--left",
            &p("left.png"),
            "--right",
            &p("right.png"),
            "--goal",
            "3.2,-1.0",
            "--json",
        ])
        .output()?;
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    Ok(serde_json::from_slice(&out.stdout)?)
}

/// Streams frames 1–3 of the room for `scout-1`, one at a time so that none is replaced,
/// and returns their results.
async fn three_frames(
    c: &mut PerceptionClient<tonic::transport::Channel>,
    cam: &stereonav_pipeline::camera::CameraModel,
    r: &stereonav_sim::Rendered,
) -> Result<Vec<pb::FrameResult>, TestError> {
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut results = c
        .stream(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await?
        .into_inner();
    let mut got = Vec::new();
    for seq in 1..=3u64 {
        tx.send(frame("scout-1", seq, cam, r)).await?;
        got.push(results.message().await?.ok_or("stream ended")?);
    }
    Ok(got)
}

#[tokio::test]
async fn a_grpc_stream_answers_as_stereonav_process_does() -> TestResult {
    let svc = start()?;
    let (cam, r) = room()?;
    let expected = process_cli(&cam, &r)?;
    let mut c = client(svc.grpc).await?;
    let got = three_frames(&mut c, &cam, &r).await?;
    assert_eq!(
        got.iter().map(|g| g.sequence).collect::<Vec<_>>(),
        vec![1, 2, 3]
    );
    let first = &got[0];
    assert_eq!(first.capture_time_ns, 1_000_000);
    // Same frame, same pipeline: the same answer as `stereonav process`.
    let clusters = expected["clusters"].as_array().ok_or("clusters")?;
    assert_eq!(first.clusters.len(), clusters.len());
    for (a, b) in first.clusters.iter().zip(clusters) {
        let centroid = a.centroid_m.as_ref().ok_or("centroid")?;
        assert!((centroid.x - b["centroid_m"][0].as_f64().unwrap_or(f64::NAN)).abs() < 1e-3);
        assert_eq!(u64::from(a.pixels), b["pixels"].as_u64().unwrap_or(0));
    }
    let cal = first.calibration.as_ref().ok_or("calibration")?;
    assert!(
        (cal.pitch_deg
            - expected["calibration"]["pitch_deg"]
                .as_f64()
                .unwrap_or(f64::NAN))
        .abs()
            < 1e-3
    );
    assert_eq!(cal.verdict, "strong");
    assert_eq!(
        cal.verdict,
        expected["calibration"]["verdict"].as_str().unwrap_or("")
    );
    let path = first.path.as_ref().ok_or("path")?;
    assert_eq!(path.status, pb::PathStatus::Found as i32);
    assert!(path.trusted);
    assert_eq!(Some(path.trusted), expected["path"]["trusted"].as_bool());
    assert!(
        (path.length_m - expected["path"]["length_m"].as_f64().unwrap_or(f64::NAN)).abs() < 1e-6
    );
    let map = first.map.as_ref().ok_or("map")?;
    assert_eq!(map.data.len(), (map.width * map.height) as usize);
    Ok(())
}

#[tokio::test]
async fn rest_reports_the_session_its_calibration_and_metrics() -> TestResult {
    let svc = start()?;
    let (cam, r) = room()?;
    let mut c = client(svc.grpc).await?;
    three_frames(&mut c, &cam, &r).await?;
    let (status, body) = http_request(svc.http, "GET", "/v1/robots")?;
    assert_eq!(status, 200);
    let robots: serde_json::Value = serde_json::from_str(&body)?;
    assert_eq!(robots["robots"][0]["robot_id"], "scout-1");
    assert_eq!(robots["robots"][0]["frames"], 3);
    let (status, body) = http_request(svc.http, "GET", "/v1/robots/scout-1/calibration")?;
    assert_eq!(status, 200);
    let cal: serde_json::Value = serde_json::from_str(&body)?;
    assert_eq!(cal["source"], "estimated");
    assert!((cal["current"]["pitch_deg"].as_f64().unwrap_or(0.0) - 20.0).abs() < 0.5);
    assert_eq!(cal["history"].as_array().map(Vec::len), Some(3));
    assert_eq!(
        http_request(svc.http, "GET", "/v1/robots/nobody/calibration")?.0,
        404
    );
    assert_eq!(
        http_request(svc.http, "POST", "/v1/robots/nobody/calibration/reset")?.0,
        404
    );
    let (status, body) = http_request(svc.http, "POST", "/v1/robots/scout-1/calibration/reset")?;
    assert_eq!(status, 200);
    assert_eq!(
        serde_json::from_str::<serde_json::Value>(&body)?["source"],
        "nominal"
    );
    let (status, metrics) = http_request(svc.http, "GET", "/metrics")?;
    assert_eq!(status, 200);
    assert!(metrics.contains("stereonav_frames_total 3"), "{metrics}");
    assert!(
        metrics.contains("stereonav_stage_latency_seconds_count{stage=\"stereo\"} 3"),
        "{metrics}"
    );
    assert!(
        metrics.contains("stereonav_robot_frames{robot="),
        "{metrics}"
    );
    assert_eq!(http_request(svc.http, "GET", "/healthz")?.0, 200);
    Ok(())
}

/// Sends the service SIGTERM.
fn sigterm(svc: &Service) -> TestResult {
    let pid = svc.pid().to_string();
    assert!(
        Command::new("kill")
            .args(["-TERM", &pid])
            .status()?
            .success()
    );
    Ok(())
}

/// Waits (10 s at most) for the service to exit, and checks it exited with success.
async fn exits_cleanly(mut svc: Service) -> TestResult {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        if let Some(code) = svc.try_wait()? {
            assert!(code.success(), "{code:?}");
            return Ok(());
        }
        assert!(
            Instant::now() < deadline,
            "still running 10 s after SIGTERM"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// SIGTERM, and the service's clean exit within 10 s.
async fn stop(svc: Service) -> TestResult {
    sigterm(&svc)?;
    exits_cleanly(svc).await
}

#[tokio::test]
async fn a_restart_with_a_state_dir_keeps_the_robots_calibration() -> TestResult {
    let dir = std::env::temp_dir().join(format!("stereonav-state-e2e-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let state_dir = dir.display().to_string();
    let args = ["--no-zenoh", "--state-dir", state_dir.as_str()];
    // The camera's nominal mount 4° off the scene's true 20°: the estimate replaces it.
    let (mut cam, r) = room()?;
    cam.mount = Some(stereonav_pipeline::camera::Mount::from_degrees(
        24.0, 0.45, 0.0,
    ));
    let svc = start_with(&args)?;
    let mut c = client(svc.grpc).await?;
    three_frames(&mut c, &cam, &r).await?;
    let calibration = |port| -> Result<serde_json::Value, TestError> {
        let (status, body) = http_request(port, "GET", "/v1/robots/scout-1/calibration")?;
        assert_eq!(status, 200, "{body}");
        Ok(serde_json::from_str(&body)?)
    };
    let before = calibration(svc.http)?;
    assert_eq!(before["source"], "estimated");
    stop(svc).await?;
    assert!(dir.join("robot-scout-1.json").exists());
    // A corrupt file beside it is logged and ignored.
    std::fs::write(dir.join("robot-broken.json"), b"\x00\x01 not json")?;
    let svc = start_with(&args)?;
    let after = calibration(svc.http)?;
    assert_eq!(after["source"], "estimated", "{after}");
    assert_eq!(after["current"], before["current"]);
    assert_eq!(after["history"], before["history"]);
    let pitch = after["current"]["pitch_deg"].as_f64().ok_or("no pitch")?;
    assert!(
        (pitch - 20.0).abs() < 0.5,
        "pitch {pitch}°, not the true 20°"
    );
    let (_, robots) = http_request(svc.http, "GET", "/v1/robots")?;
    assert!(!robots.contains("broken"), "{robots}");
    // Its next frame goes on from the estimate: still estimated, not the nominal 24°.
    let results = three_frames(&mut client(svc.grpc).await?, &cam, &r).await?;
    assert!(results.iter().all(|f| f.error.is_none()));
    assert_eq!(calibration(svc.http)?["source"], "estimated");
    stop(svc).await?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

/// Issue 16: a small unary call on loopback is not held back by the peer's delayed ACK (40 ms
/// on Linux). Without `TCP_NODELAY` on accepted connections, an answer of more than about
/// 250 bytes went out as two segments and `GetCalibration` took 44 ms instead of 0.2 ms.
#[tokio::test]
async fn a_small_unary_call_does_not_wait_for_a_delayed_ack() -> TestResult {
    let svc = start()?;
    let (cam, r) = room()?;
    let mut c = client(svc.grpc).await?;
    three_frames(&mut c, &cam, &r).await?;
    let mut times = Vec::new();
    for _ in 0..10 {
        let asked = Instant::now();
        let state = c
            .get_calibration(pb::CalibrationRequest {
                robot_id: "scout-1".into(),
            })
            .await?
            .into_inner();
        times.push(asked.elapsed());
        // Three history events and the current report: far more than 250 bytes.
        assert_eq!(state.history.len(), 3);
    }
    times.sort();
    let fastest = times[0];
    println!(
        "GetCalibration over loopback: fastest {fastest:?}, median {:?}, slowest {:?}",
        times[times.len() / 2],
        times[times.len() - 1]
    );
    // The fastest of ten: a busy machine may slow some calls, never all by 30 ms.
    assert!(
        fastest < Duration::from_millis(30),
        "the fastest of 10 calls took {fastest:?}"
    );
    Ok(())
}

/// Resident memory of a process, KiB.
fn rss_kib(pid: u32) -> Result<u64, TestError> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status"))?;
    let line = status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))
        .ok_or("no VmRSS")?;
    Ok(line.split_whitespace().nth(1).ok_or("no value")?.parse()?)
}

/// Issue 15: a client that streams frames but never reads its results does not grow the
/// service's memory. The stream's channels are bounded: the frames it sends faster than the
/// pipeline runs are dropped (latest wins) and answered with short rejections, and once
/// HTTP/2's window of unread answers is full the service stops reading that stream's frames
/// and flow control holds the client's sends.
#[tokio::test]
async fn a_client_that_never_reads_its_results_does_not_grow_the_service() -> TestResult {
    /// More frames than any buffer could hold: 200 room frames are 120 MB.
    const FRAMES: u64 = 200;
    let svc = start()?;
    let (cam, r) = room()?;
    let mut c = client(svc.grpc).await?;
    // scout-1's session and pipeline exist (and were used) before the measurement starts.
    three_frames(&mut c, &cam, &r).await?;
    let warm = rss_kib(svc.pid())?;
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    // Held, never read.
    let _results = c
        .stream(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await?
        .into_inner();
    let mut sent = 0;
    for seq in 4..4 + FRAMES {
        let send = tx.send(frame("scout-1", seq, &cam, &r));
        if tokio::time::timeout(Duration::from_secs(3), send)
            .await
            .is_err()
        {
            break;
        }
        sent += 1;
    }
    let grown_mib = (rss_kib(svc.pid())?.saturating_sub(warm)) as f64 / 1024.0;
    println!("{sent} frames taken, the service grew by {grown_mib:.1} MiB");
    assert!(
        grown_mib < 40.0,
        "the service grew by {grown_mib:.1} MiB over {sent} frames"
    );
    // The service still serves another robot.
    let other = client(svc.grpc)
        .await?
        .process(frame("other", 1, &cam, &r))
        .await?
        .into_inner();
    assert_eq!((other.robot_id.as_str(), other.sequence), ("other", 1));
    Ok(())
}

/// Issue 16: `stereonav load --json` prints one object with the contract's keys, and its
/// robots send goal and odometry (the service plans for them).
#[test]
fn load_json_has_the_contract_keys() -> TestResult {
    let svc = start()?;
    let out = Command::new(binary("stereonav-tools")?)
        .args([
            "load",
            "--server",
            &svc.url(),
            "--robots",
            "2",
            "--rate",
            "2",
        ])
        .args([
            "--seconds",
            "3",
            "--server-pid",
            &svc.pid().to_string(),
            "--json",
        ])
        .output()?;
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout)?;
    for key in [
        "robots",
        "rate_hz",
        "seconds",
        "sent",
        "answered",
        "dropped",
        "errors",
        "latency_ms",
        "per_robot",
        "service_cpu_percent",
        "inproc_total_ms",
    ] {
        assert!(v.get(key).is_some(), "no {key} in {v}");
    }
    for key in ["p50", "p90", "p99", "max"] {
        assert!(v["latency_ms"][key].is_number(), "latency_ms.{key} in {v}");
    }
    assert_eq!(v["robots"], 2);
    assert_eq!(v["sent"], 12);
    let per_robot = v["per_robot"].as_array().ok_or("per_robot")?;
    assert_eq!(per_robot.len(), 2);
    assert_eq!(per_robot[0]["robot_id"], "load-0");
    assert!(v["answered"].as_u64().unwrap_or(0) > 0, "{v}");
    // The robots sent goals with odometry: the service planned paths for them.
    let (_, metrics) = http_request(svc.http, "GET", "/metrics")?;
    let planned_s: f64 = metrics
        .lines()
        .find_map(|l| l.strip_prefix("stereonav_stage_latency_seconds_sum{stage=\"plan\"} "))
        .ok_or("no plan stage in /metrics")?
        .trim()
        .parse()?;
    assert!(planned_s > 0.0, "no time spent planning: {metrics}");
    Ok(())
}

#[tokio::test]
async fn grpc_calibration_calls_follow_the_session() -> TestResult {
    let svc = start()?;
    let (cam, r) = room()?;
    let mut c = client(svc.grpc).await?;
    three_frames(&mut c, &cam, &r).await?;
    let request = |robot: &str| pb::CalibrationRequest {
        robot_id: robot.into(),
    };
    let state = c.get_calibration(request("scout-1")).await?.into_inner();
    assert_eq!(state.source, "estimated");
    assert_eq!(state.history.len(), 3);
    let state = c.reset_calibration(request("scout-1")).await?.into_inner();
    assert_eq!(state.source, "nominal");
    let state = c.get_calibration(request("scout-1")).await?.into_inner();
    assert_eq!(state.source, "nominal");
    let err = c
        .reset_calibration(request("ghost"))
        .await
        .expect_err("unknown robot");
    assert_eq!(err.code(), tonic::Code::NotFound);
    Ok(())
}

#[tokio::test]
async fn bad_frames_are_rejected_and_the_service_keeps_serving() -> TestResult {
    let svc = start()?;
    let (cam, r) = room()?;
    let mut c = client(svc.grpc).await?;
    // No camera on a session's first frame.
    let mut f = frame("r2", 1, &cam, &r);
    f.camera = None;
    let e = c.process(f).await.expect_err("no camera");
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("camera"), "{}", e.message());
    // Left and right of different sizes.
    let mut f = frame("r2", 2, &cam, &r);
    f.right = Some(pb::Image {
        data: Some(pb::image::Data::Raw(pb::RawImage {
            width: 10,
            height: 10,
            stride: 10,
            format: 1,
            data: vec![0; 100],
        })),
    });
    assert_eq!(
        c.process(f).await.expect_err("size").code(),
        tonic::Code::InvalidArgument
    );
    // Garbage PNG, NaN camera, empty robot id.
    let mut f = frame("r2", 3, &cam, &r);
    f.left = Some(pb::Image {
        data: Some(pb::image::Data::Png(b"nope".to_vec())),
    });
    assert_eq!(
        c.process(f).await.expect_err("png").code(),
        tonic::Code::InvalidArgument
    );
    let mut f = frame("r2", 4, &cam, &r);
    if let Some(cam) = f.camera.as_mut() {
        cam.fx = f64::NAN;
    }
    assert_eq!(
        c.process(f).await.expect_err("nan").code(),
        tonic::Code::InvalidArgument
    );
    assert_eq!(
        c.process(frame("", 5, &cam, &r))
            .await
            .expect_err("id")
            .code(),
        tonic::Code::InvalidArgument
    );
    // Still serving, this robot and another.
    let ok = c.process(frame("r2", 6, &cam, &r)).await?.into_inner();
    assert_eq!(ok.sequence, 6);
    let other = c.process(frame("r3", 1, &cam, &r)).await?.into_inner();
    assert!(!other.clusters.is_empty());
    let (_, metrics) = http_request(svc.http, "GET", "/metrics")?;
    assert!(metrics.contains("stereonav_errors_total 5"), "{metrics}");
    Ok(())
}

#[tokio::test]
async fn a_bad_frame_mid_stream_is_answered_in_the_stream_which_goes_on() -> TestResult {
    let svc = start()?;
    let (cam, r) = room()?;
    let mut c = client(svc.grpc).await?;
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut results = c
        .stream(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await?
        .into_inner();
    tx.send(frame("mid", 1, &cam, &r)).await?;
    let first = results.message().await?.ok_or("stream ended")?;
    assert_eq!((first.sequence, first.error.is_none()), (1, true));
    // Frame 2: a garbage PNG. Its answer comes inside the stream, naming the frame.
    let mut bad = frame("mid", 2, &cam, &r);
    bad.left = Some(pb::Image {
        data: Some(pb::image::Data::Png(b"nope".to_vec())),
    });
    tx.send(bad).await?;
    let rejected = results
        .message()
        .await?
        .ok_or("the stream ended at the bad frame")?;
    assert_eq!(rejected.robot_id, "mid");
    assert_eq!(rejected.sequence, 2);
    let error = rejected.error.ok_or("no error on the bad frame's answer")?;
    assert_eq!(error.code, "invalid_argument");
    assert!(error.message.contains("PNG"), "{}", error.message);
    assert!(rejected.calibration.is_none() && rejected.clusters.is_empty());
    // The same stream goes on with good results.
    for seq in 3..=4 {
        tx.send(frame("mid", seq, &cam, &r)).await?;
        let ok = results.message().await?.ok_or("stream ended")?;
        assert_eq!(ok.sequence, seq);
        assert!(ok.error.is_none() && !ok.clusters.is_empty());
    }
    Ok(())
}

#[tokio::test]
async fn a_zenoh_port_in_use_fails_the_start() -> TestResult {
    // Something else listens on the port Zenoh is asked to listen on.
    let taken = std::net::TcpListener::bind("127.0.0.1:0")?;
    let port = taken.local_addr()?.port();
    let mut child = Command::new(binary("stereonav")?)
        .args(["serve", "--grpc-addr", "127.0.0.1:0"])
        .args(["--http-addr", "127.0.0.1:0"])
        .args(["--zenoh-endpoint", &format!("tcp/127.0.0.1:{port}")])
        .stderr(std::process::Stdio::piped())
        .spawn()?;
    // A service that kept running would be the defect: stop waiting after 30 s.
    let deadline = Instant::now() + Duration::from_secs(30);
    while child.try_wait()?.is_none() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(100));
    }
    if child.try_wait()?.is_none() {
        child.kill()?;
    }
    let out = child.wait_with_output()?;
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("Zenoh cannot start"), "{stderr}");
    // It never said it was serving.
    assert!(!stderr.contains("stereonav serve: gRPC on"), "{stderr}");
    Ok(())
}

#[tokio::test]
async fn sigterm_finishes_the_frame_in_flight_then_exits() -> TestResult {
    let svc = start()?;
    let (cam, r) = room()?;
    let mut c = client(svc.grpc).await?;
    let call = tokio::spawn(async move { c.process(frame("late", 1, &cam, &r)).await });
    // Wait until the service has the frame (its session exists), then SIGTERM.
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let (_, body) = http_request(svc.http, "GET", "/v1/robots")?;
        if body.contains("\"late\"") {
            break;
        }
        assert!(Instant::now() < deadline, "the frame never arrived");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    sigterm(&svc)?;
    let result = call.await??.into_inner();
    assert_eq!(result.sequence, 1, "the frame in flight is answered");
    exits_cleanly(svc).await
}

#[tokio::test]
async fn a_burst_keeps_only_the_latest_frame_waiting() -> TestResult {
    let svc = start()?;
    let (cam, r) = room()?;
    let mut c = client(svc.grpc).await?;
    let (tx, rx) = tokio::sync::mpsc::channel(32);
    let mut results = c
        .stream(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await?
        .into_inner();
    // 20 frames at once: far faster than the pipeline runs.
    for seq in 1..=20u64 {
        tx.send(frame("burst", seq, &cam, &r)).await?;
    }
    drop(tx);
    let mut seqs = Vec::new();
    let mut dropped = 0;
    while let Some(res) = results.message().await? {
        seqs.push(res.sequence);
        dropped = res.dropped_frames;
    }
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "in order: {seqs:?}");
    assert_eq!(
        seqs.last(),
        Some(&20),
        "the newest frame is always processed: {seqs:?}"
    );
    assert!(
        seqs.len() < 20 && dropped > 0,
        "stale frames are replaced: {seqs:?}, dropped {dropped}"
    );
    assert_eq!(
        seqs.len() as u64 + dropped,
        20,
        "every frame is a result or counted as dropped"
    );
    Ok(())
}

// Zenoh needs the multi-threaded runtime.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn zenoh_frames_results_and_calibration_query() -> TestResult {
    use prost::Message;
    let zport = free_port()?;
    let svc = start_with(&["--zenoh-endpoint", &format!("tcp/127.0.0.1:{zport}")])?;
    let (cam, r) = room()?;
    let expected = process_cli(&cam, &r)?;
    let mut zc = zenoh::Config::default();
    zc.insert_json5("mode", r#""peer""#).map_err(zerr)?;
    zc.insert_json5("scouting/multicast/enabled", "false")
        .map_err(zerr)?;
    zc.insert_json5("listen/endpoints", "[]").map_err(zerr)?;
    zc.insert_json5(
        "connect/endpoints",
        &format!(r#"["tcp/127.0.0.1:{zport}"]"#),
    )
    .map_err(zerr)?;
    let z = zenoh::open(zc).await.map_err(zerr)?;
    let results = z
        .declare_subscriber("stereonav/zbot/results")
        .await
        .map_err(zerr)?;
    let errors = z
        .declare_subscriber("stereonav/zbot/errors")
        .await
        .map_err(zerr)?;
    // Declarations propagate asynchronously: resend until the first result arrives.
    let mut result = None;
    for seq in 1..=10u64 {
        let bytes = frame("zbot", seq, &cam, &r).encode_to_vec();
        z.put("stereonav/zbot/frames", bytes)
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .await
            .map_err(zerr)?;
        if let Ok(Ok(sample)) =
            tokio::time::timeout(Duration::from_secs(3), results.recv_async()).await
        {
            result = Some(pb::FrameResult::decode(
                sample.payload().to_bytes().as_ref(),
            )?);
            break;
        }
    }
    let result = result.ok_or("no result over zenoh")?;
    assert_eq!(result.robot_id, "zbot");
    let clusters = expected["clusters"].as_array().ok_or("clusters")?;
    assert_eq!(result.clusters.len(), clusters.len());
    for (a, b) in result.clusters.iter().zip(clusters) {
        assert_eq!(u64::from(a.pixels), b["pixels"].as_u64().unwrap_or(0));
    }
    let path = result.path.as_ref().ok_or("path")?;
    assert!(
        (path.length_m - expected["path"]["length_m"].as_f64().unwrap_or(f64::NAN)).abs() < 1e-6
    );
    // The calibration queryable.
    let replies = z.get("stereonav/zbot/calibration").await.map_err(zerr)?;
    let reply = tokio::time::timeout(Duration::from_secs(5), replies.recv_async())
        .await?
        .map_err(zerr)?;
    let sample = reply.result().map_err(|e| format!("error reply: {e:?}"))?;
    let state = pb::CalibrationState::decode(sample.payload().to_bytes().as_ref())?;
    assert_eq!(state.robot_id, "zbot");
    assert_eq!(state.source, "estimated");
    // Malformed bytes: an error message back, and the service still answers.
    z.put("stereonav/zbot/frames", vec![0xff_u8, 0xff, 0xff])
        .await
        .map_err(zerr)?;
    let err = tokio::time::timeout(Duration::from_secs(5), errors.recv_async())
        .await?
        .map_err(zerr)?;
    let text = String::from_utf8(err.payload().to_bytes().to_vec())?;
    assert!(text.contains("malformed"), "{text}");
    assert_eq!(http_request(svc.http, "GET", "/healthz")?.0, 200);
    z.close().await.map_err(zerr)?;
    Ok(())
}

/// The agent's Zenoh link, dropped right after its last frame, still delivers that frame's
/// answer before it closes (as a gRPC stream does): `stereonav load --zenoh` counted 39 of
/// 40, the last frame's answer lost with the session.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_zenoh_link_dropped_after_its_last_frame_still_delivers_its_answer() -> TestResult {
    use stereonav_agent::transport::{Transport, ZenohTransport};
    let zport = free_port()?;
    let svc = start_with(&["--zenoh-endpoint", &format!("tcp/127.0.0.1:{zport}")])?;
    let (cam, r) = room()?;
    let transport = ZenohTransport {
        endpoints: stereonav_common::zenoh_link::ZenohEndpoints::client_of(&format!(
            "tcp/127.0.0.1:{zport}"
        )),
        key_prefix: "stereonav".into(),
        robot_id: "zlast".into(),
    };
    let request = |seq| {
        stereonav_proto::FrameRequest::try_from(frame("zlast", seq, &cam, &r)).map_err(Into::into)
    };
    let (last, sequences) = answers_after_the_last_frame(transport.open().await?, request).await?;
    assert!(
        sequences.contains(&last),
        "frame {last}'s answer lost with the link: got {sequences:?}"
    );
    assert_eq!(http_request(svc.http, "GET", "/healthz")?.0, 200);
    Ok(())
}

fn zerr(e: zenoh::Error) -> TestError {
    e.to_string().into()
}

/// Sends raw bytes as a gRPC message body.
#[derive(Debug, Default, Clone)]
struct RawCodec;

#[derive(Debug, Default, Clone)]
struct RawEncoder;

impl tonic::codec::Encoder for RawEncoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(
        &mut self,
        item: Vec<u8>,
        buf: &mut tonic::codec::EncodeBuf<'_>,
    ) -> Result<(), tonic::Status> {
        use prost::bytes::BufMut;
        buf.put_slice(&item);
        Ok(())
    }
}

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = pb::FrameResult;
    type Encoder = RawEncoder;
    type Decoder = stereonav_proto::codec::StrictDecoder<pb::FrameResult>;
    fn encoder(&mut self) -> RawEncoder {
        RawEncoder
    }
    fn decoder(&mut self) -> Self::Decoder {
        let mut c =
            stereonav_proto::codec::StrictCodec::<pb::StereoFrame, pb::FrameResult>::default();
        tonic::codec::Codec::decoder(&mut c)
    }
}

#[tokio::test]
async fn malformed_protobuf_is_invalid_argument() -> TestResult {
    let svc = start()?;
    let channel =
        tonic::transport::Endpoint::from_shared(format!("http://127.0.0.1:{}", svc.grpc))?
            .connect()
            .await?;
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready().await?;
    let path =
        tonic::codegen::http::uri::PathAndQuery::from_static("/stereonav.v1.Perception/Process");
    let err = grpc
        .unary(
            tonic::Request::new(vec![0xff_u8, 0xff, 0xff, 0x01]),
            path,
            RawCodec,
        )
        .await
        .expect_err("garbage is rejected");
    assert_eq!(err.code(), tonic::Code::InvalidArgument, "{err:?}");
    assert!(err.message().contains("malformed"), "{}", err.message());
    assert_eq!(http_request(svc.http, "GET", "/healthz")?.0, 200);
    Ok(())
}

/// `--grpc-health-addr`: a plaintext port with `grpc.health.v1` alone (Kubernetes' native
/// gRPC probe speaks no TLS), serving while the service is, not the perception API.
#[tokio::test]
async fn the_plaintext_health_port_answers_the_health_check_only() -> TestResult {
    let port = free_port()?;
    let addr = format!("127.0.0.1:{port}");
    let _svc = start_with(&["--no-zenoh", "--grpc-health-addr", &addr])?;
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))?
        .connect()
        .await?;
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let answer = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "stereonav.v1.Perception".into(),
        })
        .await?
        .into_inner();
    assert_eq!(
        answer.status(),
        tonic_health::pb::health_check_response::ServingStatus::Serving
    );
    // The perception API is not on this port.
    let mut perception = PerceptionClient::new(channel);
    let refused = perception
        .get_calibration(pb::CalibrationRequest {
            robot_id: "scout".into(),
        })
        .await
        .expect_err("the health port serves the perception API");
    assert_eq!(refused.code(), tonic::Code::Unimplemented, "{refused}");
    Ok(())
}
