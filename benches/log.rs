//! `cargo bench --bench log`: the log layer at the paper's 270x480, on a 200-frame ROS 2 log
//! (32FC1 depth + camera info, zstd chunks) written here: writing it with LogWriter, the index
//! pass (`depth_streams` on a fresh `Log`), streaming every frame (decode included), chunk-level
//! reads, and a rewrite that adds one 32FC1 image per frame (an identity transform, so the
//! figure is the log layer's own cost). Prints medians, frames/s and MB/s of input.

use std::collections::BTreeMap;
use std::time::Duration;

use dce::bench_util::measure;
use dce::log::{rewrite, Derived, FrameItem, Log, LogWriter, ReadOptions};
use dce::msg::{self, CameraInfo, Header, ImageFamily, RawImage, SchemaKind};

const W: u32 = 480;
const H: u32 = 270;
const FRAMES: u32 = 200;

fn write(path: &std::path::Path) {
    let mut w = LogWriter::create(path, "ros2").unwrap();
    let none = BTreeMap::new();
    let depth = w
        .add_channel(
            "/cam/depth/image_raw",
            ImageFamily::Ros2Cdr,
            SchemaKind::Image,
            &none,
        )
        .unwrap();
    let info = w
        .add_channel(
            "/cam/depth/camera_info",
            ImageFamily::Ros2Cdr,
            SchemaKind::CameraInfo,
            &none,
        )
        .unwrap();
    let mut ci = CameraInfo {
        width: W,
        height: H,
        ..Default::default()
    };
    ci.k = [252.9, 0.0, 240.0, 0.0, 252.9, 135.0, 0.0, 0.0, 1.0];
    let ci = msg::encode_camera_info(ImageFamily::Ros2Cdr, &ci);
    for i in 0..FRAMES {
        // A smooth scene with some noise, so zstd sees realistic (not trivial) data.
        let mut data = Vec::with_capacity((W * H * 4) as usize);
        let mut s = 0x9e3779b9u32.wrapping_mul(i + 1);
        for v in 0..H {
            for u in 0..W {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                let d = 1.0 + 0.01 * u as f32 + 0.005 * v as f32 + (s % 1000) as f32 * 1e-5;
                data.extend_from_slice(&d.to_le_bytes());
            }
        }
        let img = RawImage {
            header: Header {
                stamp_sec: i as i64,
                ..Default::default()
            },
            height: H,
            width: W,
            encoding: "32FC1".into(),
            is_bigendian: false,
            step: W * 4,
            data,
        };
        let t = 1_000_000_000 + i as u64 * 33_000_000;
        w.write(info, t, t, &ci).unwrap();
        w.write(depth, t, t, &msg::encode_image(ImageFamily::Ros2Cdr, &img))
            .unwrap();
    }
    w.finish().unwrap();
}

fn identity(f: &dce::log::DepthFrame) -> dce::Result<Vec<Derived>> {
    Ok(vec![Derived::Image {
        suffix: "collision".into(),
        metres: f.image.depth_m.clone(),
    }])
}

fn main() {
    let threads = rayon::current_num_threads();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bench.mcap");
    let mb = (W * H * 4 * FRAMES) as f64 / 1e6;
    println!("log bench: {FRAMES} frames of {W}x{H} 32FC1 ({mb:.0} MB of pixels), {threads} rayon threads");

    let t = measure(5, Duration::from_secs(30), || write(&path));
    println!(
        "write (LogWriter, zstd): {t}; {:.0} frames/s, {:.0} MB/s",
        FRAMES as f64 / t.median_ms * 1e3,
        mb / t.median_ms * 1e3
    );
    let file_mb = std::fs::metadata(&path).unwrap().len() as f64 / 1e6;
    println!(
        "file: {file_mb:.1} MB ({:.2} of the pixel bytes)",
        file_mb / mb
    );

    let opts = ReadOptions::default();
    let t = measure(5, Duration::from_secs(30), || {
        Log::open(&path)
            .unwrap()
            .depth_streams(&opts)
            .unwrap()
            .len()
    });
    println!(
        "index pass (open + depth_streams): {t}; {:.0} MB/s",
        mb / t.median_ms * 1e3
    );

    let log = Log::open(&path).unwrap();
    log.depth_streams(&opts).unwrap();
    let t = measure(5, Duration::from_secs(30), || {
        log.frames(&opts)
            .unwrap()
            .filter(|f| matches!(f, Ok(FrameItem::Frame(_))))
            .count()
    });
    println!(
        "frames (decode + canonical pixels, index cached): {t}; {:.0} frames/s",
        FRAMES as f64 / t.median_ms * 1e3
    );

    let chunks = log.chunk_count().unwrap();
    let t = measure(5, Duration::from_secs(30), || {
        (0..chunks)
            .rev()
            .map(|c| log.frames_in_chunk(c, &[], &opts).unwrap().len())
            .sum::<usize>()
    });
    println!(
        "frames_in_chunk over all {chunks} chunks, last to first: {t}; {:.0} frames/s",
        FRAMES as f64 / t.median_ms * 1e3
    );

    let out = dir.path().join("out.mcap");
    let pb = indicatif::ProgressBar::hidden();
    let t = measure(5, Duration::from_secs(60), || {
        rewrite::rewrite(&path, &out, &opts, &[], &identity, &pb)
            .unwrap()
            .frames
    });
    println!("rewrite + one 32FC1 channel (identity transform, includes the index pass): {t}; {:.0} frames/s", FRAMES as f64 / t.median_ms * 1e3);
}
