//! Batch mode of `dce collide|encode|convert IN_FOLDER OUT_FOLDER`: the flags it adds, and the
//! run over every log under the input with its summary ([`crate::batch`] has what a batch does:
//! one output per log, `dce.batch` records, `--skip-existing`, `--shard`, failures that do not
//! stop the others).

use std::collections::BTreeMap;
use std::path::Path;

use super::{Context, Outcome};
pub use crate::batch::{is_batch, Job, META_BATCH};

/// The arguments batch mode adds to `collide`, `encode` and `convert`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct BatchArgs {
    /// With a folder or prefix as input: leave an output whose recorded input SHA-256 and
    /// options match this run's (a retried job resumes where it stopped).
    #[arg(long)]
    pub skip_existing: bool,
    /// With a folder or prefix as input: only the logs of part I of N (`I/N`, by a stable hash
    /// of the relative name), or the part a job array's task is given (`auto`: Slurm, AWS
    /// Batch, GCP Batch, Cloud Run; `auto/N` on Kubernetes Indexed Jobs).
    #[arg(long, value_name = "I/N|auto")]
    pub shard: Option<crate::shard::ShardSpec>,
}

/// The batch flags are an error with one log as input (they would be silently ignored).
pub fn check_single(args: &BatchArgs) -> anyhow::Result<()> {
    if args.shard.is_some() || args.skip_existing {
        anyhow::bail!(
            "--shard and --skip-existing need a folder or prefix of logs as input (one output \
             per log); with one log, give it to one task"
        );
    }
    Ok(())
}

/// Everything a command gives [`run`] (as [`crate::batch::Plan`], with the flags as given).
pub struct Batch<'a> {
    pub command: &'a str,
    pub input: &'a Path,
    pub output: &'a Path,
    pub args: &'a BatchArgs,
    pub json: bool,
    /// The options that make an output what it is, as text (compared by `--skip-existing`).
    pub options: String,
    /// Which inputs (by relative name) the command reads.
    pub keep: &'a dyn Fn(&Path) -> bool,
}

/// What a command does with one file of a batch: `(job, dce.batch record)` -> its outcome and
/// summary.
pub type OneFile<'a> =
    dyn Fn(&Job, BTreeMap<String, String>) -> anyhow::Result<(Outcome, serde_json::Value)> + 'a;

/// Runs `one` over every job: `one(job, record)` writes `job.output` with `record` as its
/// `dce.batch` metadata record and gives its outcome and summary.
pub fn run(b: Batch<'_>, ctx: &Context, one: &OneFile<'_>) -> anyhow::Result<Outcome> {
    let plan = crate::batch::Plan {
        command: b.command,
        input: b.input,
        output: b.output,
        skip_existing: b.args.skip_existing,
        shard: b.args.shard,
        options: b.options,
        keep: b.keep,
    };
    let summary = crate::batch::run(&plan, ctx, &|job, record| {
        let (outcome, value) = one(job, record)?;
        Ok((outcome == Outcome::LostData, value))
    })?;
    ctx.say(format!(
        "{} {} -> {}: {} files{}: {} done, {} with lost data, {} up to date, {} failed, in {:.2} s",
        b.command,
        b.input.display(),
        b.output.display(),
        summary.files,
        summary
            .shard
            .as_ref()
            .map(|s| format!(" (shard {s} of {})", summary.files_in_all_shards))
            .unwrap_or_default(),
        summary.done,
        summary.lost_data,
        summary.up_to_date,
        summary.failed,
        summary.seconds
    ));
    if b.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    }
    if summary.failed > 0 {
        let first = summary
            .results
            .iter()
            .find(|r| r.status == "failed")
            .map(|r| {
                format!(
                    "{}: {}",
                    r.input.display(),
                    r.error.as_deref().unwrap_or("")
                )
            })
            .unwrap_or_default();
        anyhow::bail!(
            "{} of {} files failed (the others were written; run again with --skip-existing to \
             redo only those); first: {first}",
            summary.failed,
            summary.files
        );
    }
    Ok(Outcome::lost_if(summary.lost_data > 0))
}
