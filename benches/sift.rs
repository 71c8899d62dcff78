//! SIFT extraction at 1241x376 (the frame size): a KITTI 06 frame resized when the shared
//! data is present (`DASHPOSE_DATA` or `../shared/data`), otherwise seeded blurred noise of the
//! same size (a stand-in that keeps the bench runnable, not a comparable number).
//! `cargo bench --bench sift`; the OpenCV comparison is `bench/sift_compare.py`.
mod common;

use criterion::{criterion_group, criterion_main, Criterion};
use dashpose::pipeline::sift::{SiftExtractor, SiftOptions};
use dashpose::pipeline::FeatureExtractor;

fn extract(c: &mut Criterion) {
    let img = common::kitti_frame("000000.png", 0);
    let mut group = c.benchmark_group("sift_1241x376");
    group.sample_size(20);
    for (name, upsample) in [("default", true), ("no_upsample", false)] {
        let mut sift = SiftExtractor::new(SiftOptions {
            upsample,
            ..Default::default()
        })
        .expect("default options are valid");
        group.bench_function(name, |b| {
            b.iter(|| sift.extract(&img).expect("frame is large enough"))
        });
    }
    group.finish();
}

criterion_group!(benches, extract);
criterion_main!(benches);
