//! Exact resume: with one thread and a fixed seed, a run stopped after any step and resumed from
//! its folder ends with the bytes of a run never interrupted (`metrics.csv`, `visits.csv`) and
//! the same result (learned winds included; only the timings differ).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use midl_agents::{
    resume_pretrain, run_pretrain, run_pretrain_with, Error, ExperimentConfig, RunControl,
    RunResult,
};

/// A fresh, not yet existing folder under the system's temporary folder, of this call alone:
/// the tests of one binary run at the same time, and two of them may pick the same `name`.
fn scratch(name: &str) -> PathBuf {
    static CALLS: AtomicUsize = AtomicUsize::new(0);
    let call = CALLS.fetch_add(1, Ordering::Relaxed);
    let pid = std::process::id();
    let dir = std::env::temp_dir().join(format!("midl-resume-{pid}-{call}-{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// 1000 steps (20 episodes of 50), a checkpoint every 300 steps: checkpoints fall inside
/// episodes (300, 900) and at an episode's end (600).
fn config(method: &[&str]) -> ExperimentConfig {
    let mut sets: Vec<String> = [
        "steps=1000",
        "checkpoint_every=300",
        "pretrain.batch_size=32",
        "seed=5",
        "threads=1",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    sets.extend(method.iter().map(|s| s.to_string()));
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

fn stop_at(k: usize) -> RunControl {
    RunControl {
        stop_after: Some(k),
        ..RunControl::default()
    }
}

/// Runs `config` whole, then for each `k` stops a run after step `k`, resumes it, and checks
/// the files and the result against the whole run.
fn check_resume(name: &str, config: &ExperimentConfig, ks: &[usize]) {
    let root = scratch(name);
    let whole_dir = root.join("whole");
    let whole = untimed(run_pretrain(config, &whole_dir).unwrap());
    assert!(whole.learned_winds.is_some());
    for &k in ks {
        let dir = root.join(format!("k{k}"));
        let stopped = run_pretrain_with(config, &dir, stop_at(k)).unwrap();
        assert!(stopped.is_none(), "the run stops after step {k}");
        assert!(!dir.join("result.json").exists());
        assert_eq!(
            dir.join("checkpoint").exists(),
            k >= config.checkpoint_every,
            "k = {k}"
        );
        let resumed = resume_pretrain(&dir, RunControl::default())
            .unwrap()
            .expect("the resumed run ends");
        assert_eq!(
            untimed(resumed),
            whole,
            "{name}: result after a stop at {k}"
        );
        for file in ["metrics.csv", "visits.csv", "config.toml"] {
            assert!(
                read(&dir, file) == read(&whole_dir, file),
                "{name}: {file} differs after a stop at step {k}"
            );
        }
    }
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn midl_with_em_resumes_exactly_from_any_step() {
    // Before the first checkpoint, right after one inside an episode, between two inside an
    // episode, right after one at an episode's end, and after the last one.
    check_resume(
        "midl-em",
        &config(&["method=midl", "matching=em"]),
        &[137, 300, 470, 600, 999],
    );
}

#[test]
fn midl_with_reseeding_em_resumes_exactly_from_any_step() {
    // EM's split-and-merge re-seeding keeps no state of its own (it is checked by the members'
    // Adam step count and is deterministic given the batch). A check every 50 updates that
    // accepts any pair re-seeds at each of the run's ten checks.
    let reseeding = config(&[
        "method=midl",
        "matching=em",
        "matching_settings.em.reseed_every=50",
        "matching_settings.em.reseed_min_gain=-1e9",
    ]);
    let plain = config(&[
        "method=midl",
        "matching=em",
        "matching_settings.em.reseed_every=0",
    ]);
    let root = scratch("reseed-effect");
    let with = run_pretrain(&reseeding, &root.join("with")).unwrap();
    let without = run_pretrain(&plain, &root.join("without")).unwrap();
    assert_ne!(
        with.learned_winds, without.learned_winds,
        "the re-seedings changed the run"
    );
    std::fs::remove_dir_all(root).unwrap();
    check_resume("midl-em-reseed", &reseeding, &[137, 470, 999]);
}

#[test]
fn ump_with_shared_matching_resumes_exactly() {
    check_resume(
        "ump-shared",
        &config(&["method=ump", "matching=shared"]),
        &[120, 300, 650],
    );
}

#[test]
fn euclid_with_its_discriminator_resumes_exactly() {
    // EUCLID's reward learns a skill discriminator: the checkpoint must carry it and its Adam.
    check_resume(
        "euclid",
        &config(&["method=euclid", "matching=skill"]),
        &[450, 620],
    );
}

#[test]
fn a_run_resumed_twice_and_a_kill_inside_a_checkpoint_write_change_nothing() {
    let config = config(&["method=midl", "matching=ot"]);
    let root = scratch("twice");
    let whole_dir = root.join("whole");
    let whole = untimed(run_pretrain(&config, &whole_dir).unwrap());
    let dir = root.join("run");
    assert!(run_pretrain_with(&config, &dir, stop_at(420))
        .unwrap()
        .is_none());
    // A kill between the two renames of a checkpoint write leaves the previous checkpoint as
    // `checkpoint.old` and a half-written `checkpoint.tmp`.
    std::fs::rename(dir.join("checkpoint"), dir.join("checkpoint.old")).unwrap();
    std::fs::create_dir(dir.join("checkpoint.tmp")).unwrap();
    std::fs::write(dir.join("checkpoint.tmp/tensors.safetensors"), b"\x10\0\0").unwrap();
    assert!(resume_pretrain(&dir, stop_at(777)).unwrap().is_none());
    assert!(dir.join("checkpoint/state.json").is_file());
    assert!(!dir.join("checkpoint.old").exists() && !dir.join("checkpoint.tmp").exists());
    let resumed = resume_pretrain(&dir, RunControl::default())
        .unwrap()
        .unwrap();
    assert_eq!(untimed(resumed), whole);
    assert!(read(&dir, "metrics.csv") == read(&whole_dir, "metrics.csv"));
    // A finished run is not resumed again.
    let err = resume_pretrain(&dir, RunControl::default()).unwrap_err();
    assert!(matches!(err, Error::Resume { .. }), "{err}");
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn a_truncated_or_foreign_checkpoint_is_one_error_naming_the_file() {
    let config = config(&["method=midl", "matching=em"]);
    let root = scratch("corrupt");
    let dir = root.join("run");
    assert!(run_pretrain_with(&config, &dir, stop_at(310))
        .unwrap()
        .is_none());
    let tensors = dir.join("checkpoint/tensors.safetensors");
    let bytes = std::fs::read(&tensors).unwrap();
    std::fs::write(&tensors, &bytes[..bytes.len() / 2]).unwrap();
    let err = resume_pretrain(&dir, RunControl::default()).unwrap_err();
    let text = format!("{err}");
    assert!(text.contains("tensors.safetensors"), "{text}");

    // A checkpoint of another config (here: another seed in config.toml) is refused.
    std::fs::write(&tensors, &bytes).unwrap();
    let other = ExperimentConfig {
        seed: 6,
        ..config.clone()
    };
    std::fs::write(dir.join("config.toml"), other.to_toml()).unwrap();
    let err = resume_pretrain(&dir, RunControl::default()).unwrap_err();
    let text = format!("{err}");
    assert!(
        text.contains("state.json") && text.contains("another config"),
        "{text}"
    );

    // A truncated state file.
    std::fs::write(dir.join("config.toml"), config.to_toml()).unwrap();
    let state = dir.join("checkpoint/state.json");
    let text = std::fs::read(&state).unwrap();
    std::fs::write(&state, &text[..text.len() - 10]).unwrap();
    let err = format!(
        "{}",
        resume_pretrain(&dir, RunControl::default()).unwrap_err()
    );
    assert!(err.contains("state.json"), "{err}");
    std::fs::remove_dir_all(root).unwrap();
}

/// A control whose stop request is already set.
fn stop_now() -> RunControl {
    RunControl {
        stop: Some(std::sync::Arc::new(std::sync::atomic::AtomicBool::new(
            true,
        ))),
        ..RunControl::default()
    }
}

#[test]
fn a_stop_request_writes_a_checkpoint_and_the_resumed_run_ends_with_the_same_bytes() {
    // Without `checkpoint_every` the stop still writes one, after the step the run is in.
    let mut config = config(&["method=midl", "matching=em"]);
    config.checkpoint_every = 0;
    let root = scratch("stop");
    let whole_dir = root.join("whole");
    let whole = untimed(run_pretrain(&config, &whole_dir).unwrap());
    let dir = root.join("run");
    let err = run_pretrain_with(&config, &dir, stop_now()).unwrap_err();
    assert!(
        matches!(&err, Error::Stopped { step: 1, path } if *path == dir.join("checkpoint")),
        "{err}"
    );
    assert!(dir.join("checkpoint/state.json").is_file());
    let err = resume_pretrain(&dir, stop_now()).unwrap_err();
    assert!(matches!(err, Error::Stopped { step: 2, .. }), "{err}");
    // A request from another thread, at whatever step the run has reached by then (most
    // likely inside an episode); the run may also finish first.
    let flag = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let setter = {
        let flag = std::sync::Arc::clone(&flag);
        std::thread::spawn(move || {
            std::thread::sleep(std::time::Duration::from_millis(30));
            flag.store(true, std::sync::atomic::Ordering::SeqCst);
        })
    };
    let control = RunControl {
        stop: Some(flag),
        ..RunControl::default()
    };
    let resumed = match resume_pretrain(&dir, control) {
        Err(Error::Stopped { .. }) => resume_pretrain(&dir, RunControl::default()),
        other => other,
    };
    setter.join().unwrap();
    let resumed = resumed.unwrap().expect("the resumed run ends");
    assert_eq!(resumed.cpu_note, None, "one kind of CPU");
    assert_eq!(untimed(resumed), whole);
    for file in ["metrics.csv", "visits.csv", "config.toml"] {
        assert!(
            read(&dir, file) == read(&whole_dir, file),
            "{file} differs after two stops"
        );
    }
    // A stop request that comes with the last step lets the run finish.
    config.checkpoint_every = 333;
    let last = root.join("last");
    assert!(run_pretrain_with(&config, &last, stop_at(999))
        .unwrap()
        .is_none());
    let finished = resume_pretrain(&last, stop_now())
        .unwrap()
        .expect("the last step ends the run");
    assert_eq!(untimed(finished), whole);
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn a_resume_on_another_kind_of_cpu_says_so_in_the_result() {
    let config = config(&["method=midl", "matching=em"]);
    let root = scratch("cpu");
    let dir = root.join("run");
    assert!(run_pretrain_with(&config, &dir, stop_at(300))
        .unwrap()
        .is_none());
    // The checkpoint records this CPU; make it another one's.
    let state = dir.join("checkpoint/state.json");
    let mut v: serde_json::Value =
        serde_json::from_slice(&read(&dir, "checkpoint/state.json")).unwrap();
    let here = midl_agents::cpu::CpuKind::current();
    assert_eq!(v["cpus"], serde_json::json!([here]));
    v["cpus"] = serde_json::json!([{ "model": "Other CPU 9000", "kernel": "generic" }]);
    std::fs::write(&state, serde_json::to_vec(&v).unwrap()).unwrap();
    let resumed = resume_pretrain(&dir, RunControl::default())
        .unwrap()
        .unwrap();
    let note = resumed.cpu_note.expect("the move is noted");
    assert!(
        note.contains("Other CPU 9000 (generic products), then"),
        "{note}"
    );
    let json = String::from_utf8(read(&dir, "result.json")).unwrap();
    assert!(
        json.contains("\"cpu_note\": \"this run was resumed on another kind of CPU"),
        "{json}"
    );
    std::fs::remove_dir_all(root).unwrap();
}
