"""push -> fit -> rollout through hotgpd for every rule: shapes, versions, seeds, and the
rule's defining formula checked against the predictive mean and covariance it returns."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from hotgp import Client, Rollout
from hotgp.server import Hotgpd
from scipy.stats import norm
from service_helpers import (
    ACTION_DIM,
    SMALL_CONFIG,
    STATE_DIM,
    FloatArray,
    hotgpd_binary,
    synthetic,
)

N = 64  # rollout rows
D, T = STATE_DIM, STATE_DIM + 1

RULE_CASES: dict[str, dict[str, Any]] = {
    "mean": {},
    "sample": {},
    "hot_gp": {},
    "hot_gp_sample_state": {"sample_state": True},
    "hot_gp_variance": {"reward_scale": "variance"},
    "hot_gp_band": {"q_lo": 0.2, "q_hi": 0.7, "sample_state": True, "reward_scale": "variance"},
    "optimistic_independent": {"q_lo": 0.6},
    "hucrl": {"beta": 0.5},
    "hucrl_search": {"beta": 1.0, "num_samples": 8, "clip": 0.05},
}
"""Rule variants by test id; the rule name is the id up to a known rule prefix."""


def rule_name(case: str) -> str:
    for name in ("optimistic_independent", "hucrl_search", "hot_gp", "hucrl", "mean", "sample"):
        if case.startswith(name):
            return name
    raise AssertionError(case)


class Fitted:
    """A served model fitted once for this module, and inputs to roll out from."""

    def __init__(self, client: Client, version: int, states: FloatArray, actions: FloatArray):
        self.client = client
        self.version = version
        self.states = states
        self.actions = actions
        rng = np.random.default_rng(5)
        self.eta = rng.uniform(-1.0, 1.0, states.shape)

    def rollout(self, case: str, seed: int = 0, **kwargs: Any) -> Rollout:
        params = dict(RULE_CASES[case])
        name = rule_name(case)
        if name == "hucrl":
            params["eta"] = self.eta
        params.update(kwargs)
        return self.client.rollout(self.states, self.actions, name, seed=seed, **params)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Hotgpd]:
    with Hotgpd(hotgpd_binary(), data_dir=tmp_path_factory.mktemp("rollouts")) as server:
        yield server


@pytest.fixture(scope="module")
def fitted(server: Hotgpd) -> Iterator[Fitted]:
    with server.client("rules") as client:
        status = client.create(STATE_DIM, ACTION_DIM, config=SMALL_CONFIG)
        assert status.created is True and status.version == 0 and status.num_transitions == 0
        s, a, s2, r = synthetic(400)
        ack = client.push_transitions(s, a, s2, r)
        assert (ack.accepted, ack.num_transitions, ack.created, ack.version) == (400, 400, False, 0)
        report = client.fit()
        assert report.version >= 1
        states, actions, _, _ = synthetic(N, seed=99)
        yield Fitted(client, report.version, states, actions)


def test_create_push_fit_status(server: Hotgpd, fitted: Fitted) -> None:
    status = fitted.client.status()
    assert status.model == "rules"
    assert (status.state_dim, status.action_dim) == (STATE_DIM, ACTION_DIM)
    assert status.num_transitions == 400 and status.version == fitted.version
    assert status.config["gp"]["num_inducing"] == SMALL_CONFIG["gp"]["num_inducing"]
    assert status.config["mlp"]["hidden"] == SMALL_CONFIG["mlp"]["hidden"]
    fit = status.last_fit
    assert fit is not None and fit.version == fitted.version
    assert fit.num_transitions == 400 and 0 < fit.num_train < 400 and fit.num_val > 0
    assert fit.num_train + fit.num_val == 400
    assert fit.mean_train_loss.size >= 1 and np.all(np.isfinite(fit.mean_train_loss))
    assert fit.mean_val_mse.size == fit.mean_train_loss.size
    assert fit.gp_elbo.size >= 1 and np.all(np.isfinite(fit.gp_elbo))
    assert fit.noise_std.shape == (T,) and np.all(fit.noise_std > 0)
    assert fit.kernel_scale.size >= 1 and fit.mean_lengthscale.size == fit.kernel_scale.size
    assert fit.seconds >= fit.seconds_gp >= 0 and fit.seconds >= fit.seconds_mean >= 0
    assert isinstance(fit.raw, dict) and fit.raw, "report_json should hold the full report"
    # The server's default rule (unset in create) is HOT-GP with the band [0.5, 1].
    assert status.default_rule is not None and status.default_rule.name == "hot_gp"
    assert status.default_rule.params["q_lo"] == 0.5 and status.default_rule.params["q_hi"] == 1
    assert not status.fitting, "the fit has replied: status must not say it is running"


def test_create_is_idempotent_and_keeps_the_data(fitted: Fitted) -> None:
    again = fitted.client.create(STATE_DIM, ACTION_DIM, config=SMALL_CONFIG)
    assert again.created is False
    assert again.num_transitions == 400 and again.version == fitted.version


@pytest.mark.parametrize("case", RULE_CASES)
def test_every_rule_shapes_version_and_seed(fitted: Fitted, case: str) -> None:
    out = fitted.rollout(case, seed=3)
    assert out.version == fitted.version
    assert out.next_states.shape == (N, D) and out.rewards.shape == (N,)
    assert out.next_states.dtype == np.float64 and out.rewards.dtype == np.float64
    assert np.all(np.isfinite(out.next_states)) and np.all(np.isfinite(out.rewards))
    assert out.mean is None and out.cov is None
    again = fitted.rollout(case, seed=3)
    assert again.next_states.tobytes() == out.next_states.tobytes(), "same seed, same states"
    assert again.rewards.tobytes() == out.rewards.tobytes(), "same seed, same rewards"
    other = fitted.rollout(case, seed=4)
    random_rule = rule_name(case) in ("sample", "hot_gp", "optimistic_independent")
    if random_rule:
        assert not np.array_equal(other.rewards, out.rewards), "another seed, another draw"
    elif rule_name(case) in ("mean", "hucrl"):
        assert np.array_equal(other.rewards, out.rewards), f"{case} draws nothing at random"


@pytest.mark.parametrize("case", RULE_CASES)
def test_return_prediction_shapes_and_psd(fitted: Fitted, case: str) -> None:
    out = fitted.rollout(case, seed=3, return_prediction=True)
    plain = fitted.rollout(case, seed=3)
    assert out.mean is not None and out.cov is not None
    assert out.mean.shape == (N, T) and out.cov.shape == (N, T, T)
    assert np.array_equal(out.next_states, plain.next_states), "asking for μ, Σ changes nothing"
    np.testing.assert_allclose(out.cov, np.swapaxes(out.cov, 1, 2), rtol=0, atol=1e-12)
    eig = np.linalg.eigvalsh(out.cov)
    assert np.all(eig > -1e-10 * np.abs(eig).max(axis=1, keepdims=True)), "Σ must be PSD"
    assert np.all(np.diagonal(out.cov, axis1=1, axis2=2) > 0)


def prediction(fitted: Fitted) -> tuple[FloatArray, FloatArray]:
    out = fitted.rollout("mean", return_prediction=True)
    assert out.mean is not None and out.cov is not None
    return out.mean, out.cov


def test_mean_rule_is_the_predictive_mean(fitted: Fitted) -> None:
    out = fitted.rollout("mean", return_prediction=True)
    assert out.mean is not None
    np.testing.assert_allclose(out.next_states, fitted.states + out.mean[:, :D], rtol=1e-12)
    np.testing.assert_allclose(out.rewards, out.mean[:, D], rtol=1e-12)


def test_sample_rule_spreads_like_its_covariance(fitted: Fitted) -> None:
    mu, cov = prediction(fitted)
    z = []
    for seed in range(10):
        out = fitted.rollout("sample", seed=seed)
        z.append((out.rewards - mu[:, D]) / np.sqrt(cov[:, D, D]))
    z_all = np.concatenate(z)
    assert abs(z_all.mean()) < 0.25 and 0.7 < z_all.std() < 1.3


@pytest.mark.parametrize(("q_lo", "q_hi"), [(0.5, 1.0), (0.9, 1.0), (0.2, 0.7), (0.0, 0.3)])
def test_hot_gp_reward_in_band_and_state_conditioned_on_it(
    fitted: Fitted, q_lo: float, q_hi: float
) -> None:
    mu, cov = prediction(fitted)
    out = fitted.rollout("hot_gp", seed=11, q_lo=q_lo, q_hi=q_hi)
    mu_r, var_r = mu[:, D], cov[:, D, D]
    z = (out.rewards - mu_r) / np.sqrt(var_r)
    tol = 1e-9
    assert np.all(z >= norm.ppf(q_lo) - tol) and np.all(z <= norm.ppf(q_hi) + tol)
    cond = mu[:, :D] + cov[:, :D, D] * ((out.rewards - mu_r) / var_r)[:, None]
    np.testing.assert_allclose(out.next_states - fitted.states, cond, rtol=1e-8, atol=1e-12)


def test_hot_gp_state_sampling_draws_around_the_conditional_mean(fitted: Fitted) -> None:
    mu, cov = prediction(fitted)
    out = fitted.rollout("hot_gp_sample_state", seed=12)
    mu_r, var_r = mu[:, D], cov[:, D, D]
    cond_mean = mu[:, :D] + cov[:, :D, D] * ((out.rewards - mu_r) / var_r)[:, None]
    cond_var = np.diagonal(cov[:, :D, :D], axis1=1, axis2=2) - cov[:, :D, D] ** 2 / var_r[:, None]
    dev = (out.next_states - fitted.states - cond_mean) / np.sqrt(np.maximum(cond_var, 1e-300))
    assert not np.allclose(dev, 0.0), "state sampling must not return the conditional mean"
    assert np.all(np.abs(dev) < 6.0) and 0.5 < dev.std() < 1.5
    assert np.all(out.rewards >= mu_r - 1e-9), "q_lo = 0.5: rewards above their mean"


def test_reward_scale_variance_multiplies_the_same_draw_by_the_variance(fitted: Fitted) -> None:
    mu, cov = prediction(fitted)
    std = fitted.rollout("hot_gp", seed=13)
    var = fitted.rollout("hot_gp_variance", seed=13)
    mu_r, var_r = mu[:, D], cov[:, D, D]
    z_std = (std.rewards - mu_r) / np.sqrt(var_r)
    z_var = (var.rewards - mu_r) / var_r
    np.testing.assert_allclose(z_var, z_std, rtol=1e-7, atol=1e-9)
    assert not np.allclose(var.rewards, std.rewards)


def test_optimistic_independent_reward_in_band_states_from_marginals(fitted: Fitted) -> None:
    mu, cov = prediction(fitted)
    out = fitted.rollout("optimistic_independent", seed=14)
    z = (out.rewards - mu[:, D]) / np.sqrt(cov[:, D, D])
    assert np.all(z >= norm.ppf(0.6) - 1e-9)
    sd = np.sqrt(np.diagonal(cov[:, :D, :D], axis1=1, axis2=2))
    dev = (out.next_states - fitted.states - mu[:, :D]) / sd
    assert np.all(np.abs(dev) < 6.0) and 0.5 < dev.std() < 1.5


def test_hucrl_hallucinates_along_the_state_cholesky_factor(fitted: Fitted) -> None:
    mu, cov = prediction(fitted)
    beta = RULE_CASES["hucrl"]["beta"]
    out = fitted.rollout("hucrl")
    chol = np.linalg.cholesky(cov[:, :D, :D])
    delta = mu[:, :D] + beta * np.einsum("nij,nj->ni", chol, fitted.eta)
    np.testing.assert_allclose(out.next_states - fitted.states, delta, rtol=1e-6, atol=1e-9)
    gain = np.linalg.solve(cov[:, :D, :D], cov[:, :D, D][:, :, None])[:, :, 0]
    reward = mu[:, D] + np.einsum("ni,ni->n", gain, delta - mu[:, :D])
    np.testing.assert_allclose(out.rewards, reward, rtol=1e-6, atol=1e-9)
    zero = fitted.rollout("hucrl", eta=np.zeros_like(fitted.eta))
    np.testing.assert_allclose(zero.next_states - fitted.states, mu[:, :D], rtol=1e-9)
    np.testing.assert_allclose(zero.rewards, mu[:, D], rtol=1e-9)


def test_hucrl_search_stays_within_clip_and_scores_by_the_model_reward(fitted: Fitted) -> None:
    mu, _ = prediction(fitted)
    clip = RULE_CASES["hucrl_search"]["clip"]
    out = fitted.rollout("hucrl_search", seed=15)
    dev = out.next_states - fitted.states - mu[:, :D]
    assert np.all(np.abs(dev) <= clip + 1e-9)
    # With clip = 0 every candidate is the mean state change; its reward is the model's
    # predicted reward at the (normalized) next state, the reference's scoring fixed.
    zero = fitted.rollout("hucrl_search", seed=15, clip=0.0)
    np.testing.assert_allclose(zero.next_states - fitted.states, mu[:, :D], rtol=1e-9)
    at_next = fitted.client.rollout(zero.next_states, fitted.actions, "mean")
    np.testing.assert_allclose(zero.rewards, at_next.rewards, rtol=1e-7, atol=1e-9)
    # More candidates can only raise each point's best reward (the mean is candidate 0).
    assert np.all(out.rewards >= zero.rewards - 1e-9)


def test_default_rule_from_create_is_used_when_none_is_named(server: Hotgpd) -> None:
    with server.client("greedy") as client:
        status = client.create(STATE_DIM, ACTION_DIM, config=SMALL_CONFIG, default_rule="mean")
        assert status.default_rule is not None and status.default_rule.name == "mean"
        client.push_transitions(*synthetic(300, seed=1))
        client.fit()
        s, a, _, _ = synthetic(16, seed=2)
        by_default = client.rollout(s, a, seed=5)
        named = client.rollout(s, a, "mean", seed=5)
        assert np.array_equal(by_default.next_states, named.next_states)
        assert np.array_equal(by_default.rewards, named.rewards)


def test_rollout_rows_do_not_depend_on_the_batch_they_come_in(fitted: Fitted) -> None:
    whole = fitted.rollout("mean", return_prediction=True)
    part = fitted.client.rollout(
        fitted.states[5:9], fitted.actions[5:9], "mean", return_prediction=True
    )
    np.testing.assert_allclose(part.next_states, whole.next_states[5:9], rtol=1e-10)
    assert part.cov is not None and whole.cov is not None
    np.testing.assert_allclose(part.cov, whole.cov[5:9], rtol=1e-9, atol=1e-15)


def test_status_is_not_fitting_once_the_fit_replied(server: Hotgpd) -> None:
    """The fit's reply means the fit is over; a status right after must agree."""
    with server.client("refits") as client:
        client.create(STATE_DIM, ACTION_DIM, config=SMALL_CONFIG)
        client.push_transitions(*synthetic(300, seed=6))
        seen = []
        for _ in range(10):
            report = client.fit()
            status = client.status()
            seen.append((report.version, status.version, status.fitting))
        assert all(v == sv for v, sv, _ in seen), seen
        assert not any(fitting for _, _, fitting in seen), (
            f"status said fitting=True right after the fit replied: {seen}"
        )
