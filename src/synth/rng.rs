//! A small seeded generator (SplitMix64) and a counter-based hash, so that every random choice
//! of a scene, a camera pose or a noisy pixel is a pure function of (seed, what, index): the
//! frames come out bit-identical whatever the number of threads that render them.

/// The SplitMix64 finaliser: a bijective 64-bit mix with good avalanche.
#[inline]
pub fn mix64(mut x: u64) -> u64 {
    x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^ (x >> 31)
}

const GOLDEN_GAMMA: u64 = 0x9e37_79b9_7f4a_7c15;

/// Independent streams of one seed: each use of randomness draws from its own.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub enum Stream {
    Scene = 1,
    Noise = 2,
    Sensor = 3,
    /// Per episode: its family, sensor and camera.
    Conditions = 4,
}

/// SplitMix64 (Steele, Lea, Flood 2014): tiny, fast and plenty for procedural content.
#[derive(Debug, Clone)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        SplitMix64 { state: seed }
    }

    /// The generator for item `index` of `stream` under `seed`.
    pub fn derive(seed: u64, stream: Stream, index: u64) -> Self {
        SplitMix64::new(hash3(seed, stream as u64, index))
    }

    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(GOLDEN_GAMMA);
        mix64(self.state)
    }

    /// Uniform in [0, 1), 24 random bits (exactly representable in f32).
    #[inline]
    pub fn unit(&mut self) -> f32 {
        unit_from_bits(self.next_u64())
    }

    /// Uniform in [lo, hi).
    #[inline]
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }

    /// Uniform integer in lo..=hi.
    #[inline]
    pub fn int(&mut self, lo: u32, hi: u32) -> u32 {
        let span = (hi - lo) as u64 + 1;
        lo + (((self.next_u64() >> 32) * span) >> 32) as u32
    }

    #[inline]
    pub fn chance(&mut self, p: f32) -> bool {
        self.unit() < p
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f32 {
        normal_from_bits(self.next_u64())
    }
}

/// The index below `n` that a uniform 64-bit `draw` picks (its top 32 bits, scaled).
#[inline]
pub fn index_below(draw: u64, n: usize) -> usize {
    (((draw >> 32) * n as u64) >> 32) as usize
}

/// Hash of three words, for counter-based draws (one per pixel).
#[inline]
pub fn hash3(a: u64, b: u64, c: u64) -> u64 {
    mix64(mix64(mix64(a ^ GOLDEN_GAMMA).wrapping_add(b)).wrapping_add(c))
}

/// Uniform in [0, 1) from the top 24 bits.
#[inline]
pub fn unit_from_bits(bits: u64) -> f32 {
    (bits >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
}

/// A standard normal from 64 random bits (two 32-bit uniforms through Box-Muller).
#[inline]
pub fn normal_from_bits(bits: u64) -> f32 {
    // (0, 1]: ln never sees 0.
    let u1 = ((bits >> 40) as f32 + 1.0) * (1.0 / (1u64 << 24) as f32);
    let u2 = ((bits >> 8) & 0xff_ffff) as f32 * (1.0 / (1u64 << 24) as f32);
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_in_range_and_repeatable() {
        let mut a = SplitMix64::derive(7, Stream::Scene, 3);
        let mut b = SplitMix64::derive(7, Stream::Scene, 3);
        let mut c = SplitMix64::derive(7, Stream::Scene, 4);
        let xs: Vec<u64> = (0..100).map(|_| a.next_u64()).collect();
        let ys: Vec<u64> = (0..100).map(|_| b.next_u64()).collect();
        let zs: Vec<u64> = (0..100).map(|_| c.next_u64()).collect();
        assert_eq!(xs, ys);
        assert_ne!(xs, zs);
        let mut r = SplitMix64::new(1);
        for _ in 0..10_000 {
            let u = r.unit();
            assert!((0.0..1.0).contains(&u));
            let k = r.int(2, 5);
            assert!((2..=5).contains(&k));
        }
    }

    #[test]
    fn normal_has_unit_variance() {
        let mut r = SplitMix64::new(42);
        let n = 20_000;
        let xs: Vec<f64> = (0..n).map(|_| r.normal() as f64).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "variance {var}");
    }
}
