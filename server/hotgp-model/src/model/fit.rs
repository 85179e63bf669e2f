//! One refit: normalize all the data, split it 80/20, fit the core, record what it chose.

use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::constant::constant_columns;
use super::core::FitData;
use super::units::Normalizers;
use super::{FitReport, HotGpModel};
use crate::mean::stable_split_train_val;
use crate::normalize::{Normalizer, Transitions};
use crate::ModelError;

/// Fewest transitions a fit accepts.
const MIN_FIT: usize = 10;

impl HotGpModel {
    /// Refit on all of `data` (warm start from the current weights).
    ///
    /// Inputs `[s, a]` and targets `[s' − s, r]` are z-scored over all the data; the
    /// split keeps each transition on its side as data grow
    /// ([`stable_split_train_val`]); the core then fits (see
    /// [`ModelKind`](super::ModelKind)). Random choices come from a stream seeded by
    /// `(config.seed, version)`, so a refit is reproducible.
    pub fn fit(&mut self, data: &Transitions) -> Result<FitReport, ModelError> {
        let started = Instant::now();
        data.validate()?;
        self.check_dims(data.states.ncols(), data.actions.ncols())?;
        let n = data.len();
        if n < MIN_FIT {
            return Err(ModelError::NotEnoughData {
                needed: MIN_FIT,
                have: n,
            });
        }
        // A fresh stream per fit, reproducible from (seed, version).
        let mut rng = ChaCha8Rng::seed_from_u64(self.config.seed ^ (self.version.wrapping_mul(0x9E37_79B9_7F4A_7C15)));
        let raw_x = data.inputs();
        let raw_y = data.targets();
        let input = Normalizer::fit(raw_x.as_ref());
        let target = Normalizer::fit(raw_y.as_ref());
        let constant_outputs = constant_columns(raw_y.as_ref());
        let x = input.apply(raw_x.as_ref());
        let y = target.apply(raw_y.as_ref());
        let (train, val) = stable_split_train_val(n, self.config.mlp.val_fraction, self.config.seed);
        let fit_data = FitData {
            x: x.as_ref(),
            y: y.as_ref(),
            train: &train,
            val: &val,
            constant_outputs: &constant_outputs,
        };
        let stage = self.core.fit(&self.config, &fit_data, &mut rng)?;
        self.norm = Some(Normalizers {
            input,
            target,
            residual: stage.residual,
            scale_exponents: stage.scale_exponents.clone(),
            constant_outputs,
        });
        self.version += 1;
        let report = FitReport {
            version: self.version,
            num_transitions: n,
            num_train: train.len(),
            num_val: val.len(),
            mean: stage.mean,
            gp: stage.gp,
            scaled_outputs: stage.scale_exponents.iter().map(|&a| a > 0.0).collect(),
            scaling_exponents: stage.scale_exponents,
            scaling_gains: stage.scaling_gains,
            seconds_mean: stage.seconds_mean,
            seconds_gp: stage.seconds_gp,
            seconds: started.elapsed().as_secs_f64(),
        };
        self.last_report = Some(report.clone());
        Ok(report)
    }
}
