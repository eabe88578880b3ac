//! The closed-loop demo's top-down picture: the scene's true obstacles (boxes, walls, the
//! stair going down), every path the service planned along the way, the robot's true
//! trajectory with its footprint once a second, start and goal.

use stereonav_agent::agent::{Outcome, Trajectory};
use stereonav_server::draw::{Canvas, Rgb};
use stereonav_sim::Scene;

/// Pixels per metre.
const SCALE: f64 = 110.0;
/// Margin around what is drawn, metres.
const MARGIN_M: f64 = 0.4;
/// Drawn area limit around start and goal, metres (drops and walls may reach far).
const REACH_M: f64 = 1.5;

const FLOOR: Rgb = [236, 236, 230];
const BOX: Rgb = [150, 100, 60];
const WALL: Rgb = [90, 90, 90];
const DROP: Rgb = [60, 70, 120];
const PATH: Rgb = [255, 190, 90];
const TRACK: Rgb = [30, 90, 220];
const FOOTPRINT: Rgb = [120, 160, 235];
const START: Rgb = [40, 170, 60];
const GOAL: Rgb = [220, 40, 40];

/// A rectangle (centre, full size, yaw in radians) as its four corners.
fn corners(c: [f64; 2], size: [f64; 2], yaw: f64) -> [[f64; 2]; 4] {
    let (s, co) = yaw.sin_cos();
    let (hx, hy) = (size[0] / 2.0, size[1] / 2.0);
    [[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]]
        .map(|p| [c[0] + co * p[0] - s * p[1], c[1] + s * p[0] + co * p[1]])
}

/// The picture of one run.
pub fn trajectory_picture(scene: &Scene, traj: &Trajectory, goal: [f64; 2]) -> Canvas {
    let start = [scene.robot.x, scene.robot.y];
    // Extent: start, goal, the trajectory and the obstacles near them.
    let mut lo = [start[0].min(goal[0]), start[1].min(goal[1])];
    let mut hi = [start[0].max(goal[0]), start[1].max(goal[1])];
    for p in &traj.poses {
        lo = [lo[0].min(p[1]), lo[1].min(p[2])];
        hi = [hi[0].max(p[1]), hi[1].max(p[2])];
    }
    let (near_lo, near_hi) = (
        [lo[0] - REACH_M, lo[1] - REACH_M],
        [hi[0] + REACH_M, hi[1] + REACH_M],
    );
    let mut grow = |p: [f64; 2]| {
        let q = [
            p[0].clamp(near_lo[0], near_hi[0]),
            p[1].clamp(near_lo[1], near_hi[1]),
        ];
        lo = [lo[0].min(q[0]), lo[1].min(q[1])];
        hi = [hi[0].max(q[0]), hi[1].max(q[1])];
    };
    for b in &scene.boxes {
        corners(b.center, [b.size[0], b.size[1]], b.yaw_deg.to_radians())
            .into_iter()
            .for_each(&mut grow);
    }
    for w in &scene.walls {
        grow(w.from);
        grow(w.to);
    }
    for d in &scene.drops {
        grow(d.min);
        grow(d.max);
    }
    let (x0, y1) = (lo[0] - MARGIN_M, hi[1] + MARGIN_M);
    let width = ((hi[0] - lo[0] + 2.0 * MARGIN_M) * SCALE).ceil() as u32;
    let height = ((hi[1] - lo[1] + 2.0 * MARGIN_M) * SCALE).ceil() as u32 + 40;
    let mut canvas = Canvas::new(width, height, FLOOR);
    // World (x forward, y left) to pixels: x to the right, y up.
    let px = |p: [f64; 2]| [(p[0] - x0) * SCALE, (y1 - p[1]) * SCALE + 40.0];
    let all = (0, 40, i64::from(width), i64::from(height));
    let world_of = |x: f64, y: f64| [x / SCALE + x0, y1 - (y - 40.0) / SCALE];
    for d in &scene.drops {
        canvas.fill_where(all, DROP, |x, y| {
            let w = world_of(x, y);
            w[0] >= d.min[0] && w[0] <= d.max[0] && w[1] >= d.min[1] && w[1] <= d.max[1]
        });
    }
    let fill_rect = |canvas: &mut Canvas, c: [f64; 2], size: [f64; 2], yaw: f64, col: Rgb| {
        let (s, co) = yaw.sin_cos();
        canvas.fill_where(all, col, |x, y| {
            let w = world_of(x, y);
            let (dx, dy) = (w[0] - c[0], w[1] - c[1]);
            (co * dx + s * dy).abs() <= size[0] / 2.0 && (-s * dx + co * dy).abs() <= size[1] / 2.0
        });
    };
    for b in &scene.boxes {
        fill_rect(
            &mut canvas,
            b.center,
            [b.size[0], b.size[1]],
            b.yaw_deg.to_radians(),
            BOX,
        );
    }
    for w in &scene.walls {
        let (dx, dy) = (w.to[0] - w.from[0], w.to[1] - w.from[1]);
        fill_rect(
            &mut canvas,
            [(w.from[0] + w.to[0]) / 2.0, (w.from[1] + w.to[1]) / 2.0],
            [dx.hypot(dy), w.thickness.max(0.03)],
            dy.atan2(dx),
            WALL,
        );
    }
    for path in &traj.paths {
        for pair in path.windows(2) {
            canvas.line(px(pair[0]), px(pair[1]), 1.0, PATH);
        }
    }
    // The footprint once a second, then the track over it.
    let radius_px = 0.205 * SCALE;
    let mut next_t = 0.0;
    for p in &traj.poses {
        if p[0] >= next_t {
            let c = px([p[1], p[2]]);
            canvas.circle(c[0], c[1], radius_px, FOOTPRINT);
            let heading = [p[1] + 0.205 * p[3].cos(), p[2] + 0.205 * p[3].sin()];
            canvas.line(c, px(heading), 1.0, FOOTPRINT);
            next_t += 1.0;
        }
    }
    for pair in traj.poses.windows(2) {
        canvas.line(
            px([pair[0][1], pair[0][2]]),
            px([pair[1][1], pair[1][2]]),
            3.0,
            TRACK,
        );
    }
    let s = px(start);
    canvas.disc(s[0], s[1], 6.0, START);
    let g = px(goal);
    canvas.circle(g[0], g[1], 0.2 * SCALE, GOAL);
    canvas.line(
        [g[0] - 7.0, g[1] - 7.0],
        [g[0] + 7.0, g[1] + 7.0],
        3.0,
        GOAL,
    );
    canvas.line(
        [g[0] - 7.0, g[1] + 7.0],
        [g[0] + 7.0, g[1] - 7.0],
        3.0,
        GOAL,
    );
    let outcome = match &traj.outcome {
        Some(Outcome::Reached) => "REACHED".to_owned(),
        Some(Outcome::Collided { why }) => format!("COLLIDED: {why}"),
        Some(Outcome::StoppedSafe { why }) => format!("STOPPED: {why}"),
        Some(Outcome::Timeout) => "TIMEOUT".to_owned(),
        None => "-".to_owned(),
    };
    let secs = traj.poses.last().map_or(0.0, |p| p[0]);
    canvas.text(
        6,
        6,
        &format!(
            "{outcome} IN {secs:.1} S, {} RESULTS, {} PATHS",
            traj.results.len(),
            traj.paths.len()
        ),
        [255, 255, 255],
        2,
    );
    canvas
}
