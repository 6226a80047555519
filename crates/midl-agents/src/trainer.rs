//! [`Trainer`]: the one training loop of midl, for every domain, backbone and method, stepped
//! one agent step at a time. Pretraining (Algorithm 1) and finetuning (Algorithm 2, and the
//! Oracle) are its two [`Phase`]s.
//!
//! # Pretraining (Algorithm 1)
//!
//! Each episode draws the acting skill uniformly from the method's skills (and again every
//! `pretrain.skill_every` agent steps); the first `pretrain.seed_steps` environment steps act
//! uniformly at random. Then every agent step:
//!
//! - **acting** (line 5): a skill `z ∈ Z` acts by the skill-conditioned DDPG policy `π(a|s,
//!   z)` of URLB on raw observations; the exploration skill `z'` acts by the backbone's own
//!   policy `π(z_t, std)` with TD-MPC's std schedule where it has one (TOLD), else by the DDPG
//!   policy with `z'`'s one-hot (the state-space ensemble);
//! - **the backbone** (lines 6–7): every `pretrain.update_every` agent steps,
//!   `pretrain.updates` updates on windows from the replay. Members and gate learn by the
//!   matching; a backbone with a policy (TOLD) also fits its reward head, Q functions and
//!   policy to `z'`'s intrinsic reward, the method's reward of each window transition for
//!   `z'` (Disagreement for MIDL and UMP), so that its policy is `π(·|z')`;
//! - **the skill policies** (line 8): every `pretrain.agent_update_every` agent steps, one
//!   DDPG step on single transitions rewarded by the method's intrinsic reward (Eq. 8 for
//!   MIDL) under the backbone's scores; each row's skill is relabelled as
//!   `pretrain.relabel_skills` says.
//!
//! # Finetuning (Algorithm 2) and the Oracle
//!
//! The backbone (a pretrained one with fresh task heads, or for the Oracle a fresh one-member
//! TOLD) runs TD-MPC on the task reward: after the seed steps every action is a plan of the
//! configured planner over the backbone (TOLD's latent rollout through the gated mixture),
//! guided by its policy `π(·|z')`, and every `finetune.update_every` agent steps
//! `finetune.updates` updates of model and policy on the task reward (lines 4–6). A run ends
//! with `finetune.eval_episodes` episodes planned without exploration noise.
//!
//! # Model-free methods (URLB's agents on `backbone = "none"`)
//!
//! With no world model ([`midl_models::NoModel`]) the DDPG agent is the learner in both phases,
//! as URLB's `pretrain.py` and `finetune.py` run it. The agent acts with the method's skill
//! vector (the reward's [`SkillSpace`]: drawn from its prior at each episode start and every
//! `every` agent steps; none for ICM, RND, APT and Disagreement), which the replay keeps with
//! each step. Every `pretrain.agent_update_every` agent steps one DDPG step on `agent.nstep`-step
//! transitions whose return is replaced by the intrinsic reward of `(s_t, a_t, s_{t+n})`, after
//! the reward's own representation took its step on the same batch. Finetuning copies the
//! pretrained actor and critic trunk into a fresh agent (URLB's `init_from`), acts uniformly at
//! random for `finetune.seed_steps`, then takes DDPG steps on the task's `n`-step return; the
//! skill is the method's finetuning skill ([`FinetuneSkill`]: DIAYN keeps drawing, CIC holds
//! `0.5·1`, APS regresses its task vector from the task reward, SMM tries each skill for an
//! episode and keeps the best). Evaluation acts with the actor's mean.
//!
//! All randomness comes from the run's seed through named streams ([`Streams::NAMES`]), so a
//! run is a function of its config, reproducible bit for bit. The config's `threads` become one
//! [`Exec`] that the loop hands to everything that computes: the backbone, the DDPG agent and
//! the intrinsic reward. Neither the thread count nor the CPU's instruction set changes the
//! bits, and two runs in one process never change each other.

use std::time::Instant;

use midl_core::rng::{below, uniform, unit_f64, Rng, Seeds};
use midl_core::{Exec, Mat};
use midl_envs::Env;
use midl_models::{
    Backbone, Batch, FinetuneSkill, IntrinsicReward, NoModel, SequenceBatch, SkillPrior,
    SkillSpace, StateBackbone, Told, TransitionScores, UpdateStats,
};
use midl_plan::{Mode, Planner};

use crate::config::{BackboneKind, RunConfig};
use crate::ddpg::{Ddpg, DdpgStats};
use crate::evaluate::{self, EvalContext, Evaluation};
use crate::methods::Method;
use crate::replay::Replay;
use crate::{Error, Result};

/// Which algorithm a [`Trainer`] runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Algorithm 1 on the domain's reward-free task.
    Pretrain,
    /// Algorithm 2 (or the Oracle) on a task reward.
    Finetune,
}

impl Phase {
    /// `pretrain` or `finetune`.
    pub fn name(self) -> &'static str {
        match self {
            Phase::Pretrain => "pretrain",
            Phase::Finetune => "finetune",
        }
    }

    /// The phase called `name`.
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "pretrain" => Some(Phase::Pretrain),
            "finetune" => Some(Phase::Finetune),
            _ => None,
        }
    }
}

/// The settings of one phase, read from its table of the config.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct PhaseSettings {
    pub steps: usize,
    pub seed_steps: usize,
    pub batch_size: usize,
    pub replay_capacity: usize,
    pub update_every: usize,
    pub updates: usize,
    pub checkpoint_every: usize,
    pub agent_batch_size: usize,
    pub agent_update_every: usize,
}

impl PhaseSettings {
    pub(crate) fn of(config: &RunConfig, phase: Phase) -> Self {
        match phase {
            Phase::Pretrain => {
                let p = &config.pretrain;
                Self {
                    steps: p.steps,
                    seed_steps: p.seed_steps,
                    batch_size: p.batch_size,
                    replay_capacity: p.replay_capacity,
                    update_every: p.update_every,
                    updates: p.updates,
                    checkpoint_every: p.checkpoint_every,
                    agent_batch_size: p.agent_batch_size,
                    agent_update_every: p.agent_update_every,
                }
            }
            Phase::Finetune => {
                let f = &config.finetune;
                Self {
                    steps: f.steps,
                    seed_steps: f.seed_steps,
                    batch_size: f.batch_size,
                    replay_capacity: f.replay_capacity,
                    update_every: f.update_every,
                    updates: f.updates,
                    checkpoint_every: f.checkpoint_every,
                    agent_batch_size: f.agent_batch_size,
                    agent_update_every: f.agent_update_every,
                }
            }
        }
    }
}

/// One row of `metrics.csv`, written at the end of each training episode. Quantities a run
/// does not have (a loss before the first update, the skill policies' losses when finetuning)
/// are NaN and written as empty cells.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// Environment steps done at the end of the episode.
    pub step: usize,
    /// Episodes done, this one included.
    pub episode: usize,
    /// The skill drawn at the episode's start (`z' = |Z|`); `None` when finetuning.
    pub skill: Option<usize>,
    /// Σ of the task reward over the episode (0 on the reward-free task).
    pub episode_return: f64,
    /// Σ of the method's intrinsic reward over the episode's transitions, each for the skill
    /// that acted, under the models at the episode's end (pretraining; NaN when finetuning).
    pub intrinsic_return: f64,
    /// The last backbone update's statistics.
    pub update: UpdateStats,
    /// The skill policies' last critic loss.
    pub critic_loss: f64,
    /// The skill policies' last actor loss.
    pub actor_loss: f64,
    /// The mean intrinsic reward of the skill policies' last batch.
    pub skill_reward: f64,
    /// The domain evaluation's columns ([`crate::evaluate`]), in its order.
    pub extra: Vec<f64>,
}

impl Row {
    /// The columns every run writes, in [`to_csv`](Self::to_csv)'s order; the domain
    /// evaluation's columns follow.
    pub const COLUMNS: [&'static str; 13] = [
        "step",
        "episode",
        "skill",
        "episode_return",
        "intrinsic_return",
        "member_loss",
        "gate_loss",
        "log_likelihood",
        "reward_loss",
        "value_loss",
        "pi_loss",
        "critic_loss",
        "actor_loss",
    ];

    /// The CSV header with the evaluation's `extra` columns.
    pub fn header(extra: &[&str]) -> String {
        let mut cols: Vec<&str> = Self::COLUMNS.to_vec();
        cols.push("skill_reward");
        cols.extend(extra);
        cols.join(",")
    }

    /// The row as CSV (no newline); NaN as an empty field.
    pub fn to_csv(&self) -> String {
        let f = |v: f64| {
            if v.is_finite() {
                format!("{v}")
            } else {
                String::new()
            }
        };
        let u = &self.update;
        let mut fields = vec![
            self.step.to_string(),
            self.episode.to_string(),
            self.skill.map_or_else(String::new, |z| z.to_string()),
            f(self.episode_return),
            f(self.intrinsic_return),
            f(u.member_loss),
            f(u.gate_loss),
            f(u.log_likelihood),
            f(u.reward_loss),
            f(u.value_loss),
            f(u.pi_loss),
            f(self.critic_loss),
            f(self.actor_loss),
            f(self.skill_reward),
        ];
        fields.extend(self.extra.iter().map(|&v| f(v)));
        fields.join(",")
    }
}

/// The named random streams of a run, each forked from the run's seed.
#[derive(Debug)]
pub(crate) struct Streams {
    pub env: Rng,
    pub act: Rng,
    pub skill: Rng,
    pub replay: Rng,
    pub update: Rng,
    pub plan: Rng,
    pub relabel: Rng,
    pub agent: Rng,
    pub eval: Rng,
    pub reward: Rng,
}

impl Streams {
    /// The streams' names, in [`all_mut`](Self::all_mut)'s order.
    pub const NAMES: [&'static str; 10] = [
        "env", "act", "skill", "replay", "update", "plan", "relabel", "agent", "eval", "reward",
    ];

    /// Every stream, in [`NAMES`](Self::NAMES)' order.
    pub fn all_mut(&mut self) -> [&mut Rng; 10] {
        [
            &mut self.env,
            &mut self.act,
            &mut self.skill,
            &mut self.replay,
            &mut self.update,
            &mut self.plan,
            &mut self.relabel,
            &mut self.agent,
            &mut self.eval,
            &mut self.reward,
        ]
    }

    fn new(seeds: &Seeds) -> Self {
        let f = |name| seeds.fork(name, 0);
        Streams {
            env: f("env"),
            act: f("act"),
            skill: f("skill"),
            replay: f("replay"),
            update: f("update"),
            plan: f("plan"),
            relabel: f("relabel"),
            agent: f("agent"),
            eval: f("eval"),
            reward: f("reward"),
        }
    }
}

/// What the last updates reported, kept for the metrics rows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Last {
    pub update: UpdateStats,
    pub agent: Option<DdpgStats>,
    pub skill_reward: f64,
}

impl Default for Last {
    fn default() -> Self {
        Self {
            update: UpdateStats::NAN,
            agent: None,
            skill_reward: f64::NAN,
        }
    }
}

/// The transitions of the current episode, for its intrinsic return.
#[derive(Debug)]
pub(crate) struct EpisodeLog {
    pub batch: Batch,
    pub len: usize,
}

impl EpisodeLog {
    fn new(obs_dim: usize, action_dim: usize, skill_dim: usize) -> Self {
        Self {
            batch: Batch::with_skill_dim(0, obs_dim, action_dim, skill_dim),
            len: 0,
        }
    }

    fn push(&mut self, z: usize, meta: &[f32], s: &[f64], a: &[f64], s_next: &[f64]) {
        if self.len == self.batch.len() {
            let (n, ds, da, dk) = (
                self.len,
                self.batch.state_dim(),
                self.batch.action_dim(),
                self.batch.skill_dim(),
            );
            let mut bigger = Batch::with_skill_dim((2 * n).max(64), ds, da, dk);
            bigger
                .skill
                .as_mut()
                .subrows_mut(0, n)
                .copy_from(self.batch.skill.as_ref());
            bigger
                .s
                .as_mut()
                .subrows_mut(0, n)
                .copy_from(self.batch.s.as_ref());
            bigger
                .a
                .as_mut()
                .subrows_mut(0, n)
                .copy_from(self.batch.a.as_ref());
            bigger
                .s_next
                .as_mut()
                .subrows_mut(0, n)
                .copy_from(self.batch.s_next.as_ref());
            bigger.z[..n].copy_from_slice(&self.batch.z[..n]);
            self.batch = bigger;
        }
        let i = self.len;
        for (j, (&sj, &nj)) in s.iter().zip(s_next).enumerate() {
            self.batch.s[(i, j)] = sj as f32;
            self.batch.s_next[(i, j)] = nj as f32;
        }
        for (j, &aj) in a.iter().enumerate() {
            self.batch.a[(i, j)] = aj as f32;
        }
        for (j, &m) in meta.iter().enumerate() {
            self.batch.skill[(i, j)] = m;
        }
        self.batch.z[i] = z;
        self.len += 1;
    }
}

/// Builds the backbone `config` asks for, with `members` members (one for a method that learns
/// one dense model, [`Method::dense`]), for observations of `obs_dim` and actions of
/// `action_dim` features, drawn from `seeds`: the one place the config's `backbone` becomes an
/// implementation.
///
/// # Errors
/// A setting the backbone refuses, naming its key.
pub fn build_backbone(
    config: &RunConfig,
    method: &Method,
    members: usize,
    obs_dim: usize,
    action_dim: usize,
    seeds: &Seeds,
) -> Result<Box<dyn Backbone>> {
    let matching = config.matching_for(method);
    let members = if method.dense { 1 } else { members };
    let ensemble = midl_models::EnsembleConfig {
        num_members: members,
        ..config.ensemble.clone()
    };
    Ok(match config.backbone {
        BackboneKind::None => Box::new(NoModel::new(obs_dim, action_dim)),
        BackboneKind::State => Box::new(
            StateBackbone::new(
                &ensemble,
                matching,
                &config.matching_settings,
                obs_dim,
                action_dim,
                seeds,
            )
            .map_err(crate::error::models_key)?,
        ),
        BackboneKind::Told => Box::new(
            Told::new(
                &config.told,
                &ensemble,
                matching,
                &config.matching_settings,
                obs_dim,
                action_dim,
                seeds,
            )
            .map_err(crate::error::models_key)?,
        ),
    })
}

/// The parts of an agent step, for the config keys likely at fault when one fails
/// ([`Trainer::likely_keys`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Part {
    /// Choosing the action: the planner, or the skill policy.
    Act,
    /// The environment's step or reset.
    Environment,
    /// The backbone's updates (and the intrinsic rewards of the windows they relabel).
    Backbone,
    /// The DDPG agent's update (and the reward's own step and rewards before it).
    Agent,
    /// The intrinsic return of the episode that ended.
    Reward,
    /// APS's regression of its task vector.
    Regression,
}

/// Pretraining or finetuning, stepped by the caller ([`step`](Self::step) until
/// [`is_done`](Self::is_done)). See the [module docs](self).
#[derive(Debug)]
pub struct Trainer {
    pub(crate) phase: Phase,
    pub(crate) config: RunConfig,
    /// How the backbone, the agent and the reward compute (the config's `threads`).
    exec: Exec,
    pub(crate) method: &'static Method,
    pub(crate) settings: PhaseSettings,
    pub(crate) env: Box<dyn Env>,
    pub(crate) backbone: Box<dyn Backbone>,
    /// The DDPG agent: the skill policies `π(a|s, z)` of pretraining, and a model-free
    /// method's learner in both phases.
    pub(crate) agent: Option<Ddpg>,
    /// The method's intrinsic reward (pretraining; and finetuning a model-free method, for its
    /// skills).
    pub(crate) reward: Option<Box<dyn IntrinsicReward>>,
    /// The reward's skill vectors, for a method whose skills are vectors.
    pub(crate) space: Option<SkillSpace>,
    pub(crate) planner: Option<Box<dyn Planner + Send>>,
    pub(crate) replay: Replay,
    pub(crate) rng: Streams,
    pub(crate) evaluation: Option<Box<dyn Evaluation>>,
    /// The skills an episode can draw (`z' = |Z|`).
    pub(crate) skills: Vec<usize>,
    /// The skills that act by the skill policies (what relabelling draws from).
    pub(crate) policy_skills: Vec<usize>,
    /// Environment steps between two new skills of `Z` (EUCLID's new policy heads, H.5);
    /// `None` when every skill acts from the start.
    introduce_every: Option<usize>,
    action_low: Vec<f64>,
    action_high: Vec<f64>,
    // The agent's state.
    pub(crate) obs: Vec<f64>,
    next_obs: Vec<f64>,
    action: Vec<f64>,
    action32: Vec<f32>,
    latent: Mat<f32>,
    latent_vec: Vec<f32>,
    obs_row: Mat<f32>,
    action_row: Mat<f32>,
    pub(crate) skill: usize,
    pub(crate) episode_skill: usize,
    /// The skill vector of the current step, for a method whose skills are vectors (what the
    /// replay keeps with the step); empty otherwise.
    pub(crate) skill_vec: Vec<f32>,
    /// What the agent's input appends to the state: the skill vector, or the one-hot of the
    /// skill index (`skill_dim` of the agent), or nothing.
    cond: Vec<f32>,
    /// Finetuning by [`FinetuneSkill::BestEpisode`]: each one-hot skill's return of the episode
    /// it was tried in.
    pub(crate) skill_returns: Vec<Option<f64>>,
    pub(crate) episode_agent_steps: usize,
    pub(crate) env_steps: usize,
    pub(crate) agent_steps: u64,
    pub(crate) episodes: usize,
    episode_return: f64,
    pub(crate) last: Last,
    // Update buffers.
    seq: SequenceBatch,
    seq_scores: TransitionScores,
    seq_batch: Batch,
    seq_rewards: Vec<f32>,
    pub(crate) transitions: Batch,
    /// Each row's discount `γ^n` (0 past a terminal state) of the agent's latest batch.
    pub(crate) discounts: Vec<f32>,
    /// Each row's `n`-step task return of the agent's latest batch.
    task_rewards: Vec<f32>,
    scores: TransitionScores,
    rewards: Vec<f32>,
    /// APS's regression batch.
    regression: Batch,
    regression_rewards: Vec<f32>,
    regression_discounts: Vec<f32>,
    pub(crate) episode_log: EpisodeLog,
    episode_rewards: Vec<f32>,
    pub(crate) rows: Vec<Row>,
    started: Instant,
    /// Seconds of the run before a resume.
    pub(crate) prior_seconds: f64,
    /// The environment step of the last checkpoint (0 before the first).
    pub(crate) checkpointed_at: usize,
    /// The kinds of CPU the run has computed on, oldest first ([`crate::cpu`]).
    pub(crate) cpus: Vec<crate::cpu::CpuKind>,
}

impl Trainer {
    /// Builds the loop of `phase` on `backbone` (already holding any pretrained weights, with
    /// fresh task heads for finetuning) and resets the environment. A model-free method's
    /// finetuning run then loads its pretrained agent and reward with
    /// [`load_pretrained`](Self::load_pretrained).
    ///
    /// # Errors
    /// A config error naming the key (a method that does not run in this phase or on this
    /// backbone, a replay too small for two episodes, an environment whose actions the
    /// backbone cannot plan).
    pub fn new(config: &RunConfig, phase: Phase, mut backbone: Box<dyn Backbone>) -> Result<Self> {
        config.validate()?;
        if let (Phase::Finetune, Some(lr)) = (phase, config.finetune.lr) {
            backbone.set_learning_rate(lr);
        }
        if phase == Phase::Finetune {
            backbone
                .set_plan_top_k(config.finetune.plan_top_k)
                .map_err(crate::error::models_key)?;
        }
        let method = config.method_row()?;
        let settings = PhaseSettings::of(config, phase);
        let k = backbone.num_members();
        let has_policy = backbone.has_policy();
        let model_free = k == 0;
        let env = crate::env::make(&config.env, phase, has_policy || model_free)?;
        let spec = env.spec().clone();
        let (obs_dim, action_dim) = (spec.observation.dim(), spec.action.dim());
        assert_eq!(
            (
                backbone.obs_dim(),
                midl_plan::Rollout::action_dim(backbone.as_ref())
            ),
            (obs_dim, action_dim),
            "Trainer: the backbone was built for another environment"
        );
        let symmetric = spec
            .action
            .low
            .iter()
            .zip(&spec.action.high)
            .all(|(l, h)| *l == -*h && *h > 0.0);
        if !symmetric {
            return Err(Error::config(
                "env.domain",
                format!("{}'s action bounds are not symmetric about 0", spec.name),
            ));
        }
        let unit = spec.action.high.iter().all(|&h| h == 1.0);
        let seeds = Seeds::new(config.seed);
        let build_reward = |kind: midl_models::RewardConfig| {
            kind.build(
                &config.reward_settings,
                obs_dim,
                action_dim,
                k,
                &seeds.child("reward"),
            )
            .map_err(crate::error::models_key)
        };
        let build_agent = |skill_dim: usize, sf: bool| {
            Ddpg::new(
                config.agent.clone(),
                obs_dim,
                action_dim,
                skill_dim,
                sf,
                spec.action.high[0],
                &mut seeds.fork("agent_init", 0),
            )
        };
        let (skills, agent, reward, planner) = match phase {
            Phase::Pretrain => {
                let Some(reward_kind) = method.reward else {
                    return Err(Error::config(
                        "method",
                        format!(
                            "`{}` does not pretrain ({}); finetune it with `midl finetune`",
                            method.name, method.summary
                        ),
                    ));
                };
                if matches!(
                    method.skills,
                    crate::methods::Skills::ZAndExplore | crate::methods::Skills::Z
                ) && k < 2
                {
                    return Err(Error::config(
                        "ensemble.num_members",
                        format!("{} needs at least two members, one per skill", method.name),
                    ));
                }
                let skills = method.skills.list(k);
                let reward = build_reward(reward_kind)?;
                let by_policy = skills.iter().any(|&z| z < k || !has_policy);
                let agent = by_policy.then(|| {
                    let (dim, sf) = match reward.skills() {
                        Some(space) => (space.dim(), space.successor_features),
                        None if model_free => (0, false),
                        None => (if has_policy { k } else { k + 1 }, false),
                    };
                    build_agent(dim, sf)
                });
                (skills, agent, Some(reward), None)
            }
            Phase::Finetune if model_free => {
                let Some(reward_kind) = method.reward else {
                    return Err(Error::config(
                        "method",
                        format!(
                            "`{}` has no reward to pretrain a model-free agent",
                            method.name
                        ),
                    ));
                };
                let reward = build_reward(reward_kind)?;
                let (dim, sf) = reward
                    .skills()
                    .map_or((0, false), |s| (s.dim(), s.successor_features));
                (vec![k], Some(build_agent(dim, sf)), Some(reward), None)
            }
            Phase::Finetune => {
                if !has_policy {
                    return Err(Error::config(
                        "backbone",
                        format!(
                            "finetuning plans with the backbone's reward and value heads, which `{}` has not; finetune with backbone = \"told\"",
                            backbone.name()
                        ),
                    ));
                }
                if !unit {
                    return Err(Error::config(
                        "env.domain",
                        format!(
                            "{}'s actions are not in [-1, 1], which the planner samples",
                            spec.name
                        ),
                    ));
                }
                let planner = config
                    .planner
                    .build(midl_plan::Rollout::state_dim(backbone.as_ref()), action_dim)?;
                (vec![k], None, None, Some(planner))
            }
        };
        let space = reward.as_ref().and_then(|r| r.skills());
        let meta_dim = space.map_or(0, |s| s.dim());
        let skill_dim = agent.as_ref().map_or(0, Ddpg::skill_dim);
        let policy_skills: Vec<usize> = skills
            .iter()
            .copied()
            .filter(|&z| agent.is_some() && (z < k || !has_policy))
            .collect();
        let introduce_every = match (phase, reward.as_ref().and_then(|r| r.new_skill_every())) {
            (Phase::Pretrain, Some(share)) => {
                Some(((share * settings.steps as f64) as usize).max(1))
            }
            _ => None,
        };
        let per_skill = settings.replay_capacity / skills.len();
        let episode_steps = crate::env::episode_agent_steps(&config.env, phase)?;
        let table = match phase {
            Phase::Pretrain => "pretrain",
            Phase::Finetune => "finetune",
        };
        if per_skill < 2 * episode_steps {
            return Err(Error::config(
                format!("{table}.replay_capacity"),
                format!(
                    "{} agent steps shared by {} skill(s) give each {per_skill}, fewer than two episodes ({} agent steps)",
                    settings.replay_capacity,
                    skills.len(),
                    2 * episode_steps
                ),
            ));
        }
        let agent_steps = settings.steps / crate::env::action_repeat(&config.env)?;
        for (key, batch, used) in [
            (
                "batch_size",
                settings.batch_size,
                config.backbone != crate::config::BackboneKind::None,
            ),
            (
                "agent_batch_size",
                settings.agent_batch_size,
                agent.is_some(),
            ),
        ] {
            if used && batch > agent_steps {
                return Err(Error::config(
                    format!("{table}.{key}"),
                    format!(
                        "{batch} is more transitions than the run's {agent_steps} agent steps collect, so no update would ever run"
                    ),
                ));
            }
        }
        let h = backbone.horizon();
        if episode_steps <= h {
            return Err(Error::config(
                "env.episode_length",
                format!(
                    "an episode of {episode_steps} agent steps must be longer than the backbone's horizon {h}"
                ),
            ));
        }
        if agent.is_some() && config.agent.nstep >= episode_steps {
            return Err(Error::config(
                "agent.nstep",
                format!(
                    "{}-step returns need episodes longer than {episode_steps} agent steps",
                    config.agent.nstep
                ),
            ));
        }
        let nb = settings.agent_batch_size;
        let evaluation = evaluate::for_domain(config)?;
        let latent_dim = midl_plan::Rollout::state_dim(backbone.as_ref());
        let regression_rows = match space.map(|s| s.finetune) {
            Some(FinetuneSkill::Regress { samples, .. }) if phase == Phase::Finetune => samples,
            _ => 0,
        };
        let num_one_hot = match space.map(|s| s.prior) {
            Some(SkillPrior::OneHot(n)) if phase == Phase::Finetune => n,
            _ => 0,
        };
        let mut trainer = Trainer {
            phase,
            config: config.clone(),
            exec: Exec::SEQ,
            method,
            settings,
            env,
            backbone,
            agent,
            reward,
            space,
            planner,
            replay: Replay::new(
                &skills,
                k + 1,
                settings.replay_capacity,
                obs_dim,
                action_dim,
                meta_dim,
            ),
            rng: Streams::new(&seeds),
            evaluation,
            skills,
            policy_skills,
            introduce_every,
            action_low: spec.action.low.clone(),
            action_high: spec.action.high.clone(),
            obs: vec![0.0; obs_dim],
            next_obs: vec![0.0; obs_dim],
            action: vec![0.0; action_dim],
            action32: vec![0.0; action_dim],
            latent: Mat::zeros(1, latent_dim),
            latent_vec: vec![0.0; latent_dim],
            obs_row: Mat::zeros(1, obs_dim),
            action_row: Mat::zeros(1, action_dim),
            skill: k,
            episode_skill: k,
            skill_vec: vec![0.0; meta_dim],
            cond: vec![0.0; skill_dim],
            skill_returns: vec![None; num_one_hot],
            episode_agent_steps: 0,
            env_steps: 0,
            agent_steps: 0,
            episodes: 0,
            episode_return: 0.0,
            last: Last::default(),
            seq: SequenceBatch::zeros(h, settings.batch_size, obs_dim, action_dim),
            seq_scores: TransitionScores::new(),
            seq_batch: Batch::with_skill_dim(h * settings.batch_size, obs_dim, action_dim, 0),
            seq_rewards: vec![0.0; h * settings.batch_size],
            transitions: Batch::with_skill_dim(nb, obs_dim, action_dim, skill_dim),
            discounts: vec![0.0; nb],
            task_rewards: vec![0.0; nb],
            scores: TransitionScores::new(),
            rewards: vec![0.0; nb],
            regression: Batch::with_skill_dim(regression_rows, obs_dim, action_dim, meta_dim),
            regression_rewards: vec![0.0; regression_rows],
            regression_discounts: vec![0.0; regression_rows],
            episode_log: EpisodeLog::new(obs_dim, action_dim, meta_dim),
            episode_rewards: Vec::new(),
            rows: Vec::new(),
            started: Instant::now(),
            prior_seconds: 0.0,
            checkpointed_at: 0,
            cpus: vec![crate::cpu::CpuKind::current()],
        };
        trainer.set_exec(Exec::new(config.threads));
        trainer.begin_episode()?;
        Ok(trainer)
    }

    /// Loads a model-free method's pretrained agent and reward from the pretraining folder
    /// `from` (`agent.safetensors`, `reward.safetensors`): the actor and the critic's trunk
    /// into this run's fresh agent (URLB's `init_from`), and the reward's whole learned state
    /// (its representation, for APS's regression). Nothing for a run with a world model.
    ///
    /// # Errors
    /// An unreadable file, or one of an agent of other sizes.
    pub fn load_pretrained(&mut self, from: &std::path::Path) -> Result<()> {
        if self.backbone.num_members() > 0 {
            return Ok(());
        }
        if let Some(agent) = &mut self.agent {
            let path = from.join(crate::run::AGENT_FILE);
            let snap = crate::run::read_snapshot(&path)?;
            agent.init_from(&snap).map_err(|e| Error::Checkpoint {
                path: path.clone(),
                reason: e.0,
            })?;
        }
        if let Some(reward) = &mut self.reward {
            let path = from.join(crate::run::REWARD_FILE);
            if path.exists() {
                let mut snap = crate::run::read_snapshot(&path)?;
                reward.restore(&mut snap).map_err(|e| Error::Checkpoint {
                    path: path.clone(),
                    reason: e.0,
                })?;
            }
        }
        // The skill of the first episode was drawn before the reward was loaded; a model-free
        // finetuning skill depends on nothing the reward learned before its first regression.
        Ok(())
    }

    /// Whether the run has done its environment steps (it stops at the end of the episode
    /// under way, so every row is a whole episode).
    pub fn is_done(&self) -> bool {
        self.env_steps >= self.settings.steps
    }

    /// Environment steps the run is to do.
    pub fn total_steps(&self) -> usize {
        self.settings.steps
    }

    /// Environment steps done.
    pub fn env_steps(&self) -> usize {
        self.env_steps
    }

    /// The rows written so far, one per finished episode.
    pub fn rows(&self) -> &[Row] {
        &self.rows
    }

    /// The backbone.
    pub fn backbone(&self) -> &dyn Backbone {
        self.backbone.as_ref()
    }

    /// Whether this run pretrains or finetunes.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The method's row.
    pub fn method(&self) -> &'static Method {
        self.method
    }

    /// The config the run was built from.
    pub fn config(&self) -> &RunConfig {
        &self.config
    }

    /// How the backbone, the agent and the reward compute: the config's `threads` on the
    /// widest instruction set of this CPU unless [`set_exec`](Self::set_exec) said otherwise.
    pub fn exec(&self) -> Exec {
        self.exec
    }

    /// Hands `exec` to the backbone, the agent and the reward, for every step from now on. The
    /// values do not depend on it: a run gives the same bits on any thread count and
    /// instruction set.
    pub fn set_exec(&mut self, exec: Exec) {
        self.exec = exec;
        self.backbone.set_exec(exec);
        if let Some(agent) = &mut self.agent {
            agent.set_exec(exec);
        }
        if let Some(reward) = &mut self.reward {
            reward.set_exec(exec);
        }
    }

    /// The replay.
    pub fn replay(&self) -> &Replay {
        &self.replay
    }

    /// The skills an episode can draw.
    pub fn skills(&self) -> &[usize] {
        &self.skills
    }

    /// The CSV header of this run's `metrics.csv`.
    pub fn header(&self) -> String {
        Row::header(self.evaluation.as_ref().map_or(&[], |e| e.columns()))
    }

    /// Seconds of training so far (those before a resume included).
    pub fn seconds(&self) -> f64 {
        self.prior_seconds + self.started.elapsed().as_secs_f64()
    }

    /// Whether a checkpoint is due now: checkpoints are on, an episode just ended (and the
    /// next one began), and `checkpoint_every` steps passed since the last.
    pub(crate) fn checkpoint_due(&self) -> bool {
        let every = self.settings.checkpoint_every;
        every > 0 && !self.is_done() && self.env_steps - self.checkpointed_at >= every
    }

    /// How many skills of `Z` act now: every skill, or, for a method that introduces them one
    /// at a time (EUCLID, H.5), one more every `introduce_every` environment steps.
    pub(crate) fn introduced(&self) -> usize {
        let k = self.backbone.num_members();
        match self.introduce_every {
            Some(every) => (1 + self.env_steps / every).min(k),
            None => k,
        }
    }

    /// Whether skill `z` acts now.
    fn acts_now(&self, z: usize) -> bool {
        z >= self.backbone.num_members() || z < self.introduced()
    }

    fn draw_skill(&mut self) {
        let n = self.skills.iter().filter(|&&z| self.acts_now(z)).count();
        let pick = below(&mut self.rng.skill, n);
        self.skill = self
            .skills
            .iter()
            .copied()
            .filter(|&z| self.acts_now(z))
            .nth(pick)
            .expect("some skill acts");
        self.set_cond();
    }

    /// Sets the agent's input from the restored skill and skill vector (checkpoints).
    pub(crate) fn restore_cond(&mut self) {
        self.set_cond();
    }

    /// The agent's input for the current skill: its vector, or the one-hot of its index.
    fn set_cond(&mut self) {
        if self.space.is_some() {
            self.cond.copy_from_slice(&self.skill_vec);
        } else if !self.cond.is_empty() {
            let z = self.skill;
            for (i, c) in self.cond.iter_mut().enumerate() {
                *c = if i == z { 1.0 } else { 0.0 };
            }
        }
    }

    /// Draws the skill vector as the phase wants it (URLB's `init_meta`): from the prior when
    /// pretraining; when finetuning by the method's [`FinetuneSkill`]. `episode_start` says
    /// whether an episode begins (SMM's trials change skill only then).
    fn draw_skill_vector(&mut self, episode_start: bool) {
        let Some(space) = self.space else { return };
        match (self.phase, space.finetune) {
            (Phase::Pretrain, _) | (Phase::Finetune, FinetuneSkill::Prior) => {
                space.prior.draw(&mut self.rng.skill, &mut self.skill_vec);
            }
            (Phase::Finetune, FinetuneSkill::Constant(c)) => self.skill_vec.fill(c as f32),
            (Phase::Finetune, FinetuneSkill::Regress { after, .. }) => {
                // Drawn until the first regression; the regressed vector is kept after it.
                if self.agent_steps <= after as u64 {
                    space.prior.draw(&mut self.rng.skill, &mut self.skill_vec);
                }
            }
            (Phase::Finetune, FinetuneSkill::BestEpisode) => {
                if episode_start {
                    let untried: Vec<usize> = (0..self.skill_returns.len())
                        .filter(|&z| self.skill_returns[z].is_none())
                        .collect();
                    let z = if untried.is_empty() {
                        self.best_skill()
                    } else {
                        untried[below(&mut self.rng.skill, untried.len())]
                    };
                    self.skill_vec.fill(0.0);
                    self.skill_vec[z] = 1.0;
                }
            }
        }
        self.set_cond();
    }

    /// The one-hot skill with the best trial return (the first on a tie).
    fn best_skill(&self) -> usize {
        (0..self.skill_returns.len())
            .max_by(|&a, &b| {
                let (x, y) = (
                    self.skill_returns[a].unwrap_or(f64::NEG_INFINITY),
                    self.skill_returns[b].unwrap_or(f64::NEG_INFINITY),
                );
                x.total_cmp(&y).then(b.cmp(&a))
            })
            .unwrap_or(0)
    }

    /// The hot skill of a one-hot skill vector, for the metrics rows.
    fn hot_skill(&self) -> Option<usize> {
        match self.space.map(|s| s.prior) {
            Some(SkillPrior::OneHot(_)) => self.skill_vec.iter().position(|&x| x == 1.0),
            _ => None,
        }
    }

    pub(crate) fn begin_episode(&mut self) -> Result<()> {
        self.env.reset(&mut self.rng.env, &mut self.obs)?;
        self.draw_skill();
        self.draw_skill_vector(true);
        self.episode_skill = self.skill;
        self.episode_agent_steps = 0;
        if let Some(p) = &mut self.planner {
            p.reset();
        }
        self.episode_return = 0.0;
        self.episode_log.len = 0;
        Ok(())
    }

    fn encode_obs(&mut self, obs: &[f64]) {
        for (j, &x) in obs.iter().enumerate() {
            self.obs_row[(0, j)] = x as f32;
        }
        self.backbone
            .encode(self.obs_row.as_ref(), self.latent.as_mut());
    }

    /// Chooses the action of the current step into `self.action`.
    fn act(&mut self) -> Result<()> {
        if self.env_steps < self.settings.seed_steps {
            for ((a, &lo), &hi) in self
                .action
                .iter_mut()
                .zip(&self.action_low)
                .zip(&self.action_high)
            {
                *a = uniform(&mut self.rng.act, lo, hi);
            }
            return Ok(());
        }
        let k = self.backbone.num_members();
        let obs = std::mem::take(&mut self.obs);
        let acted = match self.phase {
            Phase::Pretrain if self.skill < k || !self.backbone.has_policy() => {
                let agent = self
                    .agent
                    .as_mut()
                    .expect("skills of Z act by the skill policies");
                agent.act(&obs, &self.cond, true, &mut self.rng.act, &mut self.action);
                Ok(())
            }
            Phase::Pretrain => {
                // z' acts by the backbone's policy with TD-MPC's exploration std.
                self.encode_obs(&obs);
                let std = self.config.schedules.std_at(self.agent_steps);
                self.backbone.act(
                    self.latent.as_ref(),
                    std,
                    self.action_row.as_mut(),
                    &mut self.rng.act,
                );
                for (j, dst) in self.action.iter_mut().enumerate() {
                    *dst = f64::from(self.action_row[(0, j)]);
                }
                Ok(())
            }
            Phase::Finetune if self.planner.is_none() => {
                let agent = self.agent.as_mut().expect("a model-free run has its agent");
                agent.act(&obs, &self.cond, true, &mut self.rng.act, &mut self.action);
                Ok(())
            }
            Phase::Finetune => self.plan(&obs, Mode::Train),
        };
        self.obs = obs;
        acted?;
        if self.action.iter().any(|a| !a.is_finite()) {
            return Err(Error::NonFinite { what: "action" });
        }
        Ok(())
    }

    /// Plans from `obs` with the planner over the backbone (TD-MPC's schedules at the current
    /// agent step) into `self.action`: in [`Mode::Train`] with exploration noise from the
    /// `plan` stream, in [`Mode::Eval`] without, from the `eval` stream.
    fn plan(&mut self, obs: &[f64], mode: Mode) -> Result<()> {
        self.encode_obs(obs);
        let planner = self.planner.as_mut().expect("finetuning plans");
        self.config
            .schedules
            .apply(planner.as_mut(), self.agent_steps)
            .map_err(|e| Error::config("schedules", e.to_string()))?;
        for (j, z) in self.latent_vec.iter_mut().enumerate() {
            *z = self.latent[(0, j)];
        }
        let rng = match mode {
            Mode::Train => &mut self.rng.plan,
            Mode::Eval => &mut self.rng.eval,
        };
        planner
            .plan(
                &self.latent_vec,
                self.backbone.as_mut(),
                rng,
                mode,
                &mut self.action32,
            )
            .map_err(|e| Error::config("planner", e.to_string()))?;
        for (dst, &a) in self.action.iter_mut().zip(&self.action32) {
            *dst = f64::from(a);
        }
        Ok(())
    }

    /// The method's reward for `z'` of every transition of the windows in `self.seq`, into
    /// its rewards: what a backbone with a policy learns `π(·|z')` from in pretraining. A
    /// reward that learns (UMP's Disagreement ensemble) takes its step on these transitions
    /// first when no skill policy gives it batches of its own.
    fn relabel_windows(&mut self) -> Result<()> {
        let (b, h) = (self.seq.batch_size(), self.backbone.horizon());
        let k = self.backbone.num_members();
        let obs = self.seq.obs.as_ref();
        self.backbone.score(
            obs.subrows(0, h * b),
            self.seq.actions.as_ref(),
            obs.subrows(b, h * b),
            &mut self.seq_scores,
        );
        self.seq_scores
            .policy_log_probs
            .resize_with(0, 0, |_, _| 0.0);
        self.seq_batch.s.copy_from(obs.subrows(0, h * b));
        self.seq_batch.a.copy_from(self.seq.actions.as_ref());
        self.seq_batch.s_next.copy_from(obs.subrows(b, h * b));
        self.seq_batch.z.fill(k);
        let reward = self.reward.as_mut().expect("pretraining has a reward");
        if self.agent.is_none() {
            reward.update(&self.seq_batch, &mut self.rng.reward)?;
        }
        reward.reward(&self.seq_scores, &self.seq_batch, &mut self.seq_rewards)?;
        self.seq.rewards.copy_from_slice(&self.seq_rewards);
        Ok(())
    }

    /// `settings.updates` backbone updates on windows from the replay.
    fn update_backbone(&mut self) -> Result<()> {
        for _ in 0..self.settings.updates {
            self.replay
                .sample_sequences(&mut self.rng.replay, &mut self.seq);
            if self.phase == Phase::Pretrain && self.backbone.has_policy() {
                self.relabel_windows()?;
            }
            let stats = self.backbone.update(&self.seq, &mut self.rng.update)?;
            if !stats.total.is_finite() {
                return Err(Error::NonFinite {
                    what: "backbone loss",
                });
            }
            self.last.update = stats;
        }
        Ok(())
    }

    /// Gives rows of `transitions` a skill drawn uniformly from the policy skills that act
    /// now: always for a row whose skill does not act by the skill policies, else with
    /// probability `pretrain.relabel_skills`.
    fn relabel_skills(&mut self) {
        let fraction = self.config.pretrain.relabel_skills;
        let k = self.backbone.num_members();
        let intro = self.introduced();
        let acting = |z: usize| z >= k || z < intro;
        let n = self.policy_skills.iter().filter(|&&z| acting(z)).count();
        for z in &mut self.transitions.z {
            let foreign = !self.policy_skills.contains(z) || !acting(*z);
            if foreign
                || fraction >= 1.0
                || (fraction > 0.0 && unit_f64(&mut self.rng.relabel) < fraction)
            {
                let pick = below(&mut self.rng.relabel, n);
                *z = self
                    .policy_skills
                    .iter()
                    .copied()
                    .filter(|&z| acting(z))
                    .nth(pick)
                    .expect("some policy skill acts");
            }
        }
    }

    /// One DDPG step on a batch of `agent.nstep`-step transitions: in pretraining on the
    /// method's intrinsic reward (Eq. 8 for MIDL) under the backbone's scores, after the
    /// reward's own step on the batch; when finetuning a model-free method on the task's
    /// return.
    fn update_agent(&mut self) -> Result<()> {
        let gamma = self.config.agent.discount as f32;
        self.replay.sample_transitions(
            &mut self.rng.replay,
            self.config.agent.nstep,
            gamma,
            &mut self.transitions,
            &mut self.task_rewards,
            &mut self.discounts,
        );
        if self.phase == Phase::Finetune {
            let agent = self.agent.as_mut().expect("a model-free run has its agent");
            self.last.skill_reward = self.task_rewards.iter().map(|&r| f64::from(r)).sum::<f64>()
                / self.task_rewards.len() as f64;
            self.last.agent = Some(agent.update(
                &self.transitions,
                &self.task_rewards,
                &self.discounts,
                &mut self.rng.agent,
            )?);
            return Ok(());
        }
        let reward = self.reward.as_mut().expect("pretraining has a reward");
        reward.update(&self.transitions, &mut self.rng.reward)?;
        if self.space.is_none() && self.backbone.num_members() > 0 {
            self.relabel_skills();
            // The skill policies read each row's skill as its one-hot.
            let t = &mut self.transitions;
            for c in 0..t.skill_dim() {
                for (i, &z) in t.z.iter().enumerate() {
                    t.skill[(i, c)] = if z == c { 1.0 } else { 0.0 };
                }
            }
        }
        self.backbone.score(
            self.transitions.s.as_ref(),
            self.transitions.a.as_ref(),
            self.transitions.s_next.as_ref(),
            &mut self.scores,
        );
        let intro = self.introduced();
        let agent = self
            .agent
            .as_mut()
            .expect("skills act by the skill policies");
        let reward = self.reward.as_mut().expect("pretraining has a reward");
        if reward.needs_policy_log_probs() {
            let heads: Vec<usize> = (0..intro).collect();
            agent.policy_log_probs(&self.transitions, &heads, &mut self.scores.policy_log_probs);
        } else {
            self.scores.policy_log_probs.resize_with(0, 0, |_, _| 0.0);
        }
        reward.reward(&self.scores, &self.transitions, &mut self.rewards)?;
        self.last.skill_reward =
            self.rewards.iter().map(|&r| f64::from(r)).sum::<f64>() / self.rewards.len() as f64;
        self.last.agent = Some(agent.update(
            &self.transitions,
            &self.rewards,
            &self.discounts,
            &mut self.rng.agent,
        )?);
        Ok(())
    }

    /// APS's regression of its task vector (URLB's `regress_meta`): `samples` transitions of
    /// the replay, their `n`-step task returns, the reward's least squares into the skill
    /// vector.
    fn regress_skill(&mut self) -> Result<()> {
        self.replay.sample_transitions(
            &mut self.rng.replay,
            self.config.agent.nstep,
            self.config.agent.discount as f32,
            &mut self.regression,
            &mut self.regression_rewards,
            &mut self.regression_discounts,
        );
        let reward = self
            .reward
            .as_mut()
            .expect("a model-free run has its reward");
        reward.task_skill(
            &self.regression,
            &self.regression_rewards,
            &mut self.skill_vec,
        )?;
        self.set_cond();
        Ok(())
    }

    /// Σ of the method's intrinsic reward over the episode's transitions (pretraining; NaN
    /// otherwise).
    fn intrinsic_return(&mut self) -> Result<f64> {
        let n = self.episode_log.len;
        if self.phase != Phase::Pretrain {
            return Ok(f64::NAN);
        }
        let heads: Vec<usize> = (0..self.introduced()).collect();
        let Some(reward) = self.reward.as_mut() else {
            return Ok(f64::NAN);
        };
        if n == 0 {
            return Ok(0.0);
        }
        let b = &self.episode_log.batch;
        let view = Batch {
            s: b.s.as_ref().subrows(0, n).to_owned(),
            a: b.a.as_ref().subrows(0, n).to_owned(),
            s_next: b.s_next.as_ref().subrows(0, n).to_owned(),
            z: b.z[..n].to_vec(),
            skill: b.skill.as_ref().subrows(0, n).to_owned(),
        };
        self.backbone.score(
            view.s.as_ref(),
            view.a.as_ref(),
            view.s_next.as_ref(),
            &mut self.seq_scores,
        );
        match self.agent.as_mut() {
            Some(agent) if reward.needs_policy_log_probs() => {
                agent.policy_log_probs(&view, &heads, &mut self.seq_scores.policy_log_probs);
            }
            _ => self
                .seq_scores
                .policy_log_probs
                .resize_with(0, 0, |_, _| 0.0),
        }
        self.episode_rewards.resize(n, 0.0);
        reward.reward_eval(&self.seq_scores, &view, &mut self.episode_rewards)?;
        Ok(self.episode_rewards.iter().map(|&r| f64::from(r)).sum())
    }

    /// One agent step: act, step the environment, store, update. Returns the row of an
    /// episode that ended with this step.
    ///
    /// # Errors
    /// A non-finite action, loss or reward, or an environment failure, with the step.
    pub fn step(&mut self) -> Result<Option<Row>> {
        let step = self.env_steps;
        if self.phase == Phase::Pretrain
            && self.episode_agent_steps > 0
            && self
                .episode_agent_steps
                .is_multiple_of(self.config.pretrain.skill_every)
        {
            self.draw_skill();
        }
        if let Some(space) = self.space {
            if space.every > 0
                && self.episode_agent_steps > 0
                && self.agent_steps.is_multiple_of(space.every as u64)
            {
                self.draw_skill_vector(false);
            }
            if let (Phase::Finetune, FinetuneSkill::Regress { after, every, .. }) =
                (self.phase, space.finetune)
            {
                if self.agent_steps > after as u64
                    && self.agent_steps.is_multiple_of(every as u64)
                    && !self.replay.is_empty()
                {
                    self.regress_skill()
                        .map_err(|e| self.at(step, Part::Regression, e))?;
                }
            }
        }
        self.act().map_err(|e| self.at(step, Part::Act, e))?;
        let outcome = self
            .env
            .step(&self.action, &mut self.next_obs)
            .map_err(|e| self.at(step, Part::Environment, e.into()))?;
        self.env_steps += self.env_repeat();
        self.agent_steps += 1;
        self.episode_agent_steps += 1;
        self.episode_return += outcome.reward;
        self.replay.push(
            self.episodes as u64,
            self.skill,
            &self.skill_vec,
            &self.obs,
            &self.action,
            outcome.reward,
            &self.next_obs,
            outcome.terminated,
        );
        if self.phase == Phase::Pretrain {
            self.episode_log.push(
                self.skill,
                &self.skill_vec,
                &self.obs,
                &self.action,
                &self.next_obs,
            );
        }
        let h = self.backbone.horizon();
        let due = self
            .agent_steps
            .is_multiple_of(self.settings.update_every as u64);
        if due
            && self.backbone.num_members() > 0
            && self.env_steps > self.settings.seed_steps
            && self.replay.can_sample(h, self.settings.batch_size)
        {
            self.update_backbone()
                .map_err(|e| self.at(step, Part::Backbone, e))?;
        }
        let agent_learns = match self.phase {
            Phase::Pretrain => self.agent.is_some(),
            Phase::Finetune => self.agent.is_some() && self.planner.is_none(),
        };
        if agent_learns
            && self.env_steps > self.settings.seed_steps
            && self.replay.len() >= self.settings.agent_batch_size
            && self.replay.can_sample(self.config.agent.nstep, 1)
            && self
                .agent_steps
                .is_multiple_of(self.settings.agent_update_every as u64)
        {
            self.update_agent()
                .map_err(|e| self.at(step, Part::Agent, e))?;
        }
        if !outcome.done() {
            std::mem::swap(&mut self.obs, &mut self.next_obs);
            return Ok(None);
        }
        self.episodes += 1;
        if let Some(z) = self.hot_skill() {
            if self.phase == Phase::Finetune
                && matches!(
                    self.space.map(|s| s.finetune),
                    Some(FinetuneSkill::BestEpisode)
                )
                && self.skill_returns[z].is_none()
            {
                self.skill_returns[z] = Some(self.episode_return);
            }
        }
        let intrinsic_return = self
            .intrinsic_return()
            .map_err(|e| self.at(step, Part::Reward, e))?;
        let winds = self.reward.as_ref().and_then(|r| r.learned_winds());
        let extra = match &mut self.evaluation {
            Some(e) => {
                let mut ctx = EvalContext {
                    backbone: self.backbone.as_mut(),
                    replay: &self.replay,
                    skills: &self.skills,
                    batch: self.last.agent.is_some().then_some(&self.transitions),
                    winds,
                };
                e.row(&mut ctx)
            }
            None => Vec::new(),
        };
        let agent = self.last.agent;
        let skill = match (self.phase, self.space) {
            (Phase::Pretrain, None) if self.backbone.num_members() > 0 => Some(self.episode_skill),
            _ => self.hot_skill(),
        };
        let row = Row {
            step: self.env_steps,
            episode: self.episodes,
            skill,
            episode_return: self.episode_return,
            intrinsic_return,
            update: self.last.update,
            critic_loss: agent.map_or(f64::NAN, |a| f64::from(a.critic_loss)),
            actor_loss: agent.map_or(f64::NAN, |a| f64::from(a.actor_loss)),
            skill_reward: self.last.skill_reward,
            extra,
        };
        self.rows.push(row.clone());
        if !self.is_done() {
            self.begin_episode()
                .map_err(|e| self.at(step, Part::Environment, e))?;
        }
        Ok(Some(row))
    }

    /// `e`, which stopped the part `part` of the agent step at environment step `step`, with
    /// that step and the config keys that govern the part.
    fn at(&self, step: usize, part: Part, e: Error) -> Error {
        Error::AtStep {
            step,
            likely: self.likely_keys(part),
            source: Box::new(e),
        }
    }

    /// The config keys that govern `part` of an agent step in this run, most likely at fault
    /// first when it fails (a value no longer finite comes most often from a learning rate
    /// too high for the networks it drives).
    pub(crate) fn likely_keys(&self, part: Part) -> Vec<String> {
        let config = &self.config;
        let pretrain = self.phase == Phase::Pretrain;
        // A reward that reads the members' log-likelihoods also scales with their `σ`.
        let reward: Vec<String> = self
            .method
            .reward
            .filter(|_| pretrain)
            .map(|r| {
                let own = format!("reward_settings.{}", crate::run::plain(&r));
                let sigma = (r.reads_members() && config.backbone != BackboneKind::None)
                    .then(|| "ensemble.sigma".to_owned());
                std::iter::once(own).chain(sigma).collect()
            })
            .unwrap_or_default();
        let backbone: &[&str] = match config.backbone {
            BackboneKind::State => &[
                "matching_settings.optim.member_lr",
                "matching_settings.optim.gate_lr",
            ],
            BackboneKind::Told if !pretrain && config.finetune.lr.is_some() => {
                &["finetune.lr", "told.grad_clip"]
            }
            BackboneKind::Told => &["told.lr", "told.grad_clip"],
            BackboneKind::None => &[],
        };
        // OT's Sinkhorn iterations (G.2) have settings of their own.
        let ot = (config.backbone != BackboneKind::None
            && config.matching_for(self.method) == midl_models::MatchingConfig::Ot)
            .then(|| "matching_settings.ot".to_owned());
        let backbone = backbone.iter().map(|k| (*k).to_owned()).chain(ot);
        let agent = || std::iter::once("agent.lr".to_owned());
        let keys: Vec<String> = match part {
            Part::Act if self.planner.is_some() => std::iter::once("planner".to_owned())
                .chain(backbone)
                .collect(),
            Part::Act => agent().collect(),
            Part::Environment => vec!["env".to_owned()],
            Part::Backbone => backbone.chain(reward).collect(),
            Part::Agent => agent().chain(reward).collect(),
            Part::Reward => reward,
            Part::Regression => vec!["reward_settings.aps".to_owned()],
        };
        keys
    }

    /// Environment steps per agent step.
    fn env_repeat(&self) -> usize {
        crate::env::action_repeat(&self.config.env).unwrap_or(1)
    }

    /// Runs `episodes` evaluation episodes without exploration noise on a fresh copy of the
    /// environment, and returns their returns: the planner in [`Mode::Eval`] (TD-MPC's
    /// `eval_mode`), or a model-free agent's actor mean with its finetuning skill (a fresh
    /// draw from the prior per episode where the skill is drawn, as URLB's `eval`). Nothing is
    /// stored or updated.
    ///
    /// # Errors
    /// An environment or planner failure.
    pub fn evaluate(&mut self, episodes: usize) -> Result<Vec<f64>> {
        let model_free = self.planner.is_none();
        let mut env = crate::env::make(&self.config.env, Phase::Finetune, true)?;
        let mut returns = Vec::with_capacity(episodes);
        let mut obs = vec![0.0; self.obs.len()];
        let mut next = vec![0.0; self.obs.len()];
        if model_free {
            if let Some(FinetuneSkill::BestEpisode) = self.space.map(|s| s.finetune) {
                let z = self.best_skill();
                self.skill_vec.fill(0.0);
                self.skill_vec[z] = 1.0;
                self.set_cond();
            }
        }
        for _ in 0..episodes {
            env.reset(&mut self.rng.eval, &mut obs)?;
            if let Some(p) = self.planner.as_mut() {
                p.reset();
            }
            if model_free {
                if let Some(space) = self.space {
                    if space.finetune == FinetuneSkill::Prior {
                        space.prior.draw(&mut self.rng.eval, &mut self.skill_vec);
                        self.set_cond();
                    }
                }
            }
            let mut ret = 0.0;
            loop {
                if model_free {
                    let agent = self.agent.as_mut().expect("a model-free run has its agent");
                    agent.act(
                        &obs,
                        &self.cond,
                        false,
                        &mut self.rng.eval,
                        &mut self.action,
                    );
                } else {
                    self.plan(&obs, Mode::Eval)?;
                }
                let outcome = env.step(&self.action, &mut next)?;
                ret += outcome.reward;
                std::mem::swap(&mut obs, &mut next);
                if outcome.done() {
                    break;
                }
            }
            returns.push(ret);
        }
        Ok(returns)
    }

    /// The note `result.json` carries when the run computed on more than one kind of CPU.
    pub fn cpu_note(&self) -> Option<String> {
        crate::cpu::note(&self.cpus)
    }

    /// The domain evaluation's fields for `result.json`, if the domain has one.
    pub fn evaluation_result(&mut self) -> serde_json::Map<String, serde_json::Value> {
        let winds = self.reward.as_ref().and_then(|r| r.learned_winds());
        match &mut self.evaluation {
            Some(e) => {
                let mut ctx = EvalContext {
                    backbone: self.backbone.as_mut(),
                    replay: &self.replay,
                    skills: &self.skills,
                    batch: self.last.agent.is_some().then_some(&self.transitions),
                    winds,
                };
                e.result(&mut ctx)
            }
            None => serde_json::Map::new(),
        }
    }

    /// The agent, if the run has one (for the model file of a pretraining run).
    pub fn agent(&self) -> Option<&Ddpg> {
        self.agent.as_ref()
    }

    /// The intrinsic reward, if the run has one (for its model file).
    pub fn reward(&self) -> Option<&dyn IntrinsicReward> {
        self.reward.as_deref()
    }
}
