//! Reading a custom op's CPU operands: the one place that unwraps candle's storage, shared by
//! the convolution, linear and element-wise ops.

use std::mem::MaybeUninit;

use candle_core::{bail, CpuStorage, Layout, Result, Tensor};
use rayon::prelude::*;

/// The f32 contents of a contiguous CPU operand; `what` names it in the error.
pub(super) fn slice_of<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        bail!("{what}: f32 storage expected")
    };
    let Some((a, b)) = l.contiguous_offsets() else {
        bail!("{what}: contiguous tensor expected")
    };
    Ok(&v[a..b])
}

/// Runs `f` on the f32 contents of the CPU tensor `t` (made contiguous first when needed).
pub(super) fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (s, l) = t.storage_and_layout();
    let candle_core::Storage::Cpu(cpu) = &*s else {
        bail!("kernels: CPU tensor expected")
    };
    f(slice_of(cpu, l, "kernels")?)
}

/// `len` floats written by `fill(start, part)` for consecutive parts of `chunk` floats (part
/// `i` starts at float `start = i * chunk`), on rayon's threads. `fill` must write every float
/// of its part. No serial zeroing pass first: `vec![0.0; len]` is a memset on one thread
/// (glibc's calloc of reused memory), about as long as the parallel pass that follows it.
pub(super) fn par_new(
    len: usize,
    chunk: usize,
    fill: impl Fn(usize, &mut [MaybeUninit<f32>]) + Sync + Send,
) -> Vec<f32> {
    let chunk = chunk.max(1);
    let mut v: Vec<MaybeUninit<f32>> = Vec::with_capacity(len);
    // SAFETY: MaybeUninit needs no initialisation; the capacity is len.
    unsafe { v.set_len(len) };
    v.par_chunks_mut(chunk)
        .enumerate()
        .for_each(|(i, part)| fill(i * chunk, part));
    let mut v = std::mem::ManuallyDrop::new(v);
    // SAFETY: the same allocation, length and capacity; f32 and MaybeUninit<f32> share a
    // layout; the parts cover every float and `fill` wrote each (its contract).
    unsafe { Vec::from_raw_parts(v.as_mut_ptr() as *mut f32, v.len(), v.capacity()) }
}

/// `len` zeros, written on rayon's threads (see [`par_new`]).
pub(super) fn par_zeros(len: usize) -> Vec<f32> {
    par_new(len, 1 << 15, |_, part| part.fill(MaybeUninit::new(0.0)))
}
