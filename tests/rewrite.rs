//! The rewrite path: every record of the input survives (compared with the mcap crate's own
//! record-level reader), derived channels are added as documented, and outputs are atomic.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::log_support::*;
use dce::log::{rewrite, Derived, FrameItem, Log, ReadOptions};
use dce::msg::{self, ImageFamily};

/// The data-section records of an MCAP as the mcap crate reads them, in a form to compare.
#[derive(Debug, PartialEq, Default)]
struct Records {
    header: Option<(String, String)>,
    schemas: BTreeMap<u16, (String, String, Vec<u8>)>,
    channels: BTreeMap<u16, (String, u16, String, BTreeMap<String, String>)>,
    messages: Vec<(u16, u32, u64, u64, Vec<u8>)>,
    attachments: Vec<(u64, u64, String, String, Vec<u8>)>,
    metadata: Vec<(String, BTreeMap<String, String>)>,
}

fn records(path: &Path) -> Records {
    use mcap::records::Record;
    let buf = std::fs::read(path).unwrap();
    let mut out = Records::default();
    let flattener = mcap::read::ChunkFlattener::new_with_options(
        &buf,
        mcap::read::Options::ValidateChunkCrcs.into(),
    )
    .unwrap();
    for rec in flattener {
        match rec.unwrap_or_else(|e| panic!("{}: {e}", path.display())) {
            Record::Header(h) => out.header = Some((h.profile, h.library)),
            Record::Schema { header, data } => {
                let v = (header.name, header.encoding, data.into_owned());
                assert_eq!(
                    out.schemas.entry(header.id).or_insert_with(|| v.clone()),
                    &v
                );
            }
            Record::Channel(c) => {
                let v = (c.topic, c.schema_id, c.message_encoding, c.metadata);
                assert_eq!(out.channels.entry(c.id).or_insert_with(|| v.clone()), &v);
            }
            Record::Message { header, data } => out.messages.push((
                header.channel_id,
                header.sequence,
                header.log_time,
                header.publish_time,
                data.into_owned(),
            )),
            Record::Attachment { header, data, .. } => out.attachments.push((
                header.log_time,
                header.create_time,
                header.name,
                header.media_type,
                data.into_owned(),
            )),
            Record::Metadata(m) => out.metadata.push((m.name, m.metadata)),
            Record::DataEnd(_) => break,
            _ => {}
        }
    }
    out
}

/// An output of dce: its records, after checking that the mcap crate reads its summary.
fn output_records(path: &Path) -> Records {
    let buf = std::fs::read(path).unwrap();
    let summary = mcap::Summary::read(&buf)
        .unwrap()
        .expect("dce writes a summary");
    assert!(summary.stats.is_some());
    records(path)
}

/// The data-section records of a conformance file as its `.json` listing gives them.
fn listed_records(json: &Path) -> Records {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
    let mut out = Records::default();
    for r in v["records"].as_array().unwrap() {
        let f: BTreeMap<String, serde_json::Value> = r["fields"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| (p[0].as_str().unwrap().to_string(), p[1].clone()))
            .collect();
        let s = |k: &str| f[k].as_str().unwrap().to_string();
        let n = |k: &str| f[k].as_str().unwrap().parse::<u64>().unwrap();
        let bytes = |k: &str| {
            f[k].as_array()
                .unwrap()
                .iter()
                .map(|b| b.as_str().unwrap().parse::<u8>().unwrap())
                .collect::<Vec<u8>>()
        };
        let map = |k: &str| {
            f[k].as_object()
                .unwrap()
                .iter()
                .map(|(a, b)| (a.clone(), b.as_str().unwrap().to_string()))
                .collect::<BTreeMap<_, _>>()
        };
        match r["type"].as_str().unwrap() {
            "Header" => out.header = Some((s("profile"), s("library"))),
            "Schema" => {
                out.schemas
                    .insert(n("id") as u16, (s("name"), s("encoding"), bytes("data")));
            }
            "Channel" => {
                out.channels.insert(
                    n("id") as u16,
                    (
                        s("topic"),
                        n("schema_id") as u16,
                        s("message_encoding"),
                        map("metadata"),
                    ),
                );
            }
            "Message" => out.messages.push((
                n("channel_id") as u16,
                n("sequence") as u32,
                n("log_time"),
                n("publish_time"),
                bytes("data"),
            )),
            "Attachment" => out.attachments.push((
                n("log_time"),
                n("create_time"),
                s("name"),
                s("media_type"),
                bytes("data"),
            )),
            "Metadata" => out.metadata.push((s("name"), map("metadata"))),
            "DataEnd" => break,
            _ => {}
        }
    }
    out
}

fn conformance_files() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/conformance");
    let mut files = Vec::new();
    for group in std::fs::read_dir(&root).unwrap() {
        let group = group.unwrap().path();
        if group.is_dir() {
            for f in std::fs::read_dir(&group).unwrap() {
                let f = f.unwrap().path();
                if f.extension().is_some_and(|e| e == "mcap") {
                    files.push(f);
                }
            }
        }
    }
    files.sort();
    files
}

#[test]
fn every_record_of_the_conformance_corpus_survives() {
    let files = conformance_files();
    assert!(files.len() > 400, "{} files", files.len());
    let dir = tempfile::tempdir().unwrap();
    let pb = indicatif::ProgressBar::hidden();
    for f in &files {
        let out = dir.path().join("out.mcap");
        let summary = rewrite::copy(f, &out, &ReadOptions::default(), &[], &pb)
            .unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        let listed = listed_records(&f.with_extension("json"));
        let (a, b) = (records(f), output_records(&out));
        assert_eq!(
            a,
            listed,
            "{}: the mcap crate reads the input as listed",
            f.display()
        );
        assert_eq!(b, listed, "{}: every listed record survives", f.display());
        assert!(summary.lost.is_empty());
        let n = a.schemas.len()
            + a.channels.len()
            + a.messages.len()
            + a.attachments.len()
            + a.metadata.len();
        assert!(
            summary.records_copied as usize >= n,
            "{}: {} copied, {n} distinct",
            f.display(),
            summary.records_copied
        );
    }
}

fn collision(f: &dce::log::DepthFrame) -> dce::Result<Vec<Derived>> {
    let metres: Vec<f32> = f.image.depth_m.iter().map(|d| d * 0.5).collect();
    Ok(vec![
        Derived::Image {
            suffix: "collision".into(),
            metres,
        },
        Derived::Latent {
            suffix: "latent".into(),
            model_id: "test-model".into(),
            mean: vec![f.index as f32, 1.0],
            log_variance: vec![0.0, -1.0],
        },
    ])
}

#[test]
fn derived_channels_follow_their_source_in_every_family() {
    let dir = tempfile::tempdir().unwrap();
    let pb = indicatif::ProgressBar::hidden();
    for family in [
        ImageFamily::Ros2Cdr,
        ImageFamily::Ros1,
        ImageFamily::FoxgloveProtobuf,
        ImageFamily::FoxgloveJson,
    ] {
        let input = write_log(
            &dir.path().join(format!("{family:?}.mcap")),
            &Spec {
                family,
                ..Spec::default()
            },
        );
        let output = dir.path().join(format!("{family:?}-out.mcap"));
        let meta = vec![(
            "dce".to_string(),
            BTreeMap::from([("command".to_string(), "test".to_string())]),
        )];
        let summary = rewrite::rewrite(
            &input,
            &output,
            &ReadOptions::default(),
            &meta,
            &collision,
            &pb,
        )
        .unwrap();
        assert_eq!((summary.frames, summary.messages_added), (5, 10));
        assert!(summary.skipped.is_empty() && summary.lost.is_empty());

        let (a, b) = (records(&input), output_records(&output));
        assert_eq!(a.header, b.header, "profile and library are copied");
        assert_eq!(a.attachments, b.attachments);
        assert_eq!(b.metadata[..a.metadata.len()], a.metadata[..]);
        assert_eq!(b.metadata.last().unwrap().0, "dce");
        for (id, s) in &a.schemas {
            assert_eq!(b.schemas.get(id), Some(s));
        }
        for (id, c) in &a.channels {
            assert_eq!(b.channels.get(id), Some(c));
        }
        let old: Vec<_> = b
            .messages
            .iter()
            .filter(|m| a.channels.contains_key(&m.0))
            .cloned()
            .collect();
        assert_eq!(
            old, a.messages,
            "every input message, in order, byte for byte"
        );

        let by_topic = |t: &str| *b.channels.iter().find(|(_, c)| c.0 == t).unwrap().0;
        let depth_id = by_topic(DEPTH);
        let coll_id = by_topic(&format!("{DEPTH}/collision"));
        let lat_id = by_topic(&format!("{DEPTH}/latent"));
        let (depth_ch, coll_ch, lat_ch) = (
            &b.channels[&depth_id],
            &b.channels[&coll_id],
            &b.channels[&lat_id],
        );
        assert_eq!(
            coll_ch.1, depth_ch.1,
            "the collision image reuses the input's image schema"
        );
        assert_eq!(coll_ch.2, depth_ch.2);
        assert_eq!(
            b.schemas[&lat_ch.1].0,
            msg::schema_for(family, msg::SchemaKind::Latent).0
        );
        assert_eq!(
            lat_ch.2,
            msg::message_encoding(family, msg::SchemaKind::Latent)
        );

        // Each depth message is followed by its derived messages, same times.
        let mut k = 0;
        for (pos, m) in b.messages.iter().enumerate() {
            if m.0 != depth_id {
                continue;
            }
            let (c, l) = (&b.messages[pos + 1], &b.messages[pos + 2]);
            assert_eq!((c.0, c.2, c.3), (coll_id, m.2, m.3));
            assert_eq!((l.0, l.2, l.3), (lat_id, m.2, m.3));
            let src = msg::decode_image(family, &m.4).unwrap();
            let img = msg::decode_image(family, &c.4).unwrap();
            assert_eq!(
                (
                    img.header.stamp_sec,
                    img.header.stamp_nsec,
                    &img.header.frame_id
                ),
                (
                    src.header.stamp_sec,
                    src.header.stamp_nsec,
                    &src.header.frame_id
                )
            );
            assert_eq!(
                (img.encoding.as_str(), img.width, img.height),
                ("32FC1", 8, 6)
            );
            let lat = msg::decode_latent(family, &l.4).unwrap();
            assert_eq!(
                (lat.model_id.as_str(), lat.mean.clone()),
                ("test-model", vec![k as f32, 1.0])
            );
            assert_eq!(lat.header.stamp_sec, src.header.stamp_sec);
            k += 1;
        }
        assert_eq!(k, 5);

        // The collision images read back as image frames, with the source's camera info.
        let log = Log::open(&output).unwrap();
        let topic = format!("{DEPTH}/collision");
        assert_eq!(
            log.depth_streams(&ReadOptions::default()).unwrap().len(),
            1,
            "derived topics are not depth streams"
        );
        let items: Vec<_> = log
            .image_frames(&[topic], &ReadOptions::default())
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(items.len(), 5);
        let FrameItem::Frame(f) = &items[2] else {
            panic!()
        };
        assert!((f.image.get(3, 2) - 0.5 * depth_at(2, 3, 2)).abs() < 1e-6);
        assert_eq!(f.intrinsics.fx, 100.0);

        // Rewriting again gives the same bytes; rewriting the output refuses to double a channel.
        let again = dir.path().join(format!("{family:?}-again.mcap"));
        rewrite::rewrite(
            &input,
            &again,
            &ReadOptions::default(),
            &meta,
            &collision,
            &pb,
        )
        .unwrap();
        assert_eq!(
            std::fs::read(&output).unwrap(),
            std::fs::read(&again).unwrap(),
            "deterministic output"
        );
        let e = rewrite::rewrite(
            &output,
            &dir.path().join("twice.mcap"),
            &ReadOptions::default(),
            &[],
            &collision,
            &pb,
        )
        .unwrap_err();
        assert!(e.to_string().contains("already has a channel"), "{e}");
        assert!(!dir.path().join("twice.mcap").exists());
    }
}

#[test]
fn outputs_are_atomic_and_never_the_input() {
    let dir = tempfile::tempdir().unwrap();
    let pb = indicatif::ProgressBar::hidden();
    let input = write_log(
        &dir.path().join("in.mcap"),
        &Spec {
            frames: 80,
            ..Spec::default()
        },
    );
    let before = files_in(dir.path());
    let e = rewrite::rewrite(
        &input,
        &input,
        &ReadOptions::default(),
        &[],
        &collision,
        &pb,
    )
    .unwrap_err();
    assert!(e.to_string().contains("the output is the input"), "{e}");
    let sneaky = dir.path().join(".").join("in.mcap");
    assert!(rewrite::rewrite(
        &input,
        &sneaky,
        &ReadOptions::default(),
        &[],
        &collision,
        &pb
    )
    .is_err());

    // A transform error half way leaves nothing behind.
    let fail = |f: &dce::log::DepthFrame| -> dce::Result<Vec<Derived>> {
        if f.index == 50 {
            Err(dce::Error::decode("model exploded"))
        } else {
            collision(f)
        }
    };
    let out = dir.path().join("out.mcap");
    let e = rewrite::rewrite(&input, &out, &ReadOptions::default(), &[], &fail, &pb)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("model exploded")
            && e.contains(DEPTH)
            && e.contains(&frame_time(50).to_string()),
        "{e}"
    );
    assert_eq!(files_in(dir.path()), before);
    // A derived image of the wrong size is an error too.
    let wrong = |_: &dce::log::DepthFrame| -> dce::Result<Vec<Derived>> {
        Ok(vec![Derived::Image {
            suffix: "x".into(),
            metres: vec![1.0; 3],
        }])
    };
    let e = rewrite::rewrite(&input, &out, &ReadOptions::default(), &[], &wrong, &pb)
        .unwrap_err()
        .to_string();
    assert!(e.contains("has 3 values, the frame has 8x6 pixels"), "{e}");
    assert_eq!(files_in(dir.path()), before);
}
