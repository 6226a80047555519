//! Pretraining, paper Algorithm 1, for every method on the same loop.
//!
//! Each environment step: draw `z` uniformly from the method's skills at the start of an episode
//! and every `pretrain.skill_every` steps (line 4), act with `π(·|s, z)` and store the transition
//! in `D_z` (line 5). Every `pretrain.update_every` steps, once the replay holds a batch: sample a
//! batch from all sub-buffers, take one matching step of members and gate (line 6, Eq. 9–10 or
//! their G variants), one step of the reward's own learner (EUCLID's discriminator), compute the
//! intrinsic reward of every row (Eq. 8 for skills in `Z`, pure Disagreement for `z'`, lines 7–8;
//! the method's reward for UMP and EUCLID) and take one DDPG step on it.
//!
//! At the end of every episode one row of [`Metrics`] is recorded: the episode's intrinsic return
//! under the current models, the latest losses, and for the toy the gate's accuracy against the
//! true quadrant and the error of the learned winds.
//!
//! All randomness comes from the run's seed through named streams (`env`, `skill`, `act`,
//! `replay`, `update`, `agent`, and the `ensemble` and `reward` sub-trees), so a run is a
//! function of its config; with one thread it is reproducible bit for bit.

use std::time::Instant;

use midl_core::rng::{below, uniform, Rng, Seeds};
use midl_envs::point_mass_wind::quadrant;
use midl_envs::{Env, PointMassWind, TimeLimit};
use midl_models::{Batch, Ensemble, IntrinsicReward, Matching, MatchingStats};
use serde::Serialize;

use crate::ddpg::{Ddpg, DdpgStats};
use crate::eval::{match_winds, WindMatch, RECOVERY_TOLERANCE};
use crate::replay::SkillReplay;
use crate::{Error, ExperimentConfig, Method, Result};

/// One row of `metrics.csv`, recorded at the end of every episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MetricsRow {
    /// Environment steps taken so far.
    pub step: usize,
    /// Episodes finished so far (this row's episode included).
    pub episode: usize,
    /// The skill drawn at the start of the episode (`num_members` is `z'`).
    pub skill: usize,
    /// Sum of the intrinsic reward over the episode's transitions, each with the skill that acted,
    /// under the models at the episode's end.
    pub episode_return: f64,
    /// Mean intrinsic reward of the last update batch (NaN before the first update).
    pub batch_reward: f64,
    /// The matching's member loss at the last update (NaN before the first update).
    pub member_loss: f64,
    /// The matching's gate loss at the last update.
    pub gate_loss: f64,
    /// Mean `log q_{θ,ψ}(s'|s,a)` of the last update batch (Eq. 25).
    pub log_likelihood: f64,
    /// DDPG's critic loss at the last update.
    pub critic_loss: f64,
    /// DDPG's actor loss at the last update.
    pub actor_loss: f64,
    /// Share of the last update batch whose gate-argmax member is the member matched with the
    /// true wind of the row's quadrant (NaN without wind members or before the first update).
    pub gate_accuracy: f64,
    /// Largest distance between a true wind and its matched member (NaN without wind members).
    pub wind_error: f64,
    /// True winds with a matched member within the recovery tolerance (0 without wind members).
    pub winds_recovered: usize,
}

impl MetricsRow {
    /// The CSV header, in field order.
    pub const HEADER: &'static str =
        "step,episode,skill,episode_return,batch_reward,member_loss,gate_loss,\
log_likelihood,critic_loss,actor_loss,gate_accuracy,wind_error,winds_recovered";

    /// The row as CSV; NaN is written as an empty cell.
    pub fn to_csv(&self) -> String {
        let f = |x: f64| {
            if x.is_nan() {
                String::new()
            } else {
                format!("{x}")
            }
        };
        format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{}",
            self.step,
            self.episode,
            self.skill,
            f(self.episode_return),
            f(self.batch_reward),
            f(self.member_loss),
            f(self.gate_loss),
            f(self.log_likelihood),
            f(self.critic_loss),
            f(self.actor_loss),
            f(self.gate_accuracy),
            f(self.wind_error),
            self.winds_recovered,
        )
    }
}

/// The metrics of a run, one row per episode.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Metrics {
    /// The rows in order.
    pub rows: Vec<MetricsRow>,
}

impl Metrics {
    /// The whole table as CSV with a header line.
    pub fn to_csv(&self) -> String {
        let mut out = String::with_capacity(64 * (self.rows.len() + 1));
        out.push_str(MetricsRow::HEADER);
        out.push('\n');
        for row in &self.rows {
            out.push_str(&row.to_csv());
            out.push('\n');
        }
        out
    }
}

/// What a pretraining run produced.
#[derive(Debug)]
pub struct PretrainOutcome {
    /// The trained ensemble.
    pub ensemble: Ensemble,
    /// The trained agent.
    pub agent: Ddpg,
    /// One row per episode.
    pub metrics: Metrics,
    /// The true winds of the environment, quadrants I to IV.
    pub true_winds: [[f64; 2]; 4],
    /// The members' winds at the end, when they are wind members.
    pub learned_winds: Option<Vec<[f64; 2]>>,
    /// How the learned winds match the true ones, when they are wind members.
    pub wind_match: Option<WindMatch>,
    /// For each skill, states it visited (evenly spaced over its sub-buffer): (skill, x, y).
    pub visits: Vec<(usize, f32, f32)>,
    /// Transitions each skill collected, skills `0..=num_members`.
    pub transitions_per_skill: Vec<usize>,
    /// Wall-clock seconds of the run (setup included).
    pub seconds: f64,
}

/// Runs Algorithm 1 as `config` says (see the [module docs](self)). The config must be valid
/// ([`ExperimentConfig::validate`]).
///
/// # Errors
/// A setting that the environment, the ensemble, the matching or the reward refuses; then an
/// environment, model or numerical failure, as [`Error::AtStep`] with the step.
pub fn pretrain(config: &ExperimentConfig) -> Result<PretrainOutcome> {
    pretrain_then(config, || Ok(()))
}

/// [`pretrain`], calling `ready` once every component is built (so every setting has been
/// accepted) and before the first step; an error from `ready` ends the run.
pub(crate) fn pretrain_then(
    config: &ExperimentConfig,
    ready: impl FnOnce() -> Result<()>,
) -> Result<PretrainOutcome> {
    let mut run = Pretrainer::new(config)?;
    ready()?;
    while !run.is_done() {
        run.step()?;
    }
    Ok(run.finish())
}

/// The random streams of the loop, each forked from the run's seed by name.
#[derive(Debug)]
pub(crate) struct Streams {
    pub env: Rng,
    pub skill: Rng,
    pub act: Rng,
    pub replay: Rng,
    pub update: Rng,
    pub relabel: Rng,
}

impl Streams {
    /// The streams' names, in the order of [`Streams::all_mut`].
    pub const NAMES: [&'static str; 6] = ["env", "skill", "act", "replay", "update", "relabel"];

    /// Every stream, in the order of [`Streams::NAMES`].
    pub fn all_mut(&mut self) -> [&mut Rng; 6] {
        [
            &mut self.env,
            &mut self.skill,
            &mut self.act,
            &mut self.replay,
            &mut self.update,
            &mut self.relabel,
        ]
    }
}

/// Algorithm 1 as a state machine: every component and every counter of a run between two
/// environment steps, so that a checkpoint can save it whole ([`crate::checkpoint`]).
pub(crate) struct Pretrainer<'c> {
    pub config: &'c ExperimentConfig,
    start: Instant,
    /// Seconds spent before this process resumed the run (0 for a fresh run).
    pub prior_seconds: f64,
    pub env: TimeLimit<PointMassWind>,
    true_winds: [[f64; 2]; 4],
    pub ensemble: Ensemble,
    pub matching: Box<dyn Matching>,
    pub(crate) reward: Box<dyn IntrinsicReward>,
    skills: Vec<usize>,
    num_skills: usize,
    pub agent: Ddpg,
    pub replay: SkillReplay,
    pub rng: Streams,
    /// The latest update batch (its states and actions feed the gate accuracy).
    pub batch: Batch,
    not_done: Vec<f32>,
    rewards: Vec<f32>,
    gate_log_probs: midl_core::Mat<f32>,
    pub episode: EpisodeLog,
    pub obs: Vec<f64>,
    next_obs: Vec<f64>,
    action: Vec<f64>,
    /// The acting skill.
    pub z: usize,
    /// The skill drawn at the start of the current episode.
    pub episode_skill: usize,
    /// Steps taken in the current episode.
    pub episode_steps: usize,
    /// Episodes finished.
    pub episodes: usize,
    /// Environment steps taken.
    pub steps_done: usize,
    pub last: LastUpdate,
    pub metrics: Metrics,
}

impl<'c> Pretrainer<'c> {
    /// Builds every component of `config`'s run and resets the environment (step 0).
    pub fn new(config: &'c ExperimentConfig) -> Result<Self> {
        let start = Instant::now();
        let seeds = Seeds::new(config.seed);
        let mut env = config.env.make()?;
        let true_winds = env.inner().winds();
        let (ds, da) = (env.obs_dim(), env.action_dim());
        let bound = config.env.action_bound;

        let exec = midl_core::Exec::new(config.threads);
        let mut ensemble = Ensemble::new(&config.ensemble, ds, da, &seeds.child("ensemble"))?;
        ensemble.set_exec(exec);
        let k = ensemble.num_members();
        let matching = config
            .matching
            .build(&config.matching_settings, &ensemble)?;
        let reward = config.method.reward().build(
            &config.reward_settings,
            &ensemble,
            &seeds.child("reward"),
        )?;
        let skills = config.skills();
        let num_skills = k + 1;
        let mut agent = Ddpg::new(
            config.agent.clone(),
            ds,
            da,
            num_skills,
            bound,
            &mut seeds.fork("agent", 0),
        );
        agent.set_exec(exec);
        let p = &config.pretrain;
        let replay = SkillReplay::new(num_skills, p.replay_capacity, ds, da);
        let mut rng = Streams {
            env: seeds.fork("env", 0),
            skill: seeds.fork("skill", 0),
            act: seeds.fork("act", 0),
            replay: seeds.fork("replay", 0),
            update: seeds.fork("update", 0),
            relabel: seeds.fork("relabel", 0),
        };
        let mut obs = vec![0.0; ds];
        env.reset(&mut rng.env, &mut obs)?;
        let z = skills[below(&mut rng.skill, skills.len())];
        Ok(Pretrainer {
            config,
            start,
            prior_seconds: 0.0,
            env,
            true_winds,
            ensemble,
            matching,
            reward,
            skills,
            num_skills,
            agent,
            replay,
            rng,
            batch: Batch::zeros(p.batch_size, ds, da),
            not_done: vec![0.0f32; p.batch_size],
            rewards: vec![0.0f32; p.batch_size],
            gate_log_probs: midl_core::Mat::new(),
            episode: EpisodeLog::new(config.env.episode_length, ds, da),
            obs,
            next_obs: vec![0.0; ds],
            action: vec![0.0; da],
            z,
            episode_skill: z,
            episode_steps: 0,
            episodes: 0,
            steps_done: 0,
            last: LastUpdate::default(),
            metrics: Metrics::default(),
        })
    }

    /// Whether every step of the config has been taken.
    pub fn is_done(&self) -> bool {
        self.steps_done >= self.config.steps
    }

    /// Takes one environment step, with its update; returns whether it ended an episode (whose
    /// row is then the last of [`Pretrainer::metrics`]).
    pub fn step(&mut self) -> Result<bool> {
        let step = self.steps_done;
        let at = |e: Error| Error::AtStep {
            step: step + 1,
            source: Box::new(e),
        };
        let p = &self.config.pretrain;
        let bound = self.config.env.action_bound;
        if self.episode_steps > 0 && self.episode_steps.is_multiple_of(p.skill_every) {
            self.z = self.skills[below(&mut self.rng.skill, self.skills.len())];
        }
        let z = self.z;
        if step < p.seed_steps {
            for a in &mut self.action {
                *a = uniform(&mut self.rng.act, -bound, bound);
            }
        } else {
            self.agent
                .act(&self.obs, z, true, &mut self.rng.act, &mut self.action);
        }
        let outcome = self
            .env
            .step(&self.action, &mut self.next_obs)
            .map_err(|e| at(e.into()))?;
        self.replay.push(
            z,
            &self.obs,
            &self.action,
            &self.next_obs,
            outcome.terminated,
        );
        self.episode
            .push(z, &self.obs, &self.action, &self.next_obs);
        self.episode_steps += 1;

        if self.replay.len() >= p.batch_size && (step + 1).is_multiple_of(p.update_every) {
            let (batch, last) = (&mut self.batch, &mut self.last);
            self.replay
                .sample(&mut self.rng.replay, batch, &mut self.not_done);
            last.matching = self
                .matching
                .update(&mut self.ensemble, batch)
                .map_err(|e| at(e.into()))?;
            self.reward.update(batch).map_err(|e| at(e.into()))?;
            relabel(batch, &self.skills, p.relabel_skills, &mut self.rng.relabel);
            self.reward
                .reward(&self.ensemble, batch, &mut self.rewards)
                .map_err(|e| at(e.into()))?;
            last.ddpg = self
                .agent
                .update(batch, &self.rewards, &self.not_done, &mut self.rng.update)
                .map_err(at)?;
            last.batch_reward =
                self.rewards.iter().map(|&r| f64::from(r)).sum::<f64>() / self.rewards.len() as f64;
            last.updated = true;
        }

        self.steps_done += 1;
        if !outcome.done() {
            self.obs.copy_from_slice(&self.next_obs);
            return Ok(false);
        }
        self.episodes += 1;
        let episode_return = self
            .episode
            .intrinsic_return(&self.ensemble, self.reward.as_mut())
            .map_err(at)?;
        let winds = self.ensemble.learned_winds();
        let wm = winds
            .as_ref()
            .map(|w| match_winds(&self.true_winds, w, RECOVERY_TOLERANCE));
        let last = &self.last;
        let gate_accuracy = match (&wm, last.updated) {
            (Some(m), true) => {
                self.ensemble.gate_log_probs(
                    self.batch.s.as_ref(),
                    self.batch.a.as_ref(),
                    &mut self.gate_log_probs,
                );
                gate_accuracy(&self.batch, &self.gate_log_probs, m)
            }
            _ => f64::NAN,
        };
        let nan_unless = |x: f64| if last.updated { x } else { f64::NAN };
        self.metrics.rows.push(MetricsRow {
            step: step + 1,
            episode: self.episodes,
            skill: self.episode_skill,
            episode_return,
            batch_reward: nan_unless(last.batch_reward),
            member_loss: nan_unless(last.matching.member_loss),
            gate_loss: nan_unless(last.matching.gate_loss),
            log_likelihood: nan_unless(last.matching.log_likelihood),
            critic_loss: nan_unless(f64::from(last.ddpg.critic_loss)),
            actor_loss: nan_unless(f64::from(last.ddpg.actor_loss)),
            gate_accuracy,
            wind_error: wm.as_ref().map_or(f64::NAN, |m| m.max_distance),
            winds_recovered: wm.as_ref().map_or(0, |m| m.recovered_count),
        });
        self.env
            .reset(&mut self.rng.env, &mut self.obs)
            .map_err(|e| at(e.into()))?;
        self.z = self.skills[below(&mut self.rng.skill, self.skills.len())];
        self.episode_skill = self.z;
        self.episode_steps = 0;
        self.episode.clear();
        Ok(true)
    }

    /// Seconds of the run so far, those before a resume included.
    pub fn seconds(&self) -> f64 {
        self.prior_seconds + self.start.elapsed().as_secs_f64()
    }

    /// The outcome of the finished run.
    pub fn finish(self) -> PretrainOutcome {
        let seconds = self.seconds();
        let (ds, p) = (self.replay.dims().0, &self.config.pretrain);
        let learned_winds = self.ensemble.learned_winds();
        let wind_match = learned_winds
            .as_ref()
            .map(|w| match_winds(&self.true_winds, w, RECOVERY_TOLERANCE));
        let mut visits = Vec::new();
        for skill in 0..self.num_skills {
            let states = self.replay.states_of(skill);
            let n = states.len() / ds;
            let keep = p.visits_per_skill.min(n);
            for j in 0..keep {
                // Evenly spaced, ending at the most recent state.
                let i = n - 1 - (j * n) / keep.max(1);
                visits.push((skill, states[i * ds], states[i * ds + 1]));
            }
        }
        let transitions_per_skill = (0..self.num_skills)
            .map(|s| self.replay.len_of(s))
            .collect();
        PretrainOutcome {
            ensemble: self.ensemble,
            agent: self.agent,
            metrics: self.metrics,
            true_winds: self.true_winds,
            learned_winds,
            wind_match,
            visits,
            transitions_per_skill,
            seconds,
        }
    }
}

/// Statistics of the latest update.
#[derive(Debug, Default)]
pub(crate) struct LastUpdate {
    pub updated: bool,
    pub matching: MatchingStats,
    pub ddpg: DdpgStats,
    pub batch_reward: f64,
}

/// The transitions of the current episode, for its intrinsic return.
#[derive(Debug)]
pub(crate) struct EpisodeLog {
    /// The transitions in rows `0..len`.
    pub batch: Batch,
    rewards: Vec<f32>,
    /// Transitions of the episode so far.
    pub len: usize,
}

impl EpisodeLog {
    fn new(capacity: usize, ds: usize, da: usize) -> Self {
        Self {
            batch: Batch::zeros(capacity, ds, da),
            rewards: vec![0.0; capacity],
            len: 0,
        }
    }

    fn push(&mut self, z: usize, s: &[f64], a: &[f64], s_next: &[f64]) {
        if self.len == self.batch.len() {
            // Episodes longer than the time limit cannot happen; grow anyway rather than drop.
            let (n, ds, da) = (self.len, self.batch.state_dim(), self.batch.action_dim());
            let mut bigger = Batch::zeros(2 * n.max(1), ds, da);
            bigger
                .s
                .as_mut()
                .subrows_mut(0, n)
                .copy_from(self.batch.s.as_ref());
            bigger
                .a
                .as_mut()
                .subrows_mut(0, n)
                .copy_from(self.batch.a.as_ref());
            bigger
                .s_next
                .as_mut()
                .subrows_mut(0, n)
                .copy_from(self.batch.s_next.as_ref());
            bigger.z[..n].copy_from_slice(&self.batch.z);
            self.batch = bigger;
            self.rewards.resize(2 * n.max(1), 0.0);
        }
        let i = self.len;
        for (j, (&sj, &nj)) in s.iter().zip(s_next).enumerate() {
            self.batch.s[(i, j)] = sj as f32;
            self.batch.s_next[(i, j)] = nj as f32;
        }
        for (j, &aj) in a.iter().enumerate() {
            self.batch.a[(i, j)] = aj as f32;
        }
        self.batch.z[i] = z;
        self.len += 1;
    }

    fn clear(&mut self) {
        self.len = 0;
    }

    /// Σ of the intrinsic reward over the episode's transitions.
    fn intrinsic_return(
        &mut self,
        ensemble: &Ensemble,
        reward: &mut dyn midl_models::IntrinsicReward,
    ) -> Result<f64> {
        let n = self.len;
        let view = Batch {
            s: self.batch.s.as_ref().subrows(0, n).to_owned(),
            a: self.batch.a.as_ref().subrows(0, n).to_owned(),
            s_next: self.batch.s_next.as_ref().subrows(0, n).to_owned(),
            z: self.batch.z[..n].to_vec(),
        };
        reward.reward(ensemble, &view, &mut self.rewards[..n])?;
        Ok(self.rewards[..n].iter().map(|&r| f64::from(r)).sum())
    }
}

/// Gives each row of `batch`, with probability `fraction`, a skill drawn uniformly from `skills`
/// in place of the one that collected it (for the policy update only).
fn relabel(batch: &mut Batch, skills: &[usize], fraction: f64, rng: &mut midl_core::rng::Rng) {
    if fraction <= 0.0 {
        return;
    }
    for z in &mut batch.z {
        if fraction >= 1.0 || midl_core::rng::unit_f64(rng) < fraction {
            *z = skills[below(rng, skills.len())];
        }
    }
}

/// Share of `batch`'s rows whose gate-argmax member is the one matched with their quadrant.
fn gate_accuracy(batch: &Batch, gate_log_probs: &midl_core::Mat<f32>, m: &WindMatch) -> f64 {
    let n = batch.len();
    let mut correct = 0usize;
    for i in 0..n {
        let q = quadrant([f64::from(batch.s[(i, 0)]), f64::from(batch.s[(i, 1)])]);
        let mut best = 0;
        for k in 1..gate_log_probs.ncols() {
            if gate_log_probs[(i, k)] > gate_log_probs[(i, best)] {
                best = k;
            }
        }
        if m.member_of_wind[q] == Some(best) {
            correct += 1;
        }
    }
    correct as f64 / n.max(1) as f64
}

/// Which skills the method's policy uses, by name, for reports.
pub fn describe_skills(method: Method, num_members: usize) -> String {
    match method {
        Method::Ump => "z' only".to_owned(),
        Method::Euclid => format!("{num_members} skills, no z'"),
        Method::Midl => format!("{num_members} skills and z'"),
    }
}
