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
//!
//! Before its margin, a prediction is *inflated*: each pixel takes the nearest prediction in a
//! square around it. A reconstruction errs most at obstacle edges, where a blurred edge gives
//! an obstacle's pixels the distance behind it; those few pixels set the band quantiles, so
//! without inflation every pixel of a band pays for them. The radius is chosen on the
//! calibration frames ([`calibrate`]): on the held-out seed of docs/reproduction.md, 8 pixels at
//! 240x135 cut the calibrated MSE by about a tenth at the same over-claim rate.

use crate::metrics::OVER_CLAIM_MARGIN_M as OVER_CLAIM_M;
use crate::{Error, Result};

/// Default band edges of predicted distance, in metres (the last band runs to the max range):
/// half-metre bands near the robot, metre bands beyond, and two thin ones just under the default
/// max range of 10 m, where the sky and open space sit (a far band mixing them with real
/// obstacles at 9 m makes every open pixel pay the obstacles' margin). The finer bands gave
/// 2-3 % lower conservative MSE than whole metres on every log tried (docs/models.md).
pub const DEFAULT_BAND_EDGES_M: [f32; 15] = [
    0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 9.5, 9.8,
];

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
    /// Radius, in pixels of the model's input, of the square whose nearest prediction a pixel
    /// takes before its margin (0: none; files from before inflation have none).
    #[serde(default)]
    pub inflate_px: u32,
    /// What the margins are taken from (files from before the choice: [`MarginRule::Band`]).
    #[serde(default)]
    pub rule: MarginRule,
    /// [`MarginRule::Scaled`]: metres added to the head's gap before it scales a margin, so a
    /// pixel where mean and lower bound agree still gets some margin.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale_offset_m: Option<f32>,
    /// The promise is about claims more than this many metres above the truth (dce's
    /// over-claim, 5 cm; files from before it: 0, any excess at all).
    #[serde(default)]
    pub tolerance_m: f32,
    /// How alpha is shared among the bands (files from before the choice: per band).
    #[serde(default)]
    pub allocation: Allocation,
    /// [`Allocation::Global`]: the over-claim rate each band was given on the calibration
    /// pixels (their pixel-weighted mean is alpha); `None` where the global margins fell back
    /// to per-band ones (scores beyond the histogram's span).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub band_alpha: Option<Vec<f64>>,
}

/// How a calibration shares its over-claim rate alpha among the bands of predicted distance.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Allocation {
    /// Every band over-claims at most alpha: the far bands, whose errors have long tails, pay
    /// wide margins on every pixel.
    #[default]
    PerBand,
    /// At most alpha of a new frame's valid pixels over-claim in expectation (conformal risk
    /// control over frames, [`Calibrator::finish_promise`]), each band's share chosen to make
    /// the conservative image's squared error least (a Lagrangian over the bands' margins): the
    /// budget goes where a margin is expensive (far, heavy-tailed bands), and the near bands,
    /// whose margins are cheap, keep to a rate well under alpha.
    Global,
}

impl Allocation {
    pub fn name(self) -> &'static str {
        match self {
            Allocation::PerBand => "per-band",
            Allocation::Global => "global",
        }
    }
}

/// What a calibration promises: at most `alpha` of the pixels claim more than `tolerance_m`
/// above the truth, shared among the bands as `allocation` says.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Promise {
    pub alpha: f64,
    pub tolerance_m: f32,
    pub allocation: Allocation,
}

impl Promise {
    /// dce's default: alpha of the pixels over-claiming by more than 5 cm (the over-claim every
    /// score and audit counts), shared globally.
    pub fn new(alpha: f64) -> Self {
        Promise {
            alpha,
            tolerance_m: OVER_CLAIM_M,
            allocation: Allocation::Global,
        }
    }
}

/// How a conservative image is made from a model's outputs; each is split conformal per band,
/// and they differ in what they take the margin from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MarginRule {
    /// The mean less one margin per band of its value: the same for every pixel of a band,
    /// whether the model is sure there or not.
    #[default]
    Band,
    /// The lower-quantile head's image less one margin per band of its value (one-sided
    /// conformalised quantile regression, Romano et al. 2019): the head already lowers the
    /// pixels where the model is unsure, the margin corrects its coverage on the user's data.
    Lower,
    /// The mean less `q_band * (mean - lower + offset)`: a margin that scales with the head's
    /// gap to the mean (a normalised conformal score, as Angelopoulos et al. 2022 calibrate
    /// learned quantiles), so sure pixels keep nearly all their free space.
    Scaled,
}

impl MarginRule {
    pub fn name(self) -> &'static str {
        match self {
            MarginRule::Band => "band",
            MarginRule::Lower => "lower",
            MarginRule::Scaled => "scaled",
        }
    }

    /// Whether the rule reads the lower-quantile head's image.
    pub fn needs_lower_head(self) -> bool {
        self != MarginRule::Band
    }
}

impl std::fmt::Display for MarginRule {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// One way of making margins that [`calibrate`] tries: a rule, an inflation radius and, for
/// [`MarginRule::Scaled`], the offset.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Candidate {
    rule: MarginRule,
    inflate_px: u32,
    offset_m: f32,
}

impl Candidate {
    /// Per valid pixel, the value whose band it falls in and its conformal score (what must
    /// stay below the margin for the pixel not to over-claim), from the model's mean and lower
    /// images (already inflated) and the truth.
    /// `tolerance_m` is the excess the promise allows (see [`Promise`]).
    fn band_value_and_score(
        &self,
        mean_m: f32,
        lower_m: f32,
        truth_m: f32,
        tolerance_m: f32,
    ) -> (f32, f32) {
        match self.rule {
            MarginRule::Band => (mean_m, mean_m - truth_m - tolerance_m),
            MarginRule::Lower => (lower_m, lower_m - truth_m - tolerance_m),
            MarginRule::Scaled => (
                mean_m,
                (mean_m - truth_m - tolerance_m) / ((mean_m - lower_m).max(0.0) + self.offset_m),
            ),
        }
    }
}

impl Calibration {
    /// The band of a predicted distance.
    pub fn band_of(&self, predicted_m: f32) -> usize {
        band_index(&self.band_edges_m, predicted_m)
    }

    /// An (already inflated) prediction less its band's margin, at least 0. Invalid (<= 0)
    /// predictions stay as they are.
    pub fn apply_margin(&self, predicted_m: f32) -> f32 {
        if predicted_m.is_nan() || predicted_m <= 0.0 {
            return predicted_m;
        }
        (predicted_m - self.margins_m[self.band_of(predicted_m)]).max(0.0)
    }

    /// The conservative image of a prediction (`width` pixels a row, at the model's input
    /// size): the mean (`mean_m`) or, as [`Calibration::rule`] says, the lower-quantile head's
    /// image (`lower_m`) inflated by [`Calibration::inflate_px`], then less its margins. What a
    /// planner flies on. An error when the rule needs the head's image and there is none.
    pub fn conservative(
        &self,
        mean_m: &[f32],
        lower_m: Option<&[f32]>,
        width: usize,
    ) -> Result<Vec<f32>> {
        let r = self.inflate_px as usize;
        let lower = match (self.rule.needs_lower_head(), lower_m) {
            (false, _) => None,
            (true, Some(l)) if l.len() == mean_m.len() => Some(inflate(l, width, r)),
            (true, _) => {
                return Err(Error::Model(format!(
                    "the margins are of the {} rule, which reads the model's lower-quantile head, and there is no \
                     head image of this frame's size",
                    self.rule
                )))
            }
        };
        match (self.rule, lower) {
            (MarginRule::Lower, Some(mut l)) => {
                for v in &mut l {
                    *v = self.apply_margin(*v);
                }
                Ok(l)
            }
            (MarginRule::Scaled, Some(l)) => {
                let offset = self.scale_offset_m.unwrap_or(0.0);
                let mut out = inflate(mean_m, width, r);
                for (v, &lo) in out.iter_mut().zip(&l) {
                    if v.is_nan() || *v <= 0.0 {
                        continue;
                    }
                    let scale = (*v - lo).max(0.0) + offset;
                    *v = (*v - self.margins_m[self.band_of(*v)] * scale).max(0.0);
                }
                Ok(out)
            }
            _ => {
                let mut out = inflate(mean_m, width, r);
                for v in &mut out {
                    *v = self.apply_margin(*v);
                }
                Ok(out)
            }
        }
    }

    /// One line per band: its range (up to `max_range_m`), margin, calibration pixels and,
    /// for a global allocation, the share of them the band was let over-claim.
    pub fn describe_bands(&self, max_range_m: f32) -> Vec<String> {
        let c = self;
        (0..c.band_edges_m.len())
            .map(|i| {
                let (edge, margin, pixels) = (c.band_edges_m[i], c.margins_m[i], c.pixels[i]);
                let level = c
                    .band_alpha
                    .as_ref()
                    .and_then(|l| l.get(i))
                    .map_or(String::new(), |a| format!(", over-claims {:.1} % of them", 100.0 * a));
                let upper = c
                    .band_edges_m
                    .get(i + 1)
                    .map_or(format!("{max_range_m} m"), |e| format!("{e} m"));
                match c.rule {
                    MarginRule::Scaled => format!(
                        "predicted {edge}-{upper}: margin {margin:.3} x (mean - lower + {} m) ({pixels} pixels{level})",
                        c.scale_offset_m.unwrap_or(0.0)
                    ),
                    MarginRule::Lower => format!(
                        "lower bound {edge}-{upper}: margin {margin:.3} m ({pixels} pixels{level})"
                    ),
                    MarginRule::Band => format!(
                        "predicted {edge}-{upper}: margin {margin:.3} m ({pixels} pixels{level})"
                    ),
                }
            })
            .collect()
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
        if let Some(levels) = &self.band_alpha {
            if levels.len() != n || levels.iter().any(|a| !(0.0..=1.0).contains(a)) {
                return Err(format!(
                    "band_alpha {levels:?}: need one rate in [0, 1] per band ({n})"
                ));
            }
        }
        if !(self.tolerance_m.is_finite() && self.tolerance_m >= 0.0) {
            return Err(format!(
                "tolerance_m {}: need metres >= 0",
                self.tolerance_m
            ));
        }
        if self.rule == MarginRule::Scaled
            && !self
                .scale_offset_m
                .is_some_and(|c| c.is_finite() && c > 0.0)
        {
            return Err("the scaled rule needs a positive scale_offset_m".into());
        }
        Ok(())
    }
}

fn band_index(edges: &[f32], v: f32) -> usize {
    edges.iter().rposition(|&e| v >= e).unwrap_or(0)
}

/// Radii `dce calibrate --inflate auto` tries, in pixels of the model's input.
pub const INFLATE_CANDIDATES_PX: [u32; 6] = [0, 1, 2, 4, 8, 16];

/// Each pixel of an image (`width` pixels a row) takes the smallest valid (> 0) value within
/// `radius` pixels of it, rows and columns (a square, cut at the image's edges); invalid pixels
/// take part in no minimum and stay as they are.
pub fn inflate(values_m: &[f32], width: usize, radius: usize) -> Vec<f32> {
    if radius == 0 || width == 0 {
        return values_m.to_vec();
    }
    let height = values_m.len() / width;
    let valid = |v: f32| if v > 0.0 { v } else { f32::INFINITY };
    // A square's minimum is the minimum over its columns of their minima: rows, then columns.
    let mut rows = vec![f32::INFINITY; values_m.len()];
    for (src, dst) in values_m
        .chunks_exact(width)
        .zip(rows.chunks_exact_mut(width))
    {
        for (x, d) in dst.iter_mut().enumerate() {
            let (lo, hi) = (x.saturating_sub(radius), (x + radius + 1).min(width));
            *d = src[lo..hi]
                .iter()
                .fold(f32::INFINITY, |m, &v| m.min(valid(v)));
        }
    }
    let mut out = values_m.to_vec();
    for y in 0..height {
        let (lo, hi) = (y.saturating_sub(radius), (y + radius + 1).min(height));
        for x in 0..width {
            let i = y * width + x;
            if values_m[i] > 0.0 {
                out[i] = (lo..hi).fold(f32::INFINITY, |m, yy| m.min(rows[yy * width + x]));
            }
        }
    }
    out
}

/// Accumulates `prediction - truth` residuals per band of prediction (or, with
/// a conformal score of another rule, per band of the value that rule bands by).
#[derive(Debug, Clone)]
pub struct Calibrator {
    edges: Vec<f32>,
    bins: Vec<Vec<u64>>,
    /// The same histograms with each pixel weighted by 1 / (its frame's counted pixels): a
    /// bin's weight is how many frames' worth of pixels it holds, so the weight above a margin
    /// is the sum over frames of each frame's share above it.
    frame_weights: Vec<Vec<f64>>,
    frames: u64,
}

/// Calibrators of [`MarginRule::Scaled`] hold scores in units of the scale, not metres: the
/// histogram is the same (1/1000 bins over +-12), a score beyond it counts as the largest,
/// and a quantile that lands there gives the band no free space at all.
const SCORE_OVERFLOW_MARGIN: f64 = 1e6;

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
            frame_weights: vec![vec![0.0; nbins]; band_edges_m.len()],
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
        self.add_frame(
            predicted_m
                .iter()
                .zip(truth_m)
                .filter(|(p, t)| **t > 0.0 && t.is_finite() && p.is_finite())
                .map(|(&p, &t)| (p, p as f64 - t as f64)),
        );
        Ok(())
    }

    /// One frame's (band value, score) pairs, valid ones only: each is counted with the
    /// frame's weight, 1 / (the frame's pairs).
    fn add_frame(&mut self, pairs: impl Iterator<Item = (f32, f64)> + Clone) {
        let frame_weight = 1.0 / pairs.clone().count() as f64;
        let nbins = self.bins[0].len();
        for (band_value, score) in pairs {
            let band = band_index(&self.edges, band_value);
            let r = score.clamp(-RESIDUAL_SPAN_M, RESIDUAL_SPAN_M);
            let bin = (((r + RESIDUAL_SPAN_M) / BIN_M).ceil() as usize).min(nbins - 1);
            self.bins[band][bin] += 1;
            self.frame_weights[band][bin] += frame_weight;
        }
        self.frames += 1;
    }

    /// Adds one frame's conformal scores, each in the band of its value (`band_values[i]`);
    /// non-finite entries are left out.
    fn add_scores(&mut self, band_values: &[f32], scores: &[f32]) {
        self.add_frame(
            band_values
                .iter()
                .zip(scores)
                .filter(|(v, r)| v.is_finite() && r.is_finite())
                .map(|(&v, &r)| (v, r as f64)),
        );
    }

    /// Valid pixels added so far.
    pub fn valid_pixels(&self) -> u64 {
        self.bins.iter().map(|b| b.iter().sum::<u64>()).sum()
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
            inflate_px: 0,
            rule: MarginRule::Band,
            scale_offset_m: None,
            tolerance_m: 0.0,
            allocation: Allocation::PerBand,
            band_alpha: None,
        })
    }

    /// The margins of `promise`: [`Calibrator::finish`] per band, or with
    /// [`Allocation::Global`] the margins that make the summed squared error of the
    /// conservative scores least while a new frame's expected share of pixels above their
    /// margin is at most alpha.
    ///
    /// The promise is over frames, not pixels: the pixels of a frame are far from
    /// exchangeable (one missed wall is thousands of them), frames of a log more nearly so.
    /// Each frame's loss is its share of pixels above their margin (at most 1), and conformal
    /// risk control (Angelopoulos et al. 2022) bounds a new exchangeable frame's expected loss
    /// by alpha when the calibration frames' losses sum to alpha * (frames + 1) - 1 or less.
    /// For a Lagrange multiplier mu each band takes, among the upper edges of its bins (and
    /// 0), the margin m minimising sum (score - m)^2 + mu * (frames' worth of pixels above m);
    /// the loss falls as mu grows, and mu is the smallest (by bisection) that meets the bound.
    pub fn finish_promise(&self, promise: Promise, data: &str) -> Result<Calibration> {
        let mut c = self.finish(promise.alpha, data)?;
        c.tolerance_m = promise.tolerance_m;
        c.allocation = promise.allocation;
        if promise.allocation == Allocation::PerBand {
            return Ok(c);
        }
        let allowed = promise.alpha * (self.frames + 1) as f64 - 1.0;
        let value = |i: usize| i as f64 * BIN_M - RESIDUAL_SPAN_M;
        // Per band: totals of count, score and score^2 (each bin at its upper edge).
        let sums: Vec<(f64, f64, f64)> = self
            .bins
            .iter()
            .map(|b| {
                b.iter()
                    .enumerate()
                    .fold((0.0, 0.0, 0.0), |(n, s, s2), (i, &c)| {
                        let (c, x) = (c as f64, value(i));
                        (n + c, s + c * x, s2 + c * x * x)
                    })
            })
            .collect();
        // Per band: the margin, the pixels above it and their frames' worth.
        let choose = |mu: f64| -> (Vec<f64>, Vec<u64>, f64) {
            let mut margins = Vec::with_capacity(self.bins.len());
            let mut over = Vec::with_capacity(self.bins.len());
            let mut loss = 0.0;
            for ((b, w), &(n, s, s2)) in self.bins.iter().zip(&self.frame_weights).zip(&sums) {
                // From the top bin down: `above` pixels (`above_w` frames' worth) lie above the
                // margin being tried. The top bin holds every score beyond the span, so no
                // finite margin covers it.
                let (mut best, mut best_m, mut best_over, mut best_w) =
                    (f64::INFINITY, 0.0, 0u64, 0.0);
                let last = b.len() - 1;
                let (mut above, mut above_w) = (b[last], w[last]);
                for i in (0..last).rev() {
                    let m = value(i);
                    if m < 0.0 {
                        break;
                    }
                    let cost = s2 - 2.0 * m * s + m * m * n + mu * above_w;
                    if cost < best {
                        (best, best_m, best_over, best_w) = (cost, m, above, above_w);
                    }
                    above += b[i];
                    above_w += w[i];
                }
                margins.push(best_m);
                over.push(best_over);
                loss += best_w;
            }
            (margins, over, loss)
        };
        // The weights are sums of 1/n: allow their rounding, never a whole pixel's share.
        let fits = |mu: f64| choose(mu).2 <= allowed.max(0.0) + 1e-9;
        let (mut lo, mut hi) = (0.0f64, 1.0f64);
        while !fits(hi) && hi < 1e12 {
            (lo, hi) = (hi, hi * 4.0);
        }
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if fits(mid) {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        if !fits(hi) {
            // Scores beyond the histogram's span (an untrained model, a tiny scale) leave no
            // finite margins within the budget: the per-band margins keep the promise (each
            // band at alpha), with margins that clear the whole range where they must.
            return Ok(c);
        }
        let (margins, over, _) = choose(hi);
        c.margins_m = margins.iter().map(|&m| m.max(0.0) as f32).collect();
        c.band_alpha = Some(
            over.iter()
                .zip(&c.pixels)
                .map(|(&o, &n)| if n > 0 { o as f64 / n as f64 } else { 0.0 })
                .collect(),
        );
        Ok(c)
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
            // The last bin holds everything beyond the span: its true quantile is unknown.
            if i + 1 == bins.len() {
                return Some(SCORE_OVERFLOW_MARGIN);
            }
            return Some(i as f64 * BIN_M - RESIDUAL_SPAN_M);
        }
    }
    Some(SCORE_OVERFLOW_MARGIN)
}

/// How [`calibrate`] picks the inflation radius.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Inflate {
    /// Each radius of [`INFLATE_CANDIDATES_PX`]; the one whose calibrated output has the
    /// lowest MSE wins (see [`calibrate`]).
    Auto,
    /// This radius, in pixels of the model's input.
    Px(u32),
}

/// Which margin rules [`calibrate`] tries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Margins {
    /// Every rule the model can use ([`MarginRule::Band`] alone without a lower-quantile
    /// head); the lowest MSE on the held-out frames wins.
    Auto,
    /// This rule.
    Rule(MarginRule),
}

impl std::str::FromStr for Inflate {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "auto" => Ok(Inflate::Auto),
            _ => s
                .parse::<u32>()
                .map(Inflate::Px)
                .map_err(|_| format!("{s:?}: need a radius in pixels (0, 1, 2, ...) or auto")),
        }
    }
}

impl std::str::FromStr for Margins {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "auto" => Ok(Margins::Auto),
            "band" => Ok(Margins::Rule(MarginRule::Band)),
            "lower" => Ok(Margins::Rule(MarginRule::Lower)),
            "scaled" => Ok(Margins::Rule(MarginRule::Scaled)),
            _ => Err(format!("{s:?}: need band, lower, scaled or auto")),
        }
    }
}

impl std::str::FromStr for Allocation {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "global" => Ok(Allocation::Global),
            "per-band" => Ok(Allocation::PerBand),
            _ => Err(format!("{s:?}: need global or per-band")),
        }
    }
}

/// Offsets, in metres, [`MarginRule::Scaled`] is tried with.
pub const SCALE_OFFSET_CANDIDATES_M: [f32; 3] = [0.1, 0.3, 1.0];

/// One way of making margins tried while choosing: its calibrated output on the frames that
/// chose (margins from the other frames).
#[derive(Debug, Clone, serde::Serialize)]
pub struct InflateTrial {
    pub rule: MarginRule,
    pub inflate_px: u32,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scale_offset_m: Option<f32>,
    /// Per-pixel MSE on the paper's 0..255 scale.
    pub mse_255: f64,
    /// Share of valid pixels claiming more than 5 cm too much free space.
    pub over_claim: f64,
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
    /// Every rule, radius and offset tried when there was a choice; empty otherwise.
    pub inflate_trials: Vec<InflateTrial>,
}

/// Fewest calibration frames for alpha: with n exchangeable frames the split-conformal
/// (1 - alpha) quantile is finite only when n >= 1 / alpha - 1.
pub fn min_frames(alpha: f64) -> u64 {
    if !(alpha > 0.0 && alpha < 1.0) {
        return 1;
    }
    ((1.0 / alpha).ceil() as u64).saturating_sub(1).max(1)
}

/// Calibrates a DCE on (depth, collision image) pairs at the model's input size, in batches of
/// `batch` frames (memory bounded by a batch, the histograms and `CHECK_FRAMES` frames).
///
/// Where there is a choice (an [`Inflate::Auto`] radius, [`Margins::Auto`] on a model with a
/// lower-quantile head), it is made without touching the margins' guarantee much: each
/// candidate's margins come from the even frames and are scored on the odd frames (at most
/// `CHECK_FRAMES`); the lowest MSE wins (ties: the first, the plain band rule and the smaller
/// radius), and its final margins come from all frames. The choice looks at MSE only, never at
/// which pixels over-claim.
#[allow(clippy::too_many_arguments)]
pub fn calibrate<I>(
    model: &super::Model,
    pairs: I,
    band_edges_m: &[f32],
    promise: Promise,
    data: &str,
    batch: usize,
    inflate: Inflate,
    margins: Margins,
) -> Result<CalibrationReport>
where
    I: IntoIterator<Item = Result<(crate::DepthImage, crate::DepthImage)>>,
{
    model.require_kind(super::ModelKind::Dce, "dce calibrate")?;
    let alpha = promise.alpha;
    let tolerance = promise.tolerance_m;
    let has_head = model.network().has_lower_head();
    let rules: Vec<MarginRule> = match margins {
        Margins::Rule(r) if r.needs_lower_head() && !has_head => {
            return Err(Error::usage(format!(
                "--margins {r} reads a lower-quantile head and this model has none: fit one first with \
                 `dce train --init MODEL --lower-quantile 0.05 --synth ...`"
            )))
        }
        Margins::Rule(r) => vec![r],
        Margins::Auto if has_head => vec![MarginRule::Band, MarginRule::Lower, MarginRule::Scaled],
        Margins::Auto => vec![MarginRule::Band],
    };
    let radii: Vec<u32> = match inflate {
        Inflate::Auto => INFLATE_CANDIDATES_PX.to_vec(),
        Inflate::Px(r) => vec![r],
    };
    let mut candidates = Vec::new();
    for &rule in &rules {
        for &inflate_px in &radii {
            let offsets: &[f32] = match rule {
                MarginRule::Scaled => &SCALE_OFFSET_CANDIDATES_M,
                _ => &[0.0],
            };
            for &offset_m in offsets {
                candidates.push(Candidate {
                    rule,
                    inflate_px,
                    offset_m,
                });
            }
        }
    }
    let max = model.meta().limits.max_m;
    let width = model.input_size().0 as usize;
    let choose = candidates.len() > 1;
    let fresh = || -> Result<Vec<Calibrator>> {
        candidates
            .iter()
            .map(|_| Calibrator::new(band_edges_m))
            .collect()
    };
    // Per candidate: the scores of every frame (the final margins) and, when choosing, of the
    // even frames alone (the margins each candidate is tried with).
    let mut all = fresh()?;
    let mut even = if choose { fresh()? } else { Vec::new() };
    let mut kept = Kept::default();
    let mut index = 0u64;
    let mut run = |pending: &mut Vec<(crate::DepthImage, crate::DepthImage)>| -> Result<()> {
        if pending.is_empty() {
            return Ok(());
        }
        let depths: Vec<crate::DepthImage> = pending.iter().map(|p| p.0.clone()).collect();
        for (e, (_, truth)) in model
            .encode_reconstruct(&depths)?
            .into_iter()
            .zip(pending.drain(..))
        {
            let truth = crate::baselines::baseline_input(&truth, max);
            let (pred, lower) = (e.reconstruction_m, e.lower_m);
            // Each radius inflates the images once; its candidates (rules, offsets) share them.
            for &r in &radii {
                let i = self::inflate(&pred, width, r as usize);
                let il = lower.as_ref().map(|l| self::inflate(l, width, r as usize));
                for (j, c) in candidates
                    .iter()
                    .enumerate()
                    .filter(|(_, c)| c.inflate_px == r)
                {
                    let (mut values, mut scores) =
                        (Vec::with_capacity(i.len()), Vec::with_capacity(i.len()));
                    for (k, (&p, &t)) in i.iter().zip(&truth).enumerate() {
                        if !(t > 0.0 && t.is_finite() && p.is_finite()) {
                            continue;
                        }
                        let lo = il.as_ref().map_or(p, |l| l[k]);
                        let (v, sc) = c.band_value_and_score(p, lo, t, tolerance);
                        values.push(v);
                        scores.push(sc);
                    }
                    all[j].add_scores(&values, &scores);
                    if index.is_multiple_of(2) {
                        if let Some(cal) = even.get_mut(j) {
                            cal.add_scores(&values, &scores);
                        }
                    }
                }
            }
            kept.add_raw(&pred, &truth);
            if !choose || !index.is_multiple_of(2) {
                kept.keep(pred, lower, truth);
            }
            index += 1;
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
    let needed = min_frames(alpha);
    if index < needed {
        return Err(Error::usage(format!(
            "calibration: {index} frame(s) are too few for alpha {alpha}: the pixels of a frame move together, so \
             the promise is about frames, and a (1 - alpha) quantile of them needs at least {needed} \
             (ceil(1 / alpha) - 1); give more frames or a larger --alpha"
        )));
    }
    let finish = |cal: &Calibrator, c: &Candidate| -> Result<Calibration> {
        let mut margins = cal.finish_promise(promise, data)?;
        margins.inflate_px = c.inflate_px;
        margins.rule = c.rule;
        margins.scale_offset_m = (c.rule == MarginRule::Scaled).then_some(c.offset_m);
        Ok(margins)
    };
    let mut inflate_trials = Vec::new();
    let mut chosen = 0;
    if choose && !kept.sample.is_empty() && even[0].valid_pixels() > 0 {
        for (cal, c) in even.iter().zip(&candidates) {
            let (mse_255, over_claim) = kept.score(&finish(cal, c)?, width, max)?;
            inflate_trials.push(InflateTrial {
                rule: c.rule,
                inflate_px: c.inflate_px,
                scale_offset_m: (c.rule == MarginRule::Scaled).then_some(c.offset_m),
                mse_255,
                over_claim,
            });
        }
        // The first of equal minima: candidates run from the plain rule and the smallest radius.
        chosen = inflate_trials
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.mse_255.total_cmp(&b.1.mse_255))
            .map_or(0, |(j, _)| j);
    }
    let calibration = finish(&all[chosen], &candidates[chosen])?;
    let (_, over_claim_calibrated) = kept.score(&calibration, width, max)?;
    Ok(CalibrationReport {
        over_claim_raw: kept.raw_rate(),
        over_claim_calibrated,
        calibration,
        inflate_trials,
    })
}

/// Raw over-claim counts on the calibration pairs as they stream, and a bounded sample of
/// frames kept to score margins once they are known.
#[derive(Default)]
struct Kept {
    raw_over: u64,
    raw_valid: u64,
    sample: Vec<KeptFrame>,
}

/// One kept frame: the mean, the lower-quantile head's image (where the model has a head) and
/// the truth, at the model's input size.
type KeptFrame = (Vec<f32>, Option<Vec<f32>>, Vec<f32>);

/// Frames kept to score margins (memory: ~3 x 130 kB each at 240x135).
const CHECK_FRAMES: usize = 256;

impl Kept {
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
    fn keep(&mut self, p: Vec<f32>, lower: Option<Vec<f32>>, t: Vec<f32>) {
        if self.sample.len() < CHECK_FRAMES {
            self.sample.push((p, lower, t));
        }
    }
    fn raw_rate(&self) -> f64 {
        self.raw_over as f64 / self.raw_valid.max(1) as f64
    }
    /// The conservative output's MSE (0..255 at max range `max_m`) and over-claim rate on the
    /// kept frames.
    fn score(&self, c: &Calibration, width: usize, max_m: f32) -> Result<(f64, f64)> {
        let (mut sse, mut over, mut valid) = (0f64, 0u64, 0u64);
        for (p, lower, t) in &self.sample {
            for (&s, &t) in c.conservative(p, lower.as_deref(), width)?.iter().zip(t) {
                if t > 0.0 {
                    valid += 1;
                    sse += (s as f64 - t as f64).powi(2);
                    if s > t + OVER_CLAIM_M {
                        over += 1;
                    }
                }
            }
        }
        let n = valid.max(1) as f64;
        let to_255 = 255.0 / max_m as f64;
        Ok((sse / n * to_255 * to_255, over as f64 / n))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alpha_needs_at_least_one_over_alpha_less_one_frames() {
        assert_eq!(min_frames(0.05), 19);
        assert_eq!(min_frames(0.1), 9);
        assert_eq!(min_frames(0.01), 99);
        assert_eq!(min_frames(0.5), 1);
        assert_eq!(min_frames(0.9), 1);
    }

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
        let over = p
            .iter()
            .zip(&t)
            .filter(|(&p, &t)| c.apply_margin(p) > t)
            .count() as f64
            / p.len() as f64;
        assert!(over <= 0.06, "over-claim {over}");
        assert!(over >= 0.03, "margins far too wide: over-claim {over}");
    }

    #[test]
    fn inflate_takes_the_nearest_valid_prediction_in_the_square() {
        let (w, h) = (13, 7);
        let mut rng = crate::model::rng::Rng::derive(3, "inflate", &[]);
        let img: Vec<f32> = (0..w * h)
            .map(|i| match i % 11 {
                0 => 0.0,
                5 => f32::NAN,
                _ => (rng.uniform() * 9.0 + 0.5) as f32,
            })
            .collect();
        for r in [0usize, 1, 2, 5, 20] {
            let got = inflate(&img, w, r);
            for y in 0..h {
                for x in 0..w {
                    let v = img[y * w + x];
                    let g = got[y * w + x];
                    if v.is_nan() || v <= 0.0 {
                        // Invalid pixels stay as they are (NaN stays NaN).
                        assert!(g.to_bits() == v.to_bits(), "({x}, {y}) r {r}: {v} -> {g}");
                        continue;
                    }
                    let mut m = f32::INFINITY;
                    for yy in y.saturating_sub(r)..(y + r + 1).min(h) {
                        for xx in x.saturating_sub(r)..(x + r + 1).min(w) {
                            let u = img[yy * w + xx];
                            if u > 0.0 {
                                m = m.min(u);
                            }
                        }
                    }
                    assert_eq!(g, m, "({x}, {y}) r {r}");
                }
            }
        }
    }

    #[test]
    fn inflation_narrows_margins_set_by_blurred_obstacle_edges() {
        // A 1 m obstacle (columns 8-11) in front of a 6 m wall; the prediction is right
        // everywhere but on the obstacle's edge columns, where it claims the wall behind.
        let (w, h) = (20, 10);
        let truth: Vec<f32> = (0..w * h)
            .map(|i| if (8..12).contains(&(i % w)) { 1.0 } else { 6.0 })
            .collect();
        let pred: Vec<f32> = (0..w * h)
            .map(|i| if (9..11).contains(&(i % w)) { 1.0 } else { 6.0 })
            .collect();
        let margins = |r: usize| {
            let mut cal = Calibrator::new(&DEFAULT_BAND_EDGES_M).unwrap();
            cal.add(&inflate(&pred, w, r), &truth).unwrap();
            let mut c = cal.finish(0.05, "x").unwrap();
            c.inflate_px = r as u32;
            c
        };
        let over = |c: &Calibration| {
            let out = c.conservative(&pred, None, w).unwrap();
            out.iter()
                .zip(&truth)
                .filter(|(&s, &t)| s > t + 0.05)
                .count()
        };
        // Without inflation the wall's band (5-7 m) must cover a 5 m error on 2 pixels in 18:
        // over 5 % of that band, so every wall pixel loses 5 m.
        let plain = margins(0);
        assert!(plain.margins_m[5] > 4.9, "{:?}", plain.margins_m);
        assert_eq!(over(&plain), 0);
        // One pixel of inflation covers the edges: no margin, no over-claim.
        let inflated = margins(1);
        assert!(
            inflated.margins_m.iter().all(|&m| m < 0.01),
            "{:?}",
            inflated.margins_m
        );
        assert_eq!(over(&inflated), 0);
        let cost = |c: &Calibration| -> f32 {
            c.conservative(&pred, None, w)
                .unwrap()
                .iter()
                .zip(&truth)
                .map(|(s, t)| (s - t).powi(2))
                .sum()
        };
        assert!(cost(&inflated) * 10.0 < cost(&plain));
    }

    #[test]
    fn a_lower_head_that_knows_where_errors_are_buys_free_space() {
        // Half the pixels are "sure" (residual U(-0.05, 0.05) m), half "unsure" (U(-2, 2) m),
        // and the head's lower image sits 1 m under the mean where the model is unsure, 5 cm
        // where it is sure. Band margins must pay the unsure pixels' errors everywhere; the
        // scaled rule lowers the unsure pixels only, at the same over-claim.
        let mut rng = crate::model::rng::Rng::derive(11, "heads", &[]);
        let mut draw = |n: usize| {
            let (mut p, mut l, mut t) = (Vec::new(), Vec::new(), Vec::new());
            for i in 0..n {
                let truth = 3.0 + rng.uniform() * 1.5;
                let unsure = i % 2 == 0;
                let r = if unsure {
                    rng.uniform() * 4.0 - 2.0
                } else {
                    rng.uniform() * 0.1 - 0.05
                };
                let pred = truth + r;
                t.push(truth as f32);
                p.push(pred as f32);
                l.push((pred - if unsure { 1.0 } else { 0.05 }) as f32);
            }
            (p, l, t)
        };
        let fit = |rule: MarginRule, p: &[f32], l: &[f32], t: &[f32]| {
            let c = Candidate {
                rule,
                inflate_px: 0,
                offset_m: 0.1,
            };
            let mut cal = Calibrator::new(&[0.0, 5.0]).unwrap();
            let (v, sc): (Vec<f32>, Vec<f32>) = (0..p.len())
                .map(|i| c.band_value_and_score(p[i], l[i], t[i], 0.0))
                .unzip();
            cal.add_scores(&v, &sc);
            let mut m = cal.finish(0.05, "x").unwrap();
            m.rule = rule;
            m.scale_offset_m = (rule == MarginRule::Scaled).then_some(0.1);
            m.check().unwrap();
            m
        };
        let (p, l, t) = draw(40_000);
        let (p2, l2, t2) = draw(40_000);
        let mut mse = Vec::new();
        for rule in [MarginRule::Band, MarginRule::Lower, MarginRule::Scaled] {
            let c = fit(rule, &p, &l, &t);
            let out = c.conservative(&p2, Some(&l2), p2.len()).unwrap();
            let over =
                out.iter().zip(&t2).filter(|(&s, &t)| s > t).count() as f64 / t2.len() as f64;
            assert!((0.03..=0.06).contains(&over), "{rule}: over-claim {over}");
            let e: f64 = out
                .iter()
                .zip(&t2)
                .map(|(&s, &t)| ((s - t) as f64).powi(2))
                .sum();
            mse.push(e / t2.len() as f64);
        }
        // The scaled rule lowers the unsure pixels by their spread; the lower rule keeps its
        // rate but pays the head's fixed gap, which here is no better than the band margins.
        assert!(mse[2] < 0.75 * mse[0], "band / lower / scaled {mse:?}");
        // A rule that reads the head refuses to run without its image.
        let c = fit(MarginRule::Scaled, &p, &l, &t);
        assert!(c.conservative(&p2, None, p2.len()).is_err());
    }

    #[test]
    fn a_global_allocation_keeps_the_total_rate_and_spends_it_where_margins_cost() {
        // Near band: residuals U(-0.1, 0.1) m; far band: long-tailed (a tenth of its pixels
        // 0-4 m over). Per band, the far band's 95 % margin covers its tail on every pixel;
        // globally, the far band takes more of the 5 % and the near band keeps to less.
        let mut rng = crate::model::rng::Rng::derive(5, "global", &[]);
        let mut draw = |n: usize| {
            let (mut p, mut t) = (Vec::new(), Vec::new());
            for i in 0..n {
                let near = i % 2 == 0;
                let truth = if near { 1.5 } else { 6.0 };
                let r = if near {
                    rng.uniform() * 0.2 - 0.1
                } else if rng.uniform() < 0.1 {
                    rng.uniform() * 4.0
                } else {
                    rng.uniform() * 0.2 - 0.1
                };
                t.push(truth as f32);
                p.push((truth + r) as f32);
            }
            (p, t)
        };
        let (p, t) = draw(40_000);
        let mut cal = Calibrator::new(&[0.0, 5.0]).unwrap();
        // 100 frames of 400 pixels: the promise is over frames.
        for (pf, tf) in p.chunks(400).zip(t.chunks(400)) {
            cal.add(pf, tf).unwrap();
        }
        let (p2, t2) = draw(40_000);
        let run = |allocation| {
            let promise = Promise {
                alpha: 0.05,
                tolerance_m: 0.0,
                allocation,
            };
            let c = cal.finish_promise(promise, "x").unwrap();
            c.check().unwrap();
            let out = c.conservative(&p2, None, p2.len()).unwrap();
            let over = |near: bool| {
                let idx: Vec<usize> = (0..t2.len()).filter(|i| (i % 2 == 0) == near).collect();
                idx.iter().filter(|&&i| out[i] > t2[i]).count() as f64 / idx.len() as f64
            };
            let all = out.iter().zip(&t2).filter(|(&s, &t)| s > t).count() as f64 / t2.len() as f64;
            let sse: f64 = out
                .iter()
                .zip(&t2)
                .map(|(&s, &t)| ((s - t) as f64).powi(2))
                .sum();
            (c, all, over(true), over(false), sse)
        };
        let (per_band, all_b, near_b, far_b, sse_b) = run(Allocation::PerBand);
        let (global, all_g, near_g, far_g, sse_g) = run(Allocation::Global);
        assert!(per_band.band_alpha.is_none());
        assert!(near_b < 0.06 && far_b < 0.06, "per band {near_b} {far_b}");
        assert!(
            (0.035..=0.06).contains(&all_g),
            "global rate {all_g} (per band {all_b})"
        );
        assert!(
            near_g < near_b && far_g > far_b,
            "near {near_g} far {far_g}"
        );
        let levels = global.band_alpha.clone().unwrap();
        assert!(levels[0] < 0.05 && levels[1] > 0.05, "{levels:?}");
        assert!(sse_g < 0.7 * sse_b, "global {sse_g} per band {sse_b}");
        // A tolerance lowers every per-band margin by that much.
        let tol = Promise {
            alpha: 0.05,
            tolerance_m: 0.05,
            allocation: Allocation::PerBand,
        };
        let mut shifted = Calibrator::new(&[0.0, 5.0]).unwrap();
        let c = Candidate {
            rule: MarginRule::Band,
            inflate_px: 0,
            offset_m: 0.0,
        };
        let (v, sc): (Vec<f32>, Vec<f32>) = (0..p.len())
            .map(|i| c.band_value_and_score(p[i], p[i], t[i], 0.05))
            .unzip();
        shifted.add_scores(&v, &sc);
        let with_tol = shifted.finish_promise(tol, "x").unwrap();
        for (a, b) in per_band.margins_m.iter().zip(&with_tol.margins_m) {
            assert!((a - b - 0.05).abs() < 0.002, "{a} vs {b}");
        }
    }

    #[test]
    fn the_global_promise_holds_for_the_mean_frame_not_only_the_pooled_pixels() {
        // Half the frames are close-ups: 50 valid pixels, a third of them 0-2 m over. The
        // other half: 5,000 valid pixels within 5 cm. Pooled over pixels the close-ups are 1 %
        // of the data; a robot meets them every other frame.
        let mut rng = crate::model::rng::Rng::derive(7, "frames", &[]);
        let mut frame = |i: usize| {
            let close = i.is_multiple_of(2);
            let n = if close { 50 } else { 5000 };
            let (mut p, mut t) = (Vec::with_capacity(n), Vec::with_capacity(n));
            for _ in 0..n {
                let truth = if close { 1.0 } else { 4.0 };
                let r = if close && rng.uniform() < 1.0 / 3.0 {
                    rng.uniform() * 2.0
                } else {
                    rng.uniform() * 0.1 - 0.05
                };
                t.push(truth as f32);
                p.push((truth + r) as f32);
            }
            (p, t)
        };
        let mut cal = Calibrator::new(&[0.0, 2.0]).unwrap();
        for i in 0..200 {
            let (p, t) = frame(i);
            cal.add(&p, &t).unwrap();
        }
        let promise = Promise {
            alpha: 0.1,
            tolerance_m: 0.0,
            allocation: Allocation::Global,
        };
        let c = cal.finish_promise(promise, "x").unwrap();
        let (mut frame_mean, mut over, mut pixels) = (0.0, 0usize, 0usize);
        for i in 1000..1400 {
            let (p, t) = frame(i);
            let out = c.conservative(&p, None, p.len()).unwrap();
            let o = out.iter().zip(&t).filter(|(&s, &t)| s > t).count();
            frame_mean += o as f64 / t.len() as f64 / 400.0;
            (over, pixels) = (over + o, pixels + t.len());
        }
        assert!(frame_mean <= 0.1 + 0.01, "mean frame {frame_mean}");
        // The close-up band spends the budget; pooled over pixels the rate is far below alpha.
        assert!(
            (over as f64 / pixels as f64) < 0.02,
            "pooled {over}/{pixels}"
        );
        assert!(
            frame_mean > 0.06,
            "mean frame {frame_mean}: the budget is used"
        );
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
        assert_eq!(c.apply_margin(0.0), 0.0);
        assert!(Calibrator::new(&[1.0, 2.0]).is_err());
        assert!(cal.finish(1.5, "x").is_err());
    }
}
