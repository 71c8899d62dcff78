//! The learned extractor through the built binary: a missing runtime library or model file is
//! one clear error naming the file (each case in its own process, since the runtime is loaded
//! once per process).

use std::process::Command;

use crate::cli::shared_data;

fn eval_learned_with_env(key: &str, value: &str) -> Option<(Option<i32>, String)> {
    let seq = shared_data()?.join("kitti_odom_06_f000-050");
    let o = Command::new(env!("CARGO_BIN_EXE_dashpose"))
        .args(["eval", "--sequence"])
        .arg(&seq)
        .args(["--features", "learned", "--limit", "1", "--json"])
        .env(key, value)
        .output()
        .expect("the dashpose binary runs");
    Some((
        o.status.code(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    ))
}

#[test]
fn missing_runtime_library_is_an_error_naming_the_file() {
    let Some((code, err)) =
        eval_learned_with_env("DASHPOSE_ORT_LIB", "/nonexistent/libonnxruntime.so")
    else {
        return;
    };
    assert_ne!(code, Some(0), "{err}");
    assert!(
        err.contains("/nonexistent/libonnxruntime.so") && err.contains("provision"),
        "{err}"
    );
}

#[test]
fn missing_model_file_is_an_error_naming_the_file() {
    if let Err(e) = dashpose::pipeline::onnx::runtime_available() {
        eprintln!("SKIPPED: {e}");
        return;
    }
    let Some((code, err)) =
        eval_learned_with_env("DASHPOSE_EXTRACTOR_MODEL", "/nonexistent/extractor.onnx")
    else {
        return;
    };
    assert_ne!(code, Some(0), "{err}");
    assert!(err.contains("/nonexistent/extractor.onnx"), "{err}");
}
