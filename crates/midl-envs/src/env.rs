//! The [`Env`] trait and what a step returns.

use rand::RngCore;

use crate::{EnvSpec, Result};

/// What one [`Env::step`] returns besides the observation, which it writes into the caller's
/// buffer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    /// Reward of the current task for this transition (0 for a reward-free task).
    pub reward: f64,
    /// The episode reached a terminal state of the MDP (no bootstrapping past it).
    pub terminated: bool,
    /// The episode was cut short by a time limit (bootstrapping past it is right).
    pub truncated: bool,
}

impl StepOutcome {
    /// Whether the episode is over, for either reason; the next call must be `reset`.
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// An environment with Gymnasium's conventions, object safe (`Box<dyn Env>` works).
///
/// Numbers are `f64` throughout: observations, actions, rewards and states. Physics integrates
/// in `f64`, and a state that round-trips through `f64` replays bit for bit; training code
/// converts observations to `f32` where it stores them (the replay buffer).
///
/// The contract, checked for every implementation by
/// [`check_env_contract`](crate::contract::check_env_contract):
/// - all randomness enters through [`reset`](Env::reset)'s generator; [`step`](Env::step) is a
///   deterministic function of the state, the action and the task;
/// - `step` before the first `reset` or after a step that returned `done()` is
///   [`Error::NeedsReset`](crate::Error::NeedsReset);
/// - a NaN, infinite or out-of-bounds action is
///   [`Error::InvalidAction`](crate::Error::InvalidAction) and leaves the environment unchanged;
///   nothing is clipped;
/// - [`state`](Env::state) holds everything that decides future steps, so `set_state(state)`,
///   on this or on a fresh instance, replays them exactly;
/// - observations stay within the spec's bounds where those are finite, and all outputs are
///   finite;
/// - with `spec().time_limit == Some(n)`, step `n` of an episode returns `truncated` and no
///   earlier one does;
/// - `step` allocates nothing. Buffer lengths that disagree with the spec panic.
pub trait Env: Send + std::fmt::Debug {
    /// Dimensions, bounds, time limit and task names.
    fn spec(&self) -> &EnvSpec;

    /// Starts an episode from an initial state drawn with `rng` and writes its observation.
    ///
    /// obs: (observation dim).
    fn reset(&mut self, rng: &mut dyn RngCore, obs: &mut [f64]) -> Result<()>;

    /// Applies `action` and writes the next observation; returns the reward of the current
    /// task and the episode flags.
    ///
    /// action: (action dim), obs: (observation dim).
    fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOutcome>;

    /// Writes the full state, everything that decides future steps.
    ///
    /// out: (state_dim).
    fn state(&self, out: &mut [f64]);

    /// Puts the environment into a state written by [`state`](Env::state), on this or
    /// another instance of the same environment with the same config.
    ///
    /// A state from which the episode is over (a terminal state, an exhausted time limit) is
    /// accepted, and the next `step` is then [`Error::NeedsReset`](crate::Error::NeedsReset).
    /// state: (state_dim).
    fn set_state(&mut self, state: &[f64]) -> Result<()>;

    /// Name of the current task, one of `spec().tasks`.
    fn task(&self) -> &str;

    /// Selects the task whose reward `step` returns; the dynamics do not change, so this can
    /// be called at any time, mid-episode included. Pretraining ignores the reward.
    fn set_task(&mut self, name: &str) -> Result<()>;

    /// Number of observation coordinates.
    fn obs_dim(&self) -> usize {
        self.spec().observation.dim()
    }

    /// Number of action coordinates.
    fn action_dim(&self) -> usize {
        self.spec().action.dim()
    }

    /// Length of the state vector.
    fn state_dim(&self) -> usize {
        self.spec().state_dim
    }
}

impl<E: Env + ?Sized> Env for Box<E> {
    fn spec(&self) -> &EnvSpec {
        (**self).spec()
    }
    fn reset(&mut self, rng: &mut dyn RngCore, obs: &mut [f64]) -> Result<()> {
        (**self).reset(rng, obs)
    }
    fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOutcome> {
        (**self).step(action, obs)
    }
    fn state(&self, out: &mut [f64]) {
        (**self).state(out)
    }
    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        (**self).set_state(state)
    }
    fn task(&self) -> &str {
        (**self).task()
    }
    fn set_task(&mut self, name: &str) -> Result<()> {
        (**self).set_task(name)
    }
}
