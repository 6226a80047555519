//! Checkpoints of a latent run, in the layout and with the atomic replacement of the toy's
//! ([`crate::checkpoint`]): `DIR/checkpoint/tensors.safetensors` and `state.json`.
//!
//! A latent run checkpoints at the end of the first episode that finishes at least
//! `checkpoint_every` environment steps after the previous checkpoint (or the start), after the
//! next episode's reset, when the planner holds no warm start and the skill policies' and
//! TOLD's scratch buffers are all overwritten before they are read again. So a checkpoint holds:
//!
//! - tensors: TOLD's online and target parameters (`told.*`, `told_target.*`) and its two Adam
//!   states (`told_model_opt.*`, `told_pi_opt.*`); for MIDL's pretraining the skill policies'
//!   actor, critic, target critic and their Adam states (`actor.*`, ...); the whole replay ring
//!   (`replay.obs`, `replay.next_obs`, `replay.actions`, `replay.rewards`);
//! - `state.json`: the resolved config, the phase, the pretraining folder a finetuning run came
//!   from, every counter, every random stream's position, the environment's state after the
//!   reset and its observation, the acting skill, the replay's labels and counters, the
//!   optimisers' step counts, the last losses, the rows so far and the byte length of
//!   `metrics.csv` that holds them; every float as its IEEE-754 bits.

use std::collections::BTreeMap;
use std::path::Path;

use midl_core::checkpoint::load_tensors;
use midl_core::rng::RngState;
use midl_core::Mat;
use midl_models::ToldLosses;
use serde::{Deserialize, Serialize};

use super::replay::RawReplay;
use super::train::{LatentRow, LatentTrainer, Phase, Streams};
use crate::checkpoint::{
    bad, begin_write, capture_env, capture_streams, finish_write, mat_of, push_store, read_state,
    restore_env, restore_streams, Reader, TENSORS,
};
use crate::Result;

/// The layout version; a checkpoint of another version is refused.
const FORMAT: u32 = 1;

/// `state.json` of a latent checkpoint.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct LatentState {
    format: u32,
    config: String,
    phase: String,
    env_steps: usize,
    agent_steps: u64,
    episodes: usize,
    skill: usize,
    checkpointed_at: usize,
    rng: BTreeMap<String, RngState>,
    env_state: Vec<u64>,
    obs: Vec<u64>,
    replay_skills: Vec<usize>,
    replay_episodes: Vec<u64>,
    replay_terminated: Vec<bool>,
    replay_counters: [usize; 4],
    told_updates: u64,
    /// Step counts of TOLD's model and policy Adams, and the skill actor's and critic's.
    optimiser_steps: [u64; 4],
    last_losses: [u64; 8],
    last_skill_reward: u64,
    rows: Vec<[u64; 14]>,
    metrics_bytes: u64,
    seconds: u64,
}

fn losses_bits(l: &ToldLosses) -> [u64; 8] {
    [
        l.consistency,
        l.reward,
        l.value,
        l.gate,
        l.total,
        l.pi,
        l.grad_norm,
        l.pi_grad_norm,
    ]
    .map(f64::to_bits)
}

fn losses_from_bits(b: &[u64; 8]) -> ToldLosses {
    let f = b.map(f64::from_bits);
    ToldLosses {
        consistency: f[0],
        reward: f[1],
        value: f[2],
        gate: f[3],
        total: f[4],
        pi: f[5],
        grad_norm: f[6],
        pi_grad_norm: f[7],
        // Not in the checkpoint's rows: no metric reads them.
        log_likelihood: f64::NAN,
        reseeds: 0,
    }
}

fn row_bits(r: &LatentRow) -> [u64; 14] {
    let l = losses_bits(&r.losses);
    [
        r.step as u64,
        r.episode as u64,
        r.skill.map_or(u64::MAX, |z| z as u64),
        r.episode_return.to_bits(),
        r.intrinsic.to_bits(),
        l[0],
        l[1],
        l[2],
        l[3],
        l[4],
        l[5],
        l[6],
        l[7],
        r.skill_reward.to_bits(),
    ]
}

fn row_from_bits(b: &[u64; 14]) -> LatentRow {
    let mut l = [0u64; 8];
    l.copy_from_slice(&b[5..13]);
    LatentRow {
        step: b[0] as usize,
        episode: b[1] as usize,
        skill: (b[2] != u64::MAX).then_some(b[2] as usize),
        episode_return: f64::from_bits(b[3]),
        intrinsic: f64::from_bits(b[4]),
        losses: losses_from_bits(&l),
        skill_reward: f64::from_bits(b[13]),
    }
}

fn phase_name(p: Phase) -> &'static str {
    match p {
        Phase::Pretrain => "pretrain",
        Phase::Finetune => "finetune",
    }
}

impl LatentTrainer {
    /// Writes the checkpoint into the run folder `run` atomically; `metrics_bytes` is the length
    /// of `metrics.csv` with every row so far.
    pub(crate) fn save_checkpoint(&mut self, run: &Path, metrics_bytes: u64) -> Result<()> {
        let tmp = begin_write(run)?;
        self.checkpointed_at = self.env_steps;

        let mut tensors: Vec<(String, Mat<f32>)> = Vec::new();
        push_store(&mut tensors, "told", self.told.store());
        push_store(&mut tensors, "told_target", self.told.target_store());
        let (model_opt, pi_opt) = self.told.optimizers();
        let mut steps = [model_opt.step_count(), pi_opt.step_count(), 0, 0];
        push_store(
            &mut tensors,
            "told_model_opt",
            &model_opt.export_state(self.told.store()),
        );
        push_store(
            &mut tensors,
            "told_pi_opt",
            &pi_opt.export_state(self.told.store()),
        );
        if let Some(agent) = &mut self.agent {
            let a = agent.learned_state_mut();
            steps[2] = a.actor_opt.step_count();
            steps[3] = a.critic_opt.step_count();
            push_store(&mut tensors, "actor", a.actor);
            push_store(
                &mut tensors,
                "actor_opt",
                &a.actor_opt.export_state(a.actor),
            );
            push_store(&mut tensors, "critic", a.critic);
            push_store(&mut tensors, "critic_target", a.critic_target);
            push_store(
                &mut tensors,
                "critic_opt",
                &a.critic_opt.export_state(a.critic),
            );
        }
        let raw = self.replay.raw();
        let (cap, o, ad) = self.replay.dims();
        tensors.push(("replay.obs".into(), mat_of(&raw.obs, cap, o)));
        tensors.push(("replay.next_obs".into(), mat_of(&raw.next_obs, cap, o)));
        tensors.push(("replay.actions".into(), mat_of(&raw.actions, cap, ad)));
        tensors.push(("replay.rewards".into(), mat_of(&raw.rewards, 1, cap)));
        let (env_state, obs) = capture_env(self.env.as_ref(), &self.obs);
        let rng = capture_streams(&Streams::NAMES, self.rng.all_mut());
        let state = LatentState {
            format: FORMAT,
            config: self.config.to_toml(),
            phase: phase_name(self.phase).into(),
            env_steps: self.env_steps,
            agent_steps: self.agent_steps,
            episodes: self.episodes,
            skill: self.skill,
            checkpointed_at: self.checkpointed_at,
            rng,
            env_state,
            obs,
            replay_skills: raw.skills,
            replay_episodes: raw.episodes,
            replay_terminated: raw.terminated,
            replay_counters: raw.counters,
            told_updates: self.told.updates(),
            optimiser_steps: steps,
            last_losses: losses_bits(&self.last_losses),
            last_skill_reward: self.last_skill_reward.to_bits(),
            rows: self.rows.iter().map(row_bits).collect(),
            metrics_bytes,
            seconds: self.seconds().to_bits(),
        };
        let json = serde_json::to_vec(&state).expect("a checkpoint state serialises");
        finish_write(run, &tmp, &tensors, &json)
    }

    /// Restores the run from the checkpoint folder `dir`; returns the byte length of
    /// `metrics.csv` at the checkpoint. The trainer must have been built from the config and
    /// phase the checkpoint was written with.
    pub(crate) fn restore_checkpoint(&mut self, dir: &Path) -> Result<u64> {
        let (st, state_path) = read_state(dir, |st: &LatentState| st.format, FORMAT)?;
        if st.config != self.config.to_toml() || st.phase != phase_name(self.phase) {
            return Err(bad(
                &state_path,
                "the checkpoint was written by a run of another config than config.toml",
            ));
        }
        let (cap, _, _) = self.replay.dims();
        let fits = st.env_steps <= self.config.steps
            && st.env_state.len() == self.env.state_dim()
            && st.obs.len() == self.obs.len()
            && st.replay_skills.len() == cap
            && st.rows.len() == st.episodes
            && self.skills.contains(&st.skill);
        if !fits {
            return Err(bad(
                &state_path,
                "its counters or sizes do not fit this run",
            ));
        }

        let tensor_path = dir.join(TENSORS);
        let (tensors, _) = load_tensors::<f32>(&tensor_path)?;
        let mut r = Reader {
            path: &tensor_path,
            tensors,
        };
        r.store("told", self.told.store_mut())?;
        r.store("told_target", self.told.target_store_mut())?;
        let [ms, ps, as_, cs] = st.optimiser_steps;
        let params = self.told.store().clone();
        {
            let (model_opt, pi_opt) = self.told.optimizers_mut();
            r.adam("told_model_opt", model_opt, &params, ms)?;
            r.adam("told_pi_opt", pi_opt, &params, ps)?;
        }
        self.told.set_updates(st.told_updates);
        if let Some(agent) = &mut self.agent {
            let a = agent.learned_state_mut();
            r.store("actor", a.actor)?;
            r.adam("actor_opt", a.actor_opt, a.actor, as_)?;
            r.store("critic", a.critic)?;
            r.store("critic_target", a.critic_target)?;
            r.adam("critic_opt", a.critic_opt, a.critic, cs)?;
        }
        let (cap, o, ad) = self.replay.dims();
        let raw = RawReplay {
            obs: r.take_vec("replay.obs", cap, o)?,
            next_obs: r.take_vec("replay.next_obs", cap, o)?,
            actions: r.take_vec("replay.actions", cap, ad)?,
            rewards: r.take_vec("replay.rewards", 1, cap)?,
            skills: st.replay_skills,
            episodes: st.replay_episodes,
            terminated: st.replay_terminated,
            counters: st.replay_counters,
        };
        self.replay
            .restore_raw(raw)
            .map_err(|reason| bad(&tensor_path, reason))?;
        r.finish()?;

        restore_env(self.env.as_mut(), &mut self.obs, &st.env_state, &st.obs)?;
        restore_streams(&Streams::NAMES, self.rng.all_mut(), &st.rng, &state_path)?;
        if let Some(p) = &mut self.planner {
            midl_plan::Planner::reset(p);
        }
        self.env_steps = st.env_steps;
        self.agent_steps = st.agent_steps;
        self.episodes = st.episodes;
        self.skill = st.skill;
        self.checkpointed_at = st.checkpointed_at;
        self.last_losses = losses_from_bits(&st.last_losses);
        self.last_skill_reward = f64::from_bits(st.last_skill_reward);
        self.rows = st.rows.iter().map(row_from_bits).collect();
        self.episode_return = 0.0;
        self.intrinsic_sum = 0.0;
        self.intrinsic_count = 0;
        self.prior_seconds = f64::from_bits(st.seconds);
        Ok(st.metrics_bytes)
    }
}
