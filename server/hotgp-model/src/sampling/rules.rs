//! The sampling rules: how a rollout turns a predictive distribution into one `y = [Δs, r]`
//! per point.

use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::check::{ensure_finite, validate_prediction};
use super::chol::{add_lower_times, cholesky_jittered};
use super::hucrl::draw_hucrl;
use super::truncnorm::TruncStdNormal;
use crate::{ModelError, Prediction};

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
            sample_state,
            reward_scale,
        } => {
            let tn = TruncStdNormal::from_percentiles(q_lo, q_hi)?;
            draw_hot_gp(pred, &tn, sample_state, reward_scale, rng)?
        }
        Rule::OptimisticIndependent {
            q_lo,
            q_hi,
            reward_scale,
        } => {
            let tn = TruncStdNormal::from_percentiles(q_lo, q_hi)?;
            draw_optimistic_independent(pred, &tn, reward_scale, rng)
        }
        Rule::Hucrl { beta } => draw_hucrl(pred, beta, eta)?,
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

/// HOT-GP: `r' = μ_r + σ z`, `Δs = μ_s + Σ_sr (r' − μ_r)/Σ_rr` (+ conditional noise).
fn draw_hot_gp(
    pred: &Prediction,
    tn: &TruncStdNormal,
    sample_state: bool,
    scale: RewardScale,
    rng: &mut impl Rng,
) -> Result<Vec<f64>, ModelError> {
    let t = pred.t;
    let d = t - 1;
    let mut out = vec![0.0; pred.n * t];
    let (mut l, mut xi) = if sample_state {
        (vec![0.0; d * d], vec![0.0; d])
    } else {
        (Vec::new(), Vec::new())
    };
    for (i, y) in out.chunks_exact_mut(t).enumerate() {
        let m = pred.mean_of(i);
        let c = pred.cov_of(i);
        let srr = c[d * t + d];
        let r = m[d] + reward_scale_of(srr, scale) * tn.sample(rng);
        // Use the rounded r' so that Δs − μ_s = Σ_sr (r' − μ_r)/Σ_rr holds for the outputs.
        let k = (r - m[d]) / srr;
        for j in 0..d {
            y[j] = m[j] + c[j * t + d] * k;
        }
        y[d] = r;
        if sample_state && d > 0 {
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
    pred: &Prediction,
    tn: &TruncStdNormal,
    scale: RewardScale,
    rng: &mut impl Rng,
) -> Vec<f64> {
    let t = pred.t;
    let d = t - 1;
    let mut out = vec![0.0; pred.n * t];
    for (i, y) in out.chunks_exact_mut(t).enumerate() {
        let m = pred.mean_of(i);
        let c = pred.cov_of(i);
        let srr = c[d * t + d];
        y[d] = m[d] + reward_scale_of(srr, scale) * tn.sample(rng);
        for j in 0..d {
            let xi: f64 = rng.sample(StandardNormal);
            y[j] = m[j] + c[j * t + j].sqrt() * xi;
        }
    }
    out
}
