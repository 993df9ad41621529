//! The AVX2 + FMA kernel of [`super::micro`]: the AVX-512 kernel's structure on 8-lane
//! vectors. With 16 registers, a block is up to 6 rows x 16 columns (12 accumulators, two
//! vectors of B, one broadcast of A): the classic Haswell tile. Column blocks of 16 divide
//! [`super::micro::BLOCK_COLS`], so grids the AVX-512 kernel runs without ragged blocks run
//! without them here too.

use std::arch::x86_64::*;

use super::micro::{Rows, PREFETCH_ROWS};

/// Columns per register block: two 8-lane vectors.
const COLS: usize = 16;

/// `dst (m x n, row stride dst_rs) = [dst +] A * B`, where
/// `A(i, l) = a[a_rows.offset(i) + l * a_cs]`
/// and `B(l, j) = b[rows.offset(l) + j]`.
///
/// # Safety
/// The CPU supports AVX2 and FMA; every element named above lies inside its allocation (a
/// [`super::micro::Table`] from `Table::padded` over k offsets), and `dst` does not overlap `a`
/// or `b`.
#[target_feature(enable = "avx2,fma")]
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
    // As in the AVX-512 kernel: every row panel of A passes over one column block of B (k x 16,
    // in L2) before the next block.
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

impl<A: Rows, B: Rows> Operands<A, B> {
    /// One `R x width` block (width <= 16; all 16 when `FULL`), summed over all of k in
    /// registers.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn block<const R: usize, const FULL: bool>(
        &self,
        width: usize,
        dst: *mut f32,
        a: *const f32,
        i0: usize,
        b: *const f32,
    ) -> usize {
        let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let masks = [
            _mm256_cmpgt_epi32(_mm256_set1_epi32(width as i32), lane),
            _mm256_cmpgt_epi32(_mm256_set1_epi32(width as i32 - 8), lane),
        ];
        let load = |p: *const f32, v: usize| -> __m256 {
            // SAFETY: lanes past `width` are masked off (never read, never fault); the rest
            // are inside the row (caller's contract).
            unsafe {
                if FULL {
                    _mm256_loadu_ps(p.add(8 * v))
                } else {
                    _mm256_maskload_ps(p.add(8 * v), masks[v])
                }
            }
        };
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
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
            _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(63));
            let bv = [load(bp, 0), load(bp, 1)];
            for (r, row) in acc.iter_mut().enumerate() {
                // SAFETY: A(r, l) of this panel.
                let av = _mm256_set1_ps(unsafe { *arow[r].add(l * self.a_cs) });
                for (x, bv) in row.iter_mut().zip(bv) {
                    *x = _mm256_fmadd_ps(av, bv, *x);
                }
            }
        }
        for (r, row) in acc.iter().enumerate() {
            // SAFETY: row r of this block of dst; masked lanes are not written.
            let d = unsafe { dst.add(r * self.dst_rs) };
            for (v, x) in row.iter().enumerate() {
                unsafe {
                    if FULL {
                        _mm256_storeu_ps(d.add(8 * v), *x)
                    } else {
                        _mm256_maskstore_ps(d.add(8 * v), masks[v], *x)
                    }
                }
            }
        }
        R
    }
}
