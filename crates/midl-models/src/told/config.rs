//! [`ToldConfig`]: every size and coefficient of TD-MPC's TOLD model, with the paper's values
//! (`paper()`, MIDL Table 9) and a preset that trains in minutes on a small CPU (`small()`).
//! The gated latent ensemble's settings (members, `σ`, gate, matching) are the ones the
//! state-space ensemble reads: [`EnsembleConfig`], [`crate::MatchingConfig`] and
//! [`crate::MatchingSettings`].

use midl_core::nn::Activation;
use serde::{Deserialize, Serialize};

use crate::error::invalid;
use crate::{EnsembleConfig, GateConfig, Result};

/// TD-MPC's own settings of a [`crate::Told`] model and of its update (reference: TD-MPC's
/// `cfgs/default.yaml` and `src/algorithm/tdmpc.py`; MIDL Table 9 where it overrides them).
///
/// In a config file it is a table with these keys; a missing key takes the value of
/// [`ToldConfig::paper`], an unknown key is an error. The latent ensemble's number of members,
/// `σ` and gate are [`EnsembleConfig`]'s keys (preset [`EnsembleConfig::told`]), its matching
/// the state backbone's `matching` and `matching_settings`, so that a key means one thing on
/// both backbones.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ToldConfig {
    /// Width of the latent state `z = h(s)`; positive. Paper: 50 (Table 9; 100 for humanoid),
    /// as TD-MPC's `latent_dim`.
    pub latent_dim: usize,
    /// Hidden width of the encoder `h` (`obs -> enc_dim -> latent`); positive. Paper: 256
    /// (Table 9, "MLP hidden (encoder)"), TD-MPC's `enc_dim`.
    pub enc_dim: usize,
    /// Hidden width of the dynamics members, the reward head, both Q functions and the policy
    /// (two hidden layers each); positive. Paper: 1024 (Table 9; TD-MPC's default is 512).
    pub mlp_dim: usize,
    /// Non-linearity of the encoder, dynamics, reward and policy MLPs (the Q trunk is fixed:
    /// LayerNorm + Tanh, then ELU, reference §1.1). Paper: ELU (Table 9).
    pub activation: Activation,
    /// Weight of the gate's loss (its objective, [`crate::GateObjective`], plus the logit
    /// penalty) added to the model loss; non-negative. Default 1, the shared PyTorch anchor's
    /// `GATE_COEF` (the paper gives none).
    pub gate_coef: f64,
    /// Adam's learning rate, for the model (encoder, latent members and gate, reward head, Q
    /// functions: one Adam, one clipped step) and (a second Adam) for the policy; positive.
    /// Paper: 1e-3 for finetuning (Table 9; 1e-4 for pretraining), TD-MPC's `lr` on states.
    pub lr: f64,
    /// `H`, the length of the latent rollout of an update (a batch holds `H + 1` observations
    /// per sequence); positive. Paper: 5 (Table 9, planning horizon), TD-MPC's `horizon`.
    pub horizon: usize,
    /// `γ`, the discount of the TD target; in `[0, 1]`. Paper: 0.99 (Table 9).
    pub discount: f64,
    /// `ρ`, the temporal weight `ρ^t` of every loss term; in `(0, 1]`. TD-MPC: 0.5
    /// (reference §1.5).
    pub rho: f64,
    /// `c_cons`, the consistency coefficient; non-negative. Paper: 2 (Table 9, `c2`).
    pub consistency_coef: f64,
    /// `c_rew`, the reward coefficient; non-negative. Paper: 0.5 (Table 9, `c1`).
    pub reward_coef: f64,
    /// `c_val`, the value coefficient; non-negative. Paper: 0.1 (Table 9, `c3`).
    pub value_coef: f64,
    /// `τ` of the target network's EMA `θ⁻ ← (1−τ)θ⁻ + τθ`; in `[0, 1]`. TD-MPC: 0.01.
    pub tau: f64,
    /// The target network is EMA-updated once every this many updates; positive. Paper: 2
    /// (Table 9, "θ⁻ update every 2 steps"), TD-MPC's `update_freq`.
    pub target_update_every: usize,
    /// Global gradient-norm clip of both optimiser steps; positive. TD-MPC: 10
    /// (`grad_clip_norm`).
    pub grad_clip: f64,
    /// The policy's sampling std in the TD target and the policy loss (`π(z, min_std)`), and of
    /// the planner's prior action; non-negative. TD-MPC: 0.05 (`min_std`).
    pub min_std: f64,
    /// The clip of the policy's Gaussian noise, `clamp(ε·std, ±clip)`; non-negative. TD-MPC's
    /// `TruncatedNormal`: 0.3.
    pub noise_clip: f64,
}

impl Default for ToldConfig {
    fn default() -> Self {
        Self::paper()
    }
}

impl ToldConfig {
    /// MIDL's TD-MPC settings (paper Table 9, reference §1.5): latent 50, encoder 256, MLPs
    /// 1024 with ELU, lr 1e-3, `c_rew` 0.5, `c_cons` 2, `c_val` 0.1, `ρ` 0.5, `τ` 0.01 every 2
    /// updates, clip 10, horizon 5. Its latent ensemble: [`EnsembleConfig::told`].
    pub fn paper() -> Self {
        Self {
            latent_dim: 50,
            enc_dim: 256,
            mlp_dim: 1024,
            activation: Activation::Elu,
            gate_coef: 1.0,
            lr: 1e-3,
            horizon: 5,
            discount: 0.99,
            rho: 0.5,
            consistency_coef: 2.0,
            reward_coef: 0.5,
            value_coef: 0.1,
            tau: 0.01,
            target_update_every: 2,
            grad_clip: 10.0,
            min_std: 0.05,
            noise_clip: 0.3,
        }
    }

    /// The paper's settings at sizes that train in minutes on two CPU cores: latent 32,
    /// encoder 64, MLPs 128; every coefficient as [`paper`](Self::paper). Its latent ensemble:
    /// [`EnsembleConfig::default`] (4 members, gate `[32]`, `σ = 1/√2`).
    pub fn small() -> Self {
        Self {
            latent_dim: 32,
            enc_dim: 64,
            mlp_dim: 128,
            ..Self::paper()
        }
    }

    /// Checks every value against its documented range. Keys in errors start with `told.`.
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] naming the first key that is out of range.
    pub fn validate(&self) -> Result<()> {
        for (key, v) in [
            ("latent_dim", self.latent_dim),
            ("enc_dim", self.enc_dim),
            ("mlp_dim", self.mlp_dim),
            ("horizon", self.horizon),
            ("target_update_every", self.target_update_every),
        ] {
            if v == 0 {
                return Err(invalid(&format!("told.{key}"), v, "must be positive"));
            }
        }
        let positive = |key: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(invalid(
                    &format!("told.{key}"),
                    v,
                    "must be positive and finite",
                ))
            }
        };
        positive("lr", self.lr)?;
        positive("grad_clip", self.grad_clip)?;
        for (key, v) in [
            ("gate_coef", self.gate_coef),
            ("consistency_coef", self.consistency_coef),
            ("reward_coef", self.reward_coef),
            ("value_coef", self.value_coef),
            ("min_std", self.min_std),
            ("noise_clip", self.noise_clip),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(
                    &format!("told.{key}"),
                    v,
                    "must be non-negative and finite",
                ));
            }
        }
        for (key, v) in [("discount", self.discount), ("tau", self.tau)] {
            if !(0.0..=1.0).contains(&v) {
                return Err(invalid(&format!("told.{key}"), v, "must lie in [0, 1]"));
            }
        }
        if !(self.rho > 0.0 && self.rho <= 1.0) {
            return Err(invalid("told.rho", self.rho, "must lie in (0, 1]"));
        }
        Ok(())
    }
}

impl EnsembleConfig {
    /// TOLD's latent ensemble in the paper's setting: 4 members (MIDL Table 9, "ensemble |Z| =
    /// 4"), `σ = 1/√2` (F.2's replacement of `−log q_θ` by the squared error, as
    /// [`EnsembleConfig::sigma`]'s default), and the gate of the shared PyTorch anchor
    /// (`GATE_DIM`: one hidden layer of 256, ELU; the paper gives no gate architecture). The
    /// members themselves are TD-MPC's dynamics MLPs, sized by [`ToldConfig::mlp_dim`], so
    /// [`member`](EnsembleConfig::member) keeps its default (TOLD refuses any other).
    pub fn told() -> Self {
        Self {
            num_members: 4,
            sigma: std::f64::consts::FRAC_1_SQRT_2,
            gate: GateConfig {
                hidden: vec![256],
                activation: Activation::Elu,
                layer_norm: false,
            },
            ..EnsembleConfig::default()
        }
    }
}
