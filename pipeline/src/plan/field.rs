//! The diffusion field of eq. 9–10, rescaled so that its range fits `f32`, and summed
//! separably.
//!
//! Eq. 9–10 on the window: `u' = a·Σ₃ₓ₃ u − b·u` on the active cells (a = 1/(1+M), M = 8
//! neighbours; b = τ·g), the goal held at 1, every other cell at 0.
//!
//! **Rescaling.** Far from the goal u falls like the transient front of a random walk,
//! `e^(−3r²/4K)` after K iterations at r cells (a step of the 9-point average has variance
//! 2/3 per axis), which leaves `f32` (and beyond a few thousand cells `f64`) behind. The
//! field is solved as `v = u·e^ψ` with `ψ(c, r) = ψc(c) + ψr(r)`,
//! `ψ = α·|x − g|² + β·p·(x − g)`: α = 3/(4K) cancels the front's fall-off, β the steady
//! decay of a decaying field along p, the direction from the goal to the start. This is an
//! exact change of variables: in v's scale a neighbour j of k weighs `e^(ψk − ψj)`, which is
//! a column factor times a row factor because ψ is a sum of a function of the column and
//! one of the row.
//!
//! **Separable sum.** So the weighted 3×3 sum stays separable: each row is summed over its
//! three columns (`h = wl·v₋ + v + wr·v₊`), then each output over three rows of h
//! (`wu·h₋ + h + wd·h₊`): four multiply-adds a cell, in loops the compiler vectorises.
//!
//! **Skipped work.** A row is summed only over the span of its active cells (inactive
//! cells stay 0), and only once the front can have reached it: a cell D wavefront steps
//! from the goal is 0 for the first D iterations.
//!
//! **Coarse to fine** ([`solve_multilevel`]). A level of 2×2 blocks ([`Coarse::coarsen`]:
//! a block is open where any of its cells is, so no gap closes) covers the same diffusion
//! time in a quarter of the steps (a coarse step moves a walk twice as far: four times
//! the variance) on a quarter of the cells. The coarsest level runs the whole time; each
//! finer level starts from the coarser field (a block's u in every cell of it, in the
//! finer level's ψ, [`Field::solve_from`]) and refines it for a few iterations, which is
//! as far as the fine edges of obstacles change it. A gap narrower than a block conducts
//! more on the coarse level than it does: the refinement drains most of what passed too
//! easily, and a false peak it leaves behind is walked past by the ascent.
//!
//! What is left of u's range after the rescaling (detours, narrow passages) mostly fits
//! `f32`; values below [`Real::FLUSH`] are set to 0. Where the path's ascent meets such a
//! cell that the front has reached, [`super::Planner`] solves the field again in `f64`.

/// The arithmetic the kernel needs of `f32` and `f64`.
pub(super) trait Real:
    Copy
    + Default
    + PartialOrd
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::fmt::Debug
{
    const ZERO: Self;
    const ONE: Self;
    /// Values below this are set to 0 (2^20 above the smallest normal number): products
    /// of them and the weights would be subnormal, which x86 computes a hundred times
    /// slower, and they have no precision left anyway.
    const FLUSH: Self;
    fn of(x: f64) -> Self;
    fn to_f64(self) -> f64;
    /// The largest of non-negative values (0 for none), in a loop that vectorises: the
    /// bits of non-negative floats order as the floats do.
    fn max_of(values: &[Self]) -> Self;
}

impl Real for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    const FLUSH: Self = f32::MIN_POSITIVE * 1_048_576.0;
    fn of(x: f64) -> Self {
        x as f32
    }
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
    fn max_of(values: &[Self]) -> Self {
        f32::from_bits(values.iter().map(|v| v.to_bits()).fold(0, u32::max))
    }
}

impl Real for f64 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    const FLUSH: Self = f64::MIN_POSITIVE * 1_048_576.0;
    fn of(x: f64) -> Self {
        x
    }
    fn to_f64(self) -> f64 {
        self
    }
    fn max_of(values: &[Self]) -> Self {
        f64::from_bits(values.iter().map(|v| v.to_bits()).fold(0, u64::max))
    }
}

/// Cells a row's spans are rounded up to: AVX-512's 16 `f32`, so that the vectorised loops
/// have no scalar remainder.
const LANES: usize = 16;

/// The padded width of a window `width` cells wide: a zero cell on each side (never
/// updated, so the stencil needs no bounds checks), rounded up to [`LANES`].
pub(super) fn padded_width(width: usize) -> usize {
    (width + 2).div_ceil(LANES) * LANES
}

/// Rounds the span [lo, hi] up to whole [`LANES`], within the interior columns
/// 1..=`pw` − 2 (cells past the active ones have mask 0 and stay 0).
fn whole_lanes((lo, hi): (usize, usize), pw: usize) -> (usize, usize) {
    if lo > hi {
        return (lo, hi);
    }
    (
        lo,
        (lo + (hi - lo + 1).div_ceil(LANES) * LANES - 1).min(pw - 2),
    )
}

/// Where the field lives: the window padded by zero cells (one on every side, and to
/// [`padded_width`] on the right; never updated), row-major, `pw` wide.
#[derive(Debug, Clone, Copy)]
pub(super) struct Layout<'a> {
    /// Padded width.
    pub pw: usize,
    /// Padded height.
    pub ph: usize,
    /// Active cells (updated), padded.
    pub active: &'a [bool],
    /// Wavefront distance to the goal, padded (`u32::MAX` where unreachable).
    pub dist: &'a [u32],
    /// The goal's padded index.
    pub goal: usize,
    /// ψc per padded column, ψr per padded row (the field renormalises its own copy of
    /// ψr: [`Field::psi_row`]).
    pub psi_col: &'a [f64],
    pub psi_row: &'a [f64],
}

/// A layout that owns its buffers: a coarser level's, built from a finer one by
/// [`Self::coarsen`].
#[derive(Debug, Default)]
pub(super) struct Coarse {
    pw: usize,
    ph: usize,
    active: Vec<bool>,
    dist: Vec<u32>,
    goal: usize,
    psi_col: Vec<f64>,
    psi_row: Vec<f64>,
}

impl Coarse {
    /// The layout it holds.
    pub fn layout(&self) -> Layout<'_> {
        Layout {
            pw: self.pw,
            ph: self.ph,
            active: &self.active,
            dist: &self.dist,
            goal: self.goal,
            psi_col: &self.psi_col,
            psi_row: &self.psi_row,
        }
    }

    /// The layout of `fine` in 2×2 blocks: interior cell (X, Y) covers fine interior cells
    /// 2X − 1 ..= 2X, 2Y − 1 ..= 2Y. A block is active when any of its cells is (a gap of
    /// one fine cell stays open; inflated obstacles are thicker than two blocks, see
    /// [`super::Planner`], so no wall disappears), and holds the goal when one of its cells
    /// does; its distance is the least of its cells', halved (a coarse step is two fine
    /// ones); ψ is the mean of the two fine columns' (rows'), which is as exact a change of
    /// variables as any other.
    pub fn coarsen(&mut self, fine: &Layout) {
        let cw = (fine.pw - 1) / 2;
        self.pw = padded_width(cw);
        self.ph = (fine.ph - 1) / 2 + 2;
        let n = self.pw * self.ph;
        self.active.clear();
        self.active.resize(n, false);
        self.dist.clear();
        self.dist.resize(n, u32::MAX);
        for y in 1..fine.ph - 1 {
            for x in 1..fine.pw - 1 {
                let k = y * fine.pw + x;
                let c = block_of(y) * self.pw + block_of(x);
                if fine.active[k] {
                    self.active[c] = true;
                }
                if fine.active[k] || k == fine.goal {
                    self.dist[c] = self.dist[c].min(fine.dist[k] / 2);
                }
            }
        }
        let (gx, gy) = (fine.goal % fine.pw, fine.goal / fine.pw);
        self.goal = block_of(gy) * self.pw + block_of(gx);
        self.active[self.goal] = false;
        self.dist[self.goal] = 0;
        coarse_psi(fine.psi_col, self.pw, &mut self.psi_col);
        coarse_psi(fine.psi_row, self.ph, &mut self.psi_row);
    }
}

/// The coarse index of fine padded index `i` (interior 1, 2 → 1; 3, 4 → 2; 0 → 0).
fn block_of(i: usize) -> usize {
    i.div_ceil(2)
}

/// ψ of `n` coarse columns (or rows): the mean of the two fine ones a block covers, the
/// nearest fine one's beyond the fine padding (those cells are 0, only the weights' range
/// matters there).
fn coarse_psi(fine: &[f64], n: usize, out: &mut Vec<f64>) {
    let at = |i: usize| fine[i.min(fine.len() - 1)];
    out.clear();
    out.push(fine[0]);
    out.extend((1..n).map(|c| 0.5 * (at(2 * c - 1) + at(2 * c))));
}

/// The kernel's buffers; they grow to the largest window seen and are reused.
#[derive(Debug, Default)]
pub(super) struct Field<T> {
    /// v after the last solve, padded.
    pub v: Vec<T>,
    next: Vec<T>,
    mask: Vec<T>,
    /// Three rows of column sums, by row modulo 3, and which row each holds.
    h: [Vec<T>; 3],
    h_row: [usize; 3],
    /// Column weights `e^(ψc(x) − ψc(x∓1))`, row weights `a·e^(ψr(y) − ψr(y∓1))`, and a.
    wl: Vec<T>,
    wr: Vec<T>,
    wu: Vec<T>,
    wd: Vec<T>,
    a: T,
    /// ψr per padded row: the layout's, plus each row's renormalisation.
    pub psi_row: Vec<f64>,
    /// The goal's v (u = 1): e^ψ at the goal.
    goal_value: T,
    /// Per padded row: the span [lo, hi] of its active cells and the goal (lo > hi when
    /// none), the span its column sums are needed over, and the least distance in it.
    span: Vec<(usize, usize)>,
    h_span: Vec<(usize, usize)>,
    row_min_dist: Vec<u32>,
    /// Per padded column, `e^(ψc − ψc of its block)` while a coarser field is taken over.
    col_factor: Vec<T>,
}

/// The weight of neighbour j in k's scale: `e^(ψk − ψj)`.
fn weight<T: Real>(psi: &[f64], k: usize, j: usize) -> T {
    T::of((psi[k] - psi[j]).exp())
}

/// A row index no ring slot holds.
const NO_ROW: usize = usize::MAX;
/// Rows are renormalised every this many iterations. The update is a weighted mean of a
/// cell and its neighbours (weights e^(±Δψ), Δψ < 1 between neighbours), and neighbouring
/// rows differ by a bounded factor (a cell gets at least a ninth of each neighbour), so a
/// row changes by a bounded factor an iteration; 8 iterations stay well inside `f32`'s
/// range (2^±126). A value that still overflowed is caught as lost precision (f64 again).
const RENORM_EVERY: u32 = 8;
/// A row whose largest value is off 1 by more than this power of two is brought back.
const RENORM_MIN_EXP: i32 = 16;

impl<T: Real> Field<T> {
    /// Runs `iterations` steps of the update with `a` and `b` (see the module doc) and
    /// leaves v in `self.v`.
    pub fn solve(&mut self, lay: &Layout, a: f64, b: f64, iterations: u32) {
        self.prepare(lay, a);
        self.run(lay, b, iterations);
    }

    /// Like [`Self::solve`], but v starts from `coarse`'s solution on `coarse_lay` (the 2×2
    /// blocks of `lay`, [`Coarse::coarsen`]), each cell its block's u in this level's ψ,
    /// and the front is not waited for: the iterations refine what the coarse level
    /// diffused.
    pub fn solve_from(
        &mut self,
        lay: &Layout,
        (a, b, iterations): (f64, f64, u32),
        coarse: &Field<T>,
        coarse_lay: &Layout,
    ) {
        self.prepare(lay, a);
        self.prolong(lay, coarse, coarse_lay);
        self.row_min_dist.iter_mut().for_each(|d| *d = 0);
        self.run(lay, b, iterations);
    }

    /// The iterations from the prepared state, with or without the decay term.
    fn run(&mut self, lay: &Layout, b: f64, iterations: u32) {
        let b = T::of(b);
        if b > T::ZERO {
            simd::iterate::<T, true>(self, lay, b, iterations);
        } else {
            simd::iterate::<T, false>(self, lay, b, iterations);
        }
    }

    /// v of every active cell from its block's: `v = v_c·e^(ψ − ψ_c)`, ψ_c with the coarse
    /// rows' renormalisation, which this level's rows take over (so the factor is about 1).
    fn prolong(&mut self, lay: &Layout, coarse: &Field<T>, coarse_lay: &Layout) {
        let renorm = |yc: usize| coarse.psi_row[yc] - coarse_lay.psi_row[yc];
        for y in 0..lay.ph {
            self.psi_row[y] = lay.psi_row[y] + renorm(block_of(y).min(coarse_lay.ph - 1));
        }
        self.row_weights(lay.ph);
        self.col_factor.clear();
        self.col_factor.extend((0..lay.pw).map(|x| {
            let xc = block_of(x).min(coarse_lay.pw - 1);
            T::of((lay.psi_col[x] - coarse_lay.psi_col[xc]).exp())
        }));
        let col_factor = &self.col_factor;
        for y in 1..lay.ph - 1 {
            let yc = block_of(y);
            let row_factor = T::of((lay.psi_row[y] - coarse_lay.psi_row[yc]).exp());
            let fine = &mut self.v[y * lay.pw..(y + 1) * lay.pw];
            let from = &coarse.v[yc * coarse_lay.pw..(yc + 1) * coarse_lay.pw];
            for (x, v) in fine.iter_mut().enumerate().take(lay.pw - 1).skip(1) {
                if lay.active[y * lay.pw + x] {
                    *v = from[block_of(x)] * col_factor[x] * row_factor;
                }
            }
        }
        let goal_row = lay.goal / lay.pw;
        self.goal_value = T::of(renorm(block_of(goal_row)).exp());
        self.v[lay.goal] = self.goal_value;
        self.next[lay.goal] = self.goal_value;
    }

    /// The iterations; `DECAY`: whether b is not 0 (the default is 0: a term less).
    #[inline(always)]
    fn iterate<const DECAY: bool>(&mut self, lay: &Layout, b: T, iterations: u32) {
        for t in 0..iterations {
            self.h_row = [NO_ROW; 3];
            for y in 1..lay.ph - 1 {
                let (lo, hi) = self.span[y];
                if lo > hi || self.row_min_dist[y] > t + 1 {
                    continue;
                }
                for yy in y - 1..=y + 1 {
                    self.column_sums(lay.pw, yy);
                }
                self.output_row::<DECAY>(lay.pw, y, b);
            }
            self.next[lay.goal] = self.goal_value;
            std::mem::swap(&mut self.v, &mut self.next);
            if (t + 1) % RENORM_EVERY == 0 {
                self.renormalise(lay);
            }
        }
    }

    /// Brings each row's largest value back near 1 by a power of two, folded into ψr: the
    /// rows the path crosses keep their precision whatever the field's range (ψ is fixed
    /// before the solve and only approximates it).
    fn renormalise(&mut self, lay: &Layout) {
        let goal_row = lay.goal / lay.pw;
        let mut changed = false;
        for y in 1..lay.ph - 1 {
            let (lo, hi) = self.span[y];
            if lo > hi {
                continue;
            }
            let row = &mut self.v[y * lay.pw + lo..=y * lay.pw + hi];
            let largest = T::max_of(row).to_f64();
            if largest <= 0.0 {
                continue;
            }
            let exponent = -(largest.log2().round() as i32);
            if exponent.abs() < RENORM_MIN_EXP {
                continue;
            }
            let scale = T::of(2f64.powi(exponent));
            for v in row.iter_mut() {
                *v = *v * scale;
            }
            self.psi_row[y] += f64::from(exponent) * std::f64::consts::LN_2;
            if y == goal_row {
                self.goal_value = self.goal_value * scale;
            }
            changed = true;
        }
        if changed {
            self.row_weights(lay.ph);
        }
    }

    /// The row weights `a·e^(ψr(y) − ψr(y∓1))` from `psi_row`.
    fn row_weights(&mut self, ph: usize) {
        self.wu.clear();
        self.wd.clear();
        self.wu.push(T::ZERO);
        self.wd.push(T::ZERO);
        for y in 1..ph - 1 {
            self.wu.push(self.a * weight(&self.psi_row, y, y - 1));
            self.wd.push(self.a * weight(&self.psi_row, y, y + 1));
        }
        self.wu.push(T::ZERO);
        self.wd.push(T::ZERO);
    }

    /// Buffers, weights (the row weights with `a` folded in) and spans for a solve.
    fn prepare(&mut self, lay: &Layout, a: f64) {
        let n = lay.pw * lay.ph;
        for buf in [&mut self.v, &mut self.next, &mut self.mask] {
            buf.clear();
            buf.resize(n, T::ZERO);
        }
        for (m, &on) in self.mask.iter_mut().zip(lay.active) {
            if on {
                *m = T::ONE;
            }
        }
        self.goal_value = T::ONE;
        self.v[lay.goal] = T::ONE;
        self.next[lay.goal] = T::ONE;
        for h in &mut self.h {
            h.clear();
            h.resize(lay.pw, T::ZERO);
        }
        let (pw, ph) = (lay.pw, lay.ph);
        self.wl.clear();
        self.wr.clear();
        self.wl.push(T::ZERO);
        self.wr.push(T::ZERO);
        for x in 1..pw - 1 {
            self.wl.push(weight(lay.psi_col, x, x - 1));
            self.wr.push(weight(lay.psi_col, x, x + 1));
        }
        self.wl.push(T::ZERO);
        self.wr.push(T::ZERO);
        self.a = T::of(a);
        self.psi_row.clear();
        self.psi_row.extend_from_slice(lay.psi_row);
        self.row_weights(ph);
        self.spans(lay);
    }

    /// The active span and least distance of every row, and the spans of column sums.
    fn spans(&mut self, lay: &Layout) {
        let (pw, ph) = (lay.pw, lay.ph);
        self.span.clear();
        self.row_min_dist.clear();
        for y in 0..ph {
            let (mut lo, mut hi, mut least) = (usize::MAX, 0, u32::MAX);
            for x in 1..pw.saturating_sub(1) {
                let k = y * pw + x;
                if lay.active[k] || k == lay.goal {
                    lo = lo.min(x);
                    hi = hi.max(x);
                    least = least.min(lay.dist[k]);
                }
            }
            self.span.push(whole_lanes((lo, hi), pw));
            self.row_min_dist.push(least);
        }
        self.h_span.clear();
        for y in 0..ph {
            let rows = y.saturating_sub(1)..=(y + 1).min(ph - 1);
            let lo = rows
                .clone()
                .map(|r| self.span[r].0)
                .min()
                .unwrap_or(usize::MAX);
            let hi = rows.map(|r| self.span[r].1).max().unwrap_or(0);
            self.h_span.push(whole_lanes((lo, hi), pw));
        }
    }

    /// h of row `y` over its span, into its ring slot (once per iteration).
    #[inline(always)]
    fn column_sums(&mut self, pw: usize, y: usize) {
        let slot = y % 3;
        if self.h_row[slot] == y {
            return;
        }
        self.h_row[slot] = y;
        let (lo, hi) = self.h_span[y];
        if lo > hi {
            return;
        }
        let v = &self.v[y * pw..(y + 1) * pw];
        let h = &mut self.h[slot][lo..=hi];
        let (left, mid, right) = (&v[lo - 1..hi], &v[lo..=hi], &v[lo + 1..=hi + 1]);
        let (wl, wr) = (&self.wl[lo..=hi], &self.wr[lo..=hi]);
        for (((((h, &l), &m), &r), &wl), &wr) in
            h.iter_mut().zip(left).zip(mid).zip(right).zip(wl).zip(wr)
        {
            *h = wl * l + m + wr * r;
        }
    }

    /// The update of row `y` over its span, from the column sums of rows y − 1 to y + 1.
    #[inline(always)]
    fn output_row<const DECAY: bool>(&mut self, pw: usize, y: usize, b: T) {
        let (lo, hi) = self.span[y];
        let (up, mid, down) = (
            &self.h[(y - 1) % 3][lo..=hi],
            &self.h[y % 3][lo..=hi],
            &self.h[(y + 1) % 3][lo..=hi],
        );
        let (wu, a, wd) = (self.wu[y], self.a, self.wd[y]);
        let row = y * pw;
        let v = &self.v[row + lo..=row + hi];
        let mask = &self.mask[row + lo..=row + hi];
        let out = &mut self.next[row + lo..=row + hi];
        for (((((o, &u), &m), &d), &v), &k) in
            out.iter_mut().zip(up).zip(mid).zip(down).zip(v).zip(mask)
        {
            let sum = wu * u + a * m + wd * d;
            let value = k * if DECAY { sum - b * v } else { sum };
            *o = if value < T::FLUSH { T::ZERO } else { value };
        }
    }
}

/// The field on `lay` after `iterations` iterations, solved first on the coarser levels of
/// `coarse` (each the 2×2 blocks of the one before): the coarsest runs the iterations a
/// walk needs to cover the same distances, a quarter per level (a coarse step is two fine
/// ones, so four times the variance), with four times the decay per step; each finer
/// level starts from the coarser one's field and refines it by `refine` iterations.
pub(super) fn solve_multilevel<T: Real>(
    field: &mut Field<T>,
    lay: &Layout,
    coarse: &mut [(Coarse, Field<T>)],
    (a, b, iterations): (f64, f64, u32),
    refine: u32,
) {
    let Some(((grid, coarse_field), coarser)) = coarse.split_first_mut() else {
        field.solve(lay, a, b, iterations);
        return;
    };
    grid.coarsen(lay);
    let coarse_lay = grid.layout();
    let coarse_steps = (a, 4.0 * b, iterations.div_ceil(4));
    solve_multilevel(coarse_field, &coarse_lay, coarser, coarse_steps, refine);
    field.solve_from(lay, (a, b, refine), coarse_field, &coarse_lay);
}

/// Runs the kernel compiled for the widest vector instructions this CPU has: the loops are
/// plain Rust, inlined (`#[inline(always)]`) into a function built with AVX-512 or AVX2
/// enabled, which the compiler vectorises 16 or 8 `f32` wide instead of the build's 4
/// (x86-64-v2).
#[allow(unsafe_code)]
mod simd {
    use super::{Field, Layout, Real};

    /// [`Field::iterate`] with the CPU's widest vector instructions.
    #[inline(always)]
    pub(super) fn iterate<T: Real, const DECAY: bool>(
        field: &mut Field<T>,
        lay: &Layout,
        b: T,
        iterations: u32,
    ) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the one precondition of a `target_feature` function is that the
                // CPU has the features, which was just detected.
                return unsafe { avx512::<T, DECAY>(field, lay, b, iterations) };
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: as above.
                return unsafe { avx2::<T, DECAY>(field, lay, b, iterations) };
            }
        }
        field.iterate::<DECAY>(lay, b, iterations);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx2")]
    fn avx512<T: Real, const DECAY: bool>(f: &mut Field<T>, lay: &Layout, b: T, n: u32) {
        f.iterate::<DECAY>(lay, b, n);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn avx2<T: Real, const DECAY: bool>(f: &mut Field<T>, lay: &Layout, b: T, n: u32) {
        f.iterate::<DECAY>(lay, b, n);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fine layout 5 × 3 (padded 16 × 5): a block is active when any of its cells is,
    /// holds the goal when one of its cells does, and takes its cells' least distance halved.
    #[test]
    fn coarse_blocks_take_any_active_cell_and_the_least_distance() {
        let pw = padded_width(5);
        let ph = 5;
        let mut active = vec![false; pw * ph];
        let mut dist = vec![u32::MAX; pw * ph];
        // Fine interior rows 1..=3, columns 1..=5; the goal at (1, 1).
        for (x, y, d) in [(2, 1, 1), (3, 1, 2), (4, 2, 3), (5, 3, 6), (1, 3, 5)] {
            active[y * pw + x] = true;
            dist[y * pw + x] = d;
        }
        let goal = pw + 1;
        dist[goal] = 0;
        let psi_col: Vec<f64> = (0..pw).map(|x| x as f64).collect();
        let psi_row: Vec<f64> = (0..ph).map(|y| 10.0 * y as f64).collect();
        let fine = Layout {
            pw,
            ph,
            active: &active,
            dist: &dist,
            goal,
            psi_col: &psi_col,
            psi_row: &psi_row,
        };
        let mut coarse = Coarse::default();
        coarse.coarsen(&fine);
        let lay = coarse.layout();
        assert_eq!((lay.pw, lay.ph), (padded_width(7), 4));
        let at = |x: usize, y: usize| y * lay.pw + x;
        // Block (1, 1) holds the goal (fine (1, 1)) and fine (2, 1): the goal, not active.
        assert_eq!(lay.goal, at(1, 1));
        assert!(!lay.active[at(1, 1)]);
        assert_eq!(lay.dist[at(1, 1)], 0);
        // Block (2, 1): fine (3, 1) d 2 and (4, 2) d 3 → active, 1.
        assert!(lay.active[at(2, 1)]);
        assert_eq!(lay.dist[at(2, 1)], 1);
        // Block (3, 2): fine (5, 3) d 6 → 3; block (1, 2): fine (1, 3) d 5 → 2.
        assert!(lay.active[at(3, 2)] && lay.active[at(1, 2)]);
        assert_eq!((lay.dist[at(3, 2)], lay.dist[at(1, 2)]), (3, 2));
        // Nothing else.
        assert_eq!(lay.active.iter().filter(|&&a| a).count(), 3);
        // ψ: the mean of the two fine columns (rows) a block covers.
        assert_eq!(lay.psi_col[2], 3.5);
        assert_eq!(lay.psi_row[1], 15.0);
        assert_eq!(lay.psi_row[2], 35.0);
    }
}
