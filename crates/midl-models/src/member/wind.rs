//! The toy's member: a learnable wind vector of fixed norm (paper H.2).

use midl_core::rng::{standard_normal, unit_f64, Rng};
use midl_core::{Float, Mat, MatRef, ParamId, ParamStore, Tape, Var};
use serde::{Deserialize, Serialize};

use super::{Member, MemberWorkspace};
use crate::error::invalid;
use crate::Result;

/// Settings of a [`WindMember`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WindMemberConfig {
    /// The fixed norm `‖w‖` of the learned wind; must be positive and finite. Default
    /// `0.2·√2 ≈ 0.2828`, the norm of the toy's true wind `0.2·(sign x, sign y)` (paper H.2:
    /// "constrained to have the same magnitude (0.2√2) as the wind").
    pub norm: f64,
    /// How the members' directions start (the paper does not say); see [`WindInit`].
    pub init: WindInit,
}

impl Default for WindMemberConfig {
    fn default() -> Self {
        Self {
            norm: 0.2 * std::f64::consts::SQRT_2,
            init: WindInit::Random,
        }
    }
}

/// The starting directions of an ensemble's wind members.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WindInit {
    /// Each member independently uniform on the sphere (its own stream
    /// `seeds.fork("member", k)`).
    #[default]
    Random,
    /// In the plane only: the `|Z|` members evenly spaced in angle, `θ_k = θ_0 + 2πk/|Z|`, with
    /// one uniformly random `θ_0` (stream `seeds.fork("member_spread", 0)`): every member starts
    /// as far from the others as possible, so that no two start in the same basin. This is the
    /// usual symmetry-breaking start of a mixture's components (k-means++ spreads its centres
    /// for the same reason), and it assumes nothing about the true winds.
    Spread,
}

impl WindMemberConfig {
    /// Checks the norm, and that the dynamics `s' = s + a + w` type-check (`action_dim ==
    /// state_dim`).
    pub fn validate(&self, key: &str, state_dim: usize, action_dim: usize) -> Result<()> {
        if !(self.norm.is_finite() && self.norm > 0.0) {
            return Err(invalid(
                &format!("{key}.norm"),
                self.norm,
                "the wind norm must be positive and finite",
            ));
        }
        if self.init == WindInit::Spread && state_dim != 2 {
            return Err(invalid(
                &format!("{key}.init"),
                "\"spread\"",
                &format!("evenly spread directions are defined in the plane, the state has {state_dim} dimensions"),
            ));
        }
        if action_dim != state_dim {
            return Err(invalid(
                &format!("{key}.kind"),
                "\"wind\"",
                &format!(
                    "a wind member models s' = s + a + w and needs action_dim == state_dim, \
                     got {action_dim} and {state_dim}"
                ),
            ));
        }
        Ok(())
    }
}

/// `f(s, a) = s + a + w` with `w = norm · v / ‖v‖`: a learnable direction `v` (the one
/// parameter, `(1, d)`, registered as `{prefix}.v`) projected onto the sphere of the fixed
/// norm (paper H.2).
///
/// The projection makes the gradient with respect to `v` orthogonal to `v`, so gradient steps
/// turn the wind without changing its length. `v` starts as a uniformly random direction of
/// length `norm` (so `v = w` at the start, and an optimiser step of size `lr` turns the wind by
/// about `lr / norm` radians; `member_lr = 1e-2` turns it half a circle in a few hundred steps
/// and leaves a jitter of about `0.003` in the learned wind).
#[derive(Clone, Debug, PartialEq)]
pub struct WindMember {
    v: [ParamId; 1],
    norm: f64,
    dim: usize,
}

impl WindMember {
    /// Registers `{prefix}.v` in `store`, a random direction of length `cfg.norm` in `dim`
    /// dimensions drawn with `rng`. The config must be valid ([`WindMemberConfig::validate`]).
    ///
    /// # Panics
    /// If `{prefix}.v` is already taken, `dim` is zero, or the norm is not positive.
    #[track_caller]
    pub fn new<T: Float>(
        store: &mut ParamStore<T>,
        prefix: &str,
        dim: usize,
        cfg: &WindMemberConfig,
        rng: &mut Rng,
    ) -> Self {
        assert!(
            dim > 0,
            "WindMember: the state needs at least one dimension"
        );
        assert!(cfg.norm > 0.0, "WindMember: the norm must be positive");
        let mut dir: Vec<f64> = vec![0.0; dim];
        loop {
            dir.iter_mut().for_each(|x| *x = standard_normal(rng));
            let len = dir.iter().map(|x| x * x).sum::<f64>().sqrt();
            if len > 1e-8 {
                dir.iter_mut().for_each(|x| *x *= cfg.norm / len);
                break;
            }
        }
        let v = store.add(
            format!("{prefix}.v"),
            Mat::from_fn(1, dim, |_, j| T::of(dir[j])),
        );
        Self {
            v: [v],
            norm: cfg.norm,
            dim,
        }
    }

    /// Turns the 2-D directions `vs` (each `(1, 2)`, of length `norm`) to `θ_k = θ_0 + 2πk/n`
    /// with `θ_0` uniform from `rng` ([`WindInit::Spread`]).
    pub(crate) fn spread<T: Float>(
        store: &mut ParamStore<T>,
        vs: &[ParamId],
        norm: f64,
        rng: &mut Rng,
    ) {
        let theta0 = std::f64::consts::TAU * unit_f64(rng);
        for (k, &v) in vs.iter().enumerate() {
            let theta = theta0 + std::f64::consts::TAU * k as f64 / vs.len() as f64;
            let m = store.value_mut(v);
            assert_eq!(
                (m.nrows(), m.ncols()),
                (1, 2),
                "WindMember::spread: 2-D directions"
            );
            m[(0, 0)] = T::of(norm * theta.cos());
            m[(0, 1)] = T::of(norm * theta.sin());
        }
    }

    /// The id of the direction parameter `v`, `(1, d)`.
    pub fn v(&self) -> ParamId {
        self.v[0]
    }

    /// The fixed norm of the wind.
    pub fn norm(&self) -> f64 {
        self.norm
    }

    /// The wind `w = norm · v / ‖v‖`, written into `out` (length d).
    #[track_caller]
    pub fn wind_into<T: Float>(&self, store: &ParamStore<T>, out: &mut [T]) {
        assert_eq!(
            out.len(),
            self.dim,
            "WindMember::wind_into: out must have length d"
        );
        let v = store.value(self.v[0]);
        let len = (0..self.dim)
            .map(|j| v[(0, j)] * v[(0, j)])
            .sum::<T>()
            .sqrt();
        let norm = T::of(self.norm);
        out.iter_mut()
            .enumerate()
            .for_each(|(j, o)| *o = v[(0, j)] / len * norm);
    }
}

impl<T: Float> Member<T> for WindMember {
    fn params(&self) -> &[ParamId] {
        &self.v
    }

    /// `s + a + norm · v / ‖v‖` (paper H.2).
    #[track_caller]
    fn predict(&self, tape: &mut Tape<T>, store: &ParamStore<T>, s: Var, a: Var) -> Var {
        assert_eq!(tape.shape(s).1, self.dim, "WindMember: s must be (n, d)");
        assert_eq!(
            tape.shape(a),
            tape.shape(s),
            "WindMember: a must have the shape of s"
        );
        let v = tape.param(store, self.v[0]);
        let sq = tape.square(v);
        let len2 = tape.sum(sq);
        let len = tape.sqrt(len2);
        let dir = tape.div(v, len);
        let w = tape.scale(dir, T::of(self.norm));
        let sa = tape.add(s, a);
        tape.add(sa, w)
    }

    #[track_caller]
    fn predict_into(
        &self,
        store: &ParamStore<T>,
        s: MatRef<'_, T>,
        a: MatRef<'_, T>,
        _ws: &mut MemberWorkspace<T>,
        out: &mut Mat<T>,
    ) {
        let (n, d) = (s.nrows(), s.ncols());
        assert_eq!(d, self.dim, "WindMember: s must be (n, d)");
        assert_eq!(
            (a.nrows(), a.ncols()),
            (n, d),
            "WindMember: a must have the shape of s"
        );
        out.resize_with(n, d, |_, _| T::ZERO);
        let v = store.value(self.v[0]);
        let len = (0..d).map(|j| v[(0, j)] * v[(0, j)]).sum::<T>().sqrt();
        let norm = T::of(self.norm);
        for j in 0..d {
            // The same operations in the same order as on the tape, so the values agree exactly.
            let w = v[(0, j)] / len * norm;
            let o = out.col_as_slice_mut(j);
            for (i, o) in o.iter_mut().enumerate() {
                *o = s[(i, j)] + a[(i, j)] + w;
            }
        }
    }

    fn wind(&self, store: &ParamStore<T>) -> Option<Vec<f64>> {
        let mut w = vec![T::ZERO; self.dim];
        self.wind_into(store, &mut w);
        Some(w.into_iter().map(Float::to_f64).collect())
    }
}

#[cfg(test)]
mod tests {
    use midl_core::rng::Seeds;

    use super::*;

    fn member(store: &mut ParamStore<f64>, dim: usize, seed: u64) -> WindMember {
        WindMember::new(
            store,
            "m",
            dim,
            &WindMemberConfig::default(),
            &mut Seeds::new(seed).fork("member", 0),
        )
    }

    /// `Σ c ⊙ f(s, a)` for fixed weights `c`, evaluated on a fresh tape.
    fn weighted_prediction(
        m: &WindMember,
        store: &ParamStore<f64>,
        s: &Mat<f64>,
        a: &Mat<f64>,
        c: &Mat<f64>,
    ) -> f64 {
        let mut tape = Tape::new();
        let (sv, av, cv) = (
            tape.constant(s.as_ref()),
            tape.constant(a.as_ref()),
            tape.constant(c.as_ref()),
        );
        let p = m.predict(&mut tape, store, sv, av);
        let pc = tape.mul(p, cv);
        let l = tape.sum(pc);
        tape.scalar(l)
    }

    #[test]
    fn the_wind_has_the_configured_norm_from_the_start() {
        let mut store = ParamStore::new();
        let m = member(&mut store, 3, 1);
        let w = Member::<f64>::wind(&m, &store).unwrap();
        let len = w.iter().map(|x| x * x).sum::<f64>().sqrt();
        assert!((len - 0.2 * 2f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn the_gradient_with_respect_to_v_matches_central_differences() {
        // The fixed-norm projection w = c v/‖v‖ is the only non-trivial part of the member.
        for (seed, dim) in [(0u64, 2usize), (1, 2), (2, 3), (3, 5)] {
            let mut store = ParamStore::new();
            let m = member(&mut store, dim, seed);
            // Move v off the sphere so that ‖v‖ ≠ norm matters too.
            let v = store.value_mut(m.v());
            (0..dim).for_each(|j| v[(0, j)] *= 1.7);
            let n = 4;
            let s = Mat::from_fn(n, dim, |i, j| ((i * 3 + j) as f64 * 0.37).sin());
            let a = Mat::from_fn(n, dim, |i, j| ((i + 5 * j) as f64 * 0.21).cos() * 0.1);
            let c = Mat::from_fn(n, dim, |i, j| ((2 * i + j) as f64 * 0.53).sin() + 0.3);

            let mut tape = Tape::new();
            let (sv, av, cv) = (
                tape.constant(s.as_ref()),
                tape.constant(a.as_ref()),
                tape.constant(c.as_ref()),
            );
            let p = m.predict(&mut tape, &store, sv, av);
            let pc = tape.mul(p, cv);
            let l = tape.sum(pc);
            tape.backward(l);
            tape.accumulate_grads(&mut store);
            let grad = store.grad(m.v()).clone();

            let h = 1e-6;
            for j in 0..dim {
                let mut plus = store.clone();
                plus.value_mut(m.v())[(0, j)] += h;
                let mut minus = store.clone();
                minus.value_mut(m.v())[(0, j)] -= h;
                let fd = (weighted_prediction(&m, &plus, &s, &a, &c)
                    - weighted_prediction(&m, &minus, &s, &a, &c))
                    / (2.0 * h);
                assert!(
                    (fd - grad[(0, j)]).abs() < 1e-7 * (1.0 + fd.abs()),
                    "d/dv_{j}: {fd} vs {}",
                    grad[(0, j)]
                );
            }
            // The projection makes the gradient orthogonal to v.
            let v = store.value(m.v());
            let dot: f64 = (0..dim).map(|j| v[(0, j)] * grad[(0, j)]).sum();
            assert!(dot.abs() < 1e-10, "gradient not orthogonal to v: {dot}");
        }
    }

    #[test]
    fn predict_into_matches_the_tape() {
        let mut store = ParamStore::new();
        let m = member(&mut store, 2, 4);
        let s = Mat::from_fn(7, 2, |i, j| i as f64 * 0.1 - j as f64);
        let a = Mat::from_fn(7, 2, |i, j| (i + j) as f64 * 0.01);
        let mut tape = Tape::new();
        let (sv, av) = (tape.constant(s.as_ref()), tape.constant(a.as_ref()));
        let p = m.predict(&mut tape, &store, sv, av);
        let mut out = Mat::new();
        m.predict_into(
            &store,
            s.as_ref(),
            a.as_ref(),
            &mut MemberWorkspace::new(),
            &mut out,
        );
        assert_eq!(&out, tape.value(p));
    }

    #[test]
    fn an_action_of_another_width_is_a_config_error() {
        let err = WindMemberConfig::default()
            .validate("ensemble.member", 2, 3)
            .unwrap_err();
        assert!(err.to_string().contains("action_dim == state_dim"), "{err}");
        let err = WindMemberConfig {
            norm: 0.0,
            ..WindMemberConfig::default()
        }
        .validate("ensemble.member", 2, 2)
        .unwrap_err();
        assert!(
            err.to_string()
                .starts_with("invalid config value `ensemble.member.norm` = 0"),
            "{err}"
        );
    }

    #[test]
    fn spread_members_start_evenly_spaced_with_the_norm_and_a_seeded_rotation() {
        use crate::{Ensemble, EnsembleConfig, MemberConfig};
        let cfg = |init| EnsembleConfig {
            member: MemberConfig::Wind(WindMemberConfig {
                init,
                ..WindMemberConfig::default()
            }),
            ..EnsembleConfig::default()
        };
        let norm = WindMemberConfig::default().norm;
        let spread = |seed| {
            Ensemble::<f64>::new(&cfg(WindInit::Spread), 2, 2, &Seeds::new(seed))
                .unwrap()
                .learned_winds()
                .unwrap()
        };
        let winds = spread(3);
        let k = winds.len();
        assert_eq!(k, 4);
        for (i, w) in winds.iter().enumerate() {
            assert!((w[0].hypot(w[1]) - norm).abs() < 1e-12, "member {i}: {w:?}");
            // Member i + 1 is member i turned by 2π/|Z|.
            let next = winds[(i + 1) % k];
            let turn =
                (next[1].atan2(next[0]) - w[1].atan2(w[0])).rem_euclid(std::f64::consts::TAU);
            assert!(
                (turn - std::f64::consts::TAU / k as f64).abs() < 1e-9,
                "turn {turn}"
            );
        }
        assert_eq!(spread(3), winds, "the same seed gives the same start");
        assert_ne!(spread(4), winds, "another seed turns the spread");
        let random = Ensemble::<f64>::new(&cfg(WindInit::Random), 2, 2, &Seeds::new(3))
            .unwrap()
            .learned_winds()
            .unwrap();
        assert_ne!(random, winds);
    }

    #[test]
    fn a_spread_start_outside_the_plane_is_a_config_error() {
        let cfg = WindMemberConfig {
            init: WindInit::Spread,
            ..WindMemberConfig::default()
        };
        let err = cfg
            .validate("ensemble.member", 3, 3)
            .unwrap_err()
            .to_string();
        assert!(err.contains("ensemble.member.init"), "{err}");
        assert!(err.contains("3 dimensions"), "{err}");
        assert!(cfg.validate("ensemble.member", 2, 2).is_ok());
    }
}
