//! The 128-D SIFT descriptor (Lowe 2004, §6): gradients in a window rotated to the keypoint's
//! orientation, Gaussian-weighted, trilinearly spread over 4×4 spatial cells × 8 orientation bins,
//! clamped at 0.2 and renormalised (OpenCV `calcSIFTDescriptor` layout and constants). Output is
//! unit-L2; RootSIFT (Arandjelović & Zisserman 2012: L1-normalise, square root) is unit-L2 too,
//! so the matcher's `2 - 2·dot` distance holds for both.

use super::pyramid::Plane;

/// Spatial cells per side (OpenCV `SIFT_DESCR_WIDTH`).
pub const WIDTH: usize = 4;
/// Orientation bins per cell (OpenCV `SIFT_DESCR_HIST_BINS`).
pub const BINS: usize = 8;
pub const DIM: usize = WIDTH * WIDTH * BINS;
/// Cell side in keypoint sigmas (OpenCV `SIFT_DESCR_SCL_FCTR`).
const CELL_SIGMAS: f32 = 3.0;
/// Clamp of each normalised entry (OpenCV `SIFT_DESCR_MAG_THR`).
const MAGNITUDE_CLAMP: f32 = 0.2;
/// Largest window radius in pixels: √2·(WIDTH+1)/2·3·σ is 38 for the largest default keypoint
/// blur (1.6·2^(3.5/3)); 127 only caps non-default layer counts.
const MAX_RADIUS: usize = 127;
/// Histogram with one guard cell on each spatial side and two wrap bins in orientation.
const HIST_LEN: usize = (WIDTH + 2) * (WIDTH + 2) * (BINS + 2);

/// Where a descriptor is taken, in octave pixels.
#[derive(Debug, Clone, Copy)]
pub struct Patch {
    /// Sub-pixel centre.
    pub x: f32,
    pub y: f32,
    /// Keypoint blur; a cell is `3·sigma` wide.
    pub sigma: f32,
    /// Orientation in turns, y up.
    pub angle: f32,
}

/// Writes the descriptor of `patch`, read from the gradient maps of its layer, into `out`
/// (`DIM` floats).
pub fn describe(
    magnitude: &Plane,
    orientation: &Plane,
    patch: Patch,
    root_sift: bool,
    out: &mut [f32],
) {
    let Patch { x, y, sigma, angle } = patch;
    let d = WIDTH as f32;
    let cell = CELL_SIGMAS * sigma;
    let (w, h) = (magnitude.width, magnitude.height);
    let diagonal = ((w * w + h * h) as f32).sqrt();
    let radius = (cell * std::f32::consts::SQRT_2 * (d + 1.0) * 0.5)
        .round()
        .min(diagonal)
        .min(MAX_RADIUS as f32) as isize;
    let (cx, cy) = (x.round() as isize, y.round() as isize);
    let (fx, fy) = (x - cx as f32, y - cy as f32);
    let (sin_t, cos_t) = (angle * std::f32::consts::TAU).sin_cos();
    let (cos_t, sin_t) = (cos_t / cell, sin_t / cell);
    // The weight exp(-(c_rot² + r_rot²)/(d²/2)) only depends on the unrotated distance, so it
    // factors into one table per axis, offset by the sub-pixel position.
    let scale = -1.0 / (0.5 * d * d * cell * cell);
    let mut wx = [0f32; 2 * MAX_RADIUS + 1];
    let mut wy = [0f32; 2 * MAX_RADIUS + 1];
    for k in 0..(2 * radius + 1) as usize {
        let t = k as f32 - radius as f32;
        wx[k] = ((t - fx) * (t - fx) * scale).exp();
        wy[k] = ((t - fy) * (t - fy) * scale).exp();
    }
    let mut hist = [0f32; HIST_LEN];
    let row_stride = (WIDTH + 2) * (BINS + 2);
    let half = d / 2.0 - 0.5;
    // Pixels of the one-pixel border carry magnitude 0; clipping to the plane is enough.
    let x_lo = (cx - radius).max(0);
    let x_hi = (cx + radius).min(w as isize - 1);
    let y_lo = (cy - radius).max(0);
    let y_hi = (cy + radius).min(h as isize - 1);
    // Inside the window means |c_rot|, |r_rot| < (d + 1)/2 cells: per row, two slabs in j whose
    // intersection is an interval. Looping over it (widened by a pixel against rounding, the exact
    // test stays in the loop) skips the half of the bounding square that lies outside.
    let limit = (d + 1.0) / 2.0;
    let slab = |a: f32, b: f32| -> (f32, f32) {
        // Solutions of |a·dj + b| < limit.
        if a.abs() < 1e-12 {
            return if b.abs() < limit {
                (f32::NEG_INFINITY, f32::INFINITY)
            } else {
                (1.0, -1.0)
            };
        }
        let (p, q) = ((-limit - b) / a, (limit - b) / a);
        (p.min(q), p.max(q))
    };
    for r in y_lo..=y_hi {
        let i = r - cy;
        let di = i as f32 - fy;
        let weight_row = wy[(i + radius) as usize];
        let (mags, oris) = (magnitude.row(r as usize), orientation.row(r as usize));
        let (c_lo, c_hi) = slab(cos_t, -di * sin_t);
        let (r_lo, r_hi) = slab(sin_t, di * cos_t);
        let (lo, hi) = (c_lo.max(r_lo) + fx, c_hi.min(r_hi) + fx);
        if lo > hi {
            continue;
        }
        let j_lo = (lo.max(-(radius as f32)) as isize - 1).max(x_lo - cx);
        let j_hi = (hi.min(radius as f32) as isize + 1).min(x_hi - cx);
        for c in cx + j_lo..=cx + j_hi {
            let j = c - cx;
            let dj = j as f32 - fx;
            let c_rot = dj * cos_t - di * sin_t;
            let r_rot = dj * sin_t + di * cos_t;
            let rbin = r_rot + half;
            let cbin = c_rot + half;
            let inside = rbin > -1.0 && rbin < d && cbin > -1.0 && cbin < d;
            if !inside {
                continue;
            }
            let m = mags[c as usize] * weight_row * wx[(j + radius) as usize];
            let obin = (oris[c as usize] - angle) * BINS as f32;
            // Offsets keep the truncations on positive numbers, where `as` is floor; the `min`
            // catches `rbin + 1` rounding up to `d + 1` in f32 when rbin is just below d.
            let last = WIDTH as isize - 1;
            let r0 = ((rbin + 1.0) as isize - 1).min(last);
            let c0 = ((cbin + 1.0) as isize - 1).min(last);
            let o0 = (obin + BINS as f32) as isize - BINS as isize;
            let (rf, cf, of) = (rbin - r0 as f32, cbin - c0 as f32, obin - o0 as f32);
            let o0 = o0.rem_euclid(BINS as isize) as usize;
            let v_r1 = m * rf;
            let v_r0 = m - v_r1;
            let v_rc11 = v_r1 * cf;
            let v_rc10 = v_r1 - v_rc11;
            let v_rc01 = v_r0 * cf;
            let v_rc00 = v_r0 - v_rc01;
            let idx = ((r0 + 1) as usize * (WIDTH + 2) + (c0 + 1) as usize) * (BINS + 2) + o0;
            for (base, v) in [
                (idx, v_rc00),
                (idx + BINS + 2, v_rc01),
                (idx + row_stride, v_rc10),
                (idx + row_stride + BINS + 2, v_rc11),
            ] {
                let v1 = v * of;
                hist[base] += v - v1;
                hist[base + 1] += v1;
            }
        }
    }
    for i in 0..WIDTH {
        for j in 0..WIDTH {
            let idx = ((i + 1) * (WIDTH + 2) + (j + 1)) * (BINS + 2);
            hist[idx] += hist[idx + BINS];
            hist[idx + 1] += hist[idx + BINS + 1];
            out[(i * WIDTH + j) * BINS..(i * WIDTH + j + 1) * BINS]
                .copy_from_slice(&hist[idx..idx + BINS]);
        }
    }
    normalize(&mut out[..DIM], root_sift);
}

/// Clamp-and-renormalise, then unit L2 (SIFT) or L1 + square root (RootSIFT, unit L2 as well).
/// An all-zero descriptor (flat patch) stays zero: it matches nothing instead of everything.
pub fn normalize(v: &mut [f32], root_sift: bool) {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm <= f32::MIN_POSITIVE {
        return;
    }
    let clamp = norm * MAGNITUDE_CLAMP;
    // Histogram bins are sums of non-negative weights, but rounding can leave a bin at -1e-9;
    // RootSIFT's square root would turn that into NaN (seen on 3 of 2,960 synthetic frames).
    v.iter_mut().for_each(|x| *x = x.clamp(0.0, clamp));
    if root_sift {
        let l1 = v.iter().sum::<f32>();
        v.iter_mut().for_each(|x| *x = (*x / l1).sqrt());
    } else {
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.iter_mut().for_each(|x| *x /= norm);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rounding_negative_bin_does_not_make_nan() {
        let mut v = [0.1f32; DIM];
        v[7] = -1e-9;
        normalize(&mut v, true);
        assert!(v.iter().all(|x| x.is_finite() && *x >= 0.0), "{v:?}");
    }

    #[test]
    fn both_normalisations_give_unit_vectors() {
        let raw: Vec<f32> = (0..DIM).map(|i| ((i * 37) % 11) as f32).collect();
        for root in [false, true] {
            let mut v = raw.clone();
            normalize(&mut v, root);
            let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            assert!((norm - 1.0).abs() < 1e-5, "root={root}: {norm}");
            assert!(v.iter().all(|&x| x >= 0.0));
        }
        let mut zero = vec![0f32; DIM];
        normalize(&mut zero, true);
        assert!(zero.iter().all(|&x| x == 0.0));
    }

    #[test]
    fn clamp_limits_a_dominant_entry() {
        // Spike 1 among 0.1s: the spike is clamped to 0.2·|v| before renormalising, so its ratio
        // to the others drops from 10 to 0.2·|v|/0.1.
        let mut v = vec![0.1f32; DIM];
        v[5] = 1.0;
        let norm = (1.0f32 + (DIM - 1) as f32 * 0.01).sqrt();
        normalize(&mut v, false);
        let want = 0.2 * norm / 0.1;
        assert!(
            (v[5] / v[0] - want).abs() < 1e-4,
            "{} vs {want}",
            v[5] / v[0]
        );
    }
}
