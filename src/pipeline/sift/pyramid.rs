//! The scale space: f32 planes, precomputed Gaussian kernels, the separable blur, and per octave the
//! Gaussian stack, its differences (DoG) and the gradient maps (magnitude, orientation) that the
//! orientation and descriptor stages read. Every buffer lives in [`Pyramid`] and is reused between
//! frames of the same size; a new size only grows the buffers.
//!
//! Conventions follow OpenCV's `sift.dispatch.cpp` so that numbers are comparable: intensities in
//! [0, 255], kernels of radius `round(4σ)`, reflect-101 borders, octave `o+1` starts from layer
//! `layers` of octave `o` sampled at every second pixel. One deliberate difference: the doubled
//! first octave keeps the original pixels on the even grid (`up[2x] = img[x]`), so a pixel `x` of
//! octave `o` sits at `x · 2^o / 2` in the frame exactly (OpenCV's bilinear resize is off by ¼ px).

use rayon::prelude::*;

/// Blur already present in a camera image (Lowe 2004, OpenCV `SIFT_INIT_SIGMA`).
const ASSUMED_INPUT_SIGMA: f32 = 0.5;
/// Kernel radius in standard deviations (OpenCV: `ksize = round(8σ + 1) | 1` for float images).
const KERNEL_RADIUS_SIGMAS: f32 = 4.0;
/// Rows per parallel work item: large enough that rayon's per-task cost vanishes.
const ROWS_PER_TASK: usize = 8;
/// An octave narrower or shorter than this cannot hold an extremum inside the detection border.
pub const MIN_OCTAVE_SIDE: usize = 16;

/// A row-major f32 image.
#[derive(Debug, Default, Clone)]
pub struct Plane {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl Plane {
    /// Sets the size, growing (never shrinking) the allocation; contents are unspecified.
    pub fn resize(&mut self, width: usize, height: usize) {
        self.width = width;
        self.height = height;
        self.data.resize(width * height, 0.0);
    }

    #[inline]
    pub fn row(&self, y: usize) -> &[f32] {
        &self.data[y * self.width..(y + 1) * self.width]
    }

    #[inline]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    fn pixels(&self) -> &[f32] {
        &self.data[..self.width * self.height]
    }

    fn pixels_mut(&mut self) -> &mut [f32] {
        let n = self.width * self.height;
        &mut self.data[..n]
    }
}

/// One octave: `layers + 3` Gaussian images, `layers + 2` DoG images, and gradient maps of the
/// Gaussian layers `1..=layers` (the only ones keypoints are assigned to).
#[derive(Debug, Default)]
pub struct Octave {
    pub gauss: Vec<Plane>,
    pub dog: Vec<Plane>,
    /// Gradient magnitude `|(dx, dy)|` of Gaussian layer `i + 1`, zero on the one-pixel border.
    pub magnitude: Vec<Plane>,
    /// Gradient direction of Gaussian layer `i + 1` in turns `[0, 1)`, with y pointing up
    /// (OpenCV's convention: `dy = I(x, y-1) - I(x, y+1)`).
    pub orientation: Vec<Plane>,
}

impl Octave {
    pub fn width(&self) -> usize {
        self.gauss[0].width
    }

    pub fn height(&self) -> usize {
        self.gauss[0].height
    }
}

/// Symmetric Gaussian kernel stored as its half: `k[0]` is the centre tap, `k[t]` the weight of
/// both neighbours at distance `t`; the taps sum to one.
#[derive(Debug, Clone)]
pub struct Kernel(Vec<f32>);

impl Kernel {
    pub fn new(sigma: f32) -> Self {
        let radius = ((KERNEL_RADIUS_SIGMAS * sigma).round() as usize).max(1);
        let mut half: Vec<f32> = (0..=radius)
            .map(|t| (-((t * t) as f32) / (2.0 * sigma * sigma)).exp())
            .collect();
        let sum: f32 = half[0] + 2.0 * half[1..].iter().sum::<f32>();
        half.iter_mut().for_each(|w| *w /= sum);
        Kernel(half)
    }

    pub fn radius(&self) -> usize {
        self.0.len() - 1
    }
}

/// Blur increments of one octave (OpenCV `buildGaussianPyramid`): layer `i` is layer `i - 1`
/// blurred by `σ_i = σ₀·k^(i-1)·sqrt(k² - 1)` with `k = 2^(1/layers)`, so layer `i` has total
/// blur `σ₀·k^i` relative to the octave.
pub fn layer_kernels(sigma: f32, layers: usize) -> Vec<Kernel> {
    let k = 2f32.powf(1.0 / layers as f32);
    (1..layers + 3)
        .map(|i| {
            let previous = k.powi(i as i32 - 1) * sigma;
            let total = previous * k;
            Kernel::new((total * total - previous * previous).sqrt())
        })
        .collect()
}

/// Blur that takes the input (assumed σ = 0.5, doubled when upsampled) to σ₀.
pub fn base_kernel(sigma: f32, upsample: bool) -> Kernel {
    let present = if upsample {
        2.0 * ASSUMED_INPUT_SIGMA
    } else {
        ASSUMED_INPUT_SIGMA
    };
    Kernel::new((sigma * sigma - present * present).max(0.01).sqrt())
}

/// Reflect-101 index (`-1 → 1`, `n → n - 2`), folded until it lands inside `[0, n)`.
#[inline]
fn reflect(i: isize, n: usize) -> usize {
    let n = n as isize;
    if n == 1 {
        return 0;
    }
    let mut i = i;
    while i < 0 || i >= n {
        i = if i < 0 { -i } else { 2 * (n - 1) - i };
    }
    i as usize
}

/// Horizontal pass of one row; the interior is one axpy per tap, which the compiler vectorises.
fn convolve_row(input: &[f32], out: &mut [f32], kernel: &Kernel) {
    let k = &kernel.0;
    let (w, r) = (input.len(), kernel.radius());
    let border = |x: usize| {
        let mut s = k[0] * input[x];
        for (t, &kt) in k.iter().enumerate().skip(1) {
            let (t, xi) = (t as isize, x as isize);
            s += kt * (input[reflect(xi - t, w)] + input[reflect(xi + t, w)]);
        }
        s
    };
    if w <= 2 * r {
        for (x, o) in out.iter_mut().enumerate() {
            *o = border(x);
        }
        return;
    }
    let n = w - 2 * r;
    {
        let interior = &mut out[r..r + n];
        for (o, &v) in interior.iter_mut().zip(&input[r..r + n]) {
            *o = k[0] * v;
        }
        for (t, &kt) in k.iter().enumerate().skip(1) {
            let (left, right) = (&input[r - t..r - t + n], &input[r + t..r + t + n]);
            for ((o, &a), &b) in interior.iter_mut().zip(left).zip(right) {
                *o += kt * (a + b);
            }
        }
    }
    for x in (0..r).chain(r + n..w) {
        out[x] = border(x);
    }
}

/// Separable Gaussian blur `src → dst` through `tmp`, parallel over rows. `dst` takes `src`'s size.
pub fn blur(src: &Plane, dst: &mut Plane, tmp: &mut Plane, kernel: &Kernel) {
    let (w, h) = (src.width, src.height);
    tmp.resize(w, h);
    dst.resize(w, h);
    tmp.pixels_mut()
        .par_chunks_mut(w)
        .zip(src.pixels().par_chunks(w))
        .with_min_len(ROWS_PER_TASK)
        .for_each(|(out, input)| convolve_row(input, out, kernel));
    let k = &kernel.0;
    let tmp = &*tmp;
    dst.pixels_mut()
        .par_chunks_mut(w)
        .enumerate()
        .with_min_len(ROWS_PER_TASK)
        .for_each(|(y, out)| {
            for (o, &v) in out.iter_mut().zip(tmp.row(y)) {
                *o = k[0] * v;
            }
            for (t, &kt) in k.iter().enumerate().skip(1) {
                let (yi, t) = (y as isize, t as isize);
                let (above, below) = (tmp.row(reflect(yi - t, h)), tmp.row(reflect(yi + t, h)));
                for ((o, &a), &b) in out.iter_mut().zip(above).zip(below) {
                    *o += kt * (a + b);
                }
            }
        });
}

/// 8-bit frame → f32 plane, doubled when `upsample`: even pixels are the originals, odd ones the
/// mean of their neighbours (bilinear on the even grid; the last row/column repeats its neighbour).
pub fn load_base(image: &image::GrayImage, upsample: bool, out: &mut Plane) {
    let (w, h) = (image.width() as usize, image.height() as usize);
    let src = image.as_raw();
    if !upsample {
        out.resize(w, h);
        for (o, &p) in out.pixels_mut().iter_mut().zip(src) {
            *o = p as f32;
        }
        return;
    }
    let (w2, h2) = (2 * w, 2 * h);
    out.resize(w2, h2);
    let px = |x: usize, y: usize| src[y.min(h - 1) * w + x.min(w - 1)] as f32;
    out.pixels_mut()
        .par_chunks_mut(w2)
        .enumerate()
        .for_each(|(y2, row)| {
            let (y, odd_row) = (y2 / 2, y2 % 2 == 1);
            for (x2, o) in row.iter_mut().enumerate() {
                let (x, odd_col) = (x2 / 2, x2 % 2 == 1);
                let here = px(x, y);
                *o = match (odd_col, odd_row) {
                    (false, false) => here,
                    (true, false) => 0.5 * (here + px(x + 1, y)),
                    (false, true) => 0.5 * (here + px(x, y + 1)),
                    (true, true) => 0.25 * (here + px(x + 1, y) + px(x, y + 1) + px(x + 1, y + 1)),
                };
            }
        });
}

/// Every second pixel (OpenCV's `INTER_NEAREST` halving): `out(x, y) = src(2x, 2y)`.
fn downsample(src: &Plane, out: &mut Plane) {
    let (w, h) = (src.width / 2, src.height / 2);
    out.resize(w, h);
    out.pixels_mut()
        .par_chunks_mut(w)
        .enumerate()
        .for_each(|(y, row)| {
            let s = src.row(2 * y);
            for (x, o) in row.iter_mut().enumerate() {
                *o = s[2 * x];
            }
        });
}

/// `atan2(y, x)` in turns `[0, 1)`, OpenCV's `fastAtan2` polynomial (max error ≈ 0.01°), written
/// branch-free so the gradient loop vectorises.
#[inline]
pub fn atan2_turns(y: f32, x: f32) -> f32 {
    const P1: f32 = 0.999_787_84 / std::f32::consts::TAU;
    const P3: f32 = -0.325_808_4 / std::f32::consts::TAU;
    const P5: f32 = 0.155_578_65 / std::f32::consts::TAU;
    const P7: f32 = -0.044_326_556 / std::f32::consts::TAU;
    let (ax, ay) = (x.abs(), y.abs());
    let (lo, hi) = (ax.min(ay), ax.max(ay));
    let c = lo / (hi + f32::MIN_POSITIVE);
    let c2 = c * c;
    let mut a = (((P7 * c2 + P5) * c2 + P3) * c2 + P1) * c;
    a = if ay > ax { 0.25 - a } else { a };
    a = if x < 0.0 { 0.5 - a } else { a };
    a = if y < 0.0 { 1.0 - a } else { a };
    if a >= 1.0 {
        0.0
    } else {
        a
    }
}

/// Central-difference gradients of `g` into `magnitude` and `orientation` (turns, y up); the
/// one-pixel border gets magnitude 0, which is how OpenCV's loops skip it.
fn gradients(g: &Plane, magnitude: &mut Plane, orientation: &mut Plane) {
    let (w, h) = (g.width, g.height);
    magnitude.resize(w, h);
    orientation.resize(w, h);
    magnitude
        .pixels_mut()
        .par_chunks_mut(w)
        .zip(orientation.pixels_mut().par_chunks_mut(w))
        .enumerate()
        .with_min_len(ROWS_PER_TASK)
        .for_each(|(y, (mag, ori))| {
            if y == 0 || y + 1 >= h {
                mag.fill(0.0);
                ori.fill(0.0);
                return;
            }
            let (above, here, below) = (g.row(y - 1), g.row(y), g.row(y + 1));
            let n = w - 2;
            let iter = mag[1..1 + n]
                .iter_mut()
                .zip(&mut ori[1..1 + n])
                .zip(here[2..].iter().zip(&here[..n]))
                .zip(above[1..1 + n].iter().zip(&below[1..1 + n]));
            for (((m, o), (&right, &left)), (&up, &down)) in iter {
                let (dx, dy) = (right - left, up - down);
                *m = (dx * dx + dy * dy).sqrt();
                *o = atan2_turns(dy, dx);
            }
            for edge in [0, w - 1] {
                mag[edge] = 0.0;
                ori[edge] = 0.0;
            }
        });
}

/// The whole scale space of one frame. Owns every buffer; [`Pyramid::build`] refills them.
#[derive(Debug)]
pub struct Pyramid {
    pub layers: usize,
    pub upsample: bool,
    base_kernel: Kernel,
    kernels: Vec<Kernel>,
    base: Plane,
    tmp: Plane,
    pub octaves: Vec<Octave>,
    /// Octaves filled by the last `build` (the vector may hold more from a larger frame).
    pub num_octaves: usize,
}

impl Pyramid {
    pub fn new(sigma: f32, layers: usize, upsample: bool) -> Self {
        Self {
            layers,
            upsample,
            base_kernel: base_kernel(sigma, upsample),
            kernels: layer_kernels(sigma, layers),
            base: Plane::default(),
            tmp: Plane::default(),
            octaves: Vec::new(),
            num_octaves: 0,
        }
    }

    /// Octaves for a frame (OpenCV: `round(log2(min side)) - 2`, one more when upsampled), cut
    /// where an octave becomes too small to detect anything.
    fn octave_count(&self, width: usize, height: usize) -> usize {
        let side = width.min(height) as f32;
        let wanted = (side.log2().round() as i64 - 2 + i64::from(self.upsample)).max(1) as usize;
        let mut side = side as usize * if self.upsample { 2 } else { 1 };
        let mut count = 0;
        while count < wanted && side >= MIN_OCTAVE_SIDE {
            count += 1;
            side /= 2;
        }
        count
    }

    /// Pixel coordinate of octave `o` → frame pixel coordinate.
    pub fn frame_scale(&self, octave: usize) -> f32 {
        let s = (1u32 << octave) as f32;
        if self.upsample {
            0.5 * s
        } else {
            s
        }
    }

    pub fn build(&mut self, image: &image::GrayImage) {
        let (w, h) = (image.width() as usize, image.height() as usize);
        self.num_octaves = self.octave_count(w, h);
        let layers = self.layers;
        while self.octaves.len() < self.num_octaves {
            self.octaves.push(Octave {
                gauss: vec![Plane::default(); layers + 3],
                dog: vec![Plane::default(); layers + 2],
                magnitude: vec![Plane::default(); layers],
                orientation: vec![Plane::default(); layers],
            });
        }
        load_base(image, self.upsample, &mut self.base);
        for o in 0..self.num_octaves {
            let (done, rest) = self.octaves.split_at_mut(o);
            let octave = &mut rest[0];
            match done.last() {
                None => blur(
                    &self.base,
                    &mut octave.gauss[0],
                    &mut self.tmp,
                    &self.base_kernel,
                ),
                Some(previous) => downsample(&previous.gauss[layers], &mut octave.gauss[0]),
            }
            for (i, kernel) in self.kernels.iter().enumerate() {
                let (lower, upper) = octave.gauss.split_at_mut(i + 1);
                blur(&lower[i], &mut upper[0], &mut self.tmp, kernel);
            }
            let Octave {
                gauss,
                dog,
                magnitude,
                orientation,
            } = octave;
            let gauss = &*gauss;
            dog.par_iter_mut().enumerate().for_each(|(i, d)| {
                let (a, b) = (&gauss[i], &gauss[i + 1]);
                d.resize(a.width, a.height);
                for ((o, &lo), &hi) in d.pixels_mut().iter_mut().zip(a.pixels()).zip(b.pixels()) {
                    *o = hi - lo;
                }
            });
            for (i, (m, a)) in magnitude.iter_mut().zip(orientation.iter_mut()).enumerate() {
                gradients(&gauss[i + 1], m, a);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernels_sum_to_one_and_reach_four_sigma() {
        for sigma in [0.8f32, 1.226, 3.09] {
            let k = Kernel::new(sigma);
            let sum = k.0[0] + 2.0 * k.0[1..].iter().sum::<f32>();
            assert!((sum - 1.0).abs() < 1e-6, "σ={sigma}: sum {sum}");
            assert_eq!(k.radius(), (4.0 * sigma).round() as usize);
        }
    }

    #[test]
    fn layer_blurs_compose_to_the_octave_ladder() {
        // Variances add: σ₀² + Σσ_i² must equal (σ₀·2^(i/layers))² for every layer i.
        let (sigma, layers) = (1.6f32, 3);
        let increments: Vec<f32> = {
            let k = 2f32.powf(1.0 / layers as f32);
            (1..layers + 3)
                .map(|i| {
                    let p = k.powi(i as i32 - 1) * sigma;
                    ((p * k).powi(2) - p * p).sqrt()
                })
                .collect()
        };
        let mut variance = sigma * sigma;
        for (i, s) in increments.iter().enumerate() {
            variance += s * s;
            let want = sigma * 2f32.powf((i + 1) as f32 / layers as f32);
            assert!((variance.sqrt() - want).abs() < 1e-4);
        }
        assert_eq!(layer_kernels(sigma, layers).len(), layers + 2);
    }

    #[test]
    fn blur_preserves_constants_and_matches_direct_convolution() {
        let (w, h) = (37, 23);
        let mut src = Plane::default();
        src.resize(w, h);
        for (i, v) in src.data.iter_mut().enumerate() {
            *v = ((i * 7919) % 251) as f32;
        }
        let kernel = Kernel::new(1.9);
        let (mut dst, mut tmp) = (Plane::default(), Plane::default());
        blur(&src, &mut dst, &mut tmp, &kernel);
        // Direct 2-D reflect-101 convolution, f64: the separable path must agree to f32 rounding.
        let r = kernel.radius() as isize;
        let weight = |t: isize| kernel.0[t.unsigned_abs()] as f64;
        for y in 0..h {
            for x in 0..w {
                let mut s = 0f64;
                for dy in -r..=r {
                    for dx in -r..=r {
                        let (xx, yy) = (reflect(x as isize + dx, w), reflect(y as isize + dy, h));
                        s += weight(dx) * weight(dy) * src.at(xx, yy) as f64;
                    }
                }
                assert!((dst.at(x, y) as f64 - s).abs() < 1e-3, "({x},{y})");
            }
        }
        let mut flat = Plane::default();
        flat.resize(w, h);
        flat.data.fill(42.0);
        blur(&flat, &mut dst, &mut tmp, &kernel);
        assert!(dst.data.iter().all(|&v| (v - 42.0).abs() < 1e-3));
    }

    #[test]
    fn fast_atan2_is_within_a_hundredth_of_a_degree() {
        for i in 0..3600 {
            let a = i as f32 / 3600.0 * std::f32::consts::TAU;
            for r in [0.01f32, 1.0, 300.0] {
                let (y, x) = (r * a.sin(), r * a.cos());
                let want = y.atan2(x).rem_euclid(std::f32::consts::TAU) / std::f32::consts::TAU;
                let got = atan2_turns(y, x);
                let diff = (got - want).abs().min(1.0 - (got - want).abs());
                assert!(diff * 360.0 < 0.011, "angle {a}: got {got} want {want}");
                assert!((0.0..1.0).contains(&got));
            }
        }
        assert_eq!(atan2_turns(0.0, 0.0), 0.0);
    }

    #[test]
    fn upsampled_base_keeps_originals_on_the_even_grid() {
        let img = image::GrayImage::from_fn(5, 4, |x, y| image::Luma([(x * 40 + y * 7) as u8]));
        let mut out = Plane::default();
        load_base(&img, true, &mut out);
        assert_eq!((out.width, out.height), (10, 8));
        for y in 0..4 {
            for x in 0..5 {
                assert_eq!(
                    out.at(2 * x, 2 * y),
                    img.get_pixel(x as u32, y as u32)[0] as f32
                );
            }
        }
        assert_eq!(out.at(1, 0), 20.0);
    }
}
