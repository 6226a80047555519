//! The four-corner reach tasks that `reacher` and `point_mass` share (URLB's jaco reach tasks
//! in the plane), plus the reward-free mode.

/// The task names, in spec order; `reward_free` (reward 0) is the default.
pub(crate) const TASKS: [&str; 5] = [
    "reward_free",
    "reach_top_left",
    "reach_top_right",
    "reach_bottom_left",
    "reach_bottom_right",
];

/// Which reward `step` returns: none, or the reach target with signs `(sx, sy)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Task {
    RewardFree,
    Reach { index: usize, signs: [f64; 2] },
}

impl Task {
    /// The task of a name in [`TASKS`], `None` for any other name.
    pub(crate) fn from_name(name: &str) -> Option<Self> {
        let signs = match name {
            "reward_free" => return Some(Task::RewardFree),
            "reach_top_left" => [-1.0, 1.0],
            "reach_top_right" => [1.0, 1.0],
            "reach_bottom_left" => [-1.0, -1.0],
            "reach_bottom_right" => [1.0, -1.0],
            _ => return None,
        };
        let index = TASKS.iter().position(|t| *t == name).expect("listed");
        Some(Task::Reach { index, signs })
    }

    /// The task's name in [`TASKS`].
    pub(crate) fn name(self) -> &'static str {
        match self {
            Task::RewardFree => TASKS[0],
            Task::Reach { index, .. } => TASKS[index],
        }
    }

    /// The target at `(±offset, ±offset)`, `None` for `reward_free`.
    pub(crate) fn target(self, offset: f64) -> Option<[f64; 2]> {
        match self {
            Task::RewardFree => None,
            Task::Reach { signs, .. } => Some([signs[0] * offset, signs[1] * offset]),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_name_round_trips_and_targets_sit_in_their_corner() {
        for name in TASKS {
            assert_eq!(Task::from_name(name).unwrap().name(), name);
        }
        assert_eq!(Task::from_name("reach_top"), None);
        assert_eq!(Task::from_name("reward_free").unwrap().target(0.1), None);
        assert_eq!(
            Task::from_name("reach_bottom_left").unwrap().target(0.1),
            Some([-0.1, -0.1])
        );
        assert_eq!(
            Task::from_name("reach_top_right").unwrap().target(0.2),
            Some([0.2, 0.2])
        );
    }
}
