//! `midl`: the command line of midl. `main` parses the arguments, turns them into a validated
//! config, and hands it to midl-agents; all the work is in library functions.
//!
//! ```text
//! midl pretrain configs/toy.toml --set method=ump --set matching=shared --out runs/ump-0
//! ```

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use midl_agents::{run_pretrain, ExperimentConfig};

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
    /// metrics.csv, visits.csv and result.json into the output folder.
    Pretrain {
        /// The run's TOML config (e.g. configs/toy.toml); missing keys take their defaults.
        config: PathBuf,
        /// Overrides a config key with a TOML value, e.g. `--set env.action_bound=0.5` or
        /// `--set 'env.winds=[[0.3,0.3],[-0.3,0.3],[-0.3,-0.3],[0.3,-0.3]]'`; may repeat.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// The folder to write into; created if missing. Nothing is written if the config is
        /// invalid.
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
    },
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Pretrain { config, sets, out } => {
            let text = std::fs::read_to_string(&config)
                .with_context(|| format!("reading {}", config.display()))?;
            let cfg = ExperimentConfig::load(&text, &sets)
                .with_context(|| format!("config {}", config.display()))?;
            let result = run_pretrain(&cfg, &out)
                .with_context(|| format!("pretraining into {}", out.display()))?;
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
    }
}
