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
async fn reaches_the_goal_around_a_box() -> TestResult {
    let (grpc, http) = (free_port()?, free_port()?);
    let _svc = serve(grpc, http)?;
    let s = scene("corridor-box.toml")?;
    let traj = drive(&s, &options("loop-1", [3.0, 0.0]), grpc).await?;
    assert_eq!(
        traj.outcome,
        Some(Outcome::Reached),
        "stops: {:?}",
        traj.stops
    );
    // It went around the box (1.6 m ahead, 0.4 m wide), not through it.
    let passing: Vec<f64> = traj
        .poses
        .iter()
        .filter(|p| (1.35..1.85).contains(&p[1]))
        .map(|p| p[2].abs())
        .collect();
    assert!(
        !passing.is_empty() && passing.iter().all(|y| *y > 0.35),
        "{passing:?}"
    );
    assert!(!traj.results.is_empty() && !traj.paths.is_empty());
    Ok(())
}
