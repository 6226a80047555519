//! Split-and-merge re-seeding of [`Em`](super::Em)'s members: an addition to paper G.1, which
//! has none.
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
//! 3. Each copy moves a small step toward its own cluster: a gradient step on its cluster's
//!    weighted squared error, sized so that a member predicting a constant offset (a wind) moves
//!    the fraction [`EmConfig::reseed_push`](super::EmConfig::reseed_push) of the way to the
//!    centre. A wind member's step is tangent to its sphere, so it keeps its fixed norm.
//! 4. The Adam moments of both copies' parameters and of their gate units are reset.
//!
//! EM then separates the copies. Nothing here is random: the step comes from the batch, so a
//! run stays reproducible and a checkpoint needs no extra state.
//!
//! A known weakness: a member whose region is missing from the batch has a merge loss of about
//! zero, like a duplicate, and a member that is only passing between two winds shows a split
//! gain; a check that sees both merges a good member away (on the toy: 2 of 300 runs, late in the
//! run, with too few updates left to recover).

use midl_core::{Float, Mat};

use super::Trainer;
use crate::{Batch, Ensemble, Result};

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
    /// Each member's prediction on the batch: |Z| matrices (n, d).
    preds: Vec<Mat<T>>,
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
    /// Adam moments in transit (first and second), one pair of lists per optimiser (members',
    /// gate's), so that neither list changes length.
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

    /// The best pair to re-seed on `batch`, if its net gain reaches `min_gain`. `log_post` is
    /// the E-step's `log p(z|s,a,s')` (Eq. 30), `log_q` and `log_gate` the recorded `log q_θ`
    /// and `log q_ψ`, all (n, K) under the current parameters.
    pub fn plan(
        &mut self,
        ens: &Ensemble<T>,
        batch: &Batch<T>,
        log_post: &Mat<T>,
        log_q: &Mat<T>,
        log_gate: &Mat<T>,
        min_gain: f64,
    ) -> Option<Plan> {
        let k = ens.num_members();
        if k < 2 || batch.is_empty() {
            return None;
        }
        self.preds.resize_with(k, Mat::new);
        ens.predictions(batch.s.as_ref(), batch.a.as_ref(), &mut self.preds);
        crate::simd::end_wide_vector_state();
        let sigma = ens.sigma().to_f64();
        self.gains.resize(k, 0.0);
        self.losses.resize(k, 0.0);
        for z in 0..k {
            self.gains[z] = self.two_means(z, batch, log_post, sigma);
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

    /// The split gain of member `z` (see the [module docs](self)), in nats per row; leaves the
    /// rows' clusters in `assign` and the centres in `centres`.
    fn two_means(&mut self, z: usize, batch: &Batch<T>, log_post: &Mat<T>, sigma: f64) -> f64 {
        let (n, d) = (batch.len(), batch.state_dim());
        let pred = &self.preds[z];
        let res = |i: usize, j: usize| (batch.s_next[(i, j)] - pred[(i, j)]).to_f64();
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

    /// Re-seeds `plan.merge` as a second copy of `plan.split` (see the [module docs](self)),
    /// with the rows of `batch` and the posterior `trainer.aux` the plan was made from. Records
    /// on the trainer's tape (the caller records its forward pass again afterwards).
    pub fn apply(
        &mut self,
        plan: Plan,
        ens: &mut Ensemble<T>,
        trainer: &mut Trainer<T>,
        batch: &Batch<T>,
        push: f64,
    ) -> Result<()> {
        let (k, b) = (plan.split, plan.merge);
        // Recompute k's clusters (the plan's last call clustered another member).
        let sigma = ens.sigma().to_f64();
        self.two_means(k, batch, &trainer.aux, sigma);

        // The members: b := k.
        let count = ens.members()[k].params().len();
        assert_eq!(
            count,
            ens.members()[b].params().len(),
            "re-seeding: members of one ensemble have the same layout"
        );
        for j in 0..count {
            let (pk, pb) = (ens.members()[k].params()[j], ens.members()[b].params()[j]);
            for c in 0..ens.store().value(pk).ncols() {
                self.column.clear();
                self.column
                    .extend_from_slice(ens.store().value(pk).col_as_slice(c));
                let dst = ens.store_mut().value_mut(pb);
                dst.col_as_slice_mut(c).copy_from_slice(&self.column);
            }
        }

        // The gate: b's output unit := k's, both biases lowered by ln 2.
        let last = *ens
            .gate()
            .linears()
            .last()
            .expect("the gate has an output layer");
        let ln2 = T::of(std::f64::consts::LN_2);
        let w = ens.store_mut().value_mut(last.weight);
        for j in 0..w.ncols() {
            w[(b, j)] = w[(k, j)];
        }
        let bias = ens.store_mut().value_mut(last.bias);
        bias[(0, k)] -= ln2;
        bias[(0, b)] = bias[(0, k)];

        // The push: b toward cluster 0, k toward cluster 1, one scaled gradient step each.
        let n = batch.len();
        let inv_n = 1.0 / n as f64;
        let f = trainer.forward(ens, batch)?;
        trainer
            .weights
            .resize_with(n, ens.num_members(), |_, _| T::ZERO);
        trainer.weights.fill(T::ZERO);
        let mut drop = [0.0f64; 2];
        for i in 0..n {
            let side = usize::from(self.assign[i]);
            let p = trainer.aux[(i, k)].to_f64().exp() * inv_n;
            trainer.weights[(i, [b, k][side])] = T::of(p);
            let (c, pred) = (&self.centres[side], &self.preds[k]);
            let (mut before, mut after) = (0.0, 0.0);
            for (j, cj) in c.iter().enumerate() {
                let r = (batch.s_next[(i, j)] - pred[(i, j)]).to_f64();
                before += r * r;
                after += (r - cj).powi(2);
            }
            drop[side] += p * (before - after);
        }
        let loss = trainer.weighted_member_loss(&f);
        trainer.tape.backward(loss);
        crate::simd::end_wide_vector_state();
        let store = ens.store_mut();
        store.zero_grads();
        trainer.tape.accumulate_grads(store);
        for (side, member) in [(0, b), (1, k)] {
            let params = ens.members()[member].params();
            let store = ens.store();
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
            if !(g2 > 0.0 && drop[side] > 0.0) {
                continue;
            }
            // For a constant offset Δ with L(Δ) = Σ w ‖r − Δ‖², this step gives Δ = push · c.
            let eta = T::of(2.0 * push * drop[side] / g2);
            for j in 0..params.len() {
                let id = ens.members()[member].params()[j];
                let (value, grad) = ens.store_mut().value_and_grad_mut(id);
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
        ens.store_mut().zero_grads();

        // Fresh Adam moments for the copies and their gate units.
        let [member_opt, gate_opt] = trainer.optimisers_mut();
        self.reset_moments(0, member_opt, |id, m| {
            let mine = |z: usize| ens.members()[z].params().contains(&id);
            if mine(k) || mine(b) {
                m.fill(T::ZERO);
            }
        });
        self.reset_moments(1, gate_opt, |id, m| {
            if id == last.weight {
                for j in 0..m.ncols() {
                    (m[(k, j)], m[(b, j)]) = (T::ZERO, T::ZERO);
                }
            } else if id == last.bias {
                (m[(0, k)], m[(0, b)]) = (T::ZERO, T::ZERO);
            }
        });
        Ok(())
    }

    /// Applies `edit` to both moments of every parameter of `opt`, through the buffers
    /// `moments[slot]`.
    fn reset_moments(
        &mut self,
        slot: usize,
        opt: &mut midl_core::optim::Adam<T>,
        mut edit: impl FnMut(midl_core::ParamId, &mut Mat<T>),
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
        for (k, &id) in opt.params().iter().enumerate() {
            edit(id, &mut bm[k]);
            edit(id, &mut bv[k]);
        }
        opt.set_state(step, bm, bv);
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
