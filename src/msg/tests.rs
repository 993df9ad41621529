//! Byte-exact tests on hand-built messages, round trips, and bad input.

use super::*;
use crate::Error;

fn header(seq: u32, sec: i64, nsec: u32, frame_id: &str) -> Header {
    Header {
        seq,
        stamp_sec: sec,
        stamp_nsec: nsec,
        frame_id: frame_id.into(),
    }
}

fn sample_image() -> RawImage {
    RawImage {
        header: header(0, 1, 2, "cam"),
        height: 2,
        width: 3,
        encoding: "16UC1".into(),
        is_bigendian: false,
        step: 6,
        data: (1..=12).collect(),
    }
}

fn sample_info() -> CameraInfo {
    CameraInfo {
        header: header(0, 5, 6, "c"),
        height: 12,
        width: 16,
        distortion_model: "plumb_bob".into(),
        d: vec![0.1, -0.2, 0.0, 0.0, 0.05],
        k: [10.0, 0.0, 8.0, 0.0, 11.0, 6.0, 0.0, 0.0, 1.0],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [10.0, 0.0, 8.0, 0.0, 0.0, 11.0, 6.0, 0.0, 0.0, 0.0, 1.0, 0.0],
        binning_x: 1,
        binning_y: 2,
    }
}

fn sample_latent() -> Latent {
    Latent {
        header: header(3, 7, 8, "cam"),
        model_id: "dce-128@abc".into(),
        mean: vec![0.5, -1.25, 3.0e-3],
        log_variance: vec![-2.0, 0.0, 1.5],
    }
}

fn decode_err(result: Result<impl std::fmt::Debug>) -> String {
    match result {
        Err(Error::Decode(reason)) => reason,
        other => panic!("expected a decode error, got {other:?}"),
    }
}

/// Tiny deterministic generator for the garbage tests.
fn lcg_bytes(seed: u64, len: usize) -> Vec<u8> {
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..len)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 33) as u8
        })
        .collect()
}

// ---------------------------------------------------------------- ROS 2 CDR

/// sensor_msgs/msg/Image, little-endian CDR, with every padding byte spelled out.
fn cdr_image_le_bytes() -> Vec<u8> {
    let mut b = vec![0x00, 0x01, 0x00, 0x00];
    b.extend([1, 0, 0, 0]); // stamp.sec, body offset 0
    b.extend([2, 0, 0, 0]); // stamp.nanosec
    b.extend([4, 0, 0, 0]); // frame_id length incl. NUL
    b.extend(b"cam\0");
    b.extend([2, 0, 0, 0]); // height, offset 16
    b.extend([3, 0, 0, 0]); // width
    b.extend([6, 0, 0, 0]); // encoding length
    b.extend(b"16UC1\0"); // offsets 28..34
    b.push(0); // is_bigendian at 34
    b.push(0); // padding to 36
    b.extend([6, 0, 0, 0]); // step
    b.extend([12, 0, 0, 0]); // data length
    b.extend(1..=12u8);
    b
}

#[test]
fn cdr_image_le_decodes_and_encodes_byte_exact() {
    let bytes = cdr_image_le_bytes();
    assert_eq!(bytes.len(), 60);
    let image = decode_image(ImageFamily::Ros2Cdr, &bytes).unwrap();
    assert_eq!(image, sample_image());
    assert_eq!(encode_image(ImageFamily::Ros2Cdr, &image), bytes);
}

#[test]
fn cdr_image_be_decodes_and_encodes_byte_exact() {
    let mut b = vec![0x00, 0x00, 0x00, 0x00];
    b.extend([0, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0, 4]);
    b.extend(b"cam\0");
    b.extend([0, 0, 0, 2, 0, 0, 0, 3, 0, 0, 0, 6]);
    b.extend(b"16UC1\0");
    b.extend([0, 0]);
    b.extend([0, 0, 0, 6, 0, 0, 0, 12]);
    b.extend(1..=12u8);
    let image = decode_image(ImageFamily::Ros2Cdr, &b).unwrap();
    assert_eq!(image, sample_image());
    assert_eq!(encode_image_big_endian(&image), b);
}

/// CameraInfo in little-endian CDR; doubles are aligned to 8 from the end of the header.
fn cdr_info_le_bytes() -> Vec<u8> {
    let info = sample_info();
    let mut b = vec![0x00, 0x01, 0x00, 0x00];
    b.extend(5i32.to_le_bytes());
    b.extend(6u32.to_le_bytes());
    b.extend(2u32.to_le_bytes());
    b.extend(b"c\0"); // 12..14
    b.extend([0, 0]); // pad to 16
    b.extend(12u32.to_le_bytes());
    b.extend(16u32.to_le_bytes());
    b.extend(10u32.to_le_bytes()); // 24
    b.extend(b"plumb_bob\0"); // 28..38
    b.extend([0, 0]); // pad to 40
    b.extend(5u32.to_le_bytes()); // d count, 40..44
    b.extend([0, 0, 0, 0]); // pad to 48
    for v in info.d.iter().chain(&info.k).chain(&info.r).chain(&info.p) {
        b.extend(v.to_le_bytes());
    }
    assert_eq!(b.len() - 4, 328);
    b.extend(1u32.to_le_bytes());
    b.extend(2u32.to_le_bytes());
    b.extend([0u8; 16]); // roi offsets and size
    b.push(0); // roi.do_rectify
    b
}

#[test]
fn cdr_camera_info_decodes_and_encodes_byte_exact() {
    let bytes = cdr_info_le_bytes();
    let info = decode_camera_info(ImageFamily::Ros2Cdr, &bytes).unwrap();
    assert_eq!(info, sample_info());
    assert_eq!(encode_camera_info(ImageFamily::Ros2Cdr, &info), bytes);
}

#[test]
fn cdr_camera_info_big_endian_round_trips() {
    let info = sample_info();
    let bytes = encode_camera_info_big_endian(&info);
    assert_eq!(&bytes[..4], &[0, 0, 0, 0]);
    // d[0] = 0.1 sits at body offset 48, big-endian.
    assert_eq!(&bytes[52..60], &0.1f64.to_be_bytes());
    assert_eq!(
        decode_camera_info(ImageFamily::Ros2Cdr, &bytes).unwrap(),
        info
    );
}

#[test]
fn cdr2_aligns_doubles_to_four() {
    // Plain CDR2 (0x0007): the same CameraInfo without the 4 padding bytes before d[0].
    let le = cdr_info_le_bytes();
    let mut b = vec![0x00, 0x07, 0x00, 0x00];
    b.extend(&le[4..48]);
    b.extend(&le[52..]);
    assert_eq!(
        decode_camera_info(ImageFamily::Ros2Cdr, &b).unwrap(),
        sample_info()
    );
}

#[test]
fn cdr_empty_string_with_zero_length_is_accepted() {
    let mut b = vec![0x00, 0x01, 0x00, 0x00];
    b.extend([0, 0, 0, 0, 0, 0, 0, 0]); // stamp
    b.extend([0, 0, 0, 0]); // frame_id length 0 (not strictly valid CDR)
    b.extend([1, 0, 0, 0, 1, 0, 0, 0]); // height, width
    b.extend([6, 0, 0, 0]);
    b.extend(b"32FC1\0");
    b.extend([0, 0]);
    b.extend([4, 0, 0, 0, 4, 0, 0, 0]);
    b.extend(1.5f32.to_le_bytes());
    let image = decode_image(ImageFamily::Ros2Cdr, &b).unwrap();
    assert_eq!(image.header.frame_id, "");
    assert_eq!(image.encoding, "32FC1");
    assert_eq!(image.data, 1.5f32.to_le_bytes());
}

#[test]
fn cdr_truncation_at_every_length_is_an_error() {
    let image = cdr_image_le_bytes();
    for len in 0..image.len() {
        assert!(
            decode_image(ImageFamily::Ros2Cdr, &image[..len]).is_err(),
            "len {len}"
        );
    }
    let info = cdr_info_le_bytes();
    for len in 0..info.len() {
        assert!(
            decode_camera_info(ImageFamily::Ros2Cdr, &info[..len]).is_err(),
            "len {len}"
        );
    }
}

#[test]
fn cdr_errors_name_field_offset_and_lengths() {
    assert_eq!(
        decode_err(decode_image(ImageFamily::Ros2Cdr, &[0, 1])),
        "CDR: message has 2 bytes, shorter than the 4-byte encapsulation header"
    );
    assert!(
        decode_err(decode_image(ImageFamily::Ros2Cdr, &[0, 2, 0, 0]))
            .contains("unsupported encapsulation 0x0002")
    );

    // A data length far past the message: refused before any allocation.
    let mut bytes = cdr_image_le_bytes();
    bytes[44..48].copy_from_slice(&u32::MAX.to_le_bytes());
    assert_eq!(
        decode_err(decode_image(ImageFamily::Ros2Cdr, &bytes)),
        "CDR: field `data` at byte offset 44 has 4294967295 items of 1 bytes but only 12 bytes \
         remain (message is 60 bytes)"
    );

    let mut bytes = cdr_info_le_bytes();
    bytes[44..48].copy_from_slice(&100_000_000u32.to_le_bytes());
    let reason = decode_err(decode_camera_info(ImageFamily::Ros2Cdr, &bytes));
    assert!(
        reason.starts_with("CDR: field `d` at byte offset 44 has 100000000 items of 8 bytes"),
        "{reason}"
    );

    let bytes = cdr_image_le_bytes();
    assert_eq!(
        decode_err(decode_image(ImageFamily::Ros2Cdr, &bytes[..41])),
        "CDR: field `step` at byte offset 40 needs 4 bytes but only 1 remain (message is 41 bytes)"
    );

    let mut bytes = cdr_image_le_bytes();
    bytes[16] = 0xff; // inside frame_id
    assert!(decode_err(decode_image(ImageFamily::Ros2Cdr, &bytes))
        .starts_with("CDR: string `header.frame_id` at byte offset 12 is not UTF-8"));
}

#[test]
fn cdr_latent_round_trips() {
    let latent = sample_latent();
    let bytes = encode_latent(ImageFamily::Ros2Cdr, &latent);
    let back = decode_latent(ImageFamily::Ros2Cdr, &bytes).unwrap();
    // ROS 2 headers have no seq.
    assert_eq!(
        back,
        Latent {
            header: header(0, 7, 8, "cam"),
            ..latent
        }
    );
}

// ---------------------------------------------------------------- ROS 1

fn ros1_image_bytes() -> Vec<u8> {
    let mut b = Vec::new();
    b.extend(7u32.to_le_bytes()); // seq
    b.extend(1u32.to_le_bytes()); // secs
    b.extend(2u32.to_le_bytes()); // nsecs
    b.extend(3u32.to_le_bytes());
    b.extend(b"cam"); // no NUL, no padding
    b.extend(2u32.to_le_bytes());
    b.extend(3u32.to_le_bytes());
    b.extend(6u32.to_le_bytes());
    b.extend(b"mono16");
    b.push(1); // is_bigendian
    b.extend(8u32.to_le_bytes()); // step: 2 bytes of row padding
    b.extend(16u32.to_le_bytes());
    b.extend(1..=16u8);
    b
}

#[test]
fn ros1_image_decodes_and_encodes_byte_exact() {
    let bytes = ros1_image_bytes();
    let image = decode_image(ImageFamily::Ros1, &bytes).unwrap();
    let expected = RawImage {
        header: header(7, 1, 2, "cam"),
        height: 2,
        width: 3,
        encoding: "mono16".into(),
        is_bigendian: true,
        step: 8,
        data: (1..=16).collect(),
    };
    assert_eq!(image, expected);
    assert_eq!(encode_image(ImageFamily::Ros1, &image), bytes);
}

#[test]
fn ros1_camera_info_decodes_and_encodes_byte_exact() {
    let info = CameraInfo {
        header: header(9, 5, 6, "c"),
        ..sample_info()
    };
    let mut b = Vec::new();
    b.extend(9u32.to_le_bytes());
    b.extend(5u32.to_le_bytes());
    b.extend(6u32.to_le_bytes());
    b.extend(1u32.to_le_bytes());
    b.extend(b"c");
    b.extend(12u32.to_le_bytes());
    b.extend(16u32.to_le_bytes());
    b.extend(9u32.to_le_bytes());
    b.extend(b"plumb_bob");
    b.extend(5u32.to_le_bytes()); // D count; K, R, P are fixed arrays without counts
    for v in info.d.iter().chain(&info.k).chain(&info.r).chain(&info.p) {
        b.extend(v.to_le_bytes());
    }
    b.extend(1u32.to_le_bytes());
    b.extend(2u32.to_le_bytes());
    b.extend([0u8; 17]);
    assert_eq!(decode_camera_info(ImageFamily::Ros1, &b).unwrap(), info);
    assert_eq!(encode_camera_info(ImageFamily::Ros1, &info), b);
    for len in 0..b.len() {
        assert!(
            decode_camera_info(ImageFamily::Ros1, &b[..len]).is_err(),
            "len {len}"
        );
    }
}

#[test]
fn ros1_errors_name_field_offset_and_lengths() {
    let mut bytes = ros1_image_bytes();
    let at = bytes.len() - 16 - 4;
    bytes[at..at + 4].copy_from_slice(&17u32.to_le_bytes());
    assert_eq!(
        decode_err(decode_image(ImageFamily::Ros1, &bytes)),
        format!(
            "ROS 1: field `data` at byte offset {at} has 17 items of 1 bytes but only 16 bytes \
             remain (message is {} bytes)",
            bytes.len()
        )
    );
    assert_eq!(
        decode_err(decode_image(ImageFamily::Ros1, &[1, 0, 0])),
        "ROS 1: field `header.seq` at byte offset 0 needs 4 bytes but only 3 remain (message is 3 bytes)"
    );
}

#[test]
fn ros1_latent_round_trips_with_seq() {
    let latent = sample_latent();
    let bytes = encode_latent(ImageFamily::Ros1, &latent);
    assert_eq!(&bytes[..4], &3u32.to_le_bytes());
    assert_eq!(decode_latent(ImageFamily::Ros1, &bytes).unwrap(), latent);
}

#[test]
fn ros1_time_saturates_instead_of_wrapping() {
    let image = RawImage {
        header: header(0, -5, 0, ""),
        ..sample_image()
    };
    let back = decode_image(ImageFamily::Ros1, &encode_image(ImageFamily::Ros1, &image)).unwrap();
    assert_eq!(back.header.stamp_sec, 0);
}

// ---------------------------------------------------------------- Foxglove protobuf

fn proto_image_bytes() -> Vec<u8> {
    let mut b = vec![0x0a, 0x04, 0x08, 0x01, 0x10, 0x02]; // timestamp {seconds: 1, nanos: 2}
    b.extend([0x15, 3, 0, 0, 0]); // width, fixed32
    b.extend([0x1d, 2, 0, 0, 0]); // height
    b.extend([0x22, 5]);
    b.extend(b"16UC1"); // encoding
    b.extend([0x2d, 6, 0, 0, 0]); // step
    b.extend([0x32, 12]);
    b.extend(1..=12u8); // data
    b.extend([0x3a, 3]);
    b.extend(b"cam"); // frame_id
    b
}

#[test]
fn protobuf_image_decodes_and_encodes_byte_exact() {
    let bytes = proto_image_bytes();
    let image = decode_image(ImageFamily::FoxgloveProtobuf, &bytes).unwrap();
    assert_eq!(image, sample_image());
    assert_eq!(encode_image(ImageFamily::FoxgloveProtobuf, &image), bytes);
}

#[test]
fn protobuf_reads_varints_unknown_fields_and_any_field_order() {
    let mut b = vec![0x3a, 1, b'x']; // frame_id first
    b.extend([0x10, 0x80, 0x01]); // width as varint 128
    b.extend([0xa0, 0x06, 0x2a]); // unknown field 100, varint
    b.extend([0xaa, 0x06, 2, 0xde, 0xad]); // unknown field 101, bytes
    b.extend([0x1d, 1, 0, 0, 0]);
    b.extend([0x0a, 0x0b, 0x08]);
    b.extend([0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x01]); // seconds = -1
    let image = decode_image(ImageFamily::FoxgloveProtobuf, &b).unwrap();
    assert_eq!(image.header.frame_id, "x");
    assert_eq!((image.width, image.height), (128, 1));
    assert_eq!(image.header.stamp_sec, -1);
    assert!(image.data.is_empty());
}

#[test]
fn protobuf_camera_calibration_decodes_packed_and_unpacked() {
    let info = sample_info();
    let expected = CameraInfo {
        binning_x: 0,
        binning_y: 0,
        ..info.clone()
    };
    let bytes = encode_camera_info(ImageFamily::FoxgloveProtobuf, &info);
    assert_eq!(
        decode_camera_info(ImageFamily::FoxgloveProtobuf, &bytes).unwrap(),
        expected
    );

    // Hand-built: K unpacked (nine fixed64 fields), no R or P, width/height fixed32.
    let mut b = vec![0x0a, 0x00, 0x15, 16, 0, 0, 0, 0x1d, 12, 0, 0, 0];
    for v in info.k {
        b.push(0x31); // field 6, wire type 1
        b.extend(v.to_le_bytes());
    }
    b.extend([0x4a, 1, b'c']);
    let decoded = decode_camera_info(ImageFamily::FoxgloveProtobuf, &b).unwrap();
    assert_eq!(decoded.k, info.k);
    assert_eq!((decoded.width, decoded.height), (16, 12));
    assert_eq!(decoded.r, [0.0; 9]);
    assert_eq!(decoded.header.frame_id, "c");
}

#[test]
fn protobuf_errors_are_precise() {
    // K with 8 values.
    let mut b = vec![0x32, 64];
    b.extend([0u8; 64]);
    assert_eq!(
        decode_err(decode_camera_info(ImageFamily::FoxgloveProtobuf, &b)),
        "protobuf foxglove.CameraCalibration: field `K` has 8 values, expected 9"
    );
    // A length past the end.
    assert_eq!(
        decode_err(decode_image(
            ImageFamily::FoxgloveProtobuf,
            &[0x32, 0x80, 0x80, 0x04, 1, 2]
        )),
        "protobuf foxglove.RawImage: at byte offset 4 of 6: length-delimited field 6 needs 65536 \
         bytes but only 2 remain"
    );
    // A varint that never ends.
    assert!(decode_err(decode_image(
        ImageFamily::FoxgloveProtobuf,
        &[0x10, 0xff, 0xff]
    ))
    .contains("varint runs past the end"));
    // Group wire types are not used by proto3.
    assert!(
        decode_err(decode_image(ImageFamily::FoxgloveProtobuf, &[0x13]))
            .contains("field 2 has unsupported wire type 3")
    );
    // data given as a fixed32.
    assert!(decode_err(decode_image(
        ImageFamily::FoxgloveProtobuf,
        &[0x35, 0, 0, 0, 0]
    ))
    .contains("field `data` has the wrong wire type"));
    // Negative nanos.
    let mut b = vec![0x0a, 11, 0x10];
    b.extend([0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x01]);
    assert!(decode_err(decode_image(ImageFamily::FoxgloveProtobuf, &b)).contains("nanos -1"));
    // Truncating a valid message inside a field is an error.
    let bytes = proto_image_bytes();
    for len in [1, 3, 7, 10, 20, 30, bytes.len() - 1] {
        assert!(
            decode_image(ImageFamily::FoxgloveProtobuf, &bytes[..len]).is_err(),
            "len {len}"
        );
    }
}

#[test]
fn foxglove_big_endian_pixels_are_swapped_to_little_endian() {
    let image = RawImage {
        encoding: "16UC1".into(),
        is_bigendian: true,
        width: 2,
        height: 2,
        step: 5, // one odd padding byte per row
        data: vec![0x01, 0x02, 0x03, 0x04, 0xee, 0x05, 0x06, 0x07, 0x08, 0xee],
        ..RawImage::default()
    };
    for family in [ImageFamily::FoxgloveProtobuf, ImageFamily::FoxgloveJson] {
        let back = decode_image(family, &encode_image(family, &image)).unwrap();
        assert!(!back.is_bigendian);
        assert_eq!(
            back.data,
            vec![0x02, 0x01, 0x04, 0x03, 0xee, 0x06, 0x05, 0x08, 0x07, 0xee]
        );
    }
}

// ---------------------------------------------------------------- Foxglove JSON

#[test]
fn json_image_decodes_foxglove_form() {
    let text = br#"{"timestamp":{"sec":1,"nsec":2},"frame_id":"cam","width":3,"height":2,
        "encoding":"16UC1","step":6,"data":"AQIDBAUGBwgJCgsM"}"#;
    assert_eq!(
        decode_image(ImageFamily::FoxgloveJson, text).unwrap(),
        sample_image()
    );
    let encoded = encode_image(ImageFamily::FoxgloveJson, &sample_image());
    let value: serde_json::Value = serde_json::from_slice(&encoded).unwrap();
    assert_eq!(value["data"], "AQIDBAUGBwgJCgsM");
    assert_eq!(value["timestamp"], serde_json::json!({"sec": 1, "nsec": 2}));
    assert_eq!(
        decode_image(ImageFamily::FoxgloveJson, &encoded).unwrap(),
        sample_image()
    );
}

#[test]
fn json_camera_calibration_round_trips() {
    let info = sample_info();
    let bytes = encode_camera_info(ImageFamily::FoxgloveJson, &info);
    let expected = CameraInfo {
        binning_x: 0,
        binning_y: 0,
        ..info
    };
    assert_eq!(
        decode_camera_info(ImageFamily::FoxgloveJson, &bytes).unwrap(),
        expected
    );
}

#[test]
fn json_errors_name_the_field() {
    let cases: [(&[u8], &str); 6] = [
        (b"[1]", "JSON foxglove.RawImage: top level is not an object"),
        (
            br#"{"width":3}"#,
            "JSON foxglove.RawImage: field `data` is missing",
        ),
        (
            br#"{"width":-3,"height":1,"encoding":"","step":1,"data":""}"#,
            "JSON foxglove.RawImage: field `width` is -3, not an integer in 0..=4294967295",
        ),
        (
            br#"{"width":3,"height":1,"encoding":"","step":1,"data":"AB$="}"#,
            "JSON foxglove.RawImage: field `data` is not base64: byte 0x24 at character 2",
        ),
        (
            br#"{"timestamp":5,"width":3,"height":1,"encoding":"","step":1,"data":""}"#,
            "JSON foxglove.RawImage: field `timestamp` is a number, not {sec, nsec}",
        ),
        (
            br#"{"width":3,"height":1,"encoding":7,"step":1,"data":""}"#,
            "JSON foxglove.RawImage: field `encoding` is a number, not a string",
        ),
    ];
    for (text, expected) in cases {
        assert_eq!(
            decode_err(decode_image(ImageFamily::FoxgloveJson, text)),
            expected
        );
    }
    assert!(
        decode_err(decode_image(ImageFamily::FoxgloveJson, b"{\"wid"))
            .starts_with("JSON foxglove.RawImage: not valid JSON")
    );
    assert_eq!(
        decode_err(decode_camera_info(
            ImageFamily::FoxgloveJson,
            br#"{"width":1,"height":1,"K":[1,2]}"#
        )),
        "JSON foxglove.CameraCalibration: field `K` has 2 values, expected 9"
    );
}

#[test]
fn json_latent_round_trips_and_keeps_nan_as_null() {
    let latent = sample_latent();
    for family in [ImageFamily::FoxgloveJson, ImageFamily::FoxgloveProtobuf] {
        let bytes = encode_latent(family, &latent);
        let back = decode_latent(family, &bytes).unwrap();
        assert_eq!(
            back,
            Latent {
                header: header(0, 7, 8, "cam"),
                ..latent.clone()
            }
        );
    }
    let text = String::from_utf8(encode_latent(ImageFamily::FoxgloveJson, &latent)).unwrap();
    assert!(text.contains(r#""mean":[0.5,-1.25,0.003]"#), "{text}");
    let nan = Latent {
        mean: vec![f32::NAN],
        ..latent
    };
    let back = decode_latent(
        ImageFamily::FoxgloveJson,
        &encode_latent(ImageFamily::FoxgloveJson, &nan),
    );
    assert!(back.unwrap().mean[0].is_nan());
}

#[test]
fn base64_matches_rfc4648_vectors() {
    let vectors = [
        ("", ""),
        ("f", "Zg=="),
        ("fo", "Zm8="),
        ("foo", "Zm9v"),
        ("foob", "Zm9vYg=="),
        ("fooba", "Zm9vYmE="),
        ("foobar", "Zm9vYmFy"),
    ];
    for (plain, encoded) in vectors {
        assert_eq!(base64_encode(plain.as_bytes()), encoded);
        assert_eq!(base64_decode(encoded).unwrap(), plain.as_bytes());
        assert_eq!(
            base64_decode(encoded.trim_end_matches('=')).unwrap(),
            plain.as_bytes()
        );
    }
    let all: Vec<u8> = (0..=255).collect();
    assert_eq!(base64_decode(&base64_encode(&all)).unwrap(), all);
    assert!(base64_decode("Zm9vY").is_err());
    assert!(base64_decode("Zg===").is_err());
}

// ---------------------------------------------------------------- all families

const FAMILIES: [ImageFamily; 4] = [
    ImageFamily::Ros2Cdr,
    ImageFamily::Ros1,
    ImageFamily::FoxgloveProtobuf,
    ImageFamily::FoxgloveJson,
];

#[test]
fn images_round_trip_in_every_family() {
    let image = RawImage {
        header: header(0, 1_700_000_000, 999_999_999, "camera_depth_optical_frame"),
        height: 12,
        width: 16,
        encoding: "32FC1".into(),
        is_bigendian: false,
        step: 72,
        data: lcg_bytes(1, 72 * 12),
    };
    for family in FAMILIES {
        let back = decode_image(family, &encode_image(family, &image)).unwrap();
        assert_eq!(back, image, "{family:?}");
    }
}

#[test]
fn family_detection() {
    use ImageFamily::*;
    assert_eq!(image_family("sensor_msgs/msg/Image", "cdr"), Some(Ros2Cdr));
    assert_eq!(image_family("sensor_msgs/Image", "ros1"), Some(Ros1));
    assert_eq!(
        image_family("foxglove.RawImage", "protobuf"),
        Some(FoxgloveProtobuf)
    );
    assert_eq!(
        image_family("foxglove.RawImage", "json"),
        Some(FoxgloveJson)
    );
    assert_eq!(image_family("sensor_msgs/msg/CompressedImage", "cdr"), None);
    assert_eq!(image_family("sensor_msgs/msg/Image", "json"), None);
    assert_eq!(image_family("sensor_msgs/msg/CameraInfo", "cdr"), None);
    assert_eq!(
        camera_info_family("sensor_msgs/msg/CameraInfo", "cdr"),
        Some(Ros2Cdr)
    );
    assert_eq!(
        camera_info_family("sensor_msgs/CameraInfo", "ros1"),
        Some(Ros1)
    );
    assert_eq!(
        camera_info_family("foxglove.CameraCalibration", "protobuf"),
        Some(FoxgloveProtobuf)
    );
    assert_eq!(
        camera_info_family("foxglove.CameraCalibration", "json"),
        Some(FoxgloveJson)
    );
    assert_eq!(camera_info_family("foxglove.RawImage", "json"), None);
}

#[test]
fn garbage_never_panics() {
    for seed in 0..300u64 {
        let mut bytes = lcg_bytes(seed, (seed as usize * 7) % 400);
        // Give half of them a valid CDR header so the body decoders run too.
        if seed % 2 == 0 && bytes.len() >= 4 {
            bytes[..4].copy_from_slice(&[0, (seed % 4 == 0) as u8, 0, 0]);
        }
        for family in FAMILIES {
            let _ = decode_image(family, &bytes);
            let _ = decode_camera_info(family, &bytes);
            let _ = decode_latent(family, &bytes);
        }
    }
    // Random flips of valid messages reach deeper fields.
    let valid = [
        (ImageFamily::Ros2Cdr, cdr_info_le_bytes()),
        (ImageFamily::Ros1, ros1_image_bytes()),
        (
            ImageFamily::FoxgloveProtobuf,
            encode_camera_info(ImageFamily::FoxgloveProtobuf, &sample_info()),
        ),
    ];
    for (family, message) in valid {
        for seed in 0..200u64 {
            let mut bytes = message.clone();
            let noise = lcg_bytes(seed, 3);
            let at = noise[0] as usize * bytes.len() / 256;
            bytes[at] ^= noise[1] | 1;
            let _ = decode_image(family, &bytes);
            let _ = decode_camera_info(family, &bytes);
        }
    }
}

// ---------------------------------------------------------------- schemas

#[test]
fn schemas_are_the_embedded_files() {
    use SchemaKind::*;
    let (name, encoding, data) = schema_for(ImageFamily::Ros2Cdr, Image);
    assert_eq!((name, encoding), ("sensor_msgs/msg/Image", "ros2msg"));
    let text = std::str::from_utf8(data).unwrap();
    assert!(text.starts_with("std_msgs/Header header\n"));
    assert!(text.contains(&format!("\n{}\nMSG: std_msgs/Header\n", "=".repeat(80))));
    assert!(text.contains("MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec"));

    let (name, _, data) = schema_for(ImageFamily::Ros2Cdr, CameraInfo);
    assert_eq!(name, "sensor_msgs/msg/CameraInfo");
    assert!(std::str::from_utf8(data)
        .unwrap()
        .contains("float64[9] k\n"));
    assert!(std::str::from_utf8(data)
        .unwrap()
        .contains("MSG: sensor_msgs/RegionOfInterest\n"));

    let (name, encoding, data) = schema_for(ImageFamily::Ros1, CameraInfo);
    assert_eq!((name, encoding), ("sensor_msgs/CameraInfo", "ros1msg"));
    assert!(std::str::from_utf8(data)
        .unwrap()
        .contains("float64[12] P\n"));
    assert!(std::str::from_utf8(data)
        .unwrap()
        .contains("MSG: std_msgs/Header\nuint32 seq\n"));

    assert_eq!(
        schema_for(ImageFamily::Ros2Cdr, Latent).0,
        "dce_msgs/msg/Latent"
    );
    assert_eq!(schema_for(ImageFamily::Ros1, Latent).0, "dce_msgs/Latent");

    for family in [ImageFamily::FoxgloveJson, ImageFamily::FoxgloveProtobuf] {
        let (name, encoding, data) = schema_for(family, Latent);
        assert_eq!((name, encoding), ("dce.Latent", "jsonschema"));
        let value: serde_json::Value = serde_json::from_slice(data).unwrap();
        assert_eq!(value["title"], "dce.Latent");
        assert_eq!(message_encoding(family, Latent), "json");
    }
    for kind in [Image, CameraInfo] {
        let (name, encoding, data) = schema_for(ImageFamily::FoxgloveJson, kind);
        assert_eq!(encoding, "jsonschema");
        let value: serde_json::Value = serde_json::from_slice(data).unwrap();
        assert_eq!(value["title"], name);
    }
    assert_eq!(message_encoding(ImageFamily::Ros2Cdr, Image), "cdr");
    assert_eq!(message_encoding(ImageFamily::Ros1, Latent), "ros1");
    assert_eq!(
        message_encoding(ImageFamily::FoxgloveProtobuf, CameraInfo),
        "protobuf"
    );
}

/// Walks the embedded FileDescriptorSet with our own protobuf reader: the last file must define
/// the message, with the field numbers the decoder uses.
#[test]
fn protobuf_schemas_are_file_descriptor_sets() {
    use protobuf::{ProtoReader, Value};
    fn fields<'a>(bytes: &'a [u8]) -> Vec<(u32, Value<'a>)> {
        let mut r = ProtoReader::new(bytes, "descriptor");
        std::iter::from_fn(|| r.next_field().unwrap()).collect()
    }
    fn bytes_of<'a>(fields: &[(u32, Value<'a>)], number: u32) -> Vec<&'a [u8]> {
        fields
            .iter()
            .filter_map(|(n, v)| match v {
                Value::Bytes(b) if *n == number => Some(*b),
                _ => None,
            })
            .collect()
    }
    let cases = [
        (
            SchemaKind::Image,
            "foxglove.RawImage",
            "foxglove/RawImage.proto",
            "RawImage",
            vec![
                ("timestamp", 1),
                ("frame_id", 7),
                ("width", 2),
                ("height", 3),
                ("encoding", 4),
                ("step", 5),
                ("data", 6),
            ],
        ),
        (
            SchemaKind::CameraInfo,
            "foxglove.CameraCalibration",
            "foxglove/CameraCalibration.proto",
            "CameraCalibration",
            vec![
                ("timestamp", 1),
                ("frame_id", 9),
                ("width", 2),
                ("height", 3),
                ("distortion_model", 4),
                ("D", 5),
                ("K", 6),
                ("R", 7),
                ("P", 8),
            ],
        ),
    ];
    for (kind, schema_name, file_name, message_name, expected_fields) in cases {
        let (name, encoding, data) = schema_for(ImageFamily::FoxgloveProtobuf, kind);
        assert_eq!((name, encoding), (schema_name, "protobuf"));
        let files = bytes_of(&fields(data), 1);
        let names: Vec<&[u8]> = files.iter().map(|f| bytes_of(&fields(f), 1)[0]).collect();
        assert_eq!(
            names,
            [
                b"google/protobuf/timestamp.proto".as_slice(),
                file_name.as_bytes()
            ]
        );
        let file = fields(files[1]);
        assert_eq!(bytes_of(&file, 2), [b"foxglove".as_slice()]); // package
        let message = fields(bytes_of(&file, 4)[0]);
        assert_eq!(bytes_of(&message, 1), [message_name.as_bytes()]);
        let got: Vec<(String, u64)> = bytes_of(&message, 2)
            .into_iter()
            .map(|field| {
                let field = fields(field);
                let name = String::from_utf8(bytes_of(&field, 1)[0].to_vec()).unwrap();
                let number = field.iter().find_map(|(n, v)| match v {
                    Value::Varint(x) if *n == 3 => Some(*x),
                    _ => None,
                });
                (name, number.unwrap())
            })
            .collect();
        let expected: Vec<(String, u64)> = expected_fields
            .iter()
            .map(|(n, x)| (n.to_string(), *x))
            .collect();
        assert_eq!(got, expected);
    }
}

/// Found by the msg_protobuf fuzz target: nanos past i32::MAX decoded, then did not re-encode
/// to the same value (int32 on the wire).
#[test]
fn protobuf_nanos_past_int32_are_an_error() {
    // RawImage { timestamp: { nanos: 2^31 + 5 } }
    let mut nanos = Vec::new();
    let mut v: u64 = (1 << 31) + 5;
    while v >= 0x80 {
        nanos.push((v as u8) | 0x80);
        v >>= 7;
    }
    nanos.push(v as u8);
    let mut ts = vec![0x10];
    ts.extend(nanos);
    let mut data = vec![0x0a, ts.len() as u8];
    data.extend(ts);
    let e = decode_image(ImageFamily::FoxgloveProtobuf, &data)
        .unwrap_err()
        .to_string();
    assert!(e.contains("not an int32"), "{e}");
    let e = decode_camera_info(ImageFamily::FoxgloveProtobuf, &data)
        .unwrap_err()
        .to_string();
    assert!(e.contains("not an int32"), "{e}");
}

/// A 16-bit greyscale PNG of `values` (row order), as the png crate writes it.
fn png16(width: u32, height: u32, values: &[u16]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, width, height);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Sixteen);
    let mut w = enc.write_header().unwrap();
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_be_bytes()).collect();
    w.write_image_data(&bytes).unwrap();
    w.finish().unwrap();
    out
}

/// compressedDepth data: the config header, then the payload.
fn compressed_depth(kind: i32, a: f32, b: f32, payload: &[u8]) -> Vec<u8> {
    let mut data = kind.to_le_bytes().to_vec();
    data.extend(a.to_le_bytes());
    data.extend(b.to_le_bytes());
    data.extend(payload);
    data
}

#[test]
fn compressed_images_decode_in_every_family() {
    let png = png16(2, 1, &[1000, 0]);
    let data = compressed_depth(0, 0.0, 0.0, &png);
    let format = "16UC1; compressedDepth png";
    let h = header(3, 7, 8, "cam");
    // ROS 2: header, format, data in CDR.
    let mut w = cdr::CdrWriter::new(false, 64);
    w.header(&h);
    w.string(format);
    w.byte_seq(&data);
    let ros2 = w.finish();
    // ROS 1: the same fields packed, with seq.
    let mut w = ros1::Ros1Writer::new(64);
    w.header(&h);
    w.string(format);
    w.byte_seq(&data);
    let ros1 = w.finish();
    let mut ros2_header = h.clone();
    ros2_header.seq = 0;
    for (family, bytes, want_header) in [
        (ImageFamily::Ros2Cdr, &ros2, &ros2_header),
        (ImageFamily::Ros1, &ros1, &h),
    ] {
        let c = decode_compressed_image(family, bytes).unwrap();
        assert_eq!(
            (&c.header, c.format.as_str(), &c.data),
            (want_header, format, &data)
        );
        let channel = ImageChannel {
            family,
            compressed: true,
        };
        let raw = decode_depth_image(channel, bytes).unwrap();
        assert_eq!(
            (raw.width, raw.height, raw.encoding.as_str(), raw.step),
            (2, 1, "16UC1", 4)
        );
        assert_eq!(raw.data, [1000u16.to_le_bytes(), [0, 0]].concat());
        assert_eq!(&raw.header, want_header);
        // Cut short: an error naming the field, not a panic.
        let e = decode_depth_image(channel, &bytes[..bytes.len() - 3])
            .unwrap_err()
            .to_string();
        assert!(e.contains("`data`"), "{e}");
    }
    // foxglove.CompressedImage: timestamp = 1, data = 2, format = 3, frame_id = 4.
    let mut proto = vec![0x0a, 4, 0x08, 7, 0x10, 8];
    proto.extend([0x12, png.len() as u8]);
    proto.extend(&png);
    proto.extend([0x1a, 3]);
    proto.extend(b"png");
    proto.extend([0x22, 3]);
    proto.extend(b"cam");
    let json = format!(
        r#"{{"timestamp": {{"sec": 7, "nsec": 8}}, "frame_id": "cam", "format": "png", "data": "{}"}}"#,
        base64_encode(&png)
    );
    for (family, bytes) in [
        (ImageFamily::FoxgloveProtobuf, proto),
        (ImageFamily::FoxgloveJson, json.into_bytes()),
    ] {
        let c = decode_compressed_image(family, &bytes).unwrap();
        assert_eq!(
            (c.format.as_str(), c.data.as_slice()),
            ("png", png.as_slice())
        );
        assert_eq!(c.header, header(0, 7, 8, "cam"));
        let raw = decode_depth_image(
            ImageChannel {
                family,
                compressed: true,
            },
            &bytes,
        )
        .unwrap();
        assert_eq!(raw.encoding, "16UC1");
        assert_eq!(raw.data, [1000u16.to_le_bytes(), [0, 0]].concat());
    }
    assert_eq!(
        image_channel("sensor_msgs/msg/CompressedImage", "cdr"),
        Some(ImageChannel {
            family: ImageFamily::Ros2Cdr,
            compressed: true
        })
    );
    assert_eq!(
        image_channel("sensor_msgs/Image", "ros1"),
        Some(ImageChannel {
            family: ImageFamily::Ros1,
            compressed: false
        })
    );
    assert_eq!(image_channel("foxglove.CompressedVideo", "protobuf"), None);
}

#[test]
fn inverse_depth_is_decoded_as_the_codec_does() {
    // A = 10100, B = -1009 (depth_quantization 100, depth_max 10): q = 0 is no data.
    let (a, b) = (10100.0f32, -1009.0f32);
    let qs = [0u16, 1, 2000, 65535];
    let message = CompressedImage {
        header: Header::default(),
        format: "32FC1; compressedDepth png".into(),
        data: compressed_depth(0, a, b, &png16(4, 1, &qs)),
    };
    let raw = compressed_depth::decompress(ImageFamily::Ros2Cdr, &message).unwrap();
    assert_eq!((raw.encoding.as_str(), raw.step), ("32FC1", 16));
    let got: Vec<f32> = raw
        .data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    assert!(got[0].is_nan());
    for (g, q) in got[1..].iter().zip(&qs[1..]) {
        assert_eq!(g.to_bits(), (a / (*q as f32 - b)).to_bits());
    }
    // q = 1 is depth_max: A / (1 - B) = 10.
    assert_eq!(got[1], 10.0);
}

#[test]
fn bad_compressed_depth_is_an_error_saying_what_is_wrong() {
    let png = png16(2, 2, &[1, 2, 3, 4]);
    let case = |format: &str, data: Vec<u8>| {
        let m = CompressedImage {
            header: Header::default(),
            format: format.into(),
            data,
        };
        compressed_depth::decompress(ImageFamily::Ros1, &m)
            .unwrap_err()
            .to_string()
    };
    let fmt = "16UC1; compressedDepth png";
    let e = case(fmt, compressed_depth(0, 0.0, 0.0, &png[..png.len() / 2]));
    assert!(e.contains("PNG does not decode"), "{e}");
    let e = case(fmt, compressed_depth(3, 0.0, 0.0, &png));
    assert!(e.contains("compression format is 3"), "{e}");
    let e = case(fmt, vec![0; 12]);
    assert!(e.contains("not more than the 12-byte config header"), "{e}");
    let e = case(fmt, compressed_depth(0, 0.0, 0.0, b"not a png at all"));
    assert!(e.contains("PNG does not decode"), "{e}");
    let e = case(
        "32FC1; compressedDepth png",
        compressed_depth(0, f32::NAN, 1.0, &png),
    );
    assert!(e.contains("not an inverse depth quantisation"), "{e}");
    let e = case(
        "16UC1; compressedDepth lzw",
        compressed_depth(0, 0.0, 0.0, &png),
    );
    assert!(e.contains("other than png and rvl"), "{e}");
    // An 8-bit PNG is not depth.
    let mut png8 = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut png8, 1, 1);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().unwrap();
        w.write_image_data(&[9]).unwrap();
    }
    let e = case(fmt, compressed_depth(0, 0.0, 0.0, &png8));
    assert!(e.contains("not 16-bit greyscale"), "{e}");
    // RVL: a size past the cap, a zero size, a short payload.
    let mut rvl = 70_000u32.to_le_bytes().to_vec();
    rvl.extend(70_000u32.to_le_bytes());
    let e = case(
        "16UC1; compressedDepth rvl",
        compressed_depth(0, 0.0, 0.0, &rvl),
    );
    assert!(e.contains("more than dce decodes"), "{e}");
    let e = case(
        "16UC1; compressedDepth rvl",
        compressed_depth(0, 0.0, 0.0, &[0; 8]),
    );
    assert!(e.contains("no pixels"), "{e}");
    let e = case(
        "16UC1; compressedDepth rvl",
        compressed_depth(0, 0.0, 0.0, &[1, 0]),
    );
    assert!(e.contains("8-byte size"), "{e}");
}
