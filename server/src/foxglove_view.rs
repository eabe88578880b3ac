//! A robot's turn (its frame and the service's result) as Foxglove messages, so that a
//! recording opens in Foxglove as it is (issue 18): `foxglove.RawImage` (raw mono8) or
//! `foxglove.CompressedImage` (PNG) of the left image on `/<robot>/left`, the occupancy map
//! as a `foxglove.Grid` on `/<robot>/map`, clusters as cubes and the path as a line in a
//! `foxglove.SceneUpdate` on `/<robot>/scene`, `foxglove.FrameTransform`s on `/tf`, and the
//! calibration and warnings as `foxglove.Log` on `/<robot>/log`.
//!
//! Frames are the robot's, prefixed with its id so that several robots share one view:
//! `<robot>/odom` → `<robot>/base_link` from the frame's odometry, `<robot>/base_link` →
//! `<robot>/camera_link` from the mount the service used (above the base's origin, pitched
//! down). The service's map and path are in the ground frame of the pose the frame was
//! captured at (REP 103: x forward, y left), so they are placed in `<robot>/odom` with that
//! pose; everything is stamped with the frame's capture time.

use foxglove::messages::{
    Color, CompressedImage, CubePrimitive, FrameTransform, Grid, LinePrimitive, Log,
    PackedElementField, Point3, Pose, Quaternion, RawImage, SceneEntity, SceneEntityDeletion,
    SceneUpdate, Timestamp, Vector2, Vector3, line_primitive, log, packed_element_field,
    scene_entity_deletion,
};
use stereonav_proto::pb;

/// A cube is never thinner than this, metres (a flat cluster stays visible).
const MIN_CUBE_M: f64 = 0.01;
/// Colours of obstacles, drops (stairs, holes) and the path.
const OBSTACLE: [f64; 4] = [0.9, 0.2, 0.2, 0.8];
const DROP: [f64; 4] = [0.2, 0.4, 1.0, 0.8];
const PATH: [f64; 4] = [0.0, 0.7, 0.0, 1.0];
/// The path's line width, metres.
const PATH_WIDTH_M: f64 = 0.03;

/// The left image as it came: raw grey, or a PNG file.
#[derive(Debug, Clone, PartialEq)]
pub enum LeftImage {
    Raw(RawImage),
    Png(CompressedImage),
}

/// The Foxglove messages of one turn.
#[derive(Debug, Clone, PartialEq)]
pub struct TurnView {
    pub left: Option<LeftImage>,
    pub map: Option<Grid>,
    pub scene: SceneUpdate,
    pub transforms: Vec<FrameTransform>,
    pub logs: Vec<Log>,
}

/// A frame id of `robot`'s: `<robot>/<name>`.
pub fn frame_id(robot: &str, name: &str) -> String {
    format!("{robot}/{name}")
}

/// A capture time (nanoseconds since the epoch; before it: the epoch) as a timestamp.
pub fn stamp(ns: i64) -> Timestamp {
    let ns = ns.max(0);
    Timestamp::new(
        u32::try_from(ns / 1_000_000_000).unwrap_or(u32::MAX),
        (ns % 1_000_000_000) as u32,
    )
}

/// The quaternion of roll, pitch, yaw (see [`stereonav_pipeline::geometry::quaternion_xyzw`]).
fn quaternion(roll: f64, pitch: f64, yaw: f64) -> Quaternion {
    let [x, y, z, w] = stereonav_pipeline::geometry::quaternion_xyzw(roll, pitch, yaw);
    Quaternion { x, y, z, w }
}

fn color([r, g, b, a]: [f64; 4]) -> Color {
    Color { r, g, b, a }
}

/// The odometry pose a frame was captured at (none: the odometry origin).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Pose2 {
    x: f64,
    y: f64,
    yaw: f64,
}

impl Pose2 {
    /// A ground-frame point of this pose in odom.
    fn apply(&self, [x, y]: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.yaw.sin_cos();
        [self.x + c * x - s * y, self.y + s * x + c * y]
    }

    fn pose(&self, [x, y, z]: [f64; 3], yaw: f64) -> Pose {
        let [x, y] = self.apply([x, y]);
        Pose {
            position: Some(Vector3 { x, y, z }),
            orientation: Some(quaternion(0.0, 0.0, self.yaw + yaw)),
        }
    }
}

/// The messages of `frame` and its `result` (an error result gives the image alone).
pub fn turn_view(frame: &pb::StereoFrame, result: Option<&pb::FrameResult>) -> TurnView {
    let robot = frame.robot_id.as_str();
    let ts = Some(stamp(frame.capture_time_ns));
    let pose = frame
        .odom_pose
        .as_ref()
        .map_or_else(Pose2::default, |p| Pose2 {
            x: p.x,
            y: p.y,
            yaw: p.yaw_rad,
        });
    let camera_frame = frame_id(robot, "camera_link");
    let left = left_image(frame.left.as_ref(), ts, &camera_frame);
    let answered = result.filter(|r| r.error.is_none());
    let Some(result) = answered else {
        return TurnView {
            left,
            map: None,
            scene: SceneUpdate::default(),
            transforms: Vec::new(),
            logs: Vec::new(),
        };
    };
    TurnView {
        left,
        map: result.map.as_ref().map(|m| grid(m, pose, ts, robot)),
        scene: scene(result, pose, ts, robot),
        transforms: transforms(result.calibration.as_ref(), pose, ts, robot),
        logs: logs(result, ts, robot),
    }
}

fn left_image(image: Option<&pb::Image>, ts: Option<Timestamp>, frame: &str) -> Option<LeftImage> {
    match image?.data.as_ref()? {
        pb::image::Data::Png(png) => Some(LeftImage::Png(CompressedImage {
            timestamp: ts,
            frame_id: frame.to_owned(),
            data: png.clone().into(),
            format: "png".to_owned(),
        })),
        pb::image::Data::Raw(raw) => {
            let encoding = match pb::PixelFormat::try_from(raw.format) {
                Ok(pb::PixelFormat::Mono8) => "mono8",
                Ok(pb::PixelFormat::Rgb8) => "rgb8",
                _ => return None,
            };
            let bpp = if encoding == "rgb8" { 3 } else { 1 };
            let step = if raw.stride == 0 {
                raw.width * bpp
            } else {
                raw.stride
            };
            Some(LeftImage::Raw(RawImage {
                timestamp: ts,
                frame_id: frame.to_owned(),
                width: raw.width,
                height: raw.height,
                encoding: encoding.to_owned(),
                step,
                data: raw.data.clone().into(),
            }))
        }
    }
}

/// The occupancy map: one signed byte a cell (0–100, −1 unknown), as ROS's
/// `nav_msgs/OccupancyGrid`, the grid's origin at the map's origin in the ground frame.
fn grid(map: &pb::OccupancyGrid, pose: Pose2, ts: Option<Timestamp>, robot: &str) -> Grid {
    let origin = map.origin_m.as_ref().map_or([0.0, 0.0], |o| [o.x, o.y]);
    Grid {
        timestamp: ts,
        frame_id: frame_id(robot, "odom"),
        pose: Some(pose.pose([origin[0], origin[1], 0.0], 0.0)),
        column_count: map.width,
        cell_size: Some(Vector2 {
            x: map.resolution_m,
            y: map.resolution_m,
        }),
        row_stride: map.width,
        cell_stride: 1,
        fields: vec![PackedElementField {
            name: "occupancy".to_owned(),
            offset: 0,
            r#type: packed_element_field::NumericType::Int8 as i32,
        }],
        data: map.data.clone().into(),
    }
}

/// The clusters as cubes (one entity each, replacing the last frame's: all deleted first)
/// and the path as a line strip.
fn scene(result: &pb::FrameResult, pose: Pose2, ts: Option<Timestamp>, robot: &str) -> SceneUpdate {
    let odom = frame_id(robot, "odom");
    let entity = |id: String| SceneEntity {
        timestamp: ts,
        frame_id: odom.clone(),
        id,
        ..SceneEntity::default()
    };
    let mut entities: Vec<SceneEntity> = result
        .clusters
        .iter()
        .map(|k| {
            let (lo, hi) = (vec3(k.min_m.as_ref()), vec3(k.max_m.as_ref()));
            let mid = |i: usize| (lo[i] + hi[i]) / 2.0;
            let size = |i: usize| (hi[i] - lo[i]).abs().max(MIN_CUBE_M);
            let drop = k.kind == pb::ClusterKind::Negative as i32;
            SceneEntity {
                cubes: vec![CubePrimitive {
                    pose: Some(pose.pose([mid(0), mid(1), mid(2)], 0.0)),
                    size: Some(Vector3 {
                        x: size(0),
                        y: size(1),
                        z: size(2),
                    }),
                    color: Some(color(if drop { DROP } else { OBSTACLE })),
                }],
                ..entity(format!(
                    "{}/cluster/{}",
                    if drop { "drop" } else { "obstacle" },
                    k.id
                ))
            }
        })
        .collect();
    if let Some(path) = result.path.as_ref().filter(|p| !p.waypoints_m.is_empty()) {
        let points = path
            .waypoints_m
            .iter()
            .map(|w| {
                let [x, y] = pose.apply([w.x, w.y]);
                Point3 { x, y, z: 0.0 }
            })
            .collect();
        entities.push(SceneEntity {
            lines: vec![LinePrimitive {
                r#type: line_primitive::Type::LineStrip as i32,
                thickness: PATH_WIDTH_M,
                points,
                color: Some(color(PATH)),
                ..LinePrimitive::default()
            }],
            ..entity("path".to_owned())
        });
    }
    SceneUpdate {
        deletions: vec![SceneEntityDeletion {
            timestamp: ts,
            r#type: scene_entity_deletion::Type::All as i32,
            id: String::new(),
        }],
        entities,
    }
}

fn vec3(v: Option<&pb::Vec3>) -> [f64; 3] {
    v.map_or([0.0; 3], |v| [v.x, v.y, v.z])
}

/// odom → base_link at the frame's pose; base_link → camera_link at the mount in use.
fn transforms(
    calibration: Option<&pb::Calibration>,
    pose: Pose2,
    ts: Option<Timestamp>,
    robot: &str,
) -> Vec<FrameTransform> {
    let mut out = vec![FrameTransform {
        timestamp: ts,
        parent_frame_id: frame_id(robot, "odom"),
        child_frame_id: frame_id(robot, "base_link"),
        translation: Some(Vector3 {
            x: pose.x,
            y: pose.y,
            z: 0.0,
        }),
        rotation: Some(quaternion(0.0, 0.0, pose.yaw)),
    }];
    if let Some(c) = calibration.filter(|c| c.has_mount) {
        out.push(FrameTransform {
            timestamp: ts,
            parent_frame_id: frame_id(robot, "base_link"),
            child_frame_id: frame_id(robot, "camera_link"),
            translation: Some(Vector3 {
                x: 0.0,
                y: 0.0,
                z: c.height_m,
            }),
            rotation: Some(quaternion(
                c.roll_deg.to_radians(),
                c.pitch_deg.to_radians(),
                0.0,
            )),
        });
    }
    out
}

/// The calibration (info, or a warning when rejected) and each warning of the frame.
fn logs(result: &pb::FrameResult, ts: Option<Timestamp>, robot: &str) -> Vec<Log> {
    let log = |level: log::Level, message: String| Log {
        timestamp: ts,
        level: level as i32,
        message,
        name: robot.to_owned(),
        ..Log::default()
    };
    let mut out = Vec::new();
    if let Some(c) = &result.calibration {
        let (level, verdict) = if c.accepted {
            (log::Level::Info, "accepted".to_owned())
        } else {
            (log::Level::Warning, format!("rejected: {}", c.reason))
        };
        out.push(log(
            level,
            format!(
                "calibration {verdict}: pitch {:.2}°, height {:.3} m, roll {:.2}°, {} inliers",
                c.pitch_deg, c.height_m, c.roll_deg, c.inliers
            ),
        ));
    }
    out.extend(
        result
            .warnings
            .iter()
            .map(|w| log(log::Level::Warning, format!("{}: {}", w.kind, w.message))),
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> pb::StereoFrame {
        pb::StereoFrame {
            robot_id: "scout-1".into(),
            capture_time_ns: 2_500_000_000,
            left: Some(pb::Image {
                data: Some(pb::image::Data::Raw(pb::RawImage {
                    width: 4,
                    height: 2,
                    stride: 0,
                    format: pb::PixelFormat::Mono8 as i32,
                    data: vec![7; 8],
                })),
            }),
            odom_pose: Some(pb::Pose2D {
                x: 1.0,
                y: 2.0,
                yaw_rad: std::f64::consts::FRAC_PI_2,
            }),
            ..Default::default()
        }
    }

    fn result() -> pb::FrameResult {
        pb::FrameResult {
            robot_id: "scout-1".into(),
            calibration: Some(pb::Calibration {
                has_mount: true,
                pitch_deg: 20.0,
                height_m: 0.45,
                accepted: true,
                ..Default::default()
            }),
            clusters: vec![pb::Cluster {
                id: 3,
                kind: pb::ClusterKind::Positive as i32,
                min_m: Some(pb::Vec3 {
                    x: 1.0,
                    y: -0.5,
                    z: 0.0,
                }),
                max_m: Some(pb::Vec3 {
                    x: 1.2,
                    y: 0.5,
                    z: 0.4,
                }),
                ..Default::default()
            }],
            map: Some(pb::OccupancyGrid {
                resolution_m: 0.05,
                origin_m: Some(pb::Point2 { x: 0.0, y: -1.0 }),
                width: 2,
                height: 3,
                data: vec![0, 100, 0, 0, 255, 0],
            }),
            path: Some(pb::Path {
                waypoints_m: vec![pb::Point2 { x: 0.0, y: 0.0 }, pb::Point2 { x: 1.0, y: 0.0 }],
                ..Default::default()
            }),
            warnings: vec![pb::Warning {
                kind: "texture_gap".into(),
                message: "little texture".into(),
                ..Default::default()
            }],
            ..Default::default()
        }
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn a_turn_is_placed_in_odom_at_its_pose() {
        let view = turn_view(&frame(), Some(&result()));
        let Some(LeftImage::Raw(left)) = &view.left else {
            panic!("no raw left image: {:?}", view.left);
        };
        assert_eq!((left.width, left.height, left.step), (4, 2, 4));
        assert_eq!(left.encoding, "mono8");
        assert_eq!(left.frame_id, "scout-1/camera_link");
        assert_eq!(left.timestamp, Some(Timestamp::new(2, 500_000_000)));
        // The grid's origin (0, −1) in the ground frame of a pose at (1, 2) facing +y:
        // (1 + 1, 2 + 0) in odom.
        let map = view.map.as_ref().expect("a grid");
        let p = map
            .pose
            .as_ref()
            .and_then(|p| p.position)
            .expect("a position");
        assert!(close(p.x, 2.0) && close(p.y, 2.0), "{p:?}");
        assert_eq!((map.column_count, map.row_stride), (2, 2));
        assert_eq!(map.data.as_ref(), &[0, 100, 0, 0, 255, 0]);
        // One cube, the path, and everything before deleted.
        assert_eq!(view.scene.deletions.len(), 1);
        assert_eq!(view.scene.entities.len(), 2);
        let cube = &view.scene.entities[0].cubes[0];
        let c = cube.pose.as_ref().and_then(|p| p.position).expect("centre");
        // (1.1, 0) ahead of the pose: (1, 2 + 1.1).
        assert!(
            close(c.x, 1.0) && close(c.y, 3.1) && close(c.z, 0.2),
            "{c:?}"
        );
        let line = &view.scene.entities[1].lines[0];
        assert_eq!(line.points.len(), 2);
        assert!(close(line.points[1].x, 1.0) && close(line.points[1].y, 3.0));
        // odom → base_link, base_link → camera_link 0.45 m up, pitched 20° down.
        assert_eq!(view.transforms.len(), 2);
        let cam = &view.transforms[1];
        assert_eq!(cam.parent_frame_id, "scout-1/base_link");
        assert!(close(cam.translation.expect("t").z, 0.45));
        let q = cam.rotation.expect("q");
        assert!(close(q.y, (10f64).to_radians().sin()), "{q:?}");
        assert_eq!(view.logs.len(), 2);
        assert_eq!(view.logs[1].level, log::Level::Warning as i32);
        assert!(view.logs[1].message.starts_with("texture_gap"));
    }

    #[test]
    fn a_rejected_frame_shows_its_image_alone() {
        let rejected = pb::FrameResult {
            error: Some(pb::FrameError {
                code: "invalid_argument".into(),
                message: "bad".into(),
            }),
            ..Default::default()
        };
        let view = turn_view(&frame(), Some(&rejected));
        assert!(view.left.is_some());
        assert!(view.map.is_none() && view.transforms.is_empty() && view.logs.is_empty());
    }
}
