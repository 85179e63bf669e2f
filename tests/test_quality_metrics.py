"""The shift metric's nulls in bench/quality/compare.py.

Held-out errors persist along a trajectory, so the i.i.d. null (random subsets that
ignore the reward) understates how large an empirical shift can be by chance; the
block-permutation null must stay calibrated there and still detect a real coupling.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench" / "quality"))
import compare

N, BLOCK, D = 1000, compare.SHIFT_NULL_BLOCK, 3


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
    return compare.optimistic_shift(y, np.zeros_like(y), np.broadcast_to(np.eye(t), (n, t, t)))


@pytest.fixture
def fewer_draws(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(compare, "SHIFT_NULL_DRAWS", 400)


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
    norms = np.linalg.norm(compare.block_null_means(z, e_r, BLOCK, 50, rng), axis=1)
    # Two runs: the permutation either keeps the pairing or swaps the runs.
    full = np.linalg.norm(z[: 2 * BLOCK][e_r[: 2 * BLOCK] > 0].mean(0))
    swapped = np.concatenate([e_r[BLOCK : 2 * BLOCK], e_r[:BLOCK]])
    other = np.linalg.norm(z[: 2 * BLOCK][swapped > 0].mean(0))
    assert set(np.round(norms, 12)) <= {round(full, 12), round(other, 12)}
    assert np.isnan(compare.block_null_means(z[:BLOCK], e_r[:BLOCK], BLOCK, 5, rng)).all()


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
