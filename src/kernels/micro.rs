//! The register-blocked SGEMM behind the direct convolutions, the transposed convolutions by
//! phase and the GEMM tiles whose column matrix is read in place: `dst (m x n) = [dst +] A * B`
//! with B's rows contiguous runs of positions, m small (channels) and n large (positions).
//! One kernel per instruction set (`avx512`, `avx2`, `neon`), the same structure in each:
//! a block of output rows x columns stays in registers over the whole sum, A's entries are
//! broadcast from the weights where they lie, B's rows are read where im2col or the phase
//! split wrote them. [`sgemm_b_rows`] runs the one [`Isa`] names.

use super::isa::Isa;

/// Positions per column block, all instruction sets: 48 = three 16-lane vectors, six 8-lane,
/// twelve 4-lane. A grid row of a multiple of this has no ragged block (the direct
/// convolution's in-place rows).
pub(crate) const BLOCK_COLS: usize = 48;

/// Columns of one register block of `isa`'s kernel: a product whose n is a multiple of this
/// has no ragged block.
pub(crate) fn register_cols(isa: Isa) -> usize {
    match isa {
        Isa::Avx512 => BLOCK_COLS,
        _ => 16,
    }
}

/// How many rows of B ahead of the sum to prefetch.
pub(crate) const PREFETCH_ROWS: usize = 8;

/// Whether [`sgemm_b_rows`] beats the `gemm` crate on `n` columns and `k` sums. Measured
/// single-threaded on the paper network's layers (AVX-512, 2.6 GHz): 10-40 % faster at
/// k <= 800 with 480 or more columns per tile; 6-15 % slower at k = 1600-3200 (B's block then
/// falls out of L2's fast reach) or with under ~200 columns (masked tails), where the crate's
/// packing pays for itself. The other instruction sets use the same bounds (not tuned apart).
pub(crate) fn suits(n: usize, k: usize) -> bool {
    k <= 1024 && n >= 192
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
    /// the kernels read to prefetch past the final row.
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

/// `dst (m x n, row stride dst_rs) = [dst +] A * B` on `isa`'s kernel, where
/// `A(i, l) = a[a_rows.offset(i) + l * a_cs]` and `B(l, j) = b[rows.offset(l) + j]`: A's rows
/// strided (weights) or from a table (taps, for the weight gradient), B's the same. Returns false
/// (and touches nothing) when `isa` has no such kernel ([`Isa::has_micro_kernel`]).
///
/// # Safety
/// `isa` is supported by this CPU ([`Isa::supported`]); every element named above lies inside
/// its allocation (a [`Table`] from [`Table::padded`] over k offsets), and `dst` does not
/// overlap `a` or `b`.
#[allow(clippy::too_many_arguments)]
#[inline]
pub(crate) unsafe fn sgemm_b_rows<A: Rows, B: Rows>(
    isa: Isa,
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
) -> bool {
    // SAFETY (each arm): the caller's contract, and isa is supported.
    match isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe {
            super::avx512::sgemm_b_rows(m, n, k, dst, dst_rs, accumulate, a, a_rows, a_cs, b, rows)
        },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe {
            super::avx2::sgemm_b_rows(m, n, k, dst, dst_rs, accumulate, a, a_rows, a_cs, b, rows)
        },
        #[cfg(target_arch = "aarch64")]
        Isa::Neon => unsafe {
            super::neon::sgemm_b_rows(m, n, k, dst, dst_rs, accumulate, a, a_rows, a_cs, b, rows)
        },
        _ => return false,
    }
    true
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
    fn every_kernel_here_matches_a_plain_sum_on_ragged_shapes_every_layout_and_accumulating() {
        let isas: Vec<Isa> = Isa::available()
            .into_iter()
            .filter(|i| i.has_micro_kernel())
            .collect();
        eprintln!("micro-kernels tested: {isas:?}");
        #[cfg(target_arch = "aarch64")]
        assert!(isas.contains(&Isa::Neon), "aarch64 always has NEON");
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
            (6, 16, 3),
            (7, 17, 4),
            (13, 100, 33),
            (32, 97, 160),
            (17, 200, 1),
            (5, 53, 12),
            // Long sums.
            (7, 33, 300),
            (6, 16, 129),
        ] {
            let b_rs = n + 3;
            let b: Vec<f32> = (0..k * b_rs).map(|_| next()).collect();
            let a_rows: Vec<f32> = (0..m * k).map(|_| next()).collect();
            // A stored row-major (weights O x K), column-major (transposed weights), and with
            // its rows found through a table (the weight gradient's taps), here in reverse.
            let reversed: Vec<usize> = (0..m).rev().map(|i| i * k).collect();
            for (a_rs, a_cs, table) in [(k, 1, false), (1, m, false), (k, 1, true)] {
                let a: Vec<f32> = if table {
                    a_rows.chunks(k.max(1)).rev().flatten().copied().collect()
                } else if a_cs == 1 {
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
                let want = naive(m, n, k, &a_rows, k, 1, &b, b_rs);
                for accumulate in [false, true] {
                    for &isa in &isas {
                        let dst_rs = n + 5;
                        let start: Vec<f32> = (0..m * dst_rs).map(|_| next()).collect();
                        let mut dst = start.clone();
                        // SAFETY: isa is available; all operands sized for their strides.
                        let (d, ap, bp) = (dst.as_mut_ptr(), a.as_ptr(), b.as_ptr());
                        let ran = unsafe {
                            if table {
                                let rows = Table(reversed.as_ptr());
                                sgemm_b_rows(
                                    isa,
                                    m,
                                    n,
                                    k,
                                    d,
                                    dst_rs,
                                    accumulate,
                                    ap,
                                    rows,
                                    a_cs,
                                    bp,
                                    Strided(b_rs),
                                )
                            } else {
                                sgemm_b_rows(
                                    isa,
                                    m,
                                    n,
                                    k,
                                    d,
                                    dst_rs,
                                    accumulate,
                                    ap,
                                    Strided(a_rs),
                                    a_cs,
                                    bp,
                                    Strided(b_rs),
                                )
                            }
                        };
                        assert!(ran, "{isa} has a micro-kernel");
                        for i in 0..m {
                            for j in 0..dst_rs {
                                let got = dst[i * dst_rs + j];
                                if j >= n {
                                    assert_eq!(
                                        got,
                                        start[i * dst_rs + j],
                                        "{isa} wrote past n at ({i}, {j})"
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
                                    "{isa} {m}x{n}x{k} ({i}, {j}): {got} vs {w}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn the_portable_path_has_no_micro_kernel_and_touches_nothing() {
        let mut dst = [1.0f32; 4];
        let (a, b) = ([2.0f32; 4], [3.0f32; 4]);
        // SAFETY: the portable path reads and writes nothing.
        let ran = unsafe {
            sgemm_b_rows(
                Isa::Portable,
                2,
                2,
                2,
                dst.as_mut_ptr(),
                2,
                false,
                a.as_ptr(),
                Strided(2),
                1,
                b.as_ptr(),
                Strided(2),
            )
        };
        assert!(!ran);
        assert_eq!(dst, [1.0; 4]);
    }
}
