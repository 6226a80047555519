//! The [`Planner`] trait that [`crate::Mppi`] and [`crate::Cem`] implement, and the [`Mode`]
//! of a plan call.

use midl_core::MatRef;
use rand::RngCore;

use crate::{Result, Rollout};

/// Whether a plan call is for training (the executed action gets exploration noise) or for
/// evaluation (it does not), as TD-MPC's `eval_mode` (reference §1.4, step 6).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Add Gaussian noise with the last iteration's `std[0]` to the executed action.
    Train,
    /// Execute the planned action as it is.
    Eval,
}

/// A sampling-based model-predictive planner over a [`Rollout`], object safe
/// (`Box<dyn Planner>` works).
///
/// A planner is built for one `(state_dim, action_dim)` and a maximum horizon, and owns every
/// buffer a plan call needs, sized once at construction: [`plan`](Planner::plan) allocates
/// nothing (as long as the model does not). Between calls it keeps the final sampling mean,
/// which the next call of the same episode shifts by one step to warm-start from;
/// [`reset`](Planner::reset) forgets it at the start of a new episode.
///
/// Two values can change from call to call, as TD-MPC's schedules change them: the planning
/// horizon ([`set_horizon`](Planner::set_horizon), `horizon_schedule`) and the lower bound of
/// the sampling std ([`set_std_lower_bound`](Planner::set_std_lower_bound), `std_schedule`)
/// (reference §1.4, steps 2 and 5).
pub trait Planner: std::fmt::Debug {
    /// Columns of a rollout state this planner was built for.
    fn state_dim(&self) -> usize;

    /// Columns of an action this planner was built for.
    fn action_dim(&self) -> usize;

    /// The configured horizon, which sized the buffers: the most [`set_horizon`] accepts.
    ///
    /// [`set_horizon`]: Planner::set_horizon
    fn max_horizon(&self) -> usize;

    /// The horizon the next plan call uses.
    fn horizon(&self) -> usize;

    /// Sets the horizon of the next plan calls, in `1..=max_horizon()`. A different horizon
    /// within an episode keeps the warm start: the previous mean is shifted into as many steps
    /// as both horizons have, and steps past the previous horizon start at 0.
    fn set_horizon(&mut self, horizon: usize) -> Result<()>;

    /// The lower bound of the sampling std that the next plan calls use.
    fn std_lower_bound(&self) -> f32;

    /// Sets the lower bound of the sampling std, finite in `[0, max_std]`.
    fn set_std_lower_bound(&mut self, std_lower_bound: f32) -> Result<()>;

    /// Forgets the warm start: the next plan call starts from mean 0, as at the first step of
    /// an episode.
    fn reset(&mut self);

    /// Plans from the rollout state `state: (state_dim)` on `model` and writes the action to
    /// execute into `action: (action_dim)`, in `[-1, 1]`.
    ///
    /// Panics if a length or the model's dimensions differ from the planner's; a model
    /// failure is returned as it is ([`crate::Error::Model`]) and leaves the warm start as it
    /// was before the call.
    fn plan(
        &mut self,
        state: &[f32],
        model: &mut dyn Rollout,
        rng: &mut dyn RngCore,
        mode: Mode,
        action: &mut [f32],
    ) -> Result<()>;

    /// The sampling mean `(h, action_dim)` at the end of the last successful plan call, `h`
    /// its horizon: what the next call shifts to warm-start from. It has no rows before the
    /// first call and after a reset.
    fn mean(&self) -> MatRef<'_, f32>;

    /// The sampling std `(h, action_dim)` at the end of the last successful plan call (no
    /// rows before the first call and after a reset).
    fn std(&self) -> MatRef<'_, f32>;

    /// The mean `(h, action_dim)` that the last successful plan call started its first
    /// iteration from, after the warm start (no rows before the first call and after a reset).
    fn initial_mean(&self) -> MatRef<'_, f32>;

    /// The value of the best sequence in the last iteration of the last successful plan call,
    /// after the NaN rule (see [`crate::Mppi`]); NaN before the first call and after a reset.
    fn best_value(&self) -> f32;
}
