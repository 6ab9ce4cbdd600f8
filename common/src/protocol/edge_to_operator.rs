//! Messages the edge (the machine) sends to operators.
//!
//! Positions are in the world frame (z up, metres) unless a field name says otherwise; the edge's
//! `world_from_camera` pose of each frame travels with its detections so an operator can draw
//! both the camera view and the 3D scene.

use serde::{Deserialize, Serialize};

use super::operator_to_edge::RejectReason;
use super::rle::RleMask;
use super::types::{BoxPx, CandidateId, OperatorId, Pose, TrackId};
pub use crate::graspable::{GraspClass, GraspConditions};

/// What the crane may do. The state machine that moves between modes lives in the edge
/// (docs/safety.md); this is only its name on the wire.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Mode {
    /// Candidates are proposed; the crane never moves on its own.
    Manual,
    /// The crane moves to a candidate only when the controlling operator approves it.
    SemiAuto,
    /// Paused by an operator: no motion until `Resume`.
    Hold,
    /// Emergency stop, latched until the controlling operator sends `ResetEStop`.
    EStop,
}

/// The edge's own judgement of its health.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Health {
    Ok,
    /// Working, but something is off (see `EdgeStatus::issues`): e.g. low frame rate.
    Degraded,
    /// Not producing candidates (see `EdgeStatus::issues`): e.g. the camera is gone.
    Fault,
}

/// A pipeline stage whose latency the edge reports.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Stage {
    Capture,
    Segment,
    Track,
    Grip,
    Publish,
}

/// Latency of one stage over the last status period.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct StageLatency {
    pub stage: Stage,
    pub median_ms: f32,
    pub p95_ms: f32,
}

/// Heartbeat, 1 Hz.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EdgeStatus {
    pub mode: Mode,
    pub health: Health,
    /// Human-readable reasons behind `health`, most important first (at most a few).
    pub issues: Vec<String>,
    /// Frames processed per second over the last status period.
    pub frame_rate_hz: f32,
    pub stage_latency: Vec<StageLatency>,
    /// The operator that holds control, if any.
    pub controller: Option<OperatorId>,
    /// Frames processed since the edge started.
    pub frames_total: u64,
    /// Seconds since the edge started (its monotonic clock).
    pub uptime_s: f64,
    /// Where frames come from, e.g. `sim:sparse`, a recording path, `ros2:`.
    pub source: String,
}

/// Shape of a log estimated from its 3D points in one frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LogSummary {
    pub centroid_world_m: [f64; 3],
    /// Unit direction of the log's long axis.
    pub axis_world: [f32; 3],
    /// Extent of the points along the axis, across it horizontally, and vertically (m).
    pub extent_m: [f32; 3],
    pub point_count: u32,
}

/// One segmented log in one frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DetectedLog {
    pub track_id: TrackId,
    /// Segmenter confidence, 0..=1.
    pub score: f32,
    pub bbox: BoxPx,
    /// The mask inside `bbox`.
    pub mask: RleMask,
    /// Absent when the log had too few valid depth points.
    pub summary: Option<LogSummary>,
}

/// A downsampled camera frame for viewing (its own key, a few per second). The mask overlay is
/// drawn from the masks in [`Detections`] of the same `frame_id`, scaled from the source image
/// size to the JPEG's; nothing is baked into the picture.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraFrame {
    pub frame_id: u64,
    pub capture_time_ns: i64,
    /// Size of the camera image the detections refer to (pixels).
    pub source_width: u32,
    pub source_height: u32,
    /// Pinhole intrinsics of that image: fx, fy, cx, cy (pixels), so that a viewer can place
    /// the picture in 3D. Scale by `width / source_width` for the JPEG.
    pub source_intrinsics_px: [f32; 4],
    /// Size of the JPEG (pixels).
    pub width: u32,
    pub height: u32,
    /// Baseline JPEG, RGB (postcard stores bytes as they are, after a length).
    pub jpeg: Vec<u8>,
}

/// The points of the logs seen in one frame, quantized and downsampled for viewing.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LogCloud {
    pub frame_id: u64,
    pub capture_time_ns: i64,
    /// World position the quantized points are relative to (m).
    pub origin_world_m: [f64; 3],
    /// Size of one quantization step (m): a point is `origin + step * q`.
    pub step_m: f32,
    pub logs: Vec<TrackCloud>,
}

/// One log's points in a [`LogCloud`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrackCloud {
    pub track_id: TrackId,
    /// Quantized world positions (x, y, z steps from the origin).
    pub points: Vec<[i16; 3]>,
}

impl LogCloud {
    /// The world position of a quantized point (m).
    pub fn point_world_m(&self, q: [i16; 3]) -> [f64; 3] {
        let step = f64::from(self.step_m);
        [
            self.origin_world_m[0] + step * f64::from(q[0]),
            self.origin_world_m[1] + step * f64::from(q[1]),
            self.origin_world_m[2] + step * f64::from(q[2]),
        ]
    }
}

/// Every log the edge segmented in one frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Detections {
    pub frame_id: u64,
    /// When the camera captured the frame (Unix time, ns, the edge's clock).
    pub capture_time_ns: i64,
    pub world_from_camera: Pose,
    pub image_width: u32,
    pub image_height: u32,
    pub logs: Vec<DetectedLog>,
}

/// How a candidate's grip was estimated.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum GripMethod {
    /// The published method: nearest surface point to the centroid, PCA axis.
    Paper,
    /// Ground-filtered, whole-log model fused over time.
    Fused,
}

/// The graspable verdict for a candidate.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct GraspVerdict {
    /// Whether the grapple, placed at the estimate, would close around the log as the edge
    /// estimated it (METHOD.md; the same classes the evaluation uses against the truth).
    pub verdict: GraspClass,
    /// Which of the paper's conditions A..G held at the estimated log centre.
    pub conditions: GraspConditions,
    /// Probability of a successful grip given the estimate's uncertainty, when the method
    /// knows its uncertainty.
    pub probability: Option<f32>,
}

/// One-sigma uncertainty of a grip point in the log frame (m): along each axis the half-width
/// that holds 68 % of the error, which for a normal error is its standard deviation (along the
/// axis an error with two modes, the large end taken for the small one now and then, has a
/// root mean square above it).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct GripUncertainty {
    pub radial_m: f32,
    pub axial_m: f32,
    pub vertical_m: f32,
}

/// A place where the grapple could grip one log (or a bundle of adjacent logs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GripCandidate {
    pub id: CandidateId,
    /// The log(s) gripped: one, or several for a bundle grip.
    pub track_ids: Vec<TrackId>,
    pub method: GripMethod,
    /// Grip point on the log's (top) surface.
    pub grip_surface_world_m: [f64; 3],
    /// Grip point on the log's axis, when the method models the axis.
    pub grip_axis_world_m: Option<[f64; 3]>,
    /// Unit direction of the log's axis.
    pub axis_world: [f64; 3],
    /// Distance from the camera to the grip point (m).
    pub range_m: f32,
    pub grasp: GraspVerdict,
    pub uncertainty: Option<GripUncertainty>,
    /// How long after the envelope's send time the edge will still accept an approval, measured
    /// on the edge's monotonic clock (the operator's clock is never trusted).
    pub ttl_ms: u32,
}

/// The candidates of one frame and the one the edge proposes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GripCandidates {
    pub frame_id: u64,
    pub capture_time_ns: i64,
    pub candidates: Vec<GripCandidate>,
    /// The candidate the edge would grip; one of `candidates`, or none.
    pub proposed: Option<CandidateId>,
}

/// Something that happened on the edge, worth a line in every operator's log.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum EdgeEvent {
    GripStarted {
        candidate: CandidateId,
        track_ids: Vec<TrackId>,
        by: OperatorId,
    },
    GripDone {
        candidate: CandidateId,
        logs_lifted: u32,
    },
    GripFailed {
        candidate: CandidateId,
        reason: String,
    },
    LogLoaded {
        track_id: TrackId,
    },
    CommandRejected {
        operator: OperatorId,
        /// The command's name (`Approve`, `Hold`, ...).
        command: String,
        reason: RejectReason,
    },
    ModeChanged {
        from: Mode,
        to: Mode,
        by: Option<OperatorId>,
    },
    ControlChanged {
        holder: Option<OperatorId>,
    },
    /// A command the edge accepted (every operator's, so that each view and recording shows
    /// who did what). Published before the events of its effects.
    CommandAccepted {
        operator: OperatorId,
        /// The command's name and argument as people read it (`Approve C12`, `Hold`, ...).
        command: String,
        /// The mode after it.
        mode: Mode,
    },
    /// The controlling operator's choices that steer the edge's proposal changed: the log it
    /// proposes first when it has a candidate on it (`Select`), and the logs it no longer
    /// proposes (`Reject` of a candidate rejects its logs). Cleared when control changes hands.
    ChoicesChanged {
        selected_track: Option<TrackId>,
        /// Ascending; at most [`super::validate::MAX_ITEMS`].
        rejected_tracks: Vec<TrackId>,
    },
}

impl EdgeEvent {
    /// The event as one line of text for people (web page, recordings, logs).
    pub fn describe(&self) -> String {
        match self {
            Self::GripStarted {
                candidate,
                track_ids,
                by,
            } => {
                let tracks: Vec<String> = track_ids.iter().map(ToString::to_string).collect();
                format!(
                    "grip {candidate} started on log {} (approved by {by})",
                    tracks.join("+")
                )
            }
            Self::GripDone {
                candidate,
                logs_lifted,
            } => format!("grip {candidate} done: {logs_lifted} log(s) lifted"),
            Self::GripFailed { candidate, reason } => {
                format!("grip {candidate} failed: {reason}")
            }
            Self::LogLoaded { track_id } => format!("log {track_id} loaded"),
            Self::CommandRejected {
                operator,
                command,
                reason,
            } => format!("{command} from {operator} rejected: {reason}"),
            Self::ModeChanged { from, to, by } => match by {
                Some(by) => format!("mode {from:?} -> {to:?} by {by}"),
                None => format!("mode {from:?} -> {to:?}"),
            },
            Self::CommandAccepted {
                operator,
                command,
                mode,
            } => format!("{command} from {operator} accepted (mode {mode:?})"),
            Self::ChoicesChanged {
                selected_track,
                rejected_tracks,
            } => {
                let rejected: Vec<String> =
                    rejected_tracks.iter().map(ToString::to_string).collect();
                format!(
                    "choices: log {} selected, {} rejected",
                    selected_track.map_or("none".to_owned(), |t| t.to_string()),
                    if rejected.is_empty() {
                        "none".to_owned()
                    } else {
                        rejected.join(", ")
                    }
                )
            }
            Self::ControlChanged { holder } => match holder {
                Some(h) => format!("control taken by {h}"),
                None => "control released".to_owned(),
            },
        }
    }
}
