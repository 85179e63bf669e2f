//! The sampling rules: how a rollout turns a predictive distribution into one `y = [Δs, r]`
//! per point.

use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::check::{ensure_finite, validate_partial, validate_prediction};
use super::chol::{add_lower_times, cholesky_jittered};
use super::hucrl::draw_hucrl;
use super::truncnorm::TruncStdNormal;
use crate::{ModelError, PartialPrediction, Prediction};

/// What multiplies the standardized truncated draw `z` in the optimistic reward.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RewardScale {
    /// `σ_r = sqrt(Σ_rr)`: `r'` is a draw from `N(μ_r, Σ_rr)` truncated to the band.
    /// The correct rule; use it.
    #[default]
    StdDev,
    /// `Σ_rr` itself, as the reference code does (it passes the variance where a standard
    /// deviation belongs). A **compatibility switch only**, for reproducing the paper's
    /// numbers: the reward deviation becomes `Σ_rr z` instead of `σ_r z` (too large when
    /// `σ_r > 1`, too small when `σ_r < 1`). The state conditioning still divides by `Σ_rr`,
    /// exactly as in the reference.
    Variance,
}

/// A sampling rule, chosen per rollout request.
///
/// Serialized externally tagged with snake-case names, e.g.
/// `{"hot_gp": {"q_lo": 0.1, "q_hi": 1.0, "sample_state": false, "reward_scale": "std_dev"}}`
/// or `"mean"`; `sample_state` and `reward_scale` may be omitted (defaults `false`,
/// `std_dev`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Rule {
    /// Greedy: `y = μ`.
    Mean,
    /// Thompson-style: `y ~ N(μ, Σ)` jointly.
    Sample,
    /// HOT-GP: optimistic truncated reward, state change conditioned on it.
    HotGp {
        /// Lower reward percentile, in `[0, 1)`.
        q_lo: f64,
        /// Upper reward percentile, in `(q_lo, 1]` (`1` = no upper bound).
        q_hi: f64,
        /// Draw the state change from the conditional Gaussian instead of taking its mean.
        #[serde(default)]
        sample_state: bool,
        /// Scale of the reward draw (see [`RewardScale`]).
        #[serde(default)]
        reward_scale: RewardScale,
    },
    /// Optimistic-MBPO analogue: reward as in `HotGp`, each state dimension from its own
    /// marginal `N(μ_si, Σ_ii)`, ignoring every covariance.
    OptimisticIndependent {
        /// Lower reward percentile, in `[0, 1)`.
        q_lo: f64,
        /// Upper reward percentile, in `(q_lo, 1]`.
        q_hi: f64,
        /// Scale of the reward draw (see [`RewardScale`]).
        #[serde(default)]
        reward_scale: RewardScale,
    },
    /// H-UCRL hallucination `Δs = μ_s + β L_ss η` with the caller's `η ∈ [−1, 1]^d`.
    Hucrl {
        /// Hallucination scale `β ≥ 0`.
        beta: f64,
    },
}

/// Draws one `y = [Δs, r]` per point of `pred` under `rule`; returns `n × t` row-major.
///
/// `eta` (`n × d` row-major, each entry in `[−1, 1]`) is required by [`Rule::Hucrl`] and
/// ignored by the others. Random numbers are consumed point by point in order (for
/// `HotGp`/`OptimisticIndependent`: one [`open_uniform`](super::truncnorm::open_uniform)
/// for the reward, then the state normals, if any), so the same seed gives the same draws.
///
/// Covariance blocks are assumed symmetric; only their lower triangles and last columns
/// are read.
///
/// # Errors
/// * [`ModelError::Dimension`] if `pred.mean`/`pred.cov` do not have `n·t`/`n·t²` entries
///   or `t = 0`;
/// * [`ModelError::NonFinite`] for NaN/∞ in the prediction (or an overflowing result);
/// * [`ModelError::InvalidParameter`] for `Σ_rr ≤ 0` or a negative state variance (naming
///   the point), invalid percentiles, `β`, or a missing/ill-sized/out-of-range `eta`;
/// * [`ModelError::NotPositiveDefinite`] if a per-point Cholesky fails even with jitter;
///   its `index` is the pivot in the flattened `n·t` outputs, i.e. `point · t + output`.
pub fn draw(rule: &Rule, pred: &Prediction, eta: Option<&[f64]>, rng: &mut impl Rng) -> Result<Vec<f64>, ModelError> {
    validate_prediction(pred)?;
    let out = match *rule {
        Rule::Mean => pred.mean.clone(),
        Rule::Sample => draw_joint(pred, rng)?,
        Rule::HotGp {
            q_lo,
            q_hi,
            sample_state: true,
            reward_scale,
        } => {
            let tn = TruncStdNormal::from_percentiles(q_lo, q_hi)?;
            draw_hot_gp_sampled(pred, &tn, reward_scale, rng)?
        }
        // These read only the variances and the reward column.
        Rule::HotGp { .. } | Rule::OptimisticIndependent { .. } => {
            return draw_partial(rule, &PartialPrediction::from_full(pred), rng);
        }
        Rule::Hucrl { beta } => draw_hucrl(pred, beta, eta)?,
    };
    ensure_finite(&out, "sampled outputs")?;
    Ok(out)
}

/// Whether `rule` can be drawn from a [`PartialPrediction`] (by [`draw_partial`]): `Mean`,
/// `HotGp` without state sampling and `OptimisticIndependent`; `needs_cov` says whether
/// it reads the variances.
pub fn partial_rule(rule: &Rule) -> Option<bool> {
    match rule {
        Rule::Mean => Some(false),
        Rule::HotGp {
            sample_state: false, ..
        }
        | Rule::OptimisticIndependent { .. } => Some(true),
        Rule::Sample | Rule::HotGp { .. } | Rule::Hucrl { .. } => None,
    }
}

/// [`draw`] from the parts of a prediction, for the rules [`partial_rule`] accepts. The
/// random stream and the result are those of `draw` on the full prediction the parts
/// come from.
///
/// # Errors
/// [`ModelError::InvalidParameter`] for another rule (it needs the full covariance) or a
/// prediction without variances for a rule that reads them; otherwise as [`draw`].
pub fn draw_partial(rule: &Rule, pred: &PartialPrediction, rng: &mut impl Rng) -> Result<Vec<f64>, ModelError> {
    let Some(needs_cov) = partial_rule(rule) else {
        return Err(ModelError::InvalidParameter {
            name: "rule",
            reason: "this rule needs the full covariance".into(),
        });
    };
    validate_partial(pred, needs_cov)?;
    let out = match *rule {
        Rule::HotGp {
            q_lo,
            q_hi,
            reward_scale,
            ..
        } => {
            let tn = TruncStdNormal::from_percentiles(q_lo, q_hi)?;
            draw_hot_gp_mean_state(pred, &tn, reward_scale, rng)
        }
        Rule::OptimisticIndependent {
            q_lo,
            q_hi,
            reward_scale,
        } => {
            let tn = TruncStdNormal::from_percentiles(q_lo, q_hi)?;
            draw_optimistic_independent(pred, &tn, reward_scale, rng)
        }
        _ => pred.mean.clone(),
    };
    ensure_finite(&out, "sampled outputs")?;
    Ok(out)
}

/// `y ~ N(μ, Σ)` per point: `y = μ + L ξ`, `ξ ~ N(0, I_t)`.
fn draw_joint(pred: &Prediction, rng: &mut impl Rng) -> Result<Vec<f64>, ModelError> {
    let t = pred.t;
    let mut out = pred.mean.clone();
    let mut l = vec![0.0; t * t];
    let mut xi = vec![0.0; t];
    for i in 0..pred.n {
        let c = pred.cov_of(i);
        cholesky_jittered(t, |a, b| c[a * t + b], &mut l).map_err(|(pivot, jitter)| {
            ModelError::NotPositiveDefinite {
                index: i * t + pivot,
                jitter_tried: jitter,
            }
        })?;
        for x in xi.iter_mut() {
            *x = rng.sample(StandardNormal);
        }
        add_lower_times(&l, t, &xi, &mut out[i * t..(i + 1) * t]);
    }
    Ok(out)
}

/// The scale multiplying `z` in the reward draw.
fn reward_scale_of(srr: f64, scale: RewardScale) -> f64 {
    match scale {
        RewardScale::StdDev => srr.sqrt(),
        RewardScale::Variance => srr,
    }
}

/// HOT-GP with conditional-mean states: `r' = μ_r + σ z`, `Δs = μ_s + Σ_sr (r' − μ_r)/Σ_rr`.
fn draw_hot_gp_mean_state(
    pred: &PartialPrediction,
    tn: &TruncStdNormal,
    scale: RewardScale,
    rng: &mut impl Rng,
) -> Vec<f64> {
    let t = pred.t;
    let d = t - 1;
    let mut out = vec![0.0; pred.n * t];
    for (i, y) in out.chunks_exact_mut(t).enumerate() {
        let m = &pred.mean[i * t..(i + 1) * t];
        let c = &pred.reward_cov[i * t..(i + 1) * t];
        let srr = c[d];
        let r = m[d] + reward_scale_of(srr, scale) * tn.sample(rng);
        // Use the rounded r' so that Δs − μ_s = Σ_sr (r' − μ_r)/Σ_rr holds for the outputs.
        let k = (r - m[d]) / srr;
        for j in 0..d {
            y[j] = m[j] + c[j] * k;
        }
        y[d] = r;
    }
    out
}

/// HOT-GP with sampled states: as [`draw_hot_gp_mean_state`], plus a draw from the
/// conditional Gaussian of the state change given `r'`.
fn draw_hot_gp_sampled(
    pred: &Prediction,
    tn: &TruncStdNormal,
    scale: RewardScale,
    rng: &mut impl Rng,
) -> Result<Vec<f64>, ModelError> {
    let t = pred.t;
    let d = t - 1;
    let mut out = vec![0.0; pred.n * t];
    let (mut l, mut xi) = (vec![0.0; d * d], vec![0.0; d]);
    for (i, y) in out.chunks_exact_mut(t).enumerate() {
        let m = pred.mean_of(i);
        let c = pred.cov_of(i);
        let srr = c[d * t + d];
        let r = m[d] + reward_scale_of(srr, scale) * tn.sample(rng);
        let k = (r - m[d]) / srr;
        for j in 0..d {
            y[j] = m[j] + c[j * t + d] * k;
        }
        y[d] = r;
        if d > 0 {
            // Schur complement Σ_ss − Σ_sr Σ_srᵀ / Σ_rr (lower triangle).
            let schur = |a: usize, b: usize| c[a * t + b] - c[a * t + d] * c[b * t + d] / srr;
            cholesky_jittered(d, schur, &mut l).map_err(|(pivot, jitter)| ModelError::NotPositiveDefinite {
                index: i * t + pivot,
                jitter_tried: jitter,
            })?;
            for x in xi.iter_mut() {
                *x = rng.sample(StandardNormal);
            }
            add_lower_times(&l, d, &xi, &mut y[..d]);
        }
    }
    Ok(out)
}

/// Reward as in HOT-GP; `Δs_j = μ_j + sqrt(Σ_jj) ξ_j` independently.
fn draw_optimistic_independent(
    pred: &PartialPrediction,
    tn: &TruncStdNormal,
    scale: RewardScale,
    rng: &mut impl Rng,
) -> Vec<f64> {
    let t = pred.t;
    let d = t - 1;
    let mut out = vec![0.0; pred.n * t];
    for (i, y) in out.chunks_exact_mut(t).enumerate() {
        let m = &pred.mean[i * t..(i + 1) * t];
        let v = &pred.var[i * t..(i + 1) * t];
        y[d] = m[d] + reward_scale_of(v[d], scale) * tn.sample(rng);
        for j in 0..d {
            let xi: f64 = rng.sample(StandardNormal);
            y[j] = m[j] + v[j].sqrt() * xi;
        }
    }
    out
}
