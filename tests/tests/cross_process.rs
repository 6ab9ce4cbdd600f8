//! Real `loggrip-edge` and `loggrip-operator` processes talking over Zenoh on loopback.

// Helpers of this test binary unwrap like the tests themselves.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeSet;
use std::process::Command;
use std::time::Duration;

use loggrip_tests::{Proc, bin, endpoint, free_port, router};

fn watcher(args: &[&str]) -> Proc {
    let mut cmd = Command::new(bin("loggrip-operator"));
    cmd.args(["watch", "--json", "--site", "it"]).args(args);
    Proc::spawn("loggrip-operator watch", cmd)
}

fn edge(machine: &str, args: &[&str]) -> Proc {
    let mut cmd = Command::new(bin("loggrip-edge"));
    cmd.args([
        "run",
        "--source",
        "standin",
        "--site",
        "it",
        "--machine",
        machine,
        "--frames",
        "75",
        "--rate-hz",
        "25",
    ])
    .args(args);
    Proc::spawn("loggrip-edge run", cmd)
}

/// Parses the watcher's JSON lines and checks what an operator must see of one edge run.
fn check_watch_output(stdout: &[u8], machine: &str) {
    let text = String::from_utf8_lossy(stdout);
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("bad JSON line {l:?}: {e}")))
        .collect();
    let mine: Vec<&serde_json::Value> = lines.iter().filter(|l| l["machine"] == machine).collect();
    let channels: BTreeSet<&str> = mine.iter().filter_map(|l| l["channel"].as_str()).collect();
    for want in ["status", "detections", "candidates", "alive"] {
        assert!(
            channels.contains(want),
            "no {want} message seen; output:\n{text}"
        );
    }
    assert!(
        mine.iter().all(|l| l["ok"] == true),
        "a message was refused:\n{text}"
    );
    // Sequence numbers are per sender, shared by its channels; channels have different
    // priorities, so only the order within one channel is kept.
    for channel in ["status", "detections", "candidates"] {
        let seqs: Vec<u64> = mine
            .iter()
            .filter(|l| l["channel"] == channel)
            .filter_map(|l| l["seq"].as_u64())
            .collect();
        assert!(
            seqs.windows(2).all(|w| w[0] < w[1]),
            "{channel} out of order: {seqs:?}"
        );
    }
    let alive: Vec<&str> = mine
        .iter()
        .filter(|l| l["channel"] == "alive")
        .filter_map(|l| l["summary"].as_str())
        .collect();
    assert_eq!(alive.first(), Some(&"online"), "{text}");
    assert_eq!(
        alive.last(),
        Some(&"offline"),
        "the edge's exit must be seen: {text}"
    );
    let detections = mine.iter().filter(|l| l["channel"] == "detections").count();
    assert!(
        detections >= 40,
        "only {detections} of 75 frames arrived:\n{text}"
    );
}

/// Starts a watcher, then an edge on the stand-in, and checks what the watcher saw of it.
fn watch_one_edge_run(machine: &str, watch_args: &[&str], edge_args: &[&str]) {
    let watch = watcher(&[watch_args, &["--duration-s", "7"]].concat());
    std::thread::sleep(Duration::from_millis(800));
    let edge_out = edge(machine, edge_args).wait_with_deadline(Duration::from_secs(30));
    assert!(
        edge_out.status.success(),
        "edge failed: {}",
        String::from_utf8_lossy(&edge_out.stderr)
    );
    let out = watch.wait_with_deadline(Duration::from_secs(30));
    assert!(
        out.status.success(),
        "watch failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    check_watch_output(&out.stdout, machine);
}

#[test]
fn edge_and_operator_talk_peer_to_peer_on_loopback() {
    let ep = endpoint(free_port());
    watch_one_edge_run("peer-1", &["--listen", &ep], &["--connect", &ep]);
}

#[test]
fn edge_and_operator_talk_through_a_router_as_clients() {
    let (_router, ep) = router();
    let client = ["--mode", "client", "--connect", &ep];
    watch_one_edge_run("client-1", &client, &client);
}

#[test]
fn a_multicast_endpoint_is_refused_with_a_clear_error() {
    let mut cmd = Command::new(bin("loggrip-edge"));
    cmd.args(["run", "--frames", "1", "--connect", "udp/224.0.0.224:7446"]);
    let out = Proc::spawn("loggrip-edge run", cmd).wait_with_deadline(Duration::from_secs(20));
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("multicast"), "{stderr}");
}

#[test]
fn help_explains_every_command() {
    for (bin_name, subcommands) in [
        ("loggrip-edge", &["run", "sim", "eval"][..]),
        ("loggrip-operator", &["watch", "router"][..]),
    ] {
        let out = Command::new(bin(bin_name)).arg("--help").output().unwrap();
        assert!(out.status.success());
        let help = String::from_utf8_lossy(&out.stdout);
        for sub in subcommands {
            assert!(
                help.contains(sub),
                "{bin_name} --help does not mention {sub}:\n{help}"
            );
        }
        // The shared Zenoh flags are on every command that opens a session.
        let sub = subcommands[0];
        let out = Command::new(bin(bin_name))
            .args([sub, "--help"])
            .output()
            .unwrap();
        let help = String::from_utf8_lossy(&out.stdout);
        for flag in ["--config", "--mode", "--connect", "--listen"] {
            assert!(
                help.contains(flag),
                "{bin_name} {sub} --help lacks {flag}:\n{help}"
            );
        }
        assert!(
            help.contains("Multicast scouting is switched off"),
            "{help}"
        );
    }
}

/// The whole sparse experiment, as the demo runs it: the station takes control, switches the
/// edge to semi-auto and approves every proposal the edge judges graspable; the edge's crane
/// grips until the scenario's five logs are loaded (`--until-cleared` fails the edge otherwise).
#[test]
fn a_station_loads_every_log_of_the_sparse_experiment() {
    let port = free_port();
    let mut station = Command::new(bin("loggrip-operator"));
    station.args([
        "run",
        "--site",
        "it",
        "--machine",
        "loop-1",
        "--policy",
        "auto-approve",
        "--json",
        "--listen",
        &endpoint(port),
    ]);
    let station = Proc::spawn("loggrip-operator run", station);
    std::thread::sleep(Duration::from_millis(800));
    let mut edge = Command::new(bin("loggrip-edge"));
    edge.args([
        "run",
        "--site",
        "it",
        "--machine",
        "loop-1",
        "--source",
        "sim:sparse",
        "--until-cleared",
        "--grip-s",
        "1",
        "--connect",
        &endpoint(port),
    ]);
    let edge_out = Proc::spawn("loggrip-edge run", edge).wait_with_deadline(Duration::from_mins(8));
    let edge_log = String::from_utf8_lossy(&edge_out.stderr);
    assert!(edge_out.status.success(), "edge failed:\n{edge_log}");
    let out = station.wait_with_deadline(Duration::from_mins(1));
    let station_log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "station failed:\n{station_log}");
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "summary is not JSON ({e}):\n{}",
            String::from_utf8_lossy(&out.stdout)
        )
    });
    assert!(
        edge_log.contains("ControlChanged"),
        "control was never granted:\n{edge_log}"
    );
    assert!(
        edge_log.contains("to: SemiAuto"),
        "never semi-auto:\n{edge_log}"
    );
    let approvals = summary["approvals_sent"].as_u64().unwrap();
    let grips =
        summary["logs_loaded"].as_u64().unwrap() + summary["grips_failed"].as_u64().unwrap();
    assert_eq!(
        summary["logs_loaded"], 5,
        "the station counts five logs loaded: {summary}\n{station_log}"
    );
    assert!(
        edge_log.contains("every log of the scenario is loaded"),
        "{edge_log}"
    );
    assert!(grips >= 5 && approvals >= grips, "{summary}");
    println!(
        "sparse, all five logs loaded: {} grips failed, candidate latency median {} ms, p99 {} ms",
        summary["grips_failed"],
        summary["candidate_latency_ms"]["median"],
        summary["candidate_latency_ms"]["p99"]
    );
    // Every grip started on the edge was approved by the station: never more grips than approvals.
    let started = edge_log.matches("GripStarted").count() as u64;
    assert!(
        started <= approvals,
        "{started} grips for {approvals} approvals:\n{edge_log}"
    );
    assert_eq!(summary["commands_rejected"], 0, "{summary}\n{edge_log}");
    assert_eq!(summary["samples_refused"], 0, "{summary}");
}

/// Starts an edge on `sim:sparse` whose stderr lines arrive, with their arrival time, on the
/// returned channel.
fn streaming_edge(
    machine: &str,
    connect: &str,
    extra: &[&str],
) -> (
    std::process::Child,
    std::sync::mpsc::Receiver<(std::time::Instant, String)>,
) {
    use std::io::BufRead as _;
    let mut child = Command::new(bin("loggrip-edge"))
        .args([
            "run",
            "--site",
            "it",
            "--machine",
            machine,
            "--source",
            "sim:sparse",
        ])
        .args(["--mode", "client", "--connect", connect])
        .args(extra)
        .env("RUST_LOG", "info,zenoh=warn,zenoh_transport=warn")
        .env("NO_COLOR", "1")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::sync_channel(10_000);
    std::thread::Builder::new()
        .name("edge-stderr".into())
        .spawn(move || {
            for line in std::io::BufReader::new(stderr).lines() {
                let Ok(line) = line else { break };
                if tx.send((std::time::Instant::now(), line)).is_err() {
                    break;
                }
            }
        })
        .unwrap();
    (child, rx)
}

/// Waits for an edge log line containing `needle`; panics with what was seen after `limit`.
fn wait_for_line(
    rx: &std::sync::mpsc::Receiver<(std::time::Instant, String)>,
    needle: &str,
    limit: Duration,
    seen: &mut Vec<String>,
) -> std::time::Instant {
    let start = std::time::Instant::now();
    while start.elapsed() < limit {
        if let Ok((at, line)) = rx.recv_timeout(Duration::from_millis(100)) {
            seen.push(line.clone());
            if line.contains(needle) {
                return at;
            }
        }
    }
    panic!(
        "no edge line with {needle:?} within {limit:?}:\n{}",
        seen.join("\n")
    );
}

fn station(machine: &str, connect: &str) -> Proc {
    let mut cmd = Command::new(bin("loggrip-operator"));
    cmd.args([
        "run",
        "--site",
        "it",
        "--machine",
        machine,
        "--policy",
        "auto-approve",
    ])
    .args([
        "--operator",
        "anna@cabin",
        "--mode",
        "client",
        "--connect",
        connect,
    ]);
    Proc::spawn("loggrip-operator run", cmd)
}

#[test]
fn an_estop_from_a_second_operator_latches() {
    let (_router, ep) = router();
    let _station = station("estop-1", &ep);
    let (mut edge, lines) = streaming_edge("estop-1", &ep, &["--frames", "400"]);
    let mut seen = Vec::new();
    wait_for_line(&lines, "to: SemiAuto", Duration::from_mins(2), &mut seen);
    let out = Command::new(bin("loggrip-operator"))
        .args([
            "send",
            "estop",
            "--json",
            "--operator",
            "bob@office",
            "--site",
            "it",
        ])
        .args(["--machine", "estop-1", "--mode", "client", "--connect", &ep])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let reply: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(reply["outcome"]["Accepted"]["mode"], "EStop", "{reply}");
    wait_for_line(
        &lines,
        "to: EStop, by: Some(OperatorId(\"bob@office\"))",
        Duration::from_secs(10),
        &mut seen,
    );
    // Latched: for the next 3 s nothing starts a grip, whatever the station approves, and a
    // grip that was under way was stopped.
    let until = std::time::Instant::now() + Duration::from_secs(3);
    while std::time::Instant::now() < until {
        if let Ok((_, line)) = lines.recv_timeout(Duration::from_millis(100)) {
            assert!(
                !line.contains("GripStarted"),
                "a grip started after the e-stop: {line}"
            );
            assert!(
                !line.contains("to: SemiAuto"),
                "the e-stop did not latch: {line}"
            );
        }
    }
    let _ = edge.kill();
    let _ = edge.wait();
}

#[test]
fn killing_the_operator_mid_grip_holds_the_edge_within_the_watchdog() {
    let (_router, ep) = router();
    let station = station("wd-1", &ep);
    // A long grip, so that the station dies while it runs.
    let (mut edge, lines) = streaming_edge(
        "wd-1",
        &ep,
        &["--frames", "600", "--grip-s", "8", "--watchdog-ms", "500"],
    );
    let mut seen = Vec::new();
    wait_for_line(&lines, "GripStarted", Duration::from_mins(3), &mut seen);
    let killed_at = std::time::Instant::now();
    drop(station); // kill -9: no release, no goodbye
    let hold_at = wait_for_line(&lines, "to: Hold", Duration::from_secs(10), &mut seen);
    let after_kill_ms = hold_at.saturating_duration_since(killed_at).as_millis();
    println!("edge in hold {after_kill_ms} ms after the operator was killed (watchdog 500 ms)");
    // 500 ms after the last heartbeat (sent every 100 ms) plus one 50 ms watchdog tick, with
    // room for a loaded CI machine.
    assert!(
        after_kill_ms <= 1500,
        "hold came {after_kill_ms} ms after the kill:\n{}",
        seen.join("\n")
    );
    wait_for_line(&lines, "GripFailed", Duration::from_secs(5), &mut seen);
    let _ = edge.kill();
    let _ = edge.wait();
}
