//! `dce synth OUT.mcap`: a ROS 2 log of cluttered procedural depth scenes (see [`crate::synth`]),
//! the built-in data that lets every other command run without a simulator: per frame an Image
//! on `--topic` and a CameraInfo beside it, at 10 Hz from a fixed epoch, so a seed always gives
//! the same file (the file's layout in [`crate::synth::write`]).

use std::path::PathBuf;

use super::{Context, Outcome};
use crate::synth::write::{write_log, LogOptions, MAX_FRAMES};
use crate::synth::{NoiseModel, SynthConfig};
use crate::PixelEncoding;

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
    /// Scene families, one drawn per scene: yard, forest, indoor, urban, wires, warehouse,
    /// scaffold (comma-separated), `training` (all but the held-out warehouse and scaffold) or
    /// `all`.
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
    /// Scale each scene's world (its geometry and the camera's path) by a factor drawn
    /// log-uniformly from LOW-HIGH, e.g. 0.6-1.8: rooms, aisles and trees in sizes their family
    /// does not make [default: as generated].
    #[arg(long, value_name = "LOW-HIGH", value_parser = parse_scale_range)]
    pub scale_range: Option<(f64, f64)>,
    /// Image topic; camera info goes to `camera_info` in the same namespace.
    #[arg(long, default_value = "/camera/depth/image_raw")]
    pub topic: String,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

/// `LOW-HIGH` -> (LOW, HIGH), `None` where it is not two numbers around a dash.
fn split_range(text: &str) -> Option<(f64, f64)> {
    let (a, b) = text.split_once('-')?;
    Some((a.trim().parse().ok()?, b.trim().parse().ok()?))
}

/// `0.6-1.8` -> (0.6, 1.8): a world scale range.
pub fn parse_scale_range(text: &str) -> Result<(f64, f64), String> {
    let (lo, hi) = split_range(text)
        .ok_or_else(|| format!("{text:?}: expected LOW-HIGH scale factors, e.g. 0.6-1.8"))?;
    if !(lo >= 0.1 && hi <= 10.0 && lo <= hi) {
        return Err(format!("{text:?}: need 0.1 <= LOW <= HIGH <= 10"));
    }
    Ok((lo, hi))
}

/// `60-110` -> (60, 110).
pub fn parse_degree_range(text: &str) -> Result<(f64, f64), String> {
    let (lo, hi) = split_range(text)
        .ok_or_else(|| format!("{text:?}: expected LOW-HIGH in degrees, e.g. 60-110"))?;
    if !(lo > 1.0 && hi < 179.0 && lo <= hi) {
        return Err(format!("{text:?}: need 1 < LOW <= HIGH < 179 degrees"));
    }
    Ok((lo, hi))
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
        scale_range: args.scale_range,
    };
    let pixel_encoding = match args.encoding {
        Encoding::Float32 => PixelEncoding::Float32Metres,
        Encoding::Uint16 => PixelEncoding::Uint16Millimetres,
    };
    let written = write_log(
        &LogOptions {
            out: args.out.clone(),
            frames: args.frames,
            config,
            encoding: pixel_encoding,
            topic: args.topic.clone(),
        },
        ctx,
    )?;
    let (info_topic, out) = (written.camera_info_topic, &args.out);
    let seconds = written.seconds;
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
