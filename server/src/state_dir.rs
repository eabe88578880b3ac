//! `--state-dir DIR`: each robot's camera, calibration (the pipeline's re-calibration state,
//! the current report and its history) and obstacle memory, one JSON file per robot, so
//! that they survive a restart of the service.
//!
//! Files are written atomically: the text goes to a temporary file in the same directory,
//! is synced, and is renamed over the old file, so a crash leaves the old state or the new,
//! never half of one. A file that cannot be read, is not JSON of this format and version,
//! or belongs to another robot than its name says, is logged and ignored (and replaced at
//! the robot's next save); it never stops the service.

use crate::sessions::CalibrationEvent;
use serde::{Deserialize, Serialize};
use sha2::Digest;
use std::path::{Path, PathBuf};
use stereonav_pipeline::pipeline::CalibrationReport;
use stereonav_pipeline::state::{CameraState, PipelineState};

/// `format` of a state file: anything else in the directory is not ours.
pub const FORMAT: &str = "stereonav-robot-state";
/// `version` of the state file this build writes and reads.
pub const VERSION: u32 = 1;
/// Robot ids longer than this (bytes, escaped) are stored under a digest of the id, so
/// that every name stays within the 255 bytes file systems allow.
const MAX_ESCAPED_NAME: usize = 180;
/// Largest state file read, bytes: a 4096-cell memory side, run-length coded, with its
/// history, stays far below this; a larger file is not ours.
const MAX_FILE_BYTES: u64 = 64 << 20;

/// Why the state directory cannot be used or a robot's state not be saved.
#[derive(Debug, thiserror::Error)]
pub enum StateDirError {
    #[error("cannot create the state directory {path}")]
    Create {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot read the state directory {path}")]
    List {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write the state file {path}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot encode the state of robot {robot_id:?}")]
    Encode {
        robot_id: String,
        #[source]
        source: serde_json::Error,
    },
}

/// Why one state file was ignored.
#[derive(Debug, thiserror::Error)]
pub enum StateFileError {
    #[error("cannot read it")]
    Read(#[source] std::io::Error),
    #[error("it is {bytes} bytes, more than the {limit} a state file can be")]
    TooLarge { bytes: u64, limit: u64 },
    #[error("it is not a stereonav robot state")]
    Parse(#[source] serde_json::Error),
    #[error(
        "its format is {format:?} version {version}, this build reads {FORMAT:?} version {VERSION}"
    )]
    Foreign { format: String, version: u32 },
    #[error("it holds robot {robot_id:?}, whose state belongs in {expected}")]
    WrongRobot { robot_id: String, expected: String },
    #[error("it holds robot {robot_id:?}, not {expected:?}")]
    OtherRobot { robot_id: String, expected: String },
}

/// One robot's saved state (the file's JSON).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotState {
    pub format: String,
    pub version: u32,
    pub robot_id: String,
    /// When it was written, nanoseconds since the Unix epoch.
    pub saved_unix_ns: i64,
    pub camera: CameraState,
    /// Whether an estimate was accepted since the last reset (REST `source` "estimated").
    pub estimated: bool,
    /// The last frame's calibration report.
    pub current: Option<CalibrationReport>,
    pub history: Vec<CalibrationEvent>,
    pub pipeline: PipelineState,
}

/// The state directory.
#[derive(Debug, Clone)]
pub struct StateDir {
    dir: PathBuf,
}

impl StateDir {
    /// Opens (creating it if need be) the directory.
    pub fn open(dir: &Path) -> Result<Self, StateDirError> {
        std::fs::create_dir_all(dir).map_err(|source| StateDirError::Create {
            path: dir.to_owned(),
            source,
        })?;
        Ok(Self {
            dir: dir.to_owned(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.dir
    }

    /// The file of a robot's state.
    pub fn file_of(&self, robot_id: &str) -> PathBuf {
        self.dir.join(file_name(robot_id))
    }

    /// Every robot state in the directory, newest first; files that are not valid state
    /// are logged and skipped.
    pub fn load_all(&self) -> Result<Vec<RobotState>, StateDirError> {
        let entries = std::fs::read_dir(&self.dir).map_err(|source| StateDirError::List {
            path: self.dir.clone(),
            source,
        })?;
        let mut states: Vec<RobotState> = entries
            .filter_map(Result::ok)
            .map(|e| e.path())
            .filter(|p| is_state_file(p))
            .filter_map(|p| match read_state(&p) {
                Ok(s) => Some(s),
                Err(e) => {
                    tracing::warn!(file = %p.display(), error = %crate::error_chain(&e), "state file ignored");
                    None
                }
            })
            .collect();
        states.sort_by_key(|s| std::cmp::Reverse(s.saved_unix_ns));
        Ok(states)
    }

    /// The saved state of one robot: `None` when there is none or it is not valid (logged).
    pub fn load(&self, robot_id: &str) -> Option<RobotState> {
        let path = self.file_of(robot_id);
        if !path.exists() {
            return None;
        }
        read_state(&path)
            .inspect_err(|e| tracing::warn!(file = %path.display(), error = %crate::error_chain(e), "state file ignored"))
            .ok()
    }

    /// Writes a robot's state atomically.
    pub fn save(&self, state: &RobotState) -> Result<(), StateDirError> {
        let text = serde_json::to_vec(state).map_err(|source| StateDirError::Encode {
            robot_id: state.robot_id.clone(),
            source,
        })?;
        let path = self.file_of(&state.robot_id);
        write_atomically(&path, &text).map_err(|source| StateDirError::Write { path, source })
    }
}

/// Whether a directory entry is a state file by its name (not a temporary one).
fn is_state_file(p: &Path) -> bool {
    let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
    name.ends_with(".json") && !name.starts_with('.')
}

/// `robot-<id>.json`, the id's bytes outside `[A-Za-z0-9_-]` escaped as `%XX`; an id
/// whose escaped form is longer than [`MAX_ESCAPED_NAME`] as `robot-sha256-<hex>.json`.
pub fn file_name(robot_id: &str) -> String {
    let mut escaped = String::with_capacity(robot_id.len());
    for b in robot_id.bytes() {
        if b.is_ascii_alphanumeric() || b == b'_' || b == b'-' {
            escaped.push(char::from(b));
        } else {
            escaped.push_str(&format!("%{b:02X}"));
        }
    }
    if escaped.len() > MAX_ESCAPED_NAME {
        format!(
            "robot-sha256-{}.json",
            hex::encode(sha2::Sha256::digest(robot_id.as_bytes()))
        )
    } else {
        format!("robot-{escaped}.json")
    }
}

fn read_state(path: &Path) -> Result<RobotState, StateFileError> {
    let bytes = std::fs::metadata(path).map_err(StateFileError::Read)?.len();
    if bytes > MAX_FILE_BYTES {
        return Err(StateFileError::TooLarge {
            bytes,
            limit: MAX_FILE_BYTES,
        });
    }
    let text = std::fs::read(path).map_err(StateFileError::Read)?;
    let state = parse_any(&text)?;
    let expected = file_name(&state.robot_id);
    if path.file_name().and_then(|n| n.to_str()) != Some(expected.as_str()) {
        return Err(StateFileError::WrongRobot {
            robot_id: state.robot_id,
            expected,
        });
    }
    Ok(state)
}

/// A state's JSON (a state file's text, or a fleet snapshot's) when it is this format and
/// version and holds `robot_id`.
pub fn parse_state(text: &[u8], robot_id: &str) -> Result<RobotState, StateFileError> {
    let state = parse_any(text)?;
    if state.robot_id != robot_id {
        return Err(StateFileError::OtherRobot {
            robot_id: state.robot_id,
            expected: robot_id.to_owned(),
        });
    }
    Ok(state)
}

/// A state's JSON of this format and version, any robot's.
fn parse_any(text: &[u8]) -> Result<RobotState, StateFileError> {
    /// The two fields every version has, read first so that another version is told as such.
    #[derive(Deserialize)]
    struct Header {
        format: String,
        version: u32,
    }
    let header: Header = serde_json::from_slice(text).map_err(StateFileError::Parse)?;
    if header.format != FORMAT || header.version != VERSION {
        return Err(StateFileError::Foreign {
            format: header.format,
            version: header.version,
        });
    }
    serde_json::from_slice(text).map_err(StateFileError::Parse)
}

/// Writes `bytes` to a temporary file beside `path`, syncs it, renames it over `path` and
/// syncs the directory.
fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    let dir = path.parent().unwrap_or(Path::new("."));
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("state");
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    let written = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
        return written;
    }
    // The rename is durable once the directory is synced (not possible everywhere).
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_names_are_safe_and_distinct() {
        assert_eq!(file_name("scout-1"), "robot-scout-1.json");
        assert_eq!(file_name("a/b"), "robot-a%2Fb.json");
        assert_eq!(file_name(".."), "robot-%2E%2E.json");
        assert_ne!(file_name("a b"), file_name("a_b"));
        let long = "é".repeat(64);
        let name = file_name(&long);
        assert!(
            name.starts_with("robot-sha256-") && name.len() < 100,
            "{name}"
        );
    }
}
