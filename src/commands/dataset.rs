//! `dce dataset build LOGS... -o DATASET.mcap --robot-radius R`, `dce dataset info DATASET.mcap`
//! and `dce dataset merge PART... -o DATASET.mcap`: one archival MCAP of depth, collision and
//! camera info per frame, with its split and provenance (layout in [`crate::dataset`]; the
//! build in [`crate::dataset::build`], the merge of a sharded build's parts in
//! [`crate::dataset::merge`]).

use std::path::PathBuf;

use super::{Context, Outcome};
use crate::collision::RobotShape;
use crate::dataset::build::{build, BuildOptions};
use crate::dataset::info::describe;
use crate::dataset::merge::merge;
use crate::log::ReadArgs;
use crate::model::Preset;
use crate::shard::ShardSpec;

#[derive(Debug, clap::Subcommand)]
pub enum DatasetCommand {
    /// Build one dataset MCAP (depth, collision image, camera info, split, provenance) from logs.
    Build(BuildArgs),
    /// What a dataset holds: frames per split, sources, parameters, image size, value statistics.
    Info(InfoArgs),
    /// Combine the parts of a sharded build (`dataset build --shard I/N`), given in any order,
    /// into the file a build of all inputs on one machine writes, byte for byte.
    Merge(MergeArgs),
}

#[derive(Debug, clap::Args)]
pub struct BuildArgs {
    /// Logs to read: MCAP files, ROS 1 .bag files, ROS 2 bag folders, or folders of them.
    #[arg(required = true, value_name = "LOGS")]
    pub inputs: Vec<PathBuf>,
    /// The dataset MCAP to write (replaced atomically if it exists).
    #[arg(short = 'o', long = "out", value_name = "DATASET.mcap")]
    pub output: PathBuf,
    /// Half the edge of the robot's axis-aligned cube, in metres (the paper uses 0.2).
    #[arg(long = "robot-radius", value_name = "M")]
    pub robot_radius_m: f32,
    /// exact or paper (see `dce collide --help`).
    #[arg(long, default_value = "exact", value_name = "METHOD")]
    pub method: super::args::MethodArg,
    /// Keep every Nth depth frame of each stream (1: all).
    #[arg(long, default_value_t = 1, value_name = "N")]
    pub every: u64,
    /// Resize every frame (nearest neighbour) to paper (480x270), small (240x135) or WIDTHxHEIGHT.
    #[arg(long, value_name = "SIZE")]
    pub resize: Option<String>,
    /// Skip frames whose share of valid pixels is below this.
    #[arg(long = "min-valid", default_value_t = 0.1, value_name = "F")]
    pub min_valid: f64,
    /// Share of frames in the test split (by a hash of the source's SHA-256 and the frame's log time).
    #[arg(long = "test-fraction", default_value_t = 0.15, value_name = "F")]
    pub test_fraction: f64,
    /// Build only part I of N of the inputs (`I/N`), or the part a job array's task is given
    /// (`auto`: Slurm, AWS Batch, GCP Batch, Cloud Run; `auto/N` on Kubernetes Indexed Jobs).
    /// Parts combine with `dce dataset merge` into the file a build of all inputs writes.
    #[arg(long, value_name = "I/N|auto")]
    pub shard: Option<ShardSpec>,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub read: ReadArgs,
}

#[derive(Debug, clap::Args)]
pub struct InfoArgs {
    /// The dataset MCAP.
    pub dataset: PathBuf,
    /// Print as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, clap::Args)]
pub struct MergeArgs {
    /// The parts (`dce dataset build --shard I/N -o part-I.mcap`), in any order: every shard of
    /// one build, each once.
    #[arg(required = true, value_name = "PARTS")]
    pub parts: Vec<PathBuf>,
    /// The dataset MCAP to write (replaced atomically if it exists).
    #[arg(short = 'o', long = "out", value_name = "DATASET.mcap")]
    pub output: PathBuf,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn run(cmd: &DatasetCommand, ctx: &Context) -> anyhow::Result<Outcome> {
    match cmd {
        DatasetCommand::Build(a) => build_dataset(a, ctx),
        DatasetCommand::Info(a) => info(a),
        DatasetCommand::Merge(a) => merge_parts(a, ctx),
    }
}

fn build_dataset(args: &BuildArgs, ctx: &Context) -> anyhow::Result<Outcome> {
    let robot = RobotShape::cube(args.robot_radius_m)
        .map_err(|e| anyhow::anyhow!("--robot-radius: {e}"))?;
    if args.every == 0 {
        anyhow::bail!("--every 0: need N >= 1");
    }
    if !(0.0..1.0).contains(&args.test_fraction) {
        anyhow::bail!("--test-fraction {}: need 0 <= f < 1", args.test_fraction);
    }
    if !(0.0..=1.0).contains(&args.min_valid) {
        anyhow::bail!("--min-valid {}: need 0 <= f <= 1", args.min_valid);
    }
    let resize = match &args.resize {
        Some(s) => {
            let (w, h) = Preset::parse(s)
                .map_err(|e| anyhow::anyhow!("--resize: {e}"))?
                .size();
            if w == 0 || h == 0 {
                anyhow::bail!("--resize {s}: width and height must be positive");
            }
            Some((w, h))
        }
        None => None,
    };
    let opts = BuildOptions {
        inputs: args.inputs.clone(),
        output: args.output.clone(),
        robot,
        method: args.method.into(),
        every: args.every,
        resize,
        resize_text: args.resize.clone(),
        min_valid: args.min_valid,
        test_fraction: args.test_fraction,
        shard: args.shard,
        read: ctx.read_options(&args.read)?,
    };
    let built = build(&opts, ctx)?;

    let (totals, shard) = (&built.totals, built.shard);
    ctx.say(format!(
        "{}{} -> {}: {} frames ({} train, {} test) from {} sources in {:.2} s; skipped {} below --min-valid, {} unreadable, {} by --every",
        args.inputs.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(" "),
        shard.map(|s| format!(" (shard {s}: {} of {} sources)", built.sources.len(), built.sources_total)).unwrap_or_default(),
        args.output.display(),
        built.written(),
        totals.train,
        totals.test,
        built.sources.len(),
        built.seconds,
        totals.skipped_low_valid,
        totals.skipped_unreadable,
        totals.skipped_by_every
    ));
    if args.json {
        let out = serde_json::json!({
            "output": args.output, "shard": shard.map(|s| s.to_string()), "frames": built.written(), "train": totals.train, "test": totals.test,
            "sources": built.sources.iter().map(|(_, s)| s).collect::<Vec<_>>(), "skipped_low_valid": totals.skipped_low_valid,
            "skipped_unreadable": totals.skipped_unreadable, "skipped_by_every": totals.skipped_by_every,
            "seconds": built.seconds,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(Outcome::lost_if(totals.skipped_unreadable > 0))
}

fn info(args: &InfoArgs) -> anyhow::Result<Outcome> {
    let d = describe(&args.dataset)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&d.json)?);
    } else {
        println!("{}", d.text);
    }
    Ok(Outcome::Success)
}

fn merge_parts(args: &MergeArgs, ctx: &Context) -> anyhow::Result<Outcome> {
    let merged = merge(&args.parts, &args.output, ctx)?;
    let totals = &merged.totals;
    ctx.say(format!(
        "{} parts -> {}: {} frames ({} train, {} test) from {} sources in {:.2} s",
        merged.parts.len(),
        args.output.display(),
        merged.written(),
        totals.train,
        totals.test,
        merged.sources_total,
        merged.seconds
    ));
    if args.json {
        let out = serde_json::json!({
            "output": args.output,
            "parts": merged.parts,
            "frames": merged.written(), "train": totals.train, "test": totals.test, "sources": merged.sources_total,
            "skipped_low_valid": totals.skipped_low_valid, "skipped_unreadable": totals.skipped_unreadable,
            "skipped_by_every": totals.skipped_by_every, "seconds": merged.seconds,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(Outcome::lost_if(totals.skipped_unreadable > 0))
}
