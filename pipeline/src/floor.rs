//! Floor suppression and pixel classification (paper 2.3, Fig. 2), with the paper's future
//! work: an adaptive tolerance.
//!
//! The floor's disparity is predicted per pixel from the floor model (eq. 6 generalised with
//! roll, see [`crate::geometry`]). A point at pixel (u, v) with disparity d stands
//! `h = H · (d − d_floor) / (d + doffs)` above the floor, so a height band of `band_m` metres
//! around the floor is a disparity band that widens with the floor's disparity: near rows
//! get a wide band, far rows a narrow one (the fixed disparity range of the paper made small
//! far objects vanish). The band never gets narrower than the matcher's noise,
//! `disparity_noise_px`.
//!
//! Classes (Fig. 2): region III floor and flat things on it; region I above the robot
//! (ignored); region II positive obstacles; region IV below the floor (negative obstacles:
//! a stair going down, a hole). In the columns at the left edge where the matcher could
//! not search the whole disparity range (see
//! [`crate::stereo::DisparityImage::full_range_from_u`]) a surface nearer than the searched
//! range is matched too far and reads as below the floor; the matcher's occlusion rule
//! drops most such matches, and below-floor pixels left there are ignored, not drops.
//! Texture gaps: connected regions without disparity where the
//! floor should be seen, whose floor area exceeds the robot's footprint (the paper's
//! white-plane alarm).

use crate::camera::CameraModel;
use crate::geometry::NearestToOrigin;
use crate::ground::FloorModel;
use crate::stereo::DisparityImage;

/// Errors of the floor stage.
#[derive(Debug, thiserror::Error)]
pub enum FloorError {
    #[error("floor config {field} = {value} is out of range: {expected}")]
    Config {
        field: &'static str,
        value: f64,
        expected: &'static str,
    },
    #[error(
        "disparity image is {width}x{height}, the camera is {expected_width}x{expected_height}"
    )]
    Size {
        width: u32,
        height: u32,
        expected_width: u32,
        expected_height: u32,
    },
}

/// Configuration of [`FloorClassifier`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FloorConfig {
    /// Half-height of the floor band, metres: a newspaper is floor, a 5 cm book is not.
    pub band_m: f64,
    /// Disparity noise of the matcher, pixels: the band is never narrower.
    pub disparity_noise_px: f64,
    /// Robot height, metres: anything higher is region I and ignored.
    /// In a pipeline config file this is derived (`[robot]`, `max_disparity`): setting it
    /// there is an error.
    #[serde(deserialize_with = "crate::pipeline::derived_field", skip_serializing)]
    pub robot_height_m: f64,
    /// Robot diameter, metres (default: the Nomad Scout).
    /// In a pipeline config file this is derived (`[robot]`, `max_disparity`): setting it
    /// there is an error.
    #[serde(deserialize_with = "crate::pipeline::derived_field", skip_serializing)]
    pub robot_diameter_m: f64,
    /// Farthest obstacle considered, metres along the floor.
    pub max_range_m: f64,
    /// Farthest floor checked for texture gaps, metres along the floor.
    pub gap_max_range_m: f64,
}

impl Default for FloorConfig {
    fn default() -> Self {
        Self {
            band_m: 0.03,
            disparity_noise_px: 0.35,
            robot_height_m: 0.6,
            robot_diameter_m: 0.41,
            max_range_m: 5.0,
            gap_max_range_m: 3.0,
        }
    }
}

/// Rows per band of [`FloorClassifier::classify`]'s parallel loop: enough work per task
/// (~20 µs) that handing it out costs little.
const CLASSIFY_BAND_ROWS: usize = 8;

/// What classifies a pixel in one frame: the floor model, the height band and the ranges.
#[derive(Debug, Clone, Copy)]
struct RowRule<'a> {
    frame: crate::geometry::GroundFrame,
    plane: crate::geometry::FloorDisparityPlane,
    /// The learned per-row floor disparity, when the model is learned.
    profile: Option<&'a [f32]>,
    height: f64,
    doffs: f64,
    noise_px: f64,
    band_m: f64,
    robot_height_m: f64,
    d_far: f64,
    d_gap_far: f64,
    full_range_from_u: u32,
}

impl RowRule<'_> {
    /// Classifies row `v` (`values`) into `classes` and its gap candidates into `gaps`;
    /// returns the row's obstacle pixels.
    fn classify_row(
        &self,
        v: usize,
        values: &[f32],
        classes: &mut [PixelClass],
        gaps: &mut [u8],
    ) -> usize {
        let learned = self.profile.map(|p| f64::from(p[v]));
        let vf = v as f64;
        let n = values.len();
        let (classes, gaps) = (&mut classes[..n], &mut gaps[..n]);
        let mut obstacles = 0;
        for u in 0..n {
            let uf = u as f64;
            let d_floor = learned.unwrap_or_else(|| self.plane.at(uf, vf));
            let d = values[u];
            if !crate::stereo::is_valid_disparity(d) {
                classes[u] = PixelClass::NoData;
                // Floor expected and matchable here (not off the right image's edge).
                let floor_visible = d_floor > 0.0 && uf >= d_floor;
                gaps[u] = u8::from(floor_visible && d_floor >= self.d_gap_far);
                continue;
            }
            gaps[u] = 0;
            let class = self.class_of(u as u32, (uf, vf), f64::from(d), d_floor);
            obstacles += usize::from(matches!(class, PixelClass::Positive | PixelClass::Negative));
            classes[u] = class;
        }
        obstacles
    }

    /// The class of pixel (u, v) with disparity `d` where the floor's is `d_floor`.
    #[inline]
    fn class_of(&self, u: u32, (uf, vf): (f64, f64), d: f64, d_floor: f64) -> PixelClass {
        let (height, doffs) = (self.height, self.doffs);
        if d_floor > 0.0 {
            // h = H (d − d_f) / (d + doffs), or from the ray where no floor is known.
            let above = height * (d - d_floor) / (d + doffs);
            let noise_h = height * self.noise_px / (d + doffs);
            let band = self.band_m.max(noise_h);
            if above.abs() <= band {
                PixelClass::Floor
            } else if d < self.d_far || above > self.robot_height_m {
                PixelClass::Ignored
            } else if above > 0.0 {
                PixelClass::Positive
            } else if u < self.full_range_from_u {
                // The match could not search the whole range here: the pixel may be a
                // nearer surface that the right camera does not see, matched too far.
                // Below the floor is then no evidence of a drop.
                PixelClass::Ignored
            } else {
                PixelClass::Negative
            }
        } else {
            // Above the horizon (or no learned floor in this row): height from the ray.
            let above = self.frame.height_above_floor(uf, vf, d);
            if d < self.d_far || above > self.robot_height_m {
                PixelClass::Ignored
            } else if above > self.band_m {
                PixelClass::Positive
            } else {
                PixelClass::Floor
            }
        }
    }
}

/// The class of a pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum PixelClass {
    /// No disparity.
    NoData = 0,
    /// Region III: floor and flat things on it.
    Floor = 1,
    /// Region I (above the robot) or beyond the range.
    Ignored = 2,
    /// Region II: positive obstacle.
    Positive = 3,
    /// Region IV: below the floor (negative obstacle).
    Negative = 4,
}

/// A region without disparity where the floor should be visible.
#[derive(Debug, Clone, PartialEq)]
pub struct TextureGap {
    /// Image box, pixels: [u0, v0, u1, v1] inclusive.
    pub bbox_px: [u32; 4],
    /// Floor area it covers, square metres.
    pub area_m2: f64,
    /// Nearest floor distance it covers, metres.
    pub nearest_m: f64,
}

/// Classifies pixels against the floor and finds texture gaps; buffers allocated once.
#[derive(Debug)]
pub struct FloorClassifier {
    config: FloorConfig,
    camera: CameraModel,
    classes: Vec<PixelClass>,
    gap_mask: Vec<u8>,
    stack: Vec<u32>,
    gaps: Vec<TextureGap>,
    obstacle_pixels: usize,
}

impl FloorClassifier {
    pub fn new(config: FloorConfig, camera: &CameraModel) -> Result<Self, FloorError> {
        let c = &config;
        for (field, v, lo, hi, expected) in [
            ("band_m", c.band_m, 0.0, 1.0, "0 to 1 metre"),
            (
                "disparity_noise_px",
                c.disparity_noise_px,
                0.0,
                16.0,
                "0 to 16 pixels",
            ),
            (
                "robot_height_m",
                c.robot_height_m,
                0.01,
                10.0,
                "0.01 to 10 metres",
            ),
            (
                "robot_diameter_m",
                c.robot_diameter_m,
                0.01,
                10.0,
                "0.01 to 10 metres",
            ),
            (
                "max_range_m",
                c.max_range_m,
                0.1,
                100.0,
                "0.1 to 100 metres",
            ),
            (
                "gap_max_range_m",
                c.gap_max_range_m,
                0.0,
                100.0,
                "0 to 100 metres",
            ),
        ] {
            if !(v.is_finite() && v >= lo && v <= hi) {
                return Err(FloorError::Config {
                    field,
                    value: v,
                    expected,
                });
            }
        }
        let n = camera.width as usize * camera.height as usize;
        Ok(Self {
            config,
            camera: camera.clone(),
            classes: vec![PixelClass::NoData; n],
            gap_mask: vec![0; n],
            stack: Vec::with_capacity(n),
            gaps: Vec::new(),
            obstacle_pixels: 0,
        })
    }

    pub fn config(&self) -> &FloorConfig {
        &self.config
    }

    /// Per-pixel classes of the last frame, row-major.
    pub fn classes(&self) -> &[PixelClass] {
        &self.classes
    }

    /// Texture gaps of the last frame.
    pub fn gaps(&self) -> &[TextureGap] {
        &self.gaps
    }

    /// Fraction of the image's pixels classified as obstacle (II or IV) in the last frame.
    pub fn obstacle_fraction(&self) -> f64 {
        self.obstacle_pixels as f64 / self.classes.len().max(1) as f64
    }

    /// Classifies every pixel of `disparity` against `floor`. `floor_noise_px`, the
    /// disparity scatter measured on this frame's floor (σ), widens the band where the
    /// matcher is noisier than `disparity_noise_px`.
    pub fn classify(
        &mut self,
        disparity: &DisparityImage,
        floor: &FloorModel<'_>,
        floor_noise_px: Option<f64>,
    ) -> Result<(), FloorError> {
        let (w, h) = (self.camera.width, self.camera.height);
        if disparity.width() != w || disparity.height() != h {
            return Err(FloorError::Size {
                width: disparity.width(),
                height: disparity.height(),
                expected_width: w,
                expected_height: h,
            });
        }
        let rule = self.row_rule(disparity, floor, floor_noise_px);
        let w = w as usize;
        let band = CLASSIFY_BAND_ROWS * w;
        // Rows are classified independently: bands of them run in parallel.
        use rayon::prelude::*;
        let obstacles = self
            .classes
            .par_chunks_mut(band)
            .zip(self.gap_mask.par_chunks_mut(band))
            .zip(disparity.values().par_chunks(band))
            .enumerate()
            .map(|(b, ((classes, gaps), values))| {
                let rows = classes
                    .chunks_exact_mut(w)
                    .zip(gaps.chunks_exact_mut(w))
                    .zip(values.chunks_exact(w));
                rows.enumerate()
                    .map(|(k, ((c, g), d))| rule.classify_row(b * CLASSIFY_BAND_ROWS + k, d, c, g))
                    .sum::<usize>()
            })
            .sum();
        self.obstacle_pixels = obstacles;
        self.find_gaps(floor);
        Ok(())
    }

    /// The per-pixel rule of [`Self::classify`] for this frame.
    fn row_rule<'a>(
        &self,
        disparity: &DisparityImage,
        floor: &'a FloorModel<'a>,
        floor_noise_px: Option<f64>,
    ) -> RowRule<'a> {
        let c = &self.config;
        let doffs = self.camera.doffs_px;
        /// Measured σ × this covers ~99 % of floor pixels (2.5σ): floor speckle left as
        /// obstacle would join real obstacles into one cluster.
        const NOISE_SIGMAS: f64 = 3.0;
        let fb = self.camera.fx * self.camera.baseline_m;
        let frame = floor.frame();
        RowRule {
            frame: *frame,
            plane: frame.floor_plane(),
            profile: match floor {
                FloorModel::Learned { profile, .. } => Some(profile),
                FloorModel::Plane(_) => None,
            },
            height: frame.height_m(),
            doffs,
            noise_px: c
                .disparity_noise_px
                .max(floor_noise_px.unwrap_or(0.0) * NOISE_SIGMAS),
            band_m: c.band_m,
            robot_height_m: c.robot_height_m,
            // Disparity of the farthest obstacle considered.
            d_far: fb / c.max_range_m - doffs,
            d_gap_far: if c.gap_max_range_m > 0.0 {
                fb / c.gap_max_range_m - doffs
            } else {
                f64::INFINITY
            },
            full_range_from_u: disparity.full_range_from_u(),
        }
    }

    /// Connected regions of `gap_mask` whose floor area is at least the robot's footprint.
    fn find_gaps(&mut self, floor: &FloorModel<'_>) {
        self.gaps.clear();
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        let frame = *floor.frame();
        let r = self.config.robot_diameter_m / 2.0;
        let footprint = std::f64::consts::PI * r * r;
        let (fx, fy) = (self.camera.fx, self.camera.fy);
        let height = frame.height_m();
        for seed in 0..w * h {
            if self.gap_mask[seed] != 1 {
                continue;
            }
            self.stack.clear();
            self.stack.push(seed as u32);
            self.gap_mask[seed] = 2;
            let mut i = 0;
            let (mut u0, mut v0, mut u1, mut v1) = (usize::MAX, usize::MAX, 0, 0);
            let mut area = 0.0;
            let mut nearest = NearestToOrigin::NONE;
            let (mut xmin, mut xmax, mut ymin, mut ymax) = (
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
            );
            while i < self.stack.len() {
                let p = self.stack[i] as usize;
                i += 1;
                let (x, y) = (p % w, p / w);
                (u0, v0, u1, v1) = (u0.min(x), v0.min(y), u1.max(x), v1.max(y));
                if let Some(z) = frame.floor_depth(x as f64, y as f64) {
                    // Floor area seen by one pixel: Z³ / (fx · fy · H).
                    area += z * z * z / (fx * fy * height);
                }
                if let Some(g) = frame.floor_point_of_ray(x as f64, y as f64) {
                    nearest.add(g[0], g[1]);
                    (xmin, xmax, ymin, ymax) = (
                        xmin.min(g[0]),
                        xmax.max(g[0]),
                        ymin.min(g[1]),
                        ymax.max(g[1]),
                    );
                }
                let visit = |q: usize| {
                    if self.gap_mask[q] == 1 {
                        self.gap_mask[q] = 2;
                        self.stack.push(q as u32);
                    }
                };
                crate::image::for_each_neighbour4(p, w, h, visit);
            }
            // Larger than the robot's footprint: the area, and wide and deep enough to hide it.
            if area >= footprint && (xmax - xmin) >= r && (ymax - ymin) >= r {
                self.gaps.push(TextureGap {
                    bbox_px: [u0 as u32, v0 as u32, u1 as u32, v1 as u32],
                    area_m2: area,
                    nearest_m: nearest.distance(),
                });
            }
        }
    }
}
