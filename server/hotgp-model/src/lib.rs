//! # hotgp-model
//!
//! The math of HOT-GP (Hallucination-based Optimistic Thompson sampling with Gaussian
//! Processes), free of I/O and async so it can be read and reused on its own.
//!
//! A joint model of `y = [s' − s, r]` given `x = zscore([s, a])`:
//!
//! * a neural-network mean ([`mean`]), trained with a heteroscedastic Gaussian NLL;
//! * a residual Gaussian process ([`lmc`]): a linear model of coregionalization over
//!   whitened sparse variational GPs with scaled Matérn-5/2 ARD kernels ([`kernel`],
//!   [`variational`]) and a Gaussian likelihood with per-output, shared and low-rank
//!   correlated noise ([`likelihood`]);
//! * a [`Prediction`] per input: the mean and the **full** `T × T` covariance, whose
//!   reward–state block is what the optimistic rules in [`sampling`] condition on.
//!
//! All GP linear algebra is `f64` (faer for kernel matrices, Cholesky and GEMM).
//!
//! The types most users need are re-exported here: [`HotGpModel`] (fit, predict, roll
//! out), its [`ModelConfig`] and [`Dims`], the [`Transitions`] it fits on, the
//! [`Prediction`] it returns, the rollout rules ([`RolloutRule`], [`Rule`],
//! [`RewardScale`]) and [`ModelError`]. Where the model departs from the reference code,
//! and the measurements behind each departure: `docs/model.md`.

// Numerical kernels index several arrays with one loop variable; iterator chains
// would hide the math.
#![allow(clippy::needless_range_loop)]

pub mod error;
pub mod kernel;
pub mod likelihood;
pub mod linalg;
pub mod lmc;
pub mod mean;
pub mod model;
pub mod normalize;
pub mod optim;
pub mod positive;
pub mod prediction;
pub mod sampling;
pub mod snapshot;
pub mod synthetic;
pub mod variational;
mod vexp;

pub use error::ModelError;
pub use model::{Dims, FitReport, HotGpModel, ModelConfig, ModelKind, Rollout, RolloutRule};
pub use normalize::Transitions;
pub use prediction::{PartialPrediction, Prediction};
pub use sampling::{RewardScale, Rule};
