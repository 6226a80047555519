//! Checkpoints of a pretraining run: everything a resume needs, written atomically as a whole.
//!
//! A checkpoint is the folder `DIR/checkpoint/` with two files:
//!
//! - `tensors.safetensors` (midl-core's [`midl_core::checkpoint`] layout, all `f32`): the
//!   ensemble's parameters (`ensemble.*`), the matching's two Adam states (`member_opt.*`,
//!   `gate_opt.*`, each `{param}.exp_avg` and `{param}.exp_avg_sq`), the agent's actor, critic
//!   and target critic (`actor.*`, `critic.*`, `critic_target.*`) with their Adam states
//!   (`actor_opt.*`, `critic_opt.*`), every replay sub-buffer whole (`replay.{z}.s`, `.a`,
//!   `.s_next`, `.not_done`), the current episode's transitions (`episode.*`) and the latest
//!   update batch (`batch.*`); for EUCLID the discriminator (`reward.*`, `reward_opt.*`);
//! - `state.json`: the resolved config it belongs to, the step and episode counters, every
//!   random stream's position ([`RngState`]), the environment's state (`Env::state`, the time
//!   limit's step count included), the current observation, the acting skill and the episode's
//!   skill, the optimisers' step counts, the latest update's statistics, the metrics rows so far
//!   and the byte length of `metrics.csv` that holds them, and the kinds of CPU the run computed
//!   on ([`crate::cpu`]). Every `f64` is stored as its IEEE-754 bits, so that nothing is rounded
//!   on the way.
//!
//! Writing goes to `DIR/checkpoint.tmp/`, each file flushed to disk, the folder too; then the
//! previous `checkpoint/` is renamed to `checkpoint.old/`, the new one renamed into place and
//! the old one removed. A kill at any moment leaves either `checkpoint/` or, between the two
//! renames, `checkpoint.old/` complete: [`latest`] picks whichever exists, and a leftover
//! `checkpoint.tmp/` is never read. A truncated or mismatched file is one error naming it.
//!
//! A reward that learns (EUCLID's skill discriminator) adds its parameters and Adam state
//! (`reward.*`, `reward_opt.*`) and its optimiser's step count.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use midl_core::checkpoint::{load_tensors, save_tensors, Metadata, Tensors};
use midl_core::optim::Adam;
use midl_core::rng::RngState;
use midl_core::{Mat, ParamStore};
use midl_envs::Env;
use midl_models::Batch;
use serde::{Deserialize, Serialize};

use crate::pretrain::{MetricsRow, Pretrainer, Streams};
use crate::replay::RawSubBuffer;
use crate::{Error, Result};

/// The checkpoint folder inside a run's folder.
pub const DIR: &str = "checkpoint";
/// Where a checkpoint is written before it replaces [`DIR`].
const TMP_DIR: &str = "checkpoint.tmp";
/// Where the previous checkpoint waits while the new one is renamed into place.
const OLD_DIR: &str = "checkpoint.old";
/// The tensors of a checkpoint.
pub(crate) const TENSORS: &str = "tensors.safetensors";
/// The counters, streams and bookkeeping of a checkpoint.
pub(crate) const STATE: &str = "state.json";
/// The version of the layout; a checkpoint of another version is refused.
const FORMAT: u32 = 2;

/// `state.json`: everything of a checkpoint that is not a tensor.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct LoopState {
    format: u32,
    /// The resolved config (`config.toml`) of the run that wrote the checkpoint.
    config: String,
    steps_done: usize,
    episodes: usize,
    episode_steps: usize,
    z: usize,
    episode_skill: usize,
    /// Position of each random stream, by name.
    rng: BTreeMap<String, RngState>,
    /// `Env::state` as `f64` bits.
    env_state: Vec<u64>,
    /// The current observation as `f64` bits.
    obs: Vec<u64>,
    /// `(len, next)` of each replay sub-buffer.
    replay: Vec<(usize, usize)>,
    /// Transitions of the current episode and their skills.
    episode_z: Vec<usize>,
    /// The skills of the latest update batch (after relabelling).
    batch_z: Vec<usize>,
    /// Step counts of the members', gate's, actor's and critic's Adam.
    optimiser_steps: [u64; 4],
    /// Step count of the reward's own optimiser (EUCLID's discriminator), 0 for rewards that
    /// learn nothing.
    reward_steps: u64,
    last_updated: bool,
    /// member loss, gate loss, log-likelihood, batch reward as `f64` bits.
    last_f64: [u64; 4],
    /// critic loss, actor loss, target Q as `f32` bits.
    last_f32: [u32; 3],
    /// Each metrics row's fields in [`MetricsRow::HEADER`] order, as `f64` bits.
    metrics: Vec<[u64; 13]>,
    /// Bytes of `metrics.csv` (header included) holding exactly these rows.
    metrics_bytes: u64,
    /// Wall-clock seconds of the run so far, as `f64` bits.
    seconds: u64,
    /// The kinds of CPU the run computed on, oldest first ([`crate::cpu`]; empty in
    /// checkpoints written before they were recorded).
    #[serde(default)]
    cpus: Vec<crate::cpu::CpuKind>,
}

/// The newest complete checkpoint in the run folder `run`, if any (see the module docs).
pub fn latest(run: &Path) -> Option<PathBuf> {
    [DIR, OLD_DIR]
        .iter()
        .map(|d| run.join(d))
        .find(|p| p.join(STATE).is_file())
}

pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error::Io {
        path: path.to_owned(),
        source,
    }
}

pub(crate) fn bad(path: &Path, reason: impl Into<String>) -> Error {
    Error::Checkpoint {
        path: path.to_owned(),
        reason: reason.into(),
    }
}

pub(crate) fn bits(x: &[f64]) -> Vec<u64> {
    x.iter().map(|v| v.to_bits()).collect()
}

fn row_bits(r: &MetricsRow) -> [u64; 13] {
    [
        r.step as f64,
        r.episode as f64,
        r.skill as f64,
        r.episode_return,
        r.batch_reward,
        r.member_loss,
        r.gate_loss,
        r.log_likelihood,
        r.critic_loss,
        r.actor_loss,
        r.gate_accuracy,
        r.wind_error,
        r.winds_recovered as f64,
    ]
    .map(f64::to_bits)
}

fn row_from_bits(b: &[u64; 13]) -> MetricsRow {
    let f = b.map(f64::from_bits);
    MetricsRow {
        step: f[0] as usize,
        episode: f[1] as usize,
        skill: f[2] as usize,
        episode_return: f[3],
        batch_reward: f[4],
        member_loss: f[5],
        gate_loss: f[6],
        log_likelihood: f[7],
        critic_loss: f[8],
        actor_loss: f[9],
        gate_accuracy: f[10],
        wind_error: f[11],
        winds_recovered: f[12] as usize,
    }
}

/// A `rows × cols` matrix of `data`, row-major.
pub(crate) fn mat_of(data: &[f32], rows: usize, cols: usize) -> Mat<f32> {
    Mat::from_fn(rows, cols, |i, j| data[i * cols + j])
}

/// Adds every parameter of `store` under `prefix.`.
pub(crate) fn push_store(out: &mut Vec<(String, Mat<f32>)>, prefix: &str, store: &ParamStore<f32>) {
    for id in store.ids() {
        out.push((
            format!("{prefix}.{}", store.name(id)),
            store.value(id).clone(),
        ));
    }
}

fn push_batch(out: &mut Vec<(String, Mat<f32>)>, prefix: &str, b: &Batch) {
    out.push((format!("{prefix}.s"), b.s.clone()));
    out.push((format!("{prefix}.a"), b.a.clone()));
    out.push((format!("{prefix}.s_next"), b.s_next.clone()));
}

/// The tensors of a checkpoint file being restored, taken out one by one by name and shape.
pub(crate) struct Reader<'p> {
    pub(crate) path: &'p Path,
    pub(crate) tensors: Tensors<f32>,
}

impl Reader<'_> {
    pub(crate) fn take(&mut self, name: &str, shape: (usize, usize)) -> Result<Mat<f32>> {
        let m = self
            .tensors
            .remove(name)
            .ok_or_else(|| bad(self.path, format!("tensor `{name}` is missing")))?;
        if (m.nrows(), m.ncols()) != shape {
            return Err(bad(
                self.path,
                format!(
                    "tensor `{name}` is {}x{}, this run's is {}x{}",
                    m.nrows(),
                    m.ncols(),
                    shape.0,
                    shape.1
                ),
            ));
        }
        Ok(m)
    }

    pub(crate) fn take_vec(&mut self, name: &str, rows: usize, cols: usize) -> Result<Vec<f32>> {
        let m = self.take(name, (rows, cols))?;
        let mut out = Vec::with_capacity(rows * cols);
        for i in 0..rows {
            for j in 0..cols {
                out.push(m[(i, j)]);
            }
        }
        Ok(out)
    }

    pub(crate) fn store(&mut self, prefix: &str, store: &mut ParamStore<f32>) -> Result<()> {
        let ids: Vec<_> = store.ids().collect();
        for id in ids {
            let v = store.value(id);
            let name = format!("{prefix}.{}", store.name(id));
            *store.value_mut(id) = self.take(&name, (v.nrows(), v.ncols()))?;
        }
        Ok(())
    }

    pub(crate) fn adam(
        &mut self,
        prefix: &str,
        adam: &mut Adam<f32>,
        params: &ParamStore<f32>,
        step: u64,
    ) -> Result<()> {
        let layout = adam.export_state(params);
        let mut state = ParamStore::new();
        for id in layout.ids() {
            let v = layout.value(id);
            let name = format!("{prefix}.{}", layout.name(id));
            state.add(layout.name(id), self.take(&name, (v.nrows(), v.ncols()))?);
        }
        adam.import_state(params, &state, step);
        Ok(())
    }

    fn batch(&mut self, prefix: &str, b: &mut Batch) -> Result<()> {
        let (n, ds, da) = (b.len(), b.state_dim(), b.action_dim());
        b.s = self.take(&format!("{prefix}.s"), (n, ds))?;
        b.a = self.take(&format!("{prefix}.a"), (n, da))?;
        b.s_next = self.take(&format!("{prefix}.s_next"), (n, ds))?;
        Ok(())
    }

    pub(crate) fn finish(self) -> Result<()> {
        match self.tensors.keys().next() {
            Some(name) => Err(bad(
                self.path,
                format!("tensor `{name}` belongs to no part of this run"),
            )),
            None => Ok(()),
        }
    }
}

/// Fsyncs a folder, so that the renames and files inside it are on disk.
pub(crate) fn sync_dir(path: &Path) -> Result<()> {
    fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(io(path))
}

/// Reads `dir/state.json` as `S`, refusing a file that is not one or whose layout version
/// (`format`) is not `expected`; returns it with its path for later errors.
pub(crate) fn read_state<S: serde::de::DeserializeOwned>(
    dir: &Path,
    format: fn(&S) -> u32,
    expected: u32,
) -> Result<(S, PathBuf)> {
    let path = dir.join(STATE);
    let text = fs::read(&path).map_err(io(&path))?;
    let st: S = serde_json::from_slice(&text)
        .map_err(|e| bad(&path, format!("not a complete checkpoint state: {e}")))?;
    if format(&st) != expected {
        return Err(bad(
            &path,
            format!(
                "checkpoint format {} (this midl reads {expected})",
                format(&st)
            ),
        ));
    }
    Ok((st, path))
}

/// Every stream's position by name, for `state.json`.
pub(crate) fn capture_streams<'a>(
    names: &[&str],
    streams: impl IntoIterator<Item = &'a mut midl_core::rng::Rng>,
) -> BTreeMap<String, RngState> {
    names
        .iter()
        .zip(streams)
        .map(|(n, r)| (n.to_string(), RngState::capture(r)))
        .collect()
}

/// Puts every stream back where `saved` says; a missing one is an error naming it and `path`.
pub(crate) fn restore_streams<'a>(
    names: &[&str],
    streams: impl IntoIterator<Item = &'a mut midl_core::rng::Rng>,
    saved: &BTreeMap<String, RngState>,
    path: &Path,
) -> Result<()> {
    for (name, rng) in names.iter().zip(streams) {
        let s = saved
            .get(*name)
            .ok_or_else(|| bad(path, format!("random stream `{name}` is missing")))?;
        *rng = s.restore();
    }
    Ok(())
}

/// The environment's state and the current observation as `f64` bits, for `state.json`.
pub(crate) fn capture_env(env: &dyn Env, obs: &[f64]) -> (Vec<u64>, Vec<u64>) {
    let mut state = vec![0.0; env.state_dim()];
    env.state(&mut state);
    (bits(&state), bits(obs))
}

/// Restores what [`capture_env`] gave: the environment's state and the observation.
pub(crate) fn restore_env(
    env: &mut dyn Env,
    obs: &mut [f64],
    state_bits: &[u64],
    obs_bits: &[u64],
) -> Result<()> {
    let state: Vec<f64> = state_bits.iter().map(|&b| f64::from_bits(b)).collect();
    env.set_state(&state)?;
    for (o, &b) in obs.iter_mut().zip(obs_bits) {
        *o = f64::from_bits(b);
    }
    Ok(())
}

/// An empty `run/checkpoint.tmp/` to write a checkpoint into (a leftover one removed).
pub(crate) fn begin_write(run: &Path) -> Result<PathBuf> {
    let tmp = run.join(TMP_DIR);
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    fs::create_dir(&tmp).map_err(io(&tmp))?;
    Ok(tmp)
}

/// Writes the tensors and `state.json` into `tmp` (from [`begin_write`]) and puts it in place
/// of `run/checkpoint/` as the module docs describe.
pub(crate) fn finish_write(
    run: &Path,
    tmp: &Path,
    tensors: &[(String, Mat<f32>)],
    state: &[u8],
) -> Result<()> {
    let refs: Vec<(&str, _)> = tensors
        .iter()
        .map(|(n, m)| (n.as_str(), m.as_ref()))
        .collect();
    save_tensors(tmp.join(TENSORS), &refs, &Metadata::new())?;
    crate::RunDir::create(tmp)?.write(STATE, state)?;
    sync_dir(tmp)?;
    let (dir, old) = (run.join(DIR), run.join(OLD_DIR));
    // Without `checkpoint/` (a kill between the renames of the previous write), the
    // complete `checkpoint.old/` stays until the new one is in place.
    if dir.exists() {
        if old.exists() {
            fs::remove_dir_all(&old).map_err(io(&old))?;
        }
        fs::rename(&dir, &old).map_err(io(&dir))?;
    }
    fs::rename(tmp, &dir).map_err(io(&dir))?;
    sync_dir(run)?;
    if old.exists() {
        fs::remove_dir_all(&old).map_err(io(&old))?;
    }
    Ok(())
}

impl Pretrainer<'_> {
    /// Writes the run's checkpoint into the run folder `run` atomically (see the module docs);
    /// `metrics_bytes` is the length of `metrics.csv` with every row so far.
    pub(crate) fn save_checkpoint(&mut self, run: &Path, metrics_bytes: u64) -> Result<()> {
        let tmp = begin_write(run)?;
        let mut tensors: Vec<(String, Mat<f32>)> = Vec::new();
        push_store(&mut tensors, "ensemble", self.ensemble.store());
        let [member_opt, gate_opt] = self.matching.optimisers();
        let matching_steps = [member_opt.step_count(), gate_opt.step_count()];
        push_store(
            &mut tensors,
            "member_opt",
            &member_opt.export_state(self.ensemble.store()),
        );
        push_store(
            &mut tensors,
            "gate_opt",
            &gate_opt.export_state(self.ensemble.store()),
        );
        let mut reward_steps = 0;
        if let Some((store, adam)) = self.reward.learned_state_mut() {
            reward_steps = adam.step_count();
            push_store(&mut tensors, "reward", store);
            push_store(&mut tensors, "reward_opt", &adam.export_state(store));
        }
        let agent = self.agent.learned_state_mut();
        let agent_steps = [agent.actor_opt.step_count(), agent.critic_opt.step_count()];
        push_store(&mut tensors, "actor", agent.actor);
        push_store(
            &mut tensors,
            "actor_opt",
            &agent.actor_opt.export_state(agent.actor),
        );
        push_store(&mut tensors, "critic", agent.critic);
        push_store(&mut tensors, "critic_target", agent.critic_target);
        push_store(
            &mut tensors,
            "critic_opt",
            &agent.critic_opt.export_state(agent.critic),
        );
        let (ds, da) = self.replay.dims();
        let cap = self.replay.capacity();
        let mut replay = Vec::new();
        for z in 0..self.replay.num_skills() {
            let r = self.replay.raw(z);
            tensors.push((format!("replay.{z}.s"), mat_of(r.s, cap, ds)));
            tensors.push((format!("replay.{z}.a"), mat_of(r.a, cap, da)));
            tensors.push((format!("replay.{z}.s_next"), mat_of(r.s_next, cap, ds)));
            tensors.push((format!("replay.{z}.not_done"), mat_of(r.not_done, 1, cap)));
            replay.push((r.len, r.next));
        }
        push_batch(&mut tensors, "episode", &self.episode.batch);
        push_batch(&mut tensors, "batch", &self.batch);
        let (env_state, obs) = capture_env(&self.env, &self.obs);
        let rng = capture_streams(&Streams::NAMES, self.rng.all_mut());
        let last = &self.last;
        let state = LoopState {
            format: FORMAT,
            config: self.config.to_toml(),
            steps_done: self.steps_done,
            episodes: self.episodes,
            episode_steps: self.episode_steps,
            z: self.z,
            episode_skill: self.episode_skill,
            rng,
            env_state,
            obs,
            replay,
            episode_z: self.episode.batch.z[..self.episode.len].to_vec(),
            batch_z: self.batch.z.clone(),
            optimiser_steps: [
                matching_steps[0],
                matching_steps[1],
                agent_steps[0],
                agent_steps[1],
            ],
            reward_steps,
            last_updated: last.updated,
            last_f64: [
                last.matching.member_loss,
                last.matching.gate_loss,
                last.matching.log_likelihood,
                last.batch_reward,
            ]
            .map(f64::to_bits),
            last_f32: [
                last.ddpg.critic_loss,
                last.ddpg.actor_loss,
                last.ddpg.target_q,
            ]
            .map(f32::to_bits),
            metrics: self.metrics.rows.iter().map(row_bits).collect(),
            metrics_bytes,
            seconds: self.seconds().to_bits(),
            cpus: self.cpus.clone(),
        };
        let json = serde_json::to_vec(&state).expect("a checkpoint state serialises");
        finish_write(run, &tmp, &tensors, &json)
    }

    /// Restores the run from the checkpoint folder `dir` (one [`latest`] found); returns the
    /// byte length of `metrics.csv` at the checkpoint. The run must have been built from the
    /// config the checkpoint was written with.
    pub(crate) fn restore_checkpoint(&mut self, dir: &Path) -> Result<u64> {
        let (st, state_path) = read_state(dir, |st: &LoopState| st.format, FORMAT)?;
        if st.config != self.config.to_toml() {
            return Err(bad(
                &state_path,
                "the checkpoint was written by a run of another config than config.toml",
            ));
        }
        let k = self.ensemble.num_members();
        let num_skills = self.replay.num_skills();
        let shape_ok = st.steps_done <= self.config.steps
            && st.env_state.len() == self.env.state_dim()
            && st.obs.len() == self.obs.len()
            && st.replay.len() == num_skills
            && st.episode_z.len() <= self.episode.batch.len()
            && st.batch_z.len() == self.batch.len()
            && st.metrics.len() == st.episodes
            && st.z < num_skills
            && st.episode_skill < num_skills
            && st
                .episode_z
                .iter()
                .chain(&st.batch_z)
                .all(|&z| z < num_skills.max(k));
        if !shape_ok {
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
        r.store("ensemble", self.ensemble.store_mut())?;
        let [ms, gs, as_, cs] = st.optimiser_steps;
        {
            let [member_opt, gate_opt] = self.matching.optimisers_mut();
            r.adam("member_opt", member_opt, self.ensemble.store(), ms)?;
            r.adam("gate_opt", gate_opt, self.ensemble.store(), gs)?;
        }
        if let Some((store, adam)) = self.reward.learned_state_mut() {
            r.store("reward", store)?;
            r.adam("reward_opt", adam, store, st.reward_steps)?;
        }
        let agent = self.agent.learned_state_mut();
        r.store("actor", agent.actor)?;
        r.adam("actor_opt", agent.actor_opt, agent.actor, as_)?;
        r.store("critic", agent.critic)?;
        r.store("critic_target", agent.critic_target)?;
        r.adam("critic_opt", agent.critic_opt, agent.critic, cs)?;
        let (ds, da) = self.replay.dims();
        let cap = self.replay.capacity();
        for (z, &(len, next)) in st.replay.iter().enumerate() {
            let s = r.take_vec(&format!("replay.{z}.s"), cap, ds)?;
            let a = r.take_vec(&format!("replay.{z}.a"), cap, da)?;
            let s_next = r.take_vec(&format!("replay.{z}.s_next"), cap, ds)?;
            let not_done = r.take_vec(&format!("replay.{z}.not_done"), 1, cap)?;
            self.replay
                .restore_raw(
                    z,
                    RawSubBuffer {
                        s: &s,
                        a: &a,
                        s_next: &s_next,
                        not_done: &not_done,
                        len,
                        next,
                    },
                )
                .map_err(|reason| bad(&tensor_path, reason))?;
        }
        r.batch("episode", &mut self.episode.batch)?;
        r.batch("batch", &mut self.batch)?;
        r.finish()?;

        restore_env(&mut self.env, &mut self.obs, &st.env_state, &st.obs)?;
        restore_streams(&Streams::NAMES, self.rng.all_mut(), &st.rng, &state_path)?;
        self.episode.len = st.episode_z.len();
        self.episode.batch.z[..st.episode_z.len()].copy_from_slice(&st.episode_z);
        self.batch.z.copy_from_slice(&st.batch_z);
        self.steps_done = st.steps_done;
        self.episodes = st.episodes;
        self.episode_steps = st.episode_steps;
        self.z = st.z;
        self.episode_skill = st.episode_skill;
        let l = st.last_f64.map(f64::from_bits);
        let d = st.last_f32.map(f32::from_bits);
        self.last.updated = st.last_updated;
        self.last.matching.member_loss = l[0];
        self.last.matching.gate_loss = l[1];
        self.last.matching.log_likelihood = l[2];
        self.last.batch_reward = l[3];
        self.last.ddpg.critic_loss = d[0];
        self.last.ddpg.actor_loss = d[1];
        self.last.ddpg.target_q = d[2];
        self.metrics.rows = st.metrics.iter().map(row_from_bits).collect();
        self.prior_seconds = f64::from_bits(st.seconds);
        self.cpus = crate::cpu::resumed_on(st.cpus, crate::cpu::CpuKind::current());
        crate::cpu::warn_if_moved(&self.cpus);
        Ok(st.metrics_bytes)
    }
}
