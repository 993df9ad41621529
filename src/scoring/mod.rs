//! Scoring models and baselines like the paper's tables (the library behind `dce score`).
//!
//! - **Table 1**, against the input depth (preprocessed: no return = max range, invalid left
//!   out): each VAE model's reconstruction, and the wavelet and FFT baselines at every latent size.
//! - **Table 2**, against the log's collision image (`<T>/collision`): each DCE model's
//!   reconstruction (twice for a calibrated DCE: raw, and less its `dce calibrate` margins, as
//!   `dce+margins`), and P(x) of every Table 1 reconstruction x, where P is the collision-image
//!   function ([`crate::collision::collision_image`], exact by default) run on x as a depth
//!   image, as a receiver of x would.
//!
//! Every frame is scored at one size (the frames' own, or [`ScoreOptions::size`]); model outputs
//! are resized back to it (nearest). Metrics are those of [`crate::metrics`]; rows come out in a
//! fixed order (Table 1: vae, wavelet, fft; Table 2: dce, dce+margins, P(vae), P(wavelet),
//! P(fft); each by latent). [`text_tables`], [`markdown`], [`csv`] and [`write_plots`] render a
//! [`ScoreReport`].

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use rayon::prelude::*;

use crate::baselines::{baseline_input, Baseline, Compressor};
use crate::collision::{collision_image, CollisionMethod, RobotShape};
use crate::log::ReadOptions;
use crate::metrics::{ErrorSums, DISTANCE_BANDS};
use crate::model::data::{DataOptions, Pair, Split, TrainingSet};
use crate::model::{resize_nearest, Model, ModelKind};
use crate::plot::chart::{LineChart, Series, YFormat};
use crate::plot::colormap::Scale;
use crate::plot::grid::{ImageGrid, Panel};
use crate::{DepthImage, RangeLimits};

/// What to score and how.
#[derive(Debug, Clone)]
pub struct ScoreOptions {
    /// Logs from `dce collide` or `dce dataset build`.
    pub data: Vec<PathBuf>,
    /// Model files: DCEs go into Table 2, VAEs into Table 1 and, through P, Table 2.
    pub models: Vec<PathBuf>,
    pub baselines: Vec<Baseline>,
    /// Latent sizes for the baselines.
    pub latent_dims: Vec<usize>,
    /// The collision-image function P of Table 2.
    pub method: CollisionMethod,
    /// Every frame, not only the test split.
    pub all: bool,
    pub test_fraction: Option<f64>,
    /// Robot radius for P(x) [default: the DCE model's, else 0.2].
    pub robot_radius: Option<f32>,
    /// (width, height) to score at; `None`: the frames' own.
    pub size: Option<(u32, u32)>,
    pub max_frames: Option<u64>,
    /// Image grids kept for this many frames (0: none).
    pub grid_frames: usize,
    pub grid_latent: Option<usize>,
    pub read: ReadOptions,
    /// The `--min-range`/`--max-range` given (checked against the models').
    pub limits_given: RangeLimits,
    /// Skipped frames are an error.
    pub strict: bool,
}

/// What [`score`] gives: the report, the image grids asked for, and what was skipped.
pub struct Scored {
    pub report: ScoreReport,
    pub grids: Vec<GridFrame>,
    /// The robot radius P used.
    pub radius_m: f32,
    pub skipped_reasons: Vec<String>,
}

/// The paper's MSE (0..255 scale) at latent sizes 32, 64, 128, 256 (REFERENCE.md section 1).
pub fn paper_mse_255(table: u8, method: &str, latent: usize) -> Option<f64> {
    let values: [f64; 4] = match (table, method) {
        (1, "vae") => [1249.58, 827.00, 543.38, 477.88],
        (1, "wavelet") => [1481.36, 952.58, 612.31, 382.43],
        (1, "fft") => [2223.87, 1634.52, 1181.93, 840.38],
        (2, "dce") => [783.718, 516.487, 418.03, 402.66],
        (2, "P(vae)") => [4828.50, 4339.76, 2532.14, 2539.89],
        _ => return None,
    };
    let i = [32, 64, 128, 256].iter().position(|n| *n == latent)?;
    Some(values[i])
}

/// The columns of `--csv`, in order.
pub const CSV_HEADER: &str =
    "table,method,latent,model,frames,valid_pixels,mse_255,mse_m2,mae_m,image_sse_unit,over_claim,over_claim_0_5m,mae_0_2_m,mae_2_5_m,mae_5_10_m,paper_mse_255,bias_0_2_m,bias_2_5_m,bias_5_10_m";

/// One table row: a method at one latent size.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Row {
    /// "vae", "wavelet", "fft" (Table 1); "dce", "P(vae)", "P(wavelet)", "P(fft)" (Table 2).
    pub method: String,
    pub latent: usize,
    /// The model file, for model rows.
    pub model: Option<String>,
    pub frames: u64,
    pub valid_pixels: u64,
    /// Per-pixel MSE on the 0..255 scale (the paper's numbers).
    pub mse_255: Option<f64>,
    pub mse_m2: Option<f64>,
    pub mae_m: Option<f64>,
    /// Mean over frames of the per-frame sum of squared errors on [0, 1] (the other reading).
    pub image_sse_unit: Option<f64>,
    /// Share of valid pixels where the prediction is more than 5 cm beyond the truth.
    pub over_claim: Option<f64>,
    /// The same beyond 0.5 m.
    #[serde(default)]
    pub over_claim_0_5m: Option<f64>,
    /// 95th percentile over frames of each frame's over-claim rate (> 5 cm).
    #[serde(default)]
    pub over_claim_frame_p95: Option<f64>,
    /// MAE in metres by distance band of the truth: "0-2", "2-5", "5-10".
    pub mae_by_band_m: BTreeMap<String, Option<f64>>,
    /// Mean signed error (prediction - truth) in metres by the same bands: above zero the
    /// method claims more free space than there is there on average.
    #[serde(default)]
    pub bias_by_band_m: BTreeMap<String, Option<f64>>,
    /// The paper's MSE for this method and latent size, where it has one.
    pub paper_mse_255: Option<f64>,
}

/// A scored model.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct ModelInfo {
    pub path: String,
    pub id: String,
    pub kind: String,
    pub preset: String,
    pub latent: usize,
}

/// What `dce score` measured (the `--json` file).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct ScoreReport {
    pub dce_version: String,
    pub frames: u64,
    /// "test" or "all".
    pub split: String,
    pub test_fraction: f64,
    /// The P of Table 2: "exact" or "paper".
    pub collision_method: String,
    pub robot_radius_m: f32,
    pub min_range_m: f32,
    pub max_range_m: f32,
    /// [width, height] frames were scored at.
    pub size: [u32; 2],
    pub data: Vec<String>,
    pub models: Vec<ModelInfo>,
    pub latent_dims: Vec<usize>,
    pub table1: Vec<Row>,
    pub table2: Vec<Row>,
    pub skipped_frames: u64,
    pub unpaired_frames: u64,
    pub seconds: f64,
}

/// Which sums a frame contributes to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
struct Key {
    table: u8,
    /// Order within the table (see [`method_name`]).
    method: u8,
    latent: usize,
    /// Index into the models, for model rows.
    model: Option<usize>,
}

/// Method codes in table order.
const T1_VAE: u8 = 0;
const T1_WAVELET: u8 = 1;
const T1_FFT: u8 = 2;
const T2_DCE: u8 = 0;
/// A DCE with its `dce calibrate` margins applied (`--conservative`).
const T2_DCE_CAL: u8 = 1;
const T2_P_VAE: u8 = 2;
const T2_P_WAVELET: u8 = 3;
const T2_P_FFT: u8 = 4;

fn method_name(table: u8, method: u8) -> &'static str {
    match (table, method) {
        (1, T1_VAE) => "vae",
        (1, T1_WAVELET) => "wavelet",
        (1, T1_FFT) => "fft",
        (2, T2_DCE) => "dce",
        (2, T2_DCE_CAL) => "dce+margins",
        (2, T2_P_VAE) => "P(vae)",
        (2, T2_P_WAVELET) => "P(wavelet)",
        (2, T2_P_FFT) => "P(fft)",
        _ => "?",
    }
}

fn t1_code(b: Baseline) -> u8 {
    match b {
        Baseline::Wavelet => T1_WAVELET,
        Baseline::Fft => T1_FFT,
    }
}

fn t2_code(b: Baseline) -> u8 {
    match b {
        Baseline::Wavelet => T2_P_WAVELET,
        Baseline::Fft => T2_P_FFT,
    }
}

/// Everything a frame's scoring needs, shared by every thread.
struct Setup {
    models: Vec<(PathBuf, Model)>,
    baselines: Vec<Baseline>,
    latents: Vec<usize>,
    method: CollisionMethod,
    robot: RobotShape,
    limits: RangeLimits,
    grid_latent: usize,
}

/// What one frame adds: its sums per row, and its grid images when asked.
type FrameScore = (Vec<(Key, ErrorSums)>, Option<GridFrame>);

/// Images kept for a frame's grid.
pub struct GridFrame {
    title: String,
    width: usize,
    height: usize,
    depth: Vec<f32>,
    collision: Vec<f32>,
    /// (name, image) against the depth, then against the collision image.
    table1: Vec<(String, Vec<f32>)>,
    table2: Vec<(String, Vec<f32>)>,
}

/// Scores the models and baselines of `opts` on its data; `progress` counts frames.
pub fn score(opts: &ScoreOptions, progress: &indicatif::ProgressBar) -> anyhow::Result<Scored> {
    let started = Instant::now();
    let args = opts;
    let method = opts.method;
    let mut baselines = Vec::new();
    for &b in &opts.baselines {
        if !baselines.contains(&b) {
            baselines.push(b);
        }
    }
    // Table order: wavelet above FFT.
    baselines.sort_by_key(|b| t1_code(*b));
    let mut latents = args.latent_dims.clone();
    latents.sort_unstable();
    latents.dedup();
    if let Some(n) = latents.iter().find(|n| **n < 2) {
        anyhow::bail!(
            "--latent-dims {n}: latent sizes must be at least 2 (the FFT keeps n/2 coefficients)"
        );
    }
    if args.models.is_empty() && (baselines.is_empty() || latents.is_empty()) {
        anyhow::bail!("nothing to score: give --models, or baselines and --latent-dims");
    }

    // Models, and the range limits their preprocessing needs.
    let mut models = Vec::new();
    for path in &args.models {
        let model =
            Model::load(path).with_context(|| format!("loading model {}", path.display()))?;
        models.push((path.clone(), model));
    }
    let mut limits = opts.limits_given;
    if let Some((path, m)) = models.first() {
        let model_limits = m.meta().limits;
        if opts.limits_given != RangeLimits::default() && opts.limits_given != model_limits {
            anyhow::bail!(
                "--min-range/--max-range {}/{} differ from the model's {}/{} ({}); leave them out to use the model's",
                opts.limits_given.min_m,
                opts.limits_given.max_m,
                model_limits.min_m,
                model_limits.max_m,
                path.display()
            );
        }
        limits = model_limits;
    }
    for (path, m) in &models {
        if m.meta().limits != limits {
            anyhow::bail!(
                "{}: range limits {}/{} m differ from {}/{} m of the other models; score them separately",
                path.display(),
                m.meta().limits.min_m,
                m.meta().limits.max_m,
                limits.min_m,
                limits.max_m
            );
        }
    }
    let radius = match args.robot_radius {
        Some(r) => r,
        None => models
            .iter()
            .find_map(|(_, m)| {
                (m.meta().kind == ModelKind::Dce)
                    .then_some(m.meta().robot_radius_m)
                    .flatten()
            })
            .unwrap_or(0.2),
    };
    let robot = RobotShape::cube(radius)?;
    let grid_latent = args
        .grid_latent
        .or_else(|| latents.contains(&64).then_some(64))
        .or_else(|| latents.first().copied())
        .or_else(|| models.first().map(|(_, m)| m.meta().latent))
        .unwrap_or(64);
    let resize_to = opts.size;

    let test_fraction = args.test_fraction.unwrap_or(0.15);
    let mut read = opts.read.clone();
    read.limits = limits;
    let set = TrainingSet::open(
        &args.data,
        DataOptions {
            read,
            kind: ModelKind::Dce,
            test_fraction,
            resize_to,
        },
    )
    .context("opening the logs to score")?;
    set.check_test_fraction(args.test_fraction)?;
    // A model scored on collision images made for another robot or range would be compared
    // with the wrong truth.
    for (path, m) in &models {
        let radius = (m.meta().kind == ModelKind::Dce)
            .then_some(m.meta().robot_radius_m)
            .flatten();
        let method = (m.meta().kind == ModelKind::Dce)
            .then_some(m.meta().collision_method.as_deref())
            .flatten();
        if let Some(problem) = set
            .collision_mismatches(radius, method, m.meta().limits)
            .into_iter()
            .next()
        {
            anyhow::bail!(
                "{problem} (model {}): score it on data made with the same parameters",
                path.display()
            );
        }
    }
    let setup = Setup {
        models,
        baselines,
        latents: latents.clone(),
        method,
        robot,
        limits,
        grid_latent,
    };

    let split = if args.all { None } else { Some(Split::Test) };
    let max_frames = args.max_frames.unwrap_or(u64::MAX);
    let mut sums: BTreeMap<Key, ErrorSums> = BTreeMap::new();
    let mut grids: Vec<GridFrame> = Vec::new();
    let mut frames = 0u64;
    let mut size: Option<(u32, u32)> = None;
    let mut pairs = set.pairs(split);
    const BATCH: usize = 16;
    loop {
        let mut batch: Vec<Pair> = Vec::with_capacity(BATCH);
        while batch.len() < BATCH && frames + (batch.len() as u64) < max_frames {
            match pairs.next() {
                Some(p) => batch.push(p.context("reading frames to score")?),
                None => break,
            }
        }
        if batch.is_empty() {
            break;
        }
        for p in &batch {
            let here = (p.depth.width, p.depth.height);
            match size {
                None => size = Some(here),
                Some(s) if s != here => anyhow::bail!(
                    "{} at log time {} ns: a {}x{} frame among {}x{} frames; score one size at a time or give --size",
                    p.topic,
                    p.log_time_ns,
                    here.0,
                    here.1,
                    s.0,
                    s.1
                ),
                _ => {}
            }
        }
        let (w, h) = size.unwrap_or((0, 0));
        let compressors: Vec<Compressor> = setup
            .baselines
            .iter()
            .map(|b| Compressor::new(*b, w as usize, h as usize))
            .collect::<crate::Result<_>>()?;
        // Models run batched (candle parallelises inside); the rest is parallel over frames.
        let depths: Vec<DepthImage> = batch.iter().map(|p| p.depth.clone()).collect();
        // Per model and frame: the reconstruction and, for a calibrated DCE, its conservative
        // image, both made at the model's input size (where the inflation radius is counted)
        // and then resized to the frame's.
        let mut model_outputs: Vec<Vec<ModelOutput>> = Vec::with_capacity(setup.models.len());
        for (path, m) in &setup.models {
            let out = m
                .encode_reconstruct(&depths)
                .with_context(|| format!("running {}", path.display()))?;
            let calibration = m.meta().calibration.as_ref();
            model_outputs.push(
                out.into_par_iter()
                    .map(|e| -> crate::Result<ModelOutput> {
                        let o = &e.reconstruction_m;
                        Ok(ModelOutput {
                            conservative: match calibration {
                                Some(c) => Some(resize_nearest(
                                    &c.conservative(
                                        o,
                                        e.lower_m.as_deref(),
                                        m.input_size().0 as usize,
                                    )?,
                                    m.input_size(),
                                    (w, h),
                                )),
                                None => None,
                            },
                            recon: resize_nearest(o, m.input_size(), (w, h)),
                        })
                    })
                    .collect::<crate::Result<Vec<_>>>()
                    .with_context(|| format!("running {}", path.display()))?,
            );
        }
        let first_index = frames;
        let results: Vec<FrameScore> = batch
            .par_iter()
            .enumerate()
            .map(|(i, pair)| {
                let outputs: Vec<&ModelOutput> = model_outputs.iter().map(|o| &o[i]).collect();
                let want_grid = ((first_index + i as u64) as usize) < args.grid_frames;
                score_frame(pair, &outputs, &compressors, &setup, want_grid).with_context(|| {
                    format!("scoring {} at log time {} ns", pair.topic, pair.log_time_ns)
                })
            })
            .collect::<anyhow::Result<_>>()?;
        for (contributions, grid) in results {
            for (key, s) in contributions {
                match sums.get_mut(&key) {
                    Some(total) => total.merge(&s)?,
                    None => {
                        sums.insert(key, s);
                    }
                }
            }
            grids.extend(grid);
        }
        frames += batch.len() as u64;
        progress.set_position(frames);
    }
    progress.finish_and_clear();
    let stats = set.stats();
    if frames == 0 {
        anyhow::bail!(
            "no frames to score in {}: {}",
            args.data
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
            if args.all {
                "the logs hold no depth frames paired with a collision image (run dce collide first)".to_string()
            } else {
                format!(
                    "none of the paired frames fell in the test split ({:.0} %); give --all to score every frame",
                    test_fraction * 100.0
                )
            }
        );
    }
    if opts.strict && stats.skipped_frames > 0 {
        anyhow::bail!(
            "--strict: {} frames could not be read: {}",
            stats.skipped_frames,
            stats.skipped_reasons.join("; ")
        );
    }

    let row = |key: &Key, s: &ErrorSums| {
        let summary = s.summary();
        let method = method_name(key.table, key.method).to_string();
        Row {
            paper_mse_255: paper_mse_255(key.table, &method, key.latent),
            method,
            latent: key.latent,
            model: key.model.map(|i| setup.models[i].0.display().to_string()),
            frames: summary.images,
            valid_pixels: summary.valid_pixels,
            mse_255: summary.mse_255,
            mse_m2: summary.mse_m2,
            mae_m: summary.mae_m,
            image_sse_unit: summary.image_sse_unit,
            over_claim: summary.over_claim,
            over_claim_0_5m: summary.over_claim_0_5m,
            over_claim_frame_p95: summary.over_claim_frame_p95,
            mae_by_band_m: summary.mae_by_band_m,
            bias_by_band_m: summary.bias_by_band_m,
        }
    };
    let (w, h) = size.unwrap_or((0, 0));
    let report = ScoreReport {
        dce_version: crate::VERSION.to_string(),
        frames,
        split: if args.all {
            "all".into()
        } else {
            "test".into()
        },
        test_fraction,
        collision_method: method.as_str().to_string(),
        robot_radius_m: radius,
        min_range_m: limits.min_m,
        max_range_m: limits.max_m,
        size: [w, h],
        data: args.data.iter().map(|p| p.display().to_string()).collect(),
        models: setup
            .models
            .iter()
            .map(|(p, m)| ModelInfo {
                path: p.display().to_string(),
                id: m.id().to_string(),
                kind: m.meta().kind.name().to_string(),
                preset: m.meta().preset.name(),
                latent: m.meta().latent,
            })
            .collect(),
        latent_dims: latents,
        table1: sums
            .iter()
            .filter(|(k, _)| k.table == 1)
            .map(|(k, s)| row(k, s))
            .collect(),
        table2: sums
            .iter()
            .filter(|(k, _)| k.table == 2)
            .map(|(k, s)| row(k, s))
            .collect(),
        skipped_frames: stats.skipped_frames,
        unpaired_frames: stats.unpaired,
        seconds: started.elapsed().as_secs_f64(),
    };

    Ok(Scored {
        report,
        grids,
        radius_m: radius,
        skipped_reasons: stats.skipped_reasons,
    })
}

/// One model's output for one frame, at the frame's size.
struct ModelOutput {
    recon: Vec<f32>,
    /// A calibrated DCE's conservative image ([`crate::model::Calibration::conservative`]).
    conservative: Option<Vec<f32>>,
}

/// The sums one frame adds to, and its grid images when asked.
fn score_frame(
    pair: &Pair,
    model_outputs: &[&ModelOutput],
    compressors: &[Compressor],
    setup: &Setup,
    want_grid: bool,
) -> anyhow::Result<FrameScore> {
    let max = setup.limits.max_m;
    let (w, h) = (pair.depth.width, pair.depth.height);
    let depth_truth = baseline_input(&pair.depth, max);
    let Some(collision) = &pair.collision else {
        anyhow::bail!("no collision image paired with this frame");
    };
    let collision_truth: Vec<f32> = baseline_input(collision, max);
    let mut out = Vec::new();
    let mut grid = want_grid.then(|| GridFrame {
        title: format!(
            "{} at {:.3} s (latent {})",
            pair.topic,
            pair.log_time_ns as f64 * 1e-9,
            setup.grid_latent
        ),
        width: w as usize,
        height: h as usize,
        depth: depth_truth.clone(),
        collision: collision_truth.clone(),
        table1: Vec::new(),
        table2: Vec::new(),
    });
    let sums_of = |prediction: &[f32], truth: &[f32]| -> anyhow::Result<ErrorSums> {
        let mut s = ErrorSums::new(max);
        s.add_image(prediction, truth)?;
        Ok(s)
    };
    let p_of = |recon: &[f32]| -> Vec<f32> {
        let image = DepthImage {
            width: w,
            height: h,
            depth_m: recon
                .iter()
                .map(|&d| DepthImage::canonical(d, setup.limits))
                .collect(),
        };
        collision_image(
            &image,
            &pair.intrinsics,
            &setup.robot,
            setup.method,
            setup.limits,
        )
        .depth_m
    };

    // Models of one kind shown side by side in the grid are told apart by file name.
    let shown = |kind: ModelKind| {
        setup
            .models
            .iter()
            .filter(|(_, m)| m.meta().kind == kind && m.meta().latent == setup.grid_latent)
            .count()
    };
    let grid_name = |what: &str, path: &Path, kind: ModelKind| {
        if shown(kind) > 1 {
            let stem = path.file_stem().map(|f| f.to_string_lossy().into_owned());
            format!("{what} ({})", stem.unwrap_or_default())
        } else {
            what.to_string()
        }
    };
    let mut dces_in_grid = 0;
    for (i, ((path, model), output)) in setup.models.iter().zip(model_outputs).enumerate() {
        let recon = &output.recon;
        let latent = model.meta().latent;
        let show = latent == setup.grid_latent;
        match model.meta().kind {
            ModelKind::Vae => {
                out.push((
                    Key {
                        table: 1,
                        method: T1_VAE,
                        latent,
                        model: Some(i),
                    },
                    sums_of(recon, &depth_truth)?,
                ));
                let p = p_of(recon);
                out.push((
                    Key {
                        table: 2,
                        method: T2_P_VAE,
                        latent,
                        model: Some(i),
                    },
                    sums_of(&p, &collision_truth)?,
                ));
                if let (Some(g), true) = (grid.as_mut(), show) {
                    g.table1
                        .push((grid_name("vae", path, ModelKind::Vae), recon.to_vec()));
                    g.table2
                        .push((grid_name("P(vae)", path, ModelKind::Vae), p));
                }
            }
            ModelKind::Dce => {
                out.push((
                    Key {
                        table: 2,
                        method: T2_DCE,
                        latent,
                        model: Some(i),
                    },
                    sums_of(recon, &collision_truth)?,
                ));
                if let (Some(g), true) = (grid.as_mut(), show) {
                    // The DCEs first, in the order given.
                    let name = grid_name("dce", path, ModelKind::Dce);
                    g.table2.insert(dces_in_grid, (name, recon.to_vec()));
                    dces_in_grid += 1;
                }
                // Scored twice where calibrated, so the MSE price of the margins is visible.
                if let Some(conservative) = &output.conservative {
                    out.push((
                        Key {
                            table: 2,
                            method: T2_DCE_CAL,
                            latent,
                            model: Some(i),
                        },
                        sums_of(conservative, &collision_truth)?,
                    ));
                }
            }
        }
    }
    for compressor in compressors {
        let b = compressor.baseline();
        let recons = compressor.compress_many(&depth_truth, &setup.latents)?;
        for (&latent, recon) in setup.latents.iter().zip(recons) {
            out.push((
                Key {
                    table: 1,
                    method: t1_code(b),
                    latent,
                    model: None,
                },
                sums_of(&recon, &depth_truth)?,
            ));
            let p = p_of(&recon);
            out.push((
                Key {
                    table: 2,
                    method: t2_code(b),
                    latent,
                    model: None,
                },
                sums_of(&p, &collision_truth)?,
            ));
            if let (Some(g), true) = (grid.as_mut(), latent == setup.grid_latent) {
                g.table1.push((b.name().to_string(), recon));
                g.table2.push((format!("P({})", b.name()), p));
            }
        }
    }
    Ok((out, grid))
}

fn fmt_opt(v: Option<f64>, decimals: usize) -> String {
    match v {
        Some(x) => format!("{x:.decimals$}"),
        None => "-".into(),
    }
}

/// A signed value with its sign always shown (+0.120, -0.950).
fn fmt_signed(v: Option<f64>, decimals: usize) -> String {
    match v {
        Some(x) => format!("{x:+.decimals$}"),
        None => "-".into(),
    }
}

fn fmt_percent(v: Option<f64>) -> String {
    match v {
        Some(x) => format!("{:.2} %", x * 100.0),
        None => "-".into(),
    }
}

fn method_label(r: &Row, report: &ScoreReport) -> String {
    // Tell models of the same kind and latent apart by file name.
    let duplicates = report
        .table1
        .iter()
        .chain(&report.table2)
        .filter(|o| o.method == r.method && o.latent == r.latent)
        .count()
        > 1;
    match (&r.model, duplicates) {
        (Some(m), true) => format!(
            "{} ({})",
            r.method,
            Path::new(m)
                .file_name()
                .map(|f| f.to_string_lossy().into_owned())
                .unwrap_or_default()
        ),
        _ => r.method.clone(),
    }
}

fn table_lines(rows: &[Row], report: &ScoreReport, with_robot_columns: bool) -> Vec<Vec<String>> {
    let mut lines = vec![];
    let mut header = vec![
        "method".to_string(),
        "latent".into(),
        "MSE (0..255)".into(),
        "paper".into(),
        "MSE (m^2)".into(),
        "MAE (m)".into(),
        "SSE/frame [0,1]".into(),
    ];
    if with_robot_columns {
        header.push("over-claim >5cm".into());
        header.push("frame p95".into());
        header.push(">0.5m".into());
        for b in DISTANCE_BANDS {
            header.push(format!("MAE {} m", b.name));
        }
        for b in DISTANCE_BANDS {
            header.push(format!("bias {} m", b.name));
        }
    }
    lines.push(header);
    for r in rows {
        let mut line = vec![
            method_label(r, report),
            r.latent.to_string(),
            fmt_opt(r.mse_255, 2),
            fmt_opt(r.paper_mse_255, 2),
            fmt_opt(r.mse_m2, 4),
            fmt_opt(r.mae_m, 3),
            fmt_opt(r.image_sse_unit, 1),
        ];
        if with_robot_columns {
            line.push(fmt_percent(r.over_claim));
            line.push(fmt_percent(r.over_claim_frame_p95));
            line.push(fmt_percent(r.over_claim_0_5m));
            for b in DISTANCE_BANDS {
                line.push(fmt_opt(r.mae_by_band_m.get(b.name).copied().flatten(), 3));
            }
            for b in DISTANCE_BANDS {
                line.push(fmt_signed(
                    r.bias_by_band_m.get(b.name).copied().flatten(),
                    3,
                ));
            }
        }
        lines.push(line);
    }
    lines
}

fn heading(report: &ScoreReport) -> String {
    format!(
        "{} {} frames at {}x{}; P = {} collision image, robot radius {} m; max range {} m",
        report.frames,
        report.split,
        report.size[0],
        report.size[1],
        report.collision_method,
        report.robot_radius_m,
        report.max_range_m
    )
}

/// Both tables as aligned text (what `dce score` prints).
pub fn text_tables(report: &ScoreReport) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "{}", heading(report));
    for (title, rows, robot) in [
        (
            "Table 1: reconstruction of the depth image",
            &report.table1,
            true,
        ),
        ("Table 2: against the collision image", &report.table2, true),
    ] {
        let _ = writeln!(out, "\n{title}");
        if rows.is_empty() {
            let _ = writeln!(
                out,
                "  (no rows: {})",
                if report.table1.is_empty() {
                    "no VAE model or baseline"
                } else {
                    "no DCE model"
                }
            );
            continue;
        }
        let lines = table_lines(rows, report, robot);
        let widths: Vec<usize> = (0..lines[0].len())
            .map(|c| lines.iter().map(|l| l[c].len()).max().unwrap_or(0))
            .collect();
        for l in &lines {
            let cells: Vec<String> = l
                .iter()
                .enumerate()
                .map(|(c, s)| {
                    if c == 0 {
                        format!("{s:<w$}", w = widths[c])
                    } else {
                        format!("{s:>w$}", w = widths[c])
                    }
                })
                .collect();
            let _ = writeln!(out, "  {}", cells.join("  "));
        }
    }
    out
}

/// Both tables in Markdown, next to the paper's numbers.
pub fn markdown(report: &ScoreReport) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "# dce score\n\n{}.\n", heading(report));
    let _ = writeln!(
        out,
        "MSE (0..255) is the per-pixel MSE of values scaled to 0..255 (depth / {} m * 255) over valid pixels, the \
         reading of the paper's tables we find most likely; SSE/frame [0,1] is the other reading (per-frame sum of \
         squares on [0, 1]). Over-claim: share of valid pixels where the method claims more than 5 cm more free \
         space than the truth. Invalid pixels are left out.\n",
        report.max_range_m
    );
    for (title, rows) in [
        ("Table 1: reconstruction of the depth image", &report.table1),
        ("Table 2: against the collision image", &report.table2),
    ] {
        let _ = writeln!(out, "## {title}\n");
        if rows.is_empty() {
            let _ = writeln!(out, "(no rows)\n");
            continue;
        }
        let lines = table_lines(rows, report, true);
        let _ = writeln!(out, "| {} |", lines[0].join(" | "));
        let _ = writeln!(
            out,
            "|{}|",
            lines[0]
                .iter()
                .enumerate()
                .map(|(i, _)| if i == 0 { "---" } else { "---:" })
                .collect::<Vec<_>>()
                .join("|")
        );
        for l in &lines[1..] {
            let _ = writeln!(out, "| {} |", l.join(" | "));
        }
        let _ = writeln!(out);
    }
    let _ = writeln!(
        out,
        "Data: {}. Models: {}. dce {}; {:.1} s.",
        report.data.join(", "),
        if report.models.is_empty() {
            "none".to_string()
        } else {
            report
                .models
                .iter()
                .map(|m| {
                    format!(
                        "{} ({} {} latent {}, id {})",
                        m.path, m.kind, m.preset, m.latent, m.id
                    )
                })
                .collect::<Vec<_>>()
                .join(", ")
        },
        report.dce_version,
        report.seconds
    );
    out
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// One line per row, columns [`CSV_HEADER`]; empty fields where a value is undefined.
pub fn csv(report: &ScoreReport) -> String {
    let mut out = String::from(CSV_HEADER);
    out.push('\n');
    let num = |v: Option<f64>| v.map(|x| format!("{x}")).unwrap_or_default();
    for (table, rows) in [(1, &report.table1), (2, &report.table2)] {
        for r in rows.iter() {
            let bands: Vec<String> = DISTANCE_BANDS
                .iter()
                .map(|b| num(r.mae_by_band_m.get(b.name).copied().flatten()))
                .collect();
            let bias: Vec<String> = DISTANCE_BANDS
                .iter()
                .map(|b| num(r.bias_by_band_m.get(b.name).copied().flatten()))
                .collect();
            let _ = writeln!(
                out,
                "{table},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                csv_field(&r.method),
                r.latent,
                csv_field(r.model.as_deref().unwrap_or("")),
                r.frames,
                r.valid_pixels,
                num(r.mse_255),
                num(r.mse_m2),
                num(r.mae_m),
                num(r.image_sse_unit),
                num(r.over_claim),
                num(r.over_claim_0_5m),
                bands.join(","),
                num(r.paper_mse_255),
                bias.join(",")
            );
        }
    }
    out
}

/// Series for a chart: one per method label, over latent sizes; the paper's values dashed.
fn series(
    report: &ScoreReport,
    rows: &[Row],
    value: impl Fn(&Row) -> Option<f64>,
    with_paper: bool,
) -> Vec<Series> {
    let mut by_label: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    for r in rows {
        let label = method_label(r, report);
        let point = (r.latent as f64, value(r).unwrap_or(f64::NAN));
        match by_label.iter_mut().find(|(l, _)| *l == label) {
            Some((_, pts)) => pts.push(point),
            None => by_label.push((label, vec![point])),
        }
    }
    // The paper's values share their method's colour, dashed.
    let colour_of = |i: usize| crate::plot::chart::PALETTE[i % crate::plot::chart::PALETTE.len()];
    let mut out: Vec<Series> = by_label
        .iter()
        .enumerate()
        .map(|(i, (name, points))| Series {
            name: name.clone(),
            points: points.clone(),
            dashed: false,
            colour: Some(colour_of(i)),
        })
        .collect();
    if with_paper {
        let mut paper: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
        for r in rows {
            if let Some(p) = r.paper_mse_255 {
                let name = format!("{} (paper)", r.method);
                match paper.iter_mut().find(|(l, _)| *l == name) {
                    Some((_, pts)) => {
                        if !pts.iter().any(|(x, _)| *x == r.latent as f64) {
                            pts.push((r.latent as f64, p))
                        }
                    }
                    None => paper.push((name, vec![(r.latent as f64, p)])),
                }
            }
        }
        for (name, points) in paper {
            let method = name.trim_end_matches(" (paper)");
            let i = by_label
                .iter()
                .position(|(l, _)| l == method)
                .unwrap_or(by_label.len() + out.len());
            out.push(Series {
                name,
                points,
                dashed: true,
                colour: Some(colour_of(i)),
            });
        }
    }
    out
}

/// Writes the charts and grids; returns the files written.
pub fn write_plots(
    dir: &Path,
    report: &ScoreReport,
    grids: &[GridFrame],
) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut written = Vec::new();
    let mut save = |name: &str, canvas: crate::plot::Canvas| -> anyhow::Result<()> {
        let path = dir.join(name);
        canvas
            .write_png(&path)
            .with_context(|| format!("writing {}", path.display()))?;
        written.push(path);
        Ok(())
    };
    let subtitle = format!(
        "{} {} frames, P = {}",
        report.frames, report.split, report.collision_method
    );
    for (table, rows, what) in [
        (1, &report.table1, "depth image"),
        (2, &report.table2, "collision image"),
    ] {
        if rows.is_empty() {
            continue;
        }
        let mut chart = LineChart::new(
            format!("Table {table}: MSE against the {what} ({subtitle})"),
            "latent size",
            "MSE (0..255 scale)",
        );
        chart.series = series(report, rows, |r| r.mse_255, true);
        save(&format!("table{table}_mse.png"), chart.render())?;
        let mut chart = LineChart::new(
            format!("Table {table}: over-claims, > 5 cm more free space ({subtitle})"),
            "latent size",
            "share of valid pixels",
        );
        chart.y_format = YFormat::Percent;
        chart.series = series(report, rows, |r| r.over_claim, false);
        save(&format!("table{table}_over_claim.png"), chart.render())?;
    }
    let max = report.max_range_m;
    let error_limit = max / 5.0;
    for (k, g) in grids.iter().enumerate() {
        let panel = |title: &str, values: &[f32], scale: Scale| {
            Some(Panel {
                title: title.to_string(),
                width: g.width,
                height: g.height,
                values: values.to_vec(),
                scale,
            })
        };
        let depth_scale = Scale::Depth { max_m: max };
        let error_scale = Scale::Error {
            limit_m: error_limit,
        };
        // Signed error, NaN where the truth is invalid (not scored).
        let error = |pred: &[f32], truth: &[f32]| -> Vec<f32> {
            pred.iter()
                .zip(truth)
                .map(|(p, t)| if *t > 0.0 { p - t } else { f32::NAN })
                .collect()
        };
        let mut rows = Vec::new();
        let mut r1 = vec![panel("depth (input)", &g.depth, depth_scale)];
        let mut e1 = vec![None];
        for (name, img) in &g.table1 {
            r1.push(panel(name, img, depth_scale));
            e1.push(panel(
                &format!("{name} - depth"),
                &error(img, &g.depth),
                error_scale,
            ));
        }
        let mut r2 = vec![panel("collision (truth)", &g.collision, depth_scale)];
        let mut e2 = vec![None];
        for (name, img) in &g.table2 {
            r2.push(panel(name, img, depth_scale));
            e2.push(panel(
                &format!("{name} - truth"),
                &error(img, &g.collision),
                error_scale,
            ));
        }
        rows.push(r1);
        if !g.table1.is_empty() {
            rows.push(e1);
        }
        rows.push(r2);
        if !g.table2.is_empty() {
            rows.push(e2);
        }
        let grid = ImageGrid {
            title: g.title.clone(),
            rows,
            panel_width: 240,
            depth_max_m: max,
            error_limit_m: Some(error_limit),
        };
        save(&format!("frame_{k}.png"), grid.render())?;
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_numbers_by_latent() {
        assert_eq!(paper_mse_255(1, "fft", 64), Some(1634.52));
        assert_eq!(paper_mse_255(2, "dce", 256), Some(402.66));
        assert_eq!(paper_mse_255(2, "P(fft)", 64), None);
        assert_eq!(paper_mse_255(1, "vae", 48), None);
    }

    #[test]
    fn csv_quotes_fields_with_commas() {
        assert_eq!(csv_field("a,b"), "\"a,b\"");
        assert_eq!(csv_field("P(vae)"), "P(vae)");
    }
}
