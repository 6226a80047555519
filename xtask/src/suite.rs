//! `cargo xtask reproduce native|urlb|humanoid`: reward-free pretraining and finetuning on every
//! domain of one suite of midl's environment registry, in the layout of the paper's Table 3.
//!
//! A target is one row of [`TARGETS`]: the registry's suite, the config file, the methods of
//! the table (its columns, each with the `--set`s it runs with), the budgets (`--scale`), and
//! the paper's published numbers to print beside the runs' where there are any. Everything
//! else is written once for every row:
//!
//! - the domains are the registry's rows of the suite (`midl envs list --json`, kept in
//!   `runs/domains.json`), each with its benchmark tasks, optionally narrowed by `--domains`;
//! - the [`manifest`] holds two phases, run by the sweep machinery ([`crate::sweep`]: here
//!   `--jobs` processes at a time, a finetuning run as soon as its pretraining run finished,
//!   or on Slurm): one `midl pretrain CONFIG` (reward-free) per domain, pretraining method and
//!   seed, into `runs/pre-<domain>-<method>-s<seed>`; then one `midl finetune CONFIG --from`
//!   its pretraining folder per task of the domain, and the Oracle's `midl finetune` without
//!   `--from` (TD-MPC from scratch) with the same budget, into
//!   `runs/ft-<domain>-<task>-<method>-s<seed>`;
//! - the aggregation ([`summary`]) reads every `result.json` and `metrics.csv` (marking the
//!   runs that left none, or an unreadable one) and writes `summary.md` (each task's final
//!   evaluation return, mean ± standard error over seeds, each domain's total, the published
//!   numbers, the normalised scores, the throughput and the wall time), `returns.png` (the
//!   final returns per task) and `curves.png` (training-episode returns while finetuning).

use std::fs;
use std::path::Path;
use std::process::{Command, Stdio};

use anyhow::{bail, ensure, Context, Result};
use serde_json::Value;

use crate::reproduce::build_midl;
use crate::sweep::{self, Manifest, Phase, Run};
use crate::{repo_root, write_atomic};

mod figure;
mod paper;
mod stats;
mod summary;
mod targets;

pub(crate) use targets::TARGETS;

/// A reproduce target over one suite of the environment registry.
#[derive(Debug, PartialEq)]
pub(crate) struct Target {
    /// The name after `reproduce`, and the results folder `results/<name>`.
    pub name: &'static str,
    /// The domains it runs unless `--domains` says otherwise; empty for all of the suite's.
    pub default_domains: &'static [&'static str],
    /// The registry's suite whose domains it runs (`midl envs list`'s `suite` column).
    pub suite: &'static str,
    /// The summary's heading.
    pub title: &'static str,
    /// The config file every run reads, relative to the repository root.
    pub config: &'static str,
    /// Cargo features of midl-cli the runs need (`mujoco` for the DeepMind Control domains).
    pub features: &'static [&'static str],
    /// The methods, in the table's column order.
    pub columns: &'static [Column],
    /// The budgets `--scale` picks from; [`Target::default_scale`] names the default.
    pub scales: &'static [Scale],
    pub default_scale: &'static str,
    /// The paper's table of the same experiment, if it has one.
    pub published: Option<&'static paper::Published>,
    /// Expert scores per (domain, task) for the expert-normalised means; empty for none.
    pub experts: &'static [paper::Expert],
    /// The method whose mean return per task the interquartile means are normalised by
    /// (the paper's Figure 5), if any.
    pub normaliser: Option<&'static str>,
    /// What the runs are, for the summary (sentences).
    pub about: &'static str,
}

/// A method of a target's table.
#[derive(Debug, PartialEq)]
pub(crate) struct Column {
    /// Its name in the run ids, the results and the figures' colours: the method's name, or
    /// an ablation's (`midl-beta0`).
    pub name: &'static str,
    /// The method's name in midl (`method = ...`).
    pub method: &'static str,
    /// Its name in the table's header and the figures' legends.
    pub label: &'static str,
    /// Whether it pretrains: the Oracle does not, and finetunes from scratch.
    pub pretrains: bool,
    /// `--set`s of its own, after `method=...` (`backbone=none` for URLB's model-free
    /// agents); a finetuning run from a pretraining folder takes them from there.
    pub sets: &'static [&'static str],
}

/// A budget of a target.
#[derive(Debug, PartialEq)]
pub(crate) struct Scale {
    pub name: &'static str,
    /// What it is for, in the help and the summary (a sentence).
    pub about: &'static str,
    /// Seeds `0..seeds` unless `--seeds` says otherwise.
    pub seeds: u64,
    /// Environment steps of each pretraining run, as the config with [`Scale::sets`] resolves
    /// them (checked by a test).
    pub pretrain_steps: usize,
    /// Environment steps of each finetuning run, likewise.
    pub finetune_steps: usize,
    /// `--set`s of every run, before the run's own.
    pub sets: &'static [&'static str],
}

impl Target {
    /// The scale named `name`.
    fn scale(&self, name: &str) -> Result<&Scale> {
        let names: Vec<&str> = self.scales.iter().map(|s| s.name).collect();
        self.scales
            .iter()
            .find(|s| s.name == name)
            .with_context(|| format!("unknown scale `{name}` (known: {})", names.join(", ")))
    }

    /// The column named `name`.
    fn column(&self, name: &str) -> Option<&Column> {
        self.columns.iter().find(|c| c.name == name)
    }

    /// Its entry of `cargo xtask help`.
    pub(crate) fn help(&self) -> String {
        let scales: Vec<&str> = self.scales.iter().map(|s| s.name).collect();
        let methods: Vec<&str> = self
            .columns
            .iter()
            .filter(|c| c.pretrains)
            .map(|c| c.label)
            .collect();
        let mut s = format!(
            "  reproduce {} [--scale {}] [--seeds N] [--domains D,...]\n",
            self.name,
            scales.join("|")
        );
        let scratch: Vec<&str> = self
            .columns
            .iter()
            .filter(|c| !c.pretrains)
            .map(|c| c.label)
            .collect();
        let what = format!(
            "Pretrains {} without rewards on every domain of suite `{}` ({}) and finetunes \
             each on every task{}; writes results/{}/summary.md, returns.png and curves.png.",
            methods.join(", "),
            self.suite,
            self.config,
            if scratch.is_empty() {
                String::new()
            } else {
                format!(" (the {} from scratch)", scratch.join(" and the "))
            },
            self.name
        );
        s.push_str(&wrap(&what, 6));
        for scale in self.scales {
            let default = if scale.name == self.default_scale {
                " (default)"
            } else {
                ""
            };
            let line = format!(
                "--scale {}{default}: {} {} seed{}, {} pretraining and {} finetuning steps.",
                scale.name,
                scale.about,
                scale.seeds,
                if scale.seeds == 1 { "" } else { "s" },
                crate::plot::steps_label(scale.pretrain_steps as f64),
                crate::plot::steps_label(scale.finetune_steps as f64),
            );
            s.push_str(&wrap(&line, 8));
        }
        s.push_str(&wrap(
            "--domains D,...: only these of the suite's domains (comma-separated).",
            8,
        ));
        s
    }
}

/// `text` wrapped at 96 columns, every line indented by `indent` spaces.
fn wrap(text: &str, indent: usize) -> String {
    let mut out = String::new();
    let mut line = String::new();
    for word in text.split_whitespace() {
        if !line.is_empty() && indent + line.len() + 1 + word.len() > 96 {
            out.push_str(&" ".repeat(indent));
            out.push_str(&line);
            out.push('\n');
            line.clear();
        }
        if !line.is_empty() {
            line.push(' ');
        }
        line.push_str(word);
    }
    if !line.is_empty() {
        out.push_str(&" ".repeat(indent));
        out.push_str(&line);
        out.push('\n');
    }
    out
}

/// The target named `name`, if there is one.
pub(crate) fn find(name: &str) -> Option<&'static Target> {
    TARGETS.iter().find(|t| t.name == name)
}

/// The help of every target, for `cargo xtask help`.
pub(crate) fn help() -> String {
    TARGETS.iter().map(Target::help).collect()
}

/// A domain of the sweep and the tasks its benchmark reports, as the registry lists them.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Domain {
    pub name: String,
    pub tasks: Vec<String>,
    /// Environment steps per episode unless the config says otherwise.
    pub episode_length: Option<u64>,
}

/// The domains of `suite` in midl's environment registry with their benchmark tasks, in the
/// registry's order, from the JSON of `midl envs list --json`.
fn suite_domains(json: &str, suite: &str) -> Result<Vec<Domain>> {
    let v: Value = serde_json::from_str(json).context("parsing `midl envs list --json`")?;
    let rows = v["domains"]
        .as_array()
        .context("`midl envs list --json` has no `domains` list")?;
    let mut domains = Vec::new();
    for row in rows.iter().filter(|r| r["suite"] == suite) {
        let name = row["name"]
            .as_str()
            .context("a row of `midl envs list --json` has no name")?
            .to_owned();
        let tasks = row["benchmark_tasks"]
            .as_array()
            .context("a row of `midl envs list --json` has no `benchmark_tasks` list")?
            .iter()
            .map(|t| {
                t.as_str()
                    .map(str::to_owned)
                    .context("a task that is not a string")
            })
            .collect::<Result<Vec<_>>>()?;
        ensure!(
            !tasks.is_empty(),
            "the registry gives `{name}` no benchmark task"
        );
        domains.push(Domain {
            name,
            tasks,
            episode_length: row["episode_length"].as_u64(),
        });
    }
    ensure!(
        !domains.is_empty(),
        "the registry lists no domain of suite `{suite}`"
    );
    Ok(domains)
}

/// `domains` narrowed to the names in `only` (all of them when it is empty), in the
/// registry's order.
fn narrow(domains: Vec<Domain>, only: &[String], target: &str) -> Result<Vec<Domain>> {
    for name in only {
        ensure!(
            domains.iter().any(|d| &d.name == name),
            "`{name}` is not a domain of `reproduce {target}` (its domains: {})",
            domains
                .iter()
                .map(|d| d.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    Ok(domains
        .into_iter()
        .filter(|d| only.is_empty() || only.contains(&d.name))
        .collect())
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

/// The options of `cargo xtask reproduce <target>`.
#[derive(Debug, PartialEq)]
pub struct Args {
    pub(crate) target: &'static Target,
    pub(crate) scale: &'static Scale,
    pub(crate) seeds: u64,
    /// Only these domains (all of the suite's when empty).
    pub(crate) domains: Vec<String>,
    /// Where and how the runs run.
    pub(crate) sweep: sweep::Options,
}

/// Parses the arguments after `reproduce`: the target's name, then its options.
pub fn parse_args(args: &[String]) -> Result<Args> {
    let Some((name, rest)) = args.split_first() else {
        bail!("`reproduce` needs a target");
    };
    let target = find(name).with_context(|| format!("`{name}` is not a suite target"))?;
    let mut scale = target.scale(target.default_scale)?;
    let mut seeds = None;
    let mut domains = Vec::new();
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
            "--scale" => scale = target.scale(&value()?)?,
            "--seeds" => {
                let raw = value()?;
                seeds = Some(match raw.parse::<u64>() {
                    Ok(n) if n >= 1 => n,
                    _ => bail!("`--seeds` must be a whole number of at least 1, got `{raw}`"),
                });
            }
            "--domains" => {
                for d in value()?.split(',').map(str::trim).filter(|d| !d.is_empty()) {
                    if !domains.iter().any(|x| x == d) {
                        domains.push(d.to_owned());
                    }
                }
            }
            _ => {
                if !options.take(flag, &mut value)? {
                    bail!("unknown option `{arg}` for `reproduce {}`", target.name);
                }
            }
        }
    }
    if domains.is_empty() {
        domains = target
            .default_domains
            .iter()
            .map(|d| d.to_string())
            .collect();
    }
    Ok(Args {
        target,
        scale,
        seeds: seeds.unwrap_or(scale.seeds),
        domains,
        sweep: options,
    })
}

/// The id of the pretraining run of `method` on `domain` with `seed`.
fn pre_id(domain: &str, method: &str, seed: u64) -> String {
    format!("pre-{domain}-{method}-s{seed}")
}

/// The id of the finetuning run of `method` on `domain`'s `task` with `seed`.
fn ft_id(domain: &str, task: &str, method: &str, seed: u64) -> String {
    format!("ft-{domain}-{task}-{method}-s{seed}")
}

/// The flags of `args` that choose the runs (scale, seeds, domains).
fn target_flags(args: &Args) -> Vec<String> {
    let mut flags = vec![
        "--scale".to_owned(),
        args.scale.name.into(),
        "--seeds".into(),
        args.seeds.to_string(),
    ];
    if !args.domains.is_empty() {
        flags.push("--domains".into());
        flags.push(args.domains.join(","));
    }
    flags
}

/// The sweep's runs on `domains`: reward-free pretraining per domain, pretraining method and
/// seed, then finetuning from each on every task of its domain, and the methods that do not
/// pretrain from scratch per task and seed. Every command line of the targets is built here.
pub(crate) fn manifest(args: &Args, out: &Path, domains: &[Domain]) -> Manifest {
    let t = args.target;
    let runs_dir = out.join("runs");
    let midl_args = |sets: &[String]| {
        let mut a = vec![t.config.to_owned()];
        let scale = args.scale.sets.iter().map(|s| s.to_string());
        for set in scale.chain(sets.iter().cloned()) {
            a.push("--set".into());
            a.push(set);
        }
        a
    };
    let own = |c: &Column| {
        std::iter::once(format!("method={}", c.method))
            .chain(c.sets.iter().map(|s| s.to_string()))
            .collect::<Vec<_>>()
    };
    let mut runs = Vec::new();
    for domain in domains.iter().map(|d| d.name.as_str()) {
        for column in t.columns.iter().filter(|c| c.pretrains) {
            for seed in 0..args.seeds {
                let mut sets = vec![format!("seed={seed}"), format!("env.domain={domain}")];
                sets.extend(own(column));
                let id = pre_id(domain, column.name, seed);
                let dir = runs_dir.join(&id);
                runs.push(Run::new(id, Phase::Pretrain, midl_args(&sets), dir));
            }
        }
    }
    for Domain {
        name: domain,
        tasks,
        ..
    } in domains
    {
        for task in tasks {
            for column in t.columns {
                for seed in 0..args.seeds {
                    let mut sets = vec![
                        format!("seed={seed}"),
                        format!("env.domain={domain}"),
                        format!("env.task={task}"),
                    ];
                    if !column.pretrains {
                        sets.extend(own(column));
                    }
                    let mut a = midl_args(&sets);
                    let after = column.pretrains.then(|| {
                        let pre = pre_id(domain, column.name, seed);
                        a.push("--from".into());
                        a.push(runs_dir.join(&pre).display().to_string());
                        pre
                    });
                    let id = ft_id(domain, task, column.name, seed);
                    let dir = runs_dir.join(&id);
                    let mut run = Run::new(id, Phase::Finetune, a, dir);
                    run.after = after;
                    runs.push(run);
                }
            }
        }
    }
    Manifest {
        target: t.name.into(),
        out: out.to_owned(),
        features: t.features.iter().map(|f| f.to_string()).collect(),
        runs,
        aggregate: [
            vec!["reproduce".to_owned(), t.name.into()],
            target_flags(args),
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
        let json = envs_list_json(&build_midl(&repo_root(), args.target.features)?)?;
        fs::create_dir_all(&runs).with_context(|| format!("creating {}", runs.display()))?;
        write_atomic(&path, &json)?;
        json
    };
    narrow(
        suite_domains(&json, args.target.suite)?,
        &args.domains,
        args.target.name,
    )
}

/// Runs the reproduction (see the [module docs](self)).
pub fn reproduce(args: &Args) -> Result<()> {
    let out = args.sweep.out_dir(args.target.name)?;
    let domains = domains(args, &out)?;
    let manifest = manifest(args, &out, &domains);
    sweep::run_target(&manifest, &args.sweep, &|timing| {
        summary::aggregate(args, &domains, &manifest, timing)
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn args(list: &[&str]) -> Vec<String> {
        list.iter().map(|s| s.to_string()).collect()
    }

    fn d(name: &str, tasks: &[&str]) -> Domain {
        Domain {
            name: name.into(),
            tasks: tasks.iter().map(|t| t.to_string()).collect(),
            episode_length: Some(1000),
        }
    }

    /// URLB's domains as the registry lists them.
    pub(crate) fn urlb_domains() -> Vec<Domain> {
        vec![
            d("walker", &["stand", "walk", "run", "flip"]),
            d("quadruped", &["walk", "run", "stand", "jump"]),
            d(
                "jaco",
                &[
                    "reach_top_left",
                    "reach_top_right",
                    "reach_bottom_left",
                    "reach_bottom_right",
                ],
            ),
        ]
    }

    /// The paper-scale URLB sweep into `out`.
    pub(crate) fn urlb_paper_manifest(out: &Path) -> Manifest {
        let a = parse_args(&args(&["urlb", "--scale", "paper"])).unwrap();
        manifest(&a, out, &urlb_domains())
    }

    #[test]
    fn parses_target_scale_seeds_domains_and_jobs() {
        let a = parse_args(&args(&["native", "--scale", "smoke"])).unwrap();
        assert_eq!(
            (a.target.name, a.scale.name, a.seeds, a.sweep.jobs),
            ("native", "smoke", 1, 2)
        );
        let a = parse_args(&args(&[
            "urlb",
            "--scale=paper",
            "--seeds",
            "2",
            "--jobs=1",
            "--domains",
            "walker,jaco",
            "--summary-only",
        ]))
        .unwrap();
        assert_eq!(
            (a.target.name, a.scale.name, a.seeds, a.sweep.jobs),
            ("urlb", "paper", 2, 1)
        );
        assert_eq!(a.domains, ["walker", "jaco"]);
        assert!(a.sweep.summary_only);
        let a = parse_args(&args(&["humanoid"])).unwrap();
        assert_eq!((a.scale.name, a.seeds), ("small", 3));
        assert_eq!(
            parse_args(&args(&["urlb", "--scale", "paper"]))
                .unwrap()
                .seeds,
            5
        );
        let e = parse_args(&args(&["native", "--scale", "huge"])).unwrap_err();
        assert!(e.to_string().contains("unknown scale `huge`"), "{e}");
        let e = parse_args(&args(&["native", "--scale", "paper"])).unwrap_err();
        assert!(e.to_string().contains("known: smoke, small"), "{e}");
        assert!(parse_args(&args(&["urlb", "--seeds", "0"])).is_err());
        assert!(parse_args(&args(&["urlb", "--fast"])).is_err());
        assert!(parse_args(&args(&["toy"])).is_err());
    }

    #[test]
    fn the_paper_urlb_sweep_has_every_run_once_each_after_its_own_pretraining() {
        let m = urlb_paper_manifest(Path::new("/r/out"));
        m.check().unwrap();
        // Seven methods pretrain (all but the Oracle) on three domains with five seeds; all
        // eight finetune on each domain's four tasks with five seeds.
        assert_eq!(m.phase_count(Phase::Pretrain), 3 * 7 * 5);
        assert_eq!(m.phase_count(Phase::Finetune), 3 * 4 * 8 * 5);
        assert_eq!(m.features, ["mujoco"]);
        let index = m.index();
        for run in &m.runs {
            let sets: Vec<&str> = run
                .args
                .iter()
                .zip(&run.args[1..])
                .filter(|(flag, _)| *flag == "--set")
                .map(|(_, v)| v.as_str())
                .collect();
            assert_eq!(run.args[0], "configs/urlb.toml");
            assert_eq!(sets[0], "preset=paper", "{}", run.id);
            let seed = run.id.rsplit_once("-s").unwrap().1;
            assert!(
                sets.contains(&format!("seed={seed}").as_str()),
                "{}",
                run.id
            );
            let from = run.args.iter().position(|a| a == "--from");
            match (run.phase, &run.after) {
                (Phase::Pretrain, after) => {
                    assert!(after.is_none() && from.is_none(), "{}", run.id);
                    let method = run.id.split('-').nth(2).unwrap();
                    let free = ["diayn", "aps", "disagreement", "cic"].contains(&method);
                    assert_eq!(sets.contains(&"backbone=none"), free, "{}", run.id);
                    assert!(sets.contains(&format!("method={method}").as_str()));
                }
                (Phase::Finetune, Some(pre)) => {
                    // ft-<domain>-<task>-<method>-s<seed> after pre-<domain>-<method>-s<seed>.
                    let parent = &m.runs[index[pre.as_str()]];
                    assert_eq!(parent.phase, Phase::Pretrain);
                    // Domains and tasks have no dashes (jaco's tasks have underscores).
                    let (domain, rest) = run.id["ft-".len()..].split_once('-').unwrap();
                    let method_seed = rest.split_once('-').unwrap().1;
                    assert_eq!(*pre, format!("pre-{domain}-{method_seed}"), "{}", run.id);
                    assert_eq!(
                        run.args[from.unwrap() + 1],
                        format!("/r/out/runs/{pre}"),
                        "{}",
                        run.id
                    );
                    assert!(!sets.iter().any(|s| s.starts_with("method=")));
                }
                (Phase::Finetune, None) => {
                    assert!(run.id.contains("-oracle-") && from.is_none(), "{}", run.id);
                    assert!(sets.contains(&"method=oracle"));
                }
            }
        }
        let oracles = m.runs.iter().filter(|r| r.id.contains("-oracle-")).count();
        assert_eq!(oracles, 3 * 4 * 5);
        let back = parse_args(&m.aggregate[1..]).unwrap();
        assert_eq!(
            (back.target.name, back.scale.name, back.seeds),
            ("urlb", "paper", 5)
        );
        assert!(back.sweep.summary_only);
    }

    #[test]
    fn humanoid_and_native_sweeps_have_their_columns() {
        let a = parse_args(&args(&["humanoid", "--scale", "paper"])).unwrap();
        let m = manifest(
            &a,
            Path::new("/r/out"),
            &[d("humanoid", &["stand", "walk", "run"])],
        );
        m.check().unwrap();
        // Disagreement, UMP, EUCLID and MIDL pretrain, and finetune on three tasks.
        assert_eq!(m.phase_count(Phase::Pretrain), 4 * 5);
        assert_eq!(m.phase_count(Phase::Finetune), 3 * 4 * 5);
        assert!(m
            .runs
            .iter()
            .all(|r| r.after.is_some() || r.phase == Phase::Pretrain));

        let a = parse_args(&args(&["native", "--scale", "smoke", "--seeds", "2"])).unwrap();
        let domains = [
            d("pendulum", &["swingup"]),
            d("cartpole", &["balance", "swingup"]),
        ];
        let m = manifest(&a, Path::new("/r/out"), &domains);
        m.check().unwrap();
        assert!(m.features.is_empty());
        assert_eq!(m.phase_count(Phase::Pretrain), 2 * 2 * 2);
        assert_eq!(m.phase_count(Phase::Finetune), 3 * 3 * 2);
        let run = m
            .runs
            .iter()
            .find(|r| r.id == "ft-cartpole-swingup-oracle-s1")
            .unwrap();
        assert_eq!(
            run.start_args().join(" "),
            "finetune configs/native.toml --set pretrain.steps=2000 --set finetune.steps=2000 \
             --set finetune.updates=2 --set pretrain.seed_steps=1000 \
             --set finetune.seed_steps=1000 --set finetune.eval_episodes=1 --set seed=1 \
             --set env.domain=cartpole --set env.task=swingup --set method=oracle \
             --out /r/out/runs/ft-cartpole-swingup-oracle-s1"
        );
        let back = parse_args(&m.aggregate[1..]).unwrap();
        assert_eq!((back.scale.name, back.seeds), ("smoke", 2));
    }

    #[test]
    fn suite_domains_are_the_registrys_rows_of_the_suite_and_can_be_narrowed() {
        let json = r#"{"domains": [
            {"name": "point_mass_wind", "suite": "toy", "tasks": ["reach_origin"],
             "benchmark_tasks": ["reach_origin"]},
            {"name": "cartpole", "suite": "native", "tasks": ["balance", "balance_sparse"],
             "benchmark_tasks": ["balance"], "episode_length": 1000},
            {"name": "pendulum", "suite": "native", "tasks": ["swingup"],
             "benchmark_tasks": ["swingup"], "episode_length": 1000},
            {"name": "walker", "suite": "urlb", "tasks": ["stand"], "benchmark_tasks": ["stand"],
             "episode_length": 1000}
        ]}"#;
        let domains = suite_domains(json, "native").unwrap();
        assert_eq!(
            domains,
            [d("cartpole", &["balance"]), d("pendulum", &["swingup"])]
        );
        let only = narrow(domains.clone(), &["pendulum".into()], "native").unwrap();
        assert_eq!(only, [d("pendulum", &["swingup"])]);
        let e = narrow(domains, &["walker".into()], "native").unwrap_err();
        assert!(
            e.to_string().contains(
                "`walker` is not a domain of `reproduce native` (its domains: cartpole, pendulum)"
            ),
            "{e}"
        );
        assert_eq!(
            suite_domains(json, "urlb").unwrap(),
            [d("walker", &["stand"])]
        );
        for (bad, expected) in [
            ("[]", "no `domains` list"),
            (r#"{"domains": []}"#, "no domain of suite `native`"),
            (
                r#"{"domains": [{"name": "x", "suite": "native", "benchmark_tasks": []}]}"#,
                "gives `x` no benchmark task",
            ),
            (
                r#"{"domains": [{"name": "x", "suite": "native"}]}"#,
                "no `benchmark_tasks` list",
            ),
        ] {
            let e = format!("{:#}", suite_domains(bad, "native").unwrap_err());
            assert!(e.contains(expected), "{bad}: {e}");
        }
    }

    /// A scale's stated steps are what its config file and `--set`s resolve to.
    #[test]
    fn every_scale_states_the_steps_its_config_gives() {
        fn get<'a>(t: &'a toml::Table, key: &str) -> Option<&'a toml::Value> {
            let (head, rest) = key.split_once('.').unwrap();
            t.get(head)?.as_table()?.get(rest)
        }
        for target in TARGETS.iter() {
            let text = fs::read_to_string(repo_root().join(target.config)).unwrap();
            let file: toml::Table = toml::from_str(&text).unwrap();
            for scale in target.scales {
                let set = |key: &str| {
                    scale
                        .sets
                        .iter()
                        .rev()
                        .find_map(|s| s.strip_prefix(&format!("{key}=")))
                        .map(|v| v.parse::<i64>().unwrap())
                };
                let preset = scale
                    .sets
                    .iter()
                    .find_map(|s| s.strip_prefix("preset="))
                    .map(str::to_owned)
                    .or_else(|| {
                        file.get("preset")
                            .and_then(|p| p.as_str())
                            .map(str::to_owned)
                    });
                let from_file = |key: &str| {
                    let preset = preset
                        .as_ref()
                        .and_then(|p| file.get("presets")?.as_table()?.get(p)?.as_table());
                    preset
                        .and_then(|p| get(p, key))
                        .or_else(|| get(&file, key))
                        .and_then(toml::Value::as_integer)
                };
                for (key, stated) in [
                    ("pretrain.steps", scale.pretrain_steps),
                    ("finetune.steps", scale.finetune_steps),
                ] {
                    let resolved = set(key).or_else(|| from_file(key));
                    assert_eq!(
                        resolved,
                        Some(stated as i64),
                        "{} --scale {}: {key}",
                        target.name,
                        scale.name
                    );
                }
            }
        }
    }

    /// `cargo xtask reproduce urlb --scale smoke --domains walker` end to end into a
    /// temporary folder: a release build of midl with MuJoCo (`cargo xtask setup-mujoco`
    /// first), then 39 runs of about a second each.
    #[test]
    #[ignore = "builds midl with MuJoCo and runs 39 runs (under a minute on two cores); run \
                with `cargo test -p xtask --release -- --ignored`"]
    fn the_urlb_smoke_sweep_runs_end_to_end() {
        let out = std::env::temp_dir().join(format!("xtask-urlb-smoke-{}", std::process::id()));
        let _ = fs::remove_dir_all(&out);
        let out_arg = out.display().to_string();
        let a = parse_args(&args(&[
            "urlb",
            "--scale",
            "smoke",
            "--domains",
            "walker",
            "--out",
            &out_arg,
        ]))
        .unwrap();
        reproduce(&a).unwrap();
        let md = fs::read_to_string(out.join("summary.md")).unwrap();
        assert!(!md.contains("left no result"), "{md}");
        let rows = summary::table_rows(&md);
        assert_eq!(rows.len(), 4 + 1, "four tasks and the total: {md}");
        for row in &rows {
            // Eight methods with a finished run each, then the paper's MIDL.
            assert_eq!(row.len(), 2 + 8 + 1, "{row:?}");
            for cell in &row[2..10] {
                let mean = cell.trim_matches('*').split(" ± ").next().unwrap();
                assert!(mean.parse::<f64>().is_ok(), "{row:?}");
            }
        }
        // Each finetuning run started from its own pretraining run, the Oracle from none.
        let result = |id: &str| -> Value {
            let text = fs::read_to_string(out.join("runs").join(id).join("result.json")).unwrap();
            serde_json::from_str(&text).unwrap()
        };
        for method in ["diayn", "cic", "midl"] {
            let v = result(&ft_id("walker", "run", method, 0));
            let from = v["pretrained_from"].as_str().unwrap();
            assert!(from.ends_with(&pre_id("walker", method, 0)), "{from}");
            assert_eq!(v["method"], method);
        }
        assert_eq!(
            result(&ft_id("walker", "run", "cic", 0))["backbone"],
            "none"
        );
        assert!(result(&ft_id("walker", "run", "oracle", 0))["pretrained_from"].is_null());
        for png in ["returns.png", "curves.png"] {
            assert_eq!(&fs::read(out.join(png)).unwrap()[1..4], b"PNG");
        }
        fs::remove_dir_all(out).unwrap();
    }

    #[test]
    fn every_target_is_consistent() {
        for t in TARGETS.iter() {
            assert!(t.scale(t.default_scale).is_ok(), "{}", t.name);
            assert!(find(t.name) == Some(t));
            if let Some(n) = t.normaliser {
                assert!(t.column(n).is_some(), "{}: normaliser {n}", t.name);
            }
            if let Some(p) = t.published {
                for m in p.methods {
                    assert!(t.column(m).is_some(), "{}: published {m}", t.name);
                }
                for row in p.rows {
                    assert_eq!(
                        row.cells.len(),
                        p.methods.len(),
                        "{} {}",
                        row.domain,
                        row.task
                    );
                }
            }
            let help = t.help();
            assert!(help.lines().all(|l| l.len() <= 96), "{help}");
        }
        assert!(help().contains("reproduce urlb [--scale smoke|small|paper]"));
    }
}
