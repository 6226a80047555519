//! The planner contract, run over every planner as `Box<dyn Planner>`: it beats random
//! actions on a known system, the warm start shifts the mean and `reset` clears it, the
//! horizon and std bound can change between calls, a model error comes back as
//! `Error::Model`, values follow TD-MPC's NaN rule, policy sequences join when the model has
//! a policy, a seed fixes the plan, and config errors name their key.

mod common;

use common::{lqr_episode, planner_episode, Lqr};
use midl_core::rng::{uniform, Seeds};
use midl_core::{MatMut, MatRef};
use midl_plan::{Cem, CemConfig, Error, Mode, Mppi, MppiConfig, Planner, Result, Rollout};
use rand::RngCore;

/// Every planner with its default settings (TD-MPC's for MPPI), horizon `h`, discount 1.
fn planners(h: usize) -> Vec<(&'static str, Box<dyn Planner>)> {
    vec![
        (
            "MPPI",
            Box::new(
                Mppi::new(
                    MppiConfig {
                        horizon: h,
                        discount: 1.0,
                        ..MppiConfig::tdmpc()
                    },
                    4,
                    2,
                )
                .unwrap(),
            ),
        ),
        (
            "CEM",
            Box::new(
                Cem::new(
                    CemConfig {
                        horizon: h,
                        discount: 1.0,
                        ..CemConfig::default()
                    },
                    4,
                    2,
                )
                .unwrap(),
            ),
        ),
    ]
}

const X0: [f64; 4] = [0.3, -0.2, 0.0, 0.1];
const S0: [f32; 4] = [0.3, -0.2, 0.0, 0.1];

#[test]
fn every_planner_beats_random_actions_on_the_double_integrator() {
    let sys = Lqr::double_integrator(0.2);
    let (p, k) = sys.riccati();
    // Uniform random actions in [-1, 1]², averaged over 5 episodes of 40 steps.
    let mut rng = Seeds::new(9).fork("random", 0);
    let mut random = 0.0;
    for _ in 0..5 {
        let mut x = X0.to_vec();
        for _ in 0..40 {
            let u = [uniform(&mut rng, -1.0, 1.0), uniform(&mut rng, -1.0, 1.0)];
            random += sys.cost(&x, &u) / 5.0;
            x = sys.next(&x, &u);
        }
    }
    // Doing nothing: zero actions for the whole episode.
    let mut idle = 0.0;
    let mut x = X0.to_vec();
    for _ in 0..40 {
        idle += sys.cost(&x, &[0.0, 0.0]);
        x = sys.next(&x, &[0.0, 0.0]);
    }
    let (optimal, _, _) = lqr_episode(&sys, &k, &X0, 40);
    for (name, mut planner) in planners(5) {
        let mut model = sys.rollout(Some(&p));
        let mut rng = Seeds::new(0).fork("plan", 0);
        let (cost, _) = planner_episode(&sys, planner.as_mut(), &mut model, &mut rng, &X0, 40);
        eprintln!(
            "{name}: cost {cost:.4}, random {random:.4}, zero actions {idle:.4}, LQR {optimal:.4}"
        );
        assert!(cost < 0.25 * random, "{name}: {cost} vs random {random}");
        // A planner that does nothing meets the bound above; a planner must close nine tenths of the
        // gap between doing nothing and the optimal controller (measured: MPPI 0.76, CEM 0.59,
        // zero actions 7.2, LQR 0.58).
        assert!(
            cost < optimal + 0.1 * (idle - optimal),
            "{name}: {cost}, zero actions {idle}, LQR {optimal}"
        );
        assert!(
            cost >= optimal * (1.0 - 1e-6),
            "{name} beat LQR: {cost} < {optimal}"
        );
    }
}

#[test]
fn the_warm_start_shifts_the_mean_and_reset_clears_it() {
    let sys = Lqr::double_integrator(0.2);
    let (p, _) = sys.riccati();
    for (name, mut planner) in planners(5) {
        let mut model = sys.rollout(Some(&p));
        let mut rng = Seeds::new(1).fork("plan", 0);
        let mut a = [0.0f32; 2];
        assert_eq!(planner.mean().nrows(), 0, "{name}: a mean before any plan");
        assert!(planner.best_value().is_nan());

        planner
            .plan(&S0, &mut model, &mut rng, Mode::Eval, &mut a)
            .unwrap();
        let zero = |m: MatRef<'_, f32>| (0..m.nrows()).all(|t| (0..2).all(|j| m[(t, j)] == 0.0));
        assert!(
            zero(planner.initial_mean()),
            "{name}: the first plan starts from 0"
        );
        let first = planner.mean().to_owned();
        assert_eq!(first.nrows(), 5);
        assert!(
            !zero(first.as_ref()),
            "{name}: the plan did not move the mean"
        );
        assert!(planner.best_value().is_finite());

        planner
            .plan(&S0, &mut model, &mut rng, Mode::Eval, &mut a)
            .unwrap();
        let start = planner.initial_mean();
        for t in 0..4 {
            for j in 0..2 {
                assert_eq!(start[(t, j)], first[(t + 1, j)], "{name}: step {t}");
            }
        }
        assert_eq!(
            (start[(4, 0)], start[(4, 1)]),
            (0.0, 0.0),
            "{name}: last step"
        );

        // A shorter horizon keeps as many shifted steps as it has.
        let second = planner.mean().to_owned();
        planner.set_horizon(3).unwrap();
        planner
            .plan(&S0, &mut model, &mut rng, Mode::Eval, &mut a)
            .unwrap();
        let start = planner.initial_mean();
        assert_eq!(start.nrows(), 3);
        for t in 0..2 {
            assert_eq!(start[(t, 0)], second[(t + 1, 0)], "{name}: step {t}");
        }
        assert_eq!(start[(2, 1)], 0.0);
        // A longer one puts 0 past the previous horizon.
        let third = planner.mean().to_owned();
        planner.set_horizon(5).unwrap();
        planner
            .plan(&S0, &mut model, &mut rng, Mode::Eval, &mut a)
            .unwrap();
        let start = planner.initial_mean();
        assert_eq!(
            (start[(0, 0)], start[(1, 1)]),
            (third[(1, 0)], third[(2, 1)])
        );
        assert!((2..5).all(|t| start[(t, 0)] == 0.0 && start[(t, 1)] == 0.0));

        planner.reset();
        assert_eq!(planner.mean().nrows(), 0, "{name}: reset kept the mean");
        assert!(planner.best_value().is_nan());
        planner
            .plan(&S0, &mut model, &mut rng, Mode::Eval, &mut a)
            .unwrap();
        assert!(
            zero(planner.initial_mean()),
            "{name}: reset did not clear the warm start"
        );
    }
}

#[test]
fn the_std_stays_within_its_bounds_and_the_bound_can_change() {
    let sys = Lqr::double_integrator(0.2);
    let (p, _) = sys.riccati();
    for (name, mut planner) in planners(5) {
        let mut model = sys.rollout(Some(&p));
        let mut rng = Seeds::new(2).fork("plan", 0);
        let mut a = [0.0f32; 2];
        for lb in [0.5, 0.05, 1.0] {
            planner.set_std_lower_bound(lb).unwrap();
            assert_eq!(planner.std_lower_bound(), lb);
            planner
                .plan(&S0, &mut model, &mut rng, Mode::Eval, &mut a)
                .unwrap();
            let std = planner.std();
            for t in 0..5 {
                for j in 0..2 {
                    let s = std[(t, j)];
                    assert!((lb..=2.0).contains(&s), "{name}: std {s} outside [{lb}, 2]");
                }
            }
            assert!(a.iter().all(|x| (-1.0..=1.0).contains(x)));
        }
        for bad in [f32::NAN, -0.1, 2.5] {
            let err = planner.set_std_lower_bound(bad).unwrap_err();
            assert!(
                matches!(&err, Error::InvalidConfig { key, .. } if key == "std_lower_bound"),
                "{name}: {err}"
            );
        }
        for bad in [0, 6] {
            let err = planner.set_horizon(bad).unwrap_err();
            assert!(
                matches!(&err, Error::InvalidConfig { key, .. } if key == "horizon"),
                "{name}: {err}"
            );
            assert!(err.to_string().contains("1..=5"), "{err}");
        }
        assert_eq!(planner.horizon(), 5);
    }
}

/// A model that fails on its `fail_at`-th step call and scores its rows with `reward`.
#[derive(Debug)]
struct Scripted {
    calls: usize,
    fail_at: usize,
    reward: fn(usize, f32) -> f32,
}

impl Rollout for Scripted {
    fn state_dim(&self) -> usize {
        4
    }
    fn action_dim(&self) -> usize {
        2
    }
    fn step(
        &mut self,
        states: MatRef<'_, f32>,
        actions: MatRef<'_, f32>,
        mut next: MatMut<'_, f32>,
        rewards: &mut [f32],
    ) -> Result<()> {
        self.calls += 1;
        if self.calls == self.fail_at {
            return Err(Error::model("the network produced NaN"));
        }
        for i in 0..states.nrows() {
            for c in 0..4 {
                next[(i, c)] = states[(i, c)];
            }
            rewards[i] = (self.reward)(i, actions[(i, 0)]);
        }
        Ok(())
    }
}

#[test]
fn a_model_error_comes_back_as_error_model_and_keeps_the_warm_start() {
    for (name, mut planner) in planners(5) {
        let mut model = Scripted {
            calls: 0,
            fail_at: 40,
            reward: |_, a| -(a - 0.5) * (a - 0.5),
        };
        let mut rng = Seeds::new(3).fork("plan", 0);
        let mut a = [0.0f32; 2];
        // 6 iterations × 5 steps = 30 calls: the first plan succeeds, the second fails.
        planner
            .plan(&S0, &mut model, &mut rng, Mode::Eval, &mut a)
            .unwrap();
        let before = planner.mean().to_owned();
        let err = planner
            .plan(&S0, &mut model, &mut rng, Mode::Eval, &mut a)
            .unwrap_err();
        assert_eq!(
            err,
            Error::Model {
                what: "the network produced NaN".into()
            },
            "{name}"
        );
        assert_eq!(
            err.to_string(),
            "rollout model failed: the network produced NaN"
        );
        assert_eq!(
            planner.mean(),
            before.as_ref(),
            "{name}: a failed plan moved the mean"
        );
    }
}

#[test]
fn nan_values_count_as_zero_as_in_tdmpc() {
    // A step whose action has a positive first coordinate scores NaN, any other step −1: a
    // sequence scores NaN or −5 (horizon 5). Read as 0, a NaN sequence is the best there is,
    // so the best value is exactly 0; any other reading of NaN would give −5 or NaN.
    for (name, mut planner) in planners(5) {
        let mut model = Scripted {
            calls: 0,
            fail_at: usize::MAX,
            reward: |_, a| if a > 0.0 { f32::NAN } else { -1.0 },
        };
        let mut rng = Seeds::new(4).fork("plan", 0);
        let mut a = [0.0f32; 2];
        planner
            .plan(&S0, &mut model, &mut rng, Mode::Eval, &mut a)
            .unwrap();
        assert_eq!(planner.best_value(), 0.0, "{name}");
        assert!(a.iter().all(|x| x.is_finite()), "{name}: {a:?}");
    }
}

#[test]
fn policy_sequences_join_when_the_model_has_a_policy() {
    let sys = Lqr::double_integrator(0.2);
    let (p, k) = sys.riccati();
    let config = MppiConfig::tdmpc();
    let (ns, npi, h, iters) = (512, 25, 5, 6);
    assert_eq!(config.num_pi_trajs(), npi);
    let mut rng = Seeds::new(5).fork("plan", 0);
    let mut a = [0.0f32; 2];
    for with_policy in [false, true] {
        let mut model = sys.rollout(Some(&p));
        if with_policy {
            model = model.with_policy(&k);
        }
        model.record();
        let mut mppi = Mppi::new(config.clone(), 4, 2).unwrap();
        mppi.plan(&S0, &mut model, &mut rng, Mode::Eval, &mut a)
            .unwrap();
        let expected: Vec<usize> = if with_policy {
            // The policy rollout: H − 1 steps of the policy rows (the last step's next state
            // is never used), then every iteration steps all 537 rows H times.
            std::iter::repeat_n(npi, h - 1)
                .chain(std::iter::repeat_n(ns + npi, h * iters))
                .collect()
        } else {
            std::iter::repeat_n(ns, h * iters).collect()
        };
        assert_eq!(model.rows_seen, expected, "policy {with_policy}");
    }
    // With LQR's own policy among the candidates, a one-iteration plan of few samples
    // executes an action close to LQR's: the policy sequence is the best by far.
    let mut model = sys.rollout(Some(&p)).with_policy(&k);
    let few = MppiConfig {
        iterations: 1,
        num_samples: 64,
        mixture_coef: 0.05,
        num_elites: 1,
        discount: 1.0,
        ..MppiConfig::tdmpc()
    };
    let mut mppi = Mppi::new(few, 4, 2).unwrap();
    mppi.plan(&S0, &mut model, &mut rng, Mode::Eval, &mut a)
        .unwrap();
    let lqr: Vec<f32> = (0..2)
        .map(|r| -(0..4).map(|c| k[(r, c)] as f32 * S0[c]).sum::<f32>())
        .collect();
    assert!(
        (a[0] - lqr[0]).abs() < 1e-5 && (a[1] - lqr[1]).abs() < 1e-5,
        "{a:?} vs {lqr:?}"
    );
}

#[test]
fn a_seed_fixes_the_plan_and_training_mode_adds_noise() {
    let sys = Lqr::double_integrator(0.2);
    let (p, _) = sys.riccati();
    for (name, _) in planners(5) {
        let run = |mode: Mode, seed: u64| {
            let (_, mut planner) = planners(5).into_iter().find(|(n, _)| *n == name).unwrap();
            let mut model = sys.rollout(Some(&p));
            let mut rng = Seeds::new(seed).fork("plan", 0);
            let mut a = [0.0f32; 2];
            planner
                .plan(&S0, &mut model, &mut rng, mode, &mut a)
                .unwrap();
            (a, planner.std().to_owned(), rng.next_u64())
        };
        let (eval, std, after_eval) = run(Mode::Eval, 7);
        assert_eq!(run(Mode::Eval, 7).0, eval, "{name}: not reproducible");
        assert_ne!(run(Mode::Eval, 8).0, eval, "{name}: the seed is ignored");
        let (train, _, after_train) = run(Mode::Train, 7);
        assert_ne!(train, eval, "{name}: no exploration noise");
        assert_ne!(after_train, after_eval, "{name}: training drew no noise");
        // The noise is std[0]·ε: within 6 std of the evaluation action.
        for j in 0..2 {
            assert!((train[j] - eval[j]).abs() <= 6.0 * std[(0, j)], "{name}");
            assert!((-1.0..=1.0).contains(&train[j]));
        }
    }
}

#[test]
fn config_errors_name_their_key() {
    let mppi_cases: Vec<(&str, MppiConfig)> = vec![
        (
            "iterations",
            MppiConfig {
                iterations: 0,
                ..MppiConfig::tdmpc()
            },
        ),
        (
            "num_samples",
            MppiConfig {
                num_samples: 0,
                ..MppiConfig::tdmpc()
            },
        ),
        (
            "mixture_coef",
            MppiConfig {
                mixture_coef: 1.5,
                ..MppiConfig::tdmpc()
            },
        ),
        (
            "mixture_coef",
            MppiConfig {
                mixture_coef: f64::NAN,
                ..MppiConfig::tdmpc()
            },
        ),
        (
            "num_elites",
            MppiConfig {
                num_elites: 0,
                ..MppiConfig::tdmpc()
            },
        ),
        (
            "num_elites",
            MppiConfig {
                num_elites: 513,
                ..MppiConfig::tdmpc()
            },
        ),
        (
            "temperature",
            MppiConfig {
                temperature: -1.0,
                ..MppiConfig::tdmpc()
            },
        ),
        (
            "temperature",
            MppiConfig {
                temperature: f32::INFINITY,
                ..MppiConfig::tdmpc()
            },
        ),
        (
            "momentum",
            MppiConfig {
                momentum: 1.1,
                ..MppiConfig::tdmpc()
            },
        ),
        (
            "min_std",
            MppiConfig {
                min_std: 3.0,
                ..MppiConfig::tdmpc()
            },
        ),
        (
            "min_std",
            MppiConfig {
                min_std: -0.1,
                ..MppiConfig::tdmpc()
            },
        ),
        (
            "max_std",
            MppiConfig {
                max_std: 0.0,
                ..MppiConfig::tdmpc()
            },
        ),
        (
            "horizon",
            MppiConfig {
                horizon: 0,
                ..MppiConfig::tdmpc()
            },
        ),
        (
            "discount",
            MppiConfig {
                discount: 0.0,
                ..MppiConfig::tdmpc()
            },
        ),
        (
            "discount",
            MppiConfig {
                discount: 1.01,
                ..MppiConfig::tdmpc()
            },
        ),
    ];
    for (key, config) in mppi_cases {
        let err = Mppi::new(config, 4, 2).unwrap_err();
        assert!(
            matches!(&err, Error::InvalidConfig { key: k, .. } if k == key),
            "{key}: {err}"
        );
        assert!(err.to_string().contains(&format!("`{key}`")), "{err}");
    }
    let cem_cases: Vec<(&str, CemConfig)> = vec![
        (
            "iterations",
            CemConfig {
                iterations: 0,
                ..CemConfig::default()
            },
        ),
        (
            "num_elites",
            CemConfig {
                num_elites: 600,
                ..CemConfig::default()
            },
        ),
        (
            "momentum",
            CemConfig {
                momentum: f32::NAN,
                ..CemConfig::default()
            },
        ),
        (
            "max_std",
            CemConfig {
                max_std: f32::INFINITY,
                ..CemConfig::default()
            },
        ),
        (
            "discount",
            CemConfig {
                discount: -0.5,
                ..CemConfig::default()
            },
        ),
    ];
    for (key, config) in cem_cases {
        let err = Cem::new(config, 4, 2).unwrap_err();
        assert!(
            matches!(&err, Error::InvalidConfig { key: k, .. } if k == key),
            "{key}: {err}"
        );
    }
    let err = Mppi::new(
        MppiConfig {
            num_elites: 600,
            ..MppiConfig::tdmpc()
        },
        4,
        2,
    )
    .unwrap_err();
    assert_eq!(
        err.to_string(),
        "invalid planner setting `num_elites` = 600: must be in 1..=`num_samples` = 512"
    );
}

#[test]
fn configs_read_from_toml_with_defaults_and_refuse_unknown_keys() {
    let config: MppiConfig = toml::from_str("horizon = 3\ntemperature = 1.0").unwrap();
    assert_eq!(
        config,
        MppiConfig {
            horizon: 3,
            temperature: 1.0,
            ..MppiConfig::tdmpc()
        }
    );
    assert_eq!(
        toml::from_str::<MppiConfig>("").unwrap(),
        MppiConfig::tdmpc()
    );
    let back: MppiConfig = toml::from_str(&toml::to_string(&MppiConfig::tdmpc()).unwrap()).unwrap();
    assert_eq!(back, MppiConfig::tdmpc());
    let err = toml::from_str::<MppiConfig>("num_elite = 3")
        .unwrap_err()
        .to_string();
    assert!(err.contains("num_elite"), "{err}");
    let err = toml::from_str::<CemConfig>("temperature = 0.5")
        .unwrap_err()
        .to_string();
    assert!(err.contains("temperature"), "{err}");
    let cem: CemConfig = toml::from_str("num_samples = 100\nnum_elites = 10").unwrap();
    assert_eq!(
        (cem.num_samples, cem.num_elites, cem.momentum),
        (100, 10, 0.0)
    );
}

#[test]
#[should_panic(expected = "state_dim differs")]
fn a_model_of_other_dimensions_is_a_programming_error() {
    let sys = Lqr::double_integrator(0.2);
    let mut model = sys.rollout(None);
    let mut mppi = Mppi::new(MppiConfig::tdmpc(), 3, 2).unwrap();
    let mut rng = Seeds::new(0).fork("plan", 0);
    let _ = mppi.plan(&[0.0; 3], &mut model, &mut rng, Mode::Eval, &mut [0.0; 2]);
}

#[test]
fn the_rollouts_here_meet_the_rollout_contract() {
    use midl_envs::{CartpoleConfig, Env};
    use midl_plan::contract::check_rollout_contract;
    use midl_plan::EnvRollout;

    let mut rng = Seeds::new(6).fork("contract", 0);
    let sys = Lqr::double_integrator(0.2);
    let (p, k) = sys.riccati();
    let states = midl_core::Mat::from_fn(5, 4, |i, c| ((i * 4 + c) as f32 * 0.37).sin());
    check_rollout_contract(&mut sys.rollout(None), states.as_ref(), &mut rng);
    check_rollout_contract(
        &mut sys.rollout(Some(&p)).with_policy(&k),
        states.as_ref(),
        &mut rng,
    );

    let config = CartpoleConfig {
        task: "swingup".into(),
        action_repeat: 2,
        ..Default::default()
    };
    let mut env = config.make().unwrap();
    let mut model = EnvRollout::new(config.make().unwrap()).unwrap();
    let mut obs = [0.0; 5];
    let mut rows = Vec::new();
    let mut s = [0.0f32; 5];
    for seed in 0..4 {
        env.reset(&mut Seeds::new(seed).fork("env", 0), &mut obs)
            .unwrap();
        for _ in 0..seed * 10 {
            env.step(&[0.7], &mut obs).unwrap();
        }
        model.rollout_state(&env, &mut s);
        rows.push(s);
    }
    let states = midl_core::Mat::from_fn(4, 5, |i, c| rows[i][c]);
    check_rollout_contract(&mut model, states.as_ref(), &mut rng);
}

#[test]
#[should_panic(expected = "rule 4")]
fn the_rollout_contract_catches_rows_that_depend_on_each_other() {
    /// Rewards every row with the batch's mean action: not row independent.
    #[derive(Debug)]
    struct Coupled;
    impl Rollout for Coupled {
        fn state_dim(&self) -> usize {
            1
        }
        fn action_dim(&self) -> usize {
            1
        }
        fn step(
            &mut self,
            states: MatRef<'_, f32>,
            actions: MatRef<'_, f32>,
            mut next: MatMut<'_, f32>,
            rewards: &mut [f32],
        ) -> Result<()> {
            let n = states.nrows();
            let mean = (0..n).map(|i| actions[(i, 0)]).sum::<f32>() / n as f32;
            for i in 0..n {
                next[(i, 0)] = states[(i, 0)];
                rewards[i] = mean;
            }
            Ok(())
        }
    }
    let states = midl_core::Mat::from_fn(4, 1, |i, _| i as f32);
    midl_plan::contract::check_rollout_contract(
        &mut Coupled,
        states.as_ref(),
        &mut Seeds::new(0).fork("contract", 0),
    );
}

#[test]
fn a_policy_that_stops_answering_mid_rollout_is_a_model_error() {
    /// Has a prior action for the first state it sees only.
    #[derive(Debug)]
    struct Fickle {
        asked: usize,
    }
    impl Rollout for Fickle {
        fn state_dim(&self) -> usize {
            4
        }
        fn action_dim(&self) -> usize {
            2
        }
        fn step(
            &mut self,
            states: MatRef<'_, f32>,
            _actions: MatRef<'_, f32>,
            mut next: MatMut<'_, f32>,
            rewards: &mut [f32],
        ) -> Result<()> {
            for i in 0..states.nrows() {
                for c in 0..4 {
                    next[(i, c)] = states[(i, c)];
                }
                rewards[i] = 0.0;
            }
            Ok(())
        }
        fn prior_action(
            &mut self,
            _states: MatRef<'_, f32>,
            mut actions: MatMut<'_, f32>,
            _rng: &mut dyn RngCore,
        ) -> Result<bool> {
            self.asked += 1;
            actions.fill(0.0);
            Ok(self.asked == 1)
        }
    }
    for (name, _) in planners(5) {
        // CEM's default has no policy sequences; give both planners some.
        let mut planner: Box<dyn Planner> = if name == "MPPI" {
            Box::new(Mppi::new(MppiConfig::tdmpc(), 4, 2).unwrap())
        } else {
            let config = CemConfig {
                mixture_coef: 0.05,
                ..CemConfig::default()
            };
            Box::new(Cem::new(config, 4, 2).unwrap())
        };
        let mut rng = Seeds::new(0).fork("plan", 0);
        let err = planner
            .plan(
                &S0,
                &mut Fickle { asked: 0 },
                &mut rng,
                Mode::Eval,
                &mut [0.0; 2],
            )
            .unwrap_err();
        assert!(
            matches!(&err, Error::Model { what } if what.contains("rollout step 1")),
            "{name}: {err}"
        );
    }
}
