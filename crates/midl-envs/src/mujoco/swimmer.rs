//! Gymnasium's Swimmer-v5 (`gymnasium/envs/mujoco/swimmer_v5.py`, model
//! `gymnasium/envs/mujoco/assets/swimmer.xml` from the gymnasium 1.4.0 wheel), the domain of
//! the MIDL paper's model-accuracy study (Table 2), with Gymnasium's default arguments.
//!
//! - Physics: RK4 at 0.01 s, `frame_skip` 4, so a control step is 0.04 s and runs 4
//!   `mj_step`s then `mj_rnePostConstraint` (Gymnasium's `do_simulation`, not dm_control's
//!   legacy step); episodes of 1000 steps (the registered `max_episode_steps`).
//! - Action (2): the two motors, control range [-1, 1], used as given.
//! - Observation (8): qpos without the two sliders (free_body_rot, motor1_rot, motor2_rot),
//!   then qvel (slider1, slider2, free_body_rot, motor1_rot, motor2_rot)
//!   (`exclude_current_positions_from_observation=True`).
//! - Initial state: `mj_resetData`, then qpos = qpos0 + U(-0.1, 0.1) and qvel = U(-0.1, 0.1)
//!   per coordinate (`reset_noise_scale` 0.1), then `mj_forward`.
//! - Reward (task `forward`): (x after − x before)/0.04 − 1e-4·Σ action², x = `qpos[0]`
//!   (`forward_reward_weight` 1, `ctrl_cost_weight` 1e-4). Never terminates.

use rand::RngCore;

use super::physics::{Physics, StepScheme};
use super::{Domain, DomainInfo};
use crate::sample::uniform;

/// `forward_reward_weight`.
const FORWARD_REWARD_WEIGHT: f64 = 1.0;
/// `ctrl_cost_weight`.
const CTRL_COST_WEIGHT: f64 = 1e-4;
/// `reset_noise_scale`.
const RESET_NOISE_SCALE: f64 = 0.1;

/// What `midl envs list` shows and the environment is built from. The model path is relative
/// to the dm_control folder: Gymnasium's package sits beside dm_control's, in `.mujoco/` as
/// in an installed Python environment.
pub(crate) const INFO: DomainInfo = DomainInfo {
    name: "swimmer",
    model: "../gymnasium/envs/mujoco/assets/swimmer.xml",
    tasks: crate::registry::SWIMMER_TASKS,
    control_timestep: 0.04,
    time_limit_seconds: 40.0,
    obs_dim: 8,
    action_dim: 2,
};

/// Swimmer-v5's task logic.
#[derive(Debug)]
pub(crate) struct Swimmer;

impl Swimmer {
    /// The task logic; switches `physics` to Gymnasium's stepping.
    pub(crate) fn new(physics: &mut Physics) -> Self {
        physics.scheme = StepScheme::Gymnasium;
        Swimmer
    }
}

impl Domain for Swimmer {
    fn info(&self) -> &'static DomainInfo {
        &INFO
    }

    fn obs_names(&self) -> Vec<String> {
        let mut names: Vec<String> = ["free_body_rot", "motor1_rot", "motor2_rot"]
            .iter()
            .map(|j| format!("qpos.{j}"))
            .collect();
        for j in [
            "slider1",
            "slider2",
            "free_body_rot",
            "motor1_rot",
            "motor2_rot",
        ] {
            names.push(format!("qvel.{j}"));
        }
        names
    }

    fn initialize_episode(&self, physics: &mut Physics, rng: &mut dyn RngCore, _task: usize) {
        let (lo, hi) = (-RESET_NOISE_SCALE, RESET_NOISE_SCALE);
        // mj_resetData has just put qpos at qpos0 (Gymnasium's `init_qpos`) and qvel at 0.
        for q in physics.data.qpos_mut() {
            *q += uniform(rng, lo, hi);
        }
        for v in physics.data.qvel_mut() {
            *v += uniform(rng, lo, hi);
        }
    }

    fn observe(&self, physics: &Physics, obs: &mut [f64]) {
        let qpos = physics.data.qpos();
        let n = qpos.len() - 2;
        obs[..n].copy_from_slice(&qpos[2..]);
        obs[n..].copy_from_slice(physics.data.qvel());
    }

    fn reward(&self, physics: &Physics, _task: usize) -> f64 {
        let x_velocity = (physics.data.qpos()[0] - physics.qpos0_before) / physics.control_dt();
        let ctrl = physics.data.ctrl();
        let ctrl_cost = CTRL_COST_WEIGHT * ctrl.iter().map(|a| a * a).sum::<f64>();
        FORWARD_REWARD_WEIGHT * x_velocity - ctrl_cost
    }
}
