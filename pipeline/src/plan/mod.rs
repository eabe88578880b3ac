//! Path planning with the unsteady diffusion equation (paper 2.5.2, eq. 8–10; Schmidt &
//! Azarm 1992), sized by Lee's wavefront.
//!
//! 1. Obstacles (cells ≥ 50) are inflated by the robot radius; unknown cells are free unless
//!    configured otherwise.
//! 2. Lee's algorithm (breadth-first wavefront, 8-connected) from the goal tells whether a
//!    path exists and its length L in cells; a second wavefront from the start bounds the
//!    window the diffusion runs on: the cells on some path at most `window_slack`·L long
//!    (the paper's Fig. 8).
//! 3. Eq. 9–10 on the window: `u' = (Σ_neighbours u + u)/(1 + M) − τ·g·u`, the goal held at
//!    1, blocked cells and cells outside the window at 0, K = `iteration_factor`·L
//!    iterations (the paper's 3×). By default it is solved coarse to fine
//!    (`coarse_levels`, see [`field::solve_multilevel`]): on 2×2 and 4×4 blocks first, for
//!    the same diffusion time in a sixteenth of the steps a level, then refined on each
//!    finer grid for [`REFINE_ITERATIONS`]; the coarse field chooses the routes round the
//!    obstacles, the fine one takes their exact edges. About 10× less work than K steps
//!    on the grid at 200 × 200, with paths as long and clearance as large (docs/BENCHMARKS.md).
//! 4. Steepest ascent of u from the start (down Lee's wavefront where no neighbour is
//!    higher, until above the highest such value met), then line-of-sight shortcuts against
//!    the inflated obstacles give the waypoints.
//!
//! The window holds exactly the cells on paths at most `window_slack`·L long (not their
//! bounding box). The field is solved rescaled so that its range fits `f32`, as a separable
//! 3×3 sum in loops the compiler vectorises (see [`field`]); where the ascent meets a cell
//! whose value `f32` lost, it is solved again in `f64`.

use crate::map::{OCCUPIED_THRESHOLD, OccupancyGrid, UNKNOWN};
use serde::{Deserialize, Serialize};

mod field;

/// Errors of the planner: invalid input only ("no path" is a normal answer).
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("planner config {field} = {value} is out of range: {expected}")]
    Config {
        field: &'static str,
        value: f64,
        expected: &'static str,
    },
    #[error("{what} ({x}, {y}) m is not a finite point")]
    Point { what: &'static str, x: f64, y: f64 },
    #[error("planning horizon {metres} m must be a positive number of metres")]
    Horizon { metres: f64 },
    #[error("grid")]
    Grid(#[from] crate::map::MapError),
}

/// Configuration of [`Planner`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlannerConfig {
    /// Robot radius, metres (default: the Nomad Scout, 0.41 m diameter).
    /// In a pipeline config file this is derived (`[robot]`, `max_disparity`): setting it
    /// there is an error.
    #[serde(deserialize_with = "crate::pipeline::derived_field", skip_serializing)]
    pub robot_radius_m: f64,
    /// Diffusion iterations per cell of the Lee path length (the paper: about 3).
    pub iteration_factor: f64,
    /// τ·g of eq. 9: the decay per iteration (0 = pure diffusion).
    pub decay: f64,
    /// Unknown cells (−1) may be driven through.
    pub unknown_is_free: bool,
    /// The window holds the cells on paths up to this factor × the Lee length.
    pub window_slack: f64,
    /// A goal outside the map is approached: the plan leads to the reachable cell nearest
    /// to it (status `toward_goal`) instead of failing with `goal_outside`.
    pub toward_outside_goal: bool,
    /// A goal in the map that is blocked or cannot be reached is approached the same way
    /// (status `toward_goal`) instead of failing with `goal_blocked` / `no_path`. Off by
    /// default: with unknown space planned as free, the reachable cell nearest to a goal
    /// beyond a stair can lie past the stair's unseen side, and a robot sent there drove
    /// along the edge and over it (seen in `tests/closed_loop.rs`).
    pub toward_unreachable_goal: bool,
    /// A smaller inflation radius, metres, tried when the goal cannot be reached with
    /// `robot_radius_m`: a gap narrower than the robot plus its clearance but wider than
    /// the robot is then passed with less clearance. `None`: never.
    /// In a pipeline config file this is derived (`[robot]`, `max_disparity`): setting it
    /// there is an error.
    #[serde(deserialize_with = "crate::pipeline::derived_field", skip_serializing)]
    pub tight_radius_m: Option<f64>,
    /// The route the robot is on (see [`Planner::committed_route`]) is kept while it clears
    /// the obstacles by this radius, metres, less than `robot_radius_m`: hysteresis, so that
    /// the margin a new plan keeps does not by itself make the robot give up its route
    /// at every frame's noise. `None`: by the radius of the last plan. A route planned with
    /// the tight radius is always checked with it.
    /// In a pipeline config file this is derived (`[robot]`): setting it there is an error.
    #[serde(deserialize_with = "crate::pipeline::derived_field", skip_serializing)]
    pub keep_radius_m: Option<f64>,
    /// Coarser grids (2×2 cells each, then 2×2 of those) the field is solved on first, at
    /// most: the coarsest runs eq. 9–10 for as long as the walk needs to cover the same
    /// distances (a sixteenth of the work a level), and each finer one refines what it
    /// diffused for [`REFINE_ITERATIONS`]. Fewer are used where a block would not fit
    /// twice across an inflated obstacle, where the coarsest would run fewer than
    /// [`MIN_COARSE_ITERATIONS`], or where the decay per coarse step would exceed the
    /// update's weight. 0: eq. 9–10 on the grid itself, all K iterations.
    pub coarse_levels: u32,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        Self {
            robot_radius_m: 0.205,
            iteration_factor: 3.0,
            decay: 0.0,
            unknown_is_free: true,
            window_slack: 1.3,
            toward_outside_goal: true,
            toward_unreachable_goal: false,
            tight_radius_m: None,
            keep_radius_m: None,
            coarse_levels: 2,
        }
    }
}

/// Outcome of a planning request (PATH.json `status`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlanStatus {
    Found,
    NoPath,
    /// The start is in an (inflated) obstacle or outside the map.
    StartBlocked,
    GoalBlocked,
    GoalOutside,
    /// The goal is outside the map (or blocked, or unreachable, with
    /// `toward_unreachable_goal`): the path leads to the reachable cell nearest to it.
    TowardGoal,
}

/// A planned path (PATH.json).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Plan {
    pub status: PlanStatus,
    /// Waypoints in the ground frame, metres, start first, goal last.
    pub waypoints_m: Vec<[f64; 2]>,
    pub length_m: f64,
    /// Lee path length, cells (8-connected steps); absent when there is none.
    pub lee_length_cells: Option<u32>,
    pub iterations: u32,
    /// Whether the map it was planned on can be trusted: false when the frame's self-checks
    /// warned that its perception is not to be believed (a weak calibration, a low match
    /// rate, swapped images, implausible geometry); an agent should not drive on it.
    pub trusted: bool,
    pub timing_ms: PlanTiming,
}

/// Milliseconds per planning step.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct PlanTiming {
    pub inflate_ms: f64,
    pub lee_ms: f64,
    pub diffusion_ms: f64,
    pub path_ms: f64,
    pub total_ms: f64,
}

/// Route commitment: a new plan replaces the route the robot is on only when it is
/// shorter by this fraction of the route's remaining length, or by
/// [`ROUTE_SWITCH_MIN_M`], whichever is more. Two routes round a box cost nearly the
/// same, and noise in the memory tips the balance from frame to frame: a robot that took
/// each new one turned back and forth between them.
pub const ROUTE_SWITCH_GAIN: f64 = 0.15;
/// See [`ROUTE_SWITCH_GAIN`], metres.
pub const ROUTE_SWITCH_MIN_M: f64 = 0.3;
/// A route is the robot's only while it is within this of it, metres (the follower's
/// error is a few centimetres).
const ROUTE_NEAR_M: f64 = 0.35;
/// How far a blocked route's corner may move to go on round the same side, metres: a few
/// cells, about the depth noise of an obstacle seen 2 m away by the simulated camera (a
/// pixel of disparity is 0.17 m there).
const ROUTE_REPAIR_M: f64 = 0.25;

/// Unreached cell in a wavefront.
const UNREACHED: u32 = u32::MAX;
/// The 8 neighbours (dc, dr) of a cell.
pub const NEIGHBOURS: [(i32, i32); 8] = [
    (-1, -1),
    (0, -1),
    (1, -1),
    (-1, 0),
    (1, 0),
    (-1, 1),
    (0, 1),
    (1, 1),
];
/// Variance per axis of one step of the 9-point average (offsets −1, 0, 1 alike).
const STEP_VARIANCE: f64 = 2.0 / 3.0;
/// The weight of each of the 9 cells in eq. 9's average: 1/(1 + M), M = 8 neighbours.
const NINE_POINT_WEIGHT: f64 = 1.0 / 9.0;
/// The most coarse levels [`PlannerConfig::coarse_levels`] may ask for: 16 × 16 blocks.
const MAX_COARSE_LEVELS: u32 = 4;
/// Iterations each finer level runs on what the coarser one diffused: enough for the
/// field to take the fine obstacles' edges and the goal's cell (a few cells of diffusion,
/// √(24·2/3) = 4 cells), which is what the ascent and its line-of-sight cuts need; the
/// routes round obstacles were already chosen by the coarse field.
pub const REFINE_ITERATIONS: u32 = 24;
/// The coarsest level runs at least this many iterations, or it is not used: below it
/// the refinements cost as much as what they save.
pub const MIN_COARSE_ITERATIONS: u32 = 32;

/// The planner; buffers grow to the largest grid seen and are reused.
#[derive(Debug, Default)]
pub struct Planner {
    config: PlannerConfig,
    blocked: Vec<bool>,
    from_goal: Vec<u32>,
    from_start: Vec<u32>,
    queue: Vec<u32>,
    /// The field in `f32`, and in `f64` where `f32`'s range did not hold.
    field32: field::Field<f32>,
    field64: field::Field<f64>,
    /// The coarser levels' layouts and fields, finest first.
    coarse32: Vec<(field::Coarse, field::Field<f32>)>,
    coarse64: Vec<(field::Coarse, field::Field<f64>)>,
    /// Over the padded window: wavefront distance to the goal, and the cells the
    /// diffusion updates (reachable, not the goal).
    dist: Vec<u32>,
    active: Vec<bool>,
    /// The rescaling ψ per padded column and row (see [`field`]).
    psi_col: Vec<f64>,
    psi_row: Vec<f64>,
    last: Option<LastField>,
    /// The last request's start, horizon and the radius its plan was made with.
    last_request: Option<LastRequest>,
    /// The obstacles inflated by `keep_radius_m` for the route commitment.
    keep_blocked: Vec<bool>,
    /// Per cell, where it is in the path being cut of its loops (`u32::MAX`: not in it).
    seen: Vec<u32>,
    inflation: InflationScratch,
}

/// The buffers of [`inflate`]: the disc's half-width per row offset, and a row's
/// distances to its nearest obstacle.
#[derive(Debug, Default)]
struct InflationScratch {
    half_width: Vec<u32>,
    nearest: Vec<u32>,
}

/// What [`Planner::committed_route`] needs of the last request.
#[derive(Debug, Clone, Copy)]
struct LastRequest {
    start: [f64; 2],
    horizon_m: Option<f64>,
    radius_m: f64,
}

/// Where the last request's field is.
#[derive(Debug, Clone, Copy)]
struct LastField {
    window: Window,
    goal: usize,
    precision: Precision,
    iterations: u32,
    /// The coarse levels it was solved through.
    levels: usize,
}

/// Which of the planner's fields holds the last solve.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Precision {
    F32,
    F64,
}

/// A rectangle of cells [c0, c1) × [r0, r1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    pub c0: u32,
    pub r0: u32,
    pub c1: u32,
    pub r1: u32,
}

impl Window {
    fn width(&self) -> usize {
        (self.c1 - self.c0) as usize
    }

    fn height(&self) -> usize {
        (self.r1 - self.r0) as usize
    }
}

fn ms(a: std::time::Instant, b: std::time::Instant) -> f64 {
    (b - a).as_secs_f64() * 1e3
}

impl Planner {
    pub fn new(config: PlannerConfig) -> Result<Self, PlanError> {
        let c = &config;
        for (field, v, ok, expected) in [
            (
                "robot_radius_m",
                c.robot_radius_m,
                c.robot_radius_m >= 0.0 && c.robot_radius_m < 10.0,
                "0 to 10 metres",
            ),
            (
                "iteration_factor",
                c.iteration_factor,
                c.iteration_factor >= 1.0 && c.iteration_factor <= 100.0,
                "1 to 100",
            ),
            (
                "decay",
                c.decay,
                c.decay >= 0.0 && c.decay < 0.1,
                "0 to 0.1 per iteration",
            ),
            (
                "coarse_levels",
                f64::from(c.coarse_levels),
                c.coarse_levels <= MAX_COARSE_LEVELS,
                "0 to 4",
            ),
            (
                "window_slack",
                c.window_slack,
                c.window_slack >= 1.0 && c.window_slack <= 10.0,
                "1 to 10",
            ),
            (
                "tight_radius_m",
                c.tight_radius_m.unwrap_or(0.0),
                c.tight_radius_m
                    .is_none_or(|r| r >= 0.0 && r <= c.robot_radius_m),
                "0 to robot_radius_m metres",
            ),
            (
                "keep_radius_m",
                c.keep_radius_m.unwrap_or(0.0),
                c.keep_radius_m
                    .is_none_or(|r| r >= 0.0 && r <= c.robot_radius_m),
                "0 to robot_radius_m metres",
            ),
        ] {
            if !(v.is_finite() && ok) {
                return Err(PlanError::Config {
                    field,
                    value: v,
                    expected,
                });
            }
        }
        Ok(Self {
            config,
            ..Default::default()
        })
    }

    pub fn config(&self) -> &PlannerConfig {
        &self.config
    }

    /// The inflated obstacle mask of the last request, row-major.
    pub fn blocked(&self) -> &[bool] {
        &self.blocked
    }

    /// How many coarse levels the last request's field was solved through
    /// ([`PlannerConfig::coarse_levels`]); `None` when no field was solved.
    pub fn last_coarse_levels(&self) -> Option<usize> {
        self.last.map(|last| last.levels)
    }

    /// The diffusion window and its field, ln u per cell of the window row-major (−∞ where
    /// u = 0), of the last request.
    pub fn last_field(&self) -> Option<(Window, Vec<f64>)> {
        let last = self.last?;
        let (ww, wh) = (last.window.width(), last.window.height());
        let field = (0..wh)
            .flat_map(|y| (0..ww).map(move |x| (x, y)))
            .map(|(x, y)| self.ln_u_local(&last, x, y))
            .collect();
        Some((last.window, field))
    }

    /// Cell (x, y) of the last window: its padded index, its v and the field's ψr.
    fn local_value(&self, last: &LastField, x: usize, y: usize) -> (usize, f64, &[f64]) {
        let k = (y + 1) * field::padded_width(last.window.width()) + x + 1;
        match last.precision {
            Precision::F32 => (k, self.field32.v[k].into(), &self.field32.psi_row),
            Precision::F64 => (k, self.field64.v[k], &self.field64.psi_row),
        }
    }

    /// Whether cell (x, y) of the last window lost its value to the precision: the front
    /// has reached it (it is within the iterations' distance of the goal) but it holds 0
    /// (flushed), or it overflowed.
    fn precision_lost(&self, last: &LastField, x: usize, y: usize) -> bool {
        let (k, v, _) = self.local_value(last, x, y);
        let held = v > 0.0 && v.is_finite();
        !held && self.active[k] && self.dist[k] <= last.iterations
    }

    /// ln u at cell (x, y) of the last window (−∞ where u = 0).
    fn ln_u_local(&self, last: &LastField, x: usize, y: usize) -> f64 {
        let (k, v, psi_row) = self.local_value(last, x, y);
        if v > 0.0 && (self.active[k] || k == last.goal) {
            v.ln() - self.psi_col[x + 1] - psi_row[y + 1]
        } else {
            f64::NEG_INFINITY
        }
    }

    /// Plans from `start` to `goal` (ground frame, metres) on `grid`.
    pub fn plan(
        &mut self,
        grid: &OccupancyGrid,
        start: [f64; 2],
        goal: [f64; 2],
    ) -> Result<Plan, PlanError> {
        self.plan_within(grid, start, goal, None)
    }

    /// Like [`Self::plan`], with the path kept within `horizon_m` metres of the start: cells
    /// further away are not driven through, and a goal beyond is treated as outside the
    /// map. A disc around the robot is the same region whichever way the robot faces,
    /// where the grid (a rectangle in the robot's frame) turns with it.
    pub fn plan_within(
        &mut self,
        grid: &OccupancyGrid,
        start: [f64; 2],
        goal: [f64; 2],
        horizon_m: Option<f64>,
    ) -> Result<Plan, PlanError> {
        grid.validate()?;
        if let Some(r) = horizon_m
            && !(r.is_finite() && r > 0.0)
        {
            return Err(PlanError::Horizon { metres: r });
        }
        for (what, p) in [("start", start), ("goal", goal)] {
            if !(p[0].is_finite() && p[1].is_finite()) {
                return Err(PlanError::Point {
                    what,
                    x: p[0],
                    y: p[1],
                });
            }
        }
        let t0 = std::time::Instant::now();
        self.last = None;
        let (w, h) = (grid.width as usize, grid.height as usize);
        self.obstacles(grid, self.config.robot_radius_m, start, horizon_m);
        self.last_request = Some(LastRequest {
            start,
            horizon_m,
            radius_m: self.config.robot_radius_m,
        });
        let t1 = std::time::Instant::now();
        let mut plan = Plan {
            status: PlanStatus::Found,
            waypoints_m: Vec::new(),
            length_m: 0.0,
            lee_length_cells: None,
            iterations: 0,
            trusted: true,
            timing_ms: PlanTiming {
                inflate_ms: ms(t0, t1),
                ..Default::default()
            },
        };
        let finish = |mut plan: Plan, status: PlanStatus| {
            plan.status = status;
            plan.timing_ms.total_ms = ms(t0, std::time::Instant::now());
            plan
        };
        let beyond_horizon =
            horizon_m.is_some_and(|r| (goal[0] - start[0]).hypot(goal[1] - start[1]) > r);
        let goal_cell = grid.cell_of(goal[0], goal[1]).filter(|_| !beyond_horizon);
        if goal_cell.is_none() && !self.config.toward_outside_goal {
            return Ok(finish(plan, PlanStatus::GoalOutside));
        }
        let Some((sc, sr)) = grid.cell_of(start[0], start[1]) else {
            return Ok(finish(plan, PlanStatus::StartBlocked));
        };
        let mut si = sr as usize * w + sc as usize;
        // A robot that stands inside the inflation (but not in an obstacle) first escapes
        // to the nearest free cell, straight away from it.
        let escaped_from = if self.blocked[si] {
            match self.escape_inflation(grid, si) {
                Some(free) => {
                    let from = (sc, sr);
                    si = free;
                    Some(from)
                }
                None => return Ok(finish(plan, PlanStatus::StartBlocked)),
            }
        } else {
            None
        };
        let (sc, sr) = ((si % w) as u32, (si / w) as u32);
        self.start_wavefront(w, h, si);
        // The goal cell; for a goal outside the map (or, if so configured, one that cannot be
        // reached) the reachable cell nearest to it.
        let inside = goal_cell.map(|(gc, gr)| gr as usize * w + gc as usize);
        let reachable = |p: &Self, gi: usize| !p.blocked[gi] && p.from_start[gi] != UNREACHED;
        // Out of reach with the full clearance: try the tight radius, keep it if it reaches.
        if let (Some(gi), Some(tight)) = (inside, self.config.tight_radius_m)
            && !reachable(self, gi)
        {
            self.reach_from(grid, tight, (start, horizon_m), si);
            if reachable(self, gi) {
                if let Some(req) = self.last_request.as_mut() {
                    req.radius_m = tight;
                }
            } else {
                self.reach_from(grid, self.config.robot_radius_m, (start, horizon_m), si);
            }
        }
        let (gi, goal, status) = match inside {
            Some(gi) if reachable(self, gi) => (gi, goal, PlanStatus::Found),
            Some(gi) if !self.config.toward_unreachable_goal => {
                let status = if self.blocked[gi] {
                    PlanStatus::GoalBlocked
                } else {
                    PlanStatus::NoPath
                };
                return Ok(finish(plan, status));
            }
            _ => match self.nearest_reachable(grid, goal) {
                Some(i) if i != si => (
                    i,
                    grid.centre_of((i % w) as u32, (i / w) as u32),
                    PlanStatus::TowardGoal,
                ),
                _ => return Ok(finish(plan, PlanStatus::NoPath)),
            },
        };
        // Lee wavefronts.
        wavefront(
            &self.blocked,
            w,
            h,
            gi,
            &mut self.from_goal,
            &mut self.queue,
        );
        let lee = self.from_goal[si];
        let t2 = std::time::Instant::now();
        plan.timing_ms.lee_ms = ms(t1, t2);
        if lee == UNREACHED {
            return Ok(finish(plan, PlanStatus::NoPath));
        }
        plan.lee_length_cells = Some(lee);
        let mut cells: Vec<(u32, u32)> = vec![(sc, sr)];
        if si != gi {
            let window = self.window(w, h, lee);
            let iterations = (self.config.iteration_factor * f64::from(lee)).ceil() as u32;
            let radius_cells = self.last_request.map_or(0.0, |r| r.radius_m) / grid.resolution_m;
            let levels = self.coarse_levels(iterations, radius_cells);
            self.diffuse(
                window,
                w,
                (si, gi),
                (Precision::F32, lee, iterations),
                levels,
            );
            let (path, lost) = self.ascend(window, w, si, gi);
            cells = path;
            // The ascent met a cell whose value f32 could not hold: solve again in f64.
            if lost {
                let solve = (Precision::F64, lee, iterations);
                self.diffuse(window, w, (si, gi), solve, levels);
                cells = self.ascend(window, w, si, gi).0;
            }
            self.erase_loops(&mut cells, w);
            plan.iterations = iterations;
            plan.timing_ms.diffusion_ms = ms(t2, std::time::Instant::now());
        }
        if let Some(from) = escaped_from {
            cells.insert(0, from);
        }
        let t4 = std::time::Instant::now();
        plan.waypoints_m = self.waypoints(grid, &cells, start, goal);
        plan.length_m = crate::geometry::polyline_length(&plan.waypoints_m);
        plan.timing_ms.path_ms = ms(t4, std::time::Instant::now());
        Ok(finish(plan, status))
    }

    /// The path's waypoints, metres: the cell path shortened by line-of-sight cuts, with the
    /// exact start and goal at its ends (both lie in their free cells).
    fn waypoints(
        &self,
        grid: &OccupancyGrid,
        cells: &[(u32, u32)],
        start: [f64; 2],
        goal: [f64; 2],
    ) -> Vec<[f64; 2]> {
        let (w, h) = (grid.width as usize, grid.height as usize);
        let mut waypoints: Vec<[f64; 2]> = self
            .shortcut(cells, w, h)
            .iter()
            .map(|&(c, r)| grid.centre_of(c, r))
            .collect();
        if let Some(first) = waypoints.first_mut() {
            *first = start;
        }
        if waypoints.len() == 1 {
            waypoints.push(goal);
        } else if let Some(last) = waypoints.last_mut() {
            *last = goal;
        }
        waypoints
    }

    /// The cell reachable from the start (by the last start wavefront) nearest to `goal`,
    /// the one nearer the start among equals.
    fn nearest_reachable(&self, grid: &OccupancyGrid, goal: [f64; 2]) -> Option<usize> {
        let w = grid.width as usize;
        self.from_start
            .iter()
            .enumerate()
            .filter(|(_, d)| **d != UNREACHED)
            .map(|(i, &d)| {
                let p = grid.centre_of((i % w) as u32, (i / w) as u32);
                ((p[0] - goal[0]).hypot(p[1] - goal[1]), d, i)
            })
            .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
            .map(|(_, _, i)| i)
    }

    /// The nearest cell outside the inflation reachable from `start` without entering an
    /// obstacle cell itself, within the robot radius plus two cells; `None` when the start is
    /// in an obstacle or buried deeper.
    fn escape_inflation(&mut self, grid: &OccupancyGrid, start: usize) -> Option<usize> {
        let (w, h) = (grid.width as usize, grid.height as usize);
        let hard = |i: usize| hard_obstacle(grid.data[i], self.config.unknown_is_free);
        if hard(start) {
            return None;
        }
        let limit = (self.config.robot_radius_m / grid.resolution_m).ceil() as u32 + 2;
        self.from_start.clear();
        self.from_start.resize(w * h, UNREACHED);
        self.queue.clear();
        self.from_start[start] = 0;
        self.queue.push(start as u32);
        let mut head = 0;
        while let Some(&i) = self.queue.get(head) {
            head += 1;
            let i = i as usize;
            if !self.blocked[i] {
                return Some(i);
            }
            let d = self.from_start[i];
            if d >= limit {
                continue;
            }
            let (c, r) = ((i % w) as i64, (i / w) as i64);
            for &(dc, dr) in &NEIGHBOURS {
                let (nc, nr) = (c + i64::from(dc), r + i64::from(dr));
                if nc < 0 || nr < 0 || nc >= w as i64 || nr >= h as i64 {
                    continue;
                }
                let j = nr as usize * w + nc as usize;
                if self.from_start[j] == UNREACHED && !hard(j) {
                    self.from_start[j] = d + 1;
                    self.queue.push(j as u32);
                }
            }
        }
        None
    }

    /// Lee's wavefront from the start cell `si` over the cells not blocked now.
    fn start_wavefront(&mut self, w: usize, h: usize, si: usize) {
        wavefront(
            &self.blocked,
            w,
            h,
            si,
            &mut self.from_start,
            &mut self.queue,
        );
    }

    /// The obstacles inflated by `radius_m` (within the horizon around the start, as
    /// [`Self::obstacles`]), then the start wavefront over what is left free.
    fn reach_from(
        &mut self,
        grid: &OccupancyGrid,
        radius_m: f64,
        (start, horizon_m): ([f64; 2], Option<f64>),
        si: usize,
    ) {
        self.obstacles(grid, radius_m, start, horizon_m);
        self.start_wavefront(grid.width as usize, grid.height as usize, si);
    }

    /// The cells a path may not enter: obstacles inflated by `radius_m`, and with a
    /// horizon the cells beyond it.
    fn obstacles(
        &mut self,
        grid: &OccupancyGrid,
        radius_m: f64,
        start: [f64; 2],
        horizon_m: Option<f64>,
    ) {
        let unknown_is_free = self.config.unknown_is_free;
        obstacles_into(
            (&mut self.blocked, &mut self.inflation),
            grid,
            (radius_m, unknown_is_free),
            start,
            horizon_m,
        );
    }

    /// The longest path, cells, whose cells the window holds.
    fn window_limit(&self, lee: u32) -> u64 {
        (self.config.window_slack * f64::from(lee)).ceil() as u64 + 1
    }

    /// The bounding box of the cells on paths at most `window_slack`·L long, one cell wider.
    fn window(&self, w: usize, h: usize, lee: u32) -> Window {
        let limit = self.window_limit(lee);
        let (mut c0, mut r0, mut c1, mut r1) = (w, h, 0, 0);
        for (i, (&a, &b)) in self.from_goal.iter().zip(&self.from_start).enumerate() {
            if a != UNREACHED && b != UNREACHED && u64::from(a) + u64::from(b) <= limit {
                let (c, r) = (i % w, i / w);
                (c0, r0, c1, r1) = (c0.min(c), r0.min(r), c1.max(c), r1.max(r));
            }
        }
        Window {
            c0: c0.saturating_sub(1) as u32,
            r0: r0.saturating_sub(1) as u32,
            c1: (c1 + 2).min(w) as u32,
            r1: (r1 + 2).min(h) as u32,
        }
    }

    /// How many coarse levels the field of `iterations` iterations is solved on, with
    /// obstacles inflated by `radius_cells` (see [`PlannerConfig::coarse_levels`]).
    fn coarse_levels(&self, iterations: u32, radius_cells: f64) -> usize {
        // An inflated obstacle is at least 2r + 1 cells across; a block of 2^l cells must
        // fit twice, or a wall one block thick would let the field through diagonally.
        let thickness = 2.0 * radius_cells.floor() + 1.0;
        let mut levels = 0;
        while levels < self.config.coarse_levels {
            let block = f64::from(1u32 << (levels + 1));
            let steps = iterations >> (2 * (levels + 1));
            let decay = self.config.decay * block * block;
            if 2.0 * block > thickness
                || steps < MIN_COARSE_ITERATIONS
                || decay >= NINE_POINT_WEIGHT
            {
                break;
            }
            levels += 1;
        }
        levels as usize
    }

    /// How many fine iterations' worth of diffusion a solve through `levels` coarse levels
    /// runs: K, or more where the coarsest level's front (a cell an iteration) would not
    /// cross the window in K/4^l iterations (for l ≥ 2: 3L/4^l coarse iterations against
    /// the window's L/2^l cells and more). A multiple of 4^l, so each level's share is whole.
    fn diffusion_span(&self, lee: u32, iterations: u32, levels: usize) -> u32 {
        if levels == 0 {
            return iterations;
        }
        let block = 1u32 << levels;
        let crossing = (self.window_limit(lee) as u32).div_ceil(block) + 2;
        iterations.div_ceil(block * block).max(crossing) * block * block
    }

    /// Runs eq. 9–10 on the window (see [`field`]) in the given precision, through
    /// `levels` coarser levels.
    fn diffuse(
        &mut self,
        win: Window,
        w: usize,
        (start, goal): (usize, usize),
        (precision, lee, iterations): (Precision, u32, u32),
        levels: usize,
    ) {
        let limit = self.window_limit(lee);
        let (ww, wh) = (win.width(), win.height());
        let (pw, ph) = (field::padded_width(ww), wh + 2);
        let n = pw * ph;
        self.dist.clear();
        self.dist.resize(n, UNREACHED);
        self.active.clear();
        self.active.resize(n, false);
        for y in 0..wh {
            let row = (win.r0 as usize + y) * w + win.c0 as usize;
            for x in 0..ww {
                let d = self.from_goal[row + x];
                let k = (y + 1) * pw + x + 1;
                let s = self.from_start[row + x];
                // Only the cells on paths at most the window's length: every other cell
                // is outside the window (the paper's Fig. 8), its bounding box only holds it.
                if d != UNREACHED && s != UNREACHED && u64::from(d) + u64::from(s) <= limit {
                    self.dist[k] = d;
                    self.active[k] = true;
                }
            }
        }
        let goal_local = (goal / w - win.r0 as usize + 1) * pw + (goal % w - win.c0 as usize + 1);
        self.active[goal_local] = false;
        let span = self.diffusion_span(lee, iterations, levels);
        self.rescaling(win, w, (start, goal), span);
        let layout = field::Layout {
            pw,
            ph,
            active: &self.active,
            dist: &self.dist,
            goal: goal_local,
            psi_col: &self.psi_col,
            psi_row: &self.psi_row,
        };
        let steps = (NINE_POINT_WEIGHT, self.config.decay, span);
        match precision {
            Precision::F32 => {
                self.coarse32.resize_with(levels, Default::default);
                let (field, coarse) = (&mut self.field32, &mut self.coarse32[..]);
                field::solve_multilevel(field, &layout, coarse, steps, REFINE_ITERATIONS);
            }
            Precision::F64 => {
                self.coarse64.resize_with(levels, Default::default);
                let (field, coarse) = (&mut self.field64, &mut self.coarse64[..]);
                field::solve_multilevel(field, &layout, coarse, steps, REFINE_ITERATIONS);
            }
        }
        self.last = Some(LastField {
            window: win,
            goal: goal_local,
            precision,
            iterations,
            levels,
        });
    }

    /// ψ of [`field`] per padded column and row of the window: α = 1/(2·var·K) for the
    /// transient front after K iterations, β = √(9·τg/var) for the steady decay, along the
    /// direction from the goal to the start.
    fn rescaling(&mut self, win: Window, w: usize, (start, goal): (usize, usize), iterations: u32) {
        let alpha = 1.0 / (2.0 * STEP_VARIANCE * f64::from(iterations.max(1)));
        let beta = (self.config.decay * 9.0 / STEP_VARIANCE).sqrt();
        let (gc, gr) = ((goal % w) as f64, (goal / w) as f64);
        let (dc, dr) = ((start % w) as f64 - gc, (start / w) as f64 - gr);
        let norm = dc.hypot(dr).max(1.0);
        let psi = |offset: f64, along: f64| alpha * offset * offset + beta * along / norm * offset;
        self.psi_col.clear();
        self.psi_col.extend(
            (0..field::padded_width(win.width()))
                .map(|x| psi(f64::from(win.c0) + x as f64 - 1.0 - gc, dc)),
        );
        self.psi_row.clear();
        self.psi_row.extend(
            (0..win.height() + 2).map(|y| psi(f64::from(win.r0) + y as f64 - 1.0 - gr, dr)),
        );
    }

    /// Steepest ascent of ln u from the start; falls back to descending the Lee wavefront
    /// where the field is flat (never through a blocked cell either way). Also says
    /// whether it met a cell whose value the precision lost.
    fn ascend(&self, win: Window, w: usize, start: usize, goal: usize) -> (Vec<(u32, u32)>, bool) {
        let (ww, wh) = (win.width(), win.height());
        let lost = std::cell::Cell::new(false);
        let ln_u = |i: usize| -> f64 {
            let (c, r) = (i % w, i / w);
            let (c0, r0) = (win.c0 as usize, win.r0 as usize);
            match self.last {
                Some(last) if c >= c0 && r >= r0 && c < c0 + ww && r < r0 + wh => {
                    let (x, y) = (c - c0, r - r0);
                    if self.precision_lost(&last, x, y) {
                        lost.set(true);
                    }
                    self.ln_u_local(&last, x, y)
                }
                _ => f64::NEG_INFINITY,
            }
        };
        let mut path = vec![((start % w) as u32, (start / w) as u32)];
        let mut cur = start;
        let h = self.blocked.len() / w;
        // Where no neighbour is higher (a local maximum, or a flat stretch where u = 0) the
        // path descends Lee's wavefront until it comes to a cell above the highest such
        // value met; so each climb starts above every earlier one and the path does not go
        // round in a circle, and the wavefront always leads on to the goal.
        let mut ceiling = f64::NEG_INFINITY;
        let mut climbing = true;
        for _ in 0..self.blocked.len() {
            if cur == goal {
                break;
            }
            let here = ln_u(cur);
            let floor = if climbing { here } else { ceiling };
            let mut best: Option<(f64, usize)> = None;
            for j in self.steps_from(cur, w, h) {
                let v = ln_u(j);
                if v > floor && best.is_none_or(|(bv, _)| v > bv) {
                    best = Some((v, j));
                }
            }
            if best.is_none() && climbing {
                ceiling = ceiling.max(here);
                climbing = false;
            }
            let next = match best {
                Some((_, j)) => {
                    climbing = true;
                    Some(j)
                }
                None => self.lee_step(cur, w, h),
            };
            let Some(next) = next else {
                break;
            };
            cur = next;
            path.push(((cur % w) as u32, (cur / w) as u32));
        }
        // Not reached within a step per cell (it cannot be, see above): down the wavefront.
        while cur != goal {
            let Some(next) = self.lee_step(cur, w, h) else {
                break;
            };
            cur = next;
            path.push(((cur % w) as u32, (cur / w) as u32));
        }
        (path, lost.get())
    }

    /// The cells a path may step to from `cur`: not blocked, reached by the goal's
    /// wavefront, and no corner cut.
    fn steps_from(&self, cur: usize, w: usize, h: usize) -> impl Iterator<Item = usize> + '_ {
        let (c, r) = ((cur % w) as i64, (cur / w) as i64);
        NEIGHBOURS.iter().filter_map(move |&(dc, dr)| {
            let (nc, nr) = (c + i64::from(dc), r + i64::from(dr));
            if nc < 0 || nr < 0 || nc >= w as i64 || nr >= h as i64 {
                return None;
            }
            let j = nr as usize * w + nc as usize;
            let open = !self.blocked[j]
                && self.from_goal[j] != UNREACHED
                && step_clear(&self.blocked, w, c, r, i64::from(dc), i64::from(dr));
            open.then_some(j)
        })
    }

    /// The step down Lee's wavefront from `cur` (the first of the nearest to the goal).
    fn lee_step(&self, cur: usize, w: usize, h: usize) -> Option<usize> {
        self.steps_from(cur, w, h)
            .filter(|&j| self.from_goal[j] < self.from_goal[cur])
            .min_by_key(|&j| self.from_goal[j])
    }

    /// `path` with every loop cut out: where a cell comes again, the cells between are
    /// dropped (a descent down the wavefront may cross the cells of an earlier one).
    fn erase_loops(&mut self, path: &mut Vec<(u32, u32)>, w: usize) {
        self.seen.clear();
        self.seen.resize(self.blocked.len(), u32::MAX);
        let mut kept = 0;
        for i in 0..path.len() {
            let cell = path[i];
            let k = cell.1 as usize * w + cell.0 as usize;
            match self.seen[k] {
                u32::MAX => {
                    self.seen[k] = kept as u32;
                    path[kept] = cell;
                    kept += 1;
                }
                at => {
                    for &(c, r) in &path[at as usize + 1..kept] {
                        self.seen[r as usize * w + c as usize] = u32::MAX;
                    }
                    kept = at as usize + 1;
                }
            }
        }
        path.truncate(kept);
    }

    /// Keeps the cells of `path` needed for straight, collision-free segments between them.
    fn shortcut(&self, path: &[(u32, u32)], w: usize, h: usize) -> Vec<(u32, u32)> {
        let Some(&first) = path.first() else {
            return Vec::new();
        };
        let mut out = vec![first];
        let mut i = 0;
        while i + 1 < path.len() {
            // The farthest cell visible from path[i].
            let mut j = path.len() - 1;
            while j > i + 1 && !self.line_free(path[i], path[j], w, h) {
                j -= 1;
            }
            out.push(path[j]);
            i = j;
        }
        out
    }

    /// The rest of the route the robot was on (`previous`, in this request's frame),
    /// from the point of it nearest to `start`, when it still leads where `plan` leads and
    /// is free of the last request's obstacles inflated by `keep_radius_m` (or by the
    /// radius of its plan) or can be repaired on the same side (see
    /// [`Self::repaired_route`]), and `plan` is not clearly shorter (see
    /// [`ROUTE_SWITCH_GAIN`]), with its length in metres; `None` when `plan` should be
    /// taken. Call it after planning `plan`: it reads that plan's field.
    pub fn committed_route(
        &mut self,
        grid: &OccupancyGrid,
        start: [f64; 2],
        previous: &[[f64; 2]],
        plan: &Plan,
    ) -> Option<(Vec<[f64; 2]>, f64)> {
        if !matches!(plan.status, PlanStatus::Found | PlanStatus::TowardGoal) || previous.len() < 2
        {
            return None;
        }
        let (end, prev_end) = (plan.waypoints_m.last()?, previous.last()?);
        if (end[0] - prev_end[0]).hypot(end[1] - prev_end[1]) > grid.resolution_m * 2.0 {
            return None;
        }
        let (segment, nearest, off) = nearest_on_polyline(previous, start)?;
        if off > ROUTE_NEAR_M {
            return None;
        }
        let mut route = Vec::with_capacity(previous.len() - segment + 1);
        route.push(start);
        route.push(nearest);
        route.extend_from_slice(&previous[segment + 1..]);
        route.dedup_by(|a, b| (a[0] - b[0]).hypot(a[1] - b[1]) < 1e-9);
        if let Some(leg) = self.first_blocked_leg(grid, &route)? {
            route = self.repaired_route(grid, &route, leg, *end)?;
        }
        let length = crate::geometry::polyline_length(&route);
        let saving = length - plan.length_m;
        (saving < (ROUTE_SWITCH_GAIN * length).max(ROUTE_SWITCH_MIN_M)).then_some((route, length))
    }

    /// The first leg of `route` (metres, the robot at its start) that crosses the obstacles
    /// a kept route is checked against (see [`Self::keep_mask`]); `Ok(None)` when every leg
    /// is free, `None` when a point is off the grid.
    fn first_blocked_leg(
        &mut self,
        grid: &OccupancyGrid,
        route: &[[f64; 2]],
    ) -> Option<Option<usize>> {
        let (w, h) = (grid.width as usize, grid.height as usize);
        let blocked = self.keep_mask(grid);
        let start = route.first()?;
        let start_cell = grid.cell_of(start[0], start[1])?;
        let start_free = !blocked[start_cell.1 as usize * w + start_cell.0 as usize];
        for (k, pair) in route.windows(2).enumerate() {
            // A robot standing in the inflation (escaping it) may not have a free first leg.
            if k == 0 && !start_free {
                continue;
            }
            let a = grid.cell_of(pair[0][0], pair[0][1])?;
            let b = grid.cell_of(pair[1][0], pair[1][1])?;
            if !line_free_on(blocked, a, b, w, h) {
                return Some(Some(k));
            }
        }
        Some(None)
    }

    /// The route on the same side of the obstacles as `route`, whose leg `leg` is now
    /// blocked (the obstacles beside it seen larger, or moved by the memory's noise): the
    /// route up to its last point before the leg that is free with the last plan's radius,
    /// then the point nearest the next one that is free too and in sight, then the last
    /// field's ascent from there to `goal` (the last plan's end). Without it, a route round a box lost to one frame's noise gave way
    /// to the plan of the moment, as often on the other side as on the same: the robot
    /// turned back and forth (18 switches of side in 91 paths round the clutter's middle
    /// box on a slow machine). `None` when the leg ends at the goal, or no such point is
    /// within [`ROUTE_REPAIR_M`] of its end.
    fn repaired_route(
        &self,
        grid: &OccupancyGrid,
        route: &[[f64; 2]],
        leg: usize,
        goal: [f64; 2],
    ) -> Option<Vec<[f64; 2]>> {
        if leg + 2 >= route.len() {
            return None;
        }
        let (w, h) = (grid.width as usize, grid.height as usize);
        let free = |p: [f64; 2]| {
            grid.cell_of(p[0], p[1])
                .filter(|&(c, r)| !self.blocked[r as usize * w + c as usize])
        };
        // The route is kept up to its last point before the leg that is free with the full
        // radius (a corner only the keep radius cleared moves too).
        let (kept, anchor) = (0..=leg)
            .rev()
            .find_map(|j| free(route[j]).map(|a| (j, a)))?;
        let goal_cell = grid.cell_of(goal[0], goal[1])?;
        let gi = goal_cell.1 as usize * w + goal_cell.0 as usize;
        let via = self.free_point_near(grid, anchor, route[kept + 1])?;
        let cells = self.ascend(self.last?.window, w, via, gi).0;
        if cells.last() != Some(&goal_cell) {
            return None;
        }
        let mut repaired = route[..=kept].to_vec();
        repaired.extend(
            self.shortcut(&cells, w, h)
                .iter()
                .map(|&(c, r)| grid.centre_of(c, r)),
        );
        if let Some(last) = repaired.last_mut() {
            *last = goal;
        }
        Some(repaired)
    }

    /// The cell nearest to `target` (metres) within [`ROUTE_REPAIR_M`] that is free with
    /// the last plan's radius, reaches the goal by its wavefront and is in sight of
    /// `anchor`, as a grid index.
    fn free_point_near(
        &self,
        grid: &OccupancyGrid,
        anchor: (u32, u32),
        target: [f64; 2],
    ) -> Option<usize> {
        let (w, h) = (grid.width as usize, grid.height as usize);
        let reach = (ROUTE_REPAIR_M / grid.resolution_m).ceil() as i64;
        let (tc, tr) = (
            ((target[0] - grid.origin_m[0]) / grid.resolution_m).floor() as i64,
            ((target[1] - grid.origin_m[1]) / grid.resolution_m).floor() as i64,
        );
        let rows = (tr - reach).max(0)..=(tr + reach).min(h as i64 - 1);
        rows.flat_map(|r| {
            ((tc - reach).max(0)..=(tc + reach).min(w as i64 - 1)).map(move |c| (c, r))
        })
        .map(|(c, r)| (c as u32, r as u32))
        .filter(|&(c, r)| {
            let i = r as usize * w + c as usize;
            !self.blocked[i] && self.from_goal[i] != UNREACHED
        })
        .map(|(c, r)| {
            let p = grid.centre_of(c, r);
            ((p[0] - target[0]).hypot(p[1] - target[1]), (c, r))
        })
        .filter(|&(d, cell)| d <= ROUTE_REPAIR_M && self.line_free(anchor, cell, w, h))
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, (c, r))| r as usize * w + c as usize)
    }

    /// The obstacles a kept route is checked against: inflated by `keep_radius_m` when the
    /// last plan was made with the full radius, else the last plan's.
    fn keep_mask(&mut self, grid: &OccupancyGrid) -> &[bool] {
        match (self.config.keep_radius_m, self.last_request) {
            (Some(keep), Some(req)) if req.radius_m == self.config.robot_radius_m => {
                let unknown_is_free = self.config.unknown_is_free;
                obstacles_into(
                    (&mut self.keep_blocked, &mut self.inflation),
                    grid,
                    (keep, unknown_is_free),
                    req.start,
                    req.horizon_m,
                );
                &self.keep_blocked
            }
            _ => &self.blocked,
        }
    }

    /// Whether the segment between two cell centres crosses only free cells of the last
    /// request's obstacles (see [`line_free_on`]).
    pub fn line_free(&self, a: (u32, u32), b: (u32, u32), w: usize, h: usize) -> bool {
        line_free_on(&self.blocked, a, b, w, h)
    }
}

/// Whether the segment between two cell centres crosses only cells free in `blocked`: a grid
/// traversal (Amanatides & Woo) visits every cell the segment touches; through an exact
/// corner both side cells must be free.
fn line_free_on(blocked: &[bool], a: (u32, u32), b: (u32, u32), w: usize, h: usize) -> bool {
    /// Crossings closer than this (in units of the segment) count as one corner.
    const CORNER_EPS: f64 = 1e-9;
    let free = |c: i64, r: i64| {
        c >= 0
            && r >= 0
            && (c as usize) < w
            && (r as usize) < h
            && !blocked[r as usize * w + c as usize]
    };
    let (mut c, mut r) = (i64::from(a.0), i64::from(a.1));
    let (tc, tr) = (i64::from(b.0), i64::from(b.1));
    let (dx, dy) = ((tc - c) as f64, (tr - r) as f64);
    let (sx, sy) = (dx.signum() as i64, dy.signum() as i64);
    // From a cell centre the first boundary is half a cell away.
    let (delta_x, delta_y) = (
        if dx != 0.0 {
            1.0 / dx.abs()
        } else {
            f64::INFINITY
        },
        if dy != 0.0 {
            1.0 / dy.abs()
        } else {
            f64::INFINITY
        },
    );
    let (mut tx, mut ty) = (0.5 * delta_x, 0.5 * delta_y);
    if !free(c, r) {
        return false;
    }
    while (c, r) != (tc, tr) {
        if (tx - ty).abs() < CORNER_EPS {
            if !free(c + sx, r) || !free(c, r + sy) {
                return false;
            }
            c += sx;
            r += sy;
            tx += delta_x;
            ty += delta_y;
        } else if tx < ty {
            c += sx;
            tx += delta_x;
        } else {
            r += sy;
            ty += delta_y;
        }
        if !free(c, r) {
            return false;
        }
    }
    true
}

/// The point of the polyline nearest to `p`: the index of its segment, the point and its
/// distance from `p`.
fn nearest_on_polyline(line: &[[f64; 2]], p: [f64; 2]) -> Option<(usize, [f64; 2], f64)> {
    line.windows(2)
        .enumerate()
        .map(|(i, s)| {
            let q = crate::geometry::nearest_on_segment(p, s[0], s[1]);
            (i, q, (q[0] - p[0]).hypot(q[1] - p[1]))
        })
        .min_by(|x, y| x.2.total_cmp(&y.2))
}

/// Whether the move from (c, r) by (dc, dr) stays clear: a diagonal step needs both cells
/// beside it free, so a path never squeezes between two obstacles that touch at a corner.
#[inline]
fn step_clear(blocked: &[bool], w: usize, c: i64, r: i64, dc: i64, dr: i64) -> bool {
    dc == 0
        || dr == 0
        || (!blocked[r as usize * w + (c + dc) as usize]
            && !blocked[(r + dr) as usize * w + c as usize])
}

/// Breadth-first wavefront (Lee) over free cells, 8-connected, unit steps.
fn wavefront(
    blocked: &[bool],
    w: usize,
    h: usize,
    from: usize,
    dist: &mut Vec<u32>,
    queue: &mut Vec<u32>,
) {
    dist.clear();
    dist.resize(w * h, UNREACHED);
    // Breadth first: each cell is queued once, so the queue is a list read from the front,
    // written without branches (a cell's slot is taken only when it is new; one slot more
    // than cells for the write after the last).
    queue.clear();
    queue.resize(w * h + 1, 0);
    dist[from] = 0;
    queue[0] = from as u32;
    let (mut head, mut len) = (0, 1);
    let offsets = NEIGHBOURS.map(|(dc, dr)| (dc as isize, dr as isize * w as isize));
    while head < len {
        let i = queue[head] as usize;
        head += 1;
        let (c, r) = (i % w, i / w);
        let next = dist[i] + 1;
        if c > 0 && r > 0 && c + 1 < w && r + 1 < h {
            for &(dc, dr) in &offsets {
                let j = (i as isize + dr + dc) as usize;
                // A diagonal step does not cut the corner of a blocked cell.
                let corner = dc != 0
                    && dr != 0
                    && (blocked[(i as isize + dc) as usize] | blocked[(i as isize + dr) as usize]);
                let new = (dist[j] == UNREACHED) & !blocked[j] & !corner;
                queue[len] = j as u32;
                len += usize::from(new);
                dist[j] = if new { next } else { dist[j] };
            }
            continue;
        }
        for &(dc, dr) in &NEIGHBOURS {
            let (nc, nr) = (c as i64 + i64::from(dc), r as i64 + i64::from(dr));
            if nc < 0 || nr < 0 || nc >= w as i64 || nr >= h as i64 {
                continue;
            }
            let j = nr as usize * w + nc as usize;
            if dist[j] == UNREACHED
                && !blocked[j]
                && step_clear(blocked, w, c as i64, r as i64, i64::from(dc), i64::from(dr))
            {
                dist[j] = next;
                queue[len] = j as u32;
                len += 1;
            }
        }
    }
}

/// Into `blocked`: the cells within `radius_m` of an obstacle (and unknown cells, unless
/// `unknown_is_free`), and with a horizon the cells beyond `horizon_m` from `start`.
fn obstacles_into(
    (blocked, scratch): (&mut Vec<bool>, &mut InflationScratch),
    grid: &OccupancyGrid,
    (radius_m, unknown_is_free): (f64, bool),
    start: [f64; 2],
    horizon_m: Option<f64>,
) {
    inflate((blocked, scratch), grid, radius_m, unknown_is_free);
    if let Some(r) = horizon_m {
        block_beyond(blocked, grid, start, r);
    }
}

/// Marks as blocked every cell whose centre is within `radius_m` of an obstacle cell's
/// centre (unknown cells are obstacles unless `unknown_is_free`): the
/// disc is a half-width per row offset (the largest `dc` with dc² + dr² ≤ r², in cells),
/// and a cell is within half-width k of an obstacle of a row when the row's nearest
/// obstacle is at most k columns away; so each row's column distances are found once
/// (two passes) and compared for each row offset, O(cells · diameter).
fn inflate(
    (blocked, scratch): (&mut Vec<bool>, &mut InflationScratch),
    grid: &OccupancyGrid,
    radius_m: f64,
    unknown_is_free: bool,
) {
    let (w, h) = (grid.width as usize, grid.height as usize);
    blocked.clear();
    blocked.resize(w * h, false);
    let rad = radius_m / grid.resolution_m;
    let r2 = rad * rad;
    let reach = rad.floor() as usize;
    let InflationScratch {
        half_width,
        nearest,
    } = scratch;
    half_width.clear();
    half_width.extend((0..=reach).map(|dr| {
        let fits = |dc: usize| ((dc * dc + dr * dr) as f64) <= r2;
        (0..=reach).take_while(|&dc| fits(dc)).count() as u32 - 1
    }));
    nearest.clear();
    nearest.resize(w, u32::MAX);
    for source in 0..h {
        let row = &grid.data[source * w..(source + 1) * w];
        if !row_distances(row, unknown_is_free, nearest) {
            continue;
        }
        let rows = source.saturating_sub(reach)..(source + reach + 1).min(h);
        for target in rows {
            let k = half_width[source.abs_diff(target)];
            for (b, &d) in blocked[target * w..(target + 1) * w]
                .iter_mut()
                .zip(nearest.iter())
            {
                *b |= d <= k;
            }
        }
    }
}

/// Whether a grid value is an obstacle the robot keeps its radius from: occupied, or
/// unknown unless `unknown_is_free`.
fn hard_obstacle(v: i8, unknown_is_free: bool) -> bool {
    v >= OCCUPIED_THRESHOLD || (v == UNKNOWN && !unknown_is_free)
}

/// Per column, the distance in columns to the row's nearest obstacle cell (`u32::MAX`
/// when the row has none); false when it has none.
fn row_distances(row: &[i8], unknown_is_free: bool, nearest: &mut [u32]) -> bool {
    let obstacle = |v: i8| hard_obstacle(v, unknown_is_free);
    let mut last = None;
    for (c, (&v, d)) in row.iter().zip(nearest.iter_mut()).enumerate() {
        if obstacle(v) {
            last = Some(c);
        }
        *d = last.map_or(u32::MAX, |l| (c - l) as u32);
    }
    if last.is_none() {
        return false;
    }
    let mut next = None;
    for (c, (&v, d)) in row.iter().zip(nearest.iter_mut()).enumerate().rev() {
        if obstacle(v) {
            next = Some(c);
        }
        if let Some(n) = next {
            *d = (*d).min((n - c) as u32);
        }
    }
    true
}

/// Blocks the cells whose centres lie more than `radius_m` from `start`.
fn block_beyond(blocked: &mut [bool], grid: &OccupancyGrid, start: [f64; 2], radius_m: f64) {
    let w = grid.width as usize;
    let r2 = radius_m * radius_m;
    for (i, b) in blocked.iter_mut().enumerate() {
        let p = grid.centre_of((i % w) as u32, (i / w) as u32);
        let (dx, dy) = (p[0] - start[0], p[1] - start[1]);
        if dx * dx + dy * dy > r2 {
            *b = true;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::{FREE, OCCUPIED};

    type TestResult = Result<(), Box<dyn std::error::Error>>;

    /// A 48 × 40 room with three boxes and a wall with a gap.
    fn room() -> Result<OccupancyGrid, Box<dyn std::error::Error>> {
        let mut g = OccupancyGrid::filled(0.05, [0.0, 0.0], 48, 40, FREE)?;
        for (c0, r0, c1, r1) in [
            (10, 5, 16, 12),
            (25, 20, 31, 34),
            (36, 4, 40, 9),
            (20, 0, 22, 14),
        ] {
            for r in r0..r1 {
                for c in c0..c1 {
                    g.set(c, r, OCCUPIED);
                }
            }
        }
        Ok(g)
    }

    /// ln u by eq. 9–10 as written, in f64 without rescaling, on the planner's last active
    /// cells (the iterations are few enough for f64's range).
    fn reference(p: &Planner, b: f64) -> Option<Vec<f64>> {
        let last = p.last?;
        let (pw, ph) = (
            field::padded_width(last.window.width()),
            last.window.height() + 2,
        );
        let mut u = vec![0.0; pw * ph];
        u[last.goal] = 1.0;
        for _ in 0..last.iterations {
            let mut next = u.clone();
            for y in 1..ph - 1 {
                for x in 1..pw - 1 {
                    let k = y * pw + x;
                    if !p.active[k] {
                        continue;
                    }
                    let sum: f64 = (y - 1..=y + 1)
                        .flat_map(|yy| (x - 1..=x + 1).map(move |xx| yy * pw + xx))
                        .map(|j| u[j])
                        .sum();
                    next[k] = sum / 9.0 - b * u[k];
                }
            }
            u = next;
        }
        let ww = last.window.width();
        Some(
            (0..last.window.height())
                .flat_map(|y| (0..ww).map(move |x| (y + 1) * pw + x + 1))
                .map(|k| {
                    if u[k] > 0.0 {
                        u[k].ln()
                    } else {
                        f64::NEG_INFINITY
                    }
                })
                .collect(),
        )
    }

    /// The rescaled, separable, span-limited, renormalised field is eq. 9–10's, in f32 and
    /// in f64, with and without decay.
    #[test]
    fn the_field_is_eq_9_10() -> TestResult {
        let g = room()?;
        for decay in [0.0, 0.002] {
            let mut p = Planner::new(PlannerConfig {
                decay,
                coarse_levels: 0,
                ..Default::default()
            })?;
            let plan = p.plan(&g, g.centre_of(3, 3), g.centre_of(44, 36))?;
            assert_eq!(plan.status, PlanStatus::Found);
            assert!(plan.iterations > 100, "{} iterations", plan.iterations);
            let want = reference(&p, decay).ok_or("no field")?;
            for precision in [Precision::F32, Precision::F64] {
                if precision == Precision::F64 {
                    // Solve it again in f64.
                    let lee = plan.lee_length_cells.ok_or("no Lee length")?;
                    let w = g.width as usize;
                    let win = p.last.ok_or("no field")?.window;
                    let (si, gi) = (3 * w + 3, 36 * w + 44);
                    p.diffuse(win, w, (si, gi), (Precision::F64, lee, plan.iterations), 0);
                }
                assert_eq!(p.last.ok_or("no field")?.precision, precision);
                let (_, got) = p.last_field().ok_or("no field")?;
                let mut compared = 0;
                for (k, (&g, &w)) in got.iter().zip(&want).enumerate() {
                    if w.is_finite() {
                        // f32 keeps about 7 digits per value and the sum rounds each step.
                        let tol = if precision == Precision::F32 {
                            1e-3
                        } else {
                            1e-9
                        };
                        assert!(
                            (g - w).abs() <= tol * w.abs().max(1.0),
                            "decay {decay}, {precision:?}, cell {k}: ln u {g} vs {w}"
                        );
                        compared += 1;
                    } else {
                        assert_eq!(g, f64::NEG_INFINITY, "cell {k}");
                    }
                }
                assert!(compared > 500, "{compared} cells compared");
            }
        }
        Ok(())
    }

    /// The room planned from cell (3, 3) to (44, 36): the planner, the grid's width, the
    /// start's and the goal's cells, and the field's place.
    type PlannedRoom = (Planner, usize, (usize, usize), LastField);

    fn planned_room() -> Result<PlannedRoom, Box<dyn std::error::Error>> {
        let g = room()?;
        let mut p = Planner::new(PlannerConfig::default())?;
        let plan = p.plan(&g, g.centre_of(3, 3), g.centre_of(44, 36))?;
        assert_eq!(plan.status, PlanStatus::Found);
        let w = g.width as usize;
        let last = p.last.ok_or("no field")?;
        Ok((p, w, (3 * w + 3, 36 * w + 44), last))
    }

    /// A cell on the ascent whose f32 value was flushed to 0 is reported, so the field is
    /// solved again in f64.
    #[test]
    fn the_ascent_reports_a_value_the_precision_lost() -> TestResult {
        let (mut p, w, (si, gi), last) = planned_room()?;
        assert_eq!(last.precision, Precision::F32);
        let (cells, lost) = p.ascend(last.window, w, si, gi);
        assert!(!lost);
        // Zero the field at the path's third cell, as a flush would.
        let (c, r) = cells[2];
        let pw = field::padded_width(last.window.width());
        let k = (r - last.window.r0 + 1) as usize * pw + (c - last.window.c0 + 1) as usize;
        p.field32.v[k] = 0.0;
        assert!(p.ascend(last.window, w, si, gi).1);
        Ok(())
    }

    /// The route commitment's hysteresis: a route that clears a box by more than
    /// `keep_radius_m` but less than the full radius is kept as it is; without a keep
    /// radius its corners are moved clear of the box.
    #[test]
    fn a_route_is_kept_while_it_clears_the_keep_radius() -> TestResult {
        let mut g = OccupancyGrid::filled(0.05, [0.0, 0.0], 60, 40, FREE)?;
        for r in 0..16 {
            for c in 28..32 {
                g.set(c, r, OCCUPIED);
            }
        }
        let (start, goal) = (g.centre_of(5, 28), g.centre_of(55, 28));
        // A route passing 7 cells (0.35 m) above the box's top row: inside the full radius
        // (7.5 cells), outside the keep radius (6.5 cells).
        let previous = [start, g.centre_of(20, 22), g.centre_of(40, 22), goal];
        let mut kept = Vec::new();
        for keep_radius_m in [Some(0.325), None] {
            let mut p = Planner::new(PlannerConfig {
                robot_radius_m: 0.375,
                keep_radius_m,
                ..Default::default()
            })?;
            let plan = p.plan(&g, start, goal)?;
            assert_eq!(plan.status, PlanStatus::Found);
            let (route, _) = p
                .committed_route(&g, start, &previous, &plan)
                .ok_or("route given up")?;
            kept.push(route == previous);
        }
        assert_eq!(
            kept,
            [true, false],
            "kept as it is with a keep radius, without"
        );
        Ok(())
    }

    /// A route round one side of a box whose corner is now blocked (the box seen larger)
    /// goes on round the same side, though the plan of the moment goes round the other
    /// (a little shorter, not by enough to switch); with that side closed, the plan is
    /// taken.
    #[test]
    fn a_blocked_route_is_repaired_on_its_side() -> TestResult {
        let box_rows = |top: u32| -> Result<OccupancyGrid, Box<dyn std::error::Error>> {
            let mut g = OccupancyGrid::filled(0.05, [0.0, 0.0], 80, 60, FREE)?;
            for r in 24..top {
                for c in 36..44 {
                    g.set(c, r, OCCUPIED);
                }
            }
            Ok(g)
        };
        let config = PlannerConfig {
            robot_radius_m: 0.2,
            keep_radius_m: Some(0.18),
            ..Default::default()
        };
        // The box's rows 24..38 (centre row 31 against the robot's 30: the way below is
        // a cell shorter); the route was planned above it when it looked to end at row 35.
        let g = box_rows(38)?;
        let (start, goal) = (g.centre_of(5, 30), g.centre_of(75, 30));
        let previous = [start, g.centre_of(33, 39), g.centre_of(47, 39), goal];
        let mut p = Planner::new(config.clone())?;
        let plan = p.plan(&g, start, goal)?;
        assert_eq!(plan.status, PlanStatus::Found);
        let below = |route: &[[f64; 2]]| route.iter().any(|q| q[1] < g.centre_of(0, 24)[1]);
        assert!(below(&plan.waypoints_m), "{:?}", plan.waypoints_m);
        let (route, length) = p
            .committed_route(&g, start, &previous, &plan)
            .ok_or("route given up")?;
        assert!(!below(&route), "{route:?}");
        assert_ne!(route, previous);
        // Every leg clears the box by the full radius now (the old corners did not).
        let cell = |q: &[f64; 2]| g.cell_of(q[0], q[1]).ok_or("off the grid");
        let (w, h) = (g.width as usize, g.height as usize);
        let free_legs = |route: &[[f64; 2]]| -> Result<bool, &str> {
            for leg in route.windows(2) {
                if !p.line_free(cell(&leg[0])?, cell(&leg[1])?, w, h) {
                    return Ok(false);
                }
            }
            Ok(true)
        };
        assert!(free_legs(&route)?, "{route:?}");
        assert!(!free_legs(&previous)?);
        assert!((length - crate::geometry::polyline_length(&route)).abs() < 1e-9);
        // Grown to the grid's edge: no way round above is left, the plan is taken.
        let g = box_rows(60)?;
        let mut p = Planner::new(config)?;
        let plan = p.plan(&g, start, goal)?;
        assert!(p.committed_route(&g, start, &previous, &plan).is_none());
        Ok(())
    }

    /// A small xorshift for the tests' random masks and maps.
    fn xorshift(state: &mut u64) -> u64 {
        *state ^= *state << 13;
        *state ^= *state >> 7;
        *state ^= *state << 17;
        *state
    }

    /// The row-distance inflation blocks exactly the cells within the radius of an obstacle
    /// cell (unknown ones too where they are not free), for radii below, at and between
    /// whole cells.
    #[test]
    fn inflation_is_the_disc_round_every_obstacle_cell() -> TestResult {
        let mut state = 0x9e37_79b9_7f4a_7c15;
        let (w, h) = (37u32, 23u32);
        let mut g = OccupancyGrid::filled(0.05, [0.0, 0.0], w, h, FREE)?;
        for _ in 0..25 {
            let (c, r) = (xorshift(&mut state) % 37, xorshift(&mut state) % 23);
            let value = if xorshift(&mut state).is_multiple_of(3) {
                UNKNOWN
            } else {
                OCCUPIED
            };
            g.set(c as u32, r as u32, value);
        }
        let mut scratch = InflationScratch::default();
        let mut blocked = Vec::new();
        for radius in [0.0, 0.03, 0.05, 0.12, 0.205, 0.5] {
            for unknown_is_free in [true, false] {
                inflate((&mut blocked, &mut scratch), &g, radius, unknown_is_free);
                let rad = radius / 0.05;
                for (i, &got) in blocked.iter().enumerate() {
                    let (c, r) = ((i % w as usize) as i64, (i / w as usize) as i64);
                    let want = g.data.iter().enumerate().any(|(j, &v)| {
                        let hard = v >= OCCUPIED_THRESHOLD || (v == UNKNOWN && !unknown_is_free);
                        let (cc, rr) = ((j % w as usize) as i64, (j / w as usize) as i64);
                        hard && (((cc - c).pow(2) + (rr - r).pow(2)) as f64) <= rad * rad
                    });
                    assert_eq!(
                        got, want,
                        "radius {radius}, unknown free {unknown_is_free}, cell {i}"
                    );
                }
            }
        }
        Ok(())
    }

    /// The branch-free wavefront gives a plain breadth-first search's distances, with no
    /// corner of a blocked cell cut, on masks with blocked cells at the borders too.
    #[test]
    fn the_wavefront_is_a_breadth_first_search() {
        let mut state = 0x2545_f491_4f6c_dd1d;
        let (w, h) = (29usize, 17usize);
        let mut dist = Vec::new();
        let mut queue = Vec::new();
        for round in 0..20 {
            let blocked: Vec<bool> = (0..w * h)
                .map(|_| xorshift(&mut state).is_multiple_of(4))
                .collect();
            let from = (xorshift(&mut state) as usize) % (w * h);
            wavefront(&blocked, w, h, from, &mut dist, &mut queue);
            let mut want = vec![UNREACHED; w * h];
            let mut fifo = std::collections::VecDeque::from([from]);
            want[from] = 0;
            while let Some(i) = fifo.pop_front() {
                let (c, r) = ((i % w) as i64, (i / w) as i64);
                for (dc, dr) in NEIGHBOURS {
                    let (nc, nr) = (c + i64::from(dc), r + i64::from(dr));
                    if nc < 0 || nr < 0 || nc >= w as i64 || nr >= h as i64 {
                        continue;
                    }
                    let j = nr as usize * w + nc as usize;
                    let corner = dc != 0
                        && dr != 0
                        && (blocked[r as usize * w + nc as usize]
                            || blocked[nr as usize * w + c as usize]);
                    if want[j] == UNREACHED && !blocked[j] && !corner {
                        want[j] = want[i] + 1;
                        fifo.push_back(j);
                    }
                }
            }
            assert_eq!(dist, want, "round {round}");
        }
    }

    /// Where the field has a false peak (a local maximum the path climbs to), the path
    /// goes on down the wavefront to the goal, through free cells without a loop, where it
    /// used to turn between the peak and the next cell down until it gave up short of the goal.
    #[test]
    fn the_ascent_goes_on_past_a_false_peak() -> TestResult {
        let (mut p, w, (si, gi), last) = planned_room()?;
        let (cells, _) = p.ascend(last.window, w, si, gi);
        // Raise the field at the path's sixth cell far above the goal's.
        let (c, r) = cells[5];
        let pw = field::padded_width(last.window.width());
        let k = (r - last.window.r0 + 1) as usize * pw + (c - last.window.c0 + 1) as usize;
        match last.precision {
            Precision::F32 => p.field32.v[k] = 1e30,
            Precision::F64 => p.field64.v[k] = 1e30,
        }
        let (mut path, _) = p.ascend(last.window, w, si, gi);
        assert!(path.contains(&(c, r)), "the path climbs to the peak");
        assert_eq!(path.last(), Some(&(44, 36)), "the path ends at the goal");
        assert!(path.len() < 200, "{} cells", path.len());
        let before = path.len();
        p.erase_loops(&mut path, w);
        assert_eq!(path.len(), before, "no cell twice");
        for step in path.windows(2) {
            let ((c0, r0), (c1, r1)) = (step[0], step[1]);
            let (dc, dr) = (i64::from(c1) - i64::from(c0), i64::from(r1) - i64::from(r0));
            assert!(dc.abs() <= 1 && dr.abs() <= 1 && (dc, dr) != (0, 0));
            assert!(!p.blocked[r1 as usize * w + c1 as usize]);
            assert!(step_clear(
                &p.blocked,
                w,
                i64::from(c0),
                i64::from(r0),
                dc,
                dr
            ));
        }
        Ok(())
    }

    /// Loops are cut at the first cell that comes again.
    #[test]
    fn loops_are_cut_out_of_a_path() -> TestResult {
        let (mut p, w, _, _) = planned_room()?;
        let mut path = vec![
            (1, 1),
            (2, 1),
            (3, 2),
            (2, 2),
            (2, 1),
            (3, 1),
            (4, 2),
            (3, 1),
            (4, 1),
        ];
        p.erase_loops(&mut path, w);
        assert_eq!(path, vec![(1, 1), (2, 1), (3, 1), (4, 1)]);
        Ok(())
    }

    /// Coarse levels are used only where a block fits twice across an inflated obstacle,
    /// the coarsest level runs at least [`MIN_COARSE_ITERATIONS`], the decay per coarse step
    /// stays below the update's weight, and no more than the config allows.
    #[test]
    fn coarse_levels_follow_the_obstacles_the_iterations_and_the_decay() -> TestResult {
        let levels = |config: PlannerConfig, iterations: u32, radius_cells: f64| {
            Planner::new(config).map(|p| p.coarse_levels(iterations, radius_cells))
        };
        let plain = PlannerConfig::default();
        // 0.205 m at 5 cm: obstacles at least 9 cells across, blocks of 2 and 4 fit twice.
        assert_eq!(levels(plain.clone(), 1500, 4.1)?, 2);
        // 2.5 cells: at least 5 across, a block of 2 only.
        assert_eq!(levels(plain.clone(), 1500, 2.5)?, 1);
        assert_eq!(levels(plain.clone(), 1500, 1.0)?, 0);
        // 16 · 32 iterations are needed for two levels, 4 · 32 for one.
        assert_eq!(levels(plain.clone(), 511, 4.1)?, 1);
        assert_eq!(levels(plain.clone(), 127, 4.1)?, 0);
        let decaying = PlannerConfig {
            decay: 0.01,
            ..plain.clone()
        };
        // 0.04 per step of 2 cells is below 1/9, 0.16 per step of 4 is not.
        assert_eq!(levels(decaying, 1500, 4.1)?, 1);
        let one = PlannerConfig {
            coarse_levels: 1,
            ..plain.clone()
        };
        assert_eq!(levels(one, 1500, 4.1)?, 1);
        let exact = PlannerConfig {
            coarse_levels: 0,
            ..plain
        };
        assert_eq!(levels(exact, 1500, 4.1)?, 0);
        Ok(())
    }
}
