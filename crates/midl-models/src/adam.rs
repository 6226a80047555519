//! Adam over a subset of a store's parameters (Kingma & Ba, 2015, with PyTorch's bias
//! correction). A stand-in with the interface of midl-core's `optim::Adam`, which replaces it
//! once midl-core ships its optimisers.

use midl_core::{Float, Mat, ParamId, ParamStore};

/// Adam's state for some parameters of one store.
#[derive(Clone, Debug)]
pub(crate) struct Adam<T> {
    ids: Vec<ParamId>,
    m: Vec<Mat<T>>,
    v: Vec<Mat<T>>,
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    t: i32,
}

impl<T: Float> Adam<T> {
    /// Adam with PyTorch's defaults (`β = (0.9, 0.999)`, `ε = 1e-8`) and learning rate `lr`
    /// over `ids`.
    pub(crate) fn for_params(store: &ParamStore<T>, ids: &[ParamId], lr: f64) -> Self {
        let zeros = |id: &ParamId| Mat::zeros(store.value(*id).nrows(), store.value(*id).ncols());
        Self {
            ids: ids.to_vec(),
            m: ids.iter().map(zeros).collect(),
            v: ids.iter().map(zeros).collect(),
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            t: 0,
        }
    }

    /// One bias-corrected step from the gradients in `store`; the caller zeroes them.
    pub(crate) fn step(&mut self, store: &mut ParamStore<T>) {
        self.t += 1;
        let (b1, b2) = (T::of(self.beta1), T::of(self.beta2));
        let (c1, c2) = (1.0 - self.beta1.powi(self.t), 1.0 - self.beta2.powi(self.t));
        let step = T::of(self.lr / c1);
        let inv_c2 = T::of(1.0 / c2);
        let eps = T::of(self.eps);
        for ((id, m), v) in self.ids.iter().zip(&mut self.m).zip(&mut self.v) {
            let (p, g) = store.value_and_grad_mut(*id);
            for j in 0..p.ncols() {
                let (pc, gc) = (p.col_as_slice_mut(j), g.col_as_slice(j));
                let (mc, vc) = (m.col_as_slice_mut(j), v.col_as_slice_mut(j));
                for (((p, &g), m), v) in pc.iter_mut().zip(gc).zip(mc.iter_mut()).zip(vc.iter_mut())
                {
                    *m = b1 * *m + (T::ONE - b1) * g;
                    *v = b2 * *v + (T::ONE - b2) * g * g;
                    *p -= step * *m / ((*v * inv_c2).sqrt() + eps);
                }
            }
        }
    }
}
