//! Point mass, dm_control's planar `point_mass` domain (`suite/point_mass.py`,
//! `point_mass.xml`) in pure Rust, without wind: a force-controlled mass with damping in a
//! walled square, with four goal-reaching tasks in the square's quadrants (placed the way
//! URLB's `jaco_reach_*` tasks place their targets, `rl-facts.md` §2.3) plus `reward_free`.
//!
//! # Why force control
//!
//! This is dm_control's point mass (force, damping, velocity in the state), not the toy's
//! kinematic `s' = s + a`: the kinematic version already exists as
//! [`point_mass_wind`](crate::point_mass_wind) with zero winds, and the second-order system
//! has dynamics worth learning (momentum, damping, walls) like the other native domains, while
//! dm_control's reward and constants carry over unchanged.
//!
//! # Model (constants from `point_mass.xml`)
//!
//! A mass `m = 0.3` kg on two slide joints `x`, `y`, each limited to `[−0.29, 0.29]` m with
//! damping `b = 1` N·s/m, driven through two fixed tendons (one per axis) by motors of gear
//! 0.1: the action `(u_x, u_y) ∈ [−1, 1]²` is the force `0.1 u` N. The plane is horizontal, so
//! gravity does no work. Per axis, `m ẍ = 0.1 u − b ẋ`.
//!
//! # Integration
//!
//! MuJoCo's default `Euler` integrator at the XML's `timestep="0.02"` s, one physics step per
//! environment step: implicit damping, `(m + dt b) v' = m v + dt (0.1 u + f)`, then
//! `x' = x + dt v'`, where `f` is the wall's force: MuJoCo's soft joint limit with the default
//! `solref` `(0.02, 1)` (raised to two physics steps, 0.04 s, by MuJoCo's `refsafe`) and
//! `solimp`, computed from the unconstrained acceleration at the start of the step
//! (the crate's private `limit` module). Trajectories match MuJoCo 3.17.0 on dm_control's
//! `point_mass.xml` to rounding, wall hits included (tested against recorded MuJoCo states).
//! Away from the walls, the velocity under a constant force tends to `0.1 u / b` (at most
//! 0.1 m/s, the scheme's exact fixed point); without force it decays by `m / (m + dt b)` per
//! step.
//!
//! # Observation, action, state
//!
//! Observation (4), dm_control's layout (`position`, `velocity`): `[x, y, ẋ, ẏ]`, bounds
//! `ℝ⁴` (the soft walls let the mass a little past `±0.29`); the same for every task. Action (2): the force directions, `+x` and
//! `+y`. State (4): `[x, y, ẋ, ẏ]`.
//!
//! # Tasks and rewards
//!
//! - `reach_top_left`, `reach_top_right`, `reach_bottom_left`, `reach_bottom_right`: a fixed
//!   target at `(∓o, ±o)` with `o = target_offset` (default 0.15; top is `+y`, left is `−x`).
//!   Reward (dm_control `PointMass.get_reward`): `near_target · small_control` with
//!   `near_target = tol(‖p − target‖, bounds=(0, target_size), margin=target_size)`
//!   (Gaussian at 0.1) and `small_control = (4 + mean_i tol(u_i, margin=1,
//!   value_at_margin=0, quadratic)) / 5` (that is `(4 + mean_i (1 − u_i²)) / 5`), at the state
//!   after the step and the action of the step.
//! - `reward_free`: reward 0 (pretraining).
//!
//! `reset` draws the position uniformly in the square at rest for every task (dm_control
//! `randomize_limited_and_rotational_joints`). Episodes never terminate;
//! [`PointMassConfig::make`] applies dm_control's 20 s limit (1000 steps) and an optional
//! action repeat.

use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::limit::SoftLimit;
use crate::reach::{self, Task};
use crate::sample::uniform;
use crate::tolerance::{Sigmoid, Tolerance};
use crate::{ActionRepeat, BoxSpec, Env, EnvSpec, Error, Result, StepOutcome, TimeLimit};

/// The environment's name in specs and errors.
pub const NAME: &str = "point_mass";

/// The tasks, in spec order; `reward_free` (reward 0) is the default.
pub const TASKS: [&str; 5] = reach::TASKS;

/// Physics step in seconds (`point_mass.xml`, `timestep="0.02"`).
pub const TIMESTEP: f64 = 0.02;
/// Mass in kg (geom `pointmass`, `mass=".3"`).
pub const MASS: f64 = 0.3;
/// Force per unit action in N (the motors' `gear=".1"`).
pub const GEAR: f64 = 0.1;
/// Each coordinate lies in `[−WALL, WALL]` m (the joints' `range="-.29 .29"`), up to the
/// walls' softness.
pub const WALL: f64 = 0.29;
/// The walls' `solref` `(timeconst, dampratio)`: MuJoCo's default (the XML sets none).
pub const WALL_SOLREF: (f64, f64) = (0.02, 1.0);

/// Configuration of [`PointMass`]; in a config file every key is optional and an unknown key
/// is an error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PointMassConfig {
    /// Task whose reward `step` returns, one of [`TASKS`]. Default `reward_free`.
    pub task: String,
    /// Environment steps per episode, the time limit [`make`](Self::make) applies; at least 1.
    /// Default 1000 (dm_control's `_DEFAULT_TIME_LIMIT = 20` s at 0.02 s per step).
    pub episode_length: usize,
    /// Each agent action is repeated this many environment steps, rewards summed; at least 1.
    /// Default 1 (dm_control; TD-MPC's default is 4, `rl-facts.md` §1.5).
    pub action_repeat: usize,
    /// Damping of both slide joints in N·s/m; finite and non-negative. Default 1
    /// (`point_mass.xml`, default joint class).
    pub damping: f64,
    /// The targets sit at `(±target_offset, ±target_offset)` m; in `(0, 0.29]`. Default 0.15
    /// (midl's choice: about half-way to the walls; URLB's jaco places its targets the same
    /// way at `±0.09`).
    pub target_offset: f64,
    /// Radius of the target in m, both the reward's bound and its margin; positive and
    /// finite. Default 0.015 (`point_mass.xml`, geom `target`).
    pub target_size: f64,
}

impl Default for PointMassConfig {
    fn default() -> Self {
        PointMassConfig {
            task: TASKS[0].to_owned(),
            episode_length: 1000,
            action_repeat: 1,
            damping: 1.0,
            target_offset: 0.15,
            target_size: 0.015,
        }
    }
}

impl PointMassConfig {
    /// Checks every value against its documented range; the error names the key.
    pub fn validate(&self) -> Result<()> {
        if self.episode_length == 0 {
            return Err(Error::config(
                "episode_length",
                self.episode_length,
                "must be at least 1",
            ));
        }
        if self.action_repeat == 0 {
            return Err(Error::config(
                "action_repeat",
                self.action_repeat,
                "must be at least 1",
            ));
        }
        if !(self.damping.is_finite() && self.damping >= 0.0) {
            return Err(Error::config(
                "damping",
                self.damping,
                "must be finite and non-negative",
            ));
        }
        if !(self.target_offset > 0.0 && self.target_offset <= WALL) {
            return Err(Error::config(
                "target_offset",
                self.target_offset,
                format!("must lie in (0, {WALL}], inside the walls"),
            ));
        }
        if !(self.target_size.is_finite() && self.target_size > 0.0) {
            return Err(Error::config(
                "target_size",
                self.target_size,
                "must be positive and finite",
            ));
        }
        if Task::from_name(&self.task).is_none() {
            return Err(Error::config(
                "task",
                &self.task,
                format!("must be one of {}", TASKS.join(", ")),
            ));
        }
        Ok(())
    }

    /// The environment as an agent runs it: [`PointMass`] under a [`TimeLimit`] of
    /// `episode_length` environment steps, under an [`ActionRepeat`] of `action_repeat`.
    pub fn make(&self) -> Result<ActionRepeat<TimeLimit<PointMass>>> {
        let env = PointMass::new(self.clone())?;
        Ok(ActionRepeat::new(
            TimeLimit::new(env, self.episode_length),
            self.action_repeat,
        ))
    }
}

/// The point mass without a time limit (use [`PointMassConfig::make`] for episodes); the
/// module docs give the model, the observation and the rewards.
#[derive(Debug, Clone)]
pub struct PointMass {
    config: PointMassConfig,
    spec: EnvSpec,
    task: Task,
    near_target: Tolerance,
    small_control: Tolerance,
    /// The soft walls, the same on both axes.
    wall: SoftLimit,
    /// `[x, y, ẋ, ẏ]`.
    s: [f64; 4],
    needs_reset: bool,
}

impl PointMass {
    /// A point mass with a validated config; it must be reset (or given a state) before
    /// `step`.
    pub fn new(config: PointMassConfig) -> Result<Self> {
        config.validate()?;
        let task = Task::from_name(&config.task).expect("validated task name");
        let spec = EnvSpec {
            name: NAME.to_owned(),
            observation: BoxSpec::unbounded(4),
            action: BoxSpec::symmetric(2, 1.0),
            state_dim: 4,
            time_limit: None,
            tasks: TASKS.iter().map(|t| (*t).to_owned()).collect(),
        };
        let size = config.target_size;
        Ok(PointMass {
            near_target: Tolerance::new((0.0, size), size, Sigmoid::Gaussian, 0.1)?,
            small_control: Tolerance::new((0.0, 0.0), 1.0, Sigmoid::Quadratic, 0.0)
                .expect("dm_control's constants are valid"),
            // dof_invweight0 = 1/m for a slide joint carrying the mass alone.
            wall: SoftLimit::new((-WALL, WALL), WALL_SOLREF, TIMESTEP, 1.0 / MASS),
            config,
            spec,
            task,
            s: [0.0; 4],
            needs_reset: true,
        })
    }

    /// The config this environment was built from.
    pub fn config(&self) -> &PointMassConfig {
        &self.config
    }

    /// The state `[x, y, ẋ, ẏ]` (the same as [`Env::state`]).
    pub fn physics_state(&self) -> [f64; 4] {
        self.s
    }

    /// The current task's target position in m, `None` for `reward_free`.
    pub fn target(&self) -> Option<[f64; 2]> {
        self.task.target(self.config.target_offset)
    }

    /// One implicit-damping Euler step per axis with the walls' soft limit (module docs).
    fn integrate(&self, s: [f64; 4], action: &[f64]) -> [f64; 4] {
        let dt = TIMESTEP;
        let b = self.config.damping;
        let mut n = s;
        for i in 0..2 {
            let (x, v, force) = (s[i], s[2 + i], GEAR * action[i]);
            let wall = self.wall.force(x, v, (force - b * v) / MASS, 1.0 / MASS);
            let v = (MASS * v + dt * (force + wall)) / (MASS + dt * b);
            n[i] = x + dt * v;
            n[2 + i] = v;
        }
        n
    }
}

impl Env for PointMass {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut dyn RngCore, obs: &mut [f64]) -> Result<()> {
        assert_eq!(obs.len(), 4, "point_mass: obs buffer must have length 4");
        let x = uniform(rng, -WALL, WALL);
        let y = uniform(rng, -WALL, WALL);
        self.s = [x, y, 0.0, 0.0];
        self.needs_reset = false;
        obs.copy_from_slice(&self.s);
        Ok(())
    }

    fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOutcome> {
        assert_eq!(obs.len(), 4, "point_mass: obs buffer must have length 4");
        self.spec.action.check_action(action)?;
        if self.needs_reset {
            return Err(Error::NeedsReset);
        }
        self.s = self.integrate(self.s, action);
        obs.copy_from_slice(&self.s);
        let reward = match self.target() {
            None => 0.0,
            Some(t) => {
                let near = self
                    .near_target
                    .eval((self.s[0] - t[0]).hypot(self.s[1] - t[1]));
                let control =
                    (self.small_control.eval(action[0]) + self.small_control.eval(action[1])) / 2.0;
                near * (4.0 + control) / 5.0
            }
        };
        Ok(StepOutcome {
            reward,
            terminated: false,
            truncated: false,
        })
    }

    fn state(&self, out: &mut [f64]) {
        assert_eq!(out.len(), 4, "point_mass: state buffer must have length 4");
        out.copy_from_slice(&self.s);
    }

    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        assert_eq!(state.len(), 4, "point_mass: state must have length 4");
        Error::check_finite_state(state)?;
        self.s = [state[0], state[1], state[2], state[3]];
        self.needs_reset = false;
        Ok(())
    }

    fn task(&self) -> &str {
        self.task.name()
    }

    fn set_task(&mut self, name: &str) -> Result<()> {
        self.task = Task::from_name(name).ok_or_else(|| self.spec.unknown_task(name))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::contract::check_env_contract;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn env(task: &str) -> PointMass {
        PointMass::new(PointMassConfig {
            task: task.into(),
            ..Default::default()
        })
        .unwrap()
    }

    #[test]
    fn contract_raw_and_wrapped_for_every_task() {
        check_env_contract(|| Box::new(env("reward_free")));
        for task in TASKS {
            let config = PointMassConfig {
                task: task.into(),
                ..Default::default()
            };
            check_env_contract(move || Box::new(config.make().unwrap()));
        }
        let repeated = PointMassConfig {
            task: "reach_bottom_right".into(),
            action_repeat: 4,
            episode_length: 60,
            ..Default::default()
        };
        check_env_contract(move || Box::new(repeated.make().unwrap()));
    }

    #[test]
    fn force_moves_the_mass_its_way_up_to_the_terminal_speed() {
        let mut e = env("reward_free");
        let mut obs = [0.0; 4];
        e.set_state(&[0.0, 0.0, 0.0, 0.0]).unwrap();
        e.step(&[1.0, -0.5], &mut obs).unwrap();
        // One step from rest: v = dt · 0.1 u / (m + dt b).
        let v = 0.02 * 0.1 / (0.3 + 0.02);
        assert_eq!(obs, [0.02 * v, 0.02 * (-0.5 * v), v, -0.5 * v]);
        // Under a constant force the speed tends to 0.1 u / b, which it never exceeds.
        e.set_state(&[-0.29, 0.0, 0.0, 0.0]).unwrap();
        let mut speeds = Vec::new();
        for _ in 0..100 {
            e.step(&[1.0, 0.0], &mut obs).unwrap();
            speeds.push(obs[2]);
        }
        assert!(speeds.windows(2).all(|w| w[1] > w[0] && w[1] < 0.1));
        // 0.1 (1 − 0.9375¹⁰⁰) = 0.1 − 1.6e-4.
        assert!((obs[2] - 0.1).abs() < 2e-4, "{}", obs[2]);
        assert_eq!(obs[1], 0.0);
    }

    #[test]
    fn damping_stops_a_free_mass_and_rest_stays_rest() {
        let mut e = env("reward_free");
        let mut obs = [0.0; 4];
        e.set_state(&[0.0, 0.0, 0.2, -0.1]).unwrap();
        let mut prev = 0.2f64.hypot(0.1);
        for _ in 0..100 {
            e.step(&[0.0, 0.0], &mut obs).unwrap();
            let speed = obs[2].hypot(obs[3]);
            assert!(speed < prev);
            prev = speed;
        }
        // Decay by m / (m + dt b) = 0.9375 per step; it coasts (0.3 / 1) · v₀ = 0.06 m in x.
        assert!((obs[2] - 0.2 * 0.9375f64.powi(100)).abs() < 1e-15);
        assert!((obs[0] - 0.06).abs() < 2e-4, "{}", obs[0]);
        e.set_state(&[0.1, -0.2, 0.0, 0.0]).unwrap();
        for _ in 0..50 {
            e.step(&[0.0, 0.0], &mut obs).unwrap();
        }
        assert_eq!(obs, [0.1, -0.2, 0.0, 0.0]);
    }

    #[test]
    fn walls_stop_the_mass_softly() {
        let mut e = env("reward_free");
        let mut obs = [0.0; 4];
        e.set_state(&[0.28, -0.28, 0.1, -0.1]).unwrap();
        let (mut max_x, mut min_y): (f64, f64) = (0.0, 0.0);
        for _ in 0..100 {
            e.step(&[1.0, -1.0], &mut obs).unwrap();
            max_x = max_x.max(obs[0]);
            min_y = min_y.min(obs[1]);
        }
        // Pushed into the corner it sinks in by well under a millimetre and rests there.
        assert!(max_x > WALL && max_x < WALL + 1e-3, "{max_x}");
        assert!(min_y < -WALL && min_y > -WALL - 1e-3, "{min_y}");
        assert!(obs[2].abs() < 1e-6 && obs[3].abs() < 1e-6, "{obs:?}");
        // Pushing away frees it; the walls never pull.
        for _ in 0..5 {
            e.step(&[-1.0, 1.0], &mut obs).unwrap();
        }
        assert!(obs[0] < WALL && obs[2] < 0.0 && obs[1] > -WALL && obs[3] > 0.0);
        assert!(e.set_state(&[0.0, 0.3, 0.0, 0.0]).is_ok());
    }

    #[test]
    fn rewards_by_hand() {
        let mut obs = [0.0; 4];
        for (task, target) in [
            ("reach_top_left", [-0.15, 0.15]),
            ("reach_top_right", [0.15, 0.15]),
            ("reach_bottom_left", [-0.15, -0.15]),
            ("reach_bottom_right", [0.15, -0.15]),
        ] {
            let mut e = env(task);
            assert_eq!(e.target(), Some(target));
            // On the target at rest, no control: 1.
            e.set_state(&[target[0], target[1], 0.0, 0.0]).unwrap();
            assert_eq!(e.step(&[0.0, 0.0], &mut obs).unwrap().reward, 1.0);
            // Full force on one axis: small_control = (4 + (0 + 1)/2)/5 = 0.9, while the mass
            // moves only 0.02 · 0.00625 m, inside the target.
            e.set_state(&[target[0], target[1], 0.0, 0.0]).unwrap();
            let r = e.step(&[1.0, 0.0], &mut obs).unwrap().reward;
            assert!((r - 0.9).abs() < 1e-12, "{task}: {r}");
            // Two target radii from the centre (one margin past the bound): 0.1.
            e.set_state(&[target[0], target[1] - 0.03, 0.0, 0.0])
                .unwrap();
            let r = e.step(&[0.0, 0.0], &mut obs).unwrap().reward;
            assert!((r - 0.1).abs() < 1e-12, "{task}: {r}");
            // In the opposite quadrant: ~0.
            e.set_state(&[-target[0], -target[1], 0.0, 0.0]).unwrap();
            assert!(e.step(&[0.0, 0.0], &mut obs).unwrap().reward < 1e-100);
        }
        let mut e = env("reward_free");
        assert_eq!(e.target(), None);
        e.set_state(&[0.15, 0.15, 0.0, 0.0]).unwrap();
        assert_eq!(e.step(&[0.0, 0.0], &mut obs).unwrap().reward, 0.0);
    }

    /// A PD controller on the position drives the mass onto every target from random starts:
    /// every task is solvable within an episode.
    #[test]
    fn a_pd_controller_reaches_every_target() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut obs = [0.0; 4];
        for task in &TASKS[1..] {
            let mut e = PointMassConfig {
                task: (*task).into(),
                ..Default::default()
            }
            .make()
            .unwrap();
            let target = e.inner().inner().target().unwrap();
            for _ in 0..3 {
                e.reset(&mut rng, &mut obs).unwrap();
                let mut last = 0.0;
                for _ in 0..1000 {
                    let u = [
                        (20.0 * (target[0] - obs[0]) - 2.0 * obs[2]).clamp(-1.0, 1.0),
                        (20.0 * (target[1] - obs[1]) - 2.0 * obs[3]).clamp(-1.0, 1.0),
                    ];
                    last = e.step(&u, &mut obs).unwrap().reward;
                }
                assert!(last > 0.99, "{task}: reward {last} at {obs:?}");
            }
        }
    }

    #[test]
    fn reset_covers_the_square_at_rest() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let mut e = env("reach_top_left");
        let mut obs = [0.0; 4];
        let mut quadrants = [0usize; 4];
        for _ in 0..400 {
            e.reset(&mut rng, &mut obs).unwrap();
            assert!(obs[0].abs() <= WALL && obs[1].abs() <= WALL);
            assert_eq!((obs[2], obs[3]), (0.0, 0.0));
            quadrants[usize::from(obs[0] < 0.0) + 2 * usize::from(obs[1] < 0.0)] += 1;
        }
        assert!(quadrants.iter().all(|&n| n > 60), "{quadrants:?}");
    }

    #[test]
    fn config_validation_names_the_key_and_toml_round_trips() {
        for (config, key) in [
            (
                PointMassConfig {
                    episode_length: 0,
                    ..Default::default()
                },
                "`episode_length`",
            ),
            (
                PointMassConfig {
                    action_repeat: 0,
                    ..Default::default()
                },
                "`action_repeat`",
            ),
            (
                PointMassConfig {
                    damping: -1.0,
                    ..Default::default()
                },
                "`damping`",
            ),
            (
                PointMassConfig {
                    target_offset: 0.3,
                    ..Default::default()
                },
                "`target_offset`",
            ),
            (
                PointMassConfig {
                    target_offset: 0.0,
                    ..Default::default()
                },
                "`target_offset`",
            ),
            (
                PointMassConfig {
                    target_size: 0.0,
                    ..Default::default()
                },
                "`target_size`",
            ),
            (
                PointMassConfig {
                    task: "reach_origin".into(),
                    ..Default::default()
                },
                "`task`",
            ),
        ] {
            let err = config.make().unwrap_err().to_string();
            assert!(err.contains(key), "`{err}` does not name {key}");
        }
        let err = env("reward_free")
            .set_task("reach")
            .unwrap_err()
            .to_string();
        assert!(err.contains("reward_free, reach_top_left"), "{err}");
        let text = toml::to_string(&PointMassConfig::default()).unwrap();
        assert_eq!(
            toml::from_str::<PointMassConfig>(&text).unwrap(),
            PointMassConfig::default()
        );
        assert!(toml::from_str::<PointMassConfig>("wind = 0.1")
            .unwrap_err()
            .to_string()
            .contains("wind"));
    }
}
