//! ROS 1 bag files, format 2.0, read without ROS.
//!
//! A bag is a run of records `u32 header_len, header, u32 data_len, data`; the header is a list
//! of `u32 len, name=value` fields with the `op` field saying what the record is. Messages live in
//! chunks (compressed `none`, `bz2` or `lz4`); a closed bag ends with an index (connection and
//! chunk-info records at `index_pos`). With the index, chunks are visited in time order and their
//! messages merged by time, so at most the chunks whose time ranges overlap are in memory (one,
//! in bags recorded the usual way). Without it (an unclosed recording writes `index_pos = 0`)
//! the file is scanned twice, once for the connections and once for the messages, in file order.

use crate::storage::{self, InputFile};
use std::borrow::Cow;
use std::cmp::Reverse;
use std::collections::{BTreeMap, BinaryHeap, HashMap};
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use crate::source::{MessageSource, SourceChannel, SourceMessage, SourceSchema};
use crate::{Error, Result};

/// The first bytes of every ROS 1 bag of format 2.0.
pub const MAGIC: &[u8] = b"#ROSBAG V2.0\n";

const OP_MESSAGE_DATA: u8 = 0x02;
const OP_BAG_HEADER: u8 = 0x03;
const OP_INDEX_DATA: u8 = 0x04;
const OP_CHUNK: u8 = 0x05;
const OP_CHUNK_INFO: u8 = 0x06;
const OP_CONNECTION: u8 = 0x07;

/// Headers are small (a connection header with a long message definition is tens of kB); a
/// header length beyond this is damage, not data.
const MAX_HEADER_LEN: u32 = 16 << 20;

/// One record as it is in the file, located by its byte offset.
struct Record {
    offset: u64,
    fields: Fields,
    data: Vec<u8>,
}

/// The `name=value` fields of a record header.
#[derive(Debug, Default)]
struct Fields(BTreeMap<String, Vec<u8>>);

impl Fields {
    fn parse(bytes: &[u8]) -> std::result::Result<Self, String> {
        let mut fields = BTreeMap::new();
        let mut rest = bytes;
        while !rest.is_empty() {
            let (len_bytes, tail) = rest.split_first_chunk::<4>().ok_or_else(|| {
                format!("header field length cut short ({} bytes left)", rest.len())
            })?;
            let len = u32::from_le_bytes(*len_bytes) as usize;
            if len > tail.len() {
                return Err(format!(
                    "header field of {len} bytes, only {} left in the header",
                    tail.len()
                ));
            }
            let (field, tail) = tail.split_at(len);
            let eq = field
                .iter()
                .position(|&b| b == b'=')
                .ok_or_else(|| "header field without '='".to_string())?;
            let (name, value) = field.split_at(eq);
            let name = String::from_utf8_lossy(name).into_owned();
            fields.insert(name, value.get(1..).unwrap_or_default().to_vec());
            rest = tail;
        }
        Ok(Fields(fields))
    }

    fn bytes(&self, name: &str) -> std::result::Result<&[u8], String> {
        self.0
            .get(name)
            .map(Vec::as_slice)
            .ok_or_else(|| format!("header has no '{name}' field"))
    }

    fn fixed<const N: usize>(&self, name: &str) -> std::result::Result<[u8; N], String> {
        let bytes = self.bytes(name)?;
        bytes.try_into().map_err(|_| {
            format!(
                "header field '{name}' has {} bytes, expected {N}",
                bytes.len()
            )
        })
    }

    fn op(&self) -> std::result::Result<u8, String> {
        Ok(self.fixed::<1>("op")?[0])
    }

    fn u32(&self, name: &str) -> std::result::Result<u32, String> {
        Ok(u32::from_le_bytes(self.fixed(name)?))
    }

    fn u64(&self, name: &str) -> std::result::Result<u64, String> {
        Ok(u64::from_le_bytes(self.fixed(name)?))
    }

    /// A ROS time (u32 seconds, u32 nanoseconds) as nanoseconds.
    fn time_ns(&self, name: &str) -> std::result::Result<u64, String> {
        let raw: [u8; 8] = self.fixed(name)?;
        let [s0, s1, s2, s3, n0, n1, n2, n3] = raw;
        let sec = u32::from_le_bytes([s0, s1, s2, s3]) as u64;
        let nsec = u32::from_le_bytes([n0, n1, n2, n3]) as u64;
        Ok(sec * 1_000_000_000 + nsec)
    }

    fn string(&self, name: &str) -> std::result::Result<String, String> {
        Ok(String::from_utf8_lossy(self.bytes(name)?).into_owned())
    }
}

/// A chunk as the index describes it.
#[derive(Debug, Clone)]
struct ChunkInfo {
    offset: u64,
    start_ns: u64,
    end_ns: u64,
    /// Messages per connection id in this chunk.
    counts: BTreeMap<u32, u32>,
}

/// How the messages are found.
#[derive(Debug)]
enum Plan {
    /// Chunks from the index, sorted by start time.
    Indexed(Vec<ChunkInfo>),
    /// No usable index: top-level records in file order, in runs the scan found whole.
    Scan(Vec<ScanRun>),
}

/// A run of whole top-level records found by the scan of a bag without index: `start..end`,
/// then (unless the run ends the file) the damage that ends it, in words, reported after the
/// run's last message. With `--recover` reading goes on at the next run.
#[derive(Debug, Clone)]
struct ScanRun {
    start: u64,
    end: u64,
    damage: Option<ScanDamage>,
}

/// The damage that ends a [`ScanRun`] (at its `end`): why, and where whole records start again.
#[derive(Debug, Clone)]
struct ScanDamage {
    reason: String,
    resume: Option<u64>,
}

impl ScanDamage {
    /// In words, for a damage at byte `at` of a `file_len`-byte file.
    fn describe(&self, at: u64, file_len: u64, recover: bool) -> String {
        let reason = &self.reason;
        match (self.resume, recover) {
            (Some(next), true) => format!(
                "{reason}; skipped bytes {at}..{next} ({} bytes) to the next whole record, at \
                 byte {next}",
                next - at
            ),
            (Some(next), false) => format!(
                "{reason}; pass --recover to read on from the next whole record, at byte {next}"
            ),
            (None, _) => format!(
                "{reason}; everything from byte {at} on ({} bytes) could not be read",
                file_len - at
            ),
        }
    }
}

/// A ROS 1 bag opened for reading.
pub struct Ros1Bag {
    path: PathBuf,
    file: BufReader<InputFile>,
    file_len: u64,
    /// Where `file` reads next, so sequential reads keep their buffer (u64::MAX: unknown).
    at: u64,
    /// Right after the bag header record.
    first_record: u64,
    channels: Vec<SourceChannel>,
    /// Connection id -> index into `channels`.
    channel_of_conn: HashMap<u32, usize>,
    plan: Plan,
    warnings: Vec<String>,
    /// `--recover` for the next messages pass ([`MessageSource::set_recover`]).
    recover: bool,
}

impl std::fmt::Debug for Ros1Bag {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ros1Bag")
            .field("path", &self.path)
            .field("channels", &self.channels.len())
            .finish()
    }
}

/// Whether the file starts with the ROS 1 bag magic.
pub fn has_magic(path: &Path) -> bool {
    let mut head = [0u8; MAGIC.len()];
    storage::open(path)
        .and_then(|mut f| f.read_exact(&mut head))
        .is_ok()
        && head == MAGIC
}

impl Ros1Bag {
    /// Opens a bag: reads its header and its index, or scans it when it has none.
    pub fn open(path: &Path) -> Result<Self> {
        let file = storage::open(path).map_err(|e| Error::io(path, e))?;
        let file_len = file.len().map_err(|e| Error::io(path, e))?;
        let mut bag = Ros1Bag {
            path: path.to_path_buf(),
            file: BufReader::with_capacity(1 << 16, file),
            file_len,
            at: 0,
            first_record: 0,
            channels: Vec::new(),
            channel_of_conn: HashMap::new(),
            plan: Plan::Scan(Vec::new()),
            warnings: Vec::new(),
            recover: false,
        };
        let mut magic = [0u8; MAGIC.len()];
        bag.file
            .read_exact(&mut magic)
            .map_err(|_| bag.err(0, "too short to be a ROS 1 bag"))?;
        bag.at = MAGIC.len() as u64;
        if magic != MAGIC {
            if magic.starts_with(b"#ROSBAG V") {
                let version = String::from_utf8_lossy(&magic[9..]).trim().to_string();
                return Err(bag.err(
                    0,
                    format!("ROS bag format version {version}: dce reads format 2.0"),
                ));
            }
            return Err(bag.err(0, "not a ROS 1 bag (no '#ROSBAG V2.0' magic)"));
        }
        let offset = MAGIC.len() as u64;
        let (header, end) = bag.read_record_with_end(offset)?;
        let op = header.fields.op().map_err(|r| bag.err(offset, r))?;
        if op != OP_BAG_HEADER {
            return Err(bag.err(
                offset,
                format!("first record has op {op:#04x}, expected the bag header (0x03)"),
            ));
        }
        bag.first_record = end;
        let field = |r: std::result::Result<u64, String>| {
            r.map_err(|reason| Error::log(path, format!("bag header at byte {offset}: {reason}")))
        };
        let index_pos = field(header.fields.u64("index_pos"))?;
        let conn_count = field(header.fields.u32("conn_count").map(u64::from))?;
        let chunk_count = field(header.fields.u32("chunk_count").map(u64::from))?;

        if index_pos == 0 {
            bag.warnings.push(format!(
                "{}: the bag has no index (an unclosed recording?): reading it by scanning, in file order",
                path.display()
            ));
            bag.scan()?;
        } else {
            match bag.read_index(index_pos, conn_count, chunk_count) {
                Ok(chunks) => bag.plan = Plan::Indexed(chunks),
                Err(e) => {
                    bag.warnings.push(format!(
                        "{e}; reading the bag by scanning instead, in file order"
                    ));
                    bag.channels.clear();
                    bag.channel_of_conn.clear();
                    bag.scan()?;
                }
            }
        }
        Ok(bag)
    }

    /// Things the user should know about this bag (no index, damage found while scanning).
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    fn err(&self, offset: u64, reason: impl std::fmt::Display) -> Error {
        Error::log(&self.path, format!("at byte {offset}: {reason}"))
    }

    /// Reads the record at `offset`, checking each length against the bytes the file has.
    fn read_record_at(&mut self, offset: u64) -> Result<Record> {
        let (record, _) = self.read_record_with_end(offset)?;
        Ok(record)
    }

    fn read_record_with_end(&mut self, offset: u64) -> Result<(Record, u64)> {
        if self.at != offset {
            self.file
                .seek(SeekFrom::Start(offset))
                .map_err(|e| Error::io(&self.path, e))?;
        }
        // Until this read succeeds the buffered position is unknown.
        self.at = u64::MAX;
        let remaining = self.file_len.saturating_sub(offset);
        if remaining < 4 {
            return Err(self.err(
                offset,
                format!("record cut short: the file ends {remaining} bytes after it starts"),
            ));
        }
        let header_len = self.read_u32(offset)?;
        if header_len > MAX_HEADER_LEN || u64::from(header_len) + 8 > remaining {
            return Err(self.err(
                offset,
                format!(
                    "record header claims {header_len} bytes, the file has {} left",
                    remaining.saturating_sub(4)
                ),
            ));
        }
        let mut header = vec![0u8; header_len as usize];
        self.read_exact(offset, &mut header)?;
        let fields = Fields::parse(&header).map_err(|r| self.err(offset, r))?;
        let data_at = offset + 4 + u64::from(header_len);
        let data_len = self.read_u32(data_at)?;
        let data_remaining = remaining - 8 - u64::from(header_len);
        if u64::from(data_len) > data_remaining {
            return Err(self.err(
                offset,
                format!("record data claims {data_len} bytes, the file has {data_remaining} left (truncated?)"),
            ));
        }
        let mut data = vec![0u8; data_len as usize];
        self.read_exact(offset, &mut data)?;
        let end = data_at + 4 + u64::from(data_len);
        self.at = end;
        Ok((
            Record {
                offset,
                fields,
                data,
            },
            end,
        ))
    }

    fn read_u32(&mut self, offset: u64) -> Result<u32> {
        let mut b = [0u8; 4];
        self.read_exact(offset, &mut b)?;
        Ok(u32::from_le_bytes(b))
    }

    fn read_exact(&mut self, offset: u64, buf: &mut [u8]) -> Result<()> {
        self.file
            .read_exact(buf)
            .map_err(|e| self.err(offset, format!("record cut short: {e}")))
    }

    /// Reads the connections and chunk infos at `index_pos`.
    fn read_index(
        &mut self,
        index_pos: u64,
        conn_count: u64,
        chunk_count: u64,
    ) -> Result<Vec<ChunkInfo>> {
        if index_pos < self.first_record || index_pos >= self.file_len {
            return Err(self.err(
                index_pos,
                format!("the bag header puts the index at byte {index_pos}, outside the file's {} bytes (truncated?)", self.file_len),
            ));
        }
        let mut offset = index_pos;
        let mut chunks = Vec::new();
        for _ in 0..conn_count + chunk_count {
            let (record, end) = self.read_record_with_end(offset)?;
            let op = record.fields.op().map_err(|r| self.err(offset, r))?;
            match op {
                OP_CONNECTION => self.add_connection(&record)?,
                OP_CHUNK_INFO => chunks.push(self.chunk_info(&record)?),
                other => {
                    return Err(
                        self.err(offset, format!("index holds a record with op {other:#04x}"))
                    )
                }
            }
            offset = end;
        }
        if self.channels.len() as u64 != conn_count || chunks.len() as u64 != chunk_count {
            return Err(self.err(
                index_pos,
                format!(
                    "the index holds {} connections and {} chunk infos, the bag header says {conn_count} and {chunk_count}",
                    self.channels.len(),
                    chunks.len()
                ),
            ));
        }
        for chunk in &chunks {
            if chunk.offset < self.first_record || chunk.offset >= index_pos {
                return Err(self.err(
                    index_pos,
                    format!(
                        "chunk info points at byte {}, outside the data",
                        chunk.offset
                    ),
                ));
            }
        }
        chunks.sort_by_key(|c| (c.start_ns, c.offset));
        Ok(chunks)
    }

    fn chunk_info(&self, record: &Record) -> Result<ChunkInfo> {
        let at = |r: String| self.err(record.offset, format!("chunk info: {r}"));
        let version = record.fields.u32("ver").map_err(at)?;
        if version != 1 {
            return Err(self.err(
                record.offset,
                format!("chunk info version {version}, dce reads version 1"),
            ));
        }
        let offset = record.fields.u64("chunk_pos").map_err(at)?;
        let start_ns = record.fields.time_ns("start_time").map_err(at)?;
        let end_ns = record.fields.time_ns("end_time").map_err(at)?;
        let count = record.fields.u32("count").map_err(at)? as usize;
        if count.checked_mul(8) != Some(record.data.len()) {
            return Err(self.err(
                record.offset,
                format!(
                    "chunk info lists {count} connections in {} bytes, expected {}",
                    record.data.len(),
                    count.saturating_mul(8)
                ),
            ));
        }
        let mut counts = BTreeMap::new();
        for pair in record.data.chunks_exact(8) {
            let (conn, n) = pair.split_at(4);
            let conn = u32::from_le_bytes(conn.try_into().unwrap_or_default());
            let n = u32::from_le_bytes(n.try_into().unwrap_or_default());
            counts.insert(conn, n);
        }
        Ok(ChunkInfo {
            offset,
            start_ns,
            end_ns,
            counts,
        })
    }

    /// Makes a channel of a connection record (once per connection id).
    fn add_connection(&mut self, record: &Record) -> Result<()> {
        connection_channel(&record.fields, &record.data)
            .map_err(|r| self.err(record.offset, format!("connection record: {r}")))
            .and_then(|(conn, channel)| self.insert_channel(conn, channel, record.offset))
    }

    fn insert_channel(&mut self, conn: u32, channel: SourceChannel, offset: u64) -> Result<()> {
        if self.channel_of_conn.contains_key(&conn) {
            return Ok(());
        }
        if self.channels.len() >= usize::from(u16::MAX) {
            return Err(self.err(
                offset,
                "more than 65535 connections: MCAP channel ids are 16 bits",
            ));
        }
        if channel.schema.is_none() {
            self.warnings.push(format!(
                "{}: connection {conn} on {} has no message definition: its channel is schemaless",
                self.path.display(),
                channel.topic
            ));
        }
        self.channel_of_conn.insert(conn, self.channels.len());
        self.channels.push(channel);
        Ok(())
    }

    /// Without an index: walk every top-level record for the connections (inside chunks too).
    /// A chunk whose contents are damaged (its record whole) is passed over: the messages pass
    /// meets it again, and fails there or, with `--recover`, reports it lost. Damage to the
    /// records themselves (a length that runs past the file: a truncated tail, or a damaged
    /// length) ends a run of records: the walk goes on at the next offset that holds whole
    /// records ([`Self::resync`]), if any. The messages pass reports the damage after the run's
    /// last message (it is a warning now) and, with `--recover`, reads on at the next run.
    fn scan(&mut self) -> Result<()> {
        let mut offset = self.first_record;
        let mut run_start = offset;
        let mut runs = Vec::new();
        while offset < self.file_len {
            let step = self.read_record_with_end(offset).and_then(|(record, end)| {
                let op = record.fields.op().map_err(|r| self.err(offset, r))?;
                match op {
                    OP_CONNECTION => self.add_connection(&record)?,
                    OP_CHUNK => {
                        let Ok(data) = self.decompress_chunk(&record) else {
                            return Ok(end);
                        };
                        for (_, fields, payload) in ChunkRecords::new(&data).map_while(|r| r.ok()) {
                            if fields.op().ok() != Some(OP_CONNECTION) {
                                continue;
                            }
                            if let Ok((conn, channel)) = connection_channel(&fields, payload) {
                                self.insert_channel(conn, channel, record.offset)?;
                            }
                        }
                    }
                    OP_MESSAGE_DATA | OP_INDEX_DATA | OP_CHUNK_INFO | OP_BAG_HEADER => {}
                    other => {
                        return Err(self.err(offset, format!("unknown record op {other:#04x}")))
                    }
                }
                Ok(end)
            });
            match step {
                Ok(end) => offset = end,
                Err(e) => {
                    let next = self.resync(offset + 1);
                    self.warnings.push(match next {
                        Some(next) => format!(
                            "{e}: the records from byte {next} on read whole again (reading goes \
                             past the damage with --recover)"
                        ),
                        None => format!("{e}: the messages before it are read, the rest is lost"),
                    });
                    runs.push(ScanRun {
                        start: run_start,
                        end: offset,
                        damage: Some(ScanDamage {
                            reason: reason_of(&e),
                            resume: next,
                        }),
                    });
                    match next {
                        Some(next) => {
                            offset = next;
                            run_start = next;
                        }
                        None => {
                            run_start = self.file_len;
                            break;
                        }
                    }
                }
            }
        }
        if run_start < self.file_len || runs.is_empty() {
            runs.push(ScanRun {
                start: run_start,
                end: offset.max(run_start),
                damage: None,
            });
        }
        self.plan = Plan::Scan(runs);
        Ok(())
    }

    /// The first offset at or after `from` where a plausible record starts (its header parses,
    /// with an op and the fields that op needs, and its data fits the file) and is followed by
    /// another plausible record or the end of the file: where a scan goes on after damage.
    fn resync(&mut self, from: u64) -> Option<u64> {
        const WINDOW: u64 = 1 << 20;
        const MAX_RESYNC_HEADER: usize = 64 << 10;
        let mut start = from;
        let mut buf = Vec::new();
        while start + 8 <= self.file_len {
            let n = (WINDOW + MAX_RESYNC_HEADER as u64 + 8).min(self.file_len - start);
            buf.resize(n as usize, 0);
            self.at = u64::MAX;
            self.file.seek(SeekFrom::Start(start)).ok()?;
            self.file.read_exact(&mut buf).ok()?;
            let scan_len = (WINDOW as usize).min(buf.len());
            for i in 0..scan_len {
                // A quick look in memory first: a header that parses, with an op.
                let Some(len) = buf.get(i..i + 4) else { break };
                let header_len = u32::from_le_bytes([len[0], len[1], len[2], len[3]]) as usize;
                if !(5..=MAX_RESYNC_HEADER).contains(&header_len) {
                    continue;
                }
                let Some(header) = buf.get(i + 4..i + 4 + header_len) else {
                    continue;
                };
                if !plausible_fields(header) {
                    continue;
                }
                let at = start + i as u64;
                if let Some(end) = self.plausible_record(at) {
                    if end == self.file_len || self.plausible_record(end).is_some() {
                        return Some(at);
                    }
                }
            }
            start += scan_len as u64;
        }
        None
    }

    /// Where the record at `at` ends, if its header parses with an op and the fields that op
    /// needs and its data fits the file (the data itself is not read).
    fn plausible_record(&mut self, at: u64) -> Option<u64> {
        let mut word = [0u8; 4];
        self.at = u64::MAX;
        self.file.seek(SeekFrom::Start(at)).ok()?;
        self.file.read_exact(&mut word).ok()?;
        let header_len = u64::from(u32::from_le_bytes(word));
        if header_len > u64::from(MAX_HEADER_LEN) || at + 8 + header_len > self.file_len {
            return None;
        }
        let mut header = vec![0u8; header_len as usize];
        self.file.read_exact(&mut header).ok()?;
        if !plausible_fields(&header) {
            return None;
        }
        self.file.read_exact(&mut word).ok()?;
        let end = at + 8 + header_len + u64::from(u32::from_le_bytes(word));
        (end <= self.file_len).then_some(end)
    }

    fn chunk_err(
        &self,
        chunk_offset: u64,
        inner_offset: usize,
        reason: impl std::fmt::Display,
    ) -> Error {
        self.err(
            chunk_offset,
            format!("chunk, at byte {inner_offset} of its uncompressed records: {reason}"),
        )
    }

    /// The uncompressed records of a chunk record, checked against the size its header gives.
    fn decompress_chunk<'r>(&self, record: &'r Record) -> Result<Cow<'r, [u8]>> {
        let at = |r: String| self.err(record.offset, format!("chunk: {r}"));
        let compression = record.fields.string("compression").map_err(at)?;
        let size = record.fields.u32("size").map_err(at)? as usize;
        super::decompress(&compression, &record.data, size)
            .map_err(|r| self.err(record.offset, format!("chunk ({compression}): {r}")))
    }

    /// Reads the chunk at `offset` and returns its messages, in file order.
    fn read_chunk_messages(&mut self, offset: u64) -> Result<Vec<(u64, u16, Vec<u8>)>> {
        let record = self.read_record_at(offset)?;
        let op = record.fields.op().map_err(|r| self.err(offset, r))?;
        if op != OP_CHUNK {
            return Err(self.err(
                offset,
                format!("the index points at a record with op {op:#04x}, not a chunk"),
            ));
        }
        self.chunk_messages(&record)
    }

    fn chunk_messages(&mut self, record: &Record) -> Result<Vec<(u64, u16, Vec<u8>)>> {
        let data = self.decompress_chunk(record)?;
        let mut messages = Vec::new();
        for inner in ChunkRecords::new(&data) {
            let (inner_offset, fields, payload) =
                inner.map_err(|(at, r)| self.chunk_err(record.offset, at, r))?;
            let op = fields
                .op()
                .map_err(|r| self.chunk_err(record.offset, inner_offset, r))?;
            match op {
                OP_MESSAGE_DATA => {
                    let (time_ns, channel) = self
                        .message_header(&fields)
                        .map_err(|r| self.chunk_err(record.offset, inner_offset, r))?;
                    messages.push((time_ns, channel, payload.to_vec()));
                }
                OP_CONNECTION => {
                    // Indexed bags list every connection in the index; a scanned bag's were
                    // gathered by the scan. Either way this one is known already.
                }
                other => {
                    return Err(self.chunk_err(
                        record.offset,
                        inner_offset,
                        format!("unexpected record op {other:#04x} in a chunk"),
                    ))
                }
            }
        }
        Ok(messages)
    }

    /// The log time and channel of a message data record.
    fn message_header(&self, fields: &Fields) -> std::result::Result<(u64, u16), String> {
        let conn = fields.u32("conn")?;
        let time_ns = fields.time_ns("time")?;
        let index = *self
            .channel_of_conn
            .get(&conn)
            .ok_or_else(|| format!("message of connection {conn}, which the bag never declares"))?;
        Ok((time_ns, self.channels[index].id))
    }
}

/// Whether a record header parses with an op other than the bag header's and the fields that
/// op needs: a candidate record when resyncing.
fn plausible_fields(header: &[u8]) -> bool {
    let Ok(fields) = Fields::parse(header) else {
        return false;
    };
    let needs: &[&str] = match fields.op() {
        Ok(OP_MESSAGE_DATA) => &["conn", "time"],
        Ok(OP_CHUNK) => &["compression", "size"],
        Ok(OP_CONNECTION) => &["conn", "topic"],
        Ok(OP_INDEX_DATA) => &["ver", "conn", "count"],
        Ok(OP_CHUNK_INFO) => &["ver", "chunk_pos", "start_time", "end_time", "count"],
        _ => return false,
    };
    needs.iter().all(|n| fields.0.contains_key(*n))
}

/// The reason of an error without the file name (for a note that adds to it).
fn reason_of(e: &Error) -> String {
    match e {
        Error::Log { reason, .. } => reason.clone(),
        other => other.to_string(),
    }
}

/// What a chunk held, as the index says: message counts per connection and log-time range.
#[derive(Debug, Default)]
struct ChunkSummary {
    counts: BTreeMap<u32, u64>,
    times: Option<(u64, u64)>,
}

impl ChunkSummary {
    /// "12 messages (/a: 6, /b: 6) of log time S to E ns", or "" when nothing is known.
    fn describe(&self, bag: &Ros1Bag) -> String {
        let total: u64 = self.counts.values().sum();
        if total == 0 {
            return String::new();
        }
        let topics: Vec<String> = self
            .counts
            .iter()
            .filter(|(_, &n)| n > 0)
            .map(|(conn, n)| {
                let topic = bag
                    .channel_of_conn
                    .get(conn)
                    .map(|&i| bag.channels[i].topic.clone())
                    .unwrap_or_else(|| format!("connection {conn}"));
                format!("{topic}: {n}")
            })
            .collect();
        let times = self
            .times
            .map(|(a, b)| format!(" of log time {a} to {b} ns"))
            .unwrap_or_default();
        format!("{total} messages ({}){times}", topics.join(", "))
    }
}

impl Ros1Bag {
    /// With `recover`: the note for a chunk passed over, `e` the damage found in it.
    fn lost_chunk(&self, offset: u64, e: &Error, summary: &ChunkSummary) -> Error {
        let what = summary.describe(self);
        let lost = if what.is_empty() {
            "skipped the chunk (the index data after it does not say what it held)".to_string()
        } else {
            format!("skipped the chunk, which held {what}")
        };
        let reason = reason_of(e);
        let reason = if reason.contains(&format!("at byte {offset}")) {
            reason
        } else {
            format!("chunk at byte {offset}: {reason}")
        };
        Error::log(&self.path, format!("{reason}; {lost}"))
    }

    /// The index data records right after a chunk (scanned bags): what the chunk held, and
    /// where the record after them starts.
    fn index_data_after(&mut self, mut offset: u64, end: u64) -> (ChunkSummary, u64) {
        let mut summary = ChunkSummary::default();
        while offset < end {
            let Ok((record, next)) = self.read_record_with_end(offset) else {
                break;
            };
            if record.fields.op().ok() != Some(OP_INDEX_DATA) {
                break;
            }
            let (Ok(conn), Ok(count)) = (record.fields.u32("conn"), record.fields.u32("count"))
            else {
                break;
            };
            *summary.counts.entry(conn).or_default() += u64::from(count);
            // ver 1: count entries of (u32 sec, u32 nsec, u32 offset).
            for entry in record.data.chunks_exact(12) {
                let sec = u32::from_le_bytes([entry[0], entry[1], entry[2], entry[3]]) as u64;
                let nsec = u32::from_le_bytes([entry[4], entry[5], entry[6], entry[7]]) as u64;
                let t = sec * 1_000_000_000 + nsec;
                summary.times = Some(match summary.times {
                    None => (t, t),
                    Some((a, b)) => (a.min(t), b.max(t)),
                });
            }
            offset = next;
        }
        (summary, offset)
    }
}

/// The topic, schema and metadata of a connection record.
fn connection_channel(
    fields: &Fields,
    data: &[u8],
) -> std::result::Result<(u32, SourceChannel), String> {
    let conn = fields.u32("conn")?;
    let topic = fields.string("topic")?;
    let id = u16::try_from(conn)
        .map_err(|_| format!("connection id {conn} does not fit a 16-bit MCAP channel id"))?;
    let header = Fields::parse(data).map_err(|r| format!("connection header: {r}"))?;
    let mut metadata = BTreeMap::new();
    let mut msg_type = None;
    let mut definition = None;
    for (name, value) in header.0 {
        match name.as_str() {
            "type" => msg_type = Some(String::from_utf8_lossy(&value).into_owned()),
            "message_definition" => definition = Some(value),
            _ => {
                metadata.insert(name, String::from_utf8_lossy(&value).into_owned());
            }
        }
    }
    let msg_type = msg_type.ok_or_else(|| format!("connection {conn} on {topic} has no 'type'"))?;
    let schema = definition.map(|data| SourceSchema {
        name: msg_type,
        encoding: "ros1msg".into(),
        data,
    });
    Ok((
        conn,
        SourceChannel {
            id,
            topic,
            message_encoding: "ros1".into(),
            schema,
            metadata,
        },
    ))
}

/// The records of an uncompressed chunk: `(offset in chunk, header fields, data)` or the offset
/// and reason where they stop making sense.
struct ChunkRecords<'a> {
    data: &'a [u8],
    pos: usize,
    failed: bool,
}

impl<'a> ChunkRecords<'a> {
    fn new(data: &'a [u8]) -> Self {
        ChunkRecords {
            data,
            pos: 0,
            failed: false,
        }
    }

    fn take(&mut self, n: usize, what: &str) -> std::result::Result<&'a [u8], String> {
        let rest = self.data.get(self.pos..).unwrap_or_default();
        if n > rest.len() {
            return Err(format!(
                "{what} claims {n} bytes, {} left in the chunk",
                rest.len()
            ));
        }
        self.pos += n;
        Ok(&rest[..n])
    }

    fn take_len(&mut self, what: &str) -> std::result::Result<usize, String> {
        let b = self.take(4, what)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
    }
}

impl<'a> Iterator for ChunkRecords<'a> {
    type Item = std::result::Result<(usize, Fields, &'a [u8]), (usize, String)>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed || self.pos >= self.data.len() {
            return None;
        }
        let start = self.pos;
        let mut parse = || {
            let header_len = self.take_len("record header length")?;
            let header = self.take(header_len, "record header")?;
            let fields = Fields::parse(header)?;
            let data_len = self.take_len("record data length")?;
            let data = self.take(data_len, "record data")?;
            Ok((start, fields, data))
        };
        let item = parse().map_err(|r| (start, r));
        self.failed = item.is_err();
        Some(item)
    }
}

/// A message waiting in the time merge of overlapping chunks.
struct Pending {
    time_ns: u64,
    /// Chunk order, then file order in the chunk: equal times come out as the bag has them.
    order: (usize, usize),
    channel: u16,
    data: Vec<u8>,
}

impl PartialEq for Pending {
    fn eq(&self, other: &Self) -> bool {
        (self.time_ns, self.order) == (other.time_ns, other.order)
    }
}
impl Eq for Pending {}
impl PartialOrd for Pending {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Pending {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        (self.time_ns, self.order).cmp(&(other.time_ns, other.order))
    }
}

/// Messages of an indexed bag in log-time order.
struct IndexedMessages<'a> {
    bag: &'a mut Ros1Bag,
    chunks: Vec<ChunkInfo>,
    next_chunk: usize,
    pending: BinaryHeap<Reverse<Pending>>,
    sequences: HashMap<u16, u32>,
    done: bool,
}

impl IndexedMessages<'_> {
    /// Reads chunk `index` into the merge; damage leaves the merge as it was.
    fn load_chunk(&mut self, index: usize) -> Result<()> {
        let chunk = &self.chunks[index];
        let messages = self.bag.read_chunk_messages(chunk.offset)?;
        let mut loaded = Vec::with_capacity(messages.len());
        // The index is checked against what the chunk holds, so damage that still decompresses
        // (or an index of another file) is found instead of silently losing messages.
        let mut counts: BTreeMap<u32, u32> = BTreeMap::new();
        let conn_of: HashMap<u16, u32> = self
            .bag
            .channel_of_conn
            .iter()
            .map(|(&c, &i)| (self.bag.channels[i].id, c))
            .collect();
        for (i, (time_ns, channel, data)) in messages.into_iter().enumerate() {
            if time_ns < chunk.start_ns || time_ns > chunk.end_ns {
                return Err(self.bag.err(
                    chunk.offset,
                    format!(
                        "chunk holds a message at {time_ns} ns, outside the index's {}..{} ns",
                        chunk.start_ns, chunk.end_ns
                    ),
                ));
            }
            *counts
                .entry(conn_of.get(&channel).copied().unwrap_or_default())
                .or_default() += 1;
            loaded.push(Reverse(Pending {
                time_ns,
                order: (index, i),
                channel,
                data,
            }));
        }
        let expected: BTreeMap<u32, u32> = chunk
            .counts
            .iter()
            .filter(|(_, &n)| n > 0)
            .map(|(&c, &n)| (c, n))
            .collect();
        if counts != expected {
            return Err(self.bag.err(
                chunk.offset,
                format!(
                    "chunk holds messages per connection {counts:?}, the index says {expected:?}"
                ),
            ));
        }
        self.pending.extend(loaded);
        Ok(())
    }
}

impl Iterator for IndexedMessages<'_> {
    type Item = Result<SourceMessage<'static>>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        // Load every chunk that may hold a message earlier than the earliest one waiting.
        while self.next_chunk < self.chunks.len()
            && self
                .pending
                .peek()
                .is_none_or(|Reverse(p)| self.chunks[self.next_chunk].start_ns <= p.time_ns)
        {
            let index = self.next_chunk;
            self.next_chunk += 1;
            if let Err(e) = self.load_chunk(index) {
                if !self.bag.recover {
                    self.done = true;
                    return Some(Err(e));
                }
                // Go on with the next chunk; what this one held is known from the index.
                let chunk = &self.chunks[index];
                let summary = ChunkSummary {
                    counts: chunk
                        .counts
                        .iter()
                        .map(|(&c, &n)| (c, u64::from(n)))
                        .collect(),
                    times: Some((chunk.start_ns, chunk.end_ns)),
                };
                return Some(Err(self.bag.lost_chunk(chunk.offset, &e, &summary)));
            }
        }
        let Reverse(p) = self.pending.pop()?;
        let sequence = self.sequences.entry(p.channel).or_default();
        let message = SourceMessage {
            channel_id: p.channel,
            sequence: *sequence,
            log_time_ns: p.time_ns,
            publish_time_ns: p.time_ns,
            data: Cow::Owned(p.data),
        };
        *sequence = sequence.wrapping_add(1);
        Some(Ok(message))
    }
}

/// Messages of a bag without index, in file order.
struct ScannedMessages<'a> {
    bag: &'a mut Ros1Bag,
    /// The runs after the current one.
    runs: std::vec::IntoIter<ScanRun>,
    offset: u64,
    end: u64,
    damage: Option<ScanDamage>,
    batch: std::vec::IntoIter<(u64, u16, Vec<u8>)>,
    sequences: HashMap<u16, u32>,
    done: bool,
}

impl ScannedMessages<'_> {
    /// The messages of the next top-level record that has any.
    fn next_batch(&mut self) -> Result<bool> {
        while self.offset < self.end {
            let offset = self.offset;
            let (record, end) = match self.bag.read_record_with_end(offset) {
                Ok(read) => read,
                Err(e) => {
                    // Out of step (the file changed since the scan): nothing more reads.
                    self.offset = self.end;
                    return Err(e);
                }
            };
            self.offset = end;
            let op = record.fields.op().map_err(|r| self.bag.err(offset, r))?;
            let batch = match op {
                OP_CHUNK => match self.bag.chunk_messages(&record) {
                    Ok(batch) => batch,
                    Err(e) if self.bag.recover => {
                        // Go on after the chunk and its index data, which say what it held.
                        let (summary, next) = self.bag.index_data_after(end, self.end);
                        self.offset = next;
                        return Err(self.bag.lost_chunk(offset, &e, &summary));
                    }
                    Err(e) => return Err(e),
                },
                OP_MESSAGE_DATA => {
                    let (time_ns, channel) = self
                        .bag
                        .message_header(&record.fields)
                        .map_err(|r| self.bag.err(offset, r))?;
                    vec![(time_ns, channel, record.data)]
                }
                _ => continue,
            };
            if !batch.is_empty() {
                self.batch = batch.into_iter();
                return Ok(true);
            }
        }
        Ok(false)
    }
}

impl Iterator for ScannedMessages<'_> {
    type Item = Result<SourceMessage<'static>>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        loop {
            if let Some((time_ns, channel, data)) = self.batch.next() {
                let sequence = self.sequences.entry(channel).or_default();
                let message = SourceMessage {
                    channel_id: channel,
                    sequence: *sequence,
                    log_time_ns: time_ns,
                    publish_time_ns: time_ns,
                    data: Cow::Owned(data),
                };
                *sequence = sequence.wrapping_add(1);
                return Some(Ok(message));
            }
            match self.next_batch() {
                Ok(true) => continue,
                Ok(false) => {
                    let (damage, end) = (self.damage.take(), self.end);
                    match self.runs.next() {
                        // With --recover, the next run after the damage.
                        Some(run) if self.bag.recover || damage.is_none() => {
                            self.offset = run.start;
                            self.end = run.end;
                            self.damage = run.damage;
                        }
                        _ => self.done = true,
                    }
                    match damage {
                        Some(damage) => {
                            let mut text =
                                damage.describe(end, self.bag.file_len, self.bag.recover);
                            if let (Some(next), true) = (damage.resume, self.bag.recover) {
                                // A chunk whose record was damaged: its index data may follow.
                                let (summary, _) = self.bag.index_data_after(next, self.end);
                                let what = summary.describe(self.bag);
                                if !what.is_empty() {
                                    text.push_str(&format!(
                                        "; the index records there say the chunk skipped held \
                                         {what}"
                                    ));
                                }
                            }
                            return Some(Err(Error::log(&self.bag.path, text)));
                        }
                        None if self.done => return None,
                        None => continue,
                    }
                }
                Err(e) => {
                    // With --recover a damaged chunk is passed over (`next_batch` went past it).
                    self.done = !self.bag.recover;
                    return Some(Err(e));
                }
            }
        }
    }
}

impl MessageSource for Ros1Bag {
    fn channels(&self) -> &[SourceChannel] {
        &self.channels
    }

    fn profile(&self) -> &str {
        "ros1"
    }

    fn messages(&mut self) -> Box<dyn Iterator<Item = Result<SourceMessage<'static>>> + '_> {
        match &self.plan {
            Plan::Indexed(chunks) => {
                let chunks = chunks.clone();
                Box::new(IndexedMessages {
                    bag: self,
                    chunks,
                    next_chunk: 0,
                    pending: BinaryHeap::new(),
                    sequences: HashMap::new(),
                    done: false,
                })
            }
            Plan::Scan(runs) => {
                let runs = runs.clone();
                Box::new(ScannedMessages {
                    bag: self,
                    runs: runs.into_iter(),
                    offset: 0,
                    end: 0,
                    damage: None,
                    batch: Vec::new().into_iter(),
                    sequences: HashMap::new(),
                    done: false,
                })
            }
        }
    }

    fn warnings(&self) -> Vec<String> {
        self.warnings.clone()
    }

    fn set_recover(&mut self, recover: bool) {
        self.recover = recover;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn field(name: &str, value: &[u8]) -> Vec<u8> {
        let mut out = ((name.len() + 1 + value.len()) as u32)
            .to_le_bytes()
            .to_vec();
        out.extend_from_slice(name.as_bytes());
        out.push(b'=');
        out.extend_from_slice(value);
        out
    }

    fn record(fields: &[Vec<u8>], data: &[u8]) -> Vec<u8> {
        let header: Vec<u8> = fields.concat();
        let mut out = (header.len() as u32).to_le_bytes().to_vec();
        out.extend_from_slice(&header);
        out.extend_from_slice(&(data.len() as u32).to_le_bytes());
        out.extend_from_slice(data);
        out
    }

    fn time(sec: u32, nsec: u32) -> Vec<u8> {
        [sec.to_le_bytes(), nsec.to_le_bytes()].concat()
    }

    /// An unclosed recording as rosbag's C++ writer leaves it: index_pos 0, a chunk whose
    /// header was never filled in (empty), then loose connection and message records.
    fn unclosed_bag() -> Vec<u8> {
        let mut bag = MAGIC.to_vec();
        let mut header = record(
            &[
                field("op", &[OP_BAG_HEADER]),
                field("index_pos", &0u64.to_le_bytes()),
                field("conn_count", &0u32.to_le_bytes()),
                field("chunk_count", &0u32.to_le_bytes()),
            ],
            &[],
        );
        let pad = 4096 - header.len();
        header.truncate(header.len() - 4);
        header.extend_from_slice(&(pad as u32).to_le_bytes());
        header.extend(std::iter::repeat_n(b' ', pad));
        bag.extend(header);
        bag.extend(record(
            &[
                field("op", &[OP_CHUNK]),
                field("compression", b"none"),
                field("size", &0u32.to_le_bytes()),
            ],
            &[],
        ));
        let conn_header = [
            field("topic", b"/chatter"),
            field("type", b"std_msgs/String"),
            field("md5sum", b"992ce8a1687cec8c8bd883ec73ca41d1"),
            field("message_definition", b"string data\n"),
            field("callerid", b"/talker"),
        ]
        .concat();
        bag.extend(record(
            &[
                field("op", &[OP_CONNECTION]),
                field("conn", &7u32.to_le_bytes()),
                field("topic", b"/chatter"),
            ],
            &conn_header,
        ));
        for i in 0..3u32 {
            let msg = [5u32.to_le_bytes().to_vec(), format!("hi {i}!").into_bytes()].concat();
            bag.extend(record(
                &[
                    field("op", &[OP_MESSAGE_DATA]),
                    field("conn", &7u32.to_le_bytes()),
                    field("time", &time(100 + i, 5)),
                ],
                &msg,
            ));
        }
        bag
    }

    #[test]
    fn loose_records_of_an_unclosed_recording_are_read() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("unclosed.bag");
        std::fs::write(&path, unclosed_bag()).unwrap();
        let mut bag = Ros1Bag::open(&path).unwrap();
        assert!(bag.warnings()[0].contains("no index"));
        let channel = &bag.channels()[0];
        assert_eq!((channel.id, channel.topic.as_str()), (7, "/chatter"));
        assert_eq!(channel.schema.as_ref().unwrap().data, b"string data\n");
        assert_eq!(channel.metadata["callerid"], "/talker");
        let messages: Vec<_> = bag.messages().map(|m| m.unwrap()).collect();
        assert_eq!(messages.len(), 3);
        assert_eq!(messages[2].log_time_ns, 102_000_000_005);
        assert_eq!(messages[2].sequence, 2);
        assert_eq!(&messages[1].data[4..], b"hi 1!");
    }

    #[test]
    fn malformed_headers_are_reasons_not_panics() {
        assert!(Fields::parse(&[1, 0]).unwrap_err().contains("cut short"));
        assert!(Fields::parse(&[9, 0, 0, 0, b'a'])
            .unwrap_err()
            .contains("9 bytes"));
        assert!(Fields::parse(&[3, 0, 0, 0, b'a', b'b', b'c'])
            .unwrap_err()
            .contains("'='"));
        let f = Fields::parse(&field("op", &[2, 3])).unwrap();
        assert!(f.op().unwrap_err().contains("expected 1"));
        assert!(f.u32("conn").unwrap_err().contains("no 'conn'"));
        let mut records = ChunkRecords::new(&[200, 0, 0, 0, 1, 2]);
        let (at, reason) = records.next().unwrap().unwrap_err();
        assert_eq!(at, 0);
        assert!(reason.contains("claims 200 bytes"), "{reason}");
        assert!(records.next().is_none());
    }
}
