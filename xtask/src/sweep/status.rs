//! `cargo xtask sweep status DIR`: how many runs of a sweep are done, running, pending or
//! failed, from the run folders, with Slurm's view (`squeue`) where the sweep was submitted.
//!
//! A run is done when its outputs are there. Otherwise Slurm's word counts first: a task that
//! `squeue` lists is running or pending as it says. Then the folder: an `attempt` file of a
//! live process on this machine means running (of a process elsewhere, running as far as the
//! folder tells); an `exit-status` of 130 or 143 means stopped with a checkpoint (pending: it
//! continues when run again), any other one failed; a folder with the run's config but
//! neither is an attempt killed part-way (pending as well).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs;
use std::path::Path;
use std::process::Command;

use serde_json::Value;

use super::local::{hostname, Failure, LOG_LINES};
use super::{tail, Manifest, Run};

/// Where one run stands.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum RunState {
    Done,
    /// Running, and where (`this machine`, `on node7`, `on Slurm`).
    Running(String),
    Pending(Pending),
    Failed(Failure),
}

/// Why a run is pending.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Pending {
    /// Not started yet (or queued).
    New,
    /// Stopped part-way: it continues from its checkpoint when run again.
    Stopped,
    /// The run it starts from failed.
    AfterFailure,
}

/// What `squeue` says about a submitted sweep.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct SlurmView {
    /// Each job's name and id, from `jobs.json`.
    pub jobs: Vec<(String, String)>,
    /// Each listed run's compact Slurm state (`R`, `PD`, `CG`, ...).
    pub states: BTreeMap<String, String>,
    /// Why `squeue` gave nothing, if it did not answer.
    pub trouble: Option<String>,
}

/// The sweep's jobs and what `squeue` lists of them; `None` when the sweep was not submitted.
pub(crate) fn squeue(out: &Path) -> Option<SlurmView> {
    let dir = out.join("slurm");
    let jobs: Value =
        serde_json::from_str(&fs::read_to_string(dir.join("jobs.json")).ok()?).ok()?;
    let arrays: Value =
        serde_json::from_str(&fs::read_to_string(dir.join("arrays.json")).ok()?).ok()?;
    let jobs: Vec<(String, String)> = jobs
        .as_object()?
        .iter()
        .filter_map(|(k, v)| Some((k.clone(), v.as_str()?.to_owned())))
        .collect();
    let mut view = SlurmView {
        jobs: jobs.clone(),
        ..SlurmView::default()
    };
    // array job id -> (task index -> run id)
    let mut tasks: BTreeMap<String, BTreeMap<String, String>> = BTreeMap::new();
    for a in arrays.as_array()? {
        let name = a["name"].as_str()?;
        let Some((_, id)) = jobs.iter().find(|(n, _)| n == name) else {
            continue;
        };
        let map = a["tasks"]
            .as_object()?
            .iter()
            .filter_map(|(t, r)| Some((t.clone(), r.as_str()?.to_owned())))
            .collect();
        tasks.insert(id.clone(), map);
    }
    match Command::new("squeue")
        .args(["-h", "-r", "--me", "-o", "%F %K %t"])
        .output()
    {
        Ok(o) if o.status.success() => {
            for line in String::from_utf8_lossy(&o.stdout).lines() {
                let mut parts = line.split_whitespace();
                let (Some(job), Some(task), Some(state)) =
                    (parts.next(), parts.next(), parts.next())
                else {
                    continue;
                };
                if let Some(run) = tasks.get(job).and_then(|t| t.get(task)) {
                    view.states.insert(run.clone(), state.to_owned());
                }
            }
        }
        Ok(o) => {
            view.trouble = Some(format!(
                "squeue failed: {}",
                String::from_utf8_lossy(&o.stderr).trim()
            ))
        }
        Err(e) => view.trouble = Some(format!("no squeue here ({e})")),
    }
    Some(view)
}

/// Whether process `pid` lives on this machine (a zombie counts as gone).
fn alive(pid: &str) -> bool {
    fs::read_to_string(format!("/proc/{pid}/status")).is_ok_and(|s| {
        !s.lines()
            .any(|l| l.starts_with("State:") && l.contains('Z'))
    })
}

/// Where `run` stands, from its folder and `slurm`'s view.
fn state_of(run: &Run, slurm: Option<&SlurmView>, here: &str) -> RunState {
    if run.is_done() {
        return RunState::Done;
    }
    if let Some(why) = run.failure() {
        return RunState::Failed(Failure {
            id: run.id.clone(),
            status: why,
            log_tail: tail(&run.dir.join("midl.log"), LOG_LINES),
        });
    }
    if let Some(state) = slurm.and_then(|s| s.states.get(&run.id)) {
        return match state.as_str() {
            "R" | "CG" | "CF" | "S" | "ST" => RunState::Running("on Slurm".into()),
            _ => RunState::Pending(Pending::New),
        };
    }
    let read = |name: &str| {
        fs::read_to_string(run.dir.join(name))
            .ok()
            .map(|t| t.trim().to_owned())
    };
    if let Some(attempt) = read("attempt") {
        let mut parts = attempt.split_whitespace();
        let (host, pid) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
        if host == here {
            if alive(pid) {
                return RunState::Running("on this machine".into());
            }
        } else if slurm.is_none() {
            return RunState::Running(format!("on {host}, as far as its folder tells"));
        }
        return RunState::Pending(Pending::Stopped);
    }
    let failure = |status: String| {
        RunState::Failed(Failure {
            id: run.id.clone(),
            status,
            log_tail: tail(&run.dir.join("midl.log"), LOG_LINES),
        })
    };
    match read("exit-status").as_deref() {
        Some("130" | "143") => RunState::Pending(Pending::Stopped),
        Some("0") => failure(format!(
            "exit status 0, but it left not all of {}",
            run.outputs.join(", ")
        )),
        Some(code) => failure(match code.parse::<i32>() {
            Ok(_) => format!("exit status {code}"),
            Err(_) => code.to_owned(),
        }),
        None if run.has_started() => RunState::Pending(Pending::Stopped),
        None => RunState::Pending(Pending::New),
    }
}

/// Every run's state.
#[derive(Debug)]
pub(crate) struct Report {
    pub states: Vec<RunState>,
    pub slurm: Option<SlurmView>,
}

/// The states of `manifest`'s runs.
pub(crate) fn scan(manifest: &Manifest, slurm: Option<&SlurmView>) -> Report {
    let here = hostname();
    let index = manifest.index();
    let mut states: Vec<RunState> = Vec::with_capacity(manifest.runs.len());
    for run in &manifest.runs {
        let mut state = state_of(run, slurm, &here);
        if state == RunState::Pending(Pending::New) {
            let parent = run.after.as_deref().map(|a| &states[index[a]]);
            if matches!(
                parent,
                Some(RunState::Failed(_) | RunState::Pending(Pending::AfterFailure))
            ) {
                state = RunState::Pending(Pending::AfterFailure);
            }
        }
        states.push(state);
    }
    Report {
        states,
        slurm: slurm.cloned(),
    }
}

impl Report {
    /// (done, running, pending, failed).
    pub(crate) fn counts(&self) -> [usize; 4] {
        let mut c = [0; 4];
        for s in &self.states {
            c[match s {
                RunState::Done => 0,
                RunState::Running(_) => 1,
                RunState::Pending(_) => 2,
                RunState::Failed(_) => 3,
            }] += 1;
        }
        c
    }

    fn failures(&self) -> impl Iterator<Item = &Failure> {
        self.states.iter().filter_map(|s| match s {
            RunState::Failed(f) => Some(f),
            _ => None,
        })
    }

    /// What `sweep status` prints.
    pub(crate) fn text(&self, manifest: &Manifest) -> String {
        let [done, running, pending, failed] = self.counts();
        let mut s = format!(
            "reproduce {} in {}: {} runs\n",
            manifest.target,
            manifest.out.display(),
            manifest.runs.len()
        );
        let _ = writeln!(s, "  done     {done:>5}");
        let _ = writeln!(s, "  running  {running:>5}");
        let count = |p: Pending| {
            self.states
                .iter()
                .filter(|s| **s == RunState::Pending(p))
                .count()
        };
        let (stopped, after) = (count(Pending::Stopped), count(Pending::AfterFailure));
        let mut why = Vec::new();
        if stopped > 0 {
            why.push(format!(
                "{stopped} stopped part-way, continuing from their checkpoints when run again"
            ));
        }
        if after > 0 {
            why.push(format!("{after} after a failed run"));
        }
        let why = if why.is_empty() {
            String::new()
        } else {
            format!(" ({})", why.join("; "))
        };
        let _ = writeln!(s, "  pending  {pending:>5}{why}");
        let _ = writeln!(s, "  failed   {failed:>5}");
        if let Some(view) = &self.slurm {
            let jobs: Vec<String> = view
                .jobs
                .iter()
                .map(|(n, id)| format!("{n} {id}"))
                .collect();
            let _ = writeln!(
                s,
                "Slurm jobs: {}; squeue lists {} of the runs{}",
                jobs.join(", "),
                view.states.len(),
                view.trouble
                    .as_ref()
                    .map(|t| format!(" ({t})"))
                    .unwrap_or_default()
            );
        }
        for (run, state) in manifest.runs.iter().zip(&self.states) {
            if let RunState::Running(where_) = state {
                let _ = writeln!(s, "running: {} {where_}", run.id);
            }
        }
        for f in self.failures() {
            let _ = writeln!(s, "{}", f.text());
        }
        s
    }

    /// Prints the failed and missing runs on stderr, for the aggregation.
    pub(crate) fn print_problems(&self) {
        let [done, _, _, failed] = self.counts();
        let missing = self.states.len() - done;
        if missing == 0 {
            return;
        }
        eprintln!(
            "{missing} of {} runs have no result ({failed} failed); the summary marks them",
            self.states.len()
        );
        for f in self.failures() {
            eprintln!("{}", f.text());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sweep::tests::manifest;
    use crate::sweep::Phase::*;

    #[test]
    fn each_run_is_counted_once_from_its_folder_and_slurms_view() {
        let root = std::env::temp_dir().join(format!("xtask-status-{}", std::process::id()));
        let _ = fs::remove_dir_all(&root);
        let mut m = manifest(&[
            ("done", Pretrain, None),
            ("failed", Pretrain, None),
            ("nan", Pretrain, None),
            ("after", Finetune, Some("failed")),
            ("stopped", Pretrain, None),
            ("killed", Pretrain, None),
            ("here", Pretrain, None),
            ("queued", Pretrain, None),
            ("new", Pretrain, None),
        ]);
        m.out = root.clone();
        for run in &mut m.runs {
            run.dir = root.join(&run.id);
            fs::create_dir_all(&run.dir).unwrap();
        }
        let file =
            |id: &str, name: &str, text: &str| fs::write(root.join(id).join(name), text).unwrap();
        file("done", "result.json", "{}");
        file("failed", "exit-status", "101\n");
        file(
            "failed",
            "midl.log",
            "== failed\nerror: config key `x`: bad\n",
        );
        // A run that failed part-way leaves a result.json saying so (and midl's exit status 1).
        file(
            "nan",
            "result.json",
            r#"{"status": "failed", "step": 49, "error": "the MIDL reward of row 0 (NaN) is not finite", "likely_keys": ["reward_settings.midl", "ensemble.sigma"]}"#,
        );
        file("nan", "exit-status", "1\n");
        file("stopped", "exit-status", "143\n");
        file("stopped", "config.toml", "");
        file("killed", "config.toml", "");
        file("killed", "attempt", &format!("{} 999999999\n", hostname()));
        file(
            "here",
            "attempt",
            &format!("{} {}\n", hostname(), std::process::id()),
        );
        let slurm = SlurmView {
            jobs: vec![("pretrain".into(), "12".into())],
            states: [("queued".to_owned(), "PD".to_owned())].into(),
            trouble: None,
        };
        let report = scan(&m, Some(&slurm));
        assert_eq!(report.counts(), [1, 1, 5, 2]);
        let text = report.text(&m);
        assert!(text.contains("  done         1\n"), "{text}");
        assert!(
            text.contains("  pending      5 (2 stopped part-way, continuing from their checkpoints when run again; 1 after a failed run)\n"),
            "{text}"
        );
        assert!(text.contains("failed failed (exit status 101); the last lines of its midl.log:\n    == failed\n    error: config key `x`: bad"), "{text}");
        assert!(
            text.contains("nan failed (failed at step 49: the MIDL reward of row 0 (NaN) is not finite (likely keys: reward_settings.midl, ensemble.sigma))"),
            "{text}"
        );
        assert!(
            text.contains("Slurm jobs: pretrain 12; squeue lists 1 of the runs"),
            "{text}"
        );
        assert!(text.contains("running: here on this machine"), "{text}");
        fs::remove_dir_all(root).unwrap();
    }
}
