//! `dce train DATA... --model dce|vae --latent N --preset small|paper --out MODEL.safetensors`:
//! trains a collision encoder (or a vanilla VAE) on logs made by `dce collide`.
//!
//! A checkpoint (`MODEL.checkpoint.safetensors` unless `--checkpoint`) and the model are written
//! atomically at every epoch end; `--resume CHECKPOINT` continues a run exactly. Ctrl-C writes a
//! checkpoint and exits with code 130; a NaN loss stops with an error and keeps the last
//! checkpoint. See [`crate::model::train`].

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;

use super::{Context, Outcome};
use crate::log::interrupt;
use crate::log::ReadArgs;
use crate::model::augment::AugmentOptions;
use crate::model::data::{DataOptions, TrainingSet};
use crate::model::train::{
    default_checkpoint_path, parse_duration_s, Event, LrSchedule, OutputPaths, Recipe, RunLimits,
    StopReason, TrainConfig, Trainer,
};
use crate::model::{InputHoles, ModelKind, Preset};

/// `--recipe`: which defaults the training settings take.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RecipeArg {
    Dce,
    Authors,
}

/// `--lr-schedule`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ScheduleArg {
    Constant,
    Cosine,
}

/// The recipe the command line asks for: `--recipe`'s defaults, each flag given overriding.
fn recipe_of(args: &Args) -> Recipe {
    let mut r = match args.recipe.unwrap_or(RecipeArg::Dce) {
        RecipeArg::Dce => Recipe::dce(),
        RecipeArg::Authors => Recipe::authors(),
    };
    if let Some(s) = args.lr_schedule {
        r.schedule = match s {
            ScheduleArg::Constant => LrSchedule::Constant,
            ScheduleArg::Cosine => LrSchedule::Cosine,
        };
    }
    if let Some(w) = args.warmup_steps {
        r.warmup_steps = w;
    }
    if let Some(m) = args.min_lr_ratio {
        r.min_lr_ratio = m;
    }
    if r.schedule == LrSchedule::Cosine && args.min_lr_ratio.is_none() && r.min_lr_ratio == 1.0 {
        r.min_lr_ratio = Recipe::dce().min_lr_ratio;
    }
    if let Some(c) = args.clip_grad_norm {
        r.clip_grad_norm = (c != 0.0).then_some(c);
    }
    if let Some(k) = args.kl_warmup_steps {
        r.kl_warmup_steps = k;
    }
    if let Some(b) = args.logvar_bound {
        r.logvar_bound = (b != 0.0).then_some(b);
    }
    if let Some(w) = args.over_claim_weight {
        r.over_claim_weight = w;
    }
    if args.no_init_bias {
        r.init_output_bias = false;
    }
    r
}

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Training logs from `dce collide` (MCAP files, bags, or folders of them); none with
    /// --synth trains on synthetic data only.
    #[arg(required_unless_present_any = ["synth", "resume"], value_name = "DATA")]
    pub data: Vec<PathBuf>,
    #[command(flatten)]
    pub synth: SynthArgs,
    /// What to train [default: dce].
    #[arg(long = "model", value_enum)]
    pub kind: Option<super::args::KindArg>,
    /// Latent size (the paper: 32, 64, 128, 256) [default: 64].
    #[arg(long, value_name = "N")]
    pub latent: Option<usize>,
    /// Input size: paper (480x270), small (240x135) or WIDTHxHEIGHT [default: small].
    #[arg(long, value_name = "PRESET")]
    pub preset: Option<String>,
    /// The model file to write (safetensors), at every epoch end and at the end.
    #[arg(long, value_name = "MODEL.safetensors")]
    pub out: PathBuf,
    /// Epochs to train in all (a resumed run counts the ones already done).
    #[arg(long, default_value_t = 50)]
    pub epochs: u64,
    /// Images per optimizer step [default: 16].
    #[arg(long)]
    pub batch: Option<usize>,
    /// Defaults of the schedule, clipping and loss: dce (warm-up, cosine, clipping; converges in
    /// CPU-hours) or authors (the paper's: constant Adam 1e-4, nothing else) [default: dce].
    #[arg(long, value_enum, value_name = "RECIPE")]
    pub recipe: Option<RecipeArg>,
    /// Peak Adam learning rate [default: 1e-3 with --recipe dce, 1e-4 with authors].
    #[arg(long)]
    pub lr: Option<f64>,
    /// constant or cosine (warm-up, then half a cosine over the run's steps, epochs or time
    /// budget) [default: the recipe's].
    #[arg(long, value_enum, value_name = "SCHEDULE")]
    pub lr_schedule: Option<ScheduleArg>,
    /// Steps of linear learning-rate warm-up [default: 100 with --recipe dce, 0 with authors].
    #[arg(long, value_name = "N")]
    pub warmup_steps: Option<u64>,
    /// Where a cosine ends, as a share of the peak rate [default: 0.02].
    #[arg(long, value_name = "F")]
    pub min_lr_ratio: Option<f64>,
    /// Rescale gradients to at most this global L2 norm; 0 turns clipping off [default: 1 with
    /// --recipe dce, off with authors].
    #[arg(long, value_name = "NORM")]
    pub clip_grad_norm: Option<f64>,
    /// Grow the KL weight linearly from 0 to --beta over this many steps [default: 0].
    #[arg(long, value_name = "N")]
    pub kl_warmup_steps: Option<u64>,
    /// Bound the latent log-variance softly to (-B, B); 0 turns it off [default: 8 with --recipe
    /// dce, off with authors].
    #[arg(long, value_name = "B")]
    pub logvar_bound: Option<f64>,
    /// Squared error times W where the reconstruction claims more free space than the truth
    /// (an asymmetric loss; 1 = the paper's) [default: 1].
    #[arg(long, value_name = "W")]
    pub over_claim_weight: Option<f64>,
    /// Start the decoder's last bias at 0 instead of the logit of the mean training target.
    #[arg(long)]
    pub no_init_bias: bool,
    /// Stop after this much training time in all (e.g. 45m, 2h, 1h30m, 90s); the learning-rate
    /// schedule is fitted to it; the model and a checkpoint are written at the end.
    #[arg(long, value_name = "DURATION", value_parser = parse_duration_s)]
    pub time_budget: Option<f64>,
    /// Evaluate on the test split every N steps (besides every epoch end) and write the
    /// learning curve to --metrics.
    #[arg(long, value_name = "N")]
    pub eval_every: Option<u64>,
    /// The model file holds the weights of the best evaluation (lowest test loss), not the last;
    /// the checkpoint always holds the last.
    #[arg(long)]
    pub keep_best: bool,
    /// Weight of the KL term (times latent / pixels) [default: 3].
    #[arg(long)]
    pub beta: Option<f64>,
    /// Seed of every random choice (weights, order, augmentation, noise) [default: 0].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Stop after this many optimizer steps in all (a checkpoint is written).
    #[arg(long, value_name = "N")]
    pub max_steps: Option<u64>,
    /// Continue the run saved in this checkpoint (same data; its settings are kept).
    #[arg(long, value_name = "CHECKPOINT")]
    pub resume: Option<PathBuf>,
    /// Fine-tune: start from this model's weights (a model or checkpoint file; its kind, preset,
    /// robot radius and ranges are kept) with a fresh optimizer, schedule and recipe. A larger
    /// --latent grows the model: the new dimensions start unused and training puts them to work.
    #[arg(long, value_name = "MODEL.safetensors", conflicts_with = "resume")]
    pub init: Option<PathBuf>,
    /// Fit a lower-quantile head at this quantile (e.g. 0.05) on the --init DCE, whose weights
    /// stay as they are (unless --lower-joint): a per-pixel lower bound that `dce calibrate`
    /// turns into margins that follow where the model is unsure.
    #[arg(long, value_name = "TAU", requires = "init")]
    pub lower_quantile: Option<f64>,
    /// With --lower-quantile: train the whole network, the mean's loss plus the head's pinball
    /// loss, so that the layers both read learn where the mean is unsure (the mean changes too).
    #[arg(long, requires = "lower_quantile")]
    pub lower_joint: bool,
    /// Logs from `dce collide` to evaluate on at every evaluation besides the test split (none
    /// of them training data): their loss goes to --metrics (`validation`), and --keep-best
    /// keeps the model that did best on them. E.g. your robot's own logs while training on
    /// --synth, or a scene family the run does not train on.
    #[arg(long, value_name = "LOG", num_args = 1..)]
    pub validation: Vec<PathBuf>,
    /// Where to write checkpoints [default: MODEL.checkpoint.safetensors, or the --resume file].
    #[arg(long, value_name = "PATH")]
    pub checkpoint: Option<PathBuf>,
    /// Append one JSON object per step (step, epoch, loss, reconstruction, kl, images_per_s) and
    /// per epoch (test loss) to this file.
    #[arg(long, value_name = "FILE.jsonl")]
    pub metrics: Option<PathBuf>,
    /// Pairs held in the shuffle buffer (memory: about 8 bytes per pixel each) [default: 512].
    #[arg(long, value_name = "N")]
    pub shuffle_buffer: Option<usize>,
    /// Augment: horizontal flips (centred cameras), invalid-pixel dropouts, depth noise.
    #[arg(long)]
    pub augment: bool,
    /// What the network reads at invalid depth pixels: `fill` (the mean of the valid pixels
    /// around each hole) or `mark` (-1, the paper's rule) [default: fill; a resumed run keeps
    /// its checkpoint's].
    #[arg(long, value_enum, value_name = "RULE")]
    pub input_holes: Option<super::args::InputHolesArg>,
    /// Where max range sits on the output sigmoid, above 0.5 and at most 1: targets are value /
    /// max range x S, outputs are read back divided by S and clipped at max range. At 1 (the
    /// paper's) free space out to max range is the sigmoid's asymptote; 0.95 puts it at a logit
    /// of 2.9 (docs/training.md) [default: the --init model's, else 1; a resumed run keeps its
    /// checkpoint's].
    #[arg(long, value_name = "S")]
    pub target_scale: Option<f32>,
    /// Share of frames in the test split (by a hash of log and log time) [default: 0.15].
    #[arg(long, value_name = "F")]
    pub test_fraction: Option<f64>,
    /// Robot radius in metres the collision images were made with, recorded in the model
    /// [default: 0.2 for a DCE].
    #[arg(long, value_name = "M")]
    pub robot_radius: Option<f32>,
    /// Train on the CPU even when dce was built with CUDA and a GPU is there.
    #[arg(long)]
    pub cpu: bool,
    #[command(flatten)]
    pub read: ReadArgs,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Stream the loss curves (every step) and the test loss (every epoch); see --rerun-every.
    #[command(flatten)]
    pub rerun: super::args::RerunArgs,
    /// With --rerun-save/--rerun-connect: a sample reconstruction (the data's first frame) every
    /// this many steps, and after the first.
    #[arg(long, default_value_t = 100, value_name = "N")]
    pub rerun_every: u64,
}

/// Fresh procedural training data (see `dce::model::synth_data`).
#[derive(Debug, clap::Args)]
pub struct SynthArgs {
    /// Mix fresh synthetic frames into training, their exact collision images made on the fly
    /// on worker threads: every pair is new, seeded by --seed and resumable. Without DATA the
    /// run is synthetic only.
    #[arg(long)]
    pub synth: bool,
    /// Scene families to draw from [default: training = all but the held-out warehouse and
    /// scaffold].
    #[arg(long, value_name = "FAMILIES", requires = "synth", value_parser = crate::synth::FamilySet::parse)]
    pub synth_family: Option<crate::synth::FamilySet>,
    /// Sensor models to draw from [default: training = ideal, stereo; not the held-out tof].
    #[arg(long, value_name = "SENSORS", requires = "synth", value_parser = crate::synth::SensorSet::parse)]
    pub synth_sensor: Option<crate::synth::SensorSet>,
    /// Horizontal field of view range of the synthetic cameras [default: 60-110].
    #[arg(long, value_name = "LOW-HIGH", requires = "synth", value_parser = crate::commands::synth::parse_degree_range)]
    pub synth_hfov: Option<(f64, f64)>,
    /// With DATA: the share of training pairs that are synthetic [default: 0.5].
    #[arg(long, value_name = "F", requires = "synth")]
    pub synth_share: Option<f64>,
    /// Synthetic pairs per epoch without DATA [default: 16384].
    #[arg(long, value_name = "N", requires = "synth")]
    pub synth_epoch: Option<u64>,
    /// Held-out synthetic test pairs, made once [default: 256].
    #[arg(long, value_name = "N", requires = "synth")]
    pub synth_test_frames: Option<u64>,
    /// Render (and compute collision images) at this many times the network's size, then
    /// resize: targets as `dce collide` makes them from a camera of higher resolution
    /// (4x the work at 2) [default: 1].
    #[arg(long, value_name = "S", requires = "synth")]
    pub synth_render_scale: Option<u32>,
    /// Training items per rendered pair, 1, 2 or 4: each pair, then its left-right mirror, in
    /// turn (rendering is most of a synthetic run's work) [default: 1].
    #[arg(long, value_name = "N", requires = "synth")]
    pub synth_echo: Option<u32>,
    /// Scale each synthetic scene's world (geometry and camera path, not the robot) by a factor
    /// drawn log-uniformly from LOW-HIGH, e.g. 0.6-1.8 [default: as generated].
    #[arg(long, value_name = "LOW-HIGH", requires = "synth", value_parser = crate::commands::synth::parse_scale_range)]
    pub synth_scale: Option<(f64, f64)>,
}

impl SynthArgs {
    fn given(&self) -> bool {
        self.synth
    }

    /// The spec these flags ask for, `seed` from --seed.
    fn spec(&self, seed: u64, with_logs: bool) -> crate::model::synth_data::SynthSpec {
        let d = crate::model::synth_data::SynthSpec::training(seed);
        crate::model::synth_data::SynthSpec {
            families: self.synth_family.map_or(d.families, |f| f.to_string()),
            sensors: self.synth_sensor.map_or(d.sensors, |s| s.to_string()),
            hfov_range_deg: self.synth_hfov.unwrap_or(d.hfov_range_deg),
            frames_per_epoch: self.synth_epoch.unwrap_or(d.frames_per_epoch),
            test_frames: self.synth_test_frames.unwrap_or(d.test_frames),
            render_scale: self.synth_render_scale.unwrap_or(d.render_scale),
            echo: self.synth_echo.unwrap_or(d.echo),
            scale_range: self.synth_scale,
            share: match (self.synth_share, with_logs) {
                (Some(s), _) => s,
                (None, true) => 0.5,
                (None, false) => 1.0,
            },
            ..d
        }
    }
}

/// What a training run did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrainSummary {
    pub model: PathBuf,
    pub checkpoint: PathBuf,
    pub kind: ModelKind,
    pub preset: String,
    pub latent: usize,
    pub parameters: usize,
    pub epochs_done: u64,
    pub steps: u64,
    pub stopped: StopReason,
    pub last_loss: Option<f64>,
    pub last_test_loss: Option<f64>,
    /// The lowest test loss of any evaluation, and its step (the model file with --keep-best).
    pub best_test_loss: Option<f64>,
    pub best_step: Option<u64>,
    pub images_seen: u64,
    pub train_seconds: f64,
    pub train_pairs_per_epoch: Option<u64>,
    pub images_per_s: f64,
    pub seconds: f64,
    pub training_data: String,
    pub device: String,
    pub skipped_frames: u64,
    pub unpaired_frames: u64,
}

/// `--preset` as its canonical name (as given when it does not parse), for comparing.
fn preset_given(args: &Args) -> Option<String> {
    args.preset.as_deref().map(|p| {
        Preset::parse(p)
            .map(|p| p.name())
            .unwrap_or_else(|_| p.to_string())
    })
}

/// Settings given on the command line that a resumed run would change: an error.
fn check_same<T: PartialEq + std::fmt::Debug>(
    what: &str,
    given: Option<T>,
    saved: T,
) -> anyhow::Result<()> {
    match given {
        Some(g) if g != saved => anyhow::bail!("{what} {g:?} differs from the checkpoint's {saved:?}: a resumed run keeps its settings"),
        _ => Ok(()),
    }
}

pub fn run(args: &Args, ctx: &Context) -> anyhow::Result<Outcome> {
    let (summary, outcome) = train(args, ctx)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    }
    Ok(outcome)
}

/// The training run `args` describe, to its summary (what `dce adapt` fine-tunes with).
pub fn train(args: &Args, ctx: &Context) -> anyhow::Result<(TrainSummary, Outcome)> {
    let started = Instant::now();
    let device = crate::model::pick_device(args.cpu);
    let mut trainer = match &args.resume {
        Some(path) => {
            let t = Trainer::resume(path, &device)
                .with_context(|| format!("resuming from {}", path.display()))?;
            let c = t.config().clone();
            check_same("--model", args.kind.map(ModelKind::from), c.kind)?;
            check_same("--latent", args.latent, c.latent)?;
            check_same("--preset", preset_given(args), c.preset.clone())?;
            check_same("--batch", args.batch, c.batch)?;
            check_same("--lr", args.lr, c.lr)?;
            let recipe_given = args.recipe.is_some()
                || args.lr_schedule.is_some()
                || args.warmup_steps.is_some()
                || args.min_lr_ratio.is_some()
                || args.clip_grad_norm.is_some()
                || args.kl_warmup_steps.is_some()
                || args.logvar_bound.is_some()
                || args.over_claim_weight.is_some()
                || args.no_init_bias;
            if recipe_given {
                let mut asked = recipe_of(args);
                // The bias is set once, at the start: a resumed run has no choice left there.
                asked.init_output_bias = c.recipe.init_output_bias;
                if asked != c.recipe {
                    anyhow::bail!(
                        "the recipe given ({asked:?}) differs from the checkpoint's ({:?}): a resumed run keeps its settings",
                        c.recipe
                    );
                }
            }
            check_same("--beta", args.beta, c.beta)?;
            check_same("--seed", args.seed, c.seed)?;
            check_same("--shuffle-buffer", args.shuffle_buffer, c.shuffle_buffer)?;
            check_same("--test-fraction", args.test_fraction, c.test_fraction)?;
            check_same(
                "--robot-radius",
                args.robot_radius.map(Some),
                c.robot_radius_m,
            )?;
            if args.augment && c.augment.is_none() {
                anyhow::bail!("--augment: the checkpoint's run trains without augmentation, and a resumed run keeps its settings");
            }
            if ctx.limits != crate::RangeLimits::default() && c.limits != ctx.limits {
                anyhow::bail!(
                    "--min-range/--max-range {}/{} differ from the checkpoint's {}/{}",
                    ctx.limits.min_m,
                    ctx.limits.max_m,
                    c.limits.min_m,
                    c.limits.max_m
                );
            }
            Some(t)
        }
        None => None,
    };
    let init = match &args.init {
        Some(path) => Some(crate::model::io::read(path).with_context(|| {
            format!("reading the model to fine-tune (--init {})", path.display())
        })?),
        None => None,
    };
    if let Some(m) = &init {
        let meta = &m.meta;
        let from = |what: &str| format!("{what} of --init {}", m.path.display());
        check_same("--model", args.kind.map(ModelKind::from), meta.kind)
            .with_context(|| from("the kind"))?;
        // A larger latent grows the model (its old dimensions keep their weights); a smaller
        // one would have to drop what they carry.
        if let Some(l) = args.latent.filter(|&l| l < meta.latent) {
            anyhow::bail!(
                "--latent {l} is smaller than the latent {} of --init {}: a run can grow a \
                 model's latent, not shrink it",
                meta.latent,
                m.path.display()
            );
        }
        check_same("--preset", preset_given(args), meta.preset.name())
            .with_context(|| from("the preset"))?;
        check_same(
            "--robot-radius",
            args.robot_radius.map(Some),
            meta.robot_radius_m,
        )
        .with_context(|| from("the robot radius"))?;
        if ctx.limits != crate::RangeLimits::default() && meta.limits != ctx.limits {
            anyhow::bail!(
                "--min-range/--max-range {}/{} differ from those of --init {} ({}/{})",
                ctx.limits.min_m,
                ctx.limits.max_m,
                m.path.display(),
                meta.limits.min_m,
                meta.limits.max_m
            );
        }
    }
    // Settings the run cannot choose: a resumed run's, or those of the model it fine-tunes.
    let settled = trainer.is_some() || init.is_some();
    let mut config = match &trainer {
        Some(t) => t.config().clone(),
        None => {
            let kind = args
                .kind
                .map(ModelKind::from)
                .or(init.as_ref().map(|m| m.meta.kind))
                .unwrap_or(ModelKind::Dce);
            let preset = match (&args.preset, &init) {
                (None, Some(m)) => m.meta.preset,
                (p, _) => {
                    Preset::parse(p.as_deref().unwrap_or("small")).map_err(anyhow::Error::msg)?
                }
            };
            let init_meta = init.as_ref().map(|m| &m.meta);
            TrainConfig {
                kind,
                preset: preset.name(),
                latent: args.latent.or(init_meta.map(|m| m.latent)).unwrap_or(64),
                batch: args.batch.unwrap_or(16),
                lr: args
                    .lr
                    .unwrap_or(match args.recipe.unwrap_or(RecipeArg::Dce) {
                        RecipeArg::Dce => 1e-3,
                        RecipeArg::Authors => 1e-4,
                    }),
                beta: args.beta.unwrap_or(3.0),
                seed: args.seed.unwrap_or(0),
                shuffle_buffer: args.shuffle_buffer.unwrap_or(512),
                augment: args.augment.then(AugmentOptions::standard),
                robot_radius_m: match (kind, init_meta) {
                    (_, Some(m)) => m.robot_radius_m,
                    (ModelKind::Dce, None) => Some(args.robot_radius.unwrap_or(0.2)),
                    (ModelKind::Vae, None) => args.robot_radius,
                },
                collision_method: init_meta.and_then(|m| m.collision_method.clone()),
                limits: init_meta.map(|m| m.limits).unwrap_or(ctx.limits),
                test_fraction: args.test_fraction.unwrap_or(0.15),
                recipe: Recipe {
                    // The starting weights already hold the mean scene.
                    init_output_bias: init.is_none() && recipe_of(args).init_output_bias,
                    ..recipe_of(args)
                },
                synth: args.synth.given().then(|| {
                    args.synth
                        .spec(args.seed.unwrap_or(0), !args.data.is_empty())
                }),
                // A head fit reads the frames as the model under it was trained to.
                input_holes: match (args.lower_quantile, init_meta) {
                    (Some(_), Some(m)) => m.input_holes,
                    _ => args.input_holes.map_or(InputHoles::Fill, InputHoles::from),
                },
                lower_quantile: args.lower_quantile,
                lower_joint: args.lower_joint,
                validation_logs: Vec::new(),
                // A head fit shares the decoder's scale; otherwise the flag, or what the
                // starting weights were trained to.
                target_scale: match (args.lower_quantile, init_meta) {
                    (Some(_), Some(m)) => m.target_scale,
                    _ => args
                        .target_scale
                        .or(init_meta.map(|m| m.target_scale))
                        .unwrap_or(1.0),
                },
            }
        }
    };
    if let Some(s) = args.target_scale {
        crate::model::network::check_target_scale(s)
            .map_err(|e| anyhow::anyhow!("--target-scale: {e}"))?;
        if args.lower_quantile.is_some() && config.target_scale != s {
            anyhow::bail!(
                "--target-scale {s} with --lower-quantile: the head reads the --init model's decoder, whose scale is {}",
                config.target_scale
            );
        }
    }
    if let (Some(t), Some(asked)) = (&trainer, args.target_scale) {
        if t.config().target_scale != asked {
            anyhow::bail!(
                "--target-scale {asked} differs from the checkpoint's {}: a resumed run keeps its settings",
                t.config().target_scale
            );
        }
    }
    if let (Some(t), true) = (&trainer, args.synth.given()) {
        let asked = args.synth.spec(t.config().seed, !args.data.is_empty());
        if t.config().synth.as_ref() != Some(&asked) {
            anyhow::bail!(
                "--synth flags ({asked:?}) differ from the checkpoint's synthetic data ({:?}): a resumed run keeps its \
                 settings; leave the --synth flags out to continue as it was",
                t.config().synth
            );
        }
    }
    if let (Some(t), Some(asked)) = (&trainer, args.input_holes) {
        if t.config().input_holes != InputHoles::from(asked) {
            anyhow::bail!(
                "--input-holes {} differs from the checkpoint's {}: a resumed run keeps its settings",
                InputHoles::from(asked),
                t.config().input_holes
            );
        }
    }
    let preset = Preset::parse(&config.preset).map_err(anyhow::Error::msg)?;
    let data_options = DataOptions {
        read: crate::log::ReadOptions {
            limits: config.limits,
            ..ctx.read_options(&args.read)?
        },
        kind: config.kind,
        test_fraction: config.test_fraction,
        resize_to: Some(preset.size()),
    };
    let data = if args.data.is_empty() {
        if config.synth.is_none() {
            anyhow::bail!("no training logs given, and the checkpoint's run had no --synth data");
        }
        TrainingSet::without_logs(data_options.clone())
    } else {
        TrainingSet::open(&args.data, data_options.clone())
    }
    .context("opening the training data")?;
    data.check_test_fraction(args.test_fraction)?;
    if config.kind == ModelKind::Dce {
        for (path, max_m) in data.collision_max_ranges() {
            if (max_m - config.limits.max_m).abs() > 1e-6 {
                anyhow::bail!(
                    "{}: its collision images were capped at {max_m} m (dce collide --max-range), training uses {} m; \
                     pass --max-range {max_m}",
                    path.display(),
                    config.limits.max_m
                );
            }
        }
        let data_method = data.collision_method()?;
        if settled {
            if let (Some(saved), Some(now)) = (&config.collision_method, &data_method) {
                if saved != now {
                    anyhow::bail!(
                        "the logs' collision images were made with --method {now}, the {} model was trained on --method {saved}",
                        if init.is_some() { "--init" } else { "checkpoint's" }
                    );
                }
            }
        }
        if data_method.is_some() {
            config.collision_method = data_method;
        }
        if let Some(m) = data
            .collision_mismatches(None, None, config.limits)
            .into_iter()
            .next()
        {
            anyhow::bail!("{m}: pass the same --min-range/--max-range as the data was made with");
        }
        match data.robot_radius_m()? {
            Some(r) if settled && config.robot_radius_m != Some(r) => anyhow::bail!(
                "the logs' collision images are for a robot radius of {r} m, the {} model was trained for {:?} m",
                if init.is_some() { "--init" } else { "checkpoint's" },
                config.robot_radius_m
            ),
            Some(r) if args.robot_radius.is_some_and(|given| (given - r).abs() > 1e-6) => anyhow::bail!(
                "--robot-radius {:?}: the logs' collision images were made for {r} m (their dce.collision record)",
                args.robot_radius.unwrap_or_default()
            ),
            Some(r) => config.robot_radius_m = Some(r),
            None if args.robot_radius.is_none() && !settled && !data.sources().is_empty() => {
                ctx.say("note: the logs do not say their robot radius (no dce.collision record); recording 0.2 m (--robot-radius)")
            }
            None => {}
        }
    }
    let data = match &config.synth {
        Some(spec) => {
            if data.collision_method()?.as_deref() == Some("paper") {
                anyhow::bail!(
                    "the logs' collision images were made with --method paper; synthetic pairs are exact: \
                     mix them only with logs made with the exact method"
                );
            }
            if config.kind == ModelKind::Dce {
                config.collision_method = Some("exact".into());
                config.robot_radius_m = config.robot_radius_m.or(Some(0.2));
            }
            data.with_synth(spec.clone(), config.robot_radius_m)
                .context("setting up the synthetic training data")?
        }
        None => data,
    };
    let mut trainer = match trainer.take() {
        Some(t) => t,
        None => {
            let mut t = match &init {
                Some(m) => Trainer::from_model(config.clone(), data.fingerprint(), m, &device)?,
                None => Trainer::new(config.clone(), data.fingerprint(), &device)?,
            };
            t.add_training_logs(
                data.sources()
                    .iter()
                    .map(|s| crate::model::data::content_id_hex(&s.id))
                    .collect(),
            );
            if config.recipe.init_output_bias {
                if let Some(mean) = t
                    .init_output_bias(&data, 256)
                    .context("setting the output bias from the training data")?
                {
                    ctx.say(format!(
                        "output bias at the logit of the mean target {:.3} (first 256 training pairs)",
                        mean
                    ));
                }
            }
            t
        }
    };
    if !args.validation.is_empty() || trainer.validates() {
        if args.validation.is_empty() {
            anyhow::bail!(
                "the checkpoint's run validates on {} log(s): give them again with --validation",
                trainer.config().validation_logs.len()
            );
        }
        let validation = TrainingSet::open(
            &args.validation,
            DataOptions {
                test_fraction: 0.0,
                ..data_options
            },
        )
        .context("opening the --validation logs")?;
        if config.kind == ModelKind::Dce {
            if let Some(m) = validation
                .collision_mismatches(
                    config.robot_radius_m,
                    config.collision_method.as_deref(),
                    config.limits,
                )
                .into_iter()
                .next()
            {
                anyhow::bail!(
                    "--validation {m}: validate on collision images made like the training data"
                );
            }
        }
        trainer.set_validation(validation)?;
    }
    let limits = RunLimits {
        max_steps: args.max_steps,
        time_budget_s: args.time_budget,
        eval_every: args.eval_every,
        keep_best: args.keep_best,
        train_pairs_hint: data.stored_train_pairs(),
    };
    args.rerun.check_available().map_err(anyhow::Error::msg)?;
    #[cfg(feature = "rerun")]
    let mut stream = match args.rerun.sink_avoiding(&args.data, "training data")? {
        Some(sink) => Some(
            crate::view::train::TrainStream::new(
                &sink,
                args.rerun_every,
                &config,
                &data,
                trainer.meta(),
                &device,
            )
            .context("opening the rerun stream (--rerun-save/--rerun-connect)")?,
        ),
        None => None,
    };
    let paths = OutputPaths {
        model: args.out.clone(),
        checkpoint: args
            .checkpoint
            .clone()
            .or_else(|| args.resume.clone())
            .unwrap_or_else(|| default_checkpoint_path(&args.out)),
        metrics: args.metrics.clone(),
    };
    if paths.checkpoint == paths.model {
        anyhow::bail!(
            "--checkpoint and --out are the same file {}",
            paths.model.display()
        );
    }
    let arch = trainer.architecture().clone();
    let (w, h) = preset.size();
    ctx.say(format!(
        "training a {} ({} parameters, latent {}, input {w}x{h}) on {}, {} on {}{}",
        config.kind,
        arch.parameter_count(),
        config.latent,
        match data.synth_spec() {
            None => format!("{} log(s)", data.sources().len()),
            Some(s) if data.sources().is_empty() => format!(
                "fresh synthetic frames ({}; sensors {}; {}-{} deg{})",
                s.families,
                s.sensors,
                s.hfov_range_deg.0,
                s.hfov_range_deg.1,
                s.scale_range
                    .map(|(lo, hi)| format!("; worlds scaled {lo}-{hi}x"))
                    .unwrap_or_default()
            ),
            Some(s) => format!(
                "{} log(s) and {:.0} % fresh synthetic frames ({}; sensors {})",
                data.sources().len(),
                s.share * 100.0,
                s.families,
                s.sensors
            ),
        },
        if trainer.state().step > 0 {
            format!(
                "resuming at step {} (epoch {})",
                trainer.state().step,
                trainer.state().epoch + 1
            )
        } else if let Some(m) = &init {
            format!("fine-tuning {} (model {})", m.path.display(), m.id)
        } else {
            "from scratch".into()
        },
        crate::model::device_name(&device),
        if config.augment.is_some() {
            ", augmented"
        } else {
            ""
        }
    ));

    let steps_per_epoch = trainer
        .state()
        .train_pairs_per_epoch
        .map(|n| n.div_ceil(config.batch as u64));
    let total_steps = steps_per_epoch
        .map(|s| s * args.epochs)
        .map(|t| args.max_steps.map_or(t, |m| m.min(t)));
    let pb = ctx.progress(total_steps, "train");
    pb.set_position(trainer.state().step);
    let mut last_loss = None;
    let (mut images, mut busy_s) = (0u64, 0.0f64);
    // Signals stop the loop (which writes a checkpoint) instead of the process.
    let _guard = interrupt::OutputGuard::new();
    let result = trainer.run(
        &data,
        args.epochs,
        &limits,
        &paths,
        &interrupt::requested,
        &mut |event| {
            #[cfg(feature = "rerun")]
            if let Some(s) = stream.as_mut() {
                s.on_event(&event);
            }
            match event {
                Event::Step(m) => {
                    last_loss = Some(m.loss);
                    images += m.batch_images as u64;
                    if m.images_per_s > 0.0 {
                        busy_s += m.batch_images as f64 / m.images_per_s;
                    }
                    pb.set_position(m.step);
                    pb.set_message(format!(
                        "epoch {} loss {:.2} lr {:.1e} {:.1} img/s",
                        m.epoch, m.loss, m.lr, m.images_per_s
                    ));
                }
                Event::Eval(e) => {
                    {
                        let best = format!(
                            "{}{}",
                            e.validation
                                .as_ref()
                                .map(|v| format!(
                                    "; validation loss {:.3} (reconstruction {:.3}, {} pairs)",
                                    v.loss,
                                    v.reconstruction,
                                    e.validation_pairs.unwrap_or(0)
                                ))
                                .unwrap_or_default(),
                            if e.best { ", best so far" } else { "" }
                        );
                        pb.suspend(|| {
                            ctx.say(match config.lower_quantile {
                                Some(tau) if config.lower_joint => format!(
                                    "step {} ({} images): test loss {:.3} (reconstruction {:.3}, KL {:.1}, pinball {:.3} of the lower-quantile head at tau {tau}){best}",
                                    e.eval_step,
                                    e.images_seen,
                                    e.test.loss,
                                    e.test.reconstruction,
                                    e.test.kl,
                                    e.test.pinball.unwrap_or(f64::NAN),
                                ),
                                Some(tau) => format!(
                                    "step {} ({} images): test pinball loss {:.3} of the lower-quantile head (tau {tau}){best}",
                                    e.eval_step, e.images_seen, e.test.loss
                                ),
                                None => format!(
                                    "step {} ({} images): test loss {:.3} (reconstruction {:.3}, KL {:.1}), {} of {} latent dims active{best}",
                                    e.eval_step,
                                    e.images_seen,
                                    e.test.loss,
                                    e.test.reconstruction,
                                    e.test.kl,
                                    e.active_dims,
                                    e.test.kl_per_dim.len(),
                                ),
                            })
                        });
                    }
                }
                Event::Epoch(e) => {
                    if pb.length().is_none() {
                        let per_epoch = e.train_pairs.div_ceil(config.batch as u64);
                        let t = per_epoch * args.epochs;
                        pb.set_length(args.max_steps.map_or(t, |m| m.min(t)));
                    }
                    let test = match e.test_loss {
                        Some(t) => format!("test loss {t:.3} ({} pairs)", e.test_pairs),
                        None => "no test pairs".into(),
                    };
                    pb.suspend(|| {
                        ctx.say(format!(
                            "epoch {}/{}: train loss {:.3} ({} pairs), {test}",
                            e.epoch, args.epochs, e.train_loss, e.train_pairs
                        ))
                    });
                }
                Event::Checkpoint { .. } | Event::Weights { .. } => {}
            }
        },
    );
    pb.finish_and_clear();
    #[cfg(feature = "rerun")]
    if let Some(s) = stream.take() {
        if let Some(e) = s.failed() {
            ctx.say(format!("rerun: streaming stopped early: {e}"));
        }
        match s.finish() {
            Ok(Some(p)) => ctx.say(format!("rerun recording saved to {}", p.display())),
            Ok(None) => {}
            Err(e) => ctx.say(format!("rerun: {e}")),
        }
    }
    let stopped = match result {
        Ok(s) => s,
        Err(crate::Error::Interrupted) => {
            ctx.say(format!(
                "interrupted at step {}: checkpoint written to {}; continue with --resume {}",
                trainer.state().step,
                paths.checkpoint.display(),
                paths.checkpoint.display()
            ));
            return Err(crate::Error::Interrupted.into());
        }
        Err(e) => return Err(anyhow::Error::new(e).context("training")),
    };
    let stats = data.stats();
    let seconds = started.elapsed().as_secs_f64();
    let summary = TrainSummary {
        model: paths.model.clone(),
        checkpoint: paths.checkpoint.clone(),
        kind: config.kind,
        preset: config.preset.clone(),
        latent: config.latent,
        parameters: arch.parameter_count(),
        epochs_done: trainer.state().epoch,
        steps: trainer.state().step,
        stopped,
        last_loss,
        last_test_loss: trainer.state().last_test_loss,
        best_test_loss: trainer.state().best_test_loss,
        best_step: trainer.state().best_step,
        images_seen: trainer.state().images_seen,
        train_seconds: trainer.state().train_seconds,
        train_pairs_per_epoch: trainer.state().train_pairs_per_epoch,
        images_per_s: if busy_s > 0.0 {
            images as f64 / busy_s
        } else {
            0.0
        },
        seconds,
        training_data: data.fingerprint().to_string(),
        device: crate::model::device_name(&device),
        skipped_frames: stats.skipped_frames,
        unpaired_frames: stats.unpaired,
    };
    ctx.say(format!(
        "{} log(s) -> {}: {} epoch(s), {} steps{}, last loss {}, test loss {}, {:.1} images/s, {:.1} s",
        data.sources().len(),
        paths.model.display(),
        summary.epochs_done,
        summary.steps,
        match stopped {
            StopReason::MaxSteps => " (--max-steps)",
            StopReason::TimeBudget => " (--time-budget)",
            StopReason::Finished => "",
        },
        last_loss.map_or("-".into(), |l| format!("{l:.3}")),
        summary.last_test_loss.map_or("-".into(), |l| format!("{l:.3}")),
        summary.images_per_s,
        seconds
    ));
    for r in &stats.skipped_reasons {
        ctx.say(format!("skipped: {r}"));
    }
    if stats.unpaired > 0 {
        ctx.say(format!(
            "{} depth frame(s) had no collision image at the same log time and were left out",
            stats.unpaired
        ));
    }
    let outcome = if stats.skipped_frames > 0 || stats.unpaired > 0 {
        Outcome::LostData
    } else {
        Outcome::Success
    };
    Ok((summary, outcome))
}
