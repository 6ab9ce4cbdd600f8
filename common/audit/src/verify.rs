//! The verifier: walks the chain line by line and reports the first problem.

use std::fmt;
use std::fs::File;
use std::io::{self, BufRead, BufReader};
use std::path::Path;

use crate::record::{self, MAX_LINE_BYTES, RecordHash, RecordRef};
use crate::{AuditError, KIND_CLOSE, KIND_OPEN};

/// The first thing wrong with a log file. Lines are numbered from 1; `seq` is the record's own
/// number as found in it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Problem {
    /// The file has no bytes at all.
    Empty,
    /// A complete line that is not a record: not `<64 lower-case hex> <JSON object>`, unknown or
    /// missing fields, not UTF-8, or longer than [`MAX_LINE_BYTES`].
    BadLine { line: u64, detail: String },
    /// The line's hash is not the hash of its JSON text: the record (or its hash) was edited.
    HashMismatch { line: u64, seq: u64 },
    /// The record's number is not the previous one's plus one (0 on line 1): records deleted,
    /// inserted or reordered (or the start of the file cut off).
    SeqGap {
        line: u64,
        expected: u64,
        found: u64,
    },
    /// The record's `prev` is not the previous record's hash: a record from elsewhere, or a
    /// deletion, insertion or reordering that kept the numbers.
    BrokenLink {
        line: u64,
        seq: u64,
        expected_prev: RecordHash,
        found_prev: String,
    },
    /// The first record of the file, or the one after a `close`, is not an `open`.
    NotStartedWithOpen {
        line: u64,
        seq: u64,
        found_kind: String,
    },
    /// The final line has no `\n`: a write cut short (e.g. `kill -9` mid-write). Everything before
    /// it is intact. `bytes` is its length.
    TornTail { line: u64, bytes: u64 },
}

impl Problem {
    /// The line the problem is on, if it is on one.
    pub fn line(&self) -> Option<u64> {
        match self {
            Self::Empty => None,
            Self::BadLine { line, .. }
            | Self::HashMismatch { line, .. }
            | Self::SeqGap { line, .. }
            | Self::BrokenLink { line, .. }
            | Self::NotStartedWithOpen { line, .. }
            | Self::TornTail { line, .. } => Some(*line),
        }
    }
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Empty => write!(f, "empty file: no records"),
            Self::BadLine { line, detail } => {
                write!(f, "line {line} is not an audit record ({detail})")
            }
            Self::HashMismatch { line, seq } => write!(
                f,
                "record {seq} (line {line}) was edited: its hash does not match"
            ),
            Self::SeqGap {
                line,
                expected,
                found,
            } => write!(
                f,
                "line {line} holds record {found} where record {expected} belongs: \
                 records were deleted, inserted or reordered"
            ),
            Self::BrokenLink {
                line,
                seq,
                expected_prev,
                found_prev,
            } => {
                let found: String = found_prev.chars().take(16).collect();
                write!(
                    f,
                    "record {seq} (line {line}) does not chain to the record before it \
                     (prev {found}…, expected {}…): a record was deleted, inserted or reordered",
                    expected_prev.short()
                )
            }
            Self::NotStartedWithOpen {
                line,
                seq,
                found_kind,
            } => write!(
                f,
                "record {seq} (line {line}) is a {found_kind:?} record where a run must start \
                 with \"open\""
            ),
            Self::TornTail { line, bytes } => write!(
                f,
                "torn final record (kill -9 mid-write?), {bytes} bytes on line {line}"
            ),
        }
    }
}

/// What [`verify`] found. Counts cover the intact records, up to the first problem (after a
/// broken record nothing can be trusted, so verification stops there).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VerifyReport {
    /// Intact records.
    pub records: u64,
    /// Intact `open` records: the writer runs recorded in the file.
    pub runs: u64,
    /// The last intact record; `None` when there is none.
    pub head: Option<RecordRef>,
    /// No problem and the last record is a `close`. `false` for a log still being written, a
    /// crashed writer, and a log cut at a line boundary alike: see the crate docs.
    pub closed_cleanly: bool,
    /// Bytes from the start of the file to the end of the last intact line.
    pub intact_bytes: u64,
    /// The first problem found, `None` when the chain is intact to the end of the file.
    pub problem: Option<Problem>,
}

impl VerifyReport {
    /// Intact to the end of the file (a running or crashed writer's log included). A torn final
    /// record is a problem here; the writer recovers from it, the verifier reports it.
    pub fn exit_ok(&self) -> bool {
        self.problem.is_none()
    }

    /// Whether the last intact record is exactly `seq` with `hash`: checks the log against a head
    /// recorded elsewhere (the other side's log, a ticket, a printout), which is the only way to
    /// detect records cut off the end at a line boundary.
    pub fn matches_head(&self, seq: u64, hash: &RecordHash) -> bool {
        self.head == Some(RecordRef { seq, hash: *hash })
    }

    fn fmt_head(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.head {
            Some(head) => write!(f, ", head {} {}…", head.seq, head.hash.short()),
            None => Ok(()),
        }
    }
}

fn plural(n: u64, word: &str) -> String {
    if n == 1 {
        format!("1 {word}")
    } else {
        format!("{n} {word}s")
    }
}

/// One line for a command line, without the file name (print it as `{path}: {report}`).
impl fmt::Display for VerifyReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let records = plural(self.records, "record");
        match &self.problem {
            None => {
                write!(f, "{records} in {}, chain intact", plural(self.runs, "run"))?;
                self.fmt_head(f)?;
                if self.closed_cleanly {
                    write!(f, ", closed cleanly")
                } else {
                    write!(
                        f,
                        ", ends without a close record (still being written, crashed, \
                         or cut at a line boundary)"
                    )
                }
            }
            Some(Problem::Empty) => write!(f, "{}", Problem::Empty),
            Some(problem @ Problem::TornTail { .. }) => {
                write!(f, "{problem}; all {records} before it intact")?;
                self.fmt_head(f)
            }
            Some(problem) => {
                write!(f, "{problem}; the {records} before it are intact")?;
                self.fmt_head(f)
            }
        }
    }
}

/// The chain walked so far.
#[derive(Default)]
struct Chain {
    records: u64,
    runs: u64,
    head: Option<RecordRef>,
    last_was_close: bool,
    intact_bytes: u64,
    lines: u64,
}

impl Chain {
    /// Takes the next complete line (without its `\n`).
    fn line(&mut self, line: &[u8]) -> Result<(), Problem> {
        self.lines += 1;
        let line_no = self.lines;
        if line.len() >= MAX_LINE_BYTES {
            return Err(too_long(line_no));
        }
        let parsed = record::parse_line(line).map_err(|detail| Problem::BadLine {
            line: line_no,
            detail,
        })?;
        if parsed.claimed != parsed.computed {
            return Err(Problem::HashMismatch {
                line: line_no,
                seq: parsed.seq,
            });
        }
        // Saturating: 2^64 records cannot be written.
        let expected = self.head.map_or(0, |head| head.seq.saturating_add(1));
        if parsed.seq != expected {
            return Err(Problem::SeqGap {
                line: line_no,
                expected,
                found: parsed.seq,
            });
        }
        let expected_prev = self.head.map_or(RecordHash::ZERO, |head| head.hash);
        if parsed.prev != expected_prev.to_hex() {
            return Err(Problem::BrokenLink {
                line: line_no,
                seq: parsed.seq,
                expected_prev,
                found_prev: parsed.prev,
            });
        }
        let starts_run = self.head.is_none() || self.last_was_close;
        if starts_run && parsed.kind != KIND_OPEN {
            return Err(Problem::NotStartedWithOpen {
                line: line_no,
                seq: parsed.seq,
                found_kind: parsed.kind,
            });
        }
        if parsed.kind == KIND_OPEN {
            self.runs += 1;
        }
        self.last_was_close = parsed.kind == KIND_CLOSE;
        self.records += 1;
        self.head = Some(RecordRef {
            seq: parsed.seq,
            hash: parsed.claimed,
        });
        self.intact_bytes += line.len() as u64 + 1;
        Ok(())
    }

    /// The final bytes of the file, with no `\n` after them.
    fn torn(self, partial: &[u8]) -> VerifyReport {
        let line = self.lines + 1;
        let problem = if partial.len() >= MAX_LINE_BYTES {
            too_long(line)
        } else if record::is_plausible_prefix(partial) {
            Problem::TornTail {
                line,
                bytes: partial.len() as u64,
            }
        } else {
            Problem::BadLine {
                line,
                detail: "final line without newline, and not the start of a record".to_owned(),
            }
        };
        self.fail(problem)
    }

    fn fail(self, problem: Problem) -> VerifyReport {
        VerifyReport {
            records: self.records,
            runs: self.runs,
            head: self.head,
            closed_cleanly: false,
            intact_bytes: self.intact_bytes,
            problem: Some(problem),
        }
    }

    fn finish(self) -> VerifyReport {
        if self.lines == 0 {
            return self.fail(Problem::Empty);
        }
        VerifyReport {
            records: self.records,
            runs: self.runs,
            head: self.head,
            closed_cleanly: self.last_was_close,
            intact_bytes: self.intact_bytes,
            problem: None,
        }
    }
}

fn too_long(line: u64) -> Problem {
    Problem::BadLine {
        line,
        detail: format!("longer than {MAX_LINE_BYTES} bytes"),
    }
}

/// Verifies a log file. `Err` only when the file cannot be read; everything wrong with its content
/// is in the report.
pub fn verify(path: impl AsRef<Path>) -> Result<VerifyReport, AuditError> {
    let path = path.as_ref();
    let io_err = |source| AuditError::Io {
        op: "read",
        path: path.to_path_buf(),
        source,
    };
    let file = File::open(path).map_err(io_err)?;
    verify_reader(BufReader::with_capacity(MAX_LINE_BYTES, file)).map_err(io_err)
}

/// Verifies a log in memory.
pub fn verify_bytes(bytes: &[u8]) -> VerifyReport {
    let mut chain = Chain::default();
    let mut rest = bytes;
    while !rest.is_empty() {
        let Some(end) = rest.iter().position(|&b| b == b'\n') else {
            return chain.torn(rest);
        };
        if let Err(problem) = chain.line(&rest[..end]) {
            return chain.fail(problem);
        }
        rest = &rest[end + 1..];
    }
    chain.finish()
}

/// Verifies a log from a reader, holding at most one line ([`MAX_LINE_BYTES`]) in memory.
pub fn verify_reader<R: BufRead>(mut reader: R) -> io::Result<VerifyReport> {
    let mut chain = Chain::default();
    let mut line = Vec::with_capacity(1024);
    loop {
        line.clear();
        match read_line_bounded(&mut reader, &mut line, MAX_LINE_BYTES - 1)? {
            LineEnd::Eof => return Ok(chain.finish()),
            LineEnd::Newline => {
                if let Err(problem) = chain.line(&line) {
                    return Ok(chain.fail(problem));
                }
            }
            LineEnd::TooLong => {
                let problem = too_long(chain.lines + 1);
                return Ok(chain.fail(problem));
            }
            LineEnd::NoNewline => return Ok(chain.torn(&line)),
        }
    }
}

enum LineEnd {
    /// No bytes before the end of the input.
    Eof,
    /// `buf` holds a line; its `\n` was consumed.
    Newline,
    /// `buf` holds the final bytes of the input, which have no `\n`.
    NoNewline,
    /// The line is longer than allowed; reading stopped.
    TooLong,
}

/// Reads up to and excluding the next `\n` into `buf`, never holding more than `max` bytes.
fn read_line_bounded<R: BufRead>(
    reader: &mut R,
    buf: &mut Vec<u8>,
    max: usize,
) -> io::Result<LineEnd> {
    loop {
        let available = match reader.fill_buf() {
            Ok(available) => available,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e),
        };
        if available.is_empty() {
            return Ok(if buf.is_empty() {
                LineEnd::Eof
            } else {
                LineEnd::NoNewline
            });
        }
        let newline = available.iter().position(|&b| b == b'\n');
        let chunk = &available[..newline.unwrap_or(available.len())];
        if chunk.len() > max - buf.len() {
            return Ok(LineEnd::TooLong);
        }
        buf.extend_from_slice(chunk);
        let used = chunk.len() + usize::from(newline.is_some());
        reader.consume(used);
        if newline.is_some() {
            return Ok(LineEnd::Newline);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Reads one byte per call, to exercise lines split across reads.
    struct Trickle<'a>(&'a [u8]);

    impl io::Read for Trickle<'_> {
        fn read(&mut self, out: &mut [u8]) -> io::Result<usize> {
            let n = usize::from(!self.0.is_empty() && !out.is_empty());
            out[..n].copy_from_slice(&self.0[..n]);
            self.0 = &self.0[n..];
            Ok(n)
        }
    }

    #[test]
    fn reader_and_bytes_agree_on_lines_split_across_reads() {
        let (first, hash) = record::encode_line(
            0,
            &RecordHash::ZERO,
            KIND_OPEN,
            &serde_json::json!({"writer": "t"}),
        )
        .expect("encodes");
        let (second, _) =
            record::encode_line(1, &hash, "command", &serde_json::json!({})).expect("encodes");
        let mut bytes = [first, second].concat();
        bytes.extend_from_within(..40);
        let from_bytes = verify_bytes(&bytes);
        let from_reader =
            verify_reader(BufReader::with_capacity(7, Trickle(&bytes))).expect("reads");
        assert_eq!(from_bytes, from_reader);
        assert_eq!(from_bytes.records, 2);
        assert_eq!(
            from_bytes.problem,
            Some(Problem::TornTail { line: 3, bytes: 40 })
        );
    }

    #[test]
    fn overlong_line_is_a_bad_line_in_both() {
        let bytes = vec![b'a'; MAX_LINE_BYTES + 10];
        let expected = Some(too_long(1));
        assert_eq!(verify_bytes(&bytes).problem, expected);
        let from_reader = verify_reader(BufReader::new(&bytes[..])).expect("reads");
        assert_eq!(from_reader.problem, expected);
    }
}
