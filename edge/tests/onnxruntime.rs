//! The ONNX Runtime backend (`ort` with ONNX Runtime's shared library opened at run time): the
//! tiny fixed model of `models/tiny/` gives the golden instances, as with tract. Its own test
//! binary, because the backend is chosen once per process.
//!
//! The library: `ORT_DYLIB_PATH`, else the one in the `onnxruntime` Python wheel if Python finds
//! it (`.ci/run` installs the wheel). Without either the test prints `SKIPPED` and passes.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use loggrip_edge::segment::onnx::{Backend, DecodeConfig, OnnxError, OnnxSegmenter};

fn tiny(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../models/tiny")
        .join(name)
}

/// ONNX Runtime's library: `ORT_DYLIB_PATH`, else the `onnxruntime` wheel's.
fn library() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        return Some(PathBuf::from(p));
    }
    let out = std::process::Command::new("python3")
        .args([
            "-c",
            "import onnxruntime, os; print(os.path.join(os.path.dirname(onnxruntime.__file__), 'capi'))",
        ])
        .output()
        .ok()?;
    let dir = PathBuf::from(String::from_utf8_lossy(&out.stdout).trim());
    std::fs::read_dir(dir)
        .ok()?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .find(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("libonnxruntime.so"))
        })
}

#[test]
fn onnx_runtime_runs_the_tiny_model_to_the_golden_instances() {
    let Some(lib) = library() else {
        println!(
            "SKIPPED: no ONNX Runtime library (set ORT_DYLIB_PATH or pip install onnxruntime)"
        );
        return;
    };
    let backend = Backend::OnnxRuntime { library: Some(lib) };
    let mut seg = OnnxSegmenter::load(
        &tiny("tiny-yoloseg.onnx"),
        &backend,
        DecodeConfig::default(),
        1,
    )
    .unwrap();
    assert_eq!(seg.backend(), "onnxruntime");
    let img = image::open(tiny("frame.png")).unwrap().to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    let found = seg.infer(img.as_raw(), w, h).unwrap();
    let golden: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tiny("golden.json")).unwrap()).unwrap();
    // The default decoder suppresses by mask overlap.
    let want = golden["instances_mask_suppression"].as_array().unwrap();
    assert_eq!(found.len(), want.len());
    for (f, w) in found.iter().zip(want) {
        assert!((f.score - w["score"].as_f64().unwrap() as f32).abs() < 1e-4);
        let pixels: BTreeSet<u32> = w["pixels"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p.as_u64().unwrap() as u32)
            .collect();
        let mine: BTreeSet<u32> = f.pixels.iter().copied().collect();
        let iou = mine.intersection(&pixels).count() as f64 / mine.union(&pixels).count() as f64;
        assert!(iou >= 0.99, "mask IoU {iou}");
    }
    // The wrong-layout model is refused under this backend too.
    let e = OnnxSegmenter::load(
        &tiny("wrong-layout.onnx"),
        &backend,
        DecodeConfig::default(),
        1,
    )
    .err()
    .unwrap();
    assert!(matches!(e, OnnxError::Layout { .. }), "{e}");
}
