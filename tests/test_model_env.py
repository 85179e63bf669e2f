"""``hotgp.model_env.ModelEnv`` against an in-test client with a known linear model.

The fake client's model: s' = W s + U a + b + 0.01·ε and r = c·s' − ‖a‖², with ε drawn from
``np.random.default_rng(seed)`` of the request, so results depend on the seed exactly as
the server's do (same seed, same model version, same result).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hotgp import tasks
from hotgp.model_env import ModelEnv

D, M = 3, 2


@dataclass
class FakeRollout:
    next_states: np.ndarray
    rewards: np.ndarray
    version: int


@dataclass
class FakeStatus:
    version: int


class LinearClient:
    def __init__(self, version: int = 7, with_version: bool = True) -> None:
        gen = np.random.default_rng(123)
        self.W = np.eye(D) + 0.1 * gen.standard_normal((D, D))
        self.U = gen.standard_normal((D, M))
        self.b = gen.standard_normal(D)
        self.c = gen.standard_normal(D)
        self.version = version
        self.with_version = with_version
        self.calls: list[dict[str, Any]] = []

    def predict(self, states: np.ndarray, actions: np.ndarray, seed: int) -> tuple[Any, Any]:
        noise = 0.01 * np.random.default_rng(seed).standard_normal(states.shape)
        nxt = states @ self.W.T + actions @ self.U.T + self.b + noise
        return nxt, nxt @ self.c - np.sum(actions**2, axis=-1)

    def rollout(
        self,
        states: np.ndarray,
        actions: np.ndarray,
        rule: str | None = None,
        *,
        seed: int = 0,
        **params: Any,
    ) -> Any:
        self.calls.append(
            {
                "states": states.copy(),
                "actions": actions.copy(),
                "rule": rule,
                "seed": seed,
                "params": params,
            }
        )
        nxt, rew = self.predict(states, actions, seed)
        if self.with_version:
            return FakeRollout(nxt, rew, self.version)
        return type("R", (), {"next_states": nxt, "rewards": rew})()

    def status(self) -> FakeStatus:
        return FakeStatus(self.version)


START = np.array([[0.0, 0.0, 0.0], [1.0, -1.0, 0.5], [-2.0, 0.3, 0.1], [0.4, 0.4, -0.4]])


def _env(client: LinearClient | None = None, **kwargs: Any) -> ModelEnv:
    defaults: dict[str, Any] = {
        "observation_space": gym.spaces.Box(-np.inf, np.inf, shape=(D,), dtype=np.float64),
        "action_space": gym.spaces.Box(-1.0, 1.0, shape=(M,), dtype=np.float32),
        "rule": "hot_gp",
        "rule_params": {"q_lo": 0.2, "q_hi": 1.0},
        "horizon": 5,
        "seed": 0,
    }
    defaults.update(kwargs)
    return ModelEnv(client or LinearClient(), START, **defaults)


def test_env_checker_passes() -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(_env(), skip_render_check=True)
    # Only the checker's generic note on unbounded Box observations may appear.
    messages = [str(w.message) for w in caught if "infinity" not in str(w.message)]
    assert messages == []


def test_reset_draws_uniformly_from_start_states() -> None:
    env = _env()
    counts = np.zeros(len(START), dtype=int)
    for i in range(400):
        obs, info = env.reset(seed=i)
        matches = np.flatnonzero(np.all(START == obs, axis=1))
        assert matches.size == 1, obs
        assert info["start_index"] == matches[0]
        counts[matches[0]] += 1
    # 100 expected per row; a 4-sigma band (sigma ≈ 8.7) for a fair draw.
    assert np.all(np.abs(counts - 100) < 35), counts


def test_step_applies_the_model_with_the_requested_rule() -> None:
    client = LinearClient()
    env = _env(client)
    obs, _ = env.reset(seed=1)
    action = np.array([0.5, -0.25], dtype=np.float32)
    nxt, reward, terminated, truncated, info = env.step(action)
    call = client.calls[-1]
    assert call["rule"] == "hot_gp" and call["params"] == {"q_lo": 0.2, "q_hi": 1.0}
    np.testing.assert_array_equal(call["states"], obs.reshape(1, -1))
    np.testing.assert_array_equal(call["actions"], action.reshape(1, -1).astype(np.float64))
    want_s, want_r = client.predict(obs.reshape(1, -1), action.reshape(1, -1), call["seed"])
    np.testing.assert_allclose(nxt, want_s[0], rtol=1e-12)
    assert reward == pytest.approx(float(want_r[0]), rel=1e-12)
    assert info["model_version"] == 7 and info["seed"] == call["seed"]
    assert not terminated and not truncated
    # The next step starts from the model's next state, not a real one.
    env.step(action)
    np.testing.assert_array_equal(client.calls[-1]["states"][0], nxt)


def test_actions_are_clipped_to_the_action_space() -> None:
    client = LinearClient()
    env = _env(client)
    env.reset(seed=0)
    env.step(np.array([3.0, -7.0]))
    np.testing.assert_array_equal(client.calls[-1]["actions"], [[1.0, -1.0]])


def test_truncates_at_the_horizon() -> None:
    env = _env(horizon=4)
    env.reset(seed=0)
    flags = [env.step(env.action_space.sample())[2:4] for _ in range(4)]
    assert flags == [(False, False)] * 3 + [(False, True)]
    env.reset(seed=1)  # a new episode counts from zero again
    assert env.step(env.action_space.sample())[3] is False


def test_termination_fn_is_respected() -> None:
    seen: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def far(obs: np.ndarray, act: np.ndarray, nxt: np.ndarray) -> np.ndarray:
        seen.append((obs, act, nxt))
        return np.linalg.norm(nxt, axis=-1) > 3.0

    env = _env(horizon=50, termination_fn=far)
    env.reset(seed=0)
    for t in range(50):
        nxt, _, terminated, truncated, _ = env.step(np.ones(M, dtype=np.float32))
        if terminated:
            break
    assert terminated and not truncated, "the linear model should leave the ball"
    assert np.linalg.norm(nxt) > 3.0 and t < 49
    obs, act, n = seen[-1]
    assert obs.shape == (1, D) and act.shape == (1, M) and n.shape == (1, D)


def test_same_seed_same_trajectory() -> None:
    def trajectory(seed: int) -> np.ndarray:
        """Start state, then each step's next state and reward, as rows of D + 1."""
        env = _env(seed=seed)
        rows = [np.append(env.reset()[0], 0.0)]
        for k in range(5):
            a = np.array([np.sin(k), np.cos(k)], dtype=np.float32)
            obs, reward, *_ = env.step(a)
            rows.append(np.append(obs, reward))
        return np.stack(rows)

    np.testing.assert_array_equal(trajectory(11), trajectory(11))
    assert not np.array_equal(trajectory(11), trajectory(12))


def test_request_seeds_differ_between_steps() -> None:
    client = LinearClient()
    env = _env(client)
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.zeros(M, dtype=np.float32))
    seeds = [c["seed"] for c in client.calls]
    assert len(set(seeds)) == 5 and all(0 <= s < 2**63 for s in seeds)


def test_model_version_from_status_when_rollouts_carry_none() -> None:
    env = _env(LinearClient(version=42, with_version=False))
    _, info = env.reset(seed=0)
    assert info["model_version"] == 42
    assert env.step(np.zeros(M, dtype=np.float32))[4]["model_version"] == 42


def test_spaces_and_termination_from_a_task_spec() -> None:
    spec = tasks.TASKS["pusher"]
    start = np.zeros((2, spec.obs_dim))
    env = ModelEnv(LinearClient(), start, spec=spec)
    assert env.observation_space.shape == (23,)
    assert env.action_space.shape == (7,)
    np.testing.assert_array_equal(env.action_space.high, np.full(7, 2.0, dtype=np.float32))
    assert env.horizon == 100 and env.termination_fn is spec.termination_fn


@pytest.mark.parametrize(
    ("start", "kwargs", "match"),
    [
        (np.zeros((0, D)), {}, "non-empty"),
        (np.zeros(D), {}, "non-empty"),
        (np.full((2, D), np.nan), {}, "NaN"),
        (np.zeros((2, D + 1)), {}, "dim 4"),
        (START, {"horizon": 0}, "horizon"),
        (START, {"rule": "hucrl"}, "eta"),
    ],
)
def test_bad_arguments_raise(start: np.ndarray, kwargs: dict[str, Any], match: str) -> None:
    base: dict[str, Any] = {
        "observation_space": gym.spaces.Box(-np.inf, np.inf, shape=(D,)),
        "action_space": gym.spaces.Box(-1.0, 1.0, shape=(M,)),
        "horizon": 5,
    }
    with pytest.raises(ValueError, match=match):
        ModelEnv(LinearClient(), start, **{**base, **kwargs})


def test_step_before_reset_raises() -> None:
    with pytest.raises(RuntimeError, match="reset"):
        _env().step(np.zeros(M, dtype=np.float32))


def test_a_second_sb3_algorithm_trains_in_the_model() -> None:
    """The module docstring's example, on the fake client: TD3 learns in ModelEnv."""
    from stable_baselines3 import TD3

    client = LinearClient()
    env = _env(client, horizon=10, seed=0)
    agent = TD3(
        "MlpPolicy",
        env,
        seed=0,
        learning_starts=20,
        train_freq=1,
        device="cpu",
        policy_kwargs={"net_arch": [16, 16]},
    )
    agent.learn(total_timesteps=60)
    assert agent.num_timesteps == 60
    assert len(client.calls) == 60  # every step went through the model
    action, _ = agent.predict(START[1], deterministic=True)
    assert action.shape == (M,) and np.all(np.abs(action) <= 1.0)
