//! `cargo bench --bench synth`: synthetic frames at the paper's 270x480, rendered with all
//! cores (rayon over rows), each scene built once per 8 frames as `dce synth` does.
//! Prints the median ms per frame and frames/s; the target is at least 20 frames/s on 2 cores.

use std::time::Duration;

use dce::bench_util::measure;
use dce::synth::{Synth, SynthConfig, FRAMES_PER_SCENE};

fn main() {
    let threads = rayon::current_num_threads();
    println!("synth bench: 480x270, 87 deg, {threads} rayon threads");
    for noise in [false, true] {
        let config = SynthConfig {
            noise: noise.then(Default::default),
            ..SynthConfig::default()
        };
        let synth = Synth::new(config).expect("valid config");
        // A run of 4 scenes (32 frames), so scene building is counted as `dce synth` pays it.
        let frames = 4 * FRAMES_PER_SCENE;
        let mut start = 0;
        let t = measure(10, Duration::from_secs(20), || {
            let n = synth
                .frames(start, frames)
                .map(|f| f.image.depth_m.len())
                .sum::<usize>();
            start += frames;
            n
        });
        let ms_per_frame = t.median_ms / frames as f64;
        println!(
            "render{}: {:.2} ms/frame median ({:.1} frames/s); per {frames}-frame run: {t}",
            if noise { " + noise" } else { "" },
            ms_per_frame,
            1e3 / ms_per_frame
        );
    }
    // Scene building alone (generation + BVH), per scene.
    let synth = Synth::new(SynthConfig::default()).expect("valid config");
    let mut e = 0;
    let t = measure(50, Duration::from_secs(5), || {
        e += 1;
        synth.episode(e).scene.primitives().len()
    });
    let prims: usize = (0..20)
        .map(|e| synth.episode(e).scene.primitives().len())
        .sum::<usize>()
        / 20;
    println!("scene build: {t} per scene (~{prims} primitives)");
}
