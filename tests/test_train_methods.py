"""Every method and both learners in the training loop, on a tiny budget against a real
hotgpd; the configuration the server resolves for MBPO."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import pytest
from hotgp import Client
from hotgp.config import resolve
from hotgp.train import RunOptions, model_config, train
from test_train_loop import SMALL_MODEL, TINY

# A small ensemble for the MBPO-family methods (ModelConfig field names).
SMALL_ENSEMBLE: dict[str, Any] = {
    "ensemble": {
        "members": 3,
        "elites": 2,
        "mlp": {"hidden": 32, "layers": 2, "max_epochs": 30},
    }
}


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def _run(tmp_path: Path, hotgpd: Any, method: str, name: str, **extra: Any) -> Any:
    cfg = resolve("sparse-reacher", method, seed=2, **{**TINY, "total_steps": 100, **extra})
    model = SMALL_ENSEMBLE if cfg.model_kind == "ensemble" else SMALL_MODEL
    opts = RunOptions(
        run_dir=tmp_path / name, progress=False, tensorboard=False, model_overrides=model
    )
    with Client(name, endpoint=hotgpd.endpoint, timeout=60.0) as client:
        result = train(cfg, opts, client)
        status = client.status()
    return cfg, result, status


@pytest.mark.parametrize(
    ("method", "extra"),
    [
        ("mbpo", {}),
        ("optimistic-mbpo", {}),
        ("sample", {}),
        ("mean", {}),
        ("hot-gp-sample-state", {}),
        ("hucrl", {}),
        ("hucrl", {"hucrl_mode": "eta"}),
        ("hot-gp", {"horizon": 3}),
    ],
    ids=[
        "mbpo",
        "optimistic-mbpo",
        "sample",
        "mean",
        "hot-gp-sample-state",
        "hucrl-search",
        "hucrl-eta",
        "hot-gp-K3",
    ],
)
def test_every_method_trains_on_imagined_data(
    tmp_path: Path, hotgpd: Any, method: str, extra: dict[str, Any]
) -> None:
    name = f"m-{method}-{'-'.join(f'{k}{v}' for k, v in extra.items()) or 'plain'}"
    cfg, result, status = _run(tmp_path, hotgpd, method, name, **extra)
    refits = _rows(result.run_dir / "refits.csv")
    # One refit (after exploration); the one at the final step is skipped.
    assert [int(r["model/requested_at_step"]) for r in refits] == [0]
    assert status.version == result.model_version == 1
    assert status.config["kind"] == cfg.model_kind
    # Sparse Reacher never terminates: every rollout runs all K steps.
    assert int(refits[0]["model/imagined"]) == cfg.rollouts_per_refit * cfg.horizon
    assert result.sac_rows_imagined > 0 and result.sac_rows_real == 0
    evals = _rows(result.run_dir / "metrics.csv")
    assert [int(r["step"]) for r in evals] == [0, 100]


def test_mbpo_ensemble_trains_with_the_plain_gaussian_nll(hotgpd: Any) -> None:
    # The configuration the server resolves for an mbpo run: the nested ensemble MLP
    # config must not inherit the GP mean's β-NLL default.
    for method in ("mbpo", "optimistic-mbpo"):
        cfg = resolve("sparse-reacher", method)
        with Client(f"nll-{method}", endpoint=hotgpd.endpoint, timeout=30.0) as client:
            status = client.create(10, 2, model_config(cfg))
        mlp = status.config["ensemble"]["mlp"]
        assert mlp["nll_beta"] == 0.0, mlp
        assert mlp["weight_decay"] == cfg.model_weight_decay and mlp["lr"] == cfg.model_lr


@pytest.mark.parametrize("learner", ["sb3", "sbx"])
def test_both_learners_in_the_loop(tmp_path: Path, hotgpd: Any, learner: str) -> None:
    _cfg, result, status = _run(tmp_path, hotgpd, "hot-gp", f"learner-{learner}", learner=learner)
    assert result.sac_rows_imagined > 0 and status.version == 1
    cfg = resolve("sparse-reacher", "sac", seed=0, **{**TINY, "total_steps": 100}, learner=learner)
    free = train(cfg, RunOptions(run_dir=tmp_path / f"sac-{learner}", progress=False))
    evals = _rows(free.run_dir / "metrics.csv")
    assert int(evals[-1]["train/updates"]) == (cfg.total_steps) * cfg.sac_updates_per_step
    assert free.sac_rows_real == int(evals[-1]["train/updates"]) * cfg.sac_batch_size
