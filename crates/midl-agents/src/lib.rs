//! midl-agents: the one training loop of midl, with its replay, skill policies, method table,
//! experiment config and run folders, for every domain, backbone and method.
//!
//! - [`RunConfig`]: one TOML schema for every run (env, backbone, method, matching, planner,
//!   pretrain, finetune), with `--set` overrides and presets ([`layered`]).
//! - [`methods`]: the method table, one row per method (its reward, its skills, the backbones
//!   it runs on, its matching by default).
//! - [`Trainer`]: pretraining (Algorithm 1) and finetuning (Algorithm 2, and the Oracle) as
//!   two phases of one loop over any [`midl_models::Backbone`] and any registry domain.
//! - [`run`]: a run's folder (config, metrics, checkpoints, model files, result), [`pretrain`],
//!   [`finetune`] and exact [`resume`] after a kill.
//! - [`evaluate`]: what a domain adds to a run's metrics (the toy's wind recovery).
//!
//! The models, matching variants and intrinsic rewards come from midl-models, the environments
//! from midl-envs' registry, the planners from midl-plan.
//!
//! ```no_run
//! use midl_agents::{pretrain, RunConfig, RunControl};
//!
//! // A short MIDL pretraining run on the native cart-pole, written into runs/cartpole.
//! let config = RunConfig::load("[pretrain]\nsteps = 2000\n", &[])?;
//! let outcome = pretrain(&config, std::path::Path::new("runs/cartpole"), &RunControl::default())?;
//! let result = outcome.finished().expect("no stop was asked for");
//! assert_eq!(result.steps, 2000);
//! # Ok::<(), midl_agents::Error>(())
//! ```
//!
//! # Where the paper is open, and how it is read here
//!
//! - **z' acts by the backbone's policy.** Algorithm 1 gives the exploration skill `z'` the
//!   pure Disagreement reward. On TOLD, `z'` acts by TD-MPC's own policy, which TOLD's update
//!   trains on that reward (so TOLD's `π` is `π(·|z')`, which Algorithm 2 guides planning
//!   with); the state-space ensemble has no policy, so there `z'` is one more skill of the
//!   DDPG policy.
//! - **Skill relabelling** ([`PretrainConfig::relabel_skills`], default 1): the skill
//!   policies' update evaluates each sampled transition's reward for a uniformly drawn skill,
//!   since Eq. 8 is a function of `(s, a, s', z)` for any `z`; the backbone learns from the
//!   collecting skill (Eq. 9).
//! - **Replay.** One ring per acting skill, an equal share of the capacity each (Algorithm
//!   1's `D_z`), sampled uniformly as one buffer.
//! - **Finetuning** keeps the pretrained encoder, members, gate and policy `π(·|z')` and draws
//!   fresh task heads (reward, Q functions), which pretraining fitted to an intrinsic reward.
//!
//! The quadrant-wind toy's own readings (action bound, episode length, σ, EM with re-seeding,
//! spread wind members) are in `configs/toy.toml`, each with its reason.
//!
//! Features: none.

pub mod checkpoint;
pub mod config;
pub mod cpu;
pub mod ddpg;
pub mod env;
mod error;
pub mod eval;
pub mod evaluate;
pub mod layered;
mod manifest;
pub mod methods;
mod output;
pub mod replay;
pub mod run;
mod sizes;
pub mod trainer;

pub use config::{
    BackboneKind, EnvConfig, FinetuneConfig, PlannerConfig, PretrainConfig, RunConfig,
};
pub use ddpg::{Ddpg, DdpgConfig, DdpgStats};
pub use error::{error_chain, Error, Result};
pub use eval::{match_winds, WindMatch, RECOVERY_TOLERANCE};
pub use output::RunDir;
pub use replay::Replay;
pub use run::{
    failure_of, finetune, pretrain, resume, Outcome, RunControl, RunFailure, RunResult, FAILED,
    FINISHED,
};
pub use trainer::{Phase, Row, Trainer};
