//! The whole HOT-GP model: normalizers, a core that predicts in normalized units (the NN
//! mean with its residual GP, or the MBPO ensemble in its place), prediction in raw units
//! and rollouts under a rule.
//!
//! One file per responsibility: [`config`](ModelConfig) (what configures a model),
//! `fit` (one refit), `core` (the two kinds of predictor), `scaling` (residual scaling
//! and the statistics that choose it), `constant` (outputs that never change), `units`
//! (normalized versus raw units), `predict` and `rollout`.
//!
//! Fit order (one refit): z-score inputs `[s, a]` and targets `[s' − s, r]` over all the
//! data; split 80/20; train the NN mean (warm start); take residuals `e = y − NN(x)` on
//! the **held-out** 20% ([`ResidualSource`]); scale them per output
//! ([`ResidualScaling`]) and z-score them; fit the GP to a random subsample of them.
//! Prediction maps everything back to raw units.

mod config;
mod constant;
mod core;
mod fit;
mod predict;
mod report;
mod rollout;
mod scaling;
mod units;

pub use config::{Dims, ModelConfig, ModelKind, ResidualScaling, ResidualSource, MAX_SCALING_EXPONENT};
pub(crate) use constant::gp_columns;
pub(crate) use core::{Core, GpCore};
pub use report::{FitReport, MeanReport};
pub use rollout::{Rollout, RolloutRule};
pub(crate) use units::Normalizers;

use crate::ModelError;

/// A HOT-GP model: fit it on transitions, then predict and roll out.
#[derive(Clone, Debug)]
pub struct HotGpModel {
    pub(crate) dims: Dims,
    pub(crate) config: ModelConfig,
    /// Completed fits.
    pub(crate) version: u64,
    /// `None` until the first fit.
    pub(crate) norm: Option<Normalizers>,
    pub(crate) core: Core,
    pub(crate) last_report: Option<FitReport>,
}

impl HotGpModel {
    /// A new, unfitted model.
    pub fn new(dims: Dims, config: ModelConfig) -> Result<Self, ModelError> {
        config.validate(dims)?;
        let core = Core::new(dims, &config)?;
        Ok(Self {
            dims,
            config,
            version: 0,
            norm: None,
            core,
            last_report: None,
        })
    }

    /// Dimensions.
    pub fn dims(&self) -> Dims {
        self.dims
    }

    /// Configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// Number of completed fits (0 = unfitted).
    pub fn version(&self) -> u64 {
        self.version
    }

    /// The last fit's report.
    pub fn last_report(&self) -> Option<&FitReport> {
        self.last_report.as_ref()
    }

    /// A new, unfitted model with these dims and config whose version count continues
    /// from this one's (a server's from-scratch refit must not make versions go back).
    pub fn fresh(&self) -> Result<Self, ModelError> {
        let mut m = Self::new(self.dims, self.config.clone())?;
        m.version = self.version;
        Ok(m)
    }

    /// This model with its version count raised to at least `version`, so its next fit
    /// is `version + 1` (a server whose stored snapshot of `version` is lost serves an
    /// unfitted model, and must not number its next fit below what it acknowledged).
    pub fn continuing_from(mut self, version: u64) -> Self {
        self.version = self.version.max(version);
        self
    }
}
