//! `stereonav replay REC.mcap`: runs the pipeline again on a recording's frames
//! ([`crate::record`]) and tells, frame by frame, what came out differently.
//!
//! The session is rebuilt as the service had it: from the recorded state wherever the
//! recording has one (`/<robot>/state`: the first frame of a file, a takeover, a reset, a
//! gap), else from the frames before. Each frame that was answered (a result follows it)
//! runs through a pipeline of the given configuration, by default the one recorded in the
//! file's `stereonav` metadata; frames replaced before they were processed are skipped, as
//! the service skipped them. A result is *identical* when its protobuf encoding equals the
//! recorded one's bit for bit, the stage times, the replica and the drop count aside
//! (they describe the run, not the answer).

use crate::record::{FORMAT, METADATA_NAME};
use crate::state_dir::RobotState;
use std::path::{Path, PathBuf};
use stereonav_pipeline::camera::CameraModel;
use stereonav_pipeline::{Pipeline, PipelineConfig};
use stereonav_proto::{FrameRequest, pb};

/// Why a recording cannot be replayed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("cannot read {}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{} is not an MCAP file", path.display())]
    NotMcap {
        path: PathBuf,
        #[source]
        source: mcap::McapError,
    },
    #[error(
        "{} has no `{METADATA_NAME}` metadata record: not a recording of `serve --record`",
        path.display()
    )]
    NoMetadata { path: PathBuf },
    #[error("{} is a recording in format {found:?}; this build replays {FORMAT:?}", path.display())]
    Format { path: PathBuf, found: String },
    #[error("the recorded pipeline configuration is not valid here")]
    RecordedConfig(#[source] stereonav_pipeline::pipeline::PipelineError),
    #[error("cannot write {}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

/// What a replay found.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReplaySummary {
    /// Frames run again (those the service answered or rejected).
    pub frames: usize,
    pub identical: usize,
    pub changed: usize,
    /// Frames recorded without a result (replaced before they were processed).
    pub skipped: usize,
    /// Recorded states the session was rebuilt from.
    pub states: usize,
    /// Where the file ended early (no summary: the service did not finish it), the reason.
    pub truncated: Option<String>,
}

/// `replay`'s options.
#[derive(Debug, Clone, Default)]
pub struct ReplayOptions {
    /// The configuration to replay with; `None`: the recorded one.
    pub config: Option<PipelineConfig>,
    /// Write each replayed frame's picture here, `frame-<sequence>.png`.
    pub out_dir: Option<PathBuf>,
}

/// The robot's pipeline as the service's session keeps it.
#[derive(Default)]
struct Replayed {
    camera: Option<CameraModel>,
    pipeline: Option<Pipeline>,
}

/// Replays `path`, telling each changed frame (and the end) through `say`.
pub fn replay(
    path: &Path,
    options: &ReplayOptions,
    say: &mut dyn FnMut(String),
) -> Result<ReplaySummary, ReplayError> {
    let bytes = std::fs::read(path).map_err(|source| ReplayError::Read {
        path: path.to_owned(),
        source,
    })?;
    let recorded = recorded_metadata(path, &bytes)?;
    let config = match &options.config {
        Some(c) => c.clone(),
        None => PipelineConfig::from_toml(
            recorded.get("pipeline").map_or("", String::as_str),
            "the recorded configuration",
        )
        .map_err(ReplayError::RecordedConfig)?,
    };
    if let Some(dir) = &options.out_dir {
        std::fs::create_dir_all(dir).map_err(|e| ReplayError::Write {
            path: dir.clone(),
            source: Box::new(e),
        })?;
    }
    let messages = mcap::MessageStream::new(&bytes).map_err(|source| ReplayError::NotMcap {
        path: path.to_owned(),
        source,
    })?;
    let mut summary = ReplaySummary::default();
    let mut robot = Replayed::default();
    let mut pending: Option<pb::StereoFrame> = None;
    for message in messages {
        let message = match message {
            Ok(m) => m,
            Err(e) => {
                summary.truncated = Some(crate::error_chain(&e));
                break;
            }
        };
        let topic = message.channel.topic.as_str();
        let data = message.data.as_ref();
        if topic.ends_with("/state") {
            robot = rebuilt(data, &config);
            summary.states += 1;
        } else if topic.ends_with("/frame") {
            if pending.take().is_some() {
                summary.skipped += 1;
            }
            pending = prost::Message::decode(data).ok();
        } else if topic.ends_with("/result") {
            let Ok(was) = <pb::FrameResult as prost::Message>::decode(data) else {
                continue;
            };
            let Some(frame) = pending.take().filter(|f| f.sequence == was.sequence) else {
                continue;
            };
            summary.frames += 1;
            let now = robot.run(frame, &config, options.out_dir.as_deref())?;
            match differences(&was, &now) {
                None => summary.identical += 1,
                Some(what) => {
                    summary.changed += 1;
                    say(format!("frame {}: {what}", was.sequence));
                }
            }
        }
    }
    summary.skipped += usize::from(pending.is_some());
    Ok(summary)
}

/// The `stereonav` metadata record's keys (checked to be this build's format).
fn recorded_metadata(
    path: &Path,
    bytes: &[u8],
) -> Result<std::collections::BTreeMap<String, String>, ReplayError> {
    let records = mcap::read::LinearReader::new(bytes).map_err(|source| ReplayError::NotMcap {
        path: path.to_owned(),
        source,
    })?;
    for record in records {
        // A file cut short still has its metadata at the start.
        let Ok(record) = record else { break };
        if let mcap::records::Record::Metadata(m) = record
            && m.name == METADATA_NAME
        {
            let found = m.metadata.get("format").cloned().unwrap_or_default();
            if found != FORMAT {
                return Err(ReplayError::Format {
                    path: path.to_owned(),
                    found,
                });
            }
            return Ok(m.metadata);
        }
    }
    Err(ReplayError::NoMetadata {
        path: path.to_owned(),
    })
}

/// The session a recorded state describes (an empty or unusable one: a new session).
fn rebuilt(snapshot: &[u8], config: &PipelineConfig) -> Replayed {
    let Some(state) = crate::fleet::decode_any_state(snapshot) else {
        return Replayed::default();
    };
    restored(&state, config).unwrap_or_default()
}

fn restored(state: &RobotState, config: &PipelineConfig) -> Option<Replayed> {
    let camera = state.camera.to_camera().ok()?;
    let mut pipeline = Pipeline::new(&camera, config).ok()?;
    if let Err(e) = pipeline.restore(&state.pipeline) {
        tracing::warn!(robot = %state.robot_id, error = %crate::error_chain(&e), "recorded state does not fit this configuration: replaying from a new session");
        return None;
    }
    Some(Replayed {
        camera: Some(camera),
        pipeline: Some(pipeline),
    })
}

impl Replayed {
    /// Runs one frame as the service's session does; its result as the service answers it.
    fn run(
        &mut self,
        frame: pb::StereoFrame,
        config: &PipelineConfig,
        out_dir: Option<&Path>,
    ) -> Result<pb::FrameResult, ReplayError> {
        let (robot_id, sequence) = (frame.robot_id.clone(), frame.sequence);
        let rejected = |message: String| {
            pb::FrameResult::from(&stereonav_proto::FrameRejection {
                robot_id: robot_id.clone(),
                sequence,
                code: "replay".to_owned(),
                message,
            })
        };
        let frame = match FrameRequest::try_from(frame) {
            Ok(f) => f,
            Err(e) => return Ok(rejected(crate::error_chain(&e))),
        };
        let (left, right) = match frame.images.decode() {
            Ok(pair) => pair,
            Err(e) => return Ok(rejected(crate::error_chain(&e))),
        };
        if let Some(cam) = &frame.camera
            && self.camera.as_ref() != Some(cam)
        {
            match Pipeline::new(cam, config) {
                Ok(p) => {
                    self.pipeline = Some(p);
                    self.camera = Some(cam.clone());
                }
                Err(e) => return Ok(rejected(crate::error_chain(&e))),
            }
        }
        let (Some(camera), Some(pipeline)) = (self.camera.as_ref(), self.pipeline.as_mut()) else {
            return Ok(rejected("no camera".to_owned()));
        };
        if frame.forget_blind_zone
            && let Some(pose) = frame.odom
        {
            pipeline.forget_blind_zone(pose);
        }
        let out = match pipeline.process_at(&left, &right, frame.goal, frame.odom) {
            Ok(out) => out,
            Err(e) => return Ok(rejected(crate::error_chain(&e))),
        };
        if let Some(dir) = out_dir {
            let range = config
                .max_disparity
                .unwrap_or_else(|| camera.disparity_range());
            let path = dir.join(format!("frame-{sequence:06}.png"));
            let written = crate::picture::demo_picture(&left, &out, range, frame.goal)
                .map_err(boxed)
                .and_then(|p| crate::files::write_canvas(&path, &p).map_err(boxed));
            written.map_err(|source| ReplayError::Write { path, source })?;
        }
        Ok(pb::FrameResult {
            robot_id: frame.robot_id,
            sequence,
            capture_time_ns: frame.capture_time_ns,
            ..pb::FrameResult::from(&out.values())
        })
    }
}

fn boxed(
    e: impl std::error::Error + Send + Sync + 'static,
) -> Box<dyn std::error::Error + Send + Sync> {
    Box::new(e)
}

/// A result with what describes the run rather than the answer cleared.
fn answer_part(r: &pb::FrameResult) -> pb::FrameResult {
    pb::FrameResult {
        timing_ms: Default::default(),
        replica_id: String::new(),
        dropped_frames: 0,
        ..r.clone()
    }
}

/// `None` when `now` answers as `was` did, bit for bit; else what changed, briefly.
fn differences(was: &pb::FrameResult, now: &pb::FrameResult) -> Option<String> {
    let (was_e, now_e) = (was.error.as_ref(), now.error.as_ref());
    match (was_e, now_e) {
        (Some(_), Some(_)) => return None,
        (Some(e), None) => return Some(format!("was rejected ({}), now answered", e.message)),
        (None, Some(e)) => return Some(format!("was answered, now rejected ({})", e.message)),
        (None, None) => {}
    }
    let (a, b) = (answer_part(was), answer_part(now));
    if prost::Message::encode_to_vec(&a) == prost::Message::encode_to_vec(&b) {
        return None;
    }
    let mut parts = Vec::new();
    if a.calibration != b.calibration {
        parts.push(format!(
            "calibration {} → {}",
            calibration_text(a.calibration.as_ref()),
            calibration_text(b.calibration.as_ref())
        ));
    }
    if a.clusters != b.clusters {
        parts.push(format!(
            "clusters {} → {}",
            clusters_text(&a.clusters),
            clusters_text(&b.clusters)
        ));
    }
    if a.path != b.path {
        parts.push(format!(
            "path {} → {}",
            path_text(a.path.as_ref()),
            path_text(b.path.as_ref())
        ));
    }
    if a.map != b.map {
        parts.push("map changed".to_owned());
    }
    if a.warnings != b.warnings {
        parts.push(format!(
            "warnings {} → {}",
            a.warnings.len(),
            b.warnings.len()
        ));
    }
    if parts.is_empty() {
        parts.push("other fields changed".to_owned());
    }
    Some(parts.join("; "))
}

fn calibration_text(c: Option<&pb::Calibration>) -> String {
    c.map_or_else(
        || "none".to_owned(),
        |c| {
            format!(
                "pitch {:.3}° height {:.4} m roll {:.3}° {}",
                c.pitch_deg,
                c.height_m,
                c.roll_deg,
                if c.accepted { "accepted" } else { "rejected" }
            )
        },
    )
}

fn clusters_text(clusters: &[pb::Cluster]) -> String {
    let nearest = clusters
        .iter()
        .map(|c| c.nearest_m)
        .fold(f64::INFINITY, f64::min);
    if clusters.is_empty() {
        "0".to_owned()
    } else {
        format!("{} (nearest {nearest:.3} m)", clusters.len())
    }
}

fn path_text(p: Option<&pb::Path>) -> String {
    p.map_or_else(
        || "none".to_owned(),
        |p| {
            let status = pb::PathStatus::try_from(p.status)
                .map_or("unknown", |s| s.as_str_name())
                .trim_start_matches("PATH_STATUS_")
                .to_lowercase();
            format!("{status} {:.3} m", p.length_m)
        },
    )
}
