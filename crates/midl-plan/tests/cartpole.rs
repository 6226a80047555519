//! MPPI and CEM swing the cart-pole up on its true dynamics, through [`EnvRollout`].
//!
//! Setup: midl-envs' `cartpole` (dm_control's model and smooth `swingup` reward, per-step
//! reward in `[0, 1]`, the pole starting hanging down) with action repeat 8, as TD-MPC runs
//! cartpole (reference §1.5), so one agent step is 0.08 s. An episode here is 50 agent steps,
//! 4 s, 400 environment steps, so its return is at most 400. The planning model is the same
//! environment (`CartpoleConfig::make`, time limit included), so plans see the true dynamics.
//!
//! Planner settings, chosen so that an episode takes under a second: horizon 15 (1.2 s of
//! lookahead), 128 samples, 16 elites, 4 iterations, no terminal value, everything else
//! TD-MPC's (MPPI) or classic (CEM). Measured with these settings on seeds 0 and 1, under
//! both rail models midl-envs has used (an inelastic stop, and MuJoCo's soft limit): returns
//! 258–260 (MPPI) and 266–271 (CEM); the mean reward of the last 10 agent steps 0.91–0.98, that
//! is the pole is up and held; the cart stays within |x| < 1 of the rail's ±1.8. Uniformly
//! random actions, which do hit the rail, return 28 to 46. (With horizon 10 the plans swing up
//! by running into the end of the rail, and the outcome then depends on how the rail's limit
//! is modelled; 15 steps see far enough to swing up in the middle.)
//!
//! Asserted, for both planners and both seeds: a return of at least 230, a mean
//! per-environment-step reward of at least 0.8 over the last 10 agent steps, and the cart
//! never beyond |x| = 1.5.

use midl_core::rng::{uniform, Seeds};
use midl_envs::{CartpoleConfig, Env};
use midl_plan::{Cem, CemConfig, EnvRollout, Mode, Mppi, MppiConfig, Planner};

const REPEAT: usize = 8;
const STEPS: usize = 50;
const HORIZON: usize = 15;
const SAMPLES: usize = 128;
const ELITES: usize = 16;
const ITERATIONS: usize = 4;

/// Runs one swing-up episode with `planner` (uniform random actions when `None`) and returns
/// the return, the mean per-environment-step reward over the last 10 agent steps and the
/// largest |x| of the cart.
fn episode(mut planner: Option<&mut dyn Planner>, seed: u64) -> (f64, f64, f64) {
    let config = CartpoleConfig {
        task: "swingup".into(),
        action_repeat: REPEAT,
        ..Default::default()
    };
    let mut env = config.make().unwrap();
    let mut model = EnvRollout::new(config.make().unwrap()).unwrap();
    let seeds = Seeds::new(seed);
    let mut rng = seeds.fork("plan", 0);
    let mut obs = [0.0; 5];
    env.reset(&mut seeds.fork("env", 0), &mut obs).unwrap();
    let mut state = [0.0f32; 5];
    let mut action = [0.0f32; 1];
    let (mut ret, mut tail, mut reach) = (0.0, 0.0, 0.0f64);
    if let Some(p) = planner.as_deref_mut() {
        p.reset();
    }
    for t in 0..STEPS {
        model.rollout_state(&env, &mut state);
        match planner.as_deref_mut() {
            Some(p) => p
                .plan(&state, &mut model, &mut rng, Mode::Eval, &mut action)
                .unwrap(),
            None => action[0] = uniform(&mut rng, -1.0f32, 1.0),
        }
        let out = env.step(&[f64::from(action[0])], &mut obs).unwrap();
        assert!(!out.done(), "the episode ended early at step {t}");
        ret += out.reward;
        reach = reach.max(obs[0].abs());
        if t >= STEPS - 10 {
            tail += out.reward / (10 * REPEAT) as f64;
        }
    }
    (ret, tail, reach)
}

fn check(name: &str, planner: &mut dyn Planner) {
    for seed in [0, 1] {
        let (ret, tail, reach) = episode(Some(&mut *planner), seed);
        let (random, _, _) = episode(None, seed);
        eprintln!(
            "{name}, seed {seed}: return {ret:.1} (random {random:.1}), last-10 mean {tail:.3}, largest |x| {reach:.2}"
        );
        assert!(ret >= 230.0, "{name}, seed {seed}: return {ret} < 230");
        assert!(
            reach < 1.5,
            "{name}, seed {seed}: the cart went to |x| = {reach}"
        );
        assert!(
            tail >= 0.8,
            "{name}, seed {seed}: the pole is not held up ({tail})"
        );
        assert!(random < 100.0, "random actions returned {random}");
    }
}

#[test]
fn mppi_swings_the_pole_up_on_the_true_dynamics() {
    let config = MppiConfig {
        horizon: HORIZON,
        num_samples: SAMPLES,
        num_elites: ELITES,
        iterations: ITERATIONS,
        ..MppiConfig::tdmpc()
    };
    check("MPPI", &mut Mppi::new(config, 5, 1).unwrap());
}

#[test]
fn cem_swings_the_pole_up_on_the_true_dynamics() {
    let config = CemConfig {
        horizon: HORIZON,
        num_samples: SAMPLES,
        num_elites: ELITES,
        iterations: ITERATIONS,
        ..CemConfig::default()
    };
    check("CEM", &mut Cem::new(config, 5, 1).unwrap());
}
