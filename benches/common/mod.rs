//! Inputs shared by the benches: a KITTI 06 frame at the issues' 1241x376 when the shared data is
//! present (`DASHPOSE_DATA` or `../shared/data`), otherwise seeded blurred noise of the same size
//! (a stand-in that keeps the bench runnable, not a comparable number).
use std::path::PathBuf;

use image::{imageops, GrayImage, Luma};
use rand::{Rng, SeedableRng};

pub const WIDTH: u32 = 1241;
pub const HEIGHT: u32 = 376;

/// KITTI 06 frame `name` (e.g. `000000.png`) resized to 1241x376, or noise seeded by `seed`.
pub fn kitti_frame(name: &str, seed: u64) -> GrayImage {
    let root = std::env::var_os("DASHPOSE_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    let path = root.join("kitti_odom_06_f000-050/images").join(name);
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
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let noise = GrayImage::from_fn(WIDTH, HEIGHT, |_, _| Luma([rng.gen::<u8>()]));
            imageops::blur(&noise, 2.0)
        }
    }
}
