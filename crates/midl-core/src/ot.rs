//! Entropic optimal transport: log-domain Sinkhorn for a cost matrix and two marginals.
//!
//! Given a cost `C: (n, m)`, a row marginal `a` (length `n`) and a column marginal `b` (length
//! `m`) of equal total mass, [`sinkhorn`] finds the plan `P: (n, m)` that minimises
//! `<P, C> - ε H(P)` subject to `P 1 = a` and `Pᵀ 1 = b`. It is the solver behind the paper's
//! optimal-transport dynamic matching (Appendix G.2): the plan `γ(s, a, z)` of Eq. 34 and 38
//! couples a batch of transitions (rows, marginal `B(s, a) = 1/|B|`) with the ensemble members
//! (columns, marginal `p(z) = 1/|Z|`) under the cost `-log q_θ(s'|s, a, z)`, and Eq. 35 reads the
//! reassignment off it as `p^ot(z|s, a) = γ(s, a, z) / B(s, a)`.
//!
//! The iterations run on the dual potentials `f` (rows) and `g` (columns), with the plan
//! `P_ij = exp((f_i + g_j - C_ij) / ε)`, and every sum of exponentials is a shifted logsumexp, so
//! an `ε` a thousand times smaller than the costs neither underflows nor overflows. Everything
//! inside runs in `f64` whatever the scalar `T` of the inputs: in `f32`, rounding
//! `f_i + g_j - C_ij` would put a relative error of about `6e-8 |C| / ε` on each entry of the plan,
//! too much to meet a tight tolerance at a small `ε`. Optional ε-scaling
//! ([`SinkhornConfig::epsilon_scaling`]) solves a sequence of decreasing `ε` to get there in
//! fewer iterations.
//!
//! Sinkhorn's convergence slows down as `ε` shrinks: at `ε` a thousandth of the cost spread,
//! expect thousands to tens of thousands of iterations for a `1e-6` tolerance, because the mass
//! that must leave entries the optimum leaves empty drains only at a rate proportional to that
//! mass. An `ε` of a few percent of the cost spread converges in hundreds.
//!
//! Convergence is not assumed: a solve that does not meet both marginals within the tolerance in
//! the allowed iterations is an [`Error::SinkhornNotConverged`], never a silently poor plan.
//!
//! ```
//! use midl_core::ot::{sinkhorn, SinkhornConfig};
//! use midl_core::Mat;
//!
//! // Two samples, two members: sample 0 fits member 1, sample 1 fits member 0.
//! let cost = Mat::from_fn(2, 2, |i, j| if i == j { 1.0 } else { 0.0 });
//! let uniform = [0.5, 0.5];
//! let config = SinkhornConfig { epsilon: 0.01, ..SinkhornConfig::default() };
//! let result = sinkhorn(cost.as_ref(), &uniform, &uniform, &config).unwrap();
//! assert!(result.marginal_error <= config.tolerance);
//! assert!((result.plan[(0, 1)] - 0.5f64).abs() < 1e-6);
//! ```

use faer::{Mat, MatMut, MatRef};
use serde::{Deserialize, Serialize};

use crate::{Error, Float, Result};

/// Settings of a Sinkhorn solve.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SinkhornConfig {
    /// Entropic regularisation `ε`, in the units of the cost; must be positive and finite.
    ///
    /// The plan approaches an optimal (unregularised) transport plan as `ε → 0`, and the
    /// iterations needed grow as `ε` shrinks relative to the spread of the costs. Default `0.05`,
    /// the factor that OTT-JAX applies to a statistic of the cost matrix by default; scale it
    /// with the costs (e.g. `0.05 × mean cost`) when they are far from `O(1)`.
    pub epsilon: f64,
    /// The most iterations, all ε stages together (one iteration updates `f`, then `g`), before
    /// giving up. Default `1000`, POT's default `numItermax`.
    pub max_iterations: usize,
    /// The largest acceptable [marginal error](SinkhornStats::marginal_error); must be
    /// non-negative. Default `1e-6`, well above what rounding the plan leaves in `f32` (about
    /// `6e-8`).
    pub tolerance: f64,
    /// Factor `θ` of ε-scaling, in `(0, 1]`; `1` turns it off.
    ///
    /// With `θ < 1` the solve starts at `ε₀` = the spread of the costs (`max C - min C`) and
    /// multiplies ε by `θ` until it reaches `epsilon`, solving each stage loosely (to
    /// `max(√tolerance, 1e-3)`) and starting the next from its potentials. The final plan is the same
    /// (it is the unique optimum at `epsilon`); only the iterations needed change: for small `ε`
    /// the potentials no longer have to travel the whole cost range in steps of about `ε`.
    /// Default `0.5`. Measured on random costs in `[0, 1)` with uniform marginals and a `1e-6`
    /// tolerance: on `n x n` assignment problems (`n ≤ 6`) it needs 4, 20 and 250 times fewer
    /// iterations on average at `ε` = 0.05, 0.01 and 0.001; on `256 x 4` problems (the paper's
    /// batch against four members) about as many at `ε ≥ 0.01` and half as many at `ε = 0.001`.
    pub epsilon_scaling: f64,
}

impl Default for SinkhornConfig {
    fn default() -> Self {
        Self {
            epsilon: 0.05,
            max_iterations: 1000,
            tolerance: 1e-6,
            epsilon_scaling: 0.5,
        }
    }
}

/// What a successful [`Sinkhorn::solve`] reports besides the plan.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SinkhornStats {
    /// Iterations run, all ε stages together; one iteration updates `f`, then `g`.
    pub iterations: usize,
    /// How far the returned plan is from both marginals: `max(‖P 1 - a‖₁, ‖Pᵀ 1 - b‖₁) / Σ a`.
    ///
    /// The L1 deviation relative to the total mass, so the tolerance means the same whatever the
    /// mass; for probability marginals it is twice the total-variation distance. It is measured
    /// on the plan as returned (rounded to `T`), not estimated.
    pub marginal_error: f64,
}

/// A transport plan and how it was found, from [`sinkhorn`].
#[derive(Clone, Debug)]
pub struct SinkhornResult<T> {
    /// The regularised optimal plan `γ`: (n, m), non-negative, rows summing to `a` and columns
    /// to `b` within `marginal_error`.
    pub plan: Mat<T>,
    /// Iterations run, as [`SinkhornStats::iterations`].
    pub iterations: usize,
    /// Deviation of the plan from the marginals, as [`SinkhornStats::marginal_error`].
    pub marginal_error: f64,
}

/// A Sinkhorn solver that owns its work buffers, sized once for `(rows, cols)` problems, so that
/// repeated solves allocate nothing.
///
/// ```
/// use midl_core::ot::{Sinkhorn, SinkhornConfig};
/// use midl_core::Mat;
///
/// let (batch, members) = (8, 4);
/// let mut solver = Sinkhorn::new(batch, members, SinkhornConfig::default());
/// let mut plan = Mat::<f32>::zeros(batch, members);
/// let a = vec![1.0 / batch as f32; batch];
/// let b = vec![1.0 / members as f32; members];
/// for step in 0..3 {
///     let cost = Mat::from_fn(batch, members, |i, j| ((i * 7 + j * 3 + step) % 5) as f32);
///     let stats = solver.solve(cost.as_ref(), &a, &b, plan.as_mut()).unwrap();
///     assert!(stats.marginal_error <= 1e-6);
/// }
/// ```
#[derive(Clone, Debug)]
pub struct Sinkhorn {
    config: SinkhornConfig,
    rows: usize,
    cols: usize,
    /// The cost in `f64`, column-major: entry `(i, j)` at `j * rows + i`.
    cost: Vec<f64>,
    /// Row potentials `f`, in cost units.
    f: Vec<f64>,
    /// Column potentials `g`, in cost units.
    g: Vec<f64>,
    /// The row marginal `a` in `f64`.
    a: Vec<f64>,
    /// The column marginal `b` in `f64`.
    b: Vec<f64>,
    log_a: Vec<f64>,
    log_b: Vec<f64>,
    /// Per row, `max_j (g_j - C_ij)`: the shift of the row logsumexp.
    row_max: Vec<f64>,
    /// Per row, the shifted sum `Σ_j exp((g_j - C_ij - row_max_i) / ε)`; at the end, row sums.
    row_sum: Vec<f64>,
}

impl Sinkhorn {
    /// A solver for `(rows, cols)` cost matrices.
    ///
    /// # Panics
    /// If `rows` or `cols` is zero, `epsilon` is not positive and finite, `tolerance` is negative
    /// or NaN, or `epsilon_scaling` is not in `(0, 1]`.
    #[track_caller]
    pub fn new(rows: usize, cols: usize, config: SinkhornConfig) -> Self {
        assert!(
            rows > 0 && cols > 0,
            "Sinkhorn needs a non-empty cost matrix, got {rows}x{cols}"
        );
        assert!(
            config.epsilon > 0.0 && config.epsilon.is_finite(),
            "SinkhornConfig::epsilon must be positive and finite, got {}",
            config.epsilon
        );
        assert!(
            config.tolerance >= 0.0,
            "SinkhornConfig::tolerance must be non-negative, got {}",
            config.tolerance
        );
        assert!(
            config.epsilon_scaling > 0.0 && config.epsilon_scaling <= 1.0,
            "SinkhornConfig::epsilon_scaling must be in (0, 1], got {}",
            config.epsilon_scaling
        );
        Self {
            config,
            rows,
            cols,
            cost: vec![0.0; rows * cols],
            f: vec![0.0; rows],
            g: vec![0.0; cols],
            a: vec![0.0; rows],
            b: vec![0.0; cols],
            log_a: vec![0.0; rows],
            log_b: vec![0.0; cols],
            row_max: vec![0.0; rows],
            row_sum: vec![0.0; rows],
        }
    }

    /// The settings this solver runs with.
    pub fn config(&self) -> &SinkhornConfig {
        &self.config
    }

    /// The `(rows, cols)` shape this solver was sized for.
    pub fn shape(&self) -> (usize, usize) {
        (self.rows, self.cols)
    }

    /// The dual potentials `(f, g)` of the last solve, in cost units, such that
    /// `plan_ij = exp((f_i + g_j - C_ij) / ε)`; `-∞` where a marginal entry is zero.
    pub fn potentials(&self) -> (&[f64], &[f64]) {
        (&self.f, &self.g)
    }

    /// Solves the entropic transport problem for `cost: (rows, cols)`, `a: rows`, `b: cols`,
    /// writing the plan into `plan: (rows, cols)`; allocates nothing (unless it returns an
    /// error, whose message is a `String`).
    ///
    /// Marginal entries may be zero (their rows or columns of the plan are zero), but the totals
    /// must be positive and agree: `|Σ a - Σ b| ≤ tolerance · Σ a`.
    ///
    /// # Errors
    /// - [`Error::NonFinite`] if a cost or marginal entry is infinite or NaN.
    /// - [`Error::SinkhornNotConverged`] if the plan misses the marginals by more than the
    ///   tolerance after `max_iterations`; `plan` then holds the last iterate. Also, with zero
    ///   iterations, when the marginals' totals differ by more than the tolerance, so that no
    ///   plan could meet both; the reported error is then `|Σ a - Σ b| / Σ a`.
    ///
    /// # Panics
    /// On a shape mismatch, a negative marginal entry, or a marginal with zero total.
    #[track_caller]
    pub fn solve<T: Float>(
        &mut self,
        cost: MatRef<'_, T>,
        a: &[T],
        b: &[T],
        mut plan: MatMut<'_, T>,
    ) -> Result<SinkhornStats> {
        let (n, m) = (self.rows, self.cols);
        assert_eq!(
            (cost.nrows(), cost.ncols()),
            (n, m),
            "Sinkhorn: the cost is {}x{}, the solver is sized for {n}x{m}",
            cost.nrows(),
            cost.ncols()
        );
        assert_eq!(
            a.len(),
            n,
            "Sinkhorn: the row marginal a has length {}, the cost has {n} rows",
            a.len()
        );
        assert_eq!(
            b.len(),
            m,
            "Sinkhorn: the column marginal b has length {}, the cost has {m} columns",
            b.len()
        );
        assert_eq!(
            (plan.nrows(), plan.ncols()),
            (n, m),
            "Sinkhorn: the plan is {}x{}, the cost is {n}x{m}",
            plan.nrows(),
            plan.ncols()
        );
        let SinkhornConfig {
            epsilon,
            max_iterations,
            tolerance,
            epsilon_scaling,
        } = self.config;

        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for j in 0..m {
            for i in 0..n {
                let c = cost[(i, j)].to_f64();
                if !c.is_finite() {
                    return Err(Error::NonFinite {
                        what: format!("Sinkhorn cost ({i}, {j}) = {c}"),
                    });
                }
                self.cost[j * n + i] = c;
                lo = lo.min(c);
                hi = hi.max(c);
            }
        }
        let total_a = read_marginal(a, "row marginal a", &mut self.a, &mut self.log_a)?;
        let total_b = read_marginal(b, "column marginal b", &mut self.b, &mut self.log_b)?;
        let gap = (total_a - total_b).abs() / total_a;
        if gap > tolerance {
            return Err(Error::SinkhornNotConverged {
                iterations: 0,
                marginal_error: gap,
                tolerance,
            });
        }

        self.f.fill(0.0);
        self.g.fill(0.0);
        let mut iterations = 0;
        if epsilon_scaling < 1.0 {
            let stage_tolerance = tolerance.sqrt().max(1e-3);
            let mut stage_epsilon = hi - lo;
            while stage_epsilon > epsilon && iterations < max_iterations {
                self.iterate(
                    stage_epsilon,
                    total_a,
                    stage_tolerance,
                    max_iterations,
                    &mut iterations,
                );
                stage_epsilon *= epsilon_scaling;
            }
        }
        let mut target = tolerance;
        loop {
            self.iterate(epsilon, total_a, target, max_iterations, &mut iterations);
            let marginal_error = self.write_plan(total_a, plan.as_mut());
            if marginal_error <= tolerance {
                return Ok(SinkhornStats {
                    iterations,
                    marginal_error,
                });
            }
            if iterations >= max_iterations || target == 0.0 {
                return Err(Error::SinkhornNotConverged {
                    iterations,
                    marginal_error,
                    tolerance,
                });
            }
            // Rounding the plan to T cost the margin: aim lower and go on.
            target *= 0.25;
        }
    }

    /// Runs iterations at `epsilon` until the row error (relative L1, the columns being exact
    /// after each iteration) is at most `target`, or until `*iterations` reaches `cap`.
    ///
    /// Always runs at least one iteration if the cap allows: after a change of `epsilon` the
    /// columns are not met, so the potentials must be updated before the check means anything.
    fn iterate(
        &mut self,
        epsilon: f64,
        total_a: f64,
        target: f64,
        cap: usize,
        iterations: &mut usize,
    ) {
        let n = self.rows;
        let mut first = true;
        loop {
            self.row_logsumexp(epsilon);
            // The row sums of the current plan fall out of the row logsumexp.
            if !first {
                let mut err = 0.0;
                for i in 0..n {
                    let row = ((self.f[i] + self.row_max[i]) / epsilon).exp() * self.row_sum[i];
                    err += (row - self.a[i]).abs();
                }
                if err / total_a <= target {
                    return;
                }
            }
            first = false;
            if *iterations >= cap {
                return;
            }
            // f_i = ε ln a_i - ε logsumexp_j((g_j - C_ij) / ε).
            for i in 0..n {
                self.f[i] =
                    epsilon * self.log_a[i] - self.row_max[i] - epsilon * self.row_sum[i].ln();
            }
            // g_j = ε ln b_j - ε logsumexp_i((f_i - C_ij) / ε), one contiguous column at a time.
            for (j, g) in self.g.iter_mut().enumerate() {
                let col = &self.cost[j * n..(j + 1) * n];
                let shift = self
                    .f
                    .iter()
                    .zip(col)
                    .map(|(f, c)| f - c)
                    .fold(f64::NEG_INFINITY, f64::max);
                let sum: f64 = self
                    .f
                    .iter()
                    .zip(col)
                    .map(|(f, c)| ((f - c - shift) / epsilon).exp())
                    .sum();
                *g = epsilon * self.log_b[j] - shift - epsilon * sum.ln();
            }
            *iterations += 1;
        }
    }

    /// Sets `row_max` and `row_sum` to the shift and shifted sum of
    /// `logsumexp_j((g_j - C_ij) / ε)` for every row, reading the cost column by column.
    fn row_logsumexp(&mut self, epsilon: f64) {
        let n = self.rows;
        self.row_max.fill(f64::NEG_INFINITY);
        for (j, &g) in self.g.iter().enumerate() {
            let col = &self.cost[j * n..(j + 1) * n];
            for (max, c) in self.row_max.iter_mut().zip(col) {
                *max = max.max(g - c);
            }
        }
        self.row_sum.fill(0.0);
        for (j, &g) in self.g.iter().enumerate() {
            let col = &self.cost[j * n..(j + 1) * n];
            for ((sum, max), c) in self.row_sum.iter_mut().zip(&self.row_max).zip(col) {
                *sum += ((g - c - max) / epsilon).exp();
            }
        }
    }

    /// Writes the plan of the current potentials into `plan` and returns its marginal error,
    /// measured on the values as rounded to `T`.
    fn write_plan<T: Float>(&mut self, total_a: f64, mut plan: MatMut<'_, T>) -> f64 {
        let n = self.rows;
        let epsilon = self.config.epsilon;
        self.row_sum.fill(0.0);
        let mut col_err = 0.0;
        for (j, (&g, &b)) in self.g.iter().zip(&self.b).enumerate() {
            let col = &self.cost[j * n..(j + 1) * n];
            let mut col_sum = 0.0;
            for (i, ((f, c), row_sum)) in self.f.iter().zip(col).zip(&mut self.row_sum).enumerate()
            {
                let p = T::of(((f + g - c) / epsilon).exp());
                plan[(i, j)] = p;
                let p = p.to_f64();
                *row_sum += p;
                col_sum += p;
            }
            col_err += (col_sum - b).abs();
        }
        let row_err: f64 = self
            .row_sum
            .iter()
            .zip(&self.a)
            .map(|(r, a)| (r - a).abs())
            .sum();
        row_err.max(col_err) / total_a
    }
}

/// Checks a marginal and copies it and its logarithm into `values` and `logs`; returns its total.
fn read_marginal<T: Float>(
    marginal: &[T],
    name: &str,
    values: &mut [f64],
    logs: &mut [f64],
) -> Result<f64> {
    let mut total = 0.0;
    for (k, ((&w, v), l)) in marginal
        .iter()
        .zip(values.iter_mut())
        .zip(logs.iter_mut())
        .enumerate()
    {
        let w = w.to_f64();
        if !w.is_finite() {
            return Err(Error::NonFinite {
                what: format!("Sinkhorn {name}[{k}] = {w}"),
            });
        }
        if w < 0.0 {
            return Err(Error::InvalidInput {
                what: format!("Sinkhorn {name}[{k}] = {w} is negative"),
            });
        }
        *v = w;
        *l = w.ln();
        total += w;
    }
    if total <= 0.0 {
        return Err(Error::InvalidInput {
            what: format!("Sinkhorn: the {name} has zero total mass"),
        });
    }
    Ok(total)
}

/// Solves the entropic transport problem `min <P, C> - ε H(P)` subject to `P 1 = a`, `Pᵀ 1 = b`
/// (the entropic relaxation of the paper's Eq. 38) for `cost: (n, m)`, `a: n`, `b: m`.
///
/// A one-off [`Sinkhorn`]; repeated solves of one shape should keep a [`Sinkhorn`] instead,
/// which allocates nothing after its construction.
///
/// # Errors
/// As [`Sinkhorn::solve`].
///
/// # Panics
/// As [`Sinkhorn::new`] and [`Sinkhorn::solve`].
#[track_caller]
pub fn sinkhorn<T: Float>(
    cost: MatRef<'_, T>,
    a: &[T],
    b: &[T],
    config: &SinkhornConfig,
) -> Result<SinkhornResult<T>> {
    let (n, m) = (cost.nrows(), cost.ncols());
    let mut solver = Sinkhorn::new(n, m, *config);
    let mut plan = Mat::zeros(n, m);
    let SinkhornStats {
        iterations,
        marginal_error,
    } = solver.solve(cost, a, b, plan.as_mut())?;
    Ok(SinkhornResult {
        plan,
        iterations,
        marginal_error,
    })
}
