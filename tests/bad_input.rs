//! Bad input: each case gives a clear error (file, where, why), a non-zero exit code and no
//! panic, and leaves no output file behind; `--recover` keeps what can be read.

use std::path::{Path, PathBuf};

use crate::log_support::*;
use dce::log::{rewrite, Derived, FrameItem, Log, ReadOptions};

fn many_chunks(dir: &Path, name: &str, compression: Option<mcap::Compression>) -> PathBuf {
    write_raw(
        &dir.join(name),
        40,
        Raw {
            compression,
            chunked: true,
            chunk_size: Some(1500),
        },
        |_, _| {},
    )
}

fn identity(f: &dce::log::DepthFrame) -> dce::Result<Vec<Derived>> {
    Ok(vec![Derived::Image {
        suffix: "collision".into(),
        metres: f.image.depth_m.clone(),
    }])
}

fn assert_failed(o: &std::process::Output, needles: &[&str]) {
    let (out, err) = text(o);
    assert_eq!(o.status.code(), Some(1), "stdout {out}\nstderr {err}");
    for n in needles {
        assert!(err.contains(n), "stderr lacks {n:?}:\n{err}");
    }
}

#[test]
fn truncated_files_fail_and_recover_keeps_the_complete_chunks() {
    let dir = tempfile::tempdir().unwrap();
    let good = many_chunks(dir.path(), "good.mcap", Some(mcap::Compression::Zstd));
    let bytes = std::fs::read(&good).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 3 / 5]).unwrap();
    let cut_s = cut.to_str().unwrap();
    assert_failed(
        &dce(&["info", cut_s]),
        &["cut.mcap", "truncated", "--recover"],
    );

    let o = dce(&["--recover", "info", "--json", cut_s]);
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(3), "finished but lost data: {err}");
    assert!(err.contains("lost:") && err.contains("truncated"), "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let frames = v["depth_streams"][0]["frames"].as_u64().unwrap();
    assert!(
        frames > 5 && frames < 40,
        "kept the complete chunks: {frames}"
    );

    // The frame stream yields every complete frame before the error.
    let log = Log::open(&cut).unwrap();
    let opts = ReadOptions {
        recover: true,
        ..Default::default()
    };
    let n = log
        .frames(&opts)
        .unwrap()
        .filter(|r| matches!(r, Ok(FrameItem::Frame(_))))
        .count();
    assert_eq!(n as u64, frames);
    assert!(
        log.lost().iter().any(|l| l.contains("truncated")),
        "{:?}",
        log.lost()
    );

    // Cut at every offset: never a panic, always an error or a clean recovery.
    for len in (0..bytes.len()).step_by(97) {
        std::fs::write(&cut, &bytes[..len]).unwrap();
        for recover in [false, true] {
            let opts = ReadOptions {
                recover,
                ..Default::default()
            };
            if let Ok(log) = Log::open(&cut) {
                if let Ok(frames) = log.frames(&opts) {
                    for r in frames {
                        if let Err(e) = r {
                            assert!(e.to_string().contains("cut.mcap"), "{e}");
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn a_flipped_chunk_byte_is_a_crc_error() {
    let dir = tempfile::tempdir().unwrap();
    let good = many_chunks(dir.path(), "good.mcap", None);
    let mut bytes = std::fs::read(&good).unwrap();
    // A pixel of frame 20 (uncompressed chunks: the bytes are in the file as they are).
    let needle = depth_at(20, 3, 2).to_le_bytes();
    let at = bytes.windows(4).position(|w| w == needle).unwrap();
    bytes[at] ^= 0x40;
    let bad = dir.path().join("flipped.mcap");
    std::fs::write(&bad, &bytes).unwrap();
    let bad_s = bad.to_str().unwrap();
    assert_failed(
        &dce(&["info", bad_s]),
        &[
            "flipped.mcap",
            "chunk",
            "CRC mismatch",
            "at byte",
            "--recover",
        ],
    );

    let o = dce(&["--recover", "info", "--json", bad_s]);
    let (out, err) = text(&o);
    assert_eq!(o.status.code(), Some(3), "{err}");
    assert!(err.contains("CRC mismatch"), "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let frames = v["depth_streams"][0]["frames"].as_u64().unwrap();
    assert!(
        (35..40).contains(&frames),
        "only the damaged chunk is lost: {frames}"
    );

    // A rewrite with --recover writes a valid MCAP without the damaged chunk and says so.
    let out = dir.path().join("out.mcap");
    let summary = rewrite::rewrite(
        &bad,
        &out,
        &ReadOptions {
            recover: true,
            ..Default::default()
        },
        &[],
        &identity,
        &indicatif::ProgressBar::hidden(),
    )
    .unwrap();
    assert_eq!(summary.frames, frames);
    assert!(
        summary.lost.iter().any(|l| l.contains("CRC mismatch")),
        "{:?}",
        summary.lost
    );
    let data = std::fs::read(&out).unwrap();
    let mut per_topic = std::collections::BTreeMap::<String, u64>::new();
    for m in mcap::MessageStream::new(&data).unwrap() {
        *per_topic
            .entry(m.unwrap().channel.topic.clone())
            .or_default() += 1;
    }
    assert_eq!(per_topic[DEPTH], frames);
    assert_eq!(per_topic[&format!("{DEPTH}/collision")], frames);
    assert!(
        per_topic[INFO] >= 35 && per_topic[INFO] < 40,
        "{per_topic:?}"
    );
    // Without it: an error and no output.
    std::fs::remove_file(&out).unwrap();
    let before = files_in(dir.path());
    let e = rewrite::rewrite(
        &bad,
        &out,
        &ReadOptions::default(),
        &[],
        &identity,
        &indicatif::ProgressBar::hidden(),
    )
    .unwrap_err();
    assert!(e.to_string().contains("CRC mismatch"), "{e}");
    assert_eq!(files_in(dir.path()), before);
}

#[test]
fn bad_frames_are_skipped_with_reasons_and_strict_fails() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_raw(
        &dir.path().join("frames.mcap"),
        8,
        Raw {
            compression: Some(mcap::Compression::Zstd),
            chunked: true,
            chunk_size: None,
        },
        |i, img| match i {
            2 => img.data.truncate(100),       // data shorter than step x height
            4 => img.encoding = "bgr8".into(), // not a depth encoding
            6 => img.width = 50,               // dimensions that do not fit the data
            _ => {}
        },
    );
    let log = Log::open(&path).unwrap();
    let items: Vec<FrameItem> = log
        .frames(&ReadOptions::default())
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(items.len(), 8);
    let reasons: Vec<(u64, String)> = items
        .iter()
        .filter_map(|i| match i {
            FrameItem::Skipped {
                log_time_ns,
                reason,
                ..
            } => Some((*log_time_ns, reason.clone())),
            _ => None,
        })
        .collect();
    assert_eq!(reasons.len(), 3, "{reasons:?}");
    assert_eq!(reasons[0].0, frame_time(2));
    assert!(
        reasons[0]
            .1
            .contains("data has 100 bytes, step 32 x height 6 needs 192"),
        "{}",
        reasons[0].1
    );
    assert!(
        reasons[1].1.contains("\"bgr8\" is not a depth encoding"),
        "{}",
        reasons[1].1
    );
    assert!(
        reasons[2].1.contains("step 32 is smaller than width 50"),
        "{}",
        reasons[2].1
    );

    // A rewrite records the skips and copies the frames untouched; --strict fails, no file.
    let pb = indicatif::ProgressBar::hidden();
    let out = dir.path().join("out.mcap");
    let s = rewrite::rewrite(&path, &out, &ReadOptions::default(), &[], &identity, &pb).unwrap();
    assert_eq!((s.frames, s.skipped.len(), s.messages_added), (5, 3, 5));
    std::fs::remove_file(&out).unwrap();
    let before = files_in(dir.path());
    let e = rewrite::rewrite(
        &path,
        &out,
        &ReadOptions {
            strict: true,
            ..Default::default()
        },
        &[],
        &identity,
        &pb,
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("frames.mcap")
            && e.contains(DEPTH)
            && e.contains(&frame_time(2).to_string())
            && e.contains("data has 100 bytes"),
        "{e}"
    );
    assert_eq!(files_in(dir.path()), before);
}

#[test]
fn logs_without_depth_or_intrinsics_say_how_to_fix_it() {
    let dir = tempfile::tempdir().unwrap();
    let conformance = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/conformance/OneMessage/OneMessage-ch-chx-mx.mcap");
    assert_failed(
        &dce(&["info", conformance.to_str().unwrap()]),
        &[
            "OneMessage-ch-chx-mx.mcap",
            "no depth stream",
            "example (Example)",
            "--depth-topic",
        ],
    );

    let rgb = write_raw(
        &dir.path().join("rgb.mcap"),
        3,
        Raw {
            compression: None,
            chunked: true,
            chunk_size: None,
        },
        |_, img| img.encoding = "rgb8".into(),
    );
    assert_failed(
        &dce(&["info", rgb.to_str().unwrap()]),
        &[
            "rgb.mcap",
            "no depth stream",
            "/cam/depth/image_raw (encoding rgb8)",
        ],
    );

    let no_info = write_log(
        &dir.path().join("noinfo.mcap"),
        &Spec {
            info: None,
            ..Spec::default()
        },
    );
    let s = no_info.to_str().unwrap();
    assert_failed(
        &dce(&["info", s]),
        &[
            "noinfo.mcap",
            DEPTH,
            "no camera intrinsics",
            "pass --intrinsics fx,fy,cx,cy or --hfov DEG",
        ],
    );
    let o = dce(&["info", "--json", "--hfov", "90", s]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o).1);
    let v: serde_json::Value = serde_json::from_str(&text(&o).0).unwrap();
    assert!((v["depth_streams"][0]["fx"].as_f64().unwrap() - 4.0).abs() < 1e-9);
    assert_eq!(v["depth_streams"][0]["intrinsics_source"], "--hfov");
    assert_failed(
        &dce(&["info", "--intrinsics", "1,2,3", s]),
        &["fx,fy,cx,cy"],
    );
}

#[test]
fn not_mcap_missing_and_output_is_input() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"this is not a log at all, just text").unwrap();
    assert_failed(
        &dce(&["info", junk.to_str().unwrap()]),
        &["junk.mcap", "not an MCAP file", "bad magic"],
    );
    let tiny = dir.path().join("tiny.mcap");
    std::fs::write(&tiny, b"\x89MC").unwrap();
    assert_failed(
        &dce(&["info", tiny.to_str().unwrap()]),
        &["tiny.mcap", "shorter than the 8 magic bytes"],
    );
    let missing = dir.path().join("missing.mcap");
    assert_failed(
        &dce(&["info", missing.to_str().unwrap()]),
        &["missing.mcap", "no such file"],
    );

    let input = write_log(&dir.path().join("in.mcap"), &Spec::default());
    let before = files_in(dir.path());
    let pb = indicatif::ProgressBar::hidden();
    let e = rewrite::rewrite(&input, &input, &ReadOptions::default(), &[], &identity, &pb)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("in.mcap") && e.contains("the output is the input"),
        "{e}"
    );
    let e = rewrite::rewrite(
        &input,
        &dir.path().join("no/such/dir/out.mcap"),
        &ReadOptions::default(),
        &[],
        &identity,
        &pb,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("does not exist"), "{e}");
    assert_eq!(files_in(dir.path()), before);
}
