//! The demo picture: left image, disparity, floor suppressed, clusters with distances.

use crate::draw::{Canvas, colormap, palette};
use stereonav_pipeline::FrameOutput;
use stereonav_pipeline::floor::PixelClass;
use stereonav_pipeline::image::GrayImage;
use stereonav_pipeline::segment::ClusterKind;

const TITLE: [u8; 3] = [255, 255, 255];

/// Four panels, 2×2: left | disparity / floor suppressed | clusters.
pub fn demo_picture(left: &GrayImage, frame: &FrameOutput<'_>, max_disparity: u32) -> Canvas {
    let (w, h) = (left.width(), left.height());
    let mut canvas = Canvas::new(2 * w, 2 * h, [0, 0, 0]);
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
