//! One module per subcommand, each the story of that command. Handlers take their
//! arguments and the global [`Context`] and return an [`Outcome`] or an error.

use std::process::ExitCode;

use crate::cli::{Cli, Command, GlobalArgs};
use crate::RangeLimits;

pub mod adapt;
pub mod batch;
pub mod bench;
pub mod calibrate;
pub mod collide;
pub mod completions;
pub mod convert;
pub mod curves;
pub mod dataset;
pub mod demo;
pub mod encode;
pub mod export;
pub mod import_weights;
pub mod info;
pub mod score;
pub mod synth;
pub mod train;
#[cfg(feature = "rerun")]
pub mod view;

/// Global options, resolved once.
#[derive(Debug, Clone)]
pub struct Context {
    pub limits: RangeLimits,
    pub strict: bool,
    pub recover: bool,
    pub quiet: bool,
}

impl Context {
    pub fn from_args(g: &GlobalArgs) -> anyhow::Result<Self> {
        if !(g.min_range >= 0.0 && g.max_range > g.min_range && g.max_range.is_finite()) {
            anyhow::bail!(
                "--min-range {} / --max-range {}: need 0 <= min < max, both finite",
                g.min_range,
                g.max_range
            );
        }
        Ok(Context {
            limits: RangeLimits {
                min_m: g.min_range,
                max_m: g.max_range,
            },
            strict: g.strict,
            recover: g.recover,
            quiet: g.quiet,
        })
    }

    /// A progress bar on stderr when it is a terminal and not `--quiet`; hidden otherwise.
    pub fn progress(&self, len: Option<u64>, what: &str) -> indicatif::ProgressBar {
        use std::io::IsTerminal;
        if self.quiet || !std::io::stderr().is_terminal() {
            return indicatif::ProgressBar::hidden();
        }
        let pb = match len {
            Some(n) => indicatif::ProgressBar::new(n),
            None => indicatif::ProgressBar::new_spinner(),
        };
        let style = indicatif::ProgressStyle::with_template(
            "{spinner} {msg:12} [{elapsed_precise}] {wide_bar} {pos}/{len} ({per_sec}, eta {eta})",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
        pb.set_style(style);
        pb.set_message(what.to_string());
        pb
    }

    /// A line for the user on stderr, unless `--quiet`.
    pub fn say(&self, text: impl AsRef<str>) {
        if !self.quiet {
            eprintln!("{}", text.as_ref());
        }
    }

    /// A warning on stderr, even with `--quiet`: something the user must not miss.
    pub fn warn(&self, text: impl AsRef<str>) {
        eprintln!("{}", text.as_ref());
    }
}

/// Library functions say what they do through the command's context: its `--quiet` and its
/// terminal check.
impl crate::progress::Progress for Context {
    fn say(&self, text: &str) {
        Context::say(self, text);
    }

    fn bar(&self, len: Option<u64>, what: &str) -> indicatif::ProgressBar {
        self.progress(len, what)
    }
}

/// How a command that did not fail ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Success,
    /// Finished, but some input could not be read (`--recover`) or frames were skipped: exit code 3.
    LostData,
}

/// Exit codes: 0 success, 1 error, 2 usage (clap), 3 finished but lost data.
pub fn run(cli: Cli) -> ExitCode {
    // A bad DCE_KERNELS is reported before any work starts, not deep inside the first kernel.
    let result = crate::kernels::Isa::selected()
        .map_err(anyhow::Error::from)
        .and_then(|_| Context::from_args(&cli.global))
        .and_then(|ctx| dispatch(&cli.command, &ctx));
    match result {
        Ok(Outcome::Success) => ExitCode::SUCCESS,
        Ok(Outcome::LostData) => ExitCode::from(3),
        Err(e) => {
            eprintln!("error: {e:#}");
            if e.downcast_ref::<crate::Error>()
                .is_some_and(|e| matches!(e, crate::Error::Interrupted))
            {
                return ExitCode::from(130);
            }
            ExitCode::FAILURE
        }
    }
}

fn dispatch(command: &Command, ctx: &Context) -> anyhow::Result<Outcome> {
    match command {
        Command::Demo(a) => demo::run(a, ctx),
        Command::Info(a) => info::run(a, ctx),
        Command::Synth(a) => synth::run(a, ctx),
        Command::Collide(a) => collide::run(a, ctx),
        Command::Convert(a) => convert::run(a, ctx),
        Command::Dataset(a) => dataset::run(a, ctx),
        Command::Train(a) => train::run(a, ctx),
        Command::Calibrate(a) => calibrate::run(a, ctx),
        Command::Adapt(a) => adapt::run(a, ctx),
        Command::Curves(a) => curves::run(a, ctx),
        Command::Export(a) => export::run(a, ctx),
        Command::Encode(a) => encode::run(a, ctx),
        Command::ImportWeights(a) => import_weights::run(a, ctx),
        Command::Score(a) => score::run(a, ctx),
        #[cfg(feature = "rerun")]
        Command::View(a) => view::run(a, ctx),
        Command::Bench(a) => bench::run(a, ctx),
        Command::Completions(a) => completions::completions(a, ctx),
        Command::Man(a) => completions::man(a, ctx),
    }
}
