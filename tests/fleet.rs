//! The fleet end to end (issue 17): a Zenoh router, three `stereonav serve --replica-id`
//! processes as its clients, and six simulated robots driving to their goals (four over
//! Zenoh, two over gRPC with two service URLs, the first the replica that crashes) while
//! replicas crash (`kill -9`), join and stop (SIGTERM).
//!
//! What it checks: each robot is answered by the replica rendezvous hashing names for the
//! membership of the moment (results carry `replica_id`), the owner changes only at a
//! membership change, a crashed replica's robots are answered again by their new owner
//! within the lease and a second, with their calibration history from before the crash;
//! a stopping replica's robots move with a short gap; every robot reaches its goal.

use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use stereonav_agent::agent::{Outcome, Trajectory};
use stereonav_agent::transport::{FailoverTransport, GrpcTransport, Transport, ZenohTransport};
use stereonav_common::zenoh_link::ZenohEndpoints;
use stereonav_e2e::{
    ONE_AT_A_TIME, Service, TestError, TestResult, answers_after_the_last_frame, binary,
    drive_with, free_port, http, options, scene, serve,
};
use stereonav_server::fleet::owner_of;

/// The replicas' and the router's Zenoh link lease, ms: a crash costs this, then the
/// router drops the crashed replica's token.
const LEASE_MS: u64 = 1000;
/// When the test crashes, adds and stops replicas, seconds after the robots start.
const CRASH_AT_S: f64 = 5.0;
const JOIN_AT_S: f64 = 10.0;
const STOP_AT_S: f64 = 14.0;

/// How long after a crash or a join the new owners' calibration is read, seconds (the
/// history keeps the last 50 frames' events: at 2 Hz, 25 s back).
const CHECK_AFTER_S: f64 = 3.0;

/// The robot's calibration at `svc`: estimated, and its history reaching back before
/// `before_unix_ns` (the state came with the robot; a fresh session would start there).
fn calibration_from_before(svc: &Service, robot: &str, before_unix_ns: i64) -> TestResult {
    let (status, body) = http(
        svc.http,
        "GET",
        &format!("/v1/robots/{robot}/calibration"),
        None,
    )?;
    assert_eq!(status, 200, "{robot}: {body}");
    let v: serde_json::Value = serde_json::from_str(&body)?;
    assert_eq!(v["source"], "estimated", "{robot}: {body}");
    let history = v["history"].as_array().ok_or("no history")?;
    let oldest = history
        .first()
        .and_then(|e| e["time_ns"].as_i64())
        .ok_or("empty history")?;
    println!(
        "{robot}: {} calibration events, the oldest {:.1} s before the change",
        history.len(),
        (before_unix_ns - oldest) as f64 / 1e9
    );
    assert!(
        oldest < before_unix_ns,
        "{robot}: its history starts after the change"
    );
    Ok(())
}

/// How long after a membership change a result may still come from the old owner, seconds.
const SETTLE_S: f64 = 1.5;

/// A gRPC robot's reconnection after its replica crashed: the agent's first backoff, the
/// next URL, and the owner subscribing again, seconds.
const RECONNECT_S: f64 = 4.0;

/// `/v1/robots` of a replica: robot id → owner.
fn fleet_robots(svc: &Service) -> Result<std::collections::BTreeMap<String, String>, TestError> {
    let (status, body) = http(svc.http, "GET", "/v1/robots", None)?;
    assert_eq!(status, 200, "{body}");
    let v: serde_json::Value = serde_json::from_str(&body)?;
    Ok(v["robots"]
        .as_array()
        .ok_or("no robots")?
        .iter()
        .filter_map(|r| {
            Some((
                r["robot_id"].as_str()?.to_owned(),
                r["owner"].as_str()?.to_owned(),
            ))
        })
        .collect())
}

/// A running Zenoh router (the test helper), killed on drop.
struct Router(std::process::Child);

impl Drop for Router {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A router on a free loopback endpoint, and a folder with the replicas' serve.toml (the
/// test's lease): (endpoint, router, folder, config).
fn fleet_setup(
    tag: &str,
) -> Result<(String, Router, std::path::PathBuf, std::path::PathBuf), TestError> {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port()?);
    let router = router(&endpoint)?;
    let dir = std::env::temp_dir().join(format!("stereonav-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let config = dir.join("serve.toml");
    std::fs::write(&config, format!("[zenoh]\nlease_ms = {LEASE_MS}\n"))?;
    Ok((endpoint, router, dir, config))
}

/// Starts the router and waits until it accepts connections: a replica whose router is
/// not there yet fails its start (a Zenoh client gives up when it cannot connect).
fn router(endpoint: &str) -> Result<Router, TestError> {
    let child = std::process::Command::new(binary("zenoh-router")?)
        .args(["--listen", endpoint, "--lease-ms", &LEASE_MS.to_string()])
        .stderr(std::process::Stdio::null())
        .spawn()?;
    let router = Router(child);
    let addr: std::net::SocketAddr = endpoint.trim_start_matches("tcp/").parse()?;
    let deadline = Instant::now() + Duration::from_secs(20);
    while std::net::TcpStream::connect_timeout(&addr, Duration::from_millis(200)).is_err() {
        if Instant::now() > deadline {
            return Err(format!("the router did not listen on {endpoint} in 20 s").into());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(router)
}

fn replica(id: &str, router: &str, config: &std::path::Path) -> Result<Service, TestError> {
    serve(&[
        "--replica-id",
        id,
        "--zenoh-mode",
        "client",
        "--zenoh-connect",
        router,
        "--config",
        config.to_str().ok_or("config path")?,
    ])
}

/// Four robot ids of which `replicas[0]` owns two and the others one each.
fn robot_ids(replicas: &[&str]) -> Vec<String> {
    let mut chosen: Vec<String> = Vec::new();
    let mut counts = vec![0usize; replicas.len()];
    let wanted = [2, 1, 1];
    for k in 0.. {
        let id = format!("fleet-robot-{k}");
        let owner = owner_of(&id, replicas.iter().copied()).unwrap_or_default();
        let i = replicas.iter().position(|r| *r == owner).unwrap_or(0);
        if counts[i] < wanted[i] {
            counts[i] += 1;
            chosen.push(id);
        }
        if chosen.len() == 4 {
            break;
        }
    }
    chosen
}

/// The replica ids of a trajectory's results with their times, seconds.
fn answers(traj: &Trajectory) -> Vec<(f64, &str)> {
    traj.results
        .iter()
        .map(|r| (r.t, r.replica_id.as_str()))
        .collect()
}

/// The membership's owner, for the replicas alive in `[from, to)` seconds.
fn owner_during<'a>(robot: &str, alive: &[&'a str]) -> &'a str {
    owner_of(robot, alive.iter().copied()).unwrap_or_default()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fleet_shares_robots_and_hands_them_over() -> TestResult {
    let _turn = ONE_AT_A_TIME.lock().await;
    let (endpoint, _router, dir, config) = fleet_setup("fleet")?;
    let names = ["replica-a", "replica-b", "replica-c"];
    let mut replicas: Vec<Option<Service>> = Vec::new();
    for id in names {
        replicas.push(Some(replica(id, &endpoint, &config)?));
    }
    tokio::time::sleep(Duration::from_millis(1500)).await;
    // replica-a owns two Zenoh robots: it is the one that crashes.
    let zenoh_robots = robot_ids(&names);
    let grpc_robots = ["fleet-grpc-0".to_owned(), "fleet-grpc-1".to_owned()];
    let robots: Vec<String> = zenoh_robots.iter().chain(&grpc_robots).cloned().collect();
    let grpc_urls = [
        replicas[0].as_ref().ok_or("replica-a")?.url(),
        replicas[2].as_ref().ok_or("replica-c")?.url(),
    ];
    let s = scene("open-floor.toml")?;
    let start = Instant::now();
    let mut drives = Vec::new();
    for robot in &robots {
        let transport: Box<dyn Transport> = if grpc_robots.contains(robot) {
            let each = grpc_urls
                .iter()
                .map(|url| {
                    Box::new(GrpcTransport {
                        url: url.clone(),
                        token: None,
                        ca_pem: None,
                        identity_pem: None,
                    }) as Box<dyn Transport>
                })
                .collect();
            Box::new(FailoverTransport::new(each).ok_or("no URL")?)
        } else {
            Box::new(ZenohTransport {
                endpoints: ZenohEndpoints::client_of(&endpoint),
                key_prefix: "stereonav".into(),
                robot_id: robot.clone(),
            })
        };
        // Far enough that every robot still drives when the last phase (SIGTERM at 14 s)
        // begins: at 3.5 m they arrived at 13.2–13.6 s once a takeover kept their route.
        let (s, mut opts) = (s.clone(), options(robot, [4.5, 0.0]));
        opts.capture_hz = 2.0;
        drives.push(tokio::spawn(async move {
            drive_with(&s, &opts, transport.as_ref()).await
        }));
    }
    let at = |s: f64| start + Duration::from_secs_f64(s);
    tokio::time::sleep_until(at(CRASH_AT_S).into()).await;
    let crash_unix_ns = SystemTime::now().duration_since(UNIX_EPOCH)?.as_nanos() as i64;
    if let Some(mut victim) = replicas[0].take() {
        victim.kill()?;
    }
    // The crashed replica's robots, at their new owners: calibration from before the crash.
    tokio::time::sleep_until(at(CRASH_AT_S + CHECK_AFTER_S).into()).await;
    let after_crash = ["replica-b", "replica-c"];
    for robot in robots
        .iter()
        .filter(|r| owner_during(r, &names) == "replica-a")
    {
        let owner = owner_during(robot, &after_crash);
        let svc = replicas[names.iter().position(|n| *n == owner).ok_or("owner")?]
            .as_ref()
            .ok_or("owner")?;
        calibration_from_before(svc, robot, crash_unix_ns)?;
        // The same from a replica that does not own it: REST asks the owner.
        let other = if owner == "replica-b" { 2 } else { 1 };
        calibration_from_before(
            replicas[other].as_ref().ok_or("replica")?,
            robot,
            crash_unix_ns,
        )?;
    }
    // Any replica lists the whole fleet with each robot's owner, and the membership.
    let b = replicas[1].as_ref().ok_or("replica-b")?;
    let (status, body) = http(b.http, "GET", "/v1/replicas", None)?;
    assert_eq!(status, 200, "{body}");
    let v: serde_json::Value = serde_json::from_str(&body)?;
    let members: Vec<&str> = v["replicas"]
        .as_array()
        .ok_or("no replicas")?
        .iter()
        .filter_map(|r| r["replica_id"].as_str())
        .collect();
    assert_eq!(members, after_crash, "{body}");
    let listed = fleet_robots(b)?;
    for robot in &robots {
        assert_eq!(
            listed.get(robot).map(String::as_str),
            Some(owner_during(robot, &after_crash)),
            "{robot} in /v1/robots {listed:?}"
        );
    }
    // A robot's console picture from a replica that does not own it: relayed from its
    // owner, which starts drawing at the first request (404 until its next frame).
    let relayed = robots
        .iter()
        .find(|r| owner_during(r, &after_crash) == "replica-b")
        .ok_or("no robot at replica-b")?;
    let c = replicas[2].as_ref().ok_or("replica-c")?;
    let asked = Instant::now();
    let picture = loop {
        let (status, body) = http(
            c.http,
            "GET",
            &format!("/v1/robots/{relayed}/view.png"),
            None,
        )?;
        if status == 200 || asked.elapsed() > Duration::from_secs(3) {
            break (status, body);
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    println!(
        "{relayed}: picture relayed by replica-c after {:.2} s",
        asked.elapsed().as_secs_f64()
    );
    assert_eq!(picture.0, 200, "{}", picture.1);
    assert!(picture.1.contains("PNG"), "not a PNG");
    tokio::time::sleep_until(at(JOIN_AT_S).into()).await;
    let joined_unix_ns = SystemTime::now().duration_since(UNIX_EPOCH)?.as_nanos() as i64;
    let joiner = replica("replica-d", &endpoint, &config)?;
    tokio::time::sleep_until(at(JOIN_AT_S + CHECK_AFTER_S).into()).await;
    let after_join = ["replica-b", "replica-c", "replica-d"];
    for robot in &robots {
        if owner_during(robot, &after_join) == "replica-d" {
            calibration_from_before(&joiner, robot, joined_unix_ns)?;
        }
    }
    tokio::time::sleep_until(at(STOP_AT_S).into()).await;
    // The replica that stops: replica-b, handing its robots to c and d.
    let stopped_at = start.elapsed().as_secs_f64();
    if let Some(b) = replicas[1].as_mut() {
        b.terminate()?;
        b.wait()?;
    }
    let mut trajectories = Vec::new();
    for d in drives {
        trajectories.push(d.await??);
    }
    let phases: [(f64, Vec<&str>); 4] = [
        (0.0, names.to_vec()),
        (CRASH_AT_S, vec!["replica-b", "replica-c"]),
        (JOIN_AT_S, vec!["replica-b", "replica-c", "replica-d"]),
        (stopped_at, vec!["replica-c", "replica-d"]),
    ];
    // A membership change takes effect within this long (the crash: the lease first),
    // with room for a frame the old owner was still processing (its result comes after
    // the change; a slow machine's frames take most of a second).
    let settle_s = |phase: usize| {
        if phase == 1 {
            LEASE_MS as f64 / 1e3 + SETTLE_S
        } else {
            SETTLE_S
        }
    };
    for (robot, traj) in robots.iter().zip(&trajectories) {
        let seen = answers(traj);
        println!(
            "{robot}: {:?} after {:.1} s at x {:.2} m, {} results, {} stops; owners by phase {:?}",
            traj.outcome,
            traj.poses.last().map_or(0.0, |p| p[0]),
            traj.poses.last().map_or(0.0, |p| p[1]),
            seen.len(),
            traj.stops.len(),
            phases
                .iter()
                .map(|(_, alive)| owner_during(robot, alive))
                .collect::<Vec<_>>()
        );
        assert_eq!(
            traj.outcome,
            Some(Outcome::Reached),
            "{robot}: stops {:?}",
            traj.stops
        );
        for (i, (from, alive)) in phases.iter().enumerate() {
            let to = phases.get(i + 1).map_or(f64::INFINITY, |p| p.0);
            let expected = owner_during(robot, alive);
            // After the change has settled, until the next one: only the expected owner.
            // The agent stamps a result when it arrives, up to its processing later.
            let wrong: Vec<_> = seen
                .iter()
                .filter(|(t, r)| *t >= from + settle_s(i) && *t < to && *r != expected)
                .collect();
            assert!(
                wrong.is_empty(),
                "{robot}: answered by {wrong:?} in phase {i}, owner {expected}"
            );
        }
        // Each owner answers one stretch: no replica comes back after another answered.
        let mut stretches: Vec<&str> = Vec::new();
        for (_, r) in &seen {
            if stretches.last() != Some(r) {
                assert!(
                    !stretches.contains(r),
                    "{robot}: owners {stretches:?} then {r}"
                );
                stretches.push(r);
            }
        }
    }
    // The crashed replica's robots: answered again within the lease and a second; the
    // gRPC robots, streaming to it, once they have reconnected to the next URL.
    for (robot, traj) in robots.iter().zip(&trajectories) {
        let is_grpc = grpc_robots.contains(robot);
        if owner_during(robot, &names) != "replica-a" && !is_grpc {
            continue;
        }
        let first_after = answers(traj)
            .into_iter()
            .find(|(t, r)| *t > CRASH_AT_S && *r != "replica-a")
            .map(|(t, _)| t)
            .ok_or("no result after the crash")?;
        let gap = first_after - CRASH_AT_S;
        println!("{robot}: first result {gap:.2} s after the crash");
        let allowed = LEASE_MS as f64 / 1e3 + if is_grpc { RECONNECT_S } else { 1.5 };
        assert!(gap <= allowed, "{robot}: {gap:.2} s without results");
    }
    // The stopped replica's robots: a short gap.
    for (robot, traj) in robots.iter().zip(&trajectories) {
        if owner_during(robot, &phases[2].1) != "replica-b" {
            continue;
        }
        let seen = answers(traj);
        let last_b = seen
            .iter()
            .filter(|(_, r)| *r == "replica-b")
            .map(|(t, _)| *t)
            .fold(f64::NAN, f64::max);
        let next = seen
            .iter()
            .find(|(t, r)| *t > last_b && *r != "replica-b")
            .map(|(t, _)| *t)
            .ok_or("no result after the stop")?;
        println!(
            "{robot}: {:.2} s between replica-b's last result and the next",
            next - last_b
        );
        assert!(
            next - last_b < 1.5,
            "{robot}: {:.2} s gap at the graceful stop",
            next - last_b
        );
    }
    // A reset asked of a replica that does not own the robot reaches its owner.
    let robot = &robots[0];
    let owner = owner_during(robot, &phases[3].1);
    let other = if owner == "replica-c" {
        &joiner
    } else {
        replicas[2].as_ref().ok_or("replica-c")?
    };
    let (status, body) = http(
        other.http,
        "POST",
        &format!("/v1/robots/{robot}/calibration/reset"),
        None,
    )?;
    assert_eq!(status, 200, "{body}");
    let v: serde_json::Value = serde_json::from_str(&body)?;
    // The owner's history ends with the reset (a frame still in flight may add one more).
    let history = v["history"].as_array().ok_or("no history")?;
    assert!(
        history
            .iter()
            .rev()
            .take(2)
            .any(|e| e["calibration"]["reason"] == "reset"),
        "no reset at the end of {body}"
    );
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

/// A replica whose machine vanishes (frozen with SIGSTOP: its TCP link stays open and
/// silent, as when a machine loses power or its network) loses its robots when the
/// router's lease runs out, not before: the cost of such a crash is the lease.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_vanished_replica_loses_its_robots_after_the_lease() -> TestResult {
    let _turn = ONE_AT_A_TIME.lock().await;
    let (endpoint, _router, dir, config) = fleet_setup("fleet-frozen")?;
    let names = ["replica-a", "replica-b"];
    let frozen = replica(names[0], &endpoint, &config)?;
    let _other = replica(names[1], &endpoint, &config)?;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    // A robot replica-a owns.
    let robot = (0..)
        .map(|k| format!("frozen-robot-{k}"))
        .find(|r| owner_of(r, names) == Some(names[0]))
        .ok_or("no robot id")?;
    let transport = ZenohTransport {
        endpoints: ZenohEndpoints::client_of(&endpoint),
        key_prefix: "stereonav".into(),
        robot_id: robot.clone(),
    };
    let (s, mut opts) = (scene("open-floor.toml")?, options(&robot, [2.5, 0.0]));
    opts.capture_hz = 2.0;
    let start = Instant::now();
    let drive = tokio::spawn(async move { drive_with(&s, &opts, &transport).await });
    tokio::time::sleep_until((start + Duration::from_secs_f64(CRASH_AT_S)).into()).await;
    frozen.signal("STOP")?;
    let frozen_at = start.elapsed().as_secs_f64();
    let traj = drive.await??;
    let _ = frozen.signal("CONT");
    let first_after = answers(&traj)
        .into_iter()
        .find(|(t, r)| *t > frozen_at && *r == "replica-b")
        .map(|(t, _)| t)
        .ok_or("no result from replica-b after the freeze")?;
    let gap = first_after - frozen_at;
    let lease = LEASE_MS as f64 / 1e3;
    println!(
        "{robot}: first result from replica-b {gap:.2} s after replica-a froze (lease {lease} s); {:?}",
        traj.outcome
    );
    assert_eq!(
        traj.outcome,
        Some(Outcome::Reached),
        "stops {:?}",
        traj.stops
    );
    // Not before the router gave up on the link (after the lease), within it and a second.
    assert!(
        gap >= lease * 0.5,
        "{gap:.2} s: moved before the lease ran out"
    );
    assert!(gap <= lease + 1.5, "{gap:.2} s without results");
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

/// A gRPC stream into a fleet, ended by the robot right after its last frame, still gets
/// that frame's answer from the owner (as a stream to a single service does): the replica
/// ended the relay with the stream, and `fleet_bench.sh hop` counted 39 of 40.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_ended_after_its_last_frame_gets_its_answer_through_the_fleet() -> TestResult {
    let (endpoint, _router, dir, config) = fleet_setup("last-answer")?;
    let r1 = replica("r1", &endpoint, &config)?;
    let scene = stereonav_sim::scenes::room();
    let (camera, rendered) = (scene.camera_model()?, stereonav_sim::render(&scene)?);
    let request = |sequence: u64| {
        stereonav_proto::FrameRequest::try_from(stereonav_proto::pb::StereoFrame {
            robot_id: "last-bot".into(),
            sequence,
            capture_time_ns: 1_000_000 * sequence as i64,
            camera: Some(stereonav_proto::pb::Camera::from(&camera)),
            left: Some(stereonav_proto::raw_mono8(&rendered.left)),
            right: Some(stereonav_proto::raw_mono8(&rendered.right)),
            goal: None,
            odom_pose: None,
            forget_blind_zone: false,
        })
        .map_err(Into::into)
    };
    let transport = GrpcTransport {
        url: r1.url(),
        token: None,
        ca_pem: None,
        identity_pem: None,
    };
    let (last, sequences) = answers_after_the_last_frame(transport.open().await?, request).await?;
    assert!(
        sequences.contains(&last),
        "frame {last}'s answer lost when the stream ended: got {sequences:?}"
    );
    let _ = std::fs::remove_dir_all(dir);
    Ok(())
}
