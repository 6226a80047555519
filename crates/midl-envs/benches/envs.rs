//! Steps per second of each MuJoCo domain through midl's `Env`, against raw MuJoCo stepping of
//! the same model (the target: the wrapper's overhead over raw stepping stays under 5%), and,
//! where a Python with dm_control is named, against the reference implementation's own `step`
//! measured in the same run.
//!
//! Every case runs `STEPS` control steps with uniform random actions and a reset at every
//! episode end (1000 control steps; jaco's 250). `<domain>_env` goes through `Env::step` and
//! `Env::reset` of `mujoco::make(domain, task)`: the action mapped onto the control ranges,
//! dm_control's sub-steps, the observation and the reward, and the domain's own initial-state
//! sampling (jaco's inverse kinematics and brick settling included), from the same seed in every
//! call. `<domain>_raw` does only MuJoCo's part of that very run, replayed: before timing, one
//! run of the `_env` case records the physics state after each reset and the controls of each
//! step; the raw case then does `mj_resetData`, sets the recorded qpos and qvel at the same
//! points, and per control step writes the recorded controls and calls `mj_step` as many times
//! as the Env's sub-steps. Both cases compute the same trajectory (checked before timing: the
//! final qpos agree), so the physics' cost, which depends on the contacts along the way, is the
//! same in both, and the difference is the task logic around the physics.
//!
//! `<domain>_dm_control` (`swimmer_gymnasium` for Swimmer-v5) runs where
//! `MIDL_DM_CONTROL_PYTHON` names a Python interpreter with dm-control 1.0.50 and mujoco 3.17.0
//! (and gymnasium 1.4.0 for the swimmer): one Python process per domain builds the same task
//! (`suite.load`; URLB's jaco reach as `tests/golden/make_golden.py` assembles it; Gymnasium's
//! `Swimmer-v5` unwrapped) and times, with `time.perf_counter`, the same protocol through the
//! reference's `env.step` and `env.reset`, actions drawn with NumPy inside the action spec's
//! bounds. No URLB wrapper runs around it (action rescaling, observation flattening), which
//! only flatters Python. Without the variable those cases are skipped with a note.
//!
//! Run with `cargo xtask bench envs` (needs `cargo xtask setup-mujoco`).

use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use midl_envs::{mujoco, Env};
use mujoco_rs::prelude::MjData;
use mujoco_rs::wrappers::mj_model::traits::ModelType;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Control steps per measured call.
const STEPS: usize = 2000;

/// The variable naming the Python interpreter for the dm_control cases.
const PYTHON_ENV: &str = "MIDL_DM_CONTROL_PYTHON";

/// (case name, domain, task).
const DOMAINS: &[(&str, &str, &str)] = &[
    ("walker", "walker", "walk"),
    ("quadruped", "quadruped", "walk"),
    ("jaco", "jaco", "reach_top_left"),
    ("humanoid", "humanoid", "walk"),
    ("swimmer", "swimmer", "forward"),
];

/// The Python side of the reference cases: argv is domain, task, control steps per call,
/// episode length, the folder of `make_golden.py`. It prints `ready <versions>`, then answers
/// every line `n` on stdin with the seconds that `n` calls of the protocol took.
const PYTHON: &str = r#"
import sys, time
domain, task, steps, episode, golden = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
import numpy as np
import mujoco
versions = "mujoco " + mujoco.__version__
if domain == "swimmer":
    import gymnasium
    versions += " gymnasium " + gymnasium.__version__
    env = gymnasium.make("Swimmer-v5").unwrapped
    low, high = env.action_space.low, env.action_space.high
    reset = lambda: env.reset(seed=0)
else:
    from importlib import metadata
    versions += " dm-control " + metadata.version("dm-control")
    if domain == "jaco":
        sys.path.insert(0, golden)
        import make_golden
        from dm_control import composer
        env = composer.Environment(make_golden.jaco_task(task), time_limit=10.0, random_state=0)
    else:
        from dm_control import suite
        env = suite.load(domain, task, task_kwargs={"random": 0})
    spec = env.action_spec()
    low, high = spec.minimum, spec.maximum
    reset = env.reset
step = env.step
rng = np.random.RandomState(0)
print("ready", versions, flush=True)
for line in sys.stdin:
    n = int(line)
    start = time.perf_counter()
    for _ in range(n):
        reset()
        for t in range(steps):
            if t > 0 and t % episode == 0:
                reset()
            step(rng.uniform(low, high))
    print(time.perf_counter() - start, flush=True)
"#;

/// One Python process running the reference implementation of a domain.
struct Reference {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
    name: String,
}

impl Reference {
    /// Starts `python` on [`PYTHON`] for `domain`/`task`; the error says what went wrong.
    fn start(python: &str, domain: &str, task: &str, episode: usize) -> Result<Self, String> {
        let golden = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/golden");
        let mut child = Command::new(python)
            .args(["-c", PYTHON, domain, task])
            .arg(STEPS.to_string())
            .arg(episode.to_string())
            .arg(golden)
            .env("MUJOCO_GL", "disable")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .map_err(|e| format!("{PYTHON_ENV}={python} does not start: {e}"))?;
        let stdin = child.stdin.take().expect("piped stdin");
        let mut stdout = BufReader::new(child.stdout.take().expect("piped stdout"));
        let mut line = String::new();
        stdout
            .read_line(&mut line)
            .map_err(|e| format!("reading from {python}: {e}"))?;
        let Some(versions) = line.strip_prefix("ready ") else {
            return Err(format!(
                "{python} could not build {domain} {task} (is dm-control 1.0.50 with mujoco \
                 3.17.0 installed there?); its error is above"
            ));
        };
        eprintln!("{domain}: Python reference with {}", versions.trim());
        Ok(Reference {
            child,
            stdin,
            stdout,
            name: format!("{domain} {task}"),
        })
    }

    /// Runs the protocol `iters` times in Python; the time Python measured.
    fn run(&mut self, iters: u64) -> Duration {
        writeln!(self.stdin, "{iters}").expect("writing to the Python reference");
        self.stdin.flush().expect("writing to the Python reference");
        let mut line = String::new();
        self.stdout
            .read_line(&mut line)
            .expect("reading from the Python reference");
        let seconds: f64 = line
            .trim()
            .parse()
            .unwrap_or_else(|_| panic!("the Python reference of {} answered `{line}`", self.name));
        Duration::from_secs_f64(seconds)
    }
}

impl Drop for Reference {
    fn drop(&mut self) {
        // Closing stdin ends Python's loop.
        let _ = self.stdin.flush();
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// One `_env` run's physics: the state after each reset and the controls of each step.
#[derive(Default)]
struct Recording {
    /// (qpos, qvel) after each `Env::reset`.
    starts: Vec<(Vec<f64>, Vec<f64>)>,
    /// The controls of each step, one after the other.
    ctrls: Vec<f64>,
}

/// `STEPS` control steps through the Env from seed 0, random actions, a reset at every episode
/// end; records the physics into `record` if given. Returns an observation coordinate.
fn env_run(
    env: &mut mujoco::DmcEnv,
    episode: usize,
    obs: &mut [f64],
    action: &mut [f64],
    mut record: Option<&mut Recording>,
) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for t in 0..STEPS {
        if t % episode == 0 {
            env.reset(&mut rng, obs).unwrap();
            if let Some(r) = record.as_deref_mut() {
                let p = env.physics();
                r.starts.push((p.qpos().to_vec(), p.qvel().to_vec()));
            }
        }
        action
            .iter_mut()
            .for_each(|a| *a = rng.random_range(-1.0..1.0));
        env.step(action, obs).unwrap();
        if let Some(r) = record.as_deref_mut() {
            r.ctrls.extend_from_slice(env.physics().ctrl());
        }
    }
    obs[0]
}

/// The recorded run replayed with MuJoCo alone; returns the final qpos.
fn raw_run<'d, M: ModelType>(
    data: &'d mut MjData<M>,
    n_sub: usize,
    episode: usize,
    rec: &Recording,
) -> &'d [f64] {
    let nu = data.ctrl().len();
    for t in 0..STEPS {
        if t % episode == 0 {
            let (qpos, qvel) = &rec.starts[t / episode];
            data.reset();
            data.qpos_mut().copy_from_slice(qpos);
            data.qvel_mut().copy_from_slice(qvel);
        }
        data.ctrl_mut()
            .copy_from_slice(&rec.ctrls[t * nu..(t + 1) * nu]);
        for _ in 0..n_sub {
            data.step();
        }
    }
    data.qpos()
}

fn bench(c: &mut Criterion) {
    let python = std::env::var(PYTHON_ENV).ok().filter(|p| !p.is_empty());
    if python.is_none() {
        eprintln!(
            "note: {PYTHON_ENV} is not set, so the Python dm_control cases are skipped; set it \
             to an interpreter with dm-control 1.0.50 and mujoco 3.17.0 (and gymnasium 1.4.0) \
             to measure them"
        );
    }
    let mut group = c.benchmark_group("envs");
    group.sample_size(10);
    group.throughput(Throughput::Elements(STEPS as u64));
    for &(name, domain, task) in DOMAINS {
        let mut env = mujoco::make(domain, task).expect("run `cargo xtask setup-mujoco` first");
        let episode = env
            .spec()
            .time_limit
            .expect("every DMC task has a time limit");
        let mut obs = vec![0.0; env.obs_dim()];
        let mut action = vec![0.0; env.action_dim()];
        let mut recording = Recording::default();
        env_run(
            &mut env,
            episode,
            &mut obs,
            &mut action,
            Some(&mut recording),
        );
        let env_final = env.physics().qpos().to_vec();
        group.bench_function(format!("{name}_env"), |b| {
            b.iter(|| env_run(&mut env, episode, &mut obs, &mut action, None))
        });

        let physics = env.physics();
        let n_sub = physics.n_sub_steps();
        let model = physics.model().clone();
        let mut data = model.make_data();
        let raw_final = raw_run(&mut data, n_sub, episode, &recording);
        assert!(
            raw_final
                .iter()
                .zip(&env_final)
                .all(|(r, e)| (r - e).abs() <= 1e-9 * (1.0 + e.abs())),
            "{name}: raw stepping of the recorded run does not end where the Env did"
        );
        group.bench_function(format!("{name}_raw"), |b| {
            b.iter(|| raw_run(&mut data, n_sub, episode, &recording)[0])
        });

        if let Some(python) = &python {
            let case = if domain == "swimmer" {
                format!("{name}_gymnasium")
            } else {
                format!("{name}_dm_control")
            };
            // Started on first use, so that a filtered-out case costs no Python start.
            let mut reference: Option<Reference> = None;
            group.bench_function(case, |b| {
                let reference = reference.get_or_insert_with(|| {
                    Reference::start(python, domain, task, episode)
                        .unwrap_or_else(|e| panic!("{e}"))
                });
                b.iter_custom(|iters| reference.run(iters))
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
