//! Sweeps: a reproduce target's runs as one [`Manifest`], run here by a pool of processes or
//! handed to Slurm as job arrays, and `cargo xtask sweep status DIR`.
//!
//! A reproduce target is a function that returns its manifest: every run with its id (the
//! name of its folder under `DIR/runs/`), its `midl` command line, the run it starts from, and
//! the files it leaves when it finished; and the xtask command line that writes the summary
//! and figures from the run folders. The same manifest is
//!
//! - printed by `--dry-run`;
//! - executed by the local runner ([`local`]) with `--jobs J` processes, a run as soon as the
//!   run it starts from has finished; a run whose outputs are there is skipped and one stopped
//!   part-way continues from its checkpoint, so a half-done sweep goes on where it stopped;
//! - written as sbatch scripts by `--slurm` ([`slurm`]), and submitted by `--submit`.
//!
//! Every run folder also holds what the sweep itself writes: `sweep.json` (the run's id and
//! command line: a folder left by another command line is started afresh), `midl.log` (the
//! output of every attempt), `attempt` (host and process of the attempt under way) and
//! `exit-status` (of the last attempt that ended). [`status`] reads them.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use serde_json::{json, Value};

use crate::{repo_root, write_atomic};

pub(crate) mod local;
pub(crate) mod slurm;
pub(crate) mod status;

/// The two phases of the pipeline, each a verb of `midl`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) enum Phase {
    Pretrain,
    Finetune,
}

impl Phase {
    /// The `midl` verb and the phase's name in the scripts.
    pub(crate) fn name(self) -> &'static str {
        match self {
            Phase::Pretrain => "pretrain",
            Phase::Finetune => "finetune",
        }
    }

    fn parse(name: &str) -> Result<Phase> {
        match name {
            "pretrain" => Ok(Phase::Pretrain),
            "finetune" => Ok(Phase::Finetune),
            other => bail!("unknown phase `{other}` (known: pretrain, finetune)"),
        }
    }
}

/// One run of a sweep.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Run {
    /// Unique in its manifest, and the name of its folder under `DIR/runs/`.
    pub id: String,
    /// Its phase, which is also the `midl` verb.
    pub phase: Phase,
    /// `midl`'s arguments after the verb (config, `--set`s, `--from`, `--out`), run from the
    /// repository root.
    pub args: Vec<String>,
    /// The id of the run it starts from, which must finish first.
    pub after: Option<String>,
    /// Its folder.
    pub dir: PathBuf,
    /// The files it leaves in its folder when it finished.
    pub outputs: Vec<String>,
}

impl Run {
    /// A run of `midl <phase> <args...> --out <dir>` that leaves `result.json`.
    pub(crate) fn new(id: String, phase: Phase, mut args: Vec<String>, dir: PathBuf) -> Run {
        args.push("--out".into());
        args.push(dir.display().to_string());
        Run {
            id,
            phase,
            args,
            after: None,
            dir,
            outputs: vec!["result.json".into()],
        }
    }

    /// The run's command line for a fresh start: the verb, then the arguments.
    pub(crate) fn start_args(&self) -> Vec<String> {
        std::iter::once(self.phase.name().to_owned())
            .chain(self.args.iter().cloned())
            .collect()
    }

    /// The command line that continues a stopped attempt from its folder.
    pub(crate) fn resume_args(&self) -> Vec<String> {
        vec![
            self.phase.name().to_owned(),
            "--resume".into(),
            self.dir.display().to_string(),
        ]
    }

    /// Whether every output is there and the run did not fail.
    pub(crate) fn is_done(&self) -> bool {
        self.outputs.iter().all(|f| self.dir.join(f).is_file()) && self.failure().is_none()
    }

    /// What the run's `result.json` says of its failure, if it failed.
    pub(crate) fn failure(&self) -> Option<String> {
        failure_in(&self.dir)
    }

    /// Whether an earlier attempt got as far as writing the run's config, so that `--resume`
    /// can continue it (from its checkpoint, or from the start if it had none).
    pub(crate) fn has_started(&self) -> bool {
        self.dir.join("config.toml").is_file()
    }
}

/// The failure that `dir/result.json` records, in one line (`failed at step 49: ...; likely
/// keys: ...`), if the run there failed: midl writes `"status": "failed"` there when a value
/// stops being finite or the environment refuses a step.
pub(crate) fn failure_in(dir: &Path) -> Option<String> {
    let text = fs::read_to_string(dir.join("result.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    if v["status"] != "failed" {
        return None;
    }
    let keys: Vec<&str> = v["likely_keys"]
        .as_array()
        .map(|a| a.iter().filter_map(|k| k.as_str()).collect())
        .unwrap_or_default();
    let mut line = format!(
        "failed at step {}: {}",
        v["step"],
        v["error"].as_str().unwrap_or("no reason given")
    );
    if !keys.is_empty() {
        line.push_str(&format!(" (likely keys: {})", keys.join(", ")));
    }
    Some(line)
}

/// A reproduce target's sweep.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Manifest {
    /// The target's name (`toy`, `urlb`, ...).
    pub target: String,
    /// The results folder: the summary, the figures, `runs/`, `slurm/`.
    pub out: PathBuf,
    /// The cargo features of midl-cli its `midl` is built with (`mujoco`).
    pub features: Vec<String>,
    /// Every run, each after the run it starts from.
    pub runs: Vec<Run>,
    /// The xtask arguments (after `cargo xtask`) that write the summary and figures from the
    /// run folders.
    pub aggregate: Vec<String>,
}

impl Manifest {
    /// Checks that ids are unique and that every run comes after the run it starts from.
    pub(crate) fn check(&self) -> Result<()> {
        let mut seen = BTreeSet::new();
        for run in &self.runs {
            ensure!(
                !run.id.is_empty()
                    && run
                        .id
                        .chars()
                        .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c)),
                "run id `{}` must be letters, digits, `-`, `_` and `.`",
                run.id
            );
            if let Some(after) = &run.after {
                ensure!(
                    seen.contains(after.as_str()),
                    "run `{}` starts from `{after}`, which is not an earlier run",
                    run.id
                );
            }
            ensure!(seen.insert(run.id.as_str()), "run id `{}` twice", run.id);
        }
        Ok(())
    }

    /// The index of each run by id.
    pub(crate) fn index(&self) -> BTreeMap<&str, usize> {
        self.runs
            .iter()
            .enumerate()
            .map(|(i, r)| (r.id.as_str(), i))
            .collect()
    }

    /// The runs of `phase`.
    pub(crate) fn phase_count(&self, phase: Phase) -> usize {
        self.runs.iter().filter(|r| r.phase == phase).count()
    }

    /// What `--dry-run` prints: one block per run, with paths under the repository root
    /// shown relative to it.
    pub(crate) fn listing(&self, root: &Path) -> String {
        let mut s = String::new();
        let phases: Vec<String> = [Phase::Pretrain, Phase::Finetune]
            .iter()
            .filter(|&&p| self.phase_count(p) > 0)
            .map(|&p| format!("{} {}", self.phase_count(p), p.name()))
            .collect();
        let _ = writeln!(
            s,
            "# reproduce {}: {} runs ({}), results in {}",
            self.target,
            self.runs.len(),
            phases.join(", "),
            shown(&self.out, root)
        );
        for run in &self.runs {
            let outputs: Vec<String> = run
                .outputs
                .iter()
                .map(|f| shown(&run.dir.join(f), root))
                .collect();
            let _ = writeln!(
                s,
                "{}  {}  after: {}  leaves: {}",
                run.id,
                run.phase.name(),
                run.after.as_deref().unwrap_or("-"),
                outputs.join(" ")
            );
            let args: Vec<String> = run
                .start_args()
                .iter()
                .map(|a| shell_quote(&relative_to(a, root)))
                .collect();
            let _ = writeln!(s, "    midl {}", args.join(" "));
        }
        let aggregate: Vec<String> = self
            .aggregate
            .iter()
            .map(|a| shell_quote(&relative_to(a, root)))
            .collect();
        let _ = writeln!(s, "# then: cargo xtask {}", aggregate.join(" "));
        s
    }

    /// The manifest as `DIR/manifest.json` holds it.
    pub(crate) fn to_json(&self) -> Value {
        json!({
            "target": self.target,
            "out": self.out.display().to_string(),
            "features": self.features,
            "aggregate": self.aggregate,
            "runs": self.runs.iter().map(|r| json!({
                "id": r.id,
                "phase": r.phase.name(),
                "args": r.args,
                "after": r.after,
                "dir": r.dir.display().to_string(),
                "outputs": r.outputs,
            })).collect::<Vec<_>>(),
        })
    }

    /// Reads `DIR/manifest.json`.
    pub(crate) fn read(dir: &Path) -> Result<Manifest> {
        let path = dir.join("manifest.json");
        let text = fs::read_to_string(&path).with_context(|| {
            format!(
                "reading {} (a sweep's results folder has one once `reproduce` ran or wrote \
                 its scripts there)",
                path.display()
            )
        })?;
        let v: Value =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        let ctx = || format!("in {}", path.display());
        let strings = |v: &Value, what: &str| -> Result<Vec<String>> {
            v.as_array()
                .with_context(|| format!("`{what}` is not a list"))?
                .iter()
                .map(|s| {
                    s.as_str()
                        .map(str::to_owned)
                        .with_context(|| format!("`{what}` holds a non-string"))
                })
                .collect()
        };
        let text_of = |v: &Value, what: &str| -> Result<String> {
            v.as_str()
                .map(str::to_owned)
                .with_context(|| format!("`{what}` is not a string"))
        };
        let mut runs = Vec::new();
        for r in v["runs"]
            .as_array()
            .context("no `runs` list")
            .with_context(ctx)?
        {
            runs.push(Run {
                id: text_of(&r["id"], "id").with_context(ctx)?,
                phase: Phase::parse(&text_of(&r["phase"], "phase").with_context(ctx)?)
                    .with_context(ctx)?,
                args: strings(&r["args"], "args").with_context(ctx)?,
                after: r["after"].as_str().map(str::to_owned),
                dir: PathBuf::from(text_of(&r["dir"], "dir").with_context(ctx)?),
                outputs: strings(&r["outputs"], "outputs").with_context(ctx)?,
            });
        }
        let m = Manifest {
            target: text_of(&v["target"], "target").with_context(ctx)?,
            out: PathBuf::from(text_of(&v["out"], "out").with_context(ctx)?),
            // Without `features`, midl is built without any.
            features: if v["features"].is_null() {
                Vec::new()
            } else {
                strings(&v["features"], "features").with_context(ctx)?
            },
            runs,
            aggregate: strings(&v["aggregate"], "aggregate").with_context(ctx)?,
        };
        m.check().with_context(ctx)?;
        Ok(m)
    }
}

/// `path` relative to `root` where it lies under it.
fn shown(path: &Path, root: &Path) -> String {
    path.strip_prefix(root)
        .unwrap_or(path)
        .display()
        .to_string()
}

/// An argument with the repository root's prefix taken off its paths (`--out` values).
fn relative_to(arg: &str, root: &Path) -> String {
    let prefix = format!("{}/", root.display());
    arg.strip_prefix(&prefix).unwrap_or(arg).to_owned()
}

/// `s` as one word for bash: unchanged when it is made of safe characters, else in single
/// quotes.
pub(crate) fn shell_quote(s: &str) -> String {
    let safe = !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_./=:,+@%".contains(c));
    if safe {
        s.to_owned()
    } else {
        format!("'{}'", s.replace('\'', r"'\''"))
    }
}

/// What a reproduce command does with its manifest.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Mode {
    /// Runs it here, then writes the summary.
    Local,
    /// Prints it.
    DryRun,
    /// Writes the summary and figures from the run folders as they are.
    SummaryOnly,
    /// Writes the sbatch scripts, and submits them with `submit`.
    Slurm { submit: bool },
}

/// The options every reproduce target takes besides its own.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Options {
    /// Runs at a time for the local runner.
    pub jobs: usize,
    /// The results folder; `results/<target>` when not given.
    pub out: Option<PathBuf>,
    pub dry_run: bool,
    pub summary_only: bool,
    /// Removes the run folders first, so that every run starts afresh.
    pub fresh: bool,
    pub slurm: bool,
    pub submit: bool,
    /// A TOML file with a `[slurm]` section.
    pub slurm_config: Option<PathBuf>,
    /// Slurm settings given as flags (over the TOML file's).
    pub slurm_flags: slurm::Settings,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            jobs: 2,
            out: None,
            dry_run: false,
            summary_only: false,
            fresh: false,
            slurm: false,
            submit: false,
            slurm_config: None,
            slurm_flags: slurm::Settings::default(),
        }
    }
}

/// The help text of the options of [`Options`], for the usage message.
pub(crate) const OPTIONS_HELP: &str = "      Every reproduce target also takes:
        --jobs J           runs at a time here (default 2); a run starts once the run it
                           starts from has finished
        --out DIR          the results folder (default results/<target>)
        --dry-run          prints every run: its id, its midl command line, the run it starts
                           from and the files it leaves; runs nothing
        --summary-only     rewrites the summary and figures from the run folders as they are,
                           marking the runs that are missing
        --fresh            removes the run folders first (otherwise a run whose result.json is
                           there is skipped, and one stopped part-way continues from its
                           checkpoint)
        --slurm            writes sbatch scripts into DIR/slurm/: one job array per phase,
                           each finetuning task after its own pretraining task, and one job
                           that writes the summary once all runs ended
        --submit           with --slurm: submits them (sbatch) and prints the job ids
        --slurm-config F   a TOML file whose [slurm] section holds partition, account, time,
                           cpus_per_task, mem, qos, signal_seconds, array_limit and extra (a
                           list of #SBATCH lines); the flags below override it
        --partition P, --account A, --qos Q, --time T (e.g. 1-00:00:00), --mem M (e.g. 8G),
        --cpus-per-task N, --signal-seconds S (default 120: midl is told to stop with a
        checkpoint S seconds before the time limit, and the task is requeued),
        --array-limit N (at most N tasks of an array at once), --sbatch LINE (an extra
        #SBATCH line, may repeat)
";

impl Options {
    /// Takes `flag` if it is one of the common options, reading its value with `value`;
    /// `false` when the flag is not one of them.
    pub(crate) fn take(
        &mut self,
        flag: &str,
        value: &mut dyn FnMut() -> Result<String>,
    ) -> Result<bool> {
        match flag {
            "--jobs" => {
                let raw = value()?;
                self.jobs = match raw.parse::<usize>() {
                    Ok(n) if n >= 1 => n,
                    _ => bail!("`--jobs` must be a whole number of at least 1, got `{raw}`"),
                };
            }
            "--out" => self.out = Some(PathBuf::from(value()?)),
            "--dry-run" => self.dry_run = true,
            "--summary-only" => self.summary_only = true,
            "--fresh" => self.fresh = true,
            "--slurm" => self.slurm = true,
            "--submit" => self.submit = true,
            "--slurm-config" => self.slurm_config = Some(PathBuf::from(value()?)),
            _ => return self.slurm_flags.take(flag, value),
        }
        Ok(true)
    }

    /// The mode the options ask for, refusing combinations that make no sense.
    pub(crate) fn mode(&self) -> Result<Mode> {
        let slurm_set =
            self.slurm_config.is_some() || self.slurm_flags != slurm::Settings::default();
        ensure!(
            !self.submit || self.slurm,
            "`--submit` submits the Slurm scripts: give `--slurm` with it"
        );
        ensure!(
            !slurm_set || self.slurm,
            "the Slurm settings (--partition, --slurm-config, ...) need `--slurm`"
        );
        let exclusive = [
            (self.dry_run, "--dry-run"),
            (self.summary_only, "--summary-only"),
            (self.slurm, "--slurm"),
        ];
        let given: Vec<&str> = exclusive.iter().filter(|e| e.0).map(|e| e.1).collect();
        ensure!(
            given.len() <= 1,
            "{} cannot be given together",
            given.join(" and ")
        );
        ensure!(
            !(self.fresh && self.summary_only),
            "`--fresh` removes the run folders that `--summary-only` reads"
        );
        Ok(if self.dry_run {
            Mode::DryRun
        } else if self.summary_only {
            Mode::SummaryOnly
        } else if self.slurm {
            Mode::Slurm {
                submit: self.submit,
            }
        } else {
            Mode::Local
        })
    }

    /// The results folder: `--out` (relative to the current folder), else
    /// `results/<target>` in the repository.
    pub(crate) fn out_dir(&self, target: &str) -> Result<PathBuf> {
        match &self.out {
            Some(dir) if dir.is_absolute() => Ok(dir.clone()),
            Some(dir) => Ok(std::env::current_dir()
                .context("reading the current folder")?
                .join(dir)),
            None => Ok(repo_root().join("results").join(target)),
        }
    }

    /// The arguments that give these options' results folder to the aggregation command.
    pub(crate) fn aggregate_args(out: &Path) -> Vec<String> {
        vec![
            "--out".into(),
            out.display().to_string(),
            "--summary-only".into(),
        ]
    }
}

/// What the local runner measured, kept in `DIR/timing.json` for the summary.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Timing {
    /// Wall-clock seconds of the runs (the build before them excluded).
    pub wall_seconds: f64,
    /// Seconds from the start until the last run of each phase ended.
    pub phase_seconds: BTreeMap<String, f64>,
    /// Runs at a time.
    pub jobs: usize,
    /// Runs that ran in that invocation (the others had finished before).
    pub ran: usize,
    /// The first number of `/proc/loadavg` when the runs started.
    pub load_average: Option<String>,
}

impl Timing {
    fn path(out: &Path) -> PathBuf {
        out.join("timing.json")
    }

    /// The timing of the last local run into `out`, if it ran there.
    pub(crate) fn read(out: &Path) -> Option<Timing> {
        let text = fs::read_to_string(Self::path(out)).ok()?;
        let v: Value = serde_json::from_str(&text).ok()?;
        Some(Timing {
            wall_seconds: v["wall_seconds"].as_f64()?,
            phase_seconds: v["phase_seconds"]
                .as_object()?
                .iter()
                .filter_map(|(k, v)| Some((k.clone(), v.as_f64()?)))
                .collect(),
            jobs: v["jobs"].as_u64()? as usize,
            ran: v["ran"].as_u64()? as usize,
            load_average: v["load_average"].as_str().map(str::to_owned),
        })
    }

    fn write(&self, out: &Path) -> Result<()> {
        let v = json!({
            "wall_seconds": self.wall_seconds,
            "phase_seconds": self.phase_seconds,
            "jobs": self.jobs,
            "ran": self.ran,
            "load_average": self.load_average,
        });
        write_atomic(&Self::path(out), &(v.to_string() + "\n"))
    }
}

/// The first number of `/proc/loadavg`, where the system has one.
pub(crate) fn load_average() -> Option<String> {
    let text = fs::read_to_string("/proc/loadavg").ok()?;
    text.split_whitespace().next().map(str::to_owned)
}

/// Runs a target: its manifest as `options` say, with `aggregate` writing the summary and
/// figures from the run folders (given the local runner's timing, where it ran here).
pub(crate) fn run_target(
    manifest: &Manifest,
    options: &Options,
    aggregate: &dyn Fn(Option<&Timing>) -> Result<()>,
) -> Result<()> {
    manifest.check()?;
    let root = repo_root();
    match options.mode()? {
        Mode::DryRun => {
            print!("{}", manifest.listing(&root));
            Ok(())
        }
        Mode::SummaryOnly => {
            let report = status::scan(manifest, None);
            report.print_problems();
            aggregate(Timing::read(&manifest.out).as_ref())
        }
        Mode::Local => {
            let midl = crate::reproduce::build_midl(&root, &manifest.features)?;
            prepare(manifest, options.fresh)?;
            let load = load_average();
            let started = Instant::now();
            let outcome = local::execute(manifest, &midl, &root, options.jobs)?;
            let timing = Timing {
                wall_seconds: started.elapsed().as_secs_f64(),
                phase_seconds: outcome.phase_seconds.clone(),
                jobs: options.jobs,
                ran: outcome.ran,
                load_average: load,
            };
            if outcome.ran > 0 {
                timing.write(&manifest.out)?;
            }
            let timing = Timing::read(&manifest.out);
            aggregate(timing.as_ref())?;
            outcome.into_result()
        }
        Mode::Slurm { submit } => {
            let settings = slurm::Settings::resolve(options)?;
            if submit {
                slurm::find_sbatch()?;
            }
            let midl = crate::reproduce::build_midl(&root, &manifest.features)?;
            prepare(manifest, options.fresh)?;
            // A timing of an earlier local run would not describe these runs.
            let _ = fs::remove_file(Timing::path(&manifest.out));
            let written = slurm::write(manifest, &settings, &root, &midl)?;
            eprintln!(
                "wrote {} job arrays and the aggregation job into {} ({} runs)",
                written.arrays.len(),
                written.dir.display(),
                manifest.runs.len()
            );
            if submit {
                let jobs = slurm::submit(&written)?;
                for (name, id) in &jobs {
                    println!("{name} {id}");
                }
                eprintln!(
                    "submitted; `cargo xtask sweep status {}` shows how far the runs are",
                    manifest.out.display()
                );
            } else {
                eprintln!(
                    "submit them with `bash {}` (or with --submit)",
                    written.dir.join("submit.sh").display()
                );
            }
            Ok(())
        }
    }
}

/// Gets the run folders ready: with `fresh` all removed; otherwise a folder left by another
/// command line for its id (by `sweep.json`) is removed, and so is every run that starts from
/// a removed one. Then writes `DIR/manifest.json` and each run's `sweep.json`.
pub(crate) fn prepare(manifest: &Manifest, fresh: bool) -> Result<()> {
    let mut reset: BTreeSet<&str> = BTreeSet::new();
    for run in &manifest.runs {
        let record = sweep_record(run);
        let stale = fresh
            || run.after.as_deref().is_some_and(|a| reset.contains(a))
            || (run.dir.exists()
                && fs::read_to_string(run.dir.join("sweep.json"))
                    .ok()
                    .and_then(|t| serde_json::from_str::<Value>(&t).ok())
                    .is_none_or(|v| v != record));
        if stale {
            reset.insert(&run.id);
            if run.dir.exists() {
                fs::remove_dir_all(&run.dir)
                    .with_context(|| format!("removing the old run {}", run.dir.display()))?;
            }
        }
        fs::create_dir_all(&run.dir).with_context(|| format!("creating {}", run.dir.display()))?;
        write_atomic(&run.dir.join("sweep.json"), &(record.to_string() + "\n"))?;
    }
    let text = serde_json::to_string_pretty(&manifest.to_json()).expect("a manifest serialises");
    write_atomic(&manifest.out.join("manifest.json"), &(text + "\n"))
}

/// What `sweep.json` holds for `run`.
fn sweep_record(run: &Run) -> Value {
    json!({ "id": run.id, "phase": run.phase.name(), "args": run.args })
}

/// The last `n` lines of `path` (empty if it cannot be read).
pub(crate) fn tail(path: &Path, n: usize) -> String {
    let text = fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

/// `cargo xtask sweep status DIR`.
pub(crate) fn status_command(args: &[String]) -> Result<()> {
    let [what, dir] = args else {
        bail!("usage: cargo xtask sweep status DIR");
    };
    ensure!(
        what == "status",
        "unknown `sweep` command `{what}` (known: status)"
    );
    let manifest = Manifest::read(Path::new(dir))?;
    let slurm = status::squeue(&manifest.out);
    let report = status::scan(&manifest, slurm.as_ref());
    print!("{}", report.text(&manifest));
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A manifest of `runs` (id, phase, after) under `/r/out`.
    pub(crate) fn manifest(runs: &[(&str, Phase, Option<&str>)]) -> Manifest {
        let out = PathBuf::from("/r/out");
        Manifest {
            target: "test".into(),
            out: out.clone(),
            features: vec!["mujoco".into()],
            runs: runs
                .iter()
                .map(|&(id, phase, after)| {
                    let mut run = Run::new(
                        id.into(),
                        phase,
                        vec![
                            "configs/x.toml".into(),
                            "--set".into(),
                            format!("seed={id}"),
                        ],
                        out.join("runs").join(id),
                    );
                    run.after = after.map(str::to_owned);
                    run
                })
                .collect(),
            aggregate: vec!["reproduce".into(), "test".into()],
        }
    }

    #[test]
    fn a_manifest_refuses_twice_an_id_and_a_run_before_the_one_it_starts_from() {
        use Phase::*;
        assert!(
            manifest(&[("a", Pretrain, None), ("b", Finetune, Some("a"))])
                .check()
                .is_ok()
        );
        let e = manifest(&[("a", Pretrain, None), ("a", Pretrain, None)])
            .check()
            .unwrap_err();
        assert!(e.to_string().contains("`a` twice"), "{e}");
        let e = manifest(&[("b", Finetune, Some("a")), ("a", Pretrain, None)])
            .check()
            .unwrap_err();
        assert!(e.to_string().contains("not an earlier run"), "{e}");
        let e = manifest(&[("a b", Pretrain, None)]).check().unwrap_err();
        assert!(e.to_string().contains("`a b`"), "{e}");
    }

    #[test]
    fn the_listing_shows_every_run_with_its_command_and_the_json_reads_back() {
        use Phase::*;
        let mut m = manifest(&[("p", Pretrain, None), ("f", Finetune, Some("p"))]);
        m.runs[1].args.insert(0, "env.winds=[[0.3,0.3]]".into());
        let text = m.listing(Path::new("/r"));
        assert!(
            text.starts_with("# reproduce test: 2 runs (1 pretrain, 1 finetune), results in out\n"),
            "{text}"
        );
        assert!(
            text.contains("f  finetune  after: p  leaves: out/runs/f/result.json\n"),
            "{text}"
        );
        assert!(
            text.contains("    midl finetune 'env.winds=[[0.3,0.3]]' configs/x.toml --set seed=f --out out/runs/f\n"),
            "{text}"
        );
        let dir = std::env::temp_dir().join(format!("xtask-manifest-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        fs::write(dir.join("manifest.json"), m.to_json().to_string()).unwrap();
        assert_eq!(Manifest::read(&dir).unwrap(), m);
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn shell_quoting_keeps_plain_words_and_quotes_the_rest() {
        assert_eq!(shell_quote("--set"), "--set");
        assert_eq!(shell_quote("seed=3"), "seed=3");
        assert_eq!(shell_quote("a b"), "'a b'");
        assert_eq!(shell_quote("it's"), r"'it'\''s'");
        assert_eq!(shell_quote(""), "''");
        assert_eq!(shell_quote("[[0.3,0.3]]"), "'[[0.3,0.3]]'");
    }

    #[test]
    fn options_refuse_combinations_that_make_no_sense() {
        let mode = |flags: &[&str]| {
            let mut o = Options::default();
            for f in flags {
                let (flag, v) = f.split_once(' ').unwrap_or((f, ""));
                let v = v.to_owned();
                assert!(o.take(flag, &mut || Ok(v.clone())).unwrap(), "{flag}");
            }
            o.mode()
        };
        assert_eq!(mode(&[]).unwrap(), Mode::Local);
        assert_eq!(mode(&["--dry-run"]).unwrap(), Mode::DryRun);
        assert_eq!(
            mode(&["--slurm", "--submit", "--partition gpu"]).unwrap(),
            Mode::Slurm { submit: true }
        );
        let e = mode(&["--submit"]).unwrap_err();
        assert!(e.to_string().contains("give `--slurm`"), "{e}");
        let e = mode(&["--partition gpu"]).unwrap_err();
        assert!(e.to_string().contains("need `--slurm`"), "{e}");
        let e = mode(&["--slurm", "--dry-run"]).unwrap_err();
        assert!(e.to_string().contains("cannot be given together"), "{e}");
        let mut o = Options::default();
        assert!(!o.take("--seeds", &mut || Ok("1".into())).unwrap());
        assert!(o.take("--jobs", &mut || Ok("0".into())).is_err());
    }

    #[test]
    fn prepare_keeps_runs_of_the_same_command_and_restarts_the_others_and_their_dependents() {
        use Phase::*;
        let root = std::env::temp_dir().join(format!("xtask-prepare-{}", std::process::id()));
        let _ = fs::remove_dir_all(&root);
        let mut m = manifest(&[
            ("p", Pretrain, None),
            ("f", Finetune, Some("p")),
            ("q", Pretrain, None),
        ]);
        m.out = root.clone();
        for run in &mut m.runs {
            run.dir = root.join("runs").join(&run.id);
        }
        prepare(&m, false).unwrap();
        for run in &m.runs {
            fs::write(run.dir.join("result.json"), "{}").unwrap();
        }
        prepare(&m, false).unwrap();
        assert!(
            m.runs.iter().all(Run::is_done),
            "the same command lines are kept"
        );
        m.runs[0].args.push("--set".into());
        prepare(&m, false).unwrap();
        let done: Vec<bool> = m.runs.iter().map(Run::is_done).collect();
        assert_eq!(done, [false, false, true], "p changed, f starts from it");
        prepare(&m, true).unwrap();
        assert!(!m.runs[2].is_done(), "--fresh restarts every run");
        assert!(Manifest::read(&root).unwrap() == m);
        fs::remove_dir_all(root).unwrap();
    }
}
