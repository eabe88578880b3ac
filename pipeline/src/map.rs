//! The navigation map (paper 2.5.1): an occupancy grid in the ground frame with ROS
//! `nav_msgs/OccupancyGrid` semantics — resolution in metres, the origin is the corner of
//! cell (0, 0), row-major, values 0 (free) to 100 (occupied), −1 unknown. Cell (c, r) covers
//! x from `origin_x + c·res` and y from `origin_y + r·res`.

use crate::segment::label;
use serde::{Deserialize, Serialize};

/// Cell value of an occupied cell.
pub const OCCUPIED: i8 = 100;
/// Cell value of a free cell.
pub const FREE: i8 = 0;
/// Cell value of a cell never seen.
pub const UNKNOWN: i8 = -1;
/// Cells at or above this value are obstacles (GRID.json contract).
pub const OCCUPIED_THRESHOLD: i8 = 50;
/// Largest grid side accepted, cells.
pub const MAX_GRID_SIDE: u32 = 4096;

/// Errors of the map.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    #[error("grid {field} = {value} is out of range: {expected}")]
    Invalid {
        field: &'static str,
        value: f64,
        expected: &'static str,
    },
    #[error("grid data has {len} cells, width × height = {width} × {height} = {needed}")]
    DataLength {
        len: usize,
        width: u32,
        height: u32,
        needed: usize,
    },
    #[error("not valid GRID.json: {message}")]
    Json { message: String },
    #[error("grid cell value {value} at index {index} is outside −1..=100")]
    CellValue { value: i64, index: usize },
}

/// An occupancy grid (GRID.json).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OccupancyGrid {
    pub resolution_m: f64,
    pub origin_m: [f64; 2],
    pub width: u32,
    pub height: u32,
    pub data: Vec<i8>,
}

/// GRID.json as read, before its values are checked.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct GridJson {
    resolution_m: f64,
    origin_m: [f64; 2],
    width: u32,
    height: u32,
    data: Vec<i64>,
}

impl OccupancyGrid {
    /// A grid with every cell set to `value`.
    pub fn filled(
        resolution_m: f64,
        origin_m: [f64; 2],
        width: u32,
        height: u32,
        value: i8,
    ) -> Result<Self, MapError> {
        let grid = Self {
            resolution_m,
            origin_m,
            width,
            height,
            data: vec![value; width as usize * height as usize],
        };
        grid.validate()?;
        Ok(grid)
    }

    /// Parses and checks GRID.json text.
    pub fn from_json(text: &str) -> Result<Self, MapError> {
        let j: GridJson = serde_json::from_str(text).map_err(|e| MapError::Json {
            message: e.to_string(),
        })?;
        let mut data = Vec::with_capacity(j.data.len());
        for (index, &value) in j.data.iter().enumerate() {
            if !(-1..=100).contains(&value) {
                return Err(MapError::CellValue { value, index });
            }
            data.push(value as i8);
        }
        let grid = Self {
            resolution_m: j.resolution_m,
            origin_m: j.origin_m,
            width: j.width,
            height: j.height,
            data,
        };
        grid.validate()?;
        Ok(grid)
    }

    /// Checks sizes and values.
    pub fn validate(&self) -> Result<(), MapError> {
        if !(self.resolution_m.is_finite() && self.resolution_m > 1e-4 && self.resolution_m <= 10.0)
        {
            return Err(MapError::Invalid {
                field: "resolution_m",
                value: self.resolution_m,
                expected: "0.0001 to 10 metres",
            });
        }
        for (field, v) in [
            ("origin_m[0]", self.origin_m[0]),
            ("origin_m[1]", self.origin_m[1]),
        ] {
            if !v.is_finite() || v.abs() > 1e6 {
                return Err(MapError::Invalid {
                    field,
                    value: v,
                    expected: "a finite coordinate in metres",
                });
            }
        }
        for (field, v) in [("width", self.width), ("height", self.height)] {
            if v == 0 || v > MAX_GRID_SIDE {
                return Err(MapError::Invalid {
                    field,
                    value: f64::from(v),
                    expected: "1 to 4096 cells",
                });
            }
        }
        let needed = self.width as usize * self.height as usize;
        if self.data.len() != needed {
            return Err(MapError::DataLength {
                len: self.data.len(),
                width: self.width,
                height: self.height,
                needed,
            });
        }
        if let Some((index, &value)) = self
            .data
            .iter()
            .enumerate()
            .find(|(_, v)| **v < -1 || **v > 100)
        {
            return Err(MapError::CellValue {
                value: i64::from(value),
                index,
            });
        }
        Ok(())
    }

    /// The cell containing ground point (x, y), `None` outside the grid.
    pub fn cell_of(&self, x: f64, y: f64) -> Option<(u32, u32)> {
        CellIndex::of(self).cell_of(x, y)
    }

    /// Centre of cell (c, r) in the ground frame.
    pub fn centre_of(&self, c: u32, r: u32) -> [f64; 2] {
        [
            self.origin_m[0] + (f64::from(c) + 0.5) * self.resolution_m,
            self.origin_m[1] + (f64::from(r) + 0.5) * self.resolution_m,
        ]
    }

    /// Value of cell (c, r).
    pub fn get(&self, c: u32, r: u32) -> i8 {
        self.data[r as usize * self.width as usize + c as usize]
    }

    /// Sets cell (c, r).
    pub fn set(&mut self, c: u32, r: u32, value: i8) {
        let i = r as usize * self.width as usize + c as usize;
        self.data[i] = value;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_round_trip_and_checks() -> Result<(), Box<dyn std::error::Error>> {
        let mut g = OccupancyGrid::filled(0.05, [0.0, -1.0], 4, 3, FREE)?;
        g.set(2, 1, OCCUPIED);
        g.set(0, 0, UNKNOWN);
        let text = serde_json::to_string(&g)?;
        let back = OccupancyGrid::from_json(&text)?;
        assert_eq!(back, g);
        assert_eq!(back.cell_of(0.11, -0.94), Some((2, 1)));
        assert_eq!(back.cell_of(-0.01, 0.0), None);
        let bad =
            r#"{"resolution_m":0.05,"origin_m":[0,0],"width":2,"height":2,"data":[0,0,0,300]}"#;
        assert!(OccupancyGrid::from_json(bad).is_err());
        let short = r#"{"resolution_m":0.05,"origin_m":[0,0],"width":2,"height":2,"data":[0,0,0]}"#;
        let err = OccupancyGrid::from_json(short).expect_err("short data");
        assert!(err.to_string().contains("3 cells"), "{err}");
        Ok(())
    }
}

/// Configuration of [`MapBuilder`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MapConfig {
    /// Cell size, metres.
    pub resolution_m: f64,
    /// Extent ahead of the robot, metres.
    pub range_m: f64,
    /// Extent to each side, metres.
    pub half_width_m: f64,
    /// Extent behind the robot, metres: a single frame never sees there, but the obstacle
    /// memory ([`crate::local_map`]) remembers what the robot has driven past.
    pub behind_m: f64,
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            resolution_m: 0.05,
            range_m: 5.0,
            half_width_m: 2.5,
            behind_m: 1.0,
        }
    }
}

/// Projects one frame's classified pixels onto an occupancy grid: floor pixels make their
/// cell free, obstacle-cluster pixels make it occupied (negative obstacles both where their
/// rays meet the floor, the unsafe edge, and where they lie, the drop's inside), every other
/// cell stays unknown (outside the view, behind obstacles, the blind zone at the robot's
/// feet).
#[derive(Debug)]
pub struct MapBuilder {
    grid: OccupancyGrid,
    /// The cells of the second and later bands of rows, each merged into `grid` (kept from
    /// frame to frame: allocated on the first frame with that many threads).
    band_cells: Vec<Vec<i8>>,
}

/// Most bands of image rows [`MapBuilder::build`] splits a frame into (more threads gain
/// little on a stage of a few milliseconds, and every band costs a grid to merge).
const MAP_MAX_BANDS: usize = 4;

/// The geometry of a grid's cells, for marking them from several threads.
#[derive(Debug, Clone, Copy)]
struct CellIndex {
    origin_m: [f64; 2],
    per_m: f64,
    width: u32,
    height: u32,
}

impl CellIndex {
    fn of(grid: &OccupancyGrid) -> Self {
        Self {
            origin_m: grid.origin_m,
            per_m: grid.resolution_m.recip(),
            width: grid.width,
            height: grid.height,
        }
    }

    /// The cell containing ground point (x, y), `None` outside the grid.
    #[inline]
    fn cell_of(&self, x: f64, y: f64) -> Option<(u32, u32)> {
        let c = ((x - self.origin_m[0]) * self.per_m).floor();
        let r = ((y - self.origin_m[1]) * self.per_m).floor();
        // Through u32, not usize: f64 to usize has no single instruction on x86-64.
        (c >= 0.0 && r >= 0.0 && c < f64::from(self.width) && r < f64::from(self.height))
            .then_some((c as u32, r as u32))
    }

    /// Index into the grid's data of the cell under ground point `g`.
    #[inline]
    fn index_of(&self, g: [f64; 3]) -> Option<usize> {
        self.cell_of(g[0], g[1])
            .map(|(c, r)| r as usize * self.width as usize + c as usize)
    }
}

/// What marks cells from one frame's pixels (see [`MapBuilder::build`]). The geometry is
/// held by value and each band's loop works on its own copy: the cells are bytes, and a
/// byte store may alias anything as far as the compiler knows, so through references the
/// camera and the frame are read again for every pixel (measured: the map 2.8 ms a frame
/// through references, 2.1 ms by value, one thread).
#[derive(Clone)]
struct Marker<'a> {
    camera: crate::camera::CameraModel,
    frame: crate::geometry::GroundFrame,
    cells: CellIndex,
    negative: &'a [bool],
}

/// One band of rows of [`MapBuilder::build`] and the cells it marks.
struct BandJob<'a> {
    first_row: usize,
    values: &'a [f32],
    labels: &'a [u16],
    data: &'a mut [i8],
}

impl Marker<'_> {
    /// Runs the band jobs, halves of them in parallel.
    fn mark_bands(&self, jobs: &mut [Option<BandJob<'_>>]) {
        match jobs {
            [] => {}
            [job] => {
                if let Some(j) = job {
                    self.mark_rows(j.first_row, j.values, j.labels, j.data);
                }
            }
            _ => {
                let (a, b) = jobs.split_at_mut(jobs.len() / 2);
                rayon::join(|| self.mark_bands(a), || self.mark_bands(b));
            }
        }
    }

    /// Marks the cells of image rows `first_row ..` (`values` and `labels`, whole rows)
    /// into `data`.
    fn mark_rows(&self, first_row: usize, values: &[f32], labels: &[u16], data: &mut [i8]) {
        self.clone().mark_rows_here(first_row, values, labels, data);
    }

    /// [`Self::mark_rows`] on this band's own copy of the geometry.
    #[inline(always)]
    fn mark_rows_here(self, first_row: usize, values: &[f32], labels: &[u16], data: &mut [i8]) {
        let w = self.camera.width as usize;
        let rows = values.chunks_exact(w).zip(labels.chunks_exact(w));
        for (k, (d_row, l_row)) in rows.enumerate() {
            let vf = (first_row + k) as f64;
            for (u, (&d, &l)) in d_row.iter().zip(l_row).enumerate() {
                if !crate::stereo::is_valid_disparity(d) {
                    continue;
                }
                // What the pixel makes of its cell; the cell keeps the larger of its value
                // and that (unknown < free < occupied: an obstacle seen anywhere in a cell
                // wins over the floor seen beside it).
                let value = match l {
                    label::FLOOR => FREE,
                    l if l >= label::CLUSTER_BASE => OCCUPIED,
                    _ => continue,
                };
                let uf = u as f64;
                let seen =
                    self.frame
                        .camera_to_ground(self.camera.point_from_pixel(uf, vf, f64::from(d)));
                self.mark(data, (uf, vf), seen, (l, value));
            }
        }
    }

    /// Raises the cell of one pixel's point `seen` (ground frame) to `value`, the pixel's
    /// label `l` saying what it is: a drop's point (negative cluster) raises both its own
    /// cell and the floor cell where its ray leaves the floor.
    #[inline]
    fn mark(&self, data: &mut [i8], (uf, vf): (f64, f64), seen: [f64; 3], (l, value): (u16, i8)) {
        let is_negative = l >= label::CLUSTER_BASE
            && self
                .negative
                .get(usize::from(l - label::CLUSTER_BASE))
                .copied()
                .unwrap_or(false);
        let point = if is_negative {
            // Below the floor: unsafe where the ray leaves the floor (the edge) and where
            // the point itself lies (the drop's inside), so that the whole drop is an
            // obstacle and no path is planned across it.
            raise(data, self.cells.index_of(seen), OCCUPIED);
            self.frame.floor_point_of_ray(uf, vf)
        } else {
            Some(seen)
        };
        if let Some(g) = point {
            raise(data, self.cells.index_of(g), value);
        }
    }
}

/// Raises cell `i` of `data` to `value` (nothing off the grid).
#[inline]
fn raise(data: &mut [i8], i: Option<usize>, value: i8) {
    if let Some(cell) = i.and_then(|i| data.get_mut(i)) {
        *cell = (*cell).max(value);
    }
}

impl MapBuilder {
    pub fn new(config: &MapConfig) -> Result<Self, MapError> {
        for (field, v) in [
            ("resolution_m", config.resolution_m),
            ("range_m", config.range_m),
            ("half_width_m", config.half_width_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(MapError::Invalid {
                    field,
                    value: v,
                    expected: "a positive number of metres",
                });
            }
        }
        if !(config.behind_m.is_finite() && config.behind_m >= 0.0) {
            return Err(MapError::Invalid {
                field: "behind_m",
                value: config.behind_m,
                expected: "0 or more metres",
            });
        }
        let width = ((config.range_m + config.behind_m) / config.resolution_m).ceil() as u32;
        let height = (2.0 * config.half_width_m / config.resolution_m).ceil() as u32;
        Ok(Self {
            grid: OccupancyGrid::filled(
                config.resolution_m,
                [-config.behind_m, -config.half_width_m],
                width,
                height,
                UNKNOWN,
            )?,
            band_cells: Vec::new(),
        })
    }

    /// The grid of the last frame.
    pub fn grid(&self) -> &OccupancyGrid {
        &self.grid
    }

    /// Builds the grid from a frame's disparity, pixel labels and ground geometry. Bands of
    /// rows run in parallel, each into its own cells, merged by the larger value.
    pub fn build(
        &mut self,
        camera: &crate::camera::CameraModel,
        frame: &crate::geometry::GroundFrame,
        disparity: &crate::stereo::DisparityImage,
        labels: &[u16],
        negative: &[bool],
    ) -> &OccupancyGrid {
        let marker = Marker {
            camera: camera.clone(),
            frame: *frame,
            cells: CellIndex::of(&self.grid),
            negative,
        };
        let (w, h) = (camera.width as usize, camera.height as usize);
        let bands = rayon::current_num_threads().clamp(1, MAP_MAX_BANDS);
        let rows_per_band = h.div_ceil(bands).max(1);
        let n = self.grid.data.len();
        self.band_cells.resize_with(bands - 1, Vec::new);
        self.grid.data.fill(UNKNOWN);
        for cells in &mut self.band_cells {
            cells.resize(n, UNKNOWN);
            cells.fill(UNKNOWN);
        }
        let (values, band) = (disparity.values(), rows_per_band * w);
        let outputs = std::iter::once(&mut self.grid.data).chain(self.band_cells.iter_mut());
        // One job per band, on the stack: the bands are split between threads by halves.
        let mut jobs: [Option<BandJob<'_>>; MAP_MAX_BANDS] = Default::default();
        let bands_of_rows = values.chunks(band).zip(labels.chunks(band)).zip(outputs);
        for (b, (job, ((values, labels), data))) in jobs.iter_mut().zip(bands_of_rows).enumerate() {
            *job = Some(BandJob {
                first_row: b * rows_per_band,
                values,
                labels,
                data,
            });
        }
        marker.mark_bands(&mut jobs);
        for cells in &self.band_cells {
            for (g, &c) in self.grid.data.iter_mut().zip(cells) {
                *g = (*g).max(c);
            }
        }
        &self.grid
    }
}
