//! Dumps dashpose SIFT features of images for `bench/sift_compare.py`, and times the extractor.
//!
//! `cargo run --release --example sift_dump -- --out DIR [--repeat N] [options] IMAGE...` writes
//! `DIR/<stem>.feat` per image in the `Features::to_bytes` blob form (little-endian: magic
//! `DPFEAT01`, width, height, count, dim as u32; then x, y, score, scale, angle per keypoint; then
//! the descriptors as f32) and prints one JSON line per image. With `--repeat N` the extractor runs
//! N more times on the image after one warm-up run and the line carries the median milliseconds.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Parser;
use dashpose::pipeline::image_io::load_gray;
use dashpose::pipeline::sift::{SiftExtractor, SiftOptions};
use dashpose::pipeline::FeatureExtractor;

#[derive(Parser)]
struct Args {
    /// Folder for the `.feat` files (created if missing).
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = dashpose::pipeline::DEFAULT_MAX_KEYPOINTS)]
    max_keypoints: usize,
    /// Plain SIFT descriptors instead of RootSIFT.
    #[arg(long)]
    plain_sift: bool,
    /// Skip the doubled first octave.
    #[arg(long)]
    no_upsample: bool,
    #[arg(long, default_value_t = dashpose::pipeline::sift::DEFAULT_CONTRAST_THRESHOLD)]
    contrast_threshold: f32,
    /// Spatial-spread cell in pixels; 0 = strongest first.
    #[arg(long, default_value_t = dashpose::pipeline::sift::DEFAULT_SPREAD_CELL_PX)]
    spread_cell_px: u32,
    /// Timed runs per image after one warm-up (0 = extract once, no timing).
    #[arg(long, default_value_t = 0)]
    repeat: usize,
    images: Vec<PathBuf>,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let options = SiftOptions {
        max_keypoints: args.max_keypoints,
        root_sift: !args.plain_sift,
        upsample: !args.no_upsample,
        contrast_threshold: args.contrast_threshold,
        spread_cell_px: args.spread_cell_px,
        ..Default::default()
    };
    let mut sift = SiftExtractor::new(options)?;
    for path in &args.images {
        let image = load_gray(path)?;
        let features = sift.extract(&image)?;
        let mut times = Vec::with_capacity(args.repeat);
        for _ in 0..args.repeat {
            let start = Instant::now();
            std::hint::black_box(sift.extract(&image)?);
            times.push(start.elapsed().as_secs_f64() * 1e3);
        }
        times.sort_by(f64::total_cmp);
        let stem = path.file_stem().context("image path without a file name")?;
        let target = args.out.join(stem).with_extension("feat");
        std::fs::write(&target, features.to_bytes())
            .with_context(|| format!("writing {}", target.display()))?;
        let line = serde_json::json!({
            "image": path.display().to_string(),
            "features": target.display().to_string(),
            "keypoints": features.len(),
            "runs": times.len(),
            "median_ms": times.get(times.len() / 2),
        });
        println!("{line}");
    }
    Ok(())
}
