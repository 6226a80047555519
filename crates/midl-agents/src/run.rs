//! A pretraining run with its output folder: what `midl pretrain` does.
//!
//! The folder receives, each file written atomically:
//!
//! - `config.toml`: the fully resolved config (every key), written before training starts;
//! - `metrics.csv`: one row per episode ([`MetricsRow::HEADER`](crate::MetricsRow::HEADER)),
//!   appended and flushed at each episode's end (not atomic: a resume cuts it back to its
//!   checkpoint's rows); no timings, so that two runs of one config give the same bytes;
//! - `checkpoint/`: with `checkpoint_every = N`, everything a resume needs, replaced as a whole
//!   every N steps ([`crate::checkpoint`]; [`resume_pretrain`] continues from it);
//! - `visits.csv`: `skill,x,y`, states each skill visited (for the figure);
//! - `result.json`: the [`RunResult`], the last file written, so its presence marks a finished
//!   run.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use midl_envs::point_mass_wind::quadrant;
use serde::{Deserialize, Serialize};

use crate::checkpoint;
use crate::output::RunDir;
use crate::pretrain::{MetricsRow, PretrainOutcome, Pretrainer};
use crate::{Error, ExperimentConfig, Result};

/// The summary of a finished run, written as `result.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunResult {
    /// `ump`, `euclid` or `midl`.
    pub method: String,
    /// `skill`, `em`, `ot` or `shared`.
    pub matching: String,
    /// The run's seed.
    pub seed: u64,
    /// Environment steps.
    pub steps: usize,
    /// The environment's winds, quadrants I to IV.
    pub true_winds: Vec<[f64; 2]>,
    /// Each member's learned wind, in member order (`null` without wind members).
    pub learned_winds: Option<Vec<[f64; 2]>>,
    /// For each true wind, the member matched with it one-to-one (`null` if unmatched).
    pub member_of_wind: Vec<Option<usize>>,
    /// For each true wind, the distance to its matched member (`null` if unmatched).
    pub wind_distance: Vec<Option<f64>>,
    /// True winds matched by a member within [`RECOVERY_TOLERANCE`](crate::RECOVERY_TOLERANCE).
    pub winds_recovered: usize,
    /// Whether all four winds are recovered.
    pub recovered: bool,
    /// The gate's accuracy against the true quadrant on the last update batch (`null` if none).
    pub gate_accuracy: Option<f64>,
    /// Transitions collected by each skill, `z'` last.
    pub transitions_per_skill: Vec<usize>,
    /// For each skill, `z'` last, the quadrant (0 = I, ..., 3 = IV) that holds most of the
    /// states in its sub-buffer at the end (the states of `visits.csv`; `null` for a skill
    /// without data).
    pub skill_quadrants: Vec<Option<usize>>,
    /// How many different quadrants the skills of `Z` (not `z'`) hold: 4 when each of four
    /// skills ends in a quadrant of its own, as the paper's Figure 2 shows MIDL's skills; 0
    /// for UMP, which has no skills but `z'`.
    pub distinct_skill_quadrants: usize,
    /// Wall-clock seconds of the pretraining (setup included, writing the files excluded).
    pub seconds: f64,
    /// Environment steps per second.
    pub steps_per_second: f64,
    /// Threads midl-core used.
    pub threads: usize,
    /// Set when the run was resumed on another kind of CPU than it started on, saying which
    /// ([`crate::cpu::note`]); absent otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpu_note: Option<String>,
}

impl RunResult {
    /// The summary of `outcome`, a run of `config`.
    pub fn new(config: &ExperimentConfig, outcome: &PretrainOutcome) -> Self {
        let m = outcome.wind_match.as_ref();
        let gate_accuracy = outcome
            .metrics
            .rows
            .last()
            .map(|r| r.gate_accuracy)
            .filter(|a| a.is_finite());
        let skill_quadrants = skill_quadrants(config, outcome);
        RunResult {
            method: config.method.name().to_owned(),
            matching: serde_plain(&config.matching),
            seed: config.seed,
            steps: config.steps,
            true_winds: outcome.true_winds.to_vec(),
            learned_winds: outcome.learned_winds.clone(),
            member_of_wind: m.map_or_else(|| vec![None; 4], |m| m.member_of_wind.clone()),
            wind_distance: m.map_or_else(
                || vec![None; 4],
                |m| {
                    m.distance
                        .iter()
                        .map(|&d| d.is_finite().then_some(d))
                        .collect()
                },
            ),
            winds_recovered: m.map_or(0, |m| m.recovered_count),
            recovered: m.is_some_and(|m| m.recovered),
            gate_accuracy,
            transitions_per_skill: outcome.transitions_per_skill.clone(),
            distinct_skill_quadrants: distinct_quadrants(config, &skill_quadrants),
            skill_quadrants,
            seconds: outcome.seconds,
            steps_per_second: config.steps as f64 / outcome.seconds.max(1e-12),
            threads: config.threads,
            cpu_note: None,
        }
    }
}

/// The majority quadrant of each acting skill's visited states, `z'` last (see
/// [`RunResult::skill_quadrants`]).
fn skill_quadrants(config: &ExperimentConfig, outcome: &PretrainOutcome) -> Vec<Option<usize>> {
    majority_quadrants(&config.skills(), &outcome.visits)
}

/// How many different quadrants the skills of `Z` hold, from `quadrants` (one per acting
/// skill, in [`ExperimentConfig::skills`] order); `z'` is left out.
fn distinct_quadrants(config: &ExperimentConfig, quadrants: &[Option<usize>]) -> usize {
    let mut held: Vec<usize> = config
        .skills()
        .into_iter()
        .zip(quadrants)
        .filter(|&(z, _)| z < config.ensemble.num_members)
        .filter_map(|(_, &q)| q)
        .collect();
    held.sort_unstable();
    held.dedup();
    held.len()
}

/// For each of `skills`, the quadrant holding most of its `visits` (`(skill, x, y)`), the lower
/// quadrant on a tie, `None` without visits.
fn majority_quadrants(skills: &[usize], visits: &[(usize, f32, f32)]) -> Vec<Option<usize>> {
    let num_skills = skills.iter().max().map_or(0, |&z| z + 1);
    let mut counts = vec![[0usize; 4]; num_skills];
    for &(z, x, y) in visits {
        counts[z][quadrant([f64::from(x), f64::from(y)])] += 1;
    }
    skills
        .iter()
        .map(|&z| {
            let c = counts[z];
            let best = (0..4).max_by_key(|&q| (c[q], std::cmp::Reverse(q)))?;
            (c[best] > 0).then_some(best)
        })
        .collect()
}

/// A unit enum's serde name (`"em"`).
fn serde_plain<E: Serialize>(e: &E) -> String {
    serde_json::to_value(e)
        .ok()
        .and_then(|v| v.as_str().map(str::to_owned))
        .unwrap_or_default()
}

/// How far [`run_pretrain_with`] and [`resume_pretrain`] go (and the latent runs): a stop for
/// tests, a stop on request, and the progress line.
#[derive(Debug, Clone, Default)]
pub struct RunControl {
    /// Stop after this many environment steps (after the checkpoint of that step, if one is
    /// due), leaving the folder as a kill between two steps would: what was written so far and
    /// no `result.json`. `None` runs to the end. For the tests of resume.
    pub stop_after: Option<usize>,
    /// Show a progress line on stderr (steps done, steps per second, the time left, the latest
    /// episode's return), redrawn at most five times a second; only when stderr is a terminal,
    /// so that logs and pipes get none. The `midl` binary turns it on.
    pub progress: bool,
    /// A stop request, set from elsewhere (the `midl` binary sets it on SIGTERM or SIGINT).
    /// Checked between steps: once it is set, the toy stops after the step it is in, a latent
    /// run at the end of the episode it is in (the only place its checkpoint can be taken),
    /// writes a checkpoint there whether or not `checkpoint_every` asks for one, and returns
    /// [`Error::Stopped`]; a resume then ends with the bytes of a run never stopped. A run
    /// whose last step comes first finishes as usual.
    pub stop: Option<Arc<AtomicBool>>,
}

impl RunControl {
    /// Whether [`RunControl::stop`] is set.
    pub(crate) fn stop_requested(&self) -> bool {
        self.stop.as_ref().is_some_and(|s| s.load(Ordering::SeqCst))
    }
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

/// Validates `config`, builds every component, creates `out`, writes the resolved config,
/// pretrains, and writes the metrics, the visited states and the result. Nothing is written when
/// a setting is refused.
///
/// # Errors
/// A config error (before anything is written), a training failure, or an output file that
/// cannot be written.
pub fn run_pretrain(config: &ExperimentConfig, out: &Path) -> Result<RunResult> {
    Ok(run_pretrain_with(config, out, RunControl::default())?
        .expect("a run without a stop runs to the end"))
}

/// [`run_pretrain`] with a [`RunControl`]; `None` when the control stopped the run early.
///
/// `metrics.csv` is written as the run goes, one row at each episode's end; with
/// `checkpoint_every = N` the folder `checkpoint/` is replaced every N steps
/// ([`crate::checkpoint`]). A previous run's checkpoint and result in `out` are removed first.
///
/// # Errors
/// As [`run_pretrain`].
pub fn run_pretrain_with(
    config: &ExperimentConfig,
    out: &Path,
    control: RunControl,
) -> Result<Option<RunResult>> {
    config.validate()?;
    // The folder is created only once every component has accepted its settings.
    let run = Pretrainer::new(config)?;
    let dir = RunDir::create(out)?;
    for stale in [checkpoint::DIR, "checkpoint.old", "checkpoint.tmp"] {
        let path = out.join(stale);
        if path.exists() {
            std::fs::remove_dir_all(&path).map_err(|source| Error::Io { path, source })?;
        }
    }
    let result = out.join("result.json");
    if result.exists() {
        std::fs::remove_file(&result).map_err(|source| Error::Io {
            path: result.clone(),
            source,
        })?;
    }
    dir.write("config.toml", config.to_toml().as_bytes())?;
    let metrics = MetricsFile::create(&out.join("metrics.csv"), MetricsRow::HEADER)?;
    drive(run, &dir, metrics, control)
}

/// Continues the killed run in `out` from `out/config.toml` and the newest complete checkpoint
/// in `out` ([`crate::checkpoint::latest`]), or from the start if the run was killed before its
/// first checkpoint. `metrics.csv` is first cut back to the checkpoint's rows, then appended
/// to; the run ends as [`run_pretrain`] does. With one thread, the files are then the bytes an
/// uninterrupted run writes (the timings of `result.json` aside). `None` when the control
/// stopped the run early.
///
/// # Errors
/// [`Error::Resume`] if `out` has no `config.toml` or already holds a `result.json`;
/// [`Error::Checkpoint`] for a truncated or mismatched checkpoint, naming the file; then as
/// [`run_pretrain`].
pub fn resume_pretrain(out: &Path, control: RunControl) -> Result<Option<RunResult>> {
    let resume = |reason: &str| Error::Resume {
        path: out.to_owned(),
        reason: reason.to_owned(),
    };
    let text = std::fs::read_to_string(out.join("config.toml"))
        .map_err(|_| resume("it has no readable config.toml, so it is no run folder"))?;
    if out.join("result.json").exists() {
        return Err(resume("the run finished (result.json exists)"));
    }
    let config = ExperimentConfig::load(&text, &[])?;
    let mut run = Pretrainer::new(&config)?;
    let dir = RunDir::create(out)?;
    let path = out.join("metrics.csv");
    let metrics = match checkpoint::latest(out) {
        Some(ck) => {
            let bytes = run.restore_checkpoint(&ck)?;
            MetricsFile::open_at(&path, bytes)?
        }
        None => MetricsFile::create(&path, MetricsRow::HEADER)?,
    };
    drive(run, &dir, metrics, control)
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

/// Runs `run` to its end (or the control's stop), appending each episode's row to `metrics`
/// and writing the checkpoints, then the closing files.
fn drive(
    mut run: Pretrainer<'_>,
    dir: &RunDir,
    mut metrics: MetricsFile,
    control: RunControl,
) -> Result<Option<RunResult>> {
    let every = run.config.checkpoint_every;
    let mut progress = Progress::new(control.progress, run.steps_done, run.config.steps);
    while !run.is_done() {
        if run.step()? {
            let row = run
                .metrics
                .rows
                .last()
                .expect("a finished episode has its row");
            metrics.append_line(&row.to_csv())?;
        }
        let n = run.steps_done;
        let due = every > 0 && n.is_multiple_of(every) && !run.is_done();
        let stop = control.stop_requested() && !run.is_done();
        if due || stop {
            metrics.sync()?;
            run.save_checkpoint(dir.path(), metrics.bytes)?;
        }
        if let Some(p) = progress.as_mut() {
            p.update(n, run.metrics.rows.last().map(|r| r.episode_return));
        }
        if control.stop_after == Some(n) {
            return Ok(None);
        }
        if stop {
            if let Some(p) = &progress {
                p.finish();
            }
            return Err(Error::Stopped {
                path: dir.path().join(checkpoint::DIR),
                step: n,
            });
        }
    }
    if let Some(p) = &progress {
        p.finish();
    }
    metrics.sync()?;
    let config = run.config;
    let cpu_note = crate::cpu::note(&run.cpus);
    let outcome = run.finish();
    let mut visits = String::from("skill,x,y\n");
    for (z, x, y) in &outcome.visits {
        visits.push_str(&format!("{z},{x},{y}\n"));
    }
    dir.write("visits.csv", visits.as_bytes())?;
    let result = RunResult {
        cpu_note,
        ..RunResult::new(config, &outcome)
    };
    let json = serde_json::to_string_pretty(&result).expect("a run result serialises") + "\n";
    dir.write("result.json", json.as_bytes())?;
    Ok(Some(result))
}

#[cfg(test)]
mod tests {
    use super::majority_quadrants;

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

    #[test]
    fn each_skill_gets_the_quadrant_of_most_of_its_states() {
        let visits = [
            (0, 1.0, 2.0),
            (0, -1.0, 2.0),
            (0, 3.0, 0.0), // on the axis: quadrant I
            (1, -1.0, -1.0),
            (2, 0.5, -4.0),
            (2, -0.5, -4.0),
        ];
        assert_eq!(
            majority_quadrants(&[0, 1, 2, 3], &visits),
            vec![Some(0), Some(2), Some(2), None],
            "a tie goes to the lower quadrant; a skill without data has none"
        );
        assert_eq!(majority_quadrants(&[3], &visits), vec![None]);
    }

    #[test]
    fn distinct_quadrants_count_the_skills_of_z_only() {
        use super::distinct_quadrants;
        use crate::{ExperimentConfig, Method};
        let midl = ExperimentConfig::default();
        let q = [Some(0), Some(2), Some(2), Some(3), Some(1)];
        assert_eq!(distinct_quadrants(&midl, &q), 3, "z' (last) is left out");
        let ump = ExperimentConfig {
            method: Method::Ump,
            ..ExperimentConfig::default()
        };
        assert_eq!(
            distinct_quadrants(&ump, &[Some(1)]),
            0,
            "UMP acts with z' alone"
        );
    }
}
