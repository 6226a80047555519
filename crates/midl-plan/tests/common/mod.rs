//! A linear system with quadratic cost, its optimal controller from the discrete Riccati
//! equation (solved with faer), and a [`Rollout`] of it, shared by the test files.

#![allow(dead_code)]

use faer::linalg::solvers::Solve;
use midl_core::{Mat, MatMut, MatRef};
use midl_plan::{Mode, Planner, Result, Rollout};
use rand::RngCore;

/// `x' = A x + B u` with stage cost `x'Qx + u'Ru` (reward = −cost).
#[derive(Debug, Clone)]
pub struct Lqr {
    pub a: Mat<f64>,
    pub b: Mat<f64>,
    pub q: Mat<f64>,
    pub r: Mat<f64>,
}

impl Lqr {
    /// A 2-D double integrator (position and velocity per axis, acceleration as the action)
    /// with time step `dt`: `Q = diag(1, 1, 0.1, 0.1)`, `R = 0.1 I`.
    pub fn double_integrator(dt: f64) -> Self {
        let a = Mat::from_fn(4, 4, |i, j| {
            if i == j {
                1.0
            } else if j == i + 2 {
                dt
            } else {
                0.0
            }
        });
        let b = Mat::from_fn(4, 2, |i, j| {
            if i == j {
                0.5 * dt * dt
            } else if i == j + 2 {
                dt
            } else {
                0.0
            }
        });
        let q = Mat::from_fn(4, 4, |i, j| match (i == j, i < 2) {
            (true, true) => 1.0,
            (true, false) => 0.1,
            _ => 0.0,
        });
        let r = Mat::from_fn(2, 2, |i, j| if i == j { 0.1 } else { 0.0 });
        Lqr { a, b, q, r }
    }

    pub fn n(&self) -> usize {
        self.a.nrows()
    }

    pub fn m(&self) -> usize {
        self.b.ncols()
    }

    /// The gain of the first action of the `horizon`-step problem without terminal cost:
    /// `V_1 = Q`, `V_k = Q + Aᵀ V A − Aᵀ V B (R + Bᵀ V B)⁻¹ Bᵀ V A` from `V = V_{k−1}`, and
    /// `K_H = (R + Bᵀ V_{H−1} B)⁻¹ Bᵀ V_{H−1} A` (`K_1 = 0`): the controller that receding-horizon
    /// planning with that horizon converges to.
    pub fn receding_gain(&self, horizon: usize) -> Mat<f64> {
        let (a, b, q, r) = (&self.a, &self.b, &self.q, &self.r);
        let gain = |v: &Mat<f64>| {
            let bt_v = b.transpose() * v;
            (r + &bt_v * b).partial_piv_lu().solve(&bt_v * a)
        };
        if horizon == 1 {
            return Mat::zeros(self.m(), self.n());
        }
        let mut v = q.clone();
        for _ in 2..horizon {
            let k = gain(&v);
            v = q + a.transpose() * &v * (a - b * &k);
        }
        gain(&v)
    }

    /// The infinite-horizon solution: iterates the Riccati recursion
    /// `P ← Q + Aᵀ P A − Aᵀ P B (R + Bᵀ P B)⁻¹ Bᵀ P A` from `P = Q` until the largest change
    /// of an entry is below 1e-12, and returns `(P, K)` with the optimal policy `u = −K x`,
    /// `K = (R + Bᵀ P B)⁻¹ Bᵀ P A`, and the optimal cost-to-go `x'Px`.
    pub fn riccati(&self) -> (Mat<f64>, Mat<f64>) {
        let (a, b, q, r) = (&self.a, &self.b, &self.q, &self.r);
        let mut p = q.clone();
        for _ in 0..100_000 {
            let bt_p = b.transpose() * &p;
            let gram = r + &bt_p * b;
            let k = gram.partial_piv_lu().solve(&bt_p * a);
            let next = q + a.transpose() * &p * (a - b * &k);
            let change = (0..p.nrows())
                .flat_map(|i| (0..p.ncols()).map(move |j| (i, j)))
                .map(|(i, j)| (next[(i, j)] - p[(i, j)]).abs())
                .fold(0.0f64, f64::max);
            // Symmetrise against rounding drift.
            p = Mat::from_fn(p.nrows(), p.ncols(), |i, j| {
                0.5 * (next[(i, j)] + next[(j, i)])
            });
            if change < 1e-12 {
                let bt_p = b.transpose() * &p;
                let gram = r + &bt_p * b;
                let k = gram.partial_piv_lu().solve(&bt_p * a);
                return (p, k);
            }
        }
        panic!("the Riccati recursion did not converge");
    }

    pub fn cost(&self, x: &[f64], u: &[f64]) -> f64 {
        quad(&self.q, x) + quad(&self.r, u)
    }

    pub fn next(&self, x: &[f64], u: &[f64]) -> Vec<f64> {
        (0..self.n())
            .map(|i| {
                (0..self.n()).map(|j| self.a[(i, j)] * x[j]).sum::<f64>()
                    + (0..self.m()).map(|j| self.b[(i, j)] * u[j]).sum::<f64>()
            })
            .collect()
    }

    /// The rollout of this system in `f32`, with `x'Px` as terminal cost when `p` is given.
    pub fn rollout(&self, p: Option<&Mat<f64>>) -> LinearRollout {
        let f = |m: &Mat<f64>| Mat::from_fn(m.nrows(), m.ncols(), |i, j| m[(i, j)] as f32);
        LinearRollout {
            a: f(&self.a),
            b: f(&self.b),
            q: f(&self.q),
            r: f(&self.r),
            p: p.map(f),
            policy: None,
            calls: 0,
            rows_seen: Vec::new(),
        }
    }
}

/// `x' M x`.
pub fn quad(m: &Mat<f64>, x: &[f64]) -> f64 {
    let mut s = 0.0;
    for i in 0..x.len() {
        for j in 0..x.len() {
            s += x[i] * m[(i, j)] * x[j];
        }
    }
    s
}

/// [`Lqr`] as a batched rollout: reward `−(x'Qx + u'Ru)`, terminal value `−x'Px`.
#[derive(Debug, Clone)]
pub struct LinearRollout {
    a: Mat<f32>,
    b: Mat<f32>,
    q: Mat<f32>,
    r: Mat<f32>,
    p: Option<Mat<f32>>,
    /// The prior action `clamp(−K x, −1, 1)` when set.
    policy: Option<Mat<f32>>,
    /// Number of `step` calls so far.
    pub calls: usize,
    /// Rows of every `step` call, recorded while `record` is on (off: allocation-free).
    pub rows_seen: Vec<usize>,
}

impl LinearRollout {
    /// Adds the prior action `u = clamp(−K x, −1, 1)` (LQR's policy when `K` is its gain).
    pub fn with_policy(mut self, k: &Mat<f64>) -> Self {
        self.policy = Some(Mat::from_fn(k.nrows(), k.ncols(), |i, j| k[(i, j)] as f32));
        self
    }

    /// Starts recording the rows of every `step` call into `rows_seen`.
    pub fn record(&mut self) {
        self.rows_seen = Vec::with_capacity(1 << 16);
    }
}

fn quad_row(m: &Mat<f32>, x: MatRef<'_, f32>, i: usize) -> f32 {
    let mut s = 0.0;
    for c in 0..m.nrows() {
        for d in 0..m.ncols() {
            s += x[(i, c)] * m[(c, d)] * x[(i, d)];
        }
    }
    s
}

impl Rollout for LinearRollout {
    fn state_dim(&self) -> usize {
        self.a.nrows()
    }

    fn action_dim(&self) -> usize {
        self.b.ncols()
    }

    fn step(
        &mut self,
        states: MatRef<'_, f32>,
        actions: MatRef<'_, f32>,
        mut next: MatMut<'_, f32>,
        rewards: &mut [f32],
    ) -> Result<()> {
        self.calls += 1;
        if self.rows_seen.capacity() > self.rows_seen.len() {
            self.rows_seen.push(states.nrows());
        }
        let (n, m) = (self.a.nrows(), self.b.ncols());
        for i in 0..states.nrows() {
            rewards[i] = -(quad_row(&self.q, states, i) + quad_row(&self.r, actions, i));
            for c in 0..n {
                let mut x = 0.0;
                for d in 0..n {
                    x += self.a[(c, d)] * states[(i, d)];
                }
                for d in 0..m {
                    x += self.b[(c, d)] * actions[(i, d)];
                }
                next[(i, c)] = x;
            }
        }
        Ok(())
    }

    fn terminal_value(&mut self, states: MatRef<'_, f32>, values: &mut [f32]) -> Result<bool> {
        match &self.p {
            None => Ok(false),
            Some(p) => {
                for (i, v) in values.iter_mut().enumerate() {
                    *v = -quad_row(p, states, i);
                }
                Ok(true)
            }
        }
    }

    fn prior_action(
        &mut self,
        states: MatRef<'_, f32>,
        mut actions: MatMut<'_, f32>,
        _rng: &mut dyn RngCore,
    ) -> Result<bool> {
        let Some(k) = &self.policy else {
            return Ok(false);
        };
        for i in 0..states.nrows() {
            for r in 0..k.nrows() {
                let u: f32 = (0..k.ncols()).map(|c| -k[(r, c)] * states[(i, c)]).sum();
                actions[(i, r)] = u.clamp(-1.0, 1.0);
            }
        }
        Ok(true)
    }
}

/// Runs `steps` steps of the true system (in `f64`) from `x0` under the planner's actions,
/// starting a new episode; returns the summed stage cost and the final state.
pub fn planner_episode(
    sys: &Lqr,
    planner: &mut dyn Planner,
    model: &mut dyn Rollout,
    rng: &mut dyn RngCore,
    x0: &[f64],
    steps: usize,
) -> (f64, Vec<f64>) {
    planner.reset();
    let mut x = x0.to_vec();
    let mut cost = 0.0;
    let mut s = vec![0.0f32; sys.n()];
    let mut a = vec![0.0f32; sys.m()];
    for _ in 0..steps {
        for (s, &x) in s.iter_mut().zip(&x) {
            *s = x as f32;
        }
        planner.plan(&s, model, rng, Mode::Eval, &mut a).unwrap();
        let u: Vec<f64> = a.iter().map(|&v| f64::from(v)).collect();
        cost += sys.cost(&x, &u);
        x = sys.next(&x, &u);
    }
    (cost, x)
}

/// The same episode under `u = −K x`; also returns the largest `|u_j|` it used.
pub fn lqr_episode(sys: &Lqr, k: &Mat<f64>, x0: &[f64], steps: usize) -> (f64, Vec<f64>, f64) {
    let mut x = x0.to_vec();
    let (mut cost, mut largest) = (0.0, 0.0f64);
    for _ in 0..steps {
        let u: Vec<f64> = (0..sys.m())
            .map(|i| -(0..sys.n()).map(|j| k[(i, j)] * x[j]).sum::<f64>())
            .collect();
        largest = u.iter().fold(largest, |l, v| l.max(v.abs()));
        cost += sys.cost(&x, &u);
        x = sys.next(&x, &u);
    }
    (cost, x, largest)
}
