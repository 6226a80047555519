//! APS (Liu & Abbeel, 2021) as URLB's `agent/aps.py`: particle entropy of a successor-feature
//! representation plus the successor-feature reward `⟨w, φ(s')⟩` of the task vector `w`.

use midl_core::nn::{Activation, Mlp};
use midl_core::rng::Seeds;
use midl_core::snapshot::{Snapshot, SnapshotError};
use midl_core::{Exec, Float, Mat, MatRef, ParamStore, Tape, Var};
use rand::RngCore;
use serde::{Deserialize, Serialize};

use super::apt::{put_pbe, take_pbe};
use super::entropy::{ParticleEntropy, ParticleEntropyConfig};
use super::learner::{dims, normalize_rows, normalize_rows_values, relu_mlp, Learner};
use super::{
    check_batch, check_lr, check_out, check_positive, FinetuneSkill, IntrinsicReward, SkillPrior,
    SkillSpace,
};
use crate::{Batch, Result, TransitionScores};

/// How finetuning regresses the task vector `w` from task rewards `r` and features `Φ =
/// φ(s)/‖φ(s)‖` (rows of the sampled transitions).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskRegression {
    /// URLB's `regress_meta` as written, `torch.linalg.lstsq(reward, rep)`: the features
    /// regressed on the reward, `w = Φᵀr / rᵀr`, then normalised, so `w ∝ Σ_i r_i φ_i`. The
    /// default.
    #[default]
    FeaturesOnReward,
    /// The reward regressed on the features, `w = argmin ‖Φw − r‖² = (ΦᵀΦ)⁻¹Φᵀr`, then
    /// normalised: the least squares APS's paper describes (`r ≈ φᵀw`).
    RewardOnFeatures,
}

/// Settings of [`Aps`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ApsConfig {
    /// Width of the successor features and of the task vector `w`; at least 1. Default 10
    /// (URLB `sf_dim`; paper Table 8).
    pub sf_dim: usize,
    /// Agent steps between two draws of `w` in pretraining; at least 1. Default 5 (URLB
    /// `update_task_every_step`).
    pub task_every: usize,
    /// Hidden widths of `φ: s → hidden → sf_dim`; each positive. Default `[256, 256]`; URLB
    /// `[1024, 1024]`.
    pub hidden: Vec<usize>,
    /// Adam's learning rate; positive. Default `1e-4` (URLB `lr`).
    pub lr: f64,
    /// The particle entropy of `φ(s')`. Default URLB's `aps.yaml`: `k = 12`, averaged,
    /// divided by the running mean, clip `1e-4`.
    pub entropy: ParticleEntropyConfig,
    /// Finetuning: agent steps before the first regression of `w` (before it, `w` is drawn
    /// from the prior); at least 1. Default 4096 (URLB `num_init_steps`).
    pub init_steps: usize,
    /// Finetuning: transitions each regression reads; at least 1. Default 4096 (URLB
    /// `lstsq_batch_size`; paper Table 8).
    pub lstsq_samples: usize,
    /// Finetuning: agent steps between regressions; at least 1. Default 5 (URLB regresses
    /// every `update_task_every_step`).
    pub regress_every: usize,
    /// Which least squares. Default [`TaskRegression::FeaturesOnReward`], URLB's.
    pub regression: TaskRegression,
}

impl Default for ApsConfig {
    fn default() -> Self {
        Self {
            sf_dim: 10,
            task_every: 5,
            hidden: vec![256, 256],
            lr: 1e-4,
            entropy: ParticleEntropyConfig::default(),
            init_steps: 4096,
            lstsq_samples: 4096,
            regress_every: 5,
            regression: TaskRegression::FeaturesOnReward,
        }
    }
}

impl ApsConfig {
    /// URLB's: `φ: s → 1024 → 1024 → 10`.
    pub fn urlb() -> Self {
        Self {
            hidden: vec![1024, 1024],
            ..Self::default()
        }
    }
}

/// `r = PBE(φ(s')) + ⟨w, φ(s')/‖φ(s')‖⟩` ([`ParticleEntropy`] on the unnormalised features),
/// `w` the row's task vector (`batch.skill`, unit length); `φ` trained on `−mean ⟨w,
/// φ(s')/‖φ(s')‖⟩` (URLB `compute_intr_reward`, `compute_aps_loss`). The critic learns
/// successor features, `Q = ⟨w, ψ⟩` ([`SkillSpace::successor_features`]); finetuning regresses
/// `w` from the task reward ([`IntrinsicReward::task_skill`], [`TaskRegression`]).
#[derive(Debug)]
pub struct Aps<T: Float = f32> {
    cfg: ApsConfig,
    phi: Mlp,
    learner: Learner<T>,
    pbe: ParticleEntropy,
    rep: Mat<T>,
    unit: Mat<T>,
}

impl<T: Float> Aps<T> {
    /// `φ` for observations of `obs_dim` features, drawn from `seeds.fork("aps", 0)`.
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] for a setting out of range.
    pub fn new(cfg: &ApsConfig, obs_dim: usize, seeds: &Seeds) -> Result<Self> {
        let key = "reward_settings.aps";
        for (k, v) in [
            ("sf_dim", cfg.sf_dim),
            ("task_every", cfg.task_every),
            ("init_steps", cfg.init_steps),
            ("lstsq_samples", cfg.lstsq_samples),
            ("regress_every", cfg.regress_every),
        ] {
            check_positive(&format!("{key}.{k}"), v)?;
        }
        super::check_hidden(&format!("{key}.hidden"), &cfg.hidden)?;
        check_lr(&format!("{key}.lr"), cfg.lr)?;
        cfg.entropy.validate(&format!("{key}.entropy"))?;
        let mut learner = Learner::new();
        let phi = relu_mlp(
            &mut learner.store,
            "aps",
            &dims(obs_dim, &cfg.hidden, cfg.sf_dim),
            Activation::Identity,
            &mut seeds.fork("aps", 0),
        );
        learner.add_opt("aps_opt", phi.params(), cfg.lr);
        Ok(Self {
            cfg: cfg.clone(),
            phi,
            learner,
            pbe: ParticleEntropy::new(&cfg.entropy),
            rep: Mat::new(),
            unit: Mat::new(),
        })
    }

    /// `φ(x)` into `rep` and `φ(x)/‖φ(x)‖` into `unit`.
    fn features(&mut self, x: MatRef<'_, T>) {
        let f = self
            .phi
            .forward_inference(&self.learner.store, x, &mut self.learner.ws);
        self.rep.resize_with(f.nrows(), f.ncols(), |_, _| T::ZERO);
        self.rep.copy_from(f);
        self.unit.resize_with(f.nrows(), f.ncols(), |_, _| T::ZERO);
        self.unit.copy_from(f);
        normalize_rows_values(&mut self.unit);
    }

    fn rewards(&mut self, batch: &Batch<T>, learn: bool, out: &mut [T]) -> Result<()> {
        check_batch(batch, out, self.cfg.sf_dim, "Aps");
        self.features(batch.s_next.as_ref());
        self.pbe.reward(self.rep.as_ref(), learn, out);
        for (i, o) in out.iter_mut().enumerate() {
            let sf: f64 = (0..self.cfg.sf_dim)
                .map(|j| (batch.skill[(i, j)] * self.unit[(i, j)]).to_f64())
                .sum();
            *o += T::of(sf);
        }
        check_out(out, "APS")
    }
}

/// `−mean_i ⟨w_i, φ(x_i)/‖φ(x_i)‖⟩` (URLB's `compute_aps_loss`).
fn loss<T: Float>(
    tape: &mut Tape<T>,
    store: &ParamStore<T>,
    phi: &Mlp,
    x: MatRef<'_, T>,
    w: MatRef<'_, T>,
) -> Var {
    let x = tape.constant(x);
    let f = phi.forward(tape, store, x);
    let u = normalize_rows(tape, f);
    let w = tape.constant(w);
    let p = tape.mul(u, w);
    let dot = tape.row_sum(p);
    let m = tape.mean(dot);
    tape.neg(m)
}

/// Solves `a·x = b` (`a` square, row-major `d×d`) by Gaussian elimination with partial
/// pivoting; `None` when `a` is singular to working precision.
pub(crate) fn solve(mut a: Vec<f64>, mut b: Vec<f64>) -> Option<Vec<f64>> {
    let d = b.len();
    let scale = a
        .iter()
        .fold(0.0f64, |m, x| m.max(x.abs()))
        .max(f64::MIN_POSITIVE);
    for c in 0..d {
        let p = (c..d).max_by(|&i, &j| a[i * d + c].abs().total_cmp(&a[j * d + c].abs()))?;
        if a[p * d + c].abs() <= 1e-12 * scale {
            return None;
        }
        for j in 0..d {
            a.swap(c * d + j, p * d + j);
        }
        b.swap(c, p);
        for i in c + 1..d {
            let f = a[i * d + c] / a[c * d + c];
            for j in c..d {
                a[i * d + j] -= f * a[c * d + j];
            }
            b[i] -= f * b[c];
        }
    }
    let mut x = vec![0.0; d];
    for c in (0..d).rev() {
        let s: f64 = (c + 1..d).map(|j| a[c * d + j] * x[j]).sum();
        x[c] = (b[c] - s) / a[c * d + c];
    }
    Some(x)
}

impl<T: Float> IntrinsicReward<T> for Aps<T> {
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
        let phi = &self.phi;
        self.learner
            .train("the APS features' loss", |tape, store| {
                loss(
                    tape,
                    store,
                    phi,
                    batch.s_next.as_ref(),
                    batch.skill.as_ref(),
                )
            })
            .map(Some)
    }

    fn name(&self) -> &'static str {
        "aps"
    }

    fn set_exec(&mut self, exec: Exec) {
        self.learner.set_exec(exec);
        self.pbe.set_exec(exec);
    }

    fn skills(&self) -> Option<SkillSpace> {
        Some(SkillSpace {
            prior: SkillPrior::Sphere(self.cfg.sf_dim),
            every: self.cfg.task_every,
            finetune: FinetuneSkill::Regress {
                after: self.cfg.init_steps,
                every: self.cfg.regress_every,
                samples: self.cfg.lstsq_samples,
            },
            successor_features: true,
        })
    }

    /// `w` from the rows' `s` and task rewards, by [`TaskRegression`], normalised. When the
    /// regression is degenerate (every reward 0, or singular features), `out` keeps the skill
    /// it holds.
    fn task_skill(&mut self, batch: &Batch<T>, task_reward: &[T], out: &mut [T]) -> Result<()> {
        let d = self.cfg.sf_dim;
        assert_eq!(out.len(), d, "Aps::task_skill: out is a task vector");
        assert_eq!(
            task_reward.len(),
            batch.len(),
            "Aps::task_skill: a reward per row"
        );
        self.features(batch.s.as_ref());
        let n = batch.len();
        let r: Vec<f64> = task_reward.iter().map(|x| x.to_f64()).collect();
        let phi_r: Vec<f64> = (0..d)
            .map(|j| (0..n).map(|i| self.unit[(i, j)].to_f64() * r[i]).sum())
            .collect();
        let w = match self.cfg.regression {
            TaskRegression::FeaturesOnReward => {
                let rr: f64 = r.iter().map(|x| x * x).sum();
                (rr > 0.0).then(|| phi_r.iter().map(|v| v / rr).collect::<Vec<_>>())
            }
            TaskRegression::RewardOnFeatures => {
                let mut g = vec![0.0; d * d];
                for a in 0..d {
                    for b in 0..d {
                        g[a * d + b] = (0..n)
                            .map(|i| self.unit[(i, a)].to_f64() * self.unit[(i, b)].to_f64())
                            .sum();
                    }
                }
                solve(g, phi_r)
            }
        };
        let Some(w) = w else { return Ok(()) };
        let norm = w.iter().map(|x| x * x).sum::<f64>().sqrt();
        if !(norm.is_finite() && norm > 0.0) {
            return Ok(());
        }
        for (o, v) in out.iter_mut().zip(&w) {
            *o = T::of(v / norm);
        }
        Ok(())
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

#[cfg(test)]
mod tests {
    use midl_core::rng::fill_normal;

    use super::*;
    use crate::reward::entropy::KnnNormalisation;
    use crate::reward::tests::check_gradients;

    fn small() -> ApsConfig {
        ApsConfig {
            sf_dim: 3,
            hidden: vec![5],
            ..ApsConfig::default()
        }
    }

    fn batch(n: usize, seed: u64) -> Batch<f64> {
        let mut b = Batch::<f64>::with_skill_dim(n, 2, 2, 3);
        let mut v = vec![0.0; n * 7];
        fill_normal(&mut v, &mut Seeds::new(seed).fork("x", 0));
        for i in 0..n {
            for j in 0..2 {
                b.s[(i, j)] = v[i * 7 + j];
                b.s_next[(i, j)] = v[i * 7 + 2 + j];
            }
            let w = &v[i * 7 + 4..i * 7 + 7];
            let norm = w.iter().map(|x| x * x).sum::<f64>().sqrt();
            for (j, &wj) in w.iter().enumerate() {
                b.skill[(i, j)] = wj / norm;
            }
        }
        b
    }

    #[test]
    fn the_reward_is_the_entropy_plus_the_successor_feature_term() {
        let cfg = ApsConfig {
            entropy: ParticleEntropyConfig {
                knn_k: 2,
                normalisation: KnnNormalisation::None,
                knn_clip: 0.0,
                knn_avg: true,
            },
            ..small()
        };
        let mut aps = Aps::<f64>::new(&cfg, 2, &Seeds::new(0)).unwrap();
        let b = batch(7, 1);
        let mut r = vec![0.0; 7];
        aps.reward(&TransitionScores::new(), &b, &mut r).unwrap();
        let mut ws = midl_core::nn::MlpWorkspace::new();
        let f = aps
            .phi
            .forward_inference(&aps.learner.store, b.s_next.as_ref(), &mut ws)
            .to_owned();
        for i in 0..7 {
            let mut d: Vec<f64> = (0..7)
                .map(|j| {
                    (0..3)
                        .map(|c| (f[(i, c)] - f[(j, c)]).powi(2))
                        .sum::<f64>()
                        .sqrt()
                })
                .collect();
            d.sort_by(|a, b| a.total_cmp(b));
            let ent = (1.0 + (d[0] + d[1]) / 2.0).ln();
            let norm = (0..3).map(|c| f[(i, c)].powi(2)).sum::<f64>().sqrt();
            let sf: f64 = (0..3).map(|c| b.skill[(i, c)] * f[(i, c)] / norm).sum();
            assert!((r[i] - (ent + sf)).abs() < 1e-5, "{} vs {}", r[i], ent + sf);
        }
    }

    #[test]
    fn the_loss_gradient_checks() {
        let aps = Aps::<f64>::new(&small(), 2, &Seeds::new(2)).unwrap();
        let b = batch(8, 3);
        let mut store = aps.learner.store.clone();
        check_gradients(
            &mut store,
            &[],
            &|t, s| loss(t, s, &aps.phi, b.s_next.as_ref(), b.skill.as_ref()),
            1e-5,
        );
    }

    #[test]
    fn the_task_regression_is_the_closed_form_least_squares() {
        let b = batch(50, 4);
        let r: Vec<f64> = (0..50).map(|i| (i as f64 * 0.37).sin() + 0.2).collect();
        for regression in [
            TaskRegression::FeaturesOnReward,
            TaskRegression::RewardOnFeatures,
        ] {
            let mut aps = Aps::<f64>::new(
                &ApsConfig {
                    regression,
                    ..small()
                },
                2,
                &Seeds::new(5),
            )
            .unwrap();
            let mut w = vec![0.0; 3];
            aps.task_skill(&b, &r, &mut w).unwrap();
            let mut ws = midl_core::nn::MlpWorkspace::new();
            let mut phi = aps
                .phi
                .forward_inference(&aps.learner.store, b.s.as_ref(), &mut ws)
                .to_owned();
            normalize_rows_values(&mut phi);
            let want: Vec<f64> = match regression {
                // lstsq(r, Φ): minimise ‖r x − Φ‖ over the row x: x = rᵀΦ / rᵀr.
                TaskRegression::FeaturesOnReward => {
                    let rr: f64 = r.iter().map(|x| x * x).sum();
                    (0..3)
                        .map(|j| (0..50).map(|i| r[i] * phi[(i, j)]).sum::<f64>() / rr)
                        .collect()
                }
                // The normal equations, solved by Cramer's rule.
                TaskRegression::RewardOnFeatures => {
                    let g = |a: usize, c: usize| {
                        (0..50).map(|i| phi[(i, a)] * phi[(i, c)]).sum::<f64>()
                    };
                    let m = [
                        [g(0, 0), g(0, 1), g(0, 2)],
                        [g(1, 0), g(1, 1), g(1, 2)],
                        [g(2, 0), g(2, 1), g(2, 2)],
                    ];
                    let y: Vec<f64> = (0..3)
                        .map(|j| (0..50).map(|i| phi[(i, j)] * r[i]).sum())
                        .collect();
                    let det = |m: [[f64; 3]; 3]| {
                        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
                            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
                            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
                    };
                    let d = det(m);
                    (0..3)
                        .map(|c| {
                            let mut mc = m;
                            for row in 0..3 {
                                mc[row][c] = y[row];
                            }
                            det(mc) / d
                        })
                        .collect()
                }
            };
            let norm = want.iter().map(|x| x * x).sum::<f64>().sqrt();
            for j in 0..3 {
                assert!(
                    (w[j] - want[j] / norm).abs() < 1e-9,
                    "{regression:?}: {w:?} vs {want:?}"
                );
            }
        }
        // All-zero rewards leave the skill as it was.
        let mut aps = Aps::<f64>::new(&small(), 2, &Seeds::new(5)).unwrap();
        let mut w = vec![1.0, 0.0, 0.0];
        aps.task_skill(&b, &[0.0; 50], &mut w).unwrap();
        assert_eq!(w, [1.0, 0.0, 0.0]);
    }
}
