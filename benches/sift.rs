//! SIFT extraction at 1241x376 (the frame size): a KITTI 06 frame resized when the shared
//! data is present (`DASHPOSE_DATA` or `../shared/data`), otherwise seeded blurred noise of the
//! same size (a stand-in that keeps the bench runnable, not a comparable number).
//! `cargo bench --bench sift`; the OpenCV comparison is `bench/sift_compare.py`.
use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, Criterion};
use dashpose::pipeline::sift::{SiftExtractor, SiftOptions};
use dashpose::pipeline::FeatureExtractor;
use image::{imageops, GrayImage, Luma};
use rand::{Rng, SeedableRng};

const WIDTH: u32 = 1241;
const HEIGHT: u32 = 376;

fn frame() -> GrayImage {
    let root = std::env::var_os("DASHPOSE_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    let path = root.join("kitti_odom_06_f000-050/images/000000.png");
    match image::open(&path) {
        Ok(img) => imageops::resize(
            &img.into_luma8(),
            WIDTH,
            HEIGHT,
            imageops::FilterType::Triangle,
        ),
        Err(_) => {
            eprintln!(
                "{} not found: benchmarking seeded blurred noise",
                path.display()
            );
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
            let noise = GrayImage::from_fn(WIDTH, HEIGHT, |_, _| Luma([rng.gen::<u8>()]));
            imageops::blur(&noise, 2.0)
        }
    }
}

fn extract(c: &mut Criterion) {
    let img = frame();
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
