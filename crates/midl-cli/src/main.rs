//! `midl`: the command line of midl. `main` parses the arguments, turns them into a validated
//! config, and hands it to midl-agents; all the work is in library functions.
//!
//! ```text
//! midl pretrain configs/toy.toml --set method=ump --out runs/ump-0
//! midl pretrain --resume runs/ump-0
//! midl pretrain configs/native.toml --set env.domain=cartpole --out runs/cartpole-midl-0
//! midl finetune configs/native.toml --set env.domain=cartpole --set env.task=swingup \
//!     --from runs/cartpole-midl-0 --out runs/ft-0
//! midl finetune configs/native.toml --set method=oracle --set env.task=swingup --out runs/oracle-0
//! midl envs list
//! midl envs rollout --env walker --task walk --seed 0 --actions a.csv --out traj.csv
//! ```

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use midl_agents::{Outcome, RunConfig, RunControl, RunResult};

mod envs;
mod signals;

/// Mutual Information Dynamics Learning: reward-free pretraining of skills and a dynamics
/// ensemble.
#[derive(Debug, Parser)]
#[command(name = "midl", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Pretrains without rewards (Algorithm 1) on the domain's reward-free task as the config
    /// says and writes config.toml, metrics.csv (as it goes), the model files and result.json
    /// into the output folder, and with `pretrain.checkpoint_every` > 0 a checkpoint/ folder;
    /// or continues a killed run with --resume. SIGTERM or SIGINT stops the run at the end of
    /// its episode with a checkpoint, and midl exits with 143 or 130.
    Pretrain {
        /// The run's TOML config (e.g. configs/toy.toml); missing keys take their defaults.
        #[arg(required_unless_present = "resume")]
        config: Option<PathBuf>,
        /// Overrides a config key with a TOML value, e.g. `--set env.domain=walker` or
        /// `--set 'env.winds=[[0.3,0.3],[-0.3,0.3],[-0.3,-0.3],[0.3,-0.3]]'`; may repeat.
        /// `--set preset=NAME` picks one of the file's `[presets.NAME]` tables.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// The folder to write into; created if missing. Nothing is written if the config is
        /// invalid. A folder that holds a run is refused (continue it with --resume, or give
        /// --overwrite); other files in it stay untouched.
        #[arg(long, value_name = "DIR", required_unless_present = "resume")]
        out: Option<PathBuf>,
        /// Replaces the run in --out, finished or not, instead of refusing it.
        #[arg(long, conflicts_with = "resume")]
        overwrite: bool,
        /// Continues the killed run in DIR from its config.toml and newest checkpoint (from the
        /// start if it was killed before its first), appending to its metrics.csv.
        #[arg(long, value_name = "DIR", conflicts_with_all = ["config", "sets", "out"])]
        resume: Option<PathBuf>,
    },
    /// Finetunes on a task reward (Algorithm 2) from a pretraining folder, or trains the
    /// Oracle (`method = "oracle"`: TD-MPC from scratch); writes config.toml, metrics.csv (as
    /// it goes), model.safetensors, target.safetensors and result.json (with the final
    /// evaluation returns) into the output folder. SIGTERM or SIGINT stops the run at the end
    /// of its episode with a checkpoint, and midl exits with 143 or 130.
    Finetune {
        /// The run's TOML config (e.g. configs/native.toml).
        #[arg(required_unless_present = "resume")]
        config: Option<PathBuf>,
        /// Overrides a config key with a TOML value, e.g. `--set env.task=swingup`; may repeat.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// The pretraining run to start from: its method and backbone settings replace the
        /// config's.
        #[arg(long, value_name = "DIR")]
        from: Option<PathBuf>,
        /// The folder to write into; created if missing. Nothing is written if the config is
        /// invalid. It may not be the --from folder; a folder that holds a run is refused
        /// (continue it with --resume, or give --overwrite); other files in it stay untouched.
        #[arg(long, value_name = "DIR", required_unless_present = "resume")]
        out: Option<PathBuf>,
        /// Replaces the run in --out, finished or not, instead of refusing it.
        #[arg(long, conflicts_with = "resume")]
        overwrite: bool,
        /// Continues the killed finetuning run in DIR from its newest checkpoint (from the
        /// start if it was killed before its first), appending to its metrics.csv.
        #[arg(long, value_name = "DIR", conflicts_with_all = ["config", "sets", "from", "out"])]
        resume: Option<PathBuf>,
    },
    /// Lists the environment registry (every domain, its tasks and defaults) or replays
    /// actions through a domain.
    Envs {
        #[command(subcommand)]
        command: envs::EnvsCommand,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // Runs go to their end with a progress line on stderr when it is a terminal, or stop with a
    // checkpoint on SIGTERM or SIGINT.
    let stop = match cli.command {
        Command::Pretrain { .. } | Command::Finetune { .. } => match signals::Stop::install() {
            Ok(stop) => Some(stop),
            Err(err) => {
                eprintln!("error: {err:#}");
                return ExitCode::FAILURE;
            }
        },
        Command::Envs { .. } => None,
    };
    let overwrite = match &cli.command {
        Command::Pretrain { overwrite, .. } | Command::Finetune { overwrite, .. } => *overwrite,
        Command::Envs { .. } => false,
    };
    let control = RunControl {
        progress: true,
        overwrite,
        stop: stop.as_ref().map(signals::Stop::flag),
        ..RunControl::default()
    };
    match run(cli, &control) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => match stop.as_ref().and_then(|s| s.report(&err)) {
            Some(code) => ExitCode::from(code),
            None => {
                eprintln!("error: {err:#}");
                ExitCode::FAILURE
            }
        },
    }
}

/// Reads and resolves a config file with its overrides; refuses one that the run into `out`
/// would write over (its own `config.toml`).
fn load(config: &Path, sets: &[String], out: &Path) -> Result<RunConfig> {
    let own = out.join("config.toml");
    if let (Ok(a), Ok(b)) = (config.canonicalize(), own.canonicalize()) {
        anyhow::ensure!(
            a != b,
            "the config file {} is the config.toml of the output folder, which the run writes; \
             continue that run with --resume {}, or copy the config elsewhere first",
            config.display(),
            out.display()
        );
    }
    let text =
        std::fs::read_to_string(config).with_context(|| format!("reading {}", config.display()))?;
    RunConfig::load(&text, sets).with_context(|| format!("config {}", config.display()))
}

/// The line a finished run prints; an error for a run that stopped.
fn report(outcome: Outcome, out: &Path) -> Result<()> {
    let Some(result) = outcome.finished() else {
        anyhow::bail!(
            "the run stopped before its end; continue it with --resume {}",
            out.display()
        );
    };
    eprintln!("{}; wrote {}", summary(&result), out.display());
    Ok(())
}

/// What a finished run achieved, in one line.
fn summary(r: &RunResult) -> String {
    let eval = r
        .eval_return
        .map(|v| format!(", evaluation return {v:.1}"))
        .unwrap_or_default();
    let winds = r
        .evaluation
        .get("winds_recovered")
        .and_then(|v| v.as_u64())
        .map(|n| format!(", {n} of 4 winds recovered"))
        .unwrap_or_default();
    format!(
        "{} {} {} on {} {} seed {}: {} steps, {} episodes in {:.1} s{eval}{winds}",
        r.phase, r.method, r.backbone, r.domain, r.task, r.seed, r.steps, r.episodes, r.seconds
    )
}

fn run(cli: Cli, control: &RunControl) -> Result<()> {
    match cli.command {
        Command::Pretrain {
            config,
            sets,
            out,
            resume,
            ..
        } => match (resume, config, out) {
            (Some(dir), _, _) => {
                let outcome = midl_agents::resume(&dir, control)
                    .with_context(|| format!("resuming {}", dir.display()))?;
                report(outcome, &dir)
            }
            (None, Some(config), Some(out)) => {
                let cfg = load(&config, &sets, &out)?;
                let outcome = midl_agents::pretrain(&cfg, &out, control)
                    .with_context(|| format!("pretraining into {}", out.display()))?;
                report(outcome, &out)
            }
            _ => anyhow::bail!("give a config and --out, or --resume DIR"),
        },
        Command::Finetune {
            config,
            sets,
            from,
            out,
            resume,
            ..
        } => match (resume, config, out) {
            (Some(dir), _, _) => {
                let outcome = midl_agents::resume(&dir, control)
                    .with_context(|| format!("resuming {}", dir.display()))?;
                report(outcome, &dir)
            }
            (None, Some(config), Some(out)) => {
                let cfg = load(&config, &sets, &out)?;
                let outcome = midl_agents::finetune(&cfg, from.as_deref(), &out, control)
                    .with_context(|| format!("finetuning into {}", out.display()))?;
                report(outcome, &out)
            }
            _ => anyhow::bail!("give a config and --out, or --resume DIR"),
        },
        Command::Envs { command } => envs::run(command),
    }
}
