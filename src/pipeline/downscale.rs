//! Area-average downscaling of a grayscale frame, into buffers that are reused from frame to
//! frame: the learned extractor's pyramid levels (`learned.rs`). Each output pixel is the mean
//! of the input area it covers, as OpenCV's `INTER_AREA`, which the extractor's training and
//! evaluation scripts use for their levels (`training/extractor/eval.py --scales`).
//!
//! Separable: a horizontal pass into an f32 scratch of `src_h x dst_w`, then a vertical pass.
//! Every output index has a few taps (input index, weight) computed once per call; for a
//! reduction by `f` there are at most `ceil(f) + 1`. Why not `image::imageops::resize`: for the
//! two levels of a KITTI frame its triangle filter takes 13.4 ms and this 2.9 ms (`cargo bench
//! --bench downscale`, one sitting), and this allocates nothing once the buffers have grown.

use image::GrayImage;

/// One output index's share of an input index.
#[derive(Debug, Clone, Copy)]
struct Tap {
    src: u32,
    weight: f32,
}

/// Taps and scratch rows of one downscaler; one per extractor.
#[derive(Debug, Default)]
pub struct AreaDownscaler {
    taps_x: Vec<Tap>,
    /// `taps_x[spans_x[i]..spans_x[i + 1]]` are output column `i`'s taps.
    spans_x: Vec<usize>,
    taps_y: Vec<Tap>,
    spans_y: Vec<usize>,
    /// Horizontal pass: `src_h` rows of `dst_w` values.
    rows: Vec<f32>,
    /// One output row being accumulated by the vertical pass.
    acc: Vec<f32>,
}

impl AreaDownscaler {
    /// `src` averaged down to `width x height`, written into `out` (its old pixels are reused as
    /// the buffer). Neither side may grow: callers ask for `1..=src` on both axes.
    pub fn downscale(
        &mut self,
        src: &GrayImage,
        width: u32,
        height: u32,
        out: GrayImage,
    ) -> GrayImage {
        let (sw, sh) = (src.width() as usize, src.height() as usize);
        let (dw, dh) = (width as usize, height as usize);
        debug_assert!((1..=sw).contains(&dw) && (1..=sh).contains(&dh));
        area_taps(sw, dw, &mut self.taps_x, &mut self.spans_x);
        area_taps(sh, dh, &mut self.taps_y, &mut self.spans_y);
        let pixels = src.as_raw();
        self.rows.resize(sh * dw, 0.0);
        for (row, dst) in pixels.chunks_exact(sw).zip(self.rows.chunks_exact_mut(dw)) {
            for (i, d) in dst.iter_mut().enumerate() {
                *d = self.taps_x[self.spans_x[i]..self.spans_x[i + 1]]
                    .iter()
                    .map(|t| t.weight * row[t.src as usize] as f32)
                    .sum();
            }
        }
        let mut data = out.into_raw();
        data.clear();
        data.reserve(dw * dh);
        self.acc.resize(dw, 0.0);
        for y in 0..dh {
            self.acc.fill(0.0);
            for t in &self.taps_y[self.spans_y[y]..self.spans_y[y + 1]] {
                let row = &self.rows[t.src as usize * dw..][..dw];
                for (a, v) in self.acc.iter_mut().zip(row) {
                    *a += t.weight * v;
                }
            }
            data.extend(self.acc.iter().map(|v| v.round().clamp(0.0, 255.0) as u8));
        }
        GrayImage::from_raw(width, height, data).expect("buffer holds width x height pixels")
    }
}

/// Output index `i` of `dst` covers input `[i f, (i + 1) f)` with `f = src / dst`; each input
/// pixel it overlaps weighs by the overlap over `f`, so the weights of an output sum to 1.
fn area_taps(src: usize, dst: usize, taps: &mut Vec<Tap>, spans: &mut Vec<usize>) {
    let f = src as f64 / dst as f64;
    taps.clear();
    spans.clear();
    for i in 0..dst {
        spans.push(taps.len());
        let (lo, hi) = (i as f64 * f, ((i + 1) as f64 * f).min(src as f64));
        for j in (lo.floor() as usize)..(hi.ceil() as usize).min(src) {
            let overlap = hi.min((j + 1) as f64) - lo.max(j as f64);
            if overlap > 1e-9 {
                taps.push(Tap {
                    src: j as u32,
                    weight: (overlap / f) as f32,
                });
            }
        }
    }
    spans.push(taps.len());
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(w: u32, h: u32) -> GrayImage {
        GrayImage::from_fn(w, h, |x, y| image::Luma([((x * 7 + y * 13) % 256) as u8]))
    }

    #[test]
    fn halving_is_the_mean_of_each_two_by_two_block() {
        let src = ramp(10, 6);
        let out = AreaDownscaler::default().downscale(&src, 5, 3, GrayImage::new(0, 0));
        for y in 0..3 {
            for x in 0..5 {
                let sum: u32 = [(0, 0), (1, 0), (0, 1), (1, 1)]
                    .iter()
                    .map(|(dx, dy)| src.get_pixel(2 * x + dx, 2 * y + dy)[0] as u32)
                    .sum();
                let mean = (sum as f32 / 4.0).round() as u8;
                assert_eq!(out.get_pixel(x, y)[0], mean, "at ({x}, {y})");
            }
        }
    }

    #[test]
    fn an_uneven_reduction_keeps_flat_areas_and_the_mean() {
        // 0.7 of KITTI's width, as the pyramid's middle level.
        let mut ds = AreaDownscaler::default();
        let flat = GrayImage::from_pixel(1241, 20, image::Luma([77]));
        let out = ds.downscale(&flat, 869, 14, GrayImage::new(0, 0));
        assert!(out.pixels().all(|p| p[0] == 77));
        let src = ramp(1241, 376);
        let out = ds.downscale(&src, 869, 263, out);
        let mean = |im: &GrayImage| {
            im.pixels().map(|p| p[0] as f64).sum::<f64>() / (im.width() * im.height()) as f64
        };
        assert_eq!((out.width(), out.height()), (869, 263));
        assert!(
            (mean(&out) - mean(&src)).abs() < 0.5,
            "{} vs {}",
            mean(&out),
            mean(&src)
        );
        // Every output's weights sum to one.
        for i in 0..869 {
            let w: f32 = ds.taps_x[ds.spans_x[i]..ds.spans_x[i + 1]]
                .iter()
                .map(|t| t.weight)
                .sum();
            assert!((w - 1.0).abs() < 1e-5, "column {i}: {w}");
        }
    }
}
