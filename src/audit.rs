//! Encoding that audits itself: the exact collision image is a function of the depth frame, so
//! on any log with depth the true free space of every pixel is known, with no labels. A
//! [`FrameAudit`] compares one frame's reconstruction (and conservative image) with it; a
//! [`LogAudit`] sums a log's frames and says whether the over-claim a calibrated model promises
//! (its alpha) held on that log.
//!
//! Frames within a log are correlated (a camera moves a little between frames), and pixels of
//! one frame even more: the test counts **blocks of consecutive frames** as its samples
//! ([`BLOCK_FRAMES`]), never pixels. The rate reached on a log is flagged when its mean over
//! blocks is above alpha by more than [`Z_FLAG`] standard errors of that mean.

pub use crate::metrics::quantile;
use crate::metrics::{LARGE_OVER_CLAIM_MARGIN_M, OVER_CLAIM_MARGIN_M};

/// Consecutive frames that count as one sample of the over-claim rate.
pub const BLOCK_FRAMES: usize = 8;
/// Standard errors above alpha at which a log is flagged (one-sided, about 1 % by chance).
pub const Z_FLAG: f64 = 2.33;
/// Fewer blocks than this and the audit does not judge.
pub const MIN_BLOCKS: usize = 3;
/// Band edges (lower, metres of predicted distance) of a model without calibration.
pub const DEFAULT_BAND_EDGES_M: [f32; 3] = [0.0, 2.0, 5.0];

/// Over-claim of one image against the truth: shares of valid pixels (truth > 0) claiming more
/// than 5 cm and more than 0.5 m of free space that is not there, overall and per band of the
/// *predicted* distance (the bands margins are calibrated in).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OverClaim {
    pub valid_pixels: u64,
    pub over_5cm: f64,
    pub over_50cm: f64,
    /// Valid pixels per band.
    pub band_pixels: Vec<u64>,
    /// Share of each band's pixels over-claiming by more than 5 cm (0 for an empty band).
    pub band_over_5cm: Vec<f64>,
}

impl OverClaim {
    /// `prediction_m` against `truth_m` (metres, same length), bands by `band_edges_m`.
    pub fn of(prediction_m: &[f32], truth_m: &[f32], band_edges_m: &[f32]) -> Self {
        let bands = band_edges_m.len().max(1);
        let mut band_pixels = vec![0u64; bands];
        let mut band_over = vec![0u64; bands];
        let (mut valid, mut over5, mut over50) = (0u64, 0u64, 0u64);
        for (&p, &t) in prediction_m.iter().zip(truth_m) {
            if !(t.is_finite() && t > 0.0) || p.is_nan() {
                continue;
            }
            valid += 1;
            let b = band_edges_m
                .iter()
                .rposition(|e| p >= *e)
                .unwrap_or(0)
                .min(bands - 1);
            band_pixels[b] += 1;
            if p > t + OVER_CLAIM_MARGIN_M {
                over5 += 1;
                band_over[b] += 1;
            }
            if p > t + LARGE_OVER_CLAIM_MARGIN_M {
                over50 += 1;
            }
        }
        let share = |n: u64, d: u64| if d > 0 { n as f64 / d as f64 } else { 0.0 };
        OverClaim {
            valid_pixels: valid,
            over_5cm: share(over5, valid),
            over_50cm: share(over50, valid),
            band_over_5cm: band_over
                .iter()
                .zip(&band_pixels)
                .map(|(o, n)| share(*o, *n))
                .collect(),
            band_pixels,
        }
    }
}

/// One frame's audit: the reconstruction's over-claim and, for a calibrated model asked for
/// it, the conservative image's.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FrameAudit {
    pub reconstruction: OverClaim,
    pub conservative: Option<OverClaim>,
}

/// A margin that follows the stream (adaptive conformal inference in its quantile-tracking
/// form, Gibbs & Candes 2021; Angelopoulos et al. 2023): after each frame the offset added to
/// the calibrated margins moves by `rate_m * (over-claim of that frame - alpha)`. Whatever the
/// shift, the mean over-claim of `T` frames is within `(offset range) / (rate_m * T)` of alpha,
/// because the offset stays bounded.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct OnlineMargin {
    pub alpha: f64,
    /// Metres per unit of over-claim rate above alpha.
    pub rate_m: f64,
    /// Metres taken off the conservative image (negative: given back to the reconstruction).
    pub offset_m: f64,
    /// The offset's bounds: at most the max range, at least minus the largest calibrated margin.
    pub min_offset_m: f64,
    pub max_offset_m: f64,
    /// Frames it was updated with.
    pub updates: u64,
}

impl OnlineMargin {
    pub fn new(alpha: f64, rate_m: f64, largest_margin_m: f64, max_range_m: f64) -> Self {
        OnlineMargin {
            alpha,
            rate_m,
            offset_m: 0.0,
            min_offset_m: -largest_margin_m,
            max_offset_m: max_range_m,
            updates: 0,
        }
    }

    /// The conservative image with the offset: less `offset_m`, never below 0 nor above the
    /// reconstruction (a negative offset gives margin back, never more than all of it).
    pub fn apply(&self, conservative_m: &[f32], reconstruction_m: &[f32]) -> Vec<f32> {
        let off = self.offset_m as f32;
        conservative_m
            .iter()
            .zip(reconstruction_m)
            .map(|(&c, &r)| {
                // Invalid (0) and NaN pixels stay as they are.
                if c > 0.0 {
                    (c - off).min(r.max(c)).max(0.0)
                } else {
                    c
                }
            })
            .collect()
    }

    /// One frame's over-claim rate (> 5 cm) seen: the offset moves towards alpha.
    pub fn update(&mut self, over_claim: f64) {
        self.offset_m = (self.offset_m + self.rate_m * (over_claim - self.alpha))
            .clamp(self.min_offset_m, self.max_offset_m);
        self.updates += 1;
    }
}

/// Where a log stands against the model's promise.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[serde(rename_all = "snake_case", tag = "verdict")]
pub enum Verdict {
    /// No calibrated (conservative) image was audited: nothing was promised.
    NoPromise,
    /// Fewer than [`MIN_BLOCKS`] blocks of frames: too few to judge.
    TooFewFrames { blocks: usize },
    /// The rate reached is within the sampling error of alpha, or below it.
    Holds { z: f64 },
    /// Above alpha by more than [`Z_FLAG`] standard errors: the margins do not hold here.
    Exceeded {
        z: f64,
        /// Band indices whose rate is above alpha by more than their own sampling error.
        bands: Vec<usize>,
    },
}

/// A log's audit: per-frame results in log order, summed and judged.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct LogAudit {
    pub frames: usize,
    /// Mean over frames of the per-frame rates.
    pub reconstruction_over_5cm: f64,
    pub reconstruction_over_50cm: f64,
    /// 95th percentile over frames of the reconstruction's per-frame rate (> 5 cm).
    pub reconstruction_over_5cm_p95: f64,
    pub conservative_over_5cm: Option<f64>,
    pub conservative_over_50cm: Option<f64>,
    pub conservative_over_5cm_p95: Option<f64>,
    /// Standard error of the conservative rate, from blocks of frames.
    pub conservative_standard_error: Option<f64>,
    /// The promise: the calibration's alpha.
    pub alpha: Option<f64>,
    pub band_edges_m: Vec<f32>,
    /// Per band, the conservative image's rate (pooled over the log's pixels of that band).
    pub conservative_band_over_5cm: Vec<f64>,
    pub verdict: Verdict,
}

/// Mean and standard error of the mean of `rates` taken in blocks of [`BLOCK_FRAMES`]
/// consecutive values (a last partial block counts as a block), and the number of blocks.
pub fn block_mean(rates: &[f64]) -> (f64, f64, usize) {
    let blocks: Vec<f64> = rates
        .chunks(BLOCK_FRAMES)
        .map(|c| c.iter().sum::<f64>() / c.len() as f64)
        .collect();
    let n = blocks.len();
    if n == 0 {
        return (0.0, 0.0, 0);
    }
    let mean = blocks.iter().sum::<f64>() / n as f64;
    if n < 2 {
        return (mean, f64::INFINITY, n);
    }
    let var = blocks.iter().map(|b| (b - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    (mean, (var / n as f64).sqrt(), n)
}

impl LogAudit {
    /// Sums `frames` (in log order) against the promise `alpha` (a calibrated model's).
    pub fn of(frames: &[FrameAudit], alpha: Option<f64>, band_edges_m: &[f32]) -> Self {
        Self::of_bands(frames, alpha, None, band_edges_m)
    }

    /// [`LogAudit::of`] for a calibration that gave each band its own rate (a global
    /// allocation's `band_alpha`): a flagged log names the bands above their own rate.
    pub fn of_bands(
        frames: &[FrameAudit],
        alpha: Option<f64>,
        band_alpha: Option<&[f64]>,
        band_edges_m: &[f32],
    ) -> Self {
        let mean = |v: &[f64]| {
            if v.is_empty() {
                0.0
            } else {
                v.iter().sum::<f64>() / v.len() as f64
            }
        };
        let r5: Vec<f64> = frames.iter().map(|f| f.reconstruction.over_5cm).collect();
        let r50: Vec<f64> = frames.iter().map(|f| f.reconstruction.over_50cm).collect();
        let c: Vec<&OverClaim> = frames
            .iter()
            .filter_map(|f| f.conservative.as_ref())
            .collect();
        let c5: Vec<f64> = c.iter().map(|o| o.over_5cm).collect();
        let c50: Vec<f64> = c.iter().map(|o| o.over_50cm).collect();
        let bands = band_edges_m.len().max(1);
        let mut band_pixels = vec![0u64; bands];
        let mut band_over = vec![0f64; bands];
        for o in &c {
            for b in 0..bands.min(o.band_pixels.len()) {
                band_pixels[b] += o.band_pixels[b];
                band_over[b] += o.band_over_5cm[b] * o.band_pixels[b] as f64;
            }
        }
        let band_rates: Vec<f64> = band_over
            .iter()
            .zip(&band_pixels)
            .map(|(o, n)| if *n > 0 { o / *n as f64 } else { 0.0 })
            .collect();
        let has_conservative = !c.is_empty();
        let (c_mean, c_se, blocks) = block_mean(&c5);
        let verdict = match (alpha, has_conservative) {
            (Some(alpha), true) if blocks >= MIN_BLOCKS => {
                let z = if c_se > 0.0 {
                    (c_mean - alpha) / c_se
                } else if c_mean > alpha {
                    f64::INFINITY
                } else {
                    0.0
                };
                if z > Z_FLAG {
                    // Per band: the same test on that band's per-frame rates.
                    let flagged = (0..bands)
                        .filter(|&b| {
                            let rates: Vec<f64> = c
                                .iter()
                                .filter(|o| o.band_pixels.get(b).copied().unwrap_or(0) > 0)
                                .map(|o| o.band_over_5cm[b])
                                .collect();
                            let (m, se, n) = block_mean(&rates);
                            let level = band_alpha.and_then(|l| l.get(b)).copied().unwrap_or(alpha);
                            n >= MIN_BLOCKS && m > level && (se == 0.0 || (m - level) / se > Z_FLAG)
                        })
                        .collect();
                    Verdict::Exceeded { z, bands: flagged }
                } else {
                    Verdict::Holds { z }
                }
            }
            (Some(_), true) => Verdict::TooFewFrames { blocks },
            _ => Verdict::NoPromise,
        };
        LogAudit {
            frames: frames.len(),
            reconstruction_over_5cm: mean(&r5),
            reconstruction_over_50cm: mean(&r50),
            reconstruction_over_5cm_p95: quantile(&r5, 0.95),
            conservative_over_5cm: has_conservative.then_some(c_mean),
            conservative_over_50cm: has_conservative.then(|| mean(&c50)),
            conservative_over_5cm_p95: has_conservative.then(|| quantile(&c5, 0.95)),
            conservative_standard_error: has_conservative.then_some(c_se),
            alpha,
            band_edges_m: band_edges_m.to_vec(),
            conservative_band_over_5cm: band_rates,
            verdict,
        }
    }

    /// The band `b` in words: "2-5 m", "9 m and beyond".
    pub fn band_name(&self, b: usize) -> String {
        match (self.band_edges_m.get(b), self.band_edges_m.get(b + 1)) {
            (Some(lo), Some(hi)) => format!("{lo}-{hi} m"),
            (Some(lo), None) => format!("{lo} m and beyond"),
            _ => format!("band {b}"),
        }
    }
}

/// What an audit says in words: summary lines, and a warning when the margins do not hold.
#[derive(Debug, Clone, PartialEq)]
pub struct AuditReport {
    pub lines: Vec<String>,
    pub warning: Option<String>,
}

impl LogAudit {
    /// The audit of `input` encoded with `model` in words, as `dce encode --audit` prints it:
    /// the rates, and for a flagged log a warning naming the log, the bands and the command
    /// to recalibrate with.
    pub fn report(&self, input: &std::path::Path, model: &std::path::Path) -> AuditReport {
        let a = self;
        let pct = |v: f64| format!("{:.1} %", v * 100.0);
        let mut lines = vec![format!(
            "audit of {} against its exact collision images ({} frames): the reconstruction claims free space that is not \
             there on {} of pixels by > 5 cm (95th percentile of frames {}), {} by > 0.5 m",
            input.display(),
            a.frames,
            pct(a.reconstruction_over_5cm),
            pct(a.reconstruction_over_5cm_p95),
            pct(a.reconstruction_over_50cm)
        )];
        if let (Some(c), Some(alpha)) = (a.conservative_over_5cm, a.alpha) {
            // One block has no spread to estimate a sampling error from.
            let error = match a.conservative_standard_error.filter(|e| e.is_finite()) {
                Some(e) => format!("+- {} over blocks of {BLOCK_FRAMES} frames; ", pct(e)),
                None => String::new(),
            };
            lines.push(format!(
                "audit: the conservative image over-claims on {} of pixels by > 5 cm ({error}95th \
                 percentile of frames {}); the model promises at most {}",
                pct(c),
                pct(a.conservative_over_5cm_p95.unwrap_or(0.0)),
                pct(alpha)
            ));
        }
        let mut warning = None;
        match &a.verdict {
            Verdict::Exceeded { z, bands } => {
                let bands: Vec<String> = bands
                    .iter()
                    .map(|&b| format!("{} ({})", a.band_name(b), pct(a.conservative_band_over_5cm[b])))
                    .collect();
                warning = Some(format!(
                    "warning: {}: the margins of {} do not hold on this log: over-claim {} against alpha {}, {:.1} \
                     standard errors above it{}. This log is unlike the calibration logs; recalibrate on logs like \
                     it: dce calibrate {} LOGS_LIKE_THIS -o CALIBRATED.safetensors",
                    input.display(),
                    model.display(),
                    pct(a.conservative_over_5cm.unwrap_or(0.0)),
                    pct(a.alpha.unwrap_or(0.0)),
                    z,
                    if bands.is_empty() {
                        String::new()
                    } else {
                        format!(", in bands {}", bands.join(", "))
                    },
                    model.display()
                ));
            }
            Verdict::TooFewFrames { blocks } => lines.push(format!(
                "audit: {blocks} block(s) of {BLOCK_FRAMES} frames are too few to judge whether the margins hold here"
            )),
            Verdict::Holds { .. } | Verdict::NoPromise => {}
        }
        AuditReport { lines, warning }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(rate: f64) -> FrameAudit {
        // 1000 valid pixels at 3 m, `rate` of them claimed at 3.5 m.
        let n = 1000;
        let k = (rate * n as f64).round() as usize;
        let truth = vec![3.0f32; n];
        let mut pred = vec![2.9f32; n];
        for p in pred.iter_mut().take(k) {
            *p = 3.5;
        }
        FrameAudit {
            reconstruction: OverClaim::of(&pred, &truth, &DEFAULT_BAND_EDGES_M),
            conservative: Some(OverClaim::of(&pred, &truth, &DEFAULT_BAND_EDGES_M)),
        }
    }

    #[test]
    fn over_claim_counts_valid_pixels_by_predicted_band() {
        let truth = [1.0f32, 1.0, 0.0, 6.0, 6.0];
        let pred = [1.2f32, 0.9, 5.0, 6.7, f32::NAN];
        let o = OverClaim::of(&pred, &truth, &DEFAULT_BAND_EDGES_M);
        assert_eq!(o.valid_pixels, 3);
        assert!((o.over_5cm - 2.0 / 3.0).abs() < 1e-12);
        assert!((o.over_50cm - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(o.band_pixels, vec![2, 0, 1]);
        assert_eq!(o.band_over_5cm, vec![0.5, 0.0, 1.0]);
    }

    #[test]
    fn an_exchangeable_log_holds_and_a_shifted_one_is_flagged_with_its_band() {
        // Rates scattered around 4 %: below alpha 5 %.
        let quiet: Vec<FrameAudit> = (0..64)
            .map(|i| frame(0.03 + 0.02 * ((i * 7 % 5) as f64 / 4.0)))
            .collect();
        let a = LogAudit::of(&quiet, Some(0.05), &DEFAULT_BAND_EDGES_M);
        assert!(
            matches!(a.verdict, Verdict::Holds { .. }),
            "{:?}",
            a.verdict
        );
        // Around 5.5 % with this spread: above alpha, but within its sampling error.
        let near: Vec<FrameAudit> = (0..32)
            .map(|i| frame(0.01 + 0.09 * ((i * 7 % 16) as f64 / 15.0)))
            .collect();
        let a = LogAudit::of(&near, Some(0.05), &DEFAULT_BAND_EDGES_M);
        assert!(
            matches!(a.verdict, Verdict::Holds { .. }),
            "{:?}",
            a.verdict
        );
        // Around 12 %: flagged, in the 2-5 m band where every pixel is.
        let shifted: Vec<FrameAudit> = (0..64)
            .map(|i| frame(0.10 + 0.04 * ((i % 3) as f64 / 2.0)))
            .collect();
        let a = LogAudit::of(&shifted, Some(0.05), &DEFAULT_BAND_EDGES_M);
        match &a.verdict {
            Verdict::Exceeded { z, bands } => {
                assert!(*z > Z_FLAG);
                assert_eq!(bands, &vec![1]);
            }
            v => panic!("{v:?}"),
        }
        assert!((a.conservative_over_5cm.unwrap() - 0.12).abs() < 0.01);
        assert_eq!(a.band_name(1), "2-5 m");
        // A global allocation that gave the 2-5 m band 20 %: the log is still above alpha, and
        // no band is above its own rate.
        let levels = [0.01, 0.2, 0.01];
        let a = LogAudit::of_bands(&shifted, Some(0.05), Some(&levels), &DEFAULT_BAND_EDGES_M);
        match &a.verdict {
            Verdict::Exceeded { bands, .. } => assert!(bands.is_empty(), "{bands:?}"),
            v => panic!("{v:?}"),
        }
        // Too few frames to judge; no calibration, no promise.
        let a = LogAudit::of(&shifted[..10], Some(0.05), &DEFAULT_BAND_EDGES_M);
        assert_eq!(a.verdict, Verdict::TooFewFrames { blocks: 2 });
        let raw: Vec<FrameAudit> = shifted
            .iter()
            .map(|f| FrameAudit {
                conservative: None,
                ..f.clone()
            })
            .collect();
        assert_eq!(
            LogAudit::of(&raw, None, &DEFAULT_BAND_EDGES_M).verdict,
            Verdict::NoPromise
        );
    }

    #[test]
    fn the_online_margin_tracks_alpha_through_a_shift() {
        // A stream whose truth moves nearer halfway: the fixed margin over-claims on a quarter
        // of the pixels there; the online margin brings the long-run rate back to alpha.
        let n = 1000usize;
        let recon = vec![5.0f32; n];
        let conservative = vec![4.0f32; n];
        let truth_for = |t: usize, i: usize| -> f32 {
            let near = if t < 200 { 0.08 } else { 0.25 };
            // Pixel i is `near`-likely to be an obstacle 1-3 m away, else far.
            let u = ((i * 7919 + t * 104729) % n) as f64 / n as f64;
            if u < near {
                1.0 + 2.0 * u as f32 / near as f32
            } else {
                9.0
            }
        };
        let mut online = OnlineMargin::new(0.05, 2.0, 1.0, 10.0);
        let (mut fixed_sum, mut online_sum) = (0.0, 0.0);
        for t in 0..400 {
            let truth: Vec<f32> = (0..n).map(|i| truth_for(t, i)).collect();
            fixed_sum += OverClaim::of(&conservative, &truth, &DEFAULT_BAND_EDGES_M).over_5cm;
            let adapted = online.apply(&conservative, &recon);
            let rate = OverClaim::of(&adapted, &truth, &DEFAULT_BAND_EDGES_M).over_5cm;
            online_sum += rate;
            online.update(rate);
        }
        let (fixed, adaptive) = (fixed_sum / 400.0, online_sum / 400.0);
        assert!(fixed > 0.1, "fixed margin {fixed}");
        assert!((adaptive - 0.05).abs() < 0.01, "online margin {adaptive}");
        assert!(online.offset_m > 1.0, "offset {}", online.offset_m);
        // The offset never takes the image below 0 or above the reconstruction.
        let mut back = OnlineMargin::new(0.05, 2.0, 1.0, 10.0);
        for _ in 0..100 {
            back.update(0.0);
        }
        assert_eq!(back.offset_m, -1.0);
        assert_eq!(back.apply(&[4.0, 0.0], &[5.0, 5.0]), vec![5.0, 0.0]);
        let mut far = OnlineMargin::new(0.05, 2.0, 1.0, 10.0);
        far.update(1.0);
        far.update(1.0);
        far.update(1.0);
        assert_eq!(far.apply(&[4.0], &[5.0]), vec![0.0]);
    }

    #[test]
    fn quantiles_and_block_errors() {
        let v: Vec<f64> = (1..=100).map(|i| i as f64).collect();
        assert_eq!(quantile(&v, 0.95), 95.0);
        assert_eq!(quantile(&[], 0.5), 0.0);
        let (m, se, n) = block_mean(&[0.1; 24]);
        assert!(
            (m - 0.1).abs() < 1e-12 && se < 1e-12 && n == 3,
            "{m} {se} {n}"
        );
        // A partial last block counts as a block.
        assert_eq!(block_mean(&[0.0; 17]).2, 3);
    }
}
