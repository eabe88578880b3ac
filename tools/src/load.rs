//! `stereonav-tools load` (also `stereonav load`): N simulated robots streaming frames at R Hz for T seconds to one
//! service over gRPC. Prints capture-to-result latency (p50/p99), the latency added over
//! running the pipeline in-process, frames dropped, and the service's CPU use and resident
//! memory (sampled every [`RSS_SAMPLE_INTERVAL`]) when its pid is given. The robots stream
//! through the agent's own gRPC transport, so TLS (`--ca`) and a bearer token
//! (`--token-file`) are measured as a robot pays for them.

use anyhow::Result;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use stereonav_agent::transport::{GrpcTransport, Transport};
use stereonav_pipeline::{Pipeline, PipelineConfig};
use stereonav_proto::{EncodedPair, FrameRequest};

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
    /// A bearer token every robot sends (the service must allow it for `load-<n>`: an
    /// operator's or admin's token does not stream; a robot token names one robot, so
    /// authenticated load runs with `--robots 1` and a token for `load-0`).
    pub token: Option<String>,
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
    let rendered = stereonav_sim::render(&scene)?;
    // In-process reference: the same frame through a local pipeline.
    let mut local = Pipeline::new(&camera, &PipelineConfig::default())?;
    let mut inproc: Vec<f64> = (0..10)
        .map(|_| {
            local
                .process(&rendered.left, &rendered.right)
                .map(|f| f.timing.total_ms)
        })
        .collect::<std::result::Result<_, _>>()?;
    inproc.sort_by(f64::total_cmp);
    let inproc_ms = percentile(&inproc, 0.5);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let cpu0 = opts.server_pid.and_then(cpu_seconds);
    let wall0 = Instant::now();
    let rss = std::sync::Arc::new(std::sync::Mutex::new(Vec::<f64>::new()));
    let (latencies, sent, received) = runtime.block_on(async {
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
        let mut tasks = Vec::new();
        for robot in 0..opts.robots {
            let transport = GrpcTransport {
                url: opts.server.clone(),
                token: opts.token.clone(),
                ca_pem: opts.ca_pem.clone(),
                identity_pem: None,
            };
            let template = FrameRequest {
                robot_id: format!("load-{robot}"),
                sequence: 0,
                capture_time_ns: 0,
                camera: Some(camera.clone()),
                images: EncodedPair::mono8(&rendered.left, &rendered.right),
                goal: None,
                odom: None,
                forget_blind_zone: false,
            };
            let (rate, seconds) = (opts.rate_hz, opts.seconds);
            tasks.push(tokio::spawn(async move {
                let link = transport.open().await?;
                let (tx, mut results) = (link.frames, link.results);
                let frames = (rate * seconds).round() as u64;
                let sender = tokio::spawn(async move {
                    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / rate));
                    for seq in 1..=frames {
                        tick.tick().await;
                        let mut f = template.clone();
                        f.sequence = seq;
                        f.capture_time_ns = now_ns();
                        if tx.send(f).await.is_err() {
                            break;
                        }
                    }
                    frames
                });
                let mut lat = Vec::new();
                while let Some(r) = results.recv().await {
                    if let Ok(answer) = r {
                        let total = (now_ns() - answer.capture_time_ns) as f64 / 1e6;
                        lat.push((total, total - answer.report.timing_ms.total_ms));
                    }
                }
                let sent = sender.await.unwrap_or(0);
                anyhow::Ok((lat, sent))
            }));
        }
        let (mut all, mut sent, mut received) = (Vec::new(), 0u64, 0u64);
        for t in tasks {
            let (lat, s) = t.await??;
            received += lat.len() as u64;
            sent += s;
            all.extend(lat);
        }
        anyhow::Ok((all, sent, received))
    })?;
    let wall = wall0.elapsed().as_secs_f64();
    let (mut lat, mut outside): (Vec<f64>, Vec<f64>) = latencies.into_iter().unzip();
    lat.sort_by(f64::total_cmp);
    outside.sort_by(f64::total_cmp);
    let (p50, p99) = (percentile(&lat, 0.5), percentile(&lat, 0.99));
    println!(
        "robots {} × {:.1} Hz × {:.0} s: sent {sent}, results {received}, dropped {} ({:.1} %)",
        opts.robots,
        opts.rate_hz,
        opts.seconds,
        sent - received.min(sent),
        100.0 * (sent - received.min(sent)) as f64 / sent.max(1) as f64
    );
    println!(
        "latency capture→result: p50 {p50:.1} ms, p99 {p99:.1} ms; in-process pipeline {inproc_ms:.1} ms; added p50 {:.1} ms",
        p50 - inproc_ms
    );
    println!(
        "outside the pipeline (capture→result minus the service's own total, per frame): p50 {:.2} ms, p90 {:.2} ms",
        percentile(&outside, 0.5),
        percentile(&outside, 0.9)
    );
    if let (Some(pid), Some(c0)) = (opts.server_pid, cpu0)
        && let Some(c1) = cpu_seconds(pid)
    {
        println!(
            "service CPU: {:.0} % of one core over {wall:.1} s",
            100.0 * (c1 - c0) / wall
        );
    }
    let series = rss.lock().map(|s| s.clone()).unwrap_or_default();
    if !series.is_empty() {
        let list: Vec<String> = series.iter().map(|m| format!("{m:.1}")).collect();
        println!(
            "service RSS MiB every {} s: {}",
            RSS_SAMPLE_INTERVAL.as_secs(),
            list.join(" ")
        );
    }
    Ok(())
}
