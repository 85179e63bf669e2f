//! Typed errors of the model library.

use thiserror::Error;

/// Everything that can go wrong in fitting, predicting or sampling.
///
/// Shape misuse by the caller panics (it is a bug); data- and numerics-dependent failures
/// come back as one of these.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ModelError {
    /// A Cholesky factorization failed even after adding the largest jitter allowed.
    #[error("matrix not positive definite at pivot {index} (jitter tried up to {jitter_tried:e})")]
    NotPositiveDefinite { index: usize, jitter_tried: f64 },
    /// Input data contained NaN or infinity.
    #[error("non-finite value in {what}")]
    NonFinite { what: &'static str },
    /// Not enough data to fit.
    #[error("need at least {needed} transitions to fit, have {have}")]
    NotEnoughData { needed: usize, have: usize },
    /// Dimensions that do not match the model.
    #[error("dimension mismatch for {what}: expected {expected}, got {got}")]
    Dimension {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    /// A parameter outside its valid range (e.g. a percentile outside (0, 1]).
    #[error("invalid parameter {name}: {reason}")]
    InvalidParameter { name: &'static str, reason: String },
    /// The model has not been fitted yet.
    #[error("model not fitted")]
    NotFitted,
    /// The neural-network backend failed.
    #[error("neural network: {0}")]
    Network(String),
    /// A snapshot could not be decoded.
    #[error("snapshot: {0}")]
    Snapshot(String),
}

impl From<candle_core::Error> for ModelError {
    fn from(e: candle_core::Error) -> Self {
        ModelError::Network(e.to_string())
    }
}
