//! The fuzz targets: one per input stereonav takes from outside, each with valid seeds and
//! a dictionary of the tokens its format is made of. A target returns whether it accepted
//! the input; any panic is a finding.

use std::path::Path;
use std::time::Duration;
use stereonav_pipeline::camera::{CameraJson, CameraModel, Mount};
use stereonav_pipeline::geometry::Pose2;
use stereonav_pipeline::image::{GrayImage, PngPixels, decode_png, encode_png};
use stereonav_pipeline::map::{FREE, OCCUPIED, OccupancyGrid, UNKNOWN};
use stereonav_pipeline::plan::{Planner, PlannerConfig};
use stereonav_pipeline::{Pipeline, PipelineConfig};
use stereonav_proto::{EncodedPair, FrameRequest};
use stereonav_server::sessions::{Engine, EngineConfig, FrameError};

/// Runs one input: whether the target accepted it.
pub type Run = Box<dyn FnMut(&[u8]) -> bool>;

/// A fuzz target.
#[derive(Debug)]
pub struct Target {
    pub name: &'static str,
    /// What it covers, for the report.
    pub what: &'static str,
    pub seeds: fn() -> Vec<Vec<u8>>,
    pub dictionary: &'static [&'static [u8]],
    pub make: fn() -> Run,
}

/// Every target, in the order the harness runs them.
pub fn all() -> Vec<Target> {
    vec![
        Target {
            name: "stereo_frame",
            what: "StereoFrame bytes → validation → a service engine's pipeline on small images",
            seeds: frame_seeds,
            dictionary: PROTOBUF,
            make: frame_target,
        },
        Target {
            name: "png",
            what: "PNG bytes → grey image",
            seeds: png_seeds,
            dictionary: PNG,
            make: || Box::new(|b| decode_png(b, "fuzz").is_ok()),
        },
        Target {
            name: "camera_json",
            what: "camera.json → a checked camera model",
            seeds: camera_seeds,
            dictionary: JSON,
            make: || {
                Box::new(|b| text(b).is_some_and(|t| CameraModel::from_json(t, "fuzz").is_ok()))
            },
        },
        Target {
            name: "config_toml",
            what: "CONFIG.toml → a pipeline built for a small camera",
            seeds: config_seeds,
            dictionary: TOML,
            make: || Box::new(config_target),
        },
        Target {
            name: "scene_toml",
            what: "scene TOML → a checked scene and its camera",
            seeds: scene_seeds,
            dictionary: TOML,
            make: || {
                Box::new(|b| {
                    text(b)
                        .and_then(|t| stereonav_sim::Scene::from_toml(t, "fuzz").ok())
                        .is_some_and(|s| s.camera_model().is_ok())
                })
            },
        },
        Target {
            name: "grid_json",
            what: "GRID.json → a grid, planned on when small",
            seeds: grid_seeds,
            dictionary: JSON,
            make: grid_target,
        },
        Target {
            name: "cdr_odometry",
            what: "CDR nav_msgs/Odometry → planar pose and velocity",
            seeds: odometry_seeds,
            dictionary: CDR,
            make: || Box::new(|b| stereonav_agent::cdr::decode_odometry(b).is_ok()),
        },
        Target {
            name: "state_snapshot",
            what: "RobotStateSnapshot bytes (a fleet's handover) → a robot state → taken up by an engine, which runs a frame on it",
            seeds: snapshot_seeds,
            dictionary: JSON,
            make: snapshot_target,
        },
        Target {
            name: "tokens_toml",
            what: "TOKENS.toml → the access rule",
            seeds: tokens_seeds,
            dictionary: TOML,
            make: || {
                Box::new(|b| {
                    text(b).is_some_and(|t| {
                        stereonav_server::auth::Auth::from_tokens_text(t, Path::new("TOKENS.toml"))
                            .is_ok()
                    })
                })
            },
        },
    ]
}

fn text(bytes: &[u8]) -> Option<&str> {
    std::str::from_utf8(bytes).ok()
}

const TOML: &[&[u8]] = &[
    b"=",
    b"[",
    b"]",
    b"[[",
    b"]]",
    b"\"",
    b"'''",
    b"\n",
    b".",
    b",",
    b"{",
    b"}",
    b"true",
    b"false",
    b"nan",
    b"inf",
    b"-inf",
    b"1e308",
    b"-1",
    b"0",
    b"4294967296",
    b"0.0",
    b"#",
    b"[robot]",
    b"[stereo]",
    b"[ground]",
    b"[map]",
    b"[local_map]",
    b"[planner]",
    b"[[token]]",
    b"role = \"robot\"",
    b"robot_id",
    b"sha256",
    b"[[boxes]]",
    b"[camera]",
];
const JSON: &[&[u8]] = &[
    b"{",
    b"}",
    b"[",
    b"]",
    b":",
    b",",
    b"\"",
    b"null",
    b"-1",
    b"1e400",
    b"0.0",
    b"-0",
    b"\"mount\"",
    b"\"width\"",
    b"\"data\"",
    b"4294967295",
    b"1e-320",
    b"true",
];
const PROTOBUF: &[&[u8]] = &[
    b"\x80",
    b"\xff\xff\xff\xff\x0f",
    b"\x00",
    b"\x0a",
    b"\x12",
    b"\x22",
    b"\x2a",
    b"\x32",
    b"\xff\xff\xff\xff\xff\xff\xff\xff\xff\x01",
    b"\x00\x00\xc0\x7f",
    b"\x00\x00\x80\x7f",
];
const PNG: &[&[u8]] = &[
    b"IHDR",
    b"IDAT",
    b"IEND",
    b"PLTE",
    b"tRNS",
    b"\x00\x00\xff\xff",
    b"\x08",
    b"\x10",
    b"\x00\x00\x00\x00",
];
const CDR: &[&[u8]] = &[
    b"\x00\x01\x00\x00",
    b"\x01\x00\x00\x00",
    b"\xff\xff\xff\xff",
    b"\x00\x00\x00\x00",
    b"\x00\x00\x00\x00\x00\x00\xf8\x7f",
];

/// The small camera of the frame and config targets: 48 × 32 pixels, the Nomad Scout's
/// mount.
fn small_camera() -> CameraModel {
    CameraModel {
        width: 48,
        height: 32,
        fx: 40.0,
        fy: 40.0,
        cx: 23.5,
        cy: 15.5,
        baseline_m: 0.075,
        doffs_px: 0.0,
        max_disparity: Some(16),
        mount: Some(Mount::from_degrees(20.0, 0.45, 0.0)),
    }
}

/// A pair of random texture at a constant 4 px disparity.
fn textured_pair(camera: &CameraModel) -> (GrayImage, GrayImage) {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut rng = crate::mutate::Rng::new(0x2545_f491);
    let left: Vec<u8> = (0..w * h).map(|_| rng.next_u64() as u8).collect();
    let right: Vec<u8> = (0..w * h)
        .map(|i| left[(i / w) * w + ((i % w) + 4).min(w - 1)])
        .collect();
    let image = |px: &[u8]| {
        GrayImage::from_u8(camera.width, camera.height, px)
            .unwrap_or_else(|e| panic!("the seed images fit their size: {e}"))
    };
    (image(&left), image(&right))
}

fn png_of(img: &GrayImage) -> Vec<u8> {
    encode_png(img.width(), img.height(), PngPixels::Gray8(&img.to_u8()))
        .unwrap_or_else(|e| panic!("a seed image encodes: {e}"))
}

fn frame_seeds() -> Vec<Vec<u8>> {
    let camera = small_camera();
    let (left, right) = textured_pair(&camera);
    let frame = |robot: &str, images: EncodedPair, odom: Option<Pose2>| FrameRequest {
        robot_id: robot.into(),
        sequence: 7,
        capture_time_ns: 1_000_000,
        images,
        camera: Some(camera.clone()),
        goal: Some([2.0, 0.5]),
        odom,
        forget_blind_zone: odom.is_some(),
    };
    let pose = Pose2 {
        x: 0.5,
        y: -0.2,
        theta: 0.3,
    };
    vec![
        stereonav_proto::encode_frame(frame("scout-1", EncodedPair::mono8(&left, &right), None)),
        stereonav_proto::encode_frame(frame(
            "scout-2",
            EncodedPair::mono8(&left, &right),
            Some(pose),
        )),
        stereonav_proto::encode_frame(frame(
            "scout-3",
            EncodedPair::png(png_of(&left), png_of(&right)),
            Some(pose),
        )),
    ]
}

/// A service engine with one worker; a frame the service answers is accepted, and a panic
/// it caught (`FrameError::Panicked`) is a finding.
fn frame_target() -> Run {
    let engine = small_engine();
    Box::new(move |bytes| {
        let Ok(frame) = stereonav_proto::decode_frame(bytes) else {
            return false;
        };
        match engine.submit(frame).blocking_recv() {
            Ok(Ok(_)) => true,
            Ok(Err(FrameError::Panicked { message })) => {
                panic!("the service caught a panic in its pipeline: {message}")
            }
            _ => false,
        }
    })
}

fn png_seeds() -> Vec<Vec<u8>> {
    let camera = small_camera();
    let (left, _) = textured_pair(&camera);
    let wide: Vec<u16> = (0..64u16).map(|i| i * 1000).collect();
    let rgb: Vec<u8> = (0..4 * 4 * 3).map(|i| (i * 7) as u8).collect();
    vec![
        png_of(&left),
        encode_png(8, 8, PngPixels::Gray16(&wide)).unwrap_or_default(),
        encode_png(4, 4, PngPixels::Rgb8(&rgb)).unwrap_or_default(),
    ]
}

fn camera_seeds() -> Vec<Vec<u8>> {
    let with_mount = small_camera();
    let without = CameraModel {
        mount: None,
        max_disparity: None,
        doffs_px: 3.5,
        ..small_camera()
    };
    [with_mount, without]
        .iter()
        .map(|c| serde_json::to_vec_pretty(&CameraJson::from(c)).unwrap_or_default())
        .collect()
}

const CONFIG_SEED: &str = r#"max_disparity = 16

[robot]
diameter_m = 0.41
height_m = 0.6
clearance_m = 0.12
min_clearance_m = 0.05

[local_map]
enabled = true
size_m = 6.0
free_gain = 2

[planner]
iteration_factor = 3.0
window_slack = 1.3
"#;

fn config_seeds() -> Vec<Vec<u8>> {
    vec![
        CONFIG_SEED.as_bytes().to_vec(),
        b"[local_map]\nenabled = false\n".to_vec(),
        Vec::new(),
    ]
}

fn config_target(bytes: &[u8]) -> bool {
    let Some(t) = text(bytes) else { return false };
    let Ok(config) = PipelineConfig::from_toml(t, "fuzz") else {
        return false;
    };
    Pipeline::new(&small_camera(), &config).is_ok()
}

fn scene_seeds() -> Vec<Vec<u8>> {
    [
        include_str!("../../scenes/box-corners.toml"),
        include_str!("../../scenes/clutter.toml"),
        include_str!("../../scenes/doorway.toml"),
        include_str!("../../scenes/open-floor.toml"),
        include_str!("../../scenes/phantom-pocket.toml"),
        include_str!("../../scenes/stair-side.toml"),
        include_str!("../../scenes/wall-facing.toml"),
    ]
    .iter()
    .map(|s| s.as_bytes().to_vec())
    .collect()
}

/// Grids at most this many cells are planned on (a larger one is only parsed: a
/// 4096 × 4096 plan per input would leave no time for anything else).
const MAX_PLANNED_CELLS: u64 = 64 * 64;

fn grid_seeds() -> Vec<Vec<u8>> {
    let mut seeds = Vec::new();
    for (w, h, wall) in [(20u32, 16u32, true), (8, 8, false)] {
        let Ok(mut g) = OccupancyGrid::filled(0.05, [-0.5, -0.4], w, h, FREE) else {
            continue;
        };
        if wall {
            for r in 2..h - 2 {
                g.set(w / 2, r, OCCUPIED);
            }
            g.set(1, 1, UNKNOWN);
        }
        seeds.push(serde_json::to_vec(&g).unwrap_or_default());
    }
    seeds
}

fn grid_target() -> Run {
    let mut planner = Planner::new(PlannerConfig {
        tight_radius_m: Some(0.1),
        ..PlannerConfig::default()
    })
    .unwrap_or_else(|e| panic!("the default planner config is valid: {e}"));
    Box::new(move |bytes| {
        let Some(grid) = text(bytes).and_then(|t| OccupancyGrid::from_json(t).ok()) else {
            return false;
        };
        if u64::from(grid.width) * u64::from(grid.height) > MAX_PLANNED_CELLS {
            return true;
        }
        let (w, h) = (
            f64::from(grid.width) * grid.resolution_m,
            f64::from(grid.height) * grid.resolution_m,
        );
        let start = [grid.origin_m[0] + 0.1 * w, grid.origin_m[1] + 0.5 * h];
        let goal = [grid.origin_m[0] + 0.9 * w, grid.origin_m[1] + 0.5 * h];
        planner.plan(&grid, start, goal).is_ok()
    })
}

/// A service engine for the targets: one worker, images up to 64×64.
fn small_engine() -> Engine {
    Engine::start(EngineConfig {
        workers: 1,
        max_sessions: 8,
        session_idle: Duration::ZERO,
        max_image_pixels: 64 * 64,
        pipeline: PipelineConfig::default(),
        state_dir: None,
        replica_id: String::new(),
        publish_state: None,
        recorder: None,
        live: None,
        console: None,
    })
    .0
}

/// Snapshots of a robot after a frame with odometry (memory and calibration filled in).
fn snapshot_seeds() -> Vec<Vec<u8>> {
    let engine = small_engine();
    let mut seeds = Vec::new();
    for bytes in frame_seeds() {
        let Ok(frame) = stereonav_proto::decode_frame(&bytes) else {
            continue;
        };
        let robot = frame.robot_id.clone();
        if !matches!(engine.submit(frame).blocking_recv(), Ok(Ok(_))) {
            continue;
        }
        if let Some((_, snapshot)) = engine
            .state_of(&robot)
            .and_then(|s| stereonav_server::fleet::encode_state(&s, "seed"))
        {
            seeds.push(snapshot);
        }
    }
    engine.shutdown();
    seeds
}

/// A snapshot that decodes as a robot's state is taken up by a fresh engine, and a frame
/// of that robot (with odometry) runs on it; a panic in either is a finding.
fn snapshot_target() -> Run {
    let frame = frame_seeds().into_iter().find_map(|b| {
        stereonav_proto::decode_frame(&b)
            .ok()
            .filter(|f| f.odom.is_some())
    });
    Box::new(move |bytes| {
        let Some(state) = stereonav_server::fleet::decode_any_state(bytes) else {
            return false;
        };
        let robot = state.robot_id.clone();
        let engine = small_engine();
        let taken = engine.adopt(state);
        if let (true, Some(mut frame)) = (taken, frame.clone()) {
            frame.robot_id = robot;
            let answer = engine.submit(frame).blocking_recv();
            assert!(
                !matches!(answer, Ok(Err(FrameError::Panicked { .. }))),
                "the engine panicked on a frame after taking up a snapshot"
            );
        }
        engine.shutdown();
        taken
    })
}

fn odometry_seeds() -> Vec<Vec<u8>> {
    use stereonav_agent::cdr::encode_odometry;
    vec![
        encode_odometry(12.5, 1.0, -2.0, 0.7, 0.3, -0.1),
        encode_odometry(0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    ]
}

const TOKENS_SEED: &str = r#"[[token]]
name = "scout-1"
sha256 = "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08"
role = "robot"
robot_id = "scout-1"

[[token]]
name = "ops"
sha256 = "60303ae22b998861bce3b28f33eec1be758a213c86c93c076dbe9f558c11c752"
role = "operator"

[[token]]
name = "root"
sha256 = "fd61a03af4f77d870fc21e05e7e80678095c92d808cfb3b5c279ee04c74aca13"
role = "admin"
"#;

fn tokens_seeds() -> Vec<Vec<u8>> {
    vec![TOKENS_SEED.as_bytes().to_vec()]
}
