//! A small seeded random number generator (SplitMix64) for training.
//!
//! Every random choice of a training run (initial weights, data order, augmentation, the
//! reparameterisation noise) comes from a generator derived from the run's seed and *where* the
//! choice is made (epoch, step, sample position), never from a running global state. That is
//! what makes `--resume` reproduce an uninterrupted run: nothing needs saving but the counters.

/// SplitMix64: fast, 64 bits of state, good enough statistics for noise and shuffling.
#[derive(Debug, Clone)]
pub struct Rng {
    state: u64,
}

const GOLDEN: u64 = 0x9e37_79b9_7f4a_7c15;

fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng {
            state: mix(seed ^ GOLDEN),
        }
    }

    /// A generator for one purpose (`tag`) at one place (`indices`, e.g. epoch and step).
    pub fn derive(seed: u64, tag: &str, indices: &[u64]) -> Self {
        let mut h = mix(seed.wrapping_add(GOLDEN));
        for b in tag.bytes() {
            h = mix(h ^ b as u64);
        }
        for &i in indices {
            h = mix(h.wrapping_add(GOLDEN) ^ i);
        }
        Rng::new(h)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(GOLDEN);
        mix(self.state)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform integer in [0, n); 0 when n == 0.
    pub fn below(&mut self, n: u64) -> u64 {
        if n == 0 {
            return 0;
        }
        // Multiply-shift: bias below 2^-64 * n, irrelevant here.
        ((self.next_u64() as u128 * n as u128) >> 64) as u64
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform(); // (0, 1]
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// Fisher-Yates shuffle.
    pub fn shuffle<T>(&mut self, items: &mut [T]) {
        for i in (1..items.len()).rev() {
            let j = self.below(i as u64 + 1) as usize;
            items.swap(i, j);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn derived_streams_are_reproducible_and_distinct() {
        let a: Vec<u64> = (0..4)
            .map(|_| Rng::derive(7, "eps", &[3]).next_u64())
            .collect();
        assert!(a.windows(2).all(|w| w[0] == w[1]));
        assert_ne!(
            Rng::derive(7, "eps", &[3]).next_u64(),
            Rng::derive(7, "eps", &[4]).next_u64()
        );
        assert_ne!(
            Rng::derive(7, "eps", &[3]).next_u64(),
            Rng::derive(8, "eps", &[3]).next_u64()
        );
        assert_ne!(
            Rng::derive(7, "eps", &[3]).next_u64(),
            Rng::derive(7, "aug", &[3]).next_u64()
        );
    }

    #[test]
    fn normal_has_unit_moments() {
        let mut r = Rng::new(1);
        let n = 20000;
        let xs: Vec<f64> = (0..n).map(|_| r.normal()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(
            mean.abs() < 0.03 && (var - 1.0).abs() < 0.05,
            "{mean} {var}"
        );
    }
}
