//! `cargo xtask reproduce toy`: the paper's quadrant-wind experiment (Section 4.1, Table 1, H.2)
//! for every method over several seeds, aggregated into `results/toy/summary.md` and
//! `results/toy/toy.png`.
//!
//! It builds the release `midl` binary, runs `midl pretrain configs/toy.toml` once per
//! (experiment, seed), a few processes at a time, each into `results/toy/runs/<experiment>-s<seed>`
//! (git-ignored), reads every `result.json`, and writes the summary: the learned winds of seed 0
//! per method (Table 1's layout), how many seeds recovered all four winds, and the measured times.
//! Besides the paper's default winds, MIDL also runs with two other wind sets, to show that the
//! result does not hinge on the symmetric default.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context, Result};
use serde_json::Value;

use crate::{cargo, repo_root, run, target_dir, write_atomic};

mod figure;

/// The options of `cargo xtask reproduce toy`.
#[derive(Debug, PartialEq)]
pub struct Args {
    /// Seeds `0..seeds` per experiment.
    pub seeds: u64,
    /// Runs at a time.
    pub jobs: usize,
    /// Only the paper's five method rows, without the changed-wind rows.
    pub paper_only: bool,
}

/// Parses the arguments after `reproduce`.
pub fn parse_args(args: &[String]) -> Result<Args> {
    let Some((what, rest)) = args.split_first() else {
        bail!("`reproduce` needs an experiment: toy or native");
    };
    ensure!(
        what == "toy",
        "unknown experiment `{what}` for `reproduce` (known: toy, native)"
    );
    let mut parsed = Args {
        seeds: 10,
        jobs: 2,
        paper_only: false,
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
            "--jobs" => {
                let raw = value()?;
                parsed.jobs = match raw.parse::<usize>() {
                    Ok(n) if n >= 1 => n,
                    _ => bail!("`--jobs` must be a whole number of at least 1, got `{raw}`"),
                };
            }
            "--paper-only" => parsed.paper_only = true,
            _ => bail!("unknown option `{arg}` for `reproduce toy`"),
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
            label: "UMP (one dense model, Disagreement of its own four winds, D.3)".into(),
            sets: sets(&["method=ump"]),
        },
        Experiment {
            name: "euclid".into(),
            label: "EUCLID (per-skill heads, Eq. 16 read as diversity, a head per quarter)".into(),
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
            label: "UMP-MoE (the backbone's four gated members as the ensemble)".into(),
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

/// Runs the toy reproduction (see the [module docs](self)).
pub fn reproduce(args: &Args) -> Result<()> {
    let root = repo_root();
    let midl = build_midl(&root)?;

    let out = root.join("results").join("toy");
    let runs = out.join("runs");
    let exps = experiments(args.paper_only);
    let mut jobs = Vec::new();
    for exp in &exps {
        for seed in 0..args.seeds {
            let dir = runs.join(format!("{}-s{seed}", exp.name));
            if dir.exists() {
                fs::remove_dir_all(&dir)
                    .with_context(|| format!("removing the old run {}", dir.display()))?;
            }
            let mut cmd = Command::new(&midl);
            cmd.current_dir(&root)
                .arg("pretrain")
                .arg("configs/toy.toml");
            for s in exp.sets.iter().cloned().chain([format!("seed={seed}")]) {
                cmd.arg("--set").arg(s);
            }
            cmd.arg("--out")
                .arg(&dir)
                .stdout(Stdio::null())
                .stderr(Stdio::piped());
            jobs.push((exp.name.as_str(), seed, dir, cmd));
        }
    }
    eprintln!(
        "running {} pretraining runs, {} at a time",
        jobs.len(),
        args.jobs
    );
    let load = load_average();
    let started = Instant::now();
    run_pool(
        jobs.iter_mut()
            .map(|(name, seed, _, cmd)| (format!("{name} seed {seed}"), cmd))
            .collect(),
        args.jobs,
    )?;
    let wall = started.elapsed().as_secs_f64();

    let mut results: BTreeMap<&str, Vec<RunOutcome>> = BTreeMap::new();
    for (name, seed, dir, _) in &jobs {
        results
            .entry(name)
            .or_default()
            .push(read_result(dir, *seed)?);
    }
    let summary = summary_md(&exps, &results, args, wall, load.as_deref());
    fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    write_atomic(&out.join("summary.md"), &summary)?;
    let png = out.join("toy.png");
    // Drawn under a temporary name (plotters picks the format by the extension), then renamed.
    let tmp = out.join(".toy.tmp.png");
    figure::draw(&tmp, &figure_panels(&exps, &results)?)?;
    fs::rename(&tmp, &png)
        .with_context(|| format!("renaming {} to {}", tmp.display(), png.display()))?;
    eprintln!(
        "wrote {} and {} ({} runs in {wall:.1} s)",
        out.join("summary.md").display(),
        png.display(),
        jobs.len()
    );
    Ok(())
}

/// Builds the release `midl` binary of the workspace at `root` and returns its path.
pub(crate) fn build_midl(root: &Path) -> Result<PathBuf> {
    run(cargo()
        .args([
            "build",
            "--release",
            "--locked",
            "-p",
            "midl-cli",
            "--bin",
            "midl",
        ])
        .current_dir(root))?;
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

/// Runs the commands, at most `jobs` at a time; fails on the first one that fails, with its
/// stderr.
pub(crate) fn run_pool(mut cmds: Vec<(String, &mut Command)>, jobs: usize) -> Result<()> {
    cmds.reverse();
    let mut running: Vec<(String, Child)> = Vec::new();
    while !cmds.is_empty() || !running.is_empty() {
        while running.len() < jobs {
            let Some((what, cmd)) = cmds.pop() else { break };
            let child = cmd.spawn().with_context(|| format!("starting {cmd:?}"))?;
            running.push((what, child));
        }
        let mut i = 0;
        while i < running.len() {
            if let Some(status) = running[i].1.try_wait().context("waiting for a run")? {
                let (what, child) = running.swap_remove(i);
                if !status.success() {
                    let output = child
                        .wait_with_output()
                        .context("reading a failed run's output")?;
                    for (_, mut other) in running {
                        // The run is stopped by its own id, one at a time.
                        let _ = other.kill();
                        let _ = other.wait();
                    }
                    bail!(
                        "{what} failed ({status}): {}",
                        String::from_utf8_lossy(&output.stderr).trim()
                    );
                }
            } else {
                i += 1;
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(())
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
    results: &BTreeMap<&str, Vec<RunOutcome>>,
    args: &Args,
    wall: f64,
    load: Option<&str>,
) -> String {
    let mut s = String::new();
    let n = args.seeds;
    let _ = writeln!(
        s,
        "# The quadrant-wind toy (paper Section 4.1, Table 1, Appendix H.2)\n"
    );
    let _ = writeln!(
        s,
        "Generated by `cargo xtask reproduce toy --seeds {n}`: `midl pretrain configs/toy.toml` with the \
         overrides below, 5000 steps per run, seeds 0 to {}. A true wind counts as recovered when its \
         one-to-one matched member lies within 0.02 of it (Euclidean); a run recovers the dynamics when \
         all four winds are recovered. The figure `toy.png` shows seed 0 of each row.\n",
        n - 1
    );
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
        let runs = &results[exp.name.as_str()];
        let ok = runs.iter().filter(|r| r.recovered).count();
        let per_seed: Vec<String> = runs.iter().map(|r| r.recovered_count.to_string()).collect();
        let mean_s = runs.iter().map(|r| r.seconds).sum::<f64>() / runs.len() as f64;
        let apart = if runs.iter().all(|r| r.distinct_skill_quadrants == 0) {
            "–".to_string()
        } else {
            let k = runs
                .iter()
                .filter(|r| r.distinct_skill_quadrants == 4)
                .count();
            format!("{k} / {}", runs.len())
        };
        let _ = writeln!(
            s,
            "| {} | {ok} / {} | {} | {apart} | {mean_s:.2} | `{}` |",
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
    let members = exps
        .iter()
        .map(|e| results[e.name.as_str()][0].learned.len())
        .max()
        .unwrap_or(0);
    for k in 0..members {
        let _ = write!(s, "| model {} |", k + 1);
        for exp in exps {
            match results[exp.name.as_str()][0].learned.get(k) {
                Some(w) => {
                    let _ = write!(s, " ({:+.4}, {:+.4}) |", w[0], w[1]);
                }
                None => s.push_str(" |"),
            }
        }
        let _ = writeln!(s);
    }
    let mut sets: Vec<(String, Vec<&str>)> = Vec::new();
    for exp in exps {
        let t = &results[exp.name.as_str()][0].true_winds;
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
    let total: usize = results.values().map(Vec::len).sum();
    let run_seconds: f64 = results.values().flatten().map(|r| r.seconds).sum();
    let (fast, slow) = results
        .values()
        .flatten()
        .map(|r| r.seconds)
        .fold((f64::INFINITY, 0.0f64), |(lo, hi), x| {
            (lo.min(x), hi.max(x))
        });
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let _ = writeln!(s, "\n## Times\n");
    let _ = writeln!(
        s,
        "- {total} runs, {} at a time on a machine with {cores} cores: {wall:.1} s wall clock for all runs \
         (the release build before them not included).",
        args.jobs
    );
    let _ = writeln!(
        s,
        "- One 5000-step run (release build, one thread, as measured inside the run): {:.2} s on average, \
         {fast:.2} s to {slow:.2} s. The reference PyTorch toy (`shared/bench`, 5000 steps, one update per \
         step) takes 11.8 s on one thread.",
        run_seconds / total as f64
    );
    if let Some(load) = load {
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
         skill k's colour."
    );
    let _ = writeln!(s, "\n## Reading the paper\n");
    let _ = writeln!(
        s,
        "The paper reports one run per method: MIDL recovers all four winds, EUCLID three and UMP two \
         (Table 1). How each method is set up where the paper is silent (the action bound, σ, UMP's \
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
         they end apart anyway. Members that follow the data (EM, and UMP's gated mixture) recover \
         the winds from whatever every skill and `z'` collect, the first steps of each episode in \
         its random start quadrant included; members that follow their skill (per-skill matching, \
         EUCLID) end up sharing a quadrant when their skills do."
    );
    s
}

/// The first number of `/proc/loadavg`, where the system has one.
fn load_average() -> Option<String> {
    let text = fs::read_to_string("/proc/loadavg").ok()?;
    text.split_whitespace().next().map(str::to_owned)
}

/// The seed-0 run of every experiment, for the figure.
fn figure_panels(
    exps: &[Experiment],
    results: &BTreeMap<&str, Vec<RunOutcome>>,
) -> Result<Vec<figure::Panel>> {
    exps.iter()
        .map(|exp| {
            let r = &results[exp.name.as_str()][0];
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
                jobs: 2,
                paper_only: false
            }
        );
        assert_eq!(
            parse_args(&args(&["toy", "--seeds", "3", "--jobs=4", "--paper-only"])).unwrap(),
            Args {
                seeds: 3,
                jobs: 4,
                paper_only: true
            }
        );
        assert!(parse_args(&args(&["urlb"])).is_err());
        assert!(parse_args(&args(&["toy", "--seeds", "0"])).is_err());
        assert!(parse_args(&args(&["toy", "--fast"])).is_err());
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
