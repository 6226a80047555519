//! Replaying an action sequence through an environment from a seed's initial state: the
//! library side of `midl envs rollout`, for every domain of the [registry](crate::registry).
//! (The MuJoCo domains can also start from a given physics state: `mujoco::rollout`.)

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::{BoxSpec, Env, Error, Result};

/// Parses actions as CSV without a header, one action per row with one number per coordinate of
/// `action`, each within its bounds; the error ([`Error::InvalidInput`]) names the first bad
/// row (counted from 1) and column.
pub fn parse_actions_csv(text: &str, action: &BoxSpec) -> Result<Vec<Vec<f64>>> {
    let action_dim = action.dim();
    let mut actions = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let row = i + 1;
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let values: Vec<&str> = line.split(',').map(str::trim).collect();
        if values.len() != action_dim {
            return Err(Error::InvalidInput(format!(
                "row {row} of the actions has {} values, the environment takes {action_dim}",
                values.len()
            )));
        }
        let mut parsed = Vec::with_capacity(action_dim);
        for (col, v) in values.iter().enumerate() {
            let (low, high) = (action.low[col], action.high[col]);
            match v.parse::<f64>() {
                Ok(x) if x.is_finite() && low <= x && x <= high => parsed.push(x),
                _ => {
                    return Err(Error::InvalidInput(format!(
                        "row {row}, column {} of the actions is `{v}`, not a number in \
                         [{low}, {high}]",
                        col + 1
                    )))
                }
            }
        }
        actions.push(parsed);
    }
    if actions.is_empty() {
        return Err(Error::InvalidInput(
            "the actions file holds no action".into(),
        ));
    }
    Ok(actions)
}

/// What a rollout produced: per step, the reward and the observation after it.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// Observation after the reset, before the first action.
    pub initial_obs: Vec<f64>,
    /// Reward of each step.
    pub rewards: Vec<f64>,
    /// Observation after each step, (steps, obs_dim) row-major.
    pub obs: Vec<f64>,
    /// Observation coordinates per step.
    pub obs_dim: usize,
}

impl Trajectory {
    /// The CSV form: a header `step,reward,obs_0,…,obs_{n-1}`, then one row per step (step 1
    /// is the first action's outcome), numbers in Rust's shortest round-trip form.
    pub fn to_csv(&self) -> String {
        let mut out = String::from("step,reward");
        for i in 0..self.obs_dim {
            out.push_str(&format!(",obs_{i}"));
        }
        out.push('\n');
        for (t, reward) in self.rewards.iter().enumerate() {
            out.push_str(&format!("{},{reward}", t + 1));
            for v in &self.obs[t * self.obs_dim..(t + 1) * self.obs_dim] {
                out.push_str(&format!(",{v}"));
            }
            out.push('\n');
        }
        out
    }
}

/// Replays `actions` in `env` from the initial state that `seed` draws (a `ChaCha8Rng` seeded
/// with `seed`, as the contract suite does).
///
/// More actions than the episode's time limit, an action of the wrong length or an invalid
/// action is an error.
pub fn rollout(env: &mut dyn Env, seed: u64, actions: &[Vec<f64>]) -> Result<Trajectory> {
    check_length(env, actions)?;
    let mut initial_obs = vec![0.0; env.obs_dim()];
    env.reset(&mut ChaCha8Rng::seed_from_u64(seed), &mut initial_obs)?;
    replay(env, initial_obs, actions)
}

/// Refuses more actions than one episode of `env` takes.
pub(crate) fn check_length(env: &dyn Env, actions: &[Vec<f64>]) -> Result<()> {
    let limit = env.spec().time_limit.unwrap_or(usize::MAX);
    if actions.len() > limit {
        return Err(Error::InvalidInput(format!(
            "{} actions are more than the {limit} steps of a {} episode",
            actions.len(),
            env.spec().name
        )));
    }
    Ok(())
}

/// Steps `env`, just reset to `initial_obs`, through `actions`.
pub(crate) fn replay(
    env: &mut dyn Env,
    initial_obs: Vec<f64>,
    actions: &[Vec<f64>],
) -> Result<Trajectory> {
    let obs_dim = env.obs_dim();
    let mut rewards = Vec::with_capacity(actions.len());
    let mut obs = vec![0.0; actions.len() * obs_dim];
    for (t, action) in actions.iter().enumerate() {
        if action.len() != env.action_dim() {
            return Err(Error::InvalidInput(format!(
                "action {} has {} values, the environment takes {}",
                t + 1,
                action.len(),
                env.action_dim()
            )));
        }
        let out = env.step(action, &mut obs[t * obs_dim..(t + 1) * obs_dim])?;
        rewards.push(out.reward);
    }
    Ok(Trajectory {
        initial_obs,
        rewards,
        obs,
        obs_dim,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::PointMassWindConfig;

    #[test]
    fn a_rollout_is_the_environments_own_steps() {
        let config = PointMassWindConfig {
            task: "reach_origin".into(),
            episode_length: 3,
            ..PointMassWindConfig::default()
        };
        let mut env = config.make().unwrap();
        let actions =
            parse_actions_csv("0.1,-0.05\n\n0, 0\n-0.1,0.1\n", &env.spec().action).unwrap();
        assert_eq!(actions, [vec![0.1, -0.05], vec![0.0, 0.0], vec![-0.1, 0.1]]);
        let got = rollout(&mut env, 4, &actions).unwrap();
        let mut again = config.make().unwrap();
        let mut obs = [0.0; 2];
        again
            .reset(&mut ChaCha8Rng::seed_from_u64(4), &mut obs)
            .unwrap();
        assert_eq!(got.initial_obs, obs);
        for (t, a) in actions.iter().enumerate() {
            let out = again.step(a, &mut obs).unwrap();
            assert_eq!(got.rewards[t], out.reward);
            assert_eq!(&got.obs[2 * t..2 * t + 2], obs);
        }
        let csv = got.to_csv();
        assert_eq!(csv.lines().next(), Some("step,reward,obs_0,obs_1"));
        assert_eq!(csv.lines().count(), 4);
        let four = vec![vec![0.0, 0.0]; 4];
        let err = rollout(&mut env, 0, &four).unwrap_err().to_string();
        assert_eq!(
            err,
            "4 actions are more than the 3 steps of a point_mass_wind episode"
        );
    }

    #[test]
    fn bad_actions_name_the_row_and_column() {
        let spec = BoxSpec::symmetric(2, 0.1);
        for (text, expected) in [
            (
                "0,0\n0\n",
                "row 2 of the actions has 1 values, the environment takes 2",
            ),
            (
                "0,0.25\n",
                "row 1, column 2 of the actions is `0.25`, not a number in [-0.1, 0.1]",
            ),
            (
                "nan,0\n",
                "row 1, column 1 of the actions is `nan`, not a number in [-0.1, 0.1]",
            ),
            ("\n \n", "the actions file holds no action"),
        ] {
            let err = parse_actions_csv(text, &spec).unwrap_err();
            assert_eq!(err, Error::InvalidInput(expected.into()), "{text:?}");
        }
    }
}
