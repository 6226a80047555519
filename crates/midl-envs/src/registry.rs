//! The environment registry: every domain midl knows, one row each, in one table that the
//! command line (`midl envs list`), the training loops, `cargo xtask` (through
//! `midl envs list --json`) and the docs read, so that no list of domains or tasks is kept
//! twice.
//!
//! A row ([`Domain`]) holds the domain's name, its downstream tasks, the reward-free task that
//! pretraining runs ([`REWARD_FREE`], accepted by every domain, reward 0 in every step), the
//! action repeat and episode length a run takes unless told otherwise, the cargo feature it
//! needs, and one build function. [`Domain::build`] takes an [`EnvRequest`]: the task, the
//! episode length and the action repeat (each the row's default when not given) and the
//! domain's own options as a TOML table (the toy's `winds`, `action_bound`, …; a native
//! domain's damping, …), which it reads into that domain's config struct, unknown keys refused.
//! It returns a `Box<dyn Env>` under a [`TimeLimit`] of `episode_length` environment steps and
//! an [`ActionRepeat`] of `action_repeat` (so an episode has `ceil(episode_length /
//! action_repeat)` agent steps), as the domains' own `make` functions stack them.
//!
//! The MuJoCo rows (walker, quadruped, jaco, humanoid, swimmer) are listed in every build.
//! Without the `mujoco` feature building one is an [`Error::Unavailable`] that says how to get
//! it, so a config naming one fails with that sentence rather than "unknown domain". They have
//! no reward-free task of their own: [`RewardFree`] adds it, running the domain's first task
//! underneath with its reward dropped, as URLB pretrains on a "primal" task.
//!
//! Action repeats: 2 on DeepMind Control and 4 on quadruped, the paper's H.5 (after PlaNet,
//! Dreamer and TD-MPC); 1 on the toy, whose step is the paper's transition; for the native
//! domains TD-MPC's own (`rl-facts.md` §1.5): 8 on cartpole, 4 elsewhere (its default, which
//! PlaNet also uses for reacher); 1 on Swimmer-v5, whose step already holds Gymnasium's four
//! physics frames (`frame_skip` 4) and which the paper's model-accuracy study runs as Gymnasium
//! defines it.
//!
//! ```
//! use midl_envs::registry::{self, EnvRequest};
//! use midl_envs::Env;
//!
//! let cartpole = registry::find("cartpole")?;
//! assert_eq!((cartpole.action_repeat, cartpole.episode_length), (8, 1000));
//! let mut options = toml::Table::new();
//! options.insert("slider_damping".into(), toml::Value::Float(1e-3));
//! let env = cartpole.build(&EnvRequest {
//!     task: Some("swingup".into()),
//!     options,
//!     ..EnvRequest::default()
//! })?;
//! assert_eq!((env.task(), env.spec().time_limit), ("swingup", Some(125)));
//!
//! // Errors name the key, the value and what is allowed.
//! let err = cartpole.build(&EnvRequest { task: Some("swing".into()), ..EnvRequest::default() });
//! assert!(err.unwrap_err().to_string().starts_with(
//!     "invalid config value `env.task` = \"swing\": must be one of reward_free, balance,"
//! ));
//! let err = registry::find("walkr").unwrap_err().to_string();
//! assert!(err.contains("`env.domain` = \"walkr\"") && err.contains("did you mean `walker`?"));
//! # Ok::<(), midl_envs::Error>(())
//! ```

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::{
    cartpole, pendulum, point_mass, point_mass_wind, reach, reacher, ActionRepeat, CartpoleConfig,
    Env, Error, PendulumConfig, PointMassConfig, PointMassWindConfig, ReacherConfig, Result,
    REWARD_FREE,
};
#[cfg(doc)]
use crate::{RewardFree, TimeLimit};

/// The paper experiment a domain belongs to, which tells a reproduction which rows to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Suite {
    /// The quadrant-wind toy of Section 4.1 and Table 1 (the state-space backbone).
    Toy,
    /// Pure-Rust dm_control-style domains (`cargo xtask reproduce native`, Table 3's layout).
    Native,
    /// URLB's DeepMind Control domains: walker, quadruped and jaco (Table 3).
    Urlb,
    /// DeepMind Control's humanoid (Table 4).
    Humanoid,
    /// Gymnasium's Swimmer-v5, the model-accuracy study of Section 4.2 (Table 2).
    ModelAccuracy,
}

impl Suite {
    /// The name `midl envs list` prints and its JSON holds (`model_accuracy`).
    pub fn name(self) -> &'static str {
        match self {
            Suite::Toy => "toy",
            Suite::Native => "native",
            Suite::Urlb => "urlb",
            Suite::Humanoid => "humanoid",
            Suite::ModelAccuracy => "model_accuracy",
        }
    }
}

/// A request for an environment of a [`Domain`]: what a run's `[env]` table says besides the
/// domain.
///
/// In TOML the three named keys sit beside the domain's options, which `options` collects
/// (`#[serde(flatten)]`): `task = "swingup"`, `action_repeat = 8`, `slider_damping = 1e-3`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EnvRequest {
    /// The task whose reward `step` returns: [`REWARD_FREE`] or one of the domain's
    /// [`tasks`](Domain::tasks). Default [`REWARD_FREE`], what pretraining runs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task: Option<String>,
    /// Environment steps per episode; at least 1. Default the row's
    /// [`episode_length`](Domain::episode_length).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episode_length: Option<usize>,
    /// Each agent action is repeated this many environment steps, rewards summed; at least 1.
    /// Default the row's [`action_repeat`](Domain::action_repeat).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_repeat: Option<usize>,
    /// The domain's own options, read into its config struct (for the toy
    /// [`PointMassWindConfig`], for cartpole [`CartpoleConfig`], …; the MuJoCo domains take
    /// none); a key the struct does not have is an error naming it. Missing keys take the
    /// struct's defaults.
    #[serde(flatten)]
    pub options: toml::Table,
}

/// A run's `[env]` table: a domain of the registry and the request for it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvConfig {
    /// The domain's name, one of [`domains`].
    pub domain: String,
    /// Task, episode length, action repeat and the domain's options.
    #[serde(flatten)]
    pub request: EnvRequest,
}

impl EnvConfig {
    /// Builds the environment: [`find`] the domain, then [`Domain::build`].
    pub fn build(&self) -> Result<Box<dyn Env>> {
        find(&self.domain)?.build(&self.request)
    }

    /// The config with every default filled in ([`Domain::resolve`]).
    pub fn resolve(&self) -> Result<EnvConfig> {
        Ok(EnvConfig {
            domain: self.domain.clone(),
            request: find(&self.domain)?.resolve(&self.request)?,
        })
    }
}

/// A request with the row's defaults filled in and the task checked: what a row's build
/// function is given.
#[derive(Debug, Clone, Copy)]
struct Build<'a> {
    domain: &'a Domain,
    task: &'a str,
    episode_length: usize,
    action_repeat: usize,
    options: &'a toml::Table,
}

/// What a row's build function returns: the environment, and the domain's options with every
/// key written out (the config struct's defaults included).
struct Built {
    env: Box<dyn Env>,
    options: toml::Table,
}

/// The options of a domain's config struct as a table, the request's own fields left out.
fn resolved_options(config: &impl Serialize) -> toml::Table {
    let mut table = toml::Table::try_from(config).expect("a domain config serialises to TOML");
    for key in ["task", "episode_length", "action_repeat"] {
        table.remove(key);
    }
    table
}

/// One row of the registry: a domain and everything a run needs to know about it.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Domain {
    /// The name configs use (`env.domain`).
    pub name: &'static str,
    /// The paper experiment the domain belongs to.
    pub suite: Suite,
    /// The downstream tasks, in the environment's order ([`REWARD_FREE`] not among them).
    pub tasks: &'static [&'static str],
    /// The tasks a benchmark table reports, a subset of `tasks`: all of them, except on
    /// cartpole, whose sparse variants (dm_control's balance_sparse and swingup_sparse, the
    /// same starts and dynamics as balance and swingup) are left to runs that ask for them.
    pub benchmark_tasks: &'static [&'static str],
    /// The task pretraining runs, whose reward is 0 in every step: [`REWARD_FREE`] on every
    /// domain.
    pub reward_free_task: &'static str,
    /// Agent actions are repeated this many environment steps unless the request says
    /// otherwise (module docs: the paper's H.5, TD-MPC's).
    pub action_repeat: usize,
    /// Environment steps per episode unless the request says otherwise: dm_control's time
    /// limit for its domains (1000, jaco 250), Gymnasium's 1000 for Swimmer-v5, the toy's
    /// [`PointMassWindConfig`] default 100.
    pub episode_length: usize,
    /// The cargo feature of midl-envs the domain needs (`mujoco`), if any.
    pub feature: Option<&'static str>,
    #[serde(skip)]
    build: fn(&Build) -> Result<Built>,
}

/// The tasks of the MuJoCo domains, kept here rather than in their feature-gated modules so
/// that the rows exist in every build; `mujoco::walker` and the others read them from here.
pub(crate) const WALKER_TASKS: &[&str] = &["stand", "walk", "run", "flip"];
/// See [`WALKER_TASKS`].
pub(crate) const QUADRUPED_TASKS: &[&str] = &["walk", "run", "stand", "jump"];
/// See [`WALKER_TASKS`].
pub(crate) const JACO_TASKS: &[&str] = &[
    "reach_top_left",
    "reach_top_right",
    "reach_bottom_left",
    "reach_bottom_right",
];
/// See [`WALKER_TASKS`].
pub(crate) const HUMANOID_TASKS: &[&str] = &["stand", "walk", "run"];
/// See [`WALKER_TASKS`].
pub(crate) const SWIMMER_TASKS: &[&str] = &["forward"];

/// A native domain's task list without its leading [`REWARD_FREE`].
const fn downstream(tasks: &'static [&'static str]) -> &'static [&'static str] {
    match tasks.split_first() {
        Some((_, rest)) => rest,
        None => &[],
    }
}

/// Every domain, in the order `midl envs list` prints them.
static DOMAINS: [Domain; 10] = [
    Domain {
        name: point_mass_wind::NAME,
        suite: Suite::Toy,
        tasks: downstream(&point_mass_wind::TASKS),
        benchmark_tasks: downstream(&point_mass_wind::TASKS),
        reward_free_task: REWARD_FREE,
        action_repeat: 1,
        episode_length: 100,
        feature: None,
        build: build_toy,
    },
    Domain {
        name: pendulum::NAME,
        suite: Suite::Native,
        tasks: downstream(&pendulum::TASKS),
        benchmark_tasks: downstream(&pendulum::TASKS),
        reward_free_task: REWARD_FREE,
        action_repeat: 4,
        episode_length: 1000,
        feature: None,
        build: build_pendulum,
    },
    Domain {
        name: cartpole::NAME,
        suite: Suite::Native,
        tasks: downstream(&cartpole::TASKS),
        benchmark_tasks: &["balance", "swingup"],
        reward_free_task: REWARD_FREE,
        action_repeat: 8,
        episode_length: 1000,
        feature: None,
        build: build_cartpole,
    },
    Domain {
        name: reacher::NAME,
        suite: Suite::Native,
        tasks: downstream(&reach::TASKS),
        benchmark_tasks: downstream(&reach::TASKS),
        reward_free_task: REWARD_FREE,
        action_repeat: 4,
        episode_length: 1000,
        feature: None,
        build: build_reacher,
    },
    Domain {
        name: point_mass::NAME,
        suite: Suite::Native,
        tasks: downstream(&reach::TASKS),
        benchmark_tasks: downstream(&reach::TASKS),
        reward_free_task: REWARD_FREE,
        action_repeat: 4,
        episode_length: 1000,
        feature: None,
        build: build_point_mass,
    },
    Domain {
        name: "walker",
        suite: Suite::Urlb,
        tasks: WALKER_TASKS,
        benchmark_tasks: WALKER_TASKS,
        reward_free_task: REWARD_FREE,
        action_repeat: 2,
        episode_length: 1000,
        feature: Some("mujoco"),
        build: build_mujoco,
    },
    Domain {
        name: "quadruped",
        suite: Suite::Urlb,
        tasks: QUADRUPED_TASKS,
        benchmark_tasks: QUADRUPED_TASKS,
        reward_free_task: REWARD_FREE,
        action_repeat: 4,
        episode_length: 1000,
        feature: Some("mujoco"),
        build: build_mujoco,
    },
    Domain {
        name: "jaco",
        suite: Suite::Urlb,
        tasks: JACO_TASKS,
        benchmark_tasks: JACO_TASKS,
        reward_free_task: REWARD_FREE,
        action_repeat: 2,
        episode_length: 250,
        feature: Some("mujoco"),
        build: build_mujoco,
    },
    Domain {
        name: "humanoid",
        suite: Suite::Humanoid,
        tasks: HUMANOID_TASKS,
        benchmark_tasks: HUMANOID_TASKS,
        reward_free_task: REWARD_FREE,
        action_repeat: 2,
        episode_length: 1000,
        feature: Some("mujoco"),
        build: build_mujoco,
    },
    Domain {
        name: "swimmer",
        suite: Suite::ModelAccuracy,
        tasks: SWIMMER_TASKS,
        benchmark_tasks: SWIMMER_TASKS,
        reward_free_task: REWARD_FREE,
        action_repeat: 1,
        episode_length: 1000,
        feature: Some("mujoco"),
        build: build_mujoco,
    },
];

/// Every domain of the registry, in the order `midl envs list` prints them; the MuJoCo rows
/// are here in every build (see [`Domain::available`]).
pub fn domains() -> &'static [Domain] {
    &DOMAINS
}

/// The domain called `name`, or an error naming `env.domain`, the value and every domain
/// (with the closest name when one is close).
pub fn find(name: &str) -> Result<&'static Domain> {
    DOMAINS.iter().find(|d| d.name == name).ok_or_else(|| {
        let names: Vec<&str> = DOMAINS.iter().map(|d| d.name).collect();
        Error::config(
            "env.domain",
            name,
            format!(
                "must be one of {}{}",
                names.join(", "),
                did_you_mean(name, &names)
            ),
        )
    })
}

impl Domain {
    /// Whether this build of midl-envs can build the domain (its feature, if any, is on).
    pub fn available(&self) -> bool {
        match self.feature {
            None => true,
            Some("mujoco") => cfg!(feature = "mujoco"),
            Some(_) => false,
        }
    }

    /// Every task the domain accepts: the reward-free task, then the downstream tasks, in the
    /// order of its environment's `spec().tasks`.
    pub fn all_tasks(&self) -> impl Iterator<Item = &'static str> {
        std::iter::once(self.reward_free_task).chain(self.tasks.iter().copied())
    }

    /// Builds the environment `request` asks for (module docs), under its time limit and
    /// action repeat, with the task selected.
    ///
    /// # Errors
    /// Each is one sentence naming the key: [`Error::Unavailable`] for a domain whose feature
    /// is off (how to turn it on) or whose model files are missing; [`Error::InvalidConfig`]
    /// for `env.task` (with the domain's tasks), `env.episode_length` and `env.action_repeat`
    /// below 1, an option key of the domain's config (`env.winds`, with what it accepts) or a
    /// value its config refuses.
    pub fn build(&self, request: &EnvRequest) -> Result<Box<dyn Env>> {
        Ok(self.build_resolved(request)?.0.env)
    }

    /// `request` with every default filled in: the task, the episode length, the action repeat
    /// and every option of the domain's config struct, so that a run can write down the whole
    /// environment it ran. Building the result gives the same environment. The errors are
    /// [`build`](Domain::build)'s (it builds the environment to check the request).
    pub fn resolve(&self, request: &EnvRequest) -> Result<EnvRequest> {
        let (built, build) = self.build_resolved(request)?;
        Ok(EnvRequest {
            task: Some(build.0.to_owned()),
            episode_length: Some(build.1),
            action_repeat: Some(build.2),
            options: built.options,
        })
    }

    /// [`build`](Domain::build), also returning the resolved options and the (task, episode
    /// length, action repeat) it used.
    fn build_resolved<'a>(
        &self,
        request: &'a EnvRequest,
    ) -> Result<(Built, (&'a str, usize, usize))> {
        if !self.available() {
            return Err(needs_feature(self));
        }
        let task = request.task.as_deref().unwrap_or(self.reward_free_task);
        if !self.all_tasks().any(|t| t == task) {
            let tasks: Vec<&str> = self.all_tasks().collect();
            return Err(Error::config(
                "env.task",
                task,
                format!(
                    "must be one of {} ({}'s tasks){}",
                    tasks.join(", "),
                    self.name,
                    did_you_mean(task, &tasks)
                ),
            ));
        }
        let episode_length = request.episode_length.unwrap_or(self.episode_length);
        let action_repeat = request.action_repeat.unwrap_or(self.action_repeat);
        for (key, value) in [
            ("env.episode_length", episode_length),
            ("env.action_repeat", action_repeat),
        ] {
            if value == 0 {
                return Err(Error::config(key, value, "must be at least 1"));
            }
        }
        for key in ["task", "episode_length", "action_repeat"] {
            if let Some(value) = request.options.get(key) {
                return Err(Error::InvalidConfig {
                    key: format!("env.{key}"),
                    value: value.to_string(),
                    reason: "is a field of the request, not one of the domain's options".into(),
                });
            }
        }
        let built = (self.build)(&Build {
            domain: self,
            task,
            episode_length,
            action_repeat,
            options: &request.options,
        })?;
        Ok((built, (task, episode_length, action_repeat)))
    }
}

/// The error for a domain whose feature this build lacks, saying how to get it.
fn needs_feature(domain: &Domain) -> Error {
    let feature = domain.feature.unwrap_or_default();
    Error::Unavailable {
        domain: domain.name.to_owned(),
        reason: format!(
            "it needs the `{feature}` feature, which this build lacks; run `cargo xtask \
             setup-{feature}`, then build with `--features {feature}` (the `midl` binary: \
             `--features midl-cli/{feature}`)"
        ),
    }
}

/// `" (did you mean `x`?)"` for the candidate closest to `name` in edit distance, when it is
/// within a third of the name's length (at least 2); empty otherwise.
fn did_you_mean(name: &str, candidates: &[&str]) -> String {
    let limit = (name.chars().count() / 3).max(2);
    candidates
        .iter()
        .map(|c| (edit_distance(name, c), *c))
        .filter(|&(d, _)| d <= limit)
        .min_by_key(|&(d, _)| d)
        .map(|(_, c)| format!(" (did you mean `{c}`?)"))
        .unwrap_or_default()
}

/// Levenshtein distance between `a` and `b`, in characters.
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut diagonal = row[0];
        row[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let next = (diagonal + usize::from(ca != cb))
                .min(row[j] + 1)
                .min(row[j + 1] + 1);
            diagonal = row[j + 1];
            row[j + 1] = next;
        }
    }
    row[b.len()]
}

/// The request's options read into the domain's config struct `T`. An error names the key
/// (`env.winds`) and its value: each key is read alone first, which every config struct
/// allows since all its fields have defaults, so the key at fault is the one that fails.
fn options<T: DeserializeOwned>(options: &toml::Table) -> Result<T> {
    let read = |table: toml::Table| toml::Value::Table(table).try_into::<T>();
    read(options.clone()).map_err(|whole| {
        for (key, value) in options {
            let single = toml::Table::from_iter([(key.clone(), value.clone())]);
            if let Err(e) = read(single) {
                return Error::InvalidConfig {
                    key: format!("env.{key}"),
                    value: value.to_string(),
                    reason: e.message().to_owned(),
                };
            }
        }
        Error::InvalidConfig {
            key: "env".into(),
            value: toml::Value::Table(options.clone()).to_string(),
            reason: whole.message().to_owned(),
        }
    })
}

/// A domain config's own error with its key put under `env.`, as a config file writes it.
fn under_env(err: Error) -> Error {
    match err {
        Error::InvalidConfig { key, value, reason } => Error::InvalidConfig {
            key: format!("env.{key}"),
            value,
            reason,
        },
        other => other,
    }
}

fn build_toy(b: &Build) -> Result<Built> {
    let config = PointMassWindConfig {
        task: b.task.to_owned(),
        episode_length: b.episode_length,
        ..options(b.options)?
    };
    let env = config.make().map_err(under_env)?;
    // Without repeats the toy is exactly the environment the state-space loop has always run.
    let env: Box<dyn Env> = match b.action_repeat {
        1 => Box::new(env),
        n => Box::new(ActionRepeat::new(env, n)),
    };
    Ok(Built {
        env,
        options: resolved_options(&config),
    })
}

/// The build function of a native domain: its config from the options, the request's task,
/// episode length and action repeat, then its own `make` (a time limit under an action
/// repeat).
macro_rules! native {
    ($name:ident, $config:ident) => {
        fn $name(b: &Build) -> Result<Built> {
            let config = $config {
                task: b.task.to_owned(),
                episode_length: b.episode_length,
                action_repeat: b.action_repeat,
                ..options(b.options)?
            };
            Ok(Built {
                env: Box::new(config.make().map_err(under_env)?),
                options: resolved_options(&config),
            })
        }
    };
}

native!(build_pendulum, PendulumConfig);
native!(build_cartpole, CartpoleConfig);
native!(build_reacher, ReacherConfig);
native!(build_point_mass, PointMassConfig);

/// The MuJoCo domains take no options.
#[cfg(feature = "mujoco")]
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct NoOptions {}

/// A DeepMind Control (or Gymnasium) domain: [`crate::mujoco::make`] with its first task,
/// [`RewardFree`] over it, the task selected, then the time limit (at most dm_control's own)
/// under the action repeat.
#[cfg(feature = "mujoco")]
fn build_mujoco(b: &Build) -> Result<Built> {
    use crate::mujoco::{self, MujocoError};
    use crate::{RewardFree, TimeLimit};

    let NoOptions {} = options(b.options)?;
    let name = b.domain.name;
    let primal = b.domain.tasks[0];
    let env = mujoco::make(name, primal).map_err(|e| match e {
        MujocoError::Env(e) => e,
        other => Error::Unavailable {
            domain: name.to_owned(),
            reason: other.to_string(),
        },
    })?;
    let limit = env.spec().time_limit.unwrap_or(usize::MAX);
    if b.episode_length > limit {
        return Err(Error::config(
            "env.episode_length",
            b.episode_length,
            format!("must be at most {limit}, the time limit of a {name} episode in dm_control"),
        ));
    }
    let mut env = RewardFree::new(env, primal)?;
    env.set_task(b.task)?;
    Ok(Built {
        env: Box::new(ActionRepeat::new(
            TimeLimit::new(env, b.episode_length),
            b.action_repeat,
        )),
        options: toml::Table::new(),
    })
}

/// Without the feature [`Domain::build`] refuses the MuJoCo rows before getting here.
#[cfg(not(feature = "mujoco"))]
fn build_mujoco(b: &Build) -> Result<Built> {
    Err(needs_feature(b.domain))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::contract::check_env_contract_within;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn request(task: &str) -> EnvRequest {
        EnvRequest {
            task: Some(task.to_owned()),
            ..EnvRequest::default()
        }
    }

    /// A request with the domain's options given as TOML text.
    fn with_options(task: &str, toml_text: &str) -> EnvRequest {
        EnvRequest {
            options: toml_text.parse().unwrap(),
            ..request(task)
        }
    }

    fn err(domain: &str, request: &EnvRequest) -> String {
        find(domain)
            .and_then(|d| d.build(request))
            .map(|env| panic!("{domain}: {request:?} built {}", env.spec().name))
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn names_are_unique_and_rows_are_consistent() {
        let names: Vec<&str> = domains().iter().map(|d| d.name).collect();
        for (i, name) in names.iter().enumerate() {
            assert!(!names[..i].contains(name), "`{name}` is listed twice");
            assert_eq!(find(name).unwrap().name, *name);
        }
        for d in domains() {
            assert_eq!(d.reward_free_task, REWARD_FREE);
            assert!(
                !d.tasks.is_empty() && !d.tasks.contains(&REWARD_FREE),
                "{}",
                d.name
            );
            for t in d.benchmark_tasks {
                assert!(d.tasks.contains(t), "{}: benchmark task `{t}`", d.name);
            }
            assert!(d.action_repeat >= 1 && d.episode_length >= 1, "{}", d.name);
            let json = toml::Value::try_from(d.suite).unwrap();
            assert_eq!(json.as_str(), Some(d.suite.name()));
            let on_mujoco = matches!(
                d.suite,
                Suite::Urlb | Suite::Humanoid | Suite::ModelAccuracy
            );
            assert_eq!(d.feature, on_mujoco.then_some("mujoco"), "{}", d.name);
        }
        // The paper's H.5 on the DeepMind Control domains.
        let repeat = |n: &str| find(n).unwrap().action_repeat;
        assert_eq!(
            (repeat("walker"), repeat("quadruped"), repeat("jaco")),
            (2, 4, 2)
        );
        assert_eq!(repeat("point_mass_wind"), 1);
    }

    /// Every domain this build can make builds with each of its tasks and has the row's time
    /// limit, meets the env contract (whose task check selects every task in turn), and its
    /// reward-free task returns 0 in every step.
    #[test]
    fn every_domain_builds_with_every_task_and_meets_the_contract() {
        let mut built = 0;
        for d in domains().iter().filter(|d| d.available()) {
            let tasks: Vec<&str> = d.all_tasks().collect();
            // Short episodes, so that the contract reaches the time limit in a few steps.
            let short = |task: &str| EnvRequest {
                episode_length: Some(40),
                ..request(task)
            };
            for task in d.all_tasks() {
                let env = d.build(&short(task)).unwrap();
                assert_eq!(env.spec().tasks, tasks, "{}", d.name);
                assert_eq!(env.task(), task);
                assert_eq!(
                    env.spec().time_limit,
                    Some(40usize.div_ceil(d.action_repeat))
                );
                built += 1;
            }
            // Three episodes or more per seed.
            check_env_contract_within(|| d.build(&short(REWARD_FREE)).unwrap(), 3 * 40);
            let mut env = d.build(&EnvRequest::default()).unwrap();
            assert_eq!(env.task(), REWARD_FREE, "{}", d.name);
            assert_eq!(
                env.spec().time_limit,
                Some(d.episode_length.div_ceil(d.action_repeat)),
                "{}",
                d.name
            );
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            let mut obs = vec![0.0; env.obs_dim()];
            env.reset(&mut rng, &mut obs).unwrap();
            let action_spec = env.spec().action.clone();
            let mut action = vec![0.0; env.action_dim()];
            for step in 0..300 {
                for (i, a) in action.iter_mut().enumerate() {
                    *a = rng.random_range(action_spec.low[i]..=action_spec.high[i]);
                }
                let out = env.step(&action, &mut obs).unwrap();
                assert_eq!(out.reward, 0.0, "{} step {step}", d.name);
                if out.done() {
                    env.reset(&mut rng, &mut obs).unwrap();
                }
            }
        }
        let natives: usize = domains()
            .iter()
            .filter(|d| d.feature.is_none())
            .map(|d| 1 + d.tasks.len())
            .sum();
        assert!(built >= natives, "{built} builds");
    }

    #[test]
    fn defaults_are_the_domain_configs_own() {
        // The toy with nothing asked is exactly its config's environment.
        let toy = find("point_mass_wind")
            .unwrap()
            .build(&EnvRequest::default())
            .unwrap();
        let plain = PointMassWindConfig::default().make().unwrap();
        assert_eq!(toy.spec(), plain.spec());
        // The native rows' episode lengths are their configs' defaults.
        let lengths = [
            ("pendulum", PendulumConfig::default().episode_length),
            ("cartpole", CartpoleConfig::default().episode_length),
            ("reacher", ReacherConfig::default().episode_length),
            ("point_mass", PointMassConfig::default().episode_length),
            (
                "point_mass_wind",
                PointMassWindConfig::default().episode_length,
            ),
        ];
        for (name, length) in lengths {
            assert_eq!(find(name).unwrap().episode_length, length, "{name}");
        }
        // Options reach the config: a wider action bound is the spec's.
        let wide = find("point_mass_wind")
            .unwrap()
            .build(&with_options(
                "reach_origin",
                "action_bound = 0.5\ninit_low = [0.0, 0.0]",
            ))
            .unwrap();
        assert_eq!(wide.spec().action.high, [0.5, 0.5]);
        let repeated = find("point_mass_wind")
            .unwrap()
            .build(&EnvRequest {
                action_repeat: Some(3),
                episode_length: Some(10),
                ..EnvRequest::default()
            })
            .unwrap();
        assert_eq!(repeated.spec().time_limit, Some(4));
    }

    #[test]
    fn a_config_table_builds_and_round_trips() {
        let text = r#"
            domain = "cartpole"
            task = "swingup"
            action_repeat = 2
            rail = "inelastic"
        "#;
        let config: EnvConfig = toml::from_str(text).unwrap();
        assert_eq!(config.domain, "cartpole");
        assert_eq!(config.request.task.as_deref(), Some("swingup"));
        assert_eq!(config.request.episode_length, None);
        assert_eq!(config.request.options.keys().collect::<Vec<_>>(), ["rail"]);
        let env = config.build().unwrap();
        assert_eq!(env.spec().time_limit, Some(500));
        let back: EnvConfig = toml::from_str(&toml::to_string(&config).unwrap()).unwrap();
        assert_eq!(back, config);
        // Resolved, every key is written out, and the result builds the same environment.
        let full = config.resolve().unwrap();
        assert_eq!(full.request.episode_length, Some(1000));
        assert_eq!(full.request.action_repeat, Some(2));
        let keys: Vec<&String> = full.request.options.keys().collect();
        assert_eq!(keys, ["hinge_damping", "rail", "slider_damping"]);
        assert_eq!(full.request.options["rail"].as_str(), Some("inelastic"));
        assert_eq!(full.resolve().unwrap(), full);
        assert_eq!(full.build().unwrap().spec(), env.spec());
        for d in domains().iter().filter(|d| d.available()) {
            let full = d.resolve(&EnvRequest::default()).unwrap();
            assert_eq!(full.task.as_deref(), Some(REWARD_FREE));
            assert_eq!(d.resolve(&full).unwrap(), full, "{}", d.name);
        }
        let toy = find("point_mass_wind")
            .unwrap()
            .resolve(&EnvRequest::default())
            .unwrap();
        assert!(toy.options.contains_key("winds") && !toy.options.contains_key("task"));
    }

    #[test]
    fn bad_requests_name_the_key_the_value_and_what_is_allowed() {
        let domains: Vec<&str> = domains().iter().map(|d| d.name).collect();
        let unknown = find("cartpol").unwrap_err().to_string();
        assert_eq!(
            unknown,
            format!(
                "invalid config value `env.domain` = \"cartpol\": must be one of {} (did you \
                 mean `cartpole`?)",
                domains.join(", ")
            )
        );
        assert!(!find("gridworld")
            .unwrap_err()
            .to_string()
            .contains("did you mean"));
        let cases = [
            (
                "cartpole",
                request("swing_up"),
                "invalid config value `env.task` = \"swing_up\": must be one of reward_free, \
                 balance, balance_sparse, swingup, swingup_sparse (cartpole's tasks) (did you \
                 mean `swingup`?)",
            ),
            (
                "point_mass_wind",
                with_options("reward_free", "windz = [[0.2, 0.2]]"),
                "invalid config value `env.windz` = [[0.2, 0.2]]: unknown field `windz`, expected \
                 one of `winds`, `action_bound`, `episode_length`, `init_low`, `init_high`, \
                 `arena_half_width`, `task`",
            ),
            (
                "point_mass_wind",
                with_options("reward_free", "action_bound = 0.5\nwinds = 3"),
                "invalid config value `env.winds` = 3: invalid type: integer `3`, expected a \
                 sequence",
            ),
            (
                "point_mass_wind",
                with_options("reward_free", "winds = [[0.2, 0.2]]"),
                "invalid config value `env.winds` = [[0.2, 0.2]]: `winds` needs exactly four \
                 [wx, wy] pairs (quadrants I, II, III, IV), got 1",
            ),
            (
                "point_mass_wind",
                with_options("reward_free", "action_bound = -1.0"),
                "invalid config value `env.action_bound` = -1.0: must be positive and finite",
            ),
            (
                "reacher",
                with_options("reward_free", "task = \"reach_top_left\""),
                "invalid config value `env.task` = \"reach_top_left\": is a field of the \
                 request, not one of the domain's options",
            ),
            (
                "pendulum",
                EnvRequest {
                    episode_length: Some(0),
                    ..EnvRequest::default()
                },
                "invalid config value `env.episode_length` = 0: must be at least 1",
            ),
            (
                "point_mass",
                EnvRequest {
                    action_repeat: Some(0),
                    ..EnvRequest::default()
                },
                "invalid config value `env.action_repeat` = 0: must be at least 1",
            ),
        ];
        for (domain, request, expected) in cases {
            assert_eq!(err(domain, &request), expected, "{domain}");
        }
    }

    #[cfg(not(feature = "mujoco"))]
    #[test]
    fn without_the_feature_the_mujoco_rows_are_listed_and_say_how_to_get_them() {
        for name in ["walker", "quadruped", "jaco", "humanoid", "swimmer"] {
            let d = find(name).unwrap();
            assert!(!d.available());
            let e = err(name, &request("reward_free"));
            assert_eq!(
                e,
                format!(
                    "`env.domain` = \"{name}\" cannot be built: it needs the `mujoco` feature, \
                     which this build lacks; run `cargo xtask setup-mujoco`, then build with \
                     `--features mujoco` (the `midl` binary: `--features midl-cli/mujoco`)"
                )
            );
            // Before anything else is checked.
            assert_eq!(err(name, &request("no_such_task")), e);
        }
    }

    #[cfg(feature = "mujoco")]
    #[test]
    fn mujoco_rows_agree_with_the_mujoco_domains() {
        for info in crate::mujoco::domains() {
            let d = find(info.name).unwrap();
            assert!(d.available());
            assert_eq!(d.tasks, info.tasks, "{}", d.name);
            assert_eq!(d.episode_length, info.episode_steps(), "{}", d.name);
            let env = d.build(&request("reward_free")).unwrap();
            assert_eq!(env.obs_dim(), info.obs_dim);
            assert_eq!(env.action_dim(), info.action_dim);
        }
        let mujoco_rows = domains().iter().filter(|d| d.feature.is_some()).count();
        assert_eq!(mujoco_rows, crate::mujoco::domains().len());
        assert_eq!(
            err(
                "walker",
                &EnvRequest {
                    episode_length: Some(1001),
                    ..EnvRequest::default()
                }
            ),
            "invalid config value `env.episode_length` = 1001: must be at most 1000, the time \
             limit of a walker episode in dm_control"
        );
        assert_eq!(
            err("jaco", &with_options("reward_free", "timestep = 0.01")),
            "invalid config value `env.timestep` = 0.01: unknown field `timestep`, there are no \
             fields"
        );
        assert!(err("humanoid", &request("jog")).contains("must be one of reward_free, stand"));
    }
}
