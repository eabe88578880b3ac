//! A ROS 2 base reached over Zenoh, as zenoh-bridge-ros2dds maps ROS 2 topics to key
//! expressions: `geometry_msgs/Twist` in CDR published on `cmd_vel`, `nav_msgs/Odometry`
//! in CDR read from `odom` (key names configurable for namespaced robots). A real Scout,
//! or any ROS 2 base, is driven without extra glue. With `publish_results` each result is
//! republished beside them as ROS 2 messages ([`crate::ros2_out`]): `map`, `plan`,
//! `obstacles`, `tf`.

use crate::base::{Base, Pose2};
use crate::cdr::{decode_odometry, encode_twist};
use anyhow::{Result, anyhow};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Odometry older than this is not current: the base's driver or the bridge has stopped.
pub const ODOMETRY_TIMEOUT: Duration = Duration::from_millis(500);

/// Settings of a ROS 2 base.
#[derive(Debug, Clone)]
pub struct Ros2BaseConfig {
    pub cmd_vel_key: String,
    pub odom_key: String,
    /// Command limits applied before publishing, m/s and rad/s.
    pub max_linear: f64,
    pub max_angular: f64,
    /// For the stopping distance, m/s².
    pub max_linear_accel: f64,
    pub radius_m: f64,
    /// Republish each result as ROS 2 messages under the namespace of `cmd_vel_key`.
    pub publish_results: bool,
}

impl Default for Ros2BaseConfig {
    fn default() -> Self {
        // A Nomad Scout.
        Self {
            cmd_vel_key: "cmd_vel".into(),
            odom_key: "odom".into(),
            max_linear: 0.4,
            max_angular: 1.2,
            max_linear_accel: 0.8,
            radius_m: 0.205,
            publish_results: false,
        }
    }
}

#[derive(Debug, Default)]
struct OdomState {
    pose: Pose2,
    speeds: (f64, f64),
    arrived: Option<Instant>,
    errors: u64,
}

/// A ROS 2 base behind zenoh-bridge-ros2dds (or any Zenoh peer speaking the same CDR).
pub struct Ros2Base {
    config: Ros2BaseConfig,
    /// Kept open for as long as the base lives (the last handle closes the session).
    _session: zenoh::Session,
    publisher: zenoh::pubsub::Publisher<'static>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
    state: Arc<Mutex<OdomState>>,
    outputs: Option<Outputs>,
}

/// The publishers of the ROS 2 outputs.
struct Outputs {
    map: zenoh::pubsub::Publisher<'static>,
    plan: zenoh::pubsub::Publisher<'static>,
    obstacles: zenoh::pubsub::Publisher<'static>,
    tf: zenoh::pubsub::Publisher<'static>,
}

/// The key of output `topic` beside `cmd_vel_key` (its namespace: `robot1/cmd_vel` →
/// `robot1/map`).
pub fn output_key(cmd_vel_key: &str, topic: &str) -> String {
    match cmd_vel_key.rsplit_once('/') {
        Some((namespace, _)) => format!("{namespace}/{topic}"),
        None => topic.to_owned(),
    }
}

impl std::fmt::Debug for Ros2Base {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ros2Base")
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

fn lock(m: &Mutex<OdomState>) -> std::sync::MutexGuard<'_, OdomState> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl Ros2Base {
    /// Declares the `cmd_vel` publisher and the `odom` subscriber on `session`.
    pub async fn connect(session: zenoh::Session, config: Ros2BaseConfig) -> Result<Self> {
        let publisher = session
            .declare_publisher(config.cmd_vel_key.clone())
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .await
            .map_err(|e| anyhow!("cannot publish on {:?}: {e}", config.cmd_vel_key))?;
        let state = Arc::new(Mutex::new(OdomState::default()));
        let sink = state.clone();
        let subscriber = session
            .declare_subscriber(config.odom_key.clone())
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes();
                let mut st = lock(&sink);
                match decode_odometry(&bytes) {
                    Ok(o) => {
                        st.pose = Pose2 {
                            x: o.x,
                            y: o.y,
                            theta: o.theta,
                        };
                        st.speeds = (o.linear_x, o.angular_z);
                        st.arrived = Some(Instant::now());
                    }
                    Err(_) => st.errors += 1,
                }
            })
            .await
            .map_err(|e| anyhow!("cannot subscribe to {:?}: {e}", config.odom_key))?;
        let outputs = if config.publish_results {
            let publisher = |topic: &str| {
                let key = output_key(&config.cmd_vel_key, topic);
                let session = session.clone();
                async move {
                    session
                        .declare_publisher(key.clone())
                        // A result not sent now is replaced by the next one.
                        .congestion_control(zenoh::qos::CongestionControl::Drop)
                        .await
                        .map_err(|e| anyhow!("cannot publish on {key:?}: {e}"))
                }
            };
            Some(Outputs {
                map: publisher("map").await?,
                plan: publisher("plan").await?,
                obstacles: publisher("obstacles").await?,
                tf: publisher("tf").await?,
            })
        } else {
            None
        };
        Ok(Self {
            config,
            _session: session,
            publisher,
            _subscriber: subscriber,
            state,
            outputs,
        })
    }

    /// Odometry messages that could not be decoded.
    pub fn odometry_errors(&self) -> u64 {
        lock(&self.state).errors
    }

    fn publish(&self, linear: f64, angular: f64) {
        // A lost command is replaced by the next control period's; the base's own
        // watchdog stops it if they all go missing.
        let _ = self.publisher.put(encode_twist(linear, angular)).wait();
    }
}

impl Base for Ros2Base {
    fn command(&mut self, linear: f64, angular: f64) {
        let c = &self.config;
        let clean = |v: f64| if v.is_finite() { v } else { 0.0 };
        self.publish(
            clean(linear).clamp(-c.max_linear, c.max_linear),
            clean(angular).clamp(-c.max_angular, c.max_angular),
        );
    }

    fn odometry(&self) -> Pose2 {
        lock(&self.state).pose
    }

    fn speeds(&self) -> (f64, f64) {
        lock(&self.state).speeds
    }

    fn stop(&mut self) {
        self.publish(0.0, 0.0);
    }

    fn max_linear_accel(&self) -> f64 {
        self.config.max_linear_accel
    }

    fn radius_m(&self) -> f64 {
        self.config.radius_m
    }

    fn odometry_fresh(&self) -> bool {
        lock(&self.state)
            .arrived
            .is_some_and(|t| t.elapsed() < ODOMETRY_TIMEOUT)
    }

    fn result_received(&mut self, answer: &stereonav_proto::FrameAnswer, pose: Pose2) {
        let Some(out) = &self.outputs else {
            return;
        };
        let m = crate::ros2_out::messages(answer, pose);
        // A lost message is replaced by the next result's.
        if let Some(map) = m.map {
            let _ = out.map.put(map).wait();
        }
        if let Some(plan) = m.plan {
            let _ = out.plan.put(plan).wait();
        }
        let _ = out.obstacles.put(m.obstacles).wait();
        let _ = out.tf.put(m.tf).wait();
    }
}

impl Drop for Ros2Base {
    fn drop(&mut self) {
        self.publish(0.0, 0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use stereonav_common::zenoh_link::ZenohEndpoints;

    fn free_port() -> std::io::Result<u16> {
        Ok(std::net::TcpListener::bind("127.0.0.1:0")?
            .local_addr()?
            .port())
    }

    /// The robot's side: a peer listening on a free loopback endpoint, and the endpoint.
    async fn robot_peer() -> Result<(zenoh::Session, String)> {
        let endpoint = format!("tcp/127.0.0.1:{}", free_port()?);
        let robot = ZenohEndpoints {
            mode: "peer".into(),
            listen: vec![endpoint.clone()],
            ..Default::default()
        }
        .open()
        .await?;
        Ok((robot, endpoint))
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn reads_odom_and_publishes_cmd_vel() -> Result<()> {
        let (robot, endpoint) = robot_peer().await?;
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let _cmd = robot
            .declare_subscriber("cmd_vel")
            .callback(move |s| {
                let _ = tx.send(s.payload().to_bytes().to_vec());
            })
            .await
            .map_err(|e| anyhow!("{e}"))?;
        let session = ZenohEndpoints::client_of(&endpoint).open().await?;
        let mut base = Ros2Base::connect(session, Ros2BaseConfig::default()).await?;
        assert!(!base.odometry_fresh(), "no odometry yet");
        let odom = crate::cdr::encode_odometry(1.0, 0.5, -0.25, 0.3, 0.2, 0.1);
        let deadline = Instant::now() + Duration::from_secs(5);
        while !base.odometry_fresh() {
            anyhow::ensure!(Instant::now() < deadline, "no odometry arrived");
            robot
                .put("odom", odom.clone())
                .await
                .map_err(|e| anyhow!("{e}"))?;
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let p = base.odometry();
        assert!((p.x - 0.5).abs() < 1e-12 && (p.y + 0.25).abs() < 1e-12);
        assert!((p.theta - 0.3).abs() < 1e-9);
        assert_eq!(base.speeds(), (0.2, 0.1));
        // Commands are clamped to the limits and arrive as CDR Twists.
        base.command(2.0, -0.5);
        let bytes = tokio::time::timeout(Duration::from_secs(5), rx.recv())
            .await?
            .ok_or_else(|| anyhow!("no cmd_vel"))?;
        assert_eq!(bytes, encode_twist(0.4, -0.5));
        base.stop();
        let bytes = tokio::time::timeout(Duration::from_secs(5), rx.recv())
            .await?
            .ok_or_else(|| anyhow!("no stop"))?;
        assert_eq!(bytes, encode_twist(0.0, 0.0));
        Ok(())
    }

    #[test]
    fn outputs_sit_beside_cmd_vel() {
        assert_eq!(output_key("cmd_vel", "map"), "map");
        assert_eq!(output_key("robot1/cmd_vel", "tf"), "robot1/tf");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn results_are_republished_as_ros2_messages() -> Result<()> {
        let (robot, endpoint) = robot_peer().await?;
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let _all = robot
            .declare_subscriber("robot1/*")
            .callback(move |s| {
                let _ = tx.send((
                    s.key_expr().as_str().to_owned(),
                    s.payload().to_bytes().to_vec(),
                ));
            })
            .await
            .map_err(|e| anyhow!("{e}"))?;
        let session = ZenohEndpoints::client_of(&endpoint).open().await?;
        let config = Ros2BaseConfig {
            cmd_vel_key: "robot1/cmd_vel".into(),
            odom_key: "robot1/odom".into(),
            publish_results: true,
            ..Default::default()
        };
        let mut base = Ros2Base::connect(session, config).await?;
        let mut grid = stereonav_pipeline::map::OccupancyGrid::filled(
            0.05,
            [0.0, -1.0],
            4,
            3,
            stereonav_pipeline::map::FREE,
        )?;
        grid.data[5] = 100;
        let answer = stereonav_proto::FrameAnswer {
            robot_id: "robot1".into(),
            sequence: 3,
            capture_time_ns: 12_500_000_000,
            dropped_frames: 0,
            replica_id: String::new(),
            report: stereonav_pipeline::pipeline::FrameReport {
                calibration: stereonav_pipeline::pipeline::CalibrationReport {
                    pitch_deg: Some(20.0),
                    height_m: Some(0.45),
                    roll_deg: Some(0.0),
                    ..Default::default()
                },
                map: Some(grid),
                path: Some(stereonav_pipeline::plan::Plan {
                    status: stereonav_pipeline::plan::PlanStatus::Found,
                    waypoints_m: vec![[0.0, 0.0], [1.0, 0.0]],
                    length_m: 1.0,
                    lee_length_cells: Some(20),
                    iterations: 1,
                    trusted: true,
                    timing_ms: stereonav_pipeline::plan::PlanTiming::default(),
                }),
                clusters: Vec::new(),
                warnings: Vec::new(),
                floor_residual_fraction: 0.0,
                timing_ms: stereonav_pipeline::pipeline::StageTiming::default(),
            },
        };
        let pose = Pose2 {
            x: 1.0,
            y: 2.0,
            theta: 0.5,
        };
        let expected = crate::ros2_out::messages(&answer, pose);
        let mut seen = std::collections::BTreeMap::new();
        let deadline = Instant::now() + Duration::from_secs(10);
        // The subscriber may not be matched at once: publish until all four came.
        while seen.len() < 4 {
            anyhow::ensure!(Instant::now() < deadline, "only {:?} arrived", seen.keys());
            base.result_received(&answer, pose);
            while let Ok(Some((key, bytes))) =
                tokio::time::timeout(Duration::from_millis(200), rx.recv()).await
            {
                seen.insert(key, bytes);
            }
        }
        assert_eq!(seen.get("robot1/map"), expected.map.as_ref());
        assert_eq!(seen.get("robot1/plan"), expected.plan.as_ref());
        assert_eq!(seen.get("robot1/obstacles"), Some(&expected.obstacles));
        assert_eq!(seen.get("robot1/tf"), Some(&expected.tf));
        Ok(())
    }
}
