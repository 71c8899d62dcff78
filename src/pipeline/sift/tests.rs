//! Seeded synthetic checks with known answers, plus one on a real KITTI frame when the shared data
//! is present.

use std::path::PathBuf;

use image::{GrayImage, Luma};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::pipeline::matching::{match_mutual_nearest, MatchOptions};

/// Random Gaussian blobs of several sizes on a mid-grey background: corners and blobs at every
/// scale, no straight edges.
fn texture(width: u32, height: u32, seed: u64) -> GrayImage {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let blobs: Vec<(f32, f32, f32, f32)> = (0..(width * height / 60))
        .map(|_| {
            (
                rng.gen_range(0.0..width as f32),
                rng.gen_range(0.0..height as f32),
                rng.gen_range(1.5f32..6.0),
                rng.gen_range(-90.0f32..90.0),
            )
        })
        .collect();
    let mut field = vec![128f32; (width * height) as usize];
    for &(bx, by, s, a) in &blobs {
        let r = (3.0 * s) as i32;
        for y in (by as i32 - r).max(0)..(by as i32 + r).min(height as i32) {
            for x in (bx as i32 - r).max(0)..(bx as i32 + r).min(width as i32) {
                let d2 = (x as f32 - bx).powi(2) + (y as f32 - by).powi(2);
                field[(y as u32 * width + x as u32) as usize] += a * (-d2 / (2.0 * s * s)).exp();
            }
        }
    }
    GrayImage::from_fn(width, height, |x, y| {
        Luma([field[(y * width + x) as usize].clamp(0.0, 255.0) as u8])
    })
}

fn extractor(options: SiftOptions) -> SiftExtractor {
    SiftExtractor::new(options).expect("valid options")
}

#[test]
fn a_gaussian_blob_is_found_at_its_centre_and_scale() {
    let (cx, cy, s) = (60.3f32, 70.7f32, 4.0f32);
    let img = GrayImage::from_fn(128, 128, |x, y| {
        let d2 = (x as f32 - cx).powi(2) + (y as f32 - cy).powi(2);
        Luma([(40.0 + 180.0 * (-d2 / (2.0 * s * s)).exp()) as u8])
    });
    for upsample in [false, true] {
        let f = extractor(SiftOptions {
            upsample,
            ..Default::default()
        })
        .extract(&img)
        .unwrap();
        let best = f
            .keypoints
            .iter()
            .max_by(|a, b| a.score.total_cmp(&b.score))
            .expect("the blob is detected");
        // Sub-pixel refinement of a sampled, 8-bit-quantised blob: half a pixel is generous.
        assert!(
            (best.x - cx).abs() < 0.5 && (best.y - cy).abs() < 0.5,
            "{best:?}"
        );
        // The scale-normalised DoG of a Gaussian of std s peaks near σ = s; the 3-layer DoG
        // approximation and sampling shift it by less than a quarter.
        assert!(
            (best.scale / s - 1.0).abs() < 0.25,
            "upsample={upsample}: {best:?}"
        );
    }
}

#[test]
fn descriptors_are_unit_vectors_and_the_budget_holds() {
    let img = texture(200, 150, 1);
    for root_sift in [false, true] {
        let options = SiftOptions {
            max_keypoints: 60,
            root_sift,
            ..Default::default()
        };
        let f = extractor(options).extract(&img).unwrap();
        assert_eq!(f.len(), 60, "a textured frame fills a budget of 60");
        assert_eq!(f.descriptor_dim, 128);
        assert_eq!(f.descriptors.len(), f.len() * 128);
        for i in 0..f.len() {
            let d = f.descriptor(i);
            let norm = d.iter().map(|v| v * v).sum::<f32>().sqrt();
            assert!((norm - 1.0).abs() < 1e-4, "keypoint {i}: |d| = {norm}");
            assert!(d.iter().all(|&v| v >= 0.0));
        }
        for k in &f.keypoints {
            assert!(
                k.x >= 0.0 && k.y >= 0.0 && k.x < 200.0 && k.y < 150.0,
                "{k:?}"
            );
            assert!(
                k.scale > 0.0 && (0.0..std::f32::consts::TAU).contains(&k.angle),
                "{k:?}"
            );
        }
    }
}

#[test]
fn parallel_extraction_equals_serial() {
    let img = texture(180, 140, 2);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| extractor(SiftOptions::default()).extract(&img).unwrap())
    };
    let serial = run(1);
    assert!(serial.len() > 50);
    assert_eq!(serial, run(3));
}

#[test]
fn reused_extractor_gives_the_same_features_after_another_size() {
    let (a, b) = (texture(160, 120, 3), texture(240, 90, 4));
    let mut sift = extractor(SiftOptions::default());
    let first = sift.extract(&a).unwrap();
    sift.extract(&b).unwrap();
    assert_eq!(sift.extract(&a).unwrap(), first);
}

/// Rotating the frame by 90° is exact on the pixel grid, so keypoints must come back rotated and
/// descriptors must still match: the test of orientation assignment and the rotated window.
#[test]
fn features_survive_an_exact_rotation_by_90_degrees() {
    let img = texture(160, 160, 5);
    let n = img.width();
    // rotated(x', y') = img(y', n-1-x'): a point (x, y) of img lands at (n-1-y, x).
    let rotated = GrayImage::from_fn(n, n, |x, y| *img.get_pixel(y, n - 1 - x));
    let mut sift = extractor(SiftOptions {
        max_keypoints: 300,
        ..Default::default()
    });
    let (fa, fb) = (sift.extract(&img).unwrap(), sift.extract(&rotated).unwrap());
    let matches = match_mutual_nearest(&fa, &fb, &MatchOptions::default());
    let correct = matches
        .iter()
        .filter(|m| {
            let (a, b) = (fa.keypoints[m.a as usize], fb.keypoints[m.b as usize]);
            let (x, y) = (n as f32 - 1.0 - a.y, a.x);
            (x - b.x).hypot(y - b.y) < 1.5
        })
        .count();
    // Octave sampling is not rotation-symmetric (every second pixel from the top-left), so a
    // few keypoints shift; most must survive with matching descriptors.
    assert!(matches.len() > 100, "{} matches", matches.len());
    assert!(
        correct as f32 > 0.9 * matches.len() as f32,
        "{correct} of {}",
        matches.len()
    );
}

#[test]
fn flat_frames_have_no_keypoints_and_tiny_frames_are_refused() {
    let flat = GrayImage::from_pixel(100, 80, Luma([90]));
    let f = extractor(SiftOptions::default()).extract(&flat).unwrap();
    assert!(f.is_empty() && f.descriptors.is_empty());
    let tiny = GrayImage::from_pixel(20, 200, Luma([90]));
    let err = extractor(SiftOptions::default())
        .extract(&tiny)
        .unwrap_err();
    assert!(err.to_string().contains("20x200"), "{err}");
    assert!(SiftExtractor::new(SiftOptions {
        layers: 0,
        ..Default::default()
    })
    .is_err());
}

#[test]
fn spread_reaches_cells_the_strongest_first_budget_leaves_empty() {
    // Strong texture on the left half, faint texture on the right: strongest-first spends the
    // whole budget on the left, the spread keeps some keypoints on the right.
    let strong = texture(256, 128, 6);
    let img = GrayImage::from_fn(256, 128, |x, y| {
        let v = strong.get_pixel(x, y)[0] as f32;
        Luma([if x < 128 {
            v
        } else {
            128.0 + (v - 128.0) * 0.25
        } as u8])
    });
    let right = |cell: u32| {
        let options = SiftOptions {
            max_keypoints: 100,
            spread_cell_px: cell,
            ..Default::default()
        };
        let f = extractor(options).extract(&img).unwrap();
        f.keypoints.iter().filter(|k| k.x > 132.0).count()
    };
    let (plain, spread) = (right(0), right(32));
    assert!(
        spread > plain + 10,
        "right half: plain {plain}, spread {spread}"
    );
}

fn shared_kitti_frame() -> Option<PathBuf> {
    let root = std::env::var_os("DASHPOSE_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    let path = root.join("kitti_odom_06_f000-050/images/000000.png");
    path.exists().then_some(path)
}

/// A real frame against a copy of itself shifted by a known offset (a crop): nearly every match
/// must carry exactly that offset.
#[test]
fn kitti_frame_matches_a_shifted_crop_of_itself() {
    let Some(path) = shared_kitti_frame() else {
        eprintln!(
            "skipping: KITTI 06 frame not found (set DASHPOSE_DATA or provide ../shared/data)"
        );
        return;
    };
    let frame = crate::pipeline::image_io::load_gray(&path).unwrap();
    let (w, h, dx, dy) = (1100, 340, 13, 6);
    let a = image::imageops::crop_imm(&frame, 0, 0, w, h).to_image();
    let b = image::imageops::crop_imm(&frame, dx, dy, w, h).to_image();
    let mut sift = extractor(SiftOptions::default());
    let (fa, fb) = (sift.extract(&a).unwrap(), sift.extract(&b).unwrap());
    assert!(fa.len() > 2000, "{} keypoints on a KITTI frame", fa.len());
    let matches = match_mutual_nearest(&fa, &fb, &MatchOptions::default());
    let correct = matches
        .iter()
        .filter(|m| {
            let (ka, kb) = (fa.keypoints[m.a as usize], fb.keypoints[m.b as usize]);
            (ka.x - dx as f32 - kb.x).hypot(ka.y - dy as f32 - kb.y) < 1.0
        })
        .count();
    assert!(
        correct > 1000,
        "{correct} correct of {} matches",
        matches.len()
    );
    assert!(
        correct as f32 > 0.95 * matches.len() as f32,
        "{correct} of {}",
        matches.len()
    );
}
