//! Calibrated free space: split conformal margins per band of predicted distance.
//!
//! A collision encoder's reconstruction is a regression: without a margin it claims more free
//! space than there is on about half the pixels, by bias and noise. On calibration pairs the
//! model never trained on, the (1 - alpha) quantile of `prediction - truth` over valid pixels is a
//! margin: subtracting it keeps the share of pixels whose claim exceeds the truth at or below
//! alpha on data exchangeable with the calibration set (split conformal prediction). Margins are
//! taken per band of *predicted* distance (what is known at run time), so the rate holds per band.
//!
//! Residuals go into fixed 1 mm histograms per band: memory is bounded by the bins, not by the
//! number of pixels, and a quantile read off the upper edge of its bin errs on the safe side.

use crate::metrics::OVER_CLAIM_MARGIN_M as OVER_CLAIM_M;
use crate::{Error, Result};

/// Default band edges of predicted distance, in metres (the last band runs to the max range).
pub const DEFAULT_BAND_EDGES_M: [f32; 8] = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 7.0, 9.0];

/// Residual histogram resolution and span: 1 mm bins over +-`RESIDUAL_SPAN_M`.
const BIN_M: f64 = 0.001;
const RESIDUAL_SPAN_M: f64 = 12.0;

/// Margins stored in a model file (`dce.calibration`, JSON).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Calibration {
    /// The over-claim rate the margins keep to, per band (e.g. 0.05).
    pub alpha: f64,
    /// Lower edges of the bands of predicted distance, metres, ascending from 0.
    pub band_edges_m: Vec<f32>,
    /// Metres subtracted from a prediction in each band (never negative).
    pub margins_m: Vec<f32>,
    /// Calibration pixels per band.
    pub pixels: Vec<u64>,
    /// Calibration frames.
    pub frames: u64,
    /// Fingerprint of the calibration data (as a model's `dce.training_data`).
    pub data: String,
}

impl Calibration {
    /// The band of a predicted distance.
    pub fn band_of(&self, predicted_m: f32) -> usize {
        band_index(&self.band_edges_m, predicted_m)
    }

    /// The conservative distance for a prediction: the prediction less its band's margin, at
    /// least 0. Invalid (<= 0) predictions stay as they are.
    pub fn apply(&self, predicted_m: f32) -> f32 {
        if predicted_m.is_nan() || predicted_m <= 0.0 {
            return predicted_m;
        }
        (predicted_m - self.margins_m[self.band_of(predicted_m)]).max(0.0)
    }

    /// A copy of an image with [`Calibration::apply`] on every pixel: what a planner flies on.
    pub fn conservative(&self, values_m: &[f32]) -> Vec<f32> {
        values_m.iter().map(|&v| self.apply(v)).collect()
    }

    /// Checks a calibration read from a file.
    pub fn check(&self) -> std::result::Result<(), String> {
        let n = self.band_edges_m.len();
        if n == 0 || self.margins_m.len() != n || self.pixels.len() != n {
            return Err(format!(
                "{} band edges, {} margins and {} pixel counts: need the same number, at least one",
                n,
                self.margins_m.len(),
                self.pixels.len()
            ));
        }
        if self.band_edges_m[0] != 0.0 || self.band_edges_m.windows(2).any(|w| w[1] <= w[0]) {
            return Err(format!(
                "band edges {:?} must start at 0 and ascend",
                self.band_edges_m
            ));
        }
        if self.margins_m.iter().any(|m| !(m.is_finite() && *m >= 0.0)) {
            return Err(format!(
                "margins {:?} must be finite and >= 0",
                self.margins_m
            ));
        }
        if !(self.alpha > 0.0 && self.alpha < 1.0) {
            return Err(format!("alpha {} must lie in (0, 1)", self.alpha));
        }
        Ok(())
    }
}

fn band_index(edges: &[f32], v: f32) -> usize {
    edges.iter().rposition(|&e| v >= e).unwrap_or(0)
}

/// Accumulates `prediction - truth` residuals per band of prediction.
#[derive(Debug, Clone)]
pub struct Calibrator {
    edges: Vec<f32>,
    bins: Vec<Vec<u64>>,
    frames: u64,
}

impl Calibrator {
    pub fn new(band_edges_m: &[f32]) -> Result<Self> {
        if band_edges_m.is_empty()
            || band_edges_m[0] != 0.0
            || band_edges_m.windows(2).any(|w| w[1] <= w[0])
        {
            return Err(Error::usage(format!(
                "band edges {band_edges_m:?}: need ascending metres starting at 0"
            )));
        }
        let nbins = (2.0 * RESIDUAL_SPAN_M / BIN_M).round() as usize + 1;
        Ok(Calibrator {
            edges: band_edges_m.to_vec(),
            bins: vec![vec![0; nbins]; band_edges_m.len()],
            frames: 0,
        })
    }

    /// Adds one frame: predicted and true distances in metres, pixel for pixel. Pixels whose
    /// truth is not a valid distance (<= 0 or not finite) are left out, as the loss leaves them out.
    pub fn add(&mut self, predicted_m: &[f32], truth_m: &[f32]) -> Result<()> {
        if predicted_m.len() != truth_m.len() {
            return Err(Error::usage(format!(
                "calibration: prediction has {} pixels, truth {}",
                predicted_m.len(),
                truth_m.len()
            )));
        }
        let nbins = self.bins[0].len();
        for (&p, &t) in predicted_m.iter().zip(truth_m) {
            if !(t > 0.0 && t.is_finite() && p.is_finite()) {
                continue;
            }
            let band = band_index(&self.edges, p);
            let r = (p as f64 - t as f64).clamp(-RESIDUAL_SPAN_M, RESIDUAL_SPAN_M);
            let bin = (((r + RESIDUAL_SPAN_M) / BIN_M).ceil() as usize).min(nbins - 1);
            self.bins[band][bin] += 1;
        }
        self.frames += 1;
        Ok(())
    }

    /// The margins for over-claim rate `alpha`. A band with too few pixels for its quantile
    /// (fewer than 1/alpha) takes the quantile of all pixels together.
    pub fn finish(&self, alpha: f64, data: &str) -> Result<Calibration> {
        if !(alpha > 0.0 && alpha < 1.0) {
            return Err(Error::usage(format!(
                "--alpha {alpha}: need a rate in (0, 1)"
            )));
        }
        let nbins = self.bins[0].len();
        let mut all = vec![0u64; nbins];
        for b in &self.bins {
            for (a, &c) in all.iter_mut().zip(b) {
                *a += c;
            }
        }
        let total: u64 = all.iter().sum();
        if total == 0 {
            return Err(Error::usage(
                "calibration: no valid pixels in the calibration data".to_string(),
            ));
        }
        let global = quantile_upper(&all, alpha).unwrap_or(0.0);
        let pixels: Vec<u64> = self.bins.iter().map(|b| b.iter().sum()).collect();
        let margins_m = self
            .bins
            .iter()
            .zip(&pixels)
            .map(|(b, &n)| {
                let q = if (n as f64) * alpha < 1.0 {
                    global
                } else {
                    quantile_upper(b, alpha).unwrap_or(global)
                };
                q.max(0.0) as f32
            })
            .collect();
        Ok(Calibration {
            alpha,
            band_edges_m: self.edges.clone(),
            margins_m,
            pixels,
            frames: self.frames,
            data: data.to_string(),
        })
    }
}

/// The split-conformal (1 - alpha) quantile of a residual histogram: the upper edge of the bin
/// holding the ceil((n + 1)(1 - alpha))-th smallest residual, in metres.
fn quantile_upper(bins: &[u64], alpha: f64) -> Option<f64> {
    let n: u64 = bins.iter().sum();
    if n == 0 {
        return None;
    }
    let rank = (((n + 1) as f64) * (1.0 - alpha)).ceil().min(n as f64) as u64;
    let mut seen = 0u64;
    for (i, &c) in bins.iter().enumerate() {
        seen += c;
        if seen >= rank {
            return Some(i as f64 * BIN_M - RESIDUAL_SPAN_M);
        }
    }
    Some(RESIDUAL_SPAN_M)
}

/// What calibrating a model on some pairs found.
#[derive(Debug, Clone, serde::Serialize)]
pub struct CalibrationReport {
    pub calibration: Calibration,
    /// Share of valid pixels claiming more than 5 cm too much free space, before and after the
    /// margins, on the calibration pairs themselves (after: at most alpha by construction, up to
    /// the 1 mm bins).
    pub over_claim_raw: f64,
    pub over_claim_calibrated: f64,
}

/// Calibrates a DCE on (depth, collision image) pairs at the model's input size, in batches of
/// `batch` frames (memory bounded by a batch and the histograms).
pub fn calibrate<I>(
    model: &super::Model,
    pairs: I,
    band_edges_m: &[f32],
    alpha: f64,
    data: &str,
    batch: usize,
) -> Result<CalibrationReport>
where
    I: IntoIterator<Item = Result<(crate::DepthImage, crate::DepthImage)>>,
{
    model.require_kind(super::ModelKind::Dce, "dce calibrate")?;
    let max = model.meta().limits.max_m;
    let mut cal = Calibrator::new(band_edges_m)?;
    let mut over = OverClaim::default();
    let mut run = |pending: &mut Vec<(crate::DepthImage, crate::DepthImage)>| -> Result<()> {
        if pending.is_empty() {
            return Ok(());
        }
        let depths: Vec<crate::DepthImage> = pending.iter().map(|p| p.0.clone()).collect();
        for (pred, (_, truth)) in model
            .reconstruct(&depths)?
            .into_iter()
            .zip(pending.drain(..))
        {
            let truth = crate::baselines::baseline_input(&truth, max);
            cal.add(&pred, &truth)?;
            over.add_raw(&pred, &truth);
            over.keep(pred, truth);
        }
        Ok(())
    };
    let mut pending = Vec::new();
    for pair in pairs {
        pending.push(pair?);
        if pending.len() >= batch.max(1) {
            run(&mut pending)?;
        }
    }
    run(&mut pending)?;
    let calibration = cal.finish(alpha, data)?;
    let over_claim_calibrated = over.calibrated(&calibration);
    Ok(CalibrationReport {
        over_claim_raw: over.raw_rate(),
        over_claim_calibrated,
        calibration,
    })
}

/// Over-claim counts on the calibration pairs: raw as they stream, calibrated from a bounded
/// sample of frames kept for the check after the margins are known.
#[derive(Default)]
struct OverClaim {
    raw_over: u64,
    raw_valid: u64,
    sample: Vec<(Vec<f32>, Vec<f32>)>,
}

/// Frames kept to check the calibrated over-claim rate (memory: ~2 x 130 kB each at 240x135).
const CHECK_FRAMES: usize = 256;

impl OverClaim {
    fn add_raw(&mut self, p: &[f32], t: &[f32]) {
        for (&p, &t) in p.iter().zip(t) {
            if t > 0.0 {
                self.raw_valid += 1;
                if p > t + OVER_CLAIM_M {
                    self.raw_over += 1;
                }
            }
        }
    }
    fn keep(&mut self, p: Vec<f32>, t: Vec<f32>) {
        if self.sample.len() < CHECK_FRAMES {
            self.sample.push((p, t));
        }
    }
    fn raw_rate(&self) -> f64 {
        self.raw_over as f64 / self.raw_valid.max(1) as f64
    }
    fn calibrated(&self, c: &Calibration) -> f64 {
        let (mut over, mut valid) = (0u64, 0u64);
        for (p, t) in &self.sample {
            for (&p, &t) in p.iter().zip(t) {
                if t > 0.0 {
                    valid += 1;
                    if c.apply(p) > t + OVER_CLAIM_M {
                        over += 1;
                    }
                }
            }
        }
        over as f64 / valid.max(1) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn margins_keep_the_over_claim_rate_on_fresh_draws() {
        // Residuals uniform in [-1, 1] m around the truth in the near band, [-0.2, 0.6] far.
        let mut rng = crate::model::rng::Rng::derive(7, "cal", &[]);
        let mut cal = Calibrator::new(&[0.0, 5.0]).unwrap();
        let draw = |rng: &mut crate::model::rng::Rng, n: usize| {
            let mut p = Vec::new();
            let mut t = Vec::new();
            for i in 0..n {
                let truth = if i % 2 == 0 { 2.0 } else { 8.0 };
                let r = if truth < 5.0 {
                    rng.uniform() * 2.0 - 1.0
                } else {
                    rng.uniform() * 0.8 - 0.2
                };
                t.push(truth as f32);
                p.push((truth + r) as f32);
            }
            (p, t)
        };
        let (p, t) = draw(&mut rng, 20_000);
        cal.add(&p, &t).unwrap();
        let c = cal.finish(0.05, "x").unwrap();
        c.check().unwrap();
        // The near band's quantile of U(-1, 1) at 0.95 is 0.9; the far one's U(-0.2, 0.6) 0.56.
        assert!((c.margins_m[0] - 0.9).abs() < 0.03, "{:?}", c.margins_m);
        assert!((c.margins_m[1] - 0.56).abs() < 0.03, "{:?}", c.margins_m);
        let (p, t) = draw(&mut rng, 20_000);
        let over =
            p.iter().zip(&t).filter(|(&p, &t)| c.apply(p) > t).count() as f64 / p.len() as f64;
        assert!(over <= 0.06, "over-claim {over}");
        assert!(over >= 0.03, "margins far too wide: over-claim {over}");
    }

    #[test]
    fn margins_are_never_negative_and_invalid_pixels_are_ignored() {
        let mut cal = Calibrator::new(&DEFAULT_BAND_EDGES_M).unwrap();
        // An always-cautious model: prediction 0.5 m short; one invalid truth pixel.
        cal.add(&[1.5, 2.5, 3.5, 9.0], &[2.0, 3.0, 4.0, 0.0])
            .unwrap();
        let c = cal.finish(0.1, "x").unwrap();
        assert!(c.margins_m.iter().all(|&m| m == 0.0), "{:?}", c.margins_m);
        assert_eq!(c.pixels.iter().sum::<u64>(), 3);
        assert_eq!(c.apply(0.0), 0.0);
        assert!(Calibrator::new(&[1.0, 2.0]).is_err());
        assert!(cal.finish(1.5, "x").is_err());
    }
}
