//! Dynamic matching: how a batch of transitions is shared out among the members, and what the
//! gate `q_ψ(z|s,a)` learns from it (paper Eq. 9–10 and Appendices F.2, G).
//!
//! A variant is a rule, written once, behind the object-safe [`Matching`] trait. For a batch of
//! `n` transitions scored by `K` members ([`MatchInput`]: the squared errors `e_ik = ‖f_k(s_i,
//! a_i) − s'_i‖²`, the gate's `log q_ψ(k|s_i,a_i)`, the rows' skills and `σ`) it decides, in an
//! [`Assignment`]:
//!
//! - (a) each member's share of each row, the responsibilities `r_ik` (rows summing to one, or
//!   all zero for a row no member learns from);
//! - (b) a per-row weight `ρ_i` of the members' loss `Σ_i ρ_i Σ_k r_ik e_ik`;
//! - (c) the gate's objective ([`GateObjective`]) and its per-row weights.
//!
//! Both backbones read the same assignment. The state backbone ([`EnsembleTrainer`], inside
//! [`crate::StateBackbone`]) records the members' loss `Σ_i ρ_i Σ_k r_ik e_ik` and the gate's
//! loss on its tape and takes one Adam step of each (its own two optimisers,
//! [`OptimConfig`]). TOLD ([`crate::Told`]) scores the `H·B` real latent transitions
//! `(h⁻(s_t), a_t) → h⁻(s_{t+1})` of its update, rolls each sequence out with `r` as the
//! weights `w_{t,i,k}` of its members (a row with no assignment by the gate's probabilities),
//! weights each sequence's consistency term as TD-MPC does (replay weight, `ρ^t`,
//! `c_cons`; the `ρ_i` of (b) are the state backbone's), and adds the same gate loss to its
//! model loss, trained with its model Adam at `told.lr`.
//!
//! | config | type | `r_ik` | `ρ_i` | gate |
//! | --- | --- | --- | --- | --- |
//! | `skill` | [`PerSkill`] | one-hot on the row's skill; zero for `z'` (F.2, Eq. 26) | `1/(K·n_z)` | Eq. 28 |
//! | `em` | [`Em`] | posterior `p(k|s,a,s')` (G.1, Eq. 30–31) | `1/n` | toward the posterior, Eq. 29 |
//! | `ot` | [`Ot`] | `n·γ_ik`, the Sinkhorn plan's rows (G.2, Eq. 34–38) | `1/n` | Eq. 28 |
//! | `shared` | [`Shared`] | `mixture`: the posterior; `independent`: `1/K` | `1/(2σ² n)`; `K/n` | cross-entropy toward the posterior; Eq. 28 |
//!
//! How each reads on each backbone:
//!
//! - **`skill`** (F.2). State: member `z` minimises the mean squared error over the batch rows
//!   of skill `z` (Eq. 26, the expectation over `z` uniform); rows of `z'` train no member. TOLD:
//!   member `z` alone rolls out the sequences of skill `z` and learns from their consistency
//!   terms; a sequence of `z'` is rolled out by the gate's mixture. The gate minimises the
//!   Jensen bound's side, `E_D Σ_z q_ψ(z|s,a) e_z` (Eq. 27–28), on every row (those of `z'`
//!   too unless [`PerSkillConfig::gate_on_exploration_rows`] is off), on both.
//! - **`em`** (G.1). One generalised-EM iteration per update: the E-step's posterior (Eq. 30)
//!   under the members and gate before the step is each row's share (Eq. 31 with F.2's squared
//!   error); the gate moves toward it by Eq. 29's reverse KL ([`EmConfig::reverse_kl`]) or the
//!   forward one. The split-and-merge re-seeding ([`EmConfig::reseed_every`], not in the paper)
//!   applies to both: the state ensemble's members and TOLD's latent members alike.
//! - **`ot`** (G.2). The entropic plan `γ` of Eq. 38 with cost `e_ik` and uniform marginals
//!   (`1/n` over the rows, `1/K` over the members); row `i`'s share is `p^ot(k|s,a) = γ_ik /
//!   B(s,a)` (Eq. 35). On TOLD the rows are the update's `H·B` latent transitions. The gate is
//!   trained by Eq. 28 (G.2 replaces the members' objective, Eq. 9, and keeps Eq. 10).
//! - **`shared`** (UMP: no skills to match). `mixture`: the gated mixture's likelihood (Eq. 10,
//!   25) through Fisher's identity, `∇ −log Σ_k q_θk q_ψk = Σ_k p_k ∇(−log q_θk) − Σ_k p_k ∇ log
//!   q_ψk` with the posterior `p` held constant: the members take the posterior shares with
//!   `ρ_i = 1/(2σ² n)` (so that `ρ_i ∇e_ik = ∇(−log q_θk)/n`, the exact gradient on the state
//!   backbone, not merely one Adam would hardly tell apart), the gate the cross-entropy
//!   `−Σ_k p_k log q_ψk`. On TOLD the consistency term takes the shares with TD-MPC's own
//!   weight, so `1/(2σ²)` is folded into `c_cons` there. `independent`: every member on every
//!   row by its own squared error (URLB's ensemble), the gate by Eq. 28; on TOLD the rollout
//!   continues from the members' mean.
//!
//! [`MatchingConfig::build`] is the one place where the config's name becomes a variant. Losses
//! and the transport cost use the squared error wherever the paper replaces `−log q_θ(s'|s,a,z)`
//! by it (F.2); `σ` enters where the Gaussian's scale matters: the posterior of Eq. 30, the
//! mixture likelihood of Eq. 25 and the re-seeding's gains.

mod em;
mod ot;
mod per_skill;
pub(crate) mod reseed;
mod shared;
mod trainer;

use std::fmt;

use midl_core::ot::SinkhornStats;
use midl_core::{Float, Mat, MatRef, Tape, Var};
use serde::{Deserialize, Serialize};

pub use em::{Em, EmConfig};
pub use ot::{Ot, OtConfig};
pub use per_skill::{PerSkill, PerSkillConfig};
pub use shared::{Shared, SharedConfig, SharedLoss};
pub use trainer::EnsembleTrainer;

pub(crate) use reseed::Reseed;

use crate::error::invalid;
use crate::{Error, Result};

/// One matching variant: how a batch's rows are shared among the members and what the gate
/// learns (see the [module docs](self)). Object safe; written once for both backbones.
pub trait Matching<T: Float = f32>: fmt::Debug + Send {
    /// The config name of the variant (`skill`, `em`, `ot`, `shared`).
    fn name(&self) -> &'static str;

    /// Decides the shares, the members' row weights and the gate's objective for the batch of
    /// `input` into `out` (resized to the batch).
    ///
    /// # Errors
    /// [`Error::SkillOutOfRange`] for a skill above `K`; [`Error::Core`] if the optimal
    /// transport does not converge.
    fn assign(&mut self, input: &MatchInput<'_, T>, out: &mut Assignment<T>) -> Result<()>;

    /// The EM settings when the variant re-seeds its members by split and merge
    /// ([`EmConfig::reseed_every`] > 0); `None` (the default) otherwise. A backbone checks for a
    /// re-seeding before [`assign`](Self::assign) on every `reseed_every`-th update, with the
    /// posterior of the last assignment ([`Assignment::log_posterior`]).
    fn reseeding(&self) -> Option<&EmConfig> {
        None
    }
}

/// A batch of `n` transitions scored by `K` members: what [`Matching::assign`] reads.
#[derive(Clone, Copy, Debug)]
pub struct MatchInput<'a, T: Float = f32> {
    /// `e_ik = ‖f_k(s_i, a_i) − s'_i‖²`, summed over the state (or latent) features: `(n, K)`.
    pub sq_err: MatRef<'a, T>,
    /// `log q_ψ(k|s_i, a_i)`: `(n, K)`.
    pub log_gate: MatRef<'a, T>,
    /// The skill that collected each row, `n` values in `0..=K` (`K` is the exploration skill
    /// `z'`).
    pub skills: &'a [usize],
    /// The members' fixed standard deviation `σ`: `log q_θ(s'|s,a,k) = −e_ik / (2σ²)` up to a
    /// constant.
    pub sigma: f64,
}

impl<T: Float> MatchInput<'_, T> {
    /// `(n, K)`, checked against the other fields.
    ///
    /// # Errors
    /// [`Error::SkillOutOfRange`] for a skill above `K`.
    ///
    /// # Panics
    /// If the shapes disagree.
    #[track_caller]
    pub fn shape(&self) -> Result<(usize, usize)> {
        let (n, k) = (self.sq_err.nrows(), self.sq_err.ncols());
        assert_eq!(
            (self.log_gate.nrows(), self.log_gate.ncols()),
            (n, k),
            "MatchInput: log_gate must be (n, K) as sq_err"
        );
        assert_eq!(self.skills.len(), n, "MatchInput: one skill per row");
        if let Some((row, &z)) = self.skills.iter().enumerate().find(|(_, &z)| z > k) {
            return Err(Error::SkillOutOfRange { row, z, max: k });
        }
        Ok((n, k))
    }
}

/// What the gate `q_ψ(z|s,a)` minimises, per row `i`, with the members held fixed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum GateObjective {
    /// Eq. 28, the gate's side of the Jensen bound (Eq. 27): `Σ_k q_ψ(k|i) e_ik`.
    #[default]
    Bound,
    /// Eq. 29 as written, the reverse divergence `KL(q_ψ(·|i) ‖ p(·|i))` toward the posterior
    /// in [`Assignment::log_posterior`].
    ReverseKl,
    /// The forward divergence up to a constant, the cross-entropy `−Σ_k r_ik log q_ψ(k|i)`
    /// toward the responsibilities (the posterior, for the variants that choose it). Its
    /// gradient is the exact mixture likelihood's in `ψ` (Fisher's identity).
    CrossEntropy,
}

/// What a [`Matching`] decided for a batch of `n` rows and `K` members. Sized by the first
/// batch; later batches of the same size allocate nothing.
#[derive(Clone, Debug)]
pub struct Assignment<T: Float = f32> {
    /// `r_ik`, member `k`'s share of row `i`: `(n, K)`, each row summing to one or all zero (no
    /// member learns from the row, as `z'` under [`PerSkill`]). Entries below `1e-30` are zero:
    /// their terms are negligible, and as `f32` subnormals they would slow every product they
    /// enter several times over.
    pub responsibilities: Mat<T>,
    /// `ρ_i`, the weight of row `i` in the members' loss `Σ_i ρ_i Σ_k r_ik e_ik`: `n`.
    pub member_weights: Vec<T>,
    /// The gate's objective.
    pub gate: GateObjective,
    /// The weight of row `i` in the gate's loss `Σ_i g_i · objective_i`: `n`.
    pub gate_weights: Vec<T>,
    /// `log p(k|s_i, a_i, s'_i)` (Eq. 30): `(n, K)`, filled by the variants that compute the
    /// posterior ([`Em`], [`Shared`] with [`SharedLoss::Mixture`]); read by
    /// [`GateObjective::ReverseKl`] and the re-seeding.
    pub log_posterior: Mat<T>,
    /// The Sinkhorn solve of [`Ot`]; `None` for the other variants.
    pub sinkhorn: Option<SinkhornStats>,
}

impl<T: Float> Default for Assignment<T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T: Float> Assignment<T> {
    /// Empty buffers; the first [`Matching::assign`] sizes them.
    pub fn new() -> Self {
        Self {
            responsibilities: Mat::new(),
            member_weights: Vec::new(),
            gate: GateObjective::Bound,
            gate_weights: Vec::new(),
            log_posterior: Mat::new(),
            sinkhorn: None,
        }
    }

    /// Rows.
    pub fn len(&self) -> usize {
        self.member_weights.len()
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.member_weights.is_empty()
    }

    /// Sizes every buffer for `(n, K)`, responsibilities zero, and sets no Sinkhorn solve.
    pub(crate) fn reset(&mut self, n: usize, k: usize) {
        self.responsibilities.resize_with(n, k, |_, _| T::ZERO);
        self.responsibilities.fill(T::ZERO);
        self.member_weights.clear();
        self.member_weights.resize(n, T::ZERO);
        self.gate_weights.clear();
        self.gate_weights.resize(n, T::ZERO);
        self.sinkhorn = None;
    }

    /// Whether row `i` has no member (all its responsibilities zero).
    pub fn unassigned(&self, i: usize) -> bool {
        (0..self.responsibilities.ncols()).all(|k| self.responsibilities[(i, k)] == T::ZERO)
    }
}

/// What one [`EnsembleTrainer::update`] reports.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MatchingStats {
    /// The members' loss `Σ_i ρ_i Σ_k r_ik e_ik` (for [`SharedLoss::Mixture`] a surrogate
    /// whose gradient is the exact negative log-likelihood's; its value is
    /// `−log_likelihood`).
    pub member_loss: f64,
    /// The gate's loss `Σ_i g_i · objective_i` ([`GateObjective`]), without the logit penalty.
    pub gate_loss: f64,
    /// The mean mixture log-likelihood `log q_{θ,ψ}(s'|s,a)` (Eq. 25) of the batch under the
    /// parameters before the step.
    pub log_likelihood: f64,
    /// The Sinkhorn solve of [`Ot`]; `None` for the other variants.
    pub sinkhorn: Option<SinkhornStats>,
    /// How many split-and-merge re-seedings the update made before its step (0 or 1; only
    /// [`Em`] with [`EmConfig::reseed_every`] makes any).
    pub reseeds: u32,
}

/// The matching variant, by name: `matching = "skill"`, `"em"`, `"ot"` or `"shared"`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MatchingConfig {
    /// [`PerSkill`], paper F.2 (what the paper's experiments use). The default.
    #[default]
    Skill,
    /// [`Em`], paper G.1.
    Em,
    /// [`Ot`], paper G.2.
    Ot,
    /// [`Shared`]: the gated mixture trained on all data, for UMP.
    Shared,
}

/// The state backbone's optimiser settings, one Adam for the members and one for the gate with
/// PyTorch's `β = (0.9, 0.999)` and `ε = 1e-8`, and the gate's logit penalty that both
/// backbones add.
///
/// TOLD reads only [`gate_logit_penalty`](Self::gate_logit_penalty): it trains its members
/// and gate with its model Adam at `told.lr`, with the encoder, reward and value heads in one
/// clipped step (TD-MPC's single model optimiser), so it refuses a learning rate here that
/// differs from the default rather than ignore it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OptimConfig {
    /// Adam's learning rate for the state backbone's members; positive. Default `1e-3`,
    /// TD-MPC's model learning rate on state inputs.
    pub member_lr: f64,
    /// Adam's learning rate for the state backbone's gate; positive. Default `1e-3`, as the
    /// members.
    pub gate_lr: f64,
    /// `λ` of a penalty `λ · mean_i Σ_z l_iz²` on the gate's logits `l`, added to the gate's
    /// loss in every variant and on both backbones; non-negative and finite. Default `1e-4`.
    ///
    /// The paper has none. Without it, every gate objective here (Eq. 28, 29, 10) is minimised
    /// only by infinite logits when one member explains a region best, so Adam drives the gate
    /// toward probabilities below `1e-38`: the backward pass then multiplies subnormal `f32`
    /// numbers, which x86 CPUs process several times slower (measured: a toy update took 4×
    /// as long), and probabilities underflow to exact zeros. With the penalty the logits settle
    /// at a finite gap: a member that loses a region keeps a gate probability of roughly
    /// `1e-4`–`1e-6`, and the mixture of Eq. 21 is unchanged to that precision.
    pub gate_logit_penalty: f64,
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            member_lr: 1e-3,
            gate_lr: 1e-3,
            gate_logit_penalty: 1e-4,
        }
    }
}

/// The settings of every matching variant: the optimisers and one table per variant (only the
/// chosen variant's table is read). One schema for both backbones: a key means the same on the
/// state ensemble and on TOLD's latent one (see [`OptimConfig`] for the learning rates).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MatchingSettings {
    /// The optimisers.
    pub optim: OptimConfig,
    /// [`PerSkill`]'s settings.
    pub skill: PerSkillConfig,
    /// [`Em`]'s settings.
    pub em: EmConfig,
    /// [`Ot`]'s settings.
    pub ot: OtConfig,
    /// [`Shared`]'s settings.
    pub shared: SharedConfig,
}

impl MatchingSettings {
    /// Checks every value against its documented range; keys in errors start with `prefix`
    /// (e.g. `matching_settings`).
    pub fn validate(&self, prefix: &str) -> Result<()> {
        for (name, lr) in [
            ("member_lr", self.optim.member_lr),
            ("gate_lr", self.optim.gate_lr),
        ] {
            if !(lr.is_finite() && lr > 0.0) {
                return Err(invalid(
                    &format!("{prefix}.optim.{name}"),
                    lr,
                    "a learning rate must be positive and finite",
                ));
            }
        }
        let p = self.optim.gate_logit_penalty;
        if !(p.is_finite() && p >= 0.0) {
            let key = format!("{prefix}.optim.gate_logit_penalty");
            return Err(invalid(&key, p, "must be non-negative and finite"));
        }
        self.em.validate(&format!("{prefix}.em"))?;
        self.ot.validate(&format!("{prefix}.ot"))
    }
}

impl MatchingConfig {
    /// The variant as a trait object, with `settings`' table for it.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] if `settings` fails [`MatchingSettings::validate`].
    pub fn build<T: Float>(self, settings: &MatchingSettings) -> Result<Box<dyn Matching<T>>> {
        settings.validate("matching_settings")?;
        Ok(match self {
            MatchingConfig::Skill => Box::new(PerSkill::new(&settings.skill)),
            MatchingConfig::Em => Box::new(Em::new(&settings.em)),
            MatchingConfig::Ot => Box::new(Ot::new(&settings.ot)?),
            MatchingConfig::Shared => Box::new(Shared::new(&settings.shared)),
        })
    }
}

// -------------------------------------------------------------------- shared by the variants

/// Eq. 30 in the log domain for every row: `log p(k|i) = log q_θ(k) + log q_ψ(k|i) −
/// logsumexp_k(·)` with `log q_θ(k) = −e_ik / (2σ²)` (its constant cancels), into
/// `log_post: (n, K)`, and `p` into `post`.
pub(crate) fn posterior<T: Float>(
    input: &MatchInput<'_, T>,
    log_post: &mut Mat<T>,
    post: &mut Mat<T>,
) {
    let (lq_scale, e, lg) = (
        T::of(-0.5 / (input.sigma * input.sigma)),
        input.sq_err,
        input.log_gate,
    );
    let (n, k) = (e.nrows(), e.ncols());
    log_post.resize_with(n, k, |_, _| T::ZERO);
    for i in 0..n {
        let mut max = -T::infinity();
        for z in 0..k {
            max = max.max(lq_scale * e[(i, z)] + lg[(i, z)]);
        }
        let sum: T = (0..k)
            .map(|z| (lq_scale * e[(i, z)] + lg[(i, z)] - max).exp())
            .sum();
        let lse = max + sum.ln();
        for z in 0..k {
            let lp = lq_scale * e[(i, z)] + lg[(i, z)] - lse;
            log_post[(i, z)] = lp;
            post[(i, z)] = lp.exp();
        }
    }
    flush_tiny(post);
}

/// The gate's loss of `a` on the tape: `Σ_i g_i · objective_i` ([`GateObjective`]), with
/// `log_gate: (n, K)` the gate's log-probabilities on the tape and `sq_err: (n, K)` the
/// members' squared errors (held fixed: the gate's loss trains the gate alone). `buf` holds
/// the constants. With equal weights `g_i` the sum is scaled once.
pub(crate) fn gate_loss<T: Float>(
    tape: &mut Tape<T>,
    log_gate: Var,
    sq_err: Var,
    a: &Assignment<T>,
    buf: &mut Mat<T>,
) -> Var {
    let per_entry = match a.gate {
        GateObjective::Bound => {
            let q = tape.exp(log_gate);
            let err = tape.stop_grad(sq_err);
            tape.mul(q, err)
        }
        GateObjective::ReverseKl => {
            let log_post = tape.constant(a.log_posterior.as_ref());
            let q = tape.exp(log_gate);
            let log_ratio = tape.sub(log_gate, log_post);
            tape.mul(q, log_ratio)
        }
        GateObjective::CrossEntropy => {
            let r = tape.constant(a.responsibilities.as_ref());
            let ce = tape.mul(r, log_gate);
            tape.neg(ce)
        }
    };
    let g = &a.gate_weights;
    if g.iter().all(|&w| w == g[0]) {
        let total = tape.sum(per_entry);
        tape.scale(total, g[0])
    } else {
        let per_row = tape.row_sum(per_entry);
        buf.resize_with(g.len(), 1, |_, _| T::ZERO);
        buf.col_as_slice_mut(0).copy_from_slice(g);
        let w = tape.constant(buf.as_ref());
        let weighted = tape.mul(per_row, w);
        tape.sum(weighted)
    }
}

/// `λ · mean_i Σ_z l_iz²` of the gate's logits `logits: (n, K)` ([`OptimConfig::gate_logit_penalty`]).
pub(crate) fn logit_penalty<T: Float>(tape: &mut Tape<T>, logits: Var, lambda: f64) -> Var {
    let n = tape.shape(logits).0.max(1);
    let sq = tape.square(logits);
    let total = tape.sum(sq);
    tape.scale(total, T::of(lambda / n as f64))
}

/// Sets the entries of `m` below `1e-30` in magnitude to zero (see
/// [`Assignment::responsibilities`]).
pub(crate) fn flush_tiny<T: Float>(m: &mut Mat<T>) {
    let tiny = T::of(1e-30);
    for j in 0..m.ncols() {
        m.col_as_slice_mut(j).iter_mut().for_each(|x| {
            if x.abs() < tiny {
                *x = T::ZERO;
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use midl_core::rng::{uniform, Seeds};
    use proptest::prelude::*;

    use super::*;
    use crate::testing::{fill_quadrant_batch, wind_ensemble};
    use crate::{Batch, Ensemble, EnsembleConfig, GateConfig, MemberConfig, MlpMemberConfig};

    const ALL: [MatchingConfig; 4] = [
        MatchingConfig::Skill,
        MatchingConfig::Em,
        MatchingConfig::Ot,
        MatchingConfig::Shared,
    ];

    /// Every variant, with the non-default tables too.
    fn every_variant() -> Vec<(String, Box<dyn Matching<f64>>)> {
        let mut out: Vec<(String, Box<dyn Matching<f64>>)> = Vec::new();
        for kind in ALL {
            out.push((
                format!("{kind:?}"),
                kind.build(&MatchingSettings::default()).unwrap(),
            ));
        }
        out.push((
            "skill without z' rows".into(),
            Box::new(PerSkill::new(&PerSkillConfig {
                gate_on_exploration_rows: false,
            })),
        ));
        out.push((
            "em, forward KL".into(),
            Box::new(Em::new(&EmConfig {
                reverse_kl: false,
                ..EmConfig::default()
            })),
        ));
        out.push((
            "shared, independent".into(),
            Box::new(Shared::new(&SharedConfig {
                loss: SharedLoss::Independent,
            })),
        ));
        out
    }

    #[test]
    fn every_variant_raises_the_likelihood_of_data_it_can_fit() {
        for kind in ALL {
            let mut ens = wind_ensemble::<f32>(11, std::f64::consts::FRAC_1_SQRT_2);
            let mut trainer =
                EnsembleTrainer::new(kind, &MatchingSettings::default(), &ens).unwrap();
            assert_eq!(
                toml::Value::try_from(kind).unwrap().as_str(),
                Some(trainer.name())
            );
            let mut batch = Batch::zeros(128, 2, 2);
            let mut rng = Seeds::new(11).fork("data", 0);
            let mut lls = Vec::new();
            for _ in 0..400 {
                fill_quadrant_batch(&mut batch, true, &mut rng);
                let stats = trainer.update(&mut ens, &batch).unwrap();
                assert!(stats.member_loss.is_finite() && stats.gate_loss.is_finite());
                assert_eq!(stats.sinkhorn.is_some(), kind == MatchingConfig::Ot);
                lls.push(stats.log_likelihood);
            }
            let mean = |xs: &[f64]| xs.iter().sum::<f64>() / xs.len() as f64;
            let (first, last) = (mean(&lls[..20]), mean(&lls[lls.len() - 20..]));
            assert!(
                last > first + 0.05,
                "{kind:?}: mean log-likelihood {first} -> {last}"
            );
        }
    }

    /// Random scores of `n` rows and `k` members: squared errors in `[0, 3)`, a gate's
    /// log-probabilities, skills in `0..=k`.
    fn random_input(n: usize, k: usize, seed: u64) -> (Mat<f64>, Mat<f64>, Vec<usize>) {
        let mut rng = Seeds::new(seed).fork("scores", 0);
        let e = Mat::from_fn(n, k, |_, _| uniform(&mut rng, 0.0, 3.0));
        let logits = Mat::from_fn(n, k, |_, _| uniform(&mut rng, -2.0, 2.0));
        let mut lg = Mat::new();
        midl_core::dist::log_softmax_values(logits.as_ref(), &mut lg);
        let skills = (0..n).map(|i| (i * 7 + seed as usize) % (k + 1)).collect();
        (e, lg, skills)
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 32, ..ProptestConfig::default() })]

        #[test]
        fn every_assignment_is_a_share_of_each_row(
            seed in 0u64..1000, n in 1usize..60, k in 1usize..6, sigma in 0.1f64..2.0,
        ) {
            let (e, lg, skills) = random_input(n, k, seed);
            let input = MatchInput { sq_err: e.as_ref(), log_gate: lg.as_ref(), skills: &skills, sigma };
            for (name, mut m) in every_variant() {
                let mut a = Assignment::new();
                m.assign(&input, &mut a).unwrap();
                prop_assert_eq!(a.len(), n);
                let r = &a.responsibilities;
                for i in 0..n {
                    let sum: f64 = (0..k).map(|z| r[(i, z)]).sum();
                    prop_assert!((0..k).all(|z| r[(i, z)] >= 0.0), "{}: negative share", name);
                    let tol = if name == "Ot" { 2e-3 * n as f64 } else { 1e-9 };
                    prop_assert!(
                        (sum - 1.0).abs() <= tol || (sum == 0.0 && a.unassigned(i)),
                        "{}: row {} sums to {}", name, i, sum
                    );
                    prop_assert!(a.member_weights[i] >= 0.0 && a.gate_weights[i] >= 0.0);
                }
                // Per-skill: the row's own skill, or nothing for z'.
                if name.starts_with("Skill") {
                    for i in 0..n {
                        let z = skills[i];
                        prop_assert_eq!(a.unassigned(i), z == k);
                        if z < k {
                            prop_assert_eq!(r[(i, z)], 1.0);
                        }
                    }
                }
                // EM and the shared mixture: the posterior of Eq. 30, by hand.
                if matches!(a.gate, GateObjective::ReverseKl | GateObjective::CrossEntropy) {
                    for i in 0..n {
                        let joint: Vec<f64> = (0..k)
                            .map(|z| (-e[(i, z)] / (2.0 * sigma * sigma) + lg[(i, z)]).exp())
                            .collect();
                        let total: f64 = joint.iter().sum();
                        for z in 0..k {
                            let p = joint[z] / total;
                            prop_assert!((r[(i, z)] - p).abs() < 1e-12);
                            prop_assert!((a.log_posterior[(i, z)] - p.ln()).abs() < 1e-9);
                        }
                    }
                }
            }
        }

        #[test]
        fn every_transport_plan_meets_both_marginals(seed in 0u64..1000, n in 4usize..300, k in 2usize..6) {
            let (e, lg, skills) = random_input(n, k, seed);
            let input = MatchInput { sq_err: e.as_ref(), log_gate: lg.as_ref(), skills: &skills, sigma: 0.5 };
            let cfg = OtConfig::default();
            let mut ot = Ot::new(&cfg).unwrap();
            let mut a = Assignment::new();
            Matching::<f64>::assign(&mut ot, &input, &mut a).unwrap();
            let stats = a.sinkhorn.unwrap();
            prop_assert!(stats.marginal_error <= cfg.tolerance);
            // γ = r / n: rows sum to 1/n, columns to 1/K (relative L1 error within tolerance).
            let r = &a.responsibilities;
            let rows: f64 = (0..n)
                .map(|i| ((0..k).map(|z| r[(i, z)]).sum::<f64>() / n as f64 - 1.0 / n as f64).abs())
                .sum();
            let cols: f64 = (0..k)
                .map(|z| ((0..n).map(|i| r[(i, z)]).sum::<f64>() / n as f64 - 1.0 / k as f64).abs())
                .sum();
            prop_assert!(rows <= cfg.tolerance + 1e-9, "row marginal off by {}", rows);
            prop_assert!(cols <= cfg.tolerance + 1e-9, "column marginal off by {}", cols);
        }
    }

    // ------------------------------------------------------------ gradient checks in f64

    /// Central differences of `f` at `x`, entry by entry.
    fn numeric_grad(x: &Mat<f64>, mut f: impl FnMut(&Mat<f64>) -> f64) -> Mat<f64> {
        let h = 1e-6;
        let mut out = Mat::zeros(x.nrows(), x.ncols());
        let mut y = x.clone();
        for j in 0..x.ncols() {
            for i in 0..x.nrows() {
                y[(i, j)] = x[(i, j)] + h;
                let up = f(&y);
                y[(i, j)] = x[(i, j)] - h;
                let down = f(&y);
                y[(i, j)] = x[(i, j)];
                out[(i, j)] = (up - down) / (2.0 * h);
            }
        }
        out
    }

    fn assert_close(got: &Mat<f64>, want: &Mat<f64>, what: &str) {
        for j in 0..got.ncols() {
            for i in 0..got.nrows() {
                let (g, w) = (got[(i, j)], want[(i, j)]);
                assert!(
                    (g - w).abs() <= 1e-6 * (1.0 + w.abs()),
                    "{what} ({i}, {j}): tape {g}, finite differences {w}"
                );
            }
        }
    }

    #[test]
    fn every_gate_loss_and_the_logit_penalty_match_finite_differences() {
        let (n, k) = (7, 3);
        let (e, _, skills) = random_input(n, k, 5);
        let logits = Mat::from_fn(n, k, |i, j| ((i * 3 + j) as f64 * 0.7).sin() * 1.5);
        for (name, mut m) in every_variant() {
            // The assignment of the gate at `logits`, held fixed as a variant's is.
            let mut lg = Mat::new();
            midl_core::dist::log_softmax_values(logits.as_ref(), &mut lg);
            let input = MatchInput {
                sq_err: e.as_ref(),
                log_gate: lg.as_ref(),
                skills: &skills,
                sigma: 0.6,
            };
            let mut a = Assignment::new();
            m.assign(&input, &mut a).unwrap();
            let mut buf = Mat::new();
            let mut value = |x: &Mat<f64>, grad: bool| {
                let mut tape = Tape::<f64>::new();
                let l = tape.input(x.as_ref());
                let log_gate = tape.log_softmax(l);
                let err = tape.constant(e.as_ref());
                let g = gate_loss(&mut tape, log_gate, err, &a, &mut buf);
                let p = logit_penalty(&mut tape, l, 0.3);
                let total = tape.add(g, p);
                let v = tape.scalar(total);
                if grad {
                    tape.backward(total);
                    return (v, tape.grad(l).expect("an input").clone());
                }
                (v, Mat::new())
            };
            let (_, tape_grad) = value(&logits, true);
            let fd = numeric_grad(&logits, |x| value(x, false).0);
            assert_close(&tape_grad, &fd, &name);
        }
    }

    /// A small f64 ensemble of MLP members (state 3, action 2) with a non-uniform gate.
    fn mlp_ensemble(sigma: f64) -> Ensemble<f64> {
        let cfg = EnsembleConfig {
            member: MemberConfig::Mlp(MlpMemberConfig {
                hidden: vec![5],
                ..MlpMemberConfig::default()
            }),
            gate: GateConfig {
                hidden: vec![4],
                ..GateConfig::default()
            },
            num_members: 3,
            sigma,
        };
        let mut ens = Ensemble::<f64>::new(&cfg, 3, 2, &Seeds::new(4)).unwrap();
        let last = *ens.gate().linears().last().unwrap();
        let w = ens.store_mut().value_mut(last.weight);
        for j in 0..w.ncols() {
            for i in 0..w.nrows() {
                w[(i, j)] = ((i + 2 * j) as f64).cos() * 0.8;
            }
        }
        ens
    }

    fn mlp_batch(n: usize) -> Batch<f64> {
        let mut batch = Batch::zeros(n, 3, 2);
        for i in 0..n {
            for j in 0..3 {
                batch.s[(i, j)] = ((i * 3 + j) as f64 * 0.37).sin();
                batch.s_next[(i, j)] = batch.s[(i, j)] + ((i + j) as f64 * 0.9).cos() * 0.5;
            }
            for j in 0..2 {
                batch.a[(i, j)] = ((i + 5 * j) as f64 * 0.21).cos();
            }
            batch.z[i] = i % 4;
        }
        batch
    }

    #[test]
    fn each_variants_update_gradient_matches_finite_differences() {
        // The members' loss in the members' parameters and the gate's loss (with its penalty) in
        // the gate's, each with the assignment held at the parameters of the step.
        let batch = mlp_batch(9);
        for (name, m) in every_variant() {
            let mut ens = mlp_ensemble(0.8);
            let optim = OptimConfig {
                gate_logit_penalty: 0.05,
                ..OptimConfig::default()
            };
            let mut t = EnsembleTrainer::with_matching(m, &optim, &ens);
            t.losses_for_test(&mut ens, &batch, true);
            let ids: Vec<_> = ens.store().ids().collect();
            for id in ids {
                let member = ens.member_params().contains(&id);
                let grad = ens.store().grad(id).clone();
                let x = ens.store().value(id).clone();
                let fd = numeric_grad(&x, |y| {
                    *ens.store_mut().value_mut(id) = y.clone();
                    let (ml, gl) = t.losses_for_test(&mut ens, &batch, false);
                    if member {
                        ml
                    } else {
                        gl
                    }
                });
                *ens.store_mut().value_mut(id) = x;
                assert_close(&grad, &fd, &format!("{name}: {}", ens.store().name(id)));
            }
        }
    }

    #[test]
    fn the_shared_mixtures_gradient_is_the_exact_negative_log_likelihoods() {
        // Fisher's identity: the posterior-weighted losses with ρ = 1/(2σ² n) have the gradient
        // of −mean_i log q_{θ,ψ}(s'_i|s_i,a_i) (Eq. 25) in every parameter.
        let batch = mlp_batch(9);
        for sigma in [0.4, std::f64::consts::FRAC_1_SQRT_2, 1.3] {
            let mut ens = mlp_ensemble(sigma);
            let optim = OptimConfig {
                gate_logit_penalty: 0.0,
                ..OptimConfig::default()
            };
            let m = MatchingConfig::Shared
                .build(&MatchingSettings::default())
                .unwrap();
            let mut t = EnsembleTrainer::with_matching(m, &optim, &ens);
            t.losses_for_test(&mut ens, &batch, true);
            let ids: Vec<_> = ens.store().ids().collect();
            let mut rows = vec![0.0; batch.len()];
            for id in ids {
                let grad = ens.store().grad(id).clone();
                let x = ens.store().value(id).clone();
                let fd = numeric_grad(&x, |y| {
                    *ens.store_mut().value_mut(id) = y.clone();
                    ens.mixture_log_probs(
                        batch.s.as_ref(),
                        batch.a.as_ref(),
                        batch.s_next.as_ref(),
                        &mut rows,
                    );
                    -rows.iter().sum::<f64>() / rows.len() as f64
                });
                *ens.store_mut().value_mut(id) = x;
                assert_close(
                    &grad,
                    &fd,
                    &format!("σ = {sigma}: {}", ens.store().name(id)),
                );
            }
        }
    }

    #[test]
    fn settings_read_from_toml_and_reject_unknown_keys() {
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Run {
            matching: MatchingConfig,
            #[serde(default)]
            settings: MatchingSettings,
        }
        let run: Run = toml::from_str(
            "matching = \"ot\"\n[settings.optim]\nmember_lr = 0.01\n[settings.ot]\nepsilon = 0.1\n",
        )
        .unwrap();
        assert_eq!(run.matching, MatchingConfig::Ot);
        assert_eq!(run.settings.optim.member_lr, 0.01);
        assert_eq!(run.settings.optim.gate_lr, OptimConfig::default().gate_lr);
        assert_eq!(run.settings.ot.epsilon, 0.1);
        assert_eq!(run.settings.ot.tolerance, 1e-3);
        let err = toml::from_str::<Run>("matching = \"emm\"\n")
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("unknown variant `emm`"), "{err}");
        let err = toml::from_str::<MatchingSettings>("[optim]\nlr = 1.0\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("unknown field `lr`"), "{err}");
        let bad = MatchingSettings {
            optim: OptimConfig {
                gate_lr: 0.0,
                ..OptimConfig::default()
            },
            ..Default::default()
        };
        let err = MatchingConfig::Em
            .build::<f32>(&bad)
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("invalid config value `matching_settings.optim.gate_lr` = 0"),
            "{err}"
        );
    }
}
