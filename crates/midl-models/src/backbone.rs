//! [`Backbone`]: the world model a training loop sees, whatever it is. Two implement it: the
//! state-space ensemble ([`crate::StateBackbone`], members on raw states, the toy's) and TD-MPC's
//! TOLD ([`crate::Told`], members on latents). Each is also a planner
//! [`Rollout`](midl_plan::Rollout) over its own states.
//!
//! A loop drives every backbone the same way: it encodes observations ([`Backbone::encode`],
//! the identity on raw states), updates on windows of `H + 1` observations from the replay
//! ([`Backbone::update`]; `H = 1` is a batch of transitions), scores real transitions for the
//! intrinsic rewards ([`Backbone::score`], the same [`TransitionScores`] for both), and, where
//! the backbone has a policy and task heads (TOLD), acts by its policy `π(·|z')` and plans on a
//! task's reward. Its learned state goes through one [`Snapshot`] for checkpoints, its
//! parameters through named stores for the model files.

use midl_core::rng::Seeds;
use midl_core::snapshot::{Snapshot, SnapshotError};
use midl_core::{Exec, MatMut, MatRef, ParamStore};
use midl_plan::Rollout;
use rand::RngCore;

use crate::{Result, SequenceBatch, TransitionScores};

/// What one [`Backbone::update`] reports. Fields a backbone has no such quantity for are NaN
/// (the state-space backbone has no reward, value or policy losses).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UpdateStats {
    /// The members' loss: the matching's weighted squared error (state), or TOLD's consistency
    /// loss `mean_i Σ_t ρ^t cons_t`.
    pub member_loss: f64,
    /// The gate's loss (Eq. 28 or 29 by the matching) without its logit penalty; 0 with one
    /// member.
    pub gate_loss: f64,
    /// The batch's mean `log q_{θ,ψ}(s'|s,a)` (Eq. 25) before the update, where the backbone
    /// computes it.
    pub log_likelihood: f64,
    /// TOLD's reward loss `mean_i Σ_t ρ^t (R − r_t)²`.
    pub reward_loss: f64,
    /// TOLD's value loss `mean_i Σ_t ρ^t [(Q1 − y)² + (Q2 − y)²]`.
    pub value_loss: f64,
    /// TOLD's policy loss.
    pub pi_loss: f64,
    /// The whole loss the model step minimised.
    pub total: f64,
    /// Split-and-merge re-seedings of EM in this update (0 or 1).
    pub reseeds: usize,
}

impl UpdateStats {
    /// Every field NaN (re-seedings 0): no update yet.
    pub const NAN: UpdateStats = UpdateStats {
        member_loss: f64::NAN,
        gate_loss: f64::NAN,
        log_likelihood: f64::NAN,
        reward_loss: f64::NAN,
        value_loss: f64::NAN,
        pi_loss: f64::NAN,
        total: f64::NAN,
        reseeds: 0,
    };
}

impl Default for UpdateStats {
    fn default() -> Self {
        Self::NAN
    }
}

/// A world model as a training loop uses it; object safe (`Box<dyn Backbone>`). See the
/// [module docs](self).
///
/// Shapes are checked by `assert_eq!` (a programming error); bad data and numerical failure
/// are errors. Every method but [`update`](Self::update) and the snapshot ones allocates nothing
/// once it has seen a batch of its size.
pub trait Backbone: Rollout + Send + std::fmt::Debug {
    /// The config's name of the backbone (`state`, `told`).
    fn name(&self) -> &'static str;

    /// Observation features.
    fn obs_dim(&self) -> usize;

    /// `|Z|`, the dynamics members.
    fn num_members(&self) -> usize;

    /// `H`: an update reads windows of `H + 1` observations (1 for transitions).
    fn horizon(&self) -> usize;

    /// `z = h(s)`: `obs: (n, obs_dim)` -> `z: (n, state_dim)`; the identity on raw states.
    fn encode(&mut self, obs: MatRef<'_, f32>, z: MatMut<'_, f32>);

    /// One update on `batch`'s `B` windows (`H = horizon()`): members and gate by the matching;
    /// for TOLD also the encoder, the reward head and the Q functions on `batch.rewards`, and
    /// the policy. Draws any noise from `rng`.
    ///
    /// # Errors
    /// A skill out of range, or a loss or gradient that is not finite (nothing changes then).
    fn update(&mut self, batch: &SequenceBatch, rng: &mut dyn RngCore) -> Result<UpdateStats>;

    /// Scores the real transitions `(obs_i, actions_i, next_obs_i)`, each `(n, ·)`, into `out`.
    fn score(
        &mut self,
        obs: MatRef<'_, f32>,
        actions: MatRef<'_, f32>,
        next_obs: MatRef<'_, f32>,
        out: &mut TransitionScores<f32>,
    );

    /// Whether the backbone has a policy `π` of its own, trained on `batch.rewards` by
    /// [`update`](Self::update), and task heads (a reward and a value) to plan a task with:
    /// TOLD has, the state-space ensemble has not. Default `false`.
    fn has_policy(&self) -> bool {
        false
    }

    /// An action of the backbone's policy, `π(z, std)` (its mean when `std = 0`): `z: (n,
    /// state_dim)` -> `actions: (n, action_dim)`. Returns `false`, writing nothing, when the
    /// backbone has no policy (the default).
    fn act(
        &mut self,
        z: MatRef<'_, f32>,
        std: f32,
        actions: MatMut<'_, f32>,
        rng: &mut dyn RngCore,
    ) -> bool {
        let _ = (z, std, actions, rng);
        false
    }

    /// Draws fresh task heads from `seeds` (TOLD: the reward head and both Q functions, online
    /// and target), which pretraining fitted to an intrinsic reward; what a finetuning run does
    /// to a pretrained backbone before it learns a task. Nothing for backbones without them
    /// (the default).
    ///
    /// # Errors
    /// A config that no longer builds (cannot happen for a backbone built from it).
    fn reset_task_heads(&mut self, seeds: &Seeds) -> Result<()> {
        let _ = seeds;
        Ok(())
    }

    /// Sets how many members a planning step runs per row, paper B.2's sparse gating:
    /// `None` (the default) the dense mixture over every member, `Some(k)` only each row's `k`
    /// members of largest gate weight `q_ψ(z|s,a)`, their weights renormalised over those `k`
    /// (the [`crate::told`] docs, "Planning"). Training is unaffected. The provided method, for
    /// a backbone without dynamics members ([`crate::NoModel`]), accepts only `None`.
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] naming `finetune.plan_top_k` for a `k` outside
    /// `1..=num_members()`; the setting is then unchanged.
    fn set_plan_top_k(&mut self, top_k: Option<usize>) -> Result<()> {
        crate::top_k::validate(top_k, 0)
    }

    /// Sets the learning rate of every optimiser the backbone trains with (TOLD: its model's
    /// and its policy's Adam; the state-space ensemble: its members' and its gate's), for a
    /// phase whose rate differs from the one it was built with (paper Table 9: 1e-4 in
    /// pretraining, 1e-3 in finetuning).
    fn set_learning_rate(&mut self, lr: f64);

    /// How every update, encoding, rollout step and score runs from now on: handed to each
    /// tape, workspace and optimiser of the backbone. One thread on the widest instruction set
    /// unless set; the values do not depend on it.
    fn set_exec(&mut self, exec: Exec);

    /// The parameter stores by file name (`model`, and TOLD's `target`): what a finished run
    /// writes as `{name}.safetensors` and a finetuning run loads.
    fn stores(&self) -> Vec<(&'static str, &ParamStore<f32>)>;

    /// The same stores, mutably, in the same order.
    fn stores_mut(&mut self) -> Vec<(&'static str, &mut ParamStore<f32>)>;

    /// Everything the backbone learns beyond its stores' values and needs to continue exactly:
    /// the stores, the optimisers' moments and step counts, update counters.
    fn snapshot(&self) -> Snapshot;

    /// Restores what [`snapshot`](Self::snapshot) gave, taking its entries out of `snap`.
    ///
    /// # Errors
    /// Naming the first entry that is missing or misshapen.
    fn restore(&mut self, snap: &mut Snapshot) -> std::result::Result<(), SnapshotError>;

    /// The members' wind vectors when every member is a 2-D wind (the toy); `None` otherwise.
    fn learned_winds(&self) -> Option<Vec<[f64; 2]>> {
        None
    }
}
