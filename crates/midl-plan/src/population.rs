//! What MPPI and CEM share: the population of action sequences, its buffers, and the steps of
//! one plan call that do not depend on how the sampling distribution is refit (reference
//! §1.4, steps 3 to 5: policy trajectories, Gaussian samples, values, elites).
//!
//! Layouts. The actions of time step `t` are one block of `cap · action_dim` floats, viewed as
//! a column-major `(rows, action_dim)` matrix, `rows` the sequences of this call: the Gaussian
//! samples first, then the policy-guided sequences. States are column-major `(rows,
//! state_dim)` in two buffers that alternate as the rollout advances. The mean and std are
//! row-major `(horizon, action_dim)`.

use midl_core::rng::{fill_normal, standard_normal};
use midl_core::{MatMut, MatRef};
use rand::RngCore;

use crate::{Error, Mode, Result, Rollout};

/// The sizes a population is built with, all validated by the planner's config.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Sizes {
    pub state_dim: usize,
    pub action_dim: usize,
    pub max_horizon: usize,
    pub num_samples: usize,
    pub num_pi_trajs: usize,
    pub num_elites: usize,
}

/// Buffers and shared steps of a sampling planner.
#[derive(Debug, Clone)]
pub(crate) struct Population {
    pub sizes: Sizes,
    /// Horizon of the next plan call, in `1..=max_horizon`.
    pub horizon: usize,
    /// Lower bound of the sampling std for the next plan call.
    pub std_lb: f32,
    /// Sequences of the current call: `num_samples`, plus `num_pi_trajs` when the model has a
    /// policy.
    pub rows: usize,
    /// Capacity in sequences: `num_samples + num_pi_trajs`.
    cap: usize,
    /// `max_horizon` blocks of `cap · action_dim`, block `t` column-major `(rows, action_dim)`.
    actions: Vec<f32>,
    /// Two column-major `(rows, state_dim)` state buffers.
    states: [Vec<f32>; 2],
    /// Rewards of one rollout step, `(cap)`.
    rewards: Vec<f32>,
    /// Terminal values, `(cap)`.
    terminal: Vec<f32>,
    /// Value of every sequence of the last evaluation, `(cap)`.
    pub values: Vec<f32>,
    /// Scratch for the elite selection, `(cap)`.
    order: Vec<usize>,
    /// Rows of the elites, best first, `(num_elites)`.
    pub elites: Vec<usize>,
    /// Standard normal draws of one column of samples, `(num_samples)`.
    noise: Vec<f32>,
    /// Working mean and std, row-major `(max_horizon, action_dim)`.
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    /// The mean this call started from, row-major `(max_horizon, action_dim)`.
    initial: Vec<f32>,
    /// Mean, std and initial mean of the last successful call, and its horizon (0: none).
    prev_mean: Vec<f32>,
    prev_std: Vec<f32>,
    prev_initial: Vec<f32>,
    prev_horizon: usize,
    /// Best value of the last iteration of the last successful call (NaN: none).
    best_value: f32,
}

impl Population {
    pub fn new(sizes: Sizes, std_lb: f32) -> Self {
        assert!(
            sizes.action_dim > 0,
            "a planner needs at least one action dimension"
        );
        let cap = sizes.num_samples + sizes.num_pi_trajs;
        let steps = sizes.max_horizon * sizes.action_dim;
        Population {
            sizes,
            horizon: sizes.max_horizon,
            std_lb,
            rows: sizes.num_samples,
            cap,
            actions: vec![0.0; sizes.max_horizon * cap * sizes.action_dim],
            states: [
                vec![0.0; cap * sizes.state_dim],
                vec![0.0; cap * sizes.state_dim],
            ],
            rewards: vec![0.0; cap],
            terminal: vec![0.0; cap],
            values: vec![0.0; cap],
            order: vec![0; cap],
            elites: vec![0; sizes.num_elites],
            noise: vec![0.0; sizes.num_samples],
            mean: vec![0.0; steps],
            std: vec![0.0; steps],
            initial: vec![0.0; steps],
            prev_mean: vec![0.0; steps],
            prev_std: vec![0.0; steps],
            prev_initial: vec![0.0; steps],
            prev_horizon: 0,
            best_value: f32::NAN,
        }
    }

    pub fn set_horizon(&mut self, horizon: usize) -> Result<()> {
        if horizon == 0 || horizon > self.sizes.max_horizon {
            return Err(Error::config(
                "horizon",
                horizon,
                format!(
                    "must be in 1..={}, the configured horizon that sized the buffers",
                    self.sizes.max_horizon
                ),
            ));
        }
        self.horizon = horizon;
        Ok(())
    }

    pub fn set_std_lb(&mut self, std_lb: f32, max_std: f32) -> Result<()> {
        if !(std_lb.is_finite() && (0.0..=max_std).contains(&std_lb)) {
            return Err(Error::config(
                "std_lower_bound",
                std_lb,
                format!("must be finite in [0, `max_std` = {max_std}]"),
            ));
        }
        self.std_lb = std_lb;
        Ok(())
    }

    pub fn reset(&mut self) {
        self.prev_horizon = 0;
        self.best_value = f32::NAN;
    }

    /// Panics unless the call's buffers and model match the planner's sizes.
    #[track_caller]
    pub fn check_shapes(&self, state: &[f32], model: &dyn Rollout, action: &[f32]) {
        let s = &self.sizes;
        assert_eq!(
            model.state_dim(),
            s.state_dim,
            "the model's state_dim differs from the planner's"
        );
        assert_eq!(
            model.action_dim(),
            s.action_dim,
            "the model's action_dim differs from the planner's"
        );
        assert_eq!(state.len(), s.state_dim, "state has the wrong length");
        assert_eq!(action.len(), s.action_dim, "action has the wrong length");
    }

    /// Step 4 of §1.4: mean 0, or the previous mean shifted by one step
    /// (`mean[:-1] = prev_mean[1:]`, the last step 0); std = `max_std`.
    pub fn warm_start(&mut self, init_std: f32) {
        let (h, a) = (self.horizon, self.sizes.action_dim);
        self.mean[..h * a].fill(0.0);
        if self.prev_horizon > 0 {
            let shifted = h.min(self.prev_horizon) - 1;
            self.mean[..shifted * a].copy_from_slice(&self.prev_mean[a..(shifted + 1) * a]);
        }
        self.std[..h * a].fill(init_std);
        self.initial[..h * a].copy_from_slice(&self.mean[..h * a]);
    }

    /// Step 3 of §1.4: rolls the model's prior (policy) action through the model from `state`
    /// for `horizon` steps, into the rows after the Gaussian samples. Sets `rows`.
    pub fn policy_rollout(
        &mut self,
        state: &[f32],
        model: &mut dyn Rollout,
        rng: &mut dyn RngCore,
    ) -> Result<()> {
        let Sizes {
            state_dim,
            action_dim,
            num_samples,
            num_pi_trajs: n,
            ..
        } = self.sizes;
        self.rows = num_samples;
        if n == 0 {
            return Ok(());
        }
        let rows = num_samples + n;
        let block = self.cap * action_dim;
        let [cur, next] = &mut self.states;
        fill_rows(&mut cur[..n * state_dim], n, state);
        for t in 0..self.horizon {
            let (z, z_next) = if t % 2 == 0 {
                (&mut *cur, &mut *next)
            } else {
                (&mut *next, &mut *cur)
            };
            let z = MatRef::from_column_major_slice(&z[..n * state_dim], n, state_dim);
            let acts = &mut self.actions[t * block..t * block + rows * action_dim];
            let mut acts = MatMut::from_column_major_slice_mut(acts, rows, action_dim);
            let has_policy =
                model.prior_action(z, acts.as_mut().subrows_mut(num_samples, n), rng)?;
            if !has_policy {
                if t == 0 {
                    return Ok(());
                }
                return Err(Error::model(format!(
                    "prior_action gave no action at rollout step {t} after giving one at step 0"
                )));
            }
            if t + 1 < self.horizon {
                let z_next =
                    MatMut::from_column_major_slice_mut(&mut z_next[..n * state_dim], n, state_dim);
                model.step(
                    z,
                    acts.as_ref().subrows(num_samples, n),
                    z_next,
                    &mut self.rewards[..n],
                )?;
            }
        }
        self.rows = rows;
        Ok(())
    }

    /// Step 5, first bullet: `a = clamp(mean + std · N(0, 1), -1, 1)` for the Gaussian rows.
    pub fn sample(&mut self, rng: &mut dyn RngCore) {
        let (a, rows, ns) = (self.sizes.action_dim, self.rows, self.sizes.num_samples);
        let block = self.cap * a;
        let noise = &mut self.noise[..ns];
        for t in 0..self.horizon {
            let acts = &mut self.actions[t * block..t * block + rows * a];
            for j in 0..a {
                let (m, s) = (self.mean[t * a + j], self.std[t * a + j]);
                fill_normal(noise, rng);
                for (x, &e) in acts[j * rows..j * rows + ns].iter_mut().zip(noise.iter()) {
                    *x = (m + s * e).clamp(-1.0, 1.0);
                }
            }
        }
    }

    /// Step 5, second bullet: `G = Σ_{t<H} γ^t r_t + γ^H V(s_H)` for every row, with the
    /// terminal value only when the model has one, then TD-MPC's `nan_to_num`: NaN → 0,
    /// ±∞ → ±`f32::MAX`.
    pub fn evaluate(
        &mut self,
        state: &[f32],
        model: &mut dyn Rollout,
        discount: f32,
    ) -> Result<()> {
        let (sd, a, rows) = (self.sizes.state_dim, self.sizes.action_dim, self.rows);
        let block = self.cap * a;
        let values = &mut self.values[..rows];
        values.fill(0.0);
        let [cur, next] = &mut self.states;
        fill_rows(&mut cur[..rows * sd], rows, state);
        let mut weight = 1.0f32;
        for t in 0..self.horizon {
            let (z, z_next) = if t % 2 == 0 {
                (&mut *cur, &mut *next)
            } else {
                (&mut *next, &mut *cur)
            };
            let z = MatRef::from_column_major_slice(&z[..rows * sd], rows, sd);
            let z_next = MatMut::from_column_major_slice_mut(&mut z_next[..rows * sd], rows, sd);
            let acts = MatRef::from_column_major_slice(
                &self.actions[t * block..t * block + rows * a],
                rows,
                a,
            );
            let rewards = &mut self.rewards[..rows];
            model.step(z, acts, z_next, rewards)?;
            for (g, &r) in values.iter_mut().zip(rewards.iter()) {
                *g += weight * r;
            }
            weight *= discount;
        }
        let last = if self.horizon.is_multiple_of(2) {
            &*cur
        } else {
            &*next
        };
        let z = MatRef::from_column_major_slice(&last[..rows * sd], rows, sd);
        let terminal = &mut self.terminal[..rows];
        if model.terminal_value(z, terminal)? {
            for (g, &v) in values.iter_mut().zip(terminal.iter()) {
                *g += weight * v;
            }
        }
        for g in values.iter_mut() {
            *g = nan_to_num(*g);
        }
        Ok(())
    }

    /// Step 5, third bullet: the `num_elites` rows of highest value, best first (ties by row).
    pub fn select_elites(&mut self) {
        let k = self.sizes.num_elites;
        let rows = self.rows;
        let values = &self.values[..rows];
        let order = &mut self.order[..rows];
        for (i, o) in order.iter_mut().enumerate() {
            *o = i;
        }
        let by_value = |x: &usize, y: &usize| values[*y].total_cmp(&values[*x]).then(x.cmp(y));
        if k < rows {
            order.select_nth_unstable_by(k - 1, by_value);
        }
        let top = &mut order[..k];
        top.sort_unstable_by(by_value);
        self.elites.copy_from_slice(top);
    }

    /// Action `j` at step `t` of sequence `row` of the current call.
    #[inline]
    pub fn action(&self, row: usize, t: usize, j: usize) -> f32 {
        let a = self.sizes.action_dim;
        self.actions[t * self.cap * a + j * self.rows + row]
    }

    /// Sets action `j` at step `t` of sequence `row` of the current call (tests only).
    #[cfg(test)]
    pub fn set_action(&mut self, row: usize, t: usize, j: usize, value: f32) {
        let a = self.sizes.action_dim;
        self.actions[t * self.cap * a + j * self.rows + row] = value;
    }

    /// The first action of sequence `row`, into `out`.
    pub fn first_action(&self, row: usize, out: &mut [f32]) {
        for (j, x) in out.iter_mut().enumerate() {
            *x = self.action(row, 0, j);
        }
    }

    /// Step 6's training noise: `a += std[0] · N(0, 1)`, then clamped to `[-1, 1]` (see the
    /// planner docs for why midl clamps where TD-MPC leaves it to the environment).
    pub fn explore(&self, mode: Mode, action: &mut [f32], rng: &mut dyn RngCore) {
        if mode == Mode::Train {
            for (x, &s) in action.iter_mut().zip(&self.std) {
                let e: f32 = standard_normal(rng);
                *x = (*x + s * e).clamp(-1.0, 1.0);
            }
        }
    }

    /// Keeps this call's mean, std and initial mean for the next warm start and the getters.
    pub fn commit(&mut self) {
        let n = self.horizon * self.sizes.action_dim;
        self.prev_mean[..n].copy_from_slice(&self.mean[..n]);
        self.prev_std[..n].copy_from_slice(&self.std[..n]);
        self.prev_initial[..n].copy_from_slice(&self.initial[..n]);
        self.prev_horizon = self.horizon;
        self.best_value = self.values[self.elites[0]];
    }

    fn prev_view<'a>(&self, buf: &'a [f32]) -> MatRef<'a, f32> {
        let (h, a) = (self.prev_horizon, self.sizes.action_dim);
        MatRef::from_row_major_slice(&buf[..h * a], h, a)
    }

    pub fn prev_mean(&self) -> MatRef<'_, f32> {
        self.prev_view(&self.prev_mean)
    }

    pub fn prev_std(&self) -> MatRef<'_, f32> {
        self.prev_view(&self.prev_std)
    }

    pub fn prev_initial(&self) -> MatRef<'_, f32> {
        self.prev_view(&self.prev_initial)
    }

    pub fn best_value(&self) -> f32 {
        self.best_value
    }
}

/// Writes `state` into every one of `rows` rows of a column-major `(rows, state.len())` buffer.
fn fill_rows(buf: &mut [f32], rows: usize, state: &[f32]) {
    for (c, &x) in state.iter().enumerate() {
        buf[c * rows..(c + 1) * rows].fill(x);
    }
}

/// PyTorch's `nan_to_num` with its defaults: NaN → 0, +∞ → `f32::MAX`, −∞ → `f32::MIN`.
#[inline]
pub(crate) fn nan_to_num(x: f32) -> f32 {
    if x.is_nan() {
        0.0
    } else {
        x.clamp(f32::MIN, f32::MAX)
    }
}

/// The settings MPPI and CEM share, checked in one place.
pub(crate) struct Common {
    pub iterations: usize,
    pub num_samples: usize,
    pub mixture_coef: f64,
    pub num_elites: usize,
    pub momentum: f32,
    pub min_std: f32,
    pub max_std: f32,
    pub horizon: usize,
    pub discount: f32,
}

pub(crate) fn check_common(c: &Common) -> Result<()> {
    if c.iterations == 0 {
        return Err(Error::config(
            "iterations",
            c.iterations,
            "must be at least 1",
        ));
    }
    if c.num_samples == 0 {
        return Err(Error::config(
            "num_samples",
            c.num_samples,
            "must be at least 1",
        ));
    }
    if !(c.mixture_coef.is_finite() && (0.0..=1.0).contains(&c.mixture_coef)) {
        return Err(Error::config(
            "mixture_coef",
            c.mixture_coef,
            "must be in [0, 1]",
        ));
    }
    if c.num_elites == 0 || c.num_elites > c.num_samples {
        return Err(Error::config(
            "num_elites",
            c.num_elites,
            format!("must be in 1..=`num_samples` = {}", c.num_samples),
        ));
    }
    if !(c.momentum.is_finite() && (0.0..=1.0).contains(&c.momentum)) {
        return Err(Error::config("momentum", c.momentum, "must be in [0, 1]"));
    }
    if !(c.max_std.is_finite() && c.max_std > 0.0) {
        return Err(Error::config(
            "max_std",
            c.max_std,
            "must be finite and positive",
        ));
    }
    if !(c.min_std.is_finite() && (0.0..=c.max_std).contains(&c.min_std)) {
        return Err(Error::config(
            "min_std",
            c.min_std,
            format!("must be finite in [0, `max_std` = {}]", c.max_std),
        ));
    }
    if c.horizon == 0 {
        return Err(Error::config("horizon", c.horizon, "must be at least 1"));
    }
    if !(c.discount.is_finite() && c.discount > 0.0 && c.discount <= 1.0) {
        return Err(Error::config("discount", c.discount, "must be in (0, 1]"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nan_to_num_is_torchs() {
        assert_eq!(nan_to_num(f32::NAN), 0.0);
        assert_eq!(nan_to_num(f32::INFINITY), f32::MAX);
        assert_eq!(nan_to_num(f32::NEG_INFINITY), f32::MIN);
        assert_eq!(nan_to_num(-3.5), -3.5);
    }

    #[test]
    fn elites_are_the_top_values_best_first_ties_by_row() {
        let sizes = Sizes {
            state_dim: 1,
            action_dim: 1,
            max_horizon: 1,
            num_samples: 6,
            num_pi_trajs: 0,
            num_elites: 3,
        };
        let mut pop = Population::new(sizes, 0.0);
        pop.values[..6].copy_from_slice(&[0.5, 2.0, -1.0, 2.0, 1.0, 0.0]);
        pop.select_elites();
        assert_eq!(pop.elites, [1, 3, 4]);
    }
}
