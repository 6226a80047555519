//! Reacher, dm_control's two-link planar arm (`suite/reacher.py`, `reacher.xml`) in pure
//! Rust, with four fixed-target reach tasks in the quadrants of its reachable disc (the way
//! URLB's `jaco_reach_*` tasks place their targets, `rl-facts.md` §2.3) plus `reward_free`.
//!
//! # Model (constants from `reacher.xml`)
//!
//! Two links in the horizontal plane (gravity acts along the hinge axes and does no work):
//! - link 1 (`arm`): a capsule from the shoulder to 0.12 m, radius 0.01; the wrist sits at
//!   `l₁ = 0.12` m;
//! - link 2 (`hand` and `finger`): a capsule from the wrist to 0.1 m, radius 0.01, and the
//!   fingertip sphere of radius 0.01 welded at `l_f = 0.12` m from the wrist.
//!
//! No geom has a `mass` attribute, so each has MuJoCo's default density 1000 kg/m³: link 1
//! has `m₁ = 0.0419` kg with its centre at `c₁ = 0.06`; link 2 (capsule 0.0356 kg plus
//! sphere 0.0042 kg) has `m₂ = 0.0398` kg with its centre at `c₂ = 0.0574` m from the wrist.
//! `I₁`, `I₂` are the links' moments of inertia about their centres (capsule and sphere
//! formulas, parallel-axis theorem). Both hinges have damping `b = 0.01` N·m·s/rad and a motor
//! of gear 0.05: action `uᵢ ∈ [−1, 1]` is the torque `0.05 uᵢ` N·m. The shoulder turns freely;
//! the wrist is limited to `±160°`.
//!
//! # Equations of motion
//!
//! With `q₁` the shoulder angle from `+x` and `q₂` the wrist angle relative to link 1 (both
//! counter-clockwise about `+z`), the standard two-link Lagrangian dynamics
//! `M(q) q̈ + c(q, q̇) = τ − b q̇` have
//!
//! ```text
//! M₁₁ = α + 2β cos q₂,  M₁₂ = δ + β cos q₂,  M₂₂ = δ
//! α = I₁ + m₁c₁² + I₂ + m₂(l₁² + c₂²),  β = m₂ l₁ c₂,  δ = I₂ + m₂c₂²
//! c = (−β sin q₂ (2 q̇₁ q̇₂ + q̇₂²),  β sin q₂ q̇₁²)
//! ```
//!
//! and the fingertip is at `l₁ (cos q₁, sin q₁) + l_f (cos(q₁+q₂), sin(q₁+q₂))`.
//!
//! # Integration
//!
//! MuJoCo's default `Euler` integrator (the XML has no `integrator` attribute) at the XML's
//! `timestep="0.02"` s, one physics step per environment step by default: semi-implicit Euler
//! with implicit damping, `(M + h b I) q̇' = M q̇ + h (τ − c + J f)`, then `q' = q + h q̇'`,
//! where `J f` is the wrist limit's force, MuJoCo's soft limit with the default `solref`
//! `(0.02, 1)` (raised to two physics steps, 0.04 s, by MuJoCo's `refsafe`) and `solimp`,
//! computed from the unconstrained acceleration at the start of the step (the crate's
//! private `limit` module). With this, trajectories match MuJoCo 3.17.0 on dm_control's
//! `reacher.xml` to rounding, limit hits included (tested against recorded MuJoCo states).
//!
//! This first-order scheme with a configuration-dependent mass matrix does not conserve
//! energy well at 0.02 s: undamped and uncontrolled, an arm spinning at 5 rad/s changes its
//! kinetic energy by 61% over 5 s (a slower one, 1 rad/s over 3 s, by 1.3%; tested below 4%).
//! `substeps = k` runs k steps of `0.02 / k` s per environment step (MuJoCo with that
//! timestep), and the error falls as `1/k` (5.1% with 10, 0.5% with 100 at 5 rad/s; tested).
//! (RK4 conserves the undamped energy, but the damping is stiff, `b / λ_min(M) ≈ 230 /s`, so
//! explicit or split treatments of it were less accurate than implicit Euler on damped,
//! driven motion.) dm_control's 0.02 s is the default, so that this is dm_control's reacher.
//!
//! # Observation, action, state
//!
//! Observation (8): `[cos q₁, sin q₁, cos q₂, sin q₂, fingertip x, fingertip y, q̇₁, q̇₂]`.
//! dm_control observes the raw joint angles, the vector from the fingertip to the target and
//! the velocities; here the unlimited shoulder's angle is given as `(cos, sin)` (bounded and
//! continuous), the wrist likewise, and the fingertip position replaces the vector to the
//! target, so that one observation serves every task (the target is fixed per task and the
//! dynamics do not depend on it), as reward-free pretraining needs. Bounds:
//! `[−1, 1]⁴ × [−0.24, 0.24]² × ℝ²`. Action (2): shoulder and wrist torques in `[−1, 1]`,
//! positive counter-clockwise. State (4): `[q₁, q₂, q̇₁, q̇₂]`, `q₁` not wrapped.
//!
//! # Tasks and rewards
//!
//! - `reach_top_left`, `reach_top_right`, `reach_bottom_left`, `reach_bottom_right`: a fixed
//!   target at `(∓o, ±o)` with `o = target_offset` (default 0.1: the targets lie at radius
//!   0.141, in the middle of the reachable annulus `[0.042, 0.24]`; top is `+y`, left is
//!   `−x`). Reward (dm_control `Reacher.get_reward`): `tol(‖fingertip − target‖,
//!   bounds=(0, target_radius + finger radius), margin=reward_margin)`, Gaussian at 0.1; with
//!   dm_control's margin 0 it is 1 while the fingertip sphere touches the target sphere and 0
//!   otherwise. A positive `reward_margin` gives a shaped reward (URLB's jaco uses a margin
//!   equal to its target radius).
//! - `reward_free`: reward 0 (pretraining).
//!
//! `reset` draws `q₁ ~ U(−π, π)` and `q₂ ~ U(−160°, 160°)` at rest for every task (dm_control
//! `randomize_limited_and_rotational_joints`; dm_control also draws a random target, which
//! the fixed-target tasks replace). Episodes never terminate; [`ReacherConfig::make`] applies
//! dm_control's 20 s limit (1000 steps) and an optional action repeat.

use std::f64::consts::PI;

use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::limit::SoftLimit;
use crate::reach::{self, Task};
use crate::rigid::{
    capsule_inertia, capsule_volume, sphere_inertia, sphere_volume, DEFAULT_DENSITY,
};
use crate::sample::uniform;
use crate::tolerance::{Sigmoid, Tolerance};
use crate::{ActionRepeat, BoxSpec, Env, EnvSpec, Error, Result, StepOutcome, TimeLimit};

/// The environment's name in specs and errors.
pub const NAME: &str = "reacher";

/// The tasks, in spec order; `reward_free` (reward 0) is the default.
pub const TASKS: [&str; 5] = reach::TASKS;

/// Physics step in seconds (`reacher.xml`, `timestep="0.02"`).
pub const TIMESTEP: f64 = 0.02;
/// Shoulder-to-wrist distance in m (body `hand` at `pos=".12 0 0"`).
pub const UPPER_LENGTH: f64 = 0.12;
/// Wrist-to-fingertip distance in m (body `finger` at `pos=".12 0 0"`).
pub const FINGER_DISTANCE: f64 = 0.12;
/// Length of the upper link's capsule in m.
pub const ARM_CAPSULE_LENGTH: f64 = 0.12;
/// Length of the hand's capsule in m.
pub const HAND_CAPSULE_LENGTH: f64 = 0.1;
/// Radius of both capsules in m.
pub const LINK_RADIUS: f64 = 0.01;
/// Radius of the fingertip sphere in m (geom `finger`).
pub const FINGER_RADIUS: f64 = 0.01;
/// Torque per unit action in N·m (the motors' `gear=".05"`).
pub const GEAR: f64 = 0.05;
/// The wrist's range is `±WRIST_LIMIT` rad (`range="-160 160"` degrees).
pub const WRIST_LIMIT: f64 = 160.0 * PI / 180.0;
/// The wrist limit's `solref` `(timeconst, dampratio)`: MuJoCo's default (the XML sets none).
pub const WRIST_SOLREF: (f64, f64) = (0.02, 1.0);
/// The fingertip's largest distance from the shoulder, m.
pub const MAX_REACH: f64 = UPPER_LENGTH + FINGER_DISTANCE;

/// Configuration of [`Reacher`]; in a config file every key is optional and an unknown key is
/// an error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReacherConfig {
    /// Task whose reward `step` returns, one of [`TASKS`]. Default `reward_free`.
    pub task: String,
    /// Environment steps per episode, the time limit [`make`](Self::make) applies; at least 1.
    /// Default 1000 (dm_control's `_DEFAULT_TIME_LIMIT = 20` s at 0.02 s per step).
    pub episode_length: usize,
    /// Each agent action is repeated this many environment steps, rewards summed; at least 1.
    /// Default 1 (dm_control; TD-MPC's default is 4, `rl-facts.md` §1.5).
    pub action_repeat: usize,
    /// Damping of both hinges in N·m·s/rad; finite and non-negative. Default 0.01
    /// (`reacher.xml`, default joint class).
    pub damping: f64,
    /// The targets sit at `(±target_offset, ±target_offset)` m; `√2 · target_offset` must lie
    /// in the reachable annulus `[0.042, 0.24]`. Default 0.1 (midl's choice: radius 0.141, the
    /// annulus' middle; URLB's jaco places its targets the same way at `±0.09`).
    pub target_offset: f64,
    /// Radius of the target sphere in m; finite and non-negative. Default 0.05 (dm_control's
    /// `_BIG_TARGET`, the `easy` task).
    pub target_radius: f64,
    /// Margin of the reward's tolerance in m; finite and non-negative. Default 0, dm_control's
    /// sparse reward (module docs).
    pub reward_margin: f64,
    /// Physics steps per environment step, each of `0.02 / substeps` s; at least 1. Default 1
    /// (dm_control's single 0.02 s step; more conserve energy better, module docs).
    pub substeps: usize,
}

impl Default for ReacherConfig {
    fn default() -> Self {
        ReacherConfig {
            task: TASKS[0].to_owned(),
            episode_length: 1000,
            action_repeat: 1,
            damping: 0.01,
            target_offset: 0.1,
            target_radius: 0.05,
            reward_margin: 0.0,
            substeps: 1,
        }
    }
}

/// The fingertip's smallest distance from the shoulder, at the wrist limit, m.
fn min_reach() -> f64 {
    let (s, c) = WRIST_LIMIT.sin_cos();
    (UPPER_LENGTH + FINGER_DISTANCE * c).hypot(FINGER_DISTANCE * s)
}

impl ReacherConfig {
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
        if self.substeps == 0 {
            return Err(Error::config(
                "substeps",
                self.substeps,
                "must be at least 1",
            ));
        }
        for (key, v) in [
            ("damping", self.damping),
            ("target_radius", self.target_radius),
            ("reward_margin", self.reward_margin),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::config(key, v, "must be finite and non-negative"));
            }
        }
        let r = 2f64.sqrt() * self.target_offset;
        let (lo, hi) = (min_reach(), MAX_REACH);
        if !(r.is_finite() && lo <= r && r <= hi) {
            return Err(Error::config(
                "target_offset",
                self.target_offset,
                format!(
                    "must put the targets in the reachable annulus: √2·offset in [{lo:.4}, {hi}] m"
                ),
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

    /// The environment as an agent runs it: [`Reacher`] under a [`TimeLimit`] of
    /// `episode_length` environment steps, under an [`ActionRepeat`] of `action_repeat`.
    pub fn make(&self) -> Result<ActionRepeat<TimeLimit<Reacher>>> {
        let env = Reacher::new(self.clone())?;
        Ok(ActionRepeat::new(
            TimeLimit::new(env, self.episode_length),
            self.action_repeat,
        ))
    }
}

/// The arm's inertial constants `α, β, δ` (module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Inertia {
    alpha: f64,
    beta: f64,
    delta: f64,
}

impl Inertia {
    fn from_xml() -> Self {
        let m1 = DEFAULT_DENSITY * capsule_volume(LINK_RADIUS, ARM_CAPSULE_LENGTH);
        let c1 = ARM_CAPSULE_LENGTH / 2.0;
        let i1 = capsule_inertia(m1, LINK_RADIUS, ARM_CAPSULE_LENGTH);
        let mh = DEFAULT_DENSITY * capsule_volume(LINK_RADIUS, HAND_CAPSULE_LENGTH);
        let ch = HAND_CAPSULE_LENGTH / 2.0;
        let mf = DEFAULT_DENSITY * sphere_volume(FINGER_RADIUS);
        let m2 = mh + mf;
        let c2 = (mh * ch + mf * FINGER_DISTANCE) / m2;
        let i2 = capsule_inertia(mh, LINK_RADIUS, HAND_CAPSULE_LENGTH)
            + mh * (ch - c2).powi(2)
            + sphere_inertia(mf, FINGER_RADIUS)
            + mf * (FINGER_DISTANCE - c2).powi(2);
        let l1 = UPPER_LENGTH;
        Inertia {
            alpha: i1 + m1 * c1 * c1 + i2 + m2 * (l1 * l1 + c2 * c2),
            beta: m2 * l1 * c2,
            delta: i2 + m2 * c2 * c2,
        }
    }

    /// `(M₁₁, M₁₂, M₂₂)` at wrist angle `q₂`.
    fn mass_matrix(&self, q2: f64) -> (f64, f64, f64) {
        let c = q2.cos();
        (
            self.alpha + 2.0 * self.beta * c,
            self.delta + self.beta * c,
            self.delta,
        )
    }
}

/// The two-link arm without a time limit (use [`ReacherConfig::make`] for episodes); the
/// module docs give the model, the observation and the rewards.
#[derive(Debug, Clone)]
pub struct Reacher {
    config: ReacherConfig,
    spec: EnvSpec,
    task: Task,
    inertia: Inertia,
    /// The wrist's soft limit.
    wrist: SoftLimit,
    near_target: Tolerance,
    /// `[q₁, q₂, q̇₁, q̇₂]`.
    s: [f64; 4],
    needs_reset: bool,
}

impl Reacher {
    /// A reacher with a validated config; it must be reset (or given a state) before `step`.
    pub fn new(config: ReacherConfig) -> Result<Self> {
        config.validate()?;
        let task = Task::from_name(&config.task).expect("validated task name");
        let inf = f64::INFINITY;
        let r = MAX_REACH;
        let spec = EnvSpec {
            name: NAME.to_owned(),
            observation: BoxSpec::new(
                vec![-1.0, -1.0, -1.0, -1.0, -r, -r, -inf, -inf],
                vec![1.0, 1.0, 1.0, 1.0, r, r, inf, inf],
            ),
            action: BoxSpec::symmetric(2, 1.0),
            state_dim: 4,
            time_limit: None,
            tasks: TASKS.iter().map(|t| (*t).to_owned()).collect(),
        };
        let near_target = Tolerance::new(
            (0.0, config.target_radius + FINGER_RADIUS),
            config.reward_margin,
            Sigmoid::Gaussian,
            0.1,
        )?;
        let inertia = Inertia::from_xml();
        // (M⁻¹)₂₂ at the reference configuration q = 0, MuJoCo's dof_invweight0.
        let (m11, m12, m22) = inertia.mass_matrix(0.0);
        let wrist = SoftLimit::new(
            (-WRIST_LIMIT, WRIST_LIMIT),
            WRIST_SOLREF,
            TIMESTEP / config.substeps as f64,
            m11 / (m11 * m22 - m12 * m12),
        );
        Ok(Reacher {
            config,
            spec,
            task,
            inertia,
            wrist,
            near_target,
            s: [0.0; 4],
            needs_reset: true,
        })
    }

    /// The config this environment was built from.
    pub fn config(&self) -> &ReacherConfig {
        &self.config
    }

    /// The state `[q₁, q₂, q̇₁, q̇₂]` (the same as [`Env::state`]).
    pub fn physics_state(&self) -> [f64; 4] {
        self.s
    }

    /// The fingertip position in m.
    pub fn fingertip(&self) -> [f64; 2] {
        fingertip(self.s[0], self.s[1])
    }

    /// The current task's target position in m, `None` for `reward_free`.
    pub fn target(&self) -> Option<[f64; 2]> {
        self.task.target(self.config.target_offset)
    }

    /// Kinetic energy `½ q̇ᵀ M(q) q̇` in J, the arm's only energy.
    pub fn energy(&self) -> f64 {
        let [_, q2, v1, v2] = self.s;
        let (m11, m12, m22) = self.inertia.mass_matrix(q2);
        0.5 * (m11 * v1 * v1 + 2.0 * m12 * v1 * v2 + m22 * v2 * v2)
    }

    /// One environment step: `substeps` semi-implicit Euler steps with implicit damping and
    /// the wrist's soft limit (module docs).
    fn integrate(&self, mut s: [f64; 4], tau: [f64; 2]) -> [f64; 4] {
        let h = TIMESTEP / self.config.substeps as f64;
        for _ in 0..self.config.substeps {
            s = self.substep(s, tau, h);
        }
        s
    }

    fn substep(&self, s: [f64; 4], tau: [f64; 2], dt: f64) -> [f64; 4] {
        let [q1, q2, v1, v2] = s;
        let b = self.config.damping;
        let (m11, m12, m22) = self.inertia.mass_matrix(q2);
        let h = self.inertia.beta * q2.sin();
        let c1 = -h * (2.0 * v1 * v2 + v2 * v2);
        let c2 = h * v1 * v1;
        // The limit's force from the unconstrained acceleration M⁻¹ (τ − c − b q̇).
        let det = m11 * m22 - m12 * m12;
        let (g1, g2) = (tau[0] - c1 - b * v1, tau[1] - c2 - b * v2);
        let a2 = (m11 * g2 - m12 * g1) / det;
        let f = self.wrist.force(q2, v2, a2, m11 / det);
        let r1 = m11 * v1 + m12 * v2 + dt * (tau[0] - c1);
        let r2 = m12 * v1 + m22 * v2 + dt * (tau[1] - c2 + f);
        let (a11, a22) = (m11 + dt * b, m22 + dt * b);
        let det = a11 * a22 - m12 * m12;
        let (v1, v2) = ((a22 * r1 - m12 * r2) / det, (a11 * r2 - m12 * r1) / det);
        [q1 + dt * v1, q2 + dt * v2, v1, v2]
    }

    fn write_obs(&self, obs: &mut [f64]) {
        let [q1, q2, v1, v2] = self.s;
        let (s1, c1) = q1.sin_cos();
        let (s2, c2) = q2.sin_cos();
        let tip = self.fingertip();
        obs.copy_from_slice(&[c1, s1, c2, s2, tip[0], tip[1], v1, v2]);
    }
}

/// The fingertip at joint angles `(q₁, q₂)`.
fn fingertip(q1: f64, q2: f64) -> [f64; 2] {
    let (s1, c1) = q1.sin_cos();
    let (s12, c12) = (q1 + q2).sin_cos();
    [
        UPPER_LENGTH * c1 + FINGER_DISTANCE * c12,
        UPPER_LENGTH * s1 + FINGER_DISTANCE * s12,
    ]
}

impl Env for Reacher {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut dyn RngCore, obs: &mut [f64]) -> Result<()> {
        assert_eq!(obs.len(), 8, "reacher: obs buffer must have length 8");
        let q1 = uniform(rng, -PI, PI);
        let q2 = uniform(rng, -WRIST_LIMIT, WRIST_LIMIT);
        self.s = [q1, q2, 0.0, 0.0];
        self.needs_reset = false;
        self.write_obs(obs);
        Ok(())
    }

    fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOutcome> {
        assert_eq!(obs.len(), 8, "reacher: obs buffer must have length 8");
        self.spec.action.check_action(action)?;
        if self.needs_reset {
            return Err(Error::NeedsReset);
        }
        self.s = self.integrate(self.s, [GEAR * action[0], GEAR * action[1]]);
        self.write_obs(obs);
        let reward = match self.target() {
            None => 0.0,
            Some(t) => self.near_target.eval((obs[4] - t[0]).hypot(obs[5] - t[1])),
        };
        Ok(StepOutcome {
            reward,
            terminated: false,
            truncated: false,
        })
    }

    fn state(&self, out: &mut [f64]) {
        assert_eq!(out.len(), 4, "reacher: state buffer must have length 4");
        out.copy_from_slice(&self.s);
    }

    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        assert_eq!(state.len(), 4, "reacher: state must have length 4");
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

    fn env(task: &str) -> Reacher {
        Reacher::new(ReacherConfig {
            task: task.into(),
            ..Default::default()
        })
        .unwrap()
    }

    /// Joint angles that put the fingertip on `p` (elbow with `q₂ >= 0`).
    fn inverse_kinematics(p: [f64; 2]) -> [f64; 2] {
        let (l1, lf) = (UPPER_LENGTH, FINGER_DISTANCE);
        let r2 = p[0] * p[0] + p[1] * p[1];
        let q2 = ((r2 - l1 * l1 - lf * lf) / (2.0 * l1 * lf)).acos();
        let q1 = p[1].atan2(p[0]) - (lf * q2.sin()).atan2(l1 + lf * q2.cos());
        [q1, q2]
    }

    #[test]
    fn contract_raw_and_wrapped_for_every_task() {
        check_env_contract(|| Box::new(env("reward_free")));
        for task in TASKS {
            let config = ReacherConfig {
                task: task.into(),
                reward_margin: 0.05,
                ..Default::default()
            };
            check_env_contract(move || Box::new(config.make().unwrap()));
        }
        let repeated = ReacherConfig {
            task: "reach_top_left".into(),
            action_repeat: 4,
            episode_length: 60,
            ..Default::default()
        };
        check_env_contract(move || Box::new(repeated.make().unwrap()));
    }

    #[test]
    fn masses_follow_the_default_density() {
        let i = Inertia::from_xml();
        // M₂₂ = δ = I₂ + m₂ c₂²: link 2's inertia about the wrist.
        let m2 = 1000.0 * (capsule_volume(0.01, 0.1) + sphere_volume(0.01));
        assert!((m2 - 0.039794).abs() < 1e-5, "{m2}");
        assert!(i.delta > m2 * 0.05f64.powi(2) && i.delta < m2 * 0.12f64.powi(2));
        assert!((min_reach() - 0.24 * (10f64.to_radians()).sin()).abs() < 1e-12);
    }

    /// Largest relative change of the kinetic energy over `steps` steps of an arm spinning
    /// freely at `speed` rad/s.
    fn undamped_energy_change(substeps: usize, speed: f64, steps: usize) -> (f64, f64) {
        let mut e = Reacher::new(ReacherConfig {
            damping: 0.0,
            substeps,
            ..Default::default()
        })
        .unwrap();
        // Spinning with the wrist bent: the wrist swings about straight, away from its limits.
        e.set_state(&[0.3, 0.5, speed, 0.0]).unwrap();
        let e0 = e.energy();
        let mut obs = [0.0; 8];
        let mut max_dev: f64 = 0.0;
        let mut min_q2 = f64::INFINITY;
        for _ in 0..steps {
            e.step(&[0.0, 0.0], &mut obs).unwrap();
            max_dev = max_dev.max((e.energy() - e0).abs() / e0);
            min_q2 = min_q2.min(e.physics_state()[1]);
            assert!(e.physics_state()[1].abs() < WRIST_LIMIT - 0.1);
        }
        (max_dev, min_q2)
    }

    #[test]
    fn energy_is_conserved_without_damping_and_control() {
        // dm_control's step, a slow arm over 3 s.
        let (slow, min_q2) = undamped_energy_change(1, 1.0, 150);
        // A fast arm over 5 s: first-order convergence in the step.
        let (dev1, _) = undamped_energy_change(1, 5.0, 250);
        let (dev10, _) = undamped_energy_change(10, 5.0, 250);
        let (dev100, _) = undamped_energy_change(100, 5.0, 250);
        eprintln!(
            "reacher, undamped: |ΔE|/E <= {slow:.4} (1 rad/s, 3 s); at 5 rad/s over 5 s \
             {dev1:.4} (1 substep), {dev10:.4} (10), {dev100:.4} (100)"
        );
        assert!(slow < 0.04, "energy changed by {slow} of itself");
        assert!(min_q2 < 0.0, "the wrist did not swing: {min_q2}");
        assert!(
            dev100 < 0.15 * dev10 && dev10 < 0.15 * dev1,
            "{dev1} {dev10} {dev100}"
        );
        assert!(dev10 < 0.06, "{dev10}");
    }

    #[test]
    fn energy_decreases_with_damping() {
        let mut e = env("reward_free");
        e.set_state(&[0.3, 0.5, 5.0, 0.0]).unwrap();
        let e0 = e.energy();
        let mut obs = [0.0; 8];
        for _ in 0..250 {
            e.step(&[0.0, 0.0], &mut obs).unwrap();
        }
        assert!(e.energy() < 0.5 * e0, "{e0} -> {}", e.energy());
    }

    #[test]
    fn torques_turn_the_joints_their_way_and_rest_stays_rest() {
        let mut obs = [0.0; 8];
        let mut e = env("reward_free");
        e.set_state(&[0.0, 0.0, 0.0, 0.0]).unwrap();
        e.step(&[1.0, 0.0], &mut obs).unwrap();
        // The shoulder turns counter-clockwise: the fingertip moves towards +y.
        assert!(obs[6] > 0.0 && obs[5] > 0.0, "{obs:?}");
        e.set_state(&[0.0, 0.0, 0.0, 0.0]).unwrap();
        e.step(&[0.0, -1.0], &mut obs).unwrap();
        assert!(obs[7] < 0.0 && obs[3] < 0.0, "{obs:?}");
        // At rest with no torque nothing moves.
        e.set_state(&[1.0, -0.7, 0.0, 0.0]).unwrap();
        for _ in 0..100 {
            e.step(&[0.0, 0.0], &mut obs).unwrap();
        }
        assert_eq!(e.physics_state(), [1.0, -0.7, 0.0, 0.0]);
    }

    #[test]
    fn the_wrist_limit_stops_the_hand_softly() {
        let mut e = env("reward_free");
        e.set_state(&[0.0, WRIST_LIMIT - 0.05, 0.0, 5.0]).unwrap();
        let mut obs = [0.0; 8];
        let mut max_q2: f64 = 0.0;
        for _ in 0..50 {
            e.step(&[0.0, 1.0], &mut obs).unwrap();
            max_q2 = max_q2.max(e.physics_state()[1]);
        }
        // Driven into the limit at 5 rad/s and held there by full torque, the wrist sinks in
        // by some degrees (MuJoCo too: its soft limit has a 0.04 s time constant at this step,
        // and the wrist's inverse inertia is large) and comes to rest where the limit's force
        // balances the torque, `r = (1 − d)/d · a₀ / (K d)` ≈ 0.08 rad past it.
        let [_, q2, _, v2] = e.physics_state();
        assert!(
            max_q2 > WRIST_LIMIT && max_q2 < WRIST_LIMIT + 0.2,
            "{max_q2}"
        );
        assert!(
            q2 > WRIST_LIMIT && q2 < WRIST_LIMIT + 0.12 && v2.abs() < 1e-3,
            "{q2} {v2}"
        );
        // Torque the other way frees it; the limit never pulls.
        for _ in 0..5 {
            e.step(&[0.0, -1.0], &mut obs).unwrap();
        }
        assert!(e.physics_state()[1] < WRIST_LIMIT && obs[7] < 0.0);
        assert!(e.set_state(&[0.0, 2.8, 0.0, 0.0]).is_ok());
    }

    #[test]
    fn rewards_by_hand() {
        let mut obs = [0.0; 8];
        for (task, target) in [
            ("reach_top_left", [-0.1, 0.1]),
            ("reach_top_right", [0.1, 0.1]),
            ("reach_bottom_left", [-0.1, -0.1]),
            ("reach_bottom_right", [0.1, -0.1]),
        ] {
            let mut e = env(task);
            assert_eq!(e.target(), Some(target));
            let [q1, q2] = inverse_kinematics(target);
            e.set_state(&[q1, q2, 0.0, 0.0]).unwrap();
            assert_eq!(e.step(&[0.0, 0.0], &mut obs).unwrap().reward, 1.0, "{task}");
            assert!((obs[4] - target[0]).hypot(obs[5] - target[1]) < 1e-12);
            // The opposite target is 0.28 away: reward 0.
            let [q1, q2] = inverse_kinematics([-target[0], -target[1]]);
            e.set_state(&[q1, q2, 0.0, 0.0]).unwrap();
            assert_eq!(e.step(&[0.0, 0.0], &mut obs).unwrap().reward, 0.0, "{task}");
            // The sphere surfaces touch up to 0.06 from the target's centre.
            let [q1, q2] = inverse_kinematics([target[0] * 1.4, target[1]]);
            e.set_state(&[q1, q2, 0.0, 0.0]).unwrap();
            assert_eq!(e.step(&[0.0, 0.0], &mut obs).unwrap().reward, 1.0, "{task}");
            let [q1, q2] = inverse_kinematics([target[0] * 1.61, target[1]]);
            e.set_state(&[q1, q2, 0.0, 0.0]).unwrap();
            assert_eq!(e.step(&[0.0, 0.0], &mut obs).unwrap().reward, 0.0, "{task}");
        }
        // With a margin, distance 0.06 + margin gives the value at the margin, 0.1.
        let mut e = Reacher::new(ReacherConfig {
            task: "reach_top_right".into(),
            reward_margin: 0.05,
            ..Default::default()
        })
        .unwrap();
        let [q1, q2] = inverse_kinematics([0.1 + 0.11, 0.1]);
        e.set_state(&[q1, q2, 0.0, 0.0]).unwrap();
        let r = e.step(&[0.0, 0.0], &mut obs).unwrap().reward;
        assert!((r - 0.1).abs() < 1e-9, "{r}");
        e.set_task("reward_free").unwrap();
        assert_eq!(e.target(), None);
        assert_eq!(e.step(&[0.0, 0.0], &mut obs).unwrap().reward, 0.0);
    }

    /// A joint-space PD controller towards the inverse-kinematics solution holds the fingertip
    /// on each target: every task is solvable at this torque limit.
    #[test]
    fn a_pd_controller_reaches_every_target() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut obs = [0.0; 8];
        for task in &TASKS[1..] {
            let mut e = env(task);
            let goal = inverse_kinematics(e.target().unwrap());
            for _ in 0..3 {
                e.reset(&mut rng, &mut obs).unwrap();
                let mut tail = 0.0;
                for t in 0..300 {
                    let [q1, q2, v1, v2] = e.physics_state();
                    // The shoulder's error wrapped into (-π, π].
                    let d1 = (goal[0] - q1 + PI).rem_euclid(2.0 * PI) - PI;
                    let u = [
                        (4.0 * d1 - 0.3 * v1).clamp(-1.0, 1.0),
                        (2.0 * (goal[1] - q2) - 0.1 * v2).clamp(-1.0, 1.0),
                    ];
                    let r = e.step(&u, &mut obs).unwrap().reward;
                    if t >= 250 {
                        tail += r;
                    }
                }
                assert_eq!(tail, 50.0, "{task}: {obs:?}");
            }
        }
    }

    #[test]
    fn reset_covers_the_joint_ranges_at_rest() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut e = env("reach_top_left");
        let mut obs = [0.0; 8];
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for _ in 0..500 {
            e.reset(&mut rng, &mut obs).unwrap();
            let [q1, q2, v1, v2] = e.physics_state();
            assert_eq!((v1, v2), (0.0, 0.0));
            for (i, q) in [q1, q2].into_iter().enumerate() {
                lo[i] = lo[i].min(q);
                hi[i] = hi[i].max(q);
            }
        }
        assert!(lo[0] < -3.0 && hi[0] > 3.0 && lo[1] < -2.6 && hi[1] > 2.6);
        assert!(lo[1] >= -WRIST_LIMIT && hi[1] <= WRIST_LIMIT);
    }

    #[test]
    fn config_validation_names_the_key_and_toml_round_trips() {
        for (config, key) in [
            (
                ReacherConfig {
                    episode_length: 0,
                    ..Default::default()
                },
                "`episode_length`",
            ),
            (
                ReacherConfig {
                    action_repeat: 0,
                    ..Default::default()
                },
                "`action_repeat`",
            ),
            (
                ReacherConfig {
                    damping: -0.1,
                    ..Default::default()
                },
                "`damping`",
            ),
            (
                ReacherConfig {
                    target_offset: 0.2,
                    ..Default::default()
                },
                "`target_offset`",
            ),
            (
                ReacherConfig {
                    target_offset: 0.01,
                    ..Default::default()
                },
                "`target_offset`",
            ),
            (
                ReacherConfig {
                    target_radius: f64::NAN,
                    ..Default::default()
                },
                "`target_radius`",
            ),
            (
                ReacherConfig {
                    reward_margin: -1.0,
                    ..Default::default()
                },
                "`reward_margin`",
            ),
            (
                ReacherConfig {
                    substeps: 0,
                    ..Default::default()
                },
                "`substeps`",
            ),
            (
                ReacherConfig {
                    task: "reach_center".into(),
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
        assert!(err.contains("reach_top_left, reach_top_right"), "{err}");
        let text = toml::to_string(&ReacherConfig::default()).unwrap();
        assert_eq!(
            toml::from_str::<ReacherConfig>(&text).unwrap(),
            ReacherConfig::default()
        );
        assert!(toml::from_str::<ReacherConfig>("margin = 0.1")
            .unwrap_err()
            .to_string()
            .contains("margin"));
    }
}
