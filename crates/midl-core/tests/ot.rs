//! Log-domain Sinkhorn: plans meet both marginals to the reported error, approach the exact
//! assignment as ε shrinks, and failures are errors.

use midl_core::ot::{sinkhorn, Sinkhorn, SinkhornConfig};
use midl_core::rng::{uniform, Seeds};
use midl_core::{Error, Float, Mat, MatRef};
use proptest::prelude::*;

/// `max(‖P 1 - a‖₁, ‖Pᵀ 1 - b‖₁) / Σ a`, recomputed from the plan in `f64`.
fn marginal_error<T: Float>(plan: MatRef<'_, T>, a: &[T], b: &[T]) -> f64 {
    let (n, m) = (plan.nrows(), plan.ncols());
    let row: f64 = (0..n)
        .map(|i| ((0..m).map(|j| plan[(i, j)].to_f64()).sum::<f64>() - a[i].to_f64()).abs())
        .sum();
    let col: f64 = (0..m)
        .map(|j| ((0..n).map(|i| plan[(i, j)].to_f64()).sum::<f64>() - b[j].to_f64()).abs())
        .sum();
    row.max(col) / a.iter().map(|x| x.to_f64()).sum::<f64>()
}

/// Scales positive weights to the given total.
fn normalised(weights: &[f64], total: f64) -> Vec<f64> {
    let sum: f64 = weights.iter().sum();
    weights.iter().map(|w| w / sum * total).collect()
}

fn to_f32(xs: &[f64]) -> Vec<f32> {
    xs.iter().map(|&x| x as f32).collect()
}

/// A random problem: its cost, marginals and an ε proportional to the cost's scale.
#[derive(Clone, Debug)]
struct Problem {
    cost: Mat<f64>,
    a: Vec<f64>,
    b: Vec<f64>,
    epsilon: f64,
}

fn problem() -> impl Strategy<Value = Problem> {
    (
        1usize..=24,
        1usize..=24,
        0.01f64..10.0,
        0.1f64..100.0,
        0.02f64..0.5,
    )
        .prop_flat_map(|(n, m, scale, mass, rel_eps)| {
            (
                prop::collection::vec(-1.0f64..1.0, n * m),
                prop::collection::vec(0.1f64..1.0, n),
                prop::collection::vec(0.1f64..1.0, m),
            )
                .prop_map(move |(c, wa, wb)| Problem {
                    cost: Mat::from_fn(n, m, |i, j| scale * c[j * n + i]),
                    a: normalised(&wa, mass),
                    b: normalised(&wb, mass),
                    epsilon: rel_eps * scale,
                })
        })
}

/// Generous iterations: the tests check the answer, not the speed.
fn config(epsilon: f64) -> SinkhornConfig {
    SinkhornConfig {
        epsilon,
        max_iterations: 1_000_000,
        ..SinkhornConfig::default()
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn plans_meet_both_marginals_to_the_reported_error(p in problem()) {
        let cfg = config(p.epsilon);
        let r = sinkhorn(p.cost.as_ref(), &p.a, &p.b, &cfg).unwrap();
        prop_assert!(r.marginal_error <= cfg.tolerance);
        let measured = marginal_error(r.plan.as_ref(), &p.a, &p.b);
        prop_assert!((measured - r.marginal_error).abs() <= 1e-12, "{measured} vs {}", r.marginal_error);
        for i in 0..p.a.len() {
            for j in 0..p.b.len() {
                let x = r.plan[(i, j)];
                prop_assert!(x.is_finite() && x >= 0.0, "entry ({}, {}) is {}", i, j, x);
            }
        }
    }

    #[test]
    fn plans_meet_both_marginals_in_f32(p in problem()) {
        let cfg = config(p.epsilon);
        let cost = Mat::from_fn(p.a.len(), p.b.len(), |i, j| p.cost[(i, j)] as f32);
        let (a, b) = (to_f32(&p.a), to_f32(&p.b));
        let r = sinkhorn(cost.as_ref(), &a, &b, &cfg).unwrap();
        prop_assert!(r.marginal_error <= cfg.tolerance);
        let measured = marginal_error(r.plan.as_ref(), &a, &b);
        prop_assert!((measured - r.marginal_error).abs() <= 1e-12);

        // The f32 plan is the f64 plan rounded.
        let r64 = sinkhorn(p.cost.as_ref(), &p.a, &p.b, &cfg).unwrap();
        let mass: f64 = p.a.iter().sum();
        for i in 0..p.a.len() {
            for j in 0..p.b.len() {
                let d = (f64::from(r.plan[(i, j)]) - r64.plan[(i, j)]).abs();
                prop_assert!(d <= 1e-5 * mass, "entry ({i}, {j}) differs by {d}");
            }
        }
    }

    #[test]
    fn adding_row_and_column_constants_leaves_the_plan_unchanged(
        p in problem(),
        shift in prop::collection::vec(-5.0f64..5.0, 48),
    ) {
        // <P, C + u 1ᵀ + 1 vᵀ> = <P, C> + <a, u> + <b, v> on the feasible set.
        let (n, m) = (p.a.len(), p.b.len());
        let shifted = Mat::from_fn(n, m, |i, j| p.cost[(i, j)] + shift[i] + shift[24 + j]);
        let cfg = config(p.epsilon);
        let r = sinkhorn(p.cost.as_ref(), &p.a, &p.b, &cfg).unwrap();
        let s = sinkhorn(shifted.as_ref(), &p.a, &p.b, &cfg).unwrap();
        let mass: f64 = p.a.iter().sum();
        for i in 0..n {
            for j in 0..m {
                let d = (r.plan[(i, j)] - s.plan[(i, j)]).abs();
                prop_assert!(d <= 1e-5 * mass, "entry ({i}, {j}) differs by {d}");
            }
        }
    }

    #[test]
    fn a_large_epsilon_gives_the_independent_coupling(p in problem()) {
        let cfg = config(1e8 * p.epsilon);
        let r = sinkhorn(p.cost.as_ref(), &p.a, &p.b, &cfg).unwrap();
        let mass: f64 = p.a.iter().sum();
        for (i, a) in p.a.iter().enumerate() {
            for (j, b) in p.b.iter().enumerate() {
                let d = (r.plan[(i, j)] - a * b / mass).abs();
                prop_assert!(d <= 1e-4 * a * b / mass, "entry ({i}, {j}) differs by {d}");
            }
        }
    }
}

/// Every permutation of `0..n`, in lexicographic order.
fn permutations(n: usize) -> Vec<Vec<usize>> {
    if n == 0 {
        return vec![vec![]];
    }
    let mut out = Vec::new();
    for first in 0..n {
        for rest in permutations(n - 1) {
            let mut p = vec![first];
            p.extend(rest.into_iter().map(|k| if k >= first { k + 1 } else { k }));
            out.push(p);
        }
    }
    out
}

fn assignment_cost(cost: &Mat<f64>, perm: &[usize]) -> f64 {
    perm.iter().enumerate().map(|(i, &j)| cost[(i, j)]).sum()
}

/// The cheapest assignment by brute force, and its margin over the second cheapest.
fn best_assignment(cost: &Mat<f64>) -> (Vec<usize>, f64) {
    let mut perms = permutations(cost.nrows());
    perms.sort_by(|p, q| assignment_cost(cost, p).total_cmp(&assignment_cost(cost, q)));
    let gap = match perms.get(1) {
        Some(second) => assignment_cost(cost, second) - assignment_cost(cost, &perms[0]),
        None => f64::INFINITY,
    };
    (perms.swap_remove(0), gap)
}

/// A random `n x n` cost in `[0, scale)` whose optimal assignment beats every other by at least
/// `0.2 * scale`: the optimum's entries are lowered until it does (lowering them by `δ` widens
/// the margin by at least `2δ`, since another permutation shares at most `n - 2` of them).
fn planted_assignment(n: usize, scale: f64, stream: u64) -> (Mat<f64>, Vec<usize>) {
    let mut rng = Seeds::new(31).fork("ot-assignment", stream);
    let mut cost = Mat::from_fn(n, n, |_, _| uniform(&mut rng, 0.0, scale));
    loop {
        let (best, gap) = best_assignment(&cost);
        if gap >= 0.2 * scale {
            return (cost, best);
        }
        for (i, &j) in best.iter().enumerate() {
            cost[(i, j)] -= 0.05 * scale;
        }
    }
}

/// Checks that `n * plan`, rounded, is the permutation matrix of `perm`.
fn assert_rounds_to<T: Float>(plan: MatRef<'_, T>, perm: &[usize]) {
    let n = perm.len();
    for i in 0..n {
        for j in 0..n {
            let rounded = (n as f64 * plan[(i, j)].to_f64()).round();
            let expected = if perm[i] == j { 1.0 } else { 0.0 };
            assert_eq!(
                rounded, expected,
                "entry ({i}, {j}) of {plan:?}, optimum {perm:?}"
            );
        }
    }
}

#[test]
fn small_epsilon_recovers_the_exact_assignment() {
    for n in 1..=6 {
        for stream in 0..8 {
            let (cost, best) = planted_assignment(n, 1.0, stream);
            let uniform = vec![1.0 / n as f64; n];
            let cfg = config(1e-3);
            let r = sinkhorn(cost.as_ref(), &uniform, &uniform, &cfg).unwrap();
            assert_rounds_to(r.plan.as_ref(), &best);
            // With the margin 200 ε the plan is the vertex up to about exp(-200).
            for (i, &j) in best.iter().enumerate() {
                assert!((r.plan[(i, j)] - 1.0 / n as f64).abs() < 1e-6);
            }

            let cost32 = Mat::from_fn(n, n, |i, j| cost[(i, j)] as f32);
            let uniform32 = vec![1.0 / n as f32; n];
            let r = sinkhorn(cost32.as_ref(), &uniform32, &uniform32, &cfg).unwrap();
            assert_rounds_to(r.plan.as_ref(), &best);
        }
    }
}

#[test]
fn tiny_epsilon_relative_to_the_costs_neither_underflows_nor_overflows() {
    // Costs up to 1000 with ε = 0.01: exp(-C / ε) is exp(-1e5), far below f64's range.
    for stream in 0..4 {
        let (cost, best) = planted_assignment(5, 1000.0, 100 + stream);
        let uniform = vec![0.2; 5];
        let r = sinkhorn(cost.as_ref(), &uniform, &uniform, &config(0.01)).unwrap();
        assert!(r.marginal_error <= 1e-6);
        assert_rounds_to(r.plan.as_ref(), &best);
    }
}

#[test]
fn the_paper_shape_matches_samples_to_members_evenly() {
    // Eq. 34-38: a batch of 256 transitions, 4 members, uniform marginals; each member receives a
    // quarter of the batch and p^ot(z|s, a) = γ / B(s, a) is a distribution per sample.
    let (batch, members) = (256, 4);
    let mut rng = Seeds::new(8).fork("ot-paper", 0);
    let cost = Mat::from_fn(batch, members, |_, _| uniform(&mut rng, 0.0f32, 4.0));
    let a = vec![1.0 / batch as f32; batch];
    let b = vec![1.0 / members as f32; members];
    let r = sinkhorn(cost.as_ref(), &a, &b, &SinkhornConfig::default()).unwrap();
    assert!(r.marginal_error <= 1e-6);
    for i in 0..batch {
        let p_ot: f32 = (0..members).map(|z| r.plan[(i, z)] * batch as f32).sum();
        assert!(
            (p_ot - 1.0).abs() < 1e-4,
            "p_ot of sample {i} sums to {p_ot}"
        );
    }
}

#[test]
fn zero_marginal_entries_get_zero_rows_and_columns() {
    let cost = Mat::from_fn(3, 3, |i, j| ((i + 2 * j) % 3) as f64);
    let a = [0.5, 0.0, 0.5];
    let b = [0.25, 0.75, 0.0];
    let r = sinkhorn(cost.as_ref(), &a, &b, &config(0.1)).unwrap();
    assert!(r.marginal_error <= 1e-6);
    for k in 0..3 {
        assert_eq!(r.plan[(1, k)], 0.0);
        assert_eq!(r.plan[(k, 2)], 0.0);
    }
}

#[test]
fn too_few_iterations_is_an_error() {
    let mut rng = Seeds::new(4).fork("ot-nonconv", 0);
    let cost = Mat::from_fn(4, 8, |_, _| uniform(&mut rng, 0.0, 1.0));
    // Marginals exact in f32 too, so that their totals agree to the last bit.
    let a = vec![0.25; 4];
    let b = vec![0.125; 8];
    for max_iterations in [0, 1] {
        for epsilon_scaling in [0.5, 1.0] {
            let cfg = SinkhornConfig {
                epsilon: 0.01,
                max_iterations,
                tolerance: 1e-12,
                epsilon_scaling,
            };
            match sinkhorn(cost.as_ref(), &a, &b, &cfg) {
                Err(Error::SinkhornNotConverged {
                    iterations,
                    marginal_error,
                    tolerance,
                }) => {
                    assert_eq!(iterations, max_iterations);
                    assert!(marginal_error > tolerance);
                    assert_eq!(tolerance, 1e-12);
                }
                other => panic!("expected SinkhornNotConverged, got {other:?}"),
            }
        }
    }
    // In f32 as well.
    let cost32 = Mat::from_fn(4, 8, |i, j| cost[(i, j)] as f32);
    let cfg = SinkhornConfig {
        epsilon: 0.01,
        max_iterations: 1,
        tolerance: 1e-12,
        ..SinkhornConfig::default()
    };
    let err = sinkhorn(cost32.as_ref(), &to_f32(&a), &to_f32(&b), &cfg).unwrap_err();
    assert!(
        matches!(err, Error::SinkhornNotConverged { iterations: 1, .. }),
        "{err}"
    );
}

#[test]
fn epsilon_scaling_changes_the_iterations_not_the_plan() {
    for stream in 0..4 {
        let (cost, best) = planted_assignment(5, 1.0, 200 + stream);
        let uniform = vec![0.2; 5];
        let scaled = config(0.05);
        let plain = SinkhornConfig {
            epsilon_scaling: 1.0,
            ..scaled
        };
        let r = sinkhorn(cost.as_ref(), &uniform, &uniform, &scaled).unwrap();
        let s = sinkhorn(cost.as_ref(), &uniform, &uniform, &plain).unwrap();
        for i in 0..5 {
            for j in 0..5 {
                assert!((r.plan[(i, j)] - s.plan[(i, j)]).abs() < 1e-6);
            }
        }
        assert_rounds_to(r.plan.as_ref(), &best);
    }
}

#[test]
fn bad_data_is_an_error() {
    let cost = Mat::from_fn(2, 2, |i, j| (i + j) as f64);
    let half = [0.5, 0.5];
    let cfg = SinkhornConfig::default();

    let mut nan_cost = cost.clone();
    nan_cost[(1, 0)] = f64::NAN;
    let err = sinkhorn(nan_cost.as_ref(), &half, &half, &cfg).unwrap_err();
    assert!(
        matches!(&err, Error::NonFinite { what } if what.contains("cost (1, 0)")),
        "{err}"
    );

    let err = sinkhorn(cost.as_ref(), &[0.5, f64::INFINITY], &half, &cfg).unwrap_err();
    assert!(
        matches!(&err, Error::NonFinite { what } if what.contains("row marginal a[1]")),
        "{err}"
    );

    // Totals 1 and 1.1: no plan meets both marginals.
    let err = sinkhorn(cost.as_ref(), &half, &[0.5, 0.6], &cfg).unwrap_err();
    match err {
        Error::SinkhornNotConverged {
            iterations: 0,
            marginal_error,
            ..
        } => {
            assert!((marginal_error - 0.1).abs() < 1e-12);
        }
        other => panic!("expected SinkhornNotConverged, got {other:?}"),
    }
}

#[test]
fn a_negative_or_massless_marginal_is_an_error_naming_it() {
    let cost = Mat::<f64>::zeros(2, 2);
    let cfg = SinkhornConfig::default();
    let err = sinkhorn(cost.as_ref(), &[1.5, -0.5], &[0.5, 0.5], &cfg).unwrap_err();
    assert!(
        matches!(err, midl_core::Error::InvalidInput { .. }),
        "{err:?}"
    );
    assert!(err.to_string().contains("[1] = -0.5 is negative"), "{err}");
    let err = sinkhorn(cost.as_ref(), &[0.5, 0.5], &[0.0, 0.0], &cfg).unwrap_err();
    assert!(err.to_string().contains("zero total mass"), "{err}");
}

#[test]
#[should_panic(expected = "the column marginal b has length 3")]
fn a_shape_mismatch_panics() {
    let cost = Mat::<f32>::zeros(2, 2);
    let _ = sinkhorn(
        cost.as_ref(),
        &[0.5, 0.5],
        &[0.3, 0.3, 0.4],
        &SinkhornConfig::default(),
    );
}

#[test]
#[should_panic(expected = "epsilon must be positive")]
fn a_zero_epsilon_panics() {
    let cfg = SinkhornConfig {
        epsilon: 0.0,
        ..SinkhornConfig::default()
    };
    let _ = Sinkhorn::new(2, 2, cfg);
}

#[test]
#[should_panic(expected = "epsilon_scaling must be in (0, 1]")]
fn an_epsilon_scaling_above_one_panics() {
    let cfg = SinkhornConfig {
        epsilon_scaling: 1.5,
        ..SinkhornConfig::default()
    };
    let _ = Sinkhorn::new(2, 2, cfg);
}

#[test]
fn a_solver_is_reusable_and_reports_its_potentials() {
    let (n, m) = (7, 3);
    let cfg = SinkhornConfig {
        epsilon: 0.05,
        ..SinkhornConfig::default()
    };
    let mut solver = Sinkhorn::new(n, m, cfg);
    assert_eq!(solver.shape(), (n, m));
    assert_eq!(solver.config(), &cfg);
    let mut plan = Mat::<f64>::zeros(n, m);
    let a = vec![1.0 / n as f64; n];
    let b = vec![1.0 / m as f64; m];
    let mut rng = Seeds::new(5).fork("ot-reuse", 0);
    for _ in 0..5 {
        let cost = Mat::from_fn(n, m, |_, _| uniform(&mut rng, 0.0, 2.0));
        let stats = solver.solve(cost.as_ref(), &a, &b, plan.as_mut()).unwrap();
        // The same plan as a fresh solve.
        let fresh = sinkhorn(cost.as_ref(), &a, &b, &cfg).unwrap();
        assert_eq!(stats.iterations, fresh.iterations);
        assert_eq!(plan, fresh.plan);
        // The plan is exp((f_i + g_j - C_ij) / ε).
        let (f, g) = solver.potentials();
        for i in 0..n {
            for j in 0..m {
                let p = ((f[i] + g[j] - cost[(i, j)]) / cfg.epsilon).exp();
                assert!((p - plan[(i, j)]).abs() <= 1e-15);
            }
        }
    }
}

#[test]
fn the_config_reads_from_json_with_defaults_and_rejects_unknown_keys() {
    let cfg: SinkhornConfig = serde_json::from_str(r#"{ "epsilon": 0.01 }"#).unwrap();
    assert_eq!(
        cfg,
        SinkhornConfig {
            epsilon: 0.01,
            ..SinkhornConfig::default()
        }
    );
    assert!(serde_json::from_str::<SinkhornConfig>(r#"{ "epsilonn": 0.01 }"#).is_err());
}
