//! Disagreement (Pathak et al., 2019; paper Eq. 13): the variance of the members' predictions.

use midl_core::Float;
use serde::{Deserialize, Serialize};

use super::{check_finite, check_out, check_rows, IntrinsicReward};
use crate::{Batch, Result, TransitionScores};

/// Settings of [`Disagreement`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DisagreementConfig {
    /// A factor on the reward; finite. Default `1.0` (Eq. 13 is a proportionality; URLB uses
    /// no factor, Plan2Explore 10000).
    pub scale: f64,
}

impl Default for DisagreementConfig {
    fn default() -> Self {
        Self { scale: 1.0 }
    }
}

/// `r = scale · Dis(s,a)` with `Dis(s,a) = 1/(|Z| − 1) Σ_z ‖μ_θ(s,a,z) − μ_θ(s,a)‖²` (Eq. 13,
/// 19 with the square): the unbiased variance over members, summed over state dimensions
/// (URLB averages over dimensions instead, a constant factor). The same for every skill.
#[derive(Debug)]
pub struct Disagreement<T: Float = f32> {
    scale: T,
}

impl<T: Float> Disagreement<T> {
    /// The reward with `cfg`'s scale.
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] for a non-finite scale.
    pub fn new(cfg: &DisagreementConfig) -> Result<Self> {
        check_finite("reward_settings.disagreement.scale", cfg.scale)?;
        Ok(Self {
            scale: T::of(cfg.scale),
        })
    }
}

impl<T: Float> IntrinsicReward<T> for Disagreement<T> {
    #[track_caller]
    fn reward(
        &mut self,
        scores: &TransitionScores<T>,
        batch: &Batch<T>,
        out: &mut [T],
    ) -> Result<()> {
        check_rows(scores, batch, out)?;
        out.iter_mut()
            .zip(&scores.disagreement)
            .for_each(|(o, &d)| *o = self.scale * d);
        check_out(out, "disagreement")
    }

    fn name(&self) -> &'static str {
        "disagreement"
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{set_winds, wind_ensemble};

    #[test]
    fn the_reward_is_the_scaled_disagreement_for_every_skill() {
        let mut ens = wind_ensemble::<f64>(0, 0.5);
        set_winds(&mut ens, &[[0.2, 0.2], [0.2, 0.2], [0.2, 0.2], [-0.2, 0.2]]);
        let mut batch = Batch::zeros(5, 2, 2);
        batch.z = vec![0, 1, 2, 3, 4];
        let mut reward = Disagreement::new(&DisagreementConfig { scale: 10.0 }).unwrap();
        let mut r = [0.0; 5];
        let mut scores = TransitionScores::new();
        ens.evaluate(
            batch.s.as_ref(),
            batch.a.as_ref(),
            batch.s_next.as_ref(),
            &mut scores,
        );
        reward.reward(&scores, &batch, &mut r).unwrap();
        assert!(r.iter().all(|r| (r - 0.4).abs() < 1e-12), "{r:?}");
    }
}
