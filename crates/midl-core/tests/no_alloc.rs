//! A cleared tape that records the same graph again allocates nothing.
//!
//! The global allocator of this test binary counts the allocations that the test's own thread
//! makes while counting is on. Other threads are left out on purpose: the test harness's main
//! thread allocates now and then while a test runs. The tape computes on the calling thread
//! (`Tape::new` runs on one thread), so nothing it does is missed.

use midl_core::alloc_count::{self, Counting};
use midl_core::{Float, Mat, ParamStore, Tape};

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Number of allocations `f` makes on this thread.
fn allocations_in(f: impl FnOnce()) -> usize {
    alloc_count::on_this_thread(f).1
}

/// A deterministic matrix with entries in `[-scale, scale]`.
fn filled<T: Float>(rows: usize, cols: usize, scale: f64, salt: usize) -> Mat<T> {
    Mat::from_fn(rows, cols, |i, j| {
        T::of(scale * (((i * 31 + j * 17 + salt * 7) % 23) as f64 / 11.0 - 1.0))
    })
}

/// The parameters of an encoder-like network `d_in -> hidden -> classes`.
fn store<T: Float>(din: usize, hidden: usize, classes: usize) -> ParamStore<T> {
    let mut s = ParamStore::new();
    s.add("l1.weight", filled(hidden, din, 0.3, 1));
    s.add("l1.bias", filled(1, hidden, 0.1, 2));
    s.add("ln.weight", Mat::from_fn(1, hidden, |_, _| T::ONE));
    s.add("ln.bias", filled(1, hidden, 0.1, 3));
    s.add("l2.weight", filled(classes, hidden, 0.3, 4));
    s.add("l2.bias", filled(1, classes, 0.1, 5));
    s
}

/// One training step's graph: `mean(log_softmax(linear2(layer_norm(elu(linear1(x))))))`, then
/// backward and the gradients into the store.
fn step<T: Float>(tape: &mut Tape<T>, s: &mut ParamStore<T>, x: &Mat<T>) -> T {
    tape.clear();
    s.zero_grads();
    let ids = [0, 1, 2, 3, 4, 5].map(|k| s.ids().nth(k).expect("six parameters"));
    let xv = tape.constant(x.as_ref());
    let [w1, b1, g, b, w2, b2] = ids.map(|id| tape.param(s, id));
    let h = tape.matmul_t(xv, w1);
    let h = tape.add_bias(h, b1);
    let h = tape.elu(h, T::ONE);
    let h = tape.layer_norm(h, g, b, T::of(1e-5));
    let y = tape.matmul_t(h, w2);
    let y = tape.add_bias(y, b2);
    let y = tape.log_softmax(y);
    let loss = tape.mean(y);
    tape.backward(loss);
    tape.accumulate_grads(s);
    tape.scalar(loss)
}

fn no_allocation_after_the_first_step<T: Float>() {
    let (batch, din, hidden, classes) = (32, 12, 64, 5);
    let mut s = store::<T>(din, hidden, classes);
    let x = filled::<T>(batch, din, 2.0, 0);
    let mut tape = Tape::new();
    let first = allocations_in(|| {
        step(&mut tape, &mut s, &x);
    });
    assert!(
        first > 0,
        "the first step should allocate the tape's buffers"
    );
    for k in 2..=4 {
        let n = allocations_in(|| {
            step(&mut tape, &mut s, &x);
        });
        assert_eq!(n, 0, "step {k} allocated {n} times");
    }
}

#[test]
fn rebuilding_the_same_graph_allocates_nothing() {
    // Sequential products keep every allocation on this thread, where it is counted.
    no_allocation_after_the_first_step::<f32>();
    no_allocation_after_the_first_step::<f64>();
}
