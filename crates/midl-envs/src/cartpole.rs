//! Cart-pole, dm_control's `cartpole` domain (`suite/cartpole.py`, `cartpole.xml`) in pure
//! Rust: a cart on a rail pushed by a force, with a pole hinged on it; tasks `balance` and
//! `swingup` (and their sparse variants) as dm_control defines them, plus `reward_free`.
//!
//! # Model (constants from `cartpole.xml`)
//!
//! - Cart: mass `M = 1` (its box geom), on a slider limited to `x ∈ [−1.8, 1.8]`, slider
//!   damping `b_x = 5e-4`.
//! - Pole: a capsule from the hinge to 1 m along the pole, radius 0.045, mass `m = 0.1`; its
//!   centre of mass is at `l = 0.5` from the hinge and its moment of inertia about the centre
//!   is the capsule's, `I = 0.009424` (cylinder plus hemispheres, the masses split by volume,
//!   as MuJoCo derives it from the geom). Hinge damping `b_θ = 2e-6`.
//! - Motor gear 10: the action `u ∈ [−1, 1]` is the force `F = 10 u` on the cart, in newtons.
//! - Gravity `g = 9.81`, no contacts.
//!
//! # Equations of motion
//!
//! With `θ` the pole angle about the hinge axis `+y`, zero upright, so that the pole's tip
//! direction is `(sin θ, cos θ)` in the `(x, z)` plane (MuJoCo's rotation about `+y`), the
//! Lagrangian `T − V` with `T = ½(M+m)ẋ² + m l cos θ ẋθ̇ + ½(I + m l²)θ̇²` and
//! `V = m g l cos θ` gives
//!
//! ```text
//! (M + m) ẍ + m l cos θ θ̈ = F − b_x ẋ + m l sin θ θ̇²
//! m l cos θ ẍ + (I + m l²) θ̈ = m g l sin θ − b_θ θ̇
//! ```
//!
//! solved as a 2×2 linear system for `(ẍ, θ̈)`.
//!
//! # Integration
//!
//! Classical fourth-order Runge–Kutta on `(x, θ, ẋ, θ̇)` with the action held over the step,
//! at dm_control's physics step `dt = 0.01` s (the XML's `timestep="0.01"
//! integrator="RK4"`), one physics step per environment step (dm_control's control step
//! equals the physics step here). The rail's ends, `x = ±1.8`, are modelled one of two ways
//! ([`CartpoleConfig::rail`]):
//! - [`Rail::Soft`], the default: MuJoCo's soft limit with the XML's `solreflimit=".08 1"`
//!   and the default `solimp` (the crate's private `limit` module computes the force),
//!   evaluated at every Runge–Kutta stage as MuJoCo's RK4 does. With it, trajectories match
//!   MuJoCo 3.17.0 on dm_control's `cartpole.xml` to rounding, rail hits included (tested
//!   against recorded MuJoCo states); the cart sinks up to about 0.15 m past the end when it
//!   hits it fast.
//! - [`Rail::Inelastic`]: a perfectly inelastic stop. When a step ends past the end, the cart
//!   is put on it and an impulse along the slider removes its outward velocity (the pole's
//!   generalised momentum is kept, so `θ̇` changes by `m l cos θ · ẋ / (I + m l²)`); the cart
//!   then never leaves `[−1.8, 1.8]`.
//!
//! Both agree exactly until the cart reaches an end. Without damping, control or the rail,
//! the energy `E = ½ q̇ᵀ M(θ) q̇ + m g l cos θ` is conserved to the integrator's accuracy:
//! released 1 rad from upright, the pole swings for 5 s with `|ΔE| <= 2.2e-8 J` (tested below
//! `1e-6 J`; the swing's energy range is 0.8 J).
//!
//! # Observation, action, state
//!
//! Observation (5), dm_control's layout (`position = (cart position, xmat zz, xmat xz)`,
//! then `velocity`): `[x, cos θ, sin θ, ẋ, θ̇]`, bounds `[−1.8, 1.8] × [−1, 1]² × ℝ²` with
//! the inelastic rail and `ℝ × [−1, 1]² × ℝ²` with the soft one.
//! Action (1): `u ∈ [−1, 1]`, the force `10 u` on the cart, positive along `+x`.
//! State (4): `[x, θ, ẋ, θ̇]`, with `θ` not wrapped (as MuJoCo's hinge `qpos`).
//!
//! # Tasks and rewards (dm_control `Balance._get_reward`, computed at the state after the
//! step and the action of the step)
//!
//! - smooth (`balance`, `swingup`): `upright · small_control · small_velocity · centered`
//!   with `upright = (cos θ + 1)/2`, `centered = (1 + tol(x, margin=2))/2`,
//!   `small_control = (4 + tol(u, margin=1, value_at_margin=0, quadratic))/5` (that is
//!   `(4 + 1 − u²)/5` inside `|u| < 1`), `small_velocity = (1 + tol(θ̇, margin=5))/2`;
//!   `tol` is [`tolerance`](crate::tolerance) with bounds `(0, 0)` and the Gaussian sigmoid
//!   at 0.1 unless stated.
//! - sparse (`balance_sparse`, `swingup_sparse`):
//!   `tol(x, bounds=(−0.25, 0.25)) · tol(cos θ, bounds=(0.995, 1))`, margin 0 (an indicator).
//! - `reward_free`: reward 0 (pretraining).
//!
//! Each reward lies in `[0, 1]`. `reset` draws from the current task's initial state
//! (dm_control `initialize_episode`): `balance*` puts the cart at `U(−0.1, 0.1)` and the pole
//! at `U(−0.034, 0.034)` rad; `swingup*` puts the cart at `0.01·N(0,1)` and the pole hanging
//! at `π + 0.01·N(0,1)`; both draw each velocity as `0.01·N(0,1)`. `reward_free` starts as
//! `swingup` does, from the pole hanging down, so that exploration starts where the hardest
//! task does. Episodes never terminate; [`CartpoleConfig::make`] applies dm_control's 10 s
//! limit (1000 steps) and an optional action repeat.

use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::limit::SoftLimit;
use crate::rigid::capsule_inertia;
use crate::sample::{standard_normal, uniform};
use crate::tolerance::{Sigmoid, Tolerance};
use crate::{ActionRepeat, BoxSpec, Env, EnvSpec, Error, Result, StepOutcome, TimeLimit};

/// The environment's name in specs and errors.
pub const NAME: &str = "cartpole";

/// The tasks, in spec order; `reward_free` (reward 0) is the default.
pub const TASKS: [&str; 5] = [
    "reward_free",
    "balance",
    "balance_sparse",
    "swingup",
    "swingup_sparse",
];

/// Physics step in seconds (`cartpole.xml`, `timestep="0.01"`).
pub const TIMESTEP: f64 = 0.01;
/// Cart mass in kg (`cartpole.xml`, geom `cart`).
pub const CART_MASS: f64 = 1.0;
/// Pole mass in kg (`cartpole.xml`, default class `pole`).
pub const POLE_MASS: f64 = 0.1;
/// Pole length in m (the capsule's `fromto` segment).
pub const POLE_LENGTH: f64 = 1.0;
/// Pole radius in m (the capsule's `size`).
pub const POLE_RADIUS: f64 = 0.045;
/// Gravity in m/s² (MuJoCo's default).
pub const GRAVITY: f64 = 9.81;
/// Force per unit action in N (the motor's `gear="10"`).
pub const GEAR: f64 = 10.0;
/// The slider's range is `[−SLIDER_LIMIT, SLIDER_LIMIT]` in m (`range="-1.8 1.8"`).
pub const SLIDER_LIMIT: f64 = 1.8;
/// The slider limit's `solreflimit` `(timeconst, dampratio)` (`cartpole.xml`).
pub const SLIDER_SOLREF: (f64, f64) = (0.08, 1.0);

/// Configuration of [`Cartpole`]; in a config file every key is optional and an unknown key is
/// an error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CartpoleConfig {
    /// Task whose reward `step` returns and whose initial state `reset` draws, one of
    /// [`TASKS`]. Default `reward_free` (pretraining ignores the reward).
    pub task: String,
    /// Environment steps per episode, the time limit [`make`](Self::make) applies; at least 1.
    /// Default 1000 (dm_control's `_DEFAULT_TIME_LIMIT = 10` s at 0.01 s per step).
    pub episode_length: usize,
    /// Each agent action is repeated this many environment steps, rewards summed; at least 1.
    /// Default 1 (dm_control; TD-MPC uses 8 for cartpole, `rl-facts.md` §1.5).
    pub action_repeat: usize,
    /// Slider (cart) damping in N·s/m; finite and non-negative. Default 5e-4
    /// (`cartpole.xml`, joint `slider`).
    pub slider_damping: f64,
    /// Hinge (pole) damping in N·m·s/rad; finite and non-negative. Default 2e-6
    /// (`cartpole.xml`, class `pole`).
    pub hinge_damping: f64,
    /// How the rail's ends stop the cart: `soft` (MuJoCo's soft limit, so that this is
    /// dm_control's cartpole exactly; the default) or `inelastic` (a hard stop); see the
    /// module docs.
    pub rail: Rail,
}

/// How the rail's ends at `x = ±1.8` stop the cart (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Rail {
    /// MuJoCo's soft limit with `solreflimit = (0.08, 1)`, dm_control's rail.
    Soft,
    /// A perfectly inelastic stop at the end.
    Inelastic,
}

impl Default for CartpoleConfig {
    fn default() -> Self {
        CartpoleConfig {
            task: TASKS[0].to_owned(),
            episode_length: 1000,
            action_repeat: 1,
            slider_damping: 5e-4,
            hinge_damping: 2e-6,
            rail: Rail::Soft,
        }
    }
}

impl CartpoleConfig {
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
        for (key, v) in [
            ("slider_damping", self.slider_damping),
            ("hinge_damping", self.hinge_damping),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::config(key, v, "must be finite and non-negative"));
            }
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

    /// The environment as an agent runs it: [`Cartpole`] under a [`TimeLimit`] of
    /// `episode_length` environment steps, under an [`ActionRepeat`] of `action_repeat`
    /// (so an episode has `ceil(episode_length / action_repeat)` agent steps).
    pub fn make(&self) -> Result<ActionRepeat<TimeLimit<Cartpole>>> {
        let env = Cartpole::new(self.clone())?;
        Ok(ActionRepeat::new(
            TimeLimit::new(env, self.episode_length),
            self.action_repeat,
        ))
    }
}

/// Which reward `step` returns and which initial state `reset` draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Task {
    RewardFree,
    Balance,
    BalanceSparse,
    Swingup,
    SwingupSparse,
}

impl Task {
    const ALL: [Task; 5] = [
        Task::RewardFree,
        Task::Balance,
        Task::BalanceSparse,
        Task::Swingup,
        Task::SwingupSparse,
    ];

    fn from_name(name: &str) -> Option<Self> {
        TASKS.iter().position(|t| *t == name).map(|i| Task::ALL[i])
    }

    fn name(self) -> &'static str {
        TASKS[Task::ALL.iter().position(|t| *t == self).expect("listed")]
    }

    /// Whether `reset` starts from the pole hanging down.
    fn swings_up(self) -> bool {
        matches!(self, Task::RewardFree | Task::Swingup | Task::SwingupSparse)
    }
}

/// The reward terms, validated once.
#[derive(Debug, Clone, Copy)]
struct Rewards {
    centered: Tolerance,
    small_control: Tolerance,
    small_velocity: Tolerance,
    cart_in_bounds: Tolerance,
    angle_in_bounds: Tolerance,
}

impl Rewards {
    fn new() -> Self {
        let t = |b, m, s, v| Tolerance::new(b, m, s, v).expect("dm_control's constants are valid");
        Rewards {
            centered: t((0.0, 0.0), 2.0, Sigmoid::Gaussian, 0.1),
            small_control: t((0.0, 0.0), 1.0, Sigmoid::Quadratic, 0.0),
            small_velocity: t((0.0, 0.0), 5.0, Sigmoid::Gaussian, 0.1),
            cart_in_bounds: t((-0.25, 0.25), 0.0, Sigmoid::Gaussian, 0.1),
            angle_in_bounds: t((0.995, 1.0), 0.0, Sigmoid::Gaussian, 0.1),
        }
    }

    /// dm_control's smooth reward at state `s = [x, θ, ẋ, θ̇]` after an action `u`.
    fn smooth(&self, s: [f64; 4], u: f64) -> f64 {
        let upright = (s[1].cos() + 1.0) / 2.0;
        let centered = (1.0 + self.centered.eval(s[0])) / 2.0;
        let small_control = (4.0 + self.small_control.eval(u)) / 5.0;
        let small_velocity = (1.0 + self.small_velocity.eval(s[3])) / 2.0;
        upright * small_control * small_velocity * centered
    }

    /// dm_control's sparse reward at state `s`.
    fn sparse(&self, s: [f64; 4]) -> f64 {
        self.cart_in_bounds.eval(s[0]) * self.angle_in_bounds.eval(s[1].cos())
    }

    fn reward(&self, task: Task, s: [f64; 4], u: f64) -> f64 {
        match task {
            Task::RewardFree => 0.0,
            Task::Balance | Task::Swingup => self.smooth(s, u),
            Task::BalanceSparse | Task::SwingupSparse => self.sparse(s),
        }
    }
}

/// The cart-pole without a time limit (use [`CartpoleConfig::make`] for episodes); the
/// module docs give the model, the observation and the rewards.
#[derive(Debug, Clone)]
pub struct Cartpole {
    config: CartpoleConfig,
    spec: EnvSpec,
    task: Task,
    rewards: Rewards,
    /// Pole inertia about the hinge, `I + m l²`.
    pole_hinge_inertia: f64,
    /// The rail's soft limit.
    slider: SoftLimit,
    /// `[x, θ, ẋ, θ̇]`.
    s: [f64; 4],
    needs_reset: bool,
}

impl Cartpole {
    /// A cart-pole with a validated config; it must be reset (or given a state) before `step`.
    pub fn new(config: CartpoleConfig) -> Result<Self> {
        config.validate()?;
        let task = Task::from_name(&config.task).expect("validated task name");
        let inf = f64::INFINITY;
        let x_bound = match config.rail {
            Rail::Inelastic => SLIDER_LIMIT,
            Rail::Soft => inf,
        };
        let spec = EnvSpec {
            name: NAME.to_owned(),
            observation: BoxSpec::new(
                vec![-x_bound, -1.0, -1.0, -inf, -inf],
                vec![x_bound, 1.0, 1.0, inf, inf],
            ),
            action: BoxSpec::symmetric(1, 1.0),
            state_dim: 4,
            time_limit: None,
            tasks: TASKS.iter().map(|t| (*t).to_owned()).collect(),
        };
        let l = POLE_LENGTH / 2.0;
        let inertia = capsule_inertia(POLE_MASS, POLE_RADIUS, POLE_LENGTH);
        let pole_hinge_inertia = inertia + POLE_MASS * l * l;
        // (M⁻¹)₁₁ at the reference configuration θ = 0, MuJoCo's dof_invweight0.
        let (m11, m12, m22) = (CART_MASS + POLE_MASS, POLE_MASS * l, pole_hinge_inertia);
        let inv_weight0 = m22 / (m11 * m22 - m12 * m12);
        Ok(Cartpole {
            config,
            spec,
            task,
            rewards: Rewards::new(),
            pole_hinge_inertia,
            slider: SoftLimit::new(
                (-SLIDER_LIMIT, SLIDER_LIMIT),
                SLIDER_SOLREF,
                TIMESTEP,
                inv_weight0,
            ),
            s: [0.0, 0.0, 0.0, 0.0],
            needs_reset: true,
        })
    }

    /// The config this environment was built from.
    pub fn config(&self) -> &CartpoleConfig {
        &self.config
    }

    /// The state `[x, θ, ẋ, θ̇]` (the same as [`Env::state`]).
    pub fn physics_state(&self) -> [f64; 4] {
        self.s
    }

    /// The pole's moment of inertia about its centre of mass, kg·m² (module docs).
    pub fn pole_inertia(&self) -> f64 {
        let l = POLE_LENGTH / 2.0;
        self.pole_hinge_inertia - POLE_MASS * l * l
    }

    /// Mechanical energy `½ q̇ᵀ M(θ) q̇ + m g l cos θ` in J, the hinge height as zero.
    pub fn energy(&self) -> f64 {
        let [_, th, xd, thd] = self.s;
        let (m11, m12, m22) = self.mass_matrix(th);
        0.5 * (m11 * xd * xd + 2.0 * m12 * xd * thd + m22 * thd * thd)
            + POLE_MASS * GRAVITY * (POLE_LENGTH / 2.0) * th.cos()
    }

    /// The entries `(M11, M12, M22)` of the symmetric mass matrix at pole angle `θ`.
    fn mass_matrix(&self, th: f64) -> (f64, f64, f64) {
        let ml = POLE_MASS * (POLE_LENGTH / 2.0);
        (
            CART_MASS + POLE_MASS,
            ml * th.cos(),
            self.pole_hinge_inertia,
        )
    }

    /// `d/dt [x, θ, ẋ, θ̇]` under the cart force `force`, the rail's soft limit included
    /// (module docs).
    fn derivative(&self, s: [f64; 4], force: f64) -> [f64; 4] {
        let [x, th, xd, thd] = s;
        let (sin, cos) = th.sin_cos();
        let ml = POLE_MASS * (POLE_LENGTH / 2.0);
        let (m11, m12, m22) = (CART_MASS + POLE_MASS, ml * cos, self.pole_hinge_inertia);
        let r1 = force - self.config.slider_damping * xd + ml * sin * thd * thd;
        let r2 = ml * GRAVITY * sin - self.config.hinge_damping * thd;
        let det = m11 * m22 - m12 * m12;
        let mut xdd = (m22 * r1 - m12 * r2) / det;
        let mut thdd = (m11 * r2 - m12 * r1) / det;
        // The soft limit's generalised force f on the slider adds M⁻¹ e₁ f.
        let f = match self.config.rail {
            Rail::Soft => self.slider.force(x, xd, xdd, m22 / det),
            Rail::Inelastic => 0.0,
        };
        if f != 0.0 {
            xdd += m22 / det * f;
            thdd -= m12 / det * f;
        }
        [xd, thd, xdd, thdd]
    }

    /// One RK4 step of `dt` from `s` under `force`, then the inelastic stop if that is the
    /// rail.
    fn integrate(&self, s: [f64; 4], force: f64) -> [f64; 4] {
        let dt = TIMESTEP;
        let add = |a: [f64; 4], k: [f64; 4], h: f64| {
            [
                a[0] + h * k[0],
                a[1] + h * k[1],
                a[2] + h * k[2],
                a[3] + h * k[3],
            ]
        };
        let k1 = self.derivative(s, force);
        let k2 = self.derivative(add(s, k1, dt / 2.0), force);
        let k3 = self.derivative(add(s, k2, dt / 2.0), force);
        let k4 = self.derivative(add(s, k3, dt), force);
        let mut n = [0.0; 4];
        for i in 0..4 {
            n[i] = s[i] + dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
        if self.config.rail == Rail::Inelastic && n[0].abs() > SLIDER_LIMIT {
            let side = n[0].signum();
            n[0] = side * SLIDER_LIMIT;
            if n[2] * side > 0.0 {
                // An impulse along the slider only: the pole's generalised momentum
                // M12 ẋ + M22 θ̇ is unchanged while ẋ goes to 0.
                let (_, m12, m22) = self.mass_matrix(n[1]);
                n[3] += m12 / m22 * n[2];
                n[2] = 0.0;
            }
        }
        n
    }

    fn write_obs(&self, obs: &mut [f64]) {
        let [x, th, xd, thd] = self.s;
        let (sin, cos) = th.sin_cos();
        obs.copy_from_slice(&[x, cos, sin, xd, thd]);
    }
}

impl Env for Cartpole {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut dyn RngCore, obs: &mut [f64]) -> Result<()> {
        assert_eq!(obs.len(), 5, "cartpole: obs buffer must have length 5");
        let (x, th) = if self.task.swings_up() {
            (
                0.01 * standard_normal(rng),
                std::f64::consts::PI + 0.01 * standard_normal(rng),
            )
        } else {
            (uniform(rng, -0.1, 0.1), uniform(rng, -0.034, 0.034))
        };
        let xd = 0.01 * standard_normal(rng);
        let thd = 0.01 * standard_normal(rng);
        self.s = [x, th, xd, thd];
        self.needs_reset = false;
        self.write_obs(obs);
        Ok(())
    }

    fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOutcome> {
        assert_eq!(obs.len(), 5, "cartpole: obs buffer must have length 5");
        self.spec.action.check_action(action)?;
        if self.needs_reset {
            return Err(Error::NeedsReset);
        }
        let u = action[0];
        self.s = self.integrate(self.s, GEAR * u);
        self.write_obs(obs);
        Ok(StepOutcome {
            reward: self.rewards.reward(self.task, self.s, u),
            terminated: false,
            truncated: false,
        })
    }

    fn state(&self, out: &mut [f64]) {
        assert_eq!(out.len(), 4, "cartpole: state buffer must have length 4");
        out.copy_from_slice(&self.s);
    }

    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        assert_eq!(state.len(), 4, "cartpole: state must have length 4");
        Error::check_finite_state(state)?;
        if self.config.rail == Rail::Inelastic && state[0].abs() > SLIDER_LIMIT {
            return Err(Error::InvalidState {
                index: 0,
                value: state[0],
                reason: format!(
                    "the cart position must lie on the rail [-{SLIDER_LIMIT}, {SLIDER_LIMIT}]"
                ),
            });
        }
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
    use std::f64::consts::PI;

    fn env(task: &str) -> Cartpole {
        Cartpole::new(CartpoleConfig {
            task: task.into(),
            ..Default::default()
        })
        .unwrap()
    }

    fn undamped() -> Cartpole {
        Cartpole::new(CartpoleConfig {
            slider_damping: 0.0,
            hinge_damping: 0.0,
            ..Default::default()
        })
        .unwrap()
    }

    #[test]
    fn contract_raw_and_wrapped_for_every_task() {
        check_env_contract(|| Box::new(env("reward_free")));
        for task in TASKS {
            let config = CartpoleConfig {
                task: task.into(),
                ..Default::default()
            };
            check_env_contract(move || Box::new(config.make().unwrap()));
        }
        let hard = CartpoleConfig {
            task: "swingup".into(),
            rail: Rail::Inelastic,
            ..Default::default()
        };
        check_env_contract(move || Box::new(hard.make().unwrap()));
        let repeated = CartpoleConfig {
            task: "swingup".into(),
            action_repeat: 8,
            episode_length: 100,
            ..Default::default()
        };
        let env = repeated.make().unwrap();
        assert_eq!(env.spec().time_limit, Some(13));
        check_env_contract(move || Box::new(repeated.make().unwrap()));
    }

    #[test]
    fn pole_constants_are_the_capsules() {
        let e = env("balance");
        // m_cyl (h²/12 + r²/4) + m_sph (2r²/5 + h²/4 + 3hr/8) with the 0.1 kg split by volume.
        assert!(
            (e.pole_inertia() - 0.009_424).abs() < 1e-6,
            "{}",
            e.pole_inertia()
        );
    }

    #[test]
    fn energy_is_conserved_without_damping_and_control() {
        let mut e = undamped();
        // Released 1 rad from upright: the pole falls through the bottom (θ = π) to about
        // 2π − 1 on the other side and back; the
        // cart moves by less than 0.1 m, far from the rail's ends.
        e.set_state(&[0.0, 1.0, 0.0, 0.0]).unwrap();
        let e0 = e.energy();
        // No horizontal external force: the centre of mass (M+m) x + m l sin θ stays put.
        let com = |s: [f64; 4]| (CART_MASS + POLE_MASS) * s[0] + POLE_MASS * 0.5 * s[1].sin();
        let c0 = com(e.physics_state());
        let mut obs = [0.0; 5];
        let (mut max_dev, mut max_com): (f64, f64) = (0.0, 0.0);
        let mut max_angle = f64::NEG_INFINITY;
        for _ in 0..500 {
            e.step(&[0.0], &mut obs).unwrap();
            max_dev = max_dev.max((e.energy() - e0).abs());
            max_com = max_com.max((com(e.physics_state()) - c0).abs());
            max_angle = max_angle.max(e.physics_state()[1]);
            assert!(obs[0].abs() < 0.1, "the cart moved to {}", obs[0]);
        }
        assert!(max_dev < 1e-6, "energy drifted by {max_dev} J over 5 s");
        assert!(max_com < 1e-7, "the centre of mass moved by {max_com} m");
        eprintln!("cartpole, 5 s undamped: |ΔE| <= {max_dev:e} J, |Δx_com| <= {max_com:e} m");
        assert!(
            max_angle > 2.0 * PI - 1.1,
            "the pole did not swing through: {max_angle}"
        );
    }

    #[test]
    fn energy_decreases_with_damping() {
        let mut e = Cartpole::new(CartpoleConfig {
            slider_damping: 0.5,
            hinge_damping: 0.05,
            ..Default::default()
        })
        .unwrap();
        e.set_state(&[0.0, 1.0, 0.0, 0.0]).unwrap();
        let e0 = e.energy();
        let mut prev = e0;
        let mut obs = [0.0; 5];
        for _ in 0..300 {
            e.step(&[0.0], &mut obs).unwrap();
            let now = e.energy();
            assert!(now <= prev + 1e-9, "energy rose from {prev} to {now}");
            prev = now;
        }
        assert!(prev < e0 - 0.01, "energy fell only from {e0} to {prev}");
    }

    #[test]
    fn positive_force_pushes_the_cart_right_and_tilts_the_pole_back() {
        let mut e = env("balance");
        e.set_state(&[0.0, 0.0, 0.0, 0.0]).unwrap();
        let mut obs = [0.0; 5];
        for _ in 0..10 {
            e.step(&[1.0], &mut obs).unwrap();
        }
        let [x, th, xd, thd] = e.physics_state();
        assert!(x > 0.0 && xd > 0.0, "x {x}, ẋ {xd}");
        // The pole lags behind the cart: it falls towards -x, sin θ < 0.
        assert!(th < 0.0 && thd < 0.0 && obs[2] < 0.0, "θ {th}, θ̇ {thd}");
        // Constant force F on a cart with the pole upright at rest: ẍ(0) = F (I+ml²) / det.
        let mut e = env("balance");
        e.set_state(&[0.0, 0.0, 0.0, 0.0]).unwrap();
        e.step(&[-0.5], &mut obs).unwrap();
        assert!(obs[3] < 0.0 && obs[0] < 0.0);
    }

    #[test]
    fn hanging_pole_under_zero_action_stays_down() {
        let mut e = env("swingup");
        e.set_state(&[0.0, PI, 0.0, 0.0]).unwrap();
        let mut obs = [0.0; 5];
        let mut total = 0.0;
        for _ in 0..1000 {
            total += e.step(&[0.0], &mut obs).unwrap().reward;
        }
        let [x, th, ..] = e.physics_state();
        assert!((th - PI).abs() < 1e-9 && x.abs() < 1e-9, "x {x}, θ {th}");
        assert!((obs[1] + 1.0).abs() < 1e-12);
        // The upright term (cos θ + 1)/2 is 0 hanging down, so the reward is ~0 throughout.
        assert!(total < 1e-9, "{total}");
    }

    #[test]
    fn rewards_by_hand() {
        let mut obs = [0.0; 5];
        // Upright, centred, at rest, no control: every term is 1.
        let mut e = env("balance");
        e.set_state(&[0.0, 0.0, 0.0, 0.0]).unwrap();
        assert_eq!(e.step(&[0.0], &mut obs).unwrap().reward, 1.0);
        // Full control costs a fifth: small_control = (4 + 0)/5.
        e.set_state(&[0.0, 0.0, 0.0, 0.0]).unwrap();
        let r = e.step(&[1.0], &mut obs).unwrap().reward;
        let s = e.physics_state();
        let want = 0.8 * (s[1].cos() + 1.0) / 2.0
            * (1.0 + (-0.5 * (s[3] / 5.0).powi(2) * (-2.0 * 0.1f64.ln())).exp())
            / 2.0
            * (1.0 + (-0.5 * (s[0] / 2.0).powi(2) * (-2.0 * 0.1f64.ln())).exp())
            / 2.0;
        assert!(
            (r - want).abs() < 1e-12 && (r - 0.8).abs() < 0.01,
            "{r} vs {want}"
        );
        // Half control: (4 + 1 - 0.25)/5 = 0.95.
        e.set_state(&[0.0, 0.0, 0.0, 0.0]).unwrap();
        let r = e.step(&[0.5], &mut obs).unwrap().reward;
        assert!((r - 0.95).abs() < 0.01, "{r}");
        // Two metres off centre: centered = (1 + 0.1)/2; the pole horizontal: upright = 1/2.
        let rr = Rewards::new();
        let s = [-2.0, PI / 2.0, 0.0, 0.0];
        assert!((rr.smooth(s, 0.0) - 0.5 * 0.55).abs() < 1e-12);
        // Angular velocity 5 rad/s: small_velocity = (1 + 0.1)/2.
        let s = [0.0, 0.0, 0.0, 5.0];
        assert!((rr.smooth(s, 0.0) - 0.55).abs() < 1e-12);
        // Sparse: an indicator of |x| <= 0.25 and cos θ >= 0.995.
        assert_eq!(rr.sparse([0.25, 0.09, 3.0, 3.0]), 1.0);
        assert_eq!(rr.sparse([0.26, 0.0, 0.0, 0.0]), 0.0);
        assert_eq!(rr.sparse([0.0, 0.11, 0.0, 0.0]), 0.0);
        // Reward-free is 0 even upright.
        let mut e = env("reward_free");
        e.set_state(&[0.0, 0.0, 0.0, 0.0]).unwrap();
        assert_eq!(e.step(&[0.0], &mut obs).unwrap().reward, 0.0);
    }

    #[test]
    fn rewards_stay_in_the_unit_interval_on_random_rollouts() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut obs = [0.0; 5];
        for task in TASKS {
            let mut e = CartpoleConfig {
                task: task.into(),
                ..Default::default()
            }
            .make()
            .unwrap();
            e.reset(&mut rng, &mut obs).unwrap();
            for t in 0..1000usize {
                let u = if (t / 50).is_multiple_of(2) {
                    1.0
                } else {
                    -1.0
                };
                let out = e.step(&[u], &mut obs).unwrap();
                assert!((0.0..=1.0).contains(&out.reward), "{task}: {}", out.reward);
                assert!(obs[0].abs() < SLIDER_LIMIT + 0.2, "{}", obs[0]);
            }
        }
    }

    #[test]
    fn the_inelastic_rail_stops_the_cart_at_the_end() {
        let mut e = Cartpole::new(CartpoleConfig {
            rail: Rail::Inelastic,
            ..Default::default()
        })
        .unwrap();
        e.set_state(&[1.79, PI, 2.0, 0.0]).unwrap();
        let mut obs = [0.0; 5];
        e.step(&[1.0], &mut obs).unwrap();
        assert_eq!(obs[0], SLIDER_LIMIT);
        assert_eq!(obs[3], 0.0);
        // Pushing further keeps it there; pulling back moves it off the stop.
        e.step(&[1.0], &mut obs).unwrap();
        assert_eq!(obs[0], SLIDER_LIMIT);
        for _ in 0..5 {
            e.step(&[-1.0], &mut obs).unwrap();
        }
        assert!(obs[0] < SLIDER_LIMIT && obs[3] < 0.0);
        let err = e.set_state(&[1.81, 0.0, 0.0, 0.0]).unwrap_err().to_string();
        assert!(err.contains("state[0]") && err.contains("rail"), "{err}");
    }

    #[test]
    fn the_soft_rail_stops_the_cart_as_mujoco_does() {
        let mut e = env("swingup");
        e.set_state(&[1.79, PI, 2.0, 0.0]).unwrap();
        let mut obs = [0.0; 5];
        let mut max_x: f64 = 0.0;
        for _ in 0..100 {
            e.step(&[1.0], &mut obs).unwrap();
            max_x = max_x.max(obs[0]);
        }
        // Hitting the end at 2 m/s it sinks in by centimetres, then rests against it while the
        // 10 N push is balanced a few millimetres in.
        assert!(
            max_x > SLIDER_LIMIT && max_x < SLIDER_LIMIT + 0.1,
            "{max_x}"
        );
        assert!(
            obs[0] > SLIDER_LIMIT && obs[0] < SLIDER_LIMIT + 0.01,
            "{}",
            obs[0]
        );
        assert!(obs[3].abs() < 1e-2, "{}", obs[3]);
        // Pulling back moves it off the end; the limit never pulls.
        for _ in 0..20 {
            e.step(&[-1.0], &mut obs).unwrap();
        }
        assert!(obs[0] < SLIDER_LIMIT && obs[3] < 0.0);
        assert!(e.set_state(&[1.81, 0.0, 0.0, 0.0]).is_ok());
        // Away from the ends both rails give the same trajectory, bit for bit.
        let mut hard = Cartpole::new(CartpoleConfig {
            rail: Rail::Inelastic,
            ..Default::default()
        })
        .unwrap();
        for e in [&mut e as &mut Cartpole, &mut hard] {
            e.set_state(&[0.0, 1.0, 0.0, 0.0]).unwrap();
            for t in 0..200 {
                e.step(&[0.5 * (0.1 * t as f64).sin()], &mut obs).unwrap();
            }
        }
        assert_eq!(e.physics_state(), hard.physics_state());
        assert!(e.physics_state()[0].abs() < SLIDER_LIMIT);
    }

    #[test]
    fn resets_follow_the_task() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut obs = [0.0; 5];
        let mut e = env("balance");
        for _ in 0..200 {
            e.reset(&mut rng, &mut obs).unwrap();
            let [x, th, xd, thd] = e.physics_state();
            assert!(x.abs() <= 0.1 && th.abs() <= 0.034);
            assert!(xd.abs() < 0.06 && thd.abs() < 0.06);
        }
        for task in ["swingup", "swingup_sparse", "reward_free"] {
            e.set_task(task).unwrap();
            for _ in 0..200 {
                e.reset(&mut rng, &mut obs).unwrap();
                let [x, th, ..] = e.physics_state();
                assert!(x.abs() < 0.06 && (th - PI).abs() < 0.06, "{task}: {x} {th}");
                assert!(obs[1] < -0.99);
            }
        }
    }

    #[test]
    fn config_validation_names_the_key_and_toml_round_trips() {
        let cases = [
            (
                CartpoleConfig {
                    episode_length: 0,
                    ..Default::default()
                },
                "`episode_length`",
            ),
            (
                CartpoleConfig {
                    action_repeat: 0,
                    ..Default::default()
                },
                "`action_repeat`",
            ),
            (
                CartpoleConfig {
                    slider_damping: -1.0,
                    ..Default::default()
                },
                "`slider_damping`",
            ),
            (
                CartpoleConfig {
                    hinge_damping: f64::NAN,
                    ..Default::default()
                },
                "`hinge_damping`",
            ),
            (
                CartpoleConfig {
                    task: "run".into(),
                    ..Default::default()
                },
                "`task`",
            ),
        ];
        for (config, key) in cases {
            let err = config.make().unwrap_err().to_string();
            assert!(err.contains(key), "`{err}` does not name {key}");
        }
        let err = env("balance").set_task("spin").unwrap_err().to_string();
        assert!(err.contains("reward_free, balance, balance_sparse, swingup, swingup_sparse"));
        let c: CartpoleConfig = toml::from_str("task = \"swingup\"").unwrap();
        assert_eq!(c.task, "swingup");
        assert_eq!(c.episode_length, 1000);
        let text = toml::to_string(&CartpoleConfig::default()).unwrap();
        assert_eq!(
            toml::from_str::<CartpoleConfig>(&text).unwrap(),
            CartpoleConfig::default()
        );
        let c: CartpoleConfig = toml::from_str("rail = \"inelastic\"").unwrap();
        assert_eq!(c.rail, Rail::Inelastic);
        let err = toml::from_str::<CartpoleConfig>("rail = \"rubber\"")
            .unwrap_err()
            .to_string();
        assert!(err.contains("inelastic") && err.contains("soft"), "{err}");
        let err = toml::from_str::<CartpoleConfig>("dampin = 1.0")
            .unwrap_err()
            .to_string();
        assert!(err.contains("dampin"), "{err}");
    }
}
