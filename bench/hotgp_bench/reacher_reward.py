"""Reacher-v5's exact reward as a function of a predicted next state (delta method).

Reacher-v5's reward is ``-|d'| - |a|^2`` with ``d'`` the fingertip-minus-target vector of
the next state (``TIP``; checked on the data to 1e-6 by ``reward_weights``).
``exact_reward_prediction`` keeps a model's state-change mean and covariance and replaces
the reward's by their delta-method values under that function: the rescoring of
``bench/quality/reward_oracle.py``, checked against Monte Carlo in
``tests/test_quality_metrics.py``.
"""

from __future__ import annotations

import numpy as np

TIP = slice(8, 10)  # fingertip - target, in Reacher-v5's observation


def reward_weights(data: dict[str, np.ndarray]) -> tuple[np.ndarray, float]:
    """Least-squares weights of (|d'|, |a|^2) in -reward, and the largest misfit."""
    feats = np.column_stack(
        [np.linalg.norm(data["next_states"][:, TIP], axis=1), (data["actions"] ** 2).sum(1)]
    )
    w = np.linalg.lstsq(feats, -data["rewards"], rcond=None)[0]
    return w, float(np.abs(feats @ w + data["rewards"]).max())


def exact_reward_prediction(
    states: np.ndarray,
    actions: np.ndarray,
    mean: np.ndarray,
    cov: np.ndarray,
    w: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(mean, cov) with the last output replaced by r = -w0 |d + delta_d| - w1 |a|^2.

    ``mean``/``cov`` are N x T and N x T x T over [delta_s, r]. Delta method for
    ``f(delta_d) = -w0 |d + delta_d|`` around the predicted mean ``m = d + mu_d``:
    gradient ``J = -w0 m / |m|``, Hessian ``H = -w0 (I - m m^T / |m|^2) / |m|``;
    ``E f = f(m) + tr(H S) / 2``, ``Var f = J S J^T + tr(H S H S) / 2``,
    ``Cov(delta_s, f) = Sigma_{s,d} J^T`` (S: the predicted covariance of delta_d).
    """
    t = mean.shape[1]
    out_mean, out_cov = mean.copy(), cov.copy()
    m = states[:, TIP] + mean[:, TIP]
    norm = np.maximum(np.linalg.norm(m, axis=1), 1e-12)
    unit = m / norm[:, None]
    jac = -w[0] * unit
    hess = -w[0] * (np.eye(2)[None] - unit[:, :, None] * unit[:, None, :]) / norm[:, None, None]
    s_dd = cov[:, TIP, TIP]
    hs = hess @ s_dd
    out_mean[:, -1] = (
        -w[0] * norm - w[1] * (actions**2).sum(1) + 0.5 * np.trace(hs, axis1=1, axis2=2)
    )
    cross = np.einsum("nij,nj->ni", cov[:, : t - 1, TIP], jac)
    var = np.einsum("ni,ni->n", jac, cross[:, TIP]) + 0.5 * np.trace(hs @ hs, axis1=1, axis2=2)
    out_cov[:, : t - 1, -1] = out_cov[:, -1, : t - 1] = cross
    out_cov[:, -1, -1] = var
    return out_mean, out_cov
