//! `dce view LOG [--model DCE] [--vae VAE] [--baselines fft,wavelet] [--latent N]
//! (--save FILE.rrd | --connect [URL] | --spawn)`: every depth frame of the log, its collision
//! image and each method's reconstruction, signed error maps, latents and per-frame scores,
//! streamed to the rerun viewer (entities and timelines: [`crate::view`]).
//!
//! The truth collision image is the log's `<T>/collision` (from `dce collide`) when it has one
//! and `--robot-radius` is not given; otherwise it is computed (`--method`, radius from
//! `--robot-radius`, else the DCE model's, else 0.2 m). The P(x) of the VAE and the baselines
//! use the same robot and method. `--save` writes the `.rrd` to a temporary file beside it and
//! renames it when complete.

use std::collections::HashSet;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;

use super::{Context, Outcome};
use crate::baselines::{baseline_input, Baseline};
use crate::collision::{collision_image, CollisionMethod, RobotShape};
use crate::log::ReadArgs;
use crate::log::{FrameItem, Log};
use crate::model::{Model, ModelKind};
use crate::view::compare::{Compared, Comparison, TruthQueue};
use crate::view::{FrameView, Layer, Recorder, Sink};
use crate::RangeLimits;

#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("sink").required(true).args(["save", "connect", "spawn"])))]
pub struct Args {
    /// An MCAP log, a ROS 1 .bag or a ROS 2 bag folder (ideally from `dce collide`).
    pub log: PathBuf,
    /// A DCE model (`dce train` / `dce import-weights`): its collision-image reconstruction and latent.
    #[arg(long, value_name = "DCE")]
    pub model: Option<PathBuf>,
    /// A vanilla VAE model: its depth reconstruction, P of it, and its latent.
    #[arg(long, value_name = "VAE")]
    pub vae: Option<PathBuf>,
    /// Baselines to show: fft, wavelet, or none.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "fft,wavelet",
        value_name = "LIST"
    )]
    pub baselines: Vec<String>,
    /// Latent size of the baselines [default: the DCE's (else the VAE's) latent size, else 64].
    #[arg(long, value_name = "N")]
    pub latent: Option<usize>,
    /// Compute the truth collision images with this robot radius (metres) instead of reading
    /// `<T>/collision` from the log; also the robot of P(x).
    #[arg(long = "robot-radius", value_name = "M")]
    pub robot_radius_m: Option<f32>,
    /// Collision-image function for computed truths and P(x): exact (default) or paper.
    #[arg(long, default_value = "exact", value_name = "METHOD")]
    pub method: String,
    /// Show at most this many frames (all streams together, in log order).
    #[arg(long, value_name = "N")]
    pub max_frames: Option<u64>,
    /// Write the recording to this .rrd file (replaced atomically).
    #[arg(long, value_name = "FILE.rrd")]
    pub save: Option<PathBuf>,
    /// Stream to a running viewer over gRPC [default URL: rerun+http://127.0.0.1:9876/proxy].
    #[arg(long, value_name = "URL", num_args = 0..=1, default_missing_value = "")]
    pub connect: Option<String>,
    /// Start the rerun viewer (needs `rerun` on PATH: `pip install rerun-sdk==0.36.3`) and stream to it.
    #[arg(long)]
    pub spawn: bool,
    #[command(flatten)]
    pub read: ReadArgs,
}

fn load(path: &std::path::Path, kind: ModelKind, flag: &str) -> anyhow::Result<Model> {
    let m = Model::load(path).with_context(|| format!("{flag} {}", path.display()))?;
    m.require_kind(kind, &format!("dce view {flag}"))?;
    Ok(m)
}

pub fn run(args: &Args, ctx: &Context) -> anyhow::Result<Outcome> {
    let started = Instant::now();
    let sink = match (&args.save, &args.connect, args.spawn) {
        (Some(p), None, false) => Sink::Save(p.clone()),
        (None, Some(url), false) => Sink::Connect((!url.is_empty()).then(|| url.clone())),
        (None, None, true) => Sink::Spawn,
        _ => anyhow::bail!("give exactly one of --save FILE.rrd, --connect [URL], --spawn"),
    };
    if let Some(p) = &args.save {
        if crate::view::same_file(p, &args.log) {
            anyhow::bail!(
                "--save {}: that is the input log; dce never overwrites its input",
                p.display()
            );
        }
    }
    let method: CollisionMethod = args.method.parse()?;
    let mut baselines = Vec::new();
    for name in &args.baselines {
        if name.trim().is_empty() || name.trim() == "none" {
            continue;
        }
        let b: Baseline = name.parse()?;
        if !baselines.contains(&b) {
            baselines.push(b);
        }
    }
    let dce = args
        .model
        .as_ref()
        .map(|p| load(p, ModelKind::Dce, "--model"))
        .transpose()?;
    let vae = args
        .vae
        .as_ref()
        .map(|p| load(p, ModelKind::Vae, "--vae"))
        .transpose()?;
    let latent = args
        .latent
        .or_else(|| dce.as_ref().map(|m| m.meta().latent))
        .or_else(|| vae.as_ref().map(|m| m.meta().latent))
        .unwrap_or(64);
    if latent < 2 {
        anyhow::bail!("--latent {latent}: need at least 2 (the FFT keeps n/2 coefficients)");
    }
    // The models' preprocessing fixes the range limits, as in `dce score`.
    let mut limits = ctx.limits;
    for m in dce.iter().chain(vae.iter()) {
        let ml = m.meta().limits;
        if ctx.limits != RangeLimits::default() && ctx.limits != ml {
            anyhow::bail!(
                "--min-range/--max-range {}/{} differ from the model's {}/{}; leave them out to use the model's",
                ctx.limits.min_m,
                ctx.limits.max_m,
                ml.min_m,
                ml.max_m
            );
        }
        limits = ml;
    }
    let radius = args
        .robot_radius_m
        .or_else(|| dce.as_ref().and_then(|m| m.meta().robot_radius_m))
        .unwrap_or(0.2);
    let robot = RobotShape::cube(radius).map_err(|e| anyhow::anyhow!("--robot-radius: {e}"))?;

    let log = Log::open(&args.log)?;
    let mut read = ctx.read_options(&args.read)?;
    read.limits = limits;
    let streams = log.depth_streams(&read)?;
    log.check_intrinsics(&read)?;
    let topics: Vec<String> = streams.iter().map(|s| s.topic.clone()).collect();
    let channels: HashSet<String> = log.channels()?.into_iter().map(|c| c.topic).collect();
    let truth_topics: Vec<String> = if args.robot_radius_m.is_some() {
        Vec::new()
    } else {
        topics
            .iter()
            .map(|t| format!("{t}/collision"))
            .filter(|t| channels.contains(t))
            .collect()
    };
    let mut truths = if truth_topics.is_empty() {
        None
    } else {
        // Collision values below min range are real (a near wall minus the robot): keep them.
        let mut truth_read = read.clone();
        truth_read.limits.min_m = 0.0;
        Some(TruthQueue::new(
            log.image_frames(&truth_topics, &truth_read)?,
        ))
    };

    let mut comparison = Comparison::new(dce, vae, baselines, latent, robot, method, limits);
    let (layers, latents) = comparison.names();
    let blueprint = crate::view::blueprint(&topics, &layers, &latents);
    let mut recorder = Recorder::new(&sink, Some(blueprint), limits)?;

    let max_frames = args.max_frames.unwrap_or(u64::MAX);
    let progress = ctx.progress(
        Some(
            streams
                .iter()
                .map(|s| s.frames)
                .sum::<u64>()
                .min(max_frames),
        ),
        "view",
    );
    let (mut shown, mut skipped, mut computed_truths) = (0u64, 0u64, 0u64);
    for item in log.frames(&read)? {
        if shown >= max_frames {
            break;
        }
        let f = match item? {
            FrameItem::Frame(f) => f,
            FrameItem::Skipped {
                topic,
                log_time_ns,
                reason,
            } => {
                skipped += 1;
                ctx.say(format!(
                    "skipped {topic} at log time {log_time_ns} ns: {reason}"
                ));
                continue;
            }
        };
        let at = || format!("{} at log time {} ns", f.topic, f.log_time_ns);
        let (w, h) = (f.image.width, f.image.height);
        let from_log = match truths.as_mut() {
            Some(q) => q.take(&f.topic, f.log_time_ns)?,
            None => None,
        };
        let collision: Vec<f32> = match from_log {
            Some(c) if c.width == w && c.height == h => baseline_input(&c, limits.max_m),
            Some(c) => anyhow::bail!(
                "{}: its collision image is {}x{}, the depth {w}x{h}",
                at(),
                c.width,
                c.height
            ),
            None => {
                computed_truths += 1;
                collision_image(&f.image, &f.intrinsics, &robot, method, limits).depth_m
            }
        };
        let Compared { images, codes } = comparison.frame(&f)?;
        let view = FrameView {
            topic: &f.topic,
            index: f.index,
            log_time_ns: f.log_time_ns,
            intrinsics: &f.intrinsics,
            depth: &f.image,
            collision: Some(&collision),
            layers: images
                .iter()
                .map(|(name, m, truth)| Layer {
                    name: name.clone(),
                    metres: m,
                    truth: *truth,
                })
                .collect(),
            latents: codes
                .iter()
                .map(|(n, m)| (n.clone(), m.as_slice()))
                .collect(),
        };
        recorder
            .log_frame(&view)
            .with_context(|| format!("streaming {}", at()))?;
        shown += 1;
        progress.set_position(shown);
    }
    progress.finish_and_clear();
    let saved = recorder.finish()?;
    let lost = log.lost();
    ctx.say(format!(
        "view: {shown} frames of {} stream(s) ({} layers; collision truth {}) {} in {:.1} s{}",
        topics.len(),
        layers.len(),
        if computed_truths == 0 {
            "from the log".to_string()
        } else {
            format!("computed for {computed_truths} frames ({method}, r = {radius} m)")
        },
        match (&saved, &sink) {
            (Some(p), _) => format!("saved to {}", p.display()),
            (None, Sink::Spawn) => "sent to the spawned viewer".to_string(),
            (None, _) => "sent to the viewer".to_string(),
        },
        started.elapsed().as_secs_f64(),
        if skipped > 0 {
            format!("; {skipped} frames could not be read")
        } else {
            String::new()
        }
    ));
    for l in &lost {
        ctx.say(format!("lost: {l}"));
    }
    if shown == 0 {
        anyhow::bail!("{}: no depth frame could be shown", args.log.display());
    }
    Ok(Outcome::lost_if(skipped > 0 || !lost.is_empty()))
}
