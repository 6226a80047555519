//! Optimal-transport matching (paper G.2): the batch is transported onto the members under the
//! cost `−log q_θ(s'|s,a,z)` with uniform marginals, and each member learns from its share.

use midl_core::ot::{Sinkhorn, SinkhornConfig};
use midl_core::{Float, Mat};
use serde::{Deserialize, Serialize};

use super::{flush_tiny, Assignment, GateObjective, MatchInput, Matching};
use crate::error::invalid;
use crate::Result;

/// Settings of [`Ot`]: the Sinkhorn solve of the transport plan (midl-core's
/// [`SinkhornConfig`], with a looser default tolerance).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OtConfig {
    /// Entropic regularisation `ε`, in the units of the cost, the squared error
    /// `‖f_θz(s,a) − s'‖²`; positive and finite. Default `0.05` (midl-core's default); on the toy
    /// it leaves about 4% of a row on a member whose wind differs in one coordinate. Sinkhorn
    /// needs more iterations as `ε` shrinks relative to the spread of the costs, so scale it
    /// with the squared errors of the data at hand.
    pub epsilon: f64,
    /// The most Sinkhorn iterations per update. Default `1000` (POT's `numItermax`).
    pub max_iterations: usize,
    /// The largest acceptable marginal error (relative L1); non-negative. Default `1e-3`: every
    /// member's share of the batch is `1/|Z|` and every row's weight `1/|B|` to within 0.1%,
    /// plenty for loss weights, in a third fewer iterations than `1e-4` (measured on the toy:
    /// 21 against 34) and far fewer than midl-core's `1e-6`.
    pub tolerance: f64,
    /// Factor of ε-scaling in `(0, 1]` (`1` turns it off). Default `0.5`, midl-core's.
    pub epsilon_scaling: f64,
}

impl Default for OtConfig {
    fn default() -> Self {
        Self {
            epsilon: 0.05,
            max_iterations: 1000,
            tolerance: 1e-3,
            epsilon_scaling: 0.5,
        }
    }
}

impl OtConfig {
    /// The solver settings.
    pub fn sinkhorn(&self) -> SinkhornConfig {
        SinkhornConfig {
            epsilon: self.epsilon,
            max_iterations: self.max_iterations,
            tolerance: self.tolerance,
            epsilon_scaling: self.epsilon_scaling,
        }
    }

    /// Checks the Sinkhorn settings; `key` is the table's key (`matching_settings.ot`).
    pub fn validate(&self, key: &str) -> Result<()> {
        if !(self.epsilon.is_finite() && self.epsilon > 0.0) {
            return Err(invalid(
                &format!("{key}.epsilon"),
                self.epsilon,
                "must be positive and finite",
            ));
        }
        if self.tolerance.is_nan() || self.tolerance < 0.0 {
            return Err(invalid(
                &format!("{key}.tolerance"),
                self.tolerance,
                "must be non-negative",
            ));
        }
        if !(self.epsilon_scaling > 0.0 && self.epsilon_scaling <= 1.0) {
            return Err(invalid(
                &format!("{key}.epsilon_scaling"),
                self.epsilon_scaling,
                "must be in (0, 1]",
            ));
        }
        Ok(())
    }
}

/// Each update solves the entropic transport problem of Eq. 34/38,
/// `min_γ Σ_iz γ_iz C_iz − ε H(γ)` with `C_iz = ‖f_θz(s_i,a_i) − s'_i‖²`, which is
/// `−log q_θ(s'_i|s_i,a_i,z)` up to its constant and the factor `1/(2σ²)` (F.2's replacement;
/// the factor would only rescale `ε`, so `σ` plays no part here), over plans whose rows sum to
/// `B(s,a) = 1/n` and whose columns sum to `p(z) = 1/|Z|`, by midl-core's log-domain Sinkhorn.
/// Then:
///
/// - members: row i's shares are `p^ot(z|s_i,a_i) = γ_iz / B(s_i,a_i) = n γ_iz` (Eq. 35), with
///   `ρ_i = 1/n`, so that the state backbone's members take one step on `Σ_iz γ_iz
///   ‖f_θz(s_i,a_i) − s'_i‖²` (Eq. 38 with F.2's squared error), the plan held constant; on
///   TOLD the shares weight the rollout and the consistency term of the `H·B` latent rows;
/// - gate: Eq. 28, as in [`crate::PerSkill`] (G.2 replaces the members' objective, Eq. 9, and
///   leaves the gate's, Eq. 10, as it is).
///
/// The batch's skill labels play no part. A solve that misses the marginals is an error, and
/// the parameters are left unchanged.
#[derive(Debug)]
pub struct Ot {
    cfg: OtConfig,
    solver: Option<Sinkhorn>,
    cost: Mat<f64>,
    plan: Mat<f64>,
    row_marginal: Vec<f64>,
    col_marginal: Vec<f64>,
}

impl Ot {
    /// Optimal-transport matching with `cfg`.
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] for Sinkhorn settings out of range.
    pub fn new(cfg: &OtConfig) -> Result<Self> {
        cfg.validate("matching_settings.ot")?;
        Ok(Self {
            cfg: cfg.clone(),
            solver: None,
            cost: Mat::new(),
            plan: Mat::new(),
            row_marginal: Vec::new(),
            col_marginal: Vec::new(),
        })
    }
}

impl<T: Float> Matching<T> for Ot {
    fn name(&self) -> &'static str {
        "ot"
    }

    fn assign(&mut self, input: &MatchInput<'_, T>, out: &mut Assignment<T>) -> Result<()> {
        let (n, k) = input.shape()?;
        // A solver sized for this batch; sized once unless the batch size changes.
        if self.solver.as_ref().is_none_or(|s| s.shape() != (n, k)) {
            self.solver = Some(Sinkhorn::new(n, k, self.cfg.sinkhorn()));
            self.row_marginal = vec![1.0 / n as f64; n];
            self.col_marginal = vec![1.0 / k as f64; k];
        }
        self.cost.resize_with(n, k, |_, _| 0.0);
        for z in 0..k {
            for i in 0..n {
                self.cost[(i, z)] = input.sq_err[(i, z)].to_f64();
            }
        }
        self.plan.resize_with(n, k, |_, _| 0.0);
        let solver = self.solver.as_mut().expect("sized above");
        let stats = solver.solve(
            self.cost.as_ref(),
            &self.row_marginal,
            &self.col_marginal,
            self.plan.as_mut(),
        )?;
        out.reset(n, k);
        out.gate = GateObjective::Bound;
        // Eq. 35: p^ot(z|s,a) = γ / B(s,a).
        let inv_n = 1.0 / n as f64;
        for z in 0..k {
            for (r, &g) in out
                .responsibilities
                .col_as_slice_mut(z)
                .iter_mut()
                .zip(self.plan.col_as_slice(z))
            {
                *r = T::of(g / inv_n);
            }
        }
        flush_tiny(&mut out.responsibilities);
        out.member_weights.fill(T::of(inv_n));
        out.gate_weights.fill(T::of(inv_n));
        out.sinkhorn = Some(stats);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use midl_core::rng::Seeds;
    use proptest::prelude::*;

    use super::*;
    use crate::testing::{fill_quadrant_batch, train_on_quadrants, trainer, wind_ensemble};
    use crate::{Batch, OptimConfig};

    const SIGMA: f64 = std::f64::consts::FRAC_1_SQRT_2;

    #[test]
    fn assigns_the_members_one_to_one_to_the_winds_without_skill_labels() {
        let mut ens = wind_ensemble::<f32>(0, SIGMA);
        let mut matching = trainer(
            Ot::new(&OtConfig::default()).unwrap(),
            &OptimConfig::default(),
            &ens,
        );
        let (err, _) = train_on_quadrants(&mut matching, &mut ens, false, 256, 1500, 0);
        assert!(
            err < 0.02,
            "largest wind error {err}, winds {:?}",
            ens.learned_winds()
        );
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

        #[test]
        fn every_plan_meets_both_marginals(seed in 0u64..1000, n in 8usize..200, steps in 1usize..4) {
            let mut ens = wind_ensemble::<f32>(seed, SIGMA);
            let cfg = OtConfig::default();
            let mut matching = trainer(Ot::new(&cfg).unwrap(), &OptimConfig::default(), &ens);
            let mut batch = Batch::zeros(n, 2, 2);
            let mut rng = Seeds::new(seed).fork("data", 0);
            for _ in 0..steps {
                fill_quadrant_batch(&mut batch, false, &mut rng);
                let stats = matching.update(&mut ens, &batch).unwrap().sinkhorn.unwrap();
                prop_assert!(stats.marginal_error <= cfg.tolerance);
                // γ = r / n.
                let r = &matching.assignment().responsibilities;
                let plan = |i: usize, z: usize| r[(i, z)] as f64 / n as f64;
                let (mut rows, mut cols) = (0.0f64, 0.0f64);
                for i in 0..n {
                    let r: f64 = (0..4).map(|z| plan(i, z)).sum();
                    rows += (r - 1.0 / n as f64).abs();
                }
                for z in 0..4 {
                    let c: f64 = (0..n).map(|i| plan(i, z)).sum();
                    cols += (c - 0.25).abs();
                }
                prop_assert!((0..n).all(|i| (0..4).all(|z| plan(i, z) >= 0.0)));
                prop_assert!(rows <= cfg.tolerance + 1e-5, "row marginal off by {rows}");
                prop_assert!(cols <= cfg.tolerance + 1e-5, "column marginal off by {cols}");
            }
        }
    }
}
