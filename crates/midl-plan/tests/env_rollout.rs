//! [`EnvRollout`]: batched steps are the environment's own steps (exactly, on the widened
//! `f32` states), an ended episode is absorbing, refusals come back as `Error::Model`, and
//! only a `[-1, 1]` action box is accepted.

use midl_core::rng::{uniform, Seeds};
use midl_core::{Mat, MatRef};
use midl_envs::{Cartpole, CartpoleConfig, Env, PointMassWindConfig, RescaleAction};
use midl_plan::{EnvRollout, Error, Rollout};

fn swingup() -> CartpoleConfig {
    CartpoleConfig {
        task: "swingup".into(),
        ..Default::default()
    }
}

#[test]
fn a_batched_step_is_the_environments_step_on_each_row() {
    let mut model = EnvRollout::new(Cartpole::new(swingup()).unwrap()).unwrap();
    assert_eq!((model.state_dim(), model.action_dim()), (4, 1));
    let mut reference = Cartpole::new(swingup()).unwrap();
    let mut rng = Seeds::new(0).fork("rows", 0);
    let n = 7;
    let states = Mat::from_fn(n, 4, |_, c| {
        let r = if c == 0 { 1.5 } else { 3.0 };
        uniform(&mut rng, -r, r) as f32
    });
    let actions = Mat::from_fn(n, 1, |_, _| uniform(&mut rng, -1.0f32, 1.0));
    let mut next = Mat::<f32>::zeros(n, 4);
    let mut rewards = vec![0.0f32; n];
    model
        .step(
            states.as_ref(),
            actions.as_ref(),
            next.as_mut(),
            &mut rewards,
        )
        .unwrap();
    let mut obs = [0.0; 5];
    let mut s = [0.0; 4];
    for i in 0..n {
        let row: Vec<f64> = (0..4).map(|c| f64::from(states[(i, c)])).collect();
        reference.set_state(&row).unwrap();
        let out = reference
            .step(&[f64::from(actions[(i, 0)])], &mut obs)
            .unwrap();
        reference.state(&mut s);
        assert_eq!(rewards[i], out.reward as f32, "row {i}");
        for c in 0..4 {
            assert_eq!(next[(i, c)], s[c] as f32, "row {i}, column {c}");
        }
        assert!((0.0..=1.0).contains(&out.reward));
    }
    // The rows differ, so the step really went row by row.
    assert_ne!(next[(0, 1)], next[(1, 1)]);
}

#[test]
fn an_ended_episode_is_absorbing() {
    // Time limit 3: from step counter 2 the next step truncates (its reward counts); from
    // counter 3 the environment needs a reset, so the state stays with reward 0.
    let config = CartpoleConfig {
        episode_length: 3,
        ..swingup()
    };
    let mut model = EnvRollout::new(config.make().unwrap()).unwrap();
    assert_eq!(model.state_dim(), 5);
    let states =
        MatRef::from_row_major_slice(&[0.1f32, 3.0, 0.0, 0.0, 2.0, 0.1, 3.0, 0.0, 0.0, 3.0], 2, 5);
    let actions = MatRef::from_row_major_slice(&[0.5f32, 0.5], 2, 1);
    let mut next = Mat::<f32>::zeros(2, 5);
    let mut rewards = [0.0f32; 2];
    model
        .step(states, actions, next.as_mut(), &mut rewards)
        .unwrap();
    assert!(rewards[0] > 0.0, "the truncating step keeps its reward");
    assert_eq!(next[(0, 4)], 3.0, "the counter reached the limit");
    assert_eq!(rewards[1], 0.0);
    for c in 0..5 {
        assert_eq!(next[(1, c)], states[(1, c)], "column {c} moved");
    }
}

#[test]
fn refusals_come_back_as_model_errors_with_the_environments_message() {
    let mut model = EnvRollout::new(Cartpole::new(swingup()).unwrap()).unwrap();
    let mut next = Mat::<f32>::zeros(1, 4);
    let mut rewards = [0.0f32; 1];
    let infinite = MatRef::from_row_major_slice(&[0.0f32, 0.0, f32::INFINITY, 0.0], 1, 4);
    let err = model
        .step(
            infinite,
            MatRef::from_row_major_slice(&[0.0f32], 1, 1),
            next.as_mut(),
            &mut rewards,
        )
        .unwrap_err();
    match &err {
        Error::Model { what } => assert!(what.starts_with("state[2] = inf"), "{what}"),
        other => panic!("{other:?}"),
    }
    let fine = MatRef::from_row_major_slice(&[0.0f32, 0.0, 0.0, 0.0], 1, 4);
    let err = model
        .step(
            fine,
            MatRef::from_row_major_slice(&[f32::NAN], 1, 1),
            next.as_mut(),
            &mut rewards,
        )
        .unwrap_err();
    assert!(
        matches!(&err, Error::Model { what } if what.starts_with("action[0] = NaN")),
        "{err}"
    );
}

#[test]
fn only_a_unit_action_box_is_accepted() {
    let config = PointMassWindConfig {
        task: "reach_origin".into(),
        ..Default::default()
    };
    let err = EnvRollout::new(config.make().unwrap()).unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("action[0] in [-0.1, 0.1]") && msg.contains("RescaleAction"),
        "{msg}"
    );
    let model = EnvRollout::new(RescaleAction::new(config.make().unwrap()).unwrap()).unwrap();
    assert_eq!(model.action_dim(), 2);
}

#[test]
fn a_boxed_environment_works_and_rollout_state_rounds_to_f32() {
    let env: Box<dyn Env> = Box::new(swingup().make().unwrap());
    let mut model = EnvRollout::new(env).unwrap();
    let mut acting = swingup().make().unwrap();
    let mut obs = [0.0; 5];
    acting
        .reset(&mut Seeds::new(1).fork("env", 0), &mut obs)
        .unwrap();
    let mut exact = [0.0f64; 5];
    acting.state(&mut exact);
    let mut state = [0.0f32; 5];
    model.rollout_state(&acting, &mut state);
    for c in 0..5 {
        assert_eq!(state[c], exact[c] as f32);
    }
    assert_eq!(model.env().spec().name, "cartpole");
}
