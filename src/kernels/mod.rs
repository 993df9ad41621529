//! Fast CPU kernels for candle: convolutions with per-axis stride, padding and output padding,
//! forward and backward, and a multi-threaded Adam.
//!
//! CONTRACT (the model builds on these; the kernels helper implements them, first as plain
//! candle ops, then as fast custom ops with the same results):
//! - `pub struct ConvGeom { pub stride: (usize, usize), pub padding: (usize, usize), pub output_padding: (usize, usize) }`
//!   (heights first: (h, w)).
//! - `pub fn conv2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, g: ConvGeom) -> candle_core::Result<Tensor>`
//!   x: (N, C, H, W), w: (O, C, KH, KW), b: (O).
//! - `pub fn conv_transpose2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, g: ConvGeom) -> candle_core::Result<Tensor>`
//!   w: (C_in, C_out, KH, KW) as in PyTorch.
//! - `pub struct Adam` with `new(vars: Vec<(String, candle_core::Var)>, AdamConfig { lr, beta1, beta2, eps, weight_decay })`,
//!   `step(&mut self, grads: &candle_core::backprop::GradStore) -> Result<()>`, and
//!   `state_tensors(&self) -> Vec<(String, Tensor)>` / `load_state(&mut self, map)` so checkpoints
//!   hold the moments and the step count.
//!
//! Shapes follow PyTorch exactly: conv2d gives `(H + 2 p - K) / s + 1` rows (floor), the transposed
//! convolution `(H - 1) s - 2 p + K + output_padding`. Only f32 is supported.

mod adam;
#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
pub mod bench;
mod conv;
mod elementwise;
mod im2col;
mod isa;
mod linear;
mod micro;
#[cfg(target_arch = "aarch64")]
mod neon;
pub mod peak;
pub mod reference;
mod storage;

pub use adam::{Adam, AdamConfig};
pub use elementwise::{add_elu, elu, relu, sigmoid_masked_sse, sigmoid_masked_weighted_sse};
pub use isa::{Isa, IsaError, ENV as ISA_ENV};

/// An activation a convolution can apply to its own output ([`conv2d_padded_act`],
/// [`conv_transpose2d_act`]): the same result as the convolution followed by [`relu`] / [`elu`],
/// with one pass over the output and one tensor in the graph less.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Activation {
    None,
    Relu,
    /// ELU with this alpha.
    Elu(f64),
}

impl Activation {
    fn fused(self) -> Option<elementwise::Act> {
        match self {
            Activation::None => None,
            Activation::Relu => Some(elementwise::Act::Relu),
            Activation::Elu(alpha) => Some(elementwise::Act::Elu(alpha as f32)),
        }
    }

    /// The activation as its own op, for outputs that could not fuse it: [`relu`] / [`elu`],
    /// which are candle's own ops off the CPU.
    fn apply(self, y: Tensor) -> Result<Tensor> {
        match self {
            Activation::None => Ok(y),
            Activation::Relu => relu(&y),
            Activation::Elu(alpha) => elu(&y, alpha),
        }
    }
}

use candle_core::{bail, DType, Result, Tensor};

/// Stride, padding and output padding of a convolution, per axis, heights first: `(h, w)`.
///
/// `output_padding` only applies to transposed convolutions (PyTorch's `output_padding`: extra
/// rows/columns at the bottom/right of the output) and must be smaller than the stride there;
/// conv2d requires it to be zero.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvGeom {
    pub stride: (usize, usize),
    pub padding: (usize, usize),
    pub output_padding: (usize, usize),
}

impl Default for ConvGeom {
    fn default() -> Self {
        ConvGeom {
            stride: (1, 1),
            padding: (0, 0),
            output_padding: (0, 0),
        }
    }
}

impl ConvGeom {
    /// The same stride and padding on both axes, no output padding (PyTorch's `Conv2d(.., s, p)`).
    pub fn square(stride: usize, padding: usize) -> Self {
        ConvGeom {
            stride: (stride, stride),
            padding: (padding, padding),
            output_padding: (0, 0),
        }
    }

    /// Per-axis stride and padding, no output padding.
    pub fn new(stride: (usize, usize), padding: (usize, usize)) -> Self {
        ConvGeom {
            stride,
            padding,
            output_padding: (0, 0),
        }
    }

    /// The same with output padding (transposed convolutions only).
    pub fn with_output_padding(self, output_padding: (usize, usize)) -> Self {
        ConvGeom {
            output_padding,
            ..self
        }
    }

    /// Output (height, width) of conv2d on an `h x w` input with a `kh x kw` kernel.
    pub fn conv2d_out(
        &self,
        (h, w): (usize, usize),
        (kh, kw): (usize, usize),
    ) -> Result<(usize, usize)> {
        if self.stride.0 == 0 || self.stride.1 == 0 {
            bail!("conv2d: stride {:?} must be at least 1", self.stride)
        }
        if self.output_padding != (0, 0) {
            bail!(
                "conv2d: output padding {:?} only applies to transposed convolutions",
                self.output_padding
            )
        }
        let (hp, wp) = (h + 2 * self.padding.0, w + 2 * self.padding.1);
        if hp < kh || wp < kw || kh == 0 || kw == 0 {
            bail!("conv2d: kernel {kh}x{kw} does not fit the padded input {hp}x{wp} (input {h}x{w}, padding {:?})", self.padding)
        }
        Ok(((hp - kh) / self.stride.0 + 1, (wp - kw) / self.stride.1 + 1))
    }

    /// Output (height, width) of conv_transpose2d on an `h x w` input with a `kh x kw` kernel.
    pub fn conv_transpose2d_out(
        &self,
        (h, w): (usize, usize),
        (kh, kw): (usize, usize),
    ) -> Result<(usize, usize)> {
        let (sh, sw) = self.stride;
        let (ph, pw) = self.padding;
        let (oh, ow) = self.output_padding;
        if sh == 0 || sw == 0 {
            bail!(
                "conv_transpose2d: stride {:?} must be at least 1",
                self.stride
            )
        }
        if oh >= sh || ow >= sw {
            bail!(
                "conv_transpose2d: output padding {:?} must be smaller than the stride {:?}",
                self.output_padding,
                self.stride
            )
        }
        if h == 0 || w == 0 || kh == 0 || kw == 0 {
            bail!("conv_transpose2d: empty input {h}x{w} or kernel {kh}x{kw}")
        }
        let full_h = (h - 1) * sh + kh + oh;
        let full_w = (w - 1) * sw + kw + ow;
        if full_h <= 2 * ph || full_w <= 2 * pw {
            bail!("conv_transpose2d: padding {:?} leaves no output for input {h}x{w}, kernel {kh}x{kw}", self.padding)
        }
        Ok((full_h - 2 * ph, full_w - 2 * pw))
    }
}

/// Keeps freed memory in the process for the next tensor (glibc only; once per process).
///
/// glibc hands every block over 32 MiB straight back to the OS when freed (and trims the heap
/// top beyond twice the mmap threshold), so each large activation and gradient of a training
/// step is page-faulted in and zeroed by the kernel again: about a sixth of a step at the paper
/// preset. Serving large blocks from the heap and never trimming it makes the freed buffers of
/// one step the buffers of the next; the process keeps its peak size instead of shrinking.
pub(crate) fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        static ONCE: std::sync::Once = std::sync::Once::new();
        ONCE.call_once(|| {
            use std::ffi::c_int;
            extern "C" {
                fn mallopt(param: c_int, value: c_int) -> c_int;
            }
            const M_TRIM_THRESHOLD: c_int = -1;
            const M_MMAP_MAX: c_int = -4;
            // SAFETY: mallopt only changes glibc's allocation policy; it is thread-safe and the
            // blocks already handed out stay valid. A refused setting (return 0) leaves the
            // default policy, which is merely slower.
            unsafe {
                mallopt(M_MMAP_MAX, 0);
                mallopt(M_TRIM_THRESHOLD, c_int::MAX);
            }
        });
    }
}

/// The variable candle reads, once, for how long its elementwise workers spin between ops.
pub const CANDLE_SPIN_VAR: &str = "CANDLE_BARRIER_POOL_SPIN_LIMIT";

/// Lets candle's elementwise workers sleep as soon as an op is done, unless the user has set
/// [`CANDLE_SPIN_VAR`]. Call at the start of a process, before any thread starts (it sets a
/// variable of the process's environment) and before the first tensor op; `dce`'s `main` does.
///
/// candle runs its elementwise ops on a pool of its own (threads - 1 workers, beside rayon's),
/// whose workers spin 25,000 pauses after every op before they sleep. The convolutions run on
/// rayon's workers, as many as there are cores, so between ops a spinning candle worker takes
/// a core from them: with two threads a training step on the small preset ran 12 % faster
/// without the spin (median of 6 alternating pairs, `docs/performance.md`), and one thread
/// has no candle workers at all.
pub fn no_spinning_candle_workers() {
    if std::env::var_os(CANDLE_SPIN_VAR).is_none() {
        std::env::set_var(CANDLE_SPIN_VAR, "0");
    }
}

/// Runs `f` on one of rayon's worker threads (directly when already on one).
///
/// A parallel loop started from outside the pool hands its work to the workers and puts the
/// calling thread to sleep until they finish: at batch 1 each of a network's ~25 kernels then
/// pays a wake-up of the caller, about 0.5 ms of a 6 ms encode here. Started on a worker, the
/// kernels split their work with the other workers directly and nobody sleeps in between.
pub fn on_workers<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    rayon::scope(|_| f())
}

/// A fully connected layer (PyTorch `F.linear`): x (N, I), w (O, I), b (O), then `act`.
///
/// Small batches on the CPU take a streaming kernel (batch 1 is bound by reading the weights);
/// larger ones candle's matmul.
pub fn linear(x: &Tensor, w: &Tensor, b: &Tensor, act: Activation) -> Result<Tensor> {
    linear::linear(x, w, b, act)
}

/// The kernels' instruction set for an op (a bad `DCE_KERNELS` is this op's error).
fn isa_for_op() -> Result<Isa> {
    Isa::selected().map_err(|e| candle_core::Error::Msg(e.to_string()))
}

fn fast_path(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> bool {
    keep_freed_memory();
    let ok = |t: &Tensor| t.device().is_cpu() && t.dtype() == DType::F32;
    ok(x) && ok(w) && b.is_none_or(ok)
}

fn check_bias(b: Option<&Tensor>, channels: usize, what: &str) -> Result<()> {
    match b {
        Some(b) if b.dims() != [channels] => {
            bail!("{what}: bias shape {:?}, expected [{channels}]", b.dims())
        }
        _ => Ok(()),
    }
}

/// 2D convolution (PyTorch `F.conv2d`): x (N, C, H, W), w (O, C, KH, KW), b (O).
///
/// On the CPU in f32 this is the fast custom op; elsewhere the candle reference.
pub fn conv2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, g: ConvGeom) -> Result<Tensor> {
    if g.output_padding != (0, 0) {
        bail!(
            "conv2d: output padding {:?} only applies to transposed convolutions",
            g.output_padding
        )
    }
    let (ph, pw) = g.padding;
    conv2d_padded(x, w, b, g.stride, [(ph, ph), (pw, pw)])
}

/// conv2d with separate padding before and after on each axis: `pad = [(top, bottom), (left,
/// right)]` (PyTorch: `F.pad(x, (left, right, top, bottom))` then `F.conv2d`), without copying
/// the input.
pub fn conv2d_padded(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: (usize, usize),
    pad: [(usize, usize); 2],
) -> Result<Tensor> {
    conv2d_padded_act(x, w, b, stride, pad, Activation::None)
}

/// [`conv2d_padded`] followed by `act`, in one op.
pub fn conv2d_padded_act(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: (usize, usize),
    pad: [(usize, usize); 2],
    act: Activation,
) -> Result<Tensor> {
    let (_, c, h, wd) = x.dims4()?;
    let (o, wc, kh, kw) = w.dims4()?;
    if wc != c {
        bail!(
            "conv2d: input has {c} channels, weight {:?} expects {wc}",
            w.dims()
        )
    }
    check_bias(b, o, "conv2d")?;
    let [(top, bottom), (left, right)] = pad;
    if stride.0 == 0 || stride.1 == 0 {
        bail!("conv2d: stride {stride:?} must be at least 1")
    }
    let (hp, wp) = (h + top + bottom, wd + left + right);
    if hp < kh || wp < kw || kh == 0 || kw == 0 {
        bail!("conv2d: kernel {kh}x{kw} does not fit the padded input {hp}x{wp} (input {h}x{wd}, padding {pad:?})")
    }
    let (oh, ow) = ((hp - kh) / stride.0 + 1, (wp - kw) / stride.1 + 1);
    let isa = isa_for_op()?;
    if !fast_path(x, w, b) {
        let xp = if top == bottom && left == right {
            x.clone()
        } else {
            x.pad_with_zeros(2, top, bottom)?
                .pad_with_zeros(3, left, right)?
        };
        let (ph, pw) = if top == bottom && left == right {
            (top, left)
        } else {
            (0, 0)
        };
        return act.apply(reference::conv2d(
            &xp,
            w,
            b,
            ConvGeom::new(stride, (ph, pw)),
        )?);
    }
    let patch = im2col::Patch {
        c,
        h,
        w: wd,
        kh,
        kw,
        sh: stride.0,
        sw: stride.1,
        ph: top,
        pw: left,
        oh,
        ow,
    };
    conv::apply(
        conv::ConvOp {
            dir: conv::Direction::Forward,
            patch,
            grid_channels: o,
            act: act.fused(),
            isa,
        },
        x,
        w,
        b,
    )
}

/// 2D transposed convolution (PyTorch `F.conv_transpose2d`): x (N, C_in, H, W),
/// w (C_in, C_out, KH, KW), b (C_out).
///
/// On the CPU in f32 this is the fast custom op; elsewhere the candle reference.
pub fn conv_transpose2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, g: ConvGeom) -> Result<Tensor> {
    conv_transpose2d_act(x, w, b, g, Activation::None)
}

/// [`conv_transpose2d`] followed by `act`, in one op.
pub fn conv_transpose2d_act(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    g: ConvGeom,
    act: Activation,
) -> Result<Tensor> {
    let (_, ci, h, wd) = x.dims4()?;
    let (wci, co, kh, kw) = w.dims4()?;
    if wci != ci {
        bail!(
            "conv_transpose2d: input has {ci} channels, weight {:?} expects {wci}",
            w.dims()
        )
    }
    check_bias(b, co, "conv_transpose2d")?;
    let (oh, ow) = g.conv_transpose2d_out((h, wd), (kh, kw))?;
    let isa = isa_for_op()?;
    if !fast_path(x, w, b) {
        return act.apply(reference::conv_transpose2d(x, w, b, g)?);
    }
    let (sh, sw) = g.stride;
    let (ph, pw) = g.padding;
    let patch = im2col::Patch {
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
        ow: wd,
    };
    conv::apply(
        conv::ConvOp {
            dir: conv::Direction::Transposed,
            patch,
            grid_channels: ci,
            act: act.fused(),
            isa,
        },
        x,
        w,
        b,
    )
}
