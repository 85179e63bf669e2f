//! H-UCRL: hallucinated state changes, and the reference code's random-search
//! approximation (with its bugs fixed).

use rand::Rng;

use super::check::{ensure_finite, validate_partial, validate_prediction};
use super::chol::{add_lower_times, cholesky_jittered, forward_solve};
use crate::{ModelError, PartialPrediction, Prediction};

/// Reference default hallucination scale `β` (`hucrl_beta`).
pub const HUCRL_DEFAULT_BETA: f64 = 0.001;
/// Reference default number of random candidates besides the mean (`hucrl_num_samples`).
pub const HUCRL_DEFAULT_NUM_SAMPLES: usize = 5;
/// Reference default clamp on the perturbation, in raw state-change units.
pub const HUCRL_DEFAULT_CLIP: f64 = 0.025;

fn check_beta(beta: f64) -> Result<(), ModelError> {
    if beta.is_finite() && beta >= 0.0 {
        Ok(())
    } else {
        Err(ModelError::InvalidParameter {
            name: "beta",
            reason: format!("must be finite and ≥ 0, got {beta}"),
        })
    }
}

/// [`Rule::Hucrl`](super::Rule::Hucrl): `Δs = μ_s + β L_ss η`, `r = μ_r + Σ_rs Σ_ss⁻¹ (Δs − μ_s)`.
///
/// The reward is the conditional mean of `r` given the hallucinated state change: the
/// reward the model believes goes with that state. Computed without an inverse as
/// `r = μ_r + β (L_ss⁻¹ Σ_sr) · η`. Consumes no randomness.
pub(crate) fn draw_hucrl(pred: &Prediction, beta: f64, eta: Option<&[f64]>) -> Result<Vec<f64>, ModelError> {
    check_beta(beta)?;
    let (n, t) = (pred.n, pred.t);
    let d = t - 1;
    let eta = eta.ok_or_else(|| ModelError::InvalidParameter {
        name: "eta",
        reason: "the hucrl rule needs eta (n × d values in [-1, 1])".into(),
    })?;
    if eta.len() != n * d {
        return Err(ModelError::InvalidParameter {
            name: "eta",
            reason: format!("expected n × d = {} values, got {}", n * d, eta.len()),
        });
    }
    if let Some(k) = eta.iter().position(|e| e.is_nan() || e.abs() > 1.0) {
        return Err(ModelError::InvalidParameter {
            name: "eta",
            reason: format!("entry {k} is {}, must be in [-1, 1]", eta[k]),
        });
    }
    let mut out = pred.mean.clone();
    let mut l = vec![0.0; d * d];
    let mut w = vec![0.0; d];
    let mut scaled = vec![0.0; d];
    for (i, y) in out.chunks_exact_mut(t).enumerate() {
        if d == 0 {
            continue;
        }
        let c = pred.cov_of(i);
        let e = &eta[i * d..(i + 1) * d];
        cholesky_jittered(d, |a, b| c[a * t + b], &mut l).map_err(|(pivot, jitter)| {
            ModelError::NotPositiveDefinite {
                index: i * t + pivot,
                jitter_tried: jitter,
            }
        })?;
        for (s, x) in scaled.iter_mut().zip(e) {
            *s = beta * x;
        }
        add_lower_times(&l, d, &scaled, &mut y[..d]);
        for (j, wj) in w.iter_mut().enumerate() {
            *wj = c[j * t + d];
        }
        forward_solve(&l, d, &mut w);
        y[d] += w.iter().zip(&scaled).map(|(a, b)| a * b).sum::<f64>();
    }
    Ok(out)
}

/// The reference's H-UCRL random search, corrected.
///
/// Candidate `0` is the mean state change `μ_s`; candidates `k = 1..=num_samples` are
/// `μ_s + clip(β σ_s ⊙ η_k, ±clip)` with `σ_s = sqrt(diag Σ_ss)` and `η_k ~ U[−1, 1]^d`
/// (drawn round by round, point by point, dimension by dimension). For each candidate
/// round, `reward_at` receives the `n × d` candidate state changes and returns `n` rewards;
/// the caller evaluates the **full** model's reward mean at `normalize([s + Δ, a])`. Each
/// point keeps the candidate with the highest reward (ties keep the earlier one, so the
/// mean wins ties) and the result is `n × t` row-major `[Δ_best, r_best]`.
///
/// Fixes relative to the reference (§3.5 of the reference notes): the reward is evaluated at
/// the normalized absolute next state rather than at `[unnormalized Δ, normalized a]`, and
/// every candidate, the mean included, is scored by the same `reward_at` (the reference
/// scored the mean with `μ_r` and the others with the NN-only reward), so `reward_at` is
/// called `num_samples + 1` times. Reference defaults: [`HUCRL_DEFAULT_BETA`],
/// [`HUCRL_DEFAULT_NUM_SAMPLES`], [`HUCRL_DEFAULT_CLIP`].
///
/// # Errors
/// Those of [`draw`](super::draw)'s input validation; [`ModelError::InvalidParameter`] for
/// a negative or non-finite `beta` or a NaN/negative `clip` (`+∞` disables clipping);
/// [`ModelError::Dimension`]/[`ModelError::NonFinite`] if `reward_at` returns the wrong
/// number of rewards or a non-finite one; and any error `reward_at` returns.
pub fn hucrl_random_search(
    pred: &Prediction,
    beta: f64,
    num_samples: usize,
    clip: f64,
    reward_at: impl FnMut(&[f64]) -> Result<Vec<f64>, ModelError>,
    rng: &mut impl Rng,
) -> Result<Vec<f64>, ModelError> {
    validate_prediction(pred)?;
    hucrl_random_search_partial(
        &PartialPrediction::from_full(pred),
        beta,
        num_samples,
        clip,
        reward_at,
        rng,
    )
}

/// [`hucrl_random_search`] from the parts of the prediction it reads (the means and the
/// state variances), so the caller never forms the full covariance.
pub fn hucrl_random_search_partial(
    pred: &PartialPrediction,
    beta: f64,
    num_samples: usize,
    clip: f64,
    mut reward_at: impl FnMut(&[f64]) -> Result<Vec<f64>, ModelError>,
    rng: &mut impl Rng,
) -> Result<Vec<f64>, ModelError> {
    validate_partial(pred, true)?;
    check_beta(beta)?;
    if clip.is_nan() || clip < 0.0 {
        return Err(ModelError::InvalidParameter {
            name: "clip",
            reason: format!("must be ≥ 0, got {clip}"),
        });
    }
    let (n, t) = (pred.n, pred.t);
    let d = t - 1;
    let mut mu_s = vec![0.0; n * d];
    let mut sigma_s = vec![0.0; n * d];
    for i in 0..n {
        for j in 0..d {
            mu_s[i * d + j] = pred.mean[i * t + j];
            sigma_s[i * d + j] = pred.var[i * t + j].sqrt();
        }
    }
    let mut score = |cand: &[f64]| -> Result<Vec<f64>, ModelError> {
        let r = reward_at(cand)?;
        if r.len() != n {
            return Err(ModelError::Dimension {
                what: "hucrl rewards",
                expected: n,
                got: r.len(),
            });
        }
        ensure_finite(&r, "hucrl rewards")?;
        Ok(r)
    };
    let mut best_r = score(&mu_s)?;
    let mut best = mu_s.clone();
    let mut cand = vec![0.0; n * d];
    for _ in 0..num_samples {
        for ((c, &m), &s) in cand.iter_mut().zip(&mu_s).zip(&sigma_s) {
            let eta = 2.0 * rng.random::<f64>() - 1.0;
            *c = m + (beta * s * eta).clamp(-clip, clip);
        }
        let r = score(&cand)?;
        for i in 0..n {
            if r[i] > best_r[i] {
                best_r[i] = r[i];
                best[i * d..(i + 1) * d].copy_from_slice(&cand[i * d..(i + 1) * d]);
            }
        }
    }
    let mut out = vec![0.0; n * t];
    for (i, y) in out.chunks_exact_mut(t).enumerate() {
        y[..d].copy_from_slice(&best[i * d..(i + 1) * d]);
        y[d] = best_r[i];
    }
    ensure_finite(&out, "sampled outputs")?;
    Ok(out)
}
