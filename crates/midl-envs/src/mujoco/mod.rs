//! DeepMind Control domains on real MuJoCo 3.17.0 (feature `mujoco`), with the task logic
//! (observations, rewards, initial states) written in Rust from dm_control 1.0.50's published
//! definitions and URLB's custom tasks (`rl-facts.md` §2–3).
//!
//! The model files are dm_control's own XMLs, read at run time from the folder that
//! `cargo xtask setup-mujoco` unpacks (`.mujoco/dm_control` of the workspace) or from
//! `$MIDL_DM_CONTROL_DIR`; nothing of them is committed. The physics is stepped exactly as
//! dm_control steps it ([`Physics`]), so that a rollout from the same physics state with the
//! same actions gives dm_control's observations and rewards (the golden tests check it).
//!
//! Domains: [`walker`] (stand, walk, run, flip), [`quadruped`] (walk, run, stand, jump),
//! [`jaco`] (URLB's reach_top_left, reach_top_right, reach_bottom_left, reach_bottom_right),
//! [`humanoid`] (stand, walk, run), and Gymnasium's Swimmer-v5 as [`swimmer`] (forward). Each domain documents its observation layout.
//! Actions are in `[-1, 1]` per coordinate and mapped affinely onto the actuators' control
//! ranges, as URLB's `action_scale` wrapper does; the episode is truncated at dm_control's
//! time limit; `step` allocates nothing (MuJoCo's own arena aside).
//!
//! ```no_run
//! use midl_envs::{mujoco, Env};
//! use rand::SeedableRng;
//!
//! let mut env = mujoco::make("walker", "walk")?;
//! let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
//! let mut obs = vec![0.0; env.obs_dim()];
//! env.reset(&mut rng, &mut obs)?;
//! let out = env.step(&[0.0; 6], &mut obs)?;
//! assert!(out.reward >= 0.0 && out.reward <= 1.0);
//! # Ok::<(), mujoco::MujocoError>(())
//! ```

pub mod humanoid;
pub mod jaco;
mod physics;
pub mod quadruped;
mod rollout;
pub mod swimmer;
pub mod walker;

use rand::RngCore;

pub use physics::{assets_dir, Physics, StepScheme, ASSETS_ENV};
pub use rollout::{parse_actions_csv, rollout, InitState, PropPose, Trajectory};

use crate::{BoxSpec, Env, EnvSpec, Error, Result, StepOutcome};

/// Why a DeepMind Control environment could not be built or run.
#[derive(Debug, thiserror::Error)]
pub enum MujocoError {
    /// Neither `$MIDL_DM_CONTROL_DIR` nor a built-in folder says where the models are.
    #[error(
        "no folder of dm_control model files is known: set MIDL_DM_CONTROL_DIR, or build midl \
         in its workspace after running `cargo xtask setup-mujoco`"
    )]
    NoAssetsDir,
    /// The model file is not where it should be.
    #[error(
        "dm_control's model file {} is missing; run `cargo xtask setup-mujoco` in the midl \
         workspace (or point MIDL_DM_CONTROL_DIR at a folder holding dm_control's suite/)",
        path.display()
    )]
    MissingModel {
        /// The file that was looked for.
        path: std::path::PathBuf,
    },
    /// MuJoCo refused the model file.
    #[error("MuJoCo could not load {}: {message}", path.display())]
    Load {
        /// The model file.
        path: std::path::PathBuf,
        /// MuJoCo's message.
        message: String,
    },
    /// The control timestep is not a whole number of physics steps.
    #[error(
        "control timestep {control} s is not a whole multiple of the physics timestep {physics} s"
    )]
    Timestep {
        /// Seconds per action.
        control: f64,
        /// Seconds per physics step.
        physics: f64,
    },
    /// A domain name that is not one of [`domains`].
    #[error("unknown domain `{name}`; valid domains: {}", valid.join(", "))]
    UnknownDomain {
        /// The name that was asked for.
        name: String,
        /// Every domain there is.
        valid: Vec<String>,
    },
    /// Bad input to a step, a reset, a task choice, or a rollout file.
    #[error(transparent)]
    Env(#[from] Error),
    /// A rollout file (actions CSV, initial-state JSON) that cannot be read.
    #[error("{0}")]
    Input(String),
}

/// The constants of a domain: its model file and what the environment looks like.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DomainInfo {
    /// The domain's name (`walker`).
    pub name: &'static str,
    /// The model file, relative to the dm_control folder (`suite/walker.xml`).
    pub model: &'static str,
    /// Its tasks; the first is the default.
    pub tasks: &'static [&'static str],
    /// Seconds of simulated time per action (dm_control's `_CONTROL_TIMESTEP`).
    pub control_timestep: f64,
    /// Seconds per episode (dm_control's `_DEFAULT_TIME_LIMIT`).
    pub time_limit_seconds: f64,
    /// Number of observation coordinates.
    pub obs_dim: usize,
    /// Number of action coordinates.
    pub action_dim: usize,
}

impl DomainInfo {
    /// Steps per episode: the time limit over the control timestep, as dm_control counts it.
    pub fn episode_steps(&self) -> usize {
        (self.time_limit_seconds / self.control_timestep).round() as usize
    }
}

/// Every domain there is, in the order `midl envs list` prints them.
pub fn domains() -> &'static [DomainInfo] {
    &[
        walker::INFO,
        quadruped::INFO,
        jaco::INFO,
        humanoid::INFO,
        swimmer::INFO,
    ]
}

/// A domain's task logic: what dm_control's `Task` subclass does, on top of the physics.
trait Domain: Send + std::fmt::Debug {
    /// The domain's constants.
    fn info(&self) -> &'static DomainInfo;
    /// A name per observation coordinate, in order.
    fn obs_names(&self) -> Vec<String>;
    /// Sets the initial state of task `task` (an index into `info().tasks`) after
    /// `mj_resetData` (dm_control's `initialize_episode`).
    fn initialize_episode(&self, physics: &mut Physics, rng: &mut dyn RngCore, task: usize);
    /// Writes the flat observation (obs_dim).
    fn observe(&self, physics: &Physics, obs: &mut [f64]);
    /// The reward of task `task` (an index into `info().tasks`) in the current state.
    fn reward(&self, physics: &Physics, task: usize) -> f64;
    /// Where the prop's free joint starts in qpos, for a domain with a prop (jaco's brick)
    /// whose pose an initial state may give separately.
    fn prop_qpos(&self) -> Option<usize> {
        None
    }
}

/// A DeepMind Control environment: a domain's physics and task logic behind [`Env`].
///
/// State layout (`state`/`set_state`): `[steps taken this episode, MuJoCo state]` with the
/// MuJoCo state as `mj_getState` writes time, qpos, qvel, act and the solver's warm start.
#[derive(Debug)]
pub struct DmcEnv {
    physics: Physics,
    domain: Box<dyn Domain>,
    spec: EnvSpec,
    task: usize,
    time_limit: usize,
    steps: usize,
    needs_reset: bool,
    /// Per actuator: control = shift + scale·action (URLB's `action_scale` to [-1, 1]).
    scale: Vec<f64>,
    shift: Vec<f64>,
    /// The controls of the current step, reused.
    ctrl: Vec<f64>,
}

/// Builds the environment of `domain` with `task` selected.
pub fn make(domain: &str, task: &str) -> std::result::Result<DmcEnv, MujocoError> {
    let info =
        domains()
            .iter()
            .find(|d| d.name == domain)
            .ok_or_else(|| MujocoError::UnknownDomain {
                name: domain.to_owned(),
                valid: domains().iter().map(|d| d.name.to_owned()).collect(),
            })?;
    let model = match info.name {
        "quadruped" => quadruped::model()?,
        "jaco" => jaco::model()?,
        _ => physics::load_model(info.model)?,
    };
    let mut physics = Physics::new(&model, info.control_timestep)?;
    let logic: Box<dyn Domain> = match info.name {
        "walker" => Box::new(walker::Walker::new(&physics)),
        "quadruped" => Box::new(quadruped::Quadruped::new(&physics)),
        "jaco" => Box::new(jaco::Jaco::new(&physics)),
        "humanoid" => Box::new(humanoid::Humanoid::new(&physics)),
        "swimmer" => Box::new(swimmer::Swimmer::new(&mut physics)),
        other => unreachable!("domain `{other}` is listed but not built"),
    };
    let mut env = DmcEnv::new(physics, logic);
    env.set_task(task)?;
    Ok(env)
}

impl DmcEnv {
    fn new(physics: Physics, domain: Box<dyn Domain>) -> Self {
        let info = domain.info();
        let model = physics.model();
        let nu = model.ffi().nu as usize;
        assert_eq!(nu, info.action_dim, "{}: actuator count", info.name);
        let (mut scale, mut shift) = (Vec::with_capacity(nu), Vec::with_capacity(nu));
        for (range, &limited) in model
            .actuator_ctrlrange()
            .iter()
            .zip(model.actuator_ctrllimited())
        {
            assert!(
                limited,
                "{}: every actuator must have a control range",
                info.name
            );
            // dm_control's action_scale wrapper: scale = (max - min)/(1 - (-1)),
            // shift = min - (-1)·scale.
            let s = (range[1] - range[0]) / 2.0;
            scale.push(s);
            shift.push(range[0] + s);
        }
        let state_dim = 1 + physics.state_len();
        let spec = EnvSpec {
            name: info.name.to_owned(),
            observation: BoxSpec::unbounded(info.obs_dim),
            action: BoxSpec::symmetric(nu, 1.0),
            state_dim,
            time_limit: Some(info.episode_steps()),
            tasks: info.tasks.iter().map(|t| (*t).to_owned()).collect(),
        };
        DmcEnv {
            time_limit: info.episode_steps(),
            physics,
            domain,
            spec,
            task: 0,
            steps: 0,
            needs_reset: true,
            ctrl: vec![0.0; nu],
            scale,
            shift,
        }
    }

    /// A name per observation coordinate, in the documented order (`orientations.torso.xx`, …).
    pub fn obs_names(&self) -> Vec<String> {
        self.domain.obs_names()
    }

    /// The physics, for reading the simulation directly.
    pub fn physics(&self) -> &Physics {
        &self.physics
    }

    /// Starts an episode from a given physics state instead of a random one, as dm_control's
    /// `reset_context` leaves it: the data reset, then qpos (with the prop's pose, if given
    /// separately) and qvel set, then `mj_forward`. Writes the observation.
    ///
    /// obs: (observation dim).
    pub fn reset_to(&mut self, init: &InitState, obs: &mut [f64]) -> Result<()> {
        let model = self.physics.model().ffi();
        let (nq, nv) = (model.nq as usize, model.nv as usize);
        let qpos = init.full_qpos(nq, nv, self.domain.info().name, self.domain.prop_qpos())?;
        self.physics.reset_to(&qpos, &init.qvel);
        self.start_episode(obs);
        Ok(())
    }

    fn start_episode(&mut self, obs: &mut [f64]) {
        self.steps = 0;
        self.needs_reset = false;
        self.observe(obs);
    }

    #[track_caller]
    fn observe(&self, obs: &mut [f64]) {
        assert_eq!(
            obs.len(),
            self.spec.observation.dim(),
            "observation buffer length"
        );
        self.domain.observe(&self.physics, obs);
    }
}

impl Env for DmcEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut dyn RngCore, obs: &mut [f64]) -> Result<()> {
        self.physics.reset_data();
        self.domain
            .initialize_episode(&mut self.physics, rng, self.task);
        self.physics.after_reset();
        self.start_episode(obs);
        Ok(())
    }

    fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOutcome> {
        if self.needs_reset {
            return Err(Error::NeedsReset);
        }
        self.spec.action.check_action(action)?;
        for (((c, &a), &s), &b) in self
            .ctrl
            .iter_mut()
            .zip(action)
            .zip(&self.scale)
            .zip(&self.shift)
        {
            *c = b + a * s;
        }
        self.physics.step(&self.ctrl);
        self.steps += 1;
        let reward = self.domain.reward(&self.physics, self.task);
        self.observe(obs);
        let truncated = self.steps >= self.time_limit;
        self.needs_reset = truncated;
        Ok(StepOutcome {
            reward,
            terminated: false,
            truncated,
        })
    }

    fn state(&self, out: &mut [f64]) {
        assert_eq!(out.len(), self.spec.state_dim, "state buffer length");
        out[0] = self.steps as f64;
        self.physics.read_state(&mut out[1..]);
    }

    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        assert_eq!(state.len(), self.spec.state_dim, "state length");
        if let Some(index) = state.iter().position(|v| !v.is_finite()) {
            return Err(Error::InvalidState {
                index,
                value: state[index],
                reason: "not a finite number".into(),
            });
        }
        let steps = state[0];
        if !(steps >= 0.0 && steps <= self.time_limit as f64 && steps.fract() == 0.0) {
            return Err(Error::InvalidState {
                index: 0,
                value: steps,
                reason: format!(
                    "the step count must be a whole number in [0, {}]",
                    self.time_limit
                ),
            });
        }
        self.physics.write_state(&state[1..]);
        self.steps = steps as usize;
        self.needs_reset = self.steps >= self.time_limit;
        Ok(())
    }

    fn task(&self) -> &str {
        &self.spec.tasks[self.task]
    }

    fn set_task(&mut self, name: &str) -> Result<()> {
        match self.spec.tasks.iter().position(|t| t == name) {
            Some(i) => {
                self.task = i;
                Ok(())
            }
            None => Err(self.spec.unknown_task(name)),
        }
    }
}
