//! DIAYN (Eysenbach et al., 2019) as URLB's `agent/diayn.py`: a discriminator's
//! log-likelihood of the skill from the state reached.

use midl_core::dist::log_softmax_values;
use midl_core::nn::{Activation, Mlp};
use midl_core::rng::Seeds;
use midl_core::snapshot::{Snapshot, SnapshotError};
use midl_core::{Exec, Float, Mat, MatRef, ParamStore, Tape, Var};
use rand::RngCore;
use serde::{Deserialize, Serialize};

use super::learner::{dims, relu_mlp, Learner};
use super::{
    check_batch, check_finite, check_lr, check_out, check_positive, FinetuneSkill, IntrinsicReward,
    SkillPrior, SkillSpace,
};
use crate::{Batch, Result, TransitionScores};

/// Settings of [`Diayn`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DiaynConfig {
    /// Skills, one-hot; at least 2. Default 16 (URLB `skill_dim`; paper Table 8).
    pub skill_dim: usize,
    /// Agent steps between two draws of the skill, in pretraining and finetuning; at least 1.
    /// Default 50 (URLB `update_skill_every_step`; paper Table 8).
    pub skill_every: usize,
    /// Hidden widths of the discriminator `q(z|s')`; each positive. Default `[256, 256]`;
    /// URLB `[1024, 1024]` (`urlb()`).
    pub hidden: Vec<usize>,
    /// `diayn_scale`; finite. Default 1 (URLB).
    pub scale: f64,
    /// Adam's learning rate; positive. Default `1e-4` (URLB `lr`).
    pub lr: f64,
}

impl Default for DiaynConfig {
    fn default() -> Self {
        Self {
            skill_dim: 16,
            skill_every: 50,
            hidden: vec![256, 256],
            scale: 1.0,
            lr: 1e-4,
        }
    }
}

impl DiaynConfig {
    /// URLB's: the discriminator `s' → 1024 → 1024 → 16`.
    pub fn urlb() -> Self {
        Self {
            hidden: vec![1024, 1024],
            ..Self::default()
        }
    }
}

/// The hot column of each row of the one-hot `skill`.
pub(crate) fn hot(skill: MatRef<'_, impl Float>, i: usize) -> usize {
    (0..skill.ncols())
        .max_by(|&a, &b| skill[(i, a)].to_f64().total_cmp(&skill[(i, b)].to_f64()))
        .unwrap_or(0)
}

/// `r = diayn_scale · (log q(z|s') − log(1/K))`: `q` a discriminator `s' → hidden → K` with
/// softmax over the `K` one-hot skills, trained by cross-entropy on the rows' skills (URLB
/// `compute_intr_reward`, `compute_diayn_loss`). The skill is each row's hot column of
/// `batch.skill`.
#[derive(Debug)]
pub struct Diayn<T: Float = f32> {
    cfg: DiaynConfig,
    discriminator: Mlp,
    learner: Learner<T>,
    mask: Mat<T>,
    log_probs: Mat<T>,
}

/// The cross-entropy `−Σ_i mask_i · log_softmax(q(x_i))` with `mask` holding `1/n` at each
/// row's skill (shared with SMM's discriminator).
pub(crate) fn cross_entropy<T: Float>(
    tape: &mut Tape<T>,
    store: &ParamStore<T>,
    net: &Mlp,
    x: MatRef<'_, T>,
    mask: MatRef<'_, T>,
) -> Var {
    let x = tape.constant(x);
    let logits = net.forward(tape, store, x);
    let lp = tape.log_softmax(logits);
    let m = tape.constant(mask);
    let picked = tape.mul(lp, m);
    let total = tape.sum(picked);
    tape.neg(total)
}

/// Fills `mask` `(n, K)` with `1/n` at each row's hot skill.
pub(crate) fn fill_mask<T: Float>(skill: MatRef<'_, T>, mask: &mut Mat<T>) {
    let (n, k) = (skill.nrows(), skill.ncols());
    mask.resize_with(n, k, |_, _| T::ZERO);
    mask.fill(T::ZERO);
    let w = T::of(1.0 / n.max(1) as f64);
    for i in 0..n {
        mask[(i, hot(skill, i))] = w;
    }
}

impl<T: Float> Diayn<T> {
    /// The discriminator for observations of `obs_dim` features, drawn from
    /// `seeds.fork("diayn", 0)`.
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] for a setting out of range.
    pub fn new(cfg: &DiaynConfig, obs_dim: usize, seeds: &Seeds) -> Result<Self> {
        let key = "reward_settings.diayn";
        check_positive(&format!("{key}.skill_dim"), cfg.skill_dim.saturating_sub(1)).map_err(
            |_| {
                crate::error::invalid(
                    &format!("{key}.skill_dim"),
                    cfg.skill_dim,
                    "needs at least two skills",
                )
            },
        )?;
        check_positive(&format!("{key}.skill_every"), cfg.skill_every)?;
        super::check_hidden(&format!("{key}.hidden"), &cfg.hidden)?;
        check_finite(&format!("{key}.scale"), cfg.scale)?;
        check_lr(&format!("{key}.lr"), cfg.lr)?;
        let mut learner = Learner::new();
        let discriminator = relu_mlp(
            &mut learner.store,
            "diayn",
            &dims(obs_dim, &cfg.hidden, cfg.skill_dim),
            Activation::Identity,
            &mut seeds.fork("diayn", 0),
        );
        learner.add_opt("diayn_opt", discriminator.params(), cfg.lr);
        Ok(Self {
            cfg: cfg.clone(),
            discriminator,
            learner,
            mask: Mat::new(),
            log_probs: Mat::new(),
        })
    }

    /// `log q(z|s')` of every row and skill: `(n, K)`.
    pub fn skill_log_probs(&mut self, s_next: MatRef<'_, T>) -> &Mat<T> {
        let logits =
            self.discriminator
                .forward_inference(&self.learner.store, s_next, &mut self.learner.ws);
        log_softmax_values(logits, &mut self.log_probs);
        &self.log_probs
    }
}

impl<T: Float> IntrinsicReward<T> for Diayn<T> {
    fn reward(&mut self, _: &TransitionScores<T>, batch: &Batch<T>, out: &mut [T]) -> Result<()> {
        let k = self.cfg.skill_dim;
        check_batch(batch, out, k, "Diayn");
        self.skill_log_probs(batch.s_next.as_ref());
        let log_prior = -(k as f64).ln();
        for (i, o) in out.iter_mut().enumerate() {
            let z = hot(batch.skill.as_ref(), i);
            *o = T::of(self.cfg.scale * (self.log_probs[(i, z)].to_f64() - log_prior));
        }
        check_out(out, "DIAYN")
    }

    fn update(&mut self, batch: &Batch<T>, _rng: &mut dyn RngCore) -> Result<Option<f64>> {
        fill_mask(batch.skill.as_ref(), &mut self.mask);
        let (net, mask) = (&self.discriminator, &self.mask);
        self.learner
            .train("the DIAYN discriminator's loss", |tape, store| {
                cross_entropy(tape, store, net, batch.s_next.as_ref(), mask.as_ref())
            })
            .map(Some)
    }

    fn name(&self) -> &'static str {
        "diayn"
    }

    fn set_exec(&mut self, exec: Exec) {
        self.learner.set_exec(exec);
    }

    fn skills(&self) -> Option<SkillSpace> {
        Some(SkillSpace {
            prior: SkillPrior::OneHot(self.cfg.skill_dim),
            every: self.cfg.skill_every,
            finetune: FinetuneSkill::Prior,
            successor_features: false,
        })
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

    /// Two skills: skill 0 ends near (−1, 0), skill 1 near (+1, 0).
    fn two_skills(n: usize, rng: &mut midl_core::rng::Rng) -> Batch<f32> {
        let mut b = Batch::with_skill_dim(n, 2, 2, 2);
        for i in 0..n {
            let z = i % 2;
            let x = if z == 0 { -1.0 } else { 1.0 };
            b.s_next[(i, 0)] = x + midl_core::rng::uniform(rng, -0.3, 0.3);
            b.s_next[(i, 1)] = midl_core::rng::uniform(rng, -1.0, 1.0);
            b.skill[(i, z)] = 1.0;
        }
        b
    }

    #[test]
    fn the_discriminator_separates_two_skills_and_the_reward_follows_it() {
        let cfg = DiaynConfig {
            skill_dim: 2,
            hidden: vec![16, 16],
            lr: 1e-2,
            ..DiaynConfig::default()
        };
        let mut d = Diayn::<f32>::new(&cfg, 2, &Seeds::new(0)).unwrap();
        let mut rng = Seeds::new(1).fork("d", 0);
        let mut noise = Seeds::new(0).fork("n", 0);
        for _ in 0..200 {
            let b = two_skills(64, &mut rng);
            d.update(&b, &mut noise).unwrap();
        }
        let b = two_skills(64, &mut rng);
        let lp = d.skill_log_probs(b.s_next.as_ref()).clone();
        let right = (0..64).filter(|&i| lp[(i, i % 2)] > (0.9f32).ln()).count();
        assert!(right >= 60, "{right} of 64 rows put 0.9 on their own skill");
        // The reward by hand: log q(z|s') + log 2, near log 2 for every row.
        let mut r = vec![0.0; 64];
        d.reward(&TransitionScores::new(), &b, &mut r).unwrap();
        for i in 0..64 {
            let want = lp[(i, i % 2)] + 2f32.ln();
            assert!((r[i] - want).abs() < 1e-6);
        }
        assert!(r.iter().filter(|&&x| x > 0.6).count() >= 60);
    }

    #[test]
    fn the_cross_entropy_gradient_checks() {
        let cfg = DiaynConfig {
            skill_dim: 3,
            hidden: vec![4],
            ..DiaynConfig::default()
        };
        let d = Diayn::<f64>::new(&cfg, 2, &Seeds::new(2)).unwrap();
        let x = Mat::from_fn(6, 2, |i, j| (i as f64 * 0.7 + j as f64).sin());
        let skill = Mat::from_fn(6, 3, |i, k| if i % 3 == k { 1.0 } else { 0.0 });
        let mut mask = Mat::new();
        fill_mask(skill.as_ref(), &mut mask);
        let mut store = d.learner.store.clone();
        check_gradients(
            &mut store,
            &[],
            &|t, s| cross_entropy(t, s, &d.discriminator, x.as_ref(), mask.as_ref()),
            1e-5,
        );
    }
}
