//! The NEON micro-kernel (`src/kernels/neon.rs`) alone, for aarch64, checked against f64 sums.
//!
//! Built by `.ci/neon-check` with Debian's own `rustc` and its aarch64 standard library
//! (`libstd-rust-dev:arm64`) and run under `qemu-aarch64`: no rustup target is needed, so CI
//! can run it with Debian's packages only. Not part of `cargo test` (the file compiles only for
//! aarch64). The shapes are ragged on purpose: partial row and column blocks, sums of 1 to 160
//! terms, A row-major, column-major or its rows from a table (the weight gradient's taps),
//! accumulating or not, and B read through a strided layout and through a table of arbitrary
//! row offsets (the direct convolutions' taps).
#![allow(dead_code)]

mod micro {
    /// Where row `l` of B starts (the real one is `src/kernels/micro.rs`).
    pub(crate) trait Rows: Copy {
        fn offset(&self, l: usize) -> usize;
    }
}

#[path = "../../src/kernels/neon.rs"]
mod neon;

#[derive(Clone, Copy)]
struct Strided(usize);
impl micro::Rows for Strided {
    fn offset(&self, l: usize) -> usize {
        l * self.0
    }
}

#[derive(Clone, Copy)]
struct Table(*const usize);
impl micro::Rows for Table {
    fn offset(&self, l: usize) -> usize {
        // SAFETY: the tables below hold k offsets and l < k.
        unsafe { *self.0.add(l) }
    }
}

struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) - 0.5
    }
}

const SHAPES: [(usize, usize, usize); 9] = [
    (1, 1, 1),
    (3, 47, 5),
    (8, 48, 9),
    (6, 16, 3),
    (7, 17, 4),
    (13, 100, 33),
    (32, 97, 160),
    (17, 200, 1),
    (5, 53, 12),
];

/// Runs every shape with B's row `l` at `offset(l)` in a buffer of `b_len` floats; returns the
/// outputs checked.
fn check(rng: &mut Lcg, offsets: &dyn Fn(usize, usize) -> Vec<usize>) -> usize {
    let mut checked = 0;
    for &(m, n, k) in &SHAPES {
        let offs = offsets(n, k);
        let b_len = offs.iter().max().unwrap() + n;
        let b: Vec<f32> = (0..b_len).map(|_| rng.next()).collect();
        let a: Vec<f32> = (0..m * k).map(|_| rng.next()).collect();
        // A row-major (weights), column-major (transposed weights), and rows from a table in
        // reverse order (the taps of the weight gradient).
        let reversed: Vec<usize> = (0..m).rev().map(|i| i * k).collect();
        for (a_rs, a_cs, a_table) in [(k, 1, false), (1, m, false), (k, 1, true)] {
            let a_row = |i: usize| if a_table { reversed[i] } else { i * a_rs };
            for accumulate in [false, true] {
                let dst_rs = n + 5;
                let start: Vec<f32> = (0..m * dst_rs).map(|_| rng.next()).collect();
                let mut dst = start.clone();
                // SAFETY: every index the kernel reads lies inside a, b (max offset + n) and
                // dst (m rows of dst_rs >= n).
                unsafe {
                    if a_table {
                        neon::sgemm_b_rows(
                            m,
                            n,
                            k,
                            dst.as_mut_ptr(),
                            dst_rs,
                            accumulate,
                            a.as_ptr(),
                            Table(reversed.as_ptr()),
                            a_cs,
                            b.as_ptr(),
                            Table(offs.as_ptr()),
                        )
                    } else {
                        neon::sgemm_b_rows(
                            m,
                            n,
                            k,
                            dst.as_mut_ptr(),
                            dst_rs,
                            accumulate,
                            a.as_ptr(),
                            Strided(a_rs),
                            a_cs,
                            b.as_ptr(),
                            Table(offs.as_ptr()),
                        )
                    }
                };
                for i in 0..m {
                    for j in 0..dst_rs {
                        let got = dst[i * dst_rs + j] as f64;
                        if j >= n {
                            assert_eq!(got as f32, start[i * dst_rs + j], "column {j} past n={n} written");
                            continue;
                        }
                        let mut want: f64 = (0..k)
                            .map(|l| a[a_row(i) + l * a_cs] as f64 * b[offs[l] + j] as f64)
                            .sum();
                        if accumulate {
                            want += start[i * dst_rs + j] as f64;
                        }
                        assert!(
                            (got - want).abs() < 1e-4 * (1.0 + want.abs()),
                            "{m}x{n}x{k} a({a_rs},{a_cs},{a_table}) acc {accumulate}: ({i},{j}) {got} vs {want}"
                        );
                        checked += 1;
                    }
                }
            }
        }
    }
    checked
}

#[test]
fn neon_kernel_matches_f64_sums() {
    let mut rng = Lcg(7);
    // Rows n + 3 apart, as a padded grid's.
    let strided = check(&mut rng, &|n, k| (0..k).map(|l| l * (n + 3)).collect());
    // Rows anywhere, overlapping and out of order, as the taps of a strided convolution.
    let table = check(&mut rng, &|n, k| {
        (0..k).map(|l| l.wrapping_mul(2654435761) % (4 * n + 1)).collect()
    });
    println!("checked {strided} outputs (strided rows) and {table} (offset table)");
    assert!(strided > 30_000 && table > 30_000);
}
