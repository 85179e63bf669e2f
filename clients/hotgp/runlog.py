"""A run's records: phase timings, the CSV/TensorBoard log and plot, atomic writes, and
the commit the run's code is at (see :mod:`hotgp.train` for the metric names)."""

from __future__ import annotations

import csv
import math
import os
import pickle
import subprocess
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass
class Timings:
    """Cumulative wall seconds per phase: the main thread's, and the model thread's
    ``fit``/``rollout``/``push`` (overlapped with the learner when async)."""

    env: float = 0.0
    learner: float = 0.0
    model_wait: float = 0.0
    imagine_insert: float = 0.0
    evaluation: float = 0.0
    checkpoint: float = 0.0
    fit: float = 0.0
    rollout: float = 0.0
    push: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return {k: round(v, 4) for k, v in self.__dict__.items()}


@contextmanager
def timed(t: Timings, name: str) -> Iterator[None]:
    t0 = time.perf_counter()
    try:
        yield
    finally:
        setattr(t, name, getattr(t, name) + time.perf_counter() - t0)


class RunLog:
    """CSV, TensorBoard and the learning-curve plot of one run."""

    def __init__(self, run_dir: Path, tensorboard: bool = True, purge_step: int | None = None):
        self.run_dir = run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
        self.rows: list[dict[str, Any]] = []
        self.refit_rows: list[dict[str, Any]] = []
        self.writer: Any = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            # On resume, events logged after the checkpoint's step are dropped.
            self.writer = SummaryWriter(str(run_dir / "tb"), purge_step=purge_step)

    def restore(self, rows: list[dict[str, Any]], refit_rows: list[dict[str, Any]]) -> None:
        """Rows as of a checkpoint: rewrites the CSVs, dropping anything logged later."""
        self.rows, self.refit_rows = list(rows), list(refit_rows)
        write_csv(self.run_dir / "metrics.csv", self.rows)
        if self.refit_rows:
            write_csv(self.run_dir / "refits.csv", self.refit_rows)
        else:
            (self.run_dir / "refits.csv").unlink(missing_ok=True)

    def _scalars(self, row: Mapping[str, Any]) -> None:
        if self.writer is None:
            return
        for k, v in row.items():
            if isinstance(v, int | float) and k not in ("step", "refit") and math.isfinite(v):
                self.writer.add_scalar(k, v, row["step"])
        self.writer.flush()

    def eval_row(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        write_csv(self.run_dir / "metrics.csv", self.rows)
        self._scalars(row)

    def refit_row(self, row: dict[str, Any]) -> None:
        self.refit_rows.append(row)
        write_csv(self.run_dir / "refits.csv", self.refit_rows)
        self._scalars(row)

    def close(self, title: str) -> None:
        if self.writer is not None:
            self.writer.close()
        from hotgp.plots import plot_run

        plot_run(self.rows, self.refit_rows, self.run_dir / "learning_curve.png", title)


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    keys: list[str] = []
    for row in rows:
        keys += [k for k in row if k not in keys]
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)  # atomic: a crash never leaves a half-written CSV


def atomic_pickle(path: Path, obj: Any) -> None:
    """Write ``obj`` so that a crash at any point leaves the previous file intact."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as f:
        pickle.dump(obj, f, protocol=pickle.HIGHEST_PROTOCOL)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)  # the rename itself is durable
    finally:
        os.close(dir_fd)


# What can change a run: everything tracked but the docs, the studies' specs and committed
# results (a study commits its partial results while its runs go on) and Markdown.
_CODE_PATHS = (
    ":(top)",
    ":(top,exclude)docs",
    ":(top,exclude)studies",
    ":(top,exclude,glob)**/*.md",
)


def provenance(root: Path | None = None) -> dict[str, Any]:
    """The commit this package runs at and whether tracked code differs from it (edits to
    docs, study specs and results do not count)."""
    root = root or Path(__file__).resolve().parent

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(
                ["git", *args], check=False, cwd=root, capture_output=True, text=True, timeout=10
            )
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip() if out.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    dirty = git("status", "--porcelain", "--untracked-files=no", "--", *_CODE_PATHS)
    return {"commit": commit, "dirty": bool(dirty) if dirty is not None else None}
