//! Speckle removal: connected regions of similar disparity, labelled as runs with a union-find
//! forest in parallel bands; regions smaller than `speckle_max_pixels` are invalidated.

/// Most bands the speckle labelling is split into (more threads than that gain little).
pub(super) const SPECKLE_MAX_BANDS: usize = 16;

/// Labels the runs of one band of rows (`data`, whole rows of width `w`): `run` gets each
/// pixel's run id (`first_id` + index into `parent` / `count`), `parent` the band's
/// union-find forest (roots have the lowest id of their tree), `count` each run's own pixels.
/// Returns the number of runs.
pub(super) fn label_runs(
    data: &[f32],
    w: usize,
    first_id: u32,
    joined: impl Fn(f32, f32) -> bool,
    run: &mut [u32],
    parent: &mut [u32],
    count: &mut [u32],
) -> usize {
    let mut runs: usize = 0;
    for y in 0..data.len() / w {
        let o = y * w;
        // The last (run, run above) pair united, to skip repeats along a run.
        let mut last_union = (NO_RUN, NO_RUN);
        for x in 0..w {
            let dv = data[o + x];
            if dv < 0.0 {
                run[o + x] = NO_RUN;
                continue;
            }
            let r = if x > 0 && joined(dv, data[o + x - 1]) {
                run[o + x - 1]
            } else {
                parent[runs] = runs as u32;
                count[runs] = 0;
                runs += 1;
                (runs - 1) as u32
            };
            run[o + x] = r;
            // Pixels of the run itself; regions are summed at the end.
            count[r as usize] += 1;
            if y > 0 && joined(dv, data[o + x - w]) {
                let above = run[o + x - w];
                if (r, above) != last_union {
                    last_union = (r, above);
                    union_runs(parent, r, above);
                }
            }
        }
    }
    // Local ids to the image's: parents and runs shift by the band's first id.
    for p in &mut parent[..runs] {
        *p += first_id;
    }
    for r in run.iter_mut().filter(|r| **r != NO_RUN) {
        *r += first_id;
    }
    runs
}

/// Marks a pixel without a speckle run.
pub(super) const NO_RUN: u32 = u32::MAX;

/// Root of run `r`, halving the path on the way.
#[inline]
pub(super) fn find_run(parent: &mut [u32], mut r: u32) -> u32 {
    while parent[r as usize] != r {
        let grand = parent[parent[r as usize] as usize];
        parent[r as usize] = grand;
        r = grand;
    }
    r
}

/// Unites the regions of runs `a` and `b`: the higher root joins the lower one, so a run's
/// root never has a higher id than the run.
#[inline]
pub(super) fn union_runs(parent: &mut [u32], a: u32, b: u32) {
    let (ra, rb) = (find_run(parent, a), find_run(parent, b));
    parent[ra.max(rb) as usize] = ra.min(rb);
}
