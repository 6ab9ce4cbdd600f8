//! The grip methods and segmenters `eval` can run, by name. A new method (e.g. a `fused`
//! estimator) is one more entry in [`METHODS`] and one arm in [`build_method`]; `--method all`
//! then runs it beside the others on the same frames and segmentation.

use super::pipeline::EvalError;
use crate::frame::Segmenter;
use crate::grip::paper::{PaperConfig, PaperEstimator};
use crate::grip::{GripEstimator, SelectionConfig};
use crate::segment::{DetectorErrorModel, OracleSegmenter};

/// Every grip method, in report order.
pub const METHODS: &[&str] = &["paper"];

/// Every segmenter: `oracle` = truth mask + the default detector error model; `perfect` = the
/// truth mask untouched (an upper bound, not comparable with the paper).
pub const SEGMENTERS: &[&str] = &["oracle", "perfect"];

/// A fresh estimator for method `name`, proposing by `selection`.
pub fn build_method(
    name: &str,
    selection: SelectionConfig,
) -> Result<Box<dyn GripEstimator + Send>, EvalError> {
    match name {
        "paper" => Ok(Box::new(PaperEstimator::new(PaperConfig {
            selection,
            ..PaperConfig::default()
        }))),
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
pub fn build_segmenter(name: &str, seed: u64) -> Result<Box<dyn Segmenter + Send>, EvalError> {
    let model = match name {
        "oracle" => DetectorErrorModel::default(),
        "perfect" => DetectorErrorModel::perfect(),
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
        assert_eq!(parse_methods("paper, all").expect("dup"), vec!["paper"]);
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
        assert!(build_segmenter("oracle", 1).is_ok());
        assert!((selection(0.4).expect("0.4").min_score - 0.4).abs() < f32::EPSILON);
        for bad in [-0.1, 1.5, f32::NAN] {
            assert!(matches!(selection(bad), Err(EvalError::BadMinScore { .. })));
        }
        assert!(build_segmenter("onnx", 1).is_err());
    }
}
