//! The convolutions written with candle's own ops: the reference the fast kernels are tested
//! against. Padding and cropping are explicit so per-axis stride, padding and output padding
//! work, and candle's conv2d is only ever called with padding 0 on an input cropped to exactly
//! the rows and columns the kernel reaches (its backward sizes the input gradient from the
//! height alone, which breaks when height and width leave different remainders).

use candle_core::{bail, DType, Tensor};

use super::ConvGeom;
use candle_core::Result;

fn check_bias(b: Option<&Tensor>, channels: usize, what: &str) -> Result<()> {
    if let Some(b) = b {
        if b.dims() != [channels] {
            bail!("{what}: bias shape {:?}, expected [{channels}]", b.dims())
        }
    }
    Ok(())
}

fn add_bias(y: Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    match b {
        Some(b) => y.broadcast_add(&b.reshape((1, b.dim(0)?, 1, 1))?),
        None => Ok(y),
    }
}

/// Every `step`-th entry along `dim`, `count` of them (differentiable: index_select).
fn subsample(t: &Tensor, dim: usize, step: usize, count: usize) -> Result<Tensor> {
    if step == 1 {
        return t.narrow(dim, 0, count);
    }
    let idx: Vec<u32> = (0..count).map(|i| (i * step) as u32).collect();
    let idx = Tensor::from_vec(idx, count, t.device())?;
    t.index_select(&idx, dim)
}

/// Inserts `step - 1` zeros between neighbours along `dim` (4D tensors, dim 2 or 3).
fn dilate(t: &Tensor, dim: usize, step: usize) -> Result<Tensor> {
    if step == 1 {
        return Ok(t.clone());
    }
    let n = t.dim(dim)?;
    let mut dims = t.dims().to_vec();
    let spread = t.unsqueeze(dim + 1)?;
    dims.insert(dim + 1, step - 1);
    let zeros = Tensor::zeros(dims, t.dtype(), t.device())?;
    let both = Tensor::cat(&[&spread, &zeros], dim + 1)?;
    let mut flat = t.dims().to_vec();
    flat[dim] = n * step;
    both.reshape(flat)?.narrow(dim, 0, (n - 1) * step + 1)
}

/// conv2d with plain candle ops (see [`super::conv2d`]).
pub fn conv2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, g: ConvGeom) -> Result<Tensor> {
    let (_, c, h, wd) = x.dims4()?;
    let (o, wc, kh, kw) = w.dims4()?;
    if wc != c {
        bail!(
            "conv2d: input has {c} channels, weight {:?} expects {wc}",
            w.dims()
        )
    }
    check_bias(b, o, "conv2d")?;
    if x.dtype() != DType::F32 || w.dtype() != DType::F32 {
        bail!(
            "conv2d: only f32 is supported (got {:?}, {:?})",
            x.dtype(),
            w.dtype()
        )
    }
    let (ho, wo) = g.conv2d_out((h, wd), (kh, kw))?;
    let (sh, sw) = g.stride;
    let xp = x
        .pad_with_zeros(2, g.padding.0, g.padding.0)?
        .pad_with_zeros(3, g.padding.1, g.padding.1)?;
    let xp = xp
        .narrow(2, 0, (ho - 1) * sh + kh)?
        .narrow(3, 0, (wo - 1) * sw + kw)?;
    let y = if sh == sw {
        xp.conv2d(w, 0, sh, 1, 1)?
    } else {
        let dense = xp.conv2d(w, 0, 1, 1, 1)?;
        subsample(&subsample(&dense, 2, sh, ho)?, 3, sw, wo)?
    };
    add_bias(y, b)
}

/// conv_transpose2d with plain candle ops (see [`super::conv_transpose2d`]).
pub fn conv_transpose2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, g: ConvGeom) -> Result<Tensor> {
    let (_, ci, h, wd) = x.dims4()?;
    let (wci, co, kh, kw) = w.dims4()?;
    if wci != ci {
        bail!(
            "conv_transpose2d: input has {ci} channels, weight {:?} expects {wci}",
            w.dims()
        )
    }
    check_bias(b, co, "conv_transpose2d")?;
    if x.dtype() != DType::F32 || w.dtype() != DType::F32 {
        bail!(
            "conv_transpose2d: only f32 is supported (got {:?}, {:?})",
            x.dtype(),
            w.dtype()
        )
    }
    let (ho, wo) = g.conv_transpose2d_out((h, wd), (kh, kw))?;
    let (sh, sw) = g.stride;
    let full = if sh == sw {
        x.conv_transpose2d(w, 0, 0, sh, 1)?
    } else {
        dilate(&dilate(x, 2, sh)?, 3, sw)?.conv_transpose2d(w, 0, 0, 1, 1)?
    };
    // The full output has (h - 1) s + k rows; PyTorch's output starts `padding` rows in and
    // output padding may reach past the end, where nothing contributes (zeros, then the bias).
    let crop = |t: Tensor, dim: usize, pad: usize, out: usize| -> Result<Tensor> {
        let avail = t.dim(dim)? - pad;
        let take = avail.min(out);
        t.narrow(dim, pad, take)?.pad_with_zeros(dim, 0, out - take)
    };
    let y = crop(crop(full, 2, g.padding.0, ho)?, 3, g.padding.1, wo)?;
    add_bias(y, b)
}
