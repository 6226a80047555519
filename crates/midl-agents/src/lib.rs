//! midl-agents: the training loops of midl, with their replay, agent and experiment config.
//!
//! It owns the per-skill replay ([`SkillReplay`], Algorithm 1's `D = [D_1, ..., D_|Z|]`), the
//! skill-conditioned DDPG agent of URLB ([`Ddpg`]), pretraining by Algorithm 1 for MIDL, UMP and
//! EUCLID ([`pretrain()`]), the experiment config with its overrides and validation
//! ([`ExperimentConfig`]), and a run's output folder ([`run_pretrain`]). The models, matching
//! variants and intrinsic rewards come from midl-models, the environments from midl-envs.
//! With `checkpoint_every = N` a run writes a checkpoint every N steps ([`checkpoint`]: every
//! parameter, optimiser state, replay buffer, random stream and counter, replaced atomically as
//! a whole), and [`resume_pretrain`] continues a killed run from its folder; with one thread
//! and a fixed seed the resumed run writes the bytes of one never interrupted
//! (`tests/resume.rs`).
//!
//! On the TD-MPC backbone ([`latent`], configs with `backbone = "told"`), the same crate runs
//! reward-free pretraining by Algorithm 1 with TOLD's gated latent ensemble, finetuning by
//! Algorithm 2 (MPPI over the pretrained ensemble, guided by `π(·|z')`) and the Oracle (TD-MPC
//! from scratch) on midl-envs' native domains, with checkpoints and exact resume
//! (`tests/latent.rs`).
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
//! The defaults ([`ExperimentConfig::default`], `configs/toy.toml`, which a test keeps equal)
//! are the paper's toy (Section 4.1, H.2): the quadrant-wind point mass, four wind members of
//! fixed norm `0.2·√2`, 5000 steps. What the paper does not say is read as follows.
//!
//! - **Action bound 0.5.** The paper gives none; midl-envs defaults to 0.1, the reference
//!   benchmark's. With 0.1 < 0.2, the wind outweighs any action, an episode never leaves the
//!   quadrant it starts in, and the reset distribution, not the skill, decides where data comes
//!   from: no skill could specialise. 0.5 lets a skill move against the wind at 0.3 per step.
//! - **Episodes of 50 steps** ([`config::TOY_EPISODE_LENGTH`]; the reference benchmark resets
//!   every 100), with a skill drawn at each episode start (Algorithm 1, lines 4–5; the paper
//!   gives no interval). Episodes then stay inside the arena and each skill starts from many
//!   places within 5000 steps.
//! - **σ = 0.1** for the members' fixed-variance Gaussians ([`config::TOY_SIGMA`]), so that a
//!   member one quadrant off is 8 nats less likely than the right one.
//! - **UMP's members** ([`Method::Ump`]): one exploration policy (`z'`) with the Disagreement
//!   reward (Eq. 15), and the four members trained on all data through the gated mixture
//!   likelihood (matching `shared`): Section 4.2 gives every method a gate, and UMP has no
//!   skills to assign data by.
//! - **EUCLID on the toy** ([`Method::Euclid`]): skills `Z` without `z'`, member z on skill z's
//!   data (per-skill matching), and Eq. 16's diversity term as a learned skill discriminator
//!   `log q(z|s') − log p(z)` (DIAYN's form; see midl-models' `EuclidReward`).
//! - **β = 1** in Eq. 8 (midl-models' default). Wind members predict `s + a + w_z`, so their
//!   disagreement is the same in every state: on the toy the exploration term of Eq. 8, UMP's
//!   whole reward and `z'`'s reward are constant over states, and β changes nothing.
//! - **DDPG** ([`DdpgConfig`]): URLB's architecture and constants, with hidden width 32,
//!   learning rate 1e-3 and γ = 0.9 for a 5000-step run, one-step targets, batch 64 every
//!   2 steps (URLB's `update_every_steps`).
//! - **Skill relabelling** ([`PretrainConfig::relabel_skills`], default 1): the policy update
//!   evaluates each sampled transition's reward for a uniformly drawn skill, since Eq. 8 is a
//!   function of `(s, a, s', z)` for any `z`; without it DDPG does not learn four skills in
//!   5000 steps. Members and gate learn from the collecting skill (Eq. 9).
//! - **Replay** of 300 transitions per skill ([`PretrainConfig::replay_capacity`]), so member z
//!   fits what skill z does now rather than its first, random episodes.
//!
//! # What the toy shows with these readings
//!
//! `cargo xtask reproduce toy` writes the measured counts to `results/toy/summary.md`. With
//! per-skill matching (F.2), MIDL seldom recovers all four winds, whatever the members' start:
//! skills settle where their member already fits best, and nothing in Eq. 8 moves two skills
//! that share a quadrant, or a skill whose member sits between two quadrants. The toy's dynamics
//! are deterministic, so with an accurate gate the dynamic-matching term `log q(s'|s,a,z) −
//! log q(s'|s,a)` (the log of the posterior of `z` over the gate's prior) is about zero wherever
//! a skill's member is the best, shared or not; and the disagreement term is constant, since
//! wind members predict `s + a + w_z` everywhere. A shared quadrant and a quadrant of one's own
//! earn the same, and per-skill members follow their skill wherever it drifts.
//!
//! Three readings make the result robust, and all three are the toy's defaults
//! (`configs/toy.toml`):
//! - **EM matching** (G.1, `matching = "em"`): members follow the data by their posterior, not
//!   the skill that collected it, so every quadrant that any skill (or `z'`) visits pulls the
//!   member that explains it best.
//! - **Split-and-merge re-seeding of EM** (`matching_settings.em.reseed_every = 250`, not in the
//!   paper; midl-models' `Em` docs). Generalised EM alone can sit with two members on one wind
//!   while a third sits between two winds and the gate routes both quadrants to it; with winds
//!   at 0°, 100°, 225° and 300° it did so in 5 of 10 seeds. Every 250 updates the batch is
//!   checked for one member that explains two clusters and another that explains nothing the
//!   others do not; the second becomes a copy of the first and EM separates them.
//! - **Spread wind members** (`ensemble.member.init = "spread"`, midl-models' `WindInit`): the
//!   four directions start evenly spaced in angle with one random rotation. With independent
//!   random directions, two members often start nearest the same true wind (for four
//!   directions, all four start in different basins only 4!/4⁴ ≈ 9% of the time); EM without
//!   re-seeding then recovered all four winds in 6 of 10 seeds, with re-seeding in 10 of 10.
//!
//! UMP's gated mixture on its exploration data (matching `shared`) profits from the spread start
//! as much as MIDL with EM does: on the toy the matching, not the skills' data, decides the
//! outcome. The summary reports every variant as it comes out.
//!
//! Features: none.

pub mod checkpoint;
pub mod config;
pub mod cpu;
pub mod ddpg;
mod error;
pub mod eval;
pub mod latent;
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
pub use run::{resume_pretrain, run_pretrain, run_pretrain_with, RunControl, RunResult};
