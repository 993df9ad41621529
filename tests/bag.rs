//! Bag readers against fixtures written by `rosbags` (tests/fixtures/bags/make_bags.py) and
//! against damaged copies the tests make themselves.

use std::path::{Path, PathBuf};

use dce::bag;
use dce::log::{MessageSource, SourceChannel};
use serde_json::Value;

use crate::bag_fixtures::{self, expected, fixture, sha};

/// (topic, log time, sha256, len) of every message, in the order the source yields them.
fn read_all(source: &mut dyn MessageSource) -> Vec<(String, u64, String, usize)> {
    let topics: std::collections::HashMap<u16, String> = source
        .channels()
        .iter()
        .map(|c| (c.id, c.topic.clone()))
        .collect();
    let mut out = Vec::new();
    for m in source.messages() {
        let m = m.unwrap();
        assert_eq!(m.publish_time_ns, m.log_time_ns);
        out.push((
            topics[&m.channel_id].clone(),
            m.log_time_ns,
            sha(&m.data),
            m.data.len(),
        ));
    }
    out
}

fn expected_messages(exp: &Value) -> Vec<(String, u64, String, usize)> {
    bag_fixtures::expected_messages(exp)
        .into_iter()
        .map(|m| (m.topic, m.log_time_ns, m.sha256, m.len))
        .collect()
}

fn open_err(path: &Path) -> String {
    match bag::open(path) {
        Ok(_) => panic!("{} opened", path.display()),
        Err(e) => e.to_string(),
    }
}

fn channel<'a>(channels: &'a [SourceChannel], topic: &str) -> &'a SourceChannel {
    channels
        .iter()
        .find(|c| c.topic == topic)
        .unwrap_or_else(|| panic!("no channel {topic}"))
}

fn temp_copy(name: &str, bytes: &[u8]) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(name);
    std::fs::write(&path, bytes).unwrap();
    (dir, path)
}

#[test]
fn ros1_bags_read_every_message_byte_for_byte_in_time_order() {
    for name in ["depth_none.bag", "depth_bz2.bag", "depth_lz4.bag"] {
        let exp = expected(name);
        let path = fixture(name);
        assert!(bag::is_bag(&path));
        let mut source = bag::open(&path).unwrap();
        assert_eq!(source.profile(), "ros1");
        assert!(
            source.warnings().is_empty(),
            "{name}: {:?}",
            source.warnings()
        );
        let channels = source.channels().to_vec();
        assert_eq!(channels.len(), exp["channels"].as_array().unwrap().len());
        for c in exp["channels"].as_array().unwrap() {
            let ch = channel(&channels, c["topic"].as_str().unwrap());
            let schema = ch
                .schema
                .as_ref()
                .expect("ros1 channels carry their definition");
            assert_eq!(
                schema.name,
                c["type"].as_str().unwrap().replace("/msg/", "/")
            );
            assert_eq!(schema.encoding, "ros1msg");
            assert_eq!(
                sha(&schema.data),
                c["msgdef_sha256"].as_str().unwrap(),
                "{name} {}",
                ch.topic
            );
            assert_eq!(ch.message_encoding, "ros1");
            assert_eq!(ch.metadata["md5sum"], c["md5sum"].as_str().unwrap());
            assert_eq!(ch.metadata["callerid"], c["callerid"].as_str().unwrap());
            assert_eq!(
                ch.metadata.get("latching").map(String::as_str),
                c["latching"].as_u64().map(|_| "1")
            );
            assert!(!ch.metadata.contains_key("message_definition"));
        }
        // rosbags' reader merges by time too; the fixture's chunks overlap in time (a late topic).
        assert_eq!(read_all(source.as_mut()), expected_messages(&exp), "{name}");
        // A second pass reads the same again.
        assert_eq!(
            read_all(source.as_mut()).len(),
            exp["messages"].as_array().unwrap().len()
        );
    }
}

#[test]
fn ros2_db3_with_stored_definitions() {
    let exp = expected("ros2_db3_defs");
    let path = fixture("ros2_db3_defs");
    assert!(bag::is_bag(&path));
    let mut source = bag::open(&path).unwrap();
    assert_eq!(source.profile(), "ros2");
    assert!(source.warnings().is_empty(), "{:?}", source.warnings());
    let channels = source.channels().to_vec();
    for c in exp["channels"].as_array().unwrap() {
        let ch = channel(&channels, c["topic"].as_str().unwrap());
        let schema = ch.schema.as_ref().unwrap();
        assert_eq!(schema.name, c["type"].as_str().unwrap());
        assert_eq!(schema.encoding, "ros2msg");
        assert_eq!(sha(&schema.data), c["msgdef_sha256"].as_str().unwrap());
        assert_eq!(ch.message_encoding, "cdr");
        let qos = &ch.metadata["offered_qos_profiles"];
        assert!(
            qos.contains("depth: 5") && qos.contains("reliability: reliable"),
            "{qos}"
        );
        assert!(ch.metadata["topic_type_hash"].starts_with("RIHS01_"));
    }
    assert_eq!(read_all(source.as_mut()), expected_messages(&exp));
}

#[test]
fn ros2_db3_without_definitions_uses_bundled_ones_else_schemaless() {
    let exp = expected("ros2_db3_nodefs");
    let mut source = bag::open(&fixture("ros2_db3_nodefs")).unwrap();
    let channels = source.channels().to_vec();
    let image = channel(&channels, "/camera/depth/image_raw")
        .schema
        .as_ref()
        .unwrap();
    assert_eq!(image.name, "sensor_msgs/msg/Image");
    assert_eq!(
        image.data,
        bag::defs::definition("sensor_msgs/msg/Image")
            .unwrap()
            .as_bytes()
    );
    let info = channel(&channels, "/camera/depth/camera_info")
        .schema
        .as_ref()
        .unwrap();
    assert!(String::from_utf8_lossy(&info.data).contains("float64[9] k"));
    assert!(channel(&channels, "/tf").schema.is_some());
    let blob = channel(&channels, "/blob");
    assert!(blob.schema.is_none());
    assert_eq!(blob.message_encoding, "cdr");
    let warnings = source.warnings();
    assert_eq!(warnings.len(), 1, "{warnings:?}");
    assert!(
        warnings[0].contains("/blob")
            && warnings[0].contains("dce_test_msgs/msg/Blob")
            && warnings[0].contains("schemaless")
    );
    assert_eq!(read_all(source.as_mut()), expected_messages(&exp));
}

#[test]
fn ros2_mcap_storage_and_lone_db3() {
    let exp = expected("ros2_mcap");
    let mut source = bag::open(&fixture("ros2_mcap")).unwrap();
    let channels = source.channels().to_vec();
    for c in exp["channels"].as_array().unwrap() {
        let ch = channel(&channels, c["topic"].as_str().unwrap());
        assert_eq!(
            sha(&ch.schema.as_ref().unwrap().data),
            c["msgdef_sha256"].as_str().unwrap()
        );
        assert!(ch.metadata.contains_key("offered_qos_profiles"));
    }
    // MCAP storage is read in file order (rosbag2 writes it in receive order); this fixture
    // has a topic stamped late, so compare as sets.
    assert_eq!(
        sorted(read_all(source.as_mut())),
        sorted(expected_messages(&exp))
    );

    // A .db3 by itself (no metadata.yaml) is a bag too; its metadata.yaml is a way in as well.
    let db3 = fixture("ros2_db3_defs/ros2_db3_defs.db3");
    assert!(bag::is_bag(&db3));
    let mut lone = bag::open(&db3).unwrap();
    assert_eq!(
        read_all(lone.as_mut()),
        expected_messages(&expected("ros2_db3_defs"))
    );
    let mut via_yaml = bag::open(&fixture("ros2_db3_defs/metadata.yaml")).unwrap();
    assert_eq!(
        read_all(via_yaml.as_mut()).len(),
        expected_messages(&expected("ros2_db3_defs")).len()
    );
}

/// The bag header's `index_pos` field: (offset of its 8 value bytes, value).
fn index_pos(bytes: &[u8]) -> (usize, u64) {
    let key = b"index_pos=";
    let at = bytes.windows(key.len()).position(|w| w == key).unwrap() + key.len();
    (
        at,
        u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap()),
    )
}

/// What an unclosed recording leaves: the data without the index, `index_pos` 0.
fn unindexed(bytes: &[u8]) -> Vec<u8> {
    let (at, pos) = index_pos(bytes);
    let mut out = bytes[..pos as usize].to_vec();
    out[at..at + 8].copy_from_slice(&0u64.to_le_bytes());
    out
}

fn sorted(mut v: Vec<(String, u64, String, usize)>) -> Vec<(String, u64, String, usize)> {
    v.sort();
    v
}

#[test]
fn a_bag_without_index_is_scanned_with_a_warning() {
    for name in ["depth_none.bag", "depth_bz2.bag", "depth_lz4.bag"] {
        let bytes = std::fs::read(fixture(name)).unwrap();
        let (_dir, path) = temp_copy(name, &unindexed(&bytes));
        let mut source = bag::open(&path).unwrap();
        let warnings = source.warnings();
        assert!(
            warnings
                .iter()
                .any(|w| w.contains("no index") && w.contains(name)),
            "{warnings:?}"
        );
        assert_eq!(source.channels().len(), 5);
        // File order, not time order: the same messages all the same.
        let got = read_all(source.as_mut());
        assert_eq!(
            sorted(got),
            sorted(expected_messages(&expected(name))),
            "{name}"
        );
    }
}

#[test]
fn a_cut_recording_yields_what_is_whole_then_an_error_naming_the_offset() {
    let bytes = std::fs::read(fixture("depth_bz2.bag")).unwrap();
    let data = unindexed(&bytes);
    let last_chunk = records(&data).into_iter().rfind(|r| r.3 == 5).unwrap();
    let cut = last_chunk.1 + last_chunk.2 / 2;
    let (_dir, path) = temp_copy("cut.bag", &data[..cut]);
    let mut source = bag::open(&path).unwrap();
    assert!(
        source.warnings().iter().any(|w| w.contains("at byte")),
        "{:?}",
        source.warnings()
    );
    let items: Vec<_> = source.messages().collect();
    let (good, bad): (Vec<_>, Vec<_>) = items.into_iter().partition(|m| m.is_ok());
    assert!(good.len() > 10 && good.len() < expected_messages(&expected("depth_bz2.bag")).len());
    assert_eq!(bad.len(), 1);
    let text = bad.into_iter().next().unwrap().unwrap_err().to_string();
    assert!(
        text.contains("cut.bag") && text.contains("at byte") && text.contains("truncated"),
        "{text}"
    );

    // A closed bag cut short: its index is gone, so it is scanned, with the same outcome.
    let (_dir2, path2) = temp_copy("cut2.bag", &bytes[..bytes.len() / 2]);
    let mut source = bag::open(&path2).unwrap();
    assert!(
        source.warnings().iter().any(|w| w.contains("scanning")),
        "{:?}",
        source.warnings()
    );
    let results: Vec<_> = source.messages().collect();
    assert!(results.iter().any(|r| r.is_ok()));
    assert!(results.last().unwrap().is_err());
}

/// Every top-level record of a bag: (start, data offset, data length, op).
fn records(bytes: &[u8]) -> Vec<(usize, usize, usize, u8)> {
    let mut out = Vec::new();
    let mut start = 13;
    while start + 4 <= bytes.len() {
        let header_len = u32::from_le_bytes(bytes[start..start + 4].try_into().unwrap()) as usize;
        let data_at = start + 4 + header_len + 4;
        if data_at > bytes.len() {
            break;
        }
        let header = &bytes[start + 4..data_at - 4];
        let op = header
            .windows(4)
            .position(|w| w == b"op=\x05")
            .map(|_| 5)
            .unwrap_or(0);
        let data_len = u32::from_le_bytes(bytes[data_at - 4..data_at].try_into().unwrap()) as usize;
        out.push((start, data_at, data_len, op));
        start = data_at + data_len;
    }
    out
}

/// (record start, data offset) of the first chunk.
fn first_chunk(bytes: &[u8]) -> (usize, usize) {
    records(bytes)
        .into_iter()
        .find(|r| r.3 == 5)
        .map(|r| (r.0, r.1))
        .unwrap()
}

#[test]
fn damaged_chunks_are_errors_naming_file_and_offset() {
    let bytes = std::fs::read(fixture("depth_bz2.bag")).unwrap();
    let (chunk_at, data_at) = first_chunk(&bytes);

    let mut flipped = bytes.clone();
    flipped[data_at + 40] ^= 0x55;
    let (_d1, path) = temp_copy("flipped.bag", &flipped);
    let mut source = bag::open(&path).unwrap();
    let err = source
        .messages()
        .find_map(|m| m.err())
        .expect("a damaged chunk is an error");
    let text = err.to_string();
    assert!(matches!(err, dce::Error::Log { .. }));
    assert!(
        text.contains("flipped.bag")
            && text.contains(&format!("at byte {chunk_at}"))
            && text.contains("bz2"),
        "{text}"
    );

    let mut unknown = bytes.clone();
    let key = b"compression=bz2";
    let at = unknown.windows(key.len()).position(|w| w == key).unwrap();
    unknown[at + key.len() - 3..at + key.len()].copy_from_slice(b"xz9");
    let (_d2, path) = temp_copy("unknown.bag", &unknown);
    let mut source = bag::open(&path).unwrap();
    let text = source.messages().find_map(|m| m.err()).unwrap().to_string();
    assert!(
        text.contains("unknown compression 'xz9'") && text.contains(&format!("at byte {chunk_at}")),
        "{text}"
    );

    // A chunk length claiming more than the file holds: checked before allocating.
    let mut long = bytes.clone();
    long[data_at - 4..data_at].copy_from_slice(&u32::MAX.to_le_bytes());
    let (_d3, path) = temp_copy("long.bag", &long);
    let mut source = bag::open(&path).unwrap();
    let text = source.messages().find_map(|m| m.err()).unwrap().to_string();
    assert!(text.contains("claims 4294967295 bytes"), "{text}");
}

#[test]
fn every_truncation_and_garbage_is_an_error_or_messages_never_a_panic() {
    let bytes = std::fs::read(fixture("depth_lz4.bag")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.bag");
    for cut in (0..bytes.len()).step_by(257) {
        std::fs::write(&path, &bytes[..cut]).unwrap();
        if let Ok(mut source) = bag::open(&path) {
            for m in source.messages() {
                if let Err(e) = m {
                    assert!(e.to_string().contains("t.bag"), "{e}");
                }
            }
        }
    }
    for garbage in [
        &b""[..],
        b"#ROSBAG V1.2\n",
        b"#ROSBAG V2.0\n\xff\xff\xff\xff",
        b"hello, not a bag at all",
    ] {
        std::fs::write(&path, garbage).unwrap();
        let err = open_err(&path);
        assert!(err.contains("t.bag"), "{err}");
    }
    std::fs::write(&path, b"#ROSBAG V1.2\n").unwrap();
    assert!(open_err(&path).contains("1.2"));
}

#[test]
fn ros2_folder_damage_is_named() {
    // No metadata.yaml.
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(
        fixture("ros2_db3_defs/ros2_db3_defs.db3"),
        dir.path().join("x.db3"),
    )
    .unwrap();
    let text = open_err(dir.path());
    assert!(
        text.contains("no metadata.yaml") && text.contains(".db3 files directly"),
        "{text}"
    );

    // metadata.yaml naming a file that is not there.
    let yaml = std::fs::read_to_string(fixture("ros2_db3_defs/metadata.yaml")).unwrap();
    std::fs::write(dir.path().join("metadata.yaml"), &yaml).unwrap();
    let text = open_err(dir.path());
    assert!(
        text.contains("metadata.yaml") && text.contains("ros2_db3_defs.db3"),
        "{text}"
    );

    // Unknown compression.
    std::fs::rename(
        dir.path().join("x.db3"),
        dir.path().join("ros2_db3_defs.db3"),
    )
    .unwrap();
    let lz = yaml
        .replace("compression_format: ''", "compression_format: lz77")
        .replace("compression_mode: ''", "compression_mode: FILE");
    std::fs::write(dir.path().join("metadata.yaml"), lz).unwrap();
    let text = open_err(dir.path());
    assert!(text.contains("unknown compression format 'lz77'"), "{text}");

    // A storage file that is not sqlite, and a sqlite file cut short.
    std::fs::write(dir.path().join("metadata.yaml"), &yaml).unwrap();
    let db = std::fs::read(fixture("ros2_db3_defs/ros2_db3_defs.db3")).unwrap();
    std::fs::write(
        dir.path().join("ros2_db3_defs.db3"),
        b"not sqlite at all, sorry",
    )
    .unwrap();
    let text = open_err(dir.path());
    assert!(
        text.contains("ros2_db3_defs.db3") && text.contains("at byte 0"),
        "{text}"
    );
    for cut in [100, 4096, 12288, db.len() - 1000] {
        std::fs::write(dir.path().join("ros2_db3_defs.db3"), &db[..cut]).unwrap();
        if let Ok(mut source) = bag::open(dir.path()) {
            let results: Vec<_> = source.messages().collect();
            if let Some(Err(e)) = results.last() {
                assert!(e.to_string().contains("ros2_db3_defs.db3"), "{e}");
            }
        }
    }
}

#[test]
fn ros2_zstd_compressed_bags_read_as_their_plain_bytes() {
    let plain = expected_messages(&expected("ros2_db3_defs"));
    for name in ["ros2_zstd_message", "ros2_zstd_file"] {
        let exp = expected(name);
        let mut source = bag::open(&fixture(name)).unwrap();
        let got = read_all(source.as_mut());
        assert_eq!(got, expected_messages(&exp), "{name}");
        // The same messages as the uncompressed bag written from the same content.
        assert_eq!(got, plain, "{name}");
        assert!(channel(source.channels(), "/camera/depth/image_raw")
            .schema
            .is_some());
    }
    let file_bag = bag::open(&fixture("ros2_zstd_file")).unwrap();
    assert!(
        file_bag.warnings().iter().any(|w| w.contains("temporary")),
        "{:?}",
        file_bag.warnings()
    );
}

/// The `bag_ros2` fuzz input that made the mcap crate's reader overflow a subtraction (an
/// uncompressed chunk whose inner record runs past the chunk; fuzz/README.md). ROS 2 `.mcap`
/// storage is read by dce's own MCAP reader now: a clear error naming the storage file, the
/// chunk and the record. (Its summary does not read; opening the bag passes over the damage to
/// find the channels before it, as `--recover` would, and the messages pass fails there unless
/// `--recover` is given.)
#[test]
fn ros2_mcap_record_past_its_chunk_is_an_error_naming_the_storage_file() {
    let input = std::fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("fuzz/corpus/bag_ros2/crash-791c16056d1dfe75a68b0d70af80f46744093340"),
    )
    .unwrap();
    let (yaml, storage) = dce::fuzzing::split_ros2_input(&input).unwrap();
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("metadata.yaml"), yaml).unwrap();
    std::fs::write(dir.path().join("bag_0.mcap"), storage).unwrap();
    let err = match bag::open(dir.path()) {
        Err(e) => e,
        Ok(mut source) => source
            .messages()
            .find_map(|m| m.err())
            .expect("the damaged chunk is an error"),
    };
    let text = err.to_string();
    assert!(matches!(err, dce::Error::Log { .. }), "{text}");
    assert!(
        text.contains("bag_0.mcap: MCAP storage file: chunk 0 at byte 43")
            && text.contains("record at byte 9735 of its records claims 10501 bytes")
            && text.contains("pass --recover"),
        "{text}"
    );
    // Every command (through `Log`) says the same on its first pass.
    let log = dce::log::Log::open(dir.path()).unwrap();
    let text = log.channels().unwrap_err().to_string();
    assert!(
        text.contains("bag_0.mcap") && text.contains("chunk 0"),
        "{text}"
    );
    // With --recover the damage is reported as lost, not an error.
    let mut source = bag::open(dir.path()).unwrap();
    source.set_recover(true);
    let lost: Vec<String> = source
        .messages()
        .filter_map(|m| m.err().map(|e| e.to_string()))
        .collect();
    assert!(
        lost.iter()
            .any(|l| l.contains("bag_0.mcap") && l.contains("chunk 0 at byte 43")),
        "{lost:?}"
    );
    assert!(
        lost.iter().all(|l| !l.contains("pass --recover")),
        "{lost:?}"
    );
}
