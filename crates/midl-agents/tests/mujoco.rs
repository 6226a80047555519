//! The MuJoCo domains through the one pipeline (with midl-envs' `mujoco` feature, after `cargo
//! xtask setup-mujoco`): on each of walker, quadruped, jaco, humanoid and swimmer, MIDL and UMP
//! pretrain and finetune and the Oracle trains for a few hundred steps, and a run stopped after
//! a checkpoint and resumed ends with the bytes of one never interrupted. Without the feature
//! each domain says plainly that it was not exercised.

mod common;

use std::path::Path;

use common::{check_resume, finished, load, scratch};
use midl_agents::{finetune, pretrain, RunConfig, RunControl};
use midl_envs::registry;

/// A few hundred steps at tiny sizes, in episodes of 100 environment steps.
fn tiny(domain: &str, extra: &[&str]) -> RunConfig {
    let domain = format!("env.domain={domain}");
    let base = [
        domain.as_str(),
        "backbone=told",
        "env.episode_length=100",
        "told.latent_dim=8",
        "told.enc_dim=16",
        "told.mlp_dim=16",
        "told.horizon=3",
        "ensemble.gate.hidden=[8]",
        "agent.hidden_dim=16",
        "pretrain.steps=400",
        "pretrain.seed_steps=100",
        "pretrain.batch_size=8",
        "pretrain.agent_batch_size=16",
        "pretrain.replay_capacity=2000",
        "pretrain.checkpoint_every=150",
        "finetune.steps=300",
        "finetune.seed_steps=100",
        "finetune.batch_size=8",
        "finetune.replay_capacity=2000",
        "finetune.eval_episodes=1",
        "finetune.checkpoint_every=100",
        "planner.num_samples=16",
        "planner.num_elites=4",
        "planner.iterations=2",
        "planner.horizon=3",
    ];
    load("", &[&base[..], extra].concat())
}

/// The MuJoCo rows of the registry this build can run; the others are named on stderr.
fn mujoco_domains() -> Vec<&'static str> {
    registry::domains()
        .iter()
        .filter(|d| d.feature == Some("mujoco"))
        .filter(|d| {
            if !d.available() {
                eprintln!(
                    "{}: not exercised (build with the `mujoco` feature)",
                    d.name
                );
            }
            d.available()
        })
        .map(|d| d.name)
        .collect()
}

const FILES: &[&str] = &["metrics.csv", "model.safetensors", "target.safetensors"];

#[test]
fn every_mujoco_domain_pretrains_finetunes_and_resumes_exactly() {
    for domain in mujoco_domains() {
        let root = scratch(domain);
        for method in ["midl", "ump"] {
            let m = format!("method={method}");
            let pre = tiny(domain, &[&m]);
            let pre_run = |dir: &Path, c: &RunControl| pretrain(&pre, dir, c).unwrap();
            check_resume(&format!("{domain}-{method}-pre"), &pre_run, &[250], FILES);
            let from = root.join(format!("pre-{method}"));
            finished(pretrain(&pre, &from, &RunControl::default()).unwrap());
            let task = format!("env.task={}", registry::find(domain).unwrap().tasks[0]);
            let ft = tiny(domain, &[&task]);
            let ft_run = |dir: &Path, c: &RunControl| finetune(&ft, Some(&from), dir, c).unwrap();
            check_resume(&format!("{domain}-{method}-ft"), &ft_run, &[150], FILES);
        }
        let task = format!("env.task={}", registry::find(domain).unwrap().tasks[0]);
        let oracle = tiny(domain, &["method=oracle", &task]);
        let run = |dir: &Path, c: &RunControl| finetune(&oracle, None, dir, c).unwrap();
        check_resume(&format!("{domain}-oracle"), &run, &[150], FILES);
        let _ = std::fs::remove_dir_all(root);
    }
}
