//! The planner's own cost: one MPPI plan call at TD-MPC's sizes (reference §1.4: 512 Gaussian
//! plus 25 policy sequences = 537, horizon 5, 6 iterations, 64 elites; latent 50, action 6)
//! over a synthetic rollout whose step is a few flops per entry, so that the time measured is
//! the planner's (sampling, values, elites, refit), not a model's.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use midl_core::rng::Seeds;
use midl_core::{MatMut, MatRef};
use midl_plan::{Cem, CemConfig, Mode, Mppi, MppiConfig, Planner, Result, Rollout};
use rand::RngCore;

const STATE_DIM: usize = 50;
const ACTION_DIM: usize = 6;

/// `s' = 0.99 s + 0.01 a[c mod 6]`, `r = −Σ (s'_c − 0.5)²` over the first 6 coordinates, a
/// terminal value of the same form and the prior action `tanh(s[..6])`: every input is read,
/// every output written, at a cost far below a network's.
#[derive(Debug)]
struct Synthetic;

impl Rollout for Synthetic {
    fn state_dim(&self) -> usize {
        STATE_DIM
    }

    fn action_dim(&self) -> usize {
        ACTION_DIM
    }

    fn step(
        &mut self,
        states: MatRef<'_, f32>,
        actions: MatRef<'_, f32>,
        mut next: MatMut<'_, f32>,
        rewards: &mut [f32],
    ) -> Result<()> {
        rewards.fill(0.0);
        for c in 0..STATE_DIM {
            let a = actions.col(c % ACTION_DIM);
            let s = states.col(c);
            let mut out = next.as_mut().col_mut(c);
            for i in 0..states.nrows() {
                let x = 0.99 * s[i] + 0.01 * a[i];
                out[i] = x;
                if c < ACTION_DIM {
                    rewards[i] -= (x - 0.5) * (x - 0.5);
                }
            }
        }
        Ok(())
    }

    fn terminal_value(&mut self, states: MatRef<'_, f32>, values: &mut [f32]) -> Result<bool> {
        values.fill(0.0);
        for c in 0..ACTION_DIM {
            let s = states.col(c);
            for (i, v) in values.iter_mut().enumerate() {
                *v -= 10.0 * (s[i] - 0.5) * (s[i] - 0.5);
            }
        }
        Ok(true)
    }

    fn prior_action(
        &mut self,
        states: MatRef<'_, f32>,
        mut actions: MatMut<'_, f32>,
        _rng: &mut dyn RngCore,
    ) -> Result<bool> {
        for j in 0..ACTION_DIM {
            for i in 0..states.nrows() {
                actions[(i, j)] = states[(i, j)].tanh();
            }
        }
        Ok(true)
    }
}

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("plan");
    let config = MppiConfig::tdmpc();
    let sequences = config.num_samples + config.num_pi_trajs();
    // Throughput in rollout steps: sequences × horizon × iterations.
    group.throughput(Throughput::Elements(
        (sequences * config.horizon * config.iterations) as u64,
    ));
    let state: Vec<f32> = (0..STATE_DIM).map(|c| 0.01 * c as f32).collect();
    let mut rng = Seeds::new(0).fork("bench", 0);
    let mut action = [0.0f32; ACTION_DIM];

    let mut mppi = Mppi::new(config, STATE_DIM, ACTION_DIM).unwrap();
    group.bench_function("mppi_tdmpc_537x5x6_s50_a6", |b| {
        b.iter(|| {
            mppi.plan(&state, &mut Synthetic, &mut rng, Mode::Train, &mut action)
                .unwrap();
            std::hint::black_box(action);
        })
    });

    let mut cem = Cem::new(CemConfig::default(), STATE_DIM, ACTION_DIM).unwrap();
    group.bench_function("cem_512x5x6_s50_a6", |b| {
        b.iter(|| {
            cem.plan(&state, &mut Synthetic, &mut rng, Mode::Train, &mut action)
                .unwrap();
            std::hint::black_box(action);
        })
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
