//! The native domains against MuJoCo: each one's trajectory under a fixed action sequence, one
//! that drives it into its joint limits, matches states recorded from MuJoCo 3.17.0 (its
//! Python bindings) on dm_control 1.0.50's XML of the same domain.
//!
//! The recording: load `suite/<domain>.xml` with `MjModel.from_xml_path`, set `qpos` to the
//! start below and `qvel` to 0, `mj_forward`, then for `t = 0..300` set `ctrl` to the action
//! of step `t` and call `mj_step` once (every domain's control step is one physics step);
//! the constants hold `qpos` then `qvel` after 100, 200 and 300 steps, printed with Python's
//! `repr`. The native state vectors are laid out the same way (`[q, q̇]`). Over all 300
//! steps the largest difference measured was 1.5e-14 (reacher velocities); the tolerance
//! 1e-9 leaves room for other platforms' libm while any change of constants, equations,
//! integrator or limit model fails it (cartpole's `rail = inelastic` option is 0.58 rad off
//! after the hit, so cartpole is checked with its default `rail = soft`, named explicitly).

use midl_envs::{
    Cartpole, CartpoleConfig, Env, Pendulum, PendulumConfig, PointMass, PointMassConfig, Rail,
    Reacher, ReacherConfig,
};

/// MuJoCo's `[qpos, qvel]` after the given number of steps.
const CARTPOLE: [(usize, &[f64]); 3] = [
    (
        100,
        &[
            1.8275024813606624,
            2.8670812622025243,
            0.6938281927190042,
            5.033328469641113,
        ],
    ),
    (
        200,
        &[
            1.8028843232646612,
            3.106264060054756,
            -0.48108441455189155,
            -4.6736638610024706,
        ],
    ),
    (
        300,
        &[
            -0.0726740611080031,
            2.6337891601949996,
            -0.16272094925124694,
            6.648648230737472,
        ],
    ),
];
const PENDULUM: [(usize, &[f64]); 3] = [
    (100, &[2.3708566008773504, 4.387696824178237]),
    (200, &[3.695553140408113, 0.8633430295257155]),
    (300, &[3.1417052866792297, -2.9046641597060137]),
];
const REACHER: [(usize, &[f64]); 3] = [
    (
        100,
        &[
            0.6737835251397847,
            -1.2979110531898244,
            0.6602542940422162,
            -5.421468996837118,
        ],
    ),
    (
        200,
        &[
            1.1354050266967812,
            0.9913901172207795,
            3.9809300545897988,
            -5.517733747294121,
        ],
    ),
    (
        300,
        &[
            2.1485822464178486,
            2.5806256778500916,
            5.897196188454074,
            4.319456881132285,
        ],
    ),
];
const POINT_MASS: [(usize, &[f64]); 3] = [
    (
        100,
        &[
            0.27004723336587044,
            -0.0659864387860999,
            0.09984255544709855,
            -0.07538757930199898,
        ],
    ),
    (
        200,
        &[
            0.1598194181181311,
            -0.1387961780554457,
            -0.0994292368269357,
            0.06736568329104838,
        ],
    ),
    (
        300,
        &[
            0.14123899042784424,
            -0.05317904147090839,
            0.09583885547402064,
            -0.05812441069252965,
        ],
    ),
];

/// `+1` for the first `k` steps, `−1` for the next `k`, and so on.
fn square(t: usize, k: usize) -> f64 {
    if (t / k).is_multiple_of(2) {
        1.0
    } else {
        -1.0
    }
}

/// Runs 300 steps from `start` at rest and compares the state with `golden`.
fn check(
    name: &str,
    mut env: Box<dyn Env>,
    start: &[f64],
    action: impl Fn(usize) -> Vec<f64>,
    golden: &[(usize, &[f64])],
) {
    let n = start.len();
    let mut state = vec![0.0; 2 * n];
    state[..n].copy_from_slice(start);
    env.set_state(&state).unwrap();
    let mut obs = vec![0.0; env.obs_dim()];
    let mut worst: f64 = 0.0;
    for t in 0..300 {
        env.step(&action(t), &mut obs).unwrap();
        if let Some((_, want)) = golden.iter().find(|(step, _)| *step == t + 1) {
            env.state(&mut state);
            for (i, (got, want)) in state.iter().zip(want.iter()).enumerate() {
                let diff = (got - want).abs();
                worst = worst.max(diff);
                assert!(
                    diff < 1e-9,
                    "{name}: state[{i}] after {} steps is {got}, MuJoCo has {want}",
                    t + 1
                );
            }
        }
    }
    eprintln!("{name}: largest difference from MuJoCo {worst:e}");
}

#[test]
fn cartpole_with_the_soft_rail_matches_mujoco_through_a_rail_hit() {
    // The cart reaches x = 1.848 past the rail's end at 1.8 around step 100.
    let action = |t: usize| vec![0.8 * (0.05 * t as f64).sin()];
    let config = CartpoleConfig {
        rail: Rail::Soft,
        ..Default::default()
    };
    check(
        "cartpole",
        Box::new(Cartpole::new(config).unwrap()),
        &[0.1, 0.5],
        action,
        &CARTPOLE,
    );
}

#[test]
fn pendulum_matches_mujoco() {
    let action = |t: usize| vec![0.5 * (0.1 * t as f64).sin()];
    check(
        "pendulum",
        Box::new(Pendulum::new(PendulumConfig::default()).unwrap()),
        &[1.0],
        action,
        &PENDULUM,
    );
}

#[test]
fn reacher_matches_mujoco_through_wrist_limit_hits() {
    // The wrist is driven to -2.90 and 2.94 rad, past its limits of ±2.79.
    let action = |t: usize| vec![(0.07 * t as f64).sin(), square(t, 60)];
    check(
        "reacher",
        Box::new(Reacher::new(ReacherConfig::default()).unwrap()),
        &[0.3, 0.5],
        action,
        &REACHER,
    );
}

#[test]
fn point_mass_matches_mujoco_through_a_wall_hit() {
    // The mass is pushed into the wall at x = 0.29 (to 0.29024) between steps 100 and 120.
    let action = |t: usize| vec![square(t, 120), (0.03 * t as f64).cos()];
    check(
        "point_mass",
        Box::new(PointMass::new(PointMassConfig::default()).unwrap()),
        &[0.1, -0.1],
        action,
        &POINT_MASS,
    );
}
