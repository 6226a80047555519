//! A run's threads are its own: the config's `threads` become one `Exec` that the loop hands to
//! the backbone, the agent and the reward, so two runs on two OS threads at the same time, one
//! on one thread and one on two, write the bytes each writes alone, and a run gives the same
//! bits on every instruction set this CPU runs (it says so on stderr when one cannot run here).

mod common;

use std::io::Write;
use std::path::Path;
use std::sync::Barrier;

use common::{finished, load, read, scratch, toy};
use midl_agents::trainer::build_backbone;
use midl_agents::{pretrain, Phase, RunConfig, RunControl, Trainer};
use midl_core::{Exec, Isa};

/// A short MIDL pretraining run on TOLD on the cart-pole with MLPs of `width` on batches of
/// `batch` windows of 5 (the agent's batches as many rows; the run's 150 agent steps collect
/// enough for both to update).
fn told_of(width: usize, batch: usize, threads: usize) -> RunConfig {
    let sets = [
        "backbone=told".to_string(),
        "env.domain=cartpole".into(),
        "env.episode_length=200".into(),
        "env.action_repeat=4".into(),
        "told.latent_dim=16".into(),
        format!("told.enc_dim={}", width / 4),
        format!("told.mlp_dim={width}"),
        "ensemble.gate.hidden=[32]".into(),
        "pretrain.steps=600".into(),
        "pretrain.seed_steps=200".into(),
        format!("pretrain.batch_size={batch}"),
        "pretrain.replay_capacity=2000".into(),
        format!("pretrain.agent_batch_size={batch}"),
        format!("agent.hidden_dim={width}"),
        format!("threads={threads}"),
    ];
    let sets: Vec<&str> = sets.iter().map(String::as_str).collect();
    load("", &sets)
}

/// [`told_of`] wide enough (MLPs of 256, batches of 128 windows) that its products and
/// element-wise passes split over two threads.
fn told(threads: usize) -> RunConfig {
    told_of(256, 128, threads)
}

/// A short CIC run with no world model (the agent and the reward's own networks and particle
/// entropy), its networks 256 wide on batches of 128.
fn cic(threads: usize) -> RunConfig {
    let threads = format!("threads={threads}");
    load(
        "",
        &[
            "backbone=none",
            "method=cic",
            "env.domain=cartpole",
            "env.episode_length=200",
            "env.action_repeat=4",
            "agent.hidden_dim=256",
            "agent.nstep=3",
            "pretrain.steps=600",
            "pretrain.seed_steps=200",
            "pretrain.replay_capacity=2000",
            "pretrain.agent_batch_size=128",
            "reward_settings.cic.hidden=[256]",
            "reward_settings.cic.skill_dim=8",
            &threads,
        ],
    )
}

/// The toy on the state-space backbone.
fn state(threads: usize) -> RunConfig {
    let threads = format!("threads={threads}");
    toy(&["pretrain.steps=600", "pretrain.batch_size=64", &threads])
}

/// The files of a finished run that hold what it computed (`config.toml` and `result.json`
/// also name its thread count).
fn computed(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".csv") || n.ends_with(".safetensors"))
        .collect();
    names.sort();
    assert!(
        names.iter().any(|n| n == "metrics.csv"),
        "{}: {names:?}",
        dir.display()
    );
    names
        .into_iter()
        .map(|n| {
            let bytes = read(dir, &n);
            (n, bytes)
        })
        .collect()
}

fn run(config: &RunConfig, dir: &Path) -> Vec<(String, Vec<u8>)> {
    finished(pretrain(config, dir, &RunControl::default()).unwrap());
    computed(dir)
}

/// A run's config for a thread count.
type Config = fn(usize) -> RunConfig;

#[test]
fn two_runs_at_once_on_one_and_two_threads_write_the_bytes_of_a_run_alone() {
    let cases: [(&str, Config); 3] = [("told", told), ("cic", cic), ("state", state)];
    for (name, config) in cases {
        let root = scratch(&format!("threads-{name}"));
        let alone = run(&config(1), &root.join("alone"));
        let barrier = Barrier::new(2);
        let (one, two) = std::thread::scope(|s| {
            let side = |threads: usize| {
                let (barrier, root) = (&barrier, &root);
                s.spawn(move || {
                    barrier.wait();
                    run(&config(threads), &root.join(format!("t{threads}")))
                })
            };
            let (a, b) = (side(1), side(2));
            (a.join().unwrap(), b.join().unwrap())
        });
        for (label, files) in [
            ("one thread beside another run", &one),
            ("two threads", &two),
        ] {
            assert_eq!(files.len(), alone.len(), "{name}, {label}: other files");
            for ((file, got), (_, want)) in files.iter().zip(&alone) {
                assert!(
                    got == want,
                    "{name}, {label}: {file} differs from the run alone"
                );
            }
        }
        let _ = std::fs::remove_dir_all(&root);
    }
}

/// Every episode's row and every parameter's bits of `config`'s pretraining run stepped to its
/// end on `exec`.
fn stepped(config: &RunConfig, exec: Exec) -> (Vec<String>, Vec<u32>) {
    let method = config.method_row().unwrap();
    let (obs, act) = {
        let env = midl_agents::env::make(&config.env, Phase::Pretrain, false).unwrap();
        (env.spec().observation.dim(), env.spec().action.dim())
    };
    let seeds = midl_core::rng::Seeds::new(config.seed).child("backbone");
    let backbone = build_backbone(
        config,
        method,
        config.ensemble.num_members,
        obs,
        act,
        &seeds,
    )
    .unwrap();
    let mut trainer = Trainer::new(config, Phase::Pretrain, backbone).unwrap();
    trainer.set_exec(exec);
    while !trainer.is_done() {
        trainer.step().unwrap();
    }
    let rows = trainer.rows().iter().map(|r| r.to_csv()).collect();
    let mut bits = Vec::new();
    for (_, store) in trainer.backbone().stores() {
        for id in store.ids() {
            let v = store.value(id);
            for j in 0..v.ncols() {
                bits.extend((0..v.nrows()).map(|i| v[(i, j)].to_bits()));
            }
        }
    }
    (rows, bits)
}

#[test]
fn a_run_gives_the_same_bits_on_every_instruction_set_and_thread_count() {
    // Narrower than `told`: the portable kernel calls the C library's `fmaf` for every
    // multiply-add on a baseline x86-64 build, far slower than the vector kernels.
    let config = told_of(64, 32, 1);
    let want = stepped(&config, Exec::SEQ);
    for isa in Isa::ALL {
        let Ok(exec) = Exec::new(2).with_isa(isa) else {
            let _ = writeln!(
                std::io::stderr(),
                "note: this CPU cannot run the {isa} kernels; that path is not checked here"
            );
            continue;
        };
        let got = stepped(&config, exec);
        assert!(
            got.0 == want.0,
            "{isa}, two threads: the episodes' rows differ"
        );
        assert!(got.1 == want.1, "{isa}, two threads: the parameters differ");
    }
}
