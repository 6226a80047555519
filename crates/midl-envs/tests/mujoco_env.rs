//! midl's DeepMind Control environments meet the `Env` contract; seeded resets are
//! deterministic and inside dm_control's initial-state distribution; bad input is refused.
#![cfg(feature = "mujoco")]

use midl_envs::contract::check_env_contract;
use midl_envs::mujoco::{self, InitState, MujocoError};
use midl_envs::Env;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

#[test]
fn walker_meets_the_env_contract() {
    check_env_contract(|| Box::new(mujoco::make("walker", "walk").unwrap()));
}

#[test]
fn walker_spec_is_dm_controls() {
    let env = mujoco::make("walker", "stand").unwrap();
    let spec = env.spec();
    assert_eq!(spec.name, "walker");
    assert_eq!(spec.observation.dim(), 24);
    assert_eq!(spec.action.dim(), 6);
    assert_eq!(spec.time_limit, Some(1000));
    assert_eq!(spec.tasks, ["stand", "walk", "run", "flip"]);
    assert_eq!(env.task(), "stand");
    assert_eq!(env.obs_names().len(), 24);
    assert_eq!(env.obs_names()[14], "height");
    // 10 physics steps of 2.5 ms per 25 ms action.
    let mut env = env;
    let mut obs = vec![0.0; 24];
    env.reset(&mut ChaCha8Rng::seed_from_u64(3), &mut obs)
        .unwrap();
    env.step(&[0.0; 6], &mut obs).unwrap();
    let time = env.physics().data_time();
    assert!((time - 0.025).abs() < 1e-12, "time after one step: {time}");
}

#[test]
fn walker_seeded_resets_are_deterministic_and_in_dm_controls_distribution() {
    let mut env = mujoco::make("walker", "walk").unwrap();
    let model_ranges = env.physics().joint_ranges();
    let mut obs = vec![0.0; env.obs_dim()];
    let mut other = obs.clone();
    let mut rooty = Vec::new();
    for seed in 0..200u64 {
        env.reset(&mut ChaCha8Rng::seed_from_u64(seed), &mut obs)
            .unwrap();
        let qpos = env.physics().qpos().to_vec();
        let qvel = env.physics().qvel().to_vec();
        let mut again = mujoco::make("walker", "walk").unwrap();
        again
            .reset(&mut ChaCha8Rng::seed_from_u64(seed), &mut other)
            .unwrap();
        assert_eq!(obs, other, "seed {seed}: two resets differ");
        // rootz and rootx are unlimited slides, which dm_control leaves at 0.
        assert_eq!(&qpos[..2], &[0.0, 0.0], "seed {seed}");
        assert!(qvel.iter().all(|&v| v == 0.0), "seed {seed}: qvel {qvel:?}");
        // rooty is an unlimited hinge: uniform in [-pi, pi].
        assert!(qpos[2].abs() <= std::f64::consts::PI, "seed {seed}");
        rooty.push(qpos[2]);
        // The six leg joints: uniform within their limits (degrees in the XML).
        for (j, &(lo, hi)) in model_ranges[3..].iter().enumerate() {
            let q = qpos[3 + j];
            assert!(
                lo <= q && q <= hi,
                "seed {seed}: joint {} = {q} outside [{lo}, {hi}]",
                j + 3
            );
        }
    }
    // Limits as in walker.xml: hips [-20, 100] deg, knees [-150, 0], ankles [-45, 45].
    let deg = std::f64::consts::PI / 180.0;
    let expected = [(-20.0, 100.0), (-150.0, 0.0), (-45.0, 45.0)];
    for (j, &(lo, hi)) in model_ranges[3..].iter().enumerate() {
        let (elo, ehi) = expected[j % 3];
        assert!((lo - elo * deg).abs() < 1e-12 && (hi - ehi * deg).abs() < 1e-12);
    }
    // Uniform on [-pi, pi]: mean near 0 and spread near pi/sqrt(3) over 200 draws.
    let mean = rooty.iter().sum::<f64>() / rooty.len() as f64;
    let sd = (rooty.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / rooty.len() as f64).sqrt();
    assert!(mean.abs() < 0.4, "rooty mean {mean}");
    assert!(
        (sd - std::f64::consts::PI / 3f64.sqrt()).abs() < 0.25,
        "rooty sd {sd}"
    );
}

#[test]
fn every_task_can_be_made_and_unknown_names_are_refused() {
    for info in mujoco::domains() {
        for task in info.tasks {
            let env = mujoco::make(info.name, task).unwrap();
            assert_eq!(env.task(), *task);
            assert_eq!(env.obs_dim(), info.obs_dim);
            assert_eq!(env.action_dim(), info.action_dim);
        }
    }
    let err = mujoco::make("walker", "jog").unwrap_err().to_string();
    assert_eq!(
        err,
        "unknown task `jog` for environment `walker`; valid tasks: stand, walk, run, flip"
    );
    let err = mujoco::make("walkr", "walk").unwrap_err();
    assert!(matches!(err, MujocoError::UnknownDomain { .. }), "{err}");
    assert!(err
        .to_string()
        .starts_with("unknown domain `walkr`; valid domains: walker"));
}

#[test]
fn a_bad_initial_state_is_refused_naming_it() {
    let mut env = mujoco::make("walker", "walk").unwrap();
    let mut obs = vec![0.0; 24];
    let short = InitState {
        qpos: vec![0.0; 8],
        qvel: vec![0.0; 9],
    };
    let err = env.reset_to(&short, &mut obs).unwrap_err().to_string();
    assert!(err.contains("qpos must have 9 values"), "{err}");
    let nan = InitState {
        qpos: vec![0.0; 9],
        qvel: vec![0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    };
    let err = env.reset_to(&nan, &mut obs).unwrap_err().to_string();
    assert!(err.contains("qvel[1]"), "{err}");
    let err = InitState::from_json(r#"{"qpos": [0.0], "qvell": []}"#)
        .unwrap_err()
        .to_string();
    assert!(err.contains("unknown field `qvell`"), "{err}");
}

#[test]
fn missing_model_files_name_the_file_and_the_set_up_command() {
    // A separate process, so that the override does not leak into other tests' threads.
    if std::env::var_os("MIDL_TEST_MISSING_ASSETS").is_some() {
        let err = mujoco::make("walker", "walk").unwrap_err().to_string();
        assert!(
            err.contains("suite/walker.xml is missing") && err.contains("cargo xtask setup-mujoco"),
            "{err}"
        );
        return;
    }
    let exe = std::env::current_exe().unwrap();
    let status = std::process::Command::new(exe)
        .args([
            "--exact",
            "missing_model_files_name_the_file_and_the_set_up_command",
            "--test-threads=1",
        ])
        .env("MIDL_TEST_MISSING_ASSETS", "1")
        .env(
            mujoco::ASSETS_ENV,
            std::env::temp_dir().join("midl-no-such-dmc-folder"),
        )
        .status()
        .unwrap();
    assert!(status.success(), "the child test failed");
}

#[test]
fn quadruped_meets_the_env_contract() {
    check_env_contract(|| Box::new(mujoco::make("quadruped", "walk").unwrap()));
}

#[test]
fn quadruped_seeded_resets_are_deterministic_and_in_dm_controls_distribution() {
    let mut env = mujoco::make("quadruped", "stand").unwrap();
    assert_eq!(env.spec().time_limit, Some(1000));
    assert_eq!((env.obs_dim(), env.action_dim()), (78, 12));
    let mut obs = vec![0.0; 78];
    let mut other = obs.clone();
    let mut sums = [0.0; 4];
    let n = 100;
    for seed in 0..n {
        env.reset(&mut ChaCha8Rng::seed_from_u64(seed), &mut obs)
            .unwrap();
        let mut again = mujoco::make("quadruped", "stand").unwrap();
        again
            .reset(&mut ChaCha8Rng::seed_from_u64(seed), &mut other)
            .unwrap();
        assert_eq!(obs, other, "seed {seed}: two resets differ");
        let qpos = env.physics().qpos().to_vec();
        let qvel = env.physics().qvel().to_vec();
        // The free root at x = y = 0, a unit quaternion, every hinge at 0, at rest.
        assert_eq!(&qpos[..2], &[0.0, 0.0], "seed {seed}");
        let q = &qpos[3..7];
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!((norm - 1.0).abs() < 1e-12, "seed {seed}: |q| = {norm}");
        assert!(qpos[7..].iter().all(|&v| v == 0.0), "seed {seed}");
        assert!(qvel.iter().all(|&v| v == 0.0), "seed {seed}");
        // The lowest non-contacting height on the 1 cm grid from 0.
        assert_eq!(
            env.physics().ncon(),
            0,
            "seed {seed}: contacts at the start"
        );
        let z = qpos[2];
        let steps = (z / 0.01).round();
        assert!((z - steps * 0.01).abs() < 1e-9, "seed {seed}: z = {z}");
        if steps > 0.0 {
            let mut lower = qpos.clone();
            lower[2] = z - 0.01;
            let init = InitState {
                qpos: lower,
                qvel: vec![0.0; qvel.len()],
            };
            again.reset_to(&init, &mut other).unwrap();
            assert!(
                again.physics().ncon() > 0,
                "seed {seed}: 1 cm lower has no contact"
            );
        }
        for (s, v) in sums.iter_mut().zip(q) {
            *s += v;
        }
    }
    // A uniform rotation: each quaternion component has mean 0 and variance 1/4.
    for (k, s) in sums.iter().enumerate() {
        let mean = s / n as f64;
        assert!(mean.abs() < 0.2, "q[{k}] mean {mean}");
    }
}

#[test]
fn humanoid_meets_the_env_contract() {
    check_env_contract(|| Box::new(mujoco::make("humanoid", "walk").unwrap()));
}

#[test]
fn humanoid_seeded_resets_are_deterministic_and_in_dm_controls_distribution() {
    let mut env = mujoco::make("humanoid", "stand").unwrap();
    assert_eq!(env.spec().time_limit, Some(1000));
    assert_eq!((env.obs_dim(), env.action_dim()), (67, 21));
    let ranges = env.physics().joint_ranges();
    let mut obs = vec![0.0; 67];
    let mut other = obs.clone();
    for seed in 0..50 {
        env.reset(&mut ChaCha8Rng::seed_from_u64(seed), &mut obs)
            .unwrap();
        let mut again = mujoco::make("humanoid", "stand").unwrap();
        again
            .reset(&mut ChaCha8Rng::seed_from_u64(seed), &mut other)
            .unwrap();
        assert_eq!(obs, other, "seed {seed}: two resets differ");
        let qpos = env.physics().qpos();
        // The root keeps the model's position (humanoid.xml: 0 0 1.5); its quaternion is a normalised
        // uniform 4-vector, so every component is non-negative.
        assert_eq!(&qpos[..3], &[0.0, 0.0, 1.5], "seed {seed}");
        let q = &qpos[3..7];
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(
            (norm - 1.0).abs() < 1e-12 && q.iter().all(|&v| v >= 0.0),
            "seed {seed}: {q:?}"
        );
        // Every hinge within its limits, at rest, and nothing touching.
        for (j, &(lo, hi)) in ranges.iter().enumerate().skip(1) {
            let v = qpos[7 + j - 1];
            assert!(
                lo <= v && v <= hi,
                "seed {seed}: joint {j} = {v} outside [{lo}, {hi}]"
            );
        }
        assert!(
            env.physics().qvel().iter().all(|&v| v == 0.0),
            "seed {seed}"
        );
        assert_eq!(
            env.physics().ncon(),
            0,
            "seed {seed}: contacts at the start"
        );
    }
}

#[test]
fn swimmer_meets_the_env_contract() {
    check_env_contract(|| Box::new(mujoco::make("swimmer", "forward").unwrap()));
}

#[test]
fn swimmer_seeded_resets_are_deterministic_and_in_gymnasiums_distribution() {
    let mut env = mujoco::make("swimmer", "forward").unwrap();
    assert_eq!(env.spec().time_limit, Some(1000));
    assert_eq!((env.obs_dim(), env.action_dim()), (8, 2));
    let mut obs = vec![0.0; 8];
    let mut other = obs.clone();
    let mut extremes = [f64::INFINITY, f64::NEG_INFINITY];
    for seed in 0..100 {
        env.reset(&mut ChaCha8Rng::seed_from_u64(seed), &mut obs)
            .unwrap();
        let mut again = mujoco::make("swimmer", "forward").unwrap();
        again
            .reset(&mut ChaCha8Rng::seed_from_u64(seed), &mut other)
            .unwrap();
        assert_eq!(obs, other, "seed {seed}: two resets differ");
        // qpos0 is 0 for every joint, so qpos and qvel are U(-0.1, 0.1) per coordinate.
        let physics = env.physics();
        for &v in physics.qpos().iter().chain(physics.qvel()) {
            assert!(v.abs() <= 0.1, "seed {seed}: {v}");
            extremes = [extremes[0].min(v), extremes[1].max(v)];
        }
    }
    assert!(extremes[0] < -0.09 && extremes[1] > 0.09, "{extremes:?}");
}
