//! `cargo xtask`: the workspace's own tasks (benchmarks, CI), run with `cargo xtask <command>`.
//!
//! `main` parses the arguments and dispatches; each command is a function that tests can call.
//! The xtask has no path dependencies: it drives cargo and the toolchain as a user would.

use std::ffi::OsString;
use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{self, Command};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

use anyhow::{bail, ensure, Context, Result};
use serde_json::Value;

mod mujoco;
mod plot;
mod reproduce;
mod suite;
mod sweep;

const USAGE: &str = "\
usage: cargo xtask <command> [options]

commands:
  bench [NAME...] [--threads N] [--rounds R] [--busy P] [--quick] [--torch PYTHON]
      Runs midl's criterion benchmarks (all of them, or the named ones: core, told, baselines, plan, envs),
      prints the median of every case in milliseconds and writes target/bench/<NAME>.json.
      envs needs `cargo xtask setup-mujoco` first (without names it is skipped until then);
      with MIDL_DM_CONTROL_PYTHON naming a Python that has dm-control 1.0.50 and mujoco 3.17.0
      (and gymnasium 1.4.0), it also times the reference's own `env.step` per domain
      (<domain>_dm_control, swimmer_gymnasium) in the same run.
        --threads N      threads for midl (MIDL_THREADS) and for PyTorch (default 1)
        --rounds R       runs each benchmark R times (default 1), with --torch alternating
                         midl and PyTorch (midl first in even rounds), and prints the median
                         of each case over the rounds and the median of the per-round
                         midl/PyTorch ratios with their range; the JSON files hold the
                         medians over the rounds. For noisy machines.
        --busy P         keeps one more thread busy P% of every 4 ms (1 to 100) while the
                         benchmarks run, midl's and PyTorch's alike: a core shared with
                         another process, to see how the threads of each cope with it
        --quick          criterion's quick mode: few samples, for a smoke run
        --torch PYTHON   also runs the PyTorch reference of core, told and baselines (bench/torch_<NAME>.py)
                         with this interpreter, which needs torch 2.15.0 (see bench/README.md),
                         prints both side by side and writes target/bench/torch_<NAME>.json
  ci
      Runs .ci/run: format check, clippy, tests (the same as CI).
  reproduce toy [--seeds N] [--paper-only] [--set KEY=VALUE]...
      Runs the quadrant-wind toy (paper Section 4.1) for UMP, EUCLID and MIDL (per-skill, EM,
      OT matching), and MIDL with other winds and member starts, over N seeds (default 10);
      writes results/toy/summary.md and results/toy/toy.png, and one folder per run under
      results/toy/runs/.
        --paper-only     only the five method rows, not the changed-wind rows
        --set KEY=VALUE  a config override for every run, after the row's own (may repeat)
SUITE_TARGETSREPRODUCE_OPTIONS  sweep status DIR
      Says how many runs of the sweep in the results folder DIR are done, running, pending or
      failed (each failure with its exit status and the last lines of its log), from the run
      folders, and with what squeue lists where the sweep was submitted to Slurm.
  setup-mujoco
      Downloads the pinned mujoco 3.17.0, dm-control 1.0.50 and gymnasium 1.4.0 wheels with pip
      (by hash) and unpacks the MuJoCo library, dm_control's model files and Gymnasium's
      swimmer.xml into .mujoco/ (ignored by git);
      does nothing when that is already done. Needed before building with the `mujoco`
      feature of midl-envs.
  help
      Prints this message.
";

/// The usage message, with the suite targets and the options that every reproduce target
/// takes.
fn usage() -> String {
    USAGE
        .replace("SUITE_TARGETS", &suite::help())
        .replace("REPRODUCE_OPTIONS", sweep::OPTIONS_HELP)
}

/// One criterion benchmark target and what the xtask reads from it.
///
/// Adding a benchmark means adding a row to [`BENCHES`]; nothing else in the xtask changes.
#[derive(Debug)]
struct BenchSpec {
    /// The name on the command line and of the output file (`target/bench/<name>.json`).
    name: &'static str,
    /// The package that owns the bench target (`cargo bench -p <package>`).
    package: &'static str,
    /// The bench target (`--bench <target>`, the file `benches/<target>.rs`).
    target: &'static str,
    /// Cargo features the bench target needs (`--features ...`).
    features: &'static [&'static str],
    /// The criterion group (`c.benchmark_group(..)`) the cases live in: results are read from
    /// `<criterion dir>/<group>/<case>/new/estimates.json`.
    group: &'static str,
    /// The cases that must be present after a run, in the order they are printed. Any other case
    /// found under the group is reported after them.
    cases: &'static [&'static str],
    /// The PyTorch reference in [`TORCH_DIR`] that times the same cases under the same names,
    /// if there is one. It takes `--threads N` (and `--quick`) and prints one JSON object
    /// `{"threads": N, "<case>": median_ms, ...}` on its last line of output.
    torch_script: Option<&'static str>,
}

/// The folder of the PyTorch references, relative to the workspace root.
const TORCH_DIR: &str = "bench";

/// Every benchmark the xtask knows.
const BENCHES: &[BenchSpec] = &[
    BenchSpec {
        name: "core",
        package: "midl-core",
        target: "core",
        features: &[],
        group: "core",
        cases: &[
            "mlp_step_b512",
            "ensemble4_step_b512",
            "mlp_forward_b537",
            "matmul_512x1056x1024",
            "matmul_512x1024x1024",
        ],
        torch_script: Some("torch_core.py"),
    },
    BenchSpec {
        name: "told",
        package: "midl-models",
        target: "told",
        features: &[],
        group: "told",
        cases: &[
            "told_update",
            "ensemble_update",
            "mppi_plan",
            "mppi_plan_single",
            "mppi_plan_top1",
            "mppi_plan_top2",
        ],
        torch_script: Some("torch_told.py"),
    },
    BenchSpec {
        name: "baselines",
        package: "midl-agents",
        target: "baselines",
        features: &[],
        group: "baselines",
        cases: &[
            "ddpg_update",
            "ddpg_update_sf",
            "disagreement_update_reward",
            "icm_update_reward",
            "rnd_update_reward",
            "apt_update_reward",
            "diayn_update_reward",
            "aps_update_reward",
            "cic_update_reward",
            "smm_update_reward",
        ],
        torch_script: Some("torch_baselines.py"),
    },
    BenchSpec {
        name: "plan",
        package: "midl-plan",
        target: "plan",
        features: &[],
        group: "plan",
        cases: &["mppi_tdmpc_537x5x6_s50_a6", "cem_512x5x6_s50_a6"],
        torch_script: None,
    },
    BenchSpec {
        name: "envs",
        package: "midl-envs",
        target: "envs",
        features: &["mujoco"],
        group: "envs",
        cases: &[
            "walker_env",
            "walker_raw",
            "quadruped_env",
            "quadruped_raw",
            "jaco_env",
            "jaco_raw",
            "humanoid_env",
            "humanoid_raw",
            "swimmer_env",
            "swimmer_raw",
        ],
        torch_script: None,
    },
];

/// A parsed command line.
#[derive(Debug, PartialEq)]
enum Cmd {
    Bench(BenchArgs),
    Reproduce(reproduce::Args),
    ReproduceSuite(suite::Args),
    Sweep(Vec<String>),
    SetupMujoco,
    Ci,
    Help,
}

/// The options of `cargo xtask bench`.
#[derive(Debug, PartialEq)]
struct BenchArgs {
    /// The benchmarks to run by name; empty means all of [`BENCHES`].
    names: Vec<String>,
    /// Threads for midl and for the PyTorch reference.
    threads: usize,
    /// How many times each benchmark runs (alternating with the PyTorch reference).
    rounds: usize,
    /// Percent of every [`BUSY_PERIOD`] one extra thread spends spinning while the benchmarks
    /// run (0: no such thread).
    busy: u32,
    /// Criterion's `--quick` mode.
    quick: bool,
    /// The Python interpreter for the PyTorch reference, if it should run.
    torch: Option<String>,
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let cmd = match parse_args(&args) {
        Ok(cmd) => cmd,
        Err(err) => {
            eprintln!("error: {err}\n\n{}", usage());
            process::exit(2);
        }
    };
    let result = match cmd {
        Cmd::Help => {
            print!("{}", usage());
            Ok(())
        }
        Cmd::Bench(args) => bench(&args),
        Cmd::Ci => ci(),
        Cmd::Reproduce(args) => reproduce::reproduce(&args),
        Cmd::ReproduceSuite(args) => suite::reproduce(&args),
        Cmd::Sweep(args) => sweep::status_command(&args),
        Cmd::SetupMujoco => mujoco::setup(&repo_root(), "python3"),
    };
    if let Err(err) = result {
        eprintln!("error: {err:#}");
        process::exit(1);
    }
}

/// Turns the arguments after `cargo xtask` into a command; the error is a sentence for the user.
fn parse_args(args: &[String]) -> Result<Cmd> {
    let Some((cmd, rest)) = args.split_first() else {
        bail!("no command given");
    };
    match cmd.as_str() {
        "help" | "-h" | "--help" => Ok(Cmd::Help),
        "ci" => {
            ensure!(rest.is_empty(), "`ci` takes no arguments, got {:?}", rest);
            Ok(Cmd::Ci)
        }
        "bench" => parse_bench_args(rest),
        "reproduce" if rest.first().is_some_and(|name| suite::find(name).is_some()) => {
            suite::parse_args(rest).map(Cmd::ReproduceSuite)
        }
        "reproduce" => reproduce::parse_args(rest).map(Cmd::Reproduce),
        "sweep" => Ok(Cmd::Sweep(rest.to_vec())),
        "setup-mujoco" => Ok(if mujoco::parse_args(rest)? {
            Cmd::Help
        } else {
            Cmd::SetupMujoco
        }),
        other => bail!("unknown command `{other}`"),
    }
}

fn parse_bench_args(args: &[String]) -> Result<Cmd> {
    let mut parsed = BenchArgs {
        names: Vec::new(),
        threads: 1,
        rounds: 1,
        busy: 0,
        quick: false,
        torch: None,
    };
    let mut args = args.iter();
    while let Some(arg) = args.next() {
        // Both `--flag value` and `--flag=value` are accepted.
        let (flag, inline) = match arg.split_once('=') {
            Some((flag, value)) if flag.starts_with("--") => (flag, Some(value.to_owned())),
            _ => (arg.as_str(), None),
        };
        let mut value = |flag: &str| -> Result<String> {
            match inline.clone().or_else(|| args.next().cloned()) {
                Some(value) => Ok(value),
                None => bail!("`{flag}` needs a value"),
            }
        };
        match flag {
            "-h" | "--help" => return Ok(Cmd::Help),
            "--threads" => {
                let raw = value(flag)?;
                parsed.threads = match raw.parse::<usize>() {
                    Ok(n) if n >= 1 => n,
                    _ => bail!("`--threads` must be a whole number of at least 1, got `{raw}`"),
                };
            }
            "--rounds" => {
                let raw = value(flag)?;
                parsed.rounds = match raw.parse::<usize>() {
                    Ok(n) if n >= 1 => n,
                    _ => bail!("`--rounds` must be a whole number of at least 1, got `{raw}`"),
                };
            }
            "--busy" => {
                let raw = value(flag)?;
                parsed.busy = match raw.parse::<u32>() {
                    Ok(p) if (1..=100).contains(&p) => p,
                    _ => bail!("`--busy` must be a percentage from 1 to 100, got `{raw}`"),
                };
            }
            "--quick" => {
                ensure!(inline.is_none(), "`--quick` takes no value");
                parsed.quick = true;
            }
            "--torch" => parsed.torch = Some(value(flag)?),
            _ if flag.starts_with('-') => bail!("unknown option `{arg}` for `bench`"),
            name => {
                ensure!(
                    BENCHES.iter().any(|spec| spec.name == name),
                    "unknown benchmark `{name}` (known: {})",
                    BENCHES
                        .iter()
                        .map(|s| s.name)
                        .collect::<Vec<_>>()
                        .join(", ")
                );
                parsed.names.push(name.to_owned());
            }
        }
    }
    Ok(Cmd::Bench(parsed))
}

/// The workspace root: the folder above this crate's manifest.
fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("xtask lives one folder below the workspace root")
        .to_path_buf()
}

/// The cargo that runs the xtask (cargo sets `CARGO` for `cargo run`), else the one on `PATH`.
fn cargo() -> Command {
    Command::new(std::env::var_os("CARGO").unwrap_or_else(|| OsString::from("cargo")))
}

/// Runs a command to its end and fails with the command line if it does not succeed.
fn run(cmd: &mut Command) -> Result<()> {
    let line = format!("{cmd:?}");
    let status = cmd.status().with_context(|| format!("starting {line}"))?;
    ensure!(status.success(), "{line} failed ({status})");
    Ok(())
}

/// The cargo target directory as cargo itself resolves it (`CARGO_TARGET_DIR`, config files,
/// default `target/`), so the xtask reads the results where the bench wrote them.
fn target_dir(root: &Path) -> Result<PathBuf> {
    let output = cargo()
        .args(["metadata", "--format-version", "1", "--no-deps"])
        .current_dir(root)
        .output()
        .context("running cargo metadata")?;
    ensure!(
        output.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let metadata: Value =
        serde_json::from_slice(&output.stdout).context("reading cargo metadata's output")?;
    let dir = metadata["target_directory"]
        .as_str()
        .context("cargo metadata gave no target_directory")?;
    Ok(PathBuf::from(dir))
}

fn bench(args: &BenchArgs) -> Result<()> {
    let root = repo_root();
    let target = target_dir(&root)?;
    // Criterion is told where to write through CRITERION_HOME, as an absolute path: left to
    // itself, it would resolve a relative CARGO_TARGET_DIR from the bench's working directory
    // (the package folder) instead of the root.
    let criterion_dir = match std::env::var_os("CRITERION_HOME") {
        Some(dir) => std::path::absolute(&dir)
            .with_context(|| format!("resolving CRITERION_HOME {}", Path::new(&dir).display()))?,
        None => target.join("criterion"),
    };
    let out_dir = target.join("bench");
    let specs: Vec<&BenchSpec> = BENCHES
        .iter()
        .filter(|spec| args.names.is_empty() || args.names.iter().any(|n| n == spec.name))
        .collect();

    let _busy = (args.busy > 0).then(|| Busy::start(args.busy));
    for spec in specs {
        if spec.features.contains(&"mujoco")
            && args.names.is_empty()
            && !root.join(".mujoco").join("SETUP_COMPLETE").is_file()
        {
            println!(
                "skipping `{}`: it needs MuJoCo; run `cargo xtask setup-mujoco` first",
                spec.name
            );
            continue;
        }
        if args.torch.is_some() && spec.torch_script.is_none() {
            println!("no PyTorch reference for `{}`; it is skipped", spec.name);
        }
        let torch_python = args
            .torch
            .as_deref()
            .filter(|_| spec.torch_script.is_some());
        let mut midl_rounds = Vec::with_capacity(args.rounds);
        let mut torch_rounds = Vec::with_capacity(args.rounds);
        for round in 0..args.rounds {
            // PyTorch first in odd rounds, so that neither side always runs on a machine the
            // other has just warmed (or heated).
            let torch_first = round % 2 == 1;
            if let (true, Some(python)) = (torch_first, torch_python) {
                torch_rounds.push(run_torch(&root, python, spec, args.threads, args.quick)?);
            }
            let medians = run_criterion(&root, &criterion_dir, spec, args)?;
            if args.rounds > 1 {
                println!(
                    "\n{} round {} of {}, median ms:",
                    spec.name,
                    round + 1,
                    args.rounds
                );
                print!("{}", median_table(&medians));
            }
            midl_rounds.push(medians);
            if let (false, Some(python)) = (torch_first, torch_python) {
                torch_rounds.push(run_torch(&root, python, spec, args.threads, args.quick)?);
            }
        }

        let medians = medians_over_rounds(&midl_rounds);
        let mut over = if args.rounds > 1 {
            format!(", medians over {} rounds", args.rounds)
        } else {
            String::new()
        };
        if args.busy > 0 {
            over += &format!(", one more thread busy {}% of the time", args.busy);
        }
        println!(
            "\n{} ({} thread(s), {}{over}), median ms:",
            spec.name,
            args.threads,
            cpu_model()
        );
        print!("{}", median_table(&medians));
        let path = out_dir.join(format!("{}.json", spec.name));
        write_atomic(&path, &results_json(args.threads, &medians))?;
        println!("wrote {}", path.display());

        if !torch_rounds.is_empty() {
            println!(
                "\n{} ({} thread(s){over}), midl vs PyTorch:",
                spec.name, args.threads
            );
            if args.rounds > 1 {
                print!("{}", rounds_table(&medians, &midl_rounds, &torch_rounds));
            } else {
                print!("{}", comparison_table(&medians, &torch_rounds[0]));
            }
            let torch = torch_medians_over_rounds(&torch_rounds);
            let path = out_dir.join(format!("torch_{}.json", spec.name));
            let text = serde_json::to_string_pretty(&Value::Object(torch))? + "\n";
            write_atomic(&path, &text)?;
            println!("wrote {}", path.display());
        }
    }
    Ok(())
}

/// The period of [`Busy`]'s duty cycle: a few scheduler time slices' worth, so that the
/// spinning thread and the benchmark's threads take turns on a core many times per product.
const BUSY_PERIOD: Duration = Duration::from_millis(4);

/// A thread that spins `percent`% of every [`BUSY_PERIOD`] and sleeps the rest, until
/// dropped: another process on one of the cores, as on a shared machine.
struct Busy {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Busy {
    fn start(percent: u32) -> Busy {
        let stop = Arc::new(AtomicBool::new(false));
        let on = BUSY_PERIOD * percent / 100;
        let off = BUSY_PERIOD - on;
        let flag = Arc::clone(&stop);
        let thread = std::thread::spawn(move || {
            while !flag.load(Ordering::Relaxed) {
                let start = Instant::now();
                while start.elapsed() < on {
                    std::hint::spin_loop();
                }
                if !off.is_zero() {
                    std::thread::sleep(off);
                }
            }
        });
        Busy {
            stop,
            thread: Some(thread),
        }
    }
}

impl Drop for Busy {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            // A panic in a loop of `Instant` and `sleep` is not expected; nothing to report.
            let _ = thread.join();
        }
    }
}

/// Runs `spec`'s criterion bench once and returns the median of every case (as
/// [`collect_medians`] reads them).
fn run_criterion(
    root: &Path,
    criterion_dir: &Path,
    spec: &BenchSpec,
    args: &BenchArgs,
) -> Result<Vec<(String, f64)>> {
    let started = SystemTime::now();
    let mut cmd = cargo();
    cmd.current_dir(root)
        .args(["bench", "-p", spec.package, "--bench", spec.target])
        .args(spec.features.iter().flat_map(|f| ["--features", f]))
        .env("MIDL_THREADS", args.threads.to_string())
        .env("CRITERION_HOME", criterion_dir);
    if args.quick {
        cmd.args(["--", "--quick"]);
    }
    run(&mut cmd)?;
    collect_medians(criterion_dir, spec, Some(started))
}

/// The median of a non-empty list (the mean of the middle two for an even length).
fn median(values: &[f64]) -> f64 {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let mid = sorted.len() / 2;
    if sorted.len() % 2 == 1 {
        sorted[mid]
    } else {
        (sorted[mid - 1] + sorted[mid]) / 2.0
    }
}

/// Each case's median over the rounds, in the first round's order (a case missing from a
/// round is left out of that round's values).
fn medians_over_rounds(rounds: &[Vec<(String, f64)>]) -> Vec<(String, f64)> {
    let Some(first) = rounds.first() else {
        return Vec::new();
    };
    first
        .iter()
        .map(|(case, _)| {
            let values: Vec<f64> = rounds
                .iter()
                .filter_map(|r| r.iter().find(|(c, _)| c == case).map(|&(_, ms)| ms))
                .collect();
            (case.clone(), median(&values))
        })
        .collect()
}

/// The PyTorch reference's figures over the rounds: each case's time the median of the rounds'
/// (the other values, the thread count among them, as the first round has them).
fn torch_medians_over_rounds(
    rounds: &[serde_json::Map<String, Value>],
) -> serde_json::Map<String, Value> {
    let mut out = rounds.first().cloned().unwrap_or_default();
    for (case, value) in out.iter_mut() {
        let values: Vec<f64> = rounds
            .iter()
            .filter_map(|r| r.get(case).and_then(Value::as_f64))
            .collect();
        if case != "threads" && value.is_number() && !values.is_empty() {
            *value = Value::from(median(&values));
        }
    }
    out
}

/// midl's medians over the rounds (`medians`, [`medians_over_rounds`] of `midl`) and
/// PyTorch's side by side, with the median of the per-round midl/PyTorch ratios and their
/// range.
fn rounds_table(
    medians: &[(String, f64)],
    midl: &[Vec<(String, f64)>],
    torch: &[serde_json::Map<String, Value>],
) -> String {
    let torch_medians = torch_medians_over_rounds(torch);
    let width = case_width(medians.iter().map(|(case, _)| case.as_str()));
    let mut text = format!(
        "{:<width$}  {:>12}  {:>12}  {:>11}  {:>11}\n",
        "case", "midl ms", "torch ms", "midl/torch", "range"
    );
    for (case, ms) in medians {
        let ratios: Vec<f64> = midl
            .iter()
            .zip(torch)
            .filter_map(|(m, t)| {
                let m = m.iter().find(|(c, _)| c == case)?.1;
                Some(m / t.get(case)?.as_f64()?)
            })
            .collect();
        match torch_medians.get(case).and_then(Value::as_f64) {
            Some(t) if !ratios.is_empty() => {
                let (lo, hi) = ratios
                    .iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &r| {
                        (lo.min(r), hi.max(r))
                    });
                writeln!(
                    text,
                    "{case:<width$}  {:>12}  {:>12}  {:>11.2}  {:>11}",
                    fmt_ms(*ms),
                    fmt_ms(t),
                    median(&ratios),
                    format!("{lo:.2}-{hi:.2}")
                )
            }
            _ => writeln!(
                text,
                "{case:<width$}  {:>12}  {:>12}  {:>11}  {:>11}",
                fmt_ms(*ms),
                "-",
                "-",
                "-"
            ),
        }
        .expect("writing to a String");
    }
    text
}

/// Reads the median of every case of `spec` from criterion's results under `criterion_dir`, in
/// milliseconds: first the listed cases in their order, then any other case under the group,
/// sorted by name.
///
/// With `since`, a result written before that time is stale (left by an earlier run): a listed
/// case with a stale result is an error, another case with one is left out. A listed case that the
/// bench put outside any group (`<criterion dir>/<case>`) is read from there.
fn collect_medians(
    criterion_dir: &Path,
    spec: &BenchSpec,
    since: Option<SystemTime>,
) -> Result<Vec<(String, f64)>> {
    let group_dir = criterion_dir.join(spec.group);
    let mut medians = Vec::new();
    for &case in spec.cases {
        let candidates = [group_dir.join(case), criterion_dir.join(case)];
        let Some(dir) = candidates.iter().find(|d| estimates_path(d).is_file()) else {
            bail!(
                "no criterion result for `{case}` in {} (the bench `{}` must define it in \
                 `benchmark_group(\"{}\")`)",
                group_dir.display(),
                spec.target,
                spec.group
            );
        };
        ensure!(
            is_fresh(&estimates_path(dir), since)?,
            "the result for `{case}` in {} is older than this run: did the bench skip it?",
            dir.display()
        );
        medians.push((case.to_owned(), read_median_ms(&estimates_path(dir))?));
    }

    let mut extra = Vec::new();
    if group_dir.is_dir() {
        find_cases(&group_dir, &group_dir, 0, &mut extra)?;
    }
    extra.sort();
    for (case, dir) in extra {
        if spec.cases.contains(&case.as_str()) || !is_fresh(&estimates_path(&dir), since)? {
            continue;
        }
        let median = read_median_ms(&estimates_path(&dir))?;
        medians.push((case, median));
    }
    Ok(medians)
}

/// Where criterion keeps the latest estimates of the case whose folder is `case_dir`.
fn estimates_path(case_dir: &Path) -> PathBuf {
    case_dir.join("new").join("estimates.json")
}

/// Collects every case folder below `dir` (a folder with `new/estimates.json`) as its path
/// relative to `group_dir`, `/`-separated; a parameterised case (`group/function/value`) thus
/// becomes `function/value`. Criterion's `report` folders are not cases.
fn find_cases(
    group_dir: &Path,
    dir: &Path,
    depth: usize,
    out: &mut Vec<(String, PathBuf)>,
) -> Result<()> {
    const MAX_DEPTH: usize = 4;
    let entries = fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))?;
    for entry in entries {
        let path = entry?.path();
        if !path.is_dir() || path.file_name().is_some_and(|n| n == "report") {
            continue;
        }
        if estimates_path(&path).is_file() {
            let rel = path
                .strip_prefix(group_dir)
                .expect("path lies below group_dir");
            let name: Vec<String> = rel
                .components()
                .map(|c| c.as_os_str().to_string_lossy().into_owned())
                .collect();
            out.push((name.join("/"), path));
        } else if depth < MAX_DEPTH {
            find_cases(group_dir, &path, depth + 1, out)?;
        }
    }
    Ok(())
}

/// Whether `path` was written at or after `since` (always true without `since`). Two seconds of
/// slack cover file systems with coarse timestamps.
fn is_fresh(path: &Path, since: Option<SystemTime>) -> Result<bool> {
    let Some(since) = since else {
        return Ok(true);
    };
    let modified = fs::metadata(path)
        .and_then(|m| m.modified())
        .with_context(|| format!("reading the time of {}", path.display()))?;
    Ok(modified + Duration::from_secs(2) >= since)
}

/// Criterion's median point estimate (nanoseconds) of one case, in milliseconds.
fn read_median_ms(path: &Path) -> Result<f64> {
    let text = fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let estimates: Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let ns = estimates["median"]["point_estimate"]
        .as_f64()
        .with_context(|| format!("{} has no median.point_estimate", path.display()))?;
    ensure!(
        ns.is_finite() && ns >= 0.0,
        "{} has median {ns} ns",
        path.display()
    );
    Ok(ns / 1e6)
}

/// The flat JSON object `{"threads": N, "<case>": median_ms, ...}`, cases in `medians` order.
fn results_json(threads: usize, medians: &[(String, f64)]) -> String {
    let mut text = format!("{{\n  \"threads\": {threads}");
    for (case, ms) in medians {
        let key = Value::String(case.clone());
        write!(text, ",\n  {key}: {}", Value::from(*ms)).expect("writing to a String");
    }
    text.push_str("\n}\n");
    text
}

fn median_table(medians: &[(String, f64)]) -> String {
    let width = case_width(medians.iter().map(|(case, _)| case.as_str()));
    let mut text = format!("{:<width$}  {:>12}\n", "case", "median ms");
    for (case, ms) in medians {
        writeln!(text, "{case:<width$}  {:>12}", fmt_ms(*ms)).expect("writing to a String");
    }
    text
}

/// The CPU's model name, as the first `model name` line of `/proc/cpuinfo` gives it (figures
/// differ by CPU, and so do midl/PyTorch ratios), or "CPU unknown".
fn cpu_model() -> String {
    fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|text| cpu_model_in(&text))
        .unwrap_or_else(|| "CPU unknown".to_owned())
}

/// The value of the first `model name` line of a `/proc/cpuinfo` text.
fn cpu_model_in(cpuinfo: &str) -> Option<String> {
    cpuinfo.lines().find_map(|line| {
        let (key, value) = line.split_once(':')?;
        (key.trim() == "model name").then(|| value.trim().to_owned())
    })
}

/// midl's and PyTorch's medians side by side, with midl/PyTorch (below 1: midl is faster).
fn comparison_table(midl: &[(String, f64)], torch: &serde_json::Map<String, Value>) -> String {
    let width = case_width(midl.iter().map(|(case, _)| case.as_str()));
    let mut text = format!(
        "{:<width$}  {:>12}  {:>12}  {:>11}\n",
        "case", "midl ms", "torch ms", "midl/torch"
    );
    for (case, ms) in midl {
        match torch.get(case).and_then(Value::as_f64) {
            Some(t) => writeln!(
                text,
                "{case:<width$}  {:>12}  {:>12}  {:>11.2}",
                fmt_ms(*ms),
                fmt_ms(t),
                ms / t
            ),
            None => writeln!(
                text,
                "{case:<width$}  {:>12}  {:>12}  {:>11}",
                fmt_ms(*ms),
                "-",
                "-"
            ),
        }
        .expect("writing to a String");
    }
    text
}

/// A time in milliseconds with three decimals, or four significant digits below 0.1 ms.
fn fmt_ms(ms: f64) -> String {
    if ms >= 0.1 {
        format!("{ms:.3}")
    } else {
        format!("{ms:.3e}")
    }
}

fn case_width<'a>(cases: impl Iterator<Item = &'a str>) -> usize {
    cases.map(str::len).max().unwrap_or(0).max("case".len())
}

/// Runs `spec`'s PyTorch reference (`bench/<script>`) with `python` at `threads` threads and
/// returns the JSON object it prints last. MKL's and OpenMP's thread counts are set in its
/// environment too, as the script itself sets them before it loads PyTorch.
fn run_torch(
    root: &Path,
    python: &str,
    spec: &BenchSpec,
    threads: usize,
    quick: bool,
) -> Result<serde_json::Map<String, Value>> {
    let script = spec
        .torch_script
        .with_context(|| format!("`{}` has no PyTorch reference", spec.name))?;
    let path = root.join(TORCH_DIR).join(script);
    ensure!(
        path.is_file(),
        "the PyTorch reference {} is missing",
        path.display()
    );
    let mut cmd = Command::new(python);
    cmd.arg(&path)
        .args(["--threads", &threads.to_string()])
        .env("OMP_NUM_THREADS", threads.to_string())
        .env("MKL_NUM_THREADS", threads.to_string());
    if quick {
        cmd.arg("--quick");
    }
    let line = format!("{cmd:?}");
    let output = cmd
        .stderr(process::Stdio::inherit())
        .output()
        .with_context(|| format!("starting {line} (is `{python}` a Python interpreter?)"))?;
    ensure!(output.status.success(), "{line} failed ({})", output.status);
    parse_torch_output(&String::from_utf8_lossy(&output.stdout))
        .with_context(|| format!("reading the output of {line}"))
}

/// The last non-empty line of the script's output, which must be a JSON object.
fn parse_torch_output(stdout: &str) -> Result<serde_json::Map<String, Value>> {
    let last = stdout
        .lines()
        .rev()
        .find(|line| !line.trim().is_empty())
        .context("it printed nothing")?;
    match serde_json::from_str(last).context("its last line is not JSON")? {
        Value::Object(map) => Ok(map),
        other => bail!("its last line is not a JSON object: {other}"),
    }
}

/// Writes `text` to a temporary file beside `path`, then renames it over `path`, so a reader
/// never sees half a file.
fn write_atomic(path: &Path, text: &str) -> Result<()> {
    let dir = path.parent().context("output path has no folder")?;
    fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
}

/// Runs `.ci/run`, the one definition of what CI checks.
fn ci() -> Result<()> {
    let root = repo_root();
    run(Command::new("bash")
        .arg(root.join(".ci").join("run"))
        .current_dir(&root))
}

#[cfg(test)]
mod tests {
    use super::*;

    use std::sync::atomic::{AtomicUsize, Ordering};

    fn args(line: &str) -> Vec<String> {
        line.split_whitespace().map(str::to_owned).collect()
    }

    /// A new empty folder under the system's temporary folder, removed when dropped.
    struct TempDir(PathBuf);

    impl TempDir {
        fn new() -> TempDir {
            static COUNTER: AtomicUsize = AtomicUsize::new(0);
            let n = COUNTER.fetch_add(1, Ordering::Relaxed);
            let dir = std::env::temp_dir().join(format!("xtask-test-{}-{n}", std::process::id()));
            let _ = fs::remove_dir_all(&dir);
            fs::create_dir_all(&dir).unwrap();
            TempDir(dir)
        }
    }

    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = fs::remove_dir_all(&self.0);
        }
    }

    /// Lays out one case as criterion 0.8 does: `<dir>/new/estimates.json` with a median in ns.
    fn fake_case(dir: &Path, median_ns: f64) {
        fs::create_dir_all(dir.join("new")).unwrap();
        let estimates = serde_json::json!({
            "mean": {"point_estimate": median_ns * 1.1, "standard_error": 1.0},
            "median": {"point_estimate": median_ns, "standard_error": 1.0},
        });
        fs::write(estimates_path(dir), estimates.to_string()).unwrap();
    }

    const SPEC: BenchSpec = BenchSpec {
        name: "demo",
        package: "demo",
        target: "demo",
        features: &[],
        group: "core",
        cases: &["b_case", "a_case"],
        torch_script: None,
    };

    #[test]
    fn parses_bench_options_in_both_spellings() {
        let expected = Cmd::Bench(BenchArgs {
            names: vec!["core".to_owned()],
            threads: 2,
            rounds: 3,
            busy: 50,
            quick: true,
            torch: Some("python3".to_owned()),
        });
        assert_eq!(
            parse_args(&args(
                "bench core --threads 2 --rounds 3 --busy 50 --quick --torch python3"
            ))
            .unwrap(),
            expected
        );
        assert_eq!(
            parse_args(&args(
                "bench --threads=2 --torch=python3 core --busy=50 --rounds=3 --quick"
            ))
            .unwrap(),
            expected
        );
        let Cmd::Bench(defaults) = parse_args(&args("bench")).unwrap() else {
            panic!("bench parses as Cmd::Bench");
        };
        assert_eq!(
            (
                defaults.threads,
                defaults.rounds,
                defaults.busy,
                defaults.quick,
                defaults.torch
            ),
            (1, 1, 0, false, None)
        );
    }

    #[test]
    fn rejects_bad_command_lines_with_a_reason() {
        for (line, reason) in [
            ("", "no command"),
            ("frobnicate", "unknown command `frobnicate`"),
            ("bench --threads 0", "at least 1"),
            ("bench --threads two", "got `two`"),
            ("bench --threads", "needs a value"),
            ("bench --rounds 0", "at least 1"),
            ("bench --rounds=many", "got `many`"),
            ("bench --busy 0", "from 1 to 100"),
            ("bench --busy 101", "got `101`"),
            ("bench --busy=half", "got `half`"),
            ("bench --fast", "unknown option `--fast`"),
            ("bench nosuch", "unknown benchmark `nosuch`"),
            ("bench --quick=yes", "takes no value"),
            ("ci --all", "takes no arguments"),
        ] {
            let err = parse_args(&args(line)).unwrap_err().to_string();
            assert!(err.contains(reason), "`{line}` gave `{err}`");
        }
        assert_eq!(parse_args(&args("help")).unwrap(), Cmd::Help);
        assert_eq!(parse_args(&args("bench -h")).unwrap(), Cmd::Help);
    }

    #[test]
    fn reads_listed_cases_in_order_then_extra_cases_sorted() {
        let tmp = TempDir::new();
        let group = tmp.0.join("core");
        fake_case(&group.join("a_case"), 2.5e6);
        fake_case(&group.join("b_case"), 1.0e6);
        fake_case(&group.join("z_extra"), 3.0e6);
        fake_case(&group.join("matmul").join("512"), 4.0e6);
        // Criterion's html report folders are not cases, even with files that look alike.
        fake_case(&group.join("report"), 9.0e6);
        fake_case(&group.join("a_case").join("report"), 9.0e6);

        let medians = collect_medians(&tmp.0, &SPEC, None).unwrap();
        assert_eq!(
            medians,
            vec![
                ("b_case".to_owned(), 1.0),
                ("a_case".to_owned(), 2.5),
                ("matmul/512".to_owned(), 4.0),
                ("z_extra".to_owned(), 3.0),
            ]
        );
    }

    #[test]
    fn reads_an_ungrouped_listed_case_from_the_top_folder() {
        let tmp = TempDir::new();
        fake_case(&tmp.0.join("core").join("a_case"), 1e6);
        fake_case(&tmp.0.join("b_case"), 7e6);
        let medians = collect_medians(&tmp.0, &SPEC, None).unwrap();
        assert_eq!(medians[0], ("b_case".to_owned(), 7.0));
    }

    #[test]
    fn a_missing_or_stale_listed_case_is_an_error_naming_it() {
        let tmp = TempDir::new();
        fake_case(&tmp.0.join("core").join("b_case"), 1e6);
        let err = collect_medians(&tmp.0, &SPEC, None)
            .unwrap_err()
            .to_string();
        assert!(err.contains("`a_case`"), "{err}");

        fake_case(&tmp.0.join("core").join("a_case"), 1e6);
        let later = SystemTime::now() + Duration::from_secs(60);
        let err = collect_medians(&tmp.0, &SPEC, Some(later))
            .unwrap_err()
            .to_string();
        assert!(err.contains("older than this run"), "{err}");
    }

    #[test]
    fn a_stale_extra_case_is_left_out() {
        let tmp = TempDir::new();
        let group = tmp.0.join("core");
        fake_case(&group.join("a_case"), 1e6);
        fake_case(&group.join("b_case"), 1e6);
        fake_case(&group.join("old_case"), 1e6);
        let old = fs::File::options()
            .write(true)
            .open(estimates_path(&group.join("old_case")))
            .unwrap();
        old.set_modified(SystemTime::now() - Duration::from_secs(3600))
            .unwrap();
        let since = SystemTime::now() - Duration::from_secs(60);
        let medians = collect_medians(&tmp.0, &SPEC, Some(since)).unwrap();
        let names: Vec<&str> = medians.iter().map(|(c, _)| c.as_str()).collect();
        assert_eq!(names, ["b_case", "a_case"]);
    }

    #[test]
    fn a_malformed_estimate_is_an_error_naming_the_file() {
        let tmp = TempDir::new();
        let dir = tmp.0.join("core").join("b_case");
        fake_case(&dir, 1e6);
        fs::write(estimates_path(&dir), r#"{"mean": {}}"#).unwrap();
        let err = collect_medians(&tmp.0, &SPEC, None)
            .unwrap_err()
            .to_string();
        assert!(err.contains("median.point_estimate"), "{err}");
    }

    #[test]
    fn results_json_is_one_flat_object() {
        let medians = vec![("b_case".to_owned(), 1.5), ("m/512".to_owned(), 0.25)];
        let value: Value = serde_json::from_str(&results_json(2, &medians)).unwrap();
        assert_eq!(
            value,
            serde_json::json!({"threads": 2, "b_case": 1.5, "m/512": 0.25})
        );
    }

    #[test]
    fn rounds_give_each_case_its_median_and_the_median_ratio() {
        let round = |a: f64, b: f64| vec![("a".to_owned(), a), ("b".to_owned(), b)];
        let midl = vec![round(10.0, 1.0), round(30.0, 2.0), round(20.0, 4.0)];
        assert_eq!(
            medians_over_rounds(&midl),
            vec![("a".to_owned(), 20.0), ("b".to_owned(), 2.0)]
        );
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
        let torch: Vec<serde_json::Map<String, Value>> = [20.0, 20.0, 40.0]
            .into_iter()
            .map(|a| {
                let Value::Object(map) = serde_json::json!({"threads": 1, "a": a}) else {
                    unreachable!()
                };
                map
            })
            .collect();
        let pooled = torch_medians_over_rounds(&torch);
        assert_eq!(pooled.get("a").and_then(Value::as_f64), Some(20.0));
        assert_eq!(pooled["threads"], serde_json::json!(1));
        // Per-round ratios of `a`: 0.5, 1.5, 0.5; `b` has no reference figure.
        let table = rounds_table(&medians_over_rounds(&midl), &midl, &torch);
        let row_a = table.lines().find(|l| l.starts_with("a ")).unwrap();
        assert!(
            row_a.contains("0.50") && row_a.contains("0.50-1.50"),
            "{row_a}"
        );
        let row_b = table.lines().find(|l| l.starts_with("b ")).unwrap();
        assert!(row_b.trim_end().ends_with('-'), "{row_b}");
    }

    #[test]
    fn the_cpu_model_is_read_from_cpuinfo() {
        let text = "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 9B14\n\
                    processor\t: 1\nmodel name\t: AMD EPYC 9B14\n";
        assert_eq!(cpu_model_in(text).as_deref(), Some("AMD EPYC 9B14"));
        assert_eq!(cpu_model_in("processor\t: 0\n"), None);
    }

    #[test]
    fn write_atomic_replaces_the_file_and_leaves_no_temporary() {
        let tmp = TempDir::new();
        let path = tmp.0.join("bench").join("core.json");
        write_atomic(&path, "old").unwrap();
        write_atomic(&path, "new").unwrap();
        assert_eq!(fs::read_to_string(&path).unwrap(), "new");
        let names: Vec<_> = fs::read_dir(path.parent().unwrap()).unwrap().collect();
        assert_eq!(names.len(), 1);
    }

    #[test]
    fn torch_output_is_its_last_json_line() {
        let out = "warming up\n{\"threads\": 1, \"b_case\": 2.0}\n\n";
        let map = parse_torch_output(out).unwrap();
        assert_eq!(map["b_case"], 2.0);
        assert!(parse_torch_output("").is_err());
        assert!(parse_torch_output("[1, 2]\n").is_err());
    }

    #[test]
    fn comparison_shows_the_ratio_and_marks_missing_cases() {
        let midl = vec![("b_case".to_owned(), 1.0), ("only_midl".to_owned(), 3.0)];
        let Value::Object(torch) = serde_json::json!({"threads": 1, "b_case": 4.0}) else {
            unreachable!()
        };
        let table = comparison_table(&midl, &torch);
        let lines: Vec<&str> = table.lines().collect();
        assert!(
            lines[1].starts_with("b_case") && lines[1].ends_with("0.25"),
            "{table}"
        );
        assert!(lines[2].trim_end().ends_with('-'), "{table}");
    }

    #[test]
    fn every_pytorch_reference_is_in_the_repository_and_times_every_case() {
        let mut references = 0;
        for spec in BENCHES {
            let Some(script) = spec.torch_script else {
                continue;
            };
            references += 1;
            let path = repo_root().join(TORCH_DIR).join(script);
            let text = fs::read_to_string(&path)
                .unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
            for case in spec.cases {
                assert!(
                    text.contains(&format!("\"{case}\"")),
                    "{} does not name the case `{case}`",
                    path.display()
                );
            }
        }
        assert_eq!(
            references, 3,
            "core, told and baselines have PyTorch references"
        );
    }

    #[test]
    fn a_missing_pytorch_reference_is_an_error_naming_it() {
        let tmp = TempDir::new();
        let spec = BenchSpec {
            torch_script: Some("torch_demo.py"),
            ..SPEC
        };
        let err = run_torch(&tmp.0, "python3", &spec, 1, false)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("torch_demo.py") && err.contains("missing"),
            "{err}"
        );
        let err = run_torch(&tmp.0, "python3", &SPEC, 1, false)
            .unwrap_err()
            .to_string();
        assert!(err.contains("no PyTorch reference"), "{err}");
    }

    #[test]
    fn every_listed_benchmark_has_distinct_names_and_cases() {
        for (i, spec) in BENCHES.iter().enumerate() {
            assert!(BENCHES[..i].iter().all(|other| other.name != spec.name));
            for (j, case) in spec.cases.iter().enumerate() {
                assert!(!spec.cases[..j].contains(case), "{case} listed twice");
            }
        }
    }
}
