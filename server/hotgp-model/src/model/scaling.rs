//! Residual scaling ([`ResidualScaling`]): the power of the NN variance head's standard
//! deviation each output's residuals are divided by before the GP sees them, and the
//! statistics that choose it (a profile likelihood and its cross-validated check).

use faer::MatRef;

use super::ResidualScaling;

/// Step of the grid of exponents [`ResidualScaling::Fitted`] cross-validates.
const EXPONENT_GRID_STEP: f64 = 0.05;

/// Folds of that cross-validation.
const EXPONENT_CV_FOLDS: usize = 5;

/// The unit a residual is measured in at an input: the NN head's standard deviation there
/// (or 1 for an output that is not scaled).
pub(crate) fn residual_unit(exponent: f64, logvar: f64) -> f64 {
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
pub(crate) fn choose_scaling(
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
pub(crate) fn column_gains(e: MatRef<'_, f64>, lv: MatRef<'_, f64>) -> Vec<f64> {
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

#[cfg(test)]
mod tests {
    use faer::Mat;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::model::MAX_SCALING_EXPONENT;
    use crate::normalize::Normalizer;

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
        include_str!("../../tests/data/sparse_reward_residuals.txt")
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
}
