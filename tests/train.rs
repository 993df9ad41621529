//! `dce train` and the training data it streams: pairing, splits, overfitting, exact resume,
//! NaN stop, Ctrl-C, mismatches.

use std::path::{Path, PathBuf};

use crate::support::*;
use dce::log::ReadOptions;
use dce::model::data::{DataOptions, Split, TrainingSet};
use dce::model::{Model, ModelKind};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Step losses and epoch lines of a metrics file.
fn metrics(path: &Path) -> (Vec<(u64, f64)>, Vec<serde_json::Value>) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut steps = Vec::new();
    let mut epochs = Vec::new();
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        if v.get("eval_step").is_some() {
            continue;
        }
        if v.get("loss").is_some() {
            for key in [
                "step",
                "epoch",
                "loss",
                "reconstruction",
                "kl",
                "images_per_s",
            ] {
                assert!(v.get(key).is_some(), "{key} missing in {line}");
            }
            steps.push((v["step"].as_u64().unwrap(), v["loss"].as_f64().unwrap()));
        } else {
            assert!(v.get("test_loss").is_some(), "{line}");
            epochs.push(v);
        }
    }
    (steps, epochs)
}

const SMALL: &str = "120x68";

#[test]
fn pairs_are_found_across_chunks_and_split_by_hash() {
    let dir = tempfile::tempdir().unwrap();
    // 640x480 frames: about three messages per 4 MiB chunk, so pairs straddle chunks.
    let a = dir.path().join("a.mcap");
    write_log(&a, 0, 7, 640, 480, true);
    let b = dir.path().join("b.mcap");
    write_log(&b, 20, 3, 64, 48, true);
    let opts = |f: f64, resize: Option<(u32, u32)>| DataOptions {
        read: ReadOptions::default(),
        kind: ModelKind::Dce,
        test_fraction: f,
        resize_to: resize,
    };
    let set = TrainingSet::open(&[a.clone(), b.clone()], opts(0.3, Some((120, 68)))).unwrap();
    assert!(
        set.sources()[0].chunks >= 3,
        "chunks: {}",
        set.sources()[0].chunks
    );
    let all: Vec<_> = set.pairs(None).map(|p| p.unwrap()).collect();
    assert_eq!(all.len(), 10, "every depth frame paired: {:?}", set.stats());
    assert_eq!(set.stats().unpaired, 0);
    for p in &all {
        let c = p.collision.as_ref().unwrap();
        assert_eq!(
            (p.depth.width, p.depth.height, c.width, c.height),
            (120, 68, 120, 68)
        );
        assert_eq!(p.intrinsics.width, 120);
        // The pair is the collision image of this very frame (the stand-in is depth - 0.3 at most).
        let frame = ((p.log_time_ns - log_time(0)) / 100_000_000) as u32;
        let (w, h) = if p.source == 0 { (640, 480) } else { (64, 48) };
        let want = dce::DepthImage {
            width: w,
            height: h,
            depth_m: scene_collision(&scene_depth(frame, w, h), w, h),
        }
        .resized_nearest(120, 68);
        assert_eq!(c.depth_m, want.depth_m, "frame {frame}");
    }
    let test = all.iter().filter(|p| p.split == Split::Test).count();
    assert_eq!(set.pairs(Some(Split::Test)).count(), test);
    // The split does not depend on the order of the logs, and the shuffled stream is a
    // permutation of the training split that changes with the epoch.
    let swapped = TrainingSet::open(&[b, a], opts(0.3, Some((120, 68)))).unwrap();
    let key = |p: &dce::model::data::Pair| (p.log_time_ns, p.split);
    let mut x: Vec<_> = all.iter().map(key).collect();
    let mut y: Vec<_> = swapped.pairs(None).map(|p| key(&p.unwrap())).collect();
    x.sort_by_key(|k| k.0);
    y.sort_by_key(|k| k.0);
    assert_eq!(x, y);
    let order = |epoch| {
        set.shuffled(Split::Train, 1, epoch, 4)
            .map(|p| p.unwrap().log_time_ns)
            .collect::<Vec<_>>()
    };
    let (e0, e1) = (order(0), order(1));
    assert_eq!(e0.len(), all.len() - test);
    assert_eq!(order(0), e0, "reproducible");
    let mut sorted0 = e0.clone();
    let mut sorted1 = e1.clone();
    sorted0.sort();
    sorted1.sort();
    assert_eq!(sorted0, sorted1);
    assert_ne!(e0, e1);
}

#[test]
fn logs_without_collision_images_are_refused_for_a_dce_but_train_a_vae() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("depth_only.mcap");
    write_log(&log, 0, 4, 64, 48, false);
    let out = dir.path().join("m.safetensors");
    let (code, _, err) = dce(&[
        "train",
        s(&log),
        "--out",
        s(&out),
        "--preset",
        "64x48",
        "--latent",
        "4",
        "--epochs",
        "1",
    ]);
    assert_ne!(code, 0);
    assert!(
        err.contains("depth_only.mcap")
            && err.contains("/cam/depth/collision")
            && err.contains("dce collide"),
        "{err}"
    );
    let (code, _, err) = dce(&[
        "train",
        s(&log),
        "--model",
        "vae",
        "--out",
        s(&out),
        "--preset",
        "64x48",
        "--latent",
        "4",
        "--epochs",
        "1",
        "--test-fraction",
        "0",
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let m = Model::load(&out).unwrap();
    assert_eq!(m.meta().kind, ModelKind::Vae);
    assert_eq!(m.meta().robot_radius_m, None);
}

#[test]
fn loss_falls_when_overfitting_eight_frames() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("eight.mcap");
    write_log(&log, 0, 8, 120, 68, true);
    let out = dir.path().join("m.safetensors");
    let jsonl = dir.path().join("m.jsonl");
    let (code, stdout, err) = dce(&[
        "train",
        s(&log),
        "--out",
        s(&out),
        "--preset",
        SMALL,
        "--latent",
        "16",
        "--batch",
        "8",
        "--epochs",
        "30",
        "--test-fraction",
        "0",
        "--recipe",
        "authors",
        "--lr",
        "1e-3",
        "--metrics",
        s(&jsonl),
        "--json",
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let (steps, epochs) = metrics(&jsonl);
    assert_eq!(steps.len(), 30);
    assert_eq!(epochs.len(), 30);
    let first = steps[..3].iter().map(|s| s.1).sum::<f64>() / 3.0;
    let last = steps[steps.len() - 3..].iter().map(|s| s.1).sum::<f64>() / 3.0;
    assert!(last < 0.5 * first, "loss {first} -> {last}");
    let summary: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(summary["steps"], 30);
    assert_eq!(summary["train_pairs_per_epoch"], 8);
    // The model file is usable and says what it is.
    let m = Model::load(&out).unwrap();
    assert_eq!(m.meta().kind, ModelKind::Dce);
    assert_eq!(m.input_size(), (120, 68));
    assert_eq!(m.meta().latent, 16);
    assert_eq!(m.meta().robot_radius_m, Some(0.2));
    assert_eq!(m.meta().training_data.len(), 64);
    assert!(dir.path().join("m.checkpoint.safetensors").exists());
    assert!(temp_leftovers(dir.path()).is_empty());
}

fn train_args<'a>(log: &'a Path, out: &'a Path, jsonl: &'a Path) -> Vec<&'a str> {
    vec![
        "train",
        s(log),
        "--out",
        s(out),
        "--preset",
        "64x48",
        "--latent",
        "8",
        "--batch",
        "3",
        "--shuffle-buffer",
        "4",
        "--test-fraction",
        "0.25",
        "--augment",
        "--seed",
        "7",
        "--metrics",
        s(jsonl),
        "-q",
    ]
}

#[test]
fn resume_reproduces_the_losses_of_an_uninterrupted_run() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("ten.mcap");
    write_log(&log, 0, 10, 64, 48, true);
    let p = |n: &str| dir.path().join(n);

    let (a_out, a_jsonl, b_out, b_jsonl) = (
        p("a.safetensors"),
        p("a.jsonl"),
        p("b.safetensors"),
        p("b.jsonl"),
    );
    // A cosine fits itself to --max-steps, so a run stopped by it is another run: hold the rate
    // constant after the warm-up (clipping, the bounded log-variance and the bias stay on).
    let mut args = train_args(&log, &a_out, &a_jsonl);
    args.extend([
        "--epochs",
        "3",
        "--lr-schedule",
        "constant",
        "--warmup-steps",
        "3",
    ]);
    let (code, _, err) = dce(&args);
    assert_eq!(code, 0, "{err}");
    let (full, full_epochs) = metrics(&p("a.jsonl"));
    assert!(full.len() >= 6, "{} steps", full.len());

    // Stop mid-epoch 2, then resume to the end.
    let per_epoch = full.iter().filter(|s| s.0 <= full.len() as u64 / 3).count() as u64;
    let stop_at = (per_epoch + 1).to_string();
    let mut args = train_args(&log, &b_out, &b_jsonl);
    args.extend([
        "--epochs",
        "3",
        "--lr-schedule",
        "constant",
        "--warmup-steps",
        "3",
        "--max-steps",
        &stop_at,
    ]);
    let (code, _, err) = dce(&args);
    assert_eq!(code, 0, "{err}");
    let ckpt = p("b.checkpoint.safetensors");
    let (code, _, err) = dce(&[
        "train",
        s(&log),
        "--out",
        s(&p("b.safetensors")),
        "--resume",
        s(&ckpt),
        "--epochs",
        "3",
        "--metrics",
        s(&p("b.jsonl")),
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let (resumed, resumed_epochs) = metrics(&p("b.jsonl"));
    assert_eq!(resumed, full, "the same steps with the same losses");
    // Whether the hash split leaves test frames among ten depends on the log's bytes: compare
    // the values as they are (null where an epoch had no test pairs).
    let tl = |e: &[serde_json::Value]| {
        e.iter()
            .map(|v| (v["test_loss"].clone(), v["test_pairs"].clone()))
            .collect::<Vec<_>>()
    };
    assert_eq!(tl(&resumed_epochs), tl(&full_epochs));
    // Same weights at the end.
    let (a, b) = (
        Model::load(&p("a.safetensors")).unwrap(),
        Model::load(&p("b.safetensors")).unwrap(),
    );
    let img = dce::DepthImage {
        width: 64,
        height: 48,
        depth_m: scene_depth(3, 64, 48),
    };
    assert_eq!(
        a.encode(std::slice::from_ref(&img)).unwrap(),
        b.encode(std::slice::from_ref(&img)).unwrap()
    );

    // A resumed run keeps its settings; a changed one is refused.
    let (code, _, err) = dce(&[
        "train",
        s(&log),
        "--out",
        s(&p("c.safetensors")),
        "--resume",
        s(&ckpt),
        "--latent",
        "16",
        "--augment",
    ]);
    assert_ne!(code, 0);
    assert!(err.contains("--latent") && err.contains("differs"), "{err}");
    // Other data: refused with the fingerprints.
    let other = p("other.mcap");
    write_log(&other, 50, 4, 64, 48, true);
    let (code, _, err) = dce(&[
        "train",
        s(&other),
        "--out",
        s(&p("c.safetensors")),
        "--resume",
        s(&ckpt),
        "--augment",
        "--epochs",
        "4",
    ]);
    assert_ne!(code, 0);
    assert!(err.contains("other data"), "{err}");
    // A model file is not a checkpoint.
    let (code, _, err) = dce(&[
        "train",
        s(&log),
        "--out",
        s(&p("c.safetensors")),
        "--resume",
        s(&p("a.safetensors")),
        "--augment",
    ]);
    assert_ne!(code, 0);
    assert!(err.contains("not a training checkpoint"), "{err}");
}

#[test]
fn a_nan_loss_stops_training_with_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("four.mcap");
    write_log(&log, 0, 4, 64, 48, true);
    let out = dir.path().join("m.safetensors");
    let (code, _, err) = dce(&[
        "train",
        s(&log),
        "--out",
        s(&out),
        "--preset",
        "64x48",
        "--latent",
        "4",
        "--batch",
        "1",
        "--epochs",
        "5",
        "--recipe",
        "authors",
        "--lr",
        "1e12",
        "--test-fraction",
        "0",
    ]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("the loss is") && err.contains("step") && err.contains("--lr"),
        "{err}"
    );
    assert!(!out.exists(), "no model from a diverged run");
    assert!(temp_leftovers(dir.path()).is_empty());
}

#[test]
fn ctrl_c_writes_a_checkpoint_and_exits_130() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("six.mcap");
    write_log(&log, 0, 6, 64, 48, true);
    let out = dir.path().join("m.safetensors");
    let jsonl = dir.path().join("m.jsonl");
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_dce"))
        .args([
            "train",
            s(&log),
            "--out",
            s(&out),
            "--preset",
            "64x48",
            "--latent",
            "4",
            "--batch",
            "1",
            "--epochs",
            "1000",
        ])
        .args(["--test-fraction", "0", "--metrics", s(&jsonl), "-q"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let started = std::time::Instant::now();
    while std::fs::read_to_string(&jsonl)
        .map(|t| t.lines().count())
        .unwrap_or(0)
        < 3
    {
        assert!(started.elapsed().as_secs() < 120, "training did not start");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let ok = std::process::Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(ok.success());
    let output = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(130), "{err}");
    let ckpt: PathBuf = dir.path().join("m.checkpoint.safetensors");
    assert!(ckpt.exists(), "{err}");
    assert!(temp_leftovers(dir.path()).is_empty());
    let (steps, _) = metrics(&jsonl);
    let done = steps.last().unwrap().0;
    // The checkpoint continues where the run stopped.
    let (code, _, err) = dce(&[
        "train",
        s(&log),
        "--out",
        s(&out),
        "--resume",
        s(&ckpt),
        "--epochs",
        "1000",
        "--max-steps",
        &(done + 2).to_string(),
        "--metrics",
        s(&jsonl),
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let (steps, _) = metrics(&jsonl);
    let numbers: Vec<u64> = steps.iter().map(|s| s.0).collect();
    assert_eq!(
        numbers,
        (1..=done + 2).collect::<Vec<_>>(),
        "one line per step, none repeated"
    );
    assert!(Model::load(&out).is_ok());
    assert_eq!(
        Model::load(&ckpt).unwrap().meta().latent,
        4,
        "a checkpoint loads as a model too"
    );
}

/// Stored splits of a dataset: dataset log time -> test?
fn stored_splits(path: &Path) -> std::collections::BTreeMap<u64, bool> {
    let bytes = std::fs::read(path).unwrap();
    let mut out = std::collections::BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.topic == "/dce/split" {
            let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            out.insert(m.log_time, v["split"] == "test");
        }
    }
    out
}

/// A dataset from `dce dataset build` is read with the split it stores, not one re-derived from
/// the dataset file's own hash; a different --test-fraction is refused.
#[test]
fn a_dataset_trains_with_its_stored_split() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.mcap");
    let b = dir.path().join("b.mcap");
    write_log(&a, 0, 6, 64, 48, false);
    write_log(&b, 10, 6, 64, 48, false);
    let set = dir.path().join("set.mcap");
    let (code, _, err) = dce(&[
        "dataset",
        "build",
        s(&a),
        s(&b),
        "-o",
        s(&set),
        "--robot-radius",
        "0.2",
        "--min-valid",
        "0",
        "--test-fraction",
        "0.5",
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let stored = stored_splits(&set);
    assert_eq!(stored.len(), 12);
    let n_test = stored.values().filter(|t| **t).count() as u64;

    let data = TrainingSet::open(
        std::slice::from_ref(&set),
        DataOptions {
            read: ReadOptions::default(),
            kind: ModelKind::Dce,
            test_fraction: 0.5,
            resize_to: None,
        },
    )
    .unwrap();
    let pairs: Vec<_> = data.pairs(None).map(|p| p.unwrap()).collect();
    assert_eq!(pairs.len(), 12);
    let id = dce::model::data::content_id(&set).unwrap();
    let mut differs_from_rederived = 0;
    for p in &pairs {
        let want = if stored[&p.log_time_ns] {
            Split::Test
        } else {
            Split::Train
        };
        assert_eq!(p.split, want, "frame at {}", p.log_time_ns);
        differs_from_rederived +=
            (dce::model::data::split_of(&id, p.log_time_ns, 0.5) != want) as u32;
    }
    assert!(
        differs_from_rederived > 0,
        "the test must tell the stored split from a re-derived one"
    );

    // dce train tests on exactly the stored test frames.
    let model = dir.path().join("m.safetensors");
    let jsonl = dir.path().join("m.jsonl");
    let (code, _, err) = dce(&[
        "train",
        s(&set),
        "--out",
        s(&model),
        "--preset",
        "64x48",
        "--latent",
        "4",
        "--batch",
        "4",
        "--epochs",
        "1",
        "--metrics",
        s(&jsonl),
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let (_, epochs) = metrics(&jsonl);
    assert_eq!(epochs.len(), 1);
    assert_eq!(epochs[0]["test_pairs"], n_test);
    assert_eq!(epochs[0]["train_pairs"], 12 - n_test);
    // The model records how its training data's collision images were made.
    let meta = dce::model::Model::load(&model).unwrap().meta().clone();
    assert_eq!(meta.robot_radius_m, Some(0.2));
    assert_eq!(meta.collision_method.as_deref(), Some("exact"));

    let (code, _, err) = dce(&[
        "train",
        s(&set),
        "--out",
        s(&model),
        "--preset",
        "64x48",
        "--test-fraction",
        "0.3",
    ]);
    assert_ne!(code, 0);
    assert!(
        err.contains("--test-fraction 0.3") && err.contains("0.5") && err.contains("set.mcap"),
        "{err}"
    );
}

#[test]
fn the_preview_pair_does_not_count_skipped_frames_twice() {
    let dir = tempfile::tempdir().unwrap();
    // Depth only (a VAE's data): frames 1 and 3 of the first chunk do not decode.
    let path = crate::log_support::write_raw(
        &dir.path().join("v.mcap"),
        6,
        crate::log_support::Raw {
            compression: None,
            chunked: true,
            chunk_size: None,
        },
        |i, img| {
            if i == 1 || i == 3 {
                img.data.truncate(10);
            }
        },
    );
    let set = TrainingSet::open(
        &[path],
        DataOptions {
            read: ReadOptions::default(),
            kind: ModelKind::Vae,
            test_fraction: 0.0,
            resize_to: None,
        },
    )
    .unwrap();
    let first = set.first_pair().unwrap().expect("a first pair");
    assert_eq!(set.stats().skipped_frames, 0, "{:?}", set.stats());
    let all: Vec<_> = set.pairs(None).map(|p| p.unwrap()).collect();
    assert_eq!(all.len(), 4);
    assert_eq!(all[0].log_time_ns, first.log_time_ns);
    assert_eq!(set.stats().skipped_frames, 2, "{:?}", set.stats());
}

/// Eval lines of a metrics file: (step, images seen, test loss, best).
fn evals(path: &Path) -> Vec<(u64, u64, f64, bool)> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v.get("eval_step").is_some())
        .map(|v| {
            assert_eq!(
                v["test"]["kl_per_dim"].as_array().map(|a| a.len()),
                Some(8),
                "{v}"
            );
            (
                v["eval_step"].as_u64().unwrap(),
                v["images_seen"].as_u64().unwrap(),
                v["test"]["loss"].as_f64().unwrap(),
                v["best"].as_bool().unwrap(),
            )
        })
        .collect()
}

#[test]
fn the_dce_recipe_warms_up_decays_and_clips() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("ten.mcap");
    write_log(&log, 0, 10, 64, 48, true);
    let out = dir.path().join("m.safetensors");
    let jsonl = dir.path().join("m.jsonl");
    let mut args = train_args(&log, &out, &jsonl);
    args.extend([
        "--max-steps",
        "12",
        "--warmup-steps",
        "4",
        "--clip-grad-norm",
        "0.5",
        "--lr",
        "2e-3",
    ]);
    let (code, _, err) = dce(&args);
    assert_eq!(code, 0, "{err}");
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&jsonl)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .filter(|v: &serde_json::Value| v.get("loss").is_some())
        .collect();
    let lr: Vec<f64> = lines.iter().map(|v| v["lr"].as_f64().unwrap()).collect();
    assert_eq!(lr.len(), 12);
    // Warm-up: 1/4, 2/4, 3/4 of the peak, then half a cosine over the 12 steps.
    for (i, want) in [0.25, 0.5, 0.75].iter().enumerate() {
        let cos = 0.02 + 0.98 * 0.5 * (1.0 + (std::f64::consts::PI * i as f64 / 12.0).cos());
        assert!((lr[i] - 2e-3 * want * cos).abs() < 1e-9, "{lr:?}");
    }
    assert!(lr.windows(2).skip(4).all(|w| w[1] < w[0]), "{lr:?}");
    assert!(lr[11] < 0.1 * 2e-3, "{lr:?}");
    for v in &lines {
        assert!(v["grad_norm"].as_f64().unwrap() > 0.0, "{v}");
    }
    let m = dce::model::io::read(&dir.path().join("m.checkpoint.safetensors")).unwrap();
    assert_eq!(m.meta.logvar_bound, Some(8.0));

    // The output bias starts at the logit of the mean valid target of the first training pairs.
    let out0 = dir.path().join("m0.safetensors");
    let mut args = train_args(&log, &out0, &jsonl);
    args.extend(["--max-steps", "0"]);
    let (code, _, err) = dce(&args);
    assert_eq!(code, 0, "{err}");
    let m = dce::model::io::read(&dir.path().join("m0.checkpoint.safetensors")).unwrap();
    let bias = m.tensors["img_decoder.deconv7.bias"]
        .to_vec1::<f32>()
        .unwrap()[0] as f64;
    let set = TrainingSet::open(
        std::slice::from_ref(&log),
        DataOptions {
            read: ReadOptions::default(),
            kind: ModelKind::Dce,
            test_fraction: 0.25,
            resize_to: Some((64, 48)),
        },
    )
    .unwrap();
    let (mut sum, mut n) = (0f64, 0u64);
    for pair in set.pairs(Some(Split::Train)) {
        let pair = pair.unwrap();
        for v in dce::model::network::target_values(pair.target(ModelKind::Dce), 10.0, 1.0) {
            if v > 0.0 {
                sum += v as f64;
                n += 1;
            }
        }
    }
    let mean = sum / n as f64;
    assert!(
        (bias - (mean / (1.0 - mean)).ln()).abs() < 1e-5,
        "bias {bias}, mean target {mean}"
    );
}

#[test]
fn a_time_budget_ends_the_run_and_keep_best_keeps_the_best_evaluation() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("ten.mcap");
    // Twenty frames: the hash split leaves some in the test split to evaluate on. An evaluation
    // after every step, so that a slow or loaded machine still makes several in 2 s.
    write_log(&log, 0, 20, 64, 48, true);
    let out = dir.path().join("m.safetensors");
    let jsonl = dir.path().join("m.jsonl");
    let mut args = train_args(&log, &out, &jsonl);
    args.extend([
        "--time-budget",
        "2s",
        "--eval-every",
        "1",
        "--keep-best",
        "--epochs",
        "100000",
        "--json",
    ]);
    let (code, stdout, err) = dce(&args);
    assert_eq!(code, 0, "{err}");
    let summary: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(summary["stopped"], "TimeBudget", "{summary}");
    assert!(
        summary["train_seconds"].as_f64().unwrap() >= 2.0,
        "{summary}"
    );
    let e = evals(&jsonl);
    assert!(e.len() >= 2, "{e:?}");
    assert!(e.windows(2).all(|w| w[1].1 >= w[0].1), "{e:?}");
    // `best` marks each new minimum, and the summary's best is the lowest of them.
    let mut low = f64::INFINITY;
    for &(_, _, loss, best) in &e {
        assert_eq!(best, loss < low, "{e:?}");
        low = low.min(loss);
    }
    assert_eq!(summary["best_test_loss"].as_f64().unwrap(), low);
    // The model file is the best evaluation's weights; the checkpoint the last ones.
    let best_step = summary["best_step"].as_u64().unwrap();
    let steps = summary["steps"].as_u64().unwrap();
    let model = dce::model::io::read(&out).unwrap();
    let last = dce::model::io::read(&dir.path().join("m.checkpoint.safetensors")).unwrap();
    let w = |f: &dce::model::io::ModelFile| {
        f.tensors["encoder.dense1.weight"]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    assert_eq!(
        w(&model) == w(&last),
        best_step == steps,
        "best {best_step} of {steps}"
    );
    // A budget that is not a duration is a usage error.
    let mut bad = train_args(&log, &out, &jsonl);
    bad.extend(["--time-budget", "soon"]);
    let (code, _, err) = dce(&bad);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("45m"), "{err}");
}

#[test]
fn init_fine_tunes_from_a_models_weights_and_keeps_its_provenance() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    write_log(&p("first.mcap"), 0, 8, 64, 48, true);
    write_log(&p("second.mcap"), 30, 8, 64, 48, true);
    let run = |log: &str, out: &str, extra: &[&str]| {
        let (log, out, jsonl) = (p(log), p(out), p(&format!("{out}.jsonl")));
        let mut args = vec![
            "train",
            s(&log),
            "--out",
            s(&out),
            "--batch",
            "8",
            "--test-fraction",
            "0",
            "--metrics",
            s(&jsonl),
            "-q",
        ];
        args.extend_from_slice(extra);
        let (code, _, err) = dce(&args);
        (code, err, jsonl)
    };
    let shape = ["--preset", "64x48", "--latent", "8"];
    let (code, err, _) = run(
        "first.mcap",
        "a.safetensors",
        &[
            &shape[..],
            &["--recipe", "authors", "--lr", "1e-3", "--max-steps", "40"],
        ]
        .concat(),
    );
    assert_eq!(code, 0, "{err}");

    // The same first step from scratch (the output bias at the mean scene) and from the trained
    // model: fine-tuning starts where the model left off.
    let a = s(&p("a.safetensors")).to_string();
    let (code, err, scratch) = run(
        "first.mcap",
        "scratch.safetensors",
        &[&shape[..], &["--max-steps", "1"]].concat(),
    );
    assert_eq!(code, 0, "{err}");
    let (code, err, again) = run(
        "first.mcap",
        "again.safetensors",
        &["--init", &a, "--max-steps", "1"],
    );
    assert_eq!(code, 0, "{err}");
    let (scratch, again) = (metrics(&scratch).0[0].1, metrics(&again).0[0].1);
    assert!(
        again < 0.5 * scratch,
        "first loss fine-tuned {again}, from scratch {scratch}"
    );

    // Fine-tuning on other logs with another loss.
    let (code, err, _) = run(
        "second.mcap",
        "tuned.safetensors",
        &["--init", &a, "--max-steps", "1", "--over-claim-weight", "4"],
    );
    assert_eq!(code, 0, "{err}");

    // The fine-tuned model is the same architecture, names its start, and counts both logs as
    // training logs (so calibrating on either is refused).
    let (start, tuned) = (
        dce::model::io::read(&p("a.safetensors")).unwrap(),
        dce::model::io::read(&p("tuned.safetensors")).unwrap(),
    );
    assert_eq!((tuned.meta.latent, tuned.meta.input_width), (8, 64));
    assert_eq!(tuned.header[dce::model::io::INIT_MODEL_KEY], start.id);
    let logs = &tuned.header[dce::model::io::TRAINING_LOGS_KEY];
    assert_eq!(logs.split(',').count(), 2, "{logs}");
    assert!(logs.contains(start.header[dce::model::io::TRAINING_LOGS_KEY].as_str()));

    // A larger latent grows the model: its first step starts from the trained model's loss,
    // not from scratch's (the new dimensions are read through zero weights).
    let (code, err, grown) = run(
        "first.mcap",
        "grown.safetensors",
        &["--init", &a, "--latent", "16", "--max-steps", "1"],
    );
    assert_eq!(code, 0, "{err}");
    let grown_loss = metrics(&grown).0[0].1;
    assert!(
        grown_loss < 0.5 * scratch,
        "first loss grown {grown_loss}, from scratch {scratch}"
    );
    let grown = dce::model::io::read(&p("grown.safetensors")).unwrap();
    assert_eq!(grown.meta.latent, 16);
    assert_eq!(grown.header[dce::model::io::INIT_MODEL_KEY], start.id);

    // Settings that contradict the model are refused, naming it (a latent cannot shrink);
    // --init and --resume exclude each other.
    let (code, err, _) = run(
        "second.mcap",
        "bad.safetensors",
        &["--init", &a, "--latent", "4"],
    );
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("--latent") && err.contains("a.safetensors"),
        "{err}"
    );
    let ckpt = s(&p("a.checkpoint.safetensors")).to_string();
    let (code, err, _) = run(
        "second.mcap",
        "bad.safetensors",
        &["--init", &a, "--resume", &ckpt],
    );
    assert_eq!(code, 2, "{err}");
    assert!(!p("bad.safetensors").exists());
}

#[test]
fn a_target_scale_travels_in_the_model_and_its_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    write_log(&p("log.mcap"), 0, 8, 64, 48, true);
    let run = |out: &str, extra: &[&str]| {
        let (log, out) = (p("log.mcap"), p(out));
        let mut args = vec![
            "train",
            s(&log),
            "--out",
            s(&out),
            "--batch",
            "4",
            "--preset",
            "64x48",
            "--latent",
            "8",
            "--max-steps",
            "2",
            "-q",
        ];
        args.extend_from_slice(extra);
        let (code, _, err) = dce(&args);
        (code, err)
    };
    let (code, err) = run("a.safetensors", &["--target-scale", "0.95"]);
    assert_eq!(code, 0, "{err}");
    let a = dce::model::io::read(&p("a.safetensors")).unwrap();
    assert_eq!(a.meta.target_scale, 0.95);
    assert_eq!(a.header[dce::model::io::TARGET_SCALE_KEY], "0.95");
    // Every reconstruction is read back within max range.
    let frames: Vec<dce::DepthImage> = (0..2)
        .map(|k| dce::DepthImage {
            width: 64,
            height: 48,
            depth_m: (0..64 * 48)
                .map(|i| 0.5 + ((i + k) % 97) as f32 * 0.1)
                .collect(),
        })
        .collect();
    let model = Model::load(&p("a.safetensors")).unwrap();
    for r in model.reconstruct(&frames).unwrap() {
        assert!(r.iter().all(|&v| (0.0..=a.meta.limits.max_m).contains(&v)));
    }

    // Fine-tuning keeps the scale the weights were trained to; a model at 1 says nothing.
    let a_path = s(&p("a.safetensors")).to_string();
    let (code, err) = run("b.safetensors", &["--init", &a_path]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(
        dce::model::io::read(&p("b.safetensors"))
            .unwrap()
            .meta
            .target_scale,
        0.95
    );
    let (code, err) = run("c.safetensors", &[]);
    assert_eq!(code, 0, "{err}");
    let c = dce::model::io::read(&p("c.safetensors")).unwrap();
    assert_eq!(c.meta.target_scale, 1.0);
    assert!(!c.header.contains_key(dce::model::io::TARGET_SCALE_KEY));

    // Out of range, or against the checkpoint a run resumes: refused, nothing written.
    let (code, err) = run("d.safetensors", &["--target-scale", "0.4"]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("--target-scale") && err.contains("0.4"),
        "{err}"
    );
    let ckpt = s(&p("a.checkpoint.safetensors")).to_string();
    let (code, err) = run("d.safetensors", &["--resume", &ckpt, "--target-scale", "1"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("differs from the checkpoint's 0.95"), "{err}");
    assert!(!p("d.safetensors").exists());
}

/// Synthetic-only arguments at a tiny size: epochs of 16 pairs, 4 test pairs.
fn synth_args<'a>(out: &'a Path, jsonl: &'a Path) -> Vec<&'a str> {
    vec![
        "train",
        "--synth",
        "--synth-epoch",
        "16",
        "--synth-test-frames",
        "4",
        "--out",
        s(out),
        "--preset",
        "64x48",
        "--latent",
        "8",
        "--batch",
        "4",
        "--seed",
        "5",
        "--lr-schedule",
        "constant",
        "--warmup-steps",
        "2",
        "--metrics",
        s(jsonl),
        "-q",
    ]
}

#[test]
fn synthetic_training_draws_fresh_pairs_resumes_at_the_same_pair_and_mixes_with_logs() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    let (a, a_jsonl) = (p("a.safetensors"), p("a.jsonl"));
    let mut args = synth_args(&a, &a_jsonl);
    args.extend(["--epochs", "2"]);
    let (code, _, err) = dce(&args);
    assert_eq!(code, 0, "{err}");
    let (full, epochs) = metrics(&a_jsonl);
    assert_eq!(full.len(), 8, "2 epochs of 16 pairs in batches of 4");
    assert!(
        epochs
            .iter()
            .all(|e| e["train_pairs"] == 16 && e["test_pairs"] == 4),
        "{epochs:?}"
    );
    // The model says what it saw.
    let model = Model::load(&a).unwrap();
    assert_eq!(model.meta().collision_method.as_deref(), Some("exact"));
    let header = std::fs::read(&a).unwrap();
    let text = String::from_utf8_lossy(&header[..4096.min(header.len())]);
    assert!(
        text.contains("dce.synth") && !text.contains("warehouse"),
        "{text}"
    );

    // Stopped mid-epoch 2 and resumed: the same steps with the same losses.
    let (b, b_jsonl) = (p("b.safetensors"), p("b.jsonl"));
    let mut args = synth_args(&b, &b_jsonl);
    args.extend(["--epochs", "2", "--max-steps", "6"]);
    let (code, _, err) = dce(&args);
    assert_eq!(code, 0, "{err}");
    let ckpt = p("b.checkpoint.safetensors");
    let resume = [
        "train",
        "--out",
        s(&b),
        "--resume",
        s(&ckpt),
        "--epochs",
        "2",
        "--metrics",
        s(&b_jsonl),
        "-q",
    ];
    let (code, _, err) = dce(&resume);
    assert_eq!(code, 0, "{err}");
    let (resumed, _) = metrics(&b_jsonl);
    assert_eq!(resumed, full);
    // Other synthetic data on resume is refused.
    let mut changed = resume.to_vec();
    changed.extend(["--synth", "--synth-family", "forest"]);
    let (code, _, err) = dce(&changed);
    assert_ne!(code, 0);
    assert!(err.contains("--synth flags"), "{err}");

    // Half synthetic beside a log: an epoch is the log's training pairs and as many synthetic ones.
    let log = p("log.mcap");
    write_log(&log, 0, 10, 64, 48, true);
    let (c, c_jsonl) = (p("c.safetensors"), p("c.jsonl"));
    let mut args = synth_args(&c, &c_jsonl);
    args.extend([
        s(&log),
        "--epochs",
        "1",
        "--synth-share",
        "0.5",
        "--test-fraction",
        "0.25",
    ]);
    let (code, _, err) = dce(&args);
    assert_eq!(code, 0, "{err}");
    let (_, epochs) = metrics(&c_jsonl);
    let train_pairs = epochs[0]["train_pairs"].as_u64().unwrap();
    let test_pairs = epochs[0]["test_pairs"].as_u64().unwrap();
    let log_train = 10 - (test_pairs - 4);
    assert_eq!(train_pairs, 2 * log_train, "{epochs:?}");

    // Bad settings are usage errors that say why.
    for (extra, needle, exit) in [
        (vec![s(&log), "--synth-share", "1"], "--synth-share 1", 1),
        (vec!["--synth-family", "moon"], "unknown scene family", 2),
        (vec!["--synth-hfov", "120-60"], "LOW <= HIGH", 2),
    ] {
        let (d, d_jsonl) = (p("d.safetensors"), p("d.jsonl"));
        let mut args = synth_args(&d, &d_jsonl);
        args.extend(extra);
        let (code, _, err) = dce(&args);
        assert_eq!(code, exit, "{needle}: {err}");
        assert!(err.contains(needle), "{needle}: {err}");
    }
}

#[test]
fn validation_logs_are_evaluated_and_pick_the_model_kept() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    let (train, val) = (p("train.mcap"), p("val.mcap"));
    write_log(&train, 0, 20, 64, 48, true);
    write_log(&val, 50, 6, 64, 48, true);
    let (out, jsonl) = (p("m.safetensors"), p("m.jsonl"));
    let (ckpt, other, other_jsonl) = (
        p("m.checkpoint.safetensors"),
        p("x.safetensors"),
        p("x.jsonl"),
    );
    let mut args = train_args(&train, &out, &jsonl);
    args.extend([
        "--validation",
        s(&val),
        "--max-steps",
        "6",
        "--eval-every",
        "2",
        "--keep-best",
        "--lr",
        "3e-3",
        "--json",
    ]);
    let (code, stdout, err) = dce(&args);
    assert_eq!(code, 0, "{err}");
    let summary: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&jsonl)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .filter(|v: &serde_json::Value| v.get("eval_step").is_some())
        .collect();
    assert!(lines.len() >= 3, "{lines:?}");
    // Every evaluation has both losses; `best` follows the validation loss, not the test loss.
    let mut low = f64::INFINITY;
    for v in &lines {
        assert_eq!(v["validation_pairs"].as_u64(), Some(6), "{v}");
        let val = v["validation"]["loss"].as_f64().unwrap();
        assert!(v["test"]["loss"].as_f64().unwrap().is_finite());
        assert_eq!(v["best"].as_bool().unwrap(), val < low, "{lines:?}");
        low = low.min(val);
    }
    assert_eq!(summary["best_test_loss"].as_f64().unwrap(), low);
    // `dce curves` draws the validation loss beside the test loss.
    let png = p("curves.png");
    let (code, stdout, err) = dce(&["curves", s(&jsonl), "-o", s(&png), "--json", "-q"]);
    assert_eq!(code, 0, "{err}");
    let curves: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let first = &curves["m"][0];
    assert_eq!(
        first["validation_loss"], lines[0]["validation"]["loss"],
        "{curves}"
    );
    assert!(std::fs::metadata(&png).unwrap().len() > 1000);
    // The checkpoint remembers the validation logs: a resume must name them again.
    let mut resume = vec!["train", "--resume", s(&ckpt), "--out", s(&out), "-q"];
    resume.extend(["--max-steps", "8", s(&train)]);
    let (code, _, err) = dce(&resume);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("--validation"), "{err}");
    resume.extend(["--validation", s(&val)]);
    let (code, _, err) = dce(&resume);
    assert_eq!(code, 0, "{err}");
    // A training log is not a validation log.
    let mut args = train_args(&train, &other, &other_jsonl);
    args.extend(["--validation", s(&train), "--max-steps", "1"]);
    let (code, _, err) = dce(&args);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("train.mcap") && err.contains("never sees"),
        "{err}"
    );
    assert!(!other.exists());
}
