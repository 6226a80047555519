//! Tape-free inference of a [`Told`]: TD-MPC2's `encode`, `next`, `reward`, `pi` and `q`, and the
//! [`Rollout`] implementation.

use midl_core::nn::MlpWorkspace;
use midl_core::{Mat, MatMut, MatRef};
use midl_plan::Rollout;
use rand::RngCore;

use super::q::QWorkspace;
use super::update::add_policy_noise;
use super::{concat_into, Told};
use crate::simd::end_wide_vector_state;
use crate::top_k::TopK;

/// Buffers of the inference paths, sized by the first call.
#[derive(Debug)]
pub(crate) struct Infer {
    /// One workspace per network kind (see `update::Work`).
    enc_ws: MlpWorkspace<f32>,
    gate_ws: MlpWorkspace<f32>,
    dyn_ws: MlpWorkspace<f32>,
    rew_ws: MlpWorkspace<f32>,
    pi_ws: MlpWorkspace<f32>,
    q_ws: QWorkspace,
    za: Mat<f32>,
    /// The gate's probabilities: `(n, K)`.
    probs: Mat<f32>,
    /// The mixed prediction: `(n, L)`.
    acc: Mat<f32>,
    /// An action: `(n, A)`.
    a: Mat<f32>,
    q1: Vec<f32>,
    q2: Vec<f32>,
    /// The routing of sparse gating (`Told::set_plan_top_k`).
    top_k: TopK,
}

impl Default for Infer {
    fn default() -> Self {
        Self {
            enc_ws: Default::default(),
            gate_ws: Default::default(),
            dyn_ws: Default::default(),
            rew_ws: Default::default(),
            pi_ws: Default::default(),
            q_ws: Default::default(),
            za: Mat::new(),
            probs: Mat::new(),
            acc: Mat::new(),
            a: Mat::new(),
            q1: Default::default(),
            q2: Default::default(),
            top_k: TopK::default(),
        }
    }
}

impl Infer {
    /// Hands `exec` to the workspaces.
    pub(crate) fn set_exec(&mut self, exec: midl_core::Exec) {
        for ws in [
            &mut self.enc_ws,
            &mut self.gate_ws,
            &mut self.dyn_ws,
            &mut self.rew_ws,
            &mut self.pi_ws,
        ] {
            ws.set_exec(exec);
        }
        self.q_ws.exec = exec;
    }
}

impl Told {
    #[track_caller]
    fn check_za(&self, z: MatRef<'_, f32>, a: MatRef<'_, f32>) {
        assert_eq!(
            z.ncols(),
            self.cfg.latent_dim,
            "Told: z must be (n, latent_dim)"
        );
        assert_eq!(
            (a.nrows(), a.ncols()),
            (z.nrows(), self.action_dim),
            "Told: a must be (n, action_dim)"
        );
    }

    /// `π(z)`'s mean into `infer.a`.
    fn pi_mean(&mut self, z: MatRef<'_, f32>) {
        let Told {
            pi, store, infer, ..
        } = self;
        let mu = pi.forward_inference(store, z, &mut infer.pi_ws);
        infer.a.resize_with(mu.nrows(), mu.ncols(), |_, _| 0.0);
        infer.a.copy_from(mu);
        end_wide_vector_state();
    }
}

/// The latent world model's parts, each writing into the caller's buffers (no allocation once
/// warmed up); shapes are checked by `assert_eq!`.
impl Told {
    /// `z = h(s)`: `obs: (n, obs_dim)` -> `z: (n, latent_dim)`.
    #[track_caller]
    pub fn encode(&mut self, obs: MatRef<'_, f32>, mut z: MatMut<'_, f32>) {
        assert_eq!(obs.ncols(), self.obs_dim, "Told: obs must be (n, obs_dim)");
        assert_eq!(
            (z.nrows(), z.ncols()),
            (obs.nrows(), self.cfg.latent_dim),
            "Told: z must be (n, latent_dim)"
        );
        let out = self
            .encoder
            .forward_inference(&self.store, obs, &mut self.infer.enc_ws);
        z.copy_from(out);
        end_wide_vector_state();
    }

    /// The next latent, the gate-weighted mean of the members' predictions: `z: (n,
    /// latent_dim), a: (n, action_dim)` -> `out: (n, latent_dim)`. With a planning top-k
    /// ([`set_plan_top_k`](Self::set_plan_top_k)) each row's mean is over its `k` members of
    /// largest gate weight only, the weights renormalised over them (paper B.2's sparse
    /// gating).
    #[track_caller]
    pub fn next(&mut self, z: MatRef<'_, f32>, a: MatRef<'_, f32>, mut out: MatMut<'_, f32>) {
        self.check_za(z, a);
        assert_eq!(
            (out.nrows(), out.ncols()),
            (z.nrows(), self.cfg.latent_dim),
            "Told: out must be (n, latent_dim)"
        );
        let Told {
            members,
            gate,
            store,
            infer,
            plan_top_k,
            ..
        } = self;
        concat_into(z, a, &mut infer.za);
        let Some(gate) = gate else {
            let y = members[0].forward_inference(store, infer.za.as_ref(), &mut infer.dyn_ws);
            out.copy_from(y);
            end_wide_vector_state();
            return;
        };
        let logits = gate.forward_inference(store, infer.za.as_ref(), &mut infer.gate_ws);
        let (n, k) = (logits.nrows(), logits.ncols());
        let l = out.ncols();
        if let Some(top) = *plan_top_k {
            infer.top_k.route(logits, top);
            end_wide_vector_state();
            if infer.top_k.grows(n) {
                // Routing moves rows between members from call to call; one pass over every
                // row sizes the shared member workspace for any share of them, so that no
                // later step grows it (a plan call allocates nothing).
                members[0].forward_inference(store, infer.za.as_ref(), &mut infer.dyn_ws);
            }
            infer.acc.resize_with(n, l, |_, _| 0.0);
            infer.acc.fill(0.0);
            // z' = Σ_{k∈S} w_k d_k(z, a) over each row's top set S (`crate::top_k`), each
            // member on its own rows.
            for (m, member) in members.iter().enumerate() {
                if infer.top_k.rows(m).is_empty() {
                    continue;
                }
                let x = infer.top_k.gather(m, infer.za.as_ref());
                let y = member.forward_inference(store, x, &mut infer.dyn_ws);
                end_wide_vector_state();
                infer.top_k.add_weighted(m, y, infer.acc.as_mut());
            }
            out.copy_from(infer.acc.as_ref());
            return;
        }
        // z' = Σ_k q_ψ(k|z, a) d_k(z, a), the mean of the gated mixture (Eq. 6).
        infer.probs.resize_with(n, k, |_, _| 0.0);
        infer.probs.copy_from(logits);
        end_wide_vector_state();
        for r in 0..n {
            let max = (0..k).fold(f32::NEG_INFINITY, |m, j| m.max(infer.probs[(r, j)]));
            let mut s = 0.0;
            for j in 0..k {
                let e = (infer.probs[(r, j)] - max).exp();
                infer.probs[(r, j)] = e;
                s += e;
            }
            for j in 0..k {
                infer.probs[(r, j)] /= s;
            }
        }
        infer.acc.resize_with(n, l, |_, _| 0.0);
        infer.acc.fill(0.0);
        for (m, member) in members.iter().enumerate() {
            let y = member.forward_inference(store, infer.za.as_ref(), &mut infer.dyn_ws);
            end_wide_vector_state();
            for d in 0..l {
                let (acc, p, yc) = (
                    infer.acc.col_as_slice_mut(d),
                    infer.probs.col_as_slice(m),
                    y.col(d),
                );
                for r in 0..n {
                    acc[r] += p[r] * yc[r];
                }
            }
        }
        out.copy_from(infer.acc.as_ref());
    }

    /// Sets how many members a planning step runs per row: `None` (the default) the dense
    /// mixture over all of them; `Some(k)` only each row's `k` members of largest gate
    /// weight, their weights renormalised over those `k` (paper B.2; the [module
    /// docs](crate::told), "Planning"). With one member there is no gate, and `Some(1)` is the
    /// dense step.
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] naming `finetune.plan_top_k` for a `k` outside
    /// `1..=num_members`; the setting is then unchanged.
    pub fn set_plan_top_k(&mut self, top_k: Option<usize>) -> crate::Result<()> {
        crate::top_k::validate(top_k, self.members.len())?;
        self.plan_top_k = top_k;
        Ok(())
    }

    /// How many members a planning step runs per row (`None`: all of them, the dense
    /// mixture); see [`set_plan_top_k`](Self::set_plan_top_k).
    pub fn plan_top_k(&self) -> Option<usize> {
        self.plan_top_k
    }

    /// The predicted reward `R(z, a)`: `out: n`.
    #[track_caller]
    pub fn reward(&mut self, z: MatRef<'_, f32>, a: MatRef<'_, f32>, out: &mut [f32]) {
        self.check_za(z, a);
        assert_eq!(out.len(), z.nrows(), "Told: out must hold n rewards");
        let Told {
            reward,
            store,
            infer,
            ..
        } = self;
        concat_into(z, a, &mut infer.za);
        let y = reward.forward_inference(store, infer.za.as_ref(), &mut infer.rew_ws);
        for (r, o) in out.iter_mut().enumerate() {
            *o = y[(r, 0)];
        }
        end_wide_vector_state();
    }

    /// An action of the policy, `π(z, std)`: its mean when `std = 0`, else with clipped
    /// Gaussian noise (TD-MPC's `TruncatedNormal`): `out: (n, action_dim)`.
    #[track_caller]
    pub fn pi(
        &mut self,
        z: MatRef<'_, f32>,
        std: f32,
        mut out: MatMut<'_, f32>,
        rng: &mut dyn RngCore,
    ) {
        assert_eq!(
            z.ncols(),
            self.cfg.latent_dim,
            "Told: z must be (n, latent_dim)"
        );
        assert_eq!(
            (out.nrows(), out.ncols()),
            (z.nrows(), self.action_dim),
            "Told: out must be (n, action_dim)"
        );
        self.pi_mean(z);
        if std > 0.0 {
            let clip = self.cfg.noise_clip as f32;
            add_policy_noise(&mut self.infer.a, std, clip, rng);
        }
        out.copy_from(self.infer.a.as_ref());
    }

    /// Both Q functions at `(z, a)`: `q1, q2: n`.
    #[track_caller]
    pub fn q(&mut self, z: MatRef<'_, f32>, a: MatRef<'_, f32>, q1: &mut [f32], q2: &mut [f32]) {
        self.check_za(z, a);
        let Told {
            q1: n1,
            q2: n2,
            store,
            infer,
            ..
        } = self;
        concat_into(z, a, &mut infer.za);
        n1.forward_inference(store, infer.za.as_ref(), &mut infer.q_ws, q1);
        n2.forward_inference(store, infer.za.as_ref(), &mut infer.q_ws, q2);
        end_wide_vector_state();
    }
}

/// Planning in latent space (see the [module docs](super) for how the gate mixes the
/// members): `step` is [`Told::next`] and [`Told::reward`]; `terminal_value` is
/// `min(Q1, Q2)(z, π(z))` with the policy's mean action (the trait gives it no generator, and
/// TD-MPC's `min_std = 0.05` noise changes the value by little); `prior_action` is
/// `π(z, min_std)`.
impl Rollout for Told {
    fn state_dim(&self) -> usize {
        self.cfg.latent_dim
    }

    fn action_dim(&self) -> usize {
        self.action_dim
    }

    fn step(
        &mut self,
        states: MatRef<'_, f32>,
        actions: MatRef<'_, f32>,
        next: MatMut<'_, f32>,
        rewards: &mut [f32],
    ) -> midl_plan::Result<()> {
        Told::reward(self, states, actions, rewards);
        Told::next(self, states, actions, next);
        Ok(())
    }

    fn terminal_value(
        &mut self,
        states: MatRef<'_, f32>,
        values: &mut [f32],
    ) -> midl_plan::Result<bool> {
        assert_eq!(
            values.len(),
            states.nrows(),
            "Told: values must hold n values"
        );
        self.pi_mean(states);
        let Told {
            q1,
            q2,
            store,
            infer,
            ..
        } = self;
        concat_into(states, infer.a.as_ref(), &mut infer.za);
        infer.q1.resize(states.nrows(), 0.0);
        infer.q2.resize(states.nrows(), 0.0);
        q1.forward_inference(store, infer.za.as_ref(), &mut infer.q_ws, &mut infer.q1);
        q2.forward_inference(store, infer.za.as_ref(), &mut infer.q_ws, &mut infer.q2);
        end_wide_vector_state();
        for ((v, &a), &b) in values.iter_mut().zip(&infer.q1).zip(&infer.q2) {
            *v = a.min(b);
        }
        Ok(true)
    }

    fn prior_action(
        &mut self,
        states: MatRef<'_, f32>,
        actions: MatMut<'_, f32>,
        rng: &mut dyn RngCore,
    ) -> midl_plan::Result<bool> {
        let std = self.cfg.min_std as f32;
        Told::pi(self, states, std, actions, rng);
        Ok(true)
    }
}
