//! `dce curves RUN.jsonl... -o curves.png`: learning curves of training runs (the test loss of
//! every evaluation written by `dce train --metrics`, against images seen), one line per run,
//! and a dashed one for the loss on its validation logs where it had them (`--validation`).

use std::path::PathBuf;

use anyhow::Context as _;

use super::{Context, Outcome};
use crate::model::train::{learning_curve, CurvePoint};
use crate::plot::chart::{LineChart, Series};

/// What the x axis counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum XAxis {
    /// Training images seen (with repeats over epochs).
    Images,
    /// Optimizer steps.
    Steps,
    /// Training time in minutes.
    Minutes,
}

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Metrics files of `dce train --metrics` (runs with --eval-every, or their epoch ends).
    #[arg(required = true, value_name = "RUN.jsonl")]
    pub runs: Vec<PathBuf>,
    /// The PNG to write.
    #[arg(short = 'o', long = "out", value_name = "CURVES.png")]
    pub output: PathBuf,
    /// What the x axis counts.
    #[arg(long, value_enum, default_value_t = XAxis::Images)]
    pub x: XAxis,
    /// Plot the reconstruction part of the test loss only (no KL term).
    #[arg(long)]
    pub reconstruction: bool,
    /// Chart title.
    #[arg(long, default_value = "test loss")]
    pub title: String,
    /// Print every run's points as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: &Args, ctx: &Context) -> anyhow::Result<Outcome> {
    let mut chart = LineChart::new(
        args.title.clone(),
        match args.x {
            XAxis::Images => "training images seen",
            XAxis::Steps => "optimizer steps",
            XAxis::Minutes => "training minutes",
        },
        if args.reconstruction {
            "test reconstruction loss (masked SSE per image)"
        } else {
            "test loss"
        },
    );
    chart.log2_x = false;
    let mut all: Vec<(String, Vec<CurvePoint>)> = Vec::new();
    for path in &args.runs {
        let text = std::fs::read_to_string(path)
            .map_err(|e| crate::Error::io(path, e))
            .with_context(|| "reading a metrics file")?;
        let points = learning_curve(&text);
        if points.is_empty() {
            anyhow::bail!(
                "{}: no evaluations in it (train with --metrics and --eval-every N, or finish an epoch)",
                path.display()
            );
        }
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| path.display().to_string());
        let x = |p: &CurvePoint| match args.x {
            XAxis::Images => p.images_seen as f64,
            XAxis::Steps => p.step as f64,
            XAxis::Minutes => p.train_seconds / 60.0,
        };
        let r = args.reconstruction;
        chart.series.push(Series {
            name: name.clone(),
            points: points
                .iter()
                .map(|p| (x(p), pick(r, p.test_loss, p.test_reconstruction)))
                .collect(),
            dashed: false,
            colour: None,
        });
        let validation: Vec<(f64, f64)> = points
            .iter()
            .filter_map(|p| {
                Some((
                    x(p),
                    pick(r, p.validation_loss, p.validation_reconstruction)?,
                ))
            })
            .collect();
        if !validation.is_empty() {
            chart.series.push(Series {
                name: format!("{name} (validation)"),
                points: validation,
                dashed: true,
                colour: None,
            });
        }
        all.push((name, points));
    }
    chart.render().write_png(&args.output)?;
    ctx.say(format!(
        "{} run(s) -> {}",
        args.runs.len(),
        args.output.display()
    ));
    if args.json {
        let map: std::collections::BTreeMap<_, _> = all.into_iter().collect();
        println!("{}", serde_json::to_string_pretty(&map)?);
    }
    Ok(Outcome::Success)
}

/// The loss or its reconstruction part (`--reconstruction`), for the test split's figures and
/// the validation logs' (which a run may not have).
fn pick<T>(reconstruction: bool, loss: T, reconstruction_loss: T) -> T {
    if reconstruction {
        reconstruction_loss
    } else {
        loss
    }
}
