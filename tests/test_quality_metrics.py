"""The quality metrics of bench/quality/compare.py (``hotgp_bench.metrics``): the shift
metric's nulls, the conditional slope, and the exact Reacher-v5 reward
(``hotgp_bench.reacher_reward``).

Held-out errors persist along a trajectory, so the i.i.d. null (random subsets that
ignore the reward) understates how large an empirical shift can be by chance; the
block-permutation null must stay calibrated there and still detect a real coupling.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hotgp_bench import metrics, reacher_reward

N, BLOCK, D = 1000, metrics.SHIFT_NULL_BLOCK, 3


def residuals(rng: np.random.Generator, coupling: float, n: int = N) -> np.ndarray:
    """n x (D + 1) residuals: run-constant offsets plus a little noise, reward last."""
    runs = n // BLOCK

    def persistent(cols: int) -> np.ndarray:
        return np.repeat(rng.normal(size=(runs, cols)), BLOCK, axis=0) + 0.3 * rng.normal(
            size=(n, cols)
        )

    states = persistent(D)
    reward = persistent(1)[:, 0] + coupling * states[:, 0]
    return np.column_stack([states, reward])


def shift(y: np.ndarray) -> dict[str, Any]:
    n, t = y.shape
    return metrics.optimistic_shift(y, np.zeros_like(y), np.broadcast_to(np.eye(t), (n, t, t)))


@pytest.fixture
def fewer_draws(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(metrics, "SHIFT_NULL_DRAWS", 400)


@pytest.mark.usefixtures("fewer_draws")
def test_block_null_is_calibrated_where_the_iid_null_is_not() -> None:
    rng = np.random.default_rng(0)
    reps = 60
    iid = block = 0
    for _ in range(reps):
        sh = shift(residuals(rng, coupling=0.0))
        iid += sh["null_p"] < 0.05
        block += sh["block_null_p"] < 0.05
    # No coupling: a calibrated test rejects ~5% of the time.
    assert block / reps <= 0.15, block
    assert iid / reps >= 0.5, iid


@pytest.mark.usefixtures("fewer_draws")
def test_block_null_detects_a_real_coupling() -> None:
    # 100 runs (20 are too few independent errors to tell a coupling apart reliably).
    rng = np.random.default_rng(1)
    ps = [shift(residuals(rng, coupling=1.0, n=100 * BLOCK))["block_null_p"] for _ in range(5)]
    assert max(ps) < 0.01, ps


def test_block_null_keeps_the_runs_and_needs_two() -> None:
    rng = np.random.default_rng(2)
    z = rng.normal(size=(2 * BLOCK + 7, 2))
    e_r = rng.normal(size=len(z))
    norms = np.linalg.norm(metrics.block_null_means(z, e_r, BLOCK, 50, rng), axis=1)
    # Two runs: the permutation either keeps the pairing or swaps the runs.
    full = np.linalg.norm(z[: 2 * BLOCK][e_r[: 2 * BLOCK] > 0].mean(0))
    swapped = np.concatenate([e_r[BLOCK : 2 * BLOCK], e_r[:BLOCK]])
    other = np.linalg.norm(z[: 2 * BLOCK][swapped > 0].mean(0))
    assert set(np.round(norms, 12)) <= {round(full, 12), round(other, 12)}
    assert np.isnan(metrics.block_null_means(z[:BLOCK], e_r[:BLOCK], BLOCK, 5, rng)).all()


@pytest.mark.usefixtures("fewer_draws")
@pytest.mark.parametrize("coupling", [0.0, 0.15])
def test_debiased_norm_removes_most_of_the_noise_bias(coupling: float) -> None:
    # Weak or no coupling, as on Reacher-v5, over 200 runs (the long held-out set).
    rng = np.random.default_rng(3)
    # The coupling's own centred shift, from a sample large enough to have little noise.
    truth = shift(residuals(rng, coupling, n=4000 * BLOCK))["centred_norm"]
    draws = [shift(residuals(rng, coupling, n=200 * BLOCK)) for _ in range(20)]
    raw = np.mean([d["centred_norm"] for d in draws])
    debiased = np.mean([d["debiased_centred_norm"] for d in draws])
    assert raw - truth > 0.03, (raw, truth)  # the plain norm is biased up by the noise
    assert abs(debiased - truth) < 0.5 * (raw - truth), (debiased, raw, truth)


def sign_flipping(
    rng: np.random.Generator, n: int, kappa: float, model_kappa: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals whose reward couples to state dim 0 with a sign that flips with the input
    (as Reacher-v5's does), and a model with coupling ``model_kappa`` of that shape.

    The state residuals persist along runs of BLOCK points; the reward is
    ``kappa * u_n * z_n0`` plus noise with ``u_n = ±1``. Returns (y, mean, cov) with
    the residuals as ``y`` (mean 0).
    """
    runs = n // BLOCK
    z = np.repeat(rng.normal(size=(runs, D)), BLOCK, axis=0) + 0.3 * rng.normal(size=(n, D))
    u = rng.choice([-1.0, 1.0], size=n)
    reward = kappa * u * z[:, 0] + 0.5 * rng.normal(size=n)
    var_s = 1.0 + 0.3**2
    cov = np.zeros((n, D + 1, D + 1))
    cov[:, np.arange(D), np.arange(D)] = var_s
    cov[:, 0, D] = cov[:, D, 0] = model_kappa * u * var_s
    # The reward's variance is the data's (or the model's, where that is larger, so the
    # covariance stays positive definite): only the coupling differs.
    cov[:, D, D] = max(kappa, model_kappa) ** 2 * var_s + 0.25
    y = np.column_stack([z, reward])
    return y, np.zeros_like(y), cov


@pytest.mark.usefixtures("fewer_draws")
def test_conditional_slope_is_one_for_the_right_coupling_and_blind_spots_of_the_shift() -> None:
    rng = np.random.default_rng(3)
    covered, slopes, shift_norms = 0, [], []
    reps = 20
    for _ in range(reps):
        y, mean, cov = sign_flipping(rng, 2000, kappa=1.0, model_kappa=1.0)
        c = metrics.conditional_slope(y, mean, cov, draws=400)
        covered += c["slope_lo"] <= 1.0 <= c["slope_hi"]
        slopes.append(c["slope"])
        assert c["r2_gain"] > 0.05, c
        shift_norms.append(metrics.optimistic_shift(y, mean, cov)["model_norm"])
    assert covered >= 16, (covered, slopes)
    assert abs(np.mean(slopes) - 1.0) < 0.05, slopes
    # The sign flips with the input, so the average shift sees (almost) none of it.
    assert max(shift_norms) < 0.1, shift_norms


def test_conditional_slope_measures_how_wrong_the_coupling_is() -> None:
    rng = np.random.default_rng(4)
    # Half the coupling in Sigma_sr (the right Sigma_rr): the data move twice as far.
    y, mean, cov = sign_flipping(rng, 5000, kappa=1.0, model_kappa=0.5)
    assert metrics.conditional_slope(y, mean, cov, draws=400)["slope"] == pytest.approx(
        2.0, rel=0.15
    )
    # A coupling the data lack: slope near 0, and conditioning only adds error.
    y, mean, cov = sign_flipping(rng, 5000, kappa=0.0, model_kappa=1.0)
    c = metrics.conditional_slope(y, mean, cov, draws=400)
    assert c["slope_lo"] < 0.0 < c["slope_hi"] and abs(c["slope"]) < 0.1, c
    assert c["r2_gain"] < 0.0
    # No coupling in the model (diagonal covariance): undefined, not 0 or 1.
    diag = np.broadcast_to(np.eye(D + 1), cov.shape)
    assert np.isnan(metrics.conditional_slope(y, mean, diag)["slope"])


def test_exact_reward_delta_method_matches_monte_carlo() -> None:
    rng = np.random.default_rng(5)
    t = 11  # Reacher-v5: 10 state dims, reward last
    for _ in range(3):
        states = rng.normal(size=(1, 10))
        states[0, reacher_reward.TIP] = rng.normal(size=2) * 0.15
        actions = rng.normal(size=(1, 2)) * 0.5
        mean = np.zeros((1, t))
        mean[0, :10] = rng.normal(size=10) * 0.02
        g = rng.normal(size=(10, 10))
        scale = 0.05 * np.linalg.norm(states[0, reacher_reward.TIP] + mean[0, reacher_reward.TIP])
        s_ss = scale**2 * (g @ g.T / 10 + 0.1 * np.eye(10))
        cov = np.zeros((1, t, t))
        cov[0, :10, :10] = s_ss
        cov[0, -1, -1] = 1.0
        w = np.array([1.0, 0.7])
        o_mean, o_cov = reacher_reward.exact_reward_prediction(states, actions, mean, cov, w)
        ds = rng.multivariate_normal(mean[0, :10], s_ss, size=400_000)
        r = -w[0] * np.linalg.norm(
            states[0, reacher_reward.TIP] + ds[:, reacher_reward.TIP], axis=1
        )
        r -= w[1] * (actions**2).sum()
        sd_r = r.std()
        assert o_mean[0, -1] == pytest.approx(r.mean(), abs=0.02 * sd_r)
        assert o_cov[0, -1, -1] == pytest.approx(r.var(), rel=0.02)
        mc_cross = ((ds - ds.mean(0)) * (r - r.mean())[:, None]).mean(0)
        np.testing.assert_allclose(o_cov[0, :10, -1], mc_cross, atol=0.02 * sd_r * scale * 3)
        np.testing.assert_array_equal(o_cov[0, -1, :10], o_cov[0, :10, -1])
        # The state block and mean are the model's, untouched.
        np.testing.assert_array_equal(o_cov[0, :10, :10], s_ss)
        np.testing.assert_array_equal(o_mean[0, :10], mean[0, :10])
