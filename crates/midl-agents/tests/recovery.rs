//! Learning tests that can fail: MIDL pretraining on the quadrant-wind toy recovers the winds.
//!
//! Each run is the toy's 5000 steps with `configs/toy.toml`; seeds are fixed, so the outcome is
//! deterministic for a given build. The assertions are set below what was measured
//! (`results/toy/summary.md`), so that a change of floating-point rounding elsewhere, which
//! changes every trajectory, does not flip them, while a broken loop, reward or matching (no
//! skill settling anywhere, members not fitting their data) does.

mod common;

use midl_agents::{pretrain, RunControl};

/// Runs MIDL with EM matching (paper G.1) over `seeds` with the extra overrides; returns the
/// number of true winds each run recovered.
fn recovered(seeds: std::ops::Range<u64>, extra: &[String]) -> Vec<usize> {
    let root = common::scratch("recovery");
    let counts = seeds
        .map(|seed| {
            let seed = format!("seed={seed}");
            let mut sets = vec!["matching=em", seed.as_str()];
            sets.extend(extra.iter().map(String::as_str));
            let config = common::toy(&sets);
            let r = common::finished(
                pretrain(&config, &root.join(&seed), &RunControl::default()).unwrap(),
            );
            r.evaluation["winds_recovered"].as_u64().unwrap() as usize
        })
        .collect();
    let _ = std::fs::remove_dir_all(root);
    counts
}

#[test]
fn midl_with_em_recovers_all_four_winds() {
    let counts = recovered(0..6, &[]);
    assert!(
        counts.iter().filter(|&&c| c == 4).count() >= 5,
        "winds recovered per seed: {counts:?}"
    );
    assert!(
        counts.iter().all(|&c| c >= 2),
        "winds recovered per seed: {counts:?}"
    );
}

#[test]
fn midl_with_em_recovers_other_winds_too() {
    let norm = 0.3 * std::f64::consts::SQRT_2;
    let extra = [
        "env.winds=[[0.3,0.3],[-0.3,0.3],[-0.3,-0.3],[0.3,-0.3]]".to_string(),
        format!("ensemble.member.norm={norm}"),
    ];
    let counts = recovered(0..6, &extra);
    assert!(
        counts.iter().filter(|&&c| c == 4).count() >= 5,
        "winds recovered per seed: {counts:?}"
    );
    assert!(
        counts.iter().all(|&c| c >= 2),
        "winds recovered per seed: {counts:?}"
    );
}
