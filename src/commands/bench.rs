//! `dce bench`: how fast the network trains and encodes on this machine, layer by layer and as a
//! whole, next to PyTorch (`benches/dce_torch.py`, run in the same invocation when python3 and
//! torch are installed), with the ratios ([`crate::benchmark`] measures and renders).

use std::io::Write;

use super::{Context, Outcome};
use crate::benchmark::{render, report, summary, BenchOptions};

/// Options of `dce bench`.
#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// Batch size of the training step and of the per-layer table.
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Training steps timed, after one warm-up step.
    #[arg(long, default_value_t = 5)]
    pub steps: usize,
    /// Latent size of the network.
    #[arg(long, default_value_t = 32)]
    pub latent: usize,
    /// Input size of the network: paper (480x270), small (240x135) or WIDTHxHEIGHT; PyTorch
    /// builds the same layers from dce's table.
    #[arg(long, default_value = "paper", value_name = "PRESET")]
    pub preset: String,
    /// Runs per timing in the per-layer table and for the encode latency (medians are reported).
    #[arg(long, default_value_t = 5)]
    pub runs: usize,
    /// Also time candle's own convolution ops per layer (slow: seconds per layer).
    #[arg(long)]
    pub stock: bool,
    /// Times the whole network this many times, alternating with PyTorch, and reports the
    /// medians: the machine's speed drifts over minutes, so one pair of runs can mislead.
    #[arg(long, default_value_t = 1)]
    pub rounds: usize,
    /// Skip the per-layer table.
    #[arg(long)]
    pub no_layers: bool,
    /// Skip PyTorch even when it is installed.
    #[arg(long)]
    pub no_torch: bool,
    /// Python interpreter for the PyTorch comparison.
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// Print one JSON object on stdout instead of the tables.
    #[arg(long)]
    pub json: bool,
    /// Time the whole network on the first CUDA GPU (a build with `--features cuda`), and
    /// PyTorch on CUDA too; the per-layer table (CPU kernels) is skipped.
    #[arg(long)]
    pub cuda: bool,
}

impl Args {
    /// What to measure (all but `--json`, which is how to print it).
    pub fn options(&self) -> BenchOptions {
        BenchOptions {
            batch: self.batch,
            steps: self.steps,
            latent: self.latent,
            preset: self.preset.clone(),
            runs: self.runs,
            stock: self.stock,
            rounds: self.rounds,
            no_layers: self.no_layers,
            no_torch: self.no_torch,
            python: self.python.clone(),
            cuda: self.cuda,
        }
    }
}

pub fn run(args: &Args, ctx: &Context) -> anyhow::Result<Outcome> {
    let report = report(&args.options(), ctx)?;
    let mut out = std::io::stdout().lock();
    if args.json {
        serde_json::to_writer_pretty(&mut out, &report)?;
        writeln!(out)?;
    } else {
        write!(out, "{}", render(&report))?;
    }
    ctx.say(summary(&report));
    Ok(Outcome::Success)
}
