//! `dce convert IN OUT.mcap`: a ROS 1 `.bag`, a ROS 2 bag folder or a `.db3` file to MCAP.
//!
//! Every connection / topic becomes a channel with the bag's schema, every message keeps its
//! bytes and its times ([`crate::log::convert`]); an error or Ctrl-C leaves nothing.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;

use super::{Context, Outcome};
use crate::log::convert::convert_source;

#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// The bag: a ROS 1 .bag file, a ROS 2 bag folder (with metadata.yaml) or a lone .db3 file.
    pub input: PathBuf,
    /// The MCAP file to write (replaced atomically if it exists).
    pub output: PathBuf,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub batch: super::batch::BatchArgs,
    /// The `dce.batch` record of this output (batch mode sets it).
    #[arg(skip)]
    pub batch_record: Option<BTreeMap<String, String>>,
}

/// One bag, or with a folder (prefix) as input every bag under it ([`super::batch`]; MCAP
/// files there are left out: they need no conversion).
pub fn run(args: &Args, ctx: &Context) -> anyhow::Result<Outcome> {
    if !super::batch::is_batch(&args.input) {
        super::batch::check_single(&args.batch)?;
        let (outcome, value) = run_file(args, ctx)?;
        if args.json {
            println!("{}", serde_json::to_string_pretty(&value)?);
        }
        return Ok(outcome);
    }
    let options = format!("recover={}", ctx.recover);
    let batch = super::batch::Batch {
        command: "convert",
        input: &args.input,
        output: &args.output,
        args: &args.batch,
        json: args.json,
        options,
        keep: &|rel| rel.extension().is_none_or(|e| e != "mcap"),
    };
    super::batch::run(batch, ctx, &|job, record| {
        let mut a = args.clone();
        a.input = job.input.clone();
        a.output = job.output.clone();
        a.batch_record = Some(record);
        run_file(&a, ctx)
    })
}

/// One bag.
pub fn run_file(args: &Args, ctx: &Context) -> anyhow::Result<(Outcome, serde_json::Value)> {
    if !crate::bag::is_bag(&args.input) {
        anyhow::bail!(
            "{}: not a bag (dce convert reads ROS 1 .bag files, ROS 2 bag folders and .db3 files; MCAP files need no conversion)",
            args.input.display()
        );
    }
    let same_file = |a: &Path, b: &Path| {
        if crate::storage::is_remote(a) || crate::storage::is_remote(b) {
            return a == b;
        }
        let (a, b) = (crate::storage::localize(a), crate::storage::localize(b));
        matches!((a.canonicalize(), b.canonicalize()), (Ok(x), Ok(y)) if x == y)
    };
    if same_file(&args.input, &args.output) {
        anyhow::bail!(
            "{}: the output would replace the bag being read; give another output path",
            args.output.display()
        );
    }
    let started = Instant::now();
    let mut source = crate::bag::open(&args.input)?;
    for warning in source.warnings() {
        ctx.say(format!("warning: {warning}"));
    }
    let progress = ctx.progress(None, "converting");
    let summary = convert_source(
        source.as_mut(),
        &args.input,
        &args.output,
        ctx.recover,
        args.batch_record.as_ref(),
        &|n| {
            if n % 256 == 0 {
                progress.set_position(n);
            }
        },
    )
    .with_context(|| {
        format!(
            "converting {} to {}",
            args.input.display(),
            args.output.display()
        )
    })?;
    progress.finish_and_clear();

    let seconds = started.elapsed().as_secs_f64();
    ctx.say(format!(
        "{} -> {}: {} messages on {} channels (profile {}), {:.1} MB in {:.2} s",
        args.input.display(),
        args.output.display(),
        summary.messages,
        summary.channels.len(),
        summary.profile,
        summary.output_bytes as f64 / 1e6,
        seconds
    ));
    for c in &summary.channels {
        let schema = if c.schema.is_empty() {
            "(no schema)".to_string()
        } else {
            format!("{} ({})", c.schema, c.schema_encoding)
        };
        ctx.say(format!(
            "  {:<40} {:>8} msgs  {schema}",
            c.topic, c.messages
        ));
    }
    for lost in &summary.lost {
        ctx.say(format!("lost: {lost}"));
    }
    let value = serde_json::to_value(&summary)?;
    Ok((Outcome::lost_if(!summary.lost.is_empty()), value))
}
