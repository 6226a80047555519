//! The backbone members' disagreement (Pathak et al., 2019; paper Eq. 13) as a reward: the
//! exploration signal of UMP's gated-mixture variant (`ump-moe`), whose members are the
//! backbone's own, gated and trained as a mixture of experts.

use midl_core::Float;
use serde::{Deserialize, Serialize};

use super::{check_finite, check_out, check_rows, IntrinsicReward};
use crate::{Batch, Result, TransitionScores};

/// Settings of [`MemberDisagreement`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MemberDisagreementConfig {
    /// A factor on the reward; finite. Default `1.0` (Eq. 13 is a proportionality; URLB uses
    /// no factor, Plan2Explore 10000).
    pub scale: f64,
}

impl Default for MemberDisagreementConfig {
    fn default() -> Self {
        Self { scale: 1.0 }
    }
}

/// `r = scale · Dis(s,a)` with `Dis(s,a) = 1/(|Z| − 1) Σ_z ‖μ_θ(s,a,z) − μ_θ(s,a)‖²` (Eq. 13,
/// 19 with the square): the unbiased variance over members, summed over state dimensions
/// (URLB averages over dimensions instead, a constant factor). The same for every skill. The
/// members are the backbone's: with a gate trained as a mixture, they specialise, and this is
/// then their specialisation's spread rather than their uncertainty ([`crate::Disagreement`]
/// trains an ensemble of its own on all data).
#[derive(Debug)]
pub struct MemberDisagreement<T: Float = f32> {
    scale: T,
}

impl<T: Float> MemberDisagreement<T> {
    /// The reward with `cfg`'s scale.
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] for a non-finite scale.
    pub fn new(cfg: &MemberDisagreementConfig) -> Result<Self> {
        check_finite("reward_settings.member_disagreement.scale", cfg.scale)?;
        Ok(Self {
            scale: T::of(cfg.scale),
        })
    }
}

impl<T: Float> IntrinsicReward<T> for MemberDisagreement<T> {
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
        check_out(out, "member disagreement")
    }

    fn name(&self) -> &'static str {
        "member_disagreement"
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
        let mut reward =
            MemberDisagreement::new(&MemberDisagreementConfig { scale: 10.0 }).unwrap();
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
