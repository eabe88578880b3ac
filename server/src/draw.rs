//! Drawing for the pictures: an opaque RGB canvas over tiny-skia (anti-aliased paths,
//! rectangles, discs, arrows), text in the bundled DejaVu Sans through ab_glyph, and the
//! parts a reader of a picture looks for: colour keys with swatches, colour bars, a 1 m
//! scale bar, and labels placed so that they do not overlap ([`LabelPlacer`]).
//!
//! Coordinates are pixels with the origin at the top-left corner, x to the right, y down;
//! a point is `[x, y]`.

use ab_glyph::{Font as _, FontRef, PxScale, ScaleFont as _, point};
use std::sync::LazyLock;
use tiny_skia::{FillRule, LineCap, LineJoin, Paint, PathBuilder, Pixmap, Rect, Stroke, Transform};

/// An 8-bit RGB colour.
pub type Rgb = [u8; 3];

/// The bundled font: DejaVu Sans (Bitstream Vera licence, `assets/fonts/LICENSE-DejaVu.txt`).
const FONT_BYTES: &[u8] = include_bytes!("../assets/fonts/DejaVuSans.ttf");

static FONT: LazyLock<Option<FontRef<'static>>> =
    LazyLock::new(|| FontRef::try_from_slice(FONT_BYTES).ok());

/// Padding between a label's text and the edge of its backdrop, pixels.
const LABEL_PAD_PX: f32 = 2.0;

/// Why a picture could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum DrawError {
    #[error("a picture of {width}×{height} px cannot be made (a side is zero or too large)")]
    Size { width: u32, height: u32 },
    #[error("the bundled font (DejaVu Sans) cannot be read")]
    Font,
    #[error("a frame's {what} does not fit its {width}×{height} px image")]
    Parts {
        what: &'static str,
        width: u32,
        height: u32,
    },
}

/// An axis-aligned box in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Area {
    pub x: f32,
    pub y: f32,
    pub w: f32,
    pub h: f32,
}

impl Area {
    pub fn new(x: f32, y: f32, w: f32, h: f32) -> Self {
        Self { x, y, w, h }
    }

    pub fn right(&self) -> f32 {
        self.x + self.w
    }

    pub fn bottom(&self) -> f32 {
        self.y + self.h
    }

    /// Whether the two boxes share any interior.
    pub fn overlaps(&self, other: &Area) -> bool {
        self.x < other.right()
            && other.x < self.right()
            && self.y < other.bottom()
            && other.y < self.bottom()
    }

    /// Whether `other` lies wholly inside this box.
    pub fn contains(&self, other: &Area) -> bool {
        other.x >= self.x
            && other.y >= self.y
            && other.right() <= self.right()
            && other.bottom() <= self.bottom()
    }
}

/// The width and height of `text` at `size_px` (the font's ascent to descent), pixels.
pub fn text_size(text: &str, size_px: f32) -> [f32; 2] {
    let Some(font) = FONT.as_ref() else {
        return [0.0, 0.0];
    };
    let scaled = font.as_scaled(PxScale::from(size_px));
    let mut width = 0.0;
    let mut previous = None;
    for c in text.chars() {
        let id = scaled.glyph_id(c);
        if let Some(p) = previous {
            width += scaled.kern(p, id);
        }
        width += scaled.h_advance(id);
        previous = Some(id);
    }
    [width, scaled.height()]
}

/// An opaque RGB picture.
#[derive(Debug, Clone)]
pub struct Canvas {
    pixmap: Pixmap,
}

impl Canvas {
    /// A `width`×`height` picture filled with `fill`.
    pub fn new(width: u32, height: u32, fill: Rgb) -> Result<Self, DrawError> {
        if FONT.is_none() {
            return Err(DrawError::Font);
        }
        let mut pixmap = Pixmap::new(width, height).ok_or(DrawError::Size { width, height })?;
        pixmap.fill(tiny_skia::Color::from_rgba8(fill[0], fill[1], fill[2], 255));
        Ok(Self { pixmap })
    }

    pub fn width(&self) -> u32 {
        self.pixmap.width()
    }

    pub fn height(&self) -> u32 {
        self.pixmap.height()
    }

    /// The picture as packed RGB rows (the canvas is opaque, so no alpha is lost).
    pub fn to_rgb(&self) -> Vec<u8> {
        self.pixmap
            .data()
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect()
    }

    /// The colour at (x, y), if it is inside the picture.
    pub fn pixel(&self, x: u32, y: u32) -> Option<Rgb> {
        let p = self.pixmap.pixel(x, y)?;
        Some([p.red(), p.green(), p.blue()])
    }

    fn put(&mut self, x: i64, y: i64, c: Rgb, coverage: f32) {
        let (w, h) = (i64::from(self.width()), i64::from(self.height()));
        if x < 0 || y < 0 || x >= w || y >= h {
            return;
        }
        let i = ((y * w + x) * 4) as usize;
        let data = self.pixmap.data_mut();
        let a = coverage.clamp(0.0, 1.0);
        for k in 0..3 {
            let old = f32::from(data[i + k]);
            data[i + k] = (old + (f32::from(c[k]) - old) * a).round() as u8;
        }
        data[i + 3] = 255;
    }

    /// Copies a `w`×`h` RGB buffer to (x0, y0), each source pixel as a `scale`×`scale`
    /// block; what falls outside the picture is clipped.
    /// Opaque pixels are copied, not blended: a 640×480 panel in about 1 ms instead of 4.
    pub fn blit(&mut self, x0: i64, y0: i64, [w, h]: [u32; 2], rgb: &[u8], scale: u32) {
        if w == 0 {
            return;
        }
        let s = i64::from(scale.max(1));
        let (cw, ch) = (i64::from(self.width()), i64::from(self.height()));
        let data = self.pixmap.data_mut();
        // Only the source rows the buffer holds in full.
        let rows = (rgb.len() / (3 * w as usize)).min(h as usize);
        for (y, row) in rgb.chunks_exact(3 * w as usize).take(rows).enumerate() {
            for dy in 0..s {
                let py = y0 + y as i64 * s + dy;
                if !(0..ch).contains(&py) {
                    continue;
                }
                for (x, c) in row.chunks_exact(3).enumerate() {
                    for dx in 0..s {
                        let px = x0 + x as i64 * s + dx;
                        if (0..cw).contains(&px) {
                            let j = ((py * cw + px) * 4) as usize;
                            data[j..j + 4].copy_from_slice(&[c[0], c[1], c[2], 255]);
                        }
                    }
                }
            }
        }
    }

    fn paint(c: Rgb) -> Paint<'static> {
        let mut paint = Paint::default();
        paint.set_color_rgba8(c[0], c[1], c[2], 255);
        paint.anti_alias = true;
        paint
    }

    /// A filled rectangle.
    pub fn fill_rect(&mut self, area: Area, c: Rgb) {
        if let Some(rect) = Rect::from_xywh(area.x, area.y, area.w, area.h) {
            self.pixmap
                .fill_rect(rect, &Self::paint(c), Transform::identity(), None);
        }
    }

    /// A rectangle outline `width` pixels wide, drawn inside `area`.
    pub fn stroke_rect(&mut self, area: Area, c: Rgb, width: f32) {
        let half = width / 2.0;
        let inner = [
            [area.x + half, area.y + half],
            [area.right() - half, area.y + half],
            [area.right() - half, area.bottom() - half],
            [area.x + half, area.bottom() - half],
        ];
        self.stroke(&inner, true, width, c);
    }

    /// A filled polygon.
    pub fn fill_polygon(&mut self, points: &[[f32; 2]], c: Rgb) {
        if let Some(path) = polygon_path(points, true) {
            self.fill_path(&path, c);
        }
    }

    fn fill_path(&mut self, path: &tiny_skia::Path, c: Rgb) {
        self.pixmap.fill_path(
            path,
            &Self::paint(c),
            FillRule::Winding,
            Transform::identity(),
            None,
        );
    }

    /// A line through `points`, `width` pixels wide with round ends.
    pub fn polyline(&mut self, points: &[[f32; 2]], width: f32, c: Rgb) {
        self.stroke(points, false, width, c);
    }

    fn stroke(&mut self, points: &[[f32; 2]], closed: bool, width: f32, c: Rgb) {
        let Some(path) = polygon_path(points, closed) else {
            return;
        };
        let stroke = Stroke {
            width,
            line_cap: LineCap::Round,
            line_join: LineJoin::Round,
            ..Stroke::default()
        };
        self.pixmap
            .stroke_path(&path, &Self::paint(c), &stroke, Transform::identity(), None);
    }

    /// A filled disc of radius `r` pixels.
    pub fn disc(&mut self, centre: [f32; 2], r: f32, c: Rgb) {
        if let Some(path) = PathBuilder::from_circle(centre[0], centre[1], r) {
            self.fill_path(&path, c);
        }
    }

    /// A circle outline of radius `r` pixels, `width` pixels wide.
    pub fn circle(&mut self, centre: [f32; 2], r: f32, width: f32, c: Rgb) {
        if let Some(path) = PathBuilder::from_circle(centre[0], centre[1], r) {
            let stroke = Stroke {
                width,
                ..Stroke::default()
            };
            self.pixmap
                .stroke_path(&path, &Self::paint(c), &stroke, Transform::identity(), None);
        }
    }

    /// An arrow from `tail` to `head`: a shaft `width` pixels wide and a filled head whose
    /// length is a third of the arrow's (at least three shaft widths).
    pub fn arrow(&mut self, tail: [f32; 2], head: [f32; 2], width: f32, c: Rgb) {
        let (dx, dy) = (head[0] - tail[0], head[1] - tail[1]);
        let len = dx.hypot(dy);
        if len <= f32::EPSILON {
            return;
        }
        let (ux, uy) = (dx / len, dy / len);
        let head_len = (len / 3.0).max(3.0 * width).min(len);
        let base = [head[0] - ux * head_len, head[1] - uy * head_len];
        let half = head_len * 0.6;
        self.polyline(&[tail, base], width, c);
        self.fill_polygon(
            &[
                head,
                [base[0] - uy * half, base[1] + ux * half],
                [base[0] + uy * half, base[1] - ux * half],
            ],
            c,
        );
    }

    /// An × of half-size `half` pixels.
    pub fn cross(&mut self, centre: [f32; 2], half: f32, width: f32, c: Rgb) {
        let [x, y] = centre;
        self.polyline(&[[x - half, y - half], [x + half, y + half]], width, c);
        self.polyline(&[[x - half, y + half], [x + half, y - half]], width, c);
    }

    /// `text` with its top-left corner at (x, y), `size_px` high; returns its box.
    pub fn text(&mut self, [x, y]: [f32; 2], text: &str, size_px: f32, c: Rgb) -> Area {
        let [w, h] = text_size(text, size_px);
        let Some(font) = FONT.as_ref() else {
            return Area::new(x, y, w, h);
        };
        let scale = PxScale::from(size_px);
        let scaled = font.as_scaled(scale);
        let baseline = y + scaled.ascent();
        let mut caret = x;
        let mut previous = None;
        for ch in text.chars() {
            let id = scaled.glyph_id(ch);
            if let Some(p) = previous {
                caret += scaled.kern(p, id);
            }
            let glyph = id.with_scale_and_position(scale, point(caret, baseline));
            caret += scaled.h_advance(id);
            previous = Some(id);
            if let Some(outlined) = font.outline_glyph(glyph) {
                let b = outlined.px_bounds();
                let (ox, oy) = (b.min.x as i64, b.min.y as i64);
                outlined.draw(|gx, gy, coverage| {
                    self.put(ox + i64::from(gx), oy + i64::from(gy), c, coverage);
                });
            }
        }
        Area::new(x, y, w, h)
    }

    /// `text` on a filled backdrop whose top-left corner is at (x, y); returns the backdrop.
    pub fn label(&mut self, [x, y]: [f32; 2], text: &str, size_px: f32, fg: Rgb, bg: Rgb) -> Area {
        let area = label_area([x, y], text, size_px);
        self.fill_rect(area, bg);
        self.text([x + LABEL_PAD_PX, y + LABEL_PAD_PX], text, size_px, fg);
        area
    }

    /// `text` centred in `area`.
    pub fn centred_text(&mut self, area: Area, text: &str, size_px: f32, c: Rgb) {
        let [w, h] = text_size(text, size_px);
        self.text(
            [area.x + (area.w - w) / 2.0, area.y + (area.h - h) / 2.0],
            text,
            size_px,
            c,
        );
    }
}

/// The backdrop a [`Canvas::label`] of `text` at (x, y) takes.
pub fn label_area([x, y]: [f32; 2], text: &str, size_px: f32) -> Area {
    let [w, h] = text_size(text, size_px);
    Area::new(x, y, w + 2.0 * LABEL_PAD_PX, h + 2.0 * LABEL_PAD_PX)
}

fn polygon_path(points: &[[f32; 2]], closed: bool) -> Option<tiny_skia::Path> {
    let (first, rest) = points.split_first()?;
    let mut builder = PathBuilder::new();
    builder.move_to(first[0], first[1]);
    for p in rest {
        builder.line_to(p[0], p[1]);
    }
    if closed {
        builder.close();
    }
    builder.finish()
}

/// Places labels so that none overlaps another, nor anything marked taken, nor leaves its
/// bounds: each label goes to the first of its candidate positions that is free.
#[derive(Debug, Clone)]
pub struct LabelPlacer {
    bounds: Area,
    taken: Vec<Area>,
}

impl LabelPlacer {
    pub fn new(bounds: Area) -> Self {
        Self {
            bounds,
            taken: Vec::new(),
        }
    }

    /// Marks `area` as taken (a key, a title).
    pub fn take(&mut self, area: Area) {
        self.taken.push(area);
    }

    /// The first candidate top-left corner where a `size` box fits; it is then taken.
    /// `None` when every candidate overlaps something or leaves the bounds.
    pub fn place(&mut self, size: [f32; 2], candidates: &[[f32; 2]]) -> Option<[f32; 2]> {
        let fits = |p: &&[f32; 2]| {
            let area = Area::new(p[0], p[1], size[0], size[1]);
            self.bounds.contains(&area) && !self.taken.iter().any(|t| t.overlaps(&area))
        };
        let p = *candidates.iter().find(fits)?;
        self.taken.push(Area::new(p[0], p[1], size[0], size[1]));
        Some(p)
    }

    /// Candidate corners for a `size` label beside `target`: inside its top-left corner,
    /// above it, below it, inside its bottom-left corner, then down and up its left edge
    /// in steps of the label's height.
    pub fn around(target: Area, size: [f32; 2]) -> Vec<[f32; 2]> {
        let mut c = vec![
            [target.x, target.y],
            [target.x, target.y - size[1]],
            [target.x, target.bottom()],
            [target.x, target.bottom() - size[1]],
            [target.right() - size[0], target.y - size[1]],
            [target.right() - size[0], target.bottom()],
        ];
        for k in 1..=8 {
            let step = k as f32 * size[1];
            c.push([target.x, target.bottom() + step]);
            c.push([target.x, target.y - size[1] - step]);
        }
        c
    }
}

/// How an entry of a colour key shows its colour.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Swatch {
    /// A filled square.
    Fill(Rgb),
    /// A square outline.
    Outline(Rgb),
    /// A short thick line.
    Line(Rgb),
    /// An arrow pointing right.
    Arrow(Rgb),
    /// A filled dot.
    Dot(Rgb),
    /// An ×.
    Cross(Rgb),
}

/// Draws a colour key from (x, y): each entry a swatch and its words, left to right,
/// wrapping at `max_width` pixels; text in `text_colour`. Returns the box it took.
pub fn colour_key(
    canvas: &mut Canvas,
    [x, y]: [f32; 2],
    max_width: f32,
    entries: &[(Swatch, &str)],
    size_px: f32,
    text_colour: Rgb,
) -> Area {
    let places = key_layout([x, y], max_width, entries, size_px);
    let side = size_px;
    let mut bottom = y;
    for ((swatch, words), p) in entries.iter().zip(&places) {
        draw_swatch(
            canvas,
            *swatch,
            Area::new(p[0], p[1] + 1.0, side, side - 2.0),
        );
        let text = canvas.text([p[0] + side + 4.0, p[1]], words, size_px, text_colour);
        bottom = bottom.max(text.bottom());
    }
    Area::new(x, y, max_width, bottom - y)
}

/// The height a [`colour_key`] of `entries` takes at `max_width`, pixels.
pub fn colour_key_height(max_width: f32, entries: &[(Swatch, &str)], size_px: f32) -> f32 {
    let places = key_layout([0.0, 0.0], max_width, entries, size_px);
    places
        .last()
        .map_or(0.0, |p| p[1] + text_size("Ag", size_px)[1])
}

/// The top-left corner of each key entry (swatch, gap, words, gap to the next).
fn key_layout(
    [x, y]: [f32; 2],
    max_width: f32,
    entries: &[(Swatch, &str)],
    size_px: f32,
) -> Vec<[f32; 2]> {
    let line = text_size("Ag", size_px)[1] + 2.0;
    let mut caret = [x, y];
    entries
        .iter()
        .map(|(_, words)| {
            let w = size_px + 4.0 + text_size(words, size_px)[0];
            if caret[0] > x && caret[0] + w > x + max_width {
                caret = [x, caret[1] + line];
            }
            let p = caret;
            caret[0] += w + size_px;
            p
        })
        .collect()
}

fn draw_swatch(canvas: &mut Canvas, swatch: Swatch, a: Area) {
    let mid = [a.x + a.w / 2.0, a.y + a.h / 2.0];
    match swatch {
        Swatch::Fill(c) => {
            canvas.fill_rect(a, c);
            canvas.stroke_rect(a, [128, 128, 128], 1.0);
        }
        Swatch::Outline(c) => canvas.stroke_rect(a, c, 2.0),
        Swatch::Line(c) => canvas.polyline(&[[a.x, mid[1]], [a.right(), mid[1]]], 3.0, c),
        Swatch::Arrow(c) => canvas.arrow([a.x, mid[1]], [a.right(), mid[1]], 2.0, c),
        Swatch::Dot(c) => canvas.disc(mid, a.h / 2.5, c),
        Swatch::Cross(c) => canvas.cross(mid, a.h / 2.5, 2.0, c),
    }
}

/// A horizontal colour bar in `area`, `colour(t)` for t from 0 (left) to 1 (right), with
/// `low` under its left end and `high` under its right end. Returns the box it took.
pub fn colour_bar(
    canvas: &mut Canvas,
    area: Area,
    colour: impl Fn(f64) -> Rgb,
    [low, high]: [&str; 2],
    size_px: f32,
    text_colour: Rgb,
) -> Area {
    let steps = area.w.max(1.0) as u32;
    for k in 0..steps {
        let t = f64::from(k) / f64::from((steps - 1).max(1));
        canvas.fill_rect(Area::new(area.x + k as f32, area.y, 1.0, area.h), colour(t));
    }
    canvas.stroke_rect(area, [128, 128, 128], 1.0);
    let below = area.bottom() + 1.0;
    canvas.text([area.x, below], low, size_px, text_colour);
    let high_w = text_size(high, size_px)[0];
    let t = canvas.text([area.right() - high_w, below], high, size_px, text_colour);
    Area::new(area.x, area.y, area.w, t.bottom() - area.y)
}

/// A scale bar `px_per_m` pixels long from (x, y), ticked at its ends, labelled "1 m".
/// Returns the box it took.
pub fn scale_bar(
    canvas: &mut Canvas,
    [x, y]: [f32; 2],
    px_per_m: f32,
    size_px: f32,
    c: Rgb,
) -> Area {
    let tick = size_px / 2.0;
    let bar_y = y + tick;
    canvas.polyline(
        &[[x, y], [x, bar_y], [x + px_per_m, bar_y], [x + px_per_m, y]],
        2.0,
        c,
    );
    let text = canvas.text([x + px_per_m + 4.0, y - 2.0], "1 m", size_px, c);
    Area::new(x, y, text.right() - x, (bar_y - y).max(text.h))
}

/// A colour map from blue (0) through cyan, green and yellow to red (1).
pub fn colormap(t: f64) -> Rgb {
    let t = t.clamp(0.0, 1.0);
    let r = (1.5 - (4.0 * t - 3.0).abs()).clamp(0.0, 1.0);
    let g = (1.5 - (4.0 * t - 2.0).abs()).clamp(0.0, 1.0);
    let b = (1.5 - (4.0 * t - 1.0).abs()).clamp(0.0, 1.0);
    [(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8]
}

/// Distinct colours for clusters.
pub fn palette(i: usize) -> Rgb {
    const P: [Rgb; 8] = [
        [255, 80, 80],
        [80, 200, 255],
        [255, 200, 40],
        [120, 255, 120],
        [255, 120, 255],
        [255, 160, 80],
        [160, 140, 255],
        [60, 255, 220],
    ];
    P[i % P.len()]
}

#[cfg(test)]
mod tests {
    use super::*;

    const BLACK: Rgb = [0, 0, 0];
    const WHITE: Rgb = [255, 255, 255];

    fn count(canvas: &Canvas, area: Area, pred: impl Fn(Rgb) -> bool) -> usize {
        let mut n = 0;
        for y in area.y as u32..area.bottom() as u32 {
            for x in area.x as u32..area.right() as u32 {
                if canvas.pixel(x, y).is_some_and(&pred) {
                    n += 1;
                }
            }
        }
        n
    }

    #[test]
    fn the_bundled_font_reads_and_measures_text() {
        assert!(FONT.is_some());
        let [w1, h] = text_size("m", 20.0);
        let [w3, _] = text_size("mmm", 20.0);
        assert!((w3 - 3.0 * w1).abs() < 0.01, "{w1} {w3}");
        // ab_glyph scales so that ascent − descent is the size asked for.
        assert!((h - 20.0).abs() < 0.5, "{h}");
    }

    #[test]
    fn text_is_drawn_inside_its_box_only() {
        let mut canvas = Canvas::new(200, 60, BLACK).expect("canvas");
        let area = canvas.text([10.0, 10.0], "Clusters 1.25 m", 16.0, WHITE);
        let inside = count(&canvas, area, |c| c[0] > 128);
        assert!(inside > 60, "{inside} bright pixels in {area:?}");
        let all = count(&canvas, Area::new(0.0, 0.0, 200.0, 60.0), |c| c[0] > 0);
        let within = count(&canvas, area, |c| c[0] > 0);
        // Anti-aliasing may spill into the pixel row or column beside the box.
        let grown = Area::new(area.x - 1.0, area.y - 1.0, area.w + 2.0, area.h + 2.0);
        assert_eq!(all, count(&canvas, grown, |c| c[0] > 0));
        assert!(within > 0);
    }

    #[test]
    fn shapes_fill_what_they_cover() {
        let mut canvas = Canvas::new(100, 100, BLACK).expect("canvas");
        canvas.fill_rect(Area::new(10.0, 10.0, 20.0, 10.0), [200, 0, 0]);
        assert_eq!(canvas.pixel(15, 15), Some([200, 0, 0]));
        assert_eq!(canvas.pixel(35, 15), Some(BLACK));
        canvas.disc([70.0, 70.0], 10.0, [0, 200, 0]);
        assert_eq!(canvas.pixel(70, 70), Some([0, 200, 0]));
        assert_eq!(canvas.pixel(70, 85), Some(BLACK));
        canvas.arrow([10.0, 50.0], [60.0, 50.0], 2.0, WHITE);
        // The head is wider than the shaft.
        assert_eq!(canvas.pixel(48, 54), Some(WHITE));
        assert_eq!(canvas.pixel(25, 54), Some(BLACK));
        assert_eq!(canvas.to_rgb().len(), 100 * 100 * 3);
    }

    #[test]
    fn a_zero_sized_canvas_is_an_error() {
        assert!(matches!(
            Canvas::new(0, 10, BLACK),
            Err(DrawError::Size {
                width: 0,
                height: 10
            })
        ));
    }

    #[test]
    fn blit_scales_and_clips() {
        let mut canvas = Canvas::new(10, 10, BLACK).expect("canvas");
        let rgb = [1, 2, 3, 4, 5, 6];
        canvas.blit(8, 0, [2, 1], &rgb, 2);
        assert_eq!(canvas.pixel(8, 1), Some([1, 2, 3]));
        assert_eq!(canvas.pixel(9, 0), Some([1, 2, 3]));
        assert_eq!(canvas.pixel(7, 0), Some(BLACK));
    }

    #[test]
    fn labels_do_not_overlap_and_stay_in_bounds() {
        let mut placer = LabelPlacer::new(Area::new(0.0, 0.0, 100.0, 100.0));
        let target = Area::new(10.0, 5.0, 30.0, 30.0);
        let size = [20.0, 10.0];
        let mut placed = Vec::new();
        for _ in 0..5 {
            let p = placer
                .place(size, &LabelPlacer::around(target, size))
                .expect("a free place");
            placed.push(Area::new(p[0], p[1], size[0], size[1]));
        }
        assert_eq!(placed[0], Area::new(10.0, 5.0, 20.0, 10.0));
        // "Above" leaves the bounds, so the second goes below.
        assert_eq!(placed[1].y, 35.0);
        for (i, a) in placed.iter().enumerate() {
            assert!(Area::new(0.0, 0.0, 100.0, 100.0).contains(a));
            for b in &placed[i + 1..] {
                assert!(!a.overlaps(b), "{a:?} {b:?}");
            }
        }
        let mut full = LabelPlacer::new(Area::new(0.0, 0.0, 10.0, 10.0));
        assert_eq!(full.place([20.0, 5.0], &[[0.0, 0.0]]), None);
    }

    #[test]
    fn a_key_wraps_and_reports_its_height() {
        let entries = [
            (Swatch::Fill([255, 0, 0]), "occupied"),
            (Swatch::Line([0, 255, 0]), "path"),
            (Swatch::Cross([0, 0, 255]), "goal"),
        ];
        let one_line = colour_key_height(1000.0, &entries, 12.0);
        let wrapped = colour_key_height(60.0, &entries, 12.0);
        assert!(wrapped > 2.5 * one_line, "{one_line} {wrapped}");
        let mut canvas = Canvas::new(300, 40, BLACK).expect("canvas");
        let area = colour_key(&mut canvas, [2.0, 2.0], 296.0, &entries, 12.0, WHITE);
        assert!((area.h - one_line).abs() < 1.0, "{area:?} {one_line}");
        assert_eq!(canvas.pixel(8, 8), Some([255, 0, 0]));
    }

    #[test]
    fn colour_bar_runs_from_low_to_high() {
        let mut canvas = Canvas::new(120, 40, BLACK).expect("canvas");
        let bar = Area::new(10.0, 5.0, 100.0, 8.0);
        colour_bar(&mut canvas, bar, colormap, ["0", "64 px"], 10.0, WHITE);
        assert_eq!(canvas.pixel(11, 9), Some(colormap(0.01)));
        assert_eq!(canvas.pixel(108, 9), Some(colormap(0.99)));
    }

    #[test]
    fn scale_bar_is_one_metre_long() {
        let mut canvas = Canvas::new(200, 30, BLACK).expect("canvas");
        scale_bar(&mut canvas, [10.0, 5.0], 100.0, 12.0, WHITE);
        // The bar runs along y = 11 from x = 10 to 110, with ticks up to y = 5 at its ends.
        assert_eq!(canvas.pixel(12, 11), Some(WHITE));
        assert_eq!(canvas.pixel(108, 11), Some(WHITE));
        assert_eq!(canvas.pixel(110, 7), Some(WHITE));
        assert_eq!(canvas.pixel(60, 7), Some(BLACK));
        assert_eq!(canvas.pixel(60, 20), Some(BLACK));
    }
}
