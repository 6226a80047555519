//! A pretraining run with its output folder: what `midl pretrain` does.
//!
//! The folder receives, each file written atomically:
//!
//! - `config.toml`: the fully resolved config (every key), written before training starts;
//! - `metrics.csv`: one row per episode ([`MetricsRow::HEADER`](crate::MetricsRow::HEADER));
//!   no timings, so that two runs of one config give the same bytes;
//! - `visits.csv`: `skill,x,y`, states each skill visited (for the figure);
//! - `result.json`: the [`RunResult`], the last file written, so its presence marks a finished
//!   run.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::output::RunDir;
use crate::pretrain::{pretrain_then, PretrainOutcome};
use crate::{ExperimentConfig, Result};

/// The summary of a finished run, written as `result.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunResult {
    /// `ump`, `euclid` or `midl`.
    pub method: String,
    /// `skill`, `em`, `ot` or `shared`.
    pub matching: String,
    /// The run's seed.
    pub seed: u64,
    /// Environment steps.
    pub steps: usize,
    /// The environment's winds, quadrants I to IV.
    pub true_winds: Vec<[f64; 2]>,
    /// Each member's learned wind, in member order (`null` without wind members).
    pub learned_winds: Option<Vec<[f64; 2]>>,
    /// For each true wind, the member matched with it one-to-one (`null` if unmatched).
    pub member_of_wind: Vec<Option<usize>>,
    /// For each true wind, the distance to its matched member (`null` if unmatched).
    pub wind_distance: Vec<Option<f64>>,
    /// True winds matched by a member within [`RECOVERY_TOLERANCE`](crate::RECOVERY_TOLERANCE).
    pub winds_recovered: usize,
    /// Whether all four winds are recovered.
    pub recovered: bool,
    /// The gate's accuracy against the true quadrant on the last update batch (`null` if none).
    pub gate_accuracy: Option<f64>,
    /// Transitions collected by each skill, `z'` last.
    pub transitions_per_skill: Vec<usize>,
    /// Wall-clock seconds of the pretraining (setup included, writing the files excluded).
    pub seconds: f64,
    /// Environment steps per second.
    pub steps_per_second: f64,
    /// Threads midl-core used.
    pub threads: usize,
}

impl RunResult {
    /// The summary of `outcome`, a run of `config`.
    pub fn new(config: &ExperimentConfig, outcome: &PretrainOutcome) -> Self {
        let m = outcome.wind_match.as_ref();
        let gate_accuracy = outcome
            .metrics
            .rows
            .last()
            .map(|r| r.gate_accuracy)
            .filter(|a| a.is_finite());
        RunResult {
            method: config.method.name().to_owned(),
            matching: serde_plain(&config.matching),
            seed: config.seed,
            steps: config.steps,
            true_winds: outcome.true_winds.to_vec(),
            learned_winds: outcome.learned_winds.clone(),
            member_of_wind: m.map_or_else(|| vec![None; 4], |m| m.member_of_wind.clone()),
            wind_distance: m.map_or_else(
                || vec![None; 4],
                |m| {
                    m.distance
                        .iter()
                        .map(|&d| d.is_finite().then_some(d))
                        .collect()
                },
            ),
            winds_recovered: m.map_or(0, |m| m.recovered_count),
            recovered: m.is_some_and(|m| m.recovered),
            gate_accuracy,
            transitions_per_skill: outcome.transitions_per_skill.clone(),
            seconds: outcome.seconds,
            steps_per_second: config.steps as f64 / outcome.seconds.max(1e-12),
            threads: config.threads,
        }
    }
}

/// A unit enum's serde name (`"em"`).
fn serde_plain<E: Serialize>(e: &E) -> String {
    serde_json::to_value(e)
        .ok()
        .and_then(|v| v.as_str().map(str::to_owned))
        .unwrap_or_default()
}

/// Validates `config`, builds every component, creates `out`, writes the resolved config,
/// pretrains, and writes the metrics, the visited states and the result. Nothing is written when
/// a setting is refused.
///
/// # Errors
/// A config error (before anything is written), a training failure, or an output file that
/// cannot be written.
pub fn run_pretrain(config: &ExperimentConfig, out: &Path) -> Result<RunResult> {
    config.validate()?;
    // The folder is created only once every component has accepted its settings.
    let mut dir = None;
    let outcome = pretrain_then(config, || {
        let d = RunDir::create(out)?;
        d.write("config.toml", config.to_toml().as_bytes())?;
        dir = Some(d);
        Ok(())
    })?;
    let dir = dir.expect("pretraining calls `ready` before it returns");
    dir.write("metrics.csv", outcome.metrics.to_csv().as_bytes())?;
    let mut visits = String::from("skill,x,y\n");
    for (z, x, y) in &outcome.visits {
        visits.push_str(&format!("{z},{x},{y}\n"));
    }
    dir.write("visits.csv", visits.as_bytes())?;
    let result = RunResult::new(config, &outcome);
    let json = serde_json::to_string_pretty(&result).expect("a run result serialises") + "\n";
    dir.write("result.json", json.as_bytes())?;
    Ok(result)
}
