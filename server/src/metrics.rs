//! The service's Prometheus metrics (`GET /metrics`, OpenMetrics text), on
//! `prometheus-client`. Base units per Prometheus convention: seconds, metres, radians.
//!
//! - service counters: frames, errors, dropped frames, evicted sessions (`…_total`);
//! - `stereonav_stage_latency_seconds{stage}`: a histogram per pipeline stage;
//! - `stereonav_sessions`, `stereonav_build_info{version}`;
//! - per robot (set from the session table at each scrape, so a robot that left has none):
//!   frames, dropped frames, errors, frame rate, age of the last frame, the mount in use.

use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::metrics::info::Info;
use prometheus_client::registry::{Registry, Unit};
use std::sync::atomic::AtomicU64;
use stereonav_pipeline::pipeline::StageTiming;

/// Histogram bucket bounds, seconds: 1 ms to 5 s (a frame takes 5–200 ms).
const LATENCY_BUCKETS_S: [f64; 11] = [
    0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 5.0,
];

type StageLabel = [(&'static str, &'static str); 1];
type RobotLabel = [(&'static str, String); 1];
type FloatGauge = Gauge<f64, AtomicU64>;

/// A histogram with the latency buckets (a `fn` so that a family can build one per stage).
fn latency_histogram() -> Histogram {
    Histogram::new(LATENCY_BUCKETS_S)
}

/// What one robot's session reports at a scrape.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotSample {
    pub robot_id: String,
    pub frames: u64,
    pub dropped: u64,
    pub errors: u64,
    pub rate_hz: f64,
    pub last_frame_age_s: Option<f64>,
    /// Pitch (rad), height (m), roll (rad) of the mount in use.
    pub mount: Option<[f64; 3]>,
}

/// Per-robot gauges (a robot's counters are reported as gauges: they start again when its
/// session is evicted and comes back).
#[derive(Debug, Default)]
struct RobotGauges {
    frames: Family<RobotLabel, Gauge>,
    dropped: Family<RobotLabel, Gauge>,
    errors: Family<RobotLabel, Gauge>,
    rate_hz: Family<RobotLabel, FloatGauge>,
    last_frame_age: Family<RobotLabel, FloatGauge>,
    pitch: Family<RobotLabel, FloatGauge>,
    height: Family<RobotLabel, FloatGauge>,
    roll: Family<RobotLabel, FloatGauge>,
}

/// The service's metrics; counters are updated as frames go, gauges at each scrape.
#[derive(Debug)]
pub struct Metrics {
    registry: Registry,
    frames: Counter,
    errors: Counter,
    dropped: Counter,
    results_dropped: Counter,
    evicted: Counter,
    alone: Counter,
    not_recorded: Counter,
    sessions: Gauge,
    stage_latency: Family<StageLabel, Histogram, fn() -> Histogram>,
    robots: RobotGauges,
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    pub fn new() -> Self {
        let mut registry = Registry::default();
        let m = Metrics {
            frames: Counter::default(),
            errors: Counter::default(),
            dropped: Counter::default(),
            results_dropped: Counter::default(),
            evicted: Counter::default(),
            alone: Counter::default(),
            not_recorded: Counter::default(),
            sessions: Gauge::default(),
            stage_latency: Family::new_with_constructor(latency_histogram),
            robots: RobotGauges::default(),
            registry: Registry::default(),
        };
        registry.register(
            "stereonav_build",
            "The service's version.",
            Info::new([("version", env!("CARGO_PKG_VERSION"))]),
        );
        registry.register("stereonav_frames", "Frames processed.", m.frames.clone());
        registry.register(
            "stereonav_errors",
            "Frames rejected as invalid or failed.",
            m.errors.clone(),
        );
        registry.register(
            "stereonav_dropped_frames",
            "Frames replaced by newer ones before processing.",
            m.dropped.clone(),
        );
        registry.register(
            "stereonav_results_dropped",
            "Results replaced by newer ones of the same robot before they could be sent (Zenoh).",
            m.results_dropped.clone(),
        );
        registry.register(
            "stereonav_sessions_evicted",
            "Idle robot sessions removed to make room for a new robot.",
            m.evicted.clone(),
        );
        registry.register(
            "stereonav_frames_alone",
            "Frames run on their worker's own thread because another worker was busy (the others spread over every core).",
            m.alone.clone(),
        );
        registry.register(
            "stereonav_record_dropped",
            "Frames not recorded (serve --record) because the recorder was behind.",
            m.not_recorded.clone(),
        );
        registry.register("stereonav_sessions", "Robot sessions.", m.sessions.clone());
        registry.register_with_unit(
            "stereonav_stage_latency",
            "Pipeline stage latency per frame.",
            Unit::Seconds,
            m.stage_latency.clone(),
        );
        let r = &m.robots;
        let per_robot: [(&str, &str, Family<RobotLabel, Gauge>); 3] = [
            (
                "stereonav_robot_frames",
                "Frames processed for the robot since its session began.",
                r.frames.clone(),
            ),
            (
                "stereonav_robot_dropped_frames",
                "The robot's frames replaced by newer ones before processing.",
                r.dropped.clone(),
            ),
            (
                "stereonav_robot_errors",
                "The robot's frames rejected as invalid or failed.",
                r.errors.clone(),
            ),
        ];
        for (name, help, family) in per_robot {
            registry.register(name, help, family);
        }
        registry.register(
            "stereonav_robot_frame_rate_hertz",
            "The robot's frame rate (moving average), Hz.",
            r.rate_hz.clone(),
        );
        let per_robot_units: [(&str, &str, Unit, Family<RobotLabel, FloatGauge>); 4] = [
            (
                "stereonav_robot_last_frame_age",
                "Time since the robot's last frame.",
                Unit::Seconds,
                r.last_frame_age.clone(),
            ),
            (
                "stereonav_robot_mount_pitch",
                "Pitch of the camera mount in use (down positive).",
                Unit::Other("radians".into()),
                r.pitch.clone(),
            ),
            (
                "stereonav_robot_mount_height",
                "Height of the camera above the floor in use.",
                Unit::Meters,
                r.height.clone(),
            ),
            (
                "stereonav_robot_mount_roll",
                "Roll of the camera mount in use.",
                Unit::Other("radians".into()),
                r.roll.clone(),
            ),
        ];
        for (name, help, unit, family) in per_robot_units {
            registry.register_with_unit(name, help, unit, family);
        }
        Metrics { registry, ..m }
    }

    /// A frame processed, with its stages' times (kept as histograms in seconds).
    pub fn frame_processed(&self, t: &StageTiming) {
        self.frames.inc();
        let stages = [
            ("stereo", t.stereo_ms),
            ("ground", t.ground_ms),
            ("floor", t.floor_ms),
            ("segment", t.segment_ms),
            ("map", t.map_ms),
            ("plan", t.plan_ms),
            ("total", t.total_ms),
            ("decode", t.decode_ms),
            ("binning", t.binning_ms),
        ];
        for (stage, ms) in stages {
            // Binning is a stage only where the pipeline bins (`[pipeline] binning`).
            if stage == "binning" && ms == 0.0 {
                continue;
            }
            self.stage_latency
                .get_or_create(&[("stage", stage)])
                .observe(ms / 1000.0);
        }
    }

    /// A frame run on its worker's own thread (see `Engine::run_turn`).
    pub fn frame_alone(&self) {
        self.alone.inc();
    }

    /// A frame the recorder could not take (its queue was full).
    pub fn turn_not_recorded(&self) {
        self.not_recorded.inc();
    }

    pub fn frame_failed(&self) {
        self.errors.inc();
    }

    pub fn frame_dropped(&self) {
        self.dropped.inc();
    }

    /// `n` results replaced by newer ones before they were sent.
    pub fn results_dropped(&self, n: u64) {
        self.results_dropped.inc_by(n);
    }

    pub fn session_evicted(&self) {
        self.evicted.inc();
    }

    /// Frames processed so far.
    pub fn frames(&self) -> u64 {
        self.frames.get()
    }

    /// Sessions evicted so far.
    pub fn evicted(&self) -> u64 {
        self.evicted.get()
    }

    /// Frames run on their worker's own thread so far.
    pub fn frames_alone(&self) -> u64 {
        self.alone.get()
    }

    /// The OpenMetrics text of every metric, with the per-robot gauges set from `robots`.
    pub fn render(&self, robots: &[RobotSample]) -> String {
        self.sessions.set(robots.len() as i64);
        let r = &self.robots;
        for family in [&r.frames, &r.dropped, &r.errors] {
            family.clear();
        }
        for family in [&r.rate_hz, &r.last_frame_age, &r.pitch, &r.height, &r.roll] {
            family.clear();
        }
        for s in robots {
            let label = [("robot", s.robot_id.clone())];
            let count = |n: u64| i64::try_from(n).unwrap_or(i64::MAX);
            r.frames.get_or_create(&label).set(count(s.frames));
            r.dropped.get_or_create(&label).set(count(s.dropped));
            r.errors.get_or_create(&label).set(count(s.errors));
            r.rate_hz.get_or_create(&label).set(s.rate_hz);
            if let Some(age) = s.last_frame_age_s {
                r.last_frame_age.get_or_create(&label).set(age);
            }
            if let Some([pitch, height, roll]) = s.mount {
                r.pitch.get_or_create(&label).set(pitch);
                r.height.get_or_create(&label).set(height);
                r.roll.get_or_create(&label).set(roll);
            }
        }
        let mut text = String::new();
        // Writing into a String cannot fail.
        let _ = encode(&mut text, &self.registry);
        text
    }
}

/// The content type of [`Metrics::render`]'s text.
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_counters_latency_in_seconds_build_info_and_robots() {
        let m = Metrics::new();
        m.frame_processed(&StageTiming {
            stereo_ms: 12.0,
            total_ms: 30.0,
            ..Default::default()
        });
        m.frame_dropped();
        m.session_evicted();
        let robot = RobotSample {
            robot_id: "scout-1".into(),
            frames: 7,
            dropped: 1,
            errors: 0,
            rate_hz: 9.5,
            last_frame_age_s: Some(0.25),
            mount: Some([0.349, 0.45, 0.0]),
        };
        let text = m.render(std::slice::from_ref(&robot));
        for line in [
            "stereonav_frames_total 1",
            "stereonav_dropped_frames_total 1",
            "stereonav_sessions_evicted_total 1",
            "stereonav_sessions 1",
            "stereonav_build_info{version=\"0.1.0\"} 1",
            "stereonav_stage_latency_seconds_bucket{le=\"0.02\",stage=\"stereo\"} 1",
            "stereonav_stage_latency_seconds_bucket{le=\"0.01\",stage=\"stereo\"} 0",
            "stereonav_stage_latency_seconds_count{stage=\"total\"} 1",
            "stereonav_robot_frames{robot=\"scout-1\"} 7",
            "stereonav_robot_frame_rate_hertz{robot=\"scout-1\"} 9.5",
            "stereonav_robot_mount_height_meters{robot=\"scout-1\"} 0.45",
            "stereonav_robot_last_frame_age_seconds{robot=\"scout-1\"} 0.25",
        ] {
            assert!(text.contains(line), "{line} missing in\n{text}");
        }
        assert!(text.ends_with("# EOF\n"), "{text}");
        // A robot that left has no series at the next scrape.
        let text = m.render(&[]);
        assert!(!text.contains("scout-1"), "{text}");
        assert!(text.contains("stereonav_sessions 0"), "{text}");
    }
}
