//! Many inputs in one command (the library behind `dce collide|encode|convert IN_FOLDER
//! OUT_FOLDER`, folders or object storage prefixes). Every log under the input (`.mcap` and
//! `.bag` files at any depth, and ROS 2 bag folders: a folder with a `metadata.yaml`) gives one
//! output under the same relative name, with the extension `.mcap` (`a/run.bag` ->
//! `a/run.mcap`, the bag folder `b/` -> `b.mcap`).
//!
//! Each output records, in its `dce.batch` metadata record, the command, the input's relative
//! name and SHA-256 and the options that made it; `--skip-existing` leaves an output whose
//! record matches, so a retried job redoes only what is missing or stale. A file that fails
//! does not stop the others: the run goes on, and its [`BatchSummary`] says which failed and
//! why (the command then exits with an error; exit code 3 when no file failed but data was
//! lost in some).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::model::data::{content_id, content_id_hex};
use crate::progress::Progress;
use crate::shard::ShardSpec;
use crate::storage;

pub use crate::log::META_BATCH;

/// Whether `input` is a folder (or prefix) of logs rather than one log (a ROS 2 bag folder is
/// one log).
pub fn is_batch(input: &Path) -> bool {
    crate::log::Input::is_folder_of_logs(input)
}

/// One input and the output it gives.
#[derive(Debug, Clone)]
pub struct Job {
    /// The input's name relative to the input folder.
    pub rel: PathBuf,
    pub input: PathBuf,
    pub output: PathBuf,
}

/// The inputs under `input` that `keep` accepts (given the relative name), and their outputs
/// under `output`, in name order.
pub fn jobs(input: &Path, output: &Path, keep: &dyn Fn(&Path) -> bool) -> anyhow::Result<Vec<Job>> {
    let mut out: Vec<Job> = Vec::new();
    let mut seen: BTreeMap<PathBuf, PathBuf> = BTreeMap::new();
    // An output folder inside the input folder holds outputs, not inputs.
    let (in_text, out_text) = (input.to_string_lossy(), output.to_string_lossy());
    let outputs_inside = out_text
        .strip_prefix(in_text.trim_end_matches('/'))
        .filter(|rest| rest.starts_with('/'))
        .map(|rest| PathBuf::from(rest.trim_matches('/')));
    for rel in crate::model::data::log_entries(input)? {
        if !keep(&rel) || outputs_inside.as_ref().is_some_and(|o| rel.starts_with(o)) {
            continue;
        }
        let out_rel = rel.with_extension("mcap");
        if let Some(other) = seen.insert(out_rel.clone(), rel.clone()) {
            anyhow::bail!(
                "{} and {} under {} would both be written to {}; rename one of them",
                other.display(),
                rel.display(),
                input.display(),
                storage::join(output, &out_rel).display()
            );
        }
        out.push(Job {
            input: crate::model::data::entry_path(input, &rel),
            output: storage::join(output, &out_rel),
            rel,
        });
    }
    if out.is_empty() {
        anyhow::bail!(
            "{}: no logs under it that this command reads (.mcap and .bag files, ROS 2 bag \
             folders)",
            input.display()
        );
    }
    Ok(out)
}

/// How one file of a batch went.
#[derive(Debug, Clone, serde::Serialize)]
pub struct FileResult {
    pub input: PathBuf,
    pub output: PathBuf,
    /// `done`, `lost_data` (done, with frames skipped or damage gone past), `up_to_date`
    /// (`--skip-existing` left it) or `failed`.
    pub status: String,
    pub seconds: f64,
    pub error: Option<String>,
    /// The command's own summary of the file (its `--json` output for one file).
    pub summary: Option<serde_json::Value>,
}

/// What a batch did (the `--json` output).
#[derive(Debug, Clone, serde::Serialize)]
pub struct BatchSummary {
    pub command: String,
    /// `I/N` with `--shard`; `files` counts this shard's inputs, `files_in_all_shards` all.
    pub shard: Option<String>,
    pub files_in_all_shards: usize,
    pub input: PathBuf,
    pub output: PathBuf,
    pub files: usize,
    pub done: usize,
    pub lost_data: usize,
    pub up_to_date: usize,
    pub failed: usize,
    pub seconds: f64,
    pub results: Vec<FileResult>,
}

/// The `dce.batch` record an output made now would carry.
fn record(command: &str, job: &Job, sha: &str, options: &str) -> BTreeMap<String, String> {
    BTreeMap::from([
        ("command".to_string(), command.to_string()),
        (
            "input".to_string(),
            job.rel.to_string_lossy().replace('\\', "/"),
        ),
        ("input_sha256".to_string(), sha.to_string()),
        ("options".to_string(), options.to_string()),
        ("dce_version".to_string(), crate::VERSION.to_string()),
    ])
}

/// Whether the output exists and its `dce.batch` record says it was made from this input
/// with these options.
fn up_to_date(output: &Path, want: &BTreeMap<String, String>) -> bool {
    if !storage::exists(output) {
        return false;
    }
    let Ok(meta) = crate::dataset::read_metadata(output) else {
        return false;
    };
    let Some(have) = meta.get(META_BATCH) else {
        return false;
    };
    ["command", "input_sha256", "options"]
        .iter()
        .all(|k| have.get(*k) == want.get(*k))
}

/// What a command asks of [`run`].
pub struct Plan<'a> {
    /// The command's name, recorded in each output's `dce.batch` record.
    pub command: &'a str,
    pub input: &'a Path,
    pub output: &'a Path,
    /// Leave an output whose `dce.batch` record matches this run's.
    pub skip_existing: bool,
    /// Only this part of the inputs.
    pub shard: Option<ShardSpec>,
    /// The options that make an output what it is, as text (compared by `skip_existing`).
    pub options: String,
    /// Which inputs (by relative name) the command reads.
    pub keep: &'a dyn Fn(&Path) -> bool,
}

/// What a command does with one file of a batch: `(job, dce.batch record)` -> whether data was
/// lost, and its summary.
pub type OneFile<'a> =
    dyn Fn(&Job, BTreeMap<String, String>) -> anyhow::Result<(bool, serde_json::Value)> + 'a;

/// Runs `one` over every job of `b`, saying on `progress` what it leaves and what fails:
/// `one(job, record)` writes `job.output` with `record` as its `dce.batch` metadata record and
/// gives whether data was lost and its summary. A file that fails is counted, not returned;
/// an interrupt is.
pub fn run(
    b: &Plan<'_>,
    progress: &dyn Progress,
    one: &OneFile<'_>,
) -> anyhow::Result<BatchSummary> {
    let started = Instant::now();
    if !storage::is_remote(b.output) {
        // A local output folder is made if missing; its parent must exist (a typo should not
        // make a tree of folders).
        let out = storage::localize(b.output);
        if out.exists() && !out.is_dir() {
            anyhow::bail!(
                "{}: with a folder of logs as input the output is a folder, and this is a file",
                b.output.display()
            );
        }
        if !out.exists() {
            std::fs::create_dir(&out).map_err(|e| crate::Error::io(&out, e))?;
        }
    }
    let shard = b.shard.map(|s| s.resolve()).transpose()?;
    let all = jobs(b.input, b.output, b.keep)?;
    let files_in_all = all.len();
    // The same relative names `dataset build --shard` hashes, so the two agree on a folder.
    let jobs: Vec<Job> = all
        .into_iter()
        .filter(|j| {
            shard.is_none_or(|s| s.contains(&crate::shard::relative_name(&j.input, Some(b.input))))
        })
        .collect();
    let mut results = Vec::new();
    for job in &jobs {
        if crate::log::interrupt::requested() {
            return Err(crate::Error::Interrupted.into());
        }
        let t0 = Instant::now();
        let result = (|| -> anyhow::Result<(String, Option<serde_json::Value>)> {
            let sha = content_id_hex(&content_id(&job.input)?);
            let rec = record(b.command, job, &sha, &b.options);
            if b.skip_existing && up_to_date(&job.output, &rec) {
                progress.say(&format!(
                    "{} -> {}: up to date (same input SHA-256 and options), left as it is",
                    job.input.display(),
                    job.output.display()
                ));
                return Ok(("up_to_date".to_string(), None));
            }
            if !storage::is_remote(&job.output) {
                if let Some(parent) = storage::localize(&job.output).parent() {
                    std::fs::create_dir_all(parent).map_err(|e| crate::Error::io(parent, e))?;
                }
            }
            let (lost, summary) = one(job, rec)?;
            let status = if lost { "lost_data" } else { "done" };
            Ok((status.to_string(), Some(summary)))
        })();
        let seconds = t0.elapsed().as_secs_f64();
        let r = match result {
            Ok((status, summary)) => FileResult {
                input: job.input.clone(),
                output: job.output.clone(),
                status,
                seconds,
                error: None,
                summary,
            },
            Err(e) => {
                if crate::log::interrupt::requested()
                    || matches!(
                        e.downcast_ref::<crate::Error>(),
                        Some(crate::Error::Interrupted)
                    )
                {
                    return Err(e);
                }
                progress.say(&format!("{}: failed: {e:#}", job.input.display()));
                FileResult {
                    input: job.input.clone(),
                    output: job.output.clone(),
                    status: "failed".to_string(),
                    seconds,
                    error: Some(format!("{e:#}")),
                    summary: None,
                }
            }
        };
        results.push(r);
    }
    let count = |s: &str| results.iter().filter(|r| r.status == s).count();
    Ok(BatchSummary {
        command: b.command.to_string(),
        shard: shard.map(|s| s.to_string()),
        files_in_all_shards: files_in_all,
        input: b.input.to_path_buf(),
        output: b.output.to_path_buf(),
        files: results.len(),
        done: count("done"),
        lost_data: count("lost_data"),
        up_to_date: count("up_to_date"),
        failed: count("failed"),
        seconds: started.elapsed().as_secs_f64(),
        results,
    })
}
