//! The internal record iterator every reading path shares: MCAP files read record by record
//! (one chunk in memory at a time, chunk CRCs and the data section CRC checked), and bag
//! [`MessageSource`]s presented as the same records.
//!
//! Records come in `Group`s: all the records of one chunk, or one record outside chunks. A
//! group is the unit of memory (a chunk is decompressed whole, its CRC checked before any of its
//! records is used) and of chunk-level access.

use crate::storage::{self, InputFile};
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver};

use super::records::{self, op, op_name, Rec};
use super::MessageSource;
use crate::{Error, Result};

/// The MCAP magic bytes.
pub(crate) const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// The largest record or decompressed chunk dce loads (1 GiB): a bound on memory whatever a
/// damaged or crafted length claims.
pub(crate) const MAX_RECORD_BYTES: u64 = 1 << 30;

/// Messages per pseudo-chunk where a log has no chunks (bags, unchunked MCAP).
pub(crate) const MESSAGES_PER_PSEUDO_CHUNK: u32 = 64;

/// Where a group came from.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum GroupKind {
    /// A chunk record: its number (from 0 in file order), byte offset and message time range.
    Chunk {
        index: usize,
        offset: u64,
        start_ns: u64,
        end_ns: u64,
    },
    /// A record outside chunks, at this byte offset (for bags: the message ordinal).
    TopLevel { offset: u64 },
}

/// The records of one chunk, or one record outside chunks.
#[derive(Debug)]
pub(crate) struct Group {
    pub kind: GroupKind,
    pub records: Vec<Rec>,
}

/// Reads an MCAP file's data section group by group.
pub(crate) struct McapReader {
    path: PathBuf,
    file: BufReader<InputFile>,
    file_len: u64,
    pos: u64,
    chunks_seen: usize,
    recover: bool,
    want_attachments: bool,
    data_crc: Option<crc32fast::Hasher>,
    lost: Vec<String>,
    done: bool,
    /// The summary's chunk index (start offset, length, log time range), read when `recover`
    /// first needs to resync: `None` until then, `Some(empty)` when the file has none.
    chunk_index: Option<Vec<ChunkIndexEntry>>,
    /// Where a resync may start looking after the record read before the current one: past a
    /// chunk's records (so that a record inside an uncompressed chunk is never read twice),
    /// else just past its header.
    scan_floor: Option<u64>,
}

/// A chunk as the summary's chunk index lists it.
#[derive(Debug, Clone, Copy)]
struct ChunkIndexEntry {
    start_ns: u64,
    end_ns: u64,
    offset: u64,
}

fn io_err(path: &Path, e: std::io::Error) -> Error {
    Error::io(path, e)
}

/// Opens `path` and checks the magic bytes. Shared by [`McapReader::new`] and `Log::open`.
pub(crate) fn open_mcap(path: &Path) -> Result<(BufReader<InputFile>, u64)> {
    let file = storage::open(path).map_err(|e| io_err(path, e))?;
    let file_len = file.len().map_err(|e| io_err(path, e))?;
    let mut file = BufReader::with_capacity(1 << 16, file);
    if file_len < MAGIC.len() as u64 {
        return Err(Error::log(
            path,
            format!(
                "not an MCAP file: it is {file_len} bytes long, shorter than the 8 magic bytes"
            ),
        ));
    }
    let mut magic = [0u8; 8];
    file.read_exact(&mut magic).map_err(|e| io_err(path, e))?;
    if &magic != MAGIC {
        return Err(Error::log(
            path,
            "not an MCAP file: bad magic bytes at offset 0 (expected \\x89MCAP0\\r\\n; a ROS 1 bag \
             starts with #ROSBAG, a ROS 2 bag is a folder with metadata.yaml)",
        ));
    }
    Ok((file, file_len))
}

impl McapReader {
    /// Reads from the start of the data section, checking the data section CRC at its end.
    pub fn new(path: &Path, recover: bool, want_attachments: bool) -> Result<Self> {
        let (file, file_len) = open_mcap(path)?;
        let mut data_crc = crc32fast::Hasher::new();
        data_crc.update(MAGIC);
        Ok(McapReader {
            path: path.to_path_buf(),
            file,
            file_len,
            pos: MAGIC.len() as u64,
            chunks_seen: 0,
            recover,
            want_attachments,
            data_crc: Some(data_crc),
            lost: Vec::new(),
            done: false,
            chunk_index: None,
            scan_floor: None,
        })
    }

    /// Reads from a record boundary found before (chunk-level access): no data CRC check.
    pub fn at(path: &Path, offset: u64, chunk_index: usize, recover: bool) -> Result<Self> {
        let (mut file, file_len) = open_mcap(path)?;
        file.seek(SeekFrom::Start(offset))
            .map_err(|e| io_err(path, e))?;
        Ok(McapReader {
            path: path.to_path_buf(),
            file,
            file_len,
            pos: offset,
            chunks_seen: chunk_index,
            recover,
            want_attachments: false,
            data_crc: None,
            lost: Vec::new(),
            done: false,
            chunk_index: None,
            scan_floor: None,
        })
    }

    /// What `recover` went past, in words.
    pub fn take_lost(&mut self) -> Vec<String> {
        if !self.lost.is_empty() {
            // The data section CRC cannot be checked past damage (it would only repeat it).
            self.data_crc = None;
        }
        std::mem::take(&mut self.lost)
    }

    /// Damage: an error, or with `recover` a note in `lost` (then `Ok`).
    fn damage(&mut self, what: String, fatal: bool) -> Result<()> {
        if self.recover {
            self.lost.push(what);
            if fatal {
                self.done = true;
            }
            Ok(())
        } else {
            self.done = true;
            Err(Error::log(
                &self.path,
                format!("{what}; pass --recover to keep what can be read"),
            ))
        }
    }

    /// With `recover`, after damage at `damaged_at` that leaves reading out of step (a record
    /// length that is wrong): goes on at the next chunk the summary's chunk index lists, else at
    /// the next offset that holds a whole, valid record (a chunk whose CRC verifies, the data end
    /// record, or a run of records that parse), and notes what was skipped. `Ok(None)` always:
    /// the caller reads on from the new position (or stops when nothing was found).
    fn resync(&mut self, damaged_at: u64, from: u64, what: String) -> Result<Option<Group>> {
        let from_index = self.next_indexed_chunk(from)?;
        let found = match from_index {
            Some(at) => Some(at),
            None => self.scan_for_record(from)?,
        };
        let Some(next) = found else {
            self.lost.push(format!(
                "{what}; no whole record after it, so everything after byte {damaged_at} was lost"
            ));
            self.done = true;
            return Ok(None);
        };
        let mut note = if next >= damaged_at {
            format!(
                "{what}; skipped bytes {damaged_at}..{next} ({} bytes) and went on at byte {next}",
                next - damaged_at
            )
        } else {
            // The record before the damage was too long and swallowed this one.
            format!(
                "{what}; went back to the whole record at byte {next}, which the record before \
                 the damage had taken in"
            )
        };
        if from_index.is_some() {
            note.push_str(" (the next chunk in the summary's chunk index)");
        }
        let skipped: Vec<ChunkIndexEntry> = self
            .chunk_index
            .iter()
            .flatten()
            .filter(|c| c.offset >= damaged_at && c.offset < next)
            .copied()
            .collect();
        if !skipped.is_empty() {
            let start = skipped.iter().map(|c| c.start_ns).min().unwrap_or(0);
            let end = skipped.iter().map(|c| c.end_ns).max().unwrap_or(0);
            note.push_str(&format!(
                "; lost {} chunk(s) of log time {start} to {end} ns",
                skipped.len()
            ));
        }
        self.lost.push(note);
        self.file
            .seek(SeekFrom::Start(next))
            .map_err(|e| io_err(&self.path, e))?;
        self.pos = next;
        // The data section CRC cannot be checked past damage.
        self.data_crc = None;
        Ok(None)
    }

    /// The offset of the first chunk at or after `from` that the summary's chunk index lists
    /// and that starts with a chunk record header there.
    fn next_indexed_chunk(&mut self, from: u64) -> Result<Option<u64>> {
        if self.chunk_index.is_none() {
            self.chunk_index =
                Some(read_chunk_index(&self.path, self.file_len).unwrap_or_default());
        }
        let mut offsets: Vec<u64> = self
            .chunk_index
            .iter()
            .flatten()
            .map(|c| c.offset)
            .filter(|&o| o >= from)
            .collect();
        offsets.sort_unstable();
        let mut f = storage::open(&self.path).map_err(|e| io_err(&self.path, e))?;
        for at in offsets {
            if let Some((op::CHUNK, len)) = read_header_at(&mut f, at) {
                if len <= self.file_len - at - 9 {
                    return Ok(Some(at));
                }
            }
        }
        Ok(None)
    }

    /// The first offset at or after `from` holding a whole, valid record: see [`Self::resync`].
    fn scan_for_record(&self, from: u64) -> Result<Option<u64>> {
        const WINDOW: u64 = 1 << 20;
        let mut f = storage::open(&self.path).map_err(|e| io_err(&self.path, e))?;
        let mut start = from;
        let mut buf = Vec::new();
        while start + 9 <= self.file_len {
            let n = WINDOW.min(self.file_len - start);
            buf.resize(n as usize, 0);
            f.seek(SeekFrom::Start(start))
                .and_then(|_| f.read_exact(&mut buf))
                .map_err(|e| io_err(&self.path, e))?;
            for (i, &opcode) in buf.iter().enumerate() {
                let at = start + i as u64;
                let candidate = matches!(
                    opcode,
                    op::CHUNK
                        | op::DATA_END
                        | op::SCHEMA
                        | op::CHANNEL
                        | op::MESSAGE
                        | op::METADATA
                );
                if candidate && valid_record_at(&mut f, at, self.file_len, 4) {
                    return Ok(Some(at));
                }
            }
            start += n;
        }
        Ok(None)
    }

    fn read_exact_hashed(&mut self, buf: &mut [u8]) -> Result<()> {
        self.file
            .read_exact(buf)
            .map_err(|e| io_err(&self.path, e))?;
        if let Some(h) = self.data_crc.as_mut() {
            h.update(buf);
        }
        self.pos += buf.len() as u64;
        Ok(())
    }

    /// Passes over `len` bytes (hashing them when the data CRC is checked).
    fn skip_hashed(&mut self, len: u64) -> Result<()> {
        if self.data_crc.is_none() {
            self.file
                .seek_relative(len as i64)
                .map_err(|e| io_err(&self.path, e))?;
            self.pos += len;
            return Ok(());
        }
        let mut left = len;
        let mut buf = vec![0u8; 1 << 16];
        while left > 0 {
            let n = left.min(buf.len() as u64) as usize;
            self.read_exact_hashed(&mut buf[..n])?;
            left -= n as u64;
        }
        Ok(())
    }

    fn read_body(&mut self, len: u64) -> Result<Vec<u8>> {
        // `len` was checked against the bytes left in the file and MAX_RECORD_BYTES.
        let mut body = vec![0u8; len as usize];
        self.read_exact_hashed(&mut body)?;
        Ok(body)
    }

    /// The next group, `None` at the end of the data section.
    pub fn next_group(&mut self) -> Option<Result<Group>> {
        loop {
            if self.done {
                return None;
            }
            match self.step() {
                Ok(Some(g)) => return Some(Ok(g)),
                Ok(None) => continue,
                Err(e) => return Some(Err(e)),
            }
        }
    }

    /// Reads one top-level record: `Ok(None)` when it yields nothing to the caller.
    fn step(&mut self) -> Result<Option<Group>> {
        let offset = self.pos;
        let left = self.file_len - self.pos;
        if left < 9 {
            let what = if left == 0 {
                format!(
                    "the file ends at byte {offset} without a data end record: it is truncated \
                     (was the recorder stopped abruptly?); everything before byte {offset} was read"
                )
            } else {
                format!("the file is truncated {left} bytes into a record header at byte {offset}")
            };
            self.damage(what, true)?;
            return Ok(None);
        }
        let mut head = [0u8; 9];
        self.file
            .read_exact(&mut head)
            .map_err(|e| io_err(&self.path, e))?;
        self.pos += 9;
        let floor = self.scan_floor.replace(offset + 9);
        let opcode = head[0];
        // The data section CRC covers every byte before the data end record.
        if opcode != op::DATA_END {
            if let Some(h) = self.data_crc.as_mut() {
                h.update(&head);
            }
        }
        let mut l = [0u8; 8];
        l.copy_from_slice(&head[1..]);
        let len = u64::from_le_bytes(l);
        let left = self.file_len - self.pos;
        if len > left {
            let what = format!(
                "{} record at byte {offset} claims {len} bytes but the file has only {left} more: \
                 the file is truncated or the record length is damaged",
                op_name(opcode)
            );
            if self.recover {
                return self.resync(offset, offset + 1, what);
            }
            self.damage(what, true)?;
            return Ok(None);
        }
        if self.recover && !matches!(opcode, 0x01..=0x0F | 0x80..=0xFF) {
            // Reserved opcodes do not occur in files written to the specification: reading
            // is out of step, after a record whose length field is wrong.
            let what = format!(
                "byte {offset} holds no record (opcode 0x{opcode:02x}): the length of the record \
                 before it is damaged"
            );
            // The record before may have swallowed whole records: look again from its start.
            let from = floor.unwrap_or(offset + 1).min(offset + 1);
            return self.resync(offset, from, what);
        }
        let big = len > MAX_RECORD_BYTES;
        match opcode {
            op::DATA_END => {
                let computed = self.data_crc.take().map(|h| h.finalize());
                let body = self.read_body(len.min(64))?;
                self.done = true;
                if let (Some(computed), Ok(stored)) = (
                    computed,
                    records::Cursor::new(&body, "data end").u32("data_section_crc"),
                ) {
                    if stored != 0 && stored != computed && self.lost.is_empty() {
                        self.damage(
                            format!(
                                "data section CRC mismatch (stored {stored:08x}, computed {computed:08x}): \
                                 a record outside chunks is damaged"
                            ),
                            true,
                        )?;
                    }
                }
                Ok(None)
            }
            op::FOOTER => {
                // A footer with no data end record before it: the data section is over.
                self.done = true;
                Ok(None)
            }
            op::CHUNK => {
                let index = self.chunks_seen;
                self.chunks_seen += 1;
                if big {
                    self.damage(format!("chunk {index} at byte {offset} claims {len} bytes, more than dce reads (1 GiB)"), false)?;
                    self.skip_hashed(len)?;
                    return Ok(None);
                }
                let body = self.read_body(len)?;
                if let Ok((h, recs)) = records::parse_chunk(&body) {
                    let used =
                        8 + 8 + 8 + 4 + 4 + h.compression.len() as u64 + 8 + recs.len() as u64;
                    self.scan_floor = Some(offset + 9 + used);
                }
                match read_chunk(&body, self.recover) {
                    Ok((start_ns, end_ns, records, notes)) => {
                        for note in notes {
                            self.lost.push(format!(
                                "chunk {index} at byte {offset} (log time {start_ns} to {end_ns} ns): {note}"
                            ));
                        }
                        Ok(Some(Group {
                            kind: GroupKind::Chunk {
                                index,
                                offset,
                                start_ns,
                                end_ns,
                            },
                            records,
                        }))
                    }
                    Err(reason) => {
                        let times = records::parse_chunk(&body)
                            .map(|(h, _)| {
                                format!(
                                    " (log time {} to {} ns)",
                                    h.message_start_time, h.message_end_time
                                )
                            })
                            .unwrap_or_default();
                        self.damage(
                            format!("chunk {index} at byte {offset}{times}: {reason}"),
                            false,
                        )?;
                        Ok(None)
                    }
                }
            }
            op::ATTACHMENT if !self.want_attachments => {
                self.skip_hashed(len)?;
                Ok(None)
            }
            op::HEADER
            | op::SCHEMA
            | op::CHANNEL
            | op::MESSAGE
            | op::ATTACHMENT
            | op::METADATA
            | 0x80..=0xff => {
                if big {
                    self.damage(
                        format!("{} record at byte {offset} claims {len} bytes, more than dce reads (1 GiB)", op_name(opcode)),
                        false,
                    )?;
                    self.skip_hashed(len)?;
                    return Ok(None);
                }
                let body = self.read_body(len)?;
                match records::parse(opcode, &body, false) {
                    Ok(Some(rec)) => Ok(Some(Group {
                        kind: GroupKind::TopLevel { offset },
                        records: vec![rec],
                    })),
                    Ok(None) => Ok(None),
                    Err(reason) => {
                        self.damage(
                            format!("{} record at byte {offset}: {reason}", op_name(opcode)),
                            false,
                        )?;
                        Ok(None)
                    }
                }
            }
            _ => {
                // Indexes and summary records that some writers put in the data section; dce
                // writes its own. Unknown reserved opcodes are skipped as the spec asks.
                self.skip_hashed(len)?;
                Ok(None)
            }
        }
    }
}

/// What one chunk holds: its log time range, records, and (with `recover`) what was lost
/// inside it.
type ChunkContents = (u64, u64, Vec<Rec>, Vec<String>);

/// Decompresses a chunk body, checks its CRC and parses its records. With `recover`, a record
/// whose length or fields are damaged is passed over (reading goes on at the next record that
/// parses through to the end of the chunk) and noted instead of failing the whole chunk.
fn read_chunk(body: &[u8], recover: bool) -> std::result::Result<ChunkContents, String> {
    let (header, compressed) = records::parse_chunk(body)?;
    if header.uncompressed_size > MAX_RECORD_BYTES {
        return Err(format!(
            "claims {} uncompressed bytes, more than dce reads (1 GiB)",
            header.uncompressed_size
        ));
    }
    let size = header.uncompressed_size as usize;
    let decompressed: std::borrow::Cow<[u8]> = match header.compression.as_str() {
        "" => std::borrow::Cow::Borrowed(compressed),
        "zstd" => {
            let dec = zstd::stream::read::Decoder::with_buffer(compressed)
                .map_err(|e| format!("zstd: {e}"))?;
            std::borrow::Cow::Owned(
                read_limited(dec, size).map_err(|e| format!("bad zstd data: {e}"))?,
            )
        }
        "lz4" => {
            let dec = lz4::Decoder::new(compressed).map_err(|e| format!("lz4: {e}"))?;
            std::borrow::Cow::Owned(
                read_limited(dec, size).map_err(|e| format!("bad lz4 data: {e}"))?,
            )
        }
        other => return Err(format!("unsupported chunk compression {other:?}")),
    };
    if decompressed.len() != size {
        return Err(format!(
            "decompresses to {} bytes, the chunk header says {size}",
            decompressed.len()
        ));
    }
    if header.uncompressed_crc != 0 {
        let computed = crc32fast::hash(&decompressed);
        if computed != header.uncompressed_crc {
            return Err(format!(
                "chunk CRC mismatch (stored {:08x}, computed {computed:08x})",
                header.uncompressed_crc
            ));
        }
    }
    let mut out = Vec::new();
    let mut notes = Vec::new();
    let mut pos = 0usize;
    while pos < decompressed.len() {
        let (raw, stopped) = match records::split_records(&decompressed[pos..]) {
            Ok(raw) => (raw, None),
            Err(reason) if recover => {
                let (raw, bad_at) = records::split_records_prefix(&decompressed[pos..]);
                (raw, Some((pos + bad_at, reason)))
            }
            Err(reason) => return Err(reason),
        };
        for (opcode, at, rec_body) in raw {
            match opcode {
                op::SCHEMA | op::CHANNEL | op::MESSAGE | 0x80..=0xff => {
                    match records::parse(opcode, rec_body, true) {
                        Ok(Some(r)) => out.push(r),
                        Ok(None) => {}
                        Err(e) if recover => {
                            // A record that is whole but whose fields are not: only it is lost.
                            notes.push(format!(
                                "{} record at byte {} of its records: {e}; dropped it",
                                op_name(opcode),
                                pos + at
                            ));
                        }
                        Err(e) => return Err(format!("at byte {} of its records: {e}", pos + at)),
                    }
                }
                _ => {}
            }
        }
        let Some((bad_at, reason)) = stopped else {
            break;
        };
        // Reading is out of step from `bad_at`: go on at the first later offset from which
        // the records run whole to the end of the chunk.
        let next = (bad_at + 1..decompressed.len()).find(|&p| resumes_at(&decompressed[p..]));
        match next {
            Some(next) => {
                notes.push(format!(
                    "{reason}: skipped bytes {bad_at}..{next} of its records ({} bytes), went on \
                     at the next whole record",
                    next - bad_at
                ));
                pos = next;
            }
            None => {
                notes.push(format!(
                    "{reason}: lost the last {} bytes of its records",
                    decompressed.len() - bad_at
                ));
                break;
            }
        }
    }
    Ok((
        header.message_start_time,
        header.message_end_time,
        out,
        notes,
    ))
}

/// Whether `buf` starts a run of records that ends exactly at its end, the first a schema,
/// channel or message record whose fields parse: a place to resume inside a damaged chunk.
fn resumes_at(buf: &[u8]) -> bool {
    let Some(&opcode) = buf.first() else {
        return false;
    };
    if !matches!(opcode, op::SCHEMA | op::CHANNEL | op::MESSAGE) {
        return false;
    }
    match records::split_records(buf) {
        Ok(raw) => raw
            .first()
            .is_some_and(|(o, _, body)| matches!(records::parse(*o, body, true), Ok(Some(_)))),
        Err(_) => false,
    }
}

/// The opcode and length of the record header at `at`, if 9 bytes are there.
fn read_header_at(f: &mut InputFile, at: u64) -> Option<(u8, u64)> {
    let mut head = [0u8; 9];
    f.seek(SeekFrom::Start(at)).ok()?;
    f.read_exact(&mut head).ok()?;
    let mut l = [0u8; 8];
    l.copy_from_slice(&head[1..]);
    Some((head[0], u64::from_le_bytes(l)))
}

fn read_at(f: &mut InputFile, at: u64, len: u64) -> Option<Vec<u8>> {
    let mut buf = vec![0u8; usize::try_from(len).ok()?];
    f.seek(SeekFrom::Start(at)).ok()?;
    f.read_exact(&mut buf).ok()?;
    Some(buf)
}

/// Records outside chunks dce checks whole when resyncing (a bound on a false candidate's cost).
const MAX_RESYNC_RECORD_BYTES: u64 = 64 << 20;

/// Whether a whole, valid record starts at `at`: a chunk whose header is sane and whose CRC
/// verifies (or whose records parse, without a CRC), the data end record followed by the
/// footer, or a schema, channel, metadata or message record that parses and is followed by
/// `chain - 1` more such records (or a chunk, or the data end).
fn valid_record_at(f: &mut InputFile, at: u64, file_len: u64, chain: u32) -> bool {
    let Some((opcode, len)) = read_header_at(f, at) else {
        return false;
    };
    let Some(left) = file_len.checked_sub(at + 9) else {
        return false;
    };
    if len > left || len > MAX_RECORD_BYTES {
        return false;
    }
    match opcode {
        op::CHUNK => {
            // The fixed fields first, so that a false candidate costs no big read.
            let Some(head) = read_at(f, at + 9, len.min(64)) else {
                return false;
            };
            let mut c = records::Cursor::new(&head, "chunk");
            let fixed = (|| {
                c.u64("message_start_time")?;
                c.u64("message_end_time")?;
                let size = c.u64("uncompressed_size")?;
                c.u32("uncompressed_crc")?;
                let compression = c.string("compression")?;
                let records_len = c.u64("records")?;
                Ok::<_, String>((size, compression, records_len, c.position() as u64))
            })();
            let Ok((size, compression, records_len, fixed_len)) = fixed else {
                return false;
            };
            if size > MAX_RECORD_BYTES
                || !matches!(compression.as_str(), "" | "zstd" | "lz4")
                || fixed_len.checked_add(records_len) != Some(len)
            {
                return false;
            }
            read_at(f, at + 9, len).is_some_and(|body| read_chunk(&body, false).is_ok())
        }
        op::DATA_END => len == 4 && matches!(read_header_at(f, at + 13), Some((op::FOOTER, 20))),
        op::SCHEMA | op::CHANNEL | op::MESSAGE | op::METADATA => {
            if len > MAX_RESYNC_RECORD_BYTES {
                return false;
            }
            let parses = read_at(f, at + 9, len)
                .is_some_and(|body| matches!(records::parse(opcode, &body, false), Ok(Some(_))));
            if !parses {
                return false;
            }
            let next = at + 9 + len;
            chain <= 1 || next == file_len || valid_record_at(f, next, file_len, chain - 1)
        }
        _ => false,
    }
}

/// The summary section of an MCAP file, located through the footer at its end.
pub(crate) struct SummarySection {
    /// Where the section starts in the file (the footer's `summary_start`).
    pub start: u64,
    /// The section's records.
    pub bytes: Vec<u8>,
    /// The footer record, opcode to CRC.
    footer: Vec<u8>,
}

impl SummarySection {
    /// Whether the footer's CRC (over the section and the footer up to the CRC) holds, or is 0
    /// (not computed by the writer).
    pub fn crc_holds(&self) -> bool {
        let stored = u32::from_le_bytes([
            self.footer[25],
            self.footer[26],
            self.footer[27],
            self.footer[28],
        ]);
        if stored == 0 {
            return true;
        }
        let mut h = crc32fast::Hasher::new();
        h.update(&self.bytes);
        h.update(&self.footer[..25]);
        h.finalize() == stored
    }
}

/// The summary section of the `file_len`-byte MCAP `f`: `None` where the file does not end in a
/// footer and the magic, the footer points outside the file, the section is longer than
/// `max_len`, or a read fails.
pub(crate) fn read_summary_section(
    f: &mut InputFile,
    file_len: u64,
    max_len: u64,
) -> Option<SummarySection> {
    const FOOTER_LEN: u64 = 9 + 20;
    let tail_at = file_len.checked_sub(FOOTER_LEN + MAGIC.len() as u64)?;
    let mut tail = read_at(f, tail_at, FOOTER_LEN + MAGIC.len() as u64)?;
    if &tail[FOOTER_LEN as usize..] != MAGIC || tail[0] != op::FOOTER {
        return None;
    }
    let mut c = records::Cursor::new(&tail[9..], "footer");
    let start = c.u64("summary_start").ok()?;
    if start == 0 || start >= tail_at || tail_at - start > max_len {
        return None;
    }
    let bytes = read_at(f, start, tail_at - start)?;
    tail.truncate(FOOTER_LEN as usize);
    Some(SummarySection {
        start,
        bytes,
        footer: tail,
    })
}

/// The summary's chunk index (empty when the file has no footer or summary that reads).
fn read_chunk_index(path: &Path, file_len: u64) -> Option<Vec<ChunkIndexEntry>> {
    let mut f = storage::open(path).ok()?;
    let summary = read_summary_section(&mut f, file_len, MAX_RESYNC_RECORD_BYTES)?.bytes;
    let (raw, _) = records::split_records_prefix(&summary);
    let mut out = Vec::new();
    for (opcode, _, body) in raw {
        if opcode != 0x08 {
            continue;
        }
        let mut c = records::Cursor::new(body, "chunk index");
        let entry = (|| {
            Ok::<_, String>(ChunkIndexEntry {
                start_ns: c.u64("message_start_time")?,
                end_ns: c.u64("message_end_time")?,
                offset: c.u64("chunk_start_offset")?,
            })
        })();
        if let Ok(e) = entry {
            out.push(e);
        }
    }
    Some(out)
}

/// Reads at most `size` bytes (and one more, to notice a longer stream) from a decoder.
fn read_limited(dec: impl Read, size: usize) -> std::io::Result<Vec<u8>> {
    // Grow as data arrives rather than trusting the claimed size for the allocation.
    let mut out = Vec::with_capacity(size.min(64 << 20));
    dec.take(size as u64 + 1).read_to_end(&mut out)?;
    Ok(out)
}

/// A [`MessageSource`] read on its own thread (its message iterator borrows it), presented as
/// groups of one record: a header, the schemas and channels, then the messages.
pub(crate) struct SourceReader {
    rx: Receiver<Result<Rec>>,
    recover: bool,
    lost: Vec<String>,
    ordinal: u64,
    done: bool,
}

impl SourceReader {
    /// Starts reading `source` after skipping `skip` messages, stopping after `take` of them.
    pub fn new(
        mut source: Box<dyn MessageSource>,
        recover: bool,
        skip: u64,
        take: Option<u64>,
    ) -> Self {
        // A small bound keeps memory to a few messages ahead of the consumer.
        let (tx, rx) = sync_channel::<Result<Rec>>(16);
        source.set_recover(recover);
        std::thread::spawn(move || {
            let profile = source.profile().to_string();
            let _ = tx.send(Ok(Rec::Header {
                profile,
                library: format!("dce {}", crate::VERSION),
            }));
            // Schemas get ids in order of first use; channels keep the source's ids.
            let mut schema_ids: Vec<(String, String, Vec<u8>)> = Vec::new();
            let channels = source.channels().to_vec();
            for ch in &channels {
                let schema_id = match &ch.schema {
                    None => 0,
                    Some(s) => {
                        let key = (s.name.clone(), s.encoding.clone(), s.data.clone());
                        match schema_ids.iter().position(|k| *k == key) {
                            Some(i) => (i + 1) as u16,
                            None => {
                                schema_ids.push(key);
                                let id = schema_ids.len() as u16;
                                if tx
                                    .send(Ok(Rec::Schema {
                                        id,
                                        name: s.name.clone(),
                                        encoding: s.encoding.clone(),
                                        data: s.data.clone(),
                                    }))
                                    .is_err()
                                {
                                    return;
                                }
                                id
                            }
                        }
                    }
                };
                let rec = Rec::Channel {
                    id: ch.id,
                    schema_id,
                    topic: ch.topic.clone(),
                    message_encoding: ch.message_encoding.clone(),
                    metadata: ch.metadata.clone(),
                };
                if tx.send(Ok(rec)).is_err() {
                    return;
                }
            }
            let mut n = 0u64;
            for m in source.messages() {
                let item = m.map(|m| {
                    n += 1;
                    Rec::Message {
                        channel_id: m.channel_id,
                        sequence: m.sequence,
                        log_time: m.log_time_ns,
                        publish_time: m.publish_time_ns,
                        data: m.data.into_owned(),
                    }
                });
                if item.is_ok() && n <= skip {
                    continue;
                }
                if tx.send(item).is_err() {
                    return;
                }
                if take.is_some_and(|t| n >= skip + t) {
                    return;
                }
            }
        });
        SourceReader {
            rx,
            recover,
            lost: Vec::new(),
            ordinal: skip,
            done: false,
        }
    }

    pub fn take_lost(&mut self) -> Vec<String> {
        std::mem::take(&mut self.lost)
    }

    pub fn next_group(&mut self) -> Option<Result<Group>> {
        loop {
            if self.done {
                return None;
            }
            match self.rx.recv() {
                Err(_) => {
                    self.done = true;
                    return None;
                }
                Ok(Ok(rec)) => {
                    let offset = self.ordinal;
                    if matches!(rec, Rec::Message { .. }) {
                        self.ordinal += 1;
                    }
                    return Some(Ok(Group {
                        kind: GroupKind::TopLevel { offset },
                        records: vec![rec],
                    }));
                }
                Ok(Err(e)) => {
                    if self.recover {
                        self.lost.push(e.to_string());
                        continue;
                    }
                    self.done = true;
                    return Some(Err(e));
                }
            }
        }
    }
}

/// Either reader, so that discovery, frames and rewrite share one code path.
pub(crate) enum RecordStream {
    Mcap(McapReader),
    Source(SourceReader),
}

impl RecordStream {
    pub fn next_group(&mut self) -> Option<Result<Group>> {
        match self {
            RecordStream::Mcap(r) => r.next_group(),
            RecordStream::Source(r) => r.next_group(),
        }
    }

    pub fn take_lost(&mut self) -> Vec<String> {
        match self {
            RecordStream::Mcap(r) => r.take_lost(),
            RecordStream::Source(r) => r.take_lost(),
        }
    }
}
