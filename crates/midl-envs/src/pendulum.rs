//! Pendulum, dm_control's `pendulum` domain (`suite/pendulum.py`, `pendulum.xml`) in pure
//! Rust: a torque-limited pole hinged at one end; task `swingup` as dm_control defines it,
//! plus `reward_free`.
//!
//! # Model (constants from `pendulum.xml`)
//!
//! - The pole and its base geoms are massless; all the mass is a sphere of `m = 1` kg and
//!   radius 0.05 at `l = 0.5` m from the hinge. Its inertia about the hinge is
//!   `I = m l² + 2 m r²/5 = 0.251` kg·m².
//! - Hinge damping `b = 0.1` N·m·s/rad; motor gear 1, so the action `u ∈ [−1, 1]` is the
//!   torque `u` N·m about the hinge axis `+y`.
//! - Gravity `g = 9.81`; the largest gravity torque `m g l = 4.905` exceeds the largest motor
//!   torque 1, so the pole cannot be lifted directly: it must be swung up.
//!
//! # Equation of motion and integration
//!
//! With `θ` the hinge angle, zero upright (the XML's pole points up at `qpos = 0`), and the
//! bob at `(l sin θ, l cos θ)` in the `(x, z)` plane:
//!
//! ```text
//! I θ̈ = u + m g l sin θ − b θ̇
//! ```
//!
//! Integrated as MuJoCo's default `Euler` integrator does at the XML's `timestep="0.02"` s,
//! one physics step per environment step: semi-implicit Euler with implicit damping,
//! `(I + dt b) θ̇' = I θ̇ + dt (u + m g l sin θ)`, then `θ' = θ + dt θ̇'`. The energy
//! `E = ½ I θ̇² + m g l cos θ` is not conserved exactly by this symplectic scheme but
//! oscillates without drift: undamped and uncontrolled, it stays within 5% of the swing's
//! energy range `m g l (1 + cos θ₀)` over 50 s (tested; 3.7% measured from `θ₀ = 1`).
//!
//! # Observation, action, state
//!
//! Observation (3), dm_control's layout (`orientation = (xmat zz, xmat xz)`, `velocity`):
//! `[cos θ, sin θ, θ̇]`, bounds `[−1, 1]² × ℝ`. Action (1): the torque `u ∈ [−1, 1]`,
//! positive about `+y` (it increases `θ`). State (2): `[θ, θ̇]`, `θ` not wrapped.
//!
//! # Tasks and rewards
//!
//! - `swingup` (dm_control `SwingUp.get_reward`): `tol(cos θ, bounds=(cos 8°, 1))` with
//!   margin 0, that is 1 while the pole is within 8° of upright and 0 otherwise, at the state
//!   after the step.
//! - `reward_free`: reward 0 (pretraining).
//!
//! `reset` draws `θ ~ U(−π, π)` with `θ̇ = 0` for every task (dm_control
//! `initialize_episode`). Episodes never terminate; [`PendulumConfig::make`] applies
//! dm_control's 20 s limit (1000 steps) and an optional action repeat.

use std::f64::consts::PI;

use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::rigid::sphere_inertia;
use crate::sample::uniform;
use crate::tolerance::{Sigmoid, Tolerance};
use crate::{ActionRepeat, BoxSpec, Env, EnvSpec, Error, Result, StepOutcome, TimeLimit};

/// The environment's name in specs and errors.
pub const NAME: &str = "pendulum";

/// The tasks, in spec order; `reward_free` (reward 0) is the default.
pub const TASKS: [&str; 2] = ["reward_free", "swingup"];

/// Physics step in seconds (`pendulum.xml`, `timestep="0.02"`).
pub const TIMESTEP: f64 = 0.02;
/// Mass of the bob in kg (`pendulum.xml`, geom `mass`).
pub const MASS: f64 = 1.0;
/// Radius of the bob in m.
pub const BOB_RADIUS: f64 = 0.05;
/// Distance from the hinge to the bob's centre in m.
pub const LENGTH: f64 = 0.5;
/// Gravity in m/s² (MuJoCo's default).
pub const GRAVITY: f64 = 9.81;
/// dm_control's `_ANGLE_BOUND = 8` degrees: the upright cone that `swingup` rewards.
pub const ANGLE_BOUND_DEGREES: f64 = 8.0;

/// Configuration of [`Pendulum`]; in a config file every key is optional and an unknown key is
/// an error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PendulumConfig {
    /// Task whose reward `step` returns, one of [`TASKS`]. Default `reward_free`.
    pub task: String,
    /// Environment steps per episode, the time limit [`make`](Self::make) applies; at least 1.
    /// Default 1000 (dm_control's `_DEFAULT_TIME_LIMIT = 20` s at 0.02 s per step).
    pub episode_length: usize,
    /// Each agent action is repeated this many environment steps, rewards summed; at least 1.
    /// Default 1 (dm_control; TD-MPC's default is 4, `rl-facts.md` §1.5).
    pub action_repeat: usize,
    /// Hinge damping in N·m·s/rad; finite and non-negative. Default 0.1 (`pendulum.xml`).
    pub damping: f64,
}

impl Default for PendulumConfig {
    fn default() -> Self {
        PendulumConfig {
            task: TASKS[0].to_owned(),
            episode_length: 1000,
            action_repeat: 1,
            damping: 0.1,
        }
    }
}

impl PendulumConfig {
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
        if Task::from_name(&self.task).is_none() {
            return Err(Error::config(
                "task",
                &self.task,
                format!("must be one of {}", TASKS.join(", ")),
            ));
        }
        Ok(())
    }

    /// The environment as an agent runs it: [`Pendulum`] under a [`TimeLimit`] of
    /// `episode_length` environment steps, under an [`ActionRepeat`] of `action_repeat`.
    pub fn make(&self) -> Result<ActionRepeat<TimeLimit<Pendulum>>> {
        let env = Pendulum::new(self.clone())?;
        Ok(ActionRepeat::new(
            TimeLimit::new(env, self.episode_length),
            self.action_repeat,
        ))
    }
}

/// Which reward `step` returns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Task {
    RewardFree,
    Swingup,
}

impl Task {
    fn from_name(name: &str) -> Option<Self> {
        match name {
            "reward_free" => Some(Task::RewardFree),
            "swingup" => Some(Task::Swingup),
            _ => None,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Task::RewardFree => TASKS[0],
            Task::Swingup => TASKS[1],
        }
    }
}

/// The pendulum without a time limit (use [`PendulumConfig::make`] for episodes); the module
/// docs give the model, the observation and the rewards.
#[derive(Debug, Clone)]
pub struct Pendulum {
    config: PendulumConfig,
    spec: EnvSpec,
    task: Task,
    upright: Tolerance,
    /// Inertia about the hinge, `m l² + 2 m r²/5`.
    inertia: f64,
    /// `[θ, θ̇]`.
    s: [f64; 2],
    needs_reset: bool,
}

impl Pendulum {
    /// A pendulum with a validated config; it must be reset (or given a state) before `step`.
    pub fn new(config: PendulumConfig) -> Result<Self> {
        config.validate()?;
        let task = Task::from_name(&config.task).expect("validated task name");
        let spec = EnvSpec {
            name: NAME.to_owned(),
            observation: BoxSpec::new(
                vec![-1.0, -1.0, -f64::INFINITY],
                vec![1.0, 1.0, f64::INFINITY],
            ),
            action: BoxSpec::symmetric(1, 1.0),
            state_dim: 2,
            time_limit: None,
            tasks: TASKS.iter().map(|t| (*t).to_owned()).collect(),
        };
        let cos_bound = ANGLE_BOUND_DEGREES.to_radians().cos();
        Ok(Pendulum {
            config,
            spec,
            task,
            upright: Tolerance::new((cos_bound, 1.0), 0.0, Sigmoid::Gaussian, 0.1)
                .expect("dm_control's constants are valid"),
            inertia: MASS * LENGTH * LENGTH + sphere_inertia(MASS, BOB_RADIUS),
            s: [0.0, 0.0],
            needs_reset: true,
        })
    }

    /// The config this environment was built from.
    pub fn config(&self) -> &PendulumConfig {
        &self.config
    }

    /// The state `[θ, θ̇]` (the same as [`Env::state`]).
    pub fn physics_state(&self) -> [f64; 2] {
        self.s
    }

    /// Moment of inertia about the hinge, kg·m².
    pub fn inertia(&self) -> f64 {
        self.inertia
    }

    /// Mechanical energy `½ I θ̇² + m g l cos θ` in J, the hinge height as zero.
    pub fn energy(&self) -> f64 {
        let [th, thd] = self.s;
        0.5 * self.inertia * thd * thd + MASS * GRAVITY * LENGTH * th.cos()
    }

    /// One semi-implicit Euler step with implicit damping (module docs).
    fn integrate(&self, s: [f64; 2], torque: f64) -> [f64; 2] {
        let [th, thd] = s;
        let dt = TIMESTEP;
        let gravity = MASS * GRAVITY * LENGTH * th.sin();
        let thd = (self.inertia * thd + dt * (torque + gravity))
            / (self.inertia + dt * self.config.damping);
        [th + dt * thd, thd]
    }

    fn write_obs(&self, obs: &mut [f64]) {
        let [th, thd] = self.s;
        let (sin, cos) = th.sin_cos();
        obs.copy_from_slice(&[cos, sin, thd]);
    }
}

impl Env for Pendulum {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut dyn RngCore, obs: &mut [f64]) -> Result<()> {
        assert_eq!(obs.len(), 3, "pendulum: obs buffer must have length 3");
        self.s = [uniform(rng, -PI, PI), 0.0];
        self.needs_reset = false;
        self.write_obs(obs);
        Ok(())
    }

    fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOutcome> {
        assert_eq!(obs.len(), 3, "pendulum: obs buffer must have length 3");
        self.spec.action.check_action(action)?;
        if self.needs_reset {
            return Err(Error::NeedsReset);
        }
        self.s = self.integrate(self.s, action[0]);
        self.write_obs(obs);
        let reward = match self.task {
            Task::RewardFree => 0.0,
            Task::Swingup => self.upright.eval(obs[0]),
        };
        Ok(StepOutcome {
            reward,
            terminated: false,
            truncated: false,
        })
    }

    fn state(&self, out: &mut [f64]) {
        assert_eq!(out.len(), 2, "pendulum: state buffer must have length 2");
        out.copy_from_slice(&self.s);
    }

    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        assert_eq!(state.len(), 2, "pendulum: state must have length 2");
        Error::check_finite_state(state)?;
        self.s = [state[0], state[1]];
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

    fn env(task: &str) -> Pendulum {
        Pendulum::new(PendulumConfig {
            task: task.into(),
            ..Default::default()
        })
        .unwrap()
    }

    #[test]
    fn contract_raw_and_wrapped_for_every_task() {
        check_env_contract(|| Box::new(env("reward_free")));
        for task in TASKS {
            let config = PendulumConfig {
                task: task.into(),
                ..Default::default()
            };
            check_env_contract(move || Box::new(config.make().unwrap()));
        }
        let repeated = PendulumConfig {
            task: "swingup".into(),
            action_repeat: 4,
            episode_length: 50,
            ..Default::default()
        };
        check_env_contract(move || Box::new(repeated.make().unwrap()));
    }

    #[test]
    fn inertia_is_the_bobs() {
        assert!((env("swingup").inertia() - 0.251).abs() < 1e-15);
    }

    #[test]
    fn energy_oscillates_without_drift_when_undamped() {
        let mut e = Pendulum::new(PendulumConfig {
            damping: 0.0,
            ..Default::default()
        })
        .unwrap();
        let th0: f64 = 1.0;
        e.set_state(&[th0, 0.0]).unwrap();
        let e0 = e.energy();
        let range = MASS * GRAVITY * LENGTH * (1.0 + th0.cos());
        let mut obs = [0.0; 3];
        let (mut first, mut last): (f64, f64) = (0.0, 0.0);
        let mut max_angle = f64::NEG_INFINITY;
        for t in 0..2500 {
            e.step(&[0.0], &mut obs).unwrap();
            let dev = (e.energy() - e0).abs() / range;
            if t < 250 {
                first = first.max(dev);
            } else {
                last = last.max(dev);
            }
            max_angle = max_angle.max(e.physics_state()[0]);
        }
        eprintln!("pendulum, undamped: |ΔE|/range <= {first:.4} over 5 s, {last:.4} over 5-50 s");
        assert!(first < 0.05 && last < 0.05, "{first} {last}");
        // Symplectic: the last 45 s deviate no more than the first 5 s, up to 10%.
        assert!(last < 1.1 * first, "energy drifts: {first} then {last}");
        assert!(max_angle > 2.0 * PI - 1.1, "no swing through: {max_angle}");
    }

    #[test]
    fn energy_decreases_with_damping() {
        let mut e = env("swingup");
        e.set_state(&[1.0, 0.0]).unwrap();
        let e0 = e.energy();
        let mut obs = [0.0; 3];
        let mut energies = Vec::new();
        for _ in 0..250 {
            e.step(&[0.0], &mut obs).unwrap();
            energies.push(e.energy());
        }
        // Over 5 s with b/I = 0.4 /s the swing loses most of its energy above the bottom.
        let bottom = -MASS * GRAVITY * LENGTH;
        let end = energies[energies.len() - 1];
        assert!(end - bottom < 0.3 * (e0 - bottom), "{e0} -> {end}");
        // Second by second, the largest energy keeps falling.
        let maxima: Vec<f64> = energies
            .chunks(50)
            .map(|c| c.iter().copied().fold(f64::NEG_INFINITY, f64::max))
            .collect();
        assert!(maxima.windows(2).all(|w| w[1] < w[0]), "{maxima:?}");
    }

    #[test]
    fn torque_turns_the_pole_its_way_and_a_hanging_pole_stays_down() {
        let mut e = env("swingup");
        let mut obs = [0.0; 3];
        e.set_state(&[PI, 0.0]).unwrap();
        e.step(&[1.0], &mut obs).unwrap();
        assert!(obs[2] > 0.0 && e.physics_state()[0] > PI);
        e.set_state(&[PI, 0.0]).unwrap();
        e.step(&[-0.5], &mut obs).unwrap();
        assert!(obs[2] < 0.0 && e.physics_state()[0] < PI);
        // Exactly the torque of one step: θ̇ = dt u / (I + dt b) from rest at the bottom.
        e.set_state(&[PI, 0.0]).unwrap();
        e.step(&[1.0], &mut obs).unwrap();
        let want = TIMESTEP * (1.0 + MASS * GRAVITY * LENGTH * PI.sin()) / (0.251 + TIMESTEP * 0.1);
        assert!((obs[2] - want).abs() < 1e-15, "{} vs {want}", obs[2]);
        e.set_state(&[PI, 0.0]).unwrap();
        let mut total = 0.0;
        for _ in 0..1000 {
            total += e.step(&[0.0], &mut obs).unwrap().reward;
        }
        assert!((e.physics_state()[0] - PI).abs() < 1e-9 && obs[2].abs() < 1e-9);
        assert_eq!(total, 0.0);
    }

    #[test]
    fn swingup_rewards_the_upright_cone_by_hand() {
        let mut e = env("swingup");
        let mut obs = [0.0; 3];
        for (th, want) in [
            (0.0, 1.0),
            (0.1, 1.0),
            (-0.13, 1.0),
            (0.15, 0.0),
            (2.0 * PI + 0.05, 1.0),
            (PI, 0.0),
            (PI / 2.0, 0.0),
        ] {
            // Held at rest against gravity for one step the pole moves by < 0.003 rad.
            e.set_state(&[th, 0.0]).unwrap();
            let r = e.step(&[0.0], &mut obs).unwrap().reward;
            assert_eq!(r, want, "θ = {th}");
        }
        e.set_task("reward_free").unwrap();
        e.set_state(&[0.0, 0.0]).unwrap();
        assert_eq!(e.step(&[0.0], &mut obs).unwrap().reward, 0.0);
        let err = e.set_task("balance").unwrap_err().to_string();
        assert!(err.contains("reward_free, swingup"), "{err}");
    }

    /// Pumping energy with `u = sign(θ̇)` (dE/dt = u θ̇ − b θ̇²) from the bottom brings the pole
    /// into the rewarded cone within one episode: the task is solvable at this torque limit.
    #[test]
    fn energy_pumping_reaches_the_top() {
        let mut e = PendulumConfig {
            task: "swingup".into(),
            ..Default::default()
        }
        .make()
        .unwrap();
        let mut obs = [0.0; 3];
        e.reset(&mut ChaCha8Rng::seed_from_u64(0), &mut obs)
            .unwrap();
        e.set_state(&[PI - 0.01, 0.0, 0.0]).unwrap();
        let mut first = None;
        for t in 0..1000 {
            let u = if obs[2] >= 0.0 { 1.0 } else { -1.0 };
            if e.step(&[u], &mut obs).unwrap().reward == 1.0 && first.is_none() {
                first = Some(t);
            }
        }
        let first = first.expect("never reached the upright cone");
        assert!(first < 500, "first reward at step {first}");
    }

    #[test]
    fn reset_is_uniform_over_angles_at_rest() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut e = env("swingup");
        let mut obs = [0.0; 3];
        let mut halves = [0; 2];
        for _ in 0..400 {
            e.reset(&mut rng, &mut obs).unwrap();
            let [th, thd] = e.physics_state();
            assert!((-PI..=PI).contains(&th) && thd == 0.0);
            halves[usize::from(th >= 0.0)] += 1;
        }
        assert!(halves.iter().all(|&n| n > 160), "{halves:?}");
    }

    #[test]
    fn config_validation_names_the_key_and_toml_round_trips() {
        for (config, key) in [
            (
                PendulumConfig {
                    episode_length: 0,
                    ..Default::default()
                },
                "`episode_length`",
            ),
            (
                PendulumConfig {
                    action_repeat: 0,
                    ..Default::default()
                },
                "`action_repeat`",
            ),
            (
                PendulumConfig {
                    damping: f64::INFINITY,
                    ..Default::default()
                },
                "`damping`",
            ),
            (
                PendulumConfig {
                    task: "balance".into(),
                    ..Default::default()
                },
                "`task`",
            ),
        ] {
            let err = config.make().unwrap_err().to_string();
            assert!(err.contains(key), "`{err}` does not name {key}");
        }
        let text = toml::to_string(&PendulumConfig::default()).unwrap();
        assert_eq!(
            toml::from_str::<PendulumConfig>(&text).unwrap(),
            PendulumConfig::default()
        );
        assert!(toml::from_str::<PendulumConfig>("dampng = 0.0")
            .unwrap_err()
            .to_string()
            .contains("dampng"));
    }
}
