//! Covariance functions.
//!
//! One kernel is needed by HOT-GP: the scaled Matérn-5/2 with ARD lengthscales
//! ([`Matern52`]). Every kernel offers the same verbs: `matrix` (with what its backward
//! pass needs), `diag`, and `backward` (reverse mode to both inputs, the lengthscales and
//! the scale).

mod matern52;

pub(crate) use matern52::ensure_shape;
pub use matern52::{KernelEval, KernelGrad, Matern52};
