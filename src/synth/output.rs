//! Writers for a sequence folder in the layout of `../shared/data/kitti_odom_06_f000-050`:
//! `images/`, `depth/`, `dynamic/`, `poses.txt`, `calib.txt`, `times.txt`, `pairs_gap5-13.txt`,
//! `meta.json`, and the optional ffmpeg video. The text formats follow `../shared/data/README.md`
//! The text formats are `crate::dataset`'s writers (one writer per format); this module adds the
//! image encodings, the pair enumeration and `times.txt`.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

use image::codecs::jpeg::JpegEncoder;
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, ImageEncoder};

use super::SynthError;
use crate::dataset;
use crate::geometry::{Intrinsics, RelativePose};

/// Frame gaps of the pair file (the paper's KITTI protocol).
pub const PAIR_GAPS: std::ops::RangeInclusive<usize> = 5..=13;
/// Depth PNG unit: millimetres; values that do not fit (farther than ~65.5 m) are written as 0.
pub const DEPTH_UNITS_PER_M: f64 = 1000.0;

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SynthError + '_ {
    move |source| SynthError::Write {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes a file whole (creating parents).
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<(), SynthError> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(io_err(parent))?;
    }
    let mut f = std::fs::File::create(path).map_err(io_err(path))?;
    f.write_all(bytes).map_err(io_err(path))
}

/// `poses.txt`: camera-to-world per frame.
pub fn poses_text(w_from_c: &[RelativePose]) -> String {
    dataset::format_poses(w_from_c)
}

/// `calib.txt`: `fx fy cx cy width height`.
pub fn calib_text(k: &Intrinsics, width: usize, height: usize) -> String {
    dataset::format_calib(&dataset::Calibration {
        intrinsics: *k,
        width: width as u32,
        height: height as u32,
    })
}

/// `times.txt`: one timestamp (s) per line.
pub fn times_text(times: &[f64]) -> String {
    times.iter().fold(String::new(), |mut s, t| {
        let _ = writeln!(s, "{t:.9e}");
        s
    })
}

/// `pairs_gap5-13.txt`: every (i, i + g) with g in [`PAIR_GAPS`], `T_1_0 = inv(T_w_1) T_w_0`,
/// its rotation angle (deg) and translation length (m).
pub fn pairs_text(w_from_c: &[RelativePose], names: &[String]) -> String {
    let mut s = String::new();
    for i in 0..w_from_c.len() {
        for g in PAIR_GAPS {
            let j = i + g;
            if j >= w_from_c.len() {
                break;
            }
            let b_from_a = dataset::relative_pose_b_from_a(&w_from_c[i], &w_from_c[j]);
            s.push_str(&dataset::format_pair_line(
                &names[i], &names[j], g as u32, &b_from_a,
            ));
        }
    }
    s
}

fn png(
    bytes: &[u8],
    width: usize,
    height: usize,
    color: ExtendedColorType,
) -> Result<Vec<u8>, SynthError> {
    let mut buf = Vec::new();
    // Fast deflate: sequences are written often and read rarely.
    PngEncoder::new_with_quality(&mut buf, CompressionType::Fast, FilterType::Sub)
        .write_image(bytes, width as u32, height as u32, color)
        .map_err(|source| SynthError::Encode {
            what: "PNG",
            source,
        })?;
    Ok(buf)
}

/// Encodes an 8-bit gray image as PNG.
pub fn png_gray8(pixels: &[u8], width: usize, height: usize) -> Result<Vec<u8>, SynthError> {
    png(pixels, width, height, ExtendedColorType::L8)
}

/// Encodes a 16-bit gray image as PNG (the encoder takes native-endian samples).
pub fn png_gray16(pixels: &[u16], width: usize, height: usize) -> Result<Vec<u8>, SynthError> {
    let bytes: Vec<u8> = pixels.iter().flat_map(|v| v.to_ne_bytes()).collect();
    png(&bytes, width, height, ExtendedColorType::L16)
}

/// Encodes an 8-bit gray image as JPEG at `quality` (1..100).
pub fn jpeg_gray8(
    pixels: &[u8],
    width: usize,
    height: usize,
    quality: u8,
) -> Result<Vec<u8>, SynthError> {
    let mut buf = Vec::new();
    JpegEncoder::new_with_quality(&mut buf, quality.clamp(1, 100))
        .write_image(pixels, width as u32, height as u32, ExtendedColorType::L8)
        .map_err(|source| SynthError::Encode {
            what: "JPEG",
            source,
        })?;
    Ok(buf)
}

/// Depth in millimetres, 0 for sky and for depths that do not fit 16 bits.
pub fn depth_mm(depth_m: &[f32]) -> Vec<u16> {
    depth_m
        .iter()
        .map(|&z| {
            let mm = (z as f64 * DEPTH_UNITS_PER_M).round();
            if z > 0.0 && mm <= u16::MAX as f64 {
                mm as u16
            } else {
                0
            }
        })
        .collect()
}

/// Encodes the frames of `images/` into an H.264 video with ffmpeg (must be on PATH).
pub fn encode_video(dir: &Path, ext: &str, fps: f64, video: &Path) -> Result<(), SynthError> {
    let pattern: PathBuf = dir.join("images").join(format!("%06d.{ext}"));
    let out = Command::new("ffmpeg")
        .args(["-hide_banner", "-loglevel", "error", "-y", "-framerate"])
        .arg(format!("{fps}"))
        .arg("-i")
        .arg(&pattern)
        .args([
            "-c:v",
            "libx264",
            "-pix_fmt",
            "yuv420p",
            "-vf",
            "pad=ceil(iw/2)*2:ceil(ih/2)*2",
        ])
        .arg(video)
        .output()
        .map_err(|source| SynthError::Ffmpeg {
            detail: format!(
                "cannot run ffmpeg ({source}); install it, e.g. with scripts/provision.sh"
            ),
        })?;
    if !out.status.success() {
        return Err(SynthError::Ffmpeg {
            detail: String::from_utf8_lossy(&out.stderr).trim().to_string(),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_out_of_range_is_zero() {
        assert_eq!(
            depth_mm(&[0.0, 1.2344, 65.535, 70.0]),
            vec![0, 1234, 65535, 0]
        );
    }
}
