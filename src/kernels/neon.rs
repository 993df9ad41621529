//! The aarch64 NEON kernel of [`super::micro`]: the AVX-512 kernel's structure on 4-lane
//! vectors. With 32 registers, a block is up to 6 rows x 16 columns (24 accumulators, four
//! vectors of B, one of A): every B vector loaded feeds six fused multiply-adds. NEON has no
//! masked loads, so a ragged block (fewer than 16 columns) goes through a zero-padded copy of
//! its part of each row; the grids' row widths keep those to the edges.

use std::arch::aarch64::*;

use super::micro::Rows;

/// Columns per register block: four 4-lane vectors.
const COLS: usize = 16;

/// `dst (m x n, row stride dst_rs) = [dst +] A * B`, where
/// `A(i, l) = a[a_rows.offset(i) + l * a_cs]`
/// and `B(l, j) = b[rows.offset(l) + j]`.
///
/// # Safety
/// The CPU supports NEON; every element named above lies inside its allocation (a
/// [`super::micro::Table`] from `Table::padded` over k offsets), and `dst` does not overlap `a`
/// or `b`.
#[target_feature(enable = "neon")]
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
    let mut j = 0;
    while j < n {
        let width = (n - j).min(COLS);
        let mut i = 0;
        while i < m {
            // SAFETY: rows [i, i + R) of A and dst lie inside m rows, columns [j, j + width)
            // inside n (the caller's contract).
            i += unsafe {
                let (d, b) = (dst.add(i * dst_rs + j), b.add(j));
                match (m - i, width == COLS) {
                    (6.., true) => op.block::<6, true>(width, d, a, i, b),
                    (6.., false) => op.block::<6, false>(width, d, a, i, b),
                    (4..=5, _) => op.block::<4, false>(width, d, a, i, b),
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

/// Four vectors from `p`: all 16 floats when `FULL`, else the first `width` (the rest zero).
///
/// # Safety
/// `p` names `width` (or 16 when `FULL`) readable floats.
#[target_feature(enable = "neon")]
#[inline]
unsafe fn load4<const FULL: bool>(p: *const f32, width: usize) -> [float32x4_t; 4] {
    // SAFETY: the caller's contract; the ragged case reads only `width` floats.
    unsafe {
        if FULL {
            [
                vld1q_f32(p),
                vld1q_f32(p.add(4)),
                vld1q_f32(p.add(8)),
                vld1q_f32(p.add(12)),
            ]
        } else {
            let mut buf = [0f32; COLS];
            std::ptr::copy_nonoverlapping(p, buf.as_mut_ptr(), width);
            let q = buf.as_ptr();
            [
                vld1q_f32(q),
                vld1q_f32(q.add(4)),
                vld1q_f32(q.add(8)),
                vld1q_f32(q.add(12)),
            ]
        }
    }
}

impl<A: Rows, B: Rows> Operands<A, B> {
    /// One `R x width` block (width <= 16; all 16 when `FULL`), summed over all of k in
    /// registers.
    #[target_feature(enable = "neon")]
    #[inline]
    unsafe fn block<const R: usize, const FULL: bool>(
        &self,
        width: usize,
        dst: *mut f32,
        a: *const f32,
        i0: usize,
        b: *const f32,
    ) -> usize {
        let mut acc = [[vdupq_n_f32(0.0); 4]; R];
        if self.accumulate {
            for (r, row) in acc.iter_mut().enumerate() {
                // SAFETY: row r of this block of dst.
                *row = unsafe { load4::<FULL>(dst.add(r * self.dst_rs), width) };
            }
        }
        // Where each of the panel's rows of A starts.
        let arow: [*const f32; R] =
            std::array::from_fn(|r| a.wrapping_add(self.a_rows.offset(i0 + r)));
        for l in 0..self.k {
            // SAFETY: row l of B at this block's columns.
            let bv = unsafe { load4::<FULL>(b.add(self.rows.offset(l)), width) };
            for (r, row) in acc.iter_mut().enumerate() {
                // SAFETY: A(r, l) of this panel.
                let av = unsafe { *arow[r].add(l * self.a_cs) };
                for (x, bv) in row.iter_mut().zip(bv) {
                    *x = vfmaq_n_f32(*x, bv, av);
                }
            }
        }
        for (r, row) in acc.iter().enumerate() {
            // SAFETY: row r of this block of dst: its first `width` floats.
            unsafe {
                let d = dst.add(r * self.dst_rs);
                if FULL {
                    for (v, x) in row.iter().enumerate() {
                        vst1q_f32(d.add(4 * v), *x);
                    }
                } else {
                    let mut buf = [0f32; COLS];
                    for (v, x) in row.iter().enumerate() {
                        vst1q_f32(buf.as_mut_ptr().add(4 * v), *x);
                    }
                    std::ptr::copy_nonoverlapping(buf.as_ptr(), d, width);
                }
            }
        }
        R
    }
}
