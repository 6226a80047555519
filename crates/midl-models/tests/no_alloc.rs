//! After warm-up, a matching update and an intrinsic reward allocate nothing: the training hot
//! path runs once per environment step.
//!
//! The global allocator of this test binary counts the allocations of the test's own thread
//! (`alloc_count::on_this_thread`; everything here runs on it, with one thread).

use midl_core::alloc_count::{self, Counting};
use midl_core::rng::Seeds;
use midl_models::{
    Batch, EmConfig, Ensemble, EnsembleConfig, EnsembleTrainer, GateConfig, MatchingConfig,
    MatchingSettings, MemberConfig, MlpMemberConfig, RewardConfig, RewardSettings,
    TransitionScores, WindMemberConfig,
};

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Transitions of the toy, `s' = s + a + 0.2 (sign x, sign y)`, varying with `step`; rows of
/// every skill and of `z'`.
fn fill(batch: &mut Batch<f32>, step: usize) {
    for i in 0..batch.len() {
        for j in 0..2 {
            let s = (((i * 7 + j * 3 + step * 11) % 23) as f32 - 11.0) / 11.0;
            let a = (((i * 5 + j + step) % 9) as f32 - 4.0) / 10.0;
            batch.s[(i, j)] = s;
            batch.a[(i, j)] = a;
            batch.s_next[(i, j)] = s + a + 0.2 * s.signum();
        }
        batch.z[i] = (i + step) % 5;
    }
}

/// Small ensembles of each member kind (wind, MLP 16-16) with a 16-unit gate and members' std
/// `sigma`.
fn small_ensembles(sigma: f64) -> [EnsembleConfig; 2] {
    let members = [
        MemberConfig::Wind(WindMemberConfig::default()),
        MemberConfig::Mlp(MlpMemberConfig {
            hidden: vec![16, 16],
            ..MlpMemberConfig::default()
        }),
    ];
    members.map(|member| EnsembleConfig {
        member,
        gate: GateConfig {
            hidden: vec![16],
            ..GateConfig::default()
        },
        sigma,
        ..EnsembleConfig::default()
    })
}

#[test]
fn updates_and_rewards_allocate_nothing_after_warm_up() {
    for cfg in small_ensembles(EnsembleConfig::default().sigma) {
        let seeds = Seeds::new(0);
        let mut ensemble = Ensemble::<f32>::new(&cfg, 2, 2, &seeds).unwrap();
        let mut batch = Batch::zeros(64, 2, 2);
        let mut out = vec![0.0f32; 64];
        let mut scores = TransitionScores::new();
        for matching in [
            MatchingConfig::Skill,
            MatchingConfig::Em,
            MatchingConfig::Ot,
            MatchingConfig::Shared,
        ] {
            for reward in [
                RewardConfig::Midl,
                RewardConfig::MemberDisagreement,
                RewardConfig::Disagreement,
                RewardConfig::Euclid,
            ] {
                let mut m = EnsembleTrainer::new(matching, &MatchingSettings::default(), &ensemble)
                    .unwrap();
                let mut r = reward
                    .build(&RewardSettings::default(), 2, 2, cfg.num_members, &seeds)
                    .unwrap();
                let mut noise = seeds.fork("reward", 0);
                let mut step = |t: usize, ensemble: &mut Ensemble<f32>| {
                    fill(&mut batch, t);
                    m.update(ensemble, &batch).unwrap();
                    r.update(&batch, &mut noise).unwrap();
                    ensemble.evaluate(
                        batch.s.as_ref(),
                        batch.a.as_ref(),
                        batch.s_next.as_ref(),
                        &mut scores,
                    );
                    r.reward(&scores, &batch, &mut out).unwrap();
                };
                for t in 0..2 {
                    step(t, &mut ensemble);
                }
                let ((), n) = alloc_count::on_this_thread(|| {
                    for t in 2..7 {
                        step(t, &mut ensemble);
                    }
                });
                assert_eq!(
                    n, 0,
                    "{:?} with {matching:?} and {reward:?}: {n} allocations in 5 steps",
                    cfg.member
                );
            }
        }
    }
}

/// The model-free rewards (URLB's) and UMP's Disagreement, each with its own networks: an
/// update of the representation and the reward of a batch allocate nothing after warm-up.
#[test]
fn model_free_updates_and_rewards_allocate_nothing_after_warm_up() {
    let seeds = Seeds::new(1);
    for reward in RewardConfig::ALL.into_iter().filter(|r| !r.reads_members()) {
        let mut r = reward
            .build::<f32>(&RewardSettings::default(), 2, 2, 0, &seeds)
            .unwrap();
        let dim = r.skills().map_or(0, |s| s.dim());
        let mut batch = Batch::with_skill_dim(64, 2, 2, dim);
        let mut out = vec![0.0f32; 64];
        let scores = TransitionScores::new();
        let mut noise = seeds.fork("reward", 0);
        let mut step = |t: usize| {
            fill(&mut batch, t);
            batch.z.fill(0);
            for i in 0..64 {
                for k in 0..dim {
                    batch.skill[(i, k)] = if (i + t) % dim == k { 1.0 } else { 0.0 };
                }
            }
            r.update(&batch, &mut noise).unwrap();
            r.reward(&scores, &batch, &mut out).unwrap();
        };
        for t in 0..2 {
            step(t);
        }
        let ((), n) = alloc_count::on_this_thread(|| {
            for t in 2..7 {
                step(t);
            }
        });
        assert_eq!(n, 0, "{reward:?}: {n} allocations in 5 steps");
    }
}

/// An EM update that re-seeds its members (split and merge) allocates nothing either: with
/// re-seeding checked at every update and any net gain accepted, every update below re-seeds.
#[test]
fn reseeding_updates_allocate_nothing_after_warm_up() {
    for cfg in small_ensembles(0.1) {
        let mut ensemble = Ensemble::<f32>::new(&cfg, 2, 2, &Seeds::new(0)).unwrap();
        let settings = MatchingSettings {
            em: EmConfig {
                reseed_every: 1,
                reseed_min_gain: -1e9,
                ..EmConfig::default()
            },
            ..MatchingSettings::default()
        };
        let mut m = EnsembleTrainer::new(MatchingConfig::Em, &settings, &ensemble).unwrap();
        let mut batch = Batch::zeros(64, 2, 2);
        // The first update takes no check (no step done yet); the second re-seeds.
        for t in 0..3 {
            fill(&mut batch, t);
            m.update(&mut ensemble, &batch).unwrap();
        }
        let (reseeds, n) = alloc_count::on_this_thread(|| {
            let mut reseeds = 0;
            for t in 3..8 {
                fill(&mut batch, t);
                reseeds += m.update(&mut ensemble, &batch).unwrap().reseeds;
            }
            reseeds
        });
        assert_eq!(reseeds, 5, "{:?}: every update re-seeds", cfg.member);
        assert_eq!(
            n, 0,
            "{:?}: {n} allocations in 5 re-seeding updates",
            cfg.member
        );
    }
}
