//! This CPU's peak f32 FLOP/s, measured: every thread runs a loop of independent fused
//! multiply-adds at the kernel path's vector width, all at once, for a fixed time.
//!
//! Measured rather than computed from a clock: turbo, the clock a loaded core really holds and
//! how many FMA units it has are what the loop sees and what a spec sheet may not say. The
//! loop keeps 12 accumulators in flight, more than FMA latency x FMA ports on the cores dce
//! targets (4 x 2 on Zen 3 and recent Intel), so it runs at the FMA units' throughput.

use std::time::{Duration, Instant};

use super::Isa;

/// Independent accumulators per loop iteration.
const CHAINS: usize = 12;

/// The measured peak of one kernel path on a number of threads.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct PeakFlops {
    pub isa: Isa,
    /// f32 lanes per FMA instruction of `isa`.
    pub lanes: usize,
    pub threads: usize,
    /// All threads together, in GFLOP/s (one FMA = 2 FLOPs).
    pub gflops: f64,
    /// Each thread's own figure, in GFLOP/s.
    pub per_thread_gflops: Vec<f64>,
}

/// Runs the FMA loop of `isa` on `threads` threads at once for about `duration` and returns the
/// FLOP/s reached. A path this CPU lacks falls back to the portable loop (scalar `mul_add`).
pub fn measure(isa: Isa, threads: usize, duration: Duration) -> PeakFlops {
    let threads = threads.max(1);
    let (isa, lanes) = runnable(isa);
    let barrier = std::sync::Barrier::new(threads);
    let per_thread_gflops: Vec<f64> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                let barrier = &barrier;
                scope.spawn(move || {
                    barrier.wait();
                    thread_gflops(isa, lanes, duration)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or(0.0))
            .collect()
    });
    PeakFlops {
        isa,
        lanes,
        threads,
        gflops: per_thread_gflops.iter().sum(),
        per_thread_gflops,
    }
}

/// The path the loop can run here, and its lanes.
fn runnable(isa: Isa) -> (Isa, usize) {
    match isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 if is_x86_feature_detected!("avx512f") => (Isa::Avx512, 16),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") => {
            (Isa::Avx2, 8)
        }
        #[cfg(target_arch = "aarch64")]
        Isa::Neon => (Isa::Neon, 4),
        _ => (Isa::Portable, 1),
    }
}

/// GFLOP/s of one thread: batches of the loop until `duration` has passed.
fn thread_gflops(isa: Isa, lanes: usize, duration: Duration) -> f64 {
    const ITERS: u64 = 1 << 16;
    let mut sink = 0f32;
    // One batch first: page faults, clock ramp-up.
    sink += fma_loop(isa, ITERS);
    let start = Instant::now();
    let mut batches = 0u64;
    while start.elapsed() < duration || batches == 0 {
        sink += fma_loop(isa, ITERS);
        batches += 1;
    }
    let seconds = start.elapsed().as_secs_f64();
    std::hint::black_box(sink);
    (batches * ITERS * (CHAINS * lanes * 2) as u64) as f64 / seconds / 1e9
}

fn fma_loop(isa: Isa, iters: u64) -> f32 {
    match isa {
        // SAFETY: `runnable` picked these paths only where the CPU has them.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::fma_avx512(iters) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::fma_avx2(iters) },
        #[cfg(target_arch = "aarch64")]
        Isa::Neon => unsafe { arm::fma_neon(iters) },
        _ => fma_portable(iters),
    }
}

fn fma_portable(iters: u64) -> f32 {
    let (b, c) = (
        std::hint::black_box(0.999_999f32),
        std::hint::black_box(1e-7f32),
    );
    let mut acc = [1f32; CHAINS];
    for _ in 0..iters {
        for a in acc.iter_mut() {
            *a = a.mul_add(b, c);
        }
    }
    acc.iter().sum()
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::CHAINS;
    use std::arch::x86_64::*;

    /// # Safety
    /// The CPU supports AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn fma_avx2(iters: u64) -> f32 {
        let b = _mm256_set1_ps(std::hint::black_box(0.999_999));
        let c = _mm256_set1_ps(std::hint::black_box(1e-7));
        let mut acc = [_mm256_set1_ps(1.0); CHAINS];
        for _ in 0..iters {
            for a in acc.iter_mut() {
                *a = _mm256_fmadd_ps(*a, b, c);
            }
        }
        let mut sum = _mm256_setzero_ps();
        for a in acc {
            sum = _mm256_add_ps(sum, a);
        }
        let mut out = [0f32; 8];
        _mm256_storeu_ps(out.as_mut_ptr(), sum);
        out.iter().sum()
    }

    /// # Safety
    /// The CPU supports AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn fma_avx512(iters: u64) -> f32 {
        let b = _mm512_set1_ps(std::hint::black_box(0.999_999));
        let c = _mm512_set1_ps(std::hint::black_box(1e-7));
        let mut acc = [_mm512_set1_ps(1.0); CHAINS];
        for _ in 0..iters {
            for a in acc.iter_mut() {
                *a = _mm512_fmadd_ps(*a, b, c);
            }
        }
        let mut sum = _mm512_setzero_ps();
        for a in acc {
            sum = _mm512_add_ps(sum, a);
        }
        _mm512_reduce_add_ps(sum)
    }
}

#[cfg(target_arch = "aarch64")]
mod arm {
    use super::CHAINS;
    use std::arch::aarch64::*;

    /// # Safety
    /// The CPU supports NEON (every aarch64 CPU dce runs on).
    #[target_feature(enable = "neon")]
    pub unsafe fn fma_neon(iters: u64) -> f32 {
        let b = vdupq_n_f32(std::hint::black_box(0.999_999));
        let c = vdupq_n_f32(std::hint::black_box(1e-7));
        let mut acc = [vdupq_n_f32(1.0); CHAINS];
        for _ in 0..iters {
            for a in acc.iter_mut() {
                *a = vfmaq_f32(c, *a, b);
            }
        }
        let mut sum = vdupq_n_f32(0.0);
        for a in acc {
            sum = vaddq_f32(sum, a);
        }
        vaddvq_f32(sum)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_loop_measures_a_plausible_peak_on_every_path_this_cpu_has() {
        let selected = Isa::selected().unwrap();
        for isa in [Isa::Portable, selected] {
            let p = measure(isa, 1, Duration::from_millis(30));
            assert_eq!(p.per_thread_gflops.len(), 1);
            // Positive and less than a 10 GHz core with four 512-bit FMA units. No tighter
            // floor: the loop is timed by the wall clock, and on a loaded machine the scheduler
            // can take most of its 30 ms (0.07 GFLOP/s for the portable loop of a test build
            // beside two training runs and a build).
            let max = 10.0 * 4.0 * 16.0 * 2.0;
            assert!(p.gflops > 0.0 && p.gflops < max, "{isa:?}: {p:?}");
        }
        let two = measure(selected, 2, Duration::from_millis(30));
        assert_eq!(two.per_thread_gflops.len(), 2);
        assert!((two.gflops - two.per_thread_gflops.iter().sum::<f64>()).abs() < 1e-9);
    }
}
