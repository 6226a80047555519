//! TD-MPC's Task-Oriented Latent Dynamics model (TOLD, reference §1) whose latent dynamics is
//! MIDL's gated ensemble: `ensemble.num_members` dynamics members and the gate `q_ψ(z|z_t, a)`,
//! trained by any matching variant.
//!
//! [`Told`] holds the encoder `h`, the members `d_k`, the gate, the reward head `R`, twin Q
//! functions and the policy `π`, one [`ParamStore`] for all of them, the EMA target and the two
//! Adams. [`Told::update`] is one TD-MPC update on a [`SequenceBatch`]; [`Told`] implements
//! [`crate::Backbone`] and [`midl_plan::Rollout`], so planners roll it out in latent space.
//!
//! # Architecture (reference §1.1)
//!
//! - `encoder`: `obs -> enc_dim -> latent_dim`, activation between, nothing on the latent.
//! - `dynamics`: with one member, TD-MPC's `d: [z, a] -> mlp_dim -> mlp_dim -> latent_dim`
//!   (named `dynamics.0.weight`, ..., and no gate: plain TD-MPC); with `K > 1`, `K` such MLPs
//!   (`dynamics.{k}.0.weight`, ...) and the gate `[z, a] -> ensemble.gate.hidden -> K`
//!   (`gate.*`), its last layer zero so that it starts uniform (Eq. 20's prior). The members
//!   predict the next latent directly, as TD-MPC's `d` (no residual, unlike
//!   [`crate::MlpMember`]).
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
//! See [`Told::update`]. The latent ensemble is configured as the state-space one: the number
//! of members, `σ` and the gate by [`EnsembleConfig`] ([`EnsembleConfig::told`] is the paper's),
//! the variant by [`MatchingConfig`] with [`MatchingSettings`]. Every variant is the one
//! [`crate::Matching`] of [`crate::matching`], written once for both backbones: it reads the
//! `H·B` real latent transitions `(h⁻(s_t), a_t) → h⁻(s_{t+1})` of the batch, scored by the
//! members before the step (their squared errors `e_{t,i,k}`, the gate's `log q_ψ(k|h⁻(s_t),
//! a_t)`, the sequences' skills, `σ`), and its responsibilities become the rollout weights
//! `w_{t,i,k}`, constants of the step (no gradient flows into them):
//!
//! - `skill` (F.2, Eq. 26): `w = onehot(z_i)` for a sequence of skill `z_i < K`, so member
//!   `z_i` alone rolls it out and learns from it; a sequence of the exploration skill `z'`
//!   has no member of its own and is rolled out by the gate's probabilities.
//! - `em` (G.1, Eq. 30–31): the posterior `p(k|z_t, a_t, z_{t+1})` of each real latent
//!   transition, under the members and gate before the step; with
//!   [`EmConfig::reseed_every`](crate::EmConfig::reseed_every) the split-and-merge re-seeding
//!   copies a member's parameters and model-Adam moments into another, splits the gate unit
//!   and pushes each copy toward its cluster of latent residuals through its output bias.
//! - `ot` (G.2, Eq. 34–38): `n·γ` of the entropic transport plan over the `n = H·B` latent
//!   rows, uniform over rows and members.
//! - `shared` (UMP): `mixture`, the posterior (as `em`, with the cross-entropy gate whose
//!   gradient is the exact mixture likelihood's); `independent`, `1/K` for every member.
//!
//! The rollout continues from `z_{t+1} = Σ_k w_k d_k(z_t, a_t)` and the consistency term is the
//! weighted error `Σ_k w_k · mean_dims (d_k(z_t, a_t) − h⁻(s_{t+1}))²` (Eq. 31's responsibility
//! weighting; for one-hot weights both are TD-MPC's own), each sequence weighted as TD-MPC
//! weights it (replay weight, `ρ^t`, `c_cons`; the matching's per-row member weights are the
//! state backbone's). So the consistency, reward and value gradients flow back through the
//! whole rollout into the encoder and, through each step, into every member in proportion to
//! its weight, as in TD-MPC with one `d`. The gate gets no gradient from the rollout: it learns
//! from the matching's gate objective on the real latent transitions of all `H·B` rows with the
//! members' predictions held fixed (the shared PyTorch anchor's `ensemble_update`): `skill`,
//! `ot` and `shared` `independent` by Eq. 28, `mean Σ_k q_ψ(k|s,a) ‖d_k(s,a) − s'‖²`; `em` by
//! Eq. 29 toward the posterior ([`EmConfig::reverse_kl`](crate::EmConfig::reverse_kl) picks
//! the divergence); `shared` `mixture` by the cross-entropy toward it. The gate's loss plus the
//! logit penalty ([`crate::OptimConfig::gate_logit_penalty`]), times `gate_coef`, is added to
//! the model loss before the one backward pass and the one clipped Adam step at `told.lr` (the
//! state backbone's `member_lr` and `gate_lr` are not TOLD's).
//!
//! # Planning
//!
//! As a [`midl_plan::Rollout`], one step is `z' = Σ_k q_ψ(k|z, a) d_k(z,
//! a)`, the gate-weighted mean of the members' predictions, and the reward head `R(z, a)`.
//! The mean of the gated mixture (Eq. 6) is its best single guess in squared error, the
//! quantity the members are trained on, and it keeps the 512 rollouts of a plan deterministic
//! given the actions, so MPPI's weights compare the actions rather than sampled members (a
//! sampled member would add noise of the size of the members' disagreement to every return).
//! The PyTorch anchor's `mppi_plan` plans with the same mean.
//!
//! **Sparse gating** ([`Told::set_plan_top_k`], the run config's `finetune.plan_top_k`), the
//! mixture-of-experts reading of the ensemble (paper B.2): each row's step is the mean over
//! only its `k` members of largest gate weight `S`, `z' = Σ_{k∈S} w_k d_k(z, a)` with `w_k =
//! q_ψ(k|z, a) / Σ_{j∈S} q_ψ(j|z, a)`, the gate's distribution (Eq. 24's weights) conditioned
//! on `S`, which is a softmax over the kept logits as in Shazeer et al.'s sparse gating. The
//! renormalisation keeps the step a convex combination of member predictions; the truncated
//! weights alone would pull every step toward the origin by the weight left out. Each member
//! runs on its own rows only, gathered into one block, so a step costs `k` member passes per
//! row instead of `K`; ties go to the lower member index. With `k = K` the step is the dense
//! one bit for bit (the same exponentials, summed and added in the same order), and with a
//! gate that is one-hot, `k = 1` is too. It changes planning only: the update's rollout is
//! weighted by the matching, not by the gate.
//!
//! ```
//! use midl_core::rng::Seeds;
//! use midl_models::{
//!     EnsembleConfig, MatchingConfig, MatchingSettings, SequenceBatch, Told, ToldConfig,
//! };
//!
//! let cfg = ToldConfig { latent_dim: 8, enc_dim: 16, mlp_dim: 16, horizon: 3, ..ToldConfig::small() };
//! let ensemble = EnsembleConfig::default(); // 4 members, gate [32], σ = 1/√2
//! let settings = MatchingSettings::default();
//! let mut told = Told::new(&cfg, &ensemble, MatchingConfig::Ot, &settings, 4, 2, &Seeds::new(0))?;
//! let mut batch = SequenceBatch::zeros(3, 8, 4, 2);
//! batch.skills = vec![0, 1, 2, 3, 0, 1, 2, 3];
//! let losses = told.update(&batch, &mut Seeds::new(0).fork("noise", 0))?;
//! assert!(losses.total.is_finite());
//! let mut z = midl_core::Mat::zeros(2, 8);
//! told.encode(midl_core::Mat::<f32>::zeros(2, 4).as_ref(), z.as_mut());
//! # Ok::<(), midl_models::Error>(())
//! ```

mod backbone;
mod batch;
mod config;
mod infer;
mod q;
mod score;
mod update;

use midl_core::nn::{Mlp, MlpConfig};
use midl_core::optim::{Adam, AdamConfig};
use midl_core::rng::Seeds;
use midl_core::{Exec, Mat, ParamId, ParamStore};

pub use batch::SequenceBatch;
pub use config::ToldConfig;

use crate::error::invalid;
use crate::{
    EnsembleConfig, Matching, MatchingConfig, MatchingSettings, MemberConfig, OptimConfig, Result,
};
use q::QNet;

/// Checks the latent ensemble's settings, refusing the state backbone's keys TOLD does not read
/// (see [`Told::new`]).
fn validate_ensemble(ensemble: &EnsembleConfig, settings: &MatchingSettings) -> Result<()> {
    ensemble.validate_gated()?;
    if ensemble.member != MemberConfig::default() {
        return Err(invalid(
            "ensemble.member",
            format!("{:?}", ensemble.member),
            "TOLD's latent members are TD-MPC's dynamics MLPs, sized by `told.mlp_dim` and \
             `told.activation`; leave `ensemble.member` at its default",
        ));
    }
    settings.validate("matching_settings")?;
    let default = OptimConfig::default();
    for (key, lr, d) in [
        ("member_lr", settings.optim.member_lr, default.member_lr),
        ("gate_lr", settings.optim.gate_lr, default.gate_lr),
    ] {
        if lr != d {
            return Err(invalid(
                &format!("matching_settings.optim.{key}"),
                lr,
                "TOLD trains its latent members and gate with its model Adam at `told.lr`; \
                 this learning rate is the state backbone's",
            ));
        }
    }
    Ok(())
}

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
    /// The gate's loss (its objective by the matching, [`crate::GateObjective`]) without the
    /// logit penalty; 0 with one member.
    pub gate: f64,
    /// The mean `log q_{θ,ψ}(z'|z,a)` (Eq. 25) of the batch's `H·B` real latent transitions
    /// `(h⁻(s_t), a_t) → h⁻(s_{t+1})` under the members and gate before the update; NaN with
    /// one member.
    pub log_likelihood: f64,
    /// Split-and-merge re-seedings of the latent members in this update (0 or 1; `em` with
    /// [`crate::EmConfig::reseed_every`]).
    pub reseeds: u32,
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
    ensemble_cfg: EnsembleConfig,
    matching_cfg: MatchingConfig,
    settings: MatchingSettings,
    matching: Box<dyn Matching<f32>>,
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
    /// Members per row of a planning step (`None`: the dense mixture); `Told::set_plan_top_k`.
    plan_top_k: Option<usize>,
}

impl Told {
    /// Builds the model of `cfg` for observations of `obs_dim` and actions of `action_dim`
    /// features, with the latent ensemble of `ensemble` (its number of members, `σ` and gate)
    /// trained by the variant `matching` with `settings`: the configs the state backbone reads
    /// ([`crate::StateBackbone::new`]). Each network draws its initial weights from its own
    /// stream of `seeds` (`encoder`, `dynamics` k, `gate`, `reward`, `q` 1 and 2, `pi`).
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] if `cfg` fails [`ToldConfig::validate`], `ensemble` or
    /// `settings` a value's range, or a dimension is zero; also for the state backbone's keys
    /// TOLD does not read, rather than ignore them: an `ensemble.member` other than the default
    /// (TOLD's members are TD-MPC's dynamics MLPs) and `matching_settings.optim.member_lr` or
    /// `gate_lr` other than the default (TOLD trains its members and gate at `told.lr`).
    pub fn new(
        cfg: &ToldConfig,
        ensemble: &EnsembleConfig,
        matching: MatchingConfig,
        settings: &MatchingSettings,
        obs_dim: usize,
        action_dim: usize,
        seeds: &Seeds,
    ) -> Result<Self> {
        cfg.validate()?;
        validate_ensemble(ensemble, settings)?;
        let rule = matching.build(settings)?;
        for (key, v) in [("obs_dim", obs_dim), ("action_dim", action_dim)] {
            if v == 0 {
                return Err(invalid(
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
        let k = ensemble.num_members;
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
            dims.extend(&ensemble.gate.hidden);
            dims.push(k);
            let gate_cfg = MlpConfig {
                activation: ensemble.gate.activation,
                layer_norm: ensemble.gate.layer_norm,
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
            ensemble_cfg: ensemble.clone(),
            matching_cfg: matching,
            settings: settings.clone(),
            matching: rule,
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
            plan_top_k: None,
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

    /// TD-MPC's settings it was built with.
    pub fn config(&self) -> &ToldConfig {
        &self.cfg
    }

    /// The latent ensemble's settings it was built with.
    pub fn ensemble_config(&self) -> &EnsembleConfig {
        &self.ensemble_cfg
    }

    /// The matching variant's name in the config and its settings.
    pub fn matching_config(&self) -> (MatchingConfig, &MatchingSettings) {
        (self.matching_cfg, &self.settings)
    }

    /// The matching variant.
    pub fn matching(&self) -> &dyn Matching<f32> {
        self.matching.as_ref()
    }

    /// The last update's rollout weights `w_{t,i,k}` of the latent members, row `t·B + i`:
    /// `(H·B, K)`, each row summing to one (empty with one member or before an update). The
    /// matching's responsibilities, with the gate's probabilities on rows it assigns to no
    /// member.
    pub fn rollout_weights(&self) -> midl_core::MatRef<'_, f32> {
        self.work.rollout_weights()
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
