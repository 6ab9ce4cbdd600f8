//! A shared library that is not ONNX Runtime, or none at all, is refused with its path named
//! (its own test binary: the backend is chosen once per process).

use std::path::{Path, PathBuf};

use loggrip_edge::segment::onnx::{Backend, DecodeConfig, OnnxError, OnnxSegmenter};

#[test]
fn a_missing_or_foreign_library_is_a_named_error() {
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/tiny/tiny-yoloseg.onnx");
    let backend = Backend::OnnxRuntime {
        library: Some(PathBuf::from("/nonexistent/libonnxruntime.so")),
    };
    let e = OnnxSegmenter::load(&model, &backend, DecodeConfig::default(), 1)
        .err()
        .unwrap();
    assert!(matches!(e, OnnxError::Library { .. }), "{e}");
    let text = e.to_string();
    assert!(text.contains("/nonexistent/libonnxruntime.so"), "{text}");
    assert!(text.contains("ORT_DYLIB_PATH"), "{text}");
}

#[test]
fn a_library_that_is_not_onnx_runtime_is_refused() {
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/tiny/tiny-yoloseg.onnx");
    // The C library loads, but exports no OrtGetApiBase.
    let backend = Backend::OnnxRuntime {
        library: Some(PathBuf::from("libc.so.6")),
    };
    let e = OnnxSegmenter::load(&model, &backend, DecodeConfig::default(), 1)
        .err()
        .unwrap();
    let text = e.to_string();
    assert!(
        text.contains("libc.so.6") && text.contains("not ONNX Runtime"),
        "{text}"
    );
}
