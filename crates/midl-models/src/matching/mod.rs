//! Dynamic matching: how a batch of transitions is shared out among the members, and how the
//! gate `q_ψ(z|s,a)` learns to predict the share (paper Eq. 9–10 and Appendices F.2, G).
//!
//! Every variant implements the object-safe [`Matching`] trait, whose
//! [`update`](Matching::update) is one gradient step of the members and the gate on one batch:
//!
//! | config | type | members | gate |
//! | --- | --- | --- | --- |
//! | `skill` | [`PerSkill`] | member z on the rows of skill z (F.2, Eq. 26) | Eq. 28 |
//! | `em` | [`Em`] | responsibility-weighted (G.1, Eq. 30–31) | toward the posterior (Eq. 29) |
//! | `ot` | [`Ot`] | transport-plan-weighted (G.2, Eq. 34–38) | Eq. 28 |
//! | `shared` | [`Shared`] | every member on every row through the gated mixture (Eq. 10, 25) | the same loss |
//!
//! [`MatchingConfig::build`] is the one place where the config's name becomes an
//! implementation. All variants share the tape-recording core (`Trainer`): it keeps one
//! [`Tape`], the two optimisers and the constant buffers, so that an update allocates nothing
//! after the first batch of a size.
//!
//! Losses and the transport cost use the squared error `‖f_θz(s,a) − s'‖²` wherever the paper
//! replaces `−log q_θ(s'|s,a,z)` by it (F.2); the standard deviation `σ` enters where the
//! Gaussian's scale matters: the posterior of Eq. 30 and the mixture likelihood of Eq. 25.

mod em;
mod ot;
mod per_skill;
mod reseed;
mod shared;

use std::fmt;

use midl_core::optim::{Adam, AdamConfig};
use midl_core::ot::SinkhornStats;
use midl_core::{Float, Mat, Tape, Var};
use serde::{Deserialize, Serialize};

pub use em::{Em, EmConfig};
pub use ot::{Ot, OtConfig};
pub use per_skill::{PerSkill, PerSkillConfig};
pub use shared::{Shared, SharedConfig, SharedLoss};

use crate::error::invalid;
use crate::{Batch, Ensemble, Error, Result};

/// One way of training the members and the gate on a batch (see the [module docs](self)).
pub trait Matching<T: Float = f32>: fmt::Debug + Send {
    /// One gradient step of the members and the gate of `ensemble` on `batch`.
    ///
    /// # Errors
    /// [`Error::SkillOutOfRange`] for a bad skill label; [`Error::NonFinite`] if a loss is not
    /// finite (the parameters are then left unchanged); [`Error::Core`] if the optimal transport
    /// does not converge.
    fn update(&mut self, ensemble: &mut Ensemble<T>, batch: &Batch<T>) -> Result<MatchingStats>;

    /// The config name of the variant (`skill`, `em`, `ot`, `shared`).
    fn name(&self) -> &'static str;

    /// The two Adam optimisers, members' then gate's, for checkpoints: their moments export
    /// with [`Adam::export_state`] against [`Ensemble::store`], their step counts with
    /// [`Adam::step_count`]. Nothing else of a variant outlives an update.
    fn optimisers(&self) -> [&Adam<T>; 2];

    /// The two Adam optimisers, members' then gate's, mutably, to restore a checkpoint with
    /// [`Adam::import_state`].
    fn optimisers_mut(&mut self) -> [&mut Adam<T>; 2];
}

/// What one [`Matching::update`] reports.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MatchingStats {
    /// The members' loss as the variant defines it (a weighted mean squared error, or the
    /// negative mixture log-likelihood for [`Shared`] with [`SharedLoss::Mixture`]).
    pub member_loss: f64,
    /// The gate's loss as the variant defines it.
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

/// The optimiser settings shared by every matching variant: one Adam for the members and one
/// for the gate, with PyTorch's `β = (0.9, 0.999)` and `ε = 1e-8`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OptimConfig {
    /// Adam's learning rate for the members; positive. Default `1e-3`, TD-MPC's model
    /// learning rate on state inputs.
    pub member_lr: f64,
    /// Adam's learning rate for the gate; positive. Default `1e-3`, as the members.
    pub gate_lr: f64,
    /// `λ` of a penalty `λ · mean_i Σ_z l_iz²` on the gate's logits `l`, added to the gate's
    /// loss in every variant; non-negative and finite. Default `1e-4`.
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

/// The settings of every matching variant: the shared optimiser and one table per variant (only
/// the chosen variant's table is read).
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
    /// The variant as a trait object, with its optimisers set up for `ensemble`.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] if `settings` fails [`MatchingSettings::validate`].
    pub fn build<T: Float>(
        self,
        settings: &MatchingSettings,
        ensemble: &Ensemble<T>,
    ) -> Result<Box<dyn Matching<T>>> {
        settings.validate("matching_settings")?;
        Ok(match self {
            MatchingConfig::Skill => {
                Box::new(PerSkill::new(ensemble, &settings.optim, &settings.skill))
            }
            MatchingConfig::Em => Box::new(Em::new(ensemble, &settings.optim, &settings.em)),
            MatchingConfig::Ot => Box::new(Ot::new(ensemble, &settings.optim, &settings.ot)?),
            MatchingConfig::Shared => {
                Box::new(Shared::new(ensemble, &settings.optim, &settings.shared))
            }
        })
    }
}

// -------------------------------------------------------------------- the shared core

/// The nodes of one recorded forward pass.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Forward {
    /// `‖f_θz(s_i, a_i) − s'_i‖²`: (n, K), differentiable in the members.
    pub sq_err: Var,
    /// `log q_θ(s'_i|s_i,a_i,z)`, the full Gaussian log-density: (n, K).
    pub log_q: Var,
    /// The gate's logits: (n, K).
    pub logits: Var,
    /// `log q_ψ(z|s_i,a_i)`: (n, K).
    pub log_gate: Var,
}

/// The tape, optimisers and buffers that every variant uses.
#[derive(Debug)]
pub(crate) struct Trainer<T: Float> {
    pub tape: Tape<T>,
    member_opt: Adam<T>,
    gate_opt: Adam<T>,
    vars: Vec<Var>,
    /// An (n, K) constant the variant fills: loss weights of the members.
    pub weights: Mat<T>,
    /// A second (n, K) constant: the log-posterior of EM.
    pub aux: Mat<T>,
    /// n values: per-row mixture log-likelihoods.
    rows: Vec<T>,
    logit_penalty: f64,
}

impl<T: Float> Trainer<T> {
    /// The members' and the gate's optimisers (see [`Matching::optimisers`]).
    pub fn optimisers(&self) -> [&Adam<T>; 2] {
        [&self.member_opt, &self.gate_opt]
    }

    /// The members' and the gate's optimisers, mutably.
    pub fn optimisers_mut(&mut self) -> [&mut Adam<T>; 2] {
        [&mut self.member_opt, &mut self.gate_opt]
    }

    pub fn new(ensemble: &Ensemble<T>, optim: &OptimConfig) -> Self {
        let store = ensemble.store();
        Self {
            tape: Tape::new(),
            member_opt: Adam::for_params(
                store,
                ensemble.member_params().iter().copied(),
                adam(optim.member_lr),
            ),
            gate_opt: Adam::for_params(
                store,
                ensemble.gate_params().iter().copied(),
                adam(optim.gate_lr),
            ),
            vars: Vec::new(),
            weights: Mat::new(),
            aux: Mat::new(),
            rows: Vec::new(),
            logit_penalty: optim.gate_logit_penalty,
        }
    }

    /// Clears the tape and records every member's squared error and log-density on every row,
    /// and the gate, for `batch` (whose shapes and skills are checked).
    pub fn forward(&mut self, ens: &Ensemble<T>, batch: &Batch<T>) -> Result<Forward> {
        batch.check(ens.state_dim(), ens.action_dim(), ens.num_members())?;
        let exec = ens.exec();
        self.member_opt.set_exec(exec);
        self.gate_opt.set_exec(exec);
        let tape = &mut self.tape;
        tape.set_exec(exec);
        tape.clear();
        let s = tape.constant(batch.s.as_ref());
        let a = tape.constant(batch.a.as_ref());
        let s_next = tape.constant(batch.s_next.as_ref());
        self.vars.clear();
        for k in 0..ens.num_members() {
            let pred = ens.predict(tape, k, s, a);
            let err = tape.sub(pred, s_next);
            let sq = tape.square(err);
            self.vars.push(tape.row_sum(sq));
        }
        let sq_err = tape.concat_cols(&self.vars);
        let sigma = ens.sigma().to_f64();
        let d = ens.state_dim() as f64;
        let scaled = tape.scale(sq_err, T::of(-0.5 / (sigma * sigma)));
        let log_norm = -d * (sigma.ln() + 0.5 * (2.0 * std::f64::consts::PI).ln());
        let log_q = tape.add_scalar(scaled, T::of(log_norm));
        let sa = tape.concat_cols(&[s, a]);
        let logits = ens.gate_logits(tape, sa);
        let log_gate = tape.log_softmax(logits);
        // The variants read these values in scalar loops (see `crate::simd`).
        crate::simd::end_wide_vector_state();
        Ok(Forward {
            sq_err,
            log_q,
            logits,
            log_gate,
        })
    }

    /// The mean of `log q_{θ,ψ}(s'|s,a)` (Eq. 25) over the recorded batch.
    pub fn log_likelihood(&mut self, f: &Forward) -> f64 {
        let (lq, lg) = (self.tape.value(f.log_q), self.tape.value(f.log_gate));
        self.rows.resize(lq.nrows(), T::ZERO);
        midl_core::dist::mixture_log_likelihood_values(lq.as_ref(), lg.as_ref(), &mut self.rows);
        self.rows.iter().map(|x| x.to_f64()).sum::<f64>() / self.rows.len().max(1) as f64
    }

    /// Eq. 28, the gate's side of the Jensen bound (Eq. 27): `mean_i Σ_z q_ψ(z|s_i,a_i)
    /// ‖f_θz(s_i,a_i) − s'_i‖²`, with the members held fixed.
    pub fn gate_bound_loss(&mut self, f: &Forward) -> Var {
        let tape = &mut self.tape;
        let n = tape.shape(f.sq_err).0;
        let q = tape.exp(f.log_gate);
        let err = tape.stop_grad(f.sq_err);
        let weighted = tape.mul(q, err);
        let total = tape.sum(weighted);
        tape.scale(total, T::of(1.0 / n.max(1) as f64))
    }

    /// `Σ_iz weights_iz · sq_err_iz`, with `weights` as a constant. Weights below `1e-30` are
    /// set to zero first: their terms are negligible, and as `f32` subnormals they would slow
    /// the backward pass several times over.
    pub fn weighted_member_loss(&mut self, f: &Forward) -> Var {
        flush_tiny(&mut self.weights);
        let tape = &mut self.tape;
        let w = tape.constant(self.weights.as_ref());
        let weighted = tape.mul(f.sq_err, w);
        tape.sum(weighted)
    }

    /// Adds the logit penalty ([`OptimConfig::gate_logit_penalty`]) to `gate_loss`,
    /// backpropagates `member_loss + gate_loss`, steps both optimisers and zeroes the
    /// gradients; returns the two losses. Nothing changes if either loss is not finite.
    pub fn step(
        &mut self,
        ens: &mut Ensemble<T>,
        f: &Forward,
        member_loss: Var,
        gate_loss: Var,
    ) -> Result<(f64, f64)> {
        let gate_loss = if self.logit_penalty > 0.0 {
            let tape = &mut self.tape;
            let n = tape.shape(f.logits).0.max(1);
            let sq = tape.square(f.logits);
            let total = tape.sum(sq);
            let penalty = tape.scale(total, T::of(self.logit_penalty / n as f64));
            tape.add(gate_loss, penalty)
        } else {
            gate_loss
        };
        let (ml, gl) = (
            self.tape.scalar(member_loss).to_f64(),
            self.tape.scalar(gate_loss).to_f64(),
        );
        if !ml.is_finite() {
            return Err(Error::NonFinite {
                what: format!("the members' matching loss ({ml})"),
            });
        }
        if !gl.is_finite() {
            return Err(Error::NonFinite {
                what: format!("the gate's loss ({gl})"),
            });
        }
        let total = self.tape.add(member_loss, gate_loss);
        self.tape.backward(total);
        crate::simd::end_wide_vector_state();
        let store = ens.store_mut();
        self.tape.accumulate_grads(store);
        self.member_opt.step(store);
        self.gate_opt.step(store);
        store.zero_grads();
        Ok((ml, gl))
    }
}

/// PyTorch's Adam with learning rate `lr`.
fn adam(lr: f64) -> AdamConfig {
    AdamConfig {
        lr,
        ..AdamConfig::default()
    }
}

/// Sets the entries of `m` below `1e-30` in magnitude to zero (see
/// [`Trainer::weighted_member_loss`]).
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
    use midl_core::rng::Seeds;

    use super::*;
    use crate::testing::{fill_quadrant_batch, wind_ensemble};

    const ALL: [MatchingConfig; 4] = [
        MatchingConfig::Skill,
        MatchingConfig::Em,
        MatchingConfig::Ot,
        MatchingConfig::Shared,
    ];

    #[test]
    fn every_variant_raises_the_likelihood_of_data_it_can_fit() {
        for kind in ALL {
            let mut ens = wind_ensemble::<f32>(11, std::f64::consts::FRAC_1_SQRT_2);
            let mut matching = kind.build(&MatchingSettings::default(), &ens).unwrap();
            assert_eq!(
                toml::Value::try_from(kind).unwrap().as_str(),
                Some(matching.name())
            );
            let mut batch = Batch::zeros(128, 2, 2);
            let mut rng = Seeds::new(11).fork("data", 0);
            let mut lls = Vec::new();
            for _ in 0..400 {
                fill_quadrant_batch(&mut batch, true, &mut rng);
                let stats = matching.update(&mut ens, &batch).unwrap();
                assert!(stats.member_loss.is_finite() && stats.gate_loss.is_finite());
                assert_eq!(stats.sinkhorn.is_some(), kind == MatchingConfig::Ot);
                lls.push(stats.log_likelihood);
            }
            let mean = |xs: &[f64]| xs.iter().sum::<f64>() / xs.len() as f64;
            let (first, last) = (mean(&lls[..20]), mean(&lls[lls.len() - 20..]));
            assert!(
                last > first,
                "{kind:?}: mean log-likelihood {first} -> {last}"
            );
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
        let ens = wind_ensemble::<f32>(0, 0.5);
        let err = MatchingConfig::Em
            .build(&bad, &ens)
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("invalid config value `matching_settings.optim.gate_lr` = 0"),
            "{err}"
        );
    }
}
