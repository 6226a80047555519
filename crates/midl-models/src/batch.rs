//! A minibatch of transitions `(s, a, s', z)` and their skill vectors, owned and reused across
//! steps.

use midl_core::{Float, Mat};

use crate::{Error, Result};

/// A minibatch of transitions: row `i` is `(s_i, a_i, s'_i)` collected by skill `z_i`.
///
/// The buffers are plain owned matrices so that a replay buffer can sample into the same
/// `Batch` every step without allocating. `z[i] == num_members` marks a row of the exploration
/// skill `z'` (Algorithm 1), which has no member of its own.
///
/// Methods whose skills are vectors rather than member indices (URLB's DIAYN, APS, CIC, SMM:
/// its `meta`) carry each row's vector in [`skill`](Self::skill); it has no columns for the
/// others.
#[derive(Clone, Debug, PartialEq)]
pub struct Batch<T: Float = f32> {
    /// States `s`: (n, state_dim).
    pub s: Mat<T>,
    /// Actions `a`: (n, action_dim).
    pub a: Mat<T>,
    /// Next states `s'`: (n, state_dim).
    pub s_next: Mat<T>,
    /// The skill that collected each row, in `0..=num_members`: n entries.
    pub z: Vec<usize>,
    /// The skill vector each row was collected with (a one-hot, APS's task `w`, CIC's `z`):
    /// `(n, skill_dim)`, `(n, 0)` for methods whose skills are member indices.
    pub skill: Mat<T>,
}

impl<T: Float> Batch<T> {
    /// A batch of `n` zero transitions, all of skill 0, without skill vectors, to be filled in
    /// place.
    pub fn zeros(n: usize, state_dim: usize, action_dim: usize) -> Self {
        Self::with_skill_dim(n, state_dim, action_dim, 0)
    }

    /// A batch of `n` zero transitions with skill vectors of `skill_dim` features.
    pub fn with_skill_dim(n: usize, state_dim: usize, action_dim: usize, skill_dim: usize) -> Self {
        Self {
            s: Mat::zeros(n, state_dim),
            a: Mat::zeros(n, action_dim),
            s_next: Mat::zeros(n, state_dim),
            z: vec![0; n],
            skill: Mat::zeros(n, skill_dim),
        }
    }

    /// Width of the skill vectors (0 without).
    pub fn skill_dim(&self) -> usize {
        self.skill.ncols()
    }

    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.z.len()
    }

    /// Whether the batch holds no transition.
    pub fn is_empty(&self) -> bool {
        self.z.is_empty()
    }

    /// Width of `s` and `s'`.
    pub fn state_dim(&self) -> usize {
        self.s.ncols()
    }

    /// Width of `a`.
    pub fn action_dim(&self) -> usize {
        self.a.ncols()
    }

    /// Checks the shapes against `(state_dim, action_dim)` (panics: a shape bug is a
    /// programming error) and the skills against `num_members` (an error: bad data).
    ///
    /// # Errors
    /// [`Error::SkillOutOfRange`] for the first row whose skill exceeds `num_members`.
    #[track_caller]
    pub fn check(&self, state_dim: usize, action_dim: usize, num_members: usize) -> Result<()> {
        let n = self.z.len();
        assert_eq!(
            (self.s.nrows(), self.s.ncols()),
            (n, state_dim),
            "Batch: s must be (n, state_dim)"
        );
        assert_eq!(
            (self.a.nrows(), self.a.ncols()),
            (n, action_dim),
            "Batch: a must be (n, action_dim)"
        );
        assert_eq!(
            (self.s_next.nrows(), self.s_next.ncols()),
            (n, state_dim),
            "Batch: s_next must be (n, state_dim)"
        );
        assert_eq!(self.skill.nrows(), n, "Batch: skill must have n rows");
        match self.z.iter().position(|&z| z > num_members) {
            Some(row) => Err(Error::SkillOutOfRange {
                row,
                z: self.z[row],
                max: num_members,
            }),
            None => Ok(()),
        }
    }
}
