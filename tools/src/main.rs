//! `stereonav-tools`: stereonav's developer tools, kept out of the service binary (they
//! link the simulator and the robot agent).
//!
//! - `demo`: the pipeline on one rendered frame of a room (demo.png, result.json), then the
//!   closed loop: the service and a simulated robot on loopback gRPC (run.png, traj.json);
//! - `load`: N simulated robots streaming to one service.
//!
//! `stereonav demo` and `stereonav load` run this binary. Errors exit with status 2.

mod load;
mod run_picture;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use std::path::{Path, PathBuf};
use stereonav_common::cli::parse_xy;
use stereonav_pipeline::image::PngPixels;
use stereonav_pipeline::{FrameReport, Pipeline, PipelineConfig};
use stereonav_server::files::{write_canvas, write_json, write_png};

#[derive(Debug, Parser)]
#[command(
    name = "stereonav-tools",
    version,
    about = "stereonav's demo and load generator (also run as `stereonav demo`, `stereonav load`)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The built-in demo: the pipeline on one frame of a room (demo.png), then the closed
    /// loop: the service and a simulated robot on loopback gRPC, driving to a goal past
    /// boxes and a stair going down (run.png, traj.json).
    Demo {
        /// Folder for demo.png, run.png, traj.json, the rendered pair and camera.json.
        #[arg(long, default_value = "out/demo")]
        out_dir: PathBuf,
        /// A scene file instead of the built-in ones (used for both parts).
        #[arg(long)]
        scene: Option<PathBuf>,
        /// Goal X,Y of the closed loop in the scene's world frame, metres (needed with
        /// --scene for the closed loop; without it only the frame is processed).
        #[arg(long, value_parser = parse_xy, allow_hyphen_values = true)]
        goal: Option<[f64; 2]>,
        /// Skip the closed loop.
        #[arg(long)]
        no_loop: bool,
    },
    /// Load benchmark: N simulated robots × R Hz for T seconds against one service.
    Load {
        /// The service's gRPC address.
        #[arg(long, default_value = "http://127.0.0.1:50051")]
        server: String,
        /// Simulated robots streaming at once (1 to 64).
        #[arg(long, default_value_t = 1)]
        robots: usize,
        /// Frames per second per robot, Hz.
        #[arg(long, default_value_t = 10.0)]
        rate: f64,
        /// How long to stream, seconds.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// The service's process id, to report its CPU use and resident memory.
        #[arg(long)]
        server_pid: Option<u32>,
        /// The CA (PEM) of an https:// service.
        #[arg(long)]
        ca: Option<std::path::PathBuf>,
        /// A file holding the bearer token the robots send.
        #[arg(long)]
        token_file: Option<std::path::PathBuf>,
        /// Send PNG images instead of raw mono8.
        #[arg(long)]
        png: bool,
        /// Print one JSON object instead of the table.
        #[arg(long)]
        json: bool,
        /// Stream over Zenoh to this endpoint (the service's `--zenoh-endpoint`, e.g.
        /// tcp/127.0.0.1:7447) instead of gRPC to --server.
        #[arg(long)]
        zenoh: Option<String>,
        /// Zenoh key prefix, as the service's.
        #[arg(long, default_value = "stereonav")]
        zenoh_prefix: String,
        /// One unary Process call per frame (each waits for the last) instead of the
        /// gRPC stream.
        #[arg(long, conflicts_with = "zenoh")]
        unary: bool,
    },
}

use stereonav_common::outln;

fn main() {
    stereonav_common::cli::run_binary(|| run(Cli::parse()));
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Demo {
            out_dir,
            scene,
            goal,
            no_loop,
        } => demo(&out_dir, scene.as_deref(), goal, no_loop),
        Command::Load {
            server,
            robots,
            rate,
            seconds,
            server_pid,
            ca,
            token_file,
            png,
            json,
            zenoh,
            zenoh_prefix,
            unary,
        } => load::run(&load::LoadOptions {
            png,
            json,
            zenoh,
            zenoh_prefix,
            unary,
            server,
            robots,
            rate_hz: rate,
            seconds,
            server_pid,
            ca_pem: ca
                .map(|p| std::fs::read(&p).with_context(|| format!("cannot read {}", p.display())))
                .transpose()?,
            token: token_file
                .map(|p| {
                    std::fs::read_to_string(&p)
                        .map(|t| t.trim().to_owned())
                        .with_context(|| format!("cannot read {}", p.display()))
                })
                .transpose()?,
        }),
    }
}

/// The demo's goal in the robot's ground frame: behind the right-hand box.
const DEMO_GOAL_M: [f64; 2] = [3.2, -1.0];

/// The closed-loop demo's scene (a room with two boxes and a stair going down) and goal.
const DEMO_RUN_SCENE: &str = include_str!("../../scenes/demo-run.toml");
const DEMO_RUN_GOAL_M: [f64; 2] = [4.2, 0.3];

fn demo(
    out_dir: &Path,
    scene_path: Option<&Path>,
    goal: Option<[f64; 2]>,
    no_loop: bool,
) -> Result<()> {
    let scene = match scene_path {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read scene {}", p.display()))?;
            stereonav_sim::Scene::from_toml(&text, &p.display().to_string())?
        }
        None => stereonav_sim::scenes::room(),
    };
    let camera = scene.camera_model()?;
    let rendered = stereonav_sim::render(&scene)?;
    std::fs::create_dir_all(out_dir)
        .with_context(|| format!("cannot create {}", out_dir.display()))?;
    let (w, h) = (camera.width, camera.height);
    write_png(
        &out_dir.join("left.png"),
        w,
        h,
        PngPixels::Gray8(&rendered.left.to_u8()),
    )?;
    write_png(
        &out_dir.join("right.png"),
        w,
        h,
        PngPixels::Gray8(&rendered.right.to_u8()),
    )?;
    let camera_json =
        serde_json::to_string_pretty(&stereonav_pipeline::camera::CameraJson::from(&camera))?;
    std::fs::write(out_dir.join("camera.json"), camera_json + "\n")?;
    let mut pipeline = Pipeline::new(&camera, &PipelineConfig::default())?;
    let frame = pipeline.process_to(&rendered.left, &rendered.right, Some(DEMO_GOAL_M))?;
    let report: FrameReport = frame.report();
    let picture = stereonav_server::picture::demo_picture(
        &rendered.left,
        &frame,
        camera.disparity_range(),
        Some(DEMO_GOAL_M),
    )?;
    let picture_path = out_dir.join("demo.png");
    write_canvas(&picture_path, &picture)?;
    write_json(
        &serde_json::to_value(&report)?,
        Some(&out_dir.join("result.json")),
    )?;
    print_summary(&report, &scene)?;
    outln!("picture: {}", picture_path.display());
    if no_loop {
        return Ok(());
    }
    let (run_scene, run_goal) = match (scene_path, goal) {
        (None, g) => (
            stereonav_sim::Scene::from_toml(DEMO_RUN_SCENE, "scenes/demo-run.toml")?,
            g.unwrap_or(DEMO_RUN_GOAL_M),
        ),
        (Some(_), Some(g)) => (scene, g),
        (Some(_), None) => {
            outln!("closed loop: skipped (give --goal X,Y with --scene)");
            return Ok(());
        }
    };
    closed_loop_demo(&run_scene, run_goal, out_dir)
}

/// Starts the service on loopback, drives a simulated Scout to `goal` over real gRPC and
/// writes run.png and traj.json.
fn closed_loop_demo(scene: &stereonav_sim::Scene, goal: [f64; 2], out_dir: &Path) -> Result<()> {
    use stereonav_agent::agent::{AgentOptions, SimCamera, run};
    use stereonav_agent::base::{ScoutLimits, SimScout};
    outln!(
        "closed loop: service and simulated Scout on loopback gRPC, goal ({:.2}, {:.2}) m (progress on stderr)",
        goal[0],
        goal[1]
    );
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    let traj = runtime.block_on(async {
        let grpc = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .context("cannot listen on loopback")?;
        let http = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .context("cannot listen on loopback")?;
        let port = grpc.local_addr()?.port();
        let mut config = stereonav_server::serve::ServeConfig::default();
        config.zenoh.enabled = false;
        let (done_tx, done_rx) = tokio::sync::oneshot::channel::<()>();
        let service = tokio::spawn(stereonav_server::serve::run(grpc, http, config, async {
            let _ = done_rx.await;
        }));
        let opts = AgentOptions {
            robot_id: "demo-scout".into(),
            goal: Some(goal),
            max_duration: std::time::Duration::from_secs(90),
            ..Default::default()
        };
        let mut base = SimScout::new(scene, ScoutLimits::default());
        let mut camera = SimCamera::new(scene)?;
        let transport = stereonav_agent::transport::GrpcTransport {
            url: format!("http://127.0.0.1:{port}"),
            token: None,
            ca_pem: None,
            identity_pem: None,
        };
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            stereonav_common::signal::shutdown_signal().await;
            let _ = stop_tx.send(true);
        });
        let traj = run(&opts, &mut base, &mut camera, &transport, stop_rx).await;
        let _ = done_tx.send(());
        service.await.context("the demo service task failed")??;
        anyhow::Ok(traj)
    })?;
    let traj_path = out_dir.join("traj.json");
    std::fs::write(&traj_path, serde_json::to_string_pretty(&traj)? + "\n")
        .with_context(|| format!("cannot write {}", traj_path.display()))?;
    let picture = run_picture::trajectory_picture(scene, &traj, goal)?;
    let picture_path = out_dir.join("run.png");
    write_canvas(&picture_path, &picture)?;
    let mut latencies: Vec<f64> = traj.results.iter().map(|r| r.latency_ms).collect();
    latencies.sort_by(f64::total_cmp);
    let p50 = latencies.get(latencies.len() / 2).copied().unwrap_or(0.0);
    let end = traj.poses.last().copied().unwrap_or_default();
    outln!(
        "outcome: {} after {:.1} s at ({:.2}, {:.2}) m; {} results (latency p50 {:.0} ms), {} paths, {} safety stops",
        serde_json::to_string(&traj.outcome)?,
        end[0],
        end[1],
        end[2],
        traj.results.len(),
        p50,
        traj.paths.len(),
        traj.stops.len()
    );
    outln!("top-down picture: {}", picture_path.display());
    outln!("trajectory log: {}", traj_path.display());
    Ok(())
}

/// The frame's summary, and the scene's true mount to compare the calibration with.
fn print_summary(report: &FrameReport, scene: &stereonav_sim::Scene) -> Result<()> {
    outln!("{}", stereonav_server::summary::frame_summary(report));
    outln!(
        "true mount: pitch {:.2} deg, height {:.2} m, roll {:.2} deg",
        scene.mount.pitch_deg,
        scene.mount.height_m,
        scene.mount.roll_deg
    );
    Ok(())
}
