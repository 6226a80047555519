//! MPPI on a linear system with quadratic cost, against the optimal LQR controller.
//!
//! The system is a 2-D double integrator (`common::Lqr::double_integrator(0.2)`: time step
//! 0.2, `Q = diag(1, 1, 0.1, 0.1)`, `R = 0.1 I`), reward = −cost, discount 1. From the
//! initial states used here the optimal actions `u = −K x` stay within `[-0.75, 0.75]`
//! (asserted), so the planners' action box `[-1, 1]` does not bind and the unconstrained
//! Riccati solution (iterated to convergence with faer) is the optimum.
//!
//! Measured: MPPI's summed cost over 40-step episodes from three initial states, against LQR's
//! on the same episodes; the test asserts the ratio is below 1.05. Also asserted, a bound no
//! controller can beat: `Σ_{t<T} c_t + x_T'Px_T ≥ x_0'Px_0`, with equality for LQR.
//!
//! The planner settings differ from TD-MPC's in three values, stated here because they decide
//! the outcome: 10 iterations, the std in `[0.003, 0.3]` rather than `[0.05, 2]`, and an
//! inverse temperature of 50 (the costs here are ~0.01 per step; TD-MPC's 0.5 suits its reward
//! scale). With TD-MPC's `max_std = 2` every plan call restarts from a std that the clamp to
//! `[-1, 1]` turns into near bang-bang samples, and six iterations do not get from there to an
//! optimum this fine (measured: about 3× LQR's cost).

mod common;

use common::{lqr_episode, planner_episode, quad, Lqr};
use midl_core::rng::Seeds;
use midl_plan::{Mppi, MppiConfig};

const X0: [[f64; 4]; 3] = [
    [0.3, -0.2, 0.0, 0.1],
    [-0.25, 0.15, 0.2, 0.0],
    [0.1, 0.3, -0.2, -0.1],
];
const STEPS: usize = 40;
const DT: f64 = 0.2;

/// The test's planner settings (see the module docs).
fn config(horizon: usize) -> MppiConfig {
    MppiConfig {
        iterations: 10,
        temperature: 50.0,
        min_std: 0.003,
        max_std: 0.3,
        horizon,
        discount: 1.0,
        ..MppiConfig::tdmpc()
    }
}

struct Outcome {
    /// MPPI's summed cost over the episodes, divided by LQR's.
    cost_ratio: f64,
    /// `Σ (cost + x_T'Px_T) / Σ x_0'Px_0` over the episodes; at least 1 for any controller.
    to_go_ratio: f64,
}

fn compare(horizon: usize, terminal: bool, seed: u64) -> Outcome {
    let sys = Lqr::double_integrator(DT);
    let (p, k) = sys.riccati();
    let mut model = sys.rollout(terminal.then_some(&p));
    let mut mppi = Mppi::new(config(horizon), 4, 2).unwrap();
    let mut rng = Seeds::new(seed).fork("lqr", 0);
    let (mut planned, mut optimal, mut to_go, mut best) = (0.0, 0.0, 0.0, 0.0);
    for x0 in &X0 {
        let (cost, x_t) = planner_episode(&sys, &mut mppi, &mut model, &mut rng, x0, STEPS);
        let (lqr_cost, _, largest) = lqr_episode(&sys, &k, x0, STEPS);
        assert!(
            largest < 0.75,
            "LQR used |u| = {largest}: the box would bind"
        );
        planned += cost;
        optimal += lqr_cost;
        to_go += cost + quad(&p, &x_t);
        best += quad(&p, x0);
    }
    let n = (X0.len() * STEPS) as f64;
    eprintln!(
        "average cost per step: MPPI {:.6}, LQR {:.6}",
        planned / n,
        optimal / n
    );
    Outcome {
        cost_ratio: planned / optimal,
        to_go_ratio: to_go / best,
    }
}

#[test]
fn riccati_gain_satisfies_the_fixed_point() {
    // P = Q + Aᵀ P (A − B K) and K = (R + Bᵀ P B)⁻¹ Bᵀ P A, checked entry by entry.
    let sys = Lqr::double_integrator(DT);
    let (p, k) = sys.riccati();
    let rhs = &sys.q + sys.a.transpose() * &p * (&sys.a - &sys.b * &k);
    let lhs_k = (&sys.r + sys.b.transpose() * &p * &sys.b) * &k;
    let rhs_k = sys.b.transpose() * &p * &sys.a;
    for i in 0..4 {
        for j in 0..4 {
            assert!((p[(i, j)] - rhs[(i, j)]).abs() < 1e-9, "P[{i},{j}]");
        }
        for r in 0..2 {
            assert!((lhs_k[(r, i)] - rhs_k[(r, i)]).abs() < 1e-9, "K[{r},{i}]");
        }
    }
    // LQR's own cost-to-go matches x0'Px0 over a long episode.
    for x0 in &X0 {
        let (cost, x_t, _) = lqr_episode(&sys, &k, x0, 400);
        let exact = quad(&p, x0);
        assert!((cost + quad(&p, &x_t) - exact).abs() < 1e-9 * exact.max(1.0));
    }
}

#[test]
fn mppi_with_the_riccati_terminal_value_is_within_5_percent_of_lqr() {
    // Horizon 5 with V(x) = −x'Px, as TD-MPC plans 5 steps with its Q as terminal value.
    for seed in [0, 1] {
        let out = compare(5, true, seed);
        eprintln!(
            "terminal value, seed {seed}: cost ratio {:.4}",
            out.cost_ratio
        );
        assert!(
            out.to_go_ratio >= 1.0 - 1e-6,
            "beat the optimum: {}",
            out.to_go_ratio
        );
        assert!(
            out.cost_ratio < 1.05,
            "MPPI / LQR cost = {}",
            out.cost_ratio
        );
    }
}

#[test]
fn mppi_without_terminal_value_on_a_long_enough_horizon_is_within_5_percent_of_lqr() {
    // Long enough: the exact 8-step receding-horizon controller (no terminal cost) is itself
    // within 0.1% of LQR on these episodes; 5 steps would be 4.5% off before any sampling.
    let sys = Lqr::double_integrator(DT);
    let (_, k) = sys.riccati();
    let receding: f64 = X0
        .iter()
        .map(|x0| lqr_episode(&sys, &sys.receding_gain(8), x0, STEPS).0)
        .sum();
    let optimal: f64 = X0.iter().map(|x0| lqr_episode(&sys, &k, x0, STEPS).0).sum();
    assert!(receding / optimal < 1.001, "{}", receding / optimal);
    for seed in [0, 1] {
        let out = compare(8, false, seed);
        eprintln!(
            "no terminal value, seed {seed}: cost ratio {:.4}",
            out.cost_ratio
        );
        assert!(
            out.to_go_ratio >= 1.0 - 1e-6,
            "beat the optimum: {}",
            out.to_go_ratio
        );
        assert!(
            out.cost_ratio < 1.05,
            "MPPI / LQR cost = {}",
            out.cost_ratio
        );
    }
}
