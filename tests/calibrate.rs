//! `dce calibrate`, and its margins in `dce encode --conservative` and `dce score`; float16
//! model files.

use std::path::Path;

use crate::support::*;
use dce::log::{FrameItem, Log, ReadOptions};
use dce::model::{io, Model, ModelKind};
use dce::RangeLimits;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// An untrained DCE at 64x48 written as dce train would (training data "train-set").
fn write_dce(path: &Path) {
    write_untrained_64x48(path, ModelKind::Dce);
}

#[test]
fn calibrated_margins_keep_the_over_claim_rate_and_reach_encode_and_score() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    // Calibration frames 0-19, fresh frames 20-39 of the same scene family.
    write_log(&p("cal.mcap"), 0, 20, 64, 48, true);
    write_log(&p("fresh.mcap"), 20, 20, 64, 48, true);
    write_dce(&p("m.safetensors"));
    let (code, stdout, err) = dce(&[
        "calibrate",
        s(&p("m.safetensors")),
        s(&p("cal.mcap")),
        "-o",
        s(&p("cal.safetensors")),
        "--alpha",
        "0.1",
        "--f16",
        "--json",
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let summary: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    // An untrained network claims far too much or too little: raw over-claim is not alpha.
    let raw = summary["over_claim_raw"].as_f64().unwrap();
    let calibrated = summary["over_claim_calibrated"].as_f64().unwrap();
    assert!(calibrated <= 0.1 + 1e-3, "{summary}");
    assert!(calibrated <= raw, "{summary}");
    assert_eq!(summary["calibration"]["frames"], 20);
    // --inflate auto (the default): every candidate radius tried, the lowest MSE kept.
    let trials = summary["inflate_trials"].as_array().unwrap();
    assert_eq!(trials.len(), 6, "{summary}");
    let best = trials
        .iter()
        .min_by(|a, b| {
            a["mse_255"]
                .as_f64()
                .unwrap()
                .total_cmp(&b["mse_255"].as_f64().unwrap())
        })
        .unwrap();
    assert_eq!(summary["calibration"]["inflate_px"], best["inflate_px"]);
    // A fixed radius is stored as given, with no trials.
    let (code, stdout, err) = dce(&[
        "calibrate",
        s(&p("m.safetensors")),
        s(&p("cal.mcap")),
        "-o",
        s(&p("cal3.safetensors")),
        "--inflate",
        "3",
        "--json",
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let fixed: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(fixed["calibration"]["inflate_px"], 3);
    assert_eq!(fixed["inflate_trials"].as_array().unwrap().len(), 0);
    let (code, _, err) = dce(&[
        "calibrate",
        s(&p("m.safetensors")),
        s(&p("cal.mcap")),
        "-o",
        s(&p("x.safetensors")),
        "--inflate",
        "wide",
        "-q",
    ]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--inflate") && err.contains("auto"), "{err}");

    // Stored as f16 (half the bytes of the f32 file), computed in f32, margins kept.
    let half = std::fs::metadata(p("cal.safetensors")).unwrap().len();
    let full = std::fs::metadata(p("m.safetensors")).unwrap().len();
    assert!(half * 10 < full * 6, "f16 {half} vs f32 {full} bytes");
    let m32 = Model::load(&p("m.safetensors")).unwrap();
    let m16 = Model::load(&p("cal.safetensors")).unwrap();
    let c = m16.meta().calibration.clone().expect("margins in the file");
    assert_eq!(c.alpha, 0.1);
    assert_eq!(m16.meta().logvar_bound, Some(8.0));
    let frames: Vec<_> = Log::open(&p("fresh.mcap"))
        .unwrap()
        .frames(&ReadOptions::default())
        .unwrap()
        .filter_map(|f| match f.unwrap() {
            FrameItem::Frame(f) => Some(f.image),
            _ => None,
        })
        .collect();
    let (a, b) = (
        m32.reconstruct(&frames[..2]).unwrap(),
        m16.reconstruct(&frames[..2]).unwrap(),
    );
    let worst = a
        .iter()
        .flatten()
        .zip(b.iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(worst < 0.05, "f16 weights move the output by {worst} m");

    // Calibrating on a model's own training logs is refused, naming the log.
    let (code, _, err) = dce(&[
        "train",
        s(&p("fresh.mcap")),
        "--out",
        s(&p("t.safetensors")),
        "--preset",
        "64x48",
        "--latent",
        "4",
        "--batch",
        "4",
        "--max-steps",
        "1",
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let (code, _, err) = dce(&[
        "calibrate",
        s(&p("t.safetensors")),
        s(&p("cal.mcap")),
        s(&p("fresh.mcap")),
        "-o",
        s(&p("x.safetensors")),
        "-q",
    ]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("fresh.mcap") && err.contains("trained on"),
        "{err}"
    );
    assert!(!p("x.safetensors").exists());

    // encode --conservative: the reconstruction less the margin of its band, never above it.
    let (code, _, err) = dce(&[
        "encode",
        s(&p("fresh.mcap")),
        s(&p("out.mcap")),
        "--model",
        s(&p("cal.safetensors")),
        "--conservative",
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let out = Log::open(&p("out.mcap")).unwrap();
    let images = |topic: &str| -> Vec<Vec<f32>> {
        out.image_frames(
            &[topic.to_string()],
            &ReadOptions {
                limits: RangeLimits {
                    min_m: 0.0,
                    ..RangeLimits::default()
                },
                ..ReadOptions::default()
            },
        )
        .unwrap()
        .filter_map(|f| match f.unwrap() {
            FrameItem::Frame(f) => Some(f.image.depth_m),
            _ => None,
        })
        .collect()
    };
    let recon = images("/cam/depth/collision_recon");
    let safe = images("/cam/depth/collision_conservative");
    assert_eq!(recon.len(), 20);
    assert_eq!(safe.len(), 20);
    let finite = |v: &[f32]| -> Vec<f32> {
        v.iter()
            .map(|&x| if x.is_finite() { x } else { 10.0 })
            .collect()
    };
    for (r, s) in recon.iter().zip(&safe) {
        let (r, s) = (finite(r), finite(s));
        // The model's input size is the log's here: no resizing between the two.
        let expected = c.conservative(&r, None, 64).unwrap();
        for ((&r, &s), &e) in r.iter().zip(&s).zip(&expected) {
            assert!(s <= r + 1e-6, "conservative {s} above raw {r}");
            assert!((s - e).abs() < 1e-4, "{s} vs {e}");
        }
    }
    // Without margins, --conservative is refused with what to do.
    let (code, _, err) = dce(&[
        "encode",
        s(&p("fresh.mcap")),
        s(&p("out2.mcap")),
        "--model",
        s(&p("m.safetensors")),
        "--conservative",
        "-q",
    ]);
    assert_eq!(code, 1);
    assert!(err.contains("dce calibrate"), "{err}");

    // score: the DCE twice, raw and with margins; the margins cut over-claims on fresh frames.
    let (code, _, err) = dce(&[
        "score",
        s(&p("fresh.mcap")),
        "--models",
        s(&p("cal.safetensors")),
        "--baselines",
        "none",
        "--all",
        "--json",
        s(&p("score.json")),
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p("score.json")).unwrap()).unwrap();
    let rows = report["table2"].as_array().unwrap();
    let row = |m: &str| {
        rows.iter()
            .find(|r| r["method"] == m)
            .unwrap_or_else(|| panic!("{m}: {rows:?}"))
    };
    let (raw, safe) = (row("dce"), row("dce+margins"));
    assert!(
        safe["over_claim"].as_f64() <= raw["over_claim"].as_f64(),
        "{rows:?}"
    );
    assert!(raw["over_claim_0_5m"].as_f64().unwrap() <= raw["over_claim"].as_f64().unwrap());

    // export: a checkpoint becomes a shipping file, weights only, in float16.
    let ckpt = p("t.checkpoint.safetensors");
    let (code, _, err) = dce(&[
        "export",
        s(&ckpt),
        "-o",
        s(&p("t16.safetensors")),
        "--f16",
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let f = io::read(&p("t16.safetensors")).unwrap();
    assert!(
        f.tensors.keys().all(|k| !k.starts_with("adam.")),
        "{:?}",
        f.tensors.keys()
    );
    assert!(!f.header.contains_key(io::CHECKPOINT_KEY));
    assert!(f.header.contains_key(io::TRAINING_LOGS_KEY));
    assert!(
        std::fs::metadata(p("t16.safetensors")).unwrap().len() * 5
            < std::fs::metadata(&ckpt).unwrap().len()
    );
    Model::load(&p("t16.safetensors")).unwrap();
}

#[test]
fn a_lower_quantile_head_is_fitted_alone_and_calibrated_by_every_rule() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    write_log(&p("train.mcap"), 0, 16, 64, 48, true);
    write_log(&p("cal.mcap"), 40, 20, 64, 48, true);
    write_log(&p("fresh.mcap"), 20, 8, 64, 48, true);
    let (code, _, err) = dce(&[
        "train",
        s(&p("train.mcap")),
        "--out",
        s(&p("m.safetensors")),
        "--preset",
        "64x48",
        "--latent",
        "4",
        "--batch",
        "4",
        "--max-steps",
        "2",
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    // Without a head, the rules that read one are refused with what to run.
    let (code, _, err) = dce(&[
        "calibrate",
        s(&p("m.safetensors")),
        s(&p("cal.mcap")),
        "-o",
        s(&p("x.safetensors")),
        "--margins",
        "scaled",
        "-q",
    ]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("--lower-quantile"), "{err}");
    assert!(!p("x.safetensors").exists());
    // The head fit: every tensor of the model stays as it was, four head tensors are added.
    let (code, _, err) = dce(&[
        "train",
        s(&p("train.mcap")),
        "--init",
        s(&p("m.safetensors")),
        "--lower-quantile",
        "0.05",
        "--out",
        s(&p("q.safetensors")),
        "--batch",
        "4",
        "--max-steps",
        "3",
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let (before, after) = (
        io::read(&p("m.safetensors")).unwrap(),
        io::read(&p("q.safetensors")).unwrap(),
    );
    assert_eq!(after.lower_quantile(), Some(0.05));
    assert_eq!(after.tensors.len(), before.tensors.len() + 4);
    for (name, t) in &before.tensors {
        let u = &after.tensors[name];
        let d = (t - u).unwrap().abs().unwrap().max_all().unwrap();
        assert_eq!(d.to_scalar::<f32>().unwrap(), 0.0, "{name} moved");
    }
    let head = &after.tensors["img_decoder.deconv7_lower.weight"];
    let mean = &before.tensors["img_decoder.deconv7.weight"];
    let d = (head - mean).unwrap().abs().unwrap().max_all().unwrap();
    assert!(
        d.to_scalar::<f32>().unwrap() > 0.0,
        "the head did not train"
    );
    // A head needs the model it sits on.
    let (code, _, err) = dce(&[
        "train",
        s(&p("train.mcap")),
        "--lower-quantile",
        "0.05",
        "--out",
        s(&p("v.safetensors")),
        "-q",
    ]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--init"), "{err}");
    // Each rule calibrates; auto tries all of them and keeps the lowest MSE.
    for rule in ["band", "lower", "scaled", "auto"] {
        let out = p(&format!("cal-{rule}.safetensors"));
        let (code, stdout, err) = dce(&[
            "calibrate",
            s(&p("q.safetensors")),
            s(&p("cal.mcap")),
            "-o",
            s(&out),
            "--alpha",
            "0.1",
            "--margins",
            rule,
            "--json",
            "-q",
        ]);
        assert_eq!(code, 0, "{rule}: {err}");
        let summary: serde_json::Value = serde_json::from_str(&stdout).unwrap();
        let kept = summary["calibration"]["rule"].as_str().unwrap().to_string();
        if rule == "auto" {
            let trials = summary["inflate_trials"].as_array().unwrap();
            assert_eq!(trials.len(), 6 * (1 + 1 + 3), "{summary}");
            let best = trials
                .iter()
                .min_by(|a, b| {
                    a["mse_255"]
                        .as_f64()
                        .unwrap()
                        .total_cmp(&b["mse_255"].as_f64().unwrap())
                })
                .unwrap();
            assert_eq!(kept, best["rule"].as_str().unwrap(), "{summary}");
        } else {
            assert_eq!(kept, rule);
        }
        // Measured on the odd frames the choice was scored on (margins from all 20): alpha
        // up to their sampling error.
        let calibrated = summary["over_claim_calibrated"].as_f64().unwrap();
        assert!(calibrated <= 0.13, "{rule}: {summary}");
        // The head travels with the calibrated file, and encode --conservative and score use it.
        let m = Model::load(&out).unwrap();
        assert!(m.network().has_lower_head());
        let (code, _, err) = dce(&[
            "encode",
            s(&p("fresh.mcap")),
            s(&p(&format!("enc-{rule}.mcap"))),
            "--model",
            s(&out),
            "--conservative",
            "-q",
        ]);
        assert_eq!(code, 0, "{rule}: {err}");
        let (code, _, err) = dce(&[
            "score",
            s(&p("fresh.mcap")),
            "--models",
            s(&out),
            "--baselines",
            "none",
            "--all",
            "-q",
        ]);
        assert_eq!(code, 0, "{rule}: {err}");
    }
}

#[test]
fn a_lower_quantile_head_trained_jointly_moves_the_mean_and_the_head() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    write_log(&p("train.mcap"), 0, 16, 64, 48, true);
    let (code, _, err) = dce(&[
        "train",
        s(&p("train.mcap")),
        "--out",
        s(&p("m.safetensors")),
        "--preset",
        "64x48",
        "--latent",
        "4",
        "--batch",
        "4",
        "--max-steps",
        "2",
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    // --lower-joint is a way of training a head: without one it is refused by clap.
    let (code, _, err) = dce(&[
        "train",
        s(&p("train.mcap")),
        "--init",
        s(&p("m.safetensors")),
        "--lower-joint",
        "--out",
        s(&p("x.safetensors")),
        "-q",
    ]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--lower-quantile"), "{err}");
    assert!(!p("x.safetensors").exists());
    let (code, _, err) = dce(&[
        "train",
        s(&p("train.mcap")),
        "--init",
        s(&p("m.safetensors")),
        "--lower-quantile",
        "0.1",
        "--lower-joint",
        "--out",
        s(&p("j.safetensors")),
        "--metrics",
        s(&p("j.jsonl")),
        "--test-fraction",
        "0.25",
        "--batch",
        "4",
        "--max-steps",
        "3",
        "--eval-every",
        "1",
        "--lr",
        "1e-2",
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let (before, after) = (
        io::read(&p("m.safetensors")).unwrap(),
        io::read(&p("j.safetensors")).unwrap(),
    );
    assert_eq!(after.lower_quantile(), Some(0.1));
    assert_eq!(after.tensors.len(), before.tensors.len() + 4);
    let moved = |a: &candle_core::Tensor, b: &candle_core::Tensor| {
        let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
        d.to_scalar::<f32>().unwrap() > 0.0
    };
    // Every layer trains: the encoder's first, the mean's last, and the head, which started
    // as a copy of the mean's last layer and no longer is one.
    for name in ["encoder.conv0.weight", "img_decoder.deconv7.weight"] {
        assert!(moved(&before.tensors[name], &after.tensors[name]), "{name}");
    }
    let head = &after.tensors["img_decoder.deconv7_lower.weight"];
    assert!(moved(head, &after.tensors["img_decoder.deconv7.weight"]));
    // The test evaluations report the head's pinball loss as part of the total.
    let metrics = std::fs::read_to_string(p("j.jsonl")).unwrap();
    let eval: serde_json::Value = metrics
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find(|v| v.get("eval_step").is_some())
        .expect("an evaluation line");
    let test = &eval["test"];
    let pinball = test["pinball"].as_f64().unwrap();
    assert!(pinball > 0.0, "{eval}");
    assert!(
        test["loss"].as_f64().unwrap() > test["reconstruction"].as_f64().unwrap() + pinball * 0.99,
        "{eval}"
    );
}
