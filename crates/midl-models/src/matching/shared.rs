//! Shared matching, for UMP: every member learns from every row, whichever skill collected it.

use midl_core::Float;
use serde::{Deserialize, Serialize};

use super::{Matching, MatchingStats, OptimConfig, Trainer};
use crate::{Batch, Ensemble, Result};

/// The loss of [`Shared`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SharedLoss {
    /// Members and gate together maximise the gated mixture likelihood, Eq. 10 computed
    /// exactly by Eq. 25: `−mean_i logsumexp_z(log q_θ(s'_i|z) + log q_ψ(z|s_i,a_i))`. The
    /// default: the gated mixture that the paper gives every method in Section 4.2.
    #[default]
    Mixture,
    /// Every member on every row by its own squared error, as URLB's Disagreement trains its
    /// ensemble (no bootstrapping); the gate by Eq. 28.
    Independent,
}

/// Settings of [`Shared`].
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SharedConfig {
    /// The loss; default [`SharedLoss::Mixture`].
    pub loss: SharedLoss,
}

/// All members on all data: the matching of UMP, which has no skills to match (paper D.3). The
/// batch's skill labels play no part.
#[derive(Debug)]
pub struct Shared<T: Float = f32> {
    cfg: SharedConfig,
    trainer: Trainer<T>,
}

impl<T: Float> Shared<T> {
    /// Shared matching for `ensemble`, with Adam as `optim` says.
    pub fn new(ensemble: &Ensemble<T>, optim: &OptimConfig, cfg: &SharedConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            trainer: Trainer::new(ensemble, optim),
        }
    }
}

impl<T: Float> Matching<T> for Shared<T> {
    fn update(&mut self, ensemble: &mut Ensemble<T>, batch: &Batch<T>) -> Result<MatchingStats> {
        let f = self.trainer.forward(ensemble, batch)?;
        let log_likelihood = self.trainer.log_likelihood(&f);
        let n = batch.len();
        let inv_n = T::of(1.0 / n.max(1) as f64);
        let (member_loss, gate_loss) = match self.cfg.loss {
            SharedLoss::Mixture => {
                let tape = &mut self.trainer.tape;
                let joint = tape.add(f.log_q, f.log_gate);
                let ll = tape.logsumexp(joint);
                let total = tape.sum(ll);
                let nll = tape.scale(total, -inv_n);
                // One loss trains both; the gate's share is reported as zero.
                let zero = tape.scale(nll, T::ZERO);
                (nll, zero)
            }
            SharedLoss::Independent => {
                let w = &mut self.trainer.weights;
                w.resize_with(n, ensemble.num_members(), |_, _| T::ZERO);
                w.fill(inv_n);
                let member_loss = self.trainer.weighted_member_loss(&f);
                (member_loss, self.trainer.gate_bound_loss(&f))
            }
        };
        let (member_loss, gate_loss) = self.trainer.step(ensemble, &f, member_loss, gate_loss)?;
        Ok(MatchingStats {
            member_loss,
            gate_loss,
            log_likelihood,
            sinkhorn: None,
            reseeds: 0,
        })
    }

    fn name(&self) -> &'static str {
        "shared"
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
    use crate::testing::{fill_quadrant_batch, wind_ensemble};

    #[test]
    fn both_losses_raise_the_mixture_likelihood_of_a_fixed_batch() {
        for loss in [SharedLoss::Mixture, SharedLoss::Independent] {
            let mut ens = wind_ensemble::<f32>(7, std::f64::consts::FRAC_1_SQRT_2);
            let mut matching = Shared::new(&ens, &OptimConfig::default(), &SharedConfig { loss });
            let mut batch = Batch::zeros(128, 2, 2);
            fill_quadrant_batch(&mut batch, false, &mut Seeds::new(7).fork("data", 0));
            let first = matching.update(&mut ens, &batch).unwrap().log_likelihood;
            let mut last = first;
            for _ in 0..300 {
                last = matching.update(&mut ens, &batch).unwrap().log_likelihood;
            }
            assert!(last > first + 0.01, "{loss:?}: {first} -> {last}");
        }
    }
}
