"""Oracle test: the Rust residual GP (``hotgp-tool oracle``) against GPyTorch's LMC SVGP.

Contract: ``hotgp-tool oracle --input in.json --output out.json`` evaluates the residual GP
alone (no NN mean) with explicitly given parameters; see ``make_case`` for in.json and
``compare`` for out.json (mean N x T, cov_f / cov N x T x T, elbo or null).

GPyTorch semantics that the Rust side must reproduce (GPyTorch 1.15.2, float64):
- j1 = ``kzz_jitter`` is added to k(Z, Z) before its Cholesky, and GPyTorch adds the same j1
  to each latent's prior variance k(x, x) (``VariationalStrategy.forward``:
  ``data_data_covar.add_jitter(self.jitter_val)``), so var_q(x) = k(x,x) + j1 - a'a + a'Sa.
  in.json repeats it as ``latent_var_jitter`` (always equal to ``kzz_jitter`` here).
  Leaving it out shows up as a ~1e-6 relative error in cov_f, far above the tolerance.
- j2 = ``output_jitter`` is added to the diagonal of each point's T x T covariance of f.
- Both default to ``gpytorch.settings.variational_cholesky_jitter`` = 1e-6 for float64;
  the models here pass them explicitly (``jitter_val=`` constructor arguments), one case
  with j1 != j2 so that swapping them is caught.

Every case is also checked against a plain numpy implementation
(``hotgp_bench.gpytorch_models.numpy_reference``) as an independent check of how the GPyTorch
predictive is extracted (interleaved N*T layout, per-point blocks).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from hotgp_bench import gpytorch_models as gm

torch.set_num_threads(2)

REL_TOL = 1e-8


@dataclass(frozen=True)
class Case:
    name: str
    dim: int
    tasks: int
    latents: int
    inducing: int
    n: int
    num_data: float | None = None  # None: num_data = n
    with_y: bool = True
    kzz_jitter: float = gm.F64_DEFAULT_JITTER
    output_jitter: float = gm.F64_DEFAULT_JITTER
    seed: int = 0


CASES = [
    Case("small_q_eq_t", dim=5, tasks=4, latents=4, inducing=7, n=30, seed=1),
    Case("q_lt_t", dim=5, tasks=5, latents=3, inducing=7, n=30, seed=2),
    Case("halfcheetah_dims", dim=23, tasks=18, latents=18, inducing=20, n=50, seed=3),
    Case(
        "num_data_ne_n_distinct_jitter",
        dim=4,
        tasks=3,
        latents=5,
        inducing=9,
        n=25,
        num_data=1000.0,
        kzz_jitter=1e-5,
        output_jitter=3e-6,
        seed=4,
    ),
    Case("no_targets", dim=3, tasks=2, latents=2, inducing=6, n=12, with_y=False, seed=5),
]


def make_case(case: Case) -> tuple[dict[str, Any], dict[str, Any]]:
    """(in.json payload, GPyTorch's expected outputs) for one case."""
    rng = np.random.default_rng(case.seed)
    sizes = gm.Sizes(case.dim, case.tasks, case.latents, case.inducing)
    model, lik = gm.build(
        sizes, kzz_jitter=case.kzz_jitter, output_jitter=case.output_jitter, seed=case.seed
    )
    gm.randomize(model, lik, rng)
    x = rng.normal(size=(case.n, case.dim))
    y = rng.normal(scale=1.5, size=(case.n, case.tasks)) if case.with_y else None
    num_data = float(case.n if case.num_data is None else case.num_data)
    params = gm.read_params(model, lik)
    assert params["kzz_jitter"] == case.kzz_jitter
    assert params["output_jitter"] == case.output_jitter
    payload: dict[str, Any] = {
        "x": x.tolist(),
        "y": None if y is None else y.tolist(),
        "num_data": num_data,
        **params,
    }
    xt = torch.as_tensor(x, dtype=torch.float64)
    mean, cov_f, cov = gm.predict_blocks(model, lik, xt)
    elbo = None
    if y is not None:
        yt = torch.as_tensor(y, dtype=torch.float64)
        elbo = gm.elbo_value(model, lik, xt, yt, num_data)
    return payload, {"mean": mean, "cov_f": cov_f, "cov": cov, "elbo": elbo}


def compare(got: dict[str, Any], want: dict[str, Any], tol: float = REL_TOL) -> list[str]:
    """Mismatch messages (empty when everything agrees)."""
    errors: list[str] = []
    for key in ("mean", "cov_f", "cov"):
        if got.get(key) is None:
            errors.append(f"{key}: missing")
            continue
        g = np.asarray(got[key], dtype=np.float64)
        w = np.asarray(want[key], dtype=np.float64)
        if g.shape != w.shape:
            errors.append(f"{key}: shape {g.shape} != expected {w.shape}")
            continue
        if not np.all(np.isfinite(g)):
            errors.append(f"{key}: non-finite values")
            continue
        rel = float(np.max(np.abs(g - w)) / np.max(np.abs(w)))
        if not rel <= tol:
            errors.append(f"{key}: max rel error {rel:.3e} > {tol:.0e}")
    if want["elbo"] is None:
        if got.get("elbo") is not None:
            errors.append(f"elbo: expected null, got {got['elbo']}")
    elif got.get("elbo") is None:
        errors.append("elbo: missing")
    else:
        rel = abs(float(got["elbo"]) - want["elbo"]) / abs(want["elbo"])
        if not rel <= tol:
            errors.append(
                f"elbo: rel error {rel:.3e} > {tol:.0e} ({got['elbo']} vs {want['elbo']})"
            )
    return errors


def numpy_outputs(payload: dict[str, Any]) -> dict[str, Any]:
    y = None if payload["y"] is None else np.asarray(payload["y"])
    return gm.numpy_reference(payload, np.asarray(payload["x"]), y, payload["num_data"])


@pytest.fixture(scope="module", params=CASES, ids=[c.name for c in CASES])
def case_data(request: pytest.FixtureRequest) -> tuple[dict[str, Any], dict[str, Any]]:
    return make_case(request.param)


def test_gpytorch_extraction_matches_numpy(
    case_data: tuple[dict[str, Any], dict[str, Any]],
) -> None:
    payload, want = case_data
    errors = compare(numpy_outputs(payload), want, tol=1e-12)
    assert not errors, errors


def test_gpytorch_default_f64_jitter() -> None:
    """GPyTorch's own float64 defaults are what F64_DEFAULT_JITTER says (1e-6 for both)."""
    model, _ = gm.build(gm.Sizes(2, 2, 2, 3), kzz_jitter=None, output_jitter=None)
    assert model.base_strategy.jitter_val == gm.F64_DEFAULT_JITTER
    assert model.variational_strategy.jitter_val == gm.F64_DEFAULT_JITTER


PERTURBATIONS: list[tuple[tuple[Any, ...], Callable[[float], float]]] = [
    (("latents", 0, "lengthscale", 2), lambda v: v * (1 + 1e-6)),
    (("latents", 1, "outputscale"), lambda v: v * (1 + 1e-6)),
    (("latents", 1, "var_chol", 3, 3), lambda v: v * (1 + 1e-6)),
    (("latents", 2, "var_mean", 4), lambda v: v * (1 + 1e-6)),
    (("latents", 3, "inducing", 5, 0), lambda v: v + 1e-6),
    (("lmc", 2, 1), lambda v: v * (1 + 1e-6)),
    (("task_noise", 1), lambda v: v * (1 + 1e-6)),
    (("global_noise",), lambda v: v * (1 + 1e-6)),
    (("output_jitter",), lambda v: 0.0),
    (("latent_var_jitter",), lambda v: 0.0),
    (("num_data",), lambda v: v * (1 + 1e-5)),
    (("y", 7, 2), lambda v: v + 1e-4),
]


@pytest.mark.parametrize(
    ("path", "change"), PERTURBATIONS, ids=["/".join(map(str, p)) for p, _ in PERTURBATIONS]
)
def test_comparison_detects_perturbation(
    path: tuple[Any, ...], change: Callable[[float], float]
) -> None:
    """A small change to one input (or a dropped jitter) must make ``compare`` fail."""
    payload, want = make_case(CASES[0])
    container: Any = payload
    for key in path[:-1]:
        container = container[key]
    container[path[-1]] = change(container[path[-1]])
    assert compare(numpy_outputs(payload), want)


def test_rust_oracle_matches_gpytorch(
    case_data: tuple[dict[str, Any], dict[str, Any]],
    run_hotgp_tool: Callable[..., Any],
    tmp_path: Path,
) -> None:
    payload, want = case_data
    got = run_hotgp_tool("oracle", payload, tmp_path)
    errors = compare(got, want)
    assert not errors, errors
