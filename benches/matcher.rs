//! The learned matcher per pair at the size: SIFT keypoints of a KITTI 06 pair at
//! 1241x376 (1024 per frame, the matcher's budget) through the attention network, Sinkhorn and
//! extraction, without and with the epipolar encoding, pruned to the default
//! `ATTENDED_KEYPOINTS` per frame and unpruned (all 1024 attended); mutual-NN on the same
//! keypoints beside it.
//! Real frames when the shared data is present (`DASHPOSE_DATA` or `../shared/data`), else
//! seeded blurred noise of the same size. `cargo bench --bench matcher` (needs the ONNX Runtime
//! library, `scripts/provision.sh`).
mod common;

use criterion::{criterion_group, criterion_main, Criterion};
use dashpose::geometry::{Intrinsics, RelativePose};
use dashpose::pipeline::matcher::{LearnedMatcher, ATTENDED_KEYPOINTS, MATCHER_KEYPOINTS};
use dashpose::pipeline::matching::match_mutual_nearest;
use dashpose::pipeline::sift::{SiftExtractor, SiftOptions};
use dashpose::pipeline::{FeatureExtractor, MatchOptions};
use nalgebra::{Rotation3, Vector3};

use common::kitti_frame;

fn matcher(c: &mut Criterion) {
    let mut matcher = match LearnedMatcher::new() {
        Ok(m) => m,
        Err(e) => {
            eprintln!("skipping the matcher bench: {e}");
            return;
        }
    };
    let mut sift = SiftExtractor::new(SiftOptions {
        max_keypoints: MATCHER_KEYPOINTS,
        ..Default::default()
    })
    .expect("sift");
    let a = sift.extract(&kitti_frame("000000.png", 0)).expect("sift a");
    let b = sift.extract(&kitti_frame("000008.png", 1)).expect("sift b");
    eprintln!("{} x {} keypoints", a.len(), b.len());
    let k = Intrinsics::new(718.856, 718.856, 607.1928, 185.2157);
    // Forward motion, the shape of a KITTI prior.
    let prior = RelativePose::new(Rotation3::identity(), Vector3::new(0.0, 0.0, -1.0));
    let mut unpruned = LearnedMatcher::new()
        .expect("matcher")
        .with_attended(usize::MAX);
    for (attends, m) in [
        (ATTENDED_KEYPOINTS.to_string(), &mut matcher),
        ("all".to_string(), &mut unpruned),
    ] {
        c.bench_function(
            &format!("learned matcher, no prior, 1024 x 1024, attends {attends}"),
            |bench| bench.iter(|| m.match_pair(&a, &b, &k, &k, None).expect("match")),
        );
        c.bench_function(
            &format!("learned matcher, epipolar encoding, 1024 x 1024, attends {attends}"),
            |bench| bench.iter(|| m.match_pair(&a, &b, &k, &k, Some(&prior)).expect("match")),
        );
    }
    c.bench_function("mutual-NN + ratio, 1024 x 1024", |bench| {
        bench.iter(|| match_mutual_nearest(&a, &b, &MatchOptions::default()))
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = matcher
}
criterion_main!(benches);
