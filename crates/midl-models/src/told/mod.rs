//! TD-MPC's Task-Oriented Latent Dynamics model (TOLD, reference §1) whose latent dynamics is
//! MIDL's gated ensemble: `num_members` dynamics members and the gate `q_ψ(z|z_t, a)`.
//!
//! [`Told`] holds the encoder `h`, the members `d_k`, the gate, the reward head `R`, twin Q
//! functions and the policy `π`, one [`ParamStore`] for all of them, the EMA target and the two
//! Adams. [`Told::update`] is one TD-MPC update on a [`SequenceBatch`]; [`Told`] implements
//! [`WorldModel`] and [`midl_plan::Rollout`], so planners roll it out in latent space.
//!
//! # Architecture (reference §1.1)
//!
//! - `encoder`: `obs -> enc_dim -> latent_dim`, activation between, nothing on the latent.
//! - `dynamics`: with one member, TD-MPC's `d: [z, a] -> mlp_dim -> mlp_dim -> latent_dim`
//!   (named `dynamics.0.weight`, ..., and no gate: plain TD-MPC); with `K > 1`, `K` such MLPs
//!   (`dynamics.{k}.0.weight`, ...) and the gate `[z, a] -> gate.hidden -> K` (`gate.*`), its
//!   last layer zero so that it starts uniform (Eq. 20's prior). The members predict the next
//!   latent directly, as TD-MPC's `d` (no residual, unlike [`crate::MlpMember`]).
//! - `reward`: `[z, a] -> mlp_dim -> mlp_dim -> 1`, last layer zero.
//! - `q1`, `q2`: `[z, a] -> Linear -> LayerNorm -> Tanh -> Linear -> ELU -> Linear(1)`, last
//!   layer zero (`q1.0`, `q1.1`, `q1.3`, `q1.5`).
//! - `pi`: `z -> mlp_dim -> mlp_dim -> action_dim -> tanh`; sampling `π(z, std)` adds
//!   `clamp(ε·std, ±noise_clip)` and clamps into `[−1 + 1e−6, 1 − 1e−6]` with a straight-through
//!   gradient (TD-MPC's `TruncatedNormal`).
//! - Every linear layer starts orthogonal (gain 1) with zero bias.
//! - The target network `θ⁻` holds the parts the losses read, `encoder`, `q1`, `q2`, under the
//!   same names ([`Told::target_store`]); TD-MPC deep-copies the whole model but reads no other
//!   part of the copy.
//!
//! # The update (reference §1.2), and how the gated ensemble enters it
//!
//! See [`Told::update`]. With `K > 1` every latent step of the rollout mixes the members with
//! per-row weights `w_{t,i,k}` that are constants of the step (no gradient flows into them):
//!
//! - `skill`: `w = onehot(z_i)` for a sequence of skill `z_i < K` (member `z_i` alone rolls it
//!   out and learns from it, Eq. 26); a sequence of the exploration skill `z'` has no member
//!   of its own and is rolled out by the gate's probabilities `q_ψ(k|h⁻(s_t), a_t)`.
//! - `em`: `w` = the posterior `p(k|z_t, a_t, z_{t+1})` of Eq. 30 on the real latent
//!   transition `(h⁻(s_t), a_t, h⁻(s_{t+1}))`, under the members and gate before the step.
//!
//! The rollout continues from `z_{t+1} = Σ_k w_k d_k(z_t, a_t)` and the consistency term is the
//! weighted error `Σ_k w_k · mean_dims (d_k(z_t, a_t) − h⁻(s_{t+1}))²` (Eq. 31's responsibility
//! weighting; for one-hot weights both are TD-MPC's own). So the consistency, reward and value
//! gradients flow back through the whole rollout into the encoder and, through each step, into
//! every member in proportion to its weight, as in TD-MPC with one `d`. The gate gets no
//! gradient from the rollout: it learns from its own loss on the real latent transitions of all
//! `H·B` rows, `(h⁻(s_t), a_t) -> h⁻(s_{t+1})`, with the members' predictions held fixed
//! (the shared PyTorch anchor's `ensemble_update`): `skill` by Eq. 28,
//! `mean Σ_k q_ψ(k|s,a) ‖d_k(s,a) − s'‖²`; `em` by Eq. 29 toward the posterior
//! ([`EmConfig::reverse_kl`](crate::EmConfig::reverse_kl) picks the divergence). The gate's loss,
//! times `gate_coef`, plus the logit penalty, is added to the model loss before the one backward
//! pass and the one clipped Adam step.
//!
//! # Planning
//!
//! As a [`midl_plan::Rollout`] (see [`WorldModel`]), one step is `z' = Σ_k q_ψ(k|z, a) d_k(z,
//! a)`, the gate-weighted mean of the members' predictions, and the reward head `R(z, a)`.
//! The mean of the gated mixture (Eq. 6) is its best single guess in squared error, the
//! quantity the members are trained on, and it keeps the 512 rollouts of a plan deterministic
//! given the actions, so MPPI's weights compare the actions rather than sampled members (a
//! sampled member would add noise of the size of the members' disagreement to every return).
//! The PyTorch anchor's `mppi_plan` plans with the same mean.
//!
//! ```
//! use midl_core::rng::Seeds;
//! use midl_models::{SequenceBatch, Told, ToldConfig, WorldModel};
//!
//! let cfg = ToldConfig { latent_dim: 8, enc_dim: 16, mlp_dim: 16, horizon: 3, ..ToldConfig::small() };
//! let mut told = Told::new(&cfg, 4, 2, &Seeds::new(0))?;
//! let mut batch = SequenceBatch::zeros(3, 8, 4, 2);
//! batch.skills = vec![0, 1, 2, 3, 0, 1, 2, 3];
//! let losses = told.update(&batch, &mut Seeds::new(0).fork("noise", 0))?;
//! assert!(losses.total.is_finite());
//! let mut z = midl_core::Mat::zeros(2, 8);
//! told.encode(midl_core::Mat::<f32>::zeros(2, 4).as_ref(), z.as_mut());
//! # Ok::<(), midl_models::Error>(())
//! ```

mod batch;
mod config;
mod infer;
mod q;
mod score;
mod update;
mod world_model;

use midl_core::nn::{Mlp, MlpConfig};
use midl_core::optim::{Adam, AdamConfig};
use midl_core::rng::Seeds;
use midl_core::{Exec, Mat, ParamId, ParamStore};

pub use batch::SequenceBatch;
pub use config::ToldConfig;
pub use score::TransitionScores;
pub use world_model::WorldModel;

use crate::Result;
use q::QNet;

/// What one [`Told::update`] reports: batch means of the per-sequence sums over the horizon
/// (reference §1.2), before clamping and weighting.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ToldLosses {
    /// `mean_i Σ_t ρ^t · consistency_t` (for `K > 1` the member-weighted error).
    pub consistency: f64,
    /// `mean_i Σ_t ρ^t (R(z_t, a_t) − r_t)²`.
    pub reward: f64,
    /// `mean_i Σ_t ρ^t [(Q1 − y_t)² + (Q2 − y_t)²]`.
    pub value: f64,
    /// The gate's loss (Eq. 28 for `skill`, Eq. 29 for `em`) without the logit penalty; 0 with
    /// one member.
    pub gate: f64,
    /// The loss the model step minimised: `mean_i(L_i · w_i) / H + gate_coef · (gate +
    /// penalty)`.
    pub total: f64,
    /// The policy loss `Σ_t ρ^t · (−mean min(Q1, Q2)(z_t, π(z_t, min_std)))`, `t = 0..H`.
    pub pi: f64,
    /// The model's gradient norm before clipping.
    pub grad_norm: f64,
    /// The policy's gradient norm before clipping.
    pub pi_grad_norm: f64,
}

/// TD-MPC's TOLD model with a gated latent ensemble. See the [module docs](self).
#[derive(Debug)]
pub struct Told {
    cfg: ToldConfig,
    obs_dim: usize,
    action_dim: usize,
    encoder: Mlp,
    q1: QNet,
    q2: QNet,
    members: Vec<Mlp>,
    gate: Option<Mlp>,
    reward: Mlp,
    pi: Mlp,
    store: ParamStore<f32>,
    target: ParamStore<f32>,
    model_params: Vec<ParamId>,
    pi_params: Vec<ParamId>,
    model_opt: Adam<f32>,
    pi_opt: Adam<f32>,
    updates: u64,
    work: update::Work,
    infer: infer::Infer,
    score: score::ScoreWork,
    exec: Exec,
}

impl Told {
    /// Builds the model for observations of `obs_dim` and actions of `action_dim` features.
    /// Each network draws its initial weights from its own stream of `seeds`
    /// (`encoder`, `dynamics` k, `gate`, `reward`, `q` 1 and 2, `pi`).
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] if `cfg` fails [`ToldConfig::validate`] or a dimension is
    /// zero.
    pub fn new(cfg: &ToldConfig, obs_dim: usize, action_dim: usize, seeds: &Seeds) -> Result<Self> {
        cfg.validate()?;
        for (key, v) in [("obs_dim", obs_dim), ("action_dim", action_dim)] {
            if v == 0 {
                return Err(crate::error::invalid(
                    &format!("told ({key})"),
                    0,
                    "the model needs at least one feature",
                ));
            }
        }
        let (l, m) = (cfg.latent_dim, cfg.mlp_dim);
        let za = l + action_dim;
        let mlp = |dims: &[usize]| MlpConfig {
            activation: cfg.activation,
            ..MlpConfig::new(dims)
        };
        let mut store = ParamStore::new();
        // The target's networks first, so that their ids are the same in the target store.
        let encoder = Mlp::new(
            &mut store,
            "encoder",
            &mlp(&[obs_dim, cfg.enc_dim, l]),
            &mut seeds.fork("encoder", 0),
        );
        let q1 = QNet::new(&mut store, "q1", za, m, &mut seeds.fork("q", 1));
        let q2 = QNet::new(&mut store, "q2", za, m, &mut seeds.fork("q", 2));
        let num_target = store.len();
        let k = cfg.num_members;
        let members = (0..k)
            .map(|i| {
                let name = if k == 1 {
                    "dynamics".to_string()
                } else {
                    format!("dynamics.{i}")
                };
                Mlp::new(
                    &mut store,
                    &name,
                    &mlp(&[za, m, m, l]),
                    &mut seeds.fork("dynamics", i as u64),
                )
            })
            .collect::<Vec<_>>();
        let gate = (k > 1).then(|| {
            let mut dims = vec![za];
            dims.extend(&cfg.gate.hidden);
            dims.push(k);
            let gate_cfg = MlpConfig {
                activation: cfg.gate.activation,
                layer_norm: cfg.gate.layer_norm,
                zero_last_layer: true,
                ..MlpConfig::new(&dims)
            };
            Mlp::new(&mut store, "gate", &gate_cfg, &mut seeds.fork("gate", 0))
        });
        let reward = Mlp::new(
            &mut store,
            "reward",
            &MlpConfig {
                zero_last_layer: true,
                ..mlp(&[za, m, m, 1])
            },
            &mut seeds.fork("reward", 0),
        );
        let pi = Mlp::new(
            &mut store,
            "pi",
            &MlpConfig {
                output_activation: midl_core::nn::Activation::Tanh,
                ..mlp(&[l, m, m, action_dim])
            },
            &mut seeds.fork("pi", 0),
        );
        let mut target = ParamStore::new();
        for id in store.ids().take(num_target) {
            let tid = target.add(store.name(id), store.value(id).clone());
            assert_eq!(tid, id, "target ids follow the online ids");
        }
        let pi_params = pi.params();
        let model_params: Vec<ParamId> = store.ids().filter(|id| !pi_params.contains(id)).collect();
        let adam = AdamConfig {
            lr: cfg.lr,
            ..AdamConfig::default()
        };
        let model_opt = Adam::for_params(&store, model_params.iter().copied(), adam);
        let pi_opt = Adam::for_params(&store, pi_params.iter().copied(), adam);
        Ok(Self {
            cfg: cfg.clone(),
            obs_dim,
            action_dim,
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
            updates: 0,
            work: update::Work::default(),
            infer: infer::Infer::default(),
            score: score::ScoreWork::default(),
            exec: Exec::SEQ,
        })
    }

    /// How the updates, planning passes and scores run from now on: handed to every tape,
    /// workspace and optimiser of the model (one thread unless set; the values do not depend
    /// on it).
    pub fn set_exec(&mut self, exec: Exec) {
        self.exec = exec;
        self.model_opt.set_exec(exec);
        self.pi_opt.set_exec(exec);
        self.work.set_exec(exec);
        self.infer.set_exec(exec);
        self.score.set_exec(exec);
    }

    /// How the model runs ([`set_exec`](Self::set_exec)).
    pub fn exec(&self) -> Exec {
        self.exec
    }

    /// The settings it was built with.
    pub fn config(&self) -> &ToldConfig {
        &self.cfg
    }

    /// Observation features.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Action features.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Latent features.
    pub fn latent_dim(&self) -> usize {
        self.cfg.latent_dim
    }

    /// `|Z|`, the latent dynamics members.
    pub fn num_members(&self) -> usize {
        self.members.len()
    }

    /// Every online parameter (encoder, q1, q2, dynamics, gate, reward, pi), torch-style names.
    pub fn store(&self) -> &ParamStore<f32> {
        &self.store
    }

    /// Every online parameter, mutably (checkpoint loading).
    pub fn store_mut(&mut self) -> &mut ParamStore<f32> {
        &mut self.store
    }

    /// The target network `θ⁻`: `encoder`, `q1`, `q2`, named as online.
    pub fn target_store(&self) -> &ParamStore<f32> {
        &self.target
    }

    /// The target network, mutably (checkpoint loading).
    pub fn target_store_mut(&mut self) -> &mut ParamStore<f32> {
        &mut self.target
    }

    /// The model optimiser (every parameter but the policy's) and the policy's, for
    /// checkpoints ([`Adam::export_state`]).
    pub fn optimizers(&self) -> (&Adam<f32>, &Adam<f32>) {
        (&self.model_opt, &self.pi_opt)
    }

    /// The optimisers, mutably ([`Adam::import_state`]).
    pub fn optimizers_mut(&mut self) -> (&mut Adam<f32>, &mut Adam<f32>) {
        (&mut self.model_opt, &mut self.pi_opt)
    }

    /// Updates done so far (the EMA runs when this is a multiple of `target_update_every`,
    /// before the increment).
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Sets the update counter (checkpoint loading).
    pub fn set_updates(&mut self, n: u64) {
        self.updates = n;
    }

    /// The prioritised-replay priorities of the last update's sequences,
    /// `Σ_t ρ^t (|Q1 − y_t| + |Q2 − y_t|)` (reference §1.2), one per sequence.
    pub fn priorities(&self) -> &[f32] {
        &self.work.priorities
    }
}

/// Shared by the training and the inference paths: copies `[z, a]` into `out`, `(n, l + a)`.
pub(crate) fn concat_into(
    z: midl_core::MatRef<'_, f32>,
    a: midl_core::MatRef<'_, f32>,
    out: &mut Mat<f32>,
) {
    let (n, l, d) = (z.nrows(), z.ncols(), a.ncols());
    assert_eq!(a.nrows(), n, "z and a must have the same rows");
    out.resize_with(n, l + d, |_, _| 0.0);
    out.as_mut().subcols_mut(0, l).copy_from(z);
    out.as_mut().subcols_mut(l, d).copy_from(a);
}
