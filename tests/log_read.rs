//! Reading depth frames: discovery, camera info pairing, intrinsics, pixel values, order and
//! chunk-level access, on logs the tests write themselves.

use crate::log_support::*;
use dce::log::{FrameItem, IntrinsicsOverride, Log, ReadOptions};
use dce::msg::ImageFamily;

fn frames(log: &Log, opts: &ReadOptions) -> Vec<FrameItem> {
    log.frames(opts)
        .unwrap()
        .collect::<Result<Vec<_>, _>>()
        .unwrap()
}

fn only_frames(items: Vec<FrameItem>) -> Vec<dce::log::DepthFrame> {
    items
        .into_iter()
        .map(|i| match i {
            FrameItem::Frame(f) => *f,
            FrameItem::Skipped { reason, .. } => panic!("skipped: {reason}"),
        })
        .collect()
}

#[test]
fn every_family_reads_back_with_pixels_intrinsics_and_times() {
    let dir = tempfile::tempdir().unwrap();
    for family in [
        ImageFamily::Ros2Cdr,
        ImageFamily::Ros1,
        ImageFamily::FoxgloveProtobuf,
        ImageFamily::FoxgloveJson,
    ] {
        for encoding in ["32FC1", "16UC1"] {
            let path = dir.path().join(format!("{family:?}-{encoding}.mcap"));
            write_log(
                &path,
                &Spec {
                    family,
                    encoding,
                    pad: 4,
                    ..Spec::default()
                },
            );
            let log = Log::open(&path).unwrap();
            let streams = log.depth_streams(&ReadOptions::default()).unwrap();
            assert_eq!(
                streams.len(),
                1,
                "{family:?}: the rgb8 image is not a depth stream"
            );
            let s = &streams[0];
            assert_eq!(
                (s.topic.as_str(), s.width, s.height, s.frames),
                (DEPTH, 8, 6, 5)
            );
            assert_eq!(s.encoding.unwrap().ros_name(), encoding);
            assert_eq!(s.family, family);
            assert_eq!(s.camera_info_topic.as_deref(), Some(INFO));
            assert_eq!(s.intrinsics_source, "camera_info");
            let i = s.intrinsics.unwrap();
            assert_eq!((i.fx, i.fy, i.cx, i.cy), (100.0, 101.0, 4.0, 3.0));
            assert_eq!(
                (s.first_log_time_ns, s.last_log_time_ns),
                (Some(frame_time(0)), Some(frame_time(4)))
            );

            let fs = only_frames(frames(&log, &ReadOptions::default()));
            assert_eq!(fs.len(), 5);
            for (k, f) in fs.iter().enumerate() {
                let k = k as u32;
                assert_eq!(
                    (f.index, f.log_time_ns, f.publish_time_ns),
                    (k as u64, frame_time(k), frame_time(k) + 7)
                );
                assert_eq!(f.header.stamp_sec, 100 + k as i64);
                assert_eq!(f.header.frame_id, "cam_depth");
                assert_eq!((f.image.width, f.image.height), (8, 6));
                let tol = if encoding == "32FC1" { 1e-6 } else { 6e-4 };
                for (u, v) in [(0, 0), (7, 5), (3, 2)] {
                    let want = depth_at(k, u, v);
                    assert!(
                        (f.image.get(u, v) - want).abs() < tol,
                        "{family:?} {encoding} ({u},{v}): {} vs {want}",
                        f.image.get(u, v)
                    );
                }
                assert_eq!((f.intrinsics.width, f.intrinsics.fx), (8, 100.0));
            }
        }
    }
}

#[test]
fn camera_info_of_another_size_is_scaled_and_overrides_win() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_log(
        &dir.path().join("scaled.mcap"),
        &Spec {
            info: Some((16, 12)),
            ..Spec::default()
        },
    );
    let log = Log::open(&path).unwrap();
    let s = &log.depth_streams(&ReadOptions::default()).unwrap()[0];
    let i = s.intrinsics.unwrap();
    // K was for 16x12 (fx 100, fy 101, cx 8, cy 6); the images are 8x6.
    assert_eq!(
        (i.width, i.height, i.fx, i.fy, i.cx, i.cy),
        (8, 6, 50.0, 50.5, 4.0, 3.0)
    );

    let opts = ReadOptions {
        intrinsics: IntrinsicsOverride::Pinhole {
            fx: 9.0,
            fy: 10.0,
            cx: 3.5,
            cy: 2.5,
        },
        ..Default::default()
    };
    let s = &log.depth_streams(&opts).unwrap()[0];
    assert_eq!(s.intrinsics_source, "--intrinsics");
    assert_eq!(s.camera_info_topic, None);
    let f = &only_frames(frames(&log, &opts))[0];
    assert_eq!(
        (
            f.intrinsics.fx,
            f.intrinsics.fy,
            f.intrinsics.cx,
            f.intrinsics.cy,
            f.intrinsics.width
        ),
        (9.0, 10.0, 3.5, 2.5, 8)
    );

    let opts = ReadOptions {
        intrinsics: IntrinsicsOverride::HfovDeg(90.0),
        ..Default::default()
    };
    let f = &only_frames(frames(&log, &opts))[0];
    assert!(
        (f.intrinsics.fx - 4.0).abs() < 1e-9 && f.intrinsics.cx == 4.0 && f.intrinsics.cy == 3.0
    );
}

#[test]
fn depth_topic_option_and_derived_topics() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_log(&dir.path().join("a.mcap"), &Spec::default());
    let log = Log::open(&path).unwrap();
    // The rgb8 stream can be named explicitly: its frames are skipped, with the reason.
    let opts = ReadOptions {
        depth_topics: vec!["/cam/color/image_raw".into()],
        intrinsics: IntrinsicsOverride::HfovDeg(60.0),
        ..Default::default()
    };
    let items = frames(&log, &opts);
    assert_eq!(items.len(), 5);
    for i in &items {
        match i {
            FrameItem::Skipped { topic, reason, .. } => {
                assert_eq!(topic, "/cam/color/image_raw");
                assert!(
                    reason.contains("\"rgb8\" is not a depth encoding"),
                    "{reason}"
                );
            }
            FrameItem::Frame(_) => panic!("rgb8 decoded as depth"),
        }
    }
    // With --strict the first one is an error naming file, topic and log time.
    let strict = ReadOptions {
        strict: true,
        ..opts.clone()
    };
    let err = log
        .frames(&strict)
        .unwrap()
        .find_map(|r| r.err())
        .unwrap()
        .to_string();
    assert!(
        err.contains("a.mcap")
            && err.contains("/cam/color/image_raw")
            && err.contains(&(frame_time(0) + 1).to_string())
            && err.contains("--strict"),
        "{err}"
    );
    // A topic that does not exist, or is not an image.
    let e = log
        .depth_streams(&ReadOptions {
            depth_topics: vec!["/nope".into()],
            ..Default::default()
        })
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("there is no topic /nope") && e.contains(DEPTH),
        "{e}"
    );
    let e = log
        .depth_streams(&ReadOptions {
            depth_topics: vec!["/chatter".into()],
            ..Default::default()
        })
        .unwrap_err()
        .to_string();
    assert!(e.contains("/chatter is not an image channel"), "{e}");
}

#[test]
fn chunk_access_matches_the_stream() {
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        (
            "small-chunks.mcap",
            Raw {
                compression: Some(mcap::Compression::Zstd),
                chunked: true,
                chunk_size: Some(1500),
            },
        ),
        (
            "lz4.mcap",
            Raw {
                compression: Some(mcap::Compression::Lz4),
                chunked: true,
                chunk_size: Some(3000),
            },
        ),
        (
            "unchunked.mcap",
            Raw {
                compression: None,
                chunked: false,
                chunk_size: None,
            },
        ),
    ];
    for (name, raw) in cases {
        let path = write_raw(&dir.path().join(name), 150, raw, |_, _| {});
        let log = Log::open(&path).unwrap();
        let opts = ReadOptions::default();
        let all = only_frames(frames(&log, &opts));
        assert_eq!(all.len(), 150, "{name}");
        let n = log.chunk_count().unwrap();
        assert!(n > 2, "{name}: {n} chunks");
        let mut from_chunks = Vec::new();
        for c in 0..n {
            from_chunks.extend(only_frames(log.frames_in_chunk(c, &[], &opts).unwrap()));
        }
        assert_eq!(from_chunks.len(), 150, "{name}");
        for (a, b) in all.iter().zip(&from_chunks) {
            assert_eq!(
                (a.index, a.log_time_ns, a.sequence),
                (b.index, b.log_time_ns, b.sequence),
                "{name}"
            );
            assert_eq!(a.image, b.image);
        }
        assert!(log
            .frames_in_chunk(n, &[], &opts)
            .unwrap_err()
            .to_string()
            .contains(&format!("chunk {n} does not exist")));
    }
}

#[test]
fn nearest_camera_info_wins_when_it_changes() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("changing.mcap");
    let mut w = dce::log::LogWriter::create(&path, "ros2").unwrap();
    let none = Default::default();
    let depth = w
        .add_channel(
            DEPTH,
            ImageFamily::Ros2Cdr,
            dce::msg::SchemaKind::Image,
            &none,
        )
        .unwrap();
    let info = w
        .add_channel(
            INFO,
            ImageFamily::Ros2Cdr,
            dce::msg::SchemaKind::CameraInfo,
            &none,
        )
        .unwrap();
    let enc = |fx| dce::msg::encode_camera_info(ImageFamily::Ros2Cdr, &camera_info(8, 6, fx));
    w.write(info, 100, 100, &enc(10.0)).unwrap();
    w.write(info, 1000, 1000, &enc(20.0)).unwrap();
    for (k, t) in [(0u32, 90u64), (1, 540), (2, 560), (3, 2000)] {
        w.write(
            depth,
            t,
            t,
            &dce::msg::encode_image(ImageFamily::Ros2Cdr, &image(k, 8, 6, "32FC1", 0)),
        )
        .unwrap();
    }
    w.finish().unwrap();
    let log = Log::open(&path).unwrap();
    let fx: Vec<f64> = only_frames(frames(&log, &ReadOptions::default()))
        .iter()
        .map(|f| f.intrinsics.fx)
        .collect();
    assert_eq!(fx, vec![10.0, 10.0, 20.0, 20.0]);
}
