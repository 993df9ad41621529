//! The training loop of `dce train`: Adam on the masked reconstruction + beta-weighted KL loss,
//! data streamed from a [`TrainingSet`], a checkpoint at every epoch.
//!
//! Exact resumption: every random draw is derived from the seed and a position (initial weights
//! from the seed; epoch order from (seed, epoch); augmentation from (seed, epoch, sample);
//! reparameterisation noise from (seed, step)), so a checkpoint needs only the weights, Adam's
//! moments and step, and the counters (epoch, samples done in it, global step). Resuming replays
//! the epoch's stream up to the saved position without training on it, and the losses that follow
//! are the ones an uninterrupted run computes.
//!
//! A NaN or infinite loss stops training before the optimizer step, with an error naming the
//! step; the last checkpoint (from the last finished epoch) is left as it was.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Instant;

use candle_core::{Device, Tensor, Var};

use super::augment::{self, AugmentOptions};
use super::data::{Pair, Split, TrainingSet};
use super::network::{self, InputHoles, LossWeights, Network};
use super::rng::Rng;
use super::{io, Architecture, ModelKind, ModelMeta, Preset};
use crate::kernels::{self, Adam, AdamConfig};
use crate::{Error, RangeLimits, Result};

/// Everything that decides a training run's numbers (stored in its checkpoints).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainConfig {
    pub kind: ModelKind,
    /// `paper`, `small` or `WIDTHxHEIGHT`.
    pub preset: String,
    pub latent: usize,
    pub batch: usize,
    pub lr: f64,
    pub beta: f64,
    pub seed: u64,
    pub shuffle_buffer: usize,
    pub augment: Option<AugmentOptions>,
    pub robot_radius_m: Option<f32>,
    /// The data's collision method (`exact` / `paper`), where its `dce.collision` records say.
    #[serde(default)]
    pub collision_method: Option<String>,
    pub limits: RangeLimits,
    pub test_fraction: f64,
    /// Schedule, clipping and loss shape; checkpoints written before dce had them read as
    /// [`Recipe::authors`] (what those runs did).
    #[serde(default = "Recipe::authors")]
    pub recipe: Recipe,
    /// Fresh synthetic pairs mixed into the training stream (`dce train --synth`).
    #[serde(default)]
    pub synth: Option<super::synth_data::SynthSpec>,
    /// What the network reads at invalid depth pixels; checkpoints written before dce had
    /// the choice read as [`InputHoles::legacy`].
    #[serde(default = "InputHoles::legacy")]
    pub input_holes: InputHoles,
    /// Where set, the run fits only a lower-quantile head at this quantile (pinball loss) on
    /// top of a trained DCE, whose weights stay as they are (`dce train --init MODEL
    /// --lower-quantile TAU`).
    #[serde(default)]
    pub lower_quantile: Option<f64>,
    /// With `lower_quantile`: train every weight on the mean's loss plus the head's pinball
    /// loss (`--lower-joint`), instead of the head alone on a frozen model.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub lower_joint: bool,
    /// Content ids (SHA-256, hex) of the validation logs (`--validation`): evaluated at every
    /// evaluation, and what `--keep-best` selects on. A resumed run needs the same logs.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub validation_logs: Vec<String>,
    /// Where max range sits on the output sigmoid ([`network::target_values`]); left out of the
    /// JSON at 1, so checkpoints from before it existed resume unchanged.
    #[serde(default = "unit_scale", skip_serializing_if = "is_unit_scale")]
    pub target_scale: f32,
}

fn unit_scale() -> f32 {
    1.0
}

fn is_unit_scale(s: &f32) -> bool {
    *s == 1.0
}

/// How the learning rate moves over a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    /// The peak rate throughout (after any warm-up): the authors' recipe.
    Constant,
    /// Half a cosine from the peak down to `min_lr_ratio` of it over the run (its steps, its
    /// epochs or its time budget, whichever ends it first).
    Cosine,
}

/// The training recipe besides learning rate, batch and beta: what makes a run converge in
/// CPU-hours (docs/training.md has the experiments behind the defaults).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Recipe {
    pub schedule: LrSchedule,
    /// Steps of linear learning-rate warm-up from 0.
    pub warmup_steps: u64,
    /// Where a cosine ends, as a share of the peak rate.
    pub min_lr_ratio: f64,
    /// Gradients rescaled to at most this global L2 norm before each step (`None`: never).
    pub clip_grad_norm: Option<f64>,
    /// Steps over which the KL weight grows linearly from 0 to beta (0: beta from the start).
    pub kl_warmup_steps: u64,
    /// Soft bound on the encoder's log-variance, `b * tanh(x / b)` (`None`: unbounded).
    pub logvar_bound: Option<f64>,
    /// Squared errors of pixels that claim more free space than the truth, times this (1: symmetric).
    pub over_claim_weight: f64,
    /// The decoder's last bias starts at the logit of the mean training target, so the first
    /// steps are not spent learning the mean scene.
    pub init_output_bias: bool,
}

impl Recipe {
    /// What the authors' sevae training did: constant rate, no warm-up, no clipping, no bounds.
    pub fn authors() -> Self {
        Recipe {
            schedule: LrSchedule::Constant,
            warmup_steps: 0,
            min_lr_ratio: 1.0,
            clip_grad_norm: None,
            kl_warmup_steps: 0,
            logvar_bound: None,
            over_claim_weight: 1.0,
            init_output_bias: false,
        }
    }

    /// dce's default: warm-up then cosine decay, gradient clipping at norm 1, a bounded
    /// log-variance and the output bias at the mean target.
    pub fn dce() -> Self {
        Recipe {
            schedule: LrSchedule::Cosine,
            warmup_steps: 100,
            min_lr_ratio: 0.02,
            clip_grad_norm: Some(1.0),
            kl_warmup_steps: 0,
            logvar_bound: Some(8.0),
            over_claim_weight: 1.0,
            init_output_bias: true,
        }
    }

    /// The learning rate at `step` (0-based: the rate of the step about to be taken) for a
    /// peak `lr`, `progress` in [0, 1] being how far through the run the step is.
    pub fn learning_rate(&self, lr: f64, step: u64, progress: f64) -> f64 {
        let warm = if self.warmup_steps > 0 {
            ((step + 1) as f64 / self.warmup_steps as f64).min(1.0)
        } else {
            1.0
        };
        let decay = match self.schedule {
            LrSchedule::Constant => 1.0,
            LrSchedule::Cosine => {
                let p = progress.clamp(0.0, 1.0);
                let floor = self.min_lr_ratio.clamp(0.0, 1.0);
                floor + (1.0 - floor) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
            }
        };
        lr * warm * decay
    }

    /// The KL weight's share of beta at `step`.
    pub fn kl_share(&self, step: u64) -> f64 {
        if self.kl_warmup_steps == 0 {
            1.0
        } else {
            (step as f64 / self.kl_warmup_steps as f64).min(1.0)
        }
    }
}

/// Where a run is (stored in its checkpoints).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainState {
    /// The epoch in progress (0-based); equals the number of finished epochs at an epoch end.
    pub epoch: u64,
    /// Training samples of `epoch` already trained on.
    pub samples_in_epoch: u64,
    /// Optimizer steps taken in all.
    pub step: u64,
    /// Training pairs per epoch, once an epoch has finished.
    pub train_pairs_per_epoch: Option<u64>,
    /// The data fingerprint the run trains on.
    pub training_data: String,
    /// Test loss after the last finished epoch.
    pub last_test_loss: Option<f64>,
    /// Training images seen in all (with repeats over epochs).
    #[serde(default)]
    pub images_seen: u64,
    /// Seconds spent in training steps in all (what `--time-budget` counts).
    #[serde(default)]
    pub train_seconds: f64,
    /// The best test loss of any evaluation so far (the validation loss, with validation
    /// logs) and the step it was reached at (`--keep-best` writes that model).
    #[serde(default)]
    pub best_test_loss: Option<f64>,
    #[serde(default)]
    pub best_step: Option<u64>,
    /// SHA-256 (hex) of every training log, written to the model as `dce.training_logs` so that
    /// `dce calibrate` can refuse them.
    #[serde(default)]
    pub training_logs: Vec<String>,
    /// The id ([`io::model_id`]) of the model file a fine-tuning run started from (`--init`).
    #[serde(default)]
    pub init_model: Option<String>,
}

/// Mean losses over the test split (z = mean, no noise, no augmentation).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TestLoss {
    pub loss: f64,
    pub reconstruction: f64,
    pub kl: f64,
    /// Mean KL per latent dimension (nats): dimensions near 0 carry nothing.
    pub kl_per_dim: Vec<f64>,
    /// A joint run's lower-quantile head: its mean pinball loss (part of `loss`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pinball: Option<f64>,
}

impl TestLoss {
    /// Latent dimensions carrying more than 0.01 nats on average (the rest have collapsed).
    pub fn active_dims(&self) -> usize {
        self.kl_per_dim.iter().filter(|&&k| k > 0.01).count()
    }
}

/// How long a run goes and how it is watched, besides its epochs.
#[derive(Debug, Clone, Default)]
pub struct RunLimits {
    /// Stop at this global step.
    pub max_steps: Option<u64>,
    /// Stop when the run's training time (all sessions of it) reaches this many seconds; the
    /// learning-rate schedule is fitted to it.
    pub time_budget_s: Option<f64>,
    /// Evaluate on the test split every this many steps (besides every epoch end).
    pub eval_every: Option<u64>,
    /// Write the model file only when an evaluation beats the best so far.
    pub keep_best: bool,
    /// Training pairs per epoch where known before the first epoch ends (a dataset's stored
    /// split), so an epoch-long cosine knows its length from the start.
    pub train_pairs_hint: Option<u64>,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct CheckpointHeader {
    config: TrainConfig,
    state: TrainState,
}

/// One optimizer step, as written to `--metrics` (one JSON object per line).
#[derive(Debug, Clone, serde::Serialize)]
pub struct StepMetrics {
    pub step: u64,
    pub epoch: u64,
    pub loss: f64,
    pub reconstruction: f64,
    pub kl: f64,
    pub images_per_s: f64,
    pub batch_images: usize,
    /// The learning rate of this step.
    pub lr: f64,
    /// The gradient's global L2 norm before any clipping.
    pub grad_norm: f64,
}

/// One evaluation on the test split (every `--eval-every` steps and at every epoch end), as
/// written to `--metrics`: the learning curve.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EvalMetrics {
    pub eval_step: u64,
    pub images_seen: u64,
    pub train_seconds: f64,
    pub test: TestLoss,
    pub active_dims: usize,
    pub test_pairs: u64,
    /// The loss on the validation logs (`--validation`), where given: what `best` is judged by.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub validation: Option<TestLoss>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub validation_pairs: Option<u64>,
    /// This evaluation is the best so far.
    pub best: bool,
}

/// One finished epoch, as written to `--metrics`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EpochMetrics {
    pub epoch: u64,
    pub step: u64,
    pub train_loss: f64,
    pub train_pairs: u64,
    /// Mean loss over the test split with z = mean (no noise, no augmentation); `None` without test pairs.
    pub test_loss: Option<f64>,
    pub test_reconstruction: Option<f64>,
    pub test_kl: Option<f64>,
    pub test_pairs: u64,
}

/// One point of a learning curve, read back from a `--metrics` file.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct CurvePoint {
    pub step: u64,
    pub images_seen: u64,
    pub train_seconds: f64,
    pub test_loss: f64,
    pub test_reconstruction: f64,
    /// The validation logs' loss and reconstruction (`--validation`), where the run had them.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub validation_loss: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub validation_reconstruction: Option<f64>,
}

/// The evaluations of a `--metrics` file in order (lines that are not evaluations, and lines
/// that do not parse, are passed over: a file cut by a crash still gives its curve so far).
pub fn learning_curve(metrics_jsonl: &str) -> Vec<CurvePoint> {
    metrics_jsonl
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| {
            Some(CurvePoint {
                step: v.get("eval_step")?.as_u64()?,
                images_seen: v.get("images_seen")?.as_u64()?,
                train_seconds: v.get("train_seconds")?.as_f64()?,
                test_loss: v.get("test")?.get("loss")?.as_f64()?,
                test_reconstruction: v.get("test")?.get("reconstruction")?.as_f64()?,
                validation_loss: v.get("validation").and_then(|t| t.get("loss")?.as_f64()),
                validation_reconstruction: v
                    .get("validation")
                    .and_then(|t| t.get("reconstruction")?.as_f64()),
            })
        })
        .collect()
}

/// What the loop reports as it goes.
#[derive(Debug)]
pub enum Event<'a> {
    Step(&'a StepMetrics),
    Epoch(&'a EpochMetrics),
    Eval(&'a EvalMetrics),
    Checkpoint {
        path: &'a Path,
        epoch: u64,
        step: u64,
    },
    /// The weights right after optimizer step `step` (after its [`Event::Step`]): for a sample
    /// reconstruction now and then (`dce train --rerun-every`).
    Weights {
        step: u64,
        network: &'a Network,
    },
}

/// Why a run stopped without an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum StopReason {
    /// All `--epochs` done.
    Finished,
    /// `--max-steps` reached.
    MaxSteps,
    /// `--time-budget` spent.
    TimeBudget,
}

/// Where a run writes.
#[derive(Debug, Clone)]
pub struct OutputPaths {
    /// The model file (written at every epoch end and at the end).
    pub model: PathBuf,
    /// The checkpoint (model + optimizer + state), written with the model and on interrupt.
    pub checkpoint: PathBuf,
    /// JSON lines, one per step and one per epoch; appended to when resuming.
    pub metrics: Option<PathBuf>,
}

/// Default checkpoint path for a model path: `m.safetensors` -> `m.checkpoint.safetensors`.
pub fn default_checkpoint_path(model: &Path) -> PathBuf {
    let stem = model
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_else(|| "model".into());
    model.with_file_name(format!("{stem}.checkpoint.safetensors"))
}

/// A training run: weights, optimizer and counters.
pub struct Trainer {
    config: TrainConfig,
    state: TrainState,
    arch: Architecture,
    preset: Preset,
    net: Network,
    adam: Adam,
    device: Device,
    /// Logs evaluated besides the test split ([`Trainer::set_validation`]).
    validation: Option<TrainingSet>,
}

struct Batch {
    inputs: Vec<Vec<f32>>,
    targets: Vec<Vec<f32>>,
}

fn check_config(c: &TrainConfig) -> Result<Preset> {
    if c.batch == 0 {
        return Err(Error::usage("--batch must be at least 1"));
    }
    if !(c.lr.is_finite() && c.lr > 0.0) {
        return Err(Error::usage(format!(
            "--lr {}: need a positive number",
            c.lr
        )));
    }
    if !(c.beta.is_finite() && c.beta >= 0.0) {
        return Err(Error::usage(format!(
            "--beta {}: need a number >= 0",
            c.beta
        )));
    }
    let r = &c.recipe;
    if !(r.over_claim_weight.is_finite() && r.over_claim_weight > 0.0) {
        return Err(Error::usage(format!(
            "--over-claim-weight {}: need a positive number",
            r.over_claim_weight
        )));
    }
    if r.clip_grad_norm
        .is_some_and(|n| !(n.is_finite() && n > 0.0))
    {
        return Err(Error::usage(format!(
            "--clip-grad-norm {:?}: need a positive number (0 turns clipping off)",
            r.clip_grad_norm
        )));
    }
    if r.logvar_bound.is_some_and(|b| !(b.is_finite() && b > 0.0)) {
        return Err(Error::usage(format!(
            "--logvar-bound {:?}: need a positive number (0 turns it off)",
            r.logvar_bound
        )));
    }
    if !(0.0..=1.0).contains(&r.min_lr_ratio) {
        return Err(Error::usage(format!(
            "--min-lr-ratio {}: need a share in [0, 1]",
            r.min_lr_ratio
        )));
    }
    if let Some(tau) = c.lower_quantile {
        if !(tau > 0.0 && tau < 0.5) {
            return Err(Error::usage(format!(
                "--lower-quantile {tau}: need a quantile between 0 and 0.5 (a lower bound, e.g. 0.05)"
            )));
        }
        if c.kind != ModelKind::Dce {
            return Err(Error::usage(
                "--lower-quantile fits a head on a DCE's collision images; this run trains a vae",
            ));
        }
    } else if c.lower_joint {
        return Err(Error::usage(
            "--lower-joint trains a lower-quantile head with the mean: give --lower-quantile TAU",
        ));
    }
    Preset::parse(&c.preset).map_err(Error::usage)
}

impl Trainer {
    /// A fresh run: PyTorch-style initial weights drawn from the seed.
    pub fn new(config: TrainConfig, training_data: &str, device: &Device) -> Result<Self> {
        let preset = check_config(&config)?;
        let (w, h) = preset.size();
        let arch = Architecture::derive(h as usize, w as usize, config.latent)?;
        let params = Network::init_params(&arch, config.seed, device)?;
        let state = TrainState {
            training_data: training_data.to_string(),
            ..TrainState::default()
        };
        Self::assemble(config, state, arch, preset, params, None, device)
    }

    /// A fine-tuning run: the weights of `init` (a model or checkpoint file of the same kind and
    /// architecture), a fresh optimizer and schedule. The new model keeps the ids of the logs
    /// `init` was trained on, so `dce calibrate` refuses those as well.
    pub fn from_model(
        config: TrainConfig,
        training_data: &str,
        init: &io::ModelFile,
        device: &Device,
    ) -> Result<Self> {
        let preset = check_config(&config)?;
        let (w, h) = preset.size();
        let arch = Architecture::derive(h as usize, w as usize, config.latent)?;
        let init_err = |why: String| Error::Model(format!("{}: {why}", init.path.display()));
        if init.meta.kind != config.kind {
            return Err(init_err(format!(
                "a {} model; this run trains a {}",
                init.meta.kind, config.kind
            )));
        }
        let from_arch = init.meta.architecture()?;
        let grows = from_arch.latent < arch.latent
            && Architecture::derive(h as usize, w as usize, from_arch.latent)? == from_arch;
        if from_arch != arch && !grows {
            return Err(init_err(format!(
                "preset {} latent {}; this run trains preset {} latent {} (a run may grow the \
                 latent of the model it starts from, nothing else)",
                init.meta.preset.name(),
                init.meta.latent,
                config.preset,
                config.latent
            )));
        }
        let mut params: Vec<(String, Tensor)> = arch
            .parameters()
            .into_iter()
            .map(|s| {
                init.tensors
                    .get(&s.name)
                    .map(|t| (s.name.clone(), t.clone()))
                    .ok_or_else(|| init_err(format!("tensor {} is missing", s.name)))
            })
            .collect::<Result<_>>()?;
        // A run that changes the mean drops any lower-quantile head (it described the old
        // mean); a head fit keeps the one `init` has or starts from copies of the mean's last
        // two layers, so its first output is the mean's.
        if config.lower_quantile.is_some() {
            if grows {
                return Err(Error::usage(
                    "--lower-quantile fits a head on the model as it is; grow its latent in a run of its own first",
                ));
            }
            params = init
                .network_tensors(&arch)
                .map_err(|e| init_err(e.to_string()))?;
            if params.len() == arch.parameters().len() {
                let d = &arch.decoder;
                for layer in [&d.deconv6, &d.deconv7] {
                    for what in ["weight", "bias"] {
                        let from = format!("img_decoder.{}.{what}", layer.name);
                        let t = params
                            .iter()
                            .find(|(n, _)| *n == from)
                            .map(|(_, t)| t.copy())
                            .ok_or_else(|| init_err(format!("tensor {from} is missing")))??;
                        params.push((super::arch::lower_head_name(layer.name, what), t));
                    }
                }
            }
        }
        if grows {
            let fresh = Network::init_params(&arch, config.seed, &Device::Cpu)?;
            params = grow_latent(&from_arch, &arch, params, fresh)
                .map_err(|e| init_err(format!("growing its latent: {e}")))?;
        }
        let state = TrainState {
            training_data: training_data.to_string(),
            training_logs: init
                .header
                .get(io::TRAINING_LOGS_KEY)
                .map(|v| {
                    v.split(',')
                        .filter(|s| !s.is_empty())
                        .map(String::from)
                        .collect()
                })
                .unwrap_or_default(),
            init_model: Some(init.id.clone()),
            ..TrainState::default()
        };
        Self::assemble(config, state, arch, preset, params, None, device)
    }

    fn assemble(
        config: TrainConfig,
        state: TrainState,
        arch: Architecture,
        preset: Preset,
        params: Vec<(String, Tensor)>,
        adam_state: Option<&HashMap<String, Tensor>>,
        device: &Device,
    ) -> Result<Self> {
        // A head fit trains the head's tensors only; the rest are constants (no gradients, no
        // optimizer state).
        let head: Vec<String> = arch
            .lower_head_parameters()
            .into_iter()
            .map(|s| s.name)
            .collect();
        let trains = |name: &str| {
            config.lower_quantile.is_none() || config.lower_joint || head.iter().any(|h| h == name)
        };
        let mut vars: Vec<(String, Var)> = Vec::new();
        let mut tensors: Vec<(String, Tensor)> = Vec::new();
        for (n, t) in &params {
            let t = t.to_device(device)?;
            if trains(n) {
                let v = Var::from_tensor(&t)?;
                tensors.push((n.clone(), v.as_tensor().clone()));
                vars.push((n.clone(), v));
            } else {
                tensors.push((n.clone(), t));
            }
        }
        let net =
            Network::new(arch.clone(), tensors)?.with_logvar_bound(config.recipe.logvar_bound)?;
        if config.lower_quantile.is_some() && !net.has_lower_head() {
            return Err(Error::Model(
                "a lower-quantile fit needs the head's tensors".into(),
            ));
        }
        let mut adam = Adam::new(
            vars,
            AdamConfig {
                lr: config.lr,
                ..AdamConfig::default()
            },
        )?;
        if let Some(s) = adam_state {
            adam.load_state(s)?;
        }
        Ok(Trainer {
            config,
            state,
            arch,
            preset,
            net,
            adam,
            device: device.clone(),
            validation: None,
        })
    }

    /// Continues the run saved in `checkpoint`.
    pub fn resume(checkpoint: &Path, device: &Device) -> Result<Self> {
        let file = io::read(checkpoint)?;
        let header = file.header.get(io::CHECKPOINT_KEY).ok_or_else(|| {
            Error::Model(format!(
                "{}: a model file, not a training checkpoint (no {} entry); resume from the .checkpoint.safetensors file",
                checkpoint.display(),
                io::CHECKPOINT_KEY
            ))
        })?;
        let CheckpointHeader { config, state } = serde_json::from_str(header).map_err(|e| {
            Error::Model(format!(
                "{}: bad {} entry: {e}",
                checkpoint.display(),
                io::CHECKPOINT_KEY
            ))
        })?;
        let preset = check_config(&config)?;
        let arch = file.meta.architecture()?;
        let params = file.network_tensors(&arch)?;
        Self::assemble(
            config,
            state,
            arch,
            preset,
            params,
            Some(&file.tensors),
            device,
        )
        .map_err(|e| Error::Model(format!("{}: {e}", checkpoint.display())))
    }

    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    pub fn state(&self) -> &TrainState {
        &self.state
    }

    pub fn network(&self) -> &Network {
        &self.net
    }

    pub fn architecture(&self) -> &Architecture {
        &self.arch
    }

    /// The metadata of the model this run makes.
    pub fn meta(&self) -> ModelMeta {
        let (w, h) = self.preset.size();
        ModelMeta {
            kind: self.config.kind,
            preset: self.preset,
            latent: self.config.latent,
            input_width: w,
            input_height: h,
            robot_radius_m: self.config.robot_radius_m,
            collision_method: self.config.collision_method.clone(),
            limits: self.config.limits,
            training_data: self.state.training_data.clone(),
            dce_version: crate::VERSION.to_string(),
            logvar_bound: self.config.recipe.logvar_bound,
            calibration: None,
            input_holes: self.config.input_holes,
            target_scale: self.config.target_scale,
        }
    }

    /// Sets the decoder's last bias to the logit of the mean target over the valid pixels of the
    /// first `pairs` training pairs (in file order), so a fresh network starts at the mean scene
    /// instead of sigmoid(small) = 0.5 everywhere. Returns the mean target on [0, 1].
    pub fn init_output_bias(&mut self, data: &TrainingSet, pairs: usize) -> Result<Option<f64>> {
        let max = self.config.limits.max_m;
        let (mut sum, mut n) = (0f64, 0u64);
        for pair in data.pairs(Some(Split::Train)).take(pairs) {
            let pair = pair?;
            let scale = self.config.target_scale;
            for v in network::target_values(pair.target(self.config.kind), max, scale) {
                if v > 0.0 {
                    sum += v as f64;
                    n += 1;
                }
            }
        }
        if n == 0 {
            return Ok(None);
        }
        let mean = (sum / n as f64).clamp(1e-3, 1.0 - 1e-3);
        let logit = (mean / (1.0 - mean)).ln() as f32;
        let name = self.arch.output_bias_name();
        let bias = self
            .net
            .params()
            .into_iter()
            .find(|(n, _)| *n == name)
            .map(|(_, t)| t)
            .ok_or_else(|| Error::Model(format!("tensor {name} is missing")))?;
        let value = Tensor::full(logit, bias.dims(), bias.device())?;
        self.adam.set_variable(&name, &value)?;
        Ok(Some(mean))
    }

    /// Adds the training logs' content ids ([`crate::model::data::content_id_hex`]) to those
    /// already recorded (a fine-tuning run keeps its starting model's).
    pub fn add_training_logs(&mut self, ids: Vec<String>) {
        for id in ids {
            if !self.state.training_logs.contains(&id) {
                self.state.training_logs.push(id);
            }
        }
    }

    fn provenance_header(&self) -> BTreeMap<String, String> {
        let mut h = BTreeMap::new();
        if !self.state.training_logs.is_empty() {
            h.insert(
                io::TRAINING_LOGS_KEY.to_string(),
                self.state.training_logs.join(","),
            );
        }
        if let Some(id) = &self.state.init_model {
            h.insert(io::INIT_MODEL_KEY.to_string(), id.clone());
        }
        if let Some(spec) = &self.config.synth {
            h.insert(
                io::SYNTH_KEY.to_string(),
                serde_json::to_string(spec).unwrap_or_default(),
            );
        }
        if let Some(tau) = self.config.lower_quantile {
            h.insert(io::LOWER_QUANTILE_KEY.to_string(), tau.to_string());
        }
        h
    }

    /// Writes the model file (weights and metadata only).
    pub fn save_model(&self, path: &Path) -> Result<()> {
        io::write(
            path,
            &self.meta(),
            &self.net.params(),
            &self.provenance_header(),
        )
    }

    /// Writes a checkpoint: the model plus Adam's state and the run's config and counters.
    pub fn save_checkpoint(&self, path: &Path) -> Result<()> {
        let mut tensors = self.net.params();
        tensors.extend(self.adam.state_tensors()?);
        let header = CheckpointHeader {
            config: self.config.clone(),
            state: self.state.clone(),
        };
        let json = serde_json::to_string(&header)
            .map_err(|e| Error::Model(format!("checkpoint header: {e}")))?;
        let mut header = self.provenance_header();
        header.insert(io::CHECKPOINT_KEY.to_string(), json);
        io::write(path, &self.meta(), &tensors, &header)
    }

    fn tensors(&self, b: &Batch) -> Result<(Tensor, Tensor)> {
        let (h, w) = self.arch.input;
        Ok((
            network::batch_tensor(&b.inputs, h, w, &self.device)?,
            network::batch_tensor(&b.targets, h, w, &self.device)?,
        ))
    }

    /// The loss weights at the current step (KL warm-up).
    fn loss_weights(&self) -> LossWeights {
        LossWeights {
            beta: self.config.beta * self.config.recipe.kl_share(self.state.step),
            over_claim_weight: self.config.recipe.over_claim_weight,
        }
    }

    /// Evaluates on the frames of `validation` (logs from `dce collide`, none of them training
    /// data) at every evaluation besides the test split, and judges the best evaluation (what
    /// `--keep-best` keeps) by their loss: a model for the user's own scenes picked on them,
    /// or a campaign's checkpoints picked on a family it does not train on. The logs' content
    /// ids are recorded in the config; a resumed run must be given the same ones.
    pub fn set_validation(&mut self, validation: TrainingSet) -> Result<()> {
        let ids: Vec<String> = validation
            .sources()
            .iter()
            .map(|s| super::data::content_id_hex(&s.id))
            .collect();
        let resumed = self.state.step > 0 || self.state.epoch > 0;
        if resumed && self.config.validation_logs != ids {
            let list = |ids: &[String]| ids.iter().map(|i| short(i)).collect::<Vec<_>>().join(", ");
            return Err(Error::usage(format!(
                "--validation: the checkpoint's run validated on {} log(s) ({}), these are {} ({}): a resumed run keeps its validation logs",
                self.config.validation_logs.len(),
                list(&self.config.validation_logs),
                ids.len(),
                list(&ids),
            )));
        }
        if let Some((s, _)) = validation
            .sources()
            .iter()
            .zip(&ids)
            .find(|(_, id)| self.state.training_logs.contains(id))
        {
            return Err(Error::usage(format!(
                "--validation {}: the model trains (or was trained) on this log; validate on logs it never sees",
                s.path.display()
            )));
        }
        self.config.validation_logs = ids;
        self.validation = Some(validation);
        Ok(())
    }

    /// Whether the run's checkpoint says it validates on logs ([`Trainer::set_validation`]).
    pub fn validates(&self) -> bool {
        !self.config.validation_logs.is_empty()
    }

    /// Mean losses over the test split (z = mean, the full beta), `None` without test pairs,
    /// and the number of test pairs.
    pub fn evaluate(&self, data: &TrainingSet) -> Result<(Option<TestLoss>, u64)> {
        self.evaluate_on(data, Some(Split::Test))
    }

    /// [`Trainer::evaluate`] over the pairs of `split` (`None`: every pair).
    fn evaluate_on(
        &self,
        data: &TrainingSet,
        split: Option<Split>,
    ) -> Result<(Option<TestLoss>, u64)> {
        let (mut sum, mut rec, mut kl, mut n) = (0.0, 0.0, 0.0, 0u64);
        let mut pinball_sum = 0.0;
        let mut per_dim = vec![0f64; self.config.latent];
        let weights = LossWeights {
            beta: self.config.beta,
            over_claim_weight: self.config.recipe.over_claim_weight,
        };
        let mut pending: Vec<Pair> = Vec::new();
        let mut run = |pending: &mut Vec<Pair>| -> Result<()> {
            if pending.is_empty() {
                return Ok(());
            }
            let max = self.config.limits.max_m;
            let batch = Batch {
                inputs: pending
                    .iter()
                    .map(|p| network::input_values(&p.depth, max, self.config.input_holes))
                    .collect(),
                targets: pending
                    .iter()
                    .map(|p| {
                        let scale = self.config.target_scale;
                        network::target_values(p.target(self.config.kind), max, scale)
                    })
                    .collect(),
            };
            let (x, t) = self.tensors(&batch)?;
            let k = pending.len() as f64;
            let loss = match (self.config.lower_quantile, self.config.lower_joint) {
                (None, _) => self.net.loss(&x, &t, None, weights)?,
                (Some(tau), true) => {
                    let (loss, pinball) = self.net.joint_loss(&x, &t, None, weights, tau)?;
                    let pinball = pinball.to_scalar::<f32>()? as f64;
                    pinball_sum += pinball * k;
                    sum += pinball * k;
                    loss
                }
                // A head fit: the head's pinball loss is the whole loss.
                (Some(tau), false) => {
                    let pinball = self.net.lower_loss(&x, &t, tau)?.to_scalar::<f32>()? as f64;
                    sum += pinball * k;
                    rec += pinball * k;
                    n += pending.len() as u64;
                    pending.clear();
                    return Ok(());
                }
            };
            sum += loss.total.to_scalar::<f32>()? as f64 * k;
            rec += loss.reconstruction.to_scalar::<f32>()? as f64 * k;
            kl += loss.kl.to_scalar::<f32>()? as f64 * k;
            for (acc, v) in per_dim.iter_mut().zip(loss.kl_per_dim.to_vec1::<f32>()?) {
                *acc += v as f64 * k;
            }
            n += pending.len() as u64;
            pending.clear();
            Ok(())
        };
        for pair in data.pairs(split) {
            pending.push(pair?);
            if pending.len() == self.config.batch {
                run(&mut pending)?;
            }
        }
        run(&mut pending)?;
        if n == 0 {
            return Ok((None, 0));
        }
        let n_f = n as f64;
        Ok((
            Some(TestLoss {
                loss: sum / n_f,
                reconstruction: rec / n_f,
                kl: kl / n_f,
                kl_per_dim: per_dim.iter().map(|v| v / n_f).collect(),
                pinball: self.config.lower_joint.then_some(pinball_sum / n_f),
            }),
            n,
        ))
    }

    /// Drops the lines of a metrics file past this run's checkpoint (steps after it, epochs not
    /// finished in it: what a run that later failed or was killed wrote), so that a resumed run
    /// appends to a file that reads like one uninterrupted run.
    fn trim_metrics(&self, path: &Path) -> Result<()> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let mut kept = String::with_capacity(text.len());
        for line in text.lines() {
            let v: serde_json::Value = match serde_json::from_str(line) {
                Ok(v) => v,
                Err(_) => continue,
            };
            let keep = if let Some(s) = v.get("eval_step") {
                s.as_u64().is_some_and(|s| s <= self.state.step)
            } else if v.get("loss").is_some() {
                v.get("step")
                    .and_then(|s| s.as_u64())
                    .is_some_and(|s| s <= self.state.step)
            } else {
                v.get("epoch")
                    .and_then(|e| e.as_u64())
                    .is_some_and(|e| e <= self.state.epoch)
            };
            if keep {
                kept.push_str(line);
                kept.push('\n');
            }
        }
        if kept.len() != text.len() {
            io::write_atomically(path, kept.as_bytes())?;
        }
        Ok(())
    }

    /// Which limit, if any, ends the run now.
    fn limit_reached(&self, limits: &RunLimits) -> Option<StopReason> {
        if limits.max_steps.is_some_and(|m| self.state.step >= m) {
            return Some(StopReason::MaxSteps);
        }
        if limits
            .time_budget_s
            .is_some_and(|b| self.state.train_seconds >= b)
        {
            return Some(StopReason::TimeBudget);
        }
        None
    }

    /// How far through the run the next step is, in [0, 1]: the larger of its share of the
    /// known steps (`--max-steps`, or epochs times the steps of an epoch) and of the time budget.
    /// 0 while neither is known (an epoch-long run on logs without a stored split, before its
    /// first epoch ends).
    pub fn progress(&self, epochs: u64, limits: &RunLimits) -> f64 {
        let per_epoch = self
            .state
            .train_pairs_per_epoch
            .or(limits.train_pairs_hint)
            .map(|n| n.div_ceil(self.config.batch as u64));
        let total_steps = match (per_epoch.map(|s| s * epochs), limits.max_steps) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        let by_steps = total_steps
            .filter(|&t| t > 0)
            .map(|t| self.state.step as f64 / t as f64);
        let by_time = limits
            .time_budget_s
            .filter(|&b| b > 0.0)
            .map(|b| self.state.train_seconds / b);
        by_steps
            .into_iter()
            .chain(by_time)
            .fold(0.0, f64::max)
            .min(1.0)
    }

    /// Evaluates on the test split and, with `keep_best`, writes the model when it is the best
    /// so far. `None` without test pairs.
    fn eval_point(
        &mut self,
        data: &TrainingSet,
        limits: &RunLimits,
        paths: &OutputPaths,
    ) -> Result<Option<EvalMetrics>> {
        let (test, test_pairs) = self.evaluate(data)?;
        let Some(test) = test else {
            return Ok(None);
        };
        let (validation, validation_pairs) = match &self.validation {
            Some(v) => match self.evaluate_on(v, None)? {
                (Some(loss), n) => (Some(loss), Some(n)),
                (None, _) => {
                    return Err(Error::usage(
                        "--validation: no frame of the validation logs could be read as a pair",
                    ))
                }
            },
            None => (None, None),
        };
        let judged = validation.as_ref().map_or(test.loss, |v| v.loss);
        let best = self.state.best_test_loss.is_none_or(|b| judged < b);
        if best {
            self.state.best_test_loss = Some(judged);
            self.state.best_step = Some(self.state.step);
            if limits.keep_best {
                self.save_model(&paths.model)?;
            }
        }
        Ok(Some(EvalMetrics {
            eval_step: self.state.step,
            images_seen: self.state.images_seen,
            train_seconds: self.state.train_seconds,
            active_dims: test.active_dims(),
            test,
            test_pairs,
            validation,
            validation_pairs,
            best,
        }))
    }

    /// Trains until `epochs` epochs are done or a limit of `limits` is reached.
    /// `stop` is polled before every step (Ctrl-C): a checkpoint is written and
    /// [`Error::Interrupted`] returned.
    pub fn run(
        &mut self,
        data: &TrainingSet,
        epochs: u64,
        limits: &RunLimits,
        paths: &OutputPaths,
        stop: &(dyn Fn() -> bool + Sync),
        on_event: &mut dyn FnMut(Event<'_>),
    ) -> Result<StopReason> {
        if data.fingerprint() != self.state.training_data {
            return Err(Error::usage(format!(
                "the checkpoint was trained on other data (fingerprint {}), these logs give {}: resume with the same logs, \
                 topics and --test-fraction",
                short(&self.state.training_data),
                short(data.fingerprint())
            )));
        }
        let mut metrics = match &paths.metrics {
            Some(p) => {
                let resuming = self.state.step > 0 || self.state.epoch > 0;
                if resuming && p.exists() {
                    self.trim_metrics(p)?;
                }
                let f = std::fs::OpenOptions::new()
                    .create(true)
                    .append(resuming)
                    .write(true)
                    .truncate(!resuming)
                    .open(p)
                    .map_err(|e| Error::io(p, e))?;
                Some((p.clone(), std::io::BufWriter::new(f)))
            }
            None => None,
        };
        let mut write_metric = |line: String| -> Result<()> {
            if let Some((p, w)) = metrics.as_mut() {
                writeln!(w, "{line}")
                    .and_then(|_| w.flush())
                    .map_err(|e| Error::io(p.as_path(), e))?;
            }
            Ok(())
        };
        let mut last_eval_step = None;
        while self.state.epoch < epochs {
            if let Some(reason) = self.limit_reached(limits) {
                self.save_checkpoint(&paths.checkpoint)?;
                if !limits.keep_best {
                    self.save_model(&paths.model)?;
                }
                return Ok(reason);
            }
            let epoch = self.state.epoch;
            let skip = self.state.samples_in_epoch;
            let (mut loss_sum, mut loss_n) = (0.0f64, 0u64);
            let outcome: Result<Option<StopReason>> = std::thread::scope(|scope| {
                let (tx, rx) = mpsc::sync_channel::<Result<Batch>>(2);
                let config = self.config.clone();
                scope.spawn(move || {
                    let mut batch = Batch {
                        inputs: Vec::new(),
                        targets: Vec::new(),
                    };
                    // A resumed epoch continues at the pair after the checkpoint's.
                    let mut position = skip;
                    for item in data.epoch_pairs(
                        Split::Train,
                        config.seed,
                        epoch,
                        config.shuffle_buffer,
                        skip,
                    ) {
                        let pair = match item {
                            Ok(p) => p,
                            Err(e) => {
                                let _ = tx.send(Err(e));
                                return;
                            }
                        };
                        position += 1;
                        let (x, t) = prepare(&config, pair, epoch, position - 1);
                        batch.inputs.push(x);
                        batch.targets.push(t);
                        if batch.inputs.len() == config.batch {
                            let full = std::mem::replace(
                                &mut batch,
                                Batch {
                                    inputs: Vec::new(),
                                    targets: Vec::new(),
                                },
                            );
                            if tx.send(Ok(full)).is_err() {
                                return;
                            }
                        }
                    }
                    if !batch.inputs.is_empty() {
                        let _ = tx.send(Ok(batch));
                    }
                });
                let mut last = Instant::now();
                loop {
                    if stop() {
                        return Err(Error::Interrupted);
                    }
                    if let Some(reason) = self.limit_reached(limits) {
                        return Ok(Some(reason));
                    }
                    let Ok(batch) = rx.recv() else {
                        return Ok(None);
                    };
                    let batch = batch?;
                    let n = batch.inputs.len();
                    let (x, t) = self.tensors(&batch)?;
                    let eps = network::step_noise(
                        self.config.seed,
                        self.state.step,
                        n,
                        self.config.latent,
                        &self.device,
                    )?;
                    let lr = self.config.recipe.learning_rate(
                        self.config.lr,
                        self.state.step,
                        self.progress(epochs, limits),
                    );
                    self.adam.set_learning_rate(lr);
                    // On rayon's workers, as encode and decode are (see kernels::on_workers).
                    let weights = self.loss_weights();
                    let (loss, grads) = kernels::on_workers(|| match self.config.lower_quantile {
                        Some(tau) if self.config.lower_joint => {
                            self.net
                                .joint_loss_and_gradients(&x, &t, Some(&eps), weights, tau)
                        }
                        Some(tau) => self.net.lower_loss_and_gradients(&x, &t, tau),
                        None => self.net.loss_and_gradients(&x, &t, Some(&eps), weights),
                    })?;
                    let (total, rec, kl) = (loss.total, loss.reconstruction, loss.kl);
                    if !total.is_finite() {
                        return Err(Error::Model(format!(
                            "step {} (epoch {}): the loss is {total} (reconstruction {rec}, KL {kl}); training stopped. {} \
                             Try a lower --lr.",
                            self.state.step + 1,
                            epoch + 1,
                            if paths.checkpoint.exists() {
                                format!("The last good checkpoint, {}, is kept.", paths.checkpoint.display())
                            } else {
                                "No checkpoint had been written yet.".to_string()
                            }
                        )));
                    }
                    let clip = self.config.recipe.clip_grad_norm;
                    let grad_norm = kernels::on_workers(|| -> Result<f64> {
                        let norm = self.adam.grad_norm(&grads)?;
                        if !norm.is_finite() {
                            return Ok(norm);
                        }
                        let scale = match clip {
                            Some(max) if norm > max => max / norm,
                            _ => 1.0,
                        };
                        self.adam.step_scaled(&grads, scale)?;
                        Ok(norm)
                    })?;
                    if !grad_norm.is_finite() {
                        return Err(Error::Model(format!(
                            "step {} (epoch {}): the gradient's norm is {grad_norm} (loss {total}); training stopped before \
                             the update. Try a lower --lr or --clip-grad-norm.",
                            self.state.step + 1,
                            epoch + 1,
                        )));
                    }
                    self.state.step += 1;
                    self.state.samples_in_epoch += n as u64;
                    self.state.images_seen += n as u64;
                    loss_sum += total * n as f64;
                    loss_n += n as u64;
                    let now = Instant::now();
                    let dt = now.duration_since(last).as_secs_f64();
                    last = now;
                    self.state.train_seconds += dt;
                    let m = StepMetrics {
                        step: self.state.step,
                        epoch: epoch + 1,
                        loss: total,
                        reconstruction: rec,
                        kl,
                        images_per_s: if dt > 0.0 { n as f64 / dt } else { 0.0 },
                        batch_images: n,
                        lr,
                        grad_norm,
                    };
                    write_metric(serde_json::to_string(&m).unwrap_or_default())?;
                    on_event(Event::Step(&m));
                    on_event(Event::Weights {
                        step: self.state.step,
                        network: &self.net,
                    });
                    if limits
                        .eval_every
                        .is_some_and(|e| e > 0 && self.state.step.is_multiple_of(e))
                    {
                        if let Some(em) = self.eval_point(data, limits, paths)? {
                            write_metric(serde_json::to_string(&em).unwrap_or_default())?;
                            on_event(Event::Eval(&em));
                        }
                        last_eval_step = Some(self.state.step);
                        // Evaluation time is not training time.
                        last = Instant::now();
                    }
                }
            });
            match outcome {
                Ok(None) => {}
                Ok(Some(reason)) => {
                    if limits.keep_best && last_eval_step != Some(self.state.step) {
                        if let Some(em) = self.eval_point(data, limits, paths)? {
                            write_metric(serde_json::to_string(&em).unwrap_or_default())?;
                            on_event(Event::Eval(&em));
                        }
                    }
                    self.save_checkpoint(&paths.checkpoint)?;
                    on_event(Event::Checkpoint {
                        path: &paths.checkpoint,
                        epoch: self.state.epoch,
                        step: self.state.step,
                    });
                    if !limits.keep_best || self.state.best_step.is_none() {
                        self.save_model(&paths.model)?;
                    }
                    return Ok(reason);
                }
                Err(Error::Interrupted) => {
                    self.save_checkpoint(&paths.checkpoint)?;
                    on_event(Event::Checkpoint {
                        path: &paths.checkpoint,
                        epoch: self.state.epoch,
                        step: self.state.step,
                    });
                    return Err(Error::Interrupted);
                }
                Err(e) => return Err(e),
            }
            if self.state.samples_in_epoch == 0 {
                return Err(Error::usage(format!(
                    "no training pairs: every pair of the {} log(s) fell in the test split or none was readable",
                    data.sources().len()
                )));
            }
            let pairs_this_epoch = self.state.samples_in_epoch;
            self.state.train_pairs_per_epoch = Some(pairs_this_epoch);
            self.state.epoch += 1;
            self.state.samples_in_epoch = 0;
            let eval = self.eval_point(data, limits, paths)?;
            last_eval_step = Some(self.state.step);
            let test = eval.as_ref().map(|e| &e.test);
            let test_pairs = eval.as_ref().map_or(0, |e| e.test_pairs);
            self.state.last_test_loss = test.map(|t| t.loss);
            let em = EpochMetrics {
                epoch: epoch + 1,
                step: self.state.step,
                train_loss: if loss_n > 0 {
                    loss_sum / loss_n as f64
                } else {
                    f64::NAN
                },
                train_pairs: pairs_this_epoch,
                test_loss: test.map(|t| t.loss),
                test_reconstruction: test.map(|t| t.reconstruction),
                test_kl: test.map(|t| t.kl),
                test_pairs,
            };
            if let Some(e) = &eval {
                write_metric(serde_json::to_string(e).unwrap_or_default())?;
                on_event(Event::Eval(e));
            }
            write_metric(serde_json::to_string(&em).unwrap_or_default())?;
            on_event(Event::Epoch(&em));
            self.save_checkpoint(&paths.checkpoint)?;
            on_event(Event::Checkpoint {
                path: &paths.checkpoint,
                epoch: self.state.epoch,
                step: self.state.step,
            });
            if !limits.keep_best || self.state.best_step.is_none() {
                self.save_model(&paths.model)?;
            }
        }
        Ok(StopReason::Finished)
    }
}

/// Input and target values of one training sample, augmented as the config says.
fn prepare(config: &TrainConfig, pair: Pair, epoch: u64, position: u64) -> (Vec<f32>, Vec<f32>) {
    let max = config.limits.max_m;
    let mut target = pair.target(config.kind).clone();
    let mut input = pair.depth;
    if let Some(opts) = &config.augment {
        let mut rng = Rng::derive(config.seed, "augment", &[epoch, position]);
        augment::augment(
            &mut input,
            &mut target,
            &pair.intrinsics,
            config.limits,
            opts,
            &mut rng,
        );
    }
    (
        network::input_values(&input, max, config.input_holes),
        network::target_values(&target, max, config.target_scale),
    )
}

fn short(fingerprint: &str) -> &str {
    fingerprint.get(..12).unwrap_or(fingerprint)
}

/// The parameters of `to` (the same network as `from` with a larger latent) that compute what
/// `from` computes: the old latent dimensions keep their encoder rows, the new ones take the
/// rows of `fresh` (a fresh initialisation of `to`), and the decoder reads the new dimensions
/// through zero weights, so the grown model starts with the old one's output and training
/// decides what the new dimensions carry. `from_params` are `from`'s tensors in `to`'s order
/// (the shapes of the two latent layers differ; every other tensor is copied).
fn grow_latent(
    from: &Architecture,
    to: &Architecture,
    from_params: Vec<(String, Tensor)>,
    fresh: Vec<(String, Tensor)>,
) -> Result<Vec<(String, Tensor)>> {
    let (old, new) = (from.latent, to.latent);
    let head = format!("encoder.{}.", to.encoder.dense1.name);
    let decoder_in = format!("img_decoder.{}.weight", to.decoder.dense.name);
    let fresh: HashMap<String, Tensor> = fresh.into_iter().collect();
    from_params
        .into_iter()
        .map(|(name, t)| {
            let f = fresh.get(&name).ok_or_else(|| {
                Error::Model(format!("tensor {name} missing from the grown network"))
            })?;
            let grown = if name.starts_with(&head) {
                // Rows [0, L) are the means, [L, 2L) the log-variances.
                Tensor::cat(
                    &[
                        &t.narrow(0, 0, old)?,
                        &f.narrow(0, old, new - old)?,
                        &t.narrow(0, old, old)?,
                        &f.narrow(0, new + old, new - old)?,
                    ],
                    0,
                )?
            } else if name == decoder_in {
                let zeros = Tensor::zeros((t.dim(0)?, new - old), t.dtype(), t.device())?;
                Tensor::cat(&[&t, &zeros], 1)?
            } else {
                t
            };
            if grown.dims() != f.dims() {
                return Err(Error::Model(format!(
                    "tensor {name}: shape {:?}, the grown network needs {:?}",
                    grown.dims(),
                    f.dims()
                )));
            }
            Ok((name, grown))
        })
        .collect()
}

/// A duration such as (`--time-budget`) `45m`, `2h`, `1h30m`, `90s` or `600` (seconds), in seconds.
pub fn parse_duration_s(text: &str) -> Result<f64, String> {
    let bad = || format!("{text:?}: give a duration such as 45m, 2h, 1h30m or 90s");
    let t = text.trim();
    if let Ok(s) = t.parse::<f64>() {
        return (s.is_finite() && s > 0.0).then_some(s).ok_or_else(bad);
    }
    let (mut total, mut number) = (0f64, String::new());
    for c in t.chars() {
        if c.is_ascii_digit() || c == '.' {
            number.push(c);
            continue;
        }
        let unit = match c {
            'h' => 3600.0,
            'm' => 60.0,
            's' => 1.0,
            _ => return Err(bad()),
        };
        let n: f64 = number.parse().map_err(|_| bad())?;
        total += n * unit;
        number.clear();
    }
    if !number.is_empty() || !total.is_finite() || total <= 0.0 {
        return Err(bad());
    }
    Ok(total)
}

/// [`parse_duration_s`], or `0` (`0s`, `0m`, `0h`): no time at all.
pub fn parse_budget_s(text: &str) -> Result<f64, String> {
    match text.trim().trim_end_matches(['s', 'm', 'h']).parse::<f64>() {
        Ok(0.0) => Ok(0.0),
        _ => parse_duration_s(text),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_learning_rate_warms_up_then_follows_half_a_cosine() {
        let r = Recipe {
            warmup_steps: 10,
            min_lr_ratio: 0.1,
            ..Recipe::dce()
        };
        assert!((r.learning_rate(1.0, 0, 0.0) - 0.1).abs() < 1e-12);
        assert!((r.learning_rate(1.0, 9, 0.0) - 1.0).abs() < 1e-12);
        assert!((r.learning_rate(1.0, 50, 0.5) - 0.55).abs() < 1e-12);
        assert!((r.learning_rate(1.0, 99, 1.0) - 0.1).abs() < 1e-12);
        assert!((r.learning_rate(1.0, 99, 7.0) - 0.1).abs() < 1e-12);
        let a = Recipe::authors();
        assert_eq!(a.learning_rate(1e-4, 0, 0.0), 1e-4);
        assert_eq!(a.learning_rate(1e-4, 1000, 0.9), 1e-4);
        let kl = Recipe {
            kl_warmup_steps: 4,
            ..Recipe::authors()
        };
        assert_eq!(kl.kl_share(0), 0.0);
        assert_eq!(kl.kl_share(2), 0.5);
        assert_eq!(kl.kl_share(9), 1.0);
    }

    #[test]
    fn old_checkpoints_read_as_the_authors_recipe() {
        let json = r#"{"kind":"dce","preset":"small","latent":8,"batch":2,"lr":0.0001,"beta":3.0,"seed":0,
            "shuffle_buffer":4,"augment":null,"robot_radius_m":0.2,"limits":{"min_m":0.2,"max_m":10.0},
            "test_fraction":0.15}"#;
        let c: TrainConfig = serde_json::from_str(json).unwrap();
        assert_eq!(c.recipe, Recipe::authors());
    }

    #[test]
    fn a_grown_latent_decodes_what_the_smaller_one_did() {
        let dev = Device::Cpu;
        let (small, big) = (
            Architecture::derive(48, 64, 8).unwrap(),
            Architecture::derive(48, 64, 24).unwrap(),
        );
        let old = Network::init_params(&small, 1, &dev).unwrap();
        let fresh = Network::init_params(&big, 2, &dev).unwrap();
        let grown = grow_latent(&small, &big, old.clone(), fresh).unwrap();
        let (a, b) = (
            Network::new(small, old).unwrap(),
            Network::new(big, grown).unwrap(),
        );
        let x = Tensor::rand(0f32, 1f32, (2, 1, 48, 64), &dev).unwrap();
        let ((mu_a, lv_a), (mu_b, lv_b)) = (a.encode(&x).unwrap(), b.encode(&x).unwrap());
        let same = |p: &Tensor, q: &Tensor| {
            let d = (p - q).unwrap().abs().unwrap().max_all().unwrap();
            d.to_scalar::<f32>().unwrap()
        };
        assert_eq!(same(&mu_a, &mu_b.narrow(1, 0, 8).unwrap()), 0.0);
        assert_eq!(same(&lv_a, &lv_b.narrow(1, 0, 8).unwrap()), 0.0);
        // The new dimensions are read through zero weights: whatever they hold, the output is
        // the smaller model's.
        let noise = Tensor::rand(-3f32, 3f32, (2, 16), &dev).unwrap();
        let z_b = Tensor::cat(&[&mu_a, &noise], 1).unwrap();
        assert!(same(&a.decode(&mu_a).unwrap(), &b.decode(&z_b).unwrap()) < 1e-6);
        // and the new means are not copies of the old ones.
        assert!(same(&mu_b.narrow(1, 8, 8).unwrap(), &mu_a) > 0.0);
    }

    #[test]
    fn durations_read_as_seconds() {
        assert_eq!(parse_duration_s("45m"), Ok(2700.0));
        assert_eq!(parse_duration_s("2h"), Ok(7200.0));
        assert_eq!(parse_duration_s("1h30m"), Ok(5400.0));
        assert_eq!(parse_duration_s("90s"), Ok(90.0));
        assert_eq!(parse_duration_s("600"), Ok(600.0));
        assert_eq!(parse_duration_s("1.5h"), Ok(5400.0));
        for bad in ["", "m", "10x", "-5", "0", "5m3"] {
            assert!(parse_duration_s(bad).is_err(), "{bad}");
        }
        for zero in ["0", "0s", "0m", " 0 "] {
            assert_eq!(parse_budget_s(zero), Ok(0.0), "{zero}");
        }
        assert_eq!(parse_budget_s("10m"), Ok(600.0));
        assert!(parse_budget_s("-0.5m").is_err() && parse_budget_s("s").is_err());
    }
}
