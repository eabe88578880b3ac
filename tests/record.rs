//! Issue 18, recording and replay: `serve --record DIR` writes a robot's frames and results
//! to MCAP, read back here with the `mcap` crate; `stereonav replay` reproduces the
//! recorded results bit for bit with the recorded configuration and tells what another
//! configuration changes; the agent streams a recording's frames with `--frames REC.mcap`.

use std::collections::BTreeMap;
use std::process::Command;
use std::time::{Duration, Instant};
use stereonav_e2e::{Service, TestError, TestResult, binary, grpc_client, http, serve};
use stereonav_proto::pb;

/// Frames the robot streams into the recording.
const FRAMES: u64 = 6;

fn ready(extra: &[&str]) -> Result<Service, TestError> {
    let svc = serve(extra)?;
    let deadline = Instant::now() + Duration::from_secs(30);
    while Instant::now() < deadline {
        if let Ok((200, _)) = http(svc.http, "GET", "/readyz", None) {
            return Ok(svc);
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    Err("the service did not become ready in 30 s".into())
}

/// SIGTERM, and the clean exit (the recorder finishes its files on the way out).
fn stop(mut svc: Service) -> TestResult {
    svc.terminate()?;
    let deadline = Instant::now() + Duration::from_secs(15);
    while Instant::now() < deadline {
        if let Some(status) = svc.try_wait()? {
            assert!(status.success(), "{status:?}");
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Err("the service did not exit 15 s after SIGTERM".into())
}

/// The room, driven forward 5 cm a frame with a goal: memory and planner work every frame.
fn frame(seq: u64, r: &stereonav_sim::Rendered, cam: &pb::Camera) -> pb::StereoFrame {
    pb::StereoFrame {
        robot_id: "rec-1".into(),
        sequence: seq,
        capture_time_ns: 1_000_000_000 + 100_000_000 * seq as i64,
        camera: Some(*cam),
        left: Some(stereonav_proto::raw_mono8(&r.left)),
        right: Some(stereonav_proto::raw_mono8(&r.right)),
        goal: Some(pb::Point2 { x: 3.2, y: -1.0 }),
        odom_pose: Some(pb::Pose2D {
            x: 0.05 * seq as f64,
            y: 0.0,
            yaw_rad: 0.0,
        }),
        forget_blind_zone: false,
    }
}

/// Streams the frames one at a time (none replaced), resetting the calibration over REST
/// after the third: the recording must carry the state the reset left.
async fn stream(svc: &Service) -> Result<Vec<pb::FrameResult>, TestError> {
    let scene = stereonav_sim::scenes::room();
    let r = stereonav_sim::render(&scene)?;
    let cam = pb::Camera::from(&scene.camera_model()?);
    let mut client = grpc_client(svc.grpc).await?;
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut results = client
        .stream(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await?
        .into_inner();
    let mut got = Vec::new();
    for seq in 1..=FRAMES {
        tx.send(frame(seq, &r, &cam)).await?;
        got.push(results.message().await?.ok_or("stream ended")?);
        if seq == 3 {
            let (status, body) =
                http(svc.http, "POST", "/v1/robots/rec-1/calibration/reset", None)?;
            assert_eq!(status, 200, "{body}");
        }
    }
    Ok(got)
}

/// The one recording in `dir`.
fn recording(dir: &std::path::Path) -> Result<std::path::PathBuf, TestError> {
    let files = stereonav_server::record::recordings(dir)?;
    assert_eq!(files.len(), 1, "{files:?}");
    let name = files[0].file_name().and_then(|n| n.to_str()).unwrap_or("");
    assert!(
        name.starts_with("robot-rec-1_") && name.ends_with("_000.mcap"),
        "{name}"
    );
    Ok(files[0].clone())
}

fn replay(file: &std::path::Path, extra: &[&str]) -> Result<String, TestError> {
    let out = Command::new(binary("stereonav")?)
        .arg("replay")
        .arg(file)
        .args(extra)
        .output()?;
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    Ok(stdout)
}

#[tokio::test]
async fn a_recording_reads_back_and_replays_bit_for_bit() -> TestResult {
    let dir = std::env::temp_dir().join(format!("stereonav-record-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let rec_dir = dir.join("rec");
    let rec = rec_dir.display().to_string();
    let svc = ready(&["--no-zenoh", "--record", &rec])?;
    let live = stream(&svc).await?;
    assert!(live.iter().all(|r| r.error.is_none()), "{live:?}");
    stop(svc)?;

    // Read back with the mcap crate: channels, schemas, counts.
    let file = recording(&rec_dir)?;
    let bytes = std::fs::read(&file)?;
    let summary = mcap::Summary::read(&bytes)?.ok_or("the recording has no summary")?;
    let mut counts = BTreeMap::new();
    let stats = summary.stats.as_ref().ok_or("no statistics")?;
    for (id, channel) in &summary.channels {
        let schema = channel
            .schema
            .as_ref()
            .ok_or("a channel without a schema")?;
        assert_eq!(channel.message_encoding, "protobuf");
        assert_eq!(schema.encoding, "protobuf");
        // The schema is a descriptor set (stereonav.proto's, or Foxglove's) naming the
        // message.
        let set = <prost_types::FileDescriptorSet as prost::Message>::decode(schema.data.as_ref())?;
        let message = schema.name.rsplit('.').next().unwrap_or_default();
        assert!(
            set.file
                .iter()
                .any(|f| f.message_type.iter().any(|m| m.name() == message)),
            "{} not in its schema",
            schema.name
        );
        let n = stats.channel_message_counts.get(id).copied().unwrap_or(0);
        counts.insert((channel.topic.clone(), schema.name.clone()), n);
    }
    let count = |topic: &str, schema: &str| -> Result<u64, TestError> {
        let key = (topic.to_owned(), schema.to_owned());
        let n = counts
            .get(&key)
            .ok_or(format!("no {topic} of {schema}: {counts:?}"))?;
        Ok(*n)
    };
    assert_eq!(count("/rec-1/frame", "stereonav.v1.StereoFrame")?, FRAMES);
    assert_eq!(count("/rec-1/result", "stereonav.v1.FrameResult")?, FRAMES);
    // The first frame's new session, and the reset after the third.
    assert_eq!(count("/rec-1/state", "stereonav.v1.RobotStateSnapshot")?, 2);
    // The Foxglove view beside them: the left image and the map of every frame, the
    // scene, both transforms and the calibration's log line.
    assert_eq!(count("/rec-1/left", "foxglove.RawImage")?, FRAMES);
    assert_eq!(count("/rec-1/map", "foxglove.Grid")?, FRAMES);
    assert_eq!(count("/rec-1/scene", "foxglove.SceneUpdate")?, FRAMES);
    assert_eq!(count("/tf", "foxglove.FrameTransform")?, 2 * FRAMES);
    assert!(count("/rec-1/log", "foxglove.Log")? >= FRAMES);
    // The recorded results are the ones the robot got.
    let mut recorded = Vec::new();
    for message in mcap::MessageStream::new(&bytes)? {
        let message = message?;
        if message.channel.topic == "/rec-1/result" {
            recorded.push(<pb::FrameResult as prost::Message>::decode(
                message.data.as_ref(),
            )?);
        }
    }
    assert_eq!(recorded, live);

    // Replayed with the recorded configuration: every result as recorded.
    let pictures = dir.join("pictures");
    let out = replay(&file, &["--out-dir", &pictures.display().to_string()])?;
    assert!(
        out.contains(&format!(
            "replayed {FRAMES} frames: {FRAMES} identical, 0 changed"
        )),
        "{out}"
    );
    assert!(pictures.join("frame-000006.png").is_file());
    // Another configuration: the planner keeps twice as far from obstacles.
    let config = dir.join("wider.toml");
    std::fs::write(&config, "[robot]\nclearance_m = 0.3\n")?;
    let out = replay(&file, &["--config", &config.display().to_string()])?;
    assert!(out.contains("changed") && out.contains("path "), "{out}");
    assert!(!out.contains(&format!("{FRAMES} identical")), "{out}");
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

#[tokio::test]
async fn the_agent_streams_a_recordings_frames() -> TestResult {
    let dir = std::env::temp_dir().join(format!("stereonav-record-agent-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let rec = dir.display().to_string();
    let svc = ready(&["--no-zenoh", "--record", &rec])?;
    stream(&svc).await?;
    stop(svc)?;
    let file = recording(&dir)?;
    let svc = ready(&["--no-zenoh"])?;
    let out = Command::new(binary("stereonav-agent")?)
        .args([
            "--server",
            &svc.url(),
            "--robot-id",
            "from-mcap",
            "--frames",
        ])
        .arg(&file)
        .args(["--capture-hz", "5", "--result-timeout-ms", "20000"])
        .output()?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (status, body) = http(svc.http, "GET", "/v1/robots", None)?;
    assert_eq!(status, 200, "{body}");
    let robots: serde_json::Value = serde_json::from_str(&body)?;
    let robot = robots["robots"]
        .as_array()
        .and_then(|list| list.iter().find(|r| r["robot_id"] == "from-mcap"))
        .ok_or(format!("from-mcap not listed: {robots}"))?;
    let answered =
        robot["frames"].as_u64().unwrap_or(0) + robot["dropped_frames"].as_u64().unwrap_or(0);
    assert_eq!(answered, FRAMES, "{robot}");
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
