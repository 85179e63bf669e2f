"""Load and soak of one hotgpd (issue 19, item 5): many worker processes, each with its own
models, mixing creates, pushes, fits, rollouts, status and deletes until a deadline.

Every reply is checked against what its worker knows, since only that worker ever writes
its models:

* a create answers ``created`` with the worker's dims and no transitions;
* a push ack counts exactly the batch's rows, the model's total is the worker's running
  count, and its version is the last one the worker saw fitted;
* a fit answers the next version (previous + 1) over exactly the rows pushed;
* a rollout answers its row count and dims (the client checks the shapes), the model's
  current version, finite values, and the ``mean`` rule at a fixed probe is bit-identical
  at one version (a crossed reply of another model of the same dims would differ);
* a status names the model, its dims, the pushed count and the current version;
* a delete counts the rows pushed since the create;
* a rollout before the first fit is NOT_FITTED, a status after a delete UNKNOWN_MODEL.

Every worker uses its own dims (``dims_of``), so a reply crossed between workers of
different dims fails the shape checks. Anything else (another error code, no reply within
the timeout, a reply of the wrong shape) is a *violation*. The data of each model is
bounded (it is deleted past ``MAX_ROWS`` and created again), so the server's memory
should stop growing once every model has gone through a cycle.

:func:`run_soak` drives the workers and samples the server's VmRSS; :func:`windows` cuts
the latencies into time windows (p50/p99 per op) and :func:`summarize` totals them.
``bench/soak.py`` is the command line; ``tests/test_service_soak.py`` runs a short one.
"""

from __future__ import annotations

import multiprocessing
import time
from collections import Counter
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

OPS = ("create", "push", "fit", "rollout", "status", "delete")
WEIGHTS = {"push": 0.32, "rollout": 0.36, "status": 0.2, "fit": 0.08, "delete": 0.005}
"""Relative frequency of each op a worker draws. A create follows every delete, a model
past ``MAX_ROWS`` is deleted, and a rollout of an unfitted model with enough rows is a fit
instead (so most deletes come from the size bound, and the data cycles)."""
MODELS_PER_WORKER = 2
MAX_ROWS = 1500
"""A model past this many transitions is deleted (and created again): bounded data."""
MIN_FIT_ROWS = 20
PUSH_ROWS = (5, 60)
ROLLOUT_ROWS = (1, 128)
PROBE_SHARE = 0.25
"""Share of rollouts that repeat the model's fixed probe under ``mean``."""
ROLLOUT_RULES = ("mean", "sample", "hot_gp", "optimistic_independent")
CONFIG: dict[str, Any] = {
    "mlp": {"hidden": 16, "layers": 2, "max_epochs": 15, "patience": 3},
    "gp": {"num_inducing": 8, "max_epochs": 15, "min_epochs": 3, "noise_rank": 1},
    "gp_subsample": 100,
    "seed": 0,
}
"""A model that fits in well under a second on 1500 transitions on an idle core."""
REQUEST_TIMEOUT_S = 120.0
"""Generous: 16 workers share 2 cores with the server; a late reply is slow, not lost."""
FIT_TIMEOUT_S = 600.0
START_DELAY_S = 8.0
"""Workers start their load together, this long after the pool is created (imports)."""

FloatArray = NDArray[np.float64]


def dims_of(worker: int) -> tuple[int, int]:
    """(state_dim, action_dim) of a worker's models: neighbours differ in both."""
    return 2 + worker % 4, 1 + worker % 3


@dataclass(frozen=True)
class WorkerSpec:
    index: int
    endpoint: str
    key_prefix: str
    start_at: float
    """``time.monotonic()`` at which to start (system-wide clock, shared by processes)."""
    stop_at: float
    seed: int


@dataclass
class WorkerResult:
    index: int
    samples: list[tuple[float, str, float]] = field(default_factory=list)
    """(seconds since start_at at the reply, op, latency in seconds), one per request."""
    expected_errors: Counter[str] = field(default_factory=Counter)
    """Error replies the worker asked for (NOT_FITTED, UNKNOWN_MODEL), by code."""
    violations: list[str] = field(default_factory=list)
    """Replies that did not match their request, lost replies, unexpected errors."""
    final: dict[str, tuple[int, int] | None] = field(default_factory=dict)
    """Per model at the end, (transitions, version), or None when it was deleted."""


@dataclass
class _ModelState:
    name: str
    exists: bool = False
    rows: int = 0
    version: int = 0
    probe: tuple[FloatArray, FloatArray] | None = None
    probe_reply: dict[int, bytes] = field(default_factory=dict)
    """Bytes of the ``mean`` rollout at the probe, per version."""


def _transitions(
    rng: np.random.Generator, n: int, d: int, m: int
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    s = rng.uniform(-1.0, 1.0, (n, d))
    a = rng.uniform(-1.0, 1.0, (n, m))
    delta = 0.1 * np.tanh(np.sin(2.0 * s) + a.sum(axis=1, keepdims=True))
    s_next = s + delta + 0.01 * rng.standard_normal((n, d))
    r = np.sin(s[:, 0]) - 0.5 * np.sum(a**2, axis=1) + 0.01 * rng.standard_normal(n)
    return s, a, s_next, r


def run_worker(spec: WorkerSpec) -> WorkerResult:
    """One worker's loop (runs in its own process); never raises for a server's reply."""
    from hotgp import Client, HotGpError

    out = WorkerResult(spec.index)
    rng = np.random.default_rng(spec.seed)
    d, m = dims_of(spec.index)
    ops = list(WEIGHTS)
    p = np.array([WEIGHTS[o] for o in ops])
    p = p / p.sum()
    models = [_ModelState(f"soak-w{spec.index:02d}-m{k}") for k in range(MODELS_PER_WORKER)]
    clients = {
        st.name: Client(
            st.name,
            endpoint=spec.endpoint,
            key_prefix=spec.key_prefix,
            timeout=REQUEST_TIMEOUT_S,
            fit_timeout=FIT_TIMEOUT_S,
        )
        for st in models
    }

    def bad(st: _ModelState, op: str, what: str) -> None:
        out.violations.append(f"worker {spec.index} {st.name} {op}: {what}")

    def expect_code(st: _ModelState, op: str, code: str, fn: Any, *args: Any, **kw: Any) -> None:
        t0 = time.monotonic()
        try:
            fn(*args, **kw)
        except HotGpError as exc:
            out.samples.append((time.monotonic() - spec.start_at, op, time.monotonic() - t0))
            if exc.code == code:
                out.expected_errors[code] += 1
            else:
                bad(st, op, f"expected {code}, got {exc.code}: {exc.message}")
            return
        bad(st, op, f"expected {code}, got a result")

    try:
        while time.monotonic() < spec.start_at:
            time.sleep(0.01)
        while time.monotonic() < spec.stop_at:
            st = models[int(rng.integers(len(models)))]
            client = clients[st.name]
            op = "create" if not st.exists else str(rng.choice(ops, p=p))
            if st.exists and st.rows >= MAX_ROWS:
                op = "delete"
            if not st.exists and rng.random() < 0.1:
                # Before the create: a status of a model that is not there.
                expect_code(st, "status", "UNKNOWN_MODEL", client.status)
                continue
            if op == "rollout" and st.version == 0 and st.rows >= MIN_FIT_ROWS:
                op = "fit"
            if op == "rollout" and st.version == 0:
                s, a, _, _ = _transitions(rng, 3, d, m)
                expect_code(st, "rollout", "NOT_FITTED", client.rollout, s, a, "mean")
                continue
            if op == "fit" and st.rows < MIN_FIT_ROWS:
                op = "push"
            t0 = time.monotonic()
            try:
                _one_op(op, st, client, rng, d, m, bad)
            except HotGpError as exc:
                bad(st, op, f"{exc.code}: {exc.message}")
            out.samples.append((time.monotonic() - spec.start_at, op, time.monotonic() - t0))
    except Exception as exc:  # noqa: BLE001 (a bug in the worker: report it, never hang)
        out.violations.append(f"worker {spec.index} crashed: {type(exc).__name__}: {exc}")
    finally:
        for c in clients.values():
            c.close()
    out.final = {st.name: (st.rows, st.version) if st.exists else None for st in models}
    return out


def _one_op(
    op: str,
    st: _ModelState,
    client: Any,
    rng: np.random.Generator,
    d: int,
    m: int,
    bad: Any,
) -> None:
    """One request of ``op`` on ``st`` and the checks of its reply (updates ``st``)."""
    if op == "create":
        status = client.create(d, m, config=CONFIG)
        if not status.created:
            bad(st, op, "created=False for a model this worker had deleted or never made")
        if (status.state_dim, status.action_dim) != (d, m) or status.num_transitions != 0:
            bad(
                st,
                op,
                f"dims {status.state_dim}x{status.action_dim}, {status.num_transitions} rows",
            )
        st.exists, st.rows, st.version, st.probe_reply = True, 0, 0, {}
        st.probe = _transitions(rng, 5 + int(rng.integers(20)), d, m)[:2]
    elif op == "push":
        n = int(rng.integers(*PUSH_ROWS))
        ack = client.push_transitions(*_transitions(rng, n, d, m))
        want = (n, st.rows + n, st.rows + n, False, st.version)
        got = (ack.accepted, ack.num_transitions, ack.num_received, ack.created, ack.version)
        if got != want:
            bad(st, op, f"ack (accepted, total, received, created, version) {got} != {want}")
        st.rows += n
    elif op == "fit":
        report = client.fit()
        if (report.version, report.num_transitions) != (st.version + 1, st.rows):
            bad(
                st,
                op,
                f"report version {report.version} over {report.num_transitions} rows, "
                f"expected {st.version + 1} over {st.rows}",
            )
        st.version = max(st.version, report.version)
    elif op == "rollout":
        assert st.probe is not None
        if rng.random() < PROBE_SHARE:
            # The mean rule is deterministic: one version, one answer at the probe.
            r = client.rollout(*st.probe, "mean")
            n = st.probe[0].shape[0]
            key = r.next_states.tobytes() + r.rewards.tobytes()
            if st.probe_reply.setdefault(r.version, key) != key:
                bad(st, op, f"the mean rollout at the probe changed within version {r.version}")
        else:
            n = int(rng.integers(*ROLLOUT_ROWS))
            rule = str(rng.choice(ROLLOUT_RULES))
            s, a, _, _ = _transitions(rng, n, d, m)
            pred = bool(rng.random() < 0.3)
            seed = int(rng.integers(2**31))
            r = client.rollout(s, a, rule, seed=seed, return_prediction=pred)
        if r.version != st.version:
            bad(st, op, f"served version {r.version}, current is {st.version}")
        if not (np.all(np.isfinite(r.next_states)) and np.all(np.isfinite(r.rewards))):
            bad(st, op, "non-finite values")
        if r.next_states.shape != (n, d) or r.rewards.shape != (n,):
            bad(st, op, f"shapes {r.next_states.shape}, {r.rewards.shape} for {n} x {d}")
    elif op == "status":
        status = client.status()
        seen = (status.model, status.state_dim, status.action_dim, status.num_transitions)
        expected = (st.name, d, m, st.rows)
        if seen != expected or status.version != st.version or status.num_received != st.rows:
            bad(
                st,
                op,
                f"(model, d, m, rows) {seen} version {status.version} received "
                f"{status.num_received}, expected {expected} version {st.version}",
            )
    elif op == "delete":
        removed = client.delete()
        if removed != st.rows:
            bad(st, op, f"removed {removed}, pushed {st.rows}")
        st.exists, st.rows, st.version = False, 0, 0
    else:
        raise ValueError(f"unknown op {op}")


def rss_mib(pid: int) -> float | None:
    """VmRSS of ``pid`` in MiB from ``/proc/<pid>/status``; None once it has exited."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return None


@dataclass
class SoakResult:
    seconds: float
    workers: int
    results: list[WorkerResult]
    rss: list[tuple[float, float]]
    """(seconds since the start, VmRSS MiB) of the server."""
    violations: list[str]
    """Every worker's violations, plus workers that did not finish."""

    @property
    def samples(self) -> list[tuple[float, str, float]]:
        return [s for r in self.results for s in r.samples]


def run_soak(
    endpoint: str,
    pid: int,
    seconds: float,
    *,
    workers: int = 16,
    key_prefix: str = "hotgp",
    seed: int = 0,
    rss_every_s: float = 1.0,
) -> SoakResult:
    """Run ``workers`` worker processes against ``endpoint`` for ``seconds`` (after a
    common start), sampling the VmRSS of the server process ``pid`` meanwhile.

    Bounded: workers stop issuing requests at the deadline; one still waiting for a reply
    ``FIT_TIMEOUT_S`` later is reported as a violation and its process is terminated.
    """
    ctx = multiprocessing.get_context("spawn")
    start_at = time.monotonic() + START_DELAY_S
    stop_at = start_at + seconds
    specs = [
        WorkerSpec(i, endpoint, key_prefix, start_at, stop_at, seed * 1000 + i)
        for i in range(workers)
    ]
    rss: list[tuple[float, float]] = []
    violations: list[str] = []
    results: list[WorkerResult] = []
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
    try:
        futures = [pool.submit(run_worker, s) for s in specs]
        hard_stop = stop_at + FIT_TIMEOUT_S + 30.0
        next_rss = time.monotonic()
        while time.monotonic() < hard_stop:
            _, pending = wait(futures, timeout=0.2)
            now = time.monotonic()
            if now >= next_rss:
                value = rss_mib(pid)
                if value is None:
                    violations.append(f"the server (pid {pid}) exited during the soak")
                    break
                rss.append((now - start_at, value))
                next_rss += rss_every_s
            if not pending:
                break
        for spec, fut in zip(specs, futures, strict=True):
            if fut.done() and fut.exception() is None:
                results.append(fut.result())
            elif fut.done():
                violations.append(f"worker {spec.index} failed: {fut.exception()!r}")
            else:
                violations.append(f"worker {spec.index} did not finish (a reply never came)")
    finally:
        for proc in list(getattr(pool, "_processes", {}).values()):
            if proc.is_alive():
                proc.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
    for r in results:
        violations.extend(r.violations)
    return SoakResult(seconds, workers, results, rss, violations)


@dataclass(frozen=True)
class Window:
    start_s: float
    end_s: float
    op: str
    count: int
    p50_ms: float
    p99_ms: float
    rss_mib: float


def windows(result: SoakResult, window_s: float) -> list[Window]:
    """Per time window (by reply time) and op: requests, p50 and p99 latency, and the
    server's VmRSS at the window's end (its last sample in the window)."""
    out: list[Window] = []
    n = max(1, int(np.ceil(result.seconds / window_s)))
    samples = result.samples
    for w in range(n):
        lo, hi = w * window_s, (w + 1) * window_s
        in_rss = [v for t, v in result.rss if lo <= t < hi]
        rss = in_rss[-1] if in_rss else float("nan")
        for op in OPS:
            lat = [x for t, o, x in samples if o == op and lo <= t < hi]
            if not lat:
                continue
            q = np.percentile(np.array(lat) * 1e3, [50.0, 99.0])
            out.append(Window(lo, hi, op, len(lat), float(q[0]), float(q[1]), rss))
    return out


def summarize(result: SoakResult) -> dict[str, Any]:
    """Requests, p50 and p99 per op over the whole run, expected error replies, RSS at
    the start, the middle and the end, and the violations."""
    by_op: dict[str, Any] = {}
    samples = result.samples
    for op in OPS:
        lat = np.array([x for _, o, x in samples if o == op]) * 1e3
        if lat.size:
            p50, p99 = np.percentile(lat, [50.0, 99.0])
            by_op[op] = {"requests": int(lat.size), "p50_ms": float(p50), "p99_ms": float(p99)}
    expected: Counter[str] = Counter()
    for r in result.results:
        expected.update(r.expected_errors)
    in_run = [(t, v) for t, v in result.rss if 0.0 <= t <= result.seconds]
    rss = {
        "start_mib": in_run[0][1] if in_run else None,
        "middle_mib": in_run[len(in_run) // 2][1] if in_run else None,
        "end_mib": in_run[-1][1] if in_run else None,
        "max_mib": max((v for _, v in in_run), default=None),
    }
    return {
        "seconds": result.seconds,
        "workers": result.workers,
        "requests": sum(v["requests"] for v in by_op.values()),
        "ops": by_op,
        "expected_error_replies": dict(expected),
        "rss": rss,
        "violations": list(result.violations),
    }


def write_csv(path: Path, rows: Sequence[Window]) -> None:
    lines = ["window_start_s,window_end_s,op,requests,p50_ms,p99_ms,rss_mib"]
    lines += [
        f"{w.start_s:.1f},{w.end_s:.1f},{w.op},{w.count},{w.p50_ms:.3f},{w.p99_ms:.3f},"
        f"{w.rss_mib:.1f}"
        for w in rows
    ]
    path.write_text("\n".join(lines) + "\n")


def plot(path: Path, result: SoakResult, rows: Sequence[Window]) -> None:
    """p50 (solid) and p99 (dashed) latency per op per window, and the server's RSS."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_lat, ax_rss) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for i, op in enumerate(OPS):
        pts = [w for w in rows if w.op == op]
        if not pts:
            continue
        mid = [(w.start_s + w.end_s) / 2 for w in pts]
        color = f"C{i}"
        ax_lat.plot(mid, [w.p50_ms for w in pts], "-", color=color, label=f"{op} p50")
        ax_lat.plot(mid, [w.p99_ms for w in pts], "--", color=color, label=f"{op} p99")
    ax_lat.set_yscale("log")
    ax_lat.set_ylabel("latency (ms)")
    ax_lat.legend(ncol=3, fontsize="small")
    ax_lat.set_title(f"hotgpd soak: {result.workers} workers, {result.seconds:.0f} s")
    ax_rss.plot([t for t, _ in result.rss], [v for _, v in result.rss], color="k")
    ax_rss.set_ylabel("hotgpd VmRSS (MiB)")
    ax_rss.set_xlabel("seconds since the start")
    ax_rss.set_ylim(bottom=0)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
