//! A latent run's folder: [`run_latent_pretrain`] and [`run_latent_finetune`] write
//! `config.toml` (resolved, with the TOLD actually built), `metrics.csv` (a row per episode, as
//! the run goes), `model.safetensors` and `target.safetensors` (TOLD's online and target
//! parameters, PyTorch names) and `result.json`.

use std::path::Path;

use crate::checkpoint::DIR as CHECKPOINT_DIR;
use midl_core::checkpoint;
use midl_core::rng::Seeds;
use midl_models::Told;
use serde::{Deserialize, Serialize};

use super::config::{LatentConfig, LatentMethod};
use super::train::{LatentRow, LatentTrainer, Phase};
use crate::output::RunDir;
use crate::run::{MetricsFile, RunControl};
use crate::{Error, Result};

/// What `result.json` of a latent run holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LatentResult {
    /// `pretrain` or `finetune`.
    pub phase: String,
    /// `midl`, `ump` or `oracle`.
    pub method: String,
    /// The domain and task.
    pub domain: String,
    /// The task (`reward_free` when pretraining).
    pub task: String,
    /// The run's seed.
    pub seed: u64,
    /// Environment steps done.
    pub steps: usize,
    /// Training episodes done.
    pub episodes: usize,
    /// The pretraining run a finetuning run started from (its folder as given), if any.
    pub pretrained_from: Option<String>,
    /// Returns of the evaluation episodes at the end of a finetuning run (none when
    /// pretraining).
    pub eval_returns: Vec<f64>,
    /// Their mean (NaN-free: absent when pretraining).
    pub eval_return: Option<f64>,
    /// Wall time of the run in seconds.
    pub seconds: f64,
}

/// `launch.json`: what a resume needs to restart a run killed before its first checkpoint.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Launch {
    phase: String,
    pretrained_from: Option<String>,
}

/// Runs `trainer` to the end (or `control`'s stop), writing rows as episodes end and
/// checkpoints as they fall due; `false` when stopped early.
fn drive(
    trainer: &mut LatentTrainer,
    dir: &RunDir,
    metrics: &mut MetricsFile,
    control: RunControl,
) -> Result<bool> {
    let total = trainer.total_steps();
    let mut progress = crate::run::Progress::new(control.progress, trainer.env_steps(), total);
    let mut last_return = trainer.rows().last().map(|r| r.episode_return);
    loop {
        if let Some(stop) = control.stop_after {
            if trainer.env_steps() >= stop {
                return Ok(false);
            }
        }
        if let Some(row) = trainer.step()? {
            metrics.append_line(&row.to_csv())?;
            last_return = Some(row.episode_return);
            if trainer.is_done() {
                break;
            }
            if trainer.checkpoint_due() {
                metrics.sync()?;
                trainer.save_checkpoint(dir.path(), metrics.bytes)?;
            }
        }
        if let Some(p) = &mut progress {
            p.update(trainer.env_steps().min(total), last_return);
        }
    }
    if let Some(p) = &mut progress {
        p.update(total, last_return);
        p.finish();
    }
    Ok(true)
}

/// Creates the folder once everything accepted its settings, and writes the resolved config.
fn prepare(config: &LatentConfig, launch: &Launch, out: &Path) -> Result<(RunDir, MetricsFile)> {
    let dir = RunDir::create(out)?;
    for stale in [CHECKPOINT_DIR, "checkpoint.old", "checkpoint.tmp"] {
        let path = out.join(stale);
        if path.exists() {
            std::fs::remove_dir_all(&path).map_err(|source| Error::Io { path, source })?;
        }
    }
    let json = serde_json::to_string_pretty(launch).expect("a launch record serialises");
    dir.write("launch.json", json.as_bytes())?;
    let result = out.join("result.json");
    if result.exists() {
        std::fs::remove_file(&result).map_err(|source| Error::Io {
            path: result.clone(),
            source,
        })?;
    }
    dir.write("config.toml", config.to_toml().as_bytes())?;
    let metrics = MetricsFile::create(&out.join("metrics.csv"), LatentRow::HEADER)?;
    Ok((dir, metrics))
}

fn save_model(told: &Told, dir: &RunDir) -> Result<()> {
    let meta = checkpoint::Metadata::new();
    checkpoint::save(told.store(), dir.path().join("model.safetensors"), &meta)?;
    checkpoint::save(
        told.target_store(),
        dir.path().join("target.safetensors"),
        &meta,
    )?;
    Ok(())
}

fn obs_action_dims(config: &LatentConfig) -> Result<(usize, usize)> {
    let env = config.env.make()?;
    Ok((env.spec().observation.dim(), env.spec().action.dim()))
}

/// Pretrains (Algorithm 1) on `config.env`'s task (normally `reward_free`) and writes the
/// folder `out`. `Ok(None)` when `control` stopped the run early.
///
/// # Errors
/// A config error (before anything is written), a training failure, an output file that cannot
/// be written.
pub fn run_latent_pretrain(
    config: &LatentConfig,
    out: &Path,
    control: RunControl,
) -> Result<Option<LatentResult>> {
    config.validate()?;
    let mut config = config.clone();
    config.resolve_method(config.method);
    let (obs_dim, action_dim) = obs_action_dims(&config)?;
    let told = config.build_told(obs_dim, action_dim, &Seeds::new(config.seed).child("told"))?;
    let trainer = LatentTrainer::new(&config, Phase::Pretrain, config.method, told)?;
    let launch = Launch {
        phase: "pretrain".into(),
        pretrained_from: None,
    };
    let (dir, metrics) = prepare(&config, &launch, out)?;
    complete(trainer, &config, &launch, dir, metrics, control)
}

/// Drives `trainer` to its end and writes what a finished run writes: for finetuning the
/// evaluation episodes first; then the model files and `result.json`.
fn complete(
    mut trainer: LatentTrainer,
    config: &LatentConfig,
    launch: &Launch,
    dir: RunDir,
    mut metrics: MetricsFile,
    control: RunControl,
) -> Result<Option<LatentResult>> {
    if !drive(&mut trainer, &dir, &mut metrics, control)? {
        return Ok(None);
    }
    let eval_returns = match trainer.phase() {
        Phase::Finetune => trainer.evaluate(config.train.eval_episodes)?,
        Phase::Pretrain => Vec::new(),
    };
    save_model(trainer.told(), &dir)?;
    let eval_return = (!eval_returns.is_empty())
        .then(|| eval_returns.iter().sum::<f64>() / eval_returns.len() as f64);
    let result = LatentResult {
        phase: launch.phase.clone(),
        method: config.method.name().into(),
        domain: config.env.domain.clone(),
        task: config.env.task.clone(),
        seed: config.seed,
        steps: trainer.env_steps(),
        episodes: trainer.rows().len(),
        pretrained_from: launch.pretrained_from.clone(),
        eval_returns,
        eval_return,
        seconds: trainer.seconds(),
    };
    write_result(&dir, &result)?;
    Ok(Some(result))
}

fn write_result(dir: &RunDir, result: &LatentResult) -> Result<()> {
    let text = serde_json::to_string_pretty(result).expect("a result serialises");
    dir.write("result.json", text.as_bytes())?;
    Ok(())
}

/// The parameters TOLD re-learns for a task: the reward head and both Q functions (online and
/// target). Everything else (encoder, members, gate, policy `π(·|z')`) comes from pretraining.
fn is_task_head(name: &str) -> bool {
    ["reward.", "q1.", "q2."]
        .iter()
        .any(|p| name.starts_with(p))
}

/// Copies the task heads' values of `src` into `dst` (the same layout).
fn copy_task_heads(src: &midl_core::ParamStore<f32>, dst: &mut midl_core::ParamStore<f32>) {
    let ids: Vec<_> = dst.ids().collect();
    for id in ids {
        if is_task_head(dst.name(id)) {
            let sid = src.id(dst.name(id)).expect("the same layout");
            *dst.value_mut(id) = src.value(sid).clone();
        }
    }
}

/// The pretrained model of the run in `from` for finetuning: its TOLD config and method, and a
/// TOLD with its encoder, members, gate and policy, and fresh task heads drawn from `seeds`.
fn load_pretrained(
    from: &Path,
    obs_dim: usize,
    action_dim: usize,
    seeds: &Seeds,
) -> Result<(LatentConfig, Told)> {
    let read = |name: &str| {
        let path = from.join(name);
        std::fs::read_to_string(&path).map_err(|source| Error::Io { path, source })
    };
    let pre = LatentConfig::load(&read("config.toml")?, &[]).map_err(|e| Error::Checkpoint {
        path: from.join("config.toml"),
        reason: format!("it is not a latent run's config: {e}"),
    })?;
    let result: LatentResult =
        serde_json::from_str(&read("result.json")?).map_err(|e| Error::Checkpoint {
            path: from.join("result.json"),
            reason: format!("it is not a finished latent run's result: {e}"),
        })?;
    if result.phase != "pretrain" {
        return Err(Error::Checkpoint {
            path: from.join("result.json"),
            reason: "it is not a pretraining run".into(),
        });
    }
    let mut told = pre.build_told(obs_dim, action_dim, seeds)?;
    checkpoint::load(told.store_mut(), from.join("model.safetensors"))?;
    checkpoint::load(told.target_store_mut(), from.join("target.safetensors"))?;
    let fresh = pre.build_told(obs_dim, action_dim, seeds)?;
    copy_task_heads(fresh.store(), told.store_mut());
    copy_task_heads(fresh.target_store(), told.target_store_mut());
    Ok((pre, told))
}

/// Finetunes (Algorithm 2) on `config.env`'s task, from the pretraining run in `from` or, with
/// `None`, as the Oracle (TD-MPC from scratch with one member), and writes the folder `out`;
/// ends with `config.train.eval_episodes` evaluation episodes. `Ok(None)` when `control`
/// stopped the run early.
///
/// # Errors
/// A config error or an unreadable pretraining folder (before anything is written), a
/// training failure, an output file that cannot be written.
pub fn run_latent_finetune(
    config: &LatentConfig,
    from: Option<&Path>,
    out: &Path,
    control: RunControl,
) -> Result<Option<LatentResult>> {
    config.validate()?;
    let mut config = config.clone();
    let (obs_dim, action_dim) = obs_action_dims(&config)?;
    let seeds = Seeds::new(config.seed).child("told");
    let told = match from {
        Some(from) => {
            let (pre, told) = load_pretrained(from, obs_dim, action_dim, &seeds)?;
            config.told = pre.told;
            config.ensemble = pre.ensemble;
            config.matching = pre.matching;
            config.matching_settings = pre.matching_settings;
            config.method = pre.method;
            told
        }
        None => {
            config.method = LatentMethod::Oracle;
            config.resolve_method(LatentMethod::Oracle);
            config.build_told(obs_dim, action_dim, &seeds)?
        }
    };
    let trainer = LatentTrainer::new(&config, Phase::Finetune, config.method, told)?;
    let launch = Launch {
        phase: "finetune".into(),
        pretrained_from: from.map(|p| p.display().to_string()),
    };
    let (dir, metrics) = prepare(&config, &launch, out)?;
    complete(trainer, &config, &launch, dir, metrics, control)
}

/// Continues the killed latent run in `out` from its `config.toml`, `launch.json` and newest
/// complete checkpoint, or from the start if it was killed before its first checkpoint.
/// `metrics.csv` is first cut back to the checkpoint's rows, then appended to; with one thread
/// the files end as the bytes of a run never interrupted (the timings of `result.json` aside).
/// `Ok(None)` when `control` stopped it early.
///
/// # Errors
/// [`Error::Resume`] for a folder without `config.toml` or `launch.json`, or one whose run
/// finished; [`Error::Checkpoint`] for a truncated or mismatched checkpoint, naming the file;
/// then as the run itself.
pub fn resume_latent(out: &Path, control: RunControl) -> Result<Option<LatentResult>> {
    let resume = |reason: &str| Error::Resume {
        path: out.to_owned(),
        reason: reason.to_owned(),
    };
    let read = |name: &str| {
        std::fs::read_to_string(out.join(name)).map_err(|_| {
            resume(&format!(
                "it has no readable {name}, so it is no latent run's folder"
            ))
        })
    };
    let config = LatentConfig::load(&read("config.toml")?, &[])?;
    if out.join("result.json").exists() {
        return Err(resume("the run finished (result.json exists)"));
    }
    let launch: Launch =
        serde_json::from_str(&read("launch.json")?).map_err(|e| Error::Checkpoint {
            path: out.join("launch.json"),
            reason: format!("not a latent run's launch record: {e}"),
        })?;
    let phase = match launch.phase.as_str() {
        "pretrain" => Phase::Pretrain,
        "finetune" => Phase::Finetune,
        other => {
            return Err(Error::Checkpoint {
                path: out.join("launch.json"),
                reason: format!("unknown phase `{other}`"),
            })
        }
    };
    let Some(ckpt) = crate::checkpoint::latest(out) else {
        return match phase {
            Phase::Pretrain => run_latent_pretrain(&config, out, control),
            Phase::Finetune => run_latent_finetune(
                &config,
                launch.pretrained_from.as_deref().map(Path::new),
                out,
                control,
            ),
        };
    };
    let (obs_dim, action_dim) = obs_action_dims(&config)?;
    let told = config.build_told(obs_dim, action_dim, &Seeds::new(config.seed).child("told"))?;
    let mut trainer = LatentTrainer::new(&config, phase, config.method, told)?;
    let bytes = trainer.restore_checkpoint(&ckpt)?;
    let dir = RunDir::create(out)?;
    let metrics = MetricsFile::open_at(&out.join("metrics.csv"), bytes)?;
    complete(trainer, &config, &launch, dir, metrics, control)
}
