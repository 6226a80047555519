//! Reverse-mode automatic differentiation on an arena tape.
//!
//! A [`Tape`] records one gradient step: every op appends a node holding its value, so node ids
//! increase and the record is already in topological order. [`Tape::backward`] walks it once in
//! reverse. [`Tape::clear`] forgets the nodes but keeps every buffer, so a step that builds the
//! same graph as the one before allocates nothing.
//!
//! Parameters live in a [`ParamStore`] outside the tape: [`Tape::param`] copies a value in (once
//! per step, however often the parameter is used), and [`Tape::accumulate_grads`] adds the
//! gradients back into the store.
//!
//! Binary element-wise ops broadcast: each operand has the output's shape, or 1 row, or 1
//! column, or both (`(n, d) + (1, d)` is a bias add, `(n, d) * (n, 1)` weights rows).
//!
//! ```
//! use midl_core::{Mat, Tape};
//! let mut tape = Tape::<f64>::new();
//! let x = tape.input(Mat::from_fn(2, 3, |i, j| (i + j) as f64).as_ref());
//! let y = tape.square(x);
//! let loss = tape.sum(y);
//! tape.backward(loss);
//! // d/dx Σ x² = 2x
//! assert_eq!(tape.grad(x).unwrap()[(1, 2)], 6.0);
//! ```

use faer::{Accum, Mat, MatMut, MatRef};

use crate::exec::{for_col_ranges, ColsMut};
use crate::gemm::{self, matmul};
use crate::kernels::{self, unary_backward_into_on, unary_forward_on, vectorized, Unary};
use crate::{Exec, Float, ParamId, ParamStore};
use std::ops::Range;

/// A node of a [`Tape`]: cheap to copy, valid until the tape is cleared.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Var(u32);

impl Var {
    fn idx(self) -> usize {
        self.0 as usize
    }
}

/// An element-wise function of two (broadcast) inputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Binary {
    Add,
    Sub,
    Mul,
    Div,
    Min,
    Max,
}

/// Reduction over a whole matrix, its rows or its columns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Reduce {
    /// `(n, d) -> (1, 1)`.
    All,
    /// Each row over its columns: `(n, d) -> (n, 1)`.
    Rows,
    /// Each column over its rows: `(n, d) -> (1, d)`.
    Cols,
}

#[derive(Clone, Copy, Debug)]
enum Op<T> {
    /// Data that needs no gradient.
    Constant,
    /// Data whose gradient is wanted (gradient checks, inputs of interest).
    Input,
    Param,
    /// `op(a) · op(b)`, `op` transposing where the flag says so.
    MatMul {
        a: Var,
        b: Var,
        ta: bool,
        tb: bool,
    },
    Binary(Binary, Var, Var),
    Unary(Unary<T>, Var),
    /// Over the columns of each row, with gain and bias of shape `(1, d)`. The node's aux
    /// buffer holds each row's mean and reciprocal standard deviation, `(n, 2)`.
    LayerNorm {
        x: Var,
        gain: Var,
        bias: Var,
    },
    Sum(Reduce, Var),
    Mean(Reduce, Var),
    /// Operands are `lists[start..start + len]`.
    ConcatCols {
        start: u32,
        len: u32,
    },
    SliceCols {
        a: Var,
        start: usize,
    },
    /// Row indices are `indices[start..start + len]`.
    GatherRows {
        a: Var,
        start: u32,
        len: u32,
    },
    /// Over the columns of each row.
    LogSoftmax(Var),
    /// Over the columns of each row.
    Softmax(Var),
    /// Over the columns of each row: `(n, d) -> (n, 1)`.
    LogSumExp(Var),
    StopGrad,
}

/// A reusable record of one differentiable computation. See the [module docs](self).
#[derive(Debug)]
pub struct Tape<T> {
    ops: Vec<Op<T>>,
    needs_grad: Vec<bool>,
    values: Vec<Mat<T>>,
    grads: Vec<Mat<T>>,
    aux: Vec<Mat<T>>,
    lists: Vec<Var>,
    indices: Vec<usize>,
    /// `param_vars[k]` is the node that holds parameter `k` in this step, if any.
    param_vars: Vec<Option<Var>>,
    /// Per-row scratch for reductions, `(n, 2)` at most.
    scratch: Mat<T>,
    /// During backward: whether node `i`'s gradient buffer holds a gradient yet. The first
    /// contribution writes it, later ones add, so no buffer is zero-filled first.
    has_grad: Vec<bool>,
    /// Scratch for [`product`]'s transposed copies.
    prod: ProductScratch<T>,
    backward_done: bool,
    /// The node the last backward pass started from; later nodes have no gradient.
    backward_target: usize,
    /// How the ops run (threads).
    exec: Exec,
}

impl<T: Float> Default for Tape<T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T: Float> Tape<T> {
    /// An empty tape that runs its ops on one thread.
    pub fn new() -> Self {
        Self::with_exec(Exec::SEQ)
    }

    /// An empty tape that runs its ops as `exec` says.
    pub fn with_exec(exec: Exec) -> Self {
        Self {
            ops: Vec::new(),
            needs_grad: Vec::new(),
            values: Vec::new(),
            grads: Vec::new(),
            aux: Vec::new(),
            lists: Vec::new(),
            indices: Vec::new(),
            param_vars: Vec::new(),
            scratch: Mat::new(),
            has_grad: Vec::new(),
            prod: ProductScratch::default(),
            backward_done: false,
            backward_target: 0,
            exec,
        }
    }

    /// How the tape runs its ops from now on (the values do not depend on it).
    pub fn set_exec(&mut self, exec: Exec) {
        self.exec = exec;
    }

    /// How the tape runs its ops.
    pub fn exec(&self) -> Exec {
        self.exec
    }

    /// Forgets every node, keeping all buffers for the next step.
    pub fn clear(&mut self) {
        self.ops.clear();
        self.needs_grad.clear();
        self.lists.clear();
        self.indices.clear();
        self.param_vars.iter_mut().for_each(|p| *p = None);
        self.backward_done = false;
    }

    /// Number of nodes recorded since the last [`clear`](Self::clear).
    pub fn len(&self) -> usize {
        self.ops.len()
    }

    /// Whether no node is recorded.
    pub fn is_empty(&self) -> bool {
        self.ops.is_empty()
    }

    /// The value of a node.
    pub fn value(&self, v: Var) -> &Mat<T> {
        &self.values[v.idx()]
    }

    /// The value of a `(1, 1)` node as a scalar.
    #[track_caller]
    pub fn scalar(&self, v: Var) -> T {
        let m = self.value(v);
        assert_eq!(
            (m.nrows(), m.ncols()),
            (1, 1),
            "scalar() of a non-scalar node"
        );
        m[(0, 0)]
    }

    /// `(rows, cols)` of a node.
    pub fn shape(&self, v: Var) -> (usize, usize) {
        let m = self.value(v);
        (m.nrows(), m.ncols())
    }

    /// The gradient of the last [`backward`](Self::backward) target with respect to `v`, or
    /// `None` when `v` does not depend on an input or parameter (or backward has not run).
    pub fn grad(&self, v: Var) -> Option<&Mat<T>> {
        let reached = self.backward_done && v.idx() <= self.backward_target;
        (reached && self.needs_grad[v.idx()]).then(|| &self.grads[v.idx()])
    }

    // ---------------------------------------------------------------- recording helpers

    /// Appends a node whose value buffer has shape `(rows, cols)`; the op must overwrite it.
    fn push(&mut self, op: Op<T>, needs_grad: bool, rows: usize, cols: usize) -> usize {
        let i = self.ops.len();
        assert!(i < u32::MAX as usize, "tape has too many nodes");
        self.ops.push(op);
        self.needs_grad.push(needs_grad);
        if self.values.len() <= i {
            self.values.push(Mat::new());
            self.grads.push(Mat::new());
            self.aux.push(Mat::new());
        }
        self.values[i].resize_with(rows, cols, |_, _| T::ZERO);
        i
    }

    /// The buffers of node `i` (mutable) and of all earlier nodes (shared).
    fn split(&mut self, i: usize) -> (&[Mat<T>], &mut Mat<T>) {
        let (before, rest) = self.values.split_at_mut(i);
        (before, &mut rest[0])
    }

    fn ng(&self, v: Var) -> bool {
        self.needs_grad[v.idx()]
    }

    fn leaf(&mut self, op: Op<T>, needs_grad: bool, x: MatRef<'_, T>) -> Var {
        let i = self.push(op, needs_grad, x.nrows(), x.ncols());
        self.values[i].copy_from(x);
        Var(i as u32)
    }

    // ---------------------------------------------------------------- leaves

    /// Data that needs no gradient (a batch of observations, targets).
    pub fn constant(&mut self, x: MatRef<'_, T>) -> Var {
        self.leaf(Op::Constant, false, x)
    }

    /// Data whose gradient is wanted: [`grad`](Self::grad) reports it after backward.
    pub fn input(&mut self, x: MatRef<'_, T>) -> Var {
        self.leaf(Op::Input, true, x)
    }

    /// A parameter of `store`. The value is copied in on first use in this step; later calls
    /// return the same node, so gradients from every use add up.
    pub fn param(&mut self, store: &ParamStore<T>, id: ParamId) -> Var {
        if self.param_vars.len() <= id.index() {
            self.param_vars.resize(id.index() + 1, None);
        }
        if let Some(v) = self.param_vars[id.index()] {
            return v;
        }
        let v = self.leaf(Op::Param, true, store.value(id).as_ref());
        self.param_vars[id.index()] = Some(v);
        v
    }

    // ---------------------------------------------------------------- products

    /// `a · b`: `(m, k) · (k, n) -> (m, n)`.
    #[track_caller]
    pub fn matmul(&mut self, a: Var, b: Var) -> Var {
        self.matmul_op(a, b, false, false)
    }

    /// `a · bᵀ`: `(m, k) · (n, k)ᵀ -> (m, n)`. With `b` a weight stored `[out, in]` as in
    /// PyTorch's `nn.Linear`, this is the layer's product.
    #[track_caller]
    pub fn matmul_t(&mut self, a: Var, b: Var) -> Var {
        self.matmul_op(a, b, false, true)
    }

    /// `aᵀ · b`: `(k, m)ᵀ · (k, n) -> (m, n)`.
    #[track_caller]
    pub fn t_matmul(&mut self, a: Var, b: Var) -> Var {
        self.matmul_op(a, b, true, false)
    }

    #[track_caller]
    fn matmul_op(&mut self, a: Var, b: Var, ta: bool, tb: bool) -> Var {
        let (ar, ac) = self.shape(a);
        let (br, bc) = self.shape(b);
        let (m, k) = if ta { (ac, ar) } else { (ar, ac) };
        let (k2, n) = if tb { (bc, br) } else { (br, bc) };
        assert_eq!(
            k, k2,
            "matmul: inner dimensions differ ({ar}x{ac} and {br}x{bc}, ta={ta}, tb={tb})"
        );
        let ng = self.ng(a) || self.ng(b);
        let i = self.push(Op::MatMul { a, b, ta, tb }, ng, m, n);
        let (before, rest) = self.values.split_at_mut(i);
        let av = transpose_if(before[a.idx()].as_ref(), ta);
        let bv = transpose_if(before[b.idx()].as_ref(), tb);
        product(
            rest[0].as_mut(),
            Accum::Replace,
            av,
            bv,
            &mut self.prod,
            self.exec,
        );
        Var(i as u32)
    }

    // ---------------------------------------------------------------- element-wise

    #[track_caller]
    fn binary(&mut self, op: Binary, a: Var, b: Var) -> Var {
        let (ar, ac) = self.shape(a);
        let (br, bc) = self.shape(b);
        let rows = broadcast_dim(ar, br, "rows");
        let cols = broadcast_dim(ac, bc, "columns");
        let ng = self.ng(a) || self.ng(b);
        let i = self.push(Op::Binary(op, a, b), ng, rows, cols);
        let exec = self.exec;
        let (vals, out) = self.split(i);
        let (av, bv) = (&vals[a.idx()], &vals[b.idx()]);
        let out = ColsMut::new(out);
        for_col_ranges(exec, cols, rows, &|js| {
            let (o, js) = (&out, js.clone());
            vectorized(
                exec.isa(),
                #[inline(always)]
                || match op {
                    Binary::Add => binary_cols(|x, y| x + y, av, bv, o, js),
                    Binary::Sub => binary_cols(|x, y| x - y, av, bv, o, js),
                    Binary::Mul => binary_cols(|x, y| x * y, av, bv, o, js),
                    Binary::Div => binary_cols(|x, y| x / y, av, bv, o, js),
                    Binary::Min => binary_cols(|x, y| if x <= y { x } else { y }, av, bv, o, js),
                    Binary::Max => binary_cols(|x, y| if x >= y { x } else { y }, av, bv, o, js),
                },
            )
        });
        Var(i as u32)
    }

    /// `a + b`, broadcasting.
    #[track_caller]
    pub fn add(&mut self, a: Var, b: Var) -> Var {
        self.binary(Binary::Add, a, b)
    }

    /// `x + bias` with `bias` of shape `(1, d)` added to every row of `x: (n, d)`.
    #[track_caller]
    pub fn add_bias(&mut self, x: Var, bias: Var) -> Var {
        assert_eq!(
            self.shape(bias).0,
            1,
            "add_bias: the bias must have one row"
        );
        assert_eq!(
            self.shape(bias).1,
            self.shape(x).1,
            "add_bias: bias width differs"
        );
        self.binary(Binary::Add, x, bias)
    }

    /// `a − b`, broadcasting.
    #[track_caller]
    pub fn sub(&mut self, a: Var, b: Var) -> Var {
        self.binary(Binary::Sub, a, b)
    }

    /// `a · b` element-wise, broadcasting.
    #[track_caller]
    pub fn mul(&mut self, a: Var, b: Var) -> Var {
        self.binary(Binary::Mul, a, b)
    }

    /// `a / b` element-wise, broadcasting.
    #[track_caller]
    pub fn div(&mut self, a: Var, b: Var) -> Var {
        self.binary(Binary::Div, a, b)
    }

    /// `min(a, b)` element-wise, broadcasting; the gradient goes to `a` on ties.
    #[track_caller]
    pub fn min(&mut self, a: Var, b: Var) -> Var {
        self.binary(Binary::Min, a, b)
    }

    /// `max(a, b)` element-wise, broadcasting; the gradient goes to `a` on ties.
    #[track_caller]
    pub fn max(&mut self, a: Var, b: Var) -> Var {
        self.binary(Binary::Max, a, b)
    }

    fn unary(&mut self, op: Unary<T>, x: Var) -> Var {
        let (r, c) = self.shape(x);
        let i = self.push(Op::Unary(op, x), self.ng(x), r, c);
        let exec = self.exec;
        let (vals, out) = self.split(i);
        let xv = &vals[x.idx()];
        let out = ColsMut::new(out);
        for_col_ranges(exec, c, r, &|cols| {
            for j in cols {
                // SAFETY: each column is written by one thread.
                unary_forward_on(exec.isa(), op, xv.col_as_slice(j), unsafe { out.col(j) });
            }
        });
        Var(i as u32)
    }

    /// `c · x`.
    pub fn scale(&mut self, x: Var, c: T) -> Var {
        self.unary(Unary::Scale(c), x)
    }
    /// `x + c`.
    pub fn add_scalar(&mut self, x: Var, c: T) -> Var {
        self.unary(Unary::AddScalar(c), x)
    }
    /// `−x`.
    pub fn neg(&mut self, x: Var) -> Var {
        self.unary(Unary::Neg, x)
    }
    /// `e^x`.
    pub fn exp(&mut self, x: Var) -> Var {
        self.unary(Unary::Exp, x)
    }
    /// `ln x`.
    pub fn log(&mut self, x: Var) -> Var {
        self.unary(Unary::Log, x)
    }
    /// `x²`.
    pub fn square(&mut self, x: Var) -> Var {
        self.unary(Unary::Square, x)
    }
    /// `√x`.
    pub fn sqrt(&mut self, x: Var) -> Var {
        self.unary(Unary::Sqrt, x)
    }
    /// `|x|`.
    pub fn abs(&mut self, x: Var) -> Var {
        self.unary(Unary::Abs, x)
    }
    /// `x^p` for a constant `p`.
    pub fn powf(&mut self, x: Var, p: T) -> Var {
        self.unary(Unary::Powf(p), x)
    }
    /// `min(max(x, lo), hi)`; the gradient passes where `lo ≤ x ≤ hi`.
    #[track_caller]
    pub fn clamp(&mut self, x: Var, lo: T, hi: T) -> Var {
        assert!(lo <= hi, "clamp: lo > hi");
        self.unary(Unary::Clamp(lo, hi), x)
    }
    /// `max(x, 0)`.
    pub fn relu(&mut self, x: Var) -> Var {
        self.unary(Unary::Relu, x)
    }
    /// ELU with slope `alpha` on the negative side (PyTorch's default is 1).
    pub fn elu(&mut self, x: Var, alpha: T) -> Var {
        self.unary(Unary::Elu(alpha), x)
    }
    /// `tanh x`.
    pub fn tanh(&mut self, x: Var) -> Var {
        self.unary(Unary::Tanh, x)
    }
    /// `1 / (1 + e^−x)`.
    pub fn sigmoid(&mut self, x: Var) -> Var {
        self.unary(Unary::Sigmoid, x)
    }
    /// `ln(1 + e^x)`, overflow-free.
    pub fn softplus(&mut self, x: Var) -> Var {
        self.unary(Unary::Softplus, x)
    }
    /// `x · tanh(softplus(x))`.
    pub fn mish(&mut self, x: Var) -> Var {
        self.unary(Unary::Mish, x)
    }

    /// The value of `x` with no gradient flowing back through it.
    pub fn stop_grad(&mut self, x: Var) -> Var {
        let (r, c) = self.shape(x);
        let i = self.push(Op::StopGrad, false, r, c);
        let (vals, out) = self.split(i);
        out.copy_from(&vals[x.idx()]);
        Var(i as u32)
    }

    // ---------------------------------------------------------------- layer norm

    /// Layer normalisation over the columns of each row, `x: (n, d)`, with learnable
    /// `gain, bias: (1, d)`: `(x − mean) / √(var + eps) · gain + bias`, the variance biased
    /// (divided by `d`) as in PyTorch's `nn.LayerNorm`.
    #[track_caller]
    pub fn layer_norm(&mut self, x: Var, gain: Var, bias: Var, eps: T) -> Var {
        let (n, d) = self.shape(x);
        assert_eq!(self.shape(gain), (1, d), "layer_norm: gain must be (1, d)");
        assert_eq!(self.shape(bias), (1, d), "layer_norm: bias must be (1, d)");
        let ng = self.ng(x) || self.ng(gain) || self.ng(bias);
        let i = self.push(Op::LayerNorm { x, gain, bias }, ng, n, d);
        self.aux[i].resize_with(n, 2, |_, _| T::ZERO);
        let inv_d = T::ONE / T::of(d as f64);
        let (vals, out) = self.values.split_at_mut(i);
        let (out, aux) = (&mut out[0], &mut self.aux[i]);
        let xv = &vals[x.idx()];
        let (gv, bv) = (&vals[gain.idx()], &vals[bias.idx()]);
        vectorized(
            self.exec.isa(),
            #[inline(always)]
            || {
                // Mean, then variance about it (two passes: stable for large offsets).
                aux.col_as_slice_mut(0).fill(T::ZERO);
                aux.col_as_slice_mut(1).fill(T::ZERO);
                for j in 0..d {
                    let mean = aux.col_as_slice_mut(0);
                    mean.iter_mut()
                        .zip(xv.col_as_slice(j))
                        .for_each(|(m, &x)| *m += x);
                }
                aux.col_as_slice_mut(0).iter_mut().for_each(|m| *m *= inv_d);
                for j in 0..d {
                    let (mean, var) = two_cols(aux);
                    var.iter_mut()
                        .zip(mean.iter())
                        .zip(xv.col_as_slice(j))
                        .for_each(|((v, &m), &x)| {
                            let c = x - m;
                            *v += c * c;
                        });
                }
                aux.col_as_slice_mut(1)
                    .iter_mut()
                    .for_each(|v| *v = T::ONE / (*v * inv_d + eps).sqrt());
                for j in 0..d {
                    let (g, b) = (gv[(0, j)], bv[(0, j)]);
                    let (mean, rstd) = (aux.col_as_slice(0), aux.col_as_slice(1));
                    out.col_as_slice_mut(j)
                        .iter_mut()
                        .zip(xv.col_as_slice(j))
                        .zip(mean.iter().zip(rstd))
                        .for_each(|((o, &x), (&m, &r))| *o = (x - m) * r * g + b);
                }
            },
        );
        Var(i as u32)
    }

    // ---------------------------------------------------------------- reductions

    fn reduce(&mut self, mean: bool, how: Reduce, x: Var) -> Var {
        let (n, d) = self.shape(x);
        let (r, c) = match how {
            Reduce::All => (1, 1),
            Reduce::Rows => (n, 1),
            Reduce::Cols => (1, d),
        };
        let op = if mean {
            Op::Mean(how, x)
        } else {
            Op::Sum(how, x)
        };
        let i = self.push(op, self.ng(x), r, c);
        let isa = self.exec.isa();
        let (vals, out) = self.split(i);
        let xv = &vals[x.idx()];
        let count = match how {
            Reduce::All => n * d,
            Reduce::Rows => d,
            Reduce::Cols => n,
        };
        let k = if mean {
            T::ONE / T::of(count as f64)
        } else {
            T::ONE
        };
        vectorized(
            isa,
            #[inline(always)]
            || match how {
                Reduce::All => {
                    let s: T = (0..d).map(|j| kernels::sum(xv.col_as_slice(j))).sum();
                    out[(0, 0)] = s * k;
                }
                Reduce::Rows => {
                    let o = out.col_as_slice_mut(0);
                    o.fill(T::ZERO);
                    for j in 0..d {
                        add_into(o, xv.col_as_slice(j));
                    }
                    o.iter_mut().for_each(|o| *o *= k);
                }
                Reduce::Cols => {
                    for j in 0..d {
                        out[(0, j)] = kernels::sum(xv.col_as_slice(j)) * k;
                    }
                }
            },
        );
        Var(i as u32)
    }

    /// Sum of all elements, `(1, 1)`.
    pub fn sum(&mut self, x: Var) -> Var {
        self.reduce(false, Reduce::All, x)
    }
    /// Mean of all elements, `(1, 1)`.
    pub fn mean(&mut self, x: Var) -> Var {
        self.reduce(true, Reduce::All, x)
    }
    /// Sum of each row over its columns: `(n, d) -> (n, 1)`.
    pub fn row_sum(&mut self, x: Var) -> Var {
        self.reduce(false, Reduce::Rows, x)
    }
    /// Mean of each row over its columns: `(n, d) -> (n, 1)`.
    pub fn row_mean(&mut self, x: Var) -> Var {
        self.reduce(true, Reduce::Rows, x)
    }
    /// Sum of each column over its rows: `(n, d) -> (1, d)`.
    pub fn col_sum(&mut self, x: Var) -> Var {
        self.reduce(false, Reduce::Cols, x)
    }
    /// Mean of each column over its rows: `(n, d) -> (1, d)`.
    pub fn col_mean(&mut self, x: Var) -> Var {
        self.reduce(true, Reduce::Cols, x)
    }

    // ---------------------------------------------------------------- shape ops

    /// Columns of `xs` side by side; all have the same number of rows.
    #[track_caller]
    pub fn concat_cols(&mut self, xs: &[Var]) -> Var {
        assert!(!xs.is_empty(), "concat_cols of nothing");
        let n = self.shape(xs[0]).0;
        let mut d = 0;
        let mut ng = false;
        for &x in xs {
            assert_eq!(self.shape(x).0, n, "concat_cols: row counts differ");
            d += self.shape(x).1;
            ng |= self.ng(x);
        }
        let start = self.lists.len();
        self.lists.extend_from_slice(xs);
        let op = Op::ConcatCols {
            start: start as u32,
            len: xs.len() as u32,
        };
        let i = self.push(op, ng, n, d);
        let (vals, out) = self.values.split_at_mut(i);
        let out = &mut out[0];
        let mut c = 0;
        for x in &self.lists[start..] {
            let xv = &vals[x.idx()];
            out.as_mut().subcols_mut(c, xv.ncols()).copy_from(xv);
            c += xv.ncols();
        }
        Var(i as u32)
    }

    /// Columns `start .. start + len` of `x`.
    #[track_caller]
    pub fn slice_cols(&mut self, x: Var, start: usize, len: usize) -> Var {
        let (n, d) = self.shape(x);
        assert!(start + len <= d, "slice_cols: {start}+{len} > {d} columns");
        let i = self.push(Op::SliceCols { a: x, start }, self.ng(x), n, len);
        let (vals, out) = self.split(i);
        out.copy_from(vals[x.idx()].as_ref().subcols(start, len));
        Var(i as u32)
    }

    /// Rows `x[idx[0]], x[idx[1]], ...`: `(n, d) -> (idx.len(), d)`. Indices may repeat.
    #[track_caller]
    pub fn gather_rows(&mut self, x: Var, idx: &[usize]) -> Var {
        let (n, d) = self.shape(x);
        assert!(
            idx.iter().all(|&r| r < n),
            "gather_rows: index out of range ({n} rows)"
        );
        let start = self.indices.len();
        self.indices.extend_from_slice(idx);
        let op = Op::GatherRows {
            a: x,
            start: start as u32,
            len: idx.len() as u32,
        };
        let i = self.push(op, self.ng(x), idx.len(), d);
        let (vals, out) = self.values.split_at_mut(i);
        let (xv, out) = (&vals[x.idx()], &mut out[0]);
        let idx = &self.indices[start..];
        for j in 0..d {
            let src = xv.col_as_slice(j);
            out.col_as_slice_mut(j)
                .iter_mut()
                .zip(idx)
                .for_each(|(o, &r)| *o = src[r]);
        }
        Var(i as u32)
    }

    // ---------------------------------------------------------------- softmax family

    /// Writes each row's maximum into `scratch` column 0 and `logsumexp` into column 1.
    fn row_logsumexp(scratch: &mut Mat<T>, x: &Mat<T>) {
        let (n, d) = (x.nrows(), x.ncols());
        scratch.resize_with(n, 2, |_, _| T::ZERO);
        let (mx, s) = two_cols(scratch);
        mx.fill(-T::infinity());
        for j in 0..d {
            mx.iter_mut()
                .zip(x.col_as_slice(j))
                .for_each(|(m, &x)| *m = m.max(x));
        }
        // A row of −∞ has logsumexp −∞; shifting by 0 keeps it from becoming NaN.
        mx.iter_mut().for_each(|m| {
            if !m.is_finite() {
                *m = T::ZERO
            }
        });
        s.fill(T::ZERO);
        for j in 0..d {
            s.iter_mut()
                .zip(mx.iter())
                .zip(x.col_as_slice(j))
                .for_each(|((s, &m), &x)| *s += (x - m).exp());
        }
        // The shift and ln Σ stay apart: at |m| ≳ 1e7 (f32) `m + ln s` rounds to `m`, and
        // `x − (m + ln s)` would lose the ln s that tied maxima need.
        s.iter_mut().for_each(|s| *s = s.ln());
    }

    /// `log Σ_j e^{x_ij}` of each row: `(n, d) -> (n, 1)`, stable for any magnitude.
    pub fn logsumexp(&mut self, x: Var) -> Var {
        let n = self.shape(x).0;
        let i = self.push(Op::LogSumExp(x), self.ng(x), n, 1);
        let (vals, out) = self.values.split_at_mut(i);
        Self::row_logsumexp(&mut self.scratch, &vals[x.idx()]);
        let (m, l) = (self.scratch.col_as_slice(0), self.scratch.col_as_slice(1));
        out[0]
            .col_as_slice_mut(0)
            .iter_mut()
            .zip(m.iter().zip(l))
            .for_each(|(o, (&m, &l))| *o = m + l);
        // The backward pass needs the shift and ln Σ apart (see `row_logsumexp`).
        self.aux[i].resize_with(n, 2, |_, _| T::ZERO);
        self.aux[i].copy_from(&self.scratch);
        Var(i as u32)
    }

    fn softmax_like(&mut self, x: Var, log: bool) -> Var {
        let (n, d) = self.shape(x);
        let op = if log {
            Op::LogSoftmax(x)
        } else {
            Op::Softmax(x)
        };
        let i = self.push(op, self.ng(x), n, d);
        let (vals, out) = self.values.split_at_mut(i);
        let (xv, out) = (&vals[x.idx()], &mut out[0]);
        Self::row_logsumexp(&mut self.scratch, xv);
        let (mx, lns) = (self.scratch.col_as_slice(0), self.scratch.col_as_slice(1));
        for j in 0..d {
            let o = out.col_as_slice_mut(j);
            o.iter_mut()
                .zip(xv.col_as_slice(j))
                .zip(mx.iter().zip(lns))
                .for_each(|((o, &x), (&m, &l))| {
                    let y = (x - m) - l;
                    *o = if log { y } else { y.exp() };
                });
        }
        Var(i as u32)
    }

    /// `x − logsumexp(x)` over the columns of each row.
    pub fn log_softmax(&mut self, x: Var) -> Var {
        self.softmax_like(x, true)
    }

    /// `e^x / Σ e^x` over the columns of each row.
    pub fn softmax(&mut self, x: Var) -> Var {
        self.softmax_like(x, false)
    }

    // ---------------------------------------------------------------- backward

    /// Computes the gradient of the scalar `loss` (shape `(1, 1)`) with respect to every node
    /// it depends on. Read them with [`grad`](Self::grad); move the parameter gradients into
    /// their store with [`accumulate_grads`](Self::accumulate_grads).
    #[track_caller]
    pub fn backward(&mut self, loss: Var) {
        assert_eq!(
            self.shape(loss),
            (1, 1),
            "backward: the loss must be a (1, 1) node"
        );
        self.backward_from(loss, None);
    }

    /// Like [`backward`](Self::backward) for a node of any shape, seeded with `seed` (the
    /// gradient of some scalar with respect to `out`, same shape as `out`).
    #[track_caller]
    pub fn backward_with(&mut self, out: Var, seed: MatRef<'_, T>) {
        assert_eq!(
            self.shape(out),
            (seed.nrows(), seed.ncols()),
            "backward_with: seed shape"
        );
        self.backward_from(out, Some(seed));
    }

    fn backward_from(&mut self, out: Var, seed: Option<MatRef<'_, T>>) {
        let last = out.idx();
        // Shapes only: a buffer is written by the first gradient that reaches it.
        for i in 0..=last {
            if self.needs_grad[i] {
                let (r, c) = (self.values[i].nrows(), self.values[i].ncols());
                self.grads[i].resize_with(r, c, |_, _| T::ZERO);
            }
        }
        self.has_grad.clear();
        self.has_grad.resize(last + 1, false);
        self.backward_done = true;
        self.backward_target = last;
        if self.needs_grad[last] {
            match seed {
                Some(s) => self.grads[last].copy_from(s),
                None => self.grads[last][(0, 0)] = T::ONE,
            }
            self.has_grad[last] = true;
            // A node no gradient reached contributes nothing: it is skipped.
            for i in (0..=last).rev() {
                if self.has_grad[i] {
                    self.backward_node(i);
                }
            }
        }
        // What the loss does not depend on has gradient zero.
        for i in 0..=last {
            if self.needs_grad[i] && !self.has_grad[i] {
                self.grads[i].fill(T::ZERO);
            }
        }
    }

    /// Adds the gradient of every parameter node into `store`'s gradients (after
    /// [`backward`](Self::backward)); parameters the loss does not depend on are left alone.
    pub fn accumulate_grads(&self, store: &mut ParamStore<T>) {
        assert!(self.backward_done, "accumulate_grads before backward");
        for (k, v) in self.param_vars.iter().enumerate() {
            if let Some(v) = v {
                if v.idx() > self.backward_target {
                    continue; // recorded after the loss: backward did not reach it
                }
                let g = store.grad_mut(ParamId(k));
                let src = &self.grads[v.idx()];
                if src.nrows() != g.nrows() || src.ncols() != g.ncols() {
                    continue; // not reached by backward (created after the loss)
                }
                vectorized(
                    self.exec.isa(),
                    #[inline(always)]
                    || {
                        for j in 0..g.ncols() {
                            add_into(g.col_as_slice_mut(j), src.col_as_slice(j));
                        }
                    },
                );
            }
        }
    }

    /// Backward of node `i`: adds its gradient's contribution into its operands' gradients
    /// (writes it, for an operand that holds no gradient yet).
    fn backward_node(&mut self, i: usize) {
        let (op, exec) = (self.ops[i], self.exec);
        let (gl, gr) = self.grads.split_at_mut(i);
        let g = &gr[0];
        let vals = &self.values;
        let ng = &self.needs_grad;
        let has = &mut self.has_grad;
        let y = &vals[i];
        match op {
            Op::Constant | Op::Input | Op::Param | Op::StopGrad => {}
            Op::MatMul { a, b, ta, tb } => {
                let (av, bv) = (vals[a.idx()].as_ref(), vals[b.idx()].as_ref());
                let g = g.as_ref();
                let prod = &mut self.prod;
                // C = op(A) op(B). dA = dC op(B)ᵀ (then transposed back if ta); dB likewise.
                if ng[a.idx()] {
                    let accum = if claim(has, a) {
                        Accum::Add
                    } else {
                        Accum::Replace
                    };
                    let da = gl[a.idx()].as_mut();
                    if ta {
                        // A is (k, m): dA = op(B) dCᵀ.
                        product(da, accum, transpose_if(bv, tb), g.transpose(), prod, exec);
                    } else {
                        product(da, accum, g, transpose_if(bv, !tb), prod, exec);
                    }
                }
                if ng[b.idx()] {
                    let accum = if claim(has, b) {
                        Accum::Add
                    } else {
                        Accum::Replace
                    };
                    let db = gl[b.idx()].as_mut();
                    if tb {
                        // B is (n, k): dB = dCᵀ op(A).
                        product(db, accum, g.transpose(), transpose_if(av, ta), prod, exec);
                    } else {
                        product(db, accum, transpose_if(av, !ta), g, prod, exec);
                    }
                }
            }
            Op::Binary(op, a, b) => {
                let (av, bv) = (&vals[a.idx()], &vals[b.idx()]);
                if ng[a.idx()] {
                    let acc = claim(has, a);
                    binary_backward(exec, op, true, av, bv, g, &mut gl[a.idx()], acc);
                }
                if ng[b.idx()] {
                    let acc = claim(has, b);
                    binary_backward(exec, op, false, av, bv, g, &mut gl[b.idx()], acc);
                }
            }
            Op::Unary(op, x) => {
                let xv = &vals[x.idx()];
                let acc = claim(has, x);
                let dx = ColsMut::new(&mut gl[x.idx()]);
                for_col_ranges(exec, xv.ncols(), xv.nrows(), &|cols| {
                    for j in cols {
                        let (xc, yc, gc) =
                            (xv.col_as_slice(j), y.col_as_slice(j), g.col_as_slice(j));
                        // SAFETY: each column is written by one thread.
                        let dx = unsafe { dx.col(j) };
                        unary_backward_into_on(exec.isa(), op, xc, yc, gc, dx, acc);
                    }
                });
            }
            Op::LayerNorm { x, gain, bias } => {
                let scratch = &mut self.scratch;
                let aux = &self.aux[i];
                vectorized(
                    exec.isa(),
                    #[inline(always)]
                    || {
                        let (mean, rstd) = (aux.col_as_slice(0), aux.col_as_slice(1));
                        let (xv, gv) = (&vals[x.idx()], &vals[gain.idx()]);
                        let (n, d) = (xv.nrows(), xv.ncols());
                        for v in [gain, bias] {
                            if ng[v.idx()] {
                                zero_unless_claimed(has, v, &mut gl[v.idx()]);
                            }
                        }
                        if ng[gain.idx()] || ng[bias.idx()] {
                            for j in 0..d {
                                let (xc, gc) = (&xv.col_as_slice(j)[..n], &g.col_as_slice(j)[..n]);
                                let (mut sg, mut sb) = (T::ZERO, T::ZERO);
                                for r in 0..n {
                                    let xhat = (xc[r] - mean[r]) * rstd[r];
                                    sg += gc[r] * xhat;
                                    sb += gc[r];
                                }
                                if ng[gain.idx()] {
                                    gl[gain.idx()][(0, j)] += sg;
                                }
                                if ng[bias.idx()] {
                                    gl[bias.idx()][(0, j)] += sb;
                                }
                            }
                        }
                        if ng[x.idx()] {
                            // dx = rstd · (ĝ − mean_j ĝ − x̂ · mean_j(ĝ x̂)), with ĝ = g · gain.
                            scratch.resize_with(n, 2, |_, _| T::ZERO);
                            let (s1, s2) = two_cols(scratch);
                            s1.fill(T::ZERO);
                            s2.fill(T::ZERO);
                            for j in 0..d {
                                let w = gv[(0, j)];
                                let (xc, gc) = (xv.col_as_slice(j), g.col_as_slice(j));
                                for r in 0..n {
                                    let gh = gc[r] * w;
                                    s1[r] += gh;
                                    s2[r] += gh * (xc[r] - mean[r]) * rstd[r];
                                }
                            }
                            let inv_d = T::ONE / T::of(d as f64);
                            zero_unless_claimed(has, x, &mut gl[x.idx()]);
                            let dx = &mut gl[x.idx()];
                            for j in 0..d {
                                let w = gv[(0, j)];
                                let (xc, gc) = (xv.col_as_slice(j), g.col_as_slice(j));
                                let dc = dx.col_as_slice_mut(j);
                                for r in 0..n {
                                    let xhat = (xc[r] - mean[r]) * rstd[r];
                                    dc[r] += rstd[r] * (gc[r] * w - (s1[r] + xhat * s2[r]) * inv_d);
                                }
                            }
                        }
                    },
                );
            }
            Op::Sum(how, x) | Op::Mean(how, x) => {
                let acc = claim(has, x);
                let dx = &mut gl[x.idx()];
                let (n, d) = (dx.nrows(), dx.ncols());
                let k = if matches!(op, Op::Mean(..)) {
                    T::ONE
                        / T::of(match how {
                            Reduce::All => n * d,
                            Reduce::Rows => d,
                            Reduce::Cols => n,
                        } as f64)
                } else {
                    T::ONE
                };
                vectorized(
                    exec.isa(),
                    #[inline(always)]
                    || {
                        for j in 0..d {
                            let dc = dx.col_as_slice_mut(j);
                            match how {
                                Reduce::All => fill_or_add(acc, dc, g[(0, 0)] * k),
                                Reduce::Rows => {
                                    let gc = &g.col_as_slice(0)[..dc.len()];
                                    if acc {
                                        dc.iter_mut().zip(gc).for_each(|(d, &g)| *d += g * k);
                                    } else {
                                        dc.iter_mut().zip(gc).for_each(|(d, &g)| *d = g * k);
                                    }
                                }
                                Reduce::Cols => fill_or_add(acc, dc, g[(0, j)] * k),
                            }
                        }
                    },
                );
            }
            Op::ConcatCols { start, len } => {
                let mut c = 0;
                for x in &self.lists[start as usize..(start + len) as usize] {
                    let w = vals[x.idx()].ncols();
                    if ng[x.idx()] {
                        let acc = claim(has, *x);
                        let dx = &mut gl[x.idx()];
                        for j in 0..w {
                            let (dc, gc) = (dx.col_as_slice_mut(j), g.col_as_slice(c + j));
                            if acc {
                                add_into(dc, gc);
                            } else {
                                dc.copy_from_slice(gc);
                            }
                        }
                    }
                    c += w;
                }
            }
            Op::SliceCols { a, start } => {
                zero_unless_claimed(has, a, &mut gl[a.idx()]);
                let dx = &mut gl[a.idx()];
                for j in 0..g.ncols() {
                    add_into(dx.col_as_slice_mut(start + j), g.col_as_slice(j));
                }
            }
            Op::GatherRows { a, start, len } => {
                let idx = &self.indices[start as usize..(start + len) as usize];
                zero_unless_claimed(has, a, &mut gl[a.idx()]);
                let dx = &mut gl[a.idx()];
                for j in 0..g.ncols() {
                    let dc = dx.col_as_slice_mut(j);
                    for (&r, &gv) in idx.iter().zip(g.col_as_slice(j)) {
                        dc[r] += gv;
                    }
                }
            }
            Op::LogSoftmax(x) => {
                // dx = g − softmax · Σ_j g.
                let (n, d) = (y.nrows(), y.ncols());
                let s = row_sums(&mut self.scratch, g, n, d);
                zero_unless_claimed(has, x, &mut gl[x.idx()]);
                let dx = &mut gl[x.idx()];
                for j in 0..d {
                    let dc = dx.col_as_slice_mut(j);
                    let (gc, yc) = (g.col_as_slice(j), y.col_as_slice(j));
                    for r in 0..n {
                        dc[r] += gc[r] - yc[r].exp() * s[r];
                    }
                }
            }
            Op::Softmax(x) => {
                // dx = y · (g − Σ_j g y).
                let (n, d) = (y.nrows(), y.ncols());
                self.scratch.resize_with(n, 2, |_, _| T::ZERO);
                let s = self.scratch.col_as_slice_mut(0);
                s.fill(T::ZERO);
                for j in 0..d {
                    s.iter_mut()
                        .zip(g.col_as_slice(j))
                        .zip(y.col_as_slice(j))
                        .for_each(|((s, &g), &y)| *s += g * y);
                }
                zero_unless_claimed(has, x, &mut gl[x.idx()]);
                let dx = &mut gl[x.idx()];
                for j in 0..d {
                    let dc = dx.col_as_slice_mut(j);
                    let (gc, yc) = (g.col_as_slice(j), y.col_as_slice(j));
                    for r in 0..n {
                        dc[r] += yc[r] * (gc[r] - s[r]);
                    }
                }
            }
            Op::LogSumExp(x) => {
                // dx_ij = g_i · e^{(x_ij − m_i) − ln Σ_i}, with the shift m and ln Σ kept apart
                // (`y_i = m_i + ln Σ_i` rounds to `m_i` at large magnitudes).
                let xv = &vals[x.idx()];
                let aux = &self.aux[i];
                let (gc, yc) = (g.col_as_slice(0), y.col_as_slice(0));
                let (mc, lc) = (aux.col_as_slice(0), aux.col_as_slice(1));
                zero_unless_claimed(has, x, &mut gl[x.idx()]);
                let dx = &mut gl[x.idx()];
                for j in 0..xv.ncols() {
                    let dc = dx.col_as_slice_mut(j);
                    let xc = xv.col_as_slice(j);
                    for r in 0..xv.nrows() {
                        if yc[r].is_finite() {
                            dc[r] += gc[r] * ((xc[r] - mc[r]) - lc[r]).exp();
                        }
                    }
                }
            }
        }
    }
}

// -------------------------------------------------------------------- free helpers

fn transpose_if<T>(m: MatRef<'_, T>, t: bool) -> MatRef<'_, T> {
    if t {
        m.transpose()
    } else {
        m
    }
}

#[track_caller]
fn broadcast_dim(a: usize, b: usize, what: &str) -> usize {
    match (a, b) {
        _ if a == b => a,
        (1, b) => b,
        (a, 1) => a,
        _ => panic!("cannot broadcast {a} and {b} {what}"),
    }
}

/// Column `j` of `m`, or its only column when it has one (column broadcast).
fn col_or_first<T>(m: &Mat<T>, j: usize) -> &[T] {
    m.col_as_slice(if m.ncols() == 1 { 0 } else { j })
}

/// Buffers for the transposed copies [`product`] makes; kept across steps.
#[derive(Debug)]
struct ProductScratch<T> {
    a: Mat<T>,
    b: Mat<T>,
}

impl<T: Float> Default for ProductScratch<T> {
    fn default() -> Self {
        Self {
            a: Mat::new(),
            b: Mat::new(),
        }
    }
}

/// `dst = lhs · rhs` (or `dst += ..` with `Accum::Add`), with [`gemm::matmul`].
///
/// In `f32` that runs midl's own kernels ([`gemm::uses_own_kernel`]), which pack their operands
/// whatever their layout, so the product goes straight to them. In `f64` faer computes it,
/// and faer's kernel reads the right operand in place, column by column; stored row by row (a
/// transposed view, as `x·Wᵀ` has), each step down a column jumps a whole row, and with rows
/// of 2ᵏ floats those loads fall into one L1 cache set: the product runs 2–4× slower (measured
/// at 128–512 × 1024 × 1024). Where that layout comes in at a size where it matters, one
/// operand is copied into column-major order first, whichever copy moves fewer elements:
/// the right operand (`k·n`), or the left operand with the result (`m·k + m·n`, computing
/// `(rhsᵀ · lhsᵀ)ᵀ`).
fn product<T: Float>(
    dst: MatMut<'_, T>,
    accum: Accum,
    lhs: MatRef<'_, T>,
    rhs: MatRef<'_, T>,
    s: &mut ProductScratch<T>,
    exec: Exec,
) {
    let (m, k, n) = (lhs.nrows(), lhs.ncols(), rhs.ncols());
    if gemm::uses_own_kernel::<T>() {
        matmul(dst, accum, lhs, rhs, T::ONE, exec);
        return;
    }
    let row_major = |x: MatRef<'_, T>| x.col_stride() == 1 && x.row_stride() != 1;
    let col_major = |x: MatRef<'_, T>| x.row_stride() == 1;
    if !row_major(rhs) || !col_major(dst.as_ref()) || m < 16 || k < 128 || n < 128 {
        matmul(dst, accum, lhs, rhs, T::ONE, exec);
        return;
    }
    let lhs_copy = if col_major(lhs) { m * k } else { 0 };
    if k * n <= lhs_copy + m * n {
        s.b.resize_with(k, n, |_, _| T::ZERO);
        transpose_into(rhs.transpose(), s.b.as_mut(), Accum::Replace);
        matmul(dst, accum, lhs, s.b.as_ref(), T::ONE, exec);
    } else {
        let lhs_t = if col_major(lhs) {
            s.a.resize_with(k, m, |_, _| T::ZERO);
            transpose_into(lhs, s.a.as_mut(), Accum::Replace);
            s.a.as_ref()
        } else {
            lhs.transpose()
        };
        s.b.resize_with(n, m, |_, _| T::ZERO);
        matmul(
            s.b.as_mut(),
            Accum::Replace,
            rhs.transpose(),
            lhs_t,
            T::ONE,
            exec,
        );
        transpose_into(s.b.as_ref(), dst, accum);
    }
}

/// `dst = srcᵀ` (or `dst += srcᵀ`), both column-major: `src (r, c) -> dst (c, r)`, in 16 × 16
/// tiles staged on the stack, so that both the strided reads and the strided writes of a tile
/// touch each cache line once.
fn transpose_into<T: Float>(src: MatRef<'_, T>, dst: MatMut<'_, T>, accum: Accum) {
    const TILE: usize = 16;
    let (r, c) = (src.nrows(), src.ncols());
    assert_eq!((dst.nrows(), dst.ncols()), (c, r));
    assert!(
        src.row_stride() == 1 && dst.row_stride() == 1,
        "transpose_into: column-major only"
    );
    let add = matches!(accum, Accum::Add);
    let (sp, scs) = (src.as_ptr(), src.col_stride());
    let (dp, dcs) = (dst.as_ptr_mut(), dst.col_stride());
    let mut t = [[T::ZERO; TILE]; TILE];
    for j0 in (0..r).step_by(TILE) {
        let jn = TILE.min(r - j0);
        for i0 in (0..c).step_by(TILE) {
            let i_n = TILE.min(c - i0);
            for (ii, row) in t.iter_mut().enumerate().take(i_n) {
                // SAFETY: column i0 + ii < c of `src` holds r ≥ j0 + jn elements from its start.
                let sc = unsafe {
                    core::slice::from_raw_parts(sp.offset((i0 + ii) as isize * scs).add(j0), jn)
                };
                row[..jn].copy_from_slice(sc);
            }
            for jj in 0..jn {
                // SAFETY: column j0 + jj < r of `dst` holds c ≥ i0 + i_n elements; `dst` is
                // borrowed mutably and `src` is a different matrix.
                let dc = unsafe {
                    core::slice::from_raw_parts_mut(
                        dp.offset((j0 + jj) as isize * dcs).add(i0),
                        i_n,
                    )
                };
                if add {
                    dc.iter_mut().zip(&t).for_each(|(d, row)| *d += row[jj]);
                } else {
                    dc.iter_mut().zip(&t).for_each(|(d, row)| *d = row[jj]);
                }
            }
        }
    }
}

/// Columns `js` of `out = f(a, b)`, `a` and `b` broadcast to `out`'s shape; each column of
/// `out` written by one thread.
#[inline(always)]
fn binary_cols<T: Float>(
    f: impl Fn(T, T) -> T,
    a: &Mat<T>,
    b: &Mat<T>,
    out: &ColsMut<'_, T>,
    js: Range<usize>,
) {
    for j in js {
        let (ac, bc) = (col_or_first(a, j), col_or_first(b, j));
        // SAFETY: the callers hand each column to one thread.
        let o = unsafe { out.col(j) };
        let rows = o.len();
        match (ac.len() == rows, bc.len() == rows) {
            (true, true) => o
                .iter_mut()
                .zip(ac)
                .zip(bc)
                .for_each(|((o, &x), &y)| *o = f(x, y)),
            (true, false) => {
                let y = bc[0];
                o.iter_mut().zip(ac).for_each(|(o, &x)| *o = f(x, y))
            }
            (false, true) => {
                let x = ac[0];
                o.iter_mut().zip(bc).for_each(|(o, &y)| *o = f(x, y))
            }
            (false, false) => {
                let v = f(ac[0], bc[0]);
                o.fill(v)
            }
        }
    }
}

/// Marks `v`'s gradient as written and says whether it held one already (so the caller adds
/// to it rather than overwriting it).
fn claim(has: &mut [bool], v: Var) -> bool {
    std::mem::replace(&mut has[v.idx()], true)
}

/// Claims `v`'s gradient, zero-filling it if it held none (for ops that only add).
fn zero_unless_claimed<T: Float>(has: &mut [bool], v: Var, d: &mut Mat<T>) {
    if !claim(has, v) {
        d.fill(T::ZERO);
    }
}

/// `d = v` everywhere, or `d += v` when `acc`.
#[inline(always)]
fn fill_or_add<T: Float>(acc: bool, d: &mut [T], v: T) {
    if acc {
        d.iter_mut().for_each(|d| *d += v);
    } else {
        d.fill(v);
    }
}

/// `d (+)= g · ∂f/∂operand` (added when `acc`, else written), summing over the dimensions the
/// operand was broadcast in.
#[allow(clippy::too_many_arguments)]
fn binary_backward<T: Float>(
    exec: Exec,
    op: Binary,
    wrt_a: bool,
    a: &Mat<T>,
    b: &Mat<T>,
    g: &Mat<T>,
    d: &mut Mat<T>,
    acc: bool,
) {
    let one = T::ONE;
    // Several columns of g land in one column of d: summed in order, on one thread.
    let one_col = d.ncols() == 1;
    let (cols, rows) = (g.ncols(), g.nrows());
    let d = ColsMut::new(d);
    let run = |js: Range<usize>| {
        let (d, js) = (&d, js.clone());
        vectorized(
            exec.isa(),
            #[inline(always)]
            || match (op, wrt_a) {
                (Binary::Add, _) | (Binary::Sub, true) => reduce_grad(one, g, d, one_col, acc, js),
                (Binary::Sub, false) => reduce_grad(-one, g, d, one_col, acc, js),
                (Binary::Mul, true) => partial_grad(|_, b| b, a, b, g, d, one_col, acc, js),
                (Binary::Mul, false) => partial_grad(|a, _| a, a, b, g, d, one_col, acc, js),
                (Binary::Div, true) => {
                    partial_grad(|_, b| T::ONE / b, a, b, g, d, one_col, acc, js)
                }
                (Binary::Div, false) => {
                    partial_grad(|a, b| -a / (b * b), a, b, g, d, one_col, acc, js)
                }
                (Binary::Min, true) => {
                    partial_grad(|a, b| bool_to(a <= b), a, b, g, d, one_col, acc, js)
                }
                (Binary::Min, false) => {
                    partial_grad(|a, b| bool_to(a > b), a, b, g, d, one_col, acc, js)
                }
                (Binary::Max, true) => {
                    partial_grad(|a, b| bool_to(a >= b), a, b, g, d, one_col, acc, js)
                }
                (Binary::Max, false) => {
                    partial_grad(|a, b| bool_to(a < b), a, b, g, d, one_col, acc, js)
                }
            },
        )
    };
    if one_col {
        run(0..cols);
    } else {
        for_col_ranges(exec, cols, rows, &run);
    }
}

#[inline(always)]
fn bool_to<T: Float>(b: bool) -> T {
    if b {
        T::ONE
    } else {
        T::ZERO
    }
}

/// Columns `js` of `d (+)= sign · g`, summed over what `d` was broadcast in (a bias gradient is
/// a column sum). With `one_col` (`d` has one column), every column of `g` adds into it, and
/// `js` must be all of them, on one thread.
#[inline(always)]
fn reduce_grad<T: Float>(
    sign: T,
    g: &Mat<T>,
    d: &ColsMut<'_, T>,
    one_col: bool,
    acc: bool,
    js: Range<usize>,
) {
    let rows = g.nrows();
    for j in js {
        let gc = g.col_as_slice(j);
        // Several columns of g land in one column of d: all but the first add.
        let acc = acc || (one_col && j > 0);
        // SAFETY: the callers hand each column of `d` to one thread.
        let dc = unsafe { d.col(if one_col { 0 } else { j }) };
        if dc.len() == rows {
            let dc = &mut dc[..rows];
            match (acc, sign == T::ONE) {
                (true, true) => add_into(dc, gc),
                (true, false) => dc.iter_mut().zip(gc).for_each(|(d, &g)| *d += g * sign),
                (false, true) => dc.copy_from_slice(gc),
                (false, false) => dc.iter_mut().zip(gc).for_each(|(d, &g)| *d = g * sign),
            }
        } else {
            let s = kernels::sum(gc) * sign;
            dc[0] = if acc { dc[0] + s } else { s };
        }
    }
}

/// Columns `js` of `d (+)= g · p(a, b)`, summed over what `d` was broadcast in (`one_col` as for
/// [`reduce_grad`]).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn partial_grad<T: Float>(
    p: impl Fn(T, T) -> T,
    a: &Mat<T>,
    b: &Mat<T>,
    g: &Mat<T>,
    d: &ColsMut<'_, T>,
    one_col: bool,
    acc: bool,
    js: Range<usize>,
) {
    let rows = g.nrows();
    for j in js {
        let (ac, bc, gc) = (
            col_or_first(a, j),
            col_or_first(b, j),
            &g.col_as_slice(j)[..rows],
        );
        let acc = acc || (one_col && j > 0);
        // SAFETY: the callers hand each column of `d` to one thread.
        let dc = unsafe { d.col(if one_col { 0 } else { j }) };
        let full = dc.len() == rows;
        // The operands as functions of the row, each either a column or one broadcast value.
        let term = |r: usize, x: T, y: T| gc[r] * p(x, y);
        if full {
            let dc = &mut dc[..rows];
            macro_rules! write_rows {
                ($x:expr, $y:expr) => {
                    if acc {
                        for r in 0..rows {
                            dc[r] += term(r, $x(r), $y(r));
                        }
                    } else {
                        for r in 0..rows {
                            dc[r] = term(r, $x(r), $y(r));
                        }
                    }
                };
            }
            match (ac.len() == rows, bc.len() == rows) {
                (true, true) => write_rows!(|r| ac[r], |r| bc[r]),
                (true, false) => write_rows!(|r| ac[r], |_| bc[0]),
                (false, true) => write_rows!(|_| ac[0], |r| bc[r]),
                (false, false) => write_rows!(|_| ac[0], |_| bc[0]),
            }
        } else {
            let at = |c: &[T], r: usize| if c.len() == rows { c[r] } else { c[0] };
            let mut s = T::ZERO;
            for r in 0..rows {
                s += term(r, at(ac, r), at(bc, r));
            }
            dc[0] = if acc { dc[0] + s } else { s };
        }
    }
}

#[inline(always)]
fn add_into<T: Float>(d: &mut [T], s: &[T]) {
    d.iter_mut().zip(s).for_each(|(d, &s)| *d += s);
}

/// The two columns of an `(n, 2)` scratch matrix, mutably.
fn two_cols<T>(m: &mut Mat<T>) -> (&mut [T], &mut [T]) {
    let (c0, c1) = m.as_mut().split_at_col_mut(1);
    (
        c0.col_mut(0)
            .try_as_col_major_mut()
            .expect("contiguous column")
            .as_slice_mut(),
        c1.col_mut(0)
            .try_as_col_major_mut()
            .expect("contiguous column")
            .as_slice_mut(),
    )
}

/// Row sums of `g: (n, d)` into scratch column 0, returned as a slice.
fn row_sums<'a, T: Float>(scratch: &'a mut Mat<T>, g: &Mat<T>, n: usize, d: usize) -> &'a [T] {
    scratch.resize_with(n, 2, |_, _| T::ZERO);
    let s = scratch.col_as_slice_mut(0);
    s.fill(T::ZERO);
    for j in 0..d {
        add_into(s, g.col_as_slice(j));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mat(r: usize, c: usize, seed: usize) -> Mat<f64> {
        Mat::from_fn(r, c, |i, j| {
            (((i * 31 + j * 17 + seed * 7) % 23) as f64 - 11.0) / 8.0
        })
    }

    #[test]
    fn transpose_into_writes_and_adds_across_tile_edges() {
        let src = mat(37, 21, 1);
        let mut dst = mat(21, 37, 2);
        let before = dst.clone();
        transpose_into(src.as_ref(), dst.as_mut(), Accum::Add);
        assert_eq!(dst, &before + src.transpose());
        transpose_into(src.as_ref(), dst.as_mut(), Accum::Replace);
        assert_eq!(dst, src.transpose().to_owned());
    }

    #[test]
    fn product_matches_faer_on_every_route() {
        // (m, k, n) taking the direct route, the copied right operand, and the transposed
        // result; the operands' values are small integers over 8, so every sum is exact.
        for (m, k, n) in [(8, 200, 200), (300, 140, 150), (40, 160, 600)] {
            for lhs_t in [false, true] {
                let a = mat(m, k, 3);
                let at = a.transpose().to_owned();
                let lhs = if lhs_t { at.transpose() } else { a.as_ref() };
                let bt = mat(n, k, 4);
                let rhs = bt.transpose();
                for accum in [Accum::Replace, Accum::Add] {
                    let mut want = mat(m, n, 5);
                    faer::linalg::matmul::matmul(
                        want.as_mut(),
                        accum,
                        lhs,
                        rhs,
                        1.0,
                        faer::Par::Seq,
                    );
                    let mut got = mat(m, n, 5);
                    product(
                        got.as_mut(),
                        accum,
                        lhs,
                        rhs,
                        &mut ProductScratch::default(),
                        Exec::SEQ,
                    );
                    assert_eq!(got, want, "{m}x{k}x{n}, lhs transposed {lhs_t}, {accum:?}");
                }
            }
        }
    }
}
