//! The few draws that native domains' resets need, from the caller's generator: uniform on an
//! interval and a standard normal (Box–Muller, one output per call, so a reset consumes a
//! fixed number of generator words and replays exactly under a seed).

use std::f64::consts::TAU;

use rand::{Rng, RngCore};

/// A draw from `U[lo, hi]` (`hi` reachable only by rounding, which `min` removes).
pub(crate) fn uniform(rng: &mut dyn RngCore, lo: f64, hi: f64) -> f64 {
    let u: f64 = rng.random();
    (lo + (hi - lo) * u).min(hi)
}

/// A draw from `N(0, 1)` by Box–Muller: `√(−2 ln u₁) cos(2π u₂)` with `u₁` in `(0, 1]`.
pub(crate) fn standard_normal(rng: &mut dyn RngCore) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn normal_has_unit_moments_and_uniform_stays_in_range() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let n = 20_000;
        let (mut s1, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let z = standard_normal(&mut rng);
            assert!(z.is_finite());
            s1 += z;
            s2 += z * z;
        }
        let mean = s1 / n as f64;
        let var = s2 / n as f64 - mean * mean;
        // Standard errors: 1/√n = 0.007 for the mean, √(2/n) = 0.01 for the variance.
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.04, "variance {var}");
        for _ in 0..1000 {
            let u = uniform(&mut rng, -0.1, 0.1);
            assert!((-0.1..=0.1).contains(&u));
        }
    }
}
