//! Distributions and stable reductions: the fixed-variance Gaussian of the dynamics members,
//! the gated mixture over members (paper Eq. 21, 25), its Jensen lower bound (Eq. 27), the
//! posterior over members (Eq. 30), and the noise and categorical samplers of the agents.
//!
//! Every quantity comes twice where both are needed:
//!
//! - on the [`Tape`], differentiable, built from the tape's primitives ([`gaussian_log_prob`],
//!   [`mixture_log_likelihood`], [`mixture_jensen_bound`]);
//! - tape-free, writing into caller-owned buffers and allocating nothing, for values only (the
//!   intrinsic reward of Eq. 8 needs `log q(s'|s,a)` for every transition of a batch, with no
//!   gradient): [`gaussian_log_prob_values`], [`log_softmax_values`],
//!   [`mixture_log_likelihood_values`], [`posterior`].
//!
//! Shapes follow the crate's convention: rows are the batch, columns are features, or the
//! `K = |Z|` mixture members. A shape mismatch is a programming error and panics.
//!
//! ```
//! use midl_core::dist::{mixture_log_likelihood, mixture_jensen_bound};
//! use midl_core::{Mat, Tape};
//!
//! let mut tape = Tape::<f64>::new();
//! // One transition, two members: log q(s'|s,a,z) and the gate's logits for q(z|s,a).
//! let log_q = tape.input(Mat::from_fn(1, 2, |_, k| [-1.0, -3.0][k]).as_ref());
//! let logits = tape.input(Mat::from_fn(1, 2, |_, k| [0.0, 0.5][k]).as_ref());
//! let ll = mixture_log_likelihood(&mut tape, log_q, logits);
//! let bound = mixture_jensen_bound(&mut tape, log_q, logits);
//! // Eq. 27: the bound never exceeds the log-likelihood of Eq. 25.
//! assert!(tape.value(bound)[(0, 0)] <= tape.value(ll)[(0, 0)]);
//! ```

use faer::{Mat, MatRef};
use rand::RngCore;

use crate::rng::{fill_normal, unit_f64};
use crate::{Float, Tape, Var};

/// `ln √(2π)`, the per-dimension normalising constant of a standard normal density.
const LN_SQRT_2PI: f64 = 0.918_938_533_204_672_7;

/// The additive constant `−d (ln σ + ln √(2π))` of a `d`-dimensional Gaussian with covariance
/// `σ² I`, computed in `f64`.
fn gaussian_log_norm(d: usize, sigma: f64) -> f64 {
    -(d as f64) * (sigma.ln() + LN_SQRT_2PI)
}

#[track_caller]
fn check_sigma<T: Float>(sigma: T) {
    assert!(
        sigma.is_finite() && sigma > T::ZERO,
        "Gaussian standard deviation must be finite and positive, got {sigma}"
    );
}

// -------------------------------------------------------------------- on the tape

/// Log-density of a diagonal Gaussian with fixed standard deviation `sigma` in every
/// dimension, the form of each dynamics member `q_θ(s'|s,a,z)` (paper F.2):
///
/// `log N(x; μ, σ² I) = −‖x − μ‖² / (2σ²) − d ln σ − (d/2) ln 2π`,
///
/// with the full normalising constant, so that values are comparable across dimensions and
/// with other densities. Up to that constant and the scale `1/(2σ²)`, it is the negative squared
/// error of Eq. 26 and 28.
///
/// `mean, x: (n, d) -> (n, 1)`. Differentiable in both `mean` and `x`.
///
/// # Panics
/// If the shapes differ, or `sigma` is not finite and positive.
#[track_caller]
pub fn gaussian_log_prob<T: Float>(tape: &mut Tape<T>, mean: Var, x: Var, sigma: T) -> Var {
    let (n, d) = tape.shape(mean);
    assert_eq!(
        tape.shape(x),
        (n, d),
        "gaussian_log_prob: mean and x must have the same shape"
    );
    check_sigma(sigma);
    let s = sigma.to_f64();
    let diff = tape.sub(x, mean);
    let sq = tape.square(diff);
    let ss = tape.row_sum(sq);
    let scaled = tape.scale(ss, T::of(-0.5 / (s * s)));
    tape.add_scalar(scaled, T::of(gaussian_log_norm(d, s)))
}

/// Log-likelihood of the gated mixture, paper Eq. 21 computed as Eq. 25:
///
/// `log q_{θ,ψ}(s'|s,a) = logsumexp_z (log q_θ(s'|s,a,z) + log q_ψ(z|s,a))`,
///
/// where `log q_ψ(z|s,a) = log_softmax(gate_logits)`. Never forms a density itself, so it is
/// finite for log-densities of any finite magnitude (±1e30 included). Each row is first shifted
/// by a constant near its largest log-density (and shifted back after the sum), so that the
/// log-prior is not lost to rounding next to log-densities of large magnitude, as it would be
/// in `log_q + log_prior` directly (at `−1e7` in `f32` one ulp is 1), and the gradients stay
/// exact there.
///
/// `log_q: (n, K)` holds the member log-densities `log q_θ(s'|s,a,z)`, `gate_logits: (n, K)`
/// the gate's unnormalised logits; the result is `(n, 1)`. Differentiable in both; the gradient
/// with respect to `log_q` is the posterior of Eq. 30, and with respect to the logits the
/// posterior minus the prior.
///
/// # Panics
/// If the shapes differ or `K = 0`.
#[track_caller]
pub fn mixture_log_likelihood<T: Float>(tape: &mut Tape<T>, log_q: Var, gate_logits: Var) -> Var {
    check_mixture_shapes(tape, log_q, gate_logits, "mixture_log_likelihood");
    let c = row_shift(tape, log_q);
    let shifted = tape.sub(log_q, c);
    let log_prior = tape.log_softmax(gate_logits);
    let joint = tape.add(shifted, log_prior);
    let lse = tape.logsumexp(joint);
    tape.add(lse, c)
}

/// Jensen lower bound of the mixture log-likelihood, the objective of paper Eq. 27:
///
/// `Σ_z q_ψ(z|s,a) log q_θ(s'|s,a,z) ≤ log Σ_z q_ψ(z|s,a) q_θ(s'|s,a,z)`,
///
/// with `q_ψ(z|s,a) = softmax(gate_logits)`. With fixed-variance Gaussian members it is, up to
/// constants, the gate-weighted squared error of Eq. 28.
///
/// `log_q, gate_logits: (n, K) -> (n, 1)`. Differentiable in both. A log-density of `−∞` makes
/// the bound `−∞` where its member has positive weight, and NaN where the weight underflows to
/// zero (`0 · −∞`); pass finite log-densities.
///
/// # Panics
/// If the shapes differ or `K = 0`.
#[track_caller]
pub fn mixture_jensen_bound<T: Float>(tape: &mut Tape<T>, log_q: Var, gate_logits: Var) -> Var {
    check_mixture_shapes(tape, log_q, gate_logits, "mixture_jensen_bound");
    // Σ_z q(z) (log q(x|z) − c) + c, equal since Σ_z q(z) = 1; the shift keeps the products,
    // and the softmax gradient that takes their differences, at a moderate magnitude.
    let c = row_shift(tape, log_q);
    let shifted = tape.sub(log_q, c);
    let prior = tape.softmax(gate_logits);
    let weighted = tape.mul(prior, shifted);
    let bound = tape.row_sum(weighted);
    tape.add(bound, c)
}

/// A per-row constant `c: (n, 1)` near the largest entry of `log_q: (n, K)`, with no gradient:
/// `logsumexp(log_q)`, which lies within `ln K` above the row maximum, clamped to the finite
/// range so that a row of `±∞` keeps its infinity through `(log_q − c) + c`.
///
/// Subtracting it before the prior is added keeps the log-prior from being absorbed by
/// log-densities of large magnitude (at `1e30`, `ln 0.5` is far below one ulp), and keeps the
/// gradients `e^{x − logsumexp}` exact there.
fn row_shift<T: Float>(tape: &mut Tape<T>, log_q: Var) -> Var {
    let fixed = tape.stop_grad(log_q);
    let lse = tape.logsumexp(fixed);
    let big = largest_finite::<T>();
    tape.clamp(lse, -big, big)
}

/// The largest finite value of `T` (`f64::MAX` or `f32::MAX`).
fn largest_finite<T: Float>() -> T {
    let wide = T::of(f64::MAX);
    if wide.is_finite() {
        wide
    } else {
        T::of(f32::MAX as f64)
    }
}

#[track_caller]
fn check_mixture_shapes<T: Float>(tape: &Tape<T>, log_q: Var, gate_logits: Var, what: &str) {
    let (n, k) = tape.shape(log_q);
    assert_eq!(
        tape.shape(gate_logits),
        (n, k),
        "{what}: log_q and gate_logits must both be (batch, members)"
    );
    assert!(k > 0, "{what}: a mixture needs at least one member");
}

// -------------------------------------------------------------------- tape-free values

/// Tape-free [`gaussian_log_prob`]: `out[i] = log N(x_i; μ_i, σ² I)` for each row `i`.
///
/// `mean, x: (n, d)`, `out: n` values (for instance one column of an `(n, K)` matrix of member
/// log-densities, through `Mat::col_as_slice_mut`). Allocates nothing.
///
/// # Panics
/// If the shapes differ, `out.len() != n`, or `sigma` is not finite and positive.
#[track_caller]
pub fn gaussian_log_prob_values<T: Float>(
    mean: MatRef<'_, T>,
    x: MatRef<'_, T>,
    sigma: T,
    out: &mut [T],
) {
    let (n, d) = (mean.nrows(), mean.ncols());
    assert_eq!(
        (x.nrows(), x.ncols()),
        (n, d),
        "gaussian_log_prob_values: mean and x must have the same shape"
    );
    assert_eq!(
        out.len(),
        n,
        "gaussian_log_prob_values: out must have one entry per row"
    );
    check_sigma(sigma);
    let s = sigma.to_f64();
    let (scale, norm) = (T::of(-0.5 / (s * s)), T::of(gaussian_log_norm(d, s)));
    out.fill(T::ZERO);
    // Column by column, so that column-major inputs are read contiguously.
    for j in 0..d {
        for (i, o) in out.iter_mut().enumerate() {
            let e = x[(i, j)] - mean[(i, j)];
            *o += e * e;
        }
    }
    out.iter_mut().for_each(|o| *o = *o * scale + norm);
}

/// The shift that makes `e^{v − shift}` safe for a row: its maximum when that is finite, else 0
/// (with a shift of 0 a row of `−∞` sums to 0 and one holding `+∞` to `+∞`, rather than NaN).
/// NaN entries are skipped here and propagate through the sums that follow.
#[inline]
fn row_max_or_zero<T: Float>(k: usize, v: impl Fn(usize) -> T) -> T {
    let mut m = -T::infinity();
    for c in 0..k {
        let x = v(c);
        if x > m {
            m = x;
        }
    }
    if m.is_finite() {
        m
    } else {
        T::ZERO
    }
}

/// `log Σ_k e^{v_k}` over the entries of one row, shifted by the row maximum so that no
/// exponential overflows. A row that is `−∞` everywhere gives `−∞`, one with a `+∞` gives `+∞`,
/// and a NaN anywhere gives NaN.
#[inline]
fn row_logsumexp<T: Float>(k: usize, v: impl Fn(usize) -> T) -> T {
    let m = row_max_or_zero(k, &v);
    let mut s = T::ZERO;
    for c in 0..k {
        s += (v(c) - m).exp();
    }
    s.ln() + m
}

/// Tape-free log-softmax over the columns of each row: `out = logits − logsumexp(logits)`, the
/// log-prior `log q_ψ(z|s,a)` that [`mixture_log_likelihood_values`] and [`posterior`] take.
///
/// `logits: (n, K)`; `out` is resized to `(n, K)` (no allocation when it has that shape already).
/// A row that is `−∞` everywhere has no softmax and comes out NaN, as on the tape.
pub fn log_softmax_values<T: Float>(logits: MatRef<'_, T>, out: &mut Mat<T>) {
    let (n, k) = (logits.nrows(), logits.ncols());
    out.resize_with(n, k, |_, _| T::ZERO);
    for i in 0..n {
        let m = row_max_or_zero(k, |c| logits[(i, c)]);
        let log_s = row_logsumexp(k, |c| logits[(i, c)] - m);
        for c in 0..k {
            out[(i, c)] = (logits[(i, c)] - m) - log_s;
        }
    }
}

/// Tape-free, fused mixture log-likelihood of paper Eq. 25, for values only (the
/// `log q_{θ,ψ}(s'|s,a)` term of the intrinsic reward, Eq. 8):
///
/// `out[i] = logsumexp_z (log_q[i, z] + log_prior[i, z])`.
///
/// `log_q: (n, K)` holds the member log-densities; `log_prior: (n, K)` the gate's
/// log-probabilities `log q_ψ(z|s,a)`, already normalised (each row's exponentials sum to one,
/// as [`log_softmax_values`] gives); `out: n` values. Stable for any magnitude: each row is
/// shifted by its maximum before exponentiating. Allocates nothing.
///
/// Equals [`mixture_log_likelihood`] with `gate_logits` whose log-softmax is `log_prior`.
///
/// # Panics
/// If the shapes differ, `K = 0`, or `out.len() != n`.
#[track_caller]
pub fn mixture_log_likelihood_values<T: Float>(
    log_q: MatRef<'_, T>,
    log_prior: MatRef<'_, T>,
    out: &mut [T],
) {
    let (n, k) = check_value_shapes(log_q, log_prior, "mixture_log_likelihood_values");
    assert_eq!(
        out.len(),
        n,
        "mixture_log_likelihood_values: out must have one entry per row"
    );
    for (i, o) in out.iter_mut().enumerate() {
        // Densities first relative to their largest, so that the prior is not absorbed by
        // log-densities of large magnitude; then the usual max-shifted sum.
        let c = row_max_or_zero(k, |z| log_q[(i, z)]);
        *o = row_logsumexp(k, |z| (log_q[(i, z)] - c) + log_prior[(i, z)]) + c;
    }
}

/// Responsibilities of the members for each sample, the posterior of paper Eq. 30 (the E-step
/// target of the EM matching, G.1):
///
/// `p(z|s,a,s') = q_θ(s'|s,a,z) q_ψ(z|s,a) / q_{θ,ψ}(s'|s,a) = softmax_z(log_q + log_prior)`.
///
/// `log_q, log_prior: (n, K)` as in [`mixture_log_likelihood_values`]; `out` is resized to
/// `(n, K)` (no allocation when it has that shape already) and each of its rows is
/// non-negative and sums to one. A row whose joint `log_q + log_prior` is `−∞` everywhere (a
/// sample no member can explain) has no posterior and comes out NaN, as the softmax of such a
/// row does on the tape.
///
/// # Panics
/// If the shapes differ or `K = 0`.
#[track_caller]
pub fn posterior<T: Float>(log_q: MatRef<'_, T>, log_prior: MatRef<'_, T>, out: &mut Mat<T>) {
    let (n, k) = check_value_shapes(log_q, log_prior, "posterior");
    out.resize_with(n, k, |_, _| T::ZERO);
    for i in 0..n {
        // The joint relative to the largest density, as in `mixture_log_likelihood_values`,
        // then normalised by division so that each row sums to one up to rounding.
        let c = row_max_or_zero(k, |z| log_q[(i, z)]);
        for z in 0..k {
            out[(i, z)] = (log_q[(i, z)] - c) + log_prior[(i, z)];
        }
        let m = row_max_or_zero(k, |z| out[(i, z)]);
        let mut s = T::ZERO;
        for z in 0..k {
            let e = (out[(i, z)] - m).exp();
            out[(i, z)] = e;
            s += e;
        }
        for z in 0..k {
            out[(i, z)] /= s;
        }
    }
}

#[track_caller]
fn check_value_shapes<T>(
    log_q: MatRef<'_, T>,
    log_prior: MatRef<'_, T>,
    what: &str,
) -> (usize, usize) {
    let (n, k) = (log_q.nrows(), log_q.ncols());
    assert_eq!(
        (log_prior.nrows(), log_prior.ncols()),
        (n, k),
        "{what}: log_q and log_prior must both be (batch, members)"
    );
    assert!(k > 0, "{what}: a mixture needs at least one member");
    (n, k)
}

// -------------------------------------------------------------------- sampling

/// Fills `out` with clipped Gaussian noise, `clamp(ε σ, −clip, clip)` with `ε ~ N(0, 1)`, the
/// exploration and target-smoothing noise of DDPG and TD-MPC (URLB's actor adds it to the
/// policy mean with `std` from a schedule and `clip = 0.3`).
///
/// Draws from [`crate::rng::fill_normal`], so a seed fixes the values on every platform.
/// `clip = +∞` disables clipping; `std = 0` gives zeros.
///
/// # Panics
/// If `std` is negative or not finite, or `clip` is negative or NaN.
#[track_caller]
pub fn clipped_normal_noise<T: Float, R: RngCore + ?Sized>(
    out: &mut [T],
    std: T,
    clip: T,
    rng: &mut R,
) {
    assert!(
        std.is_finite() && std >= T::ZERO,
        "noise std must be finite and non-negative, got {std}"
    );
    assert!(
        clip >= T::ZERO,
        "noise clip must be non-negative, got {clip}"
    );
    fill_normal(out, rng);
    for x in out {
        *x = (*x * std).max(-clip).min(clip);
    }
}

/// Draws an index `k` with probability `probs[k] / Σ probs`: a skill from `p(z)`, a member from
/// the gate `q_ψ(z|s,a)` (Eq. 21), a component of the posterior (Eq. 30).
///
/// The weights need not sum to one exactly (rounding in a softmax is harmless); an index of
/// weight zero is never drawn. One uniform draw ([`crate::rng::unit_f64`]) per call; the
/// cumulative sum runs in `f64`.
///
/// # Panics
/// If `probs` is empty, holds a negative, infinite or NaN weight, or sums to zero.
#[track_caller]
pub fn sample_categorical<T: Float, R: RngCore + ?Sized>(rng: &mut R, probs: &[T]) -> usize {
    let mut total = 0.0f64;
    for (k, &p) in probs.iter().enumerate() {
        let p = p.to_f64();
        assert!(
            p.is_finite() && p >= 0.0,
            "sample_categorical: probability {k} is {p}"
        );
        total += p;
    }
    assert!(
        total > 0.0 && total.is_finite(),
        "sample_categorical: the probabilities sum to {total}"
    );
    draw_cumulative(unit_f64(rng) * total, probs.iter().map(|p| p.to_f64()))
}

/// Draws an index `k` with probability `softmax(logits)[k]`, without forming the softmax in a
/// buffer (two passes over `logits`, in `f64`). A logit of `−∞` masks its index out.
///
/// # Panics
/// If `logits` is empty, holds NaN or `+∞`, or is `−∞` everywhere.
#[track_caller]
pub fn sample_categorical_logits<T: Float, R: RngCore + ?Sized>(
    rng: &mut R,
    logits: &[T],
) -> usize {
    let mut m = f64::NEG_INFINITY;
    for (k, &l) in logits.iter().enumerate() {
        let l = l.to_f64();
        assert!(
            !l.is_nan() && l != f64::INFINITY,
            "sample_categorical_logits: logit {k} is {l}"
        );
        m = m.max(l);
    }
    assert!(
        m > f64::NEG_INFINITY,
        "sample_categorical_logits: every logit is -inf (or there are none)"
    );
    let total: f64 = logits.iter().map(|l| (l.to_f64() - m).exp()).sum();
    draw_cumulative(
        unit_f64(rng) * total,
        logits.iter().map(|l| (l.to_f64() - m).exp()),
    )
}

/// The first index whose cumulative weight exceeds `u ∈ [0, Σ w)`; when rounding leaves `u`
/// at or past the last partial sum, the last index of positive weight.
fn draw_cumulative(u: f64, weights: impl Iterator<Item = f64>) -> usize {
    let (mut acc, mut last) = (0.0, 0);
    for (k, w) in weights.enumerate() {
        if w > 0.0 {
            acc += w;
            last = k;
            if u < acc {
                return k;
            }
        }
    }
    last
}
