//! `stereonav`: the perception pipeline on the command line (process, disparity, bench, demo).
//!
//! Every error is printed on stderr and exits with status 2 (bad input: unreadable or
//! mismatched files, invalid camera or config).

mod draw;
mod grpc;
mod load;
mod picture;
mod rest;
mod run_picture;
mod serve;
mod sessions;
mod zenoh_transport;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use std::path::{Path, PathBuf};
use stereonav_agent::cli::parse_xy;
use stereonav_pipeline::camera::CameraModel;
use stereonav_pipeline::image::{GrayImage, PngPixels, decode_png, encode_png};
use stereonav_pipeline::map::OccupancyGrid;
use stereonav_pipeline::plan::{Planner, PlannerConfig};
use stereonav_pipeline::{FrameReport, Pipeline, PipelineConfig};

#[derive(Debug, Parser)]
#[command(
    name = "stereonav",
    version,
    about = "Stereo obstacle detection for small robots"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Args)]
struct PairArgs {
    /// camera.json of the rectified pair.
    #[arg(long)]
    camera: PathBuf,
    /// Left (reference) image, PNG.
    #[arg(long)]
    left: PathBuf,
    /// Right image, PNG.
    #[arg(long)]
    right: PathBuf,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the whole pipeline on one pair and print RESULT.json.
    Process {
        #[command(flatten)]
        pair: PairArgs,
        /// Goal X,Y in the ground frame, metres: plan from the robot (the origin) to it.
        #[arg(long, value_parser = parse_xy)]
        goal: Option<[f64; 2]>,
        /// Write RESULT.json here instead of stdout.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Write the per-pixel labels as a 16-bit PNG.
        #[arg(long)]
        labels: Option<PathBuf>,
        /// Pipeline configuration, TOML.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Also write the four-panel picture (as the demo's) here.
        #[arg(long)]
        picture: Option<PathBuf>,
    },
    /// Compute the disparity image (KITTI 16-bit PNG: disparity × 256, 0 = invalid).
    Disparity {
        #[command(flatten)]
        pair: PairArgs,
        #[arg(long)]
        out: PathBuf,
        /// Recompute the disparity N times (for timing from outside).
        #[arg(long, default_value_t = 1)]
        repeat: u32,
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Time every stage over N runs: min/median/max milliseconds.
    Bench {
        #[command(flatten)]
        pair: PairArgs,
        #[arg(short = 'n', default_value_t = 20)]
        n: u32,
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Serve the pipeline to robots: gRPC streams and REST health/calibration.
    Serve {
        /// Service configuration, TOML.
        #[arg(long)]
        config: Option<PathBuf>,
        /// gRPC listen address (default 0.0.0.0:50051).
        #[arg(long)]
        grpc_addr: Option<std::net::SocketAddr>,
        /// REST listen address (default 0.0.0.0:8080).
        #[arg(long)]
        http_addr: Option<std::net::SocketAddr>,
        /// Pipeline worker threads (default: one per core).
        #[arg(long)]
        workers: Option<usize>,
        /// Listen for Zenoh peers on this endpoint, e.g. tcp/0.0.0.0:7447.
        #[arg(long)]
        zenoh_endpoint: Option<String>,
        /// Run without Zenoh.
        #[arg(long)]
        no_zenoh: bool,
    },
    /// Load benchmark: N simulated robots × R Hz for T seconds against one service.
    Load {
        #[arg(long, default_value = "http://127.0.0.1:50051")]
        server: String,
        #[arg(long, default_value_t = 1)]
        robots: usize,
        #[arg(long, default_value_t = 10.0)]
        rate: f64,
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// The service's process id, to report its CPU use.
        #[arg(long)]
        server_pid: Option<u32>,
    },
    /// Plan a path on an occupancy grid (GRID.json) and print PATH.json.
    Plan {
        #[arg(long)]
        grid: PathBuf,
        /// Start X,Y in the grid's frame, metres.
        #[arg(long, value_parser = parse_xy)]
        start: [f64; 2],
        /// Goal X,Y in the grid's frame, metres.
        #[arg(long, value_parser = parse_xy)]
        goal: [f64; 2],
        /// Robot radius, metres (default 0.205, the Nomad Scout).
        #[arg(long)]
        robot_radius: Option<f64>,
        #[arg(long)]
        out: Option<PathBuf>,
    },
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
        #[arg(long, value_parser = parse_xy)]
        goal: Option<[f64; 2]>,
        /// Skip the closed loop.
        #[arg(long)]
        no_loop: bool,
    },
}

/// `println!` that returns an error instead of panicking when stdout is closed (`| head`).
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($arg)*)?
    }};
}

fn main() {
    let cli = Cli::parse();
    if let Err(e) = run(cli) {
        // A reader that went away (`stereonav bench ... | head`) is not an error.
        let broken_pipe = e
            .chain()
            .filter_map(|c| c.downcast_ref::<std::io::Error>())
            .any(|io| io.kind() == std::io::ErrorKind::BrokenPipe);
        if broken_pipe {
            return;
        }
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Process {
            pair,
            goal,
            out,
            labels,
            config,
            picture,
        } => process(
            &pair,
            goal,
            out.as_deref(),
            labels.as_deref(),
            config.as_deref(),
            picture.as_deref(),
        ),
        Command::Disparity {
            pair,
            out,
            repeat,
            config,
        } => disparity(&pair, &out, repeat, config.as_deref()),
        Command::Bench { pair, n, config } => bench(&pair, n, config.as_deref()),
        Command::Serve {
            config,
            grpc_addr,
            http_addr,
            workers,
            zenoh_endpoint,
            no_zenoh,
        } => {
            let flags = serve::Overrides {
                grpc_addr,
                http_addr,
                workers,
                zenoh_endpoint,
                no_zenoh,
            };
            let config = serve::ServeConfig::load(config.as_deref(), &flags)?;
            serve_blocking(config)
        }
        Command::Load {
            server,
            robots,
            rate,
            seconds,
            server_pid,
        } => load::run(&load::LoadOptions {
            server,
            robots,
            rate_hz: rate,
            seconds,
            server_pid,
        }),
        Command::Plan {
            grid,
            start,
            goal,
            robot_radius,
            out,
        } => plan(&grid, start, goal, robot_radius, out.as_deref()),
        Command::Demo {
            out_dir,
            scene,
            goal,
            no_loop,
        } => demo(&out_dir, scene.as_deref(), goal, no_loop),
    }
}

fn serve_blocking(config: serve::ServeConfig) -> Result<()> {
    // The runtime only moves bytes; pipeline work runs on the engine's own threads.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(async move {
        let grpc = tokio::net::TcpListener::bind(config.grpc_addr)
            .await
            .with_context(|| format!("cannot listen for gRPC on {}", config.grpc_addr))?;
        let http = tokio::net::TcpListener::bind(config.http_addr)
            .await
            .with_context(|| format!("cannot listen for REST on {}", config.http_addr))?;
        serve::run(grpc, http, config, serve::shutdown_signal()).await
    })
}

fn load_config(path: Option<&Path>) -> Result<PipelineConfig> {
    match path {
        None => Ok(PipelineConfig::default()),
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read config {}", p.display()))?;
            Ok(PipelineConfig::from_toml(&text, &p.display().to_string())?)
        }
    }
}

fn load_image(path: &Path) -> Result<GrayImage> {
    let bytes =
        std::fs::read(path).with_context(|| format!("cannot read image {}", path.display()))?;
    Ok(decode_png(&bytes, &path.display().to_string())?)
}

/// Loads the camera and both images and checks that they fit together.
fn load_pair(pair: &PairArgs) -> Result<(CameraModel, GrayImage, GrayImage)> {
    let text = std::fs::read_to_string(&pair.camera)
        .with_context(|| format!("cannot read camera file {}", pair.camera.display()))?;
    let camera = CameraModel::from_json(&text, &pair.camera.display().to_string())?;
    let left = load_image(&pair.left)?;
    let right = load_image(&pair.right)?;
    if (left.width(), left.height()) != (right.width(), right.height()) {
        bail!(
            "{} is {}x{} pixels but {} is {}x{}: a rectified pair has one size",
            pair.left.display(),
            left.width(),
            left.height(),
            pair.right.display(),
            right.width(),
            right.height()
        );
    }
    for (path, img) in [(&pair.left, &left), (&pair.right, &right)] {
        img.expect_size(&path.display().to_string(), camera.width, camera.height)
            .with_context(|| {
                format!(
                    "{} does not match {}",
                    path.display(),
                    pair.camera.display()
                )
            })?;
    }
    Ok((camera, left, right))
}

fn write_json(report: &serde_json::Value, out: Option<&Path>) -> Result<()> {
    let text = serde_json::to_string_pretty(report)?;
    match out {
        Some(p) => {
            std::fs::write(p, text + "\n").with_context(|| format!("cannot write {}", p.display()))
        }
        None => {
            outln!("{text}");
            Ok(())
        }
    }
}

fn write_png(path: &Path, width: u32, height: u32, pixels: PngPixels<'_>) -> Result<()> {
    let bytes = encode_png(width, height, pixels)?;
    std::fs::write(path, bytes).with_context(|| format!("cannot write {}", path.display()))
}

fn write_canvas(path: &Path, canvas: &draw::Canvas) -> Result<()> {
    write_png(
        path,
        canvas.width,
        canvas.height,
        PngPixels::Rgb8(&canvas.pixels),
    )
}

fn process(
    pair: &PairArgs,
    goal: Option<[f64; 2]>,
    out: Option<&Path>,
    labels: Option<&Path>,
    config: Option<&Path>,
    picture_path: Option<&Path>,
) -> Result<()> {
    let config = load_config(config)?;
    let (camera, left, right) = load_pair(pair)?;
    let mut pipeline = Pipeline::new(&camera, &config)?;
    let frame = pipeline.process_to(&left, &right, goal)?;
    let report = frame.report();
    if let Some(path) = labels {
        write_png(
            path,
            camera.width,
            camera.height,
            PngPixels::Gray16(frame.labels),
        )?;
    }
    if let Some(path) = picture_path {
        let p = picture::demo_picture(&left, &frame, pipeline_range(&camera, &config));
        write_png(path, p.width, p.height, PngPixels::Rgb8(&p.pixels))?;
    }
    write_json(&serde_json::to_value(&report)?, out)
}

fn plan(
    grid_path: &Path,
    start: [f64; 2],
    goal: [f64; 2],
    robot_radius: Option<f64>,
    out: Option<&Path>,
) -> Result<()> {
    let text = std::fs::read_to_string(grid_path)
        .with_context(|| format!("cannot read grid {}", grid_path.display()))?;
    let grid = OccupancyGrid::from_json(&text)
        .with_context(|| format!("{} is not a valid grid", grid_path.display()))?;
    // The command plans exactly the request: a goal outside the grid is `goal_outside`, one
    // that cannot be reached `goal_blocked` or `no_path`.
    let mut config = PlannerConfig {
        toward_outside_goal: false,
        toward_unreachable_goal: false,
        ..Default::default()
    };
    if let Some(r) = robot_radius {
        config.robot_radius_m = r;
    }
    let mut planner = Planner::new(config)?;
    let plan = planner.plan(&grid, start, goal)?;
    write_json(&serde_json::to_value(&plan)?, out)
}

fn pipeline_range(camera: &CameraModel, config: &PipelineConfig) -> u32 {
    config
        .max_disparity
        .unwrap_or_else(|| camera.disparity_range())
}

fn disparity(pair: &PairArgs, out: &Path, repeat: u32, config: Option<&Path>) -> Result<()> {
    let config = load_config(config)?;
    let (camera, left, right) = load_pair(pair)?;
    let mut pipeline = Pipeline::new(&camera, &config)?;
    for _ in 1..repeat.max(1) {
        pipeline.disparity(&left, &right)?;
    }
    let disp = pipeline.disparity(&left, &right)?;
    write_png(
        out,
        camera.width,
        camera.height,
        PngPixels::Gray16(&disp.to_kitti_u16()),
    )
}

fn bench(pair: &PairArgs, n: u32, config: Option<&Path>) -> Result<()> {
    let config = load_config(config)?;
    let (camera, left, right) = load_pair(pair)?;
    let mut pipeline = Pipeline::new(&camera, &config)?;
    // One warm-up frame: first-touch page faults of the buffers and the thread pool.
    pipeline.process(&left, &right)?;
    let mut runs: Vec<stereonav_pipeline::pipeline::StageTiming> = Vec::new();
    for _ in 0..n.max(1) {
        runs.push(pipeline.process(&left, &right)?.timing);
    }
    outln!(
        "{}x{}, {} disparities, SGM paths {}, costs {}, {} runs ({} threads)",
        camera.width,
        camera.height,
        config
            .max_disparity
            .unwrap_or_else(|| camera.disparity_range()),
        // The scheme's name as in the config (`[stereo] paths`).
        serde_json::to_value(config.stereo.paths)?
            .as_str()
            .unwrap_or("?"),
        pipeline.stereo().cost_kernel(),
        runs.len(),
        rayon_threads()
    );
    outln!(
        "{:<22} {:>8} {:>8} {:>8}",
        "stage (ms)",
        "min",
        "median",
        "max"
    );
    let stages: [(&str, StageField); 11] = [
        ("stereo", |t| t.stereo_ms),
        ("  census", |t| t.census_ms),
        ("  cost", |t| t.cost_ms),
        ("  aggregate+select", |t| t.aggregate_ms),
        ("  texture filter", |t| t.texture_ms),
        ("  speckle filter", |t| t.speckle_ms),
        ("ground", |t| t.ground_ms),
        ("floor", |t| t.floor_ms),
        ("segment", |t| t.segment_ms),
        ("map", |t| t.map_ms),
        ("total", |t| t.total_ms),
    ];
    for (name, f) in stages {
        let mut v: Vec<f64> = runs.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        // The one-pass schemes compute the costs inside the aggregation.
        if name == "  cost" && v.iter().all(|&ms| ms == 0.0) {
            outln!("{:<22} {:>8}", name, "(in aggregate)");
            continue;
        }
        outln!(
            "{:<22} {:>8.2} {:>8.2} {:>8.2}",
            name,
            v[0],
            v[v.len() / 2],
            v[v.len() - 1]
        );
    }
    Ok(())
}

/// Reads one stage's milliseconds from a frame's timing.
type StageField = fn(&stereonav_pipeline::pipeline::StageTiming) -> f64;

fn rayon_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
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
    let picture = picture::demo_picture(&rendered.left, &frame, camera.disparity_range());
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
        "closed loop: service and simulated Scout on loopback gRPC, goal ({:.2}, {:.2}) m",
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
        let mut config = serve::ServeConfig::default();
        config.zenoh.enabled = false;
        let (done_tx, done_rx) = tokio::sync::oneshot::channel::<()>();
        let service = tokio::spawn(serve::run(grpc, http, config, async {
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
        };
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            let _ = tokio::signal::ctrl_c().await;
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
    let picture = run_picture::trajectory_picture(scene, &traj, goal);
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

fn print_summary(report: &FrameReport, scene: &stereonav_sim::Scene) -> Result<()> {
    let c = &report.calibration;
    let fmt = |v: Option<f64>| v.map_or("-".to_owned(), |v| format!("{v:.2}"));
    outln!(
        "calibration: pitch {} deg, height {} m, roll {} deg, {} ({} verdict, {} floor pixels); true: pitch {:.2} deg, height {:.2} m, roll {:.2} deg",
        fmt(c.pitch_deg),
        fmt(c.height_m),
        fmt(c.roll_deg),
        if c.accepted { "accepted" } else { "rejected" },
        match c.verdict {
            Some(stereonav_pipeline::ground::Verdict::Strong) => "strong",
            Some(stereonav_pipeline::ground::Verdict::Weak) => "weak",
            None => "no",
        },
        c.floor_pixels.unwrap_or(0),
        scene.mount.pitch_deg,
        scene.mount.height_m,
        scene.mount.roll_deg
    );
    outln!("clusters: {}", report.clusters.len());
    for k in &report.clusters {
        outln!(
            "  #{} {:?}: nearest {:.2} m, centroid ({:.2}, {:.2}, {:.2}) m, x {:.2}..{:.2}, y {:.2}..{:.2}, z {:.2}..{:.2}, {} px",
            k.id,
            k.kind,
            k.nearest_m,
            k.centroid_m[0],
            k.centroid_m[1],
            k.centroid_m[2],
            k.min_m[0],
            k.max_m[0],
            k.min_m[1],
            k.max_m[1],
            k.min_m[2],
            k.max_m[2],
            k.pixels
        );
    }
    for w in &report.warnings {
        outln!("warning {}: {}", w.kind, w.message);
    }
    outln!(
        "floor residual: {:.3}% of pixels; total {:.1} ms (stereo {:.1} ms)",
        100.0 * report.floor_residual_fraction,
        report.timing_ms.total_ms,
        report.timing_ms.stereo_ms
    );
    Ok(())
}
