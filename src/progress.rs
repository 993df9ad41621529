//! How a long-running library function (a benchmark, a dataset build, a batch of logs) tells
//! its caller what it is doing: lines for the user and progress bars. The commands pass their
//! [`crate::commands::Context`] (`--quiet`, stderr a terminal or not).

/// Where a library function's running commentary goes.
pub trait Progress {
    /// A line for the user (a command prints it on stderr unless `--quiet`).
    fn say(&self, text: &str);
    /// A progress bar counting `len` steps (a spinner for `None`), named `what`; hidden where
    /// nobody would see it.
    fn bar(&self, len: Option<u64>, what: &str) -> indicatif::ProgressBar;
}
