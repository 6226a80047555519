//! The paper's toy (Section 4.1, Figure 2, Appendix H.2): a 2-D point mass pushed by a wind
//! that depends on the quadrant it is in, `s' = s + a + w(s)`.
//!
//! # Quadrants and the axes
//!
//! Quadrants are numbered counter-clockwise as in mathematics, indices 0..4 for I..IV:
//! I `(+,+)`, II `(-,+)`, III `(-,-)`, IV `(+,-)`. A coordinate that is exactly zero, of either
//! sign, counts as positive ([`quadrant`] tests `x >= 0.0` and `y >= 0.0`), so the origin and
//! both positive half-axes belong to quadrant I, the negative x half-axis to II and the negative
//! y half-axis to IV. The paper writes `0.2·sign(s)` and leaves `sign(0)` open; NumPy's
//! `sign(0) = 0` would give a zero wind on the axes, a fifth dynamics that none of the four
//! learnable wind vectors of norm `0.2·√2` (paper H.2) can fit. With this rule every transition
//! is explained exactly by one of the four winds, so a four-member ensemble can fit all data.
//! (The PyTorch reference benchmark numbers its quadrants in another order, `(+,+), (-,+),
//! (+,-), (-,-)`; only the labels differ.)
//!
//! # The arena
//!
//! Nothing clips the state. The arena is the box `[-arena_half_width, arena_half_width]²`; a
//! step whose `s'` leaves it is still the exact transition `s' = s + a + w(s)`, returned with
//! `terminated = true`, after which the episode must be reset. Models therefore never see a
//! corrupted transition, and termination marks an arena boundary, not a goal. The observation
//! bounds are the arena plus one step's largest move, which also covers that last `s'`.
//!
//! With the defaults the arena is out of reach: starting in `[-1, 1]²` and moving at most
//! `0.1 + 0.2` per coordinate per step, a 100-step episode stays within `|s_i| <= 31 < 50`.
//! The default environment is thus the paper's unbounded toy with 100-step episodes, as in the
//! reference benchmark (`bench/README.md`: unbounded, reset to `U([-1, 1]²)` every 100 steps).
//!
//! With the default winds, each coordinate's wind (0.2) outweighs the largest action (0.1) and
//! points away from the axis, so an episode never leaves the quadrant it starts in: the reset
//! distribution, not the policy, decides which quadrants the data covers.

use rand::{Rng, RngCore};
use serde::{Deserialize, Deserializer, Serialize};

use crate::{BoxSpec, Env, EnvSpec, Error, Result, StepOutcome, TimeLimit};

/// The environment's name in specs and errors.
pub const NAME: &str = "point_mass_wind";

/// The tasks, in spec order. `reward_free` (reward 0, the paper's toy) is the default;
/// `reach_origin` rewards `-||s'||_2`, the objective of the reference benchmark's policy.
pub const TASKS: [&str; 2] = ["reward_free", "reach_origin"];

/// The quadrant of `s`, 0..4 for I `(+,+)`, II `(-,+)`, III `(-,-)`, IV `(+,-)`; zero counts
/// as positive (see the module docs).
pub fn quadrant(s: [f64; 2]) -> usize {
    match (s[0] >= 0.0, s[1] >= 0.0) {
        (true, true) => 0,
        (false, true) => 1,
        (false, false) => 2,
        (true, false) => 3,
    }
}

/// Configuration of [`PointMassWind`]; in a config file every key is optional and an unknown
/// key is an error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PointMassWindConfig {
    /// Wind of quadrants I, II, III, IV, exactly four `[wx, wy]` pairs. Default
    /// `0.2·(sign x, sign y)`: `[[0.2, 0.2], [-0.2, 0.2], [-0.2, -0.2], [0.2, -0.2]]`
    /// (paper Section 4.1 and H.2).
    #[serde(deserialize_with = "deserialize_winds")]
    pub winds: [[f64; 2]; 4],
    /// Actions lie in `[-action_bound, action_bound]²`; must be positive. Default 0.1 (the
    /// reference benchmark's toy, `bench/README.md`; the paper does not state it).
    pub action_bound: f64,
    /// Steps per episode, the time limit [`make`](Self::make) applies; at least 1. Default 100
    /// (the reference benchmark's toy).
    pub episode_length: usize,
    /// Lower corner of the uniform initial-state box. Default `[-1, -1]` (the reference
    /// benchmark's toy resets to `U([-1, 1]²)`).
    pub init_low: [f64; 2],
    /// Upper corner of the uniform initial-state box; `init_low <= init_high` per coordinate
    /// (equal gives a fixed start) and both inside the arena. Default `[1, 1]`.
    pub init_high: [f64; 2],
    /// Half width of the arena `[-a, a]²`; leaving it terminates the episode (module docs).
    /// Positive and finite. Default 50, out of reach of a default episode (midl's choice; the
    /// paper's toy is unbounded).
    pub arena_half_width: f64,
    /// Task whose reward `step` returns, one of [`TASKS`]. Default `reward_free` (the paper's
    /// toy has no reward).
    pub task: String,
}

impl Default for PointMassWindConfig {
    fn default() -> Self {
        PointMassWindConfig {
            winds: [[0.2, 0.2], [-0.2, 0.2], [-0.2, -0.2], [0.2, -0.2]],
            action_bound: 0.1,
            episode_length: 100,
            init_low: [-1.0, -1.0],
            init_high: [1.0, 1.0],
            arena_half_width: 50.0,
            task: TASKS[0].to_owned(),
        }
    }
}

fn deserialize_winds<'de, D: Deserializer<'de>>(d: D) -> Result<[[f64; 2]; 4], D::Error> {
    let winds = Vec::<[f64; 2]>::deserialize(d)?;
    let n = winds.len();
    winds.try_into().map_err(|_| {
        serde::de::Error::custom(format!(
            "`winds` needs exactly four [wx, wy] pairs (quadrants I, II, III, IV), got {n}"
        ))
    })
}

impl PointMassWindConfig {
    /// Checks every value against its documented range; the error names the key.
    pub fn validate(&self) -> Result<()> {
        for (q, w) in self.winds.iter().enumerate() {
            for (i, &v) in w.iter().enumerate() {
                if !v.is_finite() {
                    return Err(Error::config(
                        format!("winds[{q}][{i}]"),
                        v,
                        "must be finite",
                    ));
                }
            }
        }
        if !(self.action_bound.is_finite() && self.action_bound > 0.0) {
            return Err(Error::config(
                "action_bound",
                self.action_bound,
                "must be positive and finite",
            ));
        }
        if self.episode_length == 0 {
            return Err(Error::config(
                "episode_length",
                self.episode_length,
                "must be at least 1",
            ));
        }
        let a = self.arena_half_width;
        if !(a.is_finite() && a > 0.0) {
            return Err(Error::config(
                "arena_half_width",
                a,
                "must be positive and finite",
            ));
        }
        for i in 0..2 {
            let (lo, hi) = (self.init_low[i], self.init_high[i]);
            if !(lo.is_finite() && -a <= lo && lo <= a) {
                return Err(Error::config(
                    format!("init_low[{i}]"),
                    lo,
                    format!(
                        "must be finite and inside the arena [-{a}, {a}] of `arena_half_width`"
                    ),
                ));
            }
            if !(hi.is_finite() && -a <= hi && hi <= a) {
                return Err(Error::config(
                    format!("init_high[{i}]"),
                    hi,
                    format!(
                        "must be finite and inside the arena [-{a}, {a}] of `arena_half_width`"
                    ),
                ));
            }
            if lo > hi {
                return Err(Error::config(
                    format!("init_high[{i}]"),
                    hi,
                    format!("must be at least `init_low[{i}]` = {lo}"),
                ));
            }
        }
        if !TASKS.contains(&self.task.as_str()) {
            return Err(Error::config(
                "task",
                &self.task,
                format!("must be one of {}", TASKS.join(", ")),
            ));
        }
        Ok(())
    }

    /// The wind `w(s)`: the wind of the quadrant `s` is in.
    pub fn wind(&self, s: [f64; 2]) -> [f64; 2] {
        self.winds[quadrant(s)]
    }

    /// The environment as an agent runs it: [`PointMassWind`] under a [`TimeLimit`] of
    /// `episode_length` steps.
    pub fn make(&self) -> Result<TimeLimit<PointMassWind>> {
        Ok(TimeLimit::new(
            PointMassWind::new(self.clone())?,
            self.episode_length,
        ))
    }
}

/// Which reward `step` returns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Task {
    RewardFree,
    ReachOrigin,
}

impl Task {
    fn from_name(name: &str) -> Option<Self> {
        match name {
            "reward_free" => Some(Task::RewardFree),
            "reach_origin" => Some(Task::ReachOrigin),
            _ => None,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Task::RewardFree => TASKS[0],
            Task::ReachOrigin => TASKS[1],
        }
    }

    fn reward(self, next: [f64; 2]) -> f64 {
        match self {
            Task::RewardFree => 0.0,
            Task::ReachOrigin => -next[0].hypot(next[1]),
        }
    }
}

/// The quadrant-wind point mass without a time limit (use [`PointMassWindConfig::make`] for
/// episodes). Observation = state = position `(x, y)`; action = displacement `(dx, dy)`.
///
/// `step` computes `s' = (s + a) + w(s)` in that order, with `w` from [`quadrant`] and the
/// configured winds; see the module docs for the axes and the arena.
#[derive(Debug, Clone)]
pub struct PointMassWind {
    config: PointMassWindConfig,
    spec: EnvSpec,
    task: Task,
    s: [f64; 2],
    needs_reset: bool,
}

impl PointMassWind {
    /// A point mass with a validated config; it must be reset (or given a state) before `step`.
    pub fn new(config: PointMassWindConfig) -> Result<Self> {
        config.validate()?;
        let task = Task::from_name(&config.task).expect("validated task name");
        let a = config.arena_half_width;
        // Largest |w_i| over quadrants; the bound is evaluated as (arena + action) + wind, the
        // order `step` uses, so rounding cannot push an observation past it.
        let bound = |i: usize| {
            let w = config.winds.iter().map(|w| w[i].abs()).fold(0.0, f64::max);
            (a + config.action_bound) + w
        };
        let (bx, by) = (bound(0), bound(1));
        let spec = EnvSpec {
            name: NAME.to_owned(),
            observation: BoxSpec::new(vec![-bx, -by], vec![bx, by]),
            action: BoxSpec::symmetric(2, config.action_bound),
            state_dim: 2,
            time_limit: None,
            tasks: TASKS.iter().map(|t| (*t).to_owned()).collect(),
        };
        Ok(PointMassWind {
            config,
            spec,
            task,
            s: [0.0; 2],
            needs_reset: true,
        })
    }

    /// The config this environment was built from.
    pub fn config(&self) -> &PointMassWindConfig {
        &self.config
    }

    /// The true winds of quadrants I, II, III, IV, for checking what a model learned.
    pub fn winds(&self) -> [[f64; 2]; 4] {
        self.config.winds
    }

    /// The wind `w(s)` at any position `s`.
    pub fn wind(&self, s: [f64; 2]) -> [f64; 2] {
        self.config.wind(s)
    }

    /// The current position.
    pub fn position(&self) -> [f64; 2] {
        self.s
    }

    /// The true next state `s' = (s + a) + w(s)`, without bound checks or side effects.
    pub fn transition(&self, s: [f64; 2], a: [f64; 2]) -> [f64; 2] {
        let w = self.wind(s);
        [(s[0] + a[0]) + w[0], (s[1] + a[1]) + w[1]]
    }

    fn outside_arena(&self, s: [f64; 2]) -> bool {
        let a = self.config.arena_half_width;
        s.iter().any(|v| v.abs() > a)
    }
}

impl Env for PointMassWind {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut dyn RngCore, obs: &mut [f64]) -> Result<()> {
        assert_eq!(
            obs.len(),
            2,
            "point_mass_wind: obs buffer must have length 2"
        );
        for i in 0..2 {
            let (lo, hi) = (self.config.init_low[i], self.config.init_high[i]);
            let u: f64 = rng.random();
            // u is in [0, 1); `min` only removes a rounding overshoot past `hi`.
            self.s[i] = (lo + (hi - lo) * u).min(hi);
        }
        self.needs_reset = false;
        obs.copy_from_slice(&self.s);
        Ok(())
    }

    fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOutcome> {
        assert_eq!(
            obs.len(),
            2,
            "point_mass_wind: obs buffer must have length 2"
        );
        self.spec.action.check_action(action)?;
        if self.needs_reset {
            return Err(Error::NeedsReset);
        }
        let next = self.transition(self.s, [action[0], action[1]]);
        let terminated = self.outside_arena(next);
        self.s = next;
        self.needs_reset = terminated;
        obs.copy_from_slice(&next);
        Ok(StepOutcome {
            reward: self.task.reward(next),
            terminated,
            truncated: false,
        })
    }

    fn state(&self, out: &mut [f64]) {
        assert_eq!(
            out.len(),
            2,
            "point_mass_wind: state buffer must have length 2"
        );
        out.copy_from_slice(&self.s);
    }

    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        assert_eq!(state.len(), 2, "point_mass_wind: state must have length 2");
        Error::check_finite_state(state)?;
        self.s = [state[0], state[1]];
        self.needs_reset = self.outside_arena(self.s);
        Ok(())
    }

    fn task(&self) -> &str {
        self.task.name()
    }

    fn set_task(&mut self, name: &str) -> Result<()> {
        self.task = Task::from_name(name).ok_or_else(|| self.spec.unknown_task(name))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::contract::check_env_contract;
    use proptest::prelude::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn env() -> PointMassWind {
        PointMassWind::new(PointMassWindConfig::default()).unwrap()
    }

    #[test]
    fn contract_raw_and_with_time_limit() {
        check_env_contract(|| Box::new(env()));
        check_env_contract(|| Box::new(PointMassWindConfig::default().make().unwrap()));
        let small = PointMassWindConfig {
            arena_half_width: 1.5,
            episode_length: 7,
            task: "reach_origin".into(),
            ..Default::default()
        };
        check_env_contract(move || Box::new(small.make().unwrap()));
    }

    #[test]
    fn default_winds_are_the_papers() {
        let c = PointMassWindConfig::default();
        assert_eq!(c.wind([0.5, 0.5]), [0.2, 0.2]);
        assert_eq!(c.wind([-0.5, 0.5]), [-0.2, 0.2]);
        assert_eq!(c.wind([-0.5, -0.5]), [-0.2, -0.2]);
        assert_eq!(c.wind([0.5, -0.5]), [0.2, -0.2]);
    }

    #[test]
    fn axes_count_as_positive() {
        assert_eq!(quadrant([0.0, 0.0]), 0);
        assert_eq!(quadrant([-0.0, -0.0]), 0);
        assert_eq!(quadrant([0.0, 1.0]), 0);
        assert_eq!(quadrant([1.0, 0.0]), 0);
        assert_eq!(quadrant([-1.0, 0.0]), 1);
        assert_eq!(quadrant([0.0, -1.0]), 3);
        assert_eq!(quadrant([-f64::MIN_POSITIVE, -f64::MIN_POSITIVE]), 2);
    }

    #[test]
    fn reset_covers_all_four_quadrants_within_the_init_box() {
        let mut e = env();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut seen = [0usize; 4];
        let mut obs = [0.0; 2];
        for _ in 0..400 {
            e.reset(&mut rng, &mut obs).unwrap();
            assert!(obs.iter().all(|v| (-1.0..1.0).contains(v)), "{obs:?}");
            seen[quadrant(obs)] += 1;
        }
        assert!(
            seen.iter().all(|&n| n > 60),
            "reset is not uniform over quadrants: {seen:?}"
        );
    }

    #[test]
    fn leaving_the_arena_terminates_with_the_exact_transition() {
        let config = PointMassWindConfig {
            arena_half_width: 1.0,
            ..Default::default()
        };
        let mut e = PointMassWind::new(config).unwrap();
        e.set_state(&[0.9, -0.5]).unwrap();
        let mut obs = [0.0; 2];
        let out = e.step(&[0.0, 0.1], &mut obs).unwrap();
        assert!(out.terminated && !out.truncated);
        assert_eq!(obs, [0.9 + 0.0 + 0.2, (-0.5 + 0.1) - 0.2]);
        assert!(e.spec().observation.contains(&obs));
        assert_eq!(e.step(&[0.0, 0.0], &mut obs), Err(Error::NeedsReset));
        // A state outside the arena is terminal after set_state too.
        e.set_state(&[1.2, 0.0]).unwrap();
        assert_eq!(e.step(&[0.0, 0.0], &mut obs), Err(Error::NeedsReset));
        e.set_state(&[0.0, 0.0]).unwrap();
        assert!(e.step(&[0.0, 0.0], &mut obs).is_ok());
    }

    #[test]
    fn reach_origin_rewards_negative_distance() {
        let mut e = env();
        e.set_task("reach_origin").unwrap();
        e.set_state(&[0.1, 0.1]).unwrap();
        let mut obs = [0.0; 2];
        let out = e.step(&[-0.1, -0.1], &mut obs).unwrap();
        assert_eq!(obs, [0.2, 0.2]);
        assert!(
            (out.reward + 0.2 * 2f64.sqrt()).abs() < 1e-15,
            "{}",
            out.reward
        );
        e.set_task("reward_free").unwrap();
        assert_eq!(e.step(&[0.0, 0.0], &mut obs).unwrap().reward, 0.0);
        let err = e.set_task("reach_goal").unwrap_err().to_string();
        assert!(err.contains("reward_free, reach_origin"), "{err}");
    }

    #[test]
    fn validate_names_the_key() {
        let cases: Vec<(PointMassWindConfig, &str)> = vec![
            (
                PointMassWindConfig {
                    action_bound: 0.0,
                    ..Default::default()
                },
                "`action_bound`",
            ),
            (
                PointMassWindConfig {
                    action_bound: -0.1,
                    ..Default::default()
                },
                "`action_bound`",
            ),
            (
                PointMassWindConfig {
                    action_bound: f64::NAN,
                    ..Default::default()
                },
                "`action_bound`",
            ),
            (
                PointMassWindConfig {
                    episode_length: 0,
                    ..Default::default()
                },
                "`episode_length`",
            ),
            (
                PointMassWindConfig {
                    arena_half_width: 0.0,
                    ..Default::default()
                },
                "`arena_half_width`",
            ),
            (
                PointMassWindConfig {
                    arena_half_width: f64::INFINITY,
                    ..Default::default()
                },
                "`arena_half_width`",
            ),
            (
                PointMassWindConfig {
                    arena_half_width: 0.5,
                    ..Default::default()
                },
                "`init_low[0]`",
            ),
            (
                PointMassWindConfig {
                    init_low: [0.0, 2.0],
                    ..Default::default()
                },
                "`init_high[1]`",
            ),
            (
                PointMassWindConfig {
                    init_high: [1.0, f64::NAN],
                    ..Default::default()
                },
                "`init_high[1]`",
            ),
            (
                PointMassWindConfig {
                    winds: [[0.2, 0.2], [-0.2, f64::INFINITY], [-0.2, -0.2], [0.2, -0.2]],
                    ..Default::default()
                },
                "`winds[1][1]`",
            ),
            (
                PointMassWindConfig {
                    task: "run".into(),
                    ..Default::default()
                },
                "`task`",
            ),
        ];
        for (config, key) in cases {
            let err = config.validate().unwrap_err();
            assert!(matches!(err, Error::InvalidConfig { .. }), "{err:?}");
            assert!(err.to_string().contains(key), "`{err}` does not name {key}");
            assert!(PointMassWind::new(config).is_err());
        }
        assert!(PointMassWindConfig::default().validate().is_ok());
        let fixed = PointMassWindConfig {
            init_low: [0.5, 0.5],
            init_high: [0.5, 0.5],
            ..Default::default()
        };
        let mut e = PointMassWind::new(fixed).unwrap();
        let mut obs = [0.0; 2];
        e.reset(&mut ChaCha8Rng::seed_from_u64(0), &mut obs)
            .unwrap();
        assert_eq!(obs, [0.5, 0.5]);
    }

    #[test]
    fn toml_defaults_round_trip_and_partial_files() {
        let c: PointMassWindConfig = toml::from_str("").unwrap();
        assert_eq!(c, PointMassWindConfig::default());
        let text = toml::to_string(&PointMassWindConfig::default()).unwrap();
        assert_eq!(
            toml::from_str::<PointMassWindConfig>(&text).unwrap(),
            PointMassWindConfig::default()
        );
        let c: PointMassWindConfig =
            toml::from_str("action_bound = 0.05\nepisode_length = 20").unwrap();
        assert_eq!((c.action_bound, c.episode_length), (0.05, 20));
        assert_eq!(c.winds, PointMassWindConfig::default().winds);
    }

    #[test]
    fn toml_with_three_winds_names_winds() {
        let err = toml::from_str::<PointMassWindConfig>(
            "winds = [[0.2, 0.2], [-0.2, 0.2], [-0.2, -0.2]]",
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("`winds` needs exactly four"), "{err}");
        assert!(err.contains("got 3"), "{err}");
        let five = "winds = [[0.2, 0.2], [-0.2, 0.2], [-0.2, -0.2], [0.2, -0.2], [0.0, 0.0]]";
        assert!(toml::from_str::<PointMassWindConfig>(five)
            .unwrap_err()
            .to_string()
            .contains("got 5"));
    }

    #[test]
    fn toml_unknown_key_is_named() {
        let err = toml::from_str::<PointMassWindConfig>("action_bnd = 0.1")
            .unwrap_err()
            .to_string();
        assert!(err.contains("action_bnd"), "{err}");
    }

    fn in_arena() -> impl Strategy<Value = [f64; 2]> {
        [-50.0..=50.0f64, -50.0..=50.0f64]
    }

    fn action() -> impl Strategy<Value = [f64; 2]> {
        [-0.1..=0.1f64, -0.1..=0.1f64]
    }

    proptest! {
        #[test]
        fn step_is_s_plus_a_plus_wind(s in in_arena(), a in action()) {
            let mut e = env();
            e.set_state(&s).unwrap();
            let mut obs = [0.0; 2];
            let out = e.step(&a, &mut obs).unwrap();
            let w = e.wind(s);
            prop_assert_eq!(w, e.winds()[quadrant(s)]);
            prop_assert_eq!(obs, [(s[0] + a[0]) + w[0], (s[1] + a[1]) + w[1]]);
            prop_assert_eq!(e.position(), obs);
            prop_assert_eq!(out.reward, 0.0);
            prop_assert_eq!(out.terminated, obs.iter().any(|v| v.abs() > 50.0));
            prop_assert!(e.spec().observation.contains(&obs));
        }

        #[test]
        fn default_wind_is_point_two_sign(s in in_arena()) {
            let sgn = |v: f64| if v >= 0.0 { 1.0 } else { -1.0 };
            prop_assert_eq!(env().wind(s), [0.2 * sgn(s[0]), 0.2 * sgn(s[1])]);
        }

        #[test]
        fn default_episode_never_changes_quadrant(s in in_arena(), a in action()) {
            let e = env();
            prop_assert_eq!(quadrant(e.transition(s, a)), quadrant(s));
        }

        #[test]
        fn custom_winds_are_used(winds in proptest::array::uniform4([-1.0..1.0f64, -1.0..1.0f64]),
                                 s in in_arena(), a in action()) {
            let e = PointMassWind::new(PointMassWindConfig { winds, ..Default::default() }).unwrap();
            let w = winds[quadrant(s)];
            prop_assert_eq!(e.transition(s, a), [(s[0] + a[0]) + w[0], (s[1] + a[1]) + w[1]]);
        }

        #[test]
        fn out_of_bounds_action_is_refused(s in in_arena(), i in 0usize..2, excess in 1e-9..10.0f64) {
            let mut e = env();
            e.set_state(&s).unwrap();
            let mut a = [0.0; 2];
            a[i] = 0.1 + excess;
            let mut obs = [0.0; 2];
            match e.step(&a, &mut obs) {
                Err(Error::InvalidAction { index, value, .. }) => {
                    prop_assert_eq!(index, i);
                    prop_assert_eq!(value, a[i]);
                }
                other => prop_assert!(false, "expected InvalidAction, got {:?}", other),
            }
            prop_assert_eq!(e.position(), s);
        }
    }
}
