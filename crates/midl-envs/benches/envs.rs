//! Steps per second of each MuJoCo domain through midl's `Env`, against raw MuJoCo stepping of
//! the same model (issue 5: the wrapper's overhead over raw stepping stays under 5%), and,
//! where a Python with dm_control is named, against the reference implementation's own `step`
//! measured in the same run.
//!
//! Every case runs `STEPS` control steps with uniform random actions and a reset at every
//! episode end (1000 control steps; jaco's 250). `<domain>_env` goes through `Env::step` and
//! `Env::reset` of `mujoco::make(domain, task)`: the action mapped onto the control ranges,
//! dm_control's sub-steps, the observation and the reward, and the domain's own initial-state
//! sampling (jaco's inverse kinematics and brick settling included). `<domain>_raw` does only
//! MuJoCo's part: the same number of `mj_step` calls per control step on the same model, random
//! controls inside the control ranges, and at the same points `mj_resetData` followed by the
//! qpos and qvel of one `Env::reset` (so that raw stepping runs from the same kind of state,
//! not from `qpos0`, which for jaco lies outside joint 2's range). The random draws are the same
//! kind in both (one uniform per action coordinate), so the difference is the task logic
//! around the physics.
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
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut obs = vec![0.0; env.obs_dim()];
        let mut action = vec![0.0; env.action_dim()];
        group.bench_function(format!("{name}_env"), |b| {
            b.iter(|| {
                env.reset(&mut rng, &mut obs).unwrap();
                for t in 0..STEPS {
                    if t > 0 && t % episode == 0 {
                        env.reset(&mut rng, &mut obs).unwrap();
                    }
                    action
                        .iter_mut()
                        .for_each(|a| *a = rng.random_range(-1.0..1.0));
                    env.step(&action, &mut obs).unwrap();
                }
                obs[0]
            })
        });

        env.reset(&mut ChaCha8Rng::seed_from_u64(1), &mut obs)
            .unwrap();
        let physics = env.physics();
        let (qpos0, qvel0) = (physics.qpos().to_vec(), physics.qvel().to_vec());
        let n_sub = physics.n_sub_steps();
        let model = physics.model().clone();
        let ranges: Vec<[f64; 2]> = model.actuator_ctrlrange().to_vec();
        let mut data = model.make_data();
        macro_rules! restart {
            ($data:expr) => {{
                $data.reset();
                $data.qpos_mut().copy_from_slice(&qpos0);
                $data.qvel_mut().copy_from_slice(&qvel0);
            }};
        }
        group.bench_function(format!("{name}_raw"), |b| {
            b.iter(|| {
                restart!(data);
                for t in 0..STEPS {
                    if t > 0 && t % episode == 0 {
                        restart!(data);
                    }
                    for (u, r) in data.ctrl_mut().iter_mut().zip(&ranges) {
                        *u = r[0] + (r[1] - r[0]) * rng.random::<f64>();
                    }
                    for _ in 0..n_sub {
                        data.step();
                    }
                }
                data.qpos()[0]
            })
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
