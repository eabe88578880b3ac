//! The frame picture of `stereonav process --picture` and the demo: the left image, the
//! disparity, the floor suppressed (eq. 6), the clusters with their distances, and, when
//! the frame has a map, the map and the diffusion field (eq. 8–10) with the path, seen from
//! above. Each panel has a title above it and a colour key (or colour bar) below it.

use crate::draw::{
    Area, Canvas, DrawError, LabelPlacer, Rgb, Swatch, colormap, colour_bar, colour_key,
    label_area, palette, scale_bar, text_size,
};
use std::borrow::Cow;
use stereonav_pipeline::FrameOutput;
use stereonav_pipeline::floor::{PixelClass, TextureGap};
use stereonav_pipeline::image::GrayImage;
use stereonav_pipeline::map::{OCCUPIED_THRESHOLD, OccupancyGrid, UNKNOWN};
use stereonav_pipeline::plan::{Plan, PlanStatus, Window};
use stereonav_pipeline::segment::{Cluster, ClusterKind, label::CLUSTER_BASE};
use stereonav_pipeline::stereo::DisparityImage;

/// Height of the strip above each panel that holds its title, pixels.
const TITLE_H: u32 = 20;
/// Height of the strip below each image panel that holds its key: two lines of key text.
const KEY_H: u32 = 36;
/// Width of the column beside the map panels that holds their keys, pixels.
const KEY_COLUMN_W: u32 = 140;
/// Gap between the map and the edge of its column or its key, pixels.
const GAP: u32 = 8;
const TITLE_PX: f32 = 14.0;
const KEY_PX: f32 = 12.0;
const LABEL_PX: f32 = 12.0;
/// A key width narrower than any entry: the map keys list one entry per line.
const ONE_PER_LINE: f32 = 1.0;

const BACKGROUND: Rgb = [0, 0, 0];
const TITLE: Rgb = [255, 255, 255];
const KEY_TEXT: Rgb = [215, 215, 215];
const NO_DATA: Rgb = [0, 0, 0];
const DROP: Rgb = [255, 0, 255];
const FLOOR: Rgb = [20, 40, 20];
const IGNORED: Rgb = [45, 45, 45];
const TEXTURE_GAP: Rgb = [255, 255, 0];
const OCCUPIED: Rgb = [20, 20, 20];
const INFLATED: Rgb = [200, 120, 120];
const UNKNOWN_CELL: Rgb = [110, 110, 110];
const FREE: Rgb = [235, 235, 235];
const ROBOT: Rgb = [0, 110, 255];
const PATH: Rgb = [0, 170, 0];
const GOAL: Rgb = [230, 30, 30];
/// The robot's arrow on the map: from this far behind the robot to this far ahead, metres.
const ROBOT_ARROW_M: [f64; 2] = [-0.15, 0.3];

/// The picture of one frame. `goal` is the goal the frame was planned to (ground frame,
/// metres), marked on the map; `max_disparity` is the colour bar's top, pixels.
pub fn demo_picture(
    left: &GrayImage,
    frame: &FrameOutput<'_>,
    max_disparity: u32,
    goal: Option<[f64; 2]>,
) -> Result<Canvas, DrawError> {
    picture(
        left,
        &FrameParts::of(frame),
        max_disparity,
        goal,
        Panels::All,
    )
}

/// Which panels a frame picture has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Panels {
    /// Two rows: left image, disparity and map; floor suppressed, clusters and the
    /// diffusion field (`process --picture`, the demo, `replay --out-dir`).
    All,
    /// One row, what a live view needs: the clusters with their distances on the left
    /// image, the disparity, the map with the path, the goal and the robot (the web
    /// console: half the drawing and encoding of [`Panels::All`]).
    Live,
}

/// What the frame picture draws: a frame's output as it is ([`FrameParts::of`]) or a copy
/// of it ([`FrameCopy::parts`]).
#[derive(Debug)]
pub struct FrameParts<'a> {
    pub disparity: &'a DisparityImage,
    pub classes: Option<&'a [PixelClass]>,
    pub clusters: &'a [Cluster],
    /// Per-pixel labels (see [`stereonav_pipeline::segment::label`]).
    pub labels: &'a [u16],
    pub gaps: &'a [TextureGap],
    pub map: Option<&'a OccupancyGrid>,
    pub path: Option<&'a Plan>,
    /// The planner's inflated obstacles, row-major over the map.
    pub blocked: Option<&'a [bool]>,
    /// The planner's diffusion window and ln u over it (see
    /// [`stereonav_pipeline::plan::Planner::last_field`]).
    pub field: Option<(Window, Cow<'a, [f64]>)>,
}

impl<'a> FrameParts<'a> {
    pub fn of(frame: &'a FrameOutput<'_>) -> Self {
        Self {
            disparity: frame.disparity,
            classes: frame.classes,
            clusters: frame.clusters,
            labels: frame.labels,
            gaps: frame.gaps,
            map: frame.map,
            path: frame.path.as_ref(),
            blocked: frame.planner.map(|p| p.blocked()),
            field: frame
                .planner
                .and_then(|p| p.last_field())
                .map(|(w, f)| (w, Cow::Owned(f))),
        }
    }
}

/// A frame's picture parts, copied (the pipeline's buffers are reused by the next frame)
/// and the image ones taken at every `step`-th pixel: drawn after the frame's answer, at
/// a fraction of the cost (the web console's pictures, see [`crate::console`]).
#[derive(Debug)]
pub struct FrameCopy {
    pub left: GrayImage,
    disparity: DisparityImage,
    classes: Option<Vec<PixelClass>>,
    labels: Vec<u16>,
    clusters: Vec<Cluster>,
    gaps: Vec<TextureGap>,
    map: Option<OccupancyGrid>,
    path: Option<Plan>,
    blocked: Option<Vec<bool>>,
    field: Option<(Window, Vec<f64>)>,
}

impl FrameCopy {
    /// The parts of `frame` (whose left image is `left`) every `step` pixels (1: all) that
    /// `panels` draw (the floor classes and the field only for [`Panels::All`]).
    pub fn of(
        left: &GrayImage,
        frame: &FrameOutput<'_>,
        step: u32,
        panels: Panels,
    ) -> Result<Self, DrawError> {
        let all = panels == Panels::All;
        let step = step.max(1);
        let (w, h) = (frame.disparity.width(), frame.disparity.height());
        let misfit = |what| DrawError::Parts {
            what,
            width: w,
            height: h,
        };
        let n_full = (w * h) as usize;
        if (left.width(), left.height()) != (w, h) {
            return Err(misfit("left image"));
        }
        if frame.labels.len() != n_full || frame.classes.is_some_and(|c| c.len() != n_full) {
            return Err(misfit("labels"));
        }
        let (sw, sh) = (w.div_ceil(step), h.div_ceil(step));
        let sample = |i: usize| {
            let (x, y) = ((i as u32 % sw) * step, (i as u32 / sw) * step);
            (y * w + x) as usize
        };
        let n = (sw * sh) as usize;
        let pixels = left.pixels();
        let left = GrayImage::from_vec(sw, sh, (0..n).map(|i| pixels[sample(i)]).collect())
            .map_err(|_| misfit("left image"))?;
        let values = frame.disparity.values();
        let disparity =
            DisparityImage::from_vec(sw, sh, (0..n).map(|i| values[sample(i)]).collect())
                .ok_or_else(|| misfit("disparity"))?;
        let shrink = |b: [u32; 4]| b.map(|v| v / step);
        Ok(Self {
            left,
            disparity,
            classes: frame
                .classes
                .filter(|_| all)
                .map(|c| (0..n).map(|i| c[sample(i)]).collect()),
            labels: (0..n).map(|i| frame.labels[sample(i)]).collect(),
            clusters: frame
                .clusters
                .iter()
                .map(|k| Cluster {
                    bbox_px: shrink(k.bbox_px),
                    ..k.clone()
                })
                .collect(),
            gaps: frame
                .gaps
                .iter()
                .map(|g| TextureGap {
                    bbox_px: shrink(g.bbox_px),
                    ..g.clone()
                })
                .collect(),
            map: frame.map.cloned(),
            path: frame.path.clone(),
            blocked: frame.planner.map(|p| p.blocked().to_vec()),
            field: frame.planner.filter(|_| all).and_then(|p| p.last_field()),
        })
    }

    pub fn parts(&self) -> FrameParts<'_> {
        FrameParts {
            disparity: &self.disparity,
            classes: self.classes.as_deref(),
            clusters: &self.clusters,
            labels: &self.labels,
            gaps: &self.gaps,
            map: self.map.as_ref(),
            path: self.path.as_ref(),
            blocked: self.blocked.as_deref(),
            field: self
                .field
                .as_ref()
                .map(|(w, f)| (*w, Cow::Borrowed(f.as_slice()))),
        }
    }
}

/// The picture of a frame's parts (see [`demo_picture`]).
pub fn picture(
    left: &GrayImage,
    frame: &FrameParts<'_>,
    max_disparity: u32,
    goal: Option<[f64; 2]>,
    panels: Panels,
) -> Result<Canvas, DrawError> {
    let (w, h) = (left.width(), left.height());
    let cell_h = TITLE_H + h + KEY_H;
    let map_layout = frame.map.map(|map| MapLayout::new(map, 2 * w, h));
    let width = 2 * w + map_layout.as_ref().map_or(0, MapLayout::column_width);
    let rows = if panels == Panels::All { 2 } else { 1 };
    let mut canvas = Canvas::new(width, rows * cell_h, BACKGROUND)?;
    let grey: Vec<u8> = left.to_u8().iter().flat_map(|&g| [g, g, g]).collect();
    let panel = |column: u32, row: u32| [column * w, row * cell_h];
    let map_view = map_layout.zip(frame.map).map(|(layout, map)| MapView {
        layout,
        map,
        frame,
        goal,
        blocked: frame.blocked,
    });
    match panels {
        Panels::Live => {
            clusters_panel(&mut canvas, panel(0, 0), [w, h], frame, &grey);
            disparity_panel(&mut canvas, panel(1, 0), frame, max_disparity);
            if let Some(view) = &map_view {
                view.occupancy_panel(&mut canvas, [0, 0]);
            }
        }
        Panels::All => {
            left_panel(&mut canvas, panel(0, 0), [w, h], &grey);
            disparity_panel(&mut canvas, panel(1, 0), frame, max_disparity);
            suppressed_panel(&mut canvas, panel(0, 1), frame, max_disparity);
            clusters_panel(&mut canvas, panel(1, 1), [w, h], frame, &grey);
            if let Some(view) = &map_view {
                view.occupancy_panel(&mut canvas, [0, 0]);
                view.field_panel(&mut canvas, [0, cell_h]);
            }
        }
    }
    Ok(canvas)
}

fn title(canvas: &mut Canvas, [x, y]: [u32; 2], text: &str) {
    canvas.text([x as f32 + 6.0, y as f32 + 2.0], text, TITLE_PX, TITLE);
}

/// The top-left corner of a panel's key strip.
fn key_corner([x, y]: [u32; 2], h: u32) -> [f32; 2] {
    [x as f32 + 6.0, (y + TITLE_H + h) as f32 + 4.0]
}

/// A colour key in the strip below a `w`×`h` image panel.
fn panel_key(canvas: &mut Canvas, at: [u32; 2], [w, h]: [u32; 2], entries: &[(Swatch, &str)]) {
    colour_key(
        canvas,
        key_corner(at, h),
        w as f32 - 12.0,
        entries,
        KEY_PX,
        KEY_TEXT,
    );
}

fn left_panel(canvas: &mut Canvas, at: [u32; 2], [w, h]: [u32; 2], grey: &[u8]) {
    title(canvas, at, "Left image");
    canvas.blit(
        i64::from(at[0]),
        i64::from(at[1] + TITLE_H),
        [w, h],
        grey,
        1,
    );
    canvas.text(
        key_corner(at, h),
        &format!("rectified, {w}×{h} px"),
        KEY_PX,
        KEY_TEXT,
    );
}

pub(crate) fn disparity_colour(d: f32, dmax: f64) -> Rgb {
    if d < 0.0 {
        NO_DATA
    } else {
        colormap(f64::from(d) / dmax)
    }
}

fn disparity_panel(canvas: &mut Canvas, at: [u32; 2], frame: &FrameParts<'_>, max: u32) {
    let disparity = frame.disparity;
    let (w, h) = (disparity.width(), disparity.height());
    let dmax = f64::from(max.max(1));
    let rgb: Vec<u8> = disparity
        .values()
        .iter()
        .flat_map(|&d| disparity_colour(d, dmax))
        .collect();
    title(canvas, at, "Disparity");
    canvas.blit(
        i64::from(at[0]),
        i64::from(at[1] + TITLE_H),
        [w, h],
        &rgb,
        1,
    );
    let [x, y] = key_corner(at, h);
    let bar_w = (w as f32 * 0.55).max(40.0);
    let bar = Area::new(x, y, bar_w, 8.0);
    colour_bar(
        canvas,
        bar,
        colormap,
        ["0 px", &format!("{max} px")],
        KEY_PX,
        KEY_TEXT,
    );
    colour_key(
        canvas,
        [x + bar_w + 12.0, y],
        w as f32 - bar_w - 24.0,
        &[(Swatch::Fill(NO_DATA), "no match")],
        KEY_PX,
        KEY_TEXT,
    );
}

fn suppressed_panel(canvas: &mut Canvas, at: [u32; 2], frame: &FrameParts<'_>, max: u32) {
    let disparity = frame.disparity;
    let (w, h) = (disparity.width(), disparity.height());
    let dmax = f64::from(max.max(1));
    // What remains after removing the floor (region III) and what lies beyond it (I),
    // coloured by disparity; negative obstacles (drops) in magenta.
    let rgb: Vec<u8> = match frame.classes {
        Some(classes) => classes
            .iter()
            .zip(disparity.values())
            .flat_map(|(c, &d)| match c {
                PixelClass::Positive => disparity_colour(d, dmax),
                PixelClass::Negative => DROP,
                PixelClass::Floor => FLOOR,
                PixelClass::Ignored => IGNORED,
                PixelClass::NoData => NO_DATA,
            })
            .collect(),
        None => vec![0; (w * h * 3) as usize],
    };
    title(canvas, at, "Floor suppressed");
    canvas.blit(
        i64::from(at[0]),
        i64::from(at[1] + TITLE_H),
        [w, h],
        &rgb,
        1,
    );
    if frame.classes.is_none() {
        let image = Area::new(at[0] as f32, (at[1] + TITLE_H) as f32, w as f32, h as f32);
        canvas.centred_text(image, "no floor found", TITLE_PX, TITLE);
    }
    panel_key(
        canvas,
        at,
        [w, h],
        &[
            (Swatch::Fill(colormap(0.3)), "obstacle (by disparity)"),
            (Swatch::Fill(DROP), "drop"),
            (Swatch::Fill(FLOOR), "floor"),
            (Swatch::Fill(IGNORED), "ignored"),
            (Swatch::Fill(NO_DATA), "no data"),
        ],
    );
}

fn clusters_panel(
    canvas: &mut Canvas,
    at: [u32; 2],
    [w, h]: [u32; 2],
    frame: &FrameParts<'_>,
    grey: &[u8],
) {
    // The image dimmed, each cluster's pixels tinted with its colour.
    let rgb: Vec<u8> = grey
        .chunks_exact(3)
        .zip(frame.labels)
        .flat_map(|(g, &l)| {
            let mix = |a: u8, b: u8| ((u16::from(a) + u16::from(b)) / 2) as u8;
            if l >= CLUSTER_BASE {
                let c = palette(usize::from(l - CLUSTER_BASE));
                [mix(g[0], c[0]), mix(g[1], c[1]), mix(g[2], c[2])]
            } else {
                [g[0] / 2, g[1] / 2, g[2] / 2]
            }
        })
        .collect();
    title(canvas, at, "Clusters");
    let (ox, oy) = (at[0] as f32, (at[1] + TITLE_H) as f32);
    canvas.blit(ox as i64, oy as i64, [w, h], &rgb, 1);
    let mut boxes = Vec::new();
    for k in frame.clusters {
        let [u0, v0, u1, v1] = k.bbox_px.map(|v| v as f32);
        let text = match k.kind {
            ClusterKind::Positive => format!("{:.2} m", k.nearest_m),
            ClusterKind::Negative => format!("drop {:.2} m", k.nearest_m),
        };
        let area = Area::new(ox + u0, oy + v0, u1 - u0 + 1.0, v1 - v0 + 1.0);
        boxes.push((area, palette(k.id as usize), text, k.nearest_m));
    }
    for g in frame.gaps {
        let [u0, v0, u1, v1] = g.bbox_px.map(|v| v as f32);
        let area = Area::new(ox + u0, oy + v0, u1 - u0 + 1.0, v1 - v0 + 1.0);
        boxes.push((area, TEXTURE_GAP, "texture gap".to_owned(), f64::INFINITY));
    }
    for (area, colour, _, _) in &boxes {
        canvas.stroke_rect(*area, *colour, 2.0);
    }
    // The nearest obstacles get the best places for their labels.
    boxes.sort_by(|a, b| a.3.total_cmp(&b.3));
    let mut placer = LabelPlacer::new(Area::new(ox, oy, w as f32, h as f32));
    for (area, colour, text, _) in &boxes {
        let size = label_area([0.0, 0.0], text, LABEL_PX);
        let size = [size.w, size.h];
        if let Some(p) = placer.place(size, &LabelPlacer::around(*area, size)) {
            canvas.label(p, text, LABEL_PX, *colour, BACKGROUND);
        }
    }
    panel_key(
        canvas,
        at,
        [w, h],
        &[
            (Swatch::Outline(palette(0)), "obstacle: nearest distance"),
            (Swatch::Outline(TEXTURE_GAP), "texture gap"),
        ],
    );
}

/// Where the map panels go: the map's cells `scale` pixels square, x forward up and y left
/// to the left (seen from above), the key column to its right.
#[derive(Debug, Clone, Copy)]
struct MapLayout {
    x0: u32,
    scale: u32,
    /// Map cells: columns (x) and rows (y).
    cells: [u32; 2],
}

impl MapLayout {
    fn new(map: &OccupancyGrid, x0: u32, panel_h: u32) -> Self {
        let cells = [map.width.max(1), map.height.max(1)];
        let scale = (panel_h / cells[0].max(cells[1])).max(1);
        Self { x0, scale, cells }
    }

    /// The map's size on the picture: rows across, columns up.
    fn map_px(&self) -> [u32; 2] {
        [self.cells[1] * self.scale, self.cells[0] * self.scale]
    }

    /// The size of [`map_rgb`]'s buffer: one pixel per cell, rows across, columns up.
    fn rgb_size(&self) -> [u32; 2] {
        [self.cells[1], self.cells[0]]
    }

    fn column_width(&self) -> u32 {
        GAP + self.map_px()[0] + GAP + KEY_COLUMN_W
    }

    /// The top-left corner of the map within a panel whose top-left is `at`.
    fn map_corner(&self, at: [u32; 2]) -> [f32; 2] {
        [(self.x0 + at[0] + GAP) as f32, (at[1] + TITLE_H) as f32]
    }

    fn key_x(&self) -> f32 {
        (self.x0 + GAP + self.map_px()[0] + GAP) as f32
    }

    /// The picture point of ground point (x, y), metres, on the map panel at `at`.
    fn ground_px(&self, map: &OccupancyGrid, at: [u32; 2], [x, y]: [f64; 2]) -> [f32; 2] {
        let [mx, my] = self.map_corner(at);
        let c = (x - map.origin_m[0]) / map.resolution_m;
        let r = (y - map.origin_m[1]) / map.resolution_m;
        let s = f64::from(self.scale);
        [
            mx + ((f64::from(self.cells[1]) - r) * s) as f32,
            my + ((f64::from(self.cells[0]) - c) * s) as f32,
        ]
    }

    fn px_per_m(&self, map: &OccupancyGrid) -> f32 {
        (f64::from(self.scale) / map.resolution_m) as f32
    }

    /// Where the goal is marked: on the map, or at its edge when it lies outside; the
    /// flag says whether it lies outside.
    fn goal_px(&self, map: &OccupancyGrid, at: [u32; 2], goal: [f64; 2]) -> ([f32; 2], bool) {
        let p = self.ground_px(map, at, goal);
        let [mx, my] = self.map_corner(at);
        let [mw, mh] = self.map_px().map(|v| v as f32);
        let clamped = [p[0].clamp(mx, mx + mw), p[1].clamp(my, my + mh)];
        (clamped, clamped != p)
    }
}

/// The map's cells as RGB, rows across (y left to the left) and columns up (x forward up),
/// each colour from `colour(c, r, occupancy)`.
fn map_rgb(map: &OccupancyGrid, colour: impl Fn(u32, u32, i8) -> Rgb) -> Vec<u8> {
    let (cw, ch) = (map.width, map.height);
    let mut rgb = Vec::with_capacity((cw * ch * 3) as usize);
    for c in (0..cw).rev() {
        for r in (0..ch).rev() {
            rgb.extend_from_slice(&colour(c, r, map.get(c, r)));
        }
    }
    rgb
}

fn cell_colour(v: i8, inflated: bool) -> Rgb {
    if v >= OCCUPIED_THRESHOLD {
        OCCUPIED
    } else if inflated {
        INFLATED
    } else if v == UNKNOWN {
        UNKNOWN_CELL
    } else {
        FREE
    }
}

/// What both map panels draw from: the map, where it goes, the planner's inflated cells,
/// the path and the goal.
struct MapView<'a, 'f> {
    layout: MapLayout,
    map: &'a OccupancyGrid,
    frame: &'a FrameParts<'f>,
    goal: Option<[f64; 2]>,
    blocked: Option<&'a [bool]>,
}

impl MapView<'_, '_> {
    /// A cell's colour: occupied, inflated by the robot's radius, unknown or free.
    fn cell(&self, c: u32, r: u32, v: i8) -> Rgb {
        let i = (r * self.map.width + c) as usize;
        cell_colour(v, self.blocked.is_some_and(|b| b.get(i) == Some(&true)))
    }

    /// The panel's title and its cells; the map's box on the picture.
    fn cells(&self, canvas: &mut Canvas, at: [u32; 2], name: &str, rgb: &[u8]) -> Area {
        let layout = &self.layout;
        title(canvas, [layout.x0 + at[0], at[1]], name);
        let [mx, my] = layout.map_corner(at);
        canvas.blit(mx as i64, my as i64, layout.rgb_size(), rgb, layout.scale);
        let [mw, mh] = layout.map_px();
        Area::new(mx, my, mw as f32, mh as f32)
    }

    /// The robot's arrow, the path and the goal; whether the goal is off the map.
    fn marks(&self, canvas: &mut Canvas, at: [u32; 2]) -> bool {
        let to_px = |p: [f64; 2]| self.layout.ground_px(self.map, at, p);
        if let Some(path) = self.frame.path {
            let points: Vec<[f32; 2]> = path.waypoints_m.iter().map(|&p| to_px(p)).collect();
            canvas.polyline(&points, 2.5, PATH);
        }
        let tail = to_px([ROBOT_ARROW_M[0], 0.0]);
        let head = to_px([ROBOT_ARROW_M[1], 0.0]);
        let head = [head[0], head[1].min(tail[1] - 12.0)];
        canvas.arrow(tail, head, 3.0, ROBOT);
        let Some(goal) = self.goal else { return false };
        let (p, outside) = self.layout.goal_px(self.map, at, goal);
        canvas.cross(p, 6.0, 3.0, GOAL);
        outside
    }

    /// The map with its key and a 1 m scale bar.
    fn occupancy_panel(&self, canvas: &mut Canvas, at: [u32; 2]) {
        let rgb = map_rgb(self.map, |c, r, v| self.cell(c, r, v));
        let area = self.cells(canvas, at, "Map, seen from above", &rgb);
        let outside = self.marks(canvas, at);
        let mut entries = vec![
            (Swatch::Fill(OCCUPIED), "occupied"),
            (Swatch::Fill(INFLATED), "inflated by the robot"),
            (Swatch::Fill(UNKNOWN_CELL), "unknown"),
            (Swatch::Fill(FREE), "free"),
            (Swatch::Arrow(ROBOT), "robot, x forward"),
            (Swatch::Line(PATH), "path"),
        ];
        if self.goal.is_some() {
            let words = if outside {
                "goal (off the map)"
            } else {
                "goal"
            };
            entries.push((Swatch::Cross(GOAL), words));
        }
        let x = self.layout.key_x();
        let key = colour_key(
            canvas,
            [x, area.y],
            ONE_PER_LINE,
            &entries,
            KEY_PX,
            KEY_TEXT,
        );
        let px_per_m = self.layout.px_per_m(self.map);
        // A metre longer than the key column is not drawn.
        if px_per_m <= KEY_COLUMN_W as f32 - 44.0 {
            scale_bar(canvas, [x, key.bottom() + 10.0], px_per_m, KEY_PX, KEY_TEXT);
        }
    }

    /// The diffusion field's cells (ln u over the planner's window), else the map's.
    fn field_rgb(&self) -> Vec<u8> {
        let field = self.frame.field.as_ref();
        let (lo, hi) = field.as_ref().map_or((0.0, 0.0), |(_, f)| {
            f.iter()
                .filter(|v| v.is_finite())
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                    (a.min(v), b.max(v))
                })
        });
        map_rgb(self.map, |c, r, v| {
            let base = self.cell(c, r, v);
            let Some((win, f)) = field.as_ref() else {
                return base;
            };
            if c < win.c0 || c >= win.c1 || r < win.r0 || r >= win.r1 || hi <= lo {
                return base;
            }
            let k = ((r - win.r0) * (win.c1 - win.c0) + (c - win.c0)) as usize;
            match f.get(k) {
                Some(u) if u.is_finite() => colormap((u - lo) / (hi - lo)),
                _ => base,
            }
        })
    }

    /// The diffusion field with the path, its colour bar and key; or why there is none.
    fn field_panel(&self, canvas: &mut Canvas, at: [u32; 2]) {
        let area = self.cells(canvas, at, "Diffusion field and path", &self.field_rgb());
        self.marks(canvas, at);
        if let Some(reason) = no_field_reason(self.frame, self.goal) {
            let [tw, th] = text_size(reason, TITLE_PX);
            let corner = [
                area.x + (area.w - tw) / 2.0 - 2.0,
                area.y + (area.h - th) / 2.0 - 2.0,
            ];
            canvas.label(corner, reason, TITLE_PX, TITLE, BACKGROUND);
        }
        let my = area.y;
        let key_w = KEY_COLUMN_W as f32 - 4.0;
        let x = self.layout.key_x();
        let text = canvas.text([x, my], "ln u (eq. 8)", KEY_PX, KEY_TEXT);
        let bar = Area::new(x, text.bottom() + 2.0, key_w - 8.0, 8.0);
        let bar = colour_bar(
            canvas,
            bar,
            colormap,
            ["low", "high: goal"],
            KEY_PX,
            KEY_TEXT,
        );
        colour_key(
            canvas,
            [x, bar.bottom() + 8.0],
            ONE_PER_LINE,
            &[
                (Swatch::Arrow(ROBOT), "robot"),
                (Swatch::Line(PATH), "path"),
                (Swatch::Cross(GOAL), "goal"),
            ],
            KEY_PX,
            KEY_TEXT,
        );
    }
}

/// What the diffusion panel says when it has no field to show.
fn no_field_reason(frame: &FrameParts<'_>, goal: Option<[f64; 2]>) -> Option<&'static str> {
    if goal.is_none() {
        return Some("no goal");
    }
    match frame.path.map(|p| p.status) {
        None => Some("not planned"),
        Some(PlanStatus::StartBlocked) => Some("no path: the start is blocked"),
        Some(PlanStatus::GoalBlocked) => Some("no path: the goal is blocked"),
        Some(PlanStatus::GoalOutside) => Some("no path: the goal is off the map"),
        Some(PlanStatus::NoPath) => Some("no path"),
        Some(PlanStatus::Found | PlanStatus::TowardGoal) => None,
    }
}
