"""Learning-curve plots: one run, or methods × seeds with a 95% interval over seeds."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display

import matplotlib.pyplot as plt
import numpy as np
from scipy import stats


def plot_run(rows: Sequence[Mapping[str, Any]], path: Path, title: str) -> None:
    """Evaluation return against real steps for one run."""
    fig, ax = plt.subplots(figsize=(6, 4))
    if rows:
        steps = [r["step"] for r in rows]
        ax.plot(steps, [r["eval_return"] for r in rows], marker="o", lw=1.5)
    ax.set_xlabel("real environment steps")
    ax.set_ylabel("evaluation return (deterministic)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def mean_ci(curves: np.ndarray, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Mean over seeds (rows) and the half-width of its Student-t interval."""
    mean = curves.mean(axis=0)
    n = curves.shape[0]
    if n < 2:
        return mean, np.zeros_like(mean)
    sem = curves.std(axis=0, ddof=1) / np.sqrt(n)
    return mean, sem * stats.t.ppf(0.5 + level / 2, n - 1)


def plot_compare(
    curves: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]], path: Path, title: str
) -> dict[str, dict[str, float]]:
    """One line per method: mean over seeds with a 95% band; returns final mean ± CI.

    ``curves[method]`` holds each seed's evaluation rows. Seeds are aligned on the steps
    they all share (runs of one comparison evaluate on the same schedule).
    """
    fig, ax = plt.subplots(figsize=(7, 4.5))
    summary: dict[str, dict[str, float]] = {}
    for method, runs in sorted(curves.items()):
        runs = [r for r in runs if r]
        if not runs:
            continue
        common = sorted(set.intersection(*({row["step"] for row in run} for run in runs)))
        grid = np.array(
            [[{row["step"]: row["eval_return"] for row in run}[s] for s in common] for run in runs]
        )
        mean, half = mean_ci(grid)
        ax.plot(common, mean, lw=1.8, label=f"{method} (n={len(runs)})")
        ax.fill_between(common, mean - half, mean + half, alpha=0.2)
        summary[method] = {"final_mean": float(mean[-1]), "final_ci95": float(half[-1])}
    ax.set_xlabel("real environment steps")
    ax.set_ylabel("evaluation return (mean, 95% CI over seeds)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return summary
