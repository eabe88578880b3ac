//! The random maps of the planner's bench and of `examples/planner_clearance.rs`: n/4
//! boxes up to n/10 cells a side on an n × n grid, the two far corners kept free for start
//! and goal. Included by both with `#[path]` (a folder under `benches/` is no target).

use stereonav_pipeline::map::{FREE, MapError, OCCUPIED, OccupancyGrid};

/// Cell size of the maps, metres.
pub const RES: f64 = 0.05;

/// Xorshift64: the same maps on every machine and run.
#[derive(Debug)]
pub struct Rng(pub u64);

impl Rng {
    /// A number below `n`.
    pub fn below(&mut self, n: u32) -> u32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 % u64::from(n)) as u32
    }
}

/// The next map of `rng`.
pub fn random_boxes(n: u32, rng: &mut Rng) -> Result<OccupancyGrid, MapError> {
    let mut g = OccupancyGrid::filled(RES, [0.0, 0.0], n, n, FREE)?;
    for _ in 0..n / 4 {
        let (c0, r0) = (rng.below(n), rng.below(n));
        let (bw, bh) = (1 + rng.below(n / 10), 1 + rng.below(n / 10));
        for r in r0..(r0 + bh).min(n) {
            for c in c0..(c0 + bw).min(n) {
                // Keep the corners free for start and goal.
                if (c < 12 && r < 12) || (c + 12 > n && r + 12 > n) {
                    continue;
                }
                g.set(c, r, OCCUPIED);
            }
        }
    }
    Ok(g)
}
