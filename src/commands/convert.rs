//! `dce convert IN OUT.mcap`: a ROS 1 `.bag`, a ROS 2 bag folder or a `.db3` file to MCAP.
//!
//! Every connection / topic becomes a channel with the bag's schema, every message keeps its
//! bytes and its times. The output is written to a temporary file beside `OUT` and renamed into
//! place when complete ([`crate::log::writer::LogWriter`]), so an error or Ctrl-C leaves nothing.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;

use super::{Context, Outcome};
use crate::log::writer::LogWriter;
use crate::log::MessageSource;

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

/// What a conversion wrote.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ConvertSummary {
    pub input: PathBuf,
    pub output: PathBuf,
    pub profile: String,
    pub messages: u64,
    pub first_log_time_ns: Option<u64>,
    pub last_log_time_ns: Option<u64>,
    pub channels: Vec<ConvertedChannel>,
    /// What the reader warned about (no index, schemaless channels, ...).
    pub warnings: Vec<String>,
    /// With `--recover`: what reading went past (damaged chunks or rows, a truncated tail), in
    /// words.
    pub lost: Vec<String>,
    pub output_bytes: u64,
}

/// One channel of the output.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ConvertedChannel {
    pub topic: String,
    pub schema: String,
    pub schema_encoding: String,
    pub message_encoding: String,
    pub messages: u64,
}

/// Copies every channel and message of `source` into a new MCAP at `output`. `recover`: go
/// past damage (the source skips what it cannot read: see [`MessageSource::set_recover`]), keep
/// every message that reads and say what was lost instead of failing.
/// `on_message` is called with the running message count (for a progress bar).
pub fn convert_source(
    source: &mut dyn MessageSource,
    input: &Path,
    output: &Path,
    recover: bool,
    batch_record: Option<&BTreeMap<String, String>>,
    on_message: &dyn Fn(u64),
) -> crate::Result<ConvertSummary> {
    let mut writer = LogWriter::create(output, source.profile())?;
    if let Some(record) = batch_record {
        writer.write_metadata(super::batch::META_BATCH, record)?;
    }
    let mut summary = ConvertSummary {
        input: input.to_path_buf(),
        output: output.to_path_buf(),
        profile: source.profile().to_string(),
        warnings: source.warnings(),
        ..Default::default()
    };
    // Source channel id -> (output channel id, index into summary.channels).
    let mut channel_map: BTreeMap<u16, (u16, usize)> = BTreeMap::new();
    for channel in source.channels() {
        let (name, encoding, data) = match &channel.schema {
            Some(s) => (s.name.as_str(), s.encoding.as_str(), s.data.as_slice()),
            None => ("", "", &[][..]),
        };
        let id = writer.add_channel_with_schema(
            &channel.topic,
            name,
            encoding,
            data,
            &channel.message_encoding,
            &channel.metadata,
        )?;
        channel_map.insert(channel.id, (id, summary.channels.len()));
        summary.channels.push(ConvertedChannel {
            topic: channel.topic.clone(),
            schema: name.to_string(),
            schema_encoding: encoding.to_string(),
            message_encoding: channel.message_encoding.clone(),
            messages: 0,
        });
    }
    let mut meta = BTreeMap::new();
    meta.insert("converted_from".to_string(), input.display().to_string());
    meta.insert("source_profile".to_string(), source.profile().to_string());
    meta.insert("dce_version".to_string(), crate::VERSION.to_string());
    writer.write_metadata("dce.convert", &meta)?;

    source.set_recover(recover);
    for item in source.messages() {
        let message = match item {
            Ok(m) => m,
            Err(e) if recover && !matches!(e, crate::Error::Interrupted) => {
                // The source went past it, and goes on where it can.
                summary.lost.push(e.to_string());
                continue;
            }
            Err(e) => return Err(e),
        };
        let &(out_id, index) = channel_map.get(&message.channel_id).ok_or_else(|| {
            crate::Error::log(
                input,
                format!(
                    "a message on channel {}, which the bag does not declare",
                    message.channel_id
                ),
            )
        })?;
        writer.write(
            out_id,
            message.log_time_ns,
            message.publish_time_ns,
            &message.data,
        )?;
        summary.channels[index].messages += 1;
        summary.messages += 1;
        summary.first_log_time_ns = Some(
            summary
                .first_log_time_ns
                .map_or(message.log_time_ns, |t| t.min(message.log_time_ns)),
        );
        summary.last_log_time_ns = Some(
            summary
                .last_log_time_ns
                .map_or(message.log_time_ns, |t| t.max(message.log_time_ns)),
        );
        on_message(summary.messages);
    }
    writer.finish()?;
    summary.output_bytes = crate::storage::size(output).unwrap_or(0);
    Ok(summary)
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
    Ok((
        if summary.lost.is_empty() {
            Outcome::Success
        } else {
            Outcome::LostData
        },
        value,
    ))
}
