//! The demo picture: left image, disparity, floor suppressed, clusters with distances.

use crate::draw::{Canvas, colormap, palette};
use stereonav_pipeline::FrameOutput;
use stereonav_pipeline::floor::PixelClass;
use stereonav_pipeline::image::GrayImage;
use stereonav_pipeline::segment::ClusterKind;

const TITLE: [u8; 3] = [255, 255, 255];

/// Panels: left | disparity | map / floor suppressed | clusters | diffusion field and path.
/// The map columns appear when the frame has a map.
pub fn demo_picture(left: &GrayImage, frame: &FrameOutput<'_>, max_disparity: u32) -> Canvas {
    let (w, h) = (left.width(), left.height());
    let columns = if frame.map.is_some() { 3 } else { 2 };
    let mut canvas = Canvas::new(columns * w, 2 * h, [0, 0, 0]);
    if frame.map.is_some() {
        map_panels(&mut canvas, frame, 2 * w, h);
    }
    let grey: Vec<u8> = left.to_u8().iter().flat_map(|&g| [g, g, g]).collect();
    canvas.blit(0, 0, w, h, &grey);
    let dmax = f64::from(max_disparity.max(1));
    let disp: Vec<u8> = frame
        .disparity
        .values()
        .iter()
        .flat_map(|&d| {
            if d < 0.0 {
                [0, 0, 0]
            } else {
                colormap(f64::from(d) / dmax)
            }
        })
        .collect();
    canvas.blit(w, 0, w, h, &disp);
    // Floor suppressed: what remains after removing region III (and I), coloured by
    // disparity; negative obstacles in magenta.
    let suppressed: Vec<u8> = match frame.classes {
        Some(classes) => classes
            .iter()
            .zip(frame.disparity.values())
            .flat_map(|(c, &d)| match c {
                PixelClass::Positive => colormap(f64::from(d) / dmax),
                PixelClass::Negative => [255, 0, 255],
                PixelClass::Floor => [20, 40, 20],
                PixelClass::Ignored => [45, 45, 45],
                PixelClass::NoData => [0, 0, 0],
            })
            .collect(),
        None => vec![0; (w * h * 3) as usize],
    };
    canvas.blit(0, h, w, h, &suppressed);
    let dim: Vec<u8> = grey.iter().map(|&g| g / 2).collect();
    canvas.blit(w, h, w, h, &dim);
    for (i, (&l, _)) in frame.labels.iter().zip(0..).enumerate() {
        if l >= stereonav_pipeline::segment::label::CLUSTER_BASE {
            let c = palette(usize::from(
                l - stereonav_pipeline::segment::label::CLUSTER_BASE,
            ));
            let (x, y) = (i as u32 % w, i as u32 / w);
            let base = i * 3;
            let mix = |a: u8, b: u8| ((u16::from(a) + u16::from(b)) / 2) as u8;
            canvas.set(
                i64::from(w + x),
                i64::from(h + y),
                [
                    mix(grey[base], c[0]),
                    mix(grey[base + 1], c[1]),
                    mix(grey[base + 2], c[2]),
                ],
            );
        }
    }
    for k in frame.clusters {
        let c = palette(k.id as usize);
        let [u0, v0, u1, v1] = k.bbox_px.map(i64::from);
        let (ox, oy) = (i64::from(w), i64::from(h));
        canvas.rect(ox + u0, oy + v0, ox + u1, oy + v1, c, 2);
        let label = match k.kind {
            ClusterKind::Positive => format!("{:.2}M", k.nearest_m),
            ClusterKind::Negative => format!("DROP {:.2}M", k.nearest_m),
        };
        canvas.text(
            ox + u0 + 3,
            oy + (v0 + 3).min(v1 - 12).max(v0),
            &label,
            c,
            2,
        );
    }
    for g in frame.gaps {
        let [u0, v0, u1, v1] = g.bbox_px.map(i64::from);
        let (ox, oy) = (i64::from(w), i64::from(h));
        canvas.rect(ox + u0, oy + v0, ox + u1, oy + v1, [255, 255, 0], 2);
        canvas.text(ox + u0 + 3, oy + v1 - 18, "TEXTURE GAP", [255, 255, 0], 2);
    }
    canvas.text(6, 6, "LEFT", TITLE, 2);
    canvas.text(i64::from(w) + 6, 6, "DISPARITY", TITLE, 2);
    canvas.text(6, i64::from(h) + 6, "FLOOR SUPPRESSED", TITLE, 2);
    canvas.text(i64::from(w) + 6, i64::from(h) + 6, "CLUSTERS", TITLE, 2);
    canvas
}

/// The map (top) and the diffusion field with the path (bottom) in the third column: x
/// forward is up, y left is left, as seen from above.
fn map_panels(canvas: &mut Canvas, frame: &FrameOutput<'_>, x0: u32, panel_h: u32) {
    use stereonav_pipeline::map::{OCCUPIED_THRESHOLD, UNKNOWN};
    let Some(map) = frame.map else { return };
    let (cw, ch) = (map.width, map.height);
    let scale = (panel_h / cw.max(ch)).max(1);
    let (ox, oy) = (i64::from(x0) + 20, 30i64);
    // Panel pixel of the centre of ground point (x, y).
    let to_px = |x: f64, y: f64| -> (i64, i64) {
        let c = (x - map.origin_m[0]) / map.resolution_m;
        let r = (y - map.origin_m[1]) / map.resolution_m;
        (
            ox + ((f64::from(ch) - r) * f64::from(scale)) as i64,
            oy + ((f64::from(cw) - c) * f64::from(scale)) as i64,
        )
    };
    let blocked = frame.planner.map(|p| p.blocked());
    let field = frame.planner.and_then(|p| p.last_field());
    let (fmin, fmax) = field.map_or((0.0, 0.0), |(_, f)| {
        f.iter()
            .filter(|v| v.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            })
    });
    for panel in 0..2i64 {
        let top = oy + panel * i64::from(panel_h);
        for r in 0..ch {
            for c in 0..cw {
                let v = map.get(c, r);
                let i = (r * cw + c) as usize;
                let mut colour = if v >= OCCUPIED_THRESHOLD {
                    [20, 20, 20]
                } else if blocked.is_some_and(|b| b[i]) {
                    [200, 120, 120]
                } else if v == UNKNOWN {
                    [110, 110, 110]
                } else {
                    [235, 235, 235]
                };
                if panel == 1
                    && let Some((win, f)) = field
                    && c >= win.c0
                    && c < win.c1
                    && r >= win.r0
                    && r < win.r1
                {
                    let k = ((r - win.r0) * (win.c1 - win.c0) + (c - win.c0)) as usize;
                    if f[k].is_finite() && fmax > fmin {
                        colour = crate::draw::colormap((f[k] - fmin) / (fmax - fmin));
                    }
                }
                let (px, py) = (
                    ox + i64::from((ch - 1 - r) * scale),
                    top - oy + oy + i64::from((cw - 1 - c) * scale),
                );
                for dy in 0..i64::from(scale) {
                    for dx in 0..i64::from(scale) {
                        canvas.set(px + dx, py + dy, colour);
                    }
                }
            }
        }
        // The robot at the origin, and the path.
        let (rx, ry) = to_px(0.0, 0.0);
        canvas.rect(
            rx - 4,
            ry + i64::from(panel_h) * panel - 4,
            rx + 4,
            ry + i64::from(panel_h) * panel + 4,
            [0, 120, 255],
            2,
        );
        if let Some(path) = &frame.path {
            for seg in path.waypoints_m.windows(2) {
                let (a, b) = (to_px(seg[0][0], seg[0][1]), to_px(seg[1][0], seg[1][1]));
                let n = (b.0 - a.0).abs().max((b.1 - a.1).abs()).max(1);
                for t in 0..=n {
                    let x = a.0 + (b.0 - a.0) * t / n;
                    let y = a.1 + (b.1 - a.1) * t / n + i64::from(panel_h) * panel;
                    for d in -1..=1 {
                        canvas.set(x + d, y, [0, 200, 0]);
                        canvas.set(x, y + d, [0, 200, 0]);
                    }
                }
            }
        }
    }
    canvas.text(
        i64::from(x0) + 6,
        6,
        "MAP: OCCUPIED INFLATED UNKNOWN FREE",
        [255, 255, 255],
        2,
    );
    canvas.text(
        i64::from(x0) + 6,
        i64::from(panel_h) + 6,
        "DIFFUSION FIELD AND PATH",
        [255, 255, 255],
        2,
    );
}
