//! midl-core: the math under midl, and nothing about reinforcement learning.
//!
//! - Tensors are faer matrices, rows = batch, columns = features ([`Mat`]).
//! - [`Tape`]: reverse-mode autodiff on an arena tape that keeps its allocations across steps.
//! - [`nn`]: `Linear`, `LayerNorm`, `Mlp`, initialisers; [`ParamStore`] holds the parameters.
//! - [`optim`]: Adam, global-norm clipping, Polyak (EMA) updates.
//! - [`dist`]: Gaussian log-densities, mixture log-likelihood (paper Eq. 25) and its Jensen
//!   bound (Eq. 27), noise and categorical sampling.
//! - [`ot`]: log-domain Sinkhorn.
//! - [`rng`]: one run seed forked into named streams.
//! - [`checkpoint`]: safetensors in PyTorch's layout; [`snapshot`]: a component's learned
//!   state by name (tensors and counters), for checkpoints.
//! - [`alloc_count`]: counting allocations, for the tests that show a hot loop allocates nothing.
//!
//! Everything is generic over [`Float`] (`f32` for training, `f64` for gradient checks).
//! Parallelism is an argument, not a setting: the objects that do the work carry an [`Exec`]
//! (a [`Tape`], an [`nn::MlpWorkspace`], an [`optim::Adam`]), and [`gemm::matmul`] takes one.
//! It names the threads and the instruction set ([`Isa`]) of the kernels; neither changes the
//! bits, so a run gives the same numbers on one thread or two, on AVX2 or AVX-512 CPUs.

pub mod alloc_count;
pub mod checkpoint;
pub mod dist;
mod error;
mod exec;
mod float;
pub mod gemm;
pub mod kernels;
pub mod nn;
pub mod optim;
pub mod ot;
mod param;
pub mod rng;
pub mod snapshot;
mod tape;

pub use error::{Error, Result};
pub use exec::{Exec, Isa};
pub use faer::{Mat, MatMut, MatRef};
pub use float::Float;
pub use param::{ParamId, ParamStore};
pub use tape::{Tape, Var};
