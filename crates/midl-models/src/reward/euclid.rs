//! EUCLID's intrinsic reward (Yuan et al., 2023; paper Eq. 16, D.3, H.5): the variance of its
//! multi-head dynamics model plus a diversity term between the skills' policies.

use midl_core::Float;
use serde::{Deserialize, Serialize};

use super::{check_finite, check_out, check_rows, IntrinsicReward};
use crate::error::invalid;
use crate::{Batch, Result, TransitionScores};

/// Which way the ratio of Eq. 16's diversity term is read.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DiversitySign {
    /// `log π(a|s,z) − log π̃(a|s)`: its expectation under skill z's own actions is
    /// `KL(π(·|s,z) ‖ π̃(·|s)) ≥ 0`, largest when z acts unlike the average of the skills, the
    /// purpose D.3 states ("encourage the diversity of skill by regulating with the
    /// KL-divergence between conditional policies"). The default.
    #[default]
    Diverse,
    /// `log π̃(a|s) − log π(a|s,z)`, the ratio as Eq. 16 prints it: its expectation is
    /// `−KL(π(·|s,z) ‖ π̃(·|s)) ≤ 0`, so maximising it draws every skill to the average.
    Printed,
}

/// Settings of [`EuclidReward`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EuclidConfig {
    /// Weight of the heads' variance; finite. Default 1 (Eq. 16 is a proportionality with
    /// both terms unweighted).
    pub disagreement_scale: f64,
    /// Weight of the diversity term; finite. Default 1.
    pub diversity_scale: f64,
    /// How the ratio is read. Default [`DiversitySign::Diverse`].
    pub sign: DiversitySign,
    /// The share of pretraining between two new policy heads: skill `i` acts from `i ·
    /// new_head_every · steps` on; in `[0, 1]`, 0 for every skill from the start. Default
    /// 0.25, H.5's "a new policy head every 500k steps" of 2M, scaled to the run's length.
    pub new_head_every: f64,
}

impl Default for EuclidConfig {
    fn default() -> Self {
        Self {
            disagreement_scale: 1.0,
            diversity_scale: 1.0,
            sign: DiversitySign::Diverse,
            new_head_every: 0.25,
        }
    }
}

/// Eq. 16, `r ∝ Var{g_i(s'|s,a)} + log π̃(·|z)/π(·|z)` with `π̃ = (1/N) Σ_i π(·|z_i)`, read as
///
/// `r = disagreement_scale · Dis(s,a) + diversity_scale · (log π(a|s,z) − log π̃(a|s))`
///
/// ([`DiversitySign`] says why this way round, and gives the printed one). `Dis` is the
/// disagreement of the backbone's members, the heads of the multi-head model, each trained
/// on its own skill's data (per-skill matching, D.3); `π(a|s,z_i)` are the skill policies'
/// densities of the row's action, [`TransitionScores::policy_log_probs`], over the skills
/// introduced so far (its columns: H.5's policy heads, one more every
/// [`EuclidConfig::new_head_every`]), and `π̃` their average. With one head the term is 0.
/// Rows of a skill without a column (`z'`) get the disagreement term alone.
#[derive(Debug)]
pub struct EuclidReward<T: Float = f32> {
    disagreement_scale: T,
    diversity_scale: T,
    sign: DiversitySign,
    new_head_every: f64,
}

impl<T: Float> EuclidReward<T> {
    /// The reward; `num_members` is the heads of the dynamics model (checked against the
    /// scores).
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] for a setting out of range.
    pub fn new(cfg: &EuclidConfig, num_members: usize) -> Result<Self> {
        let key = "reward_settings.euclid";
        check_finite(&format!("{key}.disagreement_scale"), cfg.disagreement_scale)?;
        check_finite(&format!("{key}.diversity_scale"), cfg.diversity_scale)?;
        if !(0.0..=1.0).contains(&cfg.new_head_every) {
            return Err(invalid(
                &format!("{key}.new_head_every"),
                cfg.new_head_every,
                "must be a share of the run in [0, 1]",
            ));
        }
        let _ = num_members;
        Ok(Self {
            disagreement_scale: T::of(cfg.disagreement_scale),
            diversity_scale: T::of(cfg.diversity_scale),
            sign: cfg.sign,
            new_head_every: cfg.new_head_every,
        })
    }
}

impl<T: Float> IntrinsicReward<T> for EuclidReward<T> {
    #[track_caller]
    fn reward(
        &mut self,
        scores: &TransitionScores<T>,
        batch: &Batch<T>,
        out: &mut [T],
    ) -> Result<()> {
        check_rows(scores, batch, out)?;
        let lp = &scores.policy_log_probs;
        let m = lp.ncols();
        if m > 0 {
            assert_eq!(
                lp.nrows(),
                batch.len(),
                "EuclidReward: policy_log_probs must have a row per transition"
            );
        }
        let log_m = T::of((m.max(1) as f64).ln());
        for (i, (o, &z)) in out.iter_mut().zip(&batch.z).enumerate() {
            let mut r = self.disagreement_scale * scores.disagreement[i];
            if z < m {
                let max = (0..m).map(|k| lp[(i, k)]).fold(T::of(f64::MIN), T::max);
                let lse = (0..m)
                    .map(|k| (lp[(i, k)] - max).exp())
                    .fold(T::ZERO, |a, b| a + b)
                    .ln()
                    + max;
                let log_avg = lse - log_m;
                let ratio = lp[(i, z)] - log_avg;
                r += self.diversity_scale
                    * match self.sign {
                        DiversitySign::Diverse => ratio,
                        DiversitySign::Printed => -ratio,
                    };
            }
            *o = r;
        }
        check_out(out, "EUCLID")
    }

    fn name(&self) -> &'static str {
        "euclid"
    }

    fn needs_policy_log_probs(&self) -> bool {
        true
    }

    fn new_skill_every(&self) -> Option<f64> {
        (self.new_head_every > 0.0).then_some(self.new_head_every)
    }
}

#[cfg(test)]
mod tests {
    use midl_core::Mat;

    use super::*;

    #[test]
    fn the_reward_is_the_variance_plus_the_log_ratio_to_the_average_policy() {
        // Three heads introduced, two rows: by hand from Eq. 16.
        let mut scores = TransitionScores::<f64>::new();
        scores.member_log_probs = Mat::zeros(2, 4);
        scores.gate_log_probs = Mat::zeros(2, 4);
        scores.mixture_log_probs = vec![0.0; 2];
        scores.disagreement = vec![0.3, 0.5];
        let lp = [[-1.0, -2.0, -4.0], [-0.5, -0.5, -3.0]];
        scores.policy_log_probs = Mat::from_fn(2, 3, |i, k| lp[i][k]);
        let mut batch = Batch::<f64>::zeros(2, 2, 2);
        batch.z = vec![0, 2];
        for (sign, flip) in [
            (DiversitySign::Diverse, 1.0),
            (DiversitySign::Printed, -1.0),
        ] {
            let cfg = EuclidConfig {
                disagreement_scale: 2.0,
                diversity_scale: 0.5,
                sign,
                ..EuclidConfig::default()
            };
            let mut reward = EuclidReward::new(&cfg, 4).unwrap();
            let mut r = [0.0; 2];
            reward.reward(&scores, &batch, &mut r).unwrap();
            for i in 0..2 {
                let avg = lp[i].iter().map(|l: &f64| l.exp()).sum::<f64>() / 3.0;
                let z = batch.z[i];
                let want = 2.0 * scores.disagreement[i] + 0.5 * flip * (lp[i][z] - avg.ln());
                assert!(
                    (r[i] - want).abs() < 1e-12,
                    "{sign:?} row {i}: {} vs {want}",
                    r[i]
                );
            }
        }
        // A skill without a policy column (z', or before any head is scored) gets the
        // variance alone.
        batch.z = vec![3, 4];
        let mut reward = EuclidReward::new(&EuclidConfig::default(), 4).unwrap();
        let mut r = [0.0; 2];
        reward.reward(&scores, &batch, &mut r).unwrap();
        assert_eq!(r, [0.3, 0.5]);
        assert_eq!(IntrinsicReward::<f64>::new_skill_every(&reward), Some(0.25));
    }
}
