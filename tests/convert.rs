//! `dce convert` end to end on the `rosbags` fixtures: the MCAP it writes (read back with the
//! `mcap` crate) holds every message byte for byte with its time, `dce info` says the same of
//! the bag and of the MCAP, depth frames decode to the same pixels, and damaged bags fail
//! clearly without leaving output.

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use serde_json::Value;

use crate::bag_fixtures::{self, expected, fixture, sha};

fn dce(args: &[&std::ffi::OsStr]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_dce"))
        .args(args)
        .output()
        .unwrap()
}

fn convert(input: &Path, output: &Path) -> std::process::Output {
    dce(&[
        "--quiet".as_ref(),
        "convert".as_ref(),
        input.as_os_str(),
        output.as_os_str(),
        "--json".as_ref(),
    ])
}

/// The output's profile, channels by topic (schema name, schema encoding, message encoding,
/// metadata) and messages (topic, log time, publish time, sha256, len) in file order.
#[allow(clippy::type_complexity)]
fn read_mcap(
    path: &Path,
) -> (
    String,
    HashMap<
        String,
        (
            String,
            String,
            String,
            std::collections::BTreeMap<String, String>,
        ),
    >,
    Vec<(String, u64, u64, String, usize)>,
) {
    let bytes = std::fs::read(path).unwrap();
    let mut profile = String::new();
    for record in mcap::read::LinearReader::new(&bytes).unwrap() {
        if let mcap::records::Record::Header(h) = record.unwrap() {
            profile = h.profile;
            break;
        }
    }
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
    let channels = summary
        .channels
        .values()
        .map(|c| {
            let (name, enc) = c
                .schema
                .as_ref()
                .map(|s| (s.name.clone(), s.encoding.clone()))
                .unwrap_or_default();
            (
                c.topic.clone(),
                (name, enc, c.message_encoding.clone(), c.metadata.clone()),
            )
        })
        .collect();
    let options = mcap::read::Options::ValidateChunkCrcs.into();
    let messages = mcap::MessageStream::new_with_options(&bytes, options)
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            (
                m.channel.topic.clone(),
                m.log_time,
                m.publish_time,
                sha(&m.data),
                m.data.len(),
            )
        })
        .collect();
    (profile, channels, messages)
}

/// (topic, log time, publish time = log time, sha256, len) of a fixture's messages.
fn expected_messages(exp: &Value) -> Vec<(String, u64, u64, String, usize)> {
    bag_fixtures::expected_messages(exp)
        .into_iter()
        .map(|m| (m.topic, m.log_time_ns, m.log_time_ns, m.sha256, m.len))
        .collect()
}

#[test]
fn conversion_keeps_every_message_and_channel() {
    let dir = tempfile::tempdir().unwrap();
    for (name, profile) in [
        ("depth_none.bag", "ros1"),
        ("depth_bz2.bag", "ros1"),
        ("depth_lz4.bag", "ros1"),
        ("ros2_db3_defs", "ros2"),
        ("ros2_db3_nodefs", "ros2"),
        ("ros2_mcap", "ros2"),
        ("ros2_zstd_message", "ros2"),
        ("ros2_zstd_file", "ros2"),
    ] {
        let out = dir.path().join(format!("{name}.mcap"));
        let run = convert(&fixture(name), &out);
        assert!(
            run.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&run.stderr)
        );
        let summary: Value = serde_json::from_slice(&run.stdout).unwrap();
        let exp = expected(name);
        assert_eq!(
            summary["messages"].as_u64().unwrap() as usize,
            exp["messages"].as_array().unwrap().len()
        );

        let (got_profile, channels, messages) = read_mcap(&out);
        assert_eq!(got_profile, profile, "{name}");
        if name == "ros2_mcap" {
            // MCAP storage is copied in file order; this fixture writes a topic stamped late.
            let (mut a, mut b) = (messages.clone(), expected_messages(&exp));
            a.sort();
            b.sort();
            assert_eq!(a, b, "{name}");
        } else {
            assert_eq!(messages, expected_messages(&exp), "{name}");
        }
        assert_eq!(channels.len(), exp["channels"].as_array().unwrap().len());
        for c in exp["channels"].as_array().unwrap() {
            let (schema, schema_encoding, message_encoding, metadata) =
                &channels[c["topic"].as_str().unwrap()];
            let ty = c["type"].as_str().unwrap();
            if profile == "ros1" {
                assert_eq!(
                    (
                        schema.as_str(),
                        schema_encoding.as_str(),
                        message_encoding.as_str()
                    ),
                    (ty.replace("/msg/", "/").as_str(), "ros1msg", "ros1")
                );
                assert_eq!(metadata["md5sum"], c["md5sum"].as_str().unwrap());
                assert_eq!(metadata["callerid"], "/dce_fixture_camera");
            } else if ty == "dce_test_msgs/msg/Blob" {
                assert_eq!(
                    (schema.as_str(), message_encoding.as_str()),
                    ("", "cdr"),
                    "schemaless"
                );
            } else {
                assert_eq!(
                    (
                        schema.as_str(),
                        schema_encoding.as_str(),
                        message_encoding.as_str()
                    ),
                    (ty, "ros2msg", "cdr")
                );
                assert!(
                    metadata["offered_qos_profiles"].contains("history"),
                    "{metadata:?}"
                );
            }
        }
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            summary_files(name),
            "no temporary files left"
        );
    }
}

/// How many outputs exist after converting fixture `name` in the order of the test above.
fn summary_files(name: &str) -> usize {
    [
        "depth_none.bag",
        "depth_bz2.bag",
        "depth_lz4.bag",
        "ros2_db3_defs",
        "ros2_db3_nodefs",
        "ros2_mcap",
        "ros2_zstd_message",
        "ros2_zstd_file",
    ]
    .iter()
    .position(|n| *n == name)
    .unwrap()
        + 1
}

#[test]
fn info_on_the_bag_and_on_the_converted_mcap_agree() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["depth_bz2.bag", "ros2_db3_defs"] {
        let out = dir.path().join(format!("{name}.mcap"));
        assert!(convert(&fixture(name), &out).status.success());
        let bag_info = dce(&[
            "info".as_ref(),
            "--json".as_ref(),
            fixture(name).as_os_str(),
        ]);
        assert!(
            bag_info.status.success(),
            "{}",
            String::from_utf8_lossy(&bag_info.stderr)
        );
        let mcap_info = dce(&["info".as_ref(), "--json".as_ref(), out.as_os_str()]);
        assert!(
            mcap_info.status.success(),
            "{}",
            String::from_utf8_lossy(&mcap_info.stderr)
        );
        let a: Value = serde_json::from_slice(&bag_info.stdout).unwrap();
        let b: Value = serde_json::from_slice(&mcap_info.stdout).unwrap();
        assert_eq!(a, b, "{name}");
        // Both depth topics are found, with the camera info's intrinsics.
        let streams = a["depth_streams"].as_array().unwrap();
        assert_eq!(streams.len(), 2, "{a}");
        for s in streams {
            assert_eq!(s["frames"], 5);
            assert_eq!(s["fx"], 12.0);
            assert_eq!(s["camera_info_topic"], "/camera/depth/camera_info");
        }
    }
}

#[test]
fn frames_decode_to_the_pixels_written() {
    let pixels: Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("pixels.json")).unwrap()).unwrap();
    let f32_bits: Vec<u32> = pixels["f32_frame0_bits"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as u32)
        .collect();
    let u16_mm: Vec<u16> = pixels["u16_frame0_mm"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as u16)
        .collect();
    let dir = tempfile::tempdir().unwrap();
    for name in ["depth_lz4.bag", "ros2_db3_nodefs"] {
        let out = dir.path().join(format!("{name}.mcap"));
        assert!(convert(&fixture(name), &out).status.success());
        let mut frames_of = Vec::new();
        for path in [fixture(name), out.clone()] {
            let log = dce::log::Log::open(&path).unwrap();
            let opts = dce::log::ReadOptions::default();
            let mut frames: Vec<(String, u64, Vec<f32>)> = Vec::new();
            for item in log.frames(&opts).unwrap() {
                if let dce::log::FrameItem::Frame(f) = item.unwrap() {
                    frames.push((f.topic.clone(), f.log_time_ns, f.image.depth_m.clone()));
                }
            }
            assert_eq!(frames.len(), 10, "{}", path.display());
            frames_of.push(frames);
        }
        let (from_bag, from_mcap) = (&frames_of[0], &frames_of[1]);
        for (a, b) in from_bag.iter().zip(from_mcap) {
            assert_eq!((&a.0, a.1), (&b.0, b.1));
            let same =
                a.2.iter()
                    .zip(&b.2)
                    .all(|(x, y)| x.to_bits() == y.to_bits());
            assert!(same, "{name} {} at {}: pixels differ", a.0, a.1);
        }
        // And they are what the fixture script wrote: finite depths in metres as written,
        // 16UC1 millimetres / 1000.
        let first_f32 = from_bag
            .iter()
            .find(|f| f.0 == "/camera/depth/image_raw")
            .unwrap();
        for (got, bits) in first_f32.2.iter().zip(&f32_bits) {
            let written = f32::from_bits(*bits);
            if written.is_finite() && written > 0.0 {
                assert_eq!(*got, written);
            }
        }
        let first_u16 = from_bag
            .iter()
            .find(|f| f.0 == "/camera/depth/image_rect_raw")
            .unwrap();
        for (got, mm) in first_u16.2.iter().zip(&u16_mm) {
            if *mm > 0 {
                assert!((got - *mm as f32 / 1000.0).abs() < 1e-6, "{got} vs {mm} mm");
            }
        }
    }
}

#[test]
fn damaged_bags_fail_clearly_and_leave_no_output() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(fixture("depth_bz2.bag")).unwrap();
    let key = b"compression=bz2";
    let at = bytes.windows(key.len()).position(|w| w == key).unwrap();
    let mut unknown = bytes.clone();
    unknown[at + key.len() - 3..at + key.len()].copy_from_slice(b"zip");
    let mut truncated = bytes.clone();
    truncated.truncate(bytes.len() / 2);
    for (name, data, needle) in [
        ("unknown.bag", unknown, "unknown compression 'zip'"),
        ("truncated.bag", truncated, "truncated"),
        (
            "garbage.bag",
            b"#ROSBAG V2.0\nnonsense".to_vec(),
            "at byte 13",
        ),
    ] {
        let input = dir.path().join(name);
        std::fs::write(&input, data).unwrap();
        let out = dir.path().join("out.mcap");
        let run = convert(&input, &out);
        assert_eq!(run.status.code(), Some(1), "{name}");
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert!(
            stderr.contains(name) && stderr.contains(needle),
            "{name}: {stderr}"
        );
        assert!(!out.exists(), "{name}: no output on failure");
        let leftovers: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().contains("out.mcap"))
            .collect();
        assert!(
            leftovers.is_empty(),
            "{name}: temporary files left: {leftovers:?}"
        );
    }

    // With --recover the whole messages before the damage are kept, the exit code says data was lost.
    let input = dir.path().join("truncated.bag");
    let out = dir.path().join("recovered.mcap");
    let run = dce(&[
        "--quiet".as_ref(),
        "--recover".as_ref(),
        "convert".as_ref(),
        input.as_os_str(),
        out.as_os_str(),
        "--json".as_ref(),
    ]);
    assert_eq!(
        run.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let summary: Value = serde_json::from_slice(&run.stdout).unwrap();
    assert_eq!(summary["lost"].as_array().unwrap().len(), 1);
    let (_, _, messages) = read_mcap(&out);
    assert!(!messages.is_empty() && messages.len() as u64 == summary["messages"].as_u64().unwrap());

    // The output must not replace the input.
    let run = convert(&input, &input);
    assert_eq!(run.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&run.stderr).contains("would replace the bag"));
    assert!(std::fs::metadata(&input).unwrap().len() > 0);

    // Not a bag at all, and a missing bag.
    let mcap_in = dir.path().join("recovered.mcap");
    let run = convert(&mcap_in, &dir.path().join("again.mcap"));
    assert_eq!(run.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&run.stderr).contains("not a bag"));
    let run = convert(
        &dir.path().join("missing.bag"),
        &dir.path().join("again.mcap"),
    );
    assert_eq!(run.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&run.stderr).contains("missing.bag"));
}
