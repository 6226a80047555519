//! Evaluations that a domain adds to a run's metrics and result: one row of [`EVALUATIONS`]
//! per domain that has one. The quadrant-wind toy's is wind recovery (paper Section 4.1,
//! Table 1): the members' learned winds (the backbone's, or for UMP its Disagreement
//! ensemble's) matched one-to-one with the true ones
//! ([`crate::match_winds`]), the gate's accuracy against the true quadrant, and the quadrant
//! each skill's data ends in (Figure 2).

use midl_envs::point_mass_wind::quadrant;
use midl_envs::PointMassWindConfig;
use midl_models::{Backbone, Batch, TransitionScores};
use serde_json::{json, Map, Value};

use crate::config::RunConfig;
use crate::eval::{match_winds, RECOVERY_TOLERANCE};
use crate::replay::Replay;
use crate::{Error, Result};

/// What an evaluation sees of a run at the end of an episode and at its end.
#[derive(Debug)]
pub struct EvalContext<'a> {
    /// The backbone (scoring is a mutable operation: it reuses buffers).
    pub backbone: &'a mut dyn Backbone,
    /// The replay.
    pub replay: &'a Replay,
    /// The skills that act.
    pub skills: &'a [usize],
    /// The skill policies' latest batch, if they have updated.
    pub batch: Option<&'a Batch>,
    /// The winds of the reward's own ensemble, when it has wind members (UMP's Disagreement
    /// ensemble on the toy, the four models of Table 1); `None` to read the backbone's.
    pub winds: Option<Vec<[f64; 2]>>,
}

/// A domain's evaluation; see the [module docs](self).
pub trait Evaluation: std::fmt::Debug + Send {
    /// The columns it adds to `metrics.csv`.
    fn columns(&self) -> &'static [&'static str];

    /// Its columns' values at the end of an episode.
    fn row(&mut self, ctx: &mut EvalContext<'_>) -> Vec<f64>;

    /// Its fields of `result.json` at the end of the run.
    fn result(&mut self, ctx: &mut EvalContext<'_>) -> Map<String, Value>;
}

/// A constructor of a domain's evaluation from the run's config.
type Build = fn(&RunConfig) -> Result<Box<dyn Evaluation>>;

/// The domains with an evaluation, by name.
pub const EVALUATIONS: &[(&str, Build)] = &[("point_mass_wind", Winds::build)];

/// The evaluation of `config`'s domain, if it has one.
///
/// # Errors
/// A domain option the evaluation cannot read.
pub fn for_domain(config: &RunConfig) -> Result<Option<Box<dyn Evaluation>>> {
    EVALUATIONS
        .iter()
        .find(|(name, _)| *name == config.env.domain)
        .map(|(_, build)| build(config))
        .transpose()
}

/// Wind recovery on the quadrant-wind toy.
#[derive(Debug)]
pub struct Winds {
    true_winds: [[f64; 2]; 4],
    scores: TransitionScores,
}

impl Winds {
    fn build(config: &RunConfig) -> Result<Box<dyn Evaluation>> {
        let env: PointMassWindConfig = toml::Value::Table(config.env.options.clone())
            .try_into()
            .map_err(|e| Error::config("env", format!("the toy's options: {e}")))?;
        Ok(Box::new(Winds {
            true_winds: env.winds,
            scores: TransitionScores::new(),
        }))
    }

    /// The share of `batch`'s rows whose gate-argmax member is the one matched with the true
    /// wind of their quadrant; NaN without wind members.
    fn gate_accuracy(
        &mut self,
        backbone: &mut dyn Backbone,
        batch: &Batch,
        member_of_wind: &[Option<usize>],
    ) -> f64 {
        backbone.score(
            batch.s.as_ref(),
            batch.a.as_ref(),
            batch.s_next.as_ref(),
            &mut self.scores,
        );
        let g = &self.scores.gate_log_probs;
        let n = batch.len();
        let correct = (0..n)
            .filter(|&i| {
                let q = quadrant([f64::from(batch.s[(i, 0)]), f64::from(batch.s[(i, 1)])]);
                let best = (0..g.ncols())
                    .max_by(|&a, &b| g[(i, a)].total_cmp(&g[(i, b)]))
                    .expect("at least one member");
                member_of_wind[q] == Some(best)
            })
            .count();
        correct as f64 / n.max(1) as f64
    }
}

impl Evaluation for Winds {
    fn columns(&self) -> &'static [&'static str] {
        &["gate_accuracy", "wind_error", "winds_recovered"]
    }

    fn row(&mut self, ctx: &mut EvalContext<'_>) -> Vec<f64> {
        let from_reward = ctx.winds.is_some();
        let Some(learned) = ctx.winds.clone().or_else(|| ctx.backbone.learned_winds()) else {
            return vec![f64::NAN, f64::NAN, 0.0];
        };
        let m = match_winds(&self.true_winds, &learned, RECOVERY_TOLERANCE);
        // The gate routes among the backbone's members; a reward's ensemble has none.
        let accuracy = match ctx.batch {
            Some(batch) if !from_reward => {
                self.gate_accuracy(ctx.backbone, batch, &m.member_of_wind)
            }
            _ => f64::NAN,
        };
        vec![accuracy, m.max_distance, m.recovered_count as f64]
    }

    fn result(&mut self, ctx: &mut EvalContext<'_>) -> Map<String, Value> {
        let from_reward = ctx.winds.is_some();
        let learned = ctx.winds.clone().or_else(|| ctx.backbone.learned_winds());
        let m = learned
            .as_ref()
            .map(|l| match_winds(&self.true_winds, l, RECOVERY_TOLERANCE));
        let accuracy = match (ctx.batch, &m) {
            (Some(batch), Some(m)) if !from_reward => {
                Some(self.gate_accuracy(ctx.backbone, batch, &m.member_of_wind))
            }
            _ => None,
        };
        let k = ctx.backbone.num_members();
        let quadrants: Vec<Option<usize>> = ctx
            .skills
            .iter()
            .map(|&z| majority_quadrant(&ctx.replay.states_of(z, 2)))
            .collect();
        let mut held: Vec<usize> = ctx
            .skills
            .iter()
            .zip(&quadrants)
            .filter(|&(&z, _)| z < k)
            .filter_map(|(_, &q)| q)
            .collect();
        held.sort_unstable();
        held.dedup();
        let obj = json!({
            "true_winds": self.true_winds,
            "learned_winds": learned,
            "member_of_wind": m.as_ref().map_or_else(|| vec![None; 4], |m| m.member_of_wind.clone()),
            "wind_distance": m.as_ref().map_or_else(|| vec![None; 4], |m| {
                m.distance.iter().map(|&d| d.is_finite().then_some(d)).collect()
            }),
            "winds_recovered": m.as_ref().map_or(0, |m| m.recovered_count),
            "recovered": m.as_ref().is_some_and(|m| m.recovered),
            "gate_accuracy": accuracy.filter(|a| a.is_finite()),
            "skill_quadrants": quadrants,
            "distinct_skill_quadrants": held.len(),
        });
        match obj {
            Value::Object(map) => map,
            _ => unreachable!("a JSON object"),
        }
    }
}

/// The quadrant holding most of `states` (each at least two features), the lower quadrant on a
/// tie, `None` without states.
fn majority_quadrant(states: &[Vec<f32>]) -> Option<usize> {
    let mut counts = [0usize; 4];
    for s in states {
        counts[quadrant([f64::from(s[0]), f64::from(s[1])])] += 1;
    }
    let best = (0..4).max_by_key(|&q| (counts[q], std::cmp::Reverse(q)))?;
    (counts[best] > 0).then_some(best)
}
