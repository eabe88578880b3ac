//! The built-in demo, run as a new user runs it: `stereonav demo` (which runs
//! `stereonav-tools demo`), then `stereonav process` on the pair the demo wrote.

use std::path::{Path, PathBuf};
use std::process::Command;
use stereonav_e2e::{TestResult, binary};

fn tmp(name: &str) -> Result<PathBuf, std::io::Error> {
    let dir = std::env::temp_dir().join(format!("stereonav-e2e-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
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
    let out = Command::new(binary("stereonav")?)
        .args(["demo", "--out-dir"])
        .arg(&dir)
        .output()?;
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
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
    // Three columns: camera panels and the map with the diffusion field and path.
    assert_eq!((img.width(), img.height()), (1920, 960));
    let result: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("result.json"))?)?;
    let clusters = result["clusters"].as_array().ok_or("clusters")?;
    assert!(
        clusters.iter().any(|c| c["kind"] == "negative"),
        "the stair is found"
    );
    assert!(clusters.iter().filter(|c| c["kind"] == "positive").count() >= 3);
    // The demo's own pair goes through `process` to the same clusters.
    let out = Command::new(binary("stereonav")?)
        .arg("process")
        .args(pair_args(&dir, "left.png", "right.png"))
        .arg("--labels")
        .arg(dir.join("labels.png"))
        .args(["--goal", "3.2,-1.0", "--json"])
        .output()?;
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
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
