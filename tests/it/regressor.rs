//! The motion-prior regressor end to end through the binary: `dashpose eval --mode regressor` on
//! a sequence the regressor never saw (the generator's built-in curving drive, not one of the
//! shared trajectories it was trained on) must recover part of each pair's rotation (more than an
//! input-blind output can) and its direction of travel; on the shared KITTI 06 frames (when
//! present) it must beat a floor.

use crate::cli::{dashpose, shared_data};
use crate::eval::json;

fn eval_json(args: &[&str]) -> serde_json::Value {
    json(&dashpose(args))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[test]
fn regressor_mode_recovers_rotation_and_heading_on_an_unseen_drive() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    let seq = seq.to_str().unwrap();
    let o = dashpose(&[
        "synth", "--out", seq, "--frames", "40", "--size", "640x194", "--seed", "7",
    ]);
    assert!(
        o.status.success(),
        "synth: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let report = eval_json(&["eval", "--sequence", seq, "--mode", "regressor", "--json"]);
    let pairs = report["per_pair"].as_array().expect("per_pair");
    assert!(pairs.len() > 100, "{} pairs", pairs.len());
    assert_eq!(
        report["failures"], 0,
        "every pair gets a prior: {}",
        report["per_pair"][0]
    );
    for stage in ["prior_map", "regressor"] {
        assert!(
            report["ms_per_pair"][stage].as_f64().unwrap() > 0.0,
            "stage {stage}"
        );
    }
    // GT rotation angles from the pairs file (column 16): what R = I would score.
    let pairs_file = std::fs::read_to_string(dir.path().join("seq/pairs_gap5-13.txt")).unwrap();
    let gt_rot: Vec<f64> = pairs_file
        .lines()
        .map(|l| l.split_whitespace().nth(15).unwrap().parse().unwrap())
        .collect();
    let rot: Vec<f64> = pairs
        .iter()
        .map(|p| p["rot_err_deg"].as_f64().unwrap())
        .collect();
    let trans: Vec<f64> = pairs
        .iter()
        .map(|p| p["trans_err_deg"].as_f64().unwrap())
        .collect();
    let (rot_med, gt_med, trans_med) = (median(rot), median(gt_rot), median(trans));
    // A regressor that ignores its input (a constant pose) keeps the whole rotation as error.
    // Measured with the committed model (seed 7): median rotation error 0.98° against a median
    // GT rotation of 1.67° — this drive curves gently and the prior's rotation floor is about 1°
    // (models/regressor.md), so the bound asks for a fifth of the rotation recovered, which any
    // input-blind output fails; the heading must be within 10°.
    assert!(
        rot_med < 0.8 * gt_med,
        "median rotation error {rot_med:.2}° vs median GT rotation {gt_med:.2}°"
    );
    assert!(
        trans_med < 10.0,
        "median translation direction error {trans_med:.2}° (rotation {rot_med:.2}°)"
    );
}

#[test]
fn regressor_mode_on_shared_kitti_pairs_beats_a_floor() {
    let Some(data) = shared_data() else { return };
    let seq = data.join("kitti_odom_06_f000-050");
    let report = eval_json(&[
        "eval",
        "--sequence",
        seq.to_str().unwrap(),
        "--mode",
        "regressor",
        "--limit",
        "40",
        "--json",
    ]);
    let auc20 = report["auc20"].as_f64().unwrap();
    // Floor, not the reported number: it catches a broken prior (wrong resize, intrinsics or
    // sign convention scores near 0) without being tuned to these frames.
    assert!(auc20 > 0.5, "AUC@20 {auc20}: {}", report["median_err_deg"]);
}
