//! dm_control's soft indicator `rewards.tolerance` (dm_control `utils/rewards.py`), from which
//! every DeepMind Control reward is built (reference `rl-facts.md` §2.3, §3.1).

/// The shape of the fall-off outside the bounds, as dm_control names them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sigmoid {
    /// `exp(-(d·s)²/2)` with `s = sqrt(-2 ln v)`.
    Gaussian,
    /// `1 / cosh(d·s)` with `s = acosh(1/v)`.
    Hyperbolic,
    /// `1 / ((d·s)² + 1)` with `s = sqrt(1/v - 1)`.
    LongTail,
    /// `1 / (|d|·s + 1)` with `s = 1/v - 1`.
    Reciprocal,
    /// `(1 + cos(π d s))/2` for `|d s| < 1`, else 0, with `s = acos(2v - 1)/π`.
    Cosine,
    /// `1 - d s` for `|d s| < 1`, else 0, with `s = 1 - v`.
    Linear,
    /// `1 - (d s)²` for `|d s| < 1`, else 0, with `s = sqrt(1 - v)`.
    Quadratic,
    /// `1 - tanh(d s)²` with `s = atanh(sqrt(1 - v))`.
    TanhSquared,
}

/// dm_control's default value at the margin.
pub const DEFAULT_VALUE_AT_MARGIN: f64 = 0.1;

/// `rewards.tolerance(x, bounds=(lower, upper), margin, sigmoid, value_at_margin)`: 1 inside
/// `[lower, upper]`; outside, `sigmoid(d, value_at_margin)` of the distance `d` to the nearest
/// bound in units of `margin`, so that it equals `value_at_margin` at one margin away. With
/// `margin == 0` it is an indicator.
///
/// Panics if `lower > upper`, `margin < 0`, or `value_at_margin` is outside the sigmoid's
/// range (`[0, 1)` for cosine, linear and quadratic, `(0, 1)` otherwise): the arguments are
/// constants of a task, so a bad one is a programming error, as in dm_control.
pub fn tolerance(
    x: f64,
    (lower, upper): (f64, f64),
    margin: f64,
    sigmoid: Sigmoid,
    value_at_margin: f64,
) -> f64 {
    assert!(
        lower <= upper,
        "tolerance: lower bound {lower} > upper {upper}"
    );
    assert!(margin >= 0.0, "tolerance: negative margin {margin}");
    let in_bounds = lower <= x && x <= upper;
    if in_bounds {
        return 1.0;
    }
    if margin == 0.0 {
        return 0.0;
    }
    let d = if x < lower { lower - x } else { x - upper } / margin;
    sigmoids(d, value_at_margin, sigmoid)
}

/// dm_control's `_sigmoids(x, value_at_1, sigmoid)`: 1 at 0, `value_at_1` at 1.
fn sigmoids(x: f64, value_at_1: f64, sigmoid: Sigmoid) -> f64 {
    let v = value_at_1;
    match sigmoid {
        Sigmoid::Cosine | Sigmoid::Linear | Sigmoid::Quadratic => assert!(
            (0.0..1.0).contains(&v),
            "tolerance: value_at_margin {v} must be in [0, 1) for {sigmoid:?}"
        ),
        _ => assert!(
            v > 0.0 && v < 1.0,
            "tolerance: value_at_margin {v} must be in (0, 1) for {sigmoid:?}"
        ),
    }
    match sigmoid {
        Sigmoid::Gaussian => {
            let scale = (-2.0 * v.ln()).sqrt();
            (-0.5 * (x * scale).powi(2)).exp()
        }
        Sigmoid::Hyperbolic => {
            let scale = (1.0 / v).acosh();
            1.0 / (x * scale).cosh()
        }
        Sigmoid::LongTail => {
            let scale = (1.0 / v - 1.0).sqrt();
            1.0 / ((x * scale).powi(2) + 1.0)
        }
        Sigmoid::Reciprocal => {
            let scale = 1.0 / v - 1.0;
            1.0 / (x.abs() * scale + 1.0)
        }
        Sigmoid::Cosine => {
            let scale = (2.0 * v - 1.0).acos() / std::f64::consts::PI;
            let scaled = x * scale;
            if scaled.abs() < 1.0 {
                (1.0 + (std::f64::consts::PI * scaled).cos()) / 2.0
            } else {
                0.0
            }
        }
        Sigmoid::Linear => {
            let scaled = x * (1.0 - v);
            if scaled.abs() < 1.0 {
                1.0 - scaled
            } else {
                0.0
            }
        }
        Sigmoid::Quadratic => {
            let scaled = x * (1.0 - v).sqrt();
            if scaled.abs() < 1.0 {
                1.0 - scaled * scaled
            } else {
                0.0
            }
        }
        Sigmoid::TanhSquared => {
            let scale = (1.0 - v).sqrt().atanh();
            1.0 - (x * scale).tanh().powi(2)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL: [Sigmoid; 8] = [
        Sigmoid::Gaussian,
        Sigmoid::Hyperbolic,
        Sigmoid::LongTail,
        Sigmoid::Reciprocal,
        Sigmoid::Cosine,
        Sigmoid::Linear,
        Sigmoid::Quadratic,
        Sigmoid::TanhSquared,
    ];

    #[test]
    fn one_inside_value_at_margin_one_margin_out() {
        for s in ALL {
            for v in [0.1, 0.5, 0.9] {
                assert_eq!(tolerance(1.5, (1.0, 2.0), 0.5, s, v), 1.0);
                let below = tolerance(0.5, (1.0, 2.0), 0.5, s, v);
                let above = tolerance(2.5, (1.0, 2.0), 0.5, s, v);
                assert!((below - v).abs() < 1e-12, "{s:?} {v}: {below}");
                assert!((above - v).abs() < 1e-12, "{s:?} {v}: {above}");
                // Monotone in the distance.
                let far = tolerance(3.0, (1.0, 2.0), 0.5, s, v);
                assert!(far < above, "{s:?} {v}: {far} >= {above}");
            }
        }
    }

    #[test]
    fn zero_margin_is_an_indicator_and_linear_reaches_zero() {
        assert_eq!(tolerance(1.0, (1.0, 1.0), 0.0, Sigmoid::Gaussian, 0.1), 1.0);
        assert_eq!(
            tolerance(1.01, (1.0, 1.0), 0.0, Sigmoid::Gaussian, 0.1),
            0.0
        );
        // walker_flip's move term: bounds (5, inf), margin 5, value 0, linear.
        let spin = |x| tolerance(x, (5.0, f64::INFINITY), 5.0, Sigmoid::Linear, 0.0);
        assert_eq!(spin(0.0), 0.0);
        assert_eq!(spin(-3.0), 0.0);
        assert!((spin(2.5) - 0.5).abs() < 1e-15);
        assert_eq!(spin(7.0), 1.0);
    }
}
