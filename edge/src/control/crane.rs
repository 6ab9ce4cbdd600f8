//! What the authority tells the crane and what it hears back; the crane itself is
//! [`crate::crane::Crane`].

use loggrip_common::protocol::{CandidateId, OperatorId, TrackId};

/// Grip this candidate: produced only by an accepted `Approve` (docs/safety.md).
#[derive(Clone, Debug, PartialEq)]
pub struct CraneOrder {
    pub candidate: CandidateId,
    pub track_ids: Vec<TrackId>,
    /// The grip point the operator approved (as first published), world frame (m).
    pub grip_surface_world_m: [f64; 3],
    pub grip_axis_world_m: Option<[f64; 3]>,
    /// Unit direction of the log's axis.
    pub axis_world: [f64; 3],
    /// The controlling operator who approved it.
    pub approved_by: OperatorId,
}

/// Why the authority asks the crane to stop a grip.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StopReason {
    /// The controlling operator sent `Hold`.
    Hold,
    /// Someone sent `EStop`.
    EStop,
    /// The controlling operator's heartbeats stopped while the grip was pending or running.
    Watchdog,
    /// The controlling operator released control.
    ControlReleased,
    /// The controlling operator's control lapsed (no sign of life for the control timeout).
    ControlLapsed,
}

impl std::fmt::Display for StopReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Hold => "hold",
            Self::EStop => "emergency stop",
            Self::Watchdog => "watchdog: operator heartbeat lost",
            Self::ControlReleased => "control released",
            Self::ControlLapsed => "control lapsed",
        })
    }
}

/// One instruction for the crane.
#[derive(Clone, Debug, PartialEq)]
pub enum CraneDirective {
    /// Start this grip. Report progress with `Authority::grip_started` / `grip_finished`.
    Grip(CraneOrder),
    /// Stop the grip of `candidate` now; then report `grip_finished`.
    Stop {
        candidate: CandidateId,
        reason: StopReason,
    },
}

/// How a grip ended, as the crane reports it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum GripResult {
    Done { logs_lifted: u32 },
    Failed { reason: String },
}

/// What the crane is doing, as far as the authority knows.
#[derive(Clone, Debug, PartialEq)]
pub enum CraneState {
    Idle,
    /// Ordered, not yet confirmed started by the crane.
    Pending {
        order: CraneOrder,
    },
    /// Confirmed started (`Authority::grip_started`).
    Running {
        order: CraneOrder,
    },
    /// Asked to stop; waiting for `Authority::grip_finished`.
    Stopping {
        order: CraneOrder,
        reason: StopReason,
    },
}

impl CraneState {
    /// The grip ordered and not asked to stop.
    pub fn active(&self) -> Option<&CraneOrder> {
        match self {
            Self::Pending { order } | Self::Running { order } => Some(order),
            Self::Idle | Self::Stopping { .. } => None,
        }
    }

    /// The grip in any phase (including stopping).
    pub fn order(&self) -> Option<&CraneOrder> {
        match self {
            Self::Pending { order } | Self::Running { order } | Self::Stopping { order, .. } => {
                Some(order)
            }
            Self::Idle => None,
        }
    }

    pub fn is_idle(&self) -> bool {
        matches!(self, Self::Idle)
    }
}
