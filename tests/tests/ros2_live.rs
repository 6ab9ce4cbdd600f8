//! Live ROS 2 over Zenoh: a Python stand-in for the ZED ROS 2 wrapper (the `eclipse-zenoh`
//! client, publishing a bag's CDR messages on `rmw_zenoh` keys) feeds a real `loggrip-edge run
//! --source ros2:...`; the edge publishes its candidates to operators as usual and, with
//! `--ros2-out`, as ROS 2 poses, which the same script decodes with mcap-ros2-support's CDR
//! decoder. Everything on loopback, through a router on a free port.
//!
//! Needs python3 with tests/ros2/requirements.txt installed; without it: SKIPPED.

// Helpers of this test binary unwrap like the tests themselves.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use loggrip_tests::{Proc, bin, router};

fn python_has_tools() -> bool {
    Command::new("python3")
        .args([
            "-c",
            "import numpy, PIL, zenoh, mcap_ros2.writer, mcap_ros2._dynamic, rosbags.typesys",
        ])
        .status()
        .is_ok_and(|s| s.success())
}

fn script(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("ros2")
        .join(name)
}

#[test]
fn the_edge_reads_live_ros2_topics_and_answers_in_ros2() {
    if !python_has_tools() {
        println!(
            "SKIPPED: python3 lacks the ROS 2 test tools (pip install -r tests/ros2/requirements.txt)"
        );
        return;
    }
    let dir = std::env::temp_dir().join(format!("loggrip-ros2-live-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = Command::new(bin("loggrip-edge"))
        .args([
            "sim",
            "export",
            "--scenario",
            "dense",
            "--frames",
            "20",
            "--quiet",
        ])
        .arg("--out")
        .arg(&dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let bag = dir.with_extension("mcap");
    let status = Command::new("python3")
        .arg(script("bag_from_recording.py"))
        .arg(&dir)
        .arg(&bag)
        .status()
        .unwrap();
    assert!(status.success());

    let (_router, ep) = router();

    let mut ros = Command::new("python3");
    ros.arg(script("publish_bag.py"))
        .arg(&bag)
        .args(["--connect", &ep, "--rate-hz", "6", "--loop"])
        .args(["--listen-machine", "it_ros2", "--duration-s", "40"]);
    let ros = Proc::spawn("publish_bag.py", ros);
    let mut watch = Command::new(bin("loggrip-operator"));
    watch
        .args(["watch", "--json", "--site", "it", "--mode", "client"])
        .args(["--connect", &ep, "--duration-s", "40"]);
    let watch = Proc::spawn("loggrip-operator watch", watch);

    let mut edge = Command::new(bin("loggrip-edge"));
    edge.args([
        "run",
        "--site",
        "it",
        "--machine",
        "it-ros2",
        "--frames",
        "8",
    ])
    .arg("--source")
    .arg(format!("ros2:connect={ep},wait=30"))
    .args(["--segmenter", "onnx", "--ros2-out", "--model"])
    .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/logseg-v1.onnx"))
    .args(["--mode", "client", "--connect", &ep]);
    let edge_out = Proc::spawn("loggrip-edge run", edge).wait_with_deadline(Duration::from_mins(2));
    let edge_err = String::from_utf8_lossy(&edge_out.stderr).to_string();
    assert!(edge_out.status.success(), "edge failed:\n{edge_err}");

    // The ROS 2 side: the edge's PoseArray (and PoseStamped) messages, on the right keys.
    let ros_out = ros.wait_with_deadline(Duration::from_secs(90));
    check_ros2_output(&String::from_utf8_lossy(&ros_out.stdout), &edge_err);

    // The operator side: the same frames' candidates over loggrip's own protocol.
    let watch_out = watch.wait_with_deadline(Duration::from_secs(90));
    let watched = String::from_utf8_lossy(&watch_out.stdout);
    let candidates = watched
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|l| l["machine"] == "it-ros2" && l["channel"] == "candidates")
        .count();
    assert!(
        candidates >= 6,
        "{candidates} candidate messages:\n{watched}"
    );
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_file(&bag);
    let _ = std::fs::remove_dir_all(bag.with_extension("truth"));
}

/// What the script printed: its hashes line, then the edge's messages, decoded.
fn check_ros2_output(text: &str, edge_err: &str) {
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("bad line {l:?}: {e}")))
        .collect();
    let hashes = &lines.first().expect("the hashes line")["hashes"];
    let arrays: Vec<&serde_json::Value> = lines
        .iter()
        .filter(|l| {
            l["key"]
                .as_str()
                .is_some_and(|k| k.contains("/candidates/"))
        })
        .collect();
    assert!(
        arrays.len() >= 6,
        "{} PoseArray messages from 8 frames:\n{text}\nedge:\n{edge_err}",
        arrays.len()
    );
    let array_hash = hashes["geometry_msgs/msg/PoseArray"].as_str().unwrap();
    let stamped_hash = hashes["geometry_msgs/msg/PoseStamped"].as_str().unwrap();
    for l in lines.iter().filter(|l| l.get("key").is_some()) {
        assert!(l.get("error").is_none(), "undecodable: {l}");
        assert_eq!(l["frame_id"], "map", "{l}");
        assert_eq!(l["attachment_len"], 33, "{l}");
        let key = l["key"].as_str().unwrap();
        let want = if key.contains("/grip/") {
            format!("0/loggrip/it_ros2/grip/geometry_msgs::msg::dds_::PoseStamped_/{stamped_hash}")
        } else {
            format!(
                "0/loggrip/it_ros2/candidates/geometry_msgs::msg::dds_::PoseArray_/{array_hash}"
            )
        };
        assert_eq!(key, want);
    }
    // Sequence numbers increase, stamps are the bag's (moved on by the replays).
    let seqs: Vec<i64> = arrays
        .iter()
        .filter_map(|l| l["sequence"].as_i64())
        .collect();
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
}
