//! A run with its output folder: what `midl pretrain` and `midl finetune` do, for every
//! domain, backbone and method.
//!
//! The folder receives, each file written atomically:
//!
//! - `launch.json`: the phase and the pretraining folder a finetuning run starts from, so that
//!   a run killed before its first checkpoint resumes from the start;
//! - `config.toml`: the fully resolved config (every key; for finetuning with the pretrained
//!   run's backbone settings), written before training starts;
//! - `metrics.csv`: one row per episode ([`Row`](crate::Row)), appended and flushed at each
//!   episode's end (not atomic: a resume cuts it back to its checkpoint's rows); no timings, so
//!   that two runs of one config give the same bytes;
//! - `checkpoint/`: with `checkpoint_every = N`, everything a resume needs, replaced as a whole
//!   ([`crate::checkpoint`]; [`resume`] continues from it);
//! - at the end, the backbone's stores as `model.safetensors` (and TOLD's
//!   `target.safetensors`), PyTorch's names and layout; the DDPG agent's learned state as
//!   `agent.safetensors` and the reward's (its own networks, optimisers and running
//!   statistics) as `reward.safetensors`, where the run has them (a model-free method's
//!   finetuning run starts from both); `visits.csv` (`skill,x,y`) when
//!   `pretrain.visits_per_skill` asks for it;
//! - `result.json`: the [`RunResult`], the last file written, so its presence marks a finished
//!   run.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use midl_core::checkpoint;
use midl_core::rng::Seeds;
use serde::{Deserialize, Serialize};

use crate::config::RunConfig;
use crate::manifest::{run_id, Manifest};
use crate::output::RunDir;
use crate::trainer::{build_backbone, Phase, Trainer};
use crate::{Error, Result};

/// The agent's model file in a run folder.
pub const AGENT_FILE: &str = "agent.safetensors";
/// The reward's model file in a run folder.
pub const REWARD_FILE: &str = "reward.safetensors";

/// Writes `snap` to `path`: its tensors, and its counters as metadata `counter.{name}`.
fn write_snapshot(path: &Path, snap: &midl_core::snapshot::Snapshot) -> Result<()> {
    let refs: Vec<(&str, _)> = snap
        .tensors
        .iter()
        .map(|(n, m)| (n.as_str(), m.as_ref()))
        .collect();
    let meta: checkpoint::Metadata = snap
        .counters
        .iter()
        .map(|(n, c)| (format!("counter.{n}"), c.to_string()))
        .collect();
    checkpoint::save_tensors(path, &refs, &meta)?;
    Ok(())
}

/// Reads what [`write_snapshot`] wrote.
///
/// # Errors
/// An unreadable file, or a counter that is not a number.
pub(crate) fn read_snapshot(path: &Path) -> Result<midl_core::snapshot::Snapshot> {
    let (tensors, meta) = checkpoint::load_tensors::<f32>(path)?;
    let mut counters = std::collections::BTreeMap::new();
    for (k, v) in meta {
        if let Some(name) = k.strip_prefix("counter.") {
            let c = v.parse().map_err(|_| Error::Checkpoint {
                path: path.to_owned(),
                reason: format!("counter `{name}` = `{v}` is not a number"),
            })?;
            counters.insert(name.to_owned(), c);
        }
    }
    Ok(midl_core::snapshot::Snapshot { tensors, counters })
}

/// [`RunResult::status`] of a run that ran to its end.
pub const FINISHED: &str = "finished";
/// [`RunFailure::status`].
pub const FAILED: &str = "failed";

fn finished() -> String {
    FINISHED.into()
}

/// The summary of a finished run, written as `result.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunResult {
    /// `finished` ([`FINISHED`]); a failed run's `result.json` is a [`RunFailure`].
    #[serde(default = "finished")]
    pub status: String,
    /// `pretrain` or `finetune`.
    pub phase: String,
    /// The method's name.
    pub method: String,
    /// `state` or `told`.
    pub backbone: String,
    /// `skill`, `em`, `ot` or `shared`.
    pub matching: String,
    /// The domain.
    pub domain: String,
    /// The task (the reward-free one when pretraining).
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
    /// Their mean (absent when pretraining).
    pub eval_return: Option<f64>,
    /// Agent steps each skill collected, in skill order (`z' = |Z|` last).
    pub transitions_per_skill: Vec<usize>,
    /// Wall-clock seconds of the run (setup included, writing the files excluded).
    pub seconds: f64,
    /// Environment steps per second.
    pub steps_per_second: f64,
    /// Threads midl-core used.
    pub threads: usize,
    /// Set when the run was resumed on another kind of CPU than it started on, saying which
    /// ([`crate::cpu::note`]): the C library's math functions may round differently there, so
    /// its numbers may differ from those of a run on one kind of CPU. Absent otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpu_note: Option<String>,
    /// The domain evaluation's fields ([`crate::evaluate`]; the toy's winds).
    #[serde(flatten)]
    pub evaluation: serde_json::Map<String, serde_json::Value>,
}

/// `result.json` of a run that failed during training: a value that is no longer finite, a
/// matching that did not converge, or an environment's refusal stopped it. It names the step,
/// the error and the config keys likely at fault; the run's last checkpoint stays as it was
/// (a resume would fail the same way, so the folder is refused for `--resume` and `--from`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunFailure {
    /// `failed` ([`FAILED`]).
    pub status: String,
    /// `pretrain` or `finetune`.
    pub phase: String,
    /// The method's name.
    pub method: String,
    /// The domain.
    pub domain: String,
    /// The run's seed.
    pub seed: u64,
    /// The environment step at which it failed.
    pub step: usize,
    /// The error, with its causes.
    pub error: String,
    /// The config keys likely at fault, most likely first.
    pub likely_keys: Vec<String>,
    /// The step of the last checkpoint, which stays in the folder; `None` if none was written.
    pub checkpoint_step: Option<usize>,
}

/// The failure recorded in `dir/result.json`, if the run there failed.
pub fn failure_of(dir: &Path) -> Option<RunFailure> {
    let text = std::fs::read_to_string(dir.join("result.json")).ok()?;
    let value: serde_json::Value = serde_json::from_str(&text).ok()?;
    if value.get("status").and_then(|s| s.as_str()) != Some(FAILED) {
        return None;
    }
    serde_json::from_value(value).ok()
}

/// Records `err`, which stopped `trainer`'s run in `dir`, as its failed `result.json`, and
/// returns the error the run ends with. The checkpoint folder is not touched.
fn fail(trainer: &Trainer, dir: &RunDir, err: Error) -> Error {
    // The step and the keys have fields of their own; `error` says what went wrong.
    let (step, likely, error) = match &err {
        Error::AtStep {
            step,
            likely,
            source,
        } => (*step, likely.clone(), crate::error_chain(source.as_ref())),
        _ => (trainer.env_steps(), Vec::new(), crate::error_chain(&err)),
    };
    let checkpoint_step = crate::checkpoint::latest(dir.path()).map(|_| trainer.checkpointed_at);
    let config = trainer.config();
    let failure = RunFailure {
        status: FAILED.into(),
        phase: trainer.phase().name().into(),
        method: trainer.method().name.into(),
        domain: config.env.domain.clone(),
        seed: config.seed,
        step,
        error,
        likely_keys: likely,
        checkpoint_step,
    };
    let text = serde_json::to_string_pretty(&failure).expect("a failure serialises") + "\n";
    if let Err(write) = dir.write("result.json", text.as_bytes()) {
        // The run's own error says more than the failure to record it.
        eprintln!("warning: the failure could not be recorded: {write}");
    }
    Error::RunFailed {
        path: dir.path().join("result.json"),
        checkpoint: checkpoint_step,
        source: Box::new(err),
    }
}

/// How far a run goes and what it shows: the CLI's and the tests' hooks.
#[derive(Debug, Clone, Default)]
pub struct RunControl {
    /// Stop after the first episode that ends at or past this many environment steps (after
    /// its checkpoint, if one is due), leaving the folder as a kill between two episodes would:
    /// what was written so far and no `result.json`. `None` runs to the end. For the tests of
    /// resume.
    pub stop_after: Option<usize>,
    /// Show a progress line on stderr (steps done, steps per second, the time left, the latest
    /// episode's return), redrawn at most five times a second; only when stderr is a terminal,
    /// so that logs and pipes get none. The `midl` binary turns it on.
    pub progress: bool,
    /// A stop request, set from elsewhere (the `midl` binary sets it on SIGTERM or SIGINT).
    /// Checked after every step: once it is set, the run goes on to the end of the episode it
    /// is in (where a checkpoint can be taken), writes a checkpoint there whether or not
    /// `checkpoint_every` asks for one, and returns [`Error::Stopped`]; a resume then ends with
    /// the bytes of a run never stopped. A run whose last episode ends first finishes as usual.
    pub stop: Option<Arc<AtomicBool>>,
    /// Let a new run replace the run files of a folder that holds a run (finished or not);
    /// without it such an `out` is refused, naming `--resume` where that applies. Files of other
    /// programs in the folder stay either way. The `midl` binary's `--overwrite`.
    pub overwrite: bool,
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// It ran to its end and wrote `result.json`.
    Finished(Box<RunResult>),
    /// [`RunControl::stop_after`] stopped it; the folder resumes.
    Stopped,
}

impl Outcome {
    /// The result of a finished run.
    pub fn finished(self) -> Option<RunResult> {
        match self {
            Outcome::Finished(r) => Some(*r),
            Outcome::Stopped => None,
        }
    }
}

/// `launch.json`: what a resume needs to restart a run killed before its first checkpoint.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Launch {
    phase: String,
    pretrained_from: Option<String>,
}

/// The progress line of [`RunControl::progress`].
pub(crate) struct Progress {
    start: std::time::Instant,
    last_draw: std::time::Instant,
    first_step: usize,
    total: usize,
    drawn: bool,
}

impl Progress {
    /// A progress line if `on` and stderr is a terminal.
    pub(crate) fn new(on: bool, first_step: usize, total: usize) -> Option<Self> {
        use std::io::IsTerminal;
        (on && std::io::stderr().is_terminal()).then(|| {
            let now = std::time::Instant::now();
            Progress {
                start: now,
                last_draw: now,
                first_step,
                total,
                drawn: false,
            }
        })
    }

    /// Redraws the line if 0.2 s passed since the last time, or at the end.
    pub(crate) fn update(&mut self, step: usize, last_return: Option<f64>) {
        let now = std::time::Instant::now();
        if step < self.total && now.duration_since(self.last_draw).as_secs_f64() < 0.2 {
            return;
        }
        self.last_draw = now;
        eprint!(
            "\r{}   ",
            progress_line(
                step,
                self.first_step,
                self.total,
                now.duration_since(self.start).as_secs_f64(),
                last_return
            )
        );
        self.drawn = true;
    }

    /// Ends the line.
    pub(crate) fn finish(&self) {
        if self.drawn {
            eprintln!();
        }
    }
}

/// The text of the progress line at `step` of `total`, `seconds` after this process started at
/// `first_step`.
fn progress_line(
    step: usize,
    first_step: usize,
    total: usize,
    seconds: f64,
    last_return: Option<f64>,
) -> String {
    let rate = (step - first_step) as f64 / seconds.max(1e-9);
    let eta = if rate > 0.0 {
        format!("{:.0} s", (total - step) as f64 / rate)
    } else {
        "?".to_owned()
    };
    let ret = last_return.map_or_else(|| "-".to_owned(), |r| format!("{r:.3}"));
    let width = 30;
    let filled = width * step / total.max(1);
    let bar: String = (0..width)
        .map(|i| if i < filled { '#' } else { '-' })
        .collect();
    format!("[{bar}] {step}/{total} steps, {rate:.0} steps/s, ETA {eta}, last return {ret}")
}

/// `metrics.csv`, appended to one row at a time (the toy's and the latent runs').
pub(crate) struct MetricsFile {
    path: std::path::PathBuf,
    file: std::fs::File,
    /// Bytes written so far, header included.
    pub(crate) bytes: u64,
}

impl MetricsFile {
    fn io(&self) -> impl FnOnce(std::io::Error) -> Error + '_ {
        |source| Error::Io {
            path: self.path.clone(),
            source,
        }
    }

    /// A new file with the header `header` alone.
    pub(crate) fn create(path: &Path, header: &str) -> Result<Self> {
        let file = std::fs::File::create(path).map_err(|source| Error::Io {
            path: path.to_owned(),
            source,
        })?;
        let mut m = MetricsFile {
            path: path.to_owned(),
            file,
            bytes: 0,
        };
        m.append_line(header)?;
        Ok(m)
    }

    /// The existing file cut back to its first `bytes` bytes.
    pub(crate) fn open_at(path: &Path, bytes: u64) -> Result<Self> {
        use std::io::{Seek, SeekFrom};
        let err = |source| Error::Io {
            path: path.to_owned(),
            source,
        };
        let mut file = std::fs::OpenOptions::new()
            .write(true)
            .open(path)
            .map_err(err)?;
        let len = file.metadata().map_err(err)?.len();
        if len < bytes {
            return Err(Error::Checkpoint {
                path: path.to_owned(),
                reason: format!(
                    "it holds {len} bytes, fewer than the {bytes} of the checkpoint's rows"
                ),
            });
        }
        file.set_len(bytes).map_err(err)?;
        file.seek(SeekFrom::End(0)).map_err(err)?;
        Ok(MetricsFile {
            path: path.to_owned(),
            file,
            bytes,
        })
    }

    pub(crate) fn append_line(&mut self, line: &str) -> Result<()> {
        use std::io::Write;
        let mut text = String::with_capacity(line.len() + 1);
        text.push_str(line);
        text.push('\n');
        self.file.write_all(text.as_bytes()).map_err(self.io())?;
        self.file.flush().map_err(self.io())?;
        self.bytes += text.len() as u64;
        Ok(())
    }

    pub(crate) fn sync(&self) -> Result<()> {
        self.file.sync_data().map_err(self.io())
    }
}

/// The observation and action sizes of `config`'s environment.
fn dims(config: &RunConfig, phase: Phase) -> Result<(usize, usize)> {
    let env = crate::env::make(&config.env, phase, false)?;
    Ok((env.spec().observation.dim(), env.spec().action.dim()))
}

/// Writes the launch record and the resolved config into the claimed folder `dir`, once
/// everything accepted its settings, and starts `metrics.csv`.
fn prepare(
    config: &RunConfig,
    launch: &Launch,
    header: &str,
    dir: RunDir,
) -> Result<(RunDir, MetricsFile)> {
    let json = serde_json::to_string_pretty(launch).expect("a launch record serialises");
    dir.write("launch.json", json.as_bytes())?;
    dir.write("config.toml", config.to_toml().as_bytes())?;
    let metrics = MetricsFile::create(&dir.path().join("metrics.csv"), header)?;
    Ok((dir, metrics))
}

/// Runs `trainer` to the end (or `control`'s stop), writing rows as episodes end and
/// checkpoints as they fall due; `false` when stopped early.
fn drive(
    trainer: &mut Trainer,
    dir: &RunDir,
    metrics: &mut MetricsFile,
    control: &RunControl,
) -> Result<bool> {
    let total = trainer.total_steps();
    let mut progress = Progress::new(control.progress, trainer.env_steps(), total);
    let mut last_return = trainer.rows().last().map(|r| r.episode_return);
    let stop_requested = || {
        control
            .stop
            .as_ref()
            .is_some_and(|s| s.load(Ordering::SeqCst))
    };
    loop {
        if let Some(row) = trainer.step()? {
            metrics.append_line(&row.to_csv())?;
            last_return = Some(row.episode_return);
            if trainer.is_done() {
                break;
            }
            let requested = stop_requested();
            if trainer.checkpoint_due() || requested {
                metrics.sync()?;
                trainer.save_checkpoint(dir.path(), metrics.bytes)?;
            }
            let stop = requested || control.stop_after.is_some_and(|s| trainer.env_steps() >= s);
            if stop {
                if let Some(p) = &progress {
                    p.finish();
                }
                if requested {
                    return Err(Error::Stopped {
                        path: dir.path().join(crate::checkpoint::DIR),
                        step: trainer.env_steps(),
                    });
                }
                return Ok(false);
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
    metrics.sync()?;
    Ok(true)
}

/// Drives `trainer` to its end and writes what a finished run writes: for finetuning the
/// evaluation episodes first; then the model files, `visits.csv` and `result.json`.
fn complete(
    mut trainer: Trainer,
    launch: &Launch,
    dir: RunDir,
    mut metrics: MetricsFile,
    control: &RunControl,
) -> Result<Outcome> {
    // A failure of the computation is recorded; any other error (a file) passes as it is.
    let record = |trainer: &Trainer, e: Error| {
        if e.is_run_failure() {
            fail(trainer, &dir, e)
        } else {
            e
        }
    };
    let finished = drive(&mut trainer, &dir, &mut metrics, control);
    if !finished.map_err(|e| record(&trainer, e))? {
        return Ok(Outcome::Stopped);
    }
    let phase = trainer.phase();
    let eval_returns = match phase {
        Phase::Finetune => {
            let episodes = trainer.config().finetune.eval_episodes;
            let returns = trainer.evaluate(episodes);
            returns.map_err(|e| record(&trainer, e))?
        }
        Phase::Pretrain => Vec::new(),
    };
    let seconds = trainer.seconds();
    let mut written: Vec<String> = ["launch.json", "config.toml", "metrics.csv"]
        .map(String::from)
        .into();
    for (name, store) in trainer.backbone().stores() {
        let file = format!("{name}.safetensors");
        checkpoint::save(store, dir.path().join(&file), &checkpoint::Metadata::new())?;
        written.push(file);
    }
    if let Some(agent) = trainer.agent() {
        write_snapshot(&dir.path().join(AGENT_FILE), &agent.snapshot())?;
        written.push(AGENT_FILE.into());
    }
    if let Some(reward) = trainer.reward() {
        let snap = reward.snapshot();
        if !snap.tensors.is_empty() {
            write_snapshot(&dir.path().join(REWARD_FILE), &snap)?;
            written.push(REWARD_FILE.into());
        }
    }
    let config = trainer.config().clone();
    let per = config.pretrain.visits_per_skill;
    if phase == Phase::Pretrain && per > 0 {
        let mut visits = String::from("skill,x,y\n");
        for &z in trainer.skills() {
            let states = trainer.replay().states_of(z, 2);
            let n = states.len();
            let keep = per.min(n);
            for j in 0..keep {
                // Evenly spaced, ending at the most recent state.
                let s = &states[n - 1 - (j * n) / keep.max(1)];
                let y = s.get(1).copied().unwrap_or(0.0);
                visits.push_str(&format!("{z},{},{y}\n", s[0]));
            }
        }
        dir.write("visits.csv", visits.as_bytes())?;
        written.push("visits.csv".into());
    }
    let eval_return = (!eval_returns.is_empty())
        .then(|| eval_returns.iter().sum::<f64>() / eval_returns.len() as f64);
    let k = trainer.backbone().num_members();
    let method = trainer.method();
    let result = RunResult {
        status: FINISHED.into(),
        phase: phase.name().into(),
        method: method.name.into(),
        backbone: config.backbone.name().into(),
        matching: plain(&config.matching_for(method)),
        domain: config.env.domain.clone(),
        task: crate::env::task(&config.env, phase)?,
        seed: config.seed,
        steps: trainer.env_steps(),
        episodes: trainer.rows().len(),
        pretrained_from: launch.pretrained_from.clone(),
        eval_returns,
        eval_return,
        transitions_per_skill: (0..=k).map(|z| trainer.replay().len_of(z)).collect(),
        seconds,
        steps_per_second: trainer.env_steps() as f64 / seconds.max(1e-12),
        threads: config.threads,
        cpu_note: trainer.cpu_note(),
        evaluation: trainer.evaluation_result(),
    };
    let text = serde_json::to_string_pretty(&result).expect("a result serialises") + "\n";
    // `result.json` comes last, after the manifest that lists it, so that a folder holding it
    // is complete however the process ends.
    Manifest::write_before(
        &dir,
        &written,
        Some(("result.json", text.as_bytes())),
        run_id(&config.to_toml()),
        phase.name(),
        trainer.env_steps(),
    )?;
    dir.write("result.json", text.as_bytes())?;
    Ok(Outcome::Finished(Box::new(result)))
}

/// A unit enum's serde name (`"em"`).
pub(crate) fn plain<E: Serialize>(e: &E) -> String {
    serde_json::to_value(e)
        .ok()
        .and_then(|v| v.as_str().map(str::to_owned))
        .unwrap_or_default()
}

/// Pretrains (Algorithm 1) as `config` says on its domain's reward-free task and writes the
/// folder `out`.
///
/// # Errors
/// A config error (before anything is written), a training failure, an output file that cannot
/// be written.
pub fn pretrain(config: &RunConfig, out: &Path, control: &RunControl) -> Result<Outcome> {
    config.validate()?;
    crate::output::check_out(out, control.overwrite)?;
    start_pretrain(config, control, || {
        RunDir::claim(out, true, control.overwrite)
    })
}

/// Builds a pretraining run of `config`, claims its folder with `claim` (once everything
/// accepted its settings) and runs it.
fn start_pretrain(
    config: &RunConfig,
    control: &RunControl,
    claim: impl FnOnce() -> Result<RunDir>,
) -> Result<Outcome> {
    let method = config.method_row()?;
    let (obs_dim, action_dim) = config.preflight(Phase::Pretrain)?;
    let backbone = build_backbone(
        config,
        method,
        config.ensemble.num_members,
        obs_dim,
        action_dim,
        &Seeds::new(config.seed).child("backbone"),
    )?;
    let trainer = Trainer::new(config, Phase::Pretrain, backbone)?;
    let launch = Launch {
        phase: Phase::Pretrain.name().into(),
        pretrained_from: None,
    };
    let (dir, metrics) = prepare(config, &launch, &trainer.header(), claim()?)?;
    complete(trainer, &launch, dir, metrics, control)
}

/// The finetuning config of a run from the pretraining folder `from`: `config` with the
/// pretrained run's method and backbone settings (`method`, `backbone`, `matching`,
/// `ensemble`, `told`, `matching_settings`, and the agent's and rewards' sizes, `agent` and
/// `reward_settings`), which decide the model it loads; the written `config.toml` and
/// `result.json` show them.
fn from_pretrained(config: &RunConfig, from: &Path) -> Result<RunConfig> {
    if let Some(f) = failure_of(from) {
        return Err(Error::Checkpoint {
            path: from.join("result.json"),
            reason: format!(
                "the pretraining run failed at step {} ({}), so it has no model to finetune",
                f.step, f.error
            ),
        });
    }
    let manifest = Manifest::verify(from, None, Some(Phase::Pretrain.name()))?;
    for name in ["config.toml", "result.json"] {
        if !manifest.lists(name) {
            return Err(Error::Checkpoint {
                path: from.join(crate::manifest::FILE),
                reason: format!("it does not list {name}"),
            });
        }
    }
    let read = |name: &str| {
        let path = from.join(name);
        std::fs::read_to_string(&path).map_err(|source| Error::Io { path, source })
    };
    let pre = RunConfig::load(&read("config.toml")?, &[]).map_err(|e| Error::Checkpoint {
        path: from.join("config.toml"),
        reason: format!("it is not a run's config: {e}"),
    })?;
    let result: RunResult =
        serde_json::from_str(&read("result.json")?).map_err(|e| Error::Checkpoint {
            path: from.join("result.json"),
            reason: format!("it is not a finished run's result: {e}"),
        })?;
    if result.phase != Phase::Pretrain.name() {
        return Err(Error::Checkpoint {
            path: from.join("result.json"),
            reason: "it is not a pretraining run".into(),
        });
    }
    if config.env.domain != pre.env.domain {
        return Err(Error::config(
            "env.domain",
            format!(
                "`{}` differs from the pretraining run's `{}` in {}",
                config.env.domain,
                pre.env.domain,
                from.display()
            ),
        ));
    }
    Ok(RunConfig {
        method: pre.method,
        backbone: pre.backbone,
        matching: pre.matching,
        ensemble: pre.ensemble,
        told: pre.told,
        matching_settings: pre.matching_settings,
        agent: pre.agent,
        reward_settings: pre.reward_settings,
        ..config.clone()
    })
}

/// The backbone a finetuning run of `config` trains: the pretrained one in `from` with fresh
/// task heads, or for a method that finetunes from scratch (the Oracle) a fresh backbone of
/// its members.
fn finetune_backbone(
    config: &RunConfig,
    from: Option<&Path>,
) -> Result<Box<dyn midl_models::Backbone>> {
    let method = config.method_row()?;
    let (obs_dim, action_dim) = dims(config, Phase::Finetune)?;
    let seeds = Seeds::new(config.seed).child("backbone");
    match (from, method.from_scratch_members) {
        (Some(from), _) => {
            let members = config.ensemble.num_members;
            let mut backbone = build_backbone(config, method, members, obs_dim, action_dim, &seeds)?;
            for (name, store) in backbone.stores_mut() {
                checkpoint::load(store, from.join(format!("{name}.safetensors")))?;
            }
            backbone
                .reset_task_heads(&seeds)
                .map_err(crate::error::models_key)?;
            Ok(backbone)
        }
        (None, Some(members)) => build_backbone(config, method, members, obs_dim, action_dim, &seeds),
        (None, None) => Err(Error::config(
            "method",
            format!(
                "`{}` finetunes a pretrained model: give its pretraining folder with --from DIR, or set method = \"oracle\" for TD-MPC from scratch",
                method.name
            ),
        )),
    }
}

/// Finetunes (Algorithm 2) on `config`'s task, from the pretraining run in `from` or, for the
/// Oracle, from scratch, and writes the folder `out`; ends with `finetune.eval_episodes`
/// evaluation episodes.
///
/// # Errors
/// A config error or an unreadable pretraining folder (before anything is written), a training
/// failure, an output file that cannot be written.
pub fn finetune(
    config: &RunConfig,
    from: Option<&Path>,
    out: &Path,
    control: &RunControl,
) -> Result<Outcome> {
    config.validate()?;
    crate::output::check_out(out, control.overwrite)?;
    if let Some(from) = from {
        if same_folder(from, out) {
            return Err(Error::OutFolder {
                path: out.to_owned(),
                reason: "it is the pretraining folder given with --from, which finetuning would destroy; choose another --out".into(),
            });
        }
    }
    let config = match from {
        Some(from) => {
            if config.method_row()?.from_scratch_members.is_some() {
                return Err(Error::config(
                    "method",
                    format!(
                        "`{}` trains from scratch: it takes no --from",
                        config.method
                    ),
                ));
            }
            from_pretrained(config, from)?
        }
        None => config.clone(),
    };
    config.preflight(Phase::Finetune)?;
    let backbone = finetune_backbone(&config, from)?;
    let mut trainer = Trainer::new(&config, Phase::Finetune, backbone)?;
    if let Some(from) = from {
        trainer.load_pretrained(from)?;
    }
    let launch = Launch {
        phase: Phase::Finetune.name().into(),
        pretrained_from: from.map(|p| p.display().to_string()),
    };
    let dir = RunDir::claim(out, true, control.overwrite)?;
    let (dir, metrics) = prepare(&config, &launch, &trainer.header(), dir)?;
    complete(trainer, &launch, dir, metrics, control)
}

/// Continues the killed run in `out` from its `config.toml`, `launch.json` and newest complete
/// checkpoint, or from the start if it was killed before its first checkpoint. `metrics.csv` is
/// first cut back to the checkpoint's rows, then appended to; with one thread the files end as
/// the bytes of a run never interrupted (the timings of `result.json` aside).
///
/// # Errors
/// [`Error::Resume`] for a folder without `config.toml` or `launch.json`, or one whose run
/// finished; [`Error::Checkpoint`] for a truncated or mismatched checkpoint, naming the file;
/// then as the run itself.
pub fn resume(out: &Path, control: &RunControl) -> Result<Outcome> {
    let resume = |reason: &str| Error::Resume {
        path: out.to_owned(),
        reason: reason.to_owned(),
    };
    let read = |name: &str| {
        std::fs::read_to_string(out.join(name)).map_err(|_| {
            resume(&format!(
                "it has no readable {name}, so it is no run folder"
            ))
        })
    };
    let config = RunConfig::load(&read("config.toml")?, &[])?;
    if let Some(f) = failure_of(out) {
        return Err(resume(&format!(
            "the run failed at step {} ({}), and would fail the same way again; change the \
             config (likely: {}) and start it over with --overwrite",
            f.step,
            f.error,
            f.likely_keys.join(", ")
        )));
    }
    if out.join("result.json").exists() {
        return Err(resume("the run finished (result.json exists)"));
    }
    // Held from here on: a second process on the folder is refused before it reads anything.
    let dir = RunDir::claim(out, false, false)?;
    let launch: Launch =
        serde_json::from_str(&read("launch.json")?).map_err(|e| Error::Checkpoint {
            path: out.join("launch.json"),
            reason: format!("not a run's launch record: {e}"),
        })?;
    let phase = Phase::from_name(&launch.phase).ok_or_else(|| Error::Checkpoint {
        path: out.join("launch.json"),
        reason: format!("unknown phase `{}`", launch.phase),
    })?;
    let from = launch.pretrained_from.as_deref().map(PathBuf::from);
    let Some(ckpt) = crate::checkpoint::latest(out) else {
        // Killed before its first checkpoint: the run starts again in its own folder.
        return match phase {
            Phase::Pretrain => {
                config.validate()?;
                start_pretrain(&config, control, || {
                    dir.clear()?;
                    Ok(dir)
                })
            }
            Phase::Finetune => {
                // config.toml already holds the pretrained run's backbone settings.
                let backbone = finetune_backbone(&config, from.as_deref())?;
                let mut trainer = Trainer::new(&config, phase, backbone)?;
                if let Some(from) = from.as_deref() {
                    Manifest::verify(from, None, Some(Phase::Pretrain.name()))?;
                    trainer.load_pretrained(from)?;
                }
                dir.clear()?;
                let (dir, metrics) = prepare(&config, &launch, &trainer.header(), dir)?;
                complete(trainer, &launch, dir, metrics, control)
            }
        };
    };
    let method = config.method_row()?;
    let (obs_dim, action_dim) = dims(&config, phase)?;
    let members = match (phase, from.as_ref(), method.from_scratch_members) {
        (Phase::Finetune, None, Some(m)) => m,
        _ => config.ensemble.num_members,
    };
    let backbone = build_backbone(
        &config,
        method,
        members,
        obs_dim,
        action_dim,
        &Seeds::new(config.seed).child("backbone"),
    )?;
    let mut trainer = Trainer::new(&config, phase, backbone)?;
    let bytes = trainer.restore_checkpoint(&ckpt)?;
    let metrics = MetricsFile::open_at(&out.join("metrics.csv"), bytes)?;
    complete(trainer, &launch, dir, metrics, control)
}

/// Whether `a` and `b` name the same folder (both resolved where they exist).
fn same_folder(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_progress_line_shows_rate_eta_and_return() {
        let line = super::progress_line(1500, 500, 5000, 2.0, Some(-1.25));
        assert_eq!(
            line,
            "[#########---------------------] 1500/5000 steps, 500 steps/s, ETA 7 s, last return -1.250"
        );
        let line = super::progress_line(0, 0, 10, 0.0, None);
        assert!(line.ends_with("0 steps/s, ETA ?, last return -"), "{line}");
    }
}
