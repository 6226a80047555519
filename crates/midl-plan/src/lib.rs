//! midl-plan: sampling-based planners over any model that implements the batched [`Rollout`]
//! trait, so the same planner runs on a learned world model, a pretrained MIDL ensemble or an
//! environment's true dynamics.
//!
//! It owns the rollout trait, the object-safe [`Planner`] trait and its two implementations,
//! [`Mppi`] (TD-MPC's planner, reference §1.4, with [`MppiConfig::tdmpc`] as its defaults) and
//! [`Cem`] (the classic cross-entropy method), and [`EnvRollout`], which makes an environment's
//! true dynamics a rollout, and TD-MPC's planner schedules ([`PlannerSchedules`]: the horizon
//! and std bound over training). It knows nothing about how a model is trained, and a planner sees
//! a model only through [`Rollout`]. Planners own their buffers, sized once at construction;
//! a plan call allocates nothing. Randomness is an argument of every plan call. The
//! [`contract`] module checks a [`Rollout`] implementation against the rules planners rely on.
//!
//! ```
//! use midl_core::rng::Seeds;
//! use midl_core::{MatMut, MatRef};
//! use midl_plan::{Mode, Mppi, MppiConfig, Planner, Result, Rollout};
//!
//! /// A point on a line, `x' = x + 0.1 a`, rewarded for being near 1: `r = −(x' − 1)²`.
//! struct Line;
//!
//! impl Rollout for Line {
//!     fn state_dim(&self) -> usize {
//!         1
//!     }
//!     fn action_dim(&self) -> usize {
//!         1
//!     }
//!     fn step(
//!         &mut self,
//!         states: MatRef<'_, f32>,
//!         actions: MatRef<'_, f32>,
//!         mut next: MatMut<'_, f32>,
//!         rewards: &mut [f32],
//!     ) -> Result<()> {
//!         for i in 0..states.nrows() {
//!             next[(i, 0)] = states[(i, 0)] + 0.1 * actions[(i, 0)];
//!             rewards[i] = -(next[(i, 0)] - 1.0).powi(2);
//!         }
//!         Ok(())
//!     }
//! }
//!
//! // TD-MPC's planner, with a smaller population for a one-dimensional problem.
//! let config = MppiConfig { num_samples: 64, num_elites: 8, ..MppiConfig::tdmpc() };
//! let mut planner = Mppi::new(config, 1, 1)?;
//! let mut rng = Seeds::new(0).fork("plan", 0);
//! let (mut x, mut action) = (0.0f32, [0.0f32]);
//! planner.reset(); // a new episode
//! for _ in 0..20 {
//!     planner.plan(&[x], &mut Line, &mut rng, Mode::Eval, &mut action)?;
//!     x += 0.1 * action[0];
//! }
//! // Full speed towards 1 reaches it in 10 steps; the plan then holds it there.
//! assert!((x - 1.0).abs() < 0.1, "x = {x}");
//! # Ok::<(), midl_plan::Error>(())
//! ```
//!
//! Features: none.

mod cem;
pub mod contract;
mod env_rollout;
mod error;
mod mppi;
mod planner;
mod population;
mod rollout;
mod schedule;

pub use cem::{Cem, CemConfig};
pub use env_rollout::EnvRollout;
pub use error::{Error, Result};
pub use mppi::{Mppi, MppiConfig};
pub use planner::{Mode, Planner};
pub use rollout::Rollout;
pub use schedule::{LinearSchedule, PlannerSchedules};
