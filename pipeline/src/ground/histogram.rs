//! The paper's ground points (2.2.2): row-histogram peaks in the bottom rows, reconstructed
//! to camera-frame points, and RANSAC over them (pairs without roll, eq. 2; triples with
//! roll) with a least-squares refit of the inliers (normal from the smallest eigenvector of
//! their scatter, height as their mean projection, eq. 3–4).
//!
//! On an open floor this alone finds the floor; in clutter the bottom rows' peaks may lie on
//! furniture, so the result is one seed of the dense search ([`super::search`]), not the
//! answer.

use super::{GroundConfig, plausible_plane};
use crate::camera::{CameraModel, Mount};
use crate::geometry::mount_from_plane;
use crate::stereo::DisparityImage;
use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// A floor point sampled from a row histogram.
#[derive(Debug, Clone, Copy)]
struct FloorSample {
    point: Vector3<f64>,
    depth: f64,
}

/// Least pixels a histogram peak (±1 bin) must hold.
const MIN_PEAK_PIXELS: u32 = 8;

/// The sampler's first state: any fixed non-zero value (xorshift), so that a run is
/// repeatable.
const RNG_SEED: u64 = 0x9e37_79b9_7f4a_7c15;

/// The row-histogram sampler and its RANSAC, with buffers allocated once.
#[derive(Debug)]
pub(super) struct HistogramFloor {
    rows: Vec<u32>,
    bins: usize,
    histogram: Vec<u32>,
    samples: Vec<FloorSample>,
    inlier_mask: Vec<bool>,
    best_mask: Vec<bool>,
    rng: u64,
}

/// The histogram RANSAC's floor: the mount and its inlier count.
#[derive(Debug, Clone, Copy)]
pub(super) struct HistogramFit {
    pub mount: Mount,
    pub inliers: usize,
}

impl HistogramFloor {
    /// Where the sampler's random sequence stands (a calibrator's saved state).
    pub(super) fn rng_state(&self) -> u64 {
        self.rng
    }

    /// Goes on from a saved sequence; 0 (which xorshift never reaches) keeps the seed.
    pub(super) fn set_rng_state(&mut self, state: u64) {
        self.rng = if state == 0 { RNG_SEED } else { state };
    }

    pub fn new(config: &GroundConfig, camera: &CameraModel) -> Self {
        let h = camera.height;
        let top = (f64::from(h) * (1.0 - config.bottom_fraction)) as u32;
        let bottom = h.saturating_sub(1 + crate::stereo::CENSUS_MARGIN_ROWS);
        let n = config.sample_rows;
        let rows = (0..n)
            .map(|i| top + (bottom.saturating_sub(top)) * i / (n - 1).max(1))
            .collect();
        let bins = (f64::from(camera.disparity_range()) / config.bin_px).ceil() as usize + 2;
        let max_samples = (config.sample_rows * config.column_bands) as usize;
        Self {
            rows,
            bins,
            histogram: vec![0; bins],
            samples: Vec::with_capacity(max_samples),
            inlier_mask: vec![false; max_samples],
            best_mask: vec![false; max_samples],
            rng: RNG_SEED,
        }
    }

    /// Number of ground points the last [`Self::fit`] sampled.
    pub fn sampled(&self) -> usize {
        self.samples.len()
    }

    /// Peak of the histogram of row `v` over columns [u0, u1), refined to the mean of the
    /// values within ±1 bin: (disparity, mean column).
    pub fn peak(
        &mut self,
        config: &GroundConfig,
        disparity: &DisparityImage,
        v: u32,
        (u0, u1): (u32, u32),
    ) -> Option<(f64, f64)> {
        self.histogram.fill(0);
        let bin = config.bin_px;
        let mut count = 0u32;
        for u in u0..u1 {
            if let Some(d) = disparity.get(u, v) {
                let b = (f64::from(d) / bin) as usize;
                if b < self.bins {
                    self.histogram[b] += 1;
                    count += 1;
                }
            }
        }
        let (peak, _) = self
            .histogram
            .iter()
            .enumerate()
            .skip(1)
            .max_by_key(|&(_, &n)| n)?;
        let lo = (peak.saturating_sub(1)) as f64 * bin;
        let hi = (peak + 2) as f64 * bin;
        let (mut sum_d, mut sum_u, mut n) = (0.0, 0.0, 0u32);
        for u in u0..u1 {
            if let Some(d) = disparity.get(u, v) {
                let d = f64::from(d);
                if d >= lo && d < hi {
                    sum_d += d;
                    sum_u += f64::from(u);
                    n += 1;
                }
            }
        }
        let share = f64::from(n) / f64::from(u1 - u0);
        (n >= MIN_PEAK_PIXELS && count > 0 && share >= config.min_peak_share)
            .then(|| (sum_d / f64::from(n), sum_u / f64::from(n)))
    }

    fn collect_samples(
        &mut self,
        config: &GroundConfig,
        camera: &CameraModel,
        disparity: &DisparityImage,
    ) {
        self.samples.clear();
        let bands = config.column_bands;
        let w = camera.width;
        for i in 0..self.rows.len() {
            let v = self.rows[i];
            for b in 0..bands {
                let band = (w * b / bands, w * (b + 1) / bands);
                if let Some((d, u)) = self.peak(config, disparity, v, band)
                    && d + camera.doffs_px > 0.5
                {
                    let point = Vector3::from(camera.point_from_pixel(u, f64::from(v), d));
                    self.samples.push(FloorSample {
                        point,
                        depth: point.z,
                    });
                }
            }
        }
    }

    fn next_index(&mut self, n: usize) -> usize {
        // xorshift64*: deterministic, so results repeat frame for frame.
        self.rng ^= self.rng >> 12;
        self.rng ^= self.rng << 25;
        self.rng ^= self.rng >> 27;
        (self.rng.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 33) as usize % n
    }

    /// Samples the row peaks of `disparity` and fits the floor through them: RANSAC over
    /// pairs (no roll) or triples (roll), then least squares on the inliers, twice.
    pub fn fit(
        &mut self,
        config: &GroundConfig,
        camera: &CameraModel,
        disparity: &DisparityImage,
    ) -> Option<HistogramFit> {
        self.collect_samples(config, camera, disparity);
        let n = self.samples.len();
        let needed = config.min_inliers as usize;
        if n < needed.max(3) {
            return None;
        }
        let mut best = 0usize;
        self.best_mask[..n].fill(false);
        for _ in 0..config.ransac_iterations {
            let i = self.next_index(n);
            let j = self.next_index(n);
            let k = self.next_index(n);
            let (a, b) = (self.samples[i].point, self.samples[j].point);
            let normal = if config.estimate_roll {
                if i == j || j == k || i == k {
                    continue;
                }
                (b - a).cross(&(self.samples[k].point - a))
            } else {
                if i == j {
                    continue;
                }
                // The paper's pair: the difference vector and the baseline span the floor.
                (b - a).cross(&Vector3::x())
            };
            let Some(normal) = orient_up(normal) else {
                continue;
            };
            let h = -normal.dot(&a);
            if !plausible_plane(config, &normal, h) {
                continue;
            }
            let count = self.mark_inliers(config, &normal, h);
            if count > best {
                best = count;
                self.best_mask[..n].copy_from_slice(&self.inlier_mask[..n]);
            }
        }
        if best < needed {
            return None;
        }
        let mut mask_count = best;
        let mut fit = None;
        for _ in 0..2 {
            let (normal, h) = self.least_squares(config, mask_count)?;
            fit = Some((normal, h));
            mask_count = self.mark_inliers(config, &normal, h);
            if mask_count < needed {
                return None;
            }
            self.best_mask[..n].copy_from_slice(&self.inlier_mask[..n]);
        }
        let (normal, h) = fit?;
        Some(HistogramFit {
            mount: mount_from_plane(normal.into(), h),
            inliers: mask_count,
        })
    }

    fn mark_inliers(&mut self, config: &GroundConfig, normal: &Vector3<f64>, h: f64) -> usize {
        let tol = config.inlier_distance_m;
        let mut count = 0;
        for (s, m) in self.samples.iter().zip(self.inlier_mask.iter_mut()) {
            let dist = (normal.dot(&s.point) + h).abs();
            *m = dist <= tol * s.depth.max(1.0).powi(2);
            count += usize::from(*m);
        }
        count
    }

    /// Plane through the inliers of `best_mask`: centroid and the normal that minimises the
    /// squared distances (with zero roll: constrained to contain the baseline direction).
    fn least_squares(&self, config: &GroundConfig, count: usize) -> Option<(Vector3<f64>, f64)> {
        if count < 3 {
            return None;
        }
        let inliers = || {
            self.samples
                .iter()
                .zip(&self.best_mask)
                .filter(|(_, m)| **m)
                .map(|(s, _)| s.point)
        };
        let centroid = inliers().sum::<Vector3<f64>>() / count as f64;
        let scatter: Matrix3<f64> = inliers()
            .map(|p| {
                let q = p - centroid;
                q * q.transpose()
            })
            .sum();
        let normal = if config.estimate_roll {
            smallest_eigenvector(scatter)
        } else {
            // Normal in the y–z plane: the smallest eigenvector of the 2×2 block.
            let block = scatter.fixed_view::<2, 2>(1, 1).into_owned();
            let eig = SymmetricEigen::new(block);
            let i = eig.eigenvalues.imin();
            let e = eig.eigenvectors.column(i);
            Vector3::new(0.0, e[0], e[1])
        };
        let normal = orient_up(normal)?;
        let h = -normal.dot(&centroid);
        plausible_plane(config, &normal, h).then_some((normal, h))
    }
}

/// Eigenvector of the smallest eigenvalue of a symmetric 3×3 matrix.
fn smallest_eigenvector(m: Matrix3<f64>) -> Vector3<f64> {
    let eig = SymmetricEigen::new(m);
    eig.eigenvectors.column(eig.eigenvalues.imin()).into_owned()
}

/// Unit normal pointing up (towards −y in the camera frame).
fn orient_up(v: Vector3<f64>) -> Option<Vector3<f64>> {
    let n = v.try_normalize(1e-12)?;
    Some(if n.y > 0.0 { -n } else { n })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smallest_eigenvector_is_the_thin_axis() {
        // Points spread in x and z, thin in y: the normal is y.
        let cov = Matrix3::new(4.0, 0.1, 0.2, 0.1, 0.01, 0.05, 0.2, 0.05, 3.0);
        let n = smallest_eigenvector(cov);
        assert!(n.y.abs() > 0.99, "{n:?}");
    }
}
