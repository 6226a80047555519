//! The method table: every pretraining method (and the Oracle) as one row, which the run loop,
//! the CLI, xtask and the docs read. Adding a method is a reward in midl-models' `reward/` plus
//! one row of [`METHODS`].
//!
//! A row says which intrinsic reward the skill policies maximise, which skills act, which
//! backbones the method runs on, its matching by default, and whether it pretrains at all.
//! What a run does with a row is written once, in [`crate::trainer`]:
//!
//! - a skill `z ∈ Z` acts by the skill-conditioned DDPG policy `π(a|s, z)` and is rewarded by
//!   the row's reward for `z`;
//! - the exploration skill `z'` (index `|Z|`) acts by the backbone's own policy where it has
//!   one (TOLD's `π`, trained by TD-MPC's update on `z'`'s reward, the row's reward for
//!   `z'`), and by the DDPG policy with `z'`'s one-hot where it has none (the state-space
//!   ensemble);
//! - finetuning plans with the pretrained backbone (Algorithm 2); the Oracle, which does not
//!   pretrain, finetunes a fresh one-member TOLD (plain TD-MPC);
//! - a model-free method (URLB's, on `backbone = "none"`) has no world model: the DDPG agent,
//!   conditioned on the reward's skill vectors where it has any, learns in both phases, from
//!   the intrinsic reward and then the task reward (see [`crate::trainer`]).

use midl_models::{MatchingConfig, RewardConfig};

use crate::config::BackboneKind;
use crate::{Error, Result};

/// Which skills act during pretraining.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Skills {
    /// The exploration skill `z'` alone (UMP: TD-MPC pretrained with Disagreement).
    ExploreOnly,
    /// The skills `Z`, no `z'` (EUCLID).
    Z,
    /// `Z ∪ {z'}` (MIDL, Algorithm 1).
    ZAndExplore,
    /// The DDPG agent alone, with the reward's skill vectors if it has any (URLB's agents,
    /// model-free).
    Agent,
}

impl Skills {
    /// The acting skills for `num_members` members, `z' = num_members`.
    pub fn list(self, num_members: usize) -> Vec<usize> {
        match self {
            Skills::ExploreOnly | Skills::Agent => vec![num_members],
            Skills::Z => (0..num_members).collect(),
            Skills::ZAndExplore => (0..=num_members).collect(),
        }
    }

    /// In words, for reports.
    pub fn describe(self, num_members: usize) -> String {
        match self {
            Skills::ExploreOnly => "z' only".to_owned(),
            Skills::Z => format!("{num_members} skills, no z'"),
            Skills::ZAndExplore => format!("{num_members} skills and z'"),
            Skills::Agent => "the agent's own skills".to_owned(),
        }
    }
}

/// One row of the method table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Method {
    /// The config name (`method = "midl"`).
    pub name: &'static str,
    /// One line on what it is, with its source.
    pub summary: &'static str,
    /// The intrinsic reward of pretraining; `None` for a method that does not pretrain.
    pub reward: Option<RewardConfig>,
    /// The skills that act during pretraining.
    pub skills: Skills,
    /// The backbones it runs on.
    pub backbones: &'static [BackboneKind],
    /// The matching by default on the state-space ensemble and on TOLD.
    pub matching: [MatchingConfig; 2],
    /// Whether the method's members learn per skill, so that `skill` matching makes sense.
    pub has_skills: bool,
    /// Members of the fresh backbone a finetuning run without `--from` trains; `None` when the
    /// method needs a pretrained folder to finetune.
    pub from_scratch_members: Option<usize>,
    /// Whether the backbone learns one dense dynamics model whatever `ensemble.num_members`
    /// says (UMP, D.3: "UMP learns a dense dynamic model, while EUCLID and our MIDL learn an
    /// ensemble").
    pub dense: bool,
}

impl Method {
    /// The default matching on `backbone` (`shared`, unread, without a world model).
    pub fn default_matching(&self, backbone: BackboneKind) -> MatchingConfig {
        match backbone {
            BackboneKind::State => self.matching[0],
            BackboneKind::Told => self.matching[1],
            BackboneKind::None => MatchingConfig::Shared,
        }
    }

    /// Whether the method runs without a world model (URLB's agents).
    pub fn model_free(&self) -> bool {
        self.backbones == [BackboneKind::None]
    }

    /// Whether the method pretrains.
    pub fn pretrains(&self) -> bool {
        self.reward.is_some()
    }

    /// Checks that the method runs on `backbone` with `matching`.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] naming the pair that does not go together.
    pub fn accepts(&self, backbone: BackboneKind, matching: MatchingConfig) -> Result<()> {
        if !self.backbones.contains(&backbone) {
            let on: Vec<_> = self.backbones.iter().map(|b| b.name()).collect();
            return Err(Error::config(
                "backbone",
                format!(
                    "method `{}` does not run on backbone `{}`; it runs on {}",
                    self.name,
                    backbone.name(),
                    on.join(", ")
                ),
            ));
        }
        if backbone == BackboneKind::None {
            return Ok(());
        }
        if matching == MatchingConfig::Skill && !self.has_skills {
            return Err(Error::config(
                "matching",
                format!(
                    "`skill` trains member z on skill z's data, but {} has no skills; use `shared`, `em` or `ot`",
                    self.name
                ),
            ));
        }
        Ok(())
    }
}

/// A model-free method of URLB: its reward, the DDPG agent alone, no world model.
const fn urlb(name: &'static str, summary: &'static str, reward: RewardConfig) -> Method {
    Method {
        name,
        summary,
        reward: Some(reward),
        skills: Skills::Agent,
        backbones: &[BackboneKind::None],
        matching: [MatchingConfig::Shared, MatchingConfig::Shared],
        has_skills: false,
        from_scratch_members: None,
        dense: false,
    }
}

/// Every method, in the order the reports list them.
pub const METHODS: &[Method] = &[
    Method {
        name: "midl",
        summary: "MIDL (Algorithm 1): skills Z with Eq. 8, z' with Disagreement",
        reward: Some(RewardConfig::Midl),
        skills: Skills::ZAndExplore,
        backbones: &[BackboneKind::State, BackboneKind::Told],
        // EM on the toy (results/toy/summary.md says why); per-skill matching as the paper's
        // experiments (F.2) on TOLD.
        matching: [MatchingConfig::Em, MatchingConfig::Skill],
        has_skills: true,
        from_scratch_members: None,
        dense: false,
    },
    Method {
        name: "ump",
        summary: "UMP (Section 4.2, D.3): TD-MPC pretrained with Disagreement, one dense model, z' alone",
        reward: Some(RewardConfig::Disagreement),
        skills: Skills::ExploreOnly,
        backbones: &[BackboneKind::State, BackboneKind::Told],
        // One member: the matching has nothing to share out.
        matching: [MatchingConfig::Shared, MatchingConfig::Em],
        has_skills: false,
        from_scratch_members: None,
        dense: true,
    },
    Method {
        name: "ump-moe",
        summary: "UMP with its ensemble as the backbone: gated members trained as a mixture, their disagreement the reward",
        reward: Some(RewardConfig::MemberDisagreement),
        skills: Skills::ExploreOnly,
        backbones: &[BackboneKind::State, BackboneKind::Told],
        // No skills to assign data by: the gated mixture on the toy, EM on TOLD.
        matching: [MatchingConfig::Shared, MatchingConfig::Em],
        has_skills: false,
        from_scratch_members: None,
        dense: false,
    },
    Method {
        name: "euclid",
        summary: "EUCLID (Eq. 16, H.5): per-skill heads, their variance plus the policies' diversity, a new head every quarter",
        reward: Some(RewardConfig::Euclid),
        skills: Skills::Z,
        backbones: &[BackboneKind::State, BackboneKind::Told],
        matching: [MatchingConfig::Skill, MatchingConfig::Skill],
        has_skills: true,
        from_scratch_members: None,
        dense: false,
    },
    Method {
        name: "oracle",
        summary: "the Oracle: TD-MPC from scratch on the task reward, one dynamics model",
        reward: None,
        skills: Skills::ExploreOnly,
        backbones: &[BackboneKind::Told],
        matching: [MatchingConfig::Em, MatchingConfig::Em],
        has_skills: false,
        from_scratch_members: Some(1),
        dense: false,
    },
    urlb(
        "diayn",
        "DIAYN (URLB agent/diayn.py): a skill discriminator's log-likelihood, 16 one-hot skills",
        RewardConfig::Diayn,
    ),
    urlb(
        "aps",
        "APS (URLB agent/aps.py): particle entropy plus successor features, the task vector regressed for finetuning",
        RewardConfig::Aps,
    ),
    urlb(
        "disagreement",
        "Disagreement (URLB agent/disagreement.py): the variance of five forward models",
        RewardConfig::Disagreement,
    ),
    urlb(
        "cic",
        "CIC (cic agent/cic.py): particle entropy of a contrastive transition embedding",
        RewardConfig::Cic,
    ),
    urlb(
        "icm",
        "ICM (URLB agent/icm.py): a forward model's error",
        RewardConfig::Icm,
    ),
    urlb(
        "rnd",
        "RND (URLB agent/rnd.py): a predictor's error against a random network",
        RewardConfig::Rnd,
    ),
    urlb(
        "apt",
        "APT (URLB agent/icm_apt.py): particle entropy of an ICM representation",
        RewardConfig::Apt,
    ),
    urlb(
        "smm",
        "SMM (URLB agent/smm.py): a VAE's and a discriminator's error, 4 one-hot skills",
        RewardConfig::Smm,
    ),
];

/// The row named `name`.
///
/// # Errors
/// [`Error::InvalidConfig`] for `method`, listing the methods.
pub fn find(name: &str) -> Result<&'static Method> {
    METHODS.iter().find(|m| m.name == name).ok_or_else(|| {
        let names: Vec<_> = METHODS.iter().map(|m| m.name).collect();
        Error::config(
            "method",
            format!(
                "`{name}` is not a method; the methods are {}",
                names.join(", ")
            ),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_unique_and_every_method_runs_on_its_backbones_with_its_matching() {
        for (i, m) in METHODS.iter().enumerate() {
            assert!(METHODS[..i].iter().all(|o| o.name != m.name), "{}", m.name);
            for &b in m.backbones {
                m.accepts(b, m.default_matching(b)).unwrap();
            }
            // A model-free method's reward reads no members; every other's needs a model.
            if let Some(r) = m.reward {
                assert_eq!(
                    m.model_free(),
                    !r.reads_members() && m.skills == Skills::Agent,
                    "{}",
                    m.name
                );
            }
            assert_eq!(find(m.name).unwrap().name, m.name);
        }
        let err = find("dqn").unwrap_err().to_string();
        assert_eq!(
            err,
            "config key `method`: `dqn` is not a method; the methods are midl, ump, ump-moe, euclid, oracle, diayn, aps, disagreement, cic, icm, rnd, apt, smm"
        );
    }
}
