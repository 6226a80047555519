//! `midl`: the command line of midl. `main` parses the arguments, turns them into a validated
//! config, and hands it to midl-agents; all the work is in library functions.
//!
//! ```text
//! midl pretrain configs/toy.toml --set method=ump --set matching=shared --out runs/ump-0
//! midl pretrain --resume runs/ump-0
//! midl pretrain configs/cartpole.toml --out runs/cartpole-midl-0
//! midl finetune configs/cartpole.toml --set env.task=swingup --from runs/cartpole-midl-0 --out runs/ft-0
//! midl finetune configs/cartpole.toml --set env.task=swingup --out runs/oracle-0
//! midl envs list
//! midl envs rollout --env walker --task walk --seed 0 --actions a.csv --out traj.csv
//! ```

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use midl_agents::latent::Backbone;
use midl_agents::{resume_pretrain, run_pretrain_with, ExperimentConfig, RunControl};

mod envs;
mod latent;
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
    /// Pretrains without rewards (Algorithm 1) as the config says and writes config.toml,
    /// metrics.csv (as it goes), visits.csv and result.json into the output folder, and with
    /// `checkpoint_every` > 0 a checkpoint/ folder; or continues a killed run with --resume.
    /// SIGTERM or SIGINT stops the run after the step it is in with a checkpoint, and midl
    /// exits with 143 or 130.
    Pretrain {
        /// The run's TOML config (e.g. configs/toy.toml); missing keys take their defaults.
        #[arg(required_unless_present = "resume")]
        config: Option<PathBuf>,
        /// Overrides a config key with a TOML value, e.g. `--set env.action_bound=0.5` or
        /// `--set 'env.winds=[[0.3,0.3],[-0.3,0.3],[-0.3,-0.3],[0.3,-0.3]]'`; may repeat.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// The folder to write into; created if missing. Nothing is written if the config is
        /// invalid.
        #[arg(long, value_name = "DIR", required_unless_present = "resume")]
        out: Option<PathBuf>,
        /// Continues the killed run in DIR from its config.toml and newest checkpoint (from the
        /// start if it was killed before its first), appending to its metrics.csv.
        #[arg(long, value_name = "DIR", conflicts_with_all = ["config", "sets", "out"])]
        resume: Option<PathBuf>,
    },
    /// Finetunes on a task reward (Algorithm 2) from a pretraining folder of a `backbone =
    /// "told"` config, or without --from trains the Oracle (TD-MPC from scratch); writes
    /// config.toml, metrics.csv (as it goes), model.safetensors, target.safetensors and
    /// result.json (with the final evaluation returns) into the output folder. SIGTERM or
    /// SIGINT stops the run at the end of its episode with a checkpoint, and midl exits with
    /// 143 or 130.
    Finetune {
        /// The run's TOML config with `backbone = "told"` (e.g. configs/cartpole.toml).
        #[arg(required_unless_present = "resume")]
        config: Option<PathBuf>,
        /// Overrides a config key with a TOML value, e.g. `--set env.task=swingup`; may repeat.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// The pretraining run to start from (its TOLD settings replace the config's).
        #[arg(long, value_name = "DIR")]
        from: Option<PathBuf>,
        /// The folder to write into; created if missing. Nothing is written if the config is
        /// invalid.
        #[arg(long, value_name = "DIR", required_unless_present = "resume")]
        out: Option<PathBuf>,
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
    let control = RunControl {
        progress: true,
        stop: stop.as_ref().map(signals::Stop::flag),
        ..RunControl::default()
    };
    match run(cli, control) {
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

fn run(cli: Cli, control: RunControl) -> Result<()> {
    match cli.command {
        Command::Pretrain {
            config,
            sets,
            out,
            resume,
        } => {
            let (result, out) = match (resume, config, out) {
                (Some(dir), _, _) if dir.join("launch.json").is_file() => {
                    return latent::resume(&dir, control);
                }
                (Some(dir), _, _) => {
                    let result = resume_pretrain(&dir, control)
                        .with_context(|| format!("resuming {}", dir.display()))?
                        .context("the resumed run stopped early")?;
                    (result, dir)
                }
                (None, Some(config), Some(out)) => {
                    let text = std::fs::read_to_string(&config)
                        .with_context(|| format!("reading {}", config.display()))?;
                    let backbone = latent::backbone_of(&text, &sets)
                        .with_context(|| format!("config {}", config.display()))?;
                    if backbone == Backbone::Told {
                        return latent::pretrain(&text, &sets, &out, control)
                            .with_context(|| format!("config {}", config.display()));
                    }
                    let cfg = ExperimentConfig::load(&text, &sets)
                        .with_context(|| format!("config {}", config.display()))?;
                    let result = run_pretrain_with(&cfg, &out, control)
                        .with_context(|| format!("pretraining into {}", out.display()))?
                        .context("the run stopped early")?;
                    (result, out)
                }
                _ => anyhow::bail!("give a config and --out, or --resume DIR"),
            };
            eprintln!(
                "{} seed {}: {} steps in {:.2} s, {} of 4 winds recovered; wrote {}",
                result.method,
                result.seed,
                result.steps,
                result.seconds,
                result.winds_recovered,
                out.display()
            );
            Ok(())
        }
        Command::Finetune {
            config,
            sets,
            from,
            out,
            resume,
        } => match (resume, config, out) {
            (Some(dir), _, _) => latent::resume(&dir, control),
            (None, Some(config), Some(out)) => {
                let text = std::fs::read_to_string(&config)
                    .with_context(|| format!("reading {}", config.display()))?;
                latent::finetune(&text, &sets, from.as_deref(), &out, control)
                    .with_context(|| format!("config {}", config.display()))
            }
            _ => anyhow::bail!("give a config and --out, or --resume DIR"),
        },
        Command::Envs { command } => envs::run(command),
    }
}
