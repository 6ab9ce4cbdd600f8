//! The shipped model (`models/logseg-v1.onnx`, tract backend) finds the logs of fixed simulator
//! frames: each log of at least 1500 pixels gets the best IoU of any predicted mask with it. At
//! commit time the model matched 65 % of these 34 logs at IoU 0.5, mean best IoU 0.57 (the first
//! model, at 320x192: 47 % and 0.42; models/train/README.md). The bounds sit under that, far
//! above what a broken decoder, letterbox or model file gives (close to 0).

use std::path::Path;

use loggrip_edge::segment::onnx::{Backend, DecodeConfig, OnnxSegmenter};
use loggrip_edge::sim::{Scenario, SimSource, SourceOptions};

#[test]
fn the_shipped_model_finds_the_logs_of_simulator_frames() {
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/logseg-v1.onnx");
    let mut seg = OnnxSegmenter::load(&model, &Backend::Tract, DecodeConfig::default(), 2)
        .expect("models/logseg-v1.onnx loads");
    let mut ious = Vec::new();
    for (scenario, frames) in [("sparse", [300u64, 700, 1100]), ("dense", [100, 250, 400])] {
        let mut sim = SimSource::new(
            Scenario::built_in(scenario).expect("built in"),
            &SourceOptions {
                threads: Some(2),
                ..SourceOptions::default()
            },
        );
        for index in frames {
            let frame = sim.render_frame(index).expect("in range").frame;
            let (w, h) = (
                frame.intrinsics.width as usize,
                frame.intrinsics.height as usize,
            );
            let truth = frame
                .truth
                .as_ref()
                .and_then(|t| t.instance_mask.clone())
                .expect("the simulator gives masks");
            let found = seg.infer(&frame.rgb, w, h).expect("inference");
            let mut ids: Vec<u16> = truth.iter().copied().filter(|&k| k > 0).collect();
            ids.sort_unstable();
            ids.dedup();
            for id in ids {
                let area = truth.iter().filter(|&&k| k == id).count();
                if area < 1500 {
                    continue;
                }
                let best = found
                    .iter()
                    .map(|inst| {
                        let inter = inst
                            .pixels
                            .iter()
                            .filter(|&&p| truth[p as usize] == id)
                            .count();
                        inter as f64 / (area + inst.pixels.len() - inter) as f64
                    })
                    .fold(0.0, f64::max);
                ious.push((scenario, index, id, best));
            }
        }
    }
    assert!(ious.len() >= 10, "the frames show logs: {ious:?}");
    let matched = ious.iter().filter(|x| x.3 >= 0.5).count() as f64 / ious.len() as f64;
    let mean = ious.iter().map(|x| x.3).sum::<f64>() / ious.len() as f64;
    println!(
        "{} logs, {:.0} % matched at IoU 0.5, mean best IoU {mean:.2}",
        ious.len(),
        100.0 * matched
    );
    assert!(matched >= MATCHED_AT_HALF, "{matched:.2} matched: {ious:?}");
    assert!(mean >= MEAN_IOU, "mean IoU {mean:.2}: {ious:?}");
}

/// Share of the logs matched at IoU >= 0.5, and their mean best IoU: the lower bounds.
const MATCHED_AT_HALF: f64 = 0.55;
const MEAN_IOU: f64 = 0.45;
