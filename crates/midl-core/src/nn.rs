//! Layers and networks over a [`ParamStore`]: [`Linear`], [`LayerNorm`], [`Mlp`], the
//! [`Activation`]s and the weight initialisers ([`Init`]).
//!
//! A layer holds only [`ParamId`]s; its values live in a store, so the same layer evaluates
//! the online and the target copy of a network (two stores of one layout). Each layer has two
//! forward passes:
//!
//! - `forward` records on a [`Tape`], for training;
//! - `forward_inference` computes the same numbers without a tape (planning, targets,
//!   evaluation), writing into caller-owned buffers that stop allocating after the first call.
//!
//! Weights are stored `[out, in]` and biases `[1, out]`, as PyTorch's `nn.Linear` does, and an
//! [`Mlp`]'s parameter names follow the numbering of the equivalent `torch.nn.Sequential`, so a
//! PyTorch state dict loads into a midl store and back (see [`Mlp::new`]).
//!
//! ```
//! use midl_core::nn::{Activation, Mlp, MlpConfig, MlpWorkspace};
//! use midl_core::rng::Seeds;
//! use midl_core::{Mat, ParamStore, Tape};
//!
//! let mut store = ParamStore::<f32>::new();
//! let cfg = MlpConfig { activation: Activation::Tanh, ..MlpConfig::new(&[3, 16, 2]) };
//! let mlp = Mlp::new(&mut store, "dynamics", &cfg, &mut Seeds::new(0).fork("init", 0));
//! assert_eq!(store.name(mlp.params()[0]), "dynamics.0.weight");
//!
//! let x = Mat::from_fn(5, 3, |i, j| (i as f32 - 2.0) * 0.3 + j as f32 * 0.1);
//! // Training: record on a tape and backpropagate.
//! let mut tape = Tape::new();
//! let xv = tape.constant(x.as_ref());
//! let y = mlp.forward(&mut tape, &store, xv);
//! let sq = tape.square(y);
//! let loss = tape.mean(sq);
//! tape.backward(loss);
//! tape.accumulate_grads(&mut store);
//!
//! // Inference: the same numbers without a tape, into a reusable workspace.
//! let mut ws = MlpWorkspace::new();
//! let out = mlp.forward_inference(&store, x.as_ref(), &mut ws);
//! assert_eq!((out.nrows(), out.ncols()), (5, 2));
//! assert!((out[(4, 1)] - tape.value(y)[(4, 1)]).abs() < 1e-6);
//! ```

use faer::{Accum, Mat, MatRef};
use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::exec::{for_col_ranges, ColsMut};
use crate::gemm::matmul;
use crate::kernels::{unary_forward, unary_forward_on, vectorized, Unary};
use crate::rng::{fill_normal, uniform};
use crate::Isa;
use crate::{Exec, Float, ParamId, ParamStore, Tape, Var};

/// Elements per stack chunk in the fused bias + activation passes: the kernel reads one slice
/// and writes another, so each chunk of a column is staged on the stack (2 KiB in `f32`), where
/// it stays in L1.
const CHUNK: usize = 512;

// -------------------------------------------------------------------- activations

/// An element-wise non-linearity between layers. In configs it is written in lower case
/// (`activation = "elu"`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    /// `x` (no non-linearity; PyTorch's `nn.Identity`).
    Identity,
    /// `max(x, 0)`.
    Relu,
    /// `x` for `x > 0`, else `e^x − 1` (PyTorch's `nn.ELU` with its default `alpha = 1`).
    Elu,
    /// `tanh x`.
    Tanh,
    /// `1 / (1 + e^−x)`.
    Sigmoid,
    /// `ln(1 + e^x)` (PyTorch's `nn.Softplus` with `beta = 1`, computed without overflow).
    Softplus,
    /// `x · tanh(softplus(x))` (Misra, 2019; TD-MPC2's activation).
    Mish,
}

impl Activation {
    /// The kernel that computes this activation, or `None` for [`Activation::Identity`].
    pub fn unary<T: Float>(self) -> Option<Unary<T>> {
        match self {
            Activation::Identity => None,
            Activation::Relu => Some(Unary::Relu),
            Activation::Elu => Some(Unary::Elu(T::ONE)),
            Activation::Tanh => Some(Unary::Tanh),
            Activation::Sigmoid => Some(Unary::Sigmoid),
            Activation::Softplus => Some(Unary::Softplus),
            Activation::Mish => Some(Unary::Mish),
        }
    }

    /// Records the activation of `x` on the tape (`x` itself for `Identity`).
    pub fn apply<T: Float>(self, tape: &mut Tape<T>, x: Var) -> Var {
        match self {
            Activation::Identity => x,
            Activation::Relu => tape.relu(x),
            Activation::Elu => tape.elu(x, T::ONE),
            Activation::Tanh => tape.tanh(x),
            Activation::Sigmoid => tape.sigmoid(x),
            Activation::Softplus => tape.softplus(x),
            Activation::Mish => tape.mish(x),
        }
    }

    /// Applies the activation to every element of `x` in place, with the same kernel (and so
    /// the same values) as [`apply`](Self::apply). Allocates nothing.
    pub fn apply_inplace<T: Float>(self, x: &mut Mat<T>) {
        let Some(op) = self.unary::<T>() else { return };
        let mut tmp = [T::ZERO; CHUNK];
        for j in 0..x.ncols() {
            for c in x.col_as_slice_mut(j).chunks_mut(CHUNK) {
                let t = &mut tmp[..c.len()];
                t.copy_from_slice(c);
                unary_forward(op, t, c);
            }
        }
    }
}

// -------------------------------------------------------------------- initialisers

/// How a [`Linear`] layer's weight and bias start. In configs:
/// `init = "torch_default"`, `init = "xavier_uniform"`, `init = "zeros"`,
/// `init = { orthogonal = { gain = 1.0 } }`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Init {
    /// PyTorch's `nn.Linear` default: weight and bias ~ U(−1/√in, 1/√in) (its
    /// `kaiming_uniform_(a = √5)` works out to this bound).
    TorchDefault,
    /// A uniformly random (Haar) orthogonal weight times `gain`, bias zero: PyTorch's
    /// `nn.init.orthogonal_` (Saxe et al., 2014) with zero biases, as TD-MPC initialises
    /// every linear layer. `WᵀW = gain²·I` when `out ≥ in`, `WWᵀ = gain²·I` otherwise.
    Orthogonal {
        /// Scale of the orthogonal matrix; TD-MPC uses 1 for linear layers.
        gain: f64,
    },
    /// Glorot & Bengio (2010): weight ~ U(−a, a) with `a = √(6 / (in + out))` (PyTorch's
    /// `nn.init.xavier_uniform_`, gain 1), bias zero.
    XavierUniform,
    /// Weight and bias zero (TD-MPC's last layer of the reward and Q heads).
    Zeros,
}

impl Init {
    /// A weight `[out_dim, in_dim]` and a bias `[1, out_dim]` drawn from this initialiser.
    pub fn linear<T: Float, R: RngCore + ?Sized>(
        self,
        out_dim: usize,
        in_dim: usize,
        rng: &mut R,
    ) -> (Mat<T>, Mat<T>) {
        match self {
            Init::TorchDefault => {
                let bound = 1.0 / (in_dim.max(1) as f64).sqrt();
                let w = uniform_mat(out_dim, in_dim, bound, rng);
                let b = uniform_mat(1, out_dim, bound, rng);
                (w, b)
            }
            Init::Orthogonal { gain } => (
                orthogonal(out_dim, in_dim, gain, rng),
                Mat::zeros(1, out_dim),
            ),
            Init::XavierUniform => (xavier_uniform(out_dim, in_dim, rng), Mat::zeros(1, out_dim)),
            Init::Zeros => (Mat::zeros(out_dim, in_dim), Mat::zeros(1, out_dim)),
        }
    }
}

/// A `(rows, cols)` matrix with entries ~ U(−bound, bound), drawn column by column.
fn uniform_mat<T: Float, R: RngCore + ?Sized>(
    rows: usize,
    cols: usize,
    bound: f64,
    rng: &mut R,
) -> Mat<T> {
    let mut m = Mat::zeros(rows, cols);
    if bound > 0.0 {
        let (lo, hi) = (T::of(-bound), T::of(bound));
        for j in 0..cols {
            m.col_as_slice_mut(j)
                .iter_mut()
                .for_each(|x| *x = uniform(rng, lo, hi));
        }
    }
    m
}

/// Glorot & Bengio's uniform initialiser for a weight `[rows = fan_out, cols = fan_in]`:
/// entries ~ U(−a, a) with `a = √(6 / (fan_in + fan_out))`, as `nn.init.xavier_uniform_`.
pub fn xavier_uniform<T: Float, R: RngCore + ?Sized>(
    rows: usize,
    cols: usize,
    rng: &mut R,
) -> Mat<T> {
    let fans = (rows + cols).max(1) as f64;
    uniform_mat(rows, cols, (6.0 / fans).sqrt(), rng)
}

/// A uniformly distributed (Haar) random `(rows, cols)` matrix with orthonormal columns (when
/// `rows ≥ cols`) or rows (otherwise), times `gain`; what PyTorch's `nn.init.orthogonal_` does.
///
/// The method (Mezzadri, 2007): fill the tall orientation `(m, n)`, `m ≥ n`, with standard
/// normals, factor it as `QR` by Householder reflections, and flip each column of the thin `Q`
/// by the sign of the matching diagonal entry of `R`. Without that flip, `Q` is not uniformly
/// distributed (the factorisation's sign convention biases it). The wide orientation is the
/// transpose of the tall one. Everything runs in `f64` on one thread, in loops whose order of
/// operations is fixed (vectorised across columns only, no fused multiply-adds), so the result
/// depends on the generator alone, the same to the bit on every CPU, and is rounded to `T` at
/// the end.
pub fn orthogonal<T: Float, R: RngCore + ?Sized>(
    rows: usize,
    cols: usize,
    gain: f64,
    rng: &mut R,
) -> Mat<T> {
    if rows == 0 || cols == 0 {
        return Mat::zeros(rows, cols);
    }
    let tall = rows >= cols;
    let (m, n) = if tall { (rows, cols) } else { (cols, rows) };
    let mut z = vec![0.0f64; m * n];
    fill_normal(&mut z, rng);
    // Row-major: `a[i·n + j]` is element (i, j) of the column-major draw `z[i + j·m]`.
    let mut a = vec![0.0f64; m * n];
    for j in 0..n {
        for i in 0..m {
            a[i * n + j] = z[i + j * m];
        }
    }
    let (q, signs) = householder_q(Isa::widest(), m, n, &mut a);
    if tall {
        Mat::from_fn(rows, cols, |i, j| T::of(gain * signs[j] * q[i * n + j]))
    } else {
        Mat::from_fn(rows, cols, |i, j| T::of(gain * signs[i] * q[j * n + i]))
    }
}

/// The thin `Q` (row-major `m × n`, `m ≥ n`) of the Householder QR factorisation of the
/// row-major `a` (overwritten), and the sign of each diagonal entry of `R` (`±1`).
///
/// Reflector `k` is `H = I − τ v vᵀ` with `v_k = 1` (LAPACK's `dlarfg`: `β = −sign(α)‖x‖`,
/// `τ = (β − α)/β`, `v = x / (α − β)` below the diagonal), stored below the diagonal of `a`.
/// Each reflector is applied to the columns right of it row by row, `w = Σ_i v_i a_i`
/// accumulated over the rows in order, so every element is computed in one order whatever the
/// vector width; `Q = H_0 ⋯ H_{n−1} [I; 0]` is accumulated backwards the same way. The loops
/// are compiled for `isa` (one this CPU runs).
fn householder_q(isa: Isa, m: usize, n: usize, a: &mut [f64]) -> (Vec<f64>, Vec<f64>) {
    let mut tau = vec![0.0f64; n];
    let mut signs = vec![1.0f64; n];
    let mut w = vec![0.0f64; n];
    for k in 0..n {
        let alpha = a[k * n + k];
        let mut sq = 0.0f64;
        for i in k..m {
            let x = a[i * n + k];
            sq += x * x;
        }
        let norm = sq.sqrt();
        if norm == 0.0 {
            continue; // H = I; R_kk = 0 (probability zero for Gaussian entries)
        }
        let beta = -norm.copysign(alpha);
        tau[k] = (beta - alpha) / beta;
        let scale = 1.0 / (alpha - beta);
        for i in k + 1..m {
            a[i * n + k] *= scale;
        }
        a[k * n + k] = beta;
        signs[k] = if beta < 0.0 { -1.0 } else { 1.0 };
        apply_reflector(isa, (m, n), k, k + 1, tau[k], a, None, &mut w);
    }
    let mut q = vec![0.0f64; m * n];
    for j in 0..n {
        q[j * n + j] = 1.0;
    }
    for k in (0..n).rev() {
        apply_reflector(isa, (m, n), k, k, tau[k], a, Some(&mut q), &mut w);
    }
    (q, signs)
}

/// Applies reflector `k` (stored in column `k` of `a` below the diagonal, `τ = tau`) to
/// columns `from..n` of rows `k..m` of `target` (`a` itself when `None`), each `m × n`
/// row-major; `w` is scratch of `n`.
#[allow(clippy::too_many_arguments)]
fn apply_reflector(
    isa: Isa,
    (m, n): (usize, usize),
    k: usize,
    from: usize,
    tau: f64,
    a: &mut [f64],
    target: Option<&mut [f64]>,
    w: &mut [f64],
) {
    if tau == 0.0 || from >= n {
        return;
    }
    let v: Vec<f64> = (k..m)
        .map(|i| if i == k { 1.0 } else { a[i * n + k] })
        .collect();
    let t = match target {
        Some(t) => t,
        None => a,
    };
    vectorized(
        isa,
        #[inline(always)]
        || {
            let w = &mut w[from..n];
            w.copy_from_slice(&t[k * n + from..k * n + n]);
            for (i, &vi) in v.iter().enumerate().skip(1) {
                let row = &t[(k + i) * n + from..(k + i) * n + n];
                w.iter_mut().zip(row).for_each(|(w, &x)| *w += vi * x);
            }
            for (i, &vi) in v.iter().enumerate() {
                let c = tau * vi;
                let row = &mut t[(k + i) * n + from..(k + i) * n + n];
                row.iter_mut().zip(w.iter()).for_each(|(x, &w)| *x -= c * w);
            }
        },
    );
}

// -------------------------------------------------------------------- linear

/// A fully connected layer `y = x·Wᵀ + b`, PyTorch's `nn.Linear`.
///
/// `weight` is `[out_dim, in_dim]`, `bias` is `[1, out_dim]`; `x: (batch, in_dim) ->
/// (batch, out_dim)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Linear {
    /// The weight `[out_dim, in_dim]`, registered as `{name}.weight`.
    pub weight: ParamId,
    /// The bias `[1, out_dim]`, registered as `{name}.bias`.
    pub bias: ParamId,
    /// Input features.
    pub in_dim: usize,
    /// Output features.
    pub out_dim: usize,
}

impl Linear {
    /// Registers `{name}.weight` and `{name}.bias` in `store`, drawn from `init`.
    ///
    /// # Panics
    /// If either name is already taken.
    #[track_caller]
    pub fn new<T: Float>(
        store: &mut ParamStore<T>,
        name: &str,
        in_dim: usize,
        out_dim: usize,
        init: Init,
        rng: &mut impl rand::Rng,
    ) -> Linear {
        let (w, b) = init.linear(out_dim, in_dim, rng);
        let weight = store.add(format!("{name}.weight"), w);
        let bias = store.add(format!("{name}.bias"), b);
        Linear {
            weight,
            bias,
            in_dim,
            out_dim,
        }
    }

    /// Sets the weight and bias to zero (TD-MPC's last layer of the reward and Q heads).
    pub fn zero<T: Float>(&self, store: &mut ParamStore<T>) {
        store.value_mut(self.weight).fill(T::ZERO);
        store.value_mut(self.bias).fill(T::ZERO);
    }

    /// The layer's parameters, weight first.
    pub fn params(&self) -> [ParamId; 2] {
        [self.weight, self.bias]
    }

    /// `x·Wᵀ + b` on the tape: `x: (batch, in_dim) -> (batch, out_dim)`.
    #[track_caller]
    pub fn forward<T: Float>(&self, tape: &mut Tape<T>, store: &ParamStore<T>, x: Var) -> Var {
        assert_eq!(
            tape.shape(x).1,
            self.in_dim,
            "Linear: input has the wrong width"
        );
        let w = tape.param(store, self.weight);
        let b = tape.param(store, self.bias);
        let y = tape.matmul_t(x, w);
        tape.add_bias(y, b)
    }

    /// `x·Wᵀ + b` without a tape, into `out` (resized to `(batch, out_dim)`; no allocation once
    /// it has held that many elements): one product on `exec`'s threads, then the bias added
    /// column by column. Gives the same values as [`forward`](Self::forward). A stack of layers
    /// is faster through [`Mlp::forward_inference`], which avoids the transposed operand.
    #[track_caller]
    pub fn forward_inference<T: Float>(
        &self,
        store: &ParamStore<T>,
        x: MatRef<'_, T>,
        out: &mut Mat<T>,
        exec: Exec,
    ) {
        assert_eq!(x.ncols(), self.in_dim, "Linear: input has the wrong width");
        let w = store.value(self.weight);
        let b = store.value(self.bias);
        assert_eq!(
            (w.nrows(), w.ncols()),
            (self.out_dim, self.in_dim),
            "Linear: the weight has the wrong shape"
        );
        out.resize_with(x.nrows(), self.out_dim, |_, _| T::ZERO);
        matmul(out.as_mut(), Accum::Replace, x, w.transpose(), T::ONE, exec);
        for j in 0..self.out_dim {
            let bj = b[(0, j)];
            out.col_as_slice_mut(j).iter_mut().for_each(|y| *y += bj);
        }
    }
}

// -------------------------------------------------------------------- layer norm

/// Layer normalisation over the features of each row, PyTorch's `nn.LayerNorm(dim)`:
/// `(x − mean) / √(var + eps) · gain + bias`, the variance biased.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LayerNorm {
    /// The gain `[1, dim]`, starting at one, registered as `{name}.weight` (PyTorch's name).
    pub gain: ParamId,
    /// The bias `[1, dim]`, starting at zero, registered as `{name}.bias`.
    pub bias: ParamId,
    /// Number of features normalised together.
    pub dim: usize,
    /// Added to the variance; PyTorch's default is `1e-5`.
    pub eps: f64,
}

impl LayerNorm {
    /// PyTorch's default `eps`.
    pub const DEFAULT_EPS: f64 = 1e-5;

    /// Registers `{name}.weight` (ones) and `{name}.bias` (zeros), with `eps = 1e-5`.
    ///
    /// # Panics
    /// If either name is already taken.
    #[track_caller]
    pub fn new<T: Float>(store: &mut ParamStore<T>, name: &str, dim: usize) -> LayerNorm {
        let gain = store.add(
            format!("{name}.weight"),
            Mat::from_fn(1, dim, |_, _| T::ONE),
        );
        let bias = store.add(format!("{name}.bias"), Mat::zeros(1, dim));
        LayerNorm {
            gain,
            bias,
            dim,
            eps: Self::DEFAULT_EPS,
        }
    }

    /// The layer's parameters, gain first.
    pub fn params(&self) -> [ParamId; 2] {
        [self.gain, self.bias]
    }

    /// On the tape: `x: (batch, dim) -> (batch, dim)`.
    #[track_caller]
    pub fn forward<T: Float>(&self, tape: &mut Tape<T>, store: &ParamStore<T>, x: Var) -> Var {
        assert_eq!(
            tape.shape(x).1,
            self.dim,
            "LayerNorm: input has the wrong width"
        );
        let g = tape.param(store, self.gain);
        let b = tape.param(store, self.bias);
        tape.layer_norm(x, g, b, T::of(self.eps))
    }

    /// Without a tape, into `out` (resized to `x`'s shape); `stats` is scratch for each row's
    /// mean and reciprocal standard deviation (resized to `(batch, 2)`). Neither allocates once
    /// large enough. Gives the same values as [`forward`](Self::forward).
    #[track_caller]
    pub fn forward_inference<T: Float>(
        &self,
        store: &ParamStore<T>,
        x: MatRef<'_, T>,
        out: &mut Mat<T>,
        stats: &mut Mat<T>,
    ) {
        assert_eq!(x.ncols(), self.dim, "LayerNorm: input has the wrong width");
        out.resize_with(x.nrows(), x.ncols(), |_, _| T::ZERO);
        out.copy_from(x);
        self.normalize_inplace(store, out, stats);
    }

    /// `y ← layer_norm(y)` in place, with the tape's arithmetic in the same order.
    fn normalize_inplace<T: Float>(
        &self,
        store: &ParamStore<T>,
        y: &mut Mat<T>,
        stats: &mut Mat<T>,
    ) {
        let (n, d) = (y.nrows(), y.ncols());
        let (gv, bv) = (store.value(self.gain), store.value(self.bias));
        let eps = T::of(self.eps);
        let inv_d = T::ONE / T::of(d as f64);
        stats.resize_with(n, 2, |_, _| T::ZERO);
        let (mean, rstd) = {
            let (c0, c1) = stats.as_mut().split_at_col_mut(1);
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
        };
        mean.fill(T::ZERO);
        rstd.fill(T::ZERO);
        for j in 0..d {
            mean.iter_mut()
                .zip(y.col_as_slice(j))
                .for_each(|(m, &x)| *m += x);
        }
        mean.iter_mut().for_each(|m| *m *= inv_d);
        for j in 0..d {
            rstd.iter_mut()
                .zip(mean.iter())
                .zip(y.col_as_slice(j))
                .for_each(|((v, &m), &x)| {
                    let c = x - m;
                    *v += c * c;
                });
        }
        rstd.iter_mut()
            .for_each(|v| *v = T::ONE / (*v * inv_d + eps).sqrt());
        for j in 0..d {
            let (g, b) = (gv[(0, j)], bv[(0, j)]);
            y.col_as_slice_mut(j)
                .iter_mut()
                .zip(mean.iter().zip(rstd.iter()))
                .for_each(|(x, (&m, &r))| *x = (*x - m) * r * g + b);
        }
    }
}

// -------------------------------------------------------------------- mlp

fn default_activation() -> Activation {
    Activation::Elu
}

fn default_output_activation() -> Activation {
    Activation::Identity
}

fn default_init() -> Init {
    Init::Orthogonal { gain: 1.0 }
}

/// The shape of an [`Mlp`]. Every field but `dims` has a default, so a config file may give
/// `dims` alone.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MlpConfig {
    /// Layer widths `[in, h1, ..., out]`, at least two, all positive; no default (the model's
    /// shapes decide, e.g. `[50 + 6, 1024, 1024, 50]` for TOLD's dynamics, paper Table 9).
    pub dims: Vec<usize>,
    /// Non-linearity after every hidden layer; default ELU (paper Table 9, "MLP activation",
    /// as TD-MPC's `helper.mlp`).
    #[serde(default = "default_activation")]
    pub activation: Activation,
    /// A [`LayerNorm`] after each hidden linear layer, before its activation; default off
    /// (TD-MPC's `helper.mlp` has none; its Q trunk and URLB's actor/critic trunks have one).
    #[serde(default)]
    pub layer_norm: bool,
    /// Non-linearity after the last layer; default identity (TD-MPC's `helper.mlp` ends in a
    /// plain linear layer; its policy applies `tanh` outside).
    #[serde(default = "default_output_activation")]
    pub output_activation: Activation,
    /// Initialiser of every linear layer; default orthogonal with gain 1 and zero biases
    /// (TD-MPC's `helper.orthogonal_init`).
    #[serde(default = "default_init")]
    pub init: Init,
    /// Start the last linear layer at zero weight and bias; default off (TD-MPC turns it on
    /// for the reward and Q heads only).
    #[serde(default)]
    pub zero_last_layer: bool,
}

impl MlpConfig {
    /// The given widths with every other field at its default (see the field docs).
    pub fn new(dims: &[usize]) -> MlpConfig {
        MlpConfig {
            dims: dims.to_vec(),
            activation: default_activation(),
            layer_norm: false,
            output_activation: default_output_activation(),
            init: default_init(),
            zero_last_layer: false,
        }
    }
}

/// A multi-layer perceptron: linear layers with, after each hidden one, an optional
/// [`LayerNorm`] and the activation, and the output activation after the last.
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    linears: Vec<Linear>,
    /// One per hidden layer when the config asks for layer norm, else empty.
    norms: Vec<LayerNorm>,
    activation: Activation,
    output_activation: Activation,
}

/// Buffers for [`Mlp::forward_inference`]: the hidden activations (kept feature-major,
/// `(features, batch)`, which the layers write in turn), the output `(batch, out_dim)` and
/// contiguous copies of one layer's bias and norm parameters. Sized by the first call; later
/// calls with the same or a smaller batch allocate nothing. One workspace serves any number
/// of MLPs, one at a time. The workspace also says how the passes run ([`Exec`]; one thread
/// unless set).
#[derive(Clone, Debug)]
pub struct MlpWorkspace<T> {
    a: Mat<T>,
    b: Mat<T>,
    out: Mat<T>,
    bias: Vec<T>,
    gain: Vec<T>,
    shift: Vec<T>,
    exec: Exec,
}

impl<T: Float> MlpWorkspace<T> {
    /// Empty buffers; the first forward pass sizes them. Passes run on one thread.
    pub fn new() -> Self {
        Self::with_exec(Exec::SEQ)
    }

    /// Empty buffers, for passes that run as `exec` says.
    pub fn with_exec(exec: Exec) -> Self {
        Self {
            a: Mat::new(),
            b: Mat::new(),
            out: Mat::new(),
            bias: Vec::new(),
            gain: Vec::new(),
            shift: Vec::new(),
            exec,
        }
    }

    /// How the passes run from now on (the values do not depend on it).
    pub fn set_exec(&mut self, exec: Exec) {
        self.exec = exec;
    }

    /// How the passes run.
    pub fn exec(&self) -> Exec {
        self.exec
    }
}

impl<T: Float> Default for MlpWorkspace<T> {
    fn default() -> Self {
        Self::new()
    }
}

/// Copies a `(1, d)` parameter into a contiguous buffer (a `Mat` pads its columns).
fn row_into<T: Float>(m: &Mat<T>, buf: &mut Vec<T>) {
    buf.clear();
    buf.extend((0..m.ncols()).map(|j| m[(0, j)]));
}

/// `h ← act(h + b)` for one sample's features `h` (contiguous), chunk by chunk on the stack,
/// the activation compiled for `isa`.
#[inline]
fn bias_act_features<T: Float>(
    isa: Isa,
    op: Option<Unary<T>>,
    b: &[T],
    h: &mut [T],
    tmp: &mut [T; CHUNK],
) {
    match op {
        None => h.iter_mut().zip(b).for_each(|(x, &b)| *x += b),
        Some(op) => {
            for (c, b) in h.chunks_mut(CHUNK).zip(b.chunks(CHUNK)) {
                let t = &mut tmp[..c.len()];
                t.iter_mut()
                    .zip(c.iter().zip(b))
                    .for_each(|(t, (&x, &b))| *t = x + b);
                unary_forward_on(isa, op, t, c);
            }
        }
    }
}

/// Samples normalised together by the layer norm of [`Mlp::forward_inference`]: their sums
/// run side by side, each in feature order as the tape's, so that the result is the tape's to
/// the bit while the chains of additions overlap.
const NORM_BLOCK: usize = 8;

/// Mean and reciprocal standard deviation of each of `L` samples' features (all of one
/// length), summed in feature order with the tape's arithmetic.
#[inline]
// The feature-outer loops are the point: the `L` sums advance together, one feature at a time.
#[allow(clippy::needless_range_loop)]
fn feature_stats<T: Float, const L: usize>(cols: [&[T]; L], eps: T) -> [(T, T); L] {
    let d = cols[0].len();
    assert!(cols.iter().all(|c| c.len() == d));
    let inv_d = T::ONE / T::of(d as f64);
    let mut sum = [T::ZERO; L];
    for j in 0..d {
        for l in 0..L {
            sum[l] += cols[l][j];
        }
    }
    let mean = sum.map(|s| s * inv_d);
    let mut sq = [T::ZERO; L];
    for j in 0..d {
        for l in 0..L {
            let c = cols[l][j] - mean[l];
            sq[l] += c * c;
        }
    }
    core::array::from_fn(|l| (mean[l], T::ONE / (sq[l] * inv_d + eps).sqrt()))
}

/// `h ← act((h − mean)·rstd·gain + shift)` for one sample's features `h` (contiguous).
#[inline]
fn norm_act_features<T: Float>(
    isa: Isa,
    op: Option<Unary<T>>,
    (mean, rstd): (T, T),
    gain: &[T],
    shift: &[T],
    h: &mut [T],
    tmp: &mut [T; CHUNK],
) {
    for ((c, g), s) in h
        .chunks_mut(CHUNK)
        .zip(gain.chunks(CHUNK))
        .zip(shift.chunks(CHUNK))
    {
        let t = &mut tmp[..c.len()];
        t.iter_mut()
            .zip(c.iter())
            .zip(g.iter().zip(s))
            .for_each(|((t, &x), (&g, &s))| *t = (x - mean) * rstd * g + s);
        match op {
            Some(op) => unary_forward_on(isa, op, t, c),
            None => c.copy_from_slice(t),
        }
    }
}

/// `act(layer_norm(h + bias))` for the samples (columns) `r0 .. r0 + L` of a feature-major `h`.
#[inline]
fn bias_norm_act_block<T: Float, const L: usize>(
    isa: Isa,
    op: Option<Unary<T>>,
    (bias, gain, shift): (&[T], &[T], &[T]),
    eps: T,
    h: &mut Mat<T>,
    r0: usize,
    tmp: &mut [T; CHUNK],
) {
    for l in 0..L {
        bias_act_features(isa, None, bias, h.col_as_slice_mut(r0 + l), tmp);
    }
    let stats = feature_stats::<T, L>(core::array::from_fn(|l| h.col_as_slice(r0 + l)), eps);
    for (l, st) in stats.into_iter().enumerate() {
        norm_act_features(isa, op, st, gain, shift, h.col_as_slice_mut(r0 + l), tmp);
    }
}

fn join(prefix: &str, index: usize) -> String {
    if prefix.is_empty() {
        index.to_string()
    } else {
        format!("{prefix}.{index}")
    }
}

impl Mlp {
    /// Registers the network's parameters in `store` under `prefix`, drawn from `cfg.init`
    /// with `rng`, in layer order.
    ///
    /// Names follow the numbering of the equivalent `torch.nn.Sequential`, where every module
    /// takes the next index: each hidden layer is `Linear`, then `LayerNorm` if configured,
    /// then the activation (which takes an index even when it is `Identity`, as
    /// `nn.Identity` would); the last `Linear` follows. So `[2, 64, 64, 1]` gives
    /// `{prefix}.0.*`, `{prefix}.2.*`, `{prefix}.4.*`, and with layer norm the linears are at
    /// 0, 3, 6 and the norms at 1, 4. Each has `.weight` and `.bias`; an empty prefix gives
    /// `0.weight`, ...
    ///
    /// # Panics
    /// If `cfg.dims` has fewer than two entries or a zero, or a name is already taken.
    #[track_caller]
    pub fn new<T: Float>(
        store: &mut ParamStore<T>,
        prefix: &str,
        cfg: &MlpConfig,
        rng: &mut impl rand::Rng,
    ) -> Mlp {
        assert!(
            cfg.dims.len() >= 2,
            "MlpConfig.dims needs at least [in, out], got {:?}",
            cfg.dims
        );
        assert!(
            cfg.dims.iter().all(|&d| d > 0),
            "MlpConfig.dims must all be positive, got {:?}",
            cfg.dims
        );
        let num = cfg.dims.len() - 1;
        let mut linears = Vec::with_capacity(num);
        let mut norms = Vec::new();
        let mut index = 0;
        for k in 0..num {
            let (din, dout) = (cfg.dims[k], cfg.dims[k + 1]);
            linears.push(Linear::new(
                store,
                &join(prefix, index),
                din,
                dout,
                cfg.init,
                rng,
            ));
            index += 1;
            if k + 1 < num {
                if cfg.layer_norm {
                    norms.push(LayerNorm::new(store, &join(prefix, index), dout));
                    index += 1;
                }
                index += 1; // the activation
            }
        }
        if cfg.zero_last_layer {
            linears[num - 1].zero(store);
        }
        Mlp {
            linears,
            norms,
            activation: cfg.activation,
            output_activation: cfg.output_activation,
        }
    }

    /// Input features.
    pub fn in_dim(&self) -> usize {
        self.linears[0].in_dim
    }

    /// Output features.
    pub fn out_dim(&self) -> usize {
        self.linears[self.linears.len() - 1].out_dim
    }

    /// The linear layers, input first.
    pub fn linears(&self) -> &[Linear] {
        &self.linears
    }

    /// The layer norms, one per hidden layer (empty without layer norm).
    pub fn layer_norms(&self) -> &[LayerNorm] {
        &self.norms
    }

    /// The activation after each hidden layer.
    pub fn activation(&self) -> Activation {
        self.activation
    }

    /// The activation after the last layer.
    pub fn output_activation(&self) -> Activation {
        self.output_activation
    }

    /// Every parameter, in the order they were registered (the store's order).
    pub fn params(&self) -> Vec<ParamId> {
        let mut out = Vec::with_capacity(2 * (self.linears.len() + self.norms.len()));
        for (k, l) in self.linears.iter().enumerate() {
            out.extend(l.params());
            if let Some(n) = self.norms.get(k) {
                out.extend(n.params());
            }
        }
        out
    }

    /// On the tape: `x: (batch, in_dim) -> (batch, out_dim)`.
    #[track_caller]
    pub fn forward<T: Float>(&self, tape: &mut Tape<T>, store: &ParamStore<T>, x: Var) -> Var {
        let last = self.linears.len() - 1;
        let mut h = x;
        for (k, lin) in self.linears.iter().enumerate() {
            h = lin.forward(tape, store, h);
            if k < last {
                if let Some(n) = self.norms.get(k) {
                    h = n.forward(tape, store, h);
                }
                h = self.activation.apply(tape, h);
            } else {
                h = self.output_activation.apply(tape, h);
            }
        }
        h
    }

    /// Without a tape: `x: (batch, in_dim) -> (batch, out_dim)`, returned as a view into
    /// `ws` (column-major). Gives the values of [`forward`](Self::forward): the same kernels
    /// and summation orders (in `f32` the products sum each element in one order whatever the
    /// layout, so the bits are the tape's). No allocation once `ws` has served a batch this
    /// large.
    ///
    /// The hidden activations are kept feature-major, `hᵀ: (features, batch)`, so that each
    /// layer is one product `hᵀ ← W·hᵀ` with both operands column-major (in `f64`, faer is
    /// several times slower when the right operand is a transposed view, as `x·Wᵀ` needs),
    /// followed by one pass over each sample's contiguous features that adds the bias and
    /// applies the activation (with layer norm: one pass for the bias, two for each sample's
    /// mean and variance, eight samples side by side, and one that normalises and activates).
    /// The last layer's output is transposed into `(batch, out_dim)`.
    #[track_caller]
    pub fn forward_inference<'w, T: Float>(
        &self,
        store: &ParamStore<T>,
        x: MatRef<'_, T>,
        ws: &'w mut MlpWorkspace<T>,
    ) -> MatRef<'w, T> {
        assert_eq!(x.ncols(), self.in_dim(), "Mlp: input has the wrong width");
        let n = x.nrows();
        let MlpWorkspace {
            a,
            b,
            out,
            bias,
            gain,
            shift,
            exec,
        } = ws;
        let exec = *exec;
        let (mut cur, mut next) = (a, b);
        let hidden = self.activation.unary::<T>();
        let output = self.output_activation.unary::<T>();
        let last = self.linears.len() - 1;
        let mut tmp = [T::ZERO; CHUNK];
        for (k, lin) in self.linears.iter().enumerate() {
            let w = store.value(lin.weight);
            assert_eq!(
                (w.nrows(), w.ncols()),
                (lin.out_dim, lin.in_dim),
                "Mlp: weight {k} has the wrong shape"
            );
            next.resize_with(lin.out_dim, n, |_, _| T::ZERO);
            let src = if k == 0 { x.transpose() } else { cur.as_ref() };
            matmul(next.as_mut(), Accum::Replace, w.as_ref(), src, T::ONE, exec);
            row_into(store.value(lin.bias), bias);
            let norm = if k < last { self.norms.get(k) } else { None };
            if let Some(ln) = norm {
                row_into(store.value(ln.gain), gain);
                row_into(store.value(ln.bias), shift);
                let (params, eps) = ((&bias[..], &gain[..], &shift[..]), T::of(ln.eps));
                let full = n - n % NORM_BLOCK;
                for r0 in (0..full).step_by(NORM_BLOCK) {
                    let isa = exec.isa();
                    bias_norm_act_block::<T, NORM_BLOCK>(
                        isa, hidden, params, eps, next, r0, &mut tmp,
                    );
                }
                for r0 in full..n {
                    bias_norm_act_block::<T, 1>(
                        exec.isa(),
                        hidden,
                        params,
                        eps,
                        next,
                        r0,
                        &mut tmp,
                    );
                }
            } else {
                let act = if k < last { hidden } else { output };
                let (samples, bias) = (ColsMut::new(next), &*bias);
                for_col_ranges(exec, n, lin.out_dim, &|rs| {
                    let mut tmp = [T::ZERO; CHUNK];
                    for r in rs {
                        // SAFETY: each sample's column is written by one thread.
                        let h = unsafe { samples.col(r) };
                        bias_act_features(exec.isa(), act, bias, h, &mut tmp);
                    }
                });
            }
            core::mem::swap(&mut cur, &mut next);
        }
        // `cur` holds the output feature-major, (out_dim, batch).
        let d = self.out_dim();
        out.resize_with(n, d, |_, _| T::ZERO);
        for r in 0..n {
            let h = cur.col_as_slice(r);
            for (f, &v) in h.iter().enumerate() {
                out[(r, f)] = v;
            }
        }
        out.as_ref()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Seeds;

    #[test]
    fn fused_feature_passes_match_their_composition_across_chunk_boundaries() {
        let d = 2 * CHUNK + 7;
        let x: Vec<f64> = (0..d).map(|i| (i as f64 * 0.37).sin() * 3.0).collect();
        let b: Vec<f64> = (0..d).map(|i| (i as f64 * 0.11).cos()).collect();
        let mut tmp = [0.0; CHUNK];
        let mut h = x.clone();
        bias_act_features(Isa::widest(), Some(Unary::Tanh), &b, &mut h, &mut tmp);
        assert!(h
            .iter()
            .zip(x.iter().zip(&b))
            .all(|(h, (x, b))| *h == (x + b).tanh()));
        let mut h = x.clone();
        bias_act_features(Isa::widest(), None, &b, &mut h, &mut tmp);
        assert!(h
            .iter()
            .zip(x.iter().zip(&b))
            .all(|(h, (x, b))| *h == x + b));

        // Layer norm over a feature-major block: eight samples side by side, then one more.
        let (g, s): (Vec<f64>, Vec<f64>) = (0..d)
            .map(|i| (1.0 + 0.1 * i as f64 / d as f64, -0.2))
            .unzip();
        let n = NORM_BLOCK + 1;
        let h0 = Mat::from_fn(d, n, |i, r| x[(i + 31 * r) % d] * (1.0 + r as f64));
        let mut h = h0.clone();
        bias_norm_act_block::<f64, NORM_BLOCK>(
            Isa::widest(),
            Some(Unary::Elu(1.0)),
            (&b, &g, &s),
            1e-5,
            &mut h,
            0,
            &mut tmp,
        );
        bias_norm_act_block::<f64, 1>(
            Isa::widest(),
            Some(Unary::Elu(1.0)),
            (&b, &g, &s),
            1e-5,
            &mut h,
            NORM_BLOCK,
            &mut tmp,
        );
        for r in 0..n {
            let y: Vec<f64> = (0..d).map(|i| h0[(i, r)] + b[i]).collect();
            let mean = y.iter().sum::<f64>() / d as f64;
            let var = y.iter().map(|y| (y - mean).powi(2)).sum::<f64>() / d as f64;
            for i in 0..d {
                let z = (y[i] - mean) / (var + 1e-5).sqrt() * g[i] + s[i];
                let e = if z > 0.0 { z } else { z.exp_m1() };
                assert!(
                    (h[(i, r)] - e).abs() < 1e-12,
                    "sample {r}, feature {i}: {} vs {e}",
                    h[(i, r)]
                );
            }
        }
    }

    #[test]
    fn join_handles_an_empty_prefix() {
        assert_eq!(join("", 3), "3");
        assert_eq!(join("q1", 0), "q1.0");
    }

    #[test]
    fn householder_q_gives_the_same_bits_on_every_instruction_set() {
        let (m, n) = (230, 170);
        let mut z = vec![0.0f64; m * n];
        fill_normal(&mut z, &mut Seeds::new(5).fork("z", 0));
        let q = |isa| householder_q(isa, m, n, &mut z.clone());
        let want = q(Isa::Portable);
        for isa in [Isa::Avx512, Isa::Avx2] {
            if isa.is_available() {
                assert!(q(isa) == want, "{isa} differs from portable");
            }
        }
        // Orthonormal columns.
        let (q, _) = want;
        for a in 0..n {
            for b in 0..n {
                let dot: f64 = (0..m).map(|i| q[i * n + a] * q[i * n + b]).sum();
                let want = if a == b { 1.0 } else { 0.0 };
                assert!((dot - want).abs() < 1e-12, "column {a}·{b} = {dot}");
            }
        }
    }

    #[test]
    fn orthogonal_is_deterministic_under_a_seed() {
        let a: Mat<f64> = orthogonal(7, 4, 1.0, &mut Seeds::new(3).fork("w", 0));
        let b: Mat<f64> = orthogonal(7, 4, 1.0, &mut Seeds::new(3).fork("w", 0));
        assert_eq!(a, b);
    }
}
