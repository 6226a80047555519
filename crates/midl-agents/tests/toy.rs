//! The quadrant-wind toy through the one pipeline (the point_mass_wind row with the state-space
//! backbone): determinism, exact resume for every matching variant and method, and corrupt
//! checkpoints refused by name.

mod common;

use common::{check_resume, finished, read, reseal, scratch, stop_at, toy, untimed};
use midl_agents::{pretrain, resume, Error, Outcome, RunConfig, RunControl};

/// 1000 steps (20 episodes of 50), a checkpoint at the end of the first episode past every 300
/// steps, batches of 32.
fn short(extra: &[&str]) -> RunConfig {
    let sets: Vec<&str> = [
        "pretrain.steps=1000",
        "pretrain.checkpoint_every=300",
        "pretrain.batch_size=32",
        "pretrain.agent_batch_size=32",
        "seed=5",
    ]
    .iter()
    .chain(extra)
    .copied()
    .collect();
    toy(&sets)
}

#[test]
fn two_runs_of_one_config_write_identical_files_and_another_seed_differs() {
    let config = toy(&["pretrain.steps=800", "pretrain.batch_size=32", "seed=11"]);
    let root = scratch("determinism");
    let (a, b) = (root.join("a"), root.join("b"));
    let ra = finished(pretrain(&config, &a, &RunControl::default()).unwrap());
    let rb = finished(pretrain(&config, &b, &RunControl::default()).unwrap());
    for name in [
        "metrics.csv",
        "visits.csv",
        "config.toml",
        "model.safetensors",
    ] {
        assert!(
            read(&a, name) == read(&b, name),
            "{name} differs between the runs"
        );
    }
    assert_eq!(untimed(ra.clone()), untimed(rb));
    let other = RunConfig { seed: 12, ..config };
    let rc = finished(pretrain(&other, &root.join("c"), &RunControl::default()).unwrap());
    assert_ne!(
        ra.evaluation["learned_winds"],
        rc.evaluation["learned_winds"]
    );
    std::fs::remove_dir_all(root).unwrap();
}

fn check(name: &str, config: &RunConfig, ks: &[usize]) {
    let run = |dir: &std::path::Path, c: &RunControl| pretrain(config, dir, c).unwrap();
    check_resume(
        name,
        &run,
        ks,
        &[
            "metrics.csv",
            "visits.csv",
            "config.toml",
            "model.safetensors",
        ],
    );
}

#[test]
fn midl_with_em_resumes_exactly_from_any_episode() {
    // Before the first checkpoint, at one, between two, and after the last one.
    check(
        "midl-em",
        &short(&["method=midl", "matching=em"]),
        &[150, 300, 450, 950],
    );
}

#[test]
fn midl_with_reseeding_em_resumes_exactly() {
    // EM's split-and-merge re-seeding keeps no state of its own (it is checked by the members'
    // Adam step count and is deterministic given the batch). A check every 50 updates that
    // accepts any pair re-seeds at each of the run's ten checks.
    let reseeding = short(&[
        "method=midl",
        "matching=em",
        "matching_settings.em.reseed_every=50",
        "matching_settings.em.reseed_min_gain=-1e9",
    ]);
    let plain = short(&[
        "method=midl",
        "matching=em",
        "matching_settings.em.reseed_every=0",
    ]);
    let root = scratch("reseed-effect");
    let with = finished(pretrain(&reseeding, &root.join("with"), &RunControl::default()).unwrap());
    let without =
        finished(pretrain(&plain, &root.join("without"), &RunControl::default()).unwrap());
    assert_ne!(
        with.evaluation["learned_winds"], without.evaluation["learned_winds"],
        "the re-seedings changed the run"
    );
    std::fs::remove_dir_all(root).unwrap();
    check("midl-em-reseed", &reseeding, &[150, 700]);
}

#[test]
fn ump_its_mixture_variant_and_midl_with_ot_resume_exactly() {
    // UMP's reward learns its own ensemble: the checkpoint must carry it and its Adam.
    check("ump", &short(&["method=ump"]), &[350]);
    check(
        "ump-moe",
        &short(&["method=ump-moe", "matching=shared"]),
        &[350],
    );
    check("midl-ot", &short(&["method=midl", "matching=ot"]), &[650]);
}

#[test]
fn euclid_resumes_exactly_across_its_new_policy_heads() {
    // Heads join at 0, 250, 500 and 750 of the 1000 steps; stops before and after them.
    check(
        "euclid",
        &short(&["method=euclid", "matching=skill"]),
        &[200, 450],
    );
    check(
        "euclid-printed",
        &short(&[
            "method=euclid",
            "matching=skill",
            "reward_settings.euclid.sign=\"printed\"",
        ]),
        &[600],
    );
}

#[test]
fn umps_winds_are_its_ensembles_and_its_backbone_is_one_dense_model() {
    let config = toy(&["method=ump", "pretrain.steps=300"]);
    let root = scratch("ump-winds");
    let r = finished(pretrain(&config, &root.join("pre"), &RunControl::default()).unwrap());
    // Four winds, from the Disagreement ensemble; the backbone holds one member.
    assert_eq!(r.evaluation["learned_winds"].as_array().unwrap().len(), 4);
    assert!(r.evaluation["gate_accuracy"].is_null());
    let model = read(&root.join("pre"), "model.safetensors");
    let text = String::from_utf8_lossy(&model);
    assert!(text.contains("members.0.") && !text.contains("members.1."));
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn a_run_resumed_twice_and_a_kill_inside_a_checkpoint_write_change_nothing() {
    let config = short(&["method=midl", "matching=em"]);
    let root = scratch("twice");
    let whole_dir = root.join("whole");
    let whole = untimed(finished(
        pretrain(&config, &whole_dir, &RunControl::default()).unwrap(),
    ));
    let dir = root.join("run");
    assert_eq!(
        pretrain(&config, &dir, &stop_at(420)).unwrap(),
        Outcome::Stopped
    );
    // A kill between the two renames of a checkpoint write leaves the previous checkpoint as
    // `checkpoint.old` and a half-written `checkpoint.tmp`.
    std::fs::rename(dir.join("checkpoint"), dir.join("checkpoint.old")).unwrap();
    std::fs::create_dir(dir.join("checkpoint.tmp")).unwrap();
    std::fs::write(dir.join("checkpoint.tmp/tensors.safetensors"), b"\x10\0\0").unwrap();
    assert_eq!(resume(&dir, &stop_at(770)).unwrap(), Outcome::Stopped);
    assert!(dir.join("checkpoint/state.json").is_file());
    assert!(!dir.join("checkpoint.old").exists() && !dir.join("checkpoint.tmp").exists());
    let resumed = untimed(finished(resume(&dir, &RunControl::default()).unwrap()));
    assert_eq!(resumed, whole);
    assert!(read(&dir, "metrics.csv") == read(&whole_dir, "metrics.csv"));
    // A finished run is not resumed again.
    let err = resume(&dir, &RunControl::default()).unwrap_err();
    assert!(matches!(err, Error::Resume { .. }), "{err}");
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn a_truncated_or_foreign_checkpoint_is_one_error_naming_the_file() {
    let config = short(&["method=midl", "matching=em"]);
    let root = scratch("corrupt");
    let dir = root.join("run");
    assert_eq!(
        pretrain(&config, &dir, &stop_at(310)).unwrap(),
        Outcome::Stopped
    );
    let tensors = dir.join("checkpoint/tensors.safetensors");
    let bytes = std::fs::read(&tensors).unwrap();
    std::fs::write(&tensors, &bytes[..bytes.len() / 2]).unwrap();
    let text = resume(&dir, &RunControl::default())
        .unwrap_err()
        .to_string();
    assert!(text.contains("tensors.safetensors"), "{text}");

    // A checkpoint of another config (here: another seed in config.toml) is refused.
    std::fs::write(&tensors, &bytes).unwrap();
    let other = RunConfig {
        seed: 6,
        ..config.clone()
    };
    std::fs::write(dir.join("config.toml"), other.to_toml()).unwrap();
    let text = resume(&dir, &RunControl::default())
        .unwrap_err()
        .to_string();
    assert!(
        text.contains("manifest.json") && text.contains("belongs to run"),
        "{text}"
    );

    // A truncated state file.
    std::fs::write(dir.join("config.toml"), config.to_toml()).unwrap();
    let state = dir.join("checkpoint/state.json");
    let text = std::fs::read(&state).unwrap();
    std::fs::write(&state, &text[..text.len() - 10]).unwrap();
    let err = resume(&dir, &RunControl::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("state.json"), "{err}");
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn the_toy_does_not_finetune_and_its_result_holds_the_wind_evaluation() {
    let config = toy(&["pretrain.steps=300"]);
    let root = scratch("toy-result");
    let r = finished(pretrain(&config, &root.join("pre"), &RunControl::default()).unwrap());
    assert_eq!(
        (r.backbone.as_str(), r.domain.as_str()),
        ("state", "point_mass_wind")
    );
    for key in [
        "true_winds",
        "learned_winds",
        "winds_recovered",
        "gate_accuracy",
    ] {
        assert!(r.evaluation.contains_key(key), "{key} missing");
    }
    let header = String::from_utf8(read(&root.join("pre"), "metrics.csv")).unwrap();
    assert!(header
        .lines()
        .next()
        .unwrap()
        .ends_with("gate_accuracy,wind_error,winds_recovered"));
    let err = midl_agents::finetune(
        &toy(&["env.task=reach_origin"]),
        Some(&root.join("pre")),
        &root.join("ft"),
        &RunControl::default(),
    )
    .unwrap_err();
    let text = err.to_string();
    assert!(text.contains("`state`") && text.contains("told"), "{text}");
    assert!(!root.join("ft").exists());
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
    // Without `checkpoint_every` the stop still writes one, at the end of the episode the run
    // is in.
    let mut config = short(&["method=midl", "matching=em"]);
    config.pretrain.checkpoint_every = 0;
    let root = scratch("stop");
    let whole_dir = root.join("whole");
    let whole = untimed(finished(
        pretrain(&config, &whole_dir, &RunControl::default()).unwrap(),
    ));
    let dir = root.join("run");
    let err = pretrain(&config, &dir, &stop_now()).unwrap_err();
    assert!(
        matches!(&err, Error::Stopped { step: 50, path } if *path == dir.join("checkpoint")),
        "{err}"
    );
    assert!(dir.join("checkpoint/state.json").is_file());
    let err = resume(&dir, &stop_now()).unwrap_err();
    assert!(matches!(err, Error::Stopped { step: 100, .. }), "{err}");
    // A request from another thread, at whatever step the run has reached by then; the run may
    // also finish first.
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
    let resumed = match resume(&dir, &control) {
        Err(Error::Stopped { .. }) => resume(&dir, &RunControl::default()),
        other => other,
    };
    setter.join().unwrap();
    let resumed = finished(resumed.unwrap());
    assert_eq!(resumed.cpu_note, None, "one kind of CPU");
    assert_eq!(untimed(resumed), whole);
    for file in [
        "metrics.csv",
        "visits.csv",
        "config.toml",
        "model.safetensors",
    ] {
        assert!(
            read(&dir, file) == read(&whole_dir, file),
            "{file} differs after two stops"
        );
    }
    // A stop request that comes with the last episode lets the run finish: the folder's
    // checkpoint is at step 950, and the resumed run's first episode is its last.
    config.pretrain.checkpoint_every = 50;
    let last = root.join("last");
    assert_eq!(
        pretrain(&config, &last, &stop_at(950)).unwrap(),
        Outcome::Stopped
    );
    let done = finished(resume(&last, &stop_now()).unwrap());
    assert_eq!(
        untimed(done),
        untimed(finished(
            pretrain(&config, &root.join("w2"), &RunControl::default()).unwrap()
        ))
    );
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn a_resume_on_another_kind_of_cpu_says_so_in_the_result() {
    let config = short(&["method=midl", "matching=em"]);
    let root = scratch("cpu");
    let dir = root.join("run");
    assert_eq!(
        pretrain(&config, &dir, &stop_at(300)).unwrap(),
        Outcome::Stopped
    );
    // The checkpoint records this CPU; make it another one's.
    let state = dir.join("checkpoint/state.json");
    let mut v: serde_json::Value =
        serde_json::from_slice(&read(&dir, "checkpoint/state.json")).unwrap();
    let here = midl_agents::cpu::CpuKind::current();
    assert_eq!(v["cpus"], serde_json::json!([here]));
    v["cpus"] = serde_json::json!([{ "model": "Other CPU 9000", "kernel": "generic" }]);
    std::fs::write(&state, serde_json::to_vec(&v).unwrap()).unwrap();
    reseal(&dir.join("checkpoint"));
    let resumed = finished(resume(&dir, &RunControl::default()).unwrap());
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
