//! midl-models' benchmark cases at the toy's shapes (paper Section 4.1, H.2): four wind members
//! in 2-D, the default gate, a batch of 256 transitions. One case per matching variant (one
//! update) and per intrinsic reward (one batch of rewards), so that the per-step cost of the
//! 5k-step toy run reads off directly.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use midl_core::rng::{below, uniform, Seeds};
use midl_models::{
    Batch, Ensemble, EnsembleConfig, EnsembleTrainer, MatchingConfig, MatchingSettings,
    MemberConfig, OptimConfig, RewardConfig, RewardSettings, TransitionScores, WindMemberConfig,
};

const BATCH: usize = 256;

/// Toy transitions from all four quadrants, labelled by quadrant (a specialised run).
fn batch() -> Batch<f32> {
    let mut rng = Seeds::new(0).fork("bench", 0);
    let mut b = Batch::zeros(BATCH, 2, 2);
    for i in 0..BATCH {
        let q = below(&mut rng, 4);
        let sign = [[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]][q];
        for (j, sign) in sign.into_iter().enumerate() {
            let s: f32 = sign * uniform(&mut rng, 0.0, 1.0);
            let a: f32 = uniform(&mut rng, -0.5, 0.5);
            b.s[(i, j)] = s;
            b.a[(i, j)] = a;
            b.s_next[(i, j)] = s + a + 0.2 * sign;
        }
        b.z[i] = q;
    }
    b
}

fn ensemble() -> Ensemble<f32> {
    let cfg = EnsembleConfig {
        member: MemberConfig::Wind(WindMemberConfig::default()),
        ..EnsembleConfig::default()
    };
    Ensemble::new(&cfg, 2, 2, &Seeds::new(0)).expect("valid config")
}

fn bench(c: &mut Criterion) {
    let batch = batch();
    let mut group = c.benchmark_group("models");
    group.throughput(Throughput::Elements(BATCH as u64));
    let settings = MatchingSettings {
        optim: OptimConfig {
            member_lr: 1e-2,
            ..OptimConfig::default()
        },
        ..MatchingSettings::default()
    };
    for (name, kind) in [
        ("update_skill", MatchingConfig::Skill),
        ("update_em", MatchingConfig::Em),
        ("update_ot", MatchingConfig::Ot),
        ("update_shared", MatchingConfig::Shared),
    ] {
        let mut ens = ensemble();
        let mut matching = EnsembleTrainer::new(kind, &settings, &ens).expect("valid settings");
        group.bench_function(name, |b| {
            b.iter(|| black_box(matching.update(&mut ens, &batch).expect("update")))
        });
    }
    let ens = ensemble();
    for (name, kind) in [
        ("reward_midl", RewardConfig::Midl),
        ("reward_disagreement", RewardConfig::MemberDisagreement),
        ("reward_euclid", RewardConfig::Euclid),
    ] {
        let mut reward = kind
            .build(
                &RewardSettings::default(),
                ens.state_dim(),
                ens.action_dim(),
                ens.num_members(),
                &Seeds::new(0),
            )
            .expect("valid settings");
        let mut out = vec![0.0f32; BATCH];
        let mut scores = TransitionScores::new();
        // A reward is the backbone's scores of the batch, then the reward's own pass.
        group.bench_function(name, |b| {
            b.iter(|| {
                ens.evaluate(
                    batch.s.as_ref(),
                    batch.a.as_ref(),
                    batch.s_next.as_ref(),
                    &mut scores,
                );
                reward.reward(&scores, &batch, &mut out).expect("reward");
                black_box(out[0])
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
