//! Ctrl-C and SIGTERM while dce writes a file: the writers notice, return
//! [`crate::Error::Interrupted`] and their temporary file is removed, so no partial output is
//! left. While nothing is being written a signal ends the process at once (exit code 130), as
//! it would without a handler; a second signal always does.
//!
//! [`OutputGuard`]s mark the time a file is being written. Code with a handler of its own can
//! call [`request`] from it instead.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Once;

static REQUESTED: AtomicBool = AtomicBool::new(false);
static WRITING: AtomicUsize = AtomicUsize::new(0);
static INSTALL: Once = Once::new();

/// Whether an interrupt asked the running work to stop.
pub fn requested() -> bool {
    REQUESTED.load(Ordering::Relaxed)
}

/// Asks the running work to stop (what the signal handler does).
pub fn request() {
    REQUESTED.store(true, Ordering::Relaxed);
}

/// Installs the signal handler once per process. If another handler is installed already, it
/// is kept (it can call [`request`]).
pub fn install() {
    INSTALL.call_once(|| {
        let _ = ctrlc::set_handler(|| {
            if WRITING.load(Ordering::SeqCst) == 0 || REQUESTED.swap(true, Ordering::SeqCst) {
                std::process::exit(130);
            }
        });
    });
}

/// Held while an output file is being written: signals then stop the work instead of the
/// process, so the temporary file can be removed.
#[derive(Debug)]
pub struct OutputGuard(());

impl OutputGuard {
    pub fn new() -> Self {
        install();
        WRITING.fetch_add(1, Ordering::SeqCst);
        OutputGuard(())
    }
}

impl Default for OutputGuard {
    fn default() -> Self {
        Self::new()
    }
}

impl Drop for OutputGuard {
    fn drop(&mut self) {
        WRITING.fetch_sub(1, Ordering::SeqCst);
    }
}
