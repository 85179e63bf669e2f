//! What a fit reports: sizes, each stage's own report, the residual scaling chosen and
//! the time spent.

use serde::{Deserialize, Serialize};

use crate::lmc::GpFitReport;
use crate::mean::{EnsembleReport, MlpReport};

/// The NN part of a fit report.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MeanReport {
    /// A single Gaussian MLP.
    Mlp(MlpReport),
    /// The ensemble.
    Ensemble(EnsembleReport),
}

/// What one refit did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FitReport {
    /// Model version after this fit.
    pub version: u64,
    /// Transitions fit on.
    pub num_transitions: usize,
    /// Training / validation split sizes.
    pub num_train: usize,
    /// Validation split size.
    pub num_val: usize,
    /// The NN stage.
    pub mean: MeanReport,
    /// The GP stage (GP kind only).
    pub gp: Option<GpFitReport>,
    /// Outputs whose GP residuals were scaled by the NN head's standard deviation.
    #[serde(default)]
    pub scaled_outputs: Vec<bool>,
    /// Per output, the power of the NN head's standard deviation the residuals were
    /// divided by (0: unscaled; see [`ResidualScaling`](super::ResidualScaling)).
    #[serde(default)]
    pub scaling_exponents: Vec<f64>,
    /// Per output, the log-likelihood gain per point that scaling would bring (what
    /// [`ResidualScaling::Auto`](super::ResidualScaling::Auto) compares with its threshold).
    #[serde(default)]
    pub scaling_gains: Vec<f64>,
    /// Seconds in the NN stage.
    pub seconds_mean: f64,
    /// Seconds in the GP stage.
    pub seconds_gp: f64,
    /// Total seconds.
    pub seconds: f64,
}
