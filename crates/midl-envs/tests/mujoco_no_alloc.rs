//! A step of a DeepMind Control environment allocates nothing on the Rust side (MuJoCo's own
//! arena is C memory and is not counted), through resets, state round trips and task changes.
#![cfg(feature = "mujoco")]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use midl_envs::mujoco;
use midl_envs::Env;
use rand::{Rng, SeedableRng};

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
fn stepping_a_dmc_env_allocates_nothing() {
    for info in mujoco::domains() {
        let mut env: Box<dyn Env> = Box::new(mujoco::make(info.name, info.tasks[0]).unwrap());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut obs = vec![0.0; env.obs_dim()];
        let mut action = vec![0.0; env.action_dim()];
        let mut state = vec![0.0; env.state_dim()];
        let tasks = env.spec().tasks.clone();
        env.reset(&mut rng, &mut obs).unwrap();

        let before = allocations();
        let mut sum = 0.0;
        for t in 0..1500 {
            for a in action.iter_mut() {
                *a = rng.random_range(-1.0..=1.0);
            }
            let out = env.step(&action, &mut obs).unwrap();
            sum += out.reward;
            if t % 7 == 0 {
                env.state(&mut state);
                env.set_state(&state).unwrap();
            }
            if t % 100 == 0 {
                env.set_task(&tasks[(t / 100) % tasks.len()]).unwrap();
            }
            if out.done() {
                env.reset(&mut rng, &mut obs).unwrap();
            }
        }
        let used = allocations() - before;
        assert_eq!(used, 0, "{}: {used} allocations in 1500 steps", info.name);
        assert!(sum.is_finite() && sum != 0.0, "{}: return {sum}", info.name);
    }
    // The counter itself works: one boxed value is one allocation.
    let before = allocations();
    let probe = std::hint::black_box(Box::new(1u8));
    assert_eq!(
        allocations() - before,
        1,
        "the counter missed a Box ({probe})"
    );
}
