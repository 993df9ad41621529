//! `dce encode`: latents and reconstructions added to a copy of the log.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use crate::support::*;
use candle_core::Device;
use dce::log::{FrameItem, Log, ReadOptions};
use dce::model::{io, Architecture, Model, ModelKind, ModelMeta, Network, Preset};
use dce::msg::{self, ImageFamily};
use dce::RangeLimits;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn write_model(path: &Path, kind: ModelKind, width: u32, height: u32, latent: usize) {
    let arch = Architecture::derive(height as usize, width as usize, latent).unwrap();
    let params = Network::init_params(&arch, 11, &Device::Cpu).unwrap();
    let meta = ModelMeta {
        kind,
        preset: Preset::Custom { width, height },
        latent,
        input_width: width,
        input_height: height,
        robot_radius_m: Some(0.2),
        collision_method: None,
        limits: RangeLimits::default(),
        training_data: "test".into(),
        dce_version: dce::VERSION.into(),
        logvar_bound: None,
        calibration: None,
        input_holes: dce::model::InputHoles::Fill,
        target_scale: 1.0,
    };
    io::write(path, &meta, &params, &BTreeMap::new()).unwrap();
}

/// Messages per topic of an MCAP file: (log time, bytes, schema name).
fn messages(path: &Path) -> HashMap<String, Vec<(u64, Vec<u8>, String)>> {
    let bytes = std::fs::read(path).unwrap();
    let mut out: HashMap<String, Vec<(u64, Vec<u8>, String)>> = HashMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let schema = m
            .channel
            .schema
            .as_ref()
            .map(|s| s.name.clone())
            .unwrap_or_default();
        out.entry(m.channel.topic.clone())
            .or_default()
            .push((m.log_time, m.data.to_vec(), schema));
    }
    out
}

#[test]
fn encode_adds_latents_and_reconstructions_at_the_frame_size() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.mcap");
    write_log(&input, 0, 4, 80, 60, true);
    let model_path = dir.path().join("m.safetensors");
    // The network reads 64x48: frames are resized to it and reconstructions back to 80x60.
    write_model(&model_path, ModelKind::Dce, 64, 48, 8);
    let output = dir.path().join("out.mcap");
    let (code, stdout, err) = dce(&[
        "encode",
        s(&input),
        s(&output),
        "--model",
        s(&model_path),
        "--json",
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let summary: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(summary["frames"], 4);
    assert_eq!(summary["messages_added"], 8);
    assert_eq!(summary["kind"], "dce");

    let model = Model::load(&model_path).unwrap();
    let log = Log::open(&input).unwrap();
    let frames: Vec<_> = log
        .frames(&ReadOptions::default())
        .unwrap()
        .map(|f| match f.unwrap() {
            FrameItem::Frame(f) => *f,
            other => panic!("{other:?}"),
        })
        .collect();
    let before = messages(&input);
    let after = messages(&output);
    for (topic, msgs) in &before {
        assert_eq!(&after[topic], msgs, "{topic} copied as it was");
    }
    let latents = &after["/cam/depth/latent"];
    let recons = &after["/cam/depth/collision_recon"];
    assert_eq!((latents.len(), recons.len()), (4, 4));
    assert_eq!(latents[0].2, "dce_msgs/msg/Latent");
    for (i, frame) in frames.iter().enumerate() {
        let want = model.encode_one(&frame.image).unwrap();
        let latent = msg::decode_latent(ImageFamily::Ros2Cdr, &latents[i].1).unwrap();
        assert_eq!(latents[i].0, frame.log_time_ns);
        assert_eq!(latent.header, frame.header);
        assert_eq!(latent.model_id, model.id());
        assert_eq!(latent.mean, want.mean);
        assert_eq!(latent.log_variance, want.log_variance);
        let image = msg::decode_image(ImageFamily::Ros2Cdr, &recons[i].1).unwrap();
        assert_eq!(
            (image.width, image.height, image.encoding.as_str()),
            (80, 60, "32FC1")
        );
        let metres: Vec<f32> = image
            .data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        assert_eq!(
            metres,
            dce::model::resize_nearest(&want.reconstruction_m, (64, 48), (80, 60))
        );
        assert!(metres.iter().all(|m| (0.0..=10.0).contains(m)));
    }
    assert!(temp_leftovers(dir.path()).is_empty());
}

#[test]
fn no_recon_writes_latents_only_and_a_vae_reconstructs_depth() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.mcap");
    write_log(&input, 0, 2, 64, 48, false);
    let dce_model = dir.path().join("dce.safetensors");
    write_model(&dce_model, ModelKind::Dce, 64, 48, 4);
    let out = dir.path().join("a.mcap");
    let (code, _, err) = dce(&[
        "encode",
        s(&input),
        s(&out),
        "--model",
        s(&dce_model),
        "--no-recon",
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let m = messages(&out);
    assert_eq!(m["/cam/depth/latent"].len(), 2);
    assert!(!m.contains_key("/cam/depth/collision_recon"));

    let vae_model = dir.path().join("vae.safetensors");
    write_model(&vae_model, ModelKind::Vae, 64, 48, 4);
    let out = dir.path().join("b.mcap");
    let (code, _, err) = dce(&[
        "encode",
        s(&input),
        s(&out),
        "--model",
        s(&vae_model),
        "--depth-topic",
        DEPTH,
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let m = messages(&out);
    assert_eq!(m["/cam/depth/depth_recon"].len(), 2);
    assert!(!m.contains_key("/cam/depth/collision_recon"));
}

#[test]
fn bad_models_and_mismatched_limits_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.mcap");
    write_log(&input, 0, 1, 64, 48, false);
    let out = dir.path().join("out.mcap");
    let bad = dir.path().join("bad.safetensors");
    std::fs::write(&bad, b"not a model at all, just text").unwrap();
    let (code, _, err) = dce(&["encode", s(&input), s(&out), "--model", s(&bad)]);
    assert_eq!(code, 1);
    assert!(
        err.contains("bad.safetensors") && err.contains("not a model file"),
        "{err}"
    );
    // A log handed over as the model.
    let (code, _, err) = dce(&["encode", s(&input), s(&out), "--model", s(&input)]);
    assert_eq!(code, 1);
    assert!(
        err.contains("in.mcap") && err.contains("not a model file"),
        "{err}"
    );

    let model = dir.path().join("m.safetensors");
    write_model(&model, ModelKind::Dce, 64, 48, 4);
    let (code, _, err) = dce(&[
        "encode",
        s(&input),
        s(&out),
        "--model",
        s(&model),
        "--max-range",
        "5",
    ]);
    assert_eq!(code, 1);
    assert!(
        err.contains("--max-range") && err.contains("model's"),
        "{err}"
    );
    assert!(!out.exists());
    assert!(temp_leftovers(dir.path()).is_empty());
}

/// A DCE encoding a log whose collision images were made for another robot says so.
#[test]
fn a_log_made_for_another_robot_gets_a_note() {
    let dir = tempfile::tempdir().unwrap();
    let collided = dir.path().join("c.mcap");
    let (code, _, err) = dce(&[
        "collide",
        "tests/fixtures/interop/ros2_32fc1.mcap",
        s(&collided),
        "--robot-radius",
        "0.3",
    ]);
    assert_eq!(code, 0, "{err}");
    let model = dir.path().join("m.safetensors");
    write_model(&model, ModelKind::Dce, 32, 32, 4);
    let (code, _, err) = dce(&[
        "encode",
        s(&collided),
        s(&dir.path().join("e.mcap")),
        "--model",
        s(&model),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("note:") && err.contains("robot radius 0.3 m") && err.contains("0.2 m"),
        "{err}"
    );
    // The same robot: no note.
    let same = dir.path().join("c2.mcap");
    let (code, _, err) = dce(&[
        "collide",
        "tests/fixtures/interop/ros2_32fc1.mcap",
        s(&same),
        "--robot-radius",
        "0.2",
    ]);
    assert_eq!(code, 0, "{err}");
    let (code, _, err) = dce(&[
        "encode",
        s(&same),
        s(&dir.path().join("e2.mcap")),
        "--model",
        s(&model),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(!err.contains("note:"), "{err}");
}

/// A raw synthetic log of `family` at the small preset's 240x135.
fn synth_raw(dir: &Path, name: &str, family: &str, seed: &str, frames: &str) -> std::path::PathBuf {
    let raw = dir.join(format!("{name}-raw.mcap"));
    let (code, _, err) = dce(&[
        "synth",
        s(&raw),
        "--frames",
        frames,
        "--width",
        "240",
        "--height",
        "135",
        "--seed",
        seed,
        "--family",
        family,
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    raw
}

/// [`synth_raw`] with its exact collision images.
fn synth_log(dir: &Path, name: &str, family: &str, seed: &str, frames: &str) -> std::path::PathBuf {
    let raw = synth_raw(dir, name, family, seed, frames);
    let out = dir.join(format!("{name}.mcap"));
    let (code, _, err) = dce(&["collide", s(&raw), s(&out), "--robot-radius", "0.2", "-q"]);
    assert_eq!(code, 0, "{err}");
    out
}

/// The yard-trained DCE of samples/ (a trained model: an untrained one's margins are the whole
/// range) calibrated at alpha 10 % on 64 indoor frames, as `DIR/cal.safetensors`; returns the
/// uncalibrated model's path. `promise` adds `dce calibrate` flags.
fn calibrated_on_indoor(dir: &Path, promise: &[&str]) -> std::path::PathBuf {
    let shipped =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("samples/dce-small-64-yard.safetensors");
    let cal = synth_log(dir, "cal", "indoor", "1", "64");
    let out = dir.join("cal.safetensors");
    let (code, _, err) = dce(&[
        "calibrate",
        s(&shipped),
        s(&cal),
        "-o",
        s(&out),
        "--alpha",
        "0.1",
        "-q",
    ]
    .into_iter()
    .chain(promise.iter().copied())
    .collect::<Vec<_>>());
    assert_eq!(code, 0, "{err}");
    shipped
}

#[test]
fn the_audit_flags_a_shifted_log_and_stays_quiet_on_an_exchangeable_one() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    // Audited on other indoor scenes and on a forest, where the yard model misses thin
    // branches (measured with these seeds: 7 % against alpha 10 %, and 23 %).
    calibrated_on_indoor(dir.path(), &[]);
    let same = synth_log(dir.path(), "same", "indoor", "2", "48");
    let shifted = synth_log(dir.path(), "shifted", "forest", "3", "48");
    let audit = |log: &Path, out: &str| {
        let (code, stdout, err) = dce(&[
            "encode",
            s(log),
            s(&p(out)),
            "--model",
            s(&p("cal.safetensors")),
            "--conservative",
            "--audit",
            "--json",
        ]);
        assert_eq!(code, 0, "{err}");
        let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
        (v["audit"].clone(), err)
    };
    let (quiet, said) = audit(&same, "same-enc.mcap");
    assert_eq!(quiet["verdict"]["verdict"], "holds", "{quiet}\n{said}");
    assert!(!said.contains("warning"), "{said}");
    assert_eq!(quiet["frames"], 48);
    let (loud, said) = audit(&shifted, "shifted-enc.mcap");
    assert_eq!(loud["verdict"]["verdict"], "exceeded", "{loud}\n{said}");
    assert!(
        loud["conservative_over_5cm"].as_f64().unwrap() > 0.1,
        "{loud}"
    );
    assert!(
        said.contains("warning") && said.contains("do not hold") && said.contains("dce calibrate"),
        "{said}"
    );
    assert!(said.contains("shifted.mcap"), "{said}");

    // One audit record per frame on <T>/audit, JSON with the frame's stamp.
    let msgs = messages(&p("shifted-enc.mcap"));
    let records = &msgs["/camera/depth/image_raw/audit"];
    assert_eq!(records.len(), 48);
    assert_eq!(records[0].2, "dce.CollisionAudit");
    let first: serde_json::Value = serde_json::from_slice(&records[0].1).unwrap();
    for key in [
        "timestamp",
        "frame_id",
        "model_id",
        "reconstruction",
        "conservative",
        "band_edges_m",
    ] {
        assert!(first.get(key).is_some(), "{key} missing: {first}");
    }
    assert!((first["alpha"].as_f64().unwrap() - 0.1).abs() < 1e-12);
    // The per-frame rates are the summary's: their mean is the conservative over-claim.
    let mean = records
        .iter()
        .map(|r| {
            serde_json::from_slice::<serde_json::Value>(&r.1).unwrap()["conservative"]["over_5cm"]
                .as_f64()
                .unwrap()
        })
        .sum::<f64>()
        / 48.0;
    assert!((mean - loud["conservative_over_5cm"].as_f64().unwrap()).abs() < 1e-9);

    // A VAE cannot be audited against collision images; without margins nothing is promised.
    write_model(&p("m.safetensors"), ModelKind::Dce, 64, 48, 8);
    write_model(&p("vae.safetensors"), ModelKind::Vae, 64, 48, 8);
    let (code, _, err) = dce(&[
        "encode",
        s(&same),
        s(&p("v.mcap")),
        "--model",
        s(&p("vae.safetensors")),
        "--audit",
    ]);
    assert_ne!(code, 0);
    assert!(err.contains("--audit") && err.contains("vae"), "{err}");
    let (code, stdout, err) = dce(&[
        "encode",
        s(&same),
        s(&p("r.mcap")),
        "--model",
        s(&p("m.safetensors")),
        "--audit",
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["audit"]["verdict"]["verdict"], "no_promise");
    assert!(v["audit"]["reconstruction_over_5cm"].as_f64().is_some());
}

/// One log of `parts` in turn, each later part's times shifted to follow the one before.
fn concatenate(out: &Path, parts: &[&Path]) {
    let file = std::io::BufWriter::new(std::fs::File::create(out).unwrap());
    let mut w = mcap::WriteOptions::new()
        .profile("ros2")
        .create(file)
        .unwrap();
    let mut end = 0u64;
    for part in parts {
        let bytes = std::fs::read(part).unwrap();
        let msgs: Vec<mcap::Message> = mcap::MessageStream::new(&bytes)
            .unwrap()
            .map(|m| m.unwrap())
            .collect();
        let first = msgs.iter().map(|m| m.log_time).min().unwrap();
        let shift = if end == 0 {
            0
        } else {
            end + 100_000_000 - first
        };
        for m in &msgs {
            let shifted = mcap::Message {
                log_time: m.log_time + shift,
                publish_time: m.publish_time + shift,
                ..m.clone()
            };
            end = end.max(shifted.log_time);
            w.write(&shifted).unwrap();
        }
    }
    w.finish().unwrap();
}

#[test]
fn the_online_margin_keeps_the_long_run_rate_near_alpha_when_the_scenes_change() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    // The log flies 48 indoor frames, then 48 in a forest; the margins keep the default promise.
    let shipped = calibrated_on_indoor(dir.path(), &[]);
    let a = synth_raw(dir.path(), "a", "indoor", "2", "48");
    let b = synth_raw(dir.path(), "b", "forest", "3", "48");
    concatenate(&p("changing-raw.mcap"), &[&a, &b]);
    let (code, _, err) = dce(&[
        "collide",
        s(&p("changing-raw.mcap")),
        s(&p("changing.mcap")),
        "--robot-radius",
        "0.2",
        "-q",
    ]);
    assert_eq!(code, 0, "{err}");
    let (input, output, model) = (p("changing.mcap"), p("out.mcap"), p("cal.safetensors"));
    let run = |extra: &[&str]| {
        let mut args = vec![
            "encode",
            s(&input),
            s(&output),
            "--model",
            s(&model),
            "--conservative",
            "--audit",
            "--json",
            "-q",
        ];
        args.extend(extra);
        let (code, stdout, err) = dce(&args);
        assert_eq!(code, 0, "{err}");
        serde_json::from_str::<serde_json::Value>(&stdout).unwrap()
    };
    // Measured with these seeds (alpha 10 %): 17.3 % with the fixed margins; online at 1, 2, 3,
    // 5, 8 m per unit: 11.2, 10.7, 10.5, 10.3, 10.2 %.
    let fixed = run(&[]);
    let fixed_rate = fixed["audit"]["conservative_over_5cm"].as_f64().unwrap();
    assert!(fixed_rate > 0.12, "{}", fixed["audit"]);
    let online = run(&["--adaptive"]);
    let rate = online["audit"]["conservative_over_5cm"].as_f64().unwrap();
    assert!(
        (rate - 0.1).abs() <= 0.01,
        "long-run {rate}: {}",
        online["online_margin"]
    );
    assert_eq!(online["online_margin"]["updates"], 96);
    // Every record says the offset its frame used; the first frame uses none.
    let msgs = messages(&p("out.mcap"));
    let offsets: Vec<f64> = msgs["/camera/depth/image_raw/audit"]
        .iter()
        .map(|r| {
            serde_json::from_slice::<serde_json::Value>(&r.1).unwrap()["margin_offset_m"]
                .as_f64()
                .unwrap()
        })
        .collect();
    assert_eq!(offsets.len(), 96);
    assert_eq!(offsets[0], 0.0);
    // It moves after every frame (by rate x (over-claim - alpha), never exactly 0 here) and
    // so follows the shift at once: it ends above where it stood in the indoor half.
    assert!(offsets.windows(2).all(|w| w[0] != w[1]), "{offsets:?}");
    assert!(offsets[95] > offsets[47], "{offsets:?}");
    // The same run again gives the same bytes (updates in log order, not in finishing order).
    let first = std::fs::read(p("out.mcap")).unwrap();
    run(&["--adaptive"]);
    assert_eq!(first, std::fs::read(p("out.mcap")).unwrap());
    // --adaptive needs margins to adapt.
    let (code, _, err) = dce(&[
        "encode",
        s(&p("changing.mcap")),
        s(&p("x.mcap")),
        "--model",
        s(&shipped),
        "--adaptive",
    ]);
    assert_eq!(code, 2, "{err}");
}
