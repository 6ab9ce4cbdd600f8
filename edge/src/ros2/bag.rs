//! `--source mcap:FILE`: a ROS 2 bag in MCAP (CDR messages) as a frame source. The file is
//! streamed, never loaded whole; chunks may be zstd or lz4 compressed. Truth for `eval` comes
//! from a recording directory beside it (`--truth DIR`, or `FILE` without `.mcap` plus
//! `.truth/` when that exists), matched by stamp.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader};

use super::assemble::{AssembleConfig, AssembleStats, Assembler};
use crate::frame::{CameraIntrinsics, Frame, LogTruth};
use crate::recording::RecordingTruth;
use crate::sim::source::{FrameSource, SourceError};

/// Reads the messages of an MCAP file in file order: `(topic, schema name, payload)`.
struct McapMessages {
    path: PathBuf,
    file: BufReader<File>,
    reader: LinearReader,
    /// Channel id -> (topic, schema name).
    channels: HashMap<u16, (String, Option<String>)>,
    schemas: HashMap<u16, String>,
    done: bool,
}

/// One message of the file.
struct McapMessage {
    topic: String,
    schema: Option<String>,
    data: Vec<u8>,
}

impl McapMessages {
    fn open(path: &Path) -> Result<Self, SourceError> {
        let file = File::open(path).map_err(|e| SourceError::Io {
            path: path.to_owned(),
            source: e,
        })?;
        Ok(Self {
            path: path.to_owned(),
            file: BufReader::with_capacity(1 << 20, file),
            reader: LinearReader::new(),
            channels: HashMap::new(),
            schemas: HashMap::new(),
            done: false,
        })
    }

    fn next_message(&mut self) -> Option<Result<McapMessage, SourceError>> {
        while !self.done {
            let event = match self.reader.next_event()? {
                Ok(e) => e,
                Err(e) => {
                    self.done = true;
                    return Some(Err(stream_error(&self.path, e)));
                }
            };
            let (opcode, data) = match event {
                LinearReadEvent::ReadRequest(n) => {
                    let buf = self.reader.insert(n.max(1 << 16));
                    match self.file.read(buf) {
                        Ok(read) => self.reader.notify_read(read),
                        Err(e) => {
                            self.done = true;
                            return Some(Err(SourceError::Io {
                                path: self.path.clone(),
                                source: e,
                            }));
                        }
                    }
                    continue;
                }
                LinearReadEvent::Record { data, opcode } => (opcode, data),
            };
            // Parsed in place: a message's payload is copied once, into the message.
            match mcap::parse_record(opcode, data) {
                Ok(Record::Schema { header, .. }) => {
                    self.schemas.insert(header.id, header.name);
                }
                Ok(Record::Channel(c)) => {
                    let schema = self.schemas.get(&c.schema_id).cloned();
                    self.channels.insert(c.id, (c.topic, schema));
                }
                Ok(Record::Message { header, data }) => {
                    let Some((topic, schema)) = self.channels.get(&header.channel_id) else {
                        return Some(Err(stream_error(
                            &self.path,
                            format!(
                                "message on channel {} before its channel record",
                                header.channel_id
                            ),
                        )));
                    };
                    return Some(Ok(McapMessage {
                        topic: topic.clone(),
                        schema: schema.clone(),
                        data: data.into_owned(),
                    }));
                }
                Ok(_) => {}
                Err(e) => {
                    self.done = true;
                    return Some(Err(stream_error(&self.path, e)));
                }
            }
        }
        None
    }
}

/// An MCAP reading error of the file at `path`.
fn stream_error(path: &Path, detail: impl std::fmt::Display) -> SourceError {
    SourceError::Stream {
        path: path.to_owned(),
        detail: format!("MCAP: {detail}"),
    }
}

/// A ROS 2 bag (MCAP) as a frame source.
pub struct McapSource {
    messages: McapMessages,
    assembler: Assembler,
    intrinsics: CameraIntrinsics,
    truth: Option<RecordingTruth>,
    logs: Option<Vec<LogTruth>>,
    frame_rate_hz: f64,
}

impl McapSource {
    /// Opens `path`; reads ahead to the first camera info (the frames' intrinsics), then starts
    /// over. `truth`: a recording directory with truth files (see [`RecordingTruth`]).
    pub fn open(
        path: &Path,
        config: AssembleConfig,
        truth: Option<&Path>,
    ) -> Result<Self, SourceError> {
        // First pass: the camera info and the frame rate (colour stamps of the first frames).
        let mut probe = McapMessages::open(path)?;
        let mut scout = Assembler::new(config.clone());
        let mut stamps = Vec::new();
        while let Some(m) = probe.next_message() {
            let m = m?;
            if m.topic == scout.topics().colour
                && stamps.len() < 30
                && let Ok(img) = super::msgs::Image::decode(&m.data)
            {
                stamps.push(img.header.stamp_ns);
            }
            let _ = scout.push(&m.topic, m.schema.as_deref(), &m.data);
            if scout.intrinsics().is_some() && stamps.len() >= 30 {
                break;
            }
        }
        let intrinsics = scout.intrinsics().ok_or_else(|| SourceError::NoFrames {
            dir: path.to_owned(),
            detail: format!(
                "no camera info on {} (topics seen: {:?})",
                scout.topics().camera_info,
                scout.stats().messages.keys().collect::<Vec<_>>()
            ),
        })?;
        let frame_rate_hz = match (stamps.first(), stamps.last()) {
            (Some(a), Some(b)) if b > a => (stamps.len() - 1) as f64 / ((b - a) as f64 * 1e-9),
            _ => 15.0,
        };
        let beside = path.with_extension("truth");
        let truth = match truth {
            Some(dir) => Some(RecordingTruth::open(dir)?),
            None if beside.is_dir() => Some(RecordingTruth::open(&beside)?),
            None => None,
        };
        let logs = truth.as_ref().and_then(RecordingTruth::logs);
        let mut assembler = Assembler::new(config);
        assembler.set_intrinsics(intrinsics);
        Ok(Self {
            messages: McapMessages::open(path)?,
            assembler,
            intrinsics,
            truth,
            logs,
            frame_rate_hz,
        })
    }

    /// What was read and dropped so far.
    pub fn stats(&self) -> AssembleStats {
        self.assembler.stats()
    }
}

impl FrameSource for McapSource {
    fn intrinsics(&self) -> CameraIntrinsics {
        self.intrinsics
    }

    fn next_frame(&mut self) -> Option<Result<Frame, SourceError>> {
        loop {
            if let Some(frame) = self.assembler.next_frame() {
                let path = self.messages.path.clone();
                let mut frame = match frame {
                    Ok(f) => f,
                    Err(e) => {
                        return Some(Err(SourceError::Stream {
                            path,
                            detail: e.to_string(),
                        }));
                    }
                };
                if let Some(truth) = &self.truth {
                    match truth.at(frame.stamp_s, &frame.intrinsics) {
                        Ok(t) => frame.truth = t,
                        Err(e) => return Some(Err(e)),
                    }
                }
                return Some(Ok(frame));
            }
            let message = match self.messages.next_message() {
                Some(Ok(m)) => m,
                Some(Err(e)) => return Some(Err(e)),
                None => {
                    // The end of the bag: what was read, used and dropped, once.
                    tracing::info!(
                        "{}: end of the bag; {}",
                        self.messages.path.display(),
                        serde_json::to_string(&self.assembler.stats()).unwrap_or_default()
                    );
                    return None;
                }
            };
            if let Err(e) =
                self.assembler
                    .push(&message.topic, message.schema.as_deref(), &message.data)
            {
                tracing::debug!("{}: {e}", self.messages.path.display());
            }
        }
    }

    fn logs_truth(&self) -> Option<Vec<LogTruth>> {
        self.logs.clone()
    }

    fn frame_rate_hz(&self) -> f64 {
        self.frame_rate_hz
    }

    fn len_hint(&self) -> Option<u64> {
        None
    }
}
