//! What configures a model: its kind, the NN / GP / ensemble settings, where the GP's
//! residuals come from and how they are scaled, and the model's dimensions.

use serde::{Deserialize, Serialize};

use crate::lmc::GpConfig;
use crate::mean::{EnsembleConfig, MlpConfig};
use crate::ModelError;

/// Which model predicts transitions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ModelKind {
    /// NN mean + LMC residual GP (HOT-GP and its GP baselines).
    #[default]
    Gp,
    /// Probabilistic NN ensemble (MBPO and optimistic MBPO).
    Ensemble,
}

/// Which residuals the GP is fit to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ResidualSource {
    /// Residuals on the validation split, which the NN did not train on: their spread is
    /// the spread the model meets on new inputs.
    #[default]
    HeldOut,
    /// Residuals on the NN's own training split (the reference code; too small, so the
    /// model is overconfident).
    InSample,
}

/// How residuals are scaled before the GP sees them.
///
/// The GP's likelihood is homoscedastic; dividing each residual by a power of the NN
/// variance head's standard deviation at its input makes its data closer to that, and
/// predictions are scaled back per input (heteroscedastic noise with the GP's
/// cross-output structure). Measurements behind the choices: `docs/model.md`
/// ("Residual scaling").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ResidualScaling {
    /// Divide every output's residuals by the NN head's standard deviation.
    NnStd,
    /// Use the residuals as they are (the reference).
    None,
    /// Per output, `NnStd` where the diagonal-Gaussian profile log-likelihood of its
    /// residuals rises by more than [`ModelConfig::auto_scaling_min_gain`] nats per point,
    /// $\tfrac12[\ln\overline{e_j^2} - \overline{\ln u_j^2} - \ln\overline{(e_j/u_j)^2}]$
    /// ($u$: the head's standard deviation), else `None`. The residuals are out-of-fold
    /// for the NN, so the test judges the head on points it did not train on.
    Auto,
    /// Per output, divide by the head's standard deviation raised to the power
    /// $\alpha_j \in [0, \alpha_{max}]$ ([`ModelConfig::max_scaling_exponent`]) that
    /// maximizes the same profile log-likelihood,
    /// $\max_\alpha -\ln\overline{e_j^2 u_j^{-2\alpha}} - \alpha\,\overline{\ln u_j^2}$
    /// (concave in α: one Newton solve); `Auto` is this restricted to α ∈ {0, 1}. A
    /// Gaussian profile can be pulled far off by heavy-tailed residuals, so α is kept
    /// within one grid step (0.05) of the exponent with the best 5-fold cross-validated
    /// likelihood of the same residuals.
    #[default]
    Fitted,
}

/// Default of [`ModelConfig::max_scaling_exponent`]: the largest exponent
/// [`ResidualScaling::Fitted`] gives the NN head's standard deviation.
///
/// With α ≤ 1 the residual unit $u^α$ lies between no scaling and the head's own sd.
/// Above 1 it spans more than the head does, and the GP carries mean and variance from
/// low-unit inputs to high-unit ones, where the unit multiplies them back: on a sparse
/// 0/1 reward that produced rewards in the tens (`docs/model.md`, "Residual scaling").
pub const MAX_SCALING_EXPONENT: f64 = 1.0;

/// Everything that configures a model. Unknown keys are rejected.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// GP or ensemble.
    pub kind: ModelKind,
    /// The NN mean (GP kind).
    pub mlp: MlpConfig,
    /// The residual GP (GP kind).
    pub gp: GpConfig,
    /// The ensemble (ensemble kind).
    pub ensemble: EnsembleConfig,
    /// Where the GP's residuals come from.
    pub residuals: ResidualSource,
    /// How residuals are scaled for the GP.
    pub residual_scaling: ResidualScaling,
    /// Residuals the GP is fit to per refit (random subsample).
    pub gp_subsample: usize,
    /// Least gain (nats per point) for [`ResidualScaling::Auto`] to scale an output.
    pub auto_scaling_min_gain: f64,
    /// Largest exponent [`ResidualScaling::Fitted`] may give the NN head's standard
    /// deviation, in `[0, 4]` (default [`MAX_SCALING_EXPONENT`]).
    pub max_scaling_exponent: f64,
    /// Seed of every random choice in fitting (splits, init, minibatches).
    pub seed: u64,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            kind: ModelKind::Gp,
            mlp: MlpConfig::default(),
            gp: GpConfig::default(),
            ensemble: EnsembleConfig::default(),
            residuals: ResidualSource::HeldOut,
            residual_scaling: ResidualScaling::Fitted,
            gp_subsample: 1000,
            auto_scaling_min_gain: 0.1,
            max_scaling_exponent: MAX_SCALING_EXPONENT,
            seed: 0,
        }
    }
}

impl ModelConfig {
    /// Reject values a fit cannot run with, naming the field. Every section is checked,
    /// whichever kind the model is, so a config is valid or not on its own.
    pub fn validate(&self, dims: Dims) -> Result<(), ModelError> {
        if dims.state == 0 {
            return Err(ModelError::InvalidParameter {
                name: "state_dim",
                reason: "must be positive".into(),
            });
        }
        self.gp.validate()?;
        if self.gp_subsample < 2 {
            return Err(ModelError::InvalidParameter {
                name: "gp_subsample",
                reason: "must be at least 2".into(),
            });
        }
        if !(0.0..=4.0).contains(&self.max_scaling_exponent) {
            return Err(ModelError::InvalidParameter {
                name: "max_scaling_exponent",
                reason: format!("must be in [0, 4], got {}", self.max_scaling_exponent),
            });
        }
        if !self.auto_scaling_min_gain.is_finite() {
            return Err(ModelError::InvalidParameter {
                name: "auto_scaling_min_gain",
                reason: "must be finite".into(),
            });
        }
        self.mlp.validate(dims.input(), dims.output())
    }
}

/// State and action dimensions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Dims {
    /// State dimension d.
    pub state: usize,
    /// Action dimension m.
    pub action: usize,
}

impl Dims {
    /// Input dimension D = d + m.
    pub fn input(&self) -> usize {
        self.state + self.action
    }
    /// Output dimension T = d + 1.
    pub fn output(&self) -> usize {
        self.state + 1
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::HotGpModel;

    /// The bound is a config field, checked when the model is made.
    #[test]
    fn max_scaling_exponent_is_validated() {
        let dims = Dims { state: 2, action: 1 };
        for bad in [-0.1, 4.5, f64::NAN] {
            let config = ModelConfig {
                max_scaling_exponent: bad,
                ..ModelConfig::default()
            };
            let err = HotGpModel::new(dims, config).err();
            assert!(
                matches!(
                    err,
                    Some(ModelError::InvalidParameter {
                        name: "max_scaling_exponent",
                        ..
                    })
                ),
                "{bad}: {err:?}"
            );
        }
        let config = ModelConfig {
            max_scaling_exponent: 2.0,
            ..ModelConfig::default()
        };
        assert!(HotGpModel::new(dims, config).is_ok());
    }
}
