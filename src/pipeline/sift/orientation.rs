//! Dominant gradient orientations around a keypoint (Lowe 2004, §5): a 36-bin histogram of
//! Gaussian-weighted gradient magnitudes, smoothed, every local peak within 80 % of the highest
//! one becomes an orientation (parabolic interpolation between bins). OpenCV's constants
//! (`calcOrientationHist`); reads the precomputed gradient maps, allocates nothing.

use super::pyramid::Plane;

pub const BINS: usize = 36;
/// Window radius in keypoint sigmas (OpenCV `SIFT_ORI_RADIUS` = 3 · 1.5).
const RADIUS_SIGMAS: f32 = 3.0 * 1.5;
/// Weighting Gaussian in keypoint sigmas (OpenCV `SIFT_ORI_SIG_FCTR`).
const WEIGHT_SIGMAS: f32 = 1.5;
/// Peaks at least this fraction of the maximum spawn a keypoint (OpenCV `SIFT_ORI_PEAK_RATIO`).
const PEAK_RATIO: f32 = 0.8;
/// Largest window radius in pixels; a keypoint blur of 1.6·2^(3.5/3) gives 16, so 63 only bites
/// for non-default layer counts, where it caps the work per keypoint.
pub const MAX_RADIUS: usize = 63;
/// A 36-bin circular histogram has at most 18 strict local maxima.
pub const MAX_PEAKS: usize = BINS / 2;

/// Orientations (turns, y up, OpenCV's internal convention) of the keypoint at integer (cx, cy)
/// with blur `sigma` (octave pixels). Writes them to `out`, returns how many.
pub fn orientations(
    magnitude: &Plane,
    orientation: &Plane,
    cx: usize,
    cy: usize,
    sigma: f32,
    out: &mut [f32; MAX_PEAKS],
) -> usize {
    let radius = ((RADIUS_SIGMAS * sigma).round() as usize).min(MAX_RADIUS);
    let weight_sigma = WEIGHT_SIGMAS * sigma;
    let scale = -1.0 / (2.0 * weight_sigma * weight_sigma);
    let mut gauss = [0f32; MAX_RADIUS + 1];
    for (t, g) in gauss.iter_mut().enumerate().take(radius + 1) {
        *g = ((t * t) as f32 * scale).exp();
    }
    let (w, h) = (magnitude.width, magnitude.height);
    let mut raw = [0f32; BINS];
    let (x0, x1) = (cx.saturating_sub(radius), (cx + radius).min(w - 1));
    let (y0, y1) = (cy.saturating_sub(radius), (cy + radius).min(h - 1));
    for y in y0..=y1 {
        let wy = gauss[y.abs_diff(cy)];
        let (mags, oris) = (&magnitude.row(y)[x0..=x1], &orientation.row(y)[x0..=x1]);
        for (i, (&m, &o)) in mags.iter().zip(oris).enumerate() {
            let bin = ((BINS as f32 * o + 0.5) as usize) % BINS;
            raw[bin] += wy * gauss[(x0 + i).abs_diff(cx)] * m;
        }
    }
    let at = |i: isize| raw[i.rem_euclid(BINS as isize) as usize];
    let mut hist = [0f32; BINS];
    for (i, v) in hist.iter_mut().enumerate() {
        let i = i as isize;
        *v = (at(i - 2) + at(i + 2)) * (1.0 / 16.0)
            + (at(i - 1) + at(i + 1)) * (4.0 / 16.0)
            + at(i) * (6.0 / 16.0);
    }
    let max = hist.iter().copied().fold(0f32, f32::max);
    if max <= 0.0 {
        return 0;
    }
    let threshold = max * PEAK_RATIO;
    let mut count = 0;
    for j in 0..BINS {
        let (l, c, r) = (hist[(j + BINS - 1) % BINS], hist[j], hist[(j + 1) % BINS]);
        if c > l && c > r && c >= threshold && count < MAX_PEAKS {
            let bin = j as f32 + 0.5 * (l - r) / (l - 2.0 * c + r);
            out[count] = (bin / BINS as f32).rem_euclid(1.0);
            count += 1;
        }
    }
    count
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_uniform_gradient_gives_its_direction() {
        let (w, h) = (41, 41);
        let mut mag = Plane::default();
        let mut ori = Plane::default();
        mag.resize(w, h);
        ori.resize(w, h);
        mag.data.fill(1.0);
        // 0.3 turns sits between bins 10 and 11 (10.8): interpolation must land close to it.
        ori.data.fill(0.3);
        let mut out = [0f32; MAX_PEAKS];
        let n = orientations(&mag, &ori, 20, 20, 2.0, &mut out);
        assert_eq!(n, 1);
        // Parabolic fit over a single filled bin smoothed by [1,4,6,4,1]: exact at bin centres,
        // within a quarter bin elsewhere.
        assert!((out[0] - 11.0 / 36.0).abs() < 0.25 / 36.0, "{}", out[0]);
    }

    #[test]
    fn two_equal_directions_give_two_orientations() {
        let (w, h) = (41, 41);
        let mut mag = Plane::default();
        let mut ori = Plane::default();
        mag.resize(w, h);
        ori.resize(w, h);
        mag.data.fill(1.0);
        for (i, o) in ori.data.iter_mut().enumerate() {
            *o = if i % 2 == 0 { 0.0 } else { 0.5 };
        }
        let mut out = [0f32; MAX_PEAKS];
        assert_eq!(orientations(&mag, &ori, 20, 20, 2.0, &mut out), 2);
        let mut got = [out[0], out[1]];
        got.sort_by(f32::total_cmp);
        assert!(
            got[0].abs() < 1e-4 && (got[1] - 0.5).abs() < 1e-4,
            "{got:?}"
        );
    }
}
