//! The closed-loop demo's top-down picture: the scene's true obstacles (boxes, walls, the
//! stair going down), every path the service planned along the way, the robot's true
//! trajectory with its footprint and heading once a second, start and goal; the outcome
//! above, a colour key and a 1 m scale bar below.

use stereonav_agent::agent::{Outcome, Trajectory};
use stereonav_agent::base::ScoutLimits;
use stereonav_server::draw::{
    Area, Canvas, DrawError, Rgb, Swatch, colour_key, colour_key_height, scale_bar,
};
use stereonav_sim::Scene;

/// Pixels per metre.
const SCALE: f64 = 110.0;
/// Margin around what is drawn, metres.
const MARGIN_M: f64 = 0.4;
/// Drawn area limit around start and goal, metres (drops and walls may reach far).
const REACH_M: f64 = 1.5;
/// Height of the strip above the scene that holds the outcome, pixels.
const HEADER_H: f64 = 26.0;
/// The narrowest picture, so that the key has room, pixels.
const MIN_WIDTH_PX: f64 = 420.0;
const HEADER_PX: f32 = 16.0;
const KEY_PX: f32 = 12.0;
/// The goal's circle: the distance at which the agent counts the goal reached, metres.
const GOAL_RADIUS_M: f64 = 0.2;

const FLOOR: Rgb = [236, 236, 230];
const STRIP: Rgb = [40, 40, 40];
const STRIP_TEXT: Rgb = [240, 240, 240];
const BOX: Rgb = [150, 100, 60];
const WALL: Rgb = [90, 90, 90];
const DROP: Rgb = [60, 70, 120];
const PATH: Rgb = [255, 190, 90];
const TRACK: Rgb = [30, 90, 220];
const FOOTPRINT: Rgb = [120, 160, 235];
const START: Rgb = [40, 170, 60];
const GOAL: Rgb = [220, 40, 40];

const KEY: [(Swatch, &str); 8] = [
    (Swatch::Fill(BOX), "box"),
    (Swatch::Fill(WALL), "wall"),
    (Swatch::Fill(DROP), "stair down"),
    (Swatch::Line(PATH), "planned paths"),
    (Swatch::Line(TRACK), "robot's track"),
    (Swatch::Arrow(FOOTPRINT), "footprint and heading, 1/s"),
    (Swatch::Dot(START), "start"),
    (Swatch::Cross(GOAL), "goal"),
];

/// A rectangle (centre, full size, yaw in radians) as its four corners.
fn corners(c: [f64; 2], size: [f64; 2], yaw: f64) -> [[f64; 2]; 4] {
    let (s, co) = yaw.sin_cos();
    let (hx, hy) = (size[0] / 2.0, size[1] / 2.0);
    [[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]]
        .map(|p| [c[0] + co * p[0] - s * p[1], c[1] + s * p[0] + co * p[1]])
}

/// A wall as a rectangle's four corners.
fn wall_corners(from: [f64; 2], to: [f64; 2], thickness: f64) -> [[f64; 2]; 4] {
    let (dx, dy) = (to[0] - from[0], to[1] - from[1]);
    corners(
        [(from[0] + to[0]) / 2.0, (from[1] + to[1]) / 2.0],
        [dx.hypot(dy), thickness.max(0.03)],
        dy.atan2(dx),
    )
}

/// The world extent drawn: start, goal, the trajectory and the obstacles near them.
fn extent(scene: &Scene, traj: &Trajectory, goal: [f64; 2]) -> ([f64; 2], [f64; 2]) {
    let start = [scene.robot.x, scene.robot.y];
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
    (lo, hi)
}

/// World (x forward, y left) to picture: x to the right, y up, below the header.
struct View {
    x0: f64,
    y1: f64,
}

impl View {
    fn px(&self, p: [f64; 2]) -> [f32; 2] {
        [
            ((p[0] - self.x0) * SCALE) as f32,
            ((self.y1 - p[1]) * SCALE + HEADER_H) as f32,
        ]
    }

    fn polygon(&self, points: &[[f64; 2]]) -> Vec<[f32; 2]> {
        points.iter().map(|&p| self.px(p)).collect()
    }
}

fn outcome_line(traj: &Trajectory) -> String {
    let outcome = match &traj.outcome {
        Some(Outcome::Reached) => "Reached the goal".to_owned(),
        Some(Outcome::Collided { why }) => format!("Collided: {why}"),
        Some(Outcome::StoppedSafe { why }) => format!("Stopped: {why}"),
        Some(Outcome::Timeout) => "Timed out".to_owned(),
        None => "No outcome".to_owned(),
    };
    let secs = traj.poses.last().map_or(0.0, |p| p[0]);
    format!(
        "{outcome} in {secs:.1} s · {} results · {} paths",
        traj.results.len(),
        traj.paths.len()
    )
}

/// The picture of one run.
pub fn trajectory_picture(
    scene: &Scene,
    traj: &Trajectory,
    goal: [f64; 2],
) -> Result<Canvas, DrawError> {
    let (lo, hi) = extent(scene, traj, goal);
    let view = View {
        x0: lo[0] - MARGIN_M,
        y1: hi[1] + MARGIN_M,
    };
    let width = ((hi[0] - lo[0] + 2.0 * MARGIN_M) * SCALE)
        .max(MIN_WIDTH_PX)
        .ceil();
    let scene_h = (hi[1] - lo[1] + 2.0 * MARGIN_M) * SCALE;
    let key_w = width as f32 - 12.0;
    let key_h = f64::from(colour_key_height(key_w, &KEY, KEY_PX)) + 40.0;
    let height = (HEADER_H + scene_h + key_h).ceil();
    let mut canvas = Canvas::new(width as u32, height as u32, FLOOR)?;
    draw_scene(&mut canvas, scene, &view);
    draw_run(&mut canvas, scene, traj, goal, &view);
    let header = Area::new(0.0, 0.0, width as f32, HEADER_H as f32);
    canvas.fill_rect(header, STRIP);
    canvas.text([6.0, 4.0], &outcome_line(traj), HEADER_PX, STRIP_TEXT);
    let footer_y = (HEADER_H + scene_h) as f32;
    canvas.fill_rect(
        Area::new(0.0, footer_y, width as f32, height as f32 - footer_y),
        STRIP,
    );
    let key = colour_key(
        &mut canvas,
        [6.0, footer_y + 6.0],
        key_w,
        &KEY,
        KEY_PX,
        STRIP_TEXT,
    );
    scale_bar(
        &mut canvas,
        [6.0, key.bottom() + 8.0],
        SCALE as f32,
        KEY_PX,
        STRIP_TEXT,
    );
    Ok(canvas)
}

fn draw_scene(canvas: &mut Canvas, scene: &Scene, view: &View) {
    for d in &scene.drops {
        let points = [d.min, [d.max[0], d.min[1]], d.max, [d.min[0], d.max[1]]];
        canvas.fill_polygon(&view.polygon(&points), DROP);
    }
    for b in &scene.boxes {
        let points = corners(b.center, [b.size[0], b.size[1]], b.yaw_deg.to_radians());
        canvas.fill_polygon(&view.polygon(&points), BOX);
    }
    for w in &scene.walls {
        canvas.fill_polygon(
            &view.polygon(&wall_corners(w.from, w.to, w.thickness)),
            WALL,
        );
    }
}

fn draw_run(canvas: &mut Canvas, scene: &Scene, traj: &Trajectory, goal: [f64; 2], view: &View) {
    for path in &traj.paths {
        canvas.polyline(&view.polygon(path), 1.0, PATH);
    }
    // The footprint and heading once a second, then the track over them.
    let radius_m = ScoutLimits::default().radius_m;
    let radius_px = (radius_m * SCALE) as f32;
    let mut next_t = 0.0;
    for p in &traj.poses {
        if p[0] >= next_t {
            let c = view.px([p[1], p[2]]);
            canvas.circle(c, radius_px, 1.0, FOOTPRINT);
            let ahead = [p[1] + radius_m * p[3].cos(), p[2] + radius_m * p[3].sin()];
            canvas.arrow(c, view.px(ahead), 1.5, FOOTPRINT);
            next_t += 1.0;
        }
    }
    let track: Vec<[f32; 2]> = traj.poses.iter().map(|p| view.px([p[1], p[2]])).collect();
    canvas.polyline(&track, 3.0, TRACK);
    if let Some(last) = traj.poses.last() {
        let ahead = [
            last[1] + radius_m * last[3].cos(),
            last[2] + radius_m * last[3].sin(),
        ];
        canvas.arrow(view.px([last[1], last[2]]), view.px(ahead), 3.0, TRACK);
    }
    canvas.disc(view.px([scene.robot.x, scene.robot.y]), 6.0, START);
    let g = view.px(goal);
    canvas.circle(g, (GOAL_RADIUS_M * SCALE) as f32, 1.5, GOAL);
    canvas.cross(g, 7.0, 3.0, GOAL);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_is_drawn_with_its_obstacles_track_and_key() {
        let scene = stereonav_sim::scenes::room();
        let start = [scene.robot.x, scene.robot.y];
        let traj = Trajectory {
            poses: vec![
                [0.0, start[0], start[1], 0.0],
                [1.0, start[0] + 0.5, start[1], 0.0],
                [2.0, start[0] + 1.0, start[1], 0.0],
            ],
            outcome: Some(Outcome::Reached),
            ..Trajectory::default()
        };
        let goal = [start[0] + 1.0, start[1]];
        let canvas = trajectory_picture(&scene, &traj, goal).expect("picture");
        let (lo, hi) = extent(&scene, &traj, goal);
        let view = View {
            x0: lo[0] - MARGIN_M,
            y1: hi[1] + MARGIN_M,
        };
        let at = |p: [f64; 2]| {
            let q = view.px(p);
            canvas.pixel(q[0] as u32, q[1] as u32)
        };
        // The track between the first two poses, a box's centre, the header and the key.
        assert_eq!(at([start[0] + 0.25, start[1]]), Some(TRACK));
        let b = &scene.boxes[0];
        assert_eq!(at(b.center), Some(BOX));
        assert_eq!(canvas.pixel(2, 2), Some(STRIP));
        assert_eq!(canvas.pixel(2, canvas.height() - 2), Some(STRIP));
        assert!(outcome_line(&traj).starts_with("Reached the goal in 2.0 s"));
    }
}
