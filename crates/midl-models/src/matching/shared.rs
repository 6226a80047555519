//! Shared matching, for UMP: every member learns from every row, whichever skill collected it,
//! on either backbone.

use midl_core::Float;
use serde::{Deserialize, Serialize};

use super::{posterior, Assignment, GateObjective, MatchInput, Matching};
use crate::Result;

/// The loss of [`Shared`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SharedLoss {
    /// Members and gate together maximise the gated mixture likelihood, Eq. 10 computed
    /// exactly by Eq. 25: `−mean_i logsumexp_z(log q_θ(s'_i|z) + log q_ψ(z|s_i,a_i))`, whose
    /// gradient the posterior-weighted losses of [`Shared`] reproduce. The default: the gated
    /// mixture that the paper gives every method in Section 4.2.
    #[default]
    Mixture,
    /// Every member on every row by its own squared error, as URLB's Disagreement trains its
    /// ensemble (no bootstrapping); the gate by Eq. 28.
    Independent,
}

/// Settings of [`Shared`].
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SharedConfig {
    /// The loss; default [`SharedLoss::Mixture`].
    pub loss: SharedLoss,
}

/// All members on all data: the matching of UMP, which has no skills to match (paper D.3). The
/// batch's skill labels play no part.
///
/// - [`SharedLoss::Mixture`]: the exact mixture likelihood through Fisher's identity. With the
///   posterior `p` of Eq. 30 held constant, `∇_θ −log q_{θ,ψ}(s'|s,a) = Σ_z p_z ∇_θ
///   ‖f_θz − s'‖² / (2σ²)` and `∇_ψ −log q_{θ,ψ} = ∇_ψ (−Σ_z p_z log q_ψ(z|s,a))`: so the shares
///   are the posterior, `ρ_i = 1/(2σ² n)` (the gradient of the state backbone's members' loss
///   is exactly that of `−mean_i log q_{θ,ψ}`), and the gate's objective is the cross-entropy
///   toward the posterior. On TOLD the consistency term weights the shares as TD-MPC does, so
///   the factor `1/(2σ²)` is part of `c_cons` there.
/// - [`SharedLoss::Independent`]: `r_iz = 1/|Z|` with `ρ_i = |Z|/n`, every member on every row
///   by its own squared error; the gate by Eq. 28. On TOLD the rollout continues from the
///   members' mean.
#[derive(Debug)]
pub struct Shared {
    cfg: SharedConfig,
}

impl Shared {
    /// Shared matching with `cfg`.
    pub fn new(cfg: &SharedConfig) -> Self {
        Self { cfg: cfg.clone() }
    }
}

impl<T: Float> Matching<T> for Shared {
    fn name(&self) -> &'static str {
        "shared"
    }

    fn assign(&mut self, input: &MatchInput<'_, T>, out: &mut Assignment<T>) -> Result<()> {
        let (n, k) = input.shape()?;
        out.reset(n, k);
        let inv_n = 1.0 / n.max(1) as f64;
        out.gate_weights.fill(T::of(inv_n));
        match self.cfg.loss {
            SharedLoss::Mixture => {
                posterior(input, &mut out.log_posterior, &mut out.responsibilities);
                let rho = inv_n / (2.0 * input.sigma * input.sigma);
                out.member_weights.fill(T::of(rho));
                out.gate = GateObjective::CrossEntropy;
            }
            SharedLoss::Independent => {
                out.responsibilities.fill(T::of(1.0 / k as f64));
                out.member_weights.fill(T::of(k as f64 * inv_n));
                out.gate = GateObjective::Bound;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use midl_core::rng::Seeds;

    use super::*;
    use crate::testing::{fill_quadrant_batch, train_on_quadrants, trainer, wind_ensemble};
    use crate::{Batch, OptimConfig};

    #[test]
    fn both_losses_raise_the_mixture_likelihood_of_a_fixed_batch() {
        for loss in [SharedLoss::Mixture, SharedLoss::Independent] {
            let mut ens = wind_ensemble::<f32>(7, std::f64::consts::FRAC_1_SQRT_2);
            let mut matching = trainer(
                Shared::new(&SharedConfig { loss }),
                &OptimConfig::default(),
                &ens,
            );
            let mut batch = Batch::zeros(128, 2, 2);
            fill_quadrant_batch(&mut batch, false, &mut Seeds::new(7).fork("data", 0));
            let first = matching.update(&mut ens, &batch).unwrap().log_likelihood;
            let mut last = first;
            for _ in 0..300 {
                last = matching.update(&mut ens, &batch).unwrap().log_likelihood;
            }
            assert!(last > first + 0.01, "{loss:?}: {first} -> {last}");
        }
    }

    #[test]
    fn the_mixture_assigns_the_members_one_to_one_to_the_winds_without_skill_labels() {
        // Unlabelled quadrants: the exact mixture likelihood's gradient separates the wind
        // members as EM does (the learning rates of EM's test, for the same reason).
        let mut ens = wind_ensemble::<f32>(0, std::f64::consts::FRAC_1_SQRT_2);
        let optim = OptimConfig {
            member_lr: 1e-2,
            gate_lr: 1e-2,
            ..OptimConfig::default()
        };
        let mut matching = trainer(Shared::new(&SharedConfig::default()), &optim, &ens);
        let (err, _) = train_on_quadrants(&mut matching, &mut ens, false, 256, 1500, 0);
        assert!(
            err < 0.02,
            "largest wind error {err}, winds {:?}",
            ens.learned_winds()
        );
    }
}
