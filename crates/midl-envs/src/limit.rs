//! MuJoCo's soft joint limit for one hinge or slide joint, as its constraint solver resolves a
//! single active limit (MuJoCo's documentation, "Computation": soft constraints, `solref`,
//! `solimp`), so that the native domains behave at their joint limits as dm_control's do.
//!
//! A limit on `q ∈ [low, high]` is active when the distance `r` to the violated bound is
//! negative (`r = high − q` with Jacobian `J = −1`, or `r = q − low` with `J = +1`; the
//! margin is 0). With the unconstrained joint acceleration `a₀`, the inverse effective mass
//! `A = (M⁻¹)_jj` and the reference acceleration `a_ref = −B (J q̇) − K d(r) r`, the limit's
//! force is `f = max(0, (a_ref − J a₀) / (A + R))` and the joint feels the generalised force
//! `J f`. The constants, with MuJoCo's default `solimp = (0.9, 0.95, 0.001, 0.5, 2)`:
//! - `K = 1 / (d_max² τ² ζ²)`, `B = 2 / (d_max τ)` from `solref = (τ, ζ)`, `d_max = 0.95`,
//!   and `τ` raised to at least twice the physics step (MuJoCo's `refsafe`);
//! - the impedance `d(r)` rises from 0.9 at `r = 0` to 0.95 at `|r| >= 0.001` along
//!   MuJoCo's two-piece power-2 sigmoid with midpoint 0.5;
//! - the regulariser `R = (1 − d) / d · A₀`, with `A₀` the joint's `dof_invweight0`, `(M⁻¹)_jj`
//!   at the model's reference configuration.
//!
//! With one active constraint MuJoCo's solvers reach this closed form; the native domains
//! match MuJoCo 3.17.0's trajectories through limit hits to rounding (their golden tests).

/// MuJoCo's default `solimp`: `(d0, d_max, width, midpoint, power)`.
const SOLIMP: [f64; 5] = [0.9, 0.95, 0.001, 0.5, 2.0];

/// MuJoCo's `mjMINVAL`, the smallest regulariser.
const MIN_VAL: f64 = 1e-15;

/// MuJoCo's impedance clamp `[mjMINIMP, mjMAXIMP]`.
const IMP_RANGE: (f64, f64) = (0.0001, 0.9999);

/// A soft limit on one joint (module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct SoftLimit {
    low: f64,
    high: f64,
    k: f64,
    b: f64,
    inv_weight0: f64,
}

impl SoftLimit {
    /// A limit on `[low, high]` with `solref = (timeconst, dampratio)` at physics step
    /// `timestep`; `inv_weight0` is the joint's `(M⁻¹)_jj` at the reference configuration.
    pub(crate) fn new(
        (low, high): (f64, f64),
        (timeconst, dampratio): (f64, f64),
        timestep: f64,
        inv_weight0: f64,
    ) -> Self {
        let dmax = SOLIMP[1];
        let tc = timeconst.max(2.0 * timestep);
        SoftLimit {
            low,
            high,
            k: 1.0 / (dmax * dmax * tc * tc * dampratio * dampratio),
            b: 2.0 / (dmax * tc),
            inv_weight0,
        }
    }

    /// MuJoCo's impedance `d(r)` at constraint distance `r`.
    fn impedance(r: f64) -> f64 {
        let [d0, dmax, width, mid, power] = SOLIMP;
        let x = r.abs() / width;
        let imp = if x >= 1.0 {
            dmax
        } else {
            let y = if x <= mid {
                x.powf(power) / mid.powf(power - 1.0)
            } else {
                1.0 - (1.0 - x).powf(power) / (1.0 - mid).powf(power - 1.0)
            };
            d0 + y * (dmax - d0)
        };
        imp.clamp(IMP_RANGE.0, IMP_RANGE.1)
    }

    /// The generalised force the limit puts on a joint at position `q` and velocity `v`, whose
    /// unconstrained acceleration is `a0` and inverse effective mass `a_inv = (M⁻¹)_jj`; 0
    /// while the joint is within its range.
    pub(crate) fn force(&self, q: f64, v: f64, a0: f64, a_inv: f64) -> f64 {
        let (r, j) = if q > self.high {
            (self.high - q, -1.0)
        } else if q < self.low {
            (q - self.low, 1.0)
        } else {
            return 0.0;
        };
        let imp = Self::impedance(r);
        let a_ref = -self.b * (j * v) - self.k * imp * r;
        let reg = ((1.0 - imp) / imp * self.inv_weight0).max(MIN_VAL);
        let f = ((a_ref - j * a0) / (a_inv + reg)).max(0.0);
        j * f
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn impedance_follows_the_sigmoid() {
        assert_eq!(SoftLimit::impedance(0.0), 0.9);
        assert_eq!(SoftLimit::impedance(-0.002), 0.95);
        // Midpoint: y = 0.5 at x = 0.5.
        assert!((SoftLimit::impedance(-0.0005) - 0.925).abs() < 1e-15);
        // x = 0.25: y = 0.25² / 0.5 = 0.125.
        assert!((SoftLimit::impedance(0.00025) - (0.9 + 0.125 * 0.05)).abs() < 1e-15);
    }

    #[test]
    fn force_pushes_back_only_past_the_bounds() {
        let l = SoftLimit::new((-1.0, 1.0), (0.02, 1.0), 0.002, 1.0);
        assert_eq!(l.force(0.5, 10.0, 100.0, 1.0), 0.0);
        assert_eq!(l.force(1.0, 10.0, 100.0, 1.0), 0.0);
        // Past the upper bound, moving out and pushed out: the force points inwards.
        assert!(l.force(1.01, 1.0, 1.0, 1.0) < 0.0);
        assert!(l.force(-1.01, -1.0, -1.0, 1.0) > 0.0);
        // Moving back in fast enough, the limit lets go (it never pulls).
        assert_eq!(l.force(1.0001, -100.0, 0.0, 1.0), 0.0);
        // Deep inside the saturated region: f = (a_ref − J a₀)/(A + R), by hand.
        let (r, v, a0): (f64, f64, f64) = (-0.01, 0.3, 2.0);
        let (tc, dmax) = (0.02, 0.95);
        let (k, b) = (1.0 / (dmax * dmax * tc * tc), 2.0 / (dmax * tc));
        let a_ref = -b * (-v) - k * dmax * r;
        let want = -((a_ref + a0) / (1.0 + 0.05 / 0.95));
        assert!((l.force(1.0 - r, v, a0, 1.0) - want).abs() < 1e-9 * want.abs());
        // refsafe: a time constant below two steps is raised to two steps.
        let coarse = SoftLimit::new((-1.0, 1.0), (0.02, 1.0), 0.02, 1.0);
        assert_eq!(coarse, SoftLimit::new((-1.0, 1.0), (0.04, 1.0), 0.02, 1.0));
    }
}
