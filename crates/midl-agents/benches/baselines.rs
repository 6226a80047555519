//! The model-free baselines at URLB's sizes, as the PyTorch reference
//! (`bench/torch_baselines.py` in the repository) times them: walker's observations (24) and
//! actions (6), batch 1024, hidden 1024 (URLB `agent/ddpg.yaml`), every reward's networks at
//! [`RewardSettings::urlb`].
//!
//! Criterion group `baselines`, with the reference's case names:
//!
//! - `ddpg_update`: one [`Ddpg::update`] (critic step, actor step, target update) on a batch
//!   of 3-step transitions without skills (URLB's `DDPGAgent.update` after sampling);
//! - `ddpg_update_sf`: the same with APS's successor-feature critic and 10-dim task vectors;
//! - `<reward>_update_reward` for `disagreement`, `icm`, `rnd`, `apt`, `diayn`, `aps`, `cic`,
//!   `smm`: the reward's representation step on the batch, then its reward of the batch, what
//!   each URLB agent does before its DDPG step.
//!
//! `MIDL_THREADS` (default 1) sets the threads and `MIDL_ISA` (`avx512`, `avx2` or `portable`;
//! default the widest the CPU has) the kernels, handed to the agent and the rewards as an
//! [`Exec`]. Before a case is timed, the bench checks that its second call allocates nothing on
//! the calling thread (with one thread).

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use midl_agents::{Ddpg, DdpgConfig};
use midl_core::alloc_count::{self, Counting};
use midl_core::rng::{fill_normal, uniform, Seeds};
use midl_core::Exec;
use midl_models::{Batch, RewardConfig, RewardSettings, SkillPrior, TransitionScores};

const OBS_DIM: usize = 24;
const ACTION_DIM: usize = 6;
const BATCH: usize = 1024;

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Calls `f` twice and panics if the second call allocates on this thread (with one thread).
#[track_caller]
fn assert_steady<R>(exec: Exec, case: &str, mut f: impl FnMut() -> R) {
    black_box(f());
    let ((), n) = alloc_count::on_this_thread(|| {
        black_box(f());
    });
    if exec.threads() == 1 {
        assert_eq!(n, 0, "{case}: the second call allocated {n} times");
    }
}

fn exec() -> Exec {
    let exec = Exec::from_env().unwrap_or_else(|e| panic!("{e}"));
    eprintln!("{} thread(s), {} kernels", exec.threads(), exec.isa());
    exec
}

/// The reference's batch: standard normal observations, uniform actions in [-1, 1], skill
/// vectors drawn from `prior` (none without).
fn batch(prior: Option<SkillPrior>) -> Batch {
    let mut rng = Seeds::new(0).fork("data", 0);
    let dim = prior.map_or(0, SkillPrior::dim);
    let mut b = Batch::with_skill_dim(BATCH, OBS_DIM, ACTION_DIM, dim);
    for j in 0..OBS_DIM {
        fill_normal(b.s.col_as_slice_mut(j), &mut rng);
        fill_normal(b.s_next.col_as_slice_mut(j), &mut rng);
    }
    for j in 0..ACTION_DIM {
        b.a.col_as_slice_mut(j)
            .iter_mut()
            .for_each(|x| *x = uniform(&mut rng, -1.0, 1.0));
    }
    if let Some(p) = prior {
        let mut v = vec![0.0f32; dim];
        for i in 0..BATCH {
            p.draw(&mut rng, &mut v);
            for (k, &x) in v.iter().enumerate() {
                b.skill[(i, k)] = x;
            }
        }
    }
    b
}

fn bench_baselines(c: &mut Criterion) {
    let exec = exec();
    let mut group = c.benchmark_group("baselines");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(3))
        .measurement_time(Duration::from_secs(10));
    let urlb = DdpgConfig {
        hidden_dim: 1024,
        lr: 1e-4,
        discount: 0.99,
        nstep: 3,
        ..DdpgConfig::default()
    };
    for (case, prior, sf) in [
        ("ddpg_update", None, false),
        ("ddpg_update_sf", Some(SkillPrior::Sphere(10)), true),
    ] {
        let data = batch(prior);
        let mut rng = Seeds::new(0).fork("noise", 0);
        let mut reward = vec![0.0f32; BATCH];
        fill_normal(&mut reward, &mut rng);
        let discount = vec![0.99f32.powi(3); BATCH];
        let mut agent = Ddpg::new(
            urlb.clone(),
            OBS_DIM,
            ACTION_DIM,
            data.skill_dim(),
            sf,
            1.0,
            &mut Seeds::new(0).fork("agent", 0),
        );
        agent.set_exec(exec);
        let mut update = || {
            agent
                .update(&data, &reward, &discount, &mut rng)
                .expect("finite losses")
        };
        assert_steady(exec, case, &mut update);
        group.bench_function(case, |b| b.iter(&mut update));
    }
    let settings = RewardSettings::urlb();
    let scores = TransitionScores::new();
    for (name, kind) in [
        ("disagreement", RewardConfig::Disagreement),
        ("icm", RewardConfig::Icm),
        ("rnd", RewardConfig::Rnd),
        ("apt", RewardConfig::Apt),
        ("diayn", RewardConfig::Diayn),
        ("aps", RewardConfig::Aps),
        ("cic", RewardConfig::Cic),
        ("smm", RewardConfig::Smm),
    ] {
        let case = format!("{name}_update_reward");
        let mut reward = kind
            .build::<f32>(&settings, OBS_DIM, ACTION_DIM, 0, &Seeds::new(0))
            .expect("URLB's settings");
        reward.set_exec(exec);
        let data = batch(reward.skills().map(|s| s.prior));
        let mut out = vec![0.0f32; BATCH];
        let mut rng = Seeds::new(0).fork("noise", 0);
        let mut step = || {
            reward.update(&data, &mut rng).expect("a finite loss");
            reward
                .reward(&scores, &data, &mut out)
                .expect("finite rewards");
            out[0]
        };
        assert_steady(exec, &case, &mut step);
        group.bench_function(case.as_str(), |b| b.iter(&mut step));
    }
    group.finish();
}

criterion_group!(benches, bench_baselines);
criterion_main!(benches);
