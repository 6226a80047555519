//! The ensemble: |Z| dynamics members, the gating network `q_ψ(z|s,a)`, and the gated mixture
//! `q_{θ,ψ}(s'|s,a) = Σ_z q_θ(s'|s,a,z) q_ψ(z|s,a)` (paper Eq. 6, 21, 25).

use std::sync::{Mutex, PoisonError};

use midl_core::dist::{log_softmax_values, mixture_log_likelihood_values};
use midl_core::nn::{Activation, Mlp, MlpConfig, MlpWorkspace};
use midl_core::rng::Seeds;
use midl_core::{Exec, Float, Mat, MatRef, ParamId, ParamStore, Tape, Var};
use serde::{Deserialize, Serialize};

use crate::error::invalid;
use crate::member::{Member, MemberConfig, MemberWorkspace, WindInit, WindMember};
use crate::{Result, TransitionScores};

/// Settings of the gating network `q_ψ(z|s,a)`: an MLP from `[s, a]` to `|Z|` logits.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GateConfig {
    /// Hidden widths; each positive, possibly none (a linear gate). Default `[32]`: the paper
    /// gives no architecture; one hidden layer of 32 separates the toy's quadrants, and the
    /// gate's products are most of a toy update's cost (64 units cost about a quarter more per
    /// step). Use TD-MPC's `[512, 512]` on DeepMind Control.
    pub hidden: Vec<usize>,
    /// Non-linearity after each hidden layer. Default ELU, as every TD-MPC MLP.
    pub activation: Activation,
    /// A layer norm after each hidden linear layer. Default off, as TD-MPC's MLPs.
    pub layer_norm: bool,
}

impl Default for GateConfig {
    fn default() -> Self {
        Self {
            hidden: vec![32],
            activation: Activation::Elu,
            layer_norm: false,
        }
    }
}

/// Settings of an [`Ensemble`], and of TOLD's latent one (its paper preset:
/// [`EnsembleConfig::told`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnsembleConfig {
    /// `|Z|`, the number of members (one per skill); at least 1. Default 4, the paper's
    /// ensemble size (H.1: "The number of models in the ensemble is 4 by default"; Table 9 for
    /// TOLD) and the toy's four winds. On TOLD, 1 is plain TD-MPC: one dynamics `d`, no gate.
    pub num_members: usize,
    /// The fixed standard deviation `σ` of every member's Gaussian `N(s'; f_θz(s,a), σ² I)`;
    /// positive and finite. Default `1/√2`, for which `log q_θ(s'|s,a,z) = −‖f_θz(s,a) − s'‖²`
    /// up to a constant, exactly the replacement paper F.2 makes (Eq. 26, 28). It sets how
    /// sharply the posteriors of EM (Eq. 30), the gated mixture (Eq. 25) and the reward of
    /// Eq. 8 tell members apart. On TOLD it is the latent members' `σ` over the next latent.
    pub sigma: f64,
    /// The members of the state backbone. Default a residual MLP
    /// ([`crate::MlpMemberConfig::default`]); the toy uses `{ kind = "wind" }`. TOLD's latent
    /// members are TD-MPC's dynamics MLPs sized by `told.mlp_dim` and `told.activation`, so it
    /// refuses any value here but the default.
    pub member: MemberConfig,
    /// The gating network `q_ψ(z|s,a)` (on TOLD `q_ψ(z|z_t, a)` over `[z, a]`).
    pub gate: GateConfig,
}

impl Default for EnsembleConfig {
    fn default() -> Self {
        Self {
            num_members: 4,
            sigma: std::f64::consts::FRAC_1_SQRT_2,
            member: MemberConfig::default(),
            gate: GateConfig::default(),
        }
    }
}

impl EnsembleConfig {
    /// Checks every value against its documented range, for an environment with these
    /// dimensions. Keys in errors start with `ensemble.`.
    pub fn validate(&self, state_dim: usize, action_dim: usize) -> Result<()> {
        self.validate_gated()?;
        if state_dim == 0 {
            return Err(invalid(
                "ensemble (state_dim)",
                0,
                "the state needs at least one dimension",
            ));
        }
        self.member
            .validate("ensemble.member", state_dim, action_dim)
    }

    /// Checks what every gated ensemble reads, TOLD's latent one included: the number of
    /// members, `σ` and the gate. Keys in errors start with `ensemble.`.
    pub(crate) fn validate_gated(&self) -> Result<()> {
        if self.num_members == 0 {
            return Err(invalid(
                "ensemble.num_members",
                0,
                "the ensemble needs at least one member",
            ));
        }
        if !(self.sigma.is_finite() && self.sigma > 0.0) {
            return Err(invalid(
                "ensemble.sigma",
                self.sigma,
                "the standard deviation must be positive and finite",
            ));
        }
        if self.gate.hidden.contains(&0) {
            let v = format!("{:?}", self.gate.hidden);
            return Err(invalid(
                "ensemble.gate.hidden",
                v,
                "hidden widths must be positive",
            ));
        }
        Ok(())
    }
}

/// Work buffers of the tape-free passes.
#[derive(Debug)]
struct Scratch<T> {
    member_ws: MemberWorkspace<T>,
    /// One `(n, state_dim)` prediction per member.
    preds: Vec<Mat<T>>,
    /// The gate's input `[s, a]`.
    sa: Mat<T>,
    gate_ws: MlpWorkspace<T>,
    /// Member log-densities and gate log-probabilities, `(n, K)`, for `mixture_log_probs`.
    log_q: Mat<T>,
    log_g: Mat<T>,
}

impl<T: Float> Scratch<T> {
    fn new() -> Self {
        Self {
            member_ws: MemberWorkspace::new(),
            preds: Vec::new(),
            sa: Mat::new(),
            gate_ws: MlpWorkspace::new(),
            log_q: Mat::new(),
            log_g: Mat::new(),
        }
    }
}

/// `|Z|` dynamics members and the gating network `q_ψ(z|s,a)`, with their parameters in one
/// [`ParamStore`] (`members.{k}.*`, `gate.*`).
///
/// Each member `z` is a fixed-variance Gaussian `q_θ(s'|s,a,z) = N(s'; f_θz(s,a), σ² I)`; the
/// gate gives the weights of the mixture `q_{θ,ψ}(s'|s,a)` (Eq. 21), whose log-density is a
/// logsumexp (Eq. 25). The tape-free methods (`member_log_probs`, `mixture_log_probs`,
/// `disagreement`, ...) take `&self` and write into caller buffers; their own work buffers sit
/// behind a mutex, so they allocate nothing after the first batch of a size, and concurrent
/// calls take turns. Training goes through a [`crate::Matching`].
#[derive(Debug)]
pub struct Ensemble<T: Float = f32> {
    members: Vec<Box<dyn Member<T>>>,
    gate: Mlp,
    store: ParamStore<T>,
    sigma: T,
    state_dim: usize,
    action_dim: usize,
    member_params: Vec<ParamId>,
    gate_params: Vec<ParamId>,
    scratch: Mutex<Scratch<T>>,
    /// How the passes and the matching's updates run.
    exec: Exec,
}

impl<T: Float> Ensemble<T> {
    /// Builds the ensemble for states of `state_dim` and actions of `action_dim` features.
    /// Member `k` is drawn from `seeds.fork("member", k)` (wind members with
    /// [`crate::WindInit::Spread`] are then turned to evenly spaced directions), the gate from
    /// `seeds.fork("gate", 0)`.
    /// The gate's last layer starts at zero, so `q_ψ(z|s,a)` starts uniform (the prior of
    /// Eq. 20).
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] if `cfg` fails [`EnsembleConfig::validate`].
    pub fn new(
        cfg: &EnsembleConfig,
        state_dim: usize,
        action_dim: usize,
        seeds: &Seeds,
    ) -> Result<Self> {
        cfg.validate(state_dim, action_dim)?;
        let mut store = ParamStore::new();
        let mut members = Vec::with_capacity(cfg.num_members);
        for k in 0..cfg.num_members {
            let mut rng = seeds.fork("member", k as u64);
            members.push(cfg.member.build(
                &mut store,
                &format!("members.{k}"),
                state_dim,
                action_dim,
                &mut rng,
            )?);
        }
        if let MemberConfig::Wind(w) = &cfg.member {
            if w.init == WindInit::Spread {
                let vs: Vec<ParamId> = members.iter().map(|m| m.params()[0]).collect();
                WindMember::spread(&mut store, &vs, w.norm, &mut seeds.fork("member_spread", 0));
            }
        }
        let mut dims = vec![state_dim + action_dim];
        dims.extend(&cfg.gate.hidden);
        dims.push(cfg.num_members);
        let gate_cfg = MlpConfig {
            activation: cfg.gate.activation,
            layer_norm: cfg.gate.layer_norm,
            zero_last_layer: true,
            ..MlpConfig::new(&dims)
        };
        let gate = Mlp::new(&mut store, "gate", &gate_cfg, &mut seeds.fork("gate", 0));
        let member_params = members
            .iter()
            .flat_map(|m| m.params().iter().copied())
            .collect();
        let gate_params = gate.params();
        Ok(Self {
            members,
            gate,
            store,
            sigma: T::of(cfg.sigma),
            state_dim,
            action_dim,
            member_params,
            gate_params,
            scratch: Mutex::new(Scratch::new()),
            exec: Exec::SEQ,
        })
    }

    /// How the tape-free passes, and the updates of any [`crate::Matching`] and reward built
    /// on this ensemble, run from now on (one thread unless set; the values do not depend on
    /// it).
    pub fn set_exec(&mut self, exec: Exec) {
        self.exec = exec;
        let sc = self
            .scratch
            .get_mut()
            .unwrap_or_else(PoisonError::into_inner);
        sc.member_ws.set_exec(exec);
        sc.gate_ws.set_exec(exec);
    }

    /// How the passes and updates run ([`set_exec`](Self::set_exec)).
    pub fn exec(&self) -> Exec {
        self.exec
    }

    /// `|Z|`.
    pub fn num_members(&self) -> usize {
        self.members.len()
    }

    /// Width of states.
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    /// Width of actions.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// The members' fixed standard deviation `σ`.
    pub fn sigma(&self) -> T {
        self.sigma
    }

    /// The members, in skill order.
    pub fn members(&self) -> &[Box<dyn Member<T>>] {
        &self.members
    }

    /// The gating network (input `[s, a]`, output `|Z|` logits).
    pub fn gate(&self) -> &Mlp {
        &self.gate
    }

    /// Every parameter (members, then gate).
    pub fn store(&self) -> &ParamStore<T> {
        &self.store
    }

    /// Every parameter, mutably (optimisers, checkpoint loading).
    pub fn store_mut(&mut self) -> &mut ParamStore<T> {
        &mut self.store
    }

    /// The parameters of all members, in member order.
    pub fn member_params(&self) -> &[ParamId] {
        &self.member_params
    }

    /// The parameters of the gate.
    pub fn gate_params(&self) -> &[ParamId] {
        &self.gate_params
    }

    /// The members' wind vectors when every member is a 2-D [`crate::WindMember`] (the toy),
    /// in member order; `None` otherwise.
    pub fn learned_winds(&self) -> Option<Vec<[f64; 2]>> {
        self.members
            .iter()
            .map(|m| match m.wind(&self.store)?.as_slice() {
                &[x, y] => Some([x, y]),
                _ => None,
            })
            .collect()
    }

    // ------------------------------------------------------------ on the tape

    /// Member `k`'s prediction on the tape: `s: (n, state_dim), a: (n, action_dim) ->
    /// (n, state_dim)`.
    pub fn predict(&self, tape: &mut Tape<T>, k: usize, s: Var, a: Var) -> Var {
        self.members[k].predict(tape, &self.store, s, a)
    }

    /// The gate's logits on the tape: `[s, a]: (n, state_dim + action_dim) -> (n, K)`.
    pub fn gate_logits(&self, tape: &mut Tape<T>, sa: Var) -> Var {
        self.gate.forward(tape, &self.store, sa)
    }

    // ------------------------------------------------------------ tape-free

    fn lock(&self) -> std::sync::MutexGuard<'_, Scratch<T>> {
        self.scratch.lock().unwrap_or_else(PoisonError::into_inner)
    }

    #[track_caller]
    fn check_inputs(&self, s: MatRef<'_, T>, a: MatRef<'_, T>) -> usize {
        let n = s.nrows();
        assert_eq!(
            s.ncols(),
            self.state_dim,
            "Ensemble: s must be (n, state_dim)"
        );
        assert_eq!(
            (a.nrows(), a.ncols()),
            (n, self.action_dim),
            "Ensemble: a must be (n, action_dim)"
        );
        n
    }

    fn fill_predictions(&self, sc: &mut Scratch<T>, s: MatRef<'_, T>, a: MatRef<'_, T>) {
        let Scratch {
            member_ws, preds, ..
        } = sc;
        preds.resize_with(self.members.len(), Mat::new);
        for (m, p) in self.members.iter().zip(preds.iter_mut()) {
            m.predict_into(&self.store, s, a, member_ws, p);
        }
        crate::simd::end_wide_vector_state();
    }

    fn fill_gate(&self, sc: &mut Scratch<T>, s: MatRef<'_, T>, a: MatRef<'_, T>, out: &mut Mat<T>) {
        let (n, ds, da) = (s.nrows(), self.state_dim, self.action_dim);
        sc.sa.resize_with(n, ds + da, |_, _| T::ZERO);
        sc.sa.as_mut().subcols_mut(0, ds).copy_from(s);
        sc.sa.as_mut().subcols_mut(ds, da).copy_from(a);
        let logits = self
            .gate
            .forward_inference(&self.store, sc.sa.as_ref(), &mut sc.gate_ws);
        crate::simd::end_wide_vector_state();
        log_softmax_values(logits, out);
    }

    /// Each member's predicted mean of `s'`: `s: (n, state_dim), a: (n, action_dim)`;
    /// `out` holds `|Z|` matrices, each resized to `(n, state_dim)`.
    #[track_caller]
    pub fn predictions(&self, s: MatRef<'_, T>, a: MatRef<'_, T>, out: &mut [Mat<T>]) {
        self.check_inputs(s, a);
        assert_eq!(
            out.len(),
            self.members.len(),
            "Ensemble::predictions: out needs one matrix per member"
        );
        let mut sc = self.lock();
        for (m, p) in self.members.iter().zip(out.iter_mut()) {
            m.predict_into(&self.store, s, a, &mut sc.member_ws, p);
        }
    }

    /// `log q_θ(s'|s,a,z)` for every row and member, the full Gaussian log-density: `s, s_next:
    /// (n, state_dim), a: (n, action_dim)`; `out` resized to `(n, K)`.
    #[track_caller]
    pub fn member_log_probs(
        &self,
        s: MatRef<'_, T>,
        a: MatRef<'_, T>,
        s_next: MatRef<'_, T>,
        out: &mut Mat<T>,
    ) {
        self.check_inputs(s, a);
        let mut sc = self.lock();
        self.fill_predictions(&mut sc, s, a);
        crate::scores::member_log_probs(&sc.preds, s_next, self.sigma, out);
    }

    /// `log q_ψ(z|s,a)`: `out` resized to `(n, K)`, each row's exponentials summing to one.
    #[track_caller]
    pub fn gate_log_probs(&self, s: MatRef<'_, T>, a: MatRef<'_, T>, out: &mut Mat<T>) {
        self.check_inputs(s, a);
        let mut sc = self.lock();
        self.fill_gate(&mut sc, s, a, out);
    }

    /// `log q_{θ,ψ}(s'|s,a) = logsumexp_z(log q_θ(s'|s,a,z) + log q_ψ(z|s,a))` (Eq. 21, 25):
    /// `out` has n entries.
    #[track_caller]
    pub fn mixture_log_probs(
        &self,
        s: MatRef<'_, T>,
        a: MatRef<'_, T>,
        s_next: MatRef<'_, T>,
        out: &mut [T],
    ) {
        let n = self.check_inputs(s, a);
        assert_eq!(
            out.len(),
            n,
            "Ensemble::mixture_log_probs: out needs one entry per row"
        );
        let mut guard = self.lock();
        let sc = &mut *guard;
        self.fill_predictions(sc, s, a);
        let (mut log_q, mut log_g) = (
            std::mem::replace(&mut sc.log_q, Mat::new()),
            std::mem::replace(&mut sc.log_g, Mat::new()),
        );
        crate::scores::member_log_probs(&sc.preds, s_next, self.sigma, &mut log_q);
        self.fill_gate(sc, s, a, &mut log_g);
        mixture_log_likelihood_values(log_q.as_ref(), log_g.as_ref(), out);
        (sc.log_q, sc.log_g) = (log_q, log_g);
    }

    /// The members' disagreement `Dis(s,a) = 1/(|Z| − 1) Σ_z ‖μ_θ(s,a,z) − μ_θ(s,a)‖²`
    /// (Eq. 13, 19, the square restored): the unbiased variance over members of the predicted
    /// mean, summed over state dimensions. `out` has n entries; zero with one member.
    #[track_caller]
    pub fn disagreement(&self, s: MatRef<'_, T>, a: MatRef<'_, T>, out: &mut [T]) {
        let n = self.check_inputs(s, a);
        assert_eq!(
            out.len(),
            n,
            "Ensemble::disagreement: out needs one entry per row"
        );
        let mut sc = self.lock();
        self.fill_predictions(&mut sc, s, a);
        crate::scores::disagreement(&sc.preds, out);
    }

    /// Everything the intrinsic rewards read, from one pass over the members and the gate:
    /// see [`TransitionScores`]. Buffers are resized to the batch.
    #[track_caller]
    pub fn evaluate(
        &self,
        s: MatRef<'_, T>,
        a: MatRef<'_, T>,
        s_next: MatRef<'_, T>,
        scores: &mut TransitionScores<T>,
    ) {
        let n = self.check_inputs(s, a);
        assert_eq!(
            (s_next.nrows(), s_next.ncols()),
            (n, self.state_dim),
            "Ensemble: s_next must be (n, state_dim)"
        );
        let mut sc = self.lock();
        self.fill_predictions(&mut sc, s, a);
        self.fill_gate(&mut sc, s, a, &mut scores.gate_log_probs);
        scores.fill(&sc.preds, s_next, self.sigma);
    }
}

#[cfg(test)]
mod tests {
    use midl_core::rng::Seeds;

    use super::*;
    use crate::testing::{fill_quadrant_batch, set_winds, wind_ensemble};
    use crate::{Batch, MlpMemberConfig, WindMemberConfig};

    #[test]
    fn the_disagreement_matches_a_hand_computation() {
        // Three members blow (0.2, 0.2), one (-0.2, 0.2): in x the predictions differ by the
        // winds 0.2, 0.2, 0.2, -0.2, with mean 0.1 and squared deviations 0.01 · 3 + 0.09 =
        // 0.12, so the unbiased variance is 0.12 / 3 = 0.04; in y they agree. Dis = 0.04.
        let mut ens = wind_ensemble::<f64>(0, 0.5);
        set_winds(&mut ens, &[[0.2, 0.2], [0.2, 0.2], [0.2, 0.2], [-0.2, 0.2]]);
        let s = Mat::from_fn(5, 2, |i, j| i as f64 * 0.3 - j as f64);
        let a = Mat::from_fn(5, 2, |i, j| (i + j) as f64 * 0.05);
        let mut dis = vec![0.0; 5];
        ens.disagreement(s.as_ref(), a.as_ref(), &mut dis);
        for d in dis {
            assert!((d - 0.04).abs() < 1e-12, "{d}");
        }
    }

    #[test]
    fn the_mixture_is_the_logsumexp_of_members_and_gate_and_evaluate_agrees() {
        let cfg = EnsembleConfig {
            member: MemberConfig::Mlp(MlpMemberConfig {
                hidden: vec![16],
                ..MlpMemberConfig::default()
            }),
            gate: GateConfig {
                hidden: vec![8],
                ..GateConfig::default()
            },
            num_members: 3,
            sigma: 0.3,
        };
        let mut ens = Ensemble::<f64>::new(&cfg, 3, 2, &Seeds::new(1)).unwrap();
        // Give the gate non-uniform weights so that the mixture is not the plain average.
        let last = *ens.gate_params().last().unwrap();
        let b = ens.store_mut().value_mut(last);
        (b[(0, 0)], b[(0, 1)], b[(0, 2)]) = (0.5, -1.0, 0.2);
        let s = Mat::from_fn(6, 3, |i, j| ((i * 3 + j) as f64 * 0.7).sin());
        let a = Mat::from_fn(6, 2, |i, j| ((i + 2 * j) as f64).cos() * 0.3);
        let s_next = Mat::from_fn(6, 3, |i, j| s[(i, j)] + 0.1 * ((i + j) as f64).sin());
        let (mut lq, mut lg, mut mix) = (Mat::new(), Mat::new(), vec![0.0; 6]);
        ens.member_log_probs(s.as_ref(), a.as_ref(), s_next.as_ref(), &mut lq);
        ens.gate_log_probs(s.as_ref(), a.as_ref(), &mut lg);
        ens.mixture_log_probs(s.as_ref(), a.as_ref(), s_next.as_ref(), &mut mix);
        let mut preds = vec![Mat::new(), Mat::new(), Mat::new()];
        ens.predictions(s.as_ref(), a.as_ref(), &mut preds);
        for i in 0..6 {
            let by_hand: f64 = (0..3)
                .map(|k| (lq[(i, k)] + lg[(i, k)]).exp())
                .sum::<f64>()
                .ln();
            assert!((mix[i] - by_hand).abs() < 1e-12);
            assert!(((0..3).map(|k| lg[(i, k)].exp()).sum::<f64>() - 1.0).abs() < 1e-12);
            for k in 0..3 {
                let sq: f64 = (0..3)
                    .map(|j| (preds[k][(i, j)] - s_next[(i, j)]).powi(2))
                    .sum();
                let gauss = -sq / (2.0 * 0.09)
                    - 3.0 * (0.3f64.ln() + 0.5 * (2.0 * std::f64::consts::PI).ln());
                assert!((lq[(i, k)] - gauss).abs() < 1e-12);
            }
        }
        let mut eval = TransitionScores::new();
        ens.evaluate(s.as_ref(), a.as_ref(), s_next.as_ref(), &mut eval);
        assert_eq!(eval.member_log_probs, lq);
        assert_eq!(eval.gate_log_probs, lg);
        assert_eq!(eval.mixture_log_probs, mix);
        assert!(ens.learned_winds().is_none());
    }

    #[test]
    fn the_gate_starts_uniform_and_parameters_are_named_by_member() {
        let ens = wind_ensemble::<f32>(3, 0.7);
        let mut batch = Batch::zeros(10, 2, 2);
        fill_quadrant_batch(&mut batch, false, &mut Seeds::new(0).fork("d", 0));
        let mut lg = Mat::new();
        ens.gate_log_probs(batch.s.as_ref(), batch.a.as_ref(), &mut lg);
        assert!((0..10).all(|i| (0..4).all(|k| (lg[(i, k)] + 4f32.ln()).abs() < 1e-6)));
        let names: Vec<_> = ens
            .store()
            .ids()
            .map(|id| ens.store().name(id).to_string())
            .collect();
        assert_eq!(
            &names[..5],
            [
                "members.0.v",
                "members.1.v",
                "members.2.v",
                "members.3.v",
                "gate.0.weight"
            ]
        );
        let winds = ens.learned_winds().unwrap();
        assert!(winds
            .iter()
            .all(|w| ((w[0] * w[0] + w[1] * w[1]).sqrt() - 0.2 * 2f64.sqrt()).abs() < 1e-6));
    }

    #[test]
    fn config_values_out_of_range_are_errors_that_name_the_key() {
        let bad = |cfg: EnsembleConfig| {
            Ensemble::<f32>::new(&cfg, 2, 2, &Seeds::new(0))
                .unwrap_err()
                .to_string()
        };
        let msg = bad(EnsembleConfig {
            sigma: 0.0,
            ..EnsembleConfig::default()
        });
        assert!(
            msg.starts_with("invalid config value `ensemble.sigma` = 0"),
            "{msg}"
        );
        let msg = bad(EnsembleConfig {
            num_members: 0,
            ..EnsembleConfig::default()
        });
        assert!(
            msg.starts_with("invalid config value `ensemble.num_members` = 0"),
            "{msg}"
        );
        let wind = MemberConfig::Wind(WindMemberConfig {
            norm: -1.0,
            ..WindMemberConfig::default()
        });
        let msg = bad(EnsembleConfig {
            member: wind,
            ..EnsembleConfig::default()
        });
        assert!(
            msg.starts_with("invalid config value `ensemble.member.norm` = -1"),
            "{msg}"
        );
    }

    #[test]
    fn configs_read_from_toml_with_defaults_and_reject_unknown_keys() {
        let cfg: EnsembleConfig =
            toml::from_str("member = { kind = \"wind\" }\n[gate]\nhidden = [32]\n").unwrap();
        assert_eq!(cfg.member, MemberConfig::Wind(WindMemberConfig::default()));
        assert_eq!(cfg.gate.hidden, [32]);
        assert_eq!(cfg.num_members, 4);
        let back: EnsembleConfig = toml::from_str(&toml::to_string(&cfg).unwrap()).unwrap();
        assert_eq!(back, cfg);
        let err = toml::from_str::<EnsembleConfig>("sigmaa = 0.5\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("unknown field `sigmaa`"), "{err}");
        let err = toml::from_str::<EnsembleConfig>("member = { kind = \"wind\", nrom = 0.3 }\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("unknown field `nrom`"), "{err}");
        let err = toml::from_str::<EnsembleConfig>("member = { kind = \"lstm\" }\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("unknown variant `lstm`"), "{err}");
    }
}
