//! [`SequenceReplay`]: the agent steps of a latent run, sampled as TOLD's windows of `H + 1`
//! observations (reference §1.3) and as single transitions for the skill policies.
//!
//! One ring of fixed capacity, allocated once, holds every agent step with the skill that
//! collected it: the union of Algorithm 1's `D_z`, which both TOLD (paper G.2: "uniform sampled
//! from the combined buffer of all D_z") and the skill policies sample from, each row keeping
//! its skill label. A window never crosses an episode boundary or the ring's write position.
//! Sampling is uniform (TD-MPC samples windows by prioritised replay, α = 0.6; a documented
//! simplification of the short runs here).

use midl_core::rng::{below, Rng};
use midl_models::{Batch, SequenceBatch};

/// A ring of agent steps; see the [module docs](self).
#[derive(Debug, Clone)]
pub struct SequenceReplay {
    obs_dim: usize,
    action_dim: usize,
    capacity: usize,
    /// `s_t` of each slot: capacity × obs_dim.
    obs: Vec<f32>,
    /// `s_{t+1}` of each slot.
    next_obs: Vec<f32>,
    /// `a_t` of each slot, in `[-1, 1]`.
    actions: Vec<f32>,
    /// The task reward of the step (0 when reward-free).
    rewards: Vec<f32>,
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

impl SequenceReplay {
    /// An empty replay of `capacity` agent steps.
    pub fn new(capacity: usize, obs_dim: usize, action_dim: usize) -> Self {
        SequenceReplay {
            obs_dim,
            action_dim,
            capacity,
            obs: vec![0.0; capacity * obs_dim],
            next_obs: vec![0.0; capacity * obs_dim],
            actions: vec![0.0; capacity * action_dim],
            rewards: vec![0.0; capacity],
            skills: vec![0; capacity],
            episodes: vec![0; capacity],
            terminated: vec![false; capacity],
            len: 0,
            next: 0,
            run: 0,
            longest_run: 0,
        }
    }

    /// Steps held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether nothing is held yet.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Stores one agent step of episode `episode` (a counter the caller increments per
    /// episode), overwriting the oldest when full.
    #[allow(clippy::too_many_arguments)]
    pub fn push(
        &mut self,
        episode: u64,
        skill: usize,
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
    pub fn can_sample(&self, horizon: usize) -> bool {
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

    /// Fills `batch` (its horizon `H` and batch size `B` as allocated) with `B` windows drawn
    /// uniformly among those that lie within one episode: `s_0 .. s_H`, `a_0 .. a_{H−1}`, the
    /// stored rewards, and each window's skill (that of its first step). Callers check
    /// [`can_sample`](Self::can_sample) first.
    ///
    /// # Panics
    /// If no window fits after many draws (the caller did not check), or a shape differs.
    pub fn sample_sequences(&self, rng: &mut Rng, batch: &mut SequenceBatch) {
        let b = batch.batch_size();
        let h = batch.rewards.len() / b;
        assert_eq!(batch.obs.ncols(), self.obs_dim, "replay: obs width");
        assert_eq!(
            batch.actions.ncols(),
            self.action_dim,
            "replay: action width"
        );
        let (o, a) = (self.obs_dim, self.action_dim);
        for i in 0..b {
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
    }

    /// Fills `batch` with `batch.len()` single transitions drawn uniformly, their skills, and
    /// `not_done` (0 after a terminal state).
    pub fn sample_transitions(&self, rng: &mut Rng, batch: &mut Batch, not_done: &mut [f32]) {
        let (o, a) = (self.obs_dim, self.action_dim);
        for (i, nd) in not_done.iter_mut().enumerate().take(batch.len()) {
            let s = self.slot(below(rng, self.len));
            for j in 0..o {
                batch.s[(i, j)] = self.obs[s * o + j];
                batch.s_next[(i, j)] = self.next_obs[s * o + j];
            }
            for j in 0..a {
                batch.a[(i, j)] = self.actions[s * a + j];
            }
            batch.z[i] = self.skills[s];
            *nd = if self.terminated[s] { 0.0 } else { 1.0 };
        }
    }
}

/// Everything of a [`SequenceReplay`] a checkpoint holds.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct RawReplay {
    pub obs: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub skills: Vec<usize>,
    pub episodes: Vec<u64>,
    pub terminated: Vec<bool>,
    /// `len, next, run, longest_run`.
    pub counters: [usize; 4],
}

impl SequenceReplay {
    /// `(capacity, obs_dim, action_dim)`.
    pub(crate) fn dims(&self) -> (usize, usize, usize) {
        (self.capacity, self.obs_dim, self.action_dim)
    }

    /// A copy of the whole ring and its counters, for a checkpoint.
    pub(crate) fn raw(&self) -> RawReplay {
        RawReplay {
            obs: self.obs.clone(),
            next_obs: self.next_obs.clone(),
            actions: self.actions.clone(),
            rewards: self.rewards.clone(),
            skills: self.skills.clone(),
            episodes: self.episodes.clone(),
            terminated: self.terminated.clone(),
            counters: [self.len, self.next, self.run, self.longest_run],
        }
    }

    /// Restores what [`raw`](Self::raw) gave, or says why it does not fit this replay.
    pub(crate) fn restore_raw(&mut self, raw: RawReplay) -> std::result::Result<(), String> {
        let c = self.capacity;
        let [len, next, run, longest] = raw.counters;
        let fits = raw.obs.len() == self.obs.len()
            && raw.next_obs.len() == self.next_obs.len()
            && raw.actions.len() == self.actions.len()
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

    fn filled(capacity: usize, episode_len: usize, steps: usize) -> SequenceReplay {
        let mut r = SequenceReplay::new(capacity, 1, 1);
        for t in 0..steps {
            let ep = (t / episode_len) as u64;
            let x = t as f64;
            r.push(
                ep,
                ep as usize % 3,
                &[x],
                &[x / 1000.0],
                x,
                &[x + 1.0],
                false,
            );
        }
        r
    }

    #[test]
    fn windows_are_consecutive_steps_of_one_episode() {
        // Episodes of 7 steps in a ring of 20 that has wrapped: every window must be
        // s_t, s_{t+1}, ... of one episode, with its rewards and first step's skill.
        let r = filled(20, 7, 53);
        let (h, b) = (3, 64);
        let mut batch = SequenceBatch::zeros(h, b, 1, 1);
        let mut rng = Seeds::new(0).fork("replay", 0);
        r.sample_sequences(&mut rng, &mut batch);
        for i in 0..b {
            let s0 = batch.obs[(i, 0)];
            let ep = (s0 as usize) / 7;
            assert!(s0 >= 33.0, "a sampled step was overwritten: {s0}");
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
            assert_eq!(batch.skills[i], ep % 3);
        }
    }

    #[test]
    fn no_window_fits_in_episodes_shorter_than_the_horizon() {
        let r = filled(50, 2, 50);
        assert!(!r.can_sample(3));
        assert!(r.can_sample(2));
    }
}
