//! The one error type of midl-envs: bad data at run time (an action, a state, a task name, a
//! config value). Wrong buffer lengths are programming errors and panic instead.

/// What can go wrong in midl-envs at run time.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// A task name that the environment does not define.
    #[error("unknown task `{name}` for environment `{env}`; valid tasks: {}", valid.join(", "))]
    UnknownTask {
        /// The environment's name.
        env: String,
        /// The name that was asked for.
        name: String,
        /// Every task the environment defines.
        valid: Vec<String>,
    },
    /// An action coordinate that is NaN, infinite or outside the action bounds.
    #[error("action[{index}] = {value} is not a finite number in [{low}, {high}]")]
    InvalidAction {
        /// Which coordinate of the action.
        index: usize,
        /// The value that was given.
        value: f64,
        /// The coordinate's lower bound.
        low: f64,
        /// The coordinate's upper bound.
        high: f64,
    },
    /// A state coordinate given to `set_state` that the environment cannot take.
    #[error("state[{index}] = {value} is invalid: {reason}")]
    InvalidState {
        /// Which coordinate of the state.
        index: usize,
        /// The value that was given.
        value: f64,
        /// Why it was refused.
        reason: String,
    },
    /// A config value outside its documented range.
    #[error("invalid config value `{key}` = {value}: {reason}")]
    InvalidConfig {
        /// The config key, as written in a config file.
        key: String,
        /// The value that was given, formatted.
        value: String,
        /// The documented range it violates.
        reason: String,
    },
    /// A domain of the registry that this build cannot make: its cargo feature is off, or the
    /// files it loads at run time are missing.
    #[error("`env.domain` = \"{domain}\" cannot be built: {reason}")]
    Unavailable {
        /// The domain's name.
        domain: String,
        /// Why, and how to make it available.
        reason: String,
    },
    /// An input file that cannot be used (a rollout's actions), with what is wrong in it.
    #[error("{0}")]
    InvalidInput(String),
    /// `step` was called before the first `reset`, or after the episode ended.
    #[error("step called before reset or after the episode ended (terminated or truncated); call reset first")]
    NeedsReset,
}

/// Result with midl-envs' [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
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

    /// The first non-finite coordinate of a state given to `set_state`, as an
    /// [`Error::InvalidState`]; `Ok` when every coordinate is finite.
    pub fn check_finite_state(state: &[f64]) -> Result<()> {
        match state.iter().position(|v| !v.is_finite()) {
            Some(index) => Err(Error::InvalidState {
                index,
                value: state[index],
                reason: "must be finite".into(),
            }),
            None => Ok(()),
        }
    }
}
