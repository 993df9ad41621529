//! Encodes every depth frame of a log with dce's library API, one frame at a time, and checks
//! each decoded and conservative collision image against the exact one of the same frame.
//!
//! ```sh
//! cargo run --release --example encode_log -- samples/dce-small-64.safetensors samples/synth-4.mcap
//! ```
//!
//! Prints one line per frame (log time, the latent's first numbers, collision MSE on the 0..255
//! scale, the share of pixels that claim more than 5 cm of free space that is not there) and
//! exits non-zero on any error. Memory holds one frame: the log is streamed.

use dce::log::{FrameItem, Log, ReadOptions};
use dce::{CollisionImage, Encoder};

/// MSE on the 0..255 scale (depth / max range x 255) and the over-claim > 5 cm share, over the
/// pixels the truth says are valid.
fn compare(image: &CollisionImage, truth: &CollisionImage, max_range_m: f32) -> (f64, f64) {
    let (mut sq, mut over, mut n) = (0f64, 0u64, 0u64);
    for (&v, &t) in image.depth_m.iter().zip(&truth.depth_m) {
        if t > 0.0 {
            let e = ((v - t) / max_range_m * 255.0) as f64;
            sq += e * e;
            over += (v > t + 0.05) as u64;
            n += 1;
        }
    }
    let n = n.max(1) as f64;
    (sq / n, over as f64 / n)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // Before any thread starts: candle's elementwise workers sleep between ops.
    dce::kernels::no_spinning_candle_workers();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [model, log] = args.as_slice() else {
        return Err("usage: encode_log MODEL.safetensors LOG.mcap".into());
    };
    let encoder = Encoder::load(model)?;
    let max = encoder.range_limits().max_m;
    let log = Log::open(log.as_ref())?;
    let read = ReadOptions {
        limits: encoder.range_limits(),
        ..ReadOptions::default()
    };
    let (mut frames, mut mse_sum) = (0u64, 0f64);
    for item in log.frames(&read)? {
        let frame = match item? {
            FrameItem::Frame(frame) => frame,
            FrameItem::Skipped {
                topic,
                log_time_ns,
                reason,
            } => {
                eprintln!("{topic} at {log_time_ns} ns: skipped: {reason}");
                continue;
            }
        };
        let (w, h) = (frame.image.width, frame.image.height);
        let latent = encoder.encode(&frame.image)?;
        let decoded = encoder.decode(&latent, w, h)?;
        let truth = encoder.exact_collision(&frame.image, &frame.intrinsics)?;
        let (mse, over) = compare(&decoded, &truth, max);
        let conservative = match encoder.calibration() {
            Some(_) => {
                let (_, over) = compare(&encoder.conservative(&latent, w, h)?, &truth, max);
                format!(", conservative over-claim {:.1} %", 100.0 * over)
            }
            None => String::new(),
        };
        println!(
            "{} {:.3} s: latent [{:+.2}, {:+.2}, ...], MSE {mse:.0}, over-claim {:.1} %{conservative}",
            frame.topic,
            frame.log_time_ns as f64 / 1e9,
            latent.mean[0],
            latent.mean[1],
            100.0 * over
        );
        frames += 1;
        mse_sum += mse;
    }
    if frames == 0 {
        return Err("no depth frames in the log".into());
    }
    println!(
        "{frames} frames, mean collision MSE {:.0} (model {}, latent {})",
        mse_sum / frames as f64,
        encoder.model_id(),
        encoder.latent_size()
    );
    Ok(())
}
