//! Optimizers over a flat parameter vector: [`Adam`] for minibatch (stochastic) fits of
//! the GP and the NN, [`Lbfgs`] for deterministic full-batch objectives.

mod adam;
mod lbfgs;

pub use adam::{Adam, BETA1, BETA2, EPS};
pub use lbfgs::{axpy, dot, norm, Lbfgs};
