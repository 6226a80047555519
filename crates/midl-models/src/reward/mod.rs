//! Intrinsic rewards behind the object-safe [`IntrinsicReward`] trait: every method's, model-based
//! and model-free.
//!
//! | config | type | reward | source |
//! | --- | --- | --- | --- |
//! | `midl` | [`MidlReward`] | Eq. 8 over the backbone's members | paper Eq. 8, 19 |
//! | `member_disagreement` | [`MemberDisagreement`] | the backbone's members' variance | Eq. 13 over a gated ensemble |
//! | `disagreement` | [`Disagreement`] | the variance of its own forward-model ensemble | paper Eq. 13, 15; URLB `agent/disagreement.py` |
//! | `euclid` | [`EuclidReward`] | the heads' variance plus the policies' diversity | paper Eq. 16, H.5 |
//! | `icm` | [`Icm`] | the forward model's error | URLB `agent/icm.py` |
//! | `rnd` | [`Rnd`] | a predictor's error against a random network | URLB `agent/rnd.py` |
//! | `apt` | [`Apt`] | particle entropy of an ICM trunk | URLB `agent/icm_apt.py` |
//! | `diayn` | [`Diayn`] | a skill discriminator's log-likelihood | URLB `agent/diayn.py` |
//! | `aps` | [`Aps`] | particle entropy plus successor features | URLB `agent/aps.py` |
//! | `cic` | [`Cic`] | particle entropy of a contrastive embedding | `rll-research/cic` `agent/cic.py` |
//! | `smm` | [`Smm`] | a VAE's error plus a discriminator's | URLB `agent/smm.py` |
//!
//! A reward is computed for a whole batch at update time (as URLB does), with no gradient, and
//! allocates nothing after the first batch of a size. A reward that learns a representation of
//! its own (every model-free one, and UMP's Disagreement ensemble) trains it on the same batch
//! in [`IntrinsicReward::update`] first, as URLB's agents do (`update_icm` then
//! `compute_intr_reward`). The model-based rewards read the backbone's
//! [`TransitionScores`]; the model-free ones read only the batch. The k-nearest-neighbour
//! particle entropy that APT, APS and CIC share is written once ([`ParticleEntropy`]).
//! [`RewardConfig::build`] is the one place where the config's name becomes an implementation.

mod aps;
mod apt;
mod cic;
mod diayn;
mod disagreement;
mod entropy;
mod euclid;
mod icm;
mod learner;
mod member_disagreement;
mod midl;
mod rnd;
mod smm;

use std::fmt;

use midl_core::rng::{fill_normal, fill_uniform, Seeds};
use midl_core::snapshot::{Snapshot, SnapshotError};
use midl_core::{Exec, Float};
use rand::RngCore;
use serde::{Deserialize, Serialize};

pub use aps::{Aps, ApsConfig, TaskRegression};
pub use apt::{Apt, AptConfig};
pub use cic::{Cic, CicConfig};
pub use diayn::{Diayn, DiaynConfig};
pub use disagreement::{Disagreement, DisagreementConfig, DisagreementLoss};
pub use entropy::{KnnNormalisation, ParticleEntropy, ParticleEntropyConfig, RunningMeanVar};
pub use euclid::{DiversitySign, EuclidConfig, EuclidReward};
pub use icm::{Icm, IcmConfig};
pub use member_disagreement::{MemberDisagreement, MemberDisagreementConfig};
pub use midl::{MidlReward, MidlRewardConfig, Mixture};
pub use rnd::{Rnd, RndConfig};
pub use smm::{Smm, SmmConfig};

use crate::{Batch, Error, Result, TransitionScores};

/// The prior a method draws its skill vectors from (URLB's `init_meta`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SkillPrior {
    /// A one-hot of `n` skills, the hot one uniform (DIAYN, SMM).
    OneHot(usize),
    /// A standard normal of `d` features, normalised to unit length (APS's task `w`).
    Sphere(usize),
    /// Uniform on `[0, 1]^d` (CIC).
    Uniform(usize),
}

impl SkillPrior {
    /// Width of a skill vector.
    pub fn dim(self) -> usize {
        match self {
            SkillPrior::OneHot(n) | SkillPrior::Sphere(n) | SkillPrior::Uniform(n) => n,
        }
    }

    /// Draws one skill vector into `out` (`dim()` entries).
    ///
    /// # Panics
    /// If `out` has another length.
    #[track_caller]
    pub fn draw<R: RngCore + ?Sized>(self, rng: &mut R, out: &mut [f32]) {
        assert_eq!(out.len(), self.dim(), "SkillPrior::draw: length");
        match self {
            SkillPrior::OneHot(n) => {
                out.fill(0.0);
                out[midl_core::rng::below(rng, n)] = 1.0;
            }
            SkillPrior::Sphere(_) => {
                fill_normal(out, rng);
                let norm = out.iter().map(|x| x * x).sum::<f32>().sqrt();
                out.iter_mut()
                    .for_each(|x| *x /= norm.max(f32::MIN_POSITIVE));
            }
            SkillPrior::Uniform(_) => fill_uniform(out, 0.0, 1.0, rng),
        }
    }
}

/// How a method's skill is chosen when it finetunes on a task (URLB's `finetune.py` with the
/// agent's `init_meta`/`update_meta` and `regress_meta`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FinetuneSkill {
    /// Drawn from the prior as in pretraining (DIAYN: URLB's `update_meta` keeps redrawing
    /// every `update_skill_every_step` while finetuning).
    Prior,
    /// Every entry this constant (CIC: `0.5·1`, cic `agent/cic.py` `init_meta`).
    Constant(f64),
    /// Regressed from the task reward ([`IntrinsicReward::task_skill`], APS's `regress_meta`):
    /// first after `after` agent steps, then again every `every` steps, each time on
    /// `samples` transitions of the replay; drawn from the prior before.
    Regress {
        /// Agent steps before the first regression (URLB `num_init_steps`: 4096).
        after: usize,
        /// Agent steps between regressions (URLB: `update_task_every_step`, 5).
        every: usize,
        /// Transitions of each regression (URLB `lstsq_batch_size`: 4096).
        samples: usize,
    },
    /// Each skill of the one-hot prior tried for one episode, then the one with the best
    /// return kept (SMM, as DIAYN's paper finetunes; URLB's `update_meta_ft`).
    BestEpisode,
}

/// A method's skill vectors: their prior, how often they are redrawn, how finetuning picks
/// one, and whether the critic learns successor features of them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SkillSpace {
    /// The prior.
    pub prior: SkillPrior,
    /// Agent steps between two draws (URLB `update_skill_every_step`); 0 draws at each episode
    /// start only (SMM: "resampled at the end of the episode").
    pub every: usize,
    /// How finetuning chooses the skill.
    pub finetune: FinetuneSkill,
    /// Whether the critic's heads output one value per skill feature and `Q = ⟨w, ψ⟩` (APS's
    /// `CriticSF`).
    pub successor_features: bool,
}

impl SkillSpace {
    /// Width of a skill vector.
    pub fn dim(&self) -> usize {
        self.prior.dim()
    }
}

/// An intrinsic reward for every transition of a batch.
pub trait IntrinsicReward<T: Float = f32>: fmt::Debug + Send {
    /// Writes the reward of each row of `batch` into `out` (one entry per row), from the
    /// backbone's `scores` of the same rows (their skills are `batch.z`, their skill vectors
    /// `batch.skill`), as the skill policies' update uses it: a reward with running statistics
    /// (URLB's `RMS`) updates them.
    ///
    /// # Errors
    /// [`crate::Error::SkillOutOfRange`] for a bad skill label; [`crate::Error::NonFinite`]
    /// if a reward is not finite.
    ///
    /// # Panics
    /// If `scores`, `batch` and `out` disagree on the number of rows.
    fn reward(
        &mut self,
        scores: &TransitionScores<T>,
        batch: &Batch<T>,
        out: &mut [T],
    ) -> Result<()>;

    /// The same reward for a report (an episode's intrinsic return), leaving every running
    /// statistic as it is. The default is [`reward`](Self::reward), for rewards without any.
    ///
    /// # Errors
    /// As [`reward`](Self::reward).
    fn reward_eval(
        &mut self,
        scores: &TransitionScores<T>,
        batch: &Batch<T>,
        out: &mut [T],
    ) -> Result<()> {
        self.reward(scores, batch, out)
    }

    /// Trains whatever the reward learns itself (a discriminator, a forward-model ensemble, a
    /// representation) one step on `batch`, drawing any noise from `rng`; returns its loss, or
    /// `None` for rewards with nothing to learn (the default).
    ///
    /// # Errors
    /// [`crate::Error::NonFinite`] if the loss is not finite (nothing changes then).
    fn update(&mut self, batch: &Batch<T>, rng: &mut dyn RngCore) -> Result<Option<f64>> {
        let _ = (batch, rng);
        Ok(None)
    }

    /// The config name of the reward (`midl`, `disagreement`, ...).
    fn name(&self) -> &'static str;

    /// How whatever the reward computes with its own networks (its update, its tape-free
    /// passes, its optimisers, its particle entropy's product) runs from now on: one thread
    /// unless set, and the values do not depend on it. Nothing for rewards without networks of
    /// their own (the default).
    fn set_exec(&mut self, exec: Exec) {
        let _ = exec;
    }

    /// The method's skill vectors, for a method whose skills are vectors (DIAYN, APS, CIC,
    /// SMM); `None` (the default) for one whose skills are the backbone's member indices or
    /// that has none.
    fn skills(&self) -> Option<SkillSpace> {
        None
    }

    /// The skill to finetune with from `batch` (transitions of the task's replay; their
    /// `s` rows) and each row's task reward, written into `out` (a skill vector), for a method
    /// whose [`SkillSpace::finetune`] is [`FinetuneSkill::Regress`].
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] for a reward that regresses no skill (the default);
    /// [`crate::Error::NonFinite`] when the regression fails.
    fn task_skill(&mut self, batch: &Batch<T>, task_reward: &[T], out: &mut [T]) -> Result<()> {
        let _ = (batch, task_reward, out);
        Err(crate::error::invalid(
            "method",
            self.name(),
            "this method regresses no skill from the task reward",
        ))
    }

    /// Whether [`reward`](Self::reward) reads [`TransitionScores::policy_log_probs`], the
    /// skill policies' log-densities (EUCLID's Eq. 16); default `false`.
    fn needs_policy_log_probs(&self) -> bool {
        false
    }

    /// For a method that introduces its skills one at a time (EUCLID's new policy head every
    /// 500k of 2M steps, H.5): the share of pretraining between two introductions. Skill `i`
    /// acts from `i · share · steps` on. `None` (the default): every skill acts from the start.
    fn new_skill_every(&self) -> Option<f64> {
        None
    }

    /// The 2-D wind vectors of the reward's own ensemble when its members are the toy's wind
    /// members (UMP's Disagreement ensemble on the toy, Table 1); `None` otherwise (the
    /// default).
    fn learned_winds(&self) -> Option<Vec<[f64; 2]>> {
        None
    }

    /// Everything the reward learns, for checkpoints and for the model file a finetuning run
    /// loads: its parameters, optimiser moments and steps, and running statistics (as the
    /// bits of their `f64` values in counters). Empty for rewards that learn nothing (the
    /// default); everything else a reward holds is scratch that the next call overwrites.
    fn snapshot(&self) -> Snapshot {
        Snapshot::new()
    }

    /// Restores what [`snapshot`](Self::snapshot) gave, taking its entries out of `snap`.
    ///
    /// # Errors
    /// Naming the first entry that is missing or misshapen.
    fn restore(&mut self, snap: &mut Snapshot) -> std::result::Result<(), SnapshotError> {
        let _ = snap;
        Ok(())
    }
}

/// The reward, by name: `reward = "midl"`, `"disagreement"`, `"diayn"`, ...
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RewardConfig {
    /// [`MidlReward`], Eq. 8. The default.
    #[default]
    Midl,
    /// [`MemberDisagreement`], Eq. 13 over the backbone's members.
    MemberDisagreement,
    /// [`Disagreement`], Eq. 13 over its own ensemble (UMP's Eq. 15; URLB's Disagreement).
    Disagreement,
    /// [`EuclidReward`], Eq. 16.
    Euclid,
    /// [`Icm`].
    Icm,
    /// [`Rnd`].
    Rnd,
    /// [`Apt`].
    Apt,
    /// [`Diayn`].
    Diayn,
    /// [`Aps`].
    Aps,
    /// [`Cic`].
    Cic,
    /// [`Smm`].
    Smm,
}

impl RewardConfig {
    /// Every reward, in the module table's order.
    pub const ALL: [RewardConfig; 11] = [
        RewardConfig::Midl,
        RewardConfig::MemberDisagreement,
        RewardConfig::Disagreement,
        RewardConfig::Euclid,
        RewardConfig::Icm,
        RewardConfig::Rnd,
        RewardConfig::Apt,
        RewardConfig::Diayn,
        RewardConfig::Aps,
        RewardConfig::Cic,
        RewardConfig::Smm,
    ];

    /// Whether the reward reads the backbone's members ([`TransitionScores`]): a method with
    /// such a reward needs a world model.
    pub fn reads_members(self) -> bool {
        matches!(
            self,
            RewardConfig::Midl | RewardConfig::MemberDisagreement | RewardConfig::Euclid
        )
    }
}

/// The settings of every reward (only the chosen reward's table is read).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardSettings {
    /// [`MidlReward`]'s settings.
    pub midl: MidlRewardConfig,
    /// [`MemberDisagreement`]'s settings.
    pub member_disagreement: MemberDisagreementConfig,
    /// [`Disagreement`]'s settings.
    pub disagreement: DisagreementConfig,
    /// [`EuclidReward`]'s settings.
    pub euclid: EuclidConfig,
    /// [`Icm`]'s settings.
    pub icm: IcmConfig,
    /// [`Rnd`]'s settings.
    pub rnd: RndConfig,
    /// [`Apt`]'s settings.
    pub apt: AptConfig,
    /// [`Diayn`]'s settings.
    pub diayn: DiaynConfig,
    /// [`Aps`]'s settings.
    pub aps: ApsConfig,
    /// [`Cic`]'s settings.
    pub cic: CicConfig,
    /// [`Smm`]'s settings.
    pub smm: SmmConfig,
}

impl RewardSettings {
    /// URLB's sizes for every model-free reward (hidden 1024, its representation widths), for
    /// the `paper` presets; [`Default`] is the same rewards at widths that train on two cores.
    pub fn urlb() -> Self {
        Self {
            midl: MidlRewardConfig::default(),
            member_disagreement: MemberDisagreementConfig::default(),
            disagreement: DisagreementConfig::urlb(),
            euclid: EuclidConfig::default(),
            icm: IcmConfig::urlb(),
            rnd: RndConfig::urlb(),
            apt: AptConfig::urlb(),
            diayn: DiaynConfig::urlb(),
            aps: ApsConfig::urlb(),
            cic: CicConfig::urlb(),
            smm: SmmConfig::urlb(),
        }
    }
}

impl RewardConfig {
    /// The reward as a trait object, for observations of `obs_dim` and actions of `action_dim`
    /// features and `num_members` skills of the backbone. A reward's networks are drawn from
    /// its own streams of `seeds`.
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] for a setting out of its documented range, naming it
    /// under `reward_settings.`.
    pub fn build<T: Float>(
        self,
        settings: &RewardSettings,
        obs_dim: usize,
        action_dim: usize,
        num_members: usize,
        seeds: &Seeds,
    ) -> Result<Box<dyn IntrinsicReward<T>>> {
        let (o, a) = (obs_dim, action_dim);
        Ok(match self {
            RewardConfig::Midl => Box::new(MidlReward::new(&settings.midl)?),
            RewardConfig::MemberDisagreement => {
                Box::new(MemberDisagreement::new(&settings.member_disagreement)?)
            }
            RewardConfig::Disagreement => {
                Box::new(Disagreement::new(&settings.disagreement, o, a, seeds)?)
            }
            RewardConfig::Euclid => Box::new(EuclidReward::new(&settings.euclid, num_members)?),
            RewardConfig::Icm => Box::new(Icm::new(&settings.icm, o, a, seeds)?),
            RewardConfig::Rnd => Box::new(Rnd::new(&settings.rnd, o, seeds)?),
            RewardConfig::Apt => Box::new(Apt::new(&settings.apt, o, a, seeds)?),
            RewardConfig::Diayn => Box::new(Diayn::new(&settings.diayn, o, seeds)?),
            RewardConfig::Aps => Box::new(Aps::new(&settings.aps, o, seeds)?),
            RewardConfig::Cic => Box::new(Cic::new(&settings.cic, o, seeds)?),
            RewardConfig::Smm => Box::new(Smm::new(&settings.smm, o, seeds)?),
        })
    }
}

/// Checks that a reward weight is finite.
pub(crate) fn check_finite(key: &str, x: f64) -> Result<()> {
    if x.is_finite() {
        Ok(())
    } else {
        Err(crate::error::invalid(key, x, "must be finite"))
    }
}

/// Checks that a learning rate is positive and finite.
pub(crate) fn check_lr(key: &str, x: f64) -> Result<()> {
    if x.is_finite() && x > 0.0 {
        Ok(())
    } else {
        Err(crate::error::invalid(
            key,
            x,
            "a learning rate must be positive and finite",
        ))
    }
}

/// Checks that a size is at least 1.
pub(crate) fn check_positive(key: &str, x: usize) -> Result<()> {
    if x > 0 {
        Ok(())
    } else {
        Err(crate::error::invalid(key, x, "must be at least 1"))
    }
}

/// Checks that hidden widths are positive.
pub(crate) fn check_hidden(key: &str, hidden: &[usize]) -> Result<()> {
    if hidden.contains(&0) {
        Err(crate::error::invalid(
            key,
            format!("{hidden:?}"),
            "hidden widths must be positive",
        ))
    } else {
        Ok(())
    }
}

/// Checks that `scores`, `batch` and `out` hold the same rows and that every skill is in
/// `0..=K` (`K` the members scored).
#[track_caller]
pub(crate) fn check_rows<T: Float>(
    scores: &TransitionScores<T>,
    batch: &Batch<T>,
    out: &[T],
) -> Result<()> {
    let n = batch.len();
    assert_eq!(
        scores.len(),
        n,
        "a reward's scores must score the batch's rows"
    );
    assert_eq!(out.len(), n, "a reward's out needs one entry per row");
    let k = scores.num_members();
    match batch.z.iter().position(|&z| z > k) {
        Some(row) => Err(Error::SkillOutOfRange {
            row,
            z: batch.z[row],
            max: k,
        }),
        None => Ok(()),
    }
}

/// Checks a model-free reward's batch: `out` has a row per transition, and the skill vectors
/// have `skill_dim` features.
#[track_caller]
pub(crate) fn check_batch<T: Float>(batch: &Batch<T>, out: &[T], skill_dim: usize, who: &str) {
    assert_eq!(out.len(), batch.len(), "{who}: out needs one entry per row");
    assert_eq!(
        batch.skill_dim(),
        skill_dim,
        "{who}: skill vectors of the wrong width"
    );
}

/// Checks every reward against the batch's row count and the finiteness of the result.
pub(crate) fn check_out<T: Float>(out: &[T], what: &str) -> Result<()> {
    match out.iter().position(|r| !r.is_finite()) {
        Some(i) => Err(crate::Error::NonFinite {
            what: format!("the {what} reward of row {i} ({})", out[i]),
        }),
        None => Ok(()),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use midl_core::{Mat, ParamStore, Tape, Var};

    use super::*;

    #[test]
    fn every_reward_builds_from_its_name() {
        for kind in RewardConfig::ALL {
            let name = toml::Value::try_from(kind).unwrap();
            let parsed: RewardConfig = name.clone().try_into().unwrap();
            assert_eq!(parsed, kind);
            let reward: Box<dyn IntrinsicReward<f32>> = kind
                .build(&RewardSettings::default(), 2, 2, 4, &Seeds::new(0))
                .unwrap();
            assert_eq!(reward.name(), name.as_str().unwrap());
        }
        let settings: RewardSettings = toml::from_str("[midl]\nbeta = 0.1\n").unwrap();
        assert_eq!(settings.midl.beta, 0.1);
        assert_eq!(settings.midl.exploration_scale, 1.0);
        let err = toml::from_str::<RewardSettings>("[midl]\nbetta = 0.1\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("unknown field `betta`"), "{err}");
        let bad = RewardSettings {
            midl: MidlRewardConfig {
                beta: f64::NAN,
                ..Default::default()
            },
            ..Default::default()
        };
        let err = RewardConfig::Midl
            .build::<f32>(&bad, 2, 2, 4, &Seeds::new(0))
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("invalid config value `reward_settings.midl.beta` = NaN"),
            "{err}"
        );
    }

    #[test]
    fn skill_priors_draw_what_they_say() {
        let mut rng = Seeds::new(1).fork("skills", 0);
        let mut v = [0.0f32; 10];
        SkillPrior::Sphere(10).draw(&mut rng, &mut v);
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5, "{norm}");
        SkillPrior::Uniform(10).draw(&mut rng, &mut v);
        assert!(v.iter().all(|&x| (0.0..1.0).contains(&x)));
        let mut counts = [0; 4];
        let mut h = [0.0f32; 4];
        for _ in 0..400 {
            SkillPrior::OneHot(4).draw(&mut rng, &mut h);
            assert_eq!(h.iter().sum::<f32>(), 1.0);
            counts[h.iter().position(|&x| x == 1.0).unwrap()] += 1;
        }
        assert!(counts.iter().all(|&c| c > 60), "{counts:?}");
    }

    /// Central finite differences of the scalar `loss` against its tape gradient for every
    /// entry of the parameters `only` of `store` (all of them when empty; f64); fails on the
    /// first relative error above `tol` (entries whose gradients are both below `1e-9` are
    /// skipped).
    pub(crate) fn check_gradients(
        store: &mut ParamStore<f64>,
        only: &[midl_core::ParamId],
        loss: &dyn Fn(&mut Tape<f64>, &ParamStore<f64>) -> Var,
        tol: f64,
    ) {
        let mut tape = Tape::new();
        let l = loss(&mut tape, store);
        tape.backward(l);
        tape.accumulate_grads(store);
        let ids: Vec<_> = if only.is_empty() {
            store.ids().collect()
        } else {
            only.to_vec()
        };
        let grads: Vec<Mat<f64>> = ids.iter().map(|&id| store.grad(id).clone()).collect();
        store.zero_grads();
        let h = 1e-6;
        let mut checked = 0;
        for (id, g) in ids.iter().zip(&grads) {
            let (r, c) = (g.nrows(), g.ncols());
            for i in 0..r {
                for j in 0..c {
                    let x = store.value(*id)[(i, j)];
                    store.value_mut(*id)[(i, j)] = x + h;
                    let mut t = Tape::new();
                    let v = loss(&mut t, store);
                    let up = t.scalar(v);
                    store.value_mut(*id)[(i, j)] = x - h;
                    let mut t = Tape::new();
                    let v = loss(&mut t, store);
                    let down = t.scalar(v);
                    store.value_mut(*id)[(i, j)] = x;
                    let fd = (up - down) / (2.0 * h);
                    let an = g[(i, j)];
                    if fd.abs() < 1e-9 && an.abs() < 1e-9 {
                        continue;
                    }
                    // Relative, with a floor: below 1e-4 the differences' own rounding
                    // (about 1e-10 for an O(1) loss) would dominate.
                    let rel = (fd - an).abs() / fd.abs().max(an.abs()).max(1e-4);
                    assert!(
                        rel < tol,
                        "{}[{i},{j}]: finite differences {fd}, tape {an}",
                        store.name(*id)
                    );
                    checked += 1;
                }
            }
        }
        assert!(checked > 0, "no gradient entry was checked");
    }
}
