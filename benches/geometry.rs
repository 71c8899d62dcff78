//! Geometry benchmarks: the five-point solver, one six-point hypothesis (five-point + the sixth
//! choosing), and full LO-RANSAC on forward-moving synthetic street scenes (N = 500 / 2000
//! correspondences, 0 / 30 / 60 % outliers, 0.5 px noise). Run with `cargo bench --bench geometry`.

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion};
use dashpose::geometry::five_point::essential_five_point;
use dashpose::geometry::ransac::Estimator;
use dashpose::geometry::relative::RelativePoseEstimator;
use dashpose::geometry::synthetic::{street_scene, SceneOptions};
use dashpose::geometry::{estimate_relative_pose, Correspondences, MinimalSample, RansacOptions};

fn inlier_samples(sample_size: usize) -> (Correspondences, Vec<Vec<usize>>) {
    let p = street_scene(
        1,
        &SceneOptions {
            num_points: 500,
            ..Default::default()
        },
    );
    let data = Correspondences::new(&p.points_a, &p.points_b, &p.k, &p.k).expect("valid scene");
    // Fixed, spread-out samples so every iteration solves a different, realistic problem.
    let samples = (0..64)
        .map(|s| {
            (0..sample_size)
                .map(|k| (s * 7 + k * 83) % data.len())
                .collect()
        })
        .collect();
    (data, samples)
}

fn minimal_solvers(c: &mut Criterion) {
    let (data, samples) = inlier_samples(6);
    let (ba, bb) = data.bearings();
    let mut i = 0;
    c.bench_function("five_point_solve", |b| {
        b.iter(|| {
            let s = &samples[i % samples.len()];
            i += 1;
            let a: [_; 5] = std::array::from_fn(|k| ba[s[k]]);
            let bv: [_; 5] = std::array::from_fn(|k| bb[s[k]]);
            black_box(essential_five_point(black_box(&a), black_box(&bv)))
        })
    });
    let mut estimator = RelativePoseEstimator::new(&data, MinimalSample::SixPoint, 1.0);
    let mut models = Vec::with_capacity(16);
    let mut j = 0;
    c.bench_function("six_point_hypothesis", |b| {
        b.iter(|| {
            models.clear();
            estimator.fit(black_box(&samples[j % samples.len()]), &mut models);
            j += 1;
            black_box(models.len())
        })
    });
}

fn full_ransac(c: &mut Criterion) {
    let mut group = c.benchmark_group("ransac");
    group.sample_size(20);
    for n in [500usize, 2000] {
        for outliers in [0.0, 0.3, 0.6] {
            let p = street_scene(
                7,
                &SceneOptions {
                    num_points: n,
                    outlier_ratio: outliers,
                    ..Default::default()
                },
            );
            let options = RansacOptions::default();
            let id = BenchmarkId::from_parameter(format!("n{n}_out{}", (outliers * 100.0) as u32));
            group.bench_function(id, |b| {
                b.iter(|| {
                    estimate_relative_pose(
                        &p.points_a,
                        &p.points_b,
                        &p.k,
                        &p.k,
                        black_box(&options),
                    )
                    .expect("a pose")
                })
            });
        }
    }
    group.finish();
}

criterion_group!(benches, minimal_solvers, full_ransac);
criterion_main!(benches);
