//! The two loops of a latent run: [`LatentTrainer`] steps pretraining (Algorithm 1) or
//! finetuning (Algorithm 2, and the Oracle) one agent step at a time.

use std::time::Instant;

use midl_core::rng::{below, uniform, Rng, Seeds};
use midl_core::Mat;
use midl_envs::Env;
use midl_models::{Batch, SequenceBatch, Told, ToldLosses, TransitionScores, WorldModel};
use midl_plan::{Mode, Mppi, Planner};

use super::config::{LatentConfig, LatentMethod};
use super::replay::SequenceReplay;
use crate::ddpg::{Ddpg, DdpgStats};
use crate::{Error, Result};

/// Which algorithm a [`LatentTrainer`] runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Algorithm 1 on the reward-free task.
    Pretrain,
    /// Algorithm 2 (or the Oracle) on a task reward.
    Finetune,
}

/// One row of a latent run's `metrics.csv`, written at the end of each training episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatentRow {
    /// Environment steps done at the end of the episode.
    pub step: usize,
    /// Episodes done, this one included.
    pub episode: usize,
    /// The skill that acted (pretraining; `z' = |Z|`), or `None` when finetuning.
    pub skill: Option<usize>,
    /// Σ of the task reward over the episode (0 for the reward-free task).
    pub episode_return: f64,
    /// Mean over the episode's updates of the intrinsic reward TOLD's reward head fitted
    /// (pretraining: Disagreement); NaN before the first update and when finetuning.
    pub intrinsic: f64,
    /// The last update's losses (NaN before the first update).
    pub losses: ToldLosses,
    /// Mean Eq. 8 reward of the skill policies' last batch (MIDL pretraining; NaN otherwise).
    pub skill_reward: f64,
}

impl LatentRow {
    /// The CSV header, in [`to_csv`](Self::to_csv)'s column order.
    pub const HEADER: &'static str = "step,episode,skill,episode_return,intrinsic,consistency,\
reward_loss,value_loss,gate_loss,pi_loss,skill_reward";

    /// The row as CSV (no newline); NaN as an empty field.
    pub fn to_csv(&self) -> String {
        let f = |v: f64| {
            if v.is_finite() {
                format!("{v}")
            } else {
                String::new()
            }
        };
        let l = &self.losses;
        format!(
            "{},{},{},{},{},{},{},{},{},{},{}",
            self.step,
            self.episode,
            self.skill.map_or_else(String::new, |z| z.to_string()),
            f(self.episode_return),
            f(self.intrinsic),
            f(l.consistency),
            f(l.reward),
            f(l.value),
            f(l.gate),
            f(l.pi),
            f(self.skill_reward)
        )
    }
}

const NAN_LOSSES: ToldLosses = ToldLosses {
    consistency: f64::NAN,
    reward: f64::NAN,
    value: f64::NAN,
    gate: f64::NAN,
    total: f64::NAN,
    pi: f64::NAN,
    grad_norm: f64::NAN,
    pi_grad_norm: f64::NAN,
};

/// The named random streams of a latent run, each forked from the run's seed.
#[derive(Debug)]
pub(super) struct Streams {
    pub(super) env: Rng,
    pub(super) act: Rng,
    pub(super) skill: Rng,
    pub(super) replay: Rng,
    pub(super) update: Rng,
    pub(super) plan: Rng,
    pub(super) relabel: Rng,
    pub(super) agent: Rng,
    pub(super) eval: Rng,
}

impl Streams {
    /// The streams' names, in [`all_mut`](Self::all_mut)'s order.
    pub(super) const NAMES: [&'static str; 9] = [
        "env", "act", "skill", "replay", "update", "plan", "relabel", "agent", "eval",
    ];

    /// Every stream, in [`NAMES`](Self::NAMES)' order.
    pub(super) fn all_mut(&mut self) -> [&mut Rng; 9] {
        [
            &mut self.env,
            &mut self.act,
            &mut self.skill,
            &mut self.replay,
            &mut self.update,
            &mut self.plan,
            &mut self.relabel,
            &mut self.agent,
            &mut self.eval,
        ]
    }

    fn new(seeds: &Seeds) -> Self {
        let f = |name| seeds.fork(name, 0);
        Streams {
            env: f("env"),
            act: f("act"),
            skill: f("skill"),
            replay: f("replay"),
            update: f("update"),
            plan: f("plan"),
            relabel: f("relabel"),
            agent: f("agent"),
            eval: f("eval"),
        }
    }
}

/// Pretraining or finetuning on TOLD, stepped by the caller ([`step`](Self::step) until
/// [`is_done`](Self::is_done)). See the [module docs](super) for what each phase does.
#[derive(Debug)]
pub struct LatentTrainer {
    pub(super) phase: Phase,
    pub(super) method: LatentMethod,
    pub(super) config: LatentConfig,
    pub(super) env: Box<dyn Env>,
    pub(super) told: Told,
    /// MIDL's skill policies `π(a|s, z)`, `z ∈ Z` (pretraining only).
    pub(super) agent: Option<Ddpg>,
    pub(super) planner: Option<Mppi>,
    pub(super) replay: SequenceReplay,
    pub(super) rng: Streams,
    /// The skills an episode can draw: `Z ∪ {z'}` for MIDL, `{z'}` for UMP (`z' = |Z|`).
    pub(super) skills: Vec<usize>,
    // The agent's state.
    pub(super) obs: Vec<f64>,
    pub(super) next_obs: Vec<f64>,
    pub(super) action: Vec<f64>,
    pub(super) action32: Vec<f32>,
    pub(super) latent: Mat<f32>,
    pub(super) latent_vec: Vec<f32>,
    pub(super) obs_row: Mat<f32>,
    pub(super) action_row: Mat<f32>,
    pub(super) skill: usize,
    pub(super) env_steps: usize,
    pub(super) agent_steps: u64,
    pub(super) episodes: usize,
    pub(super) episode_return: f64,
    pub(super) intrinsic_sum: f64,
    pub(super) intrinsic_count: usize,
    pub(super) last_losses: ToldLosses,
    pub(super) last_skill_reward: f64,
    // Update buffers.
    pub(super) seq: SequenceBatch,
    pub(super) scores: TransitionScores,
    pub(super) transitions: Batch,
    pub(super) not_done: Vec<f32>,
    pub(super) skill_rewards: Vec<f32>,
    pub(super) rows: Vec<LatentRow>,
    pub(super) started: Instant,
    /// Seconds of the run before a resume.
    pub(super) prior_seconds: f64,
    /// The environment step of the last checkpoint (0 before the first).
    pub(super) checkpointed_at: usize,
}

impl LatentTrainer {
    /// Builds the loop of `phase` for `method` on `told` (already holding any pretrained
    /// weights). `told` must have been built for the env's observation and action sizes.
    ///
    /// # Errors
    /// A config error naming the key (an env whose actions are not in `[-1, 1]`, the Oracle
    /// asked to pretrain).
    pub fn new(
        config: &LatentConfig,
        phase: Phase,
        method: LatentMethod,
        mut told: Told,
    ) -> Result<Self> {
        config.validate()?;
        told.set_exec(midl_core::Exec::new(config.threads));
        let env = config.env.make()?;
        let spec = env.spec().clone();
        let (obs_dim, action_dim) = (spec.observation.dim(), spec.action.dim());
        if spec.action.low.iter().any(|&l| l != -1.0) || spec.action.high.iter().any(|&h| h != 1.0)
        {
            return Err(Error::config(
                "env.domain",
                format!("{}'s actions are not in [-1, 1]", spec.name),
            ));
        }
        if phase == Phase::Pretrain && method == LatentMethod::Oracle {
            return Err(Error::config(
                "method",
                "the Oracle is TD-MPC on the task reward: it has no pretraining",
            ));
        }
        let seeds = Seeds::new(config.seed);
        let k = told.num_members();
        let skills = match (phase, method) {
            (Phase::Pretrain, LatentMethod::Midl) => (0..=k).collect(),
            _ => vec![k],
        };
        if phase == Phase::Pretrain && method == LatentMethod::Midl && k < 2 {
            return Err(Error::config(
                "told.num_members",
                "MIDL needs at least two members, one per skill",
            ));
        }
        let agent = (phase == Phase::Pretrain && method == LatentMethod::Midl).then(|| {
            let mut agent = Ddpg::new(
                config.pretrain.agent.clone(),
                obs_dim,
                action_dim,
                k,
                1.0,
                &mut seeds.fork("agent_init", 0),
            );
            agent.set_exec(told.exec());
            agent
        });
        let planner = match phase {
            Phase::Finetune => Some(
                Mppi::new(config.plan.clone(), told.latent_dim(), action_dim)
                    .map_err(|e| Error::config("plan", e.to_string()))?,
            ),
            Phase::Pretrain => None,
        };
        let (h, b, nb) = (
            config.told.horizon,
            config.train.batch_size,
            config.pretrain.agent_batch_size,
        );
        Ok(LatentTrainer {
            phase,
            method,
            config: config.clone(),
            env,
            agent,
            planner,
            replay: SequenceReplay::new(config.train.replay_capacity, obs_dim, action_dim),
            rng: Streams::new(&seeds),
            skills,
            obs: vec![0.0; obs_dim],
            next_obs: vec![0.0; obs_dim],
            action: vec![0.0; action_dim],
            action32: vec![0.0; action_dim],
            latent: Mat::zeros(1, told.latent_dim()),
            latent_vec: vec![0.0; told.latent_dim()],
            obs_row: Mat::zeros(1, obs_dim),
            action_row: Mat::zeros(1, action_dim),
            told,
            skill: k,
            env_steps: 0,
            agent_steps: 0,
            episodes: 0,
            episode_return: 0.0,
            intrinsic_sum: 0.0,
            intrinsic_count: 0,
            last_losses: NAN_LOSSES,
            last_skill_reward: f64::NAN,
            seq: SequenceBatch::zeros(h, b, obs_dim, action_dim),
            scores: TransitionScores::default(),
            transitions: Batch::zeros(nb, obs_dim, action_dim),
            not_done: vec![1.0; nb],
            skill_rewards: vec![0.0; nb],
            rows: Vec::new(),
            started: Instant::now(),
            prior_seconds: 0.0,
            checkpointed_at: 0,
        })
        .and_then(|mut t| {
            t.begin_episode()?;
            Ok(t)
        })
    }

    /// Whether the run has done its environment steps (it then stops at the end of the
    /// episode under way, so every row is a whole episode).
    pub fn is_done(&self) -> bool {
        self.env_steps >= self.config.steps
    }

    /// Environment steps the run is to do (`steps` of the config).
    pub fn total_steps(&self) -> usize {
        self.config.steps
    }

    /// Environment steps done.
    pub fn env_steps(&self) -> usize {
        self.env_steps
    }

    /// The rows written so far, one per finished episode.
    pub fn rows(&self) -> &[LatentRow] {
        &self.rows
    }

    /// The model.
    pub fn told(&self) -> &Told {
        &self.told
    }

    /// The model, taken out at the end of the run.
    pub fn into_told(self) -> Told {
        self.told
    }

    /// Seconds of training so far (those before a resume included).
    pub fn seconds(&self) -> f64 {
        self.prior_seconds + self.started.elapsed().as_secs_f64()
    }

    /// Whether a checkpoint is due now: checkpoints are on, the episode just ended (the next
    /// one reset), and `checkpoint_every` steps passed since the last.
    pub(crate) fn checkpoint_due(&self) -> bool {
        let every = self.config.checkpoint_every;
        every > 0 && !self.is_done() && self.env_steps - self.checkpointed_at >= every
    }

    fn begin_episode(&mut self) -> Result<()> {
        self.env.reset(&mut self.rng.env, &mut self.obs)?;
        self.skill = self.skills[below(&mut self.rng.skill, self.skills.len())];
        if let Some(p) = &mut self.planner {
            p.reset();
        }
        self.episode_return = 0.0;
        self.intrinsic_sum = 0.0;
        self.intrinsic_count = 0;
        Ok(())
    }

    fn encode_obs(&mut self, obs: &[f64]) {
        for (j, &x) in obs.iter().enumerate() {
            self.obs_row[(0, j)] = x as f32;
        }
        self.told
            .encode(self.obs_row.as_ref(), self.latent.as_mut());
    }

    /// Chooses the action of the current step into `self.action`.
    fn act(&mut self) -> Result<()> {
        if self.env_steps < self.config.train.seed_steps {
            for a in &mut self.action {
                *a = uniform(&mut self.rng.act, -1.0, 1.0);
            }
            return Ok(());
        }
        let k = self.told.num_members();
        match self.phase {
            Phase::Pretrain if self.skill < k => {
                let agent = self
                    .agent
                    .as_mut()
                    .expect("MIDL pretraining has skill policies");
                let obs = std::mem::take(&mut self.obs);
                agent.act(&obs, self.skill, true, &mut self.rng.act, &mut self.action);
                self.obs = obs;
            }
            Phase::Pretrain => {
                // z' acts by TOLD's policy with TD-MPC's exploration std.
                let obs = std::mem::take(&mut self.obs);
                self.encode_obs(&obs);
                self.obs = obs;
                let std = self.config.schedules.std_at(self.agent_steps);
                self.told.pi(
                    self.latent.as_ref(),
                    std,
                    self.action_row.as_mut(),
                    &mut self.rng.act,
                );
                for (j, dst) in self.action.iter_mut().enumerate() {
                    *dst = f64::from(self.action_row[(0, j)]);
                }
            }
            Phase::Finetune => {
                let obs = std::mem::take(&mut self.obs);
                let planned = self.plan(&obs, Mode::Train);
                self.obs = obs;
                planned?;
            }
        }
        if self.action.iter().any(|a| !a.is_finite()) {
            return Err(Error::NonFinite { what: "action" });
        }
        Ok(())
    }

    /// Plans from `obs` by MPPI over TOLD (TD-MPC's schedules at the current agent step)
    /// into `self.action`: in [`Mode::Train`] with exploration noise from the `plan` stream,
    /// in [`Mode::Eval`] without, from the `eval` stream.
    fn plan(&mut self, obs: &[f64], mode: Mode) -> Result<()> {
        self.encode_obs(obs);
        let planner = self.planner.as_mut().expect("finetuning plans");
        self.config
            .schedules
            .apply(planner, self.agent_steps)
            .map_err(|e| Error::config("schedules", e.to_string()))?;
        for (j, z) in self.latent_vec.iter_mut().enumerate() {
            *z = self.latent[(0, j)];
        }
        let rng = match mode {
            Mode::Train => &mut self.rng.plan,
            Mode::Eval => &mut self.rng.eval,
        };
        planner
            .plan(
                &self.latent_vec,
                &mut self.told,
                rng,
                mode,
                &mut self.action32,
            )
            .map_err(|e| Error::config("plan", e.to_string()))?;
        for (dst, &a) in self.action.iter_mut().zip(&self.action32) {
            *dst = f64::from(a);
        }
        Ok(())
    }

    /// One TOLD update on windows from the replay; pretraining relabels their rewards with
    /// the latent Disagreement (Eq. 13) that `z'`'s policy maximises.
    fn update_told(&mut self) -> Result<()> {
        self.replay
            .sample_sequences(&mut self.rng.replay, &mut self.seq);
        if self.phase == Phase::Pretrain {
            let (b, h) = (self.seq.batch_size(), self.config.told.horizon);
            let obs = self.seq.obs.as_ref();
            self.told.score_transitions(
                obs.subrows(0, h * b),
                self.seq.actions.as_ref(),
                obs.subrows(b, h * b),
                &mut self.scores,
            );
            self.seq.rewards.copy_from_slice(&self.scores.disagreement);
            let mean = self
                .scores
                .disagreement
                .iter()
                .map(|&r| f64::from(r))
                .sum::<f64>()
                / self.scores.disagreement.len() as f64;
            self.intrinsic_sum += mean;
            self.intrinsic_count += 1;
        }
        self.last_losses = self.told.update(&self.seq, &mut self.rng.update)?;
        if !self.last_losses.total.is_finite() {
            return Err(Error::NonFinite { what: "TOLD loss" });
        }
        Ok(())
    }

    /// One DDPG step of the skill policies on Eq. 8 in latent space:
    /// `log q(z'|z, a, k=z) − log Σ_k q(z'|z, a, k) q_ψ(k|z, a) + β · Var`.
    fn update_skills(&mut self) -> Result<DdpgStats> {
        let k = self.told.num_members();
        self.replay.sample_transitions(
            &mut self.rng.replay,
            &mut self.transitions,
            &mut self.not_done,
        );
        if self.config.pretrain.relabel_skills {
            for z in &mut self.transitions.z {
                *z = below(&mut self.rng.relabel, k);
            }
        } else {
            for z in &mut self.transitions.z {
                if *z >= k {
                    *z = below(&mut self.rng.relabel, k);
                }
            }
        }
        self.told.score_transitions(
            self.transitions.s.as_ref(),
            self.transitions.a.as_ref(),
            self.transitions.s_next.as_ref(),
            &mut self.scores,
        );
        let beta = self.config.pretrain.beta as f32;
        let s = &self.scores;
        for (i, r) in self.skill_rewards.iter_mut().enumerate() {
            let max = (0..k).fold(f32::NEG_INFINITY, |m, j| {
                m.max(s.log_likelihood[(i, j)] + s.log_gate[(i, j)])
            });
            let lse = max
                + (0..k)
                    .map(|j| (s.log_likelihood[(i, j)] + s.log_gate[(i, j)] - max).exp())
                    .sum::<f32>()
                    .ln();
            *r = s.log_likelihood[(i, self.transitions.z[i])] - lse + beta * s.disagreement[i];
        }
        if self.skill_rewards.iter().any(|r| !r.is_finite()) {
            return Err(Error::NonFinite {
                what: "intrinsic reward",
            });
        }
        self.last_skill_reward = self
            .skill_rewards
            .iter()
            .map(|&r| f64::from(r))
            .sum::<f64>()
            / self.skill_rewards.len() as f64;
        let agent = self
            .agent
            .as_mut()
            .expect("MIDL pretraining has skill policies");
        agent.update(
            &self.transitions,
            &self.skill_rewards,
            &self.not_done,
            &mut self.rng.agent,
        )
    }

    /// One agent step: act, step the env, store, update. Returns the row of an episode that
    /// ended with this step.
    ///
    /// # Errors
    /// A non-finite action, loss or reward, or an env failure, with the step.
    pub fn step(&mut self) -> Result<Option<LatentRow>> {
        let at = |step: usize| {
            move |e: Error| Error::AtStep {
                step,
                source: Box::new(e),
            }
        };
        let step = self.env_steps;
        self.act().map_err(at(step))?;
        let outcome = self
            .env
            .step(&self.action, &mut self.next_obs)
            .map_err(|e| at(step)(e.into()))?;
        self.env_steps += self.config.env.action_repeat;
        self.agent_steps += 1;
        self.episode_return += outcome.reward;
        self.replay.push(
            self.episodes as u64,
            self.skill,
            &self.obs,
            &self.action,
            outcome.reward,
            &self.next_obs,
            outcome.terminated,
        );
        let h = self.config.told.horizon;
        if self.env_steps > self.config.train.seed_steps && self.replay.can_sample(h) {
            for _ in 0..self.config.train.updates_per_step {
                self.update_told().map_err(at(step))?;
            }
            if self.agent.is_some()
                && self
                    .agent_steps
                    .is_multiple_of(self.config.pretrain.agent_update_every as u64)
            {
                self.update_skills().map_err(at(step))?;
            }
        }
        if !outcome.done() {
            std::mem::swap(&mut self.obs, &mut self.next_obs);
            return Ok(None);
        }
        self.episodes += 1;
        let row = LatentRow {
            step: self.env_steps,
            episode: self.episodes,
            skill: (self.phase == Phase::Pretrain).then_some(self.skill),
            episode_return: self.episode_return,
            intrinsic: if self.intrinsic_count > 0 {
                self.intrinsic_sum / self.intrinsic_count as f64
            } else {
                f64::NAN
            },
            losses: self.last_losses,
            skill_reward: self.last_skill_reward,
        };
        self.rows.push(row);
        if !self.is_done() {
            self.begin_episode().map_err(at(step))?;
        }
        Ok(Some(row))
    }

    /// Whether this run pretrains or finetunes.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The method.
    pub fn method(&self) -> LatentMethod {
        self.method
    }

    /// Runs `episodes` evaluation episodes with the planner in [`Mode::Eval`] (no exploration
    /// noise, TD-MPC's `eval_mode`) on a fresh copy of the env, and returns their returns.
    /// Nothing is stored or updated.
    ///
    /// # Errors
    /// An env or planner failure.
    pub fn evaluate(&mut self, episodes: usize) -> Result<Vec<f64>> {
        let mut env = self.config.env.make()?;
        let mut returns = Vec::with_capacity(episodes);
        let mut obs = vec![0.0; self.obs.len()];
        let mut next = vec![0.0; self.obs.len()];
        for _ in 0..episodes {
            env.reset(&mut self.rng.eval, &mut obs)?;
            self.planner.as_mut().expect("finetuning plans").reset();
            let mut ret = 0.0;
            loop {
                self.plan(&obs, Mode::Eval)?;
                let outcome = env.step(&self.action, &mut next)?;
                ret += outcome.reward;
                std::mem::swap(&mut obs, &mut next);
                if outcome.done() {
                    break;
                }
            }
            returns.push(ret);
        }
        Ok(returns)
    }
}
