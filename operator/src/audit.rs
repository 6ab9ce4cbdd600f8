//! The station's audit log, and `loggrip-operator audit verify`.
//!
//! A station records what it sent (each command: machine, action, sequence number, the bytes'
//! digest), what it was told (each reply, or that none came) and what the machines reported
//! (mode and control changes, grips started, done and failed, logs loaded): the operator's side
//! of the story, to hold against the edge's own log (`loggrip-edge run --audit`). The format and
//! its guarantees are `loggrip_audit`'s. Commands sent and events are synced before the command
//! leaves; a log that cannot be written is dropped with an error, it does not stop the station.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, PoisonError};

use anyhow::Context as _;
use loggrip_audit::{AuditLog, Durability, RecordRef};
use loggrip_common::protocol::edge_to_operator::EdgeEvent;
use loggrip_common::protocol::keys::MachineKeys;
use loggrip_common::protocol::operator_to_edge::CommandReply;
use loggrip_common::protocol::{OperatorId, SessionEpoch};
use serde_json::{Value, json};
use sha2::Digest as _;

use crate::commander::{CommandError, Prepared};

/// A station's audit log, shared by the station loop and the command path (cheap to clone).
#[derive(Clone, Debug, Default)]
pub struct StationAudit {
    log: Arc<Mutex<Option<AuditLog>>>,
}

impl StationAudit {
    /// No log.
    pub fn off() -> Self {
        Self::default()
    }

    /// Opens (or continues) the log at `path` for this station run.
    pub fn open(path: &Path, operator: &OperatorId, epoch: SessionEpoch) -> anyhow::Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("creating the audit directory {}", dir.display()))?;
        }
        let log = AuditLog::create_or_append(
            path,
            json!({
                "writer": "loggrip-operator",
                "version": env!("CARGO_PKG_VERSION"),
                "operator": operator.as_str(),
                "operator_epoch": epoch.0,
            }),
        )
        .with_context(|| format!("opening the audit log {}", path.display()))?;
        tracing::info!("audit log {}", path.display());
        Ok(Self {
            log: Arc::new(Mutex::new(Some(log))),
        })
    }

    fn append(&self, kind: &str, body: Value, durability: Durability) {
        let mut guard = self.log.lock().unwrap_or_else(PoisonError::into_inner);
        let Some(log) = guard.as_mut() else { return };
        if let Err(e) = log.append(kind, body, durability) {
            tracing::error!("audit log: {e}; going on without it");
            *guard = None;
        }
    }

    /// A command about to be sent (synced before it leaves).
    pub fn sent(&self, prepared: &Prepared) {
        self.append(
            "command",
            json!({
                "machine": machine(&prepared.machine),
                "action": serde_json::to_value(prepared.action).unwrap_or(Value::Null),
                "seq": prepared.seq,
                "payload_sha256": hex::encode(sha2::Sha256::digest(&prepared.bytes)),
            }),
            Durability::Durable,
        );
    }

    /// The edge's answer to `prepared`, or why none came.
    pub fn answered(&self, prepared: &Prepared, result: &Result<CommandReply, CommandError>) {
        let body = match result {
            Ok(reply) => json!({
                "machine": machine(&prepared.machine),
                "seq": prepared.seq,
                "reply": serde_json::to_value(reply).unwrap_or(Value::Null),
            }),
            Err(e) => json!({
                "machine": machine(&prepared.machine),
                "seq": prepared.seq,
                "error": e.to_string(),
            }),
        };
        self.append("reply", body, Durability::Durable);
    }

    /// What a machine reported: mode and control changes, grips, loaded logs.
    pub fn edge_event(&self, from: &MachineKeys, event: &EdgeEvent) {
        if matches!(
            event,
            EdgeEvent::CommandAccepted { .. }
                | EdgeEvent::CommandRejected { .. }
                | EdgeEvent::ChoicesChanged { .. }
        ) {
            // Replies to our own commands are in `reply`; other operators' are theirs to log.
            return;
        }
        self.append(
            "edge-event",
            json!({
                "machine": machine(from),
                "event": serde_json::to_value(event).unwrap_or(Value::Null),
            }),
            Durability::Durable,
        );
    }

    /// Ends the run with a `close` record.
    pub fn close(&self) -> Option<RecordRef> {
        let log = self
            .log
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .take()?;
        match log.close() {
            Ok(head) => {
                tracing::info!("audit log closed at {head}");
                Some(head)
            }
            Err(e) => {
                tracing::error!("audit log: closing: {e}");
                None
            }
        }
    }
}

fn machine(m: &MachineKeys) -> String {
    format!("{}/{}", m.site, m.machine)
}

/// Arguments of `loggrip-operator audit`.
#[derive(Debug, clap::Args)]
pub struct AuditArgs {
    #[command(subcommand)]
    pub command: AuditCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum AuditCommand {
    /// Check an audit log (an edge's `--audit` or a station's): every record's hash, the chain
    /// of hashes, the sequence numbers. Prints the first broken, missing or torn record, or
    /// "chain intact" with the head (`SEQ:HASH`); exits 1 when the log is not intact, or does
    /// not end at `--expect-head`.
    Verify(VerifyArgs),
}

#[derive(Debug, clap::Args)]
pub struct VerifyArgs {
    /// The log file.
    pub file: PathBuf,

    /// The head the log must end at, `SEQ:HASH`, as recorded elsewhere (a previous verify, the
    /// other side's log, a backup): the only way to detect records cut off at a line boundary.
    #[arg(long, value_name = "SEQ:HASH")]
    pub expect_head: Option<RecordRef>,

    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `audit verify`: the report line (or JSON) and whether the log passed.
pub fn verify(args: &VerifyArgs) -> anyhow::Result<(String, bool)> {
    let report = loggrip_audit::verify(&args.file)
        .with_context(|| format!("reading {}", args.file.display()))?;
    let head_ok = args
        .expect_head
        .is_none_or(|want| report.matches_head(want.seq, &want.hash));
    let ok = report.exit_ok() && head_ok;
    let text = if args.json {
        json!({
            "file": args.file.display().to_string(),
            "ok": ok,
            "records": report.records,
            "runs": report.runs,
            "head": report.head.map(|h| h.to_string()),
            "closed_cleanly": report.closed_cleanly,
            "problem": report.problem.as_ref().map(ToString::to_string),
            "problem_line": report.problem.as_ref().and_then(loggrip_audit::Problem::line),
            "expected_head": args.expect_head.map(|h| h.to_string()),
            "head_matches": args.expect_head.map(|_| head_ok),
        })
        .to_string()
    } else {
        let mut line = format!("{}: {report}", args.file.display());
        if let Some(want) = args.expect_head
            && !head_ok
        {
            line = format!(
                "{line}; DOES NOT END AT THE EXPECTED HEAD {want} (records cut off the end, \
                 or another log)"
            );
        }
        line
    };
    Ok((text, ok))
}
