//! midl's DeepMind Control environments meet the `Env` contract; seeded resets are
//! deterministic and inside dm_control's initial-state distribution; bad input is refused.
#![cfg(feature = "mujoco")]

use midl_envs::contract::check_env_contract;
use midl_envs::mujoco::{self, InitState, MujocoError, PropPose};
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
    let short = InitState::new(vec![0.0; 8], vec![0.0; 9]);
    let err = env.reset_to(&short, &mut obs).unwrap_err().to_string();
    assert!(err.contains("qpos must have 9 values"), "{err}");
    let nan = InitState::new(
        vec![0.0; 9],
        vec![0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    );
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
            let init = InitState::new(lower, vec![0.0; qvel.len()]);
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

const JACO_TASKS: [&str; 4] = [
    "reach_top_left",
    "reach_top_right",
    "reach_bottom_left",
    "reach_bottom_right",
];

#[test]
fn jaco_meets_the_env_contract() {
    check_env_contract(|| Box::new(mujoco::make("jaco", "reach_top_left").unwrap()));
}

#[test]
fn jaco_spec_is_urlbs() {
    let mut env = mujoco::make("jaco", "reach_bottom_right").unwrap();
    let spec = env.spec();
    assert_eq!(spec.name, "jaco");
    assert_eq!((spec.observation.dim(), spec.action.dim()), (55, 9));
    assert_eq!(spec.time_limit, Some(250));
    assert_eq!(spec.tasks, JACO_TASKS);
    let names = env.obs_names();
    assert_eq!(names.len(), 55);
    assert_eq!(names[0], "jaco_arm/joints_pos.joint_1.sin");
    assert_eq!(names[12], "jaco_arm/joints_torque.joint_1");
    assert_eq!(names[30], "jaco_arm/jaco_hand/pinch_site_pos.x");
    assert_eq!(names[42], "duplo2x4/angular_velocity.x");
    assert_eq!(names[54], "duplo2x4/position.z");
    // The compiled model has dm_control's sizes: 6 arm joints, 3 fingers and the brick's
    // free joint; 20 physics steps of 2 ms per 40 ms action.
    let model = env.physics().model().ffi();
    assert_eq!((model.nq, model.nv, model.nu, model.nbody), (16, 15, 9, 18));
    assert_eq!((model.ngeom, model.nsite, model.nsensor), (62, 29, 11));
    assert_eq!(env.physics().n_sub_steps(), 20);
    let mut obs = vec![0.0; 55];
    env.reset(&mut ChaCha8Rng::seed_from_u64(1), &mut obs)
        .unwrap();
    assert_eq!(env.physics().data_time(), 0.0);
    env.step(&[0.0; 9], &mut obs).unwrap();
    let time = env.physics().data_time();
    assert!((time - 0.04).abs() < 1e-12, "time after one step: {time}");
}

/// The rotation matrix of the pinch site pointing down (dm_control's DOWN_QUATERNION).
const DOWN: [f64; 9] = [0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0];

#[test]
fn jaco_seeded_resets_are_deterministic_and_in_urlbs_distribution() {
    let targets = [[-0.09, 0.09], [0.09, 0.09], [-0.09, -0.09], [0.09, -0.09]];
    let mut obs = vec![0.0; 55];
    let mut other = obs.clone();
    let mut closures = Vec::new();
    let mut angles = Vec::new();
    for (task, target) in JACO_TASKS.iter().zip(targets) {
        let mut env = mujoco::make("jaco", task).unwrap();
        let mut again = mujoco::make("jaco", task).unwrap();
        for seed in 0..15 {
            env.reset(&mut ChaCha8Rng::seed_from_u64(seed), &mut obs)
                .unwrap();
            again
                .reset(&mut ChaCha8Rng::seed_from_u64(seed), &mut other)
                .unwrap();
            assert_eq!(obs, other, "{task} seed {seed}: two resets differ");
            let physics = env.physics();
            let (qpos, qvel) = (physics.qpos(), physics.qvel());
            assert_eq!(physics.data_time(), 0.0, "{task} seed {seed}: the clock");
            // The three fingers at one closure inside their range [0.15, 1.35].
            assert!(
                qpos[6] == qpos[7] && qpos[7] == qpos[8],
                "{task} seed {seed}"
            );
            assert!((0.15..=1.35).contains(&qpos[6]), "{task} seed {seed}");
            closures.push(qpos[6]);
            // The arm at rest, its joints inside the sampling bounds.
            assert!(qvel[..9].iter().all(|&v| v == 0.0), "{task} seed {seed}");
            let tau = 2.0 * std::f64::consts::PI;
            for (j, &q) in qpos[..6].iter().enumerate() {
                let (lo, hi) = match j {
                    1 => (0.820305, 5.46288),
                    2 => (0.331613, 5.951573),
                    _ => (0.0, tau),
                };
                assert!(
                    lo - 1e-5 <= q && q <= hi + 1e-5,
                    "{task} seed {seed}: q{j} = {q}"
                );
            }
            // The pinch site inside the spawn box, pointing down (IK to 1e-14).
            let tcp = &obs[30..33];
            let inside = [(-0.1, 0.1), (-0.1, 0.1), (0.2, 0.4)];
            for (k, (&p, (lo, hi))) in tcp.iter().zip(inside).enumerate() {
                assert!(lo <= p && p <= hi, "{task} seed {seed}: tcp[{k}] = {p}");
            }
            for (k, (&r, d)) in obs[33..42].iter().zip(DOWN).enumerate() {
                assert!((r - d).abs() < 1e-9, "{task} seed {seed}: rmat[{k}] = {r}");
            }
            // The brick settled at the task's place, turned about z only.
            let brick = &qpos[9..16];
            assert!(
                (brick[0] - target[0]).abs() < 1e-3 && (brick[1] - target[1]).abs() < 1e-3,
                "{task} seed {seed}: brick at {brick:?}"
            );
            assert!(
                brick[2].abs() < 1e-3,
                "{task} seed {seed}: brick z {}",
                brick[2]
            );
            assert!(
                brick[4].abs() < 1e-6 && brick[5].abs() < 1e-6,
                "{task} seed {seed}: brick tilted {brick:?}"
            );
            assert!(
                qvel[9..].iter().all(|v| v.abs() < 1e-3),
                "{task} seed {seed}: brick moving {:?}",
                &qvel[9..]
            );
            angles.push(2.0 * brick[6].atan2(brick[3]));
            // The observation reads the same state.
            assert_eq!(&obs[24..27], &qpos[6..9]);
            // The brick's bounding-box site: 1.19 cm above its origin, turned about z only.
            for (k, (&o, &p)) in obs[52..55].iter().zip(&brick[..3]).enumerate() {
                let offset = if k == 2 { 0.0119 } else { 0.0 };
                assert!(
                    (o - p - offset).abs() < 1e-9,
                    "{task} seed {seed}: position[{k}]"
                );
            }
        }
    }
    // Uniform closures in [0, 1] and angles in [-pi, pi): both spread over their range.
    let spread = |xs: &[f64]| {
        let lo = xs.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        hi - lo
    };
    assert!(spread(&closures) > 0.9, "closures {closures:?}");
    assert!(spread(&angles) > 4.5, "angles {angles:?}");
}

#[test]
fn jaco_starts_from_a_state_with_the_bricks_pose_given_apart() {
    let mut env = mujoco::make("jaco", "reach_top_left").unwrap();
    let mut obs = vec![0.0; 55];
    env.reset(&mut ChaCha8Rng::seed_from_u64(4), &mut obs)
        .unwrap();
    let qpos = env.physics().qpos().to_vec();
    let qvel = env.physics().qvel().to_vec();
    let whole = InitState::new(qpos.clone(), qvel.clone());
    let apart = InitState {
        qpos: qpos[..9].to_vec(),
        qvel: qvel.clone(),
        prop: Some(PropPose {
            pos: qpos[9..12].try_into().unwrap(),
            quat: qpos[12..16].try_into().unwrap(),
        }),
    };
    let mut a = vec![0.0; 55];
    let mut b = vec![0.0; 55];
    env.reset_to(&whole, &mut a).unwrap();
    let from_whole = env.physics().qpos().to_vec();
    env.reset_to(&apart, &mut b).unwrap();
    assert_eq!(a, b);
    assert_eq!(env.physics().qpos(), &from_whole[..]);
    // The brick's position is what the observation reports (its bounding-box site is 1.19 cm
    // above the body's origin, turned with it about z).
    assert!((b[54] - (qpos[11] + 0.0119)).abs() < 1e-9, "{}", b[54]);

    let err = |init: &InitState, env: &mut midl_envs::mujoco::DmcEnv| {
        let mut obs = vec![0.0; env.obs_dim()];
        env.reset_to(init, &mut obs).unwrap_err().to_string()
    };
    let mut long = apart.clone();
    long.qpos = qpos.clone();
    let e = err(&long, &mut env);
    assert!(
        e.contains("qpos must have 9 values besides the prop's pose"),
        "{e}"
    );
    let mut tilted = apart.clone();
    tilted.prop.as_mut().unwrap().quat = [1.0, 0.1, 0.0, 0.0];
    let e = err(&tilted, &mut env);
    assert!(
        e.contains("prop.quat") && e.contains("unit quaternion"),
        "{e}"
    );
    let mut nan = apart.clone();
    nan.prop.as_mut().unwrap().pos[2] = f64::NAN;
    let e = err(&nan, &mut env);
    assert!(e.contains("prop.pos[2]"), "{e}");
    let mut walker = mujoco::make("walker", "walk").unwrap();
    let mut on_walker = InitState::new(vec![0.0; 9], vec![0.0; 9]);
    on_walker.prop = apart.prop;
    let e = err(&on_walker, &mut walker);
    assert!(e.contains("walker has no prop"), "{e}");
    let parsed = InitState::from_json(
        r#"{"qpos": [0, 0, 0, 0, 0, 0, 0, 0, 0], "qvel": [], "prop": {"pos": [0, 0, 0], "quat": [1, 0, 0, 0]}}"#,
    )
    .unwrap();
    assert_eq!(parsed.prop.unwrap().quat, [1.0, 0.0, 0.0, 0.0]);
    let e =
        InitState::from_json(r#"{"qpos": [], "qvel": [], "prop": {"pos": [0, 0, 0], "rot": []}}"#)
            .unwrap_err()
            .to_string();
    assert!(e.contains("unknown field `rot`"), "{e}");
}
