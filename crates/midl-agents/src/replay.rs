//! [`Replay`]: the agent steps of a run, Algorithm 1's `D = [D_1, ..., D_|Z|]`: one ring per
//! skill that acts, each of an equal share of the capacity, allocated once. The backbone samples
//! windows of `H + 1` observations (TD-MPC's, reference §1.3; a single transition for the
//! state-space ensemble) and the skill policies single transitions, both uniformly from the
//! combined buffer of all `D_z` (paper G.2: "uniform sampled from the combined buffer"), each row
//! keeping its skill label. A window never crosses an episode boundary or a ring's write
//! position. Sampling is uniform (TD-MPC samples windows by prioritised replay, α = 0.6; a
//! documented simplification).
//!
//! One ring per skill keeps each skill's latest data: a skill that acts rarely is not pushed out
//! by the others, and on the toy member `z` fits what skill `z` does now.
//!
//! A step also keeps the skill vector it acted with (URLB's `meta`: DIAYN's one-hot, APS's task
//! vector, CIC's skill), for methods whose skills are vectors. Transitions for DDPG can be
//! `n`-step ones, as URLB's `replay_buffer.py` samples them: `(s_t, a_t, Σ_{j<n} γ^j r_{t+j},
//! γ^n, s_{t+n})` from a window of `n` steps within one episode (a terminal state only at its
//! end, which zeroes the discount).

use midl_core::rng::{below, Rng};
use midl_models::{Batch, SequenceBatch};
use serde::{Deserialize, Serialize};

/// The replay of a run; see the [module docs](self).
#[derive(Debug, Clone)]
pub struct Replay {
    rings: Vec<Ring>,
    /// The ring of each skill `0..=K`, `None` for a skill that does not act.
    ring_of: Vec<Option<usize>>,
    /// The skill of each ring.
    skill_of: Vec<usize>,
}

impl Replay {
    /// An empty replay for `skills` (the acting ones, each in `0..num_skills`), `capacity`
    /// agent steps in all, shared evenly, each step with a skill vector of `meta_dim` features
    /// (0 for methods whose skills are indices).
    ///
    /// # Panics
    /// With no skills, or a capacity below one step per skill.
    pub fn new(
        skills: &[usize],
        num_skills: usize,
        capacity: usize,
        obs_dim: usize,
        action_dim: usize,
        meta_dim: usize,
    ) -> Self {
        assert!(!skills.is_empty(), "Replay: no skill acts");
        let per = capacity / skills.len();
        assert!(
            per > 0,
            "Replay: capacity {capacity} below one step per skill"
        );
        let mut ring_of = vec![None; num_skills];
        for (r, &z) in skills.iter().enumerate() {
            ring_of[z] = Some(r);
        }
        Self {
            rings: skills
                .iter()
                .map(|_| Ring::new(per, obs_dim, action_dim, meta_dim))
                .collect(),
            ring_of,
            skill_of: skills.to_vec(),
        }
    }

    /// Agent steps each skill's ring holds at most.
    pub fn capacity_per_skill(&self) -> usize {
        self.rings[0].capacity
    }

    /// Steps held in all.
    pub fn len(&self) -> usize {
        self.rings.iter().map(|r| r.len).sum()
    }

    /// Whether nothing is held yet.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Steps held for skill `z` (0 for a skill that does not act).
    pub fn len_of(&self, z: usize) -> usize {
        self.ring_of
            .get(z)
            .copied()
            .flatten()
            .map_or(0, |r| self.rings[r].len)
    }

    /// Stores one agent step of skill `skill` (acting with the skill vector `meta`) in episode
    /// `episode` (a counter the caller increments per episode), overwriting the skill's oldest
    /// when its ring is full.
    ///
    /// # Panics
    /// For a skill that does not act, or `meta` of another width than the replay's.
    #[allow(clippy::too_many_arguments)]
    pub fn push(
        &mut self,
        episode: u64,
        skill: usize,
        meta: &[f32],
        obs: &[f64],
        action: &[f64],
        reward: f64,
        next_obs: &[f64],
        terminated: bool,
    ) {
        let r = self.ring_of[skill].expect("Replay::push: a skill that does not act");
        self.rings[r].push(
            episode, skill, meta, obs, action, reward, next_obs, terminated,
        );
    }

    /// Whether `n` windows of `horizon` steps can be drawn: some ring has an episode with that
    /// many consecutive steps, and the replay holds at least `n` steps.
    pub fn can_sample(&self, horizon: usize, n: usize) -> bool {
        self.len() >= n && self.rings.iter().any(|r| r.can_sample(horizon))
    }

    /// Fills `batch` (its horizon and batch size as allocated) with windows drawn uniformly
    /// from the combined rings: each window's ring by the steps it holds, then a window within
    /// one episode of it. Callers check [`can_sample`](Self::can_sample) first.
    pub fn sample_sequences(&self, rng: &mut Rng, batch: &mut SequenceBatch) {
        let b = batch.batch_size();
        let h = batch.rewards.len() / b;
        for i in 0..b {
            let r = loop {
                let r = self.ring_at(below(rng, self.len()));
                if self.rings[r].can_sample(h) {
                    break r;
                }
            };
            self.rings[r].sample_window(rng, batch, i, h);
        }
    }

    /// Fills `batch` with `batch.len()` transitions of `nstep` steps drawn uniformly from all
    /// rings (with one step, every held step; with more, every window of `nstep` steps within
    /// one episode), with their skills and skill vectors; `reward` gets each row's
    /// `Σ_{j<n} γ^j r_{t+j}` of the stored rewards and `discount` its `γ^n`, 0 when the window
    /// ends in a terminal state.
    ///
    /// # Panics
    /// If no window of `nstep` steps lies within one episode (callers keep episodes longer).
    #[track_caller]
    pub fn sample_transitions(
        &self,
        rng: &mut Rng,
        nstep: usize,
        gamma: f32,
        batch: &mut Batch,
        reward: &mut [f32],
        discount: &mut [f32],
    ) {
        let total = self.len();
        let n = batch.len();
        assert_eq!(
            (reward.len(), discount.len()),
            (n, n),
            "Replay::sample_transitions: a reward and a discount per row"
        );
        for i in 0..n {
            let mut tries = 0;
            let (r, k) = loop {
                let mut k = below(rng, total);
                let mut r = 0;
                while k >= self.rings[r].len {
                    k -= self.rings[r].len;
                    r += 1;
                }
                if nstep == 1 || self.rings[r].window_ok(k, nstep) {
                    break (r, k);
                }
                tries += 1;
                assert!(
                    tries < 100_000,
                    "replay: no window of {nstep} steps within one episode"
                );
            };
            let (rw, last_nd) = self.rings[r].copy_transition(k, nstep, gamma, batch, i);
            reward[i] = rw;
            discount[i] = gamma.powi(nstep as i32) * last_nd;
        }
    }

    /// The ring holding the `k`-th step of the combined replay.
    fn ring_at(&self, mut k: usize) -> usize {
        for (r, ring) in self.rings.iter().enumerate() {
            if k < ring.len {
                return r;
            }
            k -= ring.len;
        }
        unreachable!("k is below the replay's length")
    }

    /// The first `features` observation features of skill `z`'s held steps, oldest first
    /// (for the visits of a figure).
    pub fn states_of(&self, z: usize, features: usize) -> Vec<Vec<f32>> {
        let Some(r) = self.ring_of.get(z).copied().flatten() else {
            return Vec::new();
        };
        let ring = &self.rings[r];
        (0..ring.len)
            .map(|k| {
                let s = ring.slot(k) * ring.obs_dim;
                ring.obs[s..s + features.min(ring.obs_dim)].to_vec()
            })
            .collect()
    }
}

/// What a checkpoint holds of one ring besides its float data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RingState {
    /// The skill of the ring.
    pub skill: usize,
    /// The skill of each slot.
    pub skills: Vec<usize>,
    /// The episode of each slot.
    pub episodes: Vec<u64>,
    /// Whether each slot's step ended in a terminal state.
    pub terminated: Vec<bool>,
    /// Steps held.
    pub len: usize,
    /// The next slot written.
    pub next: usize,
    /// Consecutive steps of the last episode pushed.
    pub run: usize,
    /// The longest such run seen.
    pub longest_run: usize,
}

impl Replay {
    /// The float data of every ring as named tensors (`replay.{skill}.obs`, ...), and the rest
    /// of each ring, for a checkpoint.
    pub(crate) fn save(&self, snap: &mut midl_core::snapshot::Snapshot) -> Vec<RingState> {
        self.rings
            .iter()
            .zip(&self.skill_of)
            .map(|(ring, &z)| {
                let raw = ring.raw();
                let (c, o, a, md) = ring.dims();
                let m = |d: &[f32], cols| midl_core::Mat::from_fn(c, cols, |i, j| d[i * cols + j]);
                snap.put(format!("replay.{z}.obs"), m(&raw.obs, o));
                snap.put(format!("replay.{z}.next_obs"), m(&raw.next_obs, o));
                snap.put(format!("replay.{z}.actions"), m(&raw.actions, a));
                snap.put(format!("replay.{z}.rewards"), m(&raw.rewards, 1));
                if md > 0 {
                    snap.put(format!("replay.{z}.meta"), m(&raw.meta, md));
                }
                let [len, next, run, longest_run] = raw.counters;
                RingState {
                    skill: z,
                    skills: raw.skills,
                    episodes: raw.episodes,
                    terminated: raw.terminated,
                    len,
                    next,
                    run,
                    longest_run,
                }
            })
            .collect()
    }

    /// Restores what [`save`](Self::save) gave.
    ///
    /// # Errors
    /// Why the saved replay does not fit this one, naming the ring or tensor.
    pub(crate) fn restore(
        &mut self,
        snap: &mut midl_core::snapshot::Snapshot,
        states: Vec<RingState>,
    ) -> std::result::Result<(), String> {
        if states.len() != self.rings.len()
            || states
                .iter()
                .zip(&self.skill_of)
                .any(|(s, &z)| s.skill != z)
        {
            return Err("its replay has other skills than this run's".into());
        }
        for (ring, st) in self.rings.iter_mut().zip(states) {
            let (c, o, a, md) = ring.dims();
            let z = st.skill;
            let mut v = |name: &str, cols: usize| -> std::result::Result<Vec<f32>, String> {
                let m = snap
                    .take(&format!("replay.{z}.{name}"), (c, cols))
                    .map_err(|e| e.0)?;
                Ok((0..c)
                    .flat_map(|i| (0..cols).map(move |j| (i, j)))
                    .map(|(i, j)| m[(i, j)])
                    .collect())
            };
            let raw = RawReplay {
                obs: v("obs", o)?,
                next_obs: v("next_obs", o)?,
                actions: v("actions", a)?,
                rewards: v("rewards", 1)?,
                meta: if md > 0 { v("meta", md)? } else { Vec::new() },
                skills: st.skills,
                episodes: st.episodes,
                terminated: st.terminated,
                counters: [st.len, st.next, st.run, st.longest_run],
            };
            ring.restore_raw(raw)?;
        }
        Ok(())
    }
}

/// One skill's ring of agent steps, `D_z`.
#[derive(Debug, Clone)]
struct Ring {
    obs_dim: usize,
    action_dim: usize,
    meta_dim: usize,
    capacity: usize,
    /// `s_t` of each slot: capacity × obs_dim.
    obs: Vec<f32>,
    /// `s_{t+1}` of each slot.
    next_obs: Vec<f32>,
    /// `a_t` of each slot, in `[-1, 1]`.
    actions: Vec<f32>,
    /// The task reward of the step (0 when reward-free).
    rewards: Vec<f32>,
    /// The skill vector the step acted with: capacity × meta_dim.
    meta: Vec<f32>,
    /// The skill that acted.
    skills: Vec<usize>,
    /// The episode each slot belongs to (a counter).
    episodes: Vec<u64>,
    /// Whether the step ended in a terminal state.
    terminated: Vec<bool>,
    len: usize,
    next: usize,
    /// Steps of the episode the last push belongs to, pushed consecutively so far.
    run: usize,
    /// The longest such run seen: a window of up to this many steps exists (the caller keeps
    /// the capacity above two episodes, so the last whole episode is never overwritten).
    longest_run: usize,
}

impl Ring {
    /// An empty replay of `capacity` agent steps.
    fn new(capacity: usize, obs_dim: usize, action_dim: usize, meta_dim: usize) -> Self {
        Ring {
            obs_dim,
            action_dim,
            meta_dim,
            capacity,
            obs: vec![0.0; capacity * obs_dim],
            next_obs: vec![0.0; capacity * obs_dim],
            actions: vec![0.0; capacity * action_dim],
            rewards: vec![0.0; capacity],
            meta: vec![0.0; capacity * meta_dim],
            skills: vec![0; capacity],
            episodes: vec![0; capacity],
            terminated: vec![false; capacity],
            len: 0,
            next: 0,
            run: 0,
            longest_run: 0,
        }
    }

    /// Stores one agent step of episode `episode` (a counter the caller increments per
    /// episode), overwriting the oldest when full.
    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        episode: u64,
        skill: usize,
        meta: &[f32],
        obs: &[f64],
        action: &[f64],
        reward: f64,
        next_obs: &[f64],
        terminated: bool,
    ) {
        let (o, a, i) = (self.obs_dim, self.action_dim, self.next);
        let same = self.len > 0
            && self.episodes[(i + self.capacity - 1) % self.capacity] == episode
            && !self.terminated[(i + self.capacity - 1) % self.capacity];
        self.run = if same { self.run + 1 } else { 1 };
        self.longest_run = self.longest_run.max(self.run);
        for (dst, &src) in self.obs[i * o..(i + 1) * o].iter_mut().zip(obs) {
            *dst = src as f32;
        }
        for (dst, &src) in self.next_obs[i * o..(i + 1) * o].iter_mut().zip(next_obs) {
            *dst = src as f32;
        }
        for (dst, &src) in self.actions[i * a..(i + 1) * a].iter_mut().zip(action) {
            *dst = src as f32;
        }
        self.rewards[i] = reward as f32;
        let m = self.meta_dim;
        assert_eq!(meta.len(), m, "Replay::push: the skill vector's width");
        self.meta[i * m..(i + 1) * m].copy_from_slice(meta);
        self.skills[i] = skill;
        self.episodes[i] = episode;
        self.terminated[i] = terminated;
        self.next = (i + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// The slot of the `k`-th oldest step.
    fn slot(&self, k: usize) -> usize {
        let oldest = if self.len < self.capacity {
            0
        } else {
            self.next
        };
        (oldest + k) % self.capacity
    }

    /// Whether some window of `horizon` steps lies within one episode (in constant time: some
    /// episode has had that many consecutive steps).
    fn can_sample(&self, horizon: usize) -> bool {
        self.longest_run >= horizon
    }

    /// Whether the `horizon` steps from the `k`-th oldest lie in one episode, with no terminal
    /// state before the last.
    fn window_ok(&self, k: usize, horizon: usize) -> bool {
        if k + horizon > self.len {
            return false;
        }
        let first = self.slot(k);
        let episode = self.episodes[first];
        (0..horizon).all(|t| {
            let s = self.slot(k + t);
            self.episodes[s] == episode && (t + 1 == horizon || !self.terminated[s])
        })
    }

    /// Writes one window of `h` steps drawn uniformly among those within one episode into
    /// sequence `i` of `batch`: `s_0 .. s_h`, `a_0 .. a_{h−1}`, the stored rewards, and the
    /// window's skill. The caller checked [`can_sample`](Self::can_sample).
    fn sample_window(&self, rng: &mut Rng, batch: &mut SequenceBatch, i: usize, h: usize) {
        let b = batch.batch_size();
        assert_eq!(batch.obs.ncols(), self.obs_dim, "replay: obs width");
        assert_eq!(
            batch.actions.ncols(),
            self.action_dim,
            "replay: action width"
        );
        let (o, a) = (self.obs_dim, self.action_dim);
        let mut k = below(rng, self.len + 1 - h);
        let mut tries = 0;
        while !self.window_ok(k, h) {
            tries += 1;
            assert!(
                tries < 10_000,
                "replay: no window of {h} steps within one episode"
            );
            k = below(rng, self.len + 1 - h);
        }
        batch.skills[i] = self.skills[self.slot(k)];
        for t in 0..h {
            let s = self.slot(k + t);
            for j in 0..o {
                batch.obs[(t * b + i, j)] = self.obs[s * o + j];
            }
            for j in 0..a {
                batch.actions[(t * b + i, j)] = self.actions[s * a + j];
            }
            batch.rewards[t * b + i] = self.rewards[s];
            if t + 1 == h {
                for j in 0..o {
                    batch.obs[(h * b + i, j)] = self.next_obs[s * o + j];
                }
            }
        }
    }

    /// Copies the `n`-step transition from the `k`-th oldest step into row `i` of `batch`:
    /// its `s`, `a`, skill and skill vector (when the replay keeps them; the batch's are left
    /// to the caller otherwise), and `s'` of the window's last step; returns the
    /// discounted sum of the window's rewards and the last step's `not_done` (0 after a
    /// terminal state).
    fn copy_transition(
        &self,
        k: usize,
        n: usize,
        gamma: f32,
        batch: &mut Batch,
        i: usize,
    ) -> (f32, f32) {
        let (o, a, m) = (self.obs_dim, self.action_dim, self.meta_dim);
        let s = self.slot(k);
        let last = self.slot(k + n - 1);
        for j in 0..o {
            batch.s[(i, j)] = self.obs[s * o + j];
            batch.s_next[(i, j)] = self.next_obs[last * o + j];
        }
        for j in 0..a {
            batch.a[(i, j)] = self.actions[s * a + j];
        }
        if m > 0 {
            assert_eq!(
                batch.skill_dim(),
                m,
                "replay: the batch's skill vectors' width"
            );
            for j in 0..m {
                batch.skill[(i, j)] = self.meta[s * m + j];
            }
        }
        batch.z[i] = self.skills[s];
        let mut reward = self.rewards[s];
        let mut g = 1.0f32;
        for t in 1..n {
            g *= gamma;
            reward += g * self.rewards[self.slot(k + t)];
        }
        let nd = if self.terminated[last] { 0.0 } else { 1.0 };
        (reward, nd)
    }
}

/// Everything of a [`Ring`] a checkpoint holds.
#[derive(Debug, Clone, PartialEq)]
struct RawReplay {
    pub obs: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub meta: Vec<f32>,
    pub skills: Vec<usize>,
    pub episodes: Vec<u64>,
    pub terminated: Vec<bool>,
    /// `len, next, run, longest_run`.
    pub counters: [usize; 4],
}

impl Ring {
    /// `(capacity, obs_dim, action_dim, meta_dim)`.
    fn dims(&self) -> (usize, usize, usize, usize) {
        (self.capacity, self.obs_dim, self.action_dim, self.meta_dim)
    }

    /// A copy of the whole ring and its counters, for a checkpoint.
    fn raw(&self) -> RawReplay {
        RawReplay {
            obs: self.obs.clone(),
            next_obs: self.next_obs.clone(),
            actions: self.actions.clone(),
            rewards: self.rewards.clone(),
            meta: self.meta.clone(),
            skills: self.skills.clone(),
            episodes: self.episodes.clone(),
            terminated: self.terminated.clone(),
            counters: [self.len, self.next, self.run, self.longest_run],
        }
    }

    /// Restores what [`raw`](Self::raw) gave, or says why it does not fit this replay.
    fn restore_raw(&mut self, raw: RawReplay) -> std::result::Result<(), String> {
        let c = self.capacity;
        let [len, next, run, longest] = raw.counters;
        let fits = raw.obs.len() == self.obs.len()
            && raw.next_obs.len() == self.next_obs.len()
            && raw.actions.len() == self.actions.len()
            && raw.meta.len() == self.meta.len()
            && [
                raw.rewards.len(),
                raw.skills.len(),
                raw.episodes.len(),
                raw.terminated.len(),
            ]
            .iter()
            .all(|&n| n == c)
            && len <= c
            && next < c
            && run <= longest;
        if !fits {
            return Err("the replay's sizes or counters do not fit this run".into());
        }
        self.obs = raw.obs;
        self.next_obs = raw.next_obs;
        self.actions = raw.actions;
        self.rewards = raw.rewards;
        self.meta = raw.meta;
        self.skills = raw.skills;
        self.episodes = raw.episodes;
        self.terminated = raw.terminated;
        (self.len, self.next, self.run, self.longest_run) = (len, next, run, longest);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use midl_core::rng::Seeds;

    /// Episodes of `episode_len` steps, episode `e` by skill `e % skills`, into rings of
    /// `capacity` each; step `t` observes `t`.
    fn filled(skills: usize, capacity: usize, episode_len: usize, steps: usize) -> Replay {
        let all: Vec<usize> = (0..skills).collect();
        let mut r = Replay::new(&all, skills, skills * capacity, 1, 1, 1);
        for t in 0..steps {
            let ep = (t / episode_len) as u64;
            let x = t as f64;
            r.push(
                ep,
                ep as usize % skills,
                &[x as f32 * 2.0],
                &[x],
                &[x / 1000.0],
                x,
                &[x + 1.0],
                false,
            );
        }
        r
    }

    fn check_windows(r: &Replay, skills: usize, h: usize, oldest: f32) {
        let b = 64;
        let mut batch = SequenceBatch::zeros(h, b, 1, 1);
        let mut rng = Seeds::new(0).fork("replay", 0);
        r.sample_sequences(&mut rng, &mut batch);
        for i in 0..b {
            let s0 = batch.obs[(i, 0)];
            let ep = (s0 as usize) / 7;
            assert!(s0 >= oldest, "a sampled step was overwritten: {s0}");
            for t in 0..=h {
                assert_eq!(batch.obs[(t * b + i, 0)], s0 + t as f32);
                assert_eq!(
                    (batch.obs[(t * b + i, 0)] as usize - usize::from(t == h)) / 7,
                    ep
                );
            }
            for t in 0..h {
                assert_eq!(batch.rewards[t * b + i], s0 + t as f32);
            }
            assert_eq!(batch.skills[i], ep % skills);
        }
    }

    #[test]
    fn windows_are_consecutive_steps_of_one_episode() {
        // Episodes of 7 steps in a ring of 20 that has wrapped: every window must be
        // s_t, s_{t+1}, ... of one episode, with its rewards and skill.
        check_windows(&filled(1, 20, 7, 53), 1, 3, 33.0);
        // Three skills, one ring each: windows come from every ring, within episodes.
        let r = filled(3, 20, 7, 53);
        check_windows(&r, 3, 3, 0.0);
        assert_eq!((r.len_of(0), r.len_of(1), r.len_of(2)), (20, 18, 14));
    }

    #[test]
    fn transitions_are_drawn_from_every_ring_with_their_skills() {
        let r = filled(3, 20, 7, 53);
        let mut batch = Batch::with_skill_dim(256, 1, 1, 1);
        let (mut rw, mut d) = (vec![0.0; 256], vec![0.0; 256]);
        r.sample_transitions(
            &mut Seeds::new(1).fork("replay", 0),
            1,
            0.9,
            &mut batch,
            &mut rw,
            &mut d,
        );
        let mut seen = [0; 3];
        for i in 0..256 {
            let t = batch.s[(i, 0)] as usize;
            assert_eq!(batch.z[i], (t / 7) % 3);
            assert_eq!(batch.s_next[(i, 0)], batch.s[(i, 0)] + 1.0);
            assert_eq!(batch.skill[(i, 0)], 2.0 * batch.s[(i, 0)]);
            assert_eq!(rw[i], batch.s[(i, 0)]);
            seen[batch.z[i]] += 1;
        }
        assert!(seen.iter().all(|&n| n > 40), "{seen:?}");
        assert!(d.iter().all(|&x| x == 0.9));
    }

    #[test]
    fn n_step_transitions_sum_discounted_rewards_within_one_episode() {
        // Step t observes t, earns t and leads to t + 1; episodes of 7 steps.
        let r = filled(1, 40, 7, 40);
        let mut batch = Batch::with_skill_dim(200, 1, 1, 1);
        let (mut rw, mut d) = (vec![0.0; 200], vec![0.0; 200]);
        r.sample_transitions(
            &mut Seeds::new(2).fork("replay", 0),
            3,
            0.5,
            &mut batch,
            &mut rw,
            &mut d,
        );
        for i in 0..200 {
            let t = batch.s[(i, 0)];
            assert_eq!(
                (t as usize) / 7,
                (t as usize + 2) / 7,
                "the window left its episode at {t}"
            );
            assert_eq!(batch.s_next[(i, 0)], t + 3.0);
            assert_eq!(rw[i], t + 0.5 * (t + 1.0) + 0.25 * (t + 2.0));
            assert_eq!(d[i], 0.125);
        }
    }

    #[test]
    fn no_window_fits_in_episodes_shorter_than_the_horizon() {
        let r = filled(1, 50, 2, 50);
        assert!(!r.can_sample(3, 1));
        assert!(r.can_sample(2, 1));
        assert!(!r.can_sample(2, 51));
    }

    #[test]
    fn a_saved_replay_restores_exactly_and_a_foreign_one_is_refused() {
        let r = filled(3, 20, 7, 53);
        let mut snap = midl_core::snapshot::Snapshot::new();
        let states = r.save(&mut snap);
        let mut back = Replay::new(&[0, 1, 2], 3, 60, 1, 1, 1);
        back.restore(&mut snap.clone(), states.clone()).unwrap();
        assert_eq!(format!("{back:?}"), format!("{r:?}"));
        let mut other = Replay::new(&[0, 1], 3, 40, 1, 1, 1);
        assert!(other.restore(&mut snap, states).is_err());
    }
}
