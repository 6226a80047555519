//! Threads and instruction sets are arguments ([`Exec`]), not process-wide settings:
//! element-wise passes, Adam and the products split over two threads give the same bits as on
//! one; two runs on two OS threads at the same time, each with its own thread count, give the
//! bits each gives alone; and a short training run gives the same bits on every instruction
//! set this CPU runs (it says so on stderr when one cannot run here).

use std::io::Write;
use std::sync::Barrier;

use midl_core::nn::{Mlp, MlpConfig, MlpWorkspace};
use midl_core::optim::{Adam, AdamConfig};
use midl_core::rng::{fill_normal, Seeds};
use midl_core::{Exec, Isa, Mat, ParamStore, Tape};

/// The bits of `m`, column by column.
fn bits_of(m: &Mat<f32>) -> impl Iterator<Item = u32> + '_ {
    (0..m.ncols()).flat_map(move |j| (0..m.nrows()).map(move |i| m[(i, j)].to_bits()))
}

/// Values and gradients of a graph of element-wise ops (broadcasts both ways included) on a
/// 400 × 512 input (split in two: at least 2 × 2¹⁶ elements), and the parameters after three
/// Adam steps, on `exec`.
fn elementwise(exec: Exec) -> Vec<u32> {
    let (n, d) = (400, 512);
    let mut store = ParamStore::<f32>::new();
    let bias = store.add("bias", Mat::from_fn(1, d, |_, j| (j as f32 * 0.37).sin()));
    let w = store.add(
        "w",
        Mat::from_fn(d, 256, |i, j| ((i * 7 + j * 13) % 17) as f32 / 17.0 - 0.5),
    );
    let data = Mat::from_fn(n, d, |i, j| ((i * 31 + j * 11) % 97) as f32 / 24.0 - 2.0);
    let column = Mat::from_fn(n, 1, |i, _| 0.5 + (i % 5) as f32 * 0.25);
    let mut adam = Adam::new(&store, AdamConfig::default());
    adam.set_exec(exec);
    let mut bits = Vec::new();
    for _ in 0..3 {
        let mut tape = Tape::<f32>::with_exec(exec);
        let x = tape.input(data.as_ref());
        let c = tape.input(column.as_ref());
        let b = tape.param(&store, bias);
        let h = tape.add_bias(x, b);
        let e = tape.elu(h, 1.0);
        let s = tape.sigmoid(x);
        let q = tape.div(e, c);
        let m = tape.mul(q, s);
        let t = tape.tanh(m);
        let r = tape.sub(t, b);
        let mx = tape.max(r, x);
        let sq = tape.square(mx);
        let loss = tape.mean(sq);
        tape.backward(loss);
        tape.accumulate_grads(&mut store);
        for v in [
            tape.value(mx),
            tape.grad(x).unwrap(),
            tape.grad(c).unwrap(),
            store.grad(bias),
        ] {
            bits.extend(bits_of(v));
        }
        // A gradient for w as well, so that Adam updates a matrix big enough to split.
        let gw = Mat::from_fn(d, 256, |i, j| ((i + 3 * j) % 11) as f32 - 5.0);
        store.grad_mut(w).copy_from(gw.as_ref());
        adam.step(&mut store);
        store.zero_grads();
        bits.extend(bits_of(store.value(w)));
    }
    bits
}

/// An MLP's no-tape forward pass (56 → 1024 → 1024 → 50, ELU) on a planning batch of 537.
fn forward(exec: Exec) -> Mat<f32> {
    let mut store = ParamStore::<f32>::new();
    let mlp = Mlp::new(
        &mut store,
        "f",
        &MlpConfig::new(&[56, 1024, 1024, 50]),
        &mut Seeds::new(3).fork("init", 0),
    );
    let x = Mat::from_fn(537, 56, |i, j| ((i * 13 + j * 7) % 29) as f32 / 14.0 - 1.0);
    let mut ws = MlpWorkspace::with_exec(exec);
    mlp.forward_inference(&store, x.as_ref(), &mut ws)
        .to_owned()
}

/// A short MLP regression (20 → 256 → 256 → 8, layer norm and ELU, batch 512, five Adam
/// steps) from `seed`, its loss a mean squared error plus terms through a log-softmax, a
/// softmax and a logsumexp: the bits of every parameter at the end, and of the forward pass
/// without a tape.
fn training(exec: Exec, seed: u64) -> Vec<u32> {
    let seeds = Seeds::new(seed);
    let mut store = ParamStore::<f32>::new();
    let cfg = MlpConfig {
        layer_norm: true,
        ..MlpConfig::new(&[20, 256, 256, 8])
    };
    let mlp = Mlp::new(&mut store, "mlp", &cfg, &mut seeds.fork("init", 0));
    let mut rng = seeds.fork("data", 0);
    let mut randn = |rows: usize, cols: usize| {
        let mut m = Mat::<f32>::zeros(rows, cols);
        for j in 0..cols {
            fill_normal(m.col_as_slice_mut(j), &mut rng);
        }
        m
    };
    let (x, y) = (randn(512, 20), randn(512, 8));
    let mut adam = Adam::new(&store, AdamConfig::default());
    adam.set_exec(exec);
    let mut tape = Tape::with_exec(exec);
    for _ in 0..5 {
        tape.clear();
        store.zero_grads();
        let xv = tape.constant(x.as_ref());
        let yv = tape.constant(y.as_ref());
        let out = mlp.forward(&mut tape, &store, xv);
        let d = tape.sub(out, yv);
        let sq = tape.square(d);
        let mse = tape.mean(sq);
        let ls = tape.log_softmax(out);
        let p = tape.softmax(yv);
        let ce = tape.mul(ls, p);
        let ce = tape.mean(ce);
        let lse = tape.logsumexp(out);
        let lse = tape.row_mean(lse);
        let lse = tape.mean(lse);
        let extra = tape.sub(lse, ce);
        let extra = tape.scale(extra, 0.1);
        let loss = tape.add(mse, extra);
        tape.backward(loss);
        tape.accumulate_grads(&mut store);
        adam.step(&mut store);
    }
    let mut bits: Vec<u32> = store
        .ids()
        .flat_map(|id| bits_of(store.value(id)).collect::<Vec<_>>())
        .collect();
    let mut ws = MlpWorkspace::with_exec(exec);
    bits.extend(bits_of(
        &mlp.forward_inference(&store, x.as_ref(), &mut ws)
            .to_owned(),
    ));
    bits
}

/// How many of `a` and `b` differ (their lengths must match).
fn differ(a: &[u32], b: &[u32]) -> usize {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).filter(|(a, b)| a != b).count()
}

#[test]
fn elementwise_ops_and_adam_give_the_same_bits_on_two_threads() {
    let one = elementwise(Exec::SEQ);
    let two = elementwise(Exec::new(2));
    let n = differ(&one, &two);
    assert_eq!(n, 0, "{n} of {} values differ", one.len());

    // The no-tape forward pass splits its products and its bias-and-activation passes too.
    let (one, two) = (forward(Exec::SEQ), forward(Exec::new(2)));
    assert!(one == two, "forward_inference: 1 and 2 threads differ");
    assert!(
        forward(Exec::new(2)) == two,
        "two threads: the same bits on a second run"
    );
}

#[test]
fn a_training_run_gives_the_same_bits_on_every_instruction_set_and_thread_count() {
    let want = training(Exec::SEQ.with_isa(Isa::Portable).expect("portable"), 3);
    for isa in Isa::ALL {
        let Ok(exec) = Exec::SEQ.with_isa(isa) else {
            let _ = writeln!(
                std::io::stderr(),
                "threads tests: this CPU has no {isa}: midl's {isa} kernels were NOT exercised"
            );
            continue;
        };
        for threads in [1, 2] {
            let got = training(exec.with_threads(threads), 3);
            let n = differ(&want, &got);
            assert_eq!(
                n,
                0,
                "{isa} on {threads} threads: {n} of {} values differ from portable on one",
                want.len()
            );
        }
    }
}

#[test]
fn two_runs_at_once_with_different_thread_counts_give_their_own_bits() {
    let (one, two) = (Exec::SEQ, Exec::new(2));
    let alone = [training(one, 1), training(two, 2)];
    assert!(
        training(two, 1) == alone[0],
        "one run on 1 and 2 threads differs"
    );
    // Both runs start together and each repeats its loop, so that they overlap throughout.
    let start = Barrier::new(2);
    let together: Vec<Vec<Vec<u32>>> = std::thread::scope(|s| {
        let runs = [(one, 1), (two, 2)].map(|(exec, seed)| {
            let start = &start;
            s.spawn(move || {
                start.wait();
                (0..3).map(|_| training(exec, seed)).collect::<Vec<_>>()
            })
        });
        runs.map(|r| r.join().expect("a run panicked")).into()
    });
    for (k, (alone, runs)) in alone.iter().zip(&together).enumerate() {
        for (r, bits) in runs.iter().enumerate() {
            let n = differ(alone, bits);
            assert_eq!(
                n,
                0,
                "run {k} ({} threads), repeat {r}: {n} of {} values differ from the run alone",
                k + 1,
                alone.len()
            );
        }
    }
}
