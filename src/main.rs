use clap::Parser;

fn main() -> std::process::ExitCode {
    dce::kernels::no_spinning_candle_workers();
    let code = dce::cli::Cli::parse().run();
    // What a run cost in object storage reads (for measuring; see docs/object-storage.md).
    #[cfg(feature = "remote")]
    if std::env::var_os("DCE_REMOTE_STATS").is_some() {
        let (requests, bytes) = dce::storage::remote::stats();
        eprintln!("dce remote reads: {requests} requests, {bytes} bytes");
    }
    code
}
