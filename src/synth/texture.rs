//! Procedural and photo textures: surface intensity as a function of surface coordinates in
//! metres and the pixel footprint there (m), so every pattern is prefiltered: noise octaves finer
//! than the footprint fade to their mean and pattern edges are box-filtered over the footprint.
//! That keeps features stable from frame to frame without heavy supersampling.
//!
//! All functions are pure (hash-based lattice noise, no state), hence deterministic and safe to
//! call from any thread. Photo textures (`--texture-dir`) are gray mip pyramids sampled
//! bilinearly; they add real-image statistics to facades, billboards and the ground.

use std::path::Path;

use super::SynthError;

/// Footprint-to-wavelength ratio at which a noise octave starts to fade (Nyquist with margin).
const OCTAVE_FADE_START: f64 = 0.35;
/// Footprint-to-wavelength ratio at which a noise octave is gone.
const OCTAVE_FADE_END: f64 = 0.7;
/// Photo textures: side of the square crop mapped to one metre of surface (photo pixels).
const PHOTO_PX_PER_M: f64 = 40.0;
/// Photo textures are decimated to at most this many mip levels.
const PHOTO_MIP_LEVELS: usize = 6;
/// Largest photo side kept (px); larger photos are box-downsampled first.
const PHOTO_MAX_SIDE: u32 = 1600;

/// 32-bit lattice hash: multiply-combine, then one xorshift-multiply-xorshift round (cheap; the
/// textures need decorrelated lattice values, not cryptographic quality).
#[inline]
pub fn hash3(x: i32, y: i32, seed: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343) ^ (y as u32).wrapping_mul(0xd816_3841) ^ seed;
    h ^= h >> 16;
    h = h.wrapping_mul(0x7feb_352d);
    h ^= h >> 15;
    h
}

/// Uniform in [0, 1) from a lattice point.
#[inline]
pub fn hash01(x: i32, y: i32, seed: u32) -> f64 {
    (hash3(x, y, seed) >> 8) as f64 * (1.0 / 16_777_216.0)
}

/// `floor` without a libm call (the baseline x86-64 target has no SSE4.1 rounding); exact for
/// |x| < 2^31, which texture coordinates in metres always are.
#[inline]
fn floor_i32(x: f64) -> i32 {
    let i = x as i32;
    i - i32::from((i as f64) > x)
}

#[inline]
fn smooth(t: f64) -> f64 {
    t * t * (3.0 - 2.0 * t)
}

/// Smooth value noise in [0, 1), lattice spacing 1.
#[inline]
pub fn value_noise(x: f64, y: f64, seed: u32) -> f64 {
    let (ix, iy) = (floor_i32(x), floor_i32(y));
    let (tx, ty) = (smooth(x - ix as f64), smooth(y - iy as f64));
    let a = hash01(ix, iy, seed);
    let b = hash01(ix.wrapping_add(1), iy, seed);
    let c = hash01(ix, iy.wrapping_add(1), seed);
    let d = hash01(ix.wrapping_add(1), iy.wrapping_add(1), seed);
    let top = a + (b - a) * tx;
    let bottom = c + (d - c) * tx;
    top + (bottom - top) * ty
}

/// Weight of a feature of size `wavelength` (m) seen with pixel footprint `fp` (m).
#[inline]
fn detail_weight(wavelength: f64, fp: f64) -> f64 {
    let r = fp / wavelength;
    1.0 - ((r - OCTAVE_FADE_START) / (OCTAVE_FADE_END - OCTAVE_FADE_START)).clamp(0.0, 1.0)
}

/// Fractal value noise, zero mean, amplitude ~±0.5, octaves from `wavelength` (m) down by halves,
/// each faded out when the footprint `fp` (m) cannot resolve it.
pub fn fbm(u: f64, v: f64, wavelength: f64, octaves: u32, fp: f64, seed: u32) -> f64 {
    let mut sum = 0.0;
    let mut amp = 0.5;
    let mut freq = 1.0 / wavelength;
    for o in 0..octaves {
        let w = detail_weight(1.0 / freq, fp);
        if w <= 0.0 {
            break;
        }
        sum += amp * w * (value_noise(u * freq, v * freq, seed.wrapping_add(o * 7919)) - 0.5);
        amp *= 0.55;
        freq *= 2.0;
    }
    sum
}

/// Box-filtered step: 0 below `edge`, 1 above, blended over the footprint `fp`.
#[inline]
pub fn filtered_step(edge: f64, x: f64, fp: f64) -> f64 {
    let w = fp.max(1e-6);
    ((x - edge) / w + 0.5).clamp(0.0, 1.0)
}

/// Box-filtered band `[lo, hi]` of a coordinate.
#[inline]
pub fn filtered_band(lo: f64, hi: f64, x: f64, fp: f64) -> f64 {
    filtered_step(lo, x, fp) - filtered_step(hi, x, fp)
}

/// Coverage in [0, 1] of the "line" part of a periodic pattern: lines of width `line` (m) every
/// `period` (m), box-filtered over `fp`; fades to the mean coverage when the period is unresolved.
#[inline]
pub fn periodic_lines(x: f64, period: f64, line: f64, fp: f64) -> f64 {
    let mean = line / period;
    let w = detail_weight(period, fp);
    if w <= 0.0 {
        return mean;
    }
    // Distance to the nearest line centre.
    let p = x / period;
    let d = (p - p.round()).abs() * period;
    let cover = 1.0 - filtered_step(0.5 * line, d, fp);
    mean + (cover - mean) * w
}

/// Gray photo mip pyramid (level 0 full size), values in [0, 1].
#[derive(Debug, Clone)]
pub struct Photo {
    levels: Vec<(u32, u32, Vec<f32>)>,
}

impl Photo {
    fn from_gray(width: u32, height: u32, pixels: Vec<f32>) -> Photo {
        let mut levels = vec![(width, height, pixels)];
        while levels.len() < PHOTO_MIP_LEVELS {
            let (w, h, px) = &levels[levels.len() - 1];
            if *w < 8 || *h < 8 {
                break;
            }
            let (nw, nh) = (w / 2, h / 2);
            let mut next = Vec::with_capacity((nw * nh) as usize);
            for y in 0..nh {
                for x in 0..nw {
                    let i = (2 * y * w + 2 * x) as usize;
                    let wi = *w as usize;
                    next.push(0.25 * (px[i] + px[i + 1] + px[i + wi] + px[i + wi + 1]));
                }
            }
            levels.push((nw, nh, next));
        }
        Photo { levels }
    }

    /// Intensity at surface point (u, v) in metres with footprint `fp` (m), tiled by mirroring.
    pub fn sample(&self, u: f64, v: f64, fp: f64) -> f64 {
        let px_fp = (fp * PHOTO_PX_PER_M).max(1.0);
        let level = (px_fp.log2().floor() as usize).min(self.levels.len() - 1);
        let (w, h, px) = &self.levels[level];
        let scale = PHOTO_PX_PER_M / (1u32 << level) as f64;
        let mirror = |x: f64, n: u32| -> f64 {
            let period = 2.0 * (n as f64 - 1.0);
            let m = x.rem_euclid(period);
            if m > n as f64 - 1.0 {
                period - m
            } else {
                m
            }
        };
        let x = mirror(u * scale, *w);
        let y = mirror(v * scale, *h);
        let (x0, y0) = (x.floor() as u32, y.floor() as u32);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (ax, ay) = (x - x0 as f64, y - y0 as f64);
        let at = |xx: u32, yy: u32| px[(yy * w + xx) as usize] as f64;
        let top = at(x0, y0) * (1.0 - ax) + at(x1, y0) * ax;
        let bottom = at(x0, y1) * (1.0 - ax) + at(x1, y1) * ax;
        top * (1.0 - ay) + bottom * ay
    }
}

/// Loads every `.png`/`.jpg`/`.jpeg` of a folder (sorted by name, so the choice is deterministic)
/// as a gray photo texture.
pub fn load_photos(dir: &Path) -> Result<Vec<Photo>, SynthError> {
    let io = |source| SynthError::TextureDir {
        dir: dir.to_path_buf(),
        source,
    };
    let mut names: Vec<_> = std::fs::read_dir(dir)
        .map_err(io)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
        })
        .collect();
    names.sort();
    if names.is_empty() {
        return Err(SynthError::NoTextures {
            dir: dir.to_path_buf(),
        });
    }
    let mut photos = Vec::with_capacity(names.len());
    for path in names {
        let img = image::open(&path).map_err(|source| SynthError::TextureImage {
            path: path.clone(),
            source,
        })?;
        let img = if img.width().max(img.height()) > PHOTO_MAX_SIDE {
            img.resize(
                PHOTO_MAX_SIDE,
                PHOTO_MAX_SIDE,
                image::imageops::FilterType::Triangle,
            )
        } else {
            img
        };
        let gray = img.to_luma8();
        let (w, h) = gray.dimensions();
        if w < 8 || h < 8 {
            continue;
        }
        let px = gray
            .into_raw()
            .into_iter()
            .map(|v| v as f32 / 255.0)
            .collect();
        photos.push(Photo::from_gray(w, h, px));
    }
    if photos.is_empty() {
        return Err(SynthError::NoTextures {
            dir: dir.to_path_buf(),
        });
    }
    Ok(photos)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_deterministic_and_bounded() {
        for i in 0..1000 {
            let (x, y) = (i as f64 * 0.37, i as f64 * -0.53);
            let n = value_noise(x, y, 9);
            assert!((0.0..1.0).contains(&n));
            assert_eq!(n, value_noise(x, y, 9));
        }
    }

    #[test]
    fn unresolved_octaves_fade_to_the_mean() {
        // A footprint far larger than the base wavelength leaves no detail.
        assert_eq!(fbm(1.3, 2.7, 0.5, 5, 10.0, 3), 0.0);
        assert!((periodic_lines(0.0, 1.0, 0.1, 50.0) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn photo_sampling_mirrors_inside_the_image() {
        let p = Photo::from_gray(16, 16, (0..256).map(|i| i as f32 / 255.0).collect());
        for k in -50..50 {
            let v = p.sample(k as f64 * 0.173, k as f64 * -0.41, 0.001);
            assert!((0.0..=1.0).contains(&v));
        }
    }
}
