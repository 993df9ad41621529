//! Message decoding and encoding: the only place in dce that knows wire formats.
//!
//! Families of image messages dce reads and writes (the `ImageFamily`):
//! ROS 2 `sensor_msgs/msg/Image` in CDR, ROS 1 `sensor_msgs/Image` (ros1msg), and
//! `foxglove.RawImage` in protobuf or JSON; camera info likewise
//! (`sensor_msgs/msg/CameraInfo`, `sensor_msgs/CameraInfo`, `foxglove.CameraCalibration`).
//!
//! CONTRACT (helpers build against these types; the msg helper implements the functions):
//! - `pub fn image_family(schema_name: &str, message_encoding: &str) -> Option<ImageFamily>`
//! - `pub fn camera_info_family(schema_name: &str, message_encoding: &str) -> Option<ImageFamily>`
//! - `pub fn decode_image(family: ImageFamily, data: &[u8]) -> crate::Result<RawImage>`
//! - `pub fn decode_camera_info(family: ImageFamily, data: &[u8]) -> crate::Result<CameraInfo>`
//! - `pub fn encode_image(family: ImageFamily, image: &RawImage) -> Vec<u8>`
//! - `pub fn encode_camera_info(family: ImageFamily, info: &CameraInfo) -> Vec<u8>`
//! - `pub fn encode_latent(family: ImageFamily, latent: &Latent) -> Vec<u8>` (ros2: CDR of
//!   schemas/ros2msg/dce_msgs/msg/Latent.msg; ros1: ros1 serialization of the same; foxglove: JSON
//!   per schemas/jsonschema/dce.Latent.json), plus `decode_latent` for tests and readers.
//! - `pub fn schema_for(family, kind: SchemaKind) -> (name, encoding, bytes)` giving the schema
//!   record dce writes for an output channel, embedded from `schemas/` with include_bytes!.
//!
//! Compressed images (`sensor_msgs/msg/CompressedImage`, `sensor_msgs/CompressedImage`,
//! `foxglove.CompressedImage`) are read too: [`image_channel`] says whether a channel carries
//! raw or compressed images, [`decode_compressed_image`] reads the message and
//! [`decode_depth_image`] turns either kind into a [`RawImage`] of depth pixels
//! (compressedDepth PNG / RVL and 16-bit PNG depth, see [`compressed_depth`]). dce writes its own
//! outputs for a compressed stream as raw images of the same family.
//!
//! Also here: `message_encoding(family, kind)` (the channel message encoding that goes with
//! `schema_for`), and `encode_image_big_endian` / `encode_camera_info_big_endian` for tests of
//! big-endian CDR.
//!
//! Decoders never panic and never allocate by a length read from the message before checking
//! it against the bytes that remain; errors are [`crate::Error::Decode`] naming the field, the
//! byte offset and the lengths involved.

mod cdr;
pub mod compressed_depth;
mod json;
mod protobuf;
mod ros1;
mod schemas;

pub use json::{base64_decode, base64_encode};
pub use schemas::{message_encoding, schema_for};

use crate::Result;

/// Which wire family a message belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum ImageFamily {
    /// ROS 2, CDR (`sensor_msgs/msg/Image`, schema encoding `ros2msg`, message encoding `cdr`).
    Ros2Cdr,
    /// ROS 1 (`sensor_msgs/Image`, schema encoding `ros1msg`, message encoding `ros1`).
    Ros1,
    /// `foxglove.RawImage` / `foxglove.CameraCalibration` in protobuf.
    FoxgloveProtobuf,
    /// `foxglove.RawImage` / `foxglove.CameraCalibration` in JSON.
    FoxgloveJson,
}

/// The `std_msgs/Header` of an image (ROS 1 has `seq`, ROS 2 and Foxglove carry 0 there).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Header {
    pub seq: u32,
    pub stamp_sec: i64,
    pub stamp_nsec: u32,
    pub frame_id: String,
}

/// REP 118 depth pixel encodings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum PixelEncoding {
    /// `32FC1`: metres, NaN / +Inf = no return.
    Float32Metres,
    /// `16UC1`: millimetres, 0 = no data.
    Uint16Millimetres,
    /// `mono16`: millimetres, 0 = no data (same pixels as 16UC1).
    Mono16Millimetres,
}

impl PixelEncoding {
    /// Parses the ROS encoding string; `None` for non-depth encodings.
    pub fn from_ros(name: &str) -> Option<Self> {
        match name {
            "32FC1" => Some(PixelEncoding::Float32Metres),
            "16UC1" => Some(PixelEncoding::Uint16Millimetres),
            "mono16" => Some(PixelEncoding::Mono16Millimetres),
            _ => None,
        }
    }
    pub fn ros_name(self) -> &'static str {
        match self {
            PixelEncoding::Float32Metres => "32FC1",
            PixelEncoding::Uint16Millimetres => "16UC1",
            PixelEncoding::Mono16Millimetres => "mono16",
        }
    }
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            PixelEncoding::Float32Metres => 4,
            _ => 2,
        }
    }
}

/// 32FC1 little-endian pixel bytes (step = width * 4) of metres.
pub fn encode_32fc1_le(metres: &[f32]) -> Vec<u8> {
    let mut out = Vec::with_capacity(metres.len() * 4);
    for m in metres {
        out.extend_from_slice(&m.to_le_bytes());
    }
    out
}

/// An image message as it is on the wire, pixels undecoded.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RawImage {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: bool,
    pub step: u32,
    pub data: Vec<u8>,
}

/// A compressed image message: `sensor_msgs/CompressedImage` (ROS 1 and ROS 2) or
/// `foxglove.CompressedImage`; `format` as the message says it (e.g. `"16UC1; compressedDepth png"`,
/// `"png"`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    pub data: Vec<u8>,
}

/// What an image channel carries: its wire family, and whether its messages are compressed
/// images (whose pixels [`compressed_depth::decompress`] decodes) rather than raw ones.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ImageChannel {
    pub family: ImageFamily,
    pub compressed: bool,
}

/// Camera info / calibration. `k` is the row-major 3x3 camera matrix.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
}

impl CameraInfo {
    /// The CameraInfo of a distortion-free pinhole camera (`plumb_bob`, all coefficients 0).
    pub fn pinhole(k: &crate::Intrinsics, header: Header) -> Self {
        CameraInfo {
            header,
            height: k.height,
            width: k.width,
            distortion_model: "plumb_bob".to_string(),
            d: vec![0.0; 5],
            k: [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            binning_x: 0,
            binning_y: 0,
        }
    }
}

/// A latent code of one depth frame (dce's own message).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Latent {
    pub header: Header,
    pub model_id: String,
    pub mean: Vec<f32>,
    pub log_variance: Vec<f32>,
}

/// What kind of output channel a schema is wanted for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SchemaKind {
    Image,
    CameraInfo,
    Latent,
    /// `dce encode --audit`'s per-frame record (JSON in every family).
    Audit,
}

/// The family of an image channel, from its schema name and message encoding; `None` when the
/// channel is not an image dce knows.
pub fn image_family(schema_name: &str, message_encoding: &str) -> Option<ImageFamily> {
    match (schema_name, message_encoding) {
        ("sensor_msgs/msg/Image" | "sensor_msgs/Image", "cdr") => Some(ImageFamily::Ros2Cdr),
        ("sensor_msgs/Image" | "sensor_msgs/msg/Image", "ros1") => Some(ImageFamily::Ros1),
        ("foxglove.RawImage", "protobuf") => Some(ImageFamily::FoxgloveProtobuf),
        ("foxglove.RawImage", "json") => Some(ImageFamily::FoxgloveJson),
        _ => None,
    }
}

/// The family of a compressed image channel (`sensor_msgs/msg/CompressedImage`,
/// `sensor_msgs/CompressedImage`, `foxglove.CompressedImage`), from its schema name and message
/// encoding.
pub fn compressed_image_family(schema_name: &str, message_encoding: &str) -> Option<ImageFamily> {
    match (schema_name, message_encoding) {
        ("sensor_msgs/msg/CompressedImage" | "sensor_msgs/CompressedImage", "cdr") => {
            Some(ImageFamily::Ros2Cdr)
        }
        ("sensor_msgs/CompressedImage" | "sensor_msgs/msg/CompressedImage", "ros1") => {
            Some(ImageFamily::Ros1)
        }
        ("foxglove.CompressedImage", "protobuf") => Some(ImageFamily::FoxgloveProtobuf),
        ("foxglove.CompressedImage", "json") => Some(ImageFamily::FoxgloveJson),
        _ => None,
    }
}

/// What an image channel carries (raw or compressed images, and their family); `None` when the
/// channel is not an image dce knows.
pub fn image_channel(schema_name: &str, message_encoding: &str) -> Option<ImageChannel> {
    if let Some(family) = image_family(schema_name, message_encoding) {
        return Some(ImageChannel {
            family,
            compressed: false,
        });
    }
    compressed_image_family(schema_name, message_encoding).map(|family| ImageChannel {
        family,
        compressed: true,
    })
}

/// The family of a camera info channel (`sensor_msgs/msg/CameraInfo`, `sensor_msgs/CameraInfo`,
/// `foxglove.CameraCalibration`), from its schema name and message encoding.
pub fn camera_info_family(schema_name: &str, message_encoding: &str) -> Option<ImageFamily> {
    match (schema_name, message_encoding) {
        ("sensor_msgs/msg/CameraInfo" | "sensor_msgs/CameraInfo", "cdr") => {
            Some(ImageFamily::Ros2Cdr)
        }
        ("sensor_msgs/CameraInfo" | "sensor_msgs/msg/CameraInfo", "ros1") => {
            Some(ImageFamily::Ros1)
        }
        ("foxglove.CameraCalibration", "protobuf") => Some(ImageFamily::FoxgloveProtobuf),
        ("foxglove.CameraCalibration", "json") => Some(ImageFamily::FoxgloveJson),
        _ => None,
    }
}

/// Decodes one image message; the pixels stay as bytes (see `DepthImage::from_pixels`).
pub fn decode_image(family: ImageFamily, data: &[u8]) -> Result<RawImage> {
    match family {
        ImageFamily::Ros2Cdr => cdr::decode_image(data),
        ImageFamily::Ros1 => ros1::decode_image(data),
        ImageFamily::FoxgloveProtobuf => protobuf::decode_image(data),
        ImageFamily::FoxgloveJson => json::decode_image(data),
    }
}

/// Decodes one compressed image message; the pixels stay compressed.
pub fn decode_compressed_image(family: ImageFamily, data: &[u8]) -> Result<CompressedImage> {
    match family {
        ImageFamily::Ros2Cdr => cdr::decode_compressed_image(data),
        ImageFamily::Ros1 => ros1::decode_compressed_image(data),
        ImageFamily::FoxgloveProtobuf => protobuf::decode_compressed_image(data),
        ImageFamily::FoxgloveJson => json::decode_compressed_image(data),
    }
}

/// One image message of `channel` as a [`RawImage`]: a raw image as it is, a compressed one
/// with its depth pixels decoded (16UC1/mono16 or 32FC1, little-endian, rows unpadded). The
/// one place every reader of depth frames decodes them.
pub fn decode_depth_image(channel: ImageChannel, data: &[u8]) -> Result<RawImage> {
    if channel.compressed {
        let message = decode_compressed_image(channel.family, data)?;
        compressed_depth::decompress(channel.family, &message)
    } else {
        decode_image(channel.family, data)
    }
}

/// Decodes one camera info / calibration message.
pub fn decode_camera_info(family: ImageFamily, data: &[u8]) -> Result<CameraInfo> {
    match family {
        ImageFamily::Ros2Cdr => cdr::decode_camera_info(data),
        ImageFamily::Ros1 => ros1::decode_camera_info(data),
        ImageFamily::FoxgloveProtobuf => protobuf::decode_camera_info(data),
        ImageFamily::FoxgloveJson => json::decode_camera_info(data),
    }
}

/// Encodes an image in `family` (CDR little-endian for ROS 2). Foxglove images have no byte-order
/// field and are little-endian by definition, so big-endian `16UC1`/`mono16`/`32FC1` pixels are
/// swapped to little-endian there. ROS 1 and Foxglove drop the fields their format lacks (ROS 2
/// and Foxglove have no `seq`, Foxglove no `is_bigendian`).
pub fn encode_image(family: ImageFamily, image: &RawImage) -> Vec<u8> {
    match family {
        ImageFamily::Ros2Cdr => cdr::encode_image_with(image, false),
        ImageFamily::Ros1 => ros1::encode_image(image),
        ImageFamily::FoxgloveProtobuf => protobuf::encode_image(little_endian(image).as_ref()),
        ImageFamily::FoxgloveJson => json::encode_image(little_endian(image).as_ref()),
    }
}

/// Encodes camera info in `family`. Foxglove calibrations have no binning (read back as 0) and
/// the region of interest is written as the full image in the ROS families.
pub fn encode_camera_info(family: ImageFamily, info: &CameraInfo) -> Vec<u8> {
    match family {
        ImageFamily::Ros2Cdr => cdr::encode_camera_info_with(info, false),
        ImageFamily::Ros1 => ros1::encode_camera_info(info),
        ImageFamily::FoxgloveProtobuf => protobuf::encode_camera_info(info),
        ImageFamily::FoxgloveJson => json::encode_camera_info(info),
    }
}

/// A ROS 2 image as big-endian CDR (encapsulation `00 00`), as some DDS vendors write it.
pub fn encode_image_big_endian(image: &RawImage) -> Vec<u8> {
    cdr::encode_image_with(image, true)
}

/// ROS 2 camera info as big-endian CDR.
pub fn encode_camera_info_big_endian(info: &CameraInfo) -> Vec<u8> {
    cdr::encode_camera_info_with(info, true)
}

/// Encodes a latent code: ROS 2 CDR of `dce_msgs/msg/Latent`, ROS 1 serialization of
/// `dce_msgs/Latent`, and for both Foxglove families JSON per `dce.Latent` (there is no
/// published protobuf schema for it; [`message_encoding`] says `json`).
pub fn encode_latent(family: ImageFamily, latent: &Latent) -> Vec<u8> {
    match family {
        ImageFamily::Ros2Cdr => cdr::encode_latent(latent),
        ImageFamily::Ros1 => ros1::encode_latent(latent),
        ImageFamily::FoxgloveProtobuf | ImageFamily::FoxgloveJson => json::encode_latent(latent),
    }
}

/// Decodes a latent code written by [`encode_latent`] for the same family.
pub fn decode_latent(family: ImageFamily, data: &[u8]) -> Result<Latent> {
    match family {
        ImageFamily::Ros2Cdr => cdr::decode_latent(data),
        ImageFamily::Ros1 => ros1::decode_latent(data),
        ImageFamily::FoxgloveProtobuf | ImageFamily::FoxgloveJson => json::decode_latent(data),
    }
}

/// The image with little-endian pixels: borrowed when it already is (or its encoding has no
/// multi-byte samples dce knows), swapped otherwise.
fn little_endian(image: &RawImage) -> std::borrow::Cow<'_, RawImage> {
    let sample_bytes = match image.encoding.as_str() {
        "16UC1" | "mono16" | "16SC1" => 2,
        "32FC1" | "32SC1" => 4,
        "64FC1" => 8,
        _ => 1,
    };
    if !image.is_bigendian || sample_bytes == 1 {
        return std::borrow::Cow::Borrowed(image);
    }
    let mut swapped = image.clone();
    swapped.is_bigendian = false;
    // Swap row by row: padding at the end of a row need not be a whole number of samples.
    let row_bytes = (image.width as usize).saturating_mul(sample_bytes);
    let step = (image.step as usize).max(row_bytes).max(1);
    for row in swapped.data.chunks_mut(step) {
        let pixels = row_bytes.min(row.len());
        row[..pixels]
            .chunks_exact_mut(sample_bytes)
            .for_each(|s| s.reverse());
    }
    std::borrow::Cow::Owned(swapped)
}

#[cfg(test)]
mod tests;
