//! [`LatentConfig`]: one TOML file for a run on the TD-MPC backbone, pretraining (Algorithm 1),
//! finetuning (Algorithm 2) or the Oracle, on a native control domain of midl-envs.

use midl_core::rng::Seeds;
use midl_envs::{CartpoleConfig, Env, PendulumConfig, PointMassConfig, ReacherConfig};
use midl_models::{EnsembleConfig, MatchingConfig, MatchingSettings, Told, ToldConfig};
use midl_plan::{LinearSchedule, MppiConfig, PlannerSchedules};
use serde::{Deserialize, Serialize};

use crate::ddpg::DdpgConfig;
use crate::{layered, Error, Result};

/// The native domains a latent run can use (midl-envs, pure Rust).
pub const DOMAINS: [&str; 4] = ["pendulum", "cartpole", "reacher", "point_mass"];

/// Which world-model backbone a config file is for: the key `backbone` that `midl pretrain`
/// reads first. `state` is the quadrant-wind toy's ([`crate::ExperimentConfig`], members on raw
/// states); `told` is TD-MPC's (this module).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Backbone {
    /// The state-space ensemble of the toy.
    #[default]
    State,
    /// TD-MPC's TOLD with the gated latent ensemble.
    Told,
}

/// The method of a latent run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LatentMethod {
    /// MIDL: skills `Z` with Eq. 8 (a skill-conditioned DDPG), `z'` with Disagreement (TOLD's
    /// own policy), members matched per skill.
    Midl,
    /// UMP (paper Section 4.2, D.3): TD-MPC pretrained with Disagreement alone, `z'` only.
    Ump,
    /// TD-MPC from scratch on the task reward, one dynamics member (finetuning only).
    Oracle,
}

impl LatentMethod {
    /// The name used in configs and result files.
    pub fn name(self) -> &'static str {
        match self {
            LatentMethod::Midl => "midl",
            LatentMethod::Ump => "ump",
            LatentMethod::Oracle => "oracle",
        }
    }
}

/// The environment of a latent run: a native domain, its task, and TD-MPC's action repeat.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LatentEnvConfig {
    /// One of [`DOMAINS`]. Default `cartpole`.
    pub domain: String,
    /// A task of the domain (`reward_free` for pretraining). Default `reward_free`.
    pub task: String,
    /// Environment steps per episode; at least 1. Default 1000 (URLB, dm_control).
    pub episode_length: usize,
    /// Each agent action is repeated this many environment steps, rewards summed; at least 1.
    /// Default 4 (TD-MPC's default, reference §1.5; TD-MPC uses 8 for cartpole).
    pub action_repeat: usize,
}

impl Default for LatentEnvConfig {
    fn default() -> Self {
        LatentEnvConfig {
            domain: "cartpole".into(),
            task: "reward_free".into(),
            episode_length: 1000,
            action_repeat: 4,
        }
    }
}

impl LatentEnvConfig {
    /// Builds the environment (time limit, then action repeat), or names the key at fault.
    pub fn make(&self) -> Result<Box<dyn Env>> {
        let bad = |e: midl_envs::Error| match e {
            midl_envs::Error::InvalidConfig { key, value, reason } => {
                Error::config(format!("env.{key}"), format!("{value} {reason}"))
            }
            other => Error::Env(other),
        };
        let (task, episode_length, action_repeat) =
            (self.task.clone(), self.episode_length, self.action_repeat);
        // Every native domain's config has these three keys and defaults for the rest.
        macro_rules! native {
            ($config:ident) => {
                Box::new(
                    $config {
                        task,
                        episode_length,
                        action_repeat,
                        ..Default::default()
                    }
                    .make()
                    .map_err(bad)?,
                )
            };
        }
        Ok(match self.domain.as_str() {
            "pendulum" => native!(PendulumConfig),
            "cartpole" => native!(CartpoleConfig),
            "reacher" => native!(ReacherConfig),
            "point_mass" => native!(PointMassConfig),
            other => {
                return Err(Error::config(
                    "env.domain",
                    format!("`{other}` is not one of {}", DOMAINS.join(", ")),
                ))
            }
        })
    }
}

/// Replay and updates, shared by every phase.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LatentTrainConfig {
    /// Environment steps of uniformly random actions before the first update; TD-MPC: 5000
    /// (reference §1.5). Default 1000, for the short runs of a laptop.
    pub seed_steps: usize,
    /// Sequences per TOLD update; at least 1. TD-MPC: 512. Default 128.
    pub batch_size: usize,
    /// Agent steps (transitions) the replay holds; at least `horizon + 1`. Default 100 000,
    /// more than a small run collects (TD-MPC keeps every transition).
    pub replay_capacity: usize,
    /// TOLD updates per agent step after the seed steps; TD-MPC: 1. Default 1.
    pub updates_per_step: usize,
    /// Evaluation episodes at the end of a finetuning run (the planner without exploration
    /// noise, TD-MPC's `eval_mode`); at least 1. Default 3.
    pub eval_episodes: usize,
}

impl Default for LatentTrainConfig {
    fn default() -> Self {
        LatentTrainConfig {
            seed_steps: 1000,
            batch_size: 128,
            replay_capacity: 100_000,
            updates_per_step: 1,
            eval_episodes: 3,
        }
    }
}

/// The pretraining phase (Algorithm 1) on TOLD.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LatentPretrainConfig {
    /// `β` of Eq. 8's exploration term; finite and non-negative. Default 1 (the paper gives
    /// none; midl-models' default).
    pub beta: f64,
    /// The skill policies `π(a|s, z)`, `z ∈ Z`: URLB's DDPG on raw observations with the
    /// skill's one-hot appended. Default hidden 256, lr 1e-4 (URLB), γ 0.99.
    pub agent: DdpgConfig,
    /// One DDPG step every this many agent steps; at least 1. Default 2 (URLB's
    /// `update_every_steps`).
    pub agent_update_every: usize,
    /// Transitions per DDPG step; at least 1. Default 256.
    pub agent_batch_size: usize,
    /// Each DDPG row's reward is Eq. 8 for a uniformly drawn skill of `Z` (its one-hot
    /// replaced), as on the toy, instead of the collecting skill's. Default true.
    pub relabel_skills: bool,
}

impl Default for LatentPretrainConfig {
    fn default() -> Self {
        LatentPretrainConfig {
            beta: 1.0,
            agent: DdpgConfig {
                hidden_dim: 256,
                lr: 1e-4,
                discount: 0.99,
                ..DdpgConfig::default()
            },
            agent_update_every: 2,
            agent_batch_size: 256,
            relabel_skills: true,
        }
    }
}

/// A run on the TD-MPC backbone. Every key is optional; an unknown key is an error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LatentConfig {
    /// Must be `told` here (see [`Backbone`]).
    pub backbone: Backbone,
    /// `midl` or `ump` for pretraining; `oracle` only for finetuning from scratch (a
    /// finetuning run from a pretrained folder takes the method of that run). Default `midl`.
    pub method: LatentMethod,
    /// The run's seed; every stream is forked from it by name. Default 0.
    pub seed: u64,
    /// Environment steps of the run (action repeats included); at least 1. Default 20 000.
    pub steps: usize,
    /// A checkpoint (everything `--resume` needs) at the end of the first episode at least this
    /// many environment steps after the previous one; 0 for none. Default 0.
    pub checkpoint_every: usize,
    /// Threads for midl-core's matrix products; at least 1. Default 1 (reproducible bit for
    /// bit).
    pub threads: usize,
    /// The environment. Default cartpole, reward-free, action repeat 4.
    pub env: LatentEnvConfig,
    /// TOLD's own settings. Default [`ToldConfig::small`].
    pub told: ToldConfig,
    /// TOLD's latent ensemble: members, `σ`, gate (the state backbone's keys). Default
    /// [`EnsembleConfig::default`], the small preset's (4 members, gate `[32]`).
    pub ensemble: EnsembleConfig,
    /// The matching of the latent members. Default `skill` (MIDL's F.2; UMP and the Oracle:
    /// see [`LatentConfig::resolve_method`]).
    pub matching: MatchingConfig,
    /// The matching variants' settings (see [`MatchingSettings`]).
    pub matching_settings: MatchingSettings,
    /// MPPI for finetuning. Default TD-MPC's with 256 samples, 4 iterations, 32 elites, to
    /// keep a plan call to a few milliseconds at the small sizes.
    pub plan: MppiConfig,
    /// TD-MPC's horizon and std schedules, over agent steps. Default TD-MPC's shapes
    /// compressed to 5000 agent steps.
    pub schedules: PlannerSchedules,
    /// Replay and updates.
    pub train: LatentTrainConfig,
    /// Pretraining (Algorithm 1).
    pub pretrain: LatentPretrainConfig,
}

impl Default for LatentConfig {
    fn default() -> Self {
        LatentConfig {
            backbone: Backbone::Told,
            method: LatentMethod::Midl,
            seed: 0,
            steps: 20_000,
            checkpoint_every: 0,
            threads: 1,
            env: LatentEnvConfig::default(),
            told: ToldConfig::small(),
            ensemble: EnsembleConfig::default(),
            matching: MatchingConfig::Skill,
            matching_settings: MatchingSettings::default(),
            plan: MppiConfig {
                iterations: 4,
                num_samples: 256,
                num_elites: 32,
                mixture_coef: 0.05,
                ..MppiConfig::tdmpc()
            },
            schedules: PlannerSchedules {
                horizon: LinearSchedule {
                    init: 1.0,
                    final_value: 5.0,
                    duration: 5000,
                },
                std: LinearSchedule {
                    init: 0.5,
                    final_value: 0.05,
                    duration: 5000,
                },
            },
            train: LatentTrainConfig::default(),
            pretrain: LatentPretrainConfig::default(),
        }
    }
}

impl LatentConfig {
    /// Reads a config from TOML `text` with `overrides` applied, and validates it.
    ///
    /// # Errors
    /// As [`crate::ExperimentConfig::load`], each naming the key at fault.
    pub fn load(text: &str, overrides: &[String]) -> Result<Self> {
        let config: LatentConfig = layered::resolve(text, overrides)?;
        config.validate()?;
        Ok(config)
    }

    /// The fully resolved config as TOML, every key included.
    pub fn to_toml(&self) -> String {
        layered::to_toml(self)
    }

    /// Checks every value against its documented range; the error names the key.
    pub fn validate(&self) -> Result<()> {
        if self.backbone != Backbone::Told {
            return Err(Error::config(
                "backbone",
                "a latent run's config must say `backbone = \"told\"`",
            ));
        }
        let positive = |key: &str, v: usize| {
            if v == 0 {
                Err(Error::config(key, "must be at least 1"))
            } else {
                Ok(())
            }
        };
        positive("steps", self.steps)?;
        positive("threads", self.threads)?;
        positive("env.episode_length", self.env.episode_length)?;
        positive("env.action_repeat", self.env.action_repeat)?;
        positive("train.batch_size", self.train.batch_size)?;
        positive("train.updates_per_step", self.train.updates_per_step)?;
        positive("train.eval_episodes", self.train.eval_episodes)?;
        positive(
            "pretrain.agent_update_every",
            self.pretrain.agent_update_every,
        )?;
        positive("pretrain.agent_batch_size", self.pretrain.agent_batch_size)?;
        if self.train.replay_capacity <= self.told.horizon {
            return Err(Error::config(
                "train.replay_capacity",
                format!(
                    "{} must exceed told.horizon = {}",
                    self.train.replay_capacity, self.told.horizon
                ),
            ));
        }
        let episode_steps = self.env.episode_length.div_ceil(self.env.action_repeat);
        if episode_steps <= self.told.horizon {
            return Err(Error::config(
                "env.episode_length",
                format!(
                    "an episode of {episode_steps} agent steps must be longer than told.horizon = {}",
                    self.told.horizon
                ),
            ));
        }
        if self.train.replay_capacity < 2 * episode_steps {
            return Err(Error::config(
                "train.replay_capacity",
                format!(
                    "{} must hold at least two episodes ({} agent steps)",
                    self.train.replay_capacity,
                    2 * episode_steps
                ),
            ));
        }
        if !(self.pretrain.beta.is_finite() && self.pretrain.beta >= 0.0) {
            return Err(Error::config(
                "pretrain.beta",
                format!("{} must be finite and non-negative", self.pretrain.beta),
            ));
        }
        self.pretrain.agent.validate("pretrain.agent")?;
        self.told.validate()?;
        self.plan
            .validate()
            .map_err(|e| Error::config("plan", e.to_string()))?;
        self.schedules
            .validate()
            .map_err(|e| Error::config("schedules", e.to_string()))?;
        if !DOMAINS.contains(&self.env.domain.as_str()) {
            return Err(Error::config(
                "env.domain",
                format!("`{}` is not one of {}", self.env.domain, DOMAINS.join(", ")),
            ));
        }
        self.env.make()?;
        Ok(())
    }

    /// Sets the latent ensemble of a method: MIDL's as configured; UMP's with `em` matching
    /// (it has no skills to assign data by, so each member follows the data it explains,
    /// Eq. 29–31); the Oracle's with one member (plain TD-MPC).
    pub fn resolve_method(&mut self, method: LatentMethod) {
        match method {
            LatentMethod::Midl => {}
            LatentMethod::Ump => self.matching = MatchingConfig::Em,
            LatentMethod::Oracle => self.ensemble.num_members = 1,
        }
    }

    /// The TOLD of this config (after [`resolve_method`](Self::resolve_method)) for
    /// observations of `obs_dim` and actions of `action_dim` features, drawn from `seeds`.
    ///
    /// # Errors
    /// A setting out of range, naming its key.
    pub fn build_told(&self, obs_dim: usize, action_dim: usize, seeds: &Seeds) -> Result<Told> {
        Ok(Told::new(
            &self.told,
            &self.ensemble,
            self.matching,
            &self.matching_settings,
            obs_dim,
            action_dim,
            seeds,
        )?)
    }
}
