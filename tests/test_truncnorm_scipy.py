"""The Rust percentile-truncated standard normal against scipy.

Drives ``hotgp-tool truncnorm`` (JSON in, JSON out) and compares with
``scipy.stats.truncnorm(a, b)`` where ``a = ndtri(q_lo)``, ``b = ndtri(q_hi)``:

* a Kolmogorov-Smirnov test of 20000 draws (fixed seeds, p > 0.001);
* the band quantiles at a grid of probabilities, relative 1e-12 in the bulk;
* the mean (relative 1e-12) and variance (relative 1e-11);
* the bounds, and the untruncated quantile function (q_lo = 0, q_hi = 1) against
  ``scipy.special.ndtri`` deep into both tails (relative 1e-14, down to p = 1e-300).

Tail tolerances: at probabilities within 1e-6 of 0 or 1, and for the band (0.999999, 1),
quantiles are compared at relative 1e-8. There the error is scipy's, not ours: checked
against mpmath at 60 digits, scipy 1.17's ``truncnorm(ndtri(0.1), inf).ppf(1 - 1e-9)`` is
off by 1.7e-9 relative (Rust: 6e-18), because the upper-tail probability is lost in
forming ``1 - p``; the Rust code forms it on the survival side. The variance of a far
upper-tail band is a difference of nearly equal terms (both codes lose ~1e-12 there:
Rust 4e-12, scipy 1e-12 against mpmath at q_lo = 0.999999), so it is compared at relative
1e-10 for (0.999999, 1). Quantiles within ~1e-6 of zero are compared with an absolute
1e-15: forming a probability near 1/2 as a double fixes them only to ~3e-17 absolute.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy import special, stats

BANDS: list[tuple[float, float]] = [
    (0.1, 1.0),
    (0.5, 1.0),
    (0.3, 0.9),
    (0.999, 1.0),
    (0.0, 1.0),
    (0.0, 0.2),
    (0.9, 0.99),
    (0.999999, 1.0),
]
PROBS: list[float] = [
    0.0,
    1e-12,
    1e-9,
    1e-6,
    1e-3,
    0.01,
    0.05,
    0.1,
    0.25,
    0.5,
    0.75,
    0.9,
    0.95,
    0.99,
    0.999,
    1 - 1e-6,
    1 - 1e-9,
    1.0,
]


@pytest.fixture(scope="session")
def tool(hotgp_tool: Path) -> Path:
    """The release binary from ``conftest.hotgp_tool`` (``HOTGP_TOOL``, else built once).

    This used to run its own ``cargo build -p hotgp-tool``, ignoring ``HOTGP_TOOL``; in CI,
    after ``cargo build --workspace``, that rebuilt a dozen crates with other features.
    """
    return hotgp_tool


def run_truncnorm(
    tool: Path, tmp_path: Path, q_lo: float, q_hi: float, n: int, seed: int, probs: list[float]
) -> dict[str, Any]:
    src = tmp_path / f"in_{seed}.json"
    dst = tmp_path / f"out_{seed}.json"
    src.write_text(json.dumps({"q_lo": q_lo, "q_hi": q_hi, "n": n, "seed": seed, "probs": probs}))
    subprocess.run(
        [str(tool), "truncnorm", "--input", str(src), "--output", str(dst)],
        check=True,
        capture_output=True,
    )
    out: dict[str, Any] = json.loads(dst.read_text())
    return out


def as_float(x: float | None, default: float) -> float:
    return default if x is None else float(x)


@pytest.mark.parametrize(("q_lo", "q_hi"), BANDS)
def test_draws_match_scipy(tool: Path, tmp_path: Path, q_lo: float, q_hi: float) -> None:
    a, b = float(special.ndtri(q_lo)), float(special.ndtri(q_hi))
    dist = stats.truncnorm(a, b)
    seed = 1000 + BANDS.index((q_lo, q_hi))
    out = run_truncnorm(tool, tmp_path, q_lo, q_hi, 20_000, seed, [])
    z = np.asarray(out["samples"], dtype=float)
    assert z.shape == (20_000,)
    assert np.all(np.isfinite(z))
    assert np.all(z >= a) and np.all(z <= b)
    result = stats.kstest(z, dist.cdf)
    assert result.pvalue > 1e-3, f"KS p = {result.pvalue} for ({q_lo}, {q_hi})"
    # Sample mean within 5 standard errors of the exact mean.
    se = np.sqrt(dist.var() / z.size)
    assert abs(z.mean() - dist.mean()) < 5 * se


@pytest.mark.parametrize(("q_lo", "q_hi"), BANDS)
def test_ppf_mean_var_bounds_match_scipy(
    tool: Path, tmp_path: Path, q_lo: float, q_hi: float
) -> None:
    a, b = float(special.ndtri(q_lo)), float(special.ndtri(q_hi))
    dist = stats.truncnorm(a, b)
    out = run_truncnorm(tool, tmp_path, q_lo, q_hi, 0, 0, PROBS)

    lo = as_float(out["lo"], -np.inf)
    hi = as_float(out["hi"], np.inf)
    if np.isfinite(a):
        np.testing.assert_allclose(lo, a, rtol=1e-14, atol=1e-15)
    else:
        assert out["lo"] is None
    if np.isfinite(b):
        np.testing.assert_allclose(hi, b, rtol=1e-14, atol=1e-15)
    else:
        assert out["hi"] is None

    far_tail = q_lo >= 1 - 1e-5
    for p, got_raw in zip(PROBS, out["ppf"], strict=True):
        want = float(dist.ppf(p))
        if not np.isfinite(want):
            assert got_raw is None, f"ppf({p}) should be infinite"
            continue
        got = float(got_raw)
        extreme = min(p, 1 - p) < 1.0001e-6
        rtol = 1e-8 if (far_tail or extreme) else 1e-12
        np.testing.assert_allclose(got, want, rtol=rtol, atol=1e-15, err_msg=f"ppf({p})")

    np.testing.assert_allclose(out["mean"], dist.mean(), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(out["var"], dist.var(), rtol=1e-10 if far_tail else 1e-11)


def test_untruncated_quantile_matches_ndtri_in_the_tails(tool: Path, tmp_path: Path) -> None:
    """With q_lo = 0, q_hi = 1 the band ppf is Phi^-1 itself (AS241), down to 1e-300."""
    lower = [10.0**-k for k in range(1, 301, 7)] + [1e-300]
    upper = [1 - 10.0**-k for k in range(1, 16)] + [1 - 2.0**-53]
    middle = list(np.linspace(0.01, 0.99, 99))
    probs = lower + middle + upper
    out = run_truncnorm(tool, tmp_path, 0.0, 1.0, 0, 0, probs)
    got = np.asarray(out["ppf"], dtype=float)
    want = special.ndtri(np.asarray(probs))
    # Relative 1e-14 (absolute near 0, where Phi^-1 crosses zero).
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-15)


def test_invalid_percentiles_fail(tool: Path, tmp_path: Path) -> None:
    for q_lo, q_hi in [(0.5, 0.5), (0.7, 0.3), (-0.1, 1.0), (0.1, 1.5)]:
        src = tmp_path / "bad.json"
        src.write_text(json.dumps({"q_lo": q_lo, "q_hi": q_hi, "n": 1, "seed": 0, "probs": []}))
        proc = subprocess.run(
            [str(tool), "truncnorm", "--input", str(src), "--output", str(tmp_path / "o.json")],
            check=False,
            capture_output=True,
            text=True,
        )
        assert proc.returncode != 0
        assert "invalid parameter" in proc.stderr
