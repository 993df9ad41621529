//! Depth logs as robots' own tools record them (tests/fixtures/recorded/, written by the
//! official Python writers with make_recorded.py there): each camera info layout paired by its
//! rule, compressedDepth (PNG and RVL, ROS 1 and ROS 2) and Foxglove PNG depth decoded pixel for
//! pixel against the raw frames they were compressed from, `dce collide` and `dce dataset build`
//! end to end on them, and damaged compressed frames skipped with topic, log time and reason.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::log_support::{dce, text};
use dce::collision::{collision_image, CollisionMethod, RobotShape};
use dce::log::{FrameItem, Log, ReadOptions};
use dce::msg::{self, ImageChannel, ImageFamily};
use serde_json::Value;

fn recorded(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/recorded")
        .join(name)
}

fn expected() -> Value {
    let text = std::fs::read_to_string(recorded("expected.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn info_json(path: &Path, extra: &[&str]) -> Value {
    let mut args = vec!["info", "--json", s(path)];
    args.extend(extra);
    let o = dce(&args);
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(0), "{}: {err}", path.display());
    serde_json::from_str(&out).unwrap()
}

/// A message as the log has it.
struct Message {
    topic: String,
    schema: String,
    message_encoding: String,
    log_time_ns: u64,
    data: Vec<u8>,
}

/// Every message of an MCAP file or a bag, in file order, read without dce's log reader (MCAP by
/// the `mcap` crate; bags by dce's bag reader, which tests/bag.rs checks against `rosbags`).
fn messages(path: &Path) -> Vec<Message> {
    let mut out = Vec::new();
    if path.extension().is_some_and(|e| e == "bag") {
        let mut source = dce::bag::open(path).unwrap();
        let channels: BTreeMap<u16, (String, String, String)> = source
            .channels()
            .iter()
            .map(|c| {
                let schema = c
                    .schema
                    .as_ref()
                    .map(|s| s.name.clone())
                    .unwrap_or_default();
                (c.id, (c.topic.clone(), schema, c.message_encoding.clone()))
            })
            .collect();
        for m in source.messages() {
            let m = m.unwrap();
            let (topic, schema, message_encoding) = channels[&m.channel_id].clone();
            out.push(Message {
                topic,
                schema,
                message_encoding,
                log_time_ns: m.log_time_ns,
                data: m.data.into_owned(),
            });
        }
        return out;
    }
    let buf = std::fs::read(path).unwrap();
    for m in mcap::MessageStream::new(&buf).unwrap() {
        let m = m.unwrap();
        out.push(Message {
            topic: m.channel.topic.clone(),
            schema: m
                .channel
                .schema
                .as_ref()
                .map(|s| s.name.clone())
                .unwrap_or_default(),
            message_encoding: m.channel.message_encoding.clone(),
            log_time_ns: m.log_time,
            data: m.data.into_owned(),
        });
    }
    out
}

fn image_channel(m: &Message) -> ImageChannel {
    msg::image_channel(&m.schema, &m.message_encoding)
        .unwrap_or_else(|| panic!("{}: {} is not an image schema", m.topic, m.schema))
}

fn u16s(data: &[u8]) -> Vec<u16> {
    data.chunks_exact(2)
        .map(|b| u16::from_le_bytes([b[0], b[1]]))
        .collect()
}

fn f32s(data: &[u8]) -> Vec<f32> {
    data.chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

fn raw_frame(frame: &Value) -> Vec<u8> {
    dce::msg::base64_decode(frame["raw"].as_str().unwrap()).unwrap()
}

#[test]
fn info_pairs_every_recorded_layout_by_its_rule() {
    let exp = expected();
    let files = exp["files"].as_object().unwrap();
    assert_eq!(files.len(), 7);
    for (name, want) in files {
        let got = info_json(&recorded(name), &[]);
        let streams = got["depth_streams"].as_array().unwrap();
        let want = want.as_array().unwrap();
        let topics = |v: &[Value]| {
            let mut t: Vec<String> = v.iter().map(|s| s["topic"].to_string()).collect();
            t.sort();
            t
        };
        // Exactly the depth streams: Foxglove's JPEG colour stream, RealSense's colour and
        // infrared streams are not.
        assert_eq!(topics(streams), topics(want), "{name}");
        for w in want {
            let s = streams.iter().find(|s| s["topic"] == w["topic"]).unwrap();
            for k in [
                "schema",
                "encoding",
                "compression",
                "width",
                "height",
                "frames",
                "camera_info_topic",
                "camera_info_rule",
            ] {
                assert_eq!(s[k], w[k], "{name} {} {k}", w["topic"]);
            }
            for k in ["fx", "fy", "cx", "cy"] {
                let (a, b) = (s[k].as_f64().unwrap(), w[k].as_f64().unwrap());
                assert!(
                    (a - b).abs() < 1e-9,
                    "{name} {} {k}: {a} vs {b}",
                    w["topic"]
                );
            }
            assert_eq!(s["intrinsics_source"], "camera_info");
        }
    }
    // The table says the rule too.
    let o = dce(&["info", s(&recorded("realsense.bag"))]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(
        out.contains(
            "from camera info /device_0/sensor_0/Depth_0/info/camera_info (paired by rule: common_prefix)"
        ),
        "{out}"
    );
    let o = dce(&["info", s(&recorded("ros2_compressed_depth.mcap"))]);
    let (out, _) = text(&o);
    assert!(
        out.contains("compressed as \"32FC1; compressedDepth rvl\""),
        "{out}"
    );
}

#[test]
fn camera_info_option_overrides_pairing_and_names_what_is_wrong() {
    let exp = expected();
    let fid = &exp["frame_id"];
    let path = recorded(fid["file"].as_str().unwrap());
    let rear = fid["other_camera_info"].as_str().unwrap();
    let got = info_json(&path, &["--camera-info", rear]);
    let st = &got["depth_streams"][0];
    assert_eq!(st["camera_info_topic"], rear);
    assert_eq!(st["camera_info_rule"], "--camera-info");
    for k in ["fx", "fy", "cx", "cy"] {
        assert_eq!(st[k].as_f64(), fid["other"][k].as_f64(), "{k}");
    }
    // The option reaches the frame reader too.
    let log = Log::open(&path).unwrap();
    let opts = ReadOptions {
        camera_info: Some(rear.to_string()),
        ..Default::default()
    };
    for item in log.frames(&opts).unwrap() {
        match item.unwrap() {
            FrameItem::Frame(f) => {
                assert_eq!(f.intrinsics.fx, fid["other"]["fx"].as_f64().unwrap())
            }
            FrameItem::Skipped { reason, .. } => panic!("{reason}"),
        }
    }

    let o = dce(&["info", s(&path), "--camera-info", "/calib/missing"]);
    let (_, err) = text(&o);
    assert_ne!(o.status.code(), Some(0));
    for want in [
        "frame_id.mcap",
        "/robot/front_depth",
        "--camera-info /calib/missing is not a camera info topic",
        "/calib/front, /calib/rear",
    ] {
        assert!(err.contains(want), "{want:?} in {err}");
    }
    // A depth stream is not a camera info topic.
    let o = dce(&["info", s(&path), "--camera-info", "/robot/front_depth"]);
    assert!(text(&o).1.contains("is not a camera info topic"));
    let o = dce(&["info", s(&path), "--camera-info", rear, "--hfov", "90"]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "clap refuses both: {}",
        text(&o).1
    );
}

#[test]
fn compressed_depth_decodes_pixel_for_pixel_against_the_raw_frames() {
    let exp = expected();
    let (w, h) = (
        exp["width"].as_u64().unwrap() as u32,
        exp["height"].as_u64().unwrap() as u32,
    );
    let mut checked = 0;
    let mut largest_error = 0f64;
    for (file, topics) in exp["compressed"].as_object().unwrap() {
        let all = messages(&recorded(file));
        for (topic, e) in topics.as_object().unwrap() {
            let frames = e["frames"].as_array().unwrap();
            let on_topic: Vec<&Message> = all.iter().filter(|m| &m.topic == topic).collect();
            assert_eq!(on_topic.len(), frames.len(), "{file} {topic}");
            let encoding = e["encoding"].as_str().unwrap();
            for (m, frame) in on_topic.iter().zip(frames) {
                assert_eq!(m.log_time_ns, frame["log_time_ns"].as_u64().unwrap());
                let ch = image_channel(m);
                assert!(ch.compressed, "{topic}");
                let img = msg::decode_depth_image(ch, &m.data).unwrap();
                let at = format!("{file} {topic} at {}", m.log_time_ns);
                assert_eq!(
                    (img.width, img.height, img.encoding.as_str(), img.step),
                    (w, h, encoding, w * if encoding == "32FC1" { 4 } else { 2 }),
                    "{at}"
                );
                let raw = raw_frame(frame);
                if encoding == "16UC1" {
                    // Exact: what the publisher sends is the raw frame with pixels past
                    // depth_max (mm) zeroed; Foxglove's PNG is the raw frame.
                    let limit = e["depth_max"].as_f64().map(|m| (m * 1000.0) as u16);
                    let want: Vec<u16> = u16s(&raw)
                        .into_iter()
                        .map(|v| match limit {
                            Some(l) if v > l => 0,
                            _ => v,
                        })
                        .collect();
                    assert_eq!(u16s(&img.data), want, "{at}");
                } else {
                    let (a, b) = (
                        e["A"].as_f64().unwrap() as f32,
                        e["B"].as_f64().unwrap() as f32,
                    );
                    let max = e["depth_max"].as_f64().unwrap() as f32;
                    for (i, (&got, &d)) in f32s(&img.data).iter().zip(&f32s(&raw)).enumerate() {
                        // NaN, +inf and depth_max and past it are sent as q = 0: no data.
                        if d.is_nan() || d >= max {
                            assert!(got.is_nan(), "{at} pixel {i}: {d} -> {got}");
                            continue;
                        }
                        // The codec's own arithmetic, bit for bit ...
                        let q = (a / d + b) as u16;
                        assert_eq!(
                            got.to_bits(),
                            (a / (q as f32 - b)).to_bits(),
                            "{at} pixel {i}"
                        );
                        // ... and within the quantisation's error of the raw depth: q is A/d + B
                        // truncated, so A / (q - B) lies in [d, d / (1 - d/A)], widened by the
                        // float32 rounding of A/d + B (at most 2^-8 below 2^16).
                        let (d, got) = (d as f64, got as f64);
                        let e = 1.0 + 2f64.powi(-8);
                        let bound = d * d * e / (a as f64 - d * e);
                        let err = (got - d).abs();
                        assert!(
                            err <= bound,
                            "{at} pixel {i}: |{got} - {d}| = {err} > {bound}"
                        );
                        largest_error = largest_error.max(err);
                    }
                }
                checked += 1;
            }
        }
    }
    assert_eq!(checked, 3 + 4 * 2 + 2 * 3, "every compressed frame");
    // The 32FC1 frames really are quantised (about 1 cm at 10 m with A = 10100).
    assert!(
        largest_error > 1e-3 && largest_error < 0.02,
        "{largest_error}"
    );
}

#[test]
fn compressed_streams_read_as_depth_frames_everywhere() {
    let exp = expected();
    for (file, topics) in exp["compressed"].as_object().unwrap() {
        let log = Log::open(&recorded(file)).unwrap();
        // The compressed streams (foxglove_sdk.mcap has a raw one too).
        let opts = ReadOptions {
            depth_topics: topics.as_object().unwrap().keys().cloned().collect(),
            ..Default::default()
        };
        let mut per_topic: BTreeMap<String, usize> = BTreeMap::new();
        for item in log.frames(&opts).unwrap() {
            match item.unwrap() {
                FrameItem::Frame(f) => {
                    assert_eq!((f.image.width, f.image.height), (32, 24));
                    *per_topic.entry(f.topic).or_default() += 1;
                }
                FrameItem::Skipped { topic, reason, .. } => panic!("{file} {topic}: {reason}"),
            }
        }
        let want: BTreeMap<String, usize> = topics
            .as_object()
            .unwrap()
            .iter()
            .map(|(t, e)| (t.clone(), e["frames"].as_array().unwrap().len()))
            .collect();
        assert_eq!(per_topic, want, "{file}");
        // Chunk-level reading (the trainer's) decodes them the same way.
        let in_chunks: usize = (0..log.chunk_count().unwrap())
            .map(|c| {
                log.frames_in_chunk(c, &opts.depth_topics, &opts)
                    .unwrap()
                    .len()
            })
            .sum();
        assert_eq!(in_chunks, want.values().sum::<usize>(), "{file}");
    }
}

/// Runs `dce collide` and checks its output against the library: every input message kept, a
/// raw 32FC1 `<T>/collision` image of `family` (schema `schema`) per frame of each depth stream.
fn collide_and_check(input: &Path, dir: &Path, family: ImageFamily, schema: &str) -> PathBuf {
    let output = dir.join(format!(
        "{}-collision.mcap",
        input.file_stem().unwrap().to_str().unwrap()
    ));
    let o = dce(&["collide", s(input), s(&output), "--robot-radius", "0.2"]);
    let (_, err) = text(&o);
    assert!(o.status.success(), "{}: {err}", input.display());
    let opts = ReadOptions::default();
    let mut expected: BTreeMap<String, Vec<(u64, msg::Header, Vec<f32>)>> = BTreeMap::new();
    for item in Log::open(input).unwrap().frames(&opts).unwrap() {
        let FrameItem::Frame(f) = item.unwrap() else {
            panic!("a skipped frame")
        };
        let c = collision_image(
            &f.image,
            &f.intrinsics,
            &RobotShape::Cube { half_size_m: 0.2 },
            CollisionMethod::Exact,
            opts.limits,
        );
        expected
            .entry(format!("{}/collision", f.topic))
            .or_default()
            .push((f.log_time_ns, f.header.clone(), c.depth_m));
    }
    let total: usize = expected.values().map(Vec::len).sum();
    assert!(err.contains(&format!("{total} collision images")), "{err}");
    let inputs = messages(input);
    let outputs = messages(&output);
    let copied: Vec<(&str, u64, &[u8])> = outputs
        .iter()
        .filter(|m| !m.topic.ends_with("/collision"))
        .map(|m| (m.topic.as_str(), m.log_time_ns, m.data.as_slice()))
        .collect();
    let original: Vec<(&str, u64, &[u8])> = inputs
        .iter()
        .map(|m| (m.topic.as_str(), m.log_time_ns, m.data.as_slice()))
        .collect();
    assert_eq!(copied.len(), original.len());
    for o in &original {
        assert!(copied.contains(o), "input message {} {} kept", o.0, o.1);
    }
    for (topic, frames) in &expected {
        let got: Vec<&Message> = outputs.iter().filter(|m| &m.topic == topic).collect();
        assert_eq!(got.len(), frames.len(), "{topic}");
        for (m, (t, header, depth)) in got.iter().zip(frames) {
            assert_eq!(
                (m.schema.as_str(), m.log_time_ns),
                (schema, *t),
                "{topic}: a raw image of the input's family"
            );
            assert_eq!(
                image_channel(m),
                ImageChannel {
                    family,
                    compressed: false
                }
            );
            let img = msg::decode_image(family, &m.data).unwrap();
            assert_eq!(&img.header, header, "{topic}");
            assert_eq!(
                (img.encoding.as_str(), img.width, img.height),
                ("32FC1", 32, 24)
            );
            assert_eq!(&f32s(&img.data), depth, "{topic} at {t}");
        }
    }
    output
}

#[test]
fn collide_writes_raw_collision_images_for_compressed_ros2_and_ros1_logs() {
    let dir = tempfile::tempdir().unwrap();
    for (file, family, schema) in [
        (
            "ros2_compressed_depth.mcap",
            ImageFamily::Ros2Cdr,
            "sensor_msgs/msg/Image",
        ),
        (
            "ros1_compressed_depth.bag",
            ImageFamily::Ros1,
            "sensor_msgs/Image",
        ),
    ] {
        let output = collide_and_check(&recorded(file), dir.path(), family, schema);
        // The output still reads: the compressed streams as depth streams, paired as before, and
        // their collision images as image topics with the same camera info.
        let log = Log::open(&output).unwrap();
        let streams = log.depth_streams(&ReadOptions::default()).unwrap();
        assert!(streams.iter().all(|s| s.compression.is_some()), "{file}");
        let collision: Vec<String> = streams
            .iter()
            .map(|s| format!("{}/collision", s.topic))
            .collect();
        let n = log
            .image_frames(&collision, &ReadOptions::default())
            .unwrap()
            .filter(|i| matches!(i, Ok(FrameItem::Frame(_))))
            .count();
        assert_eq!(
            n as u64,
            streams.iter().map(|s| s.frames).sum::<u64>(),
            "{file}"
        );
    }
}

#[test]
fn foxglove_sdk_log_goes_through_info_collide_and_dataset_build() {
    let dir = tempfile::tempdir().unwrap();
    let input = recorded("foxglove_sdk.mcap");
    collide_and_check(
        &input,
        dir.path(),
        ImageFamily::FoxgloveProtobuf,
        "foxglove.RawImage",
    );
    let out = dir.path().join("set.mcap");
    let o = dce(&[
        "dataset",
        "build",
        s(&input),
        "-o",
        s(&out),
        "--robot-radius",
        "0.2",
        "--resize",
        "32x24",
        "--min-valid",
        "0",
        "-q",
    ]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(0), "{err}");
    // Both depth streams (raw 32FC1 and PNG 16-bit), three frames each.
    let counts = messages(&out).iter().fold(BTreeMap::new(), |mut m, x| {
        *m.entry(x.topic.clone()).or_insert(0) += 1;
        m
    });
    assert_eq!(counts.get("/dce/depth"), Some(&6), "{counts:?}");
    assert_eq!(counts.get("/dce/depth/collision"), Some(&6), "{counts:?}");
}

#[test]
fn damaged_compressed_frames_are_skipped_with_topic_log_time_and_reason() {
    let exp = expected();
    let bad = &exp["bad"];
    let input = recorded(bad["file"].as_str().unwrap());
    let topic = bad["topic"].as_str().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let output = dir.path().join("out.mcap");
    let o = dce(&[
        "collide",
        s(&input),
        s(&output),
        "--robot-radius",
        "0.2",
        "--json",
    ]);
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(3), "skipped frames: {err}");
    let j: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(j["frames"], 2, "the two good frames");
    let skipped = j["skipped"].as_array().unwrap();
    let reason_for = |problem: &str| match problem {
        "truncated PNG" => "the compressedDepth PNG does not decode",
        "wrong config header" => "config header compression format is 7",
        "unknown format" => "names a compressedDepth codec other than png and rvl",
        "truncated RVL" => "(truncated data)",
        other => panic!("{other}"),
    };
    let want = bad["bad"].as_array().unwrap();
    assert_eq!(skipped.len(), want.len(), "{skipped:?}");
    for (got, w) in skipped.iter().zip(want) {
        assert_eq!(got["topic"], topic);
        assert_eq!(got["log_time_ns"], w["log_time_ns"]);
        let reason = got["reason"].as_str().unwrap();
        let problem = w["problem"].as_str().unwrap();
        assert!(reason.contains(reason_for(problem)), "{problem}: {reason}");
    }
    // The summary on stderr names topic and log time of each kind of damage.
    for w in want {
        let line = format!("topic {topic} at log time {} ns", w["log_time_ns"]);
        assert!(err.contains(&line), "{line} in {err}");
    }
    // --strict: the first damaged frame is an error naming file, topic and log time.
    let o = dce(&[
        "collide",
        s(&input),
        s(&dir.path().join("strict.mcap")),
        "--robot-radius",
        "0.2",
        "--strict",
    ]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    let first = format!(
        "ros2_compressed_bad.mcap: topic {topic} at log time {} ns: ",
        want[0]["log_time_ns"]
    );
    assert!(err.contains(&first), "{first} in {err}");
}
