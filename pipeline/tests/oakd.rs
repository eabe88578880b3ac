//! The real OAK-D indoor pairs (`../shared/data/oakd-indoor`, no ground truth, no mount in
//! camera.json): the floor is found and suppressed, and the toys stand out as clusters.
//! The image regions below were read off the pictures (`stereonav process --picture`).

use std::path::PathBuf;
use stereonav_pipeline::camera::CameraModel;
use stereonav_pipeline::image::decode_png;
use stereonav_pipeline::segment::label;
use stereonav_pipeline::{Pipeline, PipelineConfig};

type TestResult = Result<(), Box<dyn std::error::Error>>;

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/oakd-indoor")
}

/// Share of valid pixels in the box [u0, u1) × [v0, v1) whose label passes `pred`.
fn share(
    labels: &[u16],
    (u0, u1, v0, v1): (usize, usize, usize, usize),
    pred: impl Fn(u16) -> bool,
) -> f64 {
    let (mut n, mut hit) = (0usize, 0usize);
    for v in v0..v1 {
        for u in u0..u1 {
            let l = labels[v * 640 + u];
            if l != label::NO_DISPARITY {
                n += 1;
                hit += usize::from(pred(l));
            }
        }
    }
    hit as f64 / n.max(1) as f64
}

#[test]
fn cycles_floor_suppressed_and_toys_clustered() -> TestResult {
    let d = dir();
    let cam = CameraModel::from_json(
        &std::fs::read_to_string(d.join("camera.json"))?,
        "camera.json",
    )?;
    let left = decode_png(
        &std::fs::read(d.join("cycles_left.png"))?,
        "cycles_left.png",
    )?;
    let right = decode_png(
        &std::fs::read(d.join("cycles_right.png"))?,
        "cycles_right.png",
    )?;
    let mut p = Pipeline::new(&cam, &PipelineConfig::default())?;
    let frame = p.process(&left, &right)?;
    let c = &frame.calibration;
    assert!(c.accepted(), "{:?}", c.rejected);
    let m = c.mount.ok_or("mount")?;
    // A hand-held camera about a metre up, looking down into the hall.
    assert!((0.6..1.5).contains(&m.height_m), "height {}", m.height_m);
    assert!(
        (10.0..40.0).contains(&m.pitch_rad.to_degrees()),
        "pitch {}",
        m.pitch_rad.to_degrees()
    );
    let dense = c.support.ok_or("dense floor fit")?;
    assert!(dense.pixels > 5000, "{dense:?}");
    // Parquet in front of the camera: floor.
    let floor = share(frame.labels, (250, 450, 400, 470), |l| l == label::FLOOR);
    assert!(floor > 0.95, "floor patch {floor}");
    // The toy car: a cluster.
    let car = share(frame.labels, (40, 150, 260, 370), |l| {
        l >= label::CLUSTER_BASE
    });
    assert!(car > 0.7, "car {car}");
    Ok(())
}

#[test]
fn every_pair_processes_with_a_plausible_result() -> TestResult {
    let d = dir();
    let cam = CameraModel::from_json(
        &std::fs::read_to_string(d.join("camera.json"))?,
        "camera.json",
    )?;
    let mut p = Pipeline::new(&cam, &PipelineConfig::default())?;
    for name in ["corridor", "cycles", "desk"] {
        let left = decode_png(&std::fs::read(d.join(format!("{name}_left.png")))?, name)?;
        let right = decode_png(&std::fs::read(d.join(format!("{name}_right.png")))?, name)?;
        let frame = p.process(&left, &right)?;
        let valid = frame.disparity.valid_fraction();
        // The corridor is mostly blank walls: a quarter of its pixels match.
        assert!(valid > 0.2, "{name}: valid disparity {valid}");
        let report = frame.report();
        for k in &report.clusters {
            assert!(k.centroid_m.iter().all(|v| v.is_finite()), "{name}: {k:?}");
            assert!(
                k.nearest_m.is_finite() && k.nearest_m >= 0.0,
                "{name}: {k:?}"
            );
        }
    }
    Ok(())
}
