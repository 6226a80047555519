//! `midl envs`: the environment registry as a table or as JSON (`list`), and an action sequence
//! replayed through any of its domains (`rollout`).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Subcommand;
use midl_envs::registry::{self, Domain, EnvRequest};
use midl_envs::{replay, Env};

#[derive(Debug, Subcommand)]
pub enum EnvsCommand {
    /// Lists every domain of the registry: its tasks, the reward-free task pretraining runs, the
    /// default action repeat and episode length, the observation and action sizes, and the
    /// feature it needs.
    List {
        /// Prints the list as JSON, `{"domains": [{"name": ..., "tasks": [...], ...}, ...]}`,
        /// for scripts (`cargo xtask` reads it).
        #[arg(long)]
        json: bool,
    },
    /// Replays an action sequence and writes the rewards and observations of every step, one
    /// environment step per action (no action repeat).
    Rollout {
        /// The domain, e.g. `walker` (see `midl envs list`).
        #[arg(long = "env", value_name = "DOMAIN")]
        domain: String,
        /// The task whose reward is written, e.g. `walk` (`reward_free` writes zeros).
        #[arg(long)]
        task: String,
        /// Seeds the initial state (a ChaCha8 generator); required unless --init-state is given.
        #[arg(
            long,
            required_unless_present = "init_state",
            conflicts_with = "init_state"
        )]
        seed: Option<u64>,
        /// Starts a MuJoCo domain from this physics state instead: JSON `{"qpos": [...],
        /// "qvel": [...]}`, the rest of the physics state reset as dm_control's reset_context
        /// leaves it. For jaco, the brick's pose may be given apart, `"prop": {"pos": [x, y,
        /// z], "quat": [w, x, y, z]}`, with qpos then holding the robot's 9 joints (qvel always
        /// has all 15).
        #[arg(long, value_name = "FILE")]
        init_state: Option<PathBuf>,
        /// The actions: CSV without a header, one action per row, each value within the
        /// domain's action bounds ([-1, 1] on every domain but the toy's).
        #[arg(long, value_name = "FILE")]
        actions: PathBuf,
        /// The CSV to write: a header `step,reward,obs_0,...`, then one row per step. Nothing
        /// is written if any input is bad.
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
    },
}

/// Runs `midl envs`.
pub fn run(command: EnvsCommand) -> Result<()> {
    match command {
        EnvsCommand::List { json: false } => print!("{}", list_text()),
        EnvsCommand::List { json: true } => println!("{}", list_json()),
        EnvsCommand::Rollout {
            domain,
            task,
            seed,
            init_state,
            actions,
            out,
        } => {
            let trajectory = match init_state {
                Some(path) => from_state(&domain, &task, &path, &actions)?,
                None => {
                    // One action per environment step, as the actions file counts them.
                    let mut env = registry::find(&domain)?.build(&EnvRequest {
                        task: Some(task.clone()),
                        action_repeat: Some(1),
                        ..EnvRequest::default()
                    })?;
                    let parsed = replay::parse_actions_csv(&read(&actions)?, &env.spec().action)
                        .with_context(|| format!("in {}", actions.display()))?;
                    replay::rollout(&mut *env, seed.unwrap_or(0), &parsed)?
                }
            };
            write_atomically(&out, &trajectory.to_csv())?;
            eprintln!(
                "{domain} {task}: {} steps, return {:.6}; wrote {}",
                trajectory.rewards.len(),
                trajectory.rewards.iter().sum::<f64>(),
                out.display()
            );
        }
    }
    Ok(())
}

/// A MuJoCo domain's rollout from the physics state in `state`.
#[cfg(feature = "mujoco")]
fn from_state(
    domain: &str,
    task: &str,
    state: &Path,
    actions: &Path,
) -> Result<replay::Trajectory> {
    use midl_envs::mujoco;
    let row = registry::find(domain)?;
    anyhow::ensure!(
        row.feature == Some("mujoco"),
        "--init-state gives a MuJoCo physics state, and `{domain}` is not a MuJoCo domain; \
         start it from --seed"
    );
    let mut env = mujoco::make(domain, task)?;
    let init = mujoco::InitState::from_json(&read(state)?)
        .with_context(|| format!("in {}", state.display()))?;
    let parsed = mujoco::parse_actions_csv(&read(actions)?, env.action_dim())
        .with_context(|| format!("in {}", actions.display()))?;
    Ok(mujoco::rollout(&mut env, 0, Some(&init), &parsed)?)
}

/// Without the `mujoco` feature there is no physics state to start from.
#[cfg(not(feature = "mujoco"))]
fn from_state(domain: &str, _: &str, _: &Path, _: &Path) -> Result<replay::Trajectory> {
    let row = registry::find(domain)?;
    if row.feature.is_some() {
        // The registry's sentence: the domain needs the feature, and how to get it.
        row.build(&EnvRequest::default())?;
    }
    anyhow::bail!(
        "--init-state gives a MuJoCo physics state, and `{domain}` is not a MuJoCo domain; \
         start it from --seed"
    )
}

/// A domain's observation and action sizes, from its default environment; `None` where this
/// build cannot make it.
fn sizes(domain: &Domain) -> Option<(usize, usize)> {
    let env = domain.build(&EnvRequest::default()).ok()?;
    Some((env.obs_dim(), env.action_dim()))
}

/// The table `midl envs list` prints: one row per domain.
fn list_text() -> String {
    let header = [
        "domain", "suite", "repeat", "episode", "obs", "action", "needs", "pretrain", "tasks",
    ];
    let mut rows: Vec<[String; 9]> = Vec::new();
    let mut missing = Vec::new();
    for d in registry::domains() {
        let (obs, action) = match sizes(d) {
            Some((o, a)) => (o.to_string(), a.to_string()),
            None => ("-".into(), "-".into()),
        };
        if let (false, Some(feature)) = (d.available(), d.feature) {
            if !missing.contains(&feature) {
                missing.push(feature);
            }
        }
        rows.push([
            d.name.into(),
            d.suite.name().into(),
            d.action_repeat.to_string(),
            d.episode_length.to_string(),
            obs,
            action,
            d.feature.unwrap_or("-").into(),
            d.reward_free_task.into(),
            d.tasks.join(", "),
        ]);
    }
    let mut widths = header.map(str::len);
    for row in &rows {
        for (w, cell) in widths.iter_mut().zip(row) {
            *w = (*w).max(cell.len());
        }
    }
    // Numbers right-aligned, text left-aligned; the last column is not padded.
    let numeric = [false, false, true, true, true, true, false, false, false];
    let line = |cells: &[&str]| {
        let mut out = String::new();
        for (i, cell) in cells.iter().enumerate() {
            if i > 0 {
                out.push_str("  ");
            }
            match (i + 1 == cells.len(), numeric[i]) {
                (true, _) => out.push_str(cell),
                (false, true) => out.push_str(&format!("{cell:>w$}", w = widths[i])),
                (false, false) => out.push_str(&format!("{cell:<w$}", w = widths[i])),
            }
        }
        out.push('\n');
        out
    };
    let mut text = line(&header);
    for row in &rows {
        text.push_str(&line(&row.each_ref().map(String::as_str)));
    }
    for feature in missing {
        text.push_str(&format!(
            "\nThis midl was built without the `{feature}` feature, so the domains that need it \
             are listed but cannot be built: run `cargo xtask setup-{feature}`, then build with \
             `--features midl-cli/{feature}`.\n"
        ));
    }
    text
}

/// The registry as JSON: each row's fields, whether this build can make it (`available`) and
/// its observation and action sizes (`null` where it cannot).
fn list_json() -> String {
    let domains: Vec<serde_json::Value> = registry::domains()
        .iter()
        .map(|d| {
            let mut row = serde_json::to_value(d).expect("a registry row serialises");
            let (obs, action) = sizes(d).unzip();
            row["available"] = d.available().into();
            row["obs_dim"] = obs.into();
            row["action_dim"] = action.into();
            row
        })
        .collect();
    serde_json::json!({ "domains": domains }).to_string()
}

fn read(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))
}

/// Writes `text` to a temporary file beside `path`, then renames it, so that a failure
/// leaves no partial file.
fn write_atomically(path: &Path, text: &str) -> Result<()> {
    let name = path
        .file_name()
        .with_context(|| format!("{} names no file", path.display()))?;
    let tmp = path.with_file_name(format!(".{}.partial", name.to_string_lossy()));
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", path.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}
