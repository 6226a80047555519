//! The TD-MPC backbone's side of `midl pretrain` and `midl finetune`: which backbone a config
//! is for, and the runs of `backbone = "told"` configs.

use std::path::Path;

use anyhow::{Context, Result};
use midl_agents::latent::{
    resume_latent, run_latent_finetune, run_latent_pretrain, Backbone, LatentConfig, LatentResult,
};
use midl_agents::RunControl;

/// The backbone a config text asks for with the overrides applied: its top-level `backbone`
/// key, `state` when absent.
pub fn backbone_of(text: &str, sets: &[String]) -> Result<Backbone> {
    let table: toml::Table = toml::from_str(text).context("the config is not valid TOML")?;
    let mut name = match table.get("backbone") {
        None => None,
        Some(toml::Value::String(s)) => Some(s.clone()),
        Some(other) => anyhow::bail!("config key `backbone`: {other} is not a string"),
    };
    for set in sets {
        if let Some(v) = set.strip_prefix("backbone=") {
            name = Some(v.trim().trim_matches('"').to_owned());
        }
    }
    match name.as_deref() {
        None | Some("state") => Ok(Backbone::State),
        Some("told") => Ok(Backbone::Told),
        Some(other) => anyhow::bail!("config key `backbone`: `{other}` is not `state` or `told`"),
    }
}

/// `midl pretrain` of a `told` config.
pub fn pretrain(text: &str, sets: &[String], out: &Path, control: RunControl) -> Result<()> {
    let cfg = LatentConfig::load(text, sets)?;
    let result = run_latent_pretrain(&cfg, out, control)
        .with_context(|| format!("pretraining into {}", out.display()))?
        .context("the run stopped early")?;
    report(&result, out);
    Ok(())
}

/// `midl pretrain|finetune --resume DIR` of a latent run.
pub fn resume(dir: &Path, control: RunControl) -> Result<()> {
    let result = resume_latent(dir, control)
        .with_context(|| format!("resuming {}", dir.display()))?
        .context("the resumed run stopped early")?;
    report(&result, dir);
    Ok(())
}

/// The line a finished run prints.
fn report(result: &LatentResult, out: &Path) {
    let eval = result
        .eval_return
        .map(|r| format!(", evaluation return {r:.1}"))
        .unwrap_or_default();
    eprintln!(
        "{} {} {} seed {}: {} steps, {} episodes in {:.1} s{eval}; wrote {}",
        result.method,
        result.domain,
        result.task,
        result.seed,
        result.steps,
        result.episodes,
        result.seconds,
        out.display()
    );
}

/// `midl finetune`: from a pretraining folder, or the Oracle without one.
pub fn finetune(
    text: &str,
    sets: &[String],
    from: Option<&Path>,
    out: &Path,
    control: RunControl,
) -> Result<()> {
    let cfg = LatentConfig::load(text, sets)?;
    let result = run_latent_finetune(&cfg, from, out, control)
        .with_context(|| format!("finetuning into {}", out.display()))?
        .context("the run stopped early")?;
    report(&result, out);
    Ok(())
}
