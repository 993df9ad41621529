//! Interop: MCAP files written by independent writers (mcap-ros2-support, mcap-ros1-support,
//! mcap-protobuf-support, Python's mcap + json; see tests/fixtures/make_fixtures.py) decode with
//! dce's codecs to the values listed in tests/fixtures/interop/expected.json.

use std::collections::BTreeMap;
use std::path::PathBuf;

use dce::depth::{DepthImage, PixelClass, PixelEncoding, RangeLimits};
use dce::msg::{self, CameraInfo, ImageFamily, RawImage, SchemaKind};
use serde_json::Value;

fn interop_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/interop")
}

fn expected() -> Value {
    let text = std::fs::read_to_string(interop_dir().join("expected.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

/// One decoded message with where it came from.
struct Record {
    topic: String,
    schema: String,
    message_encoding: String,
    log_time: u64,
    publish_time: u64,
    sequence: u32,
    data: Vec<u8>,
}

fn read_all(file: &str) -> Vec<Record> {
    let bytes = std::fs::read(interop_dir().join(file)).unwrap();
    let options = mcap::read::Options::ValidateChunkCrcs.into();
    mcap::MessageStream::new_with_options(&bytes, options)
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            Record {
                topic: m.channel.topic.clone(),
                schema: m
                    .channel
                    .schema
                    .as_ref()
                    .map(|s| s.name.clone())
                    .unwrap_or_default(),
                message_encoding: m.channel.message_encoding.clone(),
                log_time: m.log_time,
                publish_time: m.publish_time,
                sequence: m.sequence,
                data: m.data.into_owned(),
            }
        })
        .collect()
}

fn family_name(family: ImageFamily) -> String {
    serde_json::to_value(family)
        .unwrap()
        .as_str()
        .unwrap()
        .to_string()
}

fn f64s(value: &Value) -> Vec<f64> {
    value
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect()
}

fn u64_of(value: &Value) -> u64 {
    value.as_u64().unwrap()
}

/// Row-major samples as bits (u32 for 32FC1, u16 value for 16-bit), honouring step and byte order.
fn sample_bits(image: &RawImage) -> Vec<u64> {
    let bpp = if image.encoding == "32FC1" { 4 } else { 2 };
    let mut out = Vec::new();
    for v in 0..image.height as usize {
        let row = &image.data[v * image.step as usize..][..image.width as usize * bpp];
        for sample in row.chunks_exact(bpp) {
            let mut b = sample.to_vec();
            if !image.is_bigendian {
                b.reverse();
            }
            out.push(b.iter().fold(0u64, |acc, &x| (acc << 8) | x as u64));
        }
    }
    out
}

/// Every file, every image and camera info channel: the decoders give exactly the values the
/// independent writer was given.
#[test]
fn interop_fixtures_decode_to_the_written_values() {
    let expected = expected();
    let files = expected["files"].as_object().unwrap();
    assert_eq!(files.len(), 5);
    for (file, entry) in files {
        let records = read_all(file);

        // Channel message counts.
        let mut counts: BTreeMap<&str, u64> = BTreeMap::new();
        for r in &records {
            *counts.entry(&r.topic).or_default() += 1;
        }
        for channel in entry["channels"].as_array().unwrap() {
            let topic = channel["topic"].as_str().unwrap();
            assert_eq!(
                counts.get(topic).copied(),
                Some(u64_of(&channel["messages"])),
                "{file} {topic}"
            );
        }

        for want in entry["images"].as_array().unwrap() {
            let topic = want["topic"].as_str().unwrap();
            let frames = want["frames"].as_array().unwrap();
            let got: Vec<&Record> = records.iter().filter(|r| r.topic == topic).collect();
            assert_eq!(got.len(), frames.len(), "{file} {topic}");
            for (record, frame) in got.iter().zip(frames) {
                let family = msg::image_family(&record.schema, &record.message_encoding)
                    .unwrap_or_else(|| panic!("{file} {topic}: no image family"));
                assert_eq!(family_name(family), want["family"].as_str().unwrap());
                assert_eq!(record.schema, want["schema"].as_str().unwrap());
                assert_eq!(
                    record.message_encoding,
                    want["message_encoding"].as_str().unwrap()
                );
                assert_eq!(record.log_time, u64_of(&frame["log_time_ns"]));
                assert_eq!(record.publish_time, u64_of(&frame["publish_time_ns"]));
                assert_eq!(record.sequence as u64, u64_of(&frame["sequence"]));
                if want["cdr_big_endian"].as_bool().unwrap() {
                    assert_eq!(&record.data[..2], &[0, 0], "{file} {topic}: big-endian CDR");
                }

                let image = msg::decode_image(family, &record.data)
                    .unwrap_or_else(|e| panic!("{file} {topic}: {e}"));
                assert_eq!(image.encoding, want["encoding"].as_str().unwrap());
                assert_eq!(image.width as u64, u64_of(&want["width"]));
                assert_eq!(image.height as u64, u64_of(&want["height"]));
                assert_eq!(image.step as u64, u64_of(&want["step"]));
                assert_eq!(image.is_bigendian, want["is_bigendian"].as_bool().unwrap());
                assert_eq!(
                    image.data.len() as u64,
                    image.step as u64 * image.height as u64
                );
                assert_eq!(image.header.frame_id, want["frame_id"].as_str().unwrap());
                assert_eq!(image.header.seq as u64, u64_of(&frame["seq"]));
                assert_eq!(image.header.stamp_sec as u64, u64_of(&frame["stamp_sec"]));
                assert_eq!(image.header.stamp_nsec as u64, u64_of(&frame["stamp_nsec"]));
                let bits: Vec<u64> = frame["sample_bits"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(u64_of)
                    .collect();
                assert_eq!(sample_bits(&image), bits, "{file} {topic}");
                // Row padding is the writer's, untouched.
                let pad = u64_of(&want["padding_byte"]) as u8;
                let row_bytes =
                    image.width as usize * if image.encoding == "32FC1" { 4 } else { 2 };
                assert!(image.data[row_bytes..image.step as usize]
                    .iter()
                    .all(|&b| b == pad));

                // Re-encoding in the same family gives back the same message (the Foxglove
                // fixtures are little-endian, so nothing is swapped).
                let again = msg::encode_image(family, &image);
                assert_eq!(msg::decode_image(family, &again).unwrap(), image);
            }
        }

        for want in entry["camera_infos"].as_array().unwrap() {
            let topic = want["topic"].as_str().unwrap();
            let got: Vec<&Record> = records.iter().filter(|r| r.topic == topic).collect();
            assert_eq!(
                got.len() as u64,
                u64_of(&want["messages"]),
                "{file} {topic}"
            );
            for record in got {
                let family = msg::camera_info_family(&record.schema, &record.message_encoding)
                    .unwrap_or_else(|| panic!("{file} {topic}: no camera info family"));
                assert_eq!(family_name(family), want["family"].as_str().unwrap());
                assert!(msg::image_family(&record.schema, &record.message_encoding).is_none());
                let info = msg::decode_camera_info(family, &record.data)
                    .unwrap_or_else(|e| panic!("{file} {topic}: {e}"));
                assert_eq!(info.width as u64, u64_of(&want["width"]));
                assert_eq!(info.height as u64, u64_of(&want["height"]));
                assert_eq!(
                    info.distortion_model,
                    want["distortion_model"].as_str().unwrap()
                );
                assert_eq!(info.d, f64s(&want["d"]));
                assert_eq!(info.k.to_vec(), f64s(&want["k"]));
                assert_eq!(info.r.to_vec(), f64s(&want["r"]));
                assert_eq!(info.p.to_vec(), f64s(&want["p"]));
                assert_eq!(info.binning_x as u64, u64_of(&want["binning_x"]));
                assert_eq!(info.binning_y as u64, u64_of(&want["binning_y"]));
                assert_eq!(info.header.frame_id, want["frame_id"].as_str().unwrap());
                let again = msg::encode_camera_info(family, &info);
                assert_eq!(msg::decode_camera_info(family, &again).unwrap(), info);
            }
        }
    }
}

/// The decoded pixels classify as REP 118 says (through the depth module's own decoder).
#[test]
fn interop_pixels_classify_per_rep_118() {
    let limits = RangeLimits {
        min_m: 0.2,
        max_m: 10.0,
    };
    let records = read_all("ros2_32fc1.mcap");
    let big_endian = records
        .iter()
        .find(|r| r.topic == "/camera_be/depth/image_rect_raw")
        .expect("big-endian topic");
    let little_endian = records
        .iter()
        .find(|r| r.topic == "/camera/depth/image_rect_raw")
        .unwrap();
    let mut depths = Vec::new();
    for record in [little_endian, big_endian] {
        let image = msg::decode_image(ImageFamily::Ros2Cdr, &record.data).unwrap();
        let depth = DepthImage::from_pixels(
            &image.data,
            image.width,
            image.height,
            image.step,
            PixelEncoding::from_ros(&image.encoding).unwrap(),
            image.is_bigendian,
            limits,
        )
        .unwrap();
        // Row 0: NaN, +Inf, -Inf, 0, -1, 0.1, 15, 10.
        let classes: Vec<PixelClass> = (0..8).map(|u| depth.class(u, 0)).collect();
        use PixelClass::*;
        assert_eq!(
            classes,
            [NoReturn, NoReturn, Invalid, Invalid, Invalid, Invalid, NoReturn, Valid],
            "{}",
            record.topic
        );
        assert_eq!(depth.get(0, 1), 1.0); // 0.5 + 0.5 * v
        depths.push(depth);
    }
    assert_eq!(format!("{:?}", depths[0]), format!("{:?}", depths[1]));

    let records = read_all("ros1_mono16.mcap");
    for topic in ["/camera/depth/image_raw", "/camera_be/depth/image_raw"] {
        let record = records.iter().find(|r| r.topic == topic).unwrap();
        let image = msg::decode_image(ImageFamily::Ros1, &record.data).unwrap();
        let depth = DepthImage::from_pixels(
            &image.data,
            image.width,
            image.height,
            image.step,
            PixelEncoding::Mono16Millimetres,
            image.is_bigendian,
            limits,
        )
        .unwrap();
        // Row 0: 0 mm, 65535 mm, 150 mm, 20000 mm, 10000 mm.
        let classes: Vec<PixelClass> = (0..5).map(|u| depth.class(u, 0)).collect();
        use PixelClass::*;
        assert_eq!(
            classes,
            [Invalid, NoReturn, Invalid, NoReturn, Valid],
            "{topic}"
        );
        assert_eq!(depth.get(4, 0), 10.0);
        assert_eq!(depth.get(5, 0), (500.0 + 37.0 * 5.0) / 1000.0);
    }
}

/// Bytes dce writes for a family decode in that family, and the schema record names the type
/// that the family detection maps back to the same family.
#[test]
fn written_schemas_map_back_to_their_family() {
    for family in [
        ImageFamily::Ros2Cdr,
        ImageFamily::Ros1,
        ImageFamily::FoxgloveProtobuf,
        ImageFamily::FoxgloveJson,
    ] {
        let (name, _, _) = msg::schema_for(family, SchemaKind::Image);
        let encoding = msg::message_encoding(family, SchemaKind::Image);
        assert_eq!(msg::image_family(name, encoding), Some(family));
        let (name, _, _) = msg::schema_for(family, SchemaKind::CameraInfo);
        let encoding = msg::message_encoding(family, SchemaKind::CameraInfo);
        assert_eq!(msg::camera_info_family(name, encoding), Some(family));
        let info = CameraInfo {
            width: 4,
            height: 3,
            k: [1.0; 9],
            ..CameraInfo::default()
        };
        let back =
            msg::decode_camera_info(family, &msg::encode_camera_info(family, &info)).unwrap();
        assert_eq!(back.k, info.k);
    }
}

/// dce's schemas are what the fixture writers' schemas say, field for field (the ROS text dce
/// embeds lists the same fields in the same order as the independent writers' definitions).
#[test]
fn embedded_ros_schemas_match_the_fixture_writers_fields() {
    fn fields(text: &str) -> Vec<Vec<String>> {
        text.split(&"=".repeat(80))
            .map(|part| {
                part.lines()
                    .map(|l| l.split('#').next().unwrap().trim())
                    .filter(|l| !l.is_empty())
                    .map(|l| l.split_whitespace().collect::<Vec<_>>().join(" "))
                    .collect()
            })
            .collect()
    }
    let bytes = std::fs::read(interop_dir().join("ros2_32fc1.mcap")).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let mut checked = 0;
    for schema in summary.schemas.values() {
        let kind = match schema.name.as_str() {
            "sensor_msgs/msg/Image" => SchemaKind::Image,
            "sensor_msgs/msg/CameraInfo" => SchemaKind::CameraInfo,
            _ => continue,
        };
        let (name, encoding, ours) = msg::schema_for(ImageFamily::Ros2Cdr, kind);
        assert_eq!(
            (name, encoding),
            (schema.name.as_str(), schema.encoding.as_str())
        );
        let theirs = std::str::from_utf8(&schema.data).unwrap();
        assert_eq!(
            fields(std::str::from_utf8(ours).unwrap()),
            fields(theirs),
            "{name}"
        );
        checked += 1;
    }
    assert_eq!(checked, 2);
}

/// The messages of tests/fixtures/interop/dce_written.mcap: one image, camera info and latent
/// per family, with the values `make_fixtures.py --verify-dce` checks through the independent
/// decoders (mcap-ros2-support, mcap-ros1-support/genpy, protobuf with dce's descriptor sets).
fn dce_written_messages() -> Vec<(String, ImageFamily, SchemaKind, Vec<u8>)> {
    let header = msg::Header {
        seq: 5,
        stamp_sec: 12,
        stamp_nsec: 34,
        frame_id: "dce_cam".into(),
    };
    let image = RawImage {
        header: header.clone(),
        height: 2,
        width: 3,
        encoding: "16UC1".into(),
        is_bigendian: false,
        step: 8,
        data: (0..16).collect(),
    };
    let info = CameraInfo {
        header: header.clone(),
        height: 2,
        width: 3,
        distortion_model: "plumb_bob".into(),
        d: vec![0.1, 0.2],
        k: std::array::from_fn(|i| 1.0 + i as f64),
        r: std::array::from_fn(|i| 10.0 + i as f64),
        p: std::array::from_fn(|i| 20.0 + i as f64),
        binning_x: 1,
        binning_y: 2,
    };
    let latent = msg::Latent {
        header,
        model_id: "m1".into(),
        mean: vec![0.5, -1.5],
        log_variance: vec![0.25, -0.75],
    };
    let families = [
        ("ros2", ImageFamily::Ros2Cdr),
        ("ros1", ImageFamily::Ros1),
        ("protobuf", ImageFamily::FoxgloveProtobuf),
        ("json", ImageFamily::FoxgloveJson),
    ];
    let mut out = Vec::new();
    for (prefix, family) in families {
        out.push((
            format!("/{prefix}/image"),
            family,
            SchemaKind::Image,
            msg::encode_image(family, &image),
        ));
        out.push((
            format!("/{prefix}/camera_info"),
            family,
            SchemaKind::CameraInfo,
            msg::encode_camera_info(family, &info),
        ));
        out.push((
            format!("/{prefix}/latent"),
            family,
            SchemaKind::Latent,
            msg::encode_latent(family, &latent),
        ));
    }
    out
}

fn write_dce_written(path: &std::path::Path) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut writer = mcap::WriteOptions::new().profile("").create(file).unwrap();
    for (i, (topic, family, kind, data)) in dce_written_messages().into_iter().enumerate() {
        let (name, encoding, schema) = msg::schema_for(family, kind);
        let schema_id = writer.add_schema(name, encoding, schema).unwrap();
        let channel = writer
            .add_channel(
                schema_id,
                &topic,
                msg::message_encoding(family, kind),
                &BTreeMap::new(),
            )
            .unwrap();
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: 0,
            log_time: i as u64,
            publish_time: i as u64,
        };
        writer.write_to_known_channel(&header, &data).unwrap();
    }
    writer.finish().unwrap();
}

/// dce's encoders still write exactly the messages (and schema records) that the independent
/// Python decoders accepted when dce_written.mcap was made. To remake it after a deliberate
/// change: `DCE_WRITE_GOLDEN=1 cargo test --test msg`, then
/// `python tests/fixtures/make_fixtures.py --verify-dce`.
#[test]
fn dce_written_messages_match_the_golden_file() {
    let path = interop_dir().join("dce_written.mcap");
    if std::env::var_os("DCE_WRITE_GOLDEN").is_some() {
        write_dce_written(&path);
    }
    let records = read_all("dce_written.mcap");
    let want = dce_written_messages();
    assert_eq!(records.len(), want.len());
    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    for (record, (topic, family, kind, data)) in records.iter().zip(&want) {
        assert_eq!(&record.topic, topic);
        assert_eq!(
            record.message_encoding,
            msg::message_encoding(*family, *kind)
        );
        assert!(
            &record.data == data,
            "{topic}: dce now encodes different bytes"
        );
        let (name, encoding, schema) = msg::schema_for(*family, *kind);
        let channel = summary
            .channels
            .values()
            .find(|c| &c.topic == topic)
            .unwrap();
        let written = channel.schema.as_ref().unwrap();
        assert_eq!(
            (written.name.as_str(), written.encoding.as_str()),
            (name, encoding)
        );
        assert!(&written.data[..] == schema, "{topic}: schema file changed");
    }
}
