//! CPU time per call of the benchmark cases of `midl-core/benches/core.rs` and
//! `benches/told.rs` (the same shapes and seeds), for machines shared with other work, where
//! wall-clock times move with the load: the process's CPU time, read from
//! `/proc/self/task/*/schedstat` (Linux), around calls repeated until 200 ms of CPU time have
//! passed; each case prints the median over its samples.
//!
//! `MIDL_THREADS` (default 1) and `MIDL_ISA` (`avx512`, `avx2` or `portable`; default the widest
//! the CPU has) set the [`Exec`]; `CASES` (comma-separated name prefixes) picks cases.
//!
//! ```text
//! MIDL_ISA=avx2 cargo run --release -p midl-models --example cpu_time
//! ```

use faer::Accum;
use midl_core::gemm::matmul;
use midl_core::nn::{Init, Mlp, MlpConfig, MlpWorkspace};
use midl_core::optim::{Adam, AdamConfig};
use midl_core::rng::{fill_normal, uniform, Seeds};
use midl_core::{Exec, Mat, ParamStore, Tape, Var};
use midl_models::{
    EnsembleConfig, MatchingConfig, MatchingSettings, SequenceBatch, Told, ToldConfig,
};
use midl_plan::{Mode, Mppi, MppiConfig, Planner};
use std::time::Instant;

/// Nanoseconds on a CPU, summed over the process's threads.
fn cpu_ns() -> u64 {
    let mut t = 0;
    for e in std::fs::read_dir("/proc/self/task").unwrap() {
        let p = e.unwrap().path().join("schedstat");
        if let Ok(s) = std::fs::read_to_string(p) {
            t += s.split_whitespace().next().unwrap().parse::<u64>().unwrap();
        }
    }
    t
}

/// The paper's TOLD ([`ToldConfig::paper`], [`EnsembleConfig::told`]) with `members` latent
/// members and `skill` matching, as `benches/told.rs` builds it, running as `exec` says.
fn paper_told(members: usize, obs_dim: usize, action_dim: usize, exec: Exec) -> Told {
    let ensemble = EnsembleConfig {
        num_members: members,
        ..EnsembleConfig::told()
    };
    let mut told = Told::new(
        &ToldConfig::paper(),
        &ensemble,
        MatchingConfig::Skill,
        &MatchingSettings::default(),
        obs_dim,
        action_dim,
        &Seeds::new(0),
    )
    .unwrap();
    told.set_exec(exec);
    told
}

/// A `(r, c)` matrix of standard normal draws.
fn randn(r: usize, c: usize, rng: &mut impl rand::RngCore) -> Mat<f32> {
    let mut m = Mat::zeros(r, c);
    for j in 0..c {
        fill_normal(m.col_as_slice_mut(j), rng);
    }
    m
}

/// `mean((y − t)²)`.
fn mse(tape: &mut Tape<f32>, y: Var, t: Var) -> Var {
    let d = tape.sub(y, t);
    let s = tape.square(d);
    tape.mean(s)
}

/// Prints the median CPU and wall time per call of `f` over `iters` samples.
fn time(case: &str, iters: usize, mut f: impl FnMut() -> f32) {
    f();
    f();
    let mut cpu = Vec::new();
    let mut wall = Vec::new();
    for _ in 0..iters {
        // Calls until 200 ms of CPU time have passed: the scheduler's accounting moves in ticks.
        let (c0, w0) = (cpu_ns(), Instant::now());
        let mut calls = 0;
        while cpu_ns() - c0 < 200_000_000 || calls == 0 {
            std::hint::black_box(f());
            calls += 1;
        }
        cpu.push((cpu_ns() - c0) as f64 / 1e6 / calls as f64);
        wall.push(w0.elapsed().as_secs_f64() * 1e3 / calls as f64);
    }
    cpu.sort_by(f64::total_cmp);
    wall.sort_by(f64::total_cmp);
    println!(
        "{case} cpu_ms {:.3} wall_ms {:.3} cpu_min {:.3}",
        cpu[iters / 2],
        wall[iters / 2],
        cpu[0]
    );
}

fn main() {
    let exec = Exec::from_env().unwrap_or_else(|e| panic!("{e}"));
    eprintln!("{} thread(s), {} kernels", exec.threads(), exec.isa());
    let only = std::env::var("CASES").unwrap_or_default();
    let want = |c: &str| only.is_empty() || only.split(',').any(|o| c.starts_with(o));
    let seeds = Seeds::new(0);
    let mut rng = seeds.fork("data", 0);
    let cfg = MlpConfig {
        init: Init::TorchDefault,
        ..MlpConfig::new(&[56, 1024, 1024, 50])
    };
    if want("mlp_step") {
        let mut store = ParamStore::new();
        let net = Mlp::new(&mut store, "mlp", &cfg, &mut seeds.fork("init", 0));
        let mut adam = Adam::new(&store, AdamConfig::default());
        adam.set_exec(exec);
        let (x, y) = (randn(512, 56, &mut rng), randn(512, 50, &mut rng));
        let mut tape = Tape::with_exec(exec);
        time("mlp_step_b512", 15, || {
            tape.clear();
            let xv = tape.constant(x.as_ref());
            let yv = tape.constant(y.as_ref());
            let out = net.forward(&mut tape, &store, xv);
            let loss = mse(&mut tape, out, yv);
            tape.backward(loss);
            tape.accumulate_grads(&mut store);
            adam.step(&mut store);
            store.zero_grads();
            tape.scalar(loss)
        });
    }
    if want("ensemble4") {
        let mut store = ParamStore::new();
        let nets: Vec<Mlp> = (0..4u64)
            .map(|k| {
                Mlp::new(
                    &mut store,
                    &format!("m{k}"),
                    &cfg,
                    &mut seeds.fork("init", 1 + k),
                )
            })
            .collect();
        let mut adam = Adam::new(&store, AdamConfig::default());
        adam.set_exec(exec);
        let (x, y) = (randn(512, 56, &mut rng), randn(512, 50, &mut rng));
        let mut tape = Tape::with_exec(exec);
        time("ensemble4_step_b512", 15, || {
            tape.clear();
            let mut total = None;
            for (k, net) in nets.iter().enumerate() {
                let xv = tape.constant(x.as_ref().subrows(128 * k, 128));
                let yv = tape.constant(y.as_ref().subrows(128 * k, 128));
                let out = net.forward(&mut tape, &store, xv);
                let l = mse(&mut tape, out, yv);
                total = Some(match total {
                    None => l,
                    Some(t) => tape.add(t, l),
                });
            }
            let loss = total.unwrap();
            tape.backward(loss);
            tape.accumulate_grads(&mut store);
            adam.step(&mut store);
            store.zero_grads();
            tape.scalar(loss)
        });
    }
    if want("mlp_forward") {
        let mut store = ParamStore::new();
        let net = Mlp::new(&mut store, "mlp", &cfg, &mut seeds.fork("init", 5));
        let x = randn(537, 56, &mut rng);
        let mut ws = MlpWorkspace::with_exec(exec);
        time("mlp_forward_b537", 25, || {
            net.forward_inference(&store, x.as_ref(), &mut ws)[(0, 0)]
        });
    }
    if want("matmul") {
        for (m, k, n) in [(512, 1056, 1024), (512, 1024, 1024)] {
            let (a, b) = (randn(m, k, &mut rng), randn(k, n, &mut rng));
            let mut out = Mat::<f32>::zeros(m, n);
            time(&format!("matmul_{m}x{k}x{n}"), 25, || {
                matmul(
                    out.as_mut(),
                    Accum::Replace,
                    a.as_ref(),
                    b.as_ref(),
                    1.0,
                    exec,
                );
                out[(0, 0)]
            });
        }
    }
    let (od, ad, bs, h) = (24, 6, 512, 5);
    let batch = || {
        let mut rng = Seeds::new(0).fork("data", 0);
        let mut b = SequenceBatch::zeros(h, bs, od, ad);
        for j in 0..od {
            fill_normal(b.obs.col_as_slice_mut(j), &mut rng);
        }
        for j in 0..ad {
            b.actions
                .col_as_slice_mut(j)
                .iter_mut()
                .for_each(|x| *x = uniform(&mut rng, -1.0, 1.0));
        }
        fill_normal(&mut b.rewards, &mut rng);
        b.skills = (0..bs).map(|i| i / (bs / 4)).collect();
        b
    };
    for (case, members) in [("told_update", 1), ("ensemble_update", 4)] {
        if !want(case) {
            continue;
        }
        let mut data = batch();
        if members == 1 {
            data.skills.fill(0);
        }
        let mut told = paper_told(members, od, ad, exec);
        let mut rng = Seeds::new(0).fork("noise", 0);
        time(case, 7, || {
            told.update(&data, &mut rng).unwrap();
            0.0
        });
    }
    let mppi_cfg = MppiConfig {
        num_samples: 488,
        mixture_coef: 24.5 / 488.0,
        ..MppiConfig::tdmpc()
    };
    let mut orng = Seeds::new(0).fork("obs", 0);
    let mut obs = Mat::zeros(1, od);
    for j in 0..od {
        obs[(0, j)] = midl_core::rng::standard_normal(&mut orng);
    }
    for (case, members) in [("mppi_plan", 4), ("mppi_plan_single", 1)] {
        if !want(case) {
            continue;
        }
        let mut told = paper_told(members, od, ad, exec);
        let latent = told.latent_dim();
        let mut mppi = Mppi::new(mppi_cfg.clone(), latent, ad).unwrap();
        let mut z = Mat::zeros(1, latent);
        let mut state = vec![0.0f32; latent];
        let mut action = vec![0.0f32; ad];
        let mut rng = Seeds::new(0).fork("plan", 0);
        time(case, 7, || {
            mppi.reset();
            told.encode(obs.as_ref(), z.as_mut());
            for (j, s) in state.iter_mut().enumerate() {
                *s = z[(0, j)];
            }
            mppi.plan(&state, &mut told, &mut rng, Mode::Train, &mut action)
                .unwrap();
            action[0]
        });
    }
}
