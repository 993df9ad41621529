//! The collision encoder (DCE) and the vanilla VAE: one network, in candle.
//!
//! - [`arch`]: layer geometry for any input size (the `paper` preset is the authors' table).
//! - [`network`]: forward passes, loss, initialisation, preprocessing.
//! - [`io`]: model and checkpoint files (safetensors + dce metadata).
//! - [`pth`]: PyTorch checkpoints of this network (`dce import-weights`).
//! - [`data`]: training data streamed from `dce collide` logs ([`data::TrainingSet`]).
//! - [`augment`], [`train`]: augmentation and the training loop (`dce train`).
//!
//! For other commands (score, view), the entry points are [`Model::load`], [`Model::encode`],
//! [`Model::reconstruct`] (metres at the model's input size), [`resize_nearest`] (back to a
//! frame's size) and [`Model::meta`].

use std::path::Path;

use candle_core::{Device, Tensor};

use crate::{DepthImage, Error, RangeLimits, Result};

pub mod adapt;
pub mod arch;
pub mod augment;
pub mod calibration;
pub mod data;
pub mod io;
pub mod network;
pub mod pair;
pub mod pth;
pub mod rng;
pub mod synth_data;
pub mod train;

pub use arch::Architecture;
pub use calibration::Calibration;
pub use network::{InputHoles, Network};

/// What the network is trained to reconstruct.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelKind {
    /// Depth in, collision image out: the paper's deep collision encoder.
    Dce,
    /// Depth in, depth out: the vanilla VAE baseline with the same layers.
    Vae,
}

impl ModelKind {
    pub fn name(self) -> &'static str {
        match self {
            ModelKind::Dce => "dce",
            ModelKind::Vae => "vae",
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "dce" => Some(ModelKind::Dce),
            "vae" => Some(ModelKind::Vae),
            _ => None,
        }
    }
    /// What the reconstruction is, in words and as a topic suffix.
    pub fn reconstruction_suffix(self) -> &'static str {
        match self {
            ModelKind::Dce => "collision_recon",
            ModelKind::Vae => "depth_recon",
        }
    }
}

impl std::fmt::Display for ModelKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The network's input size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Preset {
    /// 480x270, the paper's layer table.
    Paper,
    /// 240x135 (the authors' simulator renders this), the same blocks with derived shapes.
    Small,
    /// Any other size, derived the same way.
    Custom { width: u32, height: u32 },
}

impl Preset {
    /// (width, height) of the network's input.
    pub fn size(self) -> (u32, u32) {
        match self {
            Preset::Paper => (480, 270),
            Preset::Small => (240, 135),
            Preset::Custom { width, height } => (width, height),
        }
    }
    /// `paper`, `small`, or `WIDTHxHEIGHT`.
    pub fn name(self) -> String {
        match self {
            Preset::Paper => "paper".into(),
            Preset::Small => "small".into(),
            Preset::Custom { width, height } => format!("{width}x{height}"),
        }
    }
    /// Parses `paper`, `small` or `WIDTHxHEIGHT` (e.g. `120x68`); a size equal to a named preset
    /// is that preset.
    pub fn parse(s: &str) -> std::result::Result<Self, String> {
        match s {
            "paper" => return Ok(Preset::Paper),
            "small" => return Ok(Preset::Small),
            _ => {}
        }
        let bad = || format!("preset {s:?}: expected paper, small or WIDTHxHEIGHT (e.g. 120x68)");
        let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
        let (width, height) = (
            w.trim().parse::<u32>().map_err(|_| bad())?,
            h.trim().parse::<u32>().map_err(|_| bad())?,
        );
        Ok(match (width, height) {
            (480, 270) => Preset::Paper,
            (240, 135) => Preset::Small,
            _ => Preset::Custom { width, height },
        })
    }
}

/// What a model file says about its model (the safetensors header).
#[derive(Debug, Clone, PartialEq)]
pub struct ModelMeta {
    pub kind: ModelKind,
    pub preset: Preset,
    pub latent: usize,
    pub input_width: u32,
    pub input_height: u32,
    /// Robot radius the collision images of the training data were made with (DCE); `None` for a
    /// VAE or where unknown.
    pub robot_radius_m: Option<f32>,
    /// How those collision images were made (`exact` or `paper`, from the data's
    /// `dce.collision` records); `None` for a VAE or where the data did not say.
    pub collision_method: Option<String>,
    /// Depth limits of the preprocessing: depth is divided by `max_m`.
    pub limits: RangeLimits,
    /// Fingerprint of the training data (SHA-256 over the logs' ids and split), or where the
    /// weights came from (`imported:<sha256 of the .pth>`).
    pub training_data: String,
    /// The dce version that wrote the file.
    pub dce_version: String,
    /// The soft bound on the encoder's log-variance the model was trained with
    /// (`dce.logvar_bound`; `None`: unbounded).
    pub logvar_bound: Option<f64>,
    /// Free-space margins from `dce calibrate` (`dce.calibration`), used by `--conservative`.
    pub calibration: Option<Calibration>,
    /// What the network reads at invalid depth pixels (`dce.input_holes`; files that do not
    /// say were trained with [`InputHoles::Mark`]).
    pub input_holes: InputHoles,
    /// Where max range sits on the output sigmoid (`dce.target_scale`, 1 in files that do not
    /// say: the paper's): see [`network::target_values`].
    pub target_scale: f32,
}

impl ModelMeta {
    /// The architecture this metadata describes.
    pub fn architecture(&self) -> Result<Architecture> {
        Architecture::derive(
            self.input_height as usize,
            self.input_width as usize,
            self.latent,
        )
    }
}

/// The device to train or infer on: CUDA when built with it and available, else the CPU.
pub fn pick_device(force_cpu: bool) -> Device {
    if force_cpu {
        return Device::Cpu;
    }
    Device::cuda_if_available(0).unwrap_or(Device::Cpu)
}

pub fn device_name(d: &Device) -> String {
    if d.is_cuda() {
        "cuda:0".into()
    } else {
        "cpu".into()
    }
}

/// A loaded model, ready for inference (z = mean).
#[derive(Debug, Clone)]
pub struct Model {
    meta: ModelMeta,
    net: Network,
    device: Device,
    id: String,
}

/// Latent means and log-variances, one vector per image.
pub type Latents = (Vec<Vec<f32>>, Vec<Vec<f32>>);

/// Images run through the network at once inside [`Model`]'s methods (bounds memory).
const INFERENCE_BATCH: usize = 16;

/// Nearest-neighbour resize of a row-major image of `from` (width, height) to `to`, with the
/// same sampling as [`DepthImage::resized_nearest`]: e.g. a reconstruction back to a frame's size.
pub fn resize_nearest(values: &[f32], from: (u32, u32), to: (u32, u32)) -> Vec<f32> {
    let img = DepthImage {
        width: from.0,
        height: from.1,
        depth_m: values.to_vec(),
    };
    img.resized_nearest(to.0, to.1).depth_m
}

impl Model {
    /// Loads a model (or a training checkpoint) on the CPU. Errors name the file and the problem:
    /// not a dce file, metadata missing, a tensor missing or of the wrong shape for the metadata.
    pub fn load(path: &Path) -> Result<Model> {
        Self::load_on(path, &Device::Cpu)
    }

    /// [`Model::load`] onto `device`.
    pub fn load_on(path: &Path, device: &Device) -> Result<Model> {
        let file = io::read(path)?;
        let arch = file
            .meta
            .architecture()
            .map_err(|e| Error::Model(format!("{}: {e}", path.display())))?;
        let params = file
            .network_tensors(&arch)?
            .into_iter()
            .map(|(n, t)| Ok((n, t.to_device(device)?)))
            .collect::<Result<Vec<_>>>()?;
        let net = Network::new(arch, params)
            .and_then(|n| n.with_logvar_bound(file.meta.logvar_bound))
            .map_err(|e| Error::Model(format!("{}: {e}", path.display())))?;
        if let Some(c) = &file.meta.calibration {
            if c.rule.needs_lower_head() && !net.has_lower_head() {
                return Err(Error::Model(format!(
                    "{}: its margins are of the {} rule, which reads a lower-quantile head, and the file has none",
                    path.display(),
                    c.rule
                )));
            }
        }
        Ok(Model {
            meta: file.meta,
            net,
            device: device.clone(),
            id: file.id,
        })
    }

    /// A model from weights in memory (the trainer, tests); `id` is what latents will carry.
    pub fn from_network(meta: ModelMeta, net: Network, device: Device, id: String) -> Model {
        Model {
            meta,
            net,
            device,
            id,
        }
    }

    pub fn meta(&self) -> &ModelMeta {
        &self.meta
    }

    /// Short hash of the model file (12 hex digits), written with every latent.
    pub fn id(&self) -> &str {
        &self.id
    }

    pub fn network(&self) -> &Network {
        &self.net
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// (width, height) the network reads and writes.
    pub fn input_size(&self) -> (u32, u32) {
        (self.meta.input_width, self.meta.input_height)
    }

    /// An error unless the model is of `kind` (`what` says who needs it, e.g. "dce score").
    pub fn require_kind(&self, kind: ModelKind, what: &str) -> Result<()> {
        if self.meta.kind != kind {
            return Err(Error::usage(format!(
                "{what} needs a {kind} model, this one is a {}",
                self.meta.kind
            )));
        }
        Ok(())
    }

    fn input_tensor(&self, images: &[DepthImage]) -> Result<Tensor> {
        let (w, h) = self.input_size();
        let values: Vec<Vec<f32>> = images
            .iter()
            .map(|img| {
                let img = if (img.width, img.height) == (w, h) {
                    std::borrow::Cow::Borrowed(img)
                } else {
                    std::borrow::Cow::Owned(img.resized_nearest(w, h))
                };
                network::input_values(&img, self.meta.limits.max_m, self.meta.input_holes)
            })
            .collect();
        network::batch_tensor(&values, h as usize, w as usize, &self.device)
    }

    /// Latent means and log-variances of depth images (any size: resized to the input size,
    /// nearest, first).
    pub fn encode(&self, images: &[DepthImage]) -> Result<Latents> {
        let mut means = Vec::with_capacity(images.len());
        let mut logvars = Vec::with_capacity(images.len());
        for batch in images.chunks(INFERENCE_BATCH) {
            let (m, lv) = self.net.encode(&self.input_tensor(batch)?)?;
            means.extend(m.to_device(&Device::Cpu)?.to_vec2::<f32>()?);
            logvars.extend(lv.to_device(&Device::Cpu)?.to_vec2::<f32>()?);
        }
        Ok((means, logvars))
    }

    /// Decodes latents (each of the model's latent size) to images in metres at the input size:
    /// collision images for a DCE, depth for a VAE.
    pub fn decode(&self, latents: &[Vec<f32>]) -> Result<Vec<Vec<f32>>> {
        let mut out = Vec::with_capacity(latents.len());
        for batch in latents.chunks(INFERENCE_BATCH) {
            out.extend(self.metres(&self.net.decode(&self.latent_tensor(batch)?)?)?);
        }
        Ok(out)
    }

    /// [`Model::decode`] with the lower-quantile head's image beside each (`None` without a
    /// head): what margins that follow the model's uncertainty are made from.
    pub fn decode_with_lower(&self, latents: &[Vec<f32>]) -> Result<Vec<Decoded>> {
        let mut out = Vec::with_capacity(latents.len());
        for batch in latents.chunks(INFERENCE_BATCH) {
            let (mean, lower) = self.net.decode_with_lower(&self.latent_tensor(batch)?)?;
            let mean = self.metres(&mean)?;
            let mut lower = self.lower_metres(lower, mean.len())?.into_iter();
            out.extend(mean.into_iter().map(|reconstruction_m| Decoded {
                reconstruction_m,
                lower_m: lower.next().flatten(),
            }));
        }
        Ok(out)
    }

    /// The lower-quantile head's images of a batch of `n` in metres, or `n` times `None`
    /// without a head.
    fn lower_metres(&self, logits: Option<Tensor>, n: usize) -> Result<Vec<Option<Vec<f32>>>> {
        Ok(match logits {
            Some(l) => self.metres(&l)?.into_iter().map(Some).collect(),
            None => vec![None; n],
        })
    }

    fn latent_tensor(&self, batch: &[Vec<f32>]) -> Result<Tensor> {
        let l = self.meta.latent;
        let mut flat = Vec::with_capacity(batch.len() * l);
        for z in batch {
            if z.len() != l {
                return Err(Error::usage(format!(
                    "latent of {} numbers, the model's is {l}",
                    z.len()
                )));
            }
            flat.extend_from_slice(z);
        }
        Ok(Tensor::from_vec(flat, (batch.len(), l), &self.device)?)
    }

    fn metres(&self, logits: &Tensor) -> Result<Vec<Vec<f32>>> {
        let probs = candle_nn::ops::sigmoid(logits)?
            .flatten_from(1)?
            .to_device(&Device::Cpu)?;
        let (max, scale) = (self.meta.limits.max_m, self.meta.target_scale);
        Ok(probs
            .to_vec2::<f32>()?
            .into_iter()
            .map(|v| {
                v.into_iter()
                    .map(|p| network::unit_metres(p, max, scale))
                    .collect()
            })
            .collect())
    }

    /// Reconstructions (z = mean) in metres at the input size, row-major: collision images for a
    /// DCE, depth for a VAE. [`resize_nearest`] brings them back to a frame's size.
    pub fn reconstruct(&self, images: &[DepthImage]) -> Result<Vec<Vec<f32>>> {
        Ok(self
            .encode_reconstruct(images)?
            .into_iter()
            .map(|e| e.reconstruction_m)
            .collect())
    }

    /// Latent and reconstruction of one image (what `dce encode` does per frame).
    pub fn encode_one(&self, image: &DepthImage) -> Result<Encoded> {
        let x = self.input_tensor(std::slice::from_ref(image))?;
        let (m, lv) = self.net.encode(&x)?;
        let (mean_logits, lower_logits) = self.net.decode_with_lower(&m)?;
        let reconstruction_m = self.metres(&mean_logits)?.pop().unwrap_or_default();
        let lower_m = self.lower_metres(lower_logits, 1)?.pop().flatten();
        let mean = m.to_device(&Device::Cpu)?.flatten_all()?.to_vec1::<f32>()?;
        let log_variance = lv
            .to_device(&Device::Cpu)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        Ok(Encoded {
            mean,
            log_variance,
            reconstruction_m,
            lower_m,
        })
    }

    /// Latents and reconstructions in one pass.
    pub fn encode_reconstruct(&self, images: &[DepthImage]) -> Result<Vec<Encoded>> {
        let mut out = Vec::with_capacity(images.len());
        for batch in images.chunks(INFERENCE_BATCH) {
            let (m, lv) = self.net.encode(&self.input_tensor(batch)?)?;
            let (mean_logits, lower_logits) = self.net.decode_with_lower(&m)?;
            let recon = self.metres(&mean_logits)?;
            let mut lower = self.lower_metres(lower_logits, recon.len())?.into_iter();
            let m = m.to_device(&Device::Cpu)?.to_vec2::<f32>()?;
            let lv = lv.to_device(&Device::Cpu)?.to_vec2::<f32>()?;
            for ((mean, log_variance), reconstruction_m) in m.into_iter().zip(lv).zip(recon) {
                out.push(Encoded {
                    mean,
                    log_variance,
                    reconstruction_m,
                    lower_m: lower.next().flatten(),
                });
            }
        }
        Ok(out)
    }
}

/// One latent through the decoder: the mean and, where the model has one, the lower-quantile
/// head's image (metres at the input size, row-major).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Decoded {
    pub reconstruction_m: Vec<f32>,
    pub lower_m: Option<Vec<f32>>,
}

/// One image through the model.
#[derive(Debug, Clone, PartialEq)]
pub struct Encoded {
    pub mean: Vec<f32>,
    pub log_variance: Vec<f32>,
    /// Metres at the model's input size, row-major.
    pub reconstruction_m: Vec<f32>,
    /// The lower-quantile head's image (same size and units), where the model has a head:
    /// a per-pixel lower bound on the free distance that is low where the model is unsure.
    pub lower_m: Option<Vec<f32>>,
}
