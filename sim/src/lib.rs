//! Synthetic rectified stereo scenes with ground truth, for tests, the demo and the
//! simulated robot.
//!
//! A [`Scene`] (read from TOML, see the README's "Scene files") holds a camera, its mount on
//! the robot, the robot's pose in the world, and the world: a textured floor at z = 0,
//! boxes, walls, flat objects, drops and holes (floor lowered inside a rectangle) and
//! textureless floor patches. [`render`] ray-casts both rectified views with 2×2
//! super-sampling and returns the images with per-pixel ground truth (disparity and surface
//! labels) and the true obstacles in the robot's ground frame.
//!
//! World frame: x, y on the floor, z up, metres. Ground frame of the robot: origin on the
//! floor below the left camera, x forward, y left, z up (REP 103).

use serde::{Deserialize, Serialize};
use stereonav_pipeline::camera::{CameraModel, Mount, MountJson};
use stereonav_pipeline::image::GrayImage;

/// Errors of scene loading and rendering.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("scene {what} is not valid scene TOML: {message}")]
    Parse { what: String, message: String },
    #[error("scene field {field} = {value} is out of range: {expected}")]
    Invalid {
        field: String,
        value: f64,
        expected: &'static str,
    },
    #[error("scene camera")]
    Camera(#[from] stereonav_pipeline::camera::CameraError),
}

/// Camera intrinsics of a scene (the `[camera]` table).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SceneCamera {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub baseline_m: f64,
}

/// The robot's pose in the world (the `[robot]` table).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct RobotPose {
    pub x: f64,
    pub y: f64,
    #[serde(default)]
    pub yaw_deg: f64,
}

fn default_albedo() -> f64 {
    0.6
}

fn default_textured() -> bool {
    true
}

/// A box standing on the floor (`[[boxes]]`), also used for walls and flat objects.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BoxSpec {
    /// World x, y of the centre of the box's footprint, metres.
    pub center: [f64; 2],
    /// Length (along its x), width (along its y), height, metres.
    pub size: [f64; 3],
    #[serde(default)]
    pub yaw_deg: f64,
    /// Height of the box's bottom above the floor, metres (a table top floats).
    #[serde(default)]
    pub base_z: f64,
    #[serde(default = "default_albedo")]
    pub albedo: f64,
    #[serde(default = "default_textured")]
    pub textured: bool,
    /// A phantom: the simulated camera renders the box in its first `visible_frames` frames
    /// only, and the simulated base never collides with it (a passer-by, a reflection: an
    /// obstacle the service saw that is not there). `None`: a real box.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub visible_frames: Option<u32>,
}

impl BoxSpec {
    /// Whether the box is a phantom (see [`Self::visible_frames`]).
    pub fn is_phantom(&self) -> bool {
        self.visible_frames.is_some()
    }
}

/// A wall from one floor point to another (`[[walls]]`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct WallSpec {
    pub from: [f64; 2],
    pub to: [f64; 2],
    pub height: f64,
    #[serde(default = "default_wall_thickness")]
    pub thickness: f64,
    #[serde(default = "default_albedo")]
    pub albedo: f64,
    #[serde(default = "default_textured")]
    pub textured: bool,
}

fn default_wall_thickness() -> f64 {
    0.1
}

/// A flat object lying on the floor, like a newspaper (`[[flats]]`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FlatSpec {
    pub center: [f64; 2],
    /// Length and width, metres.
    pub size: [f64; 2],
    #[serde(default)]
    pub yaw_deg: f64,
    /// Thickness, metres.
    #[serde(default = "default_flat_thickness")]
    pub thickness: f64,
    #[serde(default = "default_flat_albedo")]
    pub albedo: f64,
}

fn default_flat_thickness() -> f64 {
    0.004
}

fn default_flat_albedo() -> f64 {
    0.8
}

/// A rectangle of floor lowered by `depth` (`[[drops]]`): a stair going down when it is
/// large, a hole when small.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DropSpec {
    pub min: [f64; 2],
    pub max: [f64; 2],
    pub depth: f64,
}

/// A floor patch of uniform brightness, no texture (`[[textureless]]`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PatchSpec {
    pub min: [f64; 2],
    pub max: [f64; 2],
    #[serde(default = "default_flat_albedo")]
    pub albedo: f64,
}

fn default_noise() -> f64 {
    1.0
}

fn default_texture_scale() -> f64 {
    0.015
}

fn default_floor_albedo() -> f64 {
    0.5
}

/// A scene: camera, mount, robot pose and world.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    pub camera: SceneCamera,
    /// The true mount used to render.
    pub mount: MountJson,
    /// The mount written into the camera model handed to the pipeline as nominal; absent
    /// means the true mount. Set it off the true one to test re-calibration.
    #[serde(default)]
    pub nominal_mount: Option<MountJson>,
    #[serde(default)]
    pub robot: RobotPose,
    /// Image noise, standard deviation in 8-bit grey levels.
    #[serde(default = "default_noise")]
    pub noise: f64,
    /// Seed of the textures and noise.
    #[serde(default)]
    pub seed: u64,
    /// Feature size of the floor texture, metres.
    #[serde(default = "default_texture_scale")]
    pub texture_scale_m: f64,
    #[serde(default = "default_floor_albedo")]
    pub floor_albedo: f64,
    #[serde(default)]
    pub boxes: Vec<BoxSpec>,
    #[serde(default)]
    pub walls: Vec<WallSpec>,
    #[serde(default)]
    pub flats: Vec<FlatSpec>,
    #[serde(default)]
    pub drops: Vec<DropSpec>,
    #[serde(default)]
    pub textureless: Vec<PatchSpec>,
}

/// What a ground-truth pixel sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Surface {
    /// Nothing (the ray leaves the world).
    Nothing,
    /// The floor at z = 0, a textureless patch included.
    Floor,
    /// A flat object on the floor (region III: not an obstacle).
    Flat(usize),
    /// Inside a drop or hole: its bottom or its inner walls (below the floor).
    Drop(usize),
    /// A box or wall, by index in [`Scene::solids`] order (boxes, then walls).
    Solid(usize),
}

/// Ground-truth label values of [`Rendered::labels`].
pub mod label {
    pub const NOTHING: u16 = 0;
    pub const FLOOR: u16 = 1;
    pub const FLAT: u16 = 2;
    pub const DROP: u16 = 3;
    /// Solid `i` has label `SOLID_BASE + i`.
    pub const SOLID_BASE: u16 = 10;
}

/// An axis-aligned box in the robot's ground frame, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundBox {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

/// A rendered stereo pair with ground truth.
#[derive(Debug, Clone)]
pub struct Rendered {
    pub left: GrayImage,
    pub right: GrayImage,
    /// True disparity of the left image, −1 where the ray hits nothing.
    pub disparity: Vec<f32>,
    /// Surface label per left pixel (see [`label`]).
    pub labels: Vec<u16>,
}

/// An oriented box in the world.
#[derive(Debug, Clone, Copy)]
struct Solid {
    centre: [f64; 3],
    half: [f64; 3],
    cos_yaw: f64,
    sin_yaw: f64,
    albedo: f64,
    textured: bool,
    surface: Surface,
}

impl Solid {
    fn new(
        center: [f64; 2],
        size: [f64; 3],
        base_z: f64,
        yaw_deg: f64,
        albedo: f64,
        textured: bool,
        surface: Surface,
    ) -> Self {
        let (s, c) = yaw_deg.to_radians().sin_cos();
        Self {
            centre: [center[0], center[1], base_z + size[2] / 2.0],
            half: [size[0] / 2.0, size[1] / 2.0, size[2] / 2.0],
            cos_yaw: c,
            sin_yaw: s,
            albedo,
            textured,
            surface,
        }
    }

    fn world_to_local(&self, p: [f64; 3]) -> [f64; 3] {
        let d = [
            p[0] - self.centre[0],
            p[1] - self.centre[1],
            p[2] - self.centre[2],
        ];
        [
            self.cos_yaw * d[0] + self.sin_yaw * d[1],
            -self.sin_yaw * d[0] + self.cos_yaw * d[1],
            d[2],
        ]
    }

    fn dir_to_local(&self, r: [f64; 3]) -> [f64; 3] {
        [
            self.cos_yaw * r[0] + self.sin_yaw * r[1],
            -self.sin_yaw * r[0] + self.cos_yaw * r[1],
            r[2],
        ]
    }

    /// Nearest entry of the ray, with the entered face's axis and the local hit point.
    fn hit(&self, o: [f64; 3], r: [f64; 3]) -> Option<(f64, usize, [f64; 3])> {
        let lo = self.world_to_local(o);
        let lr = self.dir_to_local(r);
        let (t_near, axis, _) = slab(
            lo,
            lr,
            [-self.half[0], -self.half[1], -self.half[2]],
            self.half,
        )?;
        if t_near <= 1e-9 {
            return None;
        }
        let p = [
            lo[0] + t_near * lr[0],
            lo[1] + t_near * lr[1],
            lo[2] + t_near * lr[2],
        ];
        Some((t_near, axis, p))
    }

    /// The solid's eight corners in the world.
    fn corners(&self) -> impl Iterator<Item = [f64; 3]> + '_ {
        (0..8).map(move |k| {
            let sign = |bit: usize| if k & bit == 0 { -1.0 } else { 1.0 };
            let l = [
                sign(1) * self.half[0],
                sign(2) * self.half[1],
                sign(4) * self.half[2],
            ];
            [
                self.centre[0] + self.cos_yaw * l[0] - self.sin_yaw * l[1],
                self.centre[1] + self.sin_yaw * l[0] + self.cos_yaw * l[1],
                self.centre[2] + l[2],
            ]
        })
    }

    /// The image rows (continuous, v) the solid can cover for a camera at `origin` with
    /// camera-to-world rotation `rot`: the span of its projected corners, or every row when
    /// a corner lies at or behind the camera's plane. Rows do not depend on the view of a
    /// rectified pair.
    fn rows_seen(&self, origin: [f64; 3], rot: &[[f64; 3]; 3], fy: f64, cy: f64) -> (f64, f64) {
        /// Corners closer to the camera's plane than this, metres, make the span unbounded.
        const NEAR_PLANE_M: f64 = 1e-3;
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for w in self.corners() {
            let d = [w[0] - origin[0], w[1] - origin[1], w[2] - origin[2]];
            // Camera frame: rotᵀ · d (y down, z forward).
            let y = rot[0][1] * d[0] + rot[1][1] * d[1] + rot[2][1] * d[2];
            let z = rot[0][2] * d[0] + rot[1][2] * d[1] + rot[2][2] * d[2];
            if z <= NEAR_PLANE_M {
                return (f64::NEG_INFINITY, f64::INFINITY);
            }
            let v = fy * y / z + cy;
            lo = lo.min(v);
            hi = hi.max(v);
        }
        (lo, hi)
    }

    fn ground_box(&self, to_ground: &dyn Fn([f64; 3]) -> [f64; 3]) -> GroundBox {
        let mut min = [f64::INFINITY; 3];
        let mut max = [f64::NEG_INFINITY; 3];
        for w in self.corners() {
            let g = to_ground(w);
            for k in 0..3 {
                min[k] = min[k].min(g[k]);
                max[k] = max[k].max(g[k]);
            }
        }
        GroundBox { min, max }
    }
}

/// Slab test: (t_near, entry axis, t_far) of a ray against an axis-aligned box.
fn slab(o: [f64; 3], r: [f64; 3], lo: [f64; 3], hi: [f64; 3]) -> Option<(f64, usize, f64)> {
    let mut t0 = f64::NEG_INFINITY;
    let mut t1 = f64::INFINITY;
    let mut axis = 0;
    for k in 0..3 {
        if r[k].abs() < 1e-12 {
            if o[k] < lo[k] || o[k] > hi[k] {
                return None;
            }
            continue;
        }
        let a = (lo[k] - o[k]) / r[k];
        let b = (hi[k] - o[k]) / r[k];
        let (near, far) = if a < b { (a, b) } else { (b, a) };
        if near > t0 {
            t0 = near;
            axis = k;
        }
        t1 = t1.min(far);
    }
    (t0 <= t1 && t1 > 0.0).then_some((t0, axis, t1))
}

/// A 64-bit mix (splitmix64 finaliser) for deterministic hashing.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn lattice(ix: i64, iy: i64, seed: u64) -> f64 {
    let h = mix((ix as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ mix((iy as u64) ^ seed));
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Smooth value noise in [0, 1].
fn value_noise(x: f64, y: f64, seed: u64) -> f64 {
    let (fx, fy) = (x.floor(), y.floor());
    let (tx, ty) = (x - fx, y - fy);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let (ix, iy) = (fx as i64, fy as i64);
    let a = lattice(ix, iy, seed);
    let b = lattice(ix + 1, iy, seed);
    let c = lattice(ix, iy + 1, seed);
    let d = lattice(ix + 1, iy + 1, seed);
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

/// Multi-octave texture in [0, 1] at surface coordinates (metres) with feature size `scale`.
fn texture(x: f64, y: f64, scale: f64, seed: u64) -> f64 {
    let (u, v) = (x / scale, y / scale);
    0.5 * value_noise(u, v, seed)
        + 0.3 * value_noise(u * 0.37, v * 0.37, seed ^ 0x55)
        + 0.2 * value_noise(u * 2.1, v * 2.1, seed ^ 0xaa)
}

/// Direction of the light, world frame (from the surface towards the light), unnormalised.
const LIGHT_DIR: [f64; 3] = [-0.4, 0.3, 1.0];
/// Share of light that reaches every surface regardless of its orientation.
const AMBIENT: f64 = 0.55;

impl Scene {
    /// Parses a scene from TOML text; `what` names the source in errors.
    pub fn from_toml(text: &str, what: &str) -> Result<Self, SimError> {
        let scene: Scene = toml::from_str(text).map_err(|e| SimError::Parse {
            what: what.to_owned(),
            message: e.to_string(),
        })?;
        scene.validate()?;
        Ok(scene)
    }

    /// The scene as TOML text.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_default()
    }

    fn validate(&self) -> Result<(), SimError> {
        let check = |field: &str, v: f64, ok: bool, expected: &'static str| {
            if v.is_finite() && ok {
                Ok(())
            } else {
                Err(SimError::Invalid {
                    field: field.to_owned(),
                    value: v,
                    expected,
                })
            }
        };
        check(
            "noise",
            self.noise,
            self.noise >= 0.0 && self.noise < 64.0,
            "0 to 64 grey levels",
        )?;
        check(
            "texture_scale_m",
            self.texture_scale_m,
            self.texture_scale_m > 1e-4,
            "above 0.0001 m",
        )?;
        for (i, b) in self.boxes.iter().enumerate() {
            for (k, &s) in b.size.iter().enumerate() {
                check(
                    &format!("boxes[{i}].size[{k}]"),
                    s,
                    s > 0.0,
                    "positive metres",
                )?;
            }
        }
        for (i, w) in self.walls.iter().enumerate() {
            check(
                &format!("walls[{i}].height"),
                w.height,
                w.height > 0.0,
                "positive metres",
            )?;
        }
        for (i, d) in self.drops.iter().enumerate() {
            check(
                &format!("drops[{i}].depth"),
                d.depth,
                d.depth > 0.0,
                "positive metres",
            )?;
        }
        self.camera_model()?;
        Ok(())
    }

    fn true_mount(&self) -> Mount {
        Mount::from_degrees(
            self.mount.pitch_deg,
            self.mount.height_m,
            self.mount.roll_deg,
        )
    }

    /// The true mount used for rendering.
    pub fn mount(&self) -> Mount {
        self.true_mount()
    }

    /// The camera model handed to the pipeline, with the nominal mount.
    pub fn camera_model(&self) -> Result<CameraModel, SimError> {
        let c = &self.camera;
        let nominal = self.nominal_mount.unwrap_or(self.mount);
        let cam = CameraModel {
            width: c.width,
            height: c.height,
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
            baseline_m: c.baseline_m,
            doffs_px: 0.0,
            max_disparity: None,
            mount: Some(Mount::from_degrees(
                nominal.pitch_deg,
                nominal.height_m,
                nominal.roll_deg,
            )),
        };
        cam.validate()?;
        Ok(cam)
    }

    /// Every box and wall as an oriented solid, boxes first, then walls, then flats.
    fn solids(&self) -> Vec<Solid> {
        let mut out = Vec::new();
        for b in &self.boxes {
            let i = out.len();
            out.push(Solid::new(
                b.center,
                b.size,
                b.base_z,
                b.yaw_deg,
                b.albedo,
                b.textured,
                Surface::Solid(i),
            ));
        }
        for w in &self.walls {
            let i = out.len();
            let (dx, dy) = (w.to[0] - w.from[0], w.to[1] - w.from[1]);
            let len = dx.hypot(dy).max(1e-6);
            out.push(Solid::new(
                [(w.from[0] + w.to[0]) / 2.0, (w.from[1] + w.to[1]) / 2.0],
                [len, w.thickness, w.height],
                0.0,
                dy.atan2(dx).to_degrees(),
                w.albedo,
                w.textured,
                Surface::Solid(i),
            ));
        }
        for (i, f) in self.flats.iter().enumerate() {
            out.push(Solid::new(
                f.center,
                [f.size[0], f.size[1], f.thickness],
                0.0,
                f.yaw_deg,
                f.albedo,
                true,
                Surface::Flat(i),
            ));
        }
        out
    }

    /// Camera pose in the world: centre of the left camera and rotation camera → world.
    fn camera_pose(&self) -> ([f64; 3], [[f64; 3]; 3]) {
        let m = self.true_mount();
        let (sp, cp) = m.pitch_rad.sin_cos();
        let (sr, cr) = m.roll_rad.sin_cos();
        let (sy, cy) = self.robot.yaw_deg.to_radians().sin_cos();
        let rz = [[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]];
        let ry = [[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]];
        let rx = [[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]];
        let r0 = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]];
        let r = mat_mul(&mat_mul(&mat_mul(&rz, &ry), &rx), &r0);
        ([self.robot.x, self.robot.y, m.height_m], r)
    }

    /// A world point in the robot's ground frame.
    pub fn world_to_ground(&self, w: [f64; 3]) -> [f64; 3] {
        let (sy, cy) = self.robot.yaw_deg.to_radians().sin_cos();
        let (dx, dy) = (w[0] - self.robot.x, w[1] - self.robot.y);
        [cy * dx + sy * dy, -sy * dx + cy * dy, w[2]]
    }

    /// Boxes and walls (not flats) as axis-aligned boxes in the robot's ground frame.
    pub fn obstacles_in_ground_frame(&self) -> Vec<GroundBox> {
        let f = |w: [f64; 3]| self.world_to_ground(w);
        self.solids()
            .iter()
            .filter(|s| matches!(s.surface, Surface::Solid(_)))
            .map(|s| s.ground_box(&f))
            .collect()
    }

    /// Drops and holes as rectangles in the robot's ground frame: (min, max) of x, y, and
    /// the depth.
    pub fn drops_in_ground_frame(&self) -> Vec<GroundBox> {
        self.drops
            .iter()
            .map(|d| {
                let corners = [
                    [d.min[0], d.min[1]],
                    [d.max[0], d.min[1]],
                    [d.min[0], d.max[1]],
                    [d.max[0], d.max[1]],
                ];
                let mut min = [f64::INFINITY, f64::INFINITY, -d.depth];
                let mut max = [f64::NEG_INFINITY, f64::NEG_INFINITY, 0.0];
                for c in corners {
                    let g = self.world_to_ground([c[0], c[1], 0.0]);
                    for k in 0..2 {
                        min[k] = min[k].min(g[k]);
                        max[k] = max[k].max(g[k]);
                    }
                }
                GroundBox { min, max }
            })
            .collect()
    }

    /// Traces one ray: distance along the unit ray, what it hit and the brightness there.
    fn trace(&self, solids: &[Solid], o: [f64; 3], r: [f64; 3]) -> (f64, Surface, f64) {
        let mut best_t = f64::INFINITY;
        let mut nearest = None;
        for s in solids {
            if let Some((t, axis, p)) = s.hit(o, r)
                && t < best_t
            {
                best_t = t;
                nearest = Some((s, axis, p));
            }
        }
        // Shaded once, for the nearest solid only.
        let best = match nearest {
            None => (Surface::Nothing, 0.0),
            Some((s, axis, p)) => {
                let (a, b) = match axis {
                    0 => (p[1], p[2]),
                    1 => (p[0], p[2]),
                    _ => (p[0], p[1]),
                };
                let seed =
                    self.seed ^ mix(s.centre[0].to_bits() ^ s.centre[1].to_bits().rotate_left(17));
                let tex = if s.textured {
                    0.35 + 0.9
                        * texture(a + 10.0 * axis as f64, b, self.texture_scale_m * 1.5, seed)
                } else {
                    1.0
                };
                // World normal of the entered face.
                let mut nl = [0.0; 3];
                nl[axis] = if p[axis] > 0.0 { 1.0 } else { -1.0 };
                let n = [
                    s.cos_yaw * nl[0] - s.sin_yaw * nl[1],
                    s.sin_yaw * nl[0] + s.cos_yaw * nl[1],
                    nl[2],
                ];
                (s.surface, s.albedo * tex * shade(n))
            }
        };
        if r[2] < -1e-12 {
            let t = -o[2] / r[2];
            if t < best_t {
                let p = [o[0] + t * r[0], o[1] + t * r[1], 0.0];
                if let Some((i, d)) = self.drops.iter().enumerate().find(|(_, d)| {
                    p[0] >= d.min[0] && p[0] <= d.max[0] && p[1] >= d.min[1] && p[1] <= d.max[1]
                }) {
                    // Into the drop: the exit of its volume is the bottom or an inner wall.
                    if let Some((_, _, t_far)) = slab(
                        o,
                        r,
                        [d.min[0], d.min[1], -d.depth],
                        [d.max[0], d.max[1], 0.0],
                    ) && t_far < best_t
                    {
                        let q = [
                            o[0] + t_far * r[0],
                            o[1] + t_far * r[1],
                            o[2] + t_far * r[2],
                        ];
                        let n = if (q[2] + d.depth).abs() < 1e-6 {
                            [0.0, 0.0, 1.0]
                        } else if (q[0] - d.min[0]).abs() < 1e-6 {
                            [1.0, 0.0, 0.0]
                        } else if (q[0] - d.max[0]).abs() < 1e-6 {
                            [-1.0, 0.0, 0.0]
                        } else if (q[1] - d.min[1]).abs() < 1e-6 {
                            [0.0, 1.0, 0.0]
                        } else {
                            [0.0, -1.0, 0.0]
                        };
                        let (a, b) = if n[2] != 0.0 {
                            (q[0], q[1])
                        } else {
                            (q[0] + q[1], q[2])
                        };
                        let tex =
                            0.35 + 0.9 * texture(a, b, self.texture_scale_m, self.seed ^ 0xd0);
                        return (t_far, Surface::Drop(i), self.floor_albedo * tex * shade(n));
                    }
                    return (best_t, best.0, best.1);
                }
                let patch = self.textureless.iter().find(|q| {
                    p[0] >= q.min[0] && p[0] <= q.max[0] && p[1] >= q.min[1] && p[1] <= q.max[1]
                });
                let value = match patch {
                    Some(q) => q.albedo * shade([0.0, 0.0, 1.0]),
                    None => {
                        self.floor_albedo
                            * (0.35 + 0.9 * texture(p[0], p[1], self.texture_scale_m, self.seed))
                            * shade([0.0, 0.0, 1.0])
                    }
                };
                return (t, Surface::Floor, value);
            }
        }
        (best_t, best.0, best.1)
    }
}

fn shade(n: [f64; 3]) -> f64 {
    let l = LIGHT_DIR;
    let norm = (l[0] * l[0] + l[1] * l[1] + l[2] * l[2]).sqrt();
    let lambert = ((n[0] * l[0] + n[1] * l[1] + n[2] * l[2]) / norm).max(0.0);
    AMBIENT + (1.0 - AMBIENT) * lambert
}

fn mat_mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut out = [[0.0; 3]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, cell) in row.iter_mut().enumerate() {
            *cell = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    out
}

/// Approximately Gaussian noise with unit variance from a hash (sum of four uniforms).
fn noise_sample(key: u64) -> f64 {
    let h = mix(key);
    let u = |s: u32| f64::from(((h >> s) & 0xffff) as u16) / 65535.0;
    (u(0) + u(16) + u(32) + u(48) - 2.0) * 3f64.sqrt()
}

/// Sub-pixel sample offsets of the 2×2 super-sampling.
const SUBSAMPLES: [(f64, f64); 4] = [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)];

/// Renders both views of `scene` with ground truth for the left one.
pub fn render(scene: &Scene) -> Result<Rendered, SimError> {
    render_with(scene, true)
}

/// Renders both views of `scene`, without the ground truth (what a simulated camera
/// needs: about a tenth less work).
pub fn render_views(scene: &Scene) -> Result<(GrayImage, GrayImage), SimError> {
    let r = render_with(scene, false)?;
    Ok((r.left, r.right))
}

fn render_with(scene: &Scene, truth: bool) -> Result<Rendered, SimError> {
    use rayon::prelude::*;
    let cam = scene.camera_model()?;
    let (w, h) = (cam.width as usize, cam.height as usize);
    let all_solids = scene.solids();
    let (origin, rot) = scene.camera_pose();
    // Each row traces only the solids that can cover it (a ray of row v, sub-sampled
    // within ±0.25 px, meets only solids whose projection spans v).
    let spans: Vec<(f64, f64)> = all_solids
        .iter()
        .map(|s| s.rows_seen(origin, &rot, cam.fy, cam.cy))
        .collect();
    let row_solids: Vec<Vec<Solid>> = (0..h)
        .map(|v| {
            let v = v as f64;
            all_solids
                .iter()
                .zip(&spans)
                .filter(|(_, (lo, hi))| v + 0.5 >= *lo && v - 0.5 <= *hi)
                .map(|(s, _)| *s)
                .collect()
        })
        .collect();
    let baseline = [
        rot[0][0] * cam.baseline_m,
        rot[1][0] * cam.baseline_m,
        rot[2][0] * cam.baseline_m,
    ];
    let right_origin = [
        origin[0] + baseline[0],
        origin[1] + baseline[1],
        origin[2] + baseline[2],
    ];
    let ray = |u: f64, v: f64| {
        let c = [(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0];
        let wr = [
            rot[0][0] * c[0] + rot[0][1] * c[1] + rot[0][2] * c[2],
            rot[1][0] * c[0] + rot[1][1] * c[1] + rot[1][2] * c[2],
            rot[2][0] * c[0] + rot[2][1] * c[1] + rot[2][2] * c[2],
        ];
        let n = (wr[0] * wr[0] + wr[1] * wr[1] + wr[2] * wr[2]).sqrt();
        ([wr[0] / n, wr[1] / n, wr[2] / n], n)
    };
    let render_view = |o: [f64; 3], view: u64| -> Vec<u8> {
        let mut img = vec![0u8; w * h];
        img.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
            for (u, px) in row.iter_mut().enumerate() {
                let mut acc = 0.0;
                for (du, dv) in SUBSAMPLES {
                    let (r, _) = ray(u as f64 + du, v as f64 + dv);
                    acc += scene.trace(&row_solids[v], o, r).2;
                }
                let key = scene.seed ^ (view << 60) ^ ((v * w + u) as u64);
                let value = acc / SUBSAMPLES.len() as f64 * 255.0 + scene.noise * noise_sample(key);
                *px = value.round().clamp(0.0, 255.0) as u8;
            }
        });
        img
    };
    let left = render_view(origin, 1);
    let right = render_view(right_origin, 2);
    let (mut disparity, mut labels) = if truth {
        (vec![-1.0f32; w * h], vec![label::NOTHING; w * h])
    } else {
        (Vec::new(), Vec::new())
    };
    disparity
        .par_chunks_mut(w)
        .zip(labels.par_chunks_mut(w))
        .enumerate()
        .for_each(|(v, (drow, lrow))| {
            for u in 0..w {
                let (r, norm) = ray(u as f64, v as f64);
                let (t, surface, _) = scene.trace(&row_solids[v], origin, r);
                if surface == Surface::Nothing || !t.is_finite() {
                    continue;
                }
                // Camera-frame depth: distance along the ray over the ray's length at z = 1.
                let z = t / norm;
                drow[u] = (cam.fx * cam.baseline_m / z) as f32;
                lrow[u] = match surface {
                    Surface::Nothing => label::NOTHING,
                    Surface::Floor => label::FLOOR,
                    Surface::Flat(_) => label::FLAT,
                    Surface::Drop(_) => label::DROP,
                    Surface::Solid(i) => label::SOLID_BASE + i as u16,
                };
            }
        });
    Ok(Rendered {
        left: GrayImage::from_u8(cam.width, cam.height, &left).map_err(|e| SimError::Parse {
            what: "render".into(),
            message: e.to_string(),
        })?,
        right: GrayImage::from_u8(cam.width, cam.height, &right).map_err(|e| SimError::Parse {
            what: "render".into(),
            message: e.to_string(),
        })?,
        disparity,
        labels,
    })
}

/// Built-in scenes.
pub mod scenes {
    use super::*;

    /// The 640×480, 75 mm-baseline camera used by the built-in scenes (OAK-D-like).
    pub fn camera() -> SceneCamera {
        SceneCamera {
            width: 640,
            height: 480,
            fx: 450.0,
            fy: 450.0,
            cx: 319.5,
            cy: 239.5,
            baseline_m: 0.075,
        }
    }

    /// Empty textured floor, camera pitched 20° down at 0.45 m.
    pub fn empty_floor() -> Scene {
        Scene {
            camera: camera(),
            mount: MountJson {
                pitch_deg: 20.0,
                height_m: 0.45,
                roll_deg: 0.0,
            },
            nominal_mount: None,
            robot: RobotPose::default(),
            noise: default_noise(),
            seed: 1,
            texture_scale_m: default_texture_scale(),
            floor_albedo: default_floor_albedo(),
            boxes: vec![],
            walls: vec![],
            flats: vec![],
            drops: vec![],
            textureless: vec![],
        }
    }

    /// The demo room: boxes, a wall, a newspaper and a stair going down.
    pub fn room() -> Scene {
        let mut s = empty_floor();
        s.seed = 7;
        s.boxes = vec![
            BoxSpec {
                center: [1.6, 0.45],
                size: [0.35, 0.35, 0.3],
                yaw_deg: 20.0,
                base_z: 0.0,
                albedo: 0.7,
                textured: true,
                visible_frames: None,
            },
            BoxSpec {
                center: [2.4, -0.55],
                size: [0.5, 0.4, 0.6],
                yaw_deg: -10.0,
                base_z: 0.0,
                albedo: 0.6,
                textured: true,
                visible_frames: None,
            },
        ];
        s.walls = vec![WallSpec {
            from: [4.2, -2.5],
            to: [4.2, 2.5],
            height: 1.5,
            thickness: default_wall_thickness(),
            albedo: 0.7,
            textured: true,
        }];
        s.flats = vec![FlatSpec {
            center: [1.2, -0.2],
            size: [0.4, 0.3],
            yaw_deg: 15.0,
            thickness: default_flat_thickness(),
            albedo: 0.85,
        }];
        s.drops = vec![DropSpec {
            min: [2.9, 0.5],
            max: [4.1, 2.5],
            depth: 0.18,
        }];
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floor_ground_truth_matches_plane_geometry() -> Result<(), SimError> {
        let scene = scenes::empty_floor();
        let out = render(&scene)?;
        let cam = scene.camera_model()?;
        let frame = stereonav_pipeline::geometry::GroundFrame::new(&cam, &scene.mount());
        for &(u, v) in &[(10u32, 470u32), (320, 300), (600, 250)] {
            let gt = out.disparity[v as usize * 640 + u as usize];
            let predicted = frame
                .floor_disparity(f64::from(u), f64::from(v))
                .unwrap_or(-1.0);
            assert!(
                (f64::from(gt) - predicted).abs() < 1e-3,
                "({u},{v}): {gt} vs {predicted}"
            );
            assert_eq!(out.labels[v as usize * 640 + u as usize], label::FLOOR);
        }
        Ok(())
    }

    #[test]
    fn right_view_is_shifted_by_the_disparity() -> Result<(), SimError> {
        let mut scene = scenes::empty_floor();
        scene.noise = 0.0;
        let out = render(&scene)?;
        // Mean absolute difference between left(u) and right(u - d) is small on the floor.
        let (mut sum, mut n) = (0.0, 0);
        for v in (300..470).step_by(7) {
            for u in (100..600).step_by(11) {
                let d = out.disparity[v * 640 + u];
                let ur = (u as f32 - d).round() as u32;
                let a = f64::from(out.left.get(u as u32, v as u32) >> 8);
                let b = f64::from(out.right.get(ur, v as u32) >> 8);
                sum += (a - b).abs();
                n += 1;
            }
        }
        assert!(
            sum / f64::from(n) < 6.0,
            "mean difference {}",
            sum / f64::from(n)
        );
        Ok(())
    }

    #[test]
    fn scene_toml_round_trip_and_errors() -> Result<(), SimError> {
        let room = scenes::room();
        let back = Scene::from_toml(&room.to_toml(), "room")?;
        assert_eq!(back, room);
        let err = Scene::from_toml("camera = 3", "bad.toml").expect_err("invalid");
        assert!(err.to_string().contains("bad.toml"), "{err}");
        Ok(())
    }

    #[test]
    fn drop_pixels_are_below_the_floor() -> Result<(), SimError> {
        let scene = scenes::room();
        let out = render(&scene)?;
        assert!(out.labels.contains(&label::DROP));
        assert_eq!(scene.obstacles_in_ground_frame().len(), 3);
        Ok(())
    }
}
