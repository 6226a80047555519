//! midl-core's benchmark cases at TD-MPC's shapes as MIDL configures it (paper Table 9): the
//! dynamics MLP `(50+6)->1024->1024->50` with ELU, trained with MSE and Adam.
//!
//! Every case lives in the criterion group `core` under the names `cargo xtask bench` expects and
//! that the PyTorch reference (`bench/torch_core.py` in the repository) prints. Throughput is
//! the number of matmul FLOPs per call, so criterion's "elem/s" reads as FLOP/s.
//!
//! `MIDL_THREADS` (default 1) sets the threads of the [`Exec`] handed to the tapes, workspaces,
//! optimisers and products, `MIDL_ISA` (`avx512`, `avx2` or `portable`; default the widest
//! the CPU has) the instruction set of midl's kernels, so that the AVX2 kernel can be timed on
//! an AVX-512 CPU. The `matmul_*` cases call midl's `gemm::matmul`; the `faer_matmul_*` cases
//! call faer directly (on more threads, with faer's own parallelism), for comparison.
//!
//! Before a case is timed, the bench checks that its second call allocates nothing on the
//! calling thread (what the tape, `Mlp` and `Adam` promise) and stops with an error otherwise.
//! With more than one thread it only reports the count: faer's parallel products allocate a few
//! job records per call in its thread pool (about five per product, measured); midl's own
//! kernel allocates nothing on any thread (`tests/gemm_alloc.rs`).

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use faer::Accum;
use midl_core::alloc_count::{self, Counting};
use midl_core::gemm::matmul;
use midl_core::nn::{Init, Mlp, MlpConfig, MlpWorkspace};
use midl_core::optim::{Adam, AdamConfig};
use midl_core::rng::{fill_normal, Seeds};
use midl_core::{Exec, Mat, ParamStore, Tape, Var};

/// Input width: latent 50 plus action 6.
const IN: usize = 56;
/// Hidden width of TD-MPC's MLPs.
const HID: usize = 1024;
/// Output width: the next latent.
const OUT: usize = 50;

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

/// A `(rows, cols)` matrix of standard normal draws, as `torch.randn`.
fn randn(rows: usize, cols: usize, rng: &mut impl rand::RngCore) -> Mat<f32> {
    let mut m = Mat::zeros(rows, cols);
    for j in 0..cols {
        fill_normal(m.col_as_slice_mut(j), rng);
    }
    m
}

/// The dynamics MLP with ELU and PyTorch's default initialisation, as the reference builds it.
fn dynamics_config() -> MlpConfig {
    MlpConfig {
        init: Init::TorchDefault,
        ..MlpConfig::new(&[IN, HID, HID, OUT])
    }
}

/// Matmul FLOPs of one forward pass at `batch` rows.
fn forward_flops(batch: usize) -> u64 {
    2 * batch as u64 * (IN * HID + HID * HID + HID * OUT) as u64
}

/// Matmul FLOPs of forward + backward: every weight gradient, every input gradient but the
/// first layer's.
fn step_flops(batch: usize) -> u64 {
    forward_flops(batch) * 2 + 2 * batch as u64 * (HID * HID + HID * OUT) as u64
}

/// `mean((y − target)²)`, PyTorch's `mse_loss`.
fn mse(tape: &mut Tape<f32>, y: Var, target: Var) -> Var {
    let d = tape.sub(y, target);
    let s = tape.square(d);
    tape.mean(s)
}

fn bench_core(c: &mut Criterion) {
    let exec = exec();
    let seeds = Seeds::new(0);
    let mut rng = seeds.fork("data", 0);
    let cfg = dynamics_config();
    let mut group = c.benchmark_group("core");
    group
        .sample_size(20)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(4));

    // One MLP, batch 512.
    {
        let mut store = ParamStore::new();
        let net = Mlp::new(&mut store, "mlp", &cfg, &mut seeds.fork("init", 0));
        let mut adam = Adam::new(&store, AdamConfig::default());
        adam.set_exec(exec);
        let (x, y) = (randn(512, IN, &mut rng), randn(512, OUT, &mut rng));
        let mut tape = Tape::with_exec(exec);
        group.throughput(Throughput::Elements(step_flops(512)));
        let mut step = || {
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
        };
        assert_steady("mlp_step_b512", exec, &mut step);
        group.bench_function("mlp_step_b512", |b| b.iter(&mut step));
    }

    // Four MLPs, each on its own 128 rows, one Adam step over all of them.
    {
        let mut store = ParamStore::new();
        let nets: Vec<Mlp> = (0..4u64)
            .map(|k| {
                Mlp::new(
                    &mut store,
                    &format!("member{k}"),
                    &cfg,
                    &mut seeds.fork("init", 1 + k),
                )
            })
            .collect();
        let mut adam = Adam::new(&store, AdamConfig::default());
        adam.set_exec(exec);
        let (x, y) = (randn(512, IN, &mut rng), randn(512, OUT, &mut rng));
        let mut tape = Tape::with_exec(exec);
        group.throughput(Throughput::Elements(step_flops(512)));
        let mut step = || {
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
            let loss = total.expect("four members");
            tape.backward(loss);
            tape.accumulate_grads(&mut store);
            adam.step(&mut store);
            store.zero_grads();
            tape.scalar(loss)
        };
        assert_steady("ensemble4_step_b512", exec, &mut step);
        group.bench_function("ensemble4_step_b512", |b| b.iter(&mut step));
    }

    // The forward pass alone at a planning batch, no tape.
    {
        let mut store = ParamStore::new();
        let net = Mlp::new(&mut store, "mlp", &cfg, &mut seeds.fork("init", 5));
        let x = randn(537, IN, &mut rng);
        let mut ws = MlpWorkspace::with_exec(exec);
        group.throughput(Throughput::Elements(forward_flops(537)));
        let mut forward = || net.forward_inference(&store, x.as_ref(), &mut ws)[(0, 0)];
        assert_steady("mlp_forward_b537", exec, &mut forward);
        group.bench_function("mlp_forward_b537", |b| b.iter(&mut forward));
    }

    // Plain products, midl's (`gemm::matmul`) and, for comparison, faer's own.
    for (m, k, n) in [(512, 1056, 1024), (512, 1024, 1024)] {
        let (a, bm) = (randn(m, k, &mut rng), randn(k, n, &mut rng));
        let mut out = Mat::<f32>::zeros(m, n);
        group.throughput(Throughput::Elements(2 * (m * k * n) as u64));
        for faer_only in [false, true] {
            let mut product = || {
                let (dst, lhs, rhs) = (out.as_mut(), a.as_ref(), bm.as_ref());
                if faer_only {
                    let par = exec.faer_par();
                    faer::linalg::matmul::matmul(dst, Accum::Replace, lhs, rhs, 1.0, par);
                } else {
                    matmul(dst, Accum::Replace, lhs, rhs, 1.0, exec);
                }
                out[(0, 0)]
            };
            let case = format!("{}matmul_{m}x{k}x{n}", if faer_only { "faer_" } else { "" });
            assert_steady(&case, exec, &mut product);
            group.bench_function(case, |b| b.iter(&mut product));
        }
    }
    group.finish();
}

criterion_group!(benches, bench_core);
criterion_main!(benches);
