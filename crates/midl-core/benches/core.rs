//! midl-core's benchmark cases at TD-MPC's shapes as MIDL configures it (paper Table 9): the
//! dynamics MLP `(50+6)->1024->1024->50` with ELU, trained with MSE and Adam.
//!
//! Every case lives in the criterion group `core` under the names `cargo xtask bench` expects and
//! that the PyTorch reference (`torch_core.py` in the shared bench folder) prints. Throughput is
//! the number of matmul FLOPs per call, so criterion's "elem/s" reads as FLOP/s.
//!
//! `MIDL_THREADS` (default 1) sets the threads faer may use.

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use faer::linalg::matmul::matmul;
use faer::Accum;
use midl_core::nn::{Init, Mlp, MlpConfig, MlpWorkspace};
use midl_core::optim::{Adam, AdamConfig};
use midl_core::rng::{fill_normal, Seeds};
use midl_core::{Mat, ParamStore, Tape, Var};

/// Input width: latent 50 plus action 6.
const IN: usize = 56;
/// Hidden width of TD-MPC's MLPs.
const HID: usize = 1024;
/// Output width: the next latent.
const OUT: usize = 50;

/// Threads from `MIDL_THREADS`, 1 when unset.
fn threads() -> usize {
    std::env::var("MIDL_THREADS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1)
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
    midl_core::set_threads(threads());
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
        let (x, y) = (randn(512, IN, &mut rng), randn(512, OUT, &mut rng));
        let mut tape = Tape::new();
        group.throughput(Throughput::Elements(step_flops(512)));
        group.bench_function("mlp_step_b512", |b| {
            b.iter(|| {
                tape.clear();
                let xv = tape.constant(x.as_ref());
                let yv = tape.constant(y.as_ref());
                let out = net.forward(&mut tape, &store, xv);
                let loss = mse(&mut tape, out, yv);
                tape.backward(loss);
                tape.accumulate_grads(&mut store);
                adam.step(&mut store);
                store.zero_grads();
                black_box(tape.scalar(loss))
            })
        });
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
        let (x, y) = (randn(512, IN, &mut rng), randn(512, OUT, &mut rng));
        let mut tape = Tape::new();
        group.throughput(Throughput::Elements(step_flops(512)));
        group.bench_function("ensemble4_step_b512", |b| {
            b.iter(|| {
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
                black_box(tape.scalar(loss))
            })
        });
    }

    // The forward pass alone at a planning batch, no tape.
    {
        let mut store = ParamStore::new();
        let net = Mlp::new(&mut store, "mlp", &cfg, &mut seeds.fork("init", 5));
        let x = randn(537, IN, &mut rng);
        let mut ws = MlpWorkspace::new();
        group.throughput(Throughput::Elements(forward_flops(537)));
        group.bench_function("mlp_forward_b537", |b| {
            b.iter(|| {
                let out = net.forward_inference(&store, x.as_ref(), &mut ws);
                black_box(out[(0, 0)])
            })
        });
    }

    // Plain products.
    for (m, k, n) in [(512, 1056, 1024), (512, 1024, 1024)] {
        let (a, bm) = (randn(m, k, &mut rng), randn(k, n, &mut rng));
        let mut out = Mat::<f32>::zeros(m, n);
        group.throughput(Throughput::Elements(2 * (m * k * n) as u64));
        group.bench_function(format!("matmul_{m}x{k}x{n}"), |b| {
            b.iter(|| {
                matmul(
                    out.as_mut(),
                    Accum::Replace,
                    a.as_ref(),
                    bm.as_ref(),
                    1.0,
                    midl_core::par(),
                );
                black_box(out[(0, 0)])
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_core);
criterion_main!(benches);
