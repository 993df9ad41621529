//! The schema records dce writes for its output channels, embedded from `schemas/` (see
//! schemas/README.md for what each file is and how the protobuf ones are made).

use super::{ImageFamily, SchemaKind};

macro_rules! schema_file {
    ($path:literal) => {
        include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/schemas/", $path))
    };
}

const ROS2_IMAGE: &[u8] = schema_file!("ros2msg/sensor_msgs/msg/Image.msg");
const ROS2_CAMERA_INFO: &[u8] = schema_file!("ros2msg/sensor_msgs/msg/CameraInfo.msg");
const ROS2_LATENT: &[u8] = schema_file!("ros2msg/dce_msgs/msg/Latent.msg");
const ROS1_IMAGE: &[u8] = schema_file!("ros1msg/sensor_msgs/Image.msg");
const ROS1_CAMERA_INFO: &[u8] = schema_file!("ros1msg/sensor_msgs/CameraInfo.msg");
const ROS1_LATENT: &[u8] = schema_file!("ros1msg/dce_msgs/Latent.msg");
const PROTOBUF_RAW_IMAGE: &[u8] = schema_file!("protobuf/foxglove.RawImage.bin");
const PROTOBUF_CAMERA_CALIBRATION: &[u8] = schema_file!("protobuf/foxglove.CameraCalibration.bin");
const JSON_RAW_IMAGE: &[u8] = schema_file!("jsonschema/foxglove.RawImage.json");
const JSON_CAMERA_CALIBRATION: &[u8] = schema_file!("jsonschema/foxglove.CameraCalibration.json");
const JSON_LATENT: &[u8] = schema_file!("jsonschema/dce.Latent.json");
const JSON_AUDIT: &[u8] = schema_file!("jsonschema/dce.CollisionAudit.json");

/// The schema record for an output channel of `kind` in `family`:
/// `(schema name, schema encoding, schema data)`. Latent codes of Foxglove logs are JSON in both
/// Foxglove families (see [`message_encoding`]).
pub fn schema_for(
    family: ImageFamily,
    kind: SchemaKind,
) -> (&'static str, &'static str, &'static [u8]) {
    use ImageFamily::*;
    use SchemaKind::*;
    match (family, kind) {
        (Ros2Cdr, Image) => ("sensor_msgs/msg/Image", "ros2msg", ROS2_IMAGE),
        (Ros2Cdr, CameraInfo) => ("sensor_msgs/msg/CameraInfo", "ros2msg", ROS2_CAMERA_INFO),
        (Ros2Cdr, Latent) => ("dce_msgs/msg/Latent", "ros2msg", ROS2_LATENT),
        (Ros1, Image) => ("sensor_msgs/Image", "ros1msg", ROS1_IMAGE),
        (Ros1, CameraInfo) => ("sensor_msgs/CameraInfo", "ros1msg", ROS1_CAMERA_INFO),
        (Ros1, Latent) => ("dce_msgs/Latent", "ros1msg", ROS1_LATENT),
        (FoxgloveProtobuf, Image) => ("foxglove.RawImage", "protobuf", PROTOBUF_RAW_IMAGE),
        (FoxgloveProtobuf, CameraInfo) => (
            "foxglove.CameraCalibration",
            "protobuf",
            PROTOBUF_CAMERA_CALIBRATION,
        ),
        (FoxgloveJson, Image) => ("foxglove.RawImage", "jsonschema", JSON_RAW_IMAGE),
        (FoxgloveJson, CameraInfo) => (
            "foxglove.CameraCalibration",
            "jsonschema",
            JSON_CAMERA_CALIBRATION,
        ),
        (FoxgloveProtobuf | FoxgloveJson, Latent) => ("dce.Latent", "jsonschema", JSON_LATENT),
        // A record for plots, not a ROS message: JSON in every family.
        (_, Audit) => ("dce.CollisionAudit", "jsonschema", JSON_AUDIT),
    }
}

/// The channel message encoding for messages that [`super::encode_image`],
/// [`super::encode_camera_info`] and [`super::encode_latent`] write for `family` and `kind`.
pub fn message_encoding(family: ImageFamily, kind: SchemaKind) -> &'static str {
    match (family, kind) {
        (_, SchemaKind::Audit) => "json",
        (ImageFamily::Ros2Cdr, _) => "cdr",
        (ImageFamily::Ros1, _) => "ros1",
        (ImageFamily::FoxgloveProtobuf, SchemaKind::Latent) => "json",
        (ImageFamily::FoxgloveProtobuf, _) => "protobuf",
        (ImageFamily::FoxgloveJson, _) => "json",
    }
}
