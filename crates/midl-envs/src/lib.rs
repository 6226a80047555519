//! midl-envs: the environments midl trains on, behind one object-safe [`Env`] trait with
//! Gymnasium's conventions.
//!
//! It owns the trait and its specs ([`EnvSpec`], [`BoxSpec`]), the wrappers ([`TimeLimit`],
//! [`ActionRepeat`] with summed rewards, [`RescaleAction`] to `[-1, 1]`, [`RewardFree`]), the
//! [`contract`] suite that every environment must pass, and native environments in pure Rust:
//! the paper's quadrant-wind point mass ([`point_mass_wind`], Section 4.1 and H.2) and
//! dm_control-style control domains with URLB-style downstream tasks and a `reward_free` mode
//! ([`cartpole`], [`pendulum`], [`reacher`], [`point_mass`]), their rewards built from
//! dm_control's soft indicator ([`tolerance`]). It knows nothing about models, agents or
//! planning, and does not depend on midl-core.
//!
//! The [`registry`] is the one list of domains: a row per domain with its tasks, the
//! reward-free task pretraining runs, the action repeat and episode length a run takes by
//! default, the feature it needs, and one build function from a run's `[env]` table to a
//! `Box<dyn Env>`. The command line (`midl envs list`), the training loops and `cargo xtask`
//! read it; a new domain is one file (an [`Env`]) plus one row there.
//!
//! Conventions: every number is `f64` (observations, actions, rewards, states); `step` writes
//! into caller-provided buffers and allocates nothing; randomness is an argument of `reset`, and
//! `step` is deterministic, so `set_state` replays exactly; every environment has named
//! downstream tasks, whose reward pretraining ignores. Bad actions, states, task names and
//! config values are [`Error`]s that name the offending index or key; nothing is clipped.
//!
//! ```
//! use midl_envs::{point_mass_wind::quadrant, Env, PointMassWindConfig};
//! use rand::SeedableRng;
//!
//! // The toy as the paper runs it: 100-step episodes, actions in [-0.1, 0.1]^2.
//! let mut env = PointMassWindConfig::default().make()?;
//! let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
//! let mut obs = [0.0; 2];
//! env.reset(&mut rng, &mut obs)?;
//! let s = obs;
//! let out = env.step(&[0.05, -0.1], &mut obs)?;
//! // s' = s + a + w(s), with w the wind of the quadrant s is in.
//! let w = env.inner().wind(s);
//! assert_eq!(w, env.inner().winds()[quadrant(s)]);
//! assert_eq!(obs, [(s[0] + 0.05) + w[0], (s[1] - 0.1) + w[1]]);
//! assert_eq!((out.reward, out.terminated, out.truncated), (0.0, false, false));
//!
//! // Out-of-bounds actions are refused, naming the coordinate.
//! let err = env.step(&[0.0, 0.3], &mut obs).unwrap_err();
//! assert_eq!(err.to_string(), "action[1] = 0.3 is not a finite number in [-0.1, 0.1]");
//! # Ok::<(), midl_envs::Error>(())
//! ```
//!
//! Features: `mujoco` adds the module `mujoco`, DeepMind Control's walker, quadruped and humanoid,
//! URLB's jaco reach and Gymnasium's Swimmer-v5 on MuJoCo 3.17.0 (run `cargo xtask setup-mujoco`
//! first). Their registry rows are there without it, and building one says how to turn it on.

pub mod cartpole;
pub mod contract;
mod env;
mod error;
mod limit;
#[cfg(feature = "mujoco")]
pub mod mujoco;
pub mod pendulum;
pub mod point_mass;
pub mod point_mass_wind;
mod reach;
pub mod reacher;
pub mod registry;
pub mod replay;
mod rigid;
mod sample;
mod spec;
pub mod tolerance;
mod wrappers;

pub use cartpole::{Cartpole, CartpoleConfig, Rail};
pub use env::{Env, StepOutcome};
pub use error::{Error, Result};
pub use pendulum::{Pendulum, PendulumConfig};
pub use point_mass::{PointMass, PointMassConfig};
pub use point_mass_wind::{PointMassWind, PointMassWindConfig};
pub use reacher::{Reacher, ReacherConfig};
pub use spec::{BoxSpec, EnvSpec};
pub use wrappers::{ActionRepeat, RescaleAction, RewardFree, TimeLimit, REWARD_FREE};
