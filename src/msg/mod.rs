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
}
