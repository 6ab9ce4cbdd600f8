//! Append-only, hash-chained audit logs of commands, replies, mode changes and grips, and their
//! verifier.
//!
//! The edge (the authority over the crane) and each operator station keep their own log. Each
//! record carries the hash of the one before it, so an edited, deleted, inserted or reordered
//! record breaks the chain at that point, and [`verify`] names the first broken record.
//!
//! # The file format (version 1)
//! UTF-8 text, one record per line, every line ending in `\n`:
//!
//! ```text
//! <sha256: 64 lower-case hex digits> <JSON object>\n
//! ```
//!
//! The JSON object has the fields, in this order:
//! - `seq`: the record's number, 0 for the first record of the file, +1 per record (across runs);
//! - `prev`: the hash of the previous record (the first 64 hex digits of its line), 64 zeros for
//!   record 0;
//! - `time_unix_ns`: wall-clock time of writing, nanoseconds since the Unix epoch (informational:
//!   not checked, clocks jump);
//! - `kind`: a short string (`a-z 0-9 _ - .`) chosen by the caller ("command", "reply", "mode",
//!   "grip", ...), except the log's own kinds below;
//! - `body`: any JSON value.
//!
//! The hash is SHA-256 over `loggrip-audit-v1\n` followed by the JSON text's bytes exactly as
//! written: the verifier hashes the bytes after the first space and never re-serialises, so any
//! change to a line's bytes changes its hash. Lines are at most [`MAX_LINE_BYTES`] (64 KiB).
//!
//! The log's own kinds:
//! - `open` starts every run (the first record of the file, and the first after a `close`): the
//!   writer's identity given by the caller (`writer`, e.g. `"loggrip-edge"`, plus `site`,
//!   `machine`, ...) and `"format": 1`;
//! - `recovered` follows the `open` of a run that found the previous run unclosed (crashed or
//!   killed): `{"torn_bytes": N, "after_seq": S}`, N the bytes of a torn final line that were cut
//!   off (0 if none), S the last intact record (`null` if none);
//! - `close` ends a run: `{"records": N}`, the records of the run, `open` and `close` included.
//!
//! One file holds any number of runs, chained to each other.
//!
//! # Guarantees
//! - **Every record is one `write_all` of the whole line on a file opened for appending**, with no
//!   buffer kept in the process between records. A process killed at any moment (`kill -9`, a
//!   panic with `panic = "abort"`) loses at most the line being written, which is left as a torn
//!   final line without `\n`.
//! - **[`Durability::Durable`] records are synced** (`fsync`) before [`AuditLog::append`] returns:
//!   use it for everything safety-relevant (accepted commands, mode changes, grips). Records
//!   written [`Durability::Buffered`] since the last sync may be lost on power loss (not on a
//!   process kill); a power loss can also leave damage other than a clean torn line, which the
//!   verifier reports and the writer then refuses to append after.
//! - **The writer never appends to a broken log and never rewrites one.** [`AuditLog::create_or_append`]
//!   verifies an existing file first and refuses with [`AuditError::Tampered`] (naming the first
//!   bad record) unless the only problem is a torn final line, which it cuts off, then records the
//!   recovery.
//! - **One writer per file**: the writer holds an exclusive advisory lock ([`File::try_lock`]);
//!   a second one gets [`AuditError::Locked`].
//! - The writer bounds what it writes (line size, body nesting, kinds) and returns typed errors;
//!   neither the writer nor the verifier panics on any input.
//!
//! # What is not protected
//! - **A rewrite of the whole file.** The chain has no secret: whoever can write the file can
//!   recompute every hash after an edit. Tampering is only detected against a head (the last
//!   record's `seq` and hash) anchored somewhere else: [`VerifyReport::matches_head`] checks one.
//!   The edge and the operator keep separate logs that record each other's commands and replies,
//!   so each is a cross-check on the other.
//! - **Records cut off the end at a line boundary.** Such a file verifies as intact; the report
//!   only says it "ends without a close record", which is also what a log still being written or
//!   a crashed writer's log looks like. Only an anchored head tells them apart.
//! - **The beginning of the file cut off** is detected (record 0 must be an `open` with `prev` of
//!   zeros), but a whole file replaced by another valid log is not: compare heads.
//! - `time_unix_ns` is the writer's wall clock, not a trusted timestamp.
//!
//! A verifier reading a log while its writer appends may see the line in flight as a torn tail.
//!
//! [`File::try_lock`]: std::fs::File::try_lock

mod error;
mod record;
mod verify;
mod writer;

pub use error::AuditError;
pub use record::{FORMAT, MAX_BODY_DEPTH, MAX_LINE_BYTES, ParseHeadError, RecordHash, RecordRef};
pub use verify::{Problem, VerifyReport, verify, verify_bytes, verify_reader};
pub use writer::{AuditLog, Durability, MAX_KIND_BYTES, Opened};

/// The kind of the record that starts every run.
pub const KIND_OPEN: &str = "open";
/// The kind of the record written after an unclosed previous run.
pub const KIND_RECOVERED: &str = "recovered";
/// The kind of the record that ends a run.
pub const KIND_CLOSE: &str = "close";
