//! How fast the network trains and encodes on this machine (the library behind `dce bench` and
//! `cargo bench --bench kernels`): the convolutions layer by layer and the whole network, next to
//! PyTorch (`benches/dce_torch.py`, run in the same invocation when python3 and torch are
//! installed), with the ratios, the work in FLOPs and the share of this CPU's measured peak.
//! [`report`] measures, [`render`] writes the text tables, [`summary`] the one-line verdict.

use std::time::{Duration, Instant};

use anyhow::{bail, Context as _};
use candle_core::{Device, Tensor, Var};

use crate::bench_util::{measure, median};
use crate::kernels::bench::{time_layer, Implementation, LayerSpec, LayerTiming};
use crate::kernels::{Adam, AdamConfig};
use crate::model::network::LossWeights;
use crate::model::{Architecture, Network, Preset};
use crate::progress::Progress;

mod render;
mod torch;

pub use render::{render, summary};
pub use torch::parse_torch_output;
use torch::{torch_capability, torch_layer_times, torch_missing, torch_network};

/// The PyTorch model (a copy of shared/reference/dce_torch.py) and the per-layer timer.
const DCE_TORCH_PY: &str = include_str!("../../benches/dce_torch.py");
const TORCH_LAYERS_PY: &str = include_str!("../../benches/torch_layers.py");
/// The network's layer table for dce_torch.py (`--arch`), in the scripts' folder.
const ARCH_JSON: &str = "arch.json";

/// What [`report`] measures (the options of `dce bench`; `cargo bench --bench kernels` takes
/// the defaults).
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Batch size of the training step and of the per-layer table.
    pub batch: usize,
    /// Training steps timed, after one warm-up step.
    pub steps: usize,
    /// Latent size of the network.
    pub latent: usize,
    /// Input size: paper, small or WIDTHxHEIGHT ([`Preset::parse`]).
    pub preset: String,
    /// Runs per timing in the per-layer table and for the encode latency.
    pub runs: usize,
    /// Also time candle's own convolution ops per layer.
    pub stock: bool,
    /// Times the whole network this many times, alternating with PyTorch (medians reported).
    pub rounds: usize,
    /// Skip the per-layer table.
    pub no_layers: bool,
    /// Skip PyTorch even when it is installed.
    pub no_torch: bool,
    /// Python interpreter for the PyTorch comparison.
    pub python: String,
    /// The whole network on the first CUDA GPU (PyTorch too); no per-layer table.
    pub cuda: bool,
}

impl Default for BenchOptions {
    /// The defaults of `dce bench`.
    fn default() -> Self {
        BenchOptions {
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
    /// The same loop on one thread, right after: on a shared machine (a cloud VM) the cores a
    /// process is given can fall below its threads for minutes, and `peak` over this says how
    /// many there were.
    pub peak_one_thread: Option<crate::kernels::peak::PeakFlops>,
    /// `CANDLE_BARRIER_POOL_SPIN_LIMIT` as this run had it (`dce` sets "0" unless the user
    /// set it: [`crate::kernels::no_spinning_candle_workers`]); `None`: candle's default spin.
    pub candle_spin_limit: Option<String>,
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

/// Runs the benchmark described by `args`, saying what it times on `progress`.
pub fn report(args: &BenchOptions, progress: &dyn Progress) -> anyhow::Result<Report> {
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
            progress.say("timing the layers in PyTorch ...");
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
        let pb = progress.bar(Some(specs.len() as u64), "layers");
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
        progress.say(&format!("timing the network{of} ..."));
        let dce = network_figures(args, &arch, &dev)?;
        let torch = if use_torch {
            progress.say(&format!("timing the network in PyTorch{of} ..."));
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
        progress.say("measuring this CPU's peak with an FMA loop ...");
        crate::kernels::peak::measure(
            kernels,
            rayon::current_num_threads(),
            Duration::from_millis(1500),
        )
    });
    let peak_one_thread = (!args.cuda && rayon::current_num_threads() > 1)
        .then(|| crate::kernels::peak::measure(kernels, 1, Duration::from_millis(500)));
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
        peak_one_thread,
        candle_spin_limit: std::env::var(crate::kernels::CANDLE_SPIN_VAR).ok(),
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
    args: &BenchOptions,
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
            // The trainer's step (Network::loss_and_gradients).
            let (_, grads) =
                net.loss_and_gradients(&x, &target, Some(&eps), LossWeights::symmetric(3.0))?;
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

#[cfg(test)]
mod tests {
    use super::*;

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
