//! `dce calibrate MODEL DATA... -o OUT --alpha 0.05`: free-space margins for a DCE, from logs it
//! never trained on, stored in a copy of the model file (see [`crate::model::calibration`]).
//! `dce encode --conservative`, `dce score` and `dce view` use them.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;

use super::args::MarginArgs;
use super::{Context, Outcome};
use crate::log::ReadArgs;
use crate::model::calibration::{self, CalibrationReport};
use crate::model::data::{DataOptions, TrainingSet};
use crate::model::io::{self, Precision};
use crate::model::{Model, ModelKind};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The DCE model file (from `dce train`).
    #[arg(value_name = "MODEL.safetensors")]
    pub model: PathBuf,
    /// Calibration logs from `dce collide` or `dce dataset build`, none of them training data.
    #[arg(required = true, value_name = "DATA")]
    pub data: Vec<PathBuf>,
    /// The calibrated model file to write (replaced atomically if it exists).
    #[arg(short = 'o', long = "out", value_name = "OUT.safetensors")]
    pub output: PathBuf,
    /// The share of valid pixels allowed to claim more free space than the truth (by more than
    /// --tolerance; of a new frame's pixels in expectation, or in each band with --allocate
    /// per-band).
    #[arg(long, default_value_t = 0.05, value_name = "RATE")]
    pub alpha: f64,
    #[command(flatten)]
    pub margin: MarginArgs,
    /// Store the weights as float16 (half the size; computed in f32 when loaded).
    #[arg(long)]
    pub f16: bool,
    #[command(flatten)]
    pub read: ReadArgs,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, serde::Serialize)]
struct Summary {
    model: PathBuf,
    output: PathBuf,
    #[serde(flatten)]
    report: CalibrationReport,
    seconds: f64,
}

pub fn run(args: &Args, ctx: &Context) -> anyhow::Result<Outcome> {
    let started = Instant::now();
    let model = Model::load(&args.model)?;
    model.require_kind(ModelKind::Dce, "dce calibrate")?;
    let meta = model.meta().clone();
    for input in std::iter::once(&args.model).chain(&args.data) {
        crate::log::rewrite::check_not_input(input, &args.output)?;
    }
    let data = TrainingSet::open(
        &args.data,
        DataOptions {
            read: crate::log::ReadOptions {
                limits: meta.limits,
                ..ctx.read_options(&args.read)?
            },
            kind: ModelKind::Dce,
            test_fraction: 0.0,
            resize_to: Some(model.input_size()),
        },
    )
    .context("opening the calibration data")?;
    // Margins from frames the model trained on would be too narrow for frames it never saw.
    let file = io::read(&args.model)?;
    let trained_on: Vec<&str> = file
        .header
        .get(io::TRAINING_LOGS_KEY)
        .map(|v| v.split(',').collect())
        .unwrap_or_default();
    for s in data.sources() {
        if trained_on.contains(&crate::model::data::content_id_hex(&s.id).as_str()) {
            anyhow::bail!(
                "{}: the model was trained on this log (its {} lists it): calibrate on logs it never saw, or the margins \
                 promise less than they keep",
                s.path.display(),
                io::TRAINING_LOGS_KEY
            );
        }
    }
    if let Some(m) = data
        .collision_mismatches(
            meta.robot_radius_m,
            meta.collision_method.as_deref(),
            meta.limits,
        )
        .into_iter()
        .next()
    {
        anyhow::bail!("{m}: calibrate on collision images made like the model's training data");
    }
    let edges = args.margin.band_edges_m();
    let pb = ctx.progress(None, "calibrate");
    let pairs = data.pairs(None).map(|p| {
        pb.inc(1);
        p.map(|p| {
            let collision = p.collision.unwrap_or_else(|| p.depth.clone());
            (p.depth, collision)
        })
    });
    let report = calibration::calibrate(
        &model,
        pairs,
        &edges,
        args.margin.promise(args.alpha),
        data.fingerprint(),
        16,
        args.margin.inflate,
        args.margin.margins,
    )?;
    pb.finish_and_clear();
    let mut out_meta = file.meta.clone();
    out_meta.calibration = Some(report.calibration.clone());
    file.write_weights_only(&args.output, &out_meta, Precision::f16_if(args.f16))?;
    let c = &report.calibration;
    ctx.say(format!(
        "{} frame(s) of {} log(s) -> {}: alpha {} ({}, claims more than {} m above the truth), over-claim (> 5 cm) \
         {:.1} % raw, {:.1} % calibrated on these frames",
        c.frames,
        data.sources().len(),
        args.output.display(),
        c.alpha,
        c.allocation.name(),
        c.tolerance_m,
        100.0 * report.over_claim_raw,
        100.0 * report.over_claim_calibrated
    ));
    for t in &report.inflate_trials {
        let kept = t.rule == c.rule
            && t.inflate_px == c.inflate_px
            && t.scale_offset_m == c.scale_offset_m;
        ctx.say(format!(
            "  {:<6} inflate {:>2} px{}: MSE {:.0}, over-claim {:.1} % on the odd frames (margins from the even){}",
            t.rule.name(),
            t.inflate_px,
            t.scale_offset_m
                .map_or(String::new(), |o| format!(", offset {o} m")),
            t.mse_255,
            100.0 * t.over_claim,
            if kept { "  <- kept" } else { "" }
        ));
    }
    if report.inflate_trials.is_empty() {
        ctx.say(format!("  {} rule, inflate {} px", c.rule, c.inflate_px));
    }
    for line in c.describe_bands(meta.limits.max_m) {
        ctx.say(format!("  {line}"));
    }
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&Summary {
                model: args.model.clone(),
                output: args.output.clone(),
                report,
                seconds: started.elapsed().as_secs_f64(),
            })?
        );
    }
    let stats = data.stats();
    Ok(if stats.skipped_frames > 0 {
        Outcome::LostData
    } else {
        Outcome::Success
    })
}
