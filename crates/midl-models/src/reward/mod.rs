//! Intrinsic rewards computed from the ensemble, behind the object-safe [`IntrinsicReward`]
//! trait: MIDL's (Eq. 8), Disagreement (Eq. 13, UMP's Eq. 15) and EUCLID's (Eq. 16).
//!
//! A reward is computed for a whole batch at update time (as URLB does), with no gradient, and
//! allocates nothing after the first batch of a size. Rows of the exploration skill `z'`
//! (`z == num_members`) get the pure exploration reward, Disagreement (Algorithm 1, line 7).
//! [`RewardConfig::build`] is the one place where the config's name becomes an implementation.

mod disagreement;
mod euclid;
mod midl;

use std::fmt;

use midl_core::rng::Seeds;
use midl_core::Float;
use serde::{Deserialize, Serialize};

pub use disagreement::{Disagreement, DisagreementConfig};
pub use euclid::{EuclidConfig, EuclidReward};
pub use midl::{MidlReward, MidlRewardConfig};

use midl_core::optim::Adam;
use midl_core::ParamStore;

use crate::{Batch, Error, Result, TransitionScores};

/// An intrinsic reward for every transition of a batch.
pub trait IntrinsicReward<T: Float = f32>: fmt::Debug + Send {
    /// Writes the reward of each row of `batch` into `out` (one entry per row), from the
    /// backbone's `scores` of the same rows (their skills are `batch.z`).
    ///
    /// # Errors
    /// [`crate::Error::SkillOutOfRange`] for a bad skill label; [`crate::Error::NonFinite`]
    /// if a reward is not finite.
    ///
    /// # Panics
    /// If `scores`, `batch` and `out` disagree on the number of rows.
    fn reward(
        &mut self,
        scores: &TransitionScores<T>,
        batch: &Batch<T>,
        out: &mut [T],
    ) -> Result<()>;

    /// Trains whatever the reward learns itself (EUCLID's skill discriminator) on `batch`;
    /// returns its loss, or `None` for rewards with nothing to learn (the default).
    ///
    /// # Errors
    /// [`crate::Error::NonFinite`] if the loss is not finite.
    fn update(&mut self, batch: &Batch<T>) -> Result<Option<f64>> {
        let _ = batch;
        Ok(None)
    }

    /// The config name of the reward (`midl`, `disagreement`, `euclid`).
    fn name(&self) -> &'static str;

    /// What the reward learns, for checkpoints: its parameters and their optimiser (EUCLID's
    /// discriminator), or `None` for rewards that learn nothing (the default). Everything else
    /// a reward holds is scratch that the next call overwrites.
    fn learned_state_mut(&mut self) -> Option<(&mut ParamStore<T>, &mut Adam<T>)> {
        None
    }
}

/// The reward, by name: `reward = "midl"`, `"disagreement"` or `"euclid"`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RewardConfig {
    /// [`MidlReward`], Eq. 8. The default.
    #[default]
    Midl,
    /// [`Disagreement`], Eq. 13 (UMP's reward, Eq. 15).
    Disagreement,
    /// [`EuclidReward`], Eq. 16.
    Euclid,
}

/// The settings of every reward (only the chosen reward's table is read).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardSettings {
    /// [`MidlReward`]'s settings.
    pub midl: MidlRewardConfig,
    /// [`Disagreement`]'s settings.
    pub disagreement: DisagreementConfig,
    /// [`EuclidReward`]'s settings.
    pub euclid: EuclidConfig,
}

impl RewardConfig {
    /// The reward as a trait object, for observations of `obs_dim` features and `num_members`
    /// skills. EUCLID's discriminator is drawn from `seeds.fork("discriminator", 0)`.
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] for a setting out of its documented range.
    pub fn build<T: Float>(
        self,
        settings: &RewardSettings,
        obs_dim: usize,
        num_members: usize,
        seeds: &Seeds,
    ) -> Result<Box<dyn IntrinsicReward<T>>> {
        Ok(match self {
            RewardConfig::Midl => Box::new(MidlReward::new(&settings.midl)?),
            RewardConfig::Disagreement => Box::new(Disagreement::new(&settings.disagreement)?),
            RewardConfig::Euclid => Box::new(EuclidReward::new(
                &settings.euclid,
                obs_dim,
                num_members,
                seeds,
            )?),
        })
    }
}

/// Checks that a reward weight is finite.
pub(crate) fn check_finite(key: &str, x: f64) -> Result<()> {
    if x.is_finite() {
        Ok(())
    } else {
        Err(crate::error::invalid(key, x, "must be finite"))
    }
}

/// Checks that `scores`, `batch` and `out` hold the same rows and that every skill is in
/// `0..=K` (`K` the members scored).
#[track_caller]
pub(crate) fn check_rows<T: Float>(
    scores: &TransitionScores<T>,
    batch: &Batch<T>,
    out: &[T],
) -> Result<()> {
    let n = batch.len();
    assert_eq!(
        scores.len(),
        n,
        "a reward's scores must score the batch's rows"
    );
    assert_eq!(out.len(), n, "a reward's out needs one entry per row");
    let k = scores.num_members();
    match batch.z.iter().position(|&z| z > k) {
        Some(row) => Err(Error::SkillOutOfRange {
            row,
            z: batch.z[row],
            max: k,
        }),
        None => Ok(()),
    }
}

/// Checks every reward against the batch's row count and the finiteness of the result.
pub(crate) fn check_out<T: Float>(out: &[T], what: &str) -> Result<()> {
    match out.iter().position(|r| !r.is_finite()) {
        Some(i) => Err(crate::Error::NonFinite {
            what: format!("the {what} reward of row {i} ({})", out[i]),
        }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_reward_builds_from_its_name() {
        for (name, kind) in [
            ("midl", RewardConfig::Midl),
            ("disagreement", RewardConfig::Disagreement),
            ("euclid", RewardConfig::Euclid),
        ] {
            let parsed: RewardConfig = toml::Value::String(name.into()).try_into().unwrap();
            assert_eq!(parsed, kind);
            let reward: Box<dyn IntrinsicReward<f32>> = kind
                .build(&RewardSettings::default(), 2, 4, &Seeds::new(0))
                .unwrap();
            assert_eq!(reward.name(), name);
        }
        let settings: RewardSettings = toml::from_str("[midl]\nbeta = 0.1\n").unwrap();
        assert_eq!(settings.midl.beta, 0.1);
        assert_eq!(settings.midl.exploration_scale, 1.0);
        let err = toml::from_str::<RewardSettings>("[midl]\nbetta = 0.1\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("unknown field `betta`"), "{err}");
        let bad = RewardSettings {
            midl: MidlRewardConfig {
                beta: f64::NAN,
                ..Default::default()
            },
            ..Default::default()
        };
        let err = RewardConfig::Midl
            .build::<f32>(&bad, 2, 4, &Seeds::new(0))
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("invalid config value `reward_settings.midl.beta` = NaN"),
            "{err}"
        );
    }
}
