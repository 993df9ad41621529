//! `dce adapt MODEL LOGS... -o ADAPTED`: a DCE fitted to a robot's own logs without labels (the
//! collision images `dce collide` adds come from the depth itself).
//!
//! The story: the logs' frames are split by their hash (the split `dce train` uses) into a
//! fine-tune, a calibration and a test part; MODEL is scored on the test part; a copy is
//! fine-tuned on the first part for the time budget (`dce train --init`), calibrated on the
//! second (`dce calibrate`), and scored on the test part again; the adapted model is written
//! with its provenance (`dce.adapt`: the logs' SHA-256s, the parts, both scores). An
//! interrupted run continues with `--resume`. With `--time-budget 0` MODEL's own weights are
//! calibrated on one part and scored on the other: margins fitted to the robot's scenes.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use clap::Parser as _;

use super::args::MarginArgs;
use super::train::TrainSummary;
use super::{Context, Outcome};
use crate::metrics::ErrorSummary;
use crate::model::adapt::{part_of, score, Part, PartCounts, Provenance};
use crate::model::calibration;
use crate::model::data::{content_id_hex, DataOptions, TrainingSet};
use crate::model::io::{self, Precision};
use crate::model::train::parse_budget_s;
use crate::model::{Model, ModelKind};

/// Header key of an adapted model's provenance (JSON, [`Provenance`]).
pub use crate::model::io::ADAPT_KEY;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The DCE to adapt (from `dce train`, `dce calibrate`, or a shipped one).
    #[arg(value_name = "MODEL.safetensors")]
    pub model: PathBuf,
    /// Logs of the robot's own scenes with collision images (`dce collide` them first).
    #[arg(required = true, value_name = "LOGS")]
    pub logs: Vec<PathBuf>,
    /// The adapted model to write (replaced atomically if it exists).
    #[arg(short = 'o', long = "out", value_name = "ADAPTED.safetensors")]
    pub output: PathBuf,
    /// Fine-tuning time (`90s`, `10m`, `1h`), or `0`: no fine-tune, only margins calibrated on
    /// part of the logs and scored on the rest (the fractions may then sum to 1).
    #[arg(long, value_name = "DURATION", value_parser = parse_budget_s, default_value = "10m")]
    pub time_budget: f64,
    /// Share of the frames held out to calibrate the adapted model's margins.
    #[arg(long, value_name = "F", default_value_t = 0.2)]
    pub calibration_fraction: f64,
    /// Share of the frames held out to score MODEL and the adapted model.
    #[arg(long, value_name = "F", default_value_t = 0.2)]
    pub test_fraction: f64,
    /// Over-claim rate the margins promise [default: MODEL's, else 0.05].
    #[arg(long, value_name = "RATE")]
    pub alpha: Option<f64>,
    /// The margins, as `dce calibrate` makes them.
    #[command(flatten)]
    pub margin: MarginArgs,
    /// Fine-tuning learning rate.
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    /// Squared error times W where the reconstruction claims more free space than the truth.
    #[arg(long, value_name = "W", default_value_t = 2.0)]
    pub over_claim_weight: f64,
    /// Continue an interrupted adaptation from its checkpoint (`ADAPTED.finetune.checkpoint.safetensors`).
    #[arg(long)]
    pub resume: bool,
    /// Store the weights as float16.
    #[arg(long)]
    pub f16: bool,
    /// Train on the CPU even when dce was built with CUDA and a GPU is there.
    #[arg(long)]
    pub cpu: bool,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, serde::Serialize)]
struct Summary<'a> {
    model: &'a Path,
    output: &'a Path,
    output_id: String,
    provenance: &'a Provenance,
    alpha: f64,
    /// The margins and what was tried for them, as `dce calibrate --json` gives them.
    calibration: &'a calibration::CalibrationReport,
    /// `None` with `--time-budget 0`.
    training: Option<&'a TrainSummary>,
    seconds: f64,
}

/// Paths of the fine-tune's own files, beside the output (kept for `--resume` until the
/// adaptation finishes).
fn finetune_paths(output: &Path) -> (PathBuf, PathBuf) {
    let stem = output.with_extension("");
    (
        PathBuf::from(format!("{}.finetune.safetensors", stem.display())),
        PathBuf::from(format!(
            "{}.finetune.checkpoint.safetensors",
            stem.display()
        )),
    )
}

pub fn run(args: &Args, ctx: &Context) -> anyhow::Result<Outcome> {
    let started = Instant::now();
    let (cal, test) = (args.calibration_fraction, args.test_fraction);
    let tune = args.time_budget > 0.0;
    if !(cal > 0.0 && test > 0.0 && (cal + test < 1.0 || !tune && cal + test <= 1.0)) {
        anyhow::bail!(
            "--calibration-fraction {cal} and --test-fraction {test}: need both above 0 and together below 1 (the rest fine-tunes), or at most 1 with --time-budget 0"
        );
    }
    if args.resume && !tune {
        anyhow::bail!("--resume with --time-budget 0: there is no fine-tune to continue");
    }
    for input in std::iter::once(&args.model).chain(&args.logs) {
        crate::log::rewrite::check_not_input(input, &args.output)?;
    }
    let (finetuned, checkpoint) = finetune_paths(&args.output);
    if args.resume && !checkpoint.exists() {
        anyhow::bail!(
            "--resume: no checkpoint {} (an adaptation that finished removes it; start without --resume)",
            checkpoint.display()
        );
    }
    let before_model = Model::load(&args.model)?;
    before_model.require_kind(ModelKind::Dce, "dce adapt")?;
    let meta = before_model.meta().clone();
    let alpha = args
        .alpha
        .or(meta.calibration.as_ref().map(|c| c.alpha))
        .unwrap_or(0.05);
    let open = |resize_to| {
        TrainingSet::open(
            &args.logs,
            DataOptions {
                read: crate::log::ReadOptions {
                    limits: meta.limits,
                    recover: ctx.recover,
                    strict: ctx.strict,
                    ..Default::default()
                },
                kind: ModelKind::Dce,
                // Only the fine-tune reads the split; the parts are chosen by `part` below.
                test_fraction: if cal + test < 1.0 { cal + test } else { 0.0 },
                resize_to,
            },
        )
    };
    // Frames at their own size for the scores (as `dce score` sees them), at the network's for
    // the margins (as `dce calibrate` makes them).
    let full = open(None).context("opening the logs")?;
    if let Some(m) = full
        .collision_mismatches(
            meta.robot_radius_m,
            meta.collision_method.as_deref(),
            meta.limits,
        )
        .into_iter()
        .next()
    {
        anyhow::bail!("{m}: adapt on collision images made like the model's training data");
    }
    let ids: Vec<[u8; 32]> = full.sources().iter().map(|s| s.id).collect();
    let part = |source: usize, t: u64| part_of(&ids[source], t, cal, test);

    let mut counts = PartCounts::default();
    let before = score(
        &full,
        &before_model,
        &part,
        Some(&mut counts),
        ctx,
        "score MODEL",
    )?;
    if counts.test == 0 || counts.calibration == 0 || tune && counts.fine_tune == 0 {
        anyhow::bail!(
            "{} frame(s) split into {} to fine-tune, {} to calibrate and {} to test: every part needs frames (more logs, or other fractions)",
            counts.fine_tune + counts.calibration + counts.test,
            counts.fine_tune,
            counts.calibration,
            counts.test
        );
    }
    let needed = calibration::min_frames(alpha);
    if counts.calibration < needed {
        anyhow::bail!(
            "{} calibration frame(s) are too few for alpha {alpha} (at least {needed}): give more logs, a larger --calibration-fraction or a larger --alpha",
            counts.calibration
        );
    }
    ctx.say(format!(
        "{} frame(s): {} fine-tune, {} calibration, {} test; MODEL on the test part: MSE {}, over-claim {}",
        counts.fine_tune + counts.calibration + counts.test,
        counts.fine_tune,
        counts.calibration,
        counts.test,
        fmt_mse(&before.raw),
        fmt_rate(&before.raw)
    ));

    // Fine-tune: `dce train` on the fine-tune part (its training split at this test fraction).
    // Without one, MODEL's own weights (and training logs) are calibrated.
    let training = tune
        .then(|| fine_tune(args, ctx, &finetuned, &checkpoint))
        .transpose()?;
    let weights = if tune { &finetuned } else { &args.model };

    // Calibrate on the calibration part.
    let tuned = Model::load(weights)?;
    let small = open(Some(tuned.input_size())).context("opening the logs")?;
    let pb = ctx.progress(None, "calibrate");
    let pairs = small
        .pairs(None)
        .filter(|p| {
            p.as_ref()
                .map_or(true, |p| part(p.source, p.log_time_ns) == Part::Calibration)
        })
        .map(|p| {
            pb.inc(1);
            p.map(|p| {
                let collision = p.collision.unwrap_or_else(|| p.depth.clone());
                (p.depth, collision)
            })
        });
    let report = calibration::calibrate(
        &tuned,
        pairs,
        &args.margin.band_edges_m(),
        args.margin.promise(alpha),
        small.fingerprint(),
        16,
        args.margin.inflate,
        args.margin.margins,
    )
    .context("calibrating the fine-tuned model")?;
    pb.finish_and_clear();
    let mut adapted_meta = tuned.meta().clone();
    adapted_meta.calibration = Some(report.calibration.clone());
    let adapted = Model::from_network(
        adapted_meta.clone(),
        tuned.network().clone(),
        tuned.device().clone(),
        tuned.id().to_string(),
    );
    let after = score(&full, &adapted, &part, None, ctx, "score the adapted model")?;

    let provenance = Provenance {
        from_model: args.model.display().to_string(),
        from_model_id: before_model.id().to_string(),
        logs_sha256: ids.iter().map(content_id_hex).collect(),
        calibration_fraction: cal,
        test_fraction: test,
        frames: counts,
        time_budget_s: args.time_budget,
        before,
        after,
    };
    let mut file = io::read(weights)?;
    file.header
        .insert(ADAPT_KEY.into(), serde_json::to_string(&provenance)?);
    file.write_weights_only(&args.output, &adapted_meta, Precision::f16_if(args.f16))?;
    let output_id = io::model_id(
        &std::fs::read(&args.output)
            .with_context(|| format!("reading {}", args.output.display()))?,
    );
    // The adaptation is whole: its intermediate files are no longer needed to resume it.
    for p in [&finetuned, &checkpoint] {
        let _ = std::fs::remove_file(p);
    }

    let (b, a) = (&provenance.before, &provenance.after);
    ctx.say(format!(
        "{} -> {}: on the {} test frame(s), MSE {} -> {}, over-claim {} -> {}; with margins (alpha {alpha}) MSE {} -> {}, over-claim {} -> {}",
        args.model.display(),
        args.output.display(),
        provenance.frames.test,
        fmt_mse(&b.raw),
        fmt_mse(&a.raw),
        fmt_rate(&b.raw),
        fmt_rate(&a.raw),
        b.conservative.as_ref().map_or("-".into(), fmt_mse),
        a.conservative.as_ref().map_or("-".into(), fmt_mse),
        b.conservative.as_ref().map_or("-".into(), fmt_rate),
        a.conservative.as_ref().map_or("-".into(), fmt_rate),
    ));
    if let (Some(bm), Some(am)) = (b.raw.mse_255, a.raw.mse_255) {
        if am > bm {
            ctx.warn(format!(
                "the adapted model is worse than {} on the test part (MSE {am:.0} against {bm:.0}): keep the original, or adapt with more frames or a lower --lr",
                args.model.display()
            ));
        }
    }
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&Summary {
                model: &args.model,
                output: &args.output,
                output_id,
                provenance: &provenance,
                alpha,
                calibration: &report,
                training: training.as_ref(),
                seconds: started.elapsed().as_secs_f64(),
            })?
        );
    }
    let stats = full.stats();
    Ok(
        if stats.skipped_frames > 0 || training.is_some_and(|t| t.skipped_frames > 0) {
            Outcome::LostData
        } else {
            Outcome::Success
        },
    )
}

/// `dce train --init MODEL` (or `--resume` its checkpoint) on the fine-tune part.
fn fine_tune(
    args: &Args,
    ctx: &Context,
    finetuned: &Path,
    checkpoint: &Path,
) -> anyhow::Result<TrainSummary> {
    #[derive(clap::Parser)]
    struct Train {
        #[command(flatten)]
        args: super::train::Args,
    }
    let s = |p: &Path| p.display().to_string();
    let mut argv: Vec<String> = vec!["train".into()];
    argv.extend(args.logs.iter().map(|p| s(p)));
    if args.resume {
        argv.extend(["--resume".into(), s(checkpoint)]);
    } else {
        argv.extend([
            "--init".into(),
            s(&args.model),
            "--test-fraction".into(),
            (args.calibration_fraction + args.test_fraction).to_string(),
            "--lr".into(),
            args.lr.to_string(),
            "--over-claim-weight".into(),
            args.over_claim_weight.to_string(),
            // Few frames: flips, dropouts and noise keep the fine-tune from learning them by heart.
            "--augment".into(),
        ]);
    }
    argv.extend([
        "--out".into(),
        s(finetuned),
        "--checkpoint".into(),
        s(checkpoint),
        // The budget decides when to stop, not the epochs.
        "--epochs".into(),
        "1000000".into(),
        "--time-budget".into(),
        format!("{}s", args.time_budget),
    ]);
    if args.cpu {
        argv.push("--cpu".into());
    }
    let train = Train::try_parse_from(&argv)
        .map_err(|e| anyhow::anyhow!("fine-tune arguments {argv:?}: {e}"))?;
    let (summary, _) = super::train::train(&train.args, ctx).context("fine-tuning")?;
    Ok(summary)
}

fn fmt_mse(s: &ErrorSummary) -> String {
    s.mse_255.map_or("-".into(), |m| format!("{m:.0}"))
}

fn fmt_rate(s: &ErrorSummary) -> String {
    s.over_claim
        .map_or("-".into(), |r| format!("{:.1} %", 100.0 * r))
}
