//! The model-free methods (URLB's agents on `backbone = "none"`): each pretrains and finetunes
//! on a native domain, both phases resume to the bytes of an uninterrupted run, the finetuning
//! agent starts from the pretrained actor and critic trunk, and each method's skill reaches the
//! agent as URLB gives it.

mod common;

use std::path::Path;

use common::{check_resume, finished, load, read, scratch};
use midl_agents::methods::METHODS;
use midl_agents::{finetune, pretrain, RunConfig, RunControl};

/// Cart-pole episodes of 200 steps at action repeat 4 (50 agent steps), every network 16 wide,
/// batches of 16, 3-step returns.
const TINY: &[&str] = &[
    "backbone=none",
    "env.domain=cartpole",
    "env.episode_length=200",
    "env.action_repeat=4",
    "agent.hidden_dim=16",
    "agent.nstep=3",
    "pretrain.seed_steps=200",
    "pretrain.replay_capacity=2000",
    "pretrain.agent_batch_size=16",
    "finetune.seed_steps=200",
    "finetune.replay_capacity=2000",
    "finetune.agent_batch_size=16",
    "finetune.eval_episodes=1",
    "reward_settings.disagreement.member={ kind = \"mlp\", hidden = [16], activation = \"relu\", residual = false }",
    "reward_settings.icm.hidden=16",
    "reward_settings.rnd.hidden=16",
    "reward_settings.rnd.rep_dim=8",
    "reward_settings.apt.hidden=16",
    "reward_settings.apt.rep_dim=8",
    "reward_settings.diayn.hidden=[16]",
    "reward_settings.aps.hidden=[16]",
    "reward_settings.aps.init_steps=60",
    "reward_settings.aps.lstsq_samples=64",
    "reward_settings.aps.regress_every=20",
    "reward_settings.cic.hidden=[16]",
    "reward_settings.cic.skill_dim=8",
    "reward_settings.smm.hidden=[16]",
    "reward_settings.smm.vae_hidden=16",
    "reward_settings.smm.code_dim=4",
];

fn config(extra: &[&str]) -> RunConfig {
    let sets: Vec<&str> = TINY.iter().chain(extra).copied().collect();
    load("", &sets)
}

fn model_free() -> impl Iterator<Item = &'static str> {
    METHODS.iter().filter(|m| m.model_free()).map(|m| m.name)
}

#[test]
fn every_model_free_method_resumes_exactly_in_both_phases() {
    for name in model_free() {
        let method = format!("method={name}");
        let pre = config(&[
            &method,
            "pretrain.steps=1000",
            "pretrain.checkpoint_every=300",
            "seed=3",
        ]);
        let files = [
            "metrics.csv",
            "config.toml",
            "agent.safetensors",
            "reward.safetensors",
        ];
        let run = |dir: &Path, c: &RunControl| pretrain(&pre, dir, c).unwrap();
        check_resume(&format!("{name}-pre"), &run, &[250, 650], &files);

        let root = scratch(&format!("{name}-from"));
        finished(pretrain(&pre, &root, &RunControl::default()).unwrap());
        let ft = config(&[
            &method,
            "finetune.steps=1000",
            "finetune.checkpoint_every=300",
            "env.task=balance",
            "seed=4",
        ]);
        let run = |dir: &Path, c: &RunControl| finetune(&ft, Some(&root), dir, c).unwrap();
        check_resume(
            &format!("{name}-ft"),
            &run,
            &[250, 650],
            &["metrics.csv", "config.toml", "agent.safetensors"],
        );
        let _ = std::fs::remove_dir_all(&root);
    }
}

/// The `(rows, cols)` of every tensor of a safetensors file, by name, and its values.
fn tensors(dir: &Path, file: &str) -> midl_core::checkpoint::Tensors<f32> {
    midl_core::checkpoint::load_tensors::<f32>(dir.join(file))
        .unwrap()
        .0
}

#[test]
fn finetuning_starts_from_the_pretrained_actor_and_critic_trunk_with_fresh_heads() {
    let root = scratch("init-from");
    let pre = config(&["method=diayn", "pretrain.steps=400", "seed=5"]);
    finished(pretrain(&pre, &root.join("pre"), &RunControl::default()).unwrap());
    // A finetuning run of one step past its seed steps... is still its seed steps: stop before
    // any update and compare what it loaded with what pretraining wrote.
    let ft = config(&[
        "method=diayn",
        "finetune.steps=4",
        "finetune.seed_steps=400",
        "env.task=balance",
        "seed=6",
    ]);
    let out = root.join("ft");
    finished(finetune(&ft, Some(&root.join("pre")), &out, &RunControl::default()).unwrap());
    let (p, f) = (
        tensors(&root.join("pre"), "agent.safetensors"),
        tensors(&out, "agent.safetensors"),
    );
    let mut carried = 0;
    for (name, v) in &p {
        if name.ends_with(".exp_avg") || name.ends_with(".exp_avg_sq") || name.contains("_opt") {
            continue;
        }
        let same = f[name] == *v;
        let copied = name.starts_with("actor.") || name.starts_with("critic.trunk.");
        assert_eq!(
            same, copied,
            "{name}: carried over {same}, URLB's init_from copies {copied}"
        );
        carried += usize::from(same);
    }
    assert!(carried >= 6, "only {carried} tensors carried over");
    // The skill vectors are DIAYN's 16 one-hots: the actor reads 5 state features and them.
    assert_eq!(p["actor.trunk.0.weight"].ncols(), 5 + 16);
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn each_method_gets_its_skill_vectors_and_finetuning_skill() {
    let root = scratch("skills");
    for (name, width, critic_out) in [
        ("diayn", 16, 1),
        ("aps", 10, 10),
        ("cic", 8, 1),
        ("smm", 4, 1),
        ("icm", 0, 1),
        ("rnd", 0, 1),
        ("apt", 0, 1),
        ("disagreement", 0, 1),
    ] {
        let method = format!("method={name}");
        let pre = config(&[&method, "pretrain.steps=300"]);
        let dir = root.join(name);
        finished(pretrain(&pre, &dir, &RunControl::default()).unwrap());
        let t = tensors(&dir, "agent.safetensors");
        assert_eq!(t["actor.trunk.0.weight"].ncols(), 5 + width, "{name}");
        // APS's critic learns successor features: its heads give one value per feature.
        assert_eq!(t["critic.Q1.2.weight"].nrows(), critic_out, "{name}");
        // Metrics name the one-hot skill of each episode, and nothing for vector skills.
        let text = String::from_utf8(read(&dir, "metrics.csv")).unwrap();
        let skills: Vec<&str> = text
            .lines()
            .skip(1)
            .map(|l| l.split(',').nth(2).unwrap())
            .collect();
        let one_hot = matches!(name, "diayn" | "smm");
        assert_eq!(
            skills.iter().all(|s| !s.is_empty()),
            one_hot,
            "{name}: {skills:?}"
        );
    }
    // CIC finetunes with 0.5·1, APS with its regressed task, SMM tries each skill once.
    let ft = |name: &str, steps: &str| {
        let dir = root.join(format!("{name}-ft"));
        let cfg = config(&[
            &format!("method={name}"),
            steps,
            "env.task=balance",
            "seed=1",
        ]);
        finished(finetune(&cfg, Some(&root.join(name)), &dir, &RunControl::default()).unwrap());
        String::from_utf8(read(&dir, "metrics.csv")).unwrap()
    };
    let smm = ft("smm", "finetune.steps=1200");
    let tried: Vec<&str> = smm
        .lines()
        .skip(1)
        .take(4)
        .map(|l| l.split(',').nth(2).unwrap())
        .collect();
    let mut sorted = tried.clone();
    sorted.sort_unstable();
    assert_eq!(
        sorted,
        ["0", "1", "2", "3"],
        "SMM's first four episodes try each skill: {tried:?}"
    );
    let after: Vec<&str> = smm
        .lines()
        .skip(5)
        .map(|l| l.split(',').nth(2).unwrap())
        .collect();
    assert!(
        after.windows(2).all(|w| w[0] == w[1]),
        "SMM keeps its best skill: {after:?}"
    );
    ft("aps", "finetune.steps=400");
    ft("cic", "finetune.steps=400");
    let _ = std::fs::remove_dir_all(&root);
}
