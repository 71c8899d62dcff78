//! Speed of the learned extractor: median milliseconds per frame over `RUNS` runs at 1241x376
//! (KITTI's full size), ONNX Runtime with the session settings of `pipeline::onnx` (2 intra-op
//! threads, no spinning), after `WARMUP` untimed runs. Input: a real frame resized to 1241x376
//! (default: frame 0 of the shared KITTI 06 folder), or any image given as the first argument.
//! Two lines: the frame alone (`"pyramid":[1.0]`) and the default pyramid
//! (`pipeline::learned::PYRAMID_SCALES`, what `eval` and the service run).
//!
//! cargo run --release --example learned_speed [-- IMAGE]

use std::time::Instant;

use dashpose::pipeline::learned::{LearnedExtractor, PYRAMID_SCALES};
use dashpose::pipeline::FeatureExtractor;

const WIDTH: u32 = 1241;
const HEIGHT: u32 = 376;
const WARMUP: usize = 3;
const RUNS: usize = 25;
const MAX_KEYPOINTS: usize = 4000;

fn main() -> anyhow::Result<()> {
    let path = std::env::args().nth(1).unwrap_or_else(|| {
        let root = std::env::var("DASHPOSE_DATA").unwrap_or_else(|_| "../shared/data".into());
        format!("{root}/kitti_odom_06_f000-050/images/000000.png")
    });
    let frame = image::open(&path)?.into_luma8();
    let frame =
        image::imageops::resize(&frame, WIDTH, HEIGHT, image::imageops::FilterType::Triangle);
    for pyramid in [&[1.0][..], &PYRAMID_SCALES[..]] {
        let mut extractor = LearnedExtractor::new(MAX_KEYPOINTS)?.with_pyramid(pyramid)?;
        let mut ms = Vec::with_capacity(RUNS);
        let mut keypoints = 0;
        for i in 0..WARMUP + RUNS {
            let t = Instant::now();
            let f = extractor.extract(&frame)?;
            if i >= WARMUP {
                ms.push(t.elapsed().as_secs_f64() * 1e3);
            }
            keypoints = f.len();
        }
        ms.sort_by(f64::total_cmp);
        println!(
            "{{\"frame\":\"{path}\",\"width\":{WIDTH},\"height\":{HEIGHT},\"pyramid\":{pyramid:?},\"runs\":{RUNS},\"keypoints\":{keypoints},\"median_ms\":{:.1},\"min_ms\":{:.1},\"max_ms\":{:.1}}}",
            ms[RUNS / 2],
            ms[0],
            ms[RUNS - 1]
        );
    }
    Ok(())
}
