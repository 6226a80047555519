//! The one error type of midl-plan: what a model or a plan can report at run time. Shape bugs
//! are programming errors and panic.

/// What can go wrong while planning.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The model behind a [`crate::Rollout`] failed (an environment refused a state, a network
    /// produced a non-finite value, ...); `what` is its own one-sentence message.
    #[error("rollout model failed: {what}")]
    Model { what: String },
    /// A planner setting is outside the values it accepts.
    #[error("{what}")]
    InvalidConfig { what: String },
}

/// `Result` with midl-plan's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
