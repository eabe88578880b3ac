//! `serve --record DIR`: every robot's frames and results written to MCAP files, so that a
//! run that went wrong can be looked at and replayed against another build or
//! configuration (`stereonav replay`, [`crate::replay`]).
//!
//! One file per robot and run: `DIR/robot-<id>_<UTC start>_<part>.mcap` (the id escaped as
//! the state directory escapes it). Channels, protobuf with `stereonav.proto`'s descriptor
//! set as the schema, so that any MCAP tool decodes them:
//! - `/<robot>/frame`: `stereonav.v1.StereoFrame`, every frame the robot's session took,
//!   as it came (raw or PNG); log time when it arrived, publish time its capture time;
//! - `/<robot>/result`: `stereonav.v1.FrameResult`, written right after the frame it
//!   answers (a frame replaced before it was processed has none);
//! - `/<robot>/state`: `stereonav.v1.RobotStateSnapshot`, the session's state before the
//!   next frame wherever it does not follow from the frames before it: the first frame of
//!   a file, a robot restored from the state directory or taken over from another replica,
//!   a calibration reset, a turn the recorder had to drop. An empty `state_json` means a
//!   new, empty session.
//!
//!
//! Beside them, the Foxglove view of each turn ([`crate::foxglove_view`]), so that the file
//! opens in Foxglove as it is: `/<robot>/left` (`foxglove.RawImage`, or
//! `foxglove.CompressedImage` for PNG frames), `/<robot>/map` (`foxglove.Grid`),
//! `/<robot>/scene` (`foxglove.SceneUpdate`), `/tf` (`foxglove.FrameTransform`) and
//! `/<robot>/log` (`foxglove.Log`). Replay reads only the three channels above.
//!
//! A metadata record `stereonav` names the format ([`FORMAT`]), the build, the robot, the
//! replica and the pipeline configuration (TOML), which replay uses unless told otherwise.
//!
//! The recorder never holds up the pipeline: workers hand each turn (frame, result, and
//! the state when due) to one writer thread over a bounded queue; when it is full the turn
//! is dropped and counted (`stereonav_record_dropped_total`), and that robot's next turn
//! carries its state, so the recording stays replayable. Files are bounded: once one passes
//! `max_file_mb`, the robot's next turn that carries a state starts the next part (asked
//! for at once), so every part replays on its own. A file is finished (summary and index)
//! when it is rotated and when the service stops; one cut short by a crash keeps what was
//! written before its last chunk.

use crate::lock;
use crate::now_ns;
use crate::state_dir::RobotState;
use foxglove::messages as fox;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, mpsc};
use stereonav_proto::{FrameAnswer, FrameRequest, pb};

/// The recording's format, in its `stereonav` metadata record: replay refuses another.
pub const FORMAT: &str = "stereonav-recording/1";
/// The name of the metadata record that describes the recording.
pub const METADATA_NAME: &str = "stereonav";
/// Turns waiting for the writer. At 640 × 480 raw a turn is ~0.6 MB, so the queue holds up
/// to ~20 MB, about a second of four robots at 10 Hz: enough to ride out a slow disk for a
/// moment, small enough that a stalled one costs dropped turns, not memory.
const QUEUE_TURNS: usize = 32;
/// Target size of an MCAP chunk: what a crash can lose of a file at most.
const CHUNK_BYTES: u64 = 1 << 20;

/// `[record]` of the service's configuration (`--record DIR` sets `dir`).
#[derive(Debug, Clone, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecordConfig {
    /// Where the recordings go; `None`: no recording.
    pub dir: Option<PathBuf>,
    /// A file is continued in a new part once it passes this size, MiB.
    pub max_file_mb: u64,
}

impl Default for RecordConfig {
    fn default() -> Self {
        Self {
            dir: None,
            max_file_mb: 512,
        }
    }
}

/// Why recording cannot start.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("cannot create the recording folder {}", dir.display())]
    CreateDir {
        dir: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("[record] max_file_mb must be at least 1, not {0}")]
    MaxFile(u64),
    #[error("the recording writer thread cannot start")]
    Thread(#[source] std::io::Error),
}

/// Where a session's turn starts from, when it does not follow from the recorded turns
/// before it.
#[derive(Debug)]
pub enum Start {
    /// A new, empty session.
    Fresh,
    /// The session's state just before the turn's frame.
    From(Box<RobotState>),
}

/// What became of a recorded frame.
#[derive(Debug)]
pub enum Outcome {
    Answered(Box<FrameAnswer>),
    /// The result a stream answers for an error (`FrameResult.error`).
    Rejected(Box<pb::FrameResult>),
    /// Replaced by a newer frame before it was processed: no result.
    Replaced,
}

/// One frame of a robot with what came of it.
#[derive(Debug)]
pub struct Turn {
    pub frame: FrameRequest,
    /// When the frame arrived, nanoseconds since the Unix epoch.
    pub received_ns: i64,
    pub outcome: Outcome,
    pub start: Option<Start>,
}

enum Entry {
    Turn(Box<Turn>),
    Stop,
}

/// Hands turns to the writer thread. Cheap to clone.
#[derive(Clone)]
pub struct Recorder {
    tx: mpsc::SyncSender<Entry>,
    /// Robots whose next turn must carry their state (a new part is due).
    wants_state: Arc<Mutex<HashSet<String>>>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder").finish_non_exhaustive()
    }
}

/// What the recording writes into every file's metadata.
#[derive(Debug, Clone, Default)]
pub struct RecordingInfo {
    pub replica_id: String,
    /// The service's pipeline configuration, TOML.
    pub pipeline_toml: String,
}

impl Recorder {
    /// Creates `config.dir` and starts the writer thread; `None` without a folder.
    pub fn start(
        config: &RecordConfig,
        info: RecordingInfo,
    ) -> Result<Option<(Self, std::thread::JoinHandle<()>)>, RecordError> {
        let Some(dir) = &config.dir else {
            return Ok(None);
        };
        if config.max_file_mb == 0 {
            return Err(RecordError::MaxFile(config.max_file_mb));
        }
        std::fs::create_dir_all(dir).map_err(|source| RecordError::CreateDir {
            dir: dir.clone(),
            source,
        })?;
        let (tx, rx) = mpsc::sync_channel(QUEUE_TURNS);
        let recorder = Recorder {
            tx,
            wants_state: Arc::default(),
        };
        let mut writer = Writer {
            dir: dir.clone(),
            run: utc_stamp(now_ns() / 1_000_000_000),
            max_bytes: config.max_file_mb.saturating_mul(1 << 20),
            info,
            files: HashMap::new(),
            parts: HashMap::new(),
            wants_state: recorder.wants_state.clone(),
        };
        let handle = std::thread::Builder::new()
            .name("stereonav-recorder".into())
            .spawn(move || writer.run(&rx))
            .map_err(RecordError::Thread)?;
        tracing::info!(dir = %dir.display(), "recording every robot's frames and results");
        Ok(Some((recorder, handle)))
    }

    /// Whether `robot`'s next turn must carry its state.
    pub fn wants_state(&self, robot: &str) -> bool {
        lock(&self.wants_state).contains(robot)
    }

    /// Hands a turn to the writer without waiting; whether it was taken (a full queue
    /// drops it: the caller counts it, and the robot's next turn must then carry its
    /// state).
    pub fn record(&self, turn: Turn) -> bool {
        self.tx.try_send(Entry::Turn(Box::new(turn))).is_ok()
    }

    /// Finishes every file once the turns already queued are written (blocks until the
    /// writer has them: call it off the async runtime, after the workers stopped).
    pub fn stop(&self) {
        let _ = self.tx.send(Entry::Stop);
    }
}

/// `YYYYmmddTHHMMSSZ` of a Unix time, seconds (the civil-from-days algorithm of
/// H. Hinnant's date library).
fn utc_stamp(unix_s: i64) -> String {
    let (days, secs) = (unix_s.div_euclid(86_400), unix_s.rem_euclid(86_400));
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}{month:02}{day:02}T{:02}{:02}{:02}Z",
        secs / 3600,
        secs % 3600 / 60,
        secs % 60
    )
}

/// The channels of one robot's file.
struct Channels {
    frame: u16,
    result: u16,
    state: u16,
    view: ViewChannels,
}

/// The Foxglove channels of one robot's file.
struct ViewChannels {
    left_raw: u16,
    left_png: u16,
    map: u16,
    scene: u16,
    tf: u16,
    log: u16,
}

struct RobotFile {
    mcap: mcap::Writer<BufWriter<File>>,
    path: PathBuf,
    channels: Channels,
    /// Message bytes written to this part.
    bytes: u64,
    sequence: u32,
}

struct Writer {
    dir: PathBuf,
    /// When this run started, in every file's name.
    run: String,
    max_bytes: u64,
    info: RecordingInfo,
    files: HashMap<String, RobotFile>,
    /// The last part number each robot's files took in this run.
    parts: HashMap<String, u32>,
    wants_state: Arc<Mutex<HashSet<String>>>,
}

/// Why a file could not be written (logged by the writer, which goes on).
#[derive(Debug, thiserror::Error)]
enum WriteError {
    #[error("cannot create {}", path.display())]
    Create {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("MCAP")]
    Mcap(#[from] mcap::McapError),
}

impl Writer {
    fn run(&mut self, rx: &mpsc::Receiver<Entry>) {
        while let Ok(Entry::Turn(turn)) = rx.recv() {
            let robot = turn.frame.robot_id.clone();
            if let Err(e) = self.write_turn(*turn) {
                tracing::warn!(%robot, error = %crate::error_chain(&e), "recording of this robot stopped: its file cannot be written");
                // Its next turn starts a new file, from its state.
                self.files.remove(&robot);
                lock(&self.wants_state).insert(robot);
            }
        }
        for (robot, file) in self.files.drain() {
            finish(&robot, file);
        }
    }

    fn write_turn(&mut self, turn: Turn) -> Result<(), WriteError> {
        let robot = turn.frame.robot_id.clone();
        let rotate = self
            .files
            .get(&robot)
            .is_some_and(|f| f.bytes >= self.max_bytes);
        if turn.start.is_some() && (rotate || !self.files.contains_key(&robot)) {
            if let Some(old) = self.files.remove(&robot) {
                finish(&robot, old);
            }
            // Parts are numbered on for the run, past a file that failed too: a name is
            // never reused (File::create would truncate it).
            let part = *self
                .parts
                .entry(robot.clone())
                .and_modify(|p| *p += 1)
                .or_insert(0);
            let file = self.open(&robot, part)?;
            self.files.insert(robot.clone(), file);
            lock(&self.wants_state).remove(&robot);
        } else if rotate || !self.files.contains_key(&robot) {
            // A file starts only where a state is known: ask the workers for one.
            lock(&self.wants_state).insert(robot.clone());
        }
        let Some(file) = self.files.get_mut(&robot) else {
            return Ok(());
        };
        if let Some(start) = &turn.start {
            let bytes = state_bytes(&robot, start, &self.info.replica_id);
            file.write(
                file.channels.state,
                turn.received_ns,
                turn.received_ns,
                &bytes,
            )?;
        }
        let capture = turn.frame.capture_time_ns;
        let frame = pb::StereoFrame::from(turn.frame);
        let bytes = prost::Message::encode_to_vec(&frame);
        file.write(file.channels.frame, turn.received_ns, capture, &bytes)?;
        let result = match turn.outcome {
            Outcome::Answered(a) => Some(pb::FrameResult::from(a.as_ref())),
            Outcome::Rejected(r) => Some(*r),
            Outcome::Replaced => None,
        };
        let answered_ns = now_ns();
        if let Some(r) = &result {
            let bytes = prost::Message::encode_to_vec(r);
            file.write(file.channels.result, answered_ns, capture, &bytes)?;
        }
        let view = crate::foxglove_view::turn_view(&frame, result.as_ref());
        file.write_view(&view, answered_ns, capture)?;
        Ok(())
    }

    fn open(&self, robot: &str, part: u32) -> Result<RobotFile, WriteError> {
        let stem = crate::state_dir::file_name(robot);
        let stem = stem.strip_suffix(".json").unwrap_or(&stem);
        let path = self.dir.join(format!("{stem}_{}_{part:03}.mcap", self.run));
        let out = File::create(&path).map_err(|source| WriteError::Create {
            path: path.clone(),
            source,
        })?;
        let mut mcap = mcap::WriteOptions::new()
            .compression(None)
            .chunk_size(Some(CHUNK_BYTES))
            .profile("")
            .library(concat!("stereonav ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(out))?;
        let metadata = BTreeMap::from([
            ("format".to_owned(), FORMAT.to_owned()),
            ("version".to_owned(), env!("CARGO_PKG_VERSION").to_owned()),
            ("robot_id".to_owned(), robot.to_owned()),
            ("replica_id".to_owned(), self.info.replica_id.clone()),
            ("part".to_owned(), part.to_string()),
            ("pipeline".to_owned(), self.info.pipeline_toml.clone()),
        ]);
        mcap.write_metadata(&mcap::records::Metadata {
            name: METADATA_NAME.to_owned(),
            metadata,
        })?;
        let channels = add_channels(&mut mcap, robot)?;
        tracing::info!(%robot, path = %path.display(), "recording");
        Ok(RobotFile {
            mcap,
            path,
            channels,
            bytes: 0,
            sequence: 0,
        })
    }
}

/// The schemas and the three channels of a robot's file.
fn add_channels(
    mcap: &mut mcap::Writer<BufWriter<File>>,
    robot: &str,
) -> Result<Channels, mcap::McapError> {
    let descriptors = stereonav_proto::FILE_DESCRIPTOR_SET;
    let none = BTreeMap::new();
    let mut channel = |message: &str, topic: &str| -> Result<u16, mcap::McapError> {
        let schema =
            mcap.add_schema(&format!("stereonav.v1.{message}"), "protobuf", descriptors)?;
        mcap.add_channel(schema, &format!("/{robot}/{topic}"), "protobuf", &none)
    };
    let (frame, result, state) = (
        channel("StereoFrame", "frame")?,
        channel("FrameResult", "result")?,
        channel("RobotStateSnapshot", "state")?,
    );
    let view = ViewChannels {
        left_raw: view_channel::<fox::RawImage>(mcap, &format!("/{robot}/left"))?,
        left_png: view_channel::<fox::CompressedImage>(mcap, &format!("/{robot}/left"))?,
        map: view_channel::<fox::Grid>(mcap, &format!("/{robot}/map"))?,
        scene: view_channel::<fox::SceneUpdate>(mcap, &format!("/{robot}/scene"))?,
        tf: view_channel::<fox::FrameTransform>(mcap, "/tf")?,
        log: view_channel::<fox::Log>(mcap, &format!("/{robot}/log"))?,
    };
    Ok(Channels {
        frame,
        result,
        state,
        view,
    })
}

/// A channel of Foxglove's message type `T` (its protobuf schema from the `foxglove` crate).
fn view_channel<T: foxglove::Encode>(
    mcap: &mut mcap::Writer<BufWriter<File>>,
    topic: &str,
) -> Result<u16, mcap::McapError> {
    let schema = match T::get_schema() {
        Some(s) => mcap.add_schema(&s.name, &s.encoding, &s.data)?,
        None => 0,
    };
    mcap.add_channel(schema, topic, &T::get_message_encoding(), &BTreeMap::new())
}

/// A Foxglove message's bytes (they are protobuf messages).
fn encoded(message: &impl prost::Message) -> Vec<u8> {
    message.encode_to_vec()
}

impl RobotFile {
    /// Writes a turn's Foxglove messages.
    fn write_view(
        &mut self,
        view: &crate::foxglove_view::TurnView,
        log_time_ns: i64,
        capture_ns: i64,
    ) -> Result<(), mcap::McapError> {
        let c = &self.channels.view;
        let (left_raw, left_png, map, scene, tf, log) =
            (c.left_raw, c.left_png, c.map, c.scene, c.tf, c.log);
        let mut messages = Vec::new();
        match &view.left {
            Some(crate::foxglove_view::LeftImage::Raw(image)) => {
                messages.push((left_raw, encoded(image)));
            }
            Some(crate::foxglove_view::LeftImage::Png(image)) => {
                messages.push((left_png, encoded(image)));
            }
            None => {}
        }
        if let Some(grid) = &view.map {
            messages.push((map, encoded(grid)));
        }
        if !view.scene.entities.is_empty() || !view.transforms.is_empty() {
            messages.push((scene, encoded(&view.scene)));
        }
        for t in &view.transforms {
            messages.push((tf, encoded(t)));
        }
        for l in &view.logs {
            messages.push((log, encoded(l)));
        }
        for (channel, bytes) in messages {
            self.write(channel, log_time_ns, capture_ns, &bytes)?;
        }
        Ok(())
    }

    fn write(
        &mut self,
        channel_id: u16,
        log_time_ns: i64,
        publish_time_ns: i64,
        data: &[u8],
    ) -> Result<(), mcap::McapError> {
        self.mcap.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id,
                sequence: self.sequence,
                log_time: u64::try_from(log_time_ns).unwrap_or(0),
                publish_time: u64::try_from(publish_time_ns).unwrap_or(0),
            },
            data,
        )?;
        self.sequence = self.sequence.wrapping_add(1);
        self.bytes += data.len() as u64;
        Ok(())
    }
}

/// A `RobotStateSnapshot` of where a turn starts (empty `state_json`: a new session).
fn state_bytes(robot: &str, start: &Start, replica: &str) -> Vec<u8> {
    match start {
        Start::From(state) => crate::fleet::encode_state(state, replica)
            .map(|(_, bytes)| bytes)
            .unwrap_or_default(),
        Start::Fresh => prost::Message::encode_to_vec(&pb::RobotStateSnapshot {
            robot_id: robot.to_owned(),
            replica_id: replica.to_owned(),
            saved_unix_ns: now_ns(),
            state_json: Vec::new(),
        }),
    }
}

/// Writes a file's summary and closes it.
fn finish(robot: &str, mut file: RobotFile) {
    match file.mcap.finish() {
        Ok(_) => {
            tracing::info!(%robot, path = %file.path.display(), bytes = file.bytes, "recording finished")
        }
        Err(e) => {
            tracing::warn!(%robot, path = %file.path.display(), error = %crate::error_chain(&e), "recording not finished: the file lacks its summary")
        }
    }
}

/// The recordings in `dir` (for tests and tools): `.mcap` files, sorted by name.
pub fn recordings(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The frames and the topic of the first message of each recording in `dir`.
    fn read_back(dir: &Path) -> Result<Vec<(usize, String)>, Box<dyn std::error::Error>> {
        let mut files = Vec::new();
        for path in recordings(dir)? {
            let bytes = std::fs::read(&path)?;
            let mut first = None;
            let mut frames = 0;
            for message in mcap::MessageStream::new(&bytes)? {
                let message = message?;
                first.get_or_insert_with(|| message.channel.topic.clone());
                frames += usize::from(message.channel.topic.ends_with("/frame"));
            }
            files.push((frames, first.unwrap_or_default()));
        }
        Ok(files)
    }

    #[test]
    fn a_full_file_goes_on_in_a_new_part_that_starts_with_a_state()
    -> Result<(), Box<dyn std::error::Error>> {
        let dir = std::env::temp_dir().join(format!("stereonav-record-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let config = RecordConfig {
            dir: Some(dir.clone()),
            max_file_mb: 1,
        };
        let (recorder, thread) =
            Recorder::start(&config, RecordingInfo::default())?.ok_or("not started")?;
        // 160 × 120 pairs, 38 KB a frame: a part holds about 27 of them.
        const TURNS: u64 = 70;
        for sequence in 1..=TURNS {
            let with_state = sequence == 1 || recorder.wants_state("r");
            loop {
                let turn = Turn {
                    frame: crate::sessions::testing::frame("r", sequence)?,
                    received_ns: 1_000 + sequence as i64,
                    outcome: Outcome::Replaced,
                    start: with_state.then_some(Start::Fresh),
                };
                if recorder.record(turn) {
                    break;
                }
                std::thread::sleep(std::time::Duration::from_millis(1));
            }
            // Let the writer catch up, so that a part's end is seen by the next turn.
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
        recorder.stop();
        thread.join().map_err(|_| "the writer panicked")?;
        let files = read_back(&dir)?;
        assert!(files.len() >= 2, "{files:?}");
        assert_eq!(files.iter().map(|f| f.0).sum::<usize>(), TURNS as usize);
        for (frames, first) in &files {
            assert_eq!(first, "/r/state", "{files:?}");
            assert!(*frames <= 35, "a part went far past its size: {files:?}");
        }
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }

    #[test]
    fn utc_stamps_are_calendar_dates() {
        assert_eq!(utc_stamp(0), "19700101T000000Z");
        // 2026-12-17 10:20:30 UTC.
        assert_eq!(utc_stamp(1_797_502_830), "20261217T102030Z");
        // A leap day.
        assert_eq!(utc_stamp(951_782_400), "20000229T000000Z");
    }
}
