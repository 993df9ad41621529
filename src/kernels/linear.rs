//! Fully connected layers at small batches (inference): `y = x W^T + b` as a multi-threaded,
//! streaming matrix-vector product.
//!
//! At batch 1 a linear layer is one pass over its weight matrix, so its speed is the memory
//! bandwidth: the decoder's `dense1` holds 35 MB. candle's matmul reads it at ~13 GB/s here
//! (2.7 ms), a plain dot product per weight row on both threads at about twice that. Larger
//! batches reuse each weight row many times and stay with candle's GEMM.

use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::elementwise::Act;
use super::isa::Isa;
use super::storage::slice_of;
use super::Activation;

/// Batches up to this size take the streaming kernel: each block of weight rows is read from
/// memory once and from cache by the other rows of `x`.
pub(crate) const MAX_STREAMING_BATCH: usize = 4;

/// Weight rows per parallel task: a block (at most 256 KiB of weights, at least 16 rows) small
/// enough to stay in L2 while the batch's rows read it, large enough that task overhead vanishes.
fn rows_per_task(o: usize, i: usize) -> usize {
    let by_cache = (256 * 1024 / (4 * i)).max(16);
    let by_threads = o.div_ceil(4 * rayon::current_num_threads()).max(16);
    by_cache.min(by_threads)
}

/// `a . b` in 32 independent lanes (so it vectorises without reassociating a single sum), on
/// the widest vectors the kernels' instruction set allows: the binaries are built for a
/// baseline without FMA, where `f32::mul_add` would be a libm call per element.
fn dot(isa: Isa, a: &[f32], b: &[f32]) -> f32 {
    match isa {
        // SAFETY: isa is supported by this CPU (the callers pass Isa::current()).
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { dot_avx512(a, b) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { dot_avx2(a, b) },
        // aarch64's baseline has fused multiply-add.
        #[cfg(target_arch = "aarch64")]
        Isa::Neon => dot_lanes::<true>(a, b),
        _ => dot_lanes::<false>(a, b),
    }
}

/// # Safety
/// The CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn dot_avx512(a: &[f32], b: &[f32]) -> f32 {
    dot_lanes::<true>(a, b)
}

/// # Safety
/// The CPU has AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
    dot_lanes::<true>(a, b)
}

#[inline(always)]
fn dot_lanes<const FUSED: bool>(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 32];
    let (ac, bc) = (a.chunks_exact(32), b.chunks_exact(32));
    let tail: f32 = ac
        .remainder()
        .iter()
        .zip(bc.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (ca, cb) in ac.zip(bc) {
        for l in 0..32 {
            acc[l] = if FUSED {
                ca[l].mul_add(cb[l], acc[l])
            } else {
                ca[l] * cb[l] + acc[l]
            };
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// `y (n x o) = x (n x i) * w (o x i)^T + b`, then `act`.
pub(crate) fn linear_rows(
    x: &[f32],
    n: usize,
    w: &[f32],
    o: usize,
    b: &[f32],
    act: Option<Act>,
) -> Vec<f32> {
    let i = x.len().checked_div(n).unwrap_or(0);
    assert!(x.len() == n * i && w.len() == o * i && b.len() == o);
    if i == 0 {
        // No inputs: every output is its bias (and there are no weight rows to split).
        let mut y: Vec<f32> = (0..n).flat_map(|_| b.iter().copied()).collect();
        if let Some(a) = act {
            a.apply(&mut y);
        }
        return y;
    }
    let rows = rows_per_task(o, i);
    let isa = Isa::current();
    // Output column blocks of every batch row, computed per task as (block x n), then laid out.
    let blocks: Vec<Vec<f32>> = w
        .par_chunks(rows * i)
        .zip(b.par_chunks(rows))
        .map(|(wb, bb)| {
            let mut part = Vec::with_capacity(n * bb.len());
            for xr in x.chunks_exact(i) {
                part.extend(
                    wb.chunks_exact(i)
                        .zip(bb)
                        .map(|(wr, &bias)| bias + dot(isa, xr, wr)),
                );
            }
            if let Some(a) = act {
                a.apply(&mut part);
            }
            part
        })
        .collect();
    let mut y = vec![0f32; n * o];
    let mut j0 = 0;
    for part in &blocks {
        let width = part.len() / n;
        for (r, row) in part.chunks_exact(width).enumerate() {
            y[r * o + j0..r * o + j0 + width].copy_from_slice(row);
        }
        j0 += width;
    }
    y
}

/// A linear layer (PyTorch `Linear`: x (N, I), w (O, I), b (O)) with its activation, as a candle
/// custom op; the backward pass uses candle's matmuls.
struct LinearOp {
    act: Option<Act>,
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "dce-linear"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, i) = xl.shape().dims2()?;
        let (o, wi) = wl.shape().dims2()?;
        if wi != i || bl.shape().dims() != [o] {
            bail!(
                "linear: input {:?}, weight {:?} and bias {:?} do not fit",
                xl.dims(),
                wl.dims(),
                bl.dims()
            )
        }
        let y = linear_rows(
            slice_of(xs, xl, "linear input")?,
            n,
            slice_of(ws, wl, "linear weight")?,
            o,
            slice_of(bs, bl, "linear bias")?,
            self.act,
        );
        Ok((CpuStorage::F32(y), Shape::from((n, o))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = match self.act {
            Some(a) => a.grad(res, grad)?,
            None => grad.clone(),
        };
        Ok((Some(g.matmul(w)?), Some(g.t()?.matmul(x)?), Some(g.sum(0)?)))
    }
}

/// `x W^T + b` then `act`: the streaming kernel for small batches on the CPU, candle's matmul
/// otherwise.
pub(crate) fn linear(x: &Tensor, w: &Tensor, b: &Tensor, act: Activation) -> Result<Tensor> {
    let (n, _) = x.dims2()?;
    super::isa_for_op()?;
    if super::fast_path(x, w, Some(b)) && n <= MAX_STREAMING_BATCH {
        return x.contiguous()?.apply_op3(
            &w.contiguous()?,
            &b.contiguous()?,
            LinearOp { act: act.fused() },
        );
    }
    act.apply(x.matmul(&w.t()?)?.broadcast_add(b)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn reference(x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
        x.matmul(&w.t().unwrap()).unwrap().broadcast_add(b).unwrap()
    }

    /// The largest difference relative to the largest value, or absolute where every value is
    /// below 1: a sum's rounding error scales with its terms (of order 1 here), not with a
    /// result that happens to be near 0.
    fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
        let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(1f32, |m, v| m.max(v.abs()));
        a.iter()
            .zip(&b)
            .fold(0f32, |m, (x, y)| m.max((x - y).abs() / scale))
    }

    #[test]
    fn dot_matches_a_plain_sum_on_every_instruction_set() {
        for len in [0usize, 1, 31, 32, 33, 100, 2304] {
            let a: Vec<f32> = (0..len)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) / 50.0)
                .collect();
            let b: Vec<f32> = (0..len)
                .map(|i| ((i * 53 % 97) as f32 - 48.0) / 48.0)
                .collect();
            let want: f64 = a.iter().zip(&b).map(|(x, y)| *x as f64 * *y as f64).sum();
            for isa in Isa::available() {
                let got = dot(isa, &a, &b) as f64;
                assert!(
                    (got - want).abs() <= 1e-5 * (1.0 + len as f64),
                    "{isa} len {len}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn matches_candle_matmul_forward_and_backward() {
        let dev = Device::Cpu;
        // Ragged sizes: inputs not a multiple of the 32 lanes, outputs not of the task block.
        for &(n, i, o) in &[
            (1, 2304, 512),
            (1, 37, 1000),
            (3, 512, 130),
            (4, 1, 7),
            (2, 100, 1),
        ] {
            // Weights scaled like a trained layer's (pre-activations of order 1). With unit
            // weights a 2304-term pre-activation has a spread of ~50, the two summation orders
            // differ by ~1e-4 in it, and where it is that close to 0 ELU's derivative (slope 1
            // below 0) differs by as much; where it is far below 0, the derivative taken from
            // the output (`y + alpha`, as PyTorch's in-place ELU does) keeps only the absolute
            // precision of a number near 1. Either failed 1e-5 in ~3 % of runs.
            // ReLU's derivative jumps at 0, so a pre-activation within rounding of 0 may take
            // either side in the two sums: draw again until none is that close.
            let (x, w, b) = loop {
                let x = Tensor::randn(0f32, 1., (n, i), &dev).unwrap();
                let w = Tensor::randn(0f32, 1. / (i as f32).sqrt(), (o, i), &dev).unwrap();
                let b = Tensor::randn(0f32, 1., o, &dev).unwrap();
                let pre = reference(&x, &w, &b).flatten_all().unwrap();
                if pre.to_vec1::<f32>().unwrap().iter().all(|v| v.abs() > 1e-4) {
                    break (x, w, b);
                }
            };
            let (x, w, b) = (
                Var::from_tensor(&x).unwrap(),
                Var::from_tensor(&w).unwrap(),
                Var::from_tensor(&b).unwrap(),
            );
            for act in [Activation::None, Activation::Relu, Activation::Elu(1.0)] {
                let ours = linear(&x, &w, &b, act).unwrap();
                let want = reference(&x, &w, &b);
                let want = match act {
                    Activation::None => want,
                    Activation::Relu => want.relu().unwrap(),
                    Activation::Elu(a) => want.elu(a).unwrap(),
                };
                assert!(
                    max_rel(&ours, &want) < 1e-5,
                    "forward {n}x{i} -> {o}, {act:?}"
                );
                // Gradients of a weighted sum, so every output element counts differently.
                let mix = Tensor::randn(0f32, 1., (n, o), &dev).unwrap();
                let g_ours = (ours * &mix)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                let g_want = (want * &mix)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                for v in [&x, &w, &b] {
                    let (a, e) = (g_ours.get(v).unwrap(), g_want.get(v).unwrap());
                    assert!(max_rel(a, e) < 1e-5, "gradient {n}x{i} -> {o}, {act:?}");
                }
            }
        }
    }

    #[test]
    fn larger_batches_take_candle_matmul_with_the_same_result() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1., (MAX_STREAMING_BATCH + 3, 300), &dev).unwrap();
        let w = Tensor::randn(0f32, 1., (70, 300), &dev).unwrap();
        let b = Tensor::randn(0f32, 1., 70, &dev).unwrap();
        let small = linear(&x.narrow(0, 0, 2).unwrap(), &w, &b, Activation::None).unwrap();
        let large = linear(&x, &w, &b, Activation::None).unwrap();
        assert!(max_rel(&large.narrow(0, 0, 2).unwrap(), &small) < 1e-5);
        assert!(max_rel(&large, &reference(&x, &w, &b)) < 1e-6);
    }

    #[test]
    fn mismatched_shapes_are_an_error() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((1, 10), candle_core::DType::F32, &dev).unwrap();
        let w = Tensor::zeros((5, 11), candle_core::DType::F32, &dev).unwrap();
        let b = Tensor::zeros(5, candle_core::DType::F32, &dev).unwrap();
        let e = linear(&x, &w, &b, Activation::None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("do not fit"), "{e}");
    }
}
