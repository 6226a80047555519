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
        let (member_loss, gate_loss) = self.trainer.step(ensemble, member_loss, gate_loss)?;
        Ok(MatchingStats {
            member_loss,
            gate_loss,
            log_likelihood,
            sinkhorn: None,
        })
    }

    fn name(&self) -> &'static str {
        "shared"
    }
}
