//! Dashcam degradations applied to a rendered frame, each with its own level, in camera order:
//! motion blur along the image motion (from depth and the pose change during the exposure),
//! exposure gain, vignetting, lens dirt and glare, sensor noise (shot + read), 8-bit
//! quantisation; JPEG compression happens when the image is written (`output`). Rolling shutter is
//! geometric and lives in the renderer. Noise comes from per-row ChaCha streams seeded by
//! (seed, frame, row), so output is identical for any thread count.

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::render::{Frame, View};
use crate::geometry::RelativePose;

/// Most taps along a blur segment.
const MAX_BLUR_TAPS: usize = 32;
/// Read noise as a fraction of the total noise level at mid-gray.
const READ_NOISE_SHARE: f64 = 0.4;
/// Number of dirt specks on the lens at full dirt level.
const DIRT_SPECKS: usize = 14;

/// Degradation levels; 0 disables each.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Degradations {
    /// Exposure time as a fraction of the frame interval (motion blur), 0..1.
    pub blur: f64,
    /// Rolling-shutter readout time as a fraction of the frame interval, 0..1 (0 = global).
    pub rolling_shutter: f64,
    /// Sensor noise standard deviation at mid-gray, intensity units (1 = full scale).
    pub noise: f64,
    /// JPEG quality 1..100; 0 writes lossless PNG.
    pub jpeg_quality: u8,
    /// Peak exposure change in stops (smooth auto-exposure drift per frame).
    pub exposure_stops: f64,
    /// Corner darkening at the image corners (fraction), 0..1.
    pub vignetting: f64,
    /// Lens dirt and glare strength, 0..1.
    pub dirt: f64,
}

impl Degradations {
    pub const NONE: Degradations = Degradations {
        blur: 0.0,
        rolling_shutter: 0.0,
        noise: 0.0,
        jpeg_quality: 0,
        exposure_stops: 0.0,
        vignetting: 0.0,
        dirt: 0.0,
    };

    /// All photometric degradations from one level in 0..1 (rolling shutter stays off: it changes
    /// the geometry and is asked for explicitly). Level 1 is a poor dashcam on a sunny day.
    pub fn from_level(level: f64) -> Degradations {
        let l = level.clamp(0.0, 1.0);
        Degradations {
            blur: 0.35 * l,
            rolling_shutter: 0.0,
            noise: 0.025 * l,
            jpeg_quality: if l > 0.0 {
                (95.0 - 60.0 * l).round() as u8
            } else {
                0
            },
            exposure_stops: 0.8 * l,
            vignetting: 0.45 * l,
            dirt: l,
        }
    }
}

/// What was applied to one frame (recorded in `meta.json`).
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct FrameDegradation {
    /// Mean length of the motion-blur segments over the image (px).
    pub blur_mean_px: f64,
    pub blur_max_px: f64,
    /// Multiplicative exposure gain of this frame.
    pub exposure_gain: f64,
    pub noise_sigma: f64,
    pub vignetting: f64,
    pub dirt: f64,
    pub jpeg_quality: u8,
    /// Readout time of the whole frame (s).
    pub rolling_shutter_s: f64,
}

/// Static lens dirt, the same for every frame of a sequence.
#[derive(Debug, Clone)]
pub struct Lens {
    /// Per pixel: transmission loss (0 = clean) and glow under glare.
    dirt: Vec<f32>,
    glare: Vec<f32>,
}

impl Lens {
    pub fn new(view: &View, level: f64, seed: u64) -> Lens {
        let (w, h) = (view.width, view.height);
        let mut dirt = vec![0.0f32; w * h];
        let mut glare = vec![0.0f32; w * h];
        if level <= 0.0 {
            return Lens { dirt, glare };
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x1e45_d127);
        let diag = ((w * w + h * h) as f64).sqrt();
        let specks: Vec<(f64, f64, f64, f64)> = (0..DIRT_SPECKS)
            .map(|_| {
                (
                    rng.gen_range(0.0..w as f64),
                    rng.gen_range(0.0..h as f64),
                    rng.gen_range(0.01..0.05) * diag,
                    rng.gen_range(0.08..0.3),
                )
            })
            .collect();
        // Glare source above the image (the sun), slightly off-centre.
        let (gx, gy) = (rng.gen_range(0.2..0.8) * w as f64, -0.25 * h as f64);
        for y in 0..h {
            for x in 0..w {
                let (xf, yf) = (x as f64, y as f64);
                let mut d = 0.0;
                for &(sx, sy, r, a) in &specks {
                    let q = ((xf - sx).powi(2) + (yf - sy).powi(2)) / (r * r);
                    d += a * (-q).exp();
                }
                let g = (-((xf - gx).powi(2) + (yf - gy).powi(2)) / (0.5 * diag).powi(2)).exp();
                dirt[y * w + x] = (level * d).min(0.9) as f32;
                glare[y * w + x] = (level * (0.18 * g + 0.5 * d * g)) as f32;
            }
        }
        Lens { dirt, glare }
    }
}

/// Exposure gain of frame `k`: a smooth drift of up to `stops` stops, phase from the seed.
pub fn exposure_gain(stops: f64, k: usize, seed: u64) -> f64 {
    let ph = (seed % 1000) as f64 * 0.001 * std::f64::consts::TAU;
    let kf = k as f64;
    let x = 0.6 * (0.23 * kf + ph).sin() + 0.4 * (0.071 * kf + 2.0 * ph).sin();
    2f64.powf(stops * x)
}

fn bilinear(img: &[f32], w: usize, h: usize, x: f64, y: f64) -> f64 {
    let x = x.clamp(0.0, (w - 1) as f64);
    let y = y.clamp(0.0, (h - 1) as f64);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (ax, ay) = (x - x0 as f64, y - y0 as f64);
    let at = |xx: usize, yy: usize| img[yy * w + xx] as f64;
    let top = at(x0, y0) * (1.0 - ax) + at(x1, y0) * ax;
    let bottom = at(x0, y1) * (1.0 - ax) + at(x1, y1) * ax;
    top * (1.0 - ay) + bottom * ay
}

/// Motion blur: each pixel averages the sharp image along the segment its scene point sweeps
/// between the exposure start and end poses (`T_c(τ)_c` as `start_from_now`, `end_from_now`).
/// Independently moving vehicles are blurred by the camera motion only. Returns (mean, max)
/// segment length in pixels.
pub fn motion_blur(
    frame: &mut Frame,
    view: &View,
    start_from_now: &RelativePose,
    end_from_now: &RelativePose,
) -> (f64, f64) {
    let (w, h) = (view.width, view.height);
    let k = view.k;
    let sharp = frame.intensity.clone();
    let depth = &frame.depth;
    let project = |t: &RelativePose, x: &Vector3<f64>, at_infinity: bool| {
        let q = if at_infinity {
            t.rotation * x
        } else {
            t.rotation * x + t.translation
        };
        if q.z <= 1e-6 {
            None
        } else {
            Some(k.pixel_from_camera(&q))
        }
    };
    let rows: Vec<(Vec<f32>, f64, f64)> = (0..h)
        .into_par_iter()
        .map(|y| {
            let mut row = vec![0.0f32; w];
            let (mut sum, mut max) = (0.0f64, 0.0f64);
            for (x, out) in row.iter_mut().enumerate() {
                let z = depth[y * w + x] as f64;
                let ray = Vector3::new((x as f64 - k.cx) / k.fx, (y as f64 - k.cy) / k.fy, 1.0);
                let (p, inf) = if z > 0.0 {
                    (ray * z, false)
                } else {
                    (ray, true)
                };
                let (Some(a), Some(b)) = (
                    project(start_from_now, &p, inf),
                    project(end_from_now, &p, inf),
                ) else {
                    *out = sharp[y * w + x];
                    continue;
                };
                let len = (b - a).norm();
                sum += len;
                max = max.max(len);
                let taps = ((len.ceil() as usize) + 1).clamp(1, MAX_BLUR_TAPS);
                if taps == 1 {
                    *out = sharp[y * w + x];
                    continue;
                }
                let mut acc = 0.0;
                for i in 0..taps {
                    let f = i as f64 / (taps - 1) as f64;
                    acc += bilinear(&sharp, w, h, a.x + (b.x - a.x) * f, a.y + (b.y - a.y) * f);
                }
                *out = (acc / taps as f64) as f32;
            }
            (row, sum, max)
        })
        .collect();
    let (mut sum, mut max) = (0.0, 0.0f64);
    for (y, (row, s, m)) in rows.into_iter().enumerate() {
        frame.intensity[y * w..(y + 1) * w].copy_from_slice(&row);
        sum += s;
        max = max.max(m);
    }
    (sum / (w * h) as f64, max)
}

/// Exposure, vignetting, lens dirt/glare, noise and 8-bit quantisation of a frame.
pub fn photometric(
    frame: &Frame,
    view: &View,
    d: &Degradations,
    gain: f64,
    lens: &Lens,
    seed: u64,
    k: usize,
) -> Vec<u8> {
    let (w, h) = (view.width, view.height);
    let (cx, cy) = (0.5 * (w as f64 - 1.0), 0.5 * (h as f64 - 1.0));
    let r2_max = cx * cx + cy * cy;
    let mut out = vec![0u8; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let mut rng = ChaCha8Rng::seed_from_u64(
            seed ^ ((k as u64) << 24) ^ (y as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15),
        );
        for (x, px) in row.iter_mut().enumerate() {
            let i = y * w + x;
            let mut v = frame.intensity[i] as f64 * gain;
            if d.vignetting > 0.0 {
                let r2 = ((x as f64 - cx).powi(2) + (y as f64 - cy).powi(2)) / r2_max;
                v *= 1.0 - d.vignetting * r2 * (2.0 - r2);
            }
            if d.dirt > 0.0 {
                v = v * (1.0 - lens.dirt[i] as f64) + lens.glare[i] as f64;
            }
            if d.noise > 0.0 {
                // Shot noise grows with the signal, read noise is constant; both Gaussian.
                let var = d.noise
                    * d.noise
                    * (READ_NOISE_SHARE + (1.0 - READ_NOISE_SHARE) * (v.max(0.0) / 0.5));
                let (u1, u2): (f64, f64) = (rng.gen_range(f64::EPSILON..1.0), rng.gen());
                let g = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
                v += var.sqrt() * g;
            }
            *px = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn level_zero_is_no_degradation() {
        assert_eq!(Degradations::from_level(0.0), Degradations::NONE);
        let d = Degradations::from_level(1.0);
        assert!(d.blur > 0.0 && d.noise > 0.0 && d.jpeg_quality > 0 && d.dirt > 0.0);
    }

    #[test]
    fn exposure_gain_stays_within_its_stops() {
        for k in 0..200 {
            let g = exposure_gain(0.5, k, 3);
            assert!((2f64.powf(-0.5) - 1e-12..=2f64.powf(0.5) + 1e-12).contains(&g));
        }
        assert_eq!(exposure_gain(0.0, 17, 3), 1.0);
    }
}
