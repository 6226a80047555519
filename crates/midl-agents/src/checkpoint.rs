//! Checkpoints of a run: everything a resume needs, written atomically as a whole.
//!
//! A run checkpoints at the end of the first episode that finishes at least `checkpoint_every`
//! environment steps after the previous checkpoint (or the start), after the next episode's
//! reset: the planner then holds no warm start, the episode's log is empty, and every scratch
//! buffer is overwritten before it is read again. A checkpoint is the folder `DIR/checkpoint/`
//! with three files:
//!
//! - `tensors.safetensors` (midl-core's layout, all `f32`): the backbone's learned state
//!   (`backbone.*`: its stores and optimisers, as its [`Backbone::snapshot`] names them), the
//!   agent's (`agent.*`) and the reward's own learners' (`reward.*`, as its
//!   `IntrinsicReward::snapshot` names them), every replay ring (`replay.{skill}.*`) and the
//!   agent's latest batch (`transitions.*`);
//! - `state.json`: [`State`], every field named: the resolved config it belongs to, the phase,
//!   the counters, every random stream's position, the environment's state and observation,
//!   the current skill vector and the finetuning skill trials,
//!   the replay rings' labels and counters, the snapshot's counters, the latest updates'
//!   statistics, the metrics rows so far and the byte length of `metrics.csv` that holds them,
//!   and the kinds of CPU the run has computed on ([`crate::cpu`]). Every float is stored as its
//!   IEEE-754 bits, so nothing is rounded on the way and NaN survives.
//! - `manifest.json`, written last: the run's id (a hash of its resolved config), the phase, the
//!   step, and the size and SHA-256 of the other two ([`crate::manifest`]). A resume checks
//!   them all first, so a flipped bit, an edited counter, or a file of another run or step is
//!   refused naming the file instead of loading.
//!
//! Writing goes to `DIR/checkpoint.tmp/`, each file flushed to disk, the folder too; then the
//! previous `checkpoint/` is renamed to `checkpoint.old/`, the new one renamed into place and the
//! old one removed. A kill at any moment leaves either `checkpoint/` or, between the two renames,
//! `checkpoint.old/` complete: [`latest`] picks whichever exists, and a leftover
//! `checkpoint.tmp/` is never read. A truncated or mismatched file is one error naming it.
//!
//! [`Backbone::snapshot`]: midl_models::Backbone::snapshot

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use midl_core::checkpoint::{load_tensors, save_tensors, Metadata};
use midl_core::rng::RngState;
use midl_core::snapshot::Snapshot;
use midl_models::UpdateStats;
use serde::{Deserialize, Serialize};

use crate::cpu::CpuKind;
use crate::manifest::{run_id, Manifest};
use crate::replay::RingState;
use crate::trainer::{Last, Row, Streams, Trainer};
use crate::{Error, Result};

/// The checkpoint folder inside a run's folder.
pub const DIR: &str = "checkpoint";
/// Where a checkpoint is written before it replaces [`DIR`].
const TMP_DIR: &str = "checkpoint.tmp";
/// Where the previous checkpoint waits while the new one is renamed into place.
const OLD_DIR: &str = "checkpoint.old";
/// The tensors of a checkpoint.
const TENSORS: &str = "tensors.safetensors";
/// The rest of a checkpoint.
const STATE: &str = "state.json";
/// The version of the layout; a checkpoint of another version is refused.
const FORMAT: u32 = 5;

/// Floats as their IEEE-754 bits in JSON.
mod bits {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(x: &f64, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_u64(x.to_bits())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        u64::deserialize(d).map(f64::from_bits)
    }

    /// A list of floats as their bits.
    pub mod list {
        use serde::{Deserialize, Deserializer, Serialize, Serializer};

        pub fn serialize<S: Serializer>(x: &[f64], s: S) -> Result<S::Ok, S::Error> {
            x.iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>()
                .serialize(s)
        }

        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
            Ok(Vec::<u64>::deserialize(d)?
                .into_iter()
                .map(f64::from_bits)
                .collect())
        }
    }
}

/// [`UpdateStats`] with named fields.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct StatsState {
    #[serde(with = "bits")]
    member_loss: f64,
    #[serde(with = "bits")]
    gate_loss: f64,
    #[serde(with = "bits")]
    log_likelihood: f64,
    #[serde(with = "bits")]
    reward_loss: f64,
    #[serde(with = "bits")]
    value_loss: f64,
    #[serde(with = "bits")]
    pi_loss: f64,
    #[serde(with = "bits")]
    total: f64,
    reseeds: usize,
}

impl From<UpdateStats> for StatsState {
    fn from(u: UpdateStats) -> Self {
        Self {
            member_loss: u.member_loss,
            gate_loss: u.gate_loss,
            log_likelihood: u.log_likelihood,
            reward_loss: u.reward_loss,
            value_loss: u.value_loss,
            pi_loss: u.pi_loss,
            total: u.total,
            reseeds: u.reseeds,
        }
    }
}

impl From<StatsState> for UpdateStats {
    fn from(u: StatsState) -> Self {
        Self {
            member_loss: u.member_loss,
            gate_loss: u.gate_loss,
            log_likelihood: u.log_likelihood,
            reward_loss: u.reward_loss,
            value_loss: u.value_loss,
            pi_loss: u.pi_loss,
            total: u.total,
            reseeds: u.reseeds,
        }
    }
}

/// The skill policies' last step, with named fields.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct AgentStats {
    critic_loss: f32,
    actor_loss: f32,
    target_q: f32,
}

/// A metrics row with named fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RowState {
    step: usize,
    episode: usize,
    skill: Option<usize>,
    #[serde(with = "bits")]
    episode_return: f64,
    #[serde(with = "bits")]
    intrinsic_return: f64,
    update: StatsState,
    #[serde(with = "bits")]
    critic_loss: f64,
    #[serde(with = "bits")]
    actor_loss: f64,
    #[serde(with = "bits")]
    skill_reward: f64,
    #[serde(with = "bits::list")]
    extra: Vec<f64>,
}

impl From<&Row> for RowState {
    fn from(r: &Row) -> Self {
        Self {
            step: r.step,
            episode: r.episode,
            skill: r.skill,
            episode_return: r.episode_return,
            intrinsic_return: r.intrinsic_return,
            update: r.update.into(),
            critic_loss: r.critic_loss,
            actor_loss: r.actor_loss,
            skill_reward: r.skill_reward,
            extra: r.extra.clone(),
        }
    }
}

impl From<RowState> for Row {
    fn from(r: RowState) -> Self {
        Self {
            step: r.step,
            episode: r.episode,
            skill: r.skill,
            episode_return: r.episode_return,
            intrinsic_return: r.intrinsic_return,
            update: r.update.into(),
            critic_loss: r.critic_loss,
            actor_loss: r.actor_loss,
            skill_reward: r.skill_reward,
            extra: r.extra,
        }
    }
}

/// `state.json`: everything of a checkpoint that is not a tensor; see the [module docs](self).
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct State {
    format: u32,
    /// The resolved config (`config.toml`) of the run that wrote it.
    config: String,
    phase: String,
    env_steps: usize,
    agent_steps: u64,
    episodes: usize,
    skill: usize,
    episode_skill: usize,
    episode_agent_steps: usize,
    checkpointed_at: usize,
    rng: BTreeMap<String, RngState>,
    #[serde(with = "bits::list")]
    env_state: Vec<f64>,
    #[serde(with = "bits::list")]
    obs: Vec<f64>,
    /// The skill vector's `f32` bits.
    skill_vector: Vec<u32>,
    /// The finetuning trials' returns, as bits.
    skill_returns: Vec<Option<u64>>,
    replay: Vec<RingState>,
    /// The snapshot's counters (optimiser steps, update counts), by name.
    counters: BTreeMap<String, u64>,
    /// The skill policies' latest batch's skills (its tensors are `transitions.*`).
    transitions_skills: Vec<usize>,
    last_update: StatsState,
    last_agent: Option<AgentStats>,
    #[serde(with = "bits")]
    last_skill_reward: f64,
    rows: Vec<RowState>,
    /// Bytes of `metrics.csv` (header included) holding exactly these rows.
    metrics_bytes: u64,
    #[serde(with = "bits")]
    seconds: f64,
    /// The kinds of CPU the run has computed on, oldest first ([`crate::cpu`]).
    cpus: Vec<CpuKind>,
}

/// The newest complete checkpoint in the run folder `run`, if any (see the module docs).
pub fn latest(run: &Path) -> Option<PathBuf> {
    [DIR, OLD_DIR]
        .iter()
        .map(|d| run.join(d))
        .find(|p| p.join(STATE).is_file())
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error::Io {
        path: path.to_owned(),
        source,
    }
}

fn bad(path: &Path, reason: impl Into<String>) -> Error {
    Error::Checkpoint {
        path: path.to_owned(),
        reason: reason.into(),
    }
}

/// Fsyncs a folder, so that the renames and files inside it are on disk.
fn sync_dir(path: &Path) -> Result<()> {
    fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(io(path))
}

impl Trainer {
    /// Writes the checkpoint into the run folder `run` atomically (see the module docs);
    /// `metrics_bytes` is the length of `metrics.csv` with every row so far.
    pub(crate) fn save_checkpoint(&mut self, run: &Path, metrics_bytes: u64) -> Result<()> {
        let tmp = run.join(TMP_DIR);
        if tmp.exists() {
            fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
        }
        fs::create_dir(&tmp).map_err(io(&tmp))?;
        // A checkpoint that cannot be written whole (a full disk) leaves no folder behind.
        if let Err(err) = self.write_checkpoint(&tmp, metrics_bytes) {
            let _ = fs::remove_dir_all(&tmp);
            return Err(err);
        }
        let (dir, old) = (run.join(DIR), run.join(OLD_DIR));
        // Without `checkpoint/` (a kill between the renames of the previous write), the
        // complete `checkpoint.old/` stays until the new one is in place.
        if dir.exists() {
            if old.exists() {
                fs::remove_dir_all(&old).map_err(io(&old))?;
            }
            fs::rename(&dir, &old).map_err(io(&dir))?;
        }
        fs::rename(&tmp, &dir).map_err(io(&dir))?;
        sync_dir(run)?;
        if old.exists() {
            fs::remove_dir_all(&old).map_err(io(&old))?;
        }
        Ok(())
    }

    /// Writes the files of a checkpoint into the folder `tmp`, flushed to disk.
    fn write_checkpoint(&mut self, tmp: &Path, metrics_bytes: u64) -> Result<()> {
        self.checkpointed_at = self.env_steps;

        let mut snap = Snapshot::new();
        snap.absorb("backbone", self.backbone.snapshot());
        if let Some(agent) = &self.agent {
            snap.absorb("agent", agent.snapshot());
        }
        if let Some(reward) = self.reward.as_ref() {
            snap.absorb("reward", reward.snapshot());
        }
        let replay = self.replay.save(&mut snap);
        let t = &self.transitions;
        snap.put("transitions.s", t.s.clone());
        snap.put("transitions.a", t.a.clone());
        snap.put("transitions.s_next", t.s_next.clone());
        if t.skill_dim() > 0 {
            snap.put("transitions.skill", t.skill.clone());
        }
        snap.put(
            "transitions.discount",
            midl_core::Mat::from_fn(1, self.discounts.len(), |_, j| self.discounts[j]),
        );
        let mut env_state = vec![0.0; self.env.state_dim()];
        self.env.state(&mut env_state);
        let rng = Streams::NAMES
            .iter()
            .zip(self.rng.all_mut())
            .map(|(n, r)| (n.to_string(), RngState::capture(r)))
            .collect();
        let state = State {
            format: FORMAT,
            config: self.config.to_toml(),
            phase: self.phase.name().into(),
            env_steps: self.env_steps,
            agent_steps: self.agent_steps,
            episodes: self.episodes,
            skill: self.skill,
            episode_skill: self.episode_skill,
            episode_agent_steps: self.episode_agent_steps,
            checkpointed_at: self.checkpointed_at,
            rng,
            env_state,
            obs: self.obs.clone(),
            skill_vector: self.skill_vec.iter().map(|x| x.to_bits()).collect(),
            skill_returns: self
                .skill_returns
                .iter()
                .map(|r| r.map(f64::to_bits))
                .collect(),
            replay,
            counters: std::mem::take(&mut snap.counters),
            transitions_skills: self.transitions.z.clone(),
            last_update: self.last.update.into(),
            last_agent: self.last.agent.map(|a| AgentStats {
                critic_loss: a.critic_loss,
                actor_loss: a.actor_loss,
                target_q: a.target_q,
            }),
            last_skill_reward: self.last.skill_reward,
            rows: self.rows.iter().map(RowState::from).collect(),
            metrics_bytes,
            seconds: self.seconds(),
            cpus: self.cpus.clone(),
        };
        let refs: Vec<(&str, _)> = snap
            .tensors
            .iter()
            .map(|(n, m)| (n.as_str(), m.as_ref()))
            .collect();
        save_tensors(tmp.join(TENSORS), &refs, &Metadata::new())?;
        let json = serde_json::to_vec(&state).expect("a checkpoint state serialises");
        let tmp_dir = crate::RunDir::create(tmp)?;
        tmp_dir.write(STATE, &json)?;
        Manifest::write(
            &tmp_dir,
            &[TENSORS.to_owned(), STATE.to_owned()],
            run_id(&state.config),
            self.phase.name(),
            self.env_steps,
        )?;
        sync_dir(tmp)
    }

    /// Restores the run from the checkpoint folder `dir`; returns the byte length of
    /// `metrics.csv` at the checkpoint. The trainer must have been built from the config and
    /// phase the checkpoint was written with. A resume on another kind of CPU than the
    /// checkpoint's says so on stderr (and the run's result in `cpu_note`).
    pub(crate) fn restore_checkpoint(&mut self, dir: &Path) -> Result<u64> {
        let config = self.config.to_toml();
        let manifest = Manifest::verify(dir, Some(&run_id(&config)), Some(self.phase.name()))?;
        for name in [TENSORS, STATE] {
            if !manifest.lists(name) {
                return Err(bad(
                    &dir.join(crate::manifest::FILE),
                    format!("it does not list {name}"),
                ));
            }
        }
        let state_path = dir.join(STATE);
        let text = fs::read(&state_path).map_err(io(&state_path))?;
        let st: State = serde_json::from_slice(&text)
            .map_err(|e| bad(&state_path, format!("not a complete checkpoint state: {e}")))?;
        if st.format != FORMAT {
            return Err(bad(
                &state_path,
                format!("checkpoint format {} (this midl reads {FORMAT})", st.format),
            ));
        }
        if st.env_steps != manifest.step {
            return Err(bad(
                &state_path,
                format!(
                    "it is of step {}, its manifest of step {}",
                    st.env_steps, manifest.step
                ),
            ));
        }
        if st.config != config || st.phase != self.phase.name() {
            return Err(bad(
                &state_path,
                "the checkpoint was written by a run of another config than config.toml",
            ));
        }
        let fits = st.env_steps <= self.total_steps()
            && st.env_state.len() == self.env.state_dim()
            && st.obs.len() == self.obs.len()
            && st.rows.len() == st.episodes
            && st.transitions_skills.len() == self.transitions.len()
            && st.skill_vector.len() == self.skill_vec.len()
            && st.skill_returns.len() == self.skill_returns.len()
            && self.skills.contains(&st.skill)
            && self.skills.contains(&st.episode_skill);
        if !fits {
            return Err(bad(
                &state_path,
                "its counters or sizes do not fit this run",
            ));
        }

        let tensor_path = dir.join(TENSORS);
        let (tensors, _) = load_tensors::<f32>(&tensor_path)?;
        let mut snap = Snapshot {
            tensors,
            counters: st.counters,
        };
        let named = |e: midl_core::snapshot::SnapshotError| bad(&tensor_path, e.0);
        let mut part = snap.split_off("backbone");
        self.backbone.restore(&mut part).map_err(named)?;
        part.finish().map_err(named)?;
        if let Some(agent) = &mut self.agent {
            let mut part = snap.split_off("agent");
            agent.restore(&mut part).map_err(named)?;
            part.finish().map_err(named)?;
        }
        if let Some(reward) = self.reward.as_mut() {
            let mut part = snap.split_off("reward");
            reward.restore(&mut part).map_err(named)?;
            part.finish().map_err(named)?;
        }
        self.replay
            .restore(&mut snap, st.replay)
            .map_err(|reason| bad(&tensor_path, reason))?;
        let (n, ds, da, dk) = (
            self.transitions.len(),
            self.transitions.state_dim(),
            self.transitions.action_dim(),
            self.transitions.skill_dim(),
        );
        self.transitions.s = snap.take("transitions.s", (n, ds)).map_err(named)?;
        self.transitions.a = snap.take("transitions.a", (n, da)).map_err(named)?;
        self.transitions.s_next = snap.take("transitions.s_next", (n, ds)).map_err(named)?;
        if dk > 0 {
            self.transitions.skill = snap.take("transitions.skill", (n, dk)).map_err(named)?;
        }
        let d = snap.take("transitions.discount", (1, n)).map_err(named)?;
        for (j, v) in self.discounts.iter_mut().enumerate() {
            *v = d[(0, j)];
        }
        self.transitions.z = st.transitions_skills;
        snap.finish().map_err(named)?;

        self.env.set_state(&st.env_state)?;
        self.obs.copy_from_slice(&st.obs);
        for (v, b) in self.skill_vec.iter_mut().zip(&st.skill_vector) {
            *v = f32::from_bits(*b);
        }
        self.skill_returns = st
            .skill_returns
            .iter()
            .map(|r| r.map(f64::from_bits))
            .collect();
        for (name, rng) in Streams::NAMES.iter().zip(self.rng.all_mut()) {
            let s = st
                .rng
                .get(*name)
                .ok_or_else(|| bad(&state_path, format!("random stream `{name}` is missing")))?;
            *rng = s.restore();
        }
        if let Some(p) = &mut self.planner {
            p.reset();
        }
        self.env_steps = st.env_steps;
        self.agent_steps = st.agent_steps;
        self.episodes = st.episodes;
        self.skill = st.skill;
        self.episode_skill = st.episode_skill;
        self.episode_agent_steps = st.episode_agent_steps;
        self.checkpointed_at = st.checkpointed_at;
        self.restore_cond();
        self.last = Last {
            update: st.last_update.into(),
            agent: st.last_agent.map(|a| crate::DdpgStats {
                critic_loss: a.critic_loss,
                actor_loss: a.actor_loss,
                target_q: a.target_q,
            }),
            skill_reward: st.last_skill_reward,
        };
        self.rows = st.rows.into_iter().map(Row::from).collect();
        self.episode_log.len = 0;
        self.prior_seconds = st.seconds;
        self.cpus = crate::cpu::resumed_on(st.cpus, CpuKind::current());
        crate::cpu::warn_if_moved(&self.cpus);
        Ok(st.metrics_bytes)
    }
}
