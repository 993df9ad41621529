//! Layer geometry of the network for any input size.
//!
//! The `paper` preset is exactly the authors' layer table for 270x480 (REFERENCE.md section 1).
//! Every other size is derived from the same blocks by fixed rules, so no size is hand-tuned:
//! - every layer keeps the paper's kernel, stride and padding where those give a usable output;
//! - a skip branch (`conv0_jump_2`, `conv1_jump_3`) must land on the size of the main branch it is
//!   added to: per axis it takes the symmetric padding nearest the paper's that does so (if none
//!   does, the asymmetric one nearest it, the extra row/column at the end);
//! - `conv3_0` (kernel 5, no padding) gets the smallest symmetric padding that leaves it one output
//!   row/column when its input is smaller than its kernel;
//! - the decoder starts from the encoder's grid before `conv3_0` (128 x h x w, the `dense1`
//!   reshape) and, per axis, picks output paddings (deconv2, deconv4, deconv6, deconv7, each below
//!   its stride, as PyTorch allows) giving the smallest output at least the input size, preferring
//!   none on deconv4 (as the paper); the output is then cropped to the input (rows/columns at the
//!   end dropped).
//!
//! At 270x480 these rules give the paper's table exactly (tested), including the
//! `conv1_jump_3` padding (2, 1) and the decoder output paddings (0, 1).

use crate::{Error, Result};

/// Zero padding of one axis, before (top/left) and after (bottom/right).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct AxisPad {
    pub before: usize,
    pub after: usize,
}

impl AxisPad {
    pub const fn symmetric(p: usize) -> Self {
        AxisPad {
            before: p,
            after: p,
        }
    }
    pub fn is_symmetric(&self) -> bool {
        self.before == self.after
    }
    pub fn total(&self) -> usize {
        self.before + self.after
    }
}

/// A 2D convolution (PyTorch `Conv2d`, weight `(out, in, k, k)`).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct ConvSpec {
    /// The authors' layer name, e.g. `conv0_jump_2`.
    pub name: &'static str,
    pub in_channels: usize,
    pub out_channels: usize,
    pub kernel: usize,
    pub stride: usize,
    /// Padding of (height, width).
    pub pad: [AxisPad; 2],
    /// Input (height, width).
    pub input: (usize, usize),
    /// Output (height, width).
    pub output: (usize, usize),
}

/// A transposed 2D convolution (PyTorch `ConvTranspose2d`, weight `(in, out, k, k)`).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct DeconvSpec {
    pub name: &'static str,
    pub in_channels: usize,
    pub out_channels: usize,
    pub kernel: usize,
    pub stride: usize,
    /// The same on both axes, as in the paper.
    pub padding: usize,
    /// Output padding of (height, width), each below the stride.
    pub output_padding: (usize, usize),
    pub input: (usize, usize),
    pub output: (usize, usize),
}

/// A fully connected layer (PyTorch `Linear`, weight `(out, in)`).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct LinearSpec {
    pub name: &'static str,
    pub in_features: usize,
    pub out_features: usize,
}

/// The encoder's layers, named as in the authors' state dict (`encoder.<name>`).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct EncoderSpec {
    pub conv0: ConvSpec,
    pub conv0_1: ConvSpec,
    pub conv1_0: ConvSpec,
    pub conv1_1: ConvSpec,
    pub conv0_jump_2: ConvSpec,
    pub conv2_0: ConvSpec,
    pub conv2_1: ConvSpec,
    pub conv1_jump_3: ConvSpec,
    pub conv3_0: ConvSpec,
    pub dense0: LinearSpec,
    pub dense1: LinearSpec,
}

/// The decoder's layers, named as in the authors' state dict (`img_decoder.<name>`).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct DecoderSpec {
    pub dense: LinearSpec,
    pub dense1: LinearSpec,
    /// `dense1`'s output viewed as 128 x grid.0 x grid.1.
    pub grid: (usize, usize),
    pub deconv1: DeconvSpec,
    pub deconv2: DeconvSpec,
    pub deconv4: DeconvSpec,
    pub deconv6: DeconvSpec,
    pub deconv7: DeconvSpec,
}

/// The whole network for one input size and latent size.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Architecture {
    /// Input (height, width); the output is cropped to it.
    pub input: (usize, usize),
    pub latent: usize,
    pub encoder: EncoderSpec,
    pub decoder: DecoderSpec,
}

/// Multiply-adds of one image through the network ([`Architecture::forward_macs`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct MacCount {
    pub encoder: u64,
    pub decoder: u64,
    /// Of the first convolution, whose input (the depth image) needs no gradient.
    pub first_layer: u64,
}

impl MacCount {
    /// FLOPs (2 per multiply-add) of a batch-1 encode: the encoder alone.
    pub fn encode_flops(&self) -> u64 {
        2 * self.encoder
    }

    /// FLOPs of a batch-1 encode and decode.
    pub fn encode_decode_flops(&self) -> u64 {
        2 * (self.encoder + self.decoder)
    }

    /// FLOPs per image of a training step: the forward pass, the weight gradients (as many
    /// multiply-adds again) and the input gradients (again, except the first layer's).
    pub fn train_flops_per_image(&self) -> u64 {
        let forward = self.encoder + self.decoder;
        2 * (3 * forward - self.first_layer)
    }
}

/// Smallest input side accepted: below it the deeper layers see only padding.
pub const MIN_SIDE: usize = 32;

/// Channels of the grid the decoder starts from.
const GRID_CHANNELS: usize = 128;

fn conv_out(n: usize, kernel: usize, stride: usize, pad: AxisPad) -> Option<usize> {
    let padded = n + pad.total();
    (padded >= kernel).then(|| (padded - kernel) / stride + 1)
}

fn deconv_out(
    n: usize,
    kernel: usize,
    stride: usize,
    padding: usize,
    output_padding: usize,
) -> Option<usize> {
    ((n - 1) * stride + kernel + output_padding)
        .checked_sub(2 * padding)
        .filter(|&o| o > 0)
}

fn too_small(input: (usize, usize), layer: &str) -> Error {
    Error::usage(format!(
        "input {}x{} (width x height) is too small for the network (at layer {layer}): \
         use at least {MIN_SIDE}x{MIN_SIDE}",
        input.1, input.0
    ))
}

/// A main-branch convolution: the paper's padding on both axes.
#[allow(clippy::too_many_arguments)]
fn conv(
    name: &'static str,
    in_channels: usize,
    out_channels: usize,
    kernel: usize,
    stride: usize,
    pad: (usize, usize),
    input: (usize, usize),
    net_input: (usize, usize),
) -> Result<ConvSpec> {
    let pad = [AxisPad::symmetric(pad.0), AxisPad::symmetric(pad.1)];
    let oh = conv_out(input.0, kernel, stride, pad[0]).ok_or_else(|| too_small(net_input, name))?;
    let ow = conv_out(input.1, kernel, stride, pad[1]).ok_or_else(|| too_small(net_input, name))?;
    Ok(ConvSpec {
        name,
        in_channels,
        out_channels,
        kernel,
        stride,
        pad,
        input,
        output: (oh, ow),
    })
}

/// Per axis: the padding whose output is `target`, symmetric if possible, nearest the paper's.
fn skip_pad(
    n: usize,
    kernel: usize,
    stride: usize,
    paper_pad: usize,
    target: usize,
) -> Option<AxisPad> {
    let paper_total = 2 * paper_pad;
    (0..=2 * kernel)
        .filter(|&total| {
            conv_out(
                n,
                kernel,
                stride,
                AxisPad {
                    before: total / 2,
                    after: total - total / 2,
                },
            ) == Some(target)
        })
        .min_by_key(|&total| (total % 2, total.abs_diff(paper_total), total))
        .map(|total| AxisPad {
            before: total / 2,
            after: total - total / 2,
        })
}

/// A skip-branch convolution whose output must equal `target`.
#[allow(clippy::too_many_arguments)]
fn skip_conv(
    name: &'static str,
    in_channels: usize,
    out_channels: usize,
    kernel: usize,
    stride: usize,
    paper_pad: (usize, usize),
    input: (usize, usize),
    target: (usize, usize),
    net_input: (usize, usize),
) -> Result<ConvSpec> {
    let ph = skip_pad(input.0, kernel, stride, paper_pad.0, target.0);
    let pw = skip_pad(input.1, kernel, stride, paper_pad.1, target.1);
    let (Some(ph), Some(pw)) = (ph, pw) else {
        return Err(Error::usage(format!(
            "input {}x{} (width x height): skip layer {name} cannot reach its branch's size {}x{}",
            net_input.1, net_input.0, target.1, target.0
        )));
    };
    Ok(ConvSpec {
        name,
        in_channels,
        out_channels,
        kernel,
        stride,
        pad: [ph, pw],
        input,
        output: target,
    })
}

/// Output paddings (op2, op4, op6, op7) of one axis and the decoder's output on it.
fn decoder_output_paddings(grid: usize, target: usize) -> Option<([usize; 4], usize)> {
    // ((overshoot, op4, ops), output)
    type Candidate = ((usize, usize, [usize; 4]), usize);
    let mut best: Option<Candidate> = None;
    for op2 in 0..2 {
        for op4 in 0..4 {
            for op6 in 0..2 {
                for op7 in 0..2 {
                    let n = deconv_out(grid, 3, 1, 1, 0)
                        .and_then(|n| deconv_out(n, 5, 2, 2, op2))
                        .and_then(|n| deconv_out(n, 6, 4, 2, op4))
                        .and_then(|n| deconv_out(n, 6, 2, 0, op6))
                        .and_then(|n| deconv_out(n, 4, 2, 2, op7));
                    let Some(out) = n.filter(|&o| o >= target) else {
                        continue;
                    };
                    let ops = [op2, op4, op6, op7];
                    let key = (out - target, op4, ops);
                    if best.as_ref().is_none_or(|(k, _)| key < *k) {
                        best = Some((key, out));
                    }
                }
            }
        }
    }
    best.map(|((_, _, ops), out)| (ops, out))
}

#[allow(clippy::too_many_arguments)]
fn deconv(
    name: &'static str,
    in_channels: usize,
    out_channels: usize,
    kernel: usize,
    stride: usize,
    padding: usize,
    output_padding: (usize, usize),
    input: (usize, usize),
    net_input: (usize, usize),
) -> Result<DeconvSpec> {
    let oh = deconv_out(input.0, kernel, stride, padding, output_padding.0)
        .ok_or_else(|| too_small(net_input, name))?;
    let ow = deconv_out(input.1, kernel, stride, padding, output_padding.1)
        .ok_or_else(|| too_small(net_input, name))?;
    Ok(DeconvSpec {
        name,
        in_channels,
        out_channels,
        kernel,
        stride,
        padding,
        output_padding,
        input,
        output: (oh, ow),
    })
}

impl Architecture {
    /// The network for an input of `height` x `width` pixels and a latent of `latent` numbers.
    pub fn derive(height: usize, width: usize, latent: usize) -> Result<Self> {
        if latent == 0 || latent > 65536 {
            return Err(Error::usage(format!(
                "latent size {latent}: need 1..=65536"
            )));
        }
        if height > 8192 || width > 8192 {
            return Err(Error::usage(format!(
                "input {width}x{height} (width x height): at most 8192 per side"
            )));
        }
        if height < MIN_SIDE || width < MIN_SIDE {
            return Err(too_small((height, width), "conv0"));
        }
        let net = (height, width);
        let conv0 = conv("conv0", 1, 32, 5, 2, (2, 2), net, net)?;
        let conv0_1 = conv("conv0_1", 32, 32, 3, 2, (2, 2), conv0.output, net)?;
        let conv1_0 = conv("conv1_0", 32, 32, 5, 2, (1, 1), conv0_1.output, net)?;
        let conv1_1 = conv("conv1_1", 32, 64, 3, 1, (1, 1), conv1_0.output, net)?;
        let conv0_jump_2 = skip_conv(
            "conv0_jump_2",
            32,
            64,
            4,
            2,
            (1, 1),
            conv0_1.output,
            conv1_1.output,
            net,
        )?;
        let conv2_0 = conv("conv2_0", 64, 64, 5, 2, (2, 2), conv1_1.output, net)?;
        let conv2_1 = conv("conv2_1", 64, 128, 3, 2, (1, 1), conv2_0.output, net)?;
        let conv1_jump_3 = skip_conv(
            "conv1_jump_3",
            64,
            128,
            5,
            4,
            (2, 1),
            conv1_1.output,
            conv2_1.output,
            net,
        )?;
        let grid = conv2_1.output;
        let pad3 = |n: usize| 5usize.saturating_sub(n).div_ceil(2);
        let conv3_0 = conv(
            "conv3_0",
            128,
            128,
            5,
            2,
            (pad3(grid.0), pad3(grid.1)),
            grid,
            net,
        )?;
        let flat = 128 * conv3_0.output.0 * conv3_0.output.1;
        let encoder = EncoderSpec {
            conv0,
            conv0_1,
            conv1_0,
            conv1_1,
            conv0_jump_2,
            conv2_0,
            conv2_1,
            conv1_jump_3,
            conv3_0,
            dense0: LinearSpec {
                name: "dense0",
                in_features: flat,
                out_features: 512,
            },
            dense1: LinearSpec {
                name: "dense1",
                in_features: 512,
                out_features: 2 * latent,
            },
        };

        let (ops_h, _) =
            decoder_output_paddings(grid.0, height).ok_or_else(|| too_small(net, "deconv7"))?;
        let (ops_w, _) =
            decoder_output_paddings(grid.1, width).ok_or_else(|| too_small(net, "deconv7"))?;
        let op = |i: usize| (ops_h[i], ops_w[i]);
        let deconv1 = deconv("deconv1", 128, 128, 3, 1, 1, (0, 0), grid, net)?;
        let deconv2 = deconv("deconv2", 128, 64, 5, 2, 2, op(0), deconv1.output, net)?;
        let deconv4 = deconv("deconv4", 64, 32, 6, 4, 2, op(1), deconv2.output, net)?;
        let deconv6 = deconv("deconv6", 32, 16, 6, 2, 0, op(2), deconv4.output, net)?;
        let deconv7 = deconv("deconv7", 16, 1, 4, 2, 2, op(3), deconv6.output, net)?;
        let decoder = DecoderSpec {
            dense: LinearSpec {
                name: "dense",
                in_features: latent,
                out_features: 512,
            },
            dense1: LinearSpec {
                name: "dense1",
                in_features: 512,
                out_features: GRID_CHANNELS * grid.0 * grid.1,
            },
            grid,
            deconv1,
            deconv2,
            deconv4,
            deconv6,
            deconv7,
        };
        Ok(Architecture {
            input: net,
            latent,
            encoder,
            decoder,
        })
    }

    /// The encoder's convolutions in state-dict order.
    pub fn encoder_convs(&self) -> [&ConvSpec; 9] {
        let e = &self.encoder;
        [
            &e.conv0,
            &e.conv0_1,
            &e.conv1_0,
            &e.conv1_1,
            &e.conv0_jump_2,
            &e.conv2_0,
            &e.conv2_1,
            &e.conv1_jump_3,
            &e.conv3_0,
        ]
    }

    /// The decoder's transposed convolutions in state-dict order.
    pub fn decoder_deconvs(&self) -> [&DeconvSpec; 5] {
        let d = &self.decoder;
        [&d.deconv1, &d.deconv2, &d.deconv4, &d.deconv6, &d.deconv7]
    }

    /// Every parameter with its shape and PyTorch fan-in, in the authors' state-dict order
    /// (`encoder.conv0.weight`, `encoder.conv0.bias`, ..., `img_decoder.deconv7.bias`).
    pub fn parameters(&self) -> Vec<ParameterSpec> {
        let mut out = Vec::new();
        let mut push = |name: String, shape: Vec<usize>, fan_in: usize| {
            out.push(ParameterSpec {
                name,
                shape,
                fan_in,
            })
        };
        for c in self.encoder_convs() {
            let fan_in = c.in_channels * c.kernel * c.kernel;
            push(
                format!("encoder.{}.weight", c.name),
                vec![c.out_channels, c.in_channels, c.kernel, c.kernel],
                fan_in,
            );
            push(
                format!("encoder.{}.bias", c.name),
                vec![c.out_channels],
                fan_in,
            );
        }
        for l in [&self.encoder.dense0, &self.encoder.dense1] {
            push(
                format!("encoder.{}.weight", l.name),
                vec![l.out_features, l.in_features],
                l.in_features,
            );
            push(
                format!("encoder.{}.bias", l.name),
                vec![l.out_features],
                l.in_features,
            );
        }
        for l in [&self.decoder.dense, &self.decoder.dense1] {
            push(
                format!("img_decoder.{}.weight", l.name),
                vec![l.out_features, l.in_features],
                l.in_features,
            );
            push(
                format!("img_decoder.{}.bias", l.name),
                vec![l.out_features],
                l.in_features,
            );
        }
        for d in self.decoder_deconvs() {
            // PyTorch computes a transposed convolution's fan-in from weight.size(1) = out channels.
            let fan_in = d.out_channels * d.kernel * d.kernel;
            push(
                format!("img_decoder.{}.weight", d.name),
                vec![d.in_channels, d.out_channels, d.kernel, d.kernel],
                fan_in,
            );
            push(
                format!("img_decoder.{}.bias", d.name),
                vec![d.out_channels],
                fan_in,
            );
        }
        out
    }

    /// The bias of the decoder's last layer (whose sigmoid is the output).
    /// The tensors of the lower-quantile head (`dce train --lower-quantile`): a second copy
    /// of the decoder's last two layers, `deconv6` and `deconv7`, reading the same `deconv4`
    /// features as the mean's. Two layers and not one, so the head sees a neighbourhood of
    /// the scene wide enough to know where an edge or a thin obstacle makes the mean unsure.
    pub fn lower_head_parameters(&self) -> Vec<ParameterSpec> {
        let mut out = Vec::new();
        for d in [&self.decoder.deconv6, &self.decoder.deconv7] {
            let fan_in = d.out_channels * d.kernel * d.kernel;
            out.push(ParameterSpec {
                name: lower_head_name(d.name, "weight"),
                shape: vec![d.in_channels, d.out_channels, d.kernel, d.kernel],
                fan_in,
            });
            out.push(ParameterSpec {
                name: lower_head_name(d.name, "bias"),
                shape: vec![d.out_channels],
                fan_in,
            });
        }
        out
    }

    pub fn output_bias_name(&self) -> String {
        format!("img_decoder.{}.bias", self.decoder.deconv7.name)
    }

    /// Multiply-adds of one image through the network's convolutions and dense layers (the
    /// element-wise work, a few per cent, is left out).
    pub fn forward_macs(&self) -> MacCount {
        let conv = |c: &ConvSpec| {
            (c.output.0 * c.output.1 * c.out_channels * c.in_channels * c.kernel * c.kernel) as u64
        };
        // Each input pixel of a transposed convolution scatters kernel x kernel x out channels.
        let deconv = |d: &DeconvSpec| {
            (d.input.0 * d.input.1 * d.in_channels * d.out_channels * d.kernel * d.kernel) as u64
        };
        let dense = |l: &LinearSpec| (l.in_features * l.out_features) as u64;
        let (e, d) = (&self.encoder, &self.decoder);
        MacCount {
            encoder: self.encoder_convs().into_iter().map(conv).sum::<u64>()
                + dense(&e.dense0)
                + dense(&e.dense1),
            decoder: self.decoder_deconvs().into_iter().map(deconv).sum::<u64>()
                + dense(&d.dense)
                + dense(&d.dense1),
            first_layer: conv(&e.conv0),
        }
    }

    /// Number of trainable numbers.
    pub fn parameter_count(&self) -> usize {
        self.parameters()
            .iter()
            .map(|p| p.shape.iter().product::<usize>())
            .sum()
    }

    /// The decoder's output (height, width) before cropping to the input.
    pub fn decoder_output(&self) -> (usize, usize) {
        self.decoder.deconv7.output
    }
}

/// One parameter tensor of the network.
/// The state-dict name of a lower-quantile head tensor copying decoder layer `layer`
/// (`img_decoder.deconv6_lower.weight`, ...).
pub fn lower_head_name(layer: &str, what: &str) -> String {
    format!("img_decoder.{layer}_lower.{what}")
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParameterSpec {
    /// The authors' state-dict name.
    pub name: String,
    pub shape: Vec<usize>,
    /// PyTorch's fan-in for its default initialisation.
    pub fan_in: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn multiply_adds_are_the_layer_tables_plus_the_dense_layers() {
        let a = Architecture::derive(270, 480, 32).unwrap();
        let m = a.forward_macs();
        // conv0: 1 -> 32 channels, 5x5, onto 135 x 240.
        assert_eq!(m.first_layer, 135 * 240 * 32 * 25);
        // The benchmark's per-layer table (an independent list of the paper's 14 layers).
        let table: u64 = crate::kernels::bench::paper_layers()
            .iter()
            .map(|l| l.macs().unwrap())
            .sum();
        let dense = |l: &LinearSpec| (l.in_features * l.out_features) as u64;
        let dense_all = dense(&a.encoder.dense0)
            + dense(&a.encoder.dense1)
            + dense(&a.decoder.dense)
            + dense(&a.decoder.dense1);
        assert_eq!(m.encoder + m.decoder, table + dense_all);
        assert_eq!(m.encode_flops(), 2 * m.encoder);
        assert_eq!(
            m.train_flops_per_image(),
            6 * (m.encoder + m.decoder) - 2 * m.first_layer
        );
    }

    #[test]
    fn paper_size_is_the_authors_table() {
        let a = Architecture::derive(270, 480, 32).unwrap();
        let e = &a.encoder;
        assert_eq!(e.conv0.output, (135, 240));
        assert_eq!(e.conv0_1.output, (69, 121));
        assert_eq!(e.conv1_0.output, (34, 60));
        assert_eq!(e.conv1_1.output, (34, 60));
        assert_eq!(e.conv0_jump_2.pad, [AxisPad::symmetric(1); 2]);
        assert_eq!(e.conv2_0.output, (17, 30));
        assert_eq!(e.conv2_1.output, (9, 15));
        assert_eq!(
            e.conv1_jump_3.pad,
            [AxisPad::symmetric(2), AxisPad::symmetric(1)]
        );
        assert_eq!(e.conv3_0.pad, [AxisPad::symmetric(0); 2]);
        assert_eq!(e.conv3_0.output, (3, 6));
        assert_eq!(e.dense0.in_features, 2304);
        let d = &a.decoder;
        assert_eq!(d.grid, (9, 15));
        assert_eq!(d.dense1.out_features, 17280);
        assert_eq!(d.deconv2.output_padding, (0, 1));
        assert_eq!(d.deconv2.output, (17, 30));
        assert_eq!(d.deconv4.output_padding, (0, 0));
        assert_eq!(d.deconv4.output, (66, 118));
        assert_eq!(d.deconv6.output_padding, (0, 1));
        assert_eq!(d.deconv6.output, (136, 241));
        assert_eq!(d.deconv7.output_padding, (0, 0));
        assert_eq!(a.decoder_output(), (270, 480));
        // "About 11.4M parameters for L = 32."
        let n = a.parameter_count();
        assert!((11_300_000..11_500_000).contains(&n), "{n}");
    }

    #[test]
    fn small_preset_is_derived() {
        let a = Architecture::derive(135, 240, 64).unwrap();
        assert_eq!(a.encoder.conv2_1.output, (5, 8));
        // The paper's (2, 1) padding would give width 7 here: the skip branch adapts.
        assert_eq!(a.encoder.conv1_jump_3.output, (5, 8));
        assert_eq!(a.encoder.conv1_jump_3.pad[1], AxisPad::symmetric(2));
        assert_eq!(a.encoder.conv3_0.output, (1, 2));
        assert_eq!(a.decoder.grid, (5, 8));
        let out = a.decoder_output();
        assert!(out.0 >= 135 && out.1 >= 240, "{out:?}");
    }

    #[test]
    fn every_size_from_32_up_derives_and_covers_the_input() {
        for h in (32..700).step_by(7) {
            for w in (32..900).step_by(11) {
                let a = Architecture::derive(h, w, 8).unwrap_or_else(|e| panic!("{w}x{h}: {e}"));
                let out = a.decoder_output();
                assert!(out.0 >= h && out.1 >= w, "{w}x{h}: decoder gives {out:?}");
                assert!(
                    out.0 - h < 32 && out.1 - w < 32,
                    "{w}x{h}: decoder gives {out:?}"
                );
                assert_eq!(a.encoder.conv0_jump_2.output, a.encoder.conv1_1.output);
                assert_eq!(a.encoder.conv1_jump_3.output, a.encoder.conv2_1.output);
            }
        }
    }

    #[test]
    fn tiny_inputs_are_a_clear_error() {
        let e = Architecture::derive(8, 8, 8).unwrap_err().to_string();
        assert!(e.contains("too small"), "{e}");
        assert!(Architecture::derive(270, 480, 0).is_err());
    }
}
