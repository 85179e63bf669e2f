//! Input and output checks shared by every rule: shapes, finiteness and variances of a
//! prediction, finiteness of what a rule draws.

use crate::{ModelError, PartialPrediction, Prediction};

/// Shape, finiteness and variance checks shared by all rules.
pub(crate) fn validate_prediction(pred: &Prediction) -> Result<(), ModelError> {
    let (n, t) = (pred.n, pred.t);
    check_mean(n, t, &pred.mean)?;
    if pred.cov.len() != n * t * t {
        return Err(ModelError::Dimension {
            what: "prediction covariance",
            expected: n * t * t,
            got: pred.cov.len(),
        });
    }
    ensure_finite(&pred.cov, "prediction covariance")?;
    check_variances(n, t, |i, j| pred.cov_of(i)[j * t + j])
}

/// The checks of [`validate_prediction`] on a partial prediction.
pub(crate) fn validate_partial(pred: &PartialPrediction, needs_cov: bool) -> Result<(), ModelError> {
    let (n, t) = (pred.n, pred.t);
    check_mean(n, t, &pred.mean)?;
    if !needs_cov {
        return Ok(());
    }
    for (what, v) in [
        ("prediction variances", &pred.var),
        ("prediction reward covariances", &pred.reward_cov),
    ] {
        if v.len() != n * t {
            return Err(ModelError::Dimension {
                what,
                expected: n * t,
                got: v.len(),
            });
        }
        ensure_finite(v, what)?;
    }
    check_variances(n, t, |i, j| pred.var[i * t + j])
}

/// At least one output, an `n × t` mean, every value finite.
fn check_mean(n: usize, t: usize, mean: &[f64]) -> Result<(), ModelError> {
    if t == 0 {
        return Err(ModelError::Dimension {
            what: "prediction outputs",
            expected: 1,
            got: 0,
        });
    }
    if mean.len() != n * t {
        return Err(ModelError::Dimension {
            what: "prediction mean",
            expected: n * t,
            got: mean.len(),
        });
    }
    ensure_finite(mean, "prediction mean")
}

/// A positive reward variance (the last output, which every rule divides by) and
/// non-negative state variances at every point; `var(i, j)` is output `j`'s at point `i`.
fn check_variances(n: usize, t: usize, var: impl Fn(usize, usize) -> f64) -> Result<(), ModelError> {
    let r = t - 1;
    for i in 0..n {
        let srr = var(i, r);
        if srr <= 0.0 {
            return Err(ModelError::InvalidParameter {
                name: "prediction covariance",
                reason: format!("reward variance at point {i} is {srr:e}; it must be > 0"),
            });
        }
        if let Some((j, v)) = (0..r).map(|j| (j, var(i, j))).find(|&(_, v)| v < 0.0) {
            return Err(ModelError::InvalidParameter {
                name: "prediction covariance",
                reason: format!("variance of state output {j} at point {i} is {v:e} < 0"),
            });
        }
    }
    Ok(())
}

/// `NonFinite { what }` unless every value is finite.
///
/// Branch-free and vectorizable: `x − x` is `0` for finite `x` and NaN for NaN/±∞, and NaN
/// survives the lane sums. (This scan of `Σ` is most of the cost of the cheap rules.)
#[allow(clippy::eq_op)] // `x - x` is the point.
pub(crate) fn ensure_finite(v: &[f64], what: &'static str) -> Result<(), ModelError> {
    let mut lanes = [0.0f64; 8];
    let mut chunks = v.chunks_exact(8);
    for c in &mut chunks {
        for (lane, x) in lanes.iter_mut().zip(c) {
            *lane += x - x;
        }
    }
    let ok = lanes.iter().all(|l| *l == 0.0) && chunks.remainder().iter().all(|x| x.is_finite());
    if ok {
        Ok(())
    } else {
        Err(ModelError::NonFinite { what })
    }
}
