//! `dce adapt`: fine-tune, calibrate and score on three parts of the user's own logs.

use std::path::Path;

use crate::support::*;
use dce::model::{io, Model, ModelKind};
use sha2::{Digest, Sha256};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn adapt_fine_tunes_calibrates_and_scores_on_separate_parts() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    write_log(&p("a.mcap"), 0, 40, 64, 48, true);
    write_log(&p("b.mcap"), 40, 30, 64, 48, true);
    write_untrained_64x48(&p("m.safetensors"), ModelKind::Dce);
    let (code, stdout, err) = dce(&[
        "adapt",
        s(&p("m.safetensors")),
        s(&p("a.mcap")),
        s(&p("b.mcap")),
        "-o",
        s(&p("adapted.safetensors")),
        "--time-budget",
        "2s",
        "--alpha",
        "0.1",
        "--json",
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let summary: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let prov = &summary["provenance"];
    let frames = &prov["frames"];
    let part = |k: &str| frames[k].as_u64().unwrap();
    assert_eq!(
        part("fine_tune") + part("calibration") + part("test"),
        70,
        "{frames}"
    );
    assert!(
        part("fine_tune") > 30 && part("calibration") > 3 && part("test") > 3,
        "{frames}"
    );
    let sha = |n: &str| format!("{:x}", Sha256::digest(std::fs::read(p(n)).unwrap()));
    assert_eq!(
        prov["logs_sha256"],
        serde_json::json!([sha("a.mcap"), sha("b.mcap")])
    );
    // Both models scored on the same test frames; only the adapted one has margins.
    for side in ["before", "after"] {
        assert_eq!(
            prov[side]["raw"]["images"].as_u64(),
            Some(part("test")),
            "{prov}"
        );
        assert!(prov[side]["raw"]["mse_255"].as_f64().unwrap().is_finite());
    }
    assert!(prov["before"]["conservative"].is_null());
    let safe = prov["after"]["conservative"]["over_claim"]
        .as_f64()
        .unwrap();
    let raw = prov["after"]["raw"]["over_claim"].as_f64().unwrap();
    assert!(safe <= raw, "{prov}");
    assert!(summary["training"]["steps"].as_u64().unwrap() > 0);

    // The adapted model: calibrated at the asked alpha, its provenance in the header, the
    // logs listed as training logs (so `dce calibrate` will not take them), nothing left over.
    let model = Model::load(&p("adapted.safetensors")).unwrap();
    assert_eq!(model.meta().calibration.as_ref().unwrap().alpha, 0.1);
    let file = io::read(&p("adapted.safetensors")).unwrap();
    let stored: serde_json::Value =
        serde_json::from_str(&file.header[dce::commands::adapt::ADAPT_KEY]).unwrap();
    assert_eq!(&stored["frames"], frames);
    assert!(file.header[io::TRAINING_LOGS_KEY].contains(&sha("a.mcap")));
    let mut left: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    assert_eq!(
        left,
        ["a.mcap", "adapted.safetensors", "b.mcap", "m.safetensors"]
    );
    let (code, _, err) = dce(&[
        "calibrate",
        s(&p("adapted.safetensors")),
        s(&p("a.mcap")),
        "-o",
        s(&p("again.safetensors")),
        "-q",
    ]);
    assert_ne!(code, 0);
    assert!(err.contains("trained on this log"), "{err}");
}

#[test]
fn adapt_without_fine_tune_calibrates_on_one_part_and_scores_on_the_other() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    write_log(&p("a.mcap"), 0, 60, 64, 48, true);
    write_untrained_64x48(&p("m.safetensors"), ModelKind::Dce);
    // Margins only, on halves of the log, at alpha 10 %, then `extra`.
    let margins_only = |out: &str, extra: &[&str]| {
        let (m, a, o) = (p("m.safetensors"), p("a.mcap"), p(out));
        let mut args = vec![
            "adapt",
            s(&m),
            s(&a),
            "-o",
            s(&o),
            "--time-budget",
            "0",
            "--calibration-fraction",
            "0.5",
            "--test-fraction",
            "0.5",
            "--alpha",
            "0.1",
            "-q",
        ];
        args.extend_from_slice(extra);
        dce(&args)
    };
    let (code, stdout, err) = margins_only("cal.safetensors", &["--json"]);
    assert_eq!(code, 0, "{err}");
    let summary: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert!(summary["training"].is_null(), "{summary}");
    let prov = &summary["provenance"];
    let part = |k: &str| prov["frames"][k].as_u64().unwrap();
    assert_eq!(part("fine_tune"), 0);
    assert_eq!(part("calibration") + part("test"), 60);
    assert!(part("calibration") > 15 && part("test") > 15, "{prov}");
    // The same weights on the same test frames: the raw scores agree; the margins keep alpha.
    assert_eq!(prov["before"]["raw"], prov["after"]["raw"]);
    let safe = prov["after"]["conservative"]["over_claim"]
        .as_f64()
        .unwrap();
    assert!(safe <= prov["after"]["raw"]["over_claim"].as_f64().unwrap());
    let (from, to) = (
        io::read(&p("m.safetensors")).unwrap(),
        io::read(&p("cal.safetensors")).unwrap(),
    );
    assert_eq!(from.tensors.len(), to.tensors.len());
    for (name, t) in &from.tensors {
        let diff = (t - &to.tensors[name]).unwrap().abs().unwrap();
        let max: f32 = diff
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap();
        assert_eq!(max, 0.0, "{name}");
    }
    assert_eq!(to.meta.calibration.as_ref().unwrap().alpha, 0.1);
    // Not trained on the log, so `dce calibrate` may take it again.
    let sha = format!("{:x}", Sha256::digest(std::fs::read(p("a.mcap")).unwrap()));
    assert!(!to
        .header
        .get(io::TRAINING_LOGS_KEY)
        .is_some_and(|l| l.contains(&sha)));
    let mut left: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    assert_eq!(left, ["a.mcap", "cal.safetensors", "m.safetensors"]);

    // The margins' options are `dce calibrate`'s, and reach the adapted model.
    let (code, _, err) = margins_only(
        "band.safetensors",
        &[
            "--allocate",
            "per-band",
            "--inflate",
            "0",
            "--bands",
            "0,2,5",
            "--tolerance",
            "0.1",
        ],
    );
    assert_eq!(code, 0, "{err}");
    let c = io::read(&p("band.safetensors"))
        .unwrap()
        .meta
        .calibration
        .unwrap();
    assert_eq!(c.allocation, dce::model::calibration::Allocation::PerBand);
    assert_eq!((c.inflate_px, c.tolerance_m), (0, 0.1));
    assert_eq!(c.band_edges_m, [0.0, 2.0, 5.0]);
}

#[test]
fn adapt_refuses_what_it_cannot_do_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    write_log(&p("a.mcap"), 0, 20, 64, 48, true);
    write_log(&p("raw.mcap"), 0, 20, 64, 48, false);
    write_untrained_64x48(&p("m.safetensors"), ModelKind::Dce);
    write_untrained_64x48(&p("vae.safetensors"), ModelKind::Vae);
    let run = |args: &[&str]| {
        let mut all = vec!["adapt", "-q"];
        all.extend_from_slice(args);
        let (code, _, err) = dce(&all);
        assert_ne!(code, 0, "{args:?}");
        err
    };
    let out = s(&p("out.safetensors")).to_string();
    let e = run(&[
        s(&p("m.safetensors")),
        s(&p("a.mcap")),
        "-o",
        &out,
        "--calibration-fraction",
        "0.6",
        "--test-fraction",
        "0.5",
    ]);
    assert!(
        e.contains("--calibration-fraction 0.6") && e.contains("below 1"),
        "{e}"
    );
    let e = run(&[s(&p("vae.safetensors")), s(&p("a.mcap")), "-o", &out]);
    assert!(e.contains("needs a dce model"), "{e}");
    let e = run(&[s(&p("m.safetensors")), s(&p("raw.mcap")), "-o", &out]);
    assert!(e.contains("raw.mcap") && e.contains("dce collide"), "{e}");
    let e = run(&[
        s(&p("m.safetensors")),
        s(&p("a.mcap")),
        "-o",
        &out,
        "--resume",
        "--time-budget",
        "1s",
    ]);
    assert!(
        e.contains("--resume") && e.contains("out.finetune.checkpoint.safetensors"),
        "{e}"
    );
    let e = run(&[
        s(&p("m.safetensors")),
        s(&p("a.mcap")),
        "-o",
        &out,
        "--resume",
        "--time-budget",
        "0",
    ]);
    assert!(e.contains("no fine-tune to continue"), "{e}");
    // 20 frames hold about 4 calibration frames: alpha 1 % needs 99.
    let e = run(&[
        s(&p("m.safetensors")),
        s(&p("a.mcap")),
        "-o",
        &out,
        "--alpha",
        "0.01",
    ]);
    assert!(
        e.contains("too few for alpha 0.01") && e.contains("99"),
        "{e}"
    );
    let (code, _, e) = dce(&[
        "calibrate",
        "-q",
        s(&p("m.safetensors")),
        s(&p("a.mcap")),
        "-o",
        &out,
        "--alpha",
        "0.01",
    ]);
    assert_ne!(code, 0);
    assert!(
        e.contains("20 frame(s) are too few for alpha 0.01") && e.contains("99"),
        "{e}"
    );
    assert!(!p("out.safetensors").exists());
}
