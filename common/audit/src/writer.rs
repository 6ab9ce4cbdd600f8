//! The writer: one `write_all` per record on a file opened for appending, under an exclusive lock.

use std::fs::{self, File, OpenOptions, TryLockError};
use std::io::{self, BufReader, Write};
use std::path::{Path, PathBuf};

use serde_json::{Value, json};

use crate::record::{self, FORMAT, MAX_LINE_BYTES, RecordHash, RecordRef};
use crate::verify::{Problem, verify_reader};
use crate::{AuditError, KIND_CLOSE, KIND_OPEN, KIND_RECOVERED};

/// The longest record kind accepted.
pub const MAX_KIND_BYTES: usize = 32;

/// Whether [`AuditLog::append`] waits for the record to reach the disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Durability {
    /// `fsync` (`File::sync_data`) after the write: for safety-relevant records (accepted
    /// commands, mode changes, grips). Survives power loss once `append` returns.
    Durable,
    /// Written (one `write` of the whole line, nothing kept in a userspace buffer) but not synced:
    /// survives the process being killed, not the machine losing power before the next sync.
    Buffered,
}

/// How [`AuditLog::create_or_append`] found the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Opened {
    /// There was no file: created with this run's `open` as record 0.
    Created,
    /// The file existed and its chain was intact; this run continues it.
    Continued {
        /// Intact records already in the file.
        prior_records: u64,
        /// The file ended with a `close` record. If not, a `recovered` record was written.
        previous_closed: bool,
        /// Bytes of a torn final line cut off before continuing (0 when there was none).
        torn_bytes: u64,
    },
}

/// An open audit log: appends records to one file, each chained to the one before.
///
/// Holds an exclusive lock on the file ([`File::try_lock`]) for its lifetime, so two writers
/// cannot interleave chains. Dropping it without [`AuditLog::close`] leaves the run unclosed, as a
/// crash would; the next [`AuditLog::create_or_append`] records that.
#[derive(Debug)]
pub struct AuditLog {
    path: PathBuf,
    file: File,
    /// The `seq` of the next record.
    next_seq: u64,
    /// The hash of the last record written ([`RecordHash::ZERO`] before the first).
    prev: RecordHash,
    /// Records written by this run, `open` included.
    run_records: u64,
    poisoned: bool,
    opened: Opened,
}

impl AuditLog {
    /// Opens the log at `path` for this run, creating it (mode 0o600 on unix) if there is none,
    /// and writes this run's `open` record with `identity`.
    ///
    /// `identity` must be a JSON object with a non-empty string `writer` (e.g. `"loggrip-edge"`)
    /// and any other identity fields (`site`, `machine`, ...); `"format": 1` is added.
    ///
    /// An existing file is verified first. A broken chain is refused with
    /// [`AuditError::Tampered`]: the file is left as it is. A torn final line (a write cut short)
    /// is cut off. If the file did not end with a `close`, a `recovered` record after the `open`
    /// says so (`{"torn_bytes": N, "after_seq": S}`, `S` the last intact record or `null`).
    pub fn create_or_append(path: impl AsRef<Path>, identity: Value) -> Result<Self, AuditError> {
        let path = path.as_ref();
        let identity = open_body(identity)?;
        match fs::metadata(path) {
            Ok(meta) if meta.is_file() => Self::open_existing(path, &identity),
            Ok(_) => Err(AuditError::NotAFile {
                path: path.to_path_buf(),
            }),
            Err(e) if e.kind() == io::ErrorKind::NotFound => Self::create(path, &identity),
            Err(source) => Err(io_error("open", path, source)),
        }
    }

    fn create(path: &Path, identity: &Value) -> Result<Self, AuditError> {
        let mut options = OpenOptions::new();
        // `create_new`: if another process created the file meanwhile, fail instead of sharing it.
        options.read(true).append(true).create_new(true);
        #[cfg(unix)]
        std::os::unix::fs::OpenOptionsExt::mode(&mut options, 0o600);
        let file = options
            .open(path)
            .map_err(|source| io_error("create", path, source))?;
        lock(&file, path)?;
        sync_parent_dir(path)?;
        let mut log = Self::new(path, file, None, Opened::Created);
        log.start_run(identity, None)?;
        Ok(log)
    }

    fn open_existing(path: &Path, identity: &Value) -> Result<Self, AuditError> {
        let file = OpenOptions::new()
            .read(true)
            .append(true)
            .open(path)
            .map_err(|source| io_error("open", path, source))?;
        lock(&file, path)?;
        let report = verify_reader(BufReader::with_capacity(MAX_LINE_BYTES, &file))
            .map_err(|source| io_error("read", path, source))?;
        let torn_bytes = match &report.problem {
            None | Some(Problem::Empty) => 0,
            Some(Problem::TornTail { bytes, .. }) => {
                file.set_len(report.intact_bytes)
                    .and_then(|()| file.sync_all())
                    .map_err(|source| io_error("cut the torn final line of", path, source))?;
                *bytes
            }
            Some(problem) => {
                return Err(AuditError::Tampered {
                    path: path.to_path_buf(),
                    problem: problem.clone(),
                    intact_records: report.records,
                });
            }
        };
        let opened = Opened::Continued {
            prior_records: report.records,
            previous_closed: report.closed_cleanly,
            torn_bytes,
        };
        let recovered = (!report.closed_cleanly).then(|| {
            json!({
                "torn_bytes": torn_bytes,
                "after_seq": report.head.map(|head| head.seq),
            })
        });
        let mut log = Self::new(path, file, report.head, opened);
        log.start_run(identity, recovered.as_ref())?;
        Ok(log)
    }

    fn new(path: &Path, file: File, head: Option<RecordRef>, opened: Opened) -> Self {
        Self {
            path: path.to_path_buf(),
            file,
            // Saturating: 2^64 records cannot be written.
            next_seq: head.map_or(0, |head| head.seq.saturating_add(1)),
            prev: head.map_or(RecordHash::ZERO, |head| head.hash),
            run_records: 0,
            poisoned: false,
            opened,
        }
    }

    fn start_run(&mut self, identity: &Value, recovered: Option<&Value>) -> Result<(), AuditError> {
        self.write_record(KIND_OPEN, identity, Durability::Durable)?;
        if let Some(body) = recovered {
            self.write_record(KIND_RECOVERED, body, Durability::Durable)?;
        }
        Ok(())
    }

    /// Appends one record of `kind` (1 to [`MAX_KIND_BYTES`] of `a-z 0-9 _ - .`, not one of the
    /// crate's own `open`, `recovered`, `close`) with `body` (any JSON value, nested at most
    /// [`crate::MAX_BODY_DEPTH`] deep, the whole line at most [`MAX_LINE_BYTES`]).
    ///
    /// Returns the record's number and hash once it is written (and, for
    /// [`Durability::Durable`], synced). After an I/O error the handle is poisoned: see
    /// [`AuditError::Poisoned`].
    #[expect(
        clippy::needless_pass_by_value,
        reason = "callers build the body in place (`json!(..)`); taking it keeps call sites plain"
    )]
    pub fn append(
        &mut self,
        kind: &str,
        body: Value,
        durability: Durability,
    ) -> Result<RecordRef, AuditError> {
        check_kind(kind)?;
        self.write_record(kind, &body, durability)
    }

    /// Syncs records written [`Durability::Buffered`] so far to the disk.
    pub fn sync(&mut self) -> Result<(), AuditError> {
        self.check_poisoned()?;
        self.file.sync_data().map_err(|source| {
            self.poisoned = true;
            io_error("sync", &self.path, source)
        })
    }

    /// Writes the `close` record (`{"records": N}`, N the records of this run, `open` and `close`
    /// included), synced. A log whose last record is `close` verifies as closed cleanly.
    pub fn close(mut self) -> Result<RecordRef, AuditError> {
        let records = self.run_records + 1;
        self.write_record(
            KIND_CLOSE,
            &json!({ "records": records }),
            Durability::Durable,
        )
    }

    /// The last record written.
    pub fn head(&self) -> RecordRef {
        RecordRef {
            seq: self.next_seq.saturating_sub(1),
            hash: self.prev,
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// How the file was found when this run started.
    pub fn opened(&self) -> Opened {
        self.opened
    }

    fn check_poisoned(&self) -> Result<(), AuditError> {
        if self.poisoned {
            return Err(AuditError::Poisoned {
                path: self.path.clone(),
            });
        }
        Ok(())
    }

    fn write_record(
        &mut self,
        kind: &str,
        body: &Value,
        durability: Durability,
    ) -> Result<RecordRef, AuditError> {
        self.check_poisoned()?;
        let seq = self.next_seq;
        let (line, hash) = record::encode_line(seq, &self.prev, kind, body)?;
        // One `write_all` of the whole line on an append-mode file: a kill loses at most this line.
        let written = self.file.write_all(&line).and_then(|()| match durability {
            Durability::Durable => self.file.sync_data(),
            Durability::Buffered => Ok(()),
        });
        if let Err(source) = written {
            // The end of the file is unknown now (part of the line may be there).
            self.poisoned = true;
            return Err(io_error("append to", &self.path, source));
        }
        self.next_seq = seq.saturating_add(1);
        self.prev = hash;
        self.run_records += 1;
        Ok(RecordRef { seq, hash })
    }
}

fn io_error(op: &'static str, path: &Path, source: io::Error) -> AuditError {
    AuditError::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}

fn lock(file: &File, path: &Path) -> Result<(), AuditError> {
    match file.try_lock() {
        Ok(()) => Ok(()),
        Err(TryLockError::WouldBlock) => Err(AuditError::Locked {
            path: path.to_path_buf(),
        }),
        Err(TryLockError::Error(source)) => Err(io_error("lock", path, source)),
    }
}

/// Makes a new file's directory entry durable too (unix; elsewhere a directory cannot be opened).
fn sync_parent_dir(path: &Path) -> Result<(), AuditError> {
    #[cfg(unix)]
    {
        let parent = path
            .parent()
            .filter(|parent| !parent.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        File::open(parent)
            .and_then(|dir| dir.sync_all())
            .map_err(|source| io_error("sync the directory of", path, source))?;
    }
    #[cfg(not(unix))]
    let _ = path;
    Ok(())
}

fn open_body(identity: Value) -> Result<Value, AuditError> {
    let Value::Object(mut fields) = identity else {
        return Err(AuditError::InvalidIdentity {
            reason: "must be a JSON object",
        });
    };
    if fields
        .get("writer")
        .and_then(Value::as_str)
        .is_none_or(str::is_empty)
    {
        return Err(AuditError::InvalidIdentity {
            reason: "needs a non-empty string \"writer\"",
        });
    }
    if fields.contains_key("format") {
        return Err(AuditError::InvalidIdentity {
            reason: "must not set \"format\" (the audit log sets it)",
        });
    }
    fields.insert("format".to_owned(), FORMAT.into());
    Ok(Value::Object(fields))
}

fn check_kind(kind: &str) -> Result<(), AuditError> {
    let invalid = |reason| {
        Err(AuditError::InvalidKind {
            kind: kind.chars().take(MAX_KIND_BYTES * 2).collect(),
            reason,
        })
    };
    if kind.is_empty() || kind.len() > MAX_KIND_BYTES {
        return invalid("must be 1 to 32 bytes long");
    }
    if !kind
        .bytes()
        .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b"_-.".contains(&b))
    {
        return invalid("may only hold a-z, 0-9, '_', '-' and '.'");
    }
    if [KIND_OPEN, KIND_RECOVERED, KIND_CLOSE].contains(&kind) {
        return invalid("is written by the audit log itself");
    }
    Ok(())
}
