use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = dce::cli::Cli::parse();
    dce::commands::run(cli)
}
