//! What the integration tests share: scratch folders, configs from overrides, stopped runs.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use midl_agents::{Outcome, RunConfig, RunControl, RunResult};

/// A fresh, not yet existing folder under the system's temporary folder, of this call alone:
/// the tests of one binary run at the same time, and two of them may pick the same `name`.
pub fn scratch(name: &str) -> PathBuf {
    static CALLS: AtomicUsize = AtomicUsize::new(0);
    let call = CALLS.fetch_add(1, Ordering::Relaxed);
    let pid = std::process::id();
    let dir = std::env::temp_dir().join(format!("midl-agents-{pid}-{call}-{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// The config of `text` with `sets` applied, or a panic naming the error.
pub fn load(text: &str, sets: &[&str]) -> RunConfig {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    RunConfig::load(text, &sets).unwrap_or_else(|e| panic!("{sets:?}: {e}"))
}

/// The toy's config file with `sets` applied.
pub fn toy(sets: &[&str]) -> RunConfig {
    load(include_str!("../../../../configs/toy.toml"), sets)
}

/// The bytes of `dir/name`.
pub fn read(dir: &Path, name: &str) -> Vec<u8> {
    std::fs::read(dir.join(name)).unwrap_or_else(|e| panic!("{}: {e}", dir.join(name).display()))
}

/// A result without its timings.
pub fn untimed(mut r: RunResult) -> RunResult {
    r.seconds = 0.0;
    r.steps_per_second = 0.0;
    r
}

/// A control that stops after the episode ending at or past `k` environment steps.
pub fn stop_at(k: usize) -> RunControl {
    RunControl {
        stop_after: Some(k),
        ..RunControl::default()
    }
}

/// The result of a run that must have finished.
pub fn finished(outcome: Outcome) -> RunResult {
    outcome.finished().expect("the run ran to its end")
}

/// Runs `run` whole, then stopped at each `k` and resumed: `files` and the result (timings
/// aside) must be the same bytes.
pub fn check_resume(
    name: &str,
    run: &dyn Fn(&Path, &RunControl) -> Outcome,
    ks: &[usize],
    files: &[&str],
) {
    let root = scratch(name);
    let whole_dir = root.join("whole");
    let whole = untimed(finished(run(&whole_dir, &RunControl::default())));
    for &k in ks {
        let dir = root.join(format!("stop{k}"));
        assert_eq!(
            run(&dir, &stop_at(k)),
            Outcome::Stopped,
            "{name}: the run did not stop at {k}"
        );
        assert!(!dir.join("result.json").exists());
        let resumed = untimed(finished(
            midl_agents::resume(&dir, &RunControl::default()).unwrap(),
        ));
        assert_eq!(resumed, whole, "{name}: result after a stop at {k}");
        for file in files {
            assert!(
                read(&dir, file) == read(&whole_dir, file),
                "{name}: {file} differs after a stop at step {k}"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&root);
}

/// An error with its sources, one after another.
#[allow(unused_imports)] // Not every test binary that shares this module reads errors.
pub use midl_agents::error_chain as chain;

/// Rewrites the manifest of the checkpoint or run folder `dir` to match its files as they are
/// now: what a deliberate edit of a file (a test's stand-in for another machine's checkpoint)
/// must do to get past the checksums.
pub fn reseal(dir: &Path) {
    use sha2::{Digest, Sha256};
    let path = dir.join("manifest.json");
    let mut m: serde_json::Value = serde_json::from_slice(&read(dir, "manifest.json")).unwrap();
    let files = m["files"].as_object_mut().unwrap();
    for (name, sum) in files.iter_mut() {
        let bytes = read(dir, name);
        let hex: String = Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        sum["bytes"] = serde_json::json!(bytes.len());
        sum["sha256"] = serde_json::json!(hex);
    }
    std::fs::write(path, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
}
