//! [`Told::score_transitions`]: MIDL's intrinsic rewards read real transitions in TOLD's
//! latent space through the same [`TransitionScores`] as on raw states, so that pretraining
//! (Algorithm 1) rewards a transition `(s, a, s')` by the latent ensemble as the state-space toy
//! rewards it by its members.
//!
//! A transition is scored on the target encoder's latents `z = h⁻(s)`, `z' = h⁻(s')`, the
//! transitions the gate and the `em` posteriors of [`Told::update`] learn from: member `k`'s
//! fixed-variance Gaussian over the next latent `N(z'; d_k(z, a), σ² I)` (Eq. 25's
//! `q_θ(s'|s, a, z)`), the gate `q_ψ(k|z, a)` (Eq. 20; log 1 = 0 with one member), the gated
//! mixture, and the disagreement over latent features (Eq. 13/19, 0 with one member).

use midl_core::nn::MlpWorkspace;
use midl_core::{Mat, MatRef};

use super::{concat_into, Told};
use crate::simd::end_wide_vector_state;
use crate::TransitionScores;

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
            ensemble_cfg,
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
        for (m, member) in members.iter().enumerate() {
            let y = member.forward_inference(store, w.za.as_ref(), &mut w.ws);
            w.preds[m].resize_with(n, l, |_, _| 0.0);
            w.preds[m].copy_from(y);
            end_wide_vector_state();
        }
        out.gate_log_probs.resize_with(n, k, |_, _| 0.0);
        match gate {
            None => out.gate_log_probs.fill(0.0),
            Some(gate) => {
                let logits = gate.forward_inference(store, w.za.as_ref(), &mut w.ws);
                midl_core::dist::log_softmax_values(logits, &mut out.gate_log_probs);
                end_wide_vector_state();
            }
        }
        out.fill(&w.preds, w.z_next.as_ref(), ensemble_cfg.sigma as f32);
    }
}
