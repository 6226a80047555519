//! MPPI as TD-MPC plans (reference §1.4): CEM-style elites refit with MPPI's exponential
//! weights, policy-guided sequences, momentum on the mean, a warm start by shifting, and the
//! executed action drawn from the elites.

use midl_core::dist::sample_categorical;
use midl_core::MatRef;
use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::population::{check_common, Common, Population, Sizes};
use crate::{Error, Mode, Planner, Result, Rollout};

/// Configuration of [`Mppi`]. Every default is TD-MPC's (`tdmpc:cfgs/default.yaml`, reference
/// §1.4 and §1.5); in a config file every key is optional and an unknown key is an error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MppiConfig {
    /// Refits of the sampling distribution per plan call, at least 1. Default 6 (TD-MPC
    /// `iterations`; 12 for humanoid, 8 for dog, reference §1.5).
    pub iterations: usize,
    /// Gaussian action sequences drawn per iteration, at least 1. Default 512 (TD-MPC
    /// `num_samples`).
    pub num_samples: usize,
    /// Policy-guided sequences as a fraction of `num_samples`, in `[0, 1]`: there are
    /// `int(mixture_coef · num_samples)` of them ([`num_pi_trajs`](Self::num_pi_trajs)), on
    /// top of the Gaussian ones. Default 0.05, so 25 (TD-MPC `mixture_coef`).
    pub mixture_coef: f64,
    /// Sequences of highest value that refit the distribution, in `1..=num_samples`.
    /// Default 64 (TD-MPC `num_elites`; MIDL's Table 9 prints "elite fraction 12").
    pub num_elites: usize,
    /// Inverse temperature of the elite weights `exp(temperature · (G − max G))`, finite and
    /// non-negative (bigger is greedier, 0 weighs the elites equally). Default 0.5 (TD-MPC
    /// `temperature`).
    pub temperature: f32,
    /// Weight of the old mean in `mean ← momentum · mean + (1 − momentum) · new mean`, in
    /// `[0, 1]`. Default 0.1 (TD-MPC `momentum`).
    pub momentum: f32,
    /// Lower bound of the sampling std until the caller sets another with
    /// [`Planner::set_std_lower_bound`]; finite in `[0, max_std]`. Default 0.05 (TD-MPC
    /// `min_std`, where `std_schedule` anneals the bound from 0.5 down to it).
    pub min_std: f32,
    /// Upper bound of the sampling std, and the std every plan call starts from; finite and
    /// positive. Default 2 (TD-MPC's `std.clamp_(self.std, 2)` and its initial std of 2).
    pub max_std: f32,
    /// Planning horizon, and the most that [`Planner::set_horizon`] accepts (it sizes the
    /// buffers); at least 1. Default 5 (TD-MPC `horizon`).
    pub horizon: usize,
    /// Discount `γ` of the sequence value `Σ γ^t r_t + γ^H V`, in `(0, 1]`. Default 0.99
    /// (TD-MPC `discount`).
    pub discount: f32,
}

impl Default for MppiConfig {
    fn default() -> Self {
        MppiConfig::tdmpc()
    }
}

impl MppiConfig {
    /// TD-MPC's planner settings (`tdmpc:cfgs/default.yaml`, reference §1.4–1.5): 6
    /// iterations, 512 samples, mixture_coef 0.05 (25 policy sequences), 64 elites,
    /// temperature 0.5, momentum 0.1, std in `[0.05, 2]`, horizon 5, discount 0.99.
    pub fn tdmpc() -> Self {
        MppiConfig {
            iterations: 6,
            num_samples: 512,
            mixture_coef: 0.05,
            num_elites: 64,
            temperature: 0.5,
            momentum: 0.1,
            min_std: 0.05,
            max_std: 2.0,
            horizon: 5,
            discount: 0.99,
        }
    }

    /// Policy-guided sequences per plan call: `int(mixture_coef · num_samples)`, as TD-MPC's
    /// `num_pi_trajs` (25 with the defaults).
    pub fn num_pi_trajs(&self) -> usize {
        (self.mixture_coef * self.num_samples as f64) as usize
    }

    /// Checks every value against its documented range; the error names the key.
    pub fn validate(&self) -> Result<()> {
        check_common(&Common {
            iterations: self.iterations,
            num_samples: self.num_samples,
            mixture_coef: self.mixture_coef,
            num_elites: self.num_elites,
            momentum: self.momentum,
            min_std: self.min_std,
            max_std: self.max_std,
            horizon: self.horizon,
            discount: self.discount,
        })?;
        if !(self.temperature.is_finite() && self.temperature >= 0.0) {
            return Err(Error::config(
                "temperature",
                self.temperature,
                "must be finite and non-negative",
            ));
        }
        Ok(())
    }
}

/// TD-MPC's planner (`tdmpc:src/algorithm/tdmpc.py`, `plan` and `estimate_value`; reference
/// §1.4), over any [`Rollout`].
///
/// One [`plan`](Planner::plan) call, with `H` the current horizon:
/// 1. **Policy sequences.** When the model has a prior action ([`Rollout::prior_action`]),
///    `num_pi_trajs` sequences roll it through the model from the start state for `H` steps;
///    they are drawn once per call and take part in every iteration.
/// 2. **Initial distribution.** mean 0 and std `max_std` over `(H, action_dim)`; within an
///    episode the mean is warm-started from the previous call's final mean shifted by one step
///    (`mean[:-1] = prev_mean[1:]`, the last step 0).
/// 3. **Iterations**, `iterations` times:
///    - `num_samples` Gaussian sequences `a = clamp(mean + std · ε, −1, 1)`, plus the policy
///      sequences;
///    - the value of each, `G = Σ_{t<H} γ^t r_t + γ^H V(s_H)`, where `V` is the model's
///      [`terminal_value`](Rollout::terminal_value) (0 when it has none). As TD-MPC's
///      `nan_to_num_(0)`, a NaN value becomes 0 and ±∞ becomes ±`f32::MAX`, so a sequence
///      whose rollout diverged is scored as if it were worth nothing rather than stopping the
///      plan;
///    - the `num_elites` sequences of highest value, weighted by
///      `w_i ∝ exp(temperature · (G_i − max G))`, normalised to sum 1;
///    - new mean `m = Σ w_i a_i`, new std `sqrt(Σ w_i (a_i − m)²)` clamped to
///      `[std_lower_bound, max_std]`; `mean ← momentum · mean + (1 − momentum) · m` and
///      `std ← new std`.
/// 4. **Output.** One elite drawn with probability `w_i` (the last iteration's weights); its
///    first action is executed. In [`Mode::Train`] it gets Gaussian noise with the last
///    iteration's `std[0]`. TD-MPC leaves that noisy action unclamped and dm_control clips it
///    to the action bounds when it steps; midl's environments refuse out-of-bounds actions
///    instead, so the planner clamps it to `[−1, 1]` itself, which executes the same action.
///    The final mean is kept for the next call's warm start.
///
/// What belongs to the caller (the agent), not the planner: §1.4's step 1 (uniform random
/// actions during the first `seed_steps` of training), and the schedules of steps 2 and 5,
/// fed in through [`Planner::set_horizon`] and [`Planner::set_std_lower_bound`].
///
/// Randomness, in order per call: the policy noise (the model's), then per iteration
/// `H · action_dim` columns of `num_samples` standard normals (time-major), then one uniform
/// for the elite, then `action_dim` normals in training mode.
#[derive(Debug, Clone)]
pub struct Mppi {
    config: MppiConfig,
    pop: Population,
    /// Elite weights of the last iteration, `(num_elites)`.
    weights: Vec<f32>,
}

impl Mppi {
    /// A planner for a model with these dimensions; validates `config` and sizes every buffer
    /// for `config.horizon` steps, `num_samples + num_pi_trajs` sequences.
    ///
    /// Panics if `action_dim` is 0.
    pub fn new(config: MppiConfig, state_dim: usize, action_dim: usize) -> Result<Self> {
        config.validate()?;
        let sizes = Sizes {
            state_dim,
            action_dim,
            max_horizon: config.horizon,
            num_samples: config.num_samples,
            num_pi_trajs: config.num_pi_trajs(),
            num_elites: config.num_elites,
        };
        Ok(Mppi {
            pop: Population::new(sizes, config.min_std),
            weights: vec![0.0; config.num_elites],
            config,
        })
    }

    /// The planner's settings.
    pub fn config(&self) -> &MppiConfig {
        &self.config
    }

    /// The weights of the elites in the last iteration of the last call, best elite first.
    pub fn elite_weights(&self) -> &[f32] {
        &self.weights
    }

    /// Refits mean and std from the elites (§1.4 step 5, last three bullets).
    fn refit(&mut self) {
        let pop = &mut self.pop;
        let (h, a) = (pop.horizon, pop.sizes.action_dim);
        let best = pop.values[pop.elites[0]];
        let mut total = 0.0f32;
        for (w, &e) in self.weights.iter_mut().zip(&pop.elites) {
            *w = (self.config.temperature * (pop.values[e] - best)).exp();
            total += *w;
        }
        for w in self.weights.iter_mut() {
            *w /= total;
        }
        let momentum = self.config.momentum;
        for t in 0..h {
            for j in 0..a {
                let mut m = 0.0f32;
                for (&w, &e) in self.weights.iter().zip(&pop.elites) {
                    m += w * pop.action(e, t, j);
                }
                let mut var = 0.0f32;
                for (&w, &e) in self.weights.iter().zip(&pop.elites) {
                    let d = pop.action(e, t, j) - m;
                    var += w * d * d;
                }
                let k = t * a + j;
                pop.std[k] = var.sqrt().clamp(pop.std_lb, self.config.max_std);
                pop.mean[k] = momentum * pop.mean[k] + (1.0 - momentum) * m;
            }
        }
    }
}

impl Planner for Mppi {
    fn state_dim(&self) -> usize {
        self.pop.sizes.state_dim
    }

    fn action_dim(&self) -> usize {
        self.pop.sizes.action_dim
    }

    fn max_horizon(&self) -> usize {
        self.pop.sizes.max_horizon
    }

    fn horizon(&self) -> usize {
        self.pop.horizon
    }

    fn set_horizon(&mut self, horizon: usize) -> Result<()> {
        self.pop.set_horizon(horizon)
    }

    fn std_lower_bound(&self) -> f32 {
        self.pop.std_lb
    }

    fn set_std_lower_bound(&mut self, std_lower_bound: f32) -> Result<()> {
        self.pop.set_std_lb(std_lower_bound, self.config.max_std)
    }

    fn reset(&mut self) {
        self.pop.reset();
    }

    fn plan(
        &mut self,
        state: &[f32],
        model: &mut dyn Rollout,
        rng: &mut dyn RngCore,
        mode: Mode,
        action: &mut [f32],
    ) -> Result<()> {
        self.pop.check_shapes(state, model, action);
        self.pop.policy_rollout(state, model, rng)?;
        self.pop.warm_start(self.config.max_std);
        for _ in 0..self.config.iterations {
            self.pop.sample(rng);
            self.pop.evaluate(state, model, self.config.discount)?;
            self.pop.select_elites();
            self.refit();
        }
        let chosen = sample_categorical(rng, &self.weights);
        self.pop.first_action(self.pop.elites[chosen], action);
        self.pop.explore(mode, action, rng);
        self.pop.commit();
        Ok(())
    }

    fn mean(&self) -> MatRef<'_, f32> {
        self.pop.prev_mean()
    }

    fn std(&self) -> MatRef<'_, f32> {
        self.pop.prev_std()
    }

    fn initial_mean(&self) -> MatRef<'_, f32> {
        self.pop.prev_initial()
    }

    fn best_value(&self) -> f32 {
        self.pop.best_value()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tdmpc_defaults_are_the_reference_values() {
        let c = MppiConfig::tdmpc();
        assert_eq!(c, MppiConfig::default());
        assert_eq!(
            (c.iterations, c.num_samples, c.num_elites, c.horizon),
            (6, 512, 64, 5)
        );
        assert_eq!(c.num_pi_trajs(), 25);
        assert_eq!(
            (c.temperature, c.momentum, c.min_std, c.max_std),
            (0.5, 0.1, 0.05, 2.0)
        );
        assert_eq!(c.discount, 0.99);
        c.validate().unwrap();
    }

    #[test]
    fn the_refit_is_tdmpcs_weighted_mean_and_std_with_momentum() {
        // Four samples, two elites with values 1 and 0, temperature ln 3 / 1: weights
        // 3/4 and 1/4. Step 0 actions of the elites: 0.4 and -0.4 -> m = 0.2,
        // var = 0.75·0.2² + 0.25·0.6² = 0.12; mean 0 -> 0.9·0.2 = 0.18.
        let config = MppiConfig {
            num_samples: 4,
            num_elites: 2,
            mixture_coef: 0.0,
            horizon: 1,
            temperature: 3f32.ln(),
            min_std: 0.0,
            ..MppiConfig::tdmpc()
        };
        let mut mppi = Mppi::new(config, 1, 1).unwrap();
        let pop = &mut mppi.pop;
        pop.warm_start(2.0);
        pop.values[..4].copy_from_slice(&[-5.0, 1.0, 0.0, -7.0]);
        for (row, a) in [0.9f32, 0.4, -0.4, 0.1].into_iter().enumerate() {
            pop.set_action(row, 0, 0, a);
        }
        pop.select_elites();
        mppi.refit();
        let w = mppi.elite_weights();
        assert!(
            (w[0] - 0.75).abs() < 1e-6 && (w[1] - 0.25).abs() < 1e-6,
            "{w:?}"
        );
        assert!(
            (mppi.pop.mean[0] - 0.18).abs() < 1e-6,
            "{}",
            mppi.pop.mean[0]
        );
        assert!(
            (mppi.pop.std[0] - 0.12f32.sqrt()).abs() < 1e-6,
            "{}",
            mppi.pop.std[0]
        );
        // The std bound applies: a lower bound of 0.5 lifts it.
        mppi.pop.std_lb = 0.5;
        mppi.refit();
        assert_eq!(mppi.pop.std[0], 0.5);
    }
}
