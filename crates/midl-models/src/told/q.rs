//! TD-MPC's Q function (reference §1.1, `helper.q`): `[z, a] -> Linear(mlp_dim) -> LayerNorm
//! -> Tanh -> Linear(mlp_dim) -> ELU -> Linear(1)`, its last layer starting at zero.

use faer::Accum;
use midl_core::gemm::matmul;
use midl_core::kernels::{unary_forward_inplace, Unary};
use midl_core::nn::{Init, LayerNorm, Linear};
use midl_core::{Exec, Mat, MatRef, ParamId, ParamStore, Tape, Var};

/// One Q head. Its parameters are named as the modules of the equivalent
/// `torch.nn.Sequential`: `{name}.0` (linear), `{name}.1` (layer norm), `{name}.3` (linear),
/// `{name}.5` (linear; the tanh and the ELU take indices 2 and 4).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct QNet {
    l0: Linear,
    norm: LayerNorm,
    l3: Linear,
    l5: Linear,
}

/// Buffers of [`QNet::forward_inference`], feature-major `(features, batch)`.
#[derive(Clone, Debug)]
pub(crate) struct QWorkspace {
    h1: Mat<f32>,
    h2: Mat<f32>,
    out: Mat<f32>,
    /// The first layer's bias, the layer norm's gain and bias, the second layer's bias, as
    /// contiguous vectors (a `(1, d)` parameter's entries are a column stride apart).
    b0: Vec<f32>,
    gain: Vec<f32>,
    shift: Vec<f32>,
    b3: Vec<f32>,
    /// How the products run.
    pub exec: Exec,
}

impl Default for QWorkspace {
    fn default() -> Self {
        Self {
            h1: Mat::new(),
            h2: Mat::new(),
            out: Mat::new(),
            b0: Vec::new(),
            gain: Vec::new(),
            shift: Vec::new(),
            b3: Vec::new(),
            exec: Exec::SEQ,
        }
    }
}

/// Copies the `(1, d)` row `v` into `out`, resized to `d` (no allocation once sized).
fn row_into(v: &Mat<f32>, out: &mut Vec<f32>) {
    out.resize(v.ncols(), 0.0);
    for (j, o) in out.iter_mut().enumerate() {
        *o = v[(0, j)];
    }
}

/// A parameter on the tape: a trainable node, or (`frozen`) a constant copy of its value, so
/// that no gradient is computed for it (PyTorch's `requires_grad_(False)`).
fn weight(tape: &mut Tape<f32>, store: &ParamStore<f32>, id: ParamId, frozen: bool) -> Var {
    if frozen {
        tape.constant(store.value(id).as_ref())
    } else {
        tape.param(store, id)
    }
}

impl QNet {
    /// Registers the head under `name`: orthogonal weights (gain 1) and zero biases, the last
    /// layer all zero (reference §1.1).
    pub fn new(
        store: &mut ParamStore<f32>,
        name: &str,
        in_dim: usize,
        mlp_dim: usize,
        rng: &mut impl rand::Rng,
    ) -> Self {
        let orth = Init::Orthogonal { gain: 1.0 };
        let l0 = Linear::new(store, &format!("{name}.0"), in_dim, mlp_dim, orth, rng);
        let norm = LayerNorm::new(store, &format!("{name}.1"), mlp_dim);
        let l3 = Linear::new(store, &format!("{name}.3"), mlp_dim, mlp_dim, orth, rng);
        let l5 = Linear::new(store, &format!("{name}.5"), mlp_dim, 1, Init::Zeros, rng);
        Self { l0, norm, l3, l5 }
    }

    /// On the tape: `za: (n, in_dim) -> (n, 1)`. With `frozen`, the parameters enter as
    /// constants (gradients flow to `za` only).
    pub fn forward(
        &self,
        tape: &mut Tape<f32>,
        store: &ParamStore<f32>,
        za: Var,
        frozen: bool,
    ) -> Var {
        let lin = |tape: &mut Tape<f32>, l: &Linear, x: Var| {
            let w = weight(tape, store, l.weight, frozen);
            let b = weight(tape, store, l.bias, frozen);
            let y = tape.matmul_t(x, w);
            tape.add_bias(y, b)
        };
        let h = lin(tape, &self.l0, za);
        let g = weight(tape, store, self.norm.gain, frozen);
        let b = weight(tape, store, self.norm.bias, frozen);
        let h = tape.layer_norm(h, g, b, self.norm.eps as f32);
        let h = tape.tanh(h);
        let h = lin(tape, &self.l3, h);
        let h = tape.elu(h, 1.0);
        lin(tape, &self.l5, h)
    }

    /// Without a tape: `za: (n, in_dim)` -> `out: n` values. The hidden layers are kept
    /// feature-major so that each product reads both operands column by column.
    pub fn forward_inference(
        &self,
        store: &ParamStore<f32>,
        za: MatRef<'_, f32>,
        ws: &mut QWorkspace,
        out: &mut [f32],
    ) {
        let n = za.nrows();
        assert_eq!(out.len(), n, "QNet: out must hold one value per row");
        assert_eq!(
            za.ncols(),
            self.l0.in_dim,
            "QNet: input has the wrong width"
        );
        let exec = ws.exec;
        let d = self.l0.out_dim;
        ws.h1.resize_with(d, n, |_, _| 0.0);
        matmul(
            ws.h1.as_mut(),
            Accum::Replace,
            store.value(self.l0.weight).as_ref(),
            za.transpose(),
            1.0,
            exec,
        );
        row_into(store.value(self.l0.bias), &mut ws.b0);
        row_into(store.value(self.norm.gain), &mut ws.gain);
        row_into(store.value(self.norm.bias), &mut ws.shift);
        row_into(store.value(self.l3.bias), &mut ws.b3);
        let eps = self.norm.eps as f32;
        let inv_d = 1.0 / d as f32;
        for r in 0..n {
            let h = ws.h1.col_as_slice_mut(r);
            for (x, &b) in h.iter_mut().zip(&ws.b0) {
                *x += b;
            }
            let mean = h.iter().sum::<f32>() * inv_d;
            let var = h.iter().map(|x| (x - mean) * (x - mean)).sum::<f32>() * inv_d;
            let rstd = 1.0 / (var + eps).sqrt();
            for ((x, &g), &s) in h.iter_mut().zip(&ws.gain).zip(&ws.shift) {
                *x = (*x - mean) * rstd * g + s;
            }
            unary_forward_inplace(Unary::Tanh, h);
        }
        ws.h2.resize_with(d, n, |_, _| 0.0);
        matmul(
            ws.h2.as_mut(),
            Accum::Replace,
            store.value(self.l3.weight).as_ref(),
            ws.h1.as_ref(),
            1.0,
            exec,
        );
        for r in 0..n {
            let h = ws.h2.col_as_slice_mut(r);
            for (x, &b) in h.iter_mut().zip(&ws.b3) {
                *x += b;
            }
            unary_forward_inplace(Unary::Elu(1.0), h);
        }
        ws.out.resize_with(1, n, |_, _| 0.0);
        matmul(
            ws.out.as_mut(),
            Accum::Replace,
            store.value(self.l5.weight).as_ref(),
            ws.h2.as_ref(),
            1.0,
            exec,
        );
        let b5 = store.value(self.l5.bias)[(0, 0)];
        for (r, o) in out.iter_mut().enumerate() {
            *o = ws.out[(0, r)] + b5;
        }
    }
}
