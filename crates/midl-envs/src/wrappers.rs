//! Wrappers that change how an environment is run, not its dynamics: [`TimeLimit`],
//! [`ActionRepeat`], [`RescaleAction`] and [`RewardFree`].
//!
//! Each is generic over `E: Env`, so it takes a concrete environment or a `Box<dyn Env>`, and
//! each is itself an [`Env`]. They compose in any order; URLB's usual stack is
//! `TimeLimit(ActionRepeat(RescaleAction(env)))` with the time limit counted in agent steps, or
//! the time limit innermost to count it in environment steps.

use rand::RngCore;

use crate::{Env, EnvSpec, Error, Result, StepOutcome};

/// Truncates an episode after `limit` steps (Gymnasium's `TimeLimit`).
///
/// Its state is the inner state followed by the number of steps taken in this episode (an
/// exact integer in `f64`), so `set_state(state())` also replays the truncation.
#[derive(Debug, Clone)]
pub struct TimeLimit<E> {
    inner: E,
    spec: EnvSpec,
    limit: usize,
    elapsed: usize,
}

impl<E: Env> TimeLimit<E> {
    /// Wraps `inner` with a limit of `limit` steps per episode. Panics if `limit` is 0: configs
    /// validate their episode length before building a wrapper.
    #[track_caller]
    pub fn new(inner: E, limit: usize) -> Self {
        assert!(limit >= 1, "TimeLimit: the limit must be at least 1 step");
        let mut spec = inner.spec().clone();
        spec.time_limit = Some(spec.time_limit.map_or(limit, |n| n.min(limit)));
        spec.state_dim += 1;
        TimeLimit {
            inner,
            spec,
            limit,
            elapsed: 0,
        }
    }

    /// The limit in steps.
    pub fn limit(&self) -> usize {
        self.limit
    }

    /// Steps taken in the current episode.
    pub fn elapsed(&self) -> usize {
        self.elapsed
    }

    /// The wrapped environment.
    pub fn inner(&self) -> &E {
        &self.inner
    }

    /// The wrapped environment, mutably.
    pub fn inner_mut(&mut self) -> &mut E {
        &mut self.inner
    }

    /// Unwraps.
    pub fn into_inner(self) -> E {
        self.inner
    }
}

impl<E: Env> Env for TimeLimit<E> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut dyn RngCore, obs: &mut [f64]) -> Result<()> {
        self.inner.reset(rng, obs)?;
        self.elapsed = 0;
        Ok(())
    }

    fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOutcome> {
        if self.elapsed >= self.limit {
            return Err(Error::NeedsReset);
        }
        let mut out = self.inner.step(action, obs)?;
        self.elapsed += 1;
        if self.elapsed == self.limit {
            out.truncated = true;
        }
        Ok(out)
    }

    fn state(&self, out: &mut [f64]) {
        let n = self.inner.state_dim();
        assert_eq!(
            out.len(),
            n + 1,
            "TimeLimit: state buffer must have length {}",
            n + 1
        );
        self.inner.state(&mut out[..n]);
        out[n] = self.elapsed as f64;
    }

    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        let n = self.inner.state_dim();
        assert_eq!(
            state.len(),
            n + 1,
            "TimeLimit: state must have length {}",
            n + 1
        );
        let value = state[n];
        if !(value.fract() == 0.0 && (0.0..=self.limit as f64).contains(&value)) {
            return Err(Error::InvalidState {
                index: n,
                value,
                reason: format!("elapsed steps must be an integer in [0, {}]", self.limit),
            });
        }
        self.inner.set_state(&state[..n])?;
        self.elapsed = value as usize;
        Ok(())
    }

    fn task(&self) -> &str {
        self.inner.task()
    }

    fn set_task(&mut self, name: &str) -> Result<()> {
        self.inner.set_task(name)
    }
}

/// Repeats each action `repeat` times and sums the rewards (URLB's action repeat); the
/// observation is the last one. An inner step that ends the episode ends the repetition early.
#[derive(Debug, Clone)]
pub struct ActionRepeat<E> {
    inner: E,
    spec: EnvSpec,
    repeat: usize,
}

impl<E: Env> ActionRepeat<E> {
    /// Wraps `inner`, repeating every action `repeat` times. Panics if `repeat` is 0: configs
    /// validate it before building a wrapper.
    #[track_caller]
    pub fn new(inner: E, repeat: usize) -> Self {
        assert!(repeat >= 1, "ActionRepeat: repeat must be at least 1");
        let mut spec = inner.spec().clone();
        spec.time_limit = spec.time_limit.map(|n| n.div_ceil(repeat));
        ActionRepeat {
            inner,
            spec,
            repeat,
        }
    }

    /// How many inner steps one step takes.
    pub fn repeat(&self) -> usize {
        self.repeat
    }

    /// The wrapped environment.
    pub fn inner(&self) -> &E {
        &self.inner
    }

    /// The wrapped environment, mutably.
    pub fn inner_mut(&mut self) -> &mut E {
        &mut self.inner
    }

    /// Unwraps.
    pub fn into_inner(self) -> E {
        self.inner
    }
}

impl<E: Env> Env for ActionRepeat<E> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut dyn RngCore, obs: &mut [f64]) -> Result<()> {
        self.inner.reset(rng, obs)
    }

    fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOutcome> {
        let mut total = StepOutcome {
            reward: 0.0,
            terminated: false,
            truncated: false,
        };
        for _ in 0..self.repeat {
            let out = self.inner.step(action, obs)?;
            total.reward += out.reward;
            total.terminated = out.terminated;
            total.truncated = out.truncated;
            if out.done() {
                break;
            }
        }
        Ok(total)
    }

    fn state(&self, out: &mut [f64]) {
        self.inner.state(out)
    }

    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        self.inner.set_state(state)
    }

    fn task(&self) -> &str {
        self.inner.task()
    }

    fn set_task(&mut self, name: &str) -> Result<()> {
        self.inner.set_task(name)
    }
}

/// Presents the action space as `[-1, 1]^d` and maps actions linearly onto the inner bounds:
/// `-1 → low`, `1 → high`, exactly at both ends.
///
/// An action outside `[-1, 1]` is an [`Error::InvalidAction`] naming the `[-1, 1]` bounds;
/// nothing is clipped.
#[derive(Debug, Clone)]
pub struct RescaleAction<E> {
    inner: E,
    spec: EnvSpec,
    scratch: Vec<f64>,
}

impl<E: Env> RescaleAction<E> {
    /// Wraps `inner`; its action bounds must all be finite, otherwise the error names the
    /// first unbounded coordinate.
    pub fn new(inner: E) -> Result<Self> {
        let action = &inner.spec().action;
        for i in 0..action.dim() {
            if !action.is_bounded(i) {
                return Err(Error::config(
                    format!("{}.action[{i}]", inner.spec().name),
                    (action.low[i], action.high[i]),
                    "RescaleAction needs finite action bounds",
                ));
            }
        }
        let mut spec = inner.spec().clone();
        spec.action = crate::BoxSpec::symmetric(action.dim(), 1.0);
        let scratch = vec![0.0; action.dim()];
        Ok(RescaleAction {
            inner,
            spec,
            scratch,
        })
    }

    /// Maps a `[-1, 1]` action onto the inner bounds. unit, out: (action dim).
    ///
    /// Inputs are assumed checked; the final clamp only removes rounding error.
    #[track_caller]
    pub fn rescale(&self, unit: &[f64], out: &mut [f64]) {
        rescale_into(&self.inner.spec().action, unit, out);
    }

    /// The wrapped environment.
    pub fn inner(&self) -> &E {
        &self.inner
    }

    /// The wrapped environment, mutably.
    pub fn inner_mut(&mut self) -> &mut E {
        &mut self.inner
    }

    /// Unwraps.
    pub fn into_inner(self) -> E {
        self.inner
    }
}

#[track_caller]
fn rescale_into(bounds: &crate::BoxSpec, unit: &[f64], out: &mut [f64]) {
    assert_eq!(
        unit.len(),
        bounds.dim(),
        "RescaleAction: action has the wrong length"
    );
    assert_eq!(
        out.len(),
        bounds.dim(),
        "RescaleAction: output has the wrong length"
    );
    for (i, (o, &u)) in out.iter_mut().zip(unit).enumerate() {
        let (low, high) = (bounds.low[i], bounds.high[i]);
        *o = if u >= 1.0 {
            high
        } else {
            (low + (u + 1.0) * 0.5 * (high - low)).clamp(low, high)
        };
    }
}

impl<E: Env> Env for RescaleAction<E> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut dyn RngCore, obs: &mut [f64]) -> Result<()> {
        self.inner.reset(rng, obs)
    }

    fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOutcome> {
        self.spec.action.check_action(action)?;
        rescale_into(&self.inner.spec().action, action, &mut self.scratch);
        self.inner.step(&self.scratch, obs)
    }

    fn state(&self, out: &mut [f64]) {
        self.inner.state(out)
    }

    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        self.inner.set_state(state)
    }

    fn task(&self) -> &str {
        self.inner.task()
    }

    fn set_task(&mut self, name: &str) -> Result<()> {
        self.inner.set_task(name)
    }
}

/// The name of the task that pretraining runs: every domain of the
/// [registry](crate::registry) accepts it, and its reward is 0 in every step.
pub const REWARD_FREE: &str = "reward_free";

/// Adds the [`REWARD_FREE`] task to an environment that has none: while it is selected, `step`
/// returns reward 0 and the inner environment runs its `primal` task (that task's initial states
/// and, should they depend on the task, its dynamics), whose reward is dropped.
///
/// This is how URLB pretrains: it builds the environment of one "primal" task of the domain
/// (walker_stand, quadruped_walk, jaco_reach_top_left, the first of each domain's tasks) and
/// ignores its reward (`rl-facts.md` §2.1). Here the task reward cannot reach pretraining by
/// mistake: it is not computed into the outcome at all. The spec's tasks are `reward_free`
/// followed by the inner ones, and any of them can be selected at any time; the state is the
/// inner state.
#[derive(Debug, Clone)]
pub struct RewardFree<E> {
    inner: E,
    spec: EnvSpec,
    primal: String,
    reward_free: bool,
}

impl<E: Env> RewardFree<E> {
    /// Wraps `inner` with `reward_free` selected, running `primal` underneath. The error names
    /// `primal` when it is not one of the inner tasks, and the inner environment when it has a
    /// `reward_free` task already.
    pub fn new(mut inner: E, primal: &str) -> Result<Self> {
        let name = inner.spec().name.clone();
        if inner.spec().tasks.iter().any(|t| t == REWARD_FREE) {
            return Err(Error::config(
                format!("{name}.tasks"),
                REWARD_FREE,
                "the environment has a reward-free task already",
            ));
        }
        inner.set_task(primal)?;
        let mut spec = inner.spec().clone();
        spec.tasks.insert(0, REWARD_FREE.to_owned());
        Ok(RewardFree {
            inner,
            spec,
            primal: primal.to_owned(),
            reward_free: true,
        })
    }

    /// The inner task that runs while `reward_free` is selected.
    pub fn primal(&self) -> &str {
        &self.primal
    }

    /// The wrapped environment.
    pub fn inner(&self) -> &E {
        &self.inner
    }

    /// The wrapped environment, mutably.
    pub fn inner_mut(&mut self) -> &mut E {
        &mut self.inner
    }

    /// Unwraps.
    pub fn into_inner(self) -> E {
        self.inner
    }
}

impl<E: Env> Env for RewardFree<E> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut dyn RngCore, obs: &mut [f64]) -> Result<()> {
        self.inner.reset(rng, obs)
    }

    fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOutcome> {
        let mut out = self.inner.step(action, obs)?;
        if self.reward_free {
            out.reward = 0.0;
        }
        Ok(out)
    }

    fn state(&self, out: &mut [f64]) {
        self.inner.state(out)
    }

    fn set_state(&mut self, state: &[f64]) -> Result<()> {
        self.inner.set_state(state)
    }

    fn task(&self) -> &str {
        if self.reward_free {
            REWARD_FREE
        } else {
            self.inner.task()
        }
    }

    fn set_task(&mut self, name: &str) -> Result<()> {
        if name == REWARD_FREE {
            self.inner.set_task(&self.primal)?;
            self.reward_free = true;
            return Ok(());
        }
        if !self.spec.tasks.iter().any(|t| t == name) {
            return Err(self.spec.unknown_task(name));
        }
        self.inner.set_task(name)?;
        self.reward_free = false;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::contract::check_env_contract;
    use crate::{PointMassWind, PointMassWindConfig};
    use proptest::prelude::*;
    use rand::{RngCore, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn raw() -> PointMassWind {
        PointMassWind::new(PointMassWindConfig::default()).unwrap()
    }

    fn reach_origin() -> PointMassWind {
        let config = PointMassWindConfig {
            task: "reach_origin".into(),
            ..Default::default()
        };
        PointMassWind::new(config).unwrap()
    }

    #[test]
    fn contract_for_every_wrapper_and_stack() {
        check_env_contract(|| Box::new(TimeLimit::new(raw(), 10)));
        check_env_contract(|| Box::new(ActionRepeat::new(raw(), 3)));
        check_env_contract(|| Box::new(ActionRepeat::new(TimeLimit::new(reach_origin(), 10), 3)));
        check_env_contract(|| Box::new(RescaleAction::new(raw()).unwrap()));
        check_env_contract(|| {
            let boxed: Box<dyn Env> = Box::new(RescaleAction::new(reach_origin()).unwrap());
            Box::new(TimeLimit::new(ActionRepeat::new(boxed, 2), 25))
        });
    }

    #[test]
    fn time_limit_truncates_exactly_and_then_refuses() {
        let mut env = TimeLimit::new(raw(), 3);
        assert_eq!(env.spec().time_limit, Some(3));
        assert_eq!(env.spec().state_dim, 3);
        let mut obs = [0.0; 2];
        env.reset(&mut ChaCha8Rng::seed_from_u64(0), &mut obs)
            .unwrap();
        let flags: Vec<bool> = (0..3)
            .map(|_| env.step(&[0.0, 0.0], &mut obs).unwrap().truncated)
            .collect();
        assert_eq!(flags, [false, false, true]);
        assert_eq!(env.step(&[0.0, 0.0], &mut obs), Err(Error::NeedsReset));
        env.reset(&mut ChaCha8Rng::seed_from_u64(0), &mut obs)
            .unwrap();
        assert_eq!(env.elapsed(), 0);
        assert!(!env.step(&[0.0, 0.0], &mut obs).unwrap().truncated);
    }

    #[test]
    fn time_limit_state_carries_elapsed_steps() {
        let mut env = TimeLimit::new(raw(), 5);
        let mut obs = [0.0; 2];
        env.reset(&mut ChaCha8Rng::seed_from_u64(1), &mut obs)
            .unwrap();
        env.step(&[0.0, 0.0], &mut obs).unwrap();
        let mut state = [0.0; 3];
        env.state(&mut state);
        assert_eq!(state[2], 1.0);
        assert_eq!(&state[..2], &obs);
        for bad in [-1.0, 0.5, 6.0, f64::NAN] {
            let err = env.set_state(&[0.0, 0.0, bad]).unwrap_err();
            assert!(
                matches!(err, Error::InvalidState { index: 2, .. }),
                "{err:?}"
            );
        }
        env.set_state(&[0.0, 0.0, 4.0]).unwrap();
        assert!(env.step(&[0.0, 0.0], &mut obs).unwrap().truncated);
        env.set_state(&[0.0, 0.0, 5.0]).unwrap();
        assert_eq!(env.step(&[0.0, 0.0], &mut obs), Err(Error::NeedsReset));
    }

    #[test]
    fn nested_time_limits_take_the_smaller() {
        assert_eq!(
            TimeLimit::new(TimeLimit::new(raw(), 4), 9)
                .spec()
                .time_limit,
            Some(4)
        );
        assert_eq!(
            TimeLimit::new(TimeLimit::new(raw(), 9), 4)
                .spec()
                .time_limit,
            Some(4)
        );
    }

    #[test]
    fn action_repeat_over_a_time_limit_stops_at_the_limit() {
        let mut env = ActionRepeat::new(TimeLimit::new(raw(), 5), 2);
        assert_eq!(env.spec().time_limit, Some(3));
        let mut obs = [0.0; 2];
        env.reset(&mut ChaCha8Rng::seed_from_u64(0), &mut obs)
            .unwrap();
        let flags: Vec<bool> = (0..3)
            .map(|_| env.step(&[0.0, 0.0], &mut obs).unwrap().truncated)
            .collect();
        assert_eq!(flags, [false, false, true]);
        assert_eq!(env.inner().elapsed(), 5);
    }

    #[test]
    fn action_repeat_stops_when_the_inner_episode_terminates() {
        let config = PointMassWindConfig {
            arena_half_width: 1.0,
            ..Default::default()
        };
        let mut env = ActionRepeat::new(PointMassWind::new(config).unwrap(), 10);
        env.set_state(&[0.5, 0.5]).unwrap();
        let mut obs = [0.0; 2];
        let out = env.step(&[0.1, 0.1], &mut obs).unwrap();
        assert!(out.terminated);
        // 0.5 -> 0.8 -> 1.1 leaves the arena after two of the ten inner steps.
        assert!((obs[0] - 1.1).abs() < 1e-12, "{obs:?}");
    }

    #[test]
    fn rescale_refuses_unbounded_actions_and_out_of_unit_box() {
        let mut env = RescaleAction::new(raw()).unwrap();
        assert_eq!(env.spec().action, crate::BoxSpec::symmetric(2, 1.0));
        env.set_state(&[0.5, 0.5]).unwrap();
        let mut obs = [0.0; 2];
        let err = env.step(&[0.0, 1.5], &mut obs).unwrap_err();
        assert_eq!(
            err,
            Error::InvalidAction {
                index: 1,
                value: 1.5,
                low: -1.0,
                high: 1.0
            }
        );
        env.step(&[1.0, -1.0], &mut obs).unwrap();
        assert_eq!(obs, [(0.5 + 0.1) + 0.2, (0.5 - 0.1) + 0.2]);
    }

    #[derive(Debug)]
    struct Unbounded(EnvSpec);

    impl Env for Unbounded {
        fn spec(&self) -> &EnvSpec {
            &self.0
        }
        fn reset(&mut self, _: &mut dyn RngCore, _: &mut [f64]) -> Result<()> {
            Ok(())
        }
        fn step(&mut self, _: &[f64], _: &mut [f64]) -> Result<StepOutcome> {
            Ok(StepOutcome {
                reward: 0.0,
                terminated: false,
                truncated: false,
            })
        }
        fn state(&self, _: &mut [f64]) {}
        fn set_state(&mut self, _: &[f64]) -> Result<()> {
            Ok(())
        }
        fn task(&self) -> &str {
            "none"
        }
        fn set_task(&mut self, _: &str) -> Result<()> {
            Ok(())
        }
    }

    #[test]
    fn rescale_needs_finite_bounds() {
        let spec = EnvSpec {
            name: "free".into(),
            observation: crate::BoxSpec::unbounded(1),
            action: crate::BoxSpec::new(vec![-1.0, 0.0], vec![1.0, f64::INFINITY]),
            state_dim: 0,
            time_limit: None,
            tasks: vec!["none".into()],
        };
        let err = RescaleAction::new(Unbounded(spec)).unwrap_err().to_string();
        assert!(err.contains("free.action[1]"), "{err}");
    }

    /// The toy with `reach_origin` as its only task, an environment without a reward-free
    /// task of its own.
    #[derive(Debug)]
    struct ReachOnly(PointMassWind, EnvSpec);

    fn reach_only() -> ReachOnly {
        let inner = reach_origin();
        let mut spec = inner.spec().clone();
        spec.tasks = vec!["reach_origin".into()];
        ReachOnly(inner, spec)
    }

    impl Env for ReachOnly {
        fn spec(&self) -> &EnvSpec {
            &self.1
        }
        fn reset(&mut self, rng: &mut dyn RngCore, obs: &mut [f64]) -> Result<()> {
            self.0.reset(rng, obs)
        }
        fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOutcome> {
            self.0.step(action, obs)
        }
        fn state(&self, out: &mut [f64]) {
            self.0.state(out)
        }
        fn set_state(&mut self, state: &[f64]) -> Result<()> {
            self.0.set_state(state)
        }
        fn task(&self) -> &str {
            "reach_origin"
        }
        fn set_task(&mut self, name: &str) -> Result<()> {
            match name {
                "reach_origin" => Ok(()),
                _ => Err(self.1.unknown_task(name)),
            }
        }
    }

    #[test]
    fn reward_free_zeroes_the_reward_and_keeps_the_dynamics() {
        check_env_contract(|| {
            Box::new(TimeLimit::new(
                RewardFree::new(reach_only(), "reach_origin").unwrap(),
                20,
            ))
        });
        let mut free = RewardFree::new(reach_only(), "reach_origin").unwrap();
        assert_eq!(free.spec().tasks, ["reward_free", "reach_origin"]);
        assert_eq!(
            (free.task(), free.primal()),
            ("reward_free", "reach_origin")
        );
        let mut plain = reach_only();
        let (mut o1, mut o2) = ([0.0; 2], [0.0; 2]);
        free.reset(&mut ChaCha8Rng::seed_from_u64(3), &mut o1)
            .unwrap();
        plain
            .reset(&mut ChaCha8Rng::seed_from_u64(3), &mut o2)
            .unwrap();
        for t in 0..10 {
            if t == 5 {
                // Switching mid-episode gives the task reward from then on.
                free.set_task("reach_origin").unwrap();
                assert_eq!(free.task(), "reach_origin");
            }
            let a = free.step(&[0.05, -0.05], &mut o1).unwrap();
            let b = plain.step(&[0.05, -0.05], &mut o2).unwrap();
            assert_eq!(o1, o2, "step {t}");
            assert!(b.reward < 0.0);
            assert_eq!(a.reward, if t < 5 { 0.0 } else { b.reward }, "step {t}");
        }
        free.set_task("reward_free").unwrap();
        assert_eq!(free.task(), "reward_free");
        assert_eq!(free.step(&[0.0, 0.0], &mut o1).unwrap().reward, 0.0);
        // An unknown task lists the wrapper's tasks; a primal task the inner env lacks, or an
        // inner env with a reward-free task of its own, is refused.
        let err = free.set_task("reach").unwrap_err();
        assert_eq!(err, free.spec().unknown_task("reach"));
        assert!(RewardFree::new(reach_only(), "stand").is_err());
        let err = RewardFree::new(raw(), "reach_origin")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("point_mass_wind.tasks") && err.contains("reward-free task already"),
            "{err}"
        );
    }

    proptest! {
        #[test]
        fn rescale_is_monotone_and_within_bounds(
            low in -10.0..10.0f64, width in 0.0..10.0f64, u in -1.0..=1.0f64, v in -1.0..=1.0f64,
        ) {
            let bounds = crate::BoxSpec::new(vec![low], vec![low + width]);
            let (mut a, mut b) = ([0.0], [0.0]);
            rescale_into(&bounds, &[u], &mut a);
            rescale_into(&bounds, &[v], &mut b);
            prop_assert!(bounds.contains(&a) && bounds.contains(&b));
            if u <= v {
                prop_assert!(a[0] <= b[0]);
            }
            let mut ends = [0.0];
            rescale_into(&bounds, &[-1.0], &mut ends);
            prop_assert_eq!(ends[0], low);
            rescale_into(&bounds, &[1.0], &mut ends);
            prop_assert_eq!(ends[0], low + width);
            rescale_into(&bounds, &[0.0], &mut ends);
            prop_assert!((ends[0] - (low + 0.5 * width)).abs() <= 1e-12 * (1.0 + low.abs() + width));
        }

        #[test]
        fn action_repeat_sums_rewards_of_the_repeated_steps(
            repeat in 1usize..6, seed in any::<u64>(), ax in -0.1..=0.1f64, ay in -0.1..=0.1f64,
        ) {
            let mut wrapped = ActionRepeat::new(reach_origin(), repeat);
            let mut manual = reach_origin();
            let (mut o1, mut o2) = ([0.0; 2], [0.0; 2]);
            wrapped.reset(&mut ChaCha8Rng::seed_from_u64(seed), &mut o1).unwrap();
            manual.reset(&mut ChaCha8Rng::seed_from_u64(seed), &mut o2).unwrap();
            let out = wrapped.step(&[ax, ay], &mut o1).unwrap();
            let mut sum = 0.0;
            for _ in 0..repeat {
                sum += manual.step(&[ax, ay], &mut o2).unwrap().reward;
            }
            prop_assert_eq!(out.reward, sum);
            prop_assert_eq!(o1, o2);
        }

        #[test]
        fn time_limit_truncates_at_exactly_the_limit(limit in 1usize..60, repeat in 1usize..4) {
            let mut env = ActionRepeat::new(TimeLimit::new(raw(), limit), repeat);
            let n = limit.div_ceil(repeat);
            prop_assert_eq!(env.spec().time_limit, Some(n));
            let mut obs = [0.0; 2];
            env.reset(&mut ChaCha8Rng::seed_from_u64(limit as u64), &mut obs).unwrap();
            for t in 1..=n {
                let out = env.step(&[0.0, 0.0], &mut obs).unwrap();
                prop_assert_eq!(out.truncated, t == n, "step {}", t);
            }
            prop_assert_eq!(env.step(&[0.0, 0.0], &mut obs), Err(Error::NeedsReset));
        }
    }
}
