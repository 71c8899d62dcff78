//! The match picture of one pair: frames i and j side by side, every match a line from its
//! keypoint in i to its keypoint in j (green inlier, red outlier, outliers drawn first so inliers
//! stay visible), and on demand the epipolar lines of a pose through a few inlier matches: the
//! line `l_j = F x_i` in frame j and `l_i = F^T x_j` in frame i, one colour per match, with
//! `F = K_j^-T [t]x R K_i^-1` for `T_j_i` (`x_j = R x_i + t`). Synchronous; `image` + nalgebra.
//!
//! Frames come from the clip's blob directory: the prepare task deletes its decoded frames, so the
//! first picture of a clip decodes it again (with the clip spec's sampling, exactly as prepare
//! did) and keeps every sampled frame as `clips/{clip}/frames/{k:06}.png` for later pictures.

use std::path::PathBuf;

use image::{GrayImage, Rgb, RgbImage};
use nalgebra::{Matrix3, Vector3};

use crate::blobs::{BlobError, BlobKey, Blobs};
use crate::domain::spec::MatchRecord;
use crate::domain::{Clip, JobId};
use crate::geometry::{Intrinsics, RelativePose};
use crate::pipeline::decode::{DecodeError, DecodeLimits};
use crate::pipeline::image_io::load_gray;
use crate::pipeline::PipelineError;
use crate::worker::tasks::{clip_spec, decode_sampled};

/// Extension of the kept frames.
const FRAME_EXT: &str = "png";
/// Scratch directory name (inside the job's blob directory) of a re-decode; suffixed by a uuid so
/// two concurrent first views of a clip never share one.
const SCRATCH_PREFIX: &str = "dashboard-decode";
/// Epipolar lines drawn per picture: enough to read the geometry, few enough to see the frames.
pub const MAX_EPIPOLAR_LINES: usize = 16;
/// Half side of the square drawn at every keypoint of a match, pixels.
const DOT_RADIUS_PX: i64 = 1;

const INLIER: Rgb<u8> = Rgb([40, 220, 60]);
const OUTLIER: Rgb<u8> = Rgb([230, 40, 40]);
/// Epipolar line colours, cycled over the chosen matches.
const LINE_COLOURS: [Rgb<u8>; 6] = [
    Rgb([255, 220, 0]),
    Rgb([0, 220, 255]),
    Rgb([255, 0, 220]),
    Rgb([255, 140, 0]),
    Rgb([140, 120, 255]),
    Rgb([255, 255, 255]),
];

/// Why a picture cannot be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PictureError {
    #[error("clip {clip}: {detail}")]
    Spec { clip: String, detail: String },
    #[error("decoding clip {clip} for its frames: {source}")]
    Decode { clip: String, source: DecodeError },
    #[error("frame {frame}: {source}")]
    Frame { frame: usize, source: PipelineError },
    #[error("frame {frame} is not in the clip's {frames} decoded frames")]
    FrameMissing { frame: u32, frames: usize },
    #[error("encoding a PNG: {0}")]
    Png(#[from] image::ImageError),
    #[error(transparent)]
    Blob(#[from] BlobError),
    #[error("drawing thread: {0}")]
    Thread(String),
    #[error("scratch directory {path}: {source}")]
    Scratch {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// Fundamental matrix of `T_j_i` between frames with intrinsics `k_i` and `k_j`: `x_j^T F x_i = 0`
/// for pixel points in homogeneous form.
pub fn fundamental_j_i(
    pose_j_i: &RelativePose,
    k_i: &Intrinsics,
    k_j: &Intrinsics,
) -> Matrix3<f64> {
    k_j.inverse_matrix().transpose() * pose_j_i.essential() * k_i.inverse_matrix()
}

/// Frames `i` and `j` of the clip (sampled-frame indices), decoding and keeping the clip's frames
/// first when they are not kept yet.
pub fn frame_pair(
    blobs: &Blobs,
    job: JobId,
    clip: &Clip,
    [i, j]: [u32; 2],
    limits: &DecodeLimits,
) -> Result<[GrayImage; 2], PictureError> {
    let key = |k: u32| BlobKey::frame(clip.id, k, FRAME_EXT);
    if !blobs.exists(&key(i)) || !blobs.exists(&key(j)) {
        keep_frames(blobs, job, clip, limits)?;
    }
    let load = |k: u32| -> Result<GrayImage, PictureError> {
        if !blobs.exists(&key(k)) {
            return Err(PictureError::FrameMissing {
                frame: k,
                frames: clip.frame_count.unwrap_or(0) as usize,
            });
        }
        load_gray(&blobs.path(&key(k))).map_err(|source| PictureError::Frame {
            frame: k as usize,
            source,
        })
    };
    Ok([load(i)?, load(j)?])
}

/// Decodes the clip into a scratch directory and keeps every sampled frame as a gray PNG.
fn keep_frames(
    blobs: &Blobs,
    job: JobId,
    clip: &Clip,
    limits: &DecodeLimits,
) -> Result<(), PictureError> {
    let spec = clip_spec(clip).map_err(|e| PictureError::Spec {
        clip: clip.id.to_string(),
        detail: e.to_string(),
    })?;
    let scratch = blobs.path(&BlobKey::job_dir(job)).join(format!(
        "{SCRATCH_PREFIX}-{}",
        uuid::Uuid::now_v7().simple()
    ));
    std::fs::create_dir_all(&scratch).map_err(|source| PictureError::Scratch {
        path: scratch.clone(),
        source,
    })?;
    let result = (|| {
        let source = blobs.path(&BlobKey::clip_file(clip.id, crate::domain::spec::CLIP_FILE));
        let frames =
            decode_sampled(blobs, job, &source, &spec, &scratch, limits).map_err(|source| {
                PictureError::Decode {
                    clip: clip.id.to_string(),
                    source,
                }
            })?;
        for (k, frame) in frames.iter().enumerate() {
            let image = load_gray(&frame.path)
                .map_err(|source| PictureError::Frame { frame: k, source })?;
            blobs.put_sync(
                &BlobKey::frame(clip.id, k as u32, FRAME_EXT),
                &png_bytes(&image)?,
            )?;
        }
        Ok(())
    })();
    let _ = std::fs::remove_dir_all(&scratch);
    result
}

/// Encodes a frame or a drawn picture as PNG.
pub fn png_bytes<P>(
    image: &image::ImageBuffer<P, Vec<P::Subpixel>>,
) -> Result<Vec<u8>, image::ImageError>
where
    P: image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
{
    let mut out = std::io::Cursor::new(Vec::new());
    image.write_to(&mut out, image::ImageFormat::Png)?;
    Ok(out.into_inner())
}

/// Draws frames `a` (i, left) and `b` (j, right) with the matches of `record`, and the epipolar
/// lines of `fundamental` (`F` of `T_j_i`, see [`fundamental_j_i`]) when given.
pub fn draw_matches(
    a: &GrayImage,
    b: &GrayImage,
    record: &MatchRecord,
    fundamental: Option<&Matrix3<f64>>,
) -> RgbImage {
    let (wa, ha) = a.dimensions();
    let (wb, hb) = b.dimensions();
    let mut canvas = RgbImage::new(wa + wb, ha.max(hb));
    for (x, y, p) in a.enumerate_pixels() {
        canvas.put_pixel(x, y, Rgb([p.0[0]; 3]));
    }
    for (x, y, p) in b.enumerate_pixels() {
        canvas.put_pixel(x + wa, y, Rgb([p.0[0]; 3]));
    }
    let offset = wa as f64;
    let ends = |n: usize| -> Option<([f64; 2], [f64; 2])> {
        let [ia, ib] = record.matches.get(n)?;
        let pa = record.keypoints_i.get(*ia as usize)?;
        let pb = record.keypoints_j.get(*ib as usize)?;
        Some((
            [pa[0] as f64, pa[1] as f64],
            [pb[0] as f64 + offset, pb[1] as f64],
        ))
    };
    let inlier = |n: usize| record.inliers.get(n).copied().unwrap_or(false);
    // Outliers first: the inliers, the ones that matter, are drawn over them.
    for pass_inliers in [false, true] {
        let colour = if pass_inliers { INLIER } else { OUTLIER };
        for n in (0..record.matches.len()).filter(|&n| inlier(n) == pass_inliers) {
            if let Some((pa, pb)) = ends(n) {
                draw_segment(&mut canvas, pa, pb, colour);
                draw_dot(&mut canvas, pa, colour);
                draw_dot(&mut canvas, pb, colour);
            }
        }
    }
    if let Some(f) = fundamental {
        let chosen = epipolar_matches(record);
        for (c, &n) in chosen.iter().enumerate() {
            let Some((pa, pb)) = ends(n) else { continue };
            let colour = LINE_COLOURS[c % LINE_COLOURS.len()];
            let xa = Vector3::new(pa[0], pa[1], 1.0);
            let xb = Vector3::new(pb[0] - offset, pb[1], 1.0);
            let line_b = f * xa;
            let line_a = f.transpose() * xb;
            draw_line(&mut canvas, &line_a, 0.0, [wa, ha], colour);
            draw_line(&mut canvas, &line_b, offset, [wb, hb], colour);
        }
    }
    canvas
}

/// Up to [`MAX_EPIPOLAR_LINES`] matches spread evenly over the inliers (over all matches when
/// there are no inliers).
fn epipolar_matches(record: &MatchRecord) -> Vec<usize> {
    let inliers: Vec<usize> = (0..record.matches.len())
        .filter(|&n| record.inliers.get(n).copied().unwrap_or(false))
        .collect();
    let pool: Vec<usize> = if inliers.is_empty() {
        (0..record.matches.len()).collect()
    } else {
        inliers
    };
    let take = pool.len().min(MAX_EPIPOLAR_LINES);
    (0..take).map(|c| pool[c * pool.len() / take]).collect()
}

fn put(canvas: &mut RgbImage, x: i64, y: i64, colour: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u64) < canvas.width() as u64 && (y as u64) < canvas.height() as u64
    {
        canvas.put_pixel(x as u32, y as u32, colour);
    }
}

fn draw_dot(canvas: &mut RgbImage, [x, y]: [f64; 2], colour: Rgb<u8>) {
    let (cx, cy) = (x.round() as i64, y.round() as i64);
    for dy in -DOT_RADIUS_PX..=DOT_RADIUS_PX {
        for dx in -DOT_RADIUS_PX..=DOT_RADIUS_PX {
            put(canvas, cx + dx, cy + dy, colour);
        }
    }
}

/// A straight segment, one pixel per step along its longer axis. Callers keep the endpoints
/// within a few image widths of the canvas (pixels outside are skipped, not drawn).
fn draw_segment(canvas: &mut RgbImage, a: [f64; 2], b: [f64; 2], colour: Rgb<u8>) {
    if !(a.iter().chain(&b).all(|v| v.is_finite())) {
        return;
    }
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let steps = dx.abs().max(dy.abs()).ceil().max(1.0) as usize;
    for s in 0..=steps {
        let t = s as f64 / steps as f64;
        put(
            canvas,
            (a[0] + t * dx).round() as i64,
            (a[1] + t * dy).round() as i64,
            colour,
        );
    }
}

/// The line `l·(x, y, 1) = 0` across a `size` image placed at `x_offset` on the canvas. Drawn
/// between the image borders it crosses along its longer extent, so its length is bounded by the
/// image size whatever its slope.
fn draw_line(
    canvas: &mut RgbImage,
    l: &Vector3<f64>,
    x_offset: f64,
    size: [u32; 2],
    colour: Rgb<u8>,
) {
    let (w, h) = (size[0] as f64 - 1.0, size[1] as f64 - 1.0);
    let (a, b, c) = (l.x, l.y, l.z);
    let (p, q) = if b.abs() >= a.abs() {
        if b == 0.0 {
            return;
        }
        ([0.0, -c / b], [w, -(a * w + c) / b])
    } else {
        ([-c / a, 0.0], [-(b * h + c) / a, h])
    };
    // Clip the parameter range to the image so a steep line never walks far outside it.
    let clip = |v: f64, hi: f64| v.clamp(-hi, 2.0 * hi);
    let p = [clip(p[0], w) + x_offset, clip(p[1], h)];
    let q = [clip(q[0], w) + x_offset, clip(q[1], h)];
    draw_segment(canvas, p, q, colour);
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    fn k() -> Intrinsics {
        Intrinsics::new(100.0, 100.0, 64.0, 48.0)
    }

    /// Exact synthetic correspondences: the epipolar line of x_i under the true pose passes through
    /// x_j (to rounding: the distance is a few 1e-12 pixels on unit-scale numbers).
    #[test]
    fn epipolar_line_of_a_point_passes_through_its_match() {
        let pose = RelativePose::new(
            Rotation3::from_euler_angles(0.02, -0.05, 0.01),
            Vector3::new(0.1, 0.0, 1.0).normalize(),
        );
        let f = fundamental_j_i(&pose, &k(), &k());
        for p in [
            Vector3::new(0.5, -0.2, 6.0),
            Vector3::new(-1.0, 0.3, 9.0),
            Vector3::new(0.0, 0.8, 4.0),
        ] {
            let xi = k().pixel_from_camera(&p);
            let xj = k().pixel_from_camera(&(pose.rotation * p + pose.translation));
            let line = f * Vector3::new(xi.x, xi.y, 1.0);
            let dist = (line.x * xj.x + line.y * xj.y + line.z).abs() / line.xy().norm();
            assert!(dist < 1e-9, "distance {dist} px");
        }
    }

    #[test]
    fn inliers_are_green_outliers_red_and_inliers_win_where_they_cross() {
        let a = GrayImage::new(20, 10);
        let b = GrayImage::new(20, 10);
        // Match 0 (outlier) and match 1 (inlier) are the same horizontal line at y = 5.
        let record = MatchRecord {
            keypoints_i: vec![[2.0, 5.0], [2.0, 5.0], [4.0, 1.0]],
            keypoints_j: vec![[15.0, 5.0], [15.0, 5.0], [4.0, 8.0]],
            matches: vec![[0, 0], [1, 1], [2, 2]],
            inliers: vec![false, true, false],
        };
        let picture = draw_matches(&a, &b, &record, None);
        assert_eq!(picture.dimensions(), (40, 10));
        assert_eq!(*picture.get_pixel(20, 5), INLIER, "inliers are drawn last");
        // Match 2 runs from (4, 1) to (24, 8), 20 steps of (1, 0.35): step 4 is pixel (8, 2).
        assert_eq!(*picture.get_pixel(8, 2), OUTLIER);
        assert_eq!(
            *picture.get_pixel(10, 9),
            Rgb([0, 0, 0]),
            "background untouched"
        );
    }

    #[test]
    fn epipolar_lines_are_drawn_inside_both_frames_even_when_steep() {
        let a = GrayImage::new(30, 20);
        let b = GrayImage::new(30, 20);
        let record = MatchRecord {
            keypoints_i: vec![[10.0, 10.0]],
            keypoints_j: vec![[12.0, 10.0]],
            matches: vec![[0, 0]],
            inliers: vec![true],
        };
        // Pure sideways motion with the identity camera: lines are horizontal (y = const);
        // F^T x_j and F x_i are both the line y = 10.
        let pose = RelativePose::new(Rotation3::identity(), Vector3::new(1.0, 0.0, 0.0));
        let ident = Intrinsics::new(1.0, 1.0, 0.0, 0.0);
        let f = fundamental_j_i(&pose, &ident, &ident);
        let picture = draw_matches(&a, &b, &record, Some(&f));
        assert_eq!(
            *picture.get_pixel(0, 10),
            LINE_COLOURS[0],
            "left frame, far end"
        );
        assert_eq!(
            *picture.get_pixel(59, 10),
            LINE_COLOURS[0],
            "right frame, far end"
        );
        // A near-vertical line stays bounded: drawing it must not hang or panic.
        let mut canvas = RgbImage::new(30, 20);
        draw_line(
            &mut canvas,
            &Vector3::new(1.0, 1e-12, -15.0),
            0.0,
            [30, 20],
            INLIER,
        );
        assert_eq!(*canvas.get_pixel(15, 3), INLIER);
    }
}
