//! `dce synth OUT.mcap`: a ROS 2 log of cluttered procedural depth scenes (see [`crate::synth`]),
//! the built-in data that lets every other command run without a simulator.
//!
//! Per frame: a `sensor_msgs/msg/Image` (CDR) on `--topic` and a `sensor_msgs/msg/CameraInfo`
//! on the `camera_info` topic beside it, both stamped with the log time; log times run at
//! 10 Hz from a fixed epoch, so a seed always gives the same file. 32FC1 pixels are metres with
//! NaN for no return; 16UC1 pixels are millimetres with 0 for no return or beyond 65.535 m
//! (REP 118). Noise dropouts are 0 in both.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;

use super::{Context, Outcome};
use crate::log::writer::LogWriter;
use crate::msg::{self, CameraInfo, Header, ImageFamily, RawImage, SchemaKind};
use crate::synth::{NoiseModel, Synth, SynthConfig};
use crate::{Intrinsics, PixelEncoding};

/// Log time of the first frame: 2024-01-01T00:00:00Z (no wall clock: the output depends on the options only).
pub const EPOCH_NS: u64 = 1_704_067_200_000_000_000;
/// 10 Hz.
pub const FRAME_PERIOD_NS: u64 = 100_000_000;
/// The most frames one log may hold.
pub const MAX_FRAMES: u64 = 1_000_000_000;
/// The optical frame the images are in (x right, y down, z forward).
pub const FRAME_ID: &str = "camera_depth_optical_frame";

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Encoding {
    /// 32-bit float metres, NaN for no return.
    #[value(name = "32FC1")]
    Float32,
    /// 16-bit millimetres, 0 for no return.
    #[value(name = "16UC1")]
    Uint16,
}

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The MCAP log to write (replaced if it exists).
    pub out: PathBuf,
    /// Number of frames (8 frames per scene, the camera moving 0.25 m per frame).
    #[arg(long, default_value_t = 16)]
    pub frames: u64,
    /// Seed: the same seed and options give the same log, byte for byte.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Image width in pixels.
    #[arg(long, default_value_t = 480)]
    pub width: u32,
    /// Image height in pixels.
    #[arg(long, default_value_t = 270)]
    pub height: u32,
    /// Horizontal field of view in degrees (square pixels, principal point at the image centre).
    #[arg(long, default_value_t = 87.0)]
    pub hfov: f64,
    /// Pixel encoding of the images.
    #[arg(long, value_enum, default_value_t = Encoding::Float32)]
    pub encoding: Encoding,
    /// Add stereo-like noise: error growing with depth squared, dropouts (more at depth edges).
    /// `--sensor` is the fuller model.
    #[arg(long, conflicts_with = "sensor")]
    pub noise: bool,
    /// Scene families, one drawn per scene: yard, forest, indoor, urban, wires, warehouse
    /// (comma-separated), `training` (all but the held-out warehouse) or `all`.
    #[arg(long, value_name = "FAMILIES", default_value = "yard", value_parser = crate::synth::FamilySet::parse)]
    pub family: crate::synth::FamilySet,
    /// Sensor models, one drawn per scene: ideal, stereo, tof (comma-separated), `training`
    /// (ideal, stereo: all but the held-out time-of-flight) or `all` [default: clean depth].
    #[arg(long, value_name = "SENSORS", value_parser = crate::synth::SensorSet::parse)]
    pub sensor: Option<crate::synth::SensorSet>,
    /// Draw each scene's horizontal field of view from LOW-HIGH degrees (e.g. 60-110), and its
    /// pixel aspect as a 16:9, 16:10 or 4:3 camera resized to --width x --height; replaces --hfov.
    #[arg(long, value_name = "LOW-HIGH", value_parser = parse_degree_range)]
    pub hfov_range: Option<(f64, f64)>,
    /// Image topic; camera info goes to `camera_info` in the same namespace.
    #[arg(long, default_value = "/camera/depth/image_raw")]
    pub topic: String,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

/// `60-110` -> (60, 110).
pub fn parse_degree_range(text: &str) -> Result<(f64, f64), String> {
    let bad = || format!("{text:?}: expected LOW-HIGH in degrees, e.g. 60-110");
    let (a, b) = text.split_once('-').ok_or_else(bad)?;
    let lo: f64 = a.trim().parse().map_err(|_| bad())?;
    let hi: f64 = b.trim().parse().map_err(|_| bad())?;
    if !(lo > 1.0 && hi < 179.0 && lo <= hi) {
        return Err(format!("{text:?}: need 1 < LOW <= HIGH < 179 degrees"));
    }
    Ok((lo, hi))
}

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

/// The pixel bytes of raw synthetic depth in `encoding` (little-endian, step = width * bytes per pixel).
pub fn encode_pixels(depth_m: &[f32], encoding: Encoding) -> Vec<u8> {
    match encoding {
        Encoding::Float32 => {
            let mut out = Vec::with_capacity(depth_m.len() * 4);
            for d in depth_m {
                let v = if d.is_finite() { *d } else { f32::NAN };
                out.extend_from_slice(&v.to_le_bytes());
            }
            out
        }
        Encoding::Uint16 => {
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

/// The CameraInfo of a distortion-free pinhole camera.
pub fn camera_info(k: &Intrinsics, header: Header) -> CameraInfo {
    CameraInfo {
        header,
        height: k.height,
        width: k.width,
        distortion_model: "plumb_bob".to_string(),
        d: vec![0.0; 5],
        k: [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [
            k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
        binning_x: 0,
        binning_y: 0,
    }
}

pub fn run(args: &Args, ctx: &Context) -> anyhow::Result<Outcome> {
    if args.frames == 0 {
        anyhow::bail!("--frames 0: nothing to write, ask for at least one frame");
    }
    // Keeps log times (10 Hz from 2024) far from u64 overflow; a billion frames is ~3 years of log.
    if args.frames > MAX_FRAMES {
        anyhow::bail!(
            "--frames {}: at most {MAX_FRAMES} frames per log",
            args.frames
        );
    }
    if !args.topic.starts_with('/') || args.topic.ends_with('/') || args.topic.contains("//") {
        anyhow::bail!(
            "--topic {:?}: expected an absolute ROS topic name such as /camera/depth/image_raw",
            args.topic
        );
    }
    let config = SynthConfig {
        width: args.width,
        height: args.height,
        hfov_deg: args.hfov,
        seed: args.seed,
        noise: args.noise.then(NoiseModel::default),
        families: args.family,
        sensors: args.sensor,
        hfov_range_deg: args.hfov_range,
        quantise_mm_share: 0.0,
    };
    let synth = Synth::new(config)?;
    let pixel_encoding = match args.encoding {
        Encoding::Float32 => PixelEncoding::Float32Metres,
        Encoding::Uint16 => PixelEncoding::Uint16Millimetres,
    };
    let info_topic = camera_info_topic(&args.topic);
    let out = &args.out;

    let mut log =
        LogWriter::create(out, "ros2").with_context(|| format!("creating {}", out.display()))?;
    let none = BTreeMap::new();
    let image_channel =
        log.add_channel(&args.topic, ImageFamily::Ros2Cdr, SchemaKind::Image, &none)?;
    let info_channel = log.add_channel(
        &info_topic,
        ImageFamily::Ros2Cdr,
        SchemaKind::CameraInfo,
        &none,
    )?;
    let mut about: BTreeMap<String, String> = [
        ("generator", format!("dce {} synth", crate::VERSION)),
        ("seed", args.seed.to_string()),
        ("frames", args.frames.to_string()),
        ("width", args.width.to_string()),
        ("height", args.height.to_string()),
        ("hfov_deg", args.hfov.to_string()),
        ("encoding", pixel_encoding.ros_name().to_string()),
        ("noise", args.noise.to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    // Only where they differ from the defaults, so older commands still give the same file.
    if args.family != crate::synth::FamilySet::single(crate::synth::SceneFamily::Yard) {
        about.insert("families".into(), args.family.to_string());
    }
    if let Some(s) = args.sensor {
        about.insert("sensors".into(), s.to_string());
    }
    if let Some((lo, hi)) = args.hfov_range {
        about.insert("hfov_range_deg".into(), format!("{lo}-{hi}"));
    }
    log.write_metadata("dce.synth", &about)?;

    let started = Instant::now();
    let pb = ctx.progress(Some(args.frames), "synth");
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
            data: encode_pixels(&frame.image.depth_m, args.encoding),
        };
        Encoded {
            index: frame.index,
            log_time_ns,
            image: msg::encode_image(ImageFamily::Ros2Cdr, &image),
            info: msg::encode_camera_info(
                ImageFamily::Ros2Cdr,
                &camera_info(&frame.intrinsics, header),
            ),
        }
    };
    // Rendering and encoding on one thread (itself parallel over rows), writing and chunk
    // compression on this one: the two overlap. A short queue bounds the memory.
    let written: anyhow::Result<()> = std::thread::scope(|scope| {
        let (tx, rx) = std::sync::mpsc::sync_channel::<Encoded>(2);
        scope.spawn(move || {
            for frame in synth.frames(0, args.frames) {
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
                    out.display()
                )
            };
            log.write(image_channel, e.log_time_ns, e.log_time_ns, &e.image)
                .with_context(|| at(&args.topic))?;
            log.write(info_channel, e.log_time_ns, e.log_time_ns, &e.info)
                .with_context(|| at(&info_topic))?;
            pb.inc(1);
        }
        Ok(())
    });
    written?;
    if log.messages() != 2 * args.frames {
        anyhow::bail!(
            "{}: wrote {} of {} messages",
            out.display(),
            log.messages(),
            2 * args.frames
        );
    }
    log.finish()
        .with_context(|| format!("finishing {}", out.display()))?;
    pb.finish_and_clear();
    let seconds = started.elapsed().as_secs_f64();
    let fps = args.frames as f64 / seconds.max(1e-9);
    ctx.say(format!(
        "wrote {} frames of {}x{} {} on {} (+ {}) to {} in {:.2} s ({:.1} frames/s)",
        args.frames,
        args.width,
        args.height,
        pixel_encoding.ros_name(),
        args.topic,
        info_topic,
        out.display(),
        seconds,
        fps
    ));
    if args.json {
        let summary = serde_json::json!({
            "path": out,
            "frames": args.frames,
            "width": args.width,
            "height": args.height,
            "encoding": pixel_encoding.ros_name(),
            "topic": args.topic,
            "camera_info_topic": info_topic,
            "seconds": seconds,
            "frames_per_second": fps,
        });
        println!("{summary}");
    }
    Ok(Outcome::Success)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixels_follow_rep118() {
        let d = [1.5f32, f32::INFINITY, 0.0, 70.0, 0.0004];
        let f = encode_pixels(&d, Encoding::Float32);
        let back: Vec<f32> = f
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        assert_eq!(back[0], 1.5);
        assert!(back[1].is_nan());
        assert_eq!(&back[2..], &[0.0, 70.0, 0.0004]);
        let m = encode_pixels(&d, Encoding::Uint16);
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
