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
    /// What Eq. 8 subtracts from the skill's own log-likelihood: the gated mixture of Eq. 5–6
    /// (`gated`, the paper's reward and the default), the uniform average of the members
    /// (`uniform`: the gate ablated, `log (1/|Z|) Σ_z q_θ(s'|s,a,z)`), or nothing (`none`: the
    /// mixture term ablated, leaving `log q_θ(s'|s,a,z) + β Dis`). Only the reward changes; the
    /// matching and the planner still read the gate.
    pub mixture: Mixture,
}

/// The denominator of Eq. 8 ([`MidlRewardConfig::mixture`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mixture {
    /// `log q_{θ,ψ}(s'|s,a) = log Σ_z q_θ(s'|s,a,z) q_ψ(z|s,a)` (Eq. 5–6).
    #[default]
    Gated,
    /// `log (1/|Z|) Σ_z q_θ(s'|s,a,z)`: every member weighed alike.
    Uniform,
    /// No mixture term.
    None,
}

impl Default for MidlRewardConfig {
    fn default() -> Self {
        Self {
            beta: 1.0,
            exploration_scale: 1.0,
            mixture: Mixture::Gated,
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
    mixture: Mixture,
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
            mixture: cfg.mixture,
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
        let log_k = T::of((k.max(1) as f64).ln());
        for (i, (o, &z)) in out.iter_mut().zip(&batch.z).enumerate() {
            let dis = scores.disagreement[i];
            *o = if z < k {
                let mixture = match self.mixture {
                    Mixture::Gated => scores.mixture_log_probs[i],
                    Mixture::Uniform => {
                        // log-sum-exp over the members, shifted by the largest for range.
                        let row = |j: usize| scores.member_log_probs[(i, j)];
                        let top = (0..k).map(row).fold(-T::infinity(), T::max);
                        let sum = (0..k)
                            .map(|j| (row(j) - top).exp())
                            .fold(T::ZERO, |a, b| a + b);
                        top + sum.ln() - log_k
                    }
                    Mixture::None => T::ZERO,
                };
                scores.member_log_probs[(i, z)] - mixture + self.beta * dis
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
            mixture: Mixture::Gated,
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

        // The ablations of the mixture term. With the gate uniform, `uniform` is the gated
        // reward; `none` drops the term and so keeps the Gaussian's constant, `−(d/2) log(2πσ²)
        // = −log π`: row 0's own member has error 0, row 1's 0.16.
        let c = -std::f64::consts::PI.ln();
        for (mixture, want) in [
            (
                Mixture::Uniform,
                [-lse + 0.5 * dis, -0.16 - lse + 0.5 * dis],
            ),
            (Mixture::None, [c + 0.5 * dis, c - 0.16 + 0.5 * dis]),
        ] {
            let mut reward = MidlReward::new(&MidlRewardConfig {
                mixture,
                ..cfg.clone()
            })
            .unwrap();
            reward.reward(&scores, &batch, &mut r).unwrap();
            for j in 0..2 {
                assert!(
                    (r[j] - want[j]).abs() < 1e-9,
                    "{mixture:?} row {j}: {} vs {}",
                    r[j],
                    want[j]
                );
            }
            assert!((r[2] - 2.0 * dis).abs() < 1e-12);
        }
    }

    #[test]
    fn uniform_mixing_ignores_the_gate_where_the_gated_mixture_follows_it() {
        // Two members, one transition: log-likelihoods −1 and −3 (up to the Gaussian's
        // constant, which cancels), a gate of (0.9, 0.1) on row 0.
        let mut scores = TransitionScores::<f64>::new();
        scores.member_log_probs = midl_core::Mat::zeros(1, 2);
        scores.member_log_probs[(0, 0)] = -1.0;
        scores.member_log_probs[(0, 1)] = -3.0;
        scores.gate_log_probs = midl_core::Mat::zeros(1, 2);
        scores.mixture_log_probs = vec![(0.9 * (-1.0f64).exp() + 0.1 * (-3.0f64).exp()).ln()];
        scores.disagreement = vec![0.0];
        let mut batch = Batch::zeros(1, 2, 2);
        batch.z[0] = 1;
        let reward_of = |mixture| {
            let cfg = MidlRewardConfig {
                mixture,
                ..MidlRewardConfig::default()
            };
            let mut r = [0.0];
            MidlReward::new(&cfg)
                .unwrap()
                .reward(&scores, &batch, &mut r)
                .unwrap();
            r[0]
        };
        let uniform = (0.5 * ((-1.0f64).exp() + (-3.0f64).exp())).ln();
        assert!((reward_of(Mixture::Gated) - (-3.0 - scores.mixture_log_probs[0])).abs() < 1e-12);
        assert!((reward_of(Mixture::Uniform) - (-3.0 - uniform)).abs() < 1e-12);
        assert!((reward_of(Mixture::None) - -3.0).abs() < 1e-12);
    }
}
