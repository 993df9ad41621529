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
    let o = dce(&["info", missing.to_str().unwrap()]);
    assert_failed(&o, &["missing.mcap", "no such file"]);
    // Said once: the io error is the message, not also its cause.
    let (_, err) = text(&o);
    assert_eq!(err.matches("no such file").count(), 1, "{err}");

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

/// Top-level records of an MCAP file: (opcode, offset, length).
fn top_level_records(bytes: &[u8]) -> Vec<(u8, usize, u64)> {
    let mut out = Vec::new();
    let mut pos = 8;
    while pos + 9 <= bytes.len() {
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap());
        out.push((bytes[pos], pos, len));
        if bytes[pos] == 0x02 {
            break;
        }
        pos += 9 + len as usize;
    }
    out
}

fn depth_frames(path: &Path, recover: bool) -> dce::Result<(u64, Vec<String>)> {
    let log = Log::open(path)?;
    let opts = ReadOptions {
        recover,
        ..Default::default()
    };
    let mut n = 0;
    for item in log.frames(&opts)? {
        if let FrameItem::Frame(_) = item? {
            n += 1;
        }
    }
    Ok((n, log.lost()))
}

/// Zeroes the footer's summary start: the file then has no chunk index to resync with.
fn drop_summary_pointer(bytes: &mut [u8]) {
    let footer = bytes.len() - 8 - 29;
    assert_eq!(bytes[footer], 0x02);
    bytes[footer + 9..footer + 17].fill(0);
}

#[test]
fn recover_resyncs_after_a_damaged_record_length_outside_chunks() {
    let dir = tempfile::tempdir().unwrap();
    let good = many_chunks(dir.path(), "good.mcap", Some(mcap::Compression::Zstd));
    let bytes = std::fs::read(&good).unwrap();
    let chunks: Vec<_> = top_level_records(&bytes)
        .into_iter()
        .filter(|r| r.0 == 0x06)
        .collect();
    assert!(chunks.len() >= 8, "{} chunks", chunks.len());
    let (total, _) = depth_frames(&good, false).unwrap();
    assert_eq!(total, 40);

    // Chunk 3's length: garbage past the end of the file, and a few bytes too long (the
    // reader lands inside the records after it), each with and without the summary.
    let (_, at, len) = chunks[3];
    for (name, new_len) in [("huge", 0xdead_beef_dead_beefu64), ("long", len + 37)] {
        for with_summary in [true, false] {
            let mut bad = bytes.clone();
            bad[at + 1..at + 9].copy_from_slice(&new_len.to_le_bytes());
            if !with_summary {
                drop_summary_pointer(&mut bad);
            }
            let path = dir.path().join(format!("{name}_{with_summary}.mcap"));
            std::fs::write(&path, &bad).unwrap();
            let e = depth_frames(&path, false).unwrap_err().to_string();
            assert!(e.contains("--recover"), "{name}: {e}");
            let (kept, lost) = depth_frames(&path, true).unwrap();
            // The chunk whose length is damaged cannot be trusted; every other chunk is read.
            assert!(
                kept >= total - 6 && kept < total || name == "long" && kept <= total,
                "{name} summary={with_summary}: kept {kept} of {total}, lost {lost:?}"
            );
            assert!(kept > 25, "{name}: went on after the damage: {kept}");
            let note = lost.join("\n");
            assert!(note.contains("skipped bytes"), "{note}");
            if with_summary && name == "huge" {
                assert!(note.contains("chunk index"), "{note}");
            }
            // `dce info --recover` says so and exits 3.
            let o = dce(&["--recover", "info", path.to_str().unwrap()]);
            let (_, err) = text(&o);
            assert_eq!(o.status.code(), Some(3), "{err}");
            assert!(err.contains("skipped bytes"), "{err}");
        }
    }
}

#[test]
fn recover_resyncs_after_a_damaged_record_length_inside_a_chunk() {
    let dir = tempfile::tempdir().unwrap();
    let good = many_chunks(dir.path(), "good.mcap", None);
    let bytes = std::fs::read(&good).unwrap();
    let (total, _) = depth_frames(&good, false).unwrap();
    let (_, at, _) = top_level_records(&bytes)
        .into_iter()
        .filter(|r| r.0 == 0x06)
        .nth(4)
        .unwrap();
    // An uncompressed chunk: message_start, message_end, size, crc, "" , records length, records.
    let body = at + 9;
    let crc_at = body + 24;
    let comp_len = u32::from_le_bytes(bytes[crc_at + 4..crc_at + 8].try_into().unwrap()) as usize;
    assert_eq!(comp_len, 0, "uncompressed");
    let records_len =
        u64::from_le_bytes(bytes[crc_at + 8..crc_at + 16].try_into().unwrap()) as usize;
    let records_at = crc_at + 16;
    let inner = top_level_records_in(&bytes[records_at..records_at + records_len]);
    let messages: Vec<_> = inner.iter().filter(|r| r.0 == 0x05).collect();
    assert!(messages.len() >= 2, "{inner:?}");
    // The first message of the chunk gets a length running past the chunk; the CRC is made to
    // match, as a buggy writer would.
    let mut bad = bytes.clone();
    let m = records_at + messages[0].1;
    bad[m + 1..m + 9].copy_from_slice(&(records_len as u64 * 3).to_le_bytes());
    let crc = crc32fast::hash(&bad[records_at..records_at + records_len]);
    bad[crc_at..crc_at + 4].copy_from_slice(&crc.to_le_bytes());
    let path = dir.path().join("inner.mcap");
    std::fs::write(&path, &bad).unwrap();

    let e = depth_frames(&path, false).unwrap_err().to_string();
    assert!(e.contains("claims") && e.contains("--recover"), "{e}");
    let (kept, lost) = depth_frames(&path, true).unwrap();
    let note = lost.join("\n");
    assert!(
        note.contains("chunk") && note.contains("skipped bytes"),
        "{note}"
    );
    // Only the message whose length is damaged is lost, not its chunk.
    assert!(
        kept >= total - 1 && kept < total + 1,
        "kept {kept} of {total}: {note}"
    );
}

fn top_level_records_in(buf: &[u8]) -> Vec<(u8, usize, u64)> {
    let mut out = Vec::new();
    let mut pos = 0;
    while pos + 9 <= buf.len() {
        let len = u64::from_le_bytes(buf[pos + 1..pos + 9].try_into().unwrap());
        out.push((buf[pos], pos, len));
        pos += 9 + len as usize;
    }
    out
}

#[test]
fn garbage_lengths_at_every_chunk_never_panic() {
    // Every chunk in turn, and every record header byte of it: an error without --recover, and
    // with it a clean finish that keeps most frames.
    let dir = tempfile::tempdir().unwrap();
    let good = many_chunks(dir.path(), "good.mcap", Some(mcap::Compression::Lz4));
    let bytes = std::fs::read(&good).unwrap();
    let path = dir.path().join("bad.mcap");
    for (opcode, at, _) in top_level_records(&bytes) {
        if opcode == 0x02 {
            continue;
        }
        for byte in [1usize, 2, 5, 8] {
            let mut bad = bytes.clone();
            bad[at + byte] ^= 0x5a;
            std::fs::write(&path, &bad).unwrap();
            let _ = depth_frames(&path, false);
            if let Ok((kept, _)) = depth_frames(&path, true) {
                assert!(kept <= 40);
            }
        }
    }
}
