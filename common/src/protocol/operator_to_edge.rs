//! Messages an operator sends to an edge, and the edge's reply to each.
//!
//! Commands travel as Zenoh queries on the machine's command key; the edge answers every query
//! with exactly one [`CommandReply`]. The network is not trusted: the edge checks every command
//! (version, machine, epoch, sequence, control, mode, candidate freshness) before it acts, and a
//! reply says precisely why a command was refused.

use serde::{Deserialize, Serialize};

use super::edge_to_operator::Mode;
use super::types::{CandidateId, OperatorId, SessionEpoch, TrackId};

/// Proof that an operator holds control of one edge session; issued by the edge on
/// `RequestControl`, void when the edge restarts (new epoch) or control is released.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct ControlToken {
    /// The edge session that issued it.
    pub edge_epoch: SessionEpoch,
    /// Random, chosen by the edge.
    pub nonce: u64,
}

/// The modes an operator may ask for directly (`Hold` and `EStop` have their own commands).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum OperatingMode {
    Manual,
    SemiAuto,
}

/// What the operator asks for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Action {
    RequestControl,
    ReleaseControl,
    SetMode {
        mode: OperatingMode,
    },
    /// Grip this candidate. Names the edge session it was proposed in.
    Approve {
        candidate: CandidateId,
        edge_epoch: SessionEpoch,
    },
    /// Prefer this log: the edge proposes a candidate on it if it can.
    Select {
        track: TrackId,
    },
    Reject {
        candidate: CandidateId,
    },
    Hold,
    Resume,
    /// Accepted from anyone at any time; latches until `ResetEStop`.
    EStop,
    ResetEStop,
}

impl Action {
    /// The command's name as operators see it.
    pub fn name(&self) -> &'static str {
        match self {
            Self::RequestControl => "RequestControl",
            Self::ReleaseControl => "ReleaseControl",
            Self::SetMode { .. } => "SetMode",
            Self::Approve { .. } => "Approve",
            Self::Select { .. } => "Select",
            Self::Reject { .. } => "Reject",
            Self::Hold => "Hold",
            Self::Resume => "Resume",
            Self::EStop => "EStop",
            Self::ResetEStop => "ResetEStop",
        }
    }
}

/// A command from one operator to one machine (the envelope names the machine, the operator's
/// epoch and its per-operator sequence number).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Command {
    pub operator: OperatorId,
    /// Required for every action but `RequestControl` and `EStop`.
    pub control_token: Option<ControlToken>,
    pub action: Action,
}

/// "I am still here": sent by the controlling operator several times a second (default every
/// 100 ms) on the machine's heartbeat key. While a grip is pending or running, an edge that hears
/// none for its watchdog period (default 500 ms) goes to hold: it never waits for Zenoh's lease.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OperatorHeartbeat {
    pub operator: OperatorId,
    /// The token of the control the operator holds, if any.
    pub control_token: Option<ControlToken>,
}

/// Why the edge refused a command. Every refusal is one of these, never a silent drop.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum RejectReason {
    /// The query carried no payload or one that did not decode.
    Malformed {
        detail: String,
    },
    WrongVersion {
        found: u16,
        expected: u16,
    },
    /// Addressed to another site or machine.
    WrongMachine {
        site: String,
        machine: String,
    },
    /// Names a session of the edge that is over (the edge restarted).
    StaleEpoch {
        expected: SessionEpoch,
        found: SessionEpoch,
    },
    /// Same operator epoch and sequence number as a command already seen.
    Replayed {
        seq: u64,
    },
    /// Older than the replay window allows.
    OutOfOrder {
        seq: u64,
        newest_seq: u64,
    },
    /// The action needs control, and this operator does not hold it.
    NoControl {
        holder: Option<OperatorId>,
    },
    /// Another operator holds control.
    ControlHeld {
        holder: OperatorId,
    },
    /// The action is not allowed in the edge's current mode.
    WrongMode {
        mode: Mode,
    },
    UnknownCandidate {
        candidate: CandidateId,
    },
    /// The log moved or was re-estimated beyond tolerance since the candidate was proposed.
    Superseded {
        candidate: CandidateId,
        by: Option<CandidateId>,
    },
    /// Older than its time-to-live on the edge's monotonic clock.
    Expired {
        candidate: CandidateId,
        age_ms: u64,
        ttl_ms: u32,
    },
    UnknownTrack {
        track: TrackId,
    },
    /// The crane is busy with another grip.
    Busy,
    /// The operator is not on the edge's allow-list, or its signature did not verify.
    NotAuthorized {
        detail: String,
    },
}

impl RejectReason {
    /// Every reason's name, in declaration order ([`Self::name`]).
    pub const NAMES: [&'static str; 15] = [
        "Malformed",
        "WrongVersion",
        "WrongMachine",
        "StaleEpoch",
        "Replayed",
        "OutOfOrder",
        "NoControl",
        "ControlHeld",
        "WrongMode",
        "UnknownCandidate",
        "Superseded",
        "Expired",
        "UnknownTrack",
        "Busy",
        "NotAuthorized",
    ];

    /// The variant's name: a stable label for metrics, API errors and test tallies.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Malformed { .. } => "Malformed",
            Self::WrongVersion { .. } => "WrongVersion",
            Self::WrongMachine { .. } => "WrongMachine",
            Self::StaleEpoch { .. } => "StaleEpoch",
            Self::Replayed { .. } => "Replayed",
            Self::OutOfOrder { .. } => "OutOfOrder",
            Self::NoControl { .. } => "NoControl",
            Self::ControlHeld { .. } => "ControlHeld",
            Self::WrongMode { .. } => "WrongMode",
            Self::UnknownCandidate { .. } => "UnknownCandidate",
            Self::Superseded { .. } => "Superseded",
            Self::Expired { .. } => "Expired",
            Self::UnknownTrack { .. } => "UnknownTrack",
            Self::Busy => "Busy",
            Self::NotAuthorized { .. } => "NotAuthorized",
        }
    }
}

impl std::fmt::Display for RejectReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Malformed { detail } => write!(f, "malformed command: {detail}"),
            Self::WrongVersion { found, expected } => {
                write!(f, "protocol version {found}, the edge speaks {expected}")
            }
            Self::WrongMachine { site, machine } => {
                write!(f, "addressed to {site}/{machine}, not this machine")
            }
            Self::StaleEpoch { expected, found } => {
                write!(
                    f,
                    "edge session {found} is over, the current one is {expected}"
                )
            }
            Self::Replayed { seq } => write!(f, "command {seq} was already received"),
            Self::OutOfOrder { seq, newest_seq } => {
                write!(
                    f,
                    "command {seq} is older than the replay window (newest {newest_seq})"
                )
            }
            Self::NoControl { holder: Some(h) } => write!(f, "control is held by {h}"),
            Self::NoControl { holder: None } => write!(f, "request control first"),
            Self::ControlHeld { holder } => write!(f, "control is held by {holder}"),
            Self::WrongMode { mode } => write!(f, "not allowed in mode {mode:?}"),
            Self::UnknownCandidate { candidate } => write!(f, "no candidate {candidate}"),
            Self::Superseded { candidate, by } => match by {
                Some(by) => write!(f, "candidate {candidate} was superseded by {by}"),
                None => write!(f, "candidate {candidate} was superseded"),
            },
            Self::Expired {
                candidate,
                age_ms,
                ttl_ms,
            } => write!(
                f,
                "candidate {candidate} is {age_ms} ms old, its time-to-live is {ttl_ms} ms"
            ),
            Self::UnknownTrack { track } => write!(f, "no log {track} in view"),
            Self::Busy => write!(f, "the crane is busy with another grip"),
            Self::NotAuthorized { detail } => write!(f, "not authorized: {detail}"),
        }
    }
}

/// The outcome of one command.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Outcome {
    Accepted {
        /// The edge's mode after the command.
        mode: Mode,
        /// Issued on `RequestControl`.
        control_token: Option<ControlToken>,
    },
    Rejected {
        reason: RejectReason,
    },
}

/// The edge's answer to one command query.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CommandReply {
    /// The operator, epoch and sequence number of the command answered.
    pub operator: Option<OperatorId>,
    pub command_epoch: SessionEpoch,
    pub command_seq: u64,
    pub outcome: Outcome,
}
