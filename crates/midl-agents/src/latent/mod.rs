//! Runs on the TD-MPC backbone (`backbone = "told"`): reward-free pretraining by Algorithm 1,
//! finetuning by Algorithm 2, and the Oracle, on midl-envs' native control domains.
//!
//! # Pretraining (Algorithm 1) on TOLD
//!
//! Each episode draws a skill uniformly from `Z ∪ {z'}` (MIDL) or takes `z'` (UMP); the first
//! `train.seed_steps` environment steps act uniformly at random. Then every agent step:
//!
//! - **acting**: a skill `z ∈ Z` acts by the skill-conditioned DDPG policy `π(a|s, z)` of URLB
//!   on raw observations ([`crate::Ddpg`], one-hot skill appended, Gaussian exploration noise);
//!   `z'` acts by TOLD's own policy `π(z_t, std)` with TD-MPC's std schedule. Pretraining acts
//!   by policy, not by planning, which keeps a step cheap; TD-MPC plans.
//! - **TOLD** (lines 6–7): one TD-MPC update ([`midl_models::Told::update`]) on windows from the
//!   replay, whose rewards are replaced by the latent Disagreement (Eq. 13) of each transition
//!   under the current members: TOLD's reward head, Q functions and policy learn `z'`'s pure
//!   exploration reward, so TOLD's policy is `π(·|z')`. Members and gate learn by the configured
//!   matching (`skill`, F.2 Eq. 26–28, for MIDL: member `z` rolls out skill `z`'s windows, `z'`'s
//!   go through the gate; UMP has no skills and uses `em`, Eq. 29–31).
//! - **skills** (line 8, MIDL): every `pretrain.agent_update_every` steps, one DDPG step on
//!   single transitions with Eq. 8 in latent space,
//!   `r = log q(z'|z, a, k=z) − log Σ_k q(z'|z, a, k) q_ψ(k|z, a) + β Σ Var_k`, on the target
//!   encoder's latents (see [`midl_models::TransitionScores`]); each row's skill is relabelled
//!   uniformly over `Z` (`pretrain.relabel_skills`), as on the toy.
//!
//! # Finetuning (Algorithm 2) and the Oracle
//!
//! A finetuning run loads the pretrained folder's TOLD (its `told` config replaces the
//! finetuning config's, the weights must fit it), keeps the encoder, the members, the gate and
//! the policy `π(·|z')`, and re-initialises the reward head and both Q functions (online and
//! target), which pretraining fitted to the intrinsic reward. It then runs TD-MPC on the task
//! reward: after the seed steps, every action is an MPPI plan ([`midl_plan::Mppi`]) over the
//! gated mixture (TOLD's planning rollout), guided by `π(·|z')`'s trajectories, and every step
//! one TOLD update of model and policy on the task reward (lines 4–6). The Oracle is the same
//! loop from a fresh TOLD with one member: plain TD-MPC. A run ends with
//! `train.eval_episodes` episodes planned without exploration noise.
//!
//! # What is simplified, and why
//!
//! - Uniform replay instead of TD-MPC's prioritised windows (α 0.6, β 0.4).
//! - The defaults are sized for two CPU cores ([`LatentConfig::default`]: TOLD small, batch
//!   128, MPPI 256 samples × 4 iterations, 1000 seed steps, schedules over 5000 agent steps).

mod checkpoint;
mod config;
mod replay;
mod run;
mod train;

pub use config::{
    Backbone, LatentConfig, LatentEnvConfig, LatentMethod, LatentPretrainConfig, LatentTrainConfig,
    DOMAINS,
};
pub use replay::SequenceReplay;
pub use run::{resume_latent, run_latent_finetune, run_latent_pretrain, LatentResult};
pub use train::{LatentRow, LatentTrainer, Phase};
