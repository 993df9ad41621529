//! `cargo bench --bench kernels`: the same report as `dce bench` (per-layer forward/backward
//! table of the paper network at batch 16, training images/s, batch-1 encode latency), next to
//! PyTorch when python3 + torch are installed.
//!
//! Environment: DCE_BENCH_STOCK=1 adds candle's own conv ops to the table (slow);
//! DCE_BENCH_STEPS=N training steps (default 5); DCE_BENCH_JSON=1 prints JSON.

use dce::benchmark::{render, report, BenchOptions};
use dce::commands::Context;

fn main() -> anyhow::Result<()> {
    let mut args = BenchOptions {
        stock: std::env::var_os("DCE_BENCH_STOCK").is_some(),
        ..BenchOptions::default()
    };
    if let Ok(s) = std::env::var("DCE_BENCH_STEPS") {
        args.steps = s
            .parse()
            .map_err(|_| anyhow::anyhow!("DCE_BENCH_STEPS={s:?}: expected a number"))?;
    }
    let ctx = Context {
        limits: Default::default(),
        strict: false,
        recover: false,
        quiet: false,
    };
    let r = report(&args, &ctx)?;
    if std::env::var_os("DCE_BENCH_JSON").is_some() {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print!("{}", render(&r));
    }
    Ok(())
}
