//! The prior-aware estimator per pair at the paper's 1000 hypotheses (goal: ≤ 20 ms on 2 cores):
//! six-point hypotheses + inlier count over all correspondences, the top-100 batch's features,
//! `models/scorer.onnx`, and the refinement of the pick; beside it the same estimator with the
//! inlier-count and MSAC picks (no network) and the network's share alone (features + session).
//! Forward-moving synthetic street scene, 0.5 px noise, 30 % outliers, 500 and 1000
//! correspondences, seeded random 128-D descriptors. `cargo bench --bench scorer` (needs the ONNX
//! Runtime library, `scripts/provision.sh`).

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use dashpose::geometry::synthetic::{street_scene, SceneOptions};
use dashpose::geometry::{Correspondences, RelativePose};
use dashpose::pipeline::scorer::{
    estimate_scored, hypothesis_batch, ransac_options, BatchPick, HypothesisScorer, ScoredInputs,
};
use dashpose::pipeline::{Features, Keypoint, Match};
use nalgebra::{Point2, Rotation3, Vector3};
use rand::{Rng, SeedableRng};

const DESCRIPTOR_DIM: usize = 128;

fn features(points: &[Point2<f64>], rng: &mut rand_chacha::ChaCha8Rng) -> Features {
    Features {
        width: 1241,
        height: 376,
        keypoints: points
            .iter()
            .map(|p| Keypoint {
                x: p.x as f32,
                y: p.y as f32,
                score: 1.0,
                scale: 1.0,
                angle: 0.0,
            })
            .collect(),
        descriptor_dim: DESCRIPTOR_DIM,
        descriptors: (0..points.len() * DESCRIPTOR_DIM)
            .map(|_| rng.gen::<f32>() * 0.2)
            .collect(),
        prior_map: None,
        patches: None,
    }
}

fn scorer(c: &mut Criterion) {
    let mut session = match HypothesisScorer::new() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("skipping the scorer bench: {e}");
            return;
        }
    };
    let mut group = c.benchmark_group("prior-aware estimator, 1000 hypotheses");
    group.sample_size(20);
    for n in [500usize, 1000] {
        let p = street_scene(
            7,
            &SceneOptions {
                num_points: n,
                outlier_ratio: 0.3,
                ..Default::default()
            },
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (a, b) = (
            features(&p.points_a, &mut rng),
            features(&p.points_b, &mut rng),
        );
        let matches: Vec<Match> = (0..n as u32)
            .map(|i| Match {
                a: i,
                b: i,
                distance: 0.5,
                confidence: 0.875,
            })
            .collect();
        // A prior 1° off in rotation, as the regressor's median error.
        let off = Rotation3::from_axis_angle(&Vector3::y_axis(), 1f64.to_radians());
        let prior = RelativePose::new(off * p.pose_b_a.rotation, p.pose_b_a.translation)
            .with_unit_translation();
        for pick in [BatchPick::Learned, BatchPick::Msac, BatchPick::InlierCount] {
            let inputs = ScoredInputs {
                a: &a,
                b: &b,
                matches: &matches,
                prior: &prior,
                pick,
                seed: 0,
            };
            let label = format!("{pick:?} pick");
            group.bench_with_input(BenchmarkId::new(label, n), &n, |bench, _| {
                bench.iter(|| {
                    estimate_scored(
                        Some(&mut session),
                        &p.points_a,
                        &p.points_b,
                        &p.k,
                        &p.k,
                        &inputs,
                    )
                    .expect("a pose")
                })
            });
        }
        // Hypothesis generation alone (the batch; no pick, no refinement).
        let data = Correspondences::new(&p.points_a, &p.points_b, &p.k, &p.k).expect("valid");
        let options = ransac_options(0);
        group.bench_with_input(BenchmarkId::new("hypotheses only", n), &n, |bench, _| {
            bench.iter(|| hypothesis_batch(&data, &options))
        });
    }
    group.finish();
}

criterion_group!(benches, scorer);
criterion_main!(benches);
