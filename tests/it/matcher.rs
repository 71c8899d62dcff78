//! The learned matcher through the built binary: on a drive it never saw (the generator's
//! built-in curving path with extra moving vehicles, not one of the shared trajectories it was
//! trained on) the epipolar encoding must make its matches more precise and its poses better than
//! the same network without a prior, and the full pipeline (plus the scorer) must find most poses;
//! a missing model is one clear error naming the file, and epi-ransac without the learned matcher
//! is refused.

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
    let (plain, epi, full) = (eval("ransac"), eval("epi-ransac"), eval("full"));
    let get = |r: &serde_json::Value, key: &str| r[key].as_f64().expect(key);
    // Measured with the committed models on this drive (seed 19, 60 pairs): match precision
    // 0.600 without prior, 0.673 with the encoding; AUC@10 0.277 (ransac), 0.504 (epi-ransac),
    // 0.813 (full; mutual-NN: 0.413). The bounds keep about half of each measured gap, which a
    // matcher that ignored its epipolar input (or a scorer that ignored the prior) cannot meet.
    let (p_plain, p_epi) = (get(&plain, "match_precision"), get(&epi, "match_precision"));
    assert!(
        p_epi > p_plain + 0.03,
        "match precision with the epipolar encoding {p_epi:.3} vs without {p_plain:.3}"
    );
    let (a_plain, a_epi, a_full) = (
        get(&plain, "auc10"),
        get(&epi, "auc10"),
        get(&full, "auc10"),
    );
    assert!(
        a_epi > a_plain + 0.1,
        "AUC@10 epi-ransac {a_epi:.3} vs ransac {a_plain:.3}"
    );
    assert!(a_full > 0.6, "AUC@10 of the full pipeline {a_full:.3}");
    for r in [&plain, &epi] {
        assert!(
            get(r, "matches_per_pair") > 30.0,
            "{}",
            r["matches_per_pair"]
        );
        assert!(
            r["moving_match_share"].as_f64().is_some(),
            "synth writes masks"
        );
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
