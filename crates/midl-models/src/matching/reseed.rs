//! Split-and-merge re-seeding of the members under [`Em`](super::Em) matching, on either
//! backbone: an addition to paper G.1, which has none.
//!
//! Generalised EM (one gradient step per update) cannot leave a local optimum of the mixture
//! likelihood. On the quadrant-wind toy the usual one has two members on one wind while a third
//! sits between two other winds, and the gate routes both of their quadrants to it. The idea of
//! the SMEM algorithm (Ueda, Nakano, Ghahramani & Hinton 2000, "SMEM algorithm for mixture
//! models", Neural Computation 12) is to merge two components that explain the same data and
//! split one that explains two populations. Here that is done in place, without changing the
//! number of members, and with cheap estimates of both criteria on the current batch:
//!
//! - **Merge loss** of member `b`: how much the batch's mean log-likelihood (Eq. 25) would drop
//!   if `b`'s density were replaced by that of the member `a ≠ b` that replaces it best, its gate
//!   weight kept: `min_a mean_i [log Σ_z q_iz g_iz − log(Σ_{z≠b} q_iz g_iz + q_ia g_ib)]` (with
//!   `q = q_θ(s'|s,a,z)`, `g = q_ψ(z|s,a)`). It is about zero for a duplicate, for a member
//!   with no gate weight, and negative for a member whose rows another member explains better.
//! - **Split gain** of member `k`: the residuals `s' − f_θk(s,a)` of the batch, weighted by the
//!   posterior `p(k|s,a,s')` (Eq. 30), are clustered into two groups (2-means, started from the
//!   sign of the projection on their principal axis). The gain is the drop of the weighted sum
//!   of squares from one centre to two, in nats per row: `Σ_i p_ik (‖r_i − c̄‖² − ‖r_i −
//!   c_{j(i)}‖²) / (2σ² n)`. It is what two copies of `k`, each shifted to one centre, would
//!   gain over one shifted to the mean; about zero when `k`'s residuals form one cluster.
//!
//! The pair `(k, b)`, `b ≠ k`, with the largest net gain `gain(k) − max(loss(b), 0)` is
//! re-seeded when that net gain reaches
//! [`EmConfig::reseed_min_gain`](super::EmConfig::reseed_min_gain) (a negative merge loss
//! is no evidence that the split pays, so the split gain alone must reach it):
//!
//! 1. `b`'s parameters become a copy of `k`'s.
//! 2. The gate's output unit of `b` becomes a copy of `k`'s, and both biases drop by `ln 2`:
//!    the copies share `k`'s gate weight, and the weight `b` had is spread over the others by
//!    the softmax. Where `b` had no weight, the mixture is unchanged up to step 3.
//! 3. Each copy moves a small step toward its own cluster: its predictions shift by the
//!    fraction [`EmConfig::reseed_push`](super::EmConfig::reseed_push) of the cluster's centre
//!    `c_j` (the weighted mean of its residuals). On the state backbone this is a gradient step
//!    on the cluster's weighted squared error, sized so that a member predicting a constant
//!    offset (a wind) moves exactly that far; a wind member's step is tangent to its sphere, so
//!    it keeps its fixed norm. TOLD's latent members are MLPs whose output layer's bias is such
//!    an offset, so the copy's output bias moves by `push · c_j`: the same shift, exactly.
//! 4. The Adam moments of both copies' parameters and of their gate units are reset (TOLD: in
//!    its one model Adam; the state backbone: in the members' and the gate's).
//!
//! EM then separates the copies. Nothing here is random: the step comes from the batch, so a
//! run stays reproducible and a checkpoint needs no extra state. On TOLD the rows are the
//! update's `H·B` real latent transitions `(h⁻(s_t), a_t) → h⁻(s_{t+1})`, the residuals latent
//! ones, and `σ` the latent members' (the encoder is left as it is: the split concerns the
//! dynamics, not the latent space).
//!
//! A known weakness: a member whose region is missing from the batch has a merge loss of about
//! zero, like a duplicate, and a member that is only passing between two winds shows a split
//! gain; a check that sees both merges a good member away (on the toy: 2 of 300 runs, late in the
//! run, with too few updates left to recover).

use midl_core::nn::Linear;
use midl_core::optim::Adam;
use midl_core::{Float, Mat, MatRef, ParamId, ParamStore};

use crate::{Batch, Ensemble};

/// The pair to re-seed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Plan {
    /// The member to split (`k`): it keeps its parameters, and one copy of them.
    pub split: usize,
    /// The member to merge away (`b`): it becomes the second copy.
    pub merge: usize,
    /// `gain(k) − max(loss(b), 0)`, nats per row.
    pub net_gain: f64,
}

/// An optimiser's first and second moments, one matrix per parameter.
type Moments<T> = (Vec<Mat<T>>, Vec<Mat<T>>);

/// The work buffers of re-seeding, sized by the first check; nothing else of it outlives an
/// update.
#[derive(Debug)]
pub(crate) struct Reseed<T: Float> {
    /// Each member's prediction on the batch, for a backbone that has none at hand (the state
    /// one): |Z| matrices (n, d).
    pub preds: Vec<Mat<T>>,
    /// The parameters of the member to split (`[0]`) and of the one to merge away (`[1]`).
    pub ids: [Vec<ParamId>; 2],
    /// The 2-means cluster (0 or 1) of each row, for the member last clustered.
    assign: Vec<u8>,
    /// The residual mean `c̄` and the two centres `c_0, c_1`, each d values.
    mean: Vec<f64>,
    centres: [Vec<f64>; 2],
    /// Power iteration: the weighted covariance (d × d, row-major) and two vectors.
    cov: Vec<f64>,
    dir: Vec<f64>,
    next: Vec<f64>,
    /// `gain(k)` and `loss(b)` per member.
    gains: Vec<f64>,
    losses: Vec<f64>,
    /// A column of a parameter in transit between members.
    column: Vec<T>,
    /// Adam moments in transit (first and second), one pair of lists per optimiser slot, so
    /// that neither list changes length.
    moments: [Moments<T>; 2],
}

/// Lloyd iterations of the 2-means after the principal-axis split (the toy's clusters settle in
/// one or two).
const LLOYD_ITERATIONS: usize = 20;
/// Power iterations for the principal axis.
const POWER_ITERATIONS: usize = 50;

impl<T: Float> Reseed<T> {
    pub fn new() -> Self {
        Self {
            preds: Vec::new(),
            ids: [Vec::new(), Vec::new()],
            assign: Vec::new(),
            mean: Vec::new(),
            centres: [Vec::new(), Vec::new()],
            cov: Vec::new(),
            dir: Vec::new(),
            next: Vec::new(),
            gains: Vec::new(),
            losses: Vec::new(),
            column: Vec::new(),
            moments: [(Vec::new(), Vec::new()), (Vec::new(), Vec::new())],
        }
    }

    /// The state ensemble's predictions on `batch` into [`preds`](Self::preds).
    pub fn predict(&mut self, ens: &Ensemble<T>, batch: &Batch<T>) {
        self.preds.resize_with(ens.num_members(), Mat::new);
        ens.predictions(batch.s.as_ref(), batch.a.as_ref(), &mut self.preds);
        crate::simd::end_wide_vector_state();
    }

    /// The best pair to re-seed, if its net gain reaches `min_gain`, from the members'
    /// predictions `preds` (|Z| matrices (n, d)) of the `targets: (n, d)`. `log_post` is the
    /// E-step's `log p(z|s,a,s')` (Eq. 30), `log_q` and `log_gate` `log q_θ` (up to a constant
    /// per row) and `log q_ψ`, all (n, K) under the current parameters; `sigma` the members'
    /// `σ`.
    #[allow(clippy::too_many_arguments)]
    pub fn plan(
        &mut self,
        preds: &[Mat<T>],
        targets: MatRef<'_, T>,
        log_post: &Mat<T>,
        log_q: &Mat<T>,
        log_gate: &Mat<T>,
        sigma: f64,
        min_gain: f64,
    ) -> Option<Plan> {
        let k = preds.len();
        if k < 2 || targets.nrows() == 0 {
            return None;
        }
        self.gains.resize(k, 0.0);
        self.losses.resize(k, 0.0);
        for (z, pred) in preds.iter().enumerate() {
            self.gains[z] = self.cluster(z, pred.as_ref(), targets, log_post, sigma);
            self.losses[z] = merge_loss(z, log_q, log_gate);
        }
        let mut best: Option<Plan> = None;
        for split in 0..k {
            for merge in (0..k).filter(|&b| b != split) {
                // A negative merge loss (another member explains b's rows better) is no gain.
                let net_gain = self.gains[split] - self.losses[merge].max(0.0);
                if best.is_none_or(|p| net_gain > p.net_gain) {
                    best = Some(Plan {
                        split,
                        merge,
                        net_gain,
                    });
                }
            }
        }
        best.filter(|p| p.net_gain >= min_gain)
    }

    /// The split gain of member `z`, whose predictions are `pred` (see the [module
    /// docs](self)), in nats per row; leaves the rows' clusters in `assign` and the centres in
    /// `centres`.
    pub fn cluster(
        &mut self,
        z: usize,
        pred: MatRef<'_, T>,
        targets: MatRef<'_, T>,
        log_post: &Mat<T>,
        sigma: f64,
    ) -> f64 {
        let (n, d) = (targets.nrows(), targets.ncols());
        let res = |i: usize, j: usize| (targets[(i, j)] - pred[(i, j)]).to_f64();
        let p = |i: usize| log_post[(i, z)].to_f64().exp();
        self.assign.resize(n, 0);
        self.mean.resize(d, 0.0);
        for c in &mut self.centres {
            c.resize(d, 0.0);
        }
        let total: f64 = (0..n).map(p).sum();
        if total <= 1e-12 {
            return 0.0;
        }
        for j in 0..d {
            self.mean[j] = (0..n).map(|i| p(i) * res(i, j)).sum::<f64>() / total;
        }
        // The principal axis of the weighted residuals, started from the row that deviates most.
        self.cov.resize(d * d, 0.0);
        self.cov.fill(0.0);
        let (mut far, mut far_dev) = (0, -1.0);
        for i in 0..n {
            let w = p(i);
            let mut dev = 0.0;
            for a in 0..d {
                let ra = res(i, a) - self.mean[a];
                dev += ra * ra;
                for b in 0..d {
                    self.cov[a * d + b] += w * ra * (res(i, b) - self.mean[b]);
                }
            }
            if w * dev > far_dev {
                (far, far_dev) = (i, w * dev);
            }
        }
        if far_dev <= 0.0 {
            return 0.0;
        }
        self.dir.resize(d, 0.0);
        self.next.resize(d, 0.0);
        for j in 0..d {
            self.dir[j] = res(far, j) - self.mean[j];
        }
        for _ in 0..POWER_ITERATIONS {
            for a in 0..d {
                self.next[a] = (0..d).map(|b| self.cov[a * d + b] * self.dir[b]).sum();
            }
            let len = self.next.iter().map(|x| x * x).sum::<f64>().sqrt();
            if len <= 0.0 {
                return 0.0;
            }
            for (x, y) in self.dir.iter_mut().zip(&self.next) {
                *x = y / len;
            }
        }
        for i in 0..n {
            let proj: f64 = (0..d)
                .map(|j| (res(i, j) - self.mean[j]) * self.dir[j])
                .sum();
            self.assign[i] = u8::from(proj >= 0.0);
        }
        // Lloyd's iterations, weighted by the posterior.
        for _ in 0..LLOYD_ITERATIONS {
            for (c, side) in self.centres.iter_mut().zip([0u8, 1]) {
                let w: f64 = (0..n).filter(|&i| self.assign[i] == side).map(p).sum();
                if w <= 1e-12 {
                    return 0.0;
                }
                for (j, cj) in c.iter_mut().enumerate() {
                    *cj = (0..n)
                        .filter(|&i| self.assign[i] == side)
                        .map(|i| p(i) * res(i, j))
                        .sum::<f64>()
                        / w;
                }
            }
            let mut changed = false;
            for i in 0..n {
                let dist = |c: &[f64]| (0..d).map(|j| (res(i, j) - c[j]).powi(2)).sum::<f64>();
                let side = u8::from(dist(&self.centres[1]) < dist(&self.centres[0]));
                changed |= side != self.assign[i];
                self.assign[i] = side;
            }
            if !changed {
                break;
            }
        }
        let mut gain = 0.0;
        for i in 0..n {
            let c = &self.centres[usize::from(self.assign[i])];
            let (mut one, mut two) = (0.0, 0.0);
            for (j, (cj, mj)) in c.iter().zip(&self.mean).enumerate() {
                let r = res(i, j);
                one += (r - mj).powi(2);
                two += (r - cj).powi(2);
            }
            gain += p(i) * (one - two);
        }
        gain / (2.0 * sigma * sigma * n as f64)
    }

    /// The centre `c_side` of the last [`cluster`](Self::cluster)ed member's residuals: side 0
    /// is the merged member's copy's, side 1 the split member's.
    pub fn centre(&self, side: usize) -> &[f64] {
        &self.centres[side]
    }

    /// Copies the values of the parameters `ids[0]` into `ids[1]` (the same layout).
    pub fn copy_member(&mut self, store: &mut ParamStore<T>) {
        let [src, dst] = &self.ids;
        assert_eq!(
            src.len(),
            dst.len(),
            "re-seeding: members of one ensemble have the same layout"
        );
        for (&pk, &pb) in src.iter().zip(dst) {
            for c in 0..store.value(pk).ncols() {
                self.column.clear();
                self.column
                    .extend_from_slice(store.value(pk).col_as_slice(c));
                let dst = store.value_mut(pb);
                dst.col_as_slice_mut(c).copy_from_slice(&self.column);
            }
        }
    }

    /// The weights of the state backbone's push, into `weights: (n, K)` (zero beforehand):
    /// `p(k|·)/n` of each row of the last clustering, in the column of its cluster's copy (`b`
    /// for cluster 0, `k` for 1), with `pred_k` the split member's predictions. Returns each
    /// cluster's drop `Σ_i p_ik (‖r_i‖² − ‖r_i − c_side‖²)/n`, what a step's size is computed
    /// from ([`gradient_push`]).
    pub fn push_weights(
        &self,
        k: usize,
        b: usize,
        pred_k: MatRef<'_, T>,
        targets: MatRef<'_, T>,
        log_post: &Mat<T>,
        weights: &mut Mat<T>,
    ) -> [f64; 2] {
        let n = targets.nrows();
        let inv_n = 1.0 / n as f64;
        let mut drop = [0.0f64; 2];
        for i in 0..n {
            let side = usize::from(self.assign[i]);
            let p = log_post[(i, k)].to_f64().exp() * inv_n;
            weights[(i, [b, k][side])] = T::of(p);
            let c = &self.centres[side];
            let (mut before, mut after) = (0.0, 0.0);
            for (j, cj) in c.iter().enumerate() {
                let r = (targets[(i, j)] - pred_k[(i, j)]).to_f64();
                before += r * r;
                after += (r - cj).powi(2);
            }
            drop[side] += p * (before - after);
        }
        drop
    }

    /// Resets both Adam moments of `opt` (through the buffers of `slot`) for the parameters of
    /// both copies (`ids`) and for the gate units `k` and `b` of its output layer `last`.
    pub fn reset_moments(
        &mut self,
        slot: usize,
        opt: &mut Adam<T>,
        last: &Linear,
        k: usize,
        b: usize,
    ) {
        let (step, m, v) = opt.state();
        let (bm, bv) = &mut self.moments[slot];
        for (dst, src) in [(&mut *bm, m), (&mut *bv, v)] {
            dst.resize_with(src.len(), Mat::new);
            for (d, s) in dst.iter_mut().zip(src) {
                d.resize_with(s.nrows(), s.ncols(), |_, _| T::ZERO);
                d.copy_from(s);
            }
        }
        let copied = |id: ParamId| self.ids.iter().any(|ids| ids.contains(&id));
        for (j, &id) in opt.params().iter().enumerate() {
            for mat in [&mut bm[j], &mut bv[j]] {
                if copied(id) {
                    mat.fill(T::ZERO);
                } else if id == last.weight {
                    for c in 0..mat.ncols() {
                        (mat[(k, c)], mat[(b, c)]) = (T::ZERO, T::ZERO);
                    }
                } else if id == last.bias {
                    (mat[(0, k)], mat[(0, b)]) = (T::ZERO, T::ZERO);
                }
            }
        }
        opt.set_state(step, bm, bv);
    }
}

/// The gate's output unit `b` of layer `last` becomes a copy of `k`'s and both biases drop by
/// `ln 2`: the copies share `k`'s gate weight.
pub(crate) fn split_gate_unit<T: Float>(
    store: &mut ParamStore<T>,
    last: &Linear,
    k: usize,
    b: usize,
) {
    let ln2 = T::of(std::f64::consts::LN_2);
    let w = store.value_mut(last.weight);
    for j in 0..w.ncols() {
        w[(b, j)] = w[(k, j)];
    }
    let bias = store.value_mut(last.bias);
    bias[(0, k)] -= ln2;
    bias[(0, b)] = bias[(0, k)];
}

/// One gradient step on the parameters `params` with the gradients in `store`, sized so that a
/// member predicting a constant offset moves the fraction `push` of the way to its cluster's
/// centre (`drop` is that cluster's, from [`Reseed::push_weights`]); nothing when either is
/// zero.
pub(crate) fn gradient_push<T: Float>(
    store: &mut ParamStore<T>,
    params: &[ParamId],
    drop: f64,
    push: f64,
) {
    let g2: f64 = params
        .iter()
        .map(|&id| {
            let g = store.grad(id);
            let mut s = 0.0;
            for c in 0..g.ncols() {
                s += g
                    .col_as_slice(c)
                    .iter()
                    .map(|x| x.to_f64().powi(2))
                    .sum::<f64>();
            }
            s
        })
        .sum();
    if !(g2 > 0.0 && drop > 0.0) {
        return;
    }
    // For a constant offset Δ with L(Δ) = Σ w ‖r − Δ‖², this step gives Δ = push · c.
    let eta = T::of(2.0 * push * drop / g2);
    for &id in params {
        let (value, grad) = store.value_and_grad_mut(id);
        for c in 0..value.ncols() {
            for (x, g) in value
                .col_as_slice_mut(c)
                .iter_mut()
                .zip(grad.col_as_slice(c))
            {
                *x -= eta * *g;
            }
        }
    }
}

/// `loss(b)` of the [module docs](self): the smallest drop of the mean log-likelihood over the
/// members `a ≠ b` that could take over `b`'s density.
fn merge_loss<T: Float>(b: usize, log_q: &Mat<T>, log_gate: &Mat<T>) -> f64 {
    let (n, k) = (log_q.nrows(), log_q.ncols());
    let joint = |i: usize, z: usize| (log_q[(i, z)] + log_gate[(i, z)]).to_f64();
    let mut best = f64::INFINITY;
    for a in (0..k).filter(|&a| a != b) {
        let mut total = 0.0;
        for i in 0..n {
            let replaced = (log_q[(i, a)] + log_gate[(i, b)]).to_f64();
            let max = (0..k).map(|z| joint(i, z)).fold(replaced, f64::max);
            let now: f64 = (0..k).map(|z| (joint(i, z) - max).exp()).sum();
            let then: f64 = (0..k)
                .filter(|&z| z != b)
                .map(|z| (joint(i, z) - max).exp())
                .sum::<f64>()
                + (replaced - max).exp();
            total += now.ln() - then.ln();
        }
        best = best.min(total / n as f64);
    }
    best
}
