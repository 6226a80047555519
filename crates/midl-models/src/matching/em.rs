//! Expectation-maximisation matching (paper G.1): the skill labels are ignored, and each row is
//! shared among the members by its posterior (Eq. 30), on either backbone.

use midl_core::Float;
use serde::{Deserialize, Serialize};

use super::{posterior, Assignment, GateObjective, MatchInput, Matching};
use crate::error::invalid;
use crate::Result;

/// Settings of [`Em`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EmConfig {
    /// Whether the gate's E-step objective is Eq. 29 as written, the reverse divergence
    /// `KL(q_ψ(z|s,a) ‖ p(z|s,a,s',θ))`, or (`false`) the forward one, the cross-entropy
    /// `−Σ_z p(z|s,a,s',θ) log q_ψ(z|s,a)` of the classical EM for mixtures of experts. Default
    /// `true`, the paper's Eq. 29. For deterministic dynamics both have the same minimiser.
    pub reverse_kl: bool,
    /// Updates between two checks for a split-and-merge re-seeding of the members (see
    /// [`Em`]); `0` turns it off. Not in the paper (G.1 has no re-seeding): default `0`, G.1 as
    /// written. The toy's config turns it on (`configs/toy.toml` says with what, and why).
    /// Both backbones read it: on TOLD the latent members are re-seeded alike.
    pub reseed_every: usize,
    /// The net gain, in nats per row of the batch, that a re-seeding must promise: the split
    /// gain of one member minus the merge loss of another, a negative merge loss counted as
    /// zero (see [`Em`]); finite. Default `0.03`, measured on the toy (σ = 0.1, batches of 64):
    /// members that had settled on their winds never showed a split gain above `0.007`, and the
    /// runs stuck with a member between two winds showed `0.04` to `1.6` (`0.2`–`2` per row of
    /// the member itself). The scale is `1/σ²`: with σ = 1/√2 the same members give gains
    /// fifty times smaller.
    pub reseed_min_gain: f64,
    /// How far each copy of a split member is pushed toward its own cluster of the residuals,
    /// as a fraction of the way for a member that predicts a constant offset (a wind); in
    /// `(0, 1]`. Default `0.25`: the copies start visibly apart (for two winds 60° apart about
    /// 7° each) while the mixture changes little, and EM does the rest; the toy's figures in
    /// `results/toy/summary.md` were measured with it (no other value was tried).
    pub reseed_push: f64,
}

impl Default for EmConfig {
    fn default() -> Self {
        Self {
            reverse_kl: true,
            reseed_every: 0,
            reseed_min_gain: 0.03,
            reseed_push: 0.25,
        }
    }
}

impl EmConfig {
    /// Checks every value against its documented range; keys in errors start with `prefix`
    /// (e.g. `matching_settings.em`).
    pub fn validate(&self, prefix: &str) -> Result<()> {
        if !self.reseed_min_gain.is_finite() {
            return Err(invalid(
                &format!("{prefix}.reseed_min_gain"),
                self.reseed_min_gain,
                "must be finite",
            ));
        }
        let p = self.reseed_push;
        if !(p > 0.0 && p <= 1.0) {
            return Err(invalid(
                &format!("{prefix}.reseed_push"),
                p,
                "must lie in (0, 1]",
            ));
        }
        Ok(())
    }
}

/// One EM iteration per update, with gradient steps in place of exact maximisations
/// (generalised EM):
///
/// - E-step: the responsibilities `p(z|s,a,s',θ) = q_θ(s'|s,a,z) q_ψ(z|s,a) / q_{θ,ψ}(s'|s,a)`
///   (Eq. 30) with the members and the gate before this step (`ψ_{k−1}`), held constant: each
///   row's shares `r_iz`, with `ρ_i = 1/n`.
/// - Gate: one step on `mean_i KL(q_ψ(·|s_i,a_i) ‖ p(·|s_i,a_i,s'_i))` (Eq. 29; see
///   [`EmConfig::reverse_kl`]).
/// - M-step: one step of the members on `mean_i Σ_z p(z|s_i,a_i,s'_i) ‖f_θz(s_i,a_i) − s'_i‖²`
///   (Eq. 31 with F.2's squared error for `−log q_θ`); on TOLD, the posterior weights each
///   member's share of the rollout and of the consistency term.
///
/// The batch's skill labels play no part (rows of `z'` included).
///
/// **Split-and-merge re-seeding** (not in the paper; off unless [`EmConfig::reseed_every`] is
/// set), on either backbone. Generalised EM cannot leave a local optimum of the likelihood,
/// such as two members on one wind of the toy while a third sits between two winds. Every
/// `reseed_every` updates (counted by the backbone's update count, so a resumed run checks at
/// the same updates), the update first estimates on its batch, after the idea of SMEM (Ueda,
/// Nakano, Ghahramani & Hinton 2000), how much the likelihood would gain if one member were
/// split in two and how much it would lose if another were merged away. When the net gain
/// reaches [`EmConfig::reseed_min_gain`], the merged member becomes a copy of the split one,
/// the two share its gate weight, and each is pushed a little toward its own part of the data;
/// the update then goes on as usual. The criteria, the step and their sources are in the
/// `reseed` module's docs. Deterministic given the batch and the parameters; works for any
/// member kind. [`MatchingStats::reseeds`](super::MatchingStats::reseeds) counts the
/// re-seedings of an update.
#[derive(Debug)]
pub struct Em {
    cfg: EmConfig,
}

impl Em {
    /// EM matching with `cfg`.
    pub fn new(cfg: &EmConfig) -> Self {
        Self { cfg: cfg.clone() }
    }
}

impl<T: Float> Matching<T> for Em {
    fn name(&self) -> &'static str {
        "em"
    }

    fn assign(&mut self, input: &MatchInput<'_, T>, out: &mut Assignment<T>) -> Result<()> {
        let (n, k) = input.shape()?;
        out.reset(n, k);
        // E-step (Eq. 30), with the members and the gate before this step.
        posterior(input, &mut out.log_posterior, &mut out.responsibilities);
        let inv_n = T::of(1.0 / n.max(1) as f64);
        out.member_weights.fill(inv_n);
        out.gate_weights.fill(inv_n);
        out.gate = if self.cfg.reverse_kl {
            GateObjective::ReverseKl
        } else {
            GateObjective::CrossEntropy
        };
        Ok(())
    }

    fn reseeding(&self) -> Option<&EmConfig> {
        (self.cfg.reseed_every > 0).then_some(&self.cfg)
    }
}

#[cfg(test)]
mod tests {
    use midl_core::rng::Seeds;
    use midl_core::Mat;

    use super::*;
    use crate::testing::{
        fill_quadrant_batch, set_winds, train_on_quadrants, trainer, wind_ensemble, wind_error,
    };
    use crate::{
        Batch, Ensemble, EnsembleConfig, GateConfig, MemberConfig, MlpMemberConfig, OptimConfig,
    };

    const SIGMA: f64 = std::f64::consts::FRAC_1_SQRT_2;

    #[test]
    fn assigns_the_members_one_to_one_to_the_winds_without_skill_labels() {
        // Rows come from the four quadrants at random and all carry skill 0.
        // The winds take a learning rate of 1e-2: with 1e-3, EM needs more steps and can sit
        // longer with two members on one wind.
        let mut ens = wind_ensemble::<f32>(0, SIGMA);
        let optim = OptimConfig {
            member_lr: 1e-2,
            gate_lr: 1e-2,
            ..OptimConfig::default()
        };
        let mut matching = trainer(Em::new(&EmConfig::default()), &optim, &ens);
        let (err, _) = train_on_quadrants(&mut matching, &mut ens, false, 256, 1500, 0);
        assert!(
            err < 0.02,
            "largest wind error {err}, winds {:?}",
            ens.learned_winds()
        );
    }

    #[test]
    fn never_decreases_the_mixture_likelihood_on_a_fixed_batch() {
        for (seed, reverse_kl) in [(3, true), (4, true), (5, false)] {
            let mut ens = wind_ensemble::<f64>(seed, SIGMA);
            let cfg = EmConfig {
                reverse_kl,
                ..EmConfig::default()
            };
            let mut matching = trainer(Em::new(&cfg), &OptimConfig::default(), &ens);
            let mut batch = Batch::zeros(256, 2, 2);
            fill_quadrant_batch(&mut batch, false, &mut Seeds::new(seed).fork("data", 0));
            let mut last = f64::NEG_INFINITY;
            for it in 0..400 {
                let ll = matching.update(&mut ens, &batch).unwrap().log_likelihood;
                assert!(
                    ll >= last - 1e-12 * last.abs(),
                    "seed {seed}: iteration {it} lowered it from {last} to {ll}"
                );
                last = ll;
            }
        }
    }

    /// The toy's σ: a member one quadrant off is 8 nats below the right one.
    const TOY_SIGMA: f64 = 0.1;

    /// A bad optimum plain EM gets stuck in: members 0 and 1 both on the wind of quadrant I,
    /// member 2 at 180°, between the winds of quadrants II and III, member 3 on quadrant IV's.
    const STUCK: [[f64; 2]; 4] = [
        [0.2, 0.2],
        [0.2, 0.2],
        [-0.2 * std::f64::consts::SQRT_2, 0.0],
        [0.2, -0.2],
    ];

    /// `steps` updates of EM on one fixed batch of the four quadrants, from [`STUCK`]; the
    /// wind error at the end and the number of re-seedings.
    fn from_the_bad_optimum(reseed_every: usize, steps: usize) -> (f64, u32, Vec<[f64; 2]>) {
        let mut ens = wind_ensemble::<f32>(7, TOY_SIGMA);
        set_winds(&mut ens, &STUCK);
        let optim = OptimConfig {
            member_lr: 1e-2,
            gate_lr: 1e-2,
            ..OptimConfig::default()
        };
        let cfg = EmConfig {
            reseed_every,
            ..EmConfig::default()
        };
        let mut matching = trainer(Em::new(&cfg), &optim, &ens);
        let mut batch = Batch::zeros(256, 2, 2);
        fill_quadrant_batch(&mut batch, false, &mut Seeds::new(7).fork("data", 0));
        let mut reseeds = 0;
        for _ in 0..steps {
            reseeds += matching.update(&mut ens, &batch).unwrap().reseeds;
        }
        let winds = ens.learned_winds().unwrap();
        (wind_error(&winds).0, reseeds, winds)
    }

    #[test]
    fn plain_em_stays_in_the_bad_optimum_and_reseeding_leaves_it() {
        let (err, reseeds, winds) = from_the_bad_optimum(0, 600);
        assert_eq!(reseeds, 0);
        // Member 2 still sits between the winds of II and III (it started 0.22 from each).
        let dist = |q: usize| {
            let t = crate::testing::WINDS[q];
            ((winds[2][0] - t[0]).powi(2) + (winds[2][1] - t[1]).powi(2)).sqrt()
        };
        assert!(
            dist(1) > 0.15 && dist(2) > 0.15 && err > 0.2,
            "plain EM moved: error {err}, winds {winds:?}"
        );
        let (err, reseeds, winds) = from_the_bad_optimum(50, 600);
        assert!(
            err < 0.02 && reseeds >= 1,
            "with re-seeding: error {err} after {reseeds} re-seedings, winds {winds:?}"
        );
    }

    #[test]
    fn reseeding_never_triggers_when_the_members_match_the_winds() {
        let mut ens = wind_ensemble::<f32>(8, TOY_SIGMA);
        set_winds(&mut ens, &crate::testing::WINDS);
        let cfg = EmConfig {
            reseed_every: 5,
            ..EmConfig::default()
        };
        let mut matching = trainer(Em::new(&cfg), &OptimConfig::default(), &ens);
        let mut batch = Batch::zeros(64, 2, 2);
        let mut rng = Seeds::new(8).fork("data", 0);
        for it in 0..300 {
            fill_quadrant_batch(&mut batch, false, &mut rng);
            let stats = matching.update(&mut ens, &batch).unwrap();
            assert_eq!(stats.reseeds, 0, "re-seeded at update {it}");
        }
        let (err, _) = wind_error(&ens.learned_winds().unwrap());
        assert!(err < 0.02, "{err}");
    }

    #[test]
    fn a_reseeding_copies_the_member_splits_its_gate_weight_and_resets_its_moments() {
        // MLP members, so the copy goes through a member kind other than the wind.
        let cfg = EnsembleConfig {
            member: MemberConfig::Mlp(MlpMemberConfig {
                hidden: vec![8],
                ..MlpMemberConfig::default()
            }),
            gate: GateConfig {
                hidden: vec![8],
                ..GateConfig::default()
            },
            sigma: TOY_SIGMA,
            ..EnsembleConfig::default()
        };
        let mut ens = Ensemble::<f64>::new(&cfg, 2, 2, &Seeds::new(9)).unwrap();
        let em_cfg = EmConfig {
            reseed_every: 0,
            // Any pair qualifies.
            reseed_min_gain: -1e9,
            ..EmConfig::default()
        };
        let mut em = trainer(Em::new(&em_cfg), &OptimConfig::default(), &ens);
        let mut batch = Batch::zeros(64, 2, 2);
        fill_quadrant_batch(&mut batch, false, &mut Seeds::new(9).fork("data", 0));
        for _ in 0..20 {
            em.update(&mut ens, &batch).unwrap();
        }
        let mut lg = Mat::new();
        ens.gate_log_probs(batch.s.as_ref(), batch.a.as_ref(), &mut lg);
        let before: Vec<Mat<f64>> = ens
            .store()
            .ids()
            .map(|id| ens.store().value(id).clone())
            .collect();

        let plan = em
            .reseed_for_test(&mut ens, &batch, em_cfg.reseed_min_gain, 1e-9)
            .unwrap();
        let (k, b) = (plan.split, plan.merge);
        assert_ne!(k, b);

        // Member b is k's copy (up to the push of 1e-9 of the way), every other member as it was.
        for z in 0..4 {
            let source = if z == b { k } else { z };
            for (&id, &src) in ens.members()[z]
                .params()
                .iter()
                .zip(ens.members()[source].params())
            {
                let (now, was) = (ens.store().value(id), &before[src.index()]);
                for c in 0..now.ncols() {
                    for r in 0..now.nrows() {
                        assert!((now[(r, c)] - was[(r, c)]).abs() < 1e-6, "member {z}");
                    }
                }
            }
        }
        // The gate: b and k share k's weight; the others keep theirs, renormalised without b.
        let mut lg2 = Mat::new();
        ens.gate_log_probs(batch.s.as_ref(), batch.a.as_ref(), &mut lg2);
        for i in 0..64 {
            let rest = 1.0 - lg[(i, b)].exp();
            assert!((lg2[(i, k)] - lg2[(i, b)]).abs() < 1e-12);
            assert!((2.0 * lg2[(i, k)].exp() - lg[(i, k)].exp() / rest).abs() < 1e-12);
            for z in (0..4).filter(|&z| z != k && z != b) {
                assert!((lg2[(i, z)].exp() - lg[(i, z)].exp() / rest).abs() < 1e-12);
            }
        }
        // Adam: the copies' moments are zero, the others' are not.
        let [members, gate] = em.optimisers();
        let (_, m, v) = members.state();
        for (j, id) in members.params().iter().enumerate() {
            let copied = [k, b]
                .iter()
                .any(|&z| ens.members()[z].params().contains(id));
            let zero = m[j].norm_l2() == 0.0 && v[j].norm_l2() == 0.0;
            assert_eq!(copied, zero, "{}", ens.store().name(*id));
        }
        let last = *ens.gate().linears().last().unwrap();
        let (_, m, _) = gate.state();
        let w = gate
            .params()
            .iter()
            .position(|&id| id == last.weight)
            .unwrap();
        for z in 0..4 {
            let row: f64 = (0..m[w].ncols()).map(|j| m[w][(z, j)].abs()).sum();
            assert_eq!(row == 0.0, z == k || z == b, "gate unit {z}");
        }
    }

    #[test]
    fn reseeding_settings_out_of_range_are_errors_that_name_the_key() {
        let bad = EmConfig {
            reseed_push: 0.0,
            ..EmConfig::default()
        };
        let msg = bad
            .validate("matching_settings.em")
            .unwrap_err()
            .to_string();
        assert!(
            msg.starts_with("invalid config value `matching_settings.em.reseed_push` = 0"),
            "{msg}"
        );
        let bad = EmConfig {
            reseed_min_gain: f64::NAN,
            ..EmConfig::default()
        };
        let msg = bad.validate("em").unwrap_err().to_string();
        assert!(msg.contains("`em.reseed_min_gain`"), "{msg}");
        let cfg: EmConfig = toml::from_str("reseed_every = 250\n").unwrap();
        assert_eq!(cfg.reseed_every, 250);
        let err = toml::from_str::<EmConfig>("reseed_evry = 250\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("unknown field `reseed_evry`"), "{err}");
    }
}
