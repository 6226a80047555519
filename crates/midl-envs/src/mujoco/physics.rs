//! MuJoCo physics as dm_control's `mujoco.Physics` drives it: model loading from the unpacked
//! dm-control wheel, the reset context, the legacy step, the joint randomiser, and the state
//! that `Env::state` exchanges.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};

use mujoco_rs::mujoco_c::{mjtDisableBit, mjtJoint, mjtObj, mjtState};
use mujoco_rs::prelude::*;
use rand::{Rng, RngCore};

use super::MujocoError;
use crate::sample::{standard_normal as normal, uniform};

/// The environment variable that overrides where dm_control's model files are: a folder
/// holding `suite/` (and `third_party/kinova/`), laid out as in the dm-control wheel.
pub const ASSETS_ENV: &str = "MIDL_DM_CONTROL_DIR";

/// The folder `cargo xtask setup-mujoco` unpacks into, as the workspace's `.cargo/config.toml`
/// gives it at build time (absent when built outside the workspace).
const BUILT_IN_ASSETS: Option<&str> = option_env!("MIDL_DM_CONTROL_DIR");

/// The folder holding dm_control's `suite/`: `$MIDL_DM_CONTROL_DIR` at run time if set, else
/// the workspace's `.mujoco/dm_control` recorded at build time.
pub fn assets_dir() -> Result<PathBuf, MujocoError> {
    match std::env::var_os(ASSETS_ENV) {
        Some(dir) if !dir.is_empty() => Ok(PathBuf::from(dir)),
        _ => BUILT_IN_ASSETS
            .map(PathBuf::from)
            .ok_or(MujocoError::NoAssetsDir),
    }
}

/// Loads `<assets>/<relative>` once per process; later calls share the compiled model, of
/// which every environment takes its own copy (`mj_copyModel`, far cheaper than parsing).
pub(crate) fn load_model(relative: &str) -> Result<Arc<MjModel>, MujocoError> {
    load_cached(relative, "", |path| {
        MjModel::from_xml(path).map_err(|e| MujocoError::Load {
            path: path.to_owned(),
            message: format!("{e:?}"),
        })
    })
}

/// Builds the model of `<assets>/<relative>` with `build` once per process and `variant`
/// (a name for the edit `build` makes, empty for none); the file must exist.
pub(crate) fn load_cached(
    relative: &str,
    variant: &str,
    build: impl FnOnce(&Path) -> Result<MjModel, MujocoError>,
) -> Result<Arc<MjModel>, MujocoError> {
    /// Compiled models by (file, variant).
    type Cache = Mutex<HashMap<(PathBuf, String), Arc<MjModel>>>;
    static CACHE: OnceLock<Cache> = OnceLock::new();
    let path = assets_dir()?.join(relative);
    let key = (path.clone(), variant.to_owned());
    let cache = CACHE.get_or_init(Default::default);
    let mut cache = cache.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(model) = cache.get(&key) {
        return Ok(Arc::clone(model));
    }
    if !path.is_file() {
        return Err(MujocoError::MissingModel { path });
    }
    let model = Arc::new(build(&path)?);
    cache.insert(key, Arc::clone(&model));
    Ok(model)
}

/// The MuJoCo state components `Env::state` carries: time, qpos, qvel, actuator activations
/// and the solver's warm start, which is everything a step reads besides the control it sets
/// (MuJoCo's `mjSTATE_INTEGRATION` without the user inputs, which every step overwrites or
/// which the DMC tasks leave at zero).
pub(crate) const STATE_SPEC: u32 = mjtState::mjSTATE_TIME as u32
    | mjtState::mjSTATE_QPOS as u32
    | mjtState::mjSTATE_QVEL as u32
    | mjtState::mjSTATE_ACT as u32
    | mjtState::mjSTATE_WARMSTART as u32;

/// One simulation: this environment's copy of the model and its data.
#[derive(Debug)]
pub struct Physics {
    /// The simulation data (its model inside, owned so that a reset can disable actuation
    /// for its `mj_forward` as dm_control does).
    pub(crate) data: MjData<Box<MjModel>>,
    /// Physics steps per control step (dm_control's `n_sub_steps`, Gymnasium's `frame_skip`).
    pub(crate) n_sub_steps: usize,
    /// How a control step runs: dm_control's legacy step, or Gymnasium's `do_simulation`.
    pub(crate) scheme: StepScheme,
    /// qpos[0] before the last step (Gymnasium's rewards difference positions).
    pub(crate) qpos0_before: f64,
}

/// How one control step drives MuJoCo.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepScheme {
    /// dm_control's `Physics.step` with `legacy_step = True`: `mj_step2`, `n - 1` × `mj_step`,
    /// `mj_step1`.
    DmControl,
    /// Gymnasium's `MujocoEnv.do_simulation`: `n` × `mj_step`, then `mj_rnePostConstraint`.
    Gymnasium,
}

impl Physics {
    /// A physics for `model`, with `n_sub_steps = round(control_timestep / model timestep)`
    /// as dm_control's `compute_n_steps` (which refuses a ratio that is not whole).
    pub(crate) fn new(model: &MjModel, control_timestep: f64) -> Result<Self, MujocoError> {
        let dt = model.opt().timestep;
        let ratio = control_timestep / dt;
        let n = ratio.round();
        if !(n >= 1.0 && (ratio - n).abs() < 1e-8) {
            return Err(MujocoError::Timestep {
                control: control_timestep,
                physics: dt,
            });
        }
        let data = MjData::new(Box::new(model.clone()));
        Ok(Physics {
            data,
            n_sub_steps: n as usize,
            scheme: StepScheme::DmControl,
            qpos0_before: 0.0,
        })
    }

    /// Physics steps per control step (dm_control's `n_sub_steps`, Gymnasium's `frame_skip`).
    pub fn n_sub_steps(&self) -> usize {
        self.n_sub_steps
    }

    /// The model.
    pub fn model(&self) -> &MjModel {
        self.data.model()
    }

    /// Simulated seconds since the reset.
    pub fn data_time(&self) -> f64 {
        self.data.ffi().time
    }

    /// Number of contacts in the current state.
    pub fn ncon(&self) -> usize {
        self.data.ffi().ncon as usize
    }

    /// Generalised positions.
    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    /// Generalised velocities.
    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    /// The controls of the last step (in the actuators' own units, inside their ranges).
    pub fn ctrl(&self) -> &[f64] {
        self.data.ctrl()
    }

    /// Every body's world position in the current state, in body order (the world first).
    pub fn xpos(&self) -> &[[f64; 3]] {
        self.data.xpos()
    }

    /// Each joint's range `(low, high)` as compiled (radians for hinges), in joint order.
    pub fn joint_ranges(&self) -> Vec<(f64, f64)> {
        self.model()
            .jnt_range()
            .iter()
            .map(|r| (r[0], r[1]))
            .collect()
    }

    /// Seconds of simulated time per control step.
    pub(crate) fn control_dt(&self) -> f64 {
        self.model().opt().timestep * self.n_sub_steps as f64
    }

    /// Id of a named body; panics if the model has none (a domain's names are constants).
    pub(crate) fn body(&self, name: &str) -> usize {
        self.id(mjtObj::mjOBJ_BODY, name)
    }

    /// Start of a named sensor's values in `sensordata`; panics if there is none.
    pub(crate) fn sensor_adr(&self, name: &str) -> usize {
        let id = self.id(mjtObj::mjOBJ_SENSOR, name);
        self.model().sensor_adr()[id] as usize
    }

    /// Every joint's name, in joint order.
    pub(crate) fn joint_names(&self) -> Vec<String> {
        let m = self.model();
        (0..m.ffi().njnt as usize)
            .map(|j| {
                m.id_to_name(MjtObjBase::mjOBJ_JOINT, j)
                    .unwrap_or_default()
                    .to_owned()
            })
            .collect()
    }

    /// Id of a named joint; panics if there is none.
    pub(crate) fn joint(&self, name: &str) -> usize {
        self.id(mjtObj::mjOBJ_JOINT, name)
    }

    fn id(&self, kind: mjtObj, name: &str) -> usize {
        // `mjtObj` and `MjtObjBase` share their values.
        // SAFETY: both are `#[repr(u32)]`-style C enums with the same discriminants.
        let base: MjtObjBase = unsafe { std::mem::transmute(kind as u32) };
        self.model()
            .name_to_id(base, name)
            .unwrap_or_else(|| panic!("the model has no {kind:?} named `{name}`"))
    }

    /// dm_control's `reset_context` entry: `mj_resetData`, which zeroes velocities, controls,
    /// time and the warm start and puts qpos at the model's `qpos0`.
    pub(crate) fn reset_data(&mut self) {
        self.data.reset();
    }

    /// dm_control's `reset_context` exit (`after_reset`): `mj_forward` with actuation
    /// disabled, so that every derived quantity (kinematics, sensors, acceleration-stage
    /// sensors included) matches qpos and qvel as dm_control computes them.
    pub(crate) fn after_reset(&mut self) {
        let flag = mjtDisableBit::mjDSBL_ACTUATION as i32;
        let saved = self.data.model_opt().disableflags;
        self.data.model_opt_mut().disableflags = saved | flag;
        self.data.forward();
        self.data.model_opt_mut().disableflags = saved;
    }

    /// Whether anything touches at the current positions, found by MuJoCo's kinematics and
    /// collision stages alone (`mj_kinematics`, `mj_collision`), which find the contacts a full
    /// `mj_forward` would, for a fraction of its cost. For the rejection loops of the
    /// initial-state samplers, where dm_control runs a whole `mj_forward` per attempt only to
    /// read `ncon`; [`DmcEnv::reset`](super::DmcEnv) finishes with [`Physics::after_reset`],
    /// so the state it leaves is dm_control's.
    pub(crate) fn touches(&mut self) -> bool {
        self.data.kinematics();
        self.data.collision();
        self.ncon() > 0
    }

    /// Sets the controls and advances one control step. With [`StepScheme::DmControl`], the
    /// way dm_control's legacy `Physics.step` does (`legacy_step = True`): `mj_step2` (the
    /// position stage of this state is already computed), `n_sub_steps - 1` full `mj_step`s,
    /// then `mj_step1`, so that kinematics and position/velocity sensors are those of the new
    /// state. With [`StepScheme::Gymnasium`]: `n_sub_steps` × `mj_step`, then
    /// `mj_rnePostConstraint`.
    pub(crate) fn step(&mut self, ctrl: &[f64]) {
        self.qpos0_before = self.data.qpos()[0];
        self.data.ctrl_mut().copy_from_slice(ctrl);
        match self.scheme {
            StepScheme::DmControl => {
                self.data.step2();
                for _ in 1..self.n_sub_steps {
                    self.data.step();
                }
                self.data.step1();
            }
            StepScheme::Gymnasium => {
                for _ in 0..self.n_sub_steps {
                    self.data.step();
                }
                self.data.rne_post_constraint();
            }
        }
    }

    /// dm_control's `randomize_limited_and_rotational_joints`: limited hinges and slides
    /// uniform in their range, limited balls a random rotation of at most the range's upper
    /// bound, unlimited hinges uniform in `[-π, π]`, unlimited balls uniform on the unit
    /// 3-sphere, free joints' quaternions normalised `rand(4)` (dm_control's own choice, kept
    /// for comparability), free joints' positions untouched.
    pub(crate) fn randomize_limited_and_rotational_joints(&mut self, rng: &mut dyn RngCore) {
        let njnt = self.model().ffi().njnt as usize;
        for j in 0..njnt {
            let (kind, limited, range, adr) = {
                let m = self.model();
                (
                    m.jnt_type()[j],
                    m.jnt_limited()[j],
                    m.jnt_range()[j],
                    m.jnt_qposadr()[j] as usize,
                )
            };
            let qpos = self.data.qpos_mut();
            match (kind, limited) {
                (mjtJoint::mjJNT_HINGE | mjtJoint::mjJNT_SLIDE, true) => {
                    qpos[adr] = uniform(rng, range[0], range[1]);
                }
                (mjtJoint::mjJNT_BALL, true) => {
                    let q = random_limited_quaternion(rng, range[1]);
                    qpos[adr..adr + 4].copy_from_slice(&q);
                }
                (mjtJoint::mjJNT_HINGE, false) => {
                    qpos[adr] = uniform(rng, -std::f64::consts::PI, std::f64::consts::PI);
                }
                (mjtJoint::mjJNT_BALL, false) => {
                    let q = normalised([normal(rng), normal(rng), normal(rng), normal(rng)]);
                    qpos[adr..adr + 4].copy_from_slice(&q);
                }
                (mjtJoint::mjJNT_FREE, false) => {
                    let q = normalised([rng.random(), rng.random(), rng.random(), rng.random()]);
                    qpos[adr + 3..adr + 7].copy_from_slice(&q);
                }
                _ => {}
            }
        }
    }

    /// Length of the MuJoCo part of the state.
    pub(crate) fn state_len(&self) -> usize {
        self.model().state_size(STATE_SPEC)
    }

    /// Writes the MuJoCo part of the state.
    pub(crate) fn read_state(&self, out: &mut [f64]) {
        let n = self.data.read_state_into(STATE_SPEC, out);
        debug_assert_eq!(n, out.len());
    }

    /// Restores a state written by [`read_state`](Self::read_state) and recomputes what
    /// depends on it (`mj_forward`), as the end of every step leaves it.
    pub(crate) fn write_state(&mut self, state: &[f64]) {
        self.data
            .set_state(state, STATE_SPEC)
            .expect("a state of the right length");
        self.data.forward();
    }

    /// Starts from a given physics state the way dm_control's `reset_context` leaves it:
    /// `mj_resetData`, then qpos and qvel set, then `mj_forward`.
    pub(crate) fn reset_to(&mut self, qpos: &[f64], qvel: &[f64]) {
        self.reset_data();
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.after_reset();
    }
}

fn normalised(q: [f64; 4]) -> [f64; 4] {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    q.map(|v| v / n)
}

/// dm_control's `random_limited_quaternion`: a rotation about a uniformly random axis by an
/// angle uniform in `[0, limit]`, as `mju_axisAngle2Quat` writes it.
fn random_limited_quaternion(rng: &mut dyn RngCore, limit: f64) -> [f64; 4] {
    let axis = normalised([normal(rng), normal(rng), normal(rng), 0.0]);
    let angle = rng.random::<f64>() * limit;
    let (s, c) = (angle / 2.0).sin_cos();
    [c, axis[0] * s, axis[1] * s, axis[2] * s]
}
