//! Expectation-maximisation matching (paper G.1): the skill labels are ignored, and each row is
//! shared among the members by its posterior (Eq. 30).

use midl_core::Float;
use serde::{Deserialize, Serialize};

use super::{Matching, MatchingStats, OptimConfig, Trainer};
use crate::{Batch, Ensemble, Result};

/// Settings of [`Em`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EmConfig {
    /// Whether the gate's E-step objective is Eq. 29 as written, the reverse divergence
    /// `KL(q_ψ(z|s,a) ‖ p(z|s,a,s',θ))`, or (`false`) the forward one, the cross-entropy
    /// `−Σ_z p(z|s,a,s',θ) log q_ψ(z|s,a)` of the classical EM for mixtures of experts. Default
    /// `true`, the paper's Eq. 29. For deterministic dynamics both have the same minimiser.
    pub reverse_kl: bool,
}

impl Default for EmConfig {
    fn default() -> Self {
        Self { reverse_kl: true }
    }
}

/// One EM iteration per update, with gradient steps in place of exact maximisations
/// (generalised EM):
///
/// - E-step: the responsibilities `p(z|s,a,s',θ) = q_θ(s'|s,a,z) q_ψ(z|s,a) / q_{θ,ψ}(s'|s,a)`
///   (Eq. 30) with the members and the gate before this step (`ψ_{k−1}`), held constant.
/// - Gate: one step on `mean_i KL(q_ψ(·|s_i,a_i) ‖ p(·|s_i,a_i,s'_i))` (Eq. 29; see
///   [`EmConfig::reverse_kl`]).
/// - M-step: one step of the members on `mean_i Σ_z p(z|s_i,a_i,s'_i) ‖f_θz(s_i,a_i) − s'_i‖²`
///   (Eq. 31 with F.2's squared error for `−log q_θ`).
///
/// The batch's skill labels play no part (rows of `z'` included).
#[derive(Debug)]
pub struct Em<T: Float = f32> {
    cfg: EmConfig,
    trainer: Trainer<T>,
}

impl<T: Float> Em<T> {
    /// EM matching for `ensemble`, with Adam as `optim` says.
    pub fn new(ensemble: &Ensemble<T>, optim: &OptimConfig, cfg: &EmConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            trainer: Trainer::new(ensemble, optim),
        }
    }
}

impl<T: Float> Matching<T> for Em<T> {
    fn update(&mut self, ensemble: &mut Ensemble<T>, batch: &Batch<T>) -> Result<MatchingStats> {
        let f = self.trainer.forward(ensemble, batch)?;
        let log_likelihood = self.trainer.log_likelihood(&f);
        let (n, k) = (batch.len(), ensemble.num_members());

        // E-step (Eq. 30), in the log domain: log p = log q_θ + log q_ψ − logsumexp(·).
        let Trainer {
            tape, weights, aux, ..
        } = &mut self.trainer;
        let (lq, lg) = (tape.value(f.log_q), tape.value(f.log_gate));
        weights.resize_with(n, k, |_, _| T::ZERO);
        aux.resize_with(n, k, |_, _| T::ZERO);
        let inv_n = T::of(1.0 / n.max(1) as f64);
        for i in 0..n {
            let mut max = -T::infinity();
            for z in 0..k {
                max = max.max(lq[(i, z)] + lg[(i, z)]);
            }
            let sum: T = (0..k).map(|z| (lq[(i, z)] + lg[(i, z)] - max).exp()).sum();
            let lse = max + sum.ln();
            for z in 0..k {
                let log_post = lq[(i, z)] + lg[(i, z)] - lse;
                aux[(i, z)] = log_post;
                weights[(i, z)] = log_post.exp() * inv_n;
            }
        }

        // M-step for the members (Eq. 31).
        let member_loss = self.trainer.weighted_member_loss(&f);

        // The gate toward the posterior (Eq. 29).
        let tape = &mut self.trainer.tape;
        let gate_loss = if self.cfg.reverse_kl {
            let log_post = tape.constant(self.trainer.aux.as_ref());
            let q = tape.exp(f.log_gate);
            let log_ratio = tape.sub(f.log_gate, log_post);
            let kl = tape.mul(q, log_ratio);
            let total = tape.sum(kl);
            tape.scale(total, inv_n)
        } else {
            // The weights already hold p / n, flushed of subnormals.
            let post = tape.constant(self.trainer.weights.as_ref());
            let ce = tape.mul(post, f.log_gate);
            let total = tape.sum(ce);
            tape.neg(total)
        };

        let (member_loss, gate_loss) = self.trainer.step(ensemble, &f, member_loss, gate_loss)?;
        Ok(MatchingStats {
            member_loss,
            gate_loss,
            log_likelihood,
            sinkhorn: None,
        })
    }

    fn name(&self) -> &'static str {
        "em"
    }

    fn optimisers(&self) -> [&midl_core::optim::Adam<T>; 2] {
        self.trainer.optimisers()
    }

    fn optimisers_mut(&mut self) -> [&mut midl_core::optim::Adam<T>; 2] {
        self.trainer.optimisers_mut()
    }
}

#[cfg(test)]
mod tests {
    use midl_core::rng::Seeds;

    use super::*;
    use crate::testing::{fill_quadrant_batch, train_on_quadrants, wind_ensemble};

    const SIGMA: f64 = std::f64::consts::FRAC_1_SQRT_2;

    #[test]
    fn assigns_the_members_one_to_one_to_the_winds_without_skill_labels() {
        // Rows come from the four quadrants at random and all carry skill 0.
        // The winds take a learning rate of 1e-2: with 1e-3, EM needs more steps and can sit
        // longer with two members on one wind.
        let mut ens = wind_ensemble::<f32>(0, SIGMA);
        let optim = OptimConfig {
            member_lr: 1e-2,
            gate_lr: 1e-2,
            ..OptimConfig::default()
        };
        let mut matching = Em::new(&ens, &optim, &EmConfig::default());
        let (err, _) = train_on_quadrants(&mut matching, &mut ens, false, 256, 1500, 0);
        assert!(
            err < 0.02,
            "largest wind error {err}, winds {:?}",
            ens.learned_winds()
        );
    }

    #[test]
    fn never_decreases_the_mixture_likelihood_on_a_fixed_batch() {
        for (seed, reverse_kl) in [(3, true), (4, true), (5, false)] {
            let mut ens = wind_ensemble::<f64>(seed, SIGMA);
            let mut matching = Em::new(&ens, &OptimConfig::default(), &EmConfig { reverse_kl });
            let mut batch = Batch::zeros(256, 2, 2);
            fill_quadrant_batch(&mut batch, false, &mut Seeds::new(seed).fork("data", 0));
            let mut last = f64::NEG_INFINITY;
            for it in 0..400 {
                let ll = matching.update(&mut ens, &batch).unwrap().log_likelihood;
                assert!(
                    ll >= last - 1e-12 * last.abs(),
                    "seed {seed}: iteration {it} lowered it from {last} to {ll}"
                );
                last = ll;
            }
        }
    }
}
