//! loggrip-record: the protocol messages of each machine session as a Rerun recording.
//!
//! [`Recorder`] takes what an operator receives (key and payload of every sample, liveliness
//! changes) and writes, per machine session (site, machine, edge epoch), one `.rrd` file under
//! its directory, and can also stream to a live viewer. It knows no Zenoh: the operator feeds
//! it, tests feed it encoded messages directly.
//!
//! What a recording holds (entity paths, world frame z up):
//! - `world/camera`: the camera pose (`Transform3D`, world from camera) and, under it,
//!   `world/camera/image` the pinhole at the JPEG's resolution with the `EncodedImage`, its
//!   `segmentation` (`SegmentationImage`, class id = track id, an `AnnotationContext` with one
//!   class per track) and `boxes` (`Boxes2D` labelled with track, score and verdict);
//! - `world/trajectory`: the camera path (`LineStrips3D`);
//! - `world/logs`: the points of each track (`Points3D`, class id = track id);
//! - `world/candidates`: each candidate's grip point and axis (`Arrows3D`), coloured by state
//!   (proposed graspable, proposed not graspable, other, approved, done, failed);
//! - `world/grapple`: the grapple's graspable region (condition E's polygon at both arms) at the
//!   proposed grip;
//! - `log`: events, accepted and rejected commands, status issues (`TextLog`);
//! - `metrics/latency_ms`, `metrics/frame_rate_hz`, `metrics/bandwidth_kbit_s` (`Scalars`).
//!
//! Timelines: `frame` (the edge's frame number) and `capture_time` (the edge's capture clock).
//! The recording is flushed at least once a second, so a killed operator loses at most about a
//! second (docs/operator.md says what a reader makes of the truncated file).

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use loggrip_common::graspable::{self, Grapple};
use loggrip_common::protocol::edge_to_operator::{
    CameraFrame, Detections, EdgeEvent, EdgeStatus, GraspClass, GripCandidates, LogCloud,
};
use loggrip_common::protocol::keys::{self, Channel, MachineKeys};
use loggrip_common::protocol::{self, CandidateId, Envelope, SessionEpoch, TrackId, WireMessage};
use nalgebra::{Point3, Vector3};

/// The Rerun SDK this recorder is built with (the operator hosts its web viewer through it).
pub use rerun;

/// Where recordings go.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct RecordConfig {
    /// Write one `.rrd` per machine session here.
    pub dir: Option<PathBuf>,
    /// Also stream to a viewer: `rerun+http://HOST:PORT/proxy` (a running `rerun` viewer).
    pub connect: Option<String>,
}

impl RecordConfig {
    pub fn enabled(&self) -> bool {
        self.dir.is_some() || self.connect.is_some()
    }
}

/// Why the recorder could not record something.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{key}: not a loggrip machine key")]
    ForeignKey { key: String },
    #[error("{key}: {error}")]
    Undecodable {
        key: String,
        error: protocol::ProtocolError,
    },
    #[error("creating the recordings directory {}: {source}", path.display())]
    Dir {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("starting the recording {what}: {detail}")]
    Start { what: String, detail: String },
    #[error("{entity}: {detail}")]
    Log { entity: String, detail: String },
}

/// How often a recording is flushed to its sinks.
pub const FLUSH_EVERY: Duration = Duration::from_secs(1);
/// Camera positions kept for the trajectory strip.
const TRAJECTORY_POINTS: usize = 4000;
/// Tracks kept in the annotation context (the oldest are dropped).
const TRACKS_NAMED: usize = 512;

/// Colours (RGBA) of candidate states.
const GREEN: u32 = 0x2E_CC_40_FF;
const ORANGE: u32 = 0xFF_85_1B_FF;
const GREY: u32 = 0xAA_AA_AA_FF;
const DARK: u32 = 0x55_55_55_FF;
const BLUE: u32 = 0x00_74_D9_FF;
const RED: u32 = 0xFF_41_36_FF;
const PURPLE: u32 = 0xB1_0D_C9_FF;

/// Where a candidate stands, as far as the recording knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum CandidateState {
    Approved,
    Done,
    Failed,
}

/// One machine session's recording.
struct Session {
    epoch: SessionEpoch,
    stream: rerun::RecordingStream,
    path: Option<PathBuf>,
    last_flush: Instant,
    trajectory: Vec<[f32; 3]>,
    tracks_named: BTreeSet<u64>,
    /// The latest detections, kept until the camera frame of the same number arrives.
    detections: Option<Detections>,
    candidate_states: HashMap<CandidateId, CandidateState>,
    /// The controlling operator's choices as the edge last announced them.
    selected_track: Option<TrackId>,
    rejected_tracks: BTreeSet<TrackId>,
    bytes_since: u64,
    bytes_window_start: Instant,
    messages: u64,
}

/// Protocol messages in, Rerun recordings out.
pub struct Recorder {
    config: RecordConfig,
    grapple: Grapple,
    sessions: BTreeMap<(String, String), Session>,
    /// Recordings finished (machine restarted or went offline), with their paths.
    finished: Vec<PathBuf>,
}

impl Recorder {
    /// A recorder; creates the directory if needed.
    pub fn new(config: RecordConfig) -> Result<Self, RecordError> {
        if let Some(dir) = &config.dir {
            std::fs::create_dir_all(dir).map_err(|source| RecordError::Dir {
                path: dir.clone(),
                source,
            })?;
        }
        Ok(Self {
            config,
            grapple: Grapple::default(),
            sessions: BTreeMap::new(),
            finished: Vec::new(),
        })
    }

    /// The `.rrd` files written so far (open and finished).
    pub fn files(&self) -> Vec<PathBuf> {
        let mut v = self.finished.clone();
        v.extend(self.sessions.values().filter_map(|s| s.path.clone()));
        v
    }

    /// Records one sample (`key`, `payload`) received at `now`.
    pub fn sample(&mut self, key: &str, payload: &[u8], now: Instant) -> Result<(), RecordError> {
        let (machine, channel) = keys::parse(key).ok_or_else(|| RecordError::ForeignKey {
            key: key.to_owned(),
        })?;
        match channel {
            Channel::Status => {
                let env = decode::<EdgeStatus>(key, payload)?;
                self.session(&machine, env.header.epoch, now)?
                    .status(&env, payload.len());
            }
            Channel::Detections => {
                let env = decode::<Detections>(key, payload)?;
                self.session(&machine, env.header.epoch, now)?
                    .detections(env, payload.len());
            }
            Channel::Candidates => {
                let env = decode::<GripCandidates>(key, payload)?;
                let grapple = self.grapple;
                self.session(&machine, env.header.epoch, now)?.candidates(
                    &env,
                    &grapple,
                    payload.len(),
                );
            }
            Channel::Events => {
                let env = decode::<EdgeEvent>(key, payload)?;
                self.session(&machine, env.header.epoch, now)?
                    .event(&env, payload.len());
            }
            Channel::CameraJpeg => {
                let env = decode::<CameraFrame>(key, payload)?;
                self.session(&machine, env.header.epoch, now)?
                    .camera(&env, payload.len());
            }
            Channel::Cloud => {
                let env = decode::<LogCloud>(key, payload)?;
                self.session(&machine, env.header.epoch, now)?
                    .cloud(&env, payload.len());
            }
            Channel::Command | Channel::Alive | Channel::OperatorHeartbeat => {}
        }
        self.flush_due(now);
        Ok(())
    }

    /// A machine went offline (its liveliness token is gone): its recording is finished.
    pub fn offline(&mut self, key: &str) {
        if let Some((machine, _)) = keys::parse(key) {
            let id = (machine.site.to_string(), machine.machine.to_string());
            if let Some(session) = self.sessions.remove(&id) {
                self.finish(session, "the machine went offline");
            }
        }
    }

    /// Flushes every recording not flushed for [`FLUSH_EVERY`].
    pub fn flush_due(&mut self, now: Instant) {
        for s in self.sessions.values_mut() {
            if now.saturating_duration_since(s.last_flush) >= FLUSH_EVERY {
                s.last_flush = now;
                if let Err(e) = s.stream.flush_blocking() {
                    tracing::warn!("flushing a recording: {e}");
                }
            }
        }
    }

    /// Finishes every recording (flushes and closes the files).
    pub fn close(&mut self) {
        let sessions = std::mem::take(&mut self.sessions);
        for (_, s) in sessions {
            self.finish(s, "the operator stopped");
        }
    }

    fn finish(&mut self, session: Session, why: &str) {
        session
            .stream
            .log(
                "log",
                &rerun::TextLog::new(format!("recording ends: {why}")).with_level("INFO"),
            )
            .unwrap_or_else(|e| tracing::warn!("{e}"));
        if let Err(e) = session.stream.flush_blocking() {
            tracing::warn!("flushing a recording: {e}");
        }
        if let Some(p) = session.path {
            tracing::info!("recording {} finished ({why})", p.display());
            self.finished.push(p);
        }
    }

    /// The session of `machine` with `epoch`, starting a new recording for a new epoch.
    fn session(
        &mut self,
        machine: &MachineKeys,
        epoch: SessionEpoch,
        now: Instant,
    ) -> Result<&mut Session, RecordError> {
        let id = (machine.site.to_string(), machine.machine.to_string());
        if self.sessions.get(&id).is_some_and(|s| s.epoch != epoch)
            && let Some(old) = self.sessions.remove(&id)
        {
            self.finish(old, "the machine restarted (new session epoch)");
        }
        if !self.sessions.contains_key(&id) {
            let session = start(&self.config, machine, epoch, now)?;
            self.sessions.insert(id.clone(), session);
        }
        Ok(self.sessions.get_mut(&id).expect("inserted above"))
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        self.close();
    }
}

fn decode<M: WireMessage>(key: &str, payload: &[u8]) -> Result<Envelope<M>, RecordError> {
    protocol::decode::<M>(payload).map_err(|error| RecordError::Undecodable {
        key: key.to_owned(),
        error,
    })
}

/// The file name of a recording: site, machine, start time (UTC), epoch.
pub fn file_name(machine: &MachineKeys, epoch: SessionEpoch, unix_s: u64) -> String {
    let (y, mo, d, h, mi, s) = civil_from_unix(unix_s);
    format!(
        "{}_{}_{y:04}{mo:02}{d:02}T{h:02}{mi:02}{s:02}Z_{epoch}.rrd",
        machine.site, machine.machine
    )
}

/// UTC calendar date and time of a Unix time (proleptic Gregorian; days from civil, inverted).
fn civil_from_unix(unix_s: u64) -> (i64, u32, u32, u32, u32, u32) {
    let days = (unix_s / 86_400) as i64;
    let rem = unix_s % 86_400;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (
        y,
        m,
        d,
        (rem / 3600) as u32,
        ((rem / 60) % 60) as u32,
        (rem % 60) as u32,
    )
}

fn start(
    config: &RecordConfig,
    machine: &MachineKeys,
    epoch: SessionEpoch,
    now: Instant,
) -> Result<Session, RecordError> {
    let unix_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let name = format!("{}/{}", machine.site, machine.machine);
    let builder = || {
        rerun::RecordingStreamBuilder::new("loggrip")
            .recording_id(format!("{}-{}-{epoch}", machine.site, machine.machine))
            .recording_name(format!("{name} {epoch}"))
            .with_blueprint(blueprint())
    };
    let err = |what: &str, e: &dyn std::fmt::Display| RecordError::Start {
        what: what.to_owned(),
        detail: e.to_string(),
    };
    let path = config
        .dir
        .as_ref()
        .map(|dir| dir.join(file_name(machine, epoch, unix_s)));
    let stream = match (&path, &config.connect) {
        (Some(p), None) => builder()
            .save(p)
            .map_err(|e| err(&p.display().to_string(), &e))?,
        (None, Some(url)) => builder()
            .connect_grpc_opts(url.clone())
            .map_err(|e| err(url, &e))?,
        (Some(p), Some(url)) => {
            let stream = builder()
                .save(p)
                .map_err(|e| err(&p.display().to_string(), &e))?;
            // Both: a second stream for the viewer would duplicate the work; one stream with
            // two sinks keeps them identical.
            let file =
                rerun::sink::FileSink::new(p).map_err(|e| err(&p.display().to_string(), &e))?;
            let grpc = rerun::sink::GrpcSink::new(url.parse().map_err(|e| err(url, &e))?);
            stream.set_sinks((file, grpc));
            stream
        }
        (None, None) => {
            return Err(RecordError::Start {
                what: name,
                detail: "neither a directory nor a viewer to record to".into(),
            });
        }
    };
    if let Some(p) = &path {
        tracing::info!("recording {name} (epoch {epoch}) to {}", p.display());
    }
    let log_static = |entity: &str, a: &dyn rerun::AsComponents| {
        stream
            .log_static(entity, a)
            .unwrap_or_else(|e| tracing::warn!("{entity}: {e}"));
    };
    log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP());
    Ok(Session {
        epoch,
        stream,
        path,
        last_flush: now,
        trajectory: Vec::new(),
        tracks_named: BTreeSet::new(),
        detections: None,
        candidate_states: HashMap::new(),
        selected_track: None,
        rejected_tracks: BTreeSet::new(),
        bytes_since: 0,
        bytes_window_start: now,
        messages: 0,
    })
}

/// The layout: camera view and 3D view side by side, the log and the metrics below.
fn blueprint() -> rerun::blueprint::Blueprint {
    use rerun::blueprint::{
        Blueprint, ContainerLike, Horizontal, Spatial2DView, Spatial3DView, TextLogView,
        TimeSeriesView, Vertical,
    };
    let top: Vec<ContainerLike> = vec![
        Spatial2DView::new("camera")
            .with_origin("world/camera/image")
            .into(),
        Spatial3DView::new("world (z up)")
            .with_origin("world")
            .into(),
    ];
    let bottom: Vec<ContainerLike> = vec![
        TextLogView::new("events and commands")
            .with_origin("log")
            .into(),
        TimeSeriesView::new("metrics").with_origin("metrics").into(),
    ];
    Blueprint::new(Vertical::new([
        Horizontal::new(top).into(),
        Horizontal::new(bottom).into(),
    ]))
}

/// A colour per track id (stable, well spread).
fn track_color(track: u64) -> u32 {
    let h = (track.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40) as u32;
    let (r, g, b) = (h & 0xFF, (h >> 8) & 0xFF, (h >> 16) & 0xFF);
    // Keep them bright enough to see on bark and soil.
    let lift = |c: u32| 64 + c * 191 / 255;
    (lift(r) << 24) | (lift(g) << 16) | (lift(b) << 8) | 0xFF
}

/// Class id of a track in segmentation images and point clouds (0 is background).
fn class_id(track: TrackId) -> u16 {
    (track.0 % u64::from(u16::MAX)) as u16 + 1
}

impl Session {
    fn at(&self, frame_id: u64, capture_time_ns: i64) {
        self.stream.set_time_sequence("frame", frame_id as i64);
        self.stream
            .set_timestamp_nanos_since_epoch("capture_time", capture_time_ns);
    }

    fn log(&self, entity: &str, a: &dyn rerun::AsComponents) {
        if let Err(e) = self.stream.log(entity, a) {
            tracing::warn!("{entity}: {e}");
        }
    }

    fn text(&self, level: &str, line: String) {
        self.log("log", &rerun::TextLog::new(line).with_level(level));
    }

    fn count(&mut self, bytes: usize) {
        self.bytes_since += bytes as u64;
        self.messages += 1;
    }

    fn status(&mut self, env: &Envelope<EdgeStatus>, bytes: usize) {
        self.count(bytes);
        let s = &env.body;
        self.stream
            .set_timestamp_nanos_since_epoch("capture_time", env.header.sent_at_ns);
        self.log(
            "metrics/frame_rate_hz",
            &rerun::Scalars::single(f64::from(s.frame_rate_hz)),
        );
        let elapsed_s = self.bytes_window_start.elapsed().as_secs_f64();
        if elapsed_s >= 0.5 {
            let kbit_s = self.bytes_since as f64 * 8.0 / 1000.0 / elapsed_s;
            self.log("metrics/bandwidth_kbit_s", &rerun::Scalars::single(kbit_s));
            self.bytes_since = 0;
            self.bytes_window_start = Instant::now();
        }
        for issue in &s.issues {
            self.text("WARN", format!("status: {issue}"));
        }
    }

    fn detections(&mut self, env: Envelope<Detections>, bytes: usize) {
        self.count(bytes);
        let d = &env.body;
        self.at(d.frame_id, d.capture_time_ns);
        let latency_ms = (protocol::unix_now_ns() - d.capture_time_ns) as f64 / 1e6;
        self.log("metrics/latency_ms", &rerun::Scalars::single(latency_ms));
        let p = &d.world_from_camera;
        let t = p.translation_m.map(|v| v as f32);
        let q = p.rotation_xyzw.map(|v| v as f32);
        self.log(
            "world/camera",
            &rerun::Transform3D::from_translation_rotation(t, rerun::Quaternion::from_xyzw(q)),
        );
        if self.trajectory.len() == TRAJECTORY_POINTS {
            self.trajectory.remove(0);
        }
        self.trajectory.push(t);
        if d.frame_id.is_multiple_of(15) {
            self.log(
                "world/trajectory",
                &rerun::LineStrips3D::new([self.trajectory.clone()])
                    .with_colors([rerun::Color::from_u32(GREY)]),
            );
        }
        let new_tracks: Vec<u64> = d
            .logs
            .iter()
            .map(|l| l.track_id.0)
            .filter(|t| !self.tracks_named.contains(t))
            .collect();
        if !new_tracks.is_empty() {
            self.tracks_named.extend(new_tracks);
            while self.tracks_named.len() > TRACKS_NAMED {
                self.tracks_named.pop_first();
            }
            // Class 0 (no log) is drawn fully transparent; an undescribed class would get an
            // automatic colour and tint the whole picture.
            let background: rerun::datatypes::ClassDescription = (
                0u16,
                "background",
                rerun::datatypes::Rgba32::from_unmultiplied_rgba(0, 0, 0, 0),
            )
                .into();
            let classes: Vec<rerun::datatypes::ClassDescription> = std::iter::once(background)
                .chain(self.tracks_named.iter().map(|&t| {
                    (
                        class_id(TrackId(t)),
                        format!("T{t}").as_str(),
                        rerun::datatypes::Rgba32::from(track_color(t)),
                    )
                        .into()
                }))
                .collect();
            self.log("world", &rerun::AnnotationContext::new(classes));
        }
        self.detections = Some(env.body);
    }

    fn candidates(&mut self, env: &Envelope<GripCandidates>, grapple: &Grapple, bytes: usize) {
        self.count(bytes);
        let c = &env.body;
        self.at(c.frame_id, c.capture_time_ns);
        let mut origins = Vec::new();
        let mut vectors = Vec::new();
        let mut colors = Vec::new();
        let mut labels = Vec::new();
        for cand in &c.candidates {
            let proposed = c.proposed == Some(cand.id);
            let rejected = cand
                .track_ids
                .iter()
                .any(|t| self.rejected_tracks.contains(t));
            let color = match (self.candidate_states.get(&cand.id), proposed) {
                (Some(CandidateState::Approved), _) => BLUE,
                (Some(CandidateState::Done), _) => DARK,
                (Some(CandidateState::Failed), _) => RED,
                (None, _) if rejected => PURPLE,
                (None, true) if cand.grasp.verdict == GraspClass::Graspable => GREEN,
                (None, true) => ORANGE,
                (None, false) => GREY,
            };
            let p = cand.grip_surface_world_m;
            let a = cand.axis_world;
            // The axis drawn 1 m long through the grip point.
            origins.push([
                (p[0] - 0.5 * a[0]) as f32,
                (p[1] - 0.5 * a[1]) as f32,
                (p[2] - 0.5 * a[2]) as f32,
            ]);
            vectors.push(a.map(|v| v as f32));
            colors.push(rerun::Color::from_u32(color));
            let selected = self
                .selected_track
                .is_some_and(|t| cand.track_ids.contains(&t));
            labels.push(format!(
                "{}{}{} {:?} {:.1} m",
                cand.id,
                if proposed { " (proposed)" } else { "" },
                if rejected {
                    " (rejected)"
                } else if selected {
                    " (selected)"
                } else {
                    ""
                },
                cand.grasp.verdict,
                cand.range_m
            ));
        }
        self.log(
            "world/candidates",
            &rerun::Arrows3D::from_vectors(vectors)
                .with_origins(origins)
                .with_colors(colors)
                .with_labels(labels),
        );
        let region = c
            .proposed
            .and_then(|id| c.candidates.iter().find(|x| x.id == id))
            .and_then(|cand| grapple_region(grapple, cand.grip_surface_world_m, cand.axis_world));
        match region {
            Some(strips) => self.log(
                "world/grapple",
                &rerun::LineStrips3D::new(strips).with_colors([rerun::Color::from_u32(GREEN)]),
            ),
            None => self.log("world/grapple", &rerun::Clear::flat()),
        }
    }

    fn event(&mut self, env: &Envelope<EdgeEvent>, bytes: usize) {
        self.count(bytes);
        self.stream
            .set_timestamp_nanos_since_epoch("capture_time", env.header.sent_at_ns);
        let level = match &env.body {
            EdgeEvent::GripStarted { candidate, .. } => {
                self.candidate_states
                    .insert(*candidate, CandidateState::Approved);
                "INFO"
            }
            EdgeEvent::GripDone { candidate, .. } => {
                self.candidate_states
                    .insert(*candidate, CandidateState::Done);
                "INFO"
            }
            EdgeEvent::GripFailed { candidate, .. } => {
                self.candidate_states
                    .insert(*candidate, CandidateState::Failed);
                "WARN"
            }
            EdgeEvent::CommandRejected { .. } => "WARN",
            EdgeEvent::ChoicesChanged {
                selected_track,
                rejected_tracks,
            } => {
                self.selected_track = *selected_track;
                self.rejected_tracks = rejected_tracks.iter().copied().collect();
                "INFO"
            }
            EdgeEvent::LogLoaded { .. }
            | EdgeEvent::CommandAccepted { .. }
            | EdgeEvent::ModeChanged { .. }
            | EdgeEvent::ControlChanged { .. } => "INFO",
        };
        self.text(level, env.body.describe());
    }

    fn camera(&mut self, env: &Envelope<CameraFrame>, bytes: usize) {
        self.count(bytes);
        let f = &env.body;
        self.at(f.frame_id, f.capture_time_ns);
        let scale = f.width as f32 / f.source_width as f32;
        let [fx, fy, cx, cy] = f.source_intrinsics_px;
        self.log(
            "world/camera/image",
            &rerun::Pinhole::from_focal_length_and_resolution(
                [fx * scale, fy * scale],
                [f.width as f32, f.height as f32],
            )
            .with_principal_point([cx * scale, cy * scale]),
        );
        self.log(
            "world/camera/image",
            &rerun::EncodedImage::from_file_contents(f.jpeg.clone()),
        );
        let Some(d) = self.detections.take_if(|d| d.frame_id == f.frame_id) else {
            return;
        };
        let (w, h) = (f.width as usize, f.height as usize);
        let (sw, sh) = (d.image_width as f32, d.image_height as f32);
        let (sx, sy) = (w as f32 / sw, h as f32 / sh);
        let mut ids = vec![0u16; w * h];
        let mut mins = Vec::new();
        let mut sizes = Vec::new();
        let mut class_ids = Vec::new();
        let mut labels = Vec::new();
        for log in &d.logs {
            let id = class_id(log.track_id);
            for p in log.mask.to_sorted_pixels(log.bbox, d.image_width) {
                let (u, v) = (p % d.image_width, p / d.image_width);
                let (x, y) = ((u as f32 * sx) as usize, (v as f32 * sy) as usize);
                if x < w && y < h {
                    ids[y * w + x] = id;
                }
            }
            let b = log.bbox;
            mins.push([b.u_min as f32 * sx, b.v_min as f32 * sy]);
            sizes.push([
                (b.u_max - b.u_min + 1) as f32 * sx,
                (b.v_max - b.v_min + 1) as f32 * sy,
            ]);
            class_ids.push(id);
            labels.push(format!("{} {:.2}", log.track_id, log.score));
        }
        let bytes: Vec<u8> = ids.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.log(
            "world/camera/image/segmentation",
            &rerun::SegmentationImage::new(
                bytes,
                rerun::datatypes::ImageFormat::segmentation(
                    [w as u32, h as u32],
                    rerun::datatypes::ChannelDatatype::U16,
                ),
            )
            .with_opacity(0.5),
        );
        self.log(
            "world/camera/image/boxes",
            &rerun::Boxes2D::from_mins_and_sizes(mins, sizes)
                .with_class_ids(class_ids)
                .with_labels(labels),
        );
    }

    fn cloud(&mut self, env: &Envelope<LogCloud>, bytes: usize) {
        self.count(bytes);
        let c = &env.body;
        self.at(c.frame_id, c.capture_time_ns);
        let mut points = Vec::new();
        let mut class_ids = Vec::new();
        for log in &c.logs {
            let id = class_id(log.track_id);
            for q in &log.points {
                points.push(c.point_world_m(*q).map(|v| v as f32));
                class_ids.push(id);
            }
        }
        self.log(
            "world/logs",
            &rerun::Points3D::new(points)
                .with_class_ids(class_ids)
                .with_radii([0.015]),
        );
    }
}

/// Condition E's polygon of the grapple placed at `grip` along `axis`, at both arms
/// (`z = ±W/2`), in world coordinates; `None` for a degenerate pose.
fn grapple_region(grapple: &Grapple, grip: [f64; 3], axis: [f64; 3]) -> Option<Vec<Vec<[f32; 3]>>> {
    let world_from_grapple =
        graspable::world_from_grapple(&Point3::from(grip), &Vector3::from(axis))?;
    let polygon = grapple.sweep_polygon();
    let strips = [-0.5, 0.5]
        .iter()
        .map(|side| {
            let z = side * grapple.arm_width_m;
            polygon
                .iter()
                .chain(polygon.first())
                .map(|p| {
                    let w = world_from_grapple * Point3::new(p.x, p.y, z);
                    [w.x as f32, w.y as f32, w.z as f32]
                })
                .collect()
        })
        .collect();
    Some(strips)
}

/// The recordings under `dir` (for tests and tools): `.rrd` files, sorted.
pub fn recordings_in(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "rrd"))
        .collect();
    v.sort();
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_names_say_site_machine_and_start_time() {
        let m = MachineKeys::new("north".parse().unwrap(), "fw-2".parse().unwrap());
        // 2026-12-15 02:40:00 UTC.
        assert_eq!(
            file_name(&m, SessionEpoch(0xAB), 1_797_292_800 + 2 * 3600 + 40 * 60),
            format!("north_fw-2_20261215T024000Z_{}.rrd", SessionEpoch(0xAB))
        );
        assert_eq!(civil_from_unix(0), (1970, 1, 1, 0, 0, 0));
        assert_eq!(civil_from_unix(951_782_400), (2000, 2, 29, 0, 0, 0));
    }

    #[test]
    fn track_colours_are_opaque_and_differ() {
        let c: BTreeSet<u32> = (1..50).map(track_color).collect();
        assert!(c.len() > 45);
        assert!(c.iter().all(|c| c & 0xFF == 0xFF));
        assert_eq!(class_id(TrackId(0)), 1);
    }

    #[test]
    fn the_grapple_region_surrounds_the_grip_point() {
        let g = Grapple::default();
        let strips = grapple_region(&g, [5.0, 1.0, 0.3], [0.0, 1.0, 0.0]).unwrap();
        assert_eq!(strips.len(), 2);
        for strip in &strips {
            assert_eq!(strip.len(), 9, "8 corners, closed");
            // Within the opening and the arm length of the grip point.
            for p in strip {
                let d = ((p[0] - 5.0).powi(2) + (p[2] - 0.3).powi(2)).sqrt();
                assert!(d < 1.2, "{p:?}");
                assert!((p[1] - 1.0).abs() <= 0.21, "{p:?}");
            }
        }
        assert!(grapple_region(&g, [5.0, 1.0, 0.3], [0.0, 0.0, 1.0]).is_none());
    }
}
