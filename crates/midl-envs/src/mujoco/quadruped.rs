//! The quadruped of DeepMind Control (dm_control `suite/quadruped.py`, model `quadruped.xml`)
//! with the suite's walk and run tasks and URLB's stand and jump (`rl-facts.md` §2.3).
//!
//! - Model: `quadruped.xml` edited as dm_control's `make_model(floor_size=10)` does for walk:
//!   the walls, the ball, the target site, the heightfield terrain and the 20 rangefinders
//!   removed, the floor 10 × 10 m. dm_control builds run with a 100 m floor; MuJoCo's planes
//!   collide as infinite planes, so the dynamics are the same, and one model serves every
//!   task (a task can change mid-episode).
//! - Physics: timestep 0.005 s, control timestep 0.02 s, so 4 physics steps per action;
//!   episodes of 20 s = 1000 steps.
//! - Action (12): the actuators in XML order (yaw, lift, extend per leg: front_left,
//!   front_right, back_right, back_left), mapped from [-1, 1] onto their control ranges
//!   (yaw [-1, 1], lift [-1, 1.1], extend [-0.8, 0.8]).
//! - Observation (78), in dm_control's order: `egocentric_state` (44) = qpos of the 16 hinges
//!   in joint order (yaw, pitch, knee, ankle per leg), their qvel, then the 12 actuator
//!   activations; `torso_velocity` (3) = the velocimeter; `torso_upright` (1) = the torso's
//!   zz; `imu` (6) = accelerometer then gyro; `force_torque` (24) = asinh of the four toe
//!   force sensors then the four toe torque sensors.
//! - Initial state: a uniformly random orientation (a normalised 4-vector of standard normal
//!   draws) at x = y = 0, raised from z = 0 in 1 cm steps until nothing touches
//!   (`_find_non_contacting_height`), velocities 0.
//! - Rewards, with `tol` dm_control's tolerance: upright = tol(torso zz, (1, ∞), margin 2,
//!   value 0, linear); walk and run: upright · tol(velocimeter x, (v, ∞), margin v, value 0.5,
//!   linear), v = 0.5 (walk) or 5 (run); stand: upright; jump: upright · tol(z of the torso
//!   subtree's centre of mass, (1, ∞), margin 1, value 0.5, linear).

use std::path::Path;
use std::sync::Arc;

use mujoco_rs::mujoco_c::{mjtJoint, mjtSensor};
use mujoco_rs::prelude::*;
use rand::RngCore;

use super::physics::Physics;
use super::{Domain, DomainInfo, MujocoError};
use crate::sample::standard_normal;
use crate::tolerance::{Sigmoid, Tolerance};

/// Target speed of walk (`_WALK_SPEED`), m/s.
const WALK_SPEED: f64 = 0.5;
/// Target speed of run (`_RUN_SPEED`), m/s.
const RUN_SPEED: f64 = 5.0;
/// Centre-of-mass height above which URLB's jump term is 1 (`_JUMP_HEIGHT`), m.
const JUMP_HEIGHT: f64 = 1.0;
/// Half-size of the floor: dm_control's `_DEFAULT_TIME_LIMIT · _WALK_SPEED`, m.
const FLOOR_SIZE: f64 = 10.0;

/// What `midl envs list` shows and the environment is built from.
pub(crate) const INFO: DomainInfo = DomainInfo {
    name: "quadruped",
    model: "suite/quadruped.xml",
    tasks: crate::registry::QUADRUPED_TASKS,
    control_timestep: 0.02,
    time_limit_seconds: 20.0,
    obs_dim: 78,
    action_dim: 12,
};

/// The edited model (see the module docs), built once per process.
pub(crate) fn model() -> Result<Arc<MjModel>, MujocoError> {
    super::physics::load_cached(INFO.model, "make_model(floor_size=10)", build)
}

fn build(path: &Path) -> Result<MjModel, MujocoError> {
    let fail = |what: &str, e: &dyn std::fmt::Debug| MujocoError::Load {
        path: path.to_owned(),
        message: format!("{what}: {e:?}"),
    };
    // The rangefinders' names, read from the unedited model.
    let raw = MjModel::from_xml(path).map_err(|e| fail("loading", &e))?;
    let rangefinders: Vec<String> = raw
        .sensor_type()
        .iter()
        .enumerate()
        .filter(|(_, t)| **t == mjtSensor::mjSENS_RANGEFINDER)
        .map(|(i, _)| {
            raw.id_to_name(MjtObjBase::mjOBJ_SENSOR, i)
                .expect("named rangefinder")
                .to_owned()
        })
        .collect();
    let mut spec = MjSpec::from_xml(path).map_err(|e| fail("parsing", &e))?;
    let missing = |what: &str, name: &str| MujocoError::Load {
        path: path.to_owned(),
        message: format!("it has no {what} named `{name}`"),
    };
    // SAFETY (every `delete` below): each element is deleted once, and no handle into the
    // spec is held across the call.
    for wall in ["wall_px", "wall_py", "wall_nx", "wall_ny", "terrain"] {
        let geom = spec.geom_mut(wall).ok_or_else(|| missing("geom", wall))?;
        unsafe { geom.delete() }.map_err(|e| fail(wall, &e))?;
    }
    let ball = spec
        .body_mut("ball")
        .ok_or_else(|| missing("body", "ball"))?;
    unsafe { ball.delete() }.map_err(|e| fail("ball", &e))?;
    let target = spec
        .site_mut("target")
        .ok_or_else(|| missing("site", "target"))?;
    unsafe { target.delete() }.map_err(|e| fail("target", &e))?;
    for rf in &rangefinders {
        let sensor = spec.sensor_mut(rf).ok_or_else(|| missing("sensor", rf))?;
        unsafe { sensor.delete() }.map_err(|e| fail(rf, &e))?;
    }
    spec.geom_mut("floor")
        .ok_or_else(|| missing("geom", "floor"))?
        .with_size([FLOOR_SIZE, FLOOR_SIZE, 0.5]);
    spec.compile().map_err(|e| fail("compiling", &e))
}

/// The quadruped's task logic, with the ids and addresses it reads resolved once.
#[derive(Debug)]
pub(crate) struct Quadruped {
    /// Body id of the torso.
    torso: usize,
    /// qpos address of the free root joint.
    root: usize,
    /// (qpos, qvel) address of each hinge, in joint order.
    hinges: Vec<(usize, usize)>,
    /// sensordata address of the velocimeter.
    velocimeter: usize,
    /// sensordata address of the torso subtree's centre of mass.
    center_of_mass: usize,
    /// (address, size) of the accelerometer and gyro sensors, in sensor order.
    imu: Vec<(usize, usize)>,
    /// (address, size) of the force and torque sensors, in sensor order.
    force_torque: Vec<(usize, usize)>,
    /// tol(zz, (1, ∞), margin 2, value 0, linear).
    upright: Tolerance,
    /// walk's move term.
    walk: Tolerance,
    /// run's move term.
    run: Tolerance,
    /// jump's height term.
    jump: Tolerance,
}

impl Quadruped {
    pub(crate) fn new(physics: &Physics) -> Self {
        let m = physics.model();
        let hinges = (0..m.ffi().njnt as usize)
            .filter(|&j| m.jnt_type()[j] == mjtJoint::mjJNT_HINGE)
            .map(|j| (m.jnt_qposadr()[j] as usize, m.jnt_dofadr()[j] as usize))
            .collect();
        let sensors = |kinds: &[mjtSensor]| -> Vec<(usize, usize)> {
            (0..m.ffi().nsensor as usize)
                .filter(|&i| kinds.contains(&m.sensor_type()[i]))
                .map(|i| (m.sensor_adr()[i] as usize, m.sensor_dim()[i] as usize))
                .collect()
        };
        let tol = |bounds, margin, value| {
            Tolerance::new(bounds, margin, Sigmoid::Linear, value)
                .expect("quadruped's constants are valid")
        };
        let inf = f64::INFINITY;
        let deviation = 0f64.to_radians().cos();
        Quadruped {
            torso: physics.body("torso"),
            root: m.jnt_qposadr()[physics.joint("root")] as usize,
            hinges,
            velocimeter: physics.sensor_adr("velocimeter"),
            center_of_mass: physics.sensor_adr("center_of_mass"),
            imu: sensors(&[mjtSensor::mjSENS_GYRO, mjtSensor::mjSENS_ACCELEROMETER]),
            force_torque: sensors(&[mjtSensor::mjSENS_FORCE, mjtSensor::mjSENS_TORQUE]),
            upright: tol((deviation, inf), 1.0 + deviation, 0.0),
            walk: tol((WALK_SPEED, inf), WALK_SPEED, 0.5),
            run: tol((RUN_SPEED, inf), RUN_SPEED, 0.5),
            jump: tol((JUMP_HEIGHT, inf), JUMP_HEIGHT, 0.5),
        }
    }
}

impl Domain for Quadruped {
    fn info(&self) -> &'static DomainInfo {
        &INFO
    }

    fn obs_names(&self) -> Vec<String> {
        let legs = ["front_left", "front_right", "back_right", "back_left"];
        let mut hinges = Vec::new();
        for leg in legs {
            for j in ["yaw", "pitch", "knee", "ankle"] {
                hinges.push(format!("{j}_{leg}"));
            }
        }
        let mut names = Vec::with_capacity(INFO.obs_dim);
        names.extend(hinges.iter().map(|h| format!("egocentric_state.qpos.{h}")));
        names.extend(hinges.iter().map(|h| format!("egocentric_state.qvel.{h}")));
        for leg in legs {
            for a in ["yaw", "lift", "extend"] {
                names.push(format!("egocentric_state.act.{a}_{leg}"));
            }
        }
        names.extend(["x", "y", "z"].map(|c| format!("torso_velocity.{c}")));
        names.push("torso_upright".into());
        for s in ["accel", "gyro"] {
            names.extend(["x", "y", "z"].map(|c| format!("imu.{s}.{c}")));
        }
        for s in ["force", "torque"] {
            for leg in legs {
                names.extend(["x", "y", "z"].map(|c| format!("force_torque.{s}_toe_{leg}.{c}")));
            }
        }
        names
    }

    fn initialize_episode(&self, physics: &mut Physics, rng: &mut dyn RngCore, _task: usize) {
        let mut q = [0.0; 4];
        for v in q.iter_mut() {
            *v = standard_normal(rng);
        }
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        let q = q.map(|v| v / norm);
        // dm_control's `_find_non_contacting_height`: each attempt is a full reset context (the
        // data reset, then the pose); its `mj_forward` only serves to count contacts here, so
        // the collision stage alone does (`Physics::touches`), and `DmcEnv::reset` ends with
        // the full one.
        let mut z = 0.0;
        for attempt in 0.. {
            assert!(
                attempt <= 10_000,
                "quadruped: no non-contacting height found"
            );
            physics.reset_data();
            let qpos = physics.data.qpos_mut();
            qpos[self.root..self.root + 3].copy_from_slice(&[0.0, 0.0, z]);
            qpos[self.root + 3..self.root + 7].copy_from_slice(&q);
            if !physics.touches() {
                break;
            }
            z += 0.01;
        }
    }

    fn observe(&self, physics: &Physics, obs: &mut [f64]) {
        let data = &physics.data;
        let (qpos, qvel, sensors) = (data.qpos(), data.qvel(), data.sensordata());
        let nh = self.hinges.len();
        for (k, &(p, v)) in self.hinges.iter().enumerate() {
            obs[k] = qpos[p];
            obs[nh + k] = qvel[v];
        }
        let act = data.act();
        let mut i = 2 * nh;
        obs[i..i + act.len()].copy_from_slice(act);
        i += act.len();
        obs[i..i + 3].copy_from_slice(&sensors[self.velocimeter..self.velocimeter + 3]);
        i += 3;
        obs[i] = data.xmat()[self.torso][8];
        i += 1;
        for &(adr, dim) in &self.imu {
            obs[i..i + dim].copy_from_slice(&sensors[adr..adr + dim]);
            i += dim;
        }
        for &(adr, dim) in &self.force_torque {
            for (o, s) in obs[i..i + dim].iter_mut().zip(&sensors[adr..adr + dim]) {
                *o = s.asinh();
            }
            i += dim;
        }
        debug_assert_eq!(i, INFO.obs_dim);
    }

    fn reward(&self, physics: &Physics, task: usize) -> f64 {
        let data = &physics.data;
        let upright = self.upright.eval(data.xmat()[self.torso][8]);
        let forward = data.sensordata()[self.velocimeter];
        match INFO.tasks[task] {
            "walk" => upright * self.walk.eval(forward),
            "run" => upright * self.run.eval(forward),
            "stand" => upright,
            "jump" => upright * self.jump.eval(data.sensordata()[self.center_of_mass + 2]),
            other => unreachable!("quadruped has no task `{other}`"),
        }
    }
}
