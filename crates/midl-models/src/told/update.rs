//! One TD-MPC update (reference §1.2) of a [`Told`], with the gated latent ensemble's matching.

use midl_core::dist::clipped_normal_noise;
use midl_core::nn::{Mlp, MlpWorkspace};
use midl_core::optim::{clip_grad_norm_of, Adam};
use midl_core::{Mat, ParamId, ParamStore, Tape, Var};
use rand::RngCore;

use super::q::QWorkspace;
use super::{concat_into, SequenceBatch, Told, ToldLosses};
use crate::matching::{self, flush_tiny, Assignment, MatchInput, Matching, Reseed};
use crate::simd::end_wide_vector_state;
use crate::{EnsembleConfig, Error, MatchingSettings, Result};

/// Each per-sequence sum of loss terms is clamped at this before weighting (TD-MPC's
/// `clamp(max=1e4)`).
const LOSS_CLAMP: f32 = 1e4;
/// Sampled actions are clamped into `[−1 + ε, 1 − ε]` (TD-MPC's `TruncatedNormal`).
pub(crate) const ACTION_EPS: f32 = 1e-6;

/// The buffers of an update, sized by the first batch and reused.
#[derive(Debug)]
pub(crate) struct Work {
    tape: Tape<f32>,
    pi_tape: Tape<f32>,
    /// One workspace per network kind: a workspace that serves shapes of different widths and
    /// batches in turn would grow at every call.
    enc_ws: MlpWorkspace<f32>,
    pi_ws: MlpWorkspace<f32>,
    mlp_ws: MlpWorkspace<f32>,
    q_ws: QWorkspace,
    /// `h⁻(s_0 .. s_H)`: `((H + 1)·B, L)`.
    z_tgt: Mat<f32>,
    /// `h(s_1 .. s_H)`: `(H·B, L)`.
    z_next: Mat<f32>,
    /// `π(h(s_{t+1}), min_std)`: `(H·B, A)`.
    a_next: Mat<f32>,
    /// `[z, a]` of an inference pass: `(H·B, L + A)`; holds the gate's input during the step.
    za: Mat<f32>,
    q1: Vec<f32>,
    q2: Vec<f32>,
    /// The TD targets `y`: `(H·B, 1)`.
    td: Mat<f32>,
    /// The rewards as a column: `(H·B, 1)`.
    rew: Mat<f32>,
    /// Replay weights: `(B, 1)`.
    weights: Mat<f32>,
    /// Each member's prediction on the real latent transitions: `K × (H·B, L)`.
    preds: Vec<Mat<f32>>,
    /// `‖d_k(h⁻(s_t), a_t) − h⁻(s_{t+1})‖²`: `(H·B, K)`.
    err: Mat<f32>,
    /// The skill of each row `t·B + i`: `H·B`.
    skills: Vec<usize>,
    /// The matching's decision on the `H·B` rows.
    assignment: Assignment<f32>,
    /// The rollout weights `w_{t,i,k}`: `(H·B, K)`.
    mix: Mat<f32>,
    /// The gate loss's row weights, when they differ: `(H·B, 1)`.
    gate_buf: Mat<f32>,
    /// `log q_θ` up to a constant, for the re-seeding: `(H·B, K)`.
    log_q: Mat<f32>,
    reseed: Reseed<f32>,
    /// The rows member `k` rolls out (when not all of them).
    groups: Vec<Vec<usize>>,
    /// Whether member `k` rolls out every row.
    full: Vec<bool>,
    /// A weighted selection `(B, n_k)` that scatters a member's rows back.
    sel: Mat<f32>,
    /// One column of `mix`: `(B, 1)`.
    wcol: Mat<f32>,
    /// The detached latents `z_0 .. z_H` of the rollout: `((H + 1)·B, L)`.
    zs: Mat<f32>,
    pi_noise: Mat<f32>,
    /// `clamp(a) − a`, the straight-through shift: `((H + 1)·B, A)`.
    shift: Mat<f32>,
    /// `ρ^t / B` for each row of `zs`.
    rho_w: Mat<f32>,
    /// The last update's priorities, `B`.
    pub priorities: Vec<f32>,
}

impl Default for Work {
    fn default() -> Self {
        Self {
            tape: Default::default(),
            pi_tape: Default::default(),
            enc_ws: Default::default(),
            pi_ws: Default::default(),
            mlp_ws: Default::default(),
            q_ws: Default::default(),
            z_tgt: Mat::new(),
            z_next: Mat::new(),
            a_next: Mat::new(),
            za: Mat::new(),
            q1: Default::default(),
            q2: Default::default(),
            td: Mat::new(),
            rew: Mat::new(),
            weights: Mat::new(),
            preds: Default::default(),
            err: Mat::new(),
            skills: Vec::new(),
            assignment: Assignment::new(),
            mix: Mat::new(),
            gate_buf: Mat::new(),
            log_q: Mat::new(),
            reseed: Reseed::new(),
            groups: Default::default(),
            full: Default::default(),
            sel: Mat::new(),
            wcol: Mat::new(),
            zs: Mat::new(),
            pi_noise: Mat::new(),
            shift: Mat::new(),
            rho_w: Mat::new(),
            priorities: Default::default(),
        }
    }
}

impl Work {
    /// Hands `exec` to the tapes and workspaces.
    pub(crate) fn set_exec(&mut self, exec: midl_core::Exec) {
        self.tape.set_exec(exec);
        self.pi_tape.set_exec(exec);
        self.enc_ws.set_exec(exec);
        self.pi_ws.set_exec(exec);
        self.mlp_ws.set_exec(exec);
        self.q_ws.exec = exec;
    }
}

/// The scalar settings of an update, in `f32`.
#[derive(Clone, Copy, Debug)]
struct Scalars {
    discount: f32,
    rho: f32,
    sigma: f64,
    consistency_coef: f32,
    reward_coef: f32,
    value_coef: f32,
    gate_coef: f32,
    gate_logit_penalty: f64,
    grad_clip: f64,
    min_std: f32,
    noise_clip: f32,
}

impl Scalars {
    fn of(c: &super::ToldConfig, e: &EnsembleConfig, m: &MatchingSettings) -> Self {
        Self {
            discount: c.discount as f32,
            rho: c.rho as f32,
            sigma: e.sigma,
            consistency_coef: c.consistency_coef as f32,
            reward_coef: c.reward_coef as f32,
            value_coef: c.value_coef as f32,
            gate_coef: c.gate_coef as f32,
            gate_logit_penalty: m.optim.gate_logit_penalty,
            grad_clip: c.grad_clip,
            min_std: c.min_std as f32,
            noise_clip: c.noise_clip as f32,
        }
    }
}

/// `acc + x`, or `x` when there is no `acc` yet.
fn accumulate(tape: &mut Tape<f32>, acc: Option<Var>, x: Var) -> Var {
    match acc {
        Some(a) => tape.add(a, x),
        None => x,
    }
}

/// The sum of a node's values, in `f64`.
fn total(m: &Mat<f32>) -> f64 {
    (0..m.ncols())
        .map(|j| m.col_as_slice(j).iter().map(|&x| x as f64).sum::<f64>())
        .sum()
}

impl Work {
    /// See [`Told::rollout_weights`].
    pub fn rollout_weights(&self) -> midl_core::MatRef<'_, f32> {
        self.mix.as_ref()
    }
}

/// Each member's prediction on the gate's input `w.za` (`(h⁻(s_t), a_t)`, `H·B` rows) into
/// `w.preds`, and its squared error against `h⁻(s_{t+1})` into `w.err: (H·B, K)`.
fn member_errors(members: &[Mlp], store: &ParamStore<f32>, w: &mut Work, b: usize, hb: usize) {
    let k = members.len();
    w.preds.resize_with(k, Mat::new);
    w.err.resize_with(hb, k, |_, _| 0.0);
    for (m, member) in members.iter().enumerate() {
        let p = member.forward_inference(store, w.za.as_ref(), &mut w.mlp_ws);
        w.preds[m].resize_with(hb, p.ncols(), |_, _| 0.0);
        w.preds[m].copy_from(p);
    }
    end_wide_vector_state();
    for m in 0..k {
        for r in 0..hb {
            w.err[(r, m)] = 0.0;
        }
        for d in 0..w.preds[m].ncols() {
            let (p, y) = (
                w.preds[m].col_as_slice(d),
                &w.z_tgt.col_as_slice(d)[b..b + hb],
            );
            let e = w.err.col_as_slice_mut(m);
            for r in 0..hb {
                let diff = p[r] - y[r];
                e[r] += diff * diff;
            }
        }
    }
}

/// The gate on `za` on the tape: its logits and `log q_ψ(k|z, a)`.
fn record_gate(
    tape: &mut Tape<f32>,
    gate: &Mlp,
    store: &ParamStore<f32>,
    za: &Mat<f32>,
) -> (Var, Var) {
    let x = tape.constant(za.as_ref());
    let logits = gate.forward(tape, store, x);
    let log_gate = tape.log_softmax(logits);
    end_wide_vector_state();
    (logits, log_gate)
}

/// The matching's assignment of the `H·B` latent rows into `w.assignment`.
fn assign(matching: &mut dyn Matching<f32>, w: &mut Work, log_gate: Var, sigma: f64) -> Result<()> {
    let input = MatchInput {
        sq_err: w.err.as_ref(),
        log_gate: w.tape.value(log_gate).as_ref(),
        skills: &w.skills,
        sigma,
    };
    matching.assign(&input, &mut w.assignment)
}

/// The mean of `log q_{θ,ψ}(z'|z,a) = logsumexp_k(log N(z'; d_k(z,a), σ² I) + log q_ψ(k|z,a))`
/// (Eq. 25) over the rows of `w.err`, for latents of `l` features.
fn mixture_log_likelihood(w: &Work, log_gate: Var, sigma: f64, l: usize) -> f64 {
    let (e, lg) = (&w.err, w.tape.value(log_gate));
    let (n, k) = (e.nrows(), e.ncols());
    let c = -0.5 / (sigma * sigma);
    let log_norm = -(l as f64) * (sigma.ln() + 0.5 * (2.0 * std::f64::consts::PI).ln());
    let mut total = 0.0;
    for r in 0..n {
        let joint = |m: usize| c * f64::from(e[(r, m)]) + f64::from(lg[(r, m)]);
        let max = (0..k).map(joint).fold(f64::NEG_INFINITY, f64::max);
        let sum: f64 = (0..k).map(|m| (joint(m) - max).exp()).sum();
        total += max + sum.ln() + log_norm;
    }
    total / n.max(1) as f64
}

/// The parameters of `mlp`, linear layers then layer norms, into `out` (cleared first).
fn mlp_param_ids(mlp: &Mlp, out: &mut Vec<ParamId>) {
    out.clear();
    for lin in mlp.linears() {
        out.extend(lin.params());
    }
    for ln in mlp.layer_norms() {
        out.extend(ln.params());
    }
}

/// EM's split-and-merge re-seeding of the latent members as `plan` says (see
/// `crate::matching::reseed`): `plan.merge` becomes a copy of `plan.split`, the gate's unit is
/// split, each copy's output bias moves by `push` times its cluster's centre of the latent
/// residuals, and the copies' moments in the model Adam are reset.
#[allow(clippy::too_many_arguments)]
fn reseed(
    plan: crate::matching::reseed::Plan,
    members: &[Mlp],
    gate: &Mlp,
    store: &mut ParamStore<f32>,
    opt: &mut Adam<f32>,
    w: &mut Work,
    b: usize,
    hb: usize,
    sigma: f64,
    push: f64,
) {
    let (k, m) = (plan.split, plan.merge);
    w.reseed.cluster(
        k,
        w.preds[k].as_ref(),
        w.z_tgt.as_ref().subrows(b, hb),
        &w.assignment.log_posterior,
        sigma,
    );
    for (ids, z) in w.reseed.ids.iter_mut().zip([k, m]) {
        mlp_param_ids(&members[z], ids);
    }
    w.reseed.copy_member(store);
    let last = *gate.linears().last().expect("the gate has an output layer");
    crate::matching::reseed::split_gate_unit(store, &last, k, m);
    for (side, z) in [(0, m), (1, k)] {
        let bias = members[z]
            .linears()
            .last()
            .expect("a member has an output layer")
            .bias;
        let c = w.reseed.centre(side);
        let v = store.value_mut(bias);
        for (j, cj) in c.iter().enumerate() {
            v[(0, j)] += (push * cj) as f32;
        }
    }
    w.reseed.reset_moments(0, opt, &last, k, m);
}

impl Told {
    /// One TD-MPC update on `batch`, in the order of reference §1.2, drawing the policy noise
    /// from `rng`:
    ///
    /// 1. Targets, without gradient: `z⁺_{t+1} = h⁻(s_{t+1})` (target encoder) and
    ///    `y_t = r_t + γ · min(Q1⁻, Q2⁻)(h(s_{t+1}), π(h(s_{t+1}), min_std))` (online encoder
    ///    and policy, target Qs).
    /// 2. With `K > 1`, the matching on the `H·B` real latent transitions (and, at its
    ///    interval, EM's re-seeding), before anything is recorded for the step.
    ///    The model step: `z_0 = h(s_0)`, then for `t < H`: `Q1, Q2, R` at `(z_t, a_t)` and
    ///    `z_{t+1}` from the dynamics (gated as the [module docs](super) say), kept
    ///    differentiable. Per sequence, `L = c_cons·clamp(Σ_t ρ^t cons_t) + c_rew·clamp(Σ_t ρ^t
    ///    (R − r_t)²) + c_val·clamp(Σ_t ρ^t [(Q1 − y_t)² + (Q2 − y_t)²])`, clamps at `1e4`;
    ///    the loss `mean_i(L_i · w_i) / H` (TD-MPC's `1/H` gradient hook), plus the gate's loss
    ///    times `gate_coef` when `K > 1`; one backward pass, the global norm clipped to
    ///    `grad_clip`, one Adam step over every parameter but the policy's.
    /// 3. The priorities `Σ_t ρ^t (|Q1 − y_t| + |Q2 − y_t|)` ([`Told::priorities`]).
    /// 4. The policy step on the detached `z_0 .. z_H`: `Σ_{t=0..H} ρ^t · (−mean min(Q1, Q2)(z_t,
    ///    π(z_t, min_std)))` with the Qs frozen, clipped to `grad_clip`, its own Adam.
    /// 5. The EMA `θ⁻ ← (1 − τ)θ⁻ + τθ` when [`Told::updates`] is a multiple of
    ///    `target_update_every`.
    ///
    /// Allocates nothing once it has run on a batch of this size (and, where a member rolls out
    /// only some sequences, as with `skill` matching, as many of them as before).
    ///
    /// # Errors
    /// [`Error::SkillOutOfRange`] for a skill above `num_members`; [`Error::NonFinite`] when
    /// a loss or a gradient norm is not finite; [`Error::Core`] when `ot`'s transport does not
    /// converge (nothing is changed then, except by a re-seeding made before the failure).
    ///
    /// # Panics
    /// If the batch's shapes do not fit the model and `horizon` (see [`SequenceBatch`]).
    pub fn update(&mut self, batch: &SequenceBatch, rng: &mut dyn RngCore) -> Result<ToldLosses> {
        let cfg = Scalars::of(&self.cfg, &self.ensemble_cfg, &self.settings);
        let (h, k) = (self.cfg.horizon, self.members.len());
        batch.check(h, self.obs_dim, self.action_dim, k)?;
        let b = batch.batch_size();
        let (l, na) = (self.cfg.latent_dim, self.action_dim);
        let hb = h * b;
        let Told {
            encoder,
            q1,
            q2,
            members,
            gate,
            reward,
            pi,
            store,
            target,
            model_params,
            pi_params,
            model_opt,
            pi_opt,
            work: w,
            matching,
            updates,
            ..
        } = self;

        // ---------------------------------------------------------------- 1. targets
        let zt = encoder.forward_inference(target, batch.obs.as_ref(), &mut w.enc_ws);
        w.z_tgt.resize_with(zt.nrows(), l, |_, _| 0.0);
        w.z_tgt.copy_from(zt);
        let zn = encoder.forward_inference(store, batch.obs.as_ref().subrows(b, hb), &mut w.enc_ws);
        w.z_next.resize_with(hb, l, |_, _| 0.0);
        w.z_next.copy_from(zn);
        let mu = pi.forward_inference(store, w.z_next.as_ref(), &mut w.pi_ws);
        w.a_next.resize_with(hb, na, |_, _| 0.0);
        w.a_next.copy_from(mu);
        end_wide_vector_state();
        add_policy_noise(&mut w.a_next, cfg.min_std, cfg.noise_clip, &mut *rng);
        concat_into(w.z_next.as_ref(), w.a_next.as_ref(), &mut w.za);
        w.q1.resize(hb, 0.0);
        w.q2.resize(hb, 0.0);
        q1.forward_inference(target, w.za.as_ref(), &mut w.q_ws, &mut w.q1);
        q2.forward_inference(target, w.za.as_ref(), &mut w.q_ws, &mut w.q2);
        end_wide_vector_state();
        w.td.resize_with(hb, 1, |_, _| 0.0);
        w.rew.resize_with(hb, 1, |_, _| 0.0);
        for r in 0..hb {
            w.rew[(r, 0)] = batch.rewards[r];
            w.td[(r, 0)] = batch.rewards[r] + cfg.discount * w.q1[r].min(w.q2[r]);
        }
        w.weights.resize_with(b, 1, |_, _| 1.0);
        for i in 0..b {
            w.weights[(i, 0)] = batch.weights.get(i).copied().unwrap_or(1.0);
        }

        // The members on the real latent transitions (h⁻(s_t), a_t) -> h⁻(s_{t+1}), for the
        // matching and the gate; `za` keeps the gate's input.
        if k > 1 {
            concat_into(
                w.z_tgt.as_ref().subrows(0, hb),
                batch.actions.as_ref(),
                &mut w.za,
            );
            member_errors(members, store, w, b, hb);
            w.skills.clear();
            for _ in 0..h {
                w.skills.extend_from_slice(&batch.skills);
            }
        }

        // ---------------------------------------------------------------- 2. model step
        let mut losses = ToldLosses {
            log_likelihood: f64::NAN,
            ..ToldLosses::default()
        };
        let tape = &mut w.tape;
        tape.clear();
        let mut gate_loss = None;
        if let Some(gate) = gate.as_ref() {
            let (mut logits, mut log_gate) = record_gate(tape, gate, store, &w.za);
            assign(matching.as_mut(), w, log_gate, cfg.sigma)?;
            // EM's split-and-merge re-seeding, checked every `reseed_every` updates.
            if let Some(em) = matching.reseeding() {
                let (every, done) = (em.reseed_every as u64, *updates);
                if every > 0 && done > 0 && done.is_multiple_of(every) {
                    let (min_gain, push) = (em.reseed_min_gain, em.reseed_push);
                    let c = (-0.5 / (cfg.sigma * cfg.sigma)) as f32;
                    w.log_q.resize_with(hb, k, |_, _| 0.0);
                    for m in 0..k {
                        for (q, &e) in w
                            .log_q
                            .col_as_slice_mut(m)
                            .iter_mut()
                            .zip(w.err.col_as_slice(m))
                        {
                            *q = c * e;
                        }
                    }
                    let plan = w.reseed.plan(
                        &w.preds,
                        w.z_tgt.as_ref().subrows(b, hb),
                        &w.assignment.log_posterior,
                        &w.log_q,
                        w.tape.value(log_gate),
                        cfg.sigma,
                        min_gain,
                    );
                    if let Some(plan) = plan {
                        reseed(
                            plan, members, gate, store, model_opt, w, b, hb, cfg.sigma, push,
                        );
                        member_errors(members, store, w, b, hb);
                        w.tape.clear();
                        (logits, log_gate) = record_gate(&mut w.tape, gate, store, &w.za);
                        assign(matching.as_mut(), w, log_gate, cfg.sigma)?;
                        losses.reseeds = 1;
                    }
                }
            }
            losses.log_likelihood = mixture_log_likelihood(w, log_gate, cfg.sigma, l);
            // The rollout weights: the responsibilities, the gate's mixture where no member has
            // the row.
            let tape = &mut w.tape;
            let lg = tape.value(log_gate);
            w.mix.resize_with(hb, k, |_, _| 0.0);
            for r in 0..hb {
                let none = w.assignment.unassigned(r);
                for m in 0..k {
                    w.mix[(r, m)] = if none {
                        lg[(r, m)].exp()
                    } else {
                        w.assignment.responsibilities[(r, m)]
                    };
                }
            }
            flush_tiny(&mut w.mix);
            let e = tape.constant(w.err.as_ref());
            let loss = matching::gate_loss(tape, log_gate, e, &w.assignment, &mut w.gate_buf);
            let penalty = matching::logit_penalty(tape, logits, cfg.gate_logit_penalty);
            gate_loss = Some((loss, penalty));
        }
        let tape = &mut w.tape;
        // Which sequences each member rolls out: those with a weight at some step.
        w.groups.resize_with(k, Vec::new);
        w.full.resize(k, true);
        if k > 1 {
            for m in 0..k {
                w.groups[m].clear();
                for i in 0..b {
                    if (0..h).any(|t| w.mix[(t * b + i, m)] != 0.0) {
                        w.groups[m].push(i);
                    }
                }
                w.full[m] = w.groups[m].len() == b;
            }
            w.sel.resize_with(b, b, |_, _| 0.0);
        }
        w.wcol.resize_with(b, 1, |_, _| 0.0);

        let s0 = tape.constant(batch.obs.as_ref().subrows(0, b));
        let mut z = encoder.forward(tape, store, s0);
        w.zs.resize_with((h + 1) * b, l, |_, _| 0.0);
        w.zs.as_mut().subrows_mut(0, b).copy_from(tape.value(z));
        w.priorities.clear();
        w.priorities.resize(b, 0.0);
        let (mut cons, mut rew, mut val) = (None, None, None);
        for t in 0..h {
            let rho_t = cfg.rho.powi(t as i32);
            let a = tape.constant(batch.actions.as_ref().subrows(t * b, b));
            let za = tape.concat_cols(&[z, a]);
            let qv1 = q1.forward(tape, store, za, false);
            let qv2 = q2.forward(tape, store, za, false);
            let r_hat = reward.forward(tape, store, za);
            let target_c = tape.constant(w.z_tgt.as_ref().subrows((t + 1) * b, b));
            let (z_next, cons_t) = if k == 1 {
                let zn = members[0].forward(tape, store, za);
                let d = tape.sub(zn, target_c);
                let sq = tape.square(d);
                (zn, tape.row_mean(sq))
            } else {
                let (mut acc_z, mut acc_c) = (None, None);
                for (m, member) in members.iter().enumerate() {
                    let (zc, ec) = if w.full[m] {
                        for i in 0..b {
                            w.wcol[(i, 0)] = w.mix[(t * b + i, m)];
                        }
                        let wc = tape.constant(w.wcol.as_ref());
                        let f = member.forward(tape, store, za);
                        let d = tape.sub(f, target_c);
                        let sq = tape.square(d);
                        let e = tape.row_mean(sq);
                        (tape.mul(f, wc), tape.mul(e, wc))
                    } else if !w.groups[m].is_empty() {
                        let rows = &w.groups[m];
                        let g = tape.gather_rows(za, rows);
                        let f = member.forward(tape, store, g);
                        let tg = tape.gather_rows(target_c, rows);
                        let d = tape.sub(f, tg);
                        let sq = tape.square(d);
                        let e = tape.row_mean(sq);
                        w.sel.resize_with(b, rows.len(), |_, _| 0.0);
                        w.sel.fill(0.0);
                        for (j, &i) in rows.iter().enumerate() {
                            w.sel[(i, j)] = w.mix[(t * b + i, m)];
                        }
                        let s = tape.constant(w.sel.as_ref());
                        (tape.matmul(s, f), tape.matmul(s, e))
                    } else {
                        continue;
                    };
                    acc_z = Some(accumulate(tape, acc_z, zc));
                    acc_c = Some(accumulate(tape, acc_c, ec));
                }
                (
                    acc_z.expect("every row has a member"),
                    acc_c.expect("every row has a member"),
                )
            };
            let rt = tape.constant(w.rew.as_ref().subrows(t * b, b));
            let dr = tape.sub(r_hat, rt);
            let rsq = tape.square(dr);
            let yt = tape.constant(w.td.as_ref().subrows(t * b, b));
            let d1 = tape.sub(qv1, yt);
            let d2 = tape.sub(qv2, yt);
            let s1 = tape.square(d1);
            let s2 = tape.square(d2);
            let vs = tape.add(s1, s2);
            let c = tape.scale(cons_t, rho_t);
            cons = Some(accumulate(tape, cons, c));
            let c = tape.scale(rsq, rho_t);
            rew = Some(accumulate(tape, rew, c));
            let c = tape.scale(vs, rho_t);
            val = Some(accumulate(tape, val, c));
            end_wide_vector_state();
            w.zs.as_mut()
                .subrows_mut((t + 1) * b, b)
                .copy_from(tape.value(z_next));
            let (v1, v2) = (tape.value(qv1), tape.value(qv2));
            for i in 0..b {
                let y = w.td[(t * b + i, 0)];
                w.priorities[i] += rho_t * ((v1[(i, 0)] - y).abs() + (v2[(i, 0)] - y).abs());
            }
            z = z_next;
        }
        let (cons, rew, val) = (cons.unwrap(), rew.unwrap(), val.unwrap());
        losses.consistency = total(tape.value(cons)) / b as f64;
        losses.reward = total(tape.value(rew)) / b as f64;
        losses.value = total(tape.value(val)) / b as f64;
        let cc = tape.clamp(cons, f32::NEG_INFINITY, LOSS_CLAMP);
        let rc = tape.clamp(rew, f32::NEG_INFINITY, LOSS_CLAMP);
        let vc = tape.clamp(val, f32::NEG_INFINITY, LOSS_CLAMP);
        let cc = tape.scale(cc, cfg.consistency_coef);
        let rc = tape.scale(rc, cfg.reward_coef);
        let vc = tape.scale(vc, cfg.value_coef);
        let per_seq = tape.add(cc, rc);
        let per_seq = tape.add(per_seq, vc);
        let pw = tape.constant(w.weights.as_ref());
        let weighted = tape.mul(per_seq, pw);
        let s = tape.sum(weighted);
        let mut loss = tape.scale(s, 1.0 / (b * h) as f32);
        if let Some((g, penalty)) = gate_loss {
            losses.gate = tape.scalar(g) as f64;
            let gp = tape.add(g, penalty);
            let gp = tape.scale(gp, cfg.gate_coef);
            loss = tape.add(loss, gp);
        }
        losses.total = tape.scalar(loss) as f64;
        if !losses.total.is_finite() {
            return Err(Error::NonFinite {
                what: format!("the TOLD model loss ({})", losses.total),
            });
        }
        tape.backward(loss);
        end_wide_vector_state();
        tape.accumulate_grads(store);
        losses.grad_norm = match clip_grad_norm_of(store, model_params, cfg.grad_clip) {
            Ok(n) => n,
            Err(e) => {
                store.zero_grads();
                return Err(e.into());
            }
        };
        model_opt.step(store);
        store.zero_grads();

        // ---------------------------------------------------------------- 4. policy step
        let n = (h + 1) * b;
        let pt = &mut w.pi_tape;
        pt.clear();
        let zc = pt.constant(w.zs.as_ref());
        let mu = pi.forward(pt, store, zc);
        end_wide_vector_state();
        w.pi_noise.resize_with(n, na, |_, _| 0.0);
        w.shift.resize_with(n, na, |_, _| 0.0);
        for j in 0..na {
            clipped_normal_noise(
                w.pi_noise.col_as_slice_mut(j),
                cfg.min_std,
                cfg.noise_clip,
                &mut *rng,
            );
            let (m, e, s) = (
                pt.value(mu).col_as_slice(j),
                w.pi_noise.col_as_slice(j),
                w.shift.col_as_slice_mut(j),
            );
            for r in 0..n {
                let a = m[r] + e[r];
                s[r] = a.clamp(-1.0 + ACTION_EPS, 1.0 - ACTION_EPS) - a;
            }
        }
        let nz = pt.constant(w.pi_noise.as_ref());
        let a = pt.add(mu, nz);
        let sh = pt.constant(w.shift.as_ref());
        let a = pt.add(a, sh);
        let za = pt.concat_cols(&[zc, a]);
        let qv1 = q1.forward(pt, store, za, true);
        let qv2 = q2.forward(pt, store, za, true);
        let qmin = pt.min(qv1, qv2);
        w.rho_w.resize_with(n, 1, |_, _| 0.0);
        for t in 0..=h {
            let c = cfg.rho.powi(t as i32) / b as f32;
            for i in 0..b {
                w.rho_w[(t * b + i, 0)] = c;
            }
        }
        let rw = pt.constant(w.rho_w.as_ref());
        let weighted = pt.mul(qmin, rw);
        let s = pt.sum(weighted);
        let pi_loss = pt.neg(s);
        losses.pi = pt.scalar(pi_loss) as f64;
        if !losses.pi.is_finite() {
            return Err(Error::NonFinite {
                what: format!("the policy loss ({})", losses.pi),
            });
        }
        pt.backward(pi_loss);
        end_wide_vector_state();
        pt.accumulate_grads(store);
        losses.pi_grad_norm = match clip_grad_norm_of(store, pi_params, cfg.grad_clip) {
            Ok(n) => n,
            Err(e) => {
                store.zero_grads();
                return Err(e.into());
            }
        };
        pi_opt.step(store);
        for &id in pi_params.iter() {
            store.grad_mut(id).fill(0.0);
        }

        // ---------------------------------------------------------------- 5. EMA
        if updates.is_multiple_of(self.cfg.target_update_every as u64) {
            ema(target, store, self.cfg.tau);
        }
        *updates += 1;
        Ok(losses)
    }
}

/// `a ← clamp(a + clamp(ε·std, ±clip), ±(1 − 1e−6))` for every entry (TD-MPC's
/// `TruncatedNormal.sample`), with `ε` drawn column by column from `rng`.
pub(crate) fn add_policy_noise(a: &mut Mat<f32>, std: f32, clip: f32, rng: &mut dyn RngCore) {
    let n = a.nrows();
    let mut buf = [0.0f32; 256];
    for j in 0..a.ncols() {
        let col = a.col_as_slice_mut(j);
        for start in (0..n).step_by(buf.len()) {
            let len = buf.len().min(n - start);
            let e = &mut buf[..len];
            clipped_normal_noise(e, std, clip, rng);
            for (x, &e) in col[start..start + len].iter_mut().zip(e.iter()) {
                *x = (*x + e).clamp(-1.0 + ACTION_EPS, 1.0 - ACTION_EPS);
            }
        }
    }
}

/// `θ⁻ ← lerp(θ⁻, θ, τ)` for every parameter of the target store (ids shared with the online
/// store), with PyTorch's `lerp` formulas as [`midl_core::optim::polyak_update`].
fn ema(target: &mut midl_core::ParamStore<f32>, online: &midl_core::ParamStore<f32>, tau: f64) {
    let w = tau as f32;
    let ids: usize = target.len();
    for id in online.ids().take(ids) {
        let src = online.value(id);
        let dst = target.value_mut(id);
        for j in 0..src.ncols() {
            let (d, s) = (dst.col_as_slice_mut(j), src.col_as_slice(j));
            if w < 0.5 {
                d.iter_mut().zip(s).for_each(|(d, &s)| *d += w * (s - *d));
            } else {
                d.iter_mut()
                    .zip(s)
                    .for_each(|(d, &s)| *d = s - (s - *d) * (1.0 - w));
            }
        }
    }
}
