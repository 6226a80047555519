//! Skill-conditioned DDPG, as URLB's `agent/ddpg.py` runs it on states.
//!
//! - Actor `π(a|s, z)`: the input is the state with the skill's vector appended (a one-hot for
//!   skills that are indices, the method's own vector otherwise: URLB's `meta`); a trunk
//!   `Linear → LayerNorm → tanh`, then `Linear → ReLU → Linear → tanh` gives the mean `μ` in
//!   `[-1, 1]^A`. Acting adds Gaussian noise of a fixed std and clamps to `[-1, 1]` (URLB's
//!   `TruncatedNormal.sample(clip=None)`).
//! - Critic: the same trunk over `[s, z, a]`, then two heads `Linear → ReLU → Linear` giving
//!   `Q1, Q2` (URLB's double-Q critic). With successor features (APS's `CriticSF`) each head
//!   gives a vector `ψ` of the skill's width and `Q = ⟨z, ψ⟩`.
//! - Critic update: `y = r + d·min(Q1⁻, Q2⁻)(s', a')` with `a' = μ(s', z)` plus noise clipped
//!   at `stddev_clip`, `Q⁻` the target critic, and each row's discount `d` from the replay:
//!   `γ^n` over `n = nstep` steps, 0 after a terminal state (URLB's `replay_buffer.py`, whose
//!   `s'` is then `s_{t+n}` and `r` the discounted sum of the `n` rewards); loss
//!   `mean (Q1 − y)² + mean (Q2 − y)²`.
//! - Actor update: `−mean min(Q1, Q2)(s, a)` with `a = μ(s, z)` plus clipped noise; the clamp to
//!   `[-1, 1]` passes the gradient straight through, as URLB's `_clamp` does.
//! - Then the target critic moves toward the critic by Polyak averaging with `critic_target_tau`.
//!
//! Actions are in `[-1, 1]` on the network side; [`Ddpg::act`] scales them by the environment's
//! action bound, and [`Ddpg::update`] divides the stored (environment) actions by it. The reward
//! of a batch is computed by the caller (the intrinsic reward, or the task's `n`-step return),
//! as URLB does at update time: an intrinsic reward of `(s_t, a_t, s_{t+n})` then replaces the
//! whole `n`-step return, as URLB's agents replace `extr_reward`.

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
    /// `n` of the `n`-step TD target; at least 1. Default 1, for the toy's short episodes
    /// (URLB `nstep`: 3, the `paper` presets').
    pub nstep: usize,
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
            nstep: 1,
        }
    }
}

impl DdpgConfig {
    /// Checks every value against its documented range; the error names the key under `prefix`.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        let key = |k: &str| format!("{prefix}.{k}");
        if self.hidden_dim == 0 {
            return Err(Error::config(
                key("hidden_dim"),
                "must be at least 1, got 0",
            ));
        }
        if self.nstep == 0 {
            return Err(Error::config(key("nstep"), "must be at least 1, got 0"));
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
    /// `Q` of each head from its output `h: (n, q_dim)`: the value itself, or `⟨z, ψ⟩` with the
    /// rows' skill vectors for successor features.
    fn q_of(h: MatRef<'_, f32>, skill: MatRef<'_, f32>, sf: bool, i: usize) -> f32 {
        if sf {
            (0..h.ncols()).map(|j| h[(i, j)] * skill[(i, j)]).sum()
        } else {
            h[(i, 0)]
        }
    }

    /// `min(Q1, Q2)` without a tape into `out` (n), for the TD target.
    fn min_q_inference(
        &self,
        store: &ParamStore<f32>,
        x: MatRef<'_, f32>,
        skill: MatRef<'_, f32>,
        sf: bool,
        ws: &mut Workspace,
        out: &mut [f32],
    ) {
        self.trunk.forward_inference(store, x, ws);
        let q1 = self
            .q1
            .forward_inference(store, ws.trunk.as_ref(), &mut ws.mlp);
        for (i, o) in out.iter_mut().enumerate() {
            *o = Self::q_of(q1, skill, sf, i);
        }
        let q2 = self
            .q2
            .forward_inference(store, ws.trunk.as_ref(), &mut ws.mlp);
        for (i, o) in out.iter_mut().enumerate() {
            *o = o.min(Self::q_of(q2, skill, sf, i));
        }
    }

    /// `(Q1, Q2)` on the tape, each `(n, 1)`; `skill` is the rows' skill vectors for successor
    /// features.
    fn forward(
        &self,
        tape: &mut Tape<f32>,
        store: &ParamStore<f32>,
        x: Var,
        skill: Option<Var>,
    ) -> (Var, Var) {
        let h = self.trunk.forward(tape, store, x);
        let q1 = self.q1.forward(tape, store, h);
        let q2 = self.q2.forward(tape, store, h);
        match skill {
            None => (q1, q2),
            Some(w) => {
                let p1 = tape.mul(q1, w);
                let p2 = tape.mul(q2, w);
                (tape.row_sum(p1), tape.row_sum(p2))
            }
        }
    }
}

/// A skill-conditioned DDPG agent (see the [module docs](self)).
#[derive(Debug)]
pub struct Ddpg {
    config: DdpgConfig,
    state_dim: usize,
    action_dim: usize,
    skill_dim: usize,
    successor_features: bool,
    action_scale: f32,
    /// The action bound in `f64`, for acting: `a · bound` stays within the environment's
    /// bounds exactly, which `f32` rounding of a bound like 0.1 would not.
    action_bound: f64,
    actor: Actor,
    actor_store: ParamStore<f32>,
    actor_opt: Adam<f32>,
    critic: Critic,
    critic_store: ParamStore<f32>,
    critic_target: ParamStore<f32>,
    critic_opt: Adam<f32>,
    tape: Tape<f32>,
    actor_tape: Tape<f32>,
    /// The actor step's critic pass, on a tape of its own: its graph differs from the critic
    /// step's, and a tape keeps its buffers only while its graph keeps its shape.
    q_tape: Tape<f32>,
    ws: Workspace,
    /// `[s, z]` of the batch, then of `s'`: (n, state_dim + skill_dim).
    x_actor: Mat<f32>,
    /// `[s, z, a]`: (n, state_dim + skill_dim + action_dim).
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
    /// A one-hot skill matrix for [`policy_log_probs`](Self::policy_log_probs).
    one_hot: Mat<f32>,
}

impl Ddpg {
    /// A fresh agent for states of `state_dim`, actions of `action_dim` in
    /// `[-action_scale, action_scale]`, and skill vectors of `skill_dim` features (appended to
    /// the state; 0 for an agent without skills); with `successor_features` the critic's heads
    /// give `skill_dim` values and `Q = ⟨z, ψ⟩` (APS). Weights are drawn with `rng`.
    pub fn new(
        config: DdpgConfig,
        state_dim: usize,
        action_dim: usize,
        skill_dim: usize,
        successor_features: bool,
        action_scale: f64,
        rng: &mut Rng,
    ) -> Self {
        let h = config.hidden_dim;
        let q_dim = if successor_features { skill_dim } else { 1 };
        let head = |dims: &[usize], out: Activation| MlpConfig {
            activation: Activation::Relu,
            output_activation: out,
            init: Init::Orthogonal { gain: 1.0 },
            ..MlpConfig::new(dims)
        };
        let mut actor_store = ParamStore::new();
        let actor = Actor {
            trunk: Trunk::new(&mut actor_store, "trunk", state_dim + skill_dim, h, rng),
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
                state_dim + skill_dim + action_dim,
                h,
                rng,
            ),
            q1: Mlp::new(
                &mut critic_store,
                "Q1",
                &head(&[h, h, q_dim], Activation::Identity),
                rng,
            ),
            q2: Mlp::new(
                &mut critic_store,
                "Q2",
                &head(&[h, h, q_dim], Activation::Identity),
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
            skill_dim,
            successor_features: successor_features && skill_dim > 0,
            action_scale: action_scale as f32,
            action_bound: action_scale,
            actor,
            actor_store,
            critic,
            critic_store,
            tape: Tape::new(),
            actor_tape: Tape::new(),
            q_tape: Tape::new(),
            ws: Workspace::default(),
            x_actor: Mat::new(),
            x_critic: Mat::new(),
            actions: Mat::new(),
            noise: Vec::new(),
            target: Mat::new(),
            min_q: Vec::new(),
            x_act: Mat::zeros(1, state_dim + skill_dim),
            act_noise: vec![0.0; action_dim],
            one_hot: Mat::new(),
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
        self.q_tape.set_exec(exec);
        self.ws.mlp.set_exec(exec);
        self.actor_opt.set_exec(exec);
        self.critic_opt.set_exec(exec);
    }

    /// Width of the skill vectors it is conditioned on.
    pub fn skill_dim(&self) -> usize {
        self.skill_dim
    }

    /// The agent's learned state by name (`actor.*`, `critic.*`, `critic_target.*` and the
    /// two Adams), for checkpoints and for the model file a finetuning run loads.
    pub fn snapshot(&self) -> midl_core::snapshot::Snapshot {
        let mut snap = midl_core::snapshot::Snapshot::new();
        snap.put_store("actor", &self.actor_store);
        snap.put_adam("actor_opt", &self.actor_opt, &self.actor_store);
        snap.put_store("critic", &self.critic_store);
        snap.put_store("critic_target", &self.critic_target);
        snap.put_adam("critic_opt", &self.critic_opt, &self.critic_store);
        snap
    }

    /// Restores what [`snapshot`](Self::snapshot) gave, taking its entries out of `snap`.
    ///
    /// # Errors
    /// Naming the first entry that is missing or misshapen.
    pub fn restore(
        &mut self,
        snap: &mut midl_core::snapshot::Snapshot,
    ) -> std::result::Result<(), midl_core::snapshot::SnapshotError> {
        snap.take_store("actor", &mut self.actor_store)?;
        snap.take_adam("actor_opt", &mut self.actor_opt, &self.actor_store)?;
        snap.take_store("critic", &mut self.critic_store)?;
        snap.take_store("critic_target", &mut self.critic_target)?;
        snap.take_adam("critic_opt", &mut self.critic_opt, &self.critic_store)
    }

    /// URLB's `DDPGAgent.init_from` with `init_critic`: the actor's weights and the critic's
    /// trunk (`critic.trunk.*`) from a pretrained agent's [`snapshot`](Self::snapshot); the
    /// critic's heads, the target critic and both optimisers stay as this agent drew them.
    ///
    /// # Errors
    /// Naming the first tensor that is missing or misshapen (an agent of other sizes).
    pub fn init_from(
        &mut self,
        pretrained: &midl_core::snapshot::Snapshot,
    ) -> std::result::Result<(), midl_core::snapshot::SnapshotError> {
        let mut snap = pretrained.clone();
        snap.take_store("actor", &mut self.actor_store)?;
        let trunk: Vec<_> = self
            .critic_store
            .ids()
            .filter(|&id| self.critic_store.name(id).starts_with("trunk."))
            .collect();
        for id in trunk {
            let v = self.critic_store.value(id);
            let name = format!("critic.{}", self.critic_store.name(id));
            let m = snap.take(&name, (v.nrows(), v.ncols()))?;
            *self.critic_store.value_mut(id) = m;
        }
        Ok(())
    }

    /// The action for state `s` and skill vector `skill`, in environment units: the actor's
    /// mean plus Gaussian noise of std `stddev` when `explore`, clamped to `[-1, 1]`, times the
    /// action bound.
    ///
    /// s: (state_dim), skill: (skill_dim), out: (action_dim).
    #[track_caller]
    pub fn act(&mut self, s: &[f64], skill: &[f32], explore: bool, rng: &mut Rng, out: &mut [f64]) {
        assert_eq!(
            (s.len(), skill.len(), out.len()),
            (self.state_dim, self.skill_dim, self.action_dim),
            "Ddpg::act: lengths"
        );
        for (j, &v) in s.iter().enumerate() {
            self.x_act[(0, j)] = v as f32;
        }
        for (k, &v) in skill.iter().enumerate() {
            self.x_act[(0, self.state_dim + k)] = v;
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
            *o = a * self.action_bound;
        }
    }

    /// `log π(a_i|s_i, z)` of each row of `batch` (its `s` and stored action `a`) under each
    /// index skill `z` in `skills` (one-hot of `skill_dim`), into `out: (n, skills.len())`:
    /// the Gaussian of std `stddev` about the actor's mean, `−Σ_j (a_j/bound − μ_j)²/(2σ²) −
    /// A·log(σ√(2π))` (the exploration noise before its clamp, as URLB's
    /// `TruncatedNormal.log_prob` ignores it too). EUCLID's Eq. 16 reads these.
    ///
    /// # Panics
    /// For a skill outside `0..skill_dim` or `stddev = 0`.
    #[track_caller]
    pub fn policy_log_probs(&mut self, batch: &Batch, skills: &[usize], out: &mut Mat<f32>) {
        let (n, da) = (batch.len(), self.action_dim);
        assert!(
            skills.iter().all(|&z| z < self.skill_dim),
            "Ddpg::policy_log_probs: skills {skills:?} of {}",
            self.skill_dim
        );
        let sigma = self.config.stddev;
        assert!(
            sigma > 0.0,
            "Ddpg::policy_log_probs: stddev 0 has no density"
        );
        out.resize_with(n, skills.len(), |_, _| 0.0);
        let c = da as f64 * (sigma * (2.0 * std::f64::consts::PI).sqrt()).ln();
        let inv = 1.0 / f64::from(self.action_scale);
        for (col, &z) in skills.iter().enumerate() {
            self.one_hot.resize_with(n, self.skill_dim, |_, _| 0.0);
            for k in 0..self.skill_dim {
                self.one_hot
                    .col_as_slice_mut(k)
                    .fill(if k == z { 1.0 } else { 0.0 });
            }
            fill_inputs(
                &mut self.x_actor,
                batch.s.as_ref(),
                self.one_hot.as_ref(),
                None,
                1.0,
            );
            self.actor.trunk.forward_inference(
                &self.actor_store,
                self.x_actor.as_ref(),
                &mut self.ws,
            );
            let mu = self.actor.policy.forward_inference(
                &self.actor_store,
                self.ws.trunk.as_ref(),
                &mut self.ws.mlp,
            );
            for i in 0..n {
                let sq: f64 = (0..da)
                    .map(|j| (f64::from(batch.a[(i, j)]) * inv - f64::from(mu[(i, j)])).powi(2))
                    .sum();
                out[(i, col)] = (-sq / (2.0 * sigma * sigma) - c) as f32;
            }
        }
    }

    /// One critic step, one actor step and the target update on `batch` (its skill vectors
    /// `batch.skill` condition both) with the `reward` and the discount `d` of each row (`γ^n`,
    /// or 0 past a terminal state); `rng` draws the target and actor noise.
    ///
    /// reward, discount: (n).
    #[track_caller]
    pub fn update(
        &mut self,
        batch: &Batch,
        reward: &[f32],
        discount: &[f32],
        rng: &mut Rng,
    ) -> Result<DdpgStats> {
        let n = batch.len();
        assert_eq!(
            (reward.len(), discount.len()),
            (n, n),
            "Ddpg::update: one reward and discount per row"
        );
        assert_eq!(
            batch.skill_dim(),
            self.skill_dim,
            "Ddpg::update: the batch's skill vectors have the wrong width"
        );
        let da = self.action_dim;
        let clip = self.config.stddev_clip as f32;
        let std = self.config.stddev as f32;
        let sf = self.successor_features;
        let skill = batch.skill.as_ref();

        // TD target from s': a' = μ(s', z) + clipped noise, then the target critic's min.
        fill_inputs(&mut self.x_actor, batch.s_next.as_ref(), skill, None, 1.0);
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
            skill,
            Some(self.actions.as_ref()),
            1.0,
        );
        self.min_q.resize(n, 0.0);
        self.critic.min_q_inference(
            &self.critic_target,
            self.x_critic.as_ref(),
            skill,
            sf,
            &mut self.ws,
            &mut self.min_q,
        );
        self.target.resize_with(n, 1, |_, _| 0.0);
        let mut target_sum = 0.0f64;
        for i in 0..n {
            let y = reward[i] + discount[i] * self.min_q[i];
            self.target[(i, 0)] = y;
            target_sum += f64::from(y);
        }

        // Critic step on (s, z, a) with the stored actions rescaled to [-1, 1].
        fill_inputs(
            &mut self.x_critic,
            batch.s.as_ref(),
            skill,
            Some(batch.a.as_ref()),
            1.0 / self.action_scale,
        );
        self.tape.clear();
        let x = self.tape.constant(self.x_critic.as_ref());
        let y = self.tape.constant(self.target.as_ref());
        let w = sf.then(|| self.tape.constant(skill));
        let (q1, q2) = self
            .critic
            .forward(&mut self.tape, &self.critic_store, x, w);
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
        fill_inputs(&mut self.x_actor, batch.s.as_ref(), skill, None, 1.0);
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
        self.q_tape.clear();
        let sz = self.q_tape.constant(self.x_actor.as_ref());
        let a = self.q_tape.input(self.actions.as_ref());
        let x = self.q_tape.concat_cols(&[sz, a]);
        let w = sf.then(|| self.q_tape.constant(skill));
        let (q1, q2) = self
            .critic
            .forward(&mut self.q_tape, &self.critic_store, x, w);
        let q = self.q_tape.min(q1, q2);
        let q = self.q_tape.mean(q);
        let actor_loss = self.q_tape.neg(q);
        let actor_loss_value = self.q_tape.scalar(actor_loss);
        if !actor_loss_value.is_finite() {
            return Err(Error::NonFinite { what: "actor loss" });
        }
        self.q_tape.backward(actor_loss);
        let grad_a = self
            .q_tape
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

/// Writes `[s, z, a·scale]` (or `[s, z]` without `a`) into `x`, resizing it.
fn fill_inputs(
    x: &mut Mat<f32>,
    s: MatRef<'_, f32>,
    z: MatRef<'_, f32>,
    a: Option<MatRef<'_, f32>>,
    scale: f32,
) {
    let (n, ds, nz) = (s.nrows(), s.ncols(), z.ncols());
    let da = a.map_or(0, |a| a.ncols());
    x.resize_with(n, ds + nz + da, |_, _| 0.0);
    for j in 0..ds {
        for i in 0..n {
            x[(i, j)] = s[(i, j)];
        }
    }
    for k in 0..nz {
        for i in 0..n {
            x[(i, ds + k)] = z[(i, k)];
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
