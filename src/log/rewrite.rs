//! The one rewrite path every command that adds channels uses (collide, encode, convert).
//!
//! Every record of the input's data section is copied: the header's profile and library,
//! schemas and channels (same ids, channel metadata), messages (bytes, log time, publish time,
//! sequence), attachments, metadata records and application records. Index and summary records
//! are written afresh. New channels `<depth topic>/<suffix>` are added in the depth stream's
//! family (an image channel reuses the input's image schema), each message with the header of
//! its frame and the log and publish time of its source message, written right after it.
//!
//! Frames are decoded and transformed in parallel (rayon) in batches of [`BATCH_FRAMES`],
//! written in input order; reading, transforming and writing run at the same time, on three
//! batches, and memory is bounded by those three. The output is written to a temporary
//! file in its folder and renamed at the end: an error or an interrupt leaves no file, and the
//! input is never overwritten.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::Path;
use std::sync::Arc;

use rayon::prelude::*;

use super::discovery::{self, StreamPlan};
use super::frames::{decode, strictly, PendingFrame};
use super::writer::{mcap_err, OutputFile};
use super::{DepthFrame, Derived, FrameItem, Log, ReadOptions, RewriteSummary};
use crate::msg::{self, RawImage, SchemaKind};
use crate::source::records::Rec;
use crate::storage::Location;
use crate::{Error, Result};

/// Frames decoded and transformed together.
pub const BATCH_FRAMES: usize = 16;

/// Bytes of input held at most before a batch is handed on, whatever its frame count (three
/// batches and what they derive are in memory at most).
const BATCH_BYTES: usize = 32 << 20;

/// The transform a command applies to each depth frame.
pub type Transform<'a> = &'a (dyn Fn(&DepthFrame) -> Result<Vec<Derived>> + Sync);

/// Rewrites `input` to `output` with the channels `transform` derives from each depth frame
/// that `opts` selects, plus the `metadata` records given. See the module docs.
///
/// Takes paths, for callers that have not resolved them (tests, fuzzing, `dce collide`); a
/// command that has opened its input passes the [`Log`] to [`rewrite_in_batches`].
pub fn rewrite(
    input: &Path,
    output: &Path,
    opts: &ReadOptions,
    metadata: &[(String, BTreeMap<String, String>)],
    transform: Transform<'_>,
    progress: &indicatif::ProgressBar,
) -> Result<RewriteSummary> {
    let (log, output) = open(input, output)?;
    run(
        &log,
        &output,
        opts,
        metadata,
        Some((
            transform,
            Batches {
                frames: BATCH_FRAMES,
                after: &|| {},
            },
        )),
        progress,
    )
}

/// How a rewrite hands frames to its transform: in batches of at most `frames` frames (at
/// least 1), calling `after` once the frames of each batch are transformed and before the next
/// batch's are. A transform whose state follows the log (an online margin) reads it per batch
/// and updates it in `after`, in log order, so the output does not depend on which worker
/// finished first; batches of one frame make that state follow every frame, as a robot's would.
#[derive(Clone, Copy)]
pub struct Batches<'a> {
    pub frames: usize,
    pub after: &'a (dyn Fn() + Sync),
}

/// [`rewrite`] of a log opened already to an output checked against it, in `batches`.
pub fn rewrite_in_batches(
    log: &Log,
    output: &Output,
    opts: &ReadOptions,
    metadata: &[(String, BTreeMap<String, String>)],
    transform: Transform<'_>,
    batches: Batches<'_>,
    progress: &indicatif::ProgressBar,
) -> Result<RewriteSummary> {
    run(
        log,
        output,
        opts,
        metadata,
        Some((transform, batches)),
        progress,
    )
}

/// Copies `input` (an MCAP or a bag) to the MCAP `output` record for record, adding only the
/// `metadata` records given: what `dce convert` does.
pub fn copy(
    input: &Path,
    output: &Path,
    opts: &ReadOptions,
    metadata: &[(String, BTreeMap<String, String>)],
    progress: &indicatif::ProgressBar,
) -> Result<RewriteSummary> {
    let (log, output) = open(input, output)?;
    run(&log, &output, opts, metadata, None, progress)
}

/// The path entry points' input and output: the output checked first, as it always was.
fn open(input: &Path, output: &Path) -> Result<(Log, Output)> {
    let output = Output::new(&Location::of(input), output)?;
    Ok((Log::open(input)?, output))
}

/// An output path checked once against the input it is made from ([`Output::new`]), with where
/// it lives (local file or object) decided: what the rewrite writes to.
#[derive(Debug, Clone)]
pub struct Output {
    at: Location,
}

impl Output {
    /// `output` as the output of a command reading `input`; refused when it is the input or
    /// inside it (see [`check_not_input`]).
    pub fn new(input: &Location, output: &Path) -> Result<Output> {
        let output = Location::of(output);
        check_locations(input, &output)?;
        Ok(Output { at: output })
    }

    /// The path or URL as given.
    pub fn path(&self) -> &Path {
        self.at.given()
    }

    pub fn location(&self) -> &Location {
        &self.at
    }
}

/// Refuses to write over the input.
pub fn check_not_input(input: &Path, output: &Path) -> Result<()> {
    check_locations(&Location::of(input), &Location::of(output))
}

fn check_locations(input: &Location, output: &Location) -> Result<()> {
    let (Some(input), Some(output)) = (input.local(), output.local()) else {
        // Object names have no aliases to resolve: the same URL is the same object.
        let (i, o) = (
            input.given().to_string_lossy(),
            output.given().to_string_lossy(),
        );
        if i == o || (i.ends_with('/') && o.starts_with(i.as_ref())) {
            return Err(Error::usage(format!(
                "{}: the output is the input (or inside it); dce never overwrites its input, choose another output path",
                output.given().display()
            )));
        }
        return Ok(());
    };
    let canon_in = std::fs::canonicalize(input).map_err(|e| Error::io(input, e))?;
    let canon_out = match std::fs::canonicalize(output) {
        Ok(p) => Some(p),
        Err(_) => {
            let parent = match output.parent() {
                Some(p) if !p.as_os_str().is_empty() => p,
                _ => Path::new("."),
            };
            match (std::fs::canonicalize(parent), output.file_name()) {
                (Ok(p), Some(name)) => Some(p.join(name)),
                _ => None,
            }
        }
    };
    if let Some(out) = canon_out {
        if out == canon_in || out.starts_with(&canon_in) && canon_in.is_dir() {
            return Err(Error::usage(format!(
                "{}: the output is the input (or inside it); dce never overwrites its input, choose another output path",
                output.display()
            )));
        }
    }
    Ok(())
}

/// A record waiting in the batch.
enum Item {
    Copy(Rec),
    Frame {
        plan: Arc<StreamPlan>,
        index: u64,
        rec: Rec,
    },
}

/// What became of a frame: messages to add after it, or a skip.
enum Outcome {
    Added(Vec<(String, SchemaKind, Vec<u8>)>),
    Skipped {
        topic: String,
        log_time_ns: u64,
        reason: String,
    },
}

struct State<'a> {
    input: &'a Path,
    output: &'a Path,
    opts: &'a ReadOptions,
    w: mcap::Writer<super::writer::Sink>,
    existing_topics: HashSet<String>,
    source_schema: HashMap<u16, u16>,
    channels_written: HashSet<u16>,
    derived: HashMap<String, u16>,
    dce_schemas: HashMap<(&'static str, &'static str), u16>,
    next_channel_id: u32,
    next_schema_id: u32,
    summary: RewriteSummary,
    progress: &'a indicatif::ProgressBar,
    /// Copying only: progress counts messages (otherwise frames).
    progress_messages: bool,
}

/// The rewrite of `log` to `output`, both resolved by the caller: nothing here asks again
/// what the input is or where the output goes.
fn run(
    log: &Log,
    out_at: &Output,
    opts: &ReadOptions,
    metadata: &[(String, BTreeMap<String, String>)],
    transform: Option<(Transform<'_>, Batches<'_>)>,
    progress: &indicatif::ProgressBar,
) -> Result<RewriteSummary> {
    let (transform, max_frames, after_batch) = match transform {
        Some((t, b)) => (Some(t), b.frames.max(1), Some(b.after)),
        None => (None, BATCH_FRAMES, None),
    };
    let (input, output) = (log.path(), out_at.path());
    let scan = log.scan(opts.recover)?;
    let plans = match transform {
        Some(_) => discovery::depth_plans(input, &scan, opts)?,
        None => Vec::new(),
    };
    for p in &plans {
        p.require_intrinsics(input)?;
    }
    let mut by_channel: HashMap<u16, Arc<StreamPlan>> = HashMap::new();
    for p in plans {
        let p = Arc::new(p);
        for id in &p.channel_ids {
            by_channel.insert(*id, p.clone());
        }
    }
    let total: u64 = match transform {
        Some(_) => {
            let mut seen = HashSet::new();
            by_channel
                .values()
                .filter(|p| seen.insert(p.topic.clone()))
                .map(|p| p.frames)
                .sum()
        }
        None => scan.stats.values().map(|s| s.messages).sum(),
    };
    progress.set_length(total);

    let (out, file) = OutputFile::create(out_at.location())?;
    let w = out
        .write_options(&scan.profile, &scan.library)
        .create(file)
        .map_err(|e| mcap_err(output, e))?;
    let mut st = State {
        input,
        output,
        opts,
        w,
        existing_topics: scan.channels.values().map(|c| c.topic.clone()).collect(),
        source_schema: scan
            .channels
            .values()
            .map(|c| (c.id, c.schema_id))
            .collect(),
        channels_written: HashSet::new(),
        derived: HashMap::new(),
        dce_schemas: HashMap::new(),
        next_channel_id: scan.max_channel_id as u32 + 1,
        next_schema_id: scan.max_schema_id as u32 + 1,
        summary: RewriteSummary::default(),
        progress,
        progress_messages: transform.is_none(),
    };

    let mut stream = log.stream(opts.recover, true)?;
    // Three stages on their own threads, each batch handed on when the next stage takes it: this
    // thread reads and decompresses, a compute thread decodes and transforms the frames of the
    // batch before (on rayon's threads), a writer thread compresses and writes the one before
    // that. Reading, computing and writing overlap; at most three batches are in memory (one
    // per stage), whatever the log's length.
    let (written, read_result) = std::thread::scope(|scope| {
        let (tx, rx) = std::sync::mpsc::sync_channel::<Vec<Item>>(0);
        let (tx_out, rx_out) = std::sync::mpsc::sync_channel::<Batch>(0);
        let writer = scope.spawn(move || -> Result<State> {
            for (items, outcomes) in rx_out {
                st.write_batch(items, outcomes)?;
            }
            Ok(st)
        });
        scope.spawn(move || {
            for batch in rx {
                let outcomes = compute(&batch, transform, opts, input);
                if let Some(after) = after_batch {
                    after();
                }
                // A closed queue means the writer stopped on an error: it reports it.
                if tx_out.send((batch, outcomes)).is_err() {
                    return;
                }
            }
        });
        let read_result = (|| -> Result<()> {
            let mut counters: HashMap<String, u64> = HashMap::new();
            let mut batch: Vec<Item> = Vec::new();
            let (mut batch_frames, mut batch_bytes) = (0usize, 0usize);
            let send = |batch: Vec<Item>| -> Result<bool> {
                if super::interrupt::requested() {
                    return Err(Error::Interrupted);
                }
                // A closed queue means a later stage stopped (the writer on an error: it
                // reports it).
                Ok(tx.send(batch).is_ok())
            };
            while let Some(group) = stream.next_group() {
                let group = group?;
                for rec in group.records {
                    batch_bytes += rec_bytes(&rec);
                    match (&rec, transform) {
                        (Rec::Message { channel_id, .. }, Some(_))
                            if by_channel.contains_key(channel_id) =>
                        {
                            let plan = by_channel[channel_id].clone();
                            let c = counters.entry(plan.topic.clone()).or_insert(0);
                            let index = *c;
                            *c += 1;
                            batch.push(Item::Frame { plan, index, rec });
                            batch_frames += 1;
                        }
                        _ => batch.push(Item::Copy(rec)),
                    }
                    if batch_frames >= max_frames || batch_bytes >= BATCH_BYTES {
                        if !send(std::mem::take(&mut batch))? {
                            return Ok(());
                        }
                        batch_frames = 0;
                        batch_bytes = 0;
                    }
                }
            }
            send(batch)?;
            Ok(())
        })();
        drop(tx);
        let st = writer
            .join()
            .unwrap_or_else(|_| Err(Error::log(output, "internal: the writer thread panicked")));
        (st, read_result)
    });
    // The writer's error is the cause when both failed (reading stops when the writer does).
    let mut st = written?;
    read_result?;
    for (name, map) in metadata {
        let m = mcap::records::Metadata {
            name: name.clone(),
            metadata: map.clone(),
        };
        st.w.write_metadata(&m).map_err(|e| mcap_err(output, e))?;
    }
    let mut lost = scan.lost.clone();
    for l in stream.take_lost() {
        if !lost.contains(&l) {
            lost.push(l);
        }
    }
    st.summary.lost = lost;
    st.w.finish().map_err(|e| mcap_err(output, e))?;
    let State { w, summary, .. } = st;
    out.persist(w.into_inner())?;
    Ok(summary)
}

fn rec_bytes(rec: &Rec) -> usize {
    match rec {
        Rec::Message { data, .. }
        | Rec::Attachment { data, .. }
        | Rec::Schema { data, .. }
        | Rec::Private { data, .. } => data.len() + 64,
        _ => 256,
    }
}

/// A batch of records with what became of its frames.
type Batch = (Vec<Item>, Vec<Option<Result<Outcome>>>);

/// Decodes and transforms the frames of a batch in parallel.
fn compute(
    batch: &[Item],
    transform: Option<Transform<'_>>,
    opts: &ReadOptions,
    input: &Path,
) -> Vec<Option<Result<Outcome>>> {
    match transform {
        Some(t) => batch
            .par_iter()
            .map(|item| match item {
                Item::Frame { plan, index, rec } => {
                    Some(process(plan, *index, rec, opts, input, t))
                }
                Item::Copy(_) => None,
            })
            .collect(),
        None => batch.iter().map(|_| None).collect(),
    }
}

/// Decodes and transforms one frame (runs on rayon's threads).
fn process(
    plan: &StreamPlan,
    index: u64,
    rec: &Rec,
    opts: &ReadOptions,
    input: &Path,
    transform: Transform<'_>,
) -> Result<Outcome> {
    let Rec::Message {
        sequence,
        log_time,
        publish_time,
        data,
        ..
    } = rec
    else {
        return Err(Error::log(
            input,
            "internal: a frame item that is not a message",
        ));
    };
    let pending = PendingFrame {
        plan,
        index,
        log_time_ns: *log_time,
        publish_time_ns: *publish_time,
        sequence: *sequence,
        data,
    };
    let frame = match decode(&pending, opts.limits) {
        FrameItem::Frame(f) => f,
        FrameItem::Skipped {
            topic,
            log_time_ns,
            reason,
        } => {
            return Ok(Outcome::Skipped {
                topic,
                log_time_ns,
                reason,
            })
        }
    };
    let at = |reason: String| Error::Message {
        path: input.to_path_buf(),
        topic: plan.topic.clone(),
        log_time_ns: *log_time,
        reason,
    };
    let derived = transform(&frame).map_err(|e| match e {
        Error::Interrupted => Error::Interrupted,
        Error::Message { .. } => e,
        other => at(other.to_string()),
    })?;
    let mut out = Vec::with_capacity(derived.len());
    for d in derived {
        match d {
            Derived::Image { suffix, metres } => {
                let (w, h) = (frame.image.width, frame.image.height);
                if metres.len() != w as usize * h as usize {
                    return Err(at(format!(
                        "derived image {suffix} has {} values, the frame has {w}x{h} pixels",
                        metres.len()
                    )));
                }
                let raw = RawImage {
                    header: frame.header.clone(),
                    height: h,
                    width: w,
                    encoding: "32FC1".to_string(),
                    is_bigendian: false,
                    step: w * 4,
                    data: msg::encode_32fc1_le(&metres),
                };
                out.push((
                    suffix,
                    SchemaKind::Image,
                    msg::encode_image(plan.family, &raw),
                ));
            }
            Derived::Latent {
                suffix,
                model_id,
                mean,
                log_variance,
            } => {
                let latent = msg::Latent {
                    header: frame.header.clone(),
                    model_id,
                    mean,
                    log_variance,
                };
                out.push((
                    suffix,
                    SchemaKind::Latent,
                    msg::encode_latent(plan.family, &latent),
                ));
            }
            Derived::Record {
                suffix,
                kind,
                mut fields,
            } => {
                let h = &frame.header;
                fields.insert(
                    "timestamp".into(),
                    serde_json::json!({ "sec": h.stamp_sec, "nsec": h.stamp_nsec }),
                );
                fields.insert("frame_id".into(), h.frame_id.clone().into());
                let bytes = serde_json::to_vec(&fields)
                    .map_err(|e| at(format!("derived record {suffix}: {e}")))?;
                out.push((suffix, kind, bytes));
            }
        }
    }
    Ok(Outcome::Added(out))
}

impl State<'_> {
    fn write_batch(
        &mut self,
        batch: Vec<Item>,
        outcomes: Vec<Option<Result<Outcome>>>,
    ) -> Result<()> {
        let (opts, input) = (self.opts, self.input);
        for (item, outcome) in batch.into_iter().zip(outcomes) {
            match item {
                Item::Copy(rec) => self.copy(rec)?,
                Item::Frame { plan, rec, .. } => {
                    let Rec::Message {
                        sequence,
                        log_time,
                        publish_time,
                        ..
                    } = rec
                    else {
                        continue;
                    };
                    self.copy(rec)?;
                    match outcome {
                        Some(Ok(Outcome::Added(msgs))) => {
                            self.summary.frames += 1;
                            for (suffix, kind, bytes) in msgs {
                                let channel_id = self.derived_channel(&plan, &suffix, kind)?;
                                let header = mcap::records::MessageHeader {
                                    channel_id,
                                    sequence,
                                    log_time,
                                    publish_time,
                                };
                                self.w
                                    .write_to_known_channel(&header, &bytes)
                                    .map_err(|e| mcap_err(self.output, e))?;
                                self.summary.messages_added += 1;
                            }
                        }
                        Some(Ok(Outcome::Skipped {
                            topic,
                            log_time_ns,
                            reason,
                        })) => {
                            strictly(
                                FrameItem::Skipped {
                                    topic: topic.clone(),
                                    log_time_ns,
                                    reason: reason.clone(),
                                },
                                opts.strict,
                                input,
                            )?;
                            self.summary.skipped.push((topic, log_time_ns, reason));
                        }
                        Some(Err(e)) => return Err(e),
                        None => {}
                    }
                    self.progress.inc(1);
                }
            }
        }
        Ok(())
    }

    fn copy(&mut self, rec: Rec) -> Result<()> {
        let path = self.output;
        let recover = self.opts.recover;
        match rec {
            Rec::Header { .. } => return Ok(()),
            Rec::Schema {
                id,
                name,
                encoding,
                data,
            } => {
                if id == 0 {
                    return Ok(());
                }
                match self.w.add_schema_with_id(id, &name, &encoding, &data) {
                    Ok(_) => {}
                    Err(mcap::McapError::ConflictingSchemas(_)) if recover => return Ok(()),
                    Err(e) => return Err(mcap_err(path, e)),
                }
            }
            Rec::Channel {
                id,
                schema_id,
                topic,
                message_encoding,
                metadata,
            } => {
                match self.w.add_channel_with_id(
                    id,
                    schema_id,
                    &topic,
                    &message_encoding,
                    &metadata,
                ) {
                    Ok(_) => {
                        self.channels_written.insert(id);
                    }
                    Err(
                        mcap::McapError::ConflictingChannels(_)
                        | mcap::McapError::UnknownSchema(..),
                    ) if recover => return Ok(()),
                    Err(e) => return Err(mcap_err(path, e)),
                }
            }
            Rec::Message {
                channel_id,
                sequence,
                log_time,
                publish_time,
                data,
            } => {
                if !self.channels_written.contains(&channel_id) {
                    if recover {
                        return Ok(());
                    }
                    return Err(Error::log(
                        self.input,
                        format!("a message at log time {log_time} ns is on channel id {channel_id}, which no channel record before it defines"),
                    ));
                }
                let header = mcap::records::MessageHeader {
                    channel_id,
                    sequence,
                    log_time,
                    publish_time,
                };
                self.w
                    .write_to_known_channel(&header, &data)
                    .map_err(|e| mcap_err(path, e))?;
                if self.progress_messages {
                    self.progress.inc(1);
                }
            }
            Rec::Attachment {
                log_time,
                create_time,
                name,
                media_type,
                data,
            } => {
                let a = mcap::Attachment {
                    log_time,
                    create_time,
                    name,
                    media_type,
                    data: std::borrow::Cow::Owned(data),
                };
                self.w.attach(&a).map_err(|e| mcap_err(path, e))?;
            }
            Rec::Metadata { name, metadata } => {
                self.w
                    .write_metadata(&mcap::records::Metadata { name, metadata })
                    .map_err(|e| mcap_err(path, e))?;
            }
            Rec::Private {
                opcode,
                data,
                in_chunk,
            } => {
                let options = if in_chunk {
                    mcap::write::PrivateRecordOptions::IncludeInChunks.into()
                } else {
                    Default::default()
                };
                self.w
                    .write_private_record(opcode, &data, options)
                    .map_err(|e| mcap_err(path, e))?;
            }
        }
        self.summary.records_copied += 1;
        Ok(())
    }

    /// The channel for `<topic>/<suffix>`, made on first use.
    fn derived_channel(
        &mut self,
        plan: &StreamPlan,
        suffix: &str,
        kind: SchemaKind,
    ) -> Result<u16> {
        let topic = format!("{}/{}", plan.topic, suffix);
        if let Some(id) = self.derived.get(&topic) {
            return Ok(*id);
        }
        if self.existing_topics.contains(&topic) {
            return Err(Error::usage(format!(
                "{}: already has a channel {topic}; dce will not add a second one (run it on the original log)",
                self.input.display()
            )));
        }
        let path = self.output;
        let source_schema = plan
            .channel_ids
            .first()
            .and_then(|c| self.source_schema.get(c))
            .copied()
            .unwrap_or(0);
        // A raw stream's derived images reuse its image schema; a compressed stream's are raw
        // images of its family, with dce's schema for them.
        let reuse = kind == SchemaKind::Image && source_schema != 0 && !plan.compressed;
        let (schema_id, message_encoding) = if reuse {
            (source_schema, plan.message_encoding.clone())
        } else {
            let (name, encoding, data) = msg::schema_for(plan.family, kind);
            let id = match self.dce_schemas.get(&(name, encoding)) {
                Some(id) => *id,
                None => {
                    let id = u16::try_from(self.next_schema_id).map_err(|_| {
                        Error::log(path, "no schema id left for a new channel (65535 in use)")
                    })?;
                    self.next_schema_id += 1;
                    self.w
                        .add_schema_with_id(id, name, encoding, data)
                        .map_err(|e| mcap_err(path, e))?;
                    self.dce_schemas.insert((name, encoding), id);
                    id
                }
            };
            (id, msg::message_encoding(plan.family, kind).to_string())
        };
        let id = u16::try_from(self.next_channel_id)
            .map_err(|_| Error::log(path, "no channel id left for a new channel (65536 in use)"))?;
        self.next_channel_id += 1;
        let metadata = BTreeMap::from([("dce.source_topic".to_string(), plan.topic.clone())]);
        self.w
            .add_channel_with_id(id, schema_id, &topic, &message_encoding, &metadata)
            .map_err(|e| mcap_err(path, e))?;
        self.derived.insert(topic, id);
        Ok(id)
    }
}
