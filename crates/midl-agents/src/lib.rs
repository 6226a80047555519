//! midl-agents: the training loops of midl, with their replay, agent and experiment config.
//!
//! It owns the per-skill replay ([`SkillReplay`], Algorithm 1's `D = [D_1, ..., D_|Z|]`), the
//! skill-conditioned DDPG agent of URLB ([`Ddpg`]), pretraining by Algorithm 1 for MIDL, UMP and
//! EUCLID ([`pretrain()`]), the experiment config with its overrides and validation
//! ([`ExperimentConfig`]), and a run's output folder ([`run_pretrain`]). The models, matching
//! variants and intrinsic rewards come from midl-models, the environments from midl-envs.
//! Finetuning (Algorithm 2) and checkpoints are not here yet.
//!
//! ```
//! use midl_agents::{pretrain, ExperimentConfig};
//!
//! // A short MIDL run on the quadrant-wind toy.
//! let config = ExperimentConfig::load("steps = 300\n[pretrain]\nbatch_size = 32\n", &[])?;
//! let outcome = pretrain(&config)?;
//! assert_eq!(outcome.metrics.rows.len(), 6); // one row per 50-step episode
//! assert_eq!(outcome.learned_winds.unwrap().len(), 4);
//! # Ok::<(), midl_agents::Error>(())
//! ```
//!
//! # The toy, and where the paper is open
//!
//! The defaults ([`ExperimentConfig::default`], `configs/toy.toml`) are the paper's toy
//! (Section 4.1, H.2): the quadrant-wind point mass, four wind members of fixed norm `0.2·√2`,
//! 5000 steps. What the paper does not say is read as follows.
//!
//! - **Action bound 0.5.** The paper gives none; midl-envs defaults to 0.1, the reference
//!   benchmark's. With 0.1 < 0.2, the wind outweighs any action, an episode never leaves the
//!   quadrant it starts in, and the reset distribution, not the skill, decides where data comes
//!   from: no skill could specialise. 0.5 lets a skill move against the wind at 0.3 per step.
//! - **σ = 0.1** for the members' fixed-variance Gaussians ([`config::TOY_SIGMA`]), so that a
//!   member one quadrant off is 8 nats less likely than the right one.
//! - **UMP's members** ([`Method::Ump`]): one exploration policy (`z'`) with the Disagreement
//!   reward (Eq. 15), and the four members trained on all data through the gated mixture
//!   likelihood (matching `shared`): the paper's Section 4.2 gives every method a gate, and UMP
//!   has no skills to assign data by.
//! - **EUCLID on the toy** ([`Method::Euclid`]): skills `Z` without `z'`, member z on skill z's
//!   data (per-skill matching), and Eq. 16's diversity term as a learned skill discriminator
//!   `log q(z|s') − log p(z)` (DIAYN's form; see midl-models' `EuclidReward`). On the toy, wind
//!   members predict the same spread everywhere, so the disagreement term is constant over states
//!   and only the diversity term steers the skills.
//! - **β = 1** in Eq. 8 (midl-models' default); on the toy the disagreement term is constant over
//!   states, so β does not change which quadrant a skill prefers.
//! - **Skill resampling**: at every episode start and every `pretrain.skill_every` steps
//!   (default 100, i.e. once per 100-step episode), uniformly over `Z ∪ {z'}` (Algorithm 1,
//!   line 4).
//! - **DDPG**: URLB's architecture and constants, with a hidden width of 64, learning rate 1e-3,
//!   one-step targets, one update per step and batch 256 ([`DdpgConfig`], [`PretrainConfig`]).
//!
//! Features: none.

pub mod config;
pub mod ddpg;
mod error;
pub mod eval;
pub mod layered;
mod output;
pub mod pretrain;
pub mod replay;
pub mod run;

pub use config::{ExperimentConfig, Method, PretrainConfig};
pub use ddpg::{Ddpg, DdpgConfig, DdpgStats};
pub use error::{Error, Result};
pub use eval::{match_winds, WindMatch, RECOVERY_TOLERANCE};
pub use output::RunDir;
pub use pretrain::{pretrain, Metrics, MetricsRow, PretrainOutcome};
pub use replay::SkillReplay;
pub use run::{run_pretrain, RunResult};
