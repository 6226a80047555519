//! Hand-computed values for a few tape ops (the exhaustive checks are in `grad.rs`).

use midl_core::{Mat, ParamStore, Tape};

#[test]
fn matmul_t_bias_and_mse_match_hand_values() {
    let mut store = ParamStore::<f64>::new();
    // w is [out, in] = (1, 2), as nn.Linear stores it.
    let w = store.add("w", Mat::from_fn(1, 2, |_, j| [2.0, -1.0][j]));
    let b = store.add("b", Mat::from_fn(1, 1, |_, _| 0.5));
    let mut tape = Tape::new();
    let x = tape.constant(Mat::from_fn(2, 2, |i, j| [[1.0, 2.0], [3.0, 4.0]][i][j]).as_ref());
    let (wv, bv) = (tape.param(&store, w), tape.param(&store, b));
    let y = tape.matmul_t(x, wv);
    let y = tape.add_bias(y, bv);
    // y = [0.5, 2.5]; loss = mean(y²) = (0.25 + 6.25) / 2
    let sq = tape.square(y);
    let loss = tape.mean(sq);
    assert_eq!(tape.scalar(loss), 3.25);
    tape.backward(loss);
    tape.accumulate_grads(&mut store);
    // dL/dy = y; dL/dw = yᵀ x = [0.5·1 + 2.5·3, 0.5·2 + 2.5·4]
    assert_eq!(store.grad(w)[(0, 0)], 8.0);
    assert_eq!(store.grad(w)[(0, 1)], 11.0);
    assert_eq!(store.grad(b)[(0, 0)], 3.0);
}

#[test]
fn a_node_used_twice_accumulates_both_gradients() {
    let mut tape = Tape::<f64>::new();
    let x = tape.input(Mat::from_fn(1, 1, |_, _| 3.0).as_ref());
    let y = tape.mul(x, x);
    let z = tape.add(y, x);
    tape.backward(z);
    assert_eq!(tape.grad(x).unwrap()[(0, 0)], 7.0);
}

#[test]
fn cleared_tape_reuses_buffers_and_gives_the_same_result() {
    let mut tape = Tape::<f32>::new();
    let data = Mat::from_fn(4, 3, |i, j| (i as f32) - (j as f32) * 0.5);
    let mut first = None;
    for _ in 0..3 {
        tape.clear();
        let x = tape.input(data.as_ref());
        let s = tape.log_softmax(x);
        let l = tape.sum(s);
        tape.backward(l);
        let v = (tape.scalar(l), tape.grad(x).unwrap()[(2, 1)]);
        assert_eq!(*first.get_or_insert(v), v);
    }
}
