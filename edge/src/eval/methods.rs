//! The grip methods and segmenters `eval` can run, by name. A method is one entry in
//! [`METHODS`] and one arm in [`build_method`]; `--method all` runs every one side by side on
//! the same frames and segmentation.

use std::path::PathBuf;

use super::pipeline::EvalError;
use crate::frame::Segmenter;
use crate::grip::fused::{FusedConfig, FusedEstimator};
use crate::grip::paper::{PaperConfig, PaperEstimator};
use crate::grip::{GripEstimator, SelectionConfig};
use crate::segment::onnx::{Backend, DecodeConfig, OnnxSegmenter, Suppression};
use crate::segment::{DetectorErrorModel, OracleSegmenter};

/// Every grip method, in report order.
pub const METHODS: &[&str] = &["paper", "fused"];

/// Every segmenter: `oracle` = truth mask + the default detector error model; `perfect` = the
/// truth mask untouched (an upper bound, not comparable with the paper); `onnx` = a trained
/// model ([`SegmenterArgs::model`]).
pub const SEGMENTERS: &[&str] = &["oracle", "perfect", "onnx"];

/// How frames are segmented (`run` and `eval`).
#[derive(Clone, Debug, clap::Args)]
pub struct SegmenterArgs {
    /// Segmenter: `oracle` (the source's truth masks through the detector error model),
    /// `perfect` (truth masks as they are: an upper bound) or `onnx` (a trained model in the
    /// YOLO-seg layout, --model; models/README.md). `oracle` and `perfect` need a source with
    /// truth masks (the simulator, or a recording with mask.txt).
    #[arg(long, default_value = "oracle", value_name = "NAME")]
    pub segmenter: String,

    /// The ONNX model of `--segmenter onnx`.
    #[arg(long, default_value = "models/logseg-v1.onnx", value_name = "FILE")]
    pub model: PathBuf,

    /// Runtime of the ONNX model: `tract` (built in, pure Rust) or `onnxruntime` (ONNX
    /// Runtime's shared library: --ort-library, else `ORT_DYLIB_PATH`, else `libonnxruntime.so`).
    #[arg(long, default_value = "tract", value_name = "NAME")]
    pub onnx_backend: String,

    /// ONNX Runtime's library for `--onnx-backend onnxruntime` (e.g. the onnxruntime wheel's
    /// onnxruntime/capi/libonnxruntime.so.*).
    #[arg(long, value_name = "FILE")]
    pub ort_library: Option<PathBuf>,

    /// Lowest score a detection of the ONNX model keeps (0.4: the paper's finding).
    #[arg(long, default_value_t = 0.4, value_name = "SCORE")]
    pub detect_score: f32,

    /// Inference threads of the ONNX model (0 = the backend's default).
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub onnx_threads: usize,

    /// What the ONNX decoder's non-maximum suppression compares: `mask` (the candidates' masks,
    /// so parallel logs of a pile stay apart) or `box` (the usual YOLO decoding).
    #[arg(long, default_value = "mask", value_name = "KIND", value_parser = ["mask", "box"])]
    pub suppression: String,
}

impl Default for SegmenterArgs {
    fn default() -> Self {
        Self {
            segmenter: "oracle".into(),
            model: PathBuf::from("models/logseg-v1.onnx"),
            onnx_backend: "tract".into(),
            ort_library: None,
            detect_score: 0.4,
            onnx_threads: 0,
            suppression: "mask".into(),
        }
    }
}

/// A fresh estimator for method `name`, proposing by `selection` (the fused method with bundle
/// grips, its masks grown as far as the shipped model's fall short).
pub fn build_method(
    name: &str,
    selection: SelectionConfig,
) -> Result<Box<dyn GripEstimator + Send>, EvalError> {
    build_method_with(
        name,
        selection,
        true,
        0,
        FusedConfig::default().mask_grow_px,
    )
}

/// [`build_method`], choosing whether the fused method proposes bundle grips, the threads its
/// per-log work runs on (0: the machine's cores; the estimates do not depend on it), and how
/// far it grows the masks (the segmenter's [`Segmenter::mask_shortfall_px`]).
pub fn build_method_with(
    name: &str,
    selection: SelectionConfig,
    bundles: bool,
    grip_threads: usize,
    mask_grow_px: u32,
) -> Result<Box<dyn GripEstimator + Send>, EvalError> {
    match name {
        "paper" => Ok(Box::new(PaperEstimator::new(PaperConfig {
            selection,
            ..PaperConfig::default()
        }))),
        "fused" => {
            let defaults = FusedConfig::default();
            Ok(Box::new(FusedEstimator::new(FusedConfig {
                selection,
                bundles: defaults.bundles.filter(|_| bundles),
                threads: grip_threads,
                mask_grow_px,
                ..defaults
            })))
        }
        _ => Err(EvalError::UnknownMethod {
            name: name.to_owned(),
            known: METHODS.join(", "),
        }),
    }
}

/// The paper's working range with a score threshold, which must lie in 0..=1.
pub fn selection(min_score: f32) -> Result<SelectionConfig, EvalError> {
    if (0.0..=1.0).contains(&min_score) {
        Ok(SelectionConfig {
            min_score,
            ..SelectionConfig::default()
        })
    } else {
        Err(EvalError::BadMinScore { min_score })
    }
}

/// The methods of a `--method` value: one name, a comma-separated list, or `all`; sorted like
/// [`METHODS`], no duplicates.
pub fn parse_methods(spec: &str) -> Result<Vec<&'static str>, EvalError> {
    let mut chosen = Vec::new();
    for name in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        if name == "all" {
            chosen.extend_from_slice(METHODS);
            continue;
        }
        let known =
            METHODS
                .iter()
                .find(|m| **m == name)
                .ok_or_else(|| EvalError::UnknownMethod {
                    name: name.to_owned(),
                    known: METHODS.join(", "),
                })?;
        chosen.push(*known);
    }
    chosen.sort_by_key(|m| METHODS.iter().position(|k| k == m));
    chosen.dedup();
    if chosen.is_empty() {
        return Err(EvalError::NoMethods);
    }
    Ok(chosen)
}

/// A segmenter by name; `seed` seeds the detector error model.
pub fn build_segmenter(
    args: &SegmenterArgs,
    seed: u64,
) -> Result<Box<dyn Segmenter + Send>, EvalError> {
    let name = args.segmenter.as_str();
    let model = match name {
        "oracle" => DetectorErrorModel::default(),
        "perfect" => DetectorErrorModel::perfect(),
        "onnx" => {
            if !(0.0..=1.0).contains(&args.detect_score) {
                return Err(EvalError::BadMinScore {
                    min_score: args.detect_score,
                });
            }
            let backend = match Backend::parse(&args.onnx_backend)? {
                Backend::OnnxRuntime { .. } => Backend::OnnxRuntime {
                    library: args.ort_library.clone(),
                },
                Backend::Tract => Backend::Tract,
            };
            let config = DecodeConfig {
                score_threshold: args.detect_score,
                suppression: if args.suppression == "box" {
                    Suppression::Box
                } else {
                    Suppression::Mask
                },
                ..DecodeConfig::default()
            };
            let segmenter = OnnxSegmenter::load(&args.model, &backend, config, args.onnx_threads)?;
            tracing::info!(
                "segmenter: {} on {} ({}x{} input)",
                args.model.display(),
                segmenter.backend(),
                segmenter.layout().input_w,
                segmenter.layout().input_h
            );
            return Ok(Box::new(segmenter));
        }
        _ => {
            return Err(EvalError::UnknownSegmenter {
                name: name.to_owned(),
                known: SEGMENTERS.join(", "),
            });
        }
    };
    Ok(Box::new(OracleSegmenter::new(DetectorErrorModel {
        seed,
        ..model
    })))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn method_specs() {
        assert_eq!(parse_methods("paper").expect("paper"), vec!["paper"]);
        assert_eq!(parse_methods("all").expect("all"), METHODS.to_vec());
        assert_eq!(
            parse_methods("fused, all, paper").expect("dup"),
            vec!["paper", "fused"]
        );
        assert!(matches!(
            parse_methods("magic"),
            Err(EvalError::UnknownMethod { .. })
        ));
        assert!(matches!(parse_methods(""), Err(EvalError::NoMethods)));
        for name in METHODS {
            assert_eq!(
                build_method(name, SelectionConfig::default())
                    .expect("builds")
                    .name(),
                *name
            );
        }
        let named = |name: &str| SegmenterArgs {
            segmenter: name.into(),
            ..SegmenterArgs::default()
        };
        assert!(build_segmenter(&named("oracle"), 1).is_ok());
        assert!((selection(0.4).expect("0.4").min_score - 0.4).abs() < f32::EPSILON);
        for bad in [-0.1, 1.5, f32::NAN] {
            assert!(matches!(selection(bad), Err(EvalError::BadMinScore { .. })));
        }
        assert!(matches!(
            build_segmenter(&named("magic"), 1),
            Err(EvalError::UnknownSegmenter { .. })
        ));
        let missing = SegmenterArgs {
            model: PathBuf::from("/nonexistent/model.onnx"),
            ..named("onnx")
        };
        let e = build_segmenter(&missing, 1).err().expect("no such model");
        assert!(e.to_string().contains("/nonexistent/model.onnx"), "{e}");
    }
}
