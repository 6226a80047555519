//! Nothing is lost and nothing corrupt loads: run folders are never overwritten by accident,
//! the pretraining folder of a finetuning run is checked, and a checkpoint whose files were
//! truncated, changed or swapped with another run's or step's is refused naming a file.

mod common;

use std::path::Path;

use common::{chain, finished, read, scratch, stop_at, toy};
use midl_agents::{finetune, pretrain, resume, Outcome, RunConfig, RunControl};
use proptest::prelude::*;

/// A short toy run with a checkpoint every 100 steps.
fn short(extra: &[&str]) -> RunConfig {
    let sets: Vec<&str> = [
        "pretrain.steps=400",
        "pretrain.checkpoint_every=100",
        "pretrain.batch_size=16",
        "pretrain.agent_batch_size=16",
        "seed=3",
    ]
    .iter()
    .chain(extra)
    .copied()
    .collect();
    toy(&sets)
}

fn overwrite() -> RunControl {
    RunControl {
        overwrite: true,
        ..RunControl::default()
    }
}

#[test]
fn a_folder_holding_a_run_is_refused_unless_resumed_or_overwritten() {
    let config = short(&[]);
    let root = scratch("refuse-out");
    let dir = root.join("run");
    assert_eq!(
        pretrain(&config, &dir, &stop_at(150)).unwrap(),
        Outcome::Stopped
    );
    let metrics = read(&dir, "metrics.csv");
    // A stopped run: refused, pointing at --resume, and its files untouched.
    let err = chain(&pretrain(&config, &dir, &RunControl::default()).unwrap_err());
    assert!(
        err.contains("did not finish") && err.contains(&format!("--resume {}", dir.display())),
        "{err}"
    );
    assert_eq!(read(&dir, "metrics.csv"), metrics);
    assert!(dir.join("checkpoint/manifest.json").exists());
    finished(resume(&dir, &RunControl::default()).unwrap());

    // A finished run: refused; --overwrite starts afresh and leaves others' files alone.
    std::fs::write(dir.join("midl.log"), b"a scheduler's log\n").unwrap();
    let err = chain(&pretrain(&config, &dir, &RunControl::default()).unwrap_err());
    assert!(
        err.contains("finished run") && err.contains("--overwrite"),
        "{err}"
    );
    let again = short(&["seed=4"]);
    finished(pretrain(&again, &dir, &overwrite()).unwrap());
    assert_eq!(read(&dir, "midl.log"), b"a scheduler's log\n");
    assert!(String::from_utf8(read(&dir, "config.toml"))
        .unwrap()
        .contains("seed = 4"));

    // Finetuning may not write into its own pretraining folder.
    let ft = toy(&["method=midl"]);
    let err = chain(&finetune(&ft, Some(&dir), &dir, &overwrite()).unwrap_err());
    assert!(err.contains("--from"), "{err}");
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn a_changed_file_in_a_checkpoint_is_refused_by_name() {
    let config = short(&[]);
    let root = scratch("tamper");
    let dir = root.join("run");
    assert_eq!(
        pretrain(&config, &dir, &stop_at(250)).unwrap(),
        Outcome::Stopped
    );
    let ckpt = dir.join("checkpoint");
    let tensors = read(&ckpt, "tensors.safetensors");
    let state = read(&ckpt, "state.json");

    // One flipped bit in the last tensor's data.
    let mut flipped = tensors.clone();
    *flipped.last_mut().unwrap() ^= 0x10;
    std::fs::write(ckpt.join("tensors.safetensors"), &flipped).unwrap();
    let err = chain(&resume(&dir, &RunControl::default()).unwrap_err());
    assert!(
        err.contains("tensors.safetensors") && err.contains("checksum"),
        "{err}"
    );
    std::fs::write(ckpt.join("tensors.safetensors"), &tensors).unwrap();

    // An edited counter.
    let text = String::from_utf8(state.clone()).unwrap();
    let edited = text.replacen("\"episodes\":", "\"episodes\":1", 1);
    assert_ne!(edited, text);
    std::fs::write(ckpt.join("state.json"), edited).unwrap();
    let err = chain(&resume(&dir, &RunControl::default()).unwrap_err());
    assert!(err.contains("state.json"), "{err}");
    std::fs::write(ckpt.join("state.json"), &state).unwrap();

    // The tensors of an earlier checkpoint of the same run, with their manifest.
    let early = root.join("early");
    assert_eq!(
        pretrain(&config, &early, &stop_at(150)).unwrap(),
        Outcome::Stopped
    );
    let early_ckpt = early.join("checkpoint");
    for name in ["tensors.safetensors", "manifest.json"] {
        std::fs::copy(early_ckpt.join(name), ckpt.join(name)).unwrap();
    }
    let err = chain(&resume(&dir, &RunControl::default()).unwrap_err());
    assert!(err.contains("state.json"), "{err}");
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn a_changed_pretraining_folder_is_refused_before_finetuning() {
    let root = scratch("from");
    let pre = root.join("pre");
    finished(pretrain(&short(&[]), &pre, &RunControl::default()).unwrap());
    let model = read(&pre, "model.safetensors");
    let mut changed = model.clone();
    let n = changed.len();
    changed[n - 5] ^= 1;
    std::fs::write(pre.join("model.safetensors"), &changed).unwrap();
    let ft = toy(&["method=midl"]);
    let out = root.join("ft");
    let err = chain(&finetune(&ft, Some(&pre), &out, &RunControl::default()).unwrap_err());
    assert!(err.contains("model.safetensors"), "{err}");
    assert!(!out.exists(), "the refused run wrote {}", out.display());
    std::fs::remove_dir_all(root).unwrap();
}

/// What a corruption does to one file of a checkpoint.
#[derive(Debug, Clone)]
enum Damage {
    /// Cut the file to this fraction of its length.
    Truncate(f64),
    /// Flip bit `bit` of the byte at this fraction of the file.
    Flip(f64, u8),
    /// Replace the file by the same file of another run (another seed) or step.
    Swap(usize),
}

fn damage() -> impl Strategy<Value = (usize, Damage)> {
    let file = 0usize..3;
    let what = prop_oneof![
        (0.0f64..1.0).prop_map(Damage::Truncate),
        ((0.0f64..1.0), 0u8..8).prop_map(|(at, bit)| Damage::Flip(at, bit)),
        (0usize..2).prop_map(Damage::Swap),
    ];
    (file, what)
}

const FILES: [&str; 3] = ["tensors.safetensors", "state.json", "manifest.json"];

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.path().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

#[test]
fn no_damaged_checkpoint_loads_and_none_panics() {
    // Three stopped runs: the one damaged, another seed's, and the same run a step earlier.
    let root = scratch("damage");
    let base = root.join("base");
    let config = short(&[]);
    assert_eq!(
        pretrain(&config, &base, &stop_at(250)).unwrap(),
        Outcome::Stopped
    );
    let others = [root.join("other-seed"), root.join("earlier")];
    assert_eq!(
        pretrain(&short(&["seed=9"]), &others[0], &stop_at(250)).unwrap(),
        Outcome::Stopped
    );
    assert_eq!(
        pretrain(&config, &others[1], &stop_at(150)).unwrap(),
        Outcome::Stopped
    );
    let work = root.join("work");
    let mut runner = proptest::test_runner::TestRunner::new(ProptestConfig {
        cases: 1000,
        failure_persistence: None,
        ..ProptestConfig::default()
    });
    runner
        .run(&damage(), |(file, what)| {
            let _ = std::fs::remove_dir_all(&work);
            copy_dir(&base, &work);
            let path = work.join("checkpoint").join(FILES[file]);
            let bytes = std::fs::read(&path).unwrap();
            let new = match what {
                Damage::Truncate(f) => bytes[..((bytes.len() as f64 * f) as usize)].to_vec(),
                Damage::Flip(at, bit) => {
                    let mut b = bytes.clone();
                    let i = ((b.len() as f64 * at) as usize).min(b.len() - 1);
                    b[i] ^= 1 << bit;
                    b
                }
                Damage::Swap(k) => {
                    std::fs::read(others[k].join("checkpoint").join(FILES[file])).unwrap()
                }
            };
            prop_assume!(new != bytes);
            // The manifest is checked by what it says: without its final newline it says the
            // same, and loads.
            prop_assume!(
                FILES[file] != "manifest.json" || new.trim_ascii_end() != bytes.trim_ascii_end()
            );
            std::fs::write(&path, &new).unwrap();
            let outcome = std::panic::catch_unwind(|| resume(&work, &RunControl::default()));
            let result = outcome.map_err(|_| TestCaseError::fail("resume panicked"))?;
            prop_assert!(result.is_err(), "a damaged {} loaded", FILES[file]);
            let text = chain(&result.unwrap_err());
            // A file of the checkpoint by its path (a flipped bit in the manifest may name
            // one that does not exist).
            let inside = format!("{}/", work.join("checkpoint").display());
            prop_assert!(text.contains(&inside), "the error names no file: {text}");
            Ok(())
        })
        .unwrap();
    std::fs::remove_dir_all(root).unwrap();
}
