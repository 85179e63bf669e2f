"""The training loop on a tiny budget against a real hotgpd, and the CLI's errors."""

from __future__ import annotations

import csv
import itertools
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hotgp import Client
from hotgp.config import resolve
from hotgp.train import RunOptions, train

# A model that fits in a second or two (ModelConfig field names).
SMALL_MODEL: dict[str, Any] = {
    "mlp": {"hidden": 32, "layers": 2, "max_epochs": 30},
    "gp": {"num_inducing": 16, "max_epochs": 30, "min_epochs": 5, "noise_rank": 1},
    "gp_subsample": 200,
}

TINY: dict[str, Any] = {
    "initial_exploration_steps": 150,
    "total_steps": 200,
    "refit_every": 100,
    "rollouts_per_refit": 1000,
    "rollout_batch_size": 500,
    "sac_updates_per_step": 2,
    "sac_batch_size": 64,
    "sac_hidden_size": 32,
    "eval_interval_steps": 100,
    "eval_episodes": 1,
    "epoch_length": 50,
}


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def _run(tmp_path: Path, hotgpd: Any, method: str, name: str, **extra: Any) -> Any:
    cfg = resolve("sparse-reacher", method, seed=1, **{**TINY, **extra})
    opts = RunOptions(run_dir=tmp_path / name, progress=False, model_overrides=SMALL_MODEL)
    with Client(name, endpoint=hotgpd.endpoint, timeout=60.0) as client:
        result = train(cfg, opts, client)
        status = client.status()
    return cfg, result, status


@pytest.fixture
def private_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A temp dir of its own, to see what a run leaves behind in the system's temp dir
    (torch keeps one shared cache there; SB3's ``configure`` used to add a folder per run)."""
    tmp = tmp_path / "systmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    return tmp


def test_hot_gp_loop_tiny_budget(tmp_path: Path, hotgpd: Any, private_tmp: Path) -> None:
    cfg, result, status = _run(tmp_path, hotgpd, "hot-gp", "loop-hotgp")
    assert not list(private_tmp.glob("SB3-*")), "SB3 made a log folder per run"
    run = result.run_dir
    for name in ("config.json", "metrics.csv", "refits.csv", "learning_curve.png", "summary.json"):
        assert (run / name).stat().st_size > 0, name
    assert any((run / "tb").iterdir()), "no TensorBoard events"
    assert json.loads((run / "config.json").read_text())["train"]["method"] == "hot-gp"
    assert (run / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # One fit after the initial exploration, then one per refit_every real steps, but none
    # at the final step (no update would use its rollouts).
    refits = _rows(run / "refits.csv")
    versions = [int(r["model/version"]) for r in refits]
    assert len(refits) == cfg.total_steps // cfg.refit_every
    assert versions == sorted(versions) and len(set(versions)) == len(versions)
    assert result.model_version == versions[-1] == status.version >= 2
    # Every real transition reached the server.
    assert status.num_transitions == cfg.initial_exploration_steps + cfg.total_steps
    # q_lo follows the schedule, refit by refit.
    q = [float(r["model/q_lo"]) for r in refits]
    assert q[0] == pytest.approx(cfg.q_lo_start)
    assert all(b > a for a, b in itertools.pairwise(q))
    # Each refit's data ends where it was requested; its real reward is the mean over the
    # steps since the previous request (0/1 rewards: a whole number of successes).
    at = [int(r["model/requested_at_step"]) for r in refits]
    assert at == [k * cfg.refit_every for k in range(len(refits))]
    windows = [cfg.initial_exploration_steps] + [cfg.refit_every] * (len(refits) - 1)
    for r, n in zip(refits, windows, strict=True):
        hits = float(r["model/real_reward_mean"]) * n
        assert 0 <= hits <= n and hits == pytest.approx(round(hits), abs=1e-6), (r, n)
    # The rollouts start from states drawn uniformly from all real data up to the request:
    # their recorded reward is a mean of rollouts_per_refit draws from that buffer.
    seen, total = 0.0, 0
    for r, n in zip(refits, windows, strict=True):
        seen, total = seen + float(r["model/real_reward_mean"]) * n, total + n
        p, got = seen / total, float(r["model/start_reward_mean"])
        k = cfg.rollouts_per_refit
        assert got * k == pytest.approx(round(got * k), abs=1e-6), r
        assert abs(got - p) <= 5 * np.sqrt(p * (1 - p) / k) + 1e-12, (r, p)

    evals = _rows(run / "metrics.csv")
    assert [int(r["step"]) for r in evals] == [0, 100, 200]
    assert all(np.isfinite(float(r["eval/return"])) for r in evals)
    assert all(float(r["eval/return_se"]) == 0.0 for r in evals)  # one episode: no spread
    assert int(evals[-1]["train/updates"]) > 0
    # Real-data ratio 0: SAC's updates sampled imagined rows only.
    assert result.sac_rows_real == 0
    assert result.sac_rows_imagined == int(evals[-1]["train/updates"]) * cfg.sac_batch_size
    # The run is finished: its summary says so, with the commit; no checkpoint is left.
    summary = json.loads((run / "summary.json").read_text())
    assert summary["real_steps"] == cfg.total_steps and "commit" in summary
    assert set(summary["timings_per_step"]) >= {"env", "learner", "fit", "rollout"}
    assert not (run / "checkpoint").exists()


def test_real_data_ratio_mixes_batches(tmp_path: Path, hotgpd: Any) -> None:
    _cfg, result, _ = _run(
        tmp_path, hotgpd, "mean", "loop-mixed", real_data_ratio=0.25, total_steps=100
    )
    total = result.sac_rows_real + result.sac_rows_imagined
    assert total > 0
    assert result.sac_rows_real == pytest.approx(0.25 * total, rel=0.02)


def test_model_free_sac_needs_no_server(tmp_path: Path) -> None:
    cfg = resolve("sparse-reacher", "sac", seed=0, **{**TINY, "total_steps": 100})
    result = train(cfg, RunOptions(run_dir=tmp_path / "sac", progress=False))
    assert result.sac_rows_imagined == 0 and result.sac_rows_real > 0
    assert result.model_version == 0
    assert (tmp_path / "sac" / "learning_curve.png").exists()


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hotgp", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


@pytest.mark.parametrize(
    ("flag", "value", "needle"),
    [("--task", "no-such-task", "unknown task"), ("--method", "no-such-method", "unknown method")],
)
def test_cli_rejects_unknown_task_or_method(flag: str, value: str, needle: str) -> None:
    args = {"--task": "sparse-reacher", "--method": "hot-gp", flag: value}
    proc = _cli("train", *[x for kv in args.items() for x in kv], "--steps", "10")
    assert proc.returncode == 2, proc.stderr
    assert needle in proc.stderr and value in proc.stderr
    assert "sparse-reacher" in proc.stderr or "hot-gp" in proc.stderr  # lists valid names
    assert "Traceback" not in proc.stderr


def test_cli_rejects_unknown_config_key() -> None:
    proc = _cli("train", "--task", "reacher", "--method", "sac", "--set", "no_such_key=1")
    assert proc.returncode == 2
    assert "unknown config key" in proc.stderr and "Traceback" not in proc.stderr


def test_set_types_values_by_their_config_field() -> None:
    from hotgp.cli import CliError, parse_sets

    got = parse_sets(["learner=sbx", "initial_exploration=random", "total_steps=1_000"])
    assert got == {"learner": "sbx", "initial_exploration": "random", "total_steps": 1000}
    assert parse_sets(["gp_lr=none", "q_lo_end=0.5"]) == {"gp_lr": None, "q_lo_end": 0.5}
    with pytest.raises(CliError, match=r"choose one of \['sb3', 'sbx'\]"):
        parse_sets(["learner=jax"])


def test_model_set_builds_nested_json_overrides() -> None:
    from hotgp.cli import parse_model_sets

    got = parse_model_sets(
        ["mlp.nll_beta=0", "mlp.hidden=64", "residual_scaling=none", "gp.lr=null", "a.b.c=true"]
    )
    assert got == {
        "mlp": {"nll_beta": 0, "hidden": 64},
        "residual_scaling": "none",
        "gp": {"lr": None},
        "a": {"b": {"c": True}},
    }


@pytest.mark.parametrize(
    ("items", "needle"),
    [
        (["mlp.hidden"], "expects key.sub=value"),
        (["mlp..hidden=3"], "expects key.sub=value"),
        (["mlp=3", "mlp.hidden=4"], "already set to a value"),
        (["mlp.hidden=4", "mlp=3"], "already set as a section"),
    ],
)
def test_model_set_rejects_malformed_items(items: list[str], needle: str) -> None:
    from hotgp.cli import CliError, parse_model_sets

    with pytest.raises(CliError, match=needle):
        parse_model_sets(items)


def test_cli_model_set_reaches_the_server_and_its_refusal_is_printed(
    tmp_path: Path, hotgpd: Any
) -> None:
    # A valid key with an invalid value: only the server can refuse it, so the refusal
    # shows that the override travelled; the CLI prints it without a traceback.
    args = ["train", "--task", "sparse-reacher", "--method", "mean", "--endpoint", hotgpd.endpoint]
    for k, v in {**TINY, "total_steps": 10, "initial_exploration_steps": 20}.items():
        args += ["--set", f"{k}={v}"]
    args += ["--run-dir", str(tmp_path / "run"), "--no-progress"]
    proc = _cli(*args, "--model-set", "gp.num_inducing=0")
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "INVALID_ARGUMENT" in proc.stderr and "num_inducing" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_ppo_baseline_stops_at_its_budget(tmp_path: Path, private_tmp: Path) -> None:
    cfg = resolve(
        "reacher", "ppo", seed=0, total_steps=200, eval_interval_steps=100, eval_episodes=2
    )
    result = train(cfg, RunOptions(run_dir=tmp_path / "ppo", progress=False))
    assert not list(private_tmp.glob("SB3-*")), "SB3 made a log folder per run"
    steps = [int(r["step"]) for r in _rows(tmp_path / "ppo" / "metrics.csv")]
    assert steps == [0, 100, 200]
    assert result.model_version == 0 and np.isfinite(result.final_return)


def test_hucrl_with_learned_eta(tmp_path: Path, hotgpd: Any) -> None:
    cfg, result, status = _run(
        tmp_path, hotgpd, "hucrl", "loop-hucrl-eta", hucrl_mode="eta", total_steps=100
    )
    assert cfg.rule == "hucrl"
    assert result.model_version == status.version == 1  # no refit at the final step
    # The model saw the real action dims only; SAC trained on imagined rows.
    assert status.action_dim == 2
    assert result.sac_rows_imagined > 0 and result.sac_rows_real == 0


def test_compare_methods_by_seeds(tmp_path: Path, hotgpd: Any) -> None:
    sets = {**TINY, "total_steps": 100, "initial_exploration_steps": 100}
    args = ["compare", "--task", "sparse-reacher", "--methods", "mean", "sac"]
    args += ["--seeds", "0", "1", "--jobs", "2", "--endpoint", hotgpd.endpoint]
    args += ["--run-dir", str(tmp_path / "cmp")]
    for k, v in sets.items():
        args += ["--set", f"{k}={v}"]
    proc = _cli(*args, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    base = tmp_path / "cmp"
    doc = json.loads((base / "summary.json").read_text())
    summary = doc["methods"]
    assert set(summary) == {"mean", "sac"} and doc["unfinished"] == []
    assert all(np.isfinite(s["final_mean"]) and s["final_ci95"] >= 0 for s in summary.values())
    assert (base / "learning_curves.png").read_bytes()[:4] == b"\x89PNG"
    for method in ("mean", "sac"):
        for seed in (0, 1):
            assert (base / method / f"seed{seed}" / "metrics.csv").exists()
    assert "return at step 100" in proc.stdout and "2 of 2 seeds" in proc.stdout


def test_demo_runs_the_main_job_with_its_own_server(tmp_path: Path) -> None:
    # The README's main job end to end (it starts and stops its own hotgpd), on a tiny
    # budget: the user's --set items come after the demo's own and win.
    from hotgp.cli import DEMO

    run = tmp_path / "demo"
    args = ["demo", "--run-dir", str(run), "--no-progress"]
    for k, v in {**TINY, "eval_episodes": 2}.items():
        args += ["--set", f"{k}={v}"]
    for k, v in {"mlp.hidden": 32, "mlp.layers": 2, "gp.num_inducing": 16}.items():
        args += ["--model-set", f"{k}={v}"]
    proc = _cli(*args, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    cfg = json.loads((run / "config.json").read_text())["train"]
    assert (cfg["task"], cfg["method"]) == (DEMO["task"], DEMO["method"])
    assert cfg["eval_episodes"] == 2 and cfg["rollouts_per_refit"] == TINY["rollouts_per_refit"]
    rows = _rows(run / "metrics.csv")
    assert [int(r["step"]) for r in rows] == [0, 100, 200]
    assert (run / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"
    # The summary line reads the final return against the untrained policy's, each with its
    # 95% interval over the evaluation episodes.
    first, first_se = float(rows[0]["eval/return"]), float(rows[0]["eval/return_se"])
    last, last_se = float(rows[-1]["eval/return"]), float(rows[-1]["eval/return_se"])
    assert f"return {first:.3f} ± {1.96 * first_se:.3f} at step 0" in proc.stdout, proc.stdout
    assert f"final {last:.3f} ± {1.96 * last_se:.3f}" in proc.stdout, proc.stdout
    assert (run / "hotgpd-data" / "hotgpd.sqlite3").stat().st_size > 0


def test_a_long_runs_data_is_pushed_in_parts_under_the_servers_batch_limit(
    hotgpd_factory: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Rebuilding a lost server model pushes the whole run at once; hotgpd refuses a
    batch over ``max_batch`` (default 100 000 rows, a 100k-step run has more), so the loop
    pushes in parts of ``PUSH_ROWS``."""
    from hotgp import HotGpError
    from hotgp import train as train_mod
    from service_helpers import synthetic

    server = hotgpd_factory(max_batch=100)
    batch = synthetic(250)
    with server.client("parts") as client:
        with pytest.raises(HotGpError) as info:
            client.push_transitions(*batch)
        assert info.value.code == "BATCH_TOO_LARGE"
        monkeypatch.setattr(train_mod, "PUSH_ROWS", 100)
        train_mod.push_in_parts(client, batch)
        assert client.status().num_transitions == 250
        train_mod.push_in_parts(client, tuple(x[:0] for x in batch))  # nothing to push
        assert client.status().num_transitions == 250


def test_set_seed_wins_and_set_task_is_refused() -> None:
    # `hotgp demo --set seed=1` once died in a TypeError (seed given twice to resolve).
    from hotgp.cli import CliError, _config

    assert _config("sparse-reacher", "hot-gp", None, 0, {"seed": 3}).seed == 3
    assert _config("sparse-reacher", "hot-gp", None, 5, {}).seed == 5
    with pytest.raises(CliError, match="--task"):
        _config("sparse-reacher", "hot-gp", None, 0, {"task": "reacher"})


def test_provenance_is_dirty_for_code_edits_only(tmp_path: Path) -> None:
    from hotgp.runlog import provenance

    def git(*args: str) -> None:
        subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True)

    files = ["clients/hotgp/train.py", "docs/results.md", "studies/results/a/m.csv", "README.md"]
    for name in files:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("0\n")
    git("init", "-q")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "x")
    pkg = tmp_path / "clients" / "hotgp"
    assert provenance(pkg)["dirty"] is False
    for name in files[1:]:  # what a study commits while it runs, and the docs
        (tmp_path / name).write_text("1\n")
    first = provenance(pkg)
    assert first["dirty"] is False and len(first["commit"]) == 40
    (tmp_path / files[0]).write_text("1\n")
    assert provenance(pkg)["dirty"] is True
