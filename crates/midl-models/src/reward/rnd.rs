//! RND (Burda et al., 2019) as URLB's `agent/rnd.py`: the error of a predictor against a fixed
//! random network, normalised by its running spread.

use midl_core::nn::{Activation, Mlp};
use midl_core::rng::Seeds;
use midl_core::snapshot::{Snapshot, SnapshotError};
use midl_core::{Exec, Float, Mat, MatRef, ParamStore, Tape, Var};
use rand::RngCore;
use serde::{Deserialize, Serialize};

use super::entropy::RunningMeanVar;
use super::learner::{dims, put_f64, relu_mlp, take_f64, Learner};
use super::{check_batch, check_finite, check_lr, check_out, check_positive, IntrinsicReward};
use crate::{Batch, Result, TransitionScores};

/// Settings of [`Rnd`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RndConfig {
    /// Hidden width of the predictor and the target (two hidden layers each); at least 1.
    /// Default 256; URLB 1024 (`urlb()`).
    pub hidden: usize,
    /// Width of their output; at least 1. Default 128; URLB `rnd_rep_dim` 512.
    pub rep_dim: usize,
    /// `rnd_scale`; finite. Default 1 (URLB).
    pub scale: f64,
    /// The normalised observations are clamped to `±clip`; positive. Default 5 (URLB
    /// `clip_val`).
    pub clip: f64,
    /// Adam's learning rate of the predictor; positive. Default `1e-4` (URLB `lr`).
    pub lr: f64,
}

impl Default for RndConfig {
    fn default() -> Self {
        Self {
            hidden: 256,
            rep_dim: 128,
            scale: 1.0,
            clip: 5.0,
            lr: 1e-4,
        }
    }
}

impl RndConfig {
    /// URLB's: hidden 1024, output 512.
    pub fn urlb() -> Self {
        Self {
            hidden: 1024,
            rep_dim: 512,
            ..Self::default()
        }
    }
}

/// The predictor and the frozen target.
#[derive(Debug, Clone)]
struct Nets {
    predictor: Mlp,
    target: Mlp,
}

impl Nets {
    /// Each row's `mean_j (target_j − predictor_j)²` of the normalised observations `x`, and
    /// the loss `mean_i` of it (URLB's `RND.forward`, `update_rnd`).
    fn loss<T: Float>(&self, tape: &mut Tape<T>, store: &ParamStore<T>, x: MatRef<'_, T>) -> Var {
        let x = tape.constant(x);
        let p = self.predictor.forward(tape, store, x);
        let t = self.target.forward(tape, store, x);
        let t = tape.stop_grad(t);
        let e = tape.sub(t, p);
        let sq = tape.square(e);
        let err = tape.row_mean(sq);
        tape.mean(err)
    }
}

/// `r = rnd_scale · e(s) / (√S + 1e-8)` with `e(s) = mean_j (g(x)_j − ĝ(x)_j)²`: `x` the
/// observation `s` normalised by the batch's own mean and (biased) variance (URLB's
/// `BatchNorm1d(affine=False)`, which stays in training mode, eps `1e-5`) and clamped to
/// `±clip`, `g` a fixed random MLP, `ĝ` a predictor trained on `mean e`, and `S` the running
/// variance of `e` ([`RunningMeanVar`], updated by each training batch's rewards).
#[derive(Debug)]
pub struct Rnd<T: Float = f32> {
    scale: f64,
    clip: f64,
    nets: Nets,
    learner: Learner<T>,
    stats: RunningMeanVar,
    x: Mat<T>,
    pred: Mat<T>,
    err: Vec<f64>,
}

impl<T: Float> Rnd<T> {
    /// The networks for observations of `obs_dim` features, drawn from `seeds.fork("rnd", 0)`
    /// (predictor, then target).
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] for a setting out of range.
    pub fn new(cfg: &RndConfig, obs_dim: usize, seeds: &Seeds) -> Result<Self> {
        let key = "reward_settings.rnd";
        check_positive(&format!("{key}.hidden"), cfg.hidden)?;
        check_positive(&format!("{key}.rep_dim"), cfg.rep_dim)?;
        check_finite(&format!("{key}.scale"), cfg.scale)?;
        check_lr(&format!("{key}.lr"), cfg.lr)?;
        if !(cfg.clip.is_finite() && cfg.clip > 0.0) {
            return Err(crate::error::invalid(
                &format!("{key}.clip"),
                cfg.clip,
                "must be positive and finite",
            ));
        }
        let mut learner = Learner::new();
        let mut rng = seeds.fork("rnd", 0);
        let d = dims(obs_dim, &[cfg.hidden, cfg.hidden], cfg.rep_dim);
        let predictor = relu_mlp(
            &mut learner.store,
            "predictor",
            &d,
            Activation::Identity,
            &mut rng,
        );
        let target = relu_mlp(
            &mut learner.store,
            "target",
            &d,
            Activation::Identity,
            &mut rng,
        );
        learner.add_opt("rnd_opt", predictor.params(), cfg.lr);
        Ok(Self {
            scale: cfg.scale,
            clip: cfg.clip,
            nets: Nets { predictor, target },
            learner,
            stats: RunningMeanVar::default(),
            x: Mat::new(),
            pred: Mat::new(),
            err: Vec::new(),
        })
    }

    /// `x`: the batch's `s` normalised by its own statistics and clamped.
    fn normalise(&mut self, s: MatRef<'_, T>) {
        let (n, d) = (s.nrows(), s.ncols());
        self.x.resize_with(n, d, |_, _| T::ZERO);
        for j in 0..d {
            let mean = (0..n).map(|i| s[(i, j)].to_f64()).sum::<f64>() / n.max(1) as f64;
            let var = (0..n)
                .map(|i| (s[(i, j)].to_f64() - mean).powi(2))
                .sum::<f64>()
                / n.max(1) as f64;
            let inv = 1.0 / (var + 1e-5).sqrt();
            for i in 0..n {
                self.x[(i, j)] =
                    T::of(((s[(i, j)].to_f64() - mean) * inv).clamp(-self.clip, self.clip));
            }
        }
    }

    fn rewards(&mut self, batch: &Batch<T>, learn: bool, out: &mut [T]) -> Result<()> {
        check_batch(batch, out, batch.skill_dim(), "Rnd");
        self.normalise(batch.s.as_ref());
        let n = batch.len();
        let p = self.nets.predictor.forward_inference(
            &self.learner.store,
            self.x.as_ref(),
            &mut self.learner.ws,
        );
        self.pred.resize_with(p.nrows(), p.ncols(), |_, _| T::ZERO);
        self.pred.copy_from(p);
        let t = self.nets.target.forward_inference(
            &self.learner.store,
            self.x.as_ref(),
            &mut self.learner.ws,
        );
        let m = t.ncols();
        self.err.clear();
        self.err.extend((0..n).map(|i| {
            (0..m)
                .map(|j| (t[(i, j)] - self.pred[(i, j)]).to_f64().powi(2))
                .sum::<f64>()
                / m as f64
        }));
        let mut stats = self.stats;
        stats.update(self.err.iter().copied());
        if learn {
            self.stats = stats;
        }
        let div = stats.var.sqrt() + 1e-8;
        for (o, &e) in out.iter_mut().zip(&self.err) {
            *o = T::of(self.scale * e / div);
        }
        check_out(out, "RND")
    }
}

impl<T: Float> IntrinsicReward<T> for Rnd<T> {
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
        self.normalise(batch.s.as_ref());
        let (nets, x) = (&self.nets, &self.x);
        self.learner
            .train("the RND loss", |tape, store| {
                nets.loss(tape, store, x.as_ref())
            })
            .map(Some)
    }

    fn name(&self) -> &'static str {
        "rnd"
    }

    fn set_exec(&mut self, exec: Exec) {
        self.learner.set_exec(exec);
    }

    fn snapshot(&self) -> Snapshot {
        let mut snap = Snapshot::new();
        self.learner.snapshot_into(&mut snap);
        put_f64(&mut snap, "rms.mean", self.stats.mean);
        put_f64(&mut snap, "rms.var", self.stats.var);
        put_f64(&mut snap, "rms.count", self.stats.count);
        snap
    }

    fn restore(&mut self, snap: &mut Snapshot) -> std::result::Result<(), SnapshotError> {
        self.learner.restore_from(snap)?;
        self.stats = RunningMeanVar {
            mean: take_f64(snap, "rms.mean")?,
            var: take_f64(snap, "rms.var")?,
            count: take_f64(snap, "rms.count")?,
        };
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reward::tests::check_gradients;
    use crate::testing::fill_quadrant_batch;

    fn small() -> RndConfig {
        RndConfig {
            hidden: 5,
            rep_dim: 3,
            ..RndConfig::default()
        }
    }

    #[test]
    fn the_reward_is_the_prediction_error_over_its_running_spread() {
        let mut rnd = Rnd::<f64>::new(
            &RndConfig {
                scale: 3.0,
                ..small()
            },
            2,
            &Seeds::new(0),
        )
        .unwrap();
        let mut batch = Batch::<f64>::zeros(10, 2, 2);
        fill_quadrant_batch(&mut batch, false, &mut Seeds::new(1).fork("d", 0));
        let mut r = vec![0.0; 10];
        rnd.reward(&TransitionScores::new(), &batch, &mut r)
            .unwrap();
        // By hand: batch-normalise, run both networks, then URLB's RMS from its start.
        let mut x = Mat::<f64>::zeros(10, 2);
        for j in 0..2 {
            let m = (0..10).map(|i| batch.s[(i, j)]).sum::<f64>() / 10.0;
            let v = (0..10).map(|i| (batch.s[(i, j)] - m).powi(2)).sum::<f64>() / 10.0;
            for i in 0..10 {
                x[(i, j)] = ((batch.s[(i, j)] - m) / (v + 1e-5).sqrt()).clamp(-5.0, 5.0);
            }
        }
        let mut ws = midl_core::nn::MlpWorkspace::new();
        let p = rnd
            .nets
            .predictor
            .forward_inference(&rnd.learner.store, x.as_ref(), &mut ws)
            .to_owned();
        let t = rnd
            .nets
            .target
            .forward_inference(&rnd.learner.store, x.as_ref(), &mut ws)
            .to_owned();
        let e: Vec<f64> = (0..10)
            .map(|i| (0..3).map(|j| (t[(i, j)] - p[(i, j)]).powi(2)).sum::<f64>() / 3.0)
            .collect();
        let mean = e.iter().sum::<f64>() / 10.0;
        let var = e.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 9.0;
        let (m0, s0, n0) = (0.0, 1.0, 1e-4);
        let delta: f64 = mean - m0;
        let s1 = (s0 * n0 + var * 10.0 + delta * delta * n0 * 10.0 / (n0 + 10.0)) / (n0 + 10.0);
        for i in 0..10 {
            let want = 3.0 * e[i] / (s1.sqrt() + 1e-8);
            assert!(
                (r[i] - want).abs() < 1e-9 * want.abs().max(1.0),
                "{} vs {want}",
                r[i]
            );
        }
    }

    #[test]
    fn the_loss_gradient_checks_and_only_the_predictor_learns() {
        let mut rnd = Rnd::<f64>::new(&small(), 2, &Seeds::new(2)).unwrap();
        let mut batch = Batch::<f64>::zeros(12, 2, 2);
        fill_quadrant_batch(&mut batch, false, &mut Seeds::new(3).fork("d", 0));
        rnd.normalise(batch.s.as_ref());
        let mut store = rnd.learner.store.clone();
        let x = rnd.x.clone();
        check_gradients(
            &mut store,
            &rnd.nets.predictor.params(),
            &|t, s| rnd.nets.loss(t, s, x.as_ref()),
            1e-5,
        );
        let target: Vec<_> = rnd.nets.target.params();
        let before: Vec<_> = target
            .iter()
            .map(|&id| rnd.learner.store.value(id).clone())
            .collect();
        rnd.update(&batch, &mut Seeds::new(0).fork("n", 0)).unwrap();
        for (id, b) in target.iter().zip(&before) {
            assert_eq!(rnd.learner.store.value(*id), b, "the target network moved");
        }
    }
}
