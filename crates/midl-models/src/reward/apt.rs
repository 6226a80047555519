//! APT (Liu & Abbeel, 2021) as URLB's `agent/icm_apt.py`: the particle entropy of an ICM
//! trunk's representation.

use midl_core::nn::{Activation, Mlp};
use midl_core::rng::Seeds;
use midl_core::snapshot::{Snapshot, SnapshotError};
use midl_core::{Exec, Float, Mat, ParamStore, Tape, Var};
use rand::RngCore;
use serde::{Deserialize, Serialize};

use super::entropy::{KnnNormalisation, ParticleEntropy, ParticleEntropyConfig, RunningMeanVar};
use super::learner::{put_f64, relu_mlp, take_f64, Learner, Trunk};
use super::{check_batch, check_lr, check_out, check_positive, IntrinsicReward};
use crate::{Batch, Result, TransitionScores};

/// Settings of [`Apt`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AptConfig {
    /// Hidden width of the forward and inverse models; at least 1. Default 256; URLB 1024.
    pub hidden: usize,
    /// Width of the trunk's representation; at least 1. Default 128; URLB `icm_rep_dim` 512.
    pub rep_dim: usize,
    /// Adam's learning rate; positive. Default `1e-4` (URLB `lr`).
    pub lr: f64,
    /// The particle entropy. Default URLB's `icm_apt.yaml`: `k = 12`, averaged, no running
    /// normalisation, clip 0.
    pub entropy: ParticleEntropyConfig,
}

impl Default for AptConfig {
    fn default() -> Self {
        Self {
            hidden: 256,
            rep_dim: 128,
            lr: 1e-4,
            entropy: ParticleEntropyConfig {
                knn_k: 12,
                knn_avg: true,
                normalisation: KnnNormalisation::None,
                knn_clip: 0.0,
            },
        }
    }
}

impl AptConfig {
    /// URLB's: hidden 1024, representation 512.
    pub fn urlb() -> Self {
        Self {
            hidden: 1024,
            rep_dim: 512,
            ..Self::default()
        }
    }
}

#[derive(Debug, Clone)]
struct Nets {
    trunk: Trunk,
    forward: Mlp,
    backward: Mlp,
}

impl Nets {
    /// ICM's losses on the trunk's representations: `mean ‖h(s') − f([h(s), a])‖₂ + mean ‖a −
    /// g([h(s), h(s')])‖₂`, the trunk learning through both (URLB's `ICM.forward`).
    fn loss<T: Float>(&self, tape: &mut Tape<T>, store: &ParamStore<T>, batch: &Batch<T>) -> Var {
        let s = tape.constant(batch.s.as_ref());
        let a = tape.constant(batch.a.as_ref());
        let s_next = tape.constant(batch.s_next.as_ref());
        let h = self.trunk.forward(tape, store, s);
        let h_next = self.trunk.forward(tape, store, s_next);
        super::icm::forward_inverse_loss(tape, store, &self.forward, &self.backward, h, a, h_next)
    }
}

/// `r = PBE(h(s))` ([`ParticleEntropy`] over the batch) with `h` the trunk `s → rep_dim`
/// (`Linear → LayerNorm → tanh`) of an ICM trained as [`crate::Icm`] on the representations.
/// URLB's `compute_intr_reward` reads the trunk of `s`, not `s'`, and so does this.
#[derive(Debug)]
pub struct Apt<T: Float = f32> {
    nets: Nets,
    learner: Learner<T>,
    pbe: ParticleEntropy,
    pre: Mat<T>,
    stats: Mat<T>,
    rep: Mat<T>,
}

impl<T: Float> Apt<T> {
    /// The networks for observations of `obs_dim` and actions of `action_dim` features, drawn
    /// from `seeds.fork("apt", 0)`.
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] for a setting out of range.
    pub fn new(cfg: &AptConfig, obs_dim: usize, action_dim: usize, seeds: &Seeds) -> Result<Self> {
        let key = "reward_settings.apt";
        check_positive(&format!("{key}.hidden"), cfg.hidden)?;
        check_positive(&format!("{key}.rep_dim"), cfg.rep_dim)?;
        check_lr(&format!("{key}.lr"), cfg.lr)?;
        cfg.entropy.validate(&format!("{key}.entropy"))?;
        let (o, a, h, r) = (obs_dim, action_dim, cfg.hidden, cfg.rep_dim);
        let mut learner = Learner::new();
        let mut rng = seeds.fork("apt", 0);
        let trunk = Trunk::new(&mut learner.store, "trunk", o, r, &mut rng);
        let forward = relu_mlp(
            &mut learner.store,
            "forward_net",
            &[r + a, h, r],
            Activation::Identity,
            &mut rng,
        );
        let backward = relu_mlp(
            &mut learner.store,
            "backward_net",
            &[2 * r, h, a],
            Activation::Tanh,
            &mut rng,
        );
        let params = learner.store.ids().collect();
        learner.add_opt("icm_opt", params, cfg.lr);
        Ok(Self {
            nets: Nets {
                trunk,
                forward,
                backward,
            },
            learner,
            pbe: ParticleEntropy::new(&cfg.entropy),
            pre: Mat::new(),
            stats: Mat::new(),
            rep: Mat::new(),
        })
    }

    fn rewards(&mut self, batch: &Batch<T>, learn: bool, out: &mut [T]) -> Result<()> {
        check_batch(batch, out, batch.skill_dim(), "Apt");
        self.nets.trunk.forward_inference(
            &self.learner.store,
            batch.s.as_ref(),
            &mut self.pre,
            &mut self.stats,
            &mut self.rep,
            self.learner.exec,
        );
        self.pbe.reward(self.rep.as_ref(), learn, out);
        check_out(out, "APT")
    }
}

impl<T: Float> IntrinsicReward<T> for Apt<T> {
    fn reward(&mut self, _: &TransitionScores<T>, batch: &Batch<T>, out: &mut [T]) -> Result<()> {
        self.rewards(batch, true, out)
    }

    fn reward_eval(
        &mut self,
        _: &TransitionScores<T>,
        batch: &Batch<T>,
        out: &mut [T],
    ) -> Result<()> {
        self.rewards(batch, false, out)
    }

    fn update(&mut self, batch: &Batch<T>, _rng: &mut dyn RngCore) -> Result<Option<f64>> {
        let nets = &self.nets;
        self.learner
            .train("the APT representation's ICM loss", |tape, store| {
                nets.loss(tape, store, batch)
            })
            .map(Some)
    }

    fn name(&self) -> &'static str {
        "apt"
    }

    fn set_exec(&mut self, exec: Exec) {
        self.learner.set_exec(exec);
        self.pbe.set_exec(exec);
    }

    fn snapshot(&self) -> Snapshot {
        let mut snap = Snapshot::new();
        self.learner.snapshot_into(&mut snap);
        put_pbe(&mut snap, &self.pbe);
        snap
    }

    fn restore(&mut self, snap: &mut Snapshot) -> std::result::Result<(), SnapshotError> {
        self.learner.restore_from(snap)?;
        take_pbe(snap, &mut self.pbe)
    }
}

/// A particle entropy's running statistics as `pbe.*` counters.
pub(crate) fn put_pbe(snap: &mut Snapshot, pbe: &ParticleEntropy) {
    let s = pbe.stats();
    put_f64(snap, "pbe.mean", s.mean);
    put_f64(snap, "pbe.var", s.var);
    put_f64(snap, "pbe.count", s.count);
}

/// Restores what [`put_pbe`] wrote.
pub(crate) fn take_pbe(
    snap: &mut Snapshot,
    pbe: &mut ParticleEntropy,
) -> std::result::Result<(), SnapshotError> {
    pbe.set_stats(RunningMeanVar {
        mean: take_f64(snap, "pbe.mean")?,
        var: take_f64(snap, "pbe.var")?,
        count: take_f64(snap, "pbe.count")?,
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reward::tests::check_gradients;
    use crate::testing::fill_quadrant_batch;

    #[test]
    fn the_reward_is_the_particle_entropy_of_the_trunk_of_s() {
        let cfg = AptConfig {
            hidden: 6,
            rep_dim: 4,
            entropy: ParticleEntropyConfig {
                knn_k: 3,
                ..AptConfig::default().entropy
            },
            ..AptConfig::default()
        };
        let mut apt = Apt::<f64>::new(&cfg, 2, 2, &Seeds::new(0)).unwrap();
        let mut batch = Batch::<f64>::zeros(9, 2, 2);
        fill_quadrant_batch(&mut batch, false, &mut Seeds::new(1).fork("d", 0));
        let mut r = vec![0.0; 9];
        apt.reward(&TransitionScores::new(), &batch, &mut r)
            .unwrap();
        // By hand: h(s) = tanh(LN(W s + b)), then the mean of the 3 smallest distances
        // (the point itself included), log(1 + ·).
        let st = &apt.learner.store;
        let (w, b) = (
            st.value(apt.nets.trunk.linear.weight),
            st.value(apt.nets.trunk.linear.bias),
        );
        let h: Vec<Vec<f64>> = (0..9)
            .map(|i| {
                let pre: Vec<f64> = (0..4)
                    .map(|u| w[(u, 0)] * batch.s[(i, 0)] + w[(u, 1)] * batch.s[(i, 1)] + b[(0, u)])
                    .collect();
                let m = pre.iter().sum::<f64>() / 4.0;
                let v = pre.iter().map(|x| (x - m).powi(2)).sum::<f64>() / 4.0;
                pre.iter()
                    .map(|x| ((x - m) / (v + 1e-5).sqrt()).tanh())
                    .collect()
            })
            .collect();
        for i in 0..9 {
            let mut d: Vec<f64> = (0..9)
                .map(|j| {
                    (0..4)
                        .map(|c| (h[i][c] - h[j][c]).powi(2))
                        .sum::<f64>()
                        .sqrt()
                })
                .collect();
            d.sort_by(|a, b| a.total_cmp(b));
            let want = (1.0 + (d[0] + d[1] + d[2]) / 3.0).ln();
            assert!((r[i] - want).abs() < 1e-4, "{} vs {want}", r[i]);
        }
    }

    #[test]
    fn the_loss_gradient_checks_through_the_trunk() {
        let cfg = AptConfig {
            hidden: 5,
            rep_dim: 3,
            ..AptConfig::default()
        };
        let apt = Apt::<f64>::new(&cfg, 2, 2, &Seeds::new(2)).unwrap();
        let mut batch = Batch::<f64>::zeros(10, 2, 2);
        fill_quadrant_batch(&mut batch, false, &mut Seeds::new(3).fork("d", 0));
        let mut store = apt.learner.store.clone();
        check_gradients(&mut store, &[], &|t, s| apt.nets.loss(t, s, &batch), 1e-5);
    }
}
