//! ROS 1 serialization: little-endian, packed (no alignment, no header), strings and
//! variable-length arrays as a u32 count then the items, fixed arrays as the items alone.

use super::{CameraInfo, CompressedImage, Header, Latent, RawImage};
use crate::{Error, Result};

/// Bounds-checked reader over one ROS 1 message.
pub(crate) struct Ros1Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Ros1Reader<'a> {
    pub(crate) fn new(buf: &'a [u8]) -> Self {
        Ros1Reader { buf, pos: 0 }
    }

    fn remaining(&self) -> usize {
        self.buf.len().saturating_sub(self.pos)
    }

    fn take(&mut self, len: usize, field: &str) -> Result<&'a [u8]> {
        if len > self.remaining() {
            return Err(Error::decode(format!(
                "ROS 1: field `{field}` at byte offset {} needs {len} bytes but only {} remain \
                 (message is {} bytes)",
                self.pos,
                self.remaining(),
                self.buf.len()
            )));
        }
        let bytes = &self.buf[self.pos..self.pos + len];
        self.pos += len;
        Ok(bytes)
    }

    fn fixed<const N: usize>(&mut self, field: &str) -> Result<[u8; N]> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N, field)?);
        Ok(out)
    }

    pub(crate) fn u8(&mut self, field: &str) -> Result<u8> {
        Ok(self.take(1, field)?[0])
    }

    pub(crate) fn u32(&mut self, field: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(self.fixed(field)?))
    }

    pub(crate) fn f32(&mut self, field: &str) -> Result<f32> {
        Ok(f32::from_le_bytes(self.fixed(field)?))
    }

    pub(crate) fn f64(&mut self, field: &str) -> Result<f64> {
        Ok(f64::from_le_bytes(self.fixed(field)?))
    }

    /// An array length, checked against the bytes left for `item_size`-byte items.
    fn count(&mut self, item_size: usize, field: &str) -> Result<usize> {
        let at = self.pos;
        let count = self.u32(field)? as usize;
        if count > self.remaining() / item_size.max(1) {
            return Err(Error::decode(format!(
                "ROS 1: field `{field}` at byte offset {at} has {count} items of {item_size} bytes \
                 but only {} bytes remain (message is {} bytes)",
                self.remaining(),
                self.buf.len()
            )));
        }
        Ok(count)
    }

    pub(crate) fn string(&mut self, field: &str) -> Result<String> {
        let at = self.pos;
        let len = self.count(1, field)?;
        let bytes = self.take(len, field)?;
        String::from_utf8(bytes.to_vec()).map_err(|e| {
            Error::decode(format!(
                "ROS 1: string `{field}` at byte offset {at} is not UTF-8: {e}"
            ))
        })
    }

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

    /// ROS 1 `Header`: u32 seq, time stamp (u32 secs, u32 nsecs), string frame_id.
    pub(crate) fn header(&mut self) -> Result<Header> {
        let seq = self.u32("header.seq")?;
        let stamp_sec = self.u32("header.stamp.secs")? as i64;
        let stamp_nsec = self.u32("header.stamp.nsecs")?;
        let frame_id = self.string("header.frame_id")?;
        Ok(Header {
            seq,
            stamp_sec,
            stamp_nsec,
            frame_id,
        })
    }
}

/// ROS 1 writer.
pub(crate) struct Ros1Writer {
    buf: Vec<u8>,
}

impl Ros1Writer {
    pub(crate) fn new(capacity: usize) -> Self {
        Ros1Writer {
            buf: Vec::with_capacity(capacity),
        }
    }

    pub(crate) fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    pub(crate) fn u32(&mut self, v: u32) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub(crate) fn f32(&mut self, v: f32) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub(crate) fn f64(&mut self, v: f64) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    fn len(&mut self, len: usize) {
        self.u32(u32::try_from(len).unwrap_or(u32::MAX));
    }

    pub(crate) fn string(&mut self, s: &str) {
        self.len(s.len());
        self.buf.extend_from_slice(s.as_bytes());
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
        self.u32(header.seq);
        // ROS 1 time is unsigned: saturate rather than wrap.
        self.u32(header.stamp_sec.clamp(0, u32::MAX as i64) as u32);
        self.u32(header.stamp_nsec);
        self.string(&header.frame_id);
    }

    pub(crate) fn finish(self) -> Vec<u8> {
        self.buf
    }
}

/// `sensor_msgs/Image`.
pub(crate) fn decode_image(data: &[u8]) -> Result<RawImage> {
    let mut r = Ros1Reader::new(data);
    let header = r.header()?;
    let height = r.u32("height")?;
    let width = r.u32("width")?;
    let encoding = r.string("encoding")?;
    let is_bigendian = r.u8("is_bigendian")? != 0;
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

/// `sensor_msgs/CompressedImage`.
pub(crate) fn decode_compressed_image(data: &[u8]) -> Result<CompressedImage> {
    let mut r = Ros1Reader::new(data);
    let header = r.header()?;
    let format = r.string("format")?;
    let bytes = r.byte_seq("data")?;
    Ok(CompressedImage {
        header,
        format,
        data: bytes.to_vec(),
    })
}

pub(crate) fn encode_image(image: &RawImage) -> Vec<u8> {
    let mut w = Ros1Writer::new(64 + image.header.frame_id.len() + image.data.len());
    w.header(&image.header);
    w.u32(image.height);
    w.u32(image.width);
    w.string(&image.encoding);
    w.u8(image.is_bigendian as u8);
    w.u32(image.step);
    w.byte_seq(&image.data);
    w.finish()
}

/// `sensor_msgs/CameraInfo` (fields D, K, R, P; the trailing roi is read to check the message
/// is whole).
pub(crate) fn decode_camera_info(data: &[u8]) -> Result<CameraInfo> {
    let mut r = Ros1Reader::new(data);
    let header = r.header()?;
    let height = r.u32("height")?;
    let width = r.u32("width")?;
    let distortion_model = r.string("distortion_model")?;
    let d = r.f64_seq("D")?;
    let k = r.f64_array::<9>("K")?;
    let r_matrix = r.f64_array::<9>("R")?;
    let p = r.f64_array::<12>("P")?;
    let binning_x = r.u32("binning_x")?;
    let binning_y = r.u32("binning_y")?;
    for field in ["roi.x_offset", "roi.y_offset", "roi.height", "roi.width"] {
        r.u32(field)?;
    }
    r.u8("roi.do_rectify")?;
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

pub(crate) fn encode_camera_info(info: &CameraInfo) -> Vec<u8> {
    let mut w = Ros1Writer::new(360 + info.header.frame_id.len() + 8 * info.d.len());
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
    (0..4).for_each(|_| w.u32(0));
    w.u8(0);
    w.finish()
}

/// `dce_msgs/Latent`.
pub(crate) fn decode_latent(data: &[u8]) -> Result<Latent> {
    let mut r = Ros1Reader::new(data);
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
    let mut w = Ros1Writer::new(64 + latent.model_id.len() + 4 * n);
    w.header(&latent.header);
    w.string(&latent.model_id);
    w.f32_seq(&latent.mean);
    w.f32_seq(&latent.log_variance);
    w.finish()
}
