//! Training-time augmentation (`dce train --augment`), applied at the network's input size.
//!
//! - Horizontal flip (half the samples) of the input and its target together, only when the
//!   principal point is centred: then the mirrored image is what the same camera would see of
//!   the mirrored scene, and the collision image mirrors with it.
//! - Invalid-pixel dropouts in the input: vertical bands like stereo shadows beside foreground
//!   edges, and scattered single pixels.
//! - Depth noise in the input growing with depth squared (stereo: sigma = k d^2).
//!
//! Only the flip touches the target: the network learns to see through holes and noise.

use super::rng::Rng;
use crate::{DepthImage, Intrinsics, RangeLimits};

/// What `--augment` does; [`AugmentOptions::standard`] is the default.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AugmentOptions {
    pub flip: bool,
    /// Chance that a sample gets dropout bands.
    pub band_probability: f64,
    /// Largest share of pixels dropped one by one.
    pub max_pixel_dropout: f64,
    /// Noise sigma per metre squared of depth (0.005: 0.5 cm at 1 m, 50 cm at 10 m).
    pub noise_per_m2: f64,
}

impl AugmentOptions {
    pub fn standard() -> Self {
        AugmentOptions {
            flip: true,
            band_probability: 0.5,
            max_pixel_dropout: 0.02,
            noise_per_m2: 0.005,
        }
    }
}

/// Whether a camera's principal point sits at the image centre (within a pixel).
pub fn principal_point_centred(k: &Intrinsics) -> bool {
    (k.cx - (k.width as f64 - 1.0) / 2.0).abs() <= 1.0 && (k.cx - k.width as f64 / 2.0).abs() <= 1.0
}

/// Mirrors every row (left-right).
pub(crate) fn flip_rows(img: &mut DepthImage) {
    let w = img.width as usize;
    if w == 0 {
        return;
    }
    for row in img.depth_m.chunks_exact_mut(w) {
        row.reverse();
    }
}

/// Augments one sample in place: `input` is the depth the network reads, `target` what it
/// must reconstruct (collision image or clean depth), both at the size `intrinsics` describe.
pub fn augment(
    input: &mut DepthImage,
    target: &mut DepthImage,
    intrinsics: &Intrinsics,
    limits: RangeLimits,
    opts: &AugmentOptions,
    rng: &mut Rng,
) {
    let (w, h) = (input.width as usize, input.height as usize);
    if opts.flip && principal_point_centred(intrinsics) && rng.uniform() < 0.5 {
        flip_rows(input);
        flip_rows(target);
    }
    if rng.uniform() < opts.band_probability && w > 0 && h > 0 {
        let bands = 1 + rng.below(3) as usize;
        for _ in 0..bands {
            let bw = 1 + rng.below((w as u64 / 25).max(1)) as usize;
            let bh = (h / 5).max(1) + rng.below((h as u64 * 3 / 5).max(1)) as usize;
            let u0 = rng.below(w as u64) as usize;
            let v0 = rng.below(h as u64) as usize;
            for v in v0..(v0 + bh).min(h) {
                for u in u0..(u0 + bw).min(w) {
                    input.depth_m[v * w + u] = 0.0;
                }
            }
        }
    }
    let pixel_rate = rng.uniform() * opts.max_pixel_dropout;
    let sigma_k = opts.noise_per_m2;
    for d in input.depth_m.iter_mut() {
        if pixel_rate > 0.0 && rng.uniform() < pixel_rate {
            *d = 0.0;
            continue;
        }
        if *d > 0.0 && d.is_finite() && sigma_k > 0.0 {
            let depth = *d as f64;
            let noisy = depth + sigma_k * depth * depth * rng.normal();
            *d = DepthImage::canonical(noisy as f32, limits);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(w: u32, h: u32) -> DepthImage {
        DepthImage {
            width: w,
            height: h,
            depth_m: (0..w * h).map(|i| 1.0 + (i % w) as f32 * 0.5).collect(),
        }
    }

    #[test]
    fn flips_only_centred_cameras_and_keeps_targets_clean() {
        let limits = RangeLimits::default();
        let centred = Intrinsics::from_hfov(16, 8, 90.0);
        let mut off = centred;
        off.cx = 3.0;
        let opts = AugmentOptions {
            band_probability: 0.0,
            max_pixel_dropout: 0.0,
            noise_per_m2: 0.0,
            ..AugmentOptions::standard()
        };
        let (mut flipped, mut never) = (0, 0);
        for seed in 0..40 {
            let (mut x, mut t) = (ramp(16, 8), ramp(16, 8));
            augment(&mut x, &mut t, &centred, limits, &opts, &mut Rng::new(seed));
            assert_eq!(x, t, "the flip moves input and target together");
            if x != ramp(16, 8) {
                flipped += 1;
                assert_eq!(x.get(0, 0), ramp(16, 8).get(15, 0));
            }
            let (mut x, mut t) = (ramp(16, 8), ramp(16, 8));
            augment(&mut x, &mut t, &off, limits, &opts, &mut Rng::new(seed));
            if x == ramp(16, 8) {
                never += 1;
            }
        }
        assert!(flipped > 5 && flipped < 35, "{flipped}");
        assert_eq!(never, 40);
    }

    #[test]
    fn noise_grows_with_depth_and_dropouts_make_invalid_pixels() {
        let limits = RangeLimits::default();
        let k = Intrinsics::from_hfov(200, 100, 90.0);
        let opts = AugmentOptions {
            flip: false,
            band_probability: 1.0,
            ..AugmentOptions::standard()
        };
        let near = DepthImage {
            width: 200,
            height: 100,
            depth_m: vec![1.0; 20000],
        };
        let far = DepthImage {
            width: 200,
            height: 100,
            depth_m: vec![8.0; 20000],
        };
        let spread = |img: &DepthImage| {
            let v: Vec<f64> = img
                .depth_m
                .iter()
                .filter(|d| **d > 0.0 && d.is_finite())
                .map(|d| *d as f64)
                .collect();
            let m = v.iter().sum::<f64>() / v.len() as f64;
            (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
        };
        let (mut xn, mut tn) = (near.clone(), near.clone());
        augment(&mut xn, &mut tn, &k, limits, &opts, &mut Rng::new(3));
        let (mut xf, mut tf) = (far.clone(), far.clone());
        augment(&mut xf, &mut tf, &k, limits, &opts, &mut Rng::new(3));
        assert_eq!(tn, near);
        assert_eq!(tf, far);
        let (sn, sf) = (spread(&xn), spread(&xf));
        assert!((sn - 0.005).abs() < 0.002, "{sn}");
        assert!((sf - 0.32).abs() < 0.05, "{sf}");
        assert!(
            xn.depth_m.contains(&0.0),
            "dropout bands leave invalid pixels"
        );
    }
}
