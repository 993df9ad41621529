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
use super::network::{self, Network};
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
}

/// Mean (loss, reconstruction, KL) over the test split.
pub type TestLoss = (f64, f64, f64);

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

/// What the loop reports as it goes.
#[derive(Debug)]
pub enum Event<'a> {
    Step(&'a StepMetrics),
    Epoch(&'a EpochMetrics),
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

    fn assemble(
        config: TrainConfig,
        state: TrainState,
        arch: Architecture,
        preset: Preset,
        params: Vec<(String, Tensor)>,
        adam_state: Option<&HashMap<String, Tensor>>,
        device: &Device,
    ) -> Result<Self> {
        let vars: Vec<(String, Var)> = params
            .iter()
            .map(|(n, t)| Ok((n.clone(), Var::from_tensor(&t.to_device(device)?)?)))
            .collect::<Result<_>>()?;
        let net = Network::new(
            arch.clone(),
            vars.iter()
                .map(|(n, v)| (n.clone(), v.as_tensor().clone()))
                .collect(),
        )?;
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
        let params: Vec<(String, Tensor)> = arch
            .parameters()
            .into_iter()
            .map(|s| {
                file.tensors
                    .get(&s.name)
                    .map(|t| (s.name.clone(), t.clone()))
                    .ok_or_else(|| {
                        Error::Model(format!(
                            "{}: tensor {} is missing",
                            checkpoint.display(),
                            s.name
                        ))
                    })
            })
            .collect::<Result<_>>()?;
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
        }
    }

    /// Writes the model file (weights and metadata only).
    pub fn save_model(&self, path: &Path) -> Result<()> {
        io::write(path, &self.meta(), &self.net.params(), &BTreeMap::new())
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
        io::write(
            path,
            &self.meta(),
            &tensors,
            &BTreeMap::from([(io::CHECKPOINT_KEY.to_string(), json)]),
        )
    }

    fn tensors(&self, b: &Batch) -> Result<(Tensor, Tensor)> {
        let (h, w) = self.arch.input;
        Ok((
            network::batch_tensor(&b.inputs, h, w, &self.device)?,
            network::batch_tensor(&b.targets, h, w, &self.device)?,
        ))
    }

    /// Mean (loss, reconstruction, KL) over the test split (z = mean), `None` without test
    /// pairs, and the number of test pairs.
    pub fn evaluate(&self, data: &TrainingSet) -> Result<(Option<TestLoss>, u64)> {
        let (mut sum, mut rec, mut kl, mut n) = (0.0, 0.0, 0.0, 0u64);
        let mut pending: Vec<Pair> = Vec::new();
        let mut run = |pending: &mut Vec<Pair>| -> Result<()> {
            if pending.is_empty() {
                return Ok(());
            }
            let max = self.config.limits.max_m;
            let batch = Batch {
                inputs: pending
                    .iter()
                    .map(|p| network::input_values(&p.depth, max))
                    .collect(),
                targets: pending
                    .iter()
                    .map(|p| network::target_values(p.target(self.config.kind), max))
                    .collect(),
            };
            let (x, t) = self.tensors(&batch)?;
            let loss = self.net.loss(&x, &t, None, self.config.beta)?;
            let k = pending.len() as f64;
            sum += loss.total.to_scalar::<f32>()? as f64 * k;
            rec += loss.reconstruction.to_scalar::<f32>()? as f64 * k;
            kl += loss.kl.to_scalar::<f32>()? as f64 * k;
            n += pending.len() as u64;
            pending.clear();
            Ok(())
        };
        for pair in data.pairs(Some(Split::Test)) {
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
        Ok((Some((sum / n_f, rec / n_f, kl / n_f)), n))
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
            let keep = if v.get("loss").is_some() {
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

    /// Trains until `epochs` epochs are done or the global step reaches `max_steps`.
    /// `stop` is polled before every step (Ctrl-C): a checkpoint is written and
    /// [`Error::Interrupted`] returned.
    pub fn run(
        &mut self,
        data: &TrainingSet,
        epochs: u64,
        max_steps: Option<u64>,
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
        let reached = |step: u64| max_steps.is_some_and(|m| step >= m);
        while self.state.epoch < epochs {
            if reached(self.state.step) {
                self.save_checkpoint(&paths.checkpoint)?;
                self.save_model(&paths.model)?;
                return Ok(StopReason::MaxSteps);
            }
            let epoch = self.state.epoch;
            let skip = self.state.samples_in_epoch;
            let (mut loss_sum, mut loss_n) = (0.0f64, 0u64);
            let outcome: Result<Option<StopReason>> = std::thread::scope(|scope| {
                let (tx, rx) = mpsc::sync_channel::<Result<Batch>>(2);
                let config = self.config.clone();
                scope.spawn(move || {
                    let mut position = 0u64;
                    let mut batch = Batch {
                        inputs: Vec::new(),
                        targets: Vec::new(),
                    };
                    for item in
                        data.shuffled(Split::Train, config.seed, epoch, config.shuffle_buffer)
                    {
                        let pair = match item {
                            Ok(p) => p,
                            Err(e) => {
                                let _ = tx.send(Err(e));
                                return;
                            }
                        };
                        position += 1;
                        if position <= skip {
                            continue;
                        }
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
                    if reached(self.state.step) {
                        return Ok(Some(StopReason::MaxSteps));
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
                    let loss = self.net.loss(&x, &t, Some(&eps), self.config.beta)?;
                    let total = loss.total.to_scalar::<f32>()? as f64;
                    let rec = loss.reconstruction.to_scalar::<f32>()? as f64;
                    let kl = loss.kl.to_scalar::<f32>()? as f64;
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
                    // On rayon's workers, as encode and decode are (see kernels::on_workers).
                    kernels::on_workers(|| -> Result<()> {
                        let grads = loss.total.backward()?;
                        Ok(self.adam.step(&grads)?)
                    })?;
                    self.state.step += 1;
                    self.state.samples_in_epoch += n as u64;
                    loss_sum += total * n as f64;
                    loss_n += n as u64;
                    let now = Instant::now();
                    let dt = now.duration_since(last).as_secs_f64();
                    last = now;
                    let m = StepMetrics {
                        step: self.state.step,
                        epoch: epoch + 1,
                        loss: total,
                        reconstruction: rec,
                        kl,
                        images_per_s: if dt > 0.0 { n as f64 / dt } else { 0.0 },
                        batch_images: n,
                    };
                    write_metric(serde_json::to_string(&m).unwrap_or_default())?;
                    on_event(Event::Step(&m));
                    on_event(Event::Weights {
                        step: self.state.step,
                        network: &self.net,
                    });
                }
            });
            match outcome {
                Ok(None) => {}
                Ok(Some(reason)) => {
                    self.save_checkpoint(&paths.checkpoint)?;
                    on_event(Event::Checkpoint {
                        path: &paths.checkpoint,
                        epoch: self.state.epoch,
                        step: self.state.step,
                    });
                    self.save_model(&paths.model)?;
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
            let (test, test_pairs) = self.evaluate(data)?;
            let pairs_this_epoch = self.state.samples_in_epoch;
            self.state.train_pairs_per_epoch = Some(pairs_this_epoch);
            self.state.epoch += 1;
            self.state.samples_in_epoch = 0;
            self.state.last_test_loss = test.map(|t| t.0);
            let em = EpochMetrics {
                epoch: epoch + 1,
                step: self.state.step,
                train_loss: if loss_n > 0 {
                    loss_sum / loss_n as f64
                } else {
                    f64::NAN
                },
                train_pairs: pairs_this_epoch,
                test_loss: test.map(|t| t.0),
                test_reconstruction: test.map(|t| t.1),
                test_kl: test.map(|t| t.2),
                test_pairs,
            };
            write_metric(serde_json::to_string(&em).unwrap_or_default())?;
            on_event(Event::Epoch(&em));
            self.save_checkpoint(&paths.checkpoint)?;
            on_event(Event::Checkpoint {
                path: &paths.checkpoint,
                epoch: self.state.epoch,
                step: self.state.step,
            });
            self.save_model(&paths.model)?;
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
        network::input_values(&input, max),
        network::target_values(&target, max),
    )
}

fn short(fingerprint: &str) -> &str {
    fingerprint.get(..12).unwrap_or(fingerprint)
}
