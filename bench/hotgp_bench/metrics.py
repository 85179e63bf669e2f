"""The held-out quality metrics of ``bench/quality/compare.py`` (its module doc defines each).

Every function takes held-out targets ``y`` (N x T, reward last), a model's predictive
mean (N x T) and covariance (N x T x T) in the same units, and returns plain numbers or
arrays; ``compare.evaluate`` applies them to the outputs that vary. The random nulls and
intervals use fixed seeds, so the same inputs give the same numbers.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.stats import chi2, norm

# HOT-GP's lower percentile the optimistic shift is measured at.
Q_LO = 0.5
SHIFT_NULL_DRAWS = 2000
# Runs of consecutive held-out transitions the block-permutation null keeps together
# (one Reacher-v5 episode): a model's errors persist along a trajectory, so 1000
# transitions hold far fewer independent errors than 1000 iid draws.
SHIFT_NULL_BLOCK = 50


def upper_tail_mean(q_lo: float) -> float:
    """``E[z | z > Phi^-1(q_lo)]`` for standard normal ``z``: the mean of HOT-GP's band
    ``[q_lo, 1]`` in standard deviations (``phi(Phi^-1(q_lo)) / (1 - q_lo)``)."""
    return float(norm.pdf(norm.ppf(q_lo)) / (1.0 - q_lo))


# E[r' - mu_r] / sigma_r for r' ~ N(mu_r, sigma_r^2) truncated to its upper half (q_lo = 0.5).
UPPER_HALF_MEAN = upper_tail_mean(Q_LO)


def gaussian_nll(y: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Per-point -log N(y | mean, cov), full covariance."""
    chol = np.linalg.cholesky(cov)
    sol = np.linalg.solve(chol, (y - mean)[..., None])[..., 0]
    logdet = 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(1)
    nll: np.ndarray = 0.5 * ((sol**2).sum(1) + logdet + y.shape[1] * math.log(2.0 * math.pi))
    return nll


def varying_outputs(y: np.ndarray) -> np.ndarray:
    """Indices of outputs whose held-out targets are not (numerically) constant."""
    spread = np.ptp(y, axis=0)
    return np.flatnonzero(spread > 1e-9 * np.maximum(1.0, np.abs(y).max(0)))


def coverage(y: np.ndarray, mean: np.ndarray, cov: np.ndarray, level: float) -> float:
    """Marginal interval coverage over (point, output) pairs."""
    z = float(norm.ppf(0.5 + level / 2.0))
    sd = np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
    return float((np.abs(y - mean) <= z * sd).mean())


def joint_coverage(y: np.ndarray, mean: np.ndarray, cov: np.ndarray, level: float) -> float:
    """Share of points inside the full-covariance ellipsoid."""
    chol = np.linalg.cholesky(cov)
    sol = np.linalg.solve(chol, (y - mean)[..., None])[..., 0]
    return float(((sol**2).sum(1) <= chi2.ppf(level, y.shape[1])).mean())


def empirical_shift(y: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """Mean state residual over points with a positive reward residual, in RMSE units."""
    resid = y - mean
    e_s = resid[:, :-1]
    rmse = np.sqrt((e_s**2).mean(0))
    shift: np.ndarray = e_s[resid[:, -1] > 0].mean(0) / np.where(rmse > 0, rmse, 1.0)
    return shift


def optimistic_shift(y: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> dict[str, Any]:
    """Model vs empirical state shift that goes with an upper-half reward (see module doc)."""
    resid = y - mean
    e_s, e_r = resid[:, :-1], resid[:, -1]
    rmse = np.sqrt((e_s**2).mean(0))
    rmse = np.where(rmse > 0, rmse, 1.0)
    s_rr = cov[:, -1, -1]
    model = (cov[:, :-1, -1] / s_rr[:, None] * (np.sqrt(s_rr) * UPPER_HALF_MEAN)[:, None]).mean(
        0
    ) / rmse
    upper = e_r > 0
    sub = e_s[upper] / rmse
    emp = empirical_shift(y, mean)
    se = sub.std(0, ddof=1) / math.sqrt(len(sub))
    significant = np.abs(emp) > 2.0 * se
    emp_norm = float(np.linalg.norm(emp))
    model_norm = float(np.linalg.norm(model))
    cosine = (
        float(model @ emp / (model_norm * emp_norm)) if model_norm > 0 and emp_norm > 0 else 0.0
    )
    ratios = model[significant] / emp[significant]
    # Same, with the unconditional mean state residual (model bias) taken out.
    centred = emp - (e_s / rmse).mean(0)
    centred_norm = float(np.linalg.norm(centred))
    # Null: subsets of the same size chosen without looking at the reward residual.
    rng = np.random.default_rng(0)
    z = e_s / rmse
    k = int(upper.sum())
    idx = np.argsort(rng.random((SHIFT_NULL_DRAWS, len(z))), axis=1)[:, :k]
    null_means = z[idx].mean(1)
    null_norms = np.linalg.norm(null_means, axis=1)
    null_centred = np.linalg.norm(null_means - z.mean(0), axis=1)
    block_means = block_null_means(z, e_r, SHIFT_NULL_BLOCK, SHIFT_NULL_DRAWS, rng)
    block_norms = np.linalg.norm(block_means, axis=1)
    # A norm of a noisy vector is biased up by the noise: E|c + n|^2 = |c|^2 + E|n|^2.
    # Centred on the mean residual, the block null's mean square estimates E|n|^2.
    noise_sq = float(np.mean(np.sum((block_means - z.mean(0)) ** 2, axis=1)))
    debiased = math.sqrt(max(centred_norm**2 - noise_sq, 0.0))
    return {
        "null_p95": float(np.quantile(null_norms, 0.95)),
        "null_p": float((null_norms >= emp_norm).mean()),
        "block_null_p95": float(np.quantile(block_norms, 0.95)),
        "block_null_p": float((block_norms >= emp_norm).mean()),
        "debiased_centred_norm": debiased,
        "norm_ratio_debiased": model_norm / debiased if debiased > 0 else float("inf"),
        "empirical_norm": emp_norm,
        "model_norm": model_norm,
        "centred_norm": centred_norm,
        "null_centred_p95": float(np.quantile(null_centred, 0.95)),
        "null_centred_p": float((null_centred >= centred_norm).mean()),
        "norm_ratio": model_norm / emp_norm if emp_norm > 0 else float("nan"),
        "cosine": cosine,
        "median_ratio_significant": float(np.median(ratios)) if len(ratios) else float("nan"),
        "n_significant": int(significant.sum()),
        "model_shift": model.tolist(),
        "empirical_shift": emp.tolist(),
        "empirical_se": se.tolist(),
        "empirical_shift_centred": centred.tolist(),
        "norm_ratio_centred": model_norm / centred_norm if centred_norm > 0 else float("nan"),
        "cosine_centred": (
            float(model @ centred / (model_norm * centred_norm))
            if model_norm > 0 and centred_norm > 0
            else 0.0
        ),
    }


def block_null_means(
    z: np.ndarray, e_r: np.ndarray, block: int, draws: int, rng: np.random.Generator
) -> np.ndarray:
    """Empirical shifts (draws x d) with the reward residuals moved to other runs of ``block``.

    Each draw pairs the state residuals ``z`` (N x d, in RMSE units) of every run of
    ``block`` consecutive points with the reward residuals of another run (a random
    permutation of whole runs; a trailing partial run is dropped). That keeps the errors'
    persistence along a trajectory and the share of upper-half rewards, and breaks any
    reward-state coupling, so the draws are what the empirical shift looks like when there
    is none. NaN with fewer than two runs.
    """
    runs = len(z) // block
    if runs < 2:
        return np.full((draws, z.shape[1]), np.nan)
    zs = z[: runs * block]
    er = e_r[: runs * block].reshape(runs, block)
    means = np.zeros((draws, z.shape[1]))
    for i in range(draws):
        upper = er[rng.permutation(runs)].ravel() > 0
        if upper.any():
            means[i] = zs[upper].mean(0)
    return means


def conditional_slope(
    y: np.ndarray,
    mean: np.ndarray,
    cov: np.ndarray,
    block: int = SHIFT_NULL_BLOCK,
    draws: int = SHIFT_NULL_DRAWS,
) -> dict[str, Any]:
    """Point by point, is the model's reward-to-state map Sigma_sr / Sigma_rr the data's?

    HOT-GP moves the state by ``Sigma_sr / Sigma_rr * (r' - mu_r)``. Given the observed
    reward residual, the model's expected state residual is ``c_n = Sigma_sr(n) /
    Sigma_rr(n) * e_r(n)`` (state-RMSE units, like ``z_n``). If that map is right,
    ``E[z | e_r] = c`` and the least-squares slope of ``z`` on ``c`` (through 0, pooled
    over points and state dims) is 1; a coupling k times too strong gives 1/k, a coupling
    the data lack gives 0. Unlike the shift, which averages the coupling over the inputs,
    this sees a coupling whose sign changes with the input. ``slope_lo``/``slope_hi``: a
    95% interval from resampling whole runs of ``block`` consecutive points (a trailing
    partial run is dropped); ``r2_gain``: the share of the state residuals' square that
    conditioning on the reward residual removes (1 - |z - c|^2 / |z|^2).
    """
    resid = y - mean
    e_s, e_r = resid[:, :-1], resid[:, -1]
    rmse = np.sqrt((e_s**2).mean(0))
    rmse = np.where(rmse > 0, rmse, 1.0)
    z = e_s / rmse
    c = cov[:, :-1, -1] / cov[:, -1, -1][:, None] * e_r[:, None] / rmse
    den = float((c * c).sum())
    out: dict[str, Any] = {
        "slope": float((c * z).sum() / den) if den > 0 else float("nan"),
        "r2_gain": float(1.0 - ((z - c) ** 2).sum() / (z**2).sum()),
        "slope_lo": float("nan"),
        "slope_hi": float("nan"),
    }
    runs = len(z) // block
    if den > 0 and runs >= 2:
        cut = runs * block
        num_r = (c * z)[:cut].reshape(runs, -1).sum(1)
        den_r = (c * c)[:cut].reshape(runs, -1).sum(1)
        idx = np.random.default_rng(0).integers(0, runs, size=(draws, runs))
        with np.errstate(invalid="ignore", divide="ignore"):
            boot = num_r[idx].sum(1) / den_r[idx].sum(1)
        lo, hi = np.nanquantile(boot, [0.025, 0.975])
        out["slope_lo"], out["slope_hi"] = float(lo), float(hi)
    return out


def reward_state_correlations(y: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> dict[str, Any]:
    """Held-out residual correlation of reward with each state dim vs the model's mean one."""
    resid = y - mean
    with np.errstate(invalid="ignore", divide="ignore"):  # constant residual columns give 0
        emp = np.array(
            [np.corrcoef(resid[:, j], resid[:, -1])[0, 1] for j in range(y.shape[1] - 1)]
        )
    sd = np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
    pred = (cov[:, :-1, -1] / (sd[:, :-1] * sd[:, -1:])).mean(0)
    return {
        "empirical": np.nan_to_num(emp).tolist(),
        "predicted_mean": pred.tolist(),
        "max_abs_empirical": float(np.max(np.abs(np.nan_to_num(emp)))),
        "max_abs_predicted": float(np.max(np.abs(pred))),
    }
