//! The closed loop on loopback: `stereonav serve` as a real process, the agent (library)
//! with a simulated Scout and camera streaming over real gRPC.

use std::net::TcpListener;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use stereonav_agent::agent::{AgentOptions, Outcome, SimCamera, Trajectory, run};
use stereonav_agent::base::{ScoutLimits, SimScout};
use stereonav_agent::transport::GrpcTransport;

type TestResult = Result<(), Box<dyn std::error::Error>>;

/// One closed loop at a time: each runs a service, a renderer and a pipeline on two cores.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

struct Service(Child);

impl Drop for Service {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_port() -> Result<u16, std::io::Error> {
    Ok(TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

fn serve(grpc: u16, http: u16) -> Result<Service, Box<dyn std::error::Error>> {
    let child = Command::new(env!("CARGO_BIN_EXE_stereonav"))
        .args(["serve", "--no-zenoh", "--workers", "2"])
        .args([
            "--grpc-addr",
            &format!("127.0.0.1:{grpc}"),
            "--http-addr",
            &format!("127.0.0.1:{http}"),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()?;
    let deadline = Instant::now() + Duration::from_secs(30);
    while std::net::TcpStream::connect(("127.0.0.1", grpc)).is_err() {
        if Instant::now() > deadline {
            return Err("service did not start".into());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(Service(child))
}

fn scene(name: &str) -> Result<stereonav_sim::Scene, Box<dyn std::error::Error>> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../scenes")
        .join(name);
    Ok(stereonav_sim::Scene::from_toml(
        &std::fs::read_to_string(&path)?,
        name,
    )?)
}

/// Debug builds run the pipeline several times slower than release: a longer result
/// timeout keeps the robot from stopping for stale results between frames.
fn options(robot: &str, goal: [f64; 2]) -> AgentOptions {
    AgentOptions {
        robot_id: robot.into(),
        goal,
        capture_hz: 4.0,
        result_timeout: Duration::from_millis(if cfg!(debug_assertions) { 1500 } else { 300 }),
        max_duration: Duration::from_secs(90),
        ..Default::default()
    }
}

async fn drive(
    scene: &stereonav_sim::Scene,
    opts: &AgentOptions,
    grpc: u16,
) -> Result<Trajectory, Box<dyn std::error::Error>> {
    let mut base = SimScout::new(scene, ScoutLimits::default());
    let mut camera = SimCamera::new(scene)?;
    let transport = GrpcTransport {
        url: format!("http://127.0.0.1:{grpc}"),
    };
    let (_stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    Ok(run(opts, &mut base, &mut camera, &transport, stop_rx).await)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn never_drives_over_the_stair_edge() -> TestResult {
    let _turn = ONE_AT_A_TIME.lock().await;
    let (grpc, http) = (free_port()?, free_port()?);
    let _svc = serve(grpc, http)?;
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
        furthest + 0.205 < 1.8,
        "the robot reached x = {furthest:.2} m"
    );
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stops_when_the_service_dies_and_resumes_after_a_restart() -> TestResult {
    let _turn = ONE_AT_A_TIME.lock().await;
    let (grpc, http) = (free_port()?, free_port()?);
    let svc = serve(grpc, http)?;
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
        let restarted = serve(grpc, http).map_err(|e| e.to_string());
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
