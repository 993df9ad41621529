//! `dce score` end to end on a small collided log made here (synthetic frames, their exact
//! collision images on `<T>/collision`) with freshly initialised tiny models: the JSON structure,
//! the CSV and Markdown files, the plots, and errors for bad input.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use dce::collision::{collision_image, CollisionMethod, RobotShape};
use dce::log::writer::LogWriter;
use dce::model::{io, Architecture, ModelKind, ModelMeta, Network, Preset};
use dce::msg::{self, CameraInfo, Header, ImageFamily, RawImage, SchemaKind};
use dce::synth::{Synth, SynthConfig};
use dce::RangeLimits;

const W: u32 = 96;
const H: u32 = 54;
const TOPIC: &str = "/camera/depth/image_raw";

fn f32_bytes(values: &[f32]) -> Vec<u8> {
    values
        .iter()
        .flat_map(|v| (if v.is_finite() { *v } else { f32::NAN }).to_le_bytes())
        .collect()
}

/// A log as `dce collide` leaves it: depth, camera info, and `<T>/collision` at the same times.
fn collided_log(path: &Path, frames: u64) {
    let synth = Synth::new(SynthConfig {
        width: W,
        height: H,
        hfov_deg: 87.0,
        seed: 7,
        noise: None,
        ..SynthConfig::default()
    })
    .unwrap();
    let cam = synth.intrinsics();
    let limits = RangeLimits::default();
    let robot = RobotShape::cube(0.2).unwrap();
    let mut log = LogWriter::create(path, "ros2").unwrap();
    let none = BTreeMap::new();
    let depth_ch = log
        .add_channel(TOPIC, ImageFamily::Ros2Cdr, SchemaKind::Image, &none)
        .unwrap();
    let info_ch = log
        .add_channel(
            "/camera/depth/camera_info",
            ImageFamily::Ros2Cdr,
            SchemaKind::CameraInfo,
            &none,
        )
        .unwrap();
    let coll_ch = log
        .add_channel(
            &format!("{TOPIC}/collision"),
            ImageFamily::Ros2Cdr,
            SchemaKind::Image,
            &none,
        )
        .unwrap();
    for frame in synth.frames(0, frames) {
        let t = 1_000_000_000 + frame.index * 100_000_000;
        let header = Header {
            seq: 0,
            stamp_sec: (t / 1_000_000_000) as i64,
            stamp_nsec: (t % 1_000_000_000) as u32,
            frame_id: "cam".into(),
        };
        let image = |data: Vec<u8>| RawImage {
            header: header.clone(),
            height: H,
            width: W,
            encoding: "32FC1".into(),
            is_bigendian: false,
            step: W * 4,
            data,
        };
        log.write(
            depth_ch,
            t,
            t,
            &msg::encode_image(
                ImageFamily::Ros2Cdr,
                &image(f32_bytes(&frame.image.depth_m)),
            ),
        )
        .unwrap();
        let info = CameraInfo {
            header: header.clone(),
            height: H,
            width: W,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                cam.fx, 0.0, cam.cx, 0.0, 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            binning_x: 0,
            binning_y: 0,
        };
        log.write(
            info_ch,
            t,
            t,
            &msg::encode_camera_info(ImageFamily::Ros2Cdr, &info),
        )
        .unwrap();
        let canonical = frame.canonical(limits);
        let collision = collision_image(&canonical, &cam, &robot, CollisionMethod::Exact, limits);
        log.write(
            coll_ch,
            t,
            t,
            &msg::encode_image(ImageFamily::Ros2Cdr, &image(f32_bytes(&collision.depth_m))),
        )
        .unwrap();
    }
    log.finish().unwrap();
}

/// A freshly initialised model file (untrained: the scores only need to be computed, not good).
fn model_file(path: &Path, kind: ModelKind, latent: usize) {
    let (w, h) = (64u32, 36u32);
    let arch = Architecture::derive(h as usize, w as usize, latent).unwrap();
    let params = Network::init_params(&arch, 1, &candle_core::Device::Cpu).unwrap();
    let meta = ModelMeta {
        kind,
        preset: Preset::Custom {
            width: w,
            height: h,
        },
        latent,
        input_width: w,
        input_height: h,
        robot_radius_m: (kind == ModelKind::Dce).then_some(0.2),
        collision_method: (kind == ModelKind::Dce).then(|| "exact".into()),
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

fn dce(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_dce"))
        .args(args)
        .output()
        .unwrap()
}

struct Fixture {
    _dir: tempfile::TempDir,
    root: PathBuf,
    log: PathBuf,
}

fn fixture() -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let log = root.join("collided.mcap");
    collided_log(&log, 6);
    model_file(&root.join("dce32.safetensors"), ModelKind::Dce, 32);
    model_file(&root.join("vae32.safetensors"), ModelKind::Vae, 32);
    Fixture {
        _dir: dir,
        root,
        log,
    }
}

#[test]
fn json_csv_markdown_and_plots() {
    let f = fixture();
    let p = |name: &str| f.root.join(name).display().to_string();
    let out = dce(&[
        "score",
        &f.log.display().to_string(),
        "--all",
        "--models",
        &p("dce32.safetensors"),
        &p("vae32.safetensors"),
        "--latent-dims",
        "32,64",
        "--json",
        &p("score.json"),
        "--csv",
        &p("score.csv"),
        "--markdown",
        &p("score.md"),
        "--plots",
        &p("plots"),
        "--grid-frames",
        "2",
        "--grid-latent",
        "32",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("Table 1") && stdout.contains("Table 2"),
        "{stdout}"
    );

    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p("score.json")).unwrap()).unwrap();
    assert_eq!(json["frames"], 6);
    assert_eq!(json["split"], "all");
    assert_eq!(json["size"], serde_json::json!([W, H]));
    let rows = |t: &str| -> Vec<(String, u64)> {
        json[t]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| {
                (
                    r["method"].as_str().unwrap().to_string(),
                    r["latent"].as_u64().unwrap(),
                )
            })
            .collect()
    };
    let s = |m: &str, n: u64| (m.to_string(), n);
    assert_eq!(
        rows("table1"),
        vec![
            s("vae", 32),
            s("wavelet", 32),
            s("wavelet", 64),
            s("fft", 32),
            s("fft", 64)
        ]
    );
    assert_eq!(
        rows("table2"),
        vec![
            s("dce", 32),
            s("P(vae)", 32),
            s("P(wavelet)", 32),
            s("P(wavelet)", 64),
            s("P(fft)", 32),
            s("P(fft)", 64)
        ]
    );
    for table in ["table1", "table2"] {
        for r in json[table].as_array().unwrap() {
            for key in ["mse_255", "mse_m2", "mae_m", "image_sse_unit", "over_claim"] {
                assert!(
                    r[key].as_f64().is_some_and(|v| v.is_finite() && v >= 0.0),
                    "{table} {r}: {key}"
                );
            }
            let mse_m2 = r["mse_m2"].as_f64().unwrap();
            assert!(
                (r["mse_255"].as_f64().unwrap() - mse_m2 * 25.5 * 25.5).abs()
                    < 1e-6 * mse_m2.max(1.0) * 650.25
            );
            let bands = r["mae_by_band_m"].as_object().unwrap();
            assert_eq!(bands.keys().collect::<Vec<_>>(), vec!["0-2", "2-5", "5-10"]);
            // Each band's bias lies within its MAE (|mean error| <= mean |error|).
            let bias = r["bias_by_band_m"].as_object().unwrap();
            for (band, mae) in bands {
                if let (Some(b), Some(m)) = (bias[band].as_f64(), mae.as_f64()) {
                    assert!(b.abs() <= m + 1e-9, "{table} {band}: bias {b}, MAE {m}");
                }
            }
            assert_eq!(r["frames"], 6);
        }
    }
    // The paper's numbers sit beside the rows it has.
    let t1 = json["table1"].as_array().unwrap();
    assert_eq!(t1[3]["paper_mse_255"], 2223.87);
    assert!(json["table2"][2]["paper_mse_255"].is_null());
    // More coefficients, less error (the baselines are deterministic, so this always holds here).
    assert!(t1[2]["mse_255"].as_f64().unwrap() < t1[1]["mse_255"].as_f64().unwrap());

    let csv = std::fs::read_to_string(p("score.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines[0], dce::commands::score::CSV_HEADER);
    assert_eq!(lines.len(), 1 + 5 + 6);
    assert!(
        lines
            .iter()
            .skip(1)
            .all(|l| l.split(',').count() == lines[0].split(',').count()),
        "{csv}"
    );
    let md = std::fs::read_to_string(p("score.md")).unwrap();
    assert!(
        md.contains("## Table 1") && md.contains("| P(fft) | 64 |"),
        "{md}"
    );

    for (name, size) in [
        ("table1_mse.png", Some((900, 540))),
        ("table2_over_claim.png", Some((900, 540))),
        ("frame_0.png", None),
        ("frame_1.png", None),
    ] {
        let file = std::fs::File::open(f.root.join("plots").join(name))
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        let mut reader = png::Decoder::new(std::io::BufReader::new(file))
            .read_info()
            .unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        if let Some((w, h)) = size {
            assert_eq!((info.width, info.height), (w, h), "{name}");
        } else {
            // Four rows of 240-pixel panels, five columns (truth + dce, P(vae), P(wavelet), P(fft)).
            assert!(
                info.width >= 5 * 240 && info.height >= 4 * (240 * H / W),
                "{name}: {}x{}",
                info.width,
                info.height
            );
        }
    }
    assert!(!f.root.join("plots/frame_2.png").exists());
}

#[test]
fn test_split_and_errors() {
    let f = fixture();
    let log = f.log.display().to_string();
    // 6 frames at a 15 % test share may leave the split empty: either way the answer is clear.
    let out = dce(&[
        "score",
        &log,
        "--baselines",
        "fft",
        "--latent-dims",
        "32",
        "--json",
        &f.root.join("t.json").display().to_string(),
    ]);
    if out.status.success() {
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(f.root.join("t.json")).unwrap()).unwrap();
        assert_eq!(json["split"], "test");
        assert!(json["frames"].as_u64().unwrap() < 6);
    } else {
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains("--all"), "{stderr}");
    }
    // Every frame of the test split at a test share of 0.99 is most of them; --max-frames caps it.
    let out = dce(&[
        "score",
        &log,
        "--test-fraction",
        "0.99",
        "--max-frames",
        "2",
        "--baselines",
        "wavelet",
        "--latent-dims",
        "32",
        "--json",
        &f.root.join("m.json").display().to_string(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(f.root.join("m.json")).unwrap()).unwrap();
    assert_eq!(json["frames"], 2);

    let out = dce(&["score", &log, "--all", "--baselines", "dct"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("dct"));
    let out = dce(&["score", &log, "--all", "--method", "approx"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("approx"));
    let missing = f.root.join("nope.safetensors").display().to_string();
    let out = dce(&["score", &log, "--all", "--models", &missing]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("nope.safetensors"));
    // A log without collision images cannot be scored against them.
    let out = dce(&[
        "score",
        &f.root.join("dce32.safetensors").display().to_string(),
        "--all",
    ]);
    assert!(!out.status.success());
}

#[test]
fn demo_runs_end_to_end_at_a_tiny_size() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let o = dce(&[
        "demo",
        "--out",
        &out.display().to_string(),
        "--frames",
        "24",
        "--steps",
        "1",
        "--preset",
        "64x36",
        "--latent",
        "32",
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    // Every step printed its command line, and the summary lists what was written.
    for cmd in [
        "$ dce synth",
        "$ dce collide",
        "$ dce train",
        "--model vae",
        "$ dce score",
    ] {
        assert!(stderr.contains(cmd), "{cmd}: {stderr}");
    }
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("score.json"), "{stdout}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("score.json")).unwrap()).unwrap();
    assert_eq!(json["split"], "test");
    assert_eq!(json["models"].as_array().unwrap().len(), 2);
    let methods: Vec<&str> = json["table2"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["method"].as_str().unwrap())
        .collect();
    assert!(
        methods.contains(&"dce") && methods.contains(&"P(vae)") && methods.contains(&"P(fft)"),
        "{methods:?}"
    );
    assert!(out.join("plots/table2_mse.png").exists());
    assert!(out.join("dce-64x36-32.safetensors").exists());
    // The shipped models of samples/ (the latent-64 DCE and VAE, the DCEs of latent 32, 128
    // and 256) are scored on the same frames.
    let shipped: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("score-shipped.json")).unwrap())
            .unwrap();
    let mut latents: Vec<u64> = shipped["table2"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["method"] == "dce")
        .map(|r| r["latent"].as_u64().unwrap())
        .collect();
    assert_eq!(shipped["models"].as_array().unwrap().len(), 5, "{shipped}");
    latents.sort();
    assert_eq!(latents, [32, 64, 128, 256], "{shipped}");
    // With rerun built in, the demo also records; without it, it says nothing about rerun.
    assert_eq!(
        out.join("demo.rrd").exists(),
        cfg!(feature = "rerun"),
        "{stderr}"
    );
}

/// A dataset (`dce dataset build`) is scored on the test split it stores; a model is refused on
/// collision images made for another robot or range, naming both values.
#[test]
fn datasets_score_their_stored_split_and_refuse_other_collision_parameters() {
    let f = fixture();
    let depth_only = f.root.join("depth.mcap");
    crate::support::write_log(&depth_only, 0, 8, 64, 36, false);
    let build = |name: &str, extra: &[&str]| -> PathBuf {
        let out = f.root.join(name);
        let mut args = vec![
            "dataset",
            "build",
            depth_only.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--min-valid",
            "0",
            "--test-fraction",
            "0.5",
            "-q",
        ];
        args.extend(extra);
        let o = dce(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        out
    };
    let model = f.root.join("dce32.safetensors");
    let set = build("set.mcap", &["--robot-radius", "0.2"]);
    let bytes = std::fs::read(&set).unwrap();
    let mut n_test = 0u64;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.topic == "/dce/split" {
            let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            n_test += (v["split"] == "test") as u64;
        }
    }
    assert!(n_test > 0 && n_test < 8, "{n_test}");
    let report = f.root.join("score.json");
    let o = dce(&[
        "score",
        set.to_str().unwrap(),
        "--models",
        model.to_str().unwrap(),
        "--baselines",
        "none",
        "--json",
        report.to_str().unwrap(),
        "-q",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(r["frames"], n_test, "the stored test split");

    let refused = |data: &Path, extra: &[&str]| -> String {
        let mut args = vec![
            "score",
            data.to_str().unwrap(),
            "--models",
            model.to_str().unwrap(),
            "--baselines",
            "none",
        ];
        args.extend(extra);
        let o = dce(&args);
        assert!(!o.status.success());
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let other_robot = build("r03.mcap", &["--robot-radius", "0.3"]);
    let err = refused(&other_robot, &[]);
    assert!(
        err.contains("r03.mcap") && err.contains("robot radius 0.3 m") && err.contains("0.2 m"),
        "{err}"
    );
    let other_range = build("m8.mcap", &["--robot-radius", "0.2", "--max-range", "8"]);
    let err = refused(&other_range, &[]);
    assert!(
        err.contains("m8.mcap") && err.contains("max range 8 m") && err.contains("10 m"),
        "{err}"
    );
    let other_method = build(
        "paper.mcap",
        &["--robot-radius", "0.2", "--method", "paper"],
    );
    let err = refused(&other_method, &[]);
    assert!(
        err.contains("paper.mcap") && err.contains("method paper") && err.contains("with exact"),
        "{err}"
    );
    let err = refused(&set, &["--test-fraction", "0.3"]);
    assert!(
        err.contains("--test-fraction 0.3") && err.contains("0.5"),
        "{err}"
    );
}
