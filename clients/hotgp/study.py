"""``hotgp study``: a grid of tasks × methods × seeds × overrides, run against one hotgpd.

    hotgp study studies/sparse-reacher-main.toml            # run (resumes where it stopped)
    hotgp study studies/sparse-reacher-main.toml --report   # figures and tables, any time
    hotgp study studies/smoke.toml --print-commands --endpoint tcp/10.0.0.5:7447

A spec (TOML) names the study and lists one or more grids::

    name = "sparse-reacher-main"          # [A-Za-z0-9_.-]; names the output folders
    description = "what the study is for"
    jobs = 2                              # runs at a time (--jobs overrides)
    budgets = [5000, 10000, 20000]        # optional: real steps for the report's table
    comparisons = [["mbpo-bnll", "mbpo"]] # optional: pairs the report compares besides
                                          # the first method against each other one

    [defaults]                            # TrainConfig overrides of every run (--set)
    total_steps = 20000
    [model_defaults]                      # server ModelConfig overrides (--model-set)
    gp = { num_inducing = 64 }

    [[grid]]
    tasks = ["sparse-reacher-c0.1"]
    methods = ["hot-gp", "sac"]
    seeds = [0, 1, 2, 3, 4]
    variant = "qlo05"                     # optional label of an ablation ...
    set = { q_lo_end = 0.5 }              # ... and its own overrides (win over defaults)
    model_set = { gp = { mixer = "identity" } }

    [[grid]]                              # runs borrowed from another study:
    from = "sparse-reacher-main.toml"     # that spec (a path beside this one) runs them
    tasks = ["sparse-reacher-c0.1"]
    methods = ["hot-gp"]
    seeds = [0, 1, 2, 3, 4]

Everything is checked before anything starts: unknown keys anywhere in the spec, unknown
tasks, methods or config keys (each run's config is resolved as ``hotgp train`` would
resolve it), values of the wrong type, and two grids that produce the same run.

Borrowed runs. A grid with ``from`` names runs that another study already makes with the
same configuration, so that two studies which share an arm (an ablation's reference arm
and the main study's method) do not train it twice. Each of its runs must exist in that
study under the same id with the same resolved train and model config, else the spec is
refused with the difference. Such a run belongs to the other study: this one never starts
it, and reads its results from where that study keeps them (its folders, or, when this
study's folders are given, the folders beside them named after it).

Layout. Run ``<task>/<method>[-<variant>]/seed<S>`` lives in
``<study_dir>/runs/<task>/<method>[-<variant>]/seed<S>`` (``study_dir`` defaults to
``runs/studies/<name>`` in the repository, git-ignored) with its output in ``train.log``
(appended across attempts) and the last attempt's exit status in ``study-status.json``.
Without ``--endpoint`` one hotgpd serves every run, its data directory in
``<study_dir>/hotgpd-data`` so a resumed run finds its model again: model names are fixed
per run (``<study>.<task>.<method>[-<variant>].s<seed>``). A finished run (one with
``summary.json``) is skipped; an unfinished one is resumed by ``hotgp train --resume``.

Results. Whenever a run ends, and at ``--report``, its small files (``config.json``,
``metrics.csv``, ``refits.csv``, ``summary.json``, ``study-status.json``) are copied to
``studies/results/<name>/<task>/<method>[-<variant>]/seed<S>/`` beside the spec: that is
what gets committed. Unfinished runs are copied too; they are partial because they have
no ``summary.json``. The report (:mod:`hotgp.report`) merges the runs it finds there and in
the study directory and writes to ``docs/results/<name>/``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import fnmatch
import itertools
import json
import re
import shlex
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, TextIO

SPEC_KEYS = frozenset(
    {
        "name",
        "description",
        "jobs",
        "budgets",
        "comparisons",
        "defaults",
        "model_defaults",
        "grid",
    }
)
GRID_KEYS = frozenset({"tasks", "methods", "seeds", "variant", "set", "model_set", "from"})
RESERVED_SETS = frozenset({"task", "method", "seed"})
"""Config keys a spec may not set: the grid's axes give them."""
NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")
SMALL_FILES = ("config.json", "metrics.csv", "refits.csv", "summary.json", "study-status.json")
"""What a run leaves that gets committed (never checkpoints or TensorBoard files)."""
STATUS_FILE = "study-status.json"
INTERRUPTED_CODES = frozenset({130, -signal.SIGINT, -signal.SIGTERM, -signal.SIGKILL})
"""Exit codes of a run that was stopped rather than failed (it resumes next time)."""
ENDPOINT_PLACEHOLDER = '"${HOTGP_ENDPOINT:?set HOTGP_ENDPOINT to the locator of hotgpd}"'
POLL_SECONDS = 0.5
SYNC_SECONDS = 300.0
"""How often the running runs' partial files are copied to the committed results."""
STOP_GRACE_SECONDS = 10.0
"""After an interrupt: seconds a run gets to stop by itself before the next signal."""


class SpecError(ValueError):
    """A spec that cannot run; the message lists every problem found."""


@dataclass(frozen=True)
class Run:
    """One task × method × variant × seed of a study, with its resolved overrides."""

    task: str
    method: str
    variant: str | None
    seed: int
    sets: tuple[str, ...]
    """``--set key=value`` items, exactly as the CLI receives them."""
    model_sets: tuple[str, ...]
    """``--model-set a.b=json`` items."""
    real_steps: int
    """Initial exploration plus ``total_steps``: the run's real steps, for the ETA."""
    exploration_steps: int
    """Real steps before the first evaluation (its step 0)."""
    model_based: bool
    home: str | None = None
    """The study that runs it, when this one borrows it (a grid's ``from``)."""
    resolved: str = field(default="", compare=False, repr=False)
    """The resolved train and model config (canonical JSON), to match borrowed runs."""

    @property
    def label(self) -> str:
        """The method as tables and figures name it: ``<method>[-<variant>]``."""
        return f"{self.method}-{self.variant}" if self.variant else self.method

    @property
    def run_id(self) -> str:
        """``<task>/<label>/seed<S>``, also the run's path below ``runs/`` and results."""
        return f"{self.task}/{self.label}/seed{self.seed}"

    def model_name(self, study: str) -> str:
        """The server model's name, fixed so that a resumed run reaches the same model."""
        return re.sub(r"[^A-Za-z0-9_.-]", "_", f"{study}.{self.task}.{self.label}.s{self.seed}")


@dataclass(frozen=True)
class Study:
    """A validated spec: its runs in grid order."""

    name: str
    description: str
    path: Path
    runs: tuple[Run, ...]
    jobs: int = 2
    budgets: tuple[int, ...] | None = None
    homes: tuple[Study, ...] = ()
    """The studies whose runs this one borrows."""
    comparisons: tuple[tuple[str, str], ...] = ()
    """Pairs of arm labels the report compares (first against second), besides the first
    method against each other one."""

    @property
    def own_runs(self) -> tuple[Run, ...]:
        """The runs this study starts itself (not the borrowed ones)."""
        return tuple(r for r in self.runs if r.home is None)


# ---- the spec --------------------------------------------------------------------------


def _format_set(value: Any) -> str:
    """A TOML value as ``--set`` text (the CLI types it by the field it sets)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float | str):
        return str(value) if not isinstance(value, float) else repr(value)
    raise TypeError(f"expected a number, string or boolean, got {type(value).__name__}")


def _flatten_model_sets(tree: Mapping[str, Any], prefix: str = "") -> list[str]:
    """A nested table as ``a.b=json`` items for ``--model-set``."""
    out: list[str] = []
    for key, value in tree.items():
        path = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out += _flatten_model_sets(value, f"{path}.")
        else:
            out.append(f"{path}={json.dumps(value)}")
    return out


def _deep_merge(base: Mapping[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _str_list(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, str) for v in value)


def _int_list(value: Any) -> bool:
    return (
        isinstance(value, list)
        and bool(value)
        and all(isinstance(v, int) and not isinstance(v, bool) for v in value)
    )


def load_study(path: str | Path, _within: tuple[Path, ...] = ()) -> Study:
    """Read and validate a spec; :class:`SpecError` lists every problem it finds.

    ``_within``: the specs that borrow from this one, outermost first (to refuse a loop).
    """
    from hotgp.cli import CliError, parse_model_sets
    from hotgp.config import METHODS, TASK_HYPERPARAMS, resolve

    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except OSError as exc:
        raise SpecError(f"cannot read the spec {path}: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path} is not valid TOML: {exc}") from exc
    errors: list[str] = []
    unknown = sorted(set(raw) - SPEC_KEYS)
    if unknown:
        errors.append(f"unknown key(s) {unknown}; valid keys: {sorted(SPEC_KEYS)}")
    name = raw.get("name")
    if not isinstance(name, str) or not NAME_RE.match(name):
        errors.append(f"'name' must be a string of [A-Za-z0-9_.-], got {name!r}")
        name = "study"
    description = raw.get("description", "")
    if not isinstance(description, str):
        errors.append("'description' must be a string")
    jobs = raw.get("jobs", 2)
    if not isinstance(jobs, int) or isinstance(jobs, bool) or jobs < 1:
        errors.append(f"'jobs' must be an integer >= 1, got {jobs!r}")
        jobs = 1
    budgets = raw.get("budgets")
    if budgets is not None and (not _int_list(budgets) or min(budgets) < 0):
        errors.append(f"'budgets' must be a list of step counts >= 0, got {budgets!r}")
        budgets = None
    defaults = raw.get("defaults", {})
    model_defaults = raw.get("model_defaults", {})
    if not isinstance(defaults, dict):
        errors.append("[defaults] must be a table")
        defaults = {}
    if not isinstance(model_defaults, dict):
        errors.append("[model_defaults] must be a table")
        model_defaults = {}
    reserved = sorted(RESERVED_SETS & set(defaults))
    if reserved:
        errors.append(f"[defaults]: {reserved} come from the grid's axes; remove them")
        defaults = {k: v for k, v in defaults.items() if k not in RESERVED_SETS}
    grids = raw.get("grid")
    if not isinstance(grids, list) or not grids or not all(isinstance(g, dict) for g in grids):
        errors.append("the spec needs at least one [[grid]] table")
        grids = []

    default_sets, default_errors = _typed_sets(defaults)
    errors += [f"[defaults]: {e}" for e in default_errors]
    runs: list[Run] = []
    seen: dict[str, str] = {}
    homes: dict[Path, Study] = {}
    for index, grid in enumerate(grids, 1):
        where = f"[[grid]] #{index}" + (
            f" (variant {grid['variant']!r})" if "variant" in grid else ""
        )
        unknown = sorted(set(grid) - GRID_KEYS)
        if unknown:
            errors.append(f"{where}: unknown key(s) {unknown}; valid keys: {sorted(GRID_KEYS)}")
        tasks, methods, seeds = grid.get("tasks"), grid.get("methods"), grid.get("seeds")
        variant = grid.get("variant")
        sets, model_set = grid.get("set", {}), grid.get("model_set", {})
        bad = [
            msg
            for ok, msg in (
                (_str_list(tasks), "'tasks' must be a non-empty list of task names"),
                (_str_list(methods), "'methods' must be a non-empty list of method names"),
                (_int_list(seeds), "'seeds' must be a non-empty list of integers"),
                (
                    variant is None or (isinstance(variant, str) and NAME_RE.match(variant)),
                    f"'variant' must be a string of [A-Za-z0-9_.-], got {variant!r}",
                ),
                (isinstance(sets, dict), "'set' must be a table"),
                (isinstance(model_set, dict), "'model_set' must be a table"),
                (
                    grid.get("from") is None or isinstance(grid["from"], str),
                    "'from' must be the path of another study's spec",
                ),
            )
            if not ok
        ]
        if bad:
            errors += [f"{where}: {msg}" for msg in bad]
            continue
        home: Study | None = None
        if "from" in grid:
            home, home_error = _home_study(path, grid["from"], _within, homes)
            if home_error:
                errors.append(f"{where}: {home_error}")
                continue
        if len(set(seeds)) != len(seeds):
            errors.append(f"{where}: 'seeds' lists a seed twice: {seeds}")
        reserved = sorted(RESERVED_SETS & set(sets))
        if reserved:
            errors.append(f"{where}: 'set' names {reserved}, which come from the grid's axes")
            sets = {k: v for k, v in sets.items() if k not in RESERVED_SETS}
        grid_sets, set_errors = _typed_sets(sets)
        errors += [f"{where}: 'set': {e}" for e in set_errors]
        model_items = tuple(_flatten_model_sets(_deep_merge(model_defaults, model_set)))
        try:
            parse_model_sets(model_items)
        except CliError as exc:
            set_errors.append(str(exc))
            errors.append(f"{where}: {exc}")
        unknown_tasks = [t for t in tasks if t not in TASK_HYPERPARAMS]
        unknown_methods = [m for m in methods if m not in METHODS]
        if unknown_tasks:
            errors.append(
                f"{where}: unknown task(s) {unknown_tasks}; valid: {sorted(TASK_HYPERPARAMS)}"
            )
        if unknown_methods:
            errors.append(f"{where}: unknown method(s) {unknown_methods}; valid: {sorted(METHODS)}")
        if set_errors or unknown_tasks or unknown_methods:
            continue
        merged = {**default_sets, **grid_sets}
        set_items = tuple(item for item, _ in merged.values())
        typed = {key: value for key, (_, value) in merged.items()}
        for task, method, seed in itertools.product(tasks, methods, seeds):
            try:
                cfg = resolve(task, method, seed=seed, **typed)
            except ValueError as exc:
                errors.append(f"{where}: {task} × {method}: {exc}")
                continue
            run = Run(
                task=task,
                method=method,
                variant=variant,
                seed=seed,
                sets=set_items,
                model_sets=model_items,
                real_steps=cfg.initial_exploration_steps + cfg.total_steps,
                exploration_steps=cfg.initial_exploration_steps,
                model_based=cfg.model_kind is not None,
                resolved=json.dumps(
                    {"train": dataclasses.asdict(cfg), "model": parse_model_sets(model_items)},
                    sort_keys=True,
                    default=str,
                ),
            )
            if home is not None:
                borrowed, why = _borrow(run, home)
                if why:
                    errors.append(f"{where}: {why}")
                    continue
                run = borrowed
            if run.run_id in seen:
                errors.append(f"{where}: run {run.run_id} is also made by {seen[run.run_id]}")
                continue
            seen[run.run_id] = where
            runs.append(run)
    comparisons = _comparisons(raw.get("comparisons", []), {r.label for r in runs}, errors)
    if errors:
        raise SpecError(_errors(path, _dedupe(errors)))
    # Seed-major order: every method's seed 0 runs before any seed 1, so a study that stops
    # early still holds a comparison of every method (the sort is stable within a seed).
    runs.sort(key=lambda r: r.seed)
    return Study(
        name=name,
        description=description,
        path=path,
        runs=tuple(runs),
        jobs=jobs,
        budgets=tuple(sorted(set(budgets))) if budgets else None,
        homes=tuple(homes.values()),
        comparisons=comparisons,
    )


def _comparisons(value: Any, labels: set[str], errors: list[str]) -> tuple[tuple[str, str], ...]:
    """The spec's ``comparisons``: pairs of two different arm labels of this study."""
    if not isinstance(value, list) or not all(_str_list(p) and len(p) == 2 for p in value):
        errors.append(
            f"'comparisons' must be a list of [label, label] pairs of strings, got {value!r}"
        )
        return ()
    pairs: list[tuple[str, str]] = []
    for a, b in value:
        unknown = [x for x in (a, b) if x not in labels]
        if unknown:
            errors.append(
                f"'comparisons': {unknown} not an arm of this study; arms: {sorted(labels)}"
            )
        elif a == b:
            errors.append(f"'comparisons': [{a!r}, {b!r}] compares an arm with itself")
        else:
            pairs.append((a, b))
    return tuple(pairs)


def _home_study(
    spec: Path, source: str, within: tuple[Path, ...], homes: dict[Path, Study]
) -> tuple[Study | None, str | None]:
    """The study a grid's ``from`` names (relative to ``spec``), or why it cannot be used."""
    home_path = (spec.parent / source).resolve()
    if home_path in homes:
        return homes[home_path], None
    chain = (*within, spec.resolve())
    if home_path in chain:
        loop = " -> ".join(p.name for p in (*chain, home_path))
        return None, f"'from' = {source!r} makes a loop of borrowing studies ({loop})"
    try:
        home = load_study(home_path, chain)
    except SpecError as exc:
        return None, f"'from' = {source!r}: {exc}"
    if any(r.home for r in home.runs):
        return (
            None,
            f"'from' = {source!r} borrows runs itself; borrow from the study that runs them",
        )
    homes[home_path] = home
    return home, None


def _borrow(run: Run, home: Study) -> tuple[Run, str | None]:
    """``run`` as borrowed from ``home``, or why ``home`` does not make it the same way."""
    theirs = next((r for r in home.runs if r.run_id == run.run_id), None)
    if theirs is None:
        return run, f"{home.name} ({home.path.name}) has no run {run.run_id} to borrow"
    if theirs.resolved != run.resolved:
        mine, other = json.loads(run.resolved), json.loads(theirs.resolved)
        diff = [
            f"{part}.{key}: {mine[part].get(key)!r} here, {other[part].get(key)!r} there"
            for part in ("train", "model")
            for key in sorted(set(mine[part]) | set(other[part]))
            if mine[part].get(key) != other[part].get(key)
        ]
        return run, f"{run.run_id} is configured differently in {home.name}: " + "; ".join(diff)
    return dataclasses.replace(theirs, home=home.name), None


def _typed_sets(table: Mapping[str, Any]) -> tuple[dict[str, tuple[str, Any]], list[str]]:
    """Each ``key = value`` as (its ``--set`` item, the value the CLI makes of it), and the
    errors of those that the CLI would refuse."""
    from hotgp.cli import CliError, parse_sets

    out: dict[str, tuple[str, Any]] = {}
    errors: list[str] = []
    for key, value in table.items():
        try:
            item = f"{key}={_format_set(value)}"
            out[key] = (item, parse_sets([item])[key.replace("-", "_")])
        except TypeError as exc:
            errors.append(f"{key}: {exc}")
        except CliError as exc:
            errors.append(str(exc))
    return out, errors


def _dedupe(items: list[str]) -> list[str]:
    return list(dict.fromkeys(items))


def _errors(path: Path, errors: Sequence[str]) -> str:
    return f"study spec {path}:\n" + "\n".join(f"  - {e}" for e in errors)


# ---- places ----------------------------------------------------------------------------


def repo_root(start: Path) -> Path:
    """The git work tree holding ``start`` (the spec), else the current directory."""
    for folder in (start.resolve(), *start.resolve().parents):
        if (folder / ".git").exists():
            return folder
    return Path.cwd()


@dataclass(frozen=True)
class Places:
    """Where a study runs and where its committed results and report go."""

    study_dir: Path
    results_dir: Path
    report_dir: Path
    homes: Mapping[str, Places] = field(default_factory=dict)
    """The places of the studies whose runs this one borrows, by study name."""

    @classmethod
    def of(
        cls,
        study: Study,
        study_dir: str | Path | None = None,
        results_dir: str | Path | None = None,
        report_dir: str | Path | None = None,
    ) -> Places:
        """Given folders, else: ``runs/studies/<name>`` and ``docs/results/<name>`` in the
        repository, ``results/<name>`` beside the spec. A borrowed-from study's folders are
        its own defaults, or, where this study's are given, the ones beside them."""
        root = repo_root(study.path.parent)
        mine = cls(
            study_dir=Path(study_dir or root / "runs" / "studies" / study.name).resolve(),
            results_dir=Path(results_dir or study.path.parent / "results" / study.name).resolve(),
            report_dir=Path(report_dir or root / "docs" / "results" / study.name).resolve(),
        )

        def beside(given: str | Path | None, folder: Path, name: str) -> Path | None:
            return folder.parent / name if given else None

        homes = {
            h.name: Places.of(
                h,
                beside(study_dir, mine.study_dir, h.name),
                beside(results_dir, mine.results_dir, h.name),
                beside(report_dir, mine.report_dir, h.name),
            )
            for h in study.homes
        }
        return dataclasses.replace(mine, homes=homes)

    def _owner(self, run: Run) -> Places:
        return self.homes[run.home] if run.home else self

    def run_dir(self, run: Run) -> Path:
        """The run's working directory (checkpoints, logs, TensorBoard)."""
        return self._owner(run).study_dir / "runs" / run.run_id

    def result_dir(self, run: Run) -> Path:
        """Where the run's small files are committed."""
        return self._owner(run).results_dir / run.run_id


def is_finished(run_dir: Path) -> bool:
    """A run is finished once ``hotgp train`` has written its ``summary.json``."""
    return (run_dir / "summary.json").is_file()


def _finished_anywhere(run: Run, places: Places) -> bool:
    """Finished where it runs or in the committed results (another machine ran it)."""
    return is_finished(places.run_dir(run)) or is_finished(places.result_dir(run))


def _matches(run: Run, patterns: Sequence[str]) -> bool:
    return not patterns or any(fnmatch.fnmatchcase(run.run_id, p) for p in patterns)


# ---- commands --------------------------------------------------------------------------


@dataclass(frozen=True)
class Launch:
    """How runs are started: the interpreter, niceness and what every command gets."""

    endpoint: str | None = None
    zenoh_config: str | None = None
    torch_threads: int = 1
    nice: int = 0
    train_prefix: tuple[str, ...] = (sys.executable, "-m", "hotgp", "train")
    """The command before the run's arguments (tests put a stand-in here)."""


def train_command(run: Run, study: Study, run_dir: Path, launch: Launch) -> list[str]:
    """The ``hotgp train`` command line of ``run`` (resumes or skips what exists)."""
    cmd = ["nice", "-n", str(launch.nice)] if launch.nice else []
    cmd += [*launch.train_prefix, "--task", run.task, "--method", run.method]
    cmd += ["--seed", str(run.seed)]
    for item in run.sets:
        cmd += ["--set", item]
    for item in run.model_sets:
        cmd += ["--model-set", item]
    cmd += ["--run-dir", str(run_dir), "--model-name", run.model_name(study.name), "--resume"]
    cmd += ["--no-progress", "--torch-threads", str(launch.torch_threads)]
    if run.model_based and launch.endpoint:
        cmd += ["--endpoint", launch.endpoint]
    if run.model_based and launch.zenoh_config:
        cmd += ["--zenoh-config", str(Path(launch.zenoh_config).resolve())]
    return cmd


def shell_command(run: Run, study: Study, places: Places, launch: Launch) -> str:
    """One self-contained shell line for a scheduler: make the run dir, train, append log."""
    run_dir = places.run_dir(run)
    cmd = train_command(run, study, run_dir, launch)
    text = " ".join(shlex.quote(part) for part in cmd)
    needs_endpoint = run.model_based and not launch.endpoint and not launch.zenoh_config
    if needs_endpoint:
        text += f" --endpoint {ENDPOINT_PLACEHOLDER}"
    log = shlex.quote(str(run_dir / "train.log"))
    return f"mkdir -p {shlex.quote(str(run_dir))} && {text} >> {log} 2>&1"


# ---- committed results -----------------------------------------------------------------


def sync_results(study: Study, places: Places) -> int:
    """Copy every run's small files to the committed results folder; returns files copied.

    A run without ``summary.json`` is copied as it is (partial), except over a copy that
    has one or that got further: committed results never go back, so a rerun from scratch
    (or a failed start) leaves the committed copy alone until it passes it.
    """
    copied = 0
    for run in study.runs:
        src, dst = places.run_dir(run), places.result_dir(run)
        if not src.is_dir() or (is_finished(dst) and not is_finished(src)):
            continue
        if steps_done(run, src) < steps_done(run, dst):
            continue
        for name in SMALL_FILES:
            copied += _copy_if_changed(src / name, dst / name)
    return copied


def _copy_if_changed(src: Path, dst: Path) -> int:
    if not src.is_file():
        return 0
    data = src.read_bytes()
    if dst.is_file() and dst.read_bytes() == data:
        return 0
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(dst)
    return 1


# ---- progress --------------------------------------------------------------------------


def steps_done(run: Run, run_dir: Path) -> int:
    """Real steps a run has behind it, from its files (its last evaluation's step)."""
    if is_finished(run_dir):
        return run.real_steps
    path = run_dir / "metrics.csv"
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return 0
    if len(lines) < 2:
        return 0
    try:
        header = next(csv.reader([lines[0]]))
        last = next(csv.reader([lines[-1]]))
        step = int(float(last[header.index("step")]))
    except (ValueError, IndexError, StopIteration):
        return 0
    # Evaluations count steps after the initial exploration, which is done by step 0.
    return min(run.real_steps, run.exploration_steps + step)


def _duration(seconds: float) -> str:
    seconds = max(0, int(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


class ProgressLine:
    """One status line on a terminal (rewritten in place); elsewhere a line per change."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self.tty = stream.isatty()
        self._shown = ""
        self._key = ""

    def show(self, text: str, key: str) -> None:
        """Show ``text``; off a terminal only when ``key`` (the counts) changed."""
        if self.tty:
            pad = max(0, len(self._shown) - len(text))
            self.stream.write("\r" + text + " " * pad)
            self.stream.flush()
            self._shown = text
        elif key != self._key:
            print(text, file=self.stream, flush=True)
        self._key = key

    def message(self, text: str) -> None:
        """A permanent line above the status line."""
        if self.tty and self._shown:
            self.stream.write("\r" + " " * len(self._shown) + "\r")
        print(text, file=self.stream, flush=True)
        if self.tty and self._shown:
            self.stream.write(self._shown)
            self.stream.flush()

    def close(self) -> None:
        """End the status line."""
        if self.tty and self._shown:
            self.stream.write("\n")
            self.stream.flush()
        self._shown = ""


# ---- the pool --------------------------------------------------------------------------


@dataclass
class _Job:
    run: Run
    run_dir: Path
    proc: subprocess.Popen[bytes]
    log: IO[bytes]
    started: float
    steps_at_start: int


@dataclass
class Outcome:
    """What a study session did."""

    finished: list[str] = field(default_factory=list)
    """Run ids that finished in this session."""
    skipped: list[str] = field(default_factory=list)
    """Run ids that had finished before."""
    failed: list[tuple[str, int, Path]] = field(default_factory=list)
    """(run id, exit code, log path) of runs that exited with an error."""
    interrupted: list[str] = field(default_factory=list)
    """Run ids stopped by an interrupt (they resume next time)."""
    not_started: list[str] = field(default_factory=list)
    borrowed: list[str] = field(default_factory=list)
    """Run ids borrowed from another study that has not finished them (it runs them)."""


class _Stop(Exception):
    """SIGTERM reached the study: stop like Ctrl-C."""


@contextmanager
def _sigterm_stops() -> Iterator[None]:
    def handler(signum: int, frame: Any) -> None:
        raise _Stop

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _write_status(run_dir: Path, code: int, state: str, log: Path) -> None:
    path = run_dir / STATUS_FILE
    attempts = 0
    if path.is_file():
        try:
            attempts = int(json.loads(path.read_text()).get("attempts", 0))
        except (ValueError, AttributeError):
            attempts = 0
    status = {
        "state": state,
        "exit_code": code,
        "attempts": attempts + 1,
        "ended": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "log": str(log),
    }
    path.write_text(json.dumps(status, indent=2) + "\n")


class Pool:
    """Runs a study's unfinished runs ``jobs`` at a time and reports each as it ends."""

    def __init__(
        self, study: Study, places: Places, launch: Launch, jobs: int, stream: TextIO
    ) -> None:
        self.study, self.places, self.launch, self.jobs = study, places, launch, jobs
        self.progress = ProgressLine(stream)
        self.running: list[_Job] = []
        self.rate_steps = 0
        self.synced = time.monotonic()
        self.rate_seconds = 0.0

    def run(self, runs: Sequence[Run], outcome: Outcome) -> None:
        """Run ``runs`` to the end; on Ctrl-C or SIGTERM stop them and re-raise."""
        queue = list(runs)
        try:
            while queue or self.running:
                while queue and len(self.running) < self.jobs:
                    self._start(queue.pop(0))
                for job in [j for j in self.running if j.proc.poll() is not None]:
                    self._ended(job, outcome)
                if time.monotonic() - self.synced > SYNC_SECONDS:
                    for job in self.running:  # partial results, committed as they come
                        sync_results(_only(self.study, job.run), self.places)
                    self.synced = time.monotonic()
                self._show(queue, outcome)
                time.sleep(POLL_SECONDS)
        except (KeyboardInterrupt, _Stop) as exc:
            self.progress.message("study: interrupted; stopping the running runs ...")
            self._stop_all(outcome, signalled=isinstance(exc, KeyboardInterrupt))
            outcome.not_started += [r.run_id for r in queue]
            raise
        finally:
            self.progress.close()

    def _start(self, run: Run) -> None:
        run_dir = self.places.run_dir(run)
        run_dir.mkdir(parents=True, exist_ok=True)
        cmd = train_command(run, self.study, run_dir, self.launch)
        log = (run_dir / "train.log").open("ab")
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        log.write(f"==== hotgp study {self.study.name}: {stamp}\n$ {shlex.join(cmd)}\n".encode())
        log.flush()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        now = time.monotonic()
        self.running.append(_Job(run, run_dir, proc, log, now, steps_done(run, run_dir)))
        self.progress.message(f"started  {run.run_id}")

    def _retire(self, job: _Job) -> int:
        self.running.remove(job)
        job.log.close()
        code = job.proc.wait()
        self.rate_steps += max(0, steps_done(job.run, job.run_dir) - job.steps_at_start)
        self.rate_seconds += time.monotonic() - job.started
        return code

    def _ended(self, job: _Job, outcome: Outcome) -> None:
        code = self._retire(job)
        took = _duration(time.monotonic() - job.started)
        log = job.run_dir / "train.log"
        if code == 0 and is_finished(job.run_dir):
            _write_status(job.run_dir, code, "finished", log)
            outcome.finished.append(job.run.run_id)
            self.progress.message(f"finished {job.run.run_id} in {took}")
        elif code in INTERRUPTED_CODES:
            _write_status(job.run_dir, code, "interrupted", log)
            outcome.interrupted.append(job.run.run_id)
            self.progress.message(f"stopped  {job.run.run_id} (exit {code}) after {took}")
        else:
            # Exit 0 without summary.json is a broken contract: report it as a failure.
            _write_status(job.run_dir, code or 1, "failed", log)
            outcome.failed.append((job.run.run_id, code, log))
            self.progress.message(f"FAILED   {job.run.run_id} (exit {code}) after {took}: {log}")
        sync_results(_only(self.study, job.run), self.places)

    def _stop_all(self, outcome: Outcome, signalled: bool) -> None:
        """Stop every running run: SIGINT (a run's Ctrl-C, after which it exits cleanly),
        then SIGKILL after ``STOP_GRACE_SECONDS``. ``signalled``: the runs most likely got
        the SIGINT already (a terminal's Ctrl-C reaches the whole process group), so they
        get the grace period before a second one, which would cut their clean-up short."""
        if signalled:
            self._wait_running(STOP_GRACE_SECONDS)
        for job in self.running:
            if job.proc.poll() is None:
                job.proc.send_signal(signal.SIGINT)
        self._wait_running(STOP_GRACE_SECONDS)
        for job in list(self.running):
            if job.proc.poll() is None:
                job.proc.kill()
            code = self._retire(job)
            if code == 0 and is_finished(job.run_dir):
                _write_status(job.run_dir, code, "finished", job.run_dir / "train.log")
                outcome.finished.append(job.run.run_id)
            else:
                _write_status(job.run_dir, code, "interrupted", job.run_dir / "train.log")
                outcome.interrupted.append(job.run.run_id)
            sync_results(_only(self.study, job.run), self.places)

    def _wait_running(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while any(j.proc.poll() is None for j in self.running) and time.monotonic() < deadline:
            time.sleep(0.1)

    def _show(self, queue: Sequence[Run], outcome: Outcome) -> None:
        done = len(outcome.finished) + len(outcome.skipped)
        counts = (
            f"study {self.study.name}: {done} done, {len(self.running)} running, "
            f"{len(outcome.failed)} failed, {len(queue)} pending"
        )
        steps = self.rate_steps
        seconds = self.rate_seconds
        left = sum(r.real_steps for r in queue)
        now = time.monotonic()
        for job in self.running:
            current = steps_done(job.run, job.run_dir)
            steps += max(0, current - job.steps_at_start)
            seconds += now - job.started
            left += job.run.real_steps - current
        slots = min(self.jobs, len(self.running) + len(queue)) or 1
        eta = f"ETA {_duration(left * seconds / steps / slots)}" if steps > 0 else "ETA ?"
        self.progress.show(f"{counts}; {eta}", counts)


def _only(study: Study, run: Run) -> Study:
    return Study(study.name, study.description, study.path, (run,), study.jobs, study.budgets)


# ---- the command -----------------------------------------------------------------------


@contextmanager
def _server(
    args: argparse.Namespace, places: Places, needed: bool, stream: TextIO
) -> Iterator[str | None]:
    """The endpoint every run uses: the given one, or that of a hotgpd started here."""
    if args.endpoint or args.zenoh_config or not needed:
        yield args.endpoint
        return
    from hotgp.cli import CliError
    from hotgp.server import Hotgpd

    try:
        hotgpd = Hotgpd(args.hotgpd, data_dir=places.study_dir / "hotgpd-data")
    except FileNotFoundError as exc:
        raise CliError(str(exc)) from exc
    with hotgpd as server:
        print(f"study: hotgpd on {server.endpoint} (data: {server.data_dir})", file=stream)
        yield server.endpoint


def run_study(
    study: Study,
    places: Places,
    launch: Launch,
    *,
    jobs: int,
    only: Sequence[str] = (),
    server: Any = None,
    stream: TextIO = sys.stderr,
) -> Outcome:
    """Run every unfinished run of ``study`` (those matching ``only``) and sync results.

    ``server`` is a context manager yielding the endpoint (None: use ``launch.endpoint``).
    """
    selected = [r for r in study.own_runs if _matches(r, only)]
    outcome = Outcome()
    outcome.skipped = [r.run_id for r in selected if is_finished(places.run_dir(r))]
    todo = [r for r in selected if not is_finished(places.run_dir(r))]
    places.study_dir.mkdir(parents=True, exist_ok=True)
    print(
        f"study {study.name}: {len(selected)} runs ({len(outcome.skipped)} finished before, "
        f"{len(todo)} to run, {jobs} at a time) in {places.study_dir / 'runs'}",
        file=stream,
    )
    borrowed = [r for r in study.runs if r.home and _matches(r, only)]
    outcome.borrowed = [r.run_id for r in borrowed if not _finished_anywhere(r, places)]
    for home in study.homes:
        mine = [r for r in borrowed if r.home == home.name]
        pending = [r.run_id for r in mine if r.run_id in outcome.borrowed]
        if mine:
            print(
                f"study {study.name}: {len(mine)} runs borrowed from {home.name}, "
                f"{len(mine) - len(pending)} finished there"
                + (f"; `hotgp study {home.path}` runs the others" if pending else ""),
                file=stream,
            )
    if todo:
        serving = server if server is not None else _nullserver(launch.endpoint)
        with _sigterm_stops(), serving as endpoint:
            pool_launch = Launch(
                endpoint=endpoint,
                zenoh_config=launch.zenoh_config,
                torch_threads=launch.torch_threads,
                nice=launch.nice,
                train_prefix=launch.train_prefix,
            )
            Pool(study, places, pool_launch, jobs, stream).run(todo, outcome)
    sync_results(study, places)
    return outcome


@contextmanager
def _nullserver(endpoint: str | None) -> Iterator[str | None]:
    yield endpoint


def _print_outcome(outcome: Outcome, stream: TextIO) -> None:
    parts = [f"{len(outcome.finished)} finished now", f"{len(outcome.skipped)} before"]
    if outcome.interrupted:
        parts.append(f"{len(outcome.interrupted)} stopped (they resume next time)")
    if outcome.not_started:
        parts.append(f"{len(outcome.not_started)} not started")
    if outcome.borrowed:
        parts.append(f"{len(outcome.borrowed)} borrowed and not finished by their study")
    print("study: " + ", ".join(parts) + f", {len(outcome.failed)} failed", file=stream)
    for run_id, code, log in outcome.failed:
        print(f"  failed: {run_id} (exit {code}); log: {log}", file=stream)


def cmd_study(args: argparse.Namespace) -> int:
    """``hotgp study``: validate the spec, then print commands, report, or run."""
    from hotgp.cli import CliError

    try:
        study = load_study(args.spec)
    except SpecError as exc:
        raise CliError(str(exc)) from exc
    if args.jobs is not None and args.jobs < 1:
        raise CliError("--jobs must be >= 1")
    places = Places.of(study, args.study_dir, args.results_dir, args.report_dir)
    launch = Launch(
        endpoint=args.endpoint,
        zenoh_config=args.zenoh_config,
        torch_threads=args.torch_threads,
        nice=args.nice,
    )
    selected = [r for r in study.own_runs if _matches(r, args.only)]
    if args.only and not any(_matches(r, args.only) for r in study.runs):
        raise CliError(f"--only {args.only} matches none of the runs, e.g. {study.runs[0].run_id}")
    if args.print_commands:
        todo = [r for r in selected if not is_finished(places.run_dir(r))]
        if any(r.model_based for r in todo) and not (args.endpoint or args.zenoh_config):
            print(
                "study: no --endpoint given: the commands read the hotgpd locator from "
                "$HOTGP_ENDPOINT (start one hotgpd that every run reaches, e.g. "
                f"`hotgpd --listen tcp/0.0.0.0:7447 --data-dir {places.study_dir / 'hotgpd-data'}`)",
                file=sys.stderr,
            )
        for run in todo:
            print(shell_command(run, study, places, launch))
        print(
            f"study: {len(todo)} unfinished of {len(selected)} runs; each command resumes "
            "its run and skips it once finished",
            file=sys.stderr,
        )
        for home in study.homes:
            pending = [
                r
                for r in study.runs
                if r.home == home.name
                and _matches(r, args.only)
                and not _finished_anywhere(r, places)
            ]
            if pending:
                print(
                    f"study: {len(pending)} unfinished runs are borrowed from {home.name}; "
                    f"`hotgp study {home.path} --print-commands` lists them",
                    file=sys.stderr,
                )
        return 0
    if args.report:
        return _report(study, places)
    needed = any(r.model_based and not is_finished(places.run_dir(r)) for r in selected)
    try:
        outcome = run_study(
            study,
            places,
            launch,
            jobs=args.jobs or study.jobs,
            only=args.only,
            server=_server(args, places, needed, sys.stderr),
        )
    except (KeyboardInterrupt, _Stop):
        sync_results(study, places)
        print(f"study: interrupted; run it again to resume (results: {places.results_dir})")
        return 130
    _print_outcome(outcome, sys.stderr)
    code = _report(study, places)
    return 1 if outcome.failed else code


def _report(study: Study, places: Places) -> int:
    from hotgp.report import write_report

    sync_results(study, places)
    text = write_report(study, places)
    print(text)
    print(f"report: {places.report_dir}; committed results: {places.results_dir}")
    return 0


def add_study_parser(sub: Any) -> None:
    """Add ``hotgp study`` to the CLI's subparsers."""
    p = sub.add_parser(
        "study",
        help="run a study spec (tasks × methods × seeds) against one hotgpd; resumable",
        description="Run a study spec (tasks × methods × seeds × overrides) N runs at a "
        "time against one hotgpd, resuming what is unfinished; or print one command per "
        "run for a scheduler; or write its report.",
        epilog=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("spec", type=Path, help="the study's TOML spec, e.g. studies/smoke.toml")
    p.add_argument("--study-dir", help="where runs live (default: runs/studies/<name>)")
    p.add_argument(
        "--results-dir", help="committed small files (default: results/<name> beside the spec)"
    )
    p.add_argument("--report-dir", help="figures and tables (default: docs/results/<name>)")
    p.add_argument("--jobs", type=int, help="runs at a time (default: the spec's jobs)")
    server = p.add_mutually_exclusive_group()
    server.add_argument("--endpoint", help="hotgpd's Zenoh locator (default: start one)")
    server.add_argument("--hotgpd", help="hotgpd binary to start (default: $HOTGPD or target)")
    p.add_argument("--zenoh-config", help="Zenoh config file for every run (router setups)")
    p.add_argument(
        "--print-commands",
        action="store_true",
        help="print one shell command per unfinished run (for Slurm, Ray, GNU parallel)",
    )
    p.add_argument(
        "--report", action="store_true", help="write the figures and tables now; start nothing"
    )
    p.add_argument(
        "--only",
        action="append",
        default=[],
        metavar="PATTERN",
        help="only runs whose id (<task>/<method>[-<variant>]/seed<S>) matches this glob",
    )
    p.add_argument("--nice", type=int, default=0, help="niceness of every run (default 0)")
    p.add_argument("--torch-threads", type=int, default=1)
    p.set_defaults(func=cmd_study)
