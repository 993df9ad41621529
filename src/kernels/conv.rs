//! The convolutions as candle custom ops on the CPU: im2col / col2im + GEMM, parallel over
//! images and tiles of the output grid, per-axis stride and padding without copies, and
//! gradients only for the inputs that need one.
//!
//! Three primitives cover both convolutions and all their gradients. With a [`Patch`] seen
//! from the image side and a matrix `W (O x K)` (K = C*KH*KW):
//! - [`patches_matmul`]: `grid (N, O, G) = W * im2col(image)` (conv2d forward, conv_transpose2d
//!   input gradient);
//! - [`matmul_col2im`]: `image = col2im(W^T * grid)` (conv2d input gradient, conv_transpose2d
//!   forward);
//! - [`patches_weight_grad`]: `dW = sum_n grid_n * im2col(image_n)^T` (both weight gradients).
//! A conv2d has the input as image and the output as grid; a transposed convolution is the
//! reverse, with its PyTorch weight (C_in, C_out, KH, KW) read as `W (C_in x C_out*KH*KW)`.

use std::cell::RefCell;
use std::mem::MaybeUninit;

use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::elementwise::{map_in_place, Act};
use super::im2col::{col2im_add, im2col, sgemm, Mat, Patch};

/// Bytes of column matrix per tile: about a quarter of this machine's 4 MiB L2 per core.
const TILE_BYTES: usize = 1 << 20;

thread_local! {
    static SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` with a per-thread scratch buffer of `len` floats (contents unspecified).
fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    SCRATCH.with(|s| {
        let mut buf = s.take();
        if buf.len() < len {
            buf.resize(len, 0.0);
        }
        let r = f(&mut buf[..len]);
        s.replace(buf);
        r
    })
}

#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: used only to hand disjoint parts of one output buffer to parallel tasks.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

/// Grid positions below which a tile starves the GEMM: 6 columns ran at a quarter of the speed
/// of 48 here (gemm packs the whole weight matrix for every call).
const MIN_TILE_COLS: usize = 48;

/// Output-channel rows per GEMM call that still run at full speed when a grid is split by
/// channels instead of positions (32 rows ran at half the speed of 64 on narrow tiles).
const MIN_CHANNEL_ROWS: usize = 64;

/// Grid rows per tile: within the cache budget, small enough that `n` images give every
/// thread at least two tiles, but not narrower than [`MIN_TILE_COLS`] positions.
fn tile_rows(p: &Patch, kdim: usize, n: usize) -> usize {
    let by_cache = (TILE_BYTES / (kdim * p.ow * 4).max(1)).max(1);
    let want_tiles = (2 * rayon::current_num_threads()).div_ceil(n.max(1));
    let by_threads = p.oh.div_ceil(want_tiles).max(1);
    let at_least = MIN_TILE_COLS.div_ceil(p.ow.max(1)).min(by_cache);
    by_cache.min(by_threads).max(at_least).clamp(1, p.oh.max(1))
}

/// How many parts a tile's output channels are split into: more than one only when the grid
/// gives the threads too few tiles (the small grids at the end of the encoder).
fn channel_parts(o: usize, items: usize) -> usize {
    let want = 2 * rayon::current_num_threads();
    if items >= want {
        return 1;
    }
    (want / items.max(1)).clamp(1, (o / MIN_CHANNEL_ROWS).max(1))
}

/// `grid[n] (O x G) = W (O x K) * im2col(image[n])`, plus `bias[o]` on row o when given.
pub(crate) fn patches_matmul(
    p: &Patch,
    n: usize,
    image: &[f32],
    w: &[f32],
    o: usize,
    bias: Option<&[f32]>,
) -> Vec<f32> {
    let (k, g, il) = (p.k(), p.grid(), p.image_len());
    assert!(image.len() >= n * il && w.len() >= o * k && bias.is_none_or(|b| b.len() >= o));
    if k == 0 {
        // No taps: the sums are empty (and gemm is not asked to write an m x n block from
        // nothing).
        let mut out = vec![0f32; n * o * g];
        if let Some(b) = bias {
            for (i, row) in out.chunks_mut(g.max(1)).enumerate() {
                row.fill(b[i % o]);
            }
        }
        return out;
    }
    let rows = tile_rows(p, k, n);
    let tiles = p.oh.div_ceil(rows);
    let parts = channel_parts(o, n * tiles);
    // Channel blocks in whole SIMD rows (16 floats), as gemm's kernels like them.
    let block = o.div_ceil(parts).div_ceil(16) * 16;
    let parts = o.div_ceil(block.max(1)).max(1);
    let mut out = unwritten_vec(n * o * g);
    let out_ptr = SendPtr(out.as_mut_ptr() as *mut f32);
    (0..n * tiles * parts).into_par_iter().for_each(|item| {
        let (ni, ti, pi) = (item / (tiles * parts), item / parts % tiles, item % parts);
        let (r0, r1) = (ti * rows, ((ti + 1) * rows).min(p.oh));
        let (o0, o1) = ((pi * block).min(o), ((pi + 1) * block).min(o));
        let t = (r1 - r0) * p.ow;
        let out_ptr = out_ptr;
        with_scratch(k * t, |cols| {
            im2col(p, &image[ni * il..(ni + 1) * il], r0, r1, cols);
            // SAFETY: this task alone writes columns [r0*ow, r1*ow) of rows [o0, o1) of image
            // ni's O x G block, which lies inside the n*o*g floats; row stride g.
            let dst = unsafe { out_ptr.0.add((ni * o + o0) * g + r0 * p.ow) };
            if let Some(b) = bias {
                for (oi, &bv) in b[o0..o1].iter().enumerate() {
                    // SAFETY: as above, row oi of this tile (uninitialised until now).
                    unsafe {
                        std::slice::from_raw_parts_mut(dst.add(oi * g) as *mut MaybeUninit<f32>, t)
                    }
                    .fill(MaybeUninit::new(bv));
                }
            }
            // SAFETY: m = o1 - o0 rows of t columns at row stride g from `dst`, all inside
            // this task's part of the output; w from row o0 holds (o - o0)*k floats, cols k*t.
            unsafe {
                gemm::gemm(
                    o1 - o0,
                    t,
                    k,
                    dst,
                    1,
                    g as isize,
                    bias.is_some(),
                    w[o0 * k..].as_ptr(),
                    1,
                    k as isize,
                    cols.as_ptr(),
                    1,
                    t as isize,
                    1.0f32,
                    1.0f32,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                )
            }
        });
    });
    // SAFETY: the items partition images x grid rows x channel blocks, and each wrote all its
    // rows of its t columns (bias first, or gemm without reading the destination).
    unsafe { assume_written(out) }
}

/// `len` floats to be written before they are read: no zeroing pass over memory about to be
/// overwritten (zeroing was ~5 % of a batch-1 encode). See [`assume_written`].
fn unwritten_vec(len: usize) -> Vec<MaybeUninit<f32>> {
    let mut v = Vec::with_capacity(len);
    // SAFETY: MaybeUninit needs no initialisation; the capacity is len.
    unsafe { v.set_len(len) };
    v
}

/// The floats of an [`unwritten_vec`] once all are written.
///
/// # Safety
/// Every element of `v` must have been written.
unsafe fn assume_written(v: Vec<MaybeUninit<f32>>) -> Vec<f32> {
    let mut v = std::mem::ManuallyDrop::new(v);
    // SAFETY: the same allocation, length and capacity; f32 and MaybeUninit<f32> share a
    // layout; every element is initialised (the caller's contract).
    unsafe { Vec::from_raw_parts(v.as_mut_ptr() as *mut f32, v.len(), v.capacity()) }
}

/// `image[n] = col2im(W^T * grid[n])` for W (O x K), grid (N, O, G); the image starts from
/// `bias[c]` on channel c (or zero).
pub(crate) fn matmul_col2im(
    p: &Patch,
    n: usize,
    grid: &[f32],
    w: &[f32],
    o: usize,
    bias: Option<&[f32]>,
) -> Vec<f32> {
    let (k, g, il) = (p.k(), p.grid(), p.image_len());
    let plane = p.h * p.w;
    assert!(grid.len() >= n * o * g && w.len() >= o * k && bias.is_none_or(|b| b.len() >= p.c));
    let mut out = match bias {
        Some(b) if plane > 0 => {
            let mut v = unwritten_vec(n * il);
            v.par_chunks_mut(plane)
                .enumerate()
                .for_each(|(i, pl)| pl.fill(MaybeUninit::new(b[i % p.c])));
            // SAFETY: n*il is a whole number of planes, and every plane was just filled.
            unsafe { assume_written(v) }
        }
        _ => vec![0f32; n * il],
    };
    if n == 0 || il == 0 {
        return out;
    }
    // Channels of one image are independent: split them into groups so a batch of one still
    // keeps every thread busy.
    let groups = (2 * rayon::current_num_threads())
        .div_ceil(n)
        .clamp(1, p.c.max(1));
    let group_ch = p.c.div_ceil(groups);
    let khw = p.kh * p.kw;
    out.par_chunks_mut(il).enumerate().for_each(|(ni, img)| {
        let grid_n = &grid[ni * o * g..(ni + 1) * o * g];
        img.par_chunks_mut(group_ch * plane)
            .enumerate()
            .for_each(|(gi, part)| {
                let c0 = gi * group_ch;
                let chans = part.len() / plane;
                let kg = chans * khw;
                let rows = (TILE_BYTES / (kg * p.ow * 4).max(1)).clamp(1, p.oh.max(1));
                let mut r0 = 0;
                while r0 < p.oh {
                    let r1 = (r0 + rows).min(p.oh);
                    let t = (r1 - r0) * p.ow;
                    with_scratch(kg * t, |cols| {
                        let wt = Mat {
                            data: &w[c0 * khw..],
                            rs: 1,
                            cs: k,
                        };
                        let gr = Mat {
                            data: &grid_n[r0 * p.ow..],
                            rs: g,
                            cs: 1,
                        };
                        sgemm(kg, t, o, cols, t, false, wt, gr);
                        col2im_add(p, cols, r0, r1, c0, chans, part);
                    });
                    r0 = r1;
                }
            });
    });
    out
}

/// `dW (O x K) = sum_n grid[n] (O x G) * im2col(image[n])^T`. The work is split into fixed,
/// ordered parts (one per thread) and the parts summed in order, so results are reproducible.
pub(crate) fn patches_weight_grad(
    p: &Patch,
    n: usize,
    image: &[f32],
    grid: &[f32],
    o: usize,
) -> Vec<f32> {
    let (k, g, il) = (p.k(), p.grid(), p.image_len());
    assert!(image.len() >= n * il && grid.len() >= n * o * g);
    let rows = (TILE_BYTES / (k * p.ow * 4).max(1)).clamp(1, p.oh.max(1));
    let tiles = p.oh.div_ceil(rows);
    let items = n * tiles;
    let parts = rayon::current_num_threads().min(items).max(1);
    let partials: Vec<Vec<f32>> = (0..parts)
        .into_par_iter()
        .map(|part| {
            let mut acc = vec![0f32; o * k];
            let mut first = true;
            for item in part * items / parts..(part + 1) * items / parts {
                let (ni, ti) = (item / tiles, item % tiles);
                let (r0, r1) = (ti * rows, ((ti + 1) * rows).min(p.oh));
                let t = (r1 - r0) * p.ow;
                with_scratch(k * t, |cols| {
                    im2col(p, &image[ni * il..(ni + 1) * il], r0, r1, cols);
                    let gr = Mat {
                        data: &grid[ni * o * g + r0 * p.ow..],
                        rs: g,
                        cs: 1,
                    };
                    let ct = Mat {
                        data: cols,
                        rs: 1,
                        cs: t,
                    };
                    sgemm(o, k, t, &mut acc, k, !first, gr, ct);
                });
                first = false;
            }
            acc
        })
        .collect();
    let mut iter = partials.into_iter();
    let mut total = iter.next().unwrap_or_else(|| vec![0f32; o * k]);
    for part in iter {
        total
            .par_iter_mut()
            .zip(part.par_iter())
            .for_each(|(t, v)| *t += *v);
    }
    total
}

/// `db[o] = sum over images and grid positions of grid[n, o, :]` (f64 accumulation).
pub(crate) fn bias_grad(n: usize, o: usize, g: usize, grid: &[f32]) -> Vec<f32> {
    assert!(grid.len() >= n * o * g);
    (0..o)
        .into_par_iter()
        .map(|oi| {
            let mut s = 0f64;
            for ni in 0..n {
                let row = &grid[(ni * o + oi) * g..(ni * o + oi + 1) * g];
                // Eight f32 lanes per block, then f64 across blocks: fast and accurate enough.
                let mut lanes = [0f32; 8];
                let mut chunks = row.chunks_exact(8);
                for c in &mut chunks {
                    for (l, v) in lanes.iter_mut().zip(c) {
                        *l += *v;
                    }
                }
                s += lanes.iter().map(|&v| v as f64).sum::<f64>();
                s += chunks.remainder().iter().map(|&v| v as f64).sum::<f64>();
            }
            s as f32
        })
        .collect()
}

/// Which way round a [`ConvOp`] runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Direction {
    /// conv2d: x is the image (N, C, H, W), the output the grid (N, O, OH, OW), w (O, C, KH, KW).
    Forward,
    /// conv_transpose2d: x is the grid (N, C_in, H, W), the output the image (N, C_out, OH, OW),
    /// w (C_in, C_out, KH, KW).
    Transposed,
}

/// A convolution as a candle custom op: `CustomOp2` (x, w) or `CustomOp3` (x, w, b).
#[derive(Debug, Clone, Copy)]
pub(crate) struct ConvOp {
    pub dir: Direction,
    pub patch: Patch,
    /// Channels on the grid side (conv2d: output channels; transposed: input channels).
    pub grid_channels: usize,
    /// An activation applied to the output inside the op: one pass over the output less, and
    /// one tensor (and its gradient) less in the graph.
    pub act: Option<Act>,
}

pub(super) fn slice_of<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        bail!("{what}: f32 storage expected")
    };
    let Some((a, b)) = l.contiguous_offsets() else {
        bail!("{what}: contiguous tensor expected")
    };
    Ok(&v[a..b])
}

/// Runs `f` on the f32 contents of `t` (made contiguous first when needed).
fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (s, l) = t.storage_and_layout();
    let candle_core::Storage::Cpu(cpu) = &*s else {
        bail!("kernels: CPU tensor expected")
    };
    f(slice_of(cpu, l, "kernels")?)
}

impl ConvOp {
    fn batch(&self, x_l: &Layout) -> Result<usize> {
        let p = &self.patch;
        let (n, c, h, w) = x_l.shape().dims4()?;
        let want = match self.dir {
            Direction::Forward => (p.c, p.h, p.w),
            Direction::Transposed => (self.grid_channels, p.oh, p.ow),
        };
        if (c, h, w) != want {
            bail!(
                "conv op: input {:?} does not match the geometry {:?}",
                x_l.dims(),
                want
            )
        }
        Ok(n)
    }

    fn out_shape(&self, n: usize) -> Shape {
        let p = &self.patch;
        match self.dir {
            Direction::Forward => Shape::from((n, self.grid_channels, p.oh, p.ow)),
            Direction::Transposed => Shape::from((n, p.c, p.h, p.w)),
        }
    }

    fn fwd(&self, x: &[f32], n: usize, w: &[f32], b: Option<&[f32]>) -> Vec<f32> {
        match self.dir {
            Direction::Forward => patches_matmul(&self.patch, n, x, w, self.grid_channels, b),
            Direction::Transposed => matmul_col2im(&self.patch, n, x, w, self.grid_channels, b),
        }
    }

    fn cpu(
        &self,
        x: (&CpuStorage, &Layout),
        w: (&CpuStorage, &Layout),
        b: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let n = self.batch(x.1)?;
        let o = self.grid_channels;
        if w.1.shape().elem_count() != o * self.patch.k() {
            bail!(
                "conv op: weight {:?} does not match the geometry",
                w.1.dims()
            )
        }
        let xs = slice_of(x.0, x.1, "conv input")?;
        let ws = slice_of(w.0, w.1, "conv weight")?;
        let bs = match b {
            Some((s, l)) => Some(slice_of(s, l, "conv bias")?),
            None => None,
        };
        let mut out = self.fwd(xs, n, ws, bs);
        if let Some(a) = self.act {
            map_in_place(&mut out, |v| a.f(v));
        }
        Ok((CpuStorage::F32(out), self.out_shape(n)))
    }

    /// The gradient at the convolution's own output: `grad` through the fused activation.
    fn pre_act_grad(&self, res: &Tensor, grad: &Tensor) -> Result<Tensor> {
        match self.act {
            Some(a) => a.grad(res, grad),
            None => Ok(grad.clone()),
        }
    }

    /// Gradients of x and w (each only when it takes part in backprop).
    fn grads(
        &self,
        x: &Tensor,
        w: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let p = self.patch;
        let o = self.grid_channels;
        let n = x.dim(0)?;
        with_f32(grad, |dy| {
            let dx = if x.track_op() {
                let v = with_f32(w, |ws| {
                    Ok(match self.dir {
                        Direction::Forward => matmul_col2im(&p, n, dy, ws, o, None),
                        Direction::Transposed => patches_matmul(&p, n, dy, ws, o, None),
                    })
                })?;
                Some(Tensor::from_vec(v, x.shape(), x.device())?)
            } else {
                None
            };
            let dw = if w.track_op() {
                let v = with_f32(x, |xs| {
                    Ok(match self.dir {
                        Direction::Forward => patches_weight_grad(&p, n, xs, dy, o),
                        Direction::Transposed => patches_weight_grad(&p, n, dy, xs, o),
                    })
                })?;
                Some(Tensor::from_vec(v, w.shape(), w.device())?)
            } else {
                None
            };
            Ok((dx, dw))
        })
    }

    fn bias_grad(&self, b: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        if !b.track_op() {
            return Ok(None);
        }
        let (n, c, h, w) = grad.dims4()?;
        let v = with_f32(grad, |dy| Ok(bias_grad(n, c, h * w, dy)))?;
        Ok(Some(Tensor::from_vec(v, c, b.device())?))
    }

    fn name_of(&self) -> &'static str {
        match self.dir {
            Direction::Forward => "dce-conv2d",
            Direction::Transposed => "dce-conv-transpose2d",
        }
    }
}

impl CustomOp2 for ConvOp {
    fn name(&self) -> &'static str {
        self.name_of()
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.cpu((s1, l1), (s2, l2), None)
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        self.grads(x, w, &self.pre_act_grad(res, grad)?)
    }
}

impl CustomOp3 for ConvOp {
    fn name(&self) -> &'static str {
        self.name_of()
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.cpu((s1, l1), (s2, l2), Some((s3, l3)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = self.pre_act_grad(res, grad)?;
        let (dx, dw) = self.grads(x, w, &grad)?;
        Ok((dx, dw, self.bias_grad(b, &grad)?))
    }
}

/// Applies `op` to x, w and an optional bias.
pub(crate) fn apply(op: ConvOp, x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    match b {
        Some(b) => x.apply_op3(&w, &b.contiguous()?, op),
        None => x.apply_op2(&w, op),
    }
}
