//! Camera ↔ ground-frame geometry for a mounted stereo camera.
//!
//! The floor is the plane z = 0 of the ground frame (REP 103: x forward, y left, z up, origin
//! on the floor below the left optical centre). The rotation from the camera frame (x right,
//! y down, z forward) is `R = Ry(pitch) · Rx(roll) · R0`, with `R0` the axis swap
//! (x_g = z_c, y_g = −x_c, z_g = −y_c). The floor's normal seen from the camera is
//! `n = Rᵀ e_z = (−sin r·cos p, −cos r·cos p, −sin p)` and a floor point satisfies
//! `n · P + H = 0`.
//!
//! Because a plane in space is a plane in (u, v, d), the floor's disparity is linear in the
//! pixel position: `d_floor(u, v) = −fx·B/H · (n · r(u, v)) − doffs` with `r` the pixel's ray
//! scaled to z = 1. With zero roll this is the paper's eq. 6,
//! `d = B·f/(H·p_x) · (cos Θ + sin Θ · v_p·p_y/f)` with Θ = π/2 − pitch and v_p measured
//! downwards from the principal point (the paper prints a minus sign, which holds for v_p
//! measured upwards: rows below the centre see nearer floor and larger disparity).

use crate::camera::{CameraModel, Mount};
use nalgebra::{Matrix3, Rotation3, Vector3};

/// Geometry of one camera mount: the rotation to the ground frame and the floor plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundFrame {
    /// Rotation camera → ground.
    rotation: Matrix3<f64>,
    /// Floor normal (up) in the camera frame.
    normal: Vector3<f64>,
    height_m: f64,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    fb: f64,
    doffs: f64,
}

/// The floor's disparity as a plane in (u, v): `d = du · u + dv · v + d0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FloorDisparityPlane {
    pub du: f64,
    pub dv: f64,
    pub d0: f64,
}

impl FloorDisparityPlane {
    /// The predicted floor disparity at pixel (u, v); ≤ 0 above the horizon.
    #[inline]
    pub fn at(&self, u: f64, v: f64) -> f64 {
        self.du * u + self.dv * v + self.d0
    }

    /// The mount whose floor has this disparity plane, `None` for a plane no floor makes
    /// (its normal would not point up, or no height).
    ///
    /// Inverts [`GroundFrame::floor_plane`]: `m = (du·fx, dv·fy, d0 + doffs + du·cx + dv·cy)
    /// = −(fx·B/H)·n`, so `H = fx·B/|m|` and `n = −m/|m|`.
    pub fn to_mount(&self, camera: &CameraModel) -> Option<Mount> {
        let m = Vector3::new(
            self.du * camera.fx,
            self.dv * camera.fy,
            self.d0 + camera.doffs_px + self.du * camera.cx + self.dv * camera.cy,
        );
        let norm = m.norm();
        if !(norm.is_finite() && norm > 1e-9) {
            return None;
        }
        let normal = -m / norm;
        // Up is −y in the camera frame: a floor seen from above has n_y < 0.
        (normal.y < 0.0)
            .then(|| mount_from_plane(normal.into(), camera.fx * camera.baseline_m / norm))
    }
}

impl GroundFrame {
    /// The ground frame of `camera` mounted as `mount`.
    pub fn new(camera: &CameraModel, mount: &Mount) -> Self {
        // Ry(p) · Rx(r) · R0; the columns are the camera axes in the ground frame.
        let axis_swap = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
        let rotation = Rotation3::from_axis_angle(&Vector3::y_axis(), mount.pitch_rad)
            * Rotation3::from_axis_angle(&Vector3::x_axis(), mount.roll_rad);
        let rotation = rotation.matrix() * axis_swap;
        // Rᵀ e_z: the ground's up axis seen from the camera.
        let normal = rotation.row(2).transpose();
        Self {
            rotation,
            normal,
            height_m: mount.height_m,
            fx: camera.fx,
            fy: camera.fy,
            cx: camera.cx,
            cy: camera.cy,
            fb: camera.fx * camera.baseline_m,
            doffs: camera.doffs_px,
        }
    }

    /// The floor normal (pointing up) in the camera frame.
    pub fn normal(&self) -> [f64; 3] {
        self.normal.into()
    }

    /// Camera height above the floor, metres.
    pub fn height_m(&self) -> f64 {
        self.height_m
    }

    /// A camera-frame point in the ground frame.
    #[inline]
    pub fn camera_to_ground(&self, p: [f64; 3]) -> [f64; 3] {
        // Row by row: the hot loops of floor, segmentation and map call this per pixel, and
        // nalgebra's generic product measured ~30 % slower there.
        let r = &self.rotation;
        let row = |i: usize| r[(i, 0)] * p[0] + r[(i, 1)] * p[1] + r[(i, 2)] * p[2];
        [row(0), row(1), row(2) + self.height_m]
    }

    /// A ground-frame point in the camera frame.
    #[inline]
    pub fn ground_to_camera(&self, g: [f64; 3]) -> [f64; 3] {
        let p = Vector3::new(g[0], g[1], g[2] - self.height_m);
        (self.rotation.transpose() * p).into()
    }

    /// `n · r(u, v)`: negative for rays that go down towards the floor.
    #[inline]
    pub fn ray_dot_normal(&self, u: f64, v: f64) -> f64 {
        self.normal.x * (u - self.cx) / self.fx
            + self.normal.y * (v - self.cy) / self.fy
            + self.normal.z
    }

    /// The floor's disparity plane in (u, v).
    pub fn floor_plane(&self) -> FloorDisparityPlane {
        let k = -self.fb / self.height_m;
        FloorDisparityPlane {
            du: k * self.normal.x / self.fx,
            dv: k * self.normal.y / self.fy,
            d0: k
                * (self.normal.z
                    - self.normal.x * self.cx / self.fx
                    - self.normal.y * self.cy / self.fy)
                - self.doffs,
        }
    }

    /// Predicted floor disparity at pixel (u, v), `None` when the ray misses the floor.
    pub fn floor_disparity(&self, u: f64, v: f64) -> Option<f64> {
        let g = self.ray_dot_normal(u, v);
        (g < 0.0).then(|| -self.fb * g / self.height_m - self.doffs)
    }

    /// Height above the floor, metres, of the point at pixel (u, v) with disparity `d`.
    #[inline]
    pub fn height_above_floor(&self, u: f64, v: f64, d: f64) -> f64 {
        let z = self.fb / (d + self.doffs);
        self.height_m + z * self.ray_dot_normal(u, v)
    }

    /// Where the ray of pixel (u, v) meets the floor, ground frame; `None` above the horizon.
    pub fn floor_point_of_ray(&self, u: f64, v: f64) -> Option<[f64; 3]> {
        let g = self.ray_dot_normal(u, v);
        if g >= -1e-9 {
            return None;
        }
        let z = -self.height_m / g;
        let p = [z * (u - self.cx) / self.fx, z * (v - self.cy) / self.fy, z];
        let mut out = self.camera_to_ground(p);
        out[2] = 0.0;
        Some(out)
    }

    /// Depth (camera z) at which the ray of pixel (u, v) meets the floor.
    pub fn floor_depth(&self, u: f64, v: f64) -> Option<f64> {
        let g = self.ray_dot_normal(u, v);
        (g < -1e-9).then(|| -self.height_m / g)
    }
}

/// The mount whose floor is the camera-frame plane `n · P + h = 0` (n unit, pointing up).
pub fn mount_from_plane(normal: [f64; 3], height_m: f64) -> Mount {
    // n = (−sin r·cos p, −cos r·cos p, −sin p)
    let pitch = (-normal[2]).clamp(-1.0, 1.0).asin();
    let roll = (-normal[0]).atan2(-normal[1]);
    Mount {
        pitch_rad: pitch,
        height_m,
        roll_rad: roll,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The nearest distance is the least `hypot` over the points, whatever their order and
    /// sign; none at all is infinitely far.
    #[test]
    fn the_nearest_to_the_origin_is_the_least_hypot() {
        let points = [
            [3.0, -4.0],
            [-1.2, 0.5],
            [0.3, 2.0],
            [-0.9, -0.9],
            [5.0, 0.0],
        ];
        let mut nearest = NearestToOrigin::NONE;
        assert_eq!(nearest.distance(), f64::INFINITY);
        for p in points {
            nearest.add(p[0], p[1]);
        }
        let least = points
            .iter()
            .map(|p| p[0].hypot(p[1]))
            .fold(f64::INFINITY, f64::min);
        assert_eq!(nearest.distance(), least);
        assert!((least - 1.272_792_206).abs() < 1e-9, "{least}");
    }

    /// The quaternion is nalgebra's of the same roll, pitch and yaw (fixed axes, yaw
    /// applied last), and turns x forward by the yaw alone when roll and pitch are 0.
    #[test]
    fn the_quaternion_follows_rep_103() {
        for (roll, pitch, yaw) in [(0.0, 0.0, 1.2), (0.1, -0.35, 2.5), (-0.7, 0.2, -3.0)] {
            let q = quaternion_xyzw(roll, pitch, yaw);
            let expected = nalgebra::UnitQuaternion::from_euler_angles(roll, pitch, yaw);
            let c = expected.coords;
            for (got, want) in q.iter().zip([c.x, c.y, c.z, c.w]) {
                assert!((got - want).abs() < 1e-12, "{q:?} vs {c:?}");
            }
        }
        let half = std::f64::consts::FRAC_PI_4;
        let q = quaternion_xyzw(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        assert!((q[2] - half.sin()).abs() < 1e-12 && (q[3] - half.cos()).abs() < 1e-12);
    }

    fn camera() -> CameraModel {
        CameraModel {
            width: 640,
            height: 480,
            fx: 450.0,
            fy: 450.0,
            cx: 320.0,
            cy: 240.0,
            baseline_m: 0.1,
            doffs_px: 0.0,
            max_disparity: Some(64),
            mount: None,
        }
    }

    #[test]
    fn matches_paper_eq6_without_roll() {
        let cam = camera();
        let mount = Mount::from_degrees(30.0, 0.5, 0.0);
        let frame = GroundFrame::new(&cam, &mount);
        let theta = std::f64::consts::FRAC_PI_2 - mount.pitch_rad;
        for v in [250.0, 300.0, 479.0] {
            let vp = v - cam.cy;
            // eq. 6 with the paper's Θ measured from the vertical: cos Θ term is the
            // optical axis' downward part.
            let eq6 = cam.fx * cam.baseline_m / mount.height_m
                * (theta.cos() + theta.sin() * vp / cam.fy);
            let d = frame
                .floor_disparity(100.0, v)
                .expect("floor below horizon");
            assert!((d - eq6).abs() < 1e-9, "v={v}: {d} vs {eq6}");
        }
    }

    #[test]
    fn floor_points_have_zero_height_and_roundtrip() {
        let cam = camera();
        let mount = Mount::from_degrees(25.0, 0.45, 4.0);
        let frame = GroundFrame::new(&cam, &mount);
        let plane = frame.floor_plane();
        for &(u, v) in &[(10.0, 470.0), (600.0, 300.0), (320.0, 400.0)] {
            let d = frame.floor_disparity(u, v).expect("floor");
            assert!((plane.at(u, v) - d).abs() < 1e-9);
            assert!(frame.height_above_floor(u, v, d).abs() < 1e-9);
            let g = frame.camera_to_ground(cam.point_from_pixel(u, v, d));
            assert!(g[2].abs() < 1e-9);
            let back = frame.ground_to_camera(g);
            let p = cam.point_from_pixel(u, v, d);
            for k in 0..3 {
                assert!((back[k] - p[k]).abs() < 1e-9);
            }
        }
        let m = mount_from_plane(frame.normal(), mount.height_m);
        assert!((m.pitch_rad - mount.pitch_rad).abs() < 1e-12);
        assert!((m.roll_rad - mount.roll_rad).abs() < 1e-12);
    }

    #[test]
    fn right_side_lower_for_positive_roll() {
        let cam = camera();
        let frame = GroundFrame::new(&cam, &Mount::from_degrees(20.0, 0.5, 5.0));
        // The right side of the image is nearer the floor, so its floor disparity is larger.
        let left = frame.floor_disparity(0.0, 400.0).expect("floor");
        let right = frame.floor_disparity(639.0, 400.0).expect("floor");
        assert!(right > left, "{right} <= {left}");
        // The optical axis projects onto +x.
        let g = frame.camera_to_ground([0.0, 0.0, 1.0]);
        assert!(g[0] > 0.0 && g[1].abs() < 1e-12);
    }
}

/// The unit quaternion `[x, y, z, w]` of roll, pitch and yaw (radians, about the fixed x,
/// y and z axes, applied as yaw · pitch · roll: REP 103's convention, as ROS's
/// `setRPY`), for the transforms and poses the views and ROS 2 outputs publish.
pub fn quaternion_xyzw(roll: f64, pitch: f64, yaw: f64) -> [f64; 4] {
    let (sr, cr) = (roll / 2.0).sin_cos();
    let (sp, cp) = (pitch / 2.0).sin_cos();
    let (sy, cy) = (yaw / 2.0).sin_cos();
    [
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ]
}

/// The turn from heading `from` to heading `to`, radians in [−π, π).
pub fn heading_change(from: f64, to: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    (to - from + PI).rem_euclid(TAU) - PI
}

/// The length of a polyline, metres (0 for fewer than two points).
pub fn polyline_length(points: &[[f64; 2]]) -> f64 {
    points
        .windows(2)
        .map(|p| (p[1][0] - p[0][0]).hypot(p[1][1] - p[0][1]))
        .sum()
}

/// The distance from the ground frame's origin to the nearest of many floor points, found
/// by their squared distances and one `hypot` at the end: per-pixel loops (a cluster's or a
/// gap's nearest point) spent ~3 % of a frame in `hypot`, which guards against overflow
/// that distances in metres never reach.
#[derive(Debug, Clone, Copy)]
pub(crate) struct NearestToOrigin {
    squared: f64,
    point: [f64; 2],
}

impl NearestToOrigin {
    pub(crate) const NONE: Self = Self {
        squared: f64::INFINITY,
        point: [f64::INFINITY, 0.0],
    };

    /// Takes point (x, y) into account.
    #[inline]
    pub(crate) fn add(&mut self, x: f64, y: f64) {
        let squared = x * x + y * y;
        if squared < self.squared {
            self.squared = squared;
            self.point = [x, y];
        }
    }

    /// The nearest distance, metres (infinite when no point was added).
    pub(crate) fn distance(&self) -> f64 {
        self.point[0].hypot(self.point[1])
    }
}

/// The point of the segment `a`–`b` nearest to `p` (all in one planar frame, metres).
pub fn nearest_on_segment(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    [a[0] + t * dx, a[1] + t * dy]
}

/// A planar pose in an odometry frame (REP 105 `odom`): x, y in metres, theta (yaw,
/// counter-clockwise from x) in radians. A ground-frame point `p` of a frame taken at this
/// pose lies at `apply(p)` in the odometry frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Pose2 {
    pub x: f64,
    pub y: f64,
    pub theta: f64,
}

impl Pose2 {
    /// A point given in this pose's frame, in the parent frame.
    pub fn apply(&self, p: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.theta.sin_cos();
        [self.x + c * p[0] - s * p[1], self.y + s * p[0] + c * p[1]]
    }

    /// A parent-frame point in this pose's frame.
    pub fn inverse_apply(&self, p: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.theta.sin_cos();
        let (dx, dy) = (p[0] - self.x, p[1] - self.y);
        [c * dx + s * dy, -s * dx + c * dy]
    }

    /// Whether every field is finite.
    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.theta.is_finite()
    }
}
