//! A training run streamed to the viewer (`dce train --rerun-save/--rerun-connect`): loss
//! curves on the `step` timeline under `train/...` and, every few steps, a sample frame's
//! reconstruction under `train/sample/...`, with the entities of `dce view`.

use std::path::PathBuf;

use super::{FrameView, Layer, Recorder, Sink, TRAIN_ROOT, TRAIN_SAMPLE_TOPIC};
use crate::model::data::{Pair, TrainingSet};
use crate::model::train::{Event, TrainConfig};
use crate::model::{Model, ModelKind, ModelMeta};
use crate::{Error, Result};

/// One training run's recording. Streaming never stops training: the first error is kept
/// ([`TrainStream::failed`]) and nothing more is streamed.
pub struct TrainStream {
    rec: Recorder,
    every: u64,
    sample: Pair,
    /// The sample's target as `dce view` shows a truth (metres, 0 invalid, free at max range).
    sample_target: Vec<f32>,
    meta: ModelMeta,
    device: candle_core::Device,
    failed: Option<String>,
}

impl TrainStream {
    /// A recording to `sink` of the run `config` on `data` (the model's metadata `meta`), its
    /// sample reconstruction every `every` steps (and at the first).
    pub fn new(
        sink: &Sink,
        every: u64,
        config: &TrainConfig,
        data: &TrainingSet,
        meta: ModelMeta,
        device: &candle_core::Device,
    ) -> Result<TrainStream> {
        if every == 0 {
            return Err(Error::usage(
                "--rerun-every 0: give a number of steps of at least 1".to_string(),
            ));
        }
        let sample = data.first_pair()?.ok_or_else(|| {
            Error::usage("no frame in the training data to show in the viewer".to_string())
        })?;
        let target = sample.target(config.kind);
        let sample_target = crate::baselines::baseline_input(target, config.limits.max_m);
        let blueprint = super::train_blueprint(
            super::reconstruction_layer(config.kind).0,
            config.kind.name(),
        );
        let rec = Recorder::new(sink, Some(blueprint), config.limits)?;
        Ok(TrainStream {
            rec,
            every,
            sample,
            sample_target,
            meta,
            device: device.clone(),
            failed: None,
        })
    }

    /// Streams what a training event shows.
    pub fn on_event(&mut self, event: &Event<'_>) {
        if self.failed.is_some() {
            return;
        }
        if let Err(e) = self.log_event(event) {
            self.failed = Some(e.to_string());
        }
    }

    /// The error that stopped streaming, if any.
    pub fn failed(&self) -> Option<&str> {
        self.failed.as_deref()
    }

    /// Closes the recording: the path of a saved `.rrd`, `None` for a viewer.
    pub fn finish(self) -> Result<Option<PathBuf>> {
        self.rec.finish()
    }

    fn log_event(&mut self, event: &Event<'_>) -> Result<()> {
        match event {
            Event::Step(m) => {
                self.rec.set_step(m.step);
                for (name, v) in [
                    ("loss/total", m.loss),
                    ("loss/reconstruction", m.reconstruction),
                    ("loss/kl", m.kl),
                    ("learning_rate", m.lr),
                    ("grad_norm", m.grad_norm),
                ] {
                    self.rec.log_scalar(&format!("{TRAIN_ROOT}/{name}"), v)?;
                }
            }
            Event::Eval(e) => {
                self.rec.set_step(e.eval_step);
                for (name, v) in [
                    ("test_loss/total", e.test.loss),
                    ("test_loss/reconstruction", e.test.reconstruction),
                    ("test_loss/kl", e.test.kl),
                    ("active_latent_dims", e.active_dims as f64),
                ] {
                    self.rec.log_scalar(&format!("{TRAIN_ROOT}/{name}"), v)?;
                }
            }
            Event::Weights { step, network } => {
                if *step != 1 && step % self.every != 0 {
                    return Ok(());
                }
                let model = Model::from_network(
                    self.meta.clone(),
                    (*network).clone(),
                    self.device.clone(),
                    "training".into(),
                );
                let e = model.encode_one(&self.sample.depth)?;
                let (layer, truth) = super::reconstruction_layer(self.meta.kind);
                let s = &self.sample;
                let view = FrameView {
                    topic: TRAIN_SAMPLE_TOPIC,
                    index: *step,
                    log_time_ns: s.log_time_ns,
                    intrinsics: &s.intrinsics,
                    depth: &s.depth,
                    collision: (self.meta.kind == ModelKind::Dce)
                        .then_some(self.sample_target.as_slice()),
                    layers: vec![Layer {
                        name: layer.to_string(),
                        metres: &e.reconstruction_m,
                        truth,
                    }],
                    latents: vec![(self.meta.kind.name().to_string(), &e.mean)],
                };
                self.rec.set_step(*step);
                self.rec.log_frame_at_set_time(&view)?;
            }
            Event::Checkpoint { .. } | Event::Epoch(_) => {}
        }
        Ok(())
    }
}
