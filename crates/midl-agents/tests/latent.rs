//! Runs on the TD-MPC backbone: bad configs refused by key with nothing written, pretraining then
//! finetuning with the pretrained parts carried over and the task heads fresh, exact resume of
//! both phases, and the Oracle learning a task.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use midl_agents::latent::{
    resume_latent, run_latent_finetune, run_latent_pretrain, LatentConfig, LatentResult,
};
use midl_agents::{Error, RunControl};
use midl_core::checkpoint;
use midl_core::rng::Seeds;
use midl_core::ParamStore;
use midl_models::Told;

/// A fresh, not yet existing folder under the system's temporary folder, of this call alone:
/// the tests of one binary run at the same time, and two of them may pick the same `name`.
fn scratch(name: &str) -> PathBuf {
    static CALLS: AtomicUsize = AtomicUsize::new(0);
    let call = CALLS.fetch_add(1, Ordering::Relaxed);
    let pid = std::process::id();
    let dir = std::env::temp_dir().join(format!("midl-latent-{pid}-{call}-{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// Tiny sizes: cart-pole episodes of 200 steps at action repeat 4 (50 agent steps), TOLD with
/// widths 8–16, batch 16, MPPI with 32 samples × 2 iterations.
const TINY: &[&str] = &[
    "backbone=told",
    "env.episode_length=200",
    "env.action_repeat=4",
    "told.latent_dim=8",
    "told.enc_dim=16",
    "told.mlp_dim=16",
    "told.gate.hidden=[8]",
    "train.batch_size=16",
    "train.seed_steps=200",
    "train.replay_capacity=2000",
    "train.eval_episodes=1",
    "pretrain.agent.hidden_dim=16",
    "pretrain.agent_batch_size=16",
    "plan.num_samples=32",
    "plan.num_elites=8",
    "plan.iterations=2",
    "threads=1",
];

fn config(extra: &[&str]) -> LatentConfig {
    let sets: Vec<String> = TINY.iter().chain(extra).map(|s| s.to_string()).collect();
    LatentConfig::load("", &sets).unwrap_or_else(|e| panic!("{e}"))
}

fn read(dir: &Path, name: &str) -> Vec<u8> {
    std::fs::read(dir.join(name)).unwrap_or_else(|e| panic!("{}: {e}", dir.join(name).display()))
}

fn untimed(mut r: LatentResult) -> LatentResult {
    r.seconds = 0.0;
    r
}

fn stop_at(k: usize) -> RunControl {
    RunControl {
        stop_after: Some(k),
        ..RunControl::default()
    }
}

#[test]
fn bad_configs_are_refused_by_key_and_nothing_is_written() {
    let cases: &[(&[&str], &str)] = &[
        (&["train.batch=4"], "train.batch"),
        (&["env.domain=walker"], "env.domain"),
        (&["env.domain=reacher", "env.task=swingup"], "env.task"),
        (&["steps=0"], "steps"),
        (&["pretrain.beta=-1"], "pretrain.beta"),
        (&["told.horizon=60"], "env.episode_length"),
        (&["train.replay_capacity=60"], "train.replay_capacity"),
        (&["backbone=state"], "backbone"),
    ];
    for (sets, key) in cases {
        let sets: Vec<String> = TINY.iter().chain(*sets).map(|s| s.to_string()).collect();
        let err = LatentConfig::load("", &sets).expect_err(key);
        assert!(
            err.to_string().contains(key),
            "{sets:?}: the error `{err}` does not name `{key}`"
        );
    }
    // Refusals that only the run sees: MIDL with one member, the Oracle asked to pretrain.
    let out = scratch("refused");
    for sets in [&["told.num_members=1"][..], &["method=oracle"][..]] {
        let err = run_latent_pretrain(&config(sets), &out, RunControl::default()).unwrap_err();
        assert!(matches!(err, Error::InvalidConfig { .. }), "{err}");
        assert!(
            !out.exists(),
            "{sets:?}: the refused run wrote {}",
            out.display()
        );
    }
    // A finetuning run from a folder that is not a pretraining run's.
    let err = run_latent_finetune(
        &config(&[]),
        Some(&out),
        &out.join("ft"),
        RunControl::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("config.toml"), "{err}");
    assert!(!out.exists());
}

fn load_store(told: &mut Told, dir: &Path) -> (ParamStore<f32>, ParamStore<f32>) {
    checkpoint::load(told.store_mut(), dir.join("model.safetensors")).unwrap();
    checkpoint::load(told.target_store_mut(), dir.join("target.safetensors")).unwrap();
    (told.store().clone(), told.target_store().clone())
}

fn is_task_head(name: &str) -> bool {
    ["reward.", "q1.", "q2."]
        .iter()
        .any(|p| name.starts_with(p))
}

#[test]
fn finetuning_keeps_the_pretrained_parts_and_starts_fresh_task_heads() {
    let root = scratch("carry");
    let pre = config(&["steps=600", "seed=3"]);
    let result = run_latent_pretrain(&pre, &root.join("pre"), RunControl::default())
        .unwrap()
        .unwrap();
    assert_eq!(
        (result.phase.as_str(), result.method.as_str()),
        ("pretrain", "midl")
    );
    assert_eq!((result.steps, result.episodes), (600, 3));
    let metrics = String::from_utf8(read(&root.join("pre"), "metrics.csv")).unwrap();
    assert_eq!(metrics.lines().count(), 4, "{metrics}");
    // Fewer steps than the seed steps: the finetuning run never updates, so its model is what
    // finetuning started from.
    let ft = config(&["steps=200", "seed=9", "env.task=swingup"]);
    let r = run_latent_finetune(
        &ft,
        Some(&root.join("pre")),
        &root.join("ft"),
        RunControl::default(),
    )
    .unwrap()
    .unwrap();
    assert_eq!((r.phase.as_str(), r.method.as_str()), ("finetune", "midl"));
    assert_eq!(r.eval_returns.len(), 1);
    assert!(r.eval_return.unwrap().is_finite());

    let cfg = pre.told_for(pre.method);
    let mut a = Told::new(&cfg, 5, 1, &Seeds::new(0)).unwrap();
    let (pre_online, pre_target) = load_store(&mut a, &root.join("pre"));
    let (ft_online, ft_target) = load_store(&mut a, &root.join("ft"));
    let fresh = Told::new(&cfg, 5, 1, &Seeds::new(9).child("told")).unwrap();
    for (pre, ft, fresh) in [
        (&pre_online, &ft_online, fresh.store()),
        (&pre_target, &ft_target, fresh.target_store()),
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
    assert!(pre_online.value(id) != fresh.store().value(id));
}

/// Runs whole, then stopped at each `k` and resumed: `metrics.csv`, the model files and the
/// result (timings aside) must be the same bytes.
fn check_resume(name: &str, run: &dyn Fn(&Path, RunControl) -> Option<LatentResult>, ks: &[usize]) {
    let root = scratch(name);
    let whole = untimed(run(&root.join("whole"), RunControl::default()).unwrap());
    for &k in ks {
        let dir = root.join(format!("stop{k}"));
        assert!(
            run(&dir, stop_at(k)).is_none(),
            "the run did not stop at {k}"
        );
        assert!(!dir.join("result.json").exists());
        let resumed = untimed(resume_latent(&dir, RunControl::default()).unwrap().unwrap());
        assert_eq!(resumed, whole, "stopped at {k}");
        for file in ["metrics.csv", "model.safetensors", "target.safetensors"] {
            assert!(
                read(&dir, file) == read(&root.join("whole"), file),
                "{file} differs after a stop at step {k}"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_stopped_pretraining_run_resumes_to_the_same_bytes() {
    // MIDL (TOLD and the skill policies), a checkpoint at the end of episodes 2 and 4; stops
    // before the first checkpoint, right after one, and inside an episode.
    let cfg = config(&["steps=1000", "seed=4", "checkpoint_every=300"]);
    let run = |dir: &Path, c| run_latent_pretrain(&cfg, dir, c).unwrap();
    check_resume("pre", &run, &[120, 400, 730]);
}

#[test]
fn a_stopped_finetuning_run_resumes_to_the_same_bytes() {
    let root = scratch("ft-from");
    let pre = config(&["steps=400", "seed=1", "method=ump"]);
    run_latent_pretrain(&pre, &root, RunControl::default()).unwrap();
    let cfg = config(&[
        "steps=800",
        "seed=2",
        "checkpoint_every=250",
        "env.task=balance",
    ]);
    let run = |dir: &Path, c| run_latent_finetune(&cfg, Some(&root), dir, c).unwrap();
    check_resume("ft", &run, &[300, 620]);
    let oracle = |dir: &Path, c| run_latent_finetune(&cfg, None, dir, c).unwrap();
    check_resume("oracle", &oracle, &[500]);
}

/// The return of uniformly random actions on `config`'s task, averaged over `episodes`.
fn random_return(config: &LatentConfig, episodes: usize) -> f64 {
    let mut env = config.env.make().unwrap();
    let mut rng = Seeds::new(99).fork("random", 0);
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
    "env.episode_length=1000",
    "env.action_repeat=8",
    "train.seed_steps=1000",
    "train.batch_size=64",
    "train.eval_episodes=2",
    "told.latent_dim=16",
    "told.enc_dim=32",
    "told.mlp_dim=64",
    "plan.num_samples=128",
    "plan.num_elites=16",
    "plan.iterations=3",
];

/// [`ORACLE`]'s sizes with `extra`, and `seed`.
fn oracle_config(extra: &[&str], seed: u64) -> LatentConfig {
    let seed = format!("seed={seed}");
    config(&[ORACLE, extra, &[seed.as_str()]].concat())
}

/// The final evaluation return of the Oracle (TD-MPC from scratch) run on `config`.
fn oracle_return(config: &LatentConfig, out: &Path) -> f64 {
    let r = run_latent_finetune(config, None, out, RunControl::default())
        .unwrap()
        .unwrap();
    r.eval_return.unwrap()
}

/// Random actions' mean return over 3 episodes, and the Oracle's final evaluation return for
/// seeds 0, 1 and 2, all on [`ORACLE`]'s sizes with `extra`; runs write under `scratch(name)`,
/// removed afterwards.
fn random_and_oracle_seeds(extra: &[&str], name: &str) -> (f64, Vec<f64>) {
    let random = random_return(&oracle_config(extra, 0), 3);
    let out = scratch(name);
    let learned = (0..3)
        .map(|seed| oracle_return(&oracle_config(extra, seed), &out))
        .collect();
    let _ = std::fs::remove_dir_all(&out);
    (random, learned)
}

#[test]
fn the_oracle_learns_to_balance_the_cartpole() {
    // TD-MPC from scratch on cart-pole balance (1000-step episodes, action repeat 8): after
    // 8000 environment steps (the first 1000 random) its planner without noise must hold the
    // pole clearly better than random actions do. Returns vary between seeds and with the
    // products' rounding (at 4000 steps, seeds 0-2 gave 512, 670, 353 with faer's products and
    // 346, 362, 412 with midl's own kernel), so the test trains longer (730, 641, 661 here;
    // random actions 262) and asserts the mean of three seeds with a wide margin.
    let extra = [
        "env.task=balance",
        "steps=8000",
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
    // Swing-up at the cart-pole balance test's sizes with two TOLD updates per agent step, as
    // `cargo xtask reproduce native` finetunes: after 15000 environment steps (the first 1000
    // random) the planner without noise must bring the pole up and keep it there for most of
    // the episode. A return near 850 is the pole held upright from early on; random actions
    // earn about 115. Seeds 0-2 give 859, 856, 802 here, the same on every CPU (after 10000
    // steps 343, 602, 833: not every seed has learnt the swing by then): the test asks for two
    // of three seeds above 750 and a mean well above random.
    let extra = [
        "env.task=swingup",
        "steps=15000",
        "train.updates_per_step=2",
    ];
    let (random, learned) = random_and_oracle_seeds(&extra, "oracle-swingup");
    let mean = learned.iter().sum::<f64>() / 3.0;
    eprintln!("cart-pole swing-up: random actions {random:.1}, the Oracle {learned:.1?}");
    let up = learned.iter().filter(|&&r| r > 750.0).count();
    assert!(
        up >= 2 && mean > random + 400.0,
        "the Oracle returns {learned:.1?} (mean {mean:.1}), random actions {random:.1}"
    );
}

#[test]
fn the_oracle_reaches_the_reacher_targets() {
    // TD-MPC from scratch on two of the reacher's four reach tasks (1000-step episodes, action
    // repeat 8) at the cart-pole test's sizes, with two TOLD updates per agent step as `cargo
    // xtask reproduce native` finetunes: after 8000 environment steps (the first 1000 random)
    // the planner without noise must keep the fingertip on the target much of the time, where
    // random actions seldom touch it. Seed 0 gave 484 on reach_top_left (the same at 4000
    // steps: the mean of two evaluation episodes, about one on target) and 957 on
    // reach_bottom_right, random actions 76 and 10; the reproduction's Oracle ends at 965–989
    // on 11 of its 12 reacher runs and 492 on one.
    let out = scratch("oracle-reacher");
    let mut returns = Vec::new();
    for task in ["reach_top_left", "reach_bottom_right"] {
        let task_key = format!("env.task={task}");
        let extra = [
            "env.domain=reacher",
            task_key.as_str(),
            "steps=8000",
            "train.updates_per_step=2",
            "schedules.horizon.duration=300",
            "schedules.std.duration=300",
        ];
        let cfg = oracle_config(&extra, 0);
        let random = random_return(&cfg, 3);
        let learned = oracle_return(&cfg, &out);
        eprintln!("reacher {task}: random actions {random:.1}, the Oracle {learned:.1}");
        assert!(
            learned > 400.0 && random < 100.0,
            "reacher {task}: the Oracle returns {learned:.1}, random actions {random:.1}"
        );
        returns.push(learned);
        let _ = std::fs::remove_dir_all(&out);
    }
    let mean = returns.iter().sum::<f64>() / 2.0;
    assert!(mean > 650.0, "reacher: the Oracle's mean return {mean:.1}");
}
