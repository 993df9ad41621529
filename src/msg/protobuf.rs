//! Protocol buffers wire format for `foxglove.RawImage` and `foxglove.CameraCalibration`
//! (proto3, field numbers from foxglove-sdk `schemas/proto/foxglove/*.proto`).
//!
//! RawImage: timestamp=1 (google.protobuf.Timestamp), width=2, height=3 (fixed32), encoding=4,
//! step=5 (fixed32), data=6, frame_id=7.
//! CameraCalibration: timestamp=1, width=2, height=3 (fixed32), distortion_model=4,
//! D=5, K=6, R=7, P=8 (repeated double), frame_id=9.
//! Timestamp: seconds=1 (int64), nanos=2 (int32).
//!
//! Unknown fields are skipped, as protobuf readers must; width/height/step are accepted as
//! varints too (a writer with `uint32` in its schema), repeated doubles packed or not.

use super::{CameraInfo, CompressedImage, Header, RawImage};
use crate::{Error, Result};

/// One field value as it is on the wire.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Value<'a> {
    Varint(u64),
    Fixed64([u8; 8]),
    Bytes(&'a [u8]),
    Fixed32([u8; 4]),
}

/// Iterates over the fields of one message, bounds-checking every length.
pub(crate) struct ProtoReader<'a> {
    buf: &'a [u8],
    pos: usize,
    /// What the message is, for errors ("foxglove.RawImage", "timestamp").
    what: &'static str,
}

impl<'a> ProtoReader<'a> {
    pub(crate) fn new(buf: &'a [u8], what: &'static str) -> Self {
        ProtoReader { buf, pos: 0, what }
    }

    fn err(&self, at: usize, reason: String) -> Error {
        Error::decode(format!(
            "protobuf {}: at byte offset {at} of {}: {reason}",
            self.what,
            self.buf.len()
        ))
    }

    fn varint(&mut self) -> Result<u64> {
        let at = self.pos;
        let mut value = 0u64;
        for i in 0..10 {
            let Some(&byte) = self.buf.get(self.pos) else {
                return Err(self.err(at, "varint runs past the end of the message".into()));
            };
            self.pos += 1;
            value |= ((byte & 0x7f) as u64) << (7 * i);
            if byte & 0x80 == 0 {
                return Ok(value);
            }
        }
        Err(self.err(at, "varint longer than 10 bytes".into()))
    }

    fn take(&mut self, len: usize, what: &str) -> Result<&'a [u8]> {
        let remaining = self.buf.len() - self.pos;
        if len > remaining {
            return Err(self.err(
                self.pos,
                format!("{what} needs {len} bytes but only {remaining} remain"),
            ));
        }
        let bytes = &self.buf[self.pos..self.pos + len];
        self.pos += len;
        Ok(bytes)
    }

    /// The next `(field number, value)`, or `None` at the end of the message.
    pub(crate) fn next_field(&mut self) -> Result<Option<(u32, Value<'a>)>> {
        if self.pos >= self.buf.len() {
            return Ok(None);
        }
        let at = self.pos;
        let key = self.varint()?;
        let field = u32::try_from(key >> 3)
            .ok()
            .filter(|&f| f != 0)
            .ok_or_else(|| self.err(at, format!("invalid field number {}", key >> 3)))?;
        let value = match key & 7 {
            0 => Value::Varint(self.varint()?),
            1 => {
                let mut b = [0u8; 8];
                b.copy_from_slice(self.take(8, &format!("fixed64 field {field}"))?);
                Value::Fixed64(b)
            }
            2 => {
                let len_at = self.pos;
                let len = self.varint()?;
                let len = usize::try_from(len).map_err(|_| {
                    self.err(len_at, format!("field {field} length {len} too large"))
                })?;
                Value::Bytes(self.take(len, &format!("length-delimited field {field}"))?)
            }
            5 => {
                let mut b = [0u8; 4];
                b.copy_from_slice(self.take(4, &format!("fixed32 field {field}"))?);
                Value::Fixed32(b)
            }
            wire => {
                return Err(self.err(
                    at,
                    format!("field {field} has unsupported wire type {wire}"),
                ))
            }
        };
        Ok(Some((field, value)))
    }

    fn type_err(&self, name: &str, expected: &str) -> Error {
        Error::decode(format!(
            "protobuf {}: field `{name}` has the wrong wire type (expected {expected})",
            self.what
        ))
    }

    fn u32_field(&self, value: Value, name: &str) -> Result<u32> {
        match value {
            Value::Fixed32(b) => Ok(u32::from_le_bytes(b)),
            // uint32 as a varint is truncated to its low 32 bits, as protobuf readers do.
            Value::Varint(v) => Ok(v as u32),
            _ => Err(self.type_err(name, "fixed32")),
        }
    }

    fn string_field(&self, value: Value, name: &str) -> Result<String> {
        match value {
            Value::Bytes(b) => String::from_utf8(b.to_vec()).map_err(|e| {
                Error::decode(format!(
                    "protobuf {}: string `{name}` is not UTF-8: {e}",
                    self.what
                ))
            }),
            _ => Err(self.type_err(name, "length-delimited string")),
        }
    }

    fn bytes_field(&self, value: Value<'a>, name: &str) -> Result<&'a [u8]> {
        match value {
            Value::Bytes(b) => Ok(b),
            _ => Err(self.type_err(name, "length-delimited bytes")),
        }
    }

    /// Appends one occurrence of a `repeated double` (packed run or single value).
    fn doubles_field(&self, value: Value, name: &str, out: &mut Vec<f64>) -> Result<()> {
        match value {
            Value::Fixed64(b) => out.push(f64::from_le_bytes(b)),
            Value::Bytes(b) => {
                if b.len() % 8 != 0 {
                    return Err(Error::decode(format!(
                        "protobuf {}: packed double field `{name}` has {} bytes, not a multiple of 8",
                        self.what,
                        b.len()
                    )));
                }
                out.extend(b.chunks_exact(8).map(|c| {
                    let mut a = [0u8; 8];
                    a.copy_from_slice(c);
                    f64::from_le_bytes(a)
                }));
            }
            _ => return Err(self.type_err(name, "double")),
        }
        Ok(())
    }
}

/// `google.protobuf.Timestamp` into (sec, nsec).
fn decode_timestamp(bytes: &[u8]) -> Result<(i64, u32)> {
    let mut r = ProtoReader::new(bytes, "timestamp (google.protobuf.Timestamp)");
    let (mut sec, mut nsec) = (0i64, 0u32);
    while let Some((field, value)) = r.next_field()? {
        match (field, value) {
            (1, Value::Varint(v)) => sec = v as i64,
            (2, Value::Varint(v)) => {
                // int32 on the wire is sign-extended to 64 bits.
                let nanos = v as i64;
                let nanos = i32::try_from(nanos).map_err(|_| {
                    Error::decode(format!("protobuf timestamp: nanos {nanos} is not an int32"))
                })?;
                nsec = u32::try_from(nanos).map_err(|_| {
                    Error::decode(format!("protobuf timestamp: nanos {nanos} is negative"))
                })?;
            }
            (1 | 2, _) => {
                return Err(r.type_err(if field == 1 { "seconds" } else { "nanos" }, "varint"))
            }
            _ => {}
        }
    }
    Ok((sec, nsec))
}

/// `foxglove.RawImage`.
pub(crate) fn decode_image(data: &[u8]) -> Result<RawImage> {
    let mut r = ProtoReader::new(data, "foxglove.RawImage");
    let mut image = RawImage::default();
    while let Some((field, value)) = r.next_field()? {
        match field {
            1 => {
                let (sec, nsec) = decode_timestamp(r.bytes_field(value, "timestamp")?)?;
                image.header.stamp_sec = sec;
                image.header.stamp_nsec = nsec;
            }
            2 => image.width = r.u32_field(value, "width")?,
            3 => image.height = r.u32_field(value, "height")?,
            4 => image.encoding = r.string_field(value, "encoding")?,
            5 => image.step = r.u32_field(value, "step")?,
            6 => image.data = r.bytes_field(value, "data")?.to_vec(),
            7 => image.header.frame_id = r.string_field(value, "frame_id")?,
            _ => {}
        }
    }
    Ok(image)
}

/// `foxglove.CompressedImage` (timestamp = 1, data = 2, format = 3, frame_id = 4).
pub(crate) fn decode_compressed_image(data: &[u8]) -> Result<CompressedImage> {
    let mut r = ProtoReader::new(data, "foxglove.CompressedImage");
    let mut image = CompressedImage::default();
    while let Some((field, value)) = r.next_field()? {
        match field {
            1 => {
                let (sec, nsec) = decode_timestamp(r.bytes_field(value, "timestamp")?)?;
                image.header.stamp_sec = sec;
                image.header.stamp_nsec = nsec;
            }
            2 => image.data = r.bytes_field(value, "data")?.to_vec(),
            3 => image.format = r.string_field(value, "format")?,
            4 => image.header.frame_id = r.string_field(value, "frame_id")?,
            _ => {}
        }
    }
    Ok(image)
}

/// Checks a K/R/P field has exactly `N` values; an absent R or P (`allow_empty`) reads as zeros.
pub(crate) fn fixed_len<const N: usize>(
    what: &str,
    name: &str,
    values: &[f64],
    allow_empty: bool,
) -> Result<[f64; N]> {
    if values.is_empty() && allow_empty {
        return Ok([0.0; N]);
    }
    <[f64; N]>::try_from(values).map_err(|_| {
        Error::decode(format!(
            "{what}: field `{name}` has {} values, expected {N}",
            values.len()
        ))
    })
}

/// `foxglove.CameraCalibration`.
pub(crate) fn decode_camera_info(data: &[u8]) -> Result<CameraInfo> {
    const WHAT: &str = "foxglove.CameraCalibration";
    let mut r = ProtoReader::new(data, WHAT);
    let mut info = CameraInfo::default();
    let (mut k, mut r_matrix, mut p) = (Vec::new(), Vec::new(), Vec::new());
    while let Some((field, value)) = r.next_field()? {
        match field {
            1 => {
                let (sec, nsec) = decode_timestamp(r.bytes_field(value, "timestamp")?)?;
                info.header.stamp_sec = sec;
                info.header.stamp_nsec = nsec;
            }
            2 => info.width = r.u32_field(value, "width")?,
            3 => info.height = r.u32_field(value, "height")?,
            4 => info.distortion_model = r.string_field(value, "distortion_model")?,
            5 => r.doubles_field(value, "D", &mut info.d)?,
            6 => r.doubles_field(value, "K", &mut k)?,
            7 => r.doubles_field(value, "R", &mut r_matrix)?,
            8 => r.doubles_field(value, "P", &mut p)?,
            9 => info.header.frame_id = r.string_field(value, "frame_id")?,
            _ => {}
        }
    }
    info.k = fixed_len("protobuf foxglove.CameraCalibration", "K", &k, false)?;
    info.r = fixed_len("protobuf foxglove.CameraCalibration", "R", &r_matrix, true)?;
    info.p = fixed_len("protobuf foxglove.CameraCalibration", "P", &p, true)?;
    Ok(info)
}

/// Protobuf writer (proto3: fields at their default value are left out).
struct ProtoWriter {
    buf: Vec<u8>,
}

impl ProtoWriter {
    fn varint(&mut self, mut v: u64) {
        while v >= 0x80 {
            self.buf.push((v as u8) | 0x80);
            v >>= 7;
        }
        self.buf.push(v as u8);
    }

    fn key(&mut self, field: u32, wire: u8) {
        self.varint(((field as u64) << 3) | wire as u64);
    }

    fn fixed32(&mut self, field: u32, v: u32) {
        if v != 0 {
            self.key(field, 5);
            self.buf.extend_from_slice(&v.to_le_bytes());
        }
    }

    fn bytes(&mut self, field: u32, b: &[u8]) {
        if !b.is_empty() {
            self.key(field, 2);
            self.varint(b.len() as u64);
            self.buf.extend_from_slice(b);
        }
    }

    fn doubles(&mut self, field: u32, values: &[f64]) {
        if !values.is_empty() {
            self.key(field, 2);
            self.varint(8 * values.len() as u64);
            values
                .iter()
                .for_each(|v| self.buf.extend_from_slice(&v.to_le_bytes()));
        }
    }

    /// The timestamp is always written (a message field is "set" even when zero).
    fn timestamp(&mut self, field: u32, header: &Header) {
        let mut ts = ProtoWriter {
            buf: Vec::with_capacity(16),
        };
        if header.stamp_sec != 0 {
            ts.key(1, 0);
            ts.varint(header.stamp_sec as u64);
        }
        if header.stamp_nsec != 0 {
            ts.key(2, 0);
            // int32: values past i32::MAX are not valid nanos; keep the bits as protobuf would.
            ts.varint(header.stamp_nsec as i32 as i64 as u64);
        }
        self.key(field, 2);
        self.varint(ts.buf.len() as u64);
        self.buf.extend_from_slice(&ts.buf);
    }
}

pub(crate) fn encode_image(image: &RawImage) -> Vec<u8> {
    let mut w = ProtoWriter {
        buf: Vec::with_capacity(64 + image.data.len()),
    };
    w.timestamp(1, &image.header);
    w.fixed32(2, image.width);
    w.fixed32(3, image.height);
    w.bytes(4, image.encoding.as_bytes());
    w.fixed32(5, image.step);
    w.bytes(6, &image.data);
    w.bytes(7, image.header.frame_id.as_bytes());
    w.buf
}

pub(crate) fn encode_camera_info(info: &CameraInfo) -> Vec<u8> {
    let mut w = ProtoWriter {
        buf: Vec::with_capacity(320 + 8 * info.d.len()),
    };
    w.timestamp(1, &info.header);
    w.fixed32(2, info.width);
    w.fixed32(3, info.height);
    w.bytes(4, info.distortion_model.as_bytes());
    w.doubles(5, &info.d);
    w.doubles(6, &info.k);
    w.doubles(7, &info.r);
    w.doubles(8, &info.p);
    w.bytes(9, info.header.frame_id.as_bytes());
    w.buf
}
