//! One module per subcommand, each the story of that command. Handlers take their
//! arguments and the global [`Context`] and return an [`Outcome`] or an error; `cli.rs` parses
//! the command line and calls them (this module does not know it).

use crate::RangeLimits;

pub mod adapt;
pub mod args;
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

    /// The reading options of a command's `ReadArgs` with the global ones.
    pub fn read_options(
        &self,
        read: &crate::log::ReadArgs,
    ) -> anyhow::Result<crate::log::ReadOptions> {
        read.to_options(self.limits, self.strict, self.recover)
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

impl Outcome {
    /// [`Outcome::LostData`] when something was `lost`, else [`Outcome::Success`].
    pub fn lost_if(lost: bool) -> Self {
        if lost {
            Outcome::LostData
        } else {
            Outcome::Success
        }
    }
}
