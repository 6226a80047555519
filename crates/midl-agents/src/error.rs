//! The one error type of midl-agents: bad configs, failures of the crates below, and output
//! files that cannot be written. Shape mismatches are programming errors and panic instead.

use std::path::PathBuf;

/// What can go wrong in midl-agents at run time.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A config key that no config type knows.
    #[error("unknown config key `{key}`{}", closest.as_ref().map(|c| format!("; the closest valid key is `{c}`")).unwrap_or_default())]
    UnknownKey {
        /// The key as written, as a dotted path (`env.action_bnd`).
        key: String,
        /// The valid key nearest to it in spelling, if any is near.
        closest: Option<String>,
    },
    /// A config value of the wrong type or outside its documented range.
    #[error("config key `{key}`: {reason}")]
    InvalidConfig {
        /// The key as a dotted path (`env.winds`, `agent.lr`).
        key: String,
        /// What is wrong with its value, as a sentence fragment.
        reason: String,
    },
    /// The config file is not valid TOML.
    #[error("the config is not valid TOML: {0}")]
    Toml(String),
    /// A `--set key=value` override that cannot be applied.
    #[error("override `{text}`: {reason}")]
    BadOverride {
        /// The override as given.
        text: String,
        /// Why it cannot be applied.
        reason: String,
    },
    /// The environment refused something at run time.
    #[error(transparent)]
    Env(#[from] midl_envs::Error),
    /// A numerical failure in midl-core (a non-finite value, Sinkhorn not converged).
    #[error(transparent)]
    Core(#[from] midl_core::Error),
    /// A failure in the models (a non-finite loss, a matching that did not converge).
    #[error(transparent)]
    Models(#[from] midl_models::Error),
    /// A training quantity became NaN or infinite.
    #[error("{what} is not finite")]
    NonFinite {
        /// Which quantity (`critic loss`, `intrinsic reward`).
        what: &'static str,
    },
    /// An error during training, with the environment step at which it happened and the
    /// config keys that govern the computation that failed.
    #[error("at step {step}{}", likely_keys(likely))]
    AtStep {
        /// The environment step.
        step: usize,
        /// The config keys likely at fault (a learning rate, a reward's table), most likely
        /// first; empty when none is.
        likely: Vec<String>,
        /// What went wrong.
        #[source]
        source: Box<Error>,
    },
    /// A run that failed during training (a non-finite value, an environment's refusal): its
    /// `result.json` records the failure, and its last checkpoint stays as it was.
    #[error("the run failed ({} records it{})", path.display(), checkpoint.map(|s| format!("; its checkpoint of step {s} stays")).unwrap_or_default())]
    RunFailed {
        /// The `result.json` written.
        path: PathBuf,
        /// The step of the last checkpoint, if the run wrote one.
        checkpoint: Option<usize>,
        /// What went wrong.
        #[source]
        source: Box<Error>,
    },
    /// A checkpoint file that is truncated, corrupt, or of another run.
    #[error("checkpoint {path}: {reason}")]
    Checkpoint {
        /// The file.
        path: PathBuf,
        /// What is wrong with it, as a sentence fragment.
        reason: String,
    },
    /// A run folder that cannot be resumed (no config, or already finished).
    #[error("cannot resume {path}: {reason}")]
    Resume {
        /// The run folder.
        path: PathBuf,
        /// Why, as a sentence fragment.
        reason: String,
    },
    /// The run stopped because [`RunControl::stop`](crate::RunControl::stop) was set, after
    /// writing a checkpoint at `step`: `midl pretrain --resume` (or `finetune --resume`) of its
    /// folder continues it to the bytes of a run never stopped.
    #[error("stopped on request at step {step}, checkpoint written to {}", path.display())]
    Stopped {
        /// The checkpoint folder.
        path: PathBuf,
        /// The environment steps done.
        step: usize,
    },
    /// An output folder that a run may not write into (it holds a run, or another process
    /// writes there).
    #[error("output folder {}: {reason}", path.display())]
    OutFolder {
        /// The folder.
        path: PathBuf,
        /// Why, and what to do instead, as a sentence fragment.
        reason: String,
    },
    /// An output file or folder could not be written.
    // The OS error is the source, not part of the message, so that midl says it once.
    #[error("writing {path}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// What the operating system said.
        #[source]
        source: std::io::Error,
    },
}

/// `err` and its causes, joined by `: `, as the `midl` binary prints them.
pub fn error_chain(err: &dyn std::error::Error) -> String {
    let mut text = err.to_string();
    let mut source = err.source();
    while let Some(e) = source {
        text.push_str(": ");
        text.push_str(&e.to_string());
        source = e.source();
    }
    text
}

/// The tail of [`Error::AtStep`]'s message naming `keys`.
fn likely_keys(keys: &[String]) -> String {
    match keys {
        [] => String::new(),
        [key] => format!(" (the key likely at fault: `{key}`)"),
        _ => format!(
            " (the keys likely at fault: {})",
            keys.iter()
                .map(|k| format!("`{k}`"))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// Result with midl-agents' [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// Shorthand for [`Error::InvalidConfig`]. Line breaks in the key or the reason (a
    /// multi-line string value quoted in it) are written as `\n`, so the error stays one line.
    pub fn config(key: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::InvalidConfig {
            key: one_line(&key.into()),
            reason: one_line(&reason.into()),
        }
    }

    /// Whether the error is a failure of the run's computation (a non-finite value, a
    /// matching that did not converge, an environment's refusal) rather than of its files or
    /// of a stop request: such a run fails the same way again from its checkpoint.
    pub fn is_run_failure(&self) -> bool {
        // A file that cannot be written (a full disk) is no failure of the computation: the
        // run continues from its checkpoint once the file can be written.
        fn numerical(e: &midl_core::Error) -> bool {
            matches!(
                e,
                midl_core::Error::NonFinite { .. } | midl_core::Error::SinkhornNotConverged { .. }
            )
        }
        match self {
            Error::AtStep { source, .. } => source.is_run_failure(),
            Error::NonFinite { .. } => true,
            Error::Core(e) => numerical(e),
            Error::Models(midl_models::Error::NonFinite { .. }) => true,
            Error::Models(midl_models::Error::Core(e)) => numerical(e),
            Error::Env(e) => matches!(
                e,
                midl_envs::Error::InvalidAction { .. } | midl_envs::Error::InvalidState { .. }
            ),
            _ => false,
        }
    }

    /// The config key this error is about, if it is about one.
    pub fn key(&self) -> Option<&str> {
        match self {
            Error::UnknownKey { key, .. } | Error::InvalidConfig { key, .. } => Some(key),
            _ => None,
        }
    }
}

/// `text` with its line breaks written as `\n` and `\r`: a config's keys and values quoted in
/// an error, which is one line.
pub(crate) fn one_line(text: &str) -> String {
    text.replace('\r', "\\r").replace('\n', "\\n")
}

/// A models config error with its key (midl-models already writes the full key).
pub(crate) fn models_key(err: midl_models::Error) -> Error {
    match err {
        midl_models::Error::InvalidConfig { key, value, reason } => {
            Error::config(key, format!("{value}: {reason}"))
        }
        other => Error::Models(other),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_value_no_longer_finite_fails_the_run_and_a_file_that_cannot_be_written_does_not() {
        let at = |source: Error| Error::AtStep {
            step: 7,
            likely: vec!["agent.lr".into()],
            source: Box::new(source),
        };
        assert!(at(Error::NonFinite {
            what: "critic loss"
        })
        .is_run_failure());
        let nan = midl_models::Error::NonFinite {
            what: "the TOLD model loss (NaN)".into(),
        };
        assert!(at(Error::Models(nan)).is_run_failure());
        let full = midl_core::Error::Io {
            path: "model.safetensors".into(),
            source: std::io::Error::other("File too large"),
        };
        assert!(!at(Error::Core(full)).is_run_failure());
        let text = at(Error::NonFinite {
            what: "critic loss",
        })
        .to_string();
        assert_eq!(text, "at step 7 (the key likely at fault: `agent.lr`)");
    }
}
