//! Obstacle memory across frames. The paper builds its map from each frame alone
//! (section 2.5.1); a robot with a camera tilted at the floor loses sight of an obstacle
//! when it comes within about half a metre of it, just when it drives past. Each frame's
//! occupancy grid is therefore fused, with the robot's odometry pose at capture, into a
//! square grid fixed in the odometry frame around the robot, with bounded evidence per
//! cell; the planner then gets the fused grid resampled into the frame's ground frame.
//!
//! Evidence (integer, per cell): unseen until first observed; an occupied observation adds
//! `occupied_gain` (up to `max_evidence`), a free one removes `free_gain` (down to 0); a
//! cell is an obstacle while its evidence is above 0. One sighting is enough to avoid an
//! obstacle, and a cell seen occupied `n` times needs `n · occupied_gain / free_gain` free
//! sightings to clear (by default as many as it had occupied ones: a false obstacle from
//! stereo noise fades in a frame or two, a real one hidden at the robot's feet is kept). Cells the current frame does not see keep their
//! evidence, and out of the current frame's view an obstacle counts only once it has been
//! seen in `confirm_sightings` frames (net of free sightings): a stereo mismatch of a single
//! frame that lands behind a box, out of sight from then on, would otherwise never be seen
//! free again and could block the way for good (seen in the closed loop: a false obstacle at
//! the goal). Within the current frame's view one sighting is enough.

use crate::geometry::Pose2;
use crate::map::{FREE, MapConfig, MapError, OCCUPIED, OCCUPIED_THRESHOLD, OccupancyGrid, UNKNOWN};
use serde::{Deserialize, Serialize};

/// Evidence of a cell never observed.
const UNSEEN: i8 = -1;

/// The default free gain: as large as the occupied gain, so that a free sighting cancels an
/// occupied one. With a smaller free gain the edges of a door seen obliquely (occupied in
/// one frame, free in the next as the view moves) grew into the doorway: a 0.65 m doorway
/// narrowed to 0.52 m between occupied cell centres in the memory and the 0.41 m robot
/// stopped passing it (1 in 3 closed-loop runs timed out at the default 1; 6 of 6 passed
/// at 2, `docs/BENCHMARKS.md`).
const FREE_GAIN: i8 = 2;

/// Configuration of [`LocalMap`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LocalMapConfig {
    /// Fuse frames that come with an odometry pose (otherwise each frame is planned alone).
    pub enabled: bool,
    /// Side of the square memory around the robot, metres.
    pub size_m: f64,
    /// Evidence added by an occupied observation.
    pub occupied_gain: i8,
    /// Evidence removed by a free observation.
    pub free_gain: i8,
    /// Upper bound of the evidence.
    pub max_evidence: i8,
    /// Frames an obstacle must be seen in (net of free sightings, in units of
    /// `occupied_gain`) to be kept once out of the current frame's view; 1: every sighting.
    pub confirm_sightings: i8,
    /// A pose this far (metres) from the previous frame's clears the memory: the odometry
    /// was reset or the robot was carried.
    pub max_jump_m: f64,
    /// Obstacles further than this from the robot are not remembered, metres (ROS
    /// costmap's `obstacle_range`); `None`: the range at which the stereo depth error
    /// reaches `depth_tolerance_m` (see [`obstacle_range_m`]).
    pub obstacle_range_m: Option<f64>,
    /// Depth error accepted for a remembered obstacle, metres.
    pub depth_tolerance_m: f64,
}

/// Disparity error assumed for the depth error of an obstacle, pixels: about the
/// matcher's sub-pixel error on real texture.
pub const DISPARITY_ERROR_PX: f64 = 0.5;

/// The range (metres) at which a disparity error of [`DISPARITY_ERROR_PX`] moves a point
/// by `tolerance_m` in depth: δZ = Z²·δd / (f·B), so Z = √(tolerance · f·B / δd). Beyond
/// it a far wall measured half a metre short would stay in the memory and close passages
/// that are open.
pub fn obstacle_range_m(camera: &crate::camera::CameraModel, tolerance_m: f64) -> f64 {
    (tolerance_m * camera.fx * camera.baseline_m / DISPARITY_ERROR_PX).sqrt()
}

/// Ground distance (metres) from the camera to the nearest floor its view reaches: where
/// the image's bottom row meets the floor under the mount. Closer floor, and anything on it
/// lower than that row's ray, is never in view: the camera's blind zone. 0 when the bottom
/// row looks straight down or behind.
pub fn blind_zone_radius_m(
    camera: &crate::camera::CameraModel,
    mount: &crate::camera::Mount,
) -> f64 {
    let bottom_row_below_axis = ((f64::from(camera.height) - 1.0 - camera.cy) / camera.fy).atan();
    let below_horizon = mount.pitch_rad + bottom_row_below_axis;
    if below_horizon >= std::f64::consts::FRAC_PI_2 {
        0.0
    } else if below_horizon <= 0.0 {
        f64::INFINITY
    } else {
        mount.height_m / below_horizon.tan()
    }
}

impl Default for LocalMapConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            size_m: 12.0,
            occupied_gain: 2,
            free_gain: FREE_GAIN,
            max_evidence: 6,
            confirm_sightings: 2,
            max_jump_m: 1.5,
            obstacle_range_m: None,
            depth_tolerance_m: 0.25,
        }
    }
}

/// The fused obstacle memory; buffers are allocated once in [`LocalMap::new`].
#[derive(Debug)]
pub struct LocalMap {
    config: LocalMapConfig,
    resolution_m: f64,
    /// Cells per side.
    side: usize,
    /// Odometry-frame corner of cell (0, 0).
    origin: [f64; 2],
    evidence: Vec<i8>,
    scratch: Vec<i8>,
    /// The number of the frame that last observed each cell (0: none since the last
    /// recentring); `frame` is the latest frame's.
    seen_in: Vec<u32>,
    frame: u32,
    last_pose: Option<Pose2>,
    /// Obstacles further than this from the robot are not remembered, metres.
    obstacle_range_m: f64,
    /// The frame grid's geometry (the smallest view).
    base: OccupancyGrid,
    /// The fused grid in the last frame's ground frame.
    view: OccupancyGrid,
}

impl LocalMap {
    /// A memory with the cell size of `frame_map` for frames of `camera`; [`Self::view`] has
    /// the frame map's geometry.
    pub fn new(
        config: LocalMapConfig,
        frame_map: &MapConfig,
        camera: &crate::camera::CameraModel,
    ) -> Result<Self, MapError> {
        let builder = crate::map::MapBuilder::new(frame_map)?;
        let res = frame_map.resolution_m;
        if !(config.size_m.is_finite() && config.size_m >= 2.0 * res) {
            return Err(MapError::Invalid {
                field: "local_map.size_m",
                value: config.size_m,
                expected: "at least two cells",
            });
        }
        let side = (config.size_m / res).ceil() as usize;
        if side > crate::map::MAX_GRID_SIDE as usize {
            return Err(MapError::Invalid {
                field: "local_map.size_m",
                value: config.size_m,
                expected: "at most 4096 cells per side",
            });
        }
        for (field, v) in [
            ("local_map.occupied_gain", config.occupied_gain),
            ("local_map.free_gain", config.free_gain),
            ("local_map.max_evidence", config.max_evidence),
            ("local_map.confirm_sightings", config.confirm_sightings),
        ] {
            if v <= 0 {
                return Err(MapError::Invalid {
                    field,
                    value: f64::from(v),
                    expected: "a positive count",
                });
            }
        }
        let unconfirmed = i32::from(config.confirm_sightings - 1) * i32::from(config.occupied_gain);
        if unconfirmed >= i32::from(config.max_evidence) {
            return Err(MapError::Invalid {
                field: "local_map.confirm_sightings",
                value: f64::from(config.confirm_sightings),
                expected: "a count that max_evidence / occupied_gain sightings can reach",
            });
        }
        if !(config.max_jump_m.is_finite() && config.max_jump_m > 0.0) {
            return Err(MapError::Invalid {
                field: "local_map.max_jump_m",
                value: config.max_jump_m,
                expected: "a positive number of metres",
            });
        }
        if !(config.depth_tolerance_m.is_finite() && config.depth_tolerance_m > 0.0) {
            return Err(MapError::Invalid {
                field: "local_map.depth_tolerance_m",
                value: config.depth_tolerance_m,
                expected: "a positive number of metres",
            });
        }
        let obstacle_range = config
            .obstacle_range_m
            .unwrap_or_else(|| obstacle_range_m(camera, config.depth_tolerance_m));
        if !(obstacle_range.is_finite() && obstacle_range > 0.0) {
            return Err(MapError::Invalid {
                field: "local_map.obstacle_range_m",
                value: obstacle_range,
                expected: "a positive number of metres",
            });
        }
        let half = side as f64 * res / 2.0;
        Ok(Self {
            obstacle_range_m: obstacle_range,
            resolution_m: res,
            side,
            origin: [-half, -half],
            evidence: vec![UNSEEN; side * side],
            scratch: vec![UNSEEN; side * side],
            seen_in: vec![0; side * side],
            frame: 0,
            last_pose: None,
            view: {
                // Room for the largest view (the whole memory) up front.
                let mut v = builder.grid().clone();
                v.data.reserve((2 * side + 2) * (2 * side + 2));
                v
            },
            base: builder.grid().clone(),
            config,
        })
    }

    pub fn config(&self) -> &LocalMapConfig {
        &self.config
    }

    /// Obstacles further than this from the robot are not remembered, metres.
    pub fn obstacle_range(&self) -> f64 {
        self.obstacle_range_m
    }

    /// The memory as a restart keeps it (see [`crate::state`]).
    pub fn snapshot(&self) -> crate::state::MemoryState {
        crate::state::MemoryState {
            resolution_m: self.resolution_m,
            side: self.side,
            origin_m: self.origin,
            evidence_runs: crate::state::MemoryState::encode(&self.evidence),
            last_pose: self.last_pose,
        }
    }

    /// Takes up a memory saved by [`Self::snapshot`] with the same cell size and side; on
    /// an error nothing changes. Every cell counts as out of the current view until a frame
    /// sees it again.
    pub fn restore(
        &mut self,
        state: &crate::state::MemoryState,
    ) -> Result<(), crate::state::StateError> {
        use crate::state::StateError;
        if state.resolution_m != self.resolution_m || state.side != self.side {
            return Err(StateError::MemoryGeometry {
                resolution_m: state.resolution_m,
                side: state.side,
                expected_resolution_m: self.resolution_m,
                expected_side: self.side,
            });
        }
        if !(state.origin_m[0].is_finite() && state.origin_m[1].is_finite()) {
            return Err(StateError::NotFinite { what: "origin" });
        }
        if state.last_pose.is_some_and(|p| !p.is_finite()) {
            return Err(StateError::NotFinite { what: "last pose" });
        }
        state.decode_into(&mut self.scratch, self.config.max_evidence)?;
        std::mem::swap(&mut self.evidence, &mut self.scratch);
        self.origin = state.origin_m;
        self.last_pose = state.last_pose;
        self.seen_in.fill(0);
        self.frame = 0;
        Ok(())
    }

    /// Forgets everything.
    pub fn clear(&mut self) {
        self.evidence.fill(UNSEEN);
        self.seen_in.fill(0);
        self.last_pose = None;
    }

    /// Forgets what is remembered within `radius_m` of the robot at `pose` (the cells
    /// become unseen), except cells the latest frame observed. Returns the number of
    /// obstacle cells forgotten.
    pub fn forget_within(&mut self, pose: Pose2, radius_m: f64) -> usize {
        if !(pose.is_finite() && radius_m.is_finite() && radius_m > 0.0) {
            return 0;
        }
        let res = self.resolution_m;
        let reach = (radius_m / res).ceil() as i64 + 1;
        let Some(centre) = self.cell([pose.x, pose.y]) else {
            return 0;
        };
        let n = self.side as i64;
        let (cc, cr) = ((centre % self.side) as i64, (centre / self.side) as i64);
        let mut forgotten = 0;
        for r in (cr - reach).max(0)..(cr + reach + 1).min(n) {
            for c in (cc - reach).max(0)..(cc + reach + 1).min(n) {
                let i = (r * n + c) as usize;
                let p = [
                    self.origin[0] + (c as f64 + 0.5) * res,
                    self.origin[1] + (r as f64 + 0.5) * res,
                ];
                if (p[0] - pose.x).hypot(p[1] - pose.y) > radius_m
                    || (self.frame > 0 && self.seen_in[i] == self.frame)
                {
                    continue;
                }
                if self.evidence[i] > 0 {
                    forgotten += 1;
                }
                self.evidence[i] = UNSEEN;
            }
        }
        forgotten
    }

    /// Odometry-frame cell of a point, `None` outside the memory.
    fn cell(&self, p: [f64; 2]) -> Option<usize> {
        let c = ((p[0] - self.origin[0]) / self.resolution_m).floor();
        let r = ((p[1] - self.origin[1]) / self.resolution_m).floor();
        let n = self.side as f64;
        (c >= 0.0 && r >= 0.0 && c < n && r < n).then(|| r as usize * self.side + c as usize)
    }

    /// Moves the memory so that `p` is near its centre when it has drifted a quarter of the
    /// side away; cells that leave the memory are forgotten.
    fn recentre(&mut self, p: [f64; 2]) {
        let res = self.resolution_m;
        let half = self.side as f64 * res / 2.0;
        let centre = [self.origin[0] + half, self.origin[1] + half];
        if (p[0] - centre[0]).abs() < half / 2.0 && (p[1] - centre[1]).abs() < half / 2.0 {
            return;
        }
        // Whole cells, so that kept cells keep their exact place.
        let shift = [
            ((p[0] - centre[0]) / res).round() as i64,
            ((p[1] - centre[1]) / res).round() as i64,
        ];
        let n = self.side as i64;
        self.scratch.fill(UNSEEN);
        for r in 0..n {
            let src_r = r + shift[1];
            if !(0..n).contains(&src_r) {
                continue;
            }
            for c in 0..n {
                let src_c = c + shift[0];
                if (0..n).contains(&src_c) {
                    self.scratch[(r * n + c) as usize] =
                        self.evidence[(src_r * n + src_c) as usize];
                }
            }
        }
        std::mem::swap(&mut self.evidence, &mut self.scratch);
        // Only the current frame's observations are told apart, and it has none yet.
        self.seen_in.fill(0);
        self.origin[0] += shift[0] as f64 * res;
        self.origin[1] += shift[1] as f64 * res;
    }

    /// Fuses one frame's grid (in the ground frame of a frame taken at `pose`).
    pub fn integrate(&mut self, pose: Pose2, frame: &OccupancyGrid) {
        if !pose.is_finite() {
            return;
        }
        if let Some(last) = self.last_pose
            && (pose.x - last.x).hypot(pose.y - last.y) > self.config.max_jump_m
        {
            self.clear();
        }
        self.last_pose = Some(pose);
        self.recentre([pose.x, pose.y]);
        self.frame = self.frame.checked_add(1).unwrap_or_else(|| {
            self.seen_in.fill(0);
            1
        });
        // The frame grid's footprint in the odometry frame, as a box of memory cells.
        let (w, h) = (
            f64::from(frame.width) * frame.resolution_m,
            f64::from(frame.height) * frame.resolution_m,
        );
        let o = frame.origin_m;
        let corners = [
            [o[0], o[1]],
            [o[0] + w, o[1]],
            [o[0], o[1] + h],
            [o[0] + w, o[1] + h],
        ]
        .map(|p| pose.apply(p));
        let res = self.resolution_m;
        let n = self.side as f64;
        let span = |k: usize| {
            let lo = corners.iter().map(|p| p[k]).fold(f64::INFINITY, f64::min);
            let hi = corners
                .iter()
                .map(|p| p[k])
                .fold(f64::NEG_INFINITY, f64::max);
            let a = ((lo - self.origin[k]) / res).floor().clamp(0.0, n) as usize;
            let b = ((hi - self.origin[k]) / res).ceil().clamp(0.0, n) as usize;
            (a, b)
        };
        let ((c0, c1), (r0, r1)) = (span(0), span(1));
        let cfg = &self.config;
        for r in r0..r1 {
            for c in c0..c1 {
                let centre = [
                    self.origin[0] + (c as f64 + 0.5) * res,
                    self.origin[1] + (r as f64 + 0.5) * res,
                ];
                let g = pose.inverse_apply(centre);
                let Some((fc, fr)) = frame.cell_of(g[0], g[1]) else {
                    continue;
                };
                let v = frame.get(fc, fr);
                if v == UNKNOWN
                    || (v >= OCCUPIED_THRESHOLD && g[0].hypot(g[1]) > self.obstacle_range_m)
                {
                    continue;
                }
                self.seen_in[r * self.side + c] = self.frame;
                let e = &mut self.evidence[r * self.side + c];
                let prior = (*e).max(0);
                *e = if v >= OCCUPIED_THRESHOLD {
                    prior
                        .saturating_add(cfg.occupied_gain)
                        .min(cfg.max_evidence)
                } else {
                    prior.saturating_sub(cfg.free_gain).max(0)
                };
            }
        }
    }

    /// The memory resampled into the ground frame of a frame taken at `pose`, on the frame
    /// grid's geometry: obstacles occupied (out of the latest frame's view only confirmed
    /// ones), seen cells free, the rest unknown.
    pub fn view(&mut self, pose: Pose2) -> &OccupancyGrid {
        self.view_around(pose, None)
    }

    /// Half the memory's side, metres: how far it reaches from the robot when centred on it
    /// (at least half as far between recentrings).
    pub fn reach_m(&self) -> f64 {
        self.side as f64 * self.resolution_m / 2.0
    }

    /// Like [`Self::view`], grown (in whole cells) to cover the square of half-side
    /// `radius_m` around the robot as well, as far as the memory reaches (half its side):
    /// room for a plan within that radius ([`crate::plan::Planner::plan_within`]) whichever
    /// way the robot faces.
    pub fn view_around(&mut self, pose: Pose2, radius_m: Option<f64>) -> &OccupancyGrid {
        let res = self.resolution_m;
        let base = &self.base;
        let (mut lo, mut hi) = (
            base.origin_m,
            [
                base.origin_m[0] + f64::from(base.width) * res,
                base.origin_m[1] + f64::from(base.height) * res,
            ],
        );
        if let Some(r) = radius_m.filter(|r| r.is_finite() && *r > 0.0) {
            let r = r.min(self.reach_m());
            for k in 0..2 {
                lo[k] = lo[k].min(-r);
                hi[k] = hi[k].max(r);
            }
        }
        // Whole cells from the frame grid's origin, so that the frame grid's cells keep
        // their places.
        let grow_lo = [0, 1].map(|k| ((base.origin_m[k] - lo[k]) / res).ceil().max(0.0));
        let cells = [0, 1].map(|k| ((hi[k] - base.origin_m[k]) / res).ceil() + grow_lo[k]);
        self.view.resolution_m = res;
        self.view.origin_m = [0, 1].map(|k| base.origin_m[k] - grow_lo[k] * res);
        self.view.width = cells[0] as u32;
        self.view.height = cells[1] as u32;
        self.view.data.resize(
            self.view.width as usize * self.view.height as usize,
            UNKNOWN,
        );
        let unconfirmed =
            (self.config.confirm_sightings - 1).saturating_mul(self.config.occupied_gain);
        for r in 0..self.view.height {
            for c in 0..self.view.width {
                let p = pose.apply(self.view.centre_of(c, r));
                let v = match self.cell(p).map(|i| (self.evidence[i], self.seen_in[i])) {
                    None | Some((UNSEEN, _)) => UNKNOWN,
                    Some((e, seen)) if e > 0 => {
                        if seen == self.frame || e > unconfirmed {
                            OCCUPIED
                        } else {
                            // Seen as an obstacle too few times to be trusted unseen.
                            UNKNOWN
                        }
                    }
                    Some(_) => FREE,
                };
                self.view.set(c, r, v);
            }
        }
        &self.view
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The test scenes' camera: f·B = 225 px × 0.075 m.
    fn camera() -> crate::camera::CameraModel {
        crate::camera::CameraModel {
            width: 320,
            height: 240,
            fx: 225.0,
            fy: 225.0,
            cx: 159.5,
            cy: 119.5,
            baseline_m: 0.075,
            doffs_px: 0.0,
            max_disparity: None,
            mount: None,
        }
    }

    #[test]
    fn far_obstacles_are_not_remembered() -> Result<(), MapError> {
        let cam = camera();
        // √(0.25 · 225 · 0.075 / 0.5) = 2.9 m.
        let range = obstacle_range_m(&cam, 0.25);
        assert!((range - 2.905).abs() < 0.01, "{range}");
        let mut m = LocalMap::new(LocalMapConfig::default(), &MapConfig::default(), &cam)?;
        let (near, far) = ([2.525, 0.025], [3.525, 0.025]);
        let pose = Pose2::default();
        m.integrate(pose, &frame_with(&[(near, OCCUPIED), (far, OCCUPIED)])?);
        let v = m.view(pose);
        assert_eq!(at(v, near), Some(OCCUPIED));
        assert_eq!(at(v, far), Some(UNKNOWN));
        Ok(())
    }

    fn frame_with(cells: &[([f64; 2], i8)]) -> Result<OccupancyGrid, MapError> {
        let cfg = MapConfig::default();
        let mut g = crate::map::MapBuilder::new(&cfg)?.grid().clone();
        for &(p, v) in cells {
            if let Some((c, r)) = g.cell_of(p[0], p[1]) {
                g.set(c, r, v);
            }
        }
        Ok(g)
    }

    fn at(g: &OccupancyGrid, p: [f64; 2]) -> Option<i8> {
        g.cell_of(p[0], p[1]).map(|(c, r)| g.get(c, r))
    }

    #[test]
    fn remembers_an_obstacle_out_of_view_and_clears_a_false_one() -> Result<(), MapError> {
        let mut m = LocalMap::new(LocalMapConfig::default(), &MapConfig::default(), &camera())?;
        // Frames 1 and 2 at the origin: an obstacle 1 m ahead, free floor 2 m ahead (points
        // at cell centres).
        let start = Pose2::default();
        let (obstacle, floor) = ([1.025, 0.025], [2.025, 0.325]);
        for _ in 0..2 {
            m.integrate(start, &frame_with(&[(obstacle, OCCUPIED), (floor, FREE)])?);
        }
        // Frame 3, 0.8 m further and turned 90° left: sees nothing (all unknown).
        let moved = Pose2 {
            x: 0.8,
            y: 0.0,
            theta: std::f64::consts::FRAC_PI_2,
        };
        m.integrate(moved, &frame_with(&[])?);
        let v = m.view(moved);
        // The obstacle is 0.225 m to the robot's right now.
        assert_eq!(at(v, [0.025, -0.225]), Some(OCCUPIED));
        assert_eq!(at(v, [0.325, -1.225]), Some(FREE));
        // Never seen: unknown.
        assert_eq!(at(v, [2.0, 2.0]), Some(UNKNOWN));
        // Seen free as often as it was seen occupied, in units of the gains (2 sightings ×
        // occupied gain 2 / free gain 2 = 2 frames), the obstacle clears.
        let cfg = LocalMapConfig::default();
        let needed = 2 * cfg.occupied_gain / cfg.free_gain;
        assert_eq!(needed, 2);
        for k in 0..needed {
            assert_eq!(at(m.view(start), obstacle), Some(OCCUPIED), "after {k}");
            m.integrate(start, &frame_with(&[(obstacle, FREE)])?);
        }
        assert_eq!(at(m.view(start), obstacle), Some(FREE));
        Ok(())
    }

    /// One frame's obstacle counts while that frame is the latest; once out of view it is
    /// kept only after a second sighting (`confirm_sightings` 2), and with 1 after the first.
    #[test]
    fn an_obstacle_seen_once_is_not_kept_out_of_view() -> Result<(), MapError> {
        let (start, obstacle) = (Pose2::default(), [1.025, 0.025]);
        let away = Pose2 {
            theta: std::f64::consts::PI,
            ..start
        };
        for (confirm, sightings, kept) in [(2, 1, false), (2, 2, true), (1, 1, true)] {
            let cfg = LocalMapConfig {
                confirm_sightings: confirm,
                ..Default::default()
            };
            let mut m = LocalMap::new(cfg, &MapConfig::default(), &camera())?;
            for _ in 0..sightings {
                m.integrate(start, &frame_with(&[(obstacle, OCCUPIED)])?);
            }
            assert_eq!(at(m.view(start), obstacle), Some(OCCUPIED));
            // Turned round: the frame sees nothing of it.
            m.integrate(away, &frame_with(&[])?);
            let want = if kept { OCCUPIED } else { UNKNOWN };
            assert_eq!(
                at(m.view(start), obstacle),
                Some(want),
                "confirm {confirm}, {sightings} sightings"
            );
        }
        Ok(())
    }

    /// The blind zone of the test camera at 20° and 0.45 m: the bottom row looks 48° down
    /// (20° + atan(120.5 / 225)), and meets the floor 0.405 m ahead.
    #[test]
    fn forgets_the_blind_zone_but_not_what_the_frame_sees() -> Result<(), MapError> {
        let mount = crate::camera::Mount::from_degrees(20.0, 0.45, 0.0);
        let blind = blind_zone_radius_m(&camera(), &mount);
        assert!((blind - 0.405).abs() < 0.005, "{blind}");
        let mut m = LocalMap::new(LocalMapConfig::default(), &MapConfig::default(), &camera())?;
        let pose = Pose2::default();
        let (feet, beside, far) = ([0.275, 0.025], [0.025, 0.325], [1.025, 0.025]);
        for _ in 0..2 {
            m.integrate(
                pose,
                &frame_with(&[(feet, OCCUPIED), (beside, OCCUPIED), (far, OCCUPIED)])?,
            );
        }
        // The latest frame sees only the cell beside the robot (and the far one).
        m.integrate(pose, &frame_with(&[(beside, OCCUPIED), (far, OCCUPIED)])?);
        assert_eq!(at(m.view(pose), feet), Some(OCCUPIED));
        assert_eq!(m.forget_within(pose, blind + 0.1), 1);
        let v = m.view(pose);
        assert_eq!(at(v, feet), Some(UNKNOWN));
        assert_eq!(at(v, beside), Some(OCCUPIED));
        assert_eq!(at(v, far), Some(OCCUPIED));
        Ok(())
    }

    #[test]
    fn recentres_keeping_cells_and_clears_on_a_jump() -> Result<(), MapError> {
        let cfg = LocalMapConfig {
            size_m: 4.0,
            ..Default::default()
        };
        let mut m = LocalMap::new(cfg, &MapConfig::default(), &camera())?;
        let mut pose = Pose2::default();
        let obstacle = [1.025, 0.525];
        for _ in 0..2 {
            m.integrate(pose, &frame_with(&[(obstacle, OCCUPIED)])?);
        }
        // Walk 1.4 m in small steps (a recentre after 1 m), seeing nothing.
        for _ in 0..14 {
            pose.x += 0.1;
            m.integrate(pose, &frame_with(&[])?);
        }
        assert!(m.origin[0] > -2.0, "recentred: {:?}", m.origin);
        // The obstacle is 0.4 m behind and 0.5 m left: the view covers x from 0 only, so
        // look from a pose 1 m back.
        let back = Pose2 { x: 0.0, ..pose };
        assert_eq!(at(m.view(back), obstacle), Some(OCCUPIED));
        // A 2 m jump forgets it.
        let far = Pose2 {
            x: pose.x + 2.0,
            ..pose
        };
        m.integrate(far, &frame_with(&[])?);
        assert_eq!(at(m.view(back), obstacle), Some(UNKNOWN));
        Ok(())
    }

    #[test]
    fn view_grows_to_cover_the_radius() -> Result<(), MapError> {
        let mut m = LocalMap::new(LocalMapConfig::default(), &MapConfig::default(), &camera())?;
        let pose = Pose2::default();
        let obstacle = [1.025, 0.525];
        m.integrate(pose, &frame_with(&[(obstacle, OCCUPIED)])?);
        let base = m.view(pose).clone();
        // 4 m around the robot: past the frame grid (1 m behind, ±2.5 m) on three sides.
        let behind_left = [-3.9, 3.9];
        assert_eq!(at(&base, behind_left), None);
        let v = m.view_around(pose, Some(4.0)).clone();
        assert!(
            at(&v, behind_left).is_some(),
            "{:?} {}x{}",
            v.origin_m,
            v.width,
            v.height
        );
        assert_eq!(at(&v, [-4.1, 0.0]), None);
        // The frame grid's cells keep their places and values; it still reaches 5 m ahead.
        assert_eq!(at(&v, obstacle), Some(OCCUPIED));
        let grown = [
            (base.origin_m[0] - v.origin_m[0]) / 0.05,
            (base.origin_m[1] - v.origin_m[1]) / 0.05,
        ];
        assert!(
            grown.iter().all(|g| (g - g.round()).abs() < 1e-6),
            "{grown:?}"
        );
        assert!(at(&v, [4.9, 0.0]).is_some());
        assert_eq!(v.data.len(), v.width as usize * v.height as usize);
        // Never beyond the memory: 20 m grows the grid to 6 m only.
        let v = m.view_around(pose, Some(20.0));
        let far_edge = v.origin_m[1] + f64::from(v.height) * v.resolution_m;
        assert!((far_edge - 6.0).abs() < 0.051, "{far_edge}");
        // Without a radius, back to the frame grid.
        let v = m.view_around(pose, None);
        assert_eq!(
            (v.width, v.height, v.origin_m),
            (base.width, base.height, base.origin_m)
        );
        Ok(())
    }

    #[test]
    fn rejects_bad_config() {
        let bad = LocalMapConfig {
            free_gain: 0,
            ..Default::default()
        };
        let err = LocalMap::new(bad, &MapConfig::default(), &camera()).expect_err("free_gain 0");
        assert!(err.to_string().contains("free_gain"), "{err}");
        // Evidence 6 at 2 per sighting: a fourth sighting cannot be reached.
        let bad = LocalMapConfig {
            confirm_sightings: 4,
            ..Default::default()
        };
        let err = LocalMap::new(bad, &MapConfig::default(), &camera()).expect_err("confirm 4");
        assert!(err.to_string().contains("confirm_sightings"), "{err}");
    }
}
