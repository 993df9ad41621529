//! Bags read through the same discovery, frame and rewrite code as MCAP (the bag fixtures of
//! tests/fixtures/bags, written by `rosbags`): a rewrite of a bag is an MCAP with the bag's
//! profile and every bag message, and chunk-level access agrees with the stream.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dce::log::{rewrite, Derived, FrameItem, Log, ReadOptions};

fn bags() -> Vec<PathBuf> {
    [
        "depth_none.bag",
        "depth_bz2.bag",
        "depth_lz4.bag",
        "ros2_db3_defs",
        "ros2_mcap",
    ]
    .iter()
    .map(|n| crate::bag_fixtures::fixture(n))
    .collect()
}

/// (topic, log time) of the messages a fixture bag's `.expected.json` lists.
fn expected_messages(bag: &Path) -> Vec<(String, u64)> {
    let name = bag.file_name().unwrap().to_string_lossy();
    crate::bag_fixtures::expected_messages(&crate::bag_fixtures::expected(&name))
        .into_iter()
        .map(|m| (m.topic, m.log_time_ns))
        .collect()
}

fn half(f: &dce::log::DepthFrame) -> dce::Result<Vec<Derived>> {
    Ok(vec![Derived::Image {
        suffix: "collision".into(),
        metres: f.image.depth_m.iter().map(|d| d * 0.5).collect(),
    }])
}

#[test]
fn a_bag_rewrites_to_an_mcap_with_its_profile_and_every_message() {
    let dir = tempfile::tempdir().unwrap();
    for bag in bags() {
        let log = Log::open(&bag).unwrap();
        assert!(log.is_bag());
        let streams = log.depth_streams(&ReadOptions::default()).unwrap();
        assert_eq!(streams.len(), 2, "{}", bag.display());
        let frames: u64 = streams.iter().map(|s| s.frames).sum();

        let out = dir.path().join(format!(
            "{}.mcap",
            bag.file_name().unwrap().to_string_lossy()
        ));
        let s = rewrite::rewrite(
            &bag,
            &out,
            &ReadOptions::default(),
            &[],
            &half,
            &indicatif::ProgressBar::hidden(),
        )
        .unwrap();
        assert_eq!((s.frames, s.messages_added), (frames, frames));

        let data = std::fs::read(&out).unwrap();
        let summary = mcap::Summary::read(&data).unwrap().unwrap();
        let profile = if bag.extension().is_some_and(|e| e == "bag") {
            "ros1"
        } else {
            "ros2"
        };
        let header = mcap::read::LinearReader::new(&data)
            .unwrap()
            .next()
            .unwrap()
            .unwrap();
        match header {
            mcap::records::Record::Header(h) => assert_eq!(h.profile, profile),
            other => panic!("{other:?}"),
        }
        assert!(summary.stats.is_some());
        let mut got: Vec<(String, u64)> = Vec::new();
        let mut derived = BTreeMap::<String, u64>::new();
        for m in mcap::MessageStream::new_with_options(
            &data,
            mcap::read::Options::ValidateChunkCrcs.into(),
        )
        .unwrap()
        {
            let m = m.unwrap();
            if m.channel.topic.ends_with("/collision") {
                *derived.entry(m.channel.topic.clone()).or_default() += 1;
            } else {
                got.push((m.channel.topic.clone(), m.log_time));
            }
        }
        let mut want = expected_messages(&bag);
        got.sort();
        want.sort();
        assert_eq!(
            got,
            want,
            "{}: every bag message is in the MCAP",
            bag.display()
        );
        for st in &streams {
            assert_eq!(derived[&format!("{}/collision", st.topic)], st.frames);
        }

        // The MCAP reads back as the bag did.
        let again = Log::open(&out)
            .unwrap()
            .depth_streams(&ReadOptions::default())
            .unwrap();
        for (a, b) in streams.iter().zip(&again) {
            assert_eq!(
                (&a.topic, a.frames, a.width, a.height, a.encoding),
                (&b.topic, b.frames, b.width, b.height, b.encoding)
            );
            assert_eq!(a.intrinsics, b.intrinsics);
        }
    }
}

#[test]
fn bag_pseudo_chunks_agree_with_the_stream() {
    for bag in bags() {
        let log = Log::open(&bag).unwrap();
        let opts = ReadOptions::default();
        let all: Vec<FrameItem> = log
            .frames(&opts)
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        let n = log.chunk_count().unwrap();
        assert!(n >= 1);
        let mut from_chunks = Vec::new();
        for c in 0..n {
            from_chunks.extend(log.frames_in_chunk(c, &[], &opts).unwrap());
        }
        assert_eq!(all.len(), from_chunks.len(), "{}", bag.display());
        let key = |i: &FrameItem| match i {
            FrameItem::Frame(f) => (
                f.topic.clone(),
                f.index,
                f.log_time_ns,
                f.image
                    .depth_m
                    .iter()
                    .map(|d| d.to_bits() as u64)
                    .sum::<u64>(),
            ),
            FrameItem::Skipped {
                topic, log_time_ns, ..
            } => (topic.clone(), u64::MAX, *log_time_ns, 0),
        };
        let mut a: Vec<_> = all.iter().map(key).collect();
        let mut b: Vec<_> = from_chunks.iter().map(key).collect();
        a.sort();
        b.sort();
        assert_eq!(a, b, "{}", bag.display());
    }
}
