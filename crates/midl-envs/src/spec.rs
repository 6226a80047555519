//! Observation and action spaces ([`BoxSpec`]) and the description of an environment
//! ([`EnvSpec`]).

use crate::{Error, Result};

/// A box `[low_0, high_0] × … × [low_{d-1}, high_{d-1}]` in `f64`, as Gymnasium's `Box` space.
///
/// An unbounded coordinate has `low = -inf` and/or `high = +inf`.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxSpec {
    /// Lower bound of every coordinate, length `dim`.
    pub low: Vec<f64>,
    /// Upper bound of every coordinate, length `dim`.
    pub high: Vec<f64>,
}

impl BoxSpec {
    /// A box with the given bounds.
    ///
    /// Panics if the lengths differ, a bound is NaN or `low > high`: specs are written by
    /// environment authors, so a bad one is a programming error.
    #[track_caller]
    pub fn new(low: Vec<f64>, high: Vec<f64>) -> Self {
        assert_eq!(
            low.len(),
            high.len(),
            "BoxSpec: low and high have different lengths"
        );
        for (i, (&l, &h)) in low.iter().zip(&high).enumerate() {
            assert!(
                l <= h,
                "BoxSpec: coordinate {i} has low {l} > high {h} (or a NaN bound)"
            );
        }
        BoxSpec { low, high }
    }

    /// The box `[-bound, bound]^dim`.
    #[track_caller]
    pub fn symmetric(dim: usize, bound: f64) -> Self {
        BoxSpec::new(vec![-bound; dim], vec![bound; dim])
    }

    /// The box `(-inf, inf)^dim`.
    pub fn unbounded(dim: usize) -> Self {
        BoxSpec::symmetric(dim, f64::INFINITY)
    }

    /// Number of coordinates.
    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// Whether both bounds of coordinate `i` are finite.
    pub fn is_bounded(&self, i: usize) -> bool {
        self.low[i].is_finite() && self.high[i].is_finite()
    }

    /// Whether every bound is finite.
    pub fn is_fully_bounded(&self) -> bool {
        (0..self.dim()).all(|i| self.is_bounded(i))
    }

    /// Whether `x` lies in the box (bounds included); a NaN coordinate never does.
    #[track_caller]
    pub fn contains(&self, x: &[f64]) -> bool {
        assert_eq!(x.len(), self.dim(), "BoxSpec::contains: wrong length");
        x.iter()
            .zip(self.low.iter().zip(&self.high))
            .all(|(&v, (&l, &h))| l <= v && v <= h)
    }

    /// Checks an action against this box: every coordinate must be finite and within bounds.
    ///
    /// Returns [`Error::InvalidAction`] naming the first bad coordinate; panics if the length is
    /// wrong. Allocates nothing on success.
    #[track_caller]
    pub fn check_action(&self, action: &[f64]) -> Result<()> {
        assert_eq!(
            action.len(),
            self.dim(),
            "action has length {}, the action spec has {}",
            action.len(),
            self.dim()
        );
        for (index, (&value, (&low, &high))) in action
            .iter()
            .zip(self.low.iter().zip(&self.high))
            .enumerate()
        {
            if !(value.is_finite() && low <= value && value <= high) {
                return Err(Error::InvalidAction {
                    index,
                    value,
                    low,
                    high,
                });
            }
        }
        Ok(())
    }
}

/// What a caller needs to know about an environment before running it.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvSpec {
    /// The environment's name, e.g. `point_mass_wind`.
    pub name: String,
    /// Observation space; observations are `f64`, `observation.dim()` of them.
    pub observation: BoxSpec,
    /// Action space; actions are `f64`, `action.dim()` of them, and must lie in the box.
    pub action: BoxSpec,
    /// Length of the vector that `state`/`set_state` exchange.
    pub state_dim: usize,
    /// Number of `step` calls after which an episode is truncated, if any.
    pub time_limit: Option<usize>,
    /// Names of the downstream tasks, in a fixed order; the first is the default.
    pub tasks: Vec<String>,
}

impl EnvSpec {
    /// The [`Error::UnknownTask`] for a name this environment does not define, listing the
    /// valid ones.
    pub fn unknown_task(&self, name: &str) -> Error {
        Error::UnknownTask {
            env: self.name.clone(),
            name: name.to_owned(),
            valid: self.tasks.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_action_names_index_and_value() {
        let spec = BoxSpec::symmetric(3, 0.5);
        assert!(spec.check_action(&[0.5, -0.5, 0.0]).is_ok());
        let err = spec.check_action(&[0.1, f64::NAN, 0.0]).unwrap_err();
        match err {
            Error::InvalidAction {
                index,
                value,
                low,
                high,
            } => {
                assert_eq!(index, 1);
                assert!(value.is_nan());
                assert_eq!((low, high), (-0.5, 0.5));
            }
            other => panic!("unexpected error {other:?}"),
        }
        let msg = spec.check_action(&[0.0, 0.0, 0.6]).unwrap_err().to_string();
        assert!(msg.contains("action[2]") && msg.contains("0.6"), "{msg}");
        assert!(spec.check_action(&[f64::INFINITY, 0.0, 0.0]).is_err());
    }

    #[test]
    fn unbounded_box_accepts_large_values_but_not_nan() {
        let spec = BoxSpec::unbounded(2);
        assert!(!spec.is_bounded(0));
        assert!(spec.contains(&[1e300, -1e300]));
        assert!(!spec.contains(&[f64::NAN, 0.0]));
    }

    #[test]
    #[should_panic(expected = "low 1 > high 0")]
    fn inverted_bounds_panic() {
        BoxSpec::new(vec![1.0], vec![0.0]);
    }

    #[test]
    fn unknown_task_lists_valid_ones() {
        let spec = EnvSpec {
            name: "toy".into(),
            observation: BoxSpec::unbounded(1),
            action: BoxSpec::symmetric(1, 1.0),
            state_dim: 1,
            time_limit: None,
            tasks: vec!["reward_free".into(), "reach".into()],
        };
        let msg = spec.unknown_task("run").to_string();
        assert_eq!(
            msg,
            "unknown task `run` for environment `toy`; valid tasks: reward_free, reach"
        );
    }
}
