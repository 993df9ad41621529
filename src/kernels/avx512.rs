//! An AVX-512 SGEMM for the convolutions' shape: `dst (m x n) = A (m x k) * B (k x n)` with B's
//! columns contiguous (an im2col tile or a grid), m small (output channels: 1 to 128) and n
//! large (grid positions).
//!
//! Why not the `gemm` crate here: it stores the problem column-major, so for these shapes it
//! repacks the whole column matrix (B) on every call, and its 48 x 8 register tile then runs
//! along the grid with m = 32 or 64 channels filling 8-row panels. The column matrix is already
//! in the order a kernel wants (rows of contiguous positions), so this kernel reads it where
//! im2col wrote it, broadcasts A's entries straight from the weights, and keeps a 8 x 48 block
//! of the output (8 channels x 48 positions, 24 registers) in registers over the whole sum.
//! Batch-1 inference is where this matters: packing was ~12 % of an encode.

use std::arch::x86_64::*;

use super::micro::{Rows, BLOCK_COLS, PREFETCH_ROWS};

/// `dst (m x n, row stride dst_rs) = [dst +] A * B`, where
/// `A(i, l) = a[a_rows.offset(i) + l * a_cs]`
/// and `B(l, j) = b[rows.offset(l) + j]`.
///
/// # Safety
/// The CPU supports AVX-512F; every element named above lies inside its allocation (a
/// [`super::micro::Table`] from `Table::padded` over k offsets), and `dst` does not overlap `a`
/// or `b`.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm_b_rows<A: Rows, B: Rows>(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
    a: *const f32,
    a_rows: A,
    a_cs: usize,
    b: *const f32,
    rows: B,
) {
    let op = Operands {
        k,
        dst_rs,
        accumulate,
        a_rows,
        a_cs,
        rows,
    };
    // Every row panel of A passes over one 48-column block of B before the next block: the
    // block (k x 48) stays in L2, close to the core, while A's panels stream.
    let mut j = 0;
    while j < n {
        let width = (n - j).min(BLOCK_COLS);
        let mut i = 0;
        while i < m {
            // SAFETY: rows [i, i + R) of A and dst lie inside m rows, columns [j, j + width)
            // inside n (the caller's contract).
            i += unsafe {
                let (d, b) = (dst.add(i * dst_rs + j), b.add(j));
                match (m - i, width == BLOCK_COLS) {
                    (8.., true) => op.block::<8, true>(width, d, a, i, b),
                    (8.., false) => op.block::<8, false>(width, d, a, i, b),
                    (4..=7, _) => op.block::<4, false>(width, d, a, i, b),
                    (2..=3, _) => op.block::<2, false>(width, d, a, i, b),
                    _ => op.block::<1, false>(width, d, a, i, b),
                }
            };
        }
        j += width;
    }
}

/// The strides and flags shared by every block of one product.
#[derive(Clone, Copy)]
struct Operands<A, B> {
    k: usize,
    dst_rs: usize,
    accumulate: bool,
    a_rows: A,
    a_cs: usize,
    rows: B,
}

impl<A: Rows, B: Rows> Operands<A, B> {
    /// One `R x width` block (width <= 48; all 48 when `FULL`), summed over all of k in
    /// registers.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn block<const R: usize, const FULL: bool>(
        &self,
        width: usize,
        dst: *mut f32,
        a: *const f32,
        i0: usize,
        b: *const f32,
    ) -> usize {
        let lanes = |v: usize| -> __mmask16 {
            let w = width.saturating_sub(16 * v).min(16);
            ((1u32 << w) - 1) as __mmask16
        };
        let masks = [lanes(0), lanes(1), lanes(2)];
        let load = |p: *const f32, v: usize| -> __m512 {
            // SAFETY: lanes past `width` are masked off (never read); the rest are inside the
            // row (caller's contract).
            unsafe {
                if FULL {
                    _mm512_loadu_ps(p.add(16 * v))
                } else {
                    _mm512_maskz_loadu_ps(masks[v], p.add(16 * v))
                }
            }
        };
        let mut acc = [[_mm512_setzero_ps(); 3]; R];
        if self.accumulate {
            for (r, row) in acc.iter_mut().enumerate() {
                for (v, x) in row.iter_mut().enumerate() {
                    // SAFETY: row r of this block of dst.
                    *x = load(unsafe { dst.add(r * self.dst_rs) }, v);
                }
            }
        }
        // Where each of the panel's rows of A starts.
        let arow: [*const f32; R] =
            std::array::from_fn(|r| a.wrapping_add(self.a_rows.offset(i0 + r)));
        for l in 0..self.k {
            // SAFETY: row l of B at this block's columns.
            let bp = unsafe { b.add(self.rows.offset(l)) };
            // Rows of B are a page apart or more: the hardware prefetchers do not follow them.
            let ahead = b.wrapping_add(self.rows.offset(l + PREFETCH_ROWS)) as *const i8;
            _mm_prefetch::<_MM_HINT_T0>(ahead);
            _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(64));
            _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(128));
            let bv = [load(bp, 0), load(bp, 1), load(bp, 2)];
            for (r, row) in acc.iter_mut().enumerate() {
                // SAFETY: A(r, l) of this panel.
                let av = _mm512_set1_ps(unsafe { *arow[r].add(l * self.a_cs) });
                for (x, bv) in row.iter_mut().zip(bv) {
                    *x = _mm512_fmadd_ps(av, bv, *x);
                }
            }
        }
        for (r, row) in acc.iter().enumerate() {
            // SAFETY: row r of this block of dst; masked lanes are not written.
            let d = unsafe { dst.add(r * self.dst_rs) };
            for (v, x) in row.iter().enumerate() {
                unsafe {
                    if FULL {
                        _mm512_storeu_ps(d.add(16 * v), *x)
                    } else {
                        _mm512_mask_storeu_ps(d.add(16 * v), masks[v], *x)
                    }
                }
            }
        }
        R
    }
}
