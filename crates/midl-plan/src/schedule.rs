//! TD-MPC's planner schedules (reference §1.4, steps 2 and 5): the horizon grows and the std
//! lower bound shrinks linearly over the first agent steps of training.

use serde::{Deserialize, Serialize};

use crate::{Error, Planner, Result};

/// TD-MPC's `linear(init, final, duration)` schedule (`tdmpc:src/algorithm/helper.py`,
/// `linear_schedule`): `(1 − mix) · init + mix · final` with `mix = clamp(step / duration, 0,
/// 1)`. In a config file every key is required and an unknown key is an error.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinearSchedule {
    /// The value at step 0; finite.
    pub init: f64,
    /// The value from step `duration` on; finite.
    #[serde(rename = "final")]
    pub final_value: f64,
    /// Agent steps from `init` to `final`; 0 gives `final` from the start.
    pub duration: u64,
}

impl LinearSchedule {
    /// The value at agent step `step`.
    pub fn value(&self, step: u64) -> f64 {
        let mix = if self.duration == 0 {
            1.0
        } else {
            (step as f64 / self.duration as f64).clamp(0.0, 1.0)
        };
        (1.0 - mix) * self.init + mix * self.final_value
    }

    fn validate(&self, key: &str) -> Result<()> {
        for (name, v) in [("init", self.init), ("final", self.final_value)] {
            if !v.is_finite() {
                return Err(Error::config(format!("{key}.{name}"), v, "must be finite"));
            }
        }
        Ok(())
    }
}

/// The two schedules TD-MPC applies to its planner. Defaults are TD-MPC's
/// (`tdmpc:cfgs/default.yaml`, reference §1.5); in a config file every key is optional and
/// an unknown key is an error.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlannerSchedules {
    /// The planning horizon, `int(min(max_horizon, horizon.value(step)))`, at least 1.
    /// Default `linear(1, 5, 25000)` (TD-MPC `horizon_schedule`).
    pub horizon: LinearSchedule,
    /// The lower bound of the sampling std, `std.value(step)`, within `[0, max_std]`.
    /// Default `linear(0.5, 0.05, 25000)` (TD-MPC `std_schedule`, ending at `min_std`).
    pub std: LinearSchedule,
}

impl Default for PlannerSchedules {
    fn default() -> Self {
        PlannerSchedules::tdmpc()
    }
}

impl PlannerSchedules {
    /// TD-MPC's schedules: horizon `linear(1, 5, 25000)`, std bound `linear(0.5, 0.05, 25000)`.
    pub fn tdmpc() -> Self {
        PlannerSchedules {
            horizon: LinearSchedule {
                init: 1.0,
                final_value: 5.0,
                duration: 25_000,
            },
            std: LinearSchedule {
                init: 0.5,
                final_value: 0.05,
                duration: 25_000,
            },
        }
    }

    /// Checks every value; the error names the key (`horizon.init`, `std.final`, ...).
    pub fn validate(&self) -> Result<()> {
        self.horizon.validate("horizon")?;
        self.std.validate("std")?;
        for (name, v) in [
            ("init", self.horizon.init),
            ("final", self.horizon.final_value),
        ] {
            if v < 1.0 {
                return Err(Error::config(
                    format!("horizon.{name}"),
                    v,
                    "must be at least 1",
                ));
            }
        }
        for (name, v) in [("init", self.std.init), ("final", self.std.final_value)] {
            if v < 0.0 {
                return Err(Error::config(
                    format!("std.{name}"),
                    v,
                    "must be non-negative",
                ));
            }
        }
        Ok(())
    }

    /// The horizon at agent step `step` for a planner whose buffers hold `max_horizon` steps:
    /// `int(min(max_horizon, horizon.value(step)))`, as TD-MPC's `plan` computes it.
    pub fn horizon_at(&self, step: u64, max_horizon: usize) -> usize {
        (self.horizon.value(step).min(max_horizon as f64) as usize).max(1)
    }

    /// The std lower bound at agent step `step`.
    pub fn std_at(&self, step: u64) -> f32 {
        self.std.value(step) as f32
    }

    /// Sets `planner`'s horizon and std lower bound to their values at agent step `step`.
    ///
    /// TD-MPC's training loop passes `plan` the agent step at which the episode started
    /// (`tdmpc:src/train.py`), so its horizon changes only between episodes, and refreshes
    /// the std bound in every update; call this at those points to plan as it does. A std
    /// bound above the planner's `max_std` is an [`Error::InvalidConfig`] naming
    /// `std_lower_bound`.
    pub fn apply(&self, planner: &mut dyn Planner, step: u64) -> Result<()> {
        planner.set_horizon(self.horizon_at(step, planner.max_horizon()))?;
        planner.set_std_lower_bound(self.std_at(step))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Mppi, MppiConfig};

    #[test]
    fn tdmpc_schedules_at_known_steps() {
        let s = PlannerSchedules::tdmpc();
        s.validate().unwrap();
        // linear(1, 5, 25000): 1 + 4·step/25000, then int(min(5, ·)).
        assert_eq!(s.horizon_at(0, 5), 1);
        assert_eq!(s.horizon_at(6_249, 5), 1);
        assert_eq!(s.horizon_at(6_250, 5), 2);
        assert_eq!(s.horizon_at(18_750, 5), 4);
        assert_eq!(s.horizon_at(24_999, 5), 4);
        assert_eq!(s.horizon_at(25_000, 5), 5);
        assert_eq!(s.horizon_at(1_000_000, 5), 5);
        assert_eq!(s.horizon_at(1_000_000, 3), 3);
        assert!((s.std_at(0) - 0.5).abs() < 1e-7);
        assert!((s.std_at(12_500) - 0.275).abs() < 1e-7);
        assert!((s.std_at(30_000) - 0.05).abs() < 1e-7);

        let mut mppi = Mppi::new(MppiConfig::tdmpc(), 3, 2).unwrap();
        s.apply(&mut mppi, 12_500).unwrap();
        assert_eq!(mppi.horizon(), 3);
        assert!((mppi.std_lower_bound() - 0.275).abs() < 1e-7);
    }

    #[test]
    fn schedules_read_from_toml_and_name_bad_keys() {
        let s: PlannerSchedules =
            toml::from_str("std = { init = 1.0, final = 0.1, duration = 100 }").unwrap();
        assert_eq!(s.horizon, PlannerSchedules::tdmpc().horizon);
        assert_eq!(s.std.value(50), 0.55);
        let err = toml::from_str::<PlannerSchedules>("std = { init = 1.0, final = 0.1 }")
            .unwrap_err()
            .to_string();
        assert!(err.contains("duration"), "{err}");
        let bad = PlannerSchedules {
            horizon: LinearSchedule {
                init: 0.0,
                final_value: 5.0,
                duration: 10,
            },
            ..PlannerSchedules::tdmpc()
        };
        let err = bad.validate().unwrap_err();
        assert!(
            matches!(&err, Error::InvalidConfig { key, .. } if key == "horizon.init"),
            "{err}"
        );
        let mut mppi = Mppi::new(MppiConfig::tdmpc(), 3, 2).unwrap();
        let high = PlannerSchedules {
            std: LinearSchedule {
                init: 3.0,
                final_value: 3.0,
                duration: 0,
            },
            ..PlannerSchedules::tdmpc()
        };
        let err = high.apply(&mut mppi, 0).unwrap_err();
        assert!(
            matches!(&err, Error::InvalidConfig { key, .. } if key == "std_lower_bound"),
            "{err}"
        );
    }
}
