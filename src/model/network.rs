//! The network itself: forward passes of the encoder and decoder, the loss, the default
//! initialisation, and the preprocessing of depth and collision images into tensors.
//!
//! The maths follows REFERENCE.md section 1 and `reference/dce_torch.py` layer by layer; the
//! convolutions are `crate::kernels` (per-axis stride, padding and output padding).

use std::collections::HashMap;

use candle_core::backprop::GradStore;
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
    /// Whether `params` holds a lower-quantile head (checked whole in [`Network::new`]).
    lower_head: bool,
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
        // The lower-quantile head is optional, but whole: all its tensors or none.
        let head = arch.lower_head_parameters();
        let present = head.iter().filter(|s| map.contains_key(&s.name)).count();
        if present > 0 {
            for spec in head {
                let t = map.remove(&spec.name).ok_or_else(|| {
                    Error::Model(format!(
                        "tensor {} of the lower-quantile head is missing (the file has {present} of its 4)",
                        spec.name
                    ))
                })?;
                if t.dims() != spec.shape.as_slice() || t.dtype() != DType::F32 {
                    return Err(Error::Model(format!(
                        "tensor {} is {:?} {:?}, the lower-quantile head needs f32 {:?}",
                        spec.name,
                        t.dtype(),
                        t.dims(),
                        spec.shape
                    )));
                }
                checked.insert(spec.name, t);
            }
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
            lower_head: present > 0,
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

    /// The parameters in state-dict order, then the lower-quantile head's where there is one.
    pub fn params(&self) -> Vec<(String, Tensor)> {
        let mut specs = self.arch.parameters();
        specs.extend(self.arch.lower_head_parameters());
        specs
            .into_iter()
            .filter_map(|s| self.params.get(&s.name).map(|t| (s.name, t.clone())))
            .collect()
    }

    /// Whether the network has a lower-quantile head ([`Network::decode_with_lower`]).
    pub fn has_lower_head(&self) -> bool {
        self.lower_head
    }

    fn require_lower_head(&self) -> Result<()> {
        if self.lower_head {
            Ok(())
        } else {
            Err(Error::Model(
                "the network has no lower-quantile head to train".into(),
            ))
        }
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
        self.deconv_with(
            x,
            d,
            &format!("img_decoder.{}.weight", d.name),
            &format!("img_decoder.{}.bias", d.name),
            act,
        )
    }

    /// `d`'s geometry with the lower-quantile head's copy of its weights.
    fn deconv_lower(&self, x: &Tensor, d: &DeconvSpec, act: Activation) -> Result<Tensor> {
        self.deconv_with(
            x,
            d,
            &super::arch::lower_head_name(d.name, "weight"),
            &super::arch::lower_head_name(d.name, "bias"),
            act,
        )
    }

    fn deconv_with(
        &self,
        x: &Tensor,
        d: &DeconvSpec,
        weight: &str,
        bias: &str,
        act: Activation,
    ) -> Result<Tensor> {
        let w = self.param(weight)?;
        let b = self.param(bias)?;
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
        let side_by_side = x.dim(0)? < rayon::current_num_threads();
        let (main, jump) = branches(
            side_by_side,
            || self.conv(&self.conv(&x0, &e.conv1_0)?, &e.conv1_1),
            || self.conv(&x0, &e.conv0_jump_2),
        );
        let x1 = kernels::add_elu(&main?, &jump?, 1.0)?;
        let (main, jump) = branches(
            side_by_side,
            || self.conv(&self.conv(&x1, &e.conv2_0)?, &e.conv2_1),
            || self.conv(&x1, &e.conv1_jump_3),
        );
        let x2 = kernels::add_elu(&main?, &jump?, 1.0)?;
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
        self.mean_head(&self.decoder_trunk(z)?)
    }

    /// The mean's last two layers, on the trunk's output.
    fn mean_head(&self, trunk: &Tensor) -> Result<Tensor> {
        let d = &self.arch.decoder;
        let x = self.deconv(trunk, &d.deconv6, Activation::Relu)?;
        self.crop(self.deconv(&x, &d.deconv7, Activation::None)?)
    }

    /// The decoder up to `deconv4` (what the mean's last two layers and the lower-quantile
    /// head both read).
    fn decoder_trunk(&self, z: &Tensor) -> Result<Tensor> {
        let d = &self.arch.decoder;
        let h = self.linear(z, "img_decoder", &d.dense, Activation::Relu)?;
        let mut x = self
            .linear(&h, "img_decoder", &d.dense1, Activation::None)?
            .reshape((z.dim(0)?, 128, d.grid.0, d.grid.1))?;
        for layer in [&d.deconv1, &d.deconv2, &d.deconv4] {
            x = self.deconv(&x, layer, Activation::Relu)?;
        }
        Ok(x)
    }

    fn lower_head(&self, trunk: &Tensor) -> Result<Tensor> {
        let d = &self.arch.decoder;
        let x = self.deconv_lower(trunk, &d.deconv6, Activation::Relu)?;
        self.crop(self.deconv_lower(&x, &d.deconv7, Activation::None)?)
    }

    /// The decoder's output cropped to the input size.
    fn crop(&self, x: Tensor) -> Result<Tensor> {
        let (h, w) = self.arch.input;
        let (oh, ow) = self.arch.decoder_output();
        if (oh, ow) == (h, w) {
            Ok(x)
        } else {
            Ok(x.narrow(2, 0, h)?.narrow(3, 0, w)?)
        }
    }

    /// Decoder: (N, L) latent -> the mean's logits and, where the network has a lower-quantile
    /// head, the head's logits (each (N, 1, H, W)); the trunk runs once for both.
    pub fn decode_with_lower(&self, z: &Tensor) -> Result<(Tensor, Option<Tensor>)> {
        kernels::on_workers(|| {
            let trunk = self.decoder_trunk(z)?;
            let lower = if self.has_lower_head() {
                Some(self.lower_head(&trunk)?)
            } else {
                None
            };
            Ok((self.mean_head(&trunk)?, lower))
        })
    }

    /// One training step of the lower-quantile head: the pinball loss at quantile `tau` of
    /// its output against the targets, and its gradients. The encoder and the decoder's trunk
    /// run as at inference (z = mean) and are cut from the graph: the head learns where the
    /// model it sits on is unsure, without changing what that model says.
    pub fn lower_loss_and_gradients(
        &self,
        x: &Tensor,
        target: &Tensor,
        tau: f64,
    ) -> Result<(LossValues, GradStore)> {
        let loss = self.lower_loss(x, target, tau)?;
        let value = loss.to_scalar::<f32>()? as f64;
        let values = LossValues {
            total: value,
            reconstruction: value,
            kl: 0.0,
        };
        Ok((values, loss.backward()?))
    }

    /// The lower-quantile head's pinball loss of a batch (mean over images of the sum over valid
    /// pixels), as [`Network::lower_loss_and_gradients`] trains it.
    pub fn lower_loss(&self, x: &Tensor, target: &Tensor, tau: f64) -> Result<Tensor> {
        self.require_lower_head()?;
        kernels::on_workers(|| {
            let (mean, _) = self.encode_on_workers(x)?;
            let trunk = self.decoder_trunk(&mean.detach())?.detach();
            let logits = self.lower_head(&trunk)?;
            pinball_loss(&logits, target, tau)
        })
    }

    /// The mean's training loss and the lower-quantile head's pinball loss at `tau` of one
    /// batch, from one pass: both heads read the same trunk, and gradients of their sum reach
    /// every weight (`dce train --lower-quantile TAU --lower-joint`). A head fitted on a frozen
    /// trunk could only read features made for the mean, and did not sort pixels by risk
    /// (docs/models.md); trained together, the shared layers can carry what the head needs.
    pub fn joint_loss(
        &self,
        x: &Tensor,
        target: &Tensor,
        eps: Option<&Tensor>,
        weights: LossWeights,
        tau: f64,
    ) -> Result<(Loss, Tensor)> {
        self.require_lower_head()?;
        kernels::on_workers(|| {
            let (mean, logvar) = self.encode_on_workers(x)?;
            let trunk = self.decoder_trunk(&sample(&mean, &logvar, eps)?)?;
            let lower = self.lower_head(&trunk)?;
            let logits = self.mean_head(&trunk)?;
            let loss = loss_from(&logits, target, &mean, &logvar, weights, &self.arch)?;
            Ok((loss, pinball_loss(&lower, target, tau)?))
        })
    }

    /// One joint training step ([`Network::joint_loss`]): the total is the mean's total plus
    /// the pinball loss, the reconstruction and KL are the mean's.
    pub fn joint_loss_and_gradients(
        &self,
        x: &Tensor,
        target: &Tensor,
        eps: Option<&Tensor>,
        weights: LossWeights,
        tau: f64,
    ) -> Result<(LossValues, GradStore)> {
        let (loss, pinball) = self.joint_loss(x, target, eps, weights, tau)?;
        let total = (&loss.total + &pinball)?;
        let values = LossValues {
            total: total.to_scalar::<f32>()? as f64,
            reconstruction: loss.reconstruction.to_scalar::<f32>()? as f64,
            kl: loss.kl.to_scalar::<f32>()? as f64,
        };
        Ok((values, total.backward()?))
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
        let logits = self.decode(&sample(&mean, &logvar, eps)?)?;
        loss_from(&logits, target, &mean, &logvar, weights, &self.arch)
    }
}

/// The scalars of a batch's loss (batch means, as [`Loss`] holds them).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossValues {
    pub total: f64,
    pub reconstruction: f64,
    pub kl: f64,
}

impl Network {
    /// One training step's arithmetic: the loss of a batch and the gradients of its total with
    /// respect to the parameters (what the trainer and `dce bench` both time). Call it on
    /// rayon's workers ([`kernels::on_workers`]).
    ///
    /// The whole batch goes through each layer at once: cutting it into two halves whose
    /// passes run side by side on two threads was slower at the small preset (smaller GEMMs,
    /// twice the working set in the caches).
    pub fn loss_and_gradients(
        &self,
        x: &Tensor,
        target: &Tensor,
        eps: Option<&Tensor>,
        weights: LossWeights,
    ) -> Result<(LossValues, GradStore)> {
        let loss = self.loss(x, target, eps, weights)?;
        let values = LossValues {
            total: loss.total.to_scalar::<f32>()? as f64,
            reconstruction: loss.reconstruction.to_scalar::<f32>()? as f64,
            kl: loss.kl.to_scalar::<f32>()? as f64,
        };
        Ok((values, loss.total.backward()?))
    }
}

/// The latent a batch decodes: z = mean + eps * exp(log_variance / 2), or the mean without
/// noise (as at inference).
fn sample(mean: &Tensor, logvar: &Tensor, eps: Option<&Tensor>) -> Result<Tensor> {
    Ok(match eps {
        Some(eps) => (mean + (eps * (logvar * 0.5)?.exp()?)?)?,
        None => mean.clone(),
    })
}

/// A residual block's two branches, side by side when `side_by_side` (`rayon::join`), else one
/// after the other. With fewer images than threads (a robot's batch-1 encode) each layer's own
/// parallel loops leave a core idle at their ends, which the other branch's work fills: the
/// encode ran in 0.89x the time on 2 threads. With a full batch every layer already fills the
/// cores, and two at once only share the caches: training at batch 16 ran at 0.94x the images/s.
fn branches<A: Send, B: Send>(
    side_by_side: bool,
    a: impl FnOnce() -> A + Send,
    b: impl FnOnce() -> B + Send,
) -> (A, B) {
    if side_by_side {
        rayon::join(a, b)
    } else {
        (a(), b())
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

/// Per image, the sum over pixels with `target > 0` of the pinball (quantile) loss at `tau` of
/// `sigmoid(logits)` against the target, then the mean over images. Its minimiser is the
/// `tau` quantile of the target given the input: at a small `tau`, a lower bound.
pub fn pinball_loss(logits: &Tensor, target: &Tensor, tau: f64) -> Result<Tensor> {
    if !(tau > 0.0 && tau < 1.0) {
        return Err(Error::usage(format!(
            "quantile {tau}: need a number strictly between 0 and 1"
        )));
    }
    let target = target.detach();
    let mask = target.gt(0.0)?.to_dtype(logits.dtype())?;
    // d = target - prediction; the loss is d * (tau - [d < 0]), whose slope in the prediction
    // is 1 - tau above the target and -tau below it.
    let d = ((&target - candle_nn::ops::sigmoid(logits)?)? * &mask)?;
    let below = d.lt(0.0)?.to_dtype(logits.dtype())?.detach();
    let slope = ((below * -1.0)? + tau)?;
    let dims: Vec<usize> = (1..logits.rank()).collect();
    Ok((d * slope)?.sum(dims)?.mean(0)?)
}

/// What the network reads where a depth pixel is invalid (a stereo shadow, a dark surface
/// without a time-of-flight return, a speckle hole).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InputHoles {
    /// Filled with the mean of the valid values around the hole (push-pull over a 2x2
    /// pyramid): a hole reads as the surface around it. dce's default since holes of a sensor a
    /// model never saw (time-of-flight dropouts covering 5-12 % of a frame) made `mark` models
    /// collapse to zero free space on the whole frame.
    Fill,
    /// -1, the paper's rule (and that of models trained before dce recorded the rule).
    Mark,
}

impl InputHoles {
    /// The rule of models and checkpoints that do not say.
    pub fn legacy() -> Self {
        InputHoles::Mark
    }

    pub fn name(self) -> &'static str {
        match self {
            InputHoles::Fill => "fill",
            InputHoles::Mark => "mark",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "fill" => Some(InputHoles::Fill),
            "mark" => Some(InputHoles::Mark),
            _ => None,
        }
    }
}

impl std::fmt::Display for InputHoles {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Network input from a depth image already at the network's size: depth clipped to
/// `max_range_m` and divided by it; no return = 1; invalid pixels as `holes` says.
pub fn input_values(image: &DepthImage, max_range_m: f32, holes: InputHoles) -> Vec<f32> {
    let mut values: Vec<f32> = image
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
        .collect();
    if holes == InputHoles::Fill {
        fill_holes(&mut values, image.width as usize, image.height as usize);
    }
    values
}

/// Replaces the holes (negative values) of a `width x height` image by the mean of the valid
/// values of the smallest aligned 2^k x 2^k block around each that has any (push-pull over a
/// 2x2 mean pyramid): small holes get their near neighbours, large ones a wider average.
/// An image with no valid value is left as it is. Linear in the pixels.
pub fn fill_holes(values: &mut [f32], width: usize, height: usize) {
    debug_assert_eq!(values.len(), width * height);
    if !values.iter().any(|&v| v < 0.0) {
        return;
    }
    struct Level {
        width: usize,
        height: usize,
        sum: Vec<f32>,
        weight: Vec<f32>,
    }
    let mut levels = vec![Level {
        width,
        height,
        sum: values.iter().map(|&v| v.max(0.0)).collect(),
        weight: values
            .iter()
            .map(|&v| if v < 0.0 { 0.0 } else { 1.0 })
            .collect(),
    }];
    // Push: sums and counts of valid values over 2x2 blocks, up to one pixel.
    loop {
        let fine = &levels[levels.len() - 1];
        if fine.width <= 1 && fine.height <= 1 {
            break;
        }
        let (w, h) = (fine.width.div_ceil(2), fine.height.div_ceil(2));
        let (mut sum, mut weight) = (vec![0f32; w * h], vec![0f32; w * h]);
        for y in 0..fine.height {
            for x in 0..fine.width {
                let (i, j) = (y * fine.width + x, (y / 2) * w + x / 2);
                sum[j] += fine.sum[i];
                weight[j] += fine.weight[i];
            }
        }
        levels.push(Level {
            width: w,
            height: h,
            sum,
            weight,
        });
    }
    let top = &levels[levels.len() - 1];
    if top.weight[0] == 0.0 {
        return;
    }
    // Pull: each level's mean where it has valid values, its parent's value elsewhere.
    let mut parent = vec![top.sum[0] / top.weight[0]];
    let mut parent_width = 1;
    for level in levels.iter().rev().skip(1) {
        let mut value = vec![0f32; level.width * level.height];
        for y in 0..level.height {
            for x in 0..level.width {
                let i = y * level.width + x;
                value[i] = if level.weight[i] > 0.0 {
                    level.sum[i] / level.weight[i]
                } else {
                    parent[(y / 2) * parent_width + x / 2]
                };
            }
        }
        parent = value;
        parent_width = level.width;
    }
    for (v, filled) in values.iter_mut().zip(parent) {
        if *v < 0.0 {
            *v = filled;
        }
    }
}

/// Training target from a collision image (DCE) or the depth image itself (VAE), in the
/// canonical depth form: value clipped to `max_range_m` and divided by it, times `scale`; no
/// return = `scale`; invalid = 0 (ignored by the loss).
///
/// `scale` is where max range sits on the output sigmoid. At 1 (the paper's) the free space
/// out to max range, a fifth of the pixels of a warehouse aisle, is the sigmoid's asymptote,
/// reached only at an infinite logit where its gradient has died. Below 1 it is a finite logit
/// (0.95: 2.9), and [`unit_metres`] reads the output back, clipped at max range.
pub fn target_values(image: &DepthImage, max_range_m: f32, scale: f32) -> Vec<f32> {
    image
        .depth_m
        .iter()
        .map(|&d| {
            if d == f32::INFINITY {
                scale
            } else if d > 0.0 {
                d.min(max_range_m) / max_range_m * scale
            } else {
                0.0
            }
        })
        .collect()
}

/// A network output on the sigmoid's (0, 1) as metres: the inverse of [`target_values`],
/// clipped at max range.
pub fn unit_metres(p: f32, max_range_m: f32, scale: f32) -> f32 {
    (p / scale).min(1.0) * max_range_m
}

/// Target scales dce trains and reads: (0.5, 1].
pub fn check_target_scale(scale: f32) -> std::result::Result<(), String> {
    if scale > 0.5 && scale <= 1.0 {
        Ok(())
    } else {
        Err(format!(
            "target scale {scale}: need a number above 0.5 and at most 1 (where max range sits on the output sigmoid)"
        ))
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A small network whose lower-quantile head starts as copies of the mean's last layers.
    fn with_head(seed: u64) -> (Architecture, Vec<(String, Tensor)>) {
        let arch = Architecture::derive(48, 64, 8).unwrap();
        let mut params = Network::init_params(&arch, seed, &Device::Cpu).unwrap();
        for layer in ["deconv6", "deconv7"] {
            for what in ["weight", "bias"] {
                let from = format!("img_decoder.{layer}.{what}");
                let t = params
                    .iter()
                    .find(|(n, _)| *n == from)
                    .unwrap()
                    .1
                    .copy()
                    .unwrap();
                params.push((super::super::arch::lower_head_name(layer, what), t));
            }
        }
        (arch, params)
    }

    #[test]
    fn a_lower_head_starts_at_the_mean_and_trains_alone() {
        let (arch, params) = with_head(3);
        let vars: Vec<(String, candle_core::Var)> = params
            .iter()
            .map(|(n, t)| (n.clone(), candle_core::Var::from_tensor(t).unwrap()))
            .collect();
        let net = Network::new(
            arch.clone(),
            vars.iter()
                .map(|(n, v)| (n.clone(), v.as_tensor().clone()))
                .collect(),
        )
        .unwrap();
        assert!(net.has_lower_head());
        let dev = Device::Cpu;
        let x = Tensor::rand(0f32, 1f32, (2, 1, 48, 64), &dev).unwrap();
        let t = Tensor::rand(0.1f32, 0.9f32, (2, 1, 48, 64), &dev).unwrap();
        let (mean, _) = net.encode(&x).unwrap();
        let (m, lower) = net.decode_with_lower(&mean).unwrap();
        let d = (m - lower.unwrap())
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap();
        assert_eq!(d.to_scalar::<f32>().unwrap(), 0.0);
        let (loss, grads) = net.lower_loss_and_gradients(&x, &t, 0.05).unwrap();
        assert!(loss.total.is_finite() && loss.total > 0.0);
        for (name, v) in &vars {
            let has = grads.get(v.as_tensor()).is_some();
            assert_eq!(has, name.contains("_lower."), "{name}: gradient {has}");
        }
        // Without all four head tensors the network is refused, naming the missing one.
        let (arch, mut params) = with_head(3);
        params.retain(|(n, _)| n != "img_decoder.deconv7_lower.bias");
        let e = Network::new(arch, params).unwrap_err().to_string();
        assert!(e.contains("deconv7_lower.bias"), "{e}");
    }

    #[test]
    fn the_pinball_loss_is_least_at_the_quantile() {
        // 100 targets 0.01..1.00: for a constant prediction the loss is least near the 10 %
        // quantile at tau = 0.1, and pixels with target 0 (invalid) do not count.
        let dev = Device::Cpu;
        let mut values: Vec<f32> = (1..=100).map(|i| i as f32 / 100.0).collect();
        values.extend([0.0; 20]);
        let target = Tensor::from_vec(values, (1, 1, 1, 120), &dev).unwrap();
        let best = (1..99)
            .map(|i| i as f64 / 100.0)
            .min_by(|&a, &b| {
                let at = |p: f64| {
                    let logit = (p / (1.0 - p)).ln() as f32;
                    let l = Tensor::full(logit, (1, 1, 1, 120), &dev).unwrap();
                    pinball_loss(&l, &target, 0.1)
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap()
                };
                at(a).total_cmp(&at(b))
            })
            .unwrap();
        assert!((0.09..=0.11).contains(&best), "least at {best}");
        assert!(pinball_loss(&target, &target, 1.0).is_err());
    }

    #[test]
    fn filled_holes_take_the_values_around_them() {
        // A 4x4 image of 0.5 with one hole, and a 2x2 block of holes in a field of 0.25.
        let mut one = vec![0.5f32; 16];
        one[5] = -1.0;
        fill_holes(&mut one, 4, 4);
        assert!(one.iter().all(|&v| (v - 0.5).abs() < 1e-6), "{one:?}");

        let mut block = vec![0.25f32; 64];
        for i in [27, 28, 35, 36] {
            block[i] = -1.0;
        }
        fill_holes(&mut block, 8, 8);
        assert!(block.iter().all(|&v| (v - 0.25).abs() < 1e-6), "{block:?}");
    }

    #[test]
    fn a_target_scale_below_one_puts_max_range_on_a_finite_logit_and_reads_it_back() {
        let image = DepthImage {
            width: 4,
            height: 1,
            depth_m: vec![5.0, f32::INFINITY, 0.0, 12.0],
        };
        assert_eq!(target_values(&image, 10.0, 1.0), vec![0.5, 1.0, 0.0, 1.0]);
        let scaled = target_values(&image, 10.0, 0.95);
        assert_eq!(scaled, vec![0.475, 0.95, 0.0, 0.95]);
        // Read back: the targets give the metres they came from; outputs above the scale are
        // max range, not beyond it.
        let back: Vec<f32> = scaled.iter().map(|&p| unit_metres(p, 10.0, 0.95)).collect();
        assert!(
            (back[0] - 5.0).abs() < 1e-5 && back[1] == 10.0 && back[3] == 10.0,
            "{back:?}"
        );
        assert_eq!(unit_metres(0.99, 10.0, 0.95), 10.0);
        assert_eq!(unit_metres(0.5, 10.0, 1.0), 5.0);
        for bad in [0.5, 0.0, 1.01, f32::NAN] {
            assert!(check_target_scale(bad).is_err(), "{bad}");
        }
        assert!(check_target_scale(0.95).is_ok() && check_target_scale(1.0).is_ok());
    }

    #[test]
    fn a_hole_between_two_surfaces_gets_a_value_between_them() {
        // Left half near (0.1), right half far (0.9), a hole on the border of a 6x2 image.
        let mut v = vec![
            0.1, 0.1, -1.0, -1.0, 0.9, 0.9, 0.1, 0.1, -1.0, -1.0, 0.9, 0.9,
        ];
        fill_holes(&mut v, 6, 2);
        for &x in &v {
            assert!((0.1..=0.9).contains(&x), "{v:?}");
        }
        // The hole fills from the smallest aligned block with valid pixels: columns 0-3.
        assert_eq!(&v[2..4], &[0.1, 0.1]);
        // Valid values are never touched.
        assert_eq!((v[0], v[1], v[4], v[5]), (0.1, 0.1, 0.9, 0.9));
    }

    #[test]
    fn an_image_without_valid_values_stays_as_it_is() {
        let mut v = vec![-1.0f32; 15];
        fill_holes(&mut v, 5, 3);
        assert!(v.iter().all(|&x| x == -1.0));
    }

    #[test]
    fn input_rules_differ_only_at_holes() {
        let image = DepthImage {
            width: 3,
            height: 1,
            depth_m: vec![2.0, 0.0, f32::INFINITY],
        };
        assert_eq!(
            input_values(&image, 10.0, InputHoles::Mark),
            vec![0.2, -1.0, 1.0]
        );
        let filled = input_values(&image, 10.0, InputHoles::Fill);
        assert_eq!((filled[0], filled[2]), (0.2, 1.0));
        // Its 2x1 block holds the valid 2 m pixel.
        assert_eq!(filled[1], 0.2);
        for rule in [InputHoles::Fill, InputHoles::Mark] {
            assert_eq!(InputHoles::parse(rule.name()), Some(rule));
        }
    }
}
