//! OMG CDR as ROS 2 writes it: a 4-byte encapsulation header, then the fields in order, each
//! primitive aligned to its size counted from the end of the header.
//!
//! Classic CDR (`CDR_BE` 0x0000, `CDR_LE` 0x0001, what ROS 2 writes) aligns 8-byte primitives to
//! 8; plain XCDR2 (`CDR2_BE` 0x0006, `CDR2_LE` 0x0007) caps the alignment at 4. Both are read.

use super::{CameraInfo, CompressedImage, Header, Latent, RawImage};
use crate::{Error, Result};

/// Bytes of the encapsulation header.
const HEADER_LEN: usize = 4;

/// Bounds-checked reader over one CDR message. Offsets in errors count from the start of the
/// message (header included), so they match a hex dump of the record.
pub(crate) struct CdrReader<'a> {
    body: &'a [u8],
    pos: usize,
    big_endian: bool,
    max_align: usize,
}

impl<'a> CdrReader<'a> {
    /// Checks the encapsulation header and positions the reader after it.
    pub(crate) fn new(message: &'a [u8]) -> Result<Self> {
        let Some((header, body)) = message.split_first_chunk::<HEADER_LEN>() else {
            return Err(Error::decode(format!(
                "CDR: message has {} bytes, shorter than the 4-byte encapsulation header",
                message.len()
            )));
        };
        let representation = u16::from_be_bytes([header[0], header[1]]);
        let (big_endian, max_align) = match representation {
            0x0000 => (true, 8),
            0x0001 => (false, 8),
            0x0006 => (true, 4),
            0x0007 => (false, 4),
            other => {
                return Err(Error::decode(format!(
                    "CDR: unsupported encapsulation 0x{other:04x} (expected 0x0000/0x0001 CDR or \
                     0x0006/0x0007 plain CDR2)"
                )))
            }
        };
        Ok(CdrReader {
            body,
            pos: 0,
            big_endian,
            max_align,
        })
    }

    fn offset(&self) -> usize {
        self.pos + HEADER_LEN
    }

    fn remaining(&self) -> usize {
        self.body.len().saturating_sub(self.pos)
    }

    fn align(&mut self, size: usize, field: &str) -> Result<()> {
        let align = size.min(self.max_align);
        let padded = self.pos.div_ceil(align) * align;
        if padded > self.body.len() {
            return Err(self.short(field, padded - self.pos));
        }
        self.pos = padded;
        Ok(())
    }

    fn short(&self, field: &str, wanted: usize) -> Error {
        Error::decode(format!(
            "CDR: field `{field}` at byte offset {} needs {wanted} bytes but only {} remain \
             (message is {} bytes)",
            self.offset(),
            self.remaining(),
            self.body.len() + HEADER_LEN
        ))
    }

    fn take(&mut self, len: usize, field: &str) -> Result<&'a [u8]> {
        if len > self.remaining() {
            return Err(self.short(field, len));
        }
        let bytes = &self.body[self.pos..self.pos + len];
        self.pos += len;
        Ok(bytes)
    }

    fn fixed<const N: usize>(&mut self, field: &str) -> Result<[u8; N]> {
        self.align(N, field)?;
        let bytes = self.take(N, field)?;
        let mut out = [0u8; N];
        out.copy_from_slice(bytes);
        Ok(out)
    }

    pub(crate) fn u8(&mut self, field: &str) -> Result<u8> {
        Ok(self.take(1, field)?[0])
    }

    pub(crate) fn bool(&mut self, field: &str) -> Result<bool> {
        Ok(self.u8(field)? != 0)
    }

    pub(crate) fn u32(&mut self, field: &str) -> Result<u32> {
        let b = self.fixed::<4>(field)?;
        Ok(if self.big_endian {
            u32::from_be_bytes(b)
        } else {
            u32::from_le_bytes(b)
        })
    }

    pub(crate) fn i32(&mut self, field: &str) -> Result<i32> {
        let b = self.fixed::<4>(field)?;
        Ok(if self.big_endian {
            i32::from_be_bytes(b)
        } else {
            i32::from_le_bytes(b)
        })
    }

    pub(crate) fn f32(&mut self, field: &str) -> Result<f32> {
        let b = self.fixed::<4>(field)?;
        Ok(if self.big_endian {
            f32::from_be_bytes(b)
        } else {
            f32::from_le_bytes(b)
        })
    }

    pub(crate) fn f64(&mut self, field: &str) -> Result<f64> {
        let b = self.fixed::<8>(field)?;
        Ok(if self.big_endian {
            f64::from_be_bytes(b)
        } else {
            f64::from_le_bytes(b)
        })
    }

    /// A sequence length, checked against the bytes left for `item_size`-byte items.
    fn count(&mut self, item_size: usize, field: &str) -> Result<usize> {
        self.align(4, field)?;
        let at = self.offset();
        let count = self.u32(field)? as usize;
        if item_size > 0 {
            // Items are aligned to their size, so the first may sit after padding.
            let pad = self.pos.div_ceil(item_size.min(self.max_align))
                * item_size.min(self.max_align)
                - self.pos;
            let room = self
                .remaining()
                .saturating_sub(if count > 0 { pad } else { 0 });
            if count > room / item_size {
                return Err(Error::decode(format!(
                    "CDR: field `{field}` at byte offset {at} has {count} items of {item_size} \
                     bytes but only {} bytes remain (message is {} bytes)",
                    self.remaining(),
                    self.body.len() + HEADER_LEN
                )));
            }
        }
        Ok(count)
    }

    /// A string: u32 length including the terminating NUL, the bytes, the NUL.
    pub(crate) fn string(&mut self, field: &str) -> Result<String> {
        self.align(4, field)?;
        let at = self.offset();
        let len = self.count(1, field)?;
        let bytes = self.take(len, field)?;
        // Length 0 is not valid CDR, but some writers emit it for the empty string.
        let text = match bytes.split_last() {
            Some((0, text)) => text,
            _ => bytes,
        };
        String::from_utf8(text.to_vec()).map_err(|e| {
            Error::decode(format!(
                "CDR: string `{field}` at byte offset {at} is not UTF-8: {e}"
            ))
        })
    }

    /// `uint8[]`: u32 count then the bytes.
    pub(crate) fn byte_seq(&mut self, field: &str) -> Result<&'a [u8]> {
        let len = self.count(1, field)?;
        self.take(len, field)
    }

    pub(crate) fn f64_seq(&mut self, field: &str) -> Result<Vec<f64>> {
        let count = self.count(8, field)?;
        (0..count).map(|_| self.f64(field)).collect()
    }

    pub(crate) fn f32_seq(&mut self, field: &str) -> Result<Vec<f32>> {
        let count = self.count(4, field)?;
        (0..count).map(|_| self.f32(field)).collect()
    }

    pub(crate) fn f64_array<const N: usize>(&mut self, field: &str) -> Result<[f64; N]> {
        let mut out = [0.0; N];
        for v in out.iter_mut() {
            *v = self.f64(field)?;
        }
        Ok(out)
    }

    /// `std_msgs/Header`: `builtin_interfaces/Time stamp` (i32 sec, u32 nanosec), `frame_id`.
    pub(crate) fn header(&mut self) -> Result<Header> {
        let stamp_sec = self.i32("header.stamp.sec")? as i64;
        let stamp_nsec = self.u32("header.stamp.nanosec")?;
        let frame_id = self.string("header.frame_id")?;
        Ok(Header {
            seq: 0,
            stamp_sec,
            stamp_nsec,
            frame_id,
        })
    }
}

/// CDR writer; little-endian classic CDR (`00 01 00 00`) unless asked for big-endian.
pub(crate) struct CdrWriter {
    buf: Vec<u8>,
    big_endian: bool,
}

impl CdrWriter {
    pub(crate) fn new(big_endian: bool, capacity: usize) -> Self {
        let mut buf = Vec::with_capacity(capacity + HEADER_LEN);
        buf.extend_from_slice(if big_endian {
            &[0, 0, 0, 0]
        } else {
            &[0, 1, 0, 0]
        });
        CdrWriter { buf, big_endian }
    }

    fn align(&mut self, size: usize) {
        let body = self.buf.len() - HEADER_LEN;
        let padded = body.div_ceil(size) * size;
        self.buf.resize(padded + HEADER_LEN, 0);
    }

    pub(crate) fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    pub(crate) fn u32(&mut self, v: u32) {
        self.align(4);
        let b = if self.big_endian {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        };
        self.buf.extend_from_slice(&b);
    }

    pub(crate) fn i32(&mut self, v: i32) {
        self.u32(v as u32);
    }

    pub(crate) fn f32(&mut self, v: f32) {
        self.u32(v.to_bits());
    }

    pub(crate) fn f64(&mut self, v: f64) {
        self.align(8);
        let b = if self.big_endian {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        };
        self.buf.extend_from_slice(&b);
    }

    /// Lengths past u32 cannot be written in CDR; callers hand in messages far below that.
    fn len(&mut self, len: usize) {
        self.u32(u32::try_from(len).unwrap_or(u32::MAX));
    }

    pub(crate) fn string(&mut self, s: &str) {
        self.len(s.len() + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    pub(crate) fn byte_seq(&mut self, bytes: &[u8]) {
        self.len(bytes.len());
        self.buf.extend_from_slice(bytes);
    }

    pub(crate) fn f64_seq(&mut self, values: &[f64]) {
        self.len(values.len());
        values.iter().for_each(|&v| self.f64(v));
    }

    pub(crate) fn f32_seq(&mut self, values: &[f32]) {
        self.len(values.len());
        values.iter().for_each(|&v| self.f32(v));
    }

    pub(crate) fn header(&mut self, header: &Header) {
        // builtin_interfaces/Time.sec is i32: saturate rather than wrap.
        self.i32(header.stamp_sec.clamp(i32::MIN as i64, i32::MAX as i64) as i32);
        self.u32(header.stamp_nsec);
        self.string(&header.frame_id);
    }

    pub(crate) fn finish(self) -> Vec<u8> {
        self.buf
    }
}

/// `sensor_msgs/msg/Image`.
pub(crate) fn decode_image(data: &[u8]) -> Result<RawImage> {
    let mut r = CdrReader::new(data)?;
    let header = r.header()?;
    let height = r.u32("height")?;
    let width = r.u32("width")?;
    let encoding = r.string("encoding")?;
    let is_bigendian = r.bool("is_bigendian")?;
    let step = r.u32("step")?;
    let pixels = r.byte_seq("data")?;
    Ok(RawImage {
        header,
        height,
        width,
        encoding,
        is_bigendian,
        step,
        data: pixels.to_vec(),
    })
}

/// `sensor_msgs/msg/CompressedImage`.
pub(crate) fn decode_compressed_image(data: &[u8]) -> Result<CompressedImage> {
    let mut r = CdrReader::new(data)?;
    let header = r.header()?;
    let format = r.string("format")?;
    let bytes = r.byte_seq("data")?;
    Ok(CompressedImage {
        header,
        format,
        data: bytes.to_vec(),
    })
}

pub(crate) fn encode_image_with(image: &RawImage, big_endian: bool) -> Vec<u8> {
    let mut w = CdrWriter::new(
        big_endian,
        64 + image.header.frame_id.len() + image.data.len(),
    );
    w.header(&image.header);
    w.u32(image.height);
    w.u32(image.width);
    w.string(&image.encoding);
    w.u8(image.is_bigendian as u8);
    w.u32(image.step);
    w.byte_seq(&image.data);
    w.finish()
}

/// `sensor_msgs/msg/CameraInfo` (the trailing `roi` is read to check the message is whole).
pub(crate) fn decode_camera_info(data: &[u8]) -> Result<CameraInfo> {
    let mut r = CdrReader::new(data)?;
    let header = r.header()?;
    let height = r.u32("height")?;
    let width = r.u32("width")?;
    let distortion_model = r.string("distortion_model")?;
    let d = r.f64_seq("d")?;
    let k = r.f64_array::<9>("k")?;
    let r_matrix = r.f64_array::<9>("r")?;
    let p = r.f64_array::<12>("p")?;
    let binning_x = r.u32("binning_x")?;
    let binning_y = r.u32("binning_y")?;
    for field in ["roi.x_offset", "roi.y_offset", "roi.height", "roi.width"] {
        r.u32(field)?;
    }
    r.bool("roi.do_rectify")?;
    Ok(CameraInfo {
        header,
        height,
        width,
        distortion_model,
        d,
        k,
        r: r_matrix,
        p,
        binning_x,
        binning_y,
    })
}

pub(crate) fn encode_camera_info_with(info: &CameraInfo, big_endian: bool) -> Vec<u8> {
    let mut w = CdrWriter::new(
        big_endian,
        360 + info.header.frame_id.len() + 8 * info.d.len(),
    );
    w.header(&info.header);
    w.u32(info.height);
    w.u32(info.width);
    w.string(&info.distortion_model);
    w.f64_seq(&info.d);
    info.k
        .iter()
        .chain(&info.r)
        .chain(&info.p)
        .for_each(|&v| w.f64(v));
    w.u32(info.binning_x);
    w.u32(info.binning_y);
    // roi: the full image, no rectification.
    (0..4).for_each(|_| w.u32(0));
    w.u8(0);
    w.finish()
}

/// `dce_msgs/msg/Latent`.
pub(crate) fn decode_latent(data: &[u8]) -> Result<Latent> {
    let mut r = CdrReader::new(data)?;
    let header = r.header()?;
    let model_id = r.string("model_id")?;
    let mean = r.f32_seq("mean")?;
    let log_variance = r.f32_seq("log_variance")?;
    Ok(Latent {
        header,
        model_id,
        mean,
        log_variance,
    })
}

pub(crate) fn encode_latent(latent: &Latent) -> Vec<u8> {
    let n = latent.mean.len() + latent.log_variance.len();
    let mut w = CdrWriter::new(false, 64 + latent.model_id.len() + 4 * n);
    w.header(&latent.header);
    w.string(&latent.model_id);
    w.f32_seq(&latent.mean);
    w.f32_seq(&latent.log_variance);
    w.finish()
}
