//! [`NoModel`]: the backbone of the model-free methods, which learn no world model. URLB's agents
//! (`agent/ddpg.py` and the rewards built on it) learn only their policy, critic and the
//! reward's own representation; a run with `backbone = "none"` trains those alone.

use midl_core::snapshot::{Snapshot, SnapshotError};
use midl_core::{Exec, MatMut, MatRef, ParamStore};
use midl_plan::Rollout;
use rand::RngCore;

use crate::backbone::{Backbone, UpdateStats};
use crate::{Result, SequenceBatch, TransitionScores};

/// No world model: zero members, nothing to learn, nothing to plan with. Its latent is the
/// observation ([`Backbone::encode`] copies), its scores have no member columns (each row's
/// mixture log-density 0 and disagreement 0, so a reward that reads members has nothing to
/// read), and as a [`Rollout`] it refuses to step.
#[derive(Debug, Clone)]
pub struct NoModel {
    obs_dim: usize,
    action_dim: usize,
}

impl NoModel {
    /// For observations of `obs_dim` and actions of `action_dim` features.
    pub fn new(obs_dim: usize, action_dim: usize) -> Self {
        Self {
            obs_dim,
            action_dim,
        }
    }
}

impl Rollout for NoModel {
    fn state_dim(&self) -> usize {
        self.obs_dim
    }

    fn action_dim(&self) -> usize {
        self.action_dim
    }

    fn step(
        &mut self,
        _: MatRef<'_, f32>,
        _: MatRef<'_, f32>,
        _: MatMut<'_, f32>,
        _: &mut [f32],
    ) -> midl_plan::Result<()> {
        Err(midl_plan::Error::model(
            "backbone `none` has no dynamics model to plan with",
        ))
    }
}

impl Backbone for NoModel {
    fn name(&self) -> &'static str {
        "none"
    }

    fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    fn num_members(&self) -> usize {
        0
    }

    fn horizon(&self) -> usize {
        1
    }

    #[track_caller]
    fn encode(&mut self, obs: MatRef<'_, f32>, mut z: MatMut<'_, f32>) {
        z.copy_from(obs);
    }

    fn update(&mut self, _: &SequenceBatch, _: &mut dyn RngCore) -> Result<UpdateStats> {
        Ok(UpdateStats::NAN)
    }

    fn score(
        &mut self,
        obs: MatRef<'_, f32>,
        _: MatRef<'_, f32>,
        _: MatRef<'_, f32>,
        out: &mut TransitionScores<f32>,
    ) {
        let n = obs.nrows();
        out.member_log_probs.resize_with(n, 0, |_, _| 0.0);
        out.gate_log_probs.resize_with(n, 0, |_, _| 0.0);
        out.mixture_log_probs.clear();
        out.mixture_log_probs.resize(n, 0.0);
        out.disagreement.clear();
        out.disagreement.resize(n, 0.0);
    }

    fn set_learning_rate(&mut self, _: f64) {}

    fn set_exec(&mut self, _: Exec) {}

    fn stores(&self) -> Vec<(&'static str, &ParamStore<f32>)> {
        Vec::new()
    }

    fn stores_mut(&mut self) -> Vec<(&'static str, &mut ParamStore<f32>)> {
        Vec::new()
    }

    fn snapshot(&self) -> Snapshot {
        Snapshot::new()
    }

    fn restore(&mut self, _: &mut Snapshot) -> std::result::Result<(), SnapshotError> {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn it_scores_rows_without_members_and_refuses_to_plan() {
        let mut m = NoModel::new(3, 2);
        let mut sc = TransitionScores::new();
        let s = midl_core::Mat::<f32>::zeros(4, 3);
        let a = midl_core::Mat::<f32>::zeros(4, 2);
        m.score(s.as_ref(), a.as_ref(), s.as_ref(), &mut sc);
        assert_eq!((sc.len(), sc.num_members()), (4, 0));
        let mut next = midl_core::Mat::zeros(4, 3);
        let err = m
            .step(s.as_ref(), a.as_ref(), next.as_mut(), &mut [0.0; 4])
            .unwrap_err();
        assert!(err.to_string().contains("none"), "{err}");
    }
}
