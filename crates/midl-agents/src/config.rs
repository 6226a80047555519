//! [`RunConfig`]: one TOML schema for every run, whatever the domain, backbone, method or
//! phase. `midl pretrain` and `midl finetune` read the same file; each phase reads its own
//! table (`[pretrain]`, `[finetune]`) and the shared ones.
//!
//! [`RunConfig::load`] reads a file's text with `--set key=value` overrides (see
//! [`crate::layered`], which also applies a file's `[presets.NAME]` table chosen by `preset =
//! "NAME"`) and validates every value, so a bad config is refused before anything is written.
//!
//! ```
//! use midl_agents::RunConfig;
//!
//! let text = "method = \"midl\"\n[env]\ndomain = \"cartpole\"\n[pretrain]\nsteps = 2000\n";
//! let config = RunConfig::load(text, &["env.task=swingup".to_string()])?;
//! assert_eq!((config.method.as_str(), config.pretrain.steps), ("midl", 2000));
//! assert_eq!(config.env.task.as_deref(), Some("swingup"));
//!
//! // Unknown keys and bad values name the key.
//! let err = RunConfig::load("[pretrain]\nstep = 5\n", &[]).unwrap_err();
//! assert_eq!(err.to_string(), "unknown config key `pretrain.step`; the closest valid key is `pretrain.steps`");
//! let err = RunConfig::load("", &["pretrain.batch_size=0".to_string()]).unwrap_err();
//! assert_eq!(err.key(), Some("pretrain.batch_size"));
//! # Ok::<(), midl_agents::Error>(())
//! ```

use midl_models::{EnsembleConfig, MatchingConfig, MatchingSettings, RewardSettings, ToldConfig};
use midl_plan::{CemConfig, LinearSchedule, MppiConfig, PlannerSchedules};
use serde::{Deserialize, Serialize};

use crate::ddpg::DdpgConfig;
use crate::layered::{self, Schema};
use crate::trainer::Phase;
use crate::{methods, Error, Result};

/// Which world model a run trains: the state-space ensemble (members on raw states; the toy's),
/// TD-MPC's TOLD (members on latents, with a policy and task heads to plan with), or none (the
/// model-free methods, URLB's agents). The one place this name becomes an implementation is
/// [`crate::trainer::build_backbone`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum BackboneKind {
    /// [`midl_models::StateBackbone`].
    State,
    /// [`midl_models::Told`]. The default.
    #[default]
    Told,
    /// [`midl_models::NoModel`]: no world model; the DDPG agent learns alone (the model-free
    /// methods).
    None,
}

impl BackboneKind {
    /// The config name.
    pub fn name(self) -> &'static str {
        match self {
            BackboneKind::State => "state",
            BackboneKind::Told => "told",
            BackboneKind::None => "none",
        }
    }
}

/// The environment: a domain of midl-envs' registry and its settings. Keys other than these
/// four are the domain's own options (the toy's `winds`, `action_bound`, ...), checked by the
/// domain's config, which names them as `env.KEY`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct EnvConfig {
    /// A domain of `midl envs list`. Default `cartpole`.
    pub domain: String,
    /// The downstream task a finetuning run learns; pretraining always runs the domain's
    /// reward-free task. Default the domain's first task.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub task: Option<String>,
    /// Each agent action is repeated this many environment steps, rewards summed; at least
    /// 1. Default the domain's (paper H.5: 2 on DeepMind Control, 4 on quadruped).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub action_repeat: Option<usize>,
    /// Environment steps per episode; at least 1. Default the domain's (1000 on DeepMind
    /// Control).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub episode_length: Option<usize>,
    /// The domain's own options.
    #[serde(flatten)]
    pub options: toml::Table,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            domain: "cartpole".into(),
            task: None,
            action_repeat: None,
            episode_length: None,
            options: toml::Table::new(),
        }
    }
}

/// The planner of finetuning (Algorithm 2): `kind = "mppi"` (TD-MPC's, the default) or
/// `"cem"`, with that planner's settings in the same table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum PlannerConfig {
    /// [`midl_plan::Mppi`].
    Mppi(MppiConfig),
    /// [`midl_plan::Cem`].
    Cem(CemConfig),
}

impl Default for PlannerConfig {
    /// TD-MPC's MPPI with 256 samples, 4 iterations and 32 elites, so that a plan call at the
    /// small sizes takes a few milliseconds on two cores (TD-MPC: 512, 6, 64).
    fn default() -> Self {
        PlannerConfig::Mppi(MppiConfig {
            iterations: 4,
            num_samples: 256,
            num_elites: 32,
            ..MppiConfig::tdmpc()
        })
    }
}

impl PlannerConfig {
    /// The configured horizon (what sizes the planner's buffers).
    pub fn horizon(&self) -> usize {
        match self {
            PlannerConfig::Mppi(c) => c.horizon,
            PlannerConfig::Cem(c) => c.horizon,
        }
    }

    /// The planner for rollout states of `state_dim` and actions of `action_dim` features:
    /// the one place the config's `kind` becomes an implementation.
    ///
    /// # Errors
    /// A setting out of range, naming the key under `planner.`.
    pub fn build(
        &self,
        state_dim: usize,
        action_dim: usize,
    ) -> Result<Box<dyn midl_plan::Planner + Send>> {
        let key = plan_key("planner");
        Ok(match self {
            PlannerConfig::Mppi(c) => {
                Box::new(midl_plan::Mppi::new(c.clone(), state_dim, action_dim).map_err(key)?)
            }
            PlannerConfig::Cem(c) => {
                Box::new(midl_plan::Cem::new(c.clone(), state_dim, action_dim).map_err(key)?)
            }
        })
    }
}

/// Pretraining (Algorithm 1): the reward-free phase.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PretrainConfig {
    /// Environment steps (action repeats included); at least 1. Default 20 000.
    pub steps: usize,
    /// Environment steps of uniformly random actions at the start. Default 1000 (paper
    /// Table 9: 0; TD-MPC 5000; a few episodes let short runs start their updates on varied
    /// data).
    pub seed_steps: usize,
    /// Windows of `H + 1` observations per backbone update (single transitions on the state
    /// backbone); at least 1. Updates start once the replay can fill one. Default 128.
    pub batch_size: usize,
    /// Agent steps the replay holds in all, shared evenly by the skills that act (Algorithm
    /// 1's `D = [D_1, ..., D_|Z|]`, one ring per skill); each skill's share must hold two of
    /// its episodes. Default 100 000.
    pub replay_capacity: usize,
    /// Agent steps between two backbone updates; at least 1. Default 1 (TD-MPC).
    pub update_every: usize,
    /// Backbone updates each time; at least 1. Default 1 (TD-MPC).
    pub updates: usize,
    /// Agent steps between two draws of the acting skill, uniform over the method's skills; a
    /// skill is also drawn at every episode start. At least 1. Default 1000, one draw per
    /// default episode (Algorithm 1 draws `z`, then rolls out `π^z`; URLB's DIAYN redraws
    /// every 50 steps).
    pub skill_every: usize,
    /// Agent steps between two updates of the skill policies (URLB's DDPG); at least 1.
    /// Default 2 (URLB's `update_every_steps`).
    pub agent_update_every: usize,
    /// Transitions per update of the skill policies; at least 1. Default 256 (URLB:
    /// `batch_size` 1024).
    pub agent_batch_size: usize,
    /// Share of each skill-policy batch whose rows get a skill drawn uniformly from the
    /// skills that act by the skill policy, in place of the one that collected them, in
    /// `[0, 1]`. Default 1: the intrinsic reward is a function of `(s, a, s', z)` for any `z`,
    /// so every transition can teach every skill (Algorithm 1 leaves the policy's batch
    /// open). The backbone always learns from the collecting skill (Eq. 9).
    pub relabel_skills: f64,
    /// Environment steps between checkpoints (taken at the end of the first episode past
    /// them); 0 for none. Default 0.
    pub checkpoint_every: usize,
    /// States of each skill written to `visits.csv` at the end (evenly spaced over its part
    /// of the replay, its first two observation features), for figures; 0 for none. Default
    /// 0.
    pub visits_per_skill: usize,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        Self {
            steps: 20_000,
            seed_steps: 1000,
            batch_size: 128,
            replay_capacity: 100_000,
            update_every: 1,
            updates: 1,
            skill_every: 1000,
            agent_update_every: 2,
            agent_batch_size: 256,
            relabel_skills: 1.0,
            checkpoint_every: 0,
            visits_per_skill: 0,
        }
    }
}

/// Finetuning (Algorithm 2) and the Oracle: the task phase.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FinetuneConfig {
    /// Environment steps (action repeats included); at least 1. Default 20 000 (paper: 100k).
    pub steps: usize,
    /// Environment steps of uniformly random actions before planning starts. Default 1000
    /// (TD-MPC: 5000).
    pub seed_steps: usize,
    /// Windows per backbone update; at least 1. Default 128 (TD-MPC: 512).
    pub batch_size: usize,
    /// Agent steps the replay holds; more than two episodes. Default 100 000.
    pub replay_capacity: usize,
    /// Agent steps between two backbone updates; at least 1. Default 1 (TD-MPC).
    pub update_every: usize,
    /// Backbone updates each time; at least 1. Default 1 (TD-MPC).
    pub updates: usize,
    /// Evaluation episodes at the end (the planner without exploration noise, TD-MPC's
    /// `eval_mode`); at least 1. Default 3.
    pub eval_episodes: usize,
    /// Environment steps between checkpoints; 0 for none. Default 0.
    pub checkpoint_every: usize,
    /// Agent steps between two DDPG updates of a model-free method; at least 1. Default 2
    /// (URLB's `update_every_steps`).
    pub agent_update_every: usize,
    /// Transitions per DDPG update of a model-free method; at least 1. Default 256 (URLB:
    /// `batch_size` 1024).
    pub agent_batch_size: usize,
    /// The backbone's learning rate while finetuning; positive. Default the one it was built
    /// with (`told.lr`); paper Table 9 finetunes at 1e-3 after pretraining at 1e-4.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lr: Option<f64>,
    /// Sparse gating when planning (paper B.2, the ensemble as a mixture of experts): each
    /// rollout row steps through only its `k` members of largest gate weight `q_ψ(z|s,a)`,
    /// their weights renormalised over those `k`, in `1..=` the backbone's members. Default
    /// absent: the dense mixture over every member (Eq. 6 with Eq. 24's weights). Training is
    /// the same either way; see [`midl_models::Backbone::set_plan_top_k`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub plan_top_k: Option<usize>,
}

impl Default for FinetuneConfig {
    fn default() -> Self {
        Self {
            steps: 20_000,
            seed_steps: 1000,
            batch_size: 128,
            replay_capacity: 100_000,
            update_every: 1,
            updates: 1,
            eval_episodes: 3,
            checkpoint_every: 0,
            agent_update_every: 2,
            agent_batch_size: 256,
            lr: None,
            plan_top_k: None,
        }
    }
}

/// One run, as one TOML file. Every key is optional; [`RunConfig::default`] is a MIDL run on
/// the native cart-pole with TOLD at sizes that train in minutes on two cores.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// The run's seed; every random stream is forked from it by name. Default 0.
    pub seed: u64,
    /// Threads for midl-core's products, element-wise passes and optimiser steps; at least 1.
    /// Default 1. A run gives the same bits with any count.
    pub threads: usize,
    /// A method of the method table ([`crate::methods`]). Default `midl`.
    pub method: String,
    /// The world model: `state`, `told`, or `none` for the model-free methods. Default
    /// `told`.
    pub backbone: BackboneKind,
    /// How members and gate learn from the data: `skill` (F.2), `em` (G.1), `ot` (G.2) or
    /// `shared`. Default the method's for the backbone (the method table says which).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub matching: Option<MatchingConfig>,
    /// The environment.
    pub env: EnvConfig,
    /// The gated ensemble: members, σ, gate. Default four members, σ `1/√2`, a gate `[32]`
    /// with ELU ([`EnsembleConfig::default`], the sizes of [`ToldConfig::small`]; the paper
    /// preset's gate is `[256]`, [`EnsembleConfig::told`]).
    pub ensemble: EnsembleConfig,
    /// TD-MPC's TOLD (read with `backbone = "told"`). Default [`ToldConfig::small`].
    pub told: ToldConfig,
    /// Settings of the matching variants (only the chosen variant's table is read).
    pub matching_settings: MatchingSettings,
    /// Settings of the intrinsic rewards (only the method's reward's table is read).
    pub reward_settings: RewardSettings,
    /// The skill-conditioned policies `π(a|s, z)`, and a model-free method's agent: URLB's
    /// DDPG on raw observations, the skill's one-hot or vector appended. Default hidden 256,
    /// lr 1e-4 (URLB), γ 0.99, one-step returns.
    pub agent: DdpgConfig,
    /// The finetuning planner.
    pub planner: PlannerConfig,
    /// TD-MPC's horizon and std schedules over agent steps, for the planner and the
    /// exploration policy `π(·|z')`. Default TD-MPC's shapes compressed to 5000 agent steps.
    pub schedules: PlannerSchedules,
    /// The pretraining phase.
    pub pretrain: PretrainConfig,
    /// The finetuning phase.
    pub finetune: FinetuneConfig,
}

impl Default for RunConfig {
    fn default() -> Self {
        let ensemble = EnsembleConfig::default();
        Self {
            seed: 0,
            threads: 1,
            method: "midl".into(),
            backbone: BackboneKind::Told,
            matching: None,
            env: EnvConfig::default(),
            ensemble,
            told: ToldConfig::small(),
            matching_settings: MatchingSettings::default(),
            reward_settings: RewardSettings::default(),
            agent: DdpgConfig {
                hidden_dim: 256,
                lr: 1e-4,
                discount: 0.99,
                ..DdpgConfig::default()
            },
            planner: PlannerConfig::default(),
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
            pretrain: PretrainConfig::default(),
            finetune: FinetuneConfig::default(),
        }
    }
}

/// The keys of a [`RunConfig`] that its defaults do not write, and the table whose other keys
/// belong to the domain.
const SCHEMA: Schema = Schema {
    optional: &[
        "matching",
        "env.task",
        "env.action_repeat",
        "env.episode_length",
        "finetune.lr",
        "finetune.plan_top_k",
    ],
    open: &["env"],
};

impl RunConfig {
    /// Reads a config from TOML `text` with `overrides` (`key=value`, TOML values) applied over
    /// it, and validates it.
    ///
    /// # Errors
    /// [`Error::UnknownKey`], [`Error::InvalidConfig`], [`Error::Toml`] or
    /// [`Error::BadOverride`], each naming what is wrong.
    pub fn load(text: &str, overrides: &[String]) -> Result<Self> {
        let config: RunConfig = layered::resolve_with(text, overrides, &SCHEMA)?;
        config
            .validate()
            .map_err(|e| layered::locate(e, text, overrides))?;
        Ok(config)
    }

    /// Everything a run of `phase` checks before it builds a network: the values
    /// ([`RunConfig::validate`]), the environment (domain, task and the domain's own options)
    /// and the sizes, against their ceilings and the memory available. What `midl pretrain` and
    /// `midl finetune` refuse before they write anything; returns the environment's observation
    /// and action sizes.
    ///
    /// # Errors
    /// As [`RunConfig::validate`], or a key the environment or the size checks refuse.
    pub fn preflight(&self, phase: Phase) -> Result<(usize, usize)> {
        self.validate()?;
        let env = crate::env::make(&self.env, phase, false)?;
        let dims = (env.spec().observation.dim(), env.spec().action.dim());
        crate::sizes::check(self, phase, dims.0, dims.1)?;
        Ok(dims)
    }

    /// The fully resolved config as TOML, every key included.
    pub fn to_toml(&self) -> String {
        layered::to_toml(self)
    }

    /// The method's row of the method table.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for `method` naming no method, with the list of methods.
    pub fn method_row(&self) -> Result<&'static methods::Method> {
        methods::find(&self.method)
    }

    /// The matching this run uses: the configured one, or the method's for the backbone.
    pub fn matching_for(&self, method: &methods::Method) -> MatchingConfig {
        self.matching
            .unwrap_or_else(|| method.default_matching(self.backbone))
    }

    /// Checks every value against its documented range and the keys against each other (as
    /// far as they do not need the environment); the error names the key.
    pub fn validate(&self) -> Result<()> {
        let positive = |key: &str, v: usize| {
            if v == 0 {
                Err(Error::config(key, "must be at least 1, got 0"))
            } else {
                Ok(())
            }
        };
        positive("threads", self.threads)?;
        let method = self.method_row()?;
        method.accepts(self.backbone, self.matching_for(method))?;
        if self.backbone == BackboneKind::None && self.matching.is_some() {
            return Err(Error::config(
                "matching",
                "backbone `none` has no members to match; remove the key",
            ));
        }
        for (key, v) in [
            ("env.action_repeat", self.env.action_repeat),
            ("env.episode_length", self.env.episode_length),
        ] {
            if let Some(v) = v {
                positive(key, v)?;
            }
        }
        let p = &self.pretrain;
        positive("pretrain.steps", p.steps)?;
        positive("pretrain.batch_size", p.batch_size)?;
        positive("pretrain.replay_capacity", p.replay_capacity)?;
        positive("pretrain.update_every", p.update_every)?;
        positive("pretrain.updates", p.updates)?;
        positive("pretrain.skill_every", p.skill_every)?;
        positive("pretrain.agent_update_every", p.agent_update_every)?;
        positive("pretrain.agent_batch_size", p.agent_batch_size)?;
        if !(0.0..=1.0).contains(&p.relabel_skills) {
            return Err(Error::config(
                "pretrain.relabel_skills",
                format!("{} must be in [0, 1]", p.relabel_skills),
            ));
        }
        let f = &self.finetune;
        positive("finetune.steps", f.steps)?;
        positive("finetune.batch_size", f.batch_size)?;
        positive("finetune.replay_capacity", f.replay_capacity)?;
        positive("finetune.update_every", f.update_every)?;
        positive("finetune.updates", f.updates)?;
        positive("finetune.eval_episodes", f.eval_episodes)?;
        positive("finetune.agent_update_every", f.agent_update_every)?;
        positive("finetune.agent_batch_size", f.agent_batch_size)?;
        if let Some(lr) = f.lr {
            if !(lr.is_finite() && lr > 0.0) {
                return Err(Error::config(
                    "finetune.lr",
                    format!("{lr} must be positive and finite"),
                ));
            }
        }
        self.agent.validate("agent")?;
        // The members' own settings depend on the environment's sizes: the backbone checks
        // them when it is built, before anything is written.
        if self.ensemble.num_members == 0 {
            return Err(Error::config(
                "ensemble.num_members",
                "must be at least 1, got 0",
            ));
        }
        let sigma = self.ensemble.sigma;
        if !(sigma.is_finite() && sigma > 0.0) {
            return Err(Error::config(
                "ensemble.sigma",
                format!("{sigma} must be positive and finite"),
            ));
        }
        if self.ensemble.gate.hidden.contains(&0) {
            return Err(Error::config(
                "ensemble.gate.hidden",
                format!(
                    "{:?}: hidden widths must be positive",
                    self.ensemble.gate.hidden
                ),
            ));
        }
        self.matching_settings
            .validate("matching_settings")
            .map_err(crate::error::models_key)?;
        if self.backbone == BackboneKind::Told {
            self.told.validate().map_err(crate::error::models_key)?;
        }
        if let PlannerConfig::Mppi(c) = &self.planner {
            c.validate().map_err(plan_key("planner"))?;
        }
        if let PlannerConfig::Cem(c) = &self.planner {
            c.validate().map_err(plan_key("planner"))?;
        }
        self.schedules.validate().map_err(plan_key("schedules"))
    }
}

/// A planner error of the table `table`, naming its key in full (`planner.temperature`).
fn plan_key(table: &'static str) -> impl Fn(midl_plan::Error) -> Error {
    move |e| match e {
        midl_plan::Error::InvalidConfig { key, value, reason } => {
            Error::config(format!("{table}.{key}"), format!("{value}: {reason}"))
        }
        other => Error::config(table, other.to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load(text: &str, sets: &[&str]) -> Result<RunConfig> {
        RunConfig::load(
            text,
            &sets.iter().map(|s| s.to_string()).collect::<Vec<_>>(),
        )
    }

    #[test]
    fn defaults_round_trip_through_toml() {
        let config = RunConfig::default();
        config.validate().unwrap();
        assert_eq!(load(&config.to_toml(), &[]).unwrap(), config);
        assert_eq!(load("", &[]).unwrap(), config);
    }

    #[test]
    fn domain_options_pass_through_and_optional_keys_round_trip() {
        let config = load(
            "matching = \"em\"\n[env]\ndomain = \"point_mass_wind\"\naction_bound = 0.5\nepisode_length = 50\n",
            &["env.task=reward_free"],
        )
        .unwrap();
        assert_eq!(config.matching, Some(MatchingConfig::Em));
        assert_eq!(config.env.episode_length, Some(50));
        assert_eq!(config.env.options["action_bound"].as_float(), Some(0.5));
        assert_eq!(load(&config.to_toml(), &[]).unwrap(), config);
    }

    #[test]
    fn bad_configs_name_the_key() {
        let cases: &[(&str, &[&str], &str)] = &[
            ("", &["agent.lr=0"], "agent.lr"),
            ("", &["method=dqn"], "method"),
            ("", &["method=ump", "matching=skill"], "matching"),
            (
                "",
                &["method=diayn", "backbone=none", "matching=em"],
                "matching",
            ),
            ("", &["method=diayn"], "backbone"),
            ("", &["method=midl", "backbone=none"], "backbone"),
            ("", &["agent.nstep=0"], "agent.nstep"),
            ("", &["ensemble.sigma=-1"], "ensemble.sigma"),
            ("", &["pretrain.steps=0"], "pretrain.steps"),
            ("", &["finetune.eval_episodes=0"], "finetune.eval_episodes"),
            (
                "",
                &["pretrain.relabel_skills=2"],
                "pretrain.relabel_skills",
            ),
            ("", &["env.action_repeat=0"], "env.action_repeat"),
            ("", &["seed=-3"], "seed"),
        ];
        for (text, sets, key) in cases {
            let err = load(text, sets).unwrap_err();
            assert_eq!(err.key(), Some(*key), "{text:?} {sets:?}: {err}");
            assert!(err.to_string().contains(key), "{err}");
        }
        let err = load("[agent]\nhiden_dim = 3\n", &[]).unwrap_err();
        assert_eq!(
            err.to_string(),
            "unknown config key `agent.hiden_dim`; the closest valid key is `agent.hidden_dim`"
        );
        let err = load("", &["method=dqn"]).unwrap_err().to_string();
        assert!(err.contains("`dqn`") && err.contains("midl"), "{err}");
    }

    #[test]
    fn refusals_name_the_value_what_is_allowed_and_where_the_value_was_written() {
        let err = load("", &["backbone=3"]).unwrap_err();
        assert_eq!(err.key(), Some("backbone"));
        let text = err.to_string();
        assert!(text.contains('3') && text.contains("`told`"), "{text}");
        // A preset's value is named where the file wrote it, at every stage.
        let err = load("preset = \"p\"\n[presets.p]\nseed = \"x\"\n", &[]).unwrap_err();
        assert_eq!(err.key(), Some("presets.p.seed"), "{err}");
        let err = load("preset = \"p\"\n[presets.p.agent]\nlr = -1.0\n", &[]).unwrap_err();
        assert_eq!(err.key(), Some("presets.p.agent.lr"), "{err}");
        let err = load("preset = \"p\"\n[presets.p]\nsed = 1\n", &[]).unwrap_err();
        assert_eq!(err.key(), Some("presets.p.sed"), "{err}");
        // A range that another key sets names that key too.
        let err = load("", &["planner.num_elites=999"]).unwrap_err();
        assert_eq!(err.key(), Some("planner.num_elites"), "{err}");
        assert!(err.to_string().contains("`num_samples`"), "{err}");
        // One line, whatever the value holds.
        let err = load("method = \"a\\nb\"\n", &[]).unwrap_err().to_string();
        assert_eq!(err.lines().count(), 1, "{err}");
    }

    #[test]
    fn the_planning_top_k_is_absent_by_default_and_reads_from_the_finetune_table() {
        let config = RunConfig::default();
        assert_eq!(config.finetune.plan_top_k, None);
        assert!(!config.to_toml().contains("plan_top_k"));
        let config = load("[finetune]\nplan_top_k = 1\n", &[]).unwrap();
        assert_eq!(config.finetune.plan_top_k, Some(1));
        assert_eq!(load(&config.to_toml(), &[]).unwrap(), config);
        let config = load("", &["finetune.plan_top_k=2"]).unwrap();
        assert_eq!(config.finetune.plan_top_k, Some(2));
    }

    #[test]
    fn the_planner_is_chosen_by_kind() {
        let config = load("[planner]\nkind = \"cem\"\nnum_elites = 16\n", &[]).unwrap();
        assert!(matches!(config.planner, PlannerConfig::Cem(ref c) if c.num_elites == 16));
        let err = load("[planner]\nkind = \"cem\"\ntemperature = 1.0\n", &[]).unwrap_err();
        assert_eq!(err.key(), Some("planner.temperature"), "{err}");
        assert!(err.to_string().contains("temperature"), "{err}");
    }
}
