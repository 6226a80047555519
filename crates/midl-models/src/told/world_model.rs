//! [`WorldModel`]: the latent world model a planner and a training loop see, whatever the
//! backbone (TD-MPC2's `WorldModel` names: `encode`, `next`, `reward`, `pi`, `q`).

use midl_core::{MatMut, MatRef};
use midl_plan::Rollout;
use rand::RngCore;

/// A world model in latent space, object safe (`&mut dyn WorldModel`), and a planner
/// [`Rollout`] over its latents (its `state_dim` is the latent width). Every method writes into
/// the caller's buffers and allocates nothing once it has seen a batch of that size. Shapes
/// are checked by `assert_eq!`.
pub trait WorldModel: Rollout {
    /// Observation features.
    fn obs_features(&self) -> usize;

    /// `z = h(s)`: `obs: (n, obs_features)` -> `z: (n, state_dim)`.
    fn encode(&mut self, obs: MatRef<'_, f32>, z: MatMut<'_, f32>);

    /// The next latent: `z: (n, state_dim), a: (n, action_dim)` -> `out: (n, state_dim)`; for
    /// a gated ensemble the gate-weighted mean of the members' predictions.
    fn next(&mut self, z: MatRef<'_, f32>, a: MatRef<'_, f32>, out: MatMut<'_, f32>);

    /// The predicted reward `R(z, a)`: `out: n`.
    fn reward(&mut self, z: MatRef<'_, f32>, a: MatRef<'_, f32>, out: &mut [f32]);

    /// An action of the policy, `π(z, std)`: its mean when `std = 0`, else with clipped
    /// Gaussian noise from `rng`; `out: (n, action_dim)` in `[-1, 1]`.
    fn pi(&mut self, z: MatRef<'_, f32>, std: f32, out: MatMut<'_, f32>, rng: &mut dyn RngCore);

    /// Both Q functions at `(z, a)`: `q1, q2: n`.
    fn q(&mut self, z: MatRef<'_, f32>, a: MatRef<'_, f32>, q1: &mut [f32], q2: &mut [f32]);
}
