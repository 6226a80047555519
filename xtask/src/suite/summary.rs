//! The aggregation of a suite target: every run's `result.json` (and the finetuning runs'
//! `metrics.csv`) into `summary.md`, `returns.png` and `curves.png`.
//!
//! A run without a result is a missing cell (`–`, or a cell that says over how many runs it
//! is), and a result that cannot be read is listed with the reason; neither stops the summary.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs;
use std::path::Path;

use anyhow::{Context, Result};
use serde_json::Value;

use super::paper::Published;
use super::stats::{iqm_interval, mean_se, SplitMix64};
use super::{figure, ft_id, pre_id, target_flags, Args, Domain, Target};
use crate::sweep::{Manifest, Timing};
use crate::write_atomic;

/// Stratified bootstrap resamples of each interquartile mean's interval.
const RESAMPLES: usize = 2000;

/// One finished finetuning run.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Finetuned {
    pub seed: u64,
    /// The mean return of the final evaluation episodes.
    pub eval_return: f64,
    /// Mean training-episode return over the episodes that end within the first half of the
    /// finetuning budget; `None` without such an episode.
    pub early_return: Option<f64>,
    /// (environment step, training-episode return), from `metrics.csv`.
    pub curve: Vec<(f64, f64)>,
    pub seconds: f64,
    pub steps_per_second: f64,
}

/// One finished pretraining run's timings.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Pretrained {
    pub seconds: f64,
    pub steps_per_second: f64,
}

/// What the run folders of a sweep hold.
#[derive(Debug, Default)]
pub(crate) struct Results {
    /// The finished finetuning runs per (domain, task, method), in seed order.
    pub finetuned: BTreeMap<(String, String, String), Vec<Finetuned>>,
    /// The finished pretraining runs per (domain, method).
    pub pretrained: BTreeMap<(String, String), Vec<Pretrained>>,
    /// The runs that left no `result.json`.
    pub missing: Vec<String>,
    /// The runs whose `result.json` could not be read, with the reason.
    pub unreadable: Vec<(String, String)>,
    /// The runs whose `result.json` records a failure, with what it says.
    pub failed: Vec<(String, String)>,
    /// The settings, from the `config.toml` of a finished finetuning run and of its
    /// pretraining run.
    pub settings: Option<Settings>,
}

impl Results {
    /// The finished finetuning runs of `method` on `domain`'s `task`.
    pub(crate) fn runs(&self, domain: &str, task: &str, method: &str) -> &[Finetuned] {
        self.finetuned
            .get(&(domain.to_owned(), task.to_owned(), method.to_owned()))
            .map_or(&[], Vec::as_slice)
    }

    /// The final returns of `method` on `domain`'s `task`, in seed order.
    fn returns(&self, domain: &str, task: &str, method: &str) -> Vec<f64> {
        self.runs(domain, task, method)
            .iter()
            .map(|f| f.eval_return)
            .collect()
    }
}

/// Reads every run of the sweep: finetuning runs of each (domain, task, column, seed) and
/// pretraining runs of each (domain, pretraining column, seed) under `out/runs/`.
pub(crate) fn collect(target: &Target, domains: &[Domain], seeds: u64, out: &Path) -> Results {
    let runs = out.join("runs");
    let mut r = Results::default();
    for d in domains {
        for column in target.columns.iter().filter(|c| c.pretrains) {
            for seed in 0..seeds {
                let id = pre_id(&d.name, column.name, seed);
                let dir = runs.join(&id);
                if let Some(why) = crate::sweep::failure_in(&dir) {
                    r.failed.push((id, why));
                    continue;
                }
                match read_json(&dir) {
                    None => r.missing.push(id),
                    Some(Err(e)) => r.unreadable.push((id, format!("{e:#}"))),
                    Some(Ok(v)) => r
                        .pretrained
                        .entry((d.name.clone(), column.name.to_owned()))
                        .or_default()
                        .push(Pretrained {
                            seconds: v["seconds"].as_f64().unwrap_or(f64::NAN),
                            steps_per_second: v["steps_per_second"].as_f64().unwrap_or(f64::NAN),
                        }),
                }
            }
        }
    }
    for d in domains {
        for task in &d.tasks {
            for column in target.columns {
                for seed in 0..seeds {
                    let id = ft_id(&d.name, task, column.name, seed);
                    let dir = runs.join(&id);
                    if let Some(why) = crate::sweep::failure_in(&dir) {
                        r.failed.push((id, why));
                        continue;
                    }
                    let read = read_json(&dir).map(|v| v.and_then(|v| finetuned(&v, &dir, seed)));
                    match read {
                        None => r.missing.push(id),
                        Some(Err(e)) => r.unreadable.push((id, format!("{e:#}"))),
                        Some(Ok(f)) => {
                            if r.settings.is_none() && column.name == "midl" {
                                r.settings = Settings::read(
                                    &dir,
                                    &runs.join(pre_id(&d.name, column.name, seed)),
                                );
                            }
                            r.finetuned
                                .entry((d.name.clone(), task.clone(), column.name.to_owned()))
                                .or_default()
                                .push(f);
                        }
                    }
                }
            }
        }
    }
    r
}

/// `dir/result.json` parsed; `None` when there is none.
fn read_json(dir: &Path) -> Option<Result<Value>> {
    let path = dir.join("result.json");
    let text = match fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return None,
        Err(e) => return Some(Err(e).with_context(|| format!("reading {}", path.display()))),
    };
    Some(serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display())))
}

/// A finetuning run from its `result.json` (`v`) and `metrics.csv` in `dir`.
fn finetuned(v: &Value, dir: &Path, seed: u64) -> Result<Finetuned> {
    let eval_return = v["eval_return"]
        .as_f64()
        .context("result.json has no eval_return")?;
    let steps = v["steps"].as_f64().unwrap_or(f64::NAN);
    let path = dir.join("metrics.csv");
    let text = fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let mut curve = Vec::new();
    for line in text.lines().skip(1) {
        let cols: Vec<&str> = line.split(',').collect();
        let parse = |k: usize| -> Result<f64> {
            let cell = cols.get(k).copied().unwrap_or_default();
            cell.parse()
                .with_context(|| format!("{}: bad cell `{cell}` in `{line}`", path.display()))
        };
        curve.push((parse(0)?, parse(3)?));
    }
    let early: Vec<f64> = curve
        .iter()
        .filter(|(x, _)| *x <= steps / 2.0)
        .map(|p| p.1)
        .collect();
    Ok(Finetuned {
        seed,
        eval_return,
        early_return: (!early.is_empty()).then(|| early.iter().sum::<f64>() / early.len() as f64),
        curve,
        seconds: v["seconds"].as_f64().unwrap_or(f64::NAN),
        steps_per_second: v["steps_per_second"].as_f64().unwrap_or(f64::NAN),
    })
}

/// The settings the summary states, from the runs' own `config.toml` (every value written
/// out), so that they are what ran.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Settings {
    /// The finetuning run they are read from.
    pub from: String,
    pretrain: toml::Table,
    finetune: toml::Table,
}

impl Settings {
    fn read(finetune: &Path, pretrain: &Path) -> Option<Settings> {
        let table = |dir: &Path| -> Option<toml::Table> {
            toml::from_str(&fs::read_to_string(dir.join("config.toml")).ok()?).ok()
        };
        Some(Settings {
            from: finetune.file_name()?.to_string_lossy().into_owned(),
            pretrain: table(pretrain)?,
            finetune: table(finetune)?,
        })
    }

    /// The value at `key` (`told.latent_dim`) of `table`, as the summary shows it.
    fn get(table: &toml::Table, key: &str) -> String {
        let mut v: Option<&toml::Value> = None;
        for part in key.split('.') {
            v = match v {
                None => table.get(part),
                Some(t) => t.get(part),
            };
        }
        match v {
            Some(toml::Value::Integer(i)) => i.to_string(),
            Some(toml::Value::Float(f)) => f.to_string(),
            Some(toml::Value::String(s)) => s.clone(),
            Some(other) => other.to_string(),
            None => "?".to_owned(),
        }
    }

    /// The paragraph of the summary.
    fn text(&self, domains: &[Domain]) -> String {
        let p = |k: &str| Settings::get(&self.pretrain, k);
        let f = |k: &str| Settings::get(&self.finetune, k);
        let lengths = match self
            .finetune
            .get("env")
            .and_then(|e| e.get("episode_length"))
        {
            Some(len) => format!("episodes of {len} environment steps"),
            None => {
                let per: Vec<String> = domains
                    .iter()
                    .map(|d| {
                        let n = d.episode_length.map_or("?".into(), |n| n.to_string());
                        format!("{} {n}", d.name)
                    })
                    .collect();
                format!("episodes of the registry's length ({})", per.join(", "))
            }
        };
        format!(
            "The settings, as the runs' own `config.toml` give them (`{}` and its pretraining \
             run; `configs/` and `--scale` decide them): pretraining {} environment steps, the \
             first {} with uniformly random actions; finetuning {} environment steps, the first \
             {} with random actions, then {} backbone updates per agent step; the final \
             evaluation is the mean over {}; {lengths}. TD-MPC's TOLD: latent {}, \
             encoder {}, MLPs {}, {} members where the method has an ensemble; MPPI with {} \
             samples × {} iterations; batch {}. DDPG (the skill policies, and the whole agent \
             of the model-free methods): hidden {}, batch {}.",
            self.from,
            p("pretrain.steps"),
            p("pretrain.seed_steps"),
            f("finetune.steps"),
            f("finetune.seed_steps"),
            f("finetune.updates"),
            match f("finetune.eval_episodes").as_str() {
                "1" => "1 episode".to_owned(),
                n => format!("{n} episodes"),
            },
            f("told.latent_dim"),
            f("told.enc_dim"),
            f("told.mlp_dim"),
            p("ensemble.num_members"),
            f("planner.num_samples"),
            f("planner.iterations"),
            f("finetune.batch_size"),
            p("agent.hidden_dim"),
            p("pretrain.agent_batch_size"),
        )
    }
}

/// Writes the summary and the figures from the run folders of `manifest`.
pub(crate) fn aggregate(
    args: &Args,
    domains: &[Domain],
    manifest: &Manifest,
    timing: Option<&Timing>,
) -> Result<()> {
    let out = &manifest.out;
    let results = collect(args.target, domains, args.seeds, out);
    let summary = summary_md(args, domains, &results, timing);
    fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    write_atomic(&out.join("summary.md"), &summary)?;
    let mut written = vec![out.join("summary.md")];
    for (name, draw) in [
        ("returns", figure::draw_returns as figure::Draw),
        ("curves", figure::draw_curves),
    ] {
        // Drawn under a temporary name (plotters picks the format by the extension), then
        // renamed.
        let tmp = out.join(format!(".{name}.tmp.png"));
        draw(
            &tmp,
            args.target,
            domains,
            &results,
            args.scale.finetune_steps as f64,
        )?;
        let png = out.join(format!("{name}.png"));
        fs::rename(&tmp, &png).with_context(|| format!("renaming {}", tmp.display()))?;
        written.push(png);
    }
    let names: Vec<String> = written.iter().map(|p| p.display().to_string()).collect();
    eprintln!("wrote {}", names.join(", "));
    Ok(())
}

/// A table cell: mean ± standard error over the `seeds` runs, rounded to whole returns; the
/// runs that left no result are marked (all of them: `–`).
pub(crate) fn cell(v: &[f64], seeds: u64) -> String {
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

/// A published cell: `mean ± se`, or the mean alone where the paper printed no error.
fn published_cell(c: Option<(f64, Option<f64>)>) -> String {
    match c {
        Some((m, Some(se))) => format!("{m:.0} ± {se:.0}"),
        Some((m, None)) => format!("{m:.0}"),
        None => "–".to_owned(),
    }
}

/// The column whose mean is above every other's (a tie counts for none), over the columns
/// with runs.
fn best_mean(values: &[Vec<f64>]) -> Option<usize> {
    let means: Vec<Option<f64>> = values
        .iter()
        .map(|v| (!v.is_empty()).then(|| mean_se(v).0))
        .collect();
    (0..values.len()).find(|&a| {
        means[a].is_some_and(|ma| {
            (0..values.len()).all(|b| b == a || means[b].is_none_or(|mb| ma > mb))
        })
    })
}

/// Per-seed sums over `tasks` of `domain`s (so that a total's standard error is over seeds
/// too); a seed with a run missing on some task is left out.
fn seed_totals(results: &Results, tasks: &[(&str, &str)], method: &str, seeds: u64) -> Vec<f64> {
    (0..seeds)
        .filter_map(|seed| {
            tasks
                .iter()
                .map(|(d, t)| {
                    results
                        .runs(d, t, method)
                        .iter()
                        .find(|f| f.seed == seed)
                        .map(|f| f.eval_return)
                })
                .sum::<Option<f64>>()
        })
        .collect()
}

/// A **total** row of the published table over `tasks`.
fn published_total(md: &mut String, p: &Published, name: &str, tasks: &[(&str, &str)]) {
    let _ = write!(md, "| **{name}** | **total** |");
    for m in p.methods {
        let _ = write!(md, " **{}** |", published_sum(p, tasks, m));
    }
    md.push('\n');
}

/// The sum of `method`'s published means over `tasks` (`–` where one is missing).
fn published_sum(p: &Published, tasks: &[(&str, &str)], method: &str) -> String {
    let sum: Option<f64> = tasks
        .iter()
        .map(|(d, t)| p.cell(d, t, method).map(|c| c.0))
        .sum();
    sum.map_or("–".into(), |x| format!("{x:.0}"))
}

/// The (domain, task) pairs of `d`.
fn tasks_of(d: &Domain) -> Vec<(&str, &str)> {
    d.tasks
        .iter()
        .map(|t| (d.name.as_str(), t.as_str()))
        .collect()
}

/// Every (domain, task) of `domains`, in the table's order.
fn all_tasks(domains: &[Domain]) -> Vec<(&str, &str)> {
    domains
        .iter()
        .flat_map(|d| d.tasks.iter().map(|t| (d.name.as_str(), t.as_str())))
        .collect()
}

/// The summary (see the module docs of [`super`]).
pub(crate) fn summary_md(
    args: &Args,
    domains: &[Domain],
    results: &Results,
    timing: Option<&Timing>,
) -> String {
    let t = args.target;
    let s = args.scale;
    let n = args.seeds;
    let mut md = String::new();
    let _ = writeln!(md, "# {} (`--scale {}`)\n", t.title, s.name);
    let _ = writeln!(
        md,
        "Generated by `cargo xtask reproduce {} {}`: `--scale {}` {} {} pretraining and {} \
         finetuning environment steps per run, {}. Each cell is the return of the \
         final evaluation (the mean over its episodes, acted without exploration noise, \
         per-step rewards in [0, 1]), mean ± standard error over seeds. {}\n",
        t.name,
        target_flags(args).join(" "),
        s.name,
        s.about,
        s.pretrain_steps,
        s.finetune_steps,
        if n == 1 {
            "seed 0".to_owned()
        } else {
            format!("seeds 0 to {}", n - 1)
        },
        t.about
    );
    if let Some(settings) = &results.settings {
        let _ = writeln!(md, "{}\n", settings.text(domains));
    }
    let expected = (domains.len() * t.columns.iter().filter(|c| c.pretrains).count()
        + all_tasks(domains).len() * t.columns.len()) as u64
        * n;
    let lacking = results.missing.len() + results.unreadable.len() + results.failed.len();
    if lacking > 0 {
        let _ = writeln!(
            md,
            "**{lacking} of the {expected} runs left no result** (the cells say over how many \
             runs they are, `–` for none, and a domain's total leaves out the seeds with a task \
             missing): {}.\n",
            results
                .missing
                .iter()
                .chain(results.unreadable.iter().map(|u| &u.0))
                .chain(results.failed.iter().map(|u| &u.0))
                .map(String::as_str)
                .collect::<Vec<_>>()
                .join(", ")
        );
        for (id, why) in &results.unreadable {
            let _ = writeln!(md, "- `{id}`: its result could not be read: {why}");
        }
        for (id, why) in &results.failed {
            let _ = writeln!(md, "- `{id}`: it {why}");
        }
        if !results.unreadable.is_empty() || !results.failed.is_empty() {
            md.push('\n');
        }
    }
    returns_table(&mut md, args, domains, results);
    if let Some(p) = t.published {
        let _ = writeln!(md, "## The paper's numbers\n");
        let _ = writeln!(
            md,
            "From {}, for the domains above, in the same layout.{}\n",
            p.source,
            if p.note.is_empty() {
                String::new()
            } else {
                format!(" {}", p.note)
            }
        );
        let _ = write!(md, "| Domain | Task |");
        for m in p.methods {
            let label = t.column(m).map_or(*m, |c| c.label);
            let _ = write!(md, " {label} |");
        }
        let _ = writeln!(md, "\n|---|---|{}", "---|".repeat(p.methods.len()));
        for d in domains {
            for task in &d.tasks {
                let _ = write!(md, "| {} | {task} |", d.name);
                for m in p.methods {
                    let _ = write!(md, " {} |", published_cell(p.cell(&d.name, task, m)));
                }
                md.push('\n');
            }
            published_total(&mut md, p, &d.name, &tasks_of(d));
        }
        if domains.len() > 1 {
            published_total(&mut md, p, "all", &all_tasks(domains));
        }
        md.push('\n');
    }
    if !t.experts.is_empty() {
        expert_table(&mut md, args, domains, results);
    }
    if let Some(normaliser) = t.normaliser {
        iqm_table(&mut md, args, domains, results, normaliser);
    }
    early_table(&mut md, args, domains, results);
    times(&mut md, args, domains, results, timing);
    let _ = writeln!(md, "## The figures\n");
    let _ = writeln!(
        md,
        "`returns.png`: one panel per task, in the table's order, left to right; a bar per \
         method in the legend's order with the mean final return over seeds and a whisker of \
         ± one standard error{}; a method without runs on a task has no bar.\n",
        if t.published.is_some() {
            ", and a black dash at the paper's mean"
        } else {
            ""
        }
    );
    let _ = writeln!(
        md,
        "`curves.png`: one panel per task; each line is the training-episode return against \
         environment steps while finetuning, mean over seeds, one colour per method as its \
         legend says. Training episodes act with exploration noise, so they sit below the \
         evaluation returns."
    );
    md
}

/// The main table: final returns per task and method, domain totals, and the paper's MIDL
/// beside the runs'.
fn returns_table(md: &mut String, args: &Args, domains: &[Domain], results: &Results) {
    let t = args.target;
    let n = args.seeds;
    let paper_midl = t
        .published
        .filter(|p| p.methods.contains(&"midl"))
        .map(|p| (p, "midl"));
    let _ = writeln!(md, "## Final evaluation return\n");
    let _ = writeln!(
        md,
        "The paper's layout: a row per task, then each domain's total (the sum over its tasks \
         per seed, so that its standard error is over seeds too), a column per method{}.\n",
        if paper_midl.is_some() {
            ", and last the paper's MIDL"
        } else {
            ""
        }
    );
    let _ = write!(md, "| Domain | Task |");
    for c in t.columns {
        let _ = write!(md, " {} |", c.label);
    }
    if paper_midl.is_some() {
        md.push_str(" MIDL, paper |");
    }
    let width = t.columns.len() + usize::from(paper_midl.is_some());
    let _ = writeln!(md, "\n|---|---|{}", "---|".repeat(width));
    let mut wins = vec![0usize; t.columns.len()];
    let mut tasks = 0;
    for d in domains {
        for task in &d.tasks {
            let values: Vec<Vec<f64>> = t
                .columns
                .iter()
                .map(|c| results.returns(&d.name, task, c.name))
                .collect();
            if let Some(best) = best_mean(&values) {
                wins[best] += 1;
            }
            tasks += 1;
            let _ = write!(md, "| {} | {task} |", d.name);
            for v in &values {
                let _ = write!(md, " {} |", cell(v, n));
            }
            if let Some((p, m)) = paper_midl {
                let _ = write!(md, " {} |", published_cell(p.cell(&d.name, task, m)));
            }
            md.push('\n');
        }
        total_row(md, args, results, &tasks_of(d), &d.name, paper_midl);
    }
    if domains.len() > 1 {
        total_row(md, args, results, &all_tasks(domains), "all", paper_midl);
    }
    let counts: Vec<String> = t
        .columns
        .iter()
        .zip(&wins)
        .map(|(c, w)| format!("{} {w}", c.label))
        .collect();
    let _ = writeln!(
        md,
        "\nHighest mean per task (ties count for none), of {tasks}: {}.\n",
        counts.join(", ")
    );
}

/// A **total** row over `tasks`.
fn total_row(
    md: &mut String,
    args: &Args,
    results: &Results,
    tasks: &[(&str, &str)],
    name: &str,
    paper_midl: Option<(&Published, &str)>,
) {
    let _ = write!(md, "| **{name}** | **total** |");
    for c in args.target.columns {
        let totals = seed_totals(results, tasks, c.name, args.seeds);
        let _ = write!(md, " **{}** |", cell(&totals, args.seeds));
    }
    if let Some((p, m)) = paper_midl {
        let _ = write!(md, " **{}** |", published_sum(p, tasks, m));
    }
    md.push('\n');
}

/// The mean over `tasks` of `score(domain, task)`, with how many tasks had one.
fn mean_over<'a>(
    tasks: &[(&'a str, &'a str)],
    score: impl Fn(&'a str, &'a str) -> Option<f64>,
) -> Option<(f64, usize)> {
    let v: Vec<f64> = tasks.iter().filter_map(|&(d, t)| score(d, t)).collect();
    (!v.is_empty()).then(|| (v.iter().sum::<f64>() / v.len() as f64, v.len()))
}

/// URLB's expert-normalised scores per domain and over every task, of the runs and of the
/// paper's table.
fn expert_table(md: &mut String, args: &Args, domains: &[Domain], results: &Results) {
    let t = args.target;
    let expert = |d: &str, task: &str| {
        t.experts
            .iter()
            .find(|e| e.domain == d && e.task == task)
            .map(|e| e.score)
    };
    let _ = writeln!(md, "## Expert-normalised scores\n");
    let _ = writeln!(
        md,
        "Each task's mean final return over seeds divided by URLB's expert score for the task \
         (rll-research/url_benchmark#1: walker stand 984, walk 971, run 796, flip 799; \
         quadruped walk 866, run 888, stand 920, jump 888; jaco reach top left 191, top right \
         223, bottom left 193, bottom right 203), then averaged over the tasks of each domain \
         and over all tasks, as URLB normalises its scores. The last column is the same mean \
         of the paper's table. A mean over fewer tasks than there are (a task without runs) \
         says over how many.\n"
    );
    let _ = write!(md, "| Method |");
    for d in domains {
        let _ = write!(md, " {} |", d.name);
    }
    let with_paper = t.published.is_some();
    md.push_str(" all tasks |");
    if with_paper {
        md.push_str(" paper, all tasks |");
    }
    let width = domains.len() + 1 + usize::from(with_paper);
    let _ = writeln!(md, "\n|---|{}", "---|".repeat(width));
    let every = all_tasks(domains);
    let shown = |m: Option<(f64, usize)>, of: usize| match m {
        None => "–".to_owned(),
        Some((x, k)) if k < of => format!("{x:.3} ({k} of {of} tasks)"),
        Some((x, _)) => format!("{x:.3}"),
    };
    for c in t.columns {
        let ours = |d: &str, task: &str| {
            let v = results.returns(d, task, c.name);
            if v.is_empty() {
                return None;
            }
            Some(mean_se(&v).0 / expert(d, task)?)
        };
        let _ = write!(md, "| {} |", c.label);
        for d in domains {
            let these = tasks_of(d);
            let _ = write!(md, " {} |", shown(mean_over(&these, ours), these.len()));
        }
        let _ = write!(md, " {} |", shown(mean_over(&every, ours), every.len()));
        if let Some(p) = t.published {
            let theirs = |d: &str, task: &str| Some(p.cell(d, task, c.name)?.0 / expert(d, task)?);
            let _ = write!(md, " {} |", shown(mean_over(&every, theirs), every.len()));
        }
        md.push('\n');
    }
    md.push('\n');
}

/// The interquartile mean of every run's return normalised by `normaliser`'s mean return on
/// its task, with its stratified-bootstrap interval.
fn iqm_table(
    md: &mut String,
    args: &Args,
    domains: &[Domain],
    results: &Results,
    normaliser: &str,
) {
    let t = args.target;
    let label = t.column(normaliser).map_or(normaliser, |c| c.label);
    let every = all_tasks(domains);
    let scale: Vec<Option<f64>> = every
        .iter()
        .map(|&(d, task)| {
            let v = results.returns(d, task, normaliser);
            let m = (!v.is_empty()).then(|| mean_se(&v).0)?;
            (m > 0.0).then_some(m)
        })
        .collect();
    let left_out: Vec<String> = every
        .iter()
        .zip(&scale)
        .filter(|(_, s)| s.is_none())
        .map(|((d, task), _)| format!("{d} {task}"))
        .collect();
    let _ = writeln!(md, "## Interquartile mean normalised over {label}\n");
    let _ = writeln!(
        md,
        "Every run's final return divided by {label}'s mean final return on the same task \
         (the normalisation of the paper's Figure 5), then the interquartile mean over all \
         runs of all tasks (the mean of the middle 50%, scipy's `trim_mean(x, 0.25)`) with a \
         95% percentile interval over {RESAMPLES} stratified bootstrap resamples (each \
         resample draws every task's runs with replacement from that task's runs), as \
         Agarwal et al. (2021) recommend and their `rliable` computes. With one seed per task \
         the interval collapses onto the point.{}\n",
        if left_out.is_empty() {
            String::new()
        } else {
            format!(
                " Left out, since {label} has no run with a positive mean there: {}.",
                left_out.join(", ")
            )
        }
    );
    let _ = writeln!(
        md,
        "| Method | IQM | 95% interval | runs |\n|---|---|---|---|"
    );
    // One generator for the whole table, seeded by nothing but the table, so that the
    // summary is the same whenever it is written from the same runs.
    let mut rng = SplitMix64::new(0);
    for c in t.columns {
        let per_task: Vec<Vec<f64>> = every
            .iter()
            .zip(&scale)
            .map(|(&(d, task), s)| match s {
                Some(s) => results
                    .returns(d, task, c.name)
                    .iter()
                    .map(|r| r / s)
                    .collect(),
                None => Vec::new(),
            })
            .collect();
        let runs: usize = per_task.iter().map(Vec::len).sum();
        match iqm_interval(&per_task, RESAMPLES, &mut rng) {
            Some((point, lo, hi)) => {
                let _ = writeln!(
                    md,
                    "| {} | {point:.3} | [{lo:.3}, {hi:.3}] | {runs} |",
                    c.label
                );
            }
            None => {
                let _ = writeln!(md, "| {} | – | – | 0 |", c.label);
            }
        }
    }
    md.push('\n');
}

/// Early finetuning: the mean training-episode return in the first half of the budget.
fn early_table(md: &mut String, args: &Args, domains: &[Domain], results: &Results) {
    let t = args.target;
    let _ = writeln!(md, "## Early finetuning\n");
    let _ = writeln!(
        md,
        "The same runs: mean training-episode return (with exploration noise) over the \
         episodes that end within the first {} environment steps, mean ± standard error over \
         seeds. This is where a pretrained model can help most at equal finetuning budget.\n",
        args.scale.finetune_steps / 2
    );
    let _ = write!(md, "| Domain | Task |");
    for c in t.columns {
        let _ = write!(md, " {} |", c.label);
    }
    let _ = writeln!(md, "\n|---|---|{}", "---|".repeat(t.columns.len()));
    for d in domains {
        for task in &d.tasks {
            let _ = write!(md, "| {} | {task} |", d.name);
            for c in t.columns {
                let v: Vec<f64> = results
                    .runs(&d.name, task, c.name)
                    .iter()
                    .filter_map(|f| f.early_return)
                    .collect();
                let _ = write!(md, " {} |", cell(&v, args.seeds));
            }
            md.push('\n');
        }
    }
    md.push('\n');
}

/// Throughput per method and phase, and the wall time of the sweep.
fn times(
    md: &mut String,
    args: &Args,
    domains: &[Domain],
    results: &Results,
    timing: Option<&Timing>,
) {
    let t = args.target;
    let _ = writeln!(md, "## Throughput and wall time\n");
    let _ = writeln!(
        md,
        "Environment steps per second of each phase (`steps_per_second` of the runs' \
         `result.json`, setup included) and seconds per run, mean over the runs of every \
         domain; one thread per run.\n"
    );
    let _ = write!(md, "| Method |");
    for d in domains {
        let _ = write!(
            md,
            " {} pretraining steps/s | {} finetuning steps/s |",
            d.name, d.name
        );
    }
    let _ = writeln!(md, " s per pretraining run | s per finetuning run |");
    let _ = writeln!(md, "|---|{}---|---|", "---|---|".repeat(domains.len()));
    let mean = |v: &[f64], digits: usize| {
        let v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            "–".to_owned()
        } else {
            format!("{:.*}", digits, v.iter().sum::<f64>() / v.len() as f64)
        }
    };
    for c in t.columns {
        let _ = write!(md, "| {} |", c.label);
        let mut pre_s = Vec::new();
        let mut ft_s = Vec::new();
        for d in domains {
            let pre = results
                .pretrained
                .get(&(d.name.clone(), c.name.to_owned()))
                .map_or(&[][..], Vec::as_slice);
            let ft: Vec<&Finetuned> = d
                .tasks
                .iter()
                .flat_map(|task| results.runs(&d.name, task, c.name))
                .collect();
            pre_s.extend(pre.iter().map(|p| p.seconds));
            ft_s.extend(ft.iter().map(|f| f.seconds));
            let pre_sps: Vec<f64> = pre.iter().map(|p| p.steps_per_second).collect();
            let ft_sps: Vec<f64> = ft.iter().map(|f| f.steps_per_second).collect();
            let pre_cell = if c.pretrains {
                mean(&pre_sps, 0)
            } else {
                "(none)".to_owned()
            };
            let _ = write!(md, " {pre_cell} | {} |", mean(&ft_sps, 0));
        }
        let pre_cell = if c.pretrains {
            mean(&pre_s, 1)
        } else {
            "(none)".to_owned()
        };
        let _ = writeln!(md, " {pre_cell} | {} |", mean(&ft_s, 1));
    }
    md.push('\n');
    match timing {
        Some(tm) => {
            let phases: Vec<String> = tm
                .phase_seconds
                .iter()
                .map(|(phase, s)| format!("the last {phase} run ended after {s:.0} s"))
                .collect();
            let _ = writeln!(
                md,
                "Wall time: {:.0} s in all for the {} runs that ran in one invocation ({}), {} \
                 processes at a time on a machine with {} cores{}; the release build before them \
                 not included.\n",
                tm.wall_seconds,
                tm.ran,
                phases.join(", "),
                tm.jobs,
                std::thread::available_parallelism().map_or(1, |n| n.get()),
                tm.load_average
                    .as_ref()
                    .map(|l| format!(" (load average {l} at the start: other work shares them)"))
                    .unwrap_or_default()
            );
        }
        None => {
            let _ = writeln!(
                md,
                "No wall time of the whole sweep: its runs did not run here in one invocation \
                 (they ran on Slurm, or the folders come from elsewhere).\n"
            );
        }
    }
}

/// Checks the shape of a summary's main table (a test helper, also used by the smoke test):
/// every task has a row with a cell per column.
#[cfg(test)]
pub(crate) fn table_rows(md: &str) -> Vec<Vec<String>> {
    md.lines()
        .skip_while(|l| !l.starts_with("## Final evaluation return"))
        .skip(1)
        .skip_while(|l| !l.starts_with('|'))
        .take_while(|l| l.starts_with('|'))
        .skip(2)
        .map(|l| {
            l.trim_matches('|')
                .split('|')
                .map(|c| c.trim().to_owned())
                .collect()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::super::parse_args;
    use super::*;

    fn scratch(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("xtask-suite-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// A finished run folder with `result.json` (and for finetuning `metrics.csv`).
    fn fake(out: &Path, id: &str, eval_return: Option<f64>) {
        let dir = out.join("runs").join(id);
        fs::create_dir_all(&dir).unwrap();
        let mut v = serde_json::json!({
            "phase": if eval_return.is_some() { "finetune" } else { "pretrain" },
            "steps": 1000,
            "seconds": 2.0,
            "steps_per_second": 500.0,
        });
        if let Some(r) = eval_return {
            v["eval_return"] = r.into();
            fs::write(
                dir.join("metrics.csv"),
                "step,episode,skill,episode_return,intrinsic_return\n200,1,,10,\n400,2,,20,\n\
                 1000,3,,30,\n",
            )
            .unwrap();
        }
        fs::write(dir.join("result.json"), v.to_string()).unwrap();
    }

    #[test]
    fn fake_runs_make_the_table_with_missing_and_unreadable_cells_marked() {
        let out = scratch("aggregate");
        let a = parse_args(&[
            "humanoid".into(),
            "--scale".into(),
            "smoke".into(),
            "--seeds".into(),
            "2".into(),
        ])
        .unwrap();
        let domains = [Domain {
            name: "humanoid".into(),
            tasks: vec!["stand".into(), "walk".into(), "run".into()],
            episode_length: Some(1000),
        }];
        for method in ["disagreement", "ump", "euclid", "midl"] {
            for seed in 0..2 {
                fake(&out, &pre_id("humanoid", method, seed), None);
                for (k, task) in ["stand", "walk", "run"].iter().enumerate() {
                    // EUCLID's seed 1 on run never finished.
                    if method == "euclid" && seed == 1 && *task == "run" {
                        continue;
                    }
                    let r = 100.0 * (k + 1) as f64 + 10.0 * seed as f64;
                    fake(&out, &ft_id("humanoid", task, method, seed), Some(r));
                }
            }
        }
        // MIDL's seed 0 on walk left a broken result.
        let broken = out.join("runs").join(ft_id("humanoid", "walk", "midl", 0));
        fs::write(broken.join("result.json"), "{ not json").unwrap();

        // Disagreement's pretraining seed 1 failed part-way (its finetuning runs are faked
        // here all the same).
        let failed = out.join("runs").join(pre_id("humanoid", "disagreement", 1));
        fs::write(
            failed.join("result.json"),
            r#"{"status": "failed", "step": 700, "error": "the TOLD model loss (NaN) is not finite", "likely_keys": ["told.lr"]}"#,
        )
        .unwrap();

        let r = collect(a.target, &domains, 2, &out);
        assert_eq!(r.missing, ["ft-humanoid-run-euclid-s1"]);
        assert_eq!(r.failed.len(), 1);
        assert_eq!(r.unreadable.len(), 1);
        assert_eq!(r.unreadable[0].0, "ft-humanoid-walk-midl-s0");
        let f = &r.runs("humanoid", "stand", "ump")[1];
        assert_eq!(
            (f.seed, f.eval_return, f.early_return),
            (1, 110.0, Some(15.0))
        );
        assert_eq!(f.curve, [(200.0, 10.0), (400.0, 20.0), (1000.0, 30.0)]);

        let md = summary_md(&a, &domains, &r, None);
        let rows = table_rows(&md);
        assert_eq!(
            rows[0],
            ["humanoid", "stand", "105 ± 5", "105 ± 5", "105 ± 5", "105 ± 5", "338 ± 3"]
        );
        assert_eq!(rows[1][5], "210 ± 0 (1 of 2 runs)", "{md}");
        assert_eq!(rows[2][4], "300 ± 0 (1 of 2 runs)");
        assert_eq!(rows[2][6], "101 ± 11");
        // The total leaves out EUCLID's seed 1 (its run is missing) and MIDL's seed 0.
        assert_eq!(rows[3][..3], ["**humanoid**", "**total**", "**615 ± 15**"]);
        assert_eq!(rows[3][4], "**600 ± 0 (1 of 2 runs)**");
        assert_eq!(rows[3][6], "**794**");
        assert_eq!(rows.len(), 4, "{md}");
        assert!(md.contains("**3 of the 32 runs left no result**"), "{md}");
        assert!(
            md.contains(
                "ft-humanoid-run-euclid-s1, ft-humanoid-walk-midl-s0, pre-humanoid-disagreement-s1"
            ),
            "{md}"
        );
        assert!(
            md.contains("`pre-humanoid-disagreement-s1`: it failed at step 700: the TOLD model loss (NaN) is not finite (likely keys: told.lr)"),
            "{md}"
        );
        assert!(md.contains("`ft-humanoid-walk-midl-s0`: its result could not be read"));
        assert!(md.contains("## Interquartile mean normalised over UMP"));
        // UMP normalised over itself: every run's score is its return over UMP's task mean.
        assert!(md.contains("| UMP | 1.000 |"), "{md}");
        assert!(md.contains("| Disagreement | 500 | 500 |"), "{md}");
        assert!(md.contains("No wall time of the whole sweep"));
        // The figures draw from the same results, missing cells and all.
        figure::draw_returns(&out.join("r.png"), a.target, &domains, &r, 1000.0).unwrap();
        figure::draw_curves(&out.join("c.png"), a.target, &domains, &r, 1000.0).unwrap();
        for png in ["r.png", "c.png"] {
            assert_eq!(&fs::read(out.join(png)).unwrap()[1..4], b"PNG");
        }
        fs::remove_dir_all(out).unwrap();
    }

    #[test]
    fn expert_normalised_means_of_the_paper_table_are_urlbs() {
        let a = parse_args(&["urlb".into(), "--scale".into(), "paper".into()]).unwrap();
        let domains = super::super::tests::urlb_domains();
        let md = summary_md(&a, &domains, &Results::default(), None);
        // Every cell of the runs is missing; the paper's means are the published table's
        // normalised by URLB's experts (DIAYN 0.423, MIDL 1.044, Oracle 1.067).
        for (label, paper) in [
            ("DIAYN", "0.423"),
            ("CIC", "0.762"),
            ("MIDL", "1.044"),
            ("Oracle", "1.067"),
        ] {
            let line = format!("| {label} | – | – | – | – | {paper} |");
            assert!(md.contains(&line), "{line}\n{md}");
        }
        let rows = table_rows(&md);
        assert_eq!(rows.len(), 12 + 3 + 1);
        assert_eq!(rows[0][2], "–");
        assert_eq!(rows[0][10], "986 ± 2", "walker stand, the paper's MIDL");
        assert_eq!(rows[15][10], "**8124**", "all tasks, the paper's MIDL");
    }

    #[test]
    fn the_best_mean_needs_to_beat_every_other_column() {
        assert_eq!(best_mean(&[vec![1.0], vec![3.0], vec![2.0]]), Some(1));
        assert_eq!(best_mean(&[vec![3.0], vec![3.0]]), None);
        assert_eq!(best_mean(&[vec![], vec![1.0]]), Some(1));
        assert_eq!(best_mean(&[vec![], vec![]]), None);
    }

    #[test]
    fn a_cell_says_over_how_many_runs_it_is() {
        assert_eq!(cell(&[1.0, 3.0], 2), "2 ± 1");
        assert_eq!(cell(&[1.0, 3.0], 3), "2 ± 1 (2 of 3 runs)");
        assert_eq!(cell(&[], 3), "–");
        assert_eq!(published_cell(Some((975.0, None))), "975");
        assert_eq!(published_cell(Some((953.0, Some(20.0)))), "953 ± 20");
    }
}
