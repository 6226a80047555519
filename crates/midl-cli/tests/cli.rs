//! The `midl` binary end to end: bad configs are refused with the key named and nothing
//! written; a good one writes every output file; a run killed with SIGKILL and resumed ends
//! with the bytes of one never interrupted.

use std::path::PathBuf;
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};

fn midl() -> Command {
    Command::new(env!("CARGO_BIN_EXE_midl"))
}

/// A fresh, not yet existing folder under the system's temporary folder, of this call alone:
/// the tests of one binary run at the same time, and two of them may pick the same `name`.
fn scratch(name: &str) -> PathBuf {
    static CALLS: AtomicUsize = AtomicUsize::new(0);
    let call = CALLS.fetch_add(1, Ordering::Relaxed);
    let pid = std::process::id();
    let dir = std::env::temp_dir().join(format!("midl-cli-test-{pid}-{call}-{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn toy_config() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/toy.toml")
}

/// Runs `midl pretrain` with the overrides; returns (success, stderr).
fn pretrain(config: &std::path::Path, sets: &[&str], out: &std::path::Path) -> (bool, String) {
    let mut cmd = midl();
    cmd.arg("pretrain").arg(config);
    for s in sets {
        cmd.arg("--set").arg(s);
    }
    let output = cmd
        .arg("--out")
        .arg(out)
        .output()
        .expect("the midl binary runs");
    (
        output.status.success(),
        String::from_utf8_lossy(&output.stderr).into_owned(),
    )
}

#[test]
fn bad_configs_are_refused_naming_the_key_and_write_nothing() {
    let cases: &[(&[&str], &str)] = &[
        (
            &["pretrain.step=5"],
            "unknown config key `pretrain.step`; the closest valid key is `pretrain.steps`",
        ),
        (&["env.action_bnd=0.5"], "`env.action_bnd`"),
        (
            &["env.winds=[[0.2,0.2],[-0.2,0.2],[-0.2,-0.2]]"],
            "`env.winds`",
        ),
        (&["env.action_bound=-0.5"], "`env.action_bound`"),
        (&["method=ppo"], "`method`"),
        (&["agent.lr=nan"], "`agent.lr`"),
        // Refused when the reward is built, still before anything is written.
        (
            &["method=euclid", "reward_settings.euclid.lr=-1"],
            "`reward_settings.euclid.lr`",
        ),
    ];
    for (sets, expected) in cases {
        let out = scratch("bad");
        let (ok, stderr) = pretrain(&toy_config(), sets, &out);
        assert!(!ok, "{sets:?} was accepted");
        assert!(
            stderr.contains(expected),
            "{sets:?}: stderr `{stderr}` lacks `{expected}`"
        );
        assert_eq!(
            stderr.trim().lines().count(),
            1,
            "the error is one line: {stderr}"
        );
        assert!(!out.exists(), "{sets:?}: {} was created", out.display());
    }
}

#[test]
fn an_unreadable_config_is_one_sentence() {
    let out = scratch("missing");
    let (ok, stderr) = pretrain(&PathBuf::from("no/such/config.toml"), &[], &out);
    assert!(!ok);
    assert!(
        stderr.starts_with("error: reading no/such/config.toml"),
        "{stderr}"
    );
    assert!(!out.exists());
}

#[test]
fn a_short_run_writes_every_output() {
    let out = scratch("good");
    let (ok, stderr) = pretrain(
        &toy_config(),
        &["pretrain.steps=300", "pretrain.batch_size=32", "seed=3"],
        &out,
    );
    assert!(ok, "{stderr}");
    for name in [
        "config.toml",
        "metrics.csv",
        "visits.csv",
        "model.safetensors",
        "result.json",
    ] {
        assert!(out.join(name).is_file(), "{name} is missing");
    }
    let metrics = std::fs::read_to_string(out.join("metrics.csv")).unwrap();
    assert!(
        metrics.starts_with("step,episode,skill,episode_return,"),
        "{metrics}"
    );
    assert_eq!(
        metrics.lines().count(),
        1 + 6,
        "a header and one row per 50-step episode"
    );
    let resolved = std::fs::read_to_string(out.join("config.toml")).unwrap();
    assert!(resolved.contains("seed = 3"), "{resolved}");
    let result = std::fs::read_to_string(out.join("result.json")).unwrap();
    assert!(result.contains("\"method\": \"midl\""), "{result}");
    std::fs::remove_dir_all(out).unwrap();
}

#[test]
fn a_run_folder_is_never_overwritten_by_accident() {
    let out = scratch("protect");
    let sets = ["pretrain.steps=100", "pretrain.batch_size=16", "seed=3"];
    let (ok, stderr) = pretrain(&toy_config(), &sets, &out);
    assert!(ok, "{stderr}");
    let result = std::fs::read(out.join("result.json")).unwrap();
    let (ok, stderr) = pretrain(&toy_config(), &sets, &out);
    assert!(!ok && stderr.contains("holds a finished run"), "{stderr}");
    assert_eq!(std::fs::read(out.join("result.json")).unwrap(), result);
    // Its own config.toml as the input: refused even with --overwrite.
    let own = out.join("config.toml");
    let status = midl()
        .args(["pretrain"])
        .arg(&own)
        .arg("--out")
        .arg(&out)
        .arg("--overwrite")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&status.stderr);
    assert!(
        !status.status.success() && stderr.contains("config.toml of the output folder"),
        "{stderr}"
    );
    let status = midl()
        .arg("pretrain")
        .arg(toy_config())
        .args([
            "--set",
            "pretrain.steps=100",
            "--set",
            "seed=4",
            "--overwrite",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let resolved = std::fs::read_to_string(&own).unwrap();
    assert!(resolved.contains("seed = 4"), "{resolved}");
    std::fs::remove_dir_all(out).unwrap();
}

#[test]
fn a_value_no_longer_finite_fails_the_run_naming_the_step_and_the_likely_keys() {
    let root = scratch("failed");
    let out = root.join("run");
    // A σ this small makes the members' log-likelihoods (Eq. 8's terms) overflow.
    let sets = ["pretrain.steps=400", "ensemble.sigma=1e-30"];
    let (ok, stderr) = pretrain(&toy_config(), &sets, &out);
    assert!(!ok, "the run succeeded");
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
    for part in [
        "the run failed",
        "result.json",
        "at step 49",
        "`ensemble.sigma`",
        "not finite",
    ] {
        assert!(stderr.contains(part), "no `{part}` in: {stderr}");
    }
    let text = std::fs::read_to_string(out.join("result.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["status"], "failed", "{text}");
    assert_eq!(v["step"], 49, "{text}");
    assert!(v["error"].as_str().unwrap().contains("NaN"), "{text}");
    let keys: Vec<&str> = v["likely_keys"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| k.as_str().unwrap())
        .collect();
    assert_eq!(keys, ["reward_settings.midl", "ensemble.sigma"], "{text}");
    // It failed before its first checkpoint, and says so.
    assert!(v["checkpoint_step"].is_null(), "{text}");
    assert!(!out.join(".result.json.tmp").exists());

    // Neither a resume nor a finetuning run takes it, nor a new run onto it without
    // --overwrite; each says why in one line.
    let refusals = [
        (
            midl()
                .arg("pretrain")
                .arg("--resume")
                .arg(&out)
                .output()
                .unwrap(),
            "failed at step 49",
        ),
        (
            midl()
                .arg("finetune")
                .arg(toy_config())
                .arg("--from")
                .arg(&out)
                .arg("--out")
                .arg(root.join("finetuned"))
                .output()
                .unwrap(),
            "the pretraining run failed at step 49",
        ),
        (
            midl()
                .arg("pretrain")
                .arg(toy_config())
                .arg("--out")
                .arg(&out)
                .output()
                .unwrap(),
            "holds a run that failed",
        ),
    ];
    for (output, want) in refusals {
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{stderr}");
        assert!(stderr.contains(want), "no `{want}` in: {stderr}");
        assert_eq!(stderr.lines().count(), 1, "{stderr}");
    }
    assert_eq!(
        std::fs::read_to_string(out.join("result.json")).unwrap(),
        text
    );
    // --overwrite starts it over, here with a σ that works.
    let output = midl()
        .arg("pretrain")
        .arg(toy_config())
        .args(["--set", "pretrain.steps=400", "--overwrite", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let text = std::fs::read_to_string(out.join("result.json")).unwrap();
    assert!(text.contains("\"status\": \"finished\""), "{text}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_second_process_on_a_running_folder_is_refused() {
    let out = scratch("lock");
    let mut first = midl()
        .arg("pretrain")
        .arg(toy_config())
        .args(["--set", "pretrain.steps=200000", "--out"])
        .arg(&out)
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Until the first has claimed the folder (its config.toml is written under the lock).
    let start = std::time::Instant::now();
    while !out.join("config.toml").exists() {
        assert!(
            start.elapsed().as_secs() < 60,
            "the first run never started"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let second = midl()
        .arg("pretrain")
        .arg("--resume")
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&second.stderr);
    first.kill().unwrap();
    first.wait().unwrap();
    assert!(
        !second.status.success() && stderr.contains("another process is writing into it"),
        "{stderr}"
    );
    std::fs::remove_dir_all(out).unwrap();
}

/// A random number of milliseconds in `lo..hi`, from the standard library's random hasher keys.
fn random_ms(lo: u64, hi: u64) -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u64(lo);
    lo + h.finish() % (hi - lo)
}

/// Spawns `cmd` and sends it SIGKILL after `ms` milliseconds; returns whether it was still
/// running then (and so was killed).
fn kill_after(mut cmd: Command, ms: u64) -> bool {
    let mut child = cmd
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("the midl binary runs");
    std::thread::sleep(std::time::Duration::from_millis(ms));
    let running = child.try_wait().unwrap().is_none();
    if running {
        child.kill().unwrap(); // SIGKILL on Unix
    }
    let status = child.wait().unwrap();
    assert!(running || status.success(), "midl failed: {status}");
    running
}

/// Runs `make()` into the fresh folder `out` and kills it after `delay` ms; when the run was
/// already over (it exited, or wrote `result.json`, its last file, before the kill), removes
/// `out` and tries again with half the delay. Returns the delay that killed it.
fn kill_while_running(out: &std::path::Path, mut delay: u64, make: impl Fn() -> Command) -> u64 {
    loop {
        let _ = std::fs::remove_dir_all(out);
        if kill_after(make(), delay) && !out.join("result.json").exists() {
            return delay;
        }
        assert!(delay > 0, "the run ends before any kill");
        delay /= 2;
    }
}

#[test]
fn a_run_killed_at_a_random_moment_resumes_to_the_same_bytes() {
    let root = scratch("kill");
    let sets = [
        "pretrain.steps=4000",
        "pretrain.checkpoint_every=250",
        "pretrain.batch_size=32",
        "seed=7",
        "threads=1",
    ];
    let whole = root.join("whole");
    let (ok, stderr) = pretrain(&toy_config(), &sets, &whole);
    assert!(ok, "{stderr}");

    // Kill the run with SIGKILL after a random delay; when the run was already over, try
    // again with half the delay.
    let killed = root.join("killed");
    let delay = kill_while_running(&killed, random_ms(100, 900), || {
        let mut cmd = midl();
        cmd.arg("pretrain").arg(toy_config());
        for s in sets {
            cmd.arg("--set").arg(s);
        }
        cmd.arg("--out").arg(&killed);
        cmd
    });
    assert!(
        !killed.join("result.json").exists(),
        "killed after {delay} ms"
    );
    // Kill the resumed run too, at another random moment (it may also finish first).
    let second = random_ms(50, 500);
    let mut resume = midl();
    resume.arg("pretrain").arg("--resume").arg(&killed);
    let killed_twice = kill_after(resume, second);
    let delays = format!("killed after {delay} ms, then after {second} ms ({killed_twice})");

    // A kill after `result.json`, the last file, leaves a finished run.
    if killed_twice && !killed.join("result.json").exists() {
        let output = midl()
            .arg("pretrain")
            .arg("--resume")
            .arg(&killed)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(output.status.success(), "{delays}: {stderr}");
    }
    for name in ["metrics.csv", "visits.csv", "config.toml"] {
        let (a, b) = (
            std::fs::read(whole.join(name)).unwrap(),
            std::fs::read(killed.join(name)).unwrap(),
        );
        assert!(a == b, "{name} differs: {delays}");
    }
    // The learned winds, as result.json writes them (the timings after them differ).
    let winds = |dir: &std::path::Path| {
        let text = std::fs::read_to_string(dir.join("result.json")).unwrap();
        let start = text
            .find("\"learned_winds\"")
            .expect("result.json has learned_winds");
        let end = text
            .find("\"member_of_wind\"")
            .expect("result.json has member_of_wind");
        text[start..end].to_owned()
    };
    assert_eq!(winds(&whole), winds(&killed), "{delays}");
    assert!(winds(&whole).contains('['), "{}", winds(&whole));

    // A finished run is refused in one line.
    let output = midl()
        .arg("pretrain")
        .arg("--resume")
        .arg(&killed)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(stderr.contains("the run finished"), "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn a_killed_finetuning_run_resumes_to_the_same_bytes() {
    // The TD-MPC backbone: pretrain UMP briefly, then finetune with checkpoints; kill the
    // finetuning run at a random moment, resume it, and compare with an uninterrupted run.
    let root = scratch("latent-kill");
    let config = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/native.toml");
    let tiny = [
        "env.episode_length=200",
        "env.action_repeat=4",
        "told.latent_dim=8",
        "told.enc_dim=16",
        "told.mlp_dim=16",
        "ensemble.gate.hidden=[8]",
        "pretrain.batch_size=16",
        "pretrain.seed_steps=200",
        "pretrain.replay_capacity=4000",
        "finetune.batch_size=16",
        "finetune.seed_steps=200",
        "finetune.replay_capacity=4000",
        "finetune.eval_episodes=1",
        "planner.num_samples=32",
        "planner.num_elites=8",
        "planner.iterations=2",
        "threads=1",
    ];
    let pre = root.join("pre");
    let mut sets: Vec<&str> = tiny.to_vec();
    sets.extend(["method=ump", "pretrain.steps=400"]);
    let (ok, stderr) = pretrain(&config, &sets, &pre);
    assert!(ok, "{stderr}");

    let finetune = |out: &std::path::Path| {
        let mut cmd = midl();
        cmd.arg("finetune").arg(&config);
        for s in tiny.iter().chain(&[
            "finetune.steps=4000",
            "finetune.checkpoint_every=400",
            "env.task=swingup",
            "seed=3",
        ]) {
            cmd.arg("--set").arg(s);
        }
        cmd.arg("--from").arg(&pre).arg("--out").arg(out);
        cmd
    };
    let whole = root.join("whole");
    let output = finetune(&whole).output().unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let killed = root.join("killed");
    let delay = kill_while_running(&killed, random_ms(100, 1500), || finetune(&killed));
    let output = midl()
        .arg("finetune")
        .arg("--resume")
        .arg(&killed)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "killed after {delay} ms: {stderr}");
    for name in ["metrics.csv", "model.safetensors", "config.toml"] {
        let (a, b) = (
            std::fs::read(whole.join(name)).unwrap(),
            std::fs::read(killed.join(name)).unwrap(),
        );
        assert!(a == b, "{name} differs after a kill at {delay} ms");
    }
    // The evaluation returns, as result.json writes them (the timings after them differ).
    let returns = |dir: &std::path::Path| {
        let text = std::fs::read_to_string(dir.join("result.json")).unwrap();
        let start = text
            .find("\"eval_returns\"")
            .expect("result.json has eval_returns");
        let end = start + text[start..].find(']').expect("a list");
        text[start..end].to_owned()
    };
    assert_eq!(returns(&whole), returns(&killed));
    let output = midl()
        .arg("finetune")
        .arg("--resume")
        .arg(&killed)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        !output.status.success() && stderr.contains("the run finished"),
        "{stderr}"
    );
    std::fs::remove_dir_all(root).unwrap();
}

/// Starts `midl pretrain` of the toy with `sets` into `out`, waits until its metrics.csv holds
/// an episode's row, sends it `signal` (`TERM`, `INT`) and returns its exit status and stderr.
#[cfg(unix)]
fn signal_while_running(sets: &[&str], out: &std::path::Path, signal: &str) -> (i32, String) {
    let mut cmd = midl();
    cmd.arg("pretrain").arg(toy_config());
    for s in sets {
        cmd.arg("--set").arg(s);
    }
    let child = cmd
        .arg("--out")
        .arg(out)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("the midl binary runs");
    let rows = || std::fs::read_to_string(out.join("metrics.csv")).map_or(0, |t| t.lines().count());
    let started = std::time::Instant::now();
    while rows() < 3 {
        assert!(started.elapsed().as_secs() < 60, "no episode ended in 60 s");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let sent = Command::new("kill")
        .arg(format!("-{signal}"))
        .arg(child.id().to_string())
        .status()
        .unwrap();
    assert!(sent.success());
    let output = child.wait_with_output().unwrap();
    (
        output.status.code().expect("midl exits by itself"),
        String::from_utf8_lossy(&output.stderr).into_owned(),
    )
}

#[cfg(unix)]
#[test]
fn sigterm_and_sigint_stop_with_a_checkpoint_and_the_resumed_run_has_the_same_bytes() {
    let root = scratch("signal");
    // Long enough to be running when the signal comes; no checkpoints but the stop's.
    let sets = [
        "pretrain.steps=40000",
        "pretrain.batch_size=32",
        "seed=3",
        "threads=1",
    ];
    let whole = root.join("whole");
    let (ok, stderr) = pretrain(&toy_config(), &sets, &whole);
    assert!(ok, "{stderr}");
    let run = root.join("run");
    let (code, stderr) = signal_while_running(&sets, &run, "TERM");
    assert_eq!(code, 143, "{stderr}");
    assert!(stderr.contains("stopped by SIGTERM at step"), "{stderr}");
    assert!(stderr.contains("--resume"), "{stderr}");
    assert!(run.join("checkpoint/state.json").is_file());
    assert!(!run.join("result.json").exists());
    let output = midl()
        .arg("pretrain")
        .arg("--resume")
        .arg(&run)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    for name in ["metrics.csv", "visits.csv", "config.toml"] {
        assert!(
            std::fs::read(whole.join(name)).unwrap() == std::fs::read(run.join(name)).unwrap(),
            "{name} differs after SIGTERM and a resume"
        );
    }
    let int = root.join("int");
    let (code, stderr) = signal_while_running(&sets, &int, "INT");
    assert_eq!(code, 130, "{stderr}");
    assert!(stderr.contains("stopped by SIGINT"), "{stderr}");
    assert!(int.join("checkpoint/state.json").is_file());
    std::fs::remove_dir_all(root).unwrap();
}
