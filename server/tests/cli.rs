//! The `stereonav` command line: the contract's commands, JSON shape and exit codes, and
//! the demo as a new user runs it (`stereonav demo` runs `stereonav-tools demo`: it needs
//! the workspace built, as `cargo test --workspace` does).

use std::path::{Path, PathBuf};
use std::process::Command;

type TestResult = Result<(), Box<dyn std::error::Error>>;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_stereonav"))
}

fn shared(sub: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data")
        .join(sub)
}

fn tmp(name: &str) -> Result<PathBuf, std::io::Error> {
    let dir = std::env::temp_dir().join(format!("stereonav-cli-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}

/// Asserts that a command exited 0, showing its stderr if not.
fn succeeded(out: &std::process::Output) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn pair_args(dir: &Path, left: &str, right: &str) -> Vec<String> {
    vec![
        "--camera".into(),
        dir.join("camera.json").display().to_string(),
        "--left".into(),
        dir.join(left).display().to_string(),
        "--right".into(),
        dir.join(right).display().to_string(),
    ]
}

#[test]
fn demo_writes_picture_and_finds_the_rooms_obstacles() -> TestResult {
    let dir = tmp("demo")?;
    let out = bin().args(["demo", "--out-dir"]).arg(&dir).output()?;
    succeeded(&out);
    let text = String::from_utf8(out.stdout)?;
    // The room's camera is pitched 20° down: the re-calibration finds it within 0.1°.
    let pitch: f64 = text
        .split("calibration: pitch ")
        .nth(1)
        .and_then(|t| t.split_whitespace().next())
        .ok_or("no calibration line")?
        .parse()?;
    assert!((pitch - 20.0).abs() < 0.1, "{text}");
    assert!(text.contains("accepted (strong verdict"), "{text}");
    // The closed loop ran over the service, safely, and left its picture and log. (Reaching
    // goals is tested in tests/closed_loop.rs; the demo's room can, rarely, end in a timeout.)
    let traj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("traj.json"))?)?;
    let status = traj["outcome"]["status"].as_str().ok_or("no outcome")?;
    assert!(
        text.contains(&format!("outcome: {{\"status\":\"{status}\"")),
        "{text}"
    );
    assert_ne!(status, "collided", "{}", traj["outcome"]);
    let poses = traj["poses"].as_array().ok_or("poses")?;
    assert!(poses.len() > 20, "{} poses", poses.len());
    assert!(traj["results"].as_array().is_some_and(|r| r.len() > 10));
    assert!(traj["paths"].as_array().is_some_and(|p| p.len() > 5));
    if status == "reached" {
        let last = poses.last().ok_or("no poses")?;
        let (x, y) = (
            last[1].as_f64().unwrap_or(0.0),
            last[2].as_f64().unwrap_or(0.0),
        );
        assert!((x - 4.2).hypot(y - 0.3) < 0.3, "ended at ({x}, {y})");
    }
    let run = std::fs::read(dir.join("run.png"))?;
    let run = stereonav_pipeline::image::decode_png(&run, "run.png")?;
    assert!(run.width() > 400 && run.height() > 300);
    let png = std::fs::read(dir.join("demo.png"))?;
    let img = stereonav_pipeline::image::decode_png(&png, "demo.png")?;
    // Two rows of 640×480 panels, each under a 20 px title strip and over a 36 px key strip;
    // two columns of camera panels, then the map column (the map and its key).
    assert_eq!(img.height(), 2 * (20 + 480 + 36));
    assert!(
        img.width() > 2 * 640 + 140 && img.width() <= 3 * 640,
        "{}",
        img.width()
    );
    let result: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("result.json"))?)?;
    let clusters = result["clusters"].as_array().ok_or("clusters")?;
    assert!(
        clusters.iter().any(|c| c["kind"] == "negative"),
        "the stair is found"
    );
    assert!(clusters.iter().filter(|c| c["kind"] == "positive").count() >= 3);
    // The demo's own pair goes through `process` to the same clusters.
    let out = bin()
        .arg("process")
        .args(pair_args(&dir, "left.png", "right.png"))
        .arg("--labels")
        .arg(dir.join("labels.png"))
        .args(["--goal", "3.2,-1.0", "--json"])
        .output()?;
    succeeded(&out);
    let again: serde_json::Value = serde_json::from_slice(&out.stdout)?;
    assert_eq!(
        again["clusters"].as_array().map(Vec::len),
        Some(clusters.len())
    );
    for key in [
        "calibration",
        "clusters",
        "warnings",
        "floor_residual_fraction",
        "timing_ms",
    ] {
        assert!(!again[key].is_null(), "{key} missing");
    }
    for key in ["pitch_deg", "height_m", "roll_deg", "accepted", "inliers"] {
        assert!(
            !again["calibration"][key].is_null(),
            "calibration.{key} missing"
        );
    }
    let labels =
        stereonav_pipeline::image::decode_png(&std::fs::read(dir.join("labels.png"))?, "labels")?;
    assert!(
        labels.pixels().iter().any(|&l| l >= 3),
        "cluster labels present"
    );
    assert!(labels.pixels().contains(&1), "floor labels present");
    Ok(())
}

#[test]
fn disparity_writes_kitti_png_on_the_motorcycle_pair() -> TestResult {
    let dir = tmp("disp")?;
    let out_png = dir.join("disp.png");
    let out = bin()
        .arg("disparity")
        .args(pair_args(
            &shared("middlebury-motorcycle"),
            "left.png",
            "right.png",
        ))
        .arg("--out")
        .arg(&out_png)
        .args(["--repeat", "2"])
        .output()?;
    succeeded(&out);
    let img = stereonav_pipeline::image::decode_png(&std::fs::read(&out_png)?, "disp")?;
    assert_eq!((img.width(), img.height()), (741, 500));
    let valid = img.pixels().iter().filter(|&&p| p > 0).count();
    assert!(valid > 741 * 500 / 2, "valid {valid}");
    assert!(
        img.pixels().iter().all(|&p| p <= 64 * 256),
        "within the 64-disparity range"
    );
    Ok(())
}

#[test]
fn images_that_do_not_fit_the_camera_or_each_other_exit_2() -> TestResult {
    let moto = shared("middlebury-motorcycle");
    let oak = shared("oakd-indoor");
    // Images that do not match the camera.
    let out = bin()
        .arg("process")
        .args(["--camera", &moto.join("camera.json").display().to_string()])
        .args(["--left", &oak.join("desk_left.png").display().to_string()])
        .args(["--right", &oak.join("desk_right.png").display().to_string()])
        .output()?;
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8(out.stderr)?;
    assert!(
        err.contains("desk_left.png") && err.contains("640x480") && err.contains("741x500"),
        "{err}"
    );
    // Left and right of different sizes.
    let out = bin()
        .arg("process")
        .args(["--camera", &oak.join("camera.json").display().to_string()])
        .args(["--left", &oak.join("desk_left.png").display().to_string()])
        .args(["--right", &moto.join("right.png").display().to_string()])
        .output()?;
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8(out.stderr)?.contains("one size"));
    Ok(())
}

#[test]
fn missing_files_non_png_and_absurd_cameras_exit_2_naming_the_file() -> TestResult {
    // A missing file and a file that is no PNG.
    let dir = tmp("bad")?;
    std::fs::write(
        dir.join("camera.json"),
        r#"{"width":64,"height":48,"fx":50,"fy":50,"cx":32,"cy":24,"baseline_m":0.1}"#,
    )?;
    std::fs::write(dir.join("left.png"), b"not a png")?;
    let out = bin()
        .arg("process")
        .args(pair_args(&dir, "left.png", "nope.png"))
        .output()?;
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8(out.stderr)?.contains("left.png"));
    // An absurd camera value.
    std::fs::write(
        dir.join("camera.json"),
        r#"{"width":64,"height":48,"fx":-5,"fy":50,"cx":32,"cy":24,"baseline_m":0.1}"#,
    )?;
    let out = bin()
        .arg("process")
        .args(pair_args(&dir, "left.png", "left.png"))
        .output()?;
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8(out.stderr)?.contains("fx"));
    Ok(())
}

#[test]
fn impossible_geometry_and_derived_config_fields_exit_2() -> TestResult {
    let oak = shared("oakd-indoor");
    let dir = tmp("geometry")?;
    // Impossible geometry: with doffs -100 no disparity of the 64 searched has a depth.
    let camera: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(oak.join("camera.json"))?)?;
    let with =
        |key: &str, value: serde_json::Value| -> Result<PathBuf, Box<dyn std::error::Error>> {
            let mut c = camera.clone();
            c[key] = value;
            let path = dir.join(format!("camera-{key}.json"));
            std::fs::write(&path, serde_json::to_string(&c)?)?;
            Ok(path)
        };
    let oak_pair = |camera: &Path| {
        let mut c = bin();
        c.arg("process")
            .args(["--camera", &camera.display().to_string()])
            .args(["--left", &oak.join("desk_left.png").display().to_string()])
            .args(["--right", &oak.join("desk_right.png").display().to_string()]);
        c
    };
    let out = oak_pair(&with("doffs_px", serde_json::json!(-100.0))?).output()?;
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8(out.stderr)?;
    assert!(
        err.contains("doffs_px") && err.contains("positive depth"),
        "{err}"
    );
    // A disparity range beyond min(512, width/2) is refused, not clamped.
    let out = oak_pair(&with("max_disparity", serde_json::json!(400))?).output()?;
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8(out.stderr)?.contains("max_disparity"));
    // A config field the pipeline derives from [robot] is refused, not overwritten.
    std::fs::write(dir.join("derived.toml"), "[floor]\nrobot_height_m = 0.3\n")?;
    let out = oak_pair(&oak.join("camera.json"))
        .args(["--config", &dir.join("derived.toml").display().to_string()])
        .output()?;
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8(out.stderr)?;
    assert!(
        err.contains("robot_height_m") && err.contains("[robot]"),
        "{err}"
    );
    Ok(())
}

#[test]
fn bench_prints_per_stage_statistics() -> TestResult {
    let out = bin()
        .arg("bench")
        .args(pair_args(
            &shared("oakd-indoor"),
            "corridor_left.png",
            "corridor_right.png",
        ))
        .args(["-n", "2"])
        .output()?;
    succeeded(&out);
    let text = String::from_utf8(out.stdout)?;
    for stage in ["stereo", "census", "ground", "floor", "segment", "total"] {
        assert!(text.contains(stage), "{stage} missing in {text}");
    }
    // The default scheme, named as in the config.
    assert!(text.contains("SGM paths three"), "{text}");
    Ok(())
}

#[test]
fn plan_answers_path_json_and_process_plans_to_the_goal() -> TestResult {
    let dir = tmp("plan")?;
    // A 2 m × 2 m room at 5 cm with a wall across the middle that leaves a gap at the top.
    let (w, h) = (40usize, 40usize);
    let mut data = vec![0i64; w * h];
    for r in 0..30 {
        data[r * w + 20] = 100;
    }
    let grid = serde_json::json!({"resolution_m": 0.05, "origin_m": [0.0, 0.0], "width": w, "height": h, "data": data});
    std::fs::write(dir.join("grid.json"), grid.to_string())?;
    let out = bin()
        .args(["plan", "--grid"])
        .arg(dir.join("grid.json"))
        .args([
            "--start",
            "0.3,0.3",
            "--goal",
            "1.7,0.3",
            "--robot-radius",
            "0.1",
        ])
        .output()?;
    succeeded(&out);
    let plan: serde_json::Value = serde_json::from_slice(&out.stdout)?;
    assert_eq!(plan["status"], "found");
    let pts = plan["waypoints_m"].as_array().ok_or("waypoints")?;
    // Around the wall's end at y = 1.5 m: some waypoint is above it.
    assert!(
        pts.iter().any(|p| p[1].as_f64().unwrap_or(0.0) > 1.5),
        "{pts:?}"
    );
    assert!(plan["length_m"].as_f64().unwrap_or(0.0) > 2.8);
    for key in ["lee_length_cells", "iterations", "timing_ms"] {
        assert!(!plan[key].is_null(), "{key}");
    }
    // Blocked and outside answers, and a malformed grid is exit 2.
    let out = bin()
        .args(["plan", "--grid"])
        .arg(dir.join("grid.json"))
        .args(["--start", "0.3,0.3", "--goal", "9,9"])
        .output()?;
    assert!(String::from_utf8(out.stdout)?.contains("goal_outside"));
    std::fs::write(
        dir.join("bad.json"),
        r#"{"resolution_m":0.05,"origin_m":[0,0],"width":3,"height":3,"data":[0]}"#,
    )?;
    let out = bin()
        .args(["plan", "--grid"])
        .arg(dir.join("bad.json"))
        .args(["--start", "0,0", "--goal", "0.1,0.1"])
        .output()?;
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8(out.stderr)?.contains("bad.json"));
    Ok(())
}

#[test]
fn process_prints_a_summary_or_json_and_plan_reads_its_map() -> TestResult {
    let oak = shared("oakd-indoor");
    let dir = tmp("summary")?;
    let result_path = dir.join("result.json");
    let out = bin()
        .arg("process")
        .args(pair_args(&oak, "cycles_left.png", "cycles_right.png"))
        // A goal behind and to the left: negative numbers are taken as they are.
        .args(["--goal", "-1,0.5", "--out"])
        .arg(&result_path)
        .output()?;
    succeeded(&out);
    let text = String::from_utf8(out.stdout)?;
    assert!(text.starts_with("calibration: pitch "), "{text}");
    assert!(text.contains("clusters: "), "{text}");
    assert!(text.contains("path: "), "{text}");
    assert!(
        text.lines().count() < 30,
        "a summary, not RESULT.json: {text}"
    );
    let result: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&result_path)?)?;
    assert!(result["map"]["width"].as_u64().is_some_and(|w| w > 10));
    // --json: RESULT.json on one line, the same clusters.
    let out = bin()
        .arg("process")
        .args(pair_args(&oak, "cycles_left.png", "cycles_right.png"))
        .arg("--json")
        .output()?;
    let text = String::from_utf8(out.stdout)?;
    assert_eq!(text.trim_end().lines().count(), 1);
    let again: serde_json::Value = serde_json::from_str(&text)?;
    assert_eq!(again["clusters"], result["clusters"]);
    // RESULT.json's rounding at the edge: no float noise in the numbers.
    let pitch = again["calibration"]["pitch_deg"].to_string();
    assert!(pitch.len() <= 9, "{pitch}");
    // `plan` reads the map of the RESULT.json.
    let out = bin()
        .args(["plan", "--grid"])
        .arg(&result_path)
        .args(["--start", "0,0", "--goal", "1.5,0"])
        .output()?;
    succeeded(&out);
    let plan: serde_json::Value = serde_json::from_slice(&out.stdout)?;
    assert!(plan["status"].is_string(), "{plan}");
    Ok(())
}

/// Foxglove's WebSocket protocol has no authentication: beyond loopback the service refuses
/// to start unless told to, tokens or not.
#[test]
fn a_foxglove_view_beyond_loopback_is_refused() -> TestResult {
    let out = bin()
        .args(["serve", "--no-zenoh", "--foxglove", "0.0.0.0:8765"])
        .output()?;
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("Foxglove view has no authentication") && err.contains("0.0.0.0:8765"),
        "{err}"
    );
    Ok(())
}
