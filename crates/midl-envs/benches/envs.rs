//! Steps per second of each MuJoCo domain through midl's `Env`, against raw MuJoCo stepping of
//! the same model (issue 5: the wrapper's overhead over raw stepping stays under 5%).
//!
//! Both cases run `STEPS` control steps with uniform random actions and a reset every 1000
//! control steps (an episode). `<domain>_env` goes through `Env::step` and `Env::reset` of
//! `mujoco::make(domain, task)`: the action mapped onto the control ranges, dm_control's
//! sub-steps, the observation and the reward. `<domain>_raw` does only MuJoCo's part: the same
//! number of `mj_step` calls per control step on the same model, random controls inside the
//! control ranges, `mj_resetData` at the same points. The random draws are the same kind in both
//! (one uniform per action coordinate), so the difference is the task logic around the physics.
//! Run with `cargo xtask bench envs` (needs `cargo xtask setup-mujoco`).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use midl_envs::{mujoco, Env};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Control steps per measured call.
const STEPS: usize = 2000;
/// Control steps per episode: dm_control's 1000-step episodes.
const EPISODE: usize = 1000;

/// (case name, domain, task).
const DOMAINS: &[(&str, &str, &str)] = &[
    ("walker", "walker", "walk"),
    ("quadruped", "quadruped", "walk"),
    ("humanoid", "humanoid", "walk"),
    ("swimmer", "swimmer", "forward"),
];

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("envs");
    group.sample_size(10);
    group.throughput(Throughput::Elements(STEPS as u64));
    for &(name, domain, task) in DOMAINS {
        let mut env = mujoco::make(domain, task).expect("run `cargo xtask setup-mujoco` first");
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut obs = vec![0.0; env.obs_dim()];
        let mut action = vec![0.0; env.action_dim()];
        group.bench_function(format!("{name}_env"), |b| {
            b.iter(|| {
                env.reset(&mut rng, &mut obs).unwrap();
                for t in 0..STEPS {
                    if t > 0 && t % EPISODE == 0 {
                        env.reset(&mut rng, &mut obs).unwrap();
                    }
                    action
                        .iter_mut()
                        .for_each(|a| *a = rng.random_range(-1.0..1.0));
                    env.step(&action, &mut obs).unwrap();
                }
                obs[0]
            })
        });

        let physics = env.physics();
        let n_sub = physics.n_sub_steps();
        let model = physics.model().clone();
        let ranges: Vec<[f64; 2]> = model.actuator_ctrlrange().to_vec();
        let mut data = model.make_data();
        group.bench_function(format!("{name}_raw"), |b| {
            b.iter(|| {
                data.reset();
                for t in 0..STEPS {
                    if t > 0 && t % EPISODE == 0 {
                        data.reset();
                    }
                    for (u, r) in data.ctrl_mut().iter_mut().zip(&ranges) {
                        *u = r[0] + (r[1] - r[0]) * rng.random::<f64>();
                    }
                    for _ in 0..n_sub {
                        data.step();
                    }
                }
                data.qpos()[0]
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
