//! Signed commands and audit logs through the real binaries: a station that signs its commands
//! loads logs from an edge that holds an allow-list, while unsigned and foreign-key commands are
//! refused; both sides' audit logs verify, and every kind of tampering is caught by
//! `loggrip-operator audit verify`. And an edge killed with `kill -9` while it writes its audit
//! log loses at most the record in flight.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use loggrip_tests::{Proc, bin, router};

const SITE: &str = "sa";

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("loggrip-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `loggrip-operator keygen`: returns the allow-list line it printed.
fn keygen(dir: &Path, operator: &str) -> String {
    let key = dir.join(format!("{operator}.key"));
    let out = Command::new(bin("loggrip-operator"))
        .args(["keygen", "--operator", operator, "--out"])
        .arg(&key)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt as _;
        let mode = std::fs::metadata(&key).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o600, "the secret key must be private");
    }
    String::from_utf8(out.stdout).unwrap().trim().to_owned()
}

fn send(router: &str, machine: &str, operator: &str, key: Option<&Path>) -> serde_json::Value {
    let mut cmd = Command::new(bin("loggrip-operator"));
    cmd.args(["send", "estop", "--json", "--operator", operator])
        .args(["--site", SITE, "--machine", machine])
        .args(["--mode", "client", "--connect", router]);
    if let Some(key) = key {
        cmd.arg("--signing-key").arg(key);
    }
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// `send`, retried until the edge is up and answers (it may still be starting its simulator).
fn send_when_up(
    router: &str,
    machine: &str,
    operator: &str,
    key: Option<&Path>,
) -> serde_json::Value {
    let start = Instant::now();
    loop {
        let mut cmd = Command::new(bin("loggrip-operator"));
        cmd.args(["send", "estop", "--json", "--operator", operator])
            .args(["--site", SITE, "--machine", machine, "--timeout-ms", "500"])
            .args(["--mode", "client", "--connect", router]);
        if let Some(key) = key {
            cmd.arg("--signing-key").arg(key);
        }
        let out = cmd.output().unwrap();
        if out.status.success() {
            return serde_json::from_slice(&out.stdout).unwrap();
        }
        assert!(
            start.elapsed() < Duration::from_mins(2),
            "the edge never answered: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

fn not_authorized(reply: &serde_json::Value) -> String {
    reply["outcome"]["Rejected"]["reason"]["NotAuthorized"]["detail"]
        .as_str()
        .unwrap_or_else(|| panic!("expected NotAuthorized, got {reply}"))
        .to_owned()
}

fn verify(file: &Path, extra: &[&str]) -> (bool, String) {
    let out: Output = Command::new(bin("loggrip-operator"))
        .args(["audit", "verify"])
        .arg(file)
        .args(extra)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
    )
}

fn head_of(file: &Path) -> String {
    let (ok, json) = verify(file, &["--json"]);
    assert!(ok, "{json}");
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    v["head"].as_str().unwrap().to_owned()
}

#[test]
fn a_signing_station_loads_logs_and_others_are_refused_and_both_audit_logs_verify() {
    let dir = scratch("signed");
    let anna = keygen(&dir, "anna");
    keygen(&dir, "mallory");
    let list = dir.join("operators.keys");
    std::fs::write(&list, format!("# site sa\n{anna}\n")).unwrap();
    let (_router, ep) = router();

    let mut edge = Command::new(bin("loggrip-edge"));
    edge.args([
        "run",
        "--site",
        SITE,
        "--machine",
        "m1",
        "--source",
        "sim:sparse",
    ])
    .args([
        "--frames",
        "330",
        "--grip-s",
        "1",
        "--mode",
        "client",
        "--connect",
        &ep,
    ])
    .arg("--operator-keys")
    .arg(&list)
    .arg("--audit")
    .arg(dir.join("edge.audit"));
    let edge = Proc::spawn("loggrip-edge run", edge);
    let mut station = Command::new(bin("loggrip-operator"));
    station
        .args([
            "run",
            "--site",
            SITE,
            "--machine",
            "m1",
            "--policy",
            "auto-approve",
        ])
        .args(["--operator", "anna", "--json", "--http", "off"])
        .args(["--mode", "client", "--connect", &ep])
        .arg("--signing-key")
        .arg(dir.join("anna.key"))
        .arg("--audit")
        .arg(dir.join("station.audit"));
    let station = Proc::spawn("loggrip-operator run", station);

    // While the station drives: an unsigned e-stop and one signed by a key on no list.
    let unsigned = not_authorized(&send_when_up(&ep, "m1", "bob", None));
    assert!(unsigned.contains("not signed"), "{unsigned}");
    let foreign = not_authorized(&send(&ep, "m1", "mallory", Some(&dir.join("mallory.key"))));
    assert!(foreign.contains("allow-list"), "{foreign}");

    let edge_out = edge.wait_with_deadline(Duration::from_mins(6));
    let edge_log = String::from_utf8_lossy(&edge_out.stderr);
    assert!(edge_out.status.success(), "edge failed:\n{edge_log}");
    let out = station.wait_with_deadline(Duration::from_mins(1));
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!("{e}: {}", String::from_utf8_lossy(&out.stderr));
    });
    assert!(
        summary["logs_loaded"].as_u64().unwrap() >= 1,
        "the signing station loaded nothing: {summary}\n{edge_log}"
    );
    assert!(
        !edge_log.contains("to: EStop"),
        "a refused e-stop stopped the machine:\n{edge_log}"
    );
    println!(
        "signed: station loaded {} logs with {} signed approvals; unsigned and foreign e-stops refused",
        summary["logs_loaded"], summary["approvals_sent"]
    );

    // Both logs are intact and closed, and record what happened.
    for (name, must_contain) in [
        (
            "edge.audit",
            ["\"NotAuthorized\"", "\"GripStarted\"", "\"grip\""],
        ),
        (
            "station.audit",
            ["\"command\"", "\"reply\"", "\"edge-event\""],
        ),
    ] {
        let file = dir.join(name);
        let (ok, report) = verify(&file, &[]);
        assert!(
            ok && report.contains("chain intact") && report.contains("closed cleanly"),
            "{report}"
        );
        let text = std::fs::read_to_string(&file).unwrap();
        for needle in must_contain {
            assert!(text.contains(needle), "{name} lacks {needle}");
        }
        println!("audit: {report}");
    }
    tamper_checks(&dir, &dir.join("edge.audit"));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Every kind of tampering with a real edge log is named by `audit verify`.
fn tamper_checks(dir: &Path, original: &Path) {
    let text = std::fs::read_to_string(original).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert!(lines.len() > 6, "too short a log to tamper with");
    let head = head_of(original);
    let write = |name: &str, lines: &[&str], newline: bool| {
        let path = dir.join(name);
        let mut body = lines.join("\n");
        if newline {
            body.push('\n');
        }
        std::fs::write(&path, body).unwrap();
        path
    };
    let mid = lines.len() / 2;
    // Edited: one character of a body.
    let mut edited: Vec<String> = lines.iter().map(|l| (*l).to_owned()).collect();
    edited[mid] = edited[mid].replacen("\"seq\":", "\"seq\": ", 1);
    let edited_refs: Vec<&str> = edited.iter().map(String::as_str).collect();
    let cases: Vec<(&str, PathBuf, String)> = vec![
        (
            "edited",
            write("edited", &edited_refs, true),
            format!("line {}", mid + 1),
        ),
        (
            "deleted",
            write(
                "deleted",
                &[&lines[..mid], &lines[mid + 1..]].concat(),
                true,
            ),
            format!("line {}", mid + 1),
        ),
        (
            "reordered",
            {
                let mut swapped = lines.clone();
                swapped.swap(mid, mid + 1);
                write("reordered", &swapped, true)
            },
            format!("line {}", mid + 1),
        ),
        (
            "torn",
            {
                let cut = &text[..text.len() - 10];
                let path = dir.join("torn");
                std::fs::write(&path, cut).unwrap();
                path
            },
            "torn".to_owned(),
        ),
    ];
    for (what, path, needle) in cases {
        let (ok, report) = verify(&path, &[]);
        assert!(!ok, "{what} log passed: {report}");
        assert!(
            report.contains(&needle),
            "{what}: {report} (expected {needle:?})"
        );
        println!("audit: {what}: {report}");
    }
    // Cut at a line boundary: intact by itself, caught against the head recorded before.
    let cut = write("cut", &lines[..lines.len() - 2], true);
    let (ok, report) = verify(&cut, &[]);
    assert!(ok && !report.contains("closed cleanly"), "{report}");
    let (ok, report) = verify(&cut, &["--expect-head", &head]);
    assert!(!ok && report.contains("EXPECTED HEAD"), "{report}");
    println!("audit: cut at a line boundary: {report}");
}

#[test]
fn an_edge_killed_mid_write_loses_at_most_the_record_in_flight() {
    let dir = scratch("kill");
    let audit = dir.join("edge.audit");
    let (_router, ep) = router();
    let mut kills = Vec::new();
    for round in 0..3 {
        let mut edge = Command::new(bin("loggrip-edge"));
        edge.args([
            "run",
            "--site",
            SITE,
            "--machine",
            "k1",
            "--source",
            "standin",
        ])
        .args(["--mode", "client", "--connect", &ep])
        .arg("--audit")
        .arg(&audit);
        let edge = Proc::spawn("loggrip-edge run", edge);
        std::thread::sleep(Duration::from_millis(1500));
        // Commands keep the edge writing: each e-stop (accepted from anyone, as this edge has
        // no allow-list) is a command record and, the first time, a mode-change record.
        let start = Instant::now();
        let mut sent = 0;
        while start.elapsed() < Duration::from_millis(1200 + 300 * round) {
            let _ = send(&ep, "k1", "bob", None);
            sent += 1;
        }
        drop(edge); // SIGKILL, mid-run and probably mid-write
        let (ok, report) = verify(&audit, &[]);
        assert!(
            ok || report.contains("torn"),
            "round {round}: after kill -9 the log is broken, not just torn: {report}"
        );
        kills.push(format!(
            "round {round}: {sent} commands, then kill -9: {report}"
        ));
    }
    // A new run continues the chain, after cutting a torn record if there is one.
    let mut edge = Command::new(bin("loggrip-edge"));
    edge.args([
        "run",
        "--site",
        SITE,
        "--machine",
        "k1",
        "--source",
        "standin",
        "--frames",
        "5",
    ])
    .args(["--mode", "client", "--connect", &ep])
    .arg("--audit")
    .arg(&audit);
    let out = Proc::spawn("loggrip-edge run", edge).wait_with_deadline(Duration::from_mins(1));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (ok, report) = verify(&audit, &[]);
    assert!(
        ok && report.contains("4 runs") && report.contains("closed cleanly"),
        "{report}"
    );
    let text = std::fs::read_to_string(&audit).unwrap();
    assert_eq!(
        text.matches("\"recovered\"").count(),
        3,
        "one recovery per kill"
    );
    for line in kills {
        println!("audit kill: {line}");
    }
    println!("audit kill: after restart: {report}");
    std::fs::remove_dir_all(&dir).unwrap();
}
