//! The diffusion planner beside A* from the `pathfinding` crate on the same inflated grids
//! (100², 200², 400² cells, random boxes, corner to corner).
//!
//! `cargo bench -p stereonav-pipeline --bench planner`

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use stereonav_pipeline::map::OccupancyGrid;
use stereonav_pipeline::plan::{PlanStatus, Planner, PlannerConfig};

#[path = "support/random_boxes.rs"]
mod random_boxes;

fn grid(n: u32, seed: u64) -> OccupancyGrid {
    match random_boxes::random_boxes(n, &mut random_boxes::Rng(seed)) {
        Ok(g) => g,
        Err(e) => panic!("grid: {e}"),
    }
}

/// A* over the planner's inflated mask, 8-connected, no corner cutting, costs 10 and 14.
fn astar(blocked: &[bool], n: usize, start: (usize, usize), goal: (usize, usize)) -> Option<u32> {
    let free = |c: usize, r: usize| !blocked[r * n + c];
    pathfinding::prelude::astar(
        &start,
        |&(c, r)| {
            let mut out = Vec::with_capacity(8);
            for (dc, dr) in stereonav_pipeline::plan::NEIGHBOURS {
                let (nc, nr) = (c as i64 + i64::from(dc), r as i64 + i64::from(dr));
                if nc < 0 || nr < 0 || nc >= n as i64 || nr >= n as i64 {
                    continue;
                }
                let (nc, nr) = (nc as usize, nr as usize);
                if !free(nc, nr) || (dc != 0 && dr != 0 && (!free(nc, r) || !free(c, nr))) {
                    continue;
                }
                out.push(((nc, nr), if dc != 0 && dr != 0 { 14u32 } else { 10 }));
            }
            out
        },
        |&(c, r)| {
            let (dx, dy) = (c.abs_diff(goal.0) as u32, r.abs_diff(goal.1) as u32);
            10 * dx.max(dy) + 4 * dx.min(dy)
        },
        |&p| p == goal,
    )
    .map(|(_, cost)| cost)
}

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("plan");
    group.sample_size(10);
    for n in [100u32, 200, 400] {
        let g = grid(n, 0x5eed_0000 + u64::from(n));
        let (start, goal) = (g.centre_of(3, 3), g.centre_of(n - 4, n - 4));
        let mut planner = match Planner::new(PlannerConfig::default()) {
            Ok(p) => p,
            Err(e) => panic!("planner: {e}"),
        };
        let first = match planner.plan(&g, start, goal) {
            Ok(p) => p,
            Err(e) => panic!("plan: {e}"),
        };
        assert_eq!(
            first.status,
            PlanStatus::Found,
            "{n}: the benchmark grid must have a path"
        );
        let blocked = planner.blocked().to_vec();
        group.bench_with_input(BenchmarkId::new("diffusion", n), &n, |b, _| {
            b.iter(|| planner.plan(&g, start, goal).map(|p| p.iterations))
        });
        group.bench_with_input(BenchmarkId::new("astar_pathfinding", n), &n, |b, &n| {
            b.iter(|| {
                astar(
                    &blocked,
                    n as usize,
                    (3, 3),
                    (n as usize - 4, n as usize - 4),
                )
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
