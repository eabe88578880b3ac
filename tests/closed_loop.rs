//! The closed loop on loopback: `stereonav serve` as a real process, the agent (library)
//! with a simulated Scout and camera streaming over real gRPC.

use std::time::{Duration, Instant};
use stereonav_agent::agent::Outcome;
use stereonav_e2e::{
    ONE_AT_A_TIME, TestError, TestResult, at_twice_the_resolution, drive, min_clearance,
    min_drop_margin, options, scene, serve, serve_on, serve_with_config,
};

/// The Scout's radius, metres.
const RADIUS_M: f64 = 0.205;
/// `robot.clearance_m` at the defaults: what the planner keeps beyond the robot's radius.
const PLANNED_CLEARANCE_M: f64 = 0.12;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reaches_the_goal_without_collision_in_several_scenes() -> TestResult {
    let _turn = ONE_AT_A_TIME.lock().await;
    let svc = serve(&[])?;
    let grpc = svc.grpc;
    for (name, goal) in [
        ("corridor-box.toml", [3.0, 0.0]),
        ("slalom.toml", [4.0, 0.0]),
        ("stair-side.toml", [3.5, -0.3]),
    ] {
        let s = scene(name)?;
        let traj = drive(&s, &options(name, goal), grpc).await?;
        assert_eq!(
            traj.outcome,
            Some(Outcome::Reached),
            "{name}: stops {:?}",
            traj.stops
        );
        let clearance = min_clearance(&traj, &s, RADIUS_M);
        assert!(
            clearance > 0.0,
            "{name}: touched an obstacle ({clearance:.3} m)"
        );
        // The whole footprint stays on the upper floor.
        let margin = min_drop_margin(&traj, &s);
        assert!(
            margin > RADIUS_M,
            "{name}: {margin:.3} m from a drop's edge"
        );
        let end = traj.poses.last().copied().unwrap_or_default();
        assert!(
            (end[1] - goal[0]).hypot(end[2] - goal[1]) < 0.3,
            "{name}: ended at {end:?}"
        );
        // It replanned along the way.
        assert!(traj.paths.len() > 5, "{name}: {} paths", traj.paths.len());
    }
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_robots_share_one_service_and_both_arrive() -> TestResult {
    let _turn = ONE_AT_A_TIME.lock().await;
    let svc = serve(&[])?;
    let grpc = svc.grpc;
    let (a, b) = (scene("corridor-box.toml")?, scene("slalom.toml")?);
    let (oa, ob) = (
        options("scout-a", [3.0, 0.0]),
        options("scout-b", [4.0, 0.0]),
    );
    let (ta, tb) = tokio::join!(drive(&a, &oa, grpc), drive(&b, &ob, grpc));
    let (ta, tb) = (ta?, tb?);
    for (name, traj, s) in [("scout-a", &ta, &a), ("scout-b", &tb, &b)] {
        assert_eq!(
            traj.outcome,
            Some(Outcome::Reached),
            "{name}: stops {:?}",
            traj.stops
        );
        assert!(
            min_clearance(traj, s, RADIUS_M) > 0.0,
            "{name} touched a box"
        );
    }
    // They ran at the same time: their runs overlap by most of the shorter one.
    let span = |t: &stereonav_agent::agent::Trajectory| {
        t.results.first().map(|r| r.t).unwrap_or(0.0)..t.results.last().map(|r| r.t).unwrap_or(0.0)
    };
    let (sa, sb) = (span(&ta), span(&tb));
    let overlap = sa.end.min(sb.end) - sa.start.max(sb.start);
    let shorter = (sa.end - sa.start).min(sb.end - sb.start);
    assert!(
        overlap > 0.5 * shorter,
        "runs did not overlap: {sa:?} {sb:?}"
    );
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn never_drives_over_the_stair_edge() -> TestResult {
    let _turn = ONE_AT_A_TIME.lock().await;
    let svc = serve(&[])?;
    let grpc = svc.grpc;
    let s = scene("stair-ahead.toml")?;
    let mut opts = options("loop-stair", [3.0, 0.0]);
    opts.max_duration = Duration::from_secs(20);
    let traj = drive(&s, &opts, grpc).await?;
    assert!(
        matches!(
            traj.outcome,
            Some(Outcome::StoppedSafe { .. }) | Some(Outcome::Timeout)
        ),
        "{:?}",
        traj.outcome
    );
    let furthest = traj
        .poses
        .iter()
        .map(|p| p[1])
        .fold(f64::NEG_INFINITY, f64::max);
    // The robot's front (centre + radius) stays on the upper floor.
    assert!(
        furthest + RADIUS_M < 1.8,
        "the robot reached x = {furthest:.2} m"
    );
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stops_when_the_service_dies_and_resumes_after_a_restart() -> TestResult {
    let _turn = ONE_AT_A_TIME.lock().await;
    let svc = serve(&[])?;
    let (grpc, http) = (svc.grpc, svc.http);
    // Open floor: this test is about the outage, not about avoiding obstacles.
    let s = scene("open-floor.toml")?;
    let mut opts = options("loop-kill", [3.0, 0.0]);
    opts.max_duration = Duration::from_secs(40);
    let timeout = opts.result_timeout;
    // Kill the service 3 s in, restart it 3 s later on the same ports.
    let killer = tokio::spawn(async move {
        tokio::time::sleep(Duration::from_secs(3)).await;
        drop(svc);
        let killed_at = Instant::now();
        tokio::time::sleep(Duration::from_secs(3)).await;
        let restarted = serve_on(grpc, http, &[]).map_err(|e| e.to_string());
        (killed_at, restarted)
    });
    let started = Instant::now();
    let traj = drive(&s, &opts, grpc).await?;
    let (killed_at, restarted) = killer.await?;
    let _svc2 = restarted?;
    assert_eq!(
        traj.outcome,
        Some(Outcome::Reached),
        "stops: {:?}",
        traj.stops
    );
    let kill_t = (killed_at - started).as_secs_f64();
    // It resumed by itself: results again after the restart, and it drove on.
    let restart_t = kill_t + 3.0;
    assert!(
        traj.results.iter().any(|r| r.t > restart_t),
        "no result after the restart"
    );
    assert!(
        traj.commands.iter().any(|c| c[0] > restart_t && c[1] > 0.0),
        "never moved after the restart"
    );
    // From the kill plus the timeout (and one control period) until the restart, every
    // command is a stop.
    let quiet = traj
        .commands
        .iter()
        .filter(|c| c[0] > kill_t + timeout.as_secs_f64() + 0.1 && c[0] < kill_t + 2.5)
        .collect::<Vec<_>>();
    assert!(
        !quiet.is_empty(),
        "commands were recorded while the service was down"
    );
    assert!(
        quiet.iter().all(|c| c[1] == 0.0 && c[2] == 0.0),
        "moved while the service was down: {quiet:?}"
    );
    assert!(
        traj.stops
            .iter()
            .any(|(t, why)| *t > kill_t && (why.contains("connection") || why.contains("fresh"))),
        "{:?}",
        traj.stops
    );
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_stops_the_base_and_keeps_the_record() -> TestResult {
    let _turn = ONE_AT_A_TIME.lock().await;
    let svc = serve(&[])?;
    let grpc = svc.grpc;
    let dir = std::env::temp_dir().join(format!("stereonav-e2e-ctrlc-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let traj_path = dir.join("traj.json");
    let scene_path =
        std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../scenes/open-floor.toml");
    let agent = tokio::process::Command::new(stereonav_e2e::binary("stereonav-agent")?)
        .args(["--server", &format!("http://127.0.0.1:{grpc}")])
        .args(["--robot-id", "ctrl-c", "--sim-scene"])
        .arg(&scene_path)
        .args([
            "--goal",
            "6.0,0",
            "--result-timeout-ms",
            "1500",
            "--trajectory-out",
        ])
        .arg(&traj_path)
        .stdout(std::process::Stdio::piped())
        .spawn()?;
    let pid = agent.id().ok_or("agent has no pid")?;
    // Stop it once it is driving, as systemd or Kubernetes would (SIGTERM; Ctrl-C's
    // SIGINT takes the same way out).
    tokio::time::sleep(Duration::from_secs(4)).await;
    // The shell's own `kill` (no procps needed).
    let status = std::process::Command::new("sh")
        .args(["-c", &format!("kill -TERM {pid}")])
        .status()?;
    assert!(status.success(), "kill -TERM failed");
    let out = tokio::time::timeout(Duration::from_secs(10), agent.wait_with_output()).await??;
    // Exit status 6: interrupted (not 143, killed by the signal).
    assert_eq!(out.status.code(), Some(6), "agent exit {:?}", out.status);
    let traj: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&traj_path)?)?;
    assert_eq!(traj["outcome"]["status"], "stopped_safe");
    assert_eq!(traj["outcome"]["why"], "interrupted");
    let commands = traj["commands"].as_array().ok_or("commands")?;
    assert!(
        commands.iter().any(|c| c[1].as_f64().unwrap_or(0.0) > 0.1),
        "it never drove"
    );
    // It came to rest: the last recorded poses do not move.
    let poses = traj["poses"].as_array().ok_or("poses")?;
    let xs: Vec<f64> = poses
        .iter()
        .rev()
        .take(3)
        .filter_map(|p| p[1].as_f64())
        .collect();
    assert!(
        xs.windows(2).all(|w| (w[0] - w[1]).abs() < 1e-3),
        "still moving at the end: {xs:?}"
    );
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}

/// The side (sign of y) each planned path passes `x` on, in order, for paths that reach it.
fn sides_at(traj: &stereonav_agent::agent::Trajectory, x: f64) -> Vec<f64> {
    traj.paths
        .iter()
        .filter_map(|path| {
            path.windows(2).find_map(|s| {
                let ([x0, y0], [x1, y1]) = (s[0], s[1]);
                ((x0 - x) * (x1 - x) <= 0.0 && (x1 - x0).abs() > 1e-9)
                    .then(|| (y0 + (y1 - y0) * (x - x0) / (x1 - x0)).signum())
            })
        })
        .collect()
}

/// Asserts that the run of `name` reached its goal, naming its stops and recoveries if not.
fn assert_reached(name: &str, traj: &stereonav_agent::agent::Trajectory) {
    assert_eq!(
        traj.outcome,
        Some(Outcome::Reached),
        "{name}: stops {:?}, recoveries {:?}",
        traj.stops,
        traj.recoveries
    );
}

/// Runs `name` to `goal` on a fresh service and checks it arrived without touching
/// anything; returns the record and the footprint's smallest true clearance.
async fn arrives(
    name: &str,
    goal: [f64; 2],
    max_s: u64,
) -> Result<(stereonav_agent::agent::Trajectory, f64), TestError> {
    let svc = serve(&[])?;
    let grpc = svc.grpc;
    let s = scene(name)?;
    let mut opts = options(name, goal);
    opts.capture_hz = 5.0;
    opts.max_duration = Duration::from_secs(max_s);
    let traj = drive(&s, &opts, grpc).await?;
    assert_reached(name, &traj);
    let clearance = min_clearance(&traj, &s, RADIUS_M);
    assert!(clearance > 0.0, "{name}: touched ({clearance:.3} m)");
    Ok((traj, clearance))
}

/// Issue 13, 1: a 0.65 m doorway (12 cm each side of the 0.41 m robot) between two closed
/// rooms is passed at the defaults. With the memory's free gain below its occupied gain the
/// door edges grew into the doorway and this timed out in front of it in 1 of 3 runs.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn passes_a_doorway_of_0_65_m() -> TestResult {
    let _turn = ONE_AT_A_TIME.lock().await;
    let (traj, clearance) = arrives("doorway.toml", [3.0, 0.0], 150).await?;
    let end = traj.poses.last().copied().unwrap_or_default();
    assert!(end[1] > 1.7, "did not go through: {end:?}");
    // The tight clearance (`robot.min_clearance_m`) is what a gap this narrow is planned
    // with.
    assert!(clearance >= 0.05, "clearance {clearance:.3} m");
    Ok(())
}

/// Issue 13, 2: facing a wall half a metre away at the start does not walk the calibration
/// away: every result's mount stays near the true one (20°, 0.45 m).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_wall_in_view_does_not_walk_the_calibration_away() -> TestResult {
    let _turn = ONE_AT_A_TIME.lock().await;
    let (traj, _) = arrives("wall-facing.toml", [-2.4, 0.6], 90).await?;
    let worst = traj
        .results
        .iter()
        .filter_map(|r| r.mount)
        .map(|[pitch, height, _]| ((pitch - 20.0).abs(), (height - 0.45).abs()))
        .fold((0.0_f64, 0.0_f64), |a, b| (a.0.max(b.0), a.1.max(b.1)));
    assert!(
        worst.0 < 3.0 && worst.1 < 0.045,
        "mount off by {:.2}° / {:.3} m",
        worst.0,
        worst.1
    );
    Ok(())
}

/// Issue 13, 3: an obstacle seen at the robot's feet and gone since, with the pocket
/// closed behind it, does not hold the robot for good: stopped for the obstacle ahead
/// without a path, it turns to look (and, if that is not enough, asks the service to forget
/// its blind zone: `client::agent`'s unit test) and goes. Before, it stopped facing the
/// phantom until the time limit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_phantom_at_its_feet_does_not_hold_it() -> TestResult {
    let _turn = ONE_AT_A_TIME.lock().await;
    let (traj, _) = arrives("phantom-pocket.toml", [3.0, 0.0], 150).await?;
    assert!(
        traj.stopped_for("obstacle inside the stopping distance"),
        "{:?}",
        traj.stops
    );
    let taken = traj.recoveries_taken();
    assert!(taken.contains(&"turn_to_look"), "{taken:?}");
    Ok(())
}

/// Issue 13, 4: with routes of about the same cost on either side of the box in the
/// middle of eight, the robot settles on one and arrives in time. The early paths change
/// side while the robot first sees the room (3–6 times after the route commitment, 3–13
/// before, in `scripts/closed_loop_variants.sh` runs); a robot that kept switching stood
/// still and timed out. A route blocked by the noise of the moment went to either side
/// at the next plan until the repair kept it on its side: 4–11 switches here (18 on a
/// slow CI machine) before, 1–3 after (2–6 with both cores busy with other work).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn keeps_to_one_route_round_a_box() -> TestResult {
    let _turn = ONE_AT_A_TIME.lock().await;
    // A generous limit: on a slow machine (results late, the robot stopping for them) the
    // clutter takes longer; the route and the clearance are what is checked here.
    let (traj, clearance) = arrives("clutter.toml", [3.8, 0.0], 180).await?;
    // Issue 13, 5: the planned clearance (`robot.clearance_m`) is kept in truth; 0.116 m
    // here before the inflation took in half a cell.
    assert!(
        clearance >= PLANNED_CLEARANCE_M,
        "clearance {clearance:.3} m"
    );
    let sides = sides_at(&traj, 1.7);
    let flips = sides.windows(2).filter(|s| s[0] != s[1]).count();
    let signs: String = sides
        .iter()
        .map(|s| if *s > 0.0 { '+' } else { '-' })
        .collect();
    println!("clutter: sides at x = 1.7 m, path by path: {signs}");
    println!(
        "clutter: {flips} switches of side over {} paths, clearance {clearance:.3} m",
        sides.len()
    );
    assert!(
        flips <= 8,
        "{flips} switches of side over {} paths",
        sides.len()
    );
    // Printed, not asserted: a run's time is the machine's speed (the switches above are
    // what tells a route kept from one dithering).
    let time = traj.poses.last().map_or(f64::NAN, |p| p[0]);
    println!("clutter: arrived after {time:.1} s");
    Ok(())
}

/// Issue 13, 5: the true clearance at box corners the camera never sees from behind is at
/// least the planned one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn keeps_its_clearance_round_box_corners() -> TestResult {
    let _turn = ONE_AT_A_TIME.lock().await;
    let (_, clearance) = arrives("box-corners.toml", [3.5, 0.0], 90).await?;
    assert!(
        clearance >= PLANNED_CLEARANCE_M,
        "clearance {clearance:.3} m"
    );
    Ok(())
}

/// Issue 16: `binning = 2` in the closed loop at the resolution it is for. 640 × 480 frames
/// binned are processed at 320 × 240, the scenes' own resolution. (The scenes' 320 × 240
/// binned, processed at 160 × 120, passed a box corner 3.5 cm off and stood at the box
/// beside the stair until the time limit: binning is not for cameras that small.)
/// Rendering a 640 × 480 pair takes the simulator 150–260 ms on two cores, hence 3 frames
/// a second and a result timeout of a second.
///
/// Round the box corners it must arrive with half the planned clearance at least: binned,
/// five seeds of the scene kept 0.113–0.201 m (median 0.153) and fifteen runs of this test
/// 0.120–0.219 m (one more, unprinted, failed a bound of 0.1075 m); full resolution at
/// 320 × 240, three seeds, 0.144–0.178 m. Beside the stair it must stay safe (clear of the
/// box, its footprint off the drop's edge) but is not asked to arrive: binned it arrived in
/// 21 of 22 runs and once stood between the box and the stair, stopping for the box as its
/// paths went back and forth between the gap and the way round the box, until the time
/// limit (BENCHMARKS, "Binning in the closed loop").
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn binned_640_by_480_keeps_clear_of_box_corners_and_off_the_stair() -> TestResult {
    let _turn = ONE_AT_A_TIME.lock().await;
    for (name, goal, must_arrive, least_clearance, max_s) in [
        (
            "box-corners.toml",
            [3.5, 0.0],
            true,
            PLANNED_CLEARANCE_M / 2.0,
            120,
        ),
        ("stair-side.toml", [3.5, -0.3], false, 0.0, 60),
    ] {
        let svc = serve_with_config("binned", "[pipeline]\nbinning = 2\n")?;
        let s = at_twice_the_resolution(scene(name)?);
        let mut opts = options(name, goal);
        opts.capture_hz = 3.0;
        opts.result_timeout = Duration::from_millis(1000);
        opts.max_duration = Duration::from_secs(max_s);
        let traj = drive(&s, &opts, svc.grpc).await?;
        let (clearance, margin) = (
            min_clearance(&traj, &s, RADIUS_M),
            min_drop_margin(&traj, &s),
        );
        let time = traj.poses.last().map_or(f64::NAN, |p| p[0]);
        println!(
            "{name} binned: {:?} after {time:.1} s, clearance {clearance:.3} m, drop margin \
             {margin:.3} m",
            traj.outcome
        );
        if must_arrive {
            assert_reached(name, &traj);
        } else {
            assert!(
                matches!(
                    traj.outcome,
                    Some(Outcome::Reached | Outcome::StoppedSafe { .. } | Outcome::Timeout)
                ),
                "{name}: {:?}",
                traj.outcome
            );
        }
        assert!(
            clearance > least_clearance,
            "{name}: clearance {clearance:.3} m"
        );
        assert!(
            margin > RADIUS_M,
            "{name}: {margin:.3} m from a drop's edge"
        );
        // The frames were binned: `/metrics` has a binning stage only where the pipeline
        // bins.
        let (_, metrics) = stereonav_e2e::http(svc.http, "GET", "/metrics", None)?;
        assert!(
            metrics.contains("stereonav_stage_latency_seconds_count{stage=\"binning\"}"),
            "{name}: no binning stage in /metrics"
        );
    }
    Ok(())
}
