//! The motion prior at the frame size (1241x376 -> regressor input 640x192, 1920 cells):
//! the dense map of one frame (resize + extractor), the correlation S_c of a pair, and the whole
//! per-pair regression (correlation + CNN). A real KITTI 06 pair when the shared data is present
//! (`DASHPOSE_DATA` or `../shared/data`), else seeded blurred noise of the same size.
//! `cargo bench --bench prior` (needs the ONNX Runtime library, `scripts/provision.sh`).
mod common;

use criterion::{criterion_group, criterion_main, Criterion};
use dashpose::geometry::Intrinsics;
use dashpose::pipeline::correlation::{correlation_map, CorrelationScratch};
use dashpose::pipeline::prior::{input_intrinsics, MotionPrior};
use dashpose::pipeline::Features;
use image::GrayImage;

use common::{kitti_frame, HEIGHT, WIDTH};

fn prior(c: &mut Criterion) {
    let mut prior = match MotionPrior::new() {
        Ok(p) => p,
        Err(e) => {
            eprintln!("skipping the prior bench: {e}");
            return;
        }
    };
    let (img_a, img_b) = (kitti_frame("000000.png", 0), kitti_frame("000008.png", 1));
    let k = Intrinsics::new(718.856, 718.856, 607.1928, 185.2157);
    let features = |p: &mut MotionPrior, img: &GrayImage| Features {
        width: img.width(),
        height: img.height(),
        prior_map: Some(p.map(img).expect("dense map")),
        ..Features::default()
    };
    let (a, b) = (features(&mut prior, &img_a), features(&mut prior, &img_b));
    c.bench_function(
        "prior map 1241x376 (resize + extractor at 640x192)",
        |bench| bench.iter(|| prior.map(&img_a).expect("map")),
    );
    let (ma, mb) = (a.prior_map.as_ref().unwrap(), b.prior_map.as_ref().unwrap());
    let k_in = input_intrinsics(
        &k,
        WIDTH,
        HEIGHT,
        (ma.cols * 8) as u32,
        (ma.rows * 8) as u32,
    );
    let mut scratch = CorrelationScratch::default();
    let mut out = Vec::new();
    c.bench_function("correlation S_c 1920 x 1920 cells x 128", |bench| {
        bench.iter(|| correlation_map(&ma.view(), &mb.view(), &k_in, &k_in, &mut scratch, &mut out))
    });
    c.bench_function("prior per pair (correlation + regressor CNN)", |bench| {
        bench.iter(|| prior.regress(&a, &b, &k, &k).expect("prior"))
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = prior
}
criterion_main!(benches);
