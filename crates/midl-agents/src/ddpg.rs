//! Skill-conditioned DDPG, as URLB's `agent/ddpg.py` runs it on states.
//!
//! - Actor `π(a|s, z)`: the input is the state with the skill's one-hot appended; a trunk
//!   `Linear → LayerNorm → tanh`, then `Linear → ReLU → Linear → tanh` gives the mean `μ` in
//!   `[-1, 1]^A`. Acting adds Gaussian noise of a fixed std and clamps to `[-1, 1]` (URLB's
//!   `TruncatedNormal.sample(clip=None)`).
//! - Critic: the same trunk over `[s, z, a]`, then two heads `Linear → ReLU → Linear` giving
//!   `Q1, Q2` (URLB's double-Q critic).
//! - Critic update: `y = r + γ·(1 − terminal)·min(Q1⁻, Q2⁻)(s', a')` with `a' = μ(s', z)` plus
//!   noise clipped at `stddev_clip`, `Q⁻` the target critic; loss `mean (Q1 − y)² + mean (Q2 − y)²`.
//! - Actor update: `−mean min(Q1, Q2)(s, a)` with `a = μ(s, z)` plus clipped noise; the clamp to
//!   `[-1, 1]` passes the gradient straight through, as URLB's `_clamp` does.
//! - Then the target critic moves toward the critic by Polyak averaging with `critic_target_tau`.
//!
//! Actions are in `[-1, 1]` on the network side; [`Ddpg::act`] scales them by the environment's
//! action bound, and [`Ddpg::update`] divides the stored (environment) actions by it. The reward
//! of a batch is computed by the caller (the intrinsic reward), as URLB does at update time.
//! One-step TD targets: URLB uses 3-step returns, which with per-skill sub-buffers and an
//! intrinsic reward computed on the sampled batch would need every intermediate transition's
//! reward; the toy's episodes are long enough that one step loses little.

use midl_core::nn::{Activation, Init, LayerNorm, Linear, Mlp, MlpConfig, MlpWorkspace};
use midl_core::optim::{polyak_update, Adam, AdamConfig};
use midl_core::rng::{fill_normal, Rng};
use midl_core::{Exec, Mat, MatRef, ParamStore, Tape, Var};
use midl_models::Batch;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// DDPG's hyperparameters. Every key is optional in a config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DdpgConfig {
    /// Width of the trunk and of every hidden layer of actor and critic; at least 1. Default 32,
    /// for the 2-D toy (the reference benchmark's toy policy is `2 → 64 → 64 → 2`; URLB uses
    /// 1024 for DeepMind Control).
    pub hidden_dim: usize,
    /// Adam learning rate of actor and critic; positive. Default `1e-3`, the reference
    /// benchmark's toy (URLB uses `1e-4` for 2M-step runs; the toy has 5k steps).
    pub lr: f64,
    /// Polyak coefficient of the target critic after every update, in (0, 1]. Default 0.01
    /// (URLB `critic_target_tau`).
    pub critic_target_tau: f64,
    /// Discount γ in [0, 1]. Default 0.9 for the toy (URLB: 0.99): the critic's targets then
    /// stay within about ten steps' rewards, which Adam at `1e-3` fits within a 5000-step run,
    /// and reaching a quadrant takes a few steps.
    pub discount: f64,
    /// Std of the Gaussian exploration noise on `[-1, 1]` actions; non-negative. Default 0.2
    /// (URLB `stddev_schedule`).
    pub stddev: f64,
    /// Clip of the noise in the critic target and actor loss; non-negative. Default 0.3 (URLB
    /// `stddev_clip`).
    pub stddev_clip: f64,
}

impl Default for DdpgConfig {
    fn default() -> Self {
        DdpgConfig {
            hidden_dim: 32,
            lr: 1e-3,
            critic_target_tau: 0.01,
            discount: 0.9,
            stddev: 0.2,
            stddev_clip: 0.3,
        }
    }
}

impl DdpgConfig {
    /// Checks every value against its documented range; the error names the key under `prefix`.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        let key = |k: &str| format!("{prefix}.{k}");
        if self.hidden_dim == 0 {
            return Err(Error::config(key("hidden_dim"), "must be at least 1"));
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(Error::config(
                key("lr"),
                format!("{} must be positive and finite", self.lr),
            ));
        }
        if !(self.critic_target_tau > 0.0 && self.critic_target_tau <= 1.0) {
            return Err(Error::config(
                key("critic_target_tau"),
                format!("{} must be in (0, 1]", self.critic_target_tau),
            ));
        }
        if !(0.0..=1.0).contains(&self.discount) {
            return Err(Error::config(
                key("discount"),
                format!("{} must be in [0, 1]", self.discount),
            ));
        }
        for (name, v) in [("stddev", self.stddev), ("stddev_clip", self.stddev_clip)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::config(
                    key(name),
                    format!("{v} must be non-negative and finite"),
                ));
            }
        }
        Ok(())
    }
}

/// What one [`Ddpg::update`] reports.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DdpgStats {
    /// `mean (Q1 − y)² + mean (Q2 − y)²` before the step.
    pub critic_loss: f32,
    /// `−mean min(Q1, Q2)` of the actor's actions before its step.
    pub actor_loss: f32,
    /// Mean TD target `y`.
    pub target_q: f32,
}

/// `Linear → LayerNorm → tanh`, URLB's trunk.
#[derive(Debug, Clone, Copy)]
struct Trunk {
    linear: Linear,
    norm: LayerNorm,
}

impl Trunk {
    fn new(
        store: &mut ParamStore<f32>,
        prefix: &str,
        in_dim: usize,
        out_dim: usize,
        rng: &mut Rng,
    ) -> Self {
        let init = Init::Orthogonal { gain: 1.0 };
        let linear = Linear::new(store, &format!("{prefix}.0"), in_dim, out_dim, init, rng);
        let norm = LayerNorm::new(store, &format!("{prefix}.1"), out_dim);
        Trunk { linear, norm }
    }

    fn forward(&self, tape: &mut Tape<f32>, store: &ParamStore<f32>, x: Var) -> Var {
        let h = self.linear.forward(tape, store, x);
        let h = self.norm.forward(tape, store, h);
        tape.tanh(h)
    }

    fn forward_inference(&self, store: &ParamStore<f32>, x: MatRef<'_, f32>, ws: &mut Workspace) {
        let exec = ws.mlp.exec();
        self.linear.forward_inference(store, x, &mut ws.pre, exec);
        self.norm
            .forward_inference(store, ws.pre.as_ref(), &mut ws.trunk, &mut ws.stats);
        Activation::Tanh.apply_inplace(&mut ws.trunk);
    }
}

/// Buffers of a tape-free forward pass.
#[derive(Debug)]
struct Workspace {
    pre: Mat<f32>,
    trunk: Mat<f32>,
    stats: Mat<f32>,
    mlp: MlpWorkspace<f32>,
}

impl Default for Workspace {
    fn default() -> Self {
        Workspace {
            pre: Mat::new(),
            trunk: Mat::new(),
            stats: Mat::new(),
            mlp: MlpWorkspace::new(),
        }
    }
}

/// The actor network.
#[derive(Debug, Clone)]
struct Actor {
    trunk: Trunk,
    policy: Mlp,
}

/// The critic network; the target critic is the same network over another store.
#[derive(Debug, Clone)]
struct Critic {
    trunk: Trunk,
    q1: Mlp,
    q2: Mlp,
}

impl Critic {
    /// `min(Q1, Q2)` without a tape into `out` (n), for the TD target.
    fn min_q_inference(
        &self,
        store: &ParamStore<f32>,
        x: MatRef<'_, f32>,
        ws: &mut Workspace,
        out: &mut [f32],
    ) {
        self.trunk.forward_inference(store, x, ws);
        let q1 = self
            .q1
            .forward_inference(store, ws.trunk.as_ref(), &mut ws.mlp);
        for (i, o) in out.iter_mut().enumerate() {
            *o = q1[(i, 0)];
        }
        let q2 = self
            .q2
            .forward_inference(store, ws.trunk.as_ref(), &mut ws.mlp);
        for (i, o) in out.iter_mut().enumerate() {
            *o = o.min(q2[(i, 0)]);
        }
    }

    fn forward(&self, tape: &mut Tape<f32>, store: &ParamStore<f32>, x: Var) -> (Var, Var) {
        let h = self.trunk.forward(tape, store, x);
        (
            self.q1.forward(tape, store, h),
            self.q2.forward(tape, store, h),
        )
    }
}

/// The parts of a [`Ddpg`] that a checkpoint saves and restores.
pub(crate) struct DdpgState<'a> {
    pub actor: &'a mut ParamStore<f32>,
    pub actor_opt: &'a mut Adam<f32>,
    pub critic: &'a mut ParamStore<f32>,
    pub critic_target: &'a mut ParamStore<f32>,
    pub critic_opt: &'a mut Adam<f32>,
}

/// A skill-conditioned DDPG agent (see the [module docs](self)).
#[derive(Debug)]
pub struct Ddpg {
    config: DdpgConfig,
    state_dim: usize,
    action_dim: usize,
    num_skills: usize,
    action_scale: f32,
    actor: Actor,
    actor_store: ParamStore<f32>,
    actor_opt: Adam<f32>,
    critic: Critic,
    critic_store: ParamStore<f32>,
    critic_target: ParamStore<f32>,
    critic_opt: Adam<f32>,
    tape: Tape<f32>,
    actor_tape: Tape<f32>,
    ws: Workspace,
    /// `[s, onehot(z)]` of the batch, then of `s'`: (n, state_dim + num_skills).
    x_actor: Mat<f32>,
    /// `[s, onehot(z), a]`: (n, state_dim + num_skills + action_dim).
    x_critic: Mat<f32>,
    /// Noisy, clamped actions of the batch: (n, action_dim).
    actions: Mat<f32>,
    noise: Vec<f32>,
    target: Mat<f32>,
    min_q: Vec<f32>,
    /// One row for acting.
    x_act: Mat<f32>,
    /// Standard normal noise of one action.
    act_noise: Vec<f64>,
}

impl Ddpg {
    /// A fresh agent for states of `state_dim`, actions of `action_dim` in
    /// `[-action_scale, action_scale]`, and skills `0..num_skills` (one-hot appended to the
    /// state). Weights are drawn with `rng`.
    pub fn new(
        config: DdpgConfig,
        state_dim: usize,
        action_dim: usize,
        num_skills: usize,
        action_scale: f64,
        rng: &mut Rng,
    ) -> Self {
        let h = config.hidden_dim;
        let head = |dims: &[usize], out: Activation| MlpConfig {
            activation: Activation::Relu,
            output_activation: out,
            init: Init::Orthogonal { gain: 1.0 },
            ..MlpConfig::new(dims)
        };
        let mut actor_store = ParamStore::new();
        let actor = Actor {
            trunk: Trunk::new(&mut actor_store, "trunk", state_dim + num_skills, h, rng),
            policy: Mlp::new(
                &mut actor_store,
                "policy",
                &head(&[h, h, action_dim], Activation::Tanh),
                rng,
            ),
        };
        let mut critic_store = ParamStore::new();
        let critic = Critic {
            trunk: Trunk::new(
                &mut critic_store,
                "trunk",
                state_dim + num_skills + action_dim,
                h,
                rng,
            ),
            q1: Mlp::new(
                &mut critic_store,
                "Q1",
                &head(&[h, h, 1], Activation::Identity),
                rng,
            ),
            q2: Mlp::new(
                &mut critic_store,
                "Q2",
                &head(&[h, h, 1], Activation::Identity),
                rng,
            ),
        };
        let adam = AdamConfig {
            lr: config.lr,
            ..AdamConfig::default()
        };
        Self {
            actor_opt: Adam::new(&actor_store, adam),
            critic_opt: Adam::new(&critic_store, adam),
            critic_target: critic_store.clone(),
            config,
            state_dim,
            action_dim,
            num_skills,
            action_scale: action_scale as f32,
            actor,
            actor_store,
            critic,
            critic_store,
            tape: Tape::new(),
            actor_tape: Tape::new(),
            ws: Workspace::default(),
            x_actor: Mat::new(),
            x_critic: Mat::new(),
            actions: Mat::new(),
            noise: Vec::new(),
            target: Mat::new(),
            min_q: Vec::new(),
            x_act: Mat::zeros(1, state_dim + num_skills),
            act_noise: vec![0.0; action_dim],
        }
    }

    /// The config the agent was built with.
    pub fn config(&self) -> &DdpgConfig {
        &self.config
    }

    /// How the updates and tape-free passes run from now on: handed to the tapes, the
    /// workspace and both optimisers (one thread unless set; the values do not depend on it).
    pub fn set_exec(&mut self, exec: Exec) {
        self.tape.set_exec(exec);
        self.actor_tape.set_exec(exec);
        self.ws.mlp.set_exec(exec);
        self.actor_opt.set_exec(exec);
        self.critic_opt.set_exec(exec);
    }

    /// What a checkpoint holds of the agent, by name: the actor's, the critic's and the target
    /// critic's parameters, and the two optimisers. Everything else of the agent is scratch
    /// that the next call overwrites.
    pub(crate) fn learned_state_mut(&mut self) -> DdpgState<'_> {
        DdpgState {
            actor: &mut self.actor_store,
            actor_opt: &mut self.actor_opt,
            critic: &mut self.critic_store,
            critic_target: &mut self.critic_target,
            critic_opt: &mut self.critic_opt,
        }
    }

    /// The action for state `s` and skill `z`, in environment units: the actor's mean plus
    /// Gaussian noise of std `stddev` when `explore`, clamped to `[-1, 1]`, times the action
    /// bound.
    ///
    /// s: (state_dim), out: (action_dim).
    #[track_caller]
    pub fn act(&mut self, s: &[f64], z: usize, explore: bool, rng: &mut Rng, out: &mut [f64]) {
        assert_eq!(
            (s.len(), out.len()),
            (self.state_dim, self.action_dim),
            "Ddpg::act: lengths"
        );
        assert!(
            z < self.num_skills,
            "Ddpg::act: skill {z} of {}",
            self.num_skills
        );
        for (j, &v) in s.iter().enumerate() {
            self.x_act[(0, j)] = v as f32;
        }
        for k in 0..self.num_skills {
            self.x_act[(0, self.state_dim + k)] = if k == z { 1.0 } else { 0.0 };
        }
        self.actor
            .trunk
            .forward_inference(&self.actor_store, self.x_act.as_ref(), &mut self.ws);
        let mu = self.actor.policy.forward_inference(
            &self.actor_store,
            self.ws.trunk.as_ref(),
            &mut self.ws.mlp,
        );
        if explore {
            fill_normal(&mut self.act_noise, rng);
        } else {
            self.act_noise.fill(0.0);
        }
        for (j, o) in out.iter_mut().enumerate() {
            let a =
                (f64::from(mu[(0, j)]) + self.act_noise[j] * self.config.stddev).clamp(-1.0, 1.0);
            *o = a * f64::from(self.action_scale);
        }
    }

    /// One critic step, one actor step and the target update on `batch` with the intrinsic
    /// `reward` and the `not_done` mask of each row; `rng` draws the target and actor noise.
    ///
    /// reward, not_done: (n).
    #[track_caller]
    pub fn update(
        &mut self,
        batch: &Batch,
        reward: &[f32],
        not_done: &[f32],
        rng: &mut Rng,
    ) -> Result<DdpgStats> {
        let n = batch.len();
        assert_eq!(
            (reward.len(), not_done.len()),
            (n, n),
            "Ddpg::update: one reward and mask per row"
        );
        let (da, nz) = (self.action_dim, self.num_skills);
        let clip = self.config.stddev_clip as f32;
        let std = self.config.stddev as f32;

        // TD target from s': a' = μ(s', z) + clipped noise, then the target critic's min.
        fill_inputs(
            &mut self.x_actor,
            batch.s_next.as_ref(),
            &batch.z,
            nz,
            None,
            1.0,
        );
        self.actor
            .trunk
            .forward_inference(&self.actor_store, self.x_actor.as_ref(), &mut self.ws);
        let mu_next = self.actor.policy.forward_inference(
            &self.actor_store,
            self.ws.trunk.as_ref(),
            &mut self.ws.mlp,
        );
        self.actions.resize_with(n, da, |_, _| 0.0);
        self.noise.resize(n * da, 0.0);
        fill_normal(&mut self.noise, rng);
        for j in 0..da {
            for i in 0..n {
                let eps = (self.noise[j * n + i] * std).clamp(-clip, clip);
                self.actions[(i, j)] = (mu_next[(i, j)] + eps).clamp(-1.0, 1.0);
            }
        }
        fill_inputs(
            &mut self.x_critic,
            batch.s_next.as_ref(),
            &batch.z,
            nz,
            Some(self.actions.as_ref()),
            1.0,
        );
        self.min_q.resize(n, 0.0);
        self.critic.min_q_inference(
            &self.critic_target,
            self.x_critic.as_ref(),
            &mut self.ws,
            &mut self.min_q,
        );
        self.target.resize_with(n, 1, |_, _| 0.0);
        let gamma = self.config.discount as f32;
        let mut target_sum = 0.0f64;
        for i in 0..n {
            let y = reward[i] + gamma * not_done[i] * self.min_q[i];
            self.target[(i, 0)] = y;
            target_sum += f64::from(y);
        }

        // Critic step on (s, z, a) with the stored actions rescaled to [-1, 1].
        fill_inputs(
            &mut self.x_critic,
            batch.s.as_ref(),
            &batch.z,
            nz,
            Some(batch.a.as_ref()),
            1.0 / self.action_scale,
        );
        self.tape.clear();
        let x = self.tape.constant(self.x_critic.as_ref());
        let y = self.tape.constant(self.target.as_ref());
        let (q1, q2) = self.critic.forward(&mut self.tape, &self.critic_store, x);
        let e1 = self.tape.sub(q1, y);
        let e1 = self.tape.square(e1);
        let l1 = self.tape.mean(e1);
        let e2 = self.tape.sub(q2, y);
        let e2 = self.tape.square(e2);
        let l2 = self.tape.mean(e2);
        let critic_loss = self.tape.add(l1, l2);
        let critic_loss_value = self.tape.scalar(critic_loss);
        if !critic_loss_value.is_finite() {
            return Err(Error::NonFinite {
                what: "critic loss",
            });
        }
        self.tape.backward(critic_loss);
        self.tape.accumulate_grads(&mut self.critic_store);
        self.critic_opt.step(&mut self.critic_store);
        self.critic_store.zero_grads();

        // Actor step: μ(s, z) on its own tape; the critic's gradient with respect to the action
        // (from a second tape, through the just-updated critic as URLB does) seeds it.
        fill_inputs(&mut self.x_actor, batch.s.as_ref(), &batch.z, nz, None, 1.0);
        self.actor_tape.clear();
        let xa = self.actor_tape.constant(self.x_actor.as_ref());
        let h = self
            .actor
            .trunk
            .forward(&mut self.actor_tape, &self.actor_store, xa);
        let mu = self
            .actor
            .policy
            .forward(&mut self.actor_tape, &self.actor_store, h);
        fill_normal(&mut self.noise, rng);
        {
            let mu_value = self.actor_tape.value(mu);
            for j in 0..da {
                for i in 0..n {
                    let eps = (self.noise[j * n + i] * std).clamp(-clip, clip);
                    self.actions[(i, j)] = (mu_value[(i, j)] + eps).clamp(-1.0, 1.0);
                }
            }
        }
        self.tape.clear();
        let sz = self.tape.constant(self.x_actor.as_ref());
        let a = self.tape.input(self.actions.as_ref());
        let x = self.tape.concat_cols(&[sz, a]);
        let (q1, q2) = self.critic.forward(&mut self.tape, &self.critic_store, x);
        let q = self.tape.min(q1, q2);
        let q = self.tape.mean(q);
        let actor_loss = self.tape.neg(q);
        let actor_loss_value = self.tape.scalar(actor_loss);
        if !actor_loss_value.is_finite() {
            return Err(Error::NonFinite { what: "actor loss" });
        }
        self.tape.backward(actor_loss);
        let grad_a = self
            .tape
            .grad(a)
            .expect("the actor loss depends on the action");
        self.actor_tape.backward_with(mu, grad_a.as_ref());
        self.actor_tape.accumulate_grads(&mut self.actor_store);
        self.actor_opt.step(&mut self.actor_store);
        self.actor_store.zero_grads();

        polyak_update(
            &mut self.critic_target,
            &self.critic_store,
            self.config.critic_target_tau,
        );
        Ok(DdpgStats {
            critic_loss: critic_loss_value,
            actor_loss: actor_loss_value,
            target_q: (target_sum / n as f64) as f32,
        })
    }
}

/// Writes `[s, onehot(z), a·scale]` (or `[s, onehot(z)]` without `a`) into `x`, resizing it.
fn fill_inputs(
    x: &mut Mat<f32>,
    s: MatRef<'_, f32>,
    z: &[usize],
    nz: usize,
    a: Option<MatRef<'_, f32>>,
    scale: f32,
) {
    let (n, ds) = (s.nrows(), s.ncols());
    let da = a.map_or(0, |a| a.ncols());
    x.resize_with(n, ds + nz + da, |_, _| 0.0);
    for j in 0..ds {
        for i in 0..n {
            x[(i, j)] = s[(i, j)];
        }
    }
    for k in 0..nz {
        for (i, &zi) in z.iter().enumerate() {
            x[(i, ds + k)] = if zi == k { 1.0 } else { 0.0 };
        }
    }
    if let Some(a) = a {
        for j in 0..da {
            for i in 0..n {
                x[(i, ds + nz + j)] = a[(i, j)] * scale;
            }
        }
    }
}
