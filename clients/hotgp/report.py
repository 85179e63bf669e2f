"""A study's report: learning curves, returns at fixed budgets (IQM, rliable), runtimes.

:func:`write_report` merges the runs it finds in the study directory and in the committed
results folder (whichever copy of a run is further along), so it works at any time, also
mid-study and on a machine that only has the committed files. It writes into
``docs/results/<name>/``:

* ``curves-<task>.png``: per method (and variant) the mean evaluation return and success
  over seeds with a 95% percentile-bootstrap interval, against real steps after the initial
  exploration. A curve goes on as far as any of its seeds has data; where fewer seeds than
  the method has hold a point, the line is dashed and labelled with its ``n``, and the
  legend says how many seeds the method has and names those not finished.
* ``model-reward-<task>.png``: per model-based method, the mean reward of each refit's
  imagined transitions (with its bootstrap band over seeds) beside the mean reward of the
  real steps since the refit before: what the learner is shown, optimism included.
* ``returns.md``/``.csv``: return and success at fixed budgets (the spec's ``budgets``,
  else the largest step every finished run of the task has, and each run's final
  evaluation). Per method: the seeds counted, their mean, and the interquartile mean with
  its 95% stratified-bootstrap interval from ``rliable``. A run enters a budget once it has
  reached it, with its last evaluation at or before it; the others are named.
* ``comparisons.md``/``.csv``: the spec's first method against each other one at every
  budget: the probability of improvement P(X > Y) of their returns with its 95%
  stratified-bootstrap interval (rliable), a rank-test p-value (scipy), and whether
  the two are separated (the interval excludes 1/2 and p < 0.05).
* ``imagined.md``/``.csv``: per model-based method, how far the reward of its imagined
  transitions sits above that of the real transitions they start from (mean over refits,
  per seed). The policy's action and the model's optimism both move it, so an optimistic
  method is read against its greedy twin.
* ``runtime.md``/``.csv``: seconds per real step of every method, split by phase, from the
  finished runs' ``summary.json`` (``timings_per_step``).
* ``runs.md``/``.csv``: every run's state, last step, source and the commit it ran at.
* ``report.md``: all of the above with the figures, as printed.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from hotgp.study import Places, Study

RETURN_COLUMNS = ("eval/return", "eval_return")
"""metrics.csv's return column, newest name first (older runs wrote the second)."""
SUCCESS_COLUMNS = ("eval/success", "eval_success")
PHASES = ("env", "fit", "rollout", "learner", "model_wait", "evaluation", "push")
"""``timings_per_step`` keys, in the runtime table's column order."""
IQM_REPS = 2_000
"""rliable bootstrap replications per table cell. Five seeds have only 126 distinct
resamples, so 2000 draws pin the interval's percentiles; rliable's default (50 000)
costs ~20 s per cell here, nearly all of it in ``scipy.stats.trim_mean``'s call overhead."""
CURVE_REPS = 2_000
"""Bootstrap replications per curve point."""
REPORT_SEED = 0
"""Every bootstrap is seeded, so a report regenerated from the same files is the same."""


@dataclass
class RunData:
    """What the report knows about one run: its evaluations and, once finished, summary."""

    task: str
    label: str
    seed: int
    state: str
    """"finished", "partial" (unfinished, maybe running), "failed" or "not started"."""
    source: Path | None = None
    steps: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    returns: np.ndarray = field(default_factory=lambda: np.zeros(0))
    successes: np.ndarray = field(default_factory=lambda: np.zeros(0))
    summary: dict[str, Any] | None = None
    config: dict[str, Any] | None = None
    refit_steps: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """Steps of the model refits (``refits.csv``; none for a model-free run)."""
    imagined_reward: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Mean reward of each refit's imagined transitions."""
    real_reward: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Mean reward of the real steps pushed with each refit (those since the last one)."""
    start_reward: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Mean real reward of the transitions each refit's imagined rollouts started from
    (NaN where ``refits.csv`` does not record it)."""

    @property
    def last_step(self) -> int | None:
        """The step of its last evaluation, None before the first."""
        return int(self.steps[-1]) if len(self.steps) else None

    def at(self, budget: int) -> tuple[float, float] | None:
        """(return, success) of its last evaluation at or before ``budget``, once the run
        has got that far; else None."""
        if self.last_step is None or self.last_step < budget:
            return None
        i = int(np.searchsorted(self.steps, budget, side="right")) - 1
        return (float(self.returns[i]), float(self.successes[i])) if i >= 0 else None

    def final(self) -> tuple[float, float] | None:
        """(return, success) of a finished run's last evaluation."""
        if self.state != "finished" or not len(self.steps):
            return None
        return float(self.returns[-1]), float(self.successes[-1])

    def describe(self) -> str:
        """``s3 (partial, at 4000)``: a seed the table or figure leaves out, and why."""
        where = f", at {self.last_step}" if self.last_step is not None else ""
        return f"s{self.seed} ({self.state}{where})"

    @property
    def exploration_steps(self) -> int | None:
        """The run's initial exploration steps (from its config), if known."""
        train = (self.config or {}).get("train", {})
        value = train.get("initial_exploration_steps")
        return int(value) if value is not None else None

    @property
    def commit(self) -> str:
        """The commit it ran at (``+dirty`` for uncommitted changes), or ``?``; a run
        resumed at other commits lists each in order (``a→b``)."""
        config = self.config or {}
        prov = config.get("provenance", {})
        first = prov.get("commit") or (self.summary or {}).get("commit")
        parts = [_short_commit(first, prov.get("dirty"))]
        for entry in config.get("resumes", []):
            part = _short_commit(entry.get("commit"), entry.get("dirty"))
            if part != parts[-1]:
                parts.append(part)
        return "→".join(parts)

    @property
    def server_build(self) -> str:
        """The hotgpd build(s) it ran against (``?`` where unrecorded, ``none`` for a
        model-free run, which talks to no server)."""
        config = self.config or {}
        train = config.get("train", {})
        if "model_kind" in train and train["model_kind"] is None:
            return "none"
        builds = [config.get("provenance", {}).get("server_build")]
        builds += [entry.get("server_build") for entry in config.get("resumes", [])]
        out: list[str] = []
        for build in builds:
            text = (
                str(build).split(" ")[-1][:10] + ("-dirty" if str(build).endswith("-dirty") else "")
                if build
                else "?"
            )
            if not out or out[-1] != text:
                out.append(text)
        return "→".join(out)


def _short_commit(commit: Any, dirty: Any) -> str:
    return str(commit)[:10] + ("+dirty" if dirty else "") if commit else "?"


# ---- reading runs ----------------------------------------------------------------------


def _json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _column(header: Sequence[str], names: Sequence[str]) -> str | None:
    return next((n for n in names if n in header), None)


def read_metrics(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps, returns, successes) from a metrics.csv; rows that do not parse (a file
    caught mid-write) are dropped, a missing success column reads as NaN."""
    try:
        text = path.read_text()
    except OSError:
        text = ""
    reader = csv.DictReader(io.StringIO(text))
    header = reader.fieldnames or []
    ret_col, succ_col = _column(header, RETURN_COLUMNS), _column(header, SUCCESS_COLUMNS)
    rows: dict[int, tuple[float, float]] = {}
    if ret_col is not None and "step" in header:
        for row in reader:
            try:
                step = int(float(row["step"]))
                ret = float(row[ret_col])
                succ = float(row[succ_col]) if succ_col and row.get(succ_col) else math.nan
            except (TypeError, ValueError):
                continue
            rows[step] = (ret, succ)
    steps = np.array(sorted(rows), dtype=np.int64)
    returns = np.array([rows[s][0] for s in steps], dtype=float)
    successes = np.array([rows[s][1] for s in steps], dtype=float)
    return steps, returns, successes


def read_refits(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(requested steps, imagined, real and start-state reward means) per refit; rows
    that do not parse are dropped (a missing start-state column gives NaN), a missing
    file gives empty arrays."""
    try:
        text = path.read_text()
    except OSError:
        text = ""
    rows: dict[int, tuple[float, float, float]] = {}
    for row in csv.DictReader(io.StringIO(text)):
        try:
            # The step the refit was asked for (every refit_every steps, the same for every
            # seed), not the one its model arrived at (which depends on the fit's speed).
            step = int(float(row.get("model/requested_at_step") or row["step"]))
            rows[step] = (
                float(row["model/imagined_reward_mean"]),
                float(row["model/real_reward_mean"]),
                float(row.get("model/start_reward_mean") or "nan"),
            )
        except (KeyError, TypeError, ValueError):
            continue
    steps = np.array(sorted(rows), dtype=np.int64)
    return (
        steps,
        np.array([rows[s][0] for s in steps], dtype=float),
        np.array([rows[s][1] for s in steps], dtype=float),
        np.array([rows[s][2] for s in steps], dtype=float),
    )


def read_run(path: Path, task: str, label: str, seed: int) -> RunData:
    """One run directory (a live one or its committed copy)."""
    summary = _json(path / "summary.json")
    status = _json(path / "study-status.json") or {}
    if summary is not None:
        state = "finished"
    elif status.get("state") == "failed":
        state = "failed"
    else:
        state = "partial"
    steps, returns, successes = read_metrics(path / "metrics.csv")
    refit_steps, imagined, real, start = read_refits(path / "refits.csv")
    return RunData(
        task=task,
        label=label,
        seed=seed,
        state=state,
        source=path,
        steps=steps,
        returns=returns,
        successes=successes,
        summary=summary,
        config=_json(path / "config.json"),
        refit_steps=refit_steps,
        imagined_reward=imagined,
        real_reward=real,
        start_reward=start,
    )


def _further(a: RunData, b: RunData) -> RunData:
    """The copy of a run that is further along (finished, then more evaluations)."""
    key_a = (a.state == "finished", len(a.steps))
    key_b = (b.state == "finished", len(b.steps))
    return b if key_b > key_a else a


_SEED_DIR = re.compile(r"^seed(\d+)$")


def collect(study: Study, places: Places) -> list[RunData]:
    """Every run of the study found in either place, plus the spec's runs not found.

    Runs are ordered by task, then method as the spec lists them, then seed.
    """
    found: dict[tuple[str, str, int], RunData] = {}
    for root in (places.study_dir / "runs", places.results_dir):
        if not root.is_dir():
            continue
        for path in sorted(root.glob("*/*/seed*")):
            match = _SEED_DIR.match(path.name)
            if not path.is_dir() or not match:
                continue
            key = (path.parent.parent.name, path.parent.name, int(match.group(1)))
            run = read_run(path, *key)
            found[key] = _further(found[key], run) if key in found else run
    for spec_run in study.runs:
        key = (spec_run.task, spec_run.label, spec_run.seed)
        if spec_run.home:  # borrowed: read where the study that runs it keeps it
            for path in (places.run_dir(spec_run), places.result_dir(spec_run)):
                if path.is_dir():
                    run = read_run(path, *key)
                    found[key] = _further(found[key], run) if key in found else run
        if key not in found:
            found[key] = RunData(*key, state="not started")
    order = {r.label: i for i, r in reversed(list(enumerate(study.runs)))}
    tasks = {r.task: i for i, r in reversed(list(enumerate(study.runs)))}
    return sorted(
        found.values(),
        key=lambda r: (
            tasks.get(r.task, len(tasks)),
            r.task,
            order.get(r.label, len(order)),
            r.label,
            r.seed,
        ),
    )


def _group(runs: Sequence[RunData]) -> dict[str, dict[str, list[RunData]]]:
    out: dict[str, dict[str, list[RunData]]] = {}
    for run in runs:
        out.setdefault(run.task, {}).setdefault(run.label, []).append(run)
    return out


# ---- statistics ------------------------------------------------------------------------


@contextmanager
def _seeded_global_numpy(seed: int) -> Iterator[None]:
    """rliable's stratified bootstrap draws from numpy's global RNG (``np.random.choice``
    in ``StratifiedBootstrap.update_indices``, ignoring its ``random_state``): seed it for
    the call and put the caller's state back afterwards."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def iqm_intervals(scores: Mapping[str, np.ndarray]) -> dict[str, tuple[float, float, float]]:
    """(IQM, low, high) per key: rliable's interquartile mean over seeds and its 95%
    stratified-bootstrap interval (one task, so the strata are that task's seeds).

    Keys without scores are left out. Where every score is the same (one seed, or a
    success rate of 0 everywhere) the interval is that value and rliable is not called.
    """
    out: dict[str, tuple[float, float, float]] = {}
    for key, values in scores.items():
        values = np.asarray(values, dtype=float)
        if not len(values):
            continue
        cache_key = tuple(values.tolist())
        if cache_key not in _IQM_CACHE:
            _IQM_CACHE[cache_key] = _iqm_interval(values)
        out[key] = _IQM_CACHE[cache_key]
    return out


_IQM_CACHE: dict[tuple[float, ...], tuple[float, float, float]] = {}
"""Intervals by their scores: a budget that is also the final step asks twice."""


def _iqm_interval(values: np.ndarray) -> tuple[float, float, float]:
    if np.all(values == values[0]):
        return float(values[0]), float(values[0]), float(values[0])
    from rliable import library as rly
    from rliable import metrics

    with _seeded_global_numpy(REPORT_SEED):
        point, interval = rly.get_interval_estimates(
            {"scores": values.reshape(-1, 1)},
            lambda x: np.array([metrics.aggregate_iqm(x)]),
            reps=IQM_REPS,
        )
    return (
        float(point["scores"][0]),
        float(interval["scores"][0][0]),
        float(interval["scores"][1][0]),
    )


def curve(runs: Sequence[RunData], metric: str) -> tuple[np.ndarray, ...]:
    """(steps, mean, low, high, n) over the runs' evaluations at each step any run has;
    the interval is the 95% percentile bootstrap of the mean (NaN where n < 2).

    ``metric``: ``return`` or ``success`` (evaluations), ``imagined_reward`` or
    ``real_reward`` (refits)."""

    def series(r: RunData) -> tuple[np.ndarray, np.ndarray]:
        return {
            "return": (r.steps, r.returns),
            "success": (r.steps, r.successes),
            "imagined_reward": (r.refit_steps, r.imagined_reward),
            "real_reward": (r.refit_steps, r.real_reward),
        }[metric]

    steps = np.array(sorted({int(s) for r in runs for s in series(r)[0]}), dtype=np.int64)
    values = np.full((len(runs), len(steps)), np.nan)
    for i, run in enumerate(runs):
        at, column = series(run)
        values[i, np.searchsorted(steps, at)] = column
    n = np.sum(np.isfinite(values), axis=0)
    mean = np.array([np.mean(v[np.isfinite(v)]) if k else np.nan for v, k in zip(values.T, n)])
    low, high = np.full(len(steps), np.nan), np.full(len(steps), np.nan)
    rng = np.random.default_rng(REPORT_SEED)
    for j, k in enumerate(n):
        if k >= 2:
            v = values[np.isfinite(values[:, j]), j]
            means = v[rng.integers(0, k, size=(CURVE_REPS, k))].mean(axis=1)
            low[j], high[j] = np.percentile(means, [2.5, 97.5])
    return steps, mean, low, high, n


# ---- figures ---------------------------------------------------------------------------


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", text)


def _unfinished(runs: Sequence[RunData]) -> str:
    """``; not finished: s1 (partial, at 15000), 3 not started`` (empty when all are)."""
    partial = [r.describe() for r in runs if r.state not in ("finished", "not started")]
    waiting = sum(r.state == "not started" for r in runs)
    parts = partial + ([f"{waiting} not started"] if waiting else [])
    return f"; not finished: {', '.join(parts)}" if parts else ""


def plot_task(task: str, by_label: Mapping[str, Sequence[RunData]], path: Path, title: str) -> None:
    """The task's learning curves (return, and success where recorded) per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with_data = {lb: [r for r in runs if len(r.steps)] for lb, runs in by_label.items()}
    has_success = any(np.isfinite(r.successes).any() for rs in with_data.values() for r in rs)
    metrics = ["return", "success"] if has_success else ["return"]
    fig, axes = plt.subplots(
        len(metrics),
        1,
        figsize=(8, 3.6 * len(metrics) + 0.4 + 0.15 * len(with_data)),
        sharex=True,
        squeeze=False,
        layout="constrained",
    )
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for row, metric in enumerate(metrics):
        ax = axes[row, 0]
        for i, (label, runs) in enumerate(with_data.items()):
            if not runs:
                continue
            color = colors[i % len(colors)]
            steps, mean, low, high, n = curve(runs, metric)
            full = len(runs)
            _draw_segments(ax, steps, mean, n, full, color)
            band = n >= 2
            ax.fill_between(steps, low, high, where=band, color=color, alpha=0.18, lw=0)
            if row == 0:
                everyone = by_label[label]
                count = f"n={full}" if full == len(everyone) else f"n={full} of {len(everyone)}"
                legend = f"{label} ({count}{_unfinished(everyone)})"
                ax.plot([], [], color=color, lw=1.8, label=legend)
        ax.set_ylabel("evaluation return" if metric == "return" else "evaluation success rate")
        ax.grid(alpha=0.3)
    if any(with_data.values()):
        # Below the axes, so that it never hides a curve.
        fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="outside lower center", fontsize=7)
    else:
        axes[0, 0].text(0.5, 0.5, "no evaluations yet", ha="center", transform=axes[0, 0].transAxes)
    axes[0, 0].set_title(title, fontsize=10)
    explorations = {r.exploration_steps for rs in with_data.values() for r in rs} - {None}
    after = (
        f"after the initial {next(iter(explorations))} exploration steps"
        if len(explorations) == 1
        else "after each run's initial exploration"
    )
    axes[-1, 0].set_xlabel(
        f"real environment steps {after}\n"
        "mean over seeds, band: 95% bootstrap interval; dashed: fewer seeds (n marked)",
        fontsize=8,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_model_rewards(by_label: Mapping[str, Sequence[RunData]], path: Path, title: str) -> bool:
    """Per model-based method, the mean reward of its imagined transitions at each refit
    (solid, with the 95% bootstrap band over seeds) and of the real steps since the refit
    before (dotted): how much reward the learner is shown, optimism included. Returns
    False (and draws nothing) when no run has refits."""
    with_refits = {lb: [r for r in rs if len(r.refit_steps)] for lb, rs in by_label.items()}
    if not any(with_refits.values()):
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (label, runs) in enumerate(with_refits.items()):  # same colours as the curves
        if not runs:
            continue
        color = colors[i % len(colors)]
        steps, mean, low, high, n = curve(runs, "imagined_reward")
        ax.plot(steps, mean, color=color, lw=1.8, label=f"{label}: imagined (n={len(runs)})")
        ax.fill_between(steps, low, high, where=n >= 2, color=color, alpha=0.18, lw=0)
        steps, mean, _, _, _ = curve(runs, "real_reward")
        ax.plot(steps, mean, color=color, lw=1.0, ls=":", alpha=0.8, label=f"{label}: real steps")
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_ylabel("mean reward per transition")
    ax.set_xlabel(
        "real environment steps after the initial exploration (one point per refit request)\n"
        "mean over seeds, band: 95% bootstrap interval",
        fontsize=8,
    )
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def _draw_segments(
    ax: Any, steps: np.ndarray, mean: np.ndarray, n: np.ndarray, full: int, color: str
) -> None:
    """Solid where every seed of the method has a point, dashed (with n) where fewer do."""
    start = 0
    for end in range(1, len(steps) + 1):
        if end < len(steps) and n[end] == n[start]:
            continue
        lo = max(0, start - 1)  # join the previous segment
        style = "-" if n[start] == full else "--"
        ax.plot(steps[lo:end], mean[lo:end], ls=style, color=color, lw=1.8, marker=".", ms=4)
        if n[start] != full:
            ax.annotate(
                f"n={n[start]}",
                (steps[start], mean[start]),
                textcoords="offset points",
                xytext=(3, 4),
                fontsize=7,
                color=color,
            )
        start = end


# ---- tables ----------------------------------------------------------------------------


def _fmt(x: float | None, digits: int = 3) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def _interval(x: tuple[float, float, float] | None, digits: int = 3) -> str:
    if x is None:
        return "—"
    return f"{_fmt(x[0], digits)} [{_fmt(x[1], digits)}, {_fmt(x[2], digits)}]"


def default_budgets(runs: Sequence[RunData]) -> list[int]:
    """The largest step every finished run of the task has (every run with data, if none
    finished); the final evaluation is a separate row."""
    finished = [r.last_step for r in runs if r.state == "finished" and r.last_step is not None]
    pool = finished or [r.last_step for r in runs if r.last_step is not None]
    return [min(pool)] if pool else []


def _markdown(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c).replace("|", "/") for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _csv(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return out.getvalue()


@dataclass
class Table:
    """A table both as markdown and as CSV rows."""

    header: list[str]
    rows: list[list[str]] = field(default_factory=list)
    csv_header: list[str] = field(default_factory=list)
    csv_rows: list[list[Any]] = field(default_factory=list)

    def markdown(self) -> str:
        """The table in GitHub markdown."""
        return _markdown(self.header, self.rows)

    def csv(self) -> str:
        """The table's raw numbers as CSV."""
        return _csv(self.csv_header, self.csv_rows)


def _budget_points(
    by_label: Mapping[str, Sequence[RunData]], budgets: Sequence[int] | None
) -> tuple[list[int | None], int | None]:
    """A task's budgets (None: each run's final evaluation) and the budget that is also
    every finished run's last step, if there is one (then no separate final row)."""
    all_runs = [r for rs in by_label.values() for r in rs]
    points: list[int | None] = list(budgets or default_budgets(all_runs))
    finals = {r.last_step for r in all_runs if r.state == "finished"}
    final_budget = next(iter(finals)) if len(finals) == 1 else None
    if final_budget not in points:
        points.append(None)
    return points, final_budget


def _pick(runs: Sequence[RunData], budget: int | None) -> list[tuple[RunData, tuple[float, float]]]:
    """The runs that count at ``budget`` (None: finished runs), with (return, success)."""
    got = [(r, r.final() if budget is None else r.at(budget)) for r in runs]
    return [(r, v) for r, v in got if v is not None]


def returns_table(
    grouped: Mapping[str, Mapping[str, Sequence[RunData]]], budgets: Sequence[int] | None
) -> Table:
    """Return and success at each budget and at the final evaluation, per task × method."""
    table = Table(
        header=[
            "task",
            "method",
            "budget",
            "n",
            "return mean",
            "return IQM [95% CI]",
            "success mean",
            "success IQM [95% CI]",
            "not included",
        ],
        csv_header=[
            "task",
            "method",
            "budget",
            "n",
            "seeds",
            "return_mean",
            "return_iqm",
            "return_iqm_lo",
            "return_iqm_hi",
            "success_mean",
            "success_iqm",
            "success_iqm_lo",
            "success_iqm_hi",
            "not_included",
        ],
    )
    for task, by_label in grouped.items():
        points, final_budget = _budget_points(by_label, budgets)
        for budget in points:
            picked = {label: _pick(runs, budget) for label, runs in by_label.items()}
            rets = {lb: np.array([v[0] for _, v in p]) for lb, p in picked.items()}
            succ = {
                lb: np.array([v[1] for _, v in p if math.isfinite(v[1])])
                for lb, p in picked.items()
            }
            ret_iqm, succ_iqm = iqm_intervals(rets), iqm_intervals(succ)
            for label, runs in by_label.items():
                chosen = picked[label]
                counted = {r.seed for r, _ in chosen}
                left = ", ".join(r.describe() for r in runs if r.seed not in counted)
                if budget is None:
                    steps = sorted({r.last_step for r, _ in chosen if r.last_step is not None})
                    shown = "final" + (f" ({', '.join(map(str, steps))})" if steps else "")
                else:
                    shown = f"{budget} (final)" if budget == final_budget else str(budget)
                r_mean = float(np.mean(rets[label])) if len(rets[label]) else None
                s_mean = float(np.mean(succ[label])) if len(succ[label]) else None
                r_iqm, s_iqm = ret_iqm.get(label), succ_iqm.get(label)
                table.rows.append(
                    [
                        task,
                        label,
                        shown,
                        str(len(chosen)),
                        _fmt(r_mean),
                        _interval(r_iqm),
                        _fmt(s_mean, 2),
                        _interval(s_iqm, 2),
                        left or "",
                    ]
                )
                table.csv_rows.append(
                    [
                        task,
                        label,
                        "final" if budget is None else budget,
                        len(chosen),
                        " ".join(str(r.seed) for r, _ in chosen),
                        r_mean,
                        *(r_iqm or (None, None, None)),
                        s_mean,
                        *(s_iqm or (None, None, None)),
                        left,
                    ]
                )
    return table


def improvement_probability(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """P(X > Y) of two methods' scores (a random seed of X beats a random seed of Y, ties
    count half) with its 95% stratified-bootstrap interval (rliable, seeds resampled
    within each method)."""
    from rliable import library as rly
    from rliable import metrics

    def prob(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.array([metrics.probability_of_improvement(a, b)])

    # Like the IQM's bootstrap, this one draws from numpy's global RNG.
    with _seeded_global_numpy(REPORT_SEED):
        point, interval = rly.get_interval_estimates(
            {"pair": [x.reshape(-1, 1), y.reshape(-1, 1)]}, prob, reps=IQM_REPS
        )
    return float(point["pair"][0]), float(interval["pair"][0][0]), float(interval["pair"][1][0])


def rank_test_p(x: np.ndarray, y: np.ndarray) -> float:
    """Two-sided Mann-Whitney U p-value of two methods' scores (scipy; exact for small
    samples without ties). With few seeds the bootstrap interval above collapses to
    [1, 1] whenever every seed of one method beats every seed of the other; this says how
    often that happens by chance (1/3 at 2 vs 2 seeds, 1/10 at 3 vs 3, 1/126 at 5 vs 5)."""
    from scipy.stats import mannwhitneyu

    return float(mannwhitneyu(x, y, alternative="two-sided").pvalue)


def comparisons_table(
    grouped: Mapping[str, Mapping[str, Sequence[RunData]]],
    budgets: Sequence[int] | None,
    reference: str | None,
    extra: Sequence[tuple[str, str]] = (),
) -> Table:
    """The reference method (the spec's first) against each other method, then each pair
    of ``extra`` (first against second), wherever both have at least two seeds at a budget:
    P(first's return > second's) with its interval, a rank-test p, and whether they are
    separated there (the interval excludes 1/2 and p < 0.05)."""
    table = Table(
        header=["task", "budget", "comparison", "n", "P(return higher) [95% CI]", "separated"]
        + ["rank-test p"],
        csv_header=["task", "budget", "reference", "other", "n_reference", "n_other"]
        + ["p_higher", "p_lo", "p_hi", "separated", "rank_test_p"],
    )
    for task, by_label in grouped.items():
        pairs: list[tuple[str, str]] = []
        if reference is not None and reference in by_label:
            pairs = [(reference, label) for label in by_label]
        pairs += [(a, b) for a, b in extra if a in by_label and b in by_label]
        pairs = list(dict.fromkeys((a, b) for a, b in pairs if a != b))  # in order, once
        points, final_budget = _budget_points(by_label, budgets)
        for budget in points:
            for first, label in pairs:
                mine = np.array([v[0] for _, v in _pick(by_label[first], budget)])
                theirs = np.array([v[0] for _, v in _pick(by_label[label], budget)])
                if len(mine) < 2 or len(theirs) < 2:
                    continue
                p, lo, hi = improvement_probability(mine, theirs)
                rank_p = rank_test_p(mine, theirs)
                side = "higher" if lo > 0.5 else "lower" if hi < 0.5 else None
                verdict = (
                    "no"
                    if side is None
                    else f"yes ({side})"
                    if rank_p < 0.05
                    else f"interval only ({side}; too few seeds)"
                )
                shown = (
                    "final"
                    if budget is None
                    else f"{budget} (final)"
                    if budget == final_budget
                    else str(budget)
                )
                table.rows.append(
                    [
                        task,
                        shown,
                        f"{first} vs {label}",
                        f"{len(mine)} vs {len(theirs)}",
                        _interval((p, lo, hi), 2),
                        verdict,
                        f"{rank_p:.3f}",
                    ]
                )
                table.csv_rows.append(
                    [task, "final" if budget is None else budget, first, label]
                    + [len(mine), len(theirs), p, lo, hi, verdict, rank_p]
                )
    return table


def imagined_table(grouped: Mapping[str, Mapping[str, Sequence[RunData]]]) -> Table:
    """Imagined minus start-state reward, mean over each seed's refits, per task × method.

    The current policy's action and the model's optimism both move it; the difference
    between an optimistic method and its greedy twin is what the optimism adds.
    """
    table = Table(
        header=["task", "method", "n", "mean over seeds", "per seed"],
        csv_header=["task", "method", "seed", "refits", "imagined_minus_start"],
    )
    for task, by_label in grouped.items():
        for label, runs in by_label.items():
            lifts: list[tuple[int, float]] = []
            for r in runs:
                ok = np.isfinite(r.imagined_reward) & np.isfinite(r.start_reward)
                if ok.any():
                    lift = float(np.mean(r.imagined_reward[ok] - r.start_reward[ok]))
                    lifts.append((r.seed, lift))
                    table.csv_rows.append([task, label, r.seed, int(ok.sum()), lift])
            if lifts:
                per_seed = ", ".join(f"s{seed} {lift:+.4f}" for seed, lift in lifts)
                mean = float(np.mean([lift for _, lift in lifts]))
                table.rows.append([task, label, str(len(lifts)), f"{mean:+.4f}", per_seed])
    return table


def runtime_table(grouped: Mapping[str, Mapping[str, Sequence[RunData]]]) -> Table:
    """Milliseconds per real step per phase (mean over finished seeds), per task × method."""
    table = Table(
        header=["task", "method", "n", "total", *PHASES],
        csv_header=[
            "task",
            "method",
            "n",
            "seconds_per_real_step",
            *(f"{p}_seconds_per_step" for p in PHASES),
        ],
    )
    for task, by_label in grouped.items():
        for label, runs in by_label.items():
            sums = [r.summary for r in runs if r.summary is not None]
            if not sums:
                continue
            total = [
                float(s["seconds_per_real_step"])
                for s in sums
                if s.get("seconds_per_real_step") is not None
            ]
            phases: dict[str, float | None] = {}
            for phase in PHASES:
                vals = [
                    float(s["timings_per_step"][phase])
                    for s in sums
                    if isinstance(s.get("timings_per_step"), dict)
                    and s["timings_per_step"].get(phase) is not None
                ]
                phases[phase] = float(np.mean(vals)) if vals else None
            mean_total = float(np.mean(total)) if total else None

            def ms(x: float | None) -> str:
                return _fmt(None if x is None else 1e3 * x, 1)

            table.rows.append(
                [task, label, str(len(sums)), ms(mean_total), *(ms(phases[p]) for p in PHASES)]
            )
            table.csv_rows.append(
                [task, label, len(sums), mean_total, *(phases[p] for p in PHASES)]
            )
    return table


def runs_table(runs: Sequence[RunData], root: Path) -> Table:
    """Every run: its state, how far it got, where its files are, the commit it ran at."""
    table = Table(
        header=["task", "method", "seed", "state", "last step", "commit", "server", "files"],
        csv_header=[
            "task",
            "method",
            "seed",
            "state",
            "last_step",
            "commit",
            "server_build",
            "files",
        ],
    )
    for r in runs:
        where = ""
        if r.source is not None:
            try:
                where = str(r.source.resolve().relative_to(root))
            except ValueError:
                where = str(r.source)
        last = "" if r.last_step is None else str(r.last_step)
        server = r.server_build
        table.rows.append([r.task, r.label, str(r.seed), r.state, last, r.commit, server, where])
        table.csv_rows.append([r.task, r.label, r.seed, r.state, last, r.commit, server, where])
    return table


# ---- the report ------------------------------------------------------------------------


def write_report(study: Study, places: Places) -> str:
    """Write figures and tables into ``places.report_dir``; returns the report's markdown."""
    from hotgp.study import repo_root

    runs = collect(study, places)
    grouped = _group(runs)
    out = places.report_dir
    out.mkdir(parents=True, exist_ok=True)
    root = repo_root(study.path.parent)
    states = {
        s: sum(r.state == s for r in runs) for s in ("finished", "partial", "failed", "not started")
    }
    commits: dict[str, int] = {}
    builds: dict[str, int] = {}
    for r in runs:
        if r.state != "not started":
            commits[r.commit] = commits.get(r.commit, 0) + 1
            builds[r.server_build] = builds.get(r.server_build, 0) + 1
    try:
        spec = study.path.resolve().relative_to(root)
    except ValueError:
        spec = study.path
    parts = [
        f"# Study `{study.name}`",
        "",
        study.description.strip(),
        "",
        f"Spec: `{spec}`. Regenerate: `hotgp study {spec} --report`.",
        "",
        f"Runs: {len(runs)} ({', '.join(f'{v} {k}' for k, v in states.items())}). "
        "Commits: "
        + (
            ", ".join(f"`{c}` ({n} run{'' if n == 1 else 's'})" for c, n in commits.items())
            or "none"
        )
        + ". "
        "Server builds: "
        + (
            ", ".join(f"`{b}` ({n} run{'' if n == 1 else 's'})" for b, n in builds.items())
            or "none"
        )
        + ".",
    ]
    for home in study.homes:
        n = sum(r.home == home.name for r in study.runs)
        note = (
            f"Borrowed: {n} run{'' if n == 1 else 's'} from study `{home.name}`, which runs "
            "them with the same configuration (their files are that study's)."
        )
        parts += ["", note]
    returns = returns_table(grouped, study.budgets)
    reference = study.runs[0].label if study.runs else None
    comparisons = comparisons_table(grouped, study.budgets, reference, study.comparisons)
    runtime = runtime_table(grouped)
    imagined = imagined_table(grouped)
    for task, by_label in grouped.items():
        figure = out / f"curves-{_slug(task)}.png"
        n_seeds = sum(len([r for r in rs if len(r.steps)]) for rs in by_label.values())
        title = f"{study.name}: {task} — {n_seeds} runs with data over {len(by_label)} methods"
        plot_task(task, by_label, figure, title)
        parts += ["", f"## {task}", "", f"![learning curves on {task}]({figure.name})"]
        model_figure = out / f"model-reward-{_slug(task)}.png"
        model_title = f"{study.name}: {task} — reward the model shows the learner"
        if plot_model_rewards(by_label, model_figure, model_title):
            parts += [
                "",
                (
                    "Mean reward of the imagined transitions at each refit (solid) and of the "
                    "real steps since the refit before (dotted):"
                ),
                "",
                f"![imagined and real reward on {task}]({model_figure.name})",
            ]
    parts += [
        "",
        "## Return and success at fixed budgets",
        "",
        (
            "n seeds per method; a run counts at a budget once it has reached it (its last "
            "evaluation at or before the budget), at `final` once it finished. IQM: "
            "interquartile mean with its 95% stratified-bootstrap interval (rliable, "
            f"{IQM_REPS} replications)."
        ),
        "",
        returns.markdown(),
        "",
        f"## {reference} against each other method"
        + (", and the spec's other pairs" if study.comparisons else ""),
        "",
        (
            "P(return higher): the probability that a random seed of the first method ends a "
            "budget with a higher return than a random seed of the second (ties count "
            "half; 0.5 = no difference), with its 95% stratified-bootstrap interval "
            f"(rliable, {IQM_REPS} replications). Separated: the interval excludes 0.5 and the "
            "rank-test p is below 0.05. "
            "Only methods with at least two seeds at the budget are compared. With few "
            "seeds the interval collapses to [1, 1] (or [0, 0]) whenever every seed of one "
            "method beats every seed of the other, so read it with the rank-test p: the "
            "two-sided Mann-Whitney U p-value (scipy), which cannot go below 1/3 at 2 vs 2 "
            "seeds, 1/10 at 3 vs 3 and 1/126 at 5 vs 5."
        ),
        "",
        comparisons.markdown() if comparisons.rows else "(fewer than two seeds on one side)",
        "",
        "## Imagined reward against the start states'",
        "",
        (
            "Per model-based run, the mean over its refits of the imagined transitions' "
            "mean reward minus that of the real transitions their rollouts started from: "
            "the policy's action and the model's optimism both move it, so read an "
            "optimistic method against its greedy twin."
        ),
        "",
        imagined.markdown() if imagined.rows else "(no model-based run records its start states)",
        "",
        "## Runtime (milliseconds per real step)",
        "",
        (
            "Mean over finished seeds of `summary.json`'s `timings_per_step`. `total` excludes "
            "evaluation episodes; `fit`, `rollout` and `push` run on the model thread, "
            "overlapped with the learner, so the phases need not add up to the total "
            "(`model_wait` is the part the loop waited for)."
        ),
        "",
        runtime.markdown() if runtime.rows else "(no finished run yet)",
        "",
        "## Runs",
        "",
        runs_table(runs, root).markdown(),
    ]
    text = "\n".join(parts).strip() + "\n"
    (out / "report.md").write_text(text)
    for name, table in (
        ("returns", returns),
        ("comparisons", comparisons),
        ("imagined", imagined),
        ("runtime", runtime),
        ("runs", runs_table(runs, root)),
    ):
        (out / f"{name}.md").write_text(table.markdown() + "\n")
        (out / f"{name}.csv").write_text(table.csv())
    return text
