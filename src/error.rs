//! Errors as values. Every variant that concerns a log names the file, and where it
//! is known the topic and the log time, so a user can find the bad record.

use std::path::PathBuf;

/// Result with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in the library.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written.
    // The io error is part of the message, not a `source`: a chain printed with `{:#}` would
    // say it twice ("no such file or folder: no such file or folder").
    #[error("{}: {error}", path.display())]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    /// The container (MCAP, bag) is damaged or not what it claims to be.
    #[error("{}: {reason}", path.display())]
    Log { path: PathBuf, reason: String },
    /// One message could not be decoded.
    #[error("{}: topic {topic} at log time {log_time_ns} ns: {reason}", path.display())]
    Message {
        path: PathBuf,
        topic: String,
        log_time_ns: u64,
        reason: String,
    },
    /// Bytes that do not decode as the message type (no log context yet: the reader adds it).
    #[error("{0}")]
    Decode(String),
    /// The user asked for something that cannot be done as asked; the text says how to fix it.
    #[error("{0}")]
    Usage(String),
    /// A model file or tensor problem.
    #[error("{0}")]
    Model(String),
    /// The run was interrupted (Ctrl-C or SIGTERM); no partial output was left.
    #[error("interrupted")]
    Interrupted,
}

impl Error {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            error: source,
        }
    }
    pub fn log(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        Error::Log {
            path: path.into(),
            reason: reason.into(),
        }
    }
    pub fn decode(reason: impl Into<String>) -> Self {
        Error::Decode(reason.into())
    }
    pub fn usage(reason: impl Into<String>) -> Self {
        Error::Usage(reason.into())
    }
}

impl From<candle_core::Error> for Error {
    fn from(e: candle_core::Error) -> Self {
        Error::Model(e.to_string())
    }
}
