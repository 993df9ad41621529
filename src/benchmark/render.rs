//! The benchmark [`Report`] as text: the per-layer table, the whole-network figures, FLOPs,
//! GFLOP/s and the share of peak, each round.

use super::{NetworkGflops, Report};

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
        if let Some(one) = r.peak_one_thread.as_ref().filter(|o| o.gflops > 0.0) {
            let cores = p.gflops / one.gflops;
            let _ = writeln!(
                s,
                "  {:.2}x the loop on one thread ({:.1} GFLOP/s){}",
                cores,
                one.gflops,
                if cores < 0.8 * p.threads as f64 {
                    format!(
                        ": this process had about {cores:.1} cores' worth of the {} it asked for \
                         while it measured (other processes, or a shared machine), so the figures above may be low",
                        p.threads
                    )
                } else {
                    String::new()
                }
            );
        }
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

/// One line: dce against PyTorch as ratios, or dce's own figures when PyTorch did not run.
pub fn summary(r: &Report) -> String {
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
