//! Writing a log of synthetic frames (the library behind `dce synth OUT.mcap`): the built-in
//! data that lets every other command run without a simulator.
//!
//! Per frame: a `sensor_msgs/msg/Image` (CDR) on the topic asked for and a
//! `sensor_msgs/msg/CameraInfo` on the `camera_info` topic beside it, both stamped with the log
//! time; log times run at 10 Hz from a fixed epoch, so a seed always gives the same file. 32FC1
//! pixels are metres with NaN for no return; 16UC1 pixels are millimetres with 0 for no return
//! or beyond 65.535 m (REP 118). Noise dropouts are 0 in both. A `dce.synth` metadata record
//! says what made the file.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;

use super::{FamilySet, SceneFamily, Synth, SynthConfig};
use crate::log::writer::LogWriter;
use crate::msg::{self, CameraInfo, Header, ImageFamily, RawImage, SchemaKind};
use crate::progress::Progress;
use crate::PixelEncoding;

/// Log time of the first frame: 2024-01-01T00:00:00Z (no wall clock: the output depends on the options only).
pub const EPOCH_NS: u64 = 1_704_067_200_000_000_000;
/// 10 Hz.
pub const FRAME_PERIOD_NS: u64 = 100_000_000;
/// The most frames one log may hold.
pub const MAX_FRAMES: u64 = 1_000_000_000;
/// The optical frame the images are in (x right, y down, z forward).
pub const FRAME_ID: &str = "camera_depth_optical_frame";

/// One frame's messages, ready to write.
struct Encoded {
    index: u64,
    log_time_ns: u64,
    image: Vec<u8>,
    info: Vec<u8>,
}

/// `/a/b/image_raw` -> `/a/b/camera_info`.
pub fn camera_info_topic(image_topic: &str) -> String {
    match image_topic.rfind('/') {
        Some(i) => format!("{}/camera_info", &image_topic[..i]),
        None => "camera_info".to_string(),
    }
}

/// The pixel bytes of raw synthetic depth in `encoding` (little-endian, step = width * bytes
/// per pixel): metres with NaN for no return, or millimetres with 0 for no return or beyond
/// 65.535 m.
pub fn encode_pixels(depth_m: &[f32], encoding: PixelEncoding) -> Vec<u8> {
    match encoding {
        PixelEncoding::Float32Metres => {
            let mut out = Vec::with_capacity(depth_m.len() * 4);
            for d in depth_m {
                let v = if d.is_finite() { *d } else { f32::NAN };
                out.extend_from_slice(&v.to_le_bytes());
            }
            out
        }
        PixelEncoding::Uint16Millimetres | PixelEncoding::Mono16Millimetres => {
            let mut out = Vec::with_capacity(depth_m.len() * 2);
            for d in depth_m {
                let mm = (*d as f64 * 1000.0).round();
                let v = if d.is_finite() && mm >= 1.0 && mm <= u16::MAX as f64 {
                    mm as u16
                } else {
                    0
                };
                out.extend_from_slice(&v.to_le_bytes());
            }
            out
        }
    }
}

/// What [`write_log`] writes.
#[derive(Debug, Clone)]
pub struct LogOptions {
    /// The MCAP log to write (replaced if it exists).
    pub out: PathBuf,
    /// Frames, 1 to [`MAX_FRAMES`].
    pub frames: u64,
    /// The scenes, sensors and camera.
    pub config: SynthConfig,
    pub encoding: PixelEncoding,
    /// The image topic (absolute); camera info goes to [`camera_info_topic`] of it.
    pub topic: String,
}

/// What [`write_log`] wrote.
#[derive(Debug, Clone)]
pub struct Written {
    pub camera_info_topic: String,
    pub seconds: f64,
}

/// Writes the log `opts` describes; `progress` counts frames.
pub fn write_log(opts: &LogOptions, progress: &dyn Progress) -> anyhow::Result<Written> {
    let config = opts.config;
    let synth = Synth::new(config)?;
    let pixel_encoding = opts.encoding;
    let info_topic = camera_info_topic(&opts.topic);

    let mut log = LogWriter::create(&opts.out, "ros2")
        .with_context(|| format!("creating {}", opts.out.display()))?;
    let none = BTreeMap::new();
    let image_channel =
        log.add_channel(&opts.topic, ImageFamily::Ros2Cdr, SchemaKind::Image, &none)?;
    let info_channel = log.add_channel(
        &info_topic,
        ImageFamily::Ros2Cdr,
        SchemaKind::CameraInfo,
        &none,
    )?;
    let mut about: BTreeMap<String, String> = [
        ("generator", format!("dce {} synth", crate::VERSION)),
        ("seed", config.seed.to_string()),
        ("frames", opts.frames.to_string()),
        ("width", config.width.to_string()),
        ("height", config.height.to_string()),
        ("hfov_deg", config.hfov_deg.to_string()),
        ("encoding", pixel_encoding.ros_name().to_string()),
        ("noise", config.noise.is_some().to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    // Only where they differ from the defaults, so older commands still give the same file.
    if config.families != FamilySet::single(SceneFamily::Yard) {
        about.insert("families".into(), config.families.to_string());
    }
    if let Some(s) = config.sensors {
        about.insert("sensors".into(), s.to_string());
    }
    if let Some((lo, hi)) = config.hfov_range_deg {
        about.insert("hfov_range_deg".into(), format!("{lo}-{hi}"));
    }
    if let Some((lo, hi)) = config.scale_range {
        about.insert("scale_range".into(), format!("{lo}-{hi}"));
    }
    log.write_metadata("dce.synth", &about)?;

    let started = Instant::now();
    let pb = progress.bar(Some(opts.frames), "synth");
    let bpp = pixel_encoding.bytes_per_pixel() as u32;
    let encode = |frame: crate::synth::SynthFrame| -> Encoded {
        let log_time_ns = EPOCH_NS + frame.index * FRAME_PERIOD_NS;
        let header = Header {
            seq: 0,
            stamp_sec: (log_time_ns / 1_000_000_000) as i64,
            stamp_nsec: (log_time_ns % 1_000_000_000) as u32,
            frame_id: FRAME_ID.to_string(),
        };
        let image = RawImage {
            header: header.clone(),
            height: frame.image.height,
            width: frame.image.width,
            encoding: pixel_encoding.ros_name().to_string(),
            is_bigendian: false,
            step: frame.image.width * bpp,
            data: encode_pixels(&frame.image.depth_m, pixel_encoding),
        };
        Encoded {
            index: frame.index,
            log_time_ns,
            image: msg::encode_image(ImageFamily::Ros2Cdr, &image),
            info: msg::encode_camera_info(
                ImageFamily::Ros2Cdr,
                &CameraInfo::pinhole(&frame.intrinsics, header),
            ),
        }
    };
    // Rendering and encoding on one thread (itself parallel over rows), writing and chunk
    // compression on this one: the two overlap. A short queue bounds the memory.
    let written: anyhow::Result<()> = std::thread::scope(|scope| {
        let (tx, rx) = std::sync::mpsc::sync_channel::<Encoded>(2);
        scope.spawn(move || {
            for frame in synth.frames(0, opts.frames) {
                // The writer hung up (an error or an interrupt): stop rendering.
                if tx.send(encode(frame)).is_err() {
                    break;
                }
            }
        });
        for e in rx {
            let at = |what: &str| {
                format!(
                    "writing {what} of frame {} (log time {}) to {}",
                    e.index,
                    e.log_time_ns,
                    opts.out.display()
                )
            };
            log.write(image_channel, e.log_time_ns, e.log_time_ns, &e.image)
                .with_context(|| at(&opts.topic))?;
            log.write(info_channel, e.log_time_ns, e.log_time_ns, &e.info)
                .with_context(|| at(&info_topic))?;
            pb.inc(1);
        }
        Ok(())
    });
    written?;
    if log.messages() != 2 * opts.frames {
        anyhow::bail!(
            "{}: wrote {} of {} messages",
            opts.out.display(),
            log.messages(),
            2 * opts.frames
        );
    }
    log.finish()
        .with_context(|| format!("finishing {}", opts.out.display()))?;
    pb.finish_and_clear();
    Ok(Written {
        camera_info_topic: info_topic,
        seconds: started.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixels_follow_rep118() {
        let d = [1.5f32, f32::INFINITY, 0.0, 70.0, 0.0004];
        let f = encode_pixels(&d, PixelEncoding::Float32Metres);
        let back: Vec<f32> = f
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        assert_eq!(back[0], 1.5);
        assert!(back[1].is_nan());
        assert_eq!(&back[2..], &[0.0, 70.0, 0.0004]);
        let m = encode_pixels(&d, PixelEncoding::Uint16Millimetres);
        let mm: Vec<u16> = m
            .chunks_exact(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))
            .collect();
        assert_eq!(mm, vec![1500, 0, 0, 0, 0]);
    }

    #[test]
    fn camera_info_sits_beside_the_image() {
        assert_eq!(
            camera_info_topic("/camera/depth/image_raw"),
            "/camera/depth/camera_info"
        );
        assert_eq!(camera_info_topic("/d"), "/camera_info");
    }
}
