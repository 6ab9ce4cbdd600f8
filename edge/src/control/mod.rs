//! The edge's command authority: who may move the crane, and when.
//!
//! Everything here is pure: no network, no clock, no global RNG. The edge's Zenoh shell feeds
//! it command payloads (the command queryable), heartbeat payloads (the heartbeat subscriber),
//! the candidates it publishes and the crane's reports, each with the edge's monotonic `now`,
//! and carries out what comes back: a [`CommandReply`](loggrip_common::protocol::operator_to_edge::CommandReply)
//! for the query, events to publish, directives for the crane ([`Effects`]).
//!
//! # Concepts
//! - **Modes** (`Mode` on the wire): `Manual` (propose only), `SemiAuto` (the crane moves only
//!   on an approval), `Hold` (paused; `Resume` returns to the mode before), `EStop` (latched
//!   until `ResetEStop` by the controlling operator, then `Manual`).
//! - **Signatures**: with an allow-list (`AuthorityConfig::operator_keys`), every command and
//!   heartbeat must be signed by a listed operator's ed25519 key and name that operator
//!   (`loggrip_common::auth`); this is checked before anything else.
//! - **Control**: one operator *session* (operator id + operator epoch) holds control, granted
//!   on `RequestControl` with a [`ControlToken`](loggrip_common::protocol::operator_to_edge::ControlToken)
//!   bound to the edge's epoch. Every action but `RequestControl` and `EStop` needs it.
//! - **Replay window** ([`replay`]): per operator session, 64 sequence numbers and the reply
//!   given to each; a retry gets the identical reply and is never executed twice.
//! - **Candidates** ([`candidates`]): what the edge proposed, when, and whether a later estimate
//!   superseded it; approvals are checked against it on the edge's clock.
//! - **Crane** ([`crane`]): a [`CraneOrder`] only ever comes out of an accepted `Approve`; the
//!   watchdog and `Hold`/`EStop`/release stop it.
//!
//! docs/safety.md has the state diagram, the order of the checks, the action x mode x control
//! table and the defaults; the unit tests (`tests.rs`) and property tests (`props.rs`) hold the
//! code to it.

mod authority;
pub mod candidates;
mod config;
pub mod crane;
pub mod replay;

#[cfg(test)]
mod props;
#[cfg(test)]
mod signed_tests;
#[cfg(test)]
mod tests;

pub use authority::{
    Authority, Choices, CommandResponse, Controller, Effects, GripError, HeartbeatRefused,
    HeartbeatResponse,
};
pub use config::{AuthorityConfig, EdgeIdentity};
pub use crane::{CraneDirective, CraneOrder, CraneState, GripResult, StopReason};
pub use replay::REPLAY_WINDOW;
