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
}

pub fn run(args: &Args, ctx: &Context) -> anyhow::Result<Outcome> {
    crate::log::rewrite::check_not_input(&args.model, &args.output)?;
    let file = io::read(&args.model)?;
    // Provenance travels with the weights; the checkpoint's state does not.
    file.write_weights_only(
        &args.output,
        &file.meta,
        if args.f16 {
            Precision::F16
        } else {
            Precision::F32
        },
    )?;
    let size = std::fs::metadata(&args.output)
        .map(|m| m.len())
        .unwrap_or(0);
    ctx.say(format!(
        "{} -> {} ({} model, latent {}, {}, {:.1} MB)",
        args.model.display(),
        args.output.display(),
        file.meta.kind,
        file.meta.latent,
        if args.f16 { "float16" } else { "float32" },
        size as f64 / 1e6
    ));
    Ok(Outcome::Success)
}
