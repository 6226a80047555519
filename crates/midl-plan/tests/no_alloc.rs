//! A plan call allocates nothing: MPPI and CEM, with and without policy sequences and a
//! terminal value, over a linear system and over cart-pole's true dynamics through
//! [`EnvRollout`], the first call included (every buffer is sized at construction).
//!
//! The global allocator of this test binary counts the allocations that the test's own thread
//! makes while counting is on (the harness's other threads are left out on purpose).

mod common;

use common::Lqr;
use midl_core::alloc_count::{self, Counting};
use midl_core::rng::Seeds;
use midl_envs::{CartpoleConfig, Env};
use midl_plan::{Cem, CemConfig, EnvRollout, Mode, Mppi, MppiConfig, Planner, Rollout};

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Allocations made by `f` on this thread.
fn allocations_in(f: impl FnOnce()) -> usize {
    alloc_count::on_this_thread(f).1
}

#[test]
fn the_counter_sees_an_allocation() {
    let n = allocations_in(|| {
        std::hint::black_box(Box::new(1u64));
    });
    assert_eq!(n, 1);
}

/// Plans `calls` times from a moving state, with a horizon change and a reset on the way, and
/// returns the allocations of all the calls.
fn count_plans(
    planner: &mut dyn Planner,
    model: &mut dyn Rollout,
    state: &mut [f32],
    calls: usize,
) -> usize {
    let mut rng = Seeds::new(3).fork("plan", 0);
    let mut action = vec![0.0f32; planner.action_dim()];
    let mut actions_sum = 0.0f32;
    let max = planner.max_horizon();
    let n = allocations_in(|| {
        for call in 0..calls {
            let mode = if call % 2 == 0 {
                Mode::Train
            } else {
                Mode::Eval
            };
            if call == calls / 2 {
                planner.reset();
                planner.set_horizon(max - 1).unwrap();
                planner.set_std_lower_bound(0.2).unwrap();
            }
            planner
                .plan(state, model, &mut rng, mode, &mut action)
                .unwrap();
            actions_sum += action.iter().sum::<f32>();
            state[0] += 0.01 * action[0];
        }
    });
    assert!(actions_sum.is_finite());
    n
}

#[test]
fn planning_on_a_linear_system_allocates_nothing() {
    let sys = Lqr::double_integrator(0.2);
    let (p, k) = sys.riccati();
    for with_policy in [false, true] {
        let mut model = sys.rollout(Some(&p));
        if with_policy {
            model = model.with_policy(&k);
        }
        let mut mppi = Mppi::new(MppiConfig::tdmpc(), 4, 2).unwrap();
        let mut state = [0.3, -0.2, 0.0, 0.1];
        let n = count_plans(&mut mppi, &mut model, &mut state, 6);
        assert_eq!(n, 0, "MPPI (policy {with_policy}) allocated {n} times");

        let config = CemConfig {
            mixture_coef: 0.05,
            ..CemConfig::default()
        };
        let mut cem = Cem::new(config, 4, 2).unwrap();
        let n = count_plans(&mut cem, &mut model, &mut state, 6);
        assert_eq!(n, 0, "CEM (policy {with_policy}) allocated {n} times");
        assert!(model.calls > 0);
    }
}

#[test]
fn planning_on_cartpole_through_env_rollout_allocates_nothing() {
    let config = CartpoleConfig {
        task: "swingup".into(),
        action_repeat: 2,
        ..Default::default()
    };
    let mut env = config.make().unwrap();
    let mut obs = [0.0; 5];
    env.reset(&mut Seeds::new(0).fork("env", 0), &mut obs)
        .unwrap();
    let mut model = EnvRollout::new(config.make().unwrap()).unwrap();
    let mut state = [0.0f32; 5];
    model.rollout_state(&env, &mut state);
    let small = MppiConfig {
        num_samples: 32,
        num_elites: 8,
        iterations: 2,
        ..MppiConfig::tdmpc()
    };
    let mut mppi = Mppi::new(small, 5, 1).unwrap();
    let n = count_plans(&mut mppi, &mut model, &mut state, 4);
    assert_eq!(n, 0, "MPPI on EnvRollout allocated {n} times");
    let n = allocations_in(|| model.rollout_state(&env, &mut state));
    assert_eq!(n, 0);
}
