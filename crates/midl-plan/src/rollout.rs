//! The one thing a planner sees of a model: a batched rollout.

use midl_core::{MatMut, MatRef};
use rand::RngCore;

use crate::Result;

/// A model that planners roll out in batches of `n` rows, in the model's own state space (raw
/// states for a state-space ensemble or an environment's true dynamics, latents `z = h(s)` for
/// TD-MPC's TOLD).
///
/// Object safe: planners take `&mut dyn Rollout`. Two methods are required; the terminal value
/// and the prior (policy) action are optional extras that a model without a critic or a policy
/// leaves at their defaults, and planners then plan without them.
///
/// Implementations write into the caller's buffers and must not allocate once warmed up, so
/// that a plan call allocates nothing.
///
/// How the planners of this crate call it, so that an implementation can size its scratch
/// buffers once: in one plan call, `prior_action` and `step` first see the `num_pi_trajs`
/// policy rows (`horizon` calls of `prior_action`, `horizon − 1` of `step`), then every
/// iteration steps all `num_samples + num_pi_trajs` rows `horizon` times (only `num_samples`
/// when the model has no policy) and asks for their `terminal_value` once. The views are
/// column-major, and the column stride of the policy rows' actions exceeds their row count:
/// an implementation must not assume a particular stride. Shapes are checked by `assert_eq!` (a wrong shape is a
/// programming error); a model failure is an [`crate::Error::Model`].
pub trait Rollout {
    /// Columns of a rollout state.
    fn state_dim(&self) -> usize;

    /// Columns of an action; planners sample actions in `[-1, 1]^action_dim`.
    fn action_dim(&self) -> usize;

    /// One step for every row: `states: (n, state_dim)`, `actions: (n, action_dim)` ->
    /// `next: (n, state_dim)` and `rewards: (n)`, the reward of taking `actions` in `states`.
    fn step(
        &mut self,
        states: MatRef<'_, f32>,
        actions: MatRef<'_, f32>,
        next: MatMut<'_, f32>,
        rewards: &mut [f32],
    ) -> Result<()>;

    /// The value of ending a planned sequence in each of `states: (n, state_dim)`, written to
    /// `values: (n)` (TD-MPC: `min(Q1, Q2)(z_H, π(z_H))`). Returns `false`, leaving `values`
    /// untouched, when the model has no critic; planners then use a zero terminal value.
    fn terminal_value(&mut self, states: MatRef<'_, f32>, values: &mut [f32]) -> Result<bool> {
        let _ = (states, values);
        Ok(false)
    }

    /// A prior (policy) action for each of `states: (n, state_dim)`, written to
    /// `actions: (n, action_dim)` in `[-1, 1]`, with exploration noise drawn from `rng` when
    /// the model adds any (TD-MPC samples `π(z, min_std)`). Returns `false`, leaving `actions`
    /// untouched, when the model has no policy; planners then use no policy-guided sequences.
    fn prior_action(
        &mut self,
        states: MatRef<'_, f32>,
        actions: MatMut<'_, f32>,
        rng: &mut dyn RngCore,
    ) -> Result<bool> {
        let _ = (states, actions, rng);
        Ok(false)
    }
}
