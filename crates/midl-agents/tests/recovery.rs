//! Learning tests that can fail: MIDL pretraining on the quadrant-wind toy recovers the winds.
//!
//! Each run is the toy's 5000 steps with the defaults of `configs/toy.toml`; seeds are fixed,
//! so the outcome is deterministic for a given build. The assertions are set below what was
//! measured (`results/toy/summary.md`), so that a change of floating-point rounding elsewhere,
//! which changes every trajectory, does not flip them, while a broken loop, reward or matching
//! (no skill settling anywhere, members not fitting their data) does.

use midl_agents::{pretrain, ExperimentConfig};

/// Runs MIDL with EM matching (paper G.1) over `seeds` with the extra overrides; returns the
/// number of true winds each run recovered.
fn recovered(seeds: std::ops::Range<u64>, extra: &[String]) -> Vec<usize> {
    seeds
        .map(|seed| {
            let mut sets = vec!["matching=em".to_string(), format!("seed={seed}")];
            sets.extend_from_slice(extra);
            let config = ExperimentConfig::load("", &sets).unwrap();
            let outcome = pretrain(&config).unwrap();
            outcome
                .wind_match
                .expect("the toy has wind members")
                .recovered_count
        })
        .collect()
}

#[test]
fn midl_with_em_recovers_all_four_winds() {
    // Measured: all four in each of seeds 0 to 9 (results/toy/summary.md).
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
    // Measured: all four in each of seeds 0 to 9.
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
