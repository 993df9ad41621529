//! Sharded dataset builds: `dce dataset build --shard I/N` on every task, then
//! `dce dataset merge`, gives the bytes of the one-machine build, whatever the order of the
//! parts and however many shards are empty; bad part sets are refused naming the parts.

use std::path::{Path, PathBuf};
use std::process::Command;

fn dce_env(args: &[&str], env: &[(&str, &str)]) -> (i32, String, String) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dce"));
    c.args(args);
    // The test may itself run inside a job array: only the variables given here count.
    for (_, v, n) in dce::shard::ENGINES {
        c.env_remove(v);
        if let Some(n) = n {
            c.env_remove(n);
        }
    }
    for v in [
        "SLURM_ARRAY_TASK_MIN",
        "SLURM_ARRAY_TASK_MAX",
        "SLURM_ARRAY_TASK_STEP",
    ] {
        c.env_remove(v);
    }
    c.envs(env.iter().copied());
    let o = c.output().unwrap();
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn dce(args: &[&str]) -> (i32, String, String) {
    dce_env(args, &[])
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A folder of small synthetic logs: two sizes and both depth encodings, so that the merged
/// stats (histograms, "mixed" size) have something to get wrong.
fn logs(dir: &Path) -> PathBuf {
    let logs = dir.join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    for (i, (w, h, enc)) in [
        ("64", "36", "32FC1"),
        ("64", "36", "16UC1"),
        ("80", "45", "32FC1"),
        ("64", "36", "32FC1"),
        ("64", "36", "16UC1"),
    ]
    .iter()
    .enumerate()
    {
        let out = logs.join(format!("run-{i}.mcap"));
        let seed = (i + 11).to_string();
        let (code, _, err) = dce(&[
            "synth",
            s(&out),
            "--frames",
            "4",
            "--seed",
            &seed,
            "--width",
            w,
            "--height",
            h,
            "--encoding",
            enc,
            "-q",
        ]);
        assert_eq!(code, 0, "{err}");
    }
    logs
}

fn build(inputs: &Path, out: &Path, extra: &[&str], env: &[(&str, &str)]) -> (i32, String) {
    let mut args = vec![
        "dataset",
        "build",
        s(inputs),
        "-o",
        s(out),
        "--robot-radius",
        "0.3",
        "--test-fraction",
        "0.3",
        "-q",
    ];
    args.extend_from_slice(extra);
    let (code, _, err) = dce_env(&args, env);
    (code, err)
}

fn merge(parts: &[&PathBuf], out: &Path) -> (i32, String) {
    let mut args = vec!["dataset".to_string(), "merge".to_string()];
    args.extend(parts.iter().map(|p| s(p).to_string()));
    args.extend(["-o".to_string(), s(out).to_string(), "-q".to_string()]);
    let args: Vec<&str> = args.iter().map(|a| a.as_str()).collect();
    let (code, _, err) = dce(&args);
    (code, err)
}

#[test]
fn parts_merged_in_any_order_equal_the_one_machine_build() {
    let dir = tempfile::tempdir().unwrap();
    let logs = logs(dir.path());
    let whole = dir.path().join("whole.mcap");
    let (code, err) = build(&logs, &whole, &[], &[]);
    assert_eq!(code, 0, "{err}");
    let whole_bytes = std::fs::read(&whole).unwrap();

    for count in [1u32, 2, 4, 8] {
        // Eight shards of five logs: some parts hold nothing, and merge still needs them.
        let parts: Vec<PathBuf> = (0..count)
            .map(|i| {
                let part = dir.path().join(format!("part-{i}-of-{count}.mcap"));
                let shard = format!("{i}/{count}");
                let (code, err) = build(&logs, &part, &["--shard", &shard], &[]);
                assert_eq!(code, 0, "shard {shard}: {err}");
                part
            })
            .collect();
        let mut order: Vec<&PathBuf> = parts.iter().collect();
        order.reverse();
        order.rotate_left(count as usize / 2);
        let merged = dir.path().join(format!("merged-{count}.mcap"));
        let (code, err) = merge(&order, &merged);
        assert_eq!(code, 0, "{count} shards: {err}");
        assert!(
            std::fs::read(&merged).unwrap() == whole_bytes,
            "merge of {count} shards differs from the one-machine build"
        );
    }
}

#[test]
fn shard_auto_reads_the_job_array_and_bad_part_sets_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let logs = logs(dir.path());
    let part = |i: u32| dir.path().join(format!("auto-{i}.mcap"));
    // A Slurm array numbered from 1 (`--array=1-3`).
    for i in 0..3u32 {
        let id = (i + 1).to_string();
        let (code, err) = build(
            &logs,
            &part(i),
            &["--shard", "auto"],
            &[
                ("SLURM_ARRAY_TASK_ID", id.as_str()),
                ("SLURM_ARRAY_TASK_COUNT", "3"),
                ("SLURM_ARRAY_TASK_MIN", "1"),
                ("SLURM_ARRAY_TASK_MAX", "3"),
            ],
        );
        assert_eq!(code, 0, "task {id}: {err}");
    }
    let whole = dir.path().join("whole.mcap");
    assert_eq!(build(&logs, &whole, &[], &[]).0, 0);
    let merged = dir.path().join("merged.mcap");
    let (p0, p1, p2) = (part(0), part(1), part(2));
    let (code, err) = merge(&[&p2, &p0, &p1], &merged);
    assert_eq!(code, 0, "{err}");
    assert!(std::fs::read(&merged).unwrap() == std::fs::read(&whole).unwrap());

    // Kubernetes sets an index only: the count comes from `auto/N`.
    let k8s = dir.path().join("k8s.mcap");
    let (code, err) = build(
        &logs,
        &k8s,
        &["--shard", "auto"],
        &[("JOB_COMPLETION_INDEX", "1")],
    );
    assert_ne!(code, 0);
    assert!(err.contains("auto/N"), "{err}");
    let (code, err) = build(
        &logs,
        &k8s,
        &["--shard", "auto/3"],
        &[("JOB_COMPLETION_INDEX", "1")],
    );
    assert_eq!(code, 0, "{err}");
    assert!(
        std::fs::read(&k8s).unwrap() == std::fs::read(&p1).unwrap(),
        "auto/3 index 1 is shard 1/3"
    );
    let (code, err) = build(&logs, &k8s, &["--shard", "auto"], &[]);
    assert_ne!(code, 0);
    assert!(err.contains("none of SLURM_ARRAY_TASK_ID"), "{err}");

    let out = dir.path().join("bad.mcap");
    let (code, err) = merge(&[&p0, &p2], &out);
    assert_ne!(code, 0);
    assert!(
        err.contains("missing shard 1/3") && err.contains("auto-0.mcap"),
        "{err}"
    );
    let (code, err) = merge(&[&p0, &p1, &p1, &p2], &out);
    assert_ne!(code, 0);
    assert!(err.contains("shard 1/3 given twice"), "{err}");
    let other = dir.path().join("other-1.mcap");
    assert_eq!(
        build(&logs, &other, &["--shard", "1/3", "--every", "2"], &[]).0,
        0
    );
    let (code, err) = merge(&[&p0, &other, &p2], &out);
    assert_ne!(code, 0);
    assert!(
        err.contains("different options") && err.contains("every"),
        "{err}"
    );
    assert!(err.contains("other-1.mcap"), "{err}");
    let (code, err) = merge(&[&whole], &out);
    assert_ne!(code, 0);
    assert!(
        err.contains("not a part of a sharded build") && err.contains("whole.mcap"),
        "{err}"
    );
    let four = dir.path().join("four-0.mcap");
    assert_eq!(build(&logs, &four, &["--shard", "0/4"], &[]).0, 0);
    let (code, err) = merge(&[&four, &p1, &p2], &out);
    assert_ne!(code, 0);
    assert!(
        err.contains("shard of 4") && err.contains("shard of 3"),
        "{err}"
    );
    assert!(!out.exists(), "a refused merge leaves no output");
}
