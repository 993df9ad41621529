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
