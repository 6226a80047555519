//! CIC (Laskin et al., 2022) as its authors' `agent/cic.py` runs it: a contrastive embedding of
//! transitions and skills, whose state network's particle entropy is the reward (paper D.2:
//! "the intrinsic reward of their implementation only optimizes H(τ)").

use midl_core::nn::{Activation, Mlp};
use midl_core::rng::Seeds;
use midl_core::snapshot::{Snapshot, SnapshotError};
use midl_core::{Exec, Float, Mat, ParamStore, Tape, Var};
use rand::RngCore;
use serde::{Deserialize, Serialize};

use super::apt::{put_pbe, take_pbe};
use super::entropy::{KnnNormalisation, ParticleEntropy, ParticleEntropyConfig};
use super::learner::{dims, normalize_rows, relu_mlp, Learner};
use super::{
    check_batch, check_finite, check_lr, check_out, check_positive, FinetuneSkill, IntrinsicReward,
    SkillPrior, SkillSpace,
};
use crate::{Batch, Result, TransitionScores};

/// Settings of [`Cic`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CicConfig {
    /// Width of the skill `z ~ U[0, 1]^d` and of the embeddings; at least 1. Default 64 (cic
    /// `skill_dim`; paper Table 8).
    pub skill_dim: usize,
    /// Agent steps between two draws of `z`; at least 1. Default 50 (cic
    /// `update_skill_every_step`; paper Table 8).
    pub skill_every: usize,
    /// Hidden widths of the state, skill and prediction networks; each positive. Default
    /// `[256, 256]`; cic `[1024, 1024]` (`urlb()`; paper Table 8).
    pub hidden: Vec<usize>,
    /// The NCE temperature; positive. Default 0.5 (cic `temp`).
    pub temperature: f64,
    /// Adam's learning rate; positive. Default `1e-4` (cic `lr`).
    pub lr: f64,
    /// The particle entropy of the state network's embedding of `s'`. Default cic's
    /// `APTArgs`: `k = 16`, averaged, divided by the running variance, clip `5e-4`.
    pub entropy: ParticleEntropyConfig,
    /// The skill's every entry when finetuning; finite. Default 0.5 (cic `init_meta`: "selects
    /// mean skill of 0.5").
    pub finetune_skill: f64,
}

impl Default for CicConfig {
    fn default() -> Self {
        Self {
            skill_dim: 64,
            skill_every: 50,
            hidden: vec![256, 256],
            temperature: 0.5,
            lr: 1e-4,
            entropy: ParticleEntropyConfig {
                knn_k: 16,
                knn_avg: true,
                normalisation: KnnNormalisation::Variance,
                knn_clip: 5e-4,
            },
            finetune_skill: 0.5,
        }
    }
}

impl CicConfig {
    /// cic's: every network `→ 1024 → 1024 →`.
    pub fn urlb() -> Self {
        Self {
            hidden: vec![1024, 1024],
            ..Self::default()
        }
    }
}

#[derive(Debug, Clone)]
struct Nets {
    state: Mlp,
    skill: Mlp,
    pred: Mlp,
}

impl Nets {
    /// cic's `compute_cpc_loss`: with `q_i = normalize(skill_net(z_i))`, `k_i =
    /// normalize(pred_net([g(s_i), g(s'_i)]))` and temperature `T`,
    /// `mean_i [log(max(Σ_j e^{q_i·k_j/T} − e^{1/T}, 1e-6) + 1e-6) − q_i·k_i/T]`
    /// (`−log(pos / (neg + ε))`, the negatives' sum less the largest possible positive).
    fn loss<T: Float>(
        &self,
        tape: &mut Tape<T>,
        store: &ParamStore<T>,
        batch: &Batch<T>,
        temperature: f64,
    ) -> Var {
        let s = tape.constant(batch.s.as_ref());
        let s_next = tape.constant(batch.s_next.as_ref());
        let z = tape.constant(batch.skill.as_ref());
        let gs = self.state.forward(tape, store, s);
        let gn = self.state.forward(tape, store, s_next);
        let query = self.skill.forward(tape, store, z);
        let pair = tape.concat_cols(&[gs, gn]);
        let key = self.pred.forward(tape, store, pair);
        let q = normalize_rows(tape, query);
        let k = normalize_rows(tape, key);
        let inv_t = T::of(1.0 / temperature);
        let cov = tape.matmul_t(q, k);
        let cov = tape.scale(cov, inv_t);
        let sim = tape.exp(cov);
        let neg = tape.row_sum(sim);
        let neg = tape.add_scalar(neg, T::of(-(1.0 / temperature).exp()));
        let neg = tape.clamp(neg, T::of(1e-6), T::of(f64::MAX));
        let neg = tape.add_scalar(neg, T::of(1e-6));
        let log_neg = tape.log(neg);
        let qk = tape.mul(q, k);
        let pos = tape.row_sum(qk);
        let pos = tape.scale(pos, inv_t);
        let l = tape.sub(log_neg, pos);
        tape.mean(l)
    }
}

/// `r = PBE(g(s'))` ([`ParticleEntropy`], cic's settings), `g` the state network trained with
/// the skill and prediction networks on the NCE loss of transitions `(s, s')` against skills
/// `z` (the row's `batch.skill`). The skill enters the representation, not the reward; it is
/// `U[0, 1]^d` in pretraining and `0.5·1` in finetuning.
#[derive(Debug)]
pub struct Cic<T: Float = f32> {
    cfg: CicConfig,
    nets: Nets,
    learner: Learner<T>,
    pbe: ParticleEntropy,
    emb: Mat<T>,
}

impl<T: Float> Cic<T> {
    /// The networks for observations of `obs_dim` features, drawn from `seeds.fork("cic", 0)`.
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] for a setting out of range.
    pub fn new(cfg: &CicConfig, obs_dim: usize, seeds: &Seeds) -> Result<Self> {
        let key = "reward_settings.cic";
        check_positive(&format!("{key}.skill_dim"), cfg.skill_dim)?;
        check_positive(&format!("{key}.skill_every"), cfg.skill_every)?;
        super::check_hidden(&format!("{key}.hidden"), &cfg.hidden)?;
        check_lr(&format!("{key}.lr"), cfg.lr)?;
        check_finite(&format!("{key}.finetune_skill"), cfg.finetune_skill)?;
        if !(cfg.temperature.is_finite() && cfg.temperature > 0.0) {
            return Err(crate::error::invalid(
                &format!("{key}.temperature"),
                cfg.temperature,
                "must be positive and finite",
            ));
        }
        cfg.entropy.validate(&format!("{key}.entropy"))?;
        let d = cfg.skill_dim;
        let mut learner = Learner::new();
        let mut rng = seeds.fork("cic", 0);
        let state = relu_mlp(
            &mut learner.store,
            "state_net",
            &dims(obs_dim, &cfg.hidden, d),
            Activation::Identity,
            &mut rng,
        );
        let skill = relu_mlp(
            &mut learner.store,
            "skill_net",
            &dims(d, &cfg.hidden, d),
            Activation::Identity,
            &mut rng,
        );
        let pred = relu_mlp(
            &mut learner.store,
            "pred_net",
            &dims(2 * d, &cfg.hidden, d),
            Activation::Identity,
            &mut rng,
        );
        let params = learner.store.ids().collect();
        learner.add_opt("cic_optimizer", params, cfg.lr);
        Ok(Self {
            cfg: cfg.clone(),
            nets: Nets { state, skill, pred },
            learner,
            pbe: ParticleEntropy::new(&cfg.entropy),
            emb: Mat::new(),
        })
    }

    fn rewards(&mut self, batch: &Batch<T>, learn: bool, out: &mut [T]) -> Result<()> {
        check_batch(batch, out, self.cfg.skill_dim, "Cic");
        let e = self.nets.state.forward_inference(
            &self.learner.store,
            batch.s_next.as_ref(),
            &mut self.learner.ws,
        );
        self.emb.resize_with(e.nrows(), e.ncols(), |_, _| T::ZERO);
        self.emb.copy_from(e);
        self.pbe.reward(self.emb.as_ref(), learn, out);
        check_out(out, "CIC")
    }
}

impl<T: Float> IntrinsicReward<T> for Cic<T> {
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
        let (nets, t) = (&self.nets, self.cfg.temperature);
        self.learner
            .train("the CIC NCE loss", |tape, store| {
                nets.loss(tape, store, batch, t)
            })
            .map(Some)
    }

    fn name(&self) -> &'static str {
        "cic"
    }

    fn set_exec(&mut self, exec: Exec) {
        self.learner.set_exec(exec);
        self.pbe.set_exec(exec);
    }

    fn skills(&self) -> Option<SkillSpace> {
        Some(SkillSpace {
            prior: SkillPrior::Uniform(self.cfg.skill_dim),
            every: self.cfg.skill_every,
            finetune: FinetuneSkill::Constant(self.cfg.finetune_skill),
            successor_features: false,
        })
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
    use midl_core::rng::fill_uniform;

    use super::*;
    use crate::reward::tests::check_gradients;

    fn small() -> CicConfig {
        // Hidden 16: with very few units a row can have every ReLU dead and an exactly zero
        // output, where normalising has no gradient.
        CicConfig {
            skill_dim: 3,
            hidden: vec![16],
            ..CicConfig::default()
        }
    }

    fn batch(n: usize, seed: u64) -> Batch<f64> {
        let mut b = Batch::<f64>::with_skill_dim(n, 2, 2, 3);
        let mut v = vec![0.0; n * 7];
        fill_uniform(&mut v, 0.0, 1.0, &mut Seeds::new(seed).fork("x", 0));
        for i in 0..n {
            for j in 0..2 {
                b.s[(i, j)] = v[i * 7 + j] - 0.5;
                b.s_next[(i, j)] = v[i * 7 + 2 + j] - 0.5;
            }
            for j in 0..3 {
                b.skill[(i, j)] = v[i * 7 + 4 + j];
            }
        }
        b
    }

    #[test]
    fn the_nce_loss_is_cics_and_its_gradient_checks() {
        let cic = Cic::<f64>::new(&small(), 2, &Seeds::new(0)).unwrap();
        let b = batch(6, 1);
        let mut tape = Tape::new();
        let l = cic.nets.loss(&mut tape, &cic.learner.store, &b, 0.5);
        // By hand from the networks' outputs.
        let st = &cic.learner.store;
        let mut ws = midl_core::nn::MlpWorkspace::new();
        let gs = cic
            .nets
            .state
            .forward_inference(st, b.s.as_ref(), &mut ws)
            .to_owned();
        let gn = cic
            .nets
            .state
            .forward_inference(st, b.s_next.as_ref(), &mut ws)
            .to_owned();
        let q = cic
            .nets
            .skill
            .forward_inference(st, b.skill.as_ref(), &mut ws)
            .to_owned();
        let pair = Mat::from_fn(6, 6, |i, j| if j < 3 { gs[(i, j)] } else { gn[(i, j - 3)] });
        let k = cic
            .nets
            .pred
            .forward_inference(st, pair.as_ref(), &mut ws)
            .to_owned();
        let unit = |m: &Mat<f64>, i: usize| {
            let n = (0..3)
                .map(|c| m[(i, c)].powi(2))
                .sum::<f64>()
                .sqrt()
                .max(1e-12);
            (0..3).map(|c| m[(i, c)] / n).collect::<Vec<_>>()
        };
        let mut want = 0.0;
        for i in 0..6 {
            let qi = unit(&q, i);
            let dots: Vec<f64> = (0..6)
                .map(|j| unit(&k, j).iter().zip(&qi).map(|(a, b)| a * b).sum::<f64>() / 0.5)
                .collect();
            let neg = (dots.iter().map(|d| d.exp()).sum::<f64>() - 2f64.exp()).max(1e-6);
            want += -(dots[i].exp() / (neg + 1e-6)).ln() / 6.0;
        }
        assert!(
            (tape.scalar(l) - want).abs() < 1e-10,
            "{} vs {want}",
            tape.scalar(l)
        );
        let mut store = cic.learner.store.clone();
        check_gradients(&mut store, &[], &|t, s| cic.nets.loss(t, s, &b, 0.5), 1e-5);
    }

    #[test]
    fn the_reward_is_the_particle_entropy_of_the_state_embedding_of_s_next() {
        let cfg = CicConfig {
            entropy: ParticleEntropyConfig {
                knn_k: 2,
                normalisation: KnnNormalisation::None,
                knn_clip: 0.0,
                knn_avg: true,
            },
            ..small()
        };
        let mut cic = Cic::<f64>::new(&cfg, 2, &Seeds::new(2)).unwrap();
        let b = batch(5, 3);
        let mut r = vec![0.0; 5];
        cic.reward(&TransitionScores::new(), &b, &mut r).unwrap();
        let mut ws = midl_core::nn::MlpWorkspace::new();
        let g = cic
            .nets
            .state
            .forward_inference(&cic.learner.store, b.s_next.as_ref(), &mut ws)
            .to_owned();
        for i in 0..5 {
            let mut d: Vec<f64> = (0..5)
                .map(|j| {
                    (0..3)
                        .map(|c| (g[(i, c)] - g[(j, c)]).powi(2))
                        .sum::<f64>()
                        .sqrt()
                })
                .collect();
            d.sort_by(|a, b| a.total_cmp(b));
            let want = (1.0 + (d[0] + d[1]) / 2.0).ln();
            assert!((r[i] - want).abs() < 1e-5, "{} vs {want}", r[i]);
        }
    }
}
