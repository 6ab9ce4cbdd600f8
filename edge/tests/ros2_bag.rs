//! `--source mcap:FILE`: a simulator recording written as a ROS 2 bag by an independent tool
//! (`tests/ros2/bag_from_recording.py`, with the `mcap-ros2-support` package's CDR) reads back
//! as the same frames, and `eval` on the bag gives the same figures as on the recording.
//!
//! Needs python3 with numpy, pillow, mcap and mcap-ros2-support (tests/ros2/requirements.txt);
//! without them the test says SKIPPED and passes.
//!
//! Run: `cargo test -p loggrip-edge --test ros2_bag`.

use std::path::{Path, PathBuf};
use std::process::Command;

use loggrip_edge::sim::cli::{ExportArgs, ScenarioArgs, export};
use loggrip_edge::sim::{SourceOptions, open_source};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("loggrip-ros2-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn python_has_mcap_ros2() -> bool {
    Command::new("python3")
        .args(["-c", "import numpy, PIL, mcap_ros2.writer"])
        .status()
        .is_ok_and(|s| s.success())
}

/// `eval --json` of `source`, without the fields that name the source or time the run.
fn eval_json(source: &str) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_loggrip-edge"))
        .args([
            "eval", "--source", source, "--method", "all", "--json", "--quiet",
        ])
        .output()
        .expect("run loggrip-edge eval");
    assert!(
        out.status.success(),
        "eval --source {source}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("eval JSON");
    strip(&mut v);
    v
}

fn strip(v: &mut serde_json::Value) {
    if let serde_json::Value::Object(map) = v {
        map.retain(|k, _| k != "source" && !k.ends_with("_ms"));
        for x in map.values_mut() {
            strip(x);
        }
    }
}

/// Same structure and numbers (in arrays too) equal to 1e-9 (relative).
fn assert_close(a: &serde_json::Value, b: &serde_json::Value, at: &str) {
    use serde_json::Value;
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let kx: Vec<_> = x.keys().collect();
            let ky: Vec<_> = y.keys().collect();
            assert_eq!(kx, ky, "keys at {at}");
            for (k, va) in x {
                assert_close(va, &y[k], &format!("{at}.{k}"));
            }
        }
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "length at {at}");
            for (i, (va, vb)) in x.iter().zip(y).enumerate() {
                assert_close(va, vb, &format!("{at}[{i}]"));
            }
        }
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (x.as_f64().expect("f64"), y.as_f64().expect("f64"));
            assert!(
                (x - y).abs() <= 1e-9 * x.abs().max(1.0),
                "{at}: recording {x} vs bag {y}"
            );
        }
        _ => assert_eq!(a, b, "at {at}"),
    }
}

#[test]
fn a_bag_made_from_a_recording_reads_as_the_same_frames_and_scores() {
    if !python_has_mcap_ros2() {
        println!(
            "SKIPPED: python3 with mcap-ros2-support not found (pip install -r tests/ros2/requirements.txt)"
        );
        return;
    }
    let dir = tmp("rec");
    export(&ExportArgs {
        scenario: ScenarioArgs {
            scenario: "dense".to_owned(),
            seed: None,
            resolution: None,
            threads: Some(2),
        },
        out: dir.clone(),
        frames: Some(24),
        no_truth: false,
        quiet: true,
    })
    .expect("export");
    let bag = dir.with_extension("mcap");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/ros2/bag_from_recording.py");
    let status = Command::new("python3")
        .arg(&script)
        .arg(&dir)
        .arg(&bag)
        .status()
        .expect("python3");
    assert!(status.success(), "{} failed", script.display());

    let options = SourceOptions::default();
    let mut rec = open_source(dir.to_str().expect("utf-8"), &options).expect("recording");
    let bag_spec = format!("mcap:{}", bag.display());
    let mut from_bag = open_source(&bag_spec, &options).expect("bag");
    assert_eq!(from_bag.intrinsics(), rec.intrinsics());
    assert!(from_bag.logs_truth().is_some(), "logs.json beside the bag");
    let mut frames = 0;
    while let Some(want) = rec.next_frame() {
        let want = want.expect("recording frame");
        let got = from_bag
            .next_frame()
            .expect("as many frames")
            .expect("bag frame");
        assert_eq!(got.index, want.index);
        assert!((got.stamp_s - want.stamp_s).abs() < 1e-9);
        assert!(got.rgb == want.rgb, "frame {}: RGB differs", want.index);
        assert!(
            got.depth_m
                .iter()
                .zip(&want.depth_m)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "frame {}: depth differs",
            want.index
        );
        let pose_gap = (got.world_from_camera.inverse() * want.world_from_camera).to_homogeneous()
            - nalgebra::Matrix4::identity();
        assert!(pose_gap.norm() < 1e-9, "frame {}: pose", want.index);
        let (gt, wt) = (got.truth.expect("truth"), want.truth.expect("truth"));
        assert!(gt.instance_mask == wt.instance_mask);
        assert_eq!(gt.world_from_camera, wt.world_from_camera);
        frames += 1;
    }
    assert!(from_bag.next_frame().is_none());
    assert_eq!(frames, 24);

    let (a, b) = (
        eval_json(dir.to_str().expect("utf-8")),
        eval_json(&bag_spec),
    );
    assert!(
        a["methods"]["paper"]["estimates"].as_u64() > Some(0),
        "the recording gives estimates: {a}"
    );
    assert_close(&a, &b, "eval");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_file(&bag);
    let _ = std::fs::remove_dir_all(bag.with_extension("truth"));
}
