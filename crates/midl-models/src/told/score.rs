//! [`TransitionScores`]: what MIDL's intrinsic rewards read of real transitions in TOLD's
//! latent space, so that pretraining (Algorithm 1) can reward a transition `(s, a, s')` by the
//! latent ensemble the same way the state-space toy rewards it by its members.
//!
//! A transition is scored on the target encoder's latents `z = h⁻(s)`, `z' = h⁻(s')`, the
//! transitions the gate and the `em` posteriors of [`Told::update`] learn from:
//!
//! - `log_likelihood[(i, k)] = log N(z'_i; d_k(z_i, a_i), σ² I)`, member `k`'s fixed-variance
//!   Gaussian over the next latent (paper Eq. 25's `q_θ(s'|s, a, z)`, `σ` the config's
//!   [`ToldConfig::sigma`](super::ToldConfig::sigma));
//! - `log_gate[(i, k)] = log q_ψ(k | z_i, a_i)` (Eq. 20; 0 with one member);
//! - `disagreement[i] = Σ_dims Var_k d_k(z_i, a_i)`, the unbiased variance over members summed
//!   over latent features (Eq. 13/19 with the square, as [`crate::DisagreementReward`]; 0 with
//!   one member).
//!
//! Eq. 8 for skill `z` is then `log_likelihood[z] − logsumexp_k(log_likelihood[k] +
//! log_gate[k]) + β · disagreement`, which the training loop assembles.

use midl_core::nn::MlpWorkspace;
use midl_core::{Mat, MatRef};

use super::{concat_into, Told};
use crate::simd::end_wide_vector_state;

/// Per-transition scores of a batch of `n` real transitions under a [`Told`]; see the
/// [module docs](self). Sized by the first call; later calls of the same `n` allocate nothing.
#[derive(Debug)]
pub struct TransitionScores {
    /// `log q_θ(z'|z, a, k)`: `(n, K)`.
    pub log_likelihood: Mat<f32>,
    /// `log q_ψ(k|z, a)`: `(n, K)`.
    pub log_gate: Mat<f32>,
    /// `Σ_dims Var_k d_k(z, a)`: `n`.
    pub disagreement: Vec<f32>,
}

impl Default for TransitionScores {
    fn default() -> Self {
        Self {
            log_likelihood: Mat::new(),
            log_gate: Mat::new(),
            disagreement: Vec::new(),
        }
    }
}

/// Buffers of [`Told::score_transitions`].
#[derive(Debug)]
pub(crate) struct ScoreWork {
    ws: MlpWorkspace<f32>,
    z: Mat<f32>,
    z_next: Mat<f32>,
    za: Mat<f32>,
    /// Each member's prediction: `K × (n, L)`.
    preds: Vec<Mat<f32>>,
}

impl Default for ScoreWork {
    fn default() -> Self {
        Self {
            ws: MlpWorkspace::default(),
            z: Mat::new(),
            z_next: Mat::new(),
            za: Mat::new(),
            preds: Vec::new(),
        }
    }
}

impl ScoreWork {
    /// Hands `exec` to the workspace.
    pub(crate) fn set_exec(&mut self, exec: midl_core::Exec) {
        self.ws.set_exec(exec);
    }
}

impl Told {
    /// Scores the real transitions `(obs_i, actions_i, next_obs_i)` (each `(n, ·)`) into
    /// `out`, as the [module docs](self) define.
    ///
    /// # Panics
    /// If a shape does not fit the model or `n` differs between the three inputs.
    #[track_caller]
    pub fn score_transitions(
        &mut self,
        obs: MatRef<'_, f32>,
        actions: MatRef<'_, f32>,
        next_obs: MatRef<'_, f32>,
        out: &mut TransitionScores,
    ) {
        let n = obs.nrows();
        assert_eq!(obs.ncols(), self.obs_dim, "Told: obs must be (n, obs_dim)");
        assert_eq!(
            (next_obs.nrows(), next_obs.ncols()),
            (n, self.obs_dim),
            "Told: next_obs must be (n, obs_dim)"
        );
        assert_eq!(
            (actions.nrows(), actions.ncols()),
            (n, self.action_dim),
            "Told: actions must be (n, action_dim)"
        );
        let (k, l) = (self.members.len(), self.cfg.latent_dim);
        let Told {
            encoder,
            members,
            gate,
            store,
            target,
            score: w,
            cfg,
            ..
        } = self;
        // h⁻ reads the target store: the encoder's ids are the same there.
        let z = encoder.forward_inference(target, obs, &mut w.ws);
        w.z.resize_with(n, l, |_, _| 0.0);
        w.z.copy_from(z);
        let z_next = encoder.forward_inference(target, next_obs, &mut w.ws);
        w.z_next.resize_with(n, l, |_, _| 0.0);
        w.z_next.copy_from(z_next);
        end_wide_vector_state();
        concat_into(w.z.as_ref(), actions, &mut w.za);

        w.preds.resize_with(k, Mat::new);
        out.log_likelihood.resize_with(n, k, |_, _| 0.0);
        let var = cfg.sigma * cfg.sigma;
        let norm = (-0.5 * l as f64 * (2.0 * std::f64::consts::PI * var).ln()) as f32;
        let inv_two_var = (0.5 / var) as f32;
        for (m, member) in members.iter().enumerate() {
            let y = member.forward_inference(store, w.za.as_ref(), &mut w.ws);
            w.preds[m].resize_with(n, l, |_, _| 0.0);
            w.preds[m].copy_from(y);
            end_wide_vector_state();
            let (pred, target_z) = (&w.preds[m], &w.z_next);
            for r in 0..n {
                let mut sq = 0.0f32;
                for d in 0..l {
                    let e = pred[(r, d)] - target_z[(r, d)];
                    sq += e * e;
                }
                out.log_likelihood[(r, m)] = norm - inv_two_var * sq;
            }
        }

        out.log_gate.resize_with(n, k, |_, _| 0.0);
        match gate {
            None => out.log_gate.fill(0.0),
            Some(gate) => {
                let logits = gate.forward_inference(store, w.za.as_ref(), &mut w.ws);
                out.log_gate.copy_from(logits);
                end_wide_vector_state();
                for r in 0..n {
                    let max = (0..k).fold(f32::NEG_INFINITY, |a, j| a.max(out.log_gate[(r, j)]));
                    let sum: f32 = (0..k).map(|j| (out.log_gate[(r, j)] - max).exp()).sum();
                    let lse = max + sum.ln();
                    for j in 0..k {
                        out.log_gate[(r, j)] -= lse;
                    }
                }
            }
        }

        out.disagreement.resize(n, 0.0);
        out.disagreement.fill(0.0);
        if k > 1 {
            let inv_k = 1.0 / k as f32;
            let inv_k1 = 1.0 / (k - 1) as f32;
            for r in 0..n {
                let mut total = 0.0f32;
                for d in 0..l {
                    let mean = w.preds.iter().map(|p| p[(r, d)]).sum::<f32>() * inv_k;
                    let ss: f32 = w
                        .preds
                        .iter()
                        .map(|p| {
                            let e = p[(r, d)] - mean;
                            e * e
                        })
                        .sum();
                    total += ss * inv_k1;
                }
                out.disagreement[r] = total;
            }
        }
    }
}
