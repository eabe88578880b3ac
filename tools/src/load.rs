//! `stereonav-tools load` (also `stereonav load`): N simulated robots streaming frames at R Hz for T seconds to one
//! service over gRPC. Each robot sends what an agent sends: the room rendered from poses
//! along a route it drives to and fro ([`ROUTE_STEPS`] views [`ROUTE_STEP_M`] apart,
//! rendered once), with that pose as odometry and a goal past the room's boxes, so the
//! obstacle memory fuses and the planner plans every frame; raw mono8 or PNG (`--png`). Prints capture-to-result latency (p50/p99), the latency added over
//! running the pipeline in-process, frames dropped, and the service's CPU use and resident
//! memory (sampled every [`RSS_SAMPLE_INTERVAL`]) when its pid is given. The robots stream
//! through the agent's own gRPC transport, so TLS (`--ca`) and a bearer token
//! (`--token-file`) are measured as a robot pays for them.

use anyhow::Result;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use stereonav_agent::transport::{GrpcTransport, Transport, UnaryGrpcTransport, ZenohTransport};
use stereonav_pipeline::geometry::Pose2;
use stereonav_pipeline::{Pipeline, PipelineConfig};
use stereonav_proto::{EncodedPair, FrameRequest};

/// Views along each robot's route, and how far apart, metres: 1.5 m straight ahead of the
/// room scene's start, short of its boxes.
pub const ROUTE_STEPS: usize = 16;
pub const ROUTE_STEP_M: f64 = 0.1;
/// The goal every robot is sent to, in its odometry frame (the route's start is the
/// origin): behind the room's right-hand box, as the tests use.
const GOAL_M: [f64; 2] = [3.2, -1.0];

/// How often the service's resident memory is sampled: a soak of minutes gets a
/// series to tell a flat line from a slow leak.
const RSS_SAMPLE_INTERVAL: Duration = Duration::from_secs(10);

/// Options of `stereonav load`.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    pub server: String,
    pub robots: usize,
    pub rate_hz: f64,
    pub seconds: f64,
    pub server_pid: Option<u32>,
    /// The CA (PEM) of an `https://` service.
    pub ca_pem: Option<Vec<u8>>,
    /// Send PNG images instead of raw mono8.
    pub png: bool,
    /// Print one JSON object instead of the table.
    pub json: bool,
    /// A bearer token every robot sends (the service must allow it for `load-<n>`: an
    /// operator's or admin's token does not stream; a robot token names one robot, so
    /// authenticated load runs with `--robots 1` and a token for `load-0`).
    pub token: Option<String>,
    /// Stream over Zenoh to this endpoint (e.g. `tcp/127.0.0.1:7447`, the service's
    /// `--zenoh-endpoint`) instead of gRPC to `server`.
    pub zenoh: Option<String>,
    /// The Zenoh key prefix (the service's, `stereonav` by default).
    pub zenoh_prefix: String,
    /// One unary `Process` call per frame instead of the gRPC stream.
    pub unary: bool,
}

/// Resident memory of a process, MiB, from /proc.
fn rss_mib(pid: u32) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

fn now_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i64)
}

/// CPU seconds (user + system) of a process, from /proc.
fn cpu_seconds(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = after.split_whitespace().collect();
    let (utime, stime): (f64, f64) = (fields.get(11)?.parse().ok()?, fields.get(12)?.parse().ok()?);
    // Clock ticks per second on Linux.
    const TICKS: f64 = 100.0;
    Some((utime + stime) / TICKS)
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// One view of the route: the odometry pose it was rendered from and its images.
#[derive(Debug, Clone)]
struct View {
    odom: Pose2,
    images: EncodedPair,
}

/// The room rendered from each pose of the route.
fn route_views(scene: &stereonav_sim::Scene, png: bool) -> Result<Vec<View>> {
    let mut scene = scene.clone();
    let (x0, y0) = (scene.robot.x, scene.robot.y);
    let yaw = scene.robot.yaw_deg.to_radians();
    (0..ROUTE_STEPS)
        .map(|k| {
            let along = k as f64 * ROUTE_STEP_M;
            scene.robot.x = x0 + along * yaw.cos();
            scene.robot.y = y0 + along * yaw.sin();
            let (left, right) = stereonav_sim::render_views(&scene)?;
            let images = if png {
                let encode = |img: &stereonav_pipeline::image::GrayImage| {
                    stereonav_pipeline::image::encode_png(
                        img.width(),
                        img.height(),
                        stereonav_pipeline::image::PngPixels::Gray8(&img.to_u8()),
                    )
                };
                EncodedPair::png(encode(&left)?, encode(&right)?)
            } else {
                EncodedPair::mono8(&left, &right)
            };
            Ok(View {
                odom: Pose2 {
                    x: along,
                    y: 0.0,
                    theta: 0.0,
                },
                images,
            })
        })
        .collect()
}

/// The view of frame `seq` for a robot starting at `phase`: to and fro along the route.
fn view_index(seq: u64, phase: usize) -> usize {
    let period = 2 * (ROUTE_STEPS - 1);
    let k = (seq as usize + phase) % period;
    if k < ROUTE_STEPS { k } else { period - k }
}

/// What one robot saw: frames sent, answers (latency and the part outside the pipeline,
/// ms), rejections other than drops.
#[derive(Debug, Default)]
struct RobotTally {
    robot_id: String,
    sent: u64,
    latencies: Vec<(f64, f64)>,
    errors: u64,
}

impl RobotTally {
    fn answered(&self) -> u64 {
        self.latencies.len() as u64
    }

    fn dropped(&self) -> u64 {
        self.sent.saturating_sub(self.answered() + self.errors)
    }
}

/// Streams one robot's frames and tallies its answers.
async fn drive_robot(
    transport: Box<dyn Transport>,
    camera: stereonav_pipeline::camera::CameraModel,
    views: std::sync::Arc<Vec<View>>,
    robot: usize,
    (rate, seconds): (f64, f64),
) -> Result<RobotTally> {
    let robot_id = robot_id(robot);
    let link = transport.open().await?;
    let (tx, mut results) = (link.frames, link.results);
    let frames = (rate * seconds).round() as u64;
    let id = robot_id.clone();
    let sender = tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / rate));
        for seq in 1..=frames {
            tick.tick().await;
            let view = &views[view_index(seq, robot * 3)];
            let frame = FrameRequest {
                robot_id: id.clone(),
                sequence: seq,
                capture_time_ns: now_ns(),
                camera: Some(camera.clone()),
                images: view.images.clone(),
                goal: Some(view.odom.inverse_apply(GOAL_M)),
                odom: Some(view.odom),
                forget_blind_zone: false,
            };
            if tx.send(frame).await.is_err() {
                break;
            }
        }
        frames
    });
    let mut tally = RobotTally {
        robot_id,
        ..Default::default()
    };
    while let Some(r) = results.recv().await {
        match r {
            Ok(answer) => {
                let total = (now_ns() - answer.capture_time_ns) as f64 / 1e6;
                tally
                    .latencies
                    .push((total, total - answer.report.timing_ms.total_ms));
            }
            // A frame replaced by a newer one before it ran: dropped, not an error.
            Err(reason) if reason.contains("(aborted)") => {}
            Err(_) => tally.errors += 1,
        }
    }
    tally.sent = sender.await.unwrap_or(0);
    Ok(tally)
}

/// Robot `robot`'s link to the service: Zenoh with `--zenoh`, else gRPC (unary calls with
/// `--unary`, else the stream).
fn transport_of(opts: &LoadOptions, robot: usize) -> Box<dyn Transport> {
    match &opts.zenoh {
        Some(endpoint) => Box::new(ZenohTransport {
            endpoints: stereonav_common::zenoh_link::ZenohEndpoints::client_of(endpoint),
            key_prefix: opts.zenoh_prefix.clone(),
            robot_id: robot_id(robot),
        }),
        None => {
            let grpc = GrpcTransport {
                url: opts.server.clone(),
                token: opts.token.clone(),
                ca_pem: opts.ca_pem.clone(),
                identity_pem: None,
            };
            if opts.unary {
                Box::new(UnaryGrpcTransport(grpc))
            } else {
                Box::new(grpc)
            }
        }
    }
}

/// The id of load robot `robot`.
fn robot_id(robot: usize) -> String {
    format!("load-{robot}")
}

pub fn run(opts: &LoadOptions) -> Result<()> {
    anyhow::ensure!(
        opts.robots >= 1 && opts.robots <= 64,
        "--robots must be 1 to 64"
    );
    anyhow::ensure!(
        opts.rate_hz > 0.0 && opts.rate_hz <= 100.0,
        "--rate must be in (0, 100] Hz"
    );
    anyhow::ensure!(
        opts.seconds > 0.0 && opts.seconds <= 600.0,
        "--seconds must be in (0, 600]"
    );
    let scene = stereonav_sim::scenes::room();
    let camera = scene.camera_model()?;
    let views = std::sync::Arc::new(route_views(&scene, opts.png)?);
    let inproc_ms = in_process_ms(&camera, &views)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let cpu0 = opts.server_pid.and_then(cpu_seconds);
    let wall0 = Instant::now();
    let rss = std::sync::Arc::new(std::sync::Mutex::new(Vec::<f64>::new()));
    let tallies = runtime.block_on(async {
        if let Some(pid) = opts.server_pid {
            let rss = rss.clone();
            tokio::spawn(async move {
                let mut tick = tokio::time::interval(RSS_SAMPLE_INTERVAL);
                loop {
                    tick.tick().await;
                    if let (Some(mib), Ok(mut series)) = (rss_mib(pid), rss.lock()) {
                        series.push(mib);
                    }
                }
            });
        }
        let tasks: Vec<_> = (0..opts.robots)
            .map(|robot| {
                let transport = transport_of(opts, robot);
                tokio::spawn(drive_robot(
                    transport,
                    camera.clone(),
                    views.clone(),
                    robot,
                    (opts.rate_hz, opts.seconds),
                ))
            })
            .collect();
        let mut tallies = Vec::new();
        for t in tasks {
            tallies.push(t.await??);
        }
        anyhow::Ok(tallies)
    })?;
    let wall = wall0.elapsed().as_secs_f64();
    let cpu = opts
        .server_pid
        .zip(cpu0)
        .and_then(|(pid, c0)| Some(100.0 * (cpu_seconds(pid)? - c0) / wall));
    let rss = rss.lock().map(|s| s.clone()).unwrap_or_default();
    let report = Report::of(opts, &tallies, inproc_ms, cpu, rss);
    if opts.json {
        println!("{}", report.json());
    } else {
        report.print();
    }
    Ok(())
}

/// The median pipeline time of the route's first view run in-process, ms.
fn in_process_ms(camera: &stereonav_pipeline::camera::CameraModel, views: &[View]) -> Result<f64> {
    let mut local = Pipeline::new(camera, &PipelineConfig::default())?;
    let (left, right) = views[0].images.decode()?;
    let mut times: Vec<f64> = (0..10)
        .map(|_| {
            local
                .process_at(&left, &right, Some(GOAL_M), Some(views[0].odom))
                .map(|f| f.timing.total_ms)
        })
        .collect::<std::result::Result<_, _>>()?;
    times.sort_by(f64::total_cmp);
    Ok(percentile(&times, 0.5))
}

/// The figures of a load run.
struct Report {
    robots: usize,
    rate_hz: f64,
    seconds: f64,
    sent: u64,
    answered: u64,
    dropped: u64,
    errors: u64,
    latency: Vec<f64>,
    outside: Vec<f64>,
    per_robot: Vec<(String, u64, u64, u64)>,
    cpu_percent: Option<f64>,
    inproc_ms: f64,
    rss_mib: Vec<f64>,
}

impl Report {
    fn of(
        opts: &LoadOptions,
        tallies: &[RobotTally],
        inproc_ms: f64,
        cpu_percent: Option<f64>,
        rss_mib: Vec<f64>,
    ) -> Self {
        let (mut latency, mut outside): (Vec<f64>, Vec<f64>) = tallies
            .iter()
            .flat_map(|t| t.latencies.iter().copied())
            .unzip();
        latency.sort_by(f64::total_cmp);
        outside.sort_by(f64::total_cmp);
        Self {
            robots: opts.robots,
            rate_hz: opts.rate_hz,
            seconds: opts.seconds,
            sent: tallies.iter().map(|t| t.sent).sum(),
            answered: tallies.iter().map(RobotTally::answered).sum(),
            dropped: tallies.iter().map(RobotTally::dropped).sum(),
            errors: tallies.iter().map(|t| t.errors).sum(),
            latency,
            outside,
            per_robot: tallies
                .iter()
                .map(|t| (t.robot_id.clone(), t.sent, t.answered(), t.dropped()))
                .collect(),
            cpu_percent,
            inproc_ms,
            rss_mib,
        }
    }

    /// The `--json` object (a contract: `robots`, `rate_hz`, `seconds`, `sent`,
    /// `answered`, `dropped`, `errors`, `latency_ms` {p50, p90, p99, max}, `per_robot`
    /// [{robot_id, sent, answered, dropped}], `service_cpu_percent` with a pid,
    /// `inproc_total_ms`; and `outside_pipeline_ms`, `service_rss_mib` beside them).
    fn json(&self) -> serde_json::Value {
        let mut v = serde_json::json!({
            "robots": self.robots,
            "rate_hz": self.rate_hz,
            "seconds": self.seconds,
            "sent": self.sent,
            "answered": self.answered,
            "dropped": self.dropped,
            "errors": self.errors,
            "latency_ms": {
                "p50": finite(percentile(&self.latency, 0.5)),
                "p90": finite(percentile(&self.latency, 0.9)),
                "p99": finite(percentile(&self.latency, 0.99)),
                "max": finite(self.latency.last().copied().unwrap_or(f64::NAN)),
            },
            "outside_pipeline_ms": {
                "p50": finite(percentile(&self.outside, 0.5)),
                "p90": finite(percentile(&self.outside, 0.9)),
            },
            "per_robot": self.per_robot.iter().map(|(id, sent, answered, dropped)| serde_json::json!({
                "robot_id": id, "sent": sent, "answered": answered, "dropped": dropped,
            })).collect::<Vec<_>>(),
            "inproc_total_ms": finite(self.inproc_ms),
        });
        if let Some(cpu) = self.cpu_percent {
            v["service_cpu_percent"] = serde_json::json!(cpu);
        }
        if !self.rss_mib.is_empty() {
            v["service_rss_mib"] = serde_json::json!(self.rss_mib);
        }
        v
    }

    fn print(&self) {
        let lost = self.dropped + self.errors;
        println!(
            "robots {} × {:.1} Hz × {:.0} s: sent {}, answered {}, dropped {}, errors {} ({:.1} % not answered)",
            self.robots,
            self.rate_hz,
            self.seconds,
            self.sent,
            self.answered,
            self.dropped,
            self.errors,
            100.0 * lost as f64 / self.sent.max(1) as f64
        );
        let p = |q| percentile(&self.latency, q);
        println!(
            "latency capture→result: p50 {:.1} ms, p90 {:.1} ms, p99 {:.1} ms; in-process pipeline {:.1} ms",
            p(0.5),
            p(0.9),
            p(0.99),
            self.inproc_ms
        );
        println!(
            "outside the pipeline (capture→result minus the service's own total, per frame): p50 {:.2} ms, p90 {:.2} ms",
            percentile(&self.outside, 0.5),
            percentile(&self.outside, 0.9)
        );
        for (id, sent, answered, dropped) in &self.per_robot {
            println!("  {id}: sent {sent}, answered {answered}, dropped {dropped}");
        }
        if let Some(cpu) = self.cpu_percent {
            println!("service CPU: {cpu:.0} % of one core");
        }
        if !self.rss_mib.is_empty() {
            let list: Vec<String> = self.rss_mib.iter().map(|m| format!("{m:.1}")).collect();
            println!(
                "service RSS MiB every {} s: {}",
                RSS_SAMPLE_INTERVAL.as_secs(),
                list.join(" ")
            );
        }
    }
}

/// A JSON number, or null where there is none (no answers).
fn finite(v: f64) -> serde_json::Value {
    if v.is_finite() {
        serde_json::json!(v)
    } else {
        serde_json::Value::Null
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn robots_go_to_and_fro_along_the_route() {
        let seen: Vec<usize> = (0..40).map(|s| view_index(s, 0)).collect();
        assert_eq!(&seen[..4], &[0, 1, 2, 3]);
        assert_eq!(seen[15], 15);
        assert_eq!(seen[16], 14, "turns back at the end");
        assert_eq!(seen[30], 0, "and again at the start");
        assert!(seen.windows(2).all(|w| w[0].abs_diff(w[1]) == 1));
    }
}
