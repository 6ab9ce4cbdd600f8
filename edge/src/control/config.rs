//! Who the edge is and the tunables of its command authority, with their defaults.

use std::time::Duration;

use loggrip_common::auth::OperatorKeys;
use loggrip_common::protocol::{MachineId, SessionEpoch, SiteId};

/// The edge session the authority speaks for: commands must be addressed to this site and
/// machine, and control tokens and approvals must name this epoch.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EdgeIdentity {
    pub site: SiteId,
    pub machine: MachineId,
    /// The edge's session epoch (random per process start; the same one its `Sender` stamps).
    pub epoch: SessionEpoch,
}

/// Tunables of [`super::Authority`]. `Default` gives the documented defaults (docs/safety.md).
#[derive(Clone, Debug, PartialEq)]
pub struct AuthorityConfig {
    /// While a grip is pending or running, the controlling operator must show a sign of life
    /// (a heartbeat or an accepted command) at least this often, or the edge goes to hold.
    pub watchdog: Duration,
    /// Control lapses when the controlling operator shows no sign of life for this long, so
    /// that a crashed station does not hold control forever. `None`: control never lapses.
    pub control_timeout: Option<Duration>,
    /// Upper bound of a candidate's time-to-live; a candidate's own `ttl_ms` is clamped to it.
    pub max_ttl_ms: u32,
    /// A later estimate of the same log(s) whose grip point lies farther than this from a
    /// candidate's supersedes it (m).
    pub supersede_distance_m: f64,
    /// ... or whose log axis turned by more than this (rad; axes are lines, so 180 deg = 0).
    pub supersede_angle_rad: f64,
    /// How long a candidate stays in the table after it expired, so that a late approval is
    /// answered `Expired` or `Superseded` rather than `UnknownCandidate`.
    pub candidate_retention: Duration,
    /// Most candidates kept (the oldest are dropped first).
    pub max_candidates: usize,
    /// How long after its first receipt a command retried with the same bytes and sequence
    /// number gets the stored reply; later it is a replay and refused as `Replayed`. Covers the
    /// operator's retries (3 attempts, 1 s apart by default).
    pub retry_window: Duration,
    /// Most operator sessions (operator id, operator epoch) whose replay windows are kept; the
    /// least recently used is dropped first, never the one that holds control.
    pub max_operator_sessions: usize,
    /// The operators who may command this machine, by ed25519 public key: every command and
    /// heartbeat must be signed by one of them, and name that operator, before any other
    /// check. `None` (a development setup: the simulator, tests on loopback) accepts unsigned
    /// payloads and still verifies signed ones; the edge warns at start-up. docs/security.md.
    pub operator_keys: Option<OperatorKeys>,
}

impl Default for AuthorityConfig {
    fn default() -> Self {
        Self {
            watchdog: Duration::from_millis(500),
            control_timeout: Some(Duration::from_secs(5)),
            max_ttl_ms: 2000,
            supersede_distance_m: 0.15,
            supersede_angle_rad: 10_f64.to_radians(),
            candidate_retention: Duration::from_secs(10),
            max_candidates: 4096,
            retry_window: Duration::from_secs(5),
            max_operator_sessions: 256,
            operator_keys: None,
        }
    }
}
