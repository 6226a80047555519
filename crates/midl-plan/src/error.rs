//! The one error type of midl-plan: what a model, a plan or a setting can report at run time.
//! Shape bugs (a buffer of the wrong length, a model whose dimensions differ from the
//! planner's) are programming errors and panic.

/// What can go wrong while planning.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// The model behind a [`crate::Rollout`] failed (an environment refused a state, a network
    /// produced a non-finite value, ...); `what` is its own one-sentence message.
    #[error("rollout model failed: {what}")]
    Model {
        /// The model's own message.
        what: String,
    },
    /// A planner setting outside its documented range: a config value, or a value set at run
    /// time (`horizon`, `std_lower_bound`).
    #[error("invalid planner setting `{key}` = {value}: {reason}")]
    InvalidConfig {
        /// The key, as written in a config file.
        key: String,
        /// The value that was given, formatted.
        value: String,
        /// The documented range it violates.
        reason: String,
    },
}

impl Error {
    /// Shorthand for [`Error::Model`].
    pub fn model(what: impl Into<String>) -> Self {
        Error::Model { what: what.into() }
    }

    /// Shorthand for [`Error::InvalidConfig`].
    pub fn config(
        key: impl Into<String>,
        value: impl std::fmt::Debug,
        reason: impl Into<String>,
    ) -> Self {
        Error::InvalidConfig {
            key: key.into(),
            value: format!("{value:?}"),
            reason: reason.into(),
        }
    }
}

/// `Result` with midl-plan's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
