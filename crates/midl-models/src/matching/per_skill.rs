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
            let q = tape.exp(f.log_gate);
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
        "skill"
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
    use midl_core::Mat;

    use super::*;
    use crate::testing::{fill_quadrant_batch, train_on_quadrants, wind_ensemble};

    const SIGMA: f64 = std::f64::consts::FRAC_1_SQRT_2;

    #[test]
    fn member_z_learns_the_wind_of_the_quadrant_that_skill_z_collected() {
        // Four distinct wind regimes; every row is labelled by the skill that collected it, and
        // skill z has specialised on quadrant z.
        let mut ens = wind_ensemble::<f32>(0, SIGMA);
        let optim = OptimConfig {
            member_lr: 1e-2,
            ..OptimConfig::default()
        };
        let mut matching = PerSkill::new(&ens, &optim, &PerSkillConfig::default());
        let (err, assignment) = train_on_quadrants(&mut matching, &mut ens, true, 256, 400, 0);
        assert!(
            err < 0.02,
            "largest wind error {err}, winds {:?}",
            ens.learned_winds()
        );
        assert_eq!(
            assignment,
            [0, 1, 2, 3],
            "member z must take skill z's wind"
        );
    }

    #[test]
    fn the_gate_learns_which_member_explains_each_quadrant() {
        let mut ens = wind_ensemble::<f32>(1, SIGMA);
        let optim = OptimConfig {
            member_lr: 1e-2,
            gate_lr: 1e-2,
            ..OptimConfig::default()
        };
        let mut matching = PerSkill::new(&ens, &optim, &PerSkillConfig::default());
        train_on_quadrants(&mut matching, &mut ens, true, 256, 600, 1);
        let mut batch = Batch::zeros(400, 2, 2);
        fill_quadrant_batch(
            &mut batch,
            true,
            &mut midl_core::rng::Seeds::new(9).fork("test", 0),
        );
        let mut log_gate = Mat::new();
        ens.gate_log_probs(batch.s.as_ref(), batch.a.as_ref(), &mut log_gate);
        let right = (0..batch.len())
            .filter(|&i| {
                (0..4).all(|k| k == batch.z[i] || log_gate[(i, batch.z[i])] > log_gate[(i, k)])
            })
            .count();
        assert!(
            right as f64 >= 0.97 * batch.len() as f64,
            "the gate picks the right member on {right} of 400 rows"
        );
    }

    #[test]
    fn rows_of_the_exploration_skill_train_the_gate_and_no_member() {
        let mut ens = wind_ensemble::<f64>(2, SIGMA);
        let mut matching = PerSkill::new(&ens, &OptimConfig::default(), &PerSkillConfig::default());
        let mut batch = Batch::zeros(32, 2, 2);
        fill_quadrant_batch(
            &mut batch,
            true,
            &mut midl_core::rng::Seeds::new(2).fork("data", 0),
        );
        batch.z.iter_mut().for_each(|z| *z = 4);
        let before = ens.store().clone();
        matching.update(&mut ens, &batch).unwrap();
        for &id in ens.member_params() {
            assert_eq!(
                ens.store().value(id),
                before.value(id),
                "a member moved on z' data"
            );
        }
        assert!(ens
            .gate_params()
            .iter()
            .any(|&id| ens.store().value(id) != before.value(id)));

        // Unless the config keeps z' rows away from the gate too.
        let cfg = PerSkillConfig {
            gate_on_exploration_rows: false,
        };
        let mut matching = PerSkill::new(&ens, &OptimConfig::default(), &cfg);
        batch.z[0] = 0;
        let before = ens.store().clone();
        matching.update(&mut ens, &batch).unwrap();
        let moved = ens
            .member_params()
            .iter()
            .filter(|&&id| ens.store().value(id) != before.value(id))
            .count();
        assert_eq!(moved, 1, "only member 0 has a row");
    }

    #[test]
    fn a_skill_beyond_the_exploration_skill_is_an_error() {
        let mut ens = wind_ensemble::<f32>(0, SIGMA);
        let mut matching = PerSkill::new(&ens, &OptimConfig::default(), &PerSkillConfig::default());
        let mut batch = Batch::zeros(4, 2, 2);
        batch.z[2] = 5;
        let err = matching.update(&mut ens, &batch).unwrap_err();
        assert_eq!(
            err.to_string(),
            "batch row 2 has skill 5, but skills run from 0 to 4 (4 is the exploration skill z')"
        );
    }
}
