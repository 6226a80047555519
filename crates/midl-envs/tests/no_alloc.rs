//! `step` allocates nothing, through every wrapper and behind `Box<dyn Env>`.
//!
//! A counting global allocator, per thread so that the test harness does not interfere.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use midl_envs::{
    ActionRepeat, CartpoleConfig, Env, PendulumConfig, PointMassConfig, PointMassWindConfig, Rail,
    ReacherConfig, RescaleAction, TimeLimit,
};
use rand::SeedableRng;

struct Counting;

thread_local! {
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: every call is forwarded to the system allocator unchanged; the counter is a
// thread-local `Cell` with a const initialiser, which never allocates.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.with(|n| n.set(n.get() + 1));
        // SAFETY: the caller upholds `GlobalAlloc::alloc`'s contract, which `System` shares.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` was returned by `System.alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations() -> usize {
    ALLOCATIONS.with(|n| n.get())
}

#[test]
fn stepping_a_wrapped_boxed_env_allocates_nothing() {
    let config = PointMassWindConfig {
        task: "reach_origin".into(),
        ..Default::default()
    };
    let raw: Box<dyn Env> = Box::new(RescaleAction::new(config.make().unwrap()).unwrap());
    let mut env: Box<dyn Env> = Box::new(TimeLimit::new(ActionRepeat::new(raw, 2), 30));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut obs = [0.0; 2];
    let mut state = vec![0.0; env.state_dim()];
    let actions = [[0.3, -0.7], [1.0, -1.0], [0.0, 0.0], [-0.5, 0.25]];

    let before = allocations();
    let mut steps = 0;
    let mut sum = 0.0;
    env.reset(&mut rng, &mut obs).unwrap();
    for t in 0..1000 {
        let out = env.step(&actions[t % 4], &mut obs).unwrap();
        sum += out.reward;
        steps += 1;
        env.state(&mut state);
        env.set_state(&state).unwrap();
        if out.done() {
            env.reset(&mut rng, &mut obs).unwrap();
        }
    }
    let used = allocations() - before;
    assert_eq!(used, 0, "{used} allocations in {steps} steps");
    // The counter itself works: one boxed value is one allocation.
    let probe = std::hint::black_box(Box::new(steps));
    assert_eq!(
        allocations() - before,
        1,
        "the allocation counter missed a Box ({probe})"
    );
    assert!(sum.is_finite() && sum < 0.0);
}

/// Steps `env` through 1000 calls with state round trips and resets, and returns the number
/// of allocations and the summed reward.
fn count_steps(env: &mut dyn Env, actions: &[&[f64]]) -> (usize, f64) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut obs = [0.0; 16];
    let obs = &mut obs[..env.obs_dim()];
    let mut state = [0.0; 16];
    let state = &mut state[..env.state_dim()];
    let before = allocations();
    let mut sum = 0.0;
    env.reset(&mut rng, obs).unwrap();
    for t in 0..1000 {
        let out = env.step(actions[t % actions.len()], obs).unwrap();
        sum += out.reward;
        env.state(state);
        env.set_state(state).unwrap();
        if out.done() {
            env.reset(&mut rng, obs).unwrap();
        }
    }
    (allocations() - before, sum)
}

/// A domain's name, the environment and the actions it cycles through.
type Case = (&'static str, Box<dyn Env>, Vec<&'static [f64]>);

#[test]
fn stepping_the_native_domains_allocates_nothing() {
    let cartpole = |task: &str| -> Box<dyn Env> {
        let config = CartpoleConfig {
            task: task.into(),
            episode_length: 300,
            action_repeat: 2,
            ..Default::default()
        };
        Box::new(config.make().unwrap())
    };
    let cases: Vec<Case> = vec![
        (
            "cartpole balance",
            cartpole("balance"),
            vec![&[0.3], &[-1.0], &[1.0]],
        ),
        (
            "cartpole swingup_sparse",
            cartpole("swingup_sparse"),
            vec![&[1.0], &[-0.2]],
        ),
        (
            "cartpole inelastic rail",
            Box::new(
                CartpoleConfig {
                    task: "swingup".into(),
                    rail: Rail::Inelastic,
                    ..Default::default()
                }
                .make()
                .unwrap(),
            ),
            vec![&[1.0], &[1.0], &[0.5]],
        ),
        (
            "cartpole reward_free",
            cartpole("reward_free"),
            vec![&[0.0], &[-1.0]],
        ),
        (
            "pendulum swingup",
            Box::new(
                PendulumConfig {
                    task: "swingup".into(),
                    episode_length: 200,
                    ..Default::default()
                }
                .make()
                .unwrap(),
            ),
            vec![&[1.0], &[1.0], &[-0.7]],
        ),
        (
            "reacher reach_top_left",
            Box::new(
                ReacherConfig {
                    task: "reach_top_left".into(),
                    episode_length: 150,
                    action_repeat: 3,
                    reward_margin: 0.05,
                    ..Default::default()
                }
                .make()
                .unwrap(),
            ),
            vec![&[1.0, -1.0], &[0.2, 0.9], &[-1.0, 0.0]],
        ),
        (
            "point_mass reach_bottom_right",
            Box::new(
                PointMassConfig {
                    task: "reach_bottom_right".into(),
                    episode_length: 250,
                    ..Default::default()
                }
                .make()
                .unwrap(),
            ),
            vec![&[1.0, -1.0], &[1.0, -0.5], &[-0.3, 1.0]],
        ),
    ];
    for (name, mut env, actions) in cases {
        let (used, sum) = count_steps(&mut *env, &actions);
        assert_eq!(used, 0, "{name}: {used} allocations in 1000 steps");
        assert!(sum.is_finite() && sum >= 0.0, "{name}: {sum}");
    }
}

/// Every domain of the registry this build can make, as the registry stacks it (time limit,
/// action repeat, and the reward-free wrapper on the MuJoCo domains), switching tasks as it
/// goes.
#[test]
fn stepping_every_registry_domain_allocates_nothing() {
    use midl_envs::registry::{self, EnvRequest};
    use rand::Rng;
    for domain in registry::domains().iter().filter(|d| d.available()) {
        let request = EnvRequest {
            episode_length: Some(120),
            ..EnvRequest::default()
        };
        let mut env = domain.build(&request).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let mut obs = vec![0.0; env.obs_dim()];
        let mut action = vec![0.0; env.action_dim()];
        let mut state = vec![0.0; env.state_dim()];
        let bounds = env.spec().action.clone();
        let tasks = env.spec().tasks.clone();
        env.reset(&mut rng, &mut obs).unwrap();
        let before = allocations();
        let mut sum = 0.0;
        for t in 0..300 {
            for (i, a) in action.iter_mut().enumerate() {
                *a = rng.random_range(bounds.low[i]..=bounds.high[i]);
            }
            let out = env.step(&action, &mut obs).unwrap();
            sum += out.reward;
            env.state(&mut state);
            env.set_state(&state).unwrap();
            if t % 50 == 0 {
                env.set_task(&tasks[(t / 50) % tasks.len()]).unwrap();
            }
            if out.done() {
                env.reset(&mut rng, &mut obs).unwrap();
            }
        }
        let used = allocations() - before;
        assert_eq!(used, 0, "{}: {used} allocations in 300 steps", domain.name);
        assert!(sum.is_finite(), "{}: return {sum}", domain.name);
    }
}
