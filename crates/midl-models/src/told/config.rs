//! [`ToldConfig`]: every size and coefficient of TD-MPC's TOLD model with MIDL's gated latent
//! ensemble, with the paper's values (`paper()`, MIDL Table 9) and a preset that trains in
//! minutes on a small CPU (`small()`).

use midl_core::nn::Activation;
use serde::{Deserialize, Serialize};

use crate::error::invalid;
use crate::{EmConfig, GateConfig, MatchingConfig, Result};

/// The settings of a [`crate::Told`] model and of its update (reference: TD-MPC's
/// `cfgs/default.yaml` and `src/algorithm/tdmpc.py`; MIDL Table 9 where it overrides them).
///
/// In a config file it is a table with these keys; a missing key takes the value of
/// [`ToldConfig::paper`], an unknown key is an error.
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
    /// `|Z|`, the latent dynamics members (one per skill); at least 1. With 1 the dynamics is
    /// TD-MPC's single `d` and there is no gate. Paper: 4 (Table 9, "ensemble |Z| = 4").
    pub num_members: usize,
    /// The gating network `q_ψ(z|z_t, a)` over `[z, a]` (used when `num_members > 1`). Paper
    /// preset: one hidden layer of 256 with ELU, the gate of the shared PyTorch anchor
    /// (`GATE_DIM`); the paper gives no gate architecture.
    pub gate: GateConfig,
    /// How the members and the gate share the latent transitions: `skill` (member z on the
    /// sequences of skill z, gate by Eq. 28) or `em` (responsibility-weighted, gate toward the
    /// posterior, Eq. 29–31). Default `skill`, what the paper's experiments use (F.2).
    pub matching: MatchingConfig,
    /// Settings of the `em` matching (which divergence the gate minimises).
    pub em: EmConfig,
    /// The fixed standard deviation `σ` of each member's Gaussian over the next latent; only
    /// the posteriors of `em` (Eq. 30) read it; positive and finite. Default `1/√2`, for which
    /// `log q_θ = −‖f − z'‖²` up to a constant (F.2), as [`crate::EnsembleConfig::sigma`].
    pub sigma: f64,
    /// Weight of the gate's loss added to the model loss; non-negative. Default 1, the shared
    /// PyTorch anchor's `GATE_COEF` (the paper gives none).
    pub gate_coef: f64,
    /// `λ` of the penalty `λ · mean Σ_z logit²` on the gate's logits; non-negative. Default
    /// `1e-4`, as [`crate::OptimConfig::gate_logit_penalty`] (not in the paper; it keeps the
    /// gate's probabilities out of `f32` subnormals).
    pub gate_logit_penalty: f64,
    /// Adam's learning rate, for the model and (a second Adam) for the policy; positive.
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
    /// 1024 with ELU, 4 members, lr 1e-3, `c_rew` 0.5, `c_cons` 2, `c_val` 0.1, `ρ` 0.5, `τ`
    /// 0.01 every 2 updates, clip 10, horizon 5; the gate of the PyTorch anchor (256).
    pub fn paper() -> Self {
        Self {
            latent_dim: 50,
            enc_dim: 256,
            mlp_dim: 1024,
            activation: Activation::Elu,
            num_members: 4,
            gate: GateConfig {
                hidden: vec![256],
                activation: Activation::Elu,
                layer_norm: false,
            },
            matching: MatchingConfig::Skill,
            em: EmConfig::default(),
            sigma: std::f64::consts::FRAC_1_SQRT_2,
            gate_coef: 1.0,
            gate_logit_penalty: 1e-4,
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
    /// encoder 64, MLPs 128, gate `[32]`; every coefficient as [`paper`](Self::paper).
    pub fn small() -> Self {
        Self {
            latent_dim: 32,
            enc_dim: 64,
            mlp_dim: 128,
            gate: GateConfig {
                hidden: vec![32],
                ..GateConfig::default()
            },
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
            ("num_members", self.num_members),
            ("horizon", self.horizon),
            ("target_update_every", self.target_update_every),
        ] {
            if v == 0 {
                return Err(invalid(&format!("told.{key}"), v, "must be positive"));
            }
        }
        if self.gate.hidden.contains(&0) {
            return Err(invalid(
                "told.gate.hidden",
                format!("{:?}", self.gate.hidden),
                "hidden widths must be positive",
            ));
        }
        if !matches!(self.matching, MatchingConfig::Skill | MatchingConfig::Em) {
            return Err(invalid(
                "told.matching",
                format!("{:?}", self.matching).to_lowercase(),
                "the latent ensemble supports `skill` and `em`",
            ));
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
        positive("sigma", self.sigma)?;
        positive("lr", self.lr)?;
        positive("grad_clip", self.grad_clip)?;
        for (key, v) in [
            ("gate_coef", self.gate_coef),
            ("gate_logit_penalty", self.gate_logit_penalty),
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
