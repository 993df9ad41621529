//! SIGTERM / SIGINT in the middle of `dce collide`, `encode`, `convert` and `train`: exit code
//! 130, no output and no temporary file left (a training checkpoint written); and two runs
//! writing the same output path each leave a whole file (the later rename wins).
//!
//! "Mid-run" is known, not guessed: the signal goes out once the child's temporary output file
//! exists in the output folder (training: once its metrics file has step lines).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use crate::support::temp_leftovers;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn dce_child(args: &[&str]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_dce"))
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn run_ok(args: &[&str]) {
    let o = Command::new(env!("CARGO_BIN_EXE_dce"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "dce {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// A synthetic log shared by the tests of this module (written once): 24 frames of 480x270.
fn synth_log() -> &'static Path {
    static LOG: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    &LOG.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("synth.mcap");
        run_ok(&["synth", s(&path), "--frames", "24", "--seed", "3", "-q"]);
        (dir, path)
    })
    .1
}

fn files(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// Waits until a file in `dir` is a temporary output (dce's writers name them `.NAME.*.tmp`).
fn wait_for_temp_file(dir: &Path, child: &mut Child) {
    let started = Instant::now();
    loop {
        if files(dir)
            .iter()
            .any(|n| n.starts_with('.') && n.ends_with(".tmp"))
        {
            return;
        }
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the child ended ({status}) before it began writing");
        }
        assert!(
            started.elapsed() < Duration::from_secs(120),
            "no temporary output file appeared in {}",
            dir.display()
        );
        std::thread::sleep(Duration::from_millis(2));
    }
}

fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill")
        .args([&format!("-{sig}"), &child.id().to_string()])
        .status()
        .unwrap();
    assert!(ok.success());
}

/// Starts `args` writing into `out_dir`, signals it once it writes, and checks the outcome.
fn interrupt_mid_write(args: &[&str], out_dir: &Path, sig: &str) {
    let mut child = dce_child(args);
    wait_for_temp_file(out_dir, &mut child);
    signal(&child, sig);
    let output = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(130), "{args:?} {sig}: {err}");
    assert!(
        files(out_dir).is_empty(),
        "{args:?} {sig}: left {:?}",
        files(out_dir)
    );
}

#[test]
fn collide_stops_on_sigterm_and_sigint_leaving_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("out");
    std::fs::create_dir(&out_dir).unwrap();
    let out = out_dir.join("c.mcap");
    for sig in ["TERM", "INT"] {
        interrupt_mid_write(
            &[
                "collide",
                s(synth_log()),
                s(&out),
                "--robot-radius",
                "0.2",
                "-q",
            ],
            &out_dir,
            sig,
        );
    }
}

/// The synthetic log as a ROS 2 bag folder (MCAP storage): what `dce convert` reads.
fn synth_bag(dir: &Path) -> PathBuf {
    let bag = dir.join("bag");
    std::fs::create_dir(&bag).unwrap();
    std::fs::copy(synth_log(), bag.join("bag_0.mcap")).unwrap();
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/bags/ros2_mcap");
    let yaml = std::fs::read_to_string(fixture.join("metadata.yaml"))
        .unwrap()
        .replace("ros2_mcap.mcap", "bag_0.mcap");
    std::fs::write(bag.join("metadata.yaml"), yaml).unwrap();
    bag
}

#[test]
fn convert_stops_on_sigterm_and_sigint_leaving_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let bag = synth_bag(dir.path());
    let out_dir = dir.path().join("out");
    std::fs::create_dir(&out_dir).unwrap();
    let out = out_dir.join("c.mcap");
    for sig in ["TERM", "INT"] {
        interrupt_mid_write(&["convert", s(&bag), s(&out), "-q"], &out_dir, sig);
    }
}

#[test]
fn encode_stops_on_sigterm_and_sigint_leaving_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("m.safetensors");
    write_model(&model);
    let out_dir = dir.path().join("out");
    std::fs::create_dir(&out_dir).unwrap();
    let out = out_dir.join("e.mcap");
    for sig in ["TERM", "INT"] {
        interrupt_mid_write(
            &[
                "encode",
                s(synth_log()),
                s(&out),
                "--model",
                s(&model),
                "-q",
            ],
            &out_dir,
            sig,
        );
    }
}

/// An untrained model at the synthetic frames' full size, so each frame costs real work.
fn write_model(path: &Path) {
    use dce::model::{io, Architecture, ModelKind, ModelMeta, Network, Preset};
    let (width, height, latent) = (480, 270, 8);
    let arch = Architecture::derive(height as usize, width as usize, latent).unwrap();
    let params = Network::init_params(&arch, 5, &candle_core::Device::Cpu).unwrap();
    let meta = ModelMeta {
        kind: ModelKind::Dce,
        preset: Preset::Custom { width, height },
        latent,
        input_width: width,
        input_height: height,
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
    io::write(path, &meta, &params, &Default::default()).unwrap();
}

#[test]
fn train_stops_on_sigterm_with_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("six.mcap");
    crate::support::write_log(&log, 0, 6, 64, 48, true);
    let out = dir.path().join("m.safetensors");
    let jsonl = dir.path().join("m.jsonl");
    let child = dce_child(&[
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
        "--test-fraction",
        "0",
        "--metrics",
        s(&jsonl),
        "-q",
    ]);
    let started = Instant::now();
    while std::fs::read_to_string(&jsonl)
        .map(|t| t.lines().count())
        .unwrap_or(0)
        < 2
    {
        assert!(
            started.elapsed() < Duration::from_secs(120),
            "training did not start"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    signal(&child, "TERM");
    let output = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(130), "{err}");
    let ckpt = dir.path().join("m.checkpoint.safetensors");
    assert!(ckpt.exists(), "{err}");
    assert!(
        dce::model::Model::load(&ckpt).is_ok(),
        "the checkpoint loads"
    );
    assert!(temp_leftovers(dir.path()).is_empty());
    assert!(
        !files(dir.path()).iter().any(|n| n.ends_with(".tmp")),
        "{:?}",
        files(dir.path())
    );
}

#[test]
fn two_runs_writing_one_path_each_leave_a_whole_file() {
    let dir = tempfile::tempdir().unwrap();
    // Two different inputs, so that the file says whose rename came last.
    let a = dir.path().join("a.mcap");
    let b = dir.path().join("b.mcap");
    run_ok(&[
        "synth",
        s(&a),
        "--frames",
        "8",
        "--seed",
        "1",
        "--width",
        "160",
        "--height",
        "90",
        "-q",
    ]);
    run_ok(&[
        "synth",
        s(&b),
        "--frames",
        "12",
        "--seed",
        "2",
        "--width",
        "160",
        "--height",
        "90",
        "-q",
    ]);
    // What each run writes on its own (output is deterministic).
    let alone_a = dir.path().join("alone_a.mcap");
    let alone_b = dir.path().join("alone_b.mcap");
    run_ok(&["collide", s(&a), s(&alone_a), "--robot-radius", "0.2", "-q"]);
    run_ok(&["collide", s(&b), s(&alone_b), "--robot-radius", "0.2", "-q"]);
    let want_a = std::fs::read(&alone_a).unwrap();
    let want_b = std::fs::read(&alone_b).unwrap();
    assert_ne!(want_a, want_b);

    let out_dir = dir.path().join("out");
    std::fs::create_dir(&out_dir).unwrap();
    let out = out_dir.join("same.mcap");
    for round in 0..2 {
        let first = dce_child(&["collide", s(&a), s(&out), "--robot-radius", "0.2", "-q"]);
        let second = dce_child(&["collide", s(&b), s(&out), "--robot-radius", "0.2", "-q"]);
        for child in [first, second] {
            let o = child.wait_with_output().unwrap();
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        }
        let got = std::fs::read(&out).unwrap();
        assert!(
            got == want_a || got == want_b,
            "round {round}: the output is neither run's whole file ({} bytes)",
            got.len()
        );
        // And it reads as an MCAP with every message.
        let n = mcap::MessageStream::new(&got)
            .unwrap()
            .inspect(|m| assert!(m.is_ok(), "{m:?}"))
            .count();
        assert!(n > 0);
        assert_eq!(files(&out_dir), vec!["same.mcap".to_string()]);
    }
}
