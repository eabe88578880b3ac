//! Region segmentation into obstacle clusters (paper 2.4–2.5).
//!
//! The paper connects obstacle pixels that are close in the image (gap ε_c, eq. 7) and in
//! space (gap ε_d, the disparity constraint), both half the robot's size. ε_c is the image
//! projection of ε_d at the local depth (`ε_c = ε_d · fx / Z`), so two points within ε_d in
//! space at a similar depth are also within ε_c in the image; the spatial test is the one
//! that decides. We evaluate it on a voxel grid in the ground frame whose cells are ε_d / 2:
//! obstacle pixels mark their cell, and 26-connected occupied cells form a cluster. Points
//! closer than ε_d are joined across texture gaps, while objects that overlap in the image
//! but lie more than ε_d apart in depth (the paper's desk and box) stay apart. Positive and
//! negative obstacles are segmented separately.
//!
//! Each cluster carries its centroid, extent and nearest distance in the ground frame
//! (section 2.5: middle point, extension d_x, d_y, depth range d_z), its image box and
//! disparity range; negative clusters also carry the floor area that is unsafe: where the
//! rays through the hole meet the floor plane.

use crate::camera::CameraModel;
use crate::floor::PixelClass;
use crate::geometry::{GroundFrame, NearestToOrigin};
use crate::ground::FloorModel;
use crate::stereo::DisparityImage;

/// Errors of the segmentation stage.
#[derive(Debug, thiserror::Error)]
pub enum SegmentError {
    #[error("segment config {field} = {value} is out of range: {expected}")]
    Config {
        field: &'static str,
        value: f64,
        expected: &'static str,
    },
    #[error(
        "inputs are {width}x{height} ({classes} classes), the camera is {expected_width}x{expected_height}"
    )]
    Size {
        width: u32,
        height: u32,
        classes: usize,
        expected_width: u32,
        expected_height: u32,
    },
}

/// Configuration of [`Segmenter`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SegmentConfig {
    /// Robot diameter, metres: ε_d is half of it.
    /// In a pipeline config file this is derived (`[robot]`, `max_disparity`): setting it
    /// there is an error.
    #[serde(deserialize_with = "crate::pipeline::derived_field", skip_serializing)]
    pub robot_diameter_m: f64,
    /// Clusters with fewer pixels are dropped (label 2).
    pub min_pixels: u32,
    /// A voxel takes part only when this many obstacle pixels fall in it: real surfaces
    /// fill their voxels densely, stray floor-noise pixels scatter thinly over many.
    pub min_voxel_pixels: u32,
    /// Extent of the grid ahead and to each side, metres.
    pub range_m: f64,
    /// Lowest and highest point kept, metres above the floor.
    pub min_z_m: f64,
    pub max_z_m: f64,
}

impl Default for SegmentConfig {
    fn default() -> Self {
        Self {
            robot_diameter_m: 0.41,
            min_pixels: 60,
            min_voxel_pixels: 5,
            range_m: 6.0,
            min_z_m: -1.5,
            max_z_m: 2.5,
        }
    }
}

/// Positive (region II) or negative (region IV) obstacle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ClusterKind {
    Positive,
    Negative,
}

/// One obstacle cluster. Ground frame, metres.
#[derive(Debug, Clone, PartialEq)]
pub struct Cluster {
    pub id: u32,
    pub kind: ClusterKind,
    pub centroid_m: [f64; 3],
    pub min_m: [f64; 3],
    pub max_m: [f64; 3],
    /// Distance from the robot (ground-frame origin) to the nearest point, on the floor.
    pub nearest_m: f64,
    pub pixels: u32,
    /// [u0, v0, u1, v1], inclusive.
    pub bbox_px: [u32; 4],
    pub disparity_range: [f32; 2],
    /// Negative clusters: the floor area (min and max corners, z = 0) that is unsafe.
    pub unsafe_area_m: Option<([f64; 2], [f64; 2])>,
}

#[derive(Debug, Clone, Copy)]
struct Accum {
    kind: ClusterKind,
    pixels: u32,
    sum: [f64; 3],
    min: [f64; 3],
    max: [f64; 3],
    nearest: NearestToOrigin,
    bbox: [u32; 4],
    drange: [f32; 2],
    unsafe_min: [f64; 2],
    unsafe_max: [f64; 2],
}

impl Accum {
    fn new(kind: ClusterKind) -> Self {
        Self {
            kind,
            pixels: 0,
            sum: [0.0; 3],
            min: [f64::INFINITY; 3],
            max: [f64::NEG_INFINITY; 3],
            nearest: NearestToOrigin::NONE,
            bbox: [u32::MAX, u32::MAX, 0, 0],
            drange: [f32::INFINITY, f32::NEG_INFINITY],
            unsafe_min: [f64::INFINITY; 2],
            unsafe_max: [f64::NEG_INFINITY; 2],
        }
    }

    /// Adds pixel (u, v) of disparity `d` at ground point `g`; `dense` when its voxel
    /// holds enough pixels to count towards the extent.
    fn add(&mut self, [u, v]: [u32; 2], d: f32, g: [f64; 3], dense: bool, frame: &GroundFrame) {
        self.pixels += 1;
        for (j, &gj) in g.iter().enumerate() {
            self.sum[j] += gj;
            if dense {
                self.min[j] = self.min[j].min(gj);
                self.max[j] = self.max[j].max(gj);
            }
        }
        self.bbox = [
            self.bbox[0].min(u),
            self.bbox[1].min(v),
            self.bbox[2].max(u),
            self.bbox[3].max(v),
        ];
        self.drange = [self.drange[0].min(d), self.drange[1].max(d)];
        if self.kind == ClusterKind::Negative {
            if let Some(f) = frame.floor_point_of_ray(f64::from(u), f64::from(v)) {
                self.unsafe_min = [self.unsafe_min[0].min(f[0]), self.unsafe_min[1].min(f[1])];
                self.unsafe_max = [self.unsafe_max[0].max(f[0]), self.unsafe_max[1].max(f[1])];
                self.nearest.add(f[0], f[1]);
            }
        } else if dense {
            self.nearest.add(g[0], g[1]);
        }
    }

    /// The cluster these statistics describe.
    fn cluster(&self, id: u32) -> Cluster {
        let n = f64::from(self.pixels);
        let centroid = [self.sum[0] / n, self.sum[1] / n, self.sum[2] / n];
        Cluster {
            id,
            kind: self.kind,
            centroid_m: centroid,
            // A cluster of sparse voxels only: fall back to its centroid.
            min_m: if self.min[0].is_finite() {
                self.min
            } else {
                centroid
            },
            max_m: if self.max[0].is_finite() {
                self.max
            } else {
                centroid
            },
            nearest_m: Some(self.nearest.distance())
                .filter(|d| d.is_finite())
                .unwrap_or_else(|| centroid[0].hypot(centroid[1])),
            pixels: self.pixels,
            bbox_px: self.bbox,
            disparity_range: self.drange,
            unsafe_area_m: (self.kind == ClusterKind::Negative && self.unsafe_min[0].is_finite())
                .then_some((self.unsafe_min, self.unsafe_max)),
        }
    }
}

/// No voxel / no component.
const NONE: u32 = u32::MAX;
/// Marks a floor sample's ground cell in `pixel_voxel` during phase 1 (voxel and cell
/// indices stay below 2^26: the grid has under 64M voxels).
const FLOOR_CELL: u32 = 1 << 31;
/// Rows per band of phase 1's parallel loop.
const VOXEL_BAND_ROWS: usize = 8;
/// Occupancy bits of a voxel, per obstacle kind.
const BIT_POSITIVE: u8 = 1;
const BIT_NEGATIVE: u8 = 2;
/// A voxel counts towards a cluster's extent when it holds at least this many pixels.
const MIN_EXTENT_VOXEL_PIXELS: u32 = 8;
/// Voxels reaching below this height, metres, are near the floor: there the tails of the
/// matcher's floor noise pass the floor band, thinly spread over floor that is plainly seen.
const LOW_VOXEL_BELOW_M: f64 = 0.25;
/// A near-floor voxel takes part only when its obstacle pixels are at least this share of
/// the floor pixels seen in the same ground cell (x, y). A real low object (a book, a
/// scooter's deck) hides the floor it stands on; noise is a few percent of the floor.
const LOW_VOXEL_FLOOR_SHARE: f64 = 0.4;
/// Floor pixels are counted on this grid (each counts for STEP² pixels).
const FLOOR_SAMPLE_STEP: u32 = 2;

/// The segmentation stage; the voxel grid and label buffers are allocated once.
#[derive(Debug)]
pub struct Segmenter {
    config: SegmentConfig,
    camera: CameraModel,
    cell_m: f64,
    dims: [usize; 3],
    occupancy: Vec<u8>,
    component: [Vec<u32>; 2],
    touched: Vec<u32>,
    /// Obstacle pixels per voxel.
    voxel_pixels: Vec<u32>,
    /// Floor pixels per ground cell (x, y) of the voxel grid.
    floor_cells: Vec<u32>,
    pixel_voxel: Vec<u32>,
    stack: Vec<u32>,
    accums: Vec<Accum>,
    cluster_of_component: Vec<u32>,
    clusters: Vec<Cluster>,
    labels: Vec<u16>,
}

/// Label values of [`Segmenter::labels`] (the CLI's LABELS.png).
pub mod label {
    pub const NO_DISPARITY: u16 = 0;
    pub const FLOOR: u16 = 1;
    pub const IGNORED: u16 = 2;
    /// Cluster k has label `CLUSTER_BASE + k`.
    pub const CLUSTER_BASE: u16 = 3;
}

impl Segmenter {
    pub fn new(config: SegmentConfig, camera: &CameraModel) -> Result<Self, SegmentError> {
        let c = &config;
        for (field, v, ok, expected) in [
            (
                "robot_diameter_m",
                c.robot_diameter_m,
                c.robot_diameter_m > 0.02 && c.robot_diameter_m < 10.0,
                "0.02 to 10 metres",
            ),
            (
                "range_m",
                c.range_m,
                c.range_m > 0.1 && c.range_m <= 50.0,
                "0.1 to 50 metres",
            ),
            ("min_z_m", c.min_z_m, c.min_z_m < 0.0, "below 0"),
            (
                "max_z_m",
                c.max_z_m,
                c.max_z_m > 0.0 && c.max_z_m <= 20.0,
                "0 to 20 metres",
            ),
        ] {
            if !(v.is_finite() && ok) {
                return Err(SegmentError::Config {
                    field,
                    value: v,
                    expected,
                });
            }
        }
        let cell_m = c.robot_diameter_m / 4.0;
        let dims = [
            (c.range_m / cell_m).ceil() as usize + 1,
            (2.0 * c.range_m / cell_m).ceil() as usize + 1,
            ((c.max_z_m - c.min_z_m) / cell_m).ceil() as usize + 1,
        ];
        let voxels = dims[0] * dims[1] * dims[2];
        if voxels > 64_000_000 {
            return Err(SegmentError::Config {
                field: "range_m",
                value: c.range_m,
                expected: "a grid under 64M voxels (shorter range or larger robot)",
            });
        }
        let n = camera.width as usize * camera.height as usize;
        Ok(Self {
            cell_m,
            dims,
            occupancy: vec![0; voxels],
            component: [vec![NONE; voxels], vec![NONE; voxels]],
            touched: Vec::new(),
            voxel_pixels: vec![0; voxels],
            floor_cells: vec![0; dims[0] * dims[1]],
            pixel_voxel: vec![NONE; n],
            stack: Vec::new(),
            accums: Vec::new(),
            cluster_of_component: Vec::new(),
            clusters: Vec::new(),
            labels: vec![0; n],
            camera: camera.clone(),
            config,
        })
    }

    /// Clusters of the last frame.
    pub fn clusters(&self) -> &[Cluster] {
        &self.clusters
    }

    /// Per-pixel labels of the last frame (see [`label`]).
    pub fn labels(&self) -> &[u16] {
        &self.labels
    }

    fn voxel_of(&self, g: [f64; 3]) -> Option<usize> {
        let c = &self.config;
        let per_m = self.cell_m.recip();
        let ix = g[0] * per_m;
        let iy = (g[1] + c.range_m) * per_m;
        let iz = (g[2] - c.min_z_m) * per_m;
        if ix < 0.0 || iy < 0.0 || iz < 0.0 {
            return None;
        }
        // Through u32: f64 to usize has no single instruction on x86-64, and a value past
        // u32::MAX saturates to it, out of the grid as it should be.
        let (ix, iy, iz) = (ix as u32 as usize, iy as u32 as usize, iz as u32 as usize);
        (ix < self.dims[0] && iy < self.dims[1] && iz < self.dims[2])
            .then(|| (ix * self.dims[1] + iy) * self.dims[2] + iz)
    }

    /// Whether voxel `vx` takes part in clusters: dense enough, and near the floor only
    /// where it outweighs the floor seen in its ground cell.
    fn takes_part(&self, vx: usize, min_voxel: u32) -> bool {
        let pixels = self.voxel_pixels[vx];
        if pixels < min_voxel {
            return false;
        }
        let z_bottom = self.config.min_z_m + (vx % self.dims[2]) as f64 * self.cell_m;
        z_bottom >= LOW_VOXEL_BELOW_M
            || f64::from(pixels)
                >= LOW_VOXEL_FLOOR_SHARE * f64::from(self.floor_cells[vx / self.dims[2]])
    }

    /// Segments the obstacle pixels of `classes` into clusters.
    #[allow(clippy::needless_range_loop)] // x, y, z updated together per axis
    pub fn segment(
        &mut self,
        disparity: &DisparityImage,
        classes: &[PixelClass],
        floor: &FloorModel<'_>,
    ) -> Result<&[Cluster], SegmentError> {
        let (w, h) = (self.camera.width, self.camera.height);
        if disparity.width() != w || disparity.height() != h || classes.len() != (w * h) as usize {
            return Err(SegmentError::Size {
                width: disparity.width(),
                height: disparity.height(),
                classes: classes.len(),
                expected_width: w,
                expected_height: h,
            });
        }
        let frame = *floor.frame();
        self.clear_last_frame();
        self.mark_voxels(disparity, classes, &frame);
        self.connect_components();
        self.accumulate(disparity, classes, &frame);
        self.keep_clusters();
        self.label_pixels(classes);
        Ok(&self.clusters)
    }

    /// Clears what the last frame touched.
    fn clear_last_frame(&mut self) {
        for &v in &self.touched {
            let v = v as usize;
            self.occupancy[v] = 0;
            self.voxel_pixels[v] = 0;
            self.component[0][v] = NONE;
            self.component[1][v] = NONE;
        }
        self.touched.clear();
        self.floor_cells.fill(0);
    }

    /// Phase 1: marks the voxels of obstacle pixels, and counts the floor pixels per
    /// ground cell. Each pixel's voxel (or a floor sample's ground cell) is found in bands
    /// of rows on every thread the frame has, then counted in pixel order.
    fn mark_voxels(
        &mut self,
        disparity: &DisparityImage,
        classes: &[PixelClass],
        frame: &GroundFrame,
    ) {
        use rayon::prelude::*;
        let w = self.camera.width as usize;
        let band = VOXEL_BAND_ROWS * w;
        let mut pixel_voxel = std::mem::take(&mut self.pixel_voxel);
        let this = &*self;
        pixel_voxel
            .par_chunks_mut(band)
            .zip(disparity.values().par_chunks(band))
            .zip(classes.par_chunks(band))
            .enumerate()
            .for_each(|(b, ((out, values), classes))| {
                this.voxels_of_rows(b * VOXEL_BAND_ROWS, (values, classes), frame, out);
            });
        for (vx, &class) in pixel_voxel.iter_mut().zip(classes) {
            if *vx == NONE {
                continue;
            }
            if *vx & FLOOR_CELL != 0 {
                self.floor_cells[(*vx & !FLOOR_CELL) as usize] +=
                    FLOOR_SAMPLE_STEP * FLOOR_SAMPLE_STEP;
                *vx = NONE;
                continue;
            }
            let v = *vx as usize;
            if self.occupancy[v] == 0 {
                self.touched.push(*vx);
            }
            self.occupancy[v] |= if class == PixelClass::Negative {
                BIT_NEGATIVE
            } else {
                BIT_POSITIVE
            };
            self.voxel_pixels[v] += 1;
        }
        self.pixel_voxel = pixel_voxel;
    }

    /// The voxel of each obstacle pixel of image rows `first_row ..` (`values` and
    /// `classes`, whole rows) into `out`, [`FLOOR_CELL`] with the ground cell for a floor
    /// sample, [`NONE`] for every other pixel.
    fn voxels_of_rows(
        &self,
        first_row: usize,
        (values, classes): (&[f32], &[PixelClass]),
        frame: &GroundFrame,
        out: &mut [u32],
    ) {
        let w = self.camera.width as usize;
        let rows = values.chunks_exact(w).zip(classes.chunks_exact(w));
        for (k, ((d_row, c_row), out)) in rows.zip(out.chunks_exact_mut(w)).enumerate() {
            let v = first_row + k;
            let floor_row = v.is_multiple_of(FLOOR_SAMPLE_STEP as usize);
            for (u, ((&d, &class), vx)) in d_row.iter().zip(c_row).zip(out).enumerate() {
                *vx = NONE;
                let floor = match class {
                    PixelClass::Positive | PixelClass::Negative => false,
                    // Floor counted on every FLOOR_SAMPLE_STEP-th pixel and row: a count per
                    // 10 cm cell needs no more, and it is most of the image.
                    PixelClass::Floor
                        if floor_row && u.is_multiple_of(FLOOR_SAMPLE_STEP as usize) =>
                    {
                        true
                    }
                    _ => continue,
                };
                if !crate::stereo::is_valid_disparity(d) {
                    continue;
                }
                let p = self
                    .camera
                    .point_from_pixel(u as f64, v as f64, f64::from(d));
                let g = frame.camera_to_ground(p);
                if floor {
                    if let Some(cell) = self.voxel_of([g[0], g[1], 0.0]) {
                        *vx = FLOOR_CELL | (cell / self.dims[2]) as u32;
                    }
                } else if let Some(cell) = self.voxel_of(g) {
                    *vx = cell as u32;
                }
            }
        }
    }

    /// Phase 2: 26-connected components per kind, over the voxels dense enough.
    fn connect_components(&mut self) {
        let min_voxel = self.config.min_voxel_pixels;
        let mut components = 0u32;
        self.accums.clear();
        for t in 0..self.touched.len() {
            let start = self.touched[t] as usize;
            for (k, (bit, kind)) in [
                (BIT_POSITIVE, ClusterKind::Positive),
                (BIT_NEGATIVE, ClusterKind::Negative),
            ]
            .into_iter()
            .enumerate()
            {
                if self.occupancy[start] & bit == 0
                    || self.component[k][start] != NONE
                    || !self.takes_part(start, min_voxel)
                {
                    continue;
                }
                self.accums.push(Accum::new(kind));
                self.flood(start, k, bit, components);
                components += 1;
            }
        }
    }

    /// Gives component `id` of kind `k` (occupancy `bit`) to every voxel reached from
    /// `start` through its 26 neighbours.
    fn flood(&mut self, start: usize, k: usize, bit: u8, id: u32) {
        let min_voxel = self.config.min_voxel_pixels;
        let [dx_max, dy_max, dz_max] = self.dims;
        self.component[k][start] = id;
        self.stack.clear();
        self.stack.push(start as u32);
        while let Some(cur) = self.stack.pop() {
            let cur = cur as usize;
            let iz = cur % dz_max;
            let iy = (cur / dz_max) % dy_max;
            let ix = cur / (dz_max * dy_max);
            for nx in ix.saturating_sub(1)..=(ix + 1).min(dx_max.saturating_sub(1)) {
                for ny in iy.saturating_sub(1)..=(iy + 1).min(dy_max.saturating_sub(1)) {
                    for nz in iz.saturating_sub(1)..=(iz + 1).min(dz_max.saturating_sub(1)) {
                        let q = (nx * dy_max + ny) * dz_max + nz;
                        if self.occupancy[q] & bit != 0
                            && self.component[k][q] == NONE
                            && self.takes_part(q, min_voxel)
                        {
                            self.component[k][q] = id;
                            self.stack.push(q as u32);
                        }
                    }
                }
            }
        }
    }

    /// Phase 3: accumulates each component's statistics over its pixels.
    fn accumulate(
        &mut self,
        disparity: &DisparityImage,
        classes: &[PixelClass],
        frame: &GroundFrame,
    ) {
        let w = self.camera.width as usize;
        let values = disparity.values();
        for (i, &vx) in self.pixel_voxel.iter().enumerate() {
            // Only obstacle pixels with a valid disparity have a voxel.
            if vx == NONE {
                continue;
            }
            let (d, class) = (values[i], classes[i]);
            let k = usize::from(class == PixelClass::Negative);
            let comp = self.component[k][vx as usize];
            // Extents only from voxels that several pixels agree on: single stray points at
            // occlusion edges would otherwise stretch the box.
            let dense = self.voxel_pixels[vx as usize] >= MIN_EXTENT_VOXEL_PIXELS;
            let (u, v) = ((i % w) as u32, (i / w) as u32);
            let g = frame.camera_to_ground(self.camera.point_from_pixel(
                f64::from(u),
                f64::from(v),
                f64::from(d),
            ));
            if let Some(a) = self.accums.get_mut(comp as usize) {
                a.add([u, v], d, g, dense, frame);
            }
        }
    }

    /// Phase 4: keeps the components with enough pixels as clusters.
    fn keep_clusters(&mut self) {
        self.clusters.clear();
        self.cluster_of_component.clear();
        for a in &self.accums {
            if a.pixels >= self.config.min_pixels
                && self.clusters.len() < usize::from(u16::MAX - label::CLUSTER_BASE)
            {
                let id = self.clusters.len() as u32;
                self.cluster_of_component.push(id);
                self.clusters.push(a.cluster(id));
            } else {
                self.cluster_of_component.push(NONE);
            }
        }
    }

    /// Labels every pixel: its class, or its cluster. Only obstacle pixels have a voxel
    /// (`pixel_voxel`); an obstacle pixel without a cluster is ignored.
    fn label_pixels(&mut self, classes: &[PixelClass]) {
        let pixels = self.labels.iter_mut().zip(classes).zip(&self.pixel_voxel);
        for ((lab, &class), &vx) in pixels {
            let cluster = if vx == NONE {
                NONE
            } else {
                let k = usize::from(class == PixelClass::Negative);
                let comp = self.component[k][vx as usize];
                self.cluster_of_component
                    .get(comp as usize)
                    .copied()
                    .unwrap_or(NONE)
            };
            *lab = if cluster != NONE {
                label::CLUSTER_BASE + cluster as u16
            } else {
                class_label(class)
            };
        }
    }
}

/// The label of a pixel of class `class` that is in no cluster.
#[inline]
fn class_label(class: PixelClass) -> u16 {
    match class {
        PixelClass::NoData => label::NO_DISPARITY,
        PixelClass::Floor => label::FLOOR,
        PixelClass::Ignored | PixelClass::Positive | PixelClass::Negative => label::IGNORED,
    }
}
