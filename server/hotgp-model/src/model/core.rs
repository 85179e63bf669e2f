//! What predicts transitions: the NN mean with its residual GP, or the MBPO ensemble.
//! Each kind owns only its own parts, fits them on normalized data and predicts in
//! normalized target units; [`HotGpModel`](super::HotGpModel) does the rest.

use std::sync::Arc;
use std::time::Instant;

use faer::{Mat, MatRef};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::constant::{embed, embed_partial, gp_columns, gp_columns_to_fit};
use super::scaling::{choose_scaling, column_gains, residual_unit};
use super::units::{partial_to_raw, to_raw, Normalizers};
use super::{Dims, MeanReport, ModelConfig, ModelKind, ResidualSource};
use crate::lmc::{GpFitReport, GpPredictor, ResidualGp};
use crate::mean::{GaussianEnsemble, GaussianMlp};
use crate::normalize::Normalizer;
use crate::{ModelError, PartialPrediction, Prediction};

/// The model's predictor, one variant per [`ModelKind`].
// One per model, never in a collection: boxing the larger variant would buy nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug)]
pub(crate) enum Core {
    /// NN mean + residual GP.
    Gp(GpCore),
    /// Probabilistic NN ensemble.
    Ensemble(GaussianEnsemble),
}

/// The NN mean, the residual GP and what prediction precomputes from it.
#[derive(Clone)]
pub(crate) struct GpCore {
    /// The Gaussian MLP whose mean the GP corrects and whose variance head scales the
    /// residuals.
    pub nn: GaussianMlp,
    /// The residual GP with its optimizer state.
    pub gp: ResidualGp,
    /// Built after each fit (and on load); shared by the model's clones.
    pub predictor: Option<Arc<GpPredictor>>,
}

impl std::fmt::Debug for GpCore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpCore")
            .field("nn", &self.nn)
            .field("fitted", &self.predictor.is_some())
            .finish_non_exhaustive()
    }
}

/// Normalized data of one fit and its split.
pub(crate) struct FitData<'a> {
    /// Normalized inputs, `n × D`.
    pub x: MatRef<'a, f64>,
    /// Normalized targets, `n × T`.
    pub y: MatRef<'a, f64>,
    /// Training rows.
    pub train: &'a [usize],
    /// Validation rows.
    pub val: &'a [usize],
    /// Outputs whose targets are all equal.
    pub constant_outputs: &'a [bool],
}

/// What a core's fit leaves for the model's normalizers and report.
pub(crate) struct Stage {
    /// The NN stage's report.
    pub mean: MeanReport,
    /// The GP stage's report (GP kind).
    pub gp: Option<GpFitReport>,
    /// Residual shift/scale (identity for the ensemble).
    pub residual: Normalizer,
    /// Per output, the power of the NN head's standard deviation dividing its residuals.
    pub scale_exponents: Vec<f64>,
    /// Per output, what scaling would gain ([`column_gains`]; empty for the ensemble).
    pub scaling_gains: Vec<f64>,
    /// Seconds in the NN stage.
    pub seconds_mean: f64,
    /// Seconds in the GP stage.
    pub seconds_gp: f64,
}

impl Core {
    /// A fresh, unfitted core of `config.kind`.
    pub fn new(dims: Dims, config: &ModelConfig) -> Result<Self, ModelError> {
        Ok(match config.kind {
            ModelKind::Gp => Core::Gp(GpCore {
                nn: GaussianMlp::new(dims.input(), dims.output(), &config.mlp, config.seed)?,
                gp: ResidualGp::new(config.gp.clone()),
                predictor: None,
            }),
            ModelKind::Ensemble => Core::Ensemble(GaussianEnsemble::new(
                dims.input(),
                dims.output(),
                &config.ensemble,
                config.seed,
            )?),
        })
    }

    /// Fit on normalized data (warm start from the current state).
    pub fn fit(&mut self, config: &ModelConfig, data: &FitData<'_>, rng: &mut ChaCha8Rng) -> Result<Stage, ModelError> {
        match self {
            Core::Gp(core) => core.fit(config, data, rng),
            Core::Ensemble(ens) => {
                let started = Instant::now();
                let report = ens.fit(data.x, data.y, data.train, data.val, rng)?;
                let t = data.y.ncols();
                Ok(Stage {
                    mean: MeanReport::Ensemble(report),
                    gp: None,
                    residual: Normalizer::identity(t),
                    scale_exponents: vec![0.0; t],
                    scaling_gains: Vec::new(),
                    seconds_mean: started.elapsed().as_secs_f64(),
                    seconds_gp: 0.0,
                })
            }
        }
    }

    /// The predictive distribution in raw units at normalized inputs `x`, constant
    /// outputs not yet pinned. The ensemble predicts with a random elite per row, drawn
    /// from `seed`.
    pub fn predict(&self, x: MatRef<'_, f64>, norm: &Normalizers, seed: u64) -> Result<Prediction, ModelError> {
        let t = norm.target.mean.len();
        match self {
            Core::Gp(core) => core.predict(x, norm),
            Core::Ensemble(ens) => {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let mut p = ens.predict_random_elite(x, &mut rng)?;
                to_raw(&mut p, &norm.target, None, &Normalizer::identity(t));
                Ok(p)
            }
        }
    }

    /// [`Core::predict`] without the full covariance: the means and, with `with_cov`, the
    /// variances and the covariances with the reward, in `O(T·Q)` per point.
    pub fn predict_partial(
        &self,
        x: MatRef<'_, f64>,
        norm: &Normalizers,
        seed: u64,
        with_cov: bool,
    ) -> Result<PartialPrediction, ModelError> {
        let t = norm.target.mean.len();
        match self {
            Core::Gp(core) => core.predict_partial(x, norm, with_cov),
            Core::Ensemble(ens) => {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let mut p = ens.predict_random_elite_partial(x, &mut rng, with_cov)?;
                partial_to_raw(&mut p, &norm.target, None, &Normalizer::identity(t));
                Ok(p)
            }
        }
    }
}

impl GpCore {
    /// Train the NN mean; take residuals on a random subsample (held-out by default: the
    /// NN did not train on them, so their spread is the one it meets on new inputs);
    /// scale and z-score them per output; fit the GP to the outputs that vary.
    fn fit(&mut self, config: &ModelConfig, data: &FitData<'_>, rng: &mut ChaCha8Rng) -> Result<Stage, ModelError> {
        let FitData {
            x,
            y,
            train,
            val,
            constant_outputs,
        } = *data;
        let t_mean = Instant::now();
        let nn_report = self.nn.fit(x, y, train, val, rng)?;
        let seconds_mean = t_mean.elapsed().as_secs_f64();
        let t_gp = Instant::now();
        let pool = match config.residuals {
            ResidualSource::HeldOut if val.len() >= 2 => val.to_vec(),
            _ => train.to_vec(),
        };
        let mut pick = pool;
        pick.shuffle(rng);
        pick.truncate(config.gp_subsample.max(2));
        let xs = Mat::<f64>::from_fn(pick.len(), x.ncols(), |i, j| x[(pick[i], j)]);
        let (nn_mean, nn_lv) = self.nn.predict(xs.as_ref())?;
        let raw_e = Mat::<f64>::from_fn(pick.len(), y.ncols(), |i, j| y[(pick[i], j)] - nn_mean[(i, j)]);
        let scaling_gains = column_gains(raw_e.as_ref(), nn_lv.as_ref());
        let scale_exponents = choose_scaling(
            config.residual_scaling,
            raw_e.as_ref(),
            nn_lv.as_ref(),
            config.auto_scaling_min_gain,
            config.max_scaling_exponent,
        );
        let e = Mat::<f64>::from_fn(pick.len(), y.ncols(), |i, j| {
            raw_e[(i, j)] / residual_unit(scale_exponents[j], nn_lv[(i, j)])
        });
        let residual = Normalizer::fit(e.as_ref());
        let en = residual.apply(e.as_ref());
        let cols = gp_columns_to_fit(constant_outputs);
        let en = Mat::<f64>::from_fn(en.nrows(), cols.len(), |i, k| en[(i, cols[k])]);
        let gp_report = self.gp.fit(xs.as_ref(), en.as_ref(), rng)?;
        self.predictor = Some(Arc::new(self.gp.predictor()?));
        Ok(Stage {
            mean: MeanReport::Mlp(nn_report),
            gp: Some(gp_report),
            residual,
            scale_exponents,
            scaling_gains,
            seconds_mean,
            seconds_gp: t_gp.elapsed().as_secs_f64(),
        })
    }

    /// `NN(x) + GP(x)`, each output's GP part in its residual unit, mapped to raw units.
    fn predict(&self, x: MatRef<'_, f64>, norm: &Normalizers) -> Result<Prediction, ModelError> {
        let t = norm.target.mean.len();
        let predictor = self.predictor.as_ref().ok_or(ModelError::NotFitted)?;
        let cols = gp_columns(&norm.constant_outputs, predictor.num_outputs(), t)?;
        let mut p = embed(predictor.predict(x), &cols, t);
        let (nn, unit) = self.nn_and_unit(x, norm)?;
        to_raw(&mut p, &norm.target, Some((&nn, &unit)), &norm.residual);
        Ok(p)
    }

    /// [`GpCore::predict`] without the full covariance ([`PartialPrediction`]).
    fn predict_partial(
        &self,
        x: MatRef<'_, f64>,
        norm: &Normalizers,
        with_cov: bool,
    ) -> Result<PartialPrediction, ModelError> {
        let t = norm.target.mean.len();
        let predictor = self.predictor.as_ref().ok_or(ModelError::NotFitted)?;
        let cols = gp_columns(&norm.constant_outputs, predictor.num_outputs(), t)?;
        let mut p = embed_partial(predictor.predict_partial(x, with_cov), &cols, t);
        let (nn, unit) = self.nn_and_unit(x, norm)?;
        partial_to_raw(&mut p, &norm.target, Some((&nn, &unit)), &norm.residual);
        Ok(p)
    }

    /// The NN mean at `x` and each output's residual unit there (normalized target units).
    fn nn_and_unit(&self, x: MatRef<'_, f64>, norm: &Normalizers) -> Result<(Mat<f64>, Mat<f64>), ModelError> {
        let (nn, lv) = self.nn.predict(x)?;
        let unit = Mat::<f64>::from_fn(lv.nrows(), lv.ncols(), |i, j| {
            residual_unit(norm.scale_exponents.get(j).copied().unwrap_or(0.0), lv[(i, j)])
        });
        Ok((nn, unit))
    }
}
