//! Scale-space extrema of the DoG stack (Lowe 2004, §3–4): 26-neighbour extrema above a cheap
//! threshold, refined to sub-pixel and sub-scale by Newton steps on the quadratic fit, then
//! rejected when their contrast is low or they sit on an edge (Hessian ratio). Constants and
//! scaling are OpenCV's (`adjustLocalExtrema`), so thresholds mean the same thing.

use super::pyramid::{Octave, Plane};

/// Pixels of each octave ignored at the border (OpenCV `SIFT_IMG_BORDER`).
pub const BORDER: usize = 5;
/// Newton steps before a candidate that keeps moving is dropped (OpenCV `SIFT_MAX_INTERP_STEPS`).
const MAX_INTERP_STEPS: usize = 5;
/// A step larger than this means a singular fit; the candidate is dropped (OpenCV's INT_MAX/3).
const MAX_OFFSET: f32 = (i32::MAX / 3) as f32;
/// Intensities are in [0, 255]; contrast thresholds are stated for [0, 1].
const IMAGE_SCALE: f32 = 1.0 / 255.0;

/// Thresholds of the detector, in OpenCV's units.
#[derive(Debug, Clone, Copy)]
pub struct DetectParams {
    /// Layers per octave (OpenCV `nOctaveLayers`).
    pub layers: usize,
    /// Minimum |DoG| of the refined extremum times `layers`, intensities in [0, 1].
    pub contrast_threshold: f32,
    /// Largest ratio of principal curvatures kept (Lowe's r).
    pub edge_threshold: f32,
    /// Blur of layer 0 of every octave.
    pub sigma: f32,
}

impl DetectParams {
    /// OpenCV's pre-filter on raw DoG values before any refinement: `floor(0.5·c/layers·255)`.
    pub fn prefilter(&self) -> f32 {
        (0.5 * self.contrast_threshold / self.layers as f32 * 255.0).floor()
    }
}

/// A refined extremum in octave coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Extremum {
    /// Integer position and layer the refinement converged to (gradient maps are read here).
    pub col: usize,
    pub row: usize,
    pub layer: usize,
    /// Sub-pixel position in octave pixels.
    pub x: f32,
    pub y: f32,
    /// Blur in octave pixels: `σ₀·2^((layer + ξ)/layers)`.
    pub sigma: f32,
    /// |interpolated DoG|, intensities in [0, 1].
    pub response: f32,
}

/// Is `v = dog[1](x, y)` ≥ (or ≤, for minima) all 26 neighbours? (OpenCV's non-strict test.)
#[inline]
fn is_extremum(prev: &Plane, cur: &Plane, next: &Plane, x: usize, y: usize, v: f32) -> bool {
    let w = cur.width;
    let planes = [prev, cur, next];
    if v > 0.0 {
        planes.iter().all(|p| {
            (y - 1..=y + 1).all(|yy| {
                p.data[yy * w + x - 1..=yy * w + x + 1]
                    .iter()
                    .all(|&n| v >= n)
            })
        })
    } else {
        planes.iter().all(|p| {
            (y - 1..=y + 1).all(|yy| {
                p.data[yy * w + x - 1..=yy * w + x + 1]
                    .iter()
                    .all(|&n| v <= n)
            })
        })
    }
}

/// Gradient (x, y, s) and Hessian of the DoG at an integer sample, OpenCV's scaling.
fn derivatives(octave: &Octave, layer: usize, c: usize, r: usize) -> ([f32; 3], [[f32; 3]; 3]) {
    let (img, prev, next) = (
        &octave.dog[layer],
        &octave.dog[layer - 1],
        &octave.dog[layer + 1],
    );
    let deriv = IMAGE_SCALE * 0.5;
    let second = IMAGE_SCALE;
    let cross = IMAGE_SCALE * 0.25;
    let d = |p: &Plane, dx: isize, dy: isize| {
        p.at((c as isize + dx) as usize, (r as isize + dy) as usize)
    };
    let g = [
        (d(img, 1, 0) - d(img, -1, 0)) * deriv,
        (d(img, 0, 1) - d(img, 0, -1)) * deriv,
        (d(next, 0, 0) - d(prev, 0, 0)) * deriv,
    ];
    let v2 = d(img, 0, 0) * 2.0;
    let dxx = (d(img, 1, 0) + d(img, -1, 0) - v2) * second;
    let dyy = (d(img, 0, 1) + d(img, 0, -1) - v2) * second;
    let dss = (d(next, 0, 0) + d(prev, 0, 0) - v2) * second;
    let dxy = (d(img, 1, 1) - d(img, -1, 1) - d(img, 1, -1) + d(img, -1, -1)) * cross;
    let dxs = (d(next, 1, 0) - d(next, -1, 0) - d(prev, 1, 0) + d(prev, -1, 0)) * cross;
    let dys = (d(next, 0, 1) - d(next, 0, -1) - d(prev, 0, 1) + d(prev, 0, -1)) * cross;
    (g, [[dxx, dxy, dxs], [dxy, dyy, dys], [dxs, dys, dss]])
}

/// Solves `H x = g` by Cramer's rule in f64; a singular `H` gives `x = 0` (as OpenCV's LU does).
fn solve3(h: &[[f32; 3]; 3], g: &[f32; 3]) -> [f32; 3] {
    let m = h.map(|row| row.map(f64::from));
    let b = g.map(f64::from);
    let det3 = |a: [[f64; 3]; 3]| {
        a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
            - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
            + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
    };
    let det = det3(m);
    if det.abs() < f64::EPSILON {
        return [0.0; 3];
    }
    let mut x = [0f32; 3];
    for (k, xk) in x.iter_mut().enumerate() {
        let mut mk = m;
        for (row, &bi) in mk.iter_mut().zip(&b) {
            row[k] = bi;
        }
        *xk = (det3(mk) / det) as f32;
    }
    x
}

/// Newton refinement of a DoG extremum at integer (c, r, layer) with the contrast and edge tests
/// (OpenCV `adjustLocalExtrema`). `None` when it leaves the octave, fails to converge or is weak.
pub fn refine(
    octave: &Octave,
    params: &DetectParams,
    mut c: usize,
    mut r: usize,
    mut layer: usize,
) -> Option<Extremum> {
    let (w, h) = (octave.width(), octave.height());
    let mut offset = [0f32; 3];
    let mut converged = false;
    for _ in 0..MAX_INTERP_STEPS {
        let (g, hess) = derivatives(octave, layer, c, r);
        let x = solve3(&hess, &g).map(|v| -v);
        offset = x;
        if x.iter().all(|v| v.abs() < 0.5) {
            converged = true;
            break;
        }
        if x.iter().any(|v| v.abs() > MAX_OFFSET) {
            return None;
        }
        let step = |p: usize, dv: f32| p as i64 + dv.round() as i64;
        let (nc, nr, nl) = (step(c, x[0]), step(r, x[1]), step(layer, x[2]));
        let border = BORDER as i64;
        if nl < 1
            || nl > params.layers as i64
            || nc < border
            || nc >= w as i64 - border
            || nr < border
            || nr >= h as i64 - border
        {
            return None;
        }
        (c, r, layer) = (nc as usize, nr as usize, nl as usize);
    }
    if !converged {
        return None;
    }
    let (g, hess) = derivatives(octave, layer, c, r);
    let t = g[0] * offset[0] + g[1] * offset[1] + g[2] * offset[2];
    let contrast = octave.dog[layer].at(c, r) * IMAGE_SCALE + 0.5 * t;
    if contrast.abs() * (params.layers as f32) < params.contrast_threshold {
        return None;
    }
    let (dxx, dyy, dxy) = (hess[0][0], hess[1][1], hess[0][1]);
    let (trace, det) = (dxx + dyy, dxx * dyy - dxy * dxy);
    let e = params.edge_threshold;
    if det <= 0.0 || trace * trace * e >= (e + 1.0) * (e + 1.0) * det {
        return None;
    }
    Some(Extremum {
        col: c,
        row: r,
        layer,
        x: c as f32 + offset[0],
        y: r as f32 + offset[1],
        sigma: params.sigma * 2f32.powf((layer as f32 + offset[2]) / params.layers as f32),
        response: contrast.abs(),
    })
}

/// Scans rows `rows` of DoG layer `layer` (1..=layers) for extrema and hands each refined one to
/// `found`. Rows outside the detection border are skipped.
pub fn scan_rows(
    octave: &Octave,
    params: &DetectParams,
    layer: usize,
    rows: std::ops::Range<usize>,
    mut found: impl FnMut(Extremum),
) {
    let (w, h) = (octave.width(), octave.height());
    if w <= 2 * BORDER || h <= 2 * BORDER {
        return;
    }
    let threshold = params.prefilter();
    let (prev, cur, next) = (
        &octave.dog[layer - 1],
        &octave.dog[layer],
        &octave.dog[layer + 1],
    );
    for y in rows.start.max(BORDER)..rows.end.min(h - BORDER) {
        let row = cur.row(y);
        for x in BORDER..w - BORDER {
            let v = row[x];
            if v.abs() > threshold && is_extremum(prev, cur, next, x, y, v) {
                if let Some(e) = refine(octave, params, x, y, layer) {
                    found(e);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cramer_solves_a_known_system() {
        let h = [[4.0, 1.0, 0.5], [1.0, 3.0, 0.25], [0.5, 0.25, 2.0]];
        let x_true = [0.3f32, -0.2, 0.1];
        let g: [f32; 3] = std::array::from_fn(|i| (0..3).map(|j| h[i][j] * x_true[j]).sum::<f32>());
        let x = solve3(&h, &g);
        for (a, b) in x.iter().zip(&x_true) {
            assert!((a - b).abs() < 1e-5);
        }
        assert_eq!(solve3(&[[0.0; 3]; 3], &g), [0.0; 3]);
    }

    #[test]
    fn prefilter_matches_opencv_for_default_thresholds() {
        // OpenCV: cvFloor(0.5 * 0.04 / 3 * 255) = 1.
        let p = DetectParams {
            layers: 3,
            contrast_threshold: 0.04,
            edge_threshold: 10.0,
            sigma: 1.6,
        };
        assert_eq!(p.prefilter(), 1.0);
    }
}
