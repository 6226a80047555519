//! midl-models: the dynamics ensemble of MIDL, how it is matched to the data, and the intrinsic
//! rewards computed from it.
//!
//! It owns the dynamics members (behind the object-safe [`Member`] trait: the toy's
//! [`WindMember`] of fixed norm, paper H.2, and the residual [`MlpMember`]); the [`Ensemble`] of
//! `|Z|` members with its gating network `q_ψ(z|s,a)` and the gated mixture log-likelihood
//! (Eq. 21, 25); the dynamic-matching variants behind [`Matching`] ([`PerSkill`], F.2;
//! [`Em`], G.1; [`Ot`], G.2; [`Shared`] for UMP), each written once and read by both world
//! models ([`EnsembleTrainer`] trains the state ensemble by one); and the intrinsic rewards behind
//! [`IntrinsicReward`] ([`MidlReward`], Eq. 8; [`Disagreement`], Eq. 13; [`EuclidReward`],
//! Eq. 16); and TD-MPC's TOLD world model whose latent dynamics is the gated ensemble
//! ([`Told`]); both world models, the state-space [`StateBackbone`] and [`Told`], behind the
//! object-safe [`Backbone`], each also a `midl_plan::Rollout`.
//! It knows nothing about environments or replay: a batch of transitions ([`Batch`]) or of
//! sequences ([`SequenceBatch`]) goes in, parameter updates and rewards come out. Training runs
//! in `f32`; every type but [`Told`] (`f32` only, as the planners) is generic over midl-core's
//! [`Float`](midl_core::Float) so that the gradient checks run the same code in `f64`.
//!
//! Config enums become trait objects in one place each: [`MemberConfig::build`],
//! [`MatchingConfig::build`], [`RewardConfig::build`]. Every config struct is serde with
//! `deny_unknown_fields` and a documented default on every field. An update or a reward
//! allocates nothing once it has seen a batch of its size: each keeps its tape and buffers.
//!
//! ```
//! use midl_core::rng::Seeds;
//! use midl_models::{
//!     Batch, Ensemble, EnsembleConfig, EnsembleTrainer, IntrinsicReward, MatchingConfig,
//!     MatchingSettings, MemberConfig, MidlReward, MidlRewardConfig, OptimConfig,
//!     TransitionScores, WindMemberConfig,
//! };
//!
//! // The toy: four wind members in 2-D, one per skill.
//! let cfg = EnsembleConfig {
//!     member: MemberConfig::Wind(WindMemberConfig::default()),
//!     ..EnsembleConfig::default()
//! };
//! let mut ensemble = Ensemble::<f32>::new(&cfg, 2, 2, &Seeds::new(0).child("models"))?;
//! let settings = MatchingSettings {
//!     optim: OptimConfig { member_lr: 1e-2, gate_lr: 1e-2, ..OptimConfig::default() },
//!     ..MatchingSettings::default()
//! };
//! let mut matching = EnsembleTrainer::new(MatchingConfig::Skill, &settings, &ensemble)?;
//!
//! // Skill z collected its data in quadrant z, where the wind is 0.2 (sign x, sign y).
//! let signs = [[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]];
//! let mut batch = Batch::zeros(64, 2, 2);
//! for i in 0..64 {
//!     let z = i % 4;
//!     for j in 0..2 {
//!         let s = signs[z][j] * (0.1 + 0.01 * i as f32);
//!         let a = 0.05 * ((i * 7 + j * 3) % 5) as f32 - 0.1;
//!         batch.s[(i, j)] = s;
//!         batch.a[(i, j)] = a;
//!         batch.s_next[(i, j)] = s + a + 0.2 * signs[z][j];
//!     }
//!     batch.z[i] = z;
//! }
//! for _ in 0..600 {
//!     matching.update(&mut ensemble, &batch)?;
//! }
//! let winds = ensemble.learned_winds().unwrap();
//! for (z, w) in winds.iter().enumerate() {
//!     assert!((w[0] - 0.2 * signs[z][0] as f64).abs() < 0.02 && (w[1] - 0.2 * signs[z][1] as f64).abs() < 0.02);
//! }
//!
//! // Eq. 8: each transition is explained by its own skill's member at least as well as by the
//! // gated mixture.
//! let mut reward = MidlReward::new(&MidlRewardConfig::default())?;
//! let mut r = vec![0.0; 64];
//! let mut scores = TransitionScores::new();
//! ensemble.evaluate(batch.s.as_ref(), batch.a.as_ref(), batch.s_next.as_ref(), &mut scores);
//! reward.reward(&scores, &batch, &mut r)?;
//! assert!(r.iter().all(|&r| r > 0.0));
//! # Ok::<(), midl_models::Error>(())
//! ```
//!
//! Features: none.
//!
//! # Where the paper is open, and how it is read here
//!
//! - **Member variance.** Members are Gaussians of one fixed `σ` ([`EnsembleConfig::sigma`]),
//!   default `1/√2`, so that `log q_θ = −‖f − s'‖²` up to a constant, F.2's replacement.
//! - **Losses.** Where the paper swaps `−log q_θ` for the squared error (F.2), the members'
//!   losses of every variant do too (Eq. 26, 31, 38), and so does the transport cost (Eq. 34);
//!   `σ` enters only the posteriors (Eq. 30), the mixture likelihood (Eq. 25) and the rewards.
//! - **Gate.** It reads `[s, a]` and starts uniform (last layer zero). Per-skill and OT train it
//!   by Eq. 28 on every row, those of `z'` included (Eq. 10 is over all of `D`); EM by Eq. 29
//!   as written (the reverse KL; [`EmConfig::reverse_kl`]); [`Shared`] by the cross-entropy
//!   toward the posterior, whose gradient with the members' is the exact mixture likelihood's. Every gate loss carries a small penalty on the squared
//!   logits ([`OptimConfig::gate_logit_penalty`], not in the paper): without it the logits grow
//!   without bound, and the gate's probabilities sink into `f32` subnormals, which made a toy
//!   update four times slower.
//! - **EM and OT** are one gradient step per batch (generalised EM), not a maximisation to
//!   convergence; both ignore the skill labels.
//! - **OT marginals** are uniform over the batch rows and over the members (G.2); the entropic
//!   `ε` is a config value ([`OtConfig::epsilon`]) in units of the cost `‖f − s'‖²` (F.2's
//!   replacement for `−log q_θ`, so `σ` does not enter).
//! - **Eq. 8**: the denominator is the gated mixture (Eq. 5–6), `β` is a config value (default
//!   1); rows of `z'` get pure Disagreement (Algorithm 1, line 7).
//! - **Eq. 19** is the unbiased variance over members with the square restored, summed over
//!   state dimensions.
//! - **Eq. 16**: the diversity term compares the skill policies' densities of the row's action,
//!   read as `log π(a|s,z) − log π̃(a|s)` (whose expectation is a KL divergence that grows
//!   with diversity; the printed ratio would reward sameness, and is kept as
//!   [`DiversitySign::Printed`]); the variance is the heads' (the members', per-skill
//!   matching), and a new policy head joins every quarter of the run (H.5's 500k of 2M).
//! - **UMP** (Section 4.2, D.3): "TD-MPC pretrained with Disagreement" is one dense dynamics
//!   model (a backbone of one member) with the exploration signal of [`Disagreement`], an
//!   ensemble of forward models of its own trained on every transition; on the toy its
//!   members are the four wind vectors that Table 1 reports.
//! - **Wind members** start as a random direction with `‖v‖` equal to the fixed norm. They
//!   learn well with `member_lr = 1e-2` (the default `1e-3` is TD-MPC's rate for MLPs): on
//!   unlabelled toy data EM and the shared mixture then recover all four winds in 10 of 10
//!   seeds within 1500 updates, against 6 of 10 with `1e-3`; OT does in 10 of 10 with either.
//! - **Member architecture** ([`MlpMemberConfig`]) and **gate architecture** ([`GateConfig`])
//!   are not given for the toy; the defaults say where theirs come from.

mod backbone;
mod batch;
mod ensemble;
mod error;
pub mod matching;
pub mod member;
mod no_model;
pub mod reward;
pub mod scores;
mod simd;
mod state;
#[cfg(test)]
mod testing;
pub mod told;
mod top_k;

pub use backbone::{Backbone, UpdateStats};
pub use batch::Batch;
pub use ensemble::{Ensemble, EnsembleConfig, GateConfig};
pub use error::{Error, Result};
pub use matching::{
    Assignment, Em, EmConfig, EnsembleTrainer, GateObjective, MatchInput, Matching, MatchingConfig,
    MatchingSettings, MatchingStats, OptimConfig, Ot, OtConfig, PerSkill, PerSkillConfig, Shared,
    SharedConfig, SharedLoss,
};
pub use member::{
    Member, MemberConfig, MemberWorkspace, MlpMember, MlpMemberConfig, WindMember, WindMemberConfig,
};
pub use no_model::NoModel;
pub use reward::{
    Aps, ApsConfig, Apt, AptConfig, Cic, CicConfig, Diayn, DiaynConfig, Disagreement,
    DisagreementConfig, DisagreementLoss, DiversitySign, EuclidConfig, EuclidReward, FinetuneSkill,
    Icm, IcmConfig, IntrinsicReward, KnnNormalisation, MemberDisagreement,
    MemberDisagreementConfig, MidlReward, MidlRewardConfig, ParticleEntropy, ParticleEntropyConfig,
    RewardConfig, RewardSettings, Rnd, RndConfig, RunningMeanVar, SkillPrior, SkillSpace, Smm,
    SmmConfig, TaskRegression,
};
pub use scores::TransitionScores;
pub use state::StateBackbone;
pub use told::{SequenceBatch, Told, ToldConfig, ToldLosses};
