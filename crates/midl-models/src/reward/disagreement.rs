//! Disagreement (Pathak et al., 2019; paper Eq. 13, UMP's Eq. 15) over an ensemble of forward
//! models of its own, trained on every transition, as URLB's `agent/disagreement.py` does: the
//! model-free Disagreement baseline, and UMP's exploration signal beside its one dense dynamics
//! model (paper D.3).

use midl_core::nn::Activation;
use midl_core::optim::{Adam, AdamConfig};
use midl_core::rng::Seeds;
use midl_core::snapshot::{Snapshot, SnapshotError};
use midl_core::{Exec, Float, Tape};
use rand::RngCore;
use serde::{Deserialize, Serialize};

use super::learner::{put_store, row_norm, take_store};
use super::{check_batch, check_finite, check_lr, check_out, check_positive, IntrinsicReward};
use crate::{
    Batch, Ensemble, EnsembleConfig, Error, GateConfig, MemberConfig, MlpMemberConfig, Result,
    TransitionScores,
};

/// How each forward model's error enters the loss.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DisagreementLoss {
    /// `‖s' − f_i(s, a)‖₂`, the plain L2 norm (URLB's `torch.norm(..., p=2)`). The default.
    #[default]
    Norm,
    /// `‖s' − f_i(s, a)‖²`, the squared error of the other ensembles in midl.
    Squared,
}

/// Settings of [`Disagreement`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DisagreementConfig {
    /// Forward models in the ensemble; at least 2. Default 5 (URLB `n_models`; paper Table 8,
    /// "Ensemble size 5").
    pub num_models: usize,
    /// The forward models. Default an MLP `[s, a] → 256 → s'` with ReLU predicting `s'`
    /// directly; URLB's (the `urlb()` settings) is one hidden layer of 1024 (paper Table 8
    /// prints two, `→ 1024 → 1024 →`, which `agent/disagreement.py` does not have). The toy
    /// uses wind members (`{ kind = "wind" }`), the paper's "ensemble of four learnable wind
    /// vectors" (Section 4.1).
    pub member: MemberConfig,
    /// Adam's learning rate; positive. Default `1e-4` (URLB `lr`).
    pub lr: f64,
    /// The loss of each model. Default [`DisagreementLoss::Norm`], URLB's.
    pub loss: DisagreementLoss,
    /// A factor on the reward; finite. Default 1 (URLB has none; Plan2Explore uses 10000).
    pub scale: f64,
}

impl Default for DisagreementConfig {
    fn default() -> Self {
        Self {
            num_models: 5,
            member: MemberConfig::Mlp(MlpMemberConfig {
                hidden: vec![256],
                activation: Activation::Relu,
                layer_norm: false,
                residual: false,
            }),
            lr: 1e-4,
            loss: DisagreementLoss::Norm,
            scale: 1.0,
        }
    }
}

impl DisagreementConfig {
    /// URLB's: five models `[s, a] → 1024 → s'`.
    pub fn urlb() -> Self {
        Self {
            member: MemberConfig::Mlp(MlpMemberConfig {
                hidden: vec![1024],
                activation: Activation::Relu,
                layer_norm: false,
                residual: false,
            }),
            ..Self::default()
        }
    }
}

/// `r = scale · (1/d) Σ_j Var_i f_i(s, a)_j`: the unbiased variance over the `N` models'
/// predictions of `s'`, averaged over its `d` features (URLB's `torch.var(preds,
/// dim=0).mean(dim=-1)`; Eq. 13 is a proportionality). The same for every skill.
///
/// Every model learns from every row of every batch (no bootstrapping, as URLB): [`update`]
/// takes one Adam step on `mean_i mean_rows ‖s' − f_i(s, a)‖₂` (or its square). The models
/// differ only by their starts, so they agree where the data has taught them and disagree
/// elsewhere.
///
/// [`update`]: IntrinsicReward::update
#[derive(Debug)]
pub struct Disagreement<T: Float = f32> {
    scale: T,
    loss: DisagreementLoss,
    ensemble: Ensemble<T>,
    adam: Adam<T>,
    tape: Tape<T>,
    out: Vec<T>,
}

impl<T: Float> Disagreement<T> {
    /// The ensemble for observations of `obs_dim` and actions of `action_dim` features, model
    /// `i` drawn from `seeds.child("disagreement").fork("member", i)`.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for a setting out of range.
    pub fn new(
        cfg: &DisagreementConfig,
        obs_dim: usize,
        action_dim: usize,
        seeds: &Seeds,
    ) -> Result<Self> {
        let key = "reward_settings.disagreement";
        check_finite(&format!("{key}.scale"), cfg.scale)?;
        check_lr(&format!("{key}.lr"), cfg.lr)?;
        check_positive(
            &format!("{key}.num_models"),
            cfg.num_models.saturating_sub(1),
        )
        .map_err(|_| {
            crate::error::invalid(
                &format!("{key}.num_models"),
                cfg.num_models,
                "the variance needs at least two models",
            )
        })?;
        cfg.member
            .validate(&format!("{key}.member"), obs_dim, action_dim)?;
        let ens_cfg = EnsembleConfig {
            num_members: cfg.num_models,
            member: cfg.member.clone(),
            // No gate is trained; a linear one keeps the ensemble's layout.
            gate: GateConfig {
                hidden: Vec::new(),
                ..GateConfig::default()
            },
            ..EnsembleConfig::default()
        };
        let ensemble = Ensemble::new(&ens_cfg, obs_dim, action_dim, &seeds.child("disagreement"))?;
        let adam = Adam::for_params(
            ensemble.store(),
            ensemble.member_params().iter().copied(),
            AdamConfig {
                lr: cfg.lr,
                ..AdamConfig::default()
            },
        );
        Ok(Self {
            scale: T::of(cfg.scale),
            loss: cfg.loss,
            ensemble,
            adam,
            tape: Tape::new(),
            out: Vec::new(),
        })
    }

    /// The forward models.
    pub fn ensemble(&self) -> &Ensemble<T> {
        &self.ensemble
    }

    /// The models' loss on `batch` recorded on `tape` (`mean_i mean_rows` of each model's
    /// error), over the parameters in `store` (laid out as the ensemble's).
    pub fn loss(
        &self,
        tape: &mut Tape<T>,
        store: &midl_core::ParamStore<T>,
        batch: &Batch<T>,
    ) -> midl_core::Var {
        models_loss(&self.ensemble, self.loss, tape, store, batch)
    }
}

/// [`Disagreement::loss`], over the ensemble's members.
fn models_loss<T: Float>(
    ensemble: &Ensemble<T>,
    kind: DisagreementLoss,
    tape: &mut Tape<T>,
    store: &midl_core::ParamStore<T>,
    batch: &Batch<T>,
) -> midl_core::Var {
    let s = tape.constant(batch.s.as_ref());
    let a = tape.constant(batch.a.as_ref());
    let s_next = tape.constant(batch.s_next.as_ref());
    let k = ensemble.num_members();
    let mut total = None;
    for i in 0..k {
        let pred = ensemble.members()[i].predict(tape, store, s, a);
        let err = tape.sub(s_next, pred);
        let e = match kind {
            DisagreementLoss::Norm => row_norm(tape, err),
            DisagreementLoss::Squared => {
                let sq = tape.square(err);
                tape.row_sum(sq)
            }
        };
        let m = tape.mean(e);
        total = Some(match total {
            None => m,
            Some(t) => tape.add(t, m),
        });
    }
    let total = total.expect("at least two models");
    tape.scale(total, T::of(1.0 / k as f64))
}

impl<T: Float> IntrinsicReward<T> for Disagreement<T> {
    #[track_caller]
    fn reward(
        &mut self,
        scores: &TransitionScores<T>,
        batch: &Batch<T>,
        out: &mut [T],
    ) -> Result<()> {
        let _ = scores;
        check_batch(batch, out, batch.skill_dim(), "Disagreement");
        self.out.resize(batch.len(), T::ZERO);
        self.ensemble
            .disagreement(batch.s.as_ref(), batch.a.as_ref(), &mut self.out);
        let f = self.scale / T::of(batch.state_dim() as f64);
        out.iter_mut().zip(&self.out).for_each(|(o, &d)| *o = f * d);
        check_out(out, "disagreement")
    }

    fn update(&mut self, batch: &Batch<T>, _rng: &mut dyn RngCore) -> Result<Option<f64>> {
        let tape = &mut self.tape;
        tape.clear();
        let loss = models_loss(
            &self.ensemble,
            self.loss,
            tape,
            self.ensemble.store(),
            batch,
        );
        let value = tape.scalar(loss).to_f64();
        if !value.is_finite() {
            return Err(Error::NonFinite {
                what: format!("the Disagreement ensemble's loss ({value})"),
            });
        }
        tape.backward(loss);
        let store = self.ensemble.store_mut();
        tape.accumulate_grads(store);
        self.adam.step(store);
        store.zero_grads();
        Ok(Some(value))
    }

    fn name(&self) -> &'static str {
        "disagreement"
    }

    fn set_exec(&mut self, exec: Exec) {
        self.ensemble.set_exec(exec);
        self.adam.set_exec(exec);
        self.tape.set_exec(exec);
    }

    fn learned_winds(&self) -> Option<Vec<[f64; 2]>> {
        self.ensemble.learned_winds()
    }

    fn snapshot(&self) -> Snapshot {
        let mut snap = Snapshot::new();
        let store = self.ensemble.store();
        put_store(&mut snap, "net", store);
        put_store(&mut snap, "opt", &self.adam.export_state(store));
        snap.put_counter("opt.step", self.adam.step_count());
        snap
    }

    fn restore(&mut self, snap: &mut Snapshot) -> std::result::Result<(), SnapshotError> {
        take_store(snap, "net", self.ensemble.store_mut())?;
        let store = self.ensemble.store();
        let mut state = self.adam.export_state(store);
        take_store(snap, "opt", &mut state)?;
        let step = snap.take_counter("opt.step")?;
        self.adam.import_state(store, &state, step);
        Ok(())
    }
}

/// The same values as the tape-free [`Ensemble::predictions`], for tests.
#[cfg(test)]
fn predictions<T: Float>(d: &Disagreement<T>, batch: &Batch<T>) -> Vec<midl_core::Mat<T>> {
    let mut preds: Vec<midl_core::Mat<T>> = (0..d.ensemble.num_members())
        .map(|_| midl_core::Mat::new())
        .collect();
    d.ensemble
        .predictions(batch.s.as_ref(), batch.a.as_ref(), &mut preds);
    preds
}

#[cfg(test)]
mod tests {
    use midl_core::rng::{fill_normal, Seeds};
    use midl_core::ParamStore;

    use super::*;
    use crate::reward::tests::check_gradients;
    use crate::testing::fill_quadrant_batch;

    fn small(hidden: usize) -> DisagreementConfig {
        DisagreementConfig {
            num_models: 3,
            member: MemberConfig::Mlp(MlpMemberConfig {
                hidden: vec![hidden],
                activation: Activation::Relu,
                layer_norm: false,
                residual: false,
            }),
            lr: 1e-3,
            ..DisagreementConfig::default()
        }
    }

    #[test]
    fn the_reward_is_the_mean_over_features_of_the_unbiased_variance() {
        let mut d = Disagreement::<f64>::new(&small(8), 3, 2, &Seeds::new(0)).unwrap();
        let mut batch = Batch::<f64>::zeros(4, 3, 2);
        let mut v = vec![0.0; 4 * 8];
        fill_normal(&mut v, &mut Seeds::new(1).fork("x", 0));
        for i in 0..4 {
            for j in 0..3 {
                batch.s[(i, j)] = v[i * 8 + j];
            }
            for j in 0..2 {
                batch.a[(i, j)] = v[i * 8 + 3 + j];
            }
        }
        let preds = predictions(&d, &batch);
        let mut r = vec![0.0; 4];
        d.reward(&TransitionScores::new(), &batch, &mut r).unwrap();
        for i in 0..4 {
            // By hand: three predictions of three features.
            let mut want = 0.0;
            for j in 0..3 {
                let xs: Vec<f64> = preds.iter().map(|p| p[(i, j)]).collect();
                let m = xs.iter().sum::<f64>() / 3.0;
                want += xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / 2.0;
            }
            want /= 3.0;
            assert!((r[i] - want).abs() < 1e-12, "{} vs {want}", r[i]);
        }
    }

    #[test]
    fn the_loss_is_the_mean_norm_of_each_models_error_and_its_gradient_checks() {
        let d = Disagreement::<f64>::new(&small(4), 2, 2, &Seeds::new(2)).unwrap();
        let mut batch = Batch::<f64>::zeros(16, 2, 2);
        fill_quadrant_batch(&mut batch, false, &mut Seeds::new(3).fork("data", 0));
        let preds = predictions(&d, &batch);
        let mut want = 0.0;
        for p in &preds {
            for i in 0..16 {
                let e: f64 = (0..2)
                    .map(|j| (batch.s_next[(i, j)] - p[(i, j)]).powi(2))
                    .sum();
                want += e.sqrt() / 16.0;
            }
        }
        want /= 3.0;
        let mut tape = Tape::new();
        let l = d.loss(&mut tape, d.ensemble.store(), &batch);
        assert!((tape.scalar(l) - want).abs() < 1e-9);
        let mut store: ParamStore<f64> = d.ensemble.store().clone();
        check_gradients(
            &mut store,
            &[],
            &|tape, store| d.loss(tape, store, &batch),
            1e-5,
        );
    }

    #[test]
    fn models_trained_on_the_same_data_come_to_agree_on_it() {
        let mut d = Disagreement::<f32>::new(&small(32), 2, 2, &Seeds::new(4)).unwrap();
        let mut batch = Batch::<f32>::zeros(128, 2, 2);
        let mut rng = Seeds::new(5).fork("data", 0);
        fill_quadrant_batch(&mut batch, false, &mut rng);
        let mut r = vec![0.0; 128];
        d.reward(&TransitionScores::new(), &batch, &mut r).unwrap();
        let before = r.iter().sum::<f32>();
        let mut noise = Seeds::new(0).fork("n", 0);
        for _ in 0..1500 {
            fill_quadrant_batch(&mut batch, false, &mut rng);
            d.update(&batch, &mut noise).unwrap();
        }
        fill_quadrant_batch(&mut batch, false, &mut rng);
        d.reward(&TransitionScores::new(), &batch, &mut r).unwrap();
        let after = r.iter().sum::<f32>();
        assert!(after < 0.2 * before, "disagreement {before} -> {after}");
        // Every model fits all the data (the dense models of UMP): its mean error is small.
        let preds = predictions(&d, &batch);
        for p in &preds {
            let mse: f32 = (0..128)
                .map(|i| {
                    (0..2)
                        .map(|j| (p[(i, j)] - batch.s_next[(i, j)]).powi(2))
                        .sum::<f32>()
                })
                .sum::<f32>()
                / 128.0;
            assert!(mse < 0.05, "a model's mean squared error {mse}");
        }
    }
}
