//! [`EnvRollout`]: an environment's true dynamics as a [`Rollout`], so that planners can be
//! tested, and used, apart from any learned model.

use midl_core::{MatMut, MatRef};
use midl_envs::Env;

use crate::{Error, Result, Rollout};

/// Makes an environment's true dynamics a [`Rollout`] through [`Env::set_state`] and
/// [`Env::step`] (the design's "planners on an environment's true dynamics").
///
/// - **States** are the environment's [`Env::state`] vectors (`state_dim` of them), not its
///   observations. A planner works in `f32` and an environment in `f64`: each row is widened
///   to `f64` exactly, stepped, and the next state rounded to the nearest `f32` (a relative
///   error of at most 2⁻²⁴ per step, far below what planning resolves). A planned trajectory
///   therefore differs from the `f64` one by that rounding; the action executed in the real
///   environment is planned from [`rollout_state`](Self::rollout_state), the rounded state.
///   Integer parts of a state (a step counter) are exact in `f32` up to 2²⁴.
/// - **Actions** are in `[-1, 1]^action_dim`, as planners sample them, so the environment's
///   action box must be exactly that: wrap it in `midl_envs::RescaleAction` otherwise.
///   [`new`](Self::new) checks it.
/// - **Rewards** are those of the environment's current task, rounded to `f32`.
/// - **Episode ends.** A transition that ends the episode (terminated, or truncated by a time
///   limit inside the environment) keeps its reward; the state it reaches is absorbing: every
///   later step from it stays there with reward 0. Plan on the environment without its time
///   limit unless the limit is what the plan should see.
/// - No terminal value and no prior action: planners use a zero terminal value and only their
///   Gaussian samples.
///
/// Any other refusal of the environment (a state it cannot take, a NaN action) is an
/// [`Error::Model`] with the environment's message. A step allocates nothing: the `f64`
/// buffers are sized at construction.
#[derive(Debug)]
pub struct EnvRollout<E: Env> {
    env: E,
    state: Vec<f64>,
    action: Vec<f64>,
    obs: Vec<f64>,
}

impl<E: Env> EnvRollout<E> {
    /// Wraps `env`, whose action box must be `[-1, 1]^action_dim`.
    pub fn new(env: E) -> Result<Self> {
        let spec = env.spec();
        for i in 0..spec.action.dim() {
            let (low, high) = (spec.action.low[i], spec.action.high[i]);
            if (low, high) != (-1.0, 1.0) {
                return Err(Error::model(format!(
                    "environment `{}` has action[{i}] in [{low}, {high}], planners act in [-1, 1]; wrap it in RescaleAction",
                    spec.name
                )));
            }
        }
        Ok(EnvRollout {
            state: vec![0.0; env.state_dim()],
            action: vec![0.0; env.action_dim()],
            obs: vec![0.0; env.obs_dim()],
            env,
        })
    }

    /// The environment inside.
    pub fn env(&self) -> &E {
        &self.env
    }

    /// The environment inside, mutably (to select a task, for example).
    pub fn env_mut(&mut self) -> &mut E {
        &mut self.env
    }

    /// Gives the environment back.
    pub fn into_inner(self) -> E {
        self.env
    }

    /// Writes the state of `env` (this wrapper's environment or another instance of the same
    /// environment, the one acting in the world) as a rollout state, rounded to `f32`.
    ///
    /// out: (state_dim). Allocates nothing.
    #[track_caller]
    pub fn rollout_state(&mut self, env: &dyn Env, out: &mut [f32]) {
        assert_eq!(
            env.state_dim(),
            self.state.len(),
            "env has a different state_dim from the wrapped environment"
        );
        assert_eq!(out.len(), self.state.len(), "out has the wrong length");
        env.state(&mut self.state);
        for (o, &s) in out.iter_mut().zip(&self.state) {
            *o = s as f32;
        }
    }
}

impl<E: Env> Rollout for EnvRollout<E> {
    fn state_dim(&self) -> usize {
        self.state.len()
    }

    fn action_dim(&self) -> usize {
        self.action.len()
    }

    fn step(
        &mut self,
        states: MatRef<'_, f32>,
        actions: MatRef<'_, f32>,
        mut next: MatMut<'_, f32>,
        rewards: &mut [f32],
    ) -> Result<()> {
        let n = states.nrows();
        let (sd, ad) = (self.state.len(), self.action.len());
        assert_eq!(
            states.ncols(),
            sd,
            "states have the wrong number of columns"
        );
        assert_eq!(
            actions.ncols(),
            ad,
            "actions have the wrong number of columns"
        );
        assert_eq!(actions.nrows(), n, "actions and states differ in rows");
        assert_eq!(
            (next.nrows(), next.ncols()),
            (n, sd),
            "next has the wrong shape"
        );
        assert_eq!(rewards.len(), n, "rewards have the wrong length");
        for i in 0..n {
            for (c, s) in self.state.iter_mut().enumerate() {
                *s = f64::from(states[(i, c)]);
            }
            for (j, a) in self.action.iter_mut().enumerate() {
                *a = f64::from(actions[(i, j)]);
            }
            self.env
                .set_state(&self.state)
                .map_err(|e| Error::model(e.to_string()))?;
            match self.env.step(&self.action, &mut self.obs) {
                Ok(outcome) => {
                    rewards[i] = outcome.reward as f32;
                    self.env.state(&mut self.state);
                    for (c, &s) in self.state.iter().enumerate() {
                        next[(i, c)] = s as f32;
                    }
                }
                Err(midl_envs::Error::NeedsReset) => {
                    // An ended episode is absorbing: stay, with no reward.
                    rewards[i] = 0.0;
                    for c in 0..sd {
                        next[(i, c)] = states[(i, c)];
                    }
                }
                Err(e) => return Err(Error::model(e.to_string())),
            }
        }
        Ok(())
    }
}
