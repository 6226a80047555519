//! The classic cross-entropy method (Rubinstein's CEM as model-predictive control runs it):
//! the elites' plain mean and std refit the sampling distribution, and the final mean's first
//! action is executed.

use midl_core::MatRef;
use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::population::{check_common, Common, Population, Sizes};
use crate::{Mode, Planner, Result, Rollout};

/// Configuration of [`Cem`]. The sampling sizes, std bounds, horizon and discount default to
/// TD-MPC's planner (reference §1.4–1.5) so that the two planners compare at equal cost; the
/// two values classic CEM sets differently are marked. Every key is optional in a config
/// file and an unknown key is an error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CemConfig {
    /// Refits of the sampling distribution per plan call, at least 1. Default 6 (TD-MPC
    /// `iterations`).
    pub iterations: usize,
    /// Gaussian action sequences drawn per iteration, at least 1. Default 512 (TD-MPC
    /// `num_samples`).
    pub num_samples: usize,
    /// Policy-guided sequences as a fraction of `num_samples`, in `[0, 1]`, used when the
    /// model has a prior action: `int(mixture_coef · num_samples)` of them. Default 0
    /// (classic CEM samples only its Gaussian; TD-MPC's MPPI uses 0.05).
    pub mixture_coef: f64,
    /// Sequences of highest value whose mean and std refit the distribution, in
    /// `1..=num_samples`. Default 64 (TD-MPC `num_elites`).
    pub num_elites: usize,
    /// Weight of the old mean in `mean ← momentum · mean + (1 − momentum) · elite mean`, in
    /// `[0, 1]`. Default 0 (classic CEM replaces the mean; TD-MPC's MPPI uses 0.1).
    pub momentum: f32,
    /// Lower bound of the sampling std until the caller sets another with
    /// [`Planner::set_std_lower_bound`]; finite in `[0, max_std]`. Default 0.05 (TD-MPC
    /// `min_std`).
    pub min_std: f32,
    /// Upper bound of the sampling std, and the std every plan call starts from; finite and
    /// positive. Default 2 (TD-MPC's bound and initial std).
    pub max_std: f32,
    /// Planning horizon, and the most that [`Planner::set_horizon`] accepts; at least 1.
    /// Default 5 (TD-MPC `horizon`).
    pub horizon: usize,
    /// Discount `γ` of the sequence value `Σ γ^t r_t + γ^H V`, in `(0, 1]`. Default 0.99
    /// (TD-MPC `discount`).
    pub discount: f32,
}

impl Default for CemConfig {
    fn default() -> Self {
        CemConfig {
            iterations: 6,
            num_samples: 512,
            mixture_coef: 0.0,
            num_elites: 64,
            momentum: 0.0,
            min_std: 0.05,
            max_std: 2.0,
            horizon: 5,
            discount: 0.99,
        }
    }
}

impl CemConfig {
    /// Policy-guided sequences per plan call: `int(mixture_coef · num_samples)`.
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
        })
    }
}

/// The cross-entropy method over any [`Rollout`]: the same population, values, elites, warm
/// start, std bounds and NaN rule as [`crate::Mppi`] (see there), with two differences:
/// - the refit is unweighted: `m = mean of the elites`, `std = sqrt(mean (a − m)²)` (the
///   maximum-likelihood std, dividing by `num_elites`) clamped to `[std_lower_bound, max_std]`,
///   then `mean ← momentum · mean + (1 − momentum) · m`;
/// - the executed action is the first step of the final mean, plus in [`Mode::Train`]
///   Gaussian noise with the last `std[0]`, clamped to `[−1, 1]`.
///
/// Randomness, in order per call: the policy noise (the model's, when `mixture_coef > 0`),
/// per iteration `H · action_dim` columns of `num_samples` standard normals, then
/// `action_dim` normals in training mode.
#[derive(Debug, Clone)]
pub struct Cem {
    config: CemConfig,
    pop: Population,
}

impl Cem {
    /// A planner for a model with these dimensions; validates `config` and sizes every buffer
    /// for `config.horizon` steps, `num_samples + num_pi_trajs` sequences.
    ///
    /// Panics if `action_dim` is 0.
    pub fn new(config: CemConfig, state_dim: usize, action_dim: usize) -> Result<Self> {
        config.validate()?;
        let sizes = Sizes {
            state_dim,
            action_dim,
            max_horizon: config.horizon,
            num_samples: config.num_samples,
            num_pi_trajs: config.num_pi_trajs(),
            num_elites: config.num_elites,
        };
        Ok(Cem {
            pop: Population::new(sizes, config.min_std),
            config,
        })
    }

    /// The planner's settings.
    pub fn config(&self) -> &CemConfig {
        &self.config
    }

    fn refit(&mut self) {
        let pop = &mut self.pop;
        let (h, a) = (pop.horizon, pop.sizes.action_dim);
        let k = pop.elites.len() as f32;
        let momentum = self.config.momentum;
        for t in 0..h {
            for j in 0..a {
                let m = pop.elites.iter().map(|&e| pop.action(e, t, j)).sum::<f32>() / k;
                let var = pop
                    .elites
                    .iter()
                    .map(|&e| {
                        let d = pop.action(e, t, j) - m;
                        d * d
                    })
                    .sum::<f32>()
                    / k;
                let i = t * a + j;
                pop.std[i] = var.sqrt().clamp(pop.std_lb, self.config.max_std);
                pop.mean[i] = momentum * pop.mean[i] + (1.0 - momentum) * m;
            }
        }
    }
}

impl Planner for Cem {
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
        action.copy_from_slice(&self.pop.mean[..self.pop.sizes.action_dim]);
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
    fn the_refit_is_the_plain_elite_mean_and_std() {
        // Elites (values 3, 2, 1) have actions 0.3, -0.1, 0.4: mean 0.2, MLE variance
        // (0.01 + 0.09 + 0.04) / 3; the non-elite 0.9 is ignored.
        let config = CemConfig {
            num_samples: 4,
            num_elites: 3,
            horizon: 1,
            min_std: 0.0,
            ..CemConfig::default()
        };
        let mut cem = Cem::new(config, 1, 1).unwrap();
        let pop = &mut cem.pop;
        pop.warm_start(2.0);
        pop.values[..4].copy_from_slice(&[3.0, 2.0, 1.0, 0.0]);
        for (row, a) in [0.3f32, -0.1, 0.4, 0.9].into_iter().enumerate() {
            pop.set_action(row, 0, 0, a);
        }
        pop.select_elites();
        cem.refit();
        assert!((cem.pop.mean[0] - 0.2).abs() < 1e-6, "{}", cem.pop.mean[0]);
        let std = (0.14f32 / 3.0).sqrt();
        assert!((cem.pop.std[0] - std).abs() < 1e-6, "{}", cem.pop.std[0]);
    }
}
