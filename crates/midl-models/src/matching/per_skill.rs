//! Per-skill matching (paper F.2): member z learns from the data of skill z alone (Eq. 26),
//! the gate from all data by the Jensen bound (Eq. 27–28).

use midl_core::Float;
use serde::{Deserialize, Serialize};

use super::{Matching, MatchingStats, OptimConfig, Trainer};
use crate::{Batch, Ensemble, Result};

/// Settings of [`PerSkill`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PerSkillConfig {
    /// Whether rows of the exploration skill `z'` train the gate. Default `true`: Eq. 10 and 28
    /// take the expectation over all of `D`, and `z'` data is part of `D`; no member learns from
    /// them either way (Eq. 9 sums over the skills in `Z`, and `z'` has no member).
    pub gate_on_exploration_rows: bool,
}

impl Default for PerSkillConfig {
    fn default() -> Self {
        Self {
            gate_on_exploration_rows: true,
        }
    }
}

/// Member z minimises `E_{D_z} ‖f_θz(s,a) − s'‖²` on the batch rows of skill z (Eq. 26, the
/// expectation over z uniform, so the loss is `(1/|Z|) Σ_z mean_{rows of z}`); the gate minimises
/// `E_D Σ_z q_ψ(z|s,a) ‖f_θz(s,a) − s'‖²` with the members fixed (Eq. 28). A member with no row
/// in the batch gets no gradient in that step.
#[derive(Debug)]
pub struct PerSkill<T: Float = f32> {
    cfg: PerSkillConfig,
    trainer: Trainer<T>,
    counts: Vec<usize>,
}

impl<T: Float> PerSkill<T> {
    /// Per-skill matching for `ensemble`, with Adam as `optim` says.
    pub fn new(ensemble: &Ensemble<T>, optim: &OptimConfig, cfg: &PerSkillConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            trainer: Trainer::new(ensemble, optim),
            counts: Vec::new(),
        }
    }
}

impl<T: Float> Matching<T> for PerSkill<T> {
    fn update(&mut self, ensemble: &mut Ensemble<T>, batch: &Batch<T>) -> Result<MatchingStats> {
        let f = self.trainer.forward(ensemble, batch)?;
        let log_likelihood = self.trainer.log_likelihood(&f);
        let (n, k) = (batch.len(), ensemble.num_members());

        // Eq. 26: weight 1 / (|Z| · |D_z ∩ batch|) on the rows of skill z, in member z's column.
        self.counts.clear();
        self.counts.resize(k + 1, 0);
        batch.z.iter().for_each(|&z| self.counts[z] += 1);
        let w = &mut self.trainer.weights;
        w.resize_with(n, k, |_, _| T::ZERO);
        w.fill(T::ZERO);
        for (i, &z) in batch.z.iter().enumerate() {
            if z < k {
                w[(i, z)] = T::of(1.0 / (k * self.counts[z]) as f64);
            }
        }
        let member_loss = self.trainer.weighted_member_loss(&f);

        // Eq. 28 over all rows, or over the skills' rows alone.
        let gate_loss = if self.cfg.gate_on_exploration_rows || self.counts[k] == 0 {
            self.trainer.gate_bound_loss(&f)
        } else {
            let tape = &mut self.trainer.tape;
            let q = tape.softmax(f.logits);
            let err = tape.stop_grad(f.sq_err);
            let weighted = tape.mul(q, err);
            let per_row = tape.row_sum(weighted);
            let aux = &mut self.trainer.aux;
            aux.resize_with(n, 1, |_, _| T::ZERO);
            let skill_rows = n - self.counts[k];
            for (i, &z) in batch.z.iter().enumerate() {
                aux[(i, 0)] = if z < k {
                    T::of(1.0 / skill_rows.max(1) as f64)
                } else {
                    T::ZERO
                };
            }
            let mask = tape.constant(aux.as_ref());
            let masked = tape.mul(per_row, mask);
            tape.sum(masked)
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
        "skill"
    }
}
