//! Dynamics members: each predicts the mean `f_θz(s, a)` of a fixed-variance Gaussian
//! `q_θ(s'|s,a,z) = N(s'; f_θz(s, a), σ² I)` (paper F.2).
//!
//! Two kinds sit behind the object-safe [`Member`] trait: [`WindMember`], the toy's learnable
//! wind vector of fixed norm (paper H.2), and [`MlpMember`], a residual MLP for real
//! environments. [`MemberConfig`] is the one place where a config turns into a member.

mod mlp;
mod wind;

use std::fmt;

use midl_core::nn::MlpWorkspace;
use midl_core::rng::Rng;
use midl_core::{Float, Mat, MatRef, ParamId, ParamStore, Tape, Var};
use serde::{Deserialize, Serialize};

pub use mlp::{MlpMember, MlpMemberConfig};
pub use wind::{WindInit, WindMember, WindMemberConfig};

use crate::Result;

/// One dynamics model of the ensemble: the mean of `q_θ(s'|s,a,z)`.
///
/// Its parameters live in the ensemble's [`ParamStore`]; the member holds only their ids, so
/// the same member evaluates any store of the same layout. Object safe: an ensemble holds
/// `Box<dyn Member<T>>`.
pub trait Member<T: Float = f32>: fmt::Debug + Send + Sync {
    /// The member's parameters in its store.
    fn params(&self) -> &[ParamId];

    /// On the tape: `s: (n, state_dim), a: (n, action_dim) -> (n, state_dim)`, the predicted
    /// mean of `s'`.
    fn predict(&self, tape: &mut Tape<T>, store: &ParamStore<T>, s: Var, a: Var) -> Var;

    /// Without a tape, the same values as [`predict`](Self::predict), written into `out`
    /// (resized to `(n, state_dim)`). Allocates nothing once `ws` and `out` have served a batch
    /// this large.
    fn predict_into(
        &self,
        store: &ParamStore<T>,
        s: MatRef<'_, T>,
        a: MatRef<'_, T>,
        ws: &mut MemberWorkspace<T>,
        out: &mut Mat<T>,
    );

    /// The wind vector `w`, for members that are one ([`WindMember`]); `None` otherwise.
    fn wind(&self, store: &ParamStore<T>) -> Option<Vec<f64>> {
        let _ = store;
        None
    }
}

/// Buffers for [`Member::predict_into`], sized by the first call.
#[derive(Clone, Debug)]
pub struct MemberWorkspace<T> {
    /// The input `[s, a]` of an MLP member.
    sa: Mat<T>,
    /// The MLP's activations.
    mlp: MlpWorkspace<T>,
}

impl<T: Float> MemberWorkspace<T> {
    /// Empty buffers.
    pub fn new() -> Self {
        Self {
            sa: Mat::new(),
            mlp: MlpWorkspace::new(),
        }
    }

    /// How the passes run from now on.
    pub fn set_exec(&mut self, exec: midl_core::Exec) {
        self.mlp.set_exec(exec);
    }
}

impl<T: Float> Default for MemberWorkspace<T> {
    fn default() -> Self {
        Self::new()
    }
}

/// Which kind of member the ensemble holds, with its settings. In a config file:
/// `member = { kind = "wind", norm = 0.2828 }` or `member = { kind = "mlp", hidden = [512, 512] }`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum MemberConfig {
    /// A learnable wind vector of fixed norm, `s' = s + a + w` (the toy, paper H.2).
    Wind(WindMemberConfig),
    /// An MLP, residual `s' = s + MLP([s, a])` by default.
    Mlp(MlpMemberConfig),
}

impl Default for MemberConfig {
    /// A residual MLP with [`MlpMemberConfig::default`], the member for real environments.
    fn default() -> Self {
        MemberConfig::Mlp(MlpMemberConfig::default())
    }
}

impl MemberConfig {
    /// Checks every value against its documented range; `key` is the config's own key
    /// (`ensemble.member`), used in error messages.
    pub fn validate(&self, key: &str, state_dim: usize, action_dim: usize) -> Result<()> {
        match self {
            MemberConfig::Wind(c) => c.validate(key, state_dim, action_dim),
            MemberConfig::Mlp(c) => c.validate(key),
        }
    }

    /// Builds one member, registering its parameters in `store` under `prefix`
    /// (`members.{k}`), drawn with `rng`.
    ///
    /// # Errors
    /// [`crate::Error::InvalidConfig`] as [`validate`](Self::validate).
    pub fn build<T: Float>(
        &self,
        store: &mut ParamStore<T>,
        prefix: &str,
        state_dim: usize,
        action_dim: usize,
        rng: &mut Rng,
    ) -> Result<Box<dyn Member<T>>> {
        self.validate("member", state_dim, action_dim)?;
        Ok(match self {
            MemberConfig::Wind(c) => Box::new(WindMember::new(store, prefix, state_dim, c, rng)),
            MemberConfig::Mlp(c) => {
                Box::new(MlpMember::new(store, prefix, state_dim, action_dim, c, rng))
            }
        })
    }
}
