//! The planar walker of DeepMind Control (dm_control `suite/walker.py`, model `walker.xml`)
//! with the suite's stand, walk and run tasks and URLB's flip (`rl-facts.md` §2.3).
//!
//! - Physics: timestep 0.0025 s, control timestep 0.025 s, so 10 physics steps per action;
//!   episodes of 25 s = 1000 steps.
//! - Action (6): the motors right_hip, right_knee, right_ankle, left_hip, left_knee,
//!   left_ankle, whose control range is already [-1, 1].
//! - Observation (24), in dm_control's order: `orientations` (14) = the `xx` and `xz` entries
//!   of the world orientation matrix of each body but the world (torso, right_thigh,
//!   right_leg, right_foot, left_thigh, left_leg, left_foot), `height` (1) = the torso's world
//!   z, `velocity` (9) = qvel (rootz, rootx, rooty, right_hip, right_knee, right_ankle,
//!   left_hip, left_knee, left_ankle).
//! - Initial state: every limited hinge uniform in its range, the unlimited rooty hinge
//!   uniform in [-π, π], rootz and rootx at 0, velocities 0 (`randomize_limited_and_rotational_joints`).
//! - Rewards, with `tol` dm_control's tolerance: standing = tol(torso height, (1.2, ∞),
//!   margin 0.6), upright = (1 + torso zz)/2, stand = (3·standing + upright)/4;
//!   walk and run: stand·(5·move + 1)/6 with move = tol(subtree COM x-velocity, (v, ∞),
//!   margin v/2, value 0.5, linear), v = 1 (walk) or 8 (run); flip: the same with
//!   move = tol(torso subtree angular momentum about y, (5, ∞), margin 5, value 0, linear).

use rand::RngCore;

use super::physics::Physics;
use super::{Domain, DomainInfo};
use crate::tolerance::{Sigmoid, Tolerance, DEFAULT_VALUE_AT_MARGIN};

/// Torso height above which `standing` is 1 (`_STAND_HEIGHT`).
const STAND_HEIGHT: f64 = 1.2;
/// Target speed of walk (`_WALK_SPEED`), m/s.
const WALK_SPEED: f64 = 1.0;
/// Target speed of run (`_RUN_SPEED`), m/s.
const RUN_SPEED: f64 = 8.0;
/// Target angular momentum of URLB's flip (`_SPIN_SPEED`).
const SPIN_SPEED: f64 = 5.0;

/// What `midl envs list` shows and the environment is built from.
pub(crate) const INFO: DomainInfo = DomainInfo {
    name: "walker",
    model: "suite/walker.xml",
    tasks: crate::registry::WALKER_TASKS,
    control_timestep: 0.025,
    time_limit_seconds: 25.0,
    obs_dim: 24,
    action_dim: 6,
};

/// The walker's task logic, with the ids it reads resolved once.
#[derive(Debug)]
pub(crate) struct Walker {
    /// Body id of the torso.
    torso: usize,
    /// Start of the `torso_subtreelinvel` sensor in sensordata.
    subtreelinvel: usize,
    /// tol(torso height, (1.2, ∞), margin 0.6), Gaussian with 0.1 at the margin.
    standing: Tolerance,
    /// walk's move term: tol(x-velocity, (1, ∞), margin 0.5, 0.5 at the margin, linear).
    walk: Tolerance,
    /// run's move term: tol(x-velocity, (8, ∞), margin 4, 0.5 at the margin, linear).
    run: Tolerance,
    /// flip's move term: tol(angular momentum, (5, ∞), margin 5, 0 at the margin, linear).
    spin: Tolerance,
}

impl Walker {
    pub(crate) fn new(physics: &Physics) -> Self {
        let tol = |bounds, margin, sigmoid, value| {
            Tolerance::new(bounds, margin, sigmoid, value).expect("walker's constants are valid")
        };
        let inf = f64::INFINITY;
        Walker {
            torso: physics.body("torso"),
            subtreelinvel: physics.sensor_adr("torso_subtreelinvel"),
            standing: tol(
                (STAND_HEIGHT, inf),
                STAND_HEIGHT / 2.0,
                Sigmoid::Gaussian,
                DEFAULT_VALUE_AT_MARGIN,
            ),
            walk: tol((WALK_SPEED, inf), WALK_SPEED / 2.0, Sigmoid::Linear, 0.5),
            run: tol((RUN_SPEED, inf), RUN_SPEED / 2.0, Sigmoid::Linear, 0.5),
            spin: tol((SPIN_SPEED, inf), SPIN_SPEED, Sigmoid::Linear, 0.0),
        }
    }

    fn stand_reward(&self, physics: &Physics) -> f64 {
        let data = &physics.data;
        let standing = self.standing.eval(data.xpos()[self.torso][2]);
        let upright = (1.0 + data.xmat()[self.torso][8]) / 2.0;
        (3.0 * standing + upright) / 4.0
    }
}

impl Domain for Walker {
    fn info(&self) -> &'static DomainInfo {
        &INFO
    }

    fn obs_names(&self) -> Vec<String> {
        let bodies = [
            "torso",
            "right_thigh",
            "right_leg",
            "right_foot",
            "left_thigh",
            "left_leg",
            "left_foot",
        ];
        let joints = [
            "rootz",
            "rootx",
            "rooty",
            "right_hip",
            "right_knee",
            "right_ankle",
            "left_hip",
            "left_knee",
            "left_ankle",
        ];
        let mut names = Vec::with_capacity(INFO.obs_dim);
        for b in bodies {
            names.push(format!("orientations.{b}.xx"));
            names.push(format!("orientations.{b}.xz"));
        }
        names.push("height".into());
        names.extend(joints.iter().map(|j| format!("velocity.{j}")));
        names
    }

    fn initialize_episode(&self, physics: &mut Physics, rng: &mut dyn RngCore, _task: usize) {
        physics.randomize_limited_and_rotational_joints(rng);
    }

    fn observe(&self, physics: &Physics, obs: &mut [f64]) {
        let data = &physics.data;
        let xmat = data.xmat();
        for (k, m) in xmat[1..].iter().enumerate() {
            obs[2 * k] = m[0];
            obs[2 * k + 1] = m[2];
        }
        let n = 2 * (xmat.len() - 1);
        obs[n] = data.xpos()[self.torso][2];
        obs[n + 1..].copy_from_slice(data.qvel());
    }

    fn reward(&self, physics: &Physics, task: usize) -> f64 {
        let stand = self.stand_reward(physics);
        let data = &physics.data;
        let move_reward = match INFO.tasks[task] {
            "stand" => return stand,
            "walk" => self.walk.eval(data.sensordata()[self.subtreelinvel]),
            "run" => self.run.eval(data.sensordata()[self.subtreelinvel]),
            "flip" => self.spin.eval(data.subtree_angmom()[self.torso][1]),
            other => unreachable!("walker has no task `{other}`"),
        };
        stand * (5.0 * move_reward + 1.0) / 6.0
    }
}
