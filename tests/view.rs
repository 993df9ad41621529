//! `dce view --save`: the binary records small logs to .rrd files, read back with the rerun
//! crate's own decoder (`ChunkStore::from_rrd_reader`): entity paths, archetypes, image sizes,
//! pixel values, timelines and the blueprint.
#![cfg(feature = "rerun")]

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Command;

use dce::collision::{collision_image, CollisionMethod, RobotShape};
use dce::log::{FrameItem, Log, ReadOptions};
use rerun::components::{ImageBuffer, ImageFormat};
use rerun::{ChunkStore, ChunkStoreConfig};

const FIXTURE: &str = "tests/fixtures/interop/ros2_32fc1.mcap";
const TOPIC: &str = "/camera/depth/image_rect_raw";
const TOPIC_BE: &str = "/camera_be/depth/image_rect_raw";

fn dce(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_dce"))
        .args(args)
        .output()
        .expect("running dce")
}

fn ok(args: &[&str]) {
    let o = dce(args);
    assert!(
        o.status.success(),
        "dce {args:?} failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// What one entity holds, gathered over every chunk of the recording store.
#[derive(Debug, Default)]
struct Entity {
    /// (archetype, component) pairs, e.g. ("rerun.archetypes.DepthImage", "DepthImage:buffer").
    components: BTreeSet<(String, String)>,
    /// Timeline name to every time logged on it.
    times: BTreeMap<String, BTreeSet<i64>>,
    /// (width, height) of every image format logged.
    sizes: BTreeSet<(u32, u32)>,
    /// The first image buffer logged at the smallest frame (bytes).
    buffers: BTreeMap<i64, Vec<u8>>,
    /// Scalars by frame (by step for `dce train`'s).
    scalars: BTreeMap<i64, f64>,
}

struct Recording {
    entities: BTreeMap<String, Entity>,
    blueprints: usize,
}

fn read_rrd(path: &Path) -> Recording {
    let mut file = std::fs::File::open(path).unwrap();
    let stores = ChunkStore::from_rrd_reader(&ChunkStoreConfig::default(), &mut file)
        .expect("decoding the .rrd");
    let mut entities: BTreeMap<String, Entity> = BTreeMap::new();
    let mut blueprints = 0;
    let mut recordings = 0;
    for (id, store) in &stores {
        if id.is_blueprint() {
            blueprints += 1;
            continue;
        }
        recordings += 1;
        for chunk in store.iter_physical_chunks() {
            let e = entities.entry(chunk.entity_path().to_string()).or_default();
            // Buffers and scalars are keyed by frame, or by step for `dce train`'s entities.
            let timeline = |name: &str| {
                chunk
                    .timelines()
                    .iter()
                    .find(|(n, _)| n.as_str() == name)
                    .map(|(_, t)| t.times_raw().to_vec())
            };
            let frames: Vec<i64> = timeline("frame")
                .or_else(|| timeline("step"))
                .unwrap_or_default();
            for (name, column) in chunk.timelines() {
                e.times
                    .entry(name.as_str().to_string())
                    .or_default()
                    .extend(column.times_raw().iter().copied());
            }
            for d in chunk.component_descriptors() {
                let archetype = d
                    .archetype
                    .map(|a| a.as_str().to_string())
                    .unwrap_or_default();
                e.components
                    .insert((archetype, d.component.as_str().to_string()));
                let c = d.component.as_str();
                if c.ends_with(":format") {
                    for batch in chunk.iter_component::<ImageFormat>(d.component) {
                        for f in batch.as_slice() {
                            e.sizes.insert((f.width, f.height));
                        }
                    }
                }
                if c.ends_with(":buffer") {
                    for (i, batch) in chunk.iter_component::<ImageBuffer>(d.component).enumerate() {
                        if let (Some(b), Some(frame)) = (batch.as_slice().first(), frames.get(i)) {
                            e.buffers.entry(*frame).or_insert_with(|| b.0 .0.to_vec());
                        }
                    }
                }
                if c == "Scalars:scalars" {
                    for (i, batch) in chunk
                        .iter_component::<rerun::components::Scalar>(d.component)
                        .enumerate()
                    {
                        if let (Some(s), Some(frame)) = (batch.as_slice().first(), frames.get(i)) {
                            e.scalars.insert(*frame, s.0 .0);
                        }
                    }
                }
            }
        }
    }
    assert_eq!(recordings, 1, "one recording store");
    Recording {
        entities,
        blueprints,
    }
}

fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

fn has(e: &Entity, archetype: &str, component: &str) -> bool {
    e.components.contains(&(
        format!("rerun.archetypes.{archetype}"),
        component.to_string(),
    ))
}

#[test]
fn records_truth_from_the_log_and_baselines() {
    let dir = tempfile::tempdir().unwrap();
    let collided = dir.path().join("c.mcap");
    let rrd = dir.path().join("out/view.rrd");
    std::fs::create_dir_all(rrd.parent().unwrap()).unwrap();
    ok(&[
        "collide",
        FIXTURE,
        collided.to_str().unwrap(),
        "--robot-radius",
        "0.2",
    ]);
    ok(&[
        "view",
        collided.to_str().unwrap(),
        "--save",
        rrd.to_str().unwrap(),
        "--latent",
        "8",
    ]);
    // Atomic: only the finished file is left in its folder.
    let left: Vec<_> = std::fs::read_dir(rrd.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(left, vec![std::ffi::OsString::from("view.rrd")]);

    let rec = read_rrd(&rrd);
    assert_eq!(
        rec.blueprints, 1,
        "the blueprint travels with the recording"
    );
    for topic in [TOPIC, TOPIC_BE] {
        let e = |rel: &str| {
            rec.entities
                .get(&format!("{topic}/{rel}"))
                .unwrap_or_else(|| panic!("no entity {topic}/{rel}: {:?}", rec.entities.keys()))
        };
        assert!(has(e("camera"), "Pinhole", "Pinhole:image_from_camera"));
        assert!(has(e("camera"), "Pinhole", "Pinhole:resolution"));
        for image in [
            "depth",
            "collision",
            "fft",
            "fft/collision",
            "wavelet",
            "wavelet/collision",
        ] {
            let x = e(&format!("camera/{image}"));
            assert!(
                has(x, "DepthImage", "DepthImage:buffer"),
                "{topic}/camera/{image}: {:?}",
                x.components
            );
            assert!(has(x, "DepthImage", "DepthImage:meter"));
            assert_eq!(x.sizes, BTreeSet::from([(8, 6)]), "{image}");
            assert_eq!(x.times["frame"], BTreeSet::from([0, 1, 2]), "{image}");
            assert_eq!(
                x.times["message_log_time"],
                BTreeSet::from([1_000_000_000, 1_100_000_000, 1_200_000_000])
            );
        }
        for image in ["fft", "fft/collision", "wavelet", "wavelet/collision"] {
            let x = e(&format!("camera/error/{image}"));
            assert!(
                has(x, "Image", "Image:buffer"),
                "{image}: {:?}",
                x.components
            );
            assert_eq!(x.sizes, BTreeSet::from([(8, 6)]));
            assert_eq!(x.buffers[&0].len(), 8 * 6 * 3, "RGB");
            for metric in ["mse_255", "mae_m", "over_claim"] {
                let s = e(&format!("metrics/{image}/{metric}"));
                assert!(has(s, "Scalars", "Scalars:scalars"));
                assert_eq!(s.scalars.len(), 3, "{image}/{metric}: one value per frame");
                assert!(s.scalars.values().all(|v| v.is_finite() && *v >= 0.0));
            }
        }
        assert!(has(e("points"), "Points3D", "Points3D:positions"));
        assert!(
            has(
                &rec.entities[topic],
                "ViewCoordinates",
                "ViewCoordinates:xyz"
            ),
            "{:?}",
            rec.entities[topic].components
        );
        assert!(
            rec.entities.keys().all(|k| !k.contains("latent")),
            "no model, no latent"
        );
    }

    // Pixels: the depth as dce reads it (no return at max range) and the log's collision image.
    let log = Log::open(Path::new(FIXTURE)).unwrap();
    let opts = ReadOptions {
        depth_topics: vec![TOPIC.to_string()],
        ..Default::default()
    };
    let first = log.frames(&opts).unwrap().find_map(|i| match i.unwrap() {
        FrameItem::Frame(f) => Some(f),
        _ => None,
    });
    let f = first.expect("a frame");
    let depth = f32s(&rec.entities[&format!("{TOPIC}/camera/depth")].buffers[&0]);
    assert_eq!(depth, dce::baselines::baseline_input(&f.image, 10.0));
    let robot = RobotShape::cube(0.2).unwrap();
    let truth = collision_image(
        &f.image,
        &f.intrinsics,
        &robot,
        CollisionMethod::Exact,
        Default::default(),
    )
    .depth_m;
    let logged = f32s(&rec.entities[&format!("{TOPIC}/camera/collision")].buffers[&0]);
    assert_eq!(logged, truth);
    // The FFT's MSE scalar is that of the logged reconstruction against the depth.
    let fft = f32s(&rec.entities[&format!("{TOPIC}/camera/fft")].buffers[&0]);
    let mut sums = dce::metrics::ErrorSums::new(10.0);
    sums.add_image(&fft, &depth).unwrap();
    let mse = rec.entities[&format!("{TOPIC}/metrics/fft/mse_255")].scalars[&0];
    assert!((mse - sums.summary().mse_255.unwrap()).abs() < 1e-9 * mse.max(1.0));
}

#[test]
fn computes_truth_with_robot_radius_and_limits_frames() {
    let dir = tempfile::tempdir().unwrap();
    let rrd = dir.path().join("r.rrd");
    ok(&[
        "view",
        FIXTURE,
        "--save",
        rrd.to_str().unwrap(),
        "--robot-radius",
        "0.3",
        "--baselines",
        "fft",
        "--latent",
        "4",
        "--max-frames",
        "2",
        "--depth-topic",
        TOPIC,
    ]);
    let rec = read_rrd(&rrd);
    let collision = &rec.entities[&format!("{TOPIC}/camera/collision")];
    assert_eq!(collision.times["frame"], BTreeSet::from([0, 1]));
    assert!(
        !rec.entities.keys().any(|k| k.starts_with(TOPIC_BE)),
        "only the selected topic"
    );
    assert!(
        !rec.entities.keys().any(|k| k.contains("wavelet")),
        "only the fft baseline"
    );
    let log = Log::open(Path::new(FIXTURE)).unwrap();
    let opts = ReadOptions {
        depth_topics: vec![TOPIC.to_string()],
        ..Default::default()
    };
    let f = match log.frames(&opts).unwrap().next().unwrap().unwrap() {
        FrameItem::Frame(f) => f,
        other => panic!("{other:?}"),
    };
    let robot = RobotShape::cube(0.3).unwrap();
    let truth = collision_image(
        &f.image,
        &f.intrinsics,
        &robot,
        CollisionMethod::Exact,
        Default::default(),
    )
    .depth_m;
    assert_eq!(f32s(&collision.buffers[&0]), truth);
}

#[test]
fn sinks_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    let rrd = dir.path().join("x.rrd");
    // No sink, or two: usage errors.
    assert_eq!(dce(&["view", FIXTURE]).status.code(), Some(2));
    assert_eq!(
        dce(&["view", FIXTURE, "--save", rrd.to_str().unwrap(), "--spawn"])
            .status
            .code(),
        Some(2)
    );
    // Never the input.
    let o = dce(&["view", FIXTURE, "--save", FIXTURE]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("input"));
    // A missing log names it and leaves no file.
    let o = dce(&[
        "view",
        "/nonexistent/x.mcap",
        "--save",
        rrd.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent/x.mcap"));
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        0,
        "no partial or temporary file"
    );
    // --spawn without the viewer on PATH: says how to install it.
    let o = Command::new(env!("CARGO_BIN_EXE_dce"))
        .args(["view", FIXTURE, "--spawn"])
        .env("PATH", dir.path())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("pip install rerun-sdk==0.36.3"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// A DCE and a VAE with random weights (80x60 input, latent 16) written as model files.
fn tiny_models(dir: &Path) -> (std::path::PathBuf, std::path::PathBuf) {
    use candle_core::Device;
    use dce::model::{io, Architecture, ModelKind, ModelMeta, Network, Preset};
    let arch = Architecture::derive(60, 80, 16).unwrap();
    let mut paths = Vec::new();
    for (kind, seed) in [(ModelKind::Dce, 3), (ModelKind::Vae, 4)] {
        let params = Network::init_params(&arch, seed, &Device::Cpu).unwrap();
        let meta = ModelMeta {
            kind,
            preset: Preset::Custom {
                width: 80,
                height: 60,
            },
            latent: 16,
            input_width: 80,
            input_height: 60,
            robot_radius_m: Some(0.2),
            collision_method: None,
            limits: dce::RangeLimits::default(),
            training_data: "test".into(),
            dce_version: dce::VERSION.into(),
            logvar_bound: None,
            calibration: None,
            input_holes: dce::model::InputHoles::Fill,
            target_scale: 1.0,
        };
        let path = dir.join(format!("{}.safetensors", kind.name()));
        io::write(&path, &meta, &params, &BTreeMap::new()).unwrap();
        paths.push(path);
    }
    (paths[0].clone(), paths[1].clone())
}

#[test]
fn records_models_and_their_latents() {
    let dir = tempfile::tempdir().unwrap();
    let (dce_path, vae_path) = tiny_models(dir.path());
    let rrd = dir.path().join("m.rrd");
    ok(&[
        "view",
        FIXTURE,
        "--save",
        rrd.to_str().unwrap(),
        "--model",
        dce_path.to_str().unwrap(),
        "--vae",
        vae_path.to_str().unwrap(),
        "--baselines",
        "none",
        "--depth-topic",
        TOPIC,
    ]);
    let rec = read_rrd(&rrd);
    let e = |rel: &str| {
        rec.entities
            .get(&format!("{TOPIC}/{rel}"))
            .unwrap_or_else(|| panic!("no {rel}: {:?}", rec.entities.keys()))
    };
    for image in ["dce", "vae/recon", "vae/collision"] {
        let x = e(&format!("camera/{image}"));
        assert!(has(x, "DepthImage", "DepthImage:buffer"));
        assert_eq!(
            x.sizes,
            BTreeSet::from([(8, 6)]),
            "reconstructions come back at the frame's size"
        );
        assert!(has(
            e(&format!("camera/error/{image}")),
            "Image",
            "Image:buffer"
        ));
        assert_eq!(e(&format!("metrics/{image}/mae_m")).scalars.len(), 3);
    }
    for name in ["dce", "vae"] {
        assert!(
            has(e(&format!("latent/{name}")), "BarChart", "BarChart:values"),
            "{name}"
        );
        assert_eq!(
            e(&format!("latent/{name}")).times["frame"],
            BTreeSet::from([0, 1, 2])
        );
    }
    // The DCE image is the model's reconstruction, resized back (nearest) to 8x6.
    let log = Log::open(Path::new(FIXTURE)).unwrap();
    let opts = ReadOptions {
        depth_topics: vec![TOPIC.to_string()],
        ..Default::default()
    };
    let f = match log.frames(&opts).unwrap().next().unwrap().unwrap() {
        FrameItem::Frame(f) => f,
        other => panic!("{other:?}"),
    };
    let model = dce::model::Model::load(&dce_path).unwrap();
    let recon = model
        .reconstruct(std::slice::from_ref(&f.image))
        .unwrap()
        .remove(0);
    let want = dce::model::resize_nearest(&recon, model.input_size(), (8, 6));
    let got = f32s(&e("camera/dce").buffers[&0]);
    assert_eq!(got.len(), want.len());
    assert!(
        got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-5),
        "{got:?} vs {want:?}"
    );
    assert!(
        !rec.entities
            .keys()
            .any(|k| k.contains("fft") || k.contains("wavelet")),
        "--baselines none"
    );
}

/// `dce collide --rerun-save`: the depth and the collision image it writes, per frame, on the
/// entities and timelines of `dce view`.
#[test]
fn collide_streams_depth_and_collision_as_it_goes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("c.mcap");
    let rrd = dir.path().join("c.rrd");
    ok(&[
        "collide",
        FIXTURE,
        out.to_str().unwrap(),
        "--robot-radius",
        "0.2",
        "--rerun-save",
        rrd.to_str().unwrap(),
    ]);
    let rec = read_rrd(&rrd);
    assert_eq!(rec.blueprints, 1);
    for topic in [TOPIC, TOPIC_BE] {
        let e = |rel: &str| {
            rec.entities
                .get(&format!("{topic}/{rel}"))
                .unwrap_or_else(|| panic!("no {topic}/{rel}: {:?}", rec.entities.keys()))
        };
        assert!(has(e("camera"), "Pinhole", "Pinhole:image_from_camera"));
        for image in ["depth", "collision"] {
            let x = e(&format!("camera/{image}"));
            assert!(has(x, "DepthImage", "DepthImage:buffer"), "{image}");
            assert_eq!(x.sizes, BTreeSet::from([(8, 6)]));
            assert_eq!(x.times["frame"], BTreeSet::from([0, 1, 2]));
            assert_eq!(
                x.times["message_log_time"],
                BTreeSet::from([1_000_000_000, 1_100_000_000, 1_200_000_000])
            );
        }
        assert!(has(e("points"), "Points3D", "Points3D:positions"));
    }
    assert!(
        rec.entities
            .keys()
            .all(|k| !k.contains("latent") && !k.contains("error")),
        "collide has no reconstruction: {:?}",
        rec.entities.keys()
    );
    // The streamed collision image is the one written to the output log.
    let log = Log::open(&out).unwrap();
    let truth = log
        .image_frames(&[format!("{TOPIC}/collision")], &ReadOptions::default())
        .unwrap()
        .find_map(|i| match i.unwrap() {
            FrameItem::Frame(f) => Some(f),
            _ => None,
        })
        .unwrap();
    let logged = f32s(&rec.entities[&format!("{TOPIC}/camera/collision")].buffers[&0]);
    assert_eq!(logged, dce::baselines::baseline_input(&truth.image, 10.0));
}

/// `dce encode --rerun-save`: the reconstruction (as `dce view` names it) and the latent.
#[test]
fn encode_streams_reconstruction_and_latent() {
    let dir = tempfile::tempdir().unwrap();
    let (dce_path, vae_path) = tiny_models(dir.path());
    let out = dir.path().join("e.mcap");
    let rrd = dir.path().join("e.rrd");
    ok(&[
        "encode",
        FIXTURE,
        out.to_str().unwrap(),
        "--model",
        dce_path.to_str().unwrap(),
        "--depth-topic",
        TOPIC,
        "--rerun-save",
        rrd.to_str().unwrap(),
    ]);
    let rec = read_rrd(&rrd);
    let e = |rel: &str| {
        rec.entities
            .get(&format!("{TOPIC}/{rel}"))
            .unwrap_or_else(|| panic!("no {rel}: {:?}", rec.entities.keys()))
    };
    let recon = e("camera/dce");
    assert!(has(recon, "DepthImage", "DepthImage:buffer"));
    assert_eq!(recon.sizes, BTreeSet::from([(8, 6)]));
    assert_eq!(recon.times["frame"], BTreeSet::from([0, 1, 2]));
    assert_eq!(
        recon.times["message_log_time"],
        BTreeSet::from([1_000_000_000, 1_100_000_000, 1_200_000_000])
    );
    let latent = e("latent/dce");
    assert!(has(latent, "BarChart", "BarChart:values"));
    assert_eq!(latent.times["frame"], BTreeSet::from([0, 1, 2]));
    assert!(has(e("camera/depth"), "DepthImage", "DepthImage:buffer"));
    assert!(
        !rec.entities.keys().any(|k| k.starts_with(TOPIC_BE)),
        "only --depth-topic"
    );
    // What is streamed is what is written: the first collision_recon of the output log.
    let log = Log::open(&out).unwrap();
    let written = log
        .image_frames(
            &[format!("{TOPIC}/collision_recon")],
            &ReadOptions::default(),
        )
        .unwrap()
        .find_map(|i| match i.unwrap() {
            FrameItem::Frame(f) => Some(f),
            _ => None,
        })
        .unwrap();
    let got = f32s(&recon.buffers[&0]);
    let want = dce::baselines::baseline_input(&written.image, 10.0);
    assert_eq!(got.len(), want.len());
    assert!(
        got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-5),
        "{got:?} vs {want:?}"
    );

    // A VAE's reconstruction is `vae/recon`, scored against the depth; --no-recon: latent only.
    let rrd2 = dir.path().join("v.rrd");
    ok(&[
        "encode",
        FIXTURE,
        dir.path().join("v.mcap").to_str().unwrap(),
        "--model",
        vae_path.to_str().unwrap(),
        "--rerun-save",
        rrd2.to_str().unwrap(),
    ]);
    let rec = read_rrd(&rrd2);
    for topic in [TOPIC, TOPIC_BE] {
        assert!(rec
            .entities
            .contains_key(&format!("{topic}/camera/vae/recon")));
        assert!(rec.entities.contains_key(&format!("{topic}/latent/vae")));
        assert_eq!(
            rec.entities[&format!("{topic}/metrics/vae/recon/mae_m")]
                .scalars
                .len(),
            3
        );
    }
    let rrd3 = dir.path().join("n.rrd");
    ok(&[
        "encode",
        FIXTURE,
        dir.path().join("n.mcap").to_str().unwrap(),
        "--model",
        dce_path.to_str().unwrap(),
        "--no-recon",
        "--rerun-save",
        rrd3.to_str().unwrap(),
    ]);
    let rec = read_rrd(&rrd3);
    assert!(rec.entities.contains_key(&format!("{TOPIC}/latent/dce")));
    assert!(!rec.entities.contains_key(&format!("{TOPIC}/camera/dce")));

    // The input is never the recording.
    let o = dce(&[
        "encode",
        FIXTURE,
        dir.path().join("x.mcap").to_str().unwrap(),
        "--model",
        dce_path.to_str().unwrap(),
        "--rerun-save",
        FIXTURE,
    ]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("input"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// `dce train --rerun-save`: loss curves per step (total, reconstruction, KL, learning rate) and
/// the test loss per epoch on the `step` timeline, the values of `--metrics`; a sample
/// reconstruction after the first step and every `--rerun-every` steps.
#[test]
fn train_streams_loss_curves_and_samples() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("t.mcap");
    crate::support::write_log(&log, 0, 6, 64, 48, true);
    let rrd = dir.path().join("t.rrd");
    let metrics = dir.path().join("m.jsonl");
    ok(&[
        "train",
        log.to_str().unwrap(),
        "--out",
        dir.path().join("m.safetensors").to_str().unwrap(),
        "--preset",
        "64x48",
        "--latent",
        "4",
        "--batch",
        "2",
        "--epochs",
        "2",
        "--test-fraction",
        "0.3",
        "--metrics",
        metrics.to_str().unwrap(),
        "--rerun-save",
        rrd.to_str().unwrap(),
        "--rerun-every",
        "2",
        "--recipe",
        "authors",
    ]);
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&metrics)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let steps: Vec<&serde_json::Value> = lines.iter().filter(|l| l.get("loss").is_some()).collect();
    let epochs: Vec<&serde_json::Value> = lines
        .iter()
        .filter(|l| l.get("test_loss").is_some())
        .collect();
    assert!(steps.len() >= 2, "{lines:?}");
    let rec = read_rrd(&rrd);
    assert_eq!(rec.blueprints, 1);
    let e = |path: &str| {
        rec.entities
            .get(path)
            .unwrap_or_else(|| panic!("no {path}: {:?}", rec.entities.keys()))
    };
    for (entity, key) in [
        ("/train/loss/total", "loss"),
        ("/train/loss/reconstruction", "reconstruction"),
        ("/train/loss/kl", "kl"),
    ] {
        let x = e(entity);
        assert!(has(x, "Scalars", "Scalars:scalars"), "{entity}");
        let want: BTreeMap<i64, f64> = steps
            .iter()
            .map(|l| (l["step"].as_i64().unwrap(), l[key].as_f64().unwrap()))
            .collect();
        assert_eq!(
            x.scalars.keys().collect::<Vec<_>>(),
            want.keys().collect::<Vec<_>>()
        );
        for (step, v) in &want {
            assert!(
                (x.scalars[step] - v).abs() <= 1e-9 * v.abs().max(1.0),
                "{entity} {step}"
            );
        }
        assert!(
            !x.times.contains_key("frame"),
            "train logs on the step timeline"
        );
    }
    let lr = e("/train/learning_rate");
    assert_eq!(lr.scalars.len(), steps.len());
    assert!(lr.scalars.values().all(|v| (*v - 1e-4).abs() < 1e-12));
    let test = e("/train/test_loss/total");
    let want: Vec<(i64, f64)> = epochs
        .iter()
        .filter_map(|l| Some((l["step"].as_i64()?, l["test_loss"].as_f64()?)))
        .collect();
    assert_eq!(want.len(), 2, "two epochs with test pairs: {epochs:?}");
    assert_eq!(
        test.scalars
            .iter()
            .map(|(k, v)| (*k, *v))
            .collect::<Vec<_>>(),
        want
    );
    // Samples: after step 1 and every 2nd step, at the preset's size, with the truth beside.
    let last = steps.last().unwrap()["step"].as_i64().unwrap();
    let sample_steps: BTreeSet<i64> = (1..=last).filter(|s| *s == 1 || s % 2 == 0).collect();
    let recon = e("/train/sample/camera/dce");
    assert!(has(recon, "DepthImage", "DepthImage:buffer"));
    assert_eq!(recon.sizes, BTreeSet::from([(64, 48)]));
    assert_eq!(recon.times["step"], sample_steps);
    assert_eq!(
        e("/train/sample/camera/collision").times["step"],
        sample_steps
    );
    assert!(has(
        e("/train/sample/latent/dce"),
        "BarChart",
        "BarChart:values"
    ));
    assert!(has(
        e("/train/sample/camera/error/dce"),
        "Image",
        "Image:buffer"
    ));
    // The reconstruction changes as the network learns.
    let first = recon.buffers.values().next().unwrap();
    let later = recon.buffers.values().last().unwrap();
    assert_ne!(first, later);

    let o = dce(&[
        "train",
        log.to_str().unwrap(),
        "--out",
        dir.path().join("z.safetensors").to_str().unwrap(),
        "--preset",
        "64x48",
        "--latent",
        "4",
        "--rerun-save",
        rrd.to_str().unwrap(),
        "--rerun-every",
        "0",
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--rerun-every 0"));
}
