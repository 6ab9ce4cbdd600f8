//! Segmentation: frames in, log instances (mask, box, score) out, behind the
//! [`crate::frame::Segmenter`] trait so every later stage is the same for every segmenter.
//!
//! - [`oracle`]: the true instance mask (simulator, or a recording with `mask.txt`) corrupted by
//!   a detector error model ([`oracle::DetectorErrorModel`]): missed and merged logs, boundary
//!   noise, low-score false positives on road and ground. It lets the pipeline be evaluated
//!   with or without a trained model, on the same corrupted depth and poses.
//! - [`onnx`]: a trained model in the YOLO-seg ONNX layout, run through `ort` (tract or ONNX
//!   Runtime).

pub mod onnx;
pub mod oracle;

pub use oracle::{DetectorErrorModel, OracleSegmenter};
