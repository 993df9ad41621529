//! The network itself: forward passes of the encoder and decoder, the loss, the default
//! initialisation, and the preprocessing of depth and collision images into tensors.
//!
//! The maths follows REFERENCE.md section 1 and `reference/dce_torch.py` layer by layer; the
//! convolutions are `crate::kernels` (per-axis stride, padding and output padding).

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};

use super::arch::{Architecture, ConvSpec, DeconvSpec, LinearSpec};
use super::rng::Rng;
use crate::kernels::{self, Activation, ConvGeom};
use crate::{DepthImage, Error, Result};

/// Weights of one network, by the authors' state-dict names.
#[derive(Debug, Clone)]
pub struct Network {
    arch: Architecture,
    params: HashMap<String, Tensor>,
    /// Where set, the encoder's log-variance is bounded softly to (-b, b) as `b * tanh(x / b)`
    /// (a model trained that way records it: `dce.logvar_bound`).
    logvar_bound: Option<f64>,
}

/// What the training loss weighs, besides the network's outputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossWeights {
    /// Weight of the KL term (times latent / pixels): the paper's beta.
    pub beta: f64,
    /// Squared errors of pixels whose prediction is above the target (claims free space that is
    /// not there) count this many times; 1 = the paper's symmetric loss.
    pub over_claim_weight: f64,
}

impl LossWeights {
    /// The paper's loss: symmetric squared error plus `beta`-weighted KL.
    pub fn symmetric(beta: f64) -> Self {
        LossWeights {
            beta,
            over_claim_weight: 1.0,
        }
    }
}

/// The loss of one batch, each a scalar tensor (so the total can be differentiated).
#[derive(Debug, Clone)]
pub struct Loss {
    /// reconstruction + kl * beta * L / (H * W).
    pub total: Tensor,
    /// Mean over images of the masked sum of squared errors.
    pub reconstruction: Tensor,
    /// Mean over images of the KL divergence to N(0, I).
    pub kl: Tensor,
    /// The same per latent dimension, shape (L,): a dimension near 0 carries no information
    /// (a collapsed latent).
    pub kl_per_dim: Tensor,
}

impl Network {
    /// Checks every parameter against the architecture (names, shapes, f32) and builds the network.
    pub fn new(arch: Architecture, params: Vec<(String, Tensor)>) -> Result<Self> {
        let mut map: HashMap<String, Tensor> = params.into_iter().collect();
        let mut checked = HashMap::new();
        for spec in arch.parameters() {
            let t = map
                .remove(&spec.name)
                .ok_or_else(|| Error::Model(format!("tensor {} is missing", spec.name)))?;
            if t.dims() != spec.shape.as_slice() {
                return Err(Error::Model(format!(
                    "tensor {} has shape {:?}, the network (input {}x{}, latent {}) needs {:?}",
                    spec.name,
                    t.dims(),
                    arch.input.1,
                    arch.input.0,
                    arch.latent,
                    spec.shape
                )));
            }
            if t.dtype() != DType::F32 {
                return Err(Error::Model(format!(
                    "tensor {} is {:?}, need f32",
                    spec.name,
                    t.dtype()
                )));
            }
            checked.insert(spec.name, t);
        }
        if let Some(extra) = map.keys().min() {
            return Err(Error::Model(format!(
                "tensor {extra} is not part of this network"
            )));
        }
        Ok(Network {
            arch,
            params: checked,
            logvar_bound: None,
        })
    }

    /// The network with its log-variance bounded softly to (-b, b) (`None`: unbounded).
    pub fn with_logvar_bound(mut self, bound: Option<f64>) -> Result<Self> {
        if let Some(b) = bound {
            if !(b.is_finite() && b > 0.0) {
                return Err(Error::Model(format!(
                    "log-variance bound {b}: need a positive number"
                )));
            }
        }
        self.logvar_bound = bound;
        Ok(self)
    }

    pub fn logvar_bound(&self) -> Option<f64> {
        self.logvar_bound
    }

    /// PyTorch's default initialisation (uniform in +-1/sqrt(fan_in) for weights and biases),
    /// drawn from `seed`.
    pub fn init_params(
        arch: &Architecture,
        seed: u64,
        device: &Device,
    ) -> Result<Vec<(String, Tensor)>> {
        let mut out = Vec::new();
        for (i, spec) in arch.parameters().into_iter().enumerate() {
            let bound = 1.0 / (spec.fan_in as f64).sqrt();
            let mut rng = Rng::derive(seed, "init", &[i as u64]);
            let n: usize = spec.shape.iter().product();
            let values: Vec<f32> = (0..n)
                .map(|_| ((rng.uniform() * 2.0 - 1.0) * bound) as f32)
                .collect();
            out.push((spec.name, Tensor::from_vec(values, spec.shape, device)?));
        }
        Ok(out)
    }

    pub fn arch(&self) -> &Architecture {
        &self.arch
    }

    /// The parameters in state-dict order.
    pub fn params(&self) -> Vec<(String, Tensor)> {
        self.arch
            .parameters()
            .into_iter()
            .filter_map(|s| self.params.get(&s.name).map(|t| (s.name, t.clone())))
            .collect()
    }

    fn param(&self, name: &str) -> Result<&Tensor> {
        self.params
            .get(name)
            .ok_or_else(|| Error::Model(format!("tensor {name} is missing")))
    }

    fn conv(&self, x: &Tensor, c: &ConvSpec) -> Result<Tensor> {
        self.conv_act(x, c, Activation::None)
    }

    /// A convolution with its activation fused in (one pass and one tensor less).
    fn conv_act(&self, x: &Tensor, c: &ConvSpec, act: Activation) -> Result<Tensor> {
        let w = self.param(&format!("encoder.{}.weight", c.name))?;
        let b = self.param(&format!("encoder.{}.bias", c.name))?;
        let [ph, pw] = c.pad;
        // Padding before/after per side inside the kernel: no padded copy of the activation.
        Ok(kernels::conv2d_padded_act(
            x,
            w,
            Some(b),
            (c.stride, c.stride),
            [(ph.before, ph.after), (pw.before, pw.after)],
            act,
        )?)
    }

    fn deconv(&self, x: &Tensor, d: &DeconvSpec, act: Activation) -> Result<Tensor> {
        let w = self.param(&format!("img_decoder.{}.weight", d.name))?;
        let b = self.param(&format!("img_decoder.{}.bias", d.name))?;
        let geom = ConvGeom {
            stride: (d.stride, d.stride),
            padding: (d.padding, d.padding),
            output_padding: d.output_padding,
        };
        Ok(kernels::conv_transpose2d_act(x, w, Some(b), geom, act)?)
    }

    fn linear(&self, x: &Tensor, prefix: &str, l: &LinearSpec, act: Activation) -> Result<Tensor> {
        let w = self.param(&format!("{prefix}.{}.weight", l.name))?;
        let b = self.param(&format!("{prefix}.{}.bias", l.name))?;
        Ok(kernels::linear(x, w, b, act)?)
    }

    /// Encoder: (N, 1, H, W) preprocessed depth -> (mean, log-variance), each (N, L).
    pub fn encode(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        kernels::on_workers(|| self.encode_on_workers(x))
    }

    fn encode_on_workers(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let e = &self.arch.encoder;
        let x0 = self.conv_act(&self.conv(x, &e.conv0)?, &e.conv0_1, Activation::Elu(1.0))?;
        let x1 = kernels::add_elu(
            &self.conv(&self.conv(&x0, &e.conv1_0)?, &e.conv1_1)?,
            &self.conv(&x0, &e.conv0_jump_2)?,
            1.0,
        )?;
        let x2 = kernels::add_elu(
            &self.conv(&self.conv(&x1, &e.conv2_0)?, &e.conv2_1)?,
            &self.conv(&x1, &e.conv1_jump_3)?,
            1.0,
        )?;
        let x3 = self.conv(&x2, &e.conv3_0)?.flatten_from(1)?;
        let h = self.linear(&x3, "encoder", &e.dense0, Activation::Elu(1.0))?;
        let out = self.linear(&h, "encoder", &e.dense1, Activation::None)?;
        let l = self.arch.latent;
        let logvar = out.narrow(1, l, l)?;
        let logvar = match self.logvar_bound {
            // Soft, so no value is ever cut off from its gradient (a hard clamp would strand it).
            Some(b) => ((logvar / b)?.tanh()? * b)?,
            None => logvar,
        };
        Ok((out.narrow(1, 0, l)?, logvar))
    }

    /// Decoder: (N, L) latent -> (N, 1, H, W) logits, cropped to the input size.
    pub fn decode(&self, z: &Tensor) -> Result<Tensor> {
        kernels::on_workers(|| self.decode_on_workers(z))
    }

    fn decode_on_workers(&self, z: &Tensor) -> Result<Tensor> {
        let d = &self.arch.decoder;
        let h = self.linear(z, "img_decoder", &d.dense, Activation::Relu)?;
        let mut x = self
            .linear(&h, "img_decoder", &d.dense1, Activation::None)?
            .reshape((z.dim(0)?, 128, d.grid.0, d.grid.1))?;
        for layer in [&d.deconv1, &d.deconv2, &d.deconv4, &d.deconv6] {
            x = self.deconv(&x, layer, Activation::Relu)?;
        }
        let x = self.deconv(&x, &d.deconv7, Activation::None)?;
        let (h, w) = self.arch.input;
        let (oh, ow) = self.arch.decoder_output();
        if (oh, ow) == (h, w) {
            Ok(x)
        } else {
            Ok(x.narrow(2, 0, h)?.narrow(3, 0, w)?)
        }
    }

    /// The training loss of a batch. `eps` (N, L) is the reparameterisation noise
    /// (z = mean + eps * exp(log_variance / 2)); `None` decodes the mean, as at inference.
    pub fn loss(
        &self,
        x: &Tensor,
        target: &Tensor,
        eps: Option<&Tensor>,
        weights: LossWeights,
    ) -> Result<Loss> {
        let (mean, logvar) = self.encode(x)?;
        let z = match eps {
            Some(eps) => (&mean + (eps * (&logvar * 0.5)?.exp()?)?)?,
            None => mean.clone(),
        };
        let logits = self.decode(&z)?;
        loss_from(&logits, target, &mean, &logvar, weights, &self.arch)
    }
}

/// The loss from the decoder's logits and the encoder's outputs (see [`Network::loss`]).
pub fn loss_from(
    logits: &Tensor,
    target: &Tensor,
    mean: &Tensor,
    logvar: &Tensor,
    weights: LossWeights,
    arch: &Architecture,
) -> Result<Loss> {
    let reconstruction =
        kernels::sigmoid_masked_weighted_sse(logits, target, weights.over_claim_weight)?.mean(0)?;
    let kl_terms = (((logvar - mean.sqr()?)? - logvar.exp()?)? + 1.0)?;
    let kl = (kl_terms.sum(1)?.mean(0)? * -0.5)?;
    let kl_per_dim = (kl_terms.detach().mean(0)? * -0.5)?;
    let (h, w) = arch.input;
    let weight = weights.beta * arch.latent as f64 / (h * w) as f64;
    let total = (&reconstruction + (&kl * weight)?)?;
    Ok(Loss {
        total,
        reconstruction,
        kl,
        kl_per_dim,
    })
}

/// Network input from a depth image already at the network's size: depth clipped to
/// `max_range_m` and divided by it; no return = 1; invalid = -1.
pub fn input_values(image: &DepthImage, max_range_m: f32) -> Vec<f32> {
    image
        .depth_m
        .iter()
        .map(|&d| {
            if d == f32::INFINITY {
                1.0
            } else if d > 0.0 {
                d.min(max_range_m) / max_range_m
            } else {
                -1.0
            }
        })
        .collect()
}

/// Training target from a collision image (DCE) or the depth image itself (VAE), in the
/// canonical depth form: value clipped to `max_range_m` and divided by it; no return = 1;
/// invalid = 0 (ignored by the loss).
pub fn target_values(image: &DepthImage, max_range_m: f32) -> Vec<f32> {
    image
        .depth_m
        .iter()
        .map(|&d| {
            if d == f32::INFINITY {
                1.0
            } else if d > 0.0 {
                d.min(max_range_m) / max_range_m
            } else {
                0.0
            }
        })
        .collect()
}

/// Stacks per-image values (each `height * width`) into an (N, 1, H, W) tensor.
pub fn batch_tensor(
    images: &[Vec<f32>],
    height: usize,
    width: usize,
    device: &Device,
) -> Result<Tensor> {
    let n = images.len();
    let mut flat = Vec::with_capacity(n * height * width);
    for (i, img) in images.iter().enumerate() {
        if img.len() != height * width {
            return Err(Error::Model(format!(
                "image {i} has {} values, the network needs {height}x{width}",
                img.len()
            )));
        }
        flat.extend_from_slice(img);
    }
    Ok(Tensor::from_vec(flat, (n, 1, height, width), device)?)
}

/// Reparameterisation noise for one training step, from the run's seed and the step number.
pub fn step_noise(
    seed: u64,
    step: u64,
    batch: usize,
    latent: usize,
    device: &Device,
) -> Result<Tensor> {
    let mut rng = Rng::derive(seed, "eps", &[step]);
    let values: Vec<f32> = (0..batch * latent).map(|_| rng.normal() as f32).collect();
    Ok(Tensor::from_vec(values, (batch, latent), device)?)
}
