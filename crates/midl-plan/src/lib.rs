//! midl-plan: sampling-based planners over any model that implements the batched [`Rollout`]
//! trait, so the same planner runs on a learned world model, a pretrained MIDL ensemble or an
//! environment's true dynamics.
//!
//! It owns the rollout trait and the planners; it knows nothing about how a model is trained.
//! Features: none.

mod error;
mod rollout;

pub use error::{Error, Result};
pub use rollout::Rollout;
