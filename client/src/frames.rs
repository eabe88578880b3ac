//! Where stereo pairs come from, behind [`FrameSource`]: [`SimCamera`] renders the `sim`
//! scene from the simulated robot's true pose; [`DirFrames`] reads numbered pairs
//! (`left_000123.png` / `right_000123.png`) and the `camera.json` beside them. Pairs go on
//! the wire as the files' PNG bytes: the robot decodes nothing. [`McapFrames`] sends the
//! frames of a recording (`stereonav serve --record`) as they were recorded.

use crate::base::Pose2;
use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};
use stereonav_pipeline::camera::CameraModel;
use stereonav_proto::EncodedPair;

/// A source of rectified stereo pairs.
pub trait FrameSource: Send {
    fn camera(&self) -> &CameraModel;
    /// The next pair, encoded for the wire; `None` when the source has no more. `truth` is a
    /// simulated robot's true pose (`None` on a real robot).
    fn capture(&mut self, truth: Option<Pose2>) -> Result<Option<EncodedPair>>;
}

/// Renders the `sim` scene from the robot's true pose every frame.
#[derive(Debug)]
pub struct SimCamera {
    camera: CameraModel,
    scene: stereonav_sim::Scene,
    /// Frames rendered so far (phantom boxes vanish after their `visible_frames`).
    frames: u32,
}

impl SimCamera {
    pub fn new(scene: &stereonav_sim::Scene) -> Result<Self> {
        Ok(Self {
            camera: scene.camera_model()?,
            scene: scene.clone(),
            frames: 0,
        })
    }
}

impl FrameSource for SimCamera {
    fn camera(&self) -> &CameraModel {
        &self.camera
    }

    fn capture(&mut self, truth: Option<Pose2>) -> Result<Option<EncodedPair>> {
        let Some(pose) = truth else {
            bail!("the simulated camera needs the simulated base's true pose");
        };
        self.scene.robot.x = pose.x;
        self.scene.robot.y = pose.y;
        self.scene.robot.yaw_deg = pose.theta.to_degrees();
        let frames = self.frames;
        self.scene
            .boxes
            .retain(|b| b.visible_frames.is_none_or(|n| frames < n));
        self.frames = self.frames.saturating_add(1);
        let (left, right) = stereonav_sim::render_views(&self.scene)?;
        Ok(Some(EncodedPair::mono8(&left, &right)))
    }
}

/// Numbered pairs from a directory, in order of their numbers, once.
#[derive(Debug)]
pub struct DirFrames {
    camera: CameraModel,
    pairs: Vec<(u64, PathBuf, PathBuf)>,
    next: usize,
}

/// The number of `left_000123.png`, if the name has that form.
fn pair_number(name: &str) -> Option<u64> {
    let digits = name.strip_prefix("left_")?.strip_suffix(".png")?;
    (!digits.is_empty() && digits.bytes().all(|b| b.is_ascii_digit()))
        .then(|| digits.parse().ok())
        .flatten()
}

impl DirFrames {
    /// Lists the pairs of `dir` and reads `camera` (default `dir/camera.json`). The first
    /// pair is decoded once to check it against the camera, so a wrong directory fails
    /// here and not at the service.
    pub fn open(dir: &Path, camera: Option<&Path>) -> Result<Self> {
        let camera_path = camera.map_or_else(|| dir.join("camera.json"), Path::to_path_buf);
        let text = std::fs::read_to_string(&camera_path)
            .with_context(|| format!("cannot read camera {}", camera_path.display()))?;
        let camera = CameraModel::from_json(&text, &camera_path.display().to_string())?;
        let entries = std::fs::read_dir(dir)
            .with_context(|| format!("cannot list frames directory {}", dir.display()))?;
        let mut pairs = Vec::new();
        for entry in entries {
            let name = entry?.file_name().to_string_lossy().into_owned();
            let Some(n) = pair_number(&name) else {
                continue;
            };
            let left = dir.join(&name);
            let right = dir.join(name.replacen("left_", "right_", 1));
            if !right.is_file() {
                bail!("{} has no right image {}", left.display(), right.display());
            }
            pairs.push((n, left, right));
        }
        pairs.sort_by_key(|p| p.0);
        let Some((_, left, right)) = pairs.first() else {
            bail!(
                "no left_NNNNNN.png / right_NNNNNN.png pairs in {}",
                dir.display()
            );
        };
        for path in [left, right] {
            let bytes =
                std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
            let img = stereonav_pipeline::image::decode_png(&bytes, &path.display().to_string())?;
            if img.width() != camera.width || img.height() != camera.height {
                bail!(
                    "{} is {}x{}, {} says {}x{}",
                    path.display(),
                    img.width(),
                    img.height(),
                    camera_path.display(),
                    camera.width,
                    camera.height
                );
            }
        }
        Ok(Self {
            camera,
            pairs,
            next: 0,
        })
    }

    /// Pairs in the directory.
    pub fn len(&self) -> usize {
        self.pairs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.pairs.is_empty()
    }
}

impl FrameSource for DirFrames {
    fn camera(&self) -> &CameraModel {
        &self.camera
    }

    fn capture(&mut self, _truth: Option<Pose2>) -> Result<Option<EncodedPair>> {
        let Some((_, left, right)) = self.pairs.get(self.next) else {
            return Ok(None);
        };
        self.next += 1;
        let read =
            |p: &PathBuf| std::fs::read(p).with_context(|| format!("cannot read {}", p.display()));
        Ok(Some(EncodedPair::png(read(left)?, read(right)?)))
    }
}

/// The frames of a recording (`serve --record`'s MCAP): every `stereonav.v1.StereoFrame`
/// on a `/<robot>/frame` channel, in the order they were written, sent as they were
/// recorded (raw or PNG). The camera is the first frame's that carries one, unless given.
/// The file is read whole at start.
#[derive(Debug)]
pub struct McapFrames {
    camera: CameraModel,
    frames: std::vec::IntoIter<EncodedPair>,
    len: usize,
}

impl McapFrames {
    pub fn open(path: &Path, camera: Option<&Path>) -> Result<Self> {
        let bytes =
            std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        let stream = mcap::MessageStream::new(&bytes)
            .with_context(|| format!("{} is not an MCAP file", path.display()))?;
        let mut recorded_camera = None;
        let mut frames = Vec::new();
        for message in stream {
            let message = match message {
                Ok(m) => m,
                Err(e) if !frames.is_empty() => {
                    tracing::warn!(path = %path.display(), error = %e, "the recording ends early: sending the frames before");
                    break;
                }
                Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
            };
            let channel = &message.channel;
            let is_frame = channel.topic.ends_with("/frame")
                && channel
                    .schema
                    .as_ref()
                    .is_some_and(|s| s.name == "stereonav.v1.StereoFrame");
            if !is_frame {
                continue;
            }
            let frame = stereonav_proto::decode_frame(message.data.as_ref())
                .with_context(|| format!("a frame in {} cannot be read", path.display()))?;
            if recorded_camera.is_none() {
                recorded_camera = frame.camera.clone();
            }
            frames.push(frame.images);
        }
        let camera = match camera {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .with_context(|| format!("cannot read camera {}", p.display()))?;
                CameraModel::from_json(&text, &p.display().to_string())?
            }
            None => recorded_camera.with_context(|| {
                format!(
                    "no frame in {} carries the camera: give --camera camera.json",
                    path.display()
                )
            })?,
        };
        if frames.is_empty() {
            bail!(
                "{} holds no stereonav.v1.StereoFrame messages",
                path.display()
            );
        }
        let len = frames.len();
        Ok(Self {
            camera,
            frames: frames.into_iter(),
            len,
        })
    }

    /// Frames in the recording.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

impl FrameSource for McapFrames {
    fn camera(&self) -> &CameraModel {
        &self.camera
    }

    fn capture(&mut self, _truth: Option<Pose2>) -> Result<Option<EncodedPair>> {
        Ok(self.frames.next())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pair_numbers() {
        assert_eq!(pair_number("left_000123.png"), Some(123));
        assert_eq!(pair_number("left_.png"), None);
        assert_eq!(pair_number("right_000123.png"), None);
        assert_eq!(pair_number("left_12a.png"), None);
    }

    #[test]
    fn reads_pairs_in_order_and_checks_the_camera() -> Result<()> {
        let dir = std::env::temp_dir().join(format!("stereonav-frames-{}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        let scene = stereonav_sim::scenes::empty_floor();
        let r = stereonav_sim::render(&scene)?;
        let cam = scene.camera_model()?;
        let json = stereonav_pipeline::camera::CameraJson::from(&cam);
        std::fs::write(dir.join("camera.json"), serde_json::to_string(&json)?)?;
        let png = |img: &stereonav_pipeline::image::GrayImage| {
            stereonav_pipeline::image::encode_png(
                img.width(),
                img.height(),
                stereonav_pipeline::image::PngPixels::Gray16(img.pixels()),
            )
        };
        for n in [7u32, 2, 10] {
            std::fs::write(dir.join(format!("left_{n:06}.png")), png(&r.left)?)?;
            std::fs::write(dir.join(format!("right_{n:06}.png")), png(&r.right)?)?;
        }
        let mut src = DirFrames::open(&dir, None)?;
        assert_eq!(src.len(), 3);
        assert_eq!(src.pairs[0].0, 2);
        assert_eq!(src.pairs[2].0, 10);
        for _ in 0..3 {
            assert!(src.capture(None)?.is_some());
        }
        assert!(src.capture(None)?.is_none(), "exhausted");
        // A pair without its right image is an error naming the file.
        std::fs::write(dir.join("left_000011.png"), png(&r.left)?)?;
        let err = DirFrames::open(&dir, None).expect_err("missing right");
        assert!(err.to_string().contains("right_000011.png"), "{err}");
        std::fs::remove_dir_all(&dir)?;
        Ok(())
    }
}
