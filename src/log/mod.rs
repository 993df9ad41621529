//! Logs in and out: depth frames streamed out of MCAP logs (and bags), and the one rewrite
//! path that copies a log record for record while adding channels.
//!
//! CONTRACT (helpers build against these types; the log helper implements the functions):
//! - `Log::open(path: &Path) -> Result<Log>`: an MCAP file, a ROS 1 `.bag`, or a ROS 2 bag folder
//!   (bags through `crate::bag`, which implements [`MessageSource`]).
//! - `Log::path(&self) -> &Path`
//! - `Log::depth_streams(&self, opts: &ReadOptions) -> Result<Vec<DepthStream>>`
//! - `Log::channels(&self) -> Result<Vec<ChannelSummary>>` (topic, schema, encoding, message count)
//! - `Log::frames(&self, opts: &ReadOptions) -> Result<impl Iterator<Item = Result<FrameItem>>>`:
//!   streams every depth frame of the selected streams in log-time order, memory bounded by a chunk.
//! - `Log::image_frames(&self, topics: &[String], opts) -> ...`: the same for any 32FC1/16UC1 image
//!   topics, e.g. `<T>/collision` (which discovery does not report as depth streams).
//! - `rewrite::rewrite(input, output, opts, metadata, transform, progress) -> Result<RewriteSummary>`
//!   where `transform: &(dyn Fn(&DepthFrame) -> Result<Vec<Derived>> + Sync)` is called in parallel
//!   over batches of frames, outputs written in order, every input record copied byte for byte.
//! - `writer::LogWriter`: a new MCAP (zstd chunks, profile ros2 by default) written to a temporary
//!   file in the output's folder and renamed into place by `finish()`; `create(path, profile)`,
//!   `add_channel(topic, family, SchemaKind, metadata) -> u16`, `write(channel, log_time, publish_time,
//!   bytes)`, `write_metadata(name, map)`, `finish()`. Dropping it unfinished removes the temporary file.
//!
//! Added for chunk-level (shuffled) reading, e.g. by the trainer:
//! - `Log::chunk_count(&self) -> Result<usize>`: the log's chunks; where a log has no chunks
//!   (bags, unchunked MCAP) each run of 64 messages outside chunks counts as one pseudo-chunk.
//! - `Log::frames_in_chunk(&self, chunk, topics: &[String], opts) -> Result<Vec<FrameItem>>`: the
//!   frames of one chunk on `topics` (empty: the depth streams `opts` selects), in log-time order,
//!   each `DepthFrame::index` the same as `frames()` gives it. MCAP chunks are read by seeking;
//!   a bag's pseudo-chunk is read by skipping the messages before it (convert bags to MCAP first
//!   for fast shuffled reading).
//!
//! Also here: `Log::lost()` (what `--recover` went past), [`ReadArgs`] (the reading options every
//! command flattens), `rewrite::copy` (record-for-record copy, for `dce convert`), and
//! [`interrupt`] (Ctrl-C while writing leaves no partial file).
//!
//! Reading conventions:
//! - Order: frames of one chunk in log-time order, chunks in file order (log-time order for logs
//!   recorded live). `DepthFrame::index` counts the messages of the topic in file order from 0,
//!   skipped frames included.
//! - Damage (bad magic, truncation, chunk CRC or decompression errors, bad record lengths) is an
//!   `Error::Log` naming the file, the byte offset and the chunk; with `recover` the reader goes
//!   past damaged chunks and records and `Log::lost()` / `RewriteSummary::lost` say what was lost.
//! - Per-frame problems (undecodable message, not a depth encoding, data shorter than
//!   step x height, compressed data that does not decompress) are `FrameItem::Skipped`; with `ReadOptions::strict` they are errors.
//! - Memory: one chunk (decompressed) per reader, and no record or chunk above 1 GiB is read.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

use crate::camera::Intrinsics;
use crate::depth::{DepthImage, RangeLimits};
use crate::msg::{Header, ImageFamily, PixelEncoding};
use crate::{Error, Result};

pub mod args;
pub mod convert;
pub mod describe;
pub mod discovery;
mod frames;
pub mod input;
pub mod interrupt;
pub mod rewrite;
pub(crate) mod scan;
pub mod writer;

pub use args::ReadArgs;
pub use frames::FrameIter;
pub use input::{Input, InputKind};
pub use writer::LogWriter;

/// The metadata record an output of batch mode carries ([`crate::batch`]): which input,
/// shard and job made it. Named here, below batch, because `dce convert` writes it too.
pub const META_BATCH: &str = "dce.batch";

use crate::source::reader::{self, GroupKind, McapReader, RecordStream, SourceReader};
use crate::source::records;
pub use crate::source::{MessageSource, SourceChannel, SourceMessage, SourceSchema};
use scan::{Scan, SegmentLoc};

/// `--intrinsics fx,fy,cx,cy` or `--hfov DEG`, which win over any camera info in the log.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum IntrinsicsOverride {
    #[default]
    FromLog,
    Pinhole {
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
    },
    HfovDeg(f64),
}

/// Options every reading command shares.
#[derive(Debug, Clone, Default)]
pub struct ReadOptions {
    pub limits: RangeLimits,
    /// Depth topics to read; empty means every depth stream found.
    pub depth_topics: Vec<String>,
    pub intrinsics: IntrinsicsOverride,
    /// `--camera-info TOPIC`: the camera info every selected stream takes, instead of pairing
    /// by the rules of [`discovery`].
    pub camera_info: Option<String>,
    /// Go past damaged chunks and records instead of stopping at the first.
    pub recover: bool,
    /// Per-frame problems are errors instead of [`FrameItem::Skipped`] (`--strict`).
    pub strict: bool,
}

/// One decoded depth frame with where it came from.
#[derive(Debug, Clone)]
pub struct DepthFrame {
    pub topic: String,
    /// Index of this frame in its stream, from 0.
    pub index: u64,
    pub log_time_ns: u64,
    pub publish_time_ns: u64,
    pub sequence: u32,
    pub family: ImageFamily,
    pub header: Header,
    pub encoding: PixelEncoding,
    pub image: DepthImage,
    pub intrinsics: Intrinsics,
}

/// A depth stream found in a log.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DepthStream {
    pub topic: String,
    pub schema: String,
    pub message_encoding: String,
    pub family: ImageFamily,
    pub encoding: Option<PixelEncoding>,
    /// The `format` of a compressed stream (e.g. `"16UC1; compressedDepth png"`); `None` for raw
    /// images.
    pub compression: Option<String>,
    pub width: u32,
    pub height: u32,
    pub frames: u64,
    pub first_log_time_ns: Option<u64>,
    pub last_log_time_ns: Option<u64>,
    pub intrinsics: Option<Intrinsics>,
    /// "camera_info", "--intrinsics", "--hfov" or "none".
    pub intrinsics_source: String,
    pub camera_info_topic: Option<String>,
    /// Which rule paired `camera_info_topic` (`"--camera-info"`, `"sibling"`, `"child"`,
    /// `"common_prefix"`, `"frame_id"`, `"only"`; see [`discovery`]).
    pub camera_info_rule: Option<String>,
}

/// A channel of a log with its message count.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ChannelSummary {
    pub topic: String,
    pub schema: String,
    pub message_encoding: String,
    pub messages: u64,
}

/// What the frame stream yields: a frame, or a frame that could not be used and why.
#[derive(Debug, Clone)]
pub enum FrameItem {
    Frame(Box<DepthFrame>),
    Skipped {
        topic: String,
        log_time_ns: u64,
        reason: String,
    },
}

/// A message a command derives from a depth frame, encoded by the rewrite path in the
/// input frame's family on topic `<depth topic>/<suffix>`, with the frame's header and times.
#[derive(Debug, Clone)]
pub enum Derived {
    /// A 32FC1 image in metres, of the frame's width and height.
    Image { suffix: String, metres: Vec<f32> },
    Latent {
        suffix: String,
        model_id: String,
        mean: Vec<f32>,
        log_variance: Vec<f32>,
    },
    /// A JSON record (an object) of `kind`; the frame's `timestamp` and `frame_id` are added.
    Record {
        suffix: String,
        kind: crate::msg::SchemaKind,
        fields: serde_json::Map<String, serde_json::Value>,
    },
}

/// What a rewrite did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RewriteSummary {
    pub frames: u64,
    pub records_copied: u64,
    pub messages_added: u64,
    /// (topic, log time, reason) of each frame that was skipped.
    pub skipped: Vec<(String, u64, String)>,
    /// What `--recover` could not read, in words.
    pub lost: Vec<String>,
}

/// A metadata record (`dce.collision`: how `dce collide` made a log's collision images, ...)
/// of an MCAP input, found through its summary's metadata index without reading the data
/// section. `None` for a bag, and for a log without a summary or without the record: a
/// damaged summary is not this lookup's to report (reading the log names the damage).
pub fn summary_metadata(
    input: &Input,
    name: &str,
) -> Result<Option<std::collections::BTreeMap<String, String>>> {
    if input.kind() != InputKind::Mcap {
        return Ok(None);
    }
    let path = input.path();
    let mut f = crate::storage::open_at(input.location()).map_err(|e| Error::io(path, e))?;
    let len = f.len().map_err(|e| Error::io(path, e))?;
    let Ok(Some(summary)) = read_summary(&mut f, len, path)? else {
        return Ok(None);
    };
    for index in summary.metadata_indexes.iter().filter(|i| i.name == name) {
        if let IndexedMetadata::Record(m) = read_indexed_metadata(&mut f, index, len, path)? {
            return Ok(Some(m.metadata));
        }
    }
    Ok(None)
}

/// The summary section of an MCAP file of `len` bytes, read through `f` with the sans-io
/// reader (it seeks to the summary and reads only that). The outer error is I/O; the inner
/// one a summary that does not parse; `Ok(Ok(None))`: the file has no summary.
pub(crate) fn read_summary<F: std::io::Read + std::io::Seek>(
    f: &mut F,
    len: u64,
    path: &Path,
) -> Result<std::result::Result<Option<mcap::Summary>, mcap::McapError>> {
    use mcap::sans_io::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};
    let mut reader =
        SummaryReader::new_with_options(SummaryReaderOptions::default().with_file_size(len));
    while let Some(event) = reader.next_event() {
        match event {
            Err(e) => return Ok(Err(e)),
            Ok(SummaryReadEvent::ReadRequest(n)) => {
                let read = f.read(reader.insert(n)).map_err(|e| Error::io(path, e))?;
                reader.notify_read(read);
            }
            Ok(SummaryReadEvent::SeekRequest(to)) => {
                let pos = f.seek(to).map_err(|e| Error::io(path, e))?;
                reader.notify_seeked(pos);
            }
        }
    }
    Ok(Ok(reader.finish()))
}

/// What a summary's metadata index entry pointed at.
pub(crate) enum IndexedMetadata {
    Record(mcap::records::Metadata),
    /// Offset and length outside the file, or absurd for a metadata record.
    BadBounds,
    /// The record is shorter than its own length says.
    Truncated,
    /// The bytes there are not a metadata record.
    NotMetadata,
}

/// Reads the metadata record a summary's index entry points at in a file of `len` bytes.
pub(crate) fn read_indexed_metadata<F: std::io::Read + std::io::Seek>(
    f: &mut F,
    index: &mcap::records::MetadataIndex,
    len: u64,
    path: &Path,
) -> Result<IndexedMetadata> {
    // A metadata record is small; refuse absurd index lengths rather than allocate them.
    if index.length < 9
        || index.length > (16 << 20)
        || index.offset.saturating_add(index.length) > len
    {
        return Ok(IndexedMetadata::BadBounds);
    }
    let mut buf = vec![0u8; index.length as usize];
    f.seek(std::io::SeekFrom::Start(index.offset))
        .and_then(|_| f.read_exact(&mut buf))
        .map_err(|e| Error::io(path, e))?;
    let body_len = u64::from_le_bytes([
        buf[1], buf[2], buf[3], buf[4], buf[5], buf[6], buf[7], buf[8],
    ]);
    let Some(body) = buf
        .get(9..)
        .filter(|b| b.len() as u64 >= body_len)
        .map(|b| &b[..body_len as usize])
    else {
        return Ok(IndexedMetadata::Truncated);
    };
    Ok(match mcap::parse_record(buf[0], body) {
        Ok(mcap::records::Record::Metadata(m)) => IndexedMetadata::Record(m),
        _ => IndexedMetadata::NotMetadata,
    })
}

/// A log opened for reading: an MCAP file or a bag. Reading passes are independent; the index
/// one full pass builds (channels, counts, camera info, chunks) is kept for later calls.
pub struct Log {
    /// What was opened, as resolved once ([`Input::resolve`]).
    input: Input,
    /// `Some` for bags: the source opened by `open`, taken by the first pass (later passes
    /// reopen the bag).
    source: Option<Mutex<Option<Box<dyn MessageSource>>>>,
    scan: Mutex<Option<(bool, Arc<Scan>)>>,
    prefixes: Mutex<HashMap<String, Arc<Vec<u64>>>>,
    lost: Arc<Mutex<Vec<String>>>,
    warnings: Vec<String>,
}

impl std::fmt::Debug for Log {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Log")
            .field("path", &self.path())
            .field("bag", &self.source.is_some())
            .finish()
    }
}

impl Log {
    /// Opens an MCAP file, a ROS 1 `.bag` or a ROS 2 bag; checks the MCAP magic bytes at once.
    pub fn open(path: &Path) -> Result<Log> {
        Self::open_input(&Input::resolve(path)?)
    }

    /// Opens an input already resolved (by its kind: an MCAP log or a bag; a folder of logs
    /// is refused, as the bag reader refuses a folder without `metadata.yaml`).
    pub fn open_input(input: &Input) -> Result<Log> {
        let path = input.path();
        let mut warnings = Vec::new();
        let source = if input.kind() != InputKind::Mcap {
            let s = crate::bag::open(path)?;
            warnings = s.warnings();
            Some(Mutex::new(Some(s)))
        } else {
            reader::open_mcap(path)?;
            None
        };
        Ok(Log {
            input: input.clone(),
            source,
            scan: Mutex::new(None),
            prefixes: Mutex::new(HashMap::new()),
            lost: Arc::new(Mutex::new(Vec::new())),
            warnings,
        })
    }

    /// What the reader of a bag wants the user told (no index, channels without a schema, ...).
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    pub fn path(&self) -> &Path {
        self.input.path()
    }

    /// The input this log was opened from: its kind and where it lives.
    pub fn input(&self) -> &Input {
        &self.input
    }

    /// Whether the log is a bag (read through [`MessageSource`]) rather than an MCAP file.
    pub fn is_bag(&self) -> bool {
        self.source.is_some()
    }

    fn take_source(&self) -> Result<Box<dyn MessageSource>> {
        let stored = self
            .source
            .as_ref()
            .and_then(|m| m.lock().ok().and_then(|mut s| s.take()));
        match stored {
            Some(s) => Ok(s),
            None => crate::bag::open(self.path()),
        }
    }

    /// A fresh pass over every record of the data section.
    pub(crate) fn stream(&self, recover: bool, want_attachments: bool) -> Result<RecordStream> {
        Ok(match &self.source {
            None => RecordStream::Mcap(McapReader::new(self.path(), recover, want_attachments)?),
            Some(_) => {
                RecordStream::Source(SourceReader::new(self.take_source()?, recover, 0, None))
            }
        })
    }

    /// The index of the log (one full pass, kept). A pass without `recover` that succeeded
    /// serves `recover` too: there was no damage.
    pub(crate) fn scan(&self, recover: bool) -> Result<Arc<Scan>> {
        if let Ok(guard) = self.scan.lock() {
            if let Some((r, s)) = guard.as_ref() {
                if *r == recover || !*r {
                    return Ok(s.clone());
                }
            }
        }
        let stream = self.stream(recover, false)?;
        let s = Arc::new(scan::build(
            self.path(),
            stream,
            self.source.is_some(),
            recover,
        )?);
        if let Ok(mut guard) = self.scan.lock() {
            *guard = Some((recover, s.clone()));
        }
        Ok(s)
    }

    /// Whether the pass made already (if any) went past damage (`--recover`): later questions
    /// reuse it instead of scanning again without.
    fn scanned_with_recover(&self) -> bool {
        self.scan
            .lock()
            .ok()
            .and_then(|g| g.as_ref().map(|(r, _)| *r))
            .unwrap_or(false)
    }

    /// The MCAP profile of the log (`ros2`, `ros1`, ...; a bag's own).
    pub fn profile(&self) -> Result<String> {
        // The pass made already (with `--recover` where it was given) serves.
        let recover = self.scanned_with_recover();
        Ok(self.scan(recover)?.profile.clone())
    }

    /// The depth streams `opts` selects (see [`discovery`]); an error when there is none.
    /// Streams without intrinsics are returned with `intrinsics: None` and source `"none"`;
    /// reading their frames fails with a message that says how to pass them.
    pub fn depth_streams(&self, opts: &ReadOptions) -> Result<Vec<DepthStream>> {
        let scan = self.scan(opts.recover)?;
        Ok(discovery::depth_plans(self.path(), &scan, opts)?
            .iter()
            .map(|p| p.to_stream())
            .collect())
    }

    /// An error for the first selected depth stream without intrinsics, saying how to pass
    /// them (what reading its frames would fail with).
    pub fn check_intrinsics(&self, opts: &ReadOptions) -> Result<()> {
        let scan = self.scan(opts.recover)?;
        for p in discovery::depth_plans(self.path(), &scan, opts)? {
            p.require_intrinsics(self.path())?;
        }
        Ok(())
    }

    /// Every channel with its message count, in order of appearance.
    pub fn channels(&self) -> Result<Vec<ChannelSummary>> {
        let recover = self.scanned_with_recover();
        let scan = self.scan(recover)?;
        Ok(scan
            .channel_order
            .iter()
            .map(|id| {
                let c = &scan.channels[id];
                ChannelSummary {
                    topic: c.topic.clone(),
                    schema: scan.schema_name(c).to_string(),
                    message_encoding: c.message_encoding.clone(),
                    messages: scan.stats.get(id).map(|s| s.messages).unwrap_or(0),
                }
            })
            .collect())
    }

    /// What `--recover` went past so far (damaged chunks, truncation), in words.
    pub fn lost(&self) -> Vec<String> {
        let mut out = self
            .scan
            .lock()
            .ok()
            .and_then(|g| g.as_ref().map(|(_, s)| s.lost.clone()))
            .unwrap_or_default();
        if let Ok(sink) = self.lost.lock() {
            for l in sink.iter() {
                if !out.contains(l) {
                    out.push(l.clone());
                }
            }
        }
        out
    }

    fn frame_iter(
        &self,
        plans: Vec<discovery::StreamPlan>,
        opts: &ReadOptions,
    ) -> Result<FrameIter> {
        for p in &plans {
            p.require_intrinsics(self.path())?;
        }
        let mut by_channel = HashMap::new();
        for p in plans {
            let p = Arc::new(p);
            for id in &p.channel_ids {
                by_channel.insert(*id, p.clone());
            }
        }
        Ok(FrameIter {
            path: self.path().to_path_buf(),
            stream: self.stream(opts.recover, false)?,
            plans: by_channel,
            counters: HashMap::new(),
            queue: Default::default(),
            limits: opts.limits,
            strict: opts.strict,
            lost_sink: self.lost.clone(),
            done: false,
        })
    }

    /// Streams the frames of the depth streams `opts` selects (see the module docs for order,
    /// damage and per-frame problems). Fails before the first frame when a stream has no
    /// intrinsics.
    pub fn frames(&self, opts: &ReadOptions) -> Result<FrameIter> {
        let scan = self.scan(opts.recover)?;
        let plans = discovery::depth_plans(self.path(), &scan, opts)?;
        self.frame_iter(plans, opts)
    }

    /// Streams the frames of the named image topics (any depth encoding), e.g. `<T>/collision`.
    pub fn image_frames(&self, topics: &[String], opts: &ReadOptions) -> Result<FrameIter> {
        let scan = self.scan(opts.recover)?;
        let plans = discovery::image_plans(self.path(), &scan, topics, opts)?;
        self.frame_iter(plans, opts)
    }

    /// How many chunks (or pseudo-chunks) [`Log::frames_in_chunk`] can read.
    pub fn chunk_count(&self) -> Result<usize> {
        let recover = self.scanned_with_recover();
        Ok(self.scan(recover)?.segments.len())
    }

    fn prefix(&self, scan: &Scan, topic: &str) -> Arc<Vec<u64>> {
        if let Ok(mut cache) = self.prefixes.lock() {
            return cache
                .entry(topic.to_string())
                .or_insert_with(|| Arc::new(scan.topic_prefix(topic)))
                .clone();
        }
        Arc::new(scan.topic_prefix(topic))
    }

    /// The frames of chunk `chunk` on `topics` (empty: the depth streams `opts` selects), in
    /// log-time order, numbered as [`Log::frames`] numbers them.
    pub fn frames_in_chunk(
        &self,
        chunk: usize,
        topics: &[String],
        opts: &ReadOptions,
    ) -> Result<Vec<FrameItem>> {
        let scan = self.scan(opts.recover)?;
        let plans = if topics.is_empty() {
            discovery::depth_plans(self.path(), &scan, opts)?
        } else {
            discovery::image_plans(self.path(), &scan, topics, opts)?
        };
        for p in &plans {
            p.require_intrinsics(self.path())?;
        }
        let Some(segment) = scan.segments.get(chunk) else {
            return Err(Error::usage(format!(
                "{}: chunk {chunk} does not exist (the log has {} chunks)",
                self.path().display(),
                scan.segments.len()
            )));
        };
        let mut counters = HashMap::new();
        let mut by_channel = HashMap::new();
        for p in plans {
            counters.insert(p.topic.clone(), self.prefix(&scan, &p.topic)[chunk]);
            let p = Arc::new(p);
            for id in &p.channel_ids {
                by_channel.insert(*id, p.clone());
            }
        }
        let mut items = Vec::new();
        let mut stream =
            match segment.loc {
                SegmentLoc::Chunk { offset, index } => {
                    RecordStream::Mcap(McapReader::at(self.path(), offset, index, opts.recover)?)
                }
                SegmentLoc::McapMessages { offset, .. } => {
                    RecordStream::Mcap(McapReader::at(self.path(), offset, 0, opts.recover)?)
                }
                SegmentLoc::SourceMessages { skip, count } => RecordStream::Source(
                    SourceReader::new(self.take_source()?, opts.recover, skip, Some(count as u64)),
                ),
            };
        let mut messages_left = match segment.loc {
            SegmentLoc::Chunk { .. } => u64::MAX,
            SegmentLoc::McapMessages { count, .. } | SegmentLoc::SourceMessages { count, .. } => {
                count as u64
            }
        };
        while messages_left > 0 {
            let Some(group) = stream.next_group() else {
                break;
            };
            let group = group?;
            let is_chunk = matches!(group.kind, GroupKind::Chunk { .. });
            if let (GroupKind::Chunk { offset, .. }, SegmentLoc::Chunk { offset: wanted, .. }) =
                (&group.kind, &segment.loc)
            {
                // With --recover a damaged chunk is passed over: do not read the next one instead.
                if offset != wanted {
                    break;
                }
            }
            let n = group
                .records
                .iter()
                .filter(|r| matches!(r, records::Rec::Message { .. }))
                .count() as u64;
            items.extend(frames::frames_of_group(
                &group,
                &by_channel,
                &mut counters,
                opts.limits,
            ));
            if is_chunk {
                break;
            }
            messages_left = messages_left.saturating_sub(n);
        }
        if let Ok(mut sink) = self.lost.lock() {
            for l in stream.take_lost() {
                if !sink.contains(&l) {
                    sink.push(l);
                }
            }
        }
        let time = |i: &FrameItem| match i {
            FrameItem::Frame(f) => f.log_time_ns,
            FrameItem::Skipped { log_time_ns, .. } => *log_time_ns,
        };
        items.sort_by_key(time);
        items
            .into_iter()
            .map(|i| frames::strictly(i, opts.strict, self.path()))
            .collect()
    }
}
