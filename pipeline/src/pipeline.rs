//! The whole perception pipeline for one camera: stereo → ground re-calibration → floor
//! suppression → segmentation → map → plan, with the self-checks of [`crate::checks`],
//! per-stage timing and the JSON report of the CLI contract.
//!
//! The disparity range has one rule: the top-level `max_disparity` of the config, else
//! camera.json's `max_disparity`, else derived from the nominal mount
//! ([`CameraModel::disparity_range`]); rounded up to a multiple of 16, and at most
//! min(512, width / 2): a value given beyond that is an error, a derived one is capped.

use crate::camera::{CameraModel, Mount, MountJson};
use crate::checks::{ChecksConfig, ChecksError, SwapCheck, Warning, WarningKind};
use crate::floor::{FloorClassifier, FloorConfig, FloorError, PixelClass, TextureGap};
use crate::ground::{
    CalibrationNotice, GroundCalibrator, GroundConfig, GroundError, GroundEstimate, RejectReason,
    Verdict,
};
use crate::image::GrayImage;
use crate::plan::PlanStatus;
use crate::segment::{Cluster, ClusterKind, SegmentConfig, SegmentError, Segmenter};
use crate::stereo::{DisparityImage, StereoConfig, StereoError, StereoMatcher, StereoTiming};
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Errors of the pipeline: a stage's error, or input that does not fit the camera.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("stereo")]
    Stereo(#[from] StereoError),
    #[error("ground")]
    Ground(#[from] GroundError),
    #[error("floor")]
    Floor(#[from] FloorError),
    #[error("segmentation")]
    Segment(#[from] SegmentError),
    #[error("camera")]
    Camera(#[from] crate::camera::CameraError),
    #[error("{which} image is {width}x{height}, the camera is {expected_width}x{expected_height}")]
    ImageSize {
        which: &'static str,
        width: u32,
        height: u32,
        expected_width: u32,
        expected_height: u32,
    },
    #[error("config {what} is not valid pipeline TOML")]
    Config {
        what: String,
        #[source]
        source: toml::de::Error,
    },
    #[error("map")]
    Map(#[from] crate::map::MapError),
    #[error("planner")]
    Plan(#[from] crate::plan::PlanError),
    #[error("checks")]
    Checks(#[from] ChecksError),
    #[error(
        "no disparity in the search range 0..{max_disparity} px gives a positive depth with doffs_px = {doffs_px} (d + doffs must be > 0): camera.json's doffs_px is wrong"
    )]
    ImpossibleDepth { max_disparity: u32, doffs_px: f64 },
    #[error(
        "binning = {binning} is out of range: 1 to {max}, and the {width}x{height} images must keep at least 64x32 pixels"
    )]
    Binning {
        binning: u32,
        max: u32,
        width: u32,
        height: u32,
    },
    #[error(
        "max_disparity {value} px from {source_name} is beyond the limit {limit} px (min(512, width/2) for a {width} px wide image)"
    )]
    DisparityRange {
        value: u32,
        source_name: &'static str,
        limit: u32,
        width: u32,
    },
}

/// The robot the pipeline plans for; it overrides the robot fields of the stage configs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RobotConfig {
    /// Diameter, metres (default: Nomad Scout, 0.41 m).
    pub diameter_m: f64,
    /// Height, metres: anything higher is ignored.
    pub height_m: f64,
    /// Extra clearance the planner keeps from obstacles beyond the robot's radius, metres:
    /// covers the stereo error on obstacle edges and path-following error.
    pub clearance_m: f64,
    /// The clearance accepted instead in a gap too narrow for `clearance_m`, metres (the
    /// planner's tight radius is the robot's radius plus this).
    pub min_clearance_m: f64,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            diameter_m: 0.41,
            height_m: 0.6,
            clearance_m: 0.12,
            min_clearance_m: 0.05,
        }
    }
}

/// Configuration of the whole pipeline (the CLI's `--config CONFIG.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PipelineConfig {
    pub robot: RobotConfig,
    /// Disparity search range override, pixels of the camera's full resolution; default
    /// from the camera.
    pub max_disparity: Option<u32>,
    /// Process the images binned `binning` × `binning` (1 to
    /// [`crate::binning::MAX_BINNING`]; 1, the default, is full resolution): every stage
    /// runs on the binned images and the answers come back at the camera's resolution
    /// (see [`crate::binning`]). 2 makes a frame about three times cheaper and depth half
    /// as fine. `speckle_max_pixels` is full-resolution pixels and shrinks by `binning`²,
    /// segmentation's `min_pixels` shrinks by `binning` only (the smallest cluster is then
    /// twice the full-resolution one in area), `min_texture` grows by √`binning`; the
    /// other pixel values (disparity steps and noise, and `min_voxel_pixels`) are the
    /// binned image's.
    /// `min_voxel_pixels` stays as it is: binned depth scatters twice as far, and the stray
    /// pixels spread over more voxels (on the OAK-D `cycles` pair a voxel threshold shrunk
    /// to 2 joined the toy car, the balance bike and the doors into one cluster; at 5 the
    /// bike stands apart).
    /// Binning is for cameras of 640 × 480 and more: binned to 320 × 240 the closed-loop
    /// scenes pass as at full resolution; a 320 × 240 camera binned to 160 × 120 passed a
    /// box corner 3.5 cm off in the closed loop and stood still beside a stair.
    pub binning: u32,
    pub stereo: StereoConfig,
    pub ground: GroundConfig,
    pub floor: FloorConfig,
    pub segment: SegmentConfig,
    pub map: crate::map::MapConfig,
    /// Obstacle memory across frames that come with an odometry pose.
    pub local_map: crate::local_map::LocalMapConfig,
    pub planner: crate::plan::PlannerConfig,
    /// Self-checks: when not to trust a frame.
    pub checks: ChecksConfig,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            robot: RobotConfig::default(),
            max_disparity: None,
            binning: 1,
            stereo: StereoConfig::default(),
            ground: GroundConfig::default(),
            floor: FloorConfig::default(),
            segment: SegmentConfig::default(),
            map: crate::map::MapConfig::default(),
            local_map: crate::local_map::LocalMapConfig::default(),
            planner: crate::plan::PlannerConfig::default(),
            checks: ChecksConfig::default(),
        }
    }
}

/// A stage config field that the pipeline derives from `[robot]` or the top-level
/// `max_disparity`: rejected when a config file sets it, since it would be overwritten.
pub(crate) fn derived_field<'de, D: serde::Deserializer<'de>, T>(_: D) -> Result<T, D::Error> {
    Err(serde::de::Error::custom(
        "this field is derived by the pipeline: set [robot] diameter_m / height_m / clearance_m / min_clearance_m, or the top-level max_disparity, instead",
    ))
}

impl PipelineConfig {
    /// The planner's configuration with the radii derived from `[robot]`: the robot's
    /// radius plus its clearance plus half a map cell, and plus the smaller clearance as the
    /// tight radius.
    ///
    /// The half cell: the planner measures from occupied cell centres, but an obstacle's
    /// surface may lie anywhere in its cell, up to half a cell nearer (issue 13: the true
    /// clearance at box corners fell below `clearance_m`). The tight radius, only tried
    /// where the full one finds no way, does without it so that a doorway 12 cm wider than
    /// the robot stays passable. The route the robot is on is kept while it clears the
    /// obstacles without the half cell (`keep_radius_m`): with it, the larger radius alone
    /// made the route commitment let go of the route round a box (13 and 9 switches of
    /// side in clutter, where 8 are allowed).
    pub fn planner_config(&self) -> crate::plan::PlannerConfig {
        let half = self.robot.diameter_m / 2.0;
        crate::plan::PlannerConfig {
            robot_radius_m: half + self.robot.clearance_m + self.map.resolution_m / 2.0,
            tight_radius_m: Some(half + self.robot.min_clearance_m.min(self.robot.clearance_m)),
            keep_radius_m: Some(half + self.robot.clearance_m),
            ..self.planner.clone()
        }
    }

    /// Parses TOML; `what` names the source in errors.
    pub fn from_toml(text: &str, what: &str) -> Result<Self, PipelineError> {
        toml::from_str(text).map_err(|source| PipelineError::Config {
            what: what.to_owned(),
            source,
        })
    }
}

/// Milliseconds per stage of one frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageTiming {
    /// With binning: binning the pair and bringing the answers back to full resolution.
    pub binning_ms: f64,
    pub stereo_ms: f64,
    pub census_ms: f64,
    pub cost_ms: f64,
    pub aggregate_ms: f64,
    pub texture_ms: f64,
    pub speckle_ms: f64,
    pub ground_ms: f64,
    pub floor_ms: f64,
    pub segment_ms: f64,
    pub map_ms: f64,
    pub plan_ms: f64,
    /// The half-resolution swap check (only on frames with a low match rate).
    pub checks_ms: f64,
    /// The pipeline's own total: every stage above, not `decode_ms`.
    pub total_ms: f64,
    /// Decoding the frame's images (PNG) before the pipeline, by its caller (the service);
    /// 0 for raw images and where the caller does not time it.
    pub decode_ms: f64,
}

/// The stages, built once per camera.
#[derive(Debug)]
pub struct Pipeline {
    /// The camera the images come from.
    camera: CameraModel,
    /// The camera the stages see: `camera` binned (itself without binning).
    stage_camera: CameraModel,
    /// With binning: the binned pair, and the answers brought back to full resolution.
    binned: Option<([GrayImage; 2], crate::binning::FullResolution)>,
    stereo: StereoMatcher,
    ground: GroundCalibrator,
    floor: FloorClassifier,
    segment: Segmenter,
    map: crate::map::MapBuilder,
    local_map: Option<crate::local_map::LocalMap>,
    planner: crate::plan::Planner,
    negative: Vec<bool>,
    no_mount_labels: Vec<u16>,
    checks: ChecksConfig,
    swap_check: Option<SwapCheck>,
    warnings: Vec<Warning>,
    /// The route the robot was last given and its goal, in the odometry frame (with the
    /// memory only): kept while no clearly better one appears.
    route: Vec<[f64; 2]>,
    route_goal: Option<[f64; 2]>,
}

/// One frame's results, borrowed from the pipeline's buffers.
#[derive(Debug)]
pub struct FrameOutput<'a> {
    pub disparity: &'a DisparityImage,
    pub calibration: GroundEstimate,
    pub classes: Option<&'a [PixelClass]>,
    pub clusters: &'a [Cluster],
    /// Per-pixel labels (see [`crate::segment::label`]).
    pub labels: &'a [u16],
    pub gaps: &'a [TextureGap],
    /// The frame's warnings (texture gaps and the self-checks).
    pub warnings: &'a [Warning],
    /// Fraction of the image's pixels left as obstacle after floor suppression.
    pub floor_residual_fraction: f64,
    /// The navigation map (when the floor is known).
    pub map: Option<&'a crate::map::OccupancyGrid>,
    /// The path to the goal, when one was asked for and the map exists.
    pub path: Option<crate::plan::Plan>,
    /// The planner's inflated obstacles (row-major over the map) and its diffusion window
    /// with ln u, when a path was asked for.
    pub planner: Option<&'a crate::plan::Planner>,
    pub timing: StageTiming,
}

impl Pipeline {
    pub fn new(input_camera: &CameraModel, config: &PipelineConfig) -> Result<Self, PipelineError> {
        input_camera.validate()?;
        config.checks.validate()?;
        let n = config.binning;
        let camera = &input_camera.binned(n.max(1));
        // Binned images keep at least 64 × 32 pixels; full resolution leaves the size to the
        // matcher's own check.
        let too_small = n > 1 && (camera.width < 64 || camera.height < 32);
        if n == 0 || n > crate::binning::MAX_BINNING || too_small {
            return Err(PipelineError::Binning {
                binning: n,
                max: crate::binning::MAX_BINNING,
                width: input_camera.width,
                height: input_camera.height,
            });
        }
        let mut stereo_cfg = config.stereo.clone();
        stereo_cfg.max_disparity = binned_range(disparity_range(input_camera, config)?, camera, n);
        // The speckles' size is in full-resolution pixels (see `binning`).
        stereo_cfg.speckle_max_pixels = stereo_cfg.speckle_max_pixels.div_ceil(n * n).max(1);
        // Binning averages the sensor noise down by `n` and makes a surface's step per pixel
        // `n` times larger: the texture threshold grows by √n, between the two. Unchanged,
        // a rendered scene's dark background (noise of 0–3 grey levels) matched as a
        // phantom obstacle 0.65 m ahead; × `n`, the motorcycle's weak textures were lost
        // (bad-2 21.2 % against 18.6 % with √n and 17.6 % unchanged).
        stereo_cfg.min_texture *= (n as f32).sqrt();
        // d + doffs > 0 for a point in front of the camera: some disparity must give one.
        if f64::from(stereo_cfg.max_disparity - 1) + camera.doffs_px <= 0.0 {
            return Err(PipelineError::ImpossibleDepth {
                max_disparity: stereo_cfg.max_disparity,
                doffs_px: camera.doffs_px,
            });
        }
        let mut floor_cfg = config.floor.clone();
        floor_cfg.robot_diameter_m = config.robot.diameter_m;
        floor_cfg.robot_height_m = config.robot.height_m;
        let mut seg_cfg = config.segment.clone();
        seg_cfg.robot_diameter_m = config.robot.diameter_m;
        // A cluster's least size shrinks by `n`, not `n`²: binned matches in dark, noisy
        // regions make small phantom clusters (27–29 binned pixels, 0.7 m ahead at the
        // camera's height, in three rendered scenes), which a quarter of the threshold kept.
        seg_cfg.min_pixels = seg_cfg.min_pixels.div_ceil(n).max(1);
        let plan_cfg = config.planner_config();
        Ok(Self {
            swap_check: SwapCheck::new(
                camera.width,
                camera.height,
                stereo_cfg.max_disparity,
                &stereo_cfg,
            )?,
            checks: config.checks.clone(),
            warnings: Vec::new(),
            stereo: StereoMatcher::new(camera.width, camera.height, stereo_cfg)?,
            ground: GroundCalibrator::for_binned_images(config.ground.clone(), camera, n)?,
            floor: FloorClassifier::new(floor_cfg, camera)?,
            segment: Segmenter::new(seg_cfg, camera)?,
            map: crate::map::MapBuilder::new(&config.map)?,
            local_map: config
                .local_map
                .enabled
                .then(|| {
                    crate::local_map::LocalMap::new(config.local_map.clone(), &config.map, camera)
                })
                .transpose()?,
            planner: crate::plan::Planner::new(plan_cfg)?,
            negative: Vec::new(),
            route: Vec::new(),
            route_goal: None,
            no_mount_labels: vec![0; camera.width as usize * camera.height as usize],
            stage_camera: camera.clone(),
            binned: (n > 1).then(|| {
                let blank = GrayImage::default;
                let full =
                    crate::binning::FullResolution::new(n, input_camera.width, input_camera.height);
                ([blank(), blank()], full)
            }),
            camera: input_camera.clone(),
        })
    }

    /// The camera the pipeline was built for (the images' camera, binned or not).
    pub fn camera(&self) -> &CameraModel {
        &self.camera
    }

    /// The stereo matcher (its configuration and the cost kernel it runs).
    pub fn stereo(&self) -> &StereoMatcher {
        &self.stereo
    }

    /// The re-calibration state.
    pub fn calibrator(&mut self) -> &mut GroundCalibrator {
        &mut self.ground
    }

    /// What a restart keeps: the re-calibration's state, the obstacle memory and the
    /// route the robot is on. A pipeline restored from it answers the next frame as this
    /// one would (a replayed recording depends on it).
    pub fn state(&self) -> crate::state::PipelineState {
        crate::state::PipelineState {
            calibration: self.ground.state(),
            memory: self.local_map.as_ref().map(|m| m.snapshot()),
            route: self.route_goal.map(|goal_m| crate::state::RouteState {
                waypoints_m: self.route.clone(),
                goal_m,
            }),
        }
    }

    /// Takes up a state saved by [`Self::state`] (a pipeline for the same camera and
    /// configuration); meant for a new pipeline. On an error the pipeline is left as new:
    /// no estimate, an empty memory.
    pub fn restore(
        &mut self,
        state: &crate::state::PipelineState,
    ) -> Result<(), crate::state::StateError> {
        use crate::state::StateError;
        match (self.local_map.as_mut(), state.memory.as_ref()) {
            (Some(m), Some(saved)) => m.restore(saved)?,
            (None, None) => {}
            (Some(_), None) => {
                return Err(StateError::MemoryPresence {
                    found: "no",
                    expected: "keeps one",
                });
            }
            (None, Some(_)) => {
                return Err(StateError::MemoryPresence {
                    found: "an",
                    expected: "keeps none (local_map.enabled = false)",
                });
            }
        }
        if let Err(e) = self.ground.restore(&state.calibration) {
            self.clear_obstacle_memory();
            return Err(e);
        }
        self.route.clear();
        self.route_goal = None;
        if let Some(route) = &state.route {
            self.route.extend_from_slice(&route.waypoints_m);
            self.route_goal = Some(route.goal_m);
        }
        Ok(())
    }

    /// Forgets the obstacle memory (e.g. when the robot's odometry was reset).
    pub fn clear_obstacle_memory(&mut self) {
        if let Some(m) = self.local_map.as_mut() {
            m.clear();
        }
    }

    /// Forgets the obstacles remembered in the camera's blind zone around the robot at the
    /// odometry pose `pose` (closer than the nearest floor in view, under the mount in use,
    /// plus [`BLIND_ZONE_MARGIN_M`]), except what the latest frame saw: a way out for a
    /// robot held by an obstacle it cannot look at again. Returns the number of obstacle
    /// cells forgotten (0 without the memory or a mount).
    pub fn forget_blind_zone(&mut self, pose: crate::geometry::Pose2) -> usize {
        let Some(mount) = self.ground.reference().or_else(|| self.ground.nominal()) else {
            return 0;
        };
        let radius = crate::local_map::blind_zone_radius_m(&self.stage_camera, &mount);
        self.local_map.as_mut().map_or(0, |m| {
            m.forget_within(pose, (radius + BLIND_ZONE_MARGIN_M).min(m.reach_m()))
        })
    }

    /// The disparity stage alone.
    pub fn disparity(
        &mut self,
        left: &GrayImage,
        right: &GrayImage,
    ) -> Result<&DisparityImage, PipelineError> {
        self.check_images(left, right)?;
        let Some(([l, r], full)) = self.binned.as_mut() else {
            return Ok(self.stereo.disparity_from_stereo(left, right)?);
        };
        left.bin_into(full.binning, l);
        right.bin_into(full.binning, r);
        let binned = self.stereo.disparity_from_stereo(l, r)?;
        binned.upsample_into(full.binning, &mut full.disparity);
        Ok(&full.disparity)
    }

    fn check_images(&self, left: &GrayImage, right: &GrayImage) -> Result<(), PipelineError> {
        for (which, img) in [("left", left), ("right", right)] {
            let camera = &self.camera;
            if img.width() != camera.width || img.height() != camera.height {
                return Err(PipelineError::ImageSize {
                    which,
                    width: img.width(),
                    height: img.height(),
                    expected_width: camera.width,
                    expected_height: camera.height,
                });
            }
        }
        Ok(())
    }

    /// Runs every stage on one rectified pair.
    pub fn process(
        &mut self,
        left: &GrayImage,
        right: &GrayImage,
    ) -> Result<FrameOutput<'_>, PipelineError> {
        self.process_to(left, right, None)
    }

    /// Runs every stage on one rectified pair and plans from the robot (the ground-frame
    /// origin) to `goal` (ground frame, metres) when one is given.
    pub fn process_to(
        &mut self,
        left: &GrayImage,
        right: &GrayImage,
        goal: Option<[f64; 2]>,
    ) -> Result<FrameOutput<'_>, PipelineError> {
        self.process_at(left, right, goal, None)
    }

    /// Like [`Self::process_to`], for a frame taken at the odometry pose `odom`: the frame's
    /// grid is fused into the obstacle memory and the map and the path come from the fused
    /// grid (in this frame's ground frame). Without a pose (or with the memory disabled),
    /// the frame is planned alone.
    pub fn process_at(
        &mut self,
        left: &GrayImage,
        right: &GrayImage,
        goal: Option<[f64; 2]>,
        odom: Option<crate::geometry::Pose2>,
    ) -> Result<FrameOutput<'_>, PipelineError> {
        self.check_images(left, right)?;
        let t0 = Instant::now();
        let mut timing = self.match_pair(left, right)?;
        let t_ground = Instant::now();
        let calibration = self
            .ground
            .estimate_at(self.stereo.disparity_image(), odom)?;
        timing.ground_ms = ms(t_ground, Instant::now());
        calibration_warnings(&calibration, &mut self.warnings);
        let Some(mount) = calibration.mount else {
            timing.total_ms = ms(t0, Instant::now());
            return Ok(self.without_floor(calibration, timing));
        };
        let frame = self.find_obstacles(&mount, &calibration, &mut timing)?;
        let output = self.navigate(&frame, calibration, goal, odom, timing)?;
        Ok(FrameOutput {
            timing: StageTiming {
                total_ms: ms(t0, Instant::now()),
                ..output.timing
            },
            ..output
        })
    }

    /// Dense stereo (the frame's warnings start here) and the match-rate check; the
    /// timing of both.
    fn match_pair(
        &mut self,
        left: &GrayImage,
        right: &GrayImage,
    ) -> Result<StageTiming, PipelineError> {
        let t0 = Instant::now();
        // The binned pair is taken out of `self` while the stages borrow it.
        let mut images = self.binned.as_mut().map(|([l, r], full)| {
            left.bin_into(full.binning, l);
            right.bin_into(full.binning, r);
            [std::mem::take(l), std::mem::take(r)]
        });
        let (left, right) = match &images {
            Some([l, r]) => (l, r),
            None => (left, right),
        };
        let t_binned = Instant::now();
        let matched = self.stereo.disparity_from_stereo(left, right).map(|_| ());
        let st: StereoTiming = self.stereo.timing();
        let t1 = Instant::now();
        self.warnings.clear();
        let match_rate = self.stereo.disparity_image().valid_fraction();
        if matched.is_ok() && images.is_some() {
            self.check_sign();
        }
        let checked = match matched {
            Ok(()) if match_rate < self.checks.min_match_rate => {
                self.check_match_rate(left, right, match_rate)
            }
            other => other.map_err(PipelineError::from),
        };
        if let (Some(([l, r], _)), Some([bl, br])) = (self.binned.as_mut(), images.as_mut()) {
            (*l, *r) = (std::mem::take(bl), std::mem::take(br));
        }
        checked?;
        Ok(StageTiming {
            binning_ms: ms(t0, t_binned),
            stereo_ms: ms(t_binned, t1),
            census_ms: st.census_ms,
            cost_ms: st.cost_ms,
            aggregate_ms: st.aggregate_ms,
            texture_ms: st.texture_ms,
            speckle_ms: st.speckle_ms,
            checks_ms: ms(t1, Instant::now()),
            ..Default::default()
        })
    }

    /// The output of a frame without a floor and without a nominal mount: nothing can be
    /// told from the floor, so every pixel with a disparity is labelled ignored.
    fn without_floor(
        &mut self,
        calibration: GroundEstimate,
        mut timing: StageTiming,
    ) -> FrameOutput<'_> {
        let disparity = self.stereo.disparity_image();
        for (l, &d) in self.no_mount_labels.iter_mut().zip(disparity.values()) {
            *l = if d >= 0.0 {
                crate::segment::label::IGNORED
            } else {
                crate::segment::label::NO_DISPARITY
            };
        }
        let stage = Answers {
            disparity,
            labels: &self.no_mount_labels,
            classes: None,
            clusters: &[],
            gaps: &[],
        };
        let t0 = Instant::now();
        let answers = at_full_resolution(&mut self.binned, stage, &mut self.warnings);
        timing.binning_ms += ms(t0, Instant::now());
        answers.output(calibration, &self.warnings, timing)
    }

    /// Floor suppression (eq. 6) and segmentation with the frame's mount, with the texture
    /// gap and geometry warnings; the ground frame they used.
    fn find_obstacles(
        &mut self,
        mount: &Mount,
        calibration: &GroundEstimate,
        timing: &mut StageTiming,
    ) -> Result<crate::geometry::GroundFrame, PipelineError> {
        let t0 = Instant::now();
        let disparity = self.stereo.disparity_image();
        let model = self.ground.floor_model(mount);
        // The noise measured about this frame's own plane, when that plane is the one in use.
        let noise = calibration
            .support
            .filter(|_| calibration.accepted() || calibration.weak_in_use)
            .map(|f| f.noise_px);
        self.floor.classify(disparity, &model, noise)?;
        let t1 = Instant::now();
        self.segment
            .segment(disparity, self.floor.classes(), &model)?;
        timing.floor_ms = ms(t0, t1);
        timing.segment_ms = ms(t1, Instant::now());
        texture_gap_warnings(self.floor.gaps(), &mut self.warnings);
        // Only a mount that this frame's floor did not confirm can be wrong this way.
        if !calibration.floor_in_use_seen() {
            let shares = crate::checks::floor_view_shares(
                self.floor.classes(),
                self.stage_camera.width,
                &model.frame().floor_plane(),
            );
            // A strong estimate that only drifted from the anchor (within the jump limits
            // of the last) says little against the mount: near a wall the "floor" picks up
            // the wall's foot. One that jumped does.
            let strong_disagrees = calibration.verdict == Some(Verdict::Strong)
                && !matches!(calibration.rejected, Some(RejectReason::Drift { .. }));
            geometry_warnings(&shares, &self.checks, strong_disagrees, &mut self.warnings);
        }
        Ok(*model.frame())
    }

    /// The frame's grid (fused into the memory when there is a pose), the path to the goal
    /// on it, and the frame's output.
    fn navigate(
        &mut self,
        frame: &crate::geometry::GroundFrame,
        calibration: GroundEstimate,
        goal: Option<[f64; 2]>,
        odom: Option<crate::geometry::Pose2>,
        mut timing: StageTiming,
    ) -> Result<FrameOutput<'_>, PipelineError> {
        let t0 = Instant::now();
        self.negative.clear();
        self.negative.extend(
            self.segment
                .clusters()
                .iter()
                .map(|k| k.kind == ClusterKind::Negative),
        );
        let disparity = self.stereo.disparity_image();
        let map = self.map.build(
            &self.stage_camera,
            frame,
            disparity,
            self.segment.labels(),
            &self.negative,
        );
        // With the memory, the plan is kept within a disc around the robot that reaches
        // past the goal: the same region whichever way the robot faces, so the plan does not
        // change when it only turns.
        let (map, horizon) = match (self.local_map.as_mut(), odom) {
            (Some(memory), Some(pose)) if pose.is_finite() => {
                memory.integrate(pose, map);
                let horizon =
                    goal.map(|g| (g[0].hypot(g[1]) + HORIZON_BEYOND_GOAL_M).min(memory.reach_m()));
                (memory.view_around(pose, horizon), horizon)
            }
            _ => (map, None),
        };
        let t1 = Instant::now();
        let trusted = !self.warnings.iter().any(|w| w.distrusts);
        let path = match goal {
            Some(g) => {
                let mut plan = self.planner.plan_within(map, [0.0, 0.0], g, horizon)?;
                plan.trusted = trusted;
                if let Some(pose) = odom.filter(|_| horizon.is_some()) {
                    commit_route(
                        &mut self.planner,
                        map,
                        pose,
                        g,
                        &mut self.route,
                        &mut self.route_goal,
                        &mut plan,
                    );
                }
                Some(plan)
            }
            None => None,
        };
        timing.map_ms = ms(t0, t1);
        let t2 = Instant::now();
        timing.plan_ms = ms(t1, t2);
        let stage = Answers {
            disparity,
            labels: self.segment.labels(),
            classes: Some(self.floor.classes()),
            clusters: self.segment.clusters(),
            gaps: self.floor.gaps(),
        };
        let answers = at_full_resolution(&mut self.binned, stage, &mut self.warnings);
        timing.binning_ms += ms(t2, Instant::now());
        Ok(FrameOutput {
            floor_residual_fraction: self.floor.obstacle_fraction(),
            planner: path.as_ref().map(|_| &self.planner),
            map: Some(map),
            path,
            ..answers.output(calibration, &self.warnings, timing)
        })
    }

    /// With binning: the sign test of the binned pair (see
    /// [`crate::checks::disparity_sign_votes`]), and the swap warning when most of its
    /// textured points match at negative disparities.
    fn check_sign(&mut self) {
        let disparity = self.stereo.disparity_image();
        let votes = crate::checks::disparity_sign_votes(
            self.stereo.census(),
            disparity.width() as usize,
            disparity.height() as usize,
            self.stereo.config().max_disparity as usize,
        );
        let swapped = f64::from(votes.negative)
            >= self.checks.swap_ratio * f64::from(votes.positive)
            && votes.negative >= MIN_SIGN_VOTES;
        if swapped {
            self.warnings.push(Warning::new(
                WarningKind::LeftRightSwapped,
                format!(
                    "left and right swapped? {} textured points match best at a negative disparity, {} at a positive one (binned images)",
                    votes.negative, votes.positive
                ),
            ));
        }
    }

    /// The low match rate warning, and the swap hint when the swapped order matches far
    /// better (both orders at half resolution: about a quarter of a frame's matching).
    fn check_match_rate(
        &mut self,
        left: &GrayImage,
        right: &GrayImage,
        match_rate: f64,
    ) -> Result<(), PipelineError> {
        self.warnings.push(Warning::new(
            WarningKind::LowMatchRate,
            format!(
                "only {:.1} % of the pixels matched (at least {:.1} % expected): a blank view, a covered lens, or images that are not a rectified pair",
                100.0 * match_rate,
                100.0 * self.checks.min_match_rate
            ),
        ));
        let Some(check) = self.swap_check.as_mut() else {
            return Ok(());
        };
        let (given, swapped) = check.match_rates(left, right)?;
        let told = self
            .warnings
            .iter()
            .any(|w| w.kind == WarningKind::LeftRightSwapped);
        if !told
            && swapped >= self.checks.swap_ratio * given
            && swapped >= self.checks.min_match_rate
        {
            self.warnings.push(Warning::new(
                WarningKind::LeftRightSwapped,
                format!(
                    "left and right swapped? in the other order {:.1} % of the pixels match against {:.1} % as given (half resolution)",
                    100.0 * swapped,
                    100.0 * given
                ),
            ));
        }
        Ok(())
    }
}

/// Least votes for the sign test to call a pair swapped: on the binned OAK-D pairs 320–470
/// of its ~1200 points vote, a blank view far fewer.
const MIN_SIGN_VOTES: u32 = 30;

/// A frame's per-pixel answers.
struct Answers<'a> {
    disparity: &'a DisparityImage,
    labels: &'a [u16],
    classes: Option<&'a [PixelClass]>,
    clusters: &'a [Cluster],
    gaps: &'a [TextureGap],
}

impl<'a> Answers<'a> {
    /// The frame's output with these answers and its warnings, nothing from the map on.
    fn output(
        self,
        calibration: GroundEstimate,
        warnings: &'a [Warning],
        timing: StageTiming,
    ) -> FrameOutput<'a> {
        FrameOutput {
            disparity: self.disparity,
            calibration,
            classes: self.classes,
            clusters: self.clusters,
            labels: self.labels,
            gaps: self.gaps,
            warnings,
            floor_residual_fraction: 0.0,
            map: None,
            path: None,
            planner: None,
            timing,
        }
    }
}

/// The stages' answers as they are without binning; with it, brought back to full
/// resolution (and the warnings' boxes with them).
fn at_full_resolution<'a>(
    binned: &'a mut Option<([GrayImage; 2], crate::binning::FullResolution)>,
    stage: Answers<'a>,
    warnings: &mut [Warning],
) -> Answers<'a> {
    let Some((_, full)) = binned.as_mut() else {
        return stage;
    };
    full.take(
        stage.disparity,
        stage.labels,
        stage.classes,
        stage.clusters,
        stage.gaps,
        warnings,
    );
    Answers {
        disparity: &full.disparity,
        labels: &full.labels,
        classes: stage.classes.map(|_| &full.classes[..]),
        clusters: &full.clusters,
        gaps: &full.gaps,
    }
}

/// The disparity search range of images binned `n` × `n` (camera `binned`) for the
/// full-resolution range `full`: a multiple of 16 as the matcher needs, within its limit.
fn binned_range(full: u32, binned: &CameraModel, n: u32) -> u32 {
    full.div_ceil(n.max(1))
        .div_ceil(16)
        .saturating_mul(16)
        .clamp(16, crate::camera::disparity_limit(binned.width))
}

/// The disparity range by the one rule of the module docs.
fn disparity_range(camera: &CameraModel, config: &PipelineConfig) -> Result<u32, PipelineError> {
    let limit = crate::camera::disparity_limit(camera.width);
    let given = match (config.max_disparity, camera.max_disparity) {
        (Some(d), _) => Some((d, "the config's max_disparity")),
        (None, Some(d)) => Some((d, "camera.json's max_disparity")),
        (None, None) => None,
    };
    if let Some((value, source_name)) = given
        && value.div_ceil(16) * 16 > limit
    {
        return Err(PipelineError::DisparityRange {
            value,
            source_name,
            limit,
            width: camera.width,
        });
    }
    let mut cam = camera.clone();
    cam.max_disparity = given.map(|(d, _)| d);
    Ok(cam.disparity_range())
}

fn fmt_mount(m: &Mount) -> String {
    format!(
        "pitch {:.1}°, height {:.2} m, roll {:.1}°",
        m.pitch_rad.to_degrees(),
        m.height_m,
        m.roll_rad.to_degrees()
    )
}

/// Warnings about the calibration in use.
fn calibration_warnings(c: &GroundEstimate, out: &mut Vec<Warning>) {
    let weak_why = match &c.rejected {
        Some(crate::ground::RejectReason::Weak { why }) => Some(why.as_str()),
        _ => None,
    };
    if c.mount.is_none() {
        out.push(Warning::new(
            WarningKind::NoCalibration,
            "no floor found and no nominal mount in camera.json: obstacles cannot be told from the floor".into(),
        ));
    } else if !c.confirmed && c.verdict != Some(Verdict::Strong) {
        let why = weak_why.unwrap_or("no floor plane found");
        let using = if c.weak_in_use {
            "this estimate is used for this frame only"
        } else {
            "the nominal mount of camera.json is in use, unconfirmed"
        };
        out.push(Warning::new(
            WarningKind::WeakCalibration,
            format!("calibration weak ({why}); {using}"),
        ));
    }
    match c.notice {
        Some(CalibrationNotice::NominalDisagrees {
            nominal,
            measured,
            seen,
            needed,
            replaced,
        }) => out.push(Warning {
            kind: WarningKind::NominalMountDisagrees,
            bbox_px: None,
            // Replaced, the mount in use is this frame's own strong estimate.
            distrusts: !replaced,
            message: if replaced {
                format!(
                    "the floor disagrees with the nominal mount of camera.json ({}); measured {} now replaces it",
                    fmt_mount(&nominal),
                    fmt_mount(&measured)
                )
            } else {
                format!(
                    "the floor disagrees with the nominal mount of camera.json ({}): measured {} ({seen} of {needed} frames before it replaces the nominal)",
                    fmt_mount(&nominal),
                    fmt_mount(&measured)
                )
            },
        }),
        Some(CalibrationNotice::ReferenceReplaced { previous, current }) => {
            out.push(Warning::new(
                WarningKind::CalibrationReplaced,
                format!(
                    "strong estimates kept disagreeing with the reference ({}); now {}",
                    fmt_mount(&previous),
                    fmt_mount(&current)
                ),
            ))
        }
        None => {}
    }
}

fn texture_gap_warnings(gaps: &[TextureGap], out: &mut Vec<Warning>) {
    out.extend(gaps.iter().map(|g| Warning {
        kind: WarningKind::TextureGap,
        bbox_px: Some(g.bbox_px),
        distrusts: WarningKind::TextureGap.distrusts_frame(),
        message: format!(
            "no disparity over {:.2} m² of floor from {:.2} m ahead (larger than the robot's footprint): untextured floor or an unseen obstacle",
            g.area_m2, g.nearest_m
        ),
    }));
}

/// A drop over most of the floor's expected view, or an obstacle there while this frame's
/// strong floor disagrees with the mount in use: the mount is wrong. (An obstacle alone may
/// fill the view: a robot facing a wall.)
fn geometry_warnings(
    shares: &crate::checks::FloorViewShares,
    config: &ChecksConfig,
    strong_floor_disagrees: bool,
    out: &mut Vec<Warning>,
) {
    /// Too few pixels where floor is expected to judge.
    const MIN_VIEW_PIXELS: usize = 1000;
    if shares.pixels < MIN_VIEW_PIXELS {
        return;
    }
    let what = if shares.negative > config.max_drop_share {
        Some(("below the floor", shares.negative))
    } else if strong_floor_disagrees && shares.positive > config.max_obstacle_share {
        Some(("obstacle", shares.positive))
    } else {
        None
    };
    if let Some((what, share)) = what {
        out.push(Warning::new(
            WarningKind::ImplausibleGeometry,
            format!(
                "{:.0} % of the view where the mount predicts floor is {what} (floor {:.0} %): the mount is probably wrong, not the world",
                100.0 * share,
                100.0 * shares.floor
            ),
        ));
    }
}

/// `calibration` in RESULT.json.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CalibrationReport {
    pub pitch_deg: Option<f64>,
    pub height_m: Option<f64>,
    pub roll_deg: Option<f64>,
    pub accepted: bool,
    pub inliers: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// This frame's own measurement, when it differs from the mount in use (rejected).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub measured: Option<MountJson>,
    /// How sure this frame's estimate is: `strong` or `weak` (absent when no floor plane
    /// was found).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub verdict: Option<Verdict>,
    /// Whether the mount in use was found by a strong estimate (this frame's or an earlier
    /// one) rather than only given as the nominal mount or weakly measured.
    pub confirmed: bool,
    /// Floor pixels of the dense refinement.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub floor_pixels: Option<usize>,
    /// Share of the image's rows with floor support.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub floor_rows_fraction: Option<f64>,
    /// Share of the image width the floor support spreads over (5th–95th percentile).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub floor_spread: Option<f64>,
    /// Robust disparity scatter of the floor about the fit (σ), pixels: the plane residual.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub floor_noise_px: Option<f64>,
    /// Share of the searched view lying below the floor plane.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub below_floor_fraction: Option<f64>,
}

/// One entry of `clusters` in RESULT.json.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClusterReport {
    pub id: u32,
    pub kind: ClusterKind,
    pub centroid_m: [f64; 3],
    pub min_m: [f64; 3],
    pub max_m: [f64; 3],
    pub nearest_m: f64,
    pub pixels: u32,
    pub bbox_px: [u32; 4],
    pub disparity_range: [f32; 2],
    #[serde(skip_serializing_if = "Option::is_none")]
    pub unsafe_min_m: Option<[f64; 2]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub unsafe_max_m: Option<[f64; 2]>,
}

/// One entry of `warnings` in RESULT.json.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WarningReport {
    pub kind: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bbox_px: Option<[u32; 4]>,
    pub message: String,
}

/// RESULT.json.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameReport {
    pub calibration: CalibrationReport,
    /// The navigation map in GRID.json's form.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub map: Option<crate::map::OccupancyGrid>,
    /// The path to `--goal` in PATH.json's form.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub path: Option<crate::plan::Plan>,
    pub clusters: Vec<ClusterReport>,
    pub warnings: Vec<WarningReport>,
    pub floor_residual_fraction: f64,
    pub timing_ms: StageTiming,
}

/// How far the planning horizon reaches past the goal, metres: room for a path round an
/// obstacle at the goal's distance.
const HORIZON_BEYOND_GOAL_M: f64 = 1.5;
/// Milliseconds from `a` to `b`.
fn ms(a: Instant, b: Instant) -> f64 {
    (b - a).as_secs_f64() * 1e3
}

/// Keeps the robot on its route (`route`, odometry frame, for the goal `route_goal`) when
/// `plan` is not clearly better (see [`crate::plan::ROUTE_SWITCH_GAIN`]), then remembers
/// the route given. A frame at `pose` with the goal `goal` in its ground frame.
fn commit_route(
    planner: &mut crate::plan::Planner,
    map: &crate::map::OccupancyGrid,
    pose: crate::geometry::Pose2,
    goal: [f64; 2],
    route: &mut Vec<[f64; 2]>,
    route_goal: &mut Option<[f64; 2]>,
    plan: &mut crate::plan::Plan,
) {
    /// A goal moved by more than this is another goal, metres.
    const SAME_GOAL_M: f64 = 0.1;
    let goal_odom = pose.apply(goal);
    let same_goal =
        route_goal.is_some_and(|g| (g[0] - goal_odom[0]).hypot(g[1] - goal_odom[1]) < SAME_GOAL_M);
    if same_goal {
        for p in route.iter_mut() {
            *p = pose.inverse_apply(*p);
        }
        if let Some((kept, length)) = planner.committed_route(map, [0.0, 0.0], route, plan) {
            plan.waypoints_m = kept;
            plan.length_m = length;
        }
    }
    route.clear();
    *route_goal = None;
    if matches!(plan.status, PlanStatus::Found | PlanStatus::TowardGoal) {
        route.extend(plan.waypoints_m.iter().map(|p| pose.apply(*p)));
        *route_goal = Some(goal_odom);
    }
}

/// Added to the blind zone's radius when forgetting it, metres: the image's bottom rows
/// rarely match (the census window's border) and a cell straddles the edge.
pub const BLIND_ZONE_MARGIN_M: f64 = 0.1;

fn round_to(x: f64, digits: i32) -> f64 {
    let k = 10f64.powi(digits);
    (x * k).round() / k
}

fn round3(p: [f64; 3]) -> [f64; 3] {
    p.map(|x| round_to(x, 4))
}

impl FrameOutput<'_> {
    /// The frame's results in the CLI/JSON contract's shape (degrees at this edge), rounded
    /// as RESULT.json gives them (0.1 mm, 10⁻⁴ degree).
    pub fn report(&self) -> FrameReport {
        self.values().rounded()
    }

    /// The frame's results in the contract's shape at full precision (what the service
    /// sends over gRPC and Zenoh).
    pub fn values(&self) -> FrameReport {
        let c = &self.calibration;
        let calibration = CalibrationReport {
            pitch_deg: c.mount.map(|m| m.pitch_rad.to_degrees()),
            height_m: c.mount.map(|m| m.height_m),
            roll_deg: c.mount.map(|m| m.roll_rad.to_degrees()),
            accepted: c.accepted(),
            inliers: c.inliers,
            reason: c.rejected.as_ref().map(|r| r.to_string()),
            measured: if c.accepted() {
                None
            } else {
                c.measured.map(MountJson::from)
            },
            verdict: c.verdict,
            confirmed: c.confirmed,
            floor_pixels: c.support.map(|f| f.pixels),
            floor_rows_fraction: c.support.map(|f| f.rows_fraction),
            floor_spread: c.support.map(|f| f.spread),
            floor_noise_px: c.support.map(|f| f.noise_px),
            below_floor_fraction: c.support.map(|f| f.below_fraction),
        };
        let clusters = self
            .clusters
            .iter()
            .map(|k| ClusterReport {
                id: k.id,
                kind: k.kind,
                centroid_m: k.centroid_m,
                min_m: k.min_m,
                max_m: k.max_m,
                nearest_m: k.nearest_m,
                pixels: k.pixels,
                bbox_px: k.bbox_px,
                disparity_range: k.disparity_range,
                unsafe_min_m: k.unsafe_area_m.map(|(a, _)| a),
                unsafe_max_m: k.unsafe_area_m.map(|(_, b)| b),
            })
            .collect();
        let warnings = self
            .warnings
            .iter()
            .map(|w| WarningReport {
                kind: w.kind.as_str().into(),
                bbox_px: w.bbox_px,
                message: w.message.clone(),
            })
            .collect();
        FrameReport {
            calibration,
            map: self.map.cloned(),
            path: self.path.clone(),
            clusters,
            warnings,
            floor_residual_fraction: self.floor_residual_fraction,
            timing_ms: self.timing,
        }
    }
}

impl FrameReport {
    /// The report rounded as RESULT.json gives it.
    pub fn rounded(mut self) -> Self {
        self.calibration = self.calibration.rounded();
        for k in &mut self.clusters {
            k.centroid_m = round3(k.centroid_m);
            k.min_m = round3(k.min_m);
            k.max_m = round3(k.max_m);
            k.nearest_m = round_to(k.nearest_m, 4);
            k.disparity_range = k.disparity_range.map(|d| (d * 100.0).round() / 100.0);
            k.unsafe_min_m = k.unsafe_min_m.map(|p| p.map(|x| round_to(x, 4)));
            k.unsafe_max_m = k.unsafe_max_m.map(|p| p.map(|x| round_to(x, 4)));
        }
        self
    }
}

impl CalibrationReport {
    /// Rounded as RESULT.json gives it: 10⁻⁴ degree, 10 µm, shares to 0.1 % or 0.01 %.
    pub fn rounded(mut self) -> Self {
        self.pitch_deg = self.pitch_deg.map(|v| round_to(v, 4));
        self.height_m = self.height_m.map(|v| round_to(v, 5));
        self.roll_deg = self.roll_deg.map(|v| round_to(v, 4));
        self.floor_rows_fraction = self.floor_rows_fraction.map(|v| round_to(v, 3));
        self.floor_spread = self.floor_spread.map(|v| round_to(v, 3));
        self.floor_noise_px = self.floor_noise_px.map(|v| round_to(v, 3));
        self.below_floor_fraction = self.below_floor_fraction.map(|v| round_to(v, 4));
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A configuration written as TOML (as `serve --record` keeps it) reads back as the
    /// same configuration: the derived fields are left out, not rejected.
    #[test]
    fn a_written_configuration_reads_back() -> Result<(), Box<dyn std::error::Error>> {
        let mut config = PipelineConfig::default();
        config.robot.clearance_m = 0.2;
        config.max_disparity = Some(96);
        config.stereo.uniqueness_percent = 7;
        config.stereo.lr_max_diff_px = 1.5;
        let text = toml::to_string(&config)?;
        assert!(!text.contains("robot_radius_m"), "{text}");
        assert_eq!(PipelineConfig::from_toml(&text, "written")?, config);
        Ok(())
    }

    /// The OAK-D camera searching 64 disparities, without a mount.
    fn oakd_camera() -> CameraModel {
        CameraModel {
            max_disparity: Some(64),
            mount: None,
            ..crate::camera::oakd_test_camera()
        }
    }

    #[test]
    fn binning_out_of_range_is_an_error_naming_it() {
        for binning in [0, 5] {
            let config = PipelineConfig {
                binning,
                ..PipelineConfig::default()
            };
            let err = Pipeline::new(&oakd_camera(), &config).map(|_| ()).err();
            let text = err.map(|e| e.to_string()).unwrap_or_default();
            assert!(text.contains(&format!("binning = {binning}")), "{text}");
        }
        // A small camera: full resolution is the matcher's business, binning it is refused.
        let small = CameraModel {
            width: 48,
            height: 32,
            fx: 40.0,
            fy: 40.0,
            cx: 23.5,
            cy: 15.5,
            max_disparity: Some(16),
            ..oakd_camera()
        };
        let full = Pipeline::new(&small, &PipelineConfig::default()).map(|_| ());
        assert!(full.is_ok(), "{:?}", full.map_err(|e| e.to_string()));
        let binned = PipelineConfig {
            binning: 2,
            ..PipelineConfig::default()
        };
        let err = Pipeline::new(&small, &binned).map(|_| ()).err();
        let text = err.map(|e| e.to_string()).unwrap_or_default();
        assert!(text.contains("at least 64x32"), "{text}");
        // 4 × 4 keeps 160 × 120 pixels and 16 disparities.
        let config = PipelineConfig {
            binning: 4,
            ..PipelineConfig::default()
        };
        let p = Pipeline::new(&oakd_camera(), &config).map_err(|e| e.to_string());
        assert_eq!(p.map(|p| p.stereo().config().max_disparity), Ok(16));
    }

    #[test]
    fn a_binned_frame_answers_at_the_cameras_resolution() -> Result<(), Box<dyn std::error::Error>>
    {
        let config = PipelineConfig {
            binning: 2,
            ..PipelineConfig::default()
        };
        let cam = oakd_camera();
        let mut p = Pipeline::new(&cam, &config)?;
        assert_eq!(p.camera(), &cam);
        assert_eq!(p.stereo().config().max_disparity, 32);
        // A textured pair shifted by 10 pixels: 10 px of disparity at full resolution.
        let mut state = 0x2545_f491_4f6c_dd1d_u64;
        let noise: Vec<u8> = (0..480 * 650)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 56) as u8
            })
            .collect();
        let texture = |u: u32, v: u32| noise[(v * 650 + u) as usize];
        // Right pixel u − 10 sees what left pixel u does.
        let left: Vec<u8> = (0..480 * 640).map(|i| texture(i % 640, i / 640)).collect();
        let right: Vec<u8> = (0..480 * 640)
            .map(|i| texture(i % 640 + 10, i / 640))
            .collect();
        let (left, right) = (
            GrayImage::from_u8(640, 480, &left)?,
            GrayImage::from_u8(640, 480, &right)?,
        );
        let frame = p.process(&left, &right)?;
        assert_eq!(
            (frame.disparity.width(), frame.disparity.height()),
            (640, 480)
        );
        assert_eq!(frame.labels.len(), 640 * 480);
        let valid: Vec<f32> = frame
            .disparity
            .values()
            .iter()
            .copied()
            .filter(|&d| d >= 0.0)
            .collect();
        assert!(valid.len() > 100_000, "{} valid", valid.len());
        let near_ten = valid.iter().filter(|&&d| (d - 10.0).abs() < 1.0).count();
        assert!(
            near_ten as f64 > 0.9 * valid.len() as f64,
            "{near_ten} of {}",
            valid.len()
        );
        let swapped = |w: &[Warning]| w.iter().any(|w| w.kind == WarningKind::LeftRightSwapped);
        assert!(!swapped(frame.warnings), "{:?}", frame.warnings);
        // The other order: the sign test tells it.
        let frame = p.process(&right, &left)?;
        assert!(swapped(frame.warnings), "{:?}", frame.warnings);
        Ok(())
    }
}
