//! Optimal-transport matching (paper G.2): the batch is transported onto the members under the
//! cost `−log q_θ(s'|s,a,z)` with uniform marginals, and each member learns from its share.

use midl_core::ot::{Sinkhorn, SinkhornConfig};
use midl_core::{Float, Mat, MatRef};
use serde::{Deserialize, Serialize};

use super::{Matching, MatchingStats, OptimConfig, Trainer};
use crate::error::invalid;
use crate::{Batch, Ensemble, Result};

/// Settings of [`Ot`].
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OtConfig {
    /// The Sinkhorn solve; its `epsilon` is in the units of the cost
    /// `‖f_θz(s,a) − s'‖² / (2σ²)`. Default midl-core's [`SinkhornConfig::default`]
    /// (`epsilon = 0.05`, 1000 iterations, tolerance `1e-6`).
    pub sinkhorn: SinkhornConfig,
}

impl OtConfig {
    /// Checks the Sinkhorn settings.
    pub fn validate(&self, key: &str) -> Result<()> {
        let s = &self.sinkhorn;
        if !(s.epsilon.is_finite() && s.epsilon > 0.0) {
            return Err(invalid(
                &format!("{key}.sinkhorn.epsilon"),
                s.epsilon,
                "must be positive and finite",
            ));
        }
        if s.tolerance.is_nan() || s.tolerance < 0.0 {
            return Err(invalid(
                &format!("{key}.sinkhorn.tolerance"),
                s.tolerance,
                "must be non-negative",
            ));
        }
        Ok(())
    }
}

/// Each update solves the entropic transport problem of Eq. 34/38,
/// `min_γ Σ_iz γ_iz C_iz − ε H(γ)` with `C_iz = −log q_θ(s'_i|s_i,a_i,z)` (the constant of the
/// Gaussian dropped) over plans whose rows sum to `B(s,a) = 1/|B|` and whose columns sum to
/// `p(z) = 1/|Z|`, by midl-core's log-domain Sinkhorn. Then:
///
/// - members: one step on `Σ_iz γ_iz ‖f_θz(s_i,a_i) − s'_i‖²` (Eq. 38 with F.2's squared
///   error), the plan held constant; `p^ot(z|s,a) = γ / B(s,a)` (Eq. 35) is the share of row i
///   that member z learns from;
/// - gate: Eq. 28, as in [`crate::PerSkill`] (G.2 replaces the members' objective, Eq. 9, and
///   leaves the gate's, Eq. 10, as it is).
///
/// The batch's skill labels play no part. A solve that misses the marginals is an error, and
/// the parameters are left unchanged.
#[derive(Debug)]
pub struct Ot<T: Float = f32> {
    cfg: OtConfig,
    trainer: Trainer<T>,
    solver: Option<Sinkhorn>,
    cost: Mat<T>,
    plan: Mat<T>,
    row_marginal: Vec<T>,
    col_marginal: Vec<T>,
}

impl<T: Float> Ot<T> {
    /// Optimal-transport matching for `ensemble`, with Adam as `optim` says.
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] for Sinkhorn settings out of range.
    pub fn new(ensemble: &Ensemble<T>, optim: &OptimConfig, cfg: &OtConfig) -> Result<Self> {
        cfg.validate("ot")?;
        Ok(Self {
            cfg: cfg.clone(),
            trainer: Trainer::new(ensemble, optim),
            solver: None,
            cost: Mat::new(),
            plan: Mat::new(),
            row_marginal: Vec::new(),
            col_marginal: Vec::new(),
        })
    }

    /// The transport plan `γ` of the last update: (n, K), rows summing to `1/n`, columns to
    /// `1/K` (within the Sinkhorn tolerance).
    pub fn plan(&self) -> MatRef<'_, T> {
        self.plan.as_ref()
    }
}

impl<T: Float> Matching<T> for Ot<T> {
    fn update(&mut self, ensemble: &mut Ensemble<T>, batch: &Batch<T>) -> Result<MatchingStats> {
        let f = self.trainer.forward(ensemble, batch)?;
        let log_likelihood = self.trainer.log_likelihood(&f);
        let (n, k) = (batch.len(), ensemble.num_members());

        // A solver sized for this batch; sized once unless the batch size changes.
        if self.solver.as_ref().is_none_or(|s| s.shape() != (n, k)) {
            self.solver = Some(Sinkhorn::new(n, k, self.cfg.sinkhorn));
            self.row_marginal = vec![T::of(1.0 / n as f64); n];
            self.col_marginal = vec![T::of(1.0 / k as f64); k];
        }
        let sigma = ensemble.sigma().to_f64();
        let scale = T::of(0.5 / (sigma * sigma));
        let sq = self.trainer.tape.value(f.sq_err);
        self.cost.resize_with(n, k, |_, _| T::ZERO);
        for z in 0..k {
            let (c, e) = (self.cost.col_as_slice_mut(z), sq.col_as_slice(z));
            c.iter_mut().zip(e).for_each(|(c, &e)| *c = e * scale);
        }
        self.plan.resize_with(n, k, |_, _| T::ZERO);
        let solver = self.solver.as_mut().expect("sized above");
        let stats = solver.solve(
            self.cost.as_ref(),
            &self.row_marginal,
            &self.col_marginal,
            self.plan.as_mut(),
        )?;

        self.trainer.weights.resize_with(n, k, |_, _| T::ZERO);
        self.trainer.weights.copy_from(&self.plan);
        let member_loss = self.trainer.weighted_member_loss(&f);
        let gate_loss = self.trainer.gate_bound_loss(&f);
        let (member_loss, gate_loss) = self.trainer.step(ensemble, member_loss, gate_loss)?;
        Ok(MatchingStats {
            member_loss,
            gate_loss,
            log_likelihood,
            sinkhorn: Some(stats),
        })
    }

    fn name(&self) -> &'static str {
        "ot"
    }
}
