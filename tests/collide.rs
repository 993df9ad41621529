//! `dce collide` end to end: the binary on small logs of every family, checked against the
//! library (the collision math itself is tested in tests/collision.rs).

use std::collections::BTreeMap;
use std::path::Path;

use crate::log_support::*;
use dce::collision::{collision_image, CollisionMethod, RobotShape};
use dce::log::{FrameItem, Log, ReadOptions};
use dce::msg::{self, ImageFamily};

/// Messages of an MCAP: (topic, log time, publish time, bytes), and its metadata records.
/// (topic, log time, publish time, bytes) of each message.
type Messages = Vec<(String, u64, u64, Vec<u8>)>;
/// (name, entries) of each metadata record.
type MetadataRecords = Vec<(String, BTreeMap<String, String>)>;

fn read_mcap(path: &Path) -> (Messages, MetadataRecords) {
    use mcap::records::Record;
    let buf = std::fs::read(path).unwrap();
    let mut topics = BTreeMap::new();
    let mut messages = Vec::new();
    let mut metadata = Vec::new();
    for rec in mcap::read::ChunkFlattener::new(&buf).unwrap() {
        match rec.unwrap() {
            Record::Channel(c) => {
                topics.insert(c.id, c.topic);
            }
            Record::Message { header, data } => messages.push((
                topics[&header.channel_id].clone(),
                header.log_time,
                header.publish_time,
                data.into_owned(),
            )),
            Record::Metadata(m) => metadata.push((m.name, m.metadata)),
            Record::DataEnd(_) => break,
            _ => {}
        }
    }
    (messages, metadata)
}

fn f32s(data: &[u8]) -> Vec<f32> {
    data.chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

/// Checks the output of `dce collide` against the library, frame by frame.
fn check_output(
    input: &Path,
    output: &Path,
    family: ImageFamily,
    r: f32,
    method: CollisionMethod,
    frames: usize,
) {
    let opts = ReadOptions::default();
    let expected: Vec<Vec<f32>> = Log::open(input)
        .unwrap()
        .frames(&opts)
        .unwrap()
        .map(|item| match item.unwrap() {
            FrameItem::Frame(f) => {
                collision_image(
                    &f.image,
                    &f.intrinsics,
                    &RobotShape::Cube { half_size_m: r },
                    method,
                    opts.limits,
                )
                .depth_m
            }
            FrameItem::Skipped { reason, .. } => panic!("{reason}"),
        })
        .collect();
    assert_eq!(expected.len(), frames);
    let (in_msgs, _) = read_mcap(input);
    let (out_msgs, metadata) = read_mcap(output);
    let collision_topic = format!("{DEPTH}/collision");
    // Every input message survives, in order; each depth frame is followed by its collision frame.
    let copied: Vec<_> = out_msgs
        .iter()
        .filter(|m| m.0 != collision_topic)
        .cloned()
        .collect();
    assert_eq!(copied, in_msgs);
    let mut k = 0;
    for (pos, m) in out_msgs.iter().enumerate() {
        if m.0 != DEPTH {
            continue;
        }
        let c = &out_msgs[pos + 1];
        assert_eq!(
            (c.0.as_str(), c.1, c.2),
            (collision_topic.as_str(), m.1, m.2),
            "same log and publish time"
        );
        let src = msg::decode_image(family, &m.3).unwrap();
        let img = msg::decode_image(family, &c.3).unwrap();
        assert_eq!(img.header, src.header);
        assert_eq!(
            (img.encoding.as_str(), img.width, img.height, img.step),
            ("32FC1", src.width, src.height, src.width * 4)
        );
        assert_eq!(f32s(&img.data), expected[k], "frame {k}");
        k += 1;
    }
    assert_eq!(k, frames);
    let (_, meta) = metadata
        .iter()
        .find(|(name, _)| name == "dce.collision")
        .expect("a dce.collision metadata record");
    assert_eq!(meta["robot_radius_m"], r.to_string());
    assert_eq!(meta["method"], method.as_str());
    assert_eq!(meta["min_range_m"], "0.2");
    assert_eq!(meta["max_range_m"], "10");
    assert_eq!(meta["dce_version"], dce::VERSION);
}

#[test]
fn writes_a_collision_frame_after_every_depth_frame_in_every_family() {
    let dir = tempfile::tempdir().unwrap();
    for family in [
        ImageFamily::Ros2Cdr,
        ImageFamily::Ros1,
        ImageFamily::FoxgloveProtobuf,
        ImageFamily::FoxgloveJson,
    ] {
        let spec = Spec {
            family,
            frames: 4,
            width: 40,
            height: 30,
            info: Some((40, 30)),
            ..Spec::default()
        };
        let input = write_log(&dir.path().join(format!("{family:?}.mcap")), &spec);
        let output = dir.path().join(format!("{family:?}-collision.mcap"));
        let o = dce(&[
            "collide",
            input.to_str().unwrap(),
            output.to_str().unwrap(),
            "--robot-radius",
            "0.2",
        ]);
        let (_, err) = text(&o);
        assert!(o.status.success(), "{family:?}: {err}");
        assert!(err.contains("4 collision images"), "{err}");
        check_output(&input, &output, family, 0.2, CollisionMethod::Exact, 4);
    }
}

#[test]
fn paper_method_16_bit_input_and_json_summary() {
    let dir = tempfile::tempdir().unwrap();
    let spec = Spec {
        frames: 3,
        width: 48,
        height: 27,
        encoding: "16UC1",
        pad: 4,
        info: Some((48, 27)),
        ..Spec::default()
    };
    let input = write_log(&dir.path().join("in.mcap"), &spec);
    let output = dir.path().join("out.mcap");
    let o = dce(&[
        "collide",
        input.to_str().unwrap(),
        output.to_str().unwrap(),
        "--robot-radius",
        "0.3",
        "--method",
        "paper",
        "--json",
        "--depth-topic",
        DEPTH,
    ]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    let j: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(j["frames"], 3);
    assert_eq!(j["method"], "paper");
    assert_eq!(j["skipped"].as_array().unwrap().len(), 0);
    assert!(j["frames_per_second"].as_f64().unwrap() > 0.0);
    check_output(
        &input,
        &output,
        ImageFamily::Ros2Cdr,
        0.3,
        CollisionMethod::Paper,
        3,
    );
}

#[test]
fn invalid_and_no_return_pixels_pass_through() {
    let dir = tempfile::tempdir().unwrap();
    let input = write_raw(
        &dir.path().join("in.mcap"),
        2,
        Raw {
            compression: Some(mcap::Compression::Zstd),
            chunked: true,
            chunk_size: None,
        },
        |_, img| {
            // Pixel 0 NaN (no return), pixel 1 0.0 (invalid), pixel 2 -inf (invalid), pixel 3 +inf.
            for (k, v) in [f32::NAN, 0.0, f32::NEG_INFINITY, f32::INFINITY]
                .into_iter()
                .enumerate()
            {
                img.data[4 * k..4 * k + 4].copy_from_slice(&v.to_le_bytes());
            }
        },
    );
    let output = dir.path().join("out.mcap");
    let o = dce(&[
        "collide",
        input.to_str().unwrap(),
        output.to_str().unwrap(),
        "--robot-radius",
        "0.1",
    ]);
    assert!(o.status.success(), "{}", text(&o).1);
    let (msgs, _) = read_mcap(&output);
    let c = msgs.iter().find(|m| m.0.ends_with("/collision")).unwrap();
    let v = f32s(&msg::decode_image(ImageFamily::Ros2Cdr, &c.3).unwrap().data);
    assert_eq!(v[1], 0.0);
    assert_eq!(v[2], 0.0);
    assert!(
        v[0] > 0.0 && v[0] <= 10.0 && v[3] > 0.0 && v[3] <= 10.0,
        "{v:?}"
    );
    assert!(v.iter().all(|x| x.is_finite()));
}

#[test]
fn skipped_frames_give_exit_code_3_and_strict_makes_them_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let input = write_raw(
        &dir.path().join("in.mcap"),
        4,
        Raw {
            compression: None,
            chunked: true,
            chunk_size: None,
        },
        |i, img| {
            if i == 2 {
                img.data.truncate(10);
            }
        },
    );
    let output = dir.path().join("out.mcap");
    let o = dce(&[
        "collide",
        input.to_str().unwrap(),
        output.to_str().unwrap(),
        "--robot-radius",
        "0.2",
    ]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(3), "{err}");
    assert!(err.contains("skipped 1 frames"), "{err}");
    assert!(err.contains(DEPTH), "{err}");
    let (msgs, _) = read_mcap(&output);
    assert_eq!(
        msgs.iter().filter(|m| m.0.ends_with("/collision")).count(),
        3
    );

    let strict_out = dir.path().join("strict.mcap");
    let o = dce(&[
        "collide",
        input.to_str().unwrap(),
        strict_out.to_str().unwrap(),
        "--robot-radius",
        "0.2",
        "--strict",
    ]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains(DEPTH), "the error names the topic: {err}");
    assert!(!strict_out.exists());
    assert_eq!(
        files_in(dir.path()),
        vec!["in.mcap", "out.mcap"],
        "no temporary file left"
    );
}

#[test]
fn bad_arguments_and_inputs_are_clear_errors_with_no_output() {
    let dir = tempfile::tempdir().unwrap();
    let input = write_log(&dir.path().join("in.mcap"), &Spec::default());
    let output = dir.path().join("out.mcap");
    let (i, o) = (input.to_str().unwrap(), output.to_str().unwrap());
    for (args, says) in [
        (
            vec!["collide", i, o, "--robot-radius=-0.1"],
            "--robot-radius",
        ),
        (
            vec!["collide", i, o, "--robot-radius", "nan"],
            "--robot-radius",
        ),
        (
            vec!["collide", i, i, "--robot-radius", "0.2"],
            "never overwrites its input",
        ),
        (
            vec!["collide", "/nonexistent/x.mcap", o, "--robot-radius", "0.2"],
            "/nonexistent/x.mcap",
        ),
        (
            vec![
                "collide",
                i,
                o,
                "--robot-radius",
                "0.2",
                "--depth-topic",
                "/nope",
            ],
            "/nope",
        ),
    ] {
        let out = dce(&args);
        let (_, err) = text(&out);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
        assert!(!output.exists(), "{args:?}");
    }
    // clap: the radius is required, the method must be one of the two.
    assert_eq!(dce(&["collide", i, o]).status.code(), Some(2));
    assert_eq!(
        dce(&["collide", i, o, "--robot-radius", "0.2", "--method", "warp"])
            .status
            .code(),
        Some(2)
    );
    // A log without camera info needs --hfov or --intrinsics, and then works.
    let bare = write_log(
        &dir.path().join("bare.mcap"),
        &Spec {
            info: None,
            ..Spec::default()
        },
    );
    let out = dce(&[
        "collide",
        bare.to_str().unwrap(),
        o,
        "--robot-radius",
        "0.2",
    ]);
    assert_eq!(out.status.code(), Some(1), "{}", text(&out).1);
    let out = dce(&[
        "collide",
        bare.to_str().unwrap(),
        o,
        "--robot-radius",
        "0.2",
        "--hfov",
        "87",
    ]);
    assert!(out.status.success(), "{}", text(&out).1);
    assert!(output.exists());
}
