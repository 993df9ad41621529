//! The PyTorch side of the benchmark: whether torch is there, and its figures from
//! `benches/dce_torch.py` and `benches/torch_layers.py` run in a temporary folder.

use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};

use anyhow::{bail, Context as _};

use super::{BenchOptions, NetworkFigures, ARCH_JSON};
use crate::kernels::bench::LayerSpec;

/// The CPU capability PyTorch picked (None when it cannot say).
pub(super) fn torch_capability(python: &str) -> Option<String> {
    let out = Command::new(python)
        .args([
            "-c",
            "import torch; print(torch.backends.cpu.get_cpu_capability())",
        ])
        .stderr(Stdio::null())
        .output()
        .ok()?;
    let s = String::from_utf8_lossy(&out.stdout).trim().to_string();
    (out.status.success() && !s.is_empty()).then_some(s)
}

/// `None` when `python` can import torch; otherwise why not.
pub(super) fn torch_missing(python: &str) -> Option<String> {
    match Command::new(python)
        .args(["-c", "import torch, numpy"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
    {
        Ok(s) if s.success() => None,
        Ok(_) => Some(format!(
            "{python} cannot import torch and numpy (pip install torch numpy)"
        )),
        Err(e) => Some(format!("{python} not found ({e})")),
    }
}

fn run_python(
    python: &str,
    dir: &Path,
    script: &str,
    args: &[String],
    stdin: Option<&str>,
) -> anyhow::Result<String> {
    let mut child = Command::new(python)
        .arg(dir.join(script))
        .args(args)
        .stdin(if stdin.is_some() {
            Stdio::piped()
        } else {
            Stdio::null()
        })
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("running {python} {script}"))?;
    if let (Some(input), Some(mut pipe)) = (stdin, child.stdin.take()) {
        pipe.write_all(input.as_bytes())?;
    }
    let out = child.wait_with_output()?;
    if !out.status.success() {
        bail!(
            "{python} {script} failed: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// (name, forward ms, backward ms) per layer in PyTorch.
pub(super) fn torch_layer_times(
    python: &str,
    dir: &Path,
    specs: &[LayerSpec],
    batch: usize,
    runs: usize,
) -> anyhow::Result<Vec<(String, f64, f64)>> {
    let input = serde_json::json!({ "batch": batch, "runs": runs, "layers": specs }).to_string();
    let out = run_python(python, dir, "torch_layers.py", &[], Some(&input))?;
    out.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l)
                .with_context(|| format!("torch_layers.py printed {l:?}"))?;
            let f = |k: &str| {
                v[k].as_f64()
                    .with_context(|| format!("torch_layers.py: no {k} in {l:?}"))
            };
            Ok((
                v["name"].as_str().unwrap_or_default().to_string(),
                f("forward_ms")?,
                f("backward_ms")?,
            ))
        })
        .collect()
}

/// Runs dce_torch.py and reads its "train: X images/s" and "encode X ms, encode+decode Y ms".
pub(super) fn torch_network(
    python: &str,
    dir: &Path,
    args: &BenchOptions,
) -> anyhow::Result<NetworkFigures> {
    let a = [
        "--latent".to_string(),
        args.latent.to_string(),
        "--batch".to_string(),
        args.batch.to_string(),
        "--steps".to_string(),
        args.steps.to_string(),
        "--device".to_string(),
        if args.cuda { "cuda" } else { "cpu" }.to_string(),
        "--arch".to_string(),
        dir.join(ARCH_JSON).display().to_string(),
    ];
    let out = run_python(python, dir, "dce_torch.py", &a, None)?;
    parse_torch_output(&out).with_context(|| format!("dce_torch.py printed:\n{out}"))
}

fn number_before(text: &str, unit: &str) -> Option<f64> {
    let end = text.find(unit)?;
    text[..end].split_whitespace().last()?.parse().ok()
}

fn number_after(text: &str, key: &str) -> Option<f64> {
    let start = text.find(key)? + key.len();
    text[start..].split_whitespace().next()?.parse().ok()
}

/// The figures of dce_torch.py's output.
pub fn parse_torch_output(out: &str) -> anyhow::Result<NetworkFigures> {
    let train = out
        .lines()
        .find(|l| l.starts_with("train:"))
        .context("no train: line")?;
    let infer = out
        .lines()
        .find(|l| l.starts_with("inference"))
        .context("no inference line")?;
    Ok(NetworkFigures {
        train_images_per_s: number_before(train, "images/s").context("train images/s")?,
        encode_ms: number_after(infer, "encode ").context("encode ms")?,
        encode_decode_ms: number_after(infer, "encode+decode ").context("encode+decode ms")?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_dce_torch_output() {
        let out = "params 11.42 M, threads 2\ntrain: 10.3 images/s (batch 16)\ninference batch 1: encode 24.76 ms, encode+decode 12.57 ms (medians of 50)\n";
        let f = parse_torch_output(out).unwrap();
        assert_eq!(
            (f.train_images_per_s, f.encode_ms, f.encode_decode_ms),
            (10.3, 24.76, 12.57)
        );
        assert!(parse_torch_output("train: fast\n").is_err());
    }
}
