//! Per-frame time of the ONNX segmenter on simulator frames: letterbox, the model, decoding.
//!
//! Run: `cargo bench -p loggrip-edge --bench onnx_infer -- --backend tract|onnxruntime`
//! (release profile). Options after `--`: `--model FILE` (default models/logseg-v1.onnx),
//! `--ort-library FILE` (else `ORT_DYLIB_PATH`), `--frames N` (default 40, spread over the sparse
//! drive, one warm-up frame first), `--threads T` (intra-op threads; default 0 = the backend's),
//! `--scenario NAME`, `--suppression mask|box` (default mask, the edge's). One backend per
//! process: run it once per backend.

use std::path::PathBuf;
use std::time::Instant;

use loggrip_edge::segment::onnx::{Backend, DecodeConfig, OnnxSegmenter, Suppression};
use loggrip_edge::sim::{Scenario, SimSource, SourceOptions};

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// `--suppression mask|box` (default mask); exits on anything else.
fn suppression(arg: Option<&str>) -> Suppression {
    match arg.unwrap_or("mask") {
        "mask" => Suppression::Mask,
        "box" => Suppression::Box,
        other => {
            eprintln!("unknown suppression {other}: mask or box");
            std::process::exit(2);
        }
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let frames: usize = value("--frames")
        .and_then(|v| v.parse().ok())
        .unwrap_or(40usize)
        .max(1);
    let threads: usize = value("--threads").and_then(|v| v.parse().ok()).unwrap_or(0);
    let model = PathBuf::from(value("--model").unwrap_or_else(|| "models/logseg-v1.onnx".into()));
    let model = if model.is_relative() && !model.exists() {
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("..")
            .join(model)
    } else {
        model
    };
    let backend = match value("--backend").as_deref().unwrap_or("tract") {
        "tract" => Backend::Tract,
        "onnxruntime" | "ort" => Backend::OnnxRuntime {
            library: value("--ort-library").map(PathBuf::from),
        },
        other => {
            eprintln!("unknown backend {other}: tract or onnxruntime");
            std::process::exit(2);
        }
    };
    let scenario_name = value("--scenario").unwrap_or_else(|| "sparse".into());
    let Some(scenario) = Scenario::built_in(&scenario_name) else {
        eprintln!("unknown scenario {scenario_name}");
        std::process::exit(2);
    };
    let suppression = suppression(value("--suppression").as_deref());
    let config = DecodeConfig {
        suppression,
        ..DecodeConfig::default()
    };
    let mut seg = match OnnxSegmenter::load(&model, &backend, config, threads) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("onnx_infer: {e}");
            std::process::exit(1);
        }
    };
    let layout = seg.layout();
    let cores = std::thread::available_parallelism().map_or(1, std::num::NonZero::get);
    println!(
        "onnx_infer: {} on {} ({}x{} input), {frames} frames of sim:{scenario_name}, threads {}, {suppression:?} suppression, {cores} cores",
        model.display(),
        seg.backend(),
        layout.input_w,
        layout.input_h,
        if threads == 0 {
            "default".to_owned()
        } else {
            threads.to_string()
        },
    );
    let mut sim = SimSource::new(scenario, &SourceOptions::default());
    let total = sim.frame_count();
    let mut samples: Vec<[f64; 4]> = Vec::new();
    let mut instances = 0usize;
    for k in 0..=frames {
        let index = (k.saturating_sub(1) as u64 * total) / frames as u64;
        let frame = sim.render_frame(index).expect("a frame").frame;
        let w = frame.intrinsics.width as usize;
        let h = frame.intrinsics.height as usize;
        let t0 = Instant::now();
        let (found, times) = seg.infer_timed(&frame.rgb, w, h).expect("inference");
        let total_ms = t0.elapsed().as_secs_f64() * 1e3;
        if k > 0 {
            instances += found.len();
            samples.push([
                times.letterbox_ms,
                times.model_ms,
                times.decode_ms,
                total_ms,
            ]);
        }
    }
    for (i, what) in ["letterbox", "model", "decode", "total"].iter().enumerate() {
        let mut v: Vec<f64> = samples.iter().map(|s| s[i]).collect();
        v.sort_by(f64::total_cmp);
        println!(
            "  {what:>9}: median {:7.2} ms  p95 {:7.2} ms  min {:7.2} ms",
            percentile(&v, 0.5),
            percentile(&v, 0.95),
            v[0]
        );
    }
    println!(
        "  {:.1} instances per frame",
        instances as f64 / frames as f64
    );
}
