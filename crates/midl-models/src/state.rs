//! [`StateBackbone`]: the gated [`Ensemble`] on raw states with its [`Matching`], as a
//! [`Backbone`]; the toy's world model (paper Section 4.1, H.2).

use midl_core::rng::Seeds;
use midl_core::snapshot::{Snapshot, SnapshotError};
use midl_core::{Exec, Mat, MatMut, MatRef, ParamStore};
use midl_plan::Rollout;
use rand::RngCore;

use crate::backbone::{Backbone, UpdateStats};
use crate::member::MemberWorkspace;
use crate::top_k::TopK;
use crate::{
    Batch, Ensemble, EnsembleConfig, EnsembleTrainer, Matching, MatchingConfig, MatchingSettings,
    Result, SequenceBatch, TransitionScores,
};

/// The state-space backbone: `|Z|` members and the gate on raw states, trained by a matching
/// variant. Its latent is the observation itself ([`Backbone::encode`] copies), its update reads
/// windows of one transition (`H = 1`), and it has no policy or task heads, so it pretrains but
/// does not plan a task. As a [`Rollout`] one step is the gated mixture's mean `Σ_z q_ψ(z|s,a)
/// f_θz(s,a)` (Eq. 6) with reward 0, or with a planning top-k
/// ([`Backbone::set_plan_top_k`]) the mean over each row's `k` members of largest gate weight,
/// renormalised over them.
#[derive(Debug)]
pub struct StateBackbone {
    ensemble: Ensemble<f32>,
    trainer: EnsembleTrainer<f32>,
    /// The update's transitions, cut from its window batch.
    batch: Batch<f32>,
    /// Rollout buffers: each member's prediction and the gate's log-probabilities.
    preds: Vec<Mat<f32>>,
    log_gate: Mat<f32>,
    /// Members per row of a rollout step (`None`: the dense mixture), and the sparse step's
    /// routing, input `[s, a]`, member workspace and one member's prediction.
    plan_top_k: Option<usize>,
    top_k: TopK,
    sa: Mat<f32>,
    member_ws: MemberWorkspace<f32>,
    pred: Mat<f32>,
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
            plan_top_k: None,
            top_k: TopK::default(),
            sa: Mat::new(),
            member_ws: MemberWorkspace::new(),
            pred: Mat::new(),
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
        rewards.fill(0.0);
        if let Some(k) = self.plan_top_k {
            self.sparse_step(states, actions, next, k);
            return Ok(());
        }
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
        Ok(())
    }
}

impl StateBackbone {
    /// The rollout step over each row's `k` members of largest gate weight (`crate::top_k`),
    /// each member on its own rows.
    fn sparse_step(
        &mut self,
        states: MatRef<'_, f32>,
        actions: MatRef<'_, f32>,
        mut next: MatMut<'_, f32>,
        k: usize,
    ) {
        let ens = &self.ensemble;
        let (n, ds, da) = (states.nrows(), ens.state_dim(), ens.action_dim());
        assert_eq!(
            (next.nrows(), next.ncols()),
            (n, ds),
            "StateBackbone: next must be (n, state_dim)"
        );
        // The gate's log-probabilities are its logits shifted, which the routing allows.
        ens.gate_log_probs(states, actions, &mut self.log_gate);
        self.top_k.route(self.log_gate.as_ref(), k);
        crate::told::concat_into(states, actions, &mut self.sa);
        if self.top_k.grows(n) {
            // One pass over every row sizes the member workspace for any share of them
            // (routing moves rows between members from call to call).
            ens.members()[0].predict_into(
                ens.store(),
                states,
                actions,
                &mut self.member_ws,
                &mut self.pred,
            );
        }
        next.fill(0.0);
        for (m, member) in ens.members().iter().enumerate() {
            if self.top_k.rows(m).is_empty() {
                continue;
            }
            let x = self.top_k.gather(m, self.sa.as_ref());
            member.predict_into(
                ens.store(),
                x.subcols(0, ds),
                x.subcols(ds, da),
                &mut self.member_ws,
                &mut self.pred,
            );
            crate::simd::end_wide_vector_state();
            self.top_k
                .add_weighted(m, self.pred.as_ref(), next.as_mut());
        }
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
        self.member_ws.set_exec(exec);
    }

    fn set_plan_top_k(&mut self, top_k: Option<usize>) -> Result<()> {
        crate::top_k::validate(top_k, self.ensemble.num_members())?;
        self.plan_top_k = top_k;
        Ok(())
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

    /// The toy with every parameter drawn from N(0, 1) times `gate_scale` for the gate's
    /// last layer, and 12 rows spread over the quadrants.
    fn random_toy(gate_scale: f32) -> (StateBackbone, Mat<f32>, Mat<f32>) {
        let mut bb = toy();
        let mut rng = Seeds::new(9).fork("params", 0);
        for (_, store) in bb.stores_mut() {
            let ids: Vec<_> = store.ids().collect();
            for id in ids {
                let last = store.name(id).starts_with("gate.2");
                let v = store.value_mut(id);
                for j in 0..v.ncols() {
                    let col = v.col_as_slice_mut(j);
                    midl_core::rng::fill_normal(col, &mut rng);
                    if last {
                        col.iter_mut().for_each(|x| *x *= gate_scale);
                    }
                }
            }
        }
        let s = Mat::from_fn(12, 2, |i, j| ((i * 2 + j) as f32 * 1.3).sin());
        let a = Mat::from_fn(12, 2, |i, j| ((i + 3 * j) as f32 * 0.7).cos() * 0.1);
        (bb, s, a)
    }

    fn rollout(bb: &mut StateBackbone, s: &Mat<f32>, a: &Mat<f32>) -> Mat<f32> {
        let (mut next, mut r) = (Mat::zeros(s.nrows(), 2), vec![1.0; s.nrows()]);
        bb.step(s.as_ref(), a.as_ref(), next.as_mut(), &mut r)
            .unwrap();
        assert!(r.iter().all(|&r| r == 0.0));
        next
    }

    #[test]
    fn a_top_k_of_every_member_is_the_dense_step_within_f32_rounding() {
        // Within rounding, not bit for bit: the dense step weighs by exp(log-softmax), the
        // sparse one by its own softmax of the kept log-probabilities, the same weights
        // computed in another order.
        let (mut bb, s, a) = random_toy(1.0);
        let dense = rollout(&mut bb, &s, &a);
        bb.set_plan_top_k(Some(4)).unwrap();
        let all = rollout(&mut bb, &s, &a);
        for i in 0..12 {
            for j in 0..2 {
                let (x, y) = (all[(i, j)], dense[(i, j)]);
                assert!((x - y).abs() <= 1e-6 * (1.0 + y.abs()), "{x} vs {y}");
            }
        }
        // k = 1 is another step: the gate is far from one-hot here.
        bb.set_plan_top_k(Some(1)).unwrap();
        let top1 = rollout(&mut bb, &s, &a);
        assert!((0..12).any(|i| (top1[(i, 0)] - dense[(i, 0)]).abs() > 1e-3));
        let msg = bb.set_plan_top_k(Some(5)).unwrap_err().to_string();
        assert!(
            msg.contains("`finetune.plan_top_k` = 5") && msg.contains("1..=4"),
            "{msg}"
        );
    }

    #[test]
    fn with_a_one_hot_gate_the_top_member_is_the_dense_step() {
        let (mut bb, s, a) = random_toy(1e4);
        let mut lg = Mat::new();
        bb.ensemble()
            .gate_log_probs(s.as_ref(), a.as_ref(), &mut lg);
        let mut picked = std::collections::BTreeSet::new();
        for i in 0..12 {
            let ones: Vec<usize> = (0..4).filter(|&k| lg[(i, k)] == 0.0).collect();
            assert_eq!(ones.len(), 1, "row {i} is not one-hot");
            assert!((0..4).all(|k| k == ones[0] || lg[(i, k)].exp() == 0.0));
            picked.insert(ones[0]);
        }
        assert!(picked.len() > 1, "the rows must go to different members");
        // exp(0) · f_top + 0 · the others is f_top exactly, as the top member alone.
        let dense = rollout(&mut bb, &s, &a);
        bb.set_plan_top_k(Some(1)).unwrap();
        assert_eq!(rollout(&mut bb, &s, &a), dense);
    }
}
