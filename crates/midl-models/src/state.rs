//! [`StateBackbone`]: the gated [`Ensemble`] on raw states with its [`Matching`], as a
//! [`Backbone`]; the toy's world model (paper Section 4.1, H.2).

use midl_core::rng::Seeds;
use midl_core::snapshot::{Snapshot, SnapshotError};
use midl_core::{Exec, Mat, MatMut, MatRef, ParamStore};
use midl_plan::Rollout;
use rand::RngCore;

use crate::backbone::{Backbone, UpdateStats};
use crate::{
    Batch, Ensemble, EnsembleConfig, EnsembleTrainer, Matching, MatchingConfig, MatchingSettings,
    Result, SequenceBatch, TransitionScores,
};

/// The state-space backbone: `|Z|` members and the gate on raw states, trained by a matching
/// variant. Its latent is the observation itself ([`Backbone::encode`] copies), its update reads
/// windows of one transition (`H = 1`), and it has no policy or task heads, so it pretrains but
/// does not plan a task. As a [`Rollout`] one step is the gated mixture's mean `Σ_z q_ψ(z|s,a)
/// f_θz(s,a)` (Eq. 6) with reward 0.
#[derive(Debug)]
pub struct StateBackbone {
    ensemble: Ensemble<f32>,
    trainer: EnsembleTrainer<f32>,
    /// The update's transitions, cut from its window batch.
    batch: Batch<f32>,
    /// Rollout buffers: each member's prediction and the gate's log-probabilities.
    preds: Vec<Mat<f32>>,
    log_gate: Mat<f32>,
}

impl StateBackbone {
    /// The ensemble of `cfg` for observations of `obs_dim` and actions of `action_dim`
    /// features, drawn from `seeds` (see [`Ensemble::new`]), trained by `matching`.
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] for a setting out of range.
    pub fn new(
        cfg: &EnsembleConfig,
        matching: MatchingConfig,
        settings: &MatchingSettings,
        obs_dim: usize,
        action_dim: usize,
        seeds: &Seeds,
    ) -> Result<Self> {
        let ensemble = Ensemble::new(cfg, obs_dim, action_dim, seeds)?;
        let trainer = EnsembleTrainer::new(matching, settings, &ensemble)?;
        let k = ensemble.num_members();
        Ok(Self {
            ensemble,
            trainer,
            batch: Batch::zeros(0, obs_dim, action_dim),
            preds: (0..k).map(|_| Mat::new()).collect(),
            log_gate: Mat::new(),
        })
    }

    /// The ensemble.
    pub fn ensemble(&self) -> &Ensemble<f32> {
        &self.ensemble
    }

    /// The matching variant.
    pub fn matching(&self) -> &dyn Matching<f32> {
        self.trainer.matching()
    }

    /// The trainer of the members and the gate (its optimisers, the last assignment).
    pub fn trainer(&self) -> &EnsembleTrainer<f32> {
        &self.trainer
    }
}

impl Rollout for StateBackbone {
    fn state_dim(&self) -> usize {
        self.ensemble.state_dim()
    }

    fn action_dim(&self) -> usize {
        self.ensemble.action_dim()
    }

    fn step(
        &mut self,
        states: MatRef<'_, f32>,
        actions: MatRef<'_, f32>,
        mut next: MatMut<'_, f32>,
        rewards: &mut [f32],
    ) -> midl_plan::Result<()> {
        self.ensemble.predictions(states, actions, &mut self.preds);
        self.ensemble
            .gate_log_probs(states, actions, &mut self.log_gate);
        let (n, d) = (states.nrows(), states.ncols());
        for j in 0..d {
            for i in 0..n {
                next[(i, j)] = self
                    .preds
                    .iter()
                    .enumerate()
                    .map(|(k, p)| self.log_gate[(i, k)].exp() * p[(i, j)])
                    .sum();
            }
        }
        rewards.fill(0.0);
        Ok(())
    }
}

impl Backbone for StateBackbone {
    fn name(&self) -> &'static str {
        "state"
    }

    fn obs_dim(&self) -> usize {
        self.ensemble.state_dim()
    }

    fn num_members(&self) -> usize {
        self.ensemble.num_members()
    }

    fn horizon(&self) -> usize {
        1
    }

    #[track_caller]
    fn encode(&mut self, obs: MatRef<'_, f32>, mut z: MatMut<'_, f32>) {
        z.copy_from(obs);
    }

    #[track_caller]
    fn update(&mut self, batch: &SequenceBatch, _rng: &mut dyn RngCore) -> Result<UpdateStats> {
        let (ds, da, k) = (
            self.ensemble.state_dim(),
            self.ensemble.action_dim(),
            self.ensemble.num_members(),
        );
        batch.check(1, ds, da, k)?;
        let b = batch.batch_size();
        let t = &mut self.batch;
        if t.len() != b {
            *t = Batch::zeros(b, ds, da);
        }
        t.s.copy_from(batch.obs.as_ref().subrows(0, b));
        t.s_next.copy_from(batch.obs.as_ref().subrows(b, b));
        t.a.copy_from(batch.actions.as_ref());
        t.z.copy_from_slice(&batch.skills);
        let m = self.trainer.update(&mut self.ensemble, t)?;
        Ok(UpdateStats {
            member_loss: m.member_loss,
            gate_loss: m.gate_loss,
            log_likelihood: m.log_likelihood,
            total: m.member_loss + m.gate_loss,
            reseeds: m.reseeds as usize,
            ..UpdateStats::NAN
        })
    }

    #[track_caller]
    fn score(
        &mut self,
        obs: MatRef<'_, f32>,
        actions: MatRef<'_, f32>,
        next_obs: MatRef<'_, f32>,
        out: &mut TransitionScores<f32>,
    ) {
        self.ensemble.evaluate(obs, actions, next_obs, out);
    }

    fn set_learning_rate(&mut self, lr: f64) {
        for opt in self.trainer.optimisers_mut() {
            opt.set_lr(lr);
        }
    }

    fn set_exec(&mut self, exec: Exec) {
        // The trainer's tape and optimisers follow the ensemble's (`Ensemble::exec`).
        self.ensemble.set_exec(exec);
    }

    fn stores(&self) -> Vec<(&'static str, &ParamStore<f32>)> {
        vec![("model", self.ensemble.store())]
    }

    fn stores_mut(&mut self) -> Vec<(&'static str, &mut ParamStore<f32>)> {
        vec![("model", self.ensemble.store_mut())]
    }

    fn snapshot(&self) -> Snapshot {
        let mut snap = Snapshot::new();
        let store = self.ensemble.store();
        snap.put_store("model", store);
        let [member_opt, gate_opt] = self.trainer.optimisers();
        snap.put_adam("member_opt", member_opt, store);
        snap.put_adam("gate_opt", gate_opt, store);
        snap
    }

    fn restore(&mut self, snap: &mut Snapshot) -> std::result::Result<(), SnapshotError> {
        snap.take_store("model", self.ensemble.store_mut())?;
        let store = self.ensemble.store().clone();
        let [member_opt, gate_opt] = self.trainer.optimisers_mut();
        snap.take_adam("member_opt", member_opt, &store)?;
        snap.take_adam("gate_opt", gate_opt, &store)
    }

    fn learned_winds(&self) -> Option<Vec<[f64; 2]>> {
        self.ensemble.learned_winds()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{MemberConfig, WindMemberConfig};

    fn toy() -> StateBackbone {
        let cfg = EnsembleConfig {
            member: MemberConfig::Wind(WindMemberConfig::default()),
            sigma: 0.1,
            ..EnsembleConfig::default()
        };
        StateBackbone::new(
            &cfg,
            MatchingConfig::Em,
            &MatchingSettings::default(),
            2,
            2,
            &Seeds::new(3),
        )
        .unwrap()
    }

    #[test]
    fn a_snapshot_restores_the_exact_learned_state() {
        let mut a = toy();
        let mut batch = SequenceBatch::zeros(1, 16, 2, 2);
        for i in 0..16 {
            for j in 0..2 {
                let s = (i as f32 * 0.37 + j as f32).sin();
                batch.obs[(i, j)] = s;
                batch.actions[(i, j)] = 0.1;
                batch.obs[(16 + i, j)] = s + 0.1 + 0.2 * s.signum();
            }
        }
        let mut rng = Seeds::new(0).fork("noise", 0);
        for _ in 0..5 {
            a.update(&batch, &mut rng).unwrap();
        }
        let mut snap = a.snapshot();
        let mut b = toy();
        b.restore(&mut snap).unwrap();
        snap.finish().unwrap();
        let (sa, sb) = (a.update(&batch, &mut rng).unwrap(), {
            b.update(&batch, &mut rng).unwrap()
        });
        // NaN fields (no reward, value or policy losses) compare by their text.
        assert_eq!(format!("{sa:?}"), format!("{sb:?}"));
        assert_eq!(a.learned_winds(), b.learned_winds());
    }

    #[test]
    fn encode_is_the_identity_and_a_rollout_step_is_the_gated_mean() {
        let mut bb = toy();
        let s = Mat::from_fn(3, 2, |i, j| i as f32 - j as f32);
        let mut z = Mat::zeros(3, 2);
        bb.encode(s.as_ref(), z.as_mut());
        assert_eq!(z, s);
        let a = Mat::zeros(3, 2);
        let (mut next, mut r) = (Mat::zeros(3, 2), vec![1.0; 3]);
        bb.step(s.as_ref(), a.as_ref(), next.as_mut(), &mut r)
            .unwrap();
        // The gate starts uniform: the step is the members' average.
        let winds = bb.learned_winds().unwrap();
        for i in 0..3 {
            for j in 0..2 {
                let mean = winds.iter().map(|w| w[j]).sum::<f64>() / 4.0;
                assert!((f64::from(next[(i, j)]) - (f64::from(s[(i, j)]) + mean)).abs() < 1e-5);
            }
        }
        assert_eq!(r, [0.0; 3]);
    }
}
