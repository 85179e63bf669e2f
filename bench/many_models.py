"""hotgpd's start time and memory with many stored models (issue 19, item 2).

    .venv/bin/python bench/many_models.py [--models 200] [--rows 300] [--out FILE]

What it does, in one run (these machines are noisy, so the baseline is measured with it):

1. on a fresh data dir, creates ``--models`` small models (d = 3, m = 2, a small MLP and
   GP), pushes ``--rows`` synthetic transitions to each and fits each (two fits at a
   time, the server's default ``max_concurrent_fits``), then stops hotgpd;
2. ``--rounds`` times, alternating: starts hotgpd on an empty data dir (the baseline) and
   on the full one, and measures, from the spawn of the process:
   * ``ready_s``: until its health queryable answers (it serves);
   * ``first_status_s``: until the first status reply of one stored model (models are
     loaded lazily, so this includes loading that one model from SQLite);
   * ``rss_ready_mib``: VmRSS (``/proc/<pid>/status``) once it serves;
   * on the full dir only, ``rss_all_loaded_mib`` after a status of every model (each
     one loaded) and ``rss_after_unload_mib`` after the idle sweep unloaded them again
     (``--idle-unload-secs 1``; memory the allocator keeps is not returned to the OS);
3. prints the medians over rounds and the full-to-empty ratios, and writes everything to
   ``--out`` as JSON.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import statistics
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from hotgp import HotGpError, NoServerError
from hotgp.server import Hotgpd

STATE_DIM, ACTION_DIM = 3, 2
CONFIG: dict[str, Any] = {
    "mlp": {"hidden": 32, "layers": 2, "max_epochs": 20, "patience": 5},
    "gp": {"num_inducing": 16, "max_epochs": 20, "min_epochs": 5, "noise_rank": 1},
    "gp_subsample": 200,
    "seed": 0,
}
"""A model that fits in well under a second on a few hundred transitions."""
FIT_WORKERS = 2
IDLE_UNLOAD_SECS = 1
POLL_S = 0.01


def name_of(i: int) -> str:
    return f"m{i:04d}"


def synthetic(n: int, seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1.0, 1.0, (n, STATE_DIM))
    a = rng.uniform(-1.0, 1.0, (n, ACTION_DIM))
    s2 = s + 0.1 * np.sin(s + a.sum(axis=1, keepdims=True))
    r = -np.sum(s**2, axis=1)
    return s, a, s2, r


def rss_mib(pid: int) -> float:
    """VmRSS of ``pid`` in MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


def populate(binary: str | None, data_dir: Path, models: int, rows: int) -> dict[str, Any]:
    """Create, fill and fit ``models`` models in ``data_dir``."""
    started = time.monotonic()
    with Hotgpd(binary, data_dir=data_dir, log="warn") as server:

        def one(i: int) -> int:
            with server.client(name_of(i), timeout=60.0, fit_timeout=300.0) as client:
                client.create(STATE_DIM, ACTION_DIM, config=CONFIG)
                client.push_transitions(*synthetic(rows, seed=i))
                return client.fit().version

        with ThreadPoolExecutor(FIT_WORKERS) as pool:
            versions = list(pool.map(one, range(models)))
        assert all(v == 1 for v in versions), versions
        assert server.pid is not None
        rss_built = rss_mib(server.pid)
    db = data_dir / "hotgpd.sqlite3"
    return {
        "seconds": time.monotonic() - started,
        "rss_after_building_mib": rss_built,
        "database_mib": db.stat().st_size / 2**20,
    }


def first_status(server: Hotgpd, model: str, deadline: float) -> None:
    """Polls until ``model``'s status answers (UNKNOWN_MODEL counts: the server serves)."""
    while True:
        try:
            with server.client(model, timeout=2.0) as client, contextlib.suppress(HotGpError):
                client.status()  # an error reply (UNKNOWN_MODEL) is an answer too
            return
        except NoServerError:
            if time.monotonic() > deadline:
                raise
            time.sleep(POLL_S)


def measure(binary: str | None, data_dir: Path, models: int) -> dict[str, Any]:
    """One start on ``data_dir`` (``models`` stored models, 0 for the baseline)."""
    server = Hotgpd(
        binary,
        data_dir=data_dir,
        log="warn",
        extra_args=["--idle-unload-secs", str(IDLE_UNLOAD_SECS)],
    )
    spawned = time.monotonic()
    server.start()  # returns once the health queryable answers
    ready = time.monotonic() - spawned
    try:
        assert server.pid is not None
        rss_ready = rss_mib(server.pid)
        first_status(server, name_of(0), spawned + 60.0)
        out: dict[str, Any] = {
            "ready_s": ready,
            "first_status_s": time.monotonic() - spawned,
            "rss_ready_mib": rss_ready,
        }
        if models:
            with server.client(name_of(0)) as client:
                listed = client.list_models()
                assert len(listed) == models, len(listed)
                assert sum(m.loaded for m in listed) <= 1, "lazy load: at most one loaded"
                for i in range(models):
                    with server.client(name_of(i)) as c:
                        assert c.status().version == 1
                out["rss_all_loaded_mib"] = rss_mib(server.pid)
                deadline = time.monotonic() + 30.0
                while any(m.loaded for m in client.list_models()):
                    if time.monotonic() > deadline:
                        raise RuntimeError("the idle sweep did not unload the models")
                    time.sleep(0.2)
                out["rss_after_unload_mib"] = rss_mib(server.pid)
        return out
    finally:
        server.cleanup()


def median(rounds: list[dict[str, Any]], key: str) -> float:
    return statistics.median(r[key] for r in rounds)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--hotgpd", help="the binary (default: $HOTGPD, then target/release)")
    p.add_argument("--models", type=int, default=200)
    p.add_argument("--rows", type=int, default=300, help="transitions per model")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--out", type=Path, help="write the results as JSON")
    args = p.parse_args()

    with tempfile.TemporaryDirectory(prefix="many-models-") as tmp:
        full, empty = Path(tmp) / "full", Path(tmp) / "empty"
        print(f"building {args.models} models x {args.rows} transitions, each fitted ...")
        built = populate(args.hotgpd, full, args.models, args.rows)
        print(
            f"  {built['seconds']:.0f} s, database {built['database_mib']:.1f} MiB, "
            f"RSS after building {built['rss_after_building_mib']:.0f} MiB"
        )
        base_rounds, full_rounds = [], []
        for r in range(args.rounds):
            empty.mkdir(exist_ok=True)
            base_rounds.append(measure(args.hotgpd, empty, 0))
            full_rounds.append(measure(args.hotgpd, full, args.models))
            b, f = base_rounds[-1], full_rounds[-1]
            print(
                f"round {r}: ready {b['ready_s']:.3f} / {f['ready_s']:.3f} s, first status "
                f"{b['first_status_s']:.3f} / {f['first_status_s']:.3f} s, RSS "
                f"{b['rss_ready_mib']:.0f} / {f['rss_ready_mib']:.0f} MiB (empty / full)"
            )

    summary: dict[str, Any] = {"models": args.models, "rows_per_model": args.rows}
    for key in ("ready_s", "first_status_s", "rss_ready_mib"):
        summary[f"empty_{key}"] = median(base_rounds, key)
        summary[f"full_{key}"] = median(full_rounds, key)
        summary[f"ratio_{key}"] = summary[f"full_{key}"] / summary[f"empty_{key}"]
    for key in ("rss_all_loaded_mib", "rss_after_unload_mib"):
        summary[f"full_{key}"] = median(full_rounds, key)
    print(f"\nmedians over {args.rounds} rounds ({args.models} models vs an empty data dir):")
    print(
        f"  ready (health answers)     {summary['empty_ready_s']:.3f} s vs "
        f"{summary['full_ready_s']:.3f} s  (x{summary['ratio_ready_s']:.2f})"
    )
    print(
        f"  first status reply         {summary['empty_first_status_s']:.3f} s vs "
        f"{summary['full_first_status_s']:.3f} s  (x{summary['ratio_first_status_s']:.2f})"
    )
    print(
        f"  RSS once serving           {summary['empty_rss_ready_mib']:.1f} MiB vs "
        f"{summary['full_rss_ready_mib']:.1f} MiB  (x{summary['ratio_rss_ready_mib']:.2f})"
    )
    print(f"  RSS, every model loaded    {summary['full_rss_all_loaded_mib']:.1f} MiB")
    print(f"  RSS, after the idle sweep  {summary['full_rss_after_unload_mib']:.1f} MiB")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        record = {
            "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "machine": platform.processor() or platform.machine(),
            "build": built,
            "summary": summary,
            "empty_rounds": base_rounds,
            "full_rounds": full_rounds,
        }
        args.out.write_text(json.dumps(record, indent=2) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
