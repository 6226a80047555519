//! Element-wise passes and Adam split over two threads give the same bits as on one.
//!
//! One test function: the thread count is process-wide, and tests in one binary run at once.

use midl_core::nn::{Mlp, MlpConfig, MlpWorkspace};
use midl_core::optim::{Adam, AdamConfig};
use midl_core::rng::Seeds;
use midl_core::{set_threads, Mat, ParamStore, Tape};

/// Values and gradients of a graph of element-wise ops (broadcasts both ways included) on a
/// 400 × 512 input (split in two: at least 2 × 2¹⁶ elements), and the parameters after three Adam steps, with `threads` threads.
fn run(threads: usize) -> Vec<u32> {
    set_threads(threads);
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
    let mut bits = Vec::new();
    for _ in 0..3 {
        let mut tape = Tape::<f32>::new();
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
            bits.extend(
                (0..v.ncols()).flat_map(|j| (0..v.nrows()).map(move |i| v[(i, j)].to_bits())),
            );
        }
        // A gradient for w as well, so that Adam updates a matrix big enough to split.
        let gw = Mat::from_fn(d, 256, |i, j| ((i + 3 * j) % 11) as f32 - 5.0);
        store.grad_mut(w).copy_from(gw.as_ref());
        adam.step(&mut store);
        store.zero_grads();
        let wv = store.value(w);
        bits.extend(
            (0..wv.ncols()).flat_map(|j| (0..wv.nrows()).map(move |i| wv[(i, j)].to_bits())),
        );
    }
    set_threads(1);
    bits
}

/// An MLP's no-tape forward pass (56 → 1024 → 1024 → 50, ELU) on a planning batch of 537.
fn forward(threads: usize) -> Mat<f32> {
    set_threads(threads);
    let mut store = ParamStore::<f32>::new();
    let mlp = Mlp::new(
        &mut store,
        "f",
        &MlpConfig::new(&[56, 1024, 1024, 50]),
        &mut Seeds::new(3).fork("init", 0),
    );
    let x = Mat::from_fn(537, 56, |i, j| ((i * 13 + j * 7) % 29) as f32 / 14.0 - 1.0);
    let mut ws = MlpWorkspace::new();
    let y = mlp
        .forward_inference(&store, x.as_ref(), &mut ws)
        .to_owned();
    set_threads(1);
    y
}

#[test]
fn elementwise_ops_and_adam_give_the_same_bits_on_two_threads() {
    let one = run(1);
    let two = run(2);
    assert_eq!(one.len(), two.len());
    let differ = one.iter().zip(&two).filter(|(a, b)| a != b).count();
    assert_eq!(differ, 0, "{differ} of {} values differ", one.len());

    // The no-tape forward pass splits its bias-and-activation passes too; its products of
    // column-major matrices (faer's, in column ranges) may round differently on two threads.
    let (one, two) = (forward(1), forward(2));
    assert_eq!(
        forward(2),
        two,
        "two threads: the same bits on a second run"
    );
    let worst = (0..50)
        .flat_map(|j| (0..537).map(move |i| (i, j)))
        .map(|(i, j)| (one[(i, j)] - two[(i, j)]).abs() / (1.0 + one[(i, j)].abs()))
        .fold(0.0f32, f32::max);
    assert!(
        worst < 1e-5,
        "forward_inference on 1 and 2 threads differs by {worst}"
    );
}
