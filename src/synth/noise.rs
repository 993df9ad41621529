//! A stereo-like depth noise model: Gaussian error whose deviation grows with depth squared
//! (disparity quantisation), isolated random dropouts, and more dropouts at depth edges where
//! stereo matching fails. Every draw is a hash of (seed, frame, pixel): thread-count independent.

use rayon::prelude::*;

use super::rng::{hash3, normal_from_bits, unit_from_bits, Stream};
use crate::DepthImage;

/// Parameters of the noise; [`NoiseModel::default`] is close to a consumer stereo camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoiseModel {
    /// Standard deviation in metres at 1 m; at depth z it is `sigma_at_1m_m * z^2`.
    pub sigma_at_1m_m: f32,
    /// Probability that any pixel returns nothing valid (0).
    pub dropout: f32,
    /// Probability of a dropout at a depth edge (a 4-neighbour more than `edge_jump` relatively nearer or farther).
    pub edge_dropout: f32,
    pub edge_jump: f32,
}

impl Default for NoiseModel {
    fn default() -> Self {
        NoiseModel {
            sigma_at_1m_m: 0.003,
            dropout: 0.01,
            edge_dropout: 0.35,
            edge_jump: 0.1,
        }
    }
}

impl NoiseModel {
    /// The noisy version of a clean raw image (finite depths, +Inf for no hit). Dropouts are 0.0
    /// (invalid); no-hit pixels stay +Inf.
    pub fn apply(&self, clean: &DepthImage, seed: u64, frame: u64) -> DepthImage {
        let (w, h) = (clean.width as usize, clean.height as usize);
        let src = &clean.depth_m;
        let key = hash3(seed, Stream::Noise as u64, frame);
        let mut out = src.clone();
        if w == 0 {
            return DepthImage {
                width: clean.width,
                height: clean.height,
                depth_m: out,
            };
        }
        out.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
            for (u, px) in row.iter_mut().enumerate() {
                let d = src[v * w + u];
                if !d.is_finite() {
                    continue;
                }
                let i = (v * w + u) as u64;
                let drop_draw = unit_from_bits(hash3(key, i, 0));
                let edge = [(0isize, -1isize), (0, 1), (-1, 0), (1, 0)]
                    .iter()
                    .any(|(du, dv)| {
                        let (nu, nv) = (u as isize + du, v as isize + dv);
                        if nu < 0 || nv < 0 || nu as usize >= w || nv as usize >= h {
                            return false;
                        }
                        let n = src[nv as usize * w + nu as usize];
                        !n.is_finite() || (n - d).abs() > self.edge_jump * d.min(n)
                    });
                let p = if edge {
                    self.edge_dropout.max(self.dropout)
                } else {
                    self.dropout
                };
                if drop_draw < p {
                    *px = 0.0;
                    continue;
                }
                let noisy = d + self.sigma_at_1m_m * d * d * normal_from_bits(hash3(key, i, 1));
                *px = if noisy > 0.0 { noisy } else { 0.0 };
            }
        });
        DepthImage {
            width: clean.width,
            height: clean.height,
            depth_m: out,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_grows_with_depth_squared() {
        let n = 200u32;
        let model = NoiseModel {
            dropout: 0.0,
            edge_dropout: 0.0,
            ..NoiseModel::default()
        };
        let spread = |z: f32| {
            let clean = DepthImage {
                width: n,
                height: n,
                depth_m: vec![z; (n * n) as usize],
            };
            let noisy = model.apply(&clean, 3, 0);
            let var = noisy
                .depth_m
                .iter()
                .map(|d| ((d - z) as f64).powi(2))
                .sum::<f64>()
                / (n * n) as f64;
            var.sqrt()
        };
        let (s2, s8) = (spread(2.0), spread(8.0));
        assert!((s2 / (0.003 * 4.0) - 1.0).abs() < 0.05, "sigma at 2 m {s2}");
        assert!((s8 / s2 - 16.0).abs() < 1.0, "ratio {}", s8 / s2);
    }

    #[test]
    fn drops_more_at_edges_and_keeps_no_hits() {
        let (w, h) = (100u32, 100u32);
        // Left half at 2 m, right half no hit.
        let depth: Vec<f32> = (0..w * h)
            .map(|i| if i % w < w / 2 { 2.0 } else { f32::INFINITY })
            .collect();
        let clean = DepthImage {
            width: w,
            height: h,
            depth_m: depth,
        };
        let noisy = NoiseModel::default().apply(&clean, 9, 1);
        let dropped = |u: u32| (0..h).filter(|v| noisy.get(u, *v) == 0.0).count();
        assert!(
            dropped(w / 2 - 1) > 20,
            "edge column dropouts {}",
            dropped(w / 2 - 1)
        );
        assert!(dropped(10) < 8, "interior column dropouts {}", dropped(10));
        assert!((w / 2..w).all(|u| (0..h).all(|v| noisy.get(u, v) == f32::INFINITY)));
        assert_eq!(noisy, NoiseModel::default().apply(&clean, 9, 1));
        assert_ne!(noisy, NoiseModel::default().apply(&clean, 9, 2));
    }
}
