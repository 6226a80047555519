//! [`TransitionScores`]: what the intrinsic rewards read of real transitions `(s, a, s')`,
//! whatever backbone scored them, and the two formulas every backbone scores with (the
//! members' Gaussian log-densities, Eq. 25's terms, and their disagreement, Eq. 19).
//!
//! The state-space backbone scores on raw states; TOLD on the target encoder's latents
//! `z = h⁻(s)`, `z' = h⁻(s')`. Either way a reward sees the same four quantities, so Eq. 8 and
//! Disagreement are each written once ([`crate::reward`]).

use midl_core::dist::{gaussian_log_prob_values, mixture_log_likelihood_values};
use midl_core::{Float, Mat, MatRef};

/// Per-transition scores of a batch of `n` real transitions under `K` members and the gate.
/// Sized by the first fill; later fills of the same `n` allocate nothing.
#[derive(Clone, Debug)]
pub struct TransitionScores<T = f32> {
    /// `log q_θ(s'|s,a,z)`, each member's full Gaussian log-density: `(n, K)`.
    pub member_log_probs: Mat<T>,
    /// `log q_ψ(z|s,a)`: `(n, K)`; all zero with one member.
    pub gate_log_probs: Mat<T>,
    /// `log q_{θ,ψ}(s'|s,a) = logsumexp_z(log q_θ + log q_ψ)` (Eq. 21, 25): `n`.
    pub mixture_log_probs: Vec<T>,
    /// The members' disagreement `Dis(s,a)` (Eq. 13, 19): `n`; zero with one member.
    pub disagreement: Vec<T>,
    /// `log π(a|s,z)` of the skill policies for every skill `z ∈ Z`: `(n, K)`. No backbone
    /// fills it: the training loop does, from its skill policies, for a reward that asks
    /// ([`crate::IntrinsicReward::needs_policy_log_probs`], EUCLID's Eq. 16); `(0, 0)`
    /// otherwise.
    pub policy_log_probs: Mat<T>,
}

impl<T: Float> TransitionScores<T> {
    /// Empty buffers; the first fill sizes them.
    pub fn new() -> Self {
        Self {
            member_log_probs: Mat::new(),
            gate_log_probs: Mat::new(),
            mixture_log_probs: Vec::new(),
            disagreement: Vec::new(),
            policy_log_probs: Mat::new(),
        }
    }

    /// Rows scored.
    pub fn len(&self) -> usize {
        self.mixture_log_probs.len()
    }

    /// Whether no row is scored.
    pub fn is_empty(&self) -> bool {
        self.mixture_log_probs.is_empty()
    }

    /// Members scored, `K`.
    pub fn num_members(&self) -> usize {
        self.member_log_probs.ncols()
    }

    /// Fills every field from the members' predictions `preds` (`K` matrices `(n, d)`), the
    /// observed next states `s_next: (n, d)`, the members' `σ` and the gate's log-probabilities
    /// (already in [`gate_log_probs`](Self::gate_log_probs), `(n, K)`).
    pub fn fill(&mut self, preds: &[Mat<T>], s_next: MatRef<'_, T>, sigma: T) {
        let n = s_next.nrows();
        assert_eq!(
            (self.gate_log_probs.nrows(), self.gate_log_probs.ncols()),
            (n, preds.len()),
            "TransitionScores: gate_log_probs must be (n, K) before fill"
        );
        member_log_probs(preds, s_next, sigma, &mut self.member_log_probs);
        self.mixture_log_probs.resize(n, T::ZERO);
        mixture_log_likelihood_values(
            self.member_log_probs.as_ref(),
            self.gate_log_probs.as_ref(),
            &mut self.mixture_log_probs,
        );
        self.disagreement.resize(n, T::ZERO);
        disagreement(preds, &mut self.disagreement);
    }
}

impl<T: Float> Default for TransitionScores<T> {
    fn default() -> Self {
        Self::new()
    }
}

/// `log N(s'_i; μ_k(i), σ² I)` for every row `i` and member `k`: `preds` holds `K` matrices
/// `(n, d)`, `s_next` is `(n, d)`; `out` is resized to `(n, K)`.
pub fn member_log_probs<T: Float>(
    preds: &[Mat<T>],
    s_next: MatRef<'_, T>,
    sigma: T,
    out: &mut Mat<T>,
) {
    out.resize_with(s_next.nrows(), preds.len(), |_, _| T::ZERO);
    for (k, p) in preds.iter().enumerate() {
        gaussian_log_prob_values(p.as_ref(), s_next, sigma, out.col_as_slice_mut(k));
    }
}

/// Eq. 19 with the square restored: `Dis_i = 1/(K − 1) Σ_k ‖μ_k(i) − μ̄(i)‖²`, the unbiased
/// variance over the `K` members' predictions `preds` (each `(n, d)`), summed over the `d`
/// features; zero for a single member. `out` has `n` entries.
pub fn disagreement<T: Float>(preds: &[Mat<T>], out: &mut [T]) {
    out.fill(T::ZERO);
    let k = preds.len();
    if k < 2 {
        return;
    }
    let d = preds[0].ncols();
    let (inv_k, inv_k1) = (T::ONE / T::of(k as f64), T::ONE / T::of((k - 1) as f64));
    for j in 0..d {
        for (i, o) in out.iter_mut().enumerate() {
            let mean = preds.iter().map(|p| p[(i, j)]).sum::<T>() * inv_k;
            let ss = preds
                .iter()
                .map(|p| {
                    let e = p[(i, j)] - mean;
                    e * e
                })
                .sum::<T>();
            *o += ss * inv_k1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fill_computes_each_field_as_its_formula_says() {
        // Two members in 1-D predicting 0 and 1 for two rows with s' = 0 and 1, σ = 1, a gate
        // of 1/4 and 3/4.
        let preds = vec![Mat::<f64>::zeros(2, 1), Mat::from_fn(2, 1, |_, _| 1.0)];
        let s_next = Mat::from_fn(2, 1, |i, _| i as f64);
        let mut sc = TransitionScores::new();
        sc.gate_log_probs = Mat::from_fn(2, 2, |_, k| [0.25f64, 0.75][k].ln());
        sc.fill(&preds, s_next.as_ref(), 1.0);
        let c = -0.5 * (2.0 * std::f64::consts::PI).ln();
        for i in 0..2 {
            for k in 0..2 {
                let e = (k as f64 - i as f64).powi(2);
                assert!((sc.member_log_probs[(i, k)] - (c - 0.5 * e)).abs() < 1e-12);
            }
            let mix = (0.25 * sc.member_log_probs[(i, 0)].exp()
                + 0.75 * sc.member_log_probs[(i, 1)].exp())
            .ln();
            assert!((sc.mixture_log_probs[i] - mix).abs() < 1e-12);
            // Predictions 0 and 1: mean 1/2, squared deviations 1/4 each, over K − 1 = 1.
            assert!((sc.disagreement[i] - 0.5).abs() < 1e-12);
        }
        assert_eq!((sc.len(), sc.num_members()), (2, 2));
    }
}
