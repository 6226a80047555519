//! MIDL's intrinsic reward (paper Eq. 8): dynamic matching plus an exploration bonus.

use midl_core::Float;
use serde::{Deserialize, Serialize};

use super::{check_finite, check_out, check_rows, IntrinsicReward};
use crate::{Batch, Result, TransitionScores};

/// Settings of [`MidlReward`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MidlRewardConfig {
    /// `β`, the weight of the disagreement term of Eq. 8; finite. Default `1.0`: the paper gives
    /// no value ("β denotes a coefficient to balance exploration and dynamic matching"), and 1
    /// weighs the two terms of Eq. 7 equally.
    pub beta: f64,
    /// A factor on the pure Disagreement reward of the exploration skill `z'`; finite. Default
    /// `1.0` (Algorithm 1, line 7 gives `z'` the pure exploration reward, unscaled).
    pub exploration_scale: f64,
}

impl Default for MidlRewardConfig {
    fn default() -> Self {
        Self {
            beta: 1.0,
            exploration_scale: 1.0,
        }
    }
}

/// Eq. 8 for a transition `(s, a, s')` of skill `z`:
///
/// `r = log q_θ(s'|s,a,z) − log q_{θ,ψ}(s'|s,a) + β Dis(s,a)`,
///
/// where the denominator is the gated mixture `Σ_z q_θ(s'|s,a,z) q_ψ(z|s,a)` of Eq. 5–6
/// (computed by Eq. 25), not the uniform average, and `Dis` is the disagreement of Eq. 19 (see
/// [`crate::Disagreement`]). The first two terms are positive where member `z` explains the
/// transition better than the mixture does, which draws skill `z` to the dynamics its member
/// models. Rows of the exploration skill `z'` get `exploration_scale · Dis(s,a)` (Algorithm 1,
/// line 7).
#[derive(Debug)]
pub struct MidlReward<T: Float = f32> {
    beta: T,
    exploration_scale: T,
}

impl<T: Float> MidlReward<T> {
    /// The reward with `cfg`'s weights.
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] for a non-finite weight.
    pub fn new(cfg: &MidlRewardConfig) -> Result<Self> {
        check_finite("reward_settings.midl.beta", cfg.beta)?;
        check_finite(
            "reward_settings.midl.exploration_scale",
            cfg.exploration_scale,
        )?;
        Ok(Self {
            beta: T::of(cfg.beta),
            exploration_scale: T::of(cfg.exploration_scale),
        })
    }
}

impl<T: Float> IntrinsicReward<T> for MidlReward<T> {
    #[track_caller]
    fn reward(
        &mut self,
        scores: &TransitionScores<T>,
        batch: &Batch<T>,
        out: &mut [T],
    ) -> Result<()> {
        check_rows(scores, batch, out)?;
        let k = scores.num_members();
        for (i, (o, &z)) in out.iter_mut().zip(&batch.z).enumerate() {
            let dis = scores.disagreement[i];
            *o = if z < k {
                scores.member_log_probs[(i, z)] - scores.mixture_log_probs[i] + self.beta * dis
            } else {
                self.exploration_scale * dis
            };
        }
        check_out(out, "MIDL")
    }

    fn name(&self) -> &'static str {
        "midl"
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{set_winds, wind_ensemble, WINDS};

    /// One transition of quadrant `q` with the true wind, collected by skill `z`.
    fn transition(batch: &mut Batch<f64>, row: usize, q: usize, z: usize) {
        let sign = [WINDS[q][0].signum(), WINDS[q][1].signum()];
        for j in 0..2 {
            batch.s[(row, j)] = 0.4 * sign[j];
            batch.a[(row, j)] = 0.1;
            batch.s_next[(row, j)] = 0.4 * sign[j] + 0.1 + WINDS[q][j];
        }
        batch.z[row] = z;
    }

    #[test]
    fn a_transition_the_skills_own_member_explains_earns_more() {
        let mut ens = wind_ensemble::<f64>(0, std::f64::consts::FRAC_1_SQRT_2);
        set_winds(&mut ens, &WINDS);
        let mut batch = Batch::zeros(3, 2, 2);
        transition(&mut batch, 0, 0, 0); // skill 0 in quadrant I, which member 0 models
        transition(&mut batch, 1, 1, 0); // skill 0 in quadrant II, which member 1 models
        transition(&mut batch, 2, 1, 4); // the exploration skill z'
        let cfg = MidlRewardConfig {
            beta: 0.5,
            exploration_scale: 2.0,
        };
        let mut reward = MidlReward::new(&cfg).unwrap();
        let mut r = [0.0; 3];
        let mut scores = TransitionScores::new();
        ens.evaluate(
            batch.s.as_ref(),
            batch.a.as_ref(),
            batch.s_next.as_ref(),
            &mut scores,
        );
        reward.reward(&scores, &batch, &mut r).unwrap();
        assert!(
            r[0] > r[1],
            "own member {} vs another member {}",
            r[0],
            r[1]
        );

        // By hand: the gate starts uniform, the squared errors of row 0 are 0, 0.16, 0.32,
        // 0.16 (σ² = 1/2, so log q = −error + const), and Dis = 2 · (4 · 0.04 / 3).
        let dis = 2.0 * 0.16 / 3.0;
        let lse = (0.25f64 * (1.0 + 2.0 * (-0.16f64).exp() + (-0.32f64).exp())).ln();
        assert!(
            (r[0] - (0.0 - lse + 0.5 * dis)).abs() < 1e-9,
            "{} vs {}",
            r[0],
            -lse + 0.5 * dis
        );
        assert!((r[1] - (-0.16 - lse + 0.5 * dis)).abs() < 1e-9);
        assert!(
            (r[2] - 2.0 * dis).abs() < 1e-12,
            "z' gets the scaled disagreement alone"
        );
    }
}
