//! The whole HOT-GP model: normalizers, the neural-network mean, the residual GP (or the
//! MBPO ensemble in its place), prediction in raw units and rollouts under a rule.
//!
//! Fit order (one refit): z-score inputs `[s, a]` and targets `[s' − s, r]` over all the
//! data; split 80/20; train the NN mean (warm start); take residuals
//! `e = y − NN(x)` — by default on the **held-out** 20% (out-of-fold: the NN did not train
//! on them, so their spread is the spread the model will meet on new inputs; the
//! reference uses in-sample residuals, which are too small); z-score the residuals per
//! output; fit the GP to a random subsample of them. Prediction maps everything back:
//! with target scale $s_y$, residual shift/scale $e_m, s_e$:
//! $\mu = m_y + s_y\odot(\mathrm{NN}(x) + e_m) + (s_y s_e)\odot\mu_{gp}$ and
//! $\Sigma_{ij} = (s_y s_e)_i (s_y s_e)_j \Sigma_{gp,ij}$.

use std::time::Instant;

use faer::{Mat, MatRef};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::lmc::{GpConfig, GpFitReport, GpPredictor, ResidualGp};
use crate::mean::{
    stable_split_train_val, EnsembleConfig, EnsembleReport, GaussianEnsemble, GaussianMlp, MlpConfig, MlpReport,
};
use crate::normalize::{check_finite, inputs, Normalizer, Transitions};
use crate::sampling::{draw, draw_partial, hucrl_random_search_partial, partial_rule, Rule};
use crate::{ModelError, PartialPrediction, Prediction};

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
    /// Residuals on the validation split, which the NN did not train on.
    #[default]
    HeldOut,
    /// Residuals on the NN's own training split (the reference code).
    InSample,
}

/// How residuals are scaled before the GP sees them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ResidualScaling {
    /// Divide each residual by the NN variance head's standard deviation at its input, so
    /// the GP's homoscedastic likelihood sees roughly homoscedastic data; predictions are
    /// scaled back per input (heteroscedastic noise with the GP's cross-output structure).
    NnStd,
    /// Use the residuals as they are (the reference).
    None,
    /// Per output, `NnStd` where it makes the GP's residuals better described, else
    /// `None`: output `j` is scaled when the diagonal-Gaussian profile log-likelihood of
    /// its residuals rises by more than `auto_scaling_min_gain` nats per point,
    /// $\tfrac12[\ln\overline{e_j^2} - \overline{\ln u_j^2} - \ln\overline{(e_j/u_j)^2}]$
    /// ($u$: the NN head's standard deviation). Those are the residuals the GP is fit to,
    /// out-of-fold for the NN, so the test judges the variance head on points it did not
    /// train on. Measured (bench/quality, 300 GP epochs, plain-NLL mean): scaling every
    /// output took HalfCheetah-v5's held-out NLL from −7.6 to −10.3 and its 50% coverage
    /// from 0.59 to 0.52, but Reacher-v5's NLL from −41.8 to −39.2, where that head's
    /// standard deviation barely tracked the size of the errors (rank correlation
    /// 0.05–0.2, vs ~0.4). Over the β-NLL mean `auto` scales 7 of Reacher-v5's 11
    /// outputs, and `none` instead costs 5.6 nats/pt (−40.9 vs −46.6).
    Auto,
    /// Per output, divide by the NN head's standard deviation raised to the power
    /// $\alpha_j \in [0, α_{max}]$ ([`ModelConfig::max_scaling_exponent`], default 1; see
    /// [`MAX_SCALING_EXPONENT`]) that maximizes the same profile
    /// log-likelihood, $\max_\alpha -\ln\overline{e_j^2 u_j^{-2\alpha}} - \alpha\,\overline{\ln u_j^2}$
    /// (concave in α: one Newton solve). `auto` is this restricted to α ∈ {0, 1}; a head
    /// fit in-sample tends to under-react to where its errors grow (α > 1) or to track
    /// them only partly (0 < α < 1). Measured with the bound at 2 (bench/quality, 5
    /// model seeds, same run): Reacher-v5's held-out NLL −37.42 vs −36.94 for `auto` and
    /// 50% coverage 0.547 vs 0.572, better NLL on every seed (fitted α 0.51–1.97, median
    /// 1.27, on its varying outputs); HalfCheetah-v5 better on every seed too (α
    /// 0.60–1.07, median 0.85). At the default bound of 1: −37.15 and 0.560 on Reacher-v5,
    /// −11.09 (vs −11.08) on HalfCheetah-v5.
    ///
    /// The profile is that of a Gaussian, and heavy-tailed residuals can pull its optimum
    /// far from what predicts new residuals, so α is kept within one grid step (0.05) of
    /// the exponent whose 5-fold cross-validated likelihood of the same residuals is
    /// highest. On both benchmark tasks the two agree on every output (so α is the
    /// profile optimum). On a sparse 0/1 reward (a Reacher-v5 training run's first 13250
    /// transitions, where the head sits at its lower clamp for most points and is sure
    /// of, but wrong about, a few) the profile gave α = 1.82: the reward's sd at the
    /// head's upper clamp came out ~220× the errors there (σ_r 81 for a 0/1 reward) and
    /// its mean was wrecked. Cross-validation gives 0.4.
    #[default]
    Fitted,
}

/// Default of [`ModelConfig::max_scaling_exponent`], the largest exponent
/// [`ResidualScaling::Fitted`] gives the NN head's standard deviation.
///
/// With α ≤ 1 the residual unit $u^α$ interpolates (geometrically) between no scaling
/// and the head's own sd. Above 1 the unit spans more than the head does, and the GP,
/// fit to residuals in that unit, carries its mean and variance from low-unit inputs to
/// high-unit ones, where the unit multiplies them back: in a sparse-reward training
/// run's warm refits α ≈ 1.45–1.95 (profile and cross-validation agreeing) gave a 0/1
/// reward a mean up to 42 and an sd up to 34 (99th percentiles at stored states; the
/// imagined reward averaged 1.03 and 1.28 per step at two refits). Under this bound the
/// same refits stay sane. From-scratch fits on dense rewards gain from α up to 2
/// (Reacher-v5, 5 model seeds: held-out NLL −37.42 vs −37.15 at 1), which
/// `max_scaling_exponent: 2` restores.
pub const MAX_SCALING_EXPONENT: f64 = 1.0;

/// Step of the grid of exponents [`ResidualScaling::Fitted`] cross-validates.
const EXPONENT_GRID_STEP: f64 = 0.05;

/// Folds of that cross-validation.
const EXPONENT_CV_FOLDS: usize = 5;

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
    /// divided by (0: unscaled; see [`ResidualScaling`]).
    #[serde(default)]
    pub scaling_exponents: Vec<f64>,
    /// Per output, the log-likelihood gain per point that scaling would bring (what
    /// [`ResidualScaling::Auto`] compares with its threshold).
    #[serde(default)]
    pub scaling_gains: Vec<f64>,
    /// Seconds in the NN stage.
    pub seconds_mean: f64,
    /// Seconds in the GP stage.
    pub seconds_gp: f64,
    /// Total seconds.
    pub seconds: f64,
}

/// How a rollout turns a prediction into a transition.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RolloutRule {
    /// One of the rules of [`crate::sampling::Rule`].
    Draw(Rule),
    /// The reference code's H-UCRL random-search approximation (bugs fixed).
    HucrlSearch {
        /// Perturbation scale β.
        beta: f64,
        /// Candidates besides the mean.
        num_samples: usize,
        /// Clip of each perturbation (raw state-change units).
        clip: f64,
    },
}

/// Result of a rollout step.
#[derive(Clone, Debug)]
pub struct Rollout {
    /// `n × d` next states.
    pub next_states: Mat<f64>,
    /// `n` rewards.
    pub rewards: Vec<f64>,
    /// The predictive distribution used (raw units), if asked for.
    pub prediction: Option<Prediction>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub(crate) struct Normalizers {
    pub input: Normalizer,
    pub target: Normalizer,
    /// Residual shift/scale in NN (normalized-target) units (GP kind).
    pub residual: Normalizer,
    /// Per output, the power of the NN head's standard deviation its residuals are
    /// divided by (0: not scaled).
    pub scale_exponents: Vec<f64>,
    /// Outputs whose every training target was the same value (Reacher-v5's target
    /// position never changes within an episode): predicted as that value exactly, with
    /// no covariance with the rest (see [`pin_constant_outputs`]).
    pub constant_outputs: Vec<bool>,
}

/// Standard deviation given to a constant output's prediction, relative to
/// `max(1, |value|)`: small enough to be exact for any use, positive so that every
/// covariance stays positive definite (Cholesky, NLL, conditioning on a constant reward).
const CONSTANT_OUTPUT_REL_STD: f64 = 1e-9;

/// The standard deviation a constant output with this value is predicted with.
fn constant_output_sd(value: f64) -> f64 {
    CONSTANT_OUTPUT_REL_STD * value.abs().max(1.0)
}

/// Columns of `y` whose entries are all equal.
fn constant_columns(y: MatRef<'_, f64>) -> Vec<bool> {
    (0..y.ncols())
        .map(|j| (1..y.nrows()).all(|i| y[(i, j)] == y[(0, j)]))
        .collect()
}

/// The outputs the residual GP models: those that are not constant (all of them when
/// every output is). A constant output's residuals are the NN's junk around a value that
/// never moves, which the residual normalizer would blow up to unit variance: the GP
/// would spend a latent and its noise on them and could couple them with the rest.
fn gp_columns_to_fit(constant: &[bool]) -> Vec<usize> {
    let varying: Vec<usize> = (0..constant.len()).filter(|&j| !constant[j]).collect();
    if varying.is_empty() {
        (0..constant.len()).collect()
    } else {
        varying
    }
}

/// The outputs a fitted GP with `gp_outputs` outputs stands for, in a model with `t`:
/// every output (a GP fit on all of them, as snapshots before this rule hold), or
/// exactly the non-constant ones.
pub(crate) fn gp_columns(constant: &[bool], gp_outputs: usize, t: usize) -> Result<Vec<usize>, ModelError> {
    if gp_outputs == t {
        return Ok((0..t).collect());
    }
    let cols = if constant.len() == t {
        gp_columns_to_fit(constant)
    } else {
        Vec::new()
    };
    if cols.len() != gp_outputs {
        return Err(ModelError::Snapshot(format!(
            "the GP has {gp_outputs} outputs; the model has {t}, of which {} vary",
            cols.len()
        )));
    }
    Ok(cols)
}

/// `p` (over the outputs `cols`) placed into a `t`-output prediction; the other outputs
/// get mean 0 and no (co)variance until [`pin_constant_outputs`] fills them in.
fn embed(p: Prediction, cols: &[usize], t: usize) -> Prediction {
    if p.t == t {
        return p;
    }
    let g = p.t;
    let mut out = Prediction::zeros(p.n, t);
    for i in 0..p.n {
        for (a, &ca) in cols.iter().enumerate() {
            out.mean[i * t + ca] = p.mean[i * g + a];
            for (b, &cb) in cols.iter().enumerate() {
                out.cov[i * t * t + ca * t + cb] = p.cov[i * g * g + a * g + b];
            }
        }
    }
    out
}

/// Overwrites each constant output `j` of `p`: mean = its training value, variance
/// `(CONSTANT_OUTPUT_REL_STD · max(1, |value|))²`, covariance with every other output 0.
/// Without this such an output is a z-score of nothing (its normalizer scale is 1): the
/// NN and GP predict small junk there, so imagined rollouts drift a quantity that never
/// moves, and the GP may couple that junk with the reward.
fn pin_constant_outputs(p: &mut Prediction, constant: &[bool], value: &[f64]) {
    let t = p.t;
    for (j, _) in constant.iter().enumerate().filter(|(_, c)| **c) {
        let sd = constant_output_sd(value[j]);
        for i in 0..p.n {
            p.mean[i * t + j] = value[j];
            let c = &mut p.cov[i * t * t..(i + 1) * t * t];
            for k in 0..t {
                c[j * t + k] = 0.0;
                c[k * t + j] = 0.0;
            }
            c[j * t + j] = sd * sd;
        }
    }
}

/// [`embed`] for a partial prediction: `p` covers the outputs `cols`; its reward column
/// is the reward's only when the reward is among them (it is then the last of `cols`).
fn embed_partial(p: PartialPrediction, cols: &[usize], t: usize) -> PartialPrediction {
    if p.t == t {
        return p;
    }
    let g = p.t;
    let with_cov = p.has_cov();
    let mut out = PartialPrediction::zeros(p.n, t, with_cov);
    let reward_in_gp = cols.last() == Some(&(t - 1));
    for i in 0..p.n {
        for (a, &ca) in cols.iter().enumerate() {
            out.mean[i * t + ca] = p.mean[i * g + a];
            if with_cov {
                out.var[i * t + ca] = p.var[i * g + a];
                if reward_in_gp {
                    out.reward_cov[i * t + ca] = p.reward_cov[i * g + a];
                }
            }
        }
    }
    out
}

/// [`pin_constant_outputs`] for a partial prediction.
fn pin_constant_partial(p: &mut PartialPrediction, constant: &[bool], value: &[f64]) {
    let t = p.t;
    let r = t - 1;
    let with_cov = p.has_cov();
    for (j, _) in constant.iter().enumerate().filter(|(_, c)| **c) {
        let sd = constant_output_sd(value[j]);
        for i in 0..p.n {
            p.mean[i * t + j] = value[j];
            if !with_cov {
                continue;
            }
            p.var[i * t + j] = sd * sd;
            if j == r {
                for k in 0..t {
                    p.reward_cov[i * t + k] = 0.0;
                }
            }
            p.reward_cov[i * t + j] = if j == r { sd * sd } else { 0.0 };
        }
    }
}

/// A HOT-GP model: fit it on transitions, then predict and roll out.
#[derive(Clone)]
pub struct HotGpModel {
    pub(crate) dims: Dims,
    pub(crate) config: ModelConfig,
    pub(crate) version: u64,
    pub(crate) norm: Option<Normalizers>,
    pub(crate) nn: GaussianMlp,
    pub(crate) ensemble: Option<GaussianEnsemble>,
    pub(crate) gp: ResidualGp,
    pub(crate) predictor: Option<std::sync::Arc<GpPredictor>>,
    pub(crate) last_report: Option<FitReport>,
}

impl HotGpModel {
    /// A new, unfitted model.
    pub fn new(dims: Dims, config: ModelConfig) -> Result<Self, ModelError> {
        if dims.state == 0 {
            return Err(ModelError::InvalidParameter {
                name: "state_dim",
                reason: "must be positive".into(),
            });
        }
        config.gp.validate()?;
        if config.gp_subsample < 2 {
            return Err(ModelError::InvalidParameter {
                name: "gp_subsample",
                reason: "must be at least 2".into(),
            });
        }
        if !(0.0..=4.0).contains(&config.max_scaling_exponent) {
            return Err(ModelError::InvalidParameter {
                name: "max_scaling_exponent",
                reason: format!("must be in [0, 4], got {}", config.max_scaling_exponent),
            });
        }
        if !config.auto_scaling_min_gain.is_finite() {
            return Err(ModelError::InvalidParameter {
                name: "auto_scaling_min_gain",
                reason: "must be finite".into(),
            });
        }
        let nn = GaussianMlp::new(dims.input(), dims.output(), &config.mlp, config.seed)?;
        let ensemble = match config.kind {
            ModelKind::Ensemble => Some(GaussianEnsemble::new(
                dims.input(),
                dims.output(),
                &config.ensemble,
                config.seed,
            )?),
            ModelKind::Gp => None,
        };
        let gp = ResidualGp::new(config.gp.clone());
        Ok(Self {
            dims,
            config,
            version: 0,
            norm: None,
            nn,
            ensemble,
            gp,
            predictor: None,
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

    /// Refit on all of `data` (warm start from the current weights).
    pub fn fit(&mut self, data: &Transitions) -> Result<FitReport, ModelError> {
        let started = Instant::now();
        data.validate()?;
        self.check_dims(data.states.ncols(), data.actions.ncols())?;
        let n = data.len();
        const MIN_FIT: usize = 10;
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
        let t_mean = Instant::now();
        if let Some(ens) = self.ensemble.as_mut() {
            let rep = ens.fit(x.as_ref(), y.as_ref(), &train, &val, &mut rng)?;
            let seconds_mean = t_mean.elapsed().as_secs_f64();
            self.norm = Some(Normalizers {
                input,
                target,
                residual: Normalizer::identity(self.dims.output()),
                scale_exponents: vec![0.0; self.dims.output()],
                constant_outputs,
            });
            self.version += 1;
            let report = FitReport {
                version: self.version,
                num_transitions: n,
                num_train: train.len(),
                num_val: val.len(),
                mean: MeanReport::Ensemble(rep),
                gp: None,
                scaled_outputs: vec![false; self.dims.output()],
                scaling_exponents: vec![0.0; self.dims.output()],
                scaling_gains: Vec::new(),
                seconds_mean,
                seconds_gp: 0.0,
                seconds: started.elapsed().as_secs_f64(),
            };
            self.last_report = Some(report.clone());
            return Ok(report);
        }
        let nn_report = self.nn.fit(x.as_ref(), y.as_ref(), &train, &val, &mut rng)?;
        let seconds_mean = t_mean.elapsed().as_secs_f64();
        let t_gp = Instant::now();
        let pool = match self.config.residuals {
            ResidualSource::HeldOut if val.len() >= 2 => val.clone(),
            _ => train.clone(),
        };
        let mut pick = pool;
        pick.shuffle(&mut rng);
        pick.truncate(self.config.gp_subsample.max(2));
        let xs = Mat::<f64>::from_fn(pick.len(), x.ncols(), |i, j| x[(pick[i], j)]);
        let (nn_mean, nn_lv) = self.nn.predict(xs.as_ref())?;
        let raw_e = Mat::<f64>::from_fn(pick.len(), y.ncols(), |i, j| y[(pick[i], j)] - nn_mean[(i, j)]);
        let scaling_gains = column_gains(raw_e.as_ref(), nn_lv.as_ref());
        let scale_exponents = choose_scaling(
            self.config.residual_scaling,
            raw_e.as_ref(),
            nn_lv.as_ref(),
            self.config.auto_scaling_min_gain,
            self.config.max_scaling_exponent,
        );
        let e = Mat::<f64>::from_fn(pick.len(), y.ncols(), |i, j| {
            raw_e[(i, j)] / residual_unit(scale_exponents[j], nn_lv[(i, j)])
        });
        let residual = Normalizer::fit(e.as_ref());
        let en = residual.apply(e.as_ref());
        let cols = gp_columns_to_fit(&constant_outputs);
        let en = Mat::<f64>::from_fn(en.nrows(), cols.len(), |i, k| en[(i, cols[k])]);
        let gp_report = self.gp.fit(xs.as_ref(), en.as_ref(), &mut rng)?;
        self.predictor = Some(std::sync::Arc::new(self.gp.predictor()?));
        let seconds_gp = t_gp.elapsed().as_secs_f64();
        self.norm = Some(Normalizers {
            input,
            target,
            residual,
            scale_exponents: scale_exponents.clone(),
            constant_outputs,
        });
        self.version += 1;
        let report = FitReport {
            version: self.version,
            num_transitions: n,
            num_train: train.len(),
            num_val: val.len(),
            mean: MeanReport::Mlp(nn_report),
            gp: Some(gp_report),
            scaled_outputs: scale_exponents.iter().map(|&a| a > 0.0).collect(),
            scaling_exponents: scale_exponents,
            scaling_gains,
            seconds_mean,
            seconds_gp,
            seconds: started.elapsed().as_secs_f64(),
        };
        self.last_report = Some(report.clone());
        Ok(report)
    }

    fn check_dims(&self, state: usize, action: usize) -> Result<(), ModelError> {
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
        let t = self.dims.output();
        if let Some(ens) = &self.ensemble {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut p = ens.predict_random_elite(x.as_ref(), &mut rng)?;
            to_raw(&mut p, &norm.target, None, &Normalizer::identity(t));
            pin_constant_outputs(&mut p, &norm.constant_outputs, &norm.target.mean);
            return Ok(p);
        }
        let predictor = self.predictor.as_ref().ok_or(ModelError::NotFitted)?;
        let cols = gp_columns(&norm.constant_outputs, predictor.num_outputs(), t)?;
        let mut p = embed(predictor.predict(x.as_ref()), &cols, t);
        let (nn, lv) = self.nn.predict(x.as_ref())?;
        let unit = Mat::<f64>::from_fn(lv.nrows(), lv.ncols(), |i, j| {
            residual_unit(norm.scale_exponents.get(j).copied().unwrap_or(0.0), lv[(i, j)])
        });
        to_raw(&mut p, &norm.target, Some((&nn, &unit)), &norm.residual);
        pin_constant_outputs(&mut p, &norm.constant_outputs, &norm.target.mean);
        if p.mean.iter().chain(&p.cov).any(|v| !v.is_finite()) {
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
        let t = self.dims.output();
        let mut p = if let Some(ens) = &self.ensemble {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut p = ens.predict_random_elite_partial(x.as_ref(), &mut rng, with_cov)?;
            partial_to_raw(&mut p, &norm.target, None, &Normalizer::identity(t));
            p
        } else {
            let predictor = self.predictor.as_ref().ok_or(ModelError::NotFitted)?;
            let cols = gp_columns(&norm.constant_outputs, predictor.num_outputs(), t)?;
            let mut p = embed_partial(predictor.predict_partial(x.as_ref(), with_cov), &cols, t);
            let (nn, lv) = self.nn.predict(x.as_ref())?;
            let unit = Mat::<f64>::from_fn(lv.nrows(), lv.ncols(), |i, j| {
                residual_unit(norm.scale_exponents.get(j).copied().unwrap_or(0.0), lv[(i, j)])
            });
            partial_to_raw(&mut p, &norm.target, Some((&nn, &unit)), &norm.residual);
            p
        };
        pin_constant_partial(&mut p, &norm.constant_outputs, &norm.target.mean);
        if p.mean.iter().chain(&p.var).chain(&p.reward_cov).any(|v| !v.is_finite()) {
            return Err(ModelError::NonFinite { what: "prediction" });
        }
        Ok(p)
    }

    /// The NN mean's own prediction in raw units: mean and variance head (diagonal).
    pub fn predict_nn(
        &self,
        states: MatRef<'_, f64>,
        actions: MatRef<'_, f64>,
    ) -> Result<(Mat<f64>, Mat<f64>), ModelError> {
        let (x, norm) = self.normalized_inputs(states, actions)?;
        let (m, lv) = self.nn.predict(x.as_ref())?;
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

    /// One imagined step from each row of `states` under `actions`.
    pub fn rollout(
        &self,
        states: MatRef<'_, f64>,
        actions: MatRef<'_, f64>,
        rule: &RolloutRule,
        eta: Option<&[f64]>,
        seed: u64,
        return_prediction: bool,
    ) -> Result<Rollout, ModelError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let d = self.dims.state;
        // Candidates of the random search are scored by the reward mean alone.
        let reward_at = |deltas: &[f64]| -> Result<Vec<f64>, ModelError> {
            let s2 = Mat::<f64>::from_fn(states.nrows(), d, |i, j| states[(i, j)] + deltas[i * d + j]);
            let p = self.predict_partial(s2.as_ref(), actions, seed.wrapping_add(2), false)?;
            Ok((0..p.n).map(|i| p.mean[i * p.t + d]).collect())
        };
        // Only what the rule reads is computed: the full n × T × T covariance for the
        // rules with a per-point factorization (and when the caller wants it back), the
        // variances and reward column for the optimistic rules, the mean for `mean`.
        let partial = match rule {
            _ if return_prediction => None,
            RolloutRule::Draw(r) => partial_rule(r),
            RolloutRule::HucrlSearch { .. } => Some(true),
        };
        let (mut y, pred) = match partial {
            Some(with_cov) => {
                let part = self.predict_partial(states, actions, seed.wrapping_add(1), with_cov)?;
                let y = match rule {
                    RolloutRule::Draw(r) => draw_partial(r, &part, &mut rng)?,
                    RolloutRule::HucrlSearch {
                        beta,
                        num_samples,
                        clip,
                    } => hucrl_random_search_partial(&part, *beta, *num_samples, *clip, reward_at, &mut rng)?,
                };
                (y, None)
            }
            None => {
                let pred = self.predict(states, actions, seed.wrapping_add(1))?;
                let y = match rule {
                    RolloutRule::Draw(r) => draw(r, &pred, eta, &mut rng)?,
                    RolloutRule::HucrlSearch {
                        beta,
                        num_samples,
                        clip,
                    } => hucrl_random_search_partial(
                        &PartialPrediction::from_full(&pred),
                        *beta,
                        *num_samples,
                        *clip,
                        reward_at,
                        &mut rng,
                    )?,
                };
                (y, Some(pred))
            }
        };
        let (n, t) = (states.nrows(), self.dims.output());
        if let Some(norm) = &self.norm {
            // Draws put ~1e-9 of noise on a constant output: make it exact.
            for (j, _) in norm.constant_outputs.iter().enumerate().filter(|(_, c)| **c) {
                for yi in y.chunks_exact_mut(t) {
                    yi[j] = norm.target.mean[j];
                }
            }
        }
        let next_states = Mat::from_fn(n, d, |i, j| states[(i, j)] + y[i * t + j]);
        let rewards = (0..n).map(|i| y[i * t + d]).collect();
        Ok(Rollout {
            next_states,
            rewards,
            prediction: if return_prediction { pred } else { None },
        })
    }
}

/// The unit a residual is measured in at an input: the NN head's standard deviation there
/// (or 1 for an output that is not scaled).
fn residual_unit(exponent: f64, logvar: f64) -> f64 {
    if exponent == 0.0 {
        1.0
    } else {
        (0.5 * exponent * logvar).exp()
    }
}

/// The power of the NN head's standard deviation each output's residuals `e` (`n × T`,
/// normalized units) are divided by, per [`ResidualScaling`] (log-variances `lv`, same
/// shape; `min_gain`: the least [`scaling_gain`] for `auto` to scale an output; `max`:
/// the largest exponent `fitted` may choose). One exponent per column of `e`.
fn choose_scaling(
    scaling: ResidualScaling,
    e: MatRef<'_, f64>,
    lv: MatRef<'_, f64>,
    min_gain: f64,
    max: f64,
) -> Vec<f64> {
    let (n, t) = (e.nrows(), e.ncols());
    let pairs = |j: usize| (0..n).map(move |i| (e[(i, j)], lv[(i, j)]));
    match scaling {
        ResidualScaling::NnStd => vec![1.0; t],
        ResidualScaling::None => vec![0.0; t],
        ResidualScaling::Auto => column_gains(e, lv)
            .into_iter()
            .map(|g| if g > min_gain { 1.0 } else { 0.0 })
            .collect(),
        ResidualScaling::Fitted => (0..t)
            .map(|j| scaling_exponent(&pairs(j).collect::<Vec<_>>(), max))
            .collect(),
    }
}

/// [`scaling_gain`] of each column of residuals `e` with log-variances `lv`.
fn column_gains(e: MatRef<'_, f64>, lv: MatRef<'_, f64>) -> Vec<f64> {
    (0..e.ncols())
        .map(|j| scaling_gain((0..e.nrows()).map(|i| (e[(i, j)], lv[(i, j)]))))
        .collect()
}

/// Gain in mean log-likelihood per point from modelling residuals `e_i` as
/// `N(0, σ² u_i²)` (`ln u_i² = lv_i`) instead of `N(0, σ²)`, each `σ²` at its maximum:
/// $\tfrac12[\ln\overline{e^2} - \overline{\ln u^2} - \ln\overline{(e/u)^2}]$.
/// Zero when the residuals are all 0 (nothing to scale).
fn scaling_gain(pairs: impl Iterator<Item = (f64, f64)>) -> f64 {
    let (mut k, mut e2, mut lv_sum, mut z2) = (0.0, 0.0, 0.0, 0.0);
    for (e, lv) in pairs {
        k += 1.0;
        e2 += e * e;
        lv_sum += lv;
        z2 += e * e * (-lv).exp();
    }
    if k == 0.0 || e2 <= 0.0 || z2 <= 0.0 {
        return 0.0;
    }
    0.5 * ((e2 / k).ln() - lv_sum / k - (z2 / k).ln())
}

/// The exponent α in `[0, max]` maximizing the profile log-likelihood of residuals `e_i`
/// modelled as `N(0, σ² u_i^{2α})` (`ln u_i² = lv_i`, σ² at its maximum):
/// $g(α) = -\ln\overline{e^2 e^{-α\,lv}} - α\,\overline{lv}$. With weights
/// $w_i ∝ e_i^2 e^{-α\,lv_i}$, $g' = E_w[lv] - \overline{lv}$ and $g'' = -\mathrm{Var}_w[lv]
/// ≤ 0$, so g is concave and safeguarded Newton finds its maximum. 0 when the residuals
/// are all 0 or the head is constant (nothing to scale by).
fn fitted_exponent(pairs: &[(f64, f64)], max: f64) -> f64 {
    // The head's log-variances are soft-clamped, so never non-finite; if they were, no
    // exponent could be trusted.
    if pairs.iter().any(|&(e, lv)| !(e.is_finite() && lv.is_finite())) {
        return 0.0;
    }
    let pts: Vec<(f64, f64)> = pairs.iter().copied().filter(|&(e, _)| e != 0.0).collect();
    let (lv_lo, lv_hi) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
        (lo.min(p.1), hi.max(p.1))
    });
    if pts.is_empty() || lv_hi - lv_lo <= 1e-12 * (1.0 + lv_hi.abs()) {
        return 0.0;
    }
    let k = pairs.len() as f64;
    let lv_mean = pairs.iter().map(|&(_, lv)| lv).sum::<f64>() / k;
    // g'(α) and g''(α); the weights are shifted by their largest log for stability.
    let derivs = |a: f64| {
        let logs: Vec<f64> = pts.iter().map(|&(e, lv)| (e * e).ln() - a * lv).collect();
        let top = logs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let (mut w, mut m1, mut m2) = (0.0, 0.0, 0.0);
        for (l, &(_, lv)) in logs.iter().zip(&pts) {
            let wi = (l - top).exp();
            w += wi;
            m1 += wi * lv;
            m2 += wi * lv * lv;
        }
        let mean = m1 / w;
        (mean - lv_mean, -(m2 / w - mean * mean).max(0.0))
    };
    let (mut lo, mut hi) = (0.0, max);
    let (g0, _) = derivs(lo);
    if g0 <= 0.0 {
        return 0.0;
    }
    let (gmax, _) = derivs(hi);
    if gmax >= 0.0 {
        return max;
    }
    // g' falls from positive at 0 to negative at max: Newton inside the bracket, bisection
    // whenever a step would leave it.
    let mut a = 0.5 * (lo + hi);
    for _ in 0..60 {
        let (g1, g2) = derivs(a);
        if g1 > 0.0 {
            lo = a;
        } else {
            hi = a;
        }
        let newton = if g2 < 0.0 { a - g1 / g2 } else { f64::NAN };
        let next = if newton > lo && newton < hi {
            newton
        } else {
            0.5 * (lo + hi)
        };
        if (next - a).abs() <= 1e-10 * (1.0 + a.abs()) || hi - lo <= 1e-12 {
            return next;
        }
        a = next;
    }
    a
}

/// The exponent of [`ResidualScaling::Fitted`] for one output: the profile optimum
/// ([`fitted_exponent`]) within one grid step of the exponent with the best
/// cross-validated likelihood ([`cross_validated_exponent`]). Where the Gaussian model
/// of the residuals holds, the two agree and this is the profile optimum. Where
/// heavy-tailed residuals pull the profile far from what predicts held-out residuals
/// best, the cross-validation wins.
fn scaling_exponent(pairs: &[(f64, f64)], max: f64) -> f64 {
    let profile = fitted_exponent(pairs, max);
    match cross_validated_exponent(pairs, max) {
        Some(cv) => profile.clamp((cv - EXPONENT_GRID_STEP).max(0.0), (cv + EXPONENT_GRID_STEP).min(max)),
        None => profile,
    }
}

/// The exponent on the grid `0, step, …, max` whose held-out likelihood is highest
/// ([`cv_nll`]); the smallest such on ties. `None` when there are too few points for
/// the folds or a fold's variance cannot be estimated (nothing to choose by).
fn cross_validated_exponent(pairs: &[(f64, f64)], max: f64) -> Option<f64> {
    if pairs.len() < 2 * EXPONENT_CV_FOLDS || pairs.iter().any(|&(e, lv)| !(e.is_finite() && lv.is_finite())) {
        return None;
    }
    let steps = (max / EXPONENT_GRID_STEP).round() as usize;
    let mut best: Option<(f64, f64)> = None;
    for k in 0..=steps {
        let a = (k as f64 * EXPONENT_GRID_STEP).min(max);
        let nll = cv_nll(pairs, a, EXPONENT_CV_FOLDS)?;
        if best.is_none_or(|(_, b)| nll < b) {
            best = Some((a, nll));
        }
    }
    best.map(|(a, _)| a)
}

/// Mean held-out negative log-likelihood per point, less `½ ln 2π`, of residuals `e_i`
/// modelled as `N(0, σ² u_i^{2α})` (`ln u_i² = lv_i`), with σ² the maximum-likelihood
/// value on the other folds. Point `i` is in fold `i mod folds`: the GP's subsample is
/// already in random order. `None` when some fold's σ² is not positive and finite.
fn cv_nll(pairs: &[(f64, f64)], alpha: f64, folds: usize) -> Option<f64> {
    // Weights are taken relative to the mean log-variance, which changes σ² by a constant
    // factor and the likelihood not at all, so exp cannot overflow for any head.
    let n = pairs.len();
    let lv_ref = pairs.iter().map(|p| p.1).sum::<f64>() / n as f64;
    let (mut w, mut lv, mut count) = (vec![0.0; folds], vec![0.0; folds], vec![0.0; folds]);
    for (i, &(e, l)) in pairs.iter().enumerate() {
        let f = i % folds;
        w[f] += e * e * (-alpha * (l - lv_ref)).exp();
        lv[f] += l - lv_ref;
        count[f] += 1.0;
    }
    let (w_all, n_all): (f64, f64) = (w.iter().sum(), count.iter().sum());
    let mut total = 0.0;
    for f in 0..folds {
        let s2 = (w_all - w[f]) / (n_all - count[f]);
        if !(s2 > 0.0 && s2.is_finite()) {
            return None;
        }
        total += 0.5 * (count[f] * s2.ln() + alpha * lv[f] + w[f] / s2);
    }
    Some(total / n_all)
}

/// Map a prediction in normalized residual units to raw target units (see module docs).
///
/// `nn` is the NN mean and the per-input residual unit (see [`ResidualScaling`]), both in
/// normalized target units.
fn to_raw(p: &mut Prediction, target: &Normalizer, nn: Option<(&Mat<f64>, &Mat<f64>)>, residual: &Normalizer) {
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
fn partial_to_raw(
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

#[cfg(test)]
mod gp_column_tests {
    use super::*;

    #[test]
    fn the_gp_covers_the_varying_outputs_or_all_of_an_old_fit() {
        let constant = [true, false, false, true, false];
        assert_eq!(gp_columns_to_fit(&constant), vec![1, 2, 4]);
        assert_eq!(gp_columns_to_fit(&[true, true]), vec![0, 1], "nothing varies: fit all");
        assert_eq!(gp_columns(&constant, 3, 5).unwrap(), vec![1, 2, 4]);
        // A GP fit on every output (snapshots from before): all columns, pins still apply.
        assert_eq!(gp_columns(&constant, 5, 5).unwrap(), vec![0, 1, 2, 3, 4]);
        assert!(matches!(gp_columns(&constant, 4, 5), Err(ModelError::Snapshot(_))));
        assert!(matches!(gp_columns(&[], 3, 5), Err(ModelError::Snapshot(_))));
    }

    #[test]
    fn embed_places_each_entry_at_its_output() {
        let (n, g, t) = (2, 2, 4);
        let cols = [1, 3];
        let mut p = Prediction::zeros(n, g);
        for i in 0..n {
            for a in 0..g {
                p.mean[i * g + a] = (10 * i + a) as f64;
                for b in 0..g {
                    p.cov[i * g * g + a * g + b] = (100 * i + 10 * a + b) as f64;
                }
            }
        }
        let e = embed(p.clone(), &cols, t);
        assert_eq!((e.n, e.t), (n, t));
        for i in 0..n {
            for j in 0..t {
                let a = cols.iter().position(|&c| c == j);
                let want = a.map_or(0.0, |a| p.mean[i * g + a]);
                assert_eq!(e.mean[i * t + j], want);
                for k in 0..t {
                    let b = cols.iter().position(|&c| c == k);
                    let want = match (a, b) {
                        (Some(a), Some(b)) => p.cov[i * g * g + a * g + b],
                        _ => 0.0,
                    };
                    assert_eq!(e.cov[i * t * t + j * t + k], want, "point {i} [{j},{k}]");
                }
            }
        }
        assert_eq!(embed(p.clone(), &[0, 1], g), p, "same size: unchanged");
    }
}

#[cfg(test)]
mod scaling_tests {
    use super::*;
    use rand::Rng;

    /// `n` head log-variances, uniform on [−1.5, 1.5], and `n` standard normal draws.
    fn head_and_noise(seed: u64, n: usize) -> (Vec<f64>, Vec<f64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let lv = (0..n).map(|_| 3.0 * (rng.random::<f64>() - 0.5)).collect();
        let z = (0..n)
            .map(|_| rng.sample::<f64, _>(rand_distr::StandardNormal))
            .collect();
        (lv, z)
    }

    /// Residuals whose spread follows `u` gain clearly; a constant `u` gains
    /// exactly 0; unrelated `u` loses (negative gain), so Auto leaves such outputs alone.
    #[test]
    fn scaling_gain_rewards_only_a_variance_head_that_tracks_the_errors() {
        let n = 4000;
        let (lv, z) = head_and_noise(5, n);
        let tracked = scaling_gain(z.iter().zip(&lv).map(|(z, l)| (z * (0.5 * l).exp(), *l)));
        let constant = scaling_gain(z.iter().map(|z| (*z, 0.7)));
        let unrelated = scaling_gain(z.iter().zip(&lv).map(|(z, l)| (*z, *l)));
        assert!(tracked > 0.1, "tracked {tracked}");
        assert!(constant.abs() < 1e-12, "constant {constant}");
        assert!(unrelated < 0.0, "unrelated {unrelated}");
        let e = Mat::<f64>::from_fn(n, 2, |i, j| if j == 0 { z[i] * (0.5 * lv[i]).exp() } else { z[i] });
        let l = Mat::<f64>::from_fn(n, 2, |i, _| lv[i]);
        assert_eq!(
            choose_scaling(ResidualScaling::Auto, e.as_ref(), l.as_ref(), 0.1, MAX_SCALING_EXPONENT),
            vec![1.0, 0.0]
        );
    }

    /// The profile log-likelihood the fitted exponent maximizes, evaluated directly.
    fn profile(pairs: &[(f64, f64)], a: f64) -> f64 {
        let k = pairs.len() as f64;
        let lv_mean = pairs.iter().map(|p| p.1).sum::<f64>() / k;
        let z2 = pairs.iter().map(|&(e, lv)| e * e * (-a * lv).exp()).sum::<f64>() / k;
        -z2.ln() - a * lv_mean
    }

    /// Residuals drawn with spread `u^α` give back α, and the Newton solve lands on the
    /// maximum of a brute-force grid over `[0, MAX]` (an independent check of the
    /// derivatives); it stops at the bounds when the data ask for more, or for less.
    #[test]
    fn fitted_exponent_recovers_the_power_and_matches_a_grid_search() {
        // Wider than the model's own bound, so powers above 1 can be recovered too.
        const MAX: f64 = 2.0;
        let n = 6000;
        let (lv, z) = head_and_noise(11, n);
        let draw = |alpha: f64| -> Vec<(f64, f64)> {
            z.iter()
                .zip(&lv)
                .map(|(z, l)| (z * (0.5 * alpha * l).exp(), *l))
                .collect()
        };
        for alpha in [0.4, 1.0, 1.6] {
            let pairs = draw(alpha);
            let got = fitted_exponent(&pairs, MAX);
            assert!((got - alpha).abs() < 0.08, "α {alpha}: fitted {got}");
            let grid = (0..=20_000)
                .map(|i| i as f64 * MAX / 20_000.0)
                .max_by(|a, b| profile(&pairs, *a).total_cmp(&profile(&pairs, *b)))
                .unwrap_or(0.0);
            assert!((got - grid).abs() < 2e-4, "α {alpha}: Newton {got}, grid {grid}");
        }
        assert_eq!(fitted_exponent(&draw(3.0), MAX), MAX);
        assert_eq!(fitted_exponent(&draw(-1.0), MAX), 0.0);
        assert_eq!(fitted_exponent(&[(0.0, 1.0), (0.0, -1.0)], MAX), 0.0);
        assert_eq!(fitted_exponent(&[(1.0, 1.0), (2.0, f64::NAN)], MAX), 0.0);
        let constant_head: Vec<(f64, f64)> = z.iter().map(|z| (*z, 0.3)).collect();
        assert_eq!(fitted_exponent(&constant_head, MAX), 0.0);
        // The gain `auto` thresholds is this profile's rise from α = 0 to α = 1.
        let pairs = draw(0.7);
        let rise = 0.5 * (profile(&pairs, 1.0) - profile(&pairs, 0.0));
        assert!((rise - scaling_gain(pairs.iter().copied())).abs() < 1e-12);
        let e = Mat::<f64>::from_fn(n, 2, |i, j| if j == 0 { pairs[i].0 } else { z[i] });
        let l = Mat::<f64>::from_fn(n, 2, |i, _| lv[i]);
        let exps = choose_scaling(ResidualScaling::Fitted, e.as_ref(), l.as_ref(), 0.1, MAX);
        assert!((exps[0] - 0.7).abs() < 0.08 && exps[1] < 0.08, "{exps:?}");
    }

    /// The reward column of a real fit's GP subsample: out-of-fold residuals and the NN
    /// head's log-variances (normalized units), from the first 13250 transitions of a
    /// 20000-step sparse-reward Reacher-v5 training run. The head sits at its lower clamp
    /// for 63% of the points and its upper clamp for 7%, and is sure of, but wrong about, a few
    /// points in between: heavy-tailed residuals in the head's units.
    fn sparse_reward_residuals() -> Vec<(f64, f64)> {
        include_str!("../tests/data/sparse_reward_residuals.txt")
            .lines()
            .map(|line| {
                let v: Vec<f64> = line.split_whitespace().map(|w| w.parse().unwrap()).collect();
                (v[0], v[1])
            })
            .collect()
    }

    /// The cross-validated likelihood against a direct evaluation: explicit folds, the
    /// Gaussian log-density with its constant, no shifted weights.
    #[test]
    fn cv_nll_matches_a_direct_evaluation() {
        let (lv, z) = head_and_noise(3, 1003);
        let pairs: Vec<(f64, f64)> = z.iter().zip(&lv).map(|(z, l)| (z * (0.6 * l).exp(), *l)).collect();
        for alpha in [0.0, 0.35, 1.0, 2.0] {
            let mut total = 0.0;
            for f in 0..5 {
                let (train, test): (Vec<_>, Vec<_>) = pairs.iter().enumerate().partition(|(i, _)| i % 5 != f);
                let s2 = train.iter().map(|(_, p)| p.0 * p.0 / (alpha * p.1).exp()).sum::<f64>() / train.len() as f64;
                for (_, &(e, l)) in &test {
                    let var = s2 * (alpha * l).exp();
                    total += 0.5 * (2.0 * std::f64::consts::PI * var).ln() + 0.5 * e * e / var;
                }
            }
            let direct = total / pairs.len() as f64 - 0.5 * (2.0 * std::f64::consts::PI).ln();
            let got = cv_nll(&pairs, alpha, 5).unwrap();
            assert!((got - direct).abs() < 1e-10, "α {alpha}: {got} vs {direct}");
        }
        assert_eq!(cv_nll(&[(0.0, 1.0); 20], 1.0, 5), None);
    }

    /// Where residuals really have spread `u^α`, cross-validation agrees with the profile
    /// optimum, and `fitted` is that optimum exactly (bound 2, so α > 1 is tested too).
    #[test]
    fn fitted_scaling_is_the_profile_optimum_when_the_model_holds() {
        let (lv, z) = head_and_noise(13, 1000);
        for alpha in [0.3, 1.0, 1.6] {
            let pairs: Vec<(f64, f64)> = z
                .iter()
                .zip(&lv)
                .map(|(z, l)| (z * (0.5 * alpha * l).exp(), *l))
                .collect();
            let profile = fitted_exponent(&pairs, 2.0);
            let cv = cross_validated_exponent(&pairs, 2.0).unwrap();
            assert!(
                (cv - profile).abs() <= EXPONENT_GRID_STEP,
                "α {alpha}: cv {cv}, profile {profile}"
            );
            assert_eq!(scaling_exponent(&pairs, 2.0), profile);
        }
    }

    /// On the sparse reward the Gaussian profile wants α = 1.82, and the sd at the
    /// head's upper clamp would be ~220× the errors there, the mean offset (what the
    /// residual normalizer puts back, before the GP) ~12×. The cross-validated exponent
    /// keeps both near the errors there, and the sd at the lower clamp, where the head is
    /// sure of a zero reward, far below the upper clamp's errors (`none` would give
    /// every point the same sd).
    #[test]
    fn fitted_scaling_keeps_a_sparse_rewards_sd_and_mean_near_its_errors() {
        let pairs = sparse_reward_residuals();
        assert_eq!(pairs.len(), 1000);
        let profile = fitted_exponent(&pairs, 2.0);
        assert!(profile > 1.5, "the data no longer show the defect: profile α {profile}");
        let e = Mat::<f64>::from_fn(pairs.len(), 1, |i, _| pairs[i].0);
        let l = Mat::<f64>::from_fn(pairs.len(), 1, |i, _| pairs[i].1);
        for max in [2.0, MAX_SCALING_EXPONENT] {
            let alpha = choose_scaling(ResidualScaling::Fitted, e.as_ref(), l.as_ref(), 0.1, max)[0];
            let z = Mat::<f64>::from_fn(pairs.len(), 1, |i, _| pairs[i].0 / residual_unit(alpha, pairs[i].1));
            let norm = Normalizer::fit(z.as_ref());
            let (lo, hi) = pairs.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(p.1), hi.max(p.1))
            });
            let at = |clamp: f64| {
                let near: Vec<f64> = pairs
                    .iter()
                    .filter(|p| (p.1 - clamp).abs() < 0.05)
                    .map(|p| p.0)
                    .collect();
                assert!(near.len() >= 30, "{} points at lv {clamp}", near.len());
                let rms = (near.iter().map(|e| e * e).sum::<f64>() / near.len() as f64).sqrt();
                let unit = residual_unit(alpha, clamp);
                (rms, norm.std[0] * unit, (norm.mean[0] * unit).abs())
            };
            let (rms_hi, sd_hi, offset_hi) = at(hi);
            let (_, sd_lo, _) = at(lo);
            assert!(
                sd_hi < 3.0 * rms_hi && sd_hi > rms_hi / 3.0,
                "α {alpha}: sd {sd_hi} vs errors' rms {rms_hi}"
            );
            assert!(
                offset_hi < 0.25 * rms_hi,
                "α {alpha}: offset {offset_hi} vs errors' rms {rms_hi}"
            );
            assert!(sd_lo < 0.1 * rms_hi, "α {alpha}: sd at the lower clamp {sd_lo}");
        }
    }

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
