//! The diffusion planner against an exact shortest-path search written here (Dijkstra,
//! 8-connected, no corner cutting) on random maps.

use stereonav_pipeline::map::{FREE, OCCUPIED, OccupancyGrid};
use stereonav_pipeline::plan::{Plan, PlanStatus, Planner, PlannerConfig};

type TestResult = Result<(), Box<dyn std::error::Error>>;

const RES: f64 = 0.05;

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

fn random_map(
    rng: &mut Rng,
    w: u32,
    h: u32,
    boxes: u32,
) -> Result<OccupancyGrid, Box<dyn std::error::Error>> {
    let mut g = OccupancyGrid::filled(RES, [0.0, 0.0], w, h, FREE)?;
    for _ in 0..boxes {
        let (bw, bh) = (
            1 + rng.below(u64::from(w) / 4) as u32,
            1 + rng.below(u64::from(h) / 4) as u32,
        );
        let (c0, r0) = (
            rng.below(u64::from(w)) as u32,
            rng.below(u64::from(h)) as u32,
        );
        for r in r0..(r0 + bh).min(h) {
            for c in c0..(c0 + bw).min(w) {
                g.set(c, r, OCCUPIED);
            }
        }
    }
    Ok(g)
}

/// The test's own inflation: a cell is blocked when its centre lies within the radius of an
/// occupied cell's centre.
fn inflate(g: &OccupancyGrid, radius_m: f64) -> Vec<bool> {
    let (w, h) = (g.width as i64, g.height as i64);
    let rad = radius_m / g.resolution_m;
    let mut out = vec![false; (w * h) as usize];
    for r in 0..h {
        for c in 0..w {
            out[(r * w + c) as usize] = (0..h).any(|rr| {
                (0..w).any(|cc| {
                    g.get(cc as u32, rr as u32) >= 50
                        && (((cc - c).pow(2) + (rr - r).pow(2)) as f64) <= rad * rad
                })
            });
        }
    }
    out
}

/// Exact shortest path length in cells (1 per straight, √2 per diagonal step).
fn dijkstra(blocked: &[bool], w: usize, h: usize, s: usize, t: usize) -> Option<f64> {
    let mut dist = vec![f64::INFINITY; w * h];
    let mut done = vec![false; w * h];
    dist[s] = 0.0;
    loop {
        let mut best = None;
        for i in 0..w * h {
            if !done[i] && dist[i].is_finite() && best.is_none_or(|b: usize| dist[i] < dist[b]) {
                best = Some(i);
            }
        }
        let u = best?;
        if u == t {
            return Some(dist[u]);
        }
        done[u] = true;
        let (c, r) = ((u % w) as i64, (u / w) as i64);
        for dr in -1i64..=1 {
            for dc in -1i64..=1 {
                if dc == 0 && dr == 0 {
                    continue;
                }
                let (nc, nr) = (c + dc, r + dr);
                if nc < 0 || nr < 0 || nc >= w as i64 || nr >= h as i64 {
                    continue;
                }
                let j = nr as usize * w + nc as usize;
                if blocked[j] {
                    continue;
                }
                if dc != 0
                    && dr != 0
                    && (blocked[r as usize * w + nc as usize]
                        || blocked[nr as usize * w + c as usize])
                {
                    continue;
                }
                let step = if dc != 0 && dr != 0 {
                    std::f64::consts::SQRT_2
                } else {
                    1.0
                };
                if dist[u] + step < dist[j] {
                    dist[j] = dist[u] + step;
                }
            }
        }
    }
}

/// Every point of every segment (sampled each 1/100 cell) is in a free cell.
fn collision_free(blocked: &[bool], w: usize, pts: &[[f64; 2]]) -> bool {
    pts.windows(2).all(|p| {
        let n = ((p[1][0] - p[0][0]).hypot(p[1][1] - p[0][1]) / RES * 100.0)
            .ceil()
            .max(1.0) as usize;
        (0..=n).all(|k| {
            let t = k as f64 / n as f64;
            let (x, y) = (
                p[0][0] + t * (p[1][0] - p[0][0]),
                p[0][1] + t * (p[1][1] - p[0][1]),
            );
            let (c, r) = ((x / RES).floor() as usize, (y / RES).floor() as usize);
            !blocked[r * w + c]
        })
    })
}

/// The smallest distance from any point of the polyline (sampled each 1/100 cell) to the
/// centre of an occupied cell, metres.
fn nearest_occupied_centre(g: &OccupancyGrid, pts: &[[f64; 2]]) -> f64 {
    let occupied: Vec<[f64; 2]> = (0..g.height)
        .flat_map(|r| (0..g.width).map(move |c| (c, r)))
        .filter(|&(c, r)| g.get(c, r) >= 50)
        .map(|(c, r)| g.centre_of(c, r))
        .collect();
    let mut nearest = f64::INFINITY;
    for p in pts.windows(2) {
        let n = ((p[1][0] - p[0][0]).hypot(p[1][1] - p[0][1]) / RES * 100.0)
            .ceil()
            .max(1.0) as usize;
        for k in 0..=n {
            let t = k as f64 / n as f64;
            let (x, y) = (
                p[0][0] + t * (p[1][0] - p[0][0]),
                p[0][1] + t * (p[1][1] - p[0][1]),
            );
            for o in &occupied {
                nearest = nearest.min((o[0] - x).hypot(o[1] - y));
            }
        }
    }
    nearest
}

/// The plan from cell `s` to `t` against Dijkstra on `blocked`: "no path" exactly when there
/// is none (counted in `none`), else found, collision-free and at most 1.15× the shortest;
/// its length over the shortest's when there is a path.
fn checked_against_dijkstra(
    plan: &Plan,
    blocked: &[bool],
    (w, h): (usize, usize),
    (s, t): (usize, usize),
    none: &mut u32,
) -> Option<f64> {
    let Some(best) = dijkstra(blocked, w, h, s, t) else {
        assert_eq!(plan.status, PlanStatus::NoPath);
        *none += 1;
        return None;
    };
    assert_eq!(plan.status, PlanStatus::Found);
    assert!(
        collision_free(blocked, w, &plan.waypoints_m),
        "{:?}",
        plan.waypoints_m
    );
    let ratio = if best > 0.0 {
        plan.length_m / (best * RES)
    } else {
        1.0
    };
    assert!(
        ratio <= 1.15,
        "path {} m vs shortest {} m",
        plan.length_m,
        best * RES
    );
    Some(ratio)
}

#[test]
fn random_maps_near_optimal_collision_free_and_no_path_exactly_when_none() -> TestResult {
    let mut rng = Rng(0x1234_5678_9abc_def1);
    let config = PlannerConfig {
        toward_unreachable_goal: false,
        ..Default::default()
    };
    let mut planner = Planner::new(config.clone())?;
    let (mut found, mut none, mut worst, mut closest) = (0, 0, 0.0f64, f64::INFINITY);
    for _ in 0..60 {
        let (w, h) = (40u32, 40u32);
        let grid = random_map(&mut rng, w, h, 6)?;
        let blocked = inflate(&grid, config.robot_radius_m);
        let free: Vec<usize> = (0..(w * h) as usize).filter(|&i| !blocked[i]).collect();
        if free.len() < 2 {
            continue;
        }
        let s = free[rng.below(free.len() as u64) as usize];
        let t = free[rng.below(free.len() as u64) as usize];
        let centre = |i: usize| grid.centre_of((i % w as usize) as u32, (i / w as usize) as u32);
        let plan = planner.plan(&grid, centre(s), centre(t))?;
        assert_eq!(
            planner.blocked(),
            &blocked[..],
            "inflation differs from the test's"
        );
        let sizes = (w as usize, h as usize);
        let Some(ratio) = checked_against_dijkstra(&plan, &blocked, sizes, (s, t), &mut none)
        else {
            continue;
        };
        worst = worst.max(ratio);
        // Not only the cells: every point of the path keeps the radius (issue 13).
        let nearest = nearest_occupied_centre(&grid, &plan.waypoints_m);
        closest = closest.min(nearest);
        assert!(
            nearest > config.robot_radius_m,
            "a path point {nearest} m from an obstacle centre, radius {} m: {:?}",
            config.robot_radius_m,
            plan.waypoints_m
        );
        found += 1;
    }
    println!(
        "found {found}, no path {none}, worst length ratio {worst:.3}, closest {closest:.3} m"
    );
    assert!(
        found > 20 && none > 0,
        "the maps should give both answers: {found} found, {none} none"
    );
    Ok(())
}

#[test]
fn statuses_for_blocked_and_outside_points() -> TestResult {
    let mut g = OccupancyGrid::filled(RES, [0.0, -1.0], 40, 40, FREE)?;
    g.set(20, 20, OCCUPIED);
    let mut p = Planner::new(PlannerConfig {
        toward_outside_goal: false,
        toward_unreachable_goal: false,
        ..Default::default()
    })?;
    let centre = g.centre_of(20, 20);
    assert_eq!(
        p.plan(&g, [0.1, -0.9], [5.0, 0.0])?.status,
        PlanStatus::GoalOutside
    );
    assert_eq!(
        p.plan(&g, centre, [0.1, -0.9])?.status,
        PlanStatus::StartBlocked
    );
    assert_eq!(
        p.plan(&g, [0.1, -0.9], centre)?.status,
        PlanStatus::GoalBlocked
    );
    assert_eq!(
        p.plan(&g, [-3.0, 0.0], [0.1, -0.9])?.status,
        PlanStatus::StartBlocked
    );
    let ok = p.plan(&g, [0.1, -0.9], [1.9, 0.9])?;
    assert_eq!(ok.status, PlanStatus::Found);
    assert_eq!(ok.waypoints_m.first(), Some(&[0.1, -0.9]));
    assert_eq!(ok.waypoints_m.last(), Some(&[1.9, 0.9]));
    assert!(ok.iterations >= 3 * ok.lee_length_cells.unwrap_or(0));
    assert!(p.plan(&g, [f64::NAN, 0.0], [1.0, 0.0]).is_err());
    Ok(())
}

#[test]
fn goal_outside_the_map_is_approached() -> TestResult {
    // 2 m × 2 m of free floor with a wall across the right half at x = 1 m; the goal lies
    // 3 m beyond the map's far edge on the right.
    let mut g = OccupancyGrid::filled(RES, [0.0, -1.0], 40, 40, FREE)?;
    for r in 0..20 {
        g.set(20, r, OCCUPIED);
    }
    let mut p = Planner::new(PlannerConfig::default())?;
    let goal = [5.0, -0.5];
    let plan = p.plan(&g, [0.2, -0.5], goal)?;
    assert_eq!(plan.status, PlanStatus::TowardGoal);
    let end = plan.waypoints_m.last().copied().unwrap_or_default();
    // The nearest reachable cell to the goal: on the far edge, level with the goal (the
    // region behind the wall is reachable around its end).
    assert!((end[0] - 1.975).abs() < 1e-9, "{end:?}");
    assert!((end[1] + 0.525).abs() < 0.051, "{end:?}");
    // Never through the wall: the path crosses x = 1 m above its end plus the radius.
    for pair in plan.waypoints_m.windows(2) {
        let ([x0, y0], [x1, y1]) = (pair[0], pair[1]);
        if (x0 - 1.0) * (x1 - 1.0) <= 0.0 && (x1 - x0).abs() > 1e-9 {
            let y = y0 + (y1 - y0) * (1.0 - x0) / (x1 - x0);
            assert!(y > 0.0 + 0.2, "crosses the wall line at y = {y}");
        }
    }
    Ok(())
}

#[test]
fn unreachable_and_blocked_goals_are_approached() -> TestResult {
    // 2 m × 2 m of free floor, a wall right across it at x = 1 m: the goal behind it cannot
    // be reached, and a goal on the wall is blocked.
    let mut g = OccupancyGrid::filled(RES, [0.0, -1.0], 40, 40, FREE)?;
    for r in 0..40 {
        g.set(20, r, OCCUPIED);
    }
    let mut p = Planner::new(PlannerConfig {
        toward_unreachable_goal: true,
        ..Default::default()
    })?;
    let start = [0.2, -0.5];
    for goal in [[1.6, 0.3], [1.025, 0.3]] {
        let plan = p.plan(&g, start, goal)?;
        assert_eq!(plan.status, PlanStatus::TowardGoal, "goal {goal:?}");
        let end = plan.waypoints_m.last().copied().unwrap_or_default();
        // The reachable cell nearest to the goal: against the wall's inflation (radius
        // 0.205 m from the wall cell's face at x = 1.0 m), level with the goal.
        assert!(
            end[0] < 1.0 - 0.205 && end[0] > 1.0 - 0.205 - 0.06,
            "{end:?}"
        );
        assert!((end[1] - 0.3).abs() < 0.051, "{end:?}");
    }
    // By default such goals are answered as they are.
    let mut strict = Planner::new(PlannerConfig::default())?;
    assert_eq!(
        strict.plan(&g, start, [1.6, 0.3])?.status,
        PlanStatus::NoPath
    );
    assert_eq!(
        strict.plan(&g, start, [1.025, 0.3])?.status,
        PlanStatus::GoalBlocked
    );
    // Standing at that end, there is nowhere nearer: no path.
    let end = p
        .plan(&g, start, [1.6, 0.3])?
        .waypoints_m
        .last()
        .copied()
        .unwrap_or_default();
    assert_eq!(p.plan(&g, end, [1.6, 0.3])?.status, PlanStatus::NoPath);
    Ok(())
}

#[test]
fn horizon_keeps_the_path_near_the_start() -> TestResult {
    // 4 m × 4 m of free floor with a wall from x = 2 m, y = −2 m up to y = 1 m: the way
    // round its end passes 1.8 m from the start at (1, 0).
    let mut g = OccupancyGrid::filled(RES, [0.0, -2.0], 80, 80, FREE)?;
    for r in 0..60 {
        g.set(40, r, OCCUPIED);
    }
    let mut p = Planner::new(PlannerConfig::default())?;
    let (start, goal) = ([1.0, 0.0], [3.0, 0.0]);
    let free = p.plan_within(&g, start, goal, Some(3.0))?;
    assert_eq!(free.status, PlanStatus::Found);
    assert_eq!(free.waypoints_m.last(), Some(&goal));
    // Within 1.5 m the way round is cut: the goal is beyond the horizon, so the path leads
    // to the reachable cell nearest to it, and stays inside the horizon.
    let near = p.plan_within(&g, start, goal, Some(1.5))?;
    assert_eq!(near.status, PlanStatus::TowardGoal);
    for q in &near.waypoints_m {
        assert!(
            (q[0] - start[0]).hypot(q[1] - start[1]) <= 1.5 + RES,
            "{q:?}"
        );
    }
    let end = near.waypoints_m.last().copied().unwrap_or_default();
    assert!(
        end[0] < 2.0 - 0.205 && end[0] > 2.0 - 0.205 - 0.06,
        "{end:?}"
    );
    assert!(p.plan_within(&g, start, goal, Some(f64::NAN)).is_err());
    assert!(p.plan_within(&g, start, goal, Some(0.0)).is_err());
    Ok(())
}

#[test]
fn tight_gap_is_passed_with_the_tight_radius_only() -> TestResult {
    // A wall across x = 1 m with a gap of 12 cells (0.6 m, rows 14..=25): the wall cells
    // beside it (centres at y = ∓0.325 m) are 0.3 m from the gap's middle row, beyond the
    // tight radius (0.255 m) but not beyond the full one (0.325 m).
    let mut g = OccupancyGrid::filled(RES, [0.0, -1.0], 40, 40, FREE)?;
    for r in (0..14).chain(26..40) {
        g.set(20, r, OCCUPIED);
    }
    let (start, goal) = ([0.3, 0.0], [1.7, 0.0]);
    let full = PlannerConfig {
        robot_radius_m: 0.325,
        toward_unreachable_goal: false,
        ..Default::default()
    };
    let mut p = Planner::new(full.clone())?;
    assert_eq!(p.plan(&g, start, goal)?.status, PlanStatus::NoPath);
    let mut p = Planner::new(PlannerConfig {
        tight_radius_m: Some(0.255),
        ..full.clone()
    })?;
    let plan = p.plan(&g, start, goal)?;
    assert_eq!(plan.status, PlanStatus::Found);
    assert_eq!(plan.waypoints_m.last(), Some(&goal));
    // Through the gap, at least the tight radius from both of its sides (edges at y = −0.3
    // and y = 0.35 m, wall cells' centres 0.025 m inside).
    for pair in plan.waypoints_m.windows(2) {
        let ([x0, y0], [x1, y1]) = (pair[0], pair[1]);
        if (x0 - 1.025) * (x1 - 1.025) <= 0.0 && (x1 - x0).abs() > 1e-9 {
            let y = y0 + (y1 - y0) * (1.025 - x0) / (x1 - x0);
            assert!(
                y > -0.325 + 0.255 - 0.026 && y < 0.375 - 0.255 + 0.026,
                "crosses at {y}"
            );
        }
    }
    // A tight radius above the full one is refused.
    assert!(
        Planner::new(PlannerConfig {
            tight_radius_m: Some(0.4),
            ..full
        })
        .is_err()
    );
    Ok(())
}

#[test]
fn long_corridor_does_not_underflow() -> TestResult {
    // A 3190-cell corridor: after 3·L iterations u at the start is about e^(−800), below
    // even f64's smallest number (e^(−745)); only the rescaled field keeps it.
    let (w, h) = (3200u32, 12u32);
    let g = OccupancyGrid::filled(RES, [0.0, 0.0], w, h, FREE)?;
    let mut p = Planner::new(PlannerConfig {
        robot_radius_m: 0.0,
        ..Default::default()
    })?;
    let start = g.centre_of(2, 6);
    let goal = g.centre_of(3192, 6);
    let plan = p.plan(&g, start, goal)?;
    assert_eq!(plan.status, PlanStatus::Found);
    let straight = (goal[0] - start[0]).hypot(goal[1] - start[1]);
    assert!(
        (plan.length_m - straight).abs() < 1e-9,
        "{} vs {}",
        plan.length_m,
        straight
    );
    let (_, field) = p.last_field().ok_or("field")?;
    let finite = field.iter().filter(|v| v.is_finite()).count();
    assert!(
        finite > field.len() * 9 / 10,
        "field underflowed: {finite} of {}",
        field.len()
    );
    Ok(())
}

/// Route commitment: the route the robot is on is kept against a new plan of about the
/// same length (the mirror route round a box), and given up for one clearly shorter or
/// when it is blocked.
#[test]
fn keeps_the_route_it_is_on_unless_another_is_clearly_better() -> TestResult {
    let mut g = OccupancyGrid::filled(RES, [0.0, -1.0], 40, 40, FREE)?;
    // A box across y −0.1 … 0.15 m at x 0.9 … 1.1 m (cells 18..22).
    for c in 18..22 {
        for r in 18..23 {
            g.set(c, r, OCCUPIED);
        }
    }
    let (start, goal) = ([0.3, 0.025], [1.7, 0.025]);
    let mut p = Planner::new(PlannerConfig::default())?;
    let plan = p.plan(&g, start, goal)?;
    assert_eq!(plan.status, PlanStatus::Found);
    let side = plan
        .waypoints_m
        .iter()
        .map(|w| w[1] - 0.025)
        .sum::<f64>()
        .signum();
    // The same route mirrored to the other side of the box: about as long, kept.
    let mirrored: Vec<[f64; 2]> = plan
        .waypoints_m
        .iter()
        .map(|w| [w[0], 0.05 - w[1]])
        .collect();
    let (kept, length) = p
        .committed_route(&g, start, &mirrored, &plan)
        .ok_or("the mirrored route is kept")?;
    let walked: f64 = kept
        .windows(2)
        .map(|s| (s[1][0] - s[0][0]).hypot(s[1][1] - s[0][1]))
        .sum();
    assert!((length - walked).abs() < 1e-9, "{length} vs {walked}");
    let kept_side = kept.iter().map(|w| w[1] - 0.025).sum::<f64>().signum();
    assert_eq!(kept_side, -side, "{kept:?}");
    assert_eq!(kept.last(), Some(&goal));
    // A wide detour (0.9 m out) is clearly longer: the new plan is taken.
    let detour = vec![start, [0.6, 0.9], [1.4, 0.9], goal];
    assert!(p.committed_route(&g, start, &detour, &plan).is_none());
    // Straight through the box: blocked, given up.
    let through = vec![start, goal];
    assert!(p.committed_route(&g, start, &through, &plan).is_none());
    // A route to another goal is not this plan's.
    let elsewhere = vec![start, [0.6, 0.9]];
    assert!(p.committed_route(&g, start, &elsewhere, &plan).is_none());
    Ok(())
}

/// Maps large enough for the field to be solved through two coarse levels (the default):
/// every path collision-free and within 1.15× the shortest, as on the small maps above, and
/// no path exactly when there is none. Also solved without the levels (eq. 9–10 on the
/// grid itself): the two paths' lengths within 10 % of each other.
#[test]
fn coarse_levels_plan_as_near_the_shortest_on_large_maps() -> TestResult {
    let mut rng = Rng(0x0bad_cafe_f00d_5eed);
    let mut planner = Planner::new(PlannerConfig::default())?;
    let mut exact = Planner::new(PlannerConfig {
        coarse_levels: 0,
        ..Default::default()
    })?;
    let (w, h) = (200u32, 200u32);
    let (mut found, mut none, mut worst, mut apart) = (0, 0, 0.0f64, 0.0f64);
    for _ in 0..8 {
        let grid = random_map(&mut rng, w, h, 24)?;
        // The inflated obstacles, from a first request; then a free cell in each far corner.
        planner.plan(&grid, grid.centre_of(0, 0), grid.centre_of(0, 0))?;
        let blocked = planner.blocked().to_vec();
        let free_near = |c0: u32, r0: u32| {
            (0..20 * 20)
                .map(|k| (c0 + k % 20, r0 + k / 20))
                .find(|&(c, r)| !blocked[(r * w + c) as usize])
        };
        let (Some((sc, sr)), Some((gc, gr))) = (free_near(2, 2), free_near(178, 178)) else {
            continue;
        };
        let (start, goal) = (grid.centre_of(sc, sr), grid.centre_of(gc, gr));
        let plan = planner.plan(&grid, start, goal)?;
        let (s, t) = ((sr * w + sc) as usize, (gr * w + gc) as usize);
        let sizes = (w as usize, h as usize);
        let Some(ratio) = checked_against_dijkstra(&plan, &blocked, sizes, (s, t), &mut none)
        else {
            continue;
        };
        worst = worst.max(ratio);
        assert_eq!(planner.last_coarse_levels(), Some(2));
        let reference = exact.plan(&grid, start, goal)?;
        assert_eq!(exact.last_coarse_levels(), Some(0));
        let difference = plan.length_m / reference.length_m - 1.0;
        apart = apart.max(difference.abs());
        assert!(
            difference.abs() <= 0.1,
            "{} m through coarse levels, {} m without",
            plan.length_m,
            reference.length_m
        );
        found += 1;
    }
    println!("found {found}, no path {none}, worst length ratio {worst:.3}, apart {apart:.3}");
    assert!(
        found >= 4 && none >= 1,
        "{found} of 8 maps had a path, {none} none"
    );
    Ok(())
}
