//! Entry points for the fuzz targets in `fuzz/` and for the regression test that replays their
//! committed corpora (`tests/fuzz_corpus.rs`): one function per decoder that sees outside bytes.
//!
//! Each takes arbitrary bytes and drives the public API the way a command would; any error is
//! fine, a panic (or an allocation sized by an unchecked length) is the bug being hunted.
//! Readers that take a path get the bytes written to a fresh temporary folder per call.

use std::path::Path;

use crate::depth::{DepthImage, PixelEncoding, RangeLimits};
use crate::log::{rewrite, Derived, Log, ReadOptions};
use crate::msg::{self, ImageFamily};

/// A fuzz target's entry point.
pub type Entry = fn(&[u8]);

/// The fuzz targets, by name: (name, entry point).
pub const TARGETS: &[(&str, Entry)] = &[
    ("msg_cdr", msg_cdr),
    ("msg_ros1", msg_ros1),
    ("msg_protobuf", msg_protobuf),
    ("mcap_read", mcap_read),
    ("mcap_rewrite", mcap_rewrite),
    ("bag_ros1", bag_ros1),
    ("bag_ros2", bag_ros2),
];

fn decode_messages(family: ImageFamily, data: &[u8]) {
    if let Ok(raw) = msg::decode_image(family, data) {
        if let Some(encoding) = PixelEncoding::from_ros(&raw.encoding) {
            let _ = DepthImage::from_pixels(
                &raw.data,
                raw.width,
                raw.height,
                raw.step,
                encoding,
                raw.is_bigendian,
                RangeLimits::default(),
            );
        }
        // What decodes re-encodes and decodes to the same message.
        let again = msg::decode_image(family, &msg::encode_image(family, &raw))
            .expect("a re-encoded image decodes");
        assert_eq!(again, raw, "image round trip");
    }
    if let Ok(info) = msg::decode_camera_info(family, data) {
        let _ = crate::log::scan::intrinsics_of(&info);
        let again = msg::decode_camera_info(family, &msg::encode_camera_info(family, &info))
            .expect("a re-encoded camera info decodes");
        // NaN != NaN: compare the bits of what round-trips.
        assert_eq!(
            format!("{again:?}"),
            format!("{info:?}"),
            "camera info round trip"
        );
    }
    let _ = msg::decode_latent(family, data);
    // Compressed images: the message, then its depth pixels (PNG, RVL, inverse depth).
    if let Ok(compressed) = msg::decode_compressed_image(family, data) {
        let _ = msg::compressed_depth::decompress(family, &compressed);
    }
}

/// ROS 2 CDR Image, CompressedImage (and its depth pixels), CameraInfo and Latent decoding.
pub fn msg_cdr(data: &[u8]) {
    decode_messages(ImageFamily::Ros2Cdr, data);
}

/// ROS 1 Image, CompressedImage (and its depth pixels), CameraInfo and Latent decoding.
pub fn msg_ros1(data: &[u8]) {
    decode_messages(ImageFamily::Ros1, data);
}

/// Protobuf `foxglove.RawImage` / `foxglove.CameraCalibration` decoding (JSON rides along: the
/// JSON decoder sees the same bytes).
pub fn msg_protobuf(data: &[u8]) {
    decode_messages(ImageFamily::FoxgloveProtobuf, data);
    if std::str::from_utf8(data).is_ok() {
        let _ = msg::decode_image(ImageFamily::FoxgloveJson, data);
        let _ = msg::decode_camera_info(ImageFamily::FoxgloveJson, data);
        if let Ok(c) = msg::decode_compressed_image(ImageFamily::FoxgloveJson, data) {
            let _ = msg::compressed_depth::decompress(ImageFamily::FoxgloveJson, &c);
        }
    }
}

fn temp_dir() -> Option<tempfile::TempDir> {
    tempfile::Builder::new().prefix("dce-fuzz").tempdir().ok()
}

/// Everything a reading command does with a log: index, streams, channels, every frame, every
/// chunk; without and with `--recover`.
fn read_log(path: &Path) {
    for recover in [false, true] {
        let Ok(log) = Log::open(path) else { return };
        let opts = ReadOptions {
            recover,
            intrinsics: crate::log::IntrinsicsOverride::HfovDeg(90.0),
            ..Default::default()
        };
        let _ = log.channels();
        let _ = log.profile();
        if log.depth_streams(&opts).is_ok() {
            if let Ok(frames) = log.frames(&opts) {
                for item in frames.take(10_000) {
                    if item.is_err() {
                        break;
                    }
                }
            }
        }
        if let Ok(n) = log.chunk_count() {
            for chunk in 0..n.min(64) {
                let _ = log.frames_in_chunk(chunk, &[], &opts);
            }
        }
        let _ = log.lost();
    }
}

/// The MCAP reader: the bytes as an `.mcap` file, read like every reading command does.
pub fn mcap_read(data: &[u8]) {
    let Some(dir) = temp_dir() else { return };
    let path = dir.path().join("in.mcap");
    if std::fs::write(&path, data).is_err() {
        return;
    }
    read_log(&path);
}

/// The rewrite path (`dce collide` / `encode` / `convert`): the bytes as an `.mcap` file
/// rewritten with a derived image per depth frame, with `--recover`; what it writes must read
/// back.
pub fn mcap_rewrite(data: &[u8]) {
    let Some(dir) = temp_dir() else { return };
    let input = dir.path().join("in.mcap");
    let output = dir.path().join("out.mcap");
    if std::fs::write(&input, data).is_err() {
        return;
    }
    let opts = ReadOptions {
        recover: true,
        intrinsics: crate::log::IntrinsicsOverride::HfovDeg(90.0),
        ..Default::default()
    };
    let progress = indicatif::ProgressBar::hidden();
    let transform = |f: &crate::log::DepthFrame| {
        Ok(vec![Derived::Image {
            suffix: "collision".to_string(),
            metres: f.image.depth_m.clone(),
        }])
    };
    let written = rewrite::rewrite(&input, &output, &opts, &[], &transform, &progress).is_ok()
        || rewrite::copy(&input, &output, &opts, &[], &progress).is_ok();
    if written {
        let log = Log::open(&output).expect("dce's output opens");
        log.channels().expect("dce's output reads without damage");
        if let Ok(frames) = log.frames(&ReadOptions {
            intrinsics: crate::log::IntrinsicsOverride::HfovDeg(90.0),
            ..Default::default()
        }) {
            for item in frames {
                item.expect("dce's output reads without damage");
            }
        }
    }
}

/// The ROS 1 bag reader: the bytes as a `.bag` file.
pub fn bag_ros1(data: &[u8]) {
    let Some(dir) = temp_dir() else { return };
    let path = dir.path().join("in.bag");
    if std::fs::write(&path, data).is_err() {
        return;
    }
    read_log(&path);
}

/// Splits a ROS 2 bag fuzz input: `u32 LE length, metadata.yaml, storage file bytes`.
pub fn split_ros2_input(data: &[u8]) -> Option<(&[u8], &[u8])> {
    let len = u32::from_le_bytes(data.get(..4)?.try_into().ok()?) as usize;
    let rest = &data[4..];
    if len > rest.len() {
        return None;
    }
    Some(rest.split_at(len))
}

/// Makes a ROS 2 bag fuzz input from a `metadata.yaml` and one storage file.
pub fn join_ros2_input(yaml: &[u8], storage: &[u8]) -> Vec<u8> {
    let mut out = (yaml.len() as u32).to_le_bytes().to_vec();
    out.extend_from_slice(yaml);
    out.extend_from_slice(storage);
    out
}

/// The ROS 2 bag reader: a bag folder with the input's `metadata.yaml` and its storage bytes
/// as `bag_0.db3`, `bag_0.mcap` and `bag_0.db3.zstd` / `bag_0.mcap.zstd` (whichever the yaml
/// names), plus the storage bytes as a lone `.db3` file.
pub fn bag_ros2(data: &[u8]) {
    let Some((yaml, storage)) = split_ros2_input(data) else {
        return;
    };
    let Some(dir) = temp_dir() else { return };
    let folder = dir.path().join("bag");
    if std::fs::create_dir(&folder).is_err() {
        return;
    }
    let mut ok = std::fs::write(folder.join("metadata.yaml"), yaml).is_ok();
    for name in [
        "bag_0.db3",
        "bag_0.mcap",
        "bag_0.db3.zstd",
        "bag_0.mcap.zstd",
    ] {
        ok &= std::fs::write(folder.join(name), storage).is_ok();
    }
    if !ok {
        return;
    }
    read_log(&folder);
    let lone = dir.path().join("lone.db3");
    if std::fs::write(&lone, storage).is_ok() {
        read_log(&lone);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ros2_input_splits_back() {
        let joined = join_ros2_input(b"yaml", b"db");
        assert_eq!(split_ros2_input(&joined), Some((&b"yaml"[..], &b"db"[..])));
        assert_eq!(split_ros2_input(&[9, 0, 0, 0, 1]), None);
        assert_eq!(split_ros2_input(&[1]), None);
    }

    #[test]
    fn every_target_takes_empty_and_junk_input() {
        for (_, f) in TARGETS {
            f(&[]);
            f(&[0xff; 64]);
            f(b"\x89MCAP0\r\n");
        }
    }
}
