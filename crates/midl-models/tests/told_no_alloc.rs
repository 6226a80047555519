//! After warm-up, a TOLD update and every planning call allocate nothing: the update runs once
//! per environment step, the rollout hundreds of times per plan.
//!
//! The global allocator of this test binary counts every allocation made while counting is on.
//! The binary holds this one test, so nothing else allocates while it counts.

use midl_core::alloc_count::{self, Counting};
use midl_core::rng::{uniform, Seeds};
use midl_core::Mat;
use midl_models::{
    EmConfig, EnsembleConfig, MatchingConfig, MatchingSettings, SequenceBatch, SharedConfig,
    SharedLoss, Told, ToldConfig,
};
use midl_plan::Rollout;

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Allocations made by `f`.
fn allocations(f: impl FnOnce()) -> usize {
    alloc_count::on_every_thread(f).1
}

/// Random data in place, new values at every call.
fn fill(batch: &mut SequenceBatch, rng: &mut midl_core::rng::Rng) {
    for m in [&mut batch.obs, &mut batch.actions] {
        for j in 0..m.ncols() {
            m.col_as_slice_mut(j)
                .iter_mut()
                .for_each(|x| *x = uniform(rng, -1.0, 1.0));
        }
    }
    batch
        .rewards
        .iter_mut()
        .for_each(|x| *x = uniform(rng, 0.0, 1.0));
}

#[test]
fn updates_and_planning_calls_allocate_nothing_after_warm_up() {
    let (obs, act, h, b) = (5, 2, 3, 24);
    let mut rng = Seeds::new(0).fork("data", 0);
    let reseeding = MatchingSettings {
        // A re-seeding check at every update that any pair passes: every update re-seeds.
        em: EmConfig {
            reseed_every: 1,
            reseed_min_gain: -1e9,
            ..EmConfig::default()
        },
        ..MatchingSettings::default()
    };
    let independent = MatchingSettings {
        shared: SharedConfig {
            loss: SharedLoss::Independent,
        },
        ..MatchingSettings::default()
    };
    for (k, matching, settings) in [
        (1, MatchingConfig::Skill, MatchingSettings::default()),
        (3, MatchingConfig::Skill, MatchingSettings::default()),
        (2, MatchingConfig::Em, MatchingSettings::default()),
        (3, MatchingConfig::Em, reseeding),
        (3, MatchingConfig::Ot, MatchingSettings::default()),
        (3, MatchingConfig::Shared, MatchingSettings::default()),
        (2, MatchingConfig::Shared, independent),
    ] {
        let cfg = ToldConfig {
            latent_dim: 6,
            enc_dim: 16,
            mlp_dim: 16,
            horizon: h,
            ..ToldConfig::small()
        };
        let ensemble = EnsembleConfig {
            num_members: k,
            ..EnsembleConfig::default()
        };
        let mut told = Told::new(
            &cfg,
            &ensemble,
            matching,
            &settings,
            obs,
            act,
            &Seeds::new(1),
        )
        .unwrap();
        let mut batch = SequenceBatch::zeros(h, b, obs, act);
        // Every skill and the exploration skill z' = k, in a fixed composition.
        batch.skills = (0..b).map(|i| i % (k + 1)).collect();
        batch.weights = vec![1.0; b];
        let mut noise = Seeds::new(2).fork("noise", 0);
        for _ in 0..2 {
            fill(&mut batch, &mut rng);
            told.update(&batch, &mut noise).unwrap();
        }
        fill(&mut batch, &mut rng);
        let (reseeds, n) = alloc_count::on_every_thread(|| {
            let mut reseeds = 0;
            for _ in 0..3 {
                reseeds += told.update(&batch, &mut noise).unwrap().reseeds;
            }
            reseeds
        });
        assert_eq!(n, 0, "K = {k}, {matching:?}: {n} allocations in 3 updates");
        if settings.em.reseed_every > 0 {
            assert_eq!(reseeds, 3, "every update re-seeds");
        }

        // The planner's calls on 40 rows.
        let z = Mat::from_fn(40, 6, |i, j| {
            0.1 * (i as f32 - 20.0) * (j as f32 - 2.0) * 0.05
        });
        let a = Mat::from_fn(40, act, |i, j| ((i + j) % 5) as f32 * 0.4 - 0.8);
        let (mut next, mut r, mut v, mut prior) = (
            Mat::zeros(40, 6),
            vec![0.0; 40],
            vec![0.0; 40],
            Mat::zeros(40, act),
        );
        let o = Mat::from_fn(40, obs, |i, j| (i * j) as f32 * 0.01);
        let mut calls = |told: &mut Told| {
            told.encode(o.as_ref(), next.as_mut());
            told.step(z.as_ref(), a.as_ref(), next.as_mut(), &mut r)
                .unwrap();
            told.terminal_value(z.as_ref(), &mut v).unwrap();
            told.prior_action(z.as_ref(), prior.as_mut(), &mut noise)
                .unwrap();
        };
        calls(&mut told);
        let n = allocations(|| calls(&mut told));
        assert_eq!(n, 0, "K = {k}: {n} allocations in the planning calls");
        // Sparse gating: the first step sizes the buffers for all 40 rows, so that no later
        // routing of them, whatever share each member gets, allocates.
        let mut gate_rng = Seeds::new(3).fork("gate", k as u64);
        for id in told.store().ids().collect::<Vec<_>>() {
            if told.store().name(id).starts_with("gate.") {
                let v = told.store_mut().value_mut(id);
                for j in 0..v.ncols() {
                    v.col_as_slice_mut(j)
                        .iter_mut()
                        .for_each(|x| *x = uniform(&mut gate_rng, -2.0, 2.0));
                }
            }
        }
        told.set_plan_top_k(Some(1)).unwrap();
        calls(&mut told);
        for top in 1..=k {
            told.set_plan_top_k(Some(top)).unwrap();
            let shifted = Mat::from_fn(40, act, |i, j| ((i * 7 + j + top) % 5) as f32 * 0.4 - 0.8);
            let n = allocations(|| {
                told.step(z.as_ref(), shifted.as_ref(), next.as_mut(), &mut r)
                    .unwrap();
                told.step(z.as_ref(), a.as_ref(), next.as_mut(), &mut r)
                    .unwrap();
            });
            assert_eq!(n, 0, "K = {k}, top {top}: {n} allocations in a sparse step");
        }
    }
}
