//! `dce collide IN OUT.mcap --robot-radius R [--method exact|paper] [--depth-topic T ...]`:
//! a copy of the log with, after every depth frame, its collision image on `<T>/collision`.
//!
//! Every input record is copied byte for byte (the log layer's rewrite path); each collision
//! frame is a 32FC1 image in metres, in the input frame's message schema and family, with its
//! header (stamp, frame id) and its log and publish times. A metadata record `dce.collision`
//! says how the images were made (robot shape and radius, method, range limits, dce version).
//! The output appears only when complete: an error or Ctrl-C leaves no file.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;

use super::{Context, Outcome};
use crate::collision::{collision_image, CollisionMethod, RobotShape};
use crate::log::ReadArgs;
use crate::log::{rewrite, DepthFrame, Derived, RewriteSummary};

#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// The log to read: an MCAP file, a ROS 1 .bag or a ROS 2 bag folder; or a folder of
    /// them (then OUT is a folder: one output per log under the same name). A path or a URL
    /// (s3://, gs://, az://, http(s)://, file://; a prefix ending in / is a folder).
    pub input: PathBuf,
    /// The MCAP file to write (replaced atomically if it exists; never the input), or a URL
    /// (uploaded, appearing only when complete).
    pub output: PathBuf,
    /// Half the edge of the robot's axis-aligned cube, in metres (the paper uses 0.2).
    #[arg(long = "robot-radius", value_name = "M")]
    pub robot_radius_m: f32,
    /// exact: first entry of each ray into the union of cubes around every valid pixel;
    /// paper: the authors' approximation (Canny edges, every 5th edge as a cube, depth shortened by r).
    #[arg(long, default_value = "exact", value_name = "METHOD")]
    pub method: super::args::MethodArg,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub batch: super::batch::BatchArgs,
    /// The `dce.batch` record of this output (batch mode sets it).
    #[arg(skip)]
    pub batch_record: Option<BTreeMap<String, String>>,
    #[command(flatten)]
    pub read: ReadArgs,
    #[command(flatten)]
    pub rerun: super::args::RerunArgs,
}

/// What `dce collide` did (the `--json` output).
#[derive(Debug, Clone, serde::Serialize)]
pub struct CollideSummary {
    pub input: PathBuf,
    pub output: PathBuf,
    pub method: CollisionMethod,
    pub robot_radius_m: f32,
    pub frames: u64,
    pub skipped: Vec<SkippedFrame>,
    /// With `--recover`: what could not be read, in words.
    pub lost: Vec<String>,
    pub seconds: f64,
    pub frames_per_second: f64,
}

/// A depth frame that got no collision image, and why.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SkippedFrame {
    pub topic: String,
    pub log_time_ns: u64,
    pub reason: String,
}

/// One log, or with a folder (prefix) as input every log under it ([`super::batch`]).
pub fn run(args: &Args, ctx: &Context) -> anyhow::Result<Outcome> {
    if !super::batch::is_batch(&args.input) {
        super::batch::check_single(&args.batch)?;
        let (outcome, value) = run_file(args, ctx)?;
        if args.json {
            println!("{}", serde_json::to_string_pretty(&value)?);
        }
        return Ok(outcome);
    }
    let opts = ctx.read_options(&args.read)?;
    let options = format!(
        "robot_radius_m={} method={} read={opts:?}",
        args.robot_radius_m,
        CollisionMethod::from(args.method)
    );
    let batch = super::batch::Batch {
        command: "collide",
        input: &args.input,
        output: &args.output,
        args: &args.batch,
        json: args.json,
        options,
        keep: &|_| true,
    };
    super::batch::run(batch, ctx, &|job, record| {
        let mut a = args.clone();
        a.input = job.input.clone();
        a.output = job.output.clone();
        a.batch_record = Some(record);
        run_file(&a, ctx)
    })
}

/// One log.
pub fn run_file(args: &Args, ctx: &Context) -> anyhow::Result<(Outcome, serde_json::Value)> {
    let robot = RobotShape::cube(args.robot_radius_m)
        .map_err(|e| anyhow::anyhow!("--robot-radius: {e}"))?;
    let method = CollisionMethod::from(args.method);
    let opts = ctx.read_options(&args.read)?;
    let limits = opts.limits;
    let mut meta = vec![(
        "dce.collision".to_string(),
        crate::collision::metadata_record(&robot, method, limits),
    )];
    if let Some(record) = &args.batch_record {
        meta.push((super::batch::META_BATCH.to_string(), record.clone()));
    }
    args.rerun.check_available().map_err(anyhow::Error::msg)?;
    #[cfg(feature = "rerun")]
    let recorder = match args.rerun.wanted() {
        true => {
            let topics = crate::view::depth_topics(&crate::log::Log::open(&args.input)?, &opts)?;
            args.rerun.recorder_beside(
                &args.input,
                crate::view::blueprint(&topics, &[], &[]),
                limits,
            )?
        }
        false => None,
    };
    let transform = |f: &DepthFrame| -> crate::Result<Vec<Derived>> {
        let image = collision_image(&f.image, &f.intrinsics, &robot, method, limits);
        #[cfg(feature = "rerun")]
        if let Some(rec) = &recorder {
            rec.log_frame(&crate::view::FrameView {
                topic: &f.topic,
                index: f.index,
                log_time_ns: f.log_time_ns,
                intrinsics: &f.intrinsics,
                depth: &f.image,
                collision: Some(&image.depth_m),
                layers: Vec::new(),
                latents: Vec::new(),
            })?;
        }
        Ok(vec![Derived::Image {
            suffix: "collision".to_string(),
            metres: image.depth_m,
        }])
    };

    let started = Instant::now();
    let progress = ctx.progress(None, "collide");
    let result = rewrite::rewrite(
        &args.input,
        &args.output,
        &opts,
        &meta,
        &transform,
        &progress,
    );
    progress.finish_and_clear();
    let summary: RewriteSummary = result.with_context(|| {
        format!(
            "collision images of {} into {}",
            args.input.display(),
            args.output.display()
        )
    })?;
    #[cfg(feature = "rerun")]
    if let Some(rec) = recorder {
        if let Some(p) = rec.finish().context("finishing the rerun recording")? {
            ctx.say(format!("rerun recording saved to {}", p.display()));
        }
    }
    let seconds = started.elapsed().as_secs_f64();

    let out = CollideSummary {
        input: args.input.clone(),
        output: args.output.clone(),
        method,
        robot_radius_m: args.robot_radius_m,
        frames: summary.frames,
        skipped: summary
            .skipped
            .iter()
            .map(|(topic, log_time_ns, reason)| SkippedFrame {
                topic: topic.clone(),
                log_time_ns: *log_time_ns,
                reason: reason.clone(),
            })
            .collect(),
        lost: summary.lost.clone(),
        seconds,
        frames_per_second: if seconds > 0.0 {
            summary.frames as f64 / seconds
        } else {
            0.0
        },
    };
    report(ctx, &out);
    let value = serde_json::to_value(&out)?;
    let lost = !(out.skipped.is_empty() && out.lost.is_empty());
    Ok((Outcome::lost_if(lost), value))
}

fn report(ctx: &Context, s: &CollideSummary) {
    ctx.say(format!(
        "{} -> {}: {} collision images ({}, r = {} m) in {:.2} s, {:.1} frames/s",
        s.input.display(),
        s.output.display(),
        s.frames,
        s.method,
        s.robot_radius_m,
        s.seconds,
        s.frames_per_second
    ));
    if !s.skipped.is_empty() {
        // Group by reason: a log with a bad stream would otherwise print a line per frame.
        let mut by_reason: BTreeMap<&str, (usize, &SkippedFrame)> = BTreeMap::new();
        for f in &s.skipped {
            by_reason.entry(f.reason.as_str()).or_insert((0, f)).0 += 1;
        }
        ctx.say(format!(
            "skipped {} frames (no collision image written for them):",
            s.skipped.len()
        ));
        for (reason, (n, first)) in by_reason {
            ctx.say(format!(
                "  {n} x {reason} (first: topic {} at log time {} ns)",
                first.topic, first.log_time_ns
            ));
        }
    }
    for lost in &s.lost {
        ctx.say(format!("lost: {lost}"));
    }
}
