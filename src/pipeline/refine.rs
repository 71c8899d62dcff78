//! Match refinement by normalised cross-correlation: each match's position in frame B is moved to
//! where a small template around its keypoint in frame A correlates best with B's pixels, to
//! sub-pixel precision. The learned extractor detects corners in each frame on its own, and on
//! held-out warped frames its matched keypoints are often 1–5 px apart from the true
//! correspondence while no B keypoint lies within 1 px of it (the detector's localisation, not a
//! wrong neighbour, is the error), so the match is re-localised on pixels instead.
//!
//! ```text
//! extract:  frame ─► keypoints ─► one PATCH_SIDE² u8 patch per keypoint (stored with the features)
//! matching: patch of A's keypoint (centre TEMPLATE_SIDE²) ─► NCC over ±SEARCH_PX in B's patch ─► argmax + parabola ─► B position
//! ```
//!
//! Only the B side moves: A keeps its sub-pixel keypoint and B gets `round(b) + offset +
//! (a - round(a))`, i.e. the correlation peak plus A's sub-pixel part (locally the motion is a
//! translation). Template half-size 3 and search ±3 px were chosen on the extractor's held-out
//! homography frames (never KITTI) by mean MMA@1 over clean and degraded pairs: with the committed
//! extractor, 1000 keypoints, 30 pairs, clean MMA@1 0.45 → 0.63 and degraded 0.16 → 0.33
//! (half-size 4 / 5: 0.58 / 0.54 clean, 0.34 / 0.36 degraded; `models/extractor.md`).
//! Keypoints whose patch would cross the frame edge, flat templates and peaks with a
//! non-positive correlation keep their detected position.

use image::GrayImage;
use nalgebra::Point2;

use super::features::{Features, Keypoint};
use super::matching::Match;

/// Half side of the template cut around A's keypoint (a 7x7 template).
pub const TEMPLATE_HALF: usize = 3;
/// Largest shift searched around B's keypoint, pixels per axis.
pub const SEARCH_PX: usize = 3;
/// Side of the patch stored per keypoint: the template plus the search range on each side.
pub const PATCH_SIDE: usize = 2 * (TEMPLATE_HALF + SEARCH_PX) + 1;
const TEMPLATE_SIDE: usize = 2 * TEMPLATE_HALF + 1;
const TEMPLATE_PIXELS: usize = TEMPLATE_SIDE * TEMPLATE_SIDE;
const SHIFTS: usize = 2 * SEARCH_PX + 1;

/// One `side x side` u8 patch per keypoint, row-major, centred on the keypoint's rounded
/// position (pixels outside the frame repeat the edge).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct KeypointPatches {
    pub side: usize,
    pub data: Vec<u8>,
}

impl KeypointPatches {
    /// Patches of [`PATCH_SIDE`] around each keypoint of `keypoints` in `image`.
    pub fn cut(image: &GrayImage, keypoints: &[Keypoint]) -> Self {
        let (w, h) = (image.width() as i64, image.height() as i64);
        let r = (PATCH_SIDE / 2) as i64;
        let pixels = image.as_raw();
        let mut data = Vec::with_capacity(keypoints.len() * PATCH_SIDE * PATCH_SIDE);
        for k in keypoints {
            let (cx, cy) = (k.x.round() as i64, k.y.round() as i64);
            for dy in -r..=r {
                let y = (cy + dy).clamp(0, h - 1) as usize;
                for dx in -r..=r {
                    let x = (cx + dx).clamp(0, w - 1) as usize;
                    data.push(pixels[y * w as usize + x]);
                }
            }
        }
        Self {
            side: PATCH_SIDE,
            data,
        }
    }

    /// Patch of keypoint `i` (`None` when out of range).
    pub fn get(&self, i: usize) -> Option<&[u8]> {
        let n = self.side * self.side;
        self.data.get(i * n..(i + 1) * n)
    }
}

/// The pixel positions of each match in A and in B, B's refined where both frames carry
/// [`PATCH_SIDE`] patches and `refine` is on (else the keypoints as detected).
pub fn matched_points(
    a: &Features,
    b: &Features,
    matches: &[Match],
    refine: bool,
) -> (Vec<Point2<f64>>, Vec<Point2<f64>>) {
    let patches = match (&a.patches, &b.patches) {
        (Some(pa), Some(pb)) if refine && pa.side == PATCH_SIDE && pb.side == PATCH_SIDE => {
            Some((pa, pb))
        }
        _ => None,
    };
    matches
        .iter()
        .map(|m| {
            let (ka, kb) = (&a.keypoints[m.a as usize], &b.keypoints[m.b as usize]);
            let point_a = Point2::new(ka.x as f64, ka.y as f64);
            let refined = patches.and_then(|(pa, pb)| {
                let inside = |k: &Keypoint, f: &Features| patch_inside(k, f.width, f.height);
                if !(inside(ka, a) && inside(kb, b)) {
                    return None;
                }
                let (dx, dy) = ncc_peak(pa.get(m.a as usize)?, pb.get(m.b as usize)?)?;
                let sub = |v: f32| (v - v.round()) as f64;
                Some(Point2::new(
                    kb.x.round() as f64 + dx + sub(ka.x),
                    kb.y.round() as f64 + dy + sub(ka.y),
                ))
            });
            (
                point_a,
                refined.unwrap_or(Point2::new(kb.x as f64, kb.y as f64)),
            )
        })
        .unzip()
}

/// The keypoint's patch lies wholly inside its `width x height` frame (no repeated edge pixels).
fn patch_inside(k: &Keypoint, width: u32, height: u32) -> bool {
    let r = (PATCH_SIDE / 2) as f32;
    let (x, y) = (k.x.round(), k.y.round());
    x >= r && y >= r && x + r < width as f32 && y + r < height as f32
}

/// Shift (dx, dy) of B's patch centre at which A's centre template correlates best (NCC), with a
/// parabola through the peak and its neighbours per axis; `None` for a flat template or window,
/// or a peak correlation ≤ 0.
fn ncc_peak(patch_a: &[u8], patch_b: &[u8]) -> Option<(f64, f64)> {
    let template = |y: usize, x: usize| patch_a[(SEARCH_PX + y) * PATCH_SIDE + SEARCH_PX + x];
    let (mut sum, mut sum_sq) = (0.0f32, 0.0f32);
    for y in 0..TEMPLATE_SIDE {
        for x in 0..TEMPLATE_SIDE {
            let v = template(y, x) as f32;
            sum += v;
            sum_sq += v * v;
        }
    }
    let n = TEMPLATE_PIXELS as f32;
    let mean_a = sum / n;
    let var_a = sum_sq - sum * mean_a;
    if var_a <= 1e-3 {
        return None;
    }
    let mut ncc = [[f32::NEG_INFINITY; SHIFTS]; SHIFTS];
    for (sy, row) in ncc.iter_mut().enumerate() {
        for (sx, out) in row.iter_mut().enumerate() {
            let (mut sb, mut sbb, mut sab) = (0.0f32, 0.0f32, 0.0f32);
            for y in 0..TEMPLATE_SIDE {
                let b_row = &patch_b[(sy + y) * PATCH_SIDE + sx..][..TEMPLATE_SIDE];
                for (x, &vb) in b_row.iter().enumerate() {
                    let (va, vb) = (template(y, x) as f32, vb as f32);
                    sb += vb;
                    sbb += vb * vb;
                    sab += (va - mean_a) * vb;
                }
            }
            let var_b = sbb - sb * sb / n;
            if var_b > 1e-3 {
                *out = sab / (var_a * var_b).sqrt();
            }
        }
    }
    let (mut py, mut px, mut best) = (0, 0, f32::NEG_INFINITY);
    for (y, row) in ncc.iter().enumerate() {
        for (x, &v) in row.iter().enumerate() {
            if v > best {
                (py, px, best) = (y, x, v);
            }
        }
    }
    if best <= 0.0 {
        return None;
    }
    let along = |lo: Option<f32>, hi: Option<f32>| match (lo, hi) {
        (Some(lo), Some(hi)) if lo.is_finite() && hi.is_finite() => {
            super::learned::parabola_offset(lo, best, hi) as f64
        }
        _ => 0.0,
    };
    let row = &ncc[py];
    let dx = along(px.checked_sub(1).map(|x| row[x]), row.get(px + 1).copied());
    let dy = along(
        py.checked_sub(1).map(|y| ncc[y][px]),
        ncc.get(py + 1).map(|r| r[px]),
    );
    let centre = SEARCH_PX as f64;
    Some((px as f64 - centre + dx, py as f64 - centre + dy))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::matching::identity_matches;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Smooth random texture (sum of seeded blobs), sampled at a sub-pixel shift: frame B shows
    /// frame A's content moved by (shift_x, shift_y).
    fn texture(width: u32, height: u32, shift_x: f64, shift_y: f64) -> GrayImage {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let blobs: Vec<(f64, f64, f64, f64)> = (0..160)
            .map(|_| {
                (
                    rng.gen_range(0.0..width as f64),
                    rng.gen_range(0.0..height as f64),
                    rng.gen_range(1.5..4.0),
                    rng.gen_range(-120.0..120.0),
                )
            })
            .collect();
        GrayImage::from_fn(width, height, |x, y| {
            let (x, y) = (x as f64 - shift_x, y as f64 - shift_y);
            let v: f64 = blobs
                .iter()
                .map(|&(bx, by, s, a)| {
                    a * (-((x - bx).powi(2) + (y - by).powi(2)) / (2.0 * s * s)).exp()
                })
                .sum();
            image::Luma([(128.0 + v).clamp(0.0, 255.0) as u8])
        })
    }

    fn keypoint(x: f32, y: f32) -> Keypoint {
        Keypoint {
            x,
            y,
            score: 1.0,
            scale: 0.0,
            angle: 0.0,
        }
    }

    fn with_patches(image: &GrayImage, keypoints: Vec<Keypoint>) -> Features {
        Features {
            width: image.width(),
            height: image.height(),
            patches: Some(KeypointPatches::cut(image, &keypoints)),
            keypoints,
            ..Features::default()
        }
    }

    #[test]
    fn a_detection_off_by_two_pixels_is_moved_onto_the_true_position() {
        let (sx, sy) = (5.3, -2.6);
        let (img_a, img_b) = (texture(96, 64, 0.0, 0.0), texture(96, 64, sx, sy));
        let points = [(30.0f32, 30.0f32), (50.4, 25.2), (70.0, 40.0)];
        let a = with_patches(
            &img_a,
            points.iter().map(|&(x, y)| keypoint(x, y)).collect(),
        );
        // B's detections are 2 px off the true positions, the error the refinement removes.
        let b = with_patches(
            &img_b,
            points
                .iter()
                .map(|&(x, y)| keypoint(x + sx as f32 + 2.0, y + sy as f32 - 2.0))
                .collect(),
        );
        let matches = identity_matches(3);
        // Distance of each B point from A's point moved by the true shift.
        let errors = |refine: bool| -> Vec<f64> {
            let (pa, pb) = matched_points(&a, &b, &matches, refine);
            pa.iter()
                .zip(&pb)
                .map(|(p, q)| ((q.x - p.x - sx).powi(2) + (q.y - p.y - sy).powi(2)).sqrt())
                .collect()
        };
        for err in errors(true) {
            // Parabola peaks are biased by up to a few tenths of a pixel at fractional shifts.
            assert!(err < 0.5, "refined error {err:.3} px");
        }
        for err in errors(false) {
            assert!(
                err > 2.5,
                "unrefined points keep the detector's 2.8 px error, got {err}"
            );
        }
    }

    #[test]
    fn flat_patches_edges_and_missing_patches_keep_the_detected_position() {
        let flat = GrayImage::from_pixel(64, 64, image::Luma([90]));
        let textured = texture(64, 64, 0.0, 0.0);
        let kps = vec![keypoint(32.0, 32.0), keypoint(2.0, 3.0)];
        let (flat_a, b) = (
            with_patches(&flat, kps.clone()),
            with_patches(&textured, kps.clone()),
        );
        let matches = identity_matches(2);
        let detected: Vec<_> = kps
            .iter()
            .map(|k| Point2::new(k.x as f64, k.y as f64))
            .collect();
        // A flat template (first) and a keypoint whose patch crosses the edge (second).
        assert_eq!(matched_points(&flat_a, &b, &matches, true).1, detected);
        let textured_a = with_patches(&textured, kps.clone());
        assert_eq!(
            matched_points(&textured_a, &b, &matches, true).1[1],
            detected[1]
        );
        let no_patches = Features {
            patches: None,
            ..b.clone()
        };
        assert_eq!(
            matched_points(&textured_a, &no_patches, &matches, true).1,
            detected
        );
    }
}
