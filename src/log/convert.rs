//! Converting a bag to MCAP (the library behind `dce convert`): every connection / topic
//! becomes a channel with the bag's schema, every message keeps its bytes and its times, and a
//! `dce.convert` metadata record says where it came from. The output is written to a temporary
//! file beside it and renamed into place when complete ([`LogWriter`]), so an error or Ctrl-C
//! leaves nothing.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::writer::LogWriter;
use super::MessageSource;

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
        writer.write_metadata(super::META_BATCH, record)?;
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
