//! `dce::Encoder`, the library API: the same latents and images as `dce encode`, and clear
//! errors for what it cannot do.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::support::*;
use candle_core::Device;
use dce::log::{FrameItem, Log, ReadOptions};
use dce::model::{io, Architecture, ModelKind, ModelMeta, Network, Preset};
use dce::{DepthImage, Encoder, RangeLimits};

fn sample(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("samples")
        .join(name)
}

fn frames(path: &Path, topics: Option<&[String]>) -> Vec<DepthImage> {
    let log = Log::open(path).unwrap();
    // No minimum range: conservative values below the 0.2 m default would read back as invalid.
    let opts = ReadOptions {
        limits: RangeLimits {
            min_m: 0.0,
            max_m: 10.0,
        },
        ..ReadOptions::default()
    };
    let items = match topics {
        None => log.frames(&opts).unwrap(),
        Some(t) => log.image_frames(t, &opts).unwrap(),
    };
    items
        .map(|i| match i.unwrap() {
            FrameItem::Frame(f) => f.image,
            FrameItem::Skipped { reason, .. } => panic!("{reason}"),
        })
        .collect()
}

#[test]
fn the_encoder_gives_what_dce_encode_writes() {
    let dir = tempfile::tempdir().unwrap();
    let (model, log) = (sample("dce-small-64.safetensors"), sample("synth-4.mcap"));
    let out = dir.path().join("encoded.mcap");
    let (code, _, err) = dce(&[
        "--quiet",
        "encode",
        log.to_str().unwrap(),
        out.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
        "--conservative",
    ]);
    assert_eq!(code, 0, "{err}");
    let topic = "/camera/depth/image_raw";
    let written = |suffix: &str| frames(&out, Some(&[format!("{topic}/{suffix}")]));
    let (recon, conservative) = (
        written("collision_recon"),
        written("collision_conservative"),
    );

    let encoder = Encoder::load(&model).unwrap();
    assert_eq!(encoder.latent_size(), 64);
    assert_eq!(encoder.robot().half_size_m(), 0.2);
    let log_reader = Log::open(&log).unwrap();
    let mut n = 0;
    for item in log_reader.frames(&ReadOptions::default()).unwrap() {
        let FrameItem::Frame(frame) = item.unwrap() else {
            panic!("skipped frame")
        };
        let (w, h) = (frame.image.width, frame.image.height);
        let latent = encoder.encode(&frame.image).unwrap();
        assert_eq!(latent.model_id, encoder.model_id());
        let decoded = encoder.decode(&latent, w, h).unwrap();
        let safe = encoder.conservative(&latent, w, h).unwrap();
        // dce encode writes 32FC1 metres: the same numbers, bit for bit, except that it writes 0
        // where the frame's own pixel is invalid (a latent alone does not know where).
        let differ = |mine: &[f32], written: &[f32]| {
            (0..mine.len())
                .filter(|&i| {
                    let invalid = frame.image.depth_m[i] == 0.0;
                    if invalid {
                        written[i] != 0.0
                    } else {
                        mine[i] != written[i]
                    }
                })
                .count()
        };
        assert_eq!(differ(&decoded.depth_m, &recon[n].depth_m), 0, "frame {n}");
        assert_eq!(
            differ(&safe.depth_m, &conservative[n].depth_m),
            0,
            "frame {n}"
        );
        assert!(safe
            .depth_m
            .iter()
            .zip(&decoded.depth_m)
            .all(|(s, d)| s <= d));
        let truth = encoder
            .exact_collision(&frame.image, &frame.intrinsics)
            .unwrap();
        assert_eq!(
            truth,
            dce::collision::collision_image(
                &frame.image,
                &frame.intrinsics,
                &encoder.robot(),
                dce::collision::CollisionMethod::Exact,
                RangeLimits::default(),
            )
        );
        n += 1;
    }
    assert_eq!(n, 4);
}

#[test]
fn what_the_encoder_cannot_do_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, kind: ModelKind, seed: u64| -> PathBuf {
        let arch = Architecture::derive(60, 80, 8).unwrap();
        let params = Network::init_params(&arch, seed, &Device::Cpu).unwrap();
        let meta = ModelMeta {
            kind,
            preset: Preset::Custom {
                width: 80,
                height: 60,
            },
            latent: 8,
            input_width: 80,
            input_height: 60,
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
        let path = dir.path().join(name);
        io::write(&path, &meta, &params, &BTreeMap::new()).unwrap();
        path
    };
    let vae = write("vae.safetensors", ModelKind::Vae, 1);
    let e = Encoder::load(&vae).unwrap_err().to_string();
    assert!(
        e.contains("vae.safetensors") && e.contains("needs a dce model"),
        "{e}"
    );

    let (a, b) = (
        Encoder::load(write("a.safetensors", ModelKind::Dce, 1)).unwrap(),
        Encoder::load(write("b.safetensors", ModelKind::Dce, 2)).unwrap(),
    );
    let depth = formula_depth(160, 120, 0);
    let latent = a.encode(&depth).unwrap();
    assert_eq!(
        a.decode(&latent, 160, 120).unwrap().depth_m.len(),
        160 * 120
    );
    let e = b.decode(&latent, 160, 120).unwrap_err().to_string();
    assert!(
        e.contains(a.model_id()) && e.contains("only decode with the model"),
        "{e}"
    );
    let e = a.conservative(&latent, 160, 120).unwrap_err().to_string();
    assert!(
        e.contains("no free-space margins") && e.contains("dce calibrate"),
        "{e}"
    );
    let wrong = dce::Intrinsics {
        width: 80,
        height: 60,
        fx: 50.0,
        fy: 50.0,
        cx: 40.0,
        cy: 30.0,
    };
    let e = a.exact_collision(&depth, &wrong).unwrap_err().to_string();
    assert!(e.contains("80x60") && e.contains("160x120"), "{e}");
}
