//! Per-skill matching (paper F.2): member z learns from the data of skill z alone (Eq. 26),
//! the gate from all data by the Jensen bound (Eq. 27–28).

use midl_core::Float;
use serde::{Deserialize, Serialize};

use super::{Assignment, GateObjective, MatchInput, Matching};
use crate::Result;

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

/// Member z learns from the rows of skill z alone, `E_{D_z} ‖f_θz(s,a) − s'‖²` (Eq. 26, the
/// expectation over z uniform, so the loss is `(1/|Z|) Σ_z mean_{rows of z}`: `r_iz = 1` on
/// row i's skill and `ρ_i = 1/(|Z| · n_z)`); rows of `z'` have no member. The gate minimises
/// `E_D Σ_z q_ψ(z|s,a) ‖f_θz(s,a) − s'‖²` with the members fixed (Eq. 28). A member with no row
/// in the batch gets no gradient in that step. On TOLD, member z alone rolls out the sequences
/// of skill z, and those of `z'` are rolled out by the gate (see the [module docs](super)).
#[derive(Debug)]
pub struct PerSkill {
    cfg: PerSkillConfig,
    counts: Vec<usize>,
}

impl PerSkill {
    /// Per-skill matching with `cfg`.
    pub fn new(cfg: &PerSkillConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            counts: Vec::new(),
        }
    }
}

impl<T: Float> Matching<T> for PerSkill {
    fn name(&self) -> &'static str {
        "skill"
    }

    fn assign(&mut self, input: &MatchInput<'_, T>, out: &mut Assignment<T>) -> Result<()> {
        let (n, k) = input.shape()?;
        out.reset(n, k);
        out.gate = GateObjective::Bound;
        self.counts.clear();
        self.counts.resize(k + 1, 0);
        input.skills.iter().for_each(|&z| self.counts[z] += 1);
        // Eq. 26: weight 1 / (|Z| · |D_z ∩ batch|) on the rows of skill z, in member z's column.
        for (i, &z) in input.skills.iter().enumerate() {
            if z < k {
                out.responsibilities[(i, z)] = T::ONE;
                out.member_weights[i] = T::of(1.0 / (k * self.counts[z]) as f64);
            }
        }
        // Eq. 28 over all rows, or over the skills' rows alone.
        if self.cfg.gate_on_exploration_rows || self.counts[k] == 0 {
            out.gate_weights.fill(T::of(1.0 / n.max(1) as f64));
        } else {
            let skill_rows = (n - self.counts[k]).max(1);
            for (g, &z) in out.gate_weights.iter_mut().zip(input.skills) {
                *g = if z < k {
                    T::of(1.0 / skill_rows as f64)
                } else {
                    T::ZERO
                };
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use midl_core::Mat;

    use super::*;
    use crate::testing::{fill_quadrant_batch, train_on_quadrants, trainer, wind_ensemble};
    use crate::{Batch, OptimConfig};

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
        let mut matching = trainer(PerSkill::new(&PerSkillConfig::default()), &optim, &ens);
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
        let mut matching = trainer(PerSkill::new(&PerSkillConfig::default()), &optim, &ens);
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
        let mut matching = trainer(
            PerSkill::new(&PerSkillConfig::default()),
            &OptimConfig::default(),
            &ens,
        );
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
        let mut matching = trainer(PerSkill::new(&cfg), &OptimConfig::default(), &ens);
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
        let mut matching = trainer(
            PerSkill::new(&PerSkillConfig::default()),
            &OptimConfig::default(),
            &ens,
        );
        let mut batch = Batch::zeros(4, 2, 2);
        batch.z[2] = 5;
        let err = matching.update(&mut ens, &batch).unwrap_err();
        assert_eq!(
            err.to_string(),
            "batch row 2 has skill 5, but skills run from 0 to 4 (4 is the exploration skill z')"
        );
    }
}
