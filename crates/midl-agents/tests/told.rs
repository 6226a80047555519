//! Runs on the TD-MPC backbone: bad configs refused by key with nothing written, pretraining then
//! finetuning with the pretrained parts carried over and the task heads fresh, exact resume of
//! both phases, and the Oracle learning a task.

mod common;

use std::path::Path;

use common::{check_resume, finished, load, read, scratch};
use midl_agents::{finetune, pretrain, Error, RunConfig, RunControl};
use midl_core::checkpoint;
use midl_core::ParamStore;

/// Tiny sizes: cart-pole episodes of 200 steps at action repeat 4 (50 agent steps), TOLD with
/// widths 8–16, batch 16, MPPI with 32 samples × 2 iterations.
const TINY: &[&str] = &[
    "backbone=told",
    "env.domain=cartpole",
    "env.episode_length=200",
    "env.action_repeat=4",
    "told.latent_dim=8",
    "told.enc_dim=16",
    "told.mlp_dim=16",
    "ensemble.gate.hidden=[8]",
    "pretrain.batch_size=16",
    "pretrain.seed_steps=200",
    "pretrain.replay_capacity=2000",
    "finetune.batch_size=16",
    "finetune.seed_steps=200",
    "finetune.replay_capacity=2000",
    "finetune.eval_episodes=1",
    "agent.hidden_dim=16",
    "pretrain.agent_batch_size=16",
    "planner.num_samples=32",
    "planner.num_elites=8",
    "planner.iterations=2",
];

fn config(extra: &[&str]) -> RunConfig {
    let sets: Vec<&str> = TINY.iter().chain(extra).copied().collect();
    load("", &sets)
}

#[test]
fn bad_configs_are_refused_by_key_and_nothing_is_written() {
    let cases: &[(&[&str], &str)] = &[
        (&["pretrain.batch=4"], "pretrain.batch"),
        (&["pretrain.steps=0"], "pretrain.steps"),
        (
            &["reward_settings.midl.beta=nan"],
            "reward_settings.midl.beta",
        ),
        (&["method=dqn"], "method"),
        (&["method=ump", "matching=skill"], "matching"),
        (&["planner.kind=ilqr"], "planner"),
    ];
    for (sets, key) in cases {
        let sets: Vec<String> = TINY.iter().chain(*sets).map(|s| s.to_string()).collect();
        let err = match RunConfig::load("", &sets) {
            Err(e) => e,
            Ok(c) => pretrain(&c, &scratch("never"), &RunControl::default()).unwrap_err(),
        };
        assert!(
            err.to_string().contains(key),
            "{sets:?}: the error `{err}` does not name `{key}`"
        );
    }
    // Refusals that only the run sees, with nothing written.
    let out = scratch("refused");
    let refused: &[(&[&str], &str)] = &[
        (&["ensemble.num_members=1"], "ensemble.num_members"),
        (&["method=oracle"], "method"),
        (&["told.horizon=60"], "env.episode_length"),
        (&["pretrain.replay_capacity=60"], "pretrain.replay_capacity"),
        (&["env.domain=reacher", "env.winds=[1]"], "env.winds"),
        (&["env.domain=walkr"], "env.domain"),
        // Sizes: beyond any ceiling, beyond any memory, or more than the run collects.
        (&["pretrain.batch_size=100000000000"], "pretrain.batch_size"),
        (
            &["ensemble.gate.hidden=[2000000]"],
            "ensemble.gate.hidden[0]",
        ),
        (&["told.mlp_dim=1000000"], "told.mlp_dim"),
        (
            &["pretrain.replay_capacity=10000000000"],
            "pretrain.replay_capacity",
        ),
        (
            &["pretrain.agent_batch_size=100000"],
            "pretrain.agent_batch_size",
        ),
    ];
    for (sets, key) in refused {
        let err = pretrain(&config(sets), &out, &RunControl::default()).unwrap_err();
        assert!(
            err.to_string().contains(key),
            "{sets:?}: the error `{err}` does not name `{key}`"
        );
        assert!(
            !out.exists(),
            "{sets:?}: the refused run wrote {}",
            out.display()
        );
    }
    // Finetuning: on the reward-free task, from a folder that is not a pretraining run's, and
    // a method that needs one without it.
    let err = finetune(
        &config(&["env.task=reward_free", "method=oracle"]),
        None,
        &out,
        &RunControl::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("env.task"), "{err}");
    let err = finetune(
        &config(&[]),
        Some(&out),
        &out.join("ft"),
        &RunControl::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("manifest.json"), "{err}");
    let err = finetune(&config(&[]), None, &out.join("ft"), &RunControl::default()).unwrap_err();
    assert!(
        matches!(err, Error::InvalidConfig { .. }) && err.to_string().contains("--from"),
        "{err}"
    );
    // A planning top-k outside the backbone's members (the Oracle's one).
    for k in ["0", "2"] {
        let set = format!("finetune.plan_top_k={k}");
        let err = finetune(
            &config(&["method=oracle", &set]),
            None,
            &out,
            &RunControl::default(),
        )
        .unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("`finetune.plan_top_k`") && msg.contains("1..=1"),
            "{msg}"
        );
    }
    assert!(!out.exists());
}

fn stores(dir: &Path, like: &RunConfig) -> (ParamStore<f32>, ParamStore<f32>) {
    let method = like.method_row().unwrap();
    let mut b = midl_agents::trainer::build_backbone(
        like,
        method,
        like.ensemble.num_members,
        5,
        1,
        &midl_core::rng::Seeds::new(0),
    )
    .unwrap();
    for (name, store) in b.stores_mut() {
        checkpoint::load(store, dir.join(format!("{name}.safetensors"))).unwrap();
    }
    let s = b.stores();
    (s[0].1.clone(), s[1].1.clone())
}

fn is_task_head(name: &str) -> bool {
    ["reward.", "q1.", "q2."]
        .iter()
        .any(|p| name.starts_with(p))
}

#[test]
fn finetuning_keeps_the_pretrained_parts_and_starts_fresh_task_heads() {
    let root = scratch("carry");
    let pre = config(&["pretrain.steps=600", "seed=3"]);
    let result = finished(pretrain(&pre, &root.join("pre"), &RunControl::default()).unwrap());
    assert_eq!(
        (result.phase.as_str(), result.method.as_str()),
        ("pretrain", "midl")
    );
    assert_eq!((result.steps, result.episodes), (600, 3));
    let metrics = String::from_utf8(read(&root.join("pre"), "metrics.csv")).unwrap();
    assert_eq!(metrics.lines().count(), 4, "{metrics}");
    // Fewer steps than the seed steps: the finetuning run never updates, so its model is what
    // finetuning started from.
    let ft = config(&["finetune.steps=200", "seed=9", "env.task=swingup"]);
    let r = finished(
        finetune(
            &ft,
            Some(&root.join("pre")),
            &root.join("ft"),
            &RunControl::default(),
        )
        .unwrap(),
    );
    assert_eq!((r.phase.as_str(), r.method.as_str()), ("finetune", "midl"));
    assert_eq!(r.eval_returns.len(), 1);
    assert!(r.eval_return.unwrap().is_finite());

    let (pre_online, pre_target) = stores(&root.join("pre"), &pre);
    let (ft_online, ft_target) = stores(&root.join("ft"), &pre);
    // Fresh heads as the finetuning run drew them: a backbone of its seed.
    let fresh = stores_of_fresh(&ft);
    for (pre, ft, fresh) in [
        (&pre_online, &ft_online, &fresh.0),
        (&pre_target, &ft_target, &fresh.1),
    ] {
        for id in ft.ids() {
            let name = ft.name(id);
            let want = if is_task_head(name) {
                fresh.value(fresh.id(name).unwrap())
            } else {
                pre.value(pre.id(name).unwrap())
            };
            assert!(
                ft.value(id) == want,
                "{name} is not what finetuning starts from"
            );
        }
    }
    // The pretrained heads did learn (the intrinsic reward), so fresh heads are a change.
    let id = pre_online.id("reward.4.weight").unwrap();
    assert!(pre_online.value(id) != fresh.0.value(id));
}

/// The stores of a fresh backbone as `config`'s finetuning run draws it.
fn stores_of_fresh(config: &RunConfig) -> (ParamStore<f32>, ParamStore<f32>) {
    let method = config.method_row().unwrap();
    let b = midl_agents::trainer::build_backbone(
        config,
        method,
        config.ensemble.num_members,
        5,
        1,
        &midl_core::rng::Seeds::new(config.seed).child("backbone"),
    )
    .unwrap();
    let s = b.stores();
    (s[0].1.clone(), s[1].1.clone())
}

const FILES: &[&str] = &[
    "metrics.csv",
    "model.safetensors",
    "target.safetensors",
    "config.toml",
];

#[test]
fn a_stopped_pretraining_run_resumes_to_the_same_bytes() {
    // MIDL (TOLD and the skill policies), a checkpoint at the end of episodes 2 and 4; stops
    // before the first checkpoint, at one, and between two.
    let cfg = config(&[
        "pretrain.steps=1000",
        "seed=4",
        "pretrain.checkpoint_every=300",
    ]);
    let run = |dir: &Path, c: &RunControl| pretrain(&cfg, dir, c).unwrap();
    check_resume("pre", &run, &[120, 400, 730], FILES);
}

#[test]
fn a_stopped_finetuning_run_resumes_to_the_same_bytes() {
    let root = scratch("ft-from");
    let pre = config(&["pretrain.steps=400", "seed=1", "method=ump"]);
    finished(pretrain(&pre, &root, &RunControl::default()).unwrap());
    let cfg = config(&[
        "finetune.steps=800",
        "seed=2",
        "finetune.checkpoint_every=250",
        "env.task=balance",
    ]);
    let run = |dir: &Path, c: &RunControl| finetune(&cfg, Some(&root), dir, c).unwrap();
    check_resume("ft", &run, &[300, 450], FILES);
    let oracle_cfg = config(&[
        "method=oracle",
        "finetune.steps=800",
        "seed=2",
        "finetune.checkpoint_every=250",
        "env.task=balance",
    ]);
    let oracle = |dir: &Path, c: &RunControl| finetune(&oracle_cfg, None, dir, c).unwrap();
    check_resume("oracle", &oracle, &[500], FILES);
    let _ = std::fs::remove_dir_all(&root);
}

/// The return of uniformly random actions on `config`'s task, averaged over `episodes`.
fn random_return(config: &RunConfig, episodes: usize) -> f64 {
    let mut env = midl_agents::env::make(&config.env, midl_agents::Phase::Finetune, true).unwrap();
    let mut rng = midl_core::rng::Seeds::new(99).fork("random", 0);
    let (mut obs, mut a) = (vec![0.0; env.obs_dim()], vec![0.0; env.action_dim()]);
    let mut total = 0.0;
    for _ in 0..episodes {
        env.reset(&mut rng, &mut obs).unwrap();
        loop {
            for x in &mut a {
                *x = midl_core::rng::uniform(&mut rng, -1.0, 1.0);
            }
            let o = env.step(&a, &mut obs).unwrap();
            total += o.reward;
            if o.done() {
                break;
            }
        }
    }
    total / episodes as f64
}

/// The Oracle tests' sizes: 1000-step episodes at action repeat 8, TOLD with widths 16–64,
/// batch 64, MPPI with 128 samples × 3 iterations, 1000 random steps, two evaluation episodes.
const ORACLE: &[&str] = &[
    "method=oracle",
    "env.episode_length=1000",
    "env.action_repeat=8",
    "finetune.seed_steps=1000",
    "finetune.batch_size=64",
    "finetune.eval_episodes=2",
    "finetune.replay_capacity=100000",
    "told.latent_dim=16",
    "told.enc_dim=32",
    "told.mlp_dim=64",
    "planner.num_samples=128",
    "planner.num_elites=16",
    "planner.iterations=3",
];

/// [`ORACLE`]'s sizes with `extra`, and `seed`.
fn oracle_config(extra: &[&str], seed: u64) -> RunConfig {
    let seed = format!("seed={seed}");
    config(&[ORACLE, extra, &[seed.as_str()]].concat())
}

/// The final evaluation return of the Oracle (TD-MPC from scratch) run on `config`.
fn oracle_return(config: &RunConfig, out: &Path) -> f64 {
    let r = finished(finetune(config, None, out, &RunControl::default()).unwrap());
    r.eval_return.unwrap()
}

/// Random actions' mean return over 3 episodes, and the Oracle's final evaluation return for
/// seeds 0, 1 and 2, all on [`ORACLE`]'s sizes with `extra`; runs write under `scratch(name)`,
/// removed afterwards.
fn random_and_oracle_seeds(extra: &[&str], name: &str) -> (f64, Vec<f64>) {
    let random = random_return(&oracle_config(extra, 0), 3);
    let out = scratch(name);
    let learned = (0..3)
        .map(|seed| oracle_return(&oracle_config(extra, seed), &out.join(format!("s{seed}"))))
        .collect();
    let _ = std::fs::remove_dir_all(&out);
    (random, learned)
}

#[test]
fn the_oracle_learns_to_balance_the_cartpole() {
    // TD-MPC from scratch on cart-pole balance (1000-step episodes, action repeat 8): after
    // 8000 environment steps (the first 1000 random) its planner without noise must hold the
    // pole clearly better than random actions do (about 260). Returns vary between seeds, so
    // the test asserts the mean of three seeds with a wide margin.
    let extra = [
        "env.task=balance",
        "finetune.steps=8000",
        "schedules.horizon.duration=300",
        "schedules.std.duration=300",
    ];
    let (random, learned) = random_and_oracle_seeds(&extra, "oracle");
    let mean = learned.iter().sum::<f64>() / 3.0;
    eprintln!("cart-pole balance: random actions {random:.1}, the Oracle {learned:.1?}");
    assert!(
        mean > random + 250.0,
        "the Oracle returns {learned:.1?} (mean {mean:.1}), random actions {random:.1}"
    );
}

#[test]
fn the_oracle_swings_the_cartpole_up() {
    // Swing-up with two TOLD updates per agent step, as `cargo xtask reproduce native`
    // finetunes: after 15000 environment steps (the first 1000 random) the planner without
    // noise must bring the pole up and keep it there for much of the episode. A return near
    // 850 is the pole held upright from early on; random actions earn about 115. Seeds 0-2
    // give 825, 853, 833, the same on every instruction set; at 10000 steps 506, 553, 789:
    // not every seed has learnt the swing by then, so a test there would hinge on the
    // rounding of one build. The test asks for two of three seeds above 600 and a mean well
    // above random.
    let extra = [
        "env.task=swingup",
        "finetune.steps=15000",
        "finetune.updates=2",
    ];
    let (random, learned) = random_and_oracle_seeds(&extra, "oracle-swingup");
    let mean = learned.iter().sum::<f64>() / 3.0;
    eprintln!("cart-pole swing-up: random actions {random:.1}, the Oracle {learned:.1?}");
    let up = learned.iter().filter(|&&r| r > 600.0).count();
    assert!(
        up >= 2 && mean > random + 400.0,
        "the Oracle returns {learned:.1?} (mean {mean:.1}), random actions {random:.1}"
    );
}

#[test]
fn the_oracle_reaches_the_reacher_targets() {
    // TD-MPC from scratch on two of the reacher's four reach tasks at the cart-pole test's
    // sizes, with two TOLD updates per agent step: after 8000 environment steps the planner
    // without noise must keep the fingertip on the target much of the time, where random
    // actions seldom touch it (returns below 100).
    let out = scratch("oracle-reacher");
    let mut returns = Vec::new();
    for task in ["reach_top_left", "reach_bottom_right"] {
        let task_key = format!("env.task={task}");
        let extra = [
            "env.domain=reacher",
            task_key.as_str(),
            "finetune.steps=8000",
            "finetune.updates=2",
            "schedules.horizon.duration=300",
            "schedules.std.duration=300",
        ];
        let cfg = oracle_config(&extra, 0);
        let random = random_return(&cfg, 3);
        let learned = oracle_return(&cfg, &out.join(task));
        eprintln!("reacher {task}: random actions {random:.1}, the Oracle {learned:.1}");
        assert!(
            learned > 300.0 && random < 100.0,
            "reacher {task}: the Oracle returns {learned:.1}, random actions {random:.1}"
        );
        returns.push(learned);
    }
    let _ = std::fs::remove_dir_all(&out);
    let mean = returns.iter().sum::<f64>() / 2.0;
    assert!(mean > 600.0, "reacher: the Oracle's mean return {mean:.1}");
}
