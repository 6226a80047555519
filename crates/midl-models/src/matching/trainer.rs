//! [`EnsembleTrainer`]: the state backbone's training of an [`Ensemble`] by a [`Matching`]
//! variant, one tape and two Adams.

use midl_core::optim::{Adam, AdamConfig};
use midl_core::{Float, Mat, Tape, Var};

use super::{
    flush_tiny, gate_loss, logit_penalty, Assignment, MatchInput, Matching, MatchingConfig,
    MatchingSettings, MatchingStats, OptimConfig, Reseed,
};
use crate::{Batch, Ensemble, Error, Result};

/// The nodes of one recorded forward pass.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Forward {
    /// `‖f_θz(s_i, a_i) − s'_i‖²`: (n, K), differentiable in the members.
    pub sq_err: Var,
    /// `log q_θ(s'_i|s_i,a_i,z)`, the full Gaussian log-density: (n, K).
    pub log_q: Var,
    /// The gate's logits: (n, K).
    pub logits: Var,
    /// `log q_ψ(z|s_i,a_i)`: (n, K).
    pub log_gate: Var,
}

/// One gradient step of an ensemble's members and gate per batch, as its [`Matching`] variant
/// decides (see the [module docs](super)): the members minimise `Σ_i ρ_i Σ_k r_ik ‖f_θk(s_i,a_i)
/// − s'_i‖²`, the gate its objective plus the logit penalty, each with its own Adam
/// ([`OptimConfig`]). EM's split-and-merge re-seeding runs here when the variant asks for it.
/// Keeps its tape and buffers, so that an update allocates nothing after the first batch of a
/// size.
#[derive(Debug)]
pub struct EnsembleTrainer<T: Float = f32> {
    matching: Box<dyn Matching<T>>,
    assignment: Assignment<T>,
    reseed: Reseed<T>,
    pub(crate) tape: Tape<T>,
    member_opt: Adam<T>,
    gate_opt: Adam<T>,
    vars: Vec<Var>,
    /// `ρ_i r_ik`, the members' loss weights: (n, K). The re-seeding's push reuses it.
    pub(crate) weights: Mat<T>,
    /// The gate loss's row weights, when they differ: (n, 1).
    gate_buf: Mat<T>,
    /// n values: per-row mixture log-likelihoods.
    rows: Vec<T>,
    logit_penalty: f64,
}

impl<T: Float> EnsembleTrainer<T> {
    /// The variant `matching` with `settings`, and Adams for `ensemble`'s members and gate.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] if `settings` fails [`MatchingSettings::validate`].
    pub fn new(
        matching: MatchingConfig,
        settings: &MatchingSettings,
        ensemble: &Ensemble<T>,
    ) -> Result<Self> {
        let m = matching.build(settings)?;
        Ok(Self::with_matching(m, &settings.optim, ensemble))
    }

    /// Any variant, e.g. one written outside this crate, with Adams as `optim` says.
    pub fn with_matching(
        matching: Box<dyn Matching<T>>,
        optim: &OptimConfig,
        ensemble: &Ensemble<T>,
    ) -> Self {
        let store = ensemble.store();
        Self {
            matching,
            assignment: Assignment::new(),
            reseed: Reseed::new(),
            tape: Tape::new(),
            member_opt: Adam::for_params(
                store,
                ensemble.member_params().iter().copied(),
                adam(optim.member_lr),
            ),
            gate_opt: Adam::for_params(
                store,
                ensemble.gate_params().iter().copied(),
                adam(optim.gate_lr),
            ),
            vars: Vec::new(),
            weights: Mat::new(),
            gate_buf: Mat::new(),
            rows: Vec::new(),
            logit_penalty: optim.gate_logit_penalty,
        }
    }

    /// The config name of the variant.
    pub fn name(&self) -> &'static str {
        self.matching.name()
    }

    /// The variant.
    pub fn matching(&self) -> &dyn Matching<T> {
        self.matching.as_ref()
    }

    /// What the variant decided in the last update (after any re-seeding).
    pub fn assignment(&self) -> &Assignment<T> {
        &self.assignment
    }

    /// The two Adam optimisers, members' then gate's, for checkpoints: their moments export
    /// with [`Adam::export_state`] against [`Ensemble::store`], their step counts with
    /// [`Adam::step_count`]. Nothing else of the trainer outlives an update.
    pub fn optimisers(&self) -> [&Adam<T>; 2] {
        [&self.member_opt, &self.gate_opt]
    }

    /// The two Adam optimisers, members' then gate's, mutably, to restore a checkpoint with
    /// [`Adam::import_state`].
    pub fn optimisers_mut(&mut self) -> [&mut Adam<T>; 2] {
        [&mut self.member_opt, &mut self.gate_opt]
    }

    /// One gradient step of the members and the gate of `ensemble` on `batch`.
    ///
    /// # Errors
    /// [`Error::SkillOutOfRange`] for a bad skill label; [`Error::NonFinite`] if a loss is not
    /// finite (the parameters are then left unchanged); [`Error::Core`] if the optimal transport
    /// does not converge.
    pub fn update(
        &mut self,
        ensemble: &mut Ensemble<T>,
        batch: &Batch<T>,
    ) -> Result<MatchingStats> {
        let mut f = self.forward(ensemble, batch)?;
        let mut log_likelihood = self.log_likelihood(&f);
        self.assign(&f, ensemble, batch)?;
        let mut reseeds = 0;
        if let Some(em) = self.matching.reseeding() {
            let (every, min_gain, push) =
                (em.reseed_every as u64, em.reseed_min_gain, em.reseed_push);
            let done = self.member_opt.step_count();
            if every > 0 && done > 0 && done.is_multiple_of(every) {
                self.reseed.predict(ensemble, batch);
                let preds = std::mem::take(&mut self.reseed.preds);
                let tape = &self.tape;
                let plan = self.reseed.plan(
                    &preds,
                    batch.s_next.as_ref(),
                    &self.assignment.log_posterior,
                    tape.value(f.log_q),
                    tape.value(f.log_gate),
                    ensemble.sigma().to_f64(),
                    min_gain,
                );
                self.reseed.preds = preds;
                if let Some(plan) = plan {
                    let log_post =
                        std::mem::replace(&mut self.assignment.log_posterior, Mat::new());
                    let applied = self.reseed_state(plan, ensemble, batch, &log_post, push);
                    self.assignment.log_posterior = log_post;
                    applied?;
                    f = self.forward(ensemble, batch)?;
                    log_likelihood = self.log_likelihood(&f);
                    self.assign(&f, ensemble, batch)?;
                    reseeds = 1;
                }
            }
        }

        // The members: Σ_i ρ_i Σ_k r_ik e_ik.
        let (n, k) = (batch.len(), ensemble.num_members());
        let a = &self.assignment;
        self.weights.resize_with(n, k, |_, _| T::ZERO);
        for z in 0..k {
            let (w, r) = (
                self.weights.col_as_slice_mut(z),
                a.responsibilities.col_as_slice(z),
            );
            for i in 0..n {
                w[i] = r[i] * a.member_weights[i];
            }
        }
        let member_loss = self.weighted_member_loss(&f);
        let gate = gate_loss(
            &mut self.tape,
            f.log_gate,
            f.sq_err,
            &self.assignment,
            &mut self.gate_buf,
        );
        let (member_loss, gate_loss) = self.step(ensemble, &f, member_loss, gate)?;
        Ok(MatchingStats {
            member_loss,
            gate_loss,
            log_likelihood,
            sinkhorn: self.assignment.sinkhorn,
            reseeds,
        })
    }

    /// The variant's assignment for the pass `f` on `batch`.
    fn assign(&mut self, f: &Forward, ensemble: &Ensemble<T>, batch: &Batch<T>) -> Result<()> {
        let input = MatchInput {
            sq_err: self.tape.value(f.sq_err).as_ref(),
            log_gate: self.tape.value(f.log_gate).as_ref(),
            skills: &batch.z,
            sigma: ensemble.sigma().to_f64(),
        };
        self.matching.assign(&input, &mut self.assignment)
    }

    /// Clears the tape and records every member's squared error and log-density on every row,
    /// and the gate, for `batch` (whose shapes and skills are checked).
    pub(crate) fn forward(&mut self, ens: &Ensemble<T>, batch: &Batch<T>) -> Result<Forward> {
        batch.check(ens.state_dim(), ens.action_dim(), ens.num_members())?;
        let exec = ens.exec();
        self.member_opt.set_exec(exec);
        self.gate_opt.set_exec(exec);
        let tape = &mut self.tape;
        tape.set_exec(exec);
        tape.clear();
        let s = tape.constant(batch.s.as_ref());
        let a = tape.constant(batch.a.as_ref());
        let s_next = tape.constant(batch.s_next.as_ref());
        self.vars.clear();
        for k in 0..ens.num_members() {
            let pred = ens.predict(tape, k, s, a);
            let err = tape.sub(pred, s_next);
            let sq = tape.square(err);
            self.vars.push(tape.row_sum(sq));
        }
        let sq_err = tape.concat_cols(&self.vars);
        let sigma = ens.sigma().to_f64();
        let d = ens.state_dim() as f64;
        let scaled = tape.scale(sq_err, T::of(-0.5 / (sigma * sigma)));
        let log_norm = -d * (sigma.ln() + 0.5 * (2.0 * std::f64::consts::PI).ln());
        let log_q = tape.add_scalar(scaled, T::of(log_norm));
        let sa = tape.concat_cols(&[s, a]);
        let logits = ens.gate_logits(tape, sa);
        let log_gate = tape.log_softmax(logits);
        // The variants read these values in scalar loops (see `crate::simd`).
        crate::simd::end_wide_vector_state();
        Ok(Forward {
            sq_err,
            log_q,
            logits,
            log_gate,
        })
    }

    /// The mean of `log q_{θ,ψ}(s'|s,a)` (Eq. 25) over the recorded batch.
    fn log_likelihood(&mut self, f: &Forward) -> f64 {
        let (lq, lg) = (self.tape.value(f.log_q), self.tape.value(f.log_gate));
        self.rows.resize(lq.nrows(), T::ZERO);
        midl_core::dist::mixture_log_likelihood_values(lq.as_ref(), lg.as_ref(), &mut self.rows);
        self.rows.iter().map(|x| x.to_f64()).sum::<f64>() / self.rows.len().max(1) as f64
    }

    /// `Σ_iz weights_iz · sq_err_iz`, with `weights` as a constant, its entries below `1e-30`
    /// set to zero first (see [`Assignment::responsibilities`]).
    pub(crate) fn weighted_member_loss(&mut self, f: &Forward) -> Var {
        flush_tiny(&mut self.weights);
        let tape = &mut self.tape;
        let w = tape.constant(self.weights.as_ref());
        let weighted = tape.mul(f.sq_err, w);
        tape.sum(weighted)
    }

    /// Adds the logit penalty ([`OptimConfig::gate_logit_penalty`]) to `gate_loss`,
    /// backpropagates `member_loss + gate_loss`, steps both optimisers and zeroes the
    /// gradients; returns the two losses (the gate's without its penalty). Nothing changes if
    /// either loss is not finite.
    fn step(
        &mut self,
        ens: &mut Ensemble<T>,
        f: &Forward,
        member_loss: Var,
        gate_loss: Var,
    ) -> Result<(f64, f64)> {
        let (ml, gl) = (
            self.tape.scalar(member_loss).to_f64(),
            self.tape.scalar(gate_loss).to_f64(),
        );
        let gate_loss = if self.logit_penalty > 0.0 {
            let penalty = logit_penalty(&mut self.tape, f.logits, self.logit_penalty);
            self.tape.add(gate_loss, penalty)
        } else {
            gate_loss
        };
        let total_gate = self.tape.scalar(gate_loss).to_f64();
        if !ml.is_finite() {
            return Err(Error::NonFinite {
                what: format!("the members' matching loss ({ml})"),
            });
        }
        if !total_gate.is_finite() {
            return Err(Error::NonFinite {
                what: format!("the gate's loss ({total_gate})"),
            });
        }
        let total = self.tape.add(member_loss, gate_loss);
        self.tape.backward(total);
        crate::simd::end_wide_vector_state();
        let store = ens.store_mut();
        self.tape.accumulate_grads(store);
        self.member_opt.step(store);
        self.gate_opt.step(store);
        store.zero_grads();
        Ok((ml, gl))
    }

    /// Re-seeds as `plan` says (see the `reseed` module): member `plan.merge` becomes a copy of
    /// `plan.split`, the gate's unit is split, each copy is pushed by one gradient step toward
    /// its cluster, and the copies' Adam moments are reset. Records on the tape (the caller
    /// records its forward pass again afterwards).
    fn reseed_state(
        &mut self,
        plan: super::reseed::Plan,
        ens: &mut Ensemble<T>,
        batch: &Batch<T>,
        log_post: &Mat<T>,
        push: f64,
    ) -> Result<()> {
        let (k, b) = (plan.split, plan.merge);
        let (sigma, targets) = (ens.sigma().to_f64(), batch.s_next.as_ref());
        // k's clusters (the plan's last call clustered another member).
        let preds = std::mem::take(&mut self.reseed.preds);
        self.reseed
            .cluster(k, preds[k].as_ref(), targets, log_post, sigma);
        self.reseed.preds = preds;
        for (ids, z) in self.reseed.ids.iter_mut().zip([k, b]) {
            ids.clear();
            ids.extend_from_slice(ens.members()[z].params());
        }
        self.reseed.copy_member(ens.store_mut());
        let last = *ens
            .gate()
            .linears()
            .last()
            .expect("the gate has an output layer");
        super::reseed::split_gate_unit(ens.store_mut(), &last, k, b);

        // The push: b toward cluster 0, k toward cluster 1, one scaled gradient step each.
        let f = self.forward(ens, batch)?;
        self.weights
            .resize_with(batch.len(), ens.num_members(), |_, _| T::ZERO);
        self.weights.fill(T::ZERO);
        let drop = self.reseed.push_weights(
            k,
            b,
            self.reseed.preds[k].as_ref(),
            targets,
            log_post,
            &mut self.weights,
        );
        let loss = self.weighted_member_loss(&f);
        self.tape.backward(loss);
        crate::simd::end_wide_vector_state();
        let store = ens.store_mut();
        store.zero_grads();
        self.tape.accumulate_grads(store);
        for (side, copy) in [(0, 1), (1, 0)] {
            super::reseed::gradient_push(store, &self.reseed.ids[copy], drop[side], push);
        }
        store.zero_grads();

        // Fresh Adam moments for the copies and their gate units.
        self.reseed
            .reset_moments(0, &mut self.member_opt, &last, k, b);
        self.reseed
            .reset_moments(1, &mut self.gate_opt, &last, k, b);
        Ok(())
    }
}

/// PyTorch's Adam with learning rate `lr`.
fn adam(lr: f64) -> AdamConfig {
    AdamConfig {
        lr,
        ..AdamConfig::default()
    }
}

#[cfg(test)]
impl<T: Float> EnsembleTrainer<T> {
    /// The members' loss and the gate's loss with its penalty of an update on `batch` under the
    /// current parameters, without a step: with a fresh assignment (`reassign`, which also
    /// leaves the gradient of their sum in the store's gradients) or the last one.
    pub(crate) fn losses_for_test(
        &mut self,
        ens: &mut Ensemble<T>,
        batch: &Batch<T>,
        reassign: bool,
    ) -> (f64, f64) {
        let f = self.forward(ens, batch).unwrap();
        if reassign {
            self.assign(&f, ens, batch).unwrap();
        }
        let (n, k) = (batch.len(), ens.num_members());
        self.weights.resize_with(n, k, |_, _| T::ZERO);
        for z in 0..k {
            for i in 0..n {
                self.weights[(i, z)] =
                    self.assignment.responsibilities[(i, z)] * self.assignment.member_weights[i];
            }
        }
        let member_loss = self.weighted_member_loss(&f);
        let gate = gate_loss(
            &mut self.tape,
            f.log_gate,
            f.sq_err,
            &self.assignment,
            &mut self.gate_buf,
        );
        let penalty = logit_penalty(&mut self.tape, f.logits, self.logit_penalty);
        let gate = self.tape.add(gate, penalty);
        let out = (
            self.tape.scalar(member_loss).to_f64(),
            self.tape.scalar(gate).to_f64(),
        );
        if reassign {
            let total = self.tape.add(member_loss, gate);
            self.tape.backward(total);
            let store = ens.store_mut();
            store.zero_grads();
            self.tape.accumulate_grads(store);
        }
        out
    }

    /// Plans a re-seeding on `batch` with `min_gain` and applies it with `push`, as an update
    /// would at a check; returns the plan.
    pub(crate) fn reseed_for_test(
        &mut self,
        ens: &mut Ensemble<T>,
        batch: &Batch<T>,
        min_gain: f64,
        push: f64,
    ) -> Option<super::reseed::Plan> {
        let f = self.forward(ens, batch).unwrap();
        self.assign(&f, ens, batch).unwrap();
        self.reseed.predict(ens, batch);
        let preds = std::mem::take(&mut self.reseed.preds);
        let plan = self.reseed.plan(
            &preds,
            batch.s_next.as_ref(),
            &self.assignment.log_posterior,
            self.tape.value(f.log_q),
            self.tape.value(f.log_gate),
            ens.sigma().to_f64(),
            min_gain,
        )?;
        self.reseed.preds = preds;
        let log_post = std::mem::replace(&mut self.assignment.log_posterior, Mat::new());
        self.reseed_state(plan, ens, batch, &log_post, push)
            .unwrap();
        Some(plan)
    }
}
