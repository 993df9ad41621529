//! `dce dataset build` / `dce dataset info` end to end: provenance, split, byte-identical rebuild,
//! split stability when one source changes, info against the contents, and `dce train` on it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn dce(args: &[&str]) -> (i32, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_dce"))
        .args(args)
        .output()
        .unwrap();
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn synth(dir: &Path, name: &str, seed: &str, w: &str, h: &str, enc: &str, frames: &str) -> PathBuf {
    let out = dir.join(name);
    let (code, _, err) = dce(&[
        "synth",
        s(&out),
        "--frames",
        frames,
        "--seed",
        seed,
        "--width",
        w,
        "--height",
        h,
        "--encoding",
        enc,
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    out
}

/// (split messages by dataset log time, topics -> message counts) of a dataset.
fn contents(path: &Path) -> (BTreeMap<u64, serde_json::Value>, BTreeMap<String, u64>) {
    let bytes = std::fs::read(path).unwrap();
    let mut splits = BTreeMap::new();
    let mut counts = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        *counts.entry(m.channel.topic.clone()).or_insert(0) += 1;
        if m.channel.topic == "/dce/split" {
            splits.insert(m.log_time, serde_json::from_slice(&m.data).unwrap());
        }
    }
    (splits, counts)
}

fn sha256_hex(path: &Path) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(std::fs::read(path).unwrap())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

#[test]
fn build_info_rebuild_and_train() {
    let dir = tempfile::tempdir().unwrap();
    let a = synth(dir.path(), "a.mcap", "1", "64", "36", "32FC1", "6");
    let b = synth(dir.path(), "b.mcap", "2", "80", "45", "16UC1", "6");
    let out = dir.path().join("set.mcap");
    let build = |inputs: &[&Path]| {
        let mut args = vec!["dataset", "build"];
        args.extend(inputs.iter().map(|p| s(p)));
        args.extend([
            "-o",
            s(&out),
            "--robot-radius",
            "0.2",
            "--resize",
            "64x36",
            "--min-valid",
            "0",
            "--test-fraction",
            "0.4",
            "-q",
        ]);
        let (code, _, err) = dce(&args);
        assert_eq!(code, 0, "{err}");
        std::fs::read(&out).unwrap()
    };
    let first = build(&[&a, &b]);

    // Contents: 12 frames, four messages each, splits as the rule says.
    let (splits, counts) = contents(&out);
    for t in [
        "/dce/depth",
        "/dce/depth/collision",
        "/dce/camera_info",
        "/dce/split",
    ] {
        assert_eq!(counts.get(t), Some(&12), "{t}: {counts:?}");
    }
    let ids = [sha256_hex(&a), sha256_hex(&b)];
    let mut n_test = 0;
    for (t, rec) in &splits {
        let k = rec["source"].as_u64().unwrap() as usize;
        assert!(*t / dce::dataset::SOURCE_GAP_NS == k as u64);
        let id: [u8; 32] = (0..32)
            .map(|i| u8::from_str_radix(&ids[k][2 * i..2 * i + 2], 16).unwrap())
            .collect::<Vec<_>>()
            .try_into()
            .unwrap();
        let want =
            dce::model::data::split_of(&id, rec["source_log_time_ns"].as_u64().unwrap(), 0.4);
        let got = rec["split"].as_str().unwrap();
        assert_eq!(
            got,
            if want == dce::model::data::Split::Test {
                "test"
            } else {
                "train"
            }
        );
        n_test += (got == "test") as u64;
    }

    // Provenance and info.
    let (code, json, err) = dce(&["dataset", "info", s(&out), "--json"]);
    assert_eq!(code, 0, "{err}");
    let info: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(info["frames"], 12);
    assert_eq!(info["frames_test"], n_test);
    assert_eq!(info["frames_train"], 12 - n_test);
    assert_eq!(info["image_size"], "64x36");
    assert_eq!(info["collision"]["robot_radius_m"], "0.2");
    let srcs = info["sources"].as_array().unwrap();
    assert_eq!(srcs.len(), 2);
    assert_eq!(srcs[0]["sha256"], ids[0].as_str());
    assert_eq!(srcs[1]["sha256"], ids[1].as_str());
    assert_eq!(srcs[0]["path"], s(&a));
    assert_eq!(
        srcs[1]["size_bytes"],
        std::fs::metadata(&b).unwrap().len().to_string()
    );
    let depth_pixels: u64 = info["depth_bands"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v["pixels"].as_u64().unwrap())
        .sum();
    assert_eq!(depth_pixels, 12 * 64 * 36);
    let (code, text, _) = dce(&["dataset", "info", s(&out)]);
    assert_eq!(code, 0);
    assert!(text.contains("12 (") && text.contains("sha256"), "{text}");

    // Rebuild: byte-identical.
    assert_eq!(build(&[&a, &b]), first, "rebuild differs");

    // A changed source: its SHA-256 changes, the other source's assignments do not.
    let a2 = synth(dir.path(), "a.mcap", "3", "64", "36", "32FC1", "6");
    assert_eq!(a2, a);
    assert_ne!(sha256_hex(&a), ids[0]);
    build(&[&a, &b]);
    let (splits2, _) = contents(&out);
    let of_b = |m: &BTreeMap<u64, serde_json::Value>| {
        m.values()
            .filter(|r| r["source"] == 1)
            .cloned()
            .collect::<Vec<_>>()
    };
    assert_eq!(of_b(&splits2), of_b(&splits));
    let (_, json, _) = dce(&["dataset", "info", s(&out), "--json"]);
    let info2: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(info2["sources"][0]["sha256"], sha256_hex(&a).as_str());
    assert_eq!(info2["sources"][1]["sha256"], ids[1].as_str());

    // dce train reads the dataset as it is.
    let model = dir.path().join("m.safetensors");
    let (code, _, err) = dce(&[
        "train",
        s(&out),
        "--out",
        s(&model),
        "--preset",
        "64x36",
        "--latent",
        "4",
        "--batch",
        "2",
        "--epochs",
        "1",
        "--max-steps",
        "1",
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(model.exists());
}

#[test]
fn bad_inputs_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("set.mcap");
    let (code, _, err) = dce(&[
        "dataset",
        "build",
        s(&dir.path().join("missing.mcap")),
        "-o",
        s(&out),
        "--robot-radius",
        "0.2",
    ]);
    assert_eq!(code, 1);
    assert!(err.contains("missing.mcap"), "{err}");
    assert!(!out.exists());
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"not a dataset").unwrap();
    let (code, _, err) = dce(&["dataset", "info", s(&junk)]);
    assert_eq!(code, 1);
    assert!(err.contains("junk.mcap"), "{err}");
}

/// Split messages of a dataset: (dataset log time, source index, source topic, source log time, split).
fn split_records(path: &Path) -> Vec<(u64, u64, String, u64, String)> {
    let (splits, _) = contents(path);
    splits
        .iter()
        .map(|(t, r)| {
            (
                *t,
                r["source"].as_u64().unwrap(),
                r["source_topic"].as_str().unwrap().to_string(),
                r["source_log_time_ns"].as_u64().unwrap(),
                r["split"].as_str().unwrap().to_string(),
            )
        })
        .collect()
}

fn info_json(path: &Path) -> serde_json::Value {
    let (code, json, err) = dce(&["dataset", "info", s(path), "--json"]);
    assert_eq!(code, 0, "{err}");
    serde_json::from_str(&json).unwrap()
}

/// A ROS 1 bag as input (two depth streams, 32FC1 and 16UC1); `--every N` keeps every Nth frame
/// of each stream; `--min-valid F` drops exactly the frames with a smaller valid share; both are
/// recorded in the metadata and the counts.
#[test]
fn bag_input_every_and_min_valid() {
    let dir = tempfile::tempdir().unwrap();
    let bag = Path::new("tests/fixtures/bags/depth_none.bag");
    let out = dir.path().join("set.mcap");
    let build = |extra: &[&str]| {
        let mut args = vec![
            "dataset",
            "build",
            s(bag),
            "-o",
            s(&out),
            "--robot-radius",
            "0.2",
            "-q",
            "--json",
        ];
        args.extend(extra);
        let (code, json, err) = dce(&args);
        assert_eq!(code, 0, "{err}");
        serde_json::from_str::<serde_json::Value>(&json).unwrap()
    };

    // The bag's frames as dce reads them: (topic, log time, valid share).
    let log = dce::log::Log::open(bag).unwrap();
    let frames: Vec<(String, u64, f64)> = log
        .frames(&dce::log::ReadOptions::default())
        .unwrap()
        .filter_map(|i| match i.unwrap() {
            dce::log::FrameItem::Frame(f) => {
                Some((f.topic.clone(), f.log_time_ns, f.image.valid_fraction()))
            }
            _ => None,
        })
        .collect();
    assert_eq!(frames.len(), 10, "two streams of five frames");
    let sha = sha256_hex(bag);

    build(&["--min-valid", "0"]);
    let recs = split_records(&out);
    let mut got: Vec<(String, u64)> = recs.iter().map(|r| (r.2.clone(), r.3)).collect();
    let mut want: Vec<(String, u64)> = frames.iter().map(|f| (f.0.clone(), f.1)).collect();
    got.sort();
    want.sort();
    assert_eq!(
        got, want,
        "every frame of both streams, with its source time"
    );
    let info = info_json(&out);
    assert_eq!(info["frames"], 10);
    assert_eq!(info["sources"][0]["sha256"], sha.as_str());
    assert_eq!(info["sources"][0]["path"], s(bag));
    assert_eq!(info["image_size"], "16x12");

    // --every 2: frames 0, 2, 4 of each stream.
    let summary = build(&["--min-valid", "0", "--every", "2"]);
    assert_eq!(summary["skipped_by_every"], 4);
    let recs = split_records(&out);
    let mut got: Vec<(String, u64)> = recs.iter().map(|r| (r.2.clone(), r.3)).collect();
    got.sort();
    let mut want = Vec::new();
    for topic in ["/camera/depth/image_raw", "/camera/depth/image_rect_raw"] {
        let times: Vec<u64> = frames
            .iter()
            .filter(|f| f.0 == topic)
            .map(|f| f.1)
            .collect();
        want.extend(times.iter().step_by(2).map(|t| (topic.to_string(), *t)));
    }
    want.sort();
    assert_eq!(got, want);
    let info = info_json(&out);
    assert_eq!(info["frames"], 6);
    let text = serde_json::to_string(&info).unwrap();
    assert!(text.contains("\"every\":\"2\""), "--every recorded: {text}");

    // --min-valid between the smallest and the largest valid share: exactly the frames at or
    // above it are kept.
    let mut shares: Vec<f64> = frames.iter().map(|f| f.2).collect();
    shares.sort_by(f64::total_cmp);
    shares.dedup();
    assert!(
        shares.len() >= 2,
        "the fixture has frames of different valid shares: {shares:?}"
    );
    let threshold = (shares[0] + shares[1]) / 2.0;
    let summary = build(&["--min-valid", &threshold.to_string()]);
    let recs = split_records(&out);
    let mut got: Vec<(String, u64)> = recs.iter().map(|r| (r.2.clone(), r.3)).collect();
    got.sort();
    let mut want: Vec<(String, u64)> = frames
        .iter()
        .filter(|f| f.2 >= threshold)
        .map(|f| (f.0.clone(), f.1))
        .collect();
    want.sort();
    assert!(!want.is_empty() && want.len() < frames.len());
    assert_eq!(got, want);
    let info = info_json(&out);
    let text = serde_json::to_string(&info).unwrap();
    assert!(
        text.contains(&format!("\"min_valid\":\"{threshold}\"")),
        "--min-valid recorded: {text}"
    );
    assert_eq!(
        summary["skipped_low_valid"],
        (frames.len() - want.len()) as u64
    );
}
