//! Replay with one sub-buffer `D_z` per skill (Algorithm 1, line 2: `D = [D_1, ..., D_|Z|]`).
//!
//! Skill `z` stores its transitions in `D_z`; the exploration skill `z'` has its own sub-buffer,
//! the last one. Each sub-buffer is a ring of fixed capacity allocated once, so pushing and
//! sampling allocate nothing. Transitions are stored in `f32`, as they are trained on.
//!
//! Sampling is uniform over the union of all sub-buffers (paper G.2: "the batch of data uniform
//! sampled from the combined buffer of all D_z"); each sampled row keeps the skill that collected
//! it, which is what the per-skill matching (Eq. 26) and the skill-conditioned reward read.

use midl_core::rng::{below, Rng};
use midl_models::Batch;

/// One skill's ring of transitions.
#[derive(Debug, Clone)]
struct SubBuffer {
    /// `s` of each slot: capacity × state_dim.
    s: Vec<f32>,
    /// `a` of each slot: capacity × action_dim.
    a: Vec<f32>,
    /// `s'` of each slot: capacity × state_dim.
    s_next: Vec<f32>,
    /// 1 where the episode continues after the transition, 0 where it terminated (no
    /// bootstrapping past a terminal state; a time-limit truncation keeps 1).
    not_done: Vec<f32>,
    /// Number of filled slots.
    len: usize,
    /// The slot the next push writes.
    next: usize,
}

/// One sub-buffer's storage, as [`SkillReplay::raw`] lends it out for checkpoints.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RawSubBuffer<'a> {
    /// `s` of each slot: capacity × state_dim.
    pub s: &'a [f32],
    /// `a` of each slot: capacity × action_dim.
    pub a: &'a [f32],
    /// `s'` of each slot: capacity × state_dim.
    pub s_next: &'a [f32],
    /// `not_done` of each slot: capacity.
    pub not_done: &'a [f32],
    /// Filled slots.
    pub len: usize,
    /// The slot the next push writes.
    pub next: usize,
}

/// Per-skill replay: `num_skills` sub-buffers of `capacity` transitions each.
#[derive(Debug, Clone)]
pub struct SkillReplay {
    state_dim: usize,
    action_dim: usize,
    capacity: usize,
    buffers: Vec<SubBuffer>,
}

impl SkillReplay {
    /// Allocates `num_skills` sub-buffers of `capacity` transitions (skills `0..num_skills`; for
    /// MIDL the last one is `z'`).
    ///
    /// # Panics
    /// If `num_skills` or `capacity` is zero.
    #[track_caller]
    pub fn new(num_skills: usize, capacity: usize, state_dim: usize, action_dim: usize) -> Self {
        assert!(
            num_skills > 0 && capacity > 0,
            "SkillReplay needs at least one skill and one slot"
        );
        let sub = SubBuffer {
            s: vec![0.0; capacity * state_dim],
            a: vec![0.0; capacity * action_dim],
            s_next: vec![0.0; capacity * state_dim],
            not_done: vec![0.0; capacity],
            len: 0,
            next: 0,
        };
        Self {
            state_dim,
            action_dim,
            capacity,
            buffers: vec![sub; num_skills],
        }
    }

    /// Number of sub-buffers.
    pub fn num_skills(&self) -> usize {
        self.buffers.len()
    }

    /// Transitions each sub-buffer holds at most.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Transitions stored in `D_z`.
    pub fn len_of(&self, z: usize) -> usize {
        self.buffers[z].len
    }

    /// Transitions stored over all sub-buffers.
    pub fn len(&self) -> usize {
        self.buffers.iter().map(|b| b.len).sum()
    }

    /// Whether no transition is stored.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Stores `(s, a, s')` in `D_z`, overwriting its oldest transition when full. `terminated`
    /// marks a terminal `s'` (not a time-limit truncation).
    ///
    /// s, s_next: (state_dim), a: (action_dim).
    #[track_caller]
    pub fn push(&mut self, z: usize, s: &[f64], a: &[f64], s_next: &[f64], terminated: bool) {
        let (ds, da) = (self.state_dim, self.action_dim);
        assert_eq!(
            (s.len(), a.len(), s_next.len()),
            (ds, da, ds),
            "SkillReplay::push: lengths"
        );
        let capacity = self.capacity;
        let b = &mut self.buffers[z];
        let i = b.next;
        copy_f32(&mut b.s[i * ds..(i + 1) * ds], s);
        copy_f32(&mut b.a[i * da..(i + 1) * da], a);
        copy_f32(&mut b.s_next[i * ds..(i + 1) * ds], s_next);
        b.not_done[i] = if terminated { 0.0 } else { 1.0 };
        b.next = (i + 1) % capacity;
        b.len = (b.len + 1).min(capacity);
    }

    /// Fills `batch` (and `not_done`, one entry per row) with transitions drawn uniformly, with
    /// replacement, from the union of all sub-buffers.
    ///
    /// # Panics
    /// If the replay is empty, or the batch shapes disagree with the replay's dimensions.
    #[track_caller]
    pub fn sample(&self, rng: &mut Rng, batch: &mut Batch, not_done: &mut [f32]) {
        let n = batch.len();
        let total = self.len();
        assert!(total > 0, "SkillReplay::sample on an empty replay");
        assert_eq!(
            not_done.len(),
            n,
            "SkillReplay::sample: not_done must have one entry per row"
        );
        assert_eq!(
            (batch.state_dim(), batch.action_dim()),
            (self.state_dim, self.action_dim)
        );
        for row in 0..n {
            let mut i = below(rng, total);
            let mut z = 0;
            while i >= self.buffers[z].len {
                i -= self.buffers[z].len;
                z += 1;
            }
            self.write_row(z, i, row, batch, not_done);
        }
    }

    /// Copies slot `i` of `D_z` into row `row` of `batch`.
    fn write_row(&self, z: usize, i: usize, row: usize, batch: &mut Batch, not_done: &mut [f32]) {
        let (ds, da) = (self.state_dim, self.action_dim);
        let b = &self.buffers[z];
        for j in 0..ds {
            batch.s[(row, j)] = b.s[i * ds + j];
            batch.s_next[(row, j)] = b.s_next[i * ds + j];
        }
        for j in 0..da {
            batch.a[(row, j)] = b.a[i * da + j];
        }
        batch.z[row] = z;
        not_done[row] = b.not_done[i];
    }

    /// The dimensions `(state_dim, action_dim)` of a transition.
    pub fn dims(&self) -> (usize, usize) {
        (self.state_dim, self.action_dim)
    }

    /// Sub-buffer `z` as a checkpoint saves it: `s`, `a`, `s'` and `not_done` of every slot
    /// (filled or not), the number of filled slots and the slot the next push writes.
    pub(crate) fn raw(&self, z: usize) -> RawSubBuffer<'_> {
        let b = &self.buffers[z];
        RawSubBuffer {
            s: &b.s,
            a: &b.a,
            s_next: &b.s_next,
            not_done: &b.not_done,
            len: b.len,
            next: b.next,
        }
    }

    /// Restores sub-buffer `z` from what [`raw`](Self::raw) gave; the slices must have the
    /// lengths `raw` gives. Returns a sentence naming what is wrong otherwise.
    pub(crate) fn restore_raw(
        &mut self,
        z: usize,
        raw: RawSubBuffer<'_>,
    ) -> std::result::Result<(), String> {
        let capacity = self.capacity;
        let b = &mut self.buffers[z];
        if raw.s.len() != b.s.len()
            || raw.a.len() != b.a.len()
            || raw.s_next.len() != b.s_next.len()
            || raw.not_done.len() != b.not_done.len()
        {
            return Err(format!(
                "sub-buffer {z} has other shapes than this replay's"
            ));
        }
        if raw.len > capacity || raw.next >= capacity {
            return Err(format!(
                "sub-buffer {z} holds {} transitions with next slot {}, capacity {capacity}",
                raw.len, raw.next
            ));
        }
        b.s.copy_from_slice(raw.s);
        b.a.copy_from_slice(raw.a);
        b.s_next.copy_from_slice(raw.s_next);
        b.not_done.copy_from_slice(raw.not_done);
        b.len = raw.len;
        b.next = raw.next;
        Ok(())
    }

    /// The states `s` stored in `D_z`, oldest first: len_of(z) × state_dim, row-major.
    pub fn states_of(&self, z: usize) -> Vec<f32> {
        let b = &self.buffers[z];
        let ds = self.state_dim;
        let start = if b.len < self.capacity { 0 } else { b.next };
        (0..b.len)
            .flat_map(|k| {
                let i = (start + k) % self.capacity;
                b.s[i * ds..(i + 1) * ds].iter().copied()
            })
            .collect()
    }
}

fn copy_f32(dst: &mut [f32], src: &[f64]) {
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = s as f32;
    }
}

#[cfg(test)]
mod tests {
    use midl_core::rng::Seeds;

    use super::*;

    #[test]
    fn rows_keep_their_skill_and_sampling_covers_the_union() {
        let mut replay = SkillReplay::new(3, 4, 2, 1);
        for k in 0..5 {
            let v = k as f64;
            replay.push(k % 3, &[v, -v], &[0.5 * v], &[v + 1.0, -v - 1.0], k == 4);
        }
        assert_eq!(
            (replay.len_of(0), replay.len_of(1), replay.len_of(2)),
            (2, 2, 1)
        );
        let mut batch = Batch::zeros(200, 2, 1);
        let mut not_done = vec![0.0; 200];
        replay.sample(
            &mut Seeds::new(0).fork("replay", 0),
            &mut batch,
            &mut not_done,
        );
        let mut seen = [false; 5];
        for (row, &nd) in not_done.iter().enumerate() {
            let k = batch.s[(row, 0)] as usize;
            seen[k] = true;
            assert_eq!(batch.z[row], k % 3);
            assert_eq!(batch.s[(row, 1)], -(k as f32));
            assert_eq!(batch.a[(row, 0)], 0.5 * k as f32);
            assert_eq!(batch.s_next[(row, 0)], k as f32 + 1.0);
            assert_eq!(nd, if k == 4 { 0.0 } else { 1.0 });
        }
        assert!(
            seen.iter().all(|&s| s),
            "every stored transition is drawn: {seen:?}"
        );
    }

    #[test]
    fn a_full_sub_buffer_overwrites_its_oldest_transition() {
        let mut replay = SkillReplay::new(1, 3, 1, 1);
        for k in 0..5 {
            replay.push(0, &[k as f64], &[0.0], &[0.0], false);
        }
        assert_eq!(replay.len(), 3);
        assert_eq!(replay.states_of(0), vec![2.0, 3.0, 4.0]);
    }
}
