//! The one error type of midl-core: bad data and numerical failure, never shape bugs (those
//! panic, being programming errors).

use std::path::PathBuf;

/// What can go wrong in midl-core at run time.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Sinkhorn iterations stopped before both marginals were met.
    #[error(
        "Sinkhorn did not converge: marginal error {marginal_error:.3e} after {iterations} \
         iterations (tolerance {tolerance:.1e})"
    )]
    SinkhornNotConverged {
        iterations: usize,
        marginal_error: f64,
        tolerance: f64,
    },
    /// An input is outside the values an operation accepts (a negative probability mass, ...).
    #[error("{what}")]
    InvalidInput { what: String },
    /// A value that must be finite is not.
    #[error("{what} is not finite")]
    NonFinite { what: String },
    /// A checkpoint file could not be read or written.
    // The OS error is the source, not part of the message: a chain of errors printed with its
    // sources says it once.
    #[error("checkpoint {path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The checkpoint is not a valid safetensors file (truncated, bad header, ...).
    #[error("checkpoint {path} is corrupt or truncated: {reason}")]
    CorruptCheckpoint { path: PathBuf, reason: String },
    /// The checkpoint lacks a parameter the store expects.
    #[error("checkpoint {path} has no tensor named `{name}`")]
    MissingTensor { path: PathBuf, name: String },
    /// The checkpoint has a tensor the store does not know.
    #[error("checkpoint {path} has a tensor `{name}` that the model does not have")]
    UnexpectedTensor { path: PathBuf, name: String },
    /// A tensor has another shape than the parameter it is loaded into.
    #[error(
        "checkpoint {path}: tensor `{name}` has shape {found:?}, the model expects {expected:?}"
    )]
    ShapeMismatch {
        path: PathBuf,
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    /// A tensor has another dtype than the store's scalar.
    #[error("checkpoint {path}: tensor `{name}` has dtype {found}, the model expects {expected}")]
    DtypeMismatch {
        path: PathBuf,
        name: String,
        expected: String,
        found: String,
    },
}

/// Result with midl-core's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
