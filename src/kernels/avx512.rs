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
use std::sync::OnceLock;

/// Positions per register block: three 16-lane vectors.
pub(crate) const BLOCK_COLS: usize = 48;

/// How many rows of B ahead of the sum to prefetch.
const PREFETCH_ROWS: usize = 8;

/// Whether [`sgemm_b_rows`] beats the `gemm` crate on `n` columns and `k` sums. Measured
/// single-threaded on the paper network's layers (AVX-512, 2.6 GHz): 10-40 % faster at
/// k <= 800 with 480 or more columns per tile; 6-15 % slower at k = 1600-3200 (B's block then
/// falls out of L2's fast reach) or with under ~200 columns (masked tails), where the crate's
/// packing pays for itself.
pub(crate) fn suits(n: usize, k: usize) -> bool {
    k <= 1024 && n >= 192
}

/// Whether this CPU runs [`sgemm_b_rows`] (checked once).
pub(crate) fn available() -> bool {
    static AVAILABLE: OnceLock<bool> = OnceLock::new();
    *AVAILABLE.get_or_init(|| std::arch::is_x86_feature_detected!("avx512f"))
}

/// Where row `l` of B starts, in floats from B's start.
pub(crate) trait Rows: Copy {
    fn offset(&self, l: usize) -> usize;
}

/// Rows `stride` floats apart (an im2col tile, a grid).
#[derive(Clone, Copy)]
pub(crate) struct Strided(pub usize);

impl Rows for Strided {
    #[inline(always)]
    fn offset(&self, l: usize) -> usize {
        l * self.0
    }
}

/// Rows anywhere, from a table (a convolution's taps in its stride phases: see
/// `conv::patches_matmul_direct`), made by [`Table::padded`].
#[derive(Clone, Copy)]
pub(crate) struct Table(pub *const usize);

impl Table {
    /// `offsets` as a table needs them: followed by [`PREFETCH_ROWS`] copies of the last, which
    /// the kernel reads to prefetch past the final row.
    pub(crate) fn padded(mut offsets: Vec<usize>) -> Vec<usize> {
        let last = offsets.last().copied().unwrap_or(0);
        offsets.resize(offsets.len() + PREFETCH_ROWS, last);
        offsets
    }
}

impl Rows for Table {
    #[inline(always)]
    fn offset(&self, l: usize) -> usize {
        // SAFETY: the table covers every row the kernel asks for (its contract).
        unsafe { *self.0.add(l) }
    }
}

/// `dst (m x n, row stride dst_rs) = [dst +] A * B`, where `A(i, l) = a[i * a_rs + l * a_cs]`
/// and `B(l, j) = b[rows.offset(l) + j]`.
///
/// # Safety
/// The CPU supports AVX-512F ([`available`]); every element named above lies inside its
/// allocation (a [`Table`] from [`Table::padded`] over k offsets), and `dst` does not overlap `a`
/// or `b`.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm_b_rows<B: Rows>(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
    a: *const f32,
    a_rs: usize,
    a_cs: usize,
    b: *const f32,
    rows: B,
) {
    let op = Operands {
        k,
        dst_rs,
        accumulate,
        a_rs,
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
                let (d, a, b) = (dst.add(i * dst_rs + j), a.add(i * a_rs), b.add(j));
                match (m - i, width == BLOCK_COLS) {
                    (8.., true) => op.block::<8, true>(width, d, a, b),
                    (8.., false) => op.block::<8, false>(width, d, a, b),
                    (4..=7, _) => op.block::<4, false>(width, d, a, b),
                    (2..=3, _) => op.block::<2, false>(width, d, a, b),
                    _ => op.block::<1, false>(width, d, a, b),
                }
            };
        }
        j += width;
    }
}

/// The strides and flags shared by every block of one product.
#[derive(Clone, Copy)]
struct Operands<B> {
    k: usize,
    dst_rs: usize,
    accumulate: bool,
    a_rs: usize,
    a_cs: usize,
    rows: B,
}

impl<B: Rows> Operands<B> {
    /// One `R x width` block (width <= 48; all 48 when `FULL`), summed over all of k in
    /// registers.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn block<const R: usize, const FULL: bool>(
        &self,
        width: usize,
        dst: *mut f32,
        a: *const f32,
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
                let av = _mm512_set1_ps(unsafe { *a.add(r * self.a_rs + l * self.a_cs) });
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

#[cfg(test)]
mod tests {
    use super::*;

    #[allow(clippy::too_many_arguments)] // the kernel's own signature, as the reference
    fn naive(
        m: usize,
        n: usize,
        k: usize,
        a: &[f32],
        a_rs: usize,
        a_cs: usize,
        b: &[f32],
        b_rs: usize,
    ) -> Vec<f64> {
        let mut out = vec![0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                out[i * n + j] = (0..k)
                    .map(|l| a[i * a_rs + l * a_cs] as f64 * b[l * b_rs + j] as f64)
                    .sum();
            }
        }
        out
    }

    #[test]
    fn matches_a_plain_sum_on_ragged_shapes_both_weight_layouts_and_accumulating() {
        if !available() {
            eprintln!("no AVX-512 here: nothing to test");
            return;
        }
        let mut seed = 7u64;
        let mut next = move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        };
        for &(m, n, k) in &[
            (1, 1, 1),
            (3, 47, 5),
            (8, 48, 9),
            (13, 100, 33),
            (32, 97, 160),
            (17, 200, 1),
        ] {
            let b_rs = n + 3;
            let b: Vec<f32> = (0..k * b_rs).map(|_| next()).collect();
            let a_rows: Vec<f32> = (0..m * k).map(|_| next()).collect();
            // A stored row-major (weights O x K) and column-major (transposed weights).
            for (a_rs, a_cs) in [(k, 1), (1, m)] {
                let a: Vec<f32> = if a_cs == 1 {
                    a_rows.clone()
                } else {
                    let mut t = vec![0f32; m * k];
                    for i in 0..m {
                        for l in 0..k {
                            t[l * m + i] = a_rows[i * k + l];
                        }
                    }
                    t
                };
                let want = naive(m, n, k, &a, a_rs, a_cs, &b, b_rs);
                for accumulate in [false, true] {
                    let dst_rs = n + 5;
                    let start: Vec<f32> = (0..m * dst_rs).map(|_| next()).collect();
                    let mut dst = start.clone();
                    // SAFETY: AVX-512 checked above; all operands sized for their strides.
                    unsafe {
                        sgemm_b_rows(
                            m,
                            n,
                            k,
                            dst.as_mut_ptr(),
                            dst_rs,
                            accumulate,
                            a.as_ptr(),
                            a_rs,
                            a_cs,
                            b.as_ptr(),
                            Strided(b_rs),
                        )
                    };
                    for i in 0..m {
                        for j in 0..dst_rs {
                            let got = dst[i * dst_rs + j];
                            if j >= n {
                                assert_eq!(
                                    got,
                                    start[i * dst_rs + j],
                                    "wrote past n at ({i}, {j})"
                                );
                                continue;
                            }
                            let base = if accumulate {
                                start[i * dst_rs + j] as f64
                            } else {
                                0.0
                            };
                            let w = want[i * n + j] + base;
                            assert!(
                                (got as f64 - w).abs() < 1e-4 * (1.0 + w.abs()),
                                "{m}x{n}x{k} ({i}, {j}): {got} vs {w}"
                            );
                        }
                    }
                }
            }
        }
    }
}
