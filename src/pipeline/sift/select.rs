//! The keypoint budget with a spatial spread: the strongest keypoints of every grid cell first (a
//! fair share per cell), then the strongest of the rest, so a textured road cannot take the whole
//! budget from the rest of the frame. With no grid it is OpenCV's `retainBest`.

/// What selection needs from a candidate: strength and frame position.
pub trait Scored {
    fn response(&self) -> f32;
    fn frame_xy(&self) -> (f32, f32);
}

/// Reusable buffers of [`select`].
#[derive(Debug, Default)]
pub struct SelectScratch {
    counts: Vec<u32>,
    taken: Vec<bool>,
}

/// Keeps at most `budget` of `items` (sorted by response, strongest first, on return).
/// `cell_px == 0` keeps the strongest; otherwise each `cell_px` square cell first gets up to
/// `budget / cells` of its strongest, and what is left of the budget goes to the strongest rest.
/// Ties in response break by position so the result never depends on input order.
pub fn select<T: Scored>(
    items: &mut Vec<T>,
    budget: usize,
    frame: (u32, u32),
    cell_px: u32,
    scratch: &mut SelectScratch,
) {
    items.sort_unstable_by(|a, b| {
        b.response().total_cmp(&a.response()).then_with(|| {
            let ((ax, ay), (bx, by)) = (a.frame_xy(), b.frame_xy());
            ay.total_cmp(&by).then(ax.total_cmp(&bx))
        })
    });
    if items.len() <= budget {
        return;
    }
    if cell_px == 0 || budget == 0 {
        items.truncate(budget);
        return;
    }
    let cols = frame.0.div_ceil(cell_px).max(1) as usize;
    let rows = frame.1.div_ceil(cell_px).max(1) as usize;
    let quota = (budget / (cols * rows)).max(1) as u32;
    scratch.counts.clear();
    scratch.counts.resize(cols * rows, 0);
    scratch.taken.clear();
    scratch.taken.resize(items.len(), false);
    let mut kept = 0;
    for (item, taken) in items.iter().zip(scratch.taken.iter_mut()) {
        if kept == budget {
            break;
        }
        let (x, y) = item.frame_xy();
        let col = ((x.max(0.0) / cell_px as f32) as usize).min(cols - 1);
        let row = ((y.max(0.0) / cell_px as f32) as usize).min(rows - 1);
        let count = &mut scratch.counts[row * cols + col];
        if *count < quota {
            *count += 1;
            *taken = true;
            kept += 1;
        }
    }
    for taken in scratch.taken.iter_mut() {
        if kept == budget {
            break;
        }
        if !*taken {
            *taken = true;
            kept += 1;
        }
    }
    let mut flags = scratch.taken.iter();
    items.retain(|_| *flags.next().unwrap_or(&false));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Clone, Copy, PartialEq)]
    struct P(f32, f32, f32);
    impl Scored for P {
        fn response(&self) -> f32 {
            self.2
        }
        fn frame_xy(&self) -> (f32, f32) {
            (self.0, self.1)
        }
    }

    #[test]
    fn without_a_grid_the_strongest_survive() {
        let mut items: Vec<P> = (0..10).map(|i| P(i as f32, 0.0, i as f32)).collect();
        select(&mut items, 3, (100, 100), 0, &mut SelectScratch::default());
        assert_eq!(
            items.iter().map(|p| p.2).collect::<Vec<_>>(),
            vec![9.0, 8.0, 7.0]
        );
    }

    #[test]
    fn a_weak_cell_gets_its_share_before_a_strong_one_takes_all() {
        // 100 strong points in the left cell, 10 weak ones in the right cell, budget 20:
        // quota is 10 per cell, so all 10 weak ones survive beside the 10 strongest strong ones.
        let mut items: Vec<P> = (0..100)
            .map(|i| P(5.0, i as f32 * 0.1, 10.0 + i as f32))
            .collect();
        items.extend((0..10).map(|i| P(15.0, i as f32, 1.0 + i as f32 * 0.01)));
        select(&mut items, 20, (20, 10), 10, &mut SelectScratch::default());
        assert_eq!(items.len(), 20);
        assert_eq!(items.iter().filter(|p| p.0 > 10.0).count(), 10);
        assert!(
            items.windows(2).all(|w| w[0].2 >= w[1].2),
            "kept in strength order"
        );
    }

    #[test]
    fn leftover_budget_goes_to_the_strongest_rest() {
        // One empty cell: its share is handed to the strongest remaining points.
        let mut items: Vec<P> = (0..30).map(|i| P(5.0, 5.0, i as f32)).collect();
        select(&mut items, 20, (20, 10), 10, &mut SelectScratch::default());
        assert_eq!(items.len(), 20);
        assert_eq!(items.last().map(|p| p.2), Some(10.0));
    }
}
