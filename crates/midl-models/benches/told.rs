//! TOLD's benchmark cases at MIDL's Table 9 shapes, as the PyTorch reference
//! (`bench/torch_told.py` in the repository) times them: observations 24, actions 6, latent 50,
//! encoder 256, MLPs 1024, gate 256, batch 512, horizon 5.
//!
//! Criterion group `told`, with the reference's case names:
//!
//! - `told_update`: one TD-MPC update ([`Told::update`]) with a single dynamics model;
//! - `ensemble_update`: the same with 4 latent dynamics members and the gate, `skill`
//!   matching, each quarter of the batch from one skill (member k rolls out quarter k);
//! - `mppi_plan`: one plan call of midl-plan's [`Mppi`] from an encoded observation on the
//!   gated 4-member mixture (6 iterations, 512 sequences of which 24 follow the policy,
//!   horizon 5, 64 elites, temperature 0.5), the encoding included;
//! - `mppi_plan_single`: the same on the single dynamics model of `told_update`;
//! - `mppi_plan_top1`, `mppi_plan_top2`: `mppi_plan` with sparse gating
//!   ([`Told::set_plan_top_k`] 1 and 2): each rollout row steps through only its 1 or 2
//!   members of largest gate weight. The gate's last layer is drawn from N(0, 1) instead of
//!   zero, so that the rows spread over the members as a trained gate spreads them (a zero
//!   layer is uniform and routes every row to member 0). The reference times the same
//!   sparse plan in PyTorch under the same names; its dense `mppi_plan` is the figure the
//!   sparse plan replaces.
//!
//! `MIDL_THREADS` (default 1) sets the threads of the [`Exec`] handed to the model
//! ([`Told::set_exec`]), `MIDL_ISA` (`avx512`, `avx2` or `portable`; default the widest the CPU
//! has) the instruction set of midl's kernels. Before a case is timed, the bench checks that
//! its second call allocates nothing on the calling thread (with one thread; with more it
//! reports the count).

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use midl_core::alloc_count::{self, Counting};
use midl_core::rng::{fill_normal, uniform, Seeds};
use midl_core::Exec;
use midl_models::{
    EnsembleConfig, MatchingConfig, MatchingSettings, SequenceBatch, Told, ToldConfig,
};
use midl_plan::{Mode, Mppi, MppiConfig, Planner};

const OBS_DIM: usize = 24;
const ACTION_DIM: usize = 6;
const BATCH: usize = 512;
const HORIZON: usize = 5;
const N_EXPERTS: usize = 4;

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Calls `f` twice and panics if the second call allocates on this thread (with one thread;
/// with more, prints the count).
#[track_caller]
fn assert_steady<R>(case: &str, exec: Exec, mut f: impl FnMut() -> R) {
    black_box(f());
    let ((), n) = alloc_count::on_this_thread(|| {
        black_box(f());
    });
    if exec.threads() == 1 {
        assert_eq!(n, 0, "{case}: the second call allocated {n} times");
    } else if n > 0 {
        eprintln!(
            "{case}: {n} allocations per call with {} threads",
            exec.threads()
        );
    }
}

/// Threads from `MIDL_THREADS` (1 when unset) and the kernels' instruction set from `MIDL_ISA`
/// (`avx512`, `avx2` or `portable`; the widest this CPU has when unset).
fn exec() -> Exec {
    let exec = Exec::from_env().unwrap_or_else(|e| panic!("{e}"));
    eprintln!("{} thread(s), {} kernels", exec.threads(), exec.isa());
    exec
}

/// The reference's batch: standard normal observations, uniform actions in [-1, 1], standard
/// normal rewards; sequence `i` from skill `i / (B / 4)` (for the ensemble).
fn batch() -> SequenceBatch {
    let mut rng = Seeds::new(0).fork("data", 0);
    let mut b = SequenceBatch::zeros(HORIZON, BATCH, OBS_DIM, ACTION_DIM);
    for j in 0..OBS_DIM {
        fill_normal(b.obs.col_as_slice_mut(j), &mut rng);
    }
    for j in 0..ACTION_DIM {
        b.actions
            .col_as_slice_mut(j)
            .iter_mut()
            .for_each(|x| *x = uniform(&mut rng, -1.0, 1.0));
    }
    fill_normal(&mut b.rewards, &mut rng);
    b.skills = (0..BATCH).map(|i| i / (BATCH / N_EXPERTS)).collect();
    b
}

/// The paper's TOLD ([`ToldConfig::paper`], [`EnsembleConfig::told`]) with `members` latent
/// members and `skill` matching, running as `exec` says.
fn paper_told(members: usize, exec: Exec) -> Told {
    let ensemble = EnsembleConfig {
        num_members: members,
        ..EnsembleConfig::told()
    };
    let mut told = Told::new(
        &ToldConfig::paper(),
        &ensemble,
        MatchingConfig::Skill,
        &MatchingSettings::default(),
        OBS_DIM,
        ACTION_DIM,
        &Seeds::new(0),
    )
    .expect("paper config");
    told.set_exec(exec);
    told
}

fn bench_told(c: &mut Criterion) {
    let exec = exec();
    let mut group = c.benchmark_group("told");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(3))
        .measurement_time(Duration::from_secs(15));
    for (case, members) in [("told_update", 1), ("ensemble_update", N_EXPERTS)] {
        let mut data = batch();
        if members == 1 {
            data.skills.fill(0);
        }
        let mut told = paper_told(members, exec);
        let mut rng = Seeds::new(0).fork("noise", 0);
        let mut update = || told.update(&data, &mut rng).expect("finite losses");
        assert_steady(case, exec, &mut update);
        group.bench_function(case, |b| b.iter(&mut update));
    }

    // Planning: 488 Gaussian sequences plus int(mixture_coef · 488) = 24 policy sequences,
    // 512 in all, as the reference's GAUSSIAN and PI_TRAJS.
    let mppi_cfg = MppiConfig {
        num_samples: 488,
        mixture_coef: 24.5 / 488.0,
        ..MppiConfig::tdmpc()
    };
    assert_eq!(mppi_cfg.num_pi_trajs(), 24);
    let mut rng = Seeds::new(0).fork("obs", 0);
    let mut obs = midl_core::Mat::zeros(1, OBS_DIM);
    for j in 0..OBS_DIM {
        obs[(0, j)] = midl_core::rng::standard_normal(&mut rng);
    }
    for (case, members, top_k) in [
        ("mppi_plan", N_EXPERTS, None),
        ("mppi_plan_single", 1, None),
        ("mppi_plan_top1", N_EXPERTS, Some(1)),
        ("mppi_plan_top2", N_EXPERTS, Some(2)),
    ] {
        let mut told = paper_told(members, exec);
        if top_k.is_some() {
            let id = told.store().id("gate.2.weight").expect("a gated TOLD");
            let mut rng = Seeds::new(0).fork("gate", 0);
            let w = told.store_mut().value_mut(id);
            for j in 0..w.ncols() {
                fill_normal(w.col_as_slice_mut(j), &mut rng);
            }
            told.set_plan_top_k(top_k).expect("k within the members");
        }
        let latent = told.latent_dim();
        let mut mppi = Mppi::new(mppi_cfg.clone(), latent, ACTION_DIM).expect("config");
        let mut z = midl_core::Mat::zeros(1, latent);
        let mut state = vec![0.0f32; latent];
        let mut action = vec![0.0f32; ACTION_DIM];
        let mut rng = Seeds::new(0).fork("plan", 0);
        let mut plan = || {
            // The first call of an episode, as the reference's (no warm start).
            mppi.reset();
            told.encode(obs.as_ref(), z.as_mut());
            for (j, s) in state.iter_mut().enumerate() {
                *s = z[(0, j)];
            }
            mppi.plan(&state, &mut told, &mut rng, Mode::Train, &mut action)
                .expect("a plan");
            action[0]
        };
        assert_steady(case, exec, &mut plan);
        group.bench_function(case, |b| b.iter(&mut plan));
    }
    group.finish();
}

criterion_group!(benches, bench_told);
criterion_main!(benches);
