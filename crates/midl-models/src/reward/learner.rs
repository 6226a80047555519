//! What every reward with networks of its own shares: the parameters, their optimisers, the
//! tape they train on, the step, the snapshot, and the differentiable pieces URLB's losses are
//! made of (the row-wise L2 norm, row normalisation).

use midl_core::nn::{Activation, Init, Mlp, MlpConfig, MlpWorkspace};
use midl_core::optim::{Adam, AdamConfig};
use midl_core::rng::Rng;
use midl_core::snapshot::{Snapshot, SnapshotError};
use midl_core::{Exec, Float, Mat, ParamId, ParamStore, Tape, Var};

use crate::{Error, Result};

/// A reward's networks: one store, one Adam per group of parameters (URLB gives each of a
/// method's networks its own optimiser), the tape of the update and a workspace for
/// tape-free passes, all running as its [`Exec`] says.
#[derive(Debug)]
pub(crate) struct Learner<T: Float> {
    pub store: ParamStore<T>,
    pub opts: Vec<(&'static str, Adam<T>)>,
    pub tape: Tape<T>,
    pub ws: MlpWorkspace<T>,
    pub exec: Exec,
}

impl<T: Float> Learner<T> {
    pub fn new() -> Self {
        Self {
            store: ParamStore::new(),
            opts: Vec::new(),
            tape: Tape::new(),
            ws: MlpWorkspace::new(),
            exec: Exec::SEQ,
        }
    }

    /// How the update, the tape-free passes and the optimisers run from now on (one thread
    /// unless set; the values do not depend on it).
    pub fn set_exec(&mut self, exec: Exec) {
        self.exec = exec;
        self.tape.set_exec(exec);
        self.ws.set_exec(exec);
        for (_, opt) in &mut self.opts {
            opt.set_exec(exec);
        }
    }

    /// Adds an Adam (PyTorch's defaults) with learning rate `lr` over `params`, as `name` in
    /// snapshots.
    pub fn add_opt(&mut self, name: &'static str, params: Vec<ParamId>, lr: f64) {
        let mut adam = Adam::for_params(
            &self.store,
            params,
            AdamConfig {
                lr,
                ..AdamConfig::default()
            },
        );
        adam.set_exec(self.exec);
        self.opts.push((name, adam));
    }

    /// Records `loss` on the cleared tape over the store, then [`step`](Self::step)s.
    pub fn train(
        &mut self,
        what: &str,
        loss: impl FnOnce(&mut Tape<T>, &ParamStore<T>) -> Var,
    ) -> Result<f64> {
        self.tape.clear();
        let l = loss(&mut self.tape, &self.store);
        self.step(l, what)
    }

    /// Backpropagates the scalar `loss` recorded on the tape, steps every optimiser and zeroes
    /// the gradients; returns the loss. A loss that is not finite changes nothing and is an
    /// error naming `what`.
    pub fn step(&mut self, loss: Var, what: &str) -> Result<f64> {
        let value = self.tape.scalar(loss).to_f64();
        if !value.is_finite() {
            return Err(Error::NonFinite {
                what: format!("{what} ({value})"),
            });
        }
        self.tape.backward(loss);
        self.tape.accumulate_grads(&mut self.store);
        for (_, opt) in &mut self.opts {
            opt.step(&mut self.store);
        }
        self.store.zero_grads();
        Ok(value)
    }

    /// The parameters as `net.*` and each optimiser as `{name}.*`.
    pub fn snapshot_into(&self, snap: &mut Snapshot) {
        put_store(snap, "net", &self.store);
        for (name, opt) in &self.opts {
            put_store(snap, name, &opt.export_state(&self.store));
            snap.put_counter(format!("{name}.step"), opt.step_count());
        }
    }

    /// Restores what [`snapshot_into`](Self::snapshot_into) wrote.
    pub fn restore_from(&mut self, snap: &mut Snapshot) -> std::result::Result<(), SnapshotError> {
        take_store(snap, "net", &mut self.store)?;
        for (name, opt) in &mut self.opts {
            let mut state = opt.export_state(&self.store);
            take_store(snap, name, &mut state)?;
            let step = snap.take_counter(&format!("{name}.step"))?;
            opt.import_state(&self.store, &state, step);
        }
        Ok(())
    }
}

/// Every parameter of `store` as `prefix.{name}`, in `f32` (exact for `f32` stores).
pub(crate) fn put_store<T: Float>(snap: &mut Snapshot, prefix: &str, store: &ParamStore<T>) {
    for id in store.ids() {
        let v = store.value(id);
        snap.put(
            format!("{prefix}.{}", store.name(id)),
            Mat::from_fn(v.nrows(), v.ncols(), |i, j| v[(i, j)].to_f64() as f32),
        );
    }
}

/// Restores every parameter of `store` from `prefix.{name}`.
pub(crate) fn take_store<T: Float>(
    snap: &mut Snapshot,
    prefix: &str,
    store: &mut ParamStore<T>,
) -> std::result::Result<(), SnapshotError> {
    let ids: Vec<_> = store.ids().collect();
    for id in ids {
        let (r, c) = (store.value(id).nrows(), store.value(id).ncols());
        let m = snap.take(&format!("{prefix}.{}", store.name(id)), (r, c))?;
        *store.value_mut(id) = Mat::from_fn(r, c, |i, j| T::of(f64::from(m[(i, j)])));
    }
    Ok(())
}

/// An `f64` as the bits of a counter.
pub(crate) fn put_f64(snap: &mut Snapshot, name: &str, x: f64) {
    snap.put_counter(name, x.to_bits());
}

/// An `f64` from the bits of a counter.
pub(crate) fn take_f64(snap: &mut Snapshot, name: &str) -> std::result::Result<f64, SnapshotError> {
    snap.take_counter(name).map(f64::from_bits)
}

/// URLB's MLP `in → hidden.. → out` with ReLU between (its `nn.Sequential` of `Linear` and
/// `ReLU`), orthogonal weights and zero biases as URLB's `utils.weight_init` draws them,
/// registered in `store` under `name`.
pub(crate) fn relu_mlp<T: Float>(
    store: &mut ParamStore<T>,
    name: &str,
    dims: &[usize],
    output: Activation,
    rng: &mut Rng,
) -> Mlp {
    let cfg = MlpConfig {
        activation: Activation::Relu,
        output_activation: output,
        init: Init::Orthogonal { gain: 1.0 },
        ..MlpConfig::new(dims)
    };
    Mlp::new(store, name, &cfg, rng)
}

/// `[in, hidden.., out]`.
pub(crate) fn dims(input: usize, hidden: &[usize], output: usize) -> Vec<usize> {
    let mut d = vec![input];
    d.extend(hidden);
    d.push(output);
    d
}

/// Added under the square root of [`row_norm`]: PyTorch's `torch.norm` has a zero subgradient
/// at the origin, where `√x` has none; `1e-12` keeps the gradient finite there and moves no
/// norm above `1e-6` by more than rounding.
pub(crate) const NORM_EPS: f64 = 1e-12;

/// `‖x_i‖₂` of each row, `(n, d) -> (n, 1)` (`torch.norm(x, dim=-1, p=2)`).
pub(crate) fn row_norm<T: Float>(tape: &mut Tape<T>, x: Var) -> Var {
    let sq = tape.square(x);
    let s = tape.row_sum(sq);
    let s = tape.add_scalar(s, T::of(NORM_EPS));
    tape.sqrt(s)
}

/// `x_i / max(‖x_i‖₂, 1e-12)` of each row (`F.normalize(x, dim=1)`).
pub(crate) fn normalize_rows<T: Float>(tape: &mut Tape<T>, x: Var) -> Var {
    let n = row_norm(tape, x);
    let n = tape.clamp(n, T::of(1e-12), T::of(f64::MAX));
    tape.div(x, n)
}

/// The same without a tape, in place.
pub(crate) fn normalize_rows_values<T: Float>(x: &mut Mat<T>) {
    for i in 0..x.nrows() {
        let norm = (0..x.ncols())
            .map(|j| x[(i, j)] * x[(i, j)])
            .fold(T::ZERO, |a, b| a + b)
            .sqrt()
            .max(T::of(1e-12));
        for j in 0..x.ncols() {
            x[(i, j)] /= norm;
        }
    }
}

/// Copies `[a, b]` (the same rows) into `out`.
pub(crate) fn concat_into<T: Float>(
    a: midl_core::MatRef<'_, T>,
    b: midl_core::MatRef<'_, T>,
    out: &mut Mat<T>,
) {
    let (n, da, db) = (a.nrows(), a.ncols(), b.ncols());
    assert_eq!(b.nrows(), n, "concat_into: rows differ");
    out.resize_with(n, da + db, |_, _| T::ZERO);
    out.as_mut().subcols_mut(0, da).copy_from(a);
    out.as_mut().subcols_mut(da, db).copy_from(b);
}

/// URLB's trunk `Linear → LayerNorm → tanh` (ICM-APT's representation, the DDPG trunks).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Trunk {
    pub linear: midl_core::nn::Linear,
    pub norm: midl_core::nn::LayerNorm,
}

impl Trunk {
    /// Registers `{name}.0` (the linear layer, orthogonal) and `{name}.1` (the norm).
    pub fn new<T: Float>(
        store: &mut ParamStore<T>,
        name: &str,
        in_dim: usize,
        out_dim: usize,
        rng: &mut Rng,
    ) -> Self {
        let linear = midl_core::nn::Linear::new(
            store,
            &format!("{name}.0"),
            in_dim,
            out_dim,
            Init::Orthogonal { gain: 1.0 },
            rng,
        );
        let norm = midl_core::nn::LayerNorm::new(store, &format!("{name}.1"), out_dim);
        Self { linear, norm }
    }

    /// On the tape.
    pub fn forward<T: Float>(&self, tape: &mut Tape<T>, store: &ParamStore<T>, x: Var) -> Var {
        let h = self.linear.forward(tape, store, x);
        let h = self.norm.forward(tape, store, h);
        tape.tanh(h)
    }

    /// Without a tape, into `out` (`pre` and `stats` are scratch), its product run as `exec`
    /// says.
    pub fn forward_inference<T: Float>(
        &self,
        store: &ParamStore<T>,
        x: midl_core::MatRef<'_, T>,
        pre: &mut Mat<T>,
        stats: &mut Mat<T>,
        out: &mut Mat<T>,
        exec: Exec,
    ) {
        self.linear.forward_inference(store, x, pre, exec);
        self.norm.forward_inference(store, pre.as_ref(), out, stats);
        Activation::Tanh.apply_inplace(out);
    }
}
