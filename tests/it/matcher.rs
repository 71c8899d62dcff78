//! The learned matcher through the built binary: on a drive it never saw (the generator's
//! built-in curving path with extra moving vehicles, not one of the shared trajectories it was
//! trained on) the epipolar encoding must make its matches more precise and its poses better than
//! the same network without a prior, and the full pipeline (plus the scorer) must find most poses;
//! a missing model is one clear error naming the file, and epi-ransac without the learned matcher
//! is refused; pruning to the attended keypoints maps every match back into the full frames.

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

/// Frames of 700 keypoints, more than the network attends over: 300 of A's keypoints (every
/// other index from 100 on) have an exact partner in B (same descriptor, shifted 4 px), the
/// others random descriptors. Pruning must keep the partnered ones (their best dot product is 1)
/// and every match must come back indexed into the full frames.
#[test]
fn pruned_matching_maps_matches_back_to_the_full_frames() {
    use dashpose::geometry::Intrinsics;
    use dashpose::pipeline::features::{Features, Keypoint};
    use dashpose::pipeline::matcher::{LearnedMatcher, ATTENDED_KEYPOINTS, DESCRIPTOR_DIM};
    use rand::{Rng, SeedableRng};

    if !model_available() {
        return;
    }
    let (n, partnered) = (700usize, 300usize);
    assert!(n > ATTENDED_KEYPOINTS && partnered < ATTENDED_KEYPOINTS);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let unit = |rng: &mut rand_chacha::ChaCha8Rng| {
        let v: Vec<f32> = (0..DESCRIPTOR_DIM)
            .map(|_| rng.gen_range(-1.0..1.0))
            .collect();
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.into_iter().map(|x| x / norm).collect::<Vec<f32>>()
    };
    let keypoint = |x: f32, y: f32| Keypoint {
        x,
        y,
        score: 1.0,
        scale: 2.0,
        angle: 0.0,
    };
    let frame = |keypoints: Vec<Keypoint>, descriptors: Vec<f32>| Features {
        width: 1241,
        height: 376,
        keypoints,
        descriptor_dim: DESCRIPTOR_DIM,
        descriptors,
        prior_map: None,
        patches: None,
    };
    // A's keypoint 100 + 2k is B's keypoint n - 1 - k: partners sit at the far end of B.
    let partner_of = |i: usize| {
        (i >= 100 && (i - 100) % 2 == 0 && (i - 100) / 2 < partnered).then(|| n - 1 - (i - 100) / 2)
    };
    let (mut kp_a, mut desc_a) = (Vec::new(), Vec::new());
    let mut kp_b = vec![keypoint(0.0, 0.0); n];
    let mut desc_b = vec![Vec::new(); n];
    for i in 0..n {
        let (x, y) = (rng.gen_range(10.0..1230.0), rng.gen_range(10.0..366.0));
        let d = unit(&mut rng);
        kp_a.push(keypoint(x, y));
        if let Some(j) = partner_of(i) {
            kp_b[j] = keypoint(x + 4.0, y);
            desc_b[j] = d.clone();
        }
        desc_a.extend(d);
    }
    for j in 0..n {
        if desc_b[j].is_empty() {
            kp_b[j] = keypoint(rng.gen_range(10.0..1230.0), rng.gen_range(10.0..366.0));
            desc_b[j] = unit(&mut rng);
        }
    }
    let a = frame(kp_a, desc_a);
    let b = frame(kp_b, desc_b.concat());
    let k = Intrinsics::new(718.856, 718.856, 607.1928, 185.2157);
    let matches = LearnedMatcher::new()
        .expect("matcher")
        .match_pair(&a, &b, &k, &k, None)
        .expect("match");
    let correct = matches
        .iter()
        .filter(|m| partner_of(m.a as usize) == Some(m.b as usize))
        .count();
    assert!(
        correct >= 200,
        "{correct} of {} matches correct",
        matches.len()
    );
    assert!(
        correct * 100 >= matches.len() * 95,
        "{correct} of {} matches correct",
        matches.len()
    );
    let beyond = |index: fn(&dashpose::pipeline::Match) -> u32| {
        matches
            .iter()
            .any(|m| index(m) as usize >= ATTENDED_KEYPOINTS)
    };
    assert!(
        beyond(|m| m.a) && beyond(|m| m.b),
        "no match beyond the first {ATTENDED_KEYPOINTS} keypoints of a frame: indices were not mapped back"
    );
}
