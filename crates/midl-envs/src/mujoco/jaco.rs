//! URLB's jaco reach (`custom_dmc_tasks/jaco.py`, `rl-facts.md` §2.3): dm_control's Kinova Jaco
//! arm with its three-finger hand on the manipulation arena, reaching for a Duplo brick that
//! lies at one of four fixed places.
//!
//! - Model, built with MjSpec the way dm_control's composer assembles it (checked against the
//!   model dm_control compiles: the same sizes, body tree and numbers): the manipulation arena
//!   (`arenas.Standard`: a 1 × 1 m ground plane with friction 0.4, solref (0.002, 1), solimp
//!   (0.95, 0.99, 0.001); composer's `arena.xml` options: timestep 0.002 s, elliptic cones,
//!   5 noslip iterations, mass bound 1e-5, inertia bound 1e-11); `jaco_arm.xml` in a body
//!   `jaco_arm/` at (0, 0.4, 0) (`robots.ARM_OFFSET`), with `JacoArm`'s velocity actuators
//!   (kv 500, control ±36°/s for joints 1–3 and ±48°/s for 4–6, force ±30.5 / ±6.8 N·m) and
//!   torque sensors on a site at each joint's body; `jaco_hand.xml` in a body `jaco_hand/` at
//!   the arm's wrist site, with `JacoHand`'s finger actuators (kv 10, control ±5, force ±1);
//!   `duplo2x4.xml` in a free body `duplo2x4/` (`props.Duplo()` with its defaults: flanges on,
//!   stud radius 0.004647, no variation) carrying the invisible `target_site`; the two spawn-area
//!   sites. Cameras, lights and textures (rendering only) are left out.
//! - Physics: control timestep 0.04 s (`constants.CONTROL_TIMESTEP`), so 20 physics steps per
//!   action, stepped as composer does (`mj_step2` then `mj_step1` per physics step, which is
//!   the suite's legacy step); episodes of 10 s = 250 steps.
//! - Action (9): the velocity targets of joints 1–6 and fingers 1–3, mapped from [-1, 1] onto
//!   their control ranges (±0.628, ±0.838 rad/s and ±5).
//! - Observation (55), URLB's flattening of composer's observation dict (`PERFECT_FEATURES`),
//!   in its order: `jaco_arm/joints_pos` (12) = sin and cos of each arm joint, joint by joint;
//!   `jaco_arm/joints_torque` (6) = each torque sensor projected on its joint's axis, passed
//!   through the force-torque corruptor sign(x)·log(1 + |x|); `jaco_arm/joints_vel` (6);
//!   `jaco_arm/jaco_hand/joints_pos` (3) and `joints_vel` (3) of the fingers;
//!   `jaco_arm/jaco_hand/pinch_site_pos` (3) and `pinch_site_rmat` (9, row-major), in the world
//!   frame; `duplo2x4/angular_velocity` (3), `linear_velocity` (3), `orientation` (4, a
//!   quaternion) and `position` (3) of the brick's bounding-box site (its frame sensors).
//! - Initial state (`MTReach.initialize_episode`): the three fingers at one uniform closure
//!   (`set_grasp`); the pinch site moved by inverse kinematics to a uniform point of
//!   [-0.1, 0.1]² × [0.2, 0.4] pointing down (`ToolCenterPointInitializer`: up to 10 targets, 10
//!   IK attempts each from random joint angles, rejecting poses where the arm touches itself,
//!   the hand or the ground; dm_control's `qpos_from_site_pose` with rot_weight 2); the brick
//!   at the task's (x, y) with z = 0.001 and a uniform rotation about z, rejected while it
//!   touches something, then let settle with the robot held still (`PropPlacer`,
//!   `settle_physics=True`: at most 2 s of physics until the brick's speeds are below 1e-3 and
//!   its accelerations below 1e-2; the clock is put back afterwards).
//! - Reward: tol(‖pinch site − brick body origin‖, (0, 0.05), margin 0.05), Gaussian with 0.1
//!   at the margin (`_TARGET_RADIUS`); the four tasks differ only in where the brick lies:
//!   reach_top_left (−0.09, 0.09), reach_top_right (0.09, 0.09), reach_bottom_left
//!   (−0.09, −0.09), reach_bottom_right (0.09, −0.09).
//!
//! The prop's pose is part of the physics state: `qpos[9..16]` is the brick's free joint
//! (position, then quaternion w, x, y, z) and `qvel[9..15]` its velocity (linear, angular).
//! Because a task only moves where the brick is put at a reset, switching tasks mid-episode
//! changes nothing until the next reset. An initial state for `midl envs rollout --init-state`
//! may give the brick's pose apart (`InitState::prop`); the golden trajectories do.
//!
//! What is not dm_control's, and how the tests deal with it: the random draws (midl's seeded
//! generator, not NumPy's; the golden trajectories therefore carry their initial states rather
//! than seeds), the IK's linear solve (Gaussian elimination where dm_control calls NumPy's
//! `lstsq`; the same solution wherever JᵀJ is invertible, and a failed attempt where it is not),
//! and a failed initialisation: dm_control raises after one, midl starts the whole
//! initialisation over, up to 100 times. Composer's per-episode recompilation (which redraws the
//! Duplo stud radius, fixed without variation) is not repeated, as it changes no number.

use std::f64::consts::PI;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mujoco_rs::mujoco_c;
use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::fun::{mju_mat_2_quat, mju_mul_quat, mju_neg_quat, mju_quat_2_vel};
use mujoco_rs::wrappers::mj_editing::MjtLimited;
use rand::RngCore;

use super::physics::{assets_dir, Physics};
use super::{Domain, DomainInfo, MujocoError};
use crate::sample::uniform;
use crate::tolerance::{Sigmoid, Tolerance, DEFAULT_VALUE_AT_MARGIN};

/// What `midl envs list` shows and the environment is built from.
pub(crate) const INFO: DomainInfo = DomainInfo {
    name: "jaco",
    model: "third_party/kinova/jaco_arm.xml",
    tasks: crate::registry::JACO_TASKS,
    control_timestep: 0.04,
    time_limit_seconds: 10.0,
    obs_dim: 55,
    action_dim: 9,
};

/// The hand file, beside the arm's.
const HAND_MODEL: &str = "third_party/kinova/jaco_hand.xml";
/// dm_control's Duplo brick (`entities/props/duplo`).
const DUPLO_MODEL: &str = "entities/props/duplo/duplo2x4.xml";

/// Where the brick lies per task, (x, y) (`TASKS` of URLB's jaco.py).
const TARGETS: [[f64; 2]; 4] = [[-0.09, 0.09], [0.09, 0.09], [-0.09, -0.09], [0.09, -0.09]];
/// The brick's z when placed, so that it does not touch the ground before settling
/// (`_PROP_Z_OFFSET`).
const PROP_Z_OFFSET: f64 = 0.001;
/// Reach radius (`_TARGET_RADIUS`), m.
const TARGET_RADIUS: f64 = 0.05;
/// Where the pinch site starts: lower and upper corners (`_DUPLO_WORKSPACE.tcp_bbox`), m.
const TCP_BOX: [[f64; 3]; 2] = [[-0.1, -0.1, 0.2], [0.1, 0.1, 0.4]];
/// The pinch site's starting orientation, pointing down (`base.DOWN_QUATERNION`, with its
/// 11-digit 1/√2 kept as dm_control writes it).
#[allow(clippy::approx_constant)]
const DOWN_QUATERNION: [f64; 4] = [0.0, 0.70710678118, 0.70710678118, 0.0];
/// Where the arm's base stands (`robots.ARM_OFFSET`), m.
const ARM_OFFSET: [f64; 3] = [0.0, 0.4, 0.0];

/// The arm's joints; the first three are large (`jaco_arm.py`).
const ARM_JOINTS: [&str; 6] = [
    "joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6",
];
/// The fingers' joints (`jaco_hand.xml`).
const FINGER_JOINTS: [&str; 3] = ["finger_1", "finger_2", "finger_3"];
/// Velocity gain of the arm's actuators (`_VELOCITY_GAIN`).
const ARM_KV: f64 = 500.0;
/// Largest torque of joints 1–3 and 4–6, N·m (`_LARGE/_SMALL_JOINT_MAX_TORQUE`).
const ARM_MAX_TORQUE: [f64; 2] = [30.5, 6.8];
/// Largest speed of joints 1–3 and 4–6, degrees per second (`_LARGE/_SMALL_JOINT_MAX_VELOCITY`).
const ARM_MAX_VELOCITY_DEG: [f64; 2] = [36.0, 48.0];
/// The fingers' velocity gain, control range and force range (`jaco_hand.py`).
const FINGER_KV: f64 = 10.0;
const FINGER_CTRL: f64 = 5.0;
const FINGER_FORCE: f64 = 1.0;
/// The Duplo stud radius without variation: the lower quartile for flanged bricks
/// (`_STUD_SIZE_PARAMS[(easy_align=False, flanges=True)]`).
const STUD_RADIUS: f64 = 0.004647;

/// Rejection limits of the initialisers (`ToolCenterPointInitializer`, `PropPlacer`).
const MAX_TCP_SAMPLES: usize = 10;
const MAX_IK_ATTEMPTS: usize = 10;
const MAX_PROP_ATTEMPTS: usize = 20;
/// Settling: speed and acceleration tolerances and the longest settling time, s.
const SETTLE_QVEL_TOL: f64 = 1e-3;
const SETTLE_QACC_TOL: f64 = 1e-2;
const MAX_SETTLE_TIME: f64 = 2.0;
/// Whole initialisations tried before giving up (dm_control raises after one).
const MAX_RESET_ATTEMPTS: usize = 100;

/// Degrees of freedom of the compiled model: 6 arm joints, 3 fingers, the brick's 6.
const NV: usize = 15;

/// The compiled model (see the module docs), built once per process.
pub(crate) fn model() -> Result<Arc<MjModel>, MujocoError> {
    super::physics::load_cached(INFO.model, "urlb jaco reach", build)
}

fn load_error(path: &Path, what: &str, e: &dyn std::fmt::Debug) -> MujocoError {
    MujocoError::Load {
        path: path.to_owned(),
        message: format!("{what}: {e:?}"),
    }
}

/// A model file beside the arm's, which must exist.
fn sibling(relative: &str) -> Result<PathBuf, MujocoError> {
    let path = assets_dir()?.join(relative);
    if path.is_file() {
        Ok(path)
    } else {
        Err(MujocoError::MissingModel { path })
    }
}

fn build(arm_path: &Path) -> Result<MjModel, MujocoError> {
    let hand_path = sibling(HAND_MODEL)?;
    let duplo_path = sibling(DUPLO_MODEL)?;
    let missing = |path: &Path, what: &str, name: &str| MujocoError::Load {
        path: path.to_owned(),
        message: format!("it has no {what} named `{name}`"),
    };

    // The hand, with JacoHand's finger actuators.
    let mut hand =
        MjSpec::from_xml(&hand_path).map_err(|e| load_error(&hand_path, "parsing", &e))?;
    arena_compiler(&mut hand);
    for joint in FINGER_JOINTS {
        add_velocity_actuator(&mut hand, joint, FINGER_KV, FINGER_CTRL, FINGER_FORCE);
    }

    // The arm, with JacoArm's actuators, torque sites and sensors, then the hand in a body at
    // the wrist site, as composer's `attach` makes one.
    let mut arm = MjSpec::from_xml(arm_path).map_err(|e| load_error(arm_path, "parsing", &e))?;
    arena_compiler(&mut arm);
    for (k, joint) in ARM_JOINTS.iter().enumerate() {
        let size = usize::from(k >= 3);
        let velocity = ARM_MAX_VELOCITY_DEG[size].to_radians();
        add_velocity_actuator(&mut arm, joint, ARM_KV, velocity, ARM_MAX_TORQUE[size]);
        // Joint k+1 sits in body b_{k+1}; the torque site goes there, at the body's frame.
        let body_name = format!("b_{}", k + 1);
        let site_name = format!("{joint}_site");
        arm.body_mut(&body_name)
            .ok_or_else(|| missing(arm_path, "body", &body_name))?
            .add_site()
            .with_name(&site_name)
            .with_size([1e-3, 0.005, 0.005])
            .with_group(4);
        let sensor = arm
            .add_sensor()
            .with_name(&format!("{joint}_torque"))
            .with_type(MjtSensor::mjSENS_TORQUE)
            .with_objtype(MjtObjBase::mjOBJ_SITE);
        sensor.set_objname(&site_name);
    }
    let wrist = arm
        .site("wristsite")
        .ok_or_else(|| missing(arm_path, "site", "wristsite"))?;
    let (wrist_pos, wrist_quat) = (*wrist.pos(), *wrist.quat());
    arm.body_mut("b_6")
        .ok_or_else(|| missing(arm_path, "body", "b_6"))?
        .add_body()
        .with_name("jaco_hand/")
        .with_pos(wrist_pos)
        .with_quat(wrist_quat)
        .add_frame()
        .attach_by_deep_copy(&mut hand, "jaco_hand/", "")
        .map_err(|e| load_error(&hand_path, "attaching", &e))?;

    // The brick as props.Duplo() leaves it, with the task's invisible target site.
    let mut duplo =
        MjSpec::from_xml(&duplo_path).map_err(|e| load_error(&duplo_path, "parsing", &e))?;
    arena_compiler(&mut duplo);
    for row in 0..2 {
        for col in 0..4 {
            let stud = format!("stud_{row}{col}");
            let geom = duplo
                .geom_mut(&stud)
                .ok_or_else(|| missing(&duplo_path, "geom", &stud))?;
            let mut size = *geom.size();
            size[0] = STUD_RADIUS;
            geom.with_size(size);
            let flange = format!("flange_{row}{col}");
            duplo
                .geom_mut(&flange)
                .ok_or_else(|| missing(&duplo_path, "geom", &flange))?
                .set_contype(4);
        }
    }
    for flange in ["flange_00y", "flange_01y", "flange_10y", "flange_11y"] {
        duplo
            .geom_mut(flange)
            .ok_or_else(|| missing(&duplo_path, "geom", flange))?
            .set_contype(4);
    }
    duplo
        .world_body_mut()
        .add_site()
        .with_name("target_site")
        .with_size([TARGET_RADIUS, 0.005, 0.005])
        .with_group(3)
        .with_rgba([1.0, 0.0, 0.0, 0.0]);

    // The arena, then the arm and the brick.
    let mut spec = MjSpec::new();
    arena_compiler(&mut spec);
    {
        let opt = spec.option_mut();
        opt.timestep = 0.002;
        opt.cone = MjtCone::mjCONE_ELLIPTIC as i32;
        opt.noslip_iterations = 5;
        opt.noslip_tolerance = 0.0;
        // The kinova and duplo files disable native CCD and multi-point CCD.
        opt.disableflags |= mujoco_c::mjtDisableBit::mjDSBL_NATIVECCD as i32
            | mujoco_c::mjtDisableBit::mjDSBL_MULTICCD as i32;
    }
    let world = spec.world_body_mut();
    let ground = world
        .add_geom()
        .with_name("ground")
        .with_type(MjtGeomBase::mjGEOM_PLANE)
        .with_size([1.0, 1.0, 0.1]);
    let mut friction = *ground.friction();
    friction[0] = 0.4;
    let mut solimp = *ground.solimp();
    solimp[..3].copy_from_slice(&[0.95, 0.99, 0.001]);
    ground
        .with_friction(friction)
        .with_solimp(solimp)
        .with_solref([0.002, 1.0]);
    for (name, lower, upper) in [
        ("tcp_spawn_area", TCP_BOX[0], TCP_BOX[1]),
        (
            "target_spawn_area",
            [-0.1, -0.1, PROP_Z_OFFSET],
            [0.1, 0.1, PROP_Z_OFFSET],
        ),
    ] {
        let centre: [f64; 3] = std::array::from_fn(|i| (lower[i] + upper[i]) / 2.0);
        let half: [f64; 3] = std::array::from_fn(|i| ((upper[i] - lower[i]) / 2.0).max(1e-6));
        world
            .add_site()
            .with_name(name)
            .with_type(MjtGeomBase::mjGEOM_BOX)
            .with_pos(centre)
            .with_size(half)
            .with_group(3);
    }
    world
        .add_body()
        .with_name("jaco_arm/")
        .with_pos(ARM_OFFSET)
        .add_frame()
        .attach_by_deep_copy(&mut arm, "jaco_arm/", "")
        .map_err(|e| load_error(arm_path, "attaching", &e))?;
    let prop = world.add_body().with_name("duplo2x4/");
    prop.add_free_joint().with_name("duplo2x4/");
    prop.add_frame()
        .attach_by_deep_copy(&mut duplo, "duplo2x4/", "")
        .map_err(|e| load_error(&duplo_path, "attaching", &e))?;
    spec.compile()
        .map_err(|e| load_error(arm_path, "compiling", &e))
}

/// Composer's `arena.xml` compiler settings: radians, body masses at least 1e-5 and diagonal
/// inertias at least 1e-11. An attached spec compiles its own elements with its own compiler
/// settings, so every part gets them (composer compiles one merged model).
fn arena_compiler(spec: &mut MjSpec) {
    spec.compiler_mut()
        .with_degree(false)
        .with_boundmass(1e-5)
        .with_boundinertia(1e-11);
}

/// Adds `JacoArm`/`JacoHand`'s velocity actuator on `joint`: gain `kv`, control range
/// ±`ctrl`, force range ±`force`.
fn add_velocity_actuator(spec: &mut MjSpec, joint: &str, kv: f64, ctrl: f64, force: f64) {
    let actuator = spec
        .add_actuator()
        .with_name(joint)
        .with_trntype(MjtTrn::mjTRN_JOINT)
        .with_ctrlrange([-ctrl, ctrl])
        .with_forcerange([-force, force]);
    actuator.set_target(joint);
    actuator.set_to_velocity(kv);
    actuator.set_ctrllimited(MjtLimited::mjLIMITED_TRUE);
    actuator.set_forcelimited(MjtLimited::mjLIMITED_TRUE);
}

/// Which entity a geom belongs to, for the initialisers' collision tests.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Owner {
    /// The arena (the ground): an external body without a free joint.
    Arena,
    /// The arm's links.
    Arm,
    /// The hand and fingers.
    Hand,
    /// The brick, a free body.
    Prop,
}

/// URLB jaco reach's task logic, with the ids and addresses it reads resolved once.
#[derive(Debug)]
pub(crate) struct Jaco {
    /// (qpos, qvel) address of each arm joint, in order.
    arm: [(usize, usize); 6],
    /// (qpos, qvel) address of each finger joint, in order.
    fingers: [(usize, usize); 3],
    /// Where an arm joint is drawn when IK starts over: its range if limited, else [0, 2π]
    /// (`_get_joint_pos_sampling_bounds`).
    arm_bounds: [[f64; 2]; 6],
    /// Each finger's range.
    finger_ranges: [[f64; 2]; 3],
    /// Each arm joint's axis in its body's frame (`jnt_axis`).
    arm_axes: [[f64; 3]; 6],
    /// sensordata address of each arm joint's torque sensor.
    torque: [usize; 6],
    /// Actuator ids of the fingers.
    finger_actuators: [usize; 3],
    /// Site id of the pinch site (the tool centre point).
    pinch: usize,
    /// Body id of the brick (`physics.bind(self._target).xpos`).
    prop_body: usize,
    /// qpos and qvel address of the brick's free joint.
    prop_qpos: usize,
    prop_dof: usize,
    /// sensordata addresses of the brick's angular velocity, linear velocity, orientation and
    /// position, in the observation's order.
    prop_sensors: [(usize, usize); 4],
    /// The owner of each geom.
    owners: Vec<Owner>,
    /// The brick's geoms with their (contype, conaffinity) as compiled.
    prop_contacts: Vec<(usize, i32, i32)>,
    /// tol(distance, (0, 0.05), margin 0.05), Gaussian with 0.1 at the margin.
    reach: Tolerance,
}

impl Jaco {
    pub(crate) fn new(physics: &Physics) -> Self {
        let m = physics.model();
        assert_eq!(m.ffi().nv as usize, NV, "jaco: degrees of freedom");
        let joint = |name: &str| {
            let j = physics.joint(name);
            (m.jnt_qposadr()[j] as usize, m.jnt_dofadr()[j] as usize, j)
        };
        let arm_ids = ARM_JOINTS.map(|n| joint(&format!("jaco_arm/{n}")));
        let finger_ids = FINGER_JOINTS.map(|n| joint(&format!("jaco_arm/jaco_hand/{n}")));
        let arm_bounds = arm_ids.map(|(_, _, j)| {
            if m.jnt_limited()[j] {
                m.jnt_range()[j]
            } else {
                [0.0, 2.0 * PI]
            }
        });
        let id = |kind: MjtObjBase, name: &str| {
            m.name_to_id(kind, name)
                .unwrap_or_else(|| panic!("jaco: the model has no {kind:?} `{name}`"))
        };
        let prop_body = physics.body("duplo2x4/");
        let prop_joint = physics.joint("duplo2x4/");
        let hand_root = physics.body("jaco_arm/jaco_hand/");
        let body_parent = m.body_parentid();
        let in_subtree = |mut b: usize, root: usize| loop {
            if b == root {
                return true;
            }
            if b == 0 {
                return false;
            }
            b = body_parent[b] as usize;
        };
        let owners: Vec<Owner> = m
            .geom_bodyid()
            .iter()
            .map(|&b| {
                let b = b as usize;
                if b == 0 {
                    Owner::Arena
                } else if in_subtree(b, prop_body) {
                    Owner::Prop
                } else if in_subtree(b, hand_root) {
                    Owner::Hand
                } else {
                    Owner::Arm
                }
            })
            .collect();
        let prop_contacts = owners
            .iter()
            .enumerate()
            .filter(|(_, o)| **o == Owner::Prop)
            .map(|(g, _)| (g, m.geom_contype()[g], m.geom_conaffinity()[g]))
            .collect();
        let sensor = |name: &str| {
            let s = id(MjtObjBase::mjOBJ_SENSOR, &format!("duplo2x4/{name}"));
            (m.sensor_adr()[s] as usize, m.sensor_dim()[s] as usize)
        };
        Jaco {
            arm: arm_ids.map(|(q, v, _)| (q, v)),
            fingers: finger_ids.map(|(q, v, _)| (q, v)),
            arm_bounds,
            finger_ranges: finger_ids.map(|(_, _, j)| m.jnt_range()[j]),
            arm_axes: arm_ids.map(|(_, _, j)| m.jnt_axis()[j]),
            torque: ARM_JOINTS.map(|n| physics.sensor_adr(&format!("jaco_arm/{n}_torque"))),
            finger_actuators: FINGER_JOINTS.map(|n| {
                id(
                    MjtObjBase::mjOBJ_ACTUATOR,
                    &format!("jaco_arm/jaco_hand/{n}"),
                )
            }),
            pinch: id(MjtObjBase::mjOBJ_SITE, "jaco_arm/jaco_hand/pinchsite"),
            prop_body,
            prop_qpos: m.jnt_qposadr()[prop_joint] as usize,
            prop_dof: m.jnt_dofadr()[prop_joint] as usize,
            prop_sensors: [
                sensor("angular_velocity"),
                sensor("linear_velocity"),
                sensor("orientation"),
                sensor("position"),
            ],
            owners,
            prop_contacts,
            reach: Tolerance::new(
                (0.0, TARGET_RADIUS),
                TARGET_RADIUS,
                Sigmoid::Gaussian,
                DEFAULT_VALUE_AT_MARGIN,
            )
            .expect("jaco's constants are valid"),
        }
    }

    /// The contacts of the current state as (geom1, geom2, dist).
    fn contacts(physics: &Physics) -> impl Iterator<Item = (usize, usize, f64)> + '_ {
        let d = physics.data.ffi();
        let n = d.ncon.max(0) as usize;
        // SAFETY: MuJoCo keeps `ncon` valid contacts at `contact` until the next collision
        // pass, and `physics` is borrowed for as long as the slice lives.
        let contacts = if n == 0 {
            &[][..]
        } else {
            unsafe { std::slice::from_raw_parts(d.contact, n) }
        };
        contacts
            .iter()
            .map(|c| (c.geom[0] as usize, c.geom[1] as usize, c.dist))
    }

    /// `ToolCenterPointInitializer._has_relevant_collisions`: a touching contact between two
    /// arm links, the arm and the hand, or the robot and an external body without a free joint.
    fn has_relevant_collisions(&self, physics: &Physics) -> bool {
        Self::contacts(physics).any(|(g1, g2, dist)| {
            if dist > 0.0 {
                return false;
            }
            let (a, b) = (self.owners[g1], self.owners[g2]);
            let robot = |o| o == Owner::Arm || o == Owner::Hand;
            matches!(
                (a, b),
                (Owner::Arm, Owner::Arm) | (Owner::Arm, Owner::Hand) | (Owner::Hand, Owner::Arm)
            ) || (robot(a) && b == Owner::Arena)
                || (a == Owner::Arena && robot(b))
        })
    }

    /// `PropPlacer._has_collisions_with_prop`: a touching contact involving the brick.
    fn prop_collides(&self, physics: &Physics) -> bool {
        Self::contacts(physics).any(|(g1, g2, dist)| {
            dist <= 0.0 && (self.owners[g1] == Owner::Prop || self.owners[g2] == Owner::Prop)
        })
    }

    /// Turns the brick's contacts off (`_disable_and_cache_contact_parameters`) or back on.
    fn set_prop_contacts(&self, physics: &mut Physics, on: bool) {
        // SAFETY: only the contact bitmasks of existing geoms change, which MuJoCo reads
        // afresh at every collision pass; no array is resized.
        let m = unsafe { physics.data.model_mut() };
        for &(g, contype, conaffinity) in &self.prop_contacts {
            let (t, a) = if on { (contype, conaffinity) } else { (0, 0) };
            // SAFETY: `g` is a geom id of this model, so inside both arrays.
            unsafe {
                *m.ffi_mut().geom_contype.add(g) = t;
                *m.ffi_mut().geom_conaffinity.add(g) = a;
            }
        }
    }

    /// dm_control's `qpos_from_site_pose` for the pinch site with the arm's joints, in place,
    /// with `rot_weight` 2 and its other defaults (tolerance 1e-14, regularisation 3e-2 while
    /// the error exceeds 0.1, steps of norm at most 2, at most 100 steps, a stop when the
    /// error over the step norm exceeds 20). Returns whether it converged.
    fn solve_ik(&self, physics: &mut Physics, target: &[f64; 3]) -> bool {
        const TOL: f64 = 1e-14;
        const ROT_WEIGHT: f64 = 2.0;
        const REG_THRESHOLD: f64 = 0.1;
        const REG_STRENGTH: f64 = 3e-2;
        const MAX_UPDATE_NORM: f64 = 2.0;
        const PROGRESS_THRESH: f64 = 20.0;
        const MAX_STEPS: usize = 100;
        let mut jacp = [0.0; 3 * NV];
        let mut jacr = [0.0; 3 * NV];
        let mut update_nv = [0.0; NV];
        let mut qpos = [0.0; NV + 1];
        physics.data.fwd_position();
        for _ in 0..MAX_STEPS {
            let data = &physics.data;
            let xpos = data.site_xpos()[self.pinch];
            let xmat = data.site_xmat()[self.pinch];
            let mut err = [0.0; 6];
            for i in 0..3 {
                err[i] = target[i] - xpos[i];
            }
            let mut err_norm = norm(&err[..3]);
            let (mut quat, mut neg, mut diff, mut rot) = ([0.0; 4], [0.0; 4], [0.0; 4], [0.0; 3]);
            mju_mat_2_quat(&mut quat, &xmat);
            mju_neg_quat(&mut neg, &quat);
            mju_mul_quat(&mut diff, &DOWN_QUATERNION, &neg);
            mju_quat_2_vel(&mut rot, &diff, 1.0);
            err[3..].copy_from_slice(&rot);
            err_norm += norm(&rot) * ROT_WEIGHT;
            if err_norm < TOL {
                return true;
            }
            // SAFETY: both buffers hold 3·nv numbers, as mj_jacSite writes, and the site id
            // is valid.
            unsafe {
                mujoco_c::mj_jacSite(
                    data.model().ffi(),
                    data.ffi(),
                    jacp.as_mut_ptr(),
                    jacr.as_mut_ptr(),
                    self.pinch as i32,
                );
            }
            // J: 6 rows (position, rotation) × the arm's 6 dofs.
            let mut jac = [[0.0; 6]; 6];
            for (r, row) in jac.iter_mut().enumerate() {
                let src = if r < 3 {
                    &jacp[r * NV..]
                } else {
                    &jacr[(r - 3) * NV..]
                };
                for (c, &(_, dof)) in self.arm.iter().enumerate() {
                    row[c] = src[dof];
                }
            }
            let reg = if err_norm > REG_THRESHOLD {
                REG_STRENGTH
            } else {
                0.0
            };
            let Some(mut update) = nullspace_step(&jac, &err, reg) else {
                return false;
            };
            let update_norm = norm(&update);
            if err_norm / update_norm > PROGRESS_THRESH {
                return false;
            }
            if update_norm > MAX_UPDATE_NORM {
                update
                    .iter_mut()
                    .for_each(|u| *u *= MAX_UPDATE_NORM / update_norm);
            }
            for (&(_, dof), &u) in self.arm.iter().zip(&update) {
                update_nv[dof] = u;
            }
            qpos.copy_from_slice(physics.data.qpos());
            physics
                .data
                .model()
                .integrate_pos(&mut qpos, &update_nv, 1.0);
            physics.data.qpos_mut().copy_from_slice(&qpos);
            physics.data.fwd_position();
        }
        false
    }

    /// `RobotArm.set_site_to_xpos`: IK from the current joints, then up to 9 more attempts
    /// from random joint angles; a solution's angles are wrapped into the sampling bounds.
    fn set_site_to_xpos(
        &self,
        physics: &mut Physics,
        rng: &mut dyn RngCore,
        target: &[f64; 3],
    ) -> bool {
        let mut success = false;
        for _ in 0..MAX_IK_ATTEMPTS {
            success = self.solve_ik(physics, target);
            if success {
                let qpos = physics.data.qpos_mut();
                for (&(q, _), &[low, high]) in self.arm.iter().zip(&self.arm_bounds) {
                    while qpos[q] >= high {
                        qpos[q] -= 2.0 * PI;
                    }
                    while qpos[q] < low {
                        qpos[q] += 2.0 * PI;
                        if qpos[q] > high {
                            success = false;
                            break;
                        }
                    }
                }
            }
            if success {
                break;
            }
            for (&(q, _), &[low, high]) in self.arm.iter().zip(&self.arm_bounds) {
                physics.data.qpos_mut()[q] = uniform(rng, low, high);
            }
        }
        success
    }

    /// One try of `MTReach.initialize_episode` after `mj_resetData`; false where an
    /// initialiser ran out of attempts (dm_control's `EpisodeInitializationError`).
    fn try_initialize(&self, physics: &mut Physics, rng: &mut dyn RngCore, task: usize) -> bool {
        // JacoHand.set_grasp with one closure factor for the three fingers.
        let close = uniform(rng, 0.0, 1.0);
        for (&(q, _), &[lo, hi]) in self.fingers.iter().zip(&self.finger_ranges) {
            physics.data.qpos_mut()[q] = lo + (hi - lo) * close;
        }
        physics.after_reset();
        for &a in &self.finger_actuators {
            physics.data.ctrl_mut()[a] = 0.0;
        }

        // ToolCenterPointInitializer.
        let initial: [f64; 6] = self.arm.map(|(q, _)| physics.data.qpos()[q]);
        let mut placed = false;
        for _ in 0..MAX_TCP_SAMPLES {
            let target: [f64; 3] =
                std::array::from_fn(|i| uniform(rng, TCP_BOX[0][i], TCP_BOX[1][i]));
            if self.set_site_to_xpos(physics, rng, &target) {
                physics.data.forward();
                if !self.has_relevant_collisions(physics) {
                    placed = true;
                    break;
                }
            }
            for (&(q, _), &v) in self.arm.iter().zip(&initial) {
                physics.data.qpos_mut()[q] = v;
            }
        }
        if !placed {
            return false;
        }

        // PropPlacer with settle_physics=True.
        self.set_prop_contacts(physics, false);
        physics.data.forward();
        self.set_prop_contacts(physics, true);
        let [x, y] = TARGETS[task];
        let mut placed = false;
        for _ in 0..MAX_PROP_ATTEMPTS {
            let angle = uniform(rng, -PI, PI);
            let (s, c) = (angle / 2.0).sin_cos();
            let quat = [c, 0.0, 0.0, s];
            let n = norm(&quat);
            let p = self.prop_qpos;
            let qpos = physics.data.qpos_mut();
            qpos[p..p + 3].copy_from_slice(&[x, y, PROP_Z_OFFSET]);
            for (k, v) in quat.iter().enumerate() {
                qpos[p + 3 + k] = v / n;
            }
            physics.data.forward();
            if !self.prop_collides(physics) {
                placed = true;
                break;
            }
        }
        if !placed {
            return false;
        }
        self.settle(physics);
        true
    }

    /// `PropPlacer`'s settling: physics steps with every joint but the brick's put back after
    /// each (`JointStaticIsolator`), until the brick is still or 2 s have passed; the clock is
    /// restored. Not settling within 2 s is no failure (dm_control only logs it).
    fn settle(&self, physics: &mut Physics) {
        let robot: [(usize, usize); 9] = std::array::from_fn(|i| {
            if i < 6 {
                self.arm[i]
            } else {
                self.fingers[i - 6]
            }
        });
        let saved: [(f64, f64); 9] =
            robot.map(|(q, v)| (physics.data.qpos()[q], physics.data.qvel()[v]));
        let start = physics.data_time();
        let (v0, v1) = (self.prop_dof, self.prop_dof + 6);
        while physics.data_time() - start < MAX_SETTLE_TIME {
            physics.data.step2();
            physics.data.step1();
            for (&(q, v), &(pos, vel)) in robot.iter().zip(&saved) {
                physics.data.qpos_mut()[q] = pos;
                physics.data.qvel_mut()[v] = vel;
            }
            let max_abs = |xs: &[f64]| xs.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            let qvel = max_abs(&physics.data.qvel()[v0..v1]);
            let qacc = max_abs(&physics.data.qacc()[v0..v1]);
            if qvel < SETTLE_QVEL_TOL && qacc < SETTLE_QACC_TOL && physics.data_time() - start > 0.0
            {
                break;
            }
        }
        physics.data.set_time(start);
    }
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// dm_control's `nullspace_method`: solves (JᵀJ + reg·I) u = Jᵀe (Gaussian elimination with
/// partial pivoting, where dm_control calls `lstsq` for reg = 0; the two agree wherever JᵀJ is
/// invertible). None where it is singular.
fn nullspace_step(jac: &[[f64; 6]; 6], err: &[f64; 6], reg: f64) -> Option<[f64; 6]> {
    let mut a = [[0.0; 7]; 6];
    for i in 0..6 {
        for j in 0..6 {
            a[i][j] = (0..6).map(|r| jac[r][i] * jac[r][j]).sum::<f64>();
        }
        a[i][i] += reg;
        a[i][6] = (0..6).map(|r| jac[r][i] * err[r]).sum::<f64>();
    }
    for col in 0..6 {
        let pivot = (col..6).max_by(|&p, &q| a[p][col].abs().total_cmp(&a[q][col].abs()))?;
        if a[pivot][col].abs() < 1e-300 {
            return None;
        }
        a.swap(col, pivot);
        let (top, rest) = a.split_at_mut(col + 1);
        let pivot_row = &top[col];
        for row in rest.iter_mut() {
            let f = row[col] / pivot_row[col];
            for (r, p) in row[col..].iter_mut().zip(&pivot_row[col..]) {
                *r -= f * p;
            }
        }
    }
    let mut x = [0.0; 6];
    for row in (0..6).rev() {
        let tail: f64 = (row + 1..6).map(|k| a[row][k] * x[k]).sum();
        x[row] = (a[row][6] - tail) / a[row][row];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

impl Domain for Jaco {
    fn info(&self) -> &'static DomainInfo {
        &INFO
    }

    fn obs_names(&self) -> Vec<String> {
        let mut names = Vec::with_capacity(INFO.obs_dim);
        for j in ARM_JOINTS {
            names.push(format!("jaco_arm/joints_pos.{j}.sin"));
            names.push(format!("jaco_arm/joints_pos.{j}.cos"));
        }
        names.extend(ARM_JOINTS.map(|j| format!("jaco_arm/joints_torque.{j}")));
        names.extend(ARM_JOINTS.map(|j| format!("jaco_arm/joints_vel.{j}")));
        names.extend(FINGER_JOINTS.map(|j| format!("jaco_arm/jaco_hand/joints_pos.{j}")));
        names.extend(FINGER_JOINTS.map(|j| format!("jaco_arm/jaco_hand/joints_vel.{j}")));
        names.extend(["x", "y", "z"].map(|c| format!("jaco_arm/jaco_hand/pinch_site_pos.{c}")));
        for r in ["x", "y", "z"] {
            for c in ["x", "y", "z"] {
                names.push(format!("jaco_arm/jaco_hand/pinch_site_rmat.{r}{c}"));
            }
        }
        names.extend(["x", "y", "z"].map(|c| format!("duplo2x4/angular_velocity.{c}")));
        names.extend(["x", "y", "z"].map(|c| format!("duplo2x4/linear_velocity.{c}")));
        names.extend(["w", "x", "y", "z"].map(|c| format!("duplo2x4/orientation.{c}")));
        names.extend(["x", "y", "z"].map(|c| format!("duplo2x4/position.{c}")));
        names
    }

    fn initialize_episode(&self, physics: &mut Physics, rng: &mut dyn RngCore, task: usize) {
        for attempt in 0..MAX_RESET_ATTEMPTS {
            if attempt > 0 {
                physics.reset_data();
            }
            if self.try_initialize(physics, rng, task) {
                return;
            }
        }
        panic!("jaco: no initial state found in {MAX_RESET_ATTEMPTS} attempts");
    }

    fn observe(&self, physics: &Physics, obs: &mut [f64]) {
        let data = &physics.data;
        let (qpos, qvel, sensors) = (data.qpos(), data.qvel(), data.sensordata());
        for (k, &(q, _)) in self.arm.iter().enumerate() {
            let (s, c) = qpos[q].sin_cos();
            obs[2 * k] = s;
            obs[2 * k + 1] = c;
        }
        for (k, (&adr, axis)) in self.torque.iter().zip(&self.arm_axes).enumerate() {
            let t: f64 = (0..3).map(|i| sensors[adr + i] * axis[i]).sum();
            // The force-torque corruptor of PERFECT_FEATURES: sign(x)·log1p(|x|).
            obs[12 + k] = t.signum() * t.abs().ln_1p();
        }
        for (k, &(_, v)) in self.arm.iter().enumerate() {
            obs[18 + k] = qvel[v];
        }
        for (k, &(q, v)) in self.fingers.iter().enumerate() {
            obs[24 + k] = qpos[q];
            obs[27 + k] = qvel[v];
        }
        obs[30..33].copy_from_slice(&data.site_xpos()[self.pinch]);
        obs[33..42].copy_from_slice(&data.site_xmat()[self.pinch]);
        let mut i = 42;
        for &(adr, dim) in &self.prop_sensors {
            obs[i..i + dim].copy_from_slice(&sensors[adr..adr + dim]);
            i += dim;
        }
        debug_assert_eq!(i, INFO.obs_dim);
    }

    fn prop_qpos(&self) -> Option<usize> {
        Some(self.prop_qpos)
    }

    fn reward(&self, physics: &Physics, _task: usize) -> f64 {
        let data = &physics.data;
        let hand = data.site_xpos()[self.pinch];
        let target = data.xpos()[self.prop_body];
        let d: [f64; 3] = std::array::from_fn(|i| hand[i] - target[i]);
        self.reach.eval(norm(&d))
    }
}
