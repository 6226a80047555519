//! The humanoid of DeepMind Control (dm_control `suite/humanoid.py`, model `humanoid.xml`)
//! with the suite's stand, walk and run tasks (the MIDL paper's Table 4 domain).
//!
//! - Physics: timestep 0.005 s, control timestep 0.025 s, so 5 physics steps per action;
//!   episodes of 25 s = 1000 steps.
//! - Action (21): the motors in XML order, control range [-1, 1].
//! - Observation (67), in dm_control's order (`pure_state=False`): `joint_angles` (21) =
//!   qpos after the 7 of the free root; `head_height` (1) = the head's world z;
//!   `extremities` (12) = left hand, left foot, right hand, right foot positions relative to
//!   the torso, in the torso frame; `torso_vertical` (3) = the torso's zx, zy, zz;
//!   `com_velocity` (3) = the torso subtree's linear velocity sensor; `velocity` (27) = qvel.
//! - Initial state: `randomize_limited_and_rotational_joints` (limited hinges uniform in
//!   range, the free root's quaternion a normalised uniform 4-vector, its position left at
//!   the model's), then `mj_forward`, repeated until nothing touches; velocities 0.
//! - Rewards, with `tol` dm_control's tolerance: standing = tol(head z, (1.4, ∞), margin
//!   0.35), upright = tol(torso zz, (0.9, ∞), margin 1.9, value 0, linear), small_control =
//!   (4 + mean over actuators of tol(ctrl, (0, 0), margin 1, value 0, quadratic))/5; stand:
//!   small_control · standing · upright · mean of tol(COM x and y velocity, (0, 0), margin 2);
//!   walk and run: small_control · standing · upright · (5·move + 1)/6 with move =
//!   tol(|COM xy velocity|, (v, ∞), margin v, value 0, linear), v = 1 (walk) or 10 (run).

use rand::RngCore;

use super::physics::Physics;
use super::{Domain, DomainInfo};
use crate::tolerance::{Sigmoid, Tolerance, DEFAULT_VALUE_AT_MARGIN};

/// Head height above which `standing` is 1 (`_STAND_HEIGHT`), m.
const STAND_HEIGHT: f64 = 1.4;
/// Target speed of walk (`_WALK_SPEED`), m/s.
const WALK_SPEED: f64 = 1.0;
/// Target speed of run (`_RUN_SPEED`), m/s.
const RUN_SPEED: f64 = 10.0;

/// What `midl envs list` shows and the environment is built from.
pub(crate) const INFO: DomainInfo = DomainInfo {
    name: "humanoid",
    model: "suite/humanoid.xml",
    tasks: crate::registry::HUMANOID_TASKS,
    control_timestep: 0.025,
    time_limit_seconds: 25.0,
    obs_dim: 67,
    action_dim: 21,
};

/// The humanoid's task logic, with the ids it reads resolved once.
#[derive(Debug)]
pub(crate) struct Humanoid {
    torso: usize,
    head: usize,
    /// left_hand, left_foot, right_hand, right_foot.
    extremities: [usize; 4],
    /// sensordata address of `torso_subtreelinvel`.
    com_velocity: usize,
    standing: Tolerance,
    upright: Tolerance,
    small_control: Tolerance,
    dont_move: Tolerance,
    walk: Tolerance,
    run: Tolerance,
    /// Joint names in model order (the free root first), for `obs_names`.
    joints: Vec<String>,
}

impl Humanoid {
    pub(crate) fn new(physics: &Physics) -> Self {
        let tol = |bounds, margin, sigmoid, value| {
            Tolerance::new(bounds, margin, sigmoid, value).expect("humanoid's constants are valid")
        };
        let inf = f64::INFINITY;
        Humanoid {
            torso: physics.body("torso"),
            head: physics.body("head"),
            extremities: ["left_hand", "left_foot", "right_hand", "right_foot"]
                .map(|b| physics.body(b)),
            com_velocity: physics.sensor_adr("torso_subtreelinvel"),
            standing: tol(
                (STAND_HEIGHT, inf),
                STAND_HEIGHT / 4.0,
                Sigmoid::Gaussian,
                DEFAULT_VALUE_AT_MARGIN,
            ),
            upright: tol((0.9, inf), 1.9, Sigmoid::Linear, 0.0),
            small_control: tol((0.0, 0.0), 1.0, Sigmoid::Quadratic, 0.0),
            dont_move: tol((0.0, 0.0), 2.0, Sigmoid::Gaussian, DEFAULT_VALUE_AT_MARGIN),
            walk: tol((WALK_SPEED, inf), WALK_SPEED, Sigmoid::Linear, 0.0),
            run: tol((RUN_SPEED, inf), RUN_SPEED, Sigmoid::Linear, 0.0),
            joints: physics.joint_names(),
        }
    }
}

impl Domain for Humanoid {
    fn info(&self) -> &'static DomainInfo {
        &INFO
    }

    fn obs_names(&self) -> Vec<String> {
        let joints = &self.joints;
        let mut names = Vec::with_capacity(INFO.obs_dim);
        names.extend(joints[1..].iter().map(|j| format!("joint_angles.{j}")));
        names.push("head_height".into());
        for limb in ["left_hand", "left_foot", "right_hand", "right_foot"] {
            names.extend(["x", "y", "z"].map(|c| format!("extremities.{limb}.{c}")));
        }
        names.extend(["zx", "zy", "zz"].map(|c| format!("torso_vertical.{c}")));
        names.extend(["x", "y", "z"].map(|c| format!("com_velocity.{c}")));
        for c in ["x", "y", "z", "rx", "ry", "rz"] {
            names.push(format!("velocity.root.{c}"));
        }
        names.extend(joints[1..].iter().map(|j| format!("velocity.{j}")));
        names
    }

    fn initialize_episode(&self, physics: &mut Physics, rng: &mut dyn RngCore, _task: usize) {
        // dm_control: randomise and run mj_forward until nothing penetrates. Only the contact
        // count is read between attempts, so the collision stage alone finds it
        // (`Physics::touches`); `DmcEnv::reset` ends with the full `mj_forward`.
        loop {
            physics.randomize_limited_and_rotational_joints(rng);
            if !physics.touches() {
                break;
            }
        }
    }

    fn observe(&self, physics: &Physics, obs: &mut [f64]) {
        let data = &physics.data;
        let qpos = data.qpos();
        let n = qpos.len() - 7;
        obs[..n].copy_from_slice(&qpos[7..]);
        let (xpos, xmat) = (data.xpos(), data.xmat());
        obs[n] = xpos[self.head][2];
        let frame = &xmat[self.torso];
        let origin = xpos[self.torso];
        let mut i = n + 1;
        for &b in &self.extremities {
            let d = [
                xpos[b][0] - origin[0],
                xpos[b][1] - origin[1],
                xpos[b][2] - origin[2],
            ];
            // (limb - torso) · R: row vector times the row-major world orientation.
            for c in 0..3 {
                obs[i + c] = d[0] * frame[c] + d[1] * frame[3 + c] + d[2] * frame[6 + c];
            }
            i += 3;
        }
        obs[i..i + 3].copy_from_slice(&frame[6..9]);
        i += 3;
        let sensors = data.sensordata();
        obs[i..i + 3].copy_from_slice(&sensors[self.com_velocity..self.com_velocity + 3]);
        i += 3;
        obs[i..].copy_from_slice(data.qvel());
    }

    fn reward(&self, physics: &Physics, task: usize) -> f64 {
        let data = &physics.data;
        let standing = self.standing.eval(data.xpos()[self.head][2]);
        let upright = self.upright.eval(data.xmat()[self.torso][8]);
        let stand_reward = standing * upright;
        let ctrl = data.ctrl();
        let small = ctrl
            .iter()
            .map(|&c| self.small_control.eval(c))
            .sum::<f64>()
            / ctrl.len() as f64;
        let small_control = (4.0 + small) / 5.0;
        let v = &data.sensordata()[self.com_velocity..self.com_velocity + 2];
        let speed = match INFO.tasks[task] {
            "stand" => {
                let dont_move = (self.dont_move.eval(v[0]) + self.dont_move.eval(v[1])) / 2.0;
                return small_control * stand_reward * dont_move;
            }
            "walk" => &self.walk,
            "run" => &self.run,
            other => unreachable!("humanoid has no task `{other}`"),
        };
        let move_reward = speed.eval((v[0] * v[0] + v[1] * v[1]).sqrt());
        small_control * stand_reward * (5.0 * move_reward + 1.0) / 6.0
    }
}
