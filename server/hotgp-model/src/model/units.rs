//! Units. Inputs and targets are z-scored over all the data of a fit; the GP works in
//! z-scored residual units on top of the NN's normalized targets. [`Normalizers`] holds
//! the shifts and scales of one fit and [`to_raw`] maps a prediction back: with target
//! scale $s_y$, residual shift/scale $e_m, s_e$ and residual unit $u$ (see
//! [`ResidualScaling`](super::ResidualScaling)),
//! $\mu = m_y + s_y\odot(\mathrm{NN}(x) + u\,e_m) + (s_y u s_e)\odot\mu_{gp}$ and
//! $\Sigma_{ij} = (s_y u s_e)_i (s_y u s_e)_j \Sigma_{gp,ij}$.

use faer::Mat;
use serde::{Deserialize, Serialize};

use crate::normalize::Normalizer;
use crate::{PartialPrediction, Prediction};

/// The shifts and scales of one fit, and the per-output records that go with them.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub(crate) struct Normalizers {
    /// Of the inputs `[s, a]`.
    pub input: Normalizer,
    /// Of the targets `[s' − s, r]`.
    pub target: Normalizer,
    /// Residual shift/scale in NN (normalized-target) units (GP kind).
    pub residual: Normalizer,
    /// Per output, the power of the NN head's standard deviation its residuals are
    /// divided by (0: not scaled).
    pub scale_exponents: Vec<f64>,
    /// Outputs whose every training target was the same value (Reacher-v5's target
    /// position never changes within an episode): predicted as that value exactly, with
    /// no covariance with the rest (see [`pin_constant_outputs`](super::constant::pin_constant_outputs)).
    pub constant_outputs: Vec<bool>,
}

/// Map a prediction in normalized residual units to raw target units (see the module
/// docs).
///
/// `nn` is the NN mean and the per-input residual unit (see
/// [`ResidualScaling`](super::ResidualScaling)), both in
/// normalized target units.
pub(crate) fn to_raw(
    p: &mut Prediction,
    target: &Normalizer,
    nn: Option<(&Mat<f64>, &Mat<f64>)>,
    residual: &Normalizer,
) {
    let t = p.t;
    let mut scale = vec![0.0; t];
    for i in 0..p.n {
        for j in 0..t {
            let (m, u) = nn.map_or((0.0, 1.0), |(m, u)| (m[(i, j)], u[(i, j)]));
            scale[j] = target.std[j] * u * residual.std[j];
            let v = &mut p.mean[i * t + j];
            *v = target.mean[j] + target.std[j] * (m + u * residual.mean[j]) + scale[j] * *v;
        }
        let c = &mut p.cov[i * t * t..(i + 1) * t * t];
        for a in 0..t {
            for b in 0..t {
                c[a * t + b] *= scale[a] * scale[b];
            }
        }
    }
}

/// [`to_raw`] for a partial prediction.
pub(crate) fn partial_to_raw(
    p: &mut PartialPrediction,
    target: &Normalizer,
    nn: Option<(&Mat<f64>, &Mat<f64>)>,
    residual: &Normalizer,
) {
    let t = p.t;
    let with_cov = p.has_cov();
    let mut scale = vec![0.0; t];
    for i in 0..p.n {
        for j in 0..t {
            let (m, u) = nn.map_or((0.0, 1.0), |(m, u)| (m[(i, j)], u[(i, j)]));
            scale[j] = target.std[j] * u * residual.std[j];
            let v = &mut p.mean[i * t + j];
            *v = target.mean[j] + target.std[j] * (m + u * residual.mean[j]) + scale[j] * *v;
        }
        if with_cov {
            for j in 0..t {
                p.var[i * t + j] *= scale[j] * scale[j];
                p.reward_cov[i * t + j] *= scale[j] * scale[t - 1];
            }
        }
    }
}
