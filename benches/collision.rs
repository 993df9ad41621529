//! Collision images per 270x480 frame, exact and paper methods, against the NVIDIA Warp
//! anchors of REFERENCE.md section 4 (measured on this kind of machine).
//!
//! `cargo bench --bench collision` (add `-- --quick` for fewer runs). Frames: the built-in
//! synthetic scenes (`dce synth`, seed 0) and a cluttered analytic scene.

use std::time::Duration;

use dce::bench_util::measure;
use dce::collision::{collision_image, scenes, CollisionMethod, RobotShape};
use dce::synth::{Synth, SynthConfig};
use dce::{DepthImage, Intrinsics, RangeLimits};

/// NVIDIA Warp 1.19 on this CPU, ms per frame (low, high).
const WARP_EXACT_MS: (f64, f64) = (610.0, 830.0);
const WARP_PAPER_MS: (f64, f64) = (70.0, 160.0);

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let limits = RangeLimits::default();
    let robot = RobotShape::Cube { half_size_m: 0.2 };
    let synth = Synth::new(SynthConfig::default()).expect("the default synth config is valid");
    let n = if quick { 8 } else { 32 };
    // Frames spread over several episodes (scenes).
    let synth_frames: Vec<DepthImage> = (0..n)
        .map(|i| synth.frame(i * 7).canonical(limits))
        .collect();
    let cam = Intrinsics::paper();
    let analytic: Vec<DepthImage> = (0..8)
        .map(|s| scenes::cluttered(&cam, 1000 + s, 40, 0.01))
        .collect();
    println!(
        "collision images, 270x480, r = 0.2 m, {} threads",
        rayon::current_num_threads()
    );
    for (name, frames, cam) in [
        ("synth", &synth_frames, synth.intrinsics()),
        ("analytic", &analytic, cam),
    ] {
        for (method, warp) in [
            (CollisionMethod::Exact, WARP_EXACT_MS),
            (CollisionMethod::Paper, WARP_PAPER_MS),
        ] {
            let mut i = 0;
            let t = measure(
                if quick { 20 } else { 100 },
                Duration::from_secs(if quick { 3 } else { 10 }),
                || {
                    i += 1;
                    collision_image(&frames[i % frames.len()], &cam, &robot, method, limits)
                },
            );
            println!(
                "{name:8} {method:5}: {t}  | Warp {:.0}-{:.0} ms: {:.0}x-{:.0}x faster",
                warp.0,
                warp.1,
                warp.0 / t.median_ms,
                warp.1 / t.median_ms
            );
        }
    }
}
