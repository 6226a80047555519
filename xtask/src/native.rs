//! `cargo xtask reproduce native [--scale smoke|small] [--seeds N]`: pretraining and
//! finetuning on the TD-MPC backbone for every native domain of midl-envs, in the layout of the
//! paper's Table 3.
//!
//! It builds the release `midl` binary and reads the domains from midl's environment registry
//! (`midl envs list --json`: the rows of suite `native`, each with its benchmark tasks, kept in
//! `results/native/runs/domains.json`). Its [`manifest`] holds two phases, run by the sweep
//! machinery ([`crate::sweep`]: here `--jobs` processes at a time, a finetuning run as soon as
//! its pretraining run finished, or on Slurm):
//! 1. `midl pretrain configs/native.toml` (reward-free) for MIDL and UMP on each domain and seed,
//!    into `results/native/runs/pre-<domain>-<method>-s<seed>`;
//! 2. `midl finetune` on every task of the domain from each pretraining folder, and the Oracle
//!    (`midl finetune` without `--from`: TD-MPC from scratch) with the same finetuning budget,
//!    into `results/native/runs/ft-<domain>-<task>-<method>-s<seed>`.
//!
//! It then reads every `result.json` and `metrics.csv` (marking the runs that left none) and
//! writes
//! `results/native/summary.md` (each task's final evaluation return, mean ± standard error over
//! seeds, and each domain's total; the budgets and the wall time) and
//! `results/native/curves.png` (training-episode returns against environment steps, mean over
//! seeds, one panel per task).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs;
use std::path::Path;
use std::process::{Command, Stdio};

use anyhow::{bail, ensure, Context, Result};
use plotters::prelude::*;
use serde_json::Value;

use crate::reproduce::build_midl;
use crate::sweep::{self, Manifest, Phase, Run, Timing};
use crate::{repo_root, write_atomic};

/// A row of the table's domains: a domain and the tasks its benchmark reports.
#[derive(Debug, Clone, PartialEq)]
struct Domain {
    name: String,
    tasks: Vec<String>,
}

/// The native domains of midl's environment registry with their benchmark tasks, in the
/// registry's order, from the JSON of `midl envs list --json`: the rows of suite `native`.
fn native_domains(json: &str) -> Result<Vec<Domain>> {
    let v: Value = serde_json::from_str(json).context("parsing `midl envs list --json`")?;
    let rows = v["domains"]
        .as_array()
        .context("`midl envs list --json` has no `domains` list")?;
    let strings = |row: &Value, key: &str| -> Result<Vec<String>> {
        row[key]
            .as_array()
            .with_context(|| format!("a row of `midl envs list --json` has no `{key}` list"))?
            .iter()
            .map(|t| {
                t.as_str()
                    .map(str::to_owned)
                    .context("a task that is not a string")
            })
            .collect()
    };
    let mut domains = Vec::new();
    for row in rows.iter().filter(|r| r["suite"] == "native") {
        let name = row["name"]
            .as_str()
            .context("a row of `midl envs list --json` has no name")?
            .to_owned();
        let tasks = strings(row, "benchmark_tasks")?;
        ensure!(
            !tasks.is_empty(),
            "the registry gives `{name}` no benchmark task"
        );
        domains.push(Domain { name, tasks });
    }
    ensure!(!domains.is_empty(), "the registry lists no native domain");
    Ok(domains)
}

/// Runs `midl envs list --json`.
fn envs_list_json(midl: &Path) -> Result<String> {
    let out = Command::new(midl)
        .args(["envs", "list", "--json"])
        .stderr(Stdio::inherit())
        .output()
        .with_context(|| format!("running {} envs list --json", midl.display()))?;
    ensure!(
        out.status.success(),
        "`midl envs list --json` failed ({})",
        out.status
    );
    String::from_utf8(out.stdout).context("`midl envs list --json` wrote non-UTF-8")
}

/// The methods of the table, in column order; the Oracle has no pretraining.
const METHODS: [&str; 3] = ["midl", "ump", "oracle"];

/// A budget: `smoke` checks the pipeline in minutes, `small` fits about an hour on two cores.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scale {
    name: &'static str,
    pretrain_steps: usize,
    finetune_steps: usize,
    /// TOLD updates per agent step while finetuning (`finetune.updates`), the same for
    /// all three methods: two let the Oracle solve cart-pole swing-up in 10 000 steps.
    finetune_updates: usize,
    seed_steps: usize,
    eval_episodes: usize,
    seeds: u64,
}

const SMOKE: Scale = Scale {
    name: "smoke",
    pretrain_steps: 2000,
    finetune_steps: 2000,
    finetune_updates: 2,
    seed_steps: 1000,
    eval_episodes: 1,
    seeds: 1,
};

const SMALL: Scale = Scale {
    name: "small",
    pretrain_steps: 15_000,
    finetune_steps: 10_000,
    finetune_updates: 2,
    seed_steps: 1000,
    eval_episodes: 2,
    seeds: 3,
};

/// The options of `cargo xtask reproduce native`.
#[derive(Debug, PartialEq)]
pub struct Args {
    scale: Scale,
    seeds: u64,
    /// Where and how the runs run.
    sweep: sweep::Options,
}

/// Parses the arguments after `reproduce native`.
pub fn parse_args(rest: &[String]) -> Result<Args> {
    let mut scale = SMALL;
    let mut seeds = None;
    let mut options = sweep::Options::default();
    let mut it = rest.iter();
    while let Some(arg) = it.next() {
        let (flag, inline) = match arg.split_once('=') {
            Some((f, v)) if f.starts_with("--") => (f, Some(v.to_owned())),
            _ => (arg.as_str(), None),
        };
        let mut value = || {
            inline
                .clone()
                .or_else(|| it.next().cloned())
                .with_context(|| format!("`{flag}` needs a value"))
        };
        match flag {
            "--scale" => {
                scale = match value()?.as_str() {
                    "smoke" => SMOKE,
                    "small" => SMALL,
                    other => bail!("unknown scale `{other}` (known: smoke, small)"),
                }
            }
            "--seeds" => {
                let raw = value()?;
                seeds = Some(match raw.parse::<u64>() {
                    Ok(n) if n >= 1 => n,
                    _ => bail!("`--seeds` must be a whole number of at least 1, got `{raw}`"),
                });
            }
            _ => {
                if !options.take(flag, &mut value)? {
                    bail!("unknown option `{arg}` for `reproduce native`");
                }
            }
        }
    }
    Ok(Args {
        scale,
        seeds: seeds.unwrap_or(scale.seeds),
        sweep: options,
    })
}

/// One finished finetuning run.
#[derive(Debug, Clone)]
struct Finetuned {
    seed: u64,
    eval_return: f64,
    /// Mean training-episode return over the episodes that end within the first half of the
    /// finetuning budget.
    early_return: f64,
    /// (environment step, training-episode return).
    curve: Vec<(f64, f64)>,
    seconds: f64,
}

/// The methods that pretrain.
const PRETRAINED: [&str; 2] = ["midl", "ump"];

/// The id of the pretraining run of `method` on `domain` with `seed`.
fn pre_id(domain: &str, method: &str, seed: u64) -> String {
    format!("pre-{domain}-{method}-s{seed}")
}

/// The id of the finetuning run of `method` on `domain`'s `task` with `seed`.
fn ft_id(domain: &str, task: &str, method: &str, seed: u64) -> String {
    format!("ft-{domain}-{task}-{method}-s{seed}")
}

/// The native sweep's runs on `domains`: reward-free pretraining of MIDL and UMP per domain and
/// seed, then finetuning from each on every task of its domain, and the Oracle per task and
/// seed. Every command line of the target is built here.
fn manifest(args: &Args, out: &Path, domains: &[Domain]) -> Manifest {
    let s = args.scale;
    let runs_dir = out.join("runs");
    let common = |seed: u64, domain: &str| {
        [
            format!("seed={seed}"),
            format!("env.domain={domain}"),
            format!("pretrain.seed_steps={}", s.seed_steps),
            format!("finetune.seed_steps={}", s.seed_steps),
            format!("finetune.eval_episodes={}", s.eval_episodes),
        ]
    };
    let midl_args = |sets: &[String]| {
        let mut a = vec!["configs/native.toml".to_owned()];
        for set in sets {
            a.push("--set".into());
            a.push(set.clone());
        }
        a
    };
    let mut runs = Vec::new();
    for domain in domains.iter().map(|d| d.name.as_str()) {
        for method in PRETRAINED {
            for seed in 0..args.seeds {
                let mut sets = common(seed, domain).to_vec();
                sets.extend([
                    format!("method={method}"),
                    format!("pretrain.steps={}", s.pretrain_steps),
                ]);
                let id = pre_id(domain, method, seed);
                let dir = runs_dir.join(&id);
                runs.push(Run::new(id, Phase::Pretrain, midl_args(&sets), dir));
            }
        }
    }
    for Domain {
        name: domain,
        tasks,
    } in domains
    {
        for task in tasks {
            for method in METHODS {
                for seed in 0..args.seeds {
                    let mut sets = common(seed, domain).to_vec();
                    sets.extend([
                        format!("env.task={task}"),
                        format!("finetune.steps={}", s.finetune_steps),
                        format!("finetune.updates={}", s.finetune_updates),
                    ]);
                    if !PRETRAINED.contains(&method) {
                        // The Oracle: TD-MPC from scratch, no pretraining folder.
                        sets.push(format!("method={method}"));
                    }
                    let mut a = midl_args(&sets);
                    let after = PRETRAINED.contains(&method).then(|| {
                        let pre = pre_id(domain, method, seed);
                        a.push("--from".into());
                        a.push(runs_dir.join(&pre).display().to_string());
                        pre
                    });
                    let id = ft_id(domain, task, method, seed);
                    let dir = runs_dir.join(&id);
                    let mut run = Run::new(id, Phase::Finetune, a, dir);
                    run.after = after;
                    runs.push(run);
                }
            }
        }
    }
    Manifest {
        target: "native".into(),
        out: out.to_owned(),
        runs,
        aggregate: [
            vec![
                "reproduce".to_owned(),
                "native".into(),
                "--scale".into(),
                s.name.into(),
                "--seeds".into(),
                args.seeds.to_string(),
            ],
            sweep::Options::aggregate_args(out),
        ]
        .concat(),
    }
}

/// The domains of the sweep into `out`: from the registry of a freshly built `midl`, kept in
/// `out/runs/domains.json`; with `--summary-only`, the ones kept there by the sweep.
fn domains(args: &Args, out: &Path) -> Result<Vec<Domain>> {
    let runs = out.join("runs");
    let path = runs.join("domains.json");
    let json = if args.sweep.summary_only {
        fs::read_to_string(&path)
            .with_context(|| format!("reading {} (from the sweep)", path.display()))?
    } else {
        let json = envs_list_json(&build_midl(&repo_root())?)?;
        fs::create_dir_all(&runs).with_context(|| format!("creating {}", runs.display()))?;
        write_atomic(&path, &json)?;
        json
    };
    native_domains(&json)
}

/// Runs the reproduction (see the [module docs](self)).
pub fn reproduce(args: &Args) -> Result<()> {
    let out = args.sweep.out_dir("native")?;
    let domains = domains(args, &out)?;
    let manifest = manifest(args, &out, &domains);
    sweep::run_target(&manifest, &args.sweep, &|timing| {
        aggregate(args, &domains, &manifest, timing)
    })
}

/// Writes the summary and the figure from the finetuning runs' folders.
fn aggregate(
    args: &Args,
    domains: &[Domain],
    manifest: &Manifest,
    timing: Option<&Timing>,
) -> Result<()> {
    let s = args.scale;
    let out = &manifest.out;
    let mut results: BTreeMap<(&str, &str, &str), Vec<Finetuned>> = BTreeMap::new();
    for Domain { name, tasks } in domains {
        for task in tasks {
            for method in METHODS {
                let runs = results.entry((name, task, method)).or_default();
                for seed in 0..args.seeds {
                    let dir = out.join("runs").join(ft_id(name, task, method, seed));
                    if dir.join("result.json").is_file() {
                        runs.push(read_finetuned(&dir, seed, s.finetune_steps as f64 / 2.0)?);
                    }
                }
            }
        }
    }
    let summary = summary_md(args, domains, &results, timing);
    fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    write_atomic(&out.join("summary.md"), &summary)?;
    let tmp = out.join(".curves.tmp.png");
    draw_curves(&tmp, domains, &results, s.finetune_steps as f64)?;
    let png = out.join("curves.png");
    fs::rename(&tmp, &png).with_context(|| format!("renaming {}", tmp.display()))?;
    eprintln!(
        "wrote {} and {}",
        out.join("summary.md").display(),
        png.display()
    );
    Ok(())
}

fn read_finetuned(dir: &Path, seed: u64, half: f64) -> Result<Finetuned> {
    let path = dir.join("result.json");
    let text = fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let v: Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let eval_return = v["eval_return"]
        .as_f64()
        .with_context(|| format!("{} has no eval_return", path.display()))?;
    let seconds = v["seconds"].as_f64().unwrap_or(f64::NAN);
    let path = dir.join("metrics.csv");
    let text = fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let mut curve = Vec::new();
    for line in text.lines().skip(1) {
        let cols: Vec<&str> = line.split(',').collect();
        let (Some(step), Some(ret)) = (cols.first(), cols.get(3)) else {
            bail!("{}: a row without step and return", path.display());
        };
        curve.push((
            step.parse()
                .with_context(|| format!("{}: bad step", path.display()))?,
            ret.parse()
                .with_context(|| format!("{}: bad return", path.display()))?,
        ));
    }
    let early: Vec<f64> = curve
        .iter()
        .filter(|(x, _)| *x <= half)
        .map(|p| p.1)
        .collect();
    ensure!(
        !early.is_empty(),
        "{}: no episode in the first half",
        path.display()
    );
    Ok(Finetuned {
        seed,
        eval_return,
        early_return: early.iter().sum::<f64>() / early.len() as f64,
        curve,
        seconds,
    })
}

/// Mean and standard error (sample standard deviation over √n; 0 for one value).
fn mean_se(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (mean, 0.0);
    }
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, (var / n).sqrt())
}

/// A table cell: mean ± standard error over the `seeds` runs, rounded to whole returns; the
/// runs that left no result are marked (all of them: `–`).
fn cell(v: &[f64], seeds: u64) -> String {
    if v.is_empty() {
        return "–".to_owned();
    }
    let (m, se) = mean_se(v);
    if (v.len() as u64) < seeds {
        format!("{m:.0} ± {se:.0} ({} of {seeds} runs)", v.len())
    } else {
        format!("{m:.0} ± {se:.0}")
    }
}

/// One figure of each seed's run, per method in [`METHODS`]' order (empty where none ran).
fn per_method(
    results: &BTreeMap<(&str, &str, &str), Vec<Finetuned>>,
    domain: &str,
    task: &str,
    figure: fn(&Finetuned) -> f64,
) -> [Vec<f64>; 3] {
    METHODS.map(|method| {
        results
            .get(&(domain, task, method))
            .map(|r| r.iter().map(figure).collect())
            .unwrap_or_default()
    })
}

/// The method whose mean is above both others' (a tie counts for none).
fn best_mean(values: &[Vec<f64>; 3]) -> Option<usize> {
    let means = values.each_ref().map(|v| mean_se(v).0);
    (0..3).find(|&a| (0..3).all(|b| b == a || means[a] > means[b]))
}

/// A task's row of a summary table.
fn task_row(domain: &str, task: &str, values: &[Vec<f64>; 3], seeds: u64) -> String {
    let mut row = format!("| {domain} | {task} |");
    for v in values {
        let _ = write!(row, " {} |", cell(v, seeds));
    }
    row
}

fn summary_md(
    args: &Args,
    domains: &[Domain],
    results: &BTreeMap<(&str, &str, &str), Vec<Finetuned>>,
    timing: Option<&Timing>,
) -> String {
    let s = args.scale;
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# Native domains: pretraining and finetuning on TD-MPC (`--scale {}`)\n",
        s.name
    );
    let _ =
        writeln!(
        md,
        "Generated by `cargo xtask reproduce native --scale {}`{}. Each cell is the return of the \
         final evaluation (mean of {} episodes planned without exploration noise, 1000 environment \
         steps each, per-step rewards in [0, 1]), mean ± standard error over {} seeds. MIDL and \
         UMP finetune from their own reward-free pretraining (Algorithm 1, {} environment steps); \
         the Oracle is TD-MPC from scratch on the task reward; all three finetune for {} \
         environment steps, the first {} with uniformly random actions, then {} TOLD updates per \
         agent step. Action repeat 8, TOLD at the `small` sizes (latent 32, encoder 64, MLPs 128, 4 members for MIDL and UMP, 1 for the \
         Oracle), batch 128, MPPI with 256 samples × 4 iterations (`configs/native.toml`, \
         midl-agents' `latent` module docs).\n",
        s.name,
        if args.seeds != s.seeds { format!(" --seeds {}", args.seeds) } else { String::new() },
        s.eval_episodes,
        args.seeds,
        s.pretrain_steps,
        s.finetune_steps,
        s.seed_steps,
        s.finetune_updates,
    );
    let _ = writeln!(
        md,
        "| Domain | Task | MIDL | UMP | Oracle |\n|---|---|---|---|---|"
    );
    let mut wins = [0usize; 3];
    let mut tasks = 0;
    for Domain {
        name: domain,
        tasks: ts,
    } in domains
    {
        for task in ts {
            let values = per_method(results, domain, task, |f| f.eval_return);
            if let Some(best) = best_mean(&values) {
                wins[best] += 1;
            }
            tasks += 1;
            let _ = writeln!(md, "{}", task_row(domain, task, &values, args.seeds));
        }
        // Per-seed domain totals, so the total's standard error is over seeds too; a seed
        // with a run missing on some task is left out of the total.
        let totals = METHODS.map(|method| {
            (0..args.seeds)
                .filter_map(|seed| {
                    ts.iter()
                        .map(|task| {
                            results
                                .get(&(domain.as_str(), task.as_str(), method))
                                .and_then(|runs| {
                                    runs.iter().find(|f| f.seed == seed).map(|f| f.eval_return)
                                })
                        })
                        .sum::<Option<f64>>()
                })
                .collect::<Vec<f64>>()
        });
        let _ = writeln!(
            md,
            "| **{domain}** | **total** | **{}** | **{}** | **{}** |",
            cell(&totals[0], args.seeds),
            cell(&totals[1], args.seeds),
            cell(&totals[2], args.seeds)
        );
    }
    let secs: Vec<f64> = results.values().flatten().map(|f| f.seconds).collect();
    let (ft_mean, _) = mean_se(&secs);
    let _ = writeln!(
        md,
        "\nHighest mean per task (ties count for none): MIDL {} of {tasks}, UMP {}, Oracle {}. This is the experiment's \
         outcome at this budget, reported as it came out; it is far below the paper's (2M \
         pretraining and 100k finetuning steps on URLB).\n",
        wins[0], wins[1], wins[2]
    );
    let _ = writeln!(
        md,
        "Early finetuning, the same runs: mean training-episode return (with exploration noise) \
         over the episodes that end within the first {} environment steps, mean ± standard error \
         over seeds. This is where a pretrained model can help most at equal finetuning budget.\n",
        s.finetune_steps / 2
    );
    let _ = writeln!(
        md,
        "| Domain | Task | MIDL | UMP | Oracle |\n|---|---|---|---|---|"
    );
    let mut early_wins = [0usize; 3];
    for Domain {
        name: domain,
        tasks: ts,
    } in domains
    {
        for task in ts {
            let values = per_method(results, domain, task, |f| f.early_return);
            if let Some(best) = best_mean(&values) {
                early_wins[best] += 1;
            }
            let _ = writeln!(md, "{}", task_row(domain, task, &values, args.seeds));
        }
    }
    let _ = writeln!(
        md,
        "\nHighest early mean per task (ties count for none): MIDL {} of {tasks}, UMP {}, Oracle {}.\n",
        early_wins[0], early_wins[1], early_wins[2]
    );
    let expected = tasks as u64 * METHODS.len() as u64 * args.seeds;
    let present = results.values().map(Vec::len).sum::<usize>() as u64;
    if present < expected {
        let _ = writeln!(
            md,
            "{} of the {expected} finetuning runs left no result: the cells say over how many \
             runs they are (`–`: none), and a domain's total leaves out the seeds with a task \
             missing.\n",
            expected - present
        );
    }
    match timing {
        Some(t) => {
            let _ = writeln!(
                md,
                "Wall time: {:.0} s in all for {} runs (the last pretraining run ended after {:.0} s), \
                 {} processes at a time on this machine{}; one finetuning run took {ft_mean:.0} s on \
                 average.\n",
                t.wall_seconds,
                t.ran,
                t.phase_seconds.get("pretrain").copied().unwrap_or(0.0),
                t.jobs,
                t.load_average
                    .as_ref()
                    .map(|l| format!(" (load average {l} at the start)"))
                    .unwrap_or_default()
            );
        }
        None => {
            let _ = writeln!(
                md,
                "No wall time of the whole sweep: its runs did not run here in one invocation (they \
                 ran on Slurm, or the folders come from elsewhere); one finetuning run took \
                 {ft_mean:.0} s on average.\n"
            );
        }
    }
    let _ = writeln!(
        md,
        "`curves.png`: one panel per task, in the table's order, left to right; each line is the \
         training-episode return against environment steps (0 to {}), mean over seeds: MIDL \
         blue, UMP orange, Oracle green, as its legend says. Training episodes plan with \
         exploration noise, so they sit below the evaluation returns.",
        s.finetune_steps
    );
    md
}

/// The methods' colours in [`METHODS`]' order, and their names in the legend.
const METHOD_STYLES: [(RGBColor, &str); 3] = [
    (RGBColor(31, 119, 180), "MIDL"),
    (RGBColor(255, 127, 14), "UMP"),
    (RGBColor(44, 160, 44), "Oracle (TD-MPC from scratch)"),
];

/// Writes `curves.png`: a title and a legend across the top, then one panel per task (titled
/// `domain / task`) of the training-episode return against environment steps (0 to `max_step`),
/// mean over seeds, one line per method.
///
/// # Errors
/// When the font cannot be loaded ([`crate::plot::load_font`]) or the file cannot be written.
fn draw_curves(
    path: &Path,
    domains: &[Domain],
    results: &BTreeMap<(&str, &str, &str), Vec<Finetuned>>,
    max_step: f64,
) -> Result<()> {
    use crate::plot::{self, Mark};
    const PANEL: (u32, u32) = (340, 260);
    const TOP: u32 = 44 + 36;
    plot::load_font()?;
    let panels: Vec<(&str, &str)> = domains
        .iter()
        .flat_map(|d| d.tasks.iter().map(|t| (d.name.as_str(), t.as_str())))
        .collect();
    let cols = 4;
    let rows = panels.len().div_ceil(cols);
    let size = (PANEL.0 * cols as u32, TOP + PANEL.1 * rows as u32);
    let root = BitMapBackend::new(path, size).into_drawing_area();
    let err = |e: String| anyhow::anyhow!("drawing {}: {e}", path.display());
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let (top, grid) = root.split_vertically(TOP);
    let (title, legend) = top.split_vertically(44);
    let seeds = results.values().map(Vec::len).max().unwrap_or(0);
    let heading = format!(
        "Native domains: training-episode return while finetuning, mean over {seeds} seed{}",
        if seeds == 1 { "" } else { "s" }
    );
    plot::title(&title, &heading).map_err(|e| err(e.to_string()))?;
    let entries: Vec<(Mark, &str)> = METHOD_STYLES
        .iter()
        .map(|&(c, name)| (Mark::Line(c, 3), name))
        .collect();
    plot::legend(&legend, &entries).map_err(|e| err(e.to_string()))?;
    let areas = grid.split_evenly((rows, cols));
    for ((domain, task), area) in panels.iter().zip(&areas) {
        let mut chart = ChartBuilder::on(area)
            .margin(8)
            .margin_right(18)
            .caption(
                format!("{domain} / {task}"),
                plot::text(plot::PANEL_TITLE_SIZE),
            )
            .x_label_area_size(40)
            .y_label_area_size(52)
            .build_cartesian_2d(0.0..max_step, 0.0..1000.0)
            .map_err(|e| err(e.to_string()))?;
        chart
            .configure_mesh()
            .light_line_style(RGBColor(235, 235, 235))
            .bold_line_style(RGBColor(215, 215, 215))
            .x_labels(6)
            .y_labels(6)
            .x_label_formatter(&|x| plot::steps_label(*x))
            .y_label_formatter(&|y| format!("{y:.0}"))
            .label_style(plot::text(plot::TICK_SIZE))
            .axis_desc_style(plot::text(plot::LABEL_SIZE))
            .x_desc("environment steps")
            .y_desc("episode return")
            .draw()
            .map_err(|e| err(e.to_string()))?;
        for (m, method) in METHODS.iter().enumerate() {
            let Some(runs) = results.get(&(*domain, *task, *method)) else {
                continue;
            };
            let n = runs.iter().map(|r| r.curve.len()).min().unwrap_or(0);
            let line: Vec<(f64, f64)> = (0..n)
                .map(|i| {
                    let x = runs[0].curve[i].0;
                    let y = runs.iter().map(|r| r.curve[i].1).sum::<f64>() / runs.len() as f64;
                    (x, y)
                })
                .collect();
            chart
                .draw_series(LineSeries::new(line, METHOD_STYLES[m].0.stroke_width(2)))
                .map_err(|e| err(e.to_string()))?;
        }
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(list: &[&str]) -> Vec<String> {
        list.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn parses_scale_seeds_and_jobs() {
        let a = parse_args(&args(&["--scale", "smoke"])).unwrap();
        assert_eq!(
            (a.scale, a.seeds, a.sweep.jobs, a.sweep.summary_only),
            (SMOKE, 1, 2, false)
        );
        let a = parse_args(&args(&[
            "--scale=small",
            "--seeds",
            "2",
            "--jobs=1",
            "--summary-only",
        ]))
        .unwrap();
        assert_eq!(
            (a.scale, a.seeds, a.sweep.jobs, a.sweep.summary_only),
            (SMALL, 2, 1, true)
        );
        let e = parse_args(&args(&["--scale", "huge"])).unwrap_err();
        assert!(e.to_string().contains("unknown scale `huge`"), "{e}");
        assert!(parse_args(&args(&["--seeds", "0"])).is_err());
    }

    #[test]
    fn finetuning_runs_start_from_their_own_pretraining_run_and_the_oracle_from_none() {
        let a = parse_args(&args(&["--scale", "smoke", "--seeds", "2"])).unwrap();
        let d = |name: &str, tasks: &[&str]| Domain {
            name: name.into(),
            tasks: tasks.iter().map(|t| t.to_string()).collect(),
        };
        let domains = [
            d("pendulum", &["swingup"]),
            d("cartpole", &["balance", "swingup"]),
        ];
        let m = manifest(&a, Path::new("/r/out"), &domains);
        m.check().unwrap();
        assert_eq!(m.phase_count(Phase::Pretrain), 2 * 2 * 2);
        assert_eq!(m.phase_count(Phase::Finetune), 3 * 3 * 2);
        for run in m.runs.iter().filter(|r| r.phase == Phase::Finetune) {
            let from = run.args.iter().position(|a| a == "--from");
            match &run.after {
                Some(pre) => {
                    assert_eq!(
                        run.args[from.unwrap() + 1],
                        format!("/r/out/runs/{pre}"),
                        "{}",
                        run.id
                    );
                    assert!(run.id.ends_with(&pre[pre.len() - 3..]), "{}", run.id);
                }
                None => assert!(run.id.contains("-oracle-") && from.is_none(), "{}", run.id),
            }
        }
        let back = parse_args(&m.aggregate[2..]).unwrap();
        assert_eq!((back.scale, back.seeds), (SMOKE, 2));
        assert!(back.sweep.summary_only);
    }

    #[test]
    fn a_cell_says_over_how_many_runs_it_is() {
        assert_eq!(cell(&[1.0, 3.0], 2), "2 ± 1");
        assert_eq!(cell(&[1.0, 3.0], 3), "2 ± 1 (2 of 3 runs)");
        assert_eq!(cell(&[], 3), "–");
    }

    #[test]
    fn native_domains_are_the_registrys_native_rows_and_benchmark_tasks() {
        let json = r#"{"domains": [
            {"name": "point_mass_wind", "suite": "toy", "tasks": ["reach_origin"],
             "benchmark_tasks": ["reach_origin"]},
            {"name": "cartpole", "suite": "native", "tasks": ["balance", "balance_sparse"],
             "benchmark_tasks": ["balance"]},
            {"name": "pendulum", "suite": "native", "tasks": ["swingup"],
             "benchmark_tasks": ["swingup"]},
            {"name": "walker", "suite": "urlb", "tasks": ["stand"], "benchmark_tasks": ["stand"]}
        ]}"#;
        let domains = native_domains(json).unwrap();
        let d = |name: &str, tasks: &[&str]| Domain {
            name: name.into(),
            tasks: tasks.iter().map(|t| t.to_string()).collect(),
        };
        assert_eq!(
            domains,
            [d("cartpole", &["balance"]), d("pendulum", &["swingup"])]
        );
        for (bad, expected) in [
            ("[]", "no `domains` list"),
            (r#"{"domains": []}"#, "no native domain"),
            (
                r#"{"domains": [{"name": "x", "suite": "native", "benchmark_tasks": []}]}"#,
                "gives `x` no benchmark task",
            ),
            (
                r#"{"domains": [{"name": "x", "suite": "native"}]}"#,
                "no `benchmark_tasks` list",
            ),
        ] {
            let e = format!("{:#}", native_domains(bad).unwrap_err());
            assert!(e.contains(expected), "{bad}: {e}");
        }
    }

    #[test]
    fn draws_the_curves_with_their_text() {
        let dir = std::env::temp_dir().join(format!("xtask-curves-test-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let path = dir.join("curves.png");
        let run = |slope: f64| Finetuned {
            seed: 0,
            eval_return: 0.0,
            early_return: 0.0,
            curve: (1..=10)
                .map(|i| (i as f64 * 1000.0, slope * i as f64))
                .collect(),
            seconds: 1.0,
        };
        let domains = [
            Domain {
                name: "cartpole".into(),
                tasks: vec!["balance".into(), "swingup".into()],
            },
            Domain {
                name: "reacher".into(),
                tasks: vec!["reach_top_left".into()],
            },
        ];
        let mut results = BTreeMap::new();
        for d in &domains {
            for task in &d.tasks {
                for (m, method) in METHODS.iter().enumerate() {
                    let slope = 30.0 * (m + 1) as f64;
                    results.insert(
                        (d.name.as_str(), task.as_str(), *method),
                        vec![run(slope), run(slope + 5.0)],
                    );
                }
            }
        }
        draw_curves(&path, &domains, &results, 10_000.0).unwrap();
        let bytes = fs::read(&path).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn mean_and_standard_error() {
        let (m, se) = mean_se(&[1.0, 2.0, 3.0]);
        assert!((m - 2.0).abs() < 1e-12);
        assert!((se - (1.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(mean_se(&[5.0]), (5.0, 0.0));
    }
}
