//! An MLP member, residual `f(s, a) = s + MLP([s, a])` (the default, for real environments)
//! or direct `f(s, a) = MLP([s, a])` (URLB's Disagreement ensemble).

use midl_core::nn::{Activation, Mlp, MlpConfig};
use midl_core::rng::Rng;
use midl_core::{Float, Mat, MatRef, ParamId, ParamStore, Tape, Var};
use serde::{Deserialize, Serialize};

use super::{Member, MemberWorkspace};
use crate::error::invalid;
use crate::Result;

/// Settings of an [`MlpMember`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MlpMemberConfig {
    /// Hidden widths; every entry positive, possibly none (a linear model). Default
    /// `[512, 512]`, TD-MPC's `mlp_dim` for its dynamics network.
    pub hidden: Vec<usize>,
    /// Non-linearity after each hidden layer. Default ELU, as TD-MPC's dynamics.
    pub activation: Activation,
    /// A layer norm after each hidden linear layer. Default off (TD-MPC's dynamics has none).
    pub layer_norm: bool,
    /// Whether the network predicts the change of state, `f = s + MLP([s, a])` (default
    /// `true`, usual for dynamics models: an untrained member starts near the identity), or
    /// `s'` itself, `f = MLP([s, a])`, as URLB's Disagreement and ICM forward models do
    /// (`agent/disagreement.py`).
    pub residual: bool,
}

impl Default for MlpMemberConfig {
    fn default() -> Self {
        Self {
            hidden: vec![512, 512],
            activation: Activation::Elu,
            layer_norm: false,
            residual: true,
        }
    }
}

impl MlpMemberConfig {
    /// Checks that every hidden width is positive.
    pub fn validate(&self, key: &str) -> Result<()> {
        if self.hidden.contains(&0) {
            return Err(invalid(
                &format!("{key}.hidden"),
                format!("{:?}", self.hidden),
                "hidden widths must be positive",
            ));
        }
        Ok(())
    }
}

/// `f(s, a) = s + MLP([s, a])`: the network predicts the change of state, as is usual for
/// dynamics models, so an untrained member starts near the identity; or, with
/// [`MlpMemberConfig::residual`] off, `f(s, a) = MLP([s, a])`. Parameters are
/// `{prefix}.0.weight`, `{prefix}.0.bias`, ... in `torch.nn.Sequential` numbering (see
/// [`Mlp::new`]).
#[derive(Clone, Debug, PartialEq)]
pub struct MlpMember {
    mlp: Mlp,
    params: Vec<ParamId>,
    state_dim: usize,
    action_dim: usize,
    residual: bool,
}

impl MlpMember {
    /// Registers the network under `prefix`, `[state_dim + action_dim, hidden.., state_dim]`,
    /// initialised as [`MlpConfig`]'s default (orthogonal, zero biases), drawn with `rng`.
    ///
    /// # Panics
    /// If a hidden width is zero or a name is taken.
    #[track_caller]
    pub fn new<T: Float>(
        store: &mut ParamStore<T>,
        prefix: &str,
        state_dim: usize,
        action_dim: usize,
        cfg: &MlpMemberConfig,
        rng: &mut Rng,
    ) -> Self {
        let mut dims = vec![state_dim + action_dim];
        dims.extend(&cfg.hidden);
        dims.push(state_dim);
        let mlp_cfg = MlpConfig {
            activation: cfg.activation,
            layer_norm: cfg.layer_norm,
            ..MlpConfig::new(&dims)
        };
        let mlp = Mlp::new(store, prefix, &mlp_cfg, rng);
        let params = mlp.params();
        Self {
            mlp,
            params,
            state_dim,
            action_dim,
            residual: cfg.residual,
        }
    }

    /// The network (it predicts `s' − s` when residual, else `s'`).
    pub fn mlp(&self) -> &Mlp {
        &self.mlp
    }
}

impl<T: Float> Member<T> for MlpMember {
    fn params(&self) -> &[ParamId] {
        &self.params
    }

    #[track_caller]
    fn predict(&self, tape: &mut Tape<T>, store: &ParamStore<T>, s: Var, a: Var) -> Var {
        assert_eq!(
            tape.shape(s).1,
            self.state_dim,
            "MlpMember: s must be (n, state_dim)"
        );
        assert_eq!(
            tape.shape(a).1,
            self.action_dim,
            "MlpMember: a must be (n, action_dim)"
        );
        let sa = tape.concat_cols(&[s, a]);
        let delta = self.mlp.forward(tape, store, sa);
        if self.residual {
            tape.add(s, delta)
        } else {
            delta
        }
    }

    #[track_caller]
    fn predict_into(
        &self,
        store: &ParamStore<T>,
        s: MatRef<'_, T>,
        a: MatRef<'_, T>,
        ws: &mut MemberWorkspace<T>,
        out: &mut Mat<T>,
    ) {
        let (n, ds, da) = (s.nrows(), self.state_dim, self.action_dim);
        assert_eq!(s.ncols(), ds, "MlpMember: s must be (n, state_dim)");
        assert_eq!(
            (a.nrows(), a.ncols()),
            (n, da),
            "MlpMember: a must be (n, action_dim)"
        );
        ws.sa.resize_with(n, ds + da, |_, _| T::ZERO);
        ws.sa.as_mut().subcols_mut(0, ds).copy_from(s);
        ws.sa.as_mut().subcols_mut(ds, da).copy_from(a);
        let delta = self
            .mlp
            .forward_inference(store, ws.sa.as_ref(), &mut ws.mlp);
        out.resize_with(n, ds, |_, _| T::ZERO);
        for j in 0..ds {
            let o = out.col_as_slice_mut(j);
            for (i, o) in o.iter_mut().enumerate() {
                *o = if self.residual {
                    s[(i, j)] + delta[(i, j)]
                } else {
                    delta[(i, j)]
                };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use midl_core::rng::Seeds;

    use super::*;

    #[test]
    fn predict_into_matches_the_tape_and_names_follow_sequential() {
        let mut store = ParamStore::<f64>::new();
        let cfg = MlpMemberConfig {
            hidden: vec![8, 8],
            ..MlpMemberConfig::default()
        };
        let m = MlpMember::new(
            &mut store,
            "members.0",
            3,
            2,
            &cfg,
            &mut Seeds::new(0).fork("member", 0),
        );
        assert_eq!(
            store.name(Member::<f64>::params(&m)[0]),
            "members.0.0.weight"
        );
        assert_eq!(store.name(Member::<f64>::params(&m)[5]), "members.0.4.bias");
        let s = Mat::from_fn(5, 3, |i, j| (i as f64 - j as f64) * 0.3);
        let a = Mat::from_fn(5, 2, |i, j| (i * j) as f64 * 0.1);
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
        for i in 0..5 {
            for j in 0..3 {
                assert!((out[(i, j)] - tape.value(p)[(i, j)]).abs() < 1e-12);
            }
        }
    }
}
