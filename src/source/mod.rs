//! What every input kind yields: MCAP-like channels and messages ([`MessageSource`]), and dce's
//! own MCAP record reader. Both the bag readers (`crate::bag`) and the log layer (`crate::log`,
//! which opens any input kind) sit above this module; it depends on neither.

use std::borrow::Cow;
use std::collections::BTreeMap;

pub mod reader;
pub mod records;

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
    /// `--recover` for the next [`Self::messages`] pass. Without it the first damage is an
    /// `Err` that ends the stream. With it the stream yields an `Err` for each damaged part it
    /// went past (a chunk, a run of bytes, a truncated tail: what was lost, where, and the
    /// message count and time range where the source knows them) and goes on after it; the
    /// reader records those as lost (`Log::lost`). Sources that cannot go past damage keep the
    /// default, which ignores the flag.
    fn set_recover(&mut self, _recover: bool) {}
}
