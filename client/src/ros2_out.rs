//! The service's results as ROS 2 messages (issue 18, point 4), in CDR as
//! zenoh-bridge-ros2dds carries them, so rviz shows them with no glue:
//! `nav_msgs/msg/OccupancyGrid` on `map`, `nav_msgs/msg/Path` on `plan`,
//! `visualization_msgs/msg/MarkerArray` on `obstacles` (clusters as cubes, drops in a
//! colour of their own) and `tf2_msgs/msg/TFMessage` on `tf` (odom → base_link from the
//! frame's odometry, base_link → camera_link from the mount the service used).
//!
//! Everything is placed in the `odom` frame with the odometry pose the frame was captured
//! at (the service's map and path are in the ground frame of that pose: x forward, y left,
//! REP 103), stamped with the frame's capture time. The field layouts are those of ROS 2
//! Humble and Jazzy (the same for these types); `tests` holds bytes written by rosbags.

use crate::base::Pose2;
use stereonav_pipeline::geometry::quaternion_xyzw as quaternion;
use stereonav_pipeline::map::OccupancyGrid;
use stereonav_pipeline::pipeline::ClusterReport;
use stereonav_pipeline::segment::ClusterKind;
use stereonav_proto::FrameAnswer;

/// The frames the messages name.
pub const ODOM_FRAME: &str = "odom";
pub const BASE_FRAME: &str = "base_link";
pub const CAMERA_FRAME: &str = "camera_link";

/// Marker types and actions of `visualization_msgs/Marker`.
const MARKER_CUBE: i32 = 1;
const MARKER_ADD: i32 = 0;
const MARKER_DELETE_ALL: i32 = 3;
/// A cube is never thinner than this, metres (a flat cluster stays visible).
const MIN_MARKER_SIZE_M: f64 = 0.01;
/// Colours (RGBA) of obstacles and of drops (stairs, holes).
const OBSTACLE_RGBA: [f32; 4] = [0.9, 0.2, 0.2, 0.8];
const DROP_RGBA: [f32; 4] = [0.2, 0.4, 1.0, 0.8];

/// A ROS time, from nanoseconds since the epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stamp {
    pub sec: i32,
    pub nanosec: u32,
}

impl Stamp {
    pub fn from_ns(ns: i64) -> Self {
        Self {
            sec: ns.div_euclid(1_000_000_000) as i32,
            nanosec: ns.rem_euclid(1_000_000_000) as u32,
        }
    }
}

/// Writes XCDR1 little-endian, aligning each primitive to its size counted from the end
/// of the 4-byte encapsulation header.
struct Writer {
    buf: Vec<u8>,
}

impl Writer {
    fn new() -> Self {
        Self {
            buf: vec![0x00, 0x01, 0x00, 0x00],
        }
    }

    fn align(&mut self, n: usize) {
        while !(self.buf.len() - 4).is_multiple_of(n) {
            self.buf.push(0);
        }
    }

    fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    fn f32(&mut self, v: f32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// A length-prefixed sequence's length.
    fn len(&mut self, n: usize) {
        self.u32(n as u32);
    }

    /// A string: its length with the terminating NUL, the bytes, the NUL.
    fn string(&mut self, s: &str) {
        self.len(s.len() + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    fn time(&mut self, t: Stamp) {
        self.i32(t.sec);
        self.u32(t.nanosec);
    }

    fn header(&mut self, t: Stamp, frame: &str) {
        self.time(t);
        self.string(frame);
    }

    /// `geometry_msgs/Pose`: a position and a rotation by `yaw` about z.
    fn pose(&mut self, position: [f64; 3], quaternion: [f64; 4]) {
        for v in position.into_iter().chain(quaternion) {
            self.f64(v);
        }
    }
}

/// `nav_msgs/OccupancyGrid` of `grid` (ground frame at `pose`) in the odom frame.
pub fn encode_occupancy_grid(grid: &OccupancyGrid, pose: Pose2, stamp: Stamp) -> Vec<u8> {
    let mut w = Writer::new();
    w.header(stamp, ODOM_FRAME);
    w.time(stamp); // map_load_time
    w.f32(grid.resolution_m as f32);
    w.u32(grid.width);
    w.u32(grid.height);
    let [x, y] = pose.apply(grid.origin_m);
    w.pose([x, y, 0.0], quaternion(0.0, 0.0, pose.theta));
    w.len(grid.data.len());
    w.buf.extend(grid.data.iter().map(|&v| v as u8));
    w.buf
}

/// `nav_msgs/Path` of waypoints (ground frame at `pose`) in the odom frame, each pose
/// facing the next waypoint.
pub fn encode_path(waypoints_m: &[[f64; 2]], pose: Pose2, stamp: Stamp) -> Vec<u8> {
    let mut w = Writer::new();
    w.header(stamp, ODOM_FRAME);
    w.len(waypoints_m.len());
    let world: Vec<[f64; 2]> = waypoints_m.iter().map(|&p| pose.apply(p)).collect();
    for (i, p) in world.iter().enumerate() {
        let heading = match (world.get(i + 1), i.checked_sub(1).map(|j| world[j])) {
            (Some(n), _) => (n[1] - p[1]).atan2(n[0] - p[0]),
            (None, Some(prev)) => (p[1] - prev[1]).atan2(p[0] - prev[0]),
            (None, None) => pose.theta,
        };
        w.header(stamp, ODOM_FRAME);
        w.pose([p[0], p[1], 0.0], quaternion(0.0, 0.0, heading));
    }
    w.buf
}

/// One `visualization_msgs/Marker`: a cube (or, with `action` DELETEALL, nothing).
struct Cube<'a> {
    ns: &'a str,
    id: i32,
    action: i32,
    center: [f64; 3],
    yaw: f64,
    size: [f64; 3],
    rgba: [f32; 4],
}

fn write_marker(w: &mut Writer, m: &Cube<'_>, stamp: Stamp) {
    w.header(stamp, ODOM_FRAME);
    w.string(m.ns);
    w.i32(m.id);
    w.i32(MARKER_CUBE);
    w.i32(m.action);
    w.pose(m.center, quaternion(0.0, 0.0, m.yaw));
    for s in m.size {
        w.f64(s);
    }
    for c in m.rgba {
        w.f32(c);
    }
    w.time(Stamp { sec: 0, nanosec: 0 }); // lifetime: until replaced
    w.u8(0); // frame_locked
    w.len(0); // points
    w.len(0); // colors
    w.string(""); // texture_resource
    w.header(Stamp { sec: 0, nanosec: 0 }, ""); // texture: sensor_msgs/CompressedImage
    w.string("");
    w.len(0);
    w.len(0); // uv_coordinates
    w.string(""); // text
    w.string(""); // mesh_resource
    w.string(""); // mesh_file: filename, data
    w.len(0);
    w.u8(0); // mesh_use_embedded_materials
}

/// `visualization_msgs/MarkerArray`: a DELETEALL first (the last frame's cubes go), then a
/// cube per cluster (ground frame at `pose`), obstacles in `obstacles`, drops in `drops`.
pub fn encode_obstacles(clusters: &[ClusterReport], pose: Pose2, stamp: Stamp) -> Vec<u8> {
    let mut w = Writer::new();
    w.len(clusters.len() + 1);
    write_marker(
        &mut w,
        &Cube {
            ns: "obstacles",
            id: 0,
            action: MARKER_DELETE_ALL,
            center: [0.0; 3],
            yaw: 0.0,
            size: [MIN_MARKER_SIZE_M; 3],
            rgba: [0.0; 4],
        },
        stamp,
    );
    for k in clusters {
        let mid = |i: usize| (k.min_m[i] + k.max_m[i]) / 2.0;
        let [x, y] = pose.apply([mid(0), mid(1)]);
        let size = |i: usize| (k.max_m[i] - k.min_m[i]).abs().max(MIN_MARKER_SIZE_M);
        let drop = k.kind == ClusterKind::Negative;
        write_marker(
            &mut w,
            &Cube {
                ns: if drop { "drops" } else { "obstacles" },
                id: k.id as i32,
                action: MARKER_ADD,
                center: [x, y, mid(2)],
                yaw: pose.theta,
                size: [size(0), size(1), size(2)],
                rgba: if drop { DROP_RGBA } else { OBSTACLE_RGBA },
            },
            stamp,
        );
    }
    w.buf
}

/// The camera's mount as the service used it: pitch (down, radians), height (m), roll.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MountTf {
    pub pitch: f64,
    pub height_m: f64,
    pub roll: f64,
}

/// `tf2_msgs/TFMessage`: odom → base_link at `pose`, and base_link → camera_link at the
/// mount (above the base's origin, pitched down by `pitch`: a positive rotation about y).
pub fn encode_tf(pose: Pose2, mount: Option<MountTf>, stamp: Stamp) -> Vec<u8> {
    let mut w = Writer::new();
    w.len(1 + usize::from(mount.is_some()));
    w.header(stamp, ODOM_FRAME);
    w.string(BASE_FRAME);
    w.pose([pose.x, pose.y, 0.0], quaternion(0.0, 0.0, pose.theta));
    if let Some(m) = mount {
        w.header(stamp, BASE_FRAME);
        w.string(CAMERA_FRAME);
        w.pose([0.0, 0.0, m.height_m], quaternion(m.roll, m.pitch, 0.0));
    }
    w.buf
}

/// The four messages of one result, encoded.
#[derive(Debug, Clone, PartialEq)]
pub struct Ros2Messages {
    pub map: Option<Vec<u8>>,
    pub plan: Option<Vec<u8>>,
    pub obstacles: Vec<u8>,
    pub tf: Vec<u8>,
}

/// The messages of `answer`, whose frame was captured at odometry `pose`.
pub fn messages(answer: &FrameAnswer, pose: Pose2) -> Ros2Messages {
    let stamp = Stamp::from_ns(answer.capture_time_ns);
    let report = &answer.report;
    let c = &report.calibration;
    let mount = match (c.pitch_deg, c.height_m, c.roll_deg) {
        (Some(p), Some(h), Some(r)) => Some(MountTf {
            pitch: p.to_radians(),
            height_m: h,
            roll: r.to_radians(),
        }),
        _ => None,
    };
    Ros2Messages {
        map: report
            .map
            .as_ref()
            .map(|g| encode_occupancy_grid(g, pose, stamp)),
        plan: report
            .path
            .as_ref()
            .map(|p| encode_path(&p.waypoints_m, pose, stamp)),
        obstacles: encode_obstacles(&report.clusters, pose, stamp),
        tf: encode_tf(pose, mount, stamp),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use stereonav_pipeline::map::FREE;

    type TestResult = Result<(), Box<dyn std::error::Error>>;

    const POSE: Pose2 = Pose2 {
        x: 1.0,
        y: 2.0,
        theta: 0.5,
    };
    const STAMP_NS: i64 = 12_500_000_000;

    /// What rosbags (ROS 2 Humble type store) writes for the same messages
    /// (`scripts/ros2_reference.py`).
    fn reference(name: &str) -> Result<Vec<u8>, Box<dyn std::error::Error>> {
        let all: serde_json::Value =
            serde_json::from_str(include_str!("../tests/data/ros2-reference.json"))?;
        let hex = all[name]["cdr_hex"].as_str().ok_or("no such message")?;
        (0..hex.len())
            .step_by(2)
            .map(|i| Ok(u8::from_str_radix(&hex[i..i + 2], 16)?))
            .collect()
    }

    fn cluster(id: u32, kind: ClusterKind, min_m: [f64; 3], max_m: [f64; 3]) -> ClusterReport {
        ClusterReport {
            id,
            kind,
            centroid_m: [0.0; 3],
            min_m,
            max_m,
            nearest_m: 0.0,
            pixels: 1,
            bbox_px: [0; 4],
            disparity_range: [0.0; 2],
            unsafe_min_m: None,
            unsafe_max_m: None,
        }
    }

    #[test]
    fn the_grid_is_what_rosbags_writes() -> TestResult {
        let mut grid = OccupancyGrid::filled(0.05, [0.0, -1.0], 4, 3, FREE)?;
        grid.data = vec![-1, 0, 100, 50, 0, 0, -1, 100, 7, 0, 0, 1];
        let stamp = Stamp::from_ns(STAMP_NS);
        assert_eq!(
            stamp,
            Stamp {
                sec: 12,
                nanosec: 500_000_000
            }
        );
        assert_eq!(encode_occupancy_grid(&grid, POSE, stamp), reference("map")?);
        Ok(())
    }

    #[test]
    fn the_path_is_what_rosbags_writes() -> TestResult {
        let waypoints = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]];
        let stamp = Stamp::from_ns(STAMP_NS);
        assert_eq!(encode_path(&waypoints, POSE, stamp), reference("plan")?);
        Ok(())
    }

    #[test]
    fn the_obstacles_are_what_rosbags_writes() -> TestResult {
        let clusters = [
            cluster(3, ClusterKind::Positive, [1.0, -0.2, 0.0], [1.4, 0.2, 0.3]),
            cluster(4, ClusterKind::Negative, [2.0, -0.5, -0.2], [2.5, 0.5, 0.0]),
        ];
        let stamp = Stamp::from_ns(STAMP_NS);
        assert_eq!(
            encode_obstacles(&clusters, POSE, stamp),
            reference("obstacles")?
        );
        Ok(())
    }

    #[test]
    fn the_transforms_are_what_rosbags_writes() -> TestResult {
        let mount = MountTf {
            pitch: 20f64.to_radians(),
            height_m: 0.45,
            roll: (-3f64).to_radians(),
        };
        let stamp = Stamp::from_ns(STAMP_NS);
        assert_eq!(encode_tf(POSE, Some(mount), stamp), reference("tf")?);
        // Without a mount, odom → base_link alone: a shorter message.
        assert!(encode_tf(POSE, None, stamp).len() < reference("tf")?.len());
        Ok(())
    }

    #[test]
    fn the_quaternion_turns_as_ros_does() {
        // 90° about z turns x onto y: q = (0, 0, sin 45°, cos 45°).
        let q = quaternion(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let h = std::f64::consts::FRAC_1_SQRT_2;
        for (a, b) in q.iter().zip([0.0, 0.0, h, h]) {
            assert!((a - b).abs() < 1e-12, "{q:?}");
        }
        // Pitch down 20° is a positive rotation about y.
        let q = quaternion(0.0, 20f64.to_radians(), 0.0);
        assert!(
            q[1] > 0.17 && q[1] < 0.18 && q[0] == 0.0 && q[2] == 0.0,
            "{q:?}"
        );
        assert_eq!(
            Stamp::from_ns(-1),
            Stamp {
                sec: -1,
                nanosec: 999_999_999
            }
        );
    }
}
