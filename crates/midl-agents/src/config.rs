//! The experiment config: one TOML file per run, every key optional with a documented default.
//!
//! [`ExperimentConfig::load`] reads a file's text with `--set key=value` overrides (see
//! [`crate::layered`]) and validates every value, so a bad config is refused before anything is
//! written. This is also the one place where the config's method name decides the intrinsic
//! reward and the skills a run uses ([`Method`]).
//!
//! ```
//! use midl_agents::{ExperimentConfig, Method};
//!
//! let text = "method = \"midl\"\nsteps = 2000\n[env]\naction_bound = 0.5\n";
//! let sets = vec![
//!     "matching=em".to_string(),
//!     "env.winds=[[0.3,0.3],[-0.3,0.3],[-0.3,-0.3],[0.3,-0.3]]".to_string(),
//!     // Wind members have the winds' norm (paper H.2); a mismatch is refused.
//!     "ensemble.member.norm=0.4242640687119285".to_string(),
//! ];
//! let config = ExperimentConfig::load(text, &sets)?;
//! assert_eq!((config.method, config.steps), (Method::Midl, 2000));
//! assert_eq!(config.env.winds[2], [-0.3, -0.3]);
//!
//! // Unknown keys and bad values name the key.
//! let err = ExperimentConfig::load("[env]\naction_bnd = 0.5\n", &[]).unwrap_err();
//! assert_eq!(err.to_string(), "unknown config key `env.action_bnd`; the closest valid key is `env.action_bound`");
//! let err = ExperimentConfig::load("", &["env.action_bound=-1".to_string()]).unwrap_err();
//! assert_eq!(err.key(), Some("env.action_bound"));
//! # Ok::<(), midl_agents::Error>(())
//! ```

use midl_core::nn::Activation;
use midl_envs::PointMassWindConfig;
use midl_models::member::WindInit;
use midl_models::{
    EmConfig, EnsembleConfig, GateConfig, MatchingConfig, MatchingSettings, MemberConfig,
    RewardConfig, RewardSettings, WindMemberConfig,
};
use serde::{Deserialize, Serialize};

use crate::ddpg::DdpgConfig;
use crate::{layered, Error, Result};

/// The pretraining method: which intrinsic reward the policy maximises and which skills act.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Unsupervised model-based pretraining (paper D.3): one exploration policy (the skill `z'`
    /// alone) maximising Disagreement (Eq. 15); the members learn from all data through the
    /// matching, `shared` by default of the paper's reading (a gated mixture, Section 4.2).
    Ump,
    /// EUCLID (paper D.3, Eq. 16): skills `Z` without `z'`, member z trained on skill z's data,
    /// reward Disagreement plus a skill-diversity term from a learned discriminator.
    Euclid,
    /// MIDL (Algorithm 1): skills `Z ∪ {z'}`, reward Eq. 8 for the skills in `Z` and pure
    /// Disagreement for `z'`.
    Midl,
}

impl Method {
    /// The config name (`ump`, `euclid`, `midl`).
    pub fn name(self) -> &'static str {
        match self {
            Method::Ump => "ump",
            Method::Euclid => "euclid",
            Method::Midl => "midl",
        }
    }

    /// The intrinsic reward of the method.
    pub fn reward(self) -> RewardConfig {
        match self {
            Method::Ump => RewardConfig::Disagreement,
            Method::Euclid => RewardConfig::Euclid,
            Method::Midl => RewardConfig::Midl,
        }
    }

    /// The skills that act, with `num_members` members: `z` in `0..num_members` are the skills
    /// of `Z`, `num_members` is the exploration skill `z'`.
    pub fn skills(self, num_members: usize) -> Vec<usize> {
        match self {
            Method::Ump => vec![num_members],
            Method::Euclid => (0..num_members).collect(),
            Method::Midl => (0..=num_members).collect(),
        }
    }
}

/// Settings of the pretraining loop (Algorithm 1) itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PretrainConfig {
    /// Environment steps between two draws of the skill `z` (uniform over the method's skills);
    /// a skill is also drawn at the start of every episode. At least 1. Default 50, one draw per
    /// 50-step episode: Algorithm 1 draws `z` and then rolls out `π^z` (lines 4–5); the paper
    /// gives no interval (URLB's DIAYN redraws every 50 steps).
    pub skill_every: usize,
    /// Steps at the start that act uniformly at random instead of with the policy. Default 0
    /// (paper Table 9: seed steps 0 in pretraining).
    pub seed_steps: usize,
    /// Transitions per update batch, sampled uniformly from all sub-buffers; at least 1. Updates
    /// start once the replay holds this many. Default 64: the reference benchmark's toy uses 256
    /// and URLB 1024; on the toy 64 learns as well at a quarter of the cost.
    pub batch_size: usize,
    /// Environment steps per update of models and policy; at least 1. Default 2, URLB's
    /// `update_every_steps` (the reference benchmark's toy updates every step).
    pub update_every: usize,
    /// Transitions each skill's sub-buffer `D_z` holds; at least 1. Default 300, six episodes of
    /// the skill: member z then fits what skill z does now, not the random wandering of its first
    /// episodes, which a buffer that keeps everything (URLB: 1e6) would mix in for good.
    pub replay_capacity: usize,
    /// Share of each update batch whose rows get, for the policy update only, a skill drawn
    /// uniformly from the method's skills instead of the one that collected them, in [0, 1].
    /// Default 1: the intrinsic reward is a function of `(s, a, s', z)` for any `z`, so every
    /// transition can teach every skill, which DDPG needs to learn four skills in 5000 steps
    /// (Algorithm 1 leaves the policy's batch open; URLB's skill agents use the acting skill).
    /// Members and gate always learn from the skill that collected each row (Eq. 9).
    pub relabel_skills: f64,
    /// States of each skill written to `visits.csv` (evenly spaced over its sub-buffer, the most
    /// recent included), for the figure. Default 1000.
    pub visits_per_skill: usize,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        PretrainConfig {
            skill_every: 50,
            seed_steps: 0,
            batch_size: 64,
            update_every: 2,
            replay_capacity: 300,
            relabel_skills: 1.0,
            visits_per_skill: 1000,
        }
    }
}

/// A pretraining run, as one TOML file. Every key is optional; [`ExperimentConfig::default`]
/// is the toy of paper Section 4.1 with MIDL and EM matching.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExperimentConfig {
    /// The world-model backbone: `state` here, the ensemble on raw states (`told` configs are
    /// [`crate::latent::LatentConfig`]s). Default `state`.
    pub backbone: crate::latent::Backbone,
    /// `ump`, `euclid` or `midl`. Default `midl`.
    pub method: Method,
    /// How members and gate learn from the data: `skill` (F.2), `em` (G.1), `ot` (G.2) or
    /// `shared` (all members on all data through the gated mixture). Default `em`: on the toy,
    /// per-skill matching recovers all four winds in none of 10 seeds and EM in 10 of 10
    /// (`results/toy/summary.md`; the crate docs say why). F.2 says the paper used per-skill
    /// matching for its nearly deterministic robot domains; G.1 offers EM as the alternative.
    /// UMP has no skills, so `skill` is refused with `method = "ump"`.
    pub matching: MatchingConfig,
    /// The run's seed; every random stream is forked from it by name. Default 0.
    pub seed: u64,
    /// Environment steps of pretraining; at least 1. Default 5000 (paper Section 4.1: "After 5k
    /// unsupervised steps").
    pub steps: usize,
    /// Environment steps between two checkpoints of the run folder (`checkpoint/`, everything a
    /// `--resume` needs; see [`crate::checkpoint`]); 0 for none. Default 0: the toy takes about
    /// a second.
    pub checkpoint_every: usize,
    /// Threads for midl-core's matrix products; at least 1. Default 1, with which a run is
    /// reproducible bit for bit.
    pub threads: usize,
    /// The quadrant-wind point mass. Default the paper's winds with `action_bound = 0.5`
    /// (see the crate docs: with midl-envs' 0.1, below the wind's 0.2, an episode can never leave
    /// its starting quadrant, so skills could not choose their data).
    pub env: PointMassWindConfig,
    /// The pretraining loop.
    pub pretrain: PretrainConfig,
    /// The skill-conditioned DDPG agent.
    pub agent: DdpgConfig,
    /// The dynamics ensemble. Default four wind members of norm `0.2·√2` (paper H.2) starting
    /// evenly spread in angle (`init = "spread"`, [`WindInit::Spread`]), `σ = 0.1`, and a gate
    /// `(s, a) → 32 → 4` with ReLU.
    pub ensemble: EnsembleConfig,
    /// Settings of the matching variants (only the chosen variant's table is read). Default
    /// midl-models' defaults but for EM's split-and-merge re-seeding, which the toy turns on
    /// (`reseed_every = 250`; `configs/toy.toml` says why).
    pub matching_settings: MatchingSettings,
    /// Settings of the intrinsic rewards (only the method's reward's table is read).
    pub reward_settings: RewardSettings,
}

/// The toy's member standard deviation σ: 0.1, half the wind's per-coordinate magnitude, so a
/// member off by one quadrant's wind (squared distance 0.16) scores 8 nats below the right one
/// and posteriors and rewards tell members apart clearly; midl-models' default `1/√2` would make
/// that gap 0.16 nats.
pub const TOY_SIGMA: f64 = 0.1;

/// The toy's episode length: 50 steps. The paper gives none (the reference benchmark resets every
/// 100). At most `1 + 50 · 0.7 = 36` from the origin, an episode stays well inside the arena and
/// the networks' inputs stay moderate; and 5000 steps give 100 episodes, so each skill starts
/// from many places and learns to reach its region from all of them.
pub const TOY_EPISODE_LENGTH: usize = 50;

/// The toy's action bound: 0.5, above the wind's 0.2 per coordinate, so that a skill can move
/// against the wind (net 0.3 per step) and reach any quadrant within a few steps of a reset.
pub const TOY_ACTION_BOUND: f64 = 0.5;

impl Default for ExperimentConfig {
    fn default() -> Self {
        ExperimentConfig {
            backbone: crate::latent::Backbone::State,
            method: Method::Midl,
            matching: MatchingConfig::Em,
            seed: 0,
            steps: 5000,
            checkpoint_every: 0,
            threads: 1,
            env: PointMassWindConfig {
                action_bound: TOY_ACTION_BOUND,
                episode_length: TOY_EPISODE_LENGTH,
                ..PointMassWindConfig::default()
            },
            pretrain: PretrainConfig::default(),
            agent: DdpgConfig::default(),
            ensemble: EnsembleConfig {
                sigma: TOY_SIGMA,
                member: MemberConfig::Wind(WindMemberConfig {
                    init: WindInit::Spread,
                    ..WindMemberConfig::default()
                }),
                gate: GateConfig {
                    hidden: vec![32],
                    activation: Activation::Relu,
                    layer_norm: false,
                },
                ..EnsembleConfig::default()
            },
            matching_settings: MatchingSettings {
                em: EmConfig {
                    reseed_every: 250,
                    ..EmConfig::default()
                },
                ..MatchingSettings::default()
            },
            reward_settings: RewardSettings::default(),
        }
    }
}

impl ExperimentConfig {
    /// Reads a config from TOML `text` with `overrides` (`key=value`, TOML values) applied over
    /// it, and validates it.
    ///
    /// # Errors
    /// [`Error::UnknownKey`], [`Error::InvalidConfig`], [`Error::Toml`] or
    /// [`Error::BadOverride`], each naming what is wrong.
    pub fn load(text: &str, overrides: &[String]) -> Result<Self> {
        let config: ExperimentConfig = layered::resolve(text, overrides)?;
        config.validate()?;
        Ok(config)
    }

    /// The fully resolved config as TOML, every key included.
    pub fn to_toml(&self) -> String {
        layered::to_toml(self)
    }

    /// Checks every value against its documented range and the keys against each other; the
    /// error names the key.
    pub fn validate(&self) -> Result<()> {
        if self.backbone != crate::latent::Backbone::State {
            return Err(Error::config(
                "backbone",
                "a TD-MPC (`told`) config is a latent run's, read by `LatentConfig`",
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
        if self.method == Method::Ump && self.matching == MatchingConfig::Skill {
            return Err(Error::config(
                "matching",
                "`skill` trains member z on skill z's data, but UMP has no skills; use `shared`, `em` or `ot`",
            ));
        }
        self.env.validate().map_err(|e| prefixed("env", e))?;
        let p = &self.pretrain;
        positive("pretrain.skill_every", p.skill_every)?;
        positive("pretrain.batch_size", p.batch_size)?;
        positive("pretrain.update_every", p.update_every)?;
        positive("pretrain.replay_capacity", p.replay_capacity)?;
        if !(0.0..=1.0).contains(&p.relabel_skills) {
            return Err(Error::config(
                "pretrain.relabel_skills",
                format!("{} must be in [0, 1]", p.relabel_skills),
            ));
        }
        self.agent.validate("agent")?;
        self.ensemble.validate(2, 2).map_err(models_key)?;
        self.matching_settings
            .validate("matching_settings")
            .map_err(models_key)?;
        if let MemberConfig::Wind(w) = &self.ensemble.member {
            let norms: Vec<f64> = self
                .env
                .winds
                .iter()
                .map(|w| (w[0] * w[0] + w[1] * w[1]).sqrt())
                .collect();
            let common = norms[0];
            let same = norms
                .iter()
                .all(|n| (n - common).abs() <= 1e-9 * common.max(1.0));
            if same && (w.norm - common).abs() > 1e-9 * common.max(1.0) {
                return Err(Error::config(
                    "ensemble.member.norm",
                    format!(
                        "{} differs from the norm {common} of every wind in env.winds; wind members have the \
                         winds' norm (paper H.2), so set ensemble.member.norm = {common}",
                        w.norm
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Skills that act in this run (see [`Method::skills`]).
    pub fn skills(&self) -> Vec<usize> {
        self.method.skills(self.ensemble.num_members)
    }
}

/// An environment config error with its key under `prefix`.
fn prefixed(prefix: &str, err: midl_envs::Error) -> Error {
    match err {
        midl_envs::Error::InvalidConfig { key, value, reason } => {
            Error::config(format!("{prefix}.{key}"), format!("{value} {reason}"))
        }
        other => Error::Env(other),
    }
}

/// A models config error with its key (midl-models already writes the full key).
fn models_key(err: midl_models::Error) -> Error {
    match err {
        midl_models::Error::InvalidConfig { key, value, reason } => {
            Error::config(key, format!("{value}: {reason}"))
        }
        other => Error::Models(other),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load(text: &str, sets: &[&str]) -> Result<ExperimentConfig> {
        ExperimentConfig::load(
            text,
            &sets.iter().map(|s| s.to_string()).collect::<Vec<_>>(),
        )
    }

    #[test]
    fn defaults_round_trip_through_toml() {
        let config = ExperimentConfig::default();
        config.validate().unwrap();
        assert_eq!(load(&config.to_toml(), &[]).unwrap(), config);
        assert_eq!(load("", &[]).unwrap(), config);
    }

    #[test]
    fn the_toy_config_file_spells_out_the_defaults() {
        let text = include_str!("../../../configs/toy.toml");
        assert_eq!(load(text, &[]).unwrap(), ExperimentConfig::default());
    }

    #[test]
    fn a_partial_env_table_keeps_the_experiment_defaults() {
        let config = load("[env]\nepisode_length = 50\n", &[]).unwrap();
        assert_eq!(config.env.action_bound, TOY_ACTION_BOUND);
        assert_eq!(config.env.episode_length, 50);
    }

    #[test]
    fn bad_configs_name_the_key() {
        let cases: &[(&str, &[&str], &str)] = &[
            (
                "[env]\nwinds = [[0.2, 0.2], [-0.2, 0.2], [-0.2, -0.2]]\n",
                &[],
                "env.winds",
            ),
            ("", &["env.action_bound=-0.5"], "env.action_bound"),
            ("", &["agent.lr=0"], "agent.lr"),
            ("", &["method=dqn"], "method"),
            ("", &["method=ump", "matching=skill"], "matching"),
            ("", &["ensemble.sigma=-1"], "ensemble.sigma"),
            (
                "",
                &["env.winds=[[0.3,0.3],[-0.3,0.3],[-0.3,-0.3],[0.3,-0.3]]"],
                "ensemble.member.norm",
            ),
            ("", &["steps=0"], "steps"),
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
    }

    #[test]
    fn changed_winds_with_their_norm_are_accepted() {
        let norm = 0.3 * 2f64.sqrt();
        let config = load(
            "",
            &[
                "env.winds=[[0.3,0.3],[-0.3,0.3],[-0.3,-0.3],[0.3,-0.3]]",
                &format!("ensemble.member.norm={norm}"),
            ],
        )
        .unwrap();
        assert_eq!(config.env.winds[0], [0.3, 0.3]);
    }

    #[test]
    fn a_member_kind_switch_replaces_the_member_table() {
        let config = load("[ensemble.member]\nkind = \"mlp\"\nhidden = [32]\n", &[]).unwrap();
        assert!(matches!(config.ensemble.member, MemberConfig::Mlp(ref m) if m.hidden == vec![32]));
        let err = load("[ensemble.member]\nkind = \"wind\"\nnorn = 1.0\n", &[]).unwrap_err();
        assert_eq!(err.key(), Some("ensemble.member.norn"), "{err}");
    }
}
