//! `cargo xtask reproduce native [--scale smoke|small] [--seeds N] [--jobs J]`: pretraining and
//! finetuning on the TD-MPC backbone for every native domain of midl-envs, in the layout of the
//! paper's Table 3.
//!
//! It builds the release `midl` binary and reads the domains from midl's environment registry
//! (`midl envs list --json`: the rows of suite `native`, each with its benchmark tasks, kept in
//! `results/native/runs/domains.json`), then in two passes, `--jobs` processes at a time:
//! 1. `midl pretrain configs/native.toml` (reward-free) for MIDL and UMP on each domain and seed,
//!    into `results/native/runs/pre-<domain>-<method>-s<seed>`;
//! 2. `midl finetune` on every task of the domain from each pretraining folder, and the Oracle
//!    (`midl finetune` without `--from`: TD-MPC from scratch) with the same finetuning budget,
//!    into `results/native/runs/ft-<domain>-<task>-<method>-s<seed>`.
//!
//! It then reads every `result.json` and `metrics.csv` and writes
//! `results/native/summary.md` (each task's final evaluation return, mean ± standard error over
//! seeds, and each domain's total; the budgets and the wall time) and
//! `results/native/curves.png` (training-episode returns against environment steps, mean over
//! seeds, one panel per task).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use plotters::prelude::*;
use serde_json::Value;

use crate::reproduce::{build_midl, run_pool};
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
    jobs: usize,
    /// Only re-read the run folders of an earlier run and rewrite the summary and the figure.
    summary_only: bool,
}

/// Parses the arguments after `reproduce native`.
pub fn parse_args(rest: &[String]) -> Result<Args> {
    let mut scale = SMALL;
    let mut seeds = None;
    let mut jobs = 2;
    let mut summary_only = false;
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
            "--jobs" => {
                let raw = value()?;
                jobs = match raw.parse::<usize>() {
                    Ok(n) if n >= 1 => n,
                    _ => bail!("`--jobs` must be a whole number of at least 1, got `{raw}`"),
                };
            }
            "--summary-only" => summary_only = true,
            _ => bail!("unknown option `{arg}` for `reproduce native`"),
        }
    }
    Ok(Args {
        scale,
        seeds: seeds.unwrap_or(scale.seeds),
        jobs,
        summary_only,
    })
}

/// One finished finetuning run.
#[derive(Debug, Clone)]
struct Finetuned {
    eval_return: f64,
    /// Mean training-episode return over the episodes that end within the first half of the
    /// finetuning budget.
    early_return: f64,
    /// (environment step, training-episode return).
    curve: Vec<(f64, f64)>,
    seconds: f64,
}

fn fresh(dir: &Path) -> Result<()> {
    if dir.exists() {
        fs::remove_dir_all(dir)
            .with_context(|| format!("removing the old run {}", dir.display()))?;
    }
    Ok(())
}

fn midl_cmd(midl: &Path, root: &Path, verb: &str, sets: &[String], dir: &Path) -> Command {
    let mut cmd = Command::new(midl);
    cmd.current_dir(root).arg(verb).arg("configs/native.toml");
    for s in sets {
        cmd.arg("--set").arg(s);
    }
    cmd.arg("--out")
        .arg(dir)
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    cmd
}

/// Runs the reproduction (see the [module docs](self)).
pub fn reproduce(args: &Args) -> Result<()> {
    let root = repo_root();
    let midl = if args.summary_only {
        std::path::PathBuf::new()
    } else {
        build_midl(&root)?
    };
    let s = args.scale;
    let out = root.join("results").join("native");
    let runs = out.join("runs");
    let started = Instant::now();
    let load = fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|t| t.split_whitespace().next().map(str::to_owned));
    // The domains come from the registry; the list the runs used is kept beside them, for
    // `--summary-only`.
    let domains_path = runs.join("domains.json");
    let domains_json = if args.summary_only {
        fs::read_to_string(&domains_path)
            .with_context(|| format!("reading {} (from the full run)", domains_path.display()))?
    } else {
        let json = envs_list_json(&midl)?;
        fs::create_dir_all(&runs).with_context(|| format!("creating {}", runs.display()))?;
        write_atomic(&domains_path, &json)?;
        json
    };
    let domains = native_domains(&domains_json)?;

    let common = |seed: u64, domain: &str| {
        vec![
            format!("seed={seed}"),
            format!("env.domain={domain}"),
            format!("pretrain.seed_steps={}", s.seed_steps),
            format!("finetune.seed_steps={}", s.seed_steps),
            format!("finetune.eval_episodes={}", s.eval_episodes),
        ]
    };
    let pre_dir =
        |domain: &str, method: &str, seed: u64| runs.join(format!("pre-{domain}-{method}-s{seed}"));
    let mut pre = Vec::new();
    for domain in domains.iter().map(|d| d.name.as_str()) {
        for method in ["midl", "ump"] {
            for seed in 0..args.seeds {
                let dir = pre_dir(domain, method, seed);
                if !args.summary_only {
                    fresh(&dir)?;
                }
                let mut sets = common(seed, domain);
                sets.extend([
                    format!("method={method}"),
                    format!("pretrain.steps={}", s.pretrain_steps),
                ]);
                let cmd = midl_cmd(&midl, &root, "pretrain", &sets, &dir);
                pre.push((format!("pretrain {domain} {method} seed {seed}"), cmd));
            }
        }
    }
    let mut ft = Vec::new();
    for Domain {
        name: domain,
        tasks,
    } in &domains
    {
        for task in tasks {
            for method in METHODS {
                for seed in 0..args.seeds {
                    let dir = runs.join(format!("ft-{domain}-{task}-{method}-s{seed}"));
                    if !args.summary_only {
                        fresh(&dir)?;
                    }
                    let mut sets = common(seed, domain);
                    sets.extend([
                        format!("env.task={task}"),
                        format!("finetune.steps={}", s.finetune_steps),
                        format!("finetune.updates={}", s.finetune_updates),
                    ]);
                    if method == "oracle" {
                        sets.push("method=oracle".into());
                    }
                    let mut cmd = midl_cmd(&midl, &root, "finetune", &sets, &dir);
                    if method != "oracle" {
                        cmd.arg("--from").arg(pre_dir(domain, method, seed));
                    }
                    ft.push(((domain.as_str(), task.as_str(), method, seed), dir, cmd));
                }
            }
        }
    }
    let timing_path = runs.join("timing.json");
    let timing = if args.summary_only {
        let text = fs::read_to_string(&timing_path)
            .with_context(|| format!("reading {} (from the full run)", timing_path.display()))?;
        serde_json::from_str::<Value>(&text)
            .with_context(|| format!("parsing {}", timing_path.display()))?
    } else {
        eprintln!(
            "pass 1: {} pretraining runs, {} at a time",
            pre.len(),
            args.jobs
        );
        run_pool(
            pre.iter_mut().map(|(w, c)| (w.clone(), c)).collect(),
            args.jobs,
        )?;
        let pretrain_seconds = started.elapsed().as_secs_f64();
        eprintln!(
            "pass 2: {} finetuning runs, {} at a time",
            ft.len(),
            args.jobs
        );
        run_pool(
            ft.iter_mut()
                .map(|((d, t, m, seed), _, c)| (format!("finetune {d} {t} {m} seed {seed}"), c))
                .collect(),
            args.jobs,
        )?;
        let wall = started.elapsed().as_secs_f64();
        let timing = serde_json::json!({
            "wall_seconds": wall,
            "pretrain_seconds": pretrain_seconds,
            "load_average": load,
        });
        write_atomic(&timing_path, &timing.to_string())?;
        timing
    };
    let wall = timing["wall_seconds"].as_f64().unwrap_or(f64::NAN);
    let pretrain_seconds = timing["pretrain_seconds"].as_f64().unwrap_or(f64::NAN);
    let load = timing["load_average"].as_str().map(str::to_owned);

    let mut results: BTreeMap<(&str, &str, &str), Vec<Finetuned>> = BTreeMap::new();
    for ((domain, task, method, _), dir, _) in &ft {
        results
            .entry((domain, task, method))
            .or_default()
            .push(read_finetuned(dir, s.finetune_steps as f64 / 2.0)?);
    }
    let summary = summary_md(
        args,
        &domains,
        &results,
        wall,
        pretrain_seconds,
        load.as_deref(),
    );
    fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    write_atomic(&out.join("summary.md"), &summary)?;
    let tmp = out.join(".curves.tmp.png");
    draw_curves(&tmp, &domains, &results, s.finetune_steps as f64)?;
    let png = out.join("curves.png");
    fs::rename(&tmp, &png).with_context(|| format!("renaming {}", tmp.display()))?;
    eprintln!(
        "wrote {} and {} ({} runs in {wall:.0} s)",
        out.join("summary.md").display(),
        png.display(),
        pre.len() + ft.len()
    );
    Ok(())
}

fn read_finetuned(dir: &Path, half: f64) -> Result<Finetuned> {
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

/// A table cell: mean ± standard error, rounded to whole returns.
fn cell(v: &[f64]) -> String {
    let (m, se) = mean_se(v);
    format!("{m:.0} ± {se:.0}")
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
fn task_row(domain: &str, task: &str, values: &[Vec<f64>; 3]) -> String {
    let mut row = format!("| {domain} | {task} |");
    for v in values {
        let _ = write!(row, " {} |", cell(v));
    }
    row
}

fn summary_md(
    args: &Args,
    domains: &[Domain],
    results: &BTreeMap<(&str, &str, &str), Vec<Finetuned>>,
    wall: f64,
    pretrain_seconds: f64,
    load: Option<&str>,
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
        // Per-seed domain totals, so the total's standard error is over seeds too.
        let mut totals = vec![vec![0.0; args.seeds as usize]; 3];
        for task in ts {
            let values = per_method(results, domain, task, |f| f.eval_return);
            for (total, v) in totals.iter_mut().zip(&values) {
                for (t, x) in total.iter_mut().zip(v) {
                    *t += x;
                }
            }
            if let Some(best) = best_mean(&values) {
                wins[best] += 1;
            }
            tasks += 1;
            let _ = writeln!(md, "{}", task_row(domain, task, &values));
        }
        let _ = writeln!(
            md,
            "| **{domain}** | **total** | **{}** | **{}** | **{}** |",
            cell(&totals[0]),
            cell(&totals[1]),
            cell(&totals[2])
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
            let _ = writeln!(md, "{}", task_row(domain, task, &values));
        }
    }
    let _ = writeln!(
        md,
        "\nHighest early mean per task (ties count for none): MIDL {} of {tasks}, UMP {}, Oracle {}.\n",
        early_wins[0], early_wins[1], early_wins[2]
    );
    let _ = writeln!(
        md,
        "Wall time: {wall:.0} s in all ({pretrain_seconds:.0} s for the pretraining pass), {} \
         processes at a time on this machine{}; one finetuning run took {ft_mean:.0} s on average.\n",
        args.jobs,
        load.map(|l| format!(" (load average {l} at the start)")).unwrap_or_default()
    );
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
            (a.scale, a.seeds, a.jobs, a.summary_only),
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
            (a.scale, a.seeds, a.jobs, a.summary_only),
            (SMALL, 2, 1, true)
        );
        let e = parse_args(&args(&["--scale", "huge"])).unwrap_err();
        assert!(e.to_string().contains("unknown scale `huge`"), "{e}");
        assert!(parse_args(&args(&["--seeds", "0"])).is_err());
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
