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
//!
//! A conv2d has the input as image and the output as grid; a transposed convolution is the
//! reverse, with its PyTorch weight (C_in, C_out, KH, KW) read as `W (C_in x C_out*KH*KW)`.

use std::cell::RefCell;
use std::mem::MaybeUninit;

use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::elementwise::Act;
use super::im2col::{col2im_add, col2im_add_rs, gemm_raw, im2col, im2col_rs, sgemm, Mat, Patch};
use super::isa::Isa;
use super::micro::{self, Strided, Table};
use super::storage::{par_new, par_zeros, slice_of, with_f32};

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

/// Grids of fewer positions than this have several images' columns side by side in one GEMM
/// for the gradients (the small grids at the end of the encoder and the start of the decoder:
/// 2 to 135 positions). One GEMM per image there sums over a handful of positions and spends
/// its time streaming the whole O x K weight matrix (or its gradient) through the cache, once
/// per image.
const GROUP_COLS: usize = 128;

/// Images per GEMM for a grid of `p` with `k` sums per position: 1 unless the grid is small
/// (see [`GROUP_COLS`]), and never more than the cache budget's share of columns.
fn images_per_gemm(p: &Patch, k: usize) -> usize {
    let g = p.grid();
    if g == 0 || g >= GROUP_COLS || k * g * 4 > TILE_BYTES {
        return 1;
    }
    (GROUP_COLS / g).min(TILE_BYTES / (k * g * 4)).max(1)
}

/// Copies the grids of images `images` (`o x g` each, in `grid`) side by side into `dst`
/// (`o x images.len() * g`, row-major).
fn gather_grids(grid: &[f32], o: usize, g: usize, images: std::ops::Range<usize>, dst: &mut [f32]) {
    let t = images.len() * g;
    for (j, ni) in images.enumerate() {
        for oi in 0..o {
            let src = &grid[(ni * o + oi) * g..(ni * o + oi + 1) * g];
            dst[oi * t + j * g..oi * t + (j + 1) * g].copy_from_slice(src);
        }
    }
}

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
#[allow(clippy::too_many_arguments)]
pub(crate) fn patches_matmul(
    isa: Isa,
    p: &Patch,
    n: usize,
    image: &[f32],
    w: &[f32],
    o: usize,
    bias: Option<&[f32]>,
    act: Option<Act>,
) -> Vec<f32> {
    let isa = isa.or_portable();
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
    if direct_suits(p, isa) {
        return patches_matmul_direct(isa, p, n, image, w, o, bias, act);
    }
    let mut out = patches_matmul_im2col(isa, p, n, image, w, o, bias);
    if let Some(a) = act {
        a.apply_par(&mut out);
    }
    out
}

/// [`patches_matmul`] through column-matrix tiles (im2col) and a GEMM per tile; `isa` is
/// supported.
fn patches_matmul_im2col(
    isa: Isa,
    p: &Patch,
    n: usize,
    image: &[f32],
    w: &[f32],
    o: usize,
    bias: Option<&[f32]>,
) -> Vec<f32> {
    let (k, g, il) = (p.k(), p.grid(), p.image_len());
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
        // The closure must capture the whole SendPtr (which is Send), not its raw field.
        #[allow(clippy::redundant_locals)]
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
            // this task's part of the output; w from row o0 holds (o - o0)*k floats, cols k*t;
            // isa is supported (the caller's).
            unsafe {
                gemm_raw(
                    isa,
                    o1 - o0,
                    t,
                    k,
                    dst,
                    g,
                    bias.is_some(),
                    (w[o0 * k..].as_ptr(), k, 1),
                    (cols.as_ptr(), t, 1),
                )
            }
        });
    });
    // SAFETY: the items partition images x grid rows x channel blocks, and each wrote all its
    // rows of its t columns (bias first, or gemm without reading the destination).
    unsafe { assume_written(out) }
}

/// Whether [`patches_matmul_direct`] runs `p` on `isa`.
fn direct_suits(p: &Patch, isa: Isa) -> bool {
    // The phases of one image must stay in L2 while the taps read them: past that (conv0_1,
    // 4.4 MB) the scattered reads of 288 taps ran 10-25 % slower than im2col's tiles (AVX-512),
    // and the batch-1 encode 2-3 % slower on Zen 2.
    phases_fit(p, isa, 2 * TILE_BYTES)
}

fn phases_fit(p: &Patch, isa: Isa, max_bytes: usize) -> bool {
    isa.has_micro_kernel() && Phases::of(p).len(p) * 4 <= max_bytes
}

/// The largest stride phases of one image the direct weight gradient takes. Its kernel sums
/// over a slice of positions at a time, so the phases need not stay in L2: on a 2-core Zen 2
/// (512 KiB of L2 per core, AVX2) the paper preset's large layers ran faster direct than
/// through im2col + gemm, conv0_1 (4.4 MB of phases) 1.4x and deconv6 (9 MB) 1.8x (kernel
/// parts timed alone, 2 threads); training at the paper preset 1.07x. The limit bounds the
/// per-image buffer for large inputs.
const WEIGHT_GRAD_MAX_PHASES_BYTES: usize = 16 << 20;

/// A convolution's input split into its stride phases and zero-padded, so that every tap reads
/// a contiguous run of the grid (see [`patches_matmul_direct`]).
struct Phases {
    /// Width of a phase plane: the grid's width plus the taps' reach to the right.
    wq: usize,
    /// Rows of a phase plane: the grid's rows, the taps' reach down, and one row that catches
    /// the reads of the positions past the grid's right edge on its last row.
    hq: usize,
}

impl Phases {
    fn of(p: &Patch) -> Phases {
        Phases {
            wq: p.ow + (p.kw - 1) / p.sw,
            hq: p.oh + (p.kh - 1) / p.sh + 1,
        }
    }

    fn plane(&self) -> usize {
        self.hq * self.wq
    }

    /// Floats of an image's phases: `c * sh * sw` planes.
    fn len(&self, p: &Patch) -> usize {
        p.c * p.sh * p.sw * self.plane()
    }

    /// Where tap (c, ky, kx) of grid position 0 lies; position (oy, ox) reads `oy * wq + ox`
    /// further on. A [`Table`]'s offsets.
    fn taps(&self, p: &Patch) -> Vec<usize> {
        let mut t = Vec::with_capacity(p.k());
        for c in 0..p.c {
            for ky in 0..p.kh {
                for kx in 0..p.kw {
                    let plane = (c * p.sh + ky % p.sh) * p.sw + kx % p.sw;
                    t.push(plane * self.plane() + (ky / p.sh) * self.wq + kx / p.sw);
                }
            }
        }
        Table::padded(t)
    }

    /// Fills `out` (`len` floats): plane (c, py, px) at (qy, qx) holds the image at
    /// (qy * sh + py - ph, qx * sw + px - pw), zero outside the image.
    fn split(&self, p: &Patch, img: &[f32], out: &mut [MaybeUninit<f32>]) {
        let (plane_in, plane) = (p.h * p.w, self.plane());
        // Columns qx of each column phase px whose image column qx * sw + px - pw is inside
        // [0, w).
        let cols: Vec<(usize, usize)> = (0..p.sw)
            .map(|px| Patch::range(p.w, p.sw, p.pw, px, self.wq))
            .collect();
        // Channels in parallel: at batch 1 this pass would otherwise run on one thread.
        let per_channel = p.sh * p.sw * plane;
        out[..p.c * per_channel]
            .par_chunks_mut(per_channel.max(1))
            .enumerate()
            .for_each(|(c, planes)| {
                let src = &img[c * plane_in..(c + 1) * plane_in];
                // Row by row of the image, every column phase of it while it is in L1.
                for py in 0..p.sh {
                    for qy in 0..self.hq {
                        let iy = (qy * p.sh + py).checked_sub(p.ph).filter(|&iy| iy < p.h);
                        for (px, &(xlo, xhi)) in cols.iter().enumerate() {
                            let base = (py * p.sw + px) * plane + qy * self.wq;
                            let d = &mut planes[base..base + self.wq];
                            let Some(iy) = iy.filter(|_| xlo < xhi) else {
                                d.fill(MaybeUninit::new(0.0));
                                continue;
                            };
                            d[..xlo].fill(MaybeUninit::new(0.0));
                            d[xhi..].fill(MaybeUninit::new(0.0));
                            let from = iy * p.w + xlo * p.sw + px - p.pw;
                            let d = &mut d[xlo..xhi];
                            // The strides of the network, as constants: the compiler turns
                            // them into vector shuffles; `step_by` stayed a scalar loop (8 % of
                            // a training step's samples went to this pass).
                            match p.sw {
                                1 => copy_every::<1>(d, &src[from..]),
                                2 => copy_every::<2>(d, &src[from..]),
                                s => {
                                    for (o, v) in d.iter_mut().zip(src[from..].iter().step_by(s)) {
                                        *o = MaybeUninit::new(*v);
                                    }
                                }
                            }
                        }
                    }
                }
            });
    }
}

/// `dst[i] = src[i * S]` for every i of `dst`.
#[inline(always)]
fn copy_every<const S: usize>(dst: &mut [MaybeUninit<f32>], src: &[f32]) {
    let Some((last, head)) = dst.split_last_mut() else {
        return;
    };
    let n = head.len();
    for (o, run) in head.iter_mut().zip(src[..n * S].chunks_exact(S)) {
        *o = MaybeUninit::new(run[0]);
    }
    *last = MaybeUninit::new(src[n * S]);
}

/// [`patches_matmul`] without a column matrix. Each image is split into its stride phases
/// (`sh * sw` zero-padded planes per channel, about the image's size), in which every tap
/// (c, ky, kx) reads a contiguous run of a "wide" grid of `oh x wq` positions. The GEMM reads
/// those runs in place through a table of where each tap starts; the wide grid's extra
/// columns (the taps' reach, 2-6 % here) are computed and dropped. im2col wrote `k / (sh * sw)`
/// times the image instead: ~25 % of a layer.
#[allow(clippy::too_many_arguments)]
fn patches_matmul_direct(
    isa: Isa,
    p: &Patch,
    n: usize,
    image: &[f32],
    w: &[f32],
    o: usize,
    bias: Option<&[f32]>,
    act: Option<Act>,
) -> Vec<f32> {
    let (k, g, il) = (p.k(), p.grid(), p.image_len());
    if n * o * g == 0 {
        return Vec::new();
    }
    let ph = Phases::of(p);
    let taps = ph.taps(p);
    let wide = p.oh * ph.wq;
    // Tiles of whole 48-column blocks, two per thread where the batch allows.
    let want = (2 * rayon::current_num_threads()).div_ceil(n.max(1));
    let tile = wide.div_ceil(want).div_ceil(48).max(1) * 48;
    let tiles = wide.div_ceil(tile);
    let mut out = unwritten_vec(n * o * g);
    // Where each grid row's own columns are whole register blocks (conv0: 240 = 5 x 48), the
    // kernel writes every output row in place, row by row: no wide grid to compact afterwards
    // (for conv0 that pass wrote and read 4 MB more than the output itself).
    let in_place = p.ow.is_multiple_of(micro::BLOCK_COLS);
    let bands = want.min(p.oh);
    let parts = channel_parts(o, n * if in_place { bands } else { tiles });
    let block = o.div_ceil(parts).div_ceil(8) * 8;
    let parts = o.div_ceil(block.max(1)).max(1);
    out.par_chunks_mut(o * g).enumerate().for_each(|(ni, dst)| {
        let mut phases = unwritten_vec(ph.len(p));
        ph.split(p, &image[ni * il..(ni + 1) * il], &mut phases);
        // SAFETY: split writes every float (each plane row is filled or copied).
        let phases = unsafe { assume_written(phases) };
        if in_place {
            let dst_ptr = SendPtr(dst.as_mut_ptr() as *mut f32);
            let rows = p.oh.div_ceil(bands);
            (0..bands * parts).into_par_iter().for_each(|item| {
                // The closure must capture the whole SendPtr (which is Send), not its raw field.
                #[allow(clippy::redundant_locals)]
                let dst_ptr = dst_ptr;
                let (bi, pi) = (item / parts, item % parts);
                let (o0, o1) = ((pi * block).min(o), ((pi + 1) * block).min(o));
                for oy in (bi * rows).min(p.oh)..((bi + 1) * rows).min(p.oh) {
                    // SAFETY: isa was checked (direct_suits). Rows [o0, o1) of grid row oy
                    // (columns [oy * ow, (oy + 1) * ow) of each channel's plane) are this
                    // item's alone; the taps read the phases as in the wide case below, at
                    // wide positions [oy * wq, oy * wq + ow).
                    let d = unsafe {
                        let d = dst_ptr.0.add(o0 * g + oy * p.ow);
                        let ran = micro::sgemm_b_rows(
                            isa,
                            o1 - o0,
                            p.ow,
                            k,
                            d,
                            g,
                            false,
                            w[o0 * k..].as_ptr(),
                            Strided(k),
                            1,
                            phases.as_ptr().add(oy * ph.wq),
                            Table(taps.as_ptr()),
                        );
                        // Otherwise the rows would stay unwritten.
                        assert!(ran, "direct_suits admits only paths with a micro-kernel");
                        d
                    };
                    for oi in 0..o1 - o0 {
                        // SAFETY: the row the kernel has just written, in cache.
                        let row = unsafe { std::slice::from_raw_parts_mut(d.add(oi * g), p.ow) };
                        add_bias_act(row, bias.map_or(0.0, |b| b[o0 + oi]), act);
                    }
                }
            });
            return;
        }
        let mut wide_out = unwritten_vec(o * wide);
        let wide_ptr = SendPtr(wide_out.as_mut_ptr() as *mut f32);
        (0..tiles * parts).into_par_iter().for_each(|item| {
            // The closure must capture the whole SendPtr (which is Send), not its raw field.
            #[allow(clippy::redundant_locals)]
            let wide_ptr = wide_ptr;
            let (ti, pi) = (item / parts, item % parts);
            let (j0, j1) = (ti * tile, ((ti + 1) * tile).min(wide));
            let (o0, o1) = ((pi * block).min(o), ((pi + 1) * block).min(o));
            // SAFETY: isa was checked (direct_suits). Rows [o0, o1) x columns [j0, j1) of
            // this image's wide grid are this item's alone. Tap l of column j reads
            // phases[taps[l] + j] < len: the planes' rows and columns cover the taps' reach
            // from every position; taps is a Table::padded.
            let ran = unsafe {
                micro::sgemm_b_rows(
                    isa,
                    o1 - o0,
                    j1 - j0,
                    k,
                    wide_ptr.0.add(o0 * wide + j0),
                    wide,
                    false,
                    w[o0 * k..].as_ptr(),
                    Strided(k),
                    1,
                    phases.as_ptr().add(j0),
                    Table(taps.as_ptr()),
                )
            };
            assert!(ran, "direct_suits admits only paths with a micro-kernel");
        });
        // SAFETY: the items partition the o x wide grid, and each wrote all of its part.
        let wide_out = unsafe { assume_written(wide_out) };
        dst.par_chunks_mut(g.max(1))
            .zip(wide_out.par_chunks(wide.max(1)))
            .enumerate()
            .for_each(|(oi, (d, src))| {
                let b = bias.map_or(0.0, |b| b[oi]);
                for (drow, srow) in d.chunks_exact_mut(p.ow).zip(src.chunks(ph.wq)) {
                    for (x, v) in drow.iter_mut().zip(srow) {
                        *x = MaybeUninit::new(*v + b);
                    }
                    if let Some(a) = act {
                        // SAFETY: every float of the row was written just above.
                        a.apply(unsafe { &mut *(drow as *mut [MaybeUninit<f32>] as *mut [f32]) });
                    }
                }
            });
    });
    // SAFETY: every image's block was written in full by its compaction above.
    unsafe { assume_written(out) }
}

/// `row + bias`, then the activation, in place (the direct paths' rows as the kernel leaves them).
fn add_bias_act(row: &mut [f32], bias: f32, act: Option<Act>) {
    row.iter_mut().for_each(move |v| *v += bias);
    if let Some(a) = act {
        a.apply(row);
    }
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
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul_col2im(
    isa: Isa,
    p: &Patch,
    n: usize,
    grid: &[f32],
    w: &[f32],
    o: usize,
    bias: Option<&[f32]>,
    act: Option<Act>,
) -> Vec<f32> {
    let isa = isa.or_portable();
    let (k, g) = (p.k(), p.grid());
    assert!(grid.len() >= n * o * g && w.len() >= o * k && bias.is_none_or(|b| b.len() >= p.c));
    if scatter_direct_suits(p, o, isa) {
        return matmul_col2im_direct(isa, p, n, grid, w, o, bias, act);
    }
    let mut out = matmul_col2im_tiles(isa, p, n, grid, w, o, bias);
    if let Some(a) = act {
        a.apply_par(&mut out);
    }
    out
}

/// [`matmul_col2im`] through column-matrix tiles: a GEMM per tile, then col2im adds it in.
fn matmul_col2im_tiles(
    isa: Isa,
    p: &Patch,
    n: usize,
    grid: &[f32],
    w: &[f32],
    o: usize,
    bias: Option<&[f32]>,
) -> Vec<f32> {
    let (k, g, il) = (p.k(), p.grid(), p.image_len());
    let plane = p.h * p.w;
    let mut out = match bias {
        Some(b) if plane > 0 => {
            let mut v = unwritten_vec(n * il);
            v.par_chunks_mut(plane)
                .enumerate()
                .for_each(|(i, pl)| pl.fill(MaybeUninit::new(b[i % p.c])));
            // SAFETY: n*il is a whole number of planes, and every plane was just filled.
            unsafe { assume_written(v) }
        }
        _ => par_zeros(n * il),
    };
    if n == 0 || il == 0 {
        return out;
    }
    let khw = p.kh * p.kw;
    let per_gemm = images_per_gemm(p, k);
    if per_gemm > 1 {
        col2im_grouped(isa, p, n, grid, w, o, per_gemm, &mut out);
        return out;
    }
    // Channels of one image are independent: split them into groups so a batch of one still
    // keeps every thread busy.
    let groups = (2 * rayon::current_num_threads())
        .div_ceil(n)
        .clamp(1, p.c.max(1));
    let group_ch = p.c.div_ceil(groups);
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
                        sgemm(isa, kg, t, o, cols, t, false, wt, gr);
                        col2im_add(p, cols, r0, r1, c0, chans, part);
                    });
                    r0 = r1;
                }
            });
    });
    out
}

/// [`matmul_col2im_tiles`] on a small grid: `per_gemm` images' grids side by side in one GEMM
/// per channel group, whose columns col2im then adds into each image. `out` holds the images
/// (bias or zero already there); `p`'s grid fits the cache budget whole (`images_per_gemm`).
#[allow(clippy::too_many_arguments)]
fn col2im_grouped(
    isa: Isa,
    p: &Patch,
    n: usize,
    grid: &[f32],
    w: &[f32],
    o: usize,
    per_gemm: usize,
    out: &mut [f32],
) {
    let (k, g, il) = (p.k(), p.grid(), p.image_len());
    let (plane, khw) = (p.h * p.w, p.kh * p.kw);
    let image_groups = n.div_ceil(per_gemm);
    // Channel groups keep the threads busy when the images make few groups.
    let groups = (2 * rayon::current_num_threads())
        .div_ceil(image_groups)
        .clamp(1, p.c.max(1));
    let group_ch = p.c.div_ceil(groups);
    let groups = p.c.div_ceil(group_ch.max(1));
    let out_ptr = SendPtr(out.as_mut_ptr());
    (0..image_groups * groups).into_par_iter().for_each(|item| {
        // The closure must capture the whole SendPtr (which is Send), not its raw field.
        #[allow(clippy::redundant_locals)]
        let out_ptr = out_ptr;
        let (gi, ci) = (item / groups, item % groups);
        let (q0, q1) = (gi * per_gemm, ((gi + 1) * per_gemm).min(n));
        let c0 = ci * group_ch;
        let chans = group_ch.min(p.c - c0);
        let (kg, t) = (chans * khw, (q1 - q0) * g);
        with_scratch((kg + o) * t, |buf| {
            let (cols, grids) = buf.split_at_mut(kg * t);
            gather_grids(grid, o, g, q0..q1, grids);
            let wt = Mat {
                data: &w[c0 * khw..],
                rs: 1,
                cs: k,
            };
            let gr = Mat {
                data: grids,
                rs: t,
                cs: 1,
            };
            sgemm(isa, kg, t, o, cols, t, false, wt, gr);
            for (j, ni) in (q0..q1).enumerate() {
                // SAFETY: channels [c0, c0 + chans) of image ni are this item's alone (the
                // items partition images x channel groups), inside out's n * il floats.
                let part = unsafe {
                    std::slice::from_raw_parts_mut(
                        out_ptr.0.add(ni * il + c0 * plane),
                        chans * plane,
                    )
                };
                col2im_add_rs(p, &cols[j * g..], t, 0, p.oh, c0, chans, part);
            }
        });
    });
}

/// Whether [`matmul_col2im_direct`] runs `p` with `o` grid channels on `isa`.
fn scatter_direct_suits(p: &Patch, o: usize, isa: Isa) -> bool {
    // Eight image channels fill the kernel's row panel (deconv7's one channel does not); the
    // padded grid must stay in L2 as for conv2d. Past ~512 sums per phase (deconv1 and 2:
    // 1152) the kernel's blocks of the grid and of the weights no longer stay close to the
    // core together, and the tiles with the gemm crate ran 40-75 % faster.
    p.c >= 8
        && p.k() > 0
        && o * p.kh.div_ceil(p.sh) * p.kw.div_ceil(p.sw) <= 512
        && o * (p.oh + p.kh + 1) * (p.ow + p.kw) * 4 <= 2 * TILE_BYTES
        && isa.has_micro_kernel()
}

/// One output phase of a transposed convolution seen as a stride-1 convolution of the grid.
struct ScatterPhase {
    /// Phase rows and columns (`q`) whose image row `q * s + r - pad` is inside the image.
    qy: (usize, usize),
    qx: (usize, usize),
    /// The taps of this phase on each axis: `r + t * s` for t below these.
    ty: usize,
    tx: usize,
    ry: usize,
    rx: usize,
}

/// [`matmul_col2im`] without a column matrix, for the transposed convolution's forward pass
/// (and conv2d's input gradient). Image rows `y` with `(y + ph) % sh == r` (a phase) receive
/// only the taps `ky = r, r + sh, ...`, from grid rows `q - t` with `q = (y + ph) / sh`: each
/// phase is a stride-1 convolution of the zero-padded grid with a sub-kernel, so it runs like
/// [`patches_matmul_direct`] (taps read contiguous runs in place) and its sums land on
/// disjoint image positions: no scatter-add passes, no column matrix.
#[allow(clippy::too_many_arguments)]
fn matmul_col2im_direct(
    isa: Isa,
    p: &Patch,
    n: usize,
    grid: &[f32],
    w: &[f32],
    o: usize,
    bias: Option<&[f32]>,
    act: Option<Act>,
) -> Vec<f32> {
    let (k, g, il) = (p.k(), p.grid(), p.image_len());
    if n * il == 0 {
        return Vec::new();
    }
    let (khw, c_img) = (p.kh * p.kw, p.c);
    // Zero rows / columns before the grid: the most taps a phase has, less one.
    let (pad_y, pad_x) = ((p.kh - 1) / p.sh, (p.kw - 1) / p.sw);
    let phases: Vec<ScatterPhase> = (0..p.sh)
        .flat_map(|ry| (0..p.sw).map(move |rx| (ry, rx)))
        .map(|(ry, rx)| ScatterPhase {
            qy: Patch::range(p.h, p.sh, p.ph, ry, usize::MAX),
            qx: Patch::range(p.w, p.sw, p.pw, rx, usize::MAX),
            ty: p.kh.saturating_sub(ry).div_ceil(p.sh),
            tx: p.kw.saturating_sub(rx).div_ceil(p.sw),
            ry,
            rx,
        })
        .filter(|ph| ph.qy.0 < ph.qy.1 && ph.qx.0 < ph.qx.1)
        .collect();
    // The padded grid: wide enough that every valid position of every phase reads its
    // columns, with one more row for the positions past a phase's right edge.
    let wp = phases.iter().map(|ph| ph.qx.1).max().unwrap_or(0).max(p.ow) + pad_x;
    let hp = phases.iter().map(|ph| ph.qy.1).max().unwrap_or(0).max(p.oh) + pad_y + 1;
    let plane = hp * wp;
    // Sub-kernels, packed as A's rows: image channel c's row holds, phase after phase, that
    // phase's (grid channel, ty, tx) weights, so phase pi's A starts at its offset in row 0 and
    // steps a whole row per image channel. Packed phase by phase on one thread, deconv4's 74k
    // weights took ~250 us at batch 1 (median, 2-core Zen 2), more than half as long as its
    // sums; as below, ~90 us.
    let phase_at: Vec<usize> = phases
        .iter()
        .scan(0, |at, ph| {
            let start = *at;
            *at += o * ph.ty * ph.tx;
            Some(start)
        })
        .collect();
    let row_len = o * phases.iter().map(|ph| ph.ty * ph.tx).sum::<usize>();
    // Each kernel tap (ky * kw + kx), its place in a row for grid channel 0, and its phase's
    // taps per grid channel (the step between grid channels); taps of phases without positions
    // go nowhere.
    let places: Vec<(usize, usize, usize)> = phases
        .iter()
        .zip(&phase_at)
        .flat_map(|(ph, &at)| {
            let t = ph.ty * ph.tx;
            (0..t).map(move |j| {
                let (ty, tx) = (j / ph.tx, j % ph.tx);
                ((ph.ry + ty * p.sh) * p.kw + ph.rx + tx * p.sw, at + j, t)
            })
        })
        .collect();
    // The weights are read in their own order, a grid channel's row after another: read
    // column-wise, as the rows are written, each cache line of them came from memory on its
    // own (deconv4's 295 KB are cold at every decode).
    let mut packed = unwritten_vec(c_img * row_len);
    let packed_ptr = SendPtr(packed.as_mut_ptr() as *mut f32);
    let parts = rayon::current_num_threads().clamp(1, o.max(1));
    let per_part = o.div_ceil(parts);
    (0..parts).into_par_iter().for_each(|part| {
        // The closure must capture the whole SendPtr (which is Send), not its raw field.
        #[allow(clippy::redundant_locals)]
        let packed_ptr = packed_ptr;
        for ci in (part * per_part).min(o)..((part + 1) * per_part).min(o) {
            for c in 0..c_img {
                let kernel = &w[ci * k + c * khw..][..khw];
                let row = c * row_len;
                for &(e, at, t) in &places {
                    // SAFETY: row c, phase slot at + ci * t < row_len; each (c, ci, tap) is
                    // one float, written by the part that holds ci alone.
                    unsafe { *packed_ptr.0.add(row + at + ci * t) = kernel[e] };
                }
            }
        }
    });
    // SAFETY: every row holds, per phase, o grid channels x that phase's taps, and each
    // (c, ci, tap) was written above.
    let packed = unsafe { assume_written(packed) };
    let taps: Vec<Vec<usize>> = phases
        .iter()
        .map(|ph| {
            let mut t = Vec::with_capacity(o * ph.ty * ph.tx);
            for ci in 0..o {
                for ty in 0..ph.ty {
                    for tx in 0..ph.tx {
                        t.push(ci * plane + (ph.qy.0 + pad_y - ty) * wp + ph.qx.0 + pad_x - tx);
                    }
                }
            }
            Table::padded(t)
        })
        .collect();
    // Tiles of whole phase rows, about two per thread per image.
    let wide_total: usize = phases.iter().map(|ph| (ph.qy.1 - ph.qy.0) * wp).sum();
    let want = (2 * rayon::current_num_threads()).div_ceil(n);
    let tile_rows = (wide_total.div_ceil(want) / wp).max(1);
    let items: Vec<(usize, usize, usize)> = (0..n)
        .flat_map(|ni| {
            phases.iter().enumerate().flat_map(move |(pi, ph)| {
                (ph.qy.0..ph.qy.1)
                    .step_by(tile_rows)
                    .map(move |q0| (ni, pi, q0))
            })
        })
        .collect();
    // Each plane zeroed and filled by one task (a serial zeroing of the whole buffer first
    // was a memset on one thread).
    let padded = par_new(n * o * plane, plane, |start, dst| {
        dst.fill(MaybeUninit::new(0.0));
        let i = start / plane.max(1);
        let src = &grid[i * g..(i + 1) * g];
        for (y, row) in src.chunks_exact(p.ow.max(1)).enumerate() {
            let at = (y + pad_y) * wp + pad_x;
            for (d, v) in dst[at..at + p.ow].iter_mut().zip(row) {
                *d = MaybeUninit::new(*v);
            }
        }
    });
    let mut out = unwritten_vec(n * il);
    let out_ptr = SendPtr(out.as_mut_ptr() as *mut f32);
    items.par_iter().for_each(|&(ni, pi, q0)| {
        // The closure must capture the whole SendPtr (which is Send), not its raw field.
        #[allow(clippy::redundant_locals)]
        let out_ptr = out_ptr;
        let ph = &phases[pi];
        let q1 = (q0 + tile_rows).min(ph.qy.1);
        let wide = (q1 - q0) * wp;
        let kp = o * ph.ty * ph.tx;
        with_scratch(c_img * wide, |dst| {
            if kp == 0 {
                dst.fill(0.0);
            } else {
                // SAFETY: isa was checked (scatter_direct_suits). Tap l of position j
                // (phase row q0 + j / wp) reads padded[taps[l] + (q0 - qy.0) * wp + j]: rows
                // up to q1 - 1 + pad_y < hp and, for valid positions, columns below wp (the
                // rest lands in the next row or the spare row: garbage, dropped below); taps
                // is a Table::padded.
                let ran = unsafe {
                    micro::sgemm_b_rows(
                        isa,
                        c_img,
                        wide,
                        kp,
                        dst.as_mut_ptr(),
                        wide,
                        false,
                        packed[phase_at[pi]..].as_ptr(),
                        Strided(row_len),
                        1,
                        padded.as_ptr().add(ni * o * plane + (q0 - ph.qy.0) * wp),
                        Table(taps[pi].as_ptr()),
                    )
                };
                assert!(
                    ran,
                    "scatter_direct_suits admits only paths with a micro-kernel"
                );
            }
            let cols = ph.qx.1 - ph.qx.0;
            for (c, src) in dst.chunks_exact_mut(wide).enumerate() {
                let b = bias.map_or(0.0, |b| b[c]);
                for (qi, srow) in src.chunks_exact_mut(wp).enumerate() {
                    let srow = &mut srow[..cols];
                    add_bias_act(srow, b, act);
                    let y = (q0 + qi) * p.sh + ph.ry - p.ph;
                    let x0 = ph.qx.0 * p.sw + ph.rx - p.pw;
                    // SAFETY: image ni, channel c, row y < h, columns x0 + i * sw < w: this
                    // phase's positions of these rows, written by this item alone.
                    unsafe {
                        let row = out_ptr.0.add(ni * il + (c * p.h + y) * p.w + x0);
                        for (i, v) in srow.iter().enumerate() {
                            *row.add(i * p.sw) = *v;
                        }
                    }
                }
            }
        });
    });
    // SAFETY: the phases partition the image positions (each position has one (y + ph) % sh
    // and one (x + pw) % sw), the items partition each phase's rows, and each item wrote all
    // the columns of its rows on every channel.
    unsafe { assume_written(out) }
}

/// `dW (O x K) = sum_n grid[n] (O x G) * im2col(image[n])^T`. The work is split into fixed,
/// ordered parts (one or two per thread) and the parts summed in order, so results are
/// reproducible for a given number of threads.
pub(crate) fn patches_weight_grad(
    isa: Isa,
    p: &Patch,
    n: usize,
    image: &[f32],
    grid: &[f32],
    o: usize,
) -> Vec<f32> {
    let (k, g, il) = (p.k(), p.grid(), p.image_len());
    assert!(image.len() >= n * il && grid.len() >= n * o * g);
    let per_gemm = images_per_gemm(p, k);
    if per_gemm == 1 && weight_grad_direct_suits(p, o, isa) {
        return patches_weight_grad_direct(isa, p, n, image, grid, o);
    }
    let rows = (TILE_BYTES / (k * p.ow * 4).max(1)).clamp(1, p.oh.max(1));
    let tiles = p.oh.div_ceil(rows);
    let items = n * tiles;
    let parts = weight_grad_parts(o * k, per_gemm == 1, items);
    let partials: Vec<Vec<f32>> = (0..parts)
        .into_par_iter()
        .map(|part| {
            if per_gemm > 1 {
                // Small grids (whole images within the tile budget, so `tiles` is 1): the
                // part's images in GEMMs of `per_gemm` images' columns.
                let mut acc = vec![0f32; o * k];
                let (i0, i1) = (part * n / parts, (part + 1) * n / parts);
                let mut q0 = i0;
                while q0 < i1 {
                    let q1 = (q0 + per_gemm).min(i1);
                    let t = (q1 - q0) * g;
                    with_scratch((k + o) * t, |buf| {
                        let (cols, grids) = buf.split_at_mut(k * t);
                        for (j, ni) in (q0..q1).enumerate() {
                            im2col_rs(
                                p,
                                &image[ni * il..(ni + 1) * il],
                                0,
                                p.oh,
                                &mut cols[j * g..],
                                t,
                            );
                        }
                        gather_grids(grid, o, g, q0..q1, grids);
                        let gr = Mat {
                            data: grids,
                            rs: t,
                            cs: 1,
                        };
                        let ct = Mat {
                            data: cols,
                            rs: 1,
                            cs: t,
                        };
                        sgemm(isa, o, k, t, &mut acc, k, q0 > i0, gr, ct);
                    });
                    q0 = q1;
                }
                return acc;
            }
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
                    sgemm(isa, o, k, t, &mut acc, k, !first, gr, ct);
                });
                first = false;
            }
            acc
        })
        .collect();
    sum_in_order(partials, o * k)
}

/// Parts a weight gradient of `len` floats is split into over `items` (images or tiles): two
/// per thread where `two` allows and the partial sums are small (their reduction costs
/// little): with one part each, a thread whose core is taken for a while (another tenant,
/// another process) holds up the other, which has nothing left to take over.
fn weight_grad_parts(len: usize, two: bool, items: usize) -> usize {
    let threads = rayon::current_num_threads();
    let per_thread = if threads > 1 && two && len * 4 <= 256 * 1024 {
        2
    } else {
        1
    };
    (threads * per_thread).min(items).max(1)
}

/// The parts' partial sums added in their order (reproducible for a given number of parts),
/// or `len` zeros without a part.
fn sum_in_order(partials: Vec<Vec<f32>>, len: usize) -> Vec<f32> {
    let mut iter = partials.into_iter();
    let mut total = iter.next().unwrap_or_else(|| vec![0f32; len]);
    for part in iter {
        total
            .par_iter_mut()
            .zip(part.par_iter())
            .for_each(|(t, v)| *t += *v);
    }
    total
}

/// Whether [`patches_weight_grad_direct`] runs `p` with `o` grid channels on `isa`: the
/// phases fit ([`WEIGHT_GRAD_MAX_PHASES_BYTES`]), the grid's channels fill the kernel's column blocks
/// (16 on AVX2 and NEON; the 48 of AVX-512 would leave lanes idle at 16 to 128 channels), and
/// there are taps enough: on a one-channel image (conv0's 25 taps, deconv7's 16) the column
/// matrix is small and im2col + gemm ran 10-20 % faster.
fn weight_grad_direct_suits(p: &Patch, o: usize, isa: Isa) -> bool {
    phases_fit(p, isa, WEIGHT_GRAD_MAX_PHASES_BYTES)
        && o.is_multiple_of(micro::register_cols(isa))
        && p.k() >= MIN_DIRECT_TAPS
}

/// Taps below which the weight gradient keeps im2col (see [`weight_grad_direct_suits`]).
const MIN_DIRECT_TAPS: usize = 64;

/// [`patches_weight_grad`] without a column matrix, as the transpose of
/// [`patches_matmul_direct`]: `dW^T (K x O) = sum_n taps(image_n) (K x wide) * grid_n^T
/// (wide x O)`, where tap l's row is the contiguous run of the image's stride phases that the
/// forward pass reads for it and `grid_n^T` is the grid laid out position by position on the
/// wide grid (zero on the taps' reach past each row). The kernel reads the taps' rows in place
/// through the same table, sums over positions in registers with the channels as columns, and
/// writes K x O once per image: no im2col, no packing. Ordered parts per thread, as the im2col
/// path's, so results are reproducible for a given number of threads.
fn patches_weight_grad_direct(
    isa: Isa,
    p: &Patch,
    n: usize,
    image: &[f32],
    grid: &[f32],
    o: usize,
) -> Vec<f32> {
    let (k, g, il) = (p.k(), p.grid(), p.image_len());
    let ph = Phases::of(p);
    let taps = ph.taps(p);
    let wide = p.oh * ph.wq;
    // Positions per kernel call: the call's taps (k x slice) and grid (slice x o) within a
    // quarter of L2, which every panel of taps and block of channels passes over again. One
    // call over the whole grid streamed them from L3 where the image is large and k small
    // (conv0: 25 taps over 8,000 positions).
    let slice = (TILE_BYTES / 4 / 4 / (k + o)).clamp(64, wide.max(64));
    let parts = weight_grad_parts(o * k, true, n);
    let partials: Vec<Vec<f32>> = (0..parts)
        .into_par_iter()
        .map(|part| {
            let mut acc_t = vec![0f32; k * o];
            let mut grid_t = vec![0f32; wide * o];
            let mut phases = unwritten_vec(ph.len(p));
            for ni in part * n / parts..(part + 1) * n / parts {
                ph.split(p, &image[ni * il..(ni + 1) * il], &mut phases);
                // Position (oy, ox) of channel oi at row oy * wq + ox; the reach columns keep
                // the zeros they were made with.
                let src = &grid[ni * o * g..(ni + 1) * o * g];
                for oy in 0..p.oh {
                    for ox in 0..p.ow {
                        let row = &mut grid_t[(oy * ph.wq + ox) * o..(oy * ph.wq + ox + 1) * o];
                        for (oi, v) in row.iter_mut().enumerate() {
                            *v = src[oi * g + oy * p.ow + ox];
                        }
                    }
                }
                // SAFETY: split writes every float of the phases.
                let planes =
                    unsafe { &*(phases.as_slice() as *const [MaybeUninit<f32>] as *const [f32]) };
                for j0 in (0..wide).step_by(slice) {
                    // SAFETY: isa was checked (weight_grad_direct_suits). A(l, j) =
                    // planes[taps[l] + j0 + j] for j0 + j < wide: the reads of the forward
                    // direct path; B is rows j0.. of grid_t (wide x o); acc_t is k x o; taps is
                    // a Table::padded over k offsets.
                    let ran = unsafe {
                        micro::sgemm_b_rows(
                            isa,
                            k,
                            o,
                            slice.min(wide - j0),
                            acc_t.as_mut_ptr(),
                            o,
                            ni > part * n / parts || j0 > 0,
                            planes.as_ptr().add(j0),
                            Table(taps.as_ptr()),
                            1,
                            grid_t.as_ptr().add(j0 * o),
                            Strided(o),
                        )
                    };
                    assert!(
                        ran,
                        "weight_grad_direct_suits admits only paths with a micro-kernel"
                    );
                }
            }
            acc_t
        })
        .collect();
    let total_t = sum_in_order(partials, k * o);
    let mut dw = vec![0f32; o * k];
    for (l, row) in total_t.chunks_exact(o.max(1)).enumerate() {
        for (oi, v) in row.iter().enumerate() {
            dw[oi * k + l] = *v;
        }
    }
    dw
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
    /// The kernels' instruction set (supported by this CPU).
    pub isa: Isa,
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
            Direction::Forward => patches_matmul(
                self.isa,
                &self.patch,
                n,
                x,
                w,
                self.grid_channels,
                b,
                self.act,
            ),
            Direction::Transposed => matmul_col2im(
                self.isa,
                &self.patch,
                n,
                x,
                w,
                self.grid_channels,
                b,
                self.act,
            ),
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
        let out = self.fwd(xs, n, ws, bs);
        Ok((CpuStorage::F32(out), self.out_shape(n)))
    }

    /// The gradient at the convolution's own output: `grad` through the fused activation.
    fn pre_act_grad(&self, res: &Tensor, grad: &Tensor) -> Result<Tensor> {
        match self.act {
            Some(a) => a.grad(res, grad),
            None => Ok(grad.clone()),
        }
    }

    /// Gradients of x, w and b (each only when it takes part in backprop). The input gradient
    /// runs beside the weight and bias gradients (`rayon::join`): each alone leaves a thread
    /// idle at its ends (the small layers have too few tiles for two), together they share
    /// the threads; each sum is computed as before, so the results are the same bits.
    fn grads(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: Option<&Tensor>,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let p = self.patch;
        let o = self.grid_channels;
        let n = x.dim(0)?;
        let grad = grad.contiguous()?;
        let (x, w) = (x.contiguous()?, w.contiguous()?);
        with_f32(&grad, |dy| {
            with_f32(&x, |xs| {
                with_f32(&w, |ws| {
                    let dx = || -> Option<Vec<f32>> {
                        x.track_op().then(|| match self.dir {
                            Direction::Forward => {
                                matmul_col2im(self.isa, &p, n, dy, ws, o, None, None)
                            }
                            Direction::Transposed => {
                                patches_matmul(self.isa, &p, n, dy, ws, o, None, None)
                            }
                        })
                    };
                    let dw_db = || -> (Option<Vec<f32>>, Option<Vec<f32>>) {
                        let dw = w.track_op().then(|| match self.dir {
                            Direction::Forward => patches_weight_grad(self.isa, &p, n, xs, dy, o),
                            Direction::Transposed => {
                                patches_weight_grad(self.isa, &p, n, dy, xs, o)
                            }
                        });
                        let db = b.filter(|b| b.track_op()).map(|_| {
                            let (c, g) = match self.dir {
                                Direction::Forward => (o, p.grid()),
                                Direction::Transposed => (p.c, p.h * p.w),
                            };
                            bias_grad(n, c, g, dy)
                        });
                        (dw, db)
                    };
                    let (dx, (dw, db)) = rayon::join(dx, dw_db);
                    let dx = dx
                        .map(|v| Tensor::from_vec(v, x.shape(), x.device()))
                        .transpose()?;
                    let dw = dw
                        .map(|v| Tensor::from_vec(v, w.shape(), w.device()))
                        .transpose()?;
                    let db = match (b, db) {
                        (Some(b), Some(v)) => Some(Tensor::from_vec(v, b.shape(), b.device())?),
                        _ => None,
                    };
                    Ok((dx, dw, db))
                })
            })
        })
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
        let (dx, dw, _) = self.grads(x, w, None, &self.pre_act_grad(res, grad)?)?;
        Ok((dx, dw))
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
        self.grads(x, w, Some(b), &self.pre_act_grad(res, grad)?)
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The tests' random numbers: a 64-bit LCG, `next(m)` in `0..m`.
    fn lcg(mut seed: u64) -> impl FnMut(usize) -> usize {
        move |m| {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 33) as usize % m
        }
    }

    /// `len` values in [-1, 1], in steps of 1/1000.
    fn values(next: &mut impl FnMut(usize) -> usize, len: usize) -> Vec<f32> {
        (0..len).map(|_| next(2001) as f32 / 1000.0 - 1.0).collect()
    }

    /// The patch of a `c x h x w` image padded by `(ph, pw)` before it and `(ah, aw)` after.
    fn padded_patch(
        c: usize,
        (h, w): (usize, usize),
        (kh, kw): (usize, usize),
        (sh, sw): (usize, usize),
        (ph, pw): (usize, usize),
        (ah, aw): (usize, usize),
    ) -> Patch {
        Patch {
            c,
            h,
            w,
            kh,
            kw,
            sh,
            sw,
            ph,
            pw,
            oh: (h + ph + ah - kh) / sh + 1,
            ow: (w + pw + aw - kw) / sw + 1,
        }
    }

    /// Every float of the stride phases is the image at its definition's place, or zero
    /// outside the image, for strides 1 to 3 (the stride-specialised copies and the generic
    /// one) and paddings on either side.
    #[test]
    fn phases_hold_the_image_at_their_definition() {
        let mut next = lcg(11);
        for case in 0..200 {
            let (sh, sw) = (1 + next(3), 1 + next(3));
            let (kh, kw) = (1 + next(5), 1 + next(5));
            let (ph, pw) = (next(kh), next(kw));
            let (h, w) = (kh + next(9), kw + next(13));
            let c = 1 + next(3);
            let p = padded_patch(c, (h, w), (kh, kw), (sh, sw), (ph, pw), (next(2), next(2)));
            let image = values(&mut next, c * h * w);
            let phases = Phases::of(&p);
            let mut out = unwritten_vec(phases.len(&p));
            phases.split(&p, &image, &mut out);
            // SAFETY: split writes every float (checked below against the definition).
            let out = unsafe { assume_written(out) };
            let plane = phases.plane();
            for ci in 0..c {
                for py in 0..sh {
                    for px in 0..sw {
                        for qy in 0..phases.hq {
                            for qx in 0..phases.wq {
                                let (iy, ix) = (qy * sh + py, qx * sw + px);
                                let want = if iy < ph || ix < pw || iy - ph >= h || ix - pw >= w {
                                    0.0
                                } else {
                                    image[(ci * h + iy - ph) * w + ix - pw]
                                };
                                let at = ((ci * sh + py) * sw + px) * plane + qy * phases.wq + qx;
                                assert_eq!(
                                    out[at], want,
                                    "case {case}: {p:?}, channel {ci}, phase ({py}, {px}), ({qy}, {qx})"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    /// The convolution by its definition, in f64.
    fn naive(p: &Patch, n: usize, image: &[f32], w: &[f32], o: usize, bias: &[f32]) -> Vec<f64> {
        let mut out = vec![0f64; n * o * p.grid()];
        for ni in 0..n {
            for oi in 0..o {
                for oy in 0..p.oh {
                    for ox in 0..p.ow {
                        let mut sum = bias[oi] as f64;
                        for c in 0..p.c {
                            for ky in 0..p.kh {
                                for kx in 0..p.kw {
                                    let (iy, ix) = (oy * p.sh + ky, ox * p.sw + kx);
                                    if iy < p.ph
                                        || ix < p.pw
                                        || iy - p.ph >= p.h
                                        || ix - p.pw >= p.w
                                    {
                                        continue;
                                    }
                                    let v = image[ni * p.image_len()
                                        + (c * p.h + iy - p.ph) * p.w
                                        + ix
                                        - p.pw];
                                    let wv = w[((oi * p.c + c) * p.kh + ky) * p.kw + kx];
                                    sum += v as f64 * wv as f64;
                                }
                            }
                        }
                        out[(ni * o + oi) * p.grid() + oy * p.ow + ox] = sum;
                    }
                }
            }
        }
        out
    }

    #[test]
    fn both_paths_match_the_definition_on_ragged_geometries() {
        let mut next = lcg(11);
        for case in 0..80 {
            let (kh, kw) = (1 + next(5), 1 + next(5));
            let (sh, sw) = (1 + next(4), 1 + next(4));
            let (ph, pw) = (next(kh), next(kw));
            let (c, o, n) = (1 + next(6), 1 + next(20), 1 + next(3));
            // Padding after the image from 0 to the same as before (asymmetric grids).
            let (ah, aw) = (next(ph + 1), next(pw + 1));
            let h = kh + next(17);
            // The last 20 cases have grids 48 or 96 wide: the direct path's in-place rows.
            let w = if case < 60 {
                kw + next(23)
            } else {
                ((48 * (1 + next(2)) - 1) * sw + kw + next(sw))
                    .saturating_sub(pw + aw)
                    .max(1)
            };
            let p = padded_patch(c, (h, w), (kh, kw), (sh, sw), (ph, pw), (ah, aw));
            let image = values(&mut next, n * p.image_len());
            let wt = values(&mut next, o * p.k());
            let bias = values(&mut next, o);
            let want = naive(&p, n, &image, &wt, o, &bias);
            let check = |got: &[f32], path: &str| {
                assert_eq!(got.len(), want.len());
                for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                    assert!(
                        (*g as f64 - w).abs() < 1e-4 * (1.0 + w.abs()),
                        "case {case} {path} {p:?} n {n} o {o} at {i}: {g} vs {w}"
                    );
                }
            };
            for isa in Isa::available() {
                check(
                    &patches_matmul_im2col(isa, &p, n, &image, &wt, o, Some(&bias)),
                    &format!("{isa} im2col"),
                );
                // What the op runs: direct where it suits, im2col elsewhere.
                check(
                    &patches_matmul(isa, &p, n, &image, &wt, o, Some(&bias), None),
                    &format!("{isa} chosen"),
                );
                if !isa.has_micro_kernel() {
                    continue;
                }
                check(
                    &patches_matmul_direct(isa, &p, n, &image, &wt, o, Some(&bias), None),
                    &format!("{isa} direct"),
                );
                // The fused activation, applied where each path writes its output.
                let relu =
                    patches_matmul_direct(isa, &p, n, &image, &wt, o, Some(&bias), Some(Act::Relu));
                for (i, (g, w)) in relu.iter().zip(&want).enumerate() {
                    assert!(
                        (*g as f64 - w.max(0.0)).abs() < 1e-4 * (1.0 + w.abs()),
                        "case {case} {isa} direct+relu {p:?} at {i}: {g} vs {w}"
                    );
                }
            }
        }
    }

    #[test]
    fn the_weight_gradient_matches_its_definition_on_ragged_geometries() {
        let mut next = lcg(5);
        for case in 0..60 {
            let (kh, kw) = (1 + next(6), 1 + next(6));
            let (sh, sw) = (1 + next(4), 1 + next(4));
            let (ph, pw) = (next(kh), next(kw));
            let (c, o, n) = (1 + next(5), 1 + next(19), 1 + next(5));
            let (ah, aw) = (next(ph + 1), next(pw + 1));
            let (h, w) = (kh + next(20), kw + next(40));
            let p = padded_patch(c, (h, w), (kh, kw), (sh, sw), (ph, pw), (ah, aw));
            let g = p.grid();
            let image = values(&mut next, n * p.image_len());
            let grid = values(&mut next, n * o * g);
            // Small grids (several images per GEMM) and large ones (tiles of rows), every stride.
            let want = naive_weight_grad(&p, n, &image, &grid, o);
            for isa in Isa::available() {
                let got = patches_weight_grad(isa, &p, n, &image, &grid, o);
                assert_eq!(got.len(), want.len());
                for (i, (gv, wv)) in got.iter().zip(&want).enumerate() {
                    // Sums of n * g products of numbers below 1 in f32.
                    assert!(
                        (*gv as f64 - wv).abs() < 1e-5 * (n * g) as f64 * (1.0 + wv.abs()),
                        "case {case} {isa} {p:?} n {n} o {o} at {i}: {gv} vs {wv}"
                    );
                }
            }
        }
    }

    /// dW[oi][tap] by its definition, in f64: the sum over images and grid positions of the
    /// grid times the tap's input.
    fn naive_weight_grad(p: &Patch, n: usize, image: &[f32], grid: &[f32], o: usize) -> Vec<f64> {
        let (k, g, il) = (p.k(), p.grid(), p.image_len());
        let mut want = vec![0f64; o * k];
        for ni in 0..n {
            for oi in 0..o {
                for oy in 0..p.oh {
                    for ox in 0..p.ow {
                        let gv = grid[(ni * o + oi) * g + oy * p.ow + ox] as f64;
                        for ci in 0..p.c {
                            for ky in 0..p.kh {
                                for kx in 0..p.kw {
                                    let (iy, ix) = (oy * p.sh + ky, ox * p.sw + kx);
                                    if iy < p.ph
                                        || ix < p.pw
                                        || iy - p.ph >= p.h
                                        || ix - p.pw >= p.w
                                    {
                                        continue;
                                    }
                                    let v = image
                                        [ni * il + (ci * p.h + iy - p.ph) * p.w + ix - p.pw]
                                        as f64;
                                    want[oi * k + (ci * p.kh + ky) * p.kw + kx] += gv * v;
                                }
                            }
                        }
                    }
                }
            }
        }
        want
    }

    #[test]
    fn the_direct_weight_gradient_matches_its_definition_where_it_runs() {
        let mut next = lcg(11);
        let mut ran = 0;
        for case in 0..24 {
            let (kh, kw) = (3 + next(3), 3 + next(3));
            let (sh, sw) = (1 + next(2), 1 + next(2));
            let (ph, pw) = (next(kh), next(kw));
            let (c, o, n) = (8 + next(4), 16 * (1 + next(3)), 1 + next(4));
            let (ah, aw) = (next(ph + 1), next(pw + 1));
            let (h, w) = (kh + 22 + next(20), kw + 24 + next(40));
            let p = padded_patch(c, (h, w), (kh, kw), (sh, sw), (ph, pw), (ah, aw));
            let image = values(&mut next, n * p.image_len());
            let grid = values(&mut next, n * o * p.grid());
            let want = naive_weight_grad(&p, n, &image, &grid, o);
            for isa in Isa::available() {
                if images_per_gemm(&p, p.k()) != 1 || !weight_grad_direct_suits(&p, o, isa) {
                    continue;
                }
                ran += 1;
                let got = patches_weight_grad_direct(isa, &p, n, &image, &grid, o);
                assert_eq!(got, patches_weight_grad(isa, &p, n, &image, &grid, o));
                for (i, (gv, wv)) in got.iter().zip(&want).enumerate() {
                    assert!(
                        (*gv as f64 - wv).abs() < 1e-5 * (n * p.grid()) as f64 * (1.0 + wv.abs()),
                        "case {case} {isa} {p:?} n {n} o {o} at {i}: {gv} vs {wv}"
                    );
                }
            }
        }
        // Every case has a grid past GROUP_COLS and channels in whole 16-column blocks.
        let sixteen = Isa::available()
            .into_iter()
            .filter(|i| i.has_micro_kernel() && micro::register_cols(*i) == 16)
            .count();
        assert!(ran >= 24 * sixteen, "the direct path ran on {ran} cases");
    }

    /// col2im(W^T * grid) by its definition, in f64: every grid position scatters its taps.
    fn naive_scatter(
        p: &Patch,
        n: usize,
        grid: &[f32],
        w: &[f32],
        o: usize,
        bias: &[f32],
    ) -> Vec<f64> {
        let il = p.image_len();
        let mut out = vec![0f64; n * il];
        for ni in 0..n {
            for c in 0..p.c {
                out[ni * il + c * p.h * p.w..ni * il + (c + 1) * p.h * p.w].fill(bias[c] as f64);
            }
            for oi in 0..o {
                for oy in 0..p.oh {
                    for ox in 0..p.ow {
                        let gv = grid[(ni * o + oi) * p.grid() + oy * p.ow + ox] as f64;
                        for c in 0..p.c {
                            for ky in 0..p.kh {
                                for kx in 0..p.kw {
                                    let (iy, ix) = (oy * p.sh + ky, ox * p.sw + kx);
                                    if iy < p.ph
                                        || ix < p.pw
                                        || iy - p.ph >= p.h
                                        || ix - p.pw >= p.w
                                    {
                                        continue;
                                    }
                                    let wv = w[oi * p.k() + (c * p.kh + ky) * p.kw + kx] as f64;
                                    out[ni * il + (c * p.h + iy - p.ph) * p.w + ix - p.pw] +=
                                        gv * wv;
                                }
                            }
                        }
                    }
                }
            }
        }
        out
    }

    #[test]
    fn transposed_paths_match_the_definition_on_every_instruction_set() {
        let mut next = lcg(23);
        let mut direct_cases = 0;
        for case in 0..60 {
            let (kh, kw) = (1 + next(6), 1 + next(6));
            let (sh, sw) = (1 + next(4), 1 + next(4));
            let (ph, pw) = (next(kh), next(kw));
            // Image channels from 8 up half of the time: what the phase path takes.
            let c = if case % 2 == 0 {
                8 + next(9)
            } else {
                1 + next(7)
            };
            let (o, n) = (1 + next(12), 1 + next(3));
            let (gh, gw) = (1 + next(9), 1 + next(21));
            let (oph, opw) = (next(sh), next(sw));
            // The transposed convolution's output; the grid is its input.
            let (h, w) = ((gh - 1) * sh + kh + oph, (gw - 1) * sw + kw + opw);
            if h <= 2 * ph || w <= 2 * pw {
                continue;
            }
            let (h, w) = (h - 2 * ph, w - 2 * pw);
            let p = Patch {
                c,
                h,
                w,
                kh,
                kw,
                sh,
                sw,
                ph,
                pw,
                oh: gh,
                ow: gw,
            };
            let grid = values(&mut next, n * o * p.grid());
            let wt = values(&mut next, o * p.k());
            let bias = values(&mut next, c);
            let want = naive_scatter(&p, n, &grid, &wt, o, &bias);
            for isa in Isa::available() {
                let direct = scatter_direct_suits(&p, o, isa);
                direct_cases += direct as usize;
                let runs = [
                    (
                        "chosen",
                        matmul_col2im(isa, &p, n, &grid, &wt, o, Some(&bias), None),
                    ),
                    (
                        "tiles",
                        matmul_col2im_tiles(isa, &p, n, &grid, &wt, o, Some(&bias)),
                    ),
                ];
                for (path, got) in runs {
                    assert_eq!(got.len(), want.len());
                    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                        assert!(
                            (*g as f64 - w).abs() < 1e-4 * (1.0 + w.abs()),
                            "case {case} {isa} {path} (direct {direct}) {p:?} n {n} o {o} at {i}: {g} vs {w}"
                        );
                    }
                }
            }
        }
        // The phase path was taken on every instruction set with a micro-kernel.
        let with_kernel = Isa::available()
            .into_iter()
            .filter(|i| i.has_micro_kernel())
            .count();
        assert!(
            with_kernel == 0 || direct_cases >= 10 * with_kernel,
            "phase path ran {direct_cases} times"
        );
    }
}
