//! Minimal-sample drawing from a seeded ChaCha RNG: the same seed gives the same samples on every
//! platform.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Draws minimal samples of distinct indices.
pub trait Sampler {
    /// Fills `out` with distinct indices in `0..num_data` (`num_data >= out.len()`).
    fn sample(&mut self, num_data: usize, out: &mut [usize]);
}

/// Uniform sampling without replacement.
#[derive(Debug, Clone)]
pub struct UniformSampler {
    rng: ChaCha8Rng,
}

impl UniformSampler {
    pub fn new(seed: u64) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }
}

impl Sampler for UniformSampler {
    fn sample(&mut self, num_data: usize, out: &mut [usize]) {
        // Rejection of repeats: samples are tiny (5-6) next to the data, so a retry is rare.
        for i in 0..out.len() {
            loop {
                let candidate = self.rng.gen_range(0..num_data);
                if !out[..i].contains(&candidate) {
                    out[i] = candidate;
                    break;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_are_distinct_and_in_range() {
        let mut s = UniformSampler::new(7);
        let mut out = [0usize; 6];
        for _ in 0..1000 {
            s.sample(6, &mut out);
            let mut sorted = out;
            sorted.sort_unstable();
            assert_eq!(sorted, [0, 1, 2, 3, 4, 5]);
        }
    }

    #[test]
    fn equal_seeds_give_equal_samples() {
        let (mut a, mut b) = (UniformSampler::new(42), UniformSampler::new(42));
        let (mut x, mut y) = ([0usize; 5], [0usize; 5]);
        for _ in 0..100 {
            a.sample(500, &mut x);
            b.sample(500, &mut y);
            assert_eq!(x, y);
        }
    }
}
