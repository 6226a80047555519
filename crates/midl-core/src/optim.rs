//! Optimisation on a [`ParamStore`]: [`Adam`], global-norm gradient clipping
//! ([`clip_grad_norm`]) and Polyak (EMA) target updates ([`polyak_update`]).
//!
//! One training step, as PyTorch orders it: zero the gradients, backpropagate, clip, step.
//!
//! ```
//! use midl_core::optim::{clip_grad_norm, polyak_update, Adam, AdamConfig};
//! use midl_core::{Mat, ParamStore, Tape};
//!
//! // Fit w in L = (w − 3)².
//! let mut store = ParamStore::<f64>::new();
//! let w = store.add("w", Mat::zeros(1, 1));
//! let mut target = store.clone();
//! let mut adam = Adam::new(&store, AdamConfig { lr: 0.1, ..AdamConfig::default() });
//! let mut tape = Tape::new();
//! for _ in 0..300 {
//!     store.zero_grads();
//!     tape.clear();
//!     let wv = tape.param(&store, w);
//!     let d = tape.add_scalar(wv, -3.0);
//!     let sq = tape.square(d);
//!     let loss = tape.sum(sq);
//!     tape.backward(loss);
//!     tape.accumulate_grads(&mut store);
//!     clip_grad_norm(&mut store, 10.0).expect("finite gradients");
//!     adam.step(&mut store);
//!     polyak_update(&mut target, &store, 0.01);
//! }
//! assert!((store.value(w)[(0, 0)] - 3.0).abs() < 1e-3);
//! assert_eq!(adam.step_count(), 300);
//! ```

use faer::Mat;
use serde::{Deserialize, Serialize};

use crate::exec::{for_col_ranges, ColsMut};
use crate::{Error, Exec, Float, ParamId, ParamStore, Result};

// -------------------------------------------------------------------- Adam

fn default_lr() -> f64 {
    1e-3
}
fn default_beta1() -> f64 {
    0.9
}
fn default_beta2() -> f64 {
    0.999
}
fn default_eps() -> f64 {
    1e-8
}

/// Adam's hyper-parameters. Defaults are `torch.optim.Adam`'s; every field may be left out
/// of a config file.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamConfig {
    /// Step size; default `1e-3` (PyTorch's default, and MIDL's finetuning rate, paper Table 9,
    /// which uses `1e-4` for pretraining).
    #[serde(default = "default_lr")]
    pub lr: f64,
    /// Decay of the first-moment (mean) estimate, in `[0, 1)`; default `0.9` (PyTorch).
    #[serde(default = "default_beta1")]
    pub beta1: f64,
    /// Decay of the second-moment estimate, in `[0, 1)`; default `0.999` (PyTorch).
    #[serde(default = "default_beta2")]
    pub beta2: f64,
    /// Added to the denominator's square root; default `1e-8` (PyTorch).
    #[serde(default = "default_eps")]
    pub eps: f64,
    /// L2 penalty: `weight_decay · θ` is added to the gradient before the moments are updated,
    /// as `torch.optim.Adam` does (not the decoupled decay of AdamW); default `0` (PyTorch).
    #[serde(default)]
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: default_lr(),
            beta1: default_beta1(),
            beta2: default_beta2(),
            eps: default_eps(),
            weight_decay: 0.0,
        }
    }
}

impl AdamConfig {
    /// Checks the ranges PyTorch checks (`lr ≥ 0`, `eps ≥ 0`, `0 ≤ beta < 1`,
    /// `weight_decay ≥ 0`, all finite); the error names the offending field and its value.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let checks = [
            ("lr", self.lr, self.lr >= 0.0),
            ("beta1", self.beta1, (0.0..1.0).contains(&self.beta1)),
            ("beta2", self.beta2, (0.0..1.0).contains(&self.beta2)),
            ("eps", self.eps, self.eps >= 0.0),
            ("weight_decay", self.weight_decay, self.weight_decay >= 0.0),
        ];
        for (name, value, ok) in checks {
            if !ok || !value.is_finite() {
                return Err(format!("Adam {name} = {value} is out of range"));
            }
        }
        Ok(())
    }
}

/// Adam (Kingma & Ba, 2015) with bias correction, over a fixed set of parameters of one store,
/// computing exactly what `torch.optim.Adam` computes (its single-tensor path):
///
/// ```text
/// g  ← ∇θ + weight_decay · θ
/// m  ← lerp(m, g, 1 − β₁)                 (m + (1 − β₁)(g − m))
/// v  ← β₂ v + (1 − β₂) g²
/// θ  ← θ − (lr / (1 − β₁ᵗ)) · m / (√v / √(1 − β₂ᵗ) + eps)
/// ```
///
/// The step number `t` starts at 1. Every parameter of the set is updated on every step,
/// including those whose gradient is zero (PyTorch skips parameters whose `.grad` is `None`;
/// a store has no such state), so give parameters that are trained by different losses their
/// own `Adam` ([`Adam::for_params`]).
///
/// # State and checkpoints
/// The state is the step count and, per parameter, the moments `m` and `v` (PyTorch's
/// `exp_avg` and `exp_avg_sq`), in the order of [`params`](Self::params). Read it with
/// [`state`](Self::state) and restore it with [`set_state`](Self::set_state), or go through
/// a [`ParamStore`] for the safetensors checkpoint format: [`export_state`](Self::export_state)
/// names the moments `{param}.exp_avg` and `{param}.exp_avg_sq`, and
/// [`import_state`](Self::import_state) reads a store of that layout back (for loading, export
/// a template, fill it from the file, import it). The step count travels separately, as an
/// integer.
///
/// A step runs on one thread unless [`set_exec`](Self::set_exec) says otherwise; the result is
/// the same to the bit.
#[derive(Clone, Debug)]
pub struct Adam<T> {
    cfg: AdamConfig,
    ids: Vec<ParamId>,
    exp_avg: Vec<Mat<T>>,
    exp_avg_sq: Vec<Mat<T>>,
    step: u64,
    exec: Exec,
}

/// The per-step constants of the update, in the working precision.
#[derive(Clone, Copy)]
struct Consts<T> {
    /// `1 − β₁`, the weight of the lerp towards the gradient.
    w1: T,
    beta2: T,
    one_minus_beta2: T,
    /// `−lr / (1 − β₁ᵗ)`.
    neg_step_size: T,
    /// `√(1 − β₂ᵗ)`.
    bc2_sqrt: T,
    eps: T,
    weight_decay: T,
}

impl<T: Float> Adam<T> {
    /// Adam over every parameter of `store`, moments at zero.
    ///
    /// # Panics
    /// If `cfg` fails [`AdamConfig::validate`].
    #[track_caller]
    pub fn new(store: &ParamStore<T>, cfg: AdamConfig) -> Self {
        Self::for_params(store, store.ids(), cfg)
    }

    /// Adam over the given parameters of `store` (e.g. [`Mlp::params`](crate::nn::Mlp::params)),
    /// moments at zero.
    ///
    /// # Panics
    /// If `cfg` fails [`AdamConfig::validate`] or a parameter is listed twice.
    #[track_caller]
    pub fn for_params(
        store: &ParamStore<T>,
        ids: impl IntoIterator<Item = ParamId>,
        cfg: AdamConfig,
    ) -> Self {
        if let Err(e) = cfg.validate() {
            panic!("{e}");
        }
        let ids: Vec<ParamId> = ids.into_iter().collect();
        let mut sorted = ids.clone();
        sorted.sort_unstable();
        if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1]) {
            panic!("Adam: parameter `{}` is listed twice", store.name(w[0]));
        }
        let zeros = |id: &ParamId| {
            let v = store.value(*id);
            Mat::zeros(v.nrows(), v.ncols())
        };
        Adam {
            cfg,
            exp_avg: ids.iter().map(zeros).collect(),
            exp_avg_sq: ids.iter().map(zeros).collect(),
            ids,
            step: 0,
            exec: Exec::SEQ,
        }
    }

    /// How the steps run from now on.
    pub fn set_exec(&mut self, exec: Exec) {
        self.exec = exec;
    }

    /// How the steps run.
    pub fn exec(&self) -> Exec {
        self.exec
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &AdamConfig {
        &self.cfg
    }

    /// Changes the learning rate from the next step on (for schedules).
    ///
    /// # Panics
    /// If `lr` is negative or not finite.
    #[track_caller]
    pub fn set_lr(&mut self, lr: f64) {
        assert!(
            lr >= 0.0 && lr.is_finite(),
            "Adam lr = {lr} is out of range"
        );
        self.cfg.lr = lr;
    }

    /// The parameters this optimiser updates, in the order of its state.
    pub fn params(&self) -> &[ParamId] {
        &self.ids
    }

    /// Number of steps taken (PyTorch's `state["step"]`).
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// One update of every parameter from the gradients in `store`. The gradients are left as
    /// they are (zero them with [`ParamStore::zero_grads`] before the next backward pass).
    /// Allocates nothing; each matrix is updated column by column in one fused pass.
    ///
    /// # Panics
    /// If a parameter's shape differs from the one this optimiser was built for.
    #[track_caller]
    pub fn step(&mut self, store: &mut ParamStore<T>) {
        self.step += 1;
        let t = self.step as f64;
        let c = &self.cfg;
        let bc1 = 1.0 - c.beta1.powf(t);
        let bc2 = 1.0 - c.beta2.powf(t);
        let k = Consts {
            w1: T::of(1.0 - c.beta1),
            beta2: T::of(c.beta2),
            one_minus_beta2: T::of(1.0 - c.beta2),
            neg_step_size: T::of(-(c.lr / bc1)),
            bc2_sqrt: T::of(bc2.sqrt()),
            eps: T::of(c.eps),
            weight_decay: T::of(c.weight_decay),
        };
        // The lerp switches formula at weight 0.5, as PyTorch's does; the choice and the
        // weight decay are fixed for the step, so each gets its own monomorphised loop.
        let low = 1.0 - c.beta1 < 0.5;
        let decay = c.weight_decay != 0.0;
        for ((&id, m), v) in self
            .ids
            .iter()
            .zip(&mut self.exp_avg)
            .zip(&mut self.exp_avg_sq)
        {
            let (p, g) = store.value_and_grad_mut(id);
            assert!(
                p.nrows() == m.nrows() && p.ncols() == m.ncols(),
                "Adam: parameter {} is {}x{}, the optimiser was built for {}x{}",
                id.index(),
                p.nrows(),
                p.ncols(),
                m.nrows(),
                m.ncols()
            );
            let (rows, ncols) = (p.nrows(), p.ncols());
            let (p, m, v) = (ColsMut::new(p), ColsMut::new(m), ColsMut::new(v));
            for_col_ranges(self.exec, ncols, rows, &|js| {
                for j in js {
                    // SAFETY: each column is updated by one thread.
                    let cols = unsafe { (p.col(j), g.col_as_slice(j), m.col(j), v.col(j)) };
                    match (low, decay) {
                        (true, false) => adam_column::<T, true, false>(cols, k),
                        (true, true) => adam_column::<T, true, true>(cols, k),
                        (false, false) => adam_column::<T, false, false>(cols, k),
                        (false, true) => adam_column::<T, false, true>(cols, k),
                    }
                }
            });
        }
    }

    /// The state: step count, then `m` (`exp_avg`) and `v` (`exp_avg_sq`) per parameter in
    /// the order of [`params`](Self::params).
    pub fn state(&self) -> (u64, &[Mat<T>], &[Mat<T>]) {
        (self.step, &self.exp_avg, &self.exp_avg_sq)
    }

    /// Restores a state read by [`state`](Self::state) (copied in).
    ///
    /// # Panics
    /// If the number or shapes of the moments differ from this optimiser's.
    #[track_caller]
    pub fn set_state(&mut self, step: u64, exp_avg: &[Mat<T>], exp_avg_sq: &[Mat<T>]) {
        let n = self.ids.len();
        assert!(
            exp_avg.len() == n && exp_avg_sq.len() == n,
            "Adam state: {n} moments of each kind expected"
        );
        for (dst, src) in self
            .exp_avg
            .iter_mut()
            .zip(exp_avg)
            .chain(self.exp_avg_sq.iter_mut().zip(exp_avg_sq))
        {
            assert!(
                dst.nrows() == src.nrows() && dst.ncols() == src.ncols(),
                "Adam state: a moment is {}x{}, its parameter {}x{}",
                src.nrows(),
                src.ncols(),
                dst.nrows(),
                dst.ncols()
            );
            dst.copy_from(src);
        }
        self.step = step;
    }

    /// The moments as a store, for checkpoints: for each parameter in order,
    /// `{name}.exp_avg` then `{name}.exp_avg_sq` (PyTorch's state names), with `name` its
    /// name in `params`, the store this optimiser updates.
    pub fn export_state(&self, params: &ParamStore<T>) -> ParamStore<T> {
        let mut out = ParamStore::new();
        for ((&id, m), v) in self.ids.iter().zip(&self.exp_avg).zip(&self.exp_avg_sq) {
            let name = params.name(id);
            out.add(format!("{name}.exp_avg"), m.clone());
            out.add(format!("{name}.exp_avg_sq"), v.clone());
        }
        out
    }

    /// Restores the moments from a store laid out as [`export_state`](Self::export_state)
    /// lays it out, and the step count.
    ///
    /// # Panics
    /// If `state`'s names or shapes differ from what `export_state(params)` gives.
    #[track_caller]
    pub fn import_state(&mut self, params: &ParamStore<T>, state: &ParamStore<T>, step: u64) {
        assert_eq!(
            state.len(),
            2 * self.ids.len(),
            "Adam state: expected two moments per parameter"
        );
        for (k, &id) in self.ids.iter().enumerate() {
            let name = params.name(id);
            for (slot, suffix, dst) in [
                (2 * k, "exp_avg", &mut self.exp_avg[k]),
                (2 * k + 1, "exp_avg_sq", &mut self.exp_avg_sq[k]),
            ] {
                let sid = state.ids().nth(slot).expect("length checked");
                let expected = format!("{name}.{suffix}");
                assert_eq!(
                    state.name(sid),
                    expected,
                    "Adam state: tensor {slot} has the wrong name"
                );
                let src = state.value(sid);
                assert!(
                    src.nrows() == dst.nrows() && src.ncols() == dst.ncols(),
                    "Adam state: `{expected}` is {}x{}, expected {}x{}",
                    src.nrows(),
                    src.ncols(),
                    dst.nrows(),
                    dst.ncols()
                );
                dst.copy_from(src);
            }
        }
        self.step = step;
    }
}

/// PyTorch's `lerp(a, b, w)`: `a + w(b − a)` for `w < 0.5`, else `b − (b − a)(1 − w)`, so that
/// `w = 0` gives `a` and `w = 1` gives `b` exactly.
#[inline(always)]
fn lerp<T: Float, const LOW: bool>(a: T, b: T, w: T) -> T {
    if LOW {
        a + w * (b - a)
    } else {
        b - (b - a) * (T::ONE - w)
    }
}

/// The Adam update of one column: parameter, gradient, first and second moment.
#[inline(always)]
fn adam_column<T: Float, const LOW: bool, const DECAY: bool>(
    (p, g, m, v): (&mut [T], &[T], &mut [T], &mut [T]),
    k: Consts<T>,
) {
    let n = p.len();
    let (g, m, v) = (&g[..n], &mut m[..n], &mut v[..n]);
    for i in 0..n {
        let grad = if DECAY {
            g[i] + k.weight_decay * p[i]
        } else {
            g[i]
        };
        let mi = lerp::<T, LOW>(m[i], grad, k.w1);
        let vi = v[i] * k.beta2 + k.one_minus_beta2 * grad * grad;
        m[i] = mi;
        v[i] = vi;
        let denom = vi.sqrt() / k.bc2_sqrt + k.eps;
        p[i] += k.neg_step_size * mi / denom;
    }
}

// -------------------------------------------------------------------- clipping

/// The global L2 norm of the gradients of `ids`, accumulated in `f64`.
fn grad_norm_of<T: Float>(store: &ParamStore<T>, ids: &[ParamId]) -> f64 {
    let mut sq = 0.0f64;
    for &id in ids {
        let g = store.grad(id);
        for j in 0..g.ncols() {
            sq += g
                .col_as_slice(j)
                .iter()
                .map(|&x| x.to_f64() * x.to_f64())
                .sum::<f64>();
        }
    }
    sq.sqrt()
}

/// The global L2 norm of all gradients in `store`, as if they were one vector.
pub fn grad_norm<T: Float>(store: &ParamStore<T>) -> f64 {
    let ids: Vec<ParamId> = store.ids().collect();
    grad_norm_of(store, &ids)
}

/// Scales all gradients of `store` so that their global L2 norm is at most `max_norm`, as
/// `torch.nn.utils.clip_grad_norm_`: with `n` the norm, gradients are multiplied by
/// `max_norm / (n + 1e-6)` when that is below 1 and left alone (to the bit) otherwise. Returns
/// `n`, the norm before clipping, accumulated in `f64`. The factor is lowered by two units of
/// `T`'s rounding error (a relative 2.4e-7 in `f32`), which guarantees a clipped norm of at
/// most `max_norm` after rounding.
///
/// # Errors
/// [`Error::NonFinite`] if the norm is NaN or infinite; the gradients are then left as they
/// are (the step should be skipped or the run stopped).
///
/// # Panics
/// If `max_norm` is not positive.
#[track_caller]
pub fn clip_grad_norm<T: Float>(store: &mut ParamStore<T>, max_norm: f64) -> Result<f64> {
    let ids: Vec<ParamId> = store.ids().collect();
    clip_grad_norm_of(store, &ids, max_norm)
}

/// [`clip_grad_norm`] over the gradients of `ids` only (e.g. the model's parameters when the
/// store also holds the policy's). Allocates nothing.
///
/// # Errors
/// [`Error::NonFinite`] if the norm is NaN or infinite.
///
/// # Panics
/// If `max_norm` is not positive.
#[track_caller]
pub fn clip_grad_norm_of<T: Float>(
    store: &mut ParamStore<T>,
    ids: &[ParamId],
    max_norm: f64,
) -> Result<f64> {
    assert!(
        max_norm > 0.0,
        "clip_grad_norm: max_norm = {max_norm} must be positive"
    );
    let norm = grad_norm_of(store, ids);
    if !norm.is_finite() {
        return Err(Error::NonFinite {
            what: format!("gradient norm ({norm})"),
        });
    }
    let coef = max_norm / (norm + 1e-6);
    if coef < 1.0 {
        // Two units of rounding off the factor cover its rounding to `T` and that of each
        // product, so the clipped norm is at most `max_norm` in `f32` too (PyTorch's can
        // exceed it by a rounding error when the norm is large).
        let margin = 2.0 * <T as faer::traits::RealField>::epsilon_impl().to_f64();
        let c = T::of(coef * (1.0 - margin));
        for &id in ids {
            let g = store.grad_mut(id);
            for j in 0..g.ncols() {
                g.col_as_slice_mut(j).iter_mut().for_each(|x| *x *= c);
            }
        }
    }
    Ok(norm)
}

// -------------------------------------------------------------------- Polyak averaging

/// Polyak (EMA) update of a target network: `target ← (1 − tau)·target + tau·online` for every
/// parameter, computed as PyTorch's `target.lerp_(online, tau)` (TD-MPC's `helper.ema`), so
/// `tau = 1` copies `online` and `tau = 0` keeps `target`, exactly. Gradients are untouched.
/// Allocates nothing.
///
/// # Panics
/// If the stores differ in layout (names and shapes, in order), or `tau` is outside `[0, 1]`.
#[track_caller]
pub fn polyak_update<T: Float>(target: &mut ParamStore<T>, online: &ParamStore<T>, tau: f64) {
    assert!(
        (0.0..=1.0).contains(&tau),
        "polyak_update: tau = {tau} is outside [0, 1]"
    );
    assert!(
        target.same_layout(online),
        "polyak_update: target and online stores differ in layout"
    );
    let w = T::of(tau);
    let low = tau < 0.5;
    for id in online.ids() {
        let src = online.value(id);
        let dst = target.value_mut(id);
        for j in 0..src.ncols() {
            let (d, s) = (dst.col_as_slice_mut(j), src.col_as_slice(j));
            if low {
                d.iter_mut()
                    .zip(s)
                    .for_each(|(d, &s)| *d = lerp::<T, true>(*d, s, w));
            } else {
                d.iter_mut()
                    .zip(s)
                    .for_each(|(d, &s)| *d = lerp::<T, false>(*d, s, w));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lerp_is_exact_at_both_ends_and_matches_pytorch_between() {
        let (a, b) = (0.1f32, 7.3f32);
        assert_eq!(lerp::<f32, true>(a, b, 0.0), a);
        assert_eq!(lerp::<f32, false>(a, b, 1.0), b);
        // torch.tensor([1., -2., 3.], dtype=float64).lerp(torch.tensor([.5, 4., -1.]), w)
        let (t, o) = ([1.0, -2.0, 3.0], [0.5, 4.0, -1.0]);
        let low = [0.995, -1.94, 2.96];
        let high = [0.65, 2.1999999999999997, 0.20000000000000018];
        for i in 0..3 {
            assert_eq!(lerp::<f64, true>(t[i], o[i], 0.01), low[i]);
            assert_eq!(lerp::<f64, false>(t[i], o[i], 0.7), high[i]);
        }
    }

    #[test]
    fn config_validation_names_the_field() {
        assert!(AdamConfig::default().validate().is_ok());
        let bad = AdamConfig {
            beta2: 1.0,
            ..AdamConfig::default()
        };
        assert!(bad.validate().unwrap_err().contains("beta2"));
        let bad = AdamConfig {
            lr: f64::NAN,
            ..AdamConfig::default()
        };
        assert!(bad.validate().unwrap_err().contains("lr"));
    }
}
