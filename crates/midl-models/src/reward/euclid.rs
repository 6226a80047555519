//! EUCLID's intrinsic reward (Yuan et al., 2023; paper Eq. 16): disagreement plus a skill
//! diversity term, the latter from a learned skill discriminator.

use midl_core::dist::log_softmax_values;
use midl_core::nn::{Activation, Mlp, MlpConfig, MlpWorkspace};
use midl_core::optim::{Adam, AdamConfig};
use midl_core::rng::Seeds;
use midl_core::{Float, Mat, ParamStore, Tape};
use serde::{Deserialize, Serialize};

use super::{check_finite, check_out, IntrinsicReward};
use crate::error::invalid;
use crate::{Batch, Ensemble, Error, Result};

/// Settings of [`EuclidReward`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EuclidConfig {
    /// Weight of the disagreement term; finite. Default `1.0` (Eq. 16 is a proportionality with
    /// both terms unweighted).
    pub disagreement_scale: f64,
    /// Weight of the skill-diversity term; finite. Default `1.0`, as URLB's `diayn_scale`.
    pub diversity_scale: f64,
    /// Hidden widths of the discriminator `q_φ(z|s)`; each positive. Default `[64]`, small
    /// enough for the toy (URLB's DIAYN uses `[1024, 1024]` on DeepMind Control).
    pub hidden: Vec<usize>,
    /// Non-linearity of the discriminator. Default ReLU, as URLB's DIAYN.
    pub activation: Activation,
    /// Adam's learning rate for the discriminator; positive. Default `1e-4`, URLB's rate for
    /// auxiliary networks.
    pub lr: f64,
    /// Whether the discriminator reads the next state `s'` (default `true`, as URLB's DIAYN
    /// rewards the state reached) or the state `s` that Eq. 16 writes.
    pub next_state: bool,
}

impl Default for EuclidConfig {
    fn default() -> Self {
        Self {
            disagreement_scale: 1.0,
            diversity_scale: 1.0,
            hidden: vec![64],
            activation: Activation::Relu,
            lr: 1e-4,
            next_state: true,
        }
    }
}

/// Eq. 16, `r = Var{g_i(s'|s,a)} + log(π̃(s|z) / π(s|z))`, read as
///
/// `r = disagreement_scale · Dis(s,a) + diversity_scale · (log q_φ(z|s') − log p(z))`.
///
/// The diversity term is written with the state distribution `π(s|z)` of skill z and the
/// average `π̃(s) = (1/N) Σ_i π(s|z_i)`. As printed, `log π̃/π` rewards a skill for visiting
/// states the other skills visit, which contradicts the stated purpose ("encourage the
/// diversity of skill"); the ratio is read the other way round, `log π(s|z)/π̃(s)`, which by
/// Bayes' rule with a uniform `p(z)` equals `log p(z|s) − log p(z)`: DIAYN's reward, estimated
/// by a discriminator `q_φ(z|s)` trained by cross-entropy on the skill labels (its own network,
/// store and optimiser, trained by [`update`](IntrinsicReward::update)). Rows of `z'` get the
/// disagreement term alone.
#[derive(Debug)]
pub struct EuclidReward<T: Float = f32> {
    disagreement_scale: T,
    diversity_scale: T,
    next_state: bool,
    num_skills: usize,
    discriminator: Mlp,
    store: ParamStore<T>,
    adam: Adam<T>,
    tape: Tape<T>,
    ws: MlpWorkspace<T>,
    dis: Vec<T>,
    log_probs: Mat<T>,
    mask: Mat<T>,
}

impl<T: Float> EuclidReward<T> {
    /// The reward for `ensemble`'s skills, its discriminator drawn from
    /// `seeds.fork("discriminator", 0)`.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for a setting out of range.
    pub fn new(cfg: &EuclidConfig, ensemble: &Ensemble<T>, seeds: &Seeds) -> Result<Self> {
        let key = "reward_settings.euclid";
        check_finite(&format!("{key}.disagreement_scale"), cfg.disagreement_scale)?;
        check_finite(&format!("{key}.diversity_scale"), cfg.diversity_scale)?;
        if cfg.hidden.contains(&0) {
            return Err(invalid(
                &format!("{key}.hidden"),
                format!("{:?}", cfg.hidden),
                "hidden widths must be positive",
            ));
        }
        if !(cfg.lr.is_finite() && cfg.lr > 0.0) {
            return Err(invalid(
                &format!("{key}.lr"),
                cfg.lr,
                "a learning rate must be positive and finite",
            ));
        }
        let k = ensemble.num_members();
        let mut dims = vec![ensemble.state_dim()];
        dims.extend(&cfg.hidden);
        dims.push(k);
        let mlp_cfg = MlpConfig {
            activation: cfg.activation,
            ..MlpConfig::new(&dims)
        };
        let mut store = ParamStore::new();
        let discriminator = Mlp::new(
            &mut store,
            "discriminator",
            &mlp_cfg,
            &mut seeds.fork("discriminator", 0),
        );
        let mut adam = Adam::for_params(
            &store,
            discriminator.params(),
            AdamConfig {
                lr: cfg.lr,
                ..AdamConfig::default()
            },
        );
        let exec = ensemble.exec();
        adam.set_exec(exec);
        Ok(Self {
            disagreement_scale: T::of(cfg.disagreement_scale),
            diversity_scale: T::of(cfg.diversity_scale),
            next_state: cfg.next_state,
            num_skills: k,
            discriminator,
            store,
            adam,
            tape: Tape::with_exec(exec),
            ws: MlpWorkspace::with_exec(exec),
            dis: Vec::new(),
            log_probs: Mat::new(),
            mask: Mat::new(),
        })
    }

    /// The discriminator's parameters.
    pub fn store(&self) -> &ParamStore<T> {
        &self.store
    }

    /// `log q_φ(z|x)` for the discriminator's input rows `x` of `batch`: (n, K).
    pub fn skill_log_probs(&mut self, batch: &Batch<T>) -> &Mat<T> {
        let x = if self.next_state {
            batch.s_next.as_ref()
        } else {
            batch.s.as_ref()
        };
        let logits = self
            .discriminator
            .forward_inference(&self.store, x, &mut self.ws);
        log_softmax_values(logits, &mut self.log_probs);
        &self.log_probs
    }
}

impl<T: Float> IntrinsicReward<T> for EuclidReward<T> {
    #[track_caller]
    fn reward(&mut self, ensemble: &Ensemble<T>, batch: &Batch<T>, out: &mut [T]) -> Result<()> {
        let k = self.num_skills;
        batch.check(ensemble.state_dim(), ensemble.action_dim(), k)?;
        assert_eq!(
            ensemble.num_members(),
            k,
            "EuclidReward: built for another ensemble size"
        );
        assert_eq!(
            out.len(),
            batch.len(),
            "EuclidReward: out needs one entry per row"
        );
        self.dis.resize(batch.len(), T::ZERO);
        ensemble.disagreement(batch.s.as_ref(), batch.a.as_ref(), &mut self.dis);
        self.skill_log_probs(batch);
        let log_prior = T::of(-(k as f64).ln());
        for (i, (o, &z)) in out.iter_mut().zip(&batch.z).enumerate() {
            let mut r = self.disagreement_scale * self.dis[i];
            if z < k {
                r += self.diversity_scale * (self.log_probs[(i, z)] - log_prior);
            }
            *o = r;
        }
        check_out(out, "EUCLID")
    }

    /// One step of the discriminator on `−mean log q_φ(z|x)` over the rows of skills in `Z`
    /// (rows of `z'` have no label to predict).
    fn learned_state_mut(&mut self) -> Option<(&mut ParamStore<T>, &mut Adam<T>)> {
        Some((&mut self.store, &mut self.adam))
    }

    fn update(&mut self, batch: &Batch<T>) -> Result<Option<f64>> {
        let k = self.num_skills;
        let n = batch.len();
        let labelled = batch.z.iter().filter(|&&z| z < k).count();
        if labelled == 0 {
            return Ok(None);
        }
        if let Some(row) = batch.z.iter().position(|&z| z > k) {
            return Err(Error::SkillOutOfRange {
                row,
                z: batch.z[row],
                max: k,
            });
        }
        self.mask.resize_with(n, k, |_, _| T::ZERO);
        self.mask.fill(T::ZERO);
        let w = T::of(1.0 / labelled as f64);
        for (i, &z) in batch.z.iter().enumerate() {
            if z < k {
                self.mask[(i, z)] = w;
            }
        }
        let tape = &mut self.tape;
        tape.clear();
        let x = tape.constant(if self.next_state {
            batch.s_next.as_ref()
        } else {
            batch.s.as_ref()
        });
        let logits = self.discriminator.forward(tape, &self.store, x);
        let log_probs = tape.log_softmax(logits);
        let mask = tape.constant(self.mask.as_ref());
        let picked = tape.mul(log_probs, mask);
        let total = tape.sum(picked);
        let loss = tape.neg(total);
        let value = tape.scalar(loss).to_f64();
        if !value.is_finite() {
            return Err(Error::NonFinite {
                what: format!("the EUCLID discriminator's loss ({value})"),
            });
        }
        tape.backward(loss);
        tape.accumulate_grads(&mut self.store);
        self.adam.step(&mut self.store);
        self.store.zero_grads();
        Ok(Some(value))
    }

    fn name(&self) -> &'static str {
        "euclid"
    }
}

#[cfg(test)]
mod tests {
    use midl_core::rng::Seeds;

    use super::*;
    use crate::testing::{fill_quadrant_batch, set_winds, wind_ensemble, WINDS};

    #[test]
    fn the_diversity_term_favours_the_states_a_skill_visits() {
        let mut ens = wind_ensemble::<f32>(0, std::f64::consts::FRAC_1_SQRT_2);
        set_winds(&mut ens, &WINDS);
        let cfg = EuclidConfig {
            lr: 1e-2,
            ..EuclidConfig::default()
        };
        let mut reward = EuclidReward::new(&cfg, &ens, &Seeds::new(0)).unwrap();
        let mut batch = Batch::zeros(256, 2, 2);
        let mut rng = Seeds::new(0).fork("data", 0);
        for _ in 0..300 {
            fill_quadrant_batch(&mut batch, true, &mut rng);
            reward.update(&batch).unwrap().unwrap();
        }
        // Skill z collected quadrant z. The same transitions credited to skill z and to
        // skill z + 1 differ by the discriminator alone; a few rows end across an axis, where
        // s' does not tell the skill.
        fill_quadrant_batch(&mut batch, true, &mut rng);
        let mut own = vec![0.0; 256];
        reward.reward(&ens, &batch, &mut own).unwrap();
        let mut other = batch.clone();
        other.z.iter_mut().for_each(|z| *z = (*z + 1) % 4);
        let mut r_other = vec![0.0; 256];
        reward.reward(&ens, &other, &mut r_other).unwrap();
        let better = own.iter().zip(&r_other).filter(|(a, b)| a > b).count();
        assert!(
            better >= 230,
            "own skill rewarded more on {better} of 256 rows"
        );
        // z' gets the disagreement term alone.
        other.z.iter_mut().for_each(|z| *z = 4);
        reward.reward(&ens, &other, &mut r_other).unwrap();
        let dis = 2.0 * 0.16 / 3.0;
        assert!(r_other.iter().all(|r| (r - dis).abs() < 1e-6));
    }
}
