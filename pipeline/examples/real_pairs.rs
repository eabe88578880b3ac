//! Runs the pipeline on real pairs and prints, per pair, the calibration with its verdict
//! and quality figures, the clusters and the warnings (the README's table of real pairs).
//!
//! ```sh
//! cargo run --release -p stereonav-pipeline --example real_pairs -- DIR NAME [NAME ...]
//! ```
//! reads `DIR/camera.json` and `DIR/NAME_left.png`, `DIR/NAME_right.png`; `--swap` feeds
//! each pair right-to-left. For annotating: `CLASSES_DIR=D` writes each pair's pixel classes
//! and clusters as pictures into D; `FIT_BOX=u0,v0,u1,v1` prints the dense floor fit over
//! that box; `WHERE_BOX="u0,v0,u1,v1;..."` prints the ground-frame position of each box's
//! pixels.

use std::path::Path;
use stereonav_pipeline::camera::CameraModel;
use stereonav_pipeline::image::decode_png;
use stereonav_pipeline::{Pipeline, PipelineConfig};

/// Writes an RGB picture of the camera's size.
fn write_rgb(cam: &CameraModel, path: &Path, rgb: &[u8]) -> Result<(), Box<dyn std::error::Error>> {
    let png = stereonav_pipeline::image::encode_png(
        cam.width,
        cam.height,
        stereonav_pipeline::image::PngPixels::Rgb8(rgb),
    )?;
    std::fs::write(path, png)?;
    Ok(())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let swap = args.iter().any(|a| a == "--swap");
    let mut rest = args.iter().filter(|a| *a != "--swap");
    let dir = Path::new(
        rest.next()
            .ok_or("usage: real_pairs DIR NAME [NAME ...] [--swap]")?,
    );
    let cam = CameraModel::from_json(
        &std::fs::read_to_string(dir.join("camera.json"))?,
        "camera.json",
    )?;
    for name in rest {
        let read = |side: &str| -> Result<_, Box<dyn std::error::Error>> {
            let p = dir.join(format!("{name}_{side}.png"));
            Ok(decode_png(&std::fs::read(&p)?, &p.display().to_string())?)
        };
        let (mut left, mut right) = (read("left")?, read("right")?);
        if swap {
            std::mem::swap(&mut left, &mut right);
        }
        let mut p = Pipeline::new(&cam, &PipelineConfig::default())?;
        let frame = p.process_to(&left, &right, Some([2.0, 0.0]))?;
        let r = frame.report();
        println!("  support figures: {:?}", frame.calibration.support);
        let c = &r.calibration;
        println!(
            "{name}: match {:.1} %, pitch {:?} height {:?} roll {:?}, verdict {:?}, accepted {}, reason {:?}",
            100.0 * frame.disparity.valid_fraction(),
            c.pitch_deg,
            c.height_m,
            c.roll_deg,
            c.verdict,
            c.accepted,
            c.reason
        );
        println!(
            "  support: pixels {:?}, rows {:?}, spread {:?}, noise {:?} px, below {:?}; measured {:?}",
            c.floor_pixels,
            c.floor_rows_fraction,
            c.floor_spread,
            c.floor_noise_px,
            c.below_floor_fraction,
            c.measured
        );
        for k in &r.clusters {
            println!(
                "  cluster {} {:?}: {} px, bbox {:?}, nearest {:.2} m, width {:.2} m",
                k.id,
                k.kind,
                k.pixels,
                k.bbox_px,
                k.nearest_m,
                k.max_m[1] - k.min_m[1]
            );
        }
        for w in &r.warnings {
            println!("  warning {}: {}", w.kind, w.message);
        }
        if let (Ok(dir), Some(classes)) = (std::env::var("CLASSES_DIR"), frame.classes) {
            // Floor green, positive red, negative magenta, ignored grey, none black; the
            // left image's grey under it.
            let mut rgb = Vec::with_capacity(classes.len() * 3);
            for (i, c) in classes.iter().enumerate() {
                let g = (left.pixels()[i] >> 10) as u8;
                use stereonav_pipeline::floor::PixelClass as P;
                let px = match c {
                    P::NoData => [g, g, g],
                    P::Floor => [g / 2, 160, g / 2],
                    P::Ignored => [90, 90, 140],
                    P::Positive => [230, 40, 40],
                    P::Negative => [230, 0, 230],
                };
                rgb.extend_from_slice(&px);
            }
            write_rgb(
                &cam,
                &Path::new(&dir).join(format!("{name}_classes.png")),
                &rgb,
            )?;
        }
        if let Ok(dir) = std::env::var("CLASSES_DIR") {
            // Each cluster in a colour of its own over the grey left image.
            let mut rgb = Vec::with_capacity(frame.labels.len() * 3);
            for (i, &l) in frame.labels.iter().enumerate() {
                let g = (left.pixels()[i] >> 9) as u8;
                let px = if l >= stereonav_pipeline::segment::label::CLUSTER_BASE {
                    let k = u32::from(l).wrapping_mul(2_654_435_761);
                    [
                        (k >> 24) as u8 | 64,
                        (k >> 16) as u8 | 64,
                        (k >> 8) as u8 | 64,
                    ]
                } else {
                    [g, g, g]
                };
                rgb.extend_from_slice(&px);
            }
            write_rgb(
                &cam,
                &Path::new(&dir).join(format!("{name}_clusters.png")),
                &rgb,
            )?;
        }
        if let (Ok(boxes), Some(mount)) = (std::env::var("WHERE_BOX"), frame.calibration.mount) {
            // Ground-frame position (median x, y, z) of a box's pixels.
            let g = stereonav_pipeline::geometry::GroundFrame::new(&cam, &mount);
            for b in boxes.split(';') {
                let b: Vec<u32> = b.split(',').filter_map(|x| x.parse().ok()).collect();
                let [u0, v0, u1, v1] = b[..] else { continue };
                let mut pts = Vec::new();
                for v in v0..v1 {
                    for u in u0..u1 {
                        if let Some(d) = frame.disparity.get(u, v) {
                            pts.push(g.camera_to_ground(cam.point_from_pixel(
                                f64::from(u),
                                f64::from(v),
                                f64::from(d),
                            )));
                        }
                    }
                }
                let med = |k: usize| {
                    let mut x: Vec<f64> = pts.iter().map(|p| p[k]).collect();
                    x.sort_by(f64::total_cmp);
                    (
                        x.get(x.len() / 10).copied(),
                        x.get(x.len() / 2).copied(),
                        x.get(9 * x.len() / 10).copied(),
                    )
                };
                println!(
                    "  box {b:?}: {} px, x {:?} y {:?} z {:?}",
                    pts.len(),
                    med(0),
                    med(1),
                    med(2)
                );
            }
        }
        if let Ok(boxes) = std::env::var("FIT_BOX") {
            let b: Vec<u32> = boxes.split(',').filter_map(|x| x.parse().ok()).collect();
            if let [u0, v0, u1, v1] = b[..] {
                let fit = stereonav_pipeline::ground::fit_floor_in_box(
                    &cam,
                    frame.disparity,
                    [u0, v0, u1, v1],
                    true,
                );
                println!(
                    "  box fit {:?}",
                    fit.map(|(m, n)| (stereonav_pipeline::camera::MountJson::from(m), n))
                );
            }
        }
        if let Some(path) = &r.path {
            println!(
                "  path to (2, 0): {:?}, trusted {}",
                path.status, path.trusted
            );
        }
        println!(
            "  timing: stereo {:.1} ms, ground {:.2} ms, checks {:.1} ms, total {:.1} ms",
            r.timing_ms.stereo_ms,
            r.timing_ms.ground_ms,
            r.timing_ms.checks_ms,
            r.timing_ms.total_ms
        );
    }
    Ok(())
}
