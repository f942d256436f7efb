//! The one error type of overlapd's library. Every layer returns it; the API edges map it to
//! gRPC codes and HTTP statuses in exactly one function each, with exhaustive matches.

use std::path::PathBuf;

/// A `Result` whose error is [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in overlapd, phrased for the person who sent the input.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The input (a scan, an image, a request field) is malformed; `input` names it.
    #[error("{input}: {problem}")]
    InvalidInput { input: String, problem: String },
    /// A weights file is unusable: missing tensors, wrong shapes, an unsupported format.
    #[error("weights {source_name}: {problem}")]
    Weights { source_name: String, problem: String },
    /// Reading or writing a file failed. (The OS error is in the message, not also a `source`,
    /// so `{:#}` chains print it once.)
    #[error("{}: {cause}", path.display())]
    Io { path: PathBuf, cause: std::io::Error },
    /// A named thing (map, place) does not exist.
    #[error("{what} not found")]
    NotFound { what: String },
    /// A named thing exists already.
    #[error("{what} already exists")]
    AlreadyExists { what: String },
    /// The server is not in a state to do this (for example no weights loaded).
    #[error("{0}")]
    FailedPrecondition(String),
    /// Descriptors from another model or preprocessing than the map's.
    #[error("fingerprint mismatch: map {map} was built with {expected}, this descriptor comes from {found}")]
    FingerprintMismatch { map: String, expected: String, found: String },
    /// A bounded queue is full; try again later.
    #[error("{0}")]
    ResourceExhausted(String),
    /// The store cannot be reached now (PostgreSQL down or restarting); the call can be retried.
    #[error("store unavailable, retry: {0}")]
    Unavailable(String),
    /// The store failed or holds data this build cannot read.
    #[error("store: {0}")]
    Store(String),
    /// A bug or an unexpected condition; the message is for the logs.
    #[error("internal error: {0}")]
    Internal(String),
}

/// A client-supplied name as messages show it: as is when short and plain, quoted when it holds
/// spaces or control characters, cut at 64 characters (with its length) when longer.
pub fn shown(name: &str) -> String {
    if name.len() <= 64 && !name.is_empty() && name.bytes().all(|b| b.is_ascii_graphic()) {
        name.to_string()
    } else if name.chars().count() <= 64 {
        format!("{name:?}")
    } else {
        format!("{:?}... ({} bytes)", name.chars().take(64).collect::<String>(), name.len())
    }
}

impl Error {
    /// An [`Error::InvalidInput`] naming `input`.
    pub fn invalid(input: impl Into<String>, problem: impl Into<String>) -> Self {
        Error::InvalidInput { input: input.into(), problem: problem.into() }
    }

    /// An [`Error::Weights`] naming the weights source.
    pub fn weights(source_name: impl Into<String>, problem: impl Into<String>) -> Self {
        Error::Weights { source_name: source_name.into(), problem: problem.into() }
    }

    /// An [`Error::Io`] for `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), cause: source }
    }
}
