//! `serve --foxglove ADDR`: every robot live in Foxglove, over Foxglove's WebSocket
//! protocol (the `foxglove` crate's server, subprotocol `foxglove.sdk.v1`).
//!
//! Per robot, from its first frame on: `/<robot>/left` (the left image, `foxglove.RawImage`
//! mono8), `/<robot>/disparity` (the disparity coloured as in the pictures,
//! `foxglove.RawImage` rgb8), `/<robot>/map` (`foxglove.Grid`), `/<robot>/scene` (clusters
//! as cubes, the path as a line: `foxglove.SceneUpdate`) and `/<robot>/log` (calibration and
//! warnings, `foxglove.Log`); and `/tf` (`foxglove.FrameTransform`) for every robot. Frames
//! and placement are [`crate::foxglove_view`]'s, as in a recording.
//!
//! It costs nothing while no viewer subscribes: a worker builds a robot's view only when
//! one of its channels has a subscriber, and then at most every [`MIN_VIEW_INTERVAL`]; it
//! copies what the view needs and sends it after the frame's answer, so a viewer does not
//! delay the robot's results.
//! Foxglove's protocol has no authentication: the server listens on loopback unless
//! `--allow-unauthenticated` (see [`crate::serve`]).

use crate::foxglove_view::{TurnView, frame_id, stamp, turn_view};
use crate::lock;
use foxglove::messages::{FrameTransform, Grid, Log, RawImage, SceneUpdate, Timestamp};
use foxglove::{Channel, Context};
use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use stereonav_pipeline::image::GrayImage;
use stereonav_pipeline::pipeline::FrameReport;
use stereonav_pipeline::stereo::DisparityImage;
use stereonav_proto::{FrameRequest, pb};

/// A robot's view is sent at most this often: 5 Hz is live enough to watch a robot drive
/// and keeps a viewer from costing a worker more than a few per cent at 10 Hz frames.
pub const MIN_VIEW_INTERVAL: Duration = Duration::from_millis(200);

/// Why the live view cannot start.
#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    #[error("cannot start the Foxglove WebSocket server on {addr}")]
    Start {
        addr: SocketAddr,
        #[source]
        source: foxglove::FoxgloveError,
    },
}

/// What a frame's view needs of its worker's output, taken while the output is at hand
/// (copies: the pipeline's buffers are reused by the next frame) and sent after the answer.
#[derive(Debug)]
pub struct PendingView {
    pub left: GrayImage,
    pub disparity: DisparityImage,
    /// The colour scale's top, pixels.
    pub max_disparity: u32,
    pub report: FrameReport,
}

/// One robot's channels.
struct RobotChannels {
    left: Channel<RawImage>,
    disparity: Channel<RawImage>,
    map: Channel<Grid>,
    scene: Channel<SceneUpdate>,
    log: Channel<Log>,
    /// When its view was last sent.
    last_view: Mutex<Option<Instant>>,
}

impl RobotChannels {
    fn new(ctx: &Arc<Context>, robot: &str) -> Self {
        let topic = |name: &str| format!("/{robot}/{name}");
        Self {
            left: ctx.channel_builder(topic("left")).build(),
            disparity: ctx.channel_builder(topic("disparity")).build(),
            map: ctx.channel_builder(topic("map")).build(),
            scene: ctx.channel_builder(topic("scene")).build(),
            log: ctx.channel_builder(topic("log")).build(),
            last_view: Mutex::new(None),
        }
    }

    fn watched(&self) -> bool {
        self.left.has_sinks()
            || self.disparity.has_sinks()
            || self.map.has_sinks()
            || self.scene.has_sinks()
            || self.log.has_sinks()
    }
}

/// The live view: the WebSocket server and every robot's channels.
pub struct LiveView {
    ctx: Arc<Context>,
    tf: Channel<FrameTransform>,
    robots: Mutex<HashMap<String, Arc<RobotChannels>>>,
    /// Kept for the server's life (dropping it does not stop the server).
    server: Mutex<Option<foxglove::WebSocketServerHandle>>,
    addr: SocketAddr,
}

impl std::fmt::Debug for LiveView {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveView")
            .field("addr", &self.addr)
            .finish_non_exhaustive()
    }
}

impl LiveView {
    /// Starts the WebSocket server on `addr` (port 0: any free port, see [`Self::addr`]).
    pub async fn start(addr: SocketAddr) -> Result<Arc<Self>, LiveError> {
        let ctx = Context::new();
        let handle = foxglove::WebSocketServer::new()
            .name(concat!("stereonav ", env!("CARGO_PKG_VERSION")))
            .bind(addr.ip().to_string(), addr.port())
            .context(&ctx)
            .start()
            .await
            .map_err(|source| LiveError::Start { addr, source })?;
        let bound = SocketAddr::new(addr.ip(), handle.port());
        let tf = ctx.channel_builder("/tf").build();
        tracing::info!(addr = %bound, "Foxglove live view (ws://{bound})");
        Ok(Arc::new(Self {
            ctx,
            tf,
            robots: Mutex::new(HashMap::new()),
            server: Mutex::new(Some(handle)),
            addr: bound,
        }))
    }

    /// Where the server listens.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Stops the server (at shutdown).
    pub fn stop(&self) {
        if let Some(handle) = lock(&self.server).take() {
            drop(handle.stop());
        }
    }

    /// Whether `robot`'s view is due: a viewer subscribes to one of its channels and the
    /// last view went out at least [`MIN_VIEW_INTERVAL`] ago. A robot's channels are made
    /// (and advertised) at its first frame.
    pub fn due(&self, robot: &str) -> bool {
        let channels = self.channels(robot);
        if !(channels.watched() || self.tf.has_sinks()) {
            return false;
        }
        let mut last = lock(&channels.last_view);
        if last.is_some_and(|t| t.elapsed() < MIN_VIEW_INTERVAL) {
            return false;
        }
        *last = Some(Instant::now());
        true
    }

    fn channels(&self, robot: &str) -> Arc<RobotChannels> {
        lock(&self.robots)
            .entry(robot.to_owned())
            .or_insert_with(|| Arc::new(RobotChannels::new(&self.ctx, robot)))
            .clone()
    }

    /// Sends one frame's view: its left image, its disparity coloured (0 to
    /// `max_disparity` px), and the map, scene, transforms and logs of its report.
    pub fn publish(&self, frame: &FrameRequest, view: PendingView) {
        let PendingView {
            left,
            disparity,
            max_disparity,
            report,
        } = view;
        let (left, disparity, report) = (&left, &disparity, &report);
        let robot = frame.robot_id.as_str();
        let channels = self.channels(robot);
        let stamp_frame = pb::StereoFrame {
            robot_id: frame.robot_id.clone(),
            capture_time_ns: frame.capture_time_ns,
            odom_pose: frame.odom.map(stereonav_proto::encode_pose),
            ..pb::StereoFrame::default()
        };
        let result = pb::FrameResult::from(report);
        let view: TurnView = turn_view(&stamp_frame, Some(&result));
        let ts = stamp(frame.capture_time_ns);
        let camera = frame_id(robot, "camera_link");
        if channels.left.has_sinks() {
            channels.left.log(&RawImage {
                timestamp: Some(ts),
                frame_id: camera.clone(),
                width: left.width(),
                height: left.height(),
                encoding: "mono8".to_owned(),
                step: left.width(),
                data: left.to_u8().into(),
            });
        }
        if channels.disparity.has_sinks() {
            channels
                .disparity
                .log(&disparity_image(disparity, max_disparity, ts, camera));
        }
        if let Some(map) = &view.map {
            channels.map.log(map);
        }
        channels.scene.log(&view.scene);
        for t in &view.transforms {
            self.tf.log(t);
        }
        for l in &view.logs {
            channels.log.log(l);
        }
    }
}

/// The disparity in the pictures' colours (no data: grey), rgb8.
fn disparity_image(d: &DisparityImage, max: u32, ts: Timestamp, frame: String) -> RawImage {
    let dmax = f64::from(max.max(1));
    let data: Vec<u8> = d
        .values()
        .iter()
        .flat_map(|&v| crate::picture::disparity_colour(v, dmax))
        .collect();
    RawImage {
        timestamp: Some(ts),
        frame_id: frame,
        width: d.width(),
        height: d.height(),
        encoding: "rgb8".to_owned(),
        step: 3 * d.width(),
        data: data.into(),
    }
}
