//! `dce info` and the frame reader on the interop fixtures written by independent writers
//! (mcap-ros2-support, mcap-ros1-support, mcap-protobuf-support, foxglove JSON; see
//! tests/fixtures/interop/), checked against the values the fixture script recorded.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use crate::log_support::*;
use dce::depth::{DepthImage, RangeLimits};
use dce::log::{FrameItem, Log, ReadOptions};
use serde_json::Value;

fn interop() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/interop")
}

fn expected() -> Value {
    serde_json::from_str(&std::fs::read_to_string(interop().join("expected.json")).unwrap())
        .unwrap()
}

fn info_json(path: &Path) -> Value {
    let o = dce(&["info", "--json", path.to_str().unwrap()]);
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(0), "{}: {err}", path.display());
    serde_json::from_str(&out).unwrap()
}

fn close(a: &Value, b: &Value) -> bool {
    (a.as_f64().unwrap() - b.as_f64().unwrap()).abs() < 1e-9
}

#[test]
fn info_json_matches_the_independent_writers() {
    let exp = expected();
    let files = exp["files"].as_object().unwrap();
    assert!(files.len() >= 5);
    for (name, want) in files {
        let got = info_json(&interop().join(name));
        // Every channel with its count.
        let key = |c: &Value| {
            (
                c["topic"].as_str().unwrap().to_string(),
                c["schema"].as_str().unwrap().to_string(),
                c["message_encoding"].as_str().unwrap().to_string(),
                c["messages"].as_u64().unwrap(),
            )
        };
        let got_ch: BTreeSet<_> = got["channels"]
            .as_array()
            .unwrap()
            .iter()
            .map(key)
            .collect();
        let want_ch: BTreeSet<_> = want["channels"]
            .as_array()
            .unwrap()
            .iter()
            .map(key)
            .collect();
        assert_eq!(got_ch, want_ch, "{name}");
        // Every depth stream, nothing else.
        let streams = got["depth_streams"].as_array().unwrap();
        let images = want["images"].as_array().unwrap();
        assert_eq!(streams.len(), images.len(), "{name}");
        for img in images {
            let s = streams
                .iter()
                .find(|s| s["topic"] == img["topic"])
                .unwrap_or_else(|| panic!("{name}: {}", img["topic"]));
            for k in [
                "schema",
                "message_encoding",
                "encoding",
                "width",
                "height",
                "camera_info_topic",
            ] {
                assert_eq!(s[k], img[k], "{name} {} {k}", img["topic"]);
            }
            assert_eq!(
                s["frames"].as_u64().unwrap() as usize,
                img["frames"].as_array().unwrap().len(),
                "{name}"
            );
            for k in ["fx", "fy", "cx", "cy"] {
                assert!(close(&s[k], &img[k]), "{name} {k}: {} vs {}", s[k], img[k]);
            }
            assert_eq!(s["intrinsics_source"], "camera_info");
            // The interop fixtures follow the ROS convention, raw images.
            assert_eq!(s["camera_info_rule"], "sibling", "{name}");
            assert_eq!(s["compression"], Value::Null, "{name}");
            let times: Vec<u64> = img["frames"]
                .as_array()
                .unwrap()
                .iter()
                .map(|f| f["log_time_ns"].as_u64().unwrap())
                .collect();
            assert_eq!(s["first_log_time_ns"].as_u64(), times.iter().min().copied());
            assert_eq!(s["last_log_time_ns"].as_u64(), times.iter().max().copied());
        }
        // The documented keys, exactly.
        for s in streams {
            let keys: BTreeSet<&str> = s.as_object().unwrap().keys().map(String::as_str).collect();
            let want_keys: BTreeSet<&str> = [
                "topic",
                "schema",
                "message_encoding",
                "encoding",
                "width",
                "height",
                "frames",
                "fx",
                "fy",
                "cx",
                "cy",
                "camera_info_topic",
                "camera_info_rule",
                "compression",
                "first_log_time_ns",
                "last_log_time_ns",
                "intrinsics_source",
            ]
            .into();
            assert_eq!(keys, want_keys);
        }
    }
}

#[test]
fn frames_of_the_interop_fixtures_have_the_recorded_pixels_and_headers() {
    let exp = expected();
    let limits = RangeLimits::default();
    for (name, want) in exp["files"].as_object().unwrap() {
        let log = Log::open(&interop().join(name)).unwrap();
        let frames: Vec<FrameItem> = log
            .frames(&ReadOptions::default())
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        for img in want["images"].as_array().unwrap() {
            let topic = img["topic"].as_str().unwrap();
            let encoding = img["encoding"].as_str().unwrap();
            let mine: Vec<&dce::log::DepthFrame> = frames
                .iter()
                .filter_map(|f| match f {
                    FrameItem::Frame(f) if f.topic == topic => Some(&**f),
                    FrameItem::Skipped {
                        topic: t, reason, ..
                    } if t == topic => panic!("{name} {topic}: {reason}"),
                    _ => None,
                })
                .collect();
            let wf = img["frames"].as_array().unwrap();
            assert_eq!(mine.len(), wf.len(), "{name} {topic}");
            for (k, (f, w)) in mine.iter().zip(wf).enumerate() {
                assert_eq!(f.index, k as u64);
                assert_eq!(f.log_time_ns, w["log_time_ns"].as_u64().unwrap());
                assert_eq!(f.publish_time_ns, w["publish_time_ns"].as_u64().unwrap());
                assert_eq!(f.sequence as u64, w["sequence"].as_u64().unwrap());
                assert_eq!(f.header.stamp_sec, w["stamp_sec"].as_i64().unwrap());
                assert_eq!(
                    f.header.stamp_nsec as u64,
                    w["stamp_nsec"].as_u64().unwrap()
                );
                assert_eq!(f.header.frame_id, img["frame_id"].as_str().unwrap());
                assert_eq!(f.header.seq as u64, w["seq"].as_u64().unwrap());
                assert_eq!(f.encoding.ros_name(), encoding);
                assert!(close(&serde_json::json!(f.intrinsics.fx), &img["fx"]));
                let want_px: Vec<f32> = w["sample_bits"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|b| {
                        let b = b.as_u64().unwrap();
                        if encoding == "32FC1" {
                            DepthImage::canonical(f32::from_bits(b as u32), limits)
                        } else if b == 0 {
                            0.0
                        } else {
                            DepthImage::canonical(b as f32 / 1000.0, limits)
                        }
                    })
                    .collect();
                assert_eq!(f.image.depth_m.len(), want_px.len());
                for (i, (a, b)) in f.image.depth_m.iter().zip(&want_px).enumerate() {
                    assert!(
                        a.to_bits() == b.to_bits(),
                        "{name} {topic} frame {k} pixel {i}: {a} vs {b}"
                    );
                }
            }
        }
    }
}

#[test]
fn human_form_lists_streams_intrinsics_and_other_channels() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_log(&dir.path().join("log.mcap"), &Spec::default());
    let o = dce(&["info", path.to_str().unwrap()]);
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(0), "{err}");
    assert!(
        out.contains("\"ros2\" profile, 4 channels, 20 messages"),
        "{out}"
    );
    assert!(
        out.contains(&format!("depth streams:\n  {DEPTH}\n")),
        "{out}"
    );
    assert!(out.contains("sensor_msgs/msg/Image (cdr), 32FC1 8x6, 5 frames, log time 1.000000000 .. 1.400000000 s"), "{out}");
    assert!(out.contains(&format!("intrinsics fx 100.000 fy 101.000 cx 4.000 cy 3.000 (4.6 deg horizontal field of view), from camera info {INFO}")), "{out}");
    let other = out.split("other channels:").nth(1).unwrap();
    assert!(
        other.contains("/cam/color/image_raw")
            && other.contains("/chatter")
            && other.contains(INFO),
        "{out}"
    );
    assert!(!other.contains(&format!("{DEPTH} ")), "{out}");
    // --depth-topic and --intrinsics reach the reader.
    let v = info_json(&path);
    assert_eq!(v["depth_streams"].as_array().unwrap().len(), 1);
    let o = dce(&[
        "info",
        "--json",
        "--depth-topic",
        "/cam/color/image_raw",
        "--intrinsics",
        "5,6,1,1",
        path.to_str().unwrap(),
    ]);
    let v: Value = serde_json::from_str(&text(&o).0).unwrap();
    assert_eq!(v["depth_streams"][0]["encoding"], Value::Null);
    assert_eq!(v["depth_streams"][0]["fx"], 5.0);
    assert_eq!(v["depth_streams"][0]["intrinsics_source"], "--intrinsics");
}
