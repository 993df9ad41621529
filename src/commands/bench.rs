//! `dce bench`: how fast the network trains and encodes on this machine, layer by layer and as a
//! whole, next to PyTorch (`benches/dce_torch.py`, run in the same invocation when python3 and
//! torch are installed), with the ratios.

use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _};
use candle_core::{Device, Tensor, Var};

use super::{Context, Outcome};
use crate::bench_util::{measure, median};
use crate::kernels::bench::{time_layer, Implementation, LayerSpec, LayerTiming};
use crate::kernels::{Adam, AdamConfig};
use crate::model::network::LossWeights;
use crate::model::{Architecture, Network, Preset};

/// The PyTorch model (a copy of shared/reference/dce_torch.py) and the per-layer timer.
const DCE_TORCH_PY: &str = include_str!("../../benches/dce_torch.py");
const TORCH_LAYERS_PY: &str = include_str!("../../benches/torch_layers.py");
/// The network's layer table for dce_torch.py (`--arch`), in the scripts' folder.
const ARCH_JSON: &str = "arch.json";

/// Options of `dce bench` (also built by `cargo bench --bench kernels`).
#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// Batch size of the training step and of the per-layer table.
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Training steps timed, after one warm-up step.
    #[arg(long, default_value_t = 5)]
    pub steps: usize,
    /// Latent size of the network.
    #[arg(long, default_value_t = 32)]
    pub latent: usize,
    /// Input size of the network: paper (480x270), small (240x135) or WIDTHxHEIGHT; PyTorch
    /// builds the same layers from dce's table.
    #[arg(long, default_value = "paper", value_name = "PRESET")]
    pub preset: String,
    /// Runs per timing in the per-layer table and for the encode latency (medians are reported).
    #[arg(long, default_value_t = 5)]
    pub runs: usize,
    /// Also time candle's own convolution ops per layer (slow: seconds per layer).
    #[arg(long)]
    pub stock: bool,
    /// Times the whole network this many times, alternating with PyTorch, and reports the
    /// medians: the machine's speed drifts over minutes, so one pair of runs can mislead.
    #[arg(long, default_value_t = 1)]
    pub rounds: usize,
    /// Skip the per-layer table.
    #[arg(long)]
    pub no_layers: bool,
    /// Skip PyTorch even when it is installed.
    #[arg(long)]
    pub no_torch: bool,
    /// Python interpreter for the PyTorch comparison.
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// Print one JSON object on stdout instead of the tables.
    #[arg(long)]
    pub json: bool,
    /// Time the whole network on the first CUDA GPU (a build with `--features cuda`), and
    /// PyTorch on CUDA too; the per-layer table (CPU kernels) is skipped.
    #[arg(long)]
    pub cuda: bool,
}

impl Default for Args {
    fn default() -> Self {
        Args {
            batch: 16,
            steps: 5,
            latent: 32,
            preset: "paper".into(),
            runs: 5,
            rounds: 1,
            stock: false,
            no_layers: false,
            no_torch: false,
            python: "python3".into(),
            json: false,
            cuda: false,
        }
    }
}

/// One row of the per-layer table.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LayerRow {
    pub layer: LayerSpec,
    pub output: (usize, usize),
    /// Forward multiply-adds for the whole batch, in billions.
    pub gmac: f64,
    pub kernels: LayerTiming,
    pub candle: Option<LayerTiming>,
    pub torch_forward_ms: Option<f64>,
    pub torch_backward_ms: Option<f64>,
}

/// Whole-network figures of one implementation.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct NetworkFigures {
    pub train_images_per_s: f64,
    pub encode_ms: f64,
    pub encode_decode_ms: f64,
}

/// The work of the network's convolutions and dense layers, in FLOPs (2 per multiply-add).
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct NetworkFlops {
    pub train_per_image: u64,
    pub encode: u64,
    pub encode_decode: u64,
}

/// What [`NetworkFigures`] amount to in GFLOP/s, given [`NetworkFlops`].
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct NetworkGflops {
    pub train: f64,
    pub encode: f64,
    pub encode_decode: f64,
}

impl NetworkGflops {
    pub fn of(f: &NetworkFigures, flops: &NetworkFlops) -> Self {
        let per_ms = |flops: u64, ms: f64| {
            if ms > 0.0 {
                flops as f64 / ms / 1e6
            } else {
                0.0
            }
        };
        NetworkGflops {
            train: flops.train_per_image as f64 * f.train_images_per_s / 1e9,
            encode: per_ms(flops.encode, f.encode_ms),
            encode_decode: per_ms(flops.encode_decode, f.encode_decode_ms),
        }
    }
}

/// Everything `dce bench` measured.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Report {
    /// The kernels' instruction set that ran (`DCE_KERNELS`, or the best this CPU has).
    pub kernels: crate::kernels::Isa,
    /// The CPU capability PyTorch's own kernels ran with
    /// (`torch.backends.cpu.get_cpu_capability()`: follows `ATEN_CPU_CAPABILITY`).
    pub torch_cpu_capability: Option<String>,
    /// Where the network ran: "cpu" or "cuda:0" (both implementations).
    pub device: String,
    pub batch: usize,
    pub steps: usize,
    pub latent: usize,
    /// The preset's name and the network's input (height, width).
    pub preset: String,
    pub input: (usize, usize),
    pub threads: usize,
    pub layers: Vec<LayerRow>,
    /// Medians over the rounds.
    pub dce: NetworkFigures,
    pub torch: Option<NetworkFigures>,
    /// Each round's figures (dce, then PyTorch), in the order they ran.
    pub rounds: Vec<(NetworkFigures, Option<NetworkFigures>)>,
    /// Why PyTorch was not run, when it was not.
    pub torch_note: Option<String>,
    /// Medians over the rounds of each round's ratios:
    /// dce / PyTorch training images/s (>= 1 is as fast or faster).
    pub train_ratio: Option<f64>,
    /// dce / PyTorch encode latency (<= 1 is as fast or faster).
    pub encode_ratio: Option<f64>,
    /// dce / PyTorch encode + decode latency (<= 1 is as fast or faster).
    pub encode_decode_ratio: Option<f64>,
    /// FLOPs of a training step per image and of the batch-1 encodes.
    pub flops: NetworkFlops,
    /// The medians above in GFLOP/s.
    pub dce_gflops: NetworkGflops,
    pub torch_gflops: Option<NetworkGflops>,
    /// This CPU's f32 peak on `threads` threads, measured with an FMA loop of the kernels'
    /// path ([`crate::kernels::peak`]); `None` on a GPU.
    pub peak: Option<crate::kernels::peak::PeakFlops>,
}

impl Report {
    /// Share of the measured peak an implementation's figures reach.
    pub fn peak_share(&self, g: &NetworkGflops) -> Option<NetworkGflops> {
        let p = self.peak.as_ref().filter(|p| p.gflops > 0.0)?.gflops;
        Some(NetworkGflops {
            train: g.train / p,
            encode: g.encode / p,
            encode_decode: g.encode_decode / p,
        })
    }
}

pub fn run(args: &Args, ctx: &Context) -> anyhow::Result<Outcome> {
    let report = report(args, ctx)?;
    let mut out = std::io::stdout().lock();
    if args.json {
        serde_json::to_writer_pretty(&mut out, &report)?;
        writeln!(out)?;
    } else {
        write!(out, "{}", render(&report))?;
    }
    ctx.say(summary(&report));
    Ok(Outcome::Success)
}

/// Runs the benchmark described by `args`.
pub fn report(args: &Args, ctx: &Context) -> anyhow::Result<Report> {
    if args.batch == 0 || args.steps == 0 || args.latent == 0 || args.runs == 0 || args.rounds == 0
    {
        bail!("--batch, --steps, --latent, --runs and --rounds must be at least 1");
    }
    let preset = Preset::parse(&args.preset).map_err(anyhow::Error::msg)?;
    let (w, h) = preset.size();
    let arch = Architecture::derive(h as usize, w as usize, args.latent)?;
    let torch_dir = tempfile::tempdir().context("temporary folder for the PyTorch scripts")?;
    let torch_note = if args.no_torch {
        Some("--no-torch".to_string())
    } else {
        torch_missing(&args.python)
    };
    let use_torch = torch_note.is_none();
    let kernels = crate::kernels::Isa::selected()?;
    let torch_cpu_capability = if use_torch {
        torch_capability(&args.python)
    } else {
        None
    };
    if use_torch {
        std::fs::write(torch_dir.path().join("dce_torch.py"), DCE_TORCH_PY)?;
        std::fs::write(torch_dir.path().join("torch_layers.py"), TORCH_LAYERS_PY)?;
        std::fs::write(
            torch_dir.path().join(ARCH_JSON),
            serde_json::to_string(&arch)?,
        )?;
    }

    let dev = if args.cuda {
        Device::new_cuda(0).context("--cuda: no CUDA device (is this a --features cuda build?)")?
    } else {
        Device::Cpu
    };
    let mut layers = Vec::new();
    if !args.no_layers && !args.cuda {
        let specs = layer_specs(&arch)?;
        let torch_layers = if use_torch {
            ctx.say("timing the layers in PyTorch ...");
            Some(torch_layer_times(
                &args.python,
                torch_dir.path(),
                &specs,
                args.batch,
                args.runs,
            )?)
        } else {
            None
        };
        let pb = ctx.progress(Some(specs.len() as u64), "layers");
        let budget = Duration::from_secs(3);
        for spec in specs {
            pb.set_message(spec.name.to_string());
            let kernels = time_layer(
                &spec,
                args.batch,
                Implementation::Kernels,
                args.runs,
                budget,
            )?;
            let candle = if args.stock {
                Some(time_layer(
                    &spec,
                    args.batch,
                    Implementation::Candle,
                    args.runs.min(3),
                    budget,
                )?)
            } else {
                None
            };
            let (tf, tb) = match torch_layers
                .as_ref()
                .and_then(|t| t.iter().find(|r| r.0 == spec.name))
            {
                Some(r) => (Some(r.1), Some(r.2)),
                None => (None, None),
            };
            layers.push(LayerRow {
                output: spec.output()?,
                gmac: spec.macs()? as f64 * args.batch as f64 / 1e9,
                layer: spec,
                kernels,
                candle,
                torch_forward_ms: tf,
                torch_backward_ms: tb,
            });
            pb.inc(1);
        }
        pb.finish_and_clear();
    }

    let mut rounds = Vec::new();
    for round in 1..=args.rounds {
        let of = if args.rounds > 1 {
            format!(" (round {round} of {})", args.rounds)
        } else {
            String::new()
        };
        ctx.say(format!("timing the network{of} ..."));
        let dce = network_figures(args, &arch, &dev)?;
        let torch = if use_torch {
            ctx.say(format!("timing the network in PyTorch{of} ..."));
            Some(torch_network(&args.python, torch_dir.path(), args)?)
        } else {
            None
        };
        rounds.push((dce, torch));
    }
    let figures = |pick: &dyn Fn(&NetworkFigures) -> f64, torch: bool| -> Option<f64> {
        let v: Option<Vec<f64>> = rounds
            .iter()
            .map(|(d, t)| {
                if torch {
                    t.as_ref().map(pick)
                } else {
                    Some(pick(d))
                }
            })
            .collect();
        v.map(median)
    };
    let train = |f: &NetworkFigures| f.train_images_per_s;
    let encode = |f: &NetworkFigures| f.encode_ms;
    let full = |f: &NetworkFigures| f.encode_decode_ms;
    let ratio = |pick: &dyn Fn(&NetworkFigures) -> f64| -> Option<f64> {
        let v: Option<Vec<f64>> = rounds
            .iter()
            .map(|(d, t)| {
                t.as_ref()
                    .and_then(|t| (pick(t) > 0.0).then(|| pick(d) / pick(t)))
            })
            .collect();
        v.map(median)
    };
    let macs = arch.forward_macs();
    let flops = NetworkFlops {
        train_per_image: macs.train_flops_per_image(),
        encode: macs.encode_flops(),
        encode_decode: macs.encode_decode_flops(),
    };
    let peak = (!args.cuda).then(|| {
        ctx.say("measuring this CPU's peak with an FMA loop ...");
        crate::kernels::peak::measure(
            kernels,
            rayon::current_num_threads(),
            Duration::from_millis(1500),
        )
    });
    let of = |torch: bool| -> Option<NetworkFigures> {
        Some(NetworkFigures {
            train_images_per_s: figures(&train, torch)?,
            encode_ms: figures(&encode, torch)?,
            encode_decode_ms: figures(&full, torch)?,
        })
    };
    let (dce, torch) = (of(false).unwrap_or_default(), of(true));
    Ok(Report {
        dce_gflops: NetworkGflops::of(&dce, &flops),
        torch_gflops: torch.as_ref().map(|t| NetworkGflops::of(t, &flops)),
        flops,
        peak,
        kernels,
        torch_cpu_capability,
        device: crate::model::device_name(&dev),
        batch: args.batch,
        steps: args.steps,
        latent: args.latent,
        preset: preset.name(),
        input: arch.input,
        threads: rayon::current_num_threads(),
        layers,
        dce,
        torch,
        train_ratio: ratio(&train),
        encode_ratio: ratio(&encode),
        encode_decode_ratio: ratio(&full),
        rounds,
        torch_note,
    })
}

/// The convolutions of `arch` as the per-layer table times them (the fully connected layers
/// are left out: they are a few per cent of a step).
fn layer_specs(arch: &Architecture) -> anyhow::Result<Vec<LayerSpec>> {
    let mut specs = Vec::new();
    for c in arch.encoder_convs() {
        if !(c.pad[0].is_symmetric() && c.pad[1].is_symmetric()) {
            bail!(
                "{}: padding {:?} is asymmetric, which the per-layer table does not time (pass --no-layers)",
                c.name,
                c.pad
            );
        }
        specs.push(LayerSpec {
            name: c.name,
            transposed: false,
            in_channels: c.in_channels,
            out_channels: c.out_channels,
            kernel: (c.kernel, c.kernel),
            stride: (c.stride, c.stride),
            padding: (c.pad[0].before, c.pad[1].before),
            output_padding: (0, 0),
            input: c.input,
            // The network's input needs no gradient.
            input_grad: c.name != arch.encoder.conv0.name,
        });
    }
    for c in arch.decoder_deconvs() {
        specs.push(LayerSpec {
            name: c.name,
            transposed: true,
            in_channels: c.in_channels,
            out_channels: c.out_channels,
            kernel: (c.kernel, c.kernel),
            stride: (c.stride, c.stride),
            padding: (c.padding, c.padding),
            output_padding: c.output_padding,
            input: c.input,
            input_grad: true,
        });
    }
    Ok(specs)
}

/// Training images/s at `args.batch` and the batch-1 encode latencies of the network `arch`.
fn network_figures(
    args: &Args,
    arch: &Architecture,
    dev: &Device,
) -> anyhow::Result<NetworkFigures> {
    let dev = dev.clone();
    let arch = arch.clone();
    let (h, w) = arch.input;
    let vars: Vec<(String, Var)> = Network::init_params(&arch, 0, &dev)?
        .into_iter()
        .map(|(n, t)| Ok((n, Var::from_tensor(&t)?)))
        .collect::<candle_core::Result<_>>()?;
    let net = Network::new(
        arch,
        vars.iter()
            .map(|(n, v)| (n.clone(), v.as_tensor().clone()))
            .collect(),
    )?;
    let mut opt = Adam::new(
        vars,
        AdamConfig {
            lr: 1e-4,
            ..Default::default()
        },
    )?;
    let x = Tensor::rand(0f32, 1f32, (args.batch, 1, h, w), &dev)?;
    let target = Tensor::rand(0f32, 1f32, (args.batch, 1, h, w), &dev)?;
    let eps = Tensor::randn(0f32, 1f32, (args.batch, args.latent), &dev)?;
    let mut step = || -> anyhow::Result<()> {
        crate::kernels::on_workers(|| -> anyhow::Result<()> {
            let loss = net.loss(&x, &target, Some(&eps), LossWeights::symmetric(3.0))?;
            let grads = loss.total.backward()?;
            opt.step(&grads)?;
            Ok(())
        })
    };
    step()?;
    dev.synchronize()?;
    let t0 = Instant::now();
    for _ in 0..args.steps {
        step()?;
    }
    // A GPU runs the queued work asynchronously: the time counts once it is done.
    dev.synchronize()?;
    let train_images_per_s = (args.batch * args.steps) as f64 / t0.elapsed().as_secs_f64();

    let x1 = x.narrow(0, 0, 1)?;
    let budget = Duration::from_secs(5);
    let runs = args.runs.max(20);
    let mut err = None;
    let encode = measure(runs, budget, || {
        if let Err(e) = net.encode(&x1).and_then(|_| Ok(dev.synchronize()?)) {
            err = Some(e);
        }
    });
    let full = measure(runs, budget, || {
        if let Err(e) = net
            .encode(&x1)
            .and_then(|(m, _)| net.decode(&m))
            .and_then(|_| Ok(dev.synchronize()?))
        {
            err = Some(e);
        }
    });
    if let Some(e) = err {
        return Err(e.into());
    }
    Ok(NetworkFigures {
        train_images_per_s,
        encode_ms: encode.median_ms,
        encode_decode_ms: full.median_ms,
    })
}

/// The CPU capability PyTorch picked (None when it cannot say).
fn torch_capability(python: &str) -> Option<String> {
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
fn torch_missing(python: &str) -> Option<String> {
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
fn torch_layer_times(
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
fn torch_network(python: &str, dir: &Path, args: &Args) -> anyhow::Result<NetworkFigures> {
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

fn opt_ms(v: Option<f64>) -> String {
    v.map(|v| format!("{v:9.1}"))
        .unwrap_or_else(|| format!("{:>9}", "-"))
}

fn opt_ratio(v: Option<f64>) -> String {
    v.map(|v| format!("{v:6.2}"))
        .unwrap_or_else(|| format!("{:>6}", "-"))
}

/// The report as text tables (medians in ms).
pub fn render(r: &Report) -> String {
    let mut s = String::new();
    use std::fmt::Write as _;
    if !r.layers.is_empty() {
        let _ = writeln!(
            s,
            "Per layer, batch {} (median ms; ratio = dce / PyTorch, lower is faster)",
            r.batch
        );
        let _ = writeln!(
            s,
            "{:13} {:>14} {:>6} | {:>9} {:>9} | {:>9} {:>9} | {:>9} {:>9} | {:>6} {:>6}",
            "layer",
            "output",
            "GMAC",
            "dce fwd",
            "dce bwd",
            "candle f",
            "candle b",
            "torch fwd",
            "torch bwd",
            "fwd x",
            "bwd x"
        );
        let (mut sum_f, mut sum_b, mut sum_tf, mut sum_tb) = (0.0, 0.0, 0.0, 0.0);
        for row in &r.layers {
            let (f, b) = (
                row.kernels.forward.median_ms,
                row.kernels.backward.median_ms,
            );
            sum_f += f;
            sum_b += b;
            sum_tf += row.torch_forward_ms.unwrap_or(0.0);
            sum_tb += row.torch_backward_ms.unwrap_or(0.0);
            let out = format!(
                "{}x{}x{}",
                row.layer.out_channels, row.output.0, row.output.1
            );
            let _ = writeln!(
                s,
                "{:13} {:>14} {:6.2} | {:9.1} {:9.1} | {} {} | {} {} | {} {}",
                row.layer.name,
                out,
                row.gmac,
                f,
                b,
                opt_ms(row.candle.as_ref().map(|c| c.forward.median_ms)),
                opt_ms(row.candle.as_ref().map(|c| c.backward.median_ms)),
                opt_ms(row.torch_forward_ms),
                opt_ms(row.torch_backward_ms),
                opt_ratio(row.torch_forward_ms.map(|t| f / t)),
                opt_ratio(row.torch_backward_ms.map(|t| b / t)),
            );
        }
        let has_torch = r.layers.iter().any(|l| l.torch_forward_ms.is_some());
        let _ = writeln!(
            s,
            "{:13} {:>14} {:>6} | {:9.1} {:9.1} | {:>9} {:>9} | {} {} | {} {}",
            "total",
            "",
            "",
            sum_f,
            sum_b,
            "",
            "",
            opt_ms(has_torch.then_some(sum_tf)),
            opt_ms(has_torch.then_some(sum_tb)),
            opt_ratio(has_torch.then(|| sum_f / sum_tf)),
            opt_ratio(has_torch.then(|| sum_b / sum_tb)),
        );
        let _ = writeln!(s);
    }
    let _ = writeln!(
        s,
        "{} network ({}x{}, latent {}) on {}, {} threads, dce kernels: {}{}",
        if r.preset == "paper" {
            "Paper"
        } else {
            "Derived"
        },
        r.input.0,
        r.input.1,
        r.latent,
        r.device,
        r.threads,
        r.kernels,
        r.torch_cpu_capability
            .as_ref()
            .map(|c| format!(", PyTorch CPU capability: {c}"))
            .unwrap_or_default()
    );
    let _ = writeln!(
        s,
        "{:34} {:>10} {:>10} {:>8}",
        "", "dce", "PyTorch", "ratio"
    );
    let t = r.torch.as_ref();
    let line =
        |s: &mut String, what: &str, a: f64, b: Option<f64>, ratio: Option<f64>, unit: &str| {
            let b = b
                .map(|v| format!("{v:10.2}"))
                .unwrap_or_else(|| format!("{:>10}", "-"));
            let _ = writeln!(
                s,
                "{:34} {:10.2} {} {}  {unit}",
                what,
                a,
                b,
                opt_ratio(ratio)
            );
        };
    line(
        &mut s,
        &format!("training, batch {} (images/s)", r.batch),
        r.dce.train_images_per_s,
        t.map(|t| t.train_images_per_s),
        r.train_ratio,
        "(>= 1 is faster)",
    );
    line(
        &mut s,
        "encode, batch 1 (ms)",
        r.dce.encode_ms,
        t.map(|t| t.encode_ms),
        r.encode_ratio,
        "(<= 1 is faster)",
    );
    line(
        &mut s,
        "encode + decode, batch 1 (ms)",
        r.dce.encode_decode_ms,
        t.map(|t| t.encode_decode_ms),
        r.encode_decode_ratio,
        "(<= 1 is faster)",
    );
    let gflop = |f: u64| f as f64 / 1e9;
    let _ = writeln!(
        s,
        "work (convolutions and dense layers): training {:.2} GFLOP per image, encode {:.2} GFLOP, encode + decode {:.2} GFLOP",
        gflop(r.flops.train_per_image),
        gflop(r.flops.encode),
        gflop(r.flops.encode_decode)
    );
    if let Some(p) = &r.peak {
        let _ = writeln!(
            s,
            "this CPU's peak: {:.1} GFLOP/s ({} thread(s) x {} FMA loop, {} lanes; {} GFLOP/s each)",
            p.gflops,
            p.threads,
            p.isa,
            p.lanes,
            p.per_thread_gflops
                .iter()
                .map(|g| format!("{g:.1}"))
                .collect::<Vec<_>>()
                .join(" + ")
        );
    }
    let share = |g: &NetworkGflops| r.peak_share(g);
    let cell = |g: f64, sh: Option<f64>| match sh {
        Some(sh) => format!("{g:8.1} ({:4.1} %)", 100.0 * sh),
        None => format!("{g:8.1}         "),
    };
    let _ = writeln!(
        s,
        "{:34} {:>17} {:>17}",
        "GFLOP/s (share of peak)", "dce", "PyTorch"
    );
    type Pick = fn(&NetworkGflops) -> f64;
    let rows: [(&str, Pick); 3] = [
        ("training", |g| g.train),
        ("encode, batch 1", |g| g.encode),
        ("encode + decode, batch 1", |g| g.encode_decode),
    ];
    for (what, pick) in rows {
        let d = cell(pick(&r.dce_gflops), share(&r.dce_gflops).map(|x| pick(&x)));
        let t = r
            .torch_gflops
            .as_ref()
            .map(|t| cell(pick(t), share(t).map(|x| pick(&x))))
            .unwrap_or_else(|| format!("{:>17}", "-"));
        let _ = writeln!(s, "{what:34} {d} {t}");
    }
    if r.rounds.len() > 1 {
        let _ = writeln!(
            s,
            "(medians of {} rounds; each round dce then PyTorch: training images/s, encode ms, encode+decode ms)",
            r.rounds.len()
        );
        for (i, (d, t)) in r.rounds.iter().enumerate() {
            let torch = t
                .as_ref()
                .map(|t| {
                    format!(
                        "  |  PyTorch {:6.2} {:6.2} {:6.2}",
                        t.train_images_per_s, t.encode_ms, t.encode_decode_ms
                    )
                })
                .unwrap_or_default();
            let _ = writeln!(
                s,
                "  round {:2}: dce {:6.2} {:6.2} {:6.2}{torch}",
                i + 1,
                d.train_images_per_s,
                d.encode_ms,
                d.encode_decode_ms
            );
        }
    }
    if let Some(note) = &r.torch_note {
        let _ = writeln!(s, "PyTorch not run: {note}");
    }
    s
}

fn summary(r: &Report) -> String {
    match (r.train_ratio, r.encode_ratio, r.encode_decode_ratio) {
        (Some(t), Some(e), Some(f)) => format!(
            "dce vs PyTorch: training {:.2}x the images/s, encode {:.2}x and encode+decode {:.2}x the latency",
            t, e, f
        ),
        _ => format!(
            "training {:.2} images/s, encode {:.2} ms, encode+decode {:.2} ms",
            r.dce.train_images_per_s, r.dce.encode_ms, r.dce.encode_decode_ms
        ),
    }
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

    #[test]
    fn the_paper_architecture_gives_the_paper_layer_table() {
        let arch = Architecture::derive(270, 480, 32).unwrap();
        let json = |v: Vec<LayerSpec>| serde_json::to_value(v).unwrap();
        assert_eq!(
            json(layer_specs(&arch).unwrap()),
            json(crate::kernels::bench::paper_layers())
        );
        // The small preset's table: the same 14 layers at its derived shapes.
        let small = layer_specs(&Architecture::derive(135, 240, 32).unwrap()).unwrap();
        assert_eq!(small.len(), 14);
        assert_eq!((small[0].input, small[13].input), ((135, 240), (72, 121)));
    }

    #[test]
    fn medians_of_odd_and_even_counts() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 2.0, 3.0]), 2.5);
        assert_eq!(median(vec![]), 0.0);
    }
}
