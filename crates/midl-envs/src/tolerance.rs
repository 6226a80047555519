//! dm_control's soft indicator `rewards.tolerance`, the building block of every native
//! domain's reward (reference `rl-facts.md` §3.1, dm_control `utils/rewards.py`).
//!
//! `tolerance(x, bounds = (lower, upper), margin, sigmoid, value_at_margin)` is 1 when
//! `lower <= x <= upper` (inclusive). Outside the bounds it is 0 when `margin == 0`;
//! otherwise, with `d = (distance from x to the nearest bound) / margin`, it is `σ(d)` for
//! the chosen [`Sigmoid`], which is 1 at `d = 0` and `value_at_margin` at `d = 1`.
//!
//! The sigmoids, with `v = value_at_margin` and each scale `s` chosen so that `σ(1) = v`:
//!
//! | sigmoid | `s` | `σ(d)` |
//! |---|---|---|
//! | gaussian | `√(−2 ln v)` | `exp(−½ (d s)²)` |
//! | hyperbolic | `arccosh(1/v)` | `1 / cosh(d s)` |
//! | long_tail | `√(1/v − 1)` | `1 / ((d s)² + 1)` |
//! | reciprocal | `1/v − 1` | `1 / (|d| s + 1)` |
//! | cosine | `arccos(2v − 1) / π` | `(1 + cos(π d s)) / 2` if `|d s| < 1`, else 0 |
//! | linear | `1 − v` | `1 − d s` if `|d s| < 1`, else 0 |
//! | quadratic | `√(1 − v)` | `1 − (d s)²` if `|d s| < 1`, else 0 |
//! | tanh_squared | `arctanh(√(1 − v))` | `1 − tanh(d s)²` |
//!
//! Validity, as dm_control checks it: `lower <= upper` and `margin >= 0` always; when
//! `margin > 0`, cosine, linear and quadratic need `0 <= v < 1` and every other sigmoid needs
//! `0 < v < 1` (`value_at_margin` is ignored when `margin == 0`). Each violation is an
//! [`Error::InvalidConfig`] naming the argument (`bounds`, `margin`, `value_at_margin`).
//!
//! [`Tolerance`] validates once and precomputes the scale, so evaluating it in a step costs a
//! few flops and allocates nothing; [`tolerance`] is the one-call form.
//!
//! ```
//! use midl_envs::tolerance::{tolerance, Sigmoid, Tolerance};
//!
//! // cartpole's `centered` term: Gaussian around 0 with margin 2, 0.1 at |x| = 2.
//! let centered = Tolerance::new((0.0, 0.0), 2.0, Sigmoid::Gaussian, 0.1)?;
//! assert_eq!(centered.eval(0.0), 1.0);
//! assert!((centered.eval(2.0) - 0.1).abs() < 1e-15);
//! // Inside the bounds it is 1, and without a margin it is an indicator.
//! assert_eq!(tolerance(0.3, (0.0, 0.5), 0.0, Sigmoid::Gaussian, 0.1)?, 1.0);
//! assert_eq!(tolerance(0.6, (0.0, 0.5), 0.0, Sigmoid::Gaussian, 0.1)?, 0.0);
//! // An impossible value at the margin is refused, naming the argument.
//! let err = Tolerance::new((0.0, 0.0), 1.0, Sigmoid::Gaussian, 0.0).unwrap_err();
//! assert!(err.to_string().contains("`value_at_margin`"));
//! # Ok::<(), midl_envs::Error>(())
//! ```

use std::f64::consts::PI;

use crate::{Error, Result};

/// dm_control's default `value_at_margin` (`_DEFAULT_VALUE_AT_MARGIN = 0.1`).
pub const DEFAULT_VALUE_AT_MARGIN: f64 = 0.1;

/// The shape of the fall-off outside the bounds (the module docs give each formula).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Sigmoid {
    /// `exp(−½ (d s)²)`, dm_control's default.
    Gaussian,
    /// `1 / cosh(d s)`.
    Hyperbolic,
    /// `1 / ((d s)² + 1)`.
    LongTail,
    /// `1 / (|d| s + 1)`.
    Reciprocal,
    /// `(1 + cos(π d s)) / 2` inside `|d s| < 1`, else 0.
    Cosine,
    /// `1 − d s` inside `|d s| < 1`, else 0.
    Linear,
    /// `1 − (d s)²` inside `|d s| < 1`, else 0.
    Quadratic,
    /// `1 − tanh(d s)²`.
    TanhSquared,
}

impl Sigmoid {
    /// Every sigmoid, in dm_control's order.
    pub const ALL: [Sigmoid; 8] = [
        Sigmoid::Gaussian,
        Sigmoid::Hyperbolic,
        Sigmoid::LongTail,
        Sigmoid::Reciprocal,
        Sigmoid::Cosine,
        Sigmoid::Linear,
        Sigmoid::Quadratic,
        Sigmoid::TanhSquared,
    ];

    /// dm_control's name of the sigmoid (`"gaussian"`, `"long_tail"`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Sigmoid::Gaussian => "gaussian",
            Sigmoid::Hyperbolic => "hyperbolic",
            Sigmoid::LongTail => "long_tail",
            Sigmoid::Reciprocal => "reciprocal",
            Sigmoid::Cosine => "cosine",
            Sigmoid::Linear => "linear",
            Sigmoid::Quadratic => "quadratic",
            Sigmoid::TanhSquared => "tanh_squared",
        }
    }

    /// The sigmoid with dm_control's name `name`, if any.
    pub fn from_name(name: &str) -> Option<Self> {
        Sigmoid::ALL.into_iter().find(|s| s.name() == name)
    }

    /// Whether `value_at_1 = 0` is allowed (the sigmoids that reach 0 at a finite distance).
    fn allows_zero(self) -> bool {
        matches!(self, Sigmoid::Cosine | Sigmoid::Linear | Sigmoid::Quadratic)
    }

    /// The scale `s` with `σ(1) = v`; `v` must be valid for this sigmoid.
    fn scale(self, v: f64) -> f64 {
        match self {
            Sigmoid::Gaussian => (-2.0 * v.ln()).sqrt(),
            Sigmoid::Hyperbolic => (1.0 / v).acosh(),
            Sigmoid::LongTail => (1.0 / v - 1.0).sqrt(),
            Sigmoid::Reciprocal => 1.0 / v - 1.0,
            Sigmoid::Cosine => (2.0 * v - 1.0).acos() / PI,
            Sigmoid::Linear => 1.0 - v,
            Sigmoid::Quadratic => (1.0 - v).sqrt(),
            Sigmoid::TanhSquared => (1.0 - v).sqrt().atanh(),
        }
    }

    /// `σ(d)` given the precomputed scale `s`.
    fn apply(self, d: f64, s: f64) -> f64 {
        let ds = d * s;
        match self {
            Sigmoid::Gaussian => (-0.5 * ds * ds).exp(),
            Sigmoid::Hyperbolic => 1.0 / ds.cosh(),
            Sigmoid::LongTail => 1.0 / (ds * ds + 1.0),
            Sigmoid::Reciprocal => 1.0 / (d.abs() * s + 1.0),
            Sigmoid::Cosine => {
                if ds.abs() < 1.0 {
                    (1.0 + (PI * ds).cos()) / 2.0
                } else {
                    0.0
                }
            }
            Sigmoid::Linear => {
                if ds.abs() < 1.0 {
                    1.0 - ds
                } else {
                    0.0
                }
            }
            Sigmoid::Quadratic => {
                if ds.abs() < 1.0 {
                    1.0 - ds * ds
                } else {
                    0.0
                }
            }
            Sigmoid::TanhSquared => {
                let t = ds.tanh();
                1.0 - t * t
            }
        }
    }
}

/// A validated `rewards.tolerance` with its scale precomputed; [`eval`](Self::eval) is
/// allocation-free.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tolerance {
    lower: f64,
    upper: f64,
    margin: f64,
    sigmoid: Sigmoid,
    value_at_margin: f64,
    scale: f64,
}

impl Tolerance {
    /// Checks the arguments as dm_control does (module docs) and precomputes the scale.
    ///
    /// Bounds may be infinite (a one-sided interval) or equal (an exact target); a NaN bound,
    /// margin or value at the margin is refused.
    pub fn new(
        bounds: (f64, f64),
        margin: f64,
        sigmoid: Sigmoid,
        value_at_margin: f64,
    ) -> Result<Self> {
        let (lower, upper) = bounds;
        if lower.is_nan() || upper.is_nan() || lower > upper {
            return Err(Error::config(
                "bounds",
                bounds,
                "the lower bound must be <= the upper bound",
            ));
        }
        if margin.is_nan() || margin < 0.0 {
            return Err(Error::config("margin", margin, "must be non-negative"));
        }
        let v = value_at_margin;
        let scale = if margin > 0.0 {
            if sigmoid.allows_zero() {
                if !(0.0..1.0).contains(&v) {
                    return Err(Error::config(
                        "value_at_margin",
                        v,
                        format!(
                            "must be nonnegative and smaller than 1 for the {} sigmoid",
                            sigmoid.name()
                        ),
                    ));
                }
            } else if !(v > 0.0 && v < 1.0) {
                return Err(Error::config(
                    "value_at_margin",
                    v,
                    format!(
                        "must be strictly between 0 and 1 for the {} sigmoid",
                        sigmoid.name()
                    ),
                ));
            }
            sigmoid.scale(v)
        } else {
            // dm_control ignores value_at_margin without a margin.
            0.0
        };
        Ok(Tolerance {
            lower,
            upper,
            margin,
            sigmoid,
            value_at_margin,
            scale,
        })
    }

    /// The value at `x`: 1 inside the bounds, else 0 without a margin, else `σ(d)` with
    /// `d` the distance to the nearest bound divided by the margin. A NaN `x` gives NaN with
    /// a margin and 0 without one, as in dm_control.
    #[inline]
    pub fn eval(&self, x: f64) -> f64 {
        if self.lower <= x && x <= self.upper {
            return 1.0;
        }
        if self.margin == 0.0 {
            return 0.0;
        }
        let d = if x < self.lower {
            self.lower - x
        } else {
            x - self.upper
        } / self.margin;
        self.sigmoid.apply(d, self.scale)
    }

    /// The `(lower, upper)` bounds.
    pub fn bounds(&self) -> (f64, f64) {
        (self.lower, self.upper)
    }

    /// The margin.
    pub fn margin(&self) -> f64 {
        self.margin
    }

    /// The sigmoid.
    pub fn sigmoid(&self) -> Sigmoid {
        self.sigmoid
    }

    /// The value at distance `margin` from the bounds (ignored when the margin is 0).
    pub fn value_at_margin(&self) -> f64 {
        self.value_at_margin
    }
}

/// `rewards.tolerance(x, bounds, margin, sigmoid, value_at_margin)` in one call; see
/// [`Tolerance::new`] for the errors.
pub fn tolerance(
    x: f64,
    bounds: (f64, f64),
    margin: f64,
    sigmoid: Sigmoid,
    value_at_margin: f64,
) -> Result<f64> {
    Ok(Tolerance::new(bounds, margin, sigmoid, value_at_margin)?.eval(x))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-12 * (1.0 + b.abs())
    }

    #[test]
    fn one_inside_the_bounds_inclusive_for_every_sigmoid() {
        for s in Sigmoid::ALL {
            let t = Tolerance::new((-1.0, 2.0), 0.5, s, 0.3).unwrap();
            for x in [-1.0, 0.0, 1.5, 2.0] {
                assert_eq!(t.eval(x), 1.0, "{} at {x}", s.name());
            }
            assert!(t.eval(2.0 + 1e-4) < 1.0, "{}", s.name());
            assert!(t.eval(-1.0 - 1e-4) < 1.0, "{}", s.name());
        }
    }

    #[test]
    fn value_at_margin_at_distance_margin_on_both_sides() {
        for s in Sigmoid::ALL {
            for v in [0.05, 0.1, 0.5, 0.9] {
                let t = Tolerance::new((1.0, 3.0), 0.25, s, v).unwrap();
                assert!(
                    close(t.eval(3.25), v),
                    "{} v={v}: {}",
                    s.name(),
                    t.eval(3.25)
                );
                assert!(
                    close(t.eval(0.75), v),
                    "{} v={v}: {}",
                    s.name(),
                    t.eval(0.75)
                );
            }
        }
    }

    /// Hand-computed values at d = 2 (x two margins past the upper bound) with v = 0.5.
    #[test]
    fn each_sigmoid_matches_its_formula_at_two_margins() {
        let v: f64 = 0.5;
        let ln2 = 2f64.ln();
        let expected = [
            // gaussian: s² = 2 ln 2, exp(−½·4·2 ln 2) = 2^-4.
            (Sigmoid::Gaussian, 1.0 / 16.0),
            // hyperbolic: s = arccosh 2, 1/cosh(2s) = 1/(2·cosh² s − 1) = 1/7.
            (Sigmoid::Hyperbolic, 1.0 / 7.0),
            // long_tail: s = 1, 1/(4 + 1).
            (Sigmoid::LongTail, 0.2),
            // reciprocal: s = 1, 1/(2 + 1).
            (Sigmoid::Reciprocal, 1.0 / 3.0),
            // cosine: s = arccos(0)/π = ½, d s = 1 is not < 1, so 0.
            (Sigmoid::Cosine, 0.0),
            // linear: s = ½, d s = 1, so 0.
            (Sigmoid::Linear, 0.0),
            // quadratic: s = √½, d s = √2 > 1, so 0.
            (Sigmoid::Quadratic, 0.0),
            // tanh_squared: s = arctanh(√½); 1 − tanh²(2s) with tanh(2s) = 2t/(1+t²), t² = ½:
            // tanh(2s) = √2/1.5, so 1 − 8/9 = 1/9.
            (Sigmoid::TanhSquared, 1.0 / 9.0),
        ];
        for (s, want) in expected {
            let got = tolerance(12.0, (0.0, 10.0), 1.0, s, v).unwrap();
            assert!(close(got, want), "{}: {got} vs {want}", s.name());
        }
        // At d = ½ the bounded sigmoids are still inside their support.
        let half = |s| tolerance(10.5, (0.0, 10.0), 1.0, s, v).unwrap();
        assert!(close(half(Sigmoid::Linear), 0.75));
        assert!(close(half(Sigmoid::Quadratic), 1.0 - 0.125));
        assert!(close(half(Sigmoid::Cosine), (1.0 + (PI / 4.0).cos()) / 2.0));
        assert!(close(half(Sigmoid::Gaussian), (-0.25 * ln2).exp()));
    }

    #[test]
    fn zero_margin_is_an_indicator_and_ignores_value_at_margin() {
        for s in Sigmoid::ALL {
            // v = 7 would be invalid with a margin; dm_control ignores it without one.
            let t = Tolerance::new((0.0, 0.06), 0.0, s, 7.0).unwrap();
            assert_eq!(t.eval(0.0), 1.0);
            assert_eq!(t.eval(0.06), 1.0);
            assert_eq!(t.eval(0.0600001), 0.0);
            assert_eq!(t.eval(-1e-12), 0.0);
        }
    }

    #[test]
    fn infinite_bounds_give_one_sided_tolerances() {
        // quadruped's upright: linear, bounds (1, ∞), margin 2, v = 0 → (1 + zz) / 2 below 1.
        let t = Tolerance::new((1.0, f64::INFINITY), 2.0, Sigmoid::Linear, 0.0).unwrap();
        assert_eq!(t.eval(5.0), 1.0);
        assert!(close(t.eval(0.0), 0.5));
        assert!(close(t.eval(-0.5), 0.25));
        assert_eq!(t.eval(-1.0), 0.0);
    }

    #[test]
    fn zero_value_at_margin_is_allowed_only_for_the_bounded_sigmoids() {
        for s in Sigmoid::ALL {
            let r = Tolerance::new((0.0, 0.0), 1.0, s, 0.0);
            if matches!(s, Sigmoid::Cosine | Sigmoid::Linear | Sigmoid::Quadratic) {
                let t = r.unwrap();
                assert_eq!(t.eval(1.0), 0.0, "{}", s.name());
                assert_eq!(t.eval(-3.0), 0.0, "{}", s.name());
            } else {
                let err = r.unwrap_err().to_string();
                assert!(err.contains("`value_at_margin`"), "{err}");
                assert!(err.contains("strictly between 0 and 1"), "{err}");
                assert!(err.contains(s.name()), "{err}");
            }
        }
    }

    #[test]
    fn invalid_arguments_name_the_argument() {
        let cases = [
            (
                Tolerance::new((1.0, 0.0), 1.0, Sigmoid::Gaussian, 0.1),
                "`bounds`",
            ),
            (
                Tolerance::new((f64::NAN, 0.0), 1.0, Sigmoid::Gaussian, 0.1),
                "`bounds`",
            ),
            (
                Tolerance::new((0.0, 0.0), -1.0, Sigmoid::Gaussian, 0.1),
                "`margin`",
            ),
            (
                Tolerance::new((0.0, 0.0), f64::NAN, Sigmoid::Gaussian, 0.1),
                "`margin`",
            ),
            (
                Tolerance::new((0.0, 0.0), 1.0, Sigmoid::Gaussian, 1.0),
                "`value_at_margin`",
            ),
            (
                Tolerance::new((0.0, 0.0), 1.0, Sigmoid::Linear, 1.0),
                "`value_at_margin`",
            ),
            (
                Tolerance::new((0.0, 0.0), 1.0, Sigmoid::Quadratic, -0.1),
                "`value_at_margin`",
            ),
            (
                Tolerance::new((0.0, 0.0), 1.0, Sigmoid::Cosine, f64::NAN),
                "`value_at_margin`",
            ),
        ];
        for (r, key) in cases {
            let err = r.unwrap_err();
            assert!(matches!(err, Error::InvalidConfig { .. }), "{err:?}");
            assert!(err.to_string().contains(key), "`{err}` does not name {key}");
        }
        assert!(tolerance(0.0, (1.0, 0.0), 0.0, Sigmoid::Gaussian, 0.1).is_err());
    }

    #[test]
    fn names_round_trip() {
        for s in Sigmoid::ALL {
            assert_eq!(Sigmoid::from_name(s.name()), Some(s));
        }
        assert_eq!(Sigmoid::from_name("sigmoid"), None);
    }

    proptest! {
        /// Every sigmoid lies in [0, 1] and does not increase with the distance.
        #[test]
        fn values_are_in_unit_interval_and_monotone(
            si in 0usize..8, v in 0.01..0.99f64, margin in 0.01..10.0f64,
            a in 0.0..50.0f64, b in 0.0..50.0f64,
        ) {
            let s = Sigmoid::ALL[si];
            let t = Tolerance::new((-1.0, 1.0), margin, s, v).unwrap();
            let (near, far) = if a <= b { (a, b) } else { (b, a) };
            for sign in [1.0, -1.0] {
                let (fn_, ff) = (t.eval(sign * (1.0 + near)), t.eval(sign * (1.0 + far)));
                prop_assert!((0.0..=1.0).contains(&fn_) && (0.0..=1.0).contains(&ff));
                prop_assert!(ff <= fn_ + 1e-15, "{}: {} at {} > {} at {}", s.name(), ff, far, fn_, near);
            }
        }
    }
}
