//! The one error type of midl-models: bad configuration, bad data and numerical failure. Shape
//! bugs panic instead, being programming errors.

/// What can go wrong in midl-models at run time.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A config value is out of its documented range.
    #[error("invalid config value `{key}` = {value}: {reason}")]
    InvalidConfig {
        /// The key, dotted as in a config file (`ensemble.sigma`).
        key: String,
        /// The offending value, as written.
        value: String,
        /// What the value must be.
        reason: String,
    },
    /// A batch row names a skill the ensemble does not have.
    #[error("batch row {row} has skill {z}, but skills run from 0 to {max} ({max} is the exploration skill z')")]
    SkillOutOfRange {
        /// The row.
        row: usize,
        /// Its skill.
        z: usize,
        /// The largest valid skill, `num_members` (the exploration skill `z'`).
        max: usize,
    },
    /// A loss or reward that must be finite is not (the parameters were left unchanged).
    #[error("{what} is not finite")]
    NonFinite {
        /// What was computed.
        what: String,
    },
    /// A failure inside midl-core (Sinkhorn not converging, a non-finite gradient norm).
    #[error(transparent)]
    Core(#[from] midl_core::Error),
}

/// Result with midl-models' [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// An [`Error::InvalidConfig`] for `key` with `value` and `reason`.
pub(crate) fn invalid(key: &str, value: impl std::fmt::Display, reason: &str) -> Error {
    Error::InvalidConfig {
        key: key.to_string(),
        value: value.to_string(),
        reason: reason.to_string(),
    }
}
