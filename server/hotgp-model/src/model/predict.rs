//! Prediction in raw units: input checks, the core's prediction, constant outputs pinned.

use faer::{Mat, MatRef};

use super::constant::{constant_output_sd, pin_constant_outputs, pin_constant_partial};
use super::core::Core;
use super::units::Normalizers;
use super::HotGpModel;
use crate::normalize::{check_finite, inputs};
use crate::{ModelError, PartialPrediction, Prediction};

impl HotGpModel {
    pub(crate) fn check_dims(&self, state: usize, action: usize) -> Result<(), ModelError> {
        if state != self.dims.state {
            return Err(ModelError::Dimension {
                what: "state columns",
                expected: self.dims.state,
                got: state,
            });
        }
        if action != self.dims.action {
            return Err(ModelError::Dimension {
                what: "action columns",
                expected: self.dims.action,
                got: action,
            });
        }
        Ok(())
    }

    fn normalized_inputs(
        &self,
        states: MatRef<'_, f64>,
        actions: MatRef<'_, f64>,
    ) -> Result<(Mat<f64>, &Normalizers), ModelError> {
        let norm = self.norm.as_ref().ok_or(ModelError::NotFitted)?;
        self.check_dims(states.ncols(), actions.ncols())?;
        if states.nrows() != actions.nrows() {
            return Err(ModelError::Dimension {
                what: "actions rows",
                expected: states.nrows(),
                got: actions.nrows(),
            });
        }
        check_finite(states, "states")?;
        check_finite(actions, "actions")?;
        Ok((norm.input.apply(inputs(states, actions).as_ref()), norm))
    }

    /// Predictive mean and full covariance of `y = [s' − s, r]` in raw units (GP kind;
    /// for the ensemble, the prediction of a random elite per row drawn from `seed`).
    pub fn predict(
        &self,
        states: MatRef<'_, f64>,
        actions: MatRef<'_, f64>,
        seed: u64,
    ) -> Result<Prediction, ModelError> {
        let (x, norm) = self.normalized_inputs(states, actions)?;
        let mut p = self.core.predict(x.as_ref(), norm, seed)?;
        pin_constant_outputs(&mut p, &norm.constant_outputs, &norm.target.mean);
        if matches!(self.core, Core::Gp(_)) && p.mean.iter().chain(&p.cov).any(|v| !v.is_finite()) {
            return Err(ModelError::NonFinite { what: "prediction" });
        }
        Ok(p)
    }

    /// [`Self::predict`] without the full covariance: the means and, with `with_cov`, the
    /// variances and the covariances with the reward ([`PartialPrediction`]), computed in
    /// `O(T·Q)` per point; never an `n × T × T` array. The same values as the
    /// corresponding entries of `predict` up to round-off.
    pub fn predict_partial(
        &self,
        states: MatRef<'_, f64>,
        actions: MatRef<'_, f64>,
        seed: u64,
        with_cov: bool,
    ) -> Result<PartialPrediction, ModelError> {
        let (x, norm) = self.normalized_inputs(states, actions)?;
        let mut p = self.core.predict_partial(x.as_ref(), norm, seed, with_cov)?;
        pin_constant_partial(&mut p, &norm.constant_outputs, &norm.target.mean);
        if p.mean.iter().chain(&p.var).chain(&p.reward_cov).any(|v| !v.is_finite()) {
            return Err(ModelError::NonFinite { what: "prediction" });
        }
        Ok(p)
    }

    /// The NN mean's own prediction in raw units: mean and variance head (diagonal).
    /// GP kind only: an ensemble has no single NN mean ([`HotGpModel::predict`] is its
    /// prediction).
    pub fn predict_nn(
        &self,
        states: MatRef<'_, f64>,
        actions: MatRef<'_, f64>,
    ) -> Result<(Mat<f64>, Mat<f64>), ModelError> {
        let Core::Gp(core) = &self.core else {
            return Err(ModelError::InvalidParameter {
                name: "kind",
                reason: "an ensemble model has no single NN mean; use predict".into(),
            });
        };
        let (x, norm) = self.normalized_inputs(states, actions)?;
        let (m, lv) = core.nn.predict(x.as_ref())?;
        let t = self.dims.output();
        let pinned = |j: usize| norm.constant_outputs.get(j).copied().unwrap_or(false);
        let mean = Mat::from_fn(x.nrows(), t, |i, j| {
            if pinned(j) {
                norm.target.mean[j]
            } else {
                norm.target.mean[j] + norm.target.std[j] * m[(i, j)]
            }
        });
        let var = Mat::from_fn(x.nrows(), t, |i, j| {
            if pinned(j) {
                constant_output_sd(norm.target.mean[j]).powi(2)
            } else {
                norm.target.std[j].powi(2) * lv[(i, j)].exp()
            }
        });
        Ok((mean, var))
    }
}
