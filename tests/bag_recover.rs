//! `--recover` on bags (issue #8): for each bag kind a good bag, damaged by the test (bytes
//! flipped inside a chunk or a page, the file cut in the middle of a later chunk). Without
//! `--recover` the command fails naming the file and where; with it `dce convert` exits 3, writes
//! a valid MCAP holding exactly the messages that were not damaged, and says what was lost.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::bag_fixtures::{self, expected, fixture, sha};
use crate::log_support::*;
use dce::msg::{self, ImageFamily};
use serde_json::Value;

/// (topic, log time, sha256 of the bytes) of a message.
type Msg = (String, u64, String);

fn sorted(mut v: Vec<Msg>) -> Vec<Msg> {
    v.sort();
    v
}

/// The messages of a fixture bag, from its `.expected.json` (written by `rosbags`).
fn expected_messages(name: &str) -> Vec<Msg> {
    bag_fixtures::expected_messages(&expected(name))
        .into_iter()
        .map(|m| (m.topic, m.log_time_ns, m.sha256))
        .collect()
}

/// Every message of an MCAP file, read by the `mcap` crate (which also checks that the file is
/// whole: summary, CRCs). Sorted.
fn mcap_messages(path: &Path) -> Vec<Msg> {
    let bytes = std::fs::read(path).unwrap();
    assert!(
        mcap::Summary::read(&bytes).unwrap().is_some(),
        "{}: a finished MCAP",
        path.display()
    );
    sorted(
        mcap::MessageStream::new(&bytes)
            .unwrap()
            .map(|m| {
                let m = m.unwrap();
                (m.channel.topic.clone(), m.log_time, sha(&m.data))
            })
            .collect(),
    )
}

/// `dce [--recover] convert IN OUT --json`: the process and its JSON summary (when it printed one).
fn convert(input: &Path, output: &Path, recover: bool) -> (std::process::Output, Option<Value>) {
    let mut args = vec!["--quiet"];
    if recover {
        args.push("--recover");
    }
    args.extend([
        "convert",
        input.to_str().unwrap(),
        output.to_str().unwrap(),
        "--json",
    ]);
    let o = dce(&args);
    let json = serde_json::from_slice(&o.stdout).ok();
    (o, json)
}

/// Without `--recover`: `dce info` and `dce convert` fail (exit 1), naming the file and each of
/// `needles`, and convert leaves no output.
fn assert_fails(input: &Path, out: &Path, needles: &[&str]) {
    let name = input.file_name().unwrap().to_string_lossy().into_owned();
    let info = dce(&["info", input.to_str().unwrap()]);
    let (conv, _) = convert(input, out, false);
    for (what, o) in [("info", &info), ("convert", &conv)] {
        let (_, err) = text(o);
        assert_eq!(o.status.code(), Some(1), "{what} {name}: {err}");
        assert!(err.contains(&name), "{what}: names {name}: {err}");
        for n in needles {
            assert!(err.contains(n), "{what} {name}: lacks {n:?}: {err}");
        }
    }
    assert!(!out.exists(), "{name}: no output without --recover");
}

/// With `--recover`: `dce convert` exits 3 and writes a valid MCAP holding exactly `kept`; its
/// summary lists one loss per damaged part, each containing `needles`. `dce info` exits 3 too
/// and lists the same. Returns the losses.
fn assert_recovers(input: &Path, out: &Path, kept: &[Msg], needles: &[&str]) -> Vec<String> {
    let (o, json) = convert(input, out, true);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(3), "finished, data lost: {err}");
    let json = json.expect("a JSON summary");
    let lost: Vec<String> = json["lost"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l.as_str().unwrap().to_string())
        .collect();
    assert!(!lost.is_empty());
    for n in needles {
        assert!(
            lost.iter().any(|l| l.contains(n)),
            "lost lacks {n:?}: {lost:#?}"
        );
    }
    assert_eq!(json["messages"].as_u64().unwrap(), kept.len() as u64);
    assert_eq!(mcap_messages(out), sorted(kept.to_vec()));

    let info = dce(&["--recover", "info", input.to_str().unwrap()]);
    let (_, err) = text(&info);
    assert_eq!(info.status.code(), Some(3), "{err}");
    assert!(err.contains("lost:"), "{err}");
    for n in needles {
        assert!(err.contains(n), "info --recover lacks {n:?}: {err}");
    }
    lost
}

/// The commands that read through `dce::log::Log` (collide, encode, ...): a rewrite of the
/// damaged bag with `--recover` writes every message kept (the copy) plus one derived image per
/// depth frame kept, and says what was lost; without it, it fails naming the damage.
fn assert_rewrite_recovers(input: &Path, kept: &[Msg], err_needle: &str, lost_needle: &str) {
    use dce::log::{rewrite, Derived, ReadOptions};
    let derive = |f: &dce::log::DepthFrame| -> dce::Result<Vec<Derived>> {
        Ok(vec![Derived::Image {
            suffix: "collision".into(),
            metres: f.image.depth_m.clone(),
        }])
    };
    let out = input.with_extension("rewritten.mcap");
    let bar = indicatif::ProgressBar::hidden();
    let plain = ReadOptions::default();
    let err = rewrite::rewrite(input, &out, &plain, &[], &derive, &bar).unwrap_err();
    assert!(err.to_string().contains(err_needle), "{err}");
    let opts = ReadOptions {
        recover: true,
        ..Default::default()
    };
    let summary = rewrite::rewrite(input, &out, &opts, &[], &derive, &bar).unwrap();
    assert!(
        summary.lost.iter().any(|l| l.contains(lost_needle)),
        "{:?}",
        summary.lost
    );
    let written = mcap_messages(&out);
    let copied: Vec<Msg> = written
        .iter()
        .filter(|m| !m.0.ends_with("/collision"))
        .cloned()
        .collect();
    assert_eq!(copied, sorted(kept.to_vec()));
    let derived = written.len() - copied.len();
    assert_eq!(derived as u64, summary.frames);
    let depth_kept = kept.iter().filter(|m| m.0.contains("/image_r")).count() as u64;
    assert_eq!(summary.frames + summary.skipped.len() as u64, depth_kept);
    assert!(summary.frames > 0);
}

// ---------------------------------------------------------------------------------------------
// ROS 1

/// A top-level record of a ROS 1 bag.
struct BagRecord {
    start: usize,
    data_at: usize,
    data_len: usize,
    fields: BTreeMap<String, Vec<u8>>,
}

impl BagRecord {
    fn op(&self) -> u8 {
        self.fields["op"][0]
    }
    fn u32(&self, name: &str) -> u32 {
        u32::from_le_bytes(self.fields[name][..4].try_into().unwrap())
    }
}

fn bag_records(bytes: &[u8]) -> Vec<BagRecord> {
    bag_records_from(bytes, 13)
}

/// The whole records of `bytes` from `start` on, one after the other.
fn bag_records_from(bytes: &[u8], mut start: usize) -> Vec<BagRecord> {
    let u32_at = |at: usize| u32::from_le_bytes(bytes[at..at + 4].try_into().unwrap()) as usize;
    let mut out = Vec::new();
    while start + 4 <= bytes.len() {
        let header_len = u32_at(start);
        let data_at = start + 8 + header_len;
        if data_at > bytes.len() {
            break;
        }
        let mut fields = BTreeMap::new();
        let header = &bytes[start + 4..data_at - 4];
        let mut p = 0;
        while p < header.len() {
            let len = u32::from_le_bytes(header[p..p + 4].try_into().unwrap()) as usize;
            let field = &header[p + 4..p + 4 + len];
            let eq = field.iter().position(|&b| b == b'=').unwrap();
            fields.insert(
                String::from_utf8_lossy(&field[..eq]).into_owned(),
                field[eq + 1..].to_vec(),
            );
            p += 4 + len;
        }
        let data_len = u32_at(data_at - 4);
        if data_at + data_len > bytes.len() {
            break;
        }
        out.push(BagRecord {
            start,
            data_at,
            data_len,
            fields,
        });
        start = data_at + data_len;
    }
    out
}

/// The chunks of a closed ROS 1 bag in file order: (record start, data offset, data length,
/// the (topic, log time) of its messages from the index data records after it).
/// Connection id -> topic, from the bag's connection records.
fn conn_topics(bytes: &[u8]) -> BTreeMap<u32, String> {
    bag_records(bytes)
        .iter()
        .filter(|r| r.op() == 7)
        .map(|r| {
            (
                r.u32("conn"),
                String::from_utf8_lossy(&r.fields["topic"]).into_owned(),
            )
        })
        .collect()
}

/// A chunk of a ROS 1 bag: record start, data offset, data length, (topic, log time) of each
/// message in it.
type BagChunk = (usize, usize, usize, Vec<(String, u64)>);

fn bag_chunks(bytes: &[u8]) -> Vec<BagChunk> {
    let records = bag_records(bytes);
    let topics: BTreeMap<u32, String> = records
        .iter()
        .filter(|r| r.op() == 7)
        .map(|r| {
            (
                r.u32("conn"),
                String::from_utf8_lossy(&r.fields["topic"]).into_owned(),
            )
        })
        .collect();
    let mut out = Vec::new();
    for (i, r) in records.iter().enumerate() {
        if r.op() != 5 {
            continue;
        }
        let mut messages = Vec::new();
        for ix in records[i + 1..].iter().take_while(|x| x.op() == 4) {
            let topic = &topics[&ix.u32("conn")];
            let data = &bytes[ix.data_at..ix.data_at + ix.data_len];
            for e in data.chunks_exact(12) {
                let sec = u32::from_le_bytes(e[..4].try_into().unwrap()) as u64;
                let nsec = u32::from_le_bytes(e[4..8].try_into().unwrap()) as u64;
                messages.push((topic.clone(), sec * 1_000_000_000 + nsec));
            }
        }
        out.push((r.start, r.data_at, r.data_len, messages));
    }
    out
}

/// `all` without one message of each (topic, log time) in `gone`.
fn without(all: &[Msg], gone: &[(String, u64)]) -> Vec<Msg> {
    let mut gone = gone.to_vec();
    let mut out = Vec::new();
    for m in all {
        match gone.iter().position(|(t, l)| *t == m.0 && *l == m.1) {
            Some(i) => {
                gone.swap_remove(i);
            }
            None => out.push(m.clone()),
        }
    }
    assert!(gone.is_empty(), "messages not in the bag: {gone:?}");
    out
}

/// What an unclosed recording leaves: the data without the index, `index_pos` 0.
fn unindexed(bytes: &[u8]) -> Vec<u8> {
    let key = b"index_pos=";
    let at = bytes.windows(key.len()).position(|w| w == key).unwrap() + key.len();
    let pos = u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap()) as usize;
    let mut out = bytes[..pos].to_vec();
    out[at..at + 8].copy_from_slice(&0u64.to_le_bytes());
    out
}

#[test]
fn ros1_recover_skips_a_damaged_chunk_and_keeps_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["depth_none.bag", "depth_bz2.bag", "depth_lz4.bag"] {
        let bytes = std::fs::read(fixture(name)).unwrap();
        let all = expected_messages(name);
        let chunks = bag_chunks(&bytes);
        assert_eq!(chunks.len(), 7, "{name}");
        let (start, data_at, data_len, ref in_chunk) = chunks[3];
        let mut damaged = bytes.clone();
        if name == "depth_none.bag" {
            // Uncompressed: a record length inside the chunk runs past it.
            damaged[data_at..data_at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        } else {
            for b in &mut damaged[data_at + data_len / 3..data_at + data_len / 3 + 8] {
                *b ^= 0x5a;
            }
        }
        let kept = without(&all, in_chunk);
        let at = format!("at byte {start}");
        let held = format!("held {} messages", in_chunk.len());
        for (label, data) in [
            ("indexed", damaged.clone()),
            ("unindexed", unindexed(&damaged)),
        ] {
            let input = dir.path().join(format!("{label}_{name}"));
            std::fs::write(&input, &data).unwrap();
            let out = dir.path().join(format!("{label}_{name}.mcap"));
            assert_fails(&input, &out, &[&at]);
            let lost = assert_recovers(&input, &out, &kept, &[&at, &held]);
            assert_eq!(lost.len(), 1, "{label} {name}: {lost:#?}");
            assert_rewrite_recovers(&input, &kept, &at, &at);
            if label == "indexed" {
                // The index gives the chunk's log-time range too.
                let (lo, hi) = (
                    in_chunk.iter().map(|m| m.1).min().unwrap(),
                    in_chunk.iter().map(|m| m.1).max().unwrap(),
                );
                assert!(
                    lost[0].contains(&format!("of log time {lo} to")) && hi >= lo,
                    "{}",
                    lost[0]
                );
            }
        }
    }
}

/// A bag without index whose chunk record length is damaged (so the scan is out of step
/// there): without `--recover` an error naming the offset and where whole records start again;
/// with it reading goes on there. A compressed chunk is lost (what it held read from the index
/// records after it); an uncompressed one's records are records of the format as they are, so
/// none of its messages is lost.
#[test]
fn ros1_recover_resyncs_after_a_damaged_record_length() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["depth_none.bag", "depth_bz2.bag", "depth_lz4.bag"] {
        let bytes = std::fs::read(fixture(name)).unwrap();
        let all = expected_messages(name);
        let chunks = bag_chunks(&bytes);
        let (start, _, _, ref in_chunk) = chunks[3];
        let mut data = unindexed(&bytes);
        data[start..start + 4].copy_from_slice(&0x7f_ffffu32.to_le_bytes());
        let input = dir.path().join(format!("length_{name}"));
        std::fs::write(&input, &data).unwrap();
        let out = dir.path().join(format!("length_{name}.mcap"));
        let at = format!("at byte {start}");
        assert_fails(&input, &out, &[&at, "pass --recover to read on"]);
        let (kept, needles) = if name == "depth_none.bag" {
            (all.clone(), vec![at.clone(), "skipped bytes".to_string()])
        } else {
            (
                without(&all, in_chunk),
                vec![at.clone(), format!("held {} messages", in_chunk.len())],
            )
        };
        let needles: Vec<&str> = needles.iter().map(String::as_str).collect();
        let lost = assert_recovers(&input, &out, &kept, &needles);
        assert_eq!(lost.len(), 1, "{name}: {lost:#?}");
    }
}

#[test]
fn ros1_recover_keeps_everything_before_a_cut_in_a_later_chunk() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["depth_none.bag", "depth_bz2.bag", "depth_lz4.bag"] {
        let bytes = std::fs::read(fixture(name)).unwrap();
        let all = expected_messages(name);
        let chunks = bag_chunks(&bytes);
        // A dead battery: the file ends in the middle of chunk 5, the index never written.
        let (start, data_at, data_len, _) = chunks[5];
        let cut = &bytes[..data_at + data_len / 2];
        let mut gone: Vec<(String, u64)> = chunks[5..].iter().flat_map(|c| c.3.clone()).collect();
        let mut whole_before_cut = 0;
        if name == "depth_none.bag" {
            // Uncompressed, the cut chunk's records are records of the format as they are: the
            // scan reads on into them, and keeps every message that is whole before the cut.
            let topics = conn_topics(&bytes);
            for r in bag_records_from(cut, data_at)
                .iter()
                .filter(|r| r.op() == 2)
            {
                let time = &r.fields["time"];
                let sec = u32::from_le_bytes(time[..4].try_into().unwrap()) as u64;
                let nsec = u32::from_le_bytes(time[4..].try_into().unwrap()) as u64;
                let m = (topics[&r.u32("conn")].clone(), sec * 1_000_000_000 + nsec);
                let i = gone.iter().position(|g| *g == m).unwrap();
                gone.swap_remove(i);
                whole_before_cut += 1;
            }
            assert!(whole_before_cut > 0);
        }
        let kept = without(&all, &gone);
        assert!(!kept.is_empty());
        let input = dir.path().join(format!("cut_{name}"));
        std::fs::write(&input, cut).unwrap();
        let out = dir.path().join(format!("cut_{name}.mcap"));
        let at = format!("at byte {start}");
        assert_fails(&input, &out, &[&at, "truncated"]);
        let lost = assert_recovers(
            &input,
            &out,
            &kept,
            &[&at, "truncated", "could not be read"],
        );
        // The cut chunk's header, then (uncompressed) the record the file ends in.
        let notes = if whole_before_cut > 0 { 2 } else { 1 };
        assert_eq!(lost.len(), notes, "{lost:#?}");
    }
}

// ---------------------------------------------------------------------------------------------
// ROS 2, .mcap storage

const MCAP_YAML: &str = "rosbag2_bagfile_information:
  version: 5
  storage_identifier: mcap
  relative_file_paths:
    - bag_0.mcap
  compression_format: ''
  compression_mode: ''
";

/// A ROS 2 bag folder whose storage file is `storage`.
fn mcap_bag(dir: &Path, name: &str, storage: &[u8]) -> PathBuf {
    let folder = dir.join(name);
    std::fs::create_dir_all(&folder).unwrap();
    std::fs::write(folder.join("metadata.yaml"), MCAP_YAML).unwrap();
    std::fs::write(folder.join("bag_0.mcap"), storage).unwrap();
    folder
}

/// The chunks of an MCAP (from its summary), each with its messages.
fn mcap_chunks(bytes: &[u8]) -> Vec<(mcap::records::ChunkIndex, Vec<Msg>)> {
    let summary = mcap::Summary::read(bytes).unwrap().unwrap();
    let mut chunks = summary.chunk_indexes.clone();
    chunks.sort_by_key(|c| c.chunk_start_offset);
    chunks
        .into_iter()
        .map(|c| {
            let messages = summary
                .stream_chunk(bytes, &c)
                .unwrap()
                .map(|m| {
                    let m = m.unwrap();
                    (m.channel.topic.clone(), m.log_time, sha(&m.data))
                })
                .collect();
            (c, messages)
        })
        .collect()
}

/// A plain MCAP log of `frames` frames in zstd chunks of ~1.5 kB (many chunks to damage).
fn zstd_log_of_small_chunks(path: &Path, frames: u32) -> PathBuf {
    write_raw(
        path,
        frames,
        Raw {
            compression: Some(mcap::Compression::Zstd),
            chunked: true,
            chunk_size: Some(1500),
        },
        |_, _| {},
    )
}

#[test]
fn ros2_mcap_storage_recovers_as_plain_mcap_does() {
    let dir = tempfile::tempdir().unwrap();
    let good = zstd_log_of_small_chunks(&dir.path().join("good.mcap"), 40);
    let bytes = std::fs::read(&good).unwrap();
    let chunks = mcap_chunks(&bytes);
    assert!(chunks.len() >= 8, "{} chunks", chunks.len());
    let all: Vec<Msg> = chunks.iter().flat_map(|c| c.1.clone()).collect();

    // Bytes flipped inside chunk 4's compressed records.
    let (c4, in_c4) = &chunks[4];
    let mut flipped = bytes.clone();
    let mid = (c4.chunk_start_offset + c4.chunk_length / 2) as usize;
    for b in &mut flipped[mid..mid + 8] {
        *b ^= 0x5a;
    }
    let folder = mcap_bag(dir.path(), "flipped", &flipped);
    let out = dir.path().join("flipped.mcap");
    let at = format!("chunk 4 at byte {}", c4.chunk_start_offset);
    assert_fails(&folder, &out, &["bag_0.mcap", &at]);
    let kept: Vec<Msg> = chunks
        .iter()
        .enumerate()
        .filter(|(i, _)| *i != 4)
        .flat_map(|(_, c)| c.1.clone())
        .collect();
    assert_eq!(kept.len() + in_c4.len(), all.len());
    let lost = assert_recovers(&folder, &out, &kept, &["bag_0.mcap", &at]);
    assert_eq!(lost.len(), 1, "{lost:#?}");
    assert_rewrite_recovers(&folder, &kept, &at, &at);

    // The file cut in the middle of chunk 6 (no summary left: its channels are found by a
    // pass over it).
    let (c6, _) = &chunks[6];
    let cut = &bytes[..(c6.chunk_start_offset + c6.chunk_length / 2) as usize];
    let folder = mcap_bag(dir.path(), "cut", cut);
    let out = dir.path().join("cut.mcap");
    let at = format!("at byte {}", c6.chunk_start_offset);
    assert_fails(&folder, &out, &["bag_0.mcap", &at, "truncated"]);
    let kept: Vec<Msg> = chunks[..6].iter().flat_map(|c| c.1.clone()).collect();
    assert_recovers(&folder, &out, &kept, &["bag_0.mcap", &at, "truncated"]);
}

// ---------------------------------------------------------------------------------------------
// ROS 2, .db3 storage

const DB3_FRAMES: u32 = 150;

/// A `.db3` as rosbag2 writes it: depth images and camera info (each message's bytes unique),
/// inserted in time order. Returns its messages in id order.
fn write_db3(path: &Path) -> Vec<Msg> {
    let db = rusqlite::Connection::open(path).unwrap();
    db.execute_batch(
        "PRAGMA page_size = 4096;
         CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);
         INSERT INTO schema VALUES (4, 'humble');
         CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,
             serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);
         CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL,
             timestamp INTEGER NOT NULL, data BLOB NOT NULL);
         CREATE INDEX timestamp_idx ON messages (timestamp ASC);",
    )
    .unwrap();
    db.execute(
        "INSERT INTO topics VALUES (1, ?1, 'sensor_msgs/msg/Image', 'cdr', ''), \
         (2, ?2, 'sensor_msgs/msg/CameraInfo', 'cdr', '')",
        [DEPTH, INFO],
    )
    .unwrap();
    let mut messages = Vec::new();
    {
        let mut insert = |topic_id: i64, topic: &str, t: u64, data: Vec<u8>| {
            db.execute(
                "INSERT INTO messages (topic_id, timestamp, data) VALUES (?1, ?2, ?3)",
                rusqlite::params![topic_id, t as i64, data],
            )
            .unwrap();
            messages.push((topic.to_string(), t, sha(&data)));
        };
        for i in 0..DB3_FRAMES {
            let t = frame_time(i);
            let info = msg::encode_camera_info(
                ImageFamily::Ros2Cdr,
                &camera_info(8, 6, 100.0 + f64::from(i)),
            );
            insert(2, INFO, t - 1_000_000, info);
            let img = msg::encode_image(ImageFamily::Ros2Cdr, &image(i, 8, 6, "32FC1", 0));
            insert(1, DEPTH, t, img);
        }
    }
    db.close().unwrap();
    messages
}

#[test]
fn ros2_db3_recover_keeps_the_rows_that_read() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.db3");
    let all = write_db3(&good);
    let bytes = std::fs::read(&good).unwrap();
    assert!(bytes.len() > 20 * 4096, "{} bytes", bytes.len());

    // The file cut at 60% (pages missing): the rows on the pages before the cut are a prefix
    // of the table (rows are appended), those after it are lost.
    let input = dir.path().join("cut.db3");
    std::fs::write(&input, &bytes[..bytes.len() / 4096 * 6 / 10 * 4096]).unwrap();
    let out = dir.path().join("cut.mcap");
    assert_fails(&input, &out, &["sqlite"]);
    let (o, json) = convert(&input, &out, true);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(3), "{err}");
    let json = json.unwrap();
    let kept = mcap_messages(&out);
    let n = kept.len();
    assert!(n > 10 && n < all.len(), "{n} of {}", all.len());
    assert_eq!(
        kept,
        sorted(all[..n].to_vec()),
        "exactly a prefix of the rows"
    );
    let lost: Vec<&str> = json["lost"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l.as_str().unwrap())
        .collect();
    assert_eq!(lost.len(), 1, "{lost:#?}");
    assert!(
        lost[0].contains("cut.db3")
            && lost[0].contains(&format!("from id {}", n + 1))
            && lost[0].contains("could not be read"),
        "{}",
        lost[0]
    );
    let info = dce(&["--recover", "info", input.to_str().unwrap()]);
    assert_eq!(info.status.code(), Some(3), "{}", text(&info).1);

    // A damaged page in the middle: the rows on it are lost, every other row is kept, in
    // timestamp order.
    let page = 4096;
    let target = all.len() / 2;
    let db = rusqlite::Connection::open(&good).unwrap();
    let blob: Vec<u8> = db
        .query_row(
            "SELECT data FROM messages WHERE id = ?1",
            [target as i64 + 1],
            |r| r.get(0),
        )
        .unwrap();
    drop(db);
    let at = bytes.windows(blob.len()).position(|w| w == blob).unwrap();
    let page_no = at / page;
    let page_bytes = &bytes[page_no * page..(page_no + 1) * page];
    assert_eq!(page_bytes[0], 0x0d, "a table leaf page");
    let db = rusqlite::Connection::open(&good).unwrap();
    let mut on_page = Vec::new();
    for i in 0..all.len() {
        let blob: Vec<u8> = db
            .query_row(
                "SELECT data FROM messages WHERE id = ?1",
                [i as i64 + 1],
                |r| r.get(0),
            )
            .unwrap();
        if page_bytes.windows(blob.len()).any(|w| w == blob) {
            on_page.push(i);
        }
    }
    drop(db);
    assert!(
        on_page.len() > 1 && on_page.contains(&target),
        "{on_page:?}"
    );
    let mut damaged = bytes.clone();
    damaged[page_no * page] = 0x00; // not a page type
    let input = dir.path().join("page.db3");
    std::fs::write(&input, &damaged).unwrap();
    let out = dir.path().join("page.mcap");
    assert_fails(&input, &out, &["sqlite"]);
    let kept: Vec<Msg> = all
        .iter()
        .enumerate()
        .filter(|(i, _)| !on_page.contains(i))
        .map(|(_, m)| m.clone())
        .collect();
    let (first, last) = (on_page[0] + 1, on_page[on_page.len() - 1] + 1);
    let ids = format!("from id {first} to id {last}");
    let lost = assert_recovers(&input, &out, &kept, &["page.db3", &ids]);
    assert_eq!(lost.len(), 1, "{lost:#?}");
    assert_rewrite_recovers(&input, &kept, "pass --recover", &ids);
}

/// Every cut of every bag kind, and flipped bytes all over the ROS 1 bags: with `--recover` the
/// message stream always ends, never panics, and what it yields from a cut bag is the bag's own
/// messages (a cut cannot change bytes), never more of them than the bag has.
#[test]
fn recover_on_any_cut_or_flip_ends_and_yields_only_real_messages() {
    let dir = tempfile::tempdir().unwrap();
    let read = |path: &Path| -> (Vec<Msg>, usize) {
        let mut source = match dce::bag::open(path) {
            Ok(s) => s,
            Err(e) => {
                assert!(!e.to_string().is_empty());
                return (Vec::new(), 0);
            }
        };
        source.set_recover(true);
        let topics: BTreeMap<u16, String> = source
            .channels()
            .iter()
            .map(|c| (c.id, c.topic.clone()))
            .collect();
        let mut ok = Vec::new();
        let mut lost = 0;
        for m in source.messages() {
            match m {
                Ok(m) => ok.push((topics[&m.channel_id].clone(), m.log_time_ns, sha(&m.data))),
                Err(e) => {
                    assert!(
                        e.to_string().contains(&*dir.path().to_string_lossy()),
                        "{e}"
                    );
                    lost += 1;
                }
            }
        }
        (ok, lost)
    };
    let subset = |got: &[Msg], all: &[Msg], what: &str| {
        let mut left = all.to_vec();
        for m in got {
            let i = left
                .iter()
                .position(|x| x == m)
                .unwrap_or_else(|| panic!("{what}: {m:?} is not a message of the bag"));
            left.swap_remove(i);
        }
    };
    for name in ["depth_none.bag", "depth_bz2.bag", "depth_lz4.bag"] {
        let bytes = std::fs::read(fixture(name)).unwrap();
        let all = expected_messages(name);
        let path = dir.path().join(name);
        for cut in (0..bytes.len()).step_by(211) {
            std::fs::write(&path, &bytes[..cut]).unwrap();
            let (got, _) = read(&path);
            subset(&got, &all, &format!("{name} cut at {cut}"));
        }
        for at in (13..bytes.len()).step_by(173) {
            let mut flipped = bytes.clone();
            flipped[at] ^= 0xa5;
            std::fs::write(&path, &flipped).unwrap();
            let (got, _) = read(&path);
            assert!(got.len() <= all.len(), "{name} flipped at {at}");
        }
    }

    let good = zstd_log_of_small_chunks(&dir.path().join("good.mcap"), 20);
    let bytes = std::fs::read(&good).unwrap();
    let all: Vec<Msg> = mcap_chunks(&bytes).into_iter().flat_map(|c| c.1).collect();
    for cut in (0..bytes.len()).step_by(149) {
        let folder = mcap_bag(dir.path(), "cuts", &bytes[..cut]);
        let (got, _) = read(&folder);
        subset(&got, &all, &format!("bag_0.mcap cut at {cut}"));
    }

    let db3 = dir.path().join("good.db3");
    let rows = write_db3(&db3);
    let bytes = std::fs::read(&db3).unwrap();
    let path = dir.path().join("cuts.db3");
    for cut in (0..bytes.len()).step_by(4096 * 3 + 1000) {
        std::fs::write(&path, &bytes[..cut]).unwrap();
        let (got, _) = read(&path);
        subset(&got, &rows, &format!("db3 cut at {cut}"));
    }
}
