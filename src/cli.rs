//! Command-line arguments (clap). Each subcommand's own arguments live beside its handler
//! in `commands/<name>.rs`; this file holds the global options and the list of commands.

use clap::{Args, Parser, Subcommand};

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
    /// Store free-space margins in a DCE model (split conformal, per distance band).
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

/// `--rerun-save FILE.rrd` / `--rerun-connect [URL]`: stream what a command computes to the
/// rerun viewer as it goes, with the entities and timelines of `dce view` (`dce::view`).
#[derive(Debug, Clone, Default, Args)]
pub struct RerunArgs {
    /// Also stream to this .rrd file as the command goes (written atomically when it ends;
    /// needs dce built with the `rerun` feature, the default).
    #[arg(
        long = "rerun-save",
        value_name = "FILE.rrd",
        conflicts_with = "rerun_connect"
    )]
    pub rerun_save: Option<std::path::PathBuf>,
    /// Also stream to a running rerun viewer over gRPC
    /// [default URL: rerun+http://127.0.0.1:9876/proxy].
    #[arg(
        long = "rerun-connect",
        value_name = "URL",
        num_args = 0..=1,
        default_missing_value = ""
    )]
    pub rerun_connect: Option<String>,
}

impl RerunArgs {
    /// Whether a sink was asked for.
    pub fn wanted(&self) -> bool {
        self.rerun_save.is_some() || self.rerun_connect.is_some()
    }

    /// An error when a sink was asked for but this build has no rerun support.
    pub fn check_available(&self) -> Result<(), String> {
        if self.wanted() && !cfg!(feature = "rerun") {
            return Err(
                "--rerun-save/--rerun-connect: this dce was built without rerun support \
                 (cargo feature `rerun`, on by default); rebuild without --no-default-features"
                    .to_string(),
            );
        }
        Ok(())
    }
}

/// The model to train.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum KindArg {
    /// Depth in, collision image out (the paper's DCE).
    Dce,
    /// Depth in, depth out (the vanilla VAE baseline).
    Vae,
}

impl From<KindArg> for crate::model::ModelKind {
    fn from(k: KindArg) -> Self {
        match k {
            KindArg::Dce => crate::model::ModelKind::Dce,
            KindArg::Vae => crate::model::ModelKind::Vae,
        }
    }
}

/// `--input-holes`, as clap sees [`crate::model::InputHoles`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum InputHolesArg {
    Fill,
    Mark,
}

impl From<InputHolesArg> for crate::model::InputHoles {
    fn from(a: InputHolesArg) -> Self {
        match a {
            InputHolesArg::Fill => crate::model::InputHoles::Fill,
            InputHolesArg::Mark => crate::model::InputHoles::Mark,
        }
    }
}

/// `--method`, as clap sees [`crate::collision::CollisionMethod`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MethodArg {
    Exact,
    Paper,
}

impl From<MethodArg> for crate::collision::CollisionMethod {
    fn from(m: MethodArg) -> Self {
        match m {
            MethodArg::Exact => crate::collision::CollisionMethod::Exact,
            MethodArg::Paper => crate::collision::CollisionMethod::Paper,
        }
    }
}
