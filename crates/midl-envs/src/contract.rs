//! The contract every [`Env`] must meet, as one reusable check.
//!
//! Call [`check_env_contract`] from a test with a function that builds a fresh environment; it
//! panics with a message naming the environment, the seed and the broken rule. Any crate that
//! adds an environment runs it on that environment and on its wrapper stacks:
//!
//! ```
//! use midl_envs::{contract::check_env_contract, PointMassWindConfig};
//!
//! check_env_contract(|| Box::new(PointMassWindConfig::default().make().unwrap()));
//! ```

use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::{Env, EnvSpec, Error, Result, StepOutcome};

/// Seeds every check runs under.
pub const SEEDS: [u64; 3] = [0, 1, 2024];

/// Environment steps per seed in the rollout checks (at least three episodes' worth where the
/// time limit is longer).
pub const ROLLOUT_STEPS: usize = 1000;

/// Steps replayed after `set_state` in the round-trip check.
const REPLAY_STEPS: usize = 25;

/// Runs every check of the contract on environments built by `make`; each call of `make` must
/// return a fresh instance with the same config.
///
/// The rules, in order:
/// 1. the spec is well formed: non-empty observation and action spaces, `low <= high`, a
///    time limit of at least 1 if any, a non-empty list of distinct task names containing the
///    current one, `set_task` accepting each and refusing an unknown name with
///    [`Error::UnknownTask`] listing the valid ones;
/// 2. `step` before `reset` is [`Error::NeedsReset`];
/// 3. under a seed, two instances give bit-identical rollouts (random actions, resets after
///    every episode end); observations stay within the bounds declared finite; observations
///    and rewards are finite; `truncated` comes exactly at step `time_limit` of an episode
///    and never without a time limit; `step` after the episode ended is
///    [`Error::NeedsReset`]; at least one episode reaches a declared time limit;
/// 4. `set_state(state())`, on the same or a fresh instance, replays the next steps bit for bit
///    and `state()` reads back what was set;
/// 5. NaN, infinite and out-of-bounds action coordinates are [`Error::InvalidAction`] naming
///    the coordinate and value, and leave the state unchanged;
/// 6. every task gives finite rewards.
pub fn check_env_contract(make: impl Fn() -> Box<dyn Env>) {
    check_env_contract_within(make, ROLLOUT_STEPS);
}

/// [`check_env_contract`] with rollouts of `rollout_steps` steps per seed instead of
/// [`ROLLOUT_STEPS`], for environments whose steps are expensive (the MuJoCo domains) under a
/// short time limit: the rollouts must still reach the time limit for the truncation check.
pub fn check_env_contract_within(make: impl Fn() -> Box<dyn Env>, rollout_steps: usize) {
    let steps = rollout_steps;
    let env = make();
    let spec = env.spec().clone();
    drop(env);
    check_spec(&spec, &make);
    check_step_before_reset(&spec, &make);
    for seed in SEEDS {
        check_rollouts(&spec, &make, seed, steps);
        check_state_round_trip(&spec, &make, seed);
        check_invalid_actions(&spec, &make, seed);
    }
    check_truncation_is_reached(&spec, &make, steps);
    check_tasks(&spec, &make);
}

fn check_spec(spec: &EnvSpec, make: &impl Fn() -> Box<dyn Env>) {
    let name = &spec.name;
    assert!(!name.is_empty(), "contract: the env has an empty name");
    for (what, b) in [("observation", &spec.observation), ("action", &spec.action)] {
        assert!(b.dim() > 0, "contract[{name}]: empty {what} space");
        assert_eq!(
            b.low.len(),
            b.high.len(),
            "contract[{name}]: {what} low/high lengths differ"
        );
        for i in 0..b.dim() {
            assert!(
                b.low[i] <= b.high[i],
                "contract[{name}]: {what} coordinate {i} has low > high or NaN"
            );
        }
    }
    assert!(spec.state_dim > 0, "contract[{name}]: state_dim is 0");
    assert_ne!(
        spec.time_limit,
        Some(0),
        "contract[{name}]: a time limit of 0 steps"
    );
    assert!(!spec.tasks.is_empty(), "contract[{name}]: no tasks");
    for (i, t) in spec.tasks.iter().enumerate() {
        assert!(
            !spec.tasks[..i].contains(t),
            "contract[{name}]: task `{t}` is listed twice"
        );
    }
    let mut env = make();
    assert_eq!(
        env.spec(),
        spec,
        "contract[{name}]: two instances have different specs"
    );
    let current = env.task().to_owned();
    assert!(
        spec.tasks.contains(&current),
        "contract[{name}]: current task `{current}` is not in spec.tasks"
    );
    for t in &spec.tasks {
        env.set_task(t)
            .unwrap_or_else(|e| panic!("contract[{name}]: set_task(`{t}`) failed: {e}"));
        assert_eq!(
            env.task(),
            t,
            "contract[{name}]: task() after set_task(`{t}`)"
        );
    }
    env.set_task(&current).unwrap();
    match env.set_task("no_such_task") {
        Err(Error::UnknownTask { valid, .. }) => {
            assert_eq!(
                &valid, &spec.tasks,
                "contract[{name}]: UnknownTask must list spec.tasks"
            )
        }
        other => panic!("contract[{name}]: set_task(unknown) returned {other:?}, not UnknownTask"),
    }
    assert_eq!(
        env.task(),
        current,
        "contract[{name}]: a refused set_task changed the task"
    );
}

fn check_step_before_reset(spec: &EnvSpec, make: &impl Fn() -> Box<dyn Env>) {
    let mut env = make();
    let mut obs = vec![0.0; spec.observation.dim()];
    let action = sample_action(spec, &mut ChaCha8Rng::seed_from_u64(0));
    let out = env.step(&action, &mut obs);
    assert_eq!(
        out,
        Err(Error::NeedsReset),
        "contract[{}]: step before reset",
        spec.name
    );
}

/// One recorded step: the outcome (or error) and the observation it wrote.
type Record = (Result<StepOutcome>, Vec<f64>);

fn check_rollouts(spec: &EnvSpec, make: &impl Fn() -> Box<dyn Env>, seed: u64, steps: usize) {
    let a = rollout(spec, &mut *make(), seed, steps);
    let b = rollout(spec, &mut *make(), seed, steps);
    assert_eq!(a.len(), b.len());
    for (t, (x, y)) in a.iter().zip(&b).enumerate() {
        assert!(
            same_record(x, y),
            "contract[{}]: seed {seed} is not deterministic at step {t}: {x:?} vs {y:?}",
            spec.name
        );
    }
}

/// A rollout of `steps` steps with random actions, checking bounds, finiteness and the episode
/// flags as it goes; returns what each reset and step produced.
fn rollout(spec: &EnvSpec, env: &mut dyn Env, seed: u64, steps: usize) -> Vec<Record> {
    let name = &spec.name;
    let mut env_rng = ChaCha8Rng::seed_from_u64(seed);
    let mut act_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_ac71);
    let mut obs = vec![0.0; spec.observation.dim()];
    let mut records = Vec::with_capacity(steps + 64);
    let mut t = 0;
    let mut episode_over = true;
    for step in 0..steps {
        if episode_over {
            env.reset(&mut env_rng, &mut obs)
                .unwrap_or_else(|e| panic!("contract[{name}]: reset failed (seed {seed}): {e}"));
            check_obs(spec, &obs, seed, "reset");
            records.push((
                Ok(StepOutcome {
                    reward: 0.0,
                    terminated: false,
                    truncated: false,
                }),
                obs.clone(),
            ));
            t = 0;
        }
        let action = sample_action(spec, &mut act_rng);
        let out = env.step(&action, &mut obs).unwrap_or_else(|e| {
            panic!("contract[{name}]: step {step} failed (seed {seed}, action {action:?}): {e}")
        });
        t += 1;
        check_obs(spec, &obs, seed, "step");
        assert!(
            out.reward.is_finite(),
            "contract[{name}]: reward {} (seed {seed})",
            out.reward
        );
        match spec.time_limit {
            Some(n) => assert_eq!(
                out.truncated,
                t == n,
                "contract[{name}]: truncated = {} at episode step {t} with time limit {n} (seed {seed})",
                out.truncated
            ),
            None => assert!(!out.truncated, "contract[{name}]: truncated without a time limit (seed {seed})"),
        }
        records.push((Ok(out), obs.clone()));
        episode_over = out.done();
        if episode_over {
            let after = env.step(&action, &mut obs);
            assert_eq!(
                after,
                Err(Error::NeedsReset),
                "contract[{name}]: step after the episode ended (seed {seed})"
            );
        }
    }
    records
}

fn check_truncation_is_reached(spec: &EnvSpec, make: &impl Fn() -> Box<dyn Env>, steps: usize) {
    let Some(n) = spec.time_limit else { return };
    let reached = SEEDS.iter().any(|&seed| {
        rollout(spec, &mut *make(), seed, steps)
            .iter()
            .any(|(r, _)| r.as_ref().is_ok_and(|o| o.truncated))
    });
    assert!(
        reached,
        "contract[{}]: no episode reached the time limit of {n} steps within {steps} steps \
         for any seed, so truncation went unchecked",
        spec.name
    );
}

fn check_state_round_trip(spec: &EnvSpec, make: &impl Fn() -> Box<dyn Env>, seed: u64) {
    let name = &spec.name;
    let mut env = make();
    let mut env_rng = ChaCha8Rng::seed_from_u64(seed);
    let mut act_rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(17));
    let mut obs = vec![0.0; spec.observation.dim()];
    env.reset(&mut env_rng, &mut obs).unwrap();
    // A few steps in, so that the saved state is not an initial one.
    for _ in 0..(seed % 5 + 1) {
        let action = sample_action(spec, &mut act_rng);
        if env.step(&action, &mut obs).unwrap().done() {
            env.reset(&mut env_rng, &mut obs).unwrap();
        }
    }
    let mut saved = vec![0.0; spec.state_dim];
    env.state(&mut saved);
    assert!(
        saved.iter().all(|v| v.is_finite()),
        "contract[{name}]: state() is not finite: {saved:?}"
    );
    let actions: Vec<Vec<f64>> = (0..REPLAY_STEPS)
        .map(|_| sample_action(spec, &mut act_rng))
        .collect();
    let original = replay(&mut *env, &actions, spec);

    let mut same = env;
    let mut fresh = make();
    for (which, e) in [
        ("the same instance", &mut same),
        ("a fresh instance", &mut fresh),
    ] {
        e.set_state(&saved).unwrap_or_else(|err| {
            panic!("contract[{name}]: set_state(state()) on {which} failed: {err}")
        });
        let mut read = vec![0.0; spec.state_dim];
        e.state(&mut read);
        assert!(
            bits_eq(&read, &saved),
            "contract[{name}]: state() after set_state on {which}: {read:?} vs {saved:?}"
        );
        let again = replay(&mut **e, &actions, spec);
        for (t, (x, y)) in original.iter().zip(&again).enumerate() {
            assert!(
                same_record(x, y),
                "contract[{name}]: set_state round trip on {which} differs at step {t} (seed {seed}): {x:?} vs {y:?}"
            );
        }
    }
    let mut bad = saved.clone();
    bad[0] = f64::NAN;
    assert!(
        make().set_state(&bad).is_err(),
        "contract[{name}]: set_state accepted a NaN state"
    );
}

/// Steps through `actions` until the episode ends, then records one more (refused) step.
fn replay(env: &mut dyn Env, actions: &[Vec<f64>], spec: &EnvSpec) -> Vec<Record> {
    let mut obs = vec![0.0; spec.observation.dim()];
    let mut records = Vec::new();
    for action in actions {
        let out = env.step(action, &mut obs);
        let over = out.as_ref().map_or(true, |o| o.done());
        records.push((out, obs.clone()));
        if over {
            records.push((env.step(action, &mut obs), obs.clone()));
            break;
        }
    }
    records
}

fn check_invalid_actions(spec: &EnvSpec, make: &impl Fn() -> Box<dyn Env>, seed: u64) {
    let name = &spec.name;
    let mut env = make();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut obs = vec![0.0; spec.observation.dim()];
    env.reset(&mut rng, &mut obs).unwrap();
    let mut before = vec![0.0; spec.state_dim];
    let mut after = vec![0.0; spec.state_dim];
    env.state(&mut before);
    for index in 0..spec.action.dim() {
        let (low, high) = (spec.action.low[index], spec.action.high[index]);
        let mut bad_values = vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY];
        if high.is_finite() {
            bad_values.push(high + high.abs().max(1.0));
        }
        if low.is_finite() {
            bad_values.push(low - low.abs().max(1.0));
        }
        for bad in bad_values {
            let mut action = sample_action(spec, &mut rng);
            action[index] = bad;
            match env.step(&action, &mut obs) {
                Err(Error::InvalidAction {
                    index: i, value, ..
                }) => {
                    assert_eq!(
                        i, index,
                        "contract[{name}]: InvalidAction names the wrong coordinate"
                    );
                    assert!(
                        value.to_bits() == bad.to_bits() || (value.is_nan() && bad.is_nan()),
                        "contract[{name}]: InvalidAction names value {value}, not {bad}"
                    );
                }
                other => panic!(
                    "contract[{name}]: action[{index}] = {bad} gave {other:?}, not InvalidAction"
                ),
            }
            env.state(&mut after);
            assert!(
                bits_eq(&before, &after),
                "contract[{name}]: a refused action changed the state"
            );
        }
    }
    let action = sample_action(spec, &mut rng);
    env.step(&action, &mut obs).unwrap_or_else(|e| {
        panic!("contract[{name}]: a valid step after refused actions failed: {e}")
    });
}

fn check_tasks(spec: &EnvSpec, make: &impl Fn() -> Box<dyn Env>) {
    for task in &spec.tasks {
        let mut env = make();
        env.set_task(task).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut obs = vec![0.0; spec.observation.dim()];
        env.reset(&mut rng, &mut obs).unwrap();
        for _ in 0..50 {
            let action = sample_action(spec, &mut rng);
            let out = env.step(&action, &mut obs).unwrap();
            assert!(
                out.reward.is_finite(),
                "contract[{}]: task `{task}` gave reward {}",
                spec.name,
                out.reward
            );
            if out.done() {
                env.reset(&mut rng, &mut obs).unwrap();
            }
        }
    }
}

fn check_obs(spec: &EnvSpec, obs: &[f64], seed: u64, after: &str) {
    assert!(
        obs.iter().all(|v| v.is_finite()),
        "contract[{}]: non-finite observation after {after} (seed {seed}): {obs:?}",
        spec.name
    );
    assert!(
        spec.observation.contains(obs),
        "contract[{}]: observation after {after} outside the declared bounds (seed {seed}): {obs:?}",
        spec.name
    );
}

/// A valid action: uniform within finite bounds (one draw in ten exactly on a bound), within
/// one unit of a lone finite bound, or in `[-1, 1]` where unbounded.
fn sample_action(spec: &EnvSpec, rng: &mut dyn RngCore) -> Vec<f64> {
    let b = &spec.action;
    (0..b.dim())
        .map(|i| {
            let (low, high) = (b.low[i], b.high[i]);
            let u: f64 = rng.random();
            match (low.is_finite(), high.is_finite()) {
                (true, true) => match rng.random_range(0..20) {
                    0 => low,
                    1 => high,
                    _ => (low + (high - low) * u).min(high),
                },
                (true, false) => low + u,
                (false, true) => high - u,
                (false, false) => 2.0 * u - 1.0,
            }
        })
        .collect()
}

fn bits_eq(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

fn same_record(a: &Record, b: &Record) -> bool {
    let same_out = match (&a.0, &b.0) {
        (Ok(x), Ok(y)) => {
            x.reward.to_bits() == y.reward.to_bits()
                && x.terminated == y.terminated
                && x.truncated == y.truncated
        }
        (Err(x), Err(y)) => x == y,
        _ => false,
    };
    same_out && bits_eq(&a.1, &b.1)
}

#[cfg(test)]
mod tests {
    //! The contract must catch each way an environment can break it.

    use super::*;
    use crate::{PointMassWind, PointMassWindConfig, TimeLimit};
    use std::sync::atomic::{AtomicU64, Ordering};

    #[derive(Debug, Clone, Copy, PartialEq)]
    enum Fault {
        None,
        ResetIgnoresRng,
        DeclaresShorterTimeLimit,
        ClipsActions,
        LossyState,
        ObsBoundsTooTight,
        StepsAfterTruncation,
        UnknownTaskAccepted,
    }

    /// The default toy with a time limit of 20, broken in one way.
    #[derive(Debug)]
    struct Faulty {
        inner: TimeLimit<PointMassWind>,
        spec: EnvSpec,
        fault: Fault,
    }

    static RESETS: AtomicU64 = AtomicU64::new(0);

    impl Faulty {
        fn boxed(fault: Fault) -> Box<dyn Env> {
            let inner = TimeLimit::new(
                PointMassWind::new(PointMassWindConfig::default()).unwrap(),
                20,
            );
            let mut spec = inner.spec().clone();
            match fault {
                Fault::DeclaresShorterTimeLimit => spec.time_limit = Some(19),
                Fault::ObsBoundsTooTight => spec.observation = crate::BoxSpec::symmetric(2, 2.0),
                _ => {}
            }
            Box::new(Faulty { inner, spec, fault })
        }
    }

    impl Env for Faulty {
        fn spec(&self) -> &EnvSpec {
            &self.spec
        }
        fn reset(&mut self, rng: &mut dyn RngCore, obs: &mut [f64]) -> Result<()> {
            if self.fault == Fault::ResetIgnoresRng {
                let mut own = ChaCha8Rng::seed_from_u64(RESETS.fetch_add(1, Ordering::Relaxed));
                return self.inner.reset(&mut own, obs);
            }
            self.inner.reset(rng, obs)
        }
        fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepOutcome> {
            match self.fault {
                Fault::ClipsActions => {
                    let a: Vec<f64> = action
                        .iter()
                        .map(|v| if v.is_nan() { 0.0 } else { v.clamp(-0.1, 0.1) })
                        .collect();
                    self.inner.step(&a, obs)
                }
                Fault::StepsAfterTruncation if self.inner.elapsed() == self.inner.limit() => {
                    let mut state = [0.0; 3];
                    self.inner.state(&mut state);
                    state[2] = 0.0;
                    self.inner.set_state(&state)?;
                    self.inner.step(action, obs)
                }
                _ => self.inner.step(action, obs),
            }
        }
        fn state(&self, out: &mut [f64]) {
            self.inner.state(out);
            if self.fault == Fault::LossyState {
                out[0] = out[0] as f32 as f64;
            }
        }
        fn set_state(&mut self, state: &[f64]) -> Result<()> {
            self.inner.set_state(state)
        }
        fn task(&self) -> &str {
            self.inner.task()
        }
        fn set_task(&mut self, name: &str) -> Result<()> {
            if self.fault == Fault::UnknownTaskAccepted
                && !self.spec.tasks.iter().any(|t| t == name)
            {
                return Ok(());
            }
            self.inner.set_task(name)
        }
    }

    #[test]
    fn a_correct_env_passes() {
        check_env_contract(|| Faulty::boxed(Fault::None));
    }

    #[test]
    #[should_panic(expected = "is not deterministic")]
    fn catches_hidden_randomness() {
        check_env_contract(|| Faulty::boxed(Fault::ResetIgnoresRng));
    }

    #[test]
    #[should_panic(expected = "with time limit 19")]
    fn catches_truncation_off_by_one() {
        check_env_contract(|| Faulty::boxed(Fault::DeclaresShorterTimeLimit));
    }

    #[test]
    #[should_panic(expected = "not InvalidAction")]
    fn catches_silent_clipping() {
        check_env_contract(|| Faulty::boxed(Fault::ClipsActions));
    }

    #[test]
    #[should_panic(expected = "set_state round trip")]
    fn catches_a_lossy_state() {
        check_env_contract(|| Faulty::boxed(Fault::LossyState));
    }

    #[test]
    #[should_panic(expected = "outside the declared bounds")]
    fn catches_observations_out_of_bounds() {
        check_env_contract(|| Faulty::boxed(Fault::ObsBoundsTooTight));
    }

    #[test]
    #[should_panic(expected = "step after the episode ended")]
    fn catches_steps_after_the_episode_ended() {
        check_env_contract(|| Faulty::boxed(Fault::StepsAfterTruncation));
    }

    #[test]
    #[should_panic(expected = "not UnknownTask")]
    fn catches_unknown_tasks_accepted() {
        check_env_contract(|| Faulty::boxed(Fault::UnknownTaskAccepted));
    }
}
