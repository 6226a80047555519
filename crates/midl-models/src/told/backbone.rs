//! [`Told`] as a [`Backbone`]: TD-MPC's update, the latent scores of real transitions, the
//! policy `π` for acting, and its learned state for checkpoints.

use midl_core::rng::Seeds;
use midl_core::snapshot::{Snapshot, SnapshotError};
use midl_core::{Exec, MatMut, MatRef, ParamStore};
use rand::RngCore;

use super::Told;
use crate::backbone::{Backbone, UpdateStats};
use crate::{Result, SequenceBatch, TransitionScores};

/// The parameters a task re-learns: the reward head and both Q functions.
fn is_task_head(name: &str) -> bool {
    ["reward.", "q1.", "q2."]
        .iter()
        .any(|p| name.starts_with(p))
}

/// Copies the task heads' values of `src` into `dst` (the same layout).
fn copy_task_heads(src: &ParamStore<f32>, dst: &mut ParamStore<f32>) {
    let ids: Vec<_> = dst.ids().collect();
    for id in ids {
        if is_task_head(dst.name(id)) {
            let sid = src.id(dst.name(id)).expect("the same layout");
            *dst.value_mut(id) = src.value(sid).clone();
        }
    }
}

impl Backbone for Told {
    fn name(&self) -> &'static str {
        "told"
    }

    fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    fn num_members(&self) -> usize {
        self.members.len()
    }

    fn horizon(&self) -> usize {
        self.cfg.horizon
    }

    fn encode(&mut self, obs: MatRef<'_, f32>, z: MatMut<'_, f32>) {
        Told::encode(self, obs, z);
    }

    fn update(&mut self, batch: &SequenceBatch, rng: &mut dyn RngCore) -> Result<UpdateStats> {
        let l = Told::update(self, batch, rng)?;
        Ok(UpdateStats {
            member_loss: l.consistency,
            gate_loss: l.gate,
            log_likelihood: l.log_likelihood,
            reward_loss: l.reward,
            value_loss: l.value,
            pi_loss: l.pi,
            total: l.total,
            reseeds: l.reseeds as usize,
        })
    }

    fn score(
        &mut self,
        obs: MatRef<'_, f32>,
        actions: MatRef<'_, f32>,
        next_obs: MatRef<'_, f32>,
        out: &mut TransitionScores<f32>,
    ) {
        self.score_transitions(obs, actions, next_obs, out);
    }

    fn has_policy(&self) -> bool {
        true
    }

    fn set_plan_top_k(&mut self, top_k: Option<usize>) -> Result<()> {
        Told::set_plan_top_k(self, top_k)
    }

    fn act(
        &mut self,
        z: MatRef<'_, f32>,
        std: f32,
        actions: MatMut<'_, f32>,
        rng: &mut dyn RngCore,
    ) -> bool {
        self.pi(z, std, actions, rng);
        true
    }

    /// The reward head and both Q functions (online and target) drawn anew from `seeds`, as a
    /// [`Told::new`] of the same config draws them; the encoder, the members, the gate and the
    /// policy `π(·|z')` stay as pretraining left them.
    fn reset_task_heads(&mut self, seeds: &Seeds) -> Result<()> {
        let fresh = Told::new(
            &self.cfg,
            &self.ensemble_cfg,
            self.matching_cfg,
            &self.settings,
            self.obs_dim,
            self.action_dim,
            seeds,
        )?;
        copy_task_heads(fresh.store(), &mut self.store);
        copy_task_heads(fresh.target_store(), &mut self.target);
        Ok(())
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.model_opt.set_lr(lr);
        self.pi_opt.set_lr(lr);
    }

    fn set_exec(&mut self, exec: Exec) {
        Told::set_exec(self, exec);
    }

    fn stores(&self) -> Vec<(&'static str, &ParamStore<f32>)> {
        vec![("model", &self.store), ("target", &self.target)]
    }

    fn stores_mut(&mut self) -> Vec<(&'static str, &mut ParamStore<f32>)> {
        vec![("model", &mut self.store), ("target", &mut self.target)]
    }

    fn snapshot(&self) -> Snapshot {
        let mut snap = Snapshot::new();
        snap.put_store("model", &self.store);
        snap.put_store("target", &self.target);
        snap.put_adam("model_opt", &self.model_opt, &self.store);
        snap.put_adam("pi_opt", &self.pi_opt, &self.store);
        snap.put_counter("updates", self.updates);
        snap
    }

    fn restore(&mut self, snap: &mut Snapshot) -> std::result::Result<(), SnapshotError> {
        snap.take_store("model", &mut self.store)?;
        snap.take_store("target", &mut self.target)?;
        let params = self.store.clone();
        snap.take_adam("model_opt", &mut self.model_opt, &params)?;
        snap.take_adam("pi_opt", &mut self.pi_opt, &params)?;
        self.updates = snap.take_counter("updates")?;
        Ok(())
    }
}
