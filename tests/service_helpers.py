"""Shared pieces of the hotgpd end-to-end tests (``tests/test_service_*.py``).

Every test spawns its own hotgpd on a free loopback port with a temporary data directory
(``hotgp.server.Hotgpd``). The binary comes from ``$HOTGPD`` or ``target/release/hotgpd``;
when neither exists the tests fail (never skip) and say to run ``make setup``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hotgp import Client, HotGpError
from hotgp._arrays import encode
from hotgp._proto import hotgp_pb2 as pb
from hotgp.server import find_binary
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

STATE_DIM = 3
ACTION_DIM = 2

SMALL_CONFIG: dict[str, Any] = {
    "mlp": {"hidden": 32, "layers": 2, "max_epochs": 40, "patience": 5},
    "gp": {"num_inducing": 16, "max_epochs": 30, "min_epochs": 5, "noise_rank": 1},
    "gp_subsample": 200,
    "seed": 0,
}
"""A model that fits in about a second on 400 transitions (field names of ModelConfig)."""

SLOW_CONFIG: dict[str, Any] = {
    "mlp": {"hidden": 128, "layers": 3, "max_epochs": 40, "patience": 1000},
    "gp": {"num_inducing": 64, "max_epochs": 150, "min_epochs": 150, "noise_rank": 1},
    "gp_subsample": 1000,
    "seed": 0,
}
"""A model whose fit takes several seconds on 2000 transitions (no early stopping)."""


def hotgpd_binary() -> Path:
    """The hotgpd binary, or fail the test saying how to build it."""
    try:
        return find_binary()
    except FileNotFoundError as exc:
        pytest.fail(str(exc), pytrace=False)


def synthetic(
    n: int,
    state_dim: int = STATE_DIM,
    action_dim: int = ACTION_DIM,
    *,
    seed: int = 0,
    reward_offset: float = 0.0,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """``n`` transitions of a smooth deterministic system plus a little noise.

    Returns (states, actions, next_states, rewards). The reward is ``reward_offset`` plus a
    term of size ~1, so models fitted with different offsets are told apart by their
    predicted rewards.
    """
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1.0, 1.0, (n, state_dim))
    a = rng.uniform(-1.0, 1.0, (n, action_dim))
    mix = np.cos(np.arange(state_dim * action_dim).reshape(action_dim, state_dim))
    delta = 0.1 * np.tanh(np.sin(2.0 * s) + a @ mix)
    s_next = s + delta + 0.01 * rng.standard_normal((n, state_dim))
    r = reward_offset + np.sin(s[:, 0]) - 0.5 * np.sum(a**2, axis=1) + 0.3 * delta[:, 0]
    r = r + 0.01 * rng.standard_normal(n)
    return s, a, s_next, r


def fitted_model(
    client: Client, n: int = 400, config: dict[str, Any] | None = None, **kwargs: Any
) -> tuple[int, tuple[FloatArray, FloatArray, FloatArray, FloatArray]]:
    """Create the client's model, push ``n`` synthetic transitions, fit; (version, data)."""
    data = synthetic(n, **kwargs)
    state_dim, action_dim = data[0].shape[1], data[1].shape[1]
    client.create(state_dim, action_dim, config=SMALL_CONFIG if config is None else config)
    client.push_transitions(*data)
    report = client.fit()
    return report.version, data


def raw_array(x: Any) -> pb.Array:
    """An Array message for ``x`` with no client-side checks (NaN, empty, any shape)."""
    return encode(np.asarray(x, dtype=np.float64))


def expect_error(code: str, fn: Any, *args: Any, **kwargs: Any) -> HotGpError:
    """Call ``fn``; assert it raises HotGpError with ``code``; return the error."""
    with pytest.raises(HotGpError) as info:
        fn(*args, **kwargs)
    err = info.value
    assert err.code == code, f"expected {code}, got {err.code}: {err.message}"
    assert err.message, "an error reply should say what is wrong"
    return err
