//! Distributions: the mixture log-likelihood of Eq. 25 against its Jensen bound (Eq. 27), the
//! posterior of Eq. 30, naive and finite-difference references, and the samplers' statistics.

use midl_core::dist::{
    clipped_normal_noise, gaussian_log_prob, gaussian_log_prob_values, log_softmax_values,
    mixture_jensen_bound, mixture_log_likelihood, mixture_log_likelihood_values, posterior,
    sample_categorical, sample_categorical_logits,
};
use midl_core::rng::Seeds;
use midl_core::{Float, Mat, Tape, Var};
use proptest::collection::vec;
use proptest::prelude::*;

fn mat<T: Float>(n: usize, k: usize, v: &[T]) -> Mat<T> {
    assert_eq!(v.len(), n * k);
    Mat::from_fn(n, k, |i, j| v[i * k + j])
}

fn column<T: Float>(m: &Mat<T>) -> Vec<T> {
    assert_eq!(m.ncols(), 1);
    m.col_as_slice(0).to_vec()
}

/// Evaluates a mixture op on constant inputs and returns its `(n, 1)` values.
fn eval<T: Float>(f: fn(&mut Tape<T>, Var, Var) -> Var, log_q: &Mat<T>, logits: &Mat<T>) -> Vec<T> {
    let mut tape = Tape::new();
    let (a, b) = (
        tape.constant(log_q.as_ref()),
        tape.constant(logits.as_ref()),
    );
    let out = f(&mut tape, a, b);
    column(tape.value(out))
}

/// Gradients of `Σ_i w_i f(log_q, logits)_i` with respect to both inputs.
fn grads(
    f: fn(&mut Tape<f64>, Var, Var) -> Var,
    log_q: &Mat<f64>,
    logits: &Mat<f64>,
    w: &Mat<f64>,
) -> (Mat<f64>, Mat<f64>) {
    let mut tape = Tape::new();
    let (a, b) = (tape.input(log_q.as_ref()), tape.input(logits.as_ref()));
    let out = f(&mut tape, a, b);
    tape.backward_with(out, w.as_ref());
    (tape.grad(a).unwrap().clone(), tape.grad(b).unwrap().clone())
}

fn weighted_sum(values: &[f64], w: &Mat<f64>) -> f64 {
    values
        .iter()
        .zip(w.col_as_slice(0))
        .map(|(v, w)| v * w)
        .sum()
}

/// Central finite differences of `Σ_i w_i f(log_q, logits)_i`, entry by entry, against the tape.
fn check_finite_differences(
    f: fn(&mut Tape<f64>, Var, Var) -> Var,
    log_q: &Mat<f64>,
    logits: &Mat<f64>,
    w: &Mat<f64>,
) -> Result<(), TestCaseError> {
    let (g_q, g_l) = grads(f, log_q, logits, w);
    for (which, analytic) in [(0, &g_q), (1, &g_l)] {
        for i in 0..log_q.nrows() {
            for j in 0..log_q.ncols() {
                let (mut a, mut b) = (log_q.clone(), logits.clone());
                let x = if which == 0 { &mut a } else { &mut b };
                let x0 = x[(i, j)];
                let h = 1e-5 * x0.abs().max(1.0);
                x[(i, j)] = x0 + h;
                let plus = weighted_sum(&eval(f, &a, &b), w);
                let x = if which == 0 { &mut a } else { &mut b };
                x[(i, j)] = x0 - h;
                let minus = weighted_sum(&eval(f, &a, &b), w);
                let fd = (plus - minus) / (2.0 * h);
                let an = analytic[(i, j)];
                prop_assert!(
                    (fd - an).abs() <= 1e-6 * (1.0 + an.abs()),
                    "input {which} entry ({i}, {j}): tape {an}, finite difference {fd}"
                );
            }
        }
    }
    Ok(())
}

fn close(a: f64, b: f64, rel: f64) -> bool {
    (a - b).abs() <= rel * (1.0 + a.abs().max(b.abs()))
}

/// `(n, K, log_q, logits)` with log-densities in `lo..hi` and logits in `-5..5`.
fn mixture_inputs(lo: f64, hi: f64) -> impl Strategy<Value = (Mat<f64>, Mat<f64>)> {
    (1usize..5, 1usize..6).prop_flat_map(move |(n, k)| {
        (vec(lo..hi, n * k), vec(-5.0..5.0f64, n * k))
            .prop_map(move |(q, l)| (mat(n, k, &q), mat(n, k, &l)))
    })
}

/// Like [`mixture_inputs`], with log-densities mixing ±1e30 and moderate values.
fn extreme_inputs() -> impl Strategy<Value = (Mat<f64>, Mat<f64>)> {
    let entry = prop_oneof![Just(1e30), Just(-1e30), -1e30..1e30f64, -10.0..10.0f64];
    (1usize..5, 1usize..6).prop_flat_map(move |(n, k)| {
        (vec(entry.clone(), n * k), vec(-5.0..5.0f64, n * k))
            .prop_map(move |(q, l)| (mat(n, k, &q), mat(n, k, &l)))
    })
}

/// Log-densities with a large common offset per row (`c + small`, with `c` up to ±1e30).
fn offset_inputs() -> impl Strategy<Value = (Mat<f64>, Mat<f64>)> {
    (1usize..5, 1usize..6).prop_flat_map(move |(n, k)| {
        (
            vec(-1e30..1e30f64, n),
            vec(-5.0..5.0f64, n * k),
            vec(-5.0..5.0f64, n * k),
        )
            .prop_map(move |(c, q, l)| {
                (
                    Mat::from_fn(n, k, |i, j| c[i] + q[i * k + j]),
                    mat(n, k, &l),
                )
            })
    })
}

fn row_weights(n: usize) -> impl Strategy<Value = Mat<f64>> {
    vec(-2.0..2.0f64, n).prop_map(move |w| mat(n, 1, &w))
}

proptest! {
    #[test]
    fn mixture_log_likelihood_shifts_with_the_log_densities(
        (log_q, logits) in mixture_inputs(-50.0, 50.0),
        c in -1e3..1e3f64,
    ) {
        let shifted = Mat::from_fn(log_q.nrows(), log_q.ncols(), |i, j| log_q[(i, j)] + c);
        let base = eval(mixture_log_likelihood, &log_q, &logits);
        let moved = eval(mixture_log_likelihood, &shifted, &logits);
        let mut prior = Mat::new();
        log_softmax_values(logits.as_ref(), &mut prior);
        let mut fused = vec![0.0; log_q.nrows()];
        mixture_log_likelihood_values(shifted.as_ref(), prior.as_ref(), &mut fused);
        for i in 0..base.len() {
            prop_assert!(close(moved[i], base[i] + c, 1e-12), "row {i}: {} vs {} + {c}", moved[i], base[i]);
            prop_assert!(close(fused[i], base[i] + c, 1e-12), "row {i}: fused {} vs {} + {c}", fused[i], base[i]);
        }
    }

    #[test]
    fn mixture_log_likelihood_is_finite_at_1e30((log_q, logits) in extreme_inputs()) {
        let n = log_q.nrows();
        let ll = eval(mixture_log_likelihood, &log_q, &logits);
        let bound = eval(mixture_jensen_bound, &log_q, &logits);
        let (g_q, g_l) = grads(mixture_log_likelihood, &log_q, &logits, &Mat::ones(n, 1));
        let mut prior = Mat::new();
        log_softmax_values(logits.as_ref(), &mut prior);
        let mut fused = vec![0.0; n];
        mixture_log_likelihood_values(log_q.as_ref(), prior.as_ref(), &mut fused);
        let mut post = Mat::new();
        posterior(log_q.as_ref(), prior.as_ref(), &mut post);
        for i in 0..n {
            prop_assert!(ll[i].is_finite() && fused[i].is_finite() && bound[i].is_finite(), "row {i}: {} {} {}", ll[i], fused[i], bound[i]);
            // Eq. 27 holds at this scale too, up to rounding relative to the magnitude.
            prop_assert!(ll[i] >= bound[i] - 1e-12 * bound[i].abs(), "row {i}: {} < {}", ll[i], bound[i]);
            let s: f64 = (0..log_q.ncols()).map(|k| post[(i, k)]).sum();
            prop_assert!(close(s, 1.0, 1e-12), "posterior row {i} sums to {s}");
            for k in 0..log_q.ncols() {
                prop_assert!(g_q[(i, k)].is_finite() && g_l[(i, k)].is_finite());
            }
        }
    }

    #[test]
    fn mixture_log_likelihood_is_never_below_its_jensen_bound((log_q, logits) in mixture_inputs(-100.0, 100.0)) {
        let ll = eval(mixture_log_likelihood, &log_q, &logits);
        let bound = eval(mixture_jensen_bound, &log_q, &logits);
        for i in 0..ll.len() {
            prop_assert!(ll[i] >= bound[i] - 1e-12 * (1.0 + bound[i].abs()), "row {i}: {} < {}", ll[i], bound[i]);
        }
    }

    #[test]
    fn mixture_log_likelihood_matches_the_naive_formula((log_q, logits) in mixture_inputs(-30.0, 30.0)) {
        let ll = eval(mixture_log_likelihood, &log_q, &logits);
        let bound = eval(mixture_jensen_bound, &log_q, &logits);
        for i in 0..log_q.nrows() {
            let k = log_q.ncols();
            let z: f64 = (0..k).map(|j| logits[(i, j)].exp()).sum();
            let p = |j: usize| logits[(i, j)].exp() / z;
            let naive = (0..k).map(|j| log_q[(i, j)].exp() * p(j)).sum::<f64>().ln();
            let naive_bound: f64 = (0..k).map(|j| p(j) * log_q[(i, j)]).sum();
            prop_assert!(close(ll[i], naive, 1e-12), "row {i}: {} vs naive {naive}", ll[i]);
            prop_assert!(close(bound[i], naive_bound, 1e-12), "row {i}: {} vs naive {naive_bound}", bound[i]);
        }
    }

    #[test]
    fn gate_gradient_is_posterior_minus_prior(
        (log_q, logits) in prop_oneof![mixture_inputs(-50.0, 50.0), extreme_inputs(), offset_inputs()]
    ) {
        let (n, k) = (log_q.nrows(), log_q.ncols());
        let (g_q, g_l) = grads(mixture_log_likelihood, &log_q, &logits, &Mat::ones(n, 1));
        let mut prior = Mat::new();
        log_softmax_values(logits.as_ref(), &mut prior);
        let mut post = Mat::new();
        posterior(log_q.as_ref(), prior.as_ref(), &mut post);
        for i in 0..n {
            let mut total = 0.0;
            for j in 0..k {
                let r = post[(i, j)];
                prop_assert!(r >= 0.0, "negative responsibility {r}");
                total += r;
                prop_assert!(close(g_l[(i, j)], r - prior[(i, j)].exp(), 1e-12), "logit ({i}, {j}): {} vs {}", g_l[(i, j)], r - prior[(i, j)].exp());
                // The gradient with respect to a member's log-density is its responsibility.
                prop_assert!(close(g_q[(i, j)], r, 1e-12), "log_q ({i}, {j}): {} vs {r}", g_q[(i, j)]);
            }
            prop_assert!(close(total, 1.0, 1e-12), "responsibilities of row {i} sum to {total}");
        }
    }

    #[test]
    fn fused_values_equal_the_tape_composition((log_q, logits) in mixture_inputs(-1e3, 1e3)) {
        let ll = eval(mixture_log_likelihood, &log_q, &logits);
        let mut prior = Mat::new();
        log_softmax_values(logits.as_ref(), &mut prior);
        let mut tape = Tape::new();
        let l = tape.constant(logits.as_ref());
        let tape_prior = tape.log_softmax(l);
        let mut fused = vec![0.0; log_q.nrows()];
        mixture_log_likelihood_values(log_q.as_ref(), prior.as_ref(), &mut fused);
        for i in 0..log_q.nrows() {
            prop_assert!(close(fused[i], ll[i], 1e-14), "row {i}: fused {} vs tape {}", fused[i], ll[i]);
            for j in 0..log_q.ncols() {
                prop_assert!(close(prior[(i, j)], tape.value(tape_prior)[(i, j)], 1e-14));
            }
        }
    }

    #[test]
    fn mixture_log_likelihood_passes_finite_differences(
        (log_q, logits, w) in mixture_inputs(-50.0, 50.0)
            .prop_flat_map(|(q, l)| { let n = q.nrows(); (Just(q), Just(l), row_weights(n)) })
    ) {
        check_finite_differences(mixture_log_likelihood, &log_q, &logits, &w)?;
    }

    #[test]
    fn jensen_bound_passes_finite_differences(
        (log_q, logits, w) in mixture_inputs(-50.0, 50.0)
            .prop_flat_map(|(q, l)| { let n = q.nrows(); (Just(q), Just(l), row_weights(n)) })
    ) {
        check_finite_differences(mixture_jensen_bound, &log_q, &logits, &w)?;
    }

    #[test]
    fn gaussian_log_prob_matches_the_density_and_its_gradients(
        (mean, x, w) in (1usize..5, 0usize..5).prop_flat_map(|(n, d)| (
            vec(-3.0..3.0f64, n * d).prop_map(move |v| mat(n, d, &v)),
            vec(-3.0..3.0f64, n * d).prop_map(move |v| mat(n, d, &v)),
            row_weights(n),
        )),
        sigma in 0.1..3.0f64,
    ) {
        let (n, d) = (mean.nrows(), mean.ncols());
        let value = |mean: &Mat<f64>, x: &Mat<f64>| {
            let mut tape = Tape::new();
            let (m, xv) = (tape.constant(mean.as_ref()), tape.constant(x.as_ref()));
            let out = gaussian_log_prob(&mut tape, m, xv, sigma);
            column(tape.value(out))
        };
        let tape_values = value(&mean, &x);
        let mut fused = vec![0.0; n];
        gaussian_log_prob_values(mean.as_ref(), x.as_ref(), sigma, &mut fused);
        for i in 0..n {
            // The product of one-dimensional normal densities. Where `exp(−z²/2)` would be
            // subnormal (|z| ≳ 37.6: σ = 0.116 and |x − μ| = 4.4 gave 1e-312, whose log is
            // off by 1.5e-12 relative), the reference takes the density's log directly.
            let naive: f64 = (0..d)
                .map(|j| {
                    let z = (x[(i, j)] - mean[(i, j)]) / sigma;
                    let norm = sigma * (2.0 * std::f64::consts::PI).sqrt();
                    let density = (-0.5 * z * z).exp();
                    if density.is_normal() {
                        (density / norm).ln()
                    } else {
                        -0.5 * z * z - norm.ln()
                    }
                })
                .sum();
            prop_assert!(close(tape_values[i], naive, 1e-12), "row {i}: {} vs {naive}", tape_values[i]);
            prop_assert!(close(fused[i], naive, 1e-12), "row {i}: fused {} vs {naive}", fused[i]);
        }
        let mut tape = Tape::new();
        let (m, xv) = (tape.input(mean.as_ref()), tape.input(x.as_ref()));
        let out = gaussian_log_prob(&mut tape, m, xv, sigma);
        tape.backward_with(out, w.as_ref());
        let (g_m, g_x) = (tape.grad(m).unwrap(), tape.grad(xv).unwrap());
        for i in 0..n {
            for j in 0..d {
                let h = 1e-5;
                let (mut up, mut down) = (x.clone(), x.clone());
                up[(i, j)] += h;
                down[(i, j)] -= h;
                let fd = (weighted_sum(&value(&mean, &up), &w) - weighted_sum(&value(&mean, &down), &w)) / (2.0 * h);
                prop_assert!((fd - g_x[(i, j)]).abs() <= 1e-6 * (1.0 + fd.abs()), "x ({i}, {j}): {} vs {fd}", g_x[(i, j)]);
                prop_assert!(close(g_m[(i, j)], -g_x[(i, j)], 1e-12));
            }
        }
    }
}

#[test]
fn f32_mixture_is_finite_at_1e30() {
    let log_q = mat(2, 3, &[1e30f32, -1e30, 0.0, -1e30, -1e30, -1e30]);
    let logits = mat(2, 3, &[0.0f32, 1.0, -1.0, 2.0, 0.0, 0.0]);
    let ll = eval(mixture_log_likelihood, &log_q, &logits);
    let bound = eval(mixture_jensen_bound, &log_q, &logits);
    assert!(
        ll.iter().chain(&bound).all(|v| v.is_finite()),
        "{ll:?} {bound:?}"
    );
    let mut prior = Mat::new();
    log_softmax_values(logits.as_ref(), &mut prior);
    let mut fused = [0.0f32; 2];
    mixture_log_likelihood_values(log_q.as_ref(), prior.as_ref(), &mut fused);
    assert_eq!(fused[0], 1e30);
    assert!(
        (fused[1] + 1e30).abs() <= 1e30 * f32::EPSILON,
        "{}",
        fused[1]
    );
}

#[test]
fn a_row_no_member_explains_has_likelihood_minus_infinity() {
    let log_q = mat(1, 2, &[f64::NEG_INFINITY, f64::NEG_INFINITY]);
    let prior = mat(1, 2, &[0.5f64.ln(), 0.5f64.ln()]);
    let mut out = [0.0];
    mixture_log_likelihood_values(log_q.as_ref(), prior.as_ref(), &mut out);
    assert_eq!(out[0], f64::NEG_INFINITY);
    let mut post = Mat::new();
    posterior(log_q.as_ref(), prior.as_ref(), &mut post);
    assert!(post[(0, 0)].is_nan() && post[(0, 1)].is_nan());
}

#[test]
fn the_prior_survives_log_densities_of_large_magnitude() {
    // Two equally likely members at log-density 1e30, where ln 0.9 is far below one ulp: the
    // posterior is the prior, and the likelihood's gradients are the responsibilities.
    let log_q = mat(1, 2, &[1e30f64, 1e30]);
    let logits = mat(1, 2, &[0.9f64.ln(), 0.1f64.ln()]);
    let mut prior = Mat::new();
    log_softmax_values(logits.as_ref(), &mut prior);
    let mut post = Mat::new();
    posterior(log_q.as_ref(), prior.as_ref(), &mut post);
    assert!(
        (post[(0, 0)] - 0.9).abs() < 1e-15 && (post[(0, 1)] - 0.1).abs() < 1e-15,
        "{post:?}"
    );
    let (g_q, g_l) = grads(mixture_log_likelihood, &log_q, &logits, &Mat::ones(1, 1));
    assert!(
        (g_q[(0, 0)] - 0.9).abs() < 1e-15 && (g_q[(0, 1)] - 0.1).abs() < 1e-15,
        "{g_q:?}"
    );
    assert!(
        g_l[(0, 0)].abs() < 1e-15 && g_l[(0, 1)].abs() < 1e-15,
        "{g_l:?}"
    );

    // The same in f32 at a magnitude a badly initialised model reaches: log-densities near
    // -1e7 (one ulp is 1) that differ by 2.
    let log_q = mat(1, 2, &[-1.0e7f32, -1.0e7 - 2.0]);
    let logits = mat(1, 2, &[0.0f32, 0.0]);
    let mut tape = Tape::new();
    let (a, b) = (tape.input(log_q.as_ref()), tape.input(logits.as_ref()));
    let out = mixture_log_likelihood(&mut tape, a, b);
    tape.backward_with(out, Mat::ones(1, 1).as_ref());
    let r = 1.0 / (1.0 + (-2.0f64).exp());
    let g = tape.grad(a).unwrap();
    assert!(
        (g[(0, 0)] as f64 - r).abs() < 1e-6 && (g[(0, 1)] as f64 - (1.0 - r)).abs() < 1e-6,
        "{g:?}"
    );
}

#[test]
fn posterior_matches_bayes_rule_by_hand() {
    // Two members with densities 0.2 and 0.6 and prior 0.5 each: posterior 0.25 and 0.75.
    let log_q = mat(1, 2, &[0.2f64.ln(), 0.6f64.ln()]);
    let prior = mat(1, 2, &[0.5f64.ln(), 0.5f64.ln()]);
    let mut post = Mat::new();
    posterior(log_q.as_ref(), prior.as_ref(), &mut post);
    assert!((post[(0, 0)] - 0.25).abs() < 1e-15 && (post[(0, 1)] - 0.75).abs() < 1e-15);
    let mut ll = [0.0];
    mixture_log_likelihood_values(log_q.as_ref(), prior.as_ref(), &mut ll);
    assert!((ll[0] - 0.4f64.ln()).abs() < 1e-15);
}

/// Pearson's statistic of observed counts against expected probabilities (positive ones).
fn chi_square(counts: &[usize], probs: &[f64], draws: usize) -> f64 {
    counts
        .iter()
        .zip(probs)
        .filter(|(_, &p)| p > 0.0)
        .map(|(&c, &p)| {
            let e = p * draws as f64;
            (c as f64 - e).powi(2) / e
        })
        .sum()
}

#[test]
fn categorical_frequencies_match_the_probabilities() {
    let probs = [0.1, 0.2, 0.3, 0.0, 0.05, 0.35];
    let probs32: Vec<f32> = probs.iter().map(|&p| p as f32).collect();
    let logits: Vec<f64> = probs.iter().map(|&p: &f64| p.ln() + 3.0).collect();
    let draws = 200_000;
    for how in 0..3 {
        let mut rng = Seeds::new(11).fork("categorical", how);
        let mut counts = [0usize; 6];
        for _ in 0..draws {
            let k = match how {
                0 => sample_categorical(&mut rng, &probs),
                1 => sample_categorical(&mut rng, &probs32),
                _ => sample_categorical_logits(&mut rng, &logits),
            };
            counts[k] += 1;
        }
        assert_eq!(counts[3], 0, "an index of probability zero was drawn");
        // Five categories of positive weight: four degrees of freedom, whose chi-square
        // exceeds 23.5 with probability 1e-4.
        let stat = chi_square(&counts, &probs, draws);
        assert!(
            stat < 23.5,
            "sampler {how}: chi-square {stat} for counts {counts:?}"
        );
    }
}

#[test]
fn categorical_accepts_unnormalised_weights_and_masked_logits() {
    let mut rng = Seeds::new(3).fork("categorical", 0);
    for _ in 0..1000 {
        assert_eq!(sample_categorical(&mut rng, &[0.0, 7.0, 0.0]), 1);
        assert_eq!(
            sample_categorical_logits(&mut rng, &[f64::NEG_INFINITY, 1e300, f64::NEG_INFINITY]),
            1
        );
        assert_ne!(
            sample_categorical_logits(&mut rng, &[0.0, f64::NEG_INFINITY, -1.0]),
            1
        );
    }
}

#[test]
#[should_panic(expected = "probability 1 is NaN")]
fn categorical_rejects_nan() {
    sample_categorical(&mut Seeds::new(0).fork("c", 0), &[0.5, f64::NAN]);
}

#[test]
#[should_panic(expected = "sum to 0")]
fn categorical_rejects_all_zero_weights() {
    sample_categorical(&mut Seeds::new(0).fork("c", 0), &[0.0f32, 0.0]);
}

#[test]
fn clipped_noise_never_exceeds_the_clip() {
    let mut rng = Seeds::new(5).fork("noise", 0);
    let mut out = vec![0.0f32; 100_001];
    clipped_normal_noise(&mut out, 1.0, 0.3, &mut rng);
    assert!(
        out.iter().all(|x| x.abs() <= 0.3),
        "a value exceeds the clip"
    );
    // P(|ε| > 0.3) = 0.7642 for a standard normal; those draws sit exactly on the clip.
    let at_clip = out.iter().filter(|x| x.abs() == 0.3).count() as f64 / out.len() as f64;
    assert!(
        (at_clip - 0.7642).abs() < 0.01,
        "{at_clip} of the values sit on the clip"
    );
}

#[test]
fn clipped_noise_has_the_requested_std_when_the_clip_is_large() {
    let mut rng = Seeds::new(5).fork("noise", 1);
    let mut out = vec![0.0f64; 200_000];
    clipped_normal_noise(&mut out, 0.5, f64::INFINITY, &mut rng);
    let n = out.len() as f64;
    let mean = out.iter().sum::<f64>() / n;
    let std = (out.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
    // Standard errors: 0.5/√n ≈ 0.0011 for the mean, 0.5/√(2n) ≈ 0.0008 for the std.
    assert!(mean.abs() < 0.006, "mean {mean}");
    assert!((std - 0.5).abs() < 0.005, "std {std}");

    let mut again = vec![0.0f64; 200_000];
    clipped_normal_noise(&mut again, 0.5, 10.0, &mut Seeds::new(5).fork("noise", 1));
    assert_eq!(
        out, again,
        "a large finite clip changes nothing, and the seed fixes the values"
    );
}

#[test]
fn zero_std_gives_zero_noise() {
    let mut out = [1.0f32; 7];
    clipped_normal_noise(&mut out, 0.0, 0.3, &mut Seeds::new(1).fork("noise", 0));
    assert!(out.iter().all(|&x| x == 0.0));
}
