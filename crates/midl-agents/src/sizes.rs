//! Sizes checked before anything is allocated, so that no config value ends in a failed
//! allocation (an abort) or an overflowing shape (a panic).
//!
//! Two checks on the resolved config, both naming the key and its value:
//!
//! - every integer that sizes an allocation (a width, a member count, a batch, a capacity) is at
//!   most a ceiling of its kind ([`CEILINGS`]), far above any run that fits a computer;
//! - the largest allocations a run of the config makes, estimated from those sizes (the replay,
//!   the networks with their gradients and Adam moments, one batch's activations, the planner's
//!   samples), fit in the memory the system reports as available (`MemAvailable` of
//!   `/proc/meminfo`; the second check is skipped where that cannot be read).
//!
//! The estimate is a lower bound of the run's needs, so a refused config would have failed;
//! what it does not count (scratch of a few batches, the environment) is small beside it.

use crate::config::RunConfig;
use crate::trainer::Phase;
use crate::{Error, Result};

/// The largest value of each kind of size key, by the key's last segment.
const CEILINGS: &[(&str, u64)] = &[
    ("hidden", 1 << 20),
    ("hidden_dim", 1 << 20),
    ("latent_dim", 1 << 20),
    ("enc_dim", 1 << 20),
    ("mlp_dim", 1 << 20),
    ("rep_dim", 1 << 20),
    ("vae_hidden", 1 << 20),
    ("code_dim", 1 << 20),
    ("skill_dim", 1 << 20),
    ("sf_dim", 1 << 20),
    ("z_dim", 1 << 20),
    ("num_members", 1 << 16),
    ("num_models", 1 << 16),
    ("batch_size", 1 << 24),
    ("agent_batch_size", 1 << 24),
    ("lstsq_samples", 1 << 24),
    ("num_samples", 1 << 24),
    ("num_elites", 1 << 24),
    ("horizon", 1 << 16),
    ("knn_k", 1 << 16),
    ("iterations", 1 << 20),
    ("max_iterations", 1 << 24),
    ("updates", 1 << 20),
    ("eval_episodes", 1 << 20),
    ("action_repeat", 1 << 20),
    ("replay_capacity", 1 << 34),
    ("episode_length", 1 << 34),
    ("threads", 1 << 12),
];

/// The width keys: a layer of width `w` holds about `w²` weights.
const WIDTHS: &[&str] = &[
    "hidden",
    "hidden_dim",
    "latent_dim",
    "enc_dim",
    "mlp_dim",
    "rep_dim",
    "vae_hidden",
    "code_dim",
];

/// Every integer leaf of the config as `(dotted key, value)`; array items as `key[i]`.
fn leaves(value: &toml::Value, key: &str, out: &mut Vec<(String, i64)>) {
    match value {
        toml::Value::Integer(v) => out.push((key.to_owned(), *v)),
        toml::Value::Array(items) => {
            for (i, item) in items.iter().enumerate() {
                leaves(item, &format!("{key}[{i}]"), out);
            }
        }
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if key.is_empty() {
                    k.clone()
                } else {
                    format!("{key}.{k}")
                };
                leaves(v, &key, out);
            }
        }
        _ => {}
    }
}

/// The last segment of a dotted key, without an array index.
fn name(key: &str) -> &str {
    let last = key.rsplit('.').next().unwrap_or(key);
    last.split('[').next().unwrap_or(last)
}

/// The bytes the system reports as available to a new process, if it says.
fn available() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

fn human(bytes: f64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = bytes;
    let mut unit = 0;
    while v >= 1024.0 && unit + 1 < UNITS.len() {
        v /= 1024.0;
        unit += 1;
    }
    if unit + 1 == UNITS.len() && v >= 1024.0 {
        format!("{bytes:.3e} B")
    } else {
        format!("{v:.1} {}", UNITS[unit])
    }
}

/// Checks `config`'s sizes for a run of `phase` on an environment of these sizes; see the
/// [module docs](self).
///
/// # Errors
/// [`Error::InvalidConfig`] naming the key, its value, and the ceiling or the estimate.
pub(crate) fn check(
    config: &RunConfig,
    phase: Phase,
    obs_dim: usize,
    action_dim: usize,
) -> Result<()> {
    let value: toml::Value = toml::from_str(&config.to_toml()).expect("a resolved config parses");
    let mut all = Vec::new();
    leaves(&value, "", &mut all);
    for (key, v) in &all {
        if let Some(&(_, max)) = CEILINGS.iter().find(|(n, _)| *n == name(key)) {
            if *v < 0 || *v as u64 > max {
                return Err(Error::config(
                    key.as_str(),
                    format!("{v} is out of range: at most {max}"),
                ));
            }
        }
    }
    let Some(limit) = available() else {
        return Ok(());
    };
    let terms = estimate(config, &all, phase, obs_dim, action_dim);
    let total: f64 = terms.iter().map(|t| t.bytes).sum();
    if total > limit as f64 {
        let term = terms
            .iter()
            .max_by(|a, b| a.bytes.total_cmp(&b.bytes))
            .expect("the estimate has terms");
        let value = |key: &str| all.iter().find(|(k, _)| k == key).map(|(_, v)| *v);
        let v = value(&term.key).map_or(String::new(), |v| format!("{v}: "));
        // The other keys of the term, since any of them may be the one given too large.
        let with: Vec<String> = term
            .with
            .iter()
            .filter_map(|k| value(k).map(|v| format!("`{k}` = {v}")))
            .collect();
        let with = if with.is_empty() {
            String::new()
        } else {
            format!(", with {}", with.join(", "))
        };
        return Err(Error::config(
            term.key.as_str(),
            format!(
                "{v}the run would need at least {} of memory ({} of it for this key{with}), more than the {} available",
                human(total),
                human(term.bytes),
                human(limit as f64)
            ),
        ));
    }
    Ok(())
}

/// One of the largest allocations of a run: the key that sizes it most, its bytes, and the
/// other keys that size it.
struct Term {
    key: String,
    bytes: f64,
    with: Vec<String>,
}

/// The largest allocations of a run.
fn estimate(
    config: &RunConfig,
    all: &[(String, i64)],
    phase: Phase,
    obs_dim: usize,
    action_dim: usize,
) -> Vec<Term> {
    const F32: f64 = 4.0;
    let get = |key: &str| {
        all.iter()
            .find(|(k, _)| k == key)
            .map_or(0.0, |(_, v)| *v as f64)
    };
    let section = match phase {
        Phase::Pretrain => "pretrain",
        Phase::Finetune => "finetune",
    };
    let members = get("ensemble.num_members").max(1.0);
    let model_batch_key = format!("{section}.batch_size");
    let agent_batch_key = format!("{section}.agent_batch_size");
    let model_batch = get(&model_batch_key);
    let agent_batch = get(&agent_batch_key);
    let horizon = get("told.horizon").max(1.0);
    // The sections whose networks this run builds.
    let reward = format!("reward_settings.{}.", config.method);
    // The skill vector a replay row holds: the method's reward's, not another method's.
    let (skill_key, skills) = all
        .iter()
        .filter(|(k, _)| k.starts_with(&reward) && (name(k) == "skill_dim" || name(k) == "sf_dim"))
        .map(|(k, v)| (k.as_str(), *v as f64))
        .fold(("", 0.0), |a, b| if b.1 > a.1 { b } else { a });
    let mut terms = Vec::new();
    let capacity_key = format!("{section}.replay_capacity");
    let rest = (2 * obs_dim + action_dim) as f64 + 3.0;
    let replay = get(&capacity_key) * (rest + skills) * F32;
    // The key that makes the replay this large: the capacity, or a skill vector wider than the
    // rest of a row.
    let (key, with) = if skills > rest {
        (skill_key.to_owned(), vec![capacity_key])
    } else {
        (capacity_key, vec![skill_key.to_owned()])
    };
    terms.push(Term {
        key,
        bytes: replay,
        with,
    });
    let told = config.backbone == crate::config::BackboneKind::Told;
    let state = config.backbone == crate::config::BackboneKind::State;
    let active = |key: &str| {
        (state && key.starts_with("ensemble.member."))
            || ((state || told) && key.starts_with("ensemble.gate."))
            || (told && key.starts_with("told."))
            || key.starts_with("agent.")
            || key.starts_with(&reward)
            || key.starts_with("reward_settings.disagreement.")
    };
    for (key, v) in all
        .iter()
        .filter(|(k, _)| active(k) && WIDTHS.contains(&name(k)))
    {
        let w = *v as f64;
        let model = key.starts_with("ensemble.") || key.starts_with("told.");
        let (batch, batch_key) = if model {
            (model_batch, &model_batch_key)
        } else {
            (agent_batch, &agent_batch_key)
        };
        let mut with = vec![batch_key.clone()];
        let copies = if model {
            with.push("ensemble.num_members".into());
            members
        } else if key.starts_with("reward_settings.disagreement.") {
            with.push("reward_settings.disagreement.num_models".into());
            get("reward_settings.disagreement.num_models").max(1.0)
        } else {
            1.0
        };
        if told {
            with.push("told.horizon".into());
        }
        // Weights, gradients and two Adam moments; one batch's activations and their
        // gradients through the horizon.
        let weights = 4.0 * w * w * copies * F32;
        let activations = 2.0 * batch * w * copies * horizon * F32;
        terms.push(Term {
            key: key.clone(),
            bytes: weights + activations,
            with,
        });
    }
    if told {
        let samples = get("planner.num_samples");
        let per = (get("told.latent_dim") + action_dim as f64) * get("planner.horizon").max(1.0);
        terms.push(Term {
            key: "planner.num_samples".into(),
            bytes: samples * per * members * F32,
            with: vec![
                "planner.horizon".into(),
                "told.latent_dim".into(),
                "ensemble.num_members".into(),
            ],
        });
    }
    terms
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_sizes_read_as_meant() {
        assert_eq!(name("ensemble.member.hidden[1]"), "hidden");
        assert_eq!(name("seed"), "seed");
        assert_eq!(human(512.0), "512.0 B");
        assert_eq!(human(3.0 * 1024.0 * 1024.0 * 1024.0), "3.0 GiB");
        let v: toml::Value = toml::from_str("a = 1\n[b]\nc = [2, 3]\n").unwrap();
        let mut all = Vec::new();
        leaves(&v, "", &mut all);
        assert_eq!(
            all,
            [("a".into(), 1), ("b.c[0]".into(), 2), ("b.c[1]".into(), 3)]
        );
    }
}
