//! Command-line arguments (clap) and the entry point. Each subcommand's own arguments live
//! beside its handler in `commands/<name>.rs` (those several share in `commands/args.rs`); this
//! file holds the global options, the list of commands and [`Cli::run`], which hands each to its
//! handler. The dependency goes one way: [`crate::commands`] knows nothing of this file.

use std::process::ExitCode;

use clap::{Args, CommandFactory as _, Parser, Subcommand};

/// The argument types several commands share, also reachable here.
pub use crate::commands::args::{InputHolesArg, KindArg, MethodArg, RerunArgs};
use crate::commands::{self, Context, Outcome};
use crate::RangeLimits;

#[derive(Debug, Parser)]
#[command(
    name = "dce",
    version,
    about = "Depth-camera logs to collision images, training data and tiny latent codes"
)]
pub struct Cli {
    #[command(flatten)]
    pub global: GlobalArgs,
    #[command(subcommand)]
    pub command: Command,
}

/// Options shared by every command.
#[derive(Debug, Clone, Args)]
pub struct GlobalArgs {
    /// Depths below this many metres are invalid.
    #[arg(long, global = true, default_value_t = 0.2, value_name = "M")]
    pub min_range: f32,
    /// Depths beyond this many metres (and no-return pixels) are free out to this range.
    #[arg(long, global = true, default_value_t = 10.0, value_name = "M")]
    pub max_range: f32,
    /// Turn per-frame problems (skipped frames) into an error.
    #[arg(long, global = true)]
    pub strict: bool,
    /// Go past damaged chunks and records, keep what can be read and report what was lost.
    #[arg(long, global = true)]
    pub recover: bool,
    /// No progress bars or summaries on stderr.
    #[arg(long, short, global = true)]
    pub quiet: bool,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the whole method on built-in synthetic data: synth, collide, train, score, plots.
    Demo(crate::commands::demo::Args),
    /// Depth streams, intrinsics and channels of a log.
    Info(crate::commands::info::Args),
    /// Write a log of cluttered procedural depth scenes (ROS 2 Image + CameraInfo).
    Synth(crate::commands::synth::Args),
    /// Add a collision image channel for every depth frame.
    Collide(crate::commands::collide::Args),
    /// Convert a ROS 1 .bag or a ROS 2 bag folder to MCAP.
    Convert(crate::commands::convert::Args),
    /// Build an archivable training dataset from logs, or describe one.
    #[command(subcommand)]
    Dataset(crate::commands::dataset::DatasetCommand),
    /// Train a collision encoder (DCE) or a vanilla VAE.
    Train(Box<crate::commands::train::Args>),
    /// Store free-space margins in a DCE model (split conformal, by band of predicted distance).
    Calibrate(crate::commands::calibrate::Args),
    /// Fit a DCE to your own logs without labels: fine-tune, calibrate and score on separate parts of their frames.
    Adapt(crate::commands::adapt::Args),
    /// Write a model file for shipping: weights and metadata only, optionally float16.
    Export(crate::commands::export::Args),
    /// Plot the learning curves of training runs (test loss against images seen).
    Curves(crate::commands::curves::Args),
    /// Add latent (and reconstruction) channels for every depth frame.
    Encode(crate::commands::encode::Args),
    /// Bring a PyTorch checkpoint of this network into a dce model file.
    ImportWeights(crate::commands::import_weights::Args),
    /// Score models and baselines like the paper's tables.
    Score(crate::commands::score::Args),
    /// Stream comparison images, latents and scores to the rerun viewer.
    #[cfg(feature = "rerun")]
    View(crate::commands::view::Args),
    /// Measure the speed of the kernels against the reference figures.
    Bench(crate::commands::bench::Args),
    /// Print a shell completion script (bash, zsh, fish, powershell, elvish).
    Completions(crate::commands::completions::CompletionsArgs),
    /// Write man pages for dce and every subcommand.
    Man(crate::commands::completions::ManArgs),
}

impl GlobalArgs {
    /// The [`Context`] every command gets: these options, the range limits checked.
    pub fn context(&self) -> anyhow::Result<Context> {
        if !(self.min_range >= 0.0 && self.max_range > self.min_range && self.max_range.is_finite())
        {
            anyhow::bail!(
                "--min-range {} / --max-range {}: need 0 <= min < max, both finite",
                self.min_range,
                self.max_range
            );
        }
        Ok(Context {
            limits: RangeLimits {
                min_m: self.min_range,
                max_m: self.max_range,
            },
            strict: self.strict,
            recover: self.recover,
            quiet: self.quiet,
        })
    }
}

impl Cli {
    /// Runs the command. Exit codes: 0 success, 1 error, 2 usage (clap), 3 finished but lost
    /// data, 130 interrupted.
    pub fn run(self) -> ExitCode {
        // A bad DCE_KERNELS is reported before any work starts, not deep inside the first kernel.
        let result = crate::kernels::Isa::selected()
            .map_err(anyhow::Error::from)
            .and_then(|_| self.global.context())
            .and_then(|ctx| dispatch(&self.command, &ctx));
        match result {
            Ok(Outcome::Success) => ExitCode::SUCCESS,
            Ok(Outcome::LostData) => ExitCode::from(3),
            Err(e) => {
                eprintln!("error: {e:#}");
                if e.downcast_ref::<crate::Error>()
                    .is_some_and(|e| matches!(e, crate::Error::Interrupted))
                {
                    return ExitCode::from(130);
                }
                ExitCode::FAILURE
            }
        }
    }
}

fn dispatch(command: &Command, ctx: &Context) -> anyhow::Result<Outcome> {
    match command {
        Command::Demo(a) => commands::demo::run(a, ctx),
        Command::Info(a) => commands::info::run(a, ctx),
        Command::Synth(a) => commands::synth::run(a, ctx),
        Command::Collide(a) => commands::collide::run(a, ctx),
        Command::Convert(a) => commands::convert::run(a, ctx),
        Command::Dataset(a) => commands::dataset::run(a, ctx),
        Command::Train(a) => commands::train::run(a, ctx),
        Command::Calibrate(a) => commands::calibrate::run(a, ctx),
        Command::Adapt(a) => commands::adapt::run(a, ctx),
        Command::Curves(a) => commands::curves::run(a, ctx),
        Command::Export(a) => commands::export::run(a, ctx),
        Command::Encode(a) => commands::encode::run(a, ctx),
        Command::ImportWeights(a) => commands::import_weights::run(a, ctx),
        Command::Score(a) => commands::score::run(a, ctx),
        #[cfg(feature = "rerun")]
        Command::View(a) => commands::view::run(a, ctx),
        Command::Bench(a) => commands::bench::run(a, ctx),
        Command::Completions(a) => commands::completions::completions(a, Cli::command()),
        Command::Man(a) => commands::completions::man(a, Cli::command(), ctx),
    }
}
