//! The edge's audit log: what the authority was asked, what it answered, and what it did.
//!
//! One record per command (the payload's digest and, when small, its bytes; the reply), one per
//! event the authority produced (mode and control changes, grips started, done, failed, logs
//! loaded, choices) and one per crane directive (grip orders, stops). Accepted commands, events
//! and directives are synced to disk before the edge acts on them (`Durable`); refused commands
//! are written but not synced (a flood of them must not cost an fsync each; a kill still keeps
//! them, a power cut may lose the last few). The file format and its guarantees are
//! `loggrip_audit`'s; `loggrip-operator audit verify FILE` checks a log.
//!
//! An audit log that cannot be written does not stop the crane (the hardware e-stop and the
//! operators are the safety layer, not a file): the edge logs the error, reports itself
//! degraded in its status, and goes on without the log.

use std::path::Path;

use anyhow::Context as _;
use loggrip_audit::{AuditLog, Durability, Opened};
use loggrip_common::protocol::edge_to_operator::EdgeEvent;
use loggrip_common::protocol::operator_to_edge::{CommandReply, Outcome};
use serde_json::{Value, json};
use sha2::Digest as _;

use crate::control::{CraneDirective, EdgeIdentity};

/// Payloads up to this size are kept whole in the log (hex); larger ones by digest only.
const MAX_KEPT_PAYLOAD_BYTES: usize = 2048;

/// The edge's audit log, or none (`--audit` not given), or one that failed.
#[derive(Debug, Default)]
pub struct EdgeAudit {
    log: Option<AuditLog>,
    failure: Option<String>,
}

impl EdgeAudit {
    /// No log (development).
    pub fn off() -> Self {
        Self::default()
    }

    /// Opens (or continues) the log at `path` for this run of the edge `identity`.
    pub fn open(path: &Path, identity: &EdgeIdentity) -> anyhow::Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("creating the audit directory {}", dir.display()))?;
        }
        let log = AuditLog::create_or_append(
            path,
            json!({
                "writer": "loggrip-edge",
                "version": env!("CARGO_PKG_VERSION"),
                "site": identity.site.as_str(),
                "machine": identity.machine.as_str(),
                "edge_epoch": identity.epoch.0,
            }),
        )
        .with_context(|| format!("opening the audit log {}", path.display()))?;
        match log.opened() {
            Opened::Created => tracing::info!("audit log {} created", path.display()),
            Opened::Continued {
                prior_records,
                previous_closed,
                torn_bytes,
            } => tracing::info!(
                prior_records,
                previous_closed,
                torn_bytes,
                "audit log {} continued",
                path.display()
            ),
        }
        Ok(Self {
            log: Some(log),
            failure: None,
        })
    }

    /// Why the log stopped being written, if it did.
    pub fn failure(&self) -> Option<&str> {
        self.failure.as_deref()
    }

    fn append(&mut self, kind: &str, body: Value, durability: Durability) {
        let Some(log) = self.log.as_mut() else { return };
        if let Err(e) = log.append(kind, body, durability) {
            tracing::error!("audit log: {e}; going on without it");
            self.failure = Some(e.to_string());
            self.log = None;
        }
    }

    /// A command payload and the reply it got.
    pub fn command(&mut self, payload: &[u8], reply: &CommandReply) {
        if self.log.is_none() {
            return;
        }
        let accepted = matches!(reply.outcome, Outcome::Accepted { .. });
        let mut body = json!({
            "payload_bytes": payload.len(),
            "payload_sha256": hex::encode(sha2::Sha256::digest(payload)),
            "reply": serde_json::to_value(reply).unwrap_or(Value::Null),
        });
        if payload.len() <= MAX_KEPT_PAYLOAD_BYTES {
            body["payload_hex"] = Value::String(hex::encode(payload));
        }
        let durability = if accepted {
            Durability::Durable
        } else {
            Durability::Buffered
        };
        self.append("command", body, durability);
    }

    /// An event the authority produced (commands' own accept/reject events are in their
    /// `command` record already).
    pub fn event(&mut self, event: &EdgeEvent) {
        if matches!(
            event,
            EdgeEvent::CommandAccepted { .. } | EdgeEvent::CommandRejected { .. }
        ) {
            return;
        }
        let body = serde_json::to_value(event).unwrap_or(Value::Null);
        self.append("event", body, Durability::Durable);
    }

    /// A directive for the crane, before the crane gets it.
    pub fn directive(&mut self, directive: &CraneDirective) {
        let body = match directive {
            CraneDirective::Grip(order) => json!({
                "grip": {
                    "candidate": order.candidate.0,
                    "tracks": order.track_ids.iter().map(|t| t.0).collect::<Vec<_>>(),
                    "grip_surface_world_m": order.grip_surface_world_m,
                    "grip_axis_world_m": order.grip_axis_world_m,
                    "axis_world": order.axis_world,
                    "approved_by": order.approved_by.as_str(),
                }
            }),
            CraneDirective::Stop { candidate, reason } => json!({
                "stop": { "candidate": candidate.0, "reason": reason.to_string() }
            }),
        };
        self.append("crane", body, Durability::Durable);
    }

    /// Ends the run with a `close` record.
    pub fn close(mut self) {
        if let Some(log) = self.log.take() {
            match log.close() {
                Ok(head) => tracing::info!("audit log closed at {head}"),
                Err(e) => tracing::error!("audit log: closing: {e}"),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use loggrip_common::protocol::edge_to_operator::Mode;
    use loggrip_common::protocol::operator_to_edge::RejectReason;
    use loggrip_common::protocol::{CandidateId, MachineId, OperatorId, SessionEpoch, SiteId};

    use crate::control::{CraneOrder, StopReason};

    #[test]
    fn commands_events_and_directives_make_one_intact_chain() {
        let dir = std::env::temp_dir().join(format!("loggrip-edge-audit-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = dir.join("edge.log");
        let identity = EdgeIdentity {
            site: SiteId::new("s").unwrap(),
            machine: MachineId::new("m").unwrap(),
            epoch: SessionEpoch(3),
        };
        let anna = OperatorId::new("anna").unwrap();
        let mut audit = EdgeAudit::open(&path, &identity).unwrap();
        audit.command(
            b"\x01\x05approve",
            &CommandReply {
                operator: Some(anna.clone()),
                command_epoch: SessionEpoch(1),
                command_seq: 2,
                outcome: Outcome::Accepted {
                    mode: Mode::SemiAuto,
                    control_token: None,
                },
            },
        );
        audit.command(
            &[0u8; 5000],
            &CommandReply {
                operator: None,
                command_epoch: SessionEpoch(0),
                command_seq: 0,
                outcome: Outcome::Rejected {
                    reason: RejectReason::NotAuthorized {
                        detail: "unsigned".into(),
                    },
                },
            },
        );
        audit.event(&EdgeEvent::ModeChanged {
            from: Mode::Manual,
            to: Mode::SemiAuto,
            by: Some(anna.clone()),
        });
        audit.directive(&CraneDirective::Grip(CraneOrder {
            candidate: CandidateId(7),
            track_ids: vec![],
            grip_surface_world_m: [1.0, 2.0, 3.0],
            grip_axis_world_m: None,
            axis_world: [0.0, 1.0, 0.0],
            approved_by: anna,
        }));
        audit.directive(&CraneDirective::Stop {
            candidate: CandidateId(7),
            reason: StopReason::Watchdog,
        });
        assert_eq!(audit.failure(), None);
        audit.close();
        let report = loggrip_audit::verify(&path).unwrap();
        assert!(report.exit_ok(), "{report}");
        assert!(report.closed_cleanly);
        // open + 2 commands + event + 2 directives + close
        assert_eq!(report.records, 7, "{report}");
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains("\"payload_hex\":\"0105617070726f7665\""));
        assert_eq!(
            text.matches("payload_hex").count(),
            1,
            "the 5000-byte payload is kept by digest"
        );
        assert!(text.contains("watchdog: operator heartbeat lost"));
        // A second run continues the same chain.
        let audit = EdgeAudit::open(&path, &identity).unwrap();
        audit.close();
        let report = loggrip_audit::verify(&path).unwrap();
        assert!(report.exit_ok() && report.runs == 2, "{report}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
