//! MCAP record bodies, parsed with bounds checks against the bytes at hand (never by a length
//! read from the file before checking it), into owned records the rest of the log layer uses.
//!
//! Field layouts follow the MCAP specification (<https://mcap.dev/spec>). Records may carry
//! extra bytes after the fields this version knows (the conformance corpus' `pad` variants):
//! they are ignored, as the specification asks.

use std::collections::BTreeMap;

/// MCAP opcodes dce reads.
pub(crate) mod op {
    pub const HEADER: u8 = 0x01;
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const ATTACHMENT: u8 = 0x09;
    pub const METADATA: u8 = 0x0C;
    pub const DATA_END: u8 = 0x0F;
}

/// The name of a record type for error messages.
pub(crate) fn op_name(opcode: u8) -> String {
    match opcode {
        0x01 => "header".into(),
        0x02 => "footer".into(),
        0x03 => "schema".into(),
        0x04 => "channel".into(),
        0x05 => "message".into(),
        0x06 => "chunk".into(),
        0x07 => "message index".into(),
        0x08 => "chunk index".into(),
        0x09 => "attachment".into(),
        0x0A => "attachment index".into(),
        0x0B => "statistics".into(),
        0x0C => "metadata".into(),
        0x0D => "metadata index".into(),
        0x0E => "summary offset".into(),
        0x0F => "data end".into(),
        o => format!("opcode 0x{o:02x}"),
    }
}

/// One record of a log's data section, owned. Index and summary records are not here: writers
/// make their own.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Rec {
    Header {
        profile: String,
        library: String,
    },
    Schema {
        id: u16,
        name: String,
        encoding: String,
        data: Vec<u8>,
    },
    Channel {
        id: u16,
        schema_id: u16,
        topic: String,
        message_encoding: String,
        metadata: BTreeMap<String, String>,
    },
    Message {
        channel_id: u16,
        sequence: u32,
        log_time: u64,
        publish_time: u64,
        data: Vec<u8>,
    },
    Attachment {
        log_time: u64,
        create_time: u64,
        name: String,
        media_type: String,
        data: Vec<u8>,
    },
    Metadata {
        name: String,
        metadata: BTreeMap<String, String>,
    },
    /// An application record (opcode >= 0x80), copied as it is.
    Private {
        opcode: u8,
        data: Vec<u8>,
        in_chunk: bool,
    },
}

/// The fixed part of a chunk record.
#[derive(Debug, Clone)]
pub(crate) struct ChunkHeader {
    pub message_start_time: u64,
    pub message_end_time: u64,
    pub uncompressed_size: u64,
    pub uncompressed_crc: u32,
    pub compression: String,
}

/// A bounds-checked little-endian reader over one record body.
pub(crate) struct Cursor<'a> {
    buf: &'a [u8],
    pos: usize,
    what: &'static str,
}

impl<'a> Cursor<'a> {
    pub fn new(buf: &'a [u8], what: &'static str) -> Self {
        Cursor { buf, pos: 0, what }
    }

    pub fn position(&self) -> usize {
        self.pos
    }

    fn take(&mut self, n: usize, field: &str) -> Result<&'a [u8], String> {
        let remaining = self.buf.len() - self.pos;
        if n > remaining {
            return Err(format!(
                "{} record: field {field} needs {n} bytes at byte {} of the record, only {remaining} remain",
                self.what, self.pos
            ));
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    pub fn u16(&mut self, field: &str) -> Result<u16, String> {
        let b = self.take(2, field)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }

    pub fn u32(&mut self, field: &str) -> Result<u32, String> {
        let b = self.take(4, field)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    pub fn u64(&mut self, field: &str) -> Result<u64, String> {
        let b = self.take(8, field)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }

    pub fn string(&mut self, field: &str) -> Result<String, String> {
        let len = self.u32(field)? as usize;
        let b = self.take(len, field)?;
        String::from_utf8(b.to_vec())
            .map_err(|_| format!("{} record: field {field} is not UTF-8", self.what))
    }

    /// Bytes with a u32 length prefix.
    pub fn bytes32(&mut self, field: &str) -> Result<&'a [u8], String> {
        let len = self.u32(field)? as usize;
        self.take(len, field)
    }

    /// Bytes with a u64 length prefix.
    pub fn bytes64(&mut self, field: &str) -> Result<&'a [u8], String> {
        let len = self.u64(field)?;
        let len = usize::try_from(len)
            .map_err(|_| format!("{} record: field {field} claims {len} bytes", self.what))?;
        self.take(len, field)
    }

    /// The rest of the body.
    pub fn rest(&mut self) -> &'a [u8] {
        let s = &self.buf[self.pos..];
        self.pos = self.buf.len();
        s
    }

    /// A map<string, string> with a u32 byte-length prefix.
    pub fn map(&mut self, field: &str) -> Result<BTreeMap<String, String>, String> {
        let bytes = self.bytes32(field)?;
        let mut inner = Cursor {
            buf: bytes,
            pos: 0,
            what: self.what,
        };
        let mut map = BTreeMap::new();
        while inner.pos < bytes.len() {
            let k = inner.string(field)?;
            let v = inner.string(field)?;
            map.insert(k, v);
        }
        Ok(map)
    }
}

/// Parses a record body (the bytes after opcode and length). `Ok(None)` for records that carry
/// nothing to copy (indexes, statistics, summary offsets, unknown reserved opcodes).
pub(crate) fn parse(opcode: u8, body: &[u8], in_chunk: bool) -> Result<Option<Rec>, String> {
    Ok(Some(match opcode {
        op::HEADER => {
            let mut c = Cursor::new(body, "header");
            Rec::Header {
                profile: c.string("profile")?,
                library: c.string("library")?,
            }
        }
        op::SCHEMA => {
            let mut c = Cursor::new(body, "schema");
            let id = c.u16("id")?;
            let name = c.string("name")?;
            let encoding = c.string("encoding")?;
            let data = c.bytes32("data")?.to_vec();
            Rec::Schema {
                id,
                name,
                encoding,
                data,
            }
        }
        op::CHANNEL => {
            let mut c = Cursor::new(body, "channel");
            let id = c.u16("id")?;
            let schema_id = c.u16("schema_id")?;
            let topic = c.string("topic")?;
            let message_encoding = c.string("message_encoding")?;
            let metadata = c.map("metadata")?;
            Rec::Channel {
                id,
                schema_id,
                topic,
                message_encoding,
                metadata,
            }
        }
        op::MESSAGE => {
            let mut c = Cursor::new(body, "message");
            let channel_id = c.u16("channel_id")?;
            let sequence = c.u32("sequence")?;
            let log_time = c.u64("log_time")?;
            let publish_time = c.u64("publish_time")?;
            Rec::Message {
                channel_id,
                sequence,
                log_time,
                publish_time,
                data: c.rest().to_vec(),
            }
        }
        op::ATTACHMENT => {
            let mut c = Cursor::new(body, "attachment");
            let log_time = c.u64("log_time")?;
            let create_time = c.u64("create_time")?;
            let name = c.string("name")?;
            let media_type = c.string("media_type")?;
            let data = c.bytes64("data")?;
            let crc_end = c.position();
            let crc = c.u32("crc")?;
            if crc != 0 {
                let computed = crc32fast::hash(&body[..crc_end]);
                if computed != crc {
                    return Err(format!(
                        "attachment {name:?}: CRC mismatch (stored {crc:08x}, computed {computed:08x})"
                    ));
                }
            }
            Rec::Attachment {
                log_time,
                create_time,
                name,
                media_type,
                data: data.to_vec(),
            }
        }
        op::METADATA => {
            let mut c = Cursor::new(body, "metadata");
            let name = c.string("name")?;
            let metadata = c.map("metadata")?;
            Rec::Metadata { name, metadata }
        }
        o if o >= 0x80 => Rec::Private {
            opcode: o,
            data: body.to_vec(),
            in_chunk,
        },
        _ => return Ok(None),
    }))
}

/// Parses the fixed part of a chunk body and returns it with the compressed records.
pub(crate) fn parse_chunk(body: &[u8]) -> Result<(ChunkHeader, &[u8]), String> {
    let mut c = Cursor::new(body, "chunk");
    let message_start_time = c.u64("message_start_time")?;
    let message_end_time = c.u64("message_end_time")?;
    let uncompressed_size = c.u64("uncompressed_size")?;
    let uncompressed_crc = c.u32("uncompressed_crc")?;
    let compression = c.string("compression")?;
    let records = c.bytes64("records")?;
    Ok((
        ChunkHeader {
            message_start_time,
            message_end_time,
            uncompressed_size,
            uncompressed_crc,
            compression,
        },
        records,
    ))
}

/// A record inside a buffer: opcode, byte offset, body.
pub(crate) type RawRecord<'a> = (u8, usize, &'a [u8]);

/// The whole records at the start of `buf`, up to the first whose header or length does not
/// fit, and the byte offset where they stop (`buf.len()` when all fit).
pub(crate) fn split_records_prefix(buf: &[u8]) -> (Vec<RawRecord<'_>>, usize) {
    let mut out = Vec::new();
    let mut pos = 0usize;
    while buf.len() - pos >= 9 {
        let opcode = buf[pos];
        let mut l = [0u8; 8];
        l.copy_from_slice(&buf[pos + 1..pos + 9]);
        let len = u64::from_le_bytes(l);
        if len > (buf.len() - pos - 9) as u64 {
            break;
        }
        let len = len as usize;
        out.push((opcode, pos, &buf[pos + 9..pos + 9 + len]));
        pos += 9 + len;
    }
    (out, pos)
}

/// Splits a buffer of records (a chunk's contents) into its records.
pub(crate) fn split_records(buf: &[u8]) -> Result<Vec<RawRecord<'_>>, String> {
    let mut out = Vec::new();
    let mut pos = 0usize;
    while pos < buf.len() {
        let remaining = buf.len() - pos;
        if remaining < 9 {
            return Err(format!(
                "ends {remaining} bytes into a record header at byte {pos} of its records"
            ));
        }
        let opcode = buf[pos];
        let mut l = [0u8; 8];
        l.copy_from_slice(&buf[pos + 1..pos + 9]);
        let len = u64::from_le_bytes(l);
        if len > (remaining - 9) as u64 {
            return Err(format!(
                "{} record at byte {pos} of its records claims {len} bytes, only {} remain",
                op_name(opcode),
                remaining - 9
            ));
        }
        let len = len as usize;
        out.push((opcode, pos, &buf[pos + 9..pos + 9 + len]));
        pos += 9 + len;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn string(s: &str) -> Vec<u8> {
        let mut v = (s.len() as u32).to_le_bytes().to_vec();
        v.extend_from_slice(s.as_bytes());
        v
    }

    #[test]
    fn parses_channel_with_padding_and_rejects_short_fields() {
        let mut body = Vec::new();
        body.extend_from_slice(&3u16.to_le_bytes());
        body.extend_from_slice(&1u16.to_le_bytes());
        body.extend(string("/cam/depth"));
        body.extend(string("cdr"));
        let mut map = string("k");
        map.extend(string("v"));
        body.extend_from_slice(&(map.len() as u32).to_le_bytes());
        body.extend(map);
        body.extend_from_slice(&[0xAA; 5]); // padding a future version may add
        let rec = parse(op::CHANNEL, &body, false).unwrap().unwrap();
        match rec {
            Rec::Channel {
                id,
                schema_id,
                topic,
                message_encoding,
                metadata,
            } => {
                assert_eq!(
                    (id, schema_id, topic.as_str(), message_encoding.as_str()),
                    (3, 1, "/cam/depth", "cdr")
                );
                assert_eq!(metadata.get("k").map(String::as_str), Some("v"));
            }
            other => panic!("{other:?}"),
        }
        // A topic length far beyond the body: an error, not an allocation.
        let mut bad = Vec::new();
        bad.extend_from_slice(&3u16.to_le_bytes());
        bad.extend_from_slice(&1u16.to_le_bytes());
        bad.extend_from_slice(&u32::MAX.to_le_bytes());
        let e = parse(op::CHANNEL, &bad, false).unwrap_err();
        assert!(e.contains("topic") && e.contains("4294967295"), "{e}");
    }

    #[test]
    fn attachment_crc_is_checked_and_short_bodies_fail_cleanly() {
        let mut body = Vec::new();
        body.extend_from_slice(&5u64.to_le_bytes());
        body.extend_from_slice(&6u64.to_le_bytes());
        body.extend(string("a.txt"));
        body.extend(string("text/plain"));
        body.extend_from_slice(&3u64.to_le_bytes());
        body.extend_from_slice(b"abc");
        let crc = crc32fast::hash(&body);
        let mut good = body.clone();
        good.extend_from_slice(&crc.to_le_bytes());
        assert!(matches!(
            parse(op::ATTACHMENT, &good, false),
            Ok(Some(Rec::Attachment { .. }))
        ));
        let mut flipped = good.clone();
        flipped[body.len() - 1] ^= 1;
        assert!(parse(op::ATTACHMENT, &flipped, false)
            .unwrap_err()
            .contains("CRC mismatch"));
        // No CRC field at all (the case that makes slicing readers panic).
        assert!(parse(op::ATTACHMENT, &body, false)
            .unwrap_err()
            .contains("crc"));
    }

    #[test]
    fn splits_records_and_rejects_overlong_lengths() {
        let mut buf = vec![op::MESSAGE];
        buf.extend_from_slice(&2u64.to_le_bytes());
        buf.extend_from_slice(&[1, 2]);
        let parts = split_records(&buf).unwrap();
        assert_eq!(parts.len(), 1);
        assert_eq!(parts[0].2, &[1, 2]);
        buf[1] = 200;
        assert!(split_records(&buf)
            .unwrap_err()
            .contains("claims 200 bytes"));
        assert!(split_records(&buf[..5])
            .unwrap_err()
            .contains("ends 5 bytes into"));
    }
}
