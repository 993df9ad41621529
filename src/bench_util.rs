//! Timing for benchmarks (`cargo bench`, `dce bench`): medians of repeated runs, because
//! these machines are noisy. Never used by tests.

use std::time::{Duration, Instant};

/// Minimum, median and maximum of a set of timings.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Timing {
    pub runs: usize,
    pub min_ms: f64,
    pub median_ms: f64,
    pub max_ms: f64,
}

impl std::fmt::Display for Timing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "median {:.3} ms (min {:.3}, max {:.3}, {} runs)",
            self.median_ms, self.min_ms, self.max_ms, self.runs
        )
    }
}

/// Runs `f` once to warm up, then until `runs` runs or `budget` has passed (at least 3 runs).
pub fn measure<T>(runs: usize, budget: Duration, mut f: impl FnMut() -> T) -> Timing {
    std::hint::black_box(f());
    let start = Instant::now();
    let mut ms = Vec::with_capacity(runs);
    while ms.len() < runs.max(3) && (ms.len() < 3 || start.elapsed() < budget) {
        let t = Instant::now();
        std::hint::black_box(f());
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(|a, b| a.total_cmp(b));
    let n = ms.len();
    Timing {
        runs: n,
        min_ms: ms[0],
        median_ms: median_of_sorted(&ms),
        max_ms: ms[n - 1],
    }
}

/// The median of `v` (the mean of the middle two for an even count; 0 for none).
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    median_of_sorted(&v)
}

fn median_of_sorted(v: &[f64]) -> f64 {
    match v.len() {
        0 => 0.0,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}
