//! The learned extractor's pyramid levels at 1241x376 (0.7 and 0.5 of the frame):
//! `pipeline::downscale::AreaDownscaler` against `image::imageops::resize` with the triangle
//! filter it replaced. A KITTI 06 frame when the shared data is present, else seeded blurred
//! noise of the same size. `cargo bench --bench downscale`.
mod common;

use criterion::{criterion_group, criterion_main, Criterion};
use dashpose::pipeline::downscale::AreaDownscaler;
use image::imageops::FilterType;
use image::GrayImage;

const LEVELS: [(u32, u32); 2] = [(869, 263), (621, 188)];

fn levels(c: &mut Criterion) {
    let img = common::kitti_frame("000000.png", 0);
    let mut group = c.benchmark_group("pyramid_levels_1241x376");
    group.sample_size(30);
    let mut area = AreaDownscaler::default();
    let mut buffer = Some(GrayImage::new(0, 0));
    group.bench_function("area_average", |b| {
        b.iter(|| {
            for (w, h) in LEVELS {
                let out = area.downscale(&img, w, h, buffer.take().unwrap_or_default());
                buffer = Some(std::hint::black_box(out));
            }
        })
    });
    group.bench_function("image_triangle", |b| {
        b.iter(|| {
            for (w, h) in LEVELS {
                std::hint::black_box(image::imageops::resize(&img, w, h, FilterType::Triangle));
            }
        })
    });
    group.finish();
}

criterion_group!(benches, levels);
criterion_main!(benches);
