//! `stereonav-agent --server URL|--zenoh ENDPOINT --robot-id ID (--frames DIR|REC.mcap | --sim-scene SCENE)
//! [--goal X,Y] [--trajectory-out TRAJ.json]`

use anyhow::{Context, Result, bail};
use clap::Parser;
use std::path::PathBuf;
use std::time::Duration;
use stereonav_agent::agent::{AgentOptions, run};
use stereonav_agent::base::{Base, NoBase, ScoutLimits, SimScout};
use stereonav_agent::frames::{DirFrames, FrameSource, McapFrames, SimCamera};
use stereonav_agent::ros2::{Ros2Base, Ros2BaseConfig};
use stereonav_agent::transport::{GrpcTransport, Transport, ZenohTransport};
use stereonav_common::cli::parse_xy;
use stereonav_common::zenoh_link::ZenohEndpoints;

#[derive(Debug, Parser)]
#[command(
    name = "stereonav-agent",
    version,
    about = "The robot-side agent of stereonav: streams stereo pairs to the service and drives the base along the planned path"
)]
struct Cli {
    /// The service's gRPC address, e.g. http://127.0.0.1:50051; several, comma-separated,
    /// for a fleet of replicas: the agent fails over to the next when one cannot be reached.
    #[arg(
        long,
        value_delimiter = ',',
        conflicts_with = "zenoh",
        required_unless_present = "zenoh"
    )]
    server: Vec<String>,
    /// Reach the service over Zenoh through this endpoint, e.g. tcp/127.0.0.1:7447.
    #[arg(long)]
    zenoh: Option<String>,
    /// Key prefix of the service's Zenoh keys.
    #[arg(long, default_value = "stereonav")]
    zenoh_prefix: String,
    /// This robot's id: its session on the service (one per robot).
    #[arg(long, default_value = "scout")]
    robot_id: String,
    /// A directory of numbered pairs left_NNNNNN.png / right_NNNNNN.png with camera.json,
    /// or a recording of `stereonav serve --record` (REC.mcap: its frames as recorded).
    #[arg(
        long,
        conflicts_with = "sim_scene",
        required_unless_present = "sim_scene"
    )]
    frames: Option<PathBuf>,
    /// camera.json of the --frames pairs (default: DIR/camera.json, or the recording's).
    #[arg(long, requires = "frames")]
    camera: Option<PathBuf>,
    /// Simulate the robot and its camera in this scene (TOML, see the README).
    #[arg(long)]
    sim_scene: Option<PathBuf>,
    /// Drive a ROS 2 base through zenoh-bridge-ros2dds at this endpoint (Twist on
    /// cmd_vel, Odometry from odom). Needed with --frames and --goal (--frames alone only
    /// streams); --sim-scene simulates the base.
    #[arg(long, conflicts_with = "sim_scene")]
    ros2_base: Option<String>,
    /// Zenoh key of the ROS 2 base's velocity commands (a namespaced robot: ns/cmd_vel).
    #[arg(long, default_value = "cmd_vel")]
    cmd_vel_key: String,
    /// Zenoh key of the ROS 2 base's odometry.
    #[arg(long, default_value = "odom")]
    odom_key: String,
    /// Republish each result on the ROS 2 bridge beside cmd_vel (its namespace): map
    /// (OccupancyGrid), plan (Path), obstacles (MarkerArray), tf (TFMessage), in CDR.
    #[arg(long, requires = "ros2_base")]
    ros2_publish: bool,
    /// Goal X,Y in the odometry (simulation: the scene's world) frame, metres. Without one
    /// the agent streams frames and keeps the base stopped.
    #[arg(long, value_parser = parse_xy, allow_hyphen_values = true)]
    goal: Option<[f64; 2]>,
    /// Write the run's record (TRAJ.json) here.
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
    /// Developer tool: instead of driving, replay a recorded simulated run (its TRAJ.json
    /// `captures`) through the service frame by frame, each rendered again from its true
    /// pose in --sim-scene, and print what the service answered to each (JSON lines).
    #[arg(long, requires = "sim_scene", conflicts_with_all = ["goal", "frames", "ros2_base"])]
    replay: Option<PathBuf>,
    /// Write the replay's lines here instead of standard output.
    #[arg(long, requires = "replay")]
    replay_out: Option<PathBuf>,
    /// A file holding the robot's bearer token (sent to a service that asks for one).
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// TLS: the CA certificate (PEM) that signed the service's certificate; use it with an
    /// https:// --server URL or a tls/ --zenoh endpoint.
    #[arg(long)]
    ca: Option<PathBuf>,
    /// mTLS: the robot's client certificate (PEM, common name = its robot id).
    #[arg(long, requires_all = ["key", "ca"])]
    cert: Option<PathBuf>,
    /// mTLS: the robot's private key (PEM).
    #[arg(long, requires = "cert")]
    key: Option<PathBuf>,
}

/// A scene file (TOML, see the README).
fn load_scene(path: &std::path::Path) -> Result<stereonav_sim::Scene> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read scene {}", path.display()))?;
    Ok(stereonav_sim::Scene::from_toml(
        &text,
        &path.display().to_string(),
    )?)
}

/// The part of TRAJ.json a replay reads.
#[derive(Debug, serde::Deserialize)]
struct Recorded {
    captures: Vec<stereonav_agent::agent::CaptureLog>,
}

/// `--replay`: the recorded run's frames through the service, one at a time.
fn replay(cli: &Cli, trajectory: &std::path::Path, transport: &dyn Transport) -> Result<()> {
    use std::io::Write;
    let scene_path = cli
        .sim_scene
        .as_ref()
        .context("--replay needs --sim-scene")?;
    let scene = load_scene(scene_path)?;
    let recorded: Recorded = serde_json::from_str(
        &std::fs::read_to_string(trajectory)
            .with_context(|| format!("cannot read {}", trajectory.display()))?,
    )
    .with_context(|| format!("{} is not a TRAJ.json with captures", trajectory.display()))?;
    let mut camera = SimCamera::new(&scene)?;
    let mut out: Box<dyn Write> = match &cli.replay_out {
        Some(p) => Box::new(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("cannot write {}", p.display()))?,
        )),
        None => Box::new(std::io::stdout().lock()),
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    runtime.block_on(stereonav_agent::replay::replay(
        &recorded.captures,
        &mut camera,
        transport,
        &cli.robot_id,
        |line| {
            writeln!(out, "{}", serde_json::to_string(&line)?)?;
            Ok(())
        },
    ))?;
    out.flush()?;
    Ok(())
}

/// The token in `path` (surrounding whitespace and the final newline dropped).
fn read_token(path: Option<&std::path::Path>) -> Result<Option<String>> {
    let Some(path) = path else { return Ok(None) };
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read the token file {}", path.display()))?;
    let token = text.trim();
    anyhow::ensure!(
        !token.is_empty(),
        "the token file {} is empty",
        path.display()
    );
    Ok(Some(token.to_owned()))
}

fn transport_of(cli: &Cli) -> Result<Box<dyn Transport>> {
    Ok(match (cli.server.as_slice(), &cli.zenoh) {
        ([url], _) => Box::new(grpc_transport(cli, url)?),
        ([_, ..], _) => {
            let each = cli
                .server
                .iter()
                .map(|url| Ok(Box::new(grpc_transport(cli, url)?) as Box<dyn Transport>))
                .collect::<Result<Vec<_>>>()?;
            Box::new(
                stereonav_agent::transport::FailoverTransport::new(each)
                    .context("give at least one --server URL")?,
            )
        }
        ([], Some(endpoint)) => Box::new(ZenohTransport {
            endpoints: ZenohEndpoints {
                // A tls/ endpoint: the service's CA, and under mTLS the robot's certificate.
                tls: cli
                    .ca
                    .as_ref()
                    .map(|ca| stereonav_common::zenoh_link::ZenohTls {
                        root_ca: Some(ca.clone()),
                        certificate: cli.cert.clone(),
                        private_key: cli.key.clone(),
                        mtls: cli.cert.is_some(),
                    }),
                ..ZenohEndpoints::client_of(endpoint)
            },
            key_prefix: cli.zenoh_prefix.clone(),
            robot_id: cli.robot_id.clone(),
        }),
        ([], None) => bail!("give --server URL or --zenoh ENDPOINT"),
    })
}

/// The gRPC transport to `url`, with the robot's credentials.
fn grpc_transport(cli: &Cli, url: &str) -> Result<GrpcTransport> {
    Ok(GrpcTransport {
        url: url.to_owned(),
        token: read_token(cli.token_file.as_deref())?,
        ca_pem: cli
            .ca
            .as_ref()
            .map(|p| {
                std::fs::read(p).with_context(|| format!("cannot read the CA {}", p.display()))
            })
            .transpose()?,
        identity_pem: match (&cli.cert, &cli.key) {
            (Some(cert), Some(key)) => Some((
                std::fs::read(cert).with_context(|| format!("cannot read {}", cert.display()))?,
                std::fs::read(key).with_context(|| format!("cannot read {}", key.display()))?,
            )),
            _ => None,
        },
    })
}

fn main() {
    stereonav_common::cli::run_binary(real_main);
}

fn real_main() -> Result<()> {
    let cli = Cli::parse();
    if let Some(trajectory) = &cli.replay {
        return replay(&cli, trajectory, transport_of(&cli)?.as_ref());
    }
    anyhow::ensure!(
        cli.capture_hz > 0.0 && cli.capture_hz <= 60.0,
        "--capture-hz {} must be in (0, 60]",
        cli.capture_hz
    );
    anyhow::ensure!(
        cli.max_seconds.is_finite() && cli.max_seconds > 0.0,
        "--max-seconds {} must be positive",
        cli.max_seconds
    );
    // The frame source and, for a simulation, the simulated base.
    let (mut source, sim): (Box<dyn FrameSource>, Option<SimScout>) =
        match (&cli.sim_scene, &cli.frames) {
            (Some(path), _) => {
                let scene = load_scene(path)?;
                (
                    Box::new(SimCamera::new(&scene)?),
                    Some(SimScout::new(&scene, ScoutLimits::default())),
                )
            }
            (None, Some(file)) if file.extension().is_some_and(|x| x == "mcap") => {
                let frames = McapFrames::open(file, cli.camera.as_deref())?;
                eprintln!("{} frames in {}", frames.len(), file.display());
                (Box::new(frames), None)
            }
            (None, Some(dir)) => {
                let frames = DirFrames::open(dir, cli.camera.as_deref())?;
                eprintln!("{} pairs in {}", frames.len(), dir.display());
                (Box::new(frames), None)
            }
            (None, None) => bail!("give --frames DIR|REC.mcap or --sim-scene SCENE"),
        };
    let opts = AgentOptions {
        robot_id: cli.robot_id.clone(),
        goal: cli.goal,
        capture_hz: cli.capture_hz,
        result_timeout: Duration::from_millis(cli.result_timeout_ms),
        max_duration: Duration::from_secs_f64(cli.max_seconds),
        ..Default::default()
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let traj = runtime.block_on(async {
        let mut base: Box<dyn Base> = match (sim, &cli.ros2_base) {
            (Some(scout), _) => Box::new(scout),
            (None, Some(endpoint)) => {
                let session = ZenohEndpoints::client_of(endpoint).open().await?;
                let config = Ros2BaseConfig {
                    cmd_vel_key: cli.cmd_vel_key.clone(),
                    odom_key: cli.odom_key.clone(),
                    publish_results: cli.ros2_publish,
                    ..Default::default()
                };
                Box::new(Ros2Base::connect(session, config).await?)
            }
            // Recorded frames with nothing to drive: stream them and record the results.
            (None, None) if cli.goal.is_none() => Box::new(NoBase),
            (None, None) => {
                bail!(
                    "--goal with --frames drives a real base: give --ros2-base ENDPOINT (zenoh-bridge-ros2dds)"
                )
            }
        };
        let transport = transport_of(&cli)?;
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            stereonav_common::signal::shutdown_signal().await;
            let _ = stop_tx.send(true);
        });
        let traj = run(
            &opts,
            base.as_mut(),
            source.as_mut(),
            transport.as_ref(),
            stop_rx,
        )
        .await;
        // The base is stopped before the program exits, whatever ended the run.
        base.stop();
        anyhow::Ok(traj)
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
    drop(runtime);
    // The exit status tells the outcome (see Outcome::exit_status); the base is stopped
    // and the record written by now.
    let status = traj
        .outcome
        .as_ref()
        .map_or(3, |o| o.exit_status(cli.goal.is_some()));
    if status != 0 {
        std::process::exit(i32::from(status));
    }
    Ok(())
}
