//! `dce export MODEL -o OUT [--f16]`: a model file for shipping: the network's weights and
//! metadata only (a training checkpoint's optimizer state and counters left out), optionally in
//! float16 (half the size; dce computes in f32 whatever the file holds).

use std::path::PathBuf;

use super::{Context, Outcome};
use crate::model::io::{self, Precision};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// A model or checkpoint file (from `dce train`, `dce calibrate`, `dce import-weights`).
    #[arg(value_name = "MODEL.safetensors")]
    pub model: PathBuf,
    /// The model file to write (replaced atomically if it exists).
    #[arg(short = 'o', long = "out", value_name = "OUT.safetensors")]
    pub output: PathBuf,
    /// Store the weights as float16.
    #[arg(long)]
    pub f16: bool,
    /// Record a different rule for invalid input pixels (`fill` or `mark`; see `dce train
    /// --input-holes`): the same weights read holes the other way. Score the result before
    /// shipping it.
    #[arg(long, value_enum, value_name = "RULE")]
    pub input_holes: Option<super::args::InputHolesArg>,
}

pub fn run(args: &Args, ctx: &Context) -> anyhow::Result<Outcome> {
    crate::log::rewrite::check_not_input(&args.model, &args.output)?;
    let file = io::read(&args.model)?;
    let mut meta = file.meta.clone();
    if let Some(rule) = args.input_holes {
        meta.input_holes = rule.into();
    }
    // Provenance travels with the weights; the checkpoint's state does not.
    file.write_weights_only(&args.output, &meta, Precision::f16_if(args.f16))?;
    let size = std::fs::metadata(&args.output)
        .map(|m| m.len())
        .unwrap_or(0);
    ctx.say(format!(
        "{} -> {} ({} model, latent {}, holes {}, {}, {:.1} MB)",
        args.model.display(),
        args.output.display(),
        meta.kind,
        meta.latent,
        meta.input_holes,
        if args.f16 { "float16" } else { "float32" },
        size as f64 / 1e6
    ));
    Ok(Outcome::Success)
}
