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


def plot_run(
    rows: Sequence[Mapping[str, Any]],
    refit_rows: Sequence[Mapping[str, Any]],
    path: Path,
    title: str,
) -> None:
    """One run: evaluation return against real steps and, for model-based runs, the reward
    per step the learner was shown (imagined) against what the policy got (real).

    The return carries ± one standard error over the evaluation episodes; the dashed line
    is the untrained policy's return (step 0), the level a run has to beat.
    """
    model_based = bool(refit_rows)  # model-free runs have no refits
    fig, grid = plt.subplots(
        2 if model_based else 1,
        1,
        figsize=(6.5, 6.5 if model_based else 4),
        sharex=True,
        squeeze=False,
    )
    axes = grid[:, 0]
    ax = axes[0]
    if rows:
        steps = [int(r["step"]) for r in rows]
        ret = np.array([float(r["eval/return"]) for r in rows])
        se = np.array([float(r.get("eval/return_se", 0.0)) for r in rows])
        ax.errorbar(steps, ret, yerr=se, marker="o", lw=1.5, capsize=3, label="evaluation")
        ax.axhline(ret[0], color="grey", ls="--", lw=1, label="untrained policy (step 0)")
        ax.legend(fontsize=8)
    ax.set_ylabel("return (deterministic, ± s.e.)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if model_based:
        ax2 = axes[1]
        # Each refit's data ends at the step it was requested at; its rollouts start there.
        at = [int(r.get("model/requested_at_step", r["step"])) for r in refit_rows]
        ax2.plot(
            at,
            [float(r["model/imagined_reward_mean"]) for r in refit_rows],
            marker=".",
            label="imagined (each refit's optimistic rollouts)",
        )
        # A refit's real reward is over the steps since the previous one: plot it at their
        # middle (the first refit's are the initial exploration, shown at step 0).
        mids = [(prev + s) / 2 for prev, s in zip([0, *at[:-1]], at, strict=True)]
        real = [float(r["model/real_reward_mean"]) for r in refit_rows]
        ax2.plot(mids, real, marker=".", label="real (the policy's latest steps)")
        # The rollouts start from states drawn from all real data, so the like-for-like
        # real figure is the reward recorded there.
        if all("model/start_reward_mean" in r for r in refit_rows):
            ax2.plot(
                at,
                [float(r["model/start_reward_mean"]) for r in refit_rows],
                marker=".",
                label="real, at the rollouts' start states (all real data)",
            )
        ax2.set_ylabel("reward per step")
        ax2.grid(alpha=0.3)
        ax2.legend(fontsize=8)
    axes[-1].set_xlabel("real environment steps")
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
) -> dict[str, dict[str, Any]]:
    """One line per method: mean over seeds with a 95% band; returns the final figures.

    ``curves[method]`` holds each seed's evaluation rows (``step``, ``eval/return``). Each
    method's curve runs to the last step any of its seeds reached: where fewer seeds have a
    point the line is dashed, and the summary says how many seeds each figure holds.
    """
    fig, ax = plt.subplots(figsize=(7, 4.5))
    summary: dict[str, dict[str, Any]] = {}
    for method, runs in sorted(curves.items()):
        runs = [r for r in runs if r]
        if not runs:
            continue
        by_seed = [{int(row["step"]): float(row["eval/return"]) for row in run} for run in runs]
        steps = sorted(set().union(*by_seed))
        mean, half, n = [], [], []
        for s in steps:
            vals = np.array([[r[s]] for r in by_seed if s in r])
            m, h = mean_ci(vals)
            mean.append(float(m[0]))
            half.append(float(h[0]))
            n.append(len(vals))
        mean_a, half_a, n_a = np.array(mean), np.array(half), np.array(n)
        full = n_a == len(runs)
        (line,) = ax.plot(
            np.array(steps)[full], mean_a[full], lw=1.8, label=f"{method} (n={len(runs)})"
        )
        ax.fill_between(steps, mean_a - half_a, mean_a + half_a, alpha=0.2, color=line.get_color())
        if not full.all():  # the steps only some seeds reached
            first = int(np.argmin(full)) - 1 if full.any() else 0
            ax.plot(steps[max(first, 0) :], mean[max(first, 0) :], ls="--", color=line.get_color())
        summary[method] = {
            "final_step": steps[-1],
            "final_mean": mean[-1],
            "final_ci95": half[-1],
            "final_seeds": n[-1],
            "seeds": len(runs),
        }
    ax.set_xlabel("real environment steps")
    ax.set_ylabel("evaluation return (mean, 95% CI over seeds)")
    ax.set_title(title + " (dashed: not every seed got there)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return summary
