//! Replaying an action sequence through a DeepMind Control environment, from a seed's initial
//! state or from a given physics state: the library side of `midl envs rollout`.

use serde::Deserialize;

use super::{DmcEnv, MujocoError};
pub use crate::replay::Trajectory;
use crate::{replay, BoxSpec, Env, Error, Result};

/// A physics state to start an episode from, as JSON `{"qpos": [...], "qvel": [...]}`, and for
/// an environment with a prop (jaco's Duplo brick) optionally `"prop": {"pos": [x, y, z],
/// "quat": [w, x, y, z]}`; the rest of the physics state is reset as dm_control's
/// `reset_context` leaves it.
///
/// `qvel` always holds all of the model's `nv` velocities (jaco: the 9 robot joints, then the
/// brick's linear and angular velocity). `qpos` holds all `nq` positions, or, when `prop` is
/// given, every position but the prop's free joint (jaco: the 9 robot joints), the prop's
/// pose coming from `prop`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitState {
    /// Generalised positions: the model's `nq`, or `nq − 7` when `prop` is given.
    pub qpos: Vec<f64>,
    /// Generalised velocities, the model's `nv` of them.
    pub qvel: Vec<f64>,
    /// The prop's pose, for an environment that has one.
    #[serde(default)]
    pub prop: Option<PropPose>,
}

/// The pose of a prop's free joint.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PropPose {
    /// Position in the world frame, m.
    pub pos: [f64; 3],
    /// Orientation as a unit quaternion (w, x, y, z).
    pub quat: [f64; 4],
}

/// How far a prop quaternion's norm may be from 1.
const QUAT_NORM_TOLERANCE: f64 = 1e-6;

impl InitState {
    /// A state of the whole model: `qpos` (nq) and `qvel` (nv), no separate prop pose.
    pub fn new(qpos: Vec<f64>, qvel: Vec<f64>) -> Self {
        InitState {
            qpos,
            qvel,
            prop: None,
        }
    }

    /// Parses the JSON form; the error is one sentence naming the problem.
    pub fn from_json(text: &str) -> std::result::Result<Self, MujocoError> {
        serde_json::from_str(text)
            .map_err(|e| MujocoError::Input(format!("the initial state is not valid: {e}")))
    }

    /// Checks lengths and finiteness against a model with `nq` positions and `nv` velocities
    /// whose prop's free joint, if it has one, starts at `prop_adr` of qpos; returns the full
    /// qpos (the prop's pose put in place).
    pub(crate) fn full_qpos(
        &self,
        nq: usize,
        nv: usize,
        domain: &str,
        prop_adr: Option<usize>,
    ) -> Result<Vec<f64>> {
        let given_nq = match (&self.prop, prop_adr) {
            (Some(_), None) => {
                return Err(Error::config(
                    "prop",
                    "given",
                    format!("{domain} has no prop; give its state as qpos and qvel"),
                ))
            }
            (Some(_), Some(_)) => nq - 7,
            (None, _) => nq,
        };
        for (what, values, n) in [("qpos", &self.qpos, given_nq), ("qvel", &self.qvel, nv)] {
            if values.len() != n {
                let with = if self.prop.is_some() {
                    " besides the prop's pose"
                } else {
                    ""
                };
                return Err(Error::config(
                    what,
                    values.len(),
                    format!("the initial state's {what} must have {n} values{with}"),
                ));
            }
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(Error::config(
                    format!("{what}[{i}]"),
                    values[i],
                    "must be a finite number",
                ));
            }
        }
        let (Some(prop), Some(adr)) = (&self.prop, prop_adr) else {
            return Ok(self.qpos.clone());
        };
        for (what, values) in [("prop.pos", &prop.pos[..]), ("prop.quat", &prop.quat[..])] {
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(Error::config(
                    format!("{what}[{i}]"),
                    values[i],
                    "must be a finite number",
                ));
            }
        }
        let norm = prop.quat.iter().map(|v| v * v).sum::<f64>().sqrt();
        if (norm - 1.0).abs() > QUAT_NORM_TOLERANCE {
            return Err(Error::config(
                "prop.quat",
                prop.quat,
                format!("must be a unit quaternion (its norm is {norm})"),
            ));
        }
        let mut qpos = Vec::with_capacity(nq);
        qpos.extend_from_slice(&self.qpos[..adr]);
        qpos.extend_from_slice(&prop.pos);
        qpos.extend_from_slice(&prop.quat);
        qpos.extend_from_slice(&self.qpos[adr..]);
        Ok(qpos)
    }
}

/// Parses actions as CSV without a header, one action per row with `action_dim` numbers in
/// `[-1, 1]`; the error names the first bad row (counted from 1) and column.
pub fn parse_actions_csv(
    text: &str,
    action_dim: usize,
) -> std::result::Result<Vec<Vec<f64>>, MujocoError> {
    replay::parse_actions_csv(text, &BoxSpec::symmetric(action_dim, 1.0)).map_err(input)
}

/// A rollout file's error as [`MujocoError::Input`], any other as it is.
fn input(err: Error) -> MujocoError {
    match err {
        Error::InvalidInput(message) => MujocoError::Input(message),
        other => MujocoError::Env(other),
    }
}

/// Replays `actions` in `env` from `init` if given, else from the initial state that `seed`
/// draws (a `ChaCha8Rng` seeded with `seed`, as the contract suite does).
///
/// More actions than the episode's time limit, or an invalid action, is an error.
pub fn rollout(
    env: &mut DmcEnv,
    seed: u64,
    init: Option<&InitState>,
    actions: &[Vec<f64>],
) -> std::result::Result<Trajectory, MujocoError> {
    let Some(init) = init else {
        return replay::rollout(env, seed, actions).map_err(input);
    };
    replay::check_length(env, actions).map_err(input)?;
    let mut initial_obs = vec![0.0; env.obs_dim()];
    env.reset_to(init, &mut initial_obs)?;
    replay::replay(env, initial_obs, actions).map_err(input)
}
