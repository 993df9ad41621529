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

use std::borrow::Cow;
use std::collections::BTreeMap;

use crate::camera::Intrinsics;
use crate::depth::{DepthImage, PixelEncoding, RangeLimits};
use crate::msg::{Header, ImageFamily};

/// `--intrinsics fx,fy,cx,cy` or `--hfov DEG`, which win over any camera info in the log.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum IntrinsicsOverride {
    #[default]
    FromLog,
    Pinhole { fx: f64, fy: f64, cx: f64, cy: f64 },
    HfovDeg(f64),
}

/// Options every reading command shares.
#[derive(Debug, Clone, Default)]
pub struct ReadOptions {
    pub limits: RangeLimits,
    /// Depth topics to read; empty means every depth stream found.
    pub depth_topics: Vec<String>,
    pub intrinsics: IntrinsicsOverride,
    /// Go past damaged chunks and records instead of stopping at the first.
    pub recover: bool,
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
    pub width: u32,
    pub height: u32,
    pub frames: u64,
    pub first_log_time_ns: Option<u64>,
    pub last_log_time_ns: Option<u64>,
    pub intrinsics: Option<Intrinsics>,
    /// "camera_info", "--intrinsics", "--hfov" or "none".
    pub intrinsics_source: String,
    pub camera_info_topic: Option<String>,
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
    Skipped { topic: String, log_time_ns: u64, reason: String },
}

/// A message a command derives from a depth frame, encoded by the rewrite path in the
/// input frame's family on topic `<depth topic>/<suffix>`, with the frame's header and times.
#[derive(Debug, Clone)]
pub enum Derived {
    /// A 32FC1 image in metres, of the frame's width and height.
    Image { suffix: String, metres: Vec<f32> },
    Latent { suffix: String, model_id: String, mean: Vec<f32>, log_variance: Vec<f32> },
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

/// A schema as the source has it.
#[derive(Debug, Clone, PartialEq)]
pub struct SourceSchema {
    pub name: String,
    pub encoding: String,
    pub data: Vec<u8>,
}

/// A channel as the source has it.
#[derive(Debug, Clone, PartialEq)]
pub struct SourceChannel {
    pub id: u16,
    pub topic: String,
    pub message_encoding: String,
    pub schema: Option<SourceSchema>,
    pub metadata: BTreeMap<String, String>,
}

/// A message as the source has it.
#[derive(Debug, Clone)]
pub struct SourceMessage<'a> {
    pub channel_id: u16,
    pub sequence: u32,
    pub log_time_ns: u64,
    pub publish_time_ns: u64,
    pub data: Cow<'a, [u8]>,
}

/// Anything that yields MCAP-like channels and messages: bags implement it, so every command
/// reads them directly.
pub trait MessageSource: Send {
    fn channels(&self) -> &[SourceChannel];
    /// The profile an MCAP made from this source should carry ("ros1", "ros2").
    fn profile(&self) -> &str;
    /// Messages in log-time order (or file order where the source has no index), memory bounded.
    fn messages(&mut self) -> Box<dyn Iterator<Item = crate::Result<SourceMessage<'static>>> + '_>;
    /// What the user should be told about this source (read by scanning for lack of an index,
    /// channels left without a schema, ...): one line each, for a reader to print as warnings.
    fn warnings(&self) -> Vec<String> {
        Vec::new()
    }
}
