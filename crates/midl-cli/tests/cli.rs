//! The `midl` binary end to end: bad configs are refused with the key named and nothing
//! written; a good one writes every output file; a run killed with SIGKILL, or failed on a full
//! disk or a read-only folder, and resumed ends with the bytes of one never interrupted.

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

/// The settings of the full-disk and read-only runs: long enough to be running when the folder
/// is taken away, with a checkpoint every 250 steps.
#[cfg(unix)]
const CHECKPOINTED: [&str; 5] = [
    "pretrain.steps=3000",
    "pretrain.checkpoint_every=250",
    "pretrain.batch_size=32",
    "seed=7",
    "threads=1",
];

/// `midl pretrain` of the toy with `sets` into `out`.
#[cfg(unix)]
fn pretrain_command(sets: &[&str], out: &std::path::Path) -> Command {
    let mut cmd = midl();
    cmd.arg("pretrain").arg(toy_config());
    for s in sets {
        cmd.arg("--set").arg(s);
    }
    cmd.arg("--out").arg(out);
    cmd
}

/// `midl pretrain --resume dir`.
#[cfg(unix)]
fn resume_command(dir: &std::path::Path) -> Command {
    let mut cmd = midl();
    cmd.arg("pretrain").arg("--resume").arg(dir);
    cmd
}

/// Runs `cmd` to its end; returns (success, stderr).
fn finish(mut cmd: Command) -> (bool, String) {
    let output = cmd.output().expect("the midl binary runs");
    (
        output.status.success(),
        String::from_utf8_lossy(&output.stderr).into_owned(),
    )
}

/// Limits every file `cmd` writes to `bytes` bytes (`RLIMIT_FSIZE`), with `SIGXFSZ` ignored so
/// that a write past the limit fails (`EFBIG`) as a write to a full disk does (`ENOSPC`): a full
/// disk that needs no privileges, no particular file system, and binds root too.
#[cfg(unix)]
fn on_full_disk(cmd: &mut Command, bytes: u64) {
    use std::os::unix::process::CommandExt;
    let limit = libc::rlimit {
        rlim_cur: bytes as libc::rlim_t,
        rlim_max: bytes as libc::rlim_t,
    };
    // SAFETY: between fork and exec the closure calls only async-signal-safe functions
    // (signal, setrlimit) and allocates nothing.
    unsafe {
        cmd.pre_exec(move || {
            if libc::signal(libc::SIGXFSZ, libc::SIG_IGN) == libc::SIG_ERR
                || libc::setrlimit(libc::RLIMIT_FSIZE, &limit) != 0
            {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
}

/// The files of a run folder that `midl` writes whole (by a temporary name, then a rename), with
/// the temporary files and folders, relative to `dir`.
#[cfg(unix)]
fn listing(dir: &std::path::Path) -> Vec<String> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let entry = entry.unwrap();
        let name = entry.file_name().into_string().unwrap();
        if entry.path().is_dir() {
            out.push(format!("{name}/"));
            for inner in std::fs::read_dir(entry.path()).unwrap() {
                out.push(format!(
                    "{name}/{}",
                    inner.unwrap().file_name().into_string().unwrap()
                ));
            }
        } else {
            out.push(name);
        }
    }
    out.sort();
    out
}

/// What a run that failed on its folder must leave: a one-line error naming a file in `dir`,
/// every file under its final name complete (`metrics.csv`, appended as the run goes, a prefix of
/// the uninterrupted run's) and no temporary file.
#[cfg(unix)]
fn check_failed_run(dir: &std::path::Path, whole: &std::path::Path, stderr: &str, cause: &str) {
    assert_eq!(stderr.trim().lines().count(), 1, "not one line: {stderr}");
    assert!(stderr.contains(cause), "not a {cause} error: {stderr}");
    assert!(
        stderr.contains(&format!("{}/", dir.display())),
        "the error names no file in the run folder: {stderr}"
    );
    assert!(
        !dir.join("result.json").exists(),
        "a failed run wrote result.json"
    );
    for name in listing(dir) {
        assert!(
            !name.contains(".tmp"),
            "{name} is left behind in {}: {stderr}",
            dir.display()
        );
        if name.ends_with('/') {
            continue;
        }
        let (ours, reference) = (
            std::fs::read(dir.join(&name)).unwrap(),
            std::fs::read(whole.join(&name)).unwrap_or_default(),
        );
        match name.as_str() {
            ".lock" => {}
            "metrics.csv" => assert!(
                reference.starts_with(&ours),
                "metrics.csv is not a prefix of the uninterrupted run's"
            ),
            // A checkpoint of an earlier step than the uninterrupted run's last: whole, by its
            // manifest (checked when it is resumed), not equal.
            n if n.starts_with("checkpoint/") => {}
            _ => assert!(
                ours == reference,
                "{name} differs from the uninterrupted run's"
            ),
        }
    }
}

/// The files two runs of one config share byte for byte (`result.json` holds timings).
#[cfg(unix)]
fn assert_same_run(a: &std::path::Path, b: &std::path::Path, after: &str) {
    for name in [
        "metrics.csv",
        "visits.csv",
        "config.toml",
        "model.safetensors",
        "agent.safetensors",
    ] {
        assert!(
            std::fs::read(a.join(name)).unwrap() == std::fs::read(b.join(name)).unwrap(),
            "{name} differs after {after}"
        );
    }
}

#[cfg(unix)]
#[test]
fn a_full_disk_fails_naming_the_file_and_the_resumed_run_has_the_same_bytes() {
    let root = scratch("full");
    let whole = root.join("whole");
    let (ok, stderr) = finish(pretrain_command(&CHECKPOINTED, &whole));
    assert!(ok, "{stderr}");
    // The checkpoint's tensors are the largest file a checkpoint writes: one byte less, and no
    // checkpoint fits, while every file before the first does.
    let tensors = std::fs::metadata(whole.join("checkpoint/tensors.safetensors"))
        .unwrap()
        .len();
    let largest_before = ["config.toml", "launch.json", "metrics.csv"]
        .iter()
        .map(|n| std::fs::metadata(whole.join(n)).unwrap().len())
        .max()
        .unwrap();
    assert!(
        largest_before < tensors - 1,
        "the limit would stop the run before a checkpoint"
    );

    // Full from the start: the first checkpoint fails.
    let run = root.join("run");
    let mut cmd = pretrain_command(&CHECKPOINTED, &run);
    on_full_disk(&mut cmd, tensors - 1);
    let (ok, stderr) = finish(cmd);
    assert!(!ok, "a run on a full disk succeeded");
    check_failed_run(&run, &whole, &stderr, "File too large");
    assert!(stderr.contains("tensors.safetensors"), "{stderr}");
    assert!(!run.join("checkpoint").exists());

    // Space again: the run starts over and ends with the bytes of one never interrupted.
    let (ok, stderr) = finish(resume_command(&run));
    assert!(ok, "{stderr}");
    assert_same_run(
        &whole,
        &run,
        "a full disk before the first checkpoint and a resume",
    );

    // A run stopped with a checkpoint, resumed on a full disk: the next checkpoint fails and
    // the previous one stays.
    let run = root.join("stopped");
    let (code, stderr) = signal_while_running(&CHECKPOINTED, &run, "TERM");
    assert_eq!(code, 143, "{stderr}");
    let stopped = std::fs::read(run.join("checkpoint/state.json")).unwrap();
    let mut cmd = resume_command(&run);
    on_full_disk(&mut cmd, tensors - 1);
    let (ok, stderr) = finish(cmd);
    assert!(!ok, "a resume on a full disk succeeded");
    check_failed_run(&run, &whole, &stderr, "File too large");
    assert!(
        std::fs::read(run.join("checkpoint/state.json")).unwrap() == stopped,
        "the previous checkpoint changed"
    );

    // Space again: the run resumes from the previous checkpoint to the bytes of one never
    // interrupted.
    let (ok, stderr) = finish(resume_command(&run));
    assert!(ok, "{stderr}");
    assert_same_run(&whole, &run, "a full disk and a resume");
    std::fs::remove_dir_all(root).unwrap();
}

/// Who runs `midl` where a test takes write permission away: as root, whom permissions do not
/// stop, the user `nobody` (65534), in a folder it owns, with its own copy of the binary and the
/// config (the checkout may be in a folder only root can enter); as anyone else, that user.
#[cfg(unix)]
struct Writer {
    /// The folder the runs write into.
    root: PathBuf,
    midl: PathBuf,
    config: PathBuf,
    as_nobody: bool,
}

#[cfg(unix)]
impl Writer {
    const NOBODY: u32 = 65534;

    /// A fresh folder `name` for the runs.
    fn new(name: &str) -> Self {
        // SAFETY: geteuid has no preconditions.
        let as_nobody = unsafe { libc::geteuid() } == 0;
        let root = scratch(name);
        std::fs::create_dir_all(&root).unwrap();
        let (mut midl, mut config) = (PathBuf::from(env!("CARGO_BIN_EXE_midl")), toy_config());
        if as_nobody {
            let own = |from: &std::path::Path, name: &str| {
                let to = root.join(name);
                std::fs::copy(from, &to).unwrap();
                to
            };
            midl = own(&midl, "midl");
            config = own(&config, "toy.toml");
            std::os::unix::fs::chown(&root, Some(Self::NOBODY), Some(Self::NOBODY)).unwrap();
        }
        Writer {
            root,
            midl,
            config,
            as_nobody,
        }
    }

    fn command(&self) -> Command {
        use std::os::unix::process::CommandExt;
        let mut cmd = Command::new(&self.midl);
        if self.as_nobody {
            cmd.uid(Self::NOBODY).gid(Self::NOBODY);
        }
        cmd
    }

    /// `midl pretrain` of the toy with `sets` into `out`.
    fn pretrain(&self, sets: &[&str], out: &std::path::Path) -> Command {
        let mut cmd = self.command();
        cmd.arg("pretrain").arg(&self.config);
        for s in sets {
            cmd.arg("--set").arg(s);
        }
        cmd.arg("--out").arg(out);
        cmd
    }

    /// `midl pretrain --resume dir`.
    fn resume(&self, dir: &std::path::Path) -> Command {
        let mut cmd = self.command();
        cmd.arg("pretrain").arg("--resume").arg(dir);
        cmd
    }
}

/// Makes the folder `dir` read-only (`writable = false`) or writable again.
#[cfg(unix)]
fn set_writable(dir: &std::path::Path, writable: bool) {
    use std::os::unix::fs::PermissionsExt;
    let mode = if writable { 0o755 } else { 0o555 };
    std::fs::set_permissions(dir, std::fs::Permissions::from_mode(mode)).unwrap();
}

#[cfg(unix)]
#[test]
fn a_read_only_run_folder_fails_naming_the_file_and_the_resumed_run_has_the_same_bytes() {
    let writer = Writer::new("read-only");
    let root = writer.root.clone();
    let whole = root.join("whole");
    let (ok, stderr) = finish(writer.pretrain(&CHECKPOINTED, &whole));
    assert!(ok, "{stderr}");

    // Read-only from the start: refused before anything is written.
    let locked = root.join("locked");
    std::fs::create_dir(&locked).unwrap();
    set_writable(&locked, false);
    let (ok, stderr) = finish(writer.pretrain(&CHECKPOINTED, &locked));
    assert!(!ok, "a run into a read-only folder succeeded");
    assert_eq!(stderr.trim().lines().count(), 1, "not one line: {stderr}");
    assert!(
        stderr.contains(&format!("{}/.lock", locked.display()))
            && stderr.contains("Permission denied"),
        "{stderr}"
    );
    assert_eq!(listing(&locked), Vec::<String>::new());

    // Read-only once the first checkpoint is written: the next checkpoint fails, the previous
    // one stays.
    let run = root.join("run");
    let mut child = writer
        .pretrain(&CHECKPOINTED, &run)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("the midl binary runs");
    let started = std::time::Instant::now();
    while !run.join("checkpoint/manifest.json").exists() {
        assert!(started.elapsed().as_secs() < 60, "no checkpoint in 60 s");
        assert!(child.try_wait().unwrap().is_none(), "the run ended early");
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    set_writable(&run, false);
    let first = std::fs::read(run.join("checkpoint/state.json")).unwrap();
    let output = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    set_writable(&run, true);
    assert!(
        !output.status.success(),
        "a run in a read-only folder succeeded: {stderr}"
    );
    check_failed_run(&run, &whole, &stderr, "Permission denied");
    assert!(
        std::fs::read(run.join("checkpoint/state.json")).unwrap() == first,
        "the previous checkpoint changed"
    );

    // Writable again: the run resumes from that checkpoint to the bytes of one never
    // interrupted.
    let (ok, stderr) = finish(writer.resume(&run));
    assert!(ok, "{stderr}");
    assert_same_run(&whole, &run, "a read-only folder and a resume");
    std::fs::remove_dir_all(root).unwrap();
}
