//! Timing of the convolution layers of the paper network (REFERENCE.md section 1) with these
//! kernels and, for comparison, with candle's own ops. Used by `dce bench` and
//! `cargo bench --bench kernels`; never by tests.

use std::time::Duration;

use candle_core::{CpuStorage, CustomOp1, Device, Layout, Result, Shape, Tensor, Var};

use super::{reference, ConvGeom};
use crate::bench_util::{measure, Timing};

/// One convolution layer of the paper network at 270x480.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LayerSpec {
    pub name: &'static str,
    pub transposed: bool,
    pub in_channels: usize,
    pub out_channels: usize,
    pub kernel: (usize, usize),
    pub stride: (usize, usize),
    pub padding: (usize, usize),
    pub output_padding: (usize, usize),
    /// Input (height, width).
    pub input: (usize, usize),
    /// Whether backprop needs this layer's input gradient (not for the network input).
    pub input_grad: bool,
}

impl LayerSpec {
    fn geom(&self) -> ConvGeom {
        ConvGeom::new(self.stride, self.padding).with_output_padding(self.output_padding)
    }

    /// Output (height, width).
    pub fn output(&self) -> Result<(usize, usize)> {
        if self.transposed {
            self.geom().conv_transpose2d_out(self.input, self.kernel)
        } else {
            self.geom().conv2d_out(self.input, self.kernel)
        }
    }

    /// Multiply-adds of the forward pass of one image.
    pub fn macs(&self) -> Result<u64> {
        let (oh, ow) = self.output()?;
        let k = (self.kernel.0 * self.kernel.1) as u64;
        let (ci, co) = (self.in_channels as u64, self.out_channels as u64);
        Ok(if self.transposed {
            (self.input.0 * self.input.1) as u64 * ci * co * k
        } else {
            (oh * ow) as u64 * ci * co * k
        })
    }
}

/// The nine encoder convolutions and five decoder transposed convolutions of the paper network.
pub fn paper_layers() -> Vec<LayerSpec> {
    let conv = |name, ci, co, k, s, p: (usize, usize), input, input_grad| LayerSpec {
        name,
        transposed: false,
        in_channels: ci,
        out_channels: co,
        kernel: (k, k),
        stride: (s, s),
        padding: p,
        output_padding: (0, 0),
        input,
        input_grad,
    };
    let deconv = |name, ci, co, k, s, p, op, input| LayerSpec {
        name,
        transposed: true,
        in_channels: ci,
        out_channels: co,
        kernel: (k, k),
        stride: (s, s),
        padding: (p, p),
        output_padding: op,
        input,
        input_grad: true,
    };
    vec![
        conv("conv0", 1, 32, 5, 2, (2, 2), (270, 480), false),
        conv("conv0_1", 32, 32, 3, 2, (2, 2), (135, 240), true),
        conv("conv1_0", 32, 32, 5, 2, (1, 1), (69, 121), true),
        conv("conv1_1", 32, 64, 3, 1, (1, 1), (34, 60), true),
        conv("conv0_jump_2", 32, 64, 4, 2, (1, 1), (69, 121), true),
        conv("conv2_0", 64, 64, 5, 2, (2, 2), (34, 60), true),
        conv("conv2_1", 64, 128, 3, 2, (1, 1), (17, 30), true),
        conv("conv1_jump_3", 64, 128, 5, 4, (2, 1), (34, 60), true),
        conv("conv3_0", 128, 128, 5, 2, (0, 0), (9, 15), true),
        deconv("deconv1", 128, 128, 3, 1, 1, (0, 0), (9, 15)),
        deconv("deconv2", 128, 64, 5, 2, 2, (0, 1), (9, 15)),
        deconv("deconv4", 64, 32, 6, 4, 2, (0, 0), (17, 30)),
        deconv("deconv6", 32, 16, 6, 2, 0, (0, 1), (66, 118)),
        deconv("deconv7", 16, 1, 4, 2, 2, (0, 0), (136, 241)),
    ]
}

/// Forward and backward (input gradient where needed, weight and bias gradients) of one layer.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LayerTiming {
    pub forward: Timing,
    pub backward: Timing,
}

/// Which implementation to time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Implementation {
    /// [`super::conv2d`] / [`super::conv_transpose2d`].
    Kernels,
    /// candle's own conv ops ([`super::reference`]).
    Candle,
}

/// Times one layer at `batch` with random inputs; `budget` bounds each of the two measurements.
/// The runs start on rayon's workers, as the network's layers do ([`super::on_workers`]).
pub fn time_layer(
    spec: &LayerSpec,
    batch: usize,
    imp: Implementation,
    runs: usize,
    budget: Duration,
) -> Result<LayerTiming> {
    super::on_workers(|| time_layer_on_workers(spec, batch, imp, runs, budget))
}

fn time_layer_on_workers(
    spec: &LayerSpec,
    batch: usize,
    imp: Implementation,
    runs: usize,
    budget: Duration,
) -> Result<LayerTiming> {
    let dev = Device::Cpu;
    let (h, w) = spec.input;
    let x = Tensor::randn(0f32, 1f32, (batch, spec.in_channels, h, w), &dev)?;
    let x_var = Var::from_tensor(&x)?;
    let wshape = if spec.transposed {
        (
            spec.in_channels,
            spec.out_channels,
            spec.kernel.0,
            spec.kernel.1,
        )
    } else {
        (
            spec.out_channels,
            spec.in_channels,
            spec.kernel.0,
            spec.kernel.1,
        )
    };
    let weight = Var::from_tensor(&(Tensor::randn(0f32, 1f32, wshape, &dev)? * 0.05)?)?;
    let bias = Var::zeros(spec.out_channels, candle_core::DType::F32, &dev)?;
    let input = if spec.input_grad {
        x_var.as_tensor().clone()
    } else {
        x.clone()
    };
    let geom = spec.geom();
    let forward = |x: &Tensor| -> Result<Tensor> {
        match (imp, spec.transposed) {
            (Implementation::Kernels, false) => {
                super::conv2d(x, weight.as_tensor(), Some(bias.as_tensor()), geom)
            }
            (Implementation::Kernels, true) => {
                super::conv_transpose2d(x, weight.as_tensor(), Some(bias.as_tensor()), geom)
            }
            (Implementation::Candle, false) => {
                reference::conv2d(x, weight.as_tensor(), Some(bias.as_tensor()), geom)
            }
            (Implementation::Candle, true) => {
                reference::conv_transpose2d(x, weight.as_tensor(), Some(bias.as_tensor()), geom)
            }
        }
    };
    let mut err = None;
    let fwd = measure(runs, budget, || {
        if let Err(e) = forward(&x) {
            err = Some(e);
        }
    });
    if let Some(e) = err {
        return Err(e);
    }
    // The backward of the layer from a fixed random upstream gradient, as the next layer hands
    // it over in training. Through `sum(y)` the gradient would be a broadcast of ones, which
    // candle materialises element by element on one thread: 15 ms of conv0's 19 at the small
    // preset, none of it the layer's.
    let y = forward(&input)?;
    let upstream = Tensor::randn(0f32, 1f32, y.shape(), &dev)?;
    let loss = y.apply_op1(Upstream(upstream))?;
    let mut err = None;
    let bwd = measure(runs, budget, || match loss.backward() {
        Ok(g) => drop(g),
        Err(e) => err = Some(e),
    });
    if let Some(e) = err {
        return Err(e);
    }
    Ok(LayerTiming {
        forward: fwd,
        backward: bwd,
    })
}

/// A scalar whose gradient with respect to its input is a given tensor: `sum(y * g)`, with `g`
/// handed back as it is (contiguous) by the backward.
struct Upstream(Tensor);

impl CustomOp1 for Upstream {
    fn name(&self) -> &'static str {
        "bench-upstream"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let y = super::storage::slice_of(s, l, self.name())?;
        let dot: f64 = super::storage::with_f32(&self.0, |g| {
            Ok(y.iter()
                .zip(g)
                .map(|(a, b)| (*a as f64) * (*b as f64))
                .sum())
        })?;
        Ok((CpuStorage::F32(vec![dot as f32]), Shape::from(())))
    }

    // The loss is the graph's root: its own gradient is 1.
    fn bwd(&self, _arg: &Tensor, _res: &Tensor, _grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(self.0.clone()))
    }
}

/// The kernels' parts for one layer, in ms (median): forward, input gradient, weight gradient,
/// bias gradient. For finding where a layer's time goes; not part of the reports.
#[doc(hidden)]
pub fn time_parts(spec: &LayerSpec, batch: usize, runs: usize) -> Result<[f64; 4]> {
    use super::conv::{bias_grad, matmul_col2im, patches_matmul, patches_weight_grad};
    use super::im2col::Patch;
    let (h, w) = spec.input;
    let (oh, ow) = spec.output()?;
    let (kh, kw) = spec.kernel;
    let (sh, sw) = spec.stride;
    let (ph, pw) = spec.padding;
    let (ci, co) = (spec.in_channels, spec.out_channels);
    let x: Vec<f32> = (0..batch * ci * h * w)
        .map(|i| ((i * 7919) % 1000) as f32 * 1e-3)
        .collect();
    let y: Vec<f32> = (0..batch * co * oh * ow)
        .map(|i| ((i * 104729) % 1000) as f32 * 1e-3)
        .collect();
    let wt: Vec<f32> = (0..ci * co * kh * kw)
        .map(|i| ((i * 31) % 100) as f32 * 1e-3)
        .collect();
    let budget = Duration::from_secs(2);
    let isa = super::Isa::current();
    let t = |f: &mut dyn FnMut()| measure(runs, budget, f).median_ms;
    Ok(if spec.transposed {
        let p = Patch {
            c: co,
            h: oh,
            w: ow,
            kh,
            kw,
            sh,
            sw,
            ph,
            pw,
            oh: h,
            ow: w,
        };
        [
            t(&mut || drop(matmul_col2im(isa, &p, batch, &x, &wt, ci, None, None))),
            t(&mut || drop(patches_matmul(isa, &p, batch, &y, &wt, ci, None, None))),
            t(&mut || drop(patches_weight_grad(isa, &p, batch, &y, &x, ci))),
            t(&mut || drop(bias_grad(batch, co, oh * ow, &y))),
        ]
    } else {
        let p = Patch {
            c: ci,
            h,
            w,
            kh,
            kw,
            sh,
            sw,
            ph,
            pw,
            oh,
            ow,
        };
        [
            t(&mut || drop(patches_matmul(isa, &p, batch, &x, &wt, co, None, None))),
            t(&mut || drop(matmul_col2im(isa, &p, batch, &y, &wt, co, None, None))),
            t(&mut || drop(patches_weight_grad(isa, &p, batch, &x, &y, co))),
            t(&mut || drop(bias_grad(batch, co, oh * ow, &y))),
        ]
    })
}
