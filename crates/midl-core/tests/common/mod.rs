//! Helpers shared by the gradient checks: matrix strategies, the weighted-sum loss, central
//! finite differences and tolerant comparisons.

// Each test binary that includes this module uses a different part of it.
#![allow(dead_code)]

use midl_core::{Mat, ParamId, ParamStore, Tape, Var};
use proptest::collection::vec;
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;

/// Step of the central differences. In f64 the truncation error (`h²·f'''/6`) and the rounding
/// error (`ε·|loss|/h`) are both near 1e-10 for the values these tests draw.
pub const H: f64 = 1e-6;

/// Relative and absolute tolerance of a gradient comparison, a thousand times the expected
/// error of the finite differences.
pub const TOL: f64 = 1e-6;

/// Whether `a` and `b` agree to `tol`, relative to their size and absolutely near zero.
pub fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs()))
}

/// Fails the case unless `got` and `want` have the same shape and agree element-wise to `tol`.
pub fn assert_mats_close(
    got: &Mat<f64>,
    want: &Mat<f64>,
    tol: f64,
    what: &str,
) -> Result<(), TestCaseError> {
    prop_assert_eq!(
        (got.nrows(), got.ncols()),
        (want.nrows(), want.ncols()),
        "{}: shapes differ",
        what
    );
    for i in 0..got.nrows() {
        for j in 0..got.ncols() {
            let (g, w) = (got[(i, j)], want[(i, j)]);
            prop_assert!(
                close(g, w, tol),
                "{} at ({}, {}): got {:e}, want {:e}",
                what,
                i,
                j,
                g,
                w
            );
        }
    }
    Ok(())
}

/// A `(rows, cols)` matrix from its elements listed row by row.
pub fn mat_from(rows: usize, cols: usize, values: &[f64]) -> Mat<f64> {
    assert_eq!(
        values.len(),
        rows * cols,
        "mat_from: wrong number of values"
    );
    Mat::from_fn(rows, cols, |i, j| values[i * cols + j])
}

/// Rows and columns of a random test matrix, each in `1..6`.
pub fn dims() -> impl Strategy<Value = (usize, usize)> {
    (1usize..6, 1usize..6)
}

/// A `(rows, cols)` matrix with elements drawn from `elem`.
pub fn matrix_of<S>(rows: usize, cols: usize, elem: S) -> impl Strategy<Value = Mat<f64>>
where
    S: Strategy<Value = f64> + Clone,
{
    vec(elem, rows * cols).prop_map(move |v| mat_from(rows, cols, &v))
}

/// A `(rows, cols)` matrix with elements uniform in `lo..hi`.
pub fn matrix(rows: usize, cols: usize, lo: f64, hi: f64) -> impl Strategy<Value = Mat<f64>> {
    matrix_of(rows, cols, lo..hi)
}

/// A matrix of random shape (see [`dims`]) with elements uniform in `lo..hi`.
pub fn any_matrix(lo: f64, hi: f64) -> impl Strategy<Value = Mat<f64>> {
    dims().prop_flat_map(move |(r, c)| matrix(r, c, lo, hi))
}

/// A value whose magnitude is uniform in `lo..hi` and whose sign is random: a domain that
/// keeps away from zero.
pub fn signed(lo: f64, hi: f64) -> impl Strategy<Value = f64> + Clone {
    (lo..hi, any::<bool>()).prop_map(|(m, positive)| if positive { m } else { -m })
}

/// Whether every element of `x` lies at least `gap` away from every point in `kinks`.
pub fn clear_of(x: &Mat<f64>, kinks: &[f64], gap: f64) -> bool {
    (0..x.nrows())
        .all(|i| (0..x.ncols()).all(|j| kinks.iter().all(|k| (x[(i, j)] - k).abs() >= gap)))
}

/// A fixed pseudo-random weight matrix in `[-1, 1)`, the same for the same seed and shape.
///
/// The generator is SplitMix64, written out here so that the weights depend on nothing else.
pub fn weights(seed: u64, rows: usize, cols: usize) -> Mat<f64> {
    let mut state = seed;
    let mut next = move || {
        state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    let mut m = Mat::zeros(rows, cols);
    for j in 0..cols {
        for i in 0..rows {
            m[(i, j)] = next();
        }
    }
    m
}

/// Records `sum(out ⊙ R)` with `R = weights(seed, ..)` of `out`'s shape, so that every element
/// of `out` reaches the loss with its own weight.
pub fn weighted_sum(tape: &mut Tape<f64>, out: Var, seed: u64) -> Var {
    let (r, c) = tape.shape(out);
    let w = tape.constant(weights(seed, r, c).as_ref());
    let p = tape.mul(out, w);
    tape.sum(p)
}

/// Records `f` on the cleared `tape` with `inputs` as input nodes and returns the weighted-sum
/// loss node and the input nodes.
fn record<F>(tape: &mut Tape<f64>, inputs: &[Mat<f64>], seed: u64, f: &F) -> (Var, Vec<Var>)
where
    F: Fn(&mut Tape<f64>, &[Var]) -> Var,
{
    tape.clear();
    let vars: Vec<Var> = inputs.iter().map(|x| tape.input(x.as_ref())).collect();
    let out = f(tape, &vars);
    (weighted_sum(tape, out, seed), vars)
}

/// Central difference of `loss` along element `(i, j)` of `xs[k]`; `xs` is restored.
fn central_difference(
    xs: &mut [Mat<f64>],
    k: usize,
    i: usize,
    j: usize,
    loss: &mut impl FnMut(&[Mat<f64>]) -> f64,
) -> f64 {
    let x0 = xs[k][(i, j)];
    xs[k][(i, j)] = x0 + H;
    let up = loss(xs);
    xs[k][(i, j)] = x0 - H;
    let down = loss(xs);
    xs[k][(i, j)] = x0;
    (up - down) / (2.0 * H)
}

/// Checks the tape's gradient of `sum(f(inputs) ⊙ R)` with respect to every input against
/// central finite differences. `f` maps the input nodes to the output node.
pub fn check_grads<F>(inputs: &[Mat<f64>], seed: u64, f: F) -> Result<(), TestCaseError>
where
    F: Fn(&mut Tape<f64>, &[Var]) -> Var,
{
    let mut tape = Tape::new();
    let (loss, vars) = record(&mut tape, inputs, seed, &f);
    tape.backward(loss);
    let grads: Vec<Mat<f64>> = vars
        .iter()
        .map(|&v| {
            tape.grad(v)
                .expect("an input node has a gradient after backward")
                .clone()
        })
        .collect();
    let mut xs = inputs.to_vec();
    let mut eval = |xs: &[Mat<f64>]| {
        let (loss, _) = record(&mut tape, xs, seed, &f);
        tape.scalar(loss)
    };
    for (k, g) in grads.iter().enumerate() {
        prop_assert_eq!(
            (g.nrows(), g.ncols()),
            (inputs[k].nrows(), inputs[k].ncols()),
            "gradient shape of input {}",
            k
        );
        for i in 0..g.nrows() {
            for j in 0..g.ncols() {
                let fd = central_difference(&mut xs, k, i, j, &mut eval);
                let got = g[(i, j)];
                prop_assert!(
                    close(got, fd, TOL),
                    "input {} at ({}, {}): tape gradient {:e}, finite difference {:e}",
                    k,
                    i,
                    j,
                    got,
                    fd
                );
            }
        }
    }
    Ok(())
}

/// Checks the gradients that [`Tape::accumulate_grads`] adds into `store` for the scalar loss
/// built by `f` against central finite differences over every parameter element.
///
/// The store's gradients are zeroed first; `f` records the loss on a cleared tape.
pub fn check_param_grads<F>(store: &mut ParamStore<f64>, f: F) -> Result<(), TestCaseError>
where
    F: Fn(&mut Tape<f64>, &ParamStore<f64>) -> Var,
{
    let mut tape = Tape::new();
    store.zero_grads();
    let loss = f(&mut tape, store);
    tape.backward(loss);
    tape.accumulate_grads(store);
    let ids: Vec<ParamId> = store.ids().collect();
    let mut probe = store.clone();
    for id in ids {
        let (r, c) = (store.value(id).nrows(), store.value(id).ncols());
        for i in 0..r {
            for j in 0..c {
                let x0 = probe.value(id)[(i, j)];
                probe.value_mut(id)[(i, j)] = x0 + H;
                tape.clear();
                let l = f(&mut tape, &probe);
                let up = tape.scalar(l);
                probe.value_mut(id)[(i, j)] = x0 - H;
                tape.clear();
                let l = f(&mut tape, &probe);
                let down = tape.scalar(l);
                probe.value_mut(id)[(i, j)] = x0;
                let fd = (up - down) / (2.0 * H);
                let got = store.grad(id)[(i, j)];
                prop_assert!(
                    close(got, fd, TOL),
                    "parameter `{}` at ({}, {}): accumulated gradient {:e}, finite difference {:e}",
                    store.name(id),
                    i,
                    j,
                    got,
                    fd
                );
            }
        }
    }
    Ok(())
}
