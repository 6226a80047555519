//! Gradient checks of every tape op against central finite differences in f64, equivalence of
//! the fused ops with their composition from primitives, and gradient accumulation.
//!
//! Each check builds `loss = sum(f(X) ⊙ R)` with a fixed random `R`, so that every output
//! element matters, and compares `Tape::grad` of every input with central differences of the
//! loss (see `common::check_grads`). Inputs keep away from kinks and out of the places where an
//! op is undefined, so that the finite differences are meaningful.

mod common;

use common::{
    any_matrix, assert_mats_close, check_grads, check_param_grads, clear_of, close, dims, mat_from,
    matrix, matrix_of, signed, weighted_sum,
};
use midl_core::{Mat, ParamStore, Tape, Var};
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;

/// Values are compared to their f64 references this closely.
const VALUE_TOL: f64 = 1e-12;

/// A binary tape op, as `Tape::add`.
type BinaryOp = fn(&mut Tape<f64>, Var, Var) -> Var;

/// Distance from a kink that a drawn input must keep.
const KINK_GAP: f64 = 1e-3;

fn config() -> ProptestConfig {
    ProptestConfig::with_cases(32)
}

/// The value of `f` on `inputs`, recorded on a fresh tape.
fn value_of(inputs: &[Mat<f64>], f: impl Fn(&mut Tape<f64>, &[Var]) -> Var) -> Mat<f64> {
    let mut tape = Tape::new();
    let vars: Vec<Var> = inputs.iter().map(|x| tape.constant(x.as_ref())).collect();
    let out = f(&mut tape, &vars);
    tape.value(out).clone()
}

/// `f` applied to each element of `x`.
fn map(x: &Mat<f64>, f: impl Fn(f64) -> f64) -> Mat<f64> {
    Mat::from_fn(x.nrows(), x.ncols(), |i, j| f(x[(i, j)]))
}

/// Checks a unary op's values against the scalar `reference` and its gradient against finite
/// differences.
fn unary_case(
    x: &Mat<f64>,
    seed: u64,
    op: impl Fn(&mut Tape<f64>, Var) -> Var,
    reference: impl Fn(f64) -> f64,
) -> Result<(), TestCaseError> {
    let got = value_of(std::slice::from_ref(x), |t, v| op(t, v[0]));
    assert_mats_close(&got, &map(x, reference), VALUE_TOL, "value")?;
    check_grads(std::slice::from_ref(x), seed, |t, v| op(t, v[0]))
}

// -------------------------------------------------------------------- products

/// `op(a) · op(b)` computed by the definition, `op` transposing where the flag says so.
fn naive_product(a: &Mat<f64>, b: &Mat<f64>, ta: bool, tb: bool) -> Mat<f64> {
    let at = |i: usize, k: usize| if ta { a[(k, i)] } else { a[(i, k)] };
    let bt = |k: usize, j: usize| if tb { b[(j, k)] } else { b[(k, j)] };
    let (m, k) = if ta {
        (a.ncols(), a.nrows())
    } else {
        (a.nrows(), a.ncols())
    };
    let n = if tb { b.nrows() } else { b.ncols() };
    Mat::from_fn(m, n, |i, j| (0..k).map(|l| at(i, l) * bt(l, j)).sum())
}

/// Matrix pairs `(a, b)` for a product with the given transposition flags, `m, k, n ∈ 1..6`.
fn product_operands(ta: bool, tb: bool) -> impl Strategy<Value = (Mat<f64>, Mat<f64>)> {
    (1usize..6, 1usize..6, 1usize..6).prop_flat_map(move |(m, k, n)| {
        let (ar, ac) = if ta { (k, m) } else { (m, k) };
        let (br, bc) = if tb { (n, k) } else { (k, n) };
        (matrix(ar, ac, -2.0, 2.0), matrix(br, bc, -2.0, 2.0))
    })
}

fn product_case(
    a: &Mat<f64>,
    b: &Mat<f64>,
    seed: u64,
    ta: bool,
    tb: bool,
    op: BinaryOp,
) -> Result<(), TestCaseError> {
    let inputs = [a.clone(), b.clone()];
    let got = value_of(&inputs, |t, v| op(t, v[0], v[1]));
    assert_mats_close(&got, &naive_product(a, b, ta, tb), VALUE_TOL, "product")?;
    check_grads(&inputs, seed, |t, v| op(t, v[0], v[1]))?;
    // Both operands also used by later nodes, whose backward runs first: the product must add
    // its gradients to theirs, not overwrite them.
    check_grads(&inputs, seed, |t, v| {
        let y = op(t, v[0], v[1]);
        let sa = t.sum(v[0]);
        let sb = t.sum(v[1]);
        let y = t.add(y, sa);
        t.add(y, sb)
    })?;
    // The same node on both sides: `a·aᵀ` and `aᵀ·a` always have matching inner dimensions.
    if ta != tb {
        check_grads(std::slice::from_ref(a), seed, |t, v| op(t, v[0], v[0]))?;
    }
    Ok(())
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn matmul_grad((a, b) in product_operands(false, false), seed in any::<u64>()) {
        product_case(&a, &b, seed, false, false, Tape::matmul)?;
    }

    #[test]
    fn matmul_t_grad((a, b) in product_operands(false, true), seed in any::<u64>()) {
        product_case(&a, &b, seed, false, true, Tape::matmul_t)?;
    }

    #[test]
    fn t_matmul_grad((a, b) in product_operands(true, false), seed in any::<u64>()) {
        product_case(&a, &b, seed, true, false, Tape::t_matmul)?;
    }
}

// -------------------------------------------------------------------- binary, broadcast

/// The shape an operand of an `(n, d)` broadcast takes.
#[derive(Clone, Copy, Debug)]
enum Pattern {
    /// `(n, d)`.
    Full,
    /// `(1, d)`.
    Row,
    /// `(n, 1)`.
    Col,
    /// `(1, 1)`.
    One,
}

const PATTERNS: [Pattern; 4] = [Pattern::Full, Pattern::Row, Pattern::Col, Pattern::One];

/// The top-left block of `m` that has the shape `p` gives.
fn block(m: &Mat<f64>, p: Pattern) -> Mat<f64> {
    let (n, d) = (m.nrows(), m.ncols());
    let (r, c) = match p {
        Pattern::Full => (n, d),
        Pattern::Row => (1, d),
        Pattern::Col => (n, 1),
        Pattern::One => (1, 1),
    };
    Mat::from_fn(r, c, |i, j| m[(i, j)])
}

/// `f(a, b)` with numpy broadcasting, computed element by element.
fn broadcast_reference(a: &Mat<f64>, b: &Mat<f64>, f: fn(f64, f64) -> f64) -> Mat<f64> {
    let rows = a.nrows().max(b.nrows());
    let cols = a.ncols().max(b.ncols());
    let at = |m: &Mat<f64>, i: usize, j: usize| m[(i.min(m.nrows() - 1), j.min(m.ncols() - 1))];
    Mat::from_fn(rows, cols, |i, j| f(at(a, i, j), at(b, i, j)))
}

/// Checks a binary op over all sixteen pairs of operand shapes built from `a` and `b` (both
/// `(n, d)`): values against `reference`, gradients of both operands against finite
/// differences.
fn binary_case(
    a: &Mat<f64>,
    b: &Mat<f64>,
    seed: u64,
    op: BinaryOp,
    reference: fn(f64, f64) -> f64,
) -> Result<(), TestCaseError> {
    for pa in PATTERNS {
        for pb in PATTERNS {
            let inputs = [block(a, pa), block(b, pb)];
            let got = value_of(&inputs, |t, v| op(t, v[0], v[1]));
            let want = broadcast_reference(&inputs[0], &inputs[1], reference);
            assert_mats_close(
                &got,
                &want,
                VALUE_TOL,
                &format!("value, {pa:?} with {pb:?}"),
            )?;
            check_grads(&inputs, seed, |t, v| op(t, v[0], v[1]))
                .map_err(|e| TestCaseError::fail(format!("{pa:?} with {pb:?}: {e}")))?;
        }
    }
    Ok(())
}

/// Two `(n, d)` matrices with values in `[-2, 2]`.
fn operand_pair() -> impl Strategy<Value = (Mat<f64>, Mat<f64>)> {
    dims().prop_flat_map(|(n, d)| (matrix(n, d, -2.0, 2.0), matrix(n, d, -2.0, 2.0)))
}

/// Two `(n, d)` matrices no element of which is within 0.04 of an element of the other: `a`
/// lies within 0.01 above a multiple of 0.1, `b` within 0.01 above an odd multiple of 0.05.
/// Every broadcast pairing keeps `min` and `max` away from their kink.
fn separated_pair() -> impl Strategy<Value = (Mat<f64>, Mat<f64>)> {
    let a = (-20i32..20, 0.0..0.01).prop_map(|(k, u)| f64::from(k) * 0.1 + u);
    let b = (-20i32..20, 0.0..0.01).prop_map(|(k, u)| f64::from(k) * 0.1 + 0.05 + u);
    dims().prop_flat_map(move |(n, d)| (matrix_of(n, d, a.clone()), matrix_of(n, d, b.clone())))
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn add_grad_every_broadcast((a, b) in operand_pair(), seed in any::<u64>()) {
        binary_case(&a, &b, seed, Tape::add, |x, y| x + y)?;
    }

    #[test]
    fn sub_grad_every_broadcast((a, b) in operand_pair(), seed in any::<u64>()) {
        binary_case(&a, &b, seed, Tape::sub, |x, y| x - y)?;
    }

    #[test]
    fn mul_grad_every_broadcast((a, b) in operand_pair(), seed in any::<u64>()) {
        binary_case(&a, &b, seed, Tape::mul, |x, y| x * y)?;
    }

    #[test]
    fn div_grad_every_broadcast(
        (a, b) in dims()
            .prop_flat_map(|(n, d)| (matrix(n, d, -2.0, 2.0), matrix_of(n, d, signed(0.5, 2.0)))),
        seed in any::<u64>(),
    ) {
        binary_case(&a, &b, seed, Tape::div, |x, y| x / y)?;
    }

    #[test]
    fn min_grad_every_broadcast((a, b) in separated_pair(), seed in any::<u64>()) {
        binary_case(&a, &b, seed, Tape::min, f64::min)?;
        // Swapped, so that each side of the kink is taken by each operand.
        binary_case(&b, &a, seed, Tape::min, f64::min)?;
    }

    #[test]
    fn max_grad_every_broadcast((a, b) in separated_pair(), seed in any::<u64>()) {
        binary_case(&a, &b, seed, Tape::max, f64::max)?;
        binary_case(&b, &a, seed, Tape::max, f64::max)?;
    }

    #[test]
    fn add_bias_grad(
        (x, bias) in dims()
            .prop_flat_map(|(n, d)| (matrix(n, d, -2.0, 2.0), matrix(1, d, -2.0, 2.0))),
        seed in any::<u64>(),
    ) {
        let inputs = [x.clone(), bias.clone()];
        let got = value_of(&inputs, |t, v| t.add_bias(v[0], v[1]));
        let want = broadcast_reference(&x, &bias, |a, b| a + b);
        assert_mats_close(&got, &want, VALUE_TOL, "add_bias")?;
        check_grads(&inputs, seed, |t, v| t.add_bias(v[0], v[1]))?;
    }

    /// Both operands the same node: the two partial derivatives add up. At the tie of `min` and
    /// `max` the whole gradient goes to one side, which is the derivative of `min(x, x) = x`.
    #[test]
    fn binary_ops_with_one_node_on_both_sides(x in any_matrix(-2.0, 2.0), seed in any::<u64>()) {
        prop_assume!(clear_of(&x, &[0.0], 0.1));
        let ops: [BinaryOp; 6] =
            [Tape::add, Tape::sub, Tape::mul, Tape::div, Tape::min, Tape::max];
        for op in ops {
            check_grads(std::slice::from_ref(&x), seed, |t, v| op(t, v[0], v[0]))?;
        }
    }
}

// -------------------------------------------------------------------- unary

fn softplus_reference(x: f64) -> f64 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn scale_grad(x in any_matrix(-2.0, 2.0), c in -3.0..3.0f64, seed in any::<u64>()) {
        unary_case(&x, seed, |t, v| t.scale(v, c), |x| c * x)?;
    }

    #[test]
    fn add_scalar_grad(x in any_matrix(-2.0, 2.0), c in -3.0..3.0f64, seed in any::<u64>()) {
        unary_case(&x, seed, |t, v| t.add_scalar(v, c), |x| x + c)?;
    }

    #[test]
    fn neg_grad(x in any_matrix(-2.0, 2.0), seed in any::<u64>()) {
        unary_case(&x, seed, Tape::neg, |x| -x)?;
    }

    #[test]
    fn exp_grad(x in any_matrix(-3.0, 3.0), seed in any::<u64>()) {
        unary_case(&x, seed, Tape::exp, f64::exp)?;
    }

    #[test]
    fn log_grad(x in any_matrix(0.1, 4.0), seed in any::<u64>()) {
        unary_case(&x, seed, Tape::log, f64::ln)?;
    }

    #[test]
    fn square_grad(x in any_matrix(-2.0, 2.0), seed in any::<u64>()) {
        unary_case(&x, seed, Tape::square, |x| x * x)?;
    }

    #[test]
    fn sqrt_grad(x in any_matrix(0.1, 4.0), seed in any::<u64>()) {
        unary_case(&x, seed, Tape::sqrt, f64::sqrt)?;
    }

    #[test]
    fn abs_grad(x in any_matrix(-2.0, 2.0), seed in any::<u64>()) {
        prop_assume!(clear_of(&x, &[0.0], KINK_GAP));
        unary_case(&x, seed, Tape::abs, f64::abs)?;
    }

    #[test]
    fn powf_grad(x in any_matrix(0.2, 3.0), p in -2.5..3.0f64, seed in any::<u64>()) {
        unary_case(&x, seed, |t, v| t.powf(v, p), |x| x.powf(p))?;
    }

    #[test]
    fn clamp_grad(
        x in any_matrix(-3.0, 3.0),
        lo in -1.5..0.5f64,
        width in 0.2..2.0f64,
        seed in any::<u64>(),
    ) {
        let hi = lo + width;
        prop_assume!(clear_of(&x, &[lo, hi], KINK_GAP));
        unary_case(&x, seed, |t, v| t.clamp(v, lo, hi), |x| x.max(lo).min(hi))?;
    }

    #[test]
    fn relu_grad(x in any_matrix(-2.0, 2.0), seed in any::<u64>()) {
        prop_assume!(clear_of(&x, &[0.0], KINK_GAP));
        unary_case(&x, seed, Tape::relu, |x| x.max(0.0))?;
    }

    #[test]
    fn elu_grad(x in any_matrix(-3.0, 3.0), alpha in 0.1..2.0f64, seed in any::<u64>()) {
        prop_assume!(clear_of(&x, &[0.0], KINK_GAP));
        let reference = |x: f64| if x > 0.0 { x } else { alpha * x.exp_m1() };
        unary_case(&x, seed, |t, v| t.elu(v, alpha), reference)?;
    }

    #[test]
    fn tanh_grad(x in any_matrix(-3.0, 3.0), seed in any::<u64>()) {
        unary_case(&x, seed, Tape::tanh, f64::tanh)?;
    }

    #[test]
    fn sigmoid_grad(x in any_matrix(-6.0, 6.0), seed in any::<u64>()) {
        unary_case(&x, seed, Tape::sigmoid, |x| 1.0 / (1.0 + (-x).exp()))?;
    }

    #[test]
    fn softplus_grad(x in any_matrix(-6.0, 6.0), seed in any::<u64>()) {
        unary_case(&x, seed, Tape::softplus, |x| x.exp().ln_1p())?;
    }

    #[test]
    fn mish_grad(x in any_matrix(-6.0, 6.0), seed in any::<u64>()) {
        unary_case(&x, seed, Tape::mish, |x| x * x.exp().ln_1p().tanh())?;
    }
}

/// Sigmoid, softplus and mish stay finite and right where `e^x` overflows.
#[test]
fn saturating_unary_ops_are_finite_at_large_magnitudes() {
    let x = mat_from(1, 4, &[-800.0, -40.0, 40.0, 800.0]);
    let sig = value_of(std::slice::from_ref(&x), |t, v| t.sigmoid(v[0]));
    let sp = value_of(std::slice::from_ref(&x), |t, v| t.softplus(v[0]));
    let mish = value_of(std::slice::from_ref(&x), |t, v| t.mish(v[0]));
    for j in 0..4 {
        let xj = x[(0, j)];
        assert!(sig[(0, j)].is_finite() && sp[(0, j)].is_finite() && mish[(0, j)].is_finite());
        assert!(close(sp[(0, j)], softplus_reference(xj), VALUE_TOL));
    }
    assert_eq!(sig[(0, 0)], 0.0);
    assert_eq!(sig[(0, 3)], 1.0);
    assert_eq!(sp[(0, 3)], 800.0);
    assert_eq!(mish[(0, 3)], 800.0);
    // The gradients are finite too: sigmoid' = 0 and softplus' = 1 far right.
    let mut tape = Tape::<f64>::new();
    let v = tape.input(x.as_ref());
    let s = tape.softplus(v);
    let m = tape.mish(v);
    let g = tape.sigmoid(v);
    let sm = tape.add(s, m);
    let all = tape.add(sm, g);
    let loss = tape.sum(all);
    tape.backward(loss);
    let grad = tape.grad(v).unwrap();
    assert!((0..4).all(|j| grad[(0, j)].is_finite()));
    assert!(close(grad[(0, 3)], 2.0, VALUE_TOL));
    assert!(close(grad[(0, 0)], 0.0, VALUE_TOL));
}

// -------------------------------------------------------------------- layer norm

/// Layer norm by the definition: `(x − mean) / √(var + eps) · gain + bias` per row.
fn layer_norm_reference(x: &Mat<f64>, gain: &Mat<f64>, bias: &Mat<f64>, eps: f64) -> Mat<f64> {
    let d = x.ncols() as f64;
    let stats: Vec<(f64, f64)> = (0..x.nrows())
        .map(|i| {
            let mean = (0..x.ncols()).map(|j| x[(i, j)]).sum::<f64>() / d;
            let var = (0..x.ncols())
                .map(|j| (x[(i, j)] - mean).powi(2))
                .sum::<f64>()
                / d;
            (mean, (var + eps).sqrt())
        })
        .collect();
    Mat::from_fn(x.nrows(), x.ncols(), |i, j| {
        (x[(i, j)] - stats[i].0) / stats[i].1 * gain[(0, j)] + bias[(0, j)]
    })
}

/// `(x, gain, bias)` with `x: (n, d)` and `gain, bias: (1, d)`.
fn layer_norm_operands() -> impl Strategy<Value = (Mat<f64>, Mat<f64>, Mat<f64>)> {
    dims().prop_flat_map(|(n, d)| {
        (
            matrix(n, d, -2.0, 2.0),
            matrix(1, d, 0.5, 2.0),
            matrix(1, d, -1.0, 1.0),
        )
    })
}

/// Layer norm composed from primitives: row_mean, sub, square, sqrt, div, mul and add.
fn layer_norm_composed(t: &mut Tape<f64>, x: Var, gain: Var, bias: Var, eps: f64) -> Var {
    let mean = t.row_mean(x);
    let centred = t.sub(x, mean);
    let sq = t.square(centred);
    let var = t.row_mean(sq);
    let var_eps = t.add_scalar(var, eps);
    let std = t.sqrt(var_eps);
    let xhat = t.div(centred, std);
    let scaled = t.mul(xhat, gain);
    t.add(scaled, bias)
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn layer_norm_grad(
        (x, gain, bias) in layer_norm_operands(),
        eps in 1e-5..0.1f64,
        seed in any::<u64>(),
    ) {
        let inputs = [x.clone(), gain.clone(), bias.clone()];
        let got = value_of(&inputs, |t, v| t.layer_norm(v[0], v[1], v[2], eps));
        assert_mats_close(&got, &layer_norm_reference(&x, &gain, &bias, eps), 1e-10, "layer_norm")?;
        check_grads(&inputs, seed, |t, v| t.layer_norm(v[0], v[1], v[2], eps))?;
    }

    /// The fused layer norm and its composition agree in value and in the gradients with respect
    /// to x, gain and bias.
    #[test]
    fn layer_norm_matches_its_composition(
        (x, gain, bias) in layer_norm_operands(),
        eps in 1e-5..0.1f64,
        seed in any::<u64>(),
    ) {
        fused_matches_composed(
            &[x, gain, bias],
            seed,
            |t, v| t.layer_norm(v[0], v[1], v[2], eps),
            |t, v| layer_norm_composed(t, v[0], v[1], v[2], eps),
        )?;
    }
}

// -------------------------------------------------------------------- reductions

fn row_sums(x: &Mat<f64>) -> Vec<f64> {
    (0..x.nrows())
        .map(|i| (0..x.ncols()).map(|j| x[(i, j)]).sum())
        .collect()
}

fn col_sums(x: &Mat<f64>) -> Vec<f64> {
    (0..x.ncols())
        .map(|j| (0..x.nrows()).map(|i| x[(i, j)]).sum())
        .collect()
}

fn reduction_case(
    x: &Mat<f64>,
    seed: u64,
    op: fn(&mut Tape<f64>, Var) -> Var,
    want: Mat<f64>,
) -> Result<(), TestCaseError> {
    let got = value_of(std::slice::from_ref(x), |t, v| op(t, v[0]));
    assert_mats_close(&got, &want, VALUE_TOL, "reduction")?;
    check_grads(std::slice::from_ref(x), seed, |t, v| op(t, v[0]))
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn sum_and_mean_grad(x in any_matrix(-2.0, 2.0), seed in any::<u64>()) {
        let total: f64 = row_sums(&x).iter().sum();
        let count = (x.nrows() * x.ncols()) as f64;
        reduction_case(&x, seed, Tape::sum, mat_from(1, 1, &[total]))?;
        reduction_case(&x, seed, Tape::mean, mat_from(1, 1, &[total / count]))?;
    }

    #[test]
    fn row_sum_and_row_mean_grad(x in any_matrix(-2.0, 2.0), seed in any::<u64>()) {
        let s = row_sums(&x);
        let d = x.ncols() as f64;
        reduction_case(&x, seed, Tape::row_sum, mat_from(s.len(), 1, &s))?;
        let m: Vec<f64> = s.iter().map(|s| s / d).collect();
        reduction_case(&x, seed, Tape::row_mean, mat_from(m.len(), 1, &m))?;
    }

    #[test]
    fn col_sum_and_col_mean_grad(x in any_matrix(-2.0, 2.0), seed in any::<u64>()) {
        let s = col_sums(&x);
        let n = x.nrows() as f64;
        reduction_case(&x, seed, Tape::col_sum, mat_from(1, s.len(), &s))?;
        let m: Vec<f64> = s.iter().map(|s| s / n).collect();
        reduction_case(&x, seed, Tape::col_mean, mat_from(1, m.len(), &m))?;
    }
}

// -------------------------------------------------------------------- shape ops

/// Three matrices with the same number of rows and their own widths.
fn three_blocks() -> impl Strategy<Value = (Mat<f64>, Mat<f64>, Mat<f64>)> {
    (1usize..6, 1usize..4, 1usize..4, 1usize..4).prop_flat_map(|(n, d1, d2, d3)| {
        (
            matrix(n, d1, -2.0, 2.0),
            matrix(n, d2, -2.0, 2.0),
            matrix(n, d3, -2.0, 2.0),
        )
    })
}

/// The columns of `xs` side by side, by the definition.
fn concat_reference(xs: &[&Mat<f64>]) -> Mat<f64> {
    let n = xs[0].nrows();
    let cols: Vec<(usize, usize)> = xs
        .iter()
        .enumerate()
        .flat_map(|(k, x)| (0..x.ncols()).map(move |j| (k, j)))
        .collect();
    Mat::from_fn(n, cols.len(), |i, c| xs[cols[c].0][(i, cols[c].1)])
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn concat_cols_grad((a, b, c) in three_blocks(), seed in any::<u64>()) {
        let inputs = [a.clone(), b.clone(), c.clone()];
        let got = value_of(&inputs, |t, v| t.concat_cols(&[v[0], v[1], v[2]]));
        assert_mats_close(&got, &concat_reference(&[&a, &b, &c]), 0.0, "concat_cols")?;
        check_grads(&inputs, seed, |t, v| t.concat_cols(&[v[0], v[1], v[2]]))?;
    }

    /// Three operands, the first of which is also the third: both slots send it gradient.
    #[test]
    fn concat_cols_with_an_operand_used_twice((a, b, _) in three_blocks(), seed in any::<u64>()) {
        let inputs = [a.clone(), b.clone()];
        let got = value_of(&inputs, |t, v| t.concat_cols(&[v[0], v[1], v[0]]));
        assert_mats_close(&got, &concat_reference(&[&a, &b, &a]), 0.0, "concat_cols")?;
        check_grads(&inputs, seed, |t, v| t.concat_cols(&[v[0], v[1], v[0]]))?;
    }

    #[test]
    fn slice_cols_grad(
        (x, start, len) in dims()
            .prop_flat_map(|(n, d)| (matrix(n, d, -2.0, 2.0), 0..d))
            .prop_flat_map(|(x, start)| {
                let d = x.ncols();
                (Just(x), Just(start), 1..=d - start)
            }),
        seed in any::<u64>(),
    ) {
        let got = value_of(std::slice::from_ref(&x), |t, v| t.slice_cols(v[0], start, len));
        let want = Mat::from_fn(x.nrows(), len, |i, j| x[(i, start + j)]);
        assert_mats_close(&got, &want, 0.0, "slice_cols")?;
        check_grads(std::slice::from_ref(&x), seed, |t, v| t.slice_cols(v[0], start, len))?;
    }

    /// Gathered rows, with the first index repeated at the end so that one row always
    /// collects gradient from two places.
    #[test]
    fn gather_rows_grad_with_repeated_indices(
        (x, mut idx) in dims()
            .prop_flat_map(|(n, d)| {
                (matrix(n, d, -2.0, 2.0), proptest::collection::vec(0..n, 1..8))
            }),
        seed in any::<u64>(),
    ) {
        idx.push(idx[0]);
        let got = value_of(std::slice::from_ref(&x), |t, v| t.gather_rows(v[0], &idx));
        let want = Mat::from_fn(idx.len(), x.ncols(), |i, j| x[(idx[i], j)]);
        assert_mats_close(&got, &want, 0.0, "gather_rows")?;
        check_grads(std::slice::from_ref(&x), seed, |t, v| t.gather_rows(v[0], &idx))?;
    }
}

// -------------------------------------------------------------------- softmax family

/// `log Σ_j e^{x_ij}` of each row, computed with the row maximum factored out.
fn logsumexp_reference(x: &Mat<f64>) -> Vec<f64> {
    (0..x.nrows())
        .map(|i| {
            let m = (0..x.ncols())
                .map(|j| x[(i, j)])
                .fold(f64::NEG_INFINITY, f64::max);
            m + (0..x.ncols())
                .map(|j| (x[(i, j)] - m).exp())
                .sum::<f64>()
                .ln()
        })
        .collect()
}

/// Each row's maximum as an `(n, 1)` node, built from `slice_cols` and element-wise `max`.
fn row_max(t: &mut Tape<f64>, x: Var) -> Var {
    let d = t.shape(x).1;
    let mut m = t.slice_cols(x, 0, 1);
    for j in 1..d {
        let c = t.slice_cols(x, j, 1);
        m = t.max(m, c);
    }
    m
}

/// `logsumexp` composed from primitives: `m + log(row_sum(exp(x − m)))` with `m` the row max.
fn logsumexp_composed(t: &mut Tape<f64>, x: Var) -> Var {
    let m = row_max(t, x);
    let shifted = t.sub(x, m);
    let e = t.exp(shifted);
    let s = t.row_sum(e);
    let l = t.log(s);
    t.add(m, l)
}

/// Checks that `fused` and `composed` give the same values and the same gradients (with
/// respect to every input) of the weighted-sum loss, and that the fused gradients match finite
/// differences.
fn fused_matches_composed<F, G>(
    inputs: &[Mat<f64>],
    seed: u64,
    fused: F,
    composed: G,
) -> Result<(), TestCaseError>
where
    F: Fn(&mut Tape<f64>, &[Var]) -> Var,
    G: Fn(&mut Tape<f64>, &[Var]) -> Var,
{
    let run = |f: &dyn Fn(&mut Tape<f64>, &[Var]) -> Var| {
        let mut tape = Tape::new();
        let vars: Vec<Var> = inputs.iter().map(|x| tape.input(x.as_ref())).collect();
        let out = f(&mut tape, &vars);
        let value = tape.value(out).clone();
        let loss = weighted_sum(&mut tape, out, seed);
        tape.backward(loss);
        let grads: Vec<Mat<f64>> = vars
            .iter()
            .map(|&v| tape.grad(v).unwrap().clone())
            .collect();
        (value, grads)
    };
    let (fv, fg) = run(&fused);
    let (cv, cg) = run(&composed);
    assert_mats_close(&fv, &cv, 1e-10, "value, fused vs composed")?;
    for (k, (f, c)) in fg.iter().zip(&cg).enumerate() {
        assert_mats_close(
            f,
            c,
            1e-10,
            &format!("gradient of input {k}, fused vs composed"),
        )?;
    }
    check_grads(inputs, seed, fused)
}

/// Rows with values in `[-3, 3]` plus a random offset, which the softmax family must not mind.
fn logits() -> impl Strategy<Value = Mat<f64>> {
    (any_matrix(-3.0, 3.0), -50.0..50.0f64).prop_map(|(x, c)| map(&x, |v| v + c))
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn logsumexp_grad(x in logits(), seed in any::<u64>()) {
        let got = value_of(std::slice::from_ref(&x), |t, v| t.logsumexp(v[0]));
        let want = logsumexp_reference(&x);
        assert_mats_close(&got, &mat_from(want.len(), 1, &want), 1e-12, "logsumexp")?;
        check_grads(std::slice::from_ref(&x), seed, |t, v| t.logsumexp(v[0]))?;
    }

    #[test]
    fn log_softmax_grad(x in logits(), seed in any::<u64>()) {
        check_grads(std::slice::from_ref(&x), seed, |t, v| t.log_softmax(v[0]))?;
    }

    #[test]
    fn softmax_grad(x in logits(), seed in any::<u64>()) {
        let got = value_of(std::slice::from_ref(&x), |t, v| t.softmax(v[0]));
        for (i, s) in row_sums(&got).iter().enumerate() {
            prop_assert!(close(*s, 1.0, 1e-12), "softmax row {} sums to {}", i, s);
        }
        check_grads(std::slice::from_ref(&x), seed, |t, v| t.softmax(v[0]))?;
    }

    /// log_softmax against `x − logsumexp(x)`, the latter from max, sub, exp, sum and log.
    #[test]
    fn log_softmax_matches_its_composition(x in logits(), seed in any::<u64>()) {
        fused_matches_composed(
            std::slice::from_ref(&x),
            seed,
            |t, v| t.log_softmax(v[0]),
            |t, v| {
                let l = logsumexp_composed(t, v[0]);
                t.sub(v[0], l)
            },
        )?;
    }

    #[test]
    fn softmax_matches_exp_of_log_softmax(x in logits(), seed in any::<u64>()) {
        fused_matches_composed(
            std::slice::from_ref(&x),
            seed,
            |t, v| t.softmax(v[0]),
            |t, v| {
                let l = t.log_softmax(v[0]);
                t.exp(l)
            },
        )?;
    }

    /// For moderate values the naive `log(row_sum(exp(x)))` is exact enough to compare with.
    #[test]
    fn logsumexp_matches_the_naive_composition(x in any_matrix(-5.0, 5.0), seed in any::<u64>()) {
        fused_matches_composed(
            std::slice::from_ref(&x),
            seed,
            |t, v| t.logsumexp(v[0]),
            |t, v| {
                let e = t.exp(v[0]);
                let s = t.row_sum(e);
                t.log(s)
            },
        )?;
    }

    /// Adding a constant to every element of a row shifts logsumexp by it and leaves softmax as
    /// it was.
    #[test]
    fn softmax_family_is_shift_invariant(x in any_matrix(-3.0, 3.0), c in -100.0..100.0f64) {
        let shifted = map(&x, |v| v + c);
        let lse = value_of(std::slice::from_ref(&x), |t, v| t.logsumexp(v[0]));
        let lse_shifted = value_of(std::slice::from_ref(&shifted), |t, v| t.logsumexp(v[0]));
        assert_mats_close(&lse_shifted, &map(&lse, |v| v + c), 1e-12, "logsumexp(x + c)")?;
        let sm = value_of(std::slice::from_ref(&x), |t, v| t.softmax(v[0]));
        let sm_shifted = value_of(std::slice::from_ref(&shifted), |t, v| t.softmax(v[0]));
        assert_mats_close(&sm_shifted, &sm, 1e-12, "softmax(x + c)")?;
    }
}

/// At ±1e30, where `e^x` overflows to infinity or underflows to zero, logsumexp is finite and
/// exact (a row's maximum dominates by far), and its gradient is the one-hot softmax.
#[test]
fn logsumexp_is_finite_and_exact_at_1e30() {
    let x = mat_from(
        3,
        3,
        &[1e30, 0.0, -1e30, -1e30, -5e29, -7.5e29, 2.0, -1e30, 1e30],
    );
    let naive = value_of(std::slice::from_ref(&x), |t, v| {
        let e = t.exp(v[0]);
        let s = t.row_sum(e);
        t.log(s)
    });
    assert!(
        (0..3).all(|i| !naive[(i, 0)].is_finite()),
        "the naive composition should overflow here"
    );
    let mut tape = Tape::<f64>::new();
    let v = tape.input(x.as_ref());
    let l = tape.logsumexp(v);
    assert_eq!(tape.value(l).col_as_slice(0), &[1e30, -5e29, 1e30]);
    let loss = tape.sum(l);
    tape.backward(loss);
    let g = tape.grad(v).unwrap();
    let want = mat_from(3, 3, &[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    assert_mats_close(g, &want, 0.0, "logsumexp gradient at 1e30").unwrap();
    // softmax and log_softmax of the same rows are finite too.
    let sm = tape.softmax(v);
    let lsm = tape.log_softmax(v);
    assert_mats_close(tape.value(sm), &want, 0.0, "softmax at 1e30").unwrap();
    assert!((0..3).all(|i| (0..3).all(|j| !tape.value(lsm)[(i, j)].is_nan())));
}

/// A row whose largest value appears twice at magnitude 1e30: the softmax is one half on each
/// copy, log_softmax is −ln 2 there, and logsumexp's gradient is that softmax.
///
/// This failed before the tape kept the shift apart: it computed `x − (m + ln Σ e^{x−m})` with `m` the row max,
/// and at this magnitude `m + ln 2` rounds to `m`, so softmax came out as `[1, 1]`,
/// log_softmax as `[0, 0]` and logsumexp's gradient as `[1, 1]`. Keeping `x − m` and
/// `ln Σ e^{x−m}` apart (softmax `e^{x−m} / s`, log_softmax `(x − m) − ln s`, logsumexp
/// gradient `e^{x−m} / s`) fixes it.
#[test]
fn softmax_family_is_right_for_tied_maxima_at_1e30() {
    let x = mat_from(2, 3, &[1e30, 1e30, -1e30, -1e30, -1e30, -1e30]);
    let mut tape = Tape::<f64>::new();
    let v = tape.input(x.as_ref());
    let sm = tape.softmax(v);
    let lsm = tape.log_softmax(v);
    let l = tape.logsumexp(v);
    let half = 0.5;
    let third = 1.0 / 3.0;
    let want_sm = mat_from(2, 3, &[half, half, 0.0, third, third, third]);
    assert_mats_close(tape.value(sm), &want_sm, 1e-12, "softmax of tied maxima").unwrap();
    let ln2 = std::f64::consts::LN_2;
    let ln3 = 3f64.ln();
    assert!(
        close(tape.value(lsm)[(0, 0)], -ln2, 1e-12),
        "log_softmax {:?}",
        tape.value(lsm)
    );
    assert!(
        close(tape.value(lsm)[(1, 0)], -ln3, 1e-12),
        "log_softmax {:?}",
        tape.value(lsm)
    );
    let loss = tape.sum(l);
    tape.backward(loss);
    assert_mats_close(
        tape.grad(v).unwrap(),
        &want_sm,
        1e-12,
        "logsumexp gradient of tied maxima",
    )
    .unwrap();
}

// -------------------------------------------------------------------- stop_grad and params

/// No gradient flows through `stop_grad`: `sum(stop_grad(x) ⊙ x ⊙ R)` has gradient
/// `x ⊙ R` (only the second factor counts), and a loss that sees `x` only through `stop_grad`
/// gives `x` a zero gradient.
#[test]
fn stop_grad_blocks_the_gradient() {
    let x = mat_from(2, 3, &[0.5, -1.0, 2.0, 1.5, -0.25, 3.0]);
    let seed = 7;
    let r = common::weights(seed, 2, 3);
    let mut tape = Tape::<f64>::new();
    let v = tape.input(x.as_ref());
    let s = tape.stop_grad(v);
    assert_eq!(tape.value(s), &x);
    let y = tape.mul(s, v);
    let loss = weighted_sum(&mut tape, y, seed);
    tape.backward(loss);
    let want = Mat::from_fn(2, 3, |i, j| x[(i, j)] * r[(i, j)]);
    assert_mats_close(
        tape.grad(v).unwrap(),
        &want,
        1e-15,
        "gradient past stop_grad",
    )
    .unwrap();
    assert!(tape.grad(s).is_none(), "a stop_grad node has no gradient");

    tape.clear();
    let v = tape.input(x.as_ref());
    let s = tape.stop_grad(v);
    let e = tape.exp(s);
    let loss = weighted_sum(&mut tape, e, seed);
    tape.backward(loss);
    assert!(
        tape.grad(loss).is_none(),
        "nothing the loss depends on needs a gradient"
    );
    assert_eq!(tape.grad(v).unwrap(), &Mat::<f64>::zeros(2, 3));
}

/// `(w: (k, d), b: (1, k), x: (n, d))` for the parameter tests.
fn linear_operands() -> impl Strategy<Value = (Mat<f64>, Mat<f64>, Mat<f64>)> {
    (1usize..6, 1usize..6, 1usize..6).prop_flat_map(|(n, d, k)| {
        (
            matrix(k, d, -1.0, 1.0),
            matrix(1, k, -1.0, 1.0),
            matrix(n, d, -2.0, 2.0),
        )
    })
}

proptest! {
    #![proptest_config(config())]

    /// A parameter used in two places (the product and a weight penalty), asked for twice:
    /// `Tape::param` returns one node and `accumulate_grads` adds the sum of both uses.
    #[test]
    fn param_used_twice_accumulates_into_the_store(
        (w, b, x) in linear_operands(),
        seed in any::<u64>(),
    ) {
        let mut store = ParamStore::new();
        let wid = store.add("w", w);
        let bid = store.add("b", b);
        let build = |t: &mut Tape<f64>, s: &ParamStore<f64>| {
            let xv = t.constant(x.as_ref());
            let wv = t.param(s, wid);
            let bv = t.param(s, bid);
            let y = t.matmul_t(xv, wv);
            let y = t.add_bias(y, bv);
            let y = t.tanh(y);
            let fit = weighted_sum(t, y, seed);
            let again = t.param(s, wid);
            assert_eq!(again, wv, "a parameter is one node per step");
            let sq = t.square(again);
            let penalty = t.sum(sq);
            t.add(fit, penalty)
        };
        check_param_grads(&mut store, build)?;

        // A second backward adds onto what the store already holds.
        let once: Vec<Mat<f64>> = store.ids().map(|id| store.grad(id).clone()).collect();
        let mut tape = Tape::new();
        let loss = build(&mut tape, &store);
        tape.backward(loss);
        tape.accumulate_grads(&mut store);
        for (id, g) in store.ids().zip(&once) {
            let twice = map(g, |v| 2.0 * v);
            assert_mats_close(store.grad(id), &twice, 1e-15, "twice-accumulated gradient")?;
        }
    }
}

/// A parameter the loss does not depend on keeps its gradient, even when it is recorded after
/// the loss on a tape whose buffers hold an earlier step's gradients.
///
/// This failed while `accumulate_grads` told a parameter node that backward did not reach by
/// its gradient buffer having the wrong shape: a cleared tape reuses buffers, so a
/// node recorded after the loss can find a stale gradient of the right shape from an earlier
/// step and add it into the store.
#[test]
fn param_recorded_after_the_loss_gets_no_gradient() {
    let mut store = ParamStore::new();
    let p = store.add("p", mat_from(2, 2, &[1.0, 2.0, 3.0, 4.0]));
    let mut tape = Tape::<f64>::new();
    // Step 1: node 1 is square(p), whose gradient after backward is all ones.
    let pv = tape.param(&store, p);
    let sq = tape.square(pv);
    let loss = tape.sum(sq);
    tape.backward(loss);
    // Step 2: the loss is node 0 and p is first used afterwards, at node 1.
    tape.clear();
    store.zero_grads();
    let loss = tape.input(mat_from(1, 1, &[3.0]).as_ref());
    let pv = tape.param(&store, p);
    let _later = tape.square(pv);
    tape.backward(loss);
    tape.accumulate_grads(&mut store);
    assert_eq!(store.grad(p), &Mat::<f64>::zeros(2, 2));
}

// -------------------------------------------------------------------- chains

/// The parameters of a two-layer network `d_in -> hidden -> d_out` with layer norm.
fn network_store(din: usize, hidden: usize, dout: usize, seed: u64) -> ParamStore<f64> {
    let mut s = ParamStore::new();
    s.add(
        "l1.weight",
        map(&common::weights(seed, hidden, din), |v| v * 0.8),
    );
    s.add(
        "l1.bias",
        map(&common::weights(seed ^ 1, 1, hidden), |v| v * 0.3),
    );
    s.add(
        "ln.weight",
        map(&common::weights(seed ^ 2, 1, hidden), |v| 1.0 + 0.3 * v),
    );
    s.add(
        "ln.bias",
        map(&common::weights(seed ^ 3, 1, hidden), |v| 0.2 * v),
    );
    s.add(
        "l2.weight",
        map(&common::weights(seed ^ 4, dout, hidden), |v| v * 0.8),
    );
    s.add(
        "l2.bias",
        map(&common::weights(seed ^ 5, 1, dout), |v| v * 0.3),
    );
    s
}

/// `mean(tanh(linear2(layer_norm(elu(linear1(x))))))`, each linear being `matmul_t` then
/// `add_bias`.
fn network_loss(t: &mut Tape<f64>, s: &ParamStore<f64>, x: Var) -> Var {
    let p = |t: &mut Tape<f64>, name: &str| t.param(s, s.id(name).unwrap());
    let (w1, b1, g, b, w2, b2) = (
        p(t, "l1.weight"),
        p(t, "l1.bias"),
        p(t, "ln.weight"),
        p(t, "ln.bias"),
        p(t, "l2.weight"),
        p(t, "l2.bias"),
    );
    let h = t.matmul_t(x, w1);
    let h = t.add_bias(h, b1);
    let h = t.elu(h, 1.0);
    let h = t.layer_norm(h, g, b, 1e-5);
    let y = t.matmul_t(h, w2);
    let y = t.add_bias(y, b2);
    let y = t.tanh(y);
    t.mean(y)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(16))]

    /// The network's gradients with respect to every parameter (through the store) and to its
    /// input (through the tape) match finite differences.
    #[test]
    fn two_layer_network_grad(
        (x, hidden, dout) in (1usize..5, 1usize..5, 2usize..6, 1usize..4)
            .prop_flat_map(|(n, din, h, o)| (matrix(n, din, -2.0, 2.0), Just(h), Just(o))),
        seed in any::<u64>(),
    ) {
        let mut store = network_store(x.ncols(), hidden, dout, seed);
        check_param_grads(&mut store, |t, s| {
            let xv = t.constant(x.as_ref());
            network_loss(t, s, xv)
        })?;
        let store = store;
        check_grads(std::slice::from_ref(&x), seed, |t, v| network_loss(t, &store, v[0]))?;
    }
}

proptest! {
    #![proptest_config(config())]

    /// One node feeding three ops: `u = tanh(x)` in `u ⊙ u + 2u`, where the gradients of all
    /// three uses add up.
    #[test]
    fn node_used_three_times(x in any_matrix(-2.0, 2.0), seed in any::<u64>()) {
        check_grads(std::slice::from_ref(&x), seed, |t, v| {
            let u = t.tanh(v[0]);
            let uu = t.mul(u, u);
            let u2 = t.scale(u, 2.0);
            t.add(uu, u2)
        })?;
        // The same in closed form: d/dx (u² + 2u) = (2u + 2)(1 − u²).
        let mut tape = Tape::new();
        let v = tape.input(x.as_ref());
        let u = tape.tanh(v);
        let uu = tape.mul(u, u);
        let u2 = tape.scale(u, 2.0);
        let y = tape.add(uu, u2);
        let loss = tape.sum(y);
        tape.backward(loss);
        let want = map(&x, |x| {
            let u = x.tanh();
            (2.0 * u + 2.0) * (1.0 - u * u)
        });
        assert_mats_close(tape.grad(v).unwrap(), &want, 1e-12, "three uses")?;
    }
}

/// `backward_with(out, R)` gives the gradients of `sum(out ⊙ R)`.
#[test]
fn backward_with_a_seed_matches_the_weighted_sum() {
    let x = mat_from(3, 2, &[0.3, -1.2, 2.0, 0.7, -0.4, 1.1]);
    let r = common::weights(11, 3, 2);
    let mut tape = Tape::<f64>::new();
    let v = tape.input(x.as_ref());
    let y = tape.softplus(v);
    let loss = weighted_sum(&mut tape, y, 11);
    tape.backward(loss);
    let via_loss = tape.grad(v).unwrap().clone();
    tape.backward_with(y, r.as_ref());
    assert_mats_close(tape.grad(v).unwrap(), &via_loss, 1e-15, "backward_with").unwrap();
}

// -------------------------------------------------------------------- reuse

/// The loss, the input gradient and every parameter gradient of one network step, as bits.
fn network_step(tape: &mut Tape<f64>, store: &mut ParamStore<f64>, x: &Mat<f64>) -> Vec<u64> {
    tape.clear();
    store.zero_grads();
    let xv = tape.input(x.as_ref());
    let loss = network_loss(tape, store, xv);
    tape.backward(loss);
    tape.accumulate_grads(store);
    let mut bits = vec![tape.scalar(loss).to_bits()];
    let g = tape.grad(xv).unwrap();
    bits.extend((0..g.ncols()).flat_map(|j| g.col_as_slice(j).iter().map(|v| v.to_bits())));
    for id in store.ids() {
        let g = store.grad(id);
        bits.extend((0..g.ncols()).flat_map(|j| g.col_as_slice(j).iter().map(|v| v.to_bits())));
    }
    bits
}

/// A cleared tape gives bit-identical values and gradients step after step, the same as a
/// fresh tape, also after a step that recorded a different graph with other shapes.
#[test]
fn cleared_tape_is_bit_identical_across_steps() {
    let x = map(&common::weights(3, 4, 3), |v| 2.0 * v);
    let mut store = network_store(3, 5, 2, 3);
    let mut tape = Tape::new();
    let first = network_step(&mut tape, &mut store, &x);
    for _ in 0..2 {
        assert_eq!(network_step(&mut tape, &mut store, &x), first);
    }
    // A different graph in between: wider, taller and with other ops on the same node ids.
    tape.clear();
    let big = tape.input(common::weights(9, 7, 6).as_ref());
    let s = tape.softmax(big);
    let l = tape.logsumexp(s);
    let loss = tape.sum(l);
    tape.backward(loss);
    assert_eq!(network_step(&mut tape, &mut store, &x), first);
    assert_eq!(network_step(&mut Tape::new(), &mut store, &x), first);
}

/// The check can fail: `stop_grad(x) ⊙ x` has tape gradient `x` but derivative `2x`, and
/// `check_grads` must report the difference.
#[test]
fn the_check_catches_a_wrong_gradient() {
    let x = mat_from(2, 2, &[0.5, -1.0, 1.5, 0.25]);
    let wrong = check_grads(std::slice::from_ref(&x), 1, |t, v| {
        let s = t.stop_grad(v[0]);
        t.mul(s, v[0])
    });
    assert!(wrong.is_err());
    let right = check_grads(std::slice::from_ref(&x), 1, |t, v| t.mul(v[0], v[0]));
    assert!(right.is_ok());
}
