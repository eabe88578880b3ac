//! `stereonav`: the service (`serve`) and the perception pipeline on the command line
//! (process, disparity, bench, plan). `demo` and `load` are run by `stereonav-tools`
//! (found beside this binary or on `PATH`), which this binary does not link.
//!
//! Every error is printed on stderr and exits with status 2 (bad input: unreadable or
//! mismatched files, invalid camera or config).

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use stereonav_common::cli::parse_xy;
use stereonav_pipeline::camera::CameraModel;
use stereonav_pipeline::image::{GrayImage, PngPixels, decode_png};
use stereonav_pipeline::map::OccupancyGrid;
use stereonav_pipeline::plan::{Planner, PlannerConfig};
use stereonav_pipeline::{Pipeline, PipelineConfig};
use stereonav_server::files::{write_canvas, write_json, write_png};
use stereonav_server::{picture, serve};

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

/// `stereonav serve`'s flags.
#[derive(Debug, Args)]
struct ServeArgs {
    /// Service configuration, TOML.
    #[arg(long)]
    config: Option<PathBuf>,
    /// gRPC listen address (default 0.0.0.0:50051 with tokens, else 127.0.0.1:50051).
    #[arg(long)]
    grpc_addr: Option<std::net::SocketAddr>,
    /// REST listen address (default 0.0.0.0:8080 with tokens, else 127.0.0.1:8080).
    #[arg(long)]
    http_addr: Option<std::net::SocketAddr>,
    /// A plaintext gRPC port with only the health service (grpc.health.v1), for
    /// Kubernetes' native gRPC probe when gRPC itself is TLS, e.g. 0.0.0.0:50052.
    #[arg(long)]
    grpc_health_addr: Option<std::net::SocketAddr>,
    /// Pipeline worker threads (default: one per core).
    #[arg(long)]
    workers: Option<usize>,
    /// Listen for Zenoh peers on this endpoint, e.g. tcp/0.0.0.0:7447.
    #[arg(long)]
    zenoh_endpoint: Option<String>,
    /// Run without Zenoh.
    #[arg(long)]
    no_zenoh: bool,
    /// TOKENS.toml: callers authenticate with `authorization: Bearer <token>`.
    #[arg(long)]
    tokens: Option<PathBuf>,
    /// Listen on addresses other than loopback without authentication.
    #[arg(long)]
    allow_unauthenticated: bool,
    /// TLS for gRPC and REST: the service's certificate chain, PEM.
    #[arg(long, requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// TLS: the service's private key, PEM.
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// mTLS: robots may authenticate with a client certificate signed by this CA, its
    /// common name their robot id.
    #[arg(long, requires = "tls_cert")]
    client_ca: Option<PathBuf>,
    /// Keep each robot's camera, calibration and obstacle memory in this folder across
    /// restarts (one JSON file per robot).
    #[arg(long)]
    state_dir: Option<PathBuf>,
    /// Zenoh access control (JSON5, zenoh's `access_control` object): with tls/
    /// endpoints and --client-ca, confines each robot's certificate to its own keys.
    #[arg(long)]
    zenoh_acl: Option<PathBuf>,
    /// Run as one replica of a fleet, with this id: robots are shared out among the
    /// replicas over Zenoh and handed over with their state (needs Zenoh).
    #[arg(long)]
    replica_id: Option<String>,
    /// Zenoh mode: "peer" or "client" (a fleet replica is a client of its routers).
    #[arg(long)]
    zenoh_mode: Option<String>,
    /// A Zenoh router (or peer) to connect to, e.g. tcp/10.0.0.5:7447; repeatable.
    #[arg(long)]
    zenoh_connect: Vec<String>,
    /// Record every robot's frames and results here: one MCAP file per robot and run
    /// (`stereonav replay` runs them again; Foxglove and the mcap tools read them).
    #[arg(long)]
    record: Option<PathBuf>,
    /// Serve a live view of every robot to Foxglove (its WebSocket protocol) on this
    /// address, e.g. 127.0.0.1:8765. No authentication: loopback only unless
    /// --allow-unauthenticated.
    #[arg(long)]
    foxglove: Option<std::net::SocketAddr>,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the whole pipeline on one pair: print a summary (or RESULT.json with --json).
    Process {
        #[command(flatten)]
        pair: PairArgs,
        /// Goal X,Y in the ground frame, metres: plan from the robot (the origin) to it.
        #[arg(long, value_parser = parse_xy, allow_hyphen_values = true)]
        goal: Option<[f64; 2]>,
        /// Write RESULT.json here (indented).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print RESULT.json on stdout (one line) instead of the summary.
        #[arg(long)]
        json: bool,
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
        /// The disparity PNG to write.
        #[arg(long)]
        out: PathBuf,
        /// Recompute the disparity N times (for timing from outside).
        #[arg(long, default_value_t = 1)]
        repeat: u32,
        /// Pipeline configuration, TOML.
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Time every stage over N runs: min/median/max milliseconds.
    Bench {
        #[command(flatten)]
        pair: PairArgs,
        /// Frames to time (after one warm-up frame).
        #[arg(short = 'n', default_value_t = 20)]
        n: u32,
        /// Pipeline configuration, TOML.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Plan to this goal "X,Y" (metres, ground frame: x forward, y left) every frame,
        /// the frame fused into the obstacle memory at the origin, as an agent's frames are:
        /// the `plan` stage then times memory and planner.
        #[arg(long, value_parser = parse_xy, allow_hyphen_values = true)]
        goal: Option<[f64; 2]>,
    },
    /// Serve the pipeline to robots: gRPC streams and REST health/calibration.
    Serve(Box<ServeArgs>),
    /// Run the pipeline again on a recording of `serve --record` and print what changed,
    /// frame by frame (calibration, clusters, path); the recorded configuration unless
    /// --config gives another.
    Replay {
        /// The recording, REC.mcap.
        recording: PathBuf,
        /// Pipeline configuration, TOML (default: the one recorded).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Write each replayed frame's picture here (frame-NNNNNN.png).
        #[arg(long)]
        out_dir: Option<PathBuf>,
    },
    /// Make development certificates: a CA, a server certificate for the hosts, and one
    /// client certificate per robot (common name = robot id).
    Certs {
        /// Folder for ca.pem/ca.key, server.pem/server.key, ROBOT.pem/ROBOT.key, and
        /// zenoh-acl.json5 (Zenoh access control confining each robot to its keys).
        #[arg(long)]
        out_dir: PathBuf,
        /// Robot ids, comma-separated.
        #[arg(long, value_delimiter = ',', required = true)]
        robots: Vec<String>,
        /// Host names or IP addresses the server certificate is valid for, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "localhost,127.0.0.1")]
        hosts: Vec<String>,
    },
    /// Plan a path on an occupancy grid (GRID.json, or the map of a RESULT.json) and print
    /// PATH.json.
    Plan {
        /// GRID.json, or a RESULT.json with a map.
        #[arg(long)]
        grid: PathBuf,
        /// Start X,Y in the grid's frame, metres.
        #[arg(long, value_parser = parse_xy, allow_hyphen_values = true)]
        start: [f64; 2],
        /// Goal X,Y in the grid's frame, metres.
        #[arg(long, value_parser = parse_xy, allow_hyphen_values = true)]
        goal: [f64; 2],
        /// The radius kept from obstacles, metres (default: as `process`, the robot's radius
        /// plus its clearance and half a map cell; 0.35 m for the Nomad Scout).
        #[arg(long)]
        robot_radius: Option<f64>,
        /// Pipeline configuration, TOML (its `[robot]` and `[planner]`).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Write PATH.json here instead of stdout.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// `demo` and `load` (and any other command): run by `stereonav-tools` with the same
    /// arguments.
    #[command(external_subcommand)]
    External(Vec<OsString>),
}

use stereonav_common::outln;

fn main() {
    stereonav_common::cli::run_binary(|| run(Cli::parse()));
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Process {
            pair,
            goal,
            out,
            json,
            labels,
            config,
            picture,
        } => process(
            &pair,
            goal,
            &ProcessOutputs {
                out,
                json,
                labels,
                picture,
            },
            config.as_deref(),
        ),
        Command::Disparity {
            pair,
            out,
            repeat,
            config,
        } => disparity(&pair, &out, repeat, config.as_deref()),
        Command::Bench {
            pair,
            n,
            config,
            goal,
        } => bench(&pair, n, config.as_deref(), goal),
        Command::Serve(args) => {
            let args = *args;
            stereonav_server::tls::install_crypto_provider();
            let flags = serve::Overrides {
                grpc_addr: args.grpc_addr,
                http_addr: args.http_addr,
                grpc_health_addr: args.grpc_health_addr,
                workers: args.workers,
                zenoh_endpoint: args.zenoh_endpoint,
                no_zenoh: args.no_zenoh,
                tokens: args.tokens,
                allow_unauthenticated: args.allow_unauthenticated,
                tls_cert: args.tls_cert,
                tls_key: args.tls_key,
                client_ca: args.client_ca,
                state_dir: args.state_dir,
                zenoh_acl: args.zenoh_acl,
                replica_id: args.replica_id,
                zenoh_mode: args.zenoh_mode,
                zenoh_connect: args.zenoh_connect,
                record: args.record,
                foxglove: args.foxglove,
            };
            let config = serve::ServeConfig::load(args.config.as_deref(), &flags)?;
            serve_blocking(config)
        }
        Command::Certs {
            out_dir,
            robots,
            hosts,
        } => {
            let written = stereonav_server::certs::make(&out_dir, &robots, &hosts)?;
            for f in &written.files {
                outln!("{}", f.display());
            }
            Ok(())
        }
        Command::Plan {
            grid,
            start,
            goal,
            robot_radius,
            config,
            out,
        } => plan(
            &grid,
            [start, goal],
            robot_radius,
            config.as_deref(),
            out.as_deref(),
        ),
        Command::Replay {
            recording,
            config,
            out_dir,
        } => replay(&recording, config.as_deref(), out_dir),
        Command::External(args) => run_tool(&args),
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
        Ok(serve::run(grpc, http, config, serve::shutdown_signal()).await?)
    })
}

/// `stereonav replay`: the changed frames, then the count.
fn replay(recording: &Path, config: Option<&Path>, out_dir: Option<PathBuf>) -> Result<()> {
    let options = stereonav_server::replay::ReplayOptions {
        config: config.map(|c| load_config(Some(c))).transpose()?,
        out_dir,
    };
    let mut changed = Vec::new();
    let summary = stereonav_server::replay::replay(recording, &options, &mut |line| {
        changed.push(line);
    })?;
    for line in &changed {
        outln!("{line}");
    }
    if let Some(why) = &summary.truncated {
        outln!("the recording ends early ({why}): replayed what came before");
    }
    outln!(
        "replayed {} frames: {} identical, {} changed ({} replaced frames skipped, {} recorded states)",
        summary.frames,
        summary.identical,
        summary.changed,
        summary.skipped,
        summary.states
    );
    Ok(())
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

/// What `process` writes.
#[derive(Debug)]
struct ProcessOutputs {
    out: Option<PathBuf>,
    json: bool,
    labels: Option<PathBuf>,
    picture: Option<PathBuf>,
}

fn process(
    pair: &PairArgs,
    goal: Option<[f64; 2]>,
    outputs: &ProcessOutputs,
    config: Option<&Path>,
) -> Result<()> {
    let config = load_config(config)?;
    let (camera, left, right) = load_pair(pair)?;
    let mut pipeline = Pipeline::new(&camera, &config)?;
    let frame = pipeline.process_to(&left, &right, goal)?;
    let report = frame.report();
    if let Some(path) = &outputs.labels {
        write_png(
            path,
            camera.width,
            camera.height,
            PngPixels::Gray16(frame.labels),
        )?;
    }
    if let Some(path) = &outputs.picture {
        let p = picture::demo_picture(&left, &frame, pipeline_range(&camera, &config), goal)?;
        write_canvas(path, &p)?;
    }
    let value = serde_json::to_value(&report)?;
    if let Some(path) = &outputs.out {
        write_json(&value, Some(path))?;
    }
    if outputs.json {
        outln!("{}", serde_json::to_string(&value)?);
    } else {
        outln!("{}", stereonav_server::summary::frame_summary(&report));
    }
    Ok(())
}

/// Reads a GRID.json, or the `map` of a RESULT.json.
fn load_grid(path: &Path) -> Result<OccupancyGrid> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read grid {}", path.display()))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))?;
    let grid_text = match value.get("map") {
        Some(map) => map.to_string(),
        None if value.get("clusters").is_some() => {
            bail!("{} is a RESULT.json without a map", path.display())
        }
        None => text,
    };
    OccupancyGrid::from_json(&grid_text)
        .with_context(|| format!("{} is not a valid grid", path.display()))
}

fn plan(
    grid_path: &Path,
    [start, goal]: [[f64; 2]; 2],
    robot_radius: Option<f64>,
    config: Option<&Path>,
    out: Option<&Path>,
) -> Result<()> {
    let grid = load_grid(grid_path)?;
    // The radii of `process` (robot plus clearance, and the tight radius for narrow gaps).
    // The command plans exactly the request: a goal outside the grid is `goal_outside`, one
    // that cannot be reached `goal_blocked` or `no_path`.
    let mut config = PlannerConfig {
        toward_outside_goal: false,
        toward_unreachable_goal: false,
        ..load_config(config)?.planner_config()
    };
    if let Some(r) = robot_radius {
        config.robot_radius_m = r;
        config.tight_radius_m = config.tight_radius_m.map(|t| t.min(r));
        config.keep_radius_m = config.keep_radius_m.map(|k| k.min(r));
    }
    let mut planner = Planner::new(config)?;
    let plan = planner.plan(&grid, start, goal)?;
    Ok(write_json(&serde_json::to_value(&plan)?, out)?)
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
    )?;
    Ok(())
}

fn bench(pair: &PairArgs, n: u32, config: Option<&Path>, goal: Option<[f64; 2]>) -> Result<()> {
    let config = load_config(config)?;
    let (camera, left, right) = load_pair(pair)?;
    let mut pipeline = Pipeline::new(&camera, &config)?;
    let odom = goal.map(|_| stereonav_pipeline::geometry::Pose2::default());
    // One warm-up frame: first-touch page faults of the buffers and the thread pool.
    pipeline.process_at(&left, &right, goal, odom)?;
    let mut runs: Vec<stereonav_pipeline::pipeline::StageTiming> = Vec::new();
    for _ in 0..n.max(1) {
        runs.push(pipeline.process_at(&left, &right, goal, odom)?.timing);
    }
    let binned = pipeline.stereo().config();
    outln!(
        "{}x{}, {} disparities, SGM paths {}, costs {}, {} runs ({} threads){}",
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
        rayon_threads(),
        if config.binning > 1 {
            let stage_camera = camera.binned(config.binning);
            format!(
                ", binned {n}x{n}: {}x{}, {} disparities",
                stage_camera.width,
                stage_camera.height,
                binned.max_disparity,
                n = config.binning
            )
        } else {
            String::new()
        }
    );
    outln!(
        "{:<22} {:>8} {:>8} {:>8}",
        "stage (ms)",
        "min",
        "median",
        "max"
    );
    let stages: [(&str, StageField); 14] = [
        ("binning (in, out)", |t| t.binning_ms),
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
        ("plan (memory, planner)", |t| t.plan_ms),
        ("checks", |t| t.checks_ms),
        ("total", |t| t.total_ms),
    ];
    for (name, f) in stages {
        let mut v: Vec<f64> = runs.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        if name.starts_with("binning") && config.binning <= 1 {
            continue;
        }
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

/// The threads a frame's stages share: rayon's pool (`RAYON_NUM_THREADS`, else one per
/// core).
fn rayon_threads() -> usize {
    rayon::current_num_threads()
}

/// The tools binary that runs the commands this one does not link (the demo, the load
/// generator).
const TOOLS_BINARY: &str = "stereonav-tools";

/// Runs `stereonav-tools ARGS…` (beside this binary, else on `PATH`) and exits with its
/// status.
fn run_tool(args: &[OsString]) -> Result<()> {
    let beside = std::env::current_exe()
        .ok()
        .and_then(|exe| exe.parent().map(|d| d.join(TOOLS_BINARY)))
        .filter(|p| p.is_file());
    let program = beside.unwrap_or_else(|| PathBuf::from(TOOLS_BINARY));
    let command = args
        .first()
        .map(|a| a.to_string_lossy().into_owned())
        .unwrap_or_default();
    let status = std::process::Command::new(&program)
        .args(args)
        .status()
        .with_context(|| {
            format!(
                "`stereonav {command}` is run by {TOOLS_BINARY}, which is not beside this binary or on PATH \
                 (build it: cargo build --release -p stereonav-tools)"
            )
        })?;
    std::process::exit(status.code().unwrap_or(2));
}
