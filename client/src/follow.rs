//! Pure-pursuit path following within the base's limits.

use crate::base::Pose2;

/// Configuration of [`PurePursuit`].
#[derive(Debug, Clone, Copy)]
pub struct PurePursuit {
    /// Distance to the point chased along the path, metres.
    pub lookahead_m: f64,
    pub max_linear: f64,
    pub max_angular: f64,
    /// Heading error beyond which the robot turns in place, radians.
    pub turn_in_place_rad: f64,
}

impl Default for PurePursuit {
    fn default() -> Self {
        Self {
            lookahead_m: 0.3,
            max_linear: 0.3,
            max_angular: 1.0,
            turn_in_place_rad: 1.0,
        }
    }
}

impl PurePursuit {
    /// The point `lookahead_m` along `path` (world frame) past the point nearest the robot.
    pub fn target(&self, pose: Pose2, path: &[[f64; 2]]) -> Option<[f64; 2]> {
        let last = *path.last()?;
        // Nearest segment to the robot.
        let mut best = (f64::INFINITY, 0usize);
        for (i, seg) in path.windows(2).enumerate() {
            let d = point_segment_distance([pose.x, pose.y], seg[0], seg[1]);
            if d < best.0 {
                best = (d, i);
            }
        }
        for seg in path[best.1..].windows(2) {
            // The first crossing of the lookahead circle on this segment, going forward.
            if let Some(p) = circle_exit([pose.x, pose.y], self.lookahead_m, seg[0], seg[1]) {
                return Some(p);
            }
        }
        Some(last)
    }

    /// (linear, angular) towards `target` (world frame); `slow_down_m` caps the speed near
    /// the end of the path.
    pub fn command(&self, pose: Pose2, target: [f64; 2], slow_down_m: f64) -> (f64, f64) {
        let local = pose.inverse_apply(target);
        let dist = local[0].hypot(local[1]);
        if dist < 1e-6 {
            return (0.0, 0.0);
        }
        let heading = local[1].atan2(local[0]);
        if heading.abs() > self.turn_in_place_rad {
            return (0.0, heading.signum() * self.max_angular);
        }
        // Curvature of the arc through the target: 2·y / d².
        let curvature = 2.0 * local[1] / (dist * dist);
        let mut v = self.max_linear.min(slow_down_m.max(0.05));
        let mut w = v * curvature;
        if w.abs() > self.max_angular {
            v *= self.max_angular / w.abs();
            w = w.signum() * self.max_angular;
        }
        (v, w)
    }
}

fn point_segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let q = stereonav_pipeline::geometry::nearest_on_segment(p, a, b);
    (p[0] - q[0]).hypot(p[1] - q[1])
}

/// Where the segment a→b leaves the circle (centre c, radius r), if it does.
fn circle_exit(c: [f64; 2], r: f64, a: [f64; 2], b: [f64; 2]) -> Option<[f64; 2]> {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let (fx, fy) = (a[0] - c[0], a[1] - c[1]);
    let qa = dx * dx + dy * dy;
    if qa < 1e-12 {
        return None;
    }
    let qb = 2.0 * (fx * dx + fy * dy);
    let qc = fx * fx + fy * fy - r * r;
    let disc = qb * qb - 4.0 * qa * qc;
    if disc < 0.0 {
        return None;
    }
    let t = (-qb + disc.sqrt()) / (2.0 * qa);
    (0.0..=1.0)
        .contains(&t)
        .then(|| [a[0] + t * dx, a[1] + t * dy])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chases_the_lookahead_point_and_turns_towards_it() {
        let pp = PurePursuit::default();
        let path = [[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]];
        let pose = Pose2 {
            x: 0.0,
            y: 0.0,
            theta: 0.0,
        };
        let t = pp.target(pose, &path).unwrap_or_default();
        assert!((t[0] - 0.3).abs() < 1e-9 && t[1].abs() < 1e-9, "{t:?}");
        let (v, w) = pp.command(pose, t, 10.0);
        assert!((v - 0.3).abs() < 1e-9 && w.abs() < 1e-9);
        // Near the corner the target is up the second leg: turn left.
        let pose = Pose2 {
            x: 1.9,
            y: 0.0,
            theta: 0.0,
        };
        let t = pp.target(pose, &path).unwrap_or_default();
        assert!(t[1] > 0.0, "{t:?}");
        assert!(pp.command(pose, t, 10.0).1 > 0.0);
        // Behind: turn in place.
        let pose = Pose2 {
            x: 1.0,
            y: 0.0,
            theta: std::f64::consts::PI,
        };
        let (v, w) = pp.command(pose, [2.0, 0.0], 10.0);
        assert_eq!(v, 0.0);
        assert!(w.abs() > 0.0);
    }
}
