"""Runs that resume: a run killed with SIGKILL and resumed ends like one that ran
straight through; checkpoints are atomic; a finished run is not run again."""

from __future__ import annotations

import csv
import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hotgp import Client
from hotgp.config import resolve
from hotgp.runlog import atomic_pickle
from hotgp.train import RunOptions, model_config, train
from test_train_loop import SMALL_MODEL, TINY

SETS: dict[str, Any] = {**TINY, "total_steps": 400, "eval_interval_steps": 100}


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def _cli_args(run_dir: Path, endpoint: str, model: str, method: str) -> list[str]:
    args = [sys.executable, "-m", "hotgp", "train", "--task", "sparse-reacher"]
    args += ["--method", method, "--seed", "3", "--run-dir", str(run_dir), "--resume"]
    args += ["--model-name", model, "--endpoint", endpoint, "--no-progress"]
    for k, v in SETS.items():
        args += ["--set", f"{k}={v}"]
    if method != "sac":
        for key, val in SMALL_MODEL.items():
            items = val.items() if isinstance(val, dict) else [(None, val)]
            for sub, v in items:
                args += ["--model-set", f"{key}.{sub}={v}" if sub else f"{key}={v}"]
    return args


def _kill_after(args: list[str], run_dir: Path, step: int, timeout: float = 300) -> None:
    """Start the run and SIGKILL it once it logged an evaluation at ``step`` or later."""
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                err = proc.stderr.read().decode() if proc.stderr else ""
                pytest.fail(f"run ended before it was killed ({proc.returncode}): {err[-2000:]}")
            path = run_dir / "metrics.csv"
            try:
                if path.exists() and any(int(r["step"]) >= step for r in _rows(path)):
                    break
            except (KeyError, ValueError):
                pass  # a file being replaced: read again
            time.sleep(0.05)
        else:
            pytest.fail(f"no evaluation at step {step} within {timeout} s")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)


@pytest.mark.parametrize("method", ["hot-gp", "sac"])
def test_sigkill_then_resume_matches_a_straight_run(
    tmp_path: Path, hotgpd: Any, method: str
) -> None:
    # The straight run, in-process.
    cfg = resolve("sparse-reacher", method, seed=3, **SETS)
    straight_dir = tmp_path / "straight"
    opts = RunOptions(run_dir=straight_dir, progress=False, model_overrides=SMALL_MODEL)
    if cfg.model_kind is None:
        train(cfg, opts)
    else:
        with Client(f"straight-{method}", endpoint=hotgpd.endpoint, timeout=60.0) as client:
            train(cfg, opts, client)

    # The same run, killed twice with SIGKILL and resumed each time.
    run_dir, name = tmp_path / "killed", f"killed-{method}"
    args = _cli_args(run_dir, hotgpd.endpoint, name, method)
    _kill_after(args, run_dir, 100)
    assert (run_dir / "checkpoint" / "state.pkl").is_file()
    assert not (run_dir / "summary.json").exists()
    _kill_after(args, run_dir, 300)
    proc = subprocess.run(args, capture_output=True, text=True, timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "resuming" in proc.stderr

    a, b = _rows(straight_dir / "metrics.csv"), _rows(run_dir / "metrics.csv")
    steps = [int(r["step"]) for r in b]
    assert steps == [int(r["step"]) for r in a] == list(range(0, 401, 100))  # no dup, no gap
    assert int(b[-1]["train/updates"]) == int(a[-1]["train/updates"])
    if cfg.model_kind is not None:
        ra, rb = _rows(straight_dir / "refits.csv"), _rows(run_dir / "refits.csv")
        for key in ("model/version", "model/requested_at_step", "refit"):
            assert [r[key] for r in rb] == [r[key] for r in ra], key
        assert [int(r["model/version"]) for r in b] == [int(r["model/version"]) for r in a]
        with Client(name, endpoint=hotgpd.endpoint, timeout=30.0) as client:
            status = client.status()
        # The server holds exactly the real steps taken, each once.
        assert status.num_transitions == cfg.initial_exploration_steps + cfg.total_steps
        assert status.version == int(rb[-1]["model/version"])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["real_steps"] == cfg.total_steps
    assert not (run_dir / "checkpoint").exists()

    # Provenance: the commit and server build of the start and of each resume.
    doc = json.loads((run_dir / "config.json").read_text())
    resumes = doc["resumes"]
    assert len(resumes) == 2 and 100 <= resumes[0]["step"] < resumes[1]["step"] < 400
    assert all(r["commit"] == doc["provenance"]["commit"] for r in resumes)
    if cfg.model_kind is not None:
        version = subprocess.run(
            [str(hotgpd.binary), "--version"], capture_output=True, text=True, check=True
        ).stdout.strip()
        build = doc["provenance"]["server_build"]
        assert version == f"hotgpd {build}" and len(build.split(" ")[1]) >= 40
        assert [r["server_build"] for r in resumes] == [build, build]

    # Finished: --resume does nothing and says so.
    mtime = (run_dir / "summary.json").stat().st_mtime_ns
    again = subprocess.run(args, capture_output=True, text=True, timeout=120, check=False)
    assert again.returncode == 0 and "finished already" in again.stdout
    assert (run_dir / "summary.json").stat().st_mtime_ns == mtime


def test_a_crash_while_writing_a_checkpoint_keeps_the_previous_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "state.pkl"
    atomic_pickle(path, {"step": 1})

    def torn_dump(obj: Any, f: Any, protocol: int | None = None) -> None:
        f.write(b"\x80\x05partial")
        raise OSError("disk went away")

    monkeypatch.setattr(pickle, "dump", torn_dump)
    with pytest.raises(OSError, match="disk went away"):
        atomic_pickle(path, {"step": 2})
    monkeypatch.undo()
    with path.open("rb") as f:
        assert pickle.load(f) == {"step": 1}


def test_resume_refuses_a_checkpoint_of_another_config(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    base = [sys.executable, "-m", "hotgp", "train", "--task", "sparse-reacher", "--method"]
    base += ["sac", "--run-dir", str(run_dir), "--no-progress", "--resume"]
    sets: list[str] = []
    for k, v in {**SETS, "total_steps": 300}.items():
        sets += ["--set", f"{k}={v}"]
    _kill_after([*base, *sets], run_dir, 100)
    proc = subprocess.run(
        [*base, *sets, "--set", "sac_lr=0.001"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        env={**os.environ},
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "another config" in proc.stderr and "sac_lr" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_fresh_run_refuses_a_model_that_already_holds_data(tmp_path: Path, hotgpd: Any) -> None:
    # A study that re-runs a deleted run dir must not train on top of the old transitions.
    from hotgp.train import CheckpointError

    cfg = resolve("sparse-reacher", "mean", seed=0, **{**SETS, "total_steps": 100})
    rng = np.random.default_rng(0)
    with Client("used", endpoint=hotgpd.endpoint, timeout=60.0) as client:
        client.create(10, 2, model_config(cfg, SMALL_MODEL))
        s = rng.normal(size=(5, 10))
        client.push_transitions(s, rng.uniform(-1, 1, (5, 2)), s, np.zeros(5))
        opts = RunOptions(run_dir=tmp_path / "run", progress=False, model_overrides=SMALL_MODEL)
        with pytest.raises(CheckpointError, match="already holds 5 transitions"):
            train(cfg, opts, client)
