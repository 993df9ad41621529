//! What `dce view` shows beside each depth frame: the truth collision image from the log
//! ([`TruthQueue`]), and each method's reconstruction with its latent ([`Comparison`]).

use std::collections::VecDeque;

use anyhow::Context as _;

use super::{Truth, CONSERVATIVE_LAYER};
use crate::baselines::{baseline_input, Baseline, Compressor};
use crate::collision::{collision_image, CollisionMethod, RobotShape};
use crate::log::{DepthFrame, FrameItem};
use crate::model::{resize_nearest, Model};
use crate::{DepthImage, RangeLimits};

/// Truth collision frames read from the log, matched to depth frames by topic and log time
/// (both streams come in log order; the ones before the current depth frame are dropped).
pub struct TruthQueue<I> {
    frames: I,
    queue: VecDeque<(String, u64, DepthImage)>,
    done: bool,
}

impl<I: Iterator<Item = crate::Result<FrameItem>>> TruthQueue<I> {
    /// The queue over `frames`, the log's `<T>/collision` frames.
    pub fn new(frames: I) -> Self {
        TruthQueue {
            frames,
            queue: VecDeque::new(),
            done: false,
        }
    }

    /// The collision image of the depth frame of `topic` at `log_time_ns`, if the log has one.
    pub fn take(&mut self, topic: &str, log_time_ns: u64) -> anyhow::Result<Option<DepthImage>> {
        let wanted = format!("{topic}/collision");
        // Read ahead until something later than this frame arrived.
        while !self.done && self.queue.back().is_none_or(|(_, t, _)| *t <= log_time_ns) {
            match self.frames.next() {
                Some(Ok(FrameItem::Frame(f))) => {
                    self.queue
                        .push_back((f.topic.clone(), f.log_time_ns, f.image))
                }
                Some(Ok(FrameItem::Skipped { .. })) => {}
                Some(Err(e)) => return Err(e).context("reading the log's collision images"),
                None => self.done = true,
            }
        }
        let mut found = None;
        self.queue.retain(|(t, time, image)| {
            if *time < log_time_ns && *t == wanted {
                return false;
            }
            if found.is_none() && *time == log_time_ns && *t == wanted {
                found = Some(image.clone());
                return false;
            }
            true
        });
        Ok(found)
    }
}

/// One frame's reconstructions: (layer name, metres at the frame's size, what it is compared
/// with), and the latents (model name, mean).
pub struct Compared {
    pub images: Vec<(String, Vec<f32>, Truth)>,
    pub codes: Vec<(String, Vec<f32>)>,
}

/// The methods compared on every frame: a DCE (raw, and less its margins when calibrated), a
/// VAE and P of its reconstruction, and each baseline and P of it, where P is the
/// collision-image function of `robot` and `method`.
pub struct Comparison {
    pub dce: Option<Model>,
    pub vae: Option<Model>,
    pub baselines: Vec<Baseline>,
    /// Latent size of the baselines.
    pub latent: usize,
    pub robot: RobotShape,
    pub method: CollisionMethod,
    pub limits: RangeLimits,
    /// The baselines' compressors per image size, made when first needed.
    compressors: Vec<((u32, u32), Vec<Compressor>)>,
}

impl Comparison {
    /// The comparison of these methods.
    pub fn new(
        dce: Option<Model>,
        vae: Option<Model>,
        baselines: Vec<Baseline>,
        latent: usize,
        robot: RobotShape,
        method: CollisionMethod,
        limits: RangeLimits,
    ) -> Self {
        Comparison {
            dce,
            vae,
            baselines,
            latent,
            robot,
            method,
            limits,
            compressors: Vec::new(),
        }
    }

    /// The names of the layers and of the latents, in the order [`Comparison::frame`] gives
    /// them (for the blueprint).
    pub fn names(&self) -> (Vec<String>, Vec<String>) {
        let mut layers: Vec<String> = Vec::new();
        let mut latents: Vec<String> = Vec::new();
        if let Some(m) = &self.dce {
            layers.push("dce".into());
            if m.meta().calibration.is_some() {
                layers.push(CONSERVATIVE_LAYER.into());
            }
            latents.push("dce".into());
        }
        if self.vae.is_some() {
            layers.extend(["vae/recon".to_string(), "vae/collision".to_string()]);
            latents.push("vae".into());
        }
        for b in &self.baselines {
            layers.extend([b.name().to_string(), format!("{}/collision", b.name())]);
        }
        (layers, latents)
    }

    /// Every method's reconstruction of the frame `f`, and the models' latents.
    pub fn frame(&mut self, f: &DepthFrame) -> anyhow::Result<Compared> {
        let (robot, method, limits) = (self.robot, self.method, self.limits);
        let at = || format!("{} at log time {} ns", f.topic, f.log_time_ns);
        let (w, h) = (f.image.width, f.image.height);
        let p_of = |recon: &[f32]| -> Vec<f32> {
            let image = DepthImage {
                width: w,
                height: h,
                depth_m: recon
                    .iter()
                    .map(|&d| DepthImage::canonical(d, limits))
                    .collect(),
            };
            collision_image(&image, &f.intrinsics, &robot, method, limits).depth_m
        };

        let mut images: Vec<(String, Vec<f32>, Truth)> = Vec::new();
        let mut codes: Vec<(String, Vec<f32>)> = Vec::new();
        if let Some(m) = &self.dce {
            let e = m
                .encode_one(&f.image)
                .with_context(|| format!("running --model on {}", at()))?;
            images.push((
                "dce".into(),
                resize_nearest(&e.reconstruction_m, m.input_size(), (w, h)),
                Truth::Collision,
            ));
            // A calibrated DCE is also shown with its margins: what a planner would fly on.
            if let Some(c) = &m.meta().calibration {
                images.push((
                    CONSERVATIVE_LAYER.into(),
                    resize_nearest(
                        &c.conservative(
                            &e.reconstruction_m,
                            e.lower_m.as_deref(),
                            m.input_size().0 as usize,
                        )?,
                        m.input_size(),
                        (w, h),
                    ),
                    Truth::Collision,
                ));
            }
            codes.push(("dce".into(), e.mean));
        }
        if let Some(m) = &self.vae {
            let e = m
                .encode_one(&f.image)
                .with_context(|| format!("running --vae on {}", at()))?;
            let recon = resize_nearest(&e.reconstruction_m, m.input_size(), (w, h));
            let p = p_of(&recon);
            images.push(("vae/recon".into(), recon, Truth::Depth));
            images.push(("vae/collision".into(), p, Truth::Collision));
            codes.push(("vae".into(), e.mean));
        }
        if !self.baselines.is_empty() {
            if !self.compressors.iter().any(|(s, _)| *s == (w, h)) {
                let c = self
                    .baselines
                    .iter()
                    .map(|b| Compressor::new(*b, w as usize, h as usize))
                    .collect::<crate::Result<Vec<_>>>()?;
                self.compressors.push(((w, h), c));
            }
            let input = baseline_input(&f.image, limits.max_m);
            for c in self
                .compressors
                .iter()
                .find(|(s, _)| *s == (w, h))
                .map(|(_, c)| c.as_slice())
                .unwrap_or(&[])
            {
                let recon = c
                    .compress(&input, self.latent)
                    .with_context(|| format!("{} on {}", c.baseline(), at()))?;
                let p = p_of(&recon);
                images.push((c.baseline().name().to_string(), recon, Truth::Depth));
                images.push((
                    format!("{}/collision", c.baseline().name()),
                    p,
                    Truth::Collision,
                ));
            }
        }
        Ok(Compared { images, codes })
    }
}
