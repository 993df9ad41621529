//! Element-wise work of the network as multi-threaded custom ops with one-pass backward:
//! candle's own CPU element-wise ops run on one thread, and its ELU backward takes about eight
//! passes over the tensor. Results equal candle's `elu`, `relu`, `a + b` then `elu`, and the
//! masked squared error of a sigmoid.

use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use std::mem::MaybeUninit;

use super::storage::{par_new, slice_of as slice};

const CHUNK: usize = 1 << 15;

/// Runs `f` on the f32 contents of `t` (made contiguous first when needed).
fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (s, l) = t.storage_and_layout();
    let candle_core::Storage::Cpu(cpu) = &*s else {
        bail!("kernels: CPU tensor expected")
    };
    f(slice(cpu, l, "kernels")?)
}

fn map1(x: &[f32], f: impl Fn(f32) -> f32 + Sync + Send) -> Vec<f32> {
    par_new(x.len(), CHUNK, |start, o| {
        for (o, &x) in o.iter_mut().zip(&x[start..]) {
            *o = MaybeUninit::new(f(x));
        }
    })
}

fn map2(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32 + Sync + Send) -> Vec<f32> {
    assert_eq!(a.len(), b.len());
    par_new(a.len(), CHUNK, |start, o| {
        for ((o, &a), &b) in o.iter_mut().zip(&a[start..]).zip(&b[start..]) {
            *o = MaybeUninit::new(f(a, b));
        }
    })
}

fn is_fast(t: &Tensor) -> bool {
    super::keep_freed_memory();
    t.device().is_cpu() && t.dtype() == candle_core::DType::F32
}

/// `exp(x) - 1` for `x <= 0`, within a few ulp of libm's `expm1f`, in straight-line arithmetic
/// that the compiler vectorises (libm's scalar call was ~6 % of a batch-1 encode).
///
/// `x = n ln2 + r` with `|r| <= ln2 / 2`; `expm1(x) = 2^n expm1(r) + (2^n - 1)`: for n = 0 that is
/// the polynomial alone (no cancellation near 0), for n < 0 the second term is at most -1/2, so
/// nothing cancels either. Below -80 the result is -1 in f32 (e^-80 is far below half an ulp of
/// 1); clamping there rather than at f32's normal limit (-87) keeps 2^n expm1(r) out of the
/// subnormals, which some CPUs compute slowly;
/// positive `x` is taken as 0 (callers select `x` there); NaN stays NaN (a training run must see
/// it, so no `max`/`min`, which would drop it).
#[inline(always)]
pub(crate) fn exp_m1_nonpositive(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // 1.5 * 2^23: adding and subtracting it rounds to the nearest integer (SSE2 has no round).
    const ROUND: f32 = 12_582_912.0;
    #[allow(clippy::manual_clamp)] // clamp would turn NaN into a bound
    let x = if x > 0.0 {
        0.0
    } else if x < -80.0 {
        -80.0
    } else {
        x
    };
    let shifted = x * std::f32::consts::LOG2_E + ROUND;
    let n = shifted - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    // expm1(r) by its Taylor series to r^8 (|r| <= 0.347: truncation below 2e-9).
    let p = 1.0 / 40320.0;
    let p = p * r + 1.0 / 5040.0;
    let p = p * r + 1.0 / 720.0;
    let p = p * r + 1.0 / 120.0;
    let p = p * r + 1.0 / 24.0;
    let p = p * r + 1.0 / 6.0;
    let p = p * r + 0.5;
    let em1_r = (p * r) * r + r;
    // 2^n from the integer n that `shifted` holds in its low mantissa bits (n in [-126, 0]):
    // an `as i32` conversion saturates, and that kept this function from vectorising (3x
    // slower). For NaN the exponent is garbage, but em1_r is NaN, and so is the result.
    let n_bits = shifted.to_bits().wrapping_sub(ROUND.to_bits());
    let two_n = f32::from_bits(n_bits.wrapping_add(127) << 23);
    two_n * em1_r + (two_n - 1.0)
}

/// ELU of `x`: `x` above zero, `alpha * (e^x - 1)` below; NaN stays NaN.
#[inline(always)]
pub(crate) fn elu_f(alpha: f32, x: f32) -> f32 {
    std::hint::select_unpredictable(x > 0.0, x, alpha * exp_m1_nonpositive(x))
}

/// An activation, applied element-wise (also fused into the convolutions, see `conv.rs`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Act {
    Elu(f32),
    Relu,
}

impl Act {
    /// One element. Loops should use [`Act::apply`] / the `match` it shows instead: a loop
    /// that matches on the variant per element does not vectorise (ELU ran 5x slower).
    #[inline(always)]
    pub(crate) fn f(self, x: f32) -> f32 {
        match self {
            Act::Elu(alpha) => elu_f(alpha, x),
            Act::Relu => x.max(0.0),
        }
    }

    /// The derivative from the output `y`.
    #[inline]
    fn df(self, y: f32) -> f32 {
        match self {
            Act::Elu(alpha) => {
                if y > 0.0 {
                    1.0
                } else {
                    y + alpha
                }
            }
            Act::Relu => {
                if y > 0.0 {
                    1.0
                } else {
                    0.0
                }
            }
        }
    }

    /// `grad * f'(y)` for the output `res`, as a tensor shaped like it.
    pub(crate) fn grad(self, res: &Tensor, grad: &Tensor) -> Result<Tensor> {
        let v = with_f32(res, |y| {
            with_f32(grad, |g| {
                Ok(match self {
                    Act::Elu(a) => map2(y, g, move |y, g| g * Act::Elu(a).df(y)),
                    Act::Relu => map2(y, g, |y, g| g * Act::Relu.df(y)),
                })
            })
        })?;
        Tensor::from_vec(v, res.shape(), res.device())
    }

    /// The activation of every element of `x`, in place, on this thread (the variant is
    /// matched once, so the loop vectorises).
    pub(crate) fn apply(self, x: &mut [f32]) {
        match self {
            Act::Elu(alpha) => x.iter_mut().for_each(move |v| *v = elu_f(alpha, *v)),
            Act::Relu => x.iter_mut().for_each(|v| *v = Act::Relu.f(*v)),
        }
    }

    /// [`Act::apply`] in parallel.
    pub(crate) fn apply_par(self, x: &mut [f32]) {
        x.par_chunks_mut(CHUNK).for_each(|c| self.apply(c));
    }
}

struct Activation(Act);

impl CustomOp1 for Activation {
    fn name(&self) -> &'static str {
        match self.0 {
            Act::Elu(_) => "dce-elu",
            Act::Relu => "dce-relu",
        }
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let a = self.0;
        Ok((
            CpuStorage::F32(match a {
                Act::Elu(alpha) => map1(slice(s, l, self.name())?, move |x| elu_f(alpha, x)),
                Act::Relu => map1(slice(s, l, self.name())?, |x| Act::Relu.f(x)),
            }),
            l.shape().clone(),
        ))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(self.0.grad(res, grad)?))
    }
}

/// ELU (`alpha * (exp(x) - 1)` below zero), as candle's `Tensor::elu`, multi-threaded.
pub fn elu(x: &Tensor, alpha: f64) -> Result<Tensor> {
    if !is_fast(x) {
        return x.elu(alpha);
    }
    x.contiguous()?
        .apply_op1(Activation(Act::Elu(alpha as f32)))
}

/// ReLU, as candle's `Tensor::relu`, multi-threaded.
pub fn relu(x: &Tensor) -> Result<Tensor> {
    if !is_fast(x) {
        return x.relu();
    }
    x.contiguous()?.apply_op1(Activation(Act::Relu))
}

struct AddElu(f32);

impl CustomOp2 for AddElu {
    fn name(&self) -> &'static str {
        "dce-add-elu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() {
            bail!("add_elu: shapes {:?} and {:?} differ", l1.dims(), l2.dims())
        }
        let alpha = self.0;
        let out = map2(
            slice(s1, l1, "add_elu")?,
            slice(s2, l2, "add_elu")?,
            // `move`: a closure holding `alpha` by reference did not vectorise (5.8x slower).
            move |a, b| elu_f(alpha, a + b),
        );
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        if !a.track_op() && !b.track_op() {
            return Ok((None, None));
        }
        let g = Act::Elu(self.0).grad(res, grad)?;
        Ok((a.track_op().then(|| g.clone()), b.track_op().then_some(g)))
    }
}

/// `elu(a + b)` in one pass (the residual joins of the encoder).
pub fn add_elu(a: &Tensor, b: &Tensor, alpha: f64) -> Result<Tensor> {
    if a.dims() != b.dims() {
        bail!("add_elu: shapes {:?} and {:?} differ", a.dims(), b.dims())
    }
    if !is_fast(a) || !is_fast(b) {
        return (a + b)?.elu(alpha);
    }
    a.contiguous()?
        .apply_op2(&b.contiguous()?, AddElu(alpha as f32))
}

/// `over_weight` multiplies the squared error where the prediction is above the target (claims
/// more free space than there is); 1 is the plain masked sum of squares.
struct MaskedSse {
    over_weight: f32,
}

/// The weight of one pixel's squared error: `over_weight` where `err = prediction - target > 0`.
#[inline]
fn side_weight(err: f32, over_weight: f32) -> f32 {
    if err > 0.0 {
        over_weight
    } else {
        1.0
    }
}

#[inline]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

impl CustomOp2 for MaskedSse {
    fn name(&self) -> &'static str {
        "dce-sigmoid-masked-sse"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() || l1.dims().is_empty() {
            bail!(
                "sigmoid_masked_sse: shapes {:?} and {:?} differ",
                l1.dims(),
                l2.dims()
            )
        }
        let n = l1.dims()[0];
        let (logits, target) = (
            slice(s1, l1, "sigmoid_masked_sse")?,
            slice(s2, l2, "sigmoid_masked_sse")?,
        );
        let per = logits.len().checked_div(n).unwrap_or(0);
        let sums: Vec<f32> = (0..n)
            .into_par_iter()
            .map(|i| {
                let (l, t) = (
                    &logits[i * per..(i + 1) * per],
                    &target[i * per..(i + 1) * per],
                );
                // Chunk sums collected in order, then added in order: the same bits every run
                // (a parallel reduction would depend on how the work was split).
                let partials: Vec<f64> = l
                    .par_chunks(CHUNK)
                    .zip(t.par_chunks(CHUNK))
                    .map(|(l, t)| {
                        let mut s = 0f32;
                        let w = self.over_weight;
                        for (&l, &t) in l.iter().zip(t) {
                            if t > 0.0 {
                                let e = sigmoid(l) - t;
                                s += side_weight(e, w) * e * e;
                            }
                        }
                        s as f64
                    })
                    .collect();
                partials.iter().sum::<f64>() as f32
            })
            .collect();
        Ok((CpuStorage::F32(sums), Shape::from(n)))
    }

    /// The target is detached by [`sigmoid_masked_sse`]: only the logits get a gradient.
    fn bwd(
        &self,
        logits: &Tensor,
        target: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        if !logits.track_op() {
            return Ok((None, None));
        }
        let n = logits.dim(0)?;
        let g = grad.to_vec1::<f32>()?;
        let v = with_f32(logits, |l| {
            with_f32(target, |t| {
                let per = l.len().checked_div(n).unwrap_or(0);
                let out = par_new(l.len(), CHUNK, |start, o| {
                    for (j, o) in o.iter_mut().enumerate() {
                        let i = start + j;
                        let tv = t[i];
                        *o = MaybeUninit::new(if tv > 0.0 {
                            let s = sigmoid(l[i]);
                            let e = s - tv;
                            2.0 * g[i / per] * side_weight(e, self.over_weight) * e * s * (1.0 - s)
                        } else {
                            0.0
                        });
                    }
                });
                Ok(out)
            })
        })?;
        Ok((
            Some(Tensor::from_vec(v, logits.shape(), logits.device())?),
            None,
        ))
    }
}

/// Per image (first axis), the sum over pixels with `target > 0` of `(sigmoid(logits) - target)^2`:
/// the reconstruction term of the loss in one pass, with the gradient for the logits only.
pub fn sigmoid_masked_sse(logits: &Tensor, target: &Tensor) -> Result<Tensor> {
    sigmoid_masked_weighted_sse(logits, target, 1.0)
}

/// [`sigmoid_masked_sse`] with the squared error of each pixel whose prediction is above its
/// target multiplied by `over_weight` (an asymmetric loss that penalises claimed free space that
/// is not there, as NTNU ARL's sdf-nmpc weights its errors).
pub fn sigmoid_masked_weighted_sse(
    logits: &Tensor,
    target: &Tensor,
    over_weight: f64,
) -> Result<Tensor> {
    if !(over_weight.is_finite() && over_weight > 0.0) {
        bail!("sigmoid_masked_sse: over-claim weight {over_weight} must be a positive number")
    }
    if logits.dims() != target.dims() || logits.rank() == 0 {
        bail!(
            "sigmoid_masked_sse: shapes {:?} and {:?} differ",
            logits.dims(),
            target.dims()
        )
    }
    if !is_fast(logits) || !is_fast(target) {
        let mask = target.gt(0.0)?.to_dtype(logits.dtype())?;
        let err = ((candle_nn::ops::sigmoid(logits)? - target.detach())? * mask)?;
        let dims: Vec<usize> = (1..logits.rank()).collect();
        if over_weight == 1.0 {
            return err.sqr()?.sum(dims);
        }
        let over = err.gt(0.0)?.to_dtype(logits.dtype())?.detach();
        let weight = ((over * (over_weight - 1.0))? + 1.0)?;
        return (err.sqr()? * weight)?.sum(dims);
    }
    logits.contiguous()?.apply_op2(
        &target.contiguous()?.detach(),
        MaskedSse {
            over_weight: over_weight as f32,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_m1_matches_libm_on_the_negative_axis() {
        let mut worst = 0f64;
        for i in 0..=2_000_000u32 {
            // Dense near 0 (where expm1 needs relative accuracy), then out to -100.
            let x = -(i as f32 / 2e6).powi(3) * 100.0;
            let want = (x as f64).exp_m1();
            let got = exp_m1_nonpositive(x) as f64;
            let rel = if want == 0.0 {
                got.abs()
            } else {
                ((got - want) / want).abs()
            };
            worst = worst.max(rel);
        }
        assert!(worst < 1e-6, "worst relative error {worst}");
        assert_eq!(exp_m1_nonpositive(0.0), 0.0);
        assert_eq!(exp_m1_nonpositive(-1000.0), -1.0);
        assert_eq!(exp_m1_nonpositive(f32::NEG_INFINITY), -1.0);
        assert!(exp_m1_nonpositive(f32::NAN).is_nan());
        assert!(Act::Elu(1.0).f(f32::NAN).is_nan());
        assert_eq!(Act::Elu(1.0).f(3.5), 3.5);
        assert_eq!(Act::Elu(1.0).f(f32::MAX), f32::MAX);
    }
}
