//! The diffusion planner's paths on random maps: length against the shortest path, and the
//! clearance the field keeps from obstacles (mean and minimum along each path), with the
//! planner's time. Used to compare planner changes before and after (docs/BENCHMARKS.md).
//!
//! `cargo run --release -p stereonav-pipeline --example planner_clearance [MAPS_PER_SIZE]`

use std::cmp::Reverse;
use std::collections::BinaryHeap;
use stereonav_pipeline::map::OccupancyGrid;
use stereonav_pipeline::plan::{NEIGHBOURS, PlanStatus, Planner, PlannerConfig};

#[path = "../benches/support/random_boxes.rs"]
mod random_boxes;
use random_boxes::{RES, Rng, random_boxes as random_map};

/// Clearance is sampled this often along a path, metres (a tenth of a cell).
const SAMPLE_M: f64 = RES / 10.0;

/// Shortest 8-connected path length over free cells, no corner cutting, cells.
fn shortest(blocked: &[bool], n: usize, s: usize, t: usize) -> Option<f64> {
    let mut dist = vec![f64::INFINITY; blocked.len()];
    let mut heap = BinaryHeap::new();
    dist[s] = 0.0;
    heap.push(Reverse((0u64, s)));
    let scale = 1e6;
    while let Some(Reverse((d, i))) = heap.pop() {
        let d = d as f64 / scale;
        if i == t {
            return Some(d);
        }
        if d > dist[i] {
            continue;
        }
        let (c, r) = ((i % n) as i64, (i / n) as i64);
        for (dc, dr) in NEIGHBOURS {
            let (nc, nr) = (c + i64::from(dc), r + i64::from(dr));
            if nc < 0 || nr < 0 || nc >= n as i64 || nr >= n as i64 {
                continue;
            }
            let j = nr as usize * n + nc as usize;
            let side = |cc: i64, rr: i64| !blocked[rr as usize * n + cc as usize];
            if blocked[j] || (dc != 0 && dr != 0 && !(side(nc, r) && side(c, nr))) {
                continue;
            }
            let nd = d + if dc != 0 && dr != 0 { 2f64.sqrt() } else { 1.0 };
            if nd < dist[j] {
                dist[j] = nd;
                heap.push(Reverse(((nd * scale) as u64, j)));
            }
        }
    }
    None
}

/// Distance from a point to the nearest occupied cell centre, metres (ring search).
fn clearance(g: &OccupancyGrid, p: [f64; 2]) -> f64 {
    let (n, m) = (g.width as i64, g.height as i64);
    let (pc, pr) = ((p[0] / RES).floor() as i64, (p[1] / RES).floor() as i64);
    let mut best = f64::INFINITY;
    for k in 0..n.max(m) {
        if (k as f64 - 1.0) * RES > best {
            break;
        }
        for r in pr - k..=pr + k {
            for c in pc - k..=pc + k {
                let ring = (r - pr).abs() == k || (c - pc).abs() == k;
                if !ring || c < 0 || r < 0 || c >= n || r >= m || g.get(c as u32, r as u32) < 50 {
                    continue;
                }
                let q = g.centre_of(c as u32, r as u32);
                best = best.min((q[0] - p[0]).hypot(q[1] - p[1]));
            }
        }
    }
    best
}

/// Mean and minimum clearance along a polyline, metres.
fn clearances(g: &OccupancyGrid, pts: &[[f64; 2]]) -> (f64, f64) {
    let (mut sum, mut count, mut least) = (0.0, 0usize, f64::INFINITY);
    for seg in pts.windows(2) {
        let len = (seg[1][0] - seg[0][0]).hypot(seg[1][1] - seg[0][1]);
        let steps = (len / SAMPLE_M).ceil().max(1.0) as usize;
        for k in 0..steps {
            let t = k as f64 / steps as f64;
            let p = [
                seg[0][0] + t * (seg[1][0] - seg[0][0]),
                seg[0][1] + t * (seg[1][1] - seg[0][1]),
            ];
            let c = clearance(g, p);
            sum += c;
            count += 1;
            least = least.min(c);
        }
    }
    (sum / count.max(1) as f64, least)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let maps: u32 = std::env::args().nth(1).map_or(Ok(10), |a| a.parse())?;
    let mut planner = Planner::new(PlannerConfig::default())?;
    println!(
        "| grid | paths | worst length ratio | mean clearance, m | least clearance, m | plan ms (mean, max) | inflate / Lee / diffusion / path ms (mean) |"
    );
    println!("|---|---|---|---|---|---|---|");
    for n in [40u32, 100, 200, 400] {
        let mut rng = Rng(0x5eed_0000 + u64::from(n));
        let (mut paths, mut worst, mut mean_sum, mut least) = (0, 0.0f64, 0.0, f64::INFINITY);
        let (mut ms_sum, mut ms_max) = (0.0, 0.0f64);
        let mut steps = [0.0f64; 4];
        for _ in 0..maps {
            let g = random_map(n, &mut rng)?;
            let (start, goal) = (g.centre_of(3, 3), g.centre_of(n - 4, n - 4));
            let plan = planner.plan(&g, start, goal)?;
            if plan.status != PlanStatus::Found {
                continue;
            }
            let nn = n as usize;
            let best = shortest(planner.blocked(), nn, 3 * nn + 3, (nn - 4) * nn + nn - 4)
                .ok_or("the planner found a path the search did not")?;
            let (mean, min) = clearances(&g, &plan.waypoints_m);
            paths += 1;
            worst = worst.max(plan.length_m / (best * RES));
            mean_sum += mean;
            least = least.min(min);
            ms_sum += plan.timing_ms.total_ms;
            ms_max = ms_max.max(plan.timing_ms.total_ms);
            let t = plan.timing_ms;
            for (sum, ms) in
                steps
                    .iter_mut()
                    .zip([t.inflate_ms, t.lee_ms, t.diffusion_ms, t.path_ms])
            {
                *sum += ms;
            }
        }
        let k = f64::from(paths.max(1));
        println!(
            "| {n}² | {paths} | {worst:.3} | {:.3} | {least:.3} | {:.1}, {ms_max:.1} | {:.2} / {:.2} / {:.2} / {:.2} |",
            mean_sum / k,
            ms_sum / k,
            steps[0] / k,
            steps[1] / k,
            steps[2] / k,
            steps[3] / k,
        );
    }
    Ok(())
}
