//! `stereonav-agent --server URL --robot-id ID --sim-scene SCENE --goal X,Y [--trajectory-out TRAJ.json]`

use anyhow::{Context, Result, bail};
use clap::Parser;
use std::path::PathBuf;
use std::time::Duration;
use stereonav_agent::agent::{AgentOptions, SimCamera, run};
use stereonav_agent::base::{ScoutLimits, SimScout};
use stereonav_agent::transport::GrpcTransport;

#[derive(Debug, Parser)]
#[command(
    name = "stereonav-agent",
    version,
    about = "The robot-side agent of stereonav"
)]
struct Cli {
    /// The service's gRPC address, e.g. http://127.0.0.1:50051.
    #[arg(long)]
    server: Option<String>,
    /// Zenoh endpoint of the service (not in this build yet).
    #[arg(long)]
    zenoh: Option<String>,
    #[arg(long, default_value = "scout")]
    robot_id: String,
    /// A directory of numbered pairs (not in this build yet).
    #[arg(long)]
    frames: Option<PathBuf>,
    /// Simulate the robot and its camera in this scene (TOML, see the README).
    #[arg(long)]
    sim_scene: Option<PathBuf>,
    /// Goal X,Y in the scene's world frame, metres.
    #[arg(long, value_parser = parse_xy)]
    goal: [f64; 2],
    #[arg(long)]
    trajectory_out: Option<PathBuf>,
    /// Camera frames per second.
    #[arg(long, default_value_t = 5.0)]
    capture_hz: f64,
    /// Stop when no result arrived for this long, milliseconds.
    #[arg(long, default_value_t = 300)]
    result_timeout_ms: u64,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 120.0)]
    max_seconds: f64,
}

fn parse_xy(s: &str) -> Result<[f64; 2], String> {
    let (x, y) = s
        .split_once(',')
        .ok_or_else(|| format!("expected X,Y, got {s:?}"))?;
    let x: f64 = x
        .trim()
        .parse()
        .map_err(|_| format!("X {x:?} is not a number"))?;
    let y: f64 = y
        .trim()
        .parse()
        .map_err(|_| format!("Y {y:?} is not a number"))?;
    if !(x.is_finite() && y.is_finite()) {
        return Err(format!("{s:?} is not finite"));
    }
    Ok([x, y])
}

fn main() {
    if let Err(e) = real_main() {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}

fn real_main() -> Result<()> {
    let cli = Cli::parse();
    if cli.zenoh.is_some() {
        bail!("--zenoh: the agent's Zenoh transport is not in this build yet; use --server");
    }
    if cli.frames.is_some() {
        bail!("--frames: the directory frame source is not in this build yet; use --sim-scene");
    }
    let server = cli.server.clone().context("--server URL is required")?;
    let scene_path = cli
        .sim_scene
        .clone()
        .context("--sim-scene SCENE is required")?;
    let text = std::fs::read_to_string(&scene_path)
        .with_context(|| format!("cannot read scene {}", scene_path.display()))?;
    let scene = stereonav_sim::Scene::from_toml(&text, &scene_path.display().to_string())?;
    anyhow::ensure!(
        cli.capture_hz > 0.0 && cli.capture_hz <= 60.0,
        "--capture-hz must be in (0, 60]"
    );
    let opts = AgentOptions {
        robot_id: cli.robot_id.clone(),
        goal: cli.goal,
        capture_hz: cli.capture_hz,
        result_timeout: Duration::from_millis(cli.result_timeout_ms),
        max_duration: Duration::from_secs_f64(cli.max_seconds.max(1.0)),
        ..Default::default()
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let traj = runtime.block_on(async {
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            let _ = tokio::signal::ctrl_c().await;
            let _ = stop_tx.send(true);
        });
        let mut base = SimScout::new(&scene, ScoutLimits::default());
        let mut camera = SimCamera::new(&scene)?;
        let transport = GrpcTransport { url: server };
        anyhow::Ok(run(&opts, &mut base, &mut camera, &transport, stop_rx).await)
    })?;
    if let Some(p) = &cli.trajectory_out {
        std::fs::write(p, serde_json::to_string_pretty(&traj)?)
            .with_context(|| format!("cannot write {}", p.display()))?;
    }
    println!("outcome: {}", serde_json::to_string(&traj.outcome)?);
    println!(
        "results: {}, safety stops: {}",
        traj.results.len(),
        traj.stops.len()
    );
    Ok(())
}
