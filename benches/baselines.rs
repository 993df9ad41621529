//! The FFT and wavelet baselines on a 270x480 frame (the committed fixture scene), one latent
//! size and all four of the paper's at once, on every thread and on one.
//!
//! `cargo bench --bench baselines` (add `-- --quick` for a shorter run). The anchor is numpy /
//! PyWavelets on the same machine (tests/fixtures/baselines/time_reference.py prints it).

use std::time::Duration;

use dce::baselines::{Baseline, Compressor};
use dce::bench_util::measure;

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/baselines/scene_270x480.u16"
    );
    let bytes = std::fs::read(path).expect("the fixture scene (tests/fixtures/baselines)");
    let input: Vec<f32> = bytes
        .chunks_exact(2)
        .map(|b| u16::from_le_bytes([b[0], b[1]]) as f32 / 1000.0)
        .collect();
    assert_eq!(input.len(), 480 * 270);
    let (runs, budget) = if quick {
        (20, Duration::from_secs(2))
    } else {
        (100, Duration::from_secs(8))
    };
    let one_thread = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("a thread pool");
    println!(
        "baselines on a 270x480 frame, {} threads (and 1)",
        rayon::current_num_threads()
    );
    for baseline in Baseline::ALL {
        let c = Compressor::new(baseline, 480, 270).expect("plan");
        let single = measure(runs, budget, || c.compress(&input, 64).expect("compress"));
        let all = measure(runs, budget, || {
            c.compress_many(&input, &[32, 64, 128, 256])
                .expect("compress")
        });
        let all_one = one_thread.install(|| {
            measure(runs, budget, || {
                c.compress_many(&input, &[32, 64, 128, 256])
                    .expect("compress")
            })
        });
        println!("{:8} n=64:          {single}", baseline.name());
        println!("{:8} n=32..256 (4): {all}", baseline.name());
        println!(
            "{:8} n=32..256, 1 thread: {all_one}  ({:.2}x from threads)",
            baseline.name(),
            all_one.median_ms / all.median_ms
        );
    }
}
