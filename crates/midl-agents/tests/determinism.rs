//! Same config, same seed, one thread: the same bytes, run after run.

use midl_agents::{run_pretrain, ExperimentConfig};

#[test]
fn two_runs_of_one_config_write_identical_metrics() {
    let sets: Vec<String> = [
        "steps=800",
        "pretrain.batch_size=32",
        "seed=11",
        "threads=1",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let config = ExperimentConfig::load("", &sets).unwrap();
    let root = std::env::temp_dir().join(format!("midl-determinism-{}", std::process::id()));
    let (a, b) = (root.join("a"), root.join("b"));
    let ra = run_pretrain(&config, &a).unwrap();
    let rb = run_pretrain(&config, &b).unwrap();
    for name in ["metrics.csv", "visits.csv", "config.toml"] {
        let (x, y) = (
            std::fs::read(a.join(name)).unwrap(),
            std::fs::read(b.join(name)).unwrap(),
        );
        assert!(x == y, "{name} differs between the two runs");
    }
    assert_eq!(ra.learned_winds, rb.learned_winds);
    // Another seed gives another run.
    let other = ExperimentConfig { seed: 12, ..config };
    let rc = run_pretrain(&other, &root.join("c")).unwrap();
    assert_ne!(ra.learned_winds, rc.learned_winds);
    std::fs::remove_dir_all(root).unwrap();
}
