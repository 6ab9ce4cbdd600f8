//! Simulator export -> recording reader round trip, determinism, and source specs.
//!
//! Run: `cargo test -p loggrip-edge --test sim_export`.

use std::path::{Path, PathBuf};

use loggrip_edge::sim::cli::{ExportArgs, ScenarioArgs, export};
use loggrip_edge::sim::{FrameSource, Scenario, SimSource, SourceOptions, open_source};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("loggrip-sim-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn export_to(dir: &Path, frames: u64, threads: usize) -> u64 {
    export(&ExportArgs {
        scenario: ScenarioArgs {
            scenario: "sparse".to_owned(),
            seed: Some(5),
            resolution: None,
            threads: Some(threads),
        },
        out: dir.to_owned(),
        frames: Some(frames),
        no_truth: false,
        quiet: true,
    })
    .expect("export")
}

/// All files under `dir`, sorted, with their bytes.
fn files(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_owned()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).expect("read_dir") {
            let p = entry.expect("entry").path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let bytes = std::fs::read(&p).expect("read");
                out.push((p.strip_prefix(dir).expect("prefix").to_owned(), bytes));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn export_is_byte_identical_and_reads_back() {
    let (a, b) = (tmp("a"), tmp("b"));
    assert_eq!(export_to(&a, 3, 1), 3);
    assert_eq!(export_to(&b, 3, 2), 3);
    let (fa, fb) = (files(&a), files(&b));
    let names: Vec<_> = fa.iter().map(|f| f.0.display().to_string()).collect();
    for want in [
        "camera.json",
        "rgb.txt",
        "depth.txt",
        "groundtruth.txt",
        "logs.json",
        "mask.txt",
        "truth_poses.txt",
        "rgb/000002.png",
        "depth/000002.png",
        "mask/000002.png",
    ] {
        assert!(
            names.iter().any(|n| n == want),
            "{want} missing in {names:?}"
        );
    }
    assert_eq!(fa, fb, "two exports (1 and 2 threads) differ");

    // Read back and compare with the live simulator.
    let mut rec = open_source(a.to_str().expect("utf-8"), &SourceOptions::default()).expect("open");
    let mut sim = SimSource::new(
        Scenario::built_in("sparse").expect("built-in"),
        &SourceOptions {
            seed: Some(5),
            frames: Some(3),
            ..SourceOptions::default()
        },
    );
    assert_eq!(rec.intrinsics(), sim.intrinsics());
    assert_eq!(rec.len_hint(), Some(3));
    // logs.json goes through decimal text: equal to the last bit or two.
    let (rl, sl) = (
        rec.logs_truth().expect("logs.json"),
        sim.logs_truth().expect("logs"),
    );
    assert_eq!(rl.len(), sl.len());
    for (a, b) in rl.iter().zip(&sl) {
        assert_eq!(a.id, b.id);
        assert!((a.small_end - b.small_end).norm() < 1e-12);
        assert!((a.large_end - b.large_end).norm() < 1e-12);
        assert!((a.small_diameter_m - b.small_diameter_m).abs() < 1e-12);
        assert!((a.large_diameter_m - b.large_diameter_m).abs() < 1e-12);
    }
    for _ in 0..3 {
        let r = rec.next_frame().expect("frame").expect("readable");
        let s = sim.next_frame().expect("frame").expect("rendered");
        assert_eq!(r.rgb, s.rgb);
        let worst = r
            .depth_m
            .iter()
            .zip(&s.depth_m)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(
            worst <= 0.0005 + 1e-6,
            "depth differs by {worst} m (mm quantisation)"
        );
        let (rt, st) = (r.truth.expect("truth"), s.truth.expect("truth"));
        assert_eq!(rt.instance_mask, st.instance_mask);
        let dp = r.world_from_camera.translation.vector - s.world_from_camera.translation.vector;
        assert!(dp.norm() < 1e-5);
        assert!((r.stamp_s - s.stamp_s).abs() < 1e-6);
    }
    assert!(rec.next_frame().is_none());
    let _ = std::fs::remove_dir_all(&a);
    let _ = std::fs::remove_dir_all(&b);
}

#[test]
fn source_specs() {
    let opts = SourceOptions {
        frames: Some(1),
        ..SourceOptions::default()
    };
    for spec in ["sim:sparse", "sim:dense", "sim:unorganized"] {
        let mut s = open_source(spec, &opts).expect(spec);
        assert_eq!(s.len_hint(), Some(1));
        assert!(s.next_frame().expect("one frame").is_ok());
        assert!(s.next_frame().is_none());
        assert!(s.logs_truth().is_some_and(|l| !l.is_empty()));
    }
    let dir = tmp("spec");
    std::fs::create_dir_all(&dir).expect("mkdir");
    let file = dir.join("mine.toml");
    std::fs::write(&file, "base = \"dense\"\nname = \"mine\"\nframes = 4\n").expect("write");
    let s = open_source(&format!("sim:{}", file.display()), &opts).expect("file scenario");
    assert_eq!(s.len_hint(), Some(1));
    assert!((s.frame_rate_hz() - 4.0 / 59.0).abs() < 1e-9);
    let e = open_source("sim:nope", &opts)
        .err()
        .expect("unknown scenario");
    assert!(e.to_string().contains("nope"), "{e}");
    let e = open_source("/no/such/dir", &opts)
        .err()
        .expect("unknown spec");
    assert!(e.to_string().contains("/no/such/dir"), "{e}");
    // An empty directory is not a recording: the reader names the missing file.
    let e = open_source(dir.to_str().expect("utf-8"), &opts)
        .err()
        .expect("not a recording");
    assert!(e.to_string().contains("camera.json"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}
