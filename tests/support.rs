//! What the end-to-end tests share: the workspace's binaries, free loopback ports, a
//! `stereonav serve` process that is killed when dropped, the repository's scenes and a
//! closed loop of the agent library over real gRPC.

use std::net::TcpListener;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::Duration;
use stereonav_agent::agent::{AgentOptions, SimCamera, Trajectory, run};
use stereonav_agent::base::{ScoutLimits, SimScout};
use stereonav_agent::transport::Transport;

pub type TestError = Box<dyn std::error::Error + Send + Sync>;
pub type TestResult = Result<(), TestError>;

/// One closed loop at a time per test binary: each runs a service, a renderer and a
/// pipeline on a two-core machine.
pub static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// A workspace binary next to this test's build (`target/<profile>/NAME`). `cargo test
/// --workspace` builds them (the server, agent and tools crates have integration tests; a
/// crate without one would not get its binary built).
pub fn binary(name: &str) -> Result<PathBuf, TestError> {
    let exe = std::env::current_exe()?;
    // target/<profile>/deps/<test> → target/<profile>/<name>
    let dir = exe
        .parent()
        .and_then(|deps| deps.parent())
        .ok_or("test executable has no target directory")?;
    let path = dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    if !path.is_file() {
        return Err(format!(
            "{} is not built: run `cargo test --workspace` (or `cargo build --workspace`) first",
            path.display()
        )
        .into());
    }
    Ok(path)
}

/// A loopback port that was free a moment ago, for a server this code cannot hand a
/// listener to and that cannot report the port it bound (a Zenoh endpoint, a process
/// restarted on the same port). Prefer [`serve`], which binds port 0.
pub fn free_port() -> Result<u16, TestError> {
    Ok(TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// A running `stereonav serve`, killed on drop, with the ports it listens on.
#[derive(Debug)]
pub struct Service {
    child: Child,
    pub grpc: u16,
    pub http: u16,
}

impl Service {
    /// The gRPC URL.
    pub fn url(&self) -> String {
        format!("http://127.0.0.1:{}", self.grpc)
    }

    /// The service's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The service's exit status, if it has exited.
    pub fn try_wait(&mut self) -> std::io::Result<Option<std::process::ExitStatus>> {
        self.child.try_wait()
    }

    /// `kill -9`: the process ends at once, saving nothing.
    pub fn kill(&mut self) -> std::io::Result<()> {
        self.child.kill()?;
        self.child.wait().map(|_| ())
    }

    /// SIGTERM (the `kill` command: the standard library sends only SIGKILL); does not wait.
    pub fn terminate(&self) -> std::io::Result<()> {
        self.signal("TERM")
    }

    /// Sends `signal` (a name `kill` knows: STOP, CONT, TERM, ...); does not wait.
    pub fn signal(&self, signal: &str) -> std::io::Result<()> {
        let status = Command::new("kill")
            .args([&format!("-{signal}"), &self.child.id().to_string()])
            .status()?;
        if status.success() {
            Ok(())
        } else {
            Err(std::io::Error::other(format!(
                "kill -{signal} exited with {status}"
            )))
        }
    }

    /// Waits for the process to end.
    pub fn wait(&mut self) -> std::io::Result<std::process::ExitStatus> {
        self.child.wait()
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts `stereonav serve` on loopback ports the service picks itself (port 0: no race
/// with another test for a port), with `extra` arguments (default `--no-zenoh`), and
/// waits for the line that names the bound addresses.
pub fn serve(extra: &[&str]) -> Result<Service, TestError> {
    serve_on(0, 0, extra)
}

/// [`serve`] on given ports (0: any).
pub fn serve_on(grpc: u16, http: u16, extra: &[&str]) -> Result<Service, TestError> {
    let extra: Vec<&str> = if extra.is_empty() {
        vec!["--no-zenoh"]
    } else {
        extra.to_vec()
    };
    let mut child = Command::new(binary("stereonav")?)
        .args(["serve", "--workers", "2"])
        .args([
            "--grpc-addr",
            &format!("127.0.0.1:{grpc}"),
            "--http-addr",
            &format!("127.0.0.1:{http}"),
        ])
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()?;
    let banners = lines_containing(child.stderr.take().ok_or("no stderr")?, "gRPC on ");
    let mut svc = Service {
        child,
        grpc: 0,
        http: 0,
    };
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    (svc.grpc, svc.http) = loop {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        let line = banners
            .recv_timeout(left)
            .map_err(|_| "the service did not report its addresses in 30 s")?;
        if let Some(ports) = banner_ports(&line) {
            break ports;
        }
    };
    Ok(svc)
}

/// Drains a child's output on a thread of its own, so the child never blocks on a full
/// pipe, and sends each line that contains `marker`.
pub fn lines_containing(
    output: impl std::io::Read + Send + 'static,
    marker: &'static str,
) -> std::sync::mpsc::Receiver<String> {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        use std::io::BufRead as _;
        for line in std::io::BufReader::new(output)
            .lines()
            .map_while(Result::ok)
        {
            if line.contains(marker) {
                let _ = tx.send(line);
            }
        }
    });
    rx
}

/// The ports of `stereonav serve`'s banner, "… gRPC on 127.0.0.1:P, REST on http://127.0.0.1:Q, …".
fn banner_ports(line: &str) -> Option<(u16, u16)> {
    let port_after = |marker: &str| -> Option<u16> {
        let rest = line.split(marker).nth(1)?;
        let addr = rest.split([',', ' ']).next()?;
        addr.rsplit(':').next()?.parse().ok()
    };
    let rest = port_after("REST on http://").or_else(|| port_after("REST on https://"))?;
    Some((port_after("gRPC on ")?, rest))
}

/// A scene of the repository's `scenes/`.
pub fn scene(name: &str) -> Result<stereonav_sim::Scene, TestError> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../scenes")
        .join(name);
    Ok(stereonav_sim::Scene::from_toml(
        &std::fs::read_to_string(&path)?,
        name,
    )?)
}

/// `scene` seen by a camera of twice its resolution, 640 × 480 for the scenes' 320 × 240:
/// the same field of view (focal lengths doubled, the principal point at the same place,
/// `2 c + 0.5` in pixel centres).
pub fn at_twice_the_resolution(mut scene: stereonav_sim::Scene) -> stereonav_sim::Scene {
    let c = &mut scene.camera;
    (c.width, c.height) = (2 * c.width, 2 * c.height);
    (c.fx, c.fy) = (2.0 * c.fx, 2.0 * c.fy);
    (c.cx, c.cy) = (2.0 * c.cx + 0.5, 2.0 * c.cy + 0.5);
    scene
}

/// Starts [`serve`] with `config` (a service TOML) in a file of its own, removed once the
/// service has read it.
pub fn serve_with_config(tag: &str, config: &str) -> Result<Service, TestError> {
    let path =
        std::env::temp_dir().join(format!("stereonav-e2e-{tag}-{}.toml", std::process::id()));
    std::fs::write(&path, config)?;
    let path_arg = path.to_string_lossy().into_owned();
    let svc = serve(&["--no-zenoh", "--config", &path_arg]);
    let _ = std::fs::remove_file(&path);
    svc
}

/// Agent options for the tests. Debug builds run the pipeline slower than release: a
/// longer result timeout keeps the robot from stopping for stale results between frames.
pub fn options(robot: &str, goal: [f64; 2]) -> AgentOptions {
    AgentOptions {
        robot_id: robot.into(),
        goal: Some(goal),
        capture_hz: 4.0,
        result_timeout: Duration::from_millis(if cfg!(debug_assertions) { 1500 } else { 300 }),
        max_duration: Duration::from_secs(90),
        ..Default::default()
    }
}

/// Runs the simulated Scout in `scene` to the goal over `transport`.
pub async fn drive_with(
    scene: &stereonav_sim::Scene,
    opts: &AgentOptions,
    transport: &dyn Transport,
) -> Result<Trajectory, TestError> {
    let mut base = SimScout::new(scene, ScoutLimits::default());
    let mut camera = SimCamera::new(scene)?;
    let (_stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    Ok(run(opts, &mut base, &mut camera, transport, stop_rx).await)
}

/// Runs the simulated Scout in `scene` to the goal over gRPC on `grpc`.
pub async fn drive(
    scene: &stereonav_sim::Scene,
    opts: &AgentOptions,
    grpc: u16,
) -> Result<Trajectory, TestError> {
    let transport = stereonav_agent::transport::GrpcTransport {
        url: format!("http://127.0.0.1:{grpc}"),
        token: None,
        ca_pem: None,
        identity_pem: None,
    };
    drive_with(scene, opts, &transport).await
}

/// Smallest distance (metres) between the robot's footprint (radius `radius`) along the
/// true trajectory and any box or wall of the scene; negative means overlap.
pub fn min_clearance(traj: &Trajectory, scene: &stereonav_sim::Scene, radius: f64) -> f64 {
    let rects = scene
        .boxes
        .iter()
        .filter(|b| !b.is_phantom())
        .map(|b| (b.center, [b.size[0], b.size[1]], b.yaw_deg))
        .chain(scene.walls.iter().map(|w| {
            let (dx, dy) = (w.to[0] - w.from[0], w.to[1] - w.from[1]);
            (
                [(w.from[0] + w.to[0]) / 2.0, (w.from[1] + w.to[1]) / 2.0],
                [dx.hypot(dy), w.thickness],
                dy.atan2(dx).to_degrees(),
            )
        }))
        .collect::<Vec<_>>();
    let mut best = f64::INFINITY;
    for p in &traj.poses {
        for (c, size, yaw) in &rects {
            let (s, co) = yaw.to_radians().sin_cos();
            let (dx, dy) = (p[1] - c[0], p[2] - c[1]);
            let (lx, ly) = (co * dx + s * dy, -s * dx + co * dy);
            let q = (
                (lx.abs() - size[0] / 2.0).max(0.0),
                (ly.abs() - size[1] / 2.0).max(0.0),
            );
            best = best.min(q.0.hypot(q.1) - radius);
        }
    }
    best
}

/// Smallest distance (metres) of the robot's centre from the edge of any drop it stayed
/// out of; negative when the centre entered one.
pub fn min_drop_margin(traj: &Trajectory, scene: &stereonav_sim::Scene) -> f64 {
    let mut best = f64::INFINITY;
    for p in &traj.poses {
        for d in &scene.drops {
            let (x, y) = (p[1], p[2]);
            let inside = x >= d.min[0] && x <= d.max[0] && y >= d.min[1] && y <= d.max[1];
            let margin = if inside {
                -[x - d.min[0], d.max[0] - x, y - d.min[1], d.max[1] - y]
                    .into_iter()
                    .fold(f64::INFINITY, f64::min)
            } else {
                let qx = (d.min[0] - x).max(0.0).max(x - d.max[0]);
                let qy = (d.min[1] - y).max(0.0).max(y - d.max[1]);
                qx.hypot(qy)
            };
            best = best.min(margin);
        }
    }
    best
}

/// An HTTP/1.1 request with an optional bearer token: (status, body).
pub fn http(
    port: u16,
    method: &str,
    path: &str,
    token: Option<&str>,
) -> Result<(u16, String), TestError> {
    use std::io::{Read as _, Write as _};
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port))?;
    s.set_read_timeout(Some(Duration::from_secs(10)))?;
    let auth = token.map_or(String::new(), |t| format!("Authorization: Bearer {t}\r\n"));
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n{auth}Content-Length: 0\r\nConnection: close\r\n\r\n"
    )?;
    // A body that is not text (a PNG) comes back lossily: the status is what is read.
    let mut bytes = Vec::new();
    s.read_to_end(&mut bytes)?;
    let text = String::from_utf8_lossy(&bytes).into_owned();
    let status = text.split_whitespace().nth(1).ok_or("no status")?.parse()?;
    let body = text
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_owned())
        .unwrap_or_default();
    Ok((status, body))
}

/// A gRPC client of the service on 127.0.0.1:`port`, with message limits for full frames.
pub async fn grpc_client(
    port: u16,
) -> Result<
    stereonav_proto::pb::perception_client::PerceptionClient<tonic::transport::Channel>,
    TestError,
> {
    Ok(
        stereonav_proto::pb::perception_client::PerceptionClient::connect(format!(
            "http://127.0.0.1:{port}"
        ))
        .await?
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20),
    )
}

/// Sends frames over `link` one at a time until one is answered (declarations and fleet
/// membership take a moment), then one more, and drops the link's sender at once: the
/// sequences answered after that, until the link closes (10 s at most between answers).
/// Returns (the last frame's sequence, the sequences answered after the drop).
pub async fn answers_after_the_last_frame(
    link: stereonav_agent::transport::Link,
    request: impl Fn(u64) -> Result<stereonav_proto::FrameRequest, TestError>,
) -> Result<(u64, Vec<u64>), TestError> {
    let (frames, mut results) = (link.frames, link.results);
    let mut first = None;
    for sequence in 1..=20u64 {
        frames.send(request(sequence)?).await?;
        if let Ok(Some(Ok(answer))) =
            tokio::time::timeout(Duration::from_secs(3), results.recv()).await
        {
            first = Some(answer.sequence);
            break;
        }
    }
    let last = first.ok_or("no frame answered")? + 1;
    frames.send(request(last)?).await?;
    drop(frames);
    let mut sequences = Vec::new();
    while let Ok(Some(r)) = tokio::time::timeout(Duration::from_secs(10), results.recv()).await {
        sequences.push(r.map(|a| a.sequence)?);
    }
    Ok((last, sequences))
}
