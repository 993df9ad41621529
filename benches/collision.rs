//! Collision images per 270x480 frame, exact and paper methods, against the NVIDIA Warp
//! anchors of REFERENCE.md section 4 (measured on this kind of machine).
//!
//! `cargo bench --bench collision` (add `-- --quick` for fewer frames).

use std::time::Duration;

use dce::bench_util::measure;
use dce::collision::{collision_image, scenes, CollisionMethod, RobotShape};
use dce::{Intrinsics, RangeLimits};

/// NVIDIA Warp 1.19 on this CPU, ms per frame (low, high).
const WARP_EXACT_MS: (f64, f64) = (610.0, 830.0);
const WARP_PAPER_MS: (f64, f64) = (70.0, 160.0);

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let cam = Intrinsics::paper();
    let limits = RangeLimits::default();
    let robot = RobotShape::Cube { half_size_m: 0.2 };
    let frames: Vec<_> = (0..if quick { 3 } else { 8 }).map(|s| scenes::cluttered(&cam, 1000 + s, 40, 0.01)).collect();
    println!(
        "collision images, {} cluttered analytic 270x480 frames, r = 0.2 m, {} threads",
        frames.len(),
        rayon::current_num_threads()
    );
    for (method, warp) in [(CollisionMethod::Exact, WARP_EXACT_MS), (CollisionMethod::Paper, WARP_PAPER_MS)] {
        let mut i = 0;
        let t = measure(if quick { 20 } else { 100 }, Duration::from_secs(if quick { 3 } else { 10 }), || {
            i += 1;
            collision_image(&frames[i % frames.len()], &cam, &robot, method, limits)
        });
        println!(
            "{method:5}: {t}  | Warp {:.0}-{:.0} ms: {:.0}x-{:.0}x faster",
            warp.0,
            warp.1,
            warp.0 / t.median_ms,
            warp.1 / t.median_ms
        );
    }
}
