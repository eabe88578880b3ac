//! The short human summary of a frame's results that `stereonav process` and the demo print
//! (RESULT.json has everything; this is what a person reads first).

use std::fmt::Write as _;
use stereonav_pipeline::FrameReport;
use stereonav_pipeline::ground::Verdict;

/// A few lines: the calibration, each cluster, the warnings, the path and the time.
pub fn frame_summary(report: &FrameReport) -> String {
    let mut s = String::new();
    let c = &report.calibration;
    let fmt = |v: Option<f64>| v.map_or("-".to_owned(), |v| format!("{v:.2}"));
    // Writing into a String cannot fail.
    let _ = writeln!(
        s,
        "calibration: pitch {} deg, height {} m, roll {} deg, {} ({} verdict, {} floor pixels){}",
        fmt(c.pitch_deg),
        fmt(c.height_m),
        fmt(c.roll_deg),
        if c.accepted { "accepted" } else { "rejected" },
        match c.verdict {
            Some(Verdict::Strong) => "strong",
            Some(Verdict::Weak) => "weak",
            None => "no",
        },
        c.floor_pixels.unwrap_or(0),
        c.reason
            .as_ref()
            .map(|r| format!(": {r}"))
            .unwrap_or_default(),
    );
    let _ = writeln!(s, "clusters: {}", report.clusters.len());
    for k in &report.clusters {
        let _ = writeln!(
            s,
            "  #{} {:?}: nearest {:.2} m, centroid ({:.2}, {:.2}, {:.2}) m, x {:.2}..{:.2}, y {:.2}..{:.2}, z {:.2}..{:.2}, {} px",
            k.id,
            k.kind,
            k.nearest_m,
            k.centroid_m[0],
            k.centroid_m[1],
            k.centroid_m[2],
            k.min_m[0],
            k.max_m[0],
            k.min_m[1],
            k.max_m[1],
            k.min_m[2],
            k.max_m[2],
            k.pixels
        );
    }
    for w in &report.warnings {
        let _ = writeln!(s, "warning {}: {}", w.kind, w.message);
    }
    if let Some(p) = &report.path {
        let status = serde_json::to_value(p.status)
            .ok()
            .and_then(|v| v.as_str().map(str::to_owned))
            .unwrap_or_default();
        let _ = writeln!(
            s,
            "path: {status}, {:.2} m, {} waypoints{}",
            p.length_m,
            p.waypoints_m.len(),
            if p.trusted { "" } else { ", untrusted" }
        );
    }
    let _ = write!(
        s,
        "floor residual: {:.3}% of pixels; total {:.1} ms (stereo {:.1} ms)",
        100.0 * report.floor_residual_fraction,
        report.timing_ms.total_ms,
        report.timing_ms.stereo_ms
    );
    s
}
