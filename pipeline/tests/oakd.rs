//! The real OAK-D indoor pairs (`../shared/data/oakd-indoor`, no ground truth, no mount in
//! camera.json), checked against hand annotations kept in
//! `tests/data/oakd-indoor-annotations.json` (rectangles of bare floor and of each object,
//! read off the left images): a calibration either agrees with a dense plane fit over the
//! annotated floor or says it is weak; objects standing apart are apart; no drops on a flat
//! floor; swapped pairs are told. Each check runs at full resolution and with the images
//! binned 2 × 2 (`binning = 2`), whose answers must hold against the same annotations.

use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::PathBuf;
use stereonav_pipeline::camera::{CameraModel, Mount};
use stereonav_pipeline::ground::{Verdict, fit_floor_in_box};
use stereonav_pipeline::image::{GrayImage, decode_png};
use stereonav_pipeline::segment::{ClusterKind, label};
use stereonav_pipeline::{FrameReport, Pipeline, PipelineConfig};

type TestResult = Result<(), Box<dyn std::error::Error>>;
type Rect = [u32; 4];

#[derive(Debug, Deserialize)]
struct Annotations {
    pairs: BTreeMap<String, PairAnnotation>,
}

#[derive(Debug, Deserialize)]
struct PairAnnotation {
    floor: Vec<Rect>,
    objects: BTreeMap<String, Vec<Rect>>,
}

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/oakd-indoor")
}

fn annotations() -> Result<Annotations, Box<dyn std::error::Error>> {
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/oakd-indoor-annotations.json");
    Ok(serde_json::from_str(&std::fs::read_to_string(path)?)?)
}

fn camera() -> Result<CameraModel, Box<dyn std::error::Error>> {
    Ok(CameraModel::from_json(
        &std::fs::read_to_string(dir().join("camera.json"))?,
        "camera.json",
    )?)
}

fn pair(name: &str) -> Result<(GrayImage, GrayImage), Box<dyn std::error::Error>> {
    let read = |side: &str| -> Result<GrayImage, Box<dyn std::error::Error>> {
        let file = format!("{name}_{side}.png");
        Ok(decode_png(&std::fs::read(dir().join(&file))?, &file)?)
    };
    Ok((read("left")?, read("right")?))
}

/// Labels in `rect` with disparity, and the most common cluster label among them.
fn labels_in(labels: &[u16], [u0, v0, u1, v1]: Rect) -> Vec<u16> {
    let mut out = Vec::new();
    for v in v0..v1 {
        for u in u0..u1 {
            let l = labels[(v * 640 + u) as usize];
            if l != label::NO_DISPARITY {
                out.push(l);
            }
        }
    }
    out
}

fn main_cluster(labels: &[u16]) -> Option<(u16, f64)> {
    let mut counts = BTreeMap::new();
    for &l in labels.iter().filter(|&&l| l >= label::CLUSTER_BASE) {
        *counts.entry(l).or_insert(0usize) += 1;
    }
    let (&l, &n) = counts.iter().max_by_key(|(_, n)| **n)?;
    Some((l, n as f64 / labels.len().max(1) as f64))
}

/// The configurations every check runs with: full resolution, and 2 × 2 binning.
fn configs() -> [(&'static str, PipelineConfig); 2] {
    [
        ("full resolution", PipelineConfig::default()),
        (
            "binned 2x2",
            PipelineConfig {
                binning: 2,
                ..PipelineConfig::default()
            },
        ),
    ]
}

fn degrees(m: &Mount) -> (f64, f64, f64) {
    (
        m.pitch_rad.to_degrees(),
        m.height_m,
        m.roll_rad.to_degrees(),
    )
}

/// Either a strong calibration within 2° and 5 cm of the dense fit over the annotated floor,
/// or a weak verdict with its warning and an untrusted path: never a silent accept of
/// something else.
fn check_calibration(name: &str, report: &FrameReport, truth: Mount) {
    let c = &report.calibration;
    let kinds: Vec<&str> = report.warnings.iter().map(|w| w.kind.as_str()).collect();
    let (tp, th, tr) = degrees(&truth);
    match c.verdict {
        Some(Verdict::Strong) if c.accepted => {
            let (p, h, r) = (
                c.pitch_deg.unwrap_or(f64::NAN),
                c.height_m.unwrap_or(f64::NAN),
                c.roll_deg.unwrap_or(f64::NAN),
            );
            assert!(
                (p - tp).abs() <= 2.0 && (h - th).abs() <= 0.05 && (r - tr).abs() <= 2.0,
                "{name}: strong pitch {p:.2} height {h:.3} roll {r:.2}, annotated floor {tp:.2} {th:.3} {tr:.2}"
            );
        }
        _ => {
            assert!(
                kinds.contains(&"weak_calibration") || kinds.contains(&"no_calibration"),
                "{name}: not strong ({:?}) and no warning: {kinds:?}",
                c.verdict
            );
            assert!(
                report.path.as_ref().is_none_or(|p| !p.trusted),
                "{name}: path must be untrusted"
            );
        }
    }
}

#[test]
fn each_pair_is_either_calibrated_like_its_annotated_floor_or_weak() -> TestResult {
    let ann = annotations()?;
    let cam = camera()?;
    for ((name, a), (how, config)) in ann
        .pairs
        .iter()
        .flat_map(|pair| configs().map(|c| (pair, c)))
    {
        let name = &format!("{name} ({how})");
        let (left, right) = pair(name.split(' ').next().unwrap_or_default())?;
        let mut p = Pipeline::new(&cam, &config)?;
        let frame = p.process_to(&left, &right, Some([2.0, 0.0]))?;
        let report = frame.report();
        // The reference: a dense plane fit over the largest annotated floor rectangle.
        let biggest = a
            .floor
            .iter()
            .max_by_key(|r| (r[2] - r[0]) * (r[3] - r[1]))
            .ok_or("a floor rectangle")?;
        let (truth, pixels) =
            fit_floor_in_box(&cam, frame.disparity, *biggest, true).ok_or("annotated floor fit")?;
        assert!(pixels > 500, "{name}: annotated floor has {pixels} pixels");
        check_calibration(name, &report, truth);
    }
    Ok(())
}

#[test]
fn cycles_toys_stand_apart_on_a_floor_without_drops() -> TestResult {
    let ann = annotations()?;
    let a = &ann.pairs["cycles"];
    let (left, right) = pair("cycles")?;
    for (how, config) in configs() {
        let mut p = Pipeline::new(&camera()?, &config)?;
        let frame = p.process(&left, &right)?;
        let c = &frame.calibration;
        assert_eq!(c.verdict, Some(Verdict::Strong), "{how}: {:?}", c.rejected);
        assert!(c.accepted(), "{how}: {:?}", c.rejected);
        // Parquet: floor, and no drop anywhere on this flat floor.
        for rect in &a.floor {
            let l = labels_in(frame.labels, *rect);
            let floor = l.iter().filter(|&&x| x == label::FLOOR).count() as f64 / l.len() as f64;
            assert!(floor > 0.95, "{how}: floor rectangle {rect:?}: {floor}");
        }
        let drops: Vec<_> = frame
            .clusters
            .iter()
            .filter(|k| k.kind == ClusterKind::Negative)
            .collect();
        assert!(drops.is_empty(), "{how}: drops on the parquet: {drops:?}");
        // The toy car and the balance bike, about a metre apart: clusters, and not one.
        let object = |key: &str| -> Result<(u16, f64), Box<dyn std::error::Error>> {
            let rect = a.objects[key][0];
            Ok(main_cluster(&labels_in(frame.labels, rect))
                .ok_or(format!("{how}: {key}: no cluster"))?)
        };
        let (car, car_share) = object("toy_car")?;
        let (bike, bike_share) = object("balance_bike")?;
        // Binned, the floor band is wider in metres (depth half as fine) and takes more of
        // the car's lowest part: 0.47 of its box's pixels in its cluster against 0.62.
        let least_car_share = if config.binning == 1 { 0.5 } else { 0.4 };
        assert!(
            car_share > least_car_share,
            "{how}: car: {car_share} of its pixels in cluster {car}"
        );
        assert!(
            bike_share > 0.2,
            "{how}: bike: {bike_share} in cluster {bike}"
        );
        assert_ne!(car, bike, "{how}: the car and the bike are one cluster");
    }
    Ok(())
}

#[test]
fn swapped_pairs_are_told() -> TestResult {
    let cam = camera()?;
    for (name, (how, config)) in ["corridor", "cycles", "desk"]
        .into_iter()
        .flat_map(|name| configs().map(|c| (name, c)))
    {
        let (left, right) = pair(name)?;
        let name = &format!("{name} ({how})");
        let mut p = Pipeline::new(&cam, &config)?;
        let report = p.process_to(&right, &left, Some([2.0, 0.0]))?.report();
        let kinds: Vec<&str> = report.warnings.iter().map(|w| w.kind.as_str()).collect();
        // Binned, a swapped pair still matches 18–40 % (its sign test tells it, not the
        // match rate).
        if config.binning == 1 {
            assert!(kinds.contains(&"low_match_rate"), "{name}: {kinds:?}");
        }
        assert!(kinds.contains(&"left_right_swapped"), "{name}: {kinds:?}");
        // No path (no floor, no mount: no map), or an untrusted one.
        assert!(
            report.path.as_ref().is_none_or(|p| !p.trusted),
            "{name}: {:?}",
            report.path
        );
        // As given, the pairs match well enough and give no swap hint.
        let fine = p.process(&left, &right)?.report();
        assert!(
            !fine.warnings.iter().any(|w| w.kind == "left_right_swapped"),
            "{name}: {:?}",
            fine.warnings
        );
    }
    Ok(())
}

#[test]
fn a_nominal_mount_10_degrees_off_gives_way_to_the_plainly_seen_floor() -> TestResult {
    let (left, right) = pair("cycles")?;
    let mut cam = camera()?;
    // Measured here: pitch ~23°, height ~1.04 m. A user's guess 10° and 10 cm off.
    cam.mount = Some(Mount::from_degrees(13.0, 0.95, 0.0));
    for (how, config) in configs() {
        let mut p = Pipeline::new(&cam, &config)?;
        let frame = p.process(&left, &right)?;
        let report = frame.report();
        assert!(
            report
                .warnings
                .iter()
                .any(|w| w.kind == "nominal_mount_disagrees"),
            "{how}: {:?}",
            report.warnings
        );
        let pitch = report.calibration.pitch_deg.unwrap_or(f64::NAN);
        assert!((pitch - 23.0).abs() < 2.0, "{how}: pitch in use {pitch}");
        // No room-wide drop: the floor is floor (pixels at full resolution either way).
        let drop_pixels: u32 = frame
            .clusters
            .iter()
            .filter(|k| k.kind == ClusterKind::Negative)
            .map(|k| k.pixels)
            .sum();
        assert!(drop_pixels < 1000, "{how}: {drop_pixels} drop pixels");
    }
    Ok(())
}
