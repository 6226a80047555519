//! A run's environment from its `[env]` table, through midl-envs' registry: pretraining runs the
//! domain's reward-free task, finetuning the configured task (by default the domain's first).

use midl_envs::registry::{self, Domain, EnvRequest};
use midl_envs::Env;

use crate::config::EnvConfig;
use crate::trainer::Phase;
use crate::{Error, Result};

/// The registry's row of the configured domain.
///
/// # Errors
/// For a domain the registry does not have, listing them.
pub fn domain(cfg: &EnvConfig) -> Result<&'static Domain> {
    registry::find(&cfg.domain).map_err(env_key)
}

/// The task a run of `phase` runs: the domain's reward-free task when pretraining; when
/// finetuning `env.task`, or the domain's first task.
///
/// # Errors
/// For an unknown domain, or a finetuning run on the reward-free task.
pub fn task(cfg: &EnvConfig, phase: Phase) -> Result<String> {
    let d = domain(cfg)?;
    Ok(match phase {
        Phase::Pretrain => d.reward_free_task.to_owned(),
        Phase::Finetune => {
            let task = cfg.task.clone().unwrap_or_else(|| {
                d.tasks
                    .first()
                    .copied()
                    .unwrap_or(d.reward_free_task)
                    .into()
            });
            if task == d.reward_free_task {
                return Err(Error::config(
                    "env.task",
                    format!(
                        "`{task}` has no reward to finetune on; choose one of {}",
                        d.tasks.join(", ")
                    ),
                ));
            }
            task
        }
    })
}

/// Environment steps per agent step: `env.action_repeat`, or the domain's.
///
/// # Errors
/// For an unknown domain.
pub fn action_repeat(cfg: &EnvConfig) -> Result<usize> {
    Ok(cfg.action_repeat.unwrap_or(domain(cfg)?.action_repeat))
}

/// Agent steps per episode (the episode length over the action repeat, rounded up).
///
/// # Errors
/// For an unknown domain.
pub fn episode_agent_steps(cfg: &EnvConfig, phase: Phase) -> Result<usize> {
    let _ = phase;
    let d = domain(cfg)?;
    let length = cfg.episode_length.unwrap_or(d.episode_length);
    Ok(length.div_ceil(action_repeat(cfg)?))
}

/// Builds the environment of a run of `phase` (see the [module docs](self)); with `unit`, its
/// actions are rescaled to `[-1, 1]` where its bounds are others (what a backbone with a policy
/// and a planner acts in).
///
/// # Errors
/// A key the registry or the domain refuses, named as `env.KEY`.
pub fn make(cfg: &EnvConfig, phase: Phase, unit: bool) -> Result<Box<dyn Env>> {
    let request = EnvRequest {
        task: Some(task(cfg, phase)?),
        episode_length: cfg.episode_length,
        action_repeat: cfg.action_repeat,
        options: cfg.options.clone(),
    };
    // The domain is named too: a key of one domain's options is unknown to another.
    let env = domain(cfg)?.build(&request).map_err(|e| match env_key(e) {
        Error::InvalidConfig { key, reason } => Error::config(
            key,
            format!("{reason} (the options of domain `{}`)", cfg.domain),
        ),
        other => other,
    })?;
    let a = &env.spec().action;
    let unit_bounds = a.high.iter().all(|&h| h == 1.0) && a.low.iter().all(|&l| l == -1.0);
    if unit && !unit_bounds {
        return Ok(Box::new(
            midl_envs::RescaleAction::new(env).map_err(env_key)?,
        ));
    }
    Ok(env)
}

/// An environment error; a config error keeps the key the registry named (`env.winds`).
pub(crate) fn env_key(err: midl_envs::Error) -> Error {
    match err {
        midl_envs::Error::InvalidConfig { key, value, reason } => {
            let key = if key.starts_with("env.") {
                key
            } else {
                format!("env.{key}")
            };
            Error::config(key, format!("{value} {reason}"))
        }
        other => Error::Env(other),
    }
}
