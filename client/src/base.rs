//! Robot bases: velocity command, odometry, stop. [`SimScout`] simulates a Nomad Scout
//! (differential drive, 0.41 m diameter) in a `sim` scene.

use stereonav_sim::Scene;

/// A planar pose: x, y (metres), theta (radians), in the base's odometry/world frame.
pub use stereonav_pipeline::geometry::Pose2;

/// What every base offers the agent.
pub trait Base: Send {
    /// Commands forward speed (m/s) and turn rate (rad/s); the base applies its limits.
    fn command(&mut self, linear: f64, angular: f64);
    /// The base's odometry pose.
    fn odometry(&self) -> Pose2;
    /// Forward speed (m/s) and turn rate (rad/s) the base reports now.
    fn speeds(&self) -> (f64, f64);
    /// Stops at once (within the base's deceleration).
    fn stop(&mut self);
    /// Called once per control period of `dt` seconds: a simulated base advances its
    /// physics; a real one has nothing to do.
    fn tick(&mut self, _dt: f64) {}
    /// Largest forward deceleration, m/s² (for the stopping distance).
    fn max_linear_accel(&self) -> f64;
    /// Radius of the footprint, metres.
    fn radius_m(&self) -> f64;
    /// Whether the odometry is current (a real base's `odom` topic can go silent).
    fn odometry_fresh(&self) -> bool {
        true
    }
    /// A simulated base's true pose in the scene's world frame and its collision, if any;
    /// `None` for a real base.
    fn ground_truth(&self) -> Option<GroundTruth> {
        None
    }
    /// Each result the service sent, with the odometry pose its frame was captured at: a
    /// ROS 2 base republishes it (`--ros2-publish`); the others ignore it.
    fn result_received(&mut self, _answer: &stereonav_proto::FrameAnswer, _pose: Pose2) {}
}

/// The truth a simulated base knows.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundTruth {
    pub pose: Pose2,
    pub collision: Option<String>,
}

/// No base at all: streaming recorded frames to the service without driving anything.
/// Odometry stays at the origin; commands are ignored.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoBase;

impl Base for NoBase {
    fn command(&mut self, _linear: f64, _angular: f64) {}

    fn odometry(&self) -> Pose2 {
        Pose2::default()
    }

    fn speeds(&self) -> (f64, f64) {
        (0.0, 0.0)
    }

    fn stop(&mut self) {}

    fn max_linear_accel(&self) -> f64 {
        ScoutLimits::default().max_linear_accel
    }

    fn radius_m(&self) -> f64 {
        ScoutLimits::default().radius_m
    }
}

/// Limits of the simulated Scout.
#[derive(Debug, Clone, Copy)]
pub struct ScoutLimits {
    pub max_linear: f64,
    pub max_angular: f64,
    pub max_linear_accel: f64,
    pub max_angular_accel: f64,
    pub radius_m: f64,
    /// Odometry drift: heading error per metre driven, radians.
    pub drift_rad_per_m: f64,
}

impl Default for ScoutLimits {
    fn default() -> Self {
        Self {
            max_linear: 0.4,
            max_angular: 1.2,
            max_linear_accel: 0.8,
            max_angular_accel: 3.0,
            radius_m: 0.205,
            drift_rad_per_m: 0.002,
        }
    }
}

/// A simulated Scout in a scene: unicycle kinematics within speed and acceleration limits,
/// odometry with a slow heading drift, collision against the scene's true geometry.
#[derive(Debug)]
pub struct SimScout {
    pub limits: ScoutLimits,
    truth: Pose2,
    odom: Pose2,
    v: f64,
    w: f64,
    target: (f64, f64),
    collision: Option<String>,
    scene: Scene,
}

impl SimScout {
    /// A Scout at the scene's robot pose.
    pub fn new(scene: &Scene, limits: ScoutLimits) -> Self {
        let truth = Pose2 {
            x: scene.robot.x,
            y: scene.robot.y,
            theta: scene.robot.yaw_deg.to_radians(),
        };
        Self {
            limits,
            truth,
            odom: truth,
            v: 0.0,
            w: 0.0,
            target: (0.0, 0.0),
            collision: None,
            scene: scene.clone(),
        }
    }

    /// The true pose in the scene's world frame.
    pub fn true_pose(&self) -> Pose2 {
        self.truth
    }

    /// Why the robot is in collision, if it is.
    pub fn collision(&self) -> Option<&str> {
        self.collision.as_deref()
    }

    /// Advances the simulation by `dt` seconds.
    pub fn step(&mut self, dt: f64) {
        if self.collision.is_some() {
            self.v = 0.0;
            self.w = 0.0;
            return;
        }
        let l = self.limits;
        let approach =
            |cur: f64, target: f64, rate: f64| cur + (target - cur).clamp(-rate * dt, rate * dt);
        self.v = approach(self.v, self.target.0, l.max_linear_accel);
        self.w = approach(self.w, self.target.1, l.max_angular_accel);
        let advance = |p: &mut Pose2, v: f64, w: f64| {
            p.x += v * dt * (p.theta + 0.5 * w * dt).cos();
            p.y += v * dt * (p.theta + 0.5 * w * dt).sin();
            p.theta += w * dt;
        };
        advance(&mut self.truth, self.v, self.w);
        let drift = l.drift_rad_per_m * self.v.abs() * dt;
        advance(&mut self.odom, self.v, self.w + drift / dt.max(1e-9));
        self.collision = self.check_collision();
    }

    fn check_collision(&self) -> Option<String> {
        let r = self.limits.radius_m;
        let (x, y) = (self.truth.x, self.truth.y);
        let footprints = self
            .scene
            .boxes
            .iter()
            .filter(|b| !b.is_phantom())
            .map(|b| (b.center, [b.size[0], b.size[1]], b.yaw_deg, "box"))
            .chain(self.scene.walls.iter().map(|w| {
                let (dx, dy) = (w.to[0] - w.from[0], w.to[1] - w.from[1]);
                (
                    [(w.from[0] + w.to[0]) / 2.0, (w.from[1] + w.to[1]) / 2.0],
                    [dx.hypot(dy), w.thickness],
                    dy.atan2(dx).to_degrees(),
                    "wall",
                )
            }));
        for (c, size, yaw, what) in footprints {
            let (s, co) = yaw.to_radians().sin_cos();
            let (dx, dy) = (x - c[0], y - c[1]);
            let (lx, ly) = (co * dx + s * dy, -s * dx + co * dy);
            let (qx, qy) = (
                (lx.abs() - size[0] / 2.0).max(0.0),
                (ly.abs() - size[1] / 2.0).max(0.0),
            );
            if qx.hypot(qy) < r {
                return Some(format!("hit a {what} at ({:.2}, {:.2})", c[0], c[1]));
            }
        }
        for d in &self.scene.drops {
            if x >= d.min[0] && x <= d.max[0] && y >= d.min[1] && y <= d.max[1] {
                return Some(format!(
                    "drove over a {:.2} m drop at ({x:.2}, {y:.2})",
                    d.depth
                ));
            }
        }
        None
    }
}

impl Base for SimScout {
    fn speeds(&self) -> (f64, f64) {
        (self.v, self.w)
    }

    fn tick(&mut self, dt: f64) {
        self.step(dt);
    }

    fn max_linear_accel(&self) -> f64 {
        self.limits.max_linear_accel
    }

    fn radius_m(&self) -> f64 {
        self.limits.radius_m
    }

    fn ground_truth(&self) -> Option<GroundTruth> {
        Some(GroundTruth {
            pose: self.truth,
            collision: self.collision.clone(),
        })
    }

    fn command(&mut self, linear: f64, angular: f64) {
        let l = self.limits;
        let clean = |v: f64| if v.is_finite() { v } else { 0.0 };
        self.target = (
            clean(linear).clamp(-l.max_linear, l.max_linear),
            clean(angular).clamp(-l.max_angular, l.max_angular),
        );
    }

    fn odometry(&self) -> Pose2 {
        self.odom
    }

    fn stop(&mut self) {
        self.target = (0.0, 0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limits_acceleration_and_detects_collision() {
        let mut scene = stereonav_sim::scenes::empty_floor();
        scene.boxes.push(stereonav_sim::BoxSpec {
            center: [1.0, 0.0],
            size: [0.2, 0.2, 0.3],
            yaw_deg: 0.0,
            base_z: 0.0,
            albedo: 0.5,
            textured: true,
            visible_frames: None,
        });
        let mut s = SimScout::new(&scene, ScoutLimits::default());
        s.command(10.0, 0.0);
        s.step(0.1);
        assert!(
            (s.speeds().0 - 0.08).abs() < 1e-9,
            "accel-limited: {:?}",
            s.speeds()
        );
        for _ in 0..100 {
            s.step(0.1);
        }
        assert!((s.speeds().0 - 0.0).abs() < 1e-9 || s.collision().is_some());
        let why = s.collision().unwrap_or_default().to_owned();
        assert!(why.contains("box"), "{why}");
        assert!(
            s.true_pose().x < 1.0 - 0.1 - 0.2 + 0.05,
            "stopped at the box: {:?}",
            s.true_pose()
        );
    }

    #[test]
    fn pose_transforms_invert() {
        let p = Pose2 {
            x: 1.0,
            y: 2.0,
            theta: 0.7,
        };
        let q = p.apply([0.3, -0.4]);
        let back = p.inverse_apply(q);
        assert!((back[0] - 0.3).abs() < 1e-12 && (back[1] + 0.4).abs() < 1e-12);
    }
}
