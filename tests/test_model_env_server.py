"""``ModelEnv`` against a real hotgpd: gymnasium's env checker, and steps that are the
served model's rollouts."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.utils.env_checker import check_env
from hotgp import Client, tasks
from hotgp.model_env import ModelEnv

SMALL_MODEL: dict[str, Any] = {
    "mlp": {"hidden": 32, "layers": 2, "max_epochs": 30},
    "gp": {"num_inducing": 16, "max_epochs": 30, "min_epochs": 5, "noise_rank": 1},
    "gp_subsample": 200,
    "seed": 0,
}


def _real_data(n: int, seed: int) -> tuple[np.ndarray, ...]:
    env = tasks.make("sparse-reacher", seed=seed)
    env.action_space.seed(seed)
    s, a, s2, r = [], [], [], []
    obs, _ = env.reset()
    for _ in range(n):
        act = env.action_space.sample()
        nxt, rew, term, trunc, _ = env.step(act)
        s.append(obs), a.append(act), s2.append(nxt), r.append(rew)
        obs = env.reset()[0] if term or trunc else nxt
    return tuple(np.asarray(x, dtype=np.float64) for x in (s, a, s2, r))


def test_model_env_on_served_model(hotgpd: Any) -> None:
    spec = tasks.TASKS["sparse-reacher"]
    s, a, s2, r = _real_data(400, seed=3)
    with Client("model-env", endpoint=hotgpd.endpoint, timeout=60.0) as client:
        client.create(spec.obs_dim, spec.act_dim, SMALL_MODEL)
        client.push_transitions(s, a, s2, r)
        version = client.fit().version
        params = {"q_lo": 0.3, "q_hi": 1.0}
        env = ModelEnv(client, s, spec=spec, rule="hot_gp", rule_params=params, horizon=5, seed=0)
        check_env(env, skip_render_check=True)

        # A step is the served model's rollout from that state with the request's seed.
        obs, _ = env.reset(seed=11)
        assert any(np.array_equal(obs, row) for row in s), "start state is not a real state"
        action = np.array([0.3, -0.2])
        nxt, rew, term, trunc, info = env.step(action)
        assert info["model_version"] == version
        direct = client.rollout(obs[None], action[None], "hot_gp", seed=info["seed"], **params)
        np.testing.assert_array_equal(nxt, direct.next_states[0].astype(nxt.dtype))
        assert rew == direct.rewards[0]
        assert not term and not trunc

        # Truncation at the horizon; the same seed gives the same trajectory.
        def trajectory() -> list[np.ndarray]:
            o, _ = env.reset(seed=5)
            out = [o]
            for _ in range(5):
                o, _, _, tr, _ = env.step(np.array([0.1, 0.1]))
                out.append(o)
            assert tr
            return out

        first, second = trajectory(), trajectory()
        for x, y in zip(first, second, strict=True):
            np.testing.assert_array_equal(x, y)
