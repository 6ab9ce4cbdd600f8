//! The audit log end to end: writing, every kind of tampering, recovery, `kill -9`.
//!
//! Run with `cargo test -p loggrip-audit` (add `-- --nocapture` to see the kill results).

use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{OnceLock, PoisonError, RwLock, RwLockReadGuard};
use std::time::{Duration, Instant};

use loggrip_audit::{
    AuditError, AuditLog, Durability, MAX_LINE_BYTES, Opened, Problem, RecordHash, RecordRef,
    verify, verify_bytes, verify_reader,
};
use proptest::prelude::*;
use serde_json::{Value, json};

/// Held (read) by every test that writes a log, and (write) around each `spawn` of the kill
/// test: a child forked while another test holds a log open shares that file's lock until its
/// `exec`, and a reopen in that moment failed with `Locked` (once in CI). `spawn` returns after
/// the `exec`, so no test opens a log while a child could still hold one of its locks.
static FORK: RwLock<()> = RwLock::new(());

fn no_fork() -> RwLockReadGuard<'static, ()> {
    FORK.read().unwrap_or_else(PoisonError::into_inner)
}

/// A fresh directory under the system temp dir, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        static NEXT: AtomicU64 = AtomicU64::new(0);
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let dir =
            std::env::temp_dir().join(format!("loggrip-audit-{name}-{}-{n}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).expect("create temp dir");
        Self(dir)
    }

    fn join(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = fs::remove_dir_all(&self.0);
    }
}

fn identity(writer: &str) -> Value {
    json!({"writer": writer, "site": "test-site", "machine": "crane-1"})
}

const KINDS: [&str; 4] = ["command", "reply", "mode", "grip"];

/// Writes one run: `open`, `n` records of several kinds, and `close` if `close`. Returns the refs
/// of the head after opening (the `open`, or the `recovered` after it) and of every record after.
fn write_run(path: &Path, writer: &str, n: u64, close: bool) -> Vec<RecordRef> {
    let mut log = AuditLog::create_or_append(path, identity(writer)).expect("open log");
    let mut refs = vec![log.head()];
    for i in 0..n {
        let kind = KINDS[(i % 4) as usize];
        let durability = if i % 3 == 0 {
            Durability::Durable
        } else {
            Durability::Buffered
        };
        let body = json!({"i": i, "note": format!("record-{i}"), "ok": true});
        refs.push(log.append(kind, body, durability).expect("append"));
    }
    if close {
        refs.push(log.close().expect("close"));
    }
    refs
}

/// The file's lines, each with its `\n`.
fn lines(bytes: &[u8]) -> Vec<Vec<u8>> {
    bytes
        .split_inclusive(|&b| b == b'\n')
        .map(<[u8]>::to_vec)
        .collect()
}

/// The JSON object of a complete line.
fn record_json(line: &[u8]) -> Value {
    let text = std::str::from_utf8(line)
        .expect("utf-8")
        .trim_end_matches('\n');
    let (_, json) = text.split_once(' ').expect("hash, space, json");
    serde_json::from_str(json).expect("json")
}

/// A log of one closed run with 20 records between `open` and `close` (22 records, lines 1..=22;
/// record `seq` is on line `seq + 1` and the record appended `i`-th is `seq = i + 1`).
fn sample(dir: &TempDir) -> (PathBuf, Vec<RecordRef>, Vec<u8>) {
    let path = dir.join("audit.log");
    let refs = write_run(&path, "loggrip-edge", 20, true);
    let bytes = fs::read(&path).expect("read log");
    (path, refs, bytes)
}

/// A valid line for a record made up by hand (as someone who knows the format could).
fn forged_line(seq: u64, prev: &RecordHash, kind: &str) -> Vec<u8> {
    let json =
        format!(r#"{{"seq":{seq},"prev":"{prev}","time_unix_ns":0,"kind":"{kind}","body":{{}}}}"#);
    let hash = RecordHash::of_json(json.as_bytes());
    format!("{hash} {json}\n").into_bytes()
}

#[test]
fn round_trip_counts_kinds_and_head() {
    let _fork = no_fork();
    let dir = TempDir::new("round-trip");
    let (path, refs, bytes) = sample(&dir);
    assert_eq!(refs.len(), 22);
    for (i, r) in refs.iter().enumerate() {
        assert_eq!(r.seq, i as u64, "append returns consecutive numbers");
    }
    let report = verify(&path).expect("verify");
    let head = refs[21];
    assert_eq!(report.problem, None);
    assert!(report.exit_ok());
    assert_eq!(report.records, 22);
    assert_eq!(report.runs, 1);
    assert!(report.closed_cleanly);
    assert_eq!(report.head, Some(head));
    assert!(report.matches_head(head.seq, &head.hash));
    assert!(!report.matches_head(head.seq, &refs[20].hash));
    assert_eq!(report.intact_bytes, bytes.len() as u64);
    assert_eq!(verify_bytes(&bytes), report);
    assert_eq!(
        report.to_string(),
        format!(
            "22 records in 1 run, chain intact, head 21 {}…, closed cleanly",
            head.hash.short()
        )
    );

    let lines = lines(&bytes);
    assert_eq!(lines.len(), 22);
    let open = record_json(&lines[0]);
    assert_eq!(open["kind"], "open");
    assert_eq!(open["prev"], "0".repeat(64));
    assert_eq!(open["body"]["writer"], "loggrip-edge");
    assert_eq!(open["body"]["machine"], "crane-1");
    assert_eq!(open["body"]["format"], 1);
    assert_eq!(record_json(&lines[1])["kind"], "command");
    assert_eq!(record_json(&lines[2])["kind"], "reply");
    assert_eq!(record_json(&lines[2])["prev"], refs[1].hash.to_hex());
    let close = record_json(&lines[21]);
    assert_eq!(close["kind"], "close");
    assert_eq!(close["body"]["records"], 22);
    for (line, r) in lines.iter().zip(&refs) {
        assert!(line.starts_with(r.hash.to_hex().as_bytes()));
    }
}

#[test]
fn edited_body_is_a_hash_mismatch_at_that_line() {
    let _fork = no_fork();
    let dir = TempDir::new("edit-body");
    let (_, _, mut bytes) = sample(&dir);
    let at = bytes
        .windows(9)
        .position(|w| w == b"record-7\"")
        .expect("record 8's note");
    bytes[at + 6] = b'X';
    let report = verify_bytes(&bytes);
    assert_eq!(
        report.problem,
        Some(Problem::HashMismatch { line: 9, seq: 8 })
    );
    assert_eq!(report.records, 8);
    assert_eq!(report.head.map(|h| h.seq), Some(7));
    assert!(!report.exit_ok());
    assert!(
        report
            .to_string()
            .starts_with("record 8 (line 9) was edited: its hash does not match; the 8 records")
    );
}

#[test]
fn edited_hash_is_a_hash_mismatch() {
    let _fork = no_fork();
    let dir = TempDir::new("edit-hash");
    let (_, _, bytes) = sample(&dir);
    let mut lines = lines(&bytes);
    lines[4][0] = if lines[4][0] == b'0' { b'1' } else { b'0' };
    let report = verify_bytes(&lines.concat());
    assert_eq!(
        report.problem,
        Some(Problem::HashMismatch { line: 5, seq: 4 })
    );
}

#[test]
fn upper_case_hash_is_not_accepted() {
    let _fork = no_fork();
    let dir = TempDir::new("upper");
    let (_, _, bytes) = sample(&dir);
    let mut lines = lines(&bytes);
    let line = lines
        .iter()
        .position(|l| l[..64].iter().any(u8::is_ascii_lowercase))
        .expect("a hash with a letter");
    lines[line][..64].make_ascii_uppercase();
    let report = verify_bytes(&lines.concat());
    assert!(
        matches!(report.problem, Some(Problem::BadLine { line: l, .. }) if l == line as u64 + 1),
        "{report}"
    );
}

#[test]
fn deleted_middle_record_is_detected_at_the_following_line() {
    let _fork = no_fork();
    let dir = TempDir::new("delete");
    let (_, _, bytes) = sample(&dir);
    let mut lines = lines(&bytes);
    lines.remove(5); // record 5
    let report = verify_bytes(&lines.concat());
    assert_eq!(
        report.problem,
        Some(Problem::SeqGap {
            line: 6,
            expected: 5,
            found: 6
        })
    );
    assert_eq!(report.records, 5);
}

#[test]
fn deleted_first_record_is_detected_at_line_one() {
    let _fork = no_fork();
    let dir = TempDir::new("delete-first");
    let (_, _, bytes) = sample(&dir);
    let lines = lines(&bytes);
    let report = verify_bytes(&lines[1..].concat());
    assert_eq!(
        report.problem,
        Some(Problem::SeqGap {
            line: 1,
            expected: 0,
            found: 1
        })
    );
}

#[test]
fn swapped_records_are_detected_at_the_first_swapped_line() {
    let _fork = no_fork();
    let dir = TempDir::new("swap");
    let (_, _, bytes) = sample(&dir);
    let mut lines = lines(&bytes);
    lines.swap(3, 4); // records 3 and 4, lines 4 and 5
    let report = verify_bytes(&lines.concat());
    assert_eq!(
        report.problem,
        Some(Problem::SeqGap {
            line: 4,
            expected: 3,
            found: 4
        })
    );
}

#[test]
fn record_from_another_log_breaks_the_link() {
    let _fork = no_fork();
    let dir = TempDir::new("foreign");
    let (_, _, bytes) = sample(&dir);
    let other = dir.join("other.log");
    write_run(&other, "loggrip-operator", 20, true);
    let mut lines = lines(&bytes);
    lines[3] = self::lines(&fs::read(&other).expect("read other"))[3].clone();
    let report = verify_bytes(&lines.concat());
    assert!(
        matches!(
            report.problem,
            Some(Problem::BrokenLink { line: 4, seq: 3, ref found_prev, .. })
                if found_prev.len() == 64
        ),
        "{report}"
    );
    assert!(
        report
            .to_string()
            .contains("does not chain to the record before it")
    );
}

#[test]
fn run_must_start_with_open() {
    let forged = forged_line(0, &RecordHash::ZERO, "command");
    let report = verify_bytes(&forged);
    assert_eq!(
        report.problem,
        Some(Problem::NotStartedWithOpen {
            line: 1,
            seq: 0,
            found_kind: "command".to_owned()
        })
    );

    // After a `close`, only an `open` may follow.
    let dir = TempDir::new("after-close");
    let (_, refs, mut bytes) = sample(&dir);
    bytes.extend(forged_line(22, &refs[21].hash, "command"));
    let report = verify_bytes(&bytes);
    assert!(matches!(
        report.problem,
        Some(Problem::NotStartedWithOpen {
            line: 23,
            seq: 22,
            ..
        })
    ));
}

#[test]
fn cut_at_a_line_boundary_is_intact_but_unclosed_and_fails_the_head() {
    let _fork = no_fork();
    let dir = TempDir::new("cut-line");
    let (_, refs, bytes) = sample(&dir);
    let kept = lines(&bytes)[..10].concat();
    let report = verify_bytes(&kept);
    assert_eq!(report.problem, None);
    assert!(report.exit_ok());
    assert_eq!(report.records, 10);
    assert!(!report.closed_cleanly);
    let real_head = refs[21];
    assert!(!report.matches_head(real_head.seq, &real_head.hash));
    assert!(report.matches_head(9, &refs[9].hash));
    assert!(report.to_string().ends_with(
        "ends without a close record (still being written, crashed, or cut at a line boundary)"
    ));
}

#[test]
fn cut_mid_line_is_a_torn_tail() {
    let _fork = no_fork();
    let dir = TempDir::new("cut-mid");
    let (_, refs, bytes) = sample(&dir);
    let mut kept = lines(&bytes)[..10].concat();
    kept.extend_from_slice(&lines(&bytes)[10][..30]);
    let report = verify_bytes(&kept);
    assert_eq!(
        report.problem,
        Some(Problem::TornTail {
            line: 11,
            bytes: 30
        })
    );
    assert!(!report.exit_ok());
    assert_eq!(report.records, 10);
    assert_eq!(report.head, Some(refs[9]));
    assert_eq!(
        report.to_string(),
        format!(
            "torn final record (kill -9 mid-write?), 30 bytes on line 11; all 10 records before \
             it intact, head 9 {}…",
            refs[9].hash.short()
        )
    );
}

#[test]
fn appended_garbage_is_a_bad_line() {
    let _fork = no_fork();
    let dir = TempDir::new("garbage");
    let (_, _, mut bytes) = sample(&dir);
    bytes.extend_from_slice(b"hello, auditor\n");
    let report = verify_bytes(&bytes);
    assert!(
        matches!(report.problem, Some(Problem::BadLine { line: 23, .. })),
        "{report}"
    );
    assert_eq!(report.records, 22);

    // Garbage without a newline is not mistaken for a torn record.
    bytes.truncate(bytes.len() - 1);
    assert!(matches!(
        verify_bytes(&bytes).problem,
        Some(Problem::BadLine { line: 23, .. })
    ));
}

#[test]
fn empty_file_and_missing_file() {
    let report = verify_bytes(b"");
    assert_eq!(report.problem, Some(Problem::Empty));
    assert!(!report.exit_ok());
    let dir = TempDir::new("missing");
    assert!(matches!(
        verify(dir.join("nope.log")),
        Err(AuditError::Io { op: "read", .. })
    ));
}

#[test]
fn create_or_append_recovers_a_torn_tail() {
    let _fork = no_fork();
    let dir = TempDir::new("recover");
    let path = dir.join("audit.log");
    let refs = write_run(&path, "loggrip-edge", 10, false); // killed: no close
    let intact = fs::read(&path).expect("read");
    let mut torn = intact.clone();
    torn.extend_from_slice(&forged_line(11, &refs[10].hash, "command")[..50]);
    fs::write(&path, &torn).expect("write torn");

    let mut log = AuditLog::create_or_append(&path, identity("loggrip-edge")).expect("recovers");
    assert_eq!(
        log.opened(),
        Opened::Continued {
            prior_records: 11,
            previous_closed: false,
            torn_bytes: 50
        }
    );
    log.append("command", json!({"after": "recovery"}), Durability::Durable)
        .expect("append");
    log.close().expect("close");

    let bytes = fs::read(&path).expect("read");
    assert!(
        bytes.starts_with(&intact),
        "the intact records are never rewritten"
    );
    let report = verify_bytes(&bytes);
    assert_eq!(report.problem, None);
    assert_eq!(report.records, 15); // 11 + open, recovered, command, close
    assert_eq!(report.runs, 2);
    assert!(report.closed_cleanly);
    let lines = lines(&bytes);
    let open = record_json(&lines[11]);
    assert_eq!(open["kind"], "open");
    assert_eq!(open["prev"], refs[10].hash.to_hex());
    let recovered = record_json(&lines[12]);
    assert_eq!(recovered["kind"], "recovered");
    assert_eq!(
        recovered["body"],
        json!({"torn_bytes": 50, "after_seq": 10})
    );
}

#[test]
fn create_or_append_refuses_a_tampered_log_and_leaves_it_alone() {
    let _fork = no_fork();
    let dir = TempDir::new("refuse");
    let (path, _, mut bytes) = sample(&dir);
    let at = bytes
        .windows(9)
        .position(|w| w == b"record-3\"")
        .expect("record 4's note");
    bytes[at + 7] = b'9';
    fs::write(&path, &bytes).expect("write tampered");

    let err = AuditLog::create_or_append(&path, identity("loggrip-edge")).expect_err("refuses");
    assert!(
        matches!(
            err,
            AuditError::Tampered {
                problem: Problem::HashMismatch { line: 5, seq: 4 },
                intact_records: 4,
                ..
            }
        ),
        "{err}"
    );
    assert!(
        err.to_string().contains("record 4 (line 5) was edited"),
        "{err}"
    );
    assert_eq!(fs::read(&path).expect("read"), bytes, "not touched");

    // Garbage after the records: refused too, not cut off.
    let dir = TempDir::new("refuse-garbage");
    let (path, _, mut bytes) = sample(&dir);
    bytes.extend_from_slice(b"not a record\n");
    fs::write(&path, &bytes).expect("write");
    assert!(matches!(
        AuditLog::create_or_append(&path, identity("x")),
        Err(AuditError::Tampered {
            problem: Problem::BadLine { line: 23, .. },
            ..
        })
    ));
    assert_eq!(fs::read(&path).expect("read"), bytes, "not touched");
}

#[test]
fn reopen_after_close_starts_a_new_run_chained_to_it() {
    let _fork = no_fork();
    let dir = TempDir::new("reopen");
    let (path, refs, _) = sample(&dir);
    let mut log = AuditLog::create_or_append(&path, identity("loggrip-operator")).expect("reopen");
    assert_eq!(
        log.opened(),
        Opened::Continued {
            prior_records: 22,
            previous_closed: true,
            torn_bytes: 0
        }
    );
    assert_eq!(log.head().seq, 22, "the new open is record 22");
    log.append("reply", json!(null), Durability::Buffered)
        .expect("append");
    let close = log.close().expect("close");
    let bytes = fs::read(&path).expect("read");
    let lines = lines(&bytes);
    let open = record_json(&lines[22]);
    assert_eq!(
        open["kind"], "open",
        "no recovered record after a clean close"
    );
    assert_eq!(open["prev"], refs[21].hash.to_hex());
    assert_eq!(open["body"]["writer"], "loggrip-operator");
    assert_eq!(record_json(&lines[24])["body"]["records"], 3);
    let report = verify_bytes(&bytes);
    assert_eq!(report.problem, None);
    assert_eq!((report.records, report.runs), (25, 2));
    assert_eq!(report.head, Some(close));
}

#[test]
fn reopen_after_crash_records_the_unclosed_run() {
    let _fork = no_fork();
    let dir = TempDir::new("crash");
    let path = dir.join("audit.log");
    let refs = write_run(&path, "loggrip-edge", 3, false);
    let log = AuditLog::create_or_append(&path, identity("loggrip-edge")).expect("reopen");
    assert_eq!(
        log.opened(),
        Opened::Continued {
            prior_records: 4,
            previous_closed: false,
            torn_bytes: 0
        }
    );
    drop(log);
    let bytes = fs::read(&path).expect("read");
    let recovered = record_json(&lines(&bytes)[5]);
    assert_eq!(recovered["kind"], "recovered");
    assert_eq!(
        recovered["body"],
        json!({"torn_bytes": 0, "after_seq": refs[3].seq})
    );
    assert_eq!(verify_bytes(&bytes).problem, None);
}

#[test]
fn empty_or_torn_only_file_starts_over_with_record_zero() {
    let _fork = no_fork();
    let dir = TempDir::new("empty");
    for (name, content) in [
        ("empty.log", &b""[..]),
        ("torn.log", &b"0123456789abcdef01"[..]),
    ] {
        let path = dir.join(name);
        fs::write(&path, content).expect("write");
        let log = AuditLog::create_or_append(&path, identity("loggrip-edge")).expect("opens");
        assert_eq!(log.head().seq, 1, "open and recovered");
        drop(log);
        let bytes = fs::read(&path).expect("read");
        assert_eq!(verify_bytes(&bytes).problem, None, "{name}");
        let recovered = record_json(&lines(&bytes)[1]);
        assert_eq!(
            recovered["body"],
            json!({"torn_bytes": content.len(), "after_seq": null}),
            "{name}"
        );
    }
}

#[test]
fn a_second_writer_is_locked_out() {
    let _fork = no_fork();
    let dir = TempDir::new("lock");
    let path = dir.join("audit.log");
    let log = AuditLog::create_or_append(&path, identity("a")).expect("first");
    assert!(matches!(
        AuditLog::create_or_append(&path, identity("b")),
        Err(AuditError::Locked { .. })
    ));
    log.close().expect("close");
    AuditLog::create_or_append(&path, identity("b")).expect("free after close");
}

#[test]
fn bad_appends_are_refused_and_write_nothing() {
    let _fork = no_fork();
    let dir = TempDir::new("refusals");
    let path = dir.join("audit.log");
    let mut log = AuditLog::create_or_append(&path, identity("loggrip-edge")).expect("open");
    for kind in [
        "open",
        "close",
        "recovered",
        "",
        "Command",
        "a b",
        &"x".repeat(33),
    ] {
        assert!(
            matches!(
                log.append(kind, json!({}), Durability::Buffered),
                Err(AuditError::InvalidKind { .. })
            ),
            "{kind:?}"
        );
    }
    let big = json!({"blob": "x".repeat(MAX_LINE_BYTES)});
    assert!(matches!(
        log.append("command", big, Durability::Durable),
        Err(AuditError::RecordTooLarge { .. })
    ));
    let mut deep = json!(0);
    for _ in 0..100 {
        deep = json!({ "d": deep });
    }
    assert!(matches!(
        log.append("command", deep, Durability::Durable),
        Err(AuditError::BodyTooDeep { .. })
    ));
    // Just under the limit is fine.
    let fits = json!("y".repeat(MAX_LINE_BYTES - 300));
    log.append("grip.v2", fits, Durability::Durable)
        .expect("fits");
    let head = log.close().expect("close");
    let report = verify(&path).expect("verify");
    assert_eq!(report.problem, None);
    assert_eq!(report.records, 3);
    assert_eq!(report.head, Some(head));

    for bad in [
        json!("edge"),
        json!({"site": "s"}),
        json!({"writer": ""}),
        json!({"writer": "w", "format": 2}),
    ] {
        assert!(matches!(
            AuditLog::create_or_append(dir.join("other.log"), bad),
            Err(AuditError::InvalidIdentity { .. })
        ));
    }
    assert!(!dir.join("other.log").exists());
}

#[cfg(unix)]
#[test]
fn new_log_is_private() {
    use std::os::unix::fs::PermissionsExt;
    let _fork = no_fork();
    let dir = TempDir::new("mode");
    let path = dir.join("audit.log");
    AuditLog::create_or_append(&path, identity("loggrip-edge")).expect("create");
    let mode = fs::metadata(&path).expect("stat").permissions().mode();
    assert_eq!(mode & 0o777, 0o600);
}

#[test]
fn head_round_trips_through_text() {
    let _fork = no_fork();
    let dir = TempDir::new("head-text");
    let (path, refs, _) = sample(&dir);
    let typed: RecordRef = refs[21].to_string().parse().expect("parses");
    let report = verify(&path).expect("verify");
    assert!(report.matches_head(typed.seq, &typed.hash));
}

// ---------------------------------------------------------------------------------------------
// kill -9

const CHILD_ENV: &str = "LOGGRIP_AUDIT_CHILD";
const CHILD_TEST: &str = "kill_child_helper";

/// Not a test of its own: the body of the child process [`kill_9_mid_write_loses_at_most_the_record_in_flight`]
/// starts (this test binary again, filtered to this test, with the log's path in `CHILD_ENV`).
/// Appends until killed (bounded, in case the parent is gone).
#[test]
fn kill_child_helper() {
    let Some(path) = std::env::var_os(CHILD_ENV) else {
        return;
    };
    let mut log = AuditLog::create_or_append(&path, identity("kill-child")).expect("child opens");
    let pad = "p".repeat(300);
    let big = "b".repeat(40 * 1024); // spans pages: a kill can land inside its write
    let started = Instant::now();
    for i in 0..200_000_u64 {
        let pad = if i % 16 == 5 { &big } else { &pad };
        let durability = if i % 4 == 0 {
            Durability::Durable
        } else {
            Durability::Buffered
        };
        log.append(
            KINDS[(i % 4) as usize],
            json!({"i": i, "pad": pad}),
            durability,
        )
        .expect("child appends");
        if started.elapsed() > Duration::from_mins(1) {
            break;
        }
    }
}

fn count_lines(path: &Path) -> u64 {
    // `split` yields one piece more than there are newlines.
    fs::read(path).map_or(0, |bytes| bytes.split(|&b| b == b'\n').count() as u64 - 1)
}

#[test]
fn kill_9_mid_write_loses_at_most_the_record_in_flight() {
    const KILLS: u64 = 5;
    const MIN_RECORDS: u64 = 200;
    let dir = TempDir::new("kill");
    let path = dir.join("audit.log");
    let exe = std::env::current_exe().expect("test binary");
    let mut before = 0;
    for round in 0..KILLS {
        let spawning = FORK.write().unwrap_or_else(PoisonError::into_inner);
        let mut child = Command::new(&exe)
            .args(["--exact", CHILD_TEST, "--nocapture", "--test-threads=1"])
            .env(CHILD_ENV, &path)
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn child");
        drop(spawning);
        let deadline = Instant::now() + Duration::from_mins(1);
        while count_lines(&path) < before + MIN_RECORDS {
            assert!(Instant::now() < deadline, "child too slow");
            if let Some(status) = child.try_wait().expect("try_wait") {
                panic!("child exited early: {status}");
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        std::thread::sleep(Duration::from_micros(round * 397 % 1000));
        child.kill().expect("SIGKILL"); // SIGKILL on unix
        child.wait().expect("reap child");

        let bytes = fs::read(&path).expect("read");
        let report = verify_bytes(&bytes);
        let torn = match report.problem {
            None => 0,
            Some(Problem::TornTail { bytes, line }) => {
                assert_eq!(line, report.records + 1, "torn line is the last one");
                bytes
            }
            Some(ref problem) => panic!("kill {round}: {problem}"),
        };
        assert!(torn < MAX_LINE_BYTES as u64);
        assert_eq!(report.intact_bytes + torn, bytes.len() as u64);
        assert!(report.records >= before + MIN_RECORDS);
        eprintln!(
            "kill {round}: {} records in the file ({} written by the child), torn tail {torn} bytes",
            report.records,
            report.records - before
        );

        let log = AuditLog::create_or_append(&path, identity("kill-parent")).expect("recovers");
        assert_eq!(
            log.opened(),
            Opened::Continued {
                prior_records: report.records,
                previous_closed: false,
                torn_bytes: torn
            }
        );
        log.close().expect("close");
        let bytes = fs::read(&path).expect("read");
        let after = verify_reader(&bytes[..]).expect("verify");
        assert_eq!(after.problem, None, "kill {round}: {after}");
        assert!(after.closed_cleanly);
        assert_eq!(after.records, report.records + 3, "open, recovered, close");
        let recovered = record_json(&lines(&bytes)[report.records as usize + 1]);
        assert_eq!(
            recovered["body"],
            json!({"torn_bytes": torn, "after_seq": report.records - 1})
        );
        before = after.records;
    }
    assert_eq!(verify(&path).expect("verify").runs, 2 * KILLS);
}

// ---------------------------------------------------------------------------------------------
// Properties

/// Two runs, the second one unclosed-then-recovered, with several kinds: 32 records.
fn sample_bytes() -> &'static [u8] {
    static BYTES: OnceLock<Vec<u8>> = OnceLock::new();
    BYTES.get_or_init(|| {
        let _fork = no_fork();
        let dir = TempDir::new("prop");
        let path = dir.join("audit.log");
        write_run(&path, "loggrip-edge", 10, true);
        write_run(&path, "loggrip-operator", 6, false);
        write_run(&path, "loggrip-edge", 8, true);
        fs::read(&path).expect("read")
    })
}

fn sample_head() -> RecordRef {
    verify_bytes(sample_bytes()).head.expect("head")
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(1024))]

    #[test]
    fn flipping_any_byte_is_detected(index in any::<prop::sample::Index>(), mask in 1u8..=255) {
        let mut bytes = sample_bytes().to_vec();
        let at = index.index(bytes.len());
        bytes[at] ^= mask;
        let report = verify_bytes(&bytes);
        prop_assert!(report.problem.is_some(), "flip at {} not detected: {}", at, report);
        prop_assert!(!report.exit_ok());
        let from_reader = verify_reader(&bytes[..]).expect("in memory");
        prop_assert_eq!(from_reader, report);
    }

    #[test]
    fn cutting_anywhere_is_torn_or_fails_the_head(cut in 0..sample_bytes().len()) {
        let bytes = &sample_bytes()[..cut];
        let report = verify_bytes(bytes);
        let head = sample_head();
        prop_assert!(!report.matches_head(head.seq, &head.hash));
        if cut == 0 {
            prop_assert_eq!(report.problem, Some(Problem::Empty));
        } else if bytes[cut - 1] == b'\n' {
            prop_assert_eq!(report.problem, None);
        } else {
            prop_assert!(matches!(report.problem, Some(Problem::TornTail { .. })), "{}", report);
        }
    }

    #[test]
    fn deleting_or_moving_a_line_is_detected(from in any::<prop::sample::Index>(), to in any::<prop::sample::Index>()) {
        let mut lines = lines(sample_bytes());
        let n = lines.len();
        let (from, to) = (from.index(n), to.index(n));
        let line = lines.remove(from);
        if from != to {
            lines.insert(to, line); // moved
        }
        let report = verify_bytes(&lines.concat());
        if from == n - 1 && from == to {
            // The last line deleted is indistinguishable from a log cut at a line boundary.
            prop_assert_eq!(&report.problem, &None);
            prop_assert!(!report.closed_cleanly);
        } else {
            prop_assert!(report.problem.is_some(), "{}", report);
        }
        let head = sample_head();
        prop_assert!(!report.matches_head(head.seq, &head.hash));
    }

    #[test]
    fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..400)) {
        let report = verify_bytes(&bytes);
        prop_assert_eq!(verify_reader(&bytes[..]).expect("in memory"), report);
    }
}
