use std::io;
use std::path::PathBuf;

use crate::Problem;

/// Everything that can go wrong writing or reading an audit log.
#[derive(Debug, thiserror::Error)]
pub enum AuditError {
    #[error("{op} {path}: {source}", path = path.display())]
    Io {
        /// What was being done: "create", "open", "read", "lock", "append to", ...
        op: &'static str,
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    /// The existing log's chain is broken (anything but a torn final line): it is neither
    /// appended to nor rewritten.
    #[error(
        "refusing to append to {path}: {problem} ({intact_records} records before it intact)",
        path = path.display()
    )]
    Tampered {
        path: PathBuf,
        problem: Problem,
        intact_records: u64,
    },
    /// Another writer (this process or another) holds the log.
    #[error("{path} is locked by another audit log writer", path = path.display())]
    Locked { path: PathBuf },
    #[error("{path} exists and is not a regular file", path = path.display())]
    NotAFile { path: PathBuf },
    #[error("the audit log identity {reason}")]
    InvalidIdentity { reason: &'static str },
    #[error("record kind {kind:?} {reason}")]
    InvalidKind { kind: String, reason: &'static str },
    #[error("record of {bytes} bytes refused: lines are at most {max} bytes")]
    RecordTooLarge { bytes: usize, max: usize },
    #[error("record body refused: nested deeper than {max} levels")]
    BodyTooDeep { max: usize },
    /// An earlier write or sync failed, so the end of the file is unknown: nothing more is
    /// appended through this handle. Reopen with `AuditLog::create_or_append`, which verifies and
    /// recovers.
    #[error(
        "an earlier write to {path} failed: reopen the audit log to recover",
        path = path.display()
    )]
    Poisoned { path: PathBuf },
    #[error("record body: {0}")]
    Serialize(#[source] serde_json::Error),
}
