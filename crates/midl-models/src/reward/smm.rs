//! SMM (Lee et al., 2019) as URLB's `agent/smm.py`: a VAE's reconstruction error of the state
//! with its skill, plus a skill discriminator's cross-entropy.

use midl_core::nn::{Activation, Init, Linear, Mlp};
use midl_core::rng::{fill_normal, Seeds};
use midl_core::snapshot::{Snapshot, SnapshotError};
use midl_core::{Exec, Float, Mat, MatRef, ParamStore, Tape, Var};
use rand::RngCore;
use serde::{Deserialize, Serialize};

use super::diayn::{fill_mask, hot};
use super::learner::{concat_into, dims, relu_mlp, Learner};
use super::{
    check_batch, check_finite, check_lr, check_out, check_positive, FinetuneSkill, IntrinsicReward,
    SkillPrior, SkillSpace,
};
use crate::{Batch, Result, TransitionScores};

/// Settings of [`Smm`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SmmConfig {
    /// Skills, one-hot, drawn at each episode start; at least 2. Default 4 (URLB `z_dim`).
    pub z_dim: usize,
    /// Hidden widths of the discriminator `q(z|s)`; each positive. Default `[256, 256]`; URLB
    /// `[1024, 1024]`.
    pub hidden: Vec<usize>,
    /// Hidden width of the VAE's encoder and decoder (two layers each); at least 1. Default
    /// 150 (URLB).
    pub vae_hidden: usize,
    /// Width of the VAE's code; at least 1. Default 128 (URLB `code_dim`).
    pub code_dim: usize,
    /// `β` on the VAE's KL term; finite. Default 0.5 (URLB `vae_beta`).
    pub vae_beta: f64,
    /// The VAE's learning rate; positive. Default `1e-2` (URLB `vae_lr`).
    pub vae_lr: f64,
    /// The discriminator's learning rate; positive. Default `1e-3` (URLB `sp_lr`).
    pub pred_lr: f64,
    /// Weight of the reconstruction error, `−log p(s|z)` up to constants; finite. Default 1
    /// (URLB `state_ent_coef`).
    pub state_ent_coef: f64,
    /// Weight of `log |Z|`, the skills' entropy; finite. Default 1 (URLB `latent_ent_coef`).
    pub latent_ent_coef: f64,
    /// Weight of the discriminator's cross-entropy; finite. Default 1 (URLB
    /// `latent_cond_ent_coef`).
    pub latent_cond_ent_coef: f64,
}

impl Default for SmmConfig {
    fn default() -> Self {
        Self {
            z_dim: 4,
            hidden: vec![256, 256],
            vae_hidden: 150,
            code_dim: 128,
            vae_beta: 0.5,
            vae_lr: 1e-2,
            pred_lr: 1e-3,
            state_ent_coef: 1.0,
            latent_ent_coef: 1.0,
            latent_cond_ent_coef: 1.0,
        }
    }
}

impl SmmConfig {
    /// URLB's: the discriminator `s → 1024 → 1024 → 4`.
    pub fn urlb() -> Self {
        Self {
            hidden: vec![1024, 1024],
            ..Self::default()
        }
    }
}

#[derive(Debug, Clone)]
struct Nets {
    enc: Mlp,
    enc_mu: Linear,
    enc_logvar: Linear,
    dec: Mlp,
    disc: Mlp,
}

/// The nodes of one SMM forward pass.
struct Pass {
    loss: Var,
    /// `Σ_c (x − x̂)²` of each row: (n, 1).
    recon: Var,
    /// `log q(·|s)`: (n, K).
    log_q: Var,
}

impl Nets {
    /// The VAE's loss on `x = [s, z]` with code noise `eps`, `β · KL + mean (x − x̂)²` (URLB's
    /// `VAE.loss`), plus the discriminator's cross-entropy on `s` (`mask` from the skills):
    /// disjoint parameters, so one backward pass gives each its own gradient.
    #[allow(clippy::too_many_arguments)]
    fn pass<T: Float>(
        &self,
        tape: &mut Tape<T>,
        store: &ParamStore<T>,
        x: MatRef<'_, T>,
        s: MatRef<'_, T>,
        eps: MatRef<'_, T>,
        mask: MatRef<'_, T>,
        beta: f64,
    ) -> Pass {
        let xv = tape.constant(x);
        let h = self.enc.forward(tape, store, xv);
        let mu = self.enc_mu.forward(tape, store, h);
        let logvar = self.enc_logvar.forward(tape, store, h);
        let half = tape.scale(logvar, T::of(0.5));
        let std = tape.exp(half);
        let e = tape.constant(eps);
        let noise = tape.mul(e, std);
        let code = tape.add(noise, mu);
        let xh = self.dec.forward(tape, store, code);
        let err = tape.sub(xv, xh);
        let sq = tape.square(err);
        let recon = tape.row_sum(sq);
        let rec_mean = tape.mean(sq);
        // KL = −0.5 · mean_rows Σ_c (1 + logvar − μ² − e^logvar).
        let mu2 = tape.square(mu);
        let ev = tape.exp(logvar);
        let t = tape.sub(logvar, mu2);
        let t = tape.sub(t, ev);
        let t = tape.add_scalar(t, T::ONE);
        let t = tape.row_sum(t);
        let t = tape.mean(t);
        let kl = tape.scale(t, T::of(-0.5));
        let kl = tape.scale(kl, T::of(beta));
        let vae = tape.add(kl, rec_mean);
        let sv = tape.constant(s);
        let logits = self.disc.forward(tape, store, sv);
        let log_q = tape.log_softmax(logits);
        let m = tape.constant(mask);
        let picked = tape.mul(log_q, m);
        let ce = tape.sum(picked);
        let ce = tape.neg(ce);
        let loss = tape.add(vae, ce);
        Pass { loss, recon, log_q }
    }
}

/// `r = state_ent_coef · Σ_c (x − x̂)² + latent_ent_coef · log K + latent_cond_ent_coef · (−log
/// q(z|s))` with `x = [s, z]` and `x̂` the VAE's reconstruction (URLB's `update`: the
/// reconstruction error stands for `−log p(s|z)`, and the cross-entropy carries a `+` sign as
/// URLB has it). As URLB does, the reward of a training batch is the pass its update made
/// (before the step, with that pass's code noise); a batch the update did not see is scored
/// with the VAE's mean code.
///
/// URLB's `update_meta` runs its finetuning routine (try each skill for an episode, keep the
/// best) while `reward_free`, the wrong way round, and its finetuning `update` reads
/// variables only pretraining sets; here pretraining draws a skill at each episode start and
/// finetuning tries each skill ([`FinetuneSkill::BestEpisode`]).
#[derive(Debug)]
pub struct Smm<T: Float = f32> {
    cfg: SmmConfig,
    nets: Nets,
    learner: Learner<T>,
    x: Mat<T>,
    eps: Vec<T>,
    eps_mat: Mat<T>,
    mask: Mat<T>,
    /// The last update's per-row values (reconstruction errors, then log-probabilities), for
    /// the reward of the same batch; `None` once read.
    cached: Option<usize>,
    cache: Vec<f64>,
}

impl<T: Float> Smm<T> {
    /// The networks for observations of `obs_dim` features, drawn from `seeds.fork("smm", 0)`.
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] for a setting out of range.
    pub fn new(cfg: &SmmConfig, obs_dim: usize, seeds: &Seeds) -> Result<Self> {
        let key = "reward_settings.smm";
        check_positive(&format!("{key}.z_dim"), cfg.z_dim.saturating_sub(1)).map_err(|_| {
            crate::error::invalid(
                &format!("{key}.z_dim"),
                cfg.z_dim,
                "needs at least two skills",
            )
        })?;
        super::check_hidden(&format!("{key}.hidden"), &cfg.hidden)?;
        check_positive(&format!("{key}.vae_hidden"), cfg.vae_hidden)?;
        check_positive(&format!("{key}.code_dim"), cfg.code_dim)?;
        check_lr(&format!("{key}.vae_lr"), cfg.vae_lr)?;
        check_lr(&format!("{key}.pred_lr"), cfg.pred_lr)?;
        for (k, v) in [
            ("vae_beta", cfg.vae_beta),
            ("state_ent_coef", cfg.state_ent_coef),
            ("latent_ent_coef", cfg.latent_ent_coef),
            ("latent_cond_ent_coef", cfg.latent_cond_ent_coef),
        ] {
            check_finite(&format!("{key}.{k}"), v)?;
        }
        let (o, k, h, c) = (obs_dim, cfg.z_dim, cfg.vae_hidden, cfg.code_dim);
        let mut learner = Learner::new();
        let mut rng = seeds.fork("smm", 0);
        let st = &mut learner.store;
        let init = Init::Orthogonal { gain: 1.0 };
        let enc = relu_mlp(st, "vae.enc", &[o + k, h, h], Activation::Relu, &mut rng);
        let enc_mu = Linear::new(st, "vae.enc_mu", h, c, init, &mut rng);
        let enc_logvar = Linear::new(st, "vae.enc_logvar", h, c, init, &mut rng);
        let dec = relu_mlp(
            st,
            "vae.dec",
            &[c, h, h, o + k],
            Activation::Identity,
            &mut rng,
        );
        let disc = relu_mlp(
            st,
            "z_pred_net",
            &dims(o, &cfg.hidden, k),
            Activation::Identity,
            &mut rng,
        );
        let mut vae = enc.params();
        vae.extend(enc_mu.params());
        vae.extend(enc_logvar.params());
        vae.extend(dec.params());
        learner.add_opt("vae_optimizer", vae, cfg.vae_lr);
        learner.add_opt("pred_optimizer", disc.params(), cfg.pred_lr);
        Ok(Self {
            cfg: cfg.clone(),
            nets: Nets {
                enc,
                enc_mu,
                enc_logvar,
                dec,
                disc,
            },
            learner,
            x: Mat::new(),
            eps: Vec::new(),
            eps_mat: Mat::new(),
            mask: Mat::new(),
            cached: None,
            cache: Vec::new(),
        })
    }

    /// The reward of each row from the reconstruction errors and log-probabilities in
    /// `cache`.
    fn combine(&self, batch: &Batch<T>, out: &mut [T]) -> Result<()> {
        let (n, k) = (batch.len(), self.cfg.z_dim);
        let log_k = (k as f64).ln();
        let (recon, log_q) = self.cache.split_at(n);
        for (i, o) in out.iter_mut().enumerate() {
            let z = hot(batch.skill.as_ref(), i);
            let ce = -log_q[i * k + z];
            *o = T::of(
                self.cfg.state_ent_coef * recon[i]
                    + self.cfg.latent_ent_coef * log_k
                    + self.cfg.latent_cond_ent_coef * ce,
            );
        }
        check_out(out, "SMM")
    }

    /// Scores `batch` with the VAE's mean code (no noise, no step).
    fn fresh(&mut self, batch: &Batch<T>, out: &mut [T]) -> Result<()> {
        let n = batch.len();
        concat_into(batch.s.as_ref(), batch.skill.as_ref(), &mut self.x);
        self.eps_mat
            .resize_with(n, self.cfg.code_dim, |_, _| T::ZERO);
        self.eps_mat.fill(T::ZERO);
        fill_mask(batch.skill.as_ref(), &mut self.mask);
        let tape = &mut self.learner.tape;
        tape.clear();
        let p = self.nets.pass(
            tape,
            &self.learner.store,
            self.x.as_ref(),
            batch.s.as_ref(),
            self.eps_mat.as_ref(),
            self.mask.as_ref(),
            self.cfg.vae_beta,
        );
        let k = self.cfg.z_dim;
        self.cache.clear();
        self.cache
            .extend((0..n).map(|i| tape.value(p.recon)[(i, 0)].to_f64()));
        let lq = tape.value(p.log_q);
        self.cache
            .extend((0..n).flat_map(|i| (0..k).map(move |z| lq[(i, z)].to_f64())));
        self.combine(batch, out)
    }
}

impl<T: Float> IntrinsicReward<T> for Smm<T> {
    fn reward(&mut self, _: &TransitionScores<T>, batch: &Batch<T>, out: &mut [T]) -> Result<()> {
        check_batch(batch, out, self.cfg.z_dim, "Smm");
        match self.cached.take() {
            Some(n) if n == batch.len() => self.combine(batch, out),
            _ => self.fresh(batch, out),
        }
    }

    fn reward_eval(
        &mut self,
        _: &TransitionScores<T>,
        batch: &Batch<T>,
        out: &mut [T],
    ) -> Result<()> {
        check_batch(batch, out, self.cfg.z_dim, "Smm");
        self.fresh(batch, out)
    }

    fn update(&mut self, batch: &Batch<T>, rng: &mut dyn RngCore) -> Result<Option<f64>> {
        let (n, c, k) = (batch.len(), self.cfg.code_dim, self.cfg.z_dim);
        concat_into(batch.s.as_ref(), batch.skill.as_ref(), &mut self.x);
        self.eps.resize(n * c, T::ZERO);
        fill_normal(&mut self.eps, rng);
        self.eps_mat.resize_with(n, c, |_, _| T::ZERO);
        for j in 0..c {
            for i in 0..n {
                self.eps_mat[(i, j)] = self.eps[j * n + i];
            }
        }
        fill_mask(batch.skill.as_ref(), &mut self.mask);
        let (nets, x, eps, mask, beta) = (
            &self.nets,
            &self.x,
            &self.eps_mat,
            &self.mask,
            self.cfg.vae_beta,
        );
        let cache = &mut self.cache;
        cache.clear();
        let value = self.learner.train("the SMM losses", |tape, store| {
            let p = nets.pass(
                tape,
                store,
                x.as_ref(),
                batch.s.as_ref(),
                eps.as_ref(),
                mask.as_ref(),
                beta,
            );
            cache.extend((0..n).map(|i| tape.value(p.recon)[(i, 0)].to_f64()));
            let lq = tape.value(p.log_q);
            cache.extend((0..n).flat_map(|i| (0..k).map(move |z| lq[(i, z)].to_f64())));
            p.loss
        })?;
        self.cached = Some(n);
        Ok(Some(value))
    }

    fn name(&self) -> &'static str {
        "smm"
    }

    fn set_exec(&mut self, exec: Exec) {
        self.learner.set_exec(exec);
    }

    fn skills(&self) -> Option<SkillSpace> {
        Some(SkillSpace {
            prior: SkillPrior::OneHot(self.cfg.z_dim),
            every: 0,
            finetune: FinetuneSkill::BestEpisode,
            successor_features: false,
        })
    }

    fn snapshot(&self) -> Snapshot {
        let mut snap = Snapshot::new();
        self.learner.snapshot_into(&mut snap);
        snap
    }

    fn restore(&mut self, snap: &mut Snapshot) -> std::result::Result<(), SnapshotError> {
        self.cached = None;
        self.learner.restore_from(snap)
    }
}

#[cfg(test)]
mod tests {
    use midl_core::rng::fill_uniform;

    use super::*;
    use crate::reward::tests::check_gradients;

    fn small() -> SmmConfig {
        // Widths of 16: with fewer, a row whose first layer is all dead puts the next layer's
        // ReLU exactly at its kink (pre-activation = bias = 0), where finite differences
        // see half a slope.
        SmmConfig {
            z_dim: 2,
            hidden: vec![16],
            vae_hidden: 16,
            code_dim: 3,
            ..SmmConfig::default()
        }
    }

    fn batch(n: usize) -> Batch<f64> {
        let mut b = Batch::<f64>::with_skill_dim(n, 2, 2, 2);
        let mut v = vec![0.0; n * 2];
        fill_uniform(&mut v, -1.0, 1.0, &mut Seeds::new(1).fork("x", 0));
        for i in 0..n {
            b.s[(i, 0)] = v[2 * i];
            b.s[(i, 1)] = v[2 * i + 1];
            b.skill[(i, i % 2)] = 1.0;
        }
        b
    }

    #[test]
    fn the_losses_gradient_check() {
        let smm = Smm::<f64>::new(&small(), 2, &Seeds::new(0)).unwrap();
        let b = batch(6);
        let mut x = Mat::new();
        concat_into(b.s.as_ref(), b.skill.as_ref(), &mut x);
        let eps = Mat::from_fn(6, 3, |i, j| ((i * 3 + j) as f64 * 0.9).sin());
        let mut mask = Mat::new();
        fill_mask(b.skill.as_ref(), &mut mask);
        let mut store = smm.learner.store.clone();
        check_gradients(
            &mut store,
            &[],
            &|t, s| {
                smm.nets
                    .pass(
                        t,
                        s,
                        x.as_ref(),
                        b.s.as_ref(),
                        eps.as_ref(),
                        mask.as_ref(),
                        0.5,
                    )
                    .loss
            },
            1e-5,
        );
    }

    #[test]
    fn the_reward_of_a_training_batch_is_its_update_pass() {
        let mut smm = Smm::<f64>::new(&small(), 2, &Seeds::new(0)).unwrap();
        let b = batch(8);
        let mut rng = Seeds::new(2).fork("n", 0);
        // By hand: the update's pass before its step, with the same noise.
        let mut eps = vec![0.0; 8 * 3];
        fill_normal(&mut eps, &mut Seeds::new(2).fork("n", 0));
        let eps = Mat::from_fn(8, 3, |i, j| eps[j * 8 + i]);
        let mut x = Mat::new();
        concat_into(b.s.as_ref(), b.skill.as_ref(), &mut x);
        let mut mask = Mat::new();
        fill_mask(b.skill.as_ref(), &mut mask);
        let mut tape = Tape::new();
        let p = smm.nets.pass(
            &mut tape,
            &smm.learner.store,
            x.as_ref(),
            b.s.as_ref(),
            eps.as_ref(),
            mask.as_ref(),
            0.5,
        );
        let want: Vec<f64> = (0..8)
            .map(|i| tape.value(p.recon)[(i, 0)] + 2f64.ln() - tape.value(p.log_q)[(i, i % 2)])
            .collect();
        smm.update(&b, &mut rng).unwrap();
        let mut r = vec![0.0; 8];
        smm.reward(&TransitionScores::new(), &b, &mut r).unwrap();
        for i in 0..8 {
            assert!((r[i] - want[i]).abs() < 1e-12, "{} vs {}", r[i], want[i]);
        }
        // A second call, without an update, scores with the mean code.
        smm.reward(&TransitionScores::new(), &b, &mut r).unwrap();
        assert!(r.iter().all(|v| v.is_finite()));
    }
}
