//! Reconstruction errors as the paper's tables report them, and what a robot cares about.
//!
//! An [`ErrorSums`] collects sums over frames (and merges across threads); [`ErrorSums::summary`]
//! turns them into an [`ErrorSummary`]:
//! - `mse_255`: per-pixel MSE on the paper's 0..255 scale (values / max range * 255), pooled over
//!   every valid pixel of every frame: the reading of the paper's numbers that REFERENCE.md finds
//!   most likely;
//! - `mse_m2`, `mae_m`: the same pixels in metres;
//! - `image_sse_unit`: the other reading of the paper, the mean over frames of each frame's sum of
//!   squared errors on the [0, 1] scale (the training loss);
//! - `over_claim`: share of valid pixels where the prediction is more than
//!   [`OVER_CLAIM_MARGIN_M`] beyond the truth, i.e. claims free space that is not there, and
//!   `over_claim_0_5m` the same beyond [`LARGE_OVER_CLAIM_MARGIN_M`];
//! - `mae_by_band_m`: MAE by the truth's distance band, [`DISTANCE_BANDS`].
//!
//! A pixel counts when its truth is finite and above 0: invalid pixels (truth 0, as both the
//! preprocessed input and the collision image mark them) are left out, as in the paper's masked
//! loss. Predictions are metres; +Inf (no return) reads as max range, NaN as 0.

use std::collections::BTreeMap;

use crate::{Error, Result};

/// How far (metres) beyond the truth a prediction may be before it counts as an over-claim.
pub const OVER_CLAIM_MARGIN_M: f32 = 0.05;
/// The second, coarser over-claim margin (metres): a claim a robot at speed would fly into.
pub const LARGE_OVER_CLAIM_MARGIN_M: f32 = 0.5;

/// A distance band of the truth: `[from_m, to_m)`; the last one reaches to any range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DistanceBand {
    pub name: &'static str,
    pub from_m: f32,
    pub to_m: f32,
}

/// The bands MAE is broken down by: 0-2, 2-5 and 5-10 m (the last includes max range and
/// anything beyond it when `--max-range` is larger than 10 m).
pub const DISTANCE_BANDS: [DistanceBand; 3] = [
    DistanceBand {
        name: "0-2",
        from_m: 0.0,
        to_m: 2.0,
    },
    DistanceBand {
        name: "2-5",
        from_m: 2.0,
        to_m: 5.0,
    },
    DistanceBand {
        name: "5-10",
        from_m: 5.0,
        to_m: f32::INFINITY,
    },
];

fn band_of(truth_m: f32) -> usize {
    DISTANCE_BANDS
        .iter()
        .position(|b| truth_m < b.to_m)
        .unwrap_or(DISTANCE_BANDS.len() - 1)
}

/// Sums over frames of the errors of one method against one truth. Add frames with
/// [`ErrorSums::add_image`]; combine partial sums (threads, files) with [`ErrorSums::merge`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ErrorSums {
    pub max_range_m: f32,
    pub images: u64,
    pub valid_pixels: u64,
    pub sum_squared_m2: f64,
    pub sum_abs_m: f64,
    /// Sum over images of each image's sum of squared errors on the [0, 1] scale.
    pub sum_image_sse_unit: f64,
    pub over_claims: u64,
    /// Pixels more than [`LARGE_OVER_CLAIM_MARGIN_M`] beyond the truth.
    #[serde(default)]
    pub large_over_claims: u64,
    pub band_pixels: [u64; 3],
    pub band_sum_abs_m: [f64; 3],
    /// Sum of the signed errors (prediction - truth) per band: above zero the method claims
    /// more free space than there is on the band's pixels on average, below it less.
    #[serde(default)]
    pub band_sum_error_m: [f64; 3],
    /// Each frame's own over-claim rate (> [`OVER_CLAIM_MARGIN_M`]), for the spread over frames
    /// (a robot lives frame by frame); frames without a valid pixel are left out.
    #[serde(default)]
    pub frame_over_claims: Vec<f32>,
}

/// What [`ErrorSums`] amount to; `None` where no pixel counted.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ErrorSummary {
    pub images: u64,
    pub valid_pixels: u64,
    pub mse_255: Option<f64>,
    pub mse_m2: Option<f64>,
    pub mae_m: Option<f64>,
    pub image_sse_unit: Option<f64>,
    pub over_claim: Option<f64>,
    /// Share of valid pixels more than [`LARGE_OVER_CLAIM_MARGIN_M`] beyond the truth.
    #[serde(default)]
    pub over_claim_0_5m: Option<f64>,
    /// Band name ("0-2", "2-5", "5-10") to MAE in metres, for each of [`DISTANCE_BANDS`]
    /// (the names sort in distance order).
    pub mae_by_band_m: BTreeMap<String, Option<f64>>,
    /// Band name to the mean signed error (prediction - truth) in metres: where a method errs
    /// towards claiming free space (above zero) or towards caution (below).
    #[serde(default)]
    pub bias_by_band_m: BTreeMap<String, Option<f64>>,
    /// Band name to how many valid pixels fell in it.
    pub band_pixels: BTreeMap<String, u64>,
    /// 95th percentile over frames of each frame's over-claim rate (> 5 cm).
    #[serde(default)]
    pub over_claim_frame_p95: Option<f64>,
}

impl ErrorSums {
    /// Empty sums for values whose max range (the 255 of the paper's scale) is `max_range_m`.
    pub fn new(max_range_m: f32) -> Self {
        ErrorSums {
            max_range_m,
            images: 0,
            valid_pixels: 0,
            sum_squared_m2: 0.0,
            sum_abs_m: 0.0,
            sum_image_sse_unit: 0.0,
            over_claims: 0,
            large_over_claims: 0,
            band_pixels: [0; 3],
            band_sum_abs_m: [0.0; 3],
            band_sum_error_m: [0.0; 3],
            frame_over_claims: Vec::new(),
        }
    }

    /// Adds one image: `prediction_m` against `truth_m`, both row-major metres of equal length.
    pub fn add_image(&mut self, prediction_m: &[f32], truth_m: &[f32]) -> Result<()> {
        if prediction_m.len() != truth_m.len() {
            return Err(Error::usage(format!(
                "metrics: prediction has {} pixels, truth {}",
                prediction_m.len(),
                truth_m.len()
            )));
        }
        let mut image_sse_m2 = 0.0f64;
        let (valid_before, over_before) = (self.valid_pixels, self.over_claims);
        for (&p, &t) in prediction_m.iter().zip(truth_m) {
            if !(t.is_finite() && t > 0.0) {
                continue;
            }
            let p = if p == f32::INFINITY {
                self.max_range_m
            } else if p.is_nan() {
                0.0
            } else {
                p
            };
            let error = p as f64 - t as f64;
            let abs = error.abs();
            self.valid_pixels += 1;
            image_sse_m2 += error * error;
            self.sum_abs_m += abs;
            if p > t + OVER_CLAIM_MARGIN_M {
                self.over_claims += 1;
            }
            if p > t + LARGE_OVER_CLAIM_MARGIN_M {
                self.large_over_claims += 1;
            }
            let b = band_of(t);
            self.band_pixels[b] += 1;
            self.band_sum_abs_m[b] += abs;
            self.band_sum_error_m[b] += error;
        }
        let valid = self.valid_pixels - valid_before;
        if valid > 0 {
            self.frame_over_claims
                .push(((self.over_claims - over_before) as f64 / valid as f64) as f32);
        }
        self.sum_squared_m2 += image_sse_m2;
        let scale = self.max_range_m as f64;
        self.sum_image_sse_unit += image_sse_m2 / (scale * scale);
        self.images += 1;
        Ok(())
    }

    /// Adds another set of sums (another thread's frames) to these.
    pub fn merge(&mut self, other: &ErrorSums) -> Result<()> {
        if other.max_range_m != self.max_range_m {
            return Err(Error::usage(format!(
                "metrics: cannot merge sums at max range {} m with sums at {} m",
                other.max_range_m, self.max_range_m
            )));
        }
        self.images += other.images;
        self.valid_pixels += other.valid_pixels;
        self.sum_squared_m2 += other.sum_squared_m2;
        self.sum_abs_m += other.sum_abs_m;
        self.sum_image_sse_unit += other.sum_image_sse_unit;
        self.over_claims += other.over_claims;
        self.large_over_claims += other.large_over_claims;
        for b in 0..DISTANCE_BANDS.len() {
            self.band_pixels[b] += other.band_pixels[b];
            self.band_sum_abs_m[b] += other.band_sum_abs_m[b];
            self.band_sum_error_m[b] += other.band_sum_error_m[b];
        }
        self.frame_over_claims
            .extend_from_slice(&other.frame_over_claims);
        Ok(())
    }

    /// The metrics these sums give.
    pub fn summary(&self) -> ErrorSummary {
        let per_pixel = |sum: f64| (self.valid_pixels > 0).then(|| sum / self.valid_pixels as f64);
        let mse_m2 = per_pixel(self.sum_squared_m2);
        let to_255 = 255.0 / self.max_range_m as f64;
        let by_band = |sums: &[f64; 3]| -> BTreeMap<String, Option<f64>> {
            DISTANCE_BANDS
                .iter()
                .enumerate()
                .map(|(b, band)| {
                    let n = self.band_pixels[b];
                    (band.name.to_string(), (n > 0).then(|| sums[b] / n as f64))
                })
                .collect()
        };
        ErrorSummary {
            images: self.images,
            valid_pixels: self.valid_pixels,
            mse_255: mse_m2.map(|m| m * to_255 * to_255),
            mse_m2,
            mae_m: per_pixel(self.sum_abs_m),
            image_sse_unit: (self.images > 0).then(|| self.sum_image_sse_unit / self.images as f64),
            over_claim: per_pixel(self.over_claims as f64),
            over_claim_0_5m: per_pixel(self.large_over_claims as f64),
            mae_by_band_m: by_band(&self.band_sum_abs_m),
            bias_by_band_m: by_band(&self.band_sum_error_m),
            band_pixels: DISTANCE_BANDS
                .iter()
                .enumerate()
                .map(|(b, band)| (band.name.to_string(), self.band_pixels[b]))
                .collect(),
            over_claim_frame_p95: (!self.frame_over_claims.is_empty()).then(|| {
                let rates: Vec<f64> = self.frame_over_claims.iter().map(|r| *r as f64).collect();
                quantile(&rates, 0.95)
            }),
        }
    }
}

impl ErrorSummary {
    /// The MAE of one band by name ("0-2", "2-5", "5-10").
    pub fn band_mae_m(&self, name: &str) -> Option<f64> {
        self.mae_by_band_m.get(name).copied().flatten()
    }
}

/// The `q` quantile (0..1) of `values` (nearest rank); 0 for none.
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let rank = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len());
    v[rank - 1]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bands_split_at_2_and_5_metres() {
        assert_eq!(band_of(0.3), 0);
        assert_eq!(band_of(1.999), 0);
        assert_eq!(band_of(2.0), 1);
        assert_eq!(band_of(4.99), 1);
        assert_eq!(band_of(5.0), 2);
        assert_eq!(band_of(10.0), 2);
        assert_eq!(band_of(25.0), 2);
    }

    #[test]
    fn the_spread_over_frames_is_kept_through_merges() {
        let mut a = ErrorSums::new(10.0);
        let mut b = ErrorSums::new(10.0);
        // 19 frames that never over-claim, one that over-claims on half its pixels.
        for _ in 0..19 {
            a.add_image(&[1.0, 2.0], &[1.0, 2.0]).unwrap();
        }
        b.add_image(&[1.5, 2.0], &[1.0, 2.0]).unwrap();
        b.add_image(&[1.5], &[0.0]).unwrap();
        a.merge(&b).unwrap();
        let s = a.summary();
        assert_eq!(
            a.frame_over_claims.len(),
            20,
            "the frame without valid pixels is left out"
        );
        assert_eq!(s.over_claim_frame_p95, Some(0.0));
        a.add_image(&[1.5, 2.5], &[1.0, 2.0]).unwrap();
        assert_eq!(a.summary().over_claim_frame_p95, Some(0.5));
        assert_eq!(ErrorSums::new(10.0).summary().over_claim_frame_p95, None);
    }

    #[test]
    fn empty_sums_have_no_metrics() {
        let s = ErrorSums::new(10.0).summary();
        assert_eq!(s.mse_255, None);
        assert_eq!(s.over_claim, None);
        assert!(s.mae_by_band_m.values().all(|v| v.is_none()));
        assert_eq!(s.mae_by_band_m.len(), 3);
    }
}
