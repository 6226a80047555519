//! [`SequenceBatch`]: `B` sequences of `H + 1` observations, the input of a TOLD update
//! (reference §1.2, §1.3: a window of length `H + 1` sampled from replay).

use midl_core::Mat;

use crate::{Error, Result};

/// `B` sequences of length `H + 1`, stored time-major: row `t·B + i` is step `t` of
/// sequence `i`.
///
/// - `obs: ((H + 1)·B, obs_dim)`: `s_0 .. s_H`;
/// - `actions: (H·B, action_dim)`: `a_0 .. a_{H−1}`, in `[-1, 1]`;
/// - `rewards: H·B`: `r_t`, the reward of taking `a_t` in `s_t`;
/// - `weights: B` importance weights of prioritised replay, or empty for all ones;
/// - `skills: B` skill labels in `0..=num_members` (`num_members` is the exploration skill
///   `z'`); the `skill` matching routes sequence `i` through member `skills[i]`, `em` ignores
///   them.
#[derive(Clone, Debug, PartialEq)]
pub struct SequenceBatch {
    /// Observations `s_0 .. s_H`, `((H + 1)·B, obs_dim)`, time-major.
    pub obs: Mat<f32>,
    /// Actions `a_0 .. a_{H−1}`, `(H·B, action_dim)`, time-major.
    pub actions: Mat<f32>,
    /// Rewards `r_0 .. r_{H−1}`, `H·B`, time-major.
    pub rewards: Vec<f32>,
    /// Prioritised-replay importance weights, `B`, or empty (all one).
    pub weights: Vec<f32>,
    /// The skill that collected each sequence, `B`.
    pub skills: Vec<usize>,
}

impl SequenceBatch {
    /// All zeros (weights empty, every skill 0), for `batch` sequences of horizon `horizon`.
    pub fn zeros(horizon: usize, batch: usize, obs_dim: usize, action_dim: usize) -> Self {
        Self {
            obs: Mat::zeros((horizon + 1) * batch, obs_dim),
            actions: Mat::zeros(horizon * batch, action_dim),
            rewards: vec![0.0; horizon * batch],
            weights: Vec::new(),
            skills: vec![0; batch],
        }
    }

    /// `B`, the number of sequences.
    pub fn batch_size(&self) -> usize {
        self.skills.len()
    }

    /// Checks the shapes against a model (panics on a mismatch: a programming error) and the
    /// data (an error).
    ///
    /// # Errors
    /// [`Error::SkillOutOfRange`] for a skill above `num_members`; [`Error::NonFinite`] for a
    /// non-finite or negative weight.
    ///
    /// # Panics
    /// If a shape does not fit `horizon`, `obs_dim`, `action_dim`.
    #[track_caller]
    pub fn check(
        &self,
        horizon: usize,
        obs_dim: usize,
        action_dim: usize,
        num_members: usize,
    ) -> Result<()> {
        let b = self.batch_size();
        assert!(b > 0, "SequenceBatch: no sequences");
        assert_eq!(
            (self.obs.nrows(), self.obs.ncols()),
            ((horizon + 1) * b, obs_dim),
            "SequenceBatch: obs must be ((H + 1)·B, obs_dim)"
        );
        assert_eq!(
            (self.actions.nrows(), self.actions.ncols()),
            (horizon * b, action_dim),
            "SequenceBatch: actions must be (H·B, action_dim)"
        );
        assert_eq!(
            self.rewards.len(),
            horizon * b,
            "SequenceBatch: rewards must hold H·B values"
        );
        assert!(
            self.weights.is_empty() || self.weights.len() == b,
            "SequenceBatch: weights must be empty or hold B values"
        );
        if let Some((row, &z)) = self
            .skills
            .iter()
            .enumerate()
            .find(|(_, &z)| z > num_members)
        {
            return Err(Error::SkillOutOfRange {
                row,
                z,
                max: num_members,
            });
        }
        if let Some(w) = self.weights.iter().find(|w| !(w.is_finite() && **w >= 0.0)) {
            return Err(Error::NonFinite {
                what: format!("a replay weight ({w}) that must be finite and non-negative"),
            });
        }
        Ok(())
    }
}
