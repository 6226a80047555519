//! `--slurm`: a manifest as sbatch scripts in `DIR/slurm/`, and `--submit`.
//!
//! The runs of each phase become job arrays ([`arrays`]): the runs that start from no other
//! run make one array per phase, with task indices 0, 1, ...; a run that starts from another
//! gets the task index of that run in an array after the parent's array, submitted with
//! `--dependency=aftercorr:<parent array>`, so that each task starts once the parent's task of
//! the same index has finished successfully, and `--kill-on-invalid-dep=yes`, so that it is
//! cancelled instead of pending for ever when that task failed. A parent with several
//! dependents (one pretraining run, four finetuning tasks) has its dependents spread over as
//! many arrays. One more job writes the summary and figures once every array has ended
//! (`afterany`), with the runs that are missing marked.
//!
//! Each task runs its run, appending its output to the run's `midl.log`, or continues it with
//! `--resume` when an earlier attempt wrote its config; a finished run is left alone. Before
//! the time limit Slurm sends the task's script SIGUSR1 (`--signal=B:USR1@<seconds>`); the
//! script passes SIGTERM on to `midl`, which stops with a checkpoint and exits with 143, and
//! the script requeues the task (`scontrol requeue`), which then continues from the
//! checkpoint. A cancel, a preemption or an `scontrol requeue` from outside sends SIGTERM to
//! the job; `midl` stops the same way, and Slurm requeues the task where it asked for that
//! (`--requeue`).
//!
//! The `midl` and `xtask` binaries are copied into `DIR/slurm/bin/`, so that a rebuild during
//! the sweep changes none of its runs.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, ensure, Context, Result};
use serde_json::json;

use super::{shell_quote, Manifest, Options, Phase};
use crate::write_atomic;

/// Slurm's default `MaxArraySize`: task indices go up to one less.
const MAX_ARRAY_SIZE: usize = 1001;

/// The sbatch settings of every job of a sweep.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct Settings {
    pub partition: Option<String>,
    pub account: Option<String>,
    pub qos: Option<String>,
    /// The time limit of each task, in a form sbatch takes (`90`, `4:00:00`, `1-00:00:00`).
    pub time: Option<String>,
    /// Memory per node (`8G`).
    pub mem: Option<String>,
    pub cpus_per_task: Option<u32>,
    /// Seconds before the time limit at which the task is told to stop with a checkpoint
    /// (default 120: a TD-MPC run first finishes its episode).
    pub signal_seconds: Option<u32>,
    /// At most this many tasks of one array at once (`--array=...%N`).
    pub array_limit: Option<u32>,
    /// Further `#SBATCH` lines (`--gres=gpu:1`, `--constraint=avx2`).
    pub extra: Vec<String>,
}

/// The keys of the `[slurm]` section.
const KEYS: [&str; 9] = [
    "partition",
    "account",
    "qos",
    "time",
    "mem",
    "cpus_per_task",
    "signal_seconds",
    "array_limit",
    "extra",
];

impl Settings {
    /// Takes `flag` if it is a Slurm setting; `false` if it is not one.
    pub(crate) fn take(
        &mut self,
        flag: &str,
        value: &mut dyn FnMut() -> Result<String>,
    ) -> Result<bool> {
        let number = |raw: String, flag: &str| -> Result<u32> {
            match raw.parse::<u32>() {
                Ok(n) if n >= 1 => Ok(n),
                _ => bail!("`{flag}` must be a whole number of at least 1, got `{raw}`"),
            }
        };
        match flag {
            "--partition" => self.partition = Some(value()?),
            "--account" => self.account = Some(value()?),
            "--qos" => self.qos = Some(value()?),
            "--time" => self.time = Some(value()?),
            "--mem" => self.mem = Some(value()?),
            "--cpus-per-task" => self.cpus_per_task = Some(number(value()?, flag)?),
            "--signal-seconds" => self.signal_seconds = Some(number(value()?, flag)?),
            "--array-limit" => self.array_limit = Some(number(value()?, flag)?),
            "--sbatch" => self.extra.push(value()?),
            _ => return Ok(false),
        }
        Ok(true)
    }

    /// The `[slurm]` section of the TOML text `text` (from `path`); other sections are
    /// ignored.
    pub(crate) fn from_toml(text: &str, path: &Path) -> Result<Settings> {
        let ctx = || format!("in {}", path.display());
        let table: toml::Table = toml::from_str(text)
            .with_context(|| format!("{} is not valid TOML", path.display()))?;
        let Some(section) = table.get("slurm") else {
            bail!("{} has no [slurm] section", path.display());
        };
        let section = section
            .as_table()
            .with_context(|| format!("`slurm` is not a section {}", ctx()))?;
        let mut s = Settings::default();
        for (key, value) in section {
            let text = || {
                value
                    .as_str()
                    .map(str::to_owned)
                    .with_context(|| format!("`slurm.{key}` must be a string {}", ctx()))
            };
            let number = || -> Result<u32> {
                match value.as_integer() {
                    Some(n) if n >= 1 => u32::try_from(n).ok(),
                    _ => None,
                }
                .with_context(|| {
                    format!(
                        "`slurm.{key}` must be a whole number of at least 1 {}",
                        ctx()
                    )
                })
            };
            match key.as_str() {
                "partition" => s.partition = Some(text()?),
                "account" => s.account = Some(text()?),
                "qos" => s.qos = Some(text()?),
                "time" => s.time = Some(text()?),
                "mem" => s.mem = Some(text()?),
                "cpus_per_task" => s.cpus_per_task = Some(number()?),
                "signal_seconds" => s.signal_seconds = Some(number()?),
                "array_limit" => s.array_limit = Some(number()?),
                "extra" => {
                    s.extra = value
                        .as_array()
                        .and_then(|a| {
                            a.iter()
                                .map(|v| v.as_str().map(str::to_owned))
                                .collect::<Option<Vec<_>>>()
                        })
                        .with_context(|| {
                            format!("`slurm.extra` must be a list of strings {}", ctx())
                        })?;
                }
                other => bail!(
                    "unknown key `slurm.{other}` {} (known: {})",
                    ctx(),
                    KEYS.join(", ")
                ),
            }
        }
        Ok(s)
    }

    /// The settings of `options`: its TOML file's, overridden by its flags, checked.
    pub(crate) fn resolve(options: &Options) -> Result<Settings> {
        let mut s = match &options.slurm_config {
            Some(path) => {
                let text = fs::read_to_string(path)
                    .with_context(|| format!("reading {}", path.display()))?;
                Settings::from_toml(&text, path)?
            }
            None => Settings::default(),
        };
        let f = &options.slurm_flags;
        for (mine, flag) in [
            (&mut s.partition, &f.partition),
            (&mut s.account, &f.account),
            (&mut s.qos, &f.qos),
            (&mut s.time, &f.time),
            (&mut s.mem, &f.mem),
        ] {
            if flag.is_some() {
                mine.clone_from(flag);
            }
        }
        for (mine, flag) in [
            (&mut s.cpus_per_task, f.cpus_per_task),
            (&mut s.signal_seconds, f.signal_seconds),
            (&mut s.array_limit, f.array_limit),
        ] {
            if flag.is_some() {
                *mine = flag;
            }
        }
        s.extra.extend(f.extra.iter().cloned());
        s.check()?;
        Ok(s)
    }

    /// Refuses values that sbatch would not take or that would break a script line.
    pub(crate) fn check(&self) -> Result<()> {
        for (name, value) in [
            ("partition", &self.partition),
            ("account", &self.account),
            ("qos", &self.qos),
        ] {
            if let Some(v) = value {
                ensure!(
                    !v.is_empty()
                        && v.chars()
                            .all(|c| c.is_ascii_alphanumeric() || "-_.,".contains(c)),
                    "Slurm `{name}` `{v}`: only letters, digits and `-_.,` are allowed"
                );
            }
        }
        if let Some(t) = &self.time {
            ensure!(
                is_time(t),
                "Slurm `time` `{t}` is not a time limit sbatch takes (minutes, MM:SS, HH:MM:SS, \
                 D-HH, D-HH:MM or D-HH:MM:SS)"
            );
        }
        if let Some(m) = &self.mem {
            let digits = m.trim_end_matches(['K', 'M', 'G', 'T']);
            ensure!(
                !digits.is_empty()
                    && digits.chars().all(|c| c.is_ascii_digit())
                    && m.len() - digits.len() <= 1,
                "Slurm `mem` `{m}` is not a size sbatch takes (a number, with K, M, G or T after it)"
            );
        }
        for line in &self.extra {
            ensure!(
                !line.contains('\n') && line_option(line).starts_with('-'),
                "extra #SBATCH line `{line}`: give one option, such as `--gres=gpu:1`"
            );
        }
        Ok(())
    }

    /// The `#SBATCH` lines these settings add to a job, with `cpus` for one with none set.
    fn lines(&self, cpus: Option<u32>) -> Vec<String> {
        let mut lines = Vec::new();
        let mut add = |flag: &str, value: &Option<String>| {
            if let Some(v) = value {
                lines.push(format!("--{flag}={v}"));
            }
        };
        add("partition", &self.partition);
        add("account", &self.account);
        add("qos", &self.qos);
        add("time", &self.time);
        add("mem", &self.mem);
        if let Some(n) = self.cpus_per_task.or(cpus) {
            lines.push(format!("--cpus-per-task={n}"));
        }
        lines.extend(self.extra.iter().map(|l| line_option(l).to_owned()));
        lines
    }
}

/// An extra line's option, without a leading `#SBATCH`.
fn line_option(line: &str) -> &str {
    let line = line.trim();
    line.strip_prefix("#SBATCH").unwrap_or(line).trim()
}

/// Whether `t` is a time limit in one of sbatch's forms.
fn is_time(t: &str) -> bool {
    let digits = |s: &str| !s.is_empty() && s.chars().all(|c| c.is_ascii_digit());
    let (days, rest) = match t.split_once('-') {
        Some((d, rest)) => (Some(d), rest),
        None => (None, t),
    };
    let parts: Vec<&str> = rest.split(':').collect();
    days.is_none_or(digits) && parts.iter().all(|p| digits(p)) && parts.len() <= 3
}

/// One job array.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Array {
    /// The name of its script (`pretrain`, `finetune-1`).
    pub name: String,
    pub phase: Phase,
    /// The array whose task of the same index each task starts from.
    pub after: Option<usize>,
    /// (task index, the run's index in the manifest), in increasing task index.
    pub tasks: Vec<(usize, usize)>,
}

impl Array {
    /// The `--array` value: the task indices as ranges (`0-3,5,7-9`).
    pub(crate) fn spec(&self) -> String {
        let mut parts = Vec::new();
        let mut i = 0;
        let ids: Vec<usize> = self.tasks.iter().map(|t| t.0).collect();
        while i < ids.len() {
            let mut j = i;
            while j + 1 < ids.len() && ids[j + 1] == ids[j] + 1 {
                j += 1;
            }
            parts.push(if i == j {
                ids[i].to_string()
            } else {
                format!("{}-{}", ids[i], ids[j])
            });
            i = j + 1;
        }
        parts.join(",")
    }
}

/// The job arrays of `manifest` (see the module docs).
pub(crate) fn arrays(manifest: &Manifest) -> Result<Vec<Array>> {
    let index = manifest.index();
    let mut arrays: Vec<Array> = Vec::new();
    // (array, task index) of every run so far.
    let mut place: Vec<(usize, usize)> = Vec::with_capacity(manifest.runs.len());
    let mut dependent_arrays: BTreeMap<Phase, usize> = BTreeMap::new();
    for (r, run) in manifest.runs.iter().enumerate() {
        let (a, task) = match &run.after {
            None => {
                let a = match arrays
                    .iter()
                    .position(|x| x.phase == run.phase && x.after.is_none())
                {
                    Some(a) => a,
                    None => {
                        arrays.push(Array {
                            name: run.phase.name().to_owned(),
                            phase: run.phase,
                            after: None,
                            tasks: Vec::new(),
                        });
                        arrays.len() - 1
                    }
                };
                (a, arrays[a].tasks.len())
            }
            Some(parent) => {
                let (pa, task) = place[index[parent.as_str()]];
                let free = arrays.iter().position(|x| {
                    x.phase == run.phase
                        && x.after == Some(pa)
                        && x.tasks.iter().all(|t| t.0 != task)
                });
                let a = match free {
                    Some(a) => a,
                    None => {
                        let k = dependent_arrays.entry(run.phase).or_insert(0);
                        *k += 1;
                        arrays.push(Array {
                            name: format!("{}-{k}", run.phase.name()),
                            phase: run.phase,
                            after: Some(pa),
                            tasks: Vec::new(),
                        });
                        arrays.len() - 1
                    }
                };
                (a, task)
            }
        };
        ensure!(
            task < MAX_ARRAY_SIZE,
            "run `{}` would be task {task} of a job array, past Slurm's default MaxArraySize \
             of {MAX_ARRAY_SIZE}",
            run.id
        );
        arrays[a].tasks.push((task, r));
        place.push((a, task));
    }
    for a in &mut arrays {
        a.tasks.sort_unstable();
    }
    Ok(arrays)
}

/// The scripts of a sweep, before they are written.
#[derive(Debug)]
pub(crate) struct Written {
    /// `DIR/slurm`.
    pub dir: PathBuf,
    pub arrays: Vec<Array>,
    /// (file name in `dir`, its text).
    pub files: Vec<(String, String)>,
}

/// Where the scripts find things.
#[derive(Debug)]
pub(crate) struct Paths {
    /// The repository root, where every run's command runs.
    pub root: PathBuf,
    /// The `midl` binary the tasks run.
    pub midl: PathBuf,
    /// The `xtask` binary the aggregation job runs.
    pub xtask: PathBuf,
}

/// The header every job's script starts with.
fn header(name: &str, manifest: &Manifest, root: &Path, lines: &[String]) -> String {
    let mut s = String::from("#!/bin/bash\n");
    let mut sbatch = |line: String| {
        let _ = writeln!(s, "#SBATCH {line}");
    };
    sbatch(format!("--job-name=midl-{}-{name}", manifest.target));
    sbatch(format!("--chdir={}", root.display()));
    for line in lines {
        sbatch(line.clone());
    }
    s
}

/// The script of one array.
fn array_script(
    manifest: &Manifest,
    array: &Array,
    settings: &Settings,
    dir: &Path,
    paths: &Paths,
) -> String {
    let mut lines = vec![
        format!(
            "--array={}{}",
            array.spec(),
            settings
                .array_limit
                .map(|n| format!("%{n}"))
                .unwrap_or_default()
        ),
        format!("--output={}/logs/{}-%A_%a.out", dir.display(), array.name),
        "--open-mode=append".to_owned(),
        "--requeue".to_owned(),
        format!("--signal=B:USR1@{}", settings.signal_seconds.unwrap_or(120)),
    ];
    lines.extend(settings.lines(Some(1)));
    let mut s = header(&array.name, manifest, &paths.root, &lines);
    let after = array
        .after
        .map(|_| ", each task after the task of the same index it starts from".to_owned())
        .unwrap_or_default();
    let _ = writeln!(
        s,
        "#\n# The {} runs of `cargo xtask reproduce {}` (its manifest: {}), one\n# task per run{after}.\n# Written by the xtask; `sweep status` reads what the tasks leave in the run folders.",
        array.phase.name(),
        manifest.target,
        manifest.out.join("manifest.json").display(),
    );
    let _ = writeln!(s, "set -u");
    let _ = writeln!(
        s,
        "cd {} || exit 1",
        shell_quote(&paths.root.display().to_string())
    );
    let _ = writeln!(s, "midl={}", shell_quote(&paths.midl.display().to_string()));
    let _ = writeln!(
        s,
        "case \"${{SLURM_ARRAY_TASK_ID:?this script runs as a job array}}\" in"
    );
    for &(task, r) in &array.tasks {
        let run = &manifest.runs[r];
        let quote = |v: &[String]| {
            v.iter()
                .map(|a| shell_quote(a))
                .collect::<Vec<_>>()
                .join(" ")
        };
        let _ = writeln!(
            s,
            "  {task}) id={} dir={}\n     outputs=({})\n     start=({}) ;;",
            shell_quote(&run.id),
            shell_quote(&run.dir.display().to_string()),
            quote(&run.outputs),
            quote(&run.start_args()),
        );
    }
    let _ = writeln!(
        s,
        "  *) echo \"no run has task index $SLURM_ARRAY_TASK_ID here\" >&2; exit 2 ;;\nesac"
    );
    s.push_str(&TASK_BODY.replace("PHASE", array.phase.name()));
    s
}

/// What every task does once its case has set `id`, `dir`, `outputs` and `start`.
const TASK_BODY: &str = r#"
done_already() {
  local f
  for f in "${outputs[@]}"; do [ -f "$dir/$f" ] || return 1; done
}
if done_already; then
  if grep -q '"status": "failed"' "$dir/result.json" 2>/dev/null; then
    # A failed run fails the same way again; its result.json says where and why.
    echo "$id failed before; its result.json:" >&2
    cat "$dir/result.json" >&2
    exit 1
  fi
  echo "$id finished before; nothing to do"
  exit 0
fi
mkdir -p "$dir"
log=$dir/midl.log
# An earlier attempt that wrote the run's config is continued from its checkpoint.
if [ -f "$dir/config.toml" ]; then args=(PHASE --resume "$dir"); else args=("${start[@]}"); fi
rm -f "$dir/exit-status"
echo "$(hostname) $$ ${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}" >"$dir/attempt"
echo "== $id on $(hostname), job ${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}, restart ${SLURM_RESTART_COUNT:-0}: midl ${args[*]}" >>"$log"
"$midl" "${args[@]}" >>"$log" 2>&1 </dev/null &
pid=$!
requeue=0
# SIGUSR1 comes before the time limit (--signal=B:USR1@...): midl stops with a checkpoint, and
# the task is requeued below. SIGTERM (a cancel, a preemption, `scontrol requeue`) reaches midl
# from Slurm too; passing it on changes nothing, and Slurm requeues the task where it should.
trap 'requeue=1; kill -TERM "$pid" 2>/dev/null' USR1
trap 'kill -TERM "$pid" 2>/dev/null' TERM
# `wait` returns early when a trap runs; wait again while midl is still running.
while :; do
  wait "$pid"
  status=$?
  [ -n "$(jobs -pr)" ] || break
done
trap - USR1 TERM
rm -f "$dir/attempt"
echo "$status" >"$dir/exit-status"
echo "== $id: midl exited with $status" >>"$log"
case $status in
  0)
    if done_already && ! grep -q '"status": "failed"' "$dir/result.json"; then exit 0; fi
    echo "$id: midl exited with 0 but left not all of: ${outputs[*]}" >&2
    exit 1 ;;
  130|143)
    echo "$id stopped with a checkpoint (exit status $status)"
    if [ "$requeue" = 1 ]; then
      # The requeue sends this script SIGTERM too; it has nothing left to do but exit.
      trap '' TERM
      echo "== $id: requeued before the time limit; it continues from its checkpoint" | tee -a "$log"
      scontrol requeue "$SLURM_JOB_ID"
    fi
    exit "$status" ;;
  *)
    echo "$id failed with exit status $status; the last lines of $log:" >&2
    tail -n 15 "$log" >&2
    exit "$status" ;;
esac
"#;

/// The aggregation job's script.
fn aggregate_script(manifest: &Manifest, settings: &Settings, dir: &Path, paths: &Paths) -> String {
    let mut lines = vec![format!("--output={}/logs/aggregate-%j.out", dir.display())];
    // One CPU is enough to read the run folders and draw the figures.
    let one = Settings {
        cpus_per_task: Some(1),
        ..settings.clone()
    };
    lines.extend(one.lines(None));
    let mut s = header("aggregate", manifest, &paths.root, &lines);
    let args: Vec<String> = manifest.aggregate.iter().map(|a| shell_quote(a)).collect();
    let _ = writeln!(
        s,
        "#\n# Writes the summary and figures of `cargo xtask reproduce {}` once every run ended,\n# marking the runs that are missing and listing those that failed.\nset -u\ncd {} || exit 1\nexec {} {}",
        manifest.target,
        shell_quote(&paths.root.display().to_string()),
        shell_quote(&paths.xtask.display().to_string()),
        args.join(" ")
    );
    s
}

/// A bash variable name for an array's job id.
fn var(name: &str) -> String {
    name.replace('-', "_")
}

/// `submit.sh`: submits the arrays in order with their dependencies, then the aggregation
/// job, prints `name id` per job and writes `jobs.json`.
fn submit_script(arrays: &[Array]) -> String {
    let mut s = String::from(
        "#!/bin/bash\n# Submits the sweep's job arrays, each dependent array after the task of the same index\n# of its parent array (aftercorr; a task whose parent task failed is cancelled), then the\n# job that writes the summary once all of them ended (afterany). Prints each job's name and\n# id, and writes jobs.json for `cargo xtask sweep status`.\nset -euo pipefail\ncd \"$(dirname \"$0\")\"\nmkdir -p logs\nsubmit() { local out; out=$(sbatch --parsable \"$@\"); echo \"${out%%;*}\"; }\n",
    );
    let mut all = Vec::new();
    for a in arrays {
        let dep = match a.after {
            Some(p) => format!(
                "--dependency=aftercorr:${} --kill-on-invalid-dep=yes ",
                var(&arrays[p].name)
            ),
            None => String::new(),
        };
        let _ = writeln!(
            s,
            "{}=$(submit {dep}{}.sh)\necho \"{} ${}\"",
            var(&a.name),
            a.name,
            a.name,
            var(&a.name)
        );
        all.push(format!("${}", var(&a.name)));
    }
    let _ = writeln!(
        s,
        "aggregate=$(submit --dependency=afterany:{} aggregate.sh)\necho \"aggregate $aggregate\"",
        all.join(":")
    );
    let names: Vec<&str> = arrays
        .iter()
        .map(|a| a.name.as_str())
        .chain(["aggregate"])
        .collect();
    let format: Vec<String> = names.iter().map(|n| format!("\"{n}\": \"%s\"")).collect();
    let values: Vec<String> = names.iter().map(|n| format!("\"${}\"", var(n))).collect();
    let _ = writeln!(
        s,
        "printf '{{{}}}\\n' {} >jobs.json.tmp\nmv jobs.json.tmp jobs.json",
        format.join(", "),
        values.join(" ")
    );
    s
}

/// Renders every script of `manifest` for `settings` (nothing is written).
pub(crate) fn render(manifest: &Manifest, settings: &Settings, paths: &Paths) -> Result<Written> {
    let dir = manifest.out.join("slurm");
    let arrays = arrays(manifest)?;
    let mut files = Vec::new();
    for a in &arrays {
        files.push((
            format!("{}.sh", a.name),
            array_script(manifest, a, settings, &dir, paths),
        ));
    }
    files.push((
        "aggregate.sh".into(),
        aggregate_script(manifest, settings, &dir, paths),
    ));
    files.push(("submit.sh".into(), submit_script(&arrays)));
    let layout: Vec<_> = arrays
        .iter()
        .map(|a| {
            json!({
                "name": a.name,
                "phase": a.phase.name(),
                "after": a.after.map(|p| arrays[p].name.clone()),
                "tasks": a.tasks.iter().map(|&(t, r)| (t.to_string(), json!(manifest.runs[r].id))).collect::<serde_json::Map<_, _>>(),
            })
        })
        .collect();
    files.push((
        "arrays.json".into(),
        serde_json::to_string_pretty(&layout).expect("the layout serialises") + "\n",
    ));
    Ok(Written { dir, arrays, files })
}

/// Copies `from` to `to` through a temporary file and a rename, so that a task still running
/// the old binary keeps it.
fn install(from: &Path, to: &Path) -> Result<()> {
    let tmp = to.with_extension("tmp");
    fs::copy(from, &tmp)
        .with_context(|| format!("copying {} to {}", from.display(), tmp.display()))?;
    fs::rename(&tmp, to).with_context(|| format!("renaming {}", tmp.display()))
}

/// Writes the scripts of `manifest` into `DIR/slurm/`, with copies of `midl` and of the
/// running xtask in `DIR/slurm/bin/`.
pub(crate) fn write(
    manifest: &Manifest,
    settings: &Settings,
    root: &Path,
    midl: &Path,
) -> Result<Written> {
    let dir = manifest.out.join("slurm");
    for path in [root, &manifest.out] {
        ensure!(
            !path.display().to_string().contains(char::is_whitespace),
            "the Slurm scripts cannot name {}: #SBATCH lines take no folder with spaces",
            path.display()
        );
    }
    let bin = dir.join("bin");
    fs::create_dir_all(bin.clone()).with_context(|| format!("creating {}", bin.display()))?;
    fs::create_dir_all(dir.join("logs")).with_context(|| format!("creating {}", dir.display()))?;
    let paths = Paths {
        root: root.to_owned(),
        midl: bin.join("midl"),
        xtask: bin.join("xtask"),
    };
    install(midl, &paths.midl)?;
    let xtask = std::env::current_exe().context("finding the running xtask")?;
    install(&xtask, &paths.xtask)?;
    let written = render(manifest, settings, &paths)?;
    // Scripts of an earlier layout (another target or scale) would only confuse.
    for entry in fs::read_dir(&dir).with_context(|| format!("reading {}", dir.display()))? {
        let path = entry?.path();
        if path.extension().is_some_and(|e| e == "sh") {
            fs::remove_file(&path).with_context(|| format!("removing {}", path.display()))?;
        }
    }
    let _ = fs::remove_file(dir.join("jobs.json"));
    for (name, text) in &written.files {
        let path = dir.join(name);
        write_atomic(&path, text)?;
        #[cfg(unix)]
        if name.ends_with(".sh") {
            use std::os::unix::fs::PermissionsExt;
            fs::set_permissions(&path, fs::Permissions::from_mode(0o755))
                .with_context(|| format!("making {} executable", path.display()))?;
        }
    }
    Ok(written)
}

/// `sbatch` on `PATH`, or an error that says it is missing.
pub(crate) fn find_sbatch() -> Result<PathBuf> {
    find_in(std::env::var_os("PATH"))
}

/// `sbatch` in one of the folders of the `PATH` value `path`.
fn find_in(path: Option<std::ffi::OsString>) -> Result<PathBuf> {
    path.iter()
        .flat_map(std::env::split_paths)
        .map(|d| d.join("sbatch"))
        .find(|p| p.is_file())
        .context(
            "`--submit` needs Slurm's `sbatch`, and there is none on PATH; `--slurm` alone writes \
             the scripts, which `bash DIR/slurm/submit.sh` submits on a machine with Slurm",
        )
}

/// Submits the written scripts with their `submit.sh`; returns each job's name and id.
pub(crate) fn submit(written: &Written) -> Result<Vec<(String, String)>> {
    let script = written.dir.join("submit.sh");
    let output = Command::new("bash")
        .arg(&script)
        .output()
        .with_context(|| format!("running {}", script.display()))?;
    let stdout = String::from_utf8_lossy(&output.stdout);
    let jobs: Vec<(String, String)> = stdout
        .lines()
        .filter_map(|l| l.split_once(' '))
        .map(|(a, b)| (a.to_owned(), b.to_owned()))
        .collect();
    ensure!(
        output.status.success(),
        "submitting failed ({}); submitted so far: {}; sbatch said: {}",
        output.status,
        if jobs.is_empty() {
            "none".to_owned()
        } else {
            jobs.iter()
                .map(|(n, id)| format!("{n} {id}"))
                .collect::<Vec<_>>()
                .join(", ")
        },
        String::from_utf8_lossy(&output.stderr).trim()
    );
    Ok(jobs)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paths() -> Paths {
        Paths {
            root: "/repo".into(),
            midl: "/out/slurm/bin/midl".into(),
            xtask: "/out/slurm/bin/xtask".into(),
        }
    }

    fn script<'a>(w: &'a Written, name: &str) -> &'a str {
        &w.files.iter().find(|f| f.0 == name).unwrap().1
    }

    #[test]
    fn the_paper_urlb_sweep_is_one_pretraining_array_four_finetuning_arrays_after_it_and_the_oracles(
    ) {
        // `cargo xtask reproduce urlb --scale paper`: 105 pretraining runs (3 domains × 7
        // methods × 5 seeds), each finetuned on its domain's 4 tasks (420 runs), and the
        // Oracle's 60 runs from scratch (3 domains × 4 tasks × 5 seeds).
        let m = crate::suite::tests::urlb_paper_manifest(Path::new("/out"));
        m.check().unwrap();
        let settings = Settings {
            partition: Some("gpu".into()),
            time: Some("2-00:00:00".into()),
            cpus_per_task: Some(8),
            extra: vec!["--gres=gpu:1".into()],
            ..Settings::default()
        };
        let w = render(&m, &settings, &paths()).unwrap();
        let names: Vec<&str> = w.arrays.iter().map(|a| a.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "pretrain",
                "finetune-1",
                "finetune",
                "finetune-2",
                "finetune-3",
                "finetune-4"
            ]
        );
        let files: Vec<&str> = w.files.iter().map(|f| f.0.as_str()).collect();
        assert_eq!(
            files,
            [
                "pretrain.sh",
                "finetune-1.sh",
                "finetune.sh",
                "finetune-2.sh",
                "finetune-3.sh",
                "finetune-4.sh",
                "aggregate.sh",
                "submit.sh",
                "arrays.json"
            ]
        );
        assert_eq!(w.arrays[0].tasks.len(), 105);
        assert_eq!(w.arrays[0].spec(), "0-104");
        for a in w.arrays.iter().filter(|a| a.name.starts_with("finetune-")) {
            assert_eq!(
                (a.after, a.tasks.len(), a.spec().as_str()),
                (Some(0), 105, "0-104"),
                "{}",
                a.name
            );
            // Task k of each finetuning array starts from task k of the pretraining array.
            for &(task, r) in &a.tasks {
                let parent = m.runs[r].after.as_deref().unwrap();
                assert_eq!(m.runs[w.arrays[0].tasks[task].1].id, parent);
            }
        }
        let oracle = &w.arrays[2];
        assert_eq!(
            (oracle.after, oracle.tasks.len(), oracle.spec().as_str()),
            (None, 60, "0-59")
        );
        assert!(oracle
            .tasks
            .iter()
            .all(|&(_, r)| m.runs[r].id.contains("-oracle-") && m.runs[r].after.is_none()));
        // Every run is one task of one array.
        let mut all: Vec<usize> = w
            .arrays
            .iter()
            .flat_map(|a| a.tasks.iter().map(|t| t.1))
            .collect();
        all.sort_unstable();
        assert_eq!(all, (0..585).collect::<Vec<_>>());

        let pre = script(&w, "pretrain.sh");
        for line in [
            "#SBATCH --job-name=midl-urlb-pretrain\n",
            "#SBATCH --array=0-104\n",
            "#SBATCH --requeue\n",
            "#SBATCH --signal=B:USR1@120\n",
            "#SBATCH --partition=gpu\n",
            "#SBATCH --time=2-00:00:00\n",
            "#SBATCH --cpus-per-task=8\n",
            "#SBATCH --gres=gpu:1\n",
            "#SBATCH --output=/out/slurm/logs/pretrain-%A_%a.out\n",
            "  0) id=pre-walker-diayn-s0 dir=/out/runs/pre-walker-diayn-s0\n",
            "  104) id=pre-jaco-midl-s4 dir=/out/runs/pre-jaco-midl-s4\n",
            "args=(pretrain --resume \"$dir\")",
        ] {
            assert!(pre.contains(line), "pretrain.sh lacks {line:?}");
        }
        // The third finetuning array holds each pretraining run's third task (walker run).
        let ft = script(&w, "finetune-3.sh");
        assert!(ft.contains("  0) id=ft-walker-run-diayn-s0 "), "{ft}");
        assert!(
            ft.contains("  104) id=ft-jaco-reach_bottom_left-midl-s4 "),
            "{ft}"
        );
        assert!(ft.contains("args=(finetune --resume \"$dir\")"));
        let oracles = script(&w, "finetune.sh");
        assert!(oracles.contains("#SBATCH --array=0-59\n"), "{oracles}");
        assert!(oracles.contains("  59) id=ft-jaco-reach_bottom_right-oracle-s4 "));
        let submit = script(&w, "submit.sh");
        assert!(
            submit.contains("pretrain=$(submit pretrain.sh)\n"),
            "{submit}"
        );
        assert!(
            submit.contains("finetune=$(submit finetune.sh)\n"),
            "{submit}"
        );
        for k in 1..=4 {
            let line = format!(
                "finetune_{k}=$(submit --dependency=aftercorr:$pretrain --kill-on-invalid-dep=yes finetune-{k}.sh)\n"
            );
            assert!(submit.contains(&line), "{submit}");
        }
        assert!(submit.contains(
            "aggregate=$(submit --dependency=afterany:$pretrain:$finetune_1:$finetune:$finetune_2:$finetune_3:$finetune_4 aggregate.sh)\n"
        ), "{submit}");
        assert_eq!(
            submit.matches("$(submit ").count(),
            7,
            "six arrays and the aggregation"
        );
        let agg = script(&w, "aggregate.sh");
        assert!(
            agg.contains(
                "exec /out/slurm/bin/xtask reproduce urlb --scale paper --seeds 5 --out /out --summary-only\n"
            ),
            "{agg}"
        );
        assert!(
            agg.contains("#SBATCH --cpus-per-task=1\n") && !agg.contains("--array"),
            "{agg}"
        );
    }

    #[test]
    fn uneven_dependents_get_the_parents_indices_and_free_runs_their_own_array() {
        use Phase::*;
        // p0 has three finetuning runs, p1 one, p2 two; o0 and o1 start from nothing.
        let m = crate::sweep::tests::manifest(&[
            ("p0", Pretrain, None),
            ("p1", Pretrain, None),
            ("p2", Pretrain, None),
            ("a", Finetune, Some("p0")),
            ("b", Finetune, Some("p0")),
            ("c", Finetune, Some("p0")),
            ("d", Finetune, Some("p1")),
            ("e", Finetune, Some("p2")),
            ("f", Finetune, Some("p2")),
            ("o0", Finetune, None),
            ("o1", Finetune, None),
        ]);
        let arrays = arrays(&m).unwrap();
        let layout: Vec<(String, Option<usize>, String)> = arrays
            .iter()
            .map(|a| (a.name.clone(), a.after, a.spec()))
            .collect();
        assert_eq!(
            layout,
            [
                ("pretrain".into(), None, "0-2".into()),
                ("finetune-1".into(), Some(0), "0-2".into()),
                ("finetune-2".into(), Some(0), "0,2".into()),
                ("finetune-3".into(), Some(0), "0".into()),
                ("finetune".into(), None, "0-1".into()),
            ]
        );
        let w = render(&m, &Settings::default(), &paths()).unwrap();
        let submit = script(&w, "submit.sh");
        assert!(
            submit.contains("finetune=$(submit finetune.sh)"),
            "{submit}"
        );
        assert!(submit.contains("--dependency=afterany:$pretrain:$finetune_1:$finetune_2:$finetune_3:$finetune aggregate.sh"), "{submit}");
    }

    #[test]
    fn settings_come_from_the_toml_section_and_flags_override_them() {
        let path = Path::new("sweep.toml");
        let s = Settings::from_toml(
            "[slurm]\npartition = \"cpu\"\ntime = \"4:00:00\"\ncpus_per_task = 2\nextra = [\"#SBATCH --constraint=avx2\"]\n",
            path,
        )
        .unwrap();
        assert_eq!(s.partition.as_deref(), Some("cpu"));
        assert_eq!(
            s.lines(Some(1)),
            [
                "--partition=cpu",
                "--time=4:00:00",
                "--cpus-per-task=2",
                "--constraint=avx2"
            ]
        );
        let e = Settings::from_toml("[slurm]\npartiton = \"cpu\"\n", path).unwrap_err();
        assert!(
            e.to_string().contains("unknown key `slurm.partiton`"),
            "{e}"
        );
        assert!(Settings::from_toml("[slurm]\ncpus_per_task = 0\n", path).is_err());
        assert!(Settings::from_toml("x = 1\n", path)
            .unwrap_err()
            .to_string()
            .contains("no [slurm]"));

        for (bad, what) in [
            (
                Settings {
                    time: Some("4h".into()),
                    ..Settings::default()
                },
                "time",
            ),
            (
                Settings {
                    mem: Some("8GB".into()),
                    ..Settings::default()
                },
                "mem",
            ),
            (
                Settings {
                    partition: Some("a b".into()),
                    ..Settings::default()
                },
                "partition",
            ),
            (
                Settings {
                    extra: vec!["--a\n--b".into()],
                    ..Settings::default()
                },
                "extra",
            ),
        ] {
            let e = bad.check().unwrap_err();
            assert!(e.to_string().contains(what), "{e}");
        }
        for t in ["90", "30:00", "4:00:00", "1-00", "1-12:00", "2-00:00:00"] {
            assert!(is_time(t), "{t}");
        }
        let mut flags = Settings::default();
        assert!(flags.take("--time", &mut || Ok("1:00:00".into())).unwrap());
        assert!(!flags.take("--seeds", &mut || Ok("1".into())).unwrap());
        assert!(flags
            .take("--cpus-per-task", &mut || Ok("0".into()))
            .is_err());
    }

    #[test]
    fn without_sbatch_submitting_says_it_is_missing() {
        let e = find_in(Some("/nonexistent-a:/nonexistent-b".into())).unwrap_err();
        assert!(e.to_string().contains("needs Slurm's `sbatch`"), "{e}");
        assert!(find_in(None).is_err());
    }
}
