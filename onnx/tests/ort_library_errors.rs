//! A missing or unusable ONNX Runtime library is a clear error at start-up (no panic). Every test
//! here fails before a backend is installed, so they share the process safely.

use std::path::PathBuf;

use awm_onnx::{EngineConfig, EngineKind, OnnxError, Runtime};

fn init(path: PathBuf) -> OnnxError {
    Runtime::init(&EngineConfig {
        engine: EngineKind::OnnxRuntime,
        ort_library: Some(path),
        ..EngineConfig::default()
    })
    .unwrap_err()
}

#[test]
fn missing_library() {
    let e = init("/nonexistent/libonnxruntime.so".into());
    assert!(matches!(e, OnnxError::Library { .. }), "{e:?}");
    let s = e.to_string();
    assert!(
        s.contains("/nonexistent/libonnxruntime.so") && s.contains("no such file"),
        "{s}"
    );
}

#[test]
fn not_a_library() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("libonnxruntime.so");
    std::fs::write(&p, b"this is not an ELF file").unwrap();
    let s = init(p.clone()).to_string();
    assert!(
        s.contains(&p.display().to_string()) && s.contains("not a shared library"),
        "{s}"
    );
}

#[test]
fn a_library_that_is_not_onnx_runtime() {
    let Some(libm) = [
        "/lib/x86_64-linux-gnu/libm.so.6",
        "/usr/lib/x86_64-linux-gnu/libm.so.6",
        "/lib64/libm.so.6",
    ]
    .into_iter()
    .map(PathBuf::from)
    .find(|p| p.exists()) else {
        awm_tests::skip_or_fail(
            "no libm.so.6 found: loading a library that is not ONNX Runtime NOT tested",
        );
        return;
    };
    let s = init(libm).to_string();
    assert!(s.contains("OrtGetApiBase"), "{s}");
}
