//! ICM (Pathak et al., 2017) as URLB's `agent/icm.py`: the error of a forward model trained
//! with an inverse model.

use midl_core::nn::{Activation, Mlp};
use midl_core::rng::Seeds;
use midl_core::snapshot::{Snapshot, SnapshotError};
use midl_core::{Exec, Float, Mat, ParamStore, Tape, Var};
use rand::RngCore;
use serde::{Deserialize, Serialize};

use super::learner::{concat_into, relu_mlp, row_norm, Learner};
use super::{check_batch, check_finite, check_lr, check_out, check_positive, IntrinsicReward};
use crate::{Batch, Result, TransitionScores};

/// Settings of [`Icm`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IcmConfig {
    /// Hidden width of the forward and inverse models (one hidden layer each); at least 1.
    /// Default 256; URLB's `hidden_dim` is 1024 (`urlb()`).
    pub hidden: usize,
    /// `icm_scale` on the forward error; finite. Default 1 (URLB).
    pub scale: f64,
    /// Adam's learning rate; positive. Default `1e-4` (URLB `lr`).
    pub lr: f64,
}

impl Default for IcmConfig {
    fn default() -> Self {
        Self {
            hidden: 256,
            scale: 1.0,
            lr: 1e-4,
        }
    }
}

impl IcmConfig {
    /// URLB's: hidden 1024.
    pub fn urlb() -> Self {
        Self {
            hidden: 1024,
            ..Self::default()
        }
    }
}

/// The two networks (handles into the learner's store).
#[derive(Debug, Clone)]
struct Nets {
    forward: Mlp,
    backward: Mlp,
}

impl Nets {
    /// `mean ‖s' − f([s, a])‖₂ + mean ‖a − g([s, s'])‖₂` (URLB's `update_icm`).
    fn loss<T: Float>(&self, tape: &mut Tape<T>, store: &ParamStore<T>, batch: &Batch<T>) -> Var {
        let s = tape.constant(batch.s.as_ref());
        let a = tape.constant(batch.a.as_ref());
        let s_next = tape.constant(batch.s_next.as_ref());
        forward_inverse_loss(tape, store, &self.forward, &self.backward, s, a, s_next)
    }
}

/// ICM's two losses on the features `x` of `s` and `x_next` of `s'`: `mean ‖x' − f([x, a])‖₂ +
/// mean ‖a − g([x, x'])‖₂`, with `f` the forward and `g` the inverse model. ICM passes the
/// states themselves, APT its trunk's representations of them.
pub(crate) fn forward_inverse_loss<T: Float>(
    tape: &mut Tape<T>,
    store: &ParamStore<T>,
    forward: &Mlp,
    inverse: &Mlp,
    x: Var,
    a: Var,
    x_next: Var,
) -> Var {
    let xa = tape.concat_cols(&[x, a]);
    let pred = forward.forward(tape, store, xa);
    let e = tape.sub(x_next, pred);
    let fe = row_norm(tape, e);
    let xx = tape.concat_cols(&[x, x_next]);
    let a_hat = inverse.forward(tape, store, xx);
    let e = tape.sub(a, a_hat);
    let be = row_norm(tape, e);
    let fm = tape.mean(fe);
    let bm = tape.mean(be);
    tape.add(fm, bm)
}

/// `r = log(1 + icm_scale · ‖s' − f([s, a])‖₂)` with the forward model `f: [s, a] → hidden →
/// s'` (ReLU), trained with the inverse model `g: [s, s'] → hidden → a` (tanh) on
/// `mean ‖s' − f‖₂ + mean ‖a − g‖₂` (URLB `agent/icm.py`, `compute_intr_reward`).
#[derive(Debug)]
pub struct Icm<T: Float = f32> {
    scale: f64,
    nets: Nets,
    learner: Learner<T>,
    sa: Mat<T>,
}

impl<T: Float> Icm<T> {
    /// The models for observations of `obs_dim` and actions of `action_dim` features, drawn
    /// from `seeds.fork("icm", 0)`.
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] for a setting out of range.
    pub fn new(cfg: &IcmConfig, obs_dim: usize, action_dim: usize, seeds: &Seeds) -> Result<Self> {
        let key = "reward_settings.icm";
        check_positive(&format!("{key}.hidden"), cfg.hidden)?;
        check_finite(&format!("{key}.scale"), cfg.scale)?;
        check_lr(&format!("{key}.lr"), cfg.lr)?;
        let (o, a, h) = (obs_dim, action_dim, cfg.hidden);
        let mut learner = Learner::new();
        let mut rng = seeds.fork("icm", 0);
        let forward = relu_mlp(
            &mut learner.store,
            "forward_net",
            &[o + a, h, o],
            Activation::Identity,
            &mut rng,
        );
        let backward = relu_mlp(
            &mut learner.store,
            "backward_net",
            &[2 * o, h, a],
            Activation::Tanh,
            &mut rng,
        );
        let params = learner.store.ids().collect();
        learner.add_opt("icm_opt", params, cfg.lr);
        Ok(Self {
            scale: cfg.scale,
            nets: Nets { forward, backward },
            learner,
            sa: Mat::new(),
        })
    }
}

impl<T: Float> IntrinsicReward<T> for Icm<T> {
    fn reward(&mut self, _: &TransitionScores<T>, batch: &Batch<T>, out: &mut [T]) -> Result<()> {
        check_batch(batch, out, batch.skill_dim(), "Icm");
        concat_into(batch.s.as_ref(), batch.a.as_ref(), &mut self.sa);
        let pred = self.nets.forward.forward_inference(
            &self.learner.store,
            self.sa.as_ref(),
            &mut self.learner.ws,
        );
        for (i, o) in out.iter_mut().enumerate() {
            let e: f64 = (0..batch.state_dim())
                .map(|j| (batch.s_next[(i, j)] - pred[(i, j)]).to_f64().powi(2))
                .sum();
            *o = T::of((self.scale * e.sqrt()).ln_1p());
        }
        check_out(out, "ICM")
    }

    fn update(&mut self, batch: &Batch<T>, _rng: &mut dyn RngCore) -> Result<Option<f64>> {
        let nets = &self.nets;
        self.learner
            .train("the ICM loss", |tape, store| nets.loss(tape, store, batch))
            .map(Some)
    }

    fn name(&self) -> &'static str {
        "icm"
    }

    fn set_exec(&mut self, exec: Exec) {
        self.learner.set_exec(exec);
    }

    fn snapshot(&self) -> Snapshot {
        let mut snap = Snapshot::new();
        self.learner.snapshot_into(&mut snap);
        snap
    }

    fn restore(&mut self, snap: &mut Snapshot) -> std::result::Result<(), SnapshotError> {
        self.learner.restore_from(snap)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reward::tests::check_gradients;
    use crate::testing::fill_quadrant_batch;

    fn small() -> IcmConfig {
        IcmConfig {
            hidden: 6,
            ..IcmConfig::default()
        }
    }

    #[test]
    fn the_reward_is_the_log_of_one_plus_the_forward_error() {
        let mut icm = Icm::<f64>::new(
            &IcmConfig {
                scale: 2.0,
                ..small()
            },
            2,
            2,
            &Seeds::new(0),
        )
        .unwrap();
        let mut batch = Batch::<f64>::zeros(8, 2, 2);
        fill_quadrant_batch(&mut batch, false, &mut Seeds::new(1).fork("d", 0));
        let mut r = vec![0.0; 8];
        icm.reward(&TransitionScores::new(), &batch, &mut r)
            .unwrap();
        // By hand: the forward net's prediction through its layers.
        let store = &icm.learner.store;
        let lin = icm.nets.forward.linears();
        for (i, &got) in r.iter().enumerate().take(8) {
            let x = [
                batch.s[(i, 0)],
                batch.s[(i, 1)],
                batch.a[(i, 0)],
                batch.a[(i, 1)],
            ];
            let (w0, b0) = (store.value(lin[0].weight), store.value(lin[0].bias));
            let h: Vec<f64> = (0..6)
                .map(|u| ((0..4).map(|c| w0[(u, c)] * x[c]).sum::<f64>() + b0[(0, u)]).max(0.0))
                .collect();
            let (w1, b1) = (store.value(lin[1].weight), store.value(lin[1].bias));
            let e: f64 = (0..2)
                .map(|j| {
                    let p = (0..6).map(|u| w1[(j, u)] * h[u]).sum::<f64>() + b1[(0, j)];
                    (batch.s_next[(i, j)] - p).powi(2)
                })
                .sum();
            let want = (1.0 + 2.0 * e.sqrt()).ln();
            assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        }
    }

    #[test]
    fn the_loss_gradient_checks_and_training_lowers_the_forward_error() {
        let icm = Icm::<f64>::new(&small(), 2, 2, &Seeds::new(2)).unwrap();
        let mut batch = Batch::<f64>::zeros(12, 2, 2);
        fill_quadrant_batch(&mut batch, false, &mut Seeds::new(3).fork("d", 0));
        let mut store = icm.learner.store.clone();
        check_gradients(&mut store, &[], &|t, s| icm.nets.loss(t, s, &batch), 1e-5);

        let mut icm = Icm::<f32>::new(
            &IcmConfig {
                lr: 1e-3,
                hidden: 32,
                ..small()
            },
            2,
            2,
            &Seeds::new(2),
        )
        .unwrap();
        let mut batch = Batch::<f32>::zeros(64, 2, 2);
        let mut rng = Seeds::new(4).fork("d", 0);
        fill_quadrant_batch(&mut batch, false, &mut rng);
        let mut r = vec![0.0; 64];
        icm.reward(&TransitionScores::new(), &batch, &mut r)
            .unwrap();
        let before: f32 = r.iter().sum();
        let mut noise = Seeds::new(0).fork("n", 0);
        for _ in 0..800 {
            fill_quadrant_batch(&mut batch, false, &mut rng);
            icm.update(&batch, &mut noise).unwrap();
        }
        icm.reward(&TransitionScores::new(), &batch, &mut r)
            .unwrap();
        let after: f32 = r.iter().sum();
        assert!(after < 0.5 * before, "ICM reward {before} -> {after}");
    }
}
