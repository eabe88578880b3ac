//! The agent's other transport and its real-robot path: frames over Zenoh to a real
//! `stereonav serve`; recorded frames from a directory driving a ROS 2 base over Zenoh
//! (a stand-in for zenoh-bridge-ros2dds and the robot: Twist in on `cmd_vel`, Odometry
//! out on `odom`, both CDR).

use std::sync::{Arc, Mutex};
use std::time::Duration;
use stereonav_agent::agent::Outcome;
use stereonav_agent::transport::ZenohTransport;
use stereonav_common::zenoh_link::ZenohEndpoints;
use stereonav_e2e::{
    ONE_AT_A_TIME, TestError, TestResult, binary, drive_with, free_port, min_clearance, options,
    scene, serve,
};

fn zerr(e: zenoh::Error) -> TestError {
    e.to_string().into()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn agent_over_zenoh_passes_the_box() -> TestResult {
    let _turn = ONE_AT_A_TIME.lock().await;
    let endpoint = format!("tcp/127.0.0.1:{}", free_port()?);
    let _svc = serve(&["--zenoh-endpoint", &endpoint])?;
    // The service's zenoh listener comes up after its gRPC port.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let transport = ZenohTransport {
        endpoints: ZenohEndpoints::client_of(&endpoint),
        key_prefix: "stereonav".into(),
        robot_id: "zenoh-scout".into(),
    };
    let s = scene("corridor-box.toml")?;
    let traj = drive_with(&s, &options("zenoh-scout", [3.0, 0.0]), &transport).await?;
    assert_eq!(
        traj.outcome,
        Some(Outcome::Reached),
        "stops {:?}",
        traj.stops
    );
    assert!(min_clearance(&traj, &s, 0.205) > 0.0, "touched the box");
    assert!(traj.results.len() > 10, "{} results", traj.results.len());
    Ok(())
}

/// The stand-in ROS 2 base: a unicycle that follows the last `cmd_vel` (and stops when
/// none came for 0.5 s, like a real base's watchdog), publishing `odom` at 20 Hz.
#[derive(Debug, Default)]
struct FakeBase {
    pose: [f64; 3],
    cmd: (f64, f64),
    last_cmd: Option<std::time::Instant>,
    received: Vec<(f64, f64)>,
}

fn decode_twist(b: &[u8]) -> Option<(f64, f64)> {
    let f = |o: usize| Some(f64::from_le_bytes(b.get(o..o + 8)?.try_into().ok()?));
    (b.get(..4)? == [0, 1, 0, 0]).then_some(())?;
    Some((f(4)?, f(44)?))
}

/// `n` copies of the open floor seen from the start as numbered pairs with camera.json, in
/// a fresh temporary directory.
fn write_frames(tag: &str, n: usize) -> Result<std::path::PathBuf, TestError> {
    let dir =
        std::env::temp_dir().join(format!("stereonav-e2e-frames-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let s = scene("open-floor.toml")?;
    let r = stereonav_sim::render(&s)?;
    let cam = s.camera_model()?;
    std::fs::write(
        dir.join("camera.json"),
        serde_json::to_string(&stereonav_pipeline::camera::CameraJson::from(&cam))?,
    )?;
    let png = |img: &stereonav_pipeline::image::GrayImage| {
        stereonav_pipeline::image::encode_png(
            img.width(),
            img.height(),
            stereonav_pipeline::image::PngPixels::Gray16(img.pixels()),
        )
    };
    let (left, right) = (png(&r.left)?, png(&r.right)?);
    for k in 0..n {
        std::fs::write(dir.join(format!("left_{k:06}.png")), &left)?;
        std::fs::write(dir.join(format!("right_{k:06}.png")), &right)?;
    }
    Ok(dir)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recorded_frames_stream_without_a_base() -> TestResult {
    let _turn = ONE_AT_A_TIME.lock().await;
    let dir = write_frames("stream", 6)?;
    let svc = serve(&[])?;
    let grpc = svc.grpc;
    let traj_path = dir.join("traj.json");
    let out = tokio::process::Command::new(binary("stereonav-agent")?)
        .args(["--server", &format!("http://127.0.0.1:{grpc}")])
        .args(["--robot-id", "replay", "--frames"])
        .arg(&dir)
        .args(["--capture-hz", "4", "--trajectory-out"])
        .arg(&traj_path)
        .output()
        .await?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert!(stdout.contains("no more frames"), "{stdout}");
    let traj: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&traj_path)?)?;
    let results = traj["results"].as_array().ok_or("results")?;
    // Every frame but perhaps the last (the source ends before its result) is answered,
    // in order.
    assert!(results.len() >= 5, "{} results", results.len());
    let seqs: Vec<u64> = results
        .iter()
        .filter_map(|r| r["sequence"].as_u64())
        .collect();
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recorded_frames_drive_a_ros2_base_over_zenoh() -> TestResult {
    let _turn = ONE_AT_A_TIME.lock().await;
    // 40 pairs of the open floor seen from the start, as a camera would have saved them.
    let dir = write_frames("ros2", 40)?;
    // The robot side of the bridge: a zenoh peer listening on loopback.
    let bport = free_port()?;
    let base_endpoint = format!("tcp/127.0.0.1:{bport}");
    let peer = ZenohEndpoints {
        mode: "peer".into(),
        listen: vec![base_endpoint.clone()],
        ..Default::default()
    }
    .open()
    .await?;
    let state = Arc::new(Mutex::new(FakeBase::default()));
    let sink = state.clone();
    let _cmd_vel = peer
        .declare_subscriber("cmd_vel")
        .callback(move |sample| {
            if let Some(cmd) = decode_twist(&sample.payload().to_bytes())
                && let Ok(mut st) = sink.lock()
            {
                st.cmd = cmd;
                st.last_cmd = Some(std::time::Instant::now());
                st.received.push(cmd);
            }
        })
        .await
        .map_err(zerr)?;
    let odom = peer.declare_publisher("odom").await.map_err(zerr)?;
    let physics_state = state.clone();
    let physics = tokio::spawn(async move {
        let dt = 0.05;
        let mut tick = tokio::time::interval(Duration::from_secs_f64(dt));
        let mut t = 0.0;
        loop {
            tick.tick().await;
            t += dt;
            let bytes = {
                let Ok(mut st) = physics_state.lock() else {
                    break;
                };
                if st
                    .last_cmd
                    .is_none_or(|c| c.elapsed() > Duration::from_millis(500))
                {
                    st.cmd = (0.0, 0.0);
                }
                let (v, w) = st.cmd;
                let th = st.pose[2];
                st.pose[0] += v * dt * th.cos();
                st.pose[1] += v * dt * th.sin();
                st.pose[2] += w * dt;
                stereonav_agent::cdr::encode_odometry(t, st.pose[0], st.pose[1], st.pose[2], v, w)
            };
            if odom.put(bytes).await.is_err() {
                break;
            }
        }
    });
    let svc = serve(&[])?;
    let grpc = svc.grpc;
    let traj_path = dir.join("traj.json");
    let out = tokio::process::Command::new(binary("stereonav-agent")?)
        .args(["--server", &format!("http://127.0.0.1:{grpc}")])
        .args(["--robot-id", "ros2-scout", "--frames"])
        .arg(&dir)
        .args(["--ros2-base", &base_endpoint, "--goal", "0.8,0"])
        .args(["--capture-hz", "5", "--result-timeout-ms", "1500"])
        .args(["--max-seconds", "30", "--trajectory-out"])
        .arg(&traj_path)
        .output()
        .await?;
    physics.abort();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "agent failed: {stdout} {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("\"reached\""),
        "{stdout}, base got {} commands, at {:?}",
        state.lock().map_or(0, |s| s.received.len()),
        state.lock().map(|s| s.pose).ok()
    );
    let traj: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&traj_path)?)?;
    let (pose, received) = {
        let st = state.lock().map_err(|_| "poisoned")?;
        (st.pose, st.received.clone())
    };
    // The base drove forward on the agent's commands, to the goal, and was stopped.
    assert!(pose[0] > 0.55, "base at {pose:?}");
    assert!(pose[1].abs() < 0.15, "base at {pose:?}");
    assert!(
        received.iter().any(|c| c.0 > 0.1),
        "no forward command among {}",
        received.len()
    );
    assert_eq!(
        received.last(),
        Some(&(0.0, 0.0)),
        "last command not a stop"
    );
    // TRAJ.json records the base's odometry (a real base knows no truth).
    let last = &traj["poses"][traj["poses"].as_array().map_or(0, |p| p.len()) - 1];
    assert!(
        (last[1].as_f64().unwrap_or(0.0) - pose[0]).abs() < 0.1,
        "{last} vs {pose:?}"
    );
    let _ = peer.close().await;
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}
