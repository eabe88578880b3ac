//! stereonav's protobuf messages and gRPC services (`proto/stereonav.proto`), and the
//! conversions between them and the pipeline's types. Every missing or out-of-range field is
//! a [`ProtoError`] naming it.

use stereonav_pipeline::camera::{CameraModel, Mount};
use stereonav_pipeline::image::{GrayImage, decode_png};
use stereonav_pipeline::pipeline::{ClusterReport, FrameReport};
use stereonav_pipeline::plan::{Plan, PlanStatus};
use stereonav_pipeline::segment::ClusterKind;

mod answer;
pub use answer::{FrameAnswer, FrameRejection, calibration_report};

/// The generated messages and services.
#[allow(clippy::all, missing_debug_implementations)]
pub mod pb {
    tonic::include_proto!("stereonav.v1");
}

/// The gRPC codec: prost encoding; decoding errors are `INVALID_ARGUMENT` with the reason
/// (tonic's own codec reports them as `INTERNAL`).
/// `stereonav.proto` as a serialized `google.protobuf.FileDescriptorSet`: the schema of
/// the protobuf channels of a recording (MCAP's `protobuf` schema encoding).
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/stereonav.fds"));

pub mod codec {
    use prost::Message;
    use std::marker::PhantomData;
    use tonic::Status;
    use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder};

    /// Prost messages in, prost messages out, with client-blaming decode errors.
    #[derive(Debug)]
    pub struct StrictCodec<T, U>(PhantomData<(T, U)>);

    impl<T, U> Default for StrictCodec<T, U> {
        fn default() -> Self {
            Self(PhantomData)
        }
    }

    impl<T, U> Codec for StrictCodec<T, U>
    where
        T: Message + Send + 'static,
        U: Message + Default + Send + 'static,
    {
        type Encode = T;
        type Decode = U;
        type Encoder = tonic_prost::ProstEncoder<T>;
        type Decoder = StrictDecoder<U>;

        fn encoder(&mut self) -> Self::Encoder {
            tonic_prost::ProstEncoder::new(BufferSettings::default())
        }

        fn decoder(&mut self) -> Self::Decoder {
            StrictDecoder(PhantomData)
        }
    }

    /// Decodes `U`; a malformed message is `INVALID_ARGUMENT`.
    #[derive(Debug)]
    pub struct StrictDecoder<U>(PhantomData<U>);

    impl<U: Message + Default> Decoder for StrictDecoder<U> {
        type Item = U;
        type Error = Status;

        fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
            U::decode(buf)
                .map(Some)
                .map_err(|e| Status::invalid_argument(format!("malformed protobuf message: {e}")))
        }
    }
}

/// Largest image side accepted, pixels.
pub const MAX_IMAGE_SIDE: u32 = 8192;

/// Errors of decoding wire messages into pipeline types.
#[derive(Debug, thiserror::Error)]
pub enum ProtoError {
    #[error("field {0} is missing")]
    Missing(&'static str),
    #[error("field {field} = {value} is out of range: {expected}")]
    OutOfRange {
        field: &'static str,
        value: String,
        expected: &'static str,
    },
    #[error("camera")]
    Camera(#[from] stereonav_pipeline::camera::CameraError),
    #[error("image")]
    Image(#[from] stereonav_pipeline::image::ImageError),
    #[error("not a protobuf StereoFrame")]
    Decode(#[from] prost::DecodeError),
}

/// A `StereoFrame` message's bytes (as Zenoh carries them), checked as a gRPC frame is.
pub fn decode_frame(bytes: &[u8]) -> Result<FrameRequest, ProtoError> {
    use prost::Message as _;
    FrameRequest::try_from(pb::StereoFrame::decode(bytes)?)
}

/// A frame as `StereoFrame` message bytes.
pub fn encode_frame(frame: FrameRequest) -> Vec<u8> {
    use prost::Message as _;
    pb::StereoFrame::from(frame).encode_to_vec()
}

impl TryFrom<&pb::Camera> for CameraModel {
    type Error = ProtoError;

    fn try_from(c: &pb::Camera) -> Result<Self, ProtoError> {
        let cam = CameraModel {
            width: c.width,
            height: c.height,
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
            baseline_m: c.baseline_m,
            doffs_px: c.doffs_px,
            max_disparity: (c.max_disparity > 0).then_some(c.max_disparity),
            mount: c
                .mount
                .as_ref()
                .map(|m| Mount::from_degrees(m.pitch_deg, m.height_m, m.roll_deg)),
        };
        cam.validate()?;
        Ok(cam)
    }
}

impl From<&CameraModel> for pb::Camera {
    fn from(c: &CameraModel) -> Self {
        pb::Camera {
            width: c.width,
            height: c.height,
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
            baseline_m: c.baseline_m,
            doffs_px: c.doffs_px,
            max_disparity: c.max_disparity.unwrap_or(0),
            mount: c.mount.map(|m| pb::Mount {
                pitch_deg: m.pitch_rad.to_degrees(),
                height_m: m.height_m,
                roll_deg: m.roll_rad.to_degrees(),
            }),
        }
    }
}

/// Decodes a wire image (raw mono8/rgb8 with stride, or PNG bytes) to grey; `what` names it
/// in errors ("left", "right").
pub fn decode_image(img: Option<&pb::Image>, what: &'static str) -> Result<GrayImage, ProtoError> {
    let data = img
        .and_then(|i| i.data.as_ref())
        .ok_or(ProtoError::Missing(what))?;
    match data {
        pb::image::Data::Png(bytes) => Ok(decode_png(bytes, what)?),
        pb::image::Data::Raw(raw) => {
            let (w, h) = (raw.width, raw.height);
            for (field, v) in [("width", w), ("height", h)] {
                if v == 0 || v > MAX_IMAGE_SIDE {
                    return Err(ProtoError::OutOfRange {
                        field,
                        value: v.to_string(),
                        expected: "1 to 8192 pixels",
                    });
                }
            }
            let bpp = match pb::PixelFormat::try_from(raw.format) {
                Ok(pb::PixelFormat::Mono8) => 1usize,
                Ok(pb::PixelFormat::Rgb8) => 3,
                _ => {
                    return Err(ProtoError::OutOfRange {
                        field: "format",
                        value: raw.format.to_string(),
                        expected: "PIXEL_FORMAT_MONO8 or PIXEL_FORMAT_RGB8",
                    });
                }
            };
            let row = w as usize * bpp;
            let stride = if raw.stride == 0 {
                row
            } else {
                raw.stride as usize
            };
            if stride < row {
                return Err(ProtoError::OutOfRange {
                    field: "stride",
                    value: stride.to_string(),
                    expected: "at least width × bytes per pixel",
                });
            }
            let needed = stride * (h as usize - 1) + row;
            if raw.data.len() < needed {
                return Err(ProtoError::OutOfRange {
                    field: "data",
                    value: format!("{} bytes", raw.data.len()),
                    expected: "stride × (height − 1) + width × bytes per pixel bytes",
                });
            }
            let mut px = Vec::with_capacity(w as usize * h as usize);
            for y in 0..h as usize {
                let line = &raw.data[y * stride..y * stride + row];
                if bpp == 1 {
                    px.extend(line.iter().map(|&g| u16::from(g) * 257));
                } else {
                    px.extend(line.chunks_exact(3).map(|p| {
                        stereonav_pipeline::image::luma(
                            u32::from(p[0]),
                            u32::from(p[1]),
                            u32::from(p[2]),
                        ) * 257
                    }));
                }
            }
            Ok(GrayImage::from_vec(w, h, px)?)
        }
    }
}

/// A mono8 wire image of a grey image (its high bytes).
pub fn raw_mono8(img: &GrayImage) -> pb::Image {
    pb::Image {
        data: Some(pb::image::Data::Raw(pb::RawImage {
            width: img.width(),
            height: img.height(),
            stride: img.width(),
            format: pb::PixelFormat::Mono8 as i32,
            data: img.to_u8(),
        })),
    }
}

/// A goal point, checked finite.
pub fn decode_goal(p: Option<&pb::Point2>) -> Result<Option<[f64; 2]>, ProtoError> {
    match p {
        None => Ok(None),
        Some(p) if p.x.is_finite() && p.y.is_finite() => Ok(Some([p.x, p.y])),
        Some(p) => Err(ProtoError::OutOfRange {
            field: "goal",
            value: format!("({}, {})", p.x, p.y),
            expected: "a finite point in metres",
        }),
    }
}

/// An odometry pose, checked finite.
pub fn decode_pose(
    p: Option<&pb::Pose2D>,
) -> Result<Option<stereonav_pipeline::geometry::Pose2>, ProtoError> {
    match p {
        None => Ok(None),
        Some(p) => {
            let pose = stereonav_pipeline::geometry::Pose2 {
                x: p.x,
                y: p.y,
                theta: p.yaw_rad,
            };
            if pose.is_finite() {
                Ok(Some(pose))
            } else {
                Err(ProtoError::OutOfRange {
                    field: "odom_pose",
                    value: format!("({}, {}, {} rad)", p.x, p.y, p.yaw_rad),
                    expected: "finite metres and radians",
                })
            }
        }
    }
}

/// A frame as the service takes it off the wire: every field decoded and checked except the
/// images, which stay encoded until a worker thread decodes them ([`EncodedPair::decode`]):
/// PNG decoding is CPU work that does not belong on the async runtime.
#[derive(Debug, Clone)]
pub struct FrameRequest {
    pub robot_id: String,
    pub sequence: u64,
    pub capture_time_ns: i64,
    /// The camera, when the frame carries one (a session's first frame must).
    pub camera: Option<CameraModel>,
    /// Goal in the frame's ground frame, metres.
    pub goal: Option<[f64; 2]>,
    /// Odometry pose at capture.
    pub odom: Option<stereonav_pipeline::geometry::Pose2>,
    /// Forget the obstacles remembered in the camera's blind zone before this frame.
    pub forget_blind_zone: bool,
    pub images: EncodedPair,
}

/// The two images of a frame as they came (raw or PNG).
#[derive(Debug, Clone)]
pub struct EncodedPair {
    left: Option<pb::Image>,
    right: Option<pb::Image>,
}

impl EncodedPair {
    /// A pair of grey images, sent as raw mono8 (their high bytes).
    pub fn mono8(left: &GrayImage, right: &GrayImage) -> Self {
        Self {
            left: Some(raw_mono8(left)),
            right: Some(raw_mono8(right)),
        }
    }

    /// A pair of PNG files' bytes, sent as they are.
    pub fn png(left: Vec<u8>, right: Vec<u8>) -> Self {
        let image = |png| pb::Image {
            data: Some(pb::image::Data::Png(png)),
        };
        Self {
            left: Some(image(left)),
            right: Some(image(right)),
        }
    }

    /// Decodes both images to grey.
    pub fn decode(&self) -> Result<(GrayImage, GrayImage), ProtoError> {
        Ok((
            decode_image(self.left.as_ref(), "left")?,
            decode_image(self.right.as_ref(), "right")?,
        ))
    }
}

impl From<FrameRequest> for pb::StereoFrame {
    fn from(f: FrameRequest) -> Self {
        pb::StereoFrame {
            robot_id: f.robot_id,
            sequence: f.sequence,
            capture_time_ns: f.capture_time_ns,
            camera: f.camera.as_ref().map(pb::Camera::from),
            left: f.images.left,
            right: f.images.right,
            goal: f.goal.map(|g| pb::Point2 { x: g[0], y: g[1] }),
            odom_pose: f.odom.map(encode_pose),
            forget_blind_zone: f.forget_blind_zone,
        }
    }
}

impl TryFrom<pb::StereoFrame> for FrameRequest {
    type Error = ProtoError;

    fn try_from(f: pb::StereoFrame) -> Result<Self, ProtoError> {
        Ok(FrameRequest {
            camera: f.camera.as_ref().map(CameraModel::try_from).transpose()?,
            goal: decode_goal(f.goal.as_ref())?,
            odom: decode_pose(f.odom_pose.as_ref())?,
            robot_id: f.robot_id,
            sequence: f.sequence,
            capture_time_ns: f.capture_time_ns,
            forget_blind_zone: f.forget_blind_zone,
            images: EncodedPair {
                left: f.left,
                right: f.right,
            },
        })
    }
}

/// The wire form of an odometry pose.
pub fn encode_pose(p: stereonav_pipeline::geometry::Pose2) -> pb::Pose2D {
    pb::Pose2D {
        x: p.x,
        y: p.y,
        yaw_rad: p.theta,
    }
}

fn point2(p: [f64; 2]) -> pb::Point2 {
    pb::Point2 { x: p[0], y: p[1] }
}

fn vec3(p: [f64; 3]) -> pb::Vec3 {
    pb::Vec3 {
        x: p[0],
        y: p[1],
        z: p[2],
    }
}

fn cluster(k: &ClusterReport) -> pb::Cluster {
    pb::Cluster {
        id: k.id,
        kind: match k.kind {
            ClusterKind::Positive => pb::ClusterKind::Positive,
            ClusterKind::Negative => pb::ClusterKind::Negative,
        } as i32,
        centroid_m: Some(vec3(k.centroid_m)),
        min_m: Some(vec3(k.min_m)),
        max_m: Some(vec3(k.max_m)),
        nearest_m: k.nearest_m,
        pixels: k.pixels,
        bbox_px: k.bbox_px.to_vec(),
        disparity_min: k.disparity_range[0],
        disparity_max: k.disparity_range[1],
        unsafe_min_m: k.unsafe_min_m.map(point2),
        unsafe_max_m: k.unsafe_max_m.map(point2),
    }
}

fn path(p: &Plan) -> pb::Path {
    pb::Path {
        status: match p.status {
            PlanStatus::Found => pb::PathStatus::Found,
            PlanStatus::NoPath => pb::PathStatus::NoPath,
            PlanStatus::StartBlocked => pb::PathStatus::StartBlocked,
            PlanStatus::GoalBlocked => pb::PathStatus::GoalBlocked,
            PlanStatus::GoalOutside => pb::PathStatus::GoalOutside,
            PlanStatus::TowardGoal => pb::PathStatus::TowardGoal,
        } as i32,
        waypoints_m: p.waypoints_m.iter().copied().map(point2).collect(),
        length_m: p.length_m,
        lee_length_cells: p.lee_length_cells.unwrap_or(0),
        iterations: p.iterations,
        trusted: p.trusted,
    }
}

/// The calibration part of a report.
pub fn calibration(c: &stereonav_pipeline::pipeline::CalibrationReport) -> pb::Calibration {
    pb::Calibration {
        has_mount: c.pitch_deg.is_some(),
        pitch_deg: c.pitch_deg.unwrap_or(0.0),
        height_m: c.height_m.unwrap_or(0.0),
        roll_deg: c.roll_deg.unwrap_or(0.0),
        accepted: c.accepted,
        inliers: c.inliers as u32,
        reason: c.reason.clone().unwrap_or_default(),
        verdict: match c.verdict {
            Some(stereonav_pipeline::ground::Verdict::Strong) => "strong".into(),
            Some(stereonav_pipeline::ground::Verdict::Weak) => "weak".into(),
            None => String::new(),
        },
        confirmed: c.confirmed,
        floor_pixels: c.floor_pixels.unwrap_or(0) as u32,
        floor_rows_fraction: c.floor_rows_fraction.unwrap_or(0.0),
        floor_spread: c.floor_spread.unwrap_or(0.0),
        floor_noise_px: c.floor_noise_px.unwrap_or(0.0),
        below_floor_fraction: c.below_floor_fraction.unwrap_or(0.0),
    }
}

impl From<&FrameReport> for pb::FrameResult {
    fn from(r: &FrameReport) -> Self {
        let t = &r.timing_ms;
        let timing = [
            ("stereo", t.stereo_ms),
            ("census", t.census_ms),
            ("cost", t.cost_ms),
            ("aggregate", t.aggregate_ms),
            ("texture", t.texture_ms),
            ("speckle", t.speckle_ms),
            ("ground", t.ground_ms),
            ("floor", t.floor_ms),
            ("segment", t.segment_ms),
            ("map", t.map_ms),
            ("plan", t.plan_ms),
            ("checks", t.checks_ms),
            ("total", t.total_ms),
            ("decode", t.decode_ms),
            ("binning", t.binning_ms),
        ];
        pb::FrameResult {
            robot_id: String::new(),
            sequence: 0,
            capture_time_ns: 0,
            error: None,
            replica_id: String::new(),
            calibration: Some(calibration(&r.calibration)),
            clusters: r.clusters.iter().map(cluster).collect(),
            warnings: r
                .warnings
                .iter()
                .map(|w| pb::Warning {
                    kind: w.kind.clone(),
                    bbox_px: w.bbox_px.map(|b| b.to_vec()).unwrap_or_default(),
                    message: w.message.clone(),
                })
                .collect(),
            floor_residual_fraction: r.floor_residual_fraction,
            map: r.map.as_ref().map(|g| pb::OccupancyGrid {
                resolution_m: g.resolution_m,
                origin_m: Some(point2(g.origin_m)),
                width: g.width,
                height: g.height,
                data: g.data.iter().map(|&v| v as u8).collect(),
            }),
            path: r.path.as_ref().map(path),
            timing_ms: timing.iter().map(|&(k, v)| (k.to_owned(), v)).collect(),
            dropped_frames: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raw_images_with_stride_and_errors() -> Result<(), ProtoError> {
        let raw = pb::RawImage {
            width: 2,
            height: 2,
            stride: 4,
            format: pb::PixelFormat::Mono8 as i32,
            data: vec![10, 20, 0, 0, 30, 40],
        };
        let img = pb::Image {
            data: Some(pb::image::Data::Raw(raw.clone())),
        };
        let g = decode_image(Some(&img), "left")?;
        assert_eq!(g.pixels(), &[10 * 257, 20 * 257, 30 * 257, 40 * 257]);
        let short = pb::Image {
            data: Some(pb::image::Data::Raw(pb::RawImage {
                data: vec![1, 2, 3],
                ..raw.clone()
            })),
        };
        assert!(decode_image(Some(&short), "left").is_err());
        let bad = pb::Image {
            data: Some(pb::image::Data::Raw(pb::RawImage { format: 0, ..raw })),
        };
        let err = decode_image(Some(&bad), "right").expect_err("format");
        assert!(err.to_string().contains("format"), "{err}");
        assert!(matches!(
            decode_image(None, "left"),
            Err(ProtoError::Missing("left"))
        ));
        Ok(())
    }

    #[test]
    fn camera_round_trip_and_nan() {
        let cam = pb::Camera {
            width: 640,
            height: 480,
            fx: 450.0,
            fy: 450.0,
            cx: 320.0,
            cy: 240.0,
            baseline_m: 0.075,
            ..Default::default()
        };
        let model = CameraModel::try_from(&cam).expect("valid camera");
        assert_eq!(pb::Camera::from(&model), cam);
        let nan = pb::Camera {
            fx: f64::NAN,
            ..cam
        };
        assert!(CameraModel::try_from(&nan).is_err());
    }
}
