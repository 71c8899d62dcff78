//! The learned matcher through the built binary: on a drive it never saw (the generator's
//! built-in curving path with extra moving vehicles, not one of the shared trajectories it was
//! trained on) the epipolar encoding must make its matches more precise than the same network
//! without a prior, and the pipeline must still find poses; a missing model is one clear error
//! naming the file, and epi-ransac without the learned matcher is refused.

use std::process::Command;

use crate::cli::dashpose;
use crate::eval::json;

fn unseen_drive(dir: &std::path::Path) -> String {
    let seq = dir.join("seq");
    let seq = seq.to_str().unwrap().to_string();
    let o = dashpose(&[
        "synth", "--out", &seq, "--frames", "24", "--size", "640x194", "--seed", "19", "--movers",
        "6",
    ]);
    assert!(
        o.status.success(),
        "synth: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    seq
}

fn model_available() -> bool {
    match dashpose::pipeline::onnx::runtime_available() {
        Ok(()) => true,
        Err(e) => {
            eprintln!("SKIPPED: {e}");
            false
        }
    }
}

#[test]
fn epipolar_encoding_makes_matches_more_precise_on_an_unseen_drive() {
    if !model_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let seq = unseen_drive(dir.path());
    let eval = |mode: &str| {
        json(&dashpose(&[
            "eval",
            "--sequence",
            &seq,
            "--mode",
            mode,
            "--limit",
            "60",
            "--json",
        ]))
    };
    let (plain, epi) = (eval("ransac"), eval("epi-ransac"));
    let precision = |r: &serde_json::Value| r["match_precision"].as_f64().expect("precision");
    let (p_plain, p_epi) = (precision(&plain), precision(&epi));
    // MEASURED_BOUNDS
    assert!(
        p_epi > p_plain + 0.01,
        "match precision with the epipolar encoding {p_epi:.3} vs without {p_plain:.3}"
    );
    for r in [&plain, &epi] {
        assert!(
            r["matches_per_pair"].as_f64().unwrap() > 30.0,
            "{}",
            r["matches_per_pair"]
        );
        assert!(
            r["moving_match_share"].as_f64().is_some(),
            "synth writes masks"
        );
        let auc10 = r["auc10"].as_f64().unwrap();
        assert!(auc10 > 0.5, "{} AUC@10 {auc10}", r["mode"]);
    }
}

#[test]
fn a_missing_matcher_model_is_an_error_naming_the_file() {
    if !model_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let seq = unseen_drive(dir.path());
    let o = Command::new(env!("CARGO_BIN_EXE_dashpose"))
        .args(["eval", "--sequence", &seq, "--limit", "1", "--json"])
        .env("DASHPOSE_MATCHER_MODEL", "/nonexistent/matcher.onnx")
        .output()
        .expect("the dashpose binary runs");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_ne!(o.status.code(), Some(0), "{err}");
    assert!(err.contains("/nonexistent/matcher.onnx"), "{err}");
}

#[test]
fn epi_ransac_needs_the_learned_matcher() {
    let dir = tempfile::tempdir().unwrap();
    let seq = unseen_drive(dir.path());
    let o = dashpose(&[
        "eval",
        "--sequence",
        &seq,
        "--mode",
        "epi-ransac",
        "--matcher",
        "mnn",
    ]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--matcher learned"), "{err}");
}
