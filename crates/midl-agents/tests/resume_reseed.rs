//! Exact resume with EM's split-and-merge re-seeding on (midl-models' `EmConfig::reseed_every`):
//! the re-seeding keeps no state of its own (it is checked by the members' Adam step count and
//! is deterministic given the batch), so a run stopped after any step and resumed from its folder
//! still ends with the bytes of a run never interrupted.

use std::path::{Path, PathBuf};

use midl_agents::{
    resume_pretrain, run_pretrain, run_pretrain_with, ExperimentConfig, RunControl, RunResult,
};

/// A fresh, not yet existing folder under the system's temporary folder.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("midl-resume-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// 1000 steps of MIDL with EM, a checkpoint every 300 steps; with `reseed`, a re-seeding check
/// every 50 updates that accepts any pair, so that each of the run's ten checks re-seeds;
/// without, none at all.
fn config(reseed: bool) -> ExperimentConfig {
    let mut sets = vec![
        "steps=1000",
        "checkpoint_every=300",
        "pretrain.batch_size=32",
        "seed=5",
        "threads=1",
        "method=midl",
        "matching=em",
    ];
    if reseed {
        sets.extend([
            "matching_settings.em.reseed_every=50",
            "matching_settings.em.reseed_min_gain=-1e9",
        ]);
    } else {
        sets.push("matching_settings.em.reseed_every=0");
    }
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    ExperimentConfig::load("", &sets).unwrap()
}

/// The result without its timings.
fn untimed(mut r: RunResult) -> RunResult {
    r.seconds = 0.0;
    r.steps_per_second = 0.0;
    r
}

fn read(dir: &Path, name: &str) -> Vec<u8> {
    std::fs::read(dir.join(name)).unwrap_or_else(|e| panic!("{}: {e}", dir.join(name).display()))
}

#[test]
fn midl_with_reseeding_em_resumes_exactly_from_any_step() {
    let root = scratch("reseed");
    let config = config(true);
    let whole_dir = root.join("whole");
    let whole = untimed(run_pretrain(&config, &whole_dir).unwrap());
    let plain = untimed(run_pretrain(&self::config(false), &root.join("plain")).unwrap());
    assert_ne!(
        whole.learned_winds, plain.learned_winds,
        "the re-seedings changed the run"
    );
    // Before the first checkpoint, inside an episode after one, and after the last one.
    for k in [137, 470, 999] {
        let dir = root.join(format!("k{k}"));
        let control = RunControl {
            stop_after: Some(k),
            ..RunControl::default()
        };
        assert!(run_pretrain_with(&config, &dir, control).unwrap().is_none());
        let resumed = resume_pretrain(&dir, RunControl::default())
            .unwrap()
            .expect("the resumed run ends");
        assert_eq!(untimed(resumed), whole, "result after a stop at {k}");
        for file in ["metrics.csv", "visits.csv", "config.toml"] {
            assert!(
                read(&dir, file) == read(&whole_dir, file),
                "{file} differs after a stop at step {k}"
            );
        }
    }
    std::fs::remove_dir_all(root).unwrap();
}
