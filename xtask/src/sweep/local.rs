//! The local runner: a manifest's runs as `midl` processes on this machine, `jobs` at a time.
//!
//! A run starts once the run it starts from has finished; a run whose outputs are there is
//! skipped, and one whose folder holds an earlier attempt's config continues with `--resume`
//! (from its checkpoint, or from the start when it had none). Each attempt's output is
//! appended to the run's `midl.log`. A failed run does not stop the others: the runs that
//! start from it are left out, and the end lists each failure with its id, its exit status
//! and the last lines of its log.

use std::collections::BTreeMap;
use std::fs;
use std::io::Write as _;
use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

use super::{tail, Manifest, Run};

/// How many lines of a failed run's log the report shows.
pub(crate) const LOG_LINES: usize = 15;

/// A run that failed.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Failure {
    pub id: String,
    /// `exit status 101`, `killed by signal 9`, or what is missing.
    pub status: String,
    /// The last lines of its `midl.log`.
    pub log_tail: String,
}

impl Failure {
    /// The report of one failure, its log's last lines indented.
    pub(crate) fn text(&self) -> String {
        let mut s = format!("{} failed ({})", self.id, self.status);
        if !self.log_tail.is_empty() {
            s.push_str("; the last lines of its midl.log:");
            for line in self.log_tail.lines() {
                s.push_str("\n    ");
                s.push_str(line);
            }
        }
        s
    }
}

/// What one execution did.
#[derive(Debug, Default)]
pub(crate) struct Outcome {
    /// Runs started by this execution.
    pub ran: usize,
    /// Runs whose outputs were there already.
    pub skipped: usize,
    pub failed: Vec<Failure>,
    /// Runs left out because the run they start from failed.
    pub blocked: Vec<String>,
    /// Seconds from the start until the last run of each phase ended.
    pub phase_seconds: BTreeMap<String, f64>,
}

impl Outcome {
    /// `Ok` when every run finished; otherwise an error that lists the failures.
    pub(crate) fn into_result(self) -> Result<()> {
        if self.failed.is_empty() {
            return Ok(());
        }
        let mut text = format!(
            "{} of the runs failed (the summary marks what is missing)",
            self.failed.len()
        );
        for f in &self.failed {
            text.push_str("\n  ");
            text.push_str(&f.text().replace('\n', "\n  "));
        }
        if !self.blocked.is_empty() {
            text.push_str(&format!(
                "\n  left out, since the run they start from failed: {}",
                self.blocked.join(", ")
            ));
        }
        bail!(text)
    }
}

#[derive(Debug)]
enum State {
    Waiting,
    Running(Child, Instant),
    Done,
    Failed,
    Blocked,
}

/// `exit status N` or `killed by signal N`.
pub(crate) fn describe(status: ExitStatus) -> String {
    if let Some(code) = status.code() {
        return format!("exit status {code}");
    }
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(signal) = status.signal() {
            return format!("killed by signal {signal}");
        }
    }
    status.to_string()
}

/// This machine's name, as the `attempt` files record it.
pub(crate) fn hostname() -> String {
    fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_owned())
        .unwrap_or_else(|_| "localhost".to_owned())
}

/// Starts one attempt of `run`: `--resume` when an earlier one wrote its config.
fn start(run: &Run, midl: &Path, root: &Path) -> Result<Child> {
    fs::create_dir_all(&run.dir).with_context(|| format!("creating {}", run.dir.display()))?;
    let _ = fs::remove_file(run.dir.join("exit-status"));
    let args = if run.has_started() {
        run.resume_args()
    } else {
        run.start_args()
    };
    let log_path = run.dir.join("midl.log");
    let mut log = fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    writeln!(
        log,
        "== {} on {}: midl {}",
        run.id,
        hostname(),
        args.join(" ")
    )
    .with_context(|| format!("writing {}", log_path.display()))?;
    let err = log.try_clone().context("sharing the log file")?;
    let child = Command::new(midl)
        .args(&args)
        .current_dir(root)
        .stdin(Stdio::null())
        .stdout(log)
        .stderr(err)
        .spawn()
        .with_context(|| format!("starting {} for {}", midl.display(), run.id))?;
    fs::write(
        run.dir.join("attempt"),
        format!("{} {}\n", hostname(), child.id()),
    )
    .with_context(|| format!("writing {}", run.dir.join("attempt").display()))?;
    Ok(child)
}

/// Records how `run`'s attempt ended; `Err` with the failure when it did not finish.
fn finish(run: &Run, status: ExitStatus) -> Result<(), Failure> {
    let _ = fs::remove_file(run.dir.join("attempt"));
    let code = status
        .code()
        .map_or_else(|| "signal".to_owned(), |c| c.to_string());
    let _ = fs::write(run.dir.join("exit-status"), code + "\n");
    let log = run.dir.join("midl.log");
    let failure = |what: String| Failure {
        id: run.id.clone(),
        status: what,
        log_tail: tail(&log, LOG_LINES),
    };
    if !status.success() {
        return Err(failure(describe(status)));
    }
    let missing: Vec<&str> = run
        .outputs
        .iter()
        .filter(|f| !run.dir.join(f).is_file())
        .map(String::as_str)
        .collect();
    if !missing.is_empty() {
        return Err(failure(format!(
            "exit status 0, but it left no {}",
            missing.join(", ")
        )));
    }
    Ok(())
}

/// Executes `manifest` with `jobs` processes of `midl`, each in `root` (see the module docs).
pub(crate) fn execute(
    manifest: &Manifest,
    midl: &Path,
    root: &Path,
    jobs: usize,
) -> Result<Outcome> {
    let index = manifest.index();
    let mut states: Vec<State> = manifest
        .runs
        .iter()
        .map(|r| {
            if r.is_done() {
                State::Done
            } else {
                State::Waiting
            }
        })
        .collect();
    let mut outcome = Outcome {
        skipped: states.iter().filter(|s| matches!(s, State::Done)).count(),
        ..Outcome::default()
    };
    let total = manifest.runs.len();
    let todo = total - outcome.skipped;
    if outcome.skipped > 0 {
        eprintln!(
            "{} of {total} runs finished before; running the other {todo}, {jobs} at a time",
            outcome.skipped
        );
    } else {
        eprintln!("running {total} runs, {jobs} at a time");
    }
    let started = Instant::now();
    let mut ended = 0;
    loop {
        let mut running = states
            .iter()
            .filter(|s| matches!(s, State::Running(..)))
            .count();
        for (i, run) in manifest.runs.iter().enumerate() {
            if running >= jobs {
                break;
            }
            if !matches!(states[i], State::Waiting) {
                continue;
            }
            let parent = run.after.as_deref().map(|a| &states[index[a]]);
            match parent {
                Some(State::Failed | State::Blocked) => {
                    states[i] = State::Blocked;
                    outcome.blocked.push(run.id.clone());
                    ended += 1;
                }
                None | Some(State::Done) => {
                    let child = start(run, midl, root)?;
                    states[i] = State::Running(child, Instant::now());
                    outcome.ran += 1;
                    running += 1;
                }
                Some(_) => {}
            }
        }
        let mut progressed = false;
        for (i, run) in manifest.runs.iter().enumerate() {
            let State::Running(child, since) = &mut states[i] else {
                continue;
            };
            let Some(status) = child
                .try_wait()
                .with_context(|| format!("waiting for {}", run.id))?
            else {
                continue;
            };
            let seconds = since.elapsed().as_secs_f64();
            progressed = true;
            ended += 1;
            let phase = run.phase.name().to_owned();
            let at = started.elapsed().as_secs_f64();
            let slot = outcome.phase_seconds.entry(phase).or_insert(0.0);
            *slot = slot.max(at);
            match finish(run, status) {
                Ok(()) => {
                    eprintln!("[{ended}/{todo}] {} finished ({seconds:.1} s)", run.id);
                    states[i] = State::Done;
                }
                Err(failure) => {
                    eprintln!("[{ended}/{todo}] {}", failure.text());
                    outcome.failed.push(failure);
                    states[i] = State::Failed;
                }
            }
        }
        let busy = states
            .iter()
            .any(|s| matches!(s, State::Running(..) | State::Waiting));
        if !busy {
            break;
        }
        if !progressed {
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    Ok(outcome)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sweep::tests::manifest;
    use crate::sweep::Phase::*;

    /// A stand-in for `midl`: writes result.json into the folder after `--out` (or
    /// `--resume`), unless its arguments hold `fail`, then exits 3.
    fn fake_midl(dir: &Path) -> std::path::PathBuf {
        let path = dir.join("fake-midl");
        fs::write(
            &path,
            "#!/bin/bash\nout=''\nwhile [ $# -gt 0 ]; do\n  case $1 in --out|--resume) out=$2; shift;; \
             *fail*) echo 'error: it failed on purpose' >&2; exit 3;; esac\n  shift\ndone\n\
             echo \"{}\" > \"$out/result.json\"\n",
        )
        .unwrap();
        let mut perm = fs::metadata(&path).unwrap().permissions();
        std::os::unix::fs::PermissionsExt::set_mode(&mut perm, 0o755);
        fs::set_permissions(&path, perm).unwrap();
        path
    }

    #[test]
    fn runs_after_their_parents_skip_finished_ones_and_report_failures_with_their_log() {
        let root = std::env::temp_dir().join(format!("xtask-local-{}", std::process::id()));
        let _ = fs::remove_dir_all(&root);
        fs::create_dir_all(&root).unwrap();
        let midl = fake_midl(&root);
        let mut m = manifest(&[
            ("a", Pretrain, None),
            ("b", Pretrain, None),
            ("a1", Finetune, Some("a")),
            ("b1", Finetune, Some("b")),
            ("b2", Finetune, Some("b1")),
            ("c", Finetune, None),
        ]);
        m.out = root.clone();
        for run in &mut m.runs {
            run.dir = root.join("runs").join(&run.id);
            let n = run.args.len();
            run.args[n - 1] = run.dir.display().to_string();
        }
        m.runs[1].args.push("fail".into());
        crate::sweep::prepare(&m, false).unwrap();
        let outcome = execute(&m, &midl, &root, 2).unwrap();
        assert_eq!((outcome.ran, outcome.skipped), (4, 0));
        assert_eq!(outcome.blocked, ["b1", "b2"]);
        assert_eq!(outcome.failed.len(), 1);
        let f = &outcome.failed[0];
        assert_eq!((f.id.as_str(), f.status.as_str()), ("b", "exit status 3"));
        assert!(f.log_tail.contains("it failed on purpose"), "{}", f.text());
        let done: Vec<bool> = m.runs.iter().map(Run::is_done).collect();
        assert_eq!(done, [true, false, true, false, false, true]);
        let err = outcome.into_result().unwrap_err().to_string();
        assert!(err.contains("b failed (exit status 3)"), "{err}");
        assert!(
            err.contains("left out, since the run they start from failed: b1, b2"),
            "{err}"
        );

        // Again, with b fixed: only b and the runs after it run; b resumes its folder if it
        // got as far as a config.
        m.runs[1].args.pop();
        crate::sweep::prepare(&m, false).unwrap();
        let outcome = execute(&m, &midl, &root, 3).unwrap();
        assert_eq!((outcome.ran, outcome.skipped), (3, 3));
        assert!(outcome.failed.is_empty() && outcome.blocked.is_empty());
        assert!(m.runs.iter().all(Run::is_done));
        let log = fs::read_to_string(m.runs[4].dir.join("midl.log")).unwrap();
        assert!(log.starts_with("== b2 on "), "{log}");
        fs::remove_dir_all(root).unwrap();
    }
}
