//! The web console (issue 18, 1): `GET /` on the REST port serves one page, built into the
//! binary (`console/console.html` and `console.js`: no CDN, no build step), that lists the fleet's robots with their
//! health, rate, drops and errors and shows each one live: the picture of `stereonav
//! process --picture` ([`crate::picture::demo_picture`]: the left image with the clusters
//! outlined and their distances, the disparity, the floor suppressed, the map with the
//! path, the goal and the robot), the frame's warnings, and the calibration's history as a
//! plot.
//!
//! The page reads `/v1/console/events` (server-sent events: `robots`, the list as
//! `/v1/robots` gives it, every [`ROBOTS_INTERVAL`]; `view`, a robot's new picture, with
//! its sequence, warnings and path status) and fetches `/v1/robots/{id}/view.png` and the
//! calibration. Every one of these asks for the operator role when auth is on (the page
//! sends the token it is given as a bearer token); the page itself holds no data.
//!
//! A picture costs the worker its drawing (the frame's buffers are only borrowed while it
//! runs) and the PNG after the frame's answer, and only while a console watches, at most
//! every [`MIN_VIEW_INTERVAL`] per robot.

use crate::lock;
use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use stereonav_pipeline::image::{PngPixels, PngSpeed, encode_png_with};
use stereonav_pipeline::pipeline::FrameReport;

/// The page, served at `GET /`.
pub const PAGE: &str = include_str!("console/console.html");
/// Its script, served at `GET /console.js`.
pub const SCRIPT: &str = include_str!("console/console.js");

/// Least time between two pictures of one robot: at most 2.9 Hz, and at least the 2 Hz
/// the console promises for a robot streaming at 2 Hz or more (every second frame of a 5
/// Hz robot, every fourth of a 10 Hz one). 400 ms let a 5 Hz robot's frames, 200 ms apart
/// give or take, be drawn every third frame as often as every second: 1.9–2.0 Hz.
pub const MIN_VIEW_INTERVAL: Duration = Duration::from_millis(350);

/// The width the console's image panels keep to (at least, up to twice), pixels: a
/// 640×480 frame is drawn at every second pixel, a quarter of the pixels to draw and encode,
/// enough for a live view on a screen beside others.
pub const PANEL_WIDTH_PX: u32 = 320;

/// The panels of the console's pictures: what a live view needs.
pub const PANELS: crate::picture::Panels = crate::picture::Panels::Live;

/// Every how many pixels a `width`-pixel frame's images are taken for its picture.
pub fn picture_step(width: u32) -> u32 {
    (width / PANEL_WIDTH_PX).max(1)
}

/// How long a picture asked for by another replica keeps this one drawing: a few of the
/// page's requests, so that a closed page stops the drawing soon.
pub const RELAY_WATCH: Duration = Duration::from_secs(3);

/// A relayed picture's bytes: its frame's sequence (8 bytes, big-endian), then the PNG.
pub fn relay_bytes(view: &RobotView) -> Vec<u8> {
    let mut out = Vec::with_capacity(8 + view.png.len());
    out.extend_from_slice(&view.sequence.to_be_bytes());
    out.extend_from_slice(&view.png);
    out
}

/// The sequence and PNG of [`relay_bytes`]; `None` when too short or not a PNG.
pub fn from_relay_bytes(bytes: &[u8]) -> Option<(u64, Vec<u8>)> {
    let (sequence, png) = bytes.split_first_chunk::<8>()?;
    png.starts_with(b"\x89PNG")
        .then(|| (u64::from_be_bytes(*sequence), png.to_vec()))
}

/// How often the robot list goes out on the event stream.
pub const ROBOTS_INTERVAL: Duration = Duration::from_secs(1);

/// Notices of new pictures a slow page may fall behind by before it skips to the latest
/// (it fetches only the newest picture anyway).
const NOTICES_KEPT: usize = 16;

/// A robot's newest picture and what the page shows beside it.
#[derive(Debug, Clone)]
pub struct RobotView {
    pub sequence: u64,
    pub png: Arc<Vec<u8>>,
    /// The frame's `view` event, JSON.
    pub notice: serde_json::Value,
}

/// A frame's picture parts copied on the worker, to be drawn, encoded and published after
/// the frame's answer.
#[derive(Debug)]
pub struct PendingPicture {
    pub copy: crate::picture::FrameCopy,
    /// The colour scale's top, pixels.
    pub max_disparity: u32,
    pub goal: Option<[f64; 2]>,
    pub sequence: u64,
    pub notice: serde_json::Value,
}

/// The consoles' shared state: who watches, each robot's newest picture, and the notices
/// of new ones.
#[derive(Debug)]
pub struct Console {
    watchers: AtomicUsize,
    /// Until when another replica's console watches (it asked for a picture of a robot
    /// this replica owns).
    relayed_until: Mutex<Option<Instant>>,
    views: Mutex<HashMap<String, RobotView>>,
    last_drawn: Mutex<HashMap<String, Instant>>,
    notices: tokio::sync::broadcast::Sender<serde_json::Value>,
    /// Set when the service stops: the event streams end (an open stream would hold the
    /// REST server's graceful shutdown up).
    stopped: tokio::sync::watch::Sender<bool>,
}

impl Default for Console {
    fn default() -> Self {
        Self {
            watchers: AtomicUsize::new(0),
            relayed_until: Mutex::default(),
            views: Mutex::default(),
            last_drawn: Mutex::default(),
            notices: tokio::sync::broadcast::channel(NOTICES_KEPT).0,
            stopped: tokio::sync::watch::channel(false).0,
        }
    }
}

/// Counts a console as watching while it lives.
#[derive(Debug)]
pub struct Watching(Arc<Console>);

impl Drop for Watching {
    fn drop(&mut self) {
        self.0.watchers.fetch_sub(1, Ordering::SeqCst);
    }
}

impl Console {
    /// A console watching from now until the guard drops, with the notices of new
    /// pictures from now on.
    pub fn watch(
        self: &Arc<Self>,
    ) -> (
        Watching,
        tokio::sync::broadcast::Receiver<serde_json::Value>,
    ) {
        self.watchers.fetch_add(1, Ordering::SeqCst);
        (Watching(self.clone()), self.notices.subscribe())
    }

    /// Ends every console's event stream (the service is stopping).
    pub fn stop(&self) {
        self.stopped.send_replace(true);
    }

    /// Resolves once the service stops.
    pub async fn stopped(&self) {
        let mut rx = self.stopped.subscribe();
        let _ = rx.wait_for(|s| *s).await;
    }

    /// Whether a console watches, here or (see [`Self::relay`]) on another replica.
    pub fn watched(&self) -> bool {
        self.watchers.load(Ordering::SeqCst) > 0
            || lock(&self.relayed_until).is_some_and(|t| Instant::now() < t)
    }

    /// `robot`'s newest picture for another replica's console, which watches from now on
    /// for [`RELAY_WATCH`] (its page asks again every 0.4 s while it is open).
    pub fn relay(&self, robot: &str) -> Option<RobotView> {
        *lock(&self.relayed_until) = Some(Instant::now() + RELAY_WATCH);
        self.view(robot)
    }

    /// Whether `robot`'s picture is due (a console watches and the last was drawn at least
    /// [`MIN_VIEW_INTERVAL`] ago); a `true` claims the turn.
    pub fn due(&self, robot: &str) -> bool {
        if !self.watched() {
            return false;
        }
        let mut last = lock(&self.last_drawn);
        let now = Instant::now();
        match last.get(robot) {
            Some(t) if now.duration_since(*t) < MIN_VIEW_INTERVAL => false,
            _ => {
                last.insert(robot.to_owned(), now);
                true
            }
        }
    }

    /// Draws, encodes and keeps `robot`'s new picture, and tells the consoles.
    pub fn publish(&self, robot: &str, picture: PendingPicture) {
        let drawn = crate::picture::picture(
            &picture.copy.left,
            &picture.copy.parts(),
            picture.max_disparity,
            picture.goal,
            PANELS,
        );
        let canvas = match drawn {
            Ok(canvas) => canvas,
            Err(e) => {
                tracing::warn!(robot, error = %e, "console picture not drawn");
                return;
            }
        };
        let rgb = canvas.to_rgb();
        let png = encode_png_with(
            canvas.width(),
            canvas.height(),
            PngPixels::Rgb8(&rgb),
            PngSpeed::Fast,
        );
        match png {
            Ok(png) => self.keep(robot, picture.sequence, png, picture.notice),
            Err(e) => tracing::warn!(robot, error = %e, "console picture not encoded"),
        }
    }

    /// Keeps `robot`'s new picture (PNG bytes) and tells the consoles.
    fn keep(&self, robot: &str, sequence: u64, png: Vec<u8>, notice: serde_json::Value) {
        let view = RobotView {
            sequence,
            png: Arc::new(png),
            notice: notice.clone(),
        };
        lock(&self.views).insert(robot.to_owned(), view);
        // No console listening is no error: the picture waits for the next one.
        let _ = self.notices.send(notice);
    }

    /// `robot`'s newest picture.
    pub fn view(&self, robot: &str) -> Option<RobotView> {
        lock(&self.views).get(robot).cloned()
    }

    /// The `view` notices of every robot's newest picture, for a console that just came.
    pub fn latest_notices(&self) -> Vec<serde_json::Value> {
        let mut views: Vec<(String, serde_json::Value)> = lock(&self.views)
            .iter()
            .map(|(id, v)| (id.clone(), v.notice.clone()))
            .collect();
        views.sort_by(|a, b| a.0.cmp(&b.0));
        views.into_iter().map(|(_, n)| n).collect()
    }

    /// Forgets a robot whose session ended.
    pub fn forget(&self, robot: &str) {
        lock(&self.views).remove(robot);
        lock(&self.last_drawn).remove(robot);
    }
}

/// The `view` event of a robot's frame: its sequence, warnings, path status and clusters.
pub fn notice(robot: &str, sequence: u64, report: &FrameReport) -> serde_json::Value {
    serde_json::json!({
        "robot_id": robot,
        "sequence": sequence,
        "warnings": report.warnings.iter().map(|w| serde_json::json!({
            "kind": w.kind,
            "message": w.message,
        })).collect::<Vec<_>>(),
        "path_status": report.path.as_ref().map(|p| p.status),
        "clusters": report.clusters.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Nothing is drawn while no console watches; while one does, a robot's picture is
    /// due once per interval; a picture is kept and announced. (Drawing one from a real
    /// frame: `rest`'s `an_open_console_gets_each_robots_picture`.)
    /// A relayed picture reads back as it was sent; a request from another replica makes
    /// this one draw for a while.
    #[test]
    fn a_relayed_picture_reads_back() {
        let view = RobotView {
            sequence: 42,
            png: Arc::new(b"\x89PNG rest".to_vec()),
            notice: serde_json::Value::Null,
        };
        let bytes = relay_bytes(&view);
        assert_eq!(
            from_relay_bytes(&bytes),
            Some((42, b"\x89PNG rest".to_vec()))
        );
        assert_eq!(from_relay_bytes(&bytes[..7]), None);
        assert_eq!(from_relay_bytes(b"00000000GIF89a"), None);
        let console = Console::default();
        assert!(!console.watched());
        assert!(console.relay("r1").is_none());
        assert!(console.watched());
        assert!(console.due("r1"));
    }

    #[test]
    fn pictures_keep_to_about_320_px_a_panel() {
        assert_eq!(
            [160, 320, 639, 640, 1280].map(picture_step),
            [1, 1, 1, 2, 4]
        );
    }

    #[test]
    fn pictures_are_due_only_while_watched() -> Result<(), Box<dyn std::error::Error>> {
        let console = Arc::new(Console::default());
        assert!(!console.due("r1"));
        let (guard, mut notices) = console.watch();
        assert!(console.due("r1"));
        assert!(!console.due("r1"), "twice within the interval");
        assert!(console.due("r2"), "another robot has its own interval");
        let notice = serde_json::json!({ "robot_id": "r1", "sequence": 7 });
        console.keep("r1", 7, b"\x89PNG".to_vec(), notice);
        let view = console.view("r1").ok_or("no view")?;
        assert_eq!(view.sequence, 7);
        assert_eq!(notices.try_recv()?["sequence"], 7);
        assert_eq!(console.latest_notices().len(), 1);
        drop(guard);
        assert!(!console.watched());
        console.forget("r1");
        assert!(console.view("r1").is_none());
        Ok(())
    }
}
