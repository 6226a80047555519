//! `cargo xtask reproduce toy`: the paper's quadrant-wind experiment (Section 4.1, Table 1, H.2)
//! for every method over several seeds, aggregated into `results/toy/summary.md` and
//! `results/toy/toy.png`.
//!
//! Its [`manifest`] is one `midl pretrain configs/toy.toml` per (experiment, seed), each into
//! `results/toy/runs/<experiment>-s<seed>` (git-ignored), run by the sweep machinery
//! ([`crate::sweep`]: here a few processes at a time, or on Slurm). The summary reads every
//! `result.json`: the learned winds of seed 0 per method (Table 1's layout), how many seeds
//! recovered all four winds, and the measured times, with the runs that are missing marked.
//! Besides the paper's default winds, MIDL also runs with three other wind sets, to show that
//! the result does not hinge on the symmetric default.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use serde_json::Value;

use crate::sweep::{self, Manifest, Phase, Run, Timing};
use crate::{cargo, run, target_dir, write_atomic};

mod figure;

/// The options of `cargo xtask reproduce toy`.
#[derive(Debug, PartialEq)]
pub struct Args {
    /// Seeds `0..seeds` per experiment.
    pub seeds: u64,
    /// Only the paper's five method rows, without the changed-wind rows.
    pub paper_only: bool,
    /// `--set` overrides for every run, after each row's own.
    pub sets: Vec<String>,
    /// Where and how the runs run.
    pub sweep: sweep::Options,
}

/// The experiments `reproduce` knows: the toy and the suite targets.
fn known() -> String {
    let suites = crate::suite::TARGETS.iter().map(|t| t.name);
    std::iter::once("toy")
        .chain(suites)
        .collect::<Vec<_>>()
        .join(", ")
}

/// Parses the arguments after `reproduce`.
pub fn parse_args(args: &[String]) -> Result<Args> {
    let Some((what, rest)) = args.split_first() else {
        bail!("`reproduce` needs an experiment: {}", known());
    };
    ensure!(
        what == "toy",
        "unknown experiment `{what}` for `reproduce` (known: {})",
        known()
    );
    let mut parsed = Args {
        seeds: 10,
        paper_only: false,
        sets: Vec::new(),
        sweep: sweep::Options::default(),
    };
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
            "--seeds" => {
                let raw = value()?;
                parsed.seeds = match raw.parse::<u64>() {
                    Ok(n) if n >= 1 => n,
                    _ => bail!("`--seeds` must be a whole number of at least 1, got `{raw}`"),
                };
            }
            "--paper-only" => parsed.paper_only = true,
            "--set" => {
                let set = value()?;
                ensure!(set.contains('='), "`--set` takes KEY=VALUE, got `{set}`");
                parsed.sets.push(set);
            }
            _ => {
                if !parsed.sweep.take(flag, &mut value)? {
                    bail!("unknown option `{arg}` for `reproduce toy`");
                }
            }
        }
    }
    Ok(parsed)
}

/// One row of the summary: a method (or a changed-wind variant) run over every seed.
#[derive(Debug, Clone)]
struct Experiment {
    /// Folder prefix and row key.
    name: String,
    /// What the row shows.
    label: String,
    /// `--set` overrides on top of configs/toy.toml.
    sets: Vec<String>,
}

/// The winds of the changed-wind rows, with their common norm.
const WINDS_03: &str = "[[0.3,0.3],[-0.3,0.3],[-0.3,-0.3],[0.3,-0.3]]";
/// The default winds turned by 30° counter-clockwise: no longer symmetric about the diagonals,
/// and in quadrants I and III close to an axis; norm 0.2·√2 to eight decimals.
const WINDS_ROTATED: &str =
    "[[0.07320508,0.27320508],[-0.27320508,0.07320508],[-0.07320508,-0.27320508],[0.27320508,-0.07320508]]";

/// Four winds of norm 0.2·√2 that are not 90° apart: at 0°, 100°, 225° and 300° (one per
/// quadrant, counter-clockwise from the +x axis), to eight decimals.
const WINDS_UNEVEN: &str =
    "[[0.28284271,0.0],[-0.04911512,0.2785457],[-0.2,-0.2],[0.14142136,-0.24494897]]";

fn experiments(paper_only: bool) -> Vec<Experiment> {
    let sets = |list: &[&str]| list.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    let mut list = vec![
        Experiment {
            name: "ump".into(),
            label: "UMP (one dense model + Disagreement, D.3)".into(),
            sets: sets(&["method=ump"]),
        },
        Experiment {
            name: "euclid".into(),
            label: "EUCLID (per-skill heads, Eq. 16 as diversity)".into(),
            sets: sets(&["method=euclid", "matching=skill"]),
        },
        Experiment {
            name: "euclid-printed".into(),
            label: "EUCLID, Eq. 16's ratio as printed".into(),
            sets: sets(&[
                "method=euclid",
                "matching=skill",
                "reward_settings.euclid.sign=printed",
            ]),
        },
        Experiment {
            name: "ump-moe".into(),
            label: "UMP-MoE (gated members as the ensemble)".into(),
            sets: sets(&["method=ump-moe", "matching=shared"]),
        },
        Experiment {
            name: "midl".into(),
            label: "MIDL (per-skill matching, F.2)".into(),
            sets: sets(&["method=midl", "matching=skill"]),
        },
        Experiment {
            name: "midl-em".into(),
            label: "MIDL + EM (G.1)".into(),
            sets: sets(&["method=midl", "matching=em"]),
        },
        Experiment {
            name: "midl-ot".into(),
            label: "MIDL + OT (G.2)".into(),
            sets: sets(&["method=midl", "matching=ot"]),
        },
    ];
    if !paper_only {
        // The members' start: independent random directions instead of the spread default.
        list.push(Experiment {
            name: "ump-random".into(),
            label: "UMP, random member start".into(),
            sets: sets(&[
                "method=ump",
                "reward_settings.disagreement.member.init=random",
            ]),
        });
        for (name, label, method, matching) in [
            (
                "ump-moe-random",
                "UMP-MoE, random member start",
                "ump-moe",
                "shared",
            ),
            (
                "midl-em-random",
                "MIDL + EM, random member start",
                "midl",
                "em",
            ),
        ] {
            list.push(Experiment {
                name: name.into(),
                label: label.into(),
                sets: sets(&[
                    &format!("method={method}"),
                    &format!("matching={matching}"),
                    "ensemble.member.init=random",
                ]),
            });
        }
        // The ablations of Eq. 8's terms and of the number of skills, on MIDL + EM.
        for (tag, what, set) in [
            (
                "beta0",
                "β = 0 (no disagreement term)",
                "reward_settings.midl.beta=0",
            ),
            (
                "no-mixture",
                "without the mixture term",
                "reward_settings.midl.mixture=none",
            ),
            (
                "uniform",
                "uniform mixing instead of the gate",
                "reward_settings.midl.mixture=uniform",
            ),
            ("z2", "2 skills", "ensemble.num_members=2"),
            ("z8", "8 skills", "ensemble.num_members=8"),
        ] {
            list.push(Experiment {
                name: format!("midl-em-{tag}"),
                label: format!("MIDL + EM, {what}"),
                sets: sets(&["method=midl", "matching=em", set]),
            });
        }
        let (x, y) = (0.07320508f64, 0.27320508f64);
        let winds = [
            (
                "winds03",
                "winds 0.3·(sign x, sign y)",
                WINDS_03,
                0.3 * std::f64::consts::SQRT_2,
            ),
            (
                "rotated",
                "winds turned by 30°",
                WINDS_ROTATED,
                (x * x + y * y).sqrt(),
            ),
            (
                "uneven",
                "winds at 0°, 100°, 225° and 300°",
                WINDS_UNEVEN,
                0.2 * std::f64::consts::SQRT_2,
            ),
        ];
        for (tag, what, set, norm) in winds {
            list.push(Experiment {
                name: format!("midl-em-{tag}"),
                label: format!("MIDL + EM, {what}"),
                sets: vec![
                    "method=midl".into(),
                    "matching=em".into(),
                    format!("env.winds={set}"),
                    format!("ensemble.member.norm={norm}"),
                ],
            });
        }
    }
    list
}

/// A finished run's `result.json`, as far as the summary needs it.
#[derive(Debug, Clone)]
struct RunOutcome {
    seed: u64,
    learned: Vec<[f64; 2]>,
    true_winds: Vec<[f64; 2]>,
    recovered_count: u64,
    recovered: bool,
    /// Different quadrants held by the skills of `Z` at the end (0 for UMP).
    distinct_skill_quadrants: u64,
    seconds: f64,
    dir: PathBuf,
}

/// Each experiment's runs by seed, `None` where a run left no result.
type Results<'a> = BTreeMap<&'a str, Vec<Option<RunOutcome>>>;

/// The id (and folder name) of the run of `experiment` with `seed`.
fn run_id(experiment: &str, seed: u64) -> String {
    format!("{experiment}-s{seed}")
}

/// The toy's runs: one `midl pretrain configs/toy.toml` per experiment and seed, with the
/// experiment's overrides, the seed and `args.sets`. Every command line of the target is built
/// here.
pub(crate) fn manifest(args: &Args, out: &Path) -> Manifest {
    let mut runs = Vec::new();
    for exp in experiments(args.paper_only) {
        for seed in 0..args.seeds {
            let id = run_id(&exp.name, seed);
            let mut midl = vec!["configs/toy.toml".to_owned()];
            let sets = exp.sets.iter().cloned().chain([format!("seed={seed}")]);
            for set in sets.chain(args.sets.iter().cloned()) {
                midl.push("--set".into());
                midl.push(set);
            }
            let dir = out.join("runs").join(&id);
            runs.push(Run::new(id, Phase::Pretrain, midl, dir));
        }
    }
    Manifest {
        target: "toy".into(),
        out: out.to_owned(),
        features: Vec::new(),
        runs,
        aggregate: [
            vec!["reproduce".into(), "toy".into()],
            target_flags(args),
            sweep::Options::aggregate_args(out),
        ]
        .concat(),
    }
}

/// The flags of `args` that choose the runs (seeds, rows, overrides).
fn target_flags(args: &Args) -> Vec<String> {
    let mut flags = vec!["--seeds".to_owned(), args.seeds.to_string()];
    if args.paper_only {
        flags.push("--paper-only".into());
    }
    for set in &args.sets {
        flags.push("--set".into());
        flags.push(set.clone());
    }
    flags
}

/// Runs the toy reproduction (see the [module docs](self)).
pub fn reproduce(args: &Args) -> Result<()> {
    let out = args.sweep.out_dir("toy")?;
    let manifest = manifest(args, &out);
    sweep::run_target(&manifest, &args.sweep, &|timing| {
        aggregate(args, &manifest, timing)
    })
}

/// Writes the summary and the figure from the run folders of `manifest`.
fn aggregate(args: &Args, manifest: &Manifest, timing: Option<&Timing>) -> Result<()> {
    let exps = experiments(args.paper_only);
    let mut results: Results = BTreeMap::new();
    for exp in &exps {
        let mut runs = Vec::new();
        for seed in 0..args.seeds {
            let dir = manifest.out.join("runs").join(run_id(&exp.name, seed));
            runs.push(if dir.join("result.json").is_file() {
                Some(read_result(&dir, seed)?)
            } else {
                None
            });
        }
        results.insert(exp.name.as_str(), runs);
    }
    let out = &manifest.out;
    let summary = summary_md(&exps, &results, args, timing);
    fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    write_atomic(&out.join("summary.md"), &summary)?;
    let png = out.join("toy.png");
    // Drawn under a temporary name (plotters picks the format by the extension), then renamed.
    let tmp = out.join(".toy.tmp.png");
    figure::draw(&tmp, &figure_panels(&exps, &results)?)?;
    fs::rename(&tmp, &png)
        .with_context(|| format!("renaming {} to {}", tmp.display(), png.display()))?;
    eprintln!(
        "wrote {} and {}",
        out.join("summary.md").display(),
        png.display()
    );
    Ok(())
}

/// Builds the release `midl` binary of the workspace at `root` with midl-cli's `features`
/// and returns its path. The `mujoco` feature needs `cargo xtask setup-mujoco` first.
pub(crate) fn build_midl(root: &Path, features: &[impl AsRef<str>]) -> Result<PathBuf> {
    let features: Vec<&str> = features.iter().map(AsRef::as_ref).collect();
    if features.contains(&"mujoco") {
        ensure!(
            crate::mujoco::is_set_up(root),
            "these runs need midl's `mujoco` feature, which needs MuJoCo in {}: run `cargo \
             xtask setup-mujoco` first",
            root.join(".mujoco").display()
        );
    }
    let mut cmd = cargo();
    cmd.args([
        "build",
        "--release",
        "--locked",
        "-p",
        "midl-cli",
        "--bin",
        "midl",
    ]);
    if !features.is_empty() {
        cmd.arg("--features").arg(features.join(","));
    }
    run(cmd.current_dir(root))?;
    let midl = target_dir(root)?
        .join("release")
        .join(format!("midl{}", std::env::consts::EXE_SUFFIX));
    ensure!(
        midl.is_file(),
        "the build did not produce {}",
        midl.display()
    );
    Ok(midl)
}

fn pairs(v: &Value, what: &str) -> Result<Vec<[f64; 2]>> {
    v.as_array()
        .with_context(|| format!("`{what}` is not a list"))?
        .iter()
        .map(|p| {
            match p
                .as_array()
                .map(|p| p.iter().map(Value::as_f64).collect::<Vec<_>>())
            {
                Some(xy) if xy.len() == 2 && xy.iter().all(Option::is_some) => {
                    Ok([xy[0].unwrap(), xy[1].unwrap()])
                }
                _ => bail!("`{what}` holds something other than [x, y] pairs"),
            }
        })
        .collect()
}

fn read_result(dir: &Path, seed: u64) -> Result<RunOutcome> {
    let path = dir.join("result.json");
    let text = fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let v: Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let ctx = || format!("in {}", path.display());
    Ok(RunOutcome {
        seed,
        learned: pairs(&v["learned_winds"], "learned_winds").with_context(ctx)?,
        true_winds: pairs(&v["true_winds"], "true_winds").with_context(ctx)?,
        recovered_count: v["winds_recovered"]
            .as_u64()
            .with_context(|| format!("no winds_recovered {}", ctx()))?,
        recovered: v["recovered"]
            .as_bool()
            .with_context(|| format!("no recovered {}", ctx()))?,
        distinct_skill_quadrants: v["distinct_skill_quadrants"]
            .as_u64()
            .with_context(|| format!("no distinct_skill_quadrants {}", ctx()))?,
        seconds: v["seconds"]
            .as_f64()
            .with_context(|| format!("no seconds {}", ctx()))?,
        dir: dir.to_owned(),
    })
}

fn summary_md(
    exps: &[Experiment],
    results: &Results,
    args: &Args,
    timing: Option<&Timing>,
) -> String {
    let mut s = String::new();
    let n = args.seeds;
    let _ = writeln!(
        s,
        "# The quadrant-wind toy (paper Section 4.1, Table 1, Appendix H.2)\n"
    );
    let extra = if args.sets.is_empty() {
        String::new()
    } else {
        format!(" and then `{}` for every run", args.sets.join(" "))
    };
    let steps = if args.sets.iter().any(|s| s.starts_with("steps=")) {
        String::new()
    } else {
        "5000 steps per run, ".to_owned()
    };
    let _ = writeln!(
        s,
        "Generated by `cargo xtask reproduce toy {}`: `midl pretrain configs/toy.toml` with the \
         overrides below{extra}, {steps}seeds 0 to {}. A true wind counts as recovered when its \
         one-to-one matched member lies within 0.02 of it (Euclidean); a run recovers the dynamics when \
         all four winds are recovered. The figure `toy.png` shows seed 0 of each row.\n",
        target_flags(args).join(" "),
        n - 1
    );
    let missing: Vec<String> = exps
        .iter()
        .flat_map(|e| {
            results[e.name.as_str()]
                .iter()
                .enumerate()
                .filter(|(_, r)| r.is_none())
                .map(|(seed, _)| run_id(&e.name, seed as u64))
        })
        .collect();
    if !missing.is_empty() {
        let _ = writeln!(
            s,
            "**{} of {} runs left no result** and are marked – below: {}.\n",
            missing.len(),
            exps.len() as u64 * n,
            missing.join(", ")
        );
    }
    let _ = writeln!(s, "## Runs that recovered all four winds\n");
    let _ = writeln!(
        s,
        "The column *skills apart* counts the runs whose four skills end in four different quadrants \
         (each skill's quadrant is the one holding most of the states in its sub-buffer), as the \
         paper's Figure 2 shows MIDL's skills; UMP has no skills besides `z'`.\n"
    );
    let _ = writeln!(s, "| experiment | all four recovered | winds recovered per seed (0, 1, ...) | skills apart | mean s per run | overrides |");
    let _ = writeln!(s, "| --- | --- | --- | --- | --- | --- |");
    for exp in exps {
        let all = &results[exp.name.as_str()];
        let runs: Vec<&RunOutcome> = all.iter().flatten().collect();
        let gone = all.len() - runs.len();
        let ok = runs.iter().filter(|r| r.recovered).count();
        let per_seed: Vec<String> = all
            .iter()
            .map(|r| {
                r.as_ref()
                    .map_or("–".to_owned(), |r| r.recovered_count.to_string())
            })
            .collect();
        let mean_s = if runs.is_empty() {
            "–".to_owned()
        } else {
            format!(
                "{:.2}",
                runs.iter().map(|r| r.seconds).sum::<f64>() / runs.len() as f64
            )
        };
        let apart = if runs.iter().all(|r| r.distinct_skill_quadrants == 0) {
            "–".to_string()
        } else {
            let k = runs
                .iter()
                .filter(|r| r.distinct_skill_quadrants == 4)
                .count();
            format!("{k} / {}", runs.len())
        };
        let gone = if gone > 0 {
            format!(" ({gone} missing)")
        } else {
            String::new()
        };
        let _ = writeln!(
            s,
            "| {} | {ok} / {}{gone} | {} | {apart} | {mean_s} | `{}` |",
            exp.label,
            runs.len(),
            per_seed.join(", "),
            exp.sets.join(" ")
        );
    }
    let _ = writeln!(
        s,
        "\n## Learned wind of each member, seed 0 (the layout of the paper's Table 1)\n"
    );
    let _ = writeln!(
        s,
        "Members in the order the ensemble holds them (member k is skill k's); true winds listed \
         for quadrants I (+,+), II (−,+), III (−,−), IV (+,−).\n"
    );
    let _ = write!(s, "| member |");
    for exp in exps {
        let _ = write!(s, " {} |", exp.name);
    }
    let _ = writeln!(s);
    let _ = writeln!(s, "|{}", " --- |".repeat(exps.len() + 1));
    let seed0 = |e: &Experiment| results[e.name.as_str()][0].as_ref();
    let members = exps
        .iter()
        .filter_map(|e| seed0(e).map(|r| r.learned.len()))
        .max()
        .unwrap_or(0);
    for k in 0..members {
        let _ = write!(s, "| model {} |", k + 1);
        for exp in exps {
            match seed0(exp).map(|r| r.learned.get(k)) {
                Some(Some(w)) => {
                    let _ = write!(s, " ({:+.4}, {:+.4}) |", w[0], w[1]);
                }
                Some(None) => s.push_str(" |"),
                None => s.push_str(" – |"),
            }
        }
        let _ = writeln!(s);
    }
    let mut sets: Vec<(String, Vec<&str>)> = Vec::new();
    for exp in exps {
        let Some(r) = results[exp.name.as_str()].iter().flatten().next() else {
            continue;
        };
        let t = &r.true_winds;
        let text: Vec<String> = t
            .iter()
            .map(|w| format!("({:+.4}, {:+.4})", w[0], w[1]))
            .collect();
        let text = text.join(", ");
        match sets.iter_mut().find(|(w, _)| *w == text) {
            Some((_, names)) => names.push(&exp.name),
            None => sets.push((text, vec![&exp.name])),
        }
    }
    let _ = writeln!(s);
    for (winds, names) in sets {
        let _ = writeln!(s, "- True winds of {}: {winds}.", names.join(", "));
    }
    let done: Vec<f64> = results
        .values()
        .flatten()
        .flatten()
        .map(|r| r.seconds)
        .collect();
    let total = done.len();
    let (fast, slow) = done.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &x| {
        (lo.min(x), hi.max(x))
    });
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let _ = writeln!(s, "\n## Times\n");
    match timing {
        Some(t) => {
            let _ = writeln!(
                s,
                "- {} runs, {} at a time on a machine with {cores} cores: {:.1} s wall clock for them \
                 (the release build before them not included{}).",
                t.ran,
                t.jobs,
                t.wall_seconds,
                if t.ran < total {
                    "; the other runs had finished in an earlier invocation"
                } else {
                    ""
                }
            );
        }
        None => {
            let _ = writeln!(
                s,
                "- No wall clock of the whole sweep: its runs did not run here in one invocation (they \
                 ran on Slurm, or the folders come from elsewhere)."
            );
        }
    }
    if total > 0 {
        let _ = writeln!(
            s,
            "- One {}run (release build, one thread, as measured inside the run): {:.2} s on average, \
             {fast:.2} s to {slow:.2} s.",
            if steps.is_empty() { "" } else { "5000-step " },
            done.iter().sum::<f64>() / total as f64
        );
    }
    if let Some(load) = timing.and_then(|t| t.load_average.as_deref()) {
        let _ = writeln!(
            s,
            "- The machine's load average when the runs started: {load} (other work shares its cores, \
             so times vary between invocations)."
        );
    }
    let _ = writeln!(s, "\n## The figure\n");
    let _ = writeln!(
        s,
        "`toy.png` has one panel per row of the first table, in its order, four to a line, each from \
         seed 0 and titled with the row's experiment; the legend runs across the top. Small light \
         grey arrows: the true wind field. Dots: the states each skill visited (the latest in its \
         sub-buffer), in the skill's colour: skill 1 blue, 2 orange, 3 green, 4 red, the \
         exploration skill z' grey. In each quadrant, the thick dark grey arrow is the true wind \
         and the coloured arrows are the learned winds of the members nearest to it, member k in \
         skill k's colour. A panel with the wind field alone stands for a seed-0 run that left \
         no result."
    );
    let _ = writeln!(s, "\n## Reading the paper\n");
    // The mean number of winds a row recovered over its finished seeds, as measured here.
    let mean = |name: &str| {
        let got: Vec<f64> = results
            .get(name)
            .into_iter()
            .flatten()
            .flatten()
            .map(|r| r.recovered_count as f64)
            .collect();
        if got.is_empty() {
            "–".to_owned()
        } else {
            format!("{:.1}", got.iter().sum::<f64>() / got.len() as f64)
        }
    };
    let _ = writeln!(
        s,
        "Winds recovered per run on average here, against the paper's one run per method (Table 1): \
         MIDL with per-skill matching {} and with EM {} (paper: 4), EUCLID {} (paper: 3), UMP {} \
         (paper: 2), UMP with its ensemble as the gated mixture {}.",
        mean("midl"),
        mean("midl-em"),
        mean("euclid"),
        mean("ump"),
        mean("ump-moe")
    );
    if results.contains_key("midl-em-beta0") {
        let _ = writeln!(
            s,
            "\nThe ablations of MIDL + EM, winds recovered per run on average: {} with Eq. 8 whole, \
             {} without the disagreement term (β = 0), {} without the mixture term, {} with uniform \
             mixing instead of the gate, {} with 2 skills (two members can match two winds at \
             most) and {} with 8. On the toy the matching recovers the winds whatever the reward \
             (see below); the reward's terms show in the *skills apart* column instead.",
            mean("midl-em"),
            mean("midl-em-beta0"),
            mean("midl-em-no-mixture"),
            mean("midl-em-uniform"),
            mean("midl-em-z2"),
            mean("midl-em-z8"),
        );
    }
    let _ = writeln!(
        s,
        "\nHow each method is set up where the paper is silent (the action bound, σ, UMP's \
         members, EUCLID's diversity term, β, the skill interval, skill relabelling, the matching and \
         the members' start) is written in `configs/toy.toml` and in midl-agents' crate documentation."
    );
    let _ = writeln!(
        s,
        "\nWhat decides the outcome here is the matching and the members' start, not the skills' \
         data. The toy's dynamics are deterministic, so with an accurate gate Eq. 8's dynamic-matching \
         term is about zero wherever a skill's member is the best, whether the skill has its quadrant \
         to itself or shares it, and the wind members' disagreement is the same in every state: \
         nothing in the reward keeps skills apart, and the *skills apart* column shows how often \
         they end apart anyway. Members that follow the data (EM, and UMP-MoE's gated mixture) recover \
         the winds from whatever every skill and `z'` collect, the first steps of each episode in \
         its random start quadrant included; members that follow their skill (per-skill matching, \
         EUCLID) end up sharing a quadrant when their skills do. UMP as the paper defines it fits \
         one dense model to all data, and its winds are those of its Disagreement ensemble, whose \
         members are fitted to the same batches with no gate to split them: in the runs here they \
         end at one and the same wind (see seed 0's column above)."
    );
    s
}

/// The seed-0 run of every experiment, for the figure.
fn figure_panels(exps: &[Experiment], results: &Results) -> Result<Vec<figure::Panel>> {
    exps.iter()
        .map(|exp| {
            // A missing run leaves its panel with the true wind field alone.
            let Some(r) = &results[exp.name.as_str()][0] else {
                let true_winds = match results[exp.name.as_str()].iter().flatten().next() {
                    Some(other) => other.true_winds.clone(),
                    None => configured_winds(exp)?,
                };
                return Ok(figure::Panel {
                    title: format!("{} (no result)", exp.label),
                    true_winds,
                    learned: Vec::new(),
                    visits: Vec::new(),
                });
            };
            debug_assert_eq!(r.seed, 0);
            let visits = read_visits(&r.dir.join("visits.csv"))?;
            Ok(figure::Panel {
                title: exp.label.clone(),
                true_winds: r.true_winds.clone(),
                learned: r.learned.clone(),
                visits,
            })
        })
        .collect()
}

/// The winds `exp` sets (`env.winds=...`), else the toy's default ones.
fn configured_winds(exp: &Experiment) -> Result<Vec<[f64; 2]>> {
    match exp.sets.iter().find_map(|s| s.strip_prefix("env.winds=")) {
        Some(text) => serde_json::from_str(text)
            .with_context(|| format!("the winds of {} are not [x, y] pairs", exp.name)),
        None => Ok(vec![[0.2, 0.2], [-0.2, 0.2], [-0.2, -0.2], [0.2, -0.2]]),
    }
}

fn read_visits(path: &Path) -> Result<Vec<(usize, f64, f64)>> {
    let text = fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.lines()
        .skip(1)
        .map(|line| {
            let parts: Vec<&str> = line.split(',').collect();
            ensure!(parts.len() == 3, "{}: bad line `{line}`", path.display());
            Ok((parts[0].parse()?, parts[1].parse()?, parts[2].parse()?))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(list: &[&str]) -> Vec<String> {
        list.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn parses_seeds_and_jobs() {
        assert_eq!(
            parse_args(&args(&["toy"])).unwrap(),
            Args {
                seeds: 10,
                paper_only: false,
                sets: Vec::new(),
                sweep: sweep::Options::default(),
            }
        );
        let a = parse_args(&args(&[
            "toy",
            "--seeds",
            "3",
            "--jobs=4",
            "--paper-only",
            "--set",
            "steps=100",
            "--slurm",
        ]))
        .unwrap();
        assert_eq!((a.seeds, a.paper_only, a.sweep.jobs), (3, true, 4));
        assert_eq!(
            (a.sets, a.sweep.slurm),
            (vec!["steps=100".to_owned()], true)
        );
        assert!(parse_args(&args(&["toy", "--set", "steps"])).is_err());
        assert!(parse_args(&args(&["urlb"])).is_err());
        assert!(parse_args(&args(&["toy", "--seeds", "0"])).is_err());
        assert!(parse_args(&args(&["toy", "--fast"])).is_err());
    }

    #[test]
    fn the_manifest_has_one_run_per_row_and_seed_and_its_aggregation_parses_back() {
        let a = parse_args(&args(&["toy", "--seeds", "2", "--set", "steps=100"])).unwrap();
        let m = manifest(&a, Path::new("/r/out"));
        m.check().unwrap();
        assert_eq!(m.runs.len(), 36);
        let run = m.runs.iter().find(|r| r.id == "midl-em-s1").unwrap();
        assert_eq!(
            run.start_args().join(" "),
            "pretrain configs/toy.toml --set method=midl --set matching=em --set seed=1 \
             --set steps=100 --out /r/out/runs/midl-em-s1"
        );
        assert!(m
            .runs
            .iter()
            .all(|r| r.after.is_none() && r.outputs == ["result.json"]));
        let back = parse_args(&m.aggregate[1..]).unwrap();
        assert_eq!((back.seeds, &back.sets), (2, &a.sets));
        assert!(back.sweep.summary_only);
        assert_eq!(back.sweep.out.as_deref(), Some(Path::new("/r/out")));
    }

    #[test]
    fn every_row_has_four_configured_winds() {
        for exp in experiments(false) {
            assert_eq!(configured_winds(&exp).unwrap().len(), 4, "{}", exp.name);
        }
    }

    #[test]
    fn changed_winds_keep_a_common_norm() {
        let winds: Vec<Vec<f64>> = serde_json::from_str(WINDS_ROTATED).unwrap();
        let norms: Vec<f64> = winds
            .iter()
            .map(|w| (w[0] * w[0] + w[1] * w[1]).sqrt())
            .collect();
        assert!(
            norms.iter().all(|n| (n - norms[0]).abs() < 1e-12),
            "{norms:?}"
        );
        assert!((norms[0] - 0.2 * 2f64.sqrt()).abs() < 1e-4);
    }
}
