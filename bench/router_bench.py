"""Rollout throughput and latency through a zenohd router vs a direct connection.

One hotgpd (peer mode) listens on a loopback port of its own and is also connected to a
zenohd router (``make zenohd``) on another; both paths reach the same daemon and model:

* direct: workers are Zenoh clients of hotgpd's own listener;
* router: workers are Zenoh clients of zenohd, which forwards to hotgpd.

Throughput: W worker processes (1, 2, 4) call ``rollout`` on batches of ``--rows`` rows
for ``--seconds`` each round; rounds alternate direct/router so both see the same machine
load, and the median round is reported with the router/direct ratio. Latency: one worker,
one-row rollouts back to back, p50/p99 per path and the difference (the router's added
latency). Plain TCP on both paths (TLS costs the same on either).

    .venv/bin/python bench/router_bench.py --out runs/bench_router.json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from hotgp import Client
from hotgp.server import Hotgpd, Zenohd, free_port

STATE_DIM, ACTION_DIM = 6, 2
MODEL_CONFIG: dict[str, Any] = {
    "mlp": {"hidden": 64, "layers": 2, "max_epochs": 30},
    "gp": {"num_inducing": 32, "max_epochs": 30, "min_epochs": 5, "noise_rank": 1},
    "gp_subsample": 300,
    "seed": 0,
}


def client_conf(path: Path, endpoint: str) -> Path:
    path.write_text(
        json.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": [endpoint]},
                "listen": {"endpoints": []},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )
    return path


def data(n: int, seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1, 1, (n, STATE_DIM))
    a = rng.uniform(-1, 1, (n, ACTION_DIM))
    s2 = s + 0.1 * np.tanh(s[:, ::-1] + a.sum(axis=1, keepdims=True))
    r = np.sin(s[:, 0]) - 0.5 * (a**2).sum(axis=1)
    return s, a, s2, r


def worker(conf: str, model: str, rows: int, start_at: float, seconds: float, seed: int) -> int:
    """Rollout calls completed in [start_at, start_at + seconds)."""
    s, a, _, _ = data(rows, seed)
    with Client(model, zenoh_config=conf, timeout=30.0) as client:
        client.rollout(s, a, "hot_gp", seed=seed)  # warm: session, routes, dims
        while time.time() < start_at:
            time.sleep(0.001)
        calls, i = 0, 0
        end = start_at + seconds
        while time.time() < end:
            client.rollout(s, a, "hot_gp", seed=seed + i)
            calls += 1
            i += 1
    return calls


def throughput(conf: Path, model: str, workers: int, rows: int, seconds: float) -> float:
    """Rows per second over ``workers`` processes."""
    ctx = mp.get_context("spawn")
    start_at = time.time() + 3.0  # time for every process to import and connect
    with ctx.Pool(workers) as pool:
        args = [(str(conf), model, rows, start_at, seconds, 100 * k) for k in range(workers)]
        calls = pool.starmap(worker, args)
    return sum(calls) * rows / seconds


def latencies(conf: Path, model: str, calls: int) -> list[float]:
    s, a, _, _ = data(1, 7)
    out = []
    with Client(model, zenoh_config=conf, timeout=30.0) as client:
        for _ in range(20):
            client.rollout(s, a, "mean")
        for i in range(calls):
            t0 = time.perf_counter()
            client.rollout(s, a, "mean", seed=i)
            out.append(time.perf_counter() - t0)
    return out


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--rows", type=int, default=256, help="rows per rollout call")
    p.add_argument("--seconds", type=float, default=3.0, help="per throughput round")
    p.add_argument("--rounds", type=int, default=3, help="direct/router pairs per W")
    p.add_argument("--latency-calls", type=int, default=400)
    p.add_argument("--hotgpd", help="hotgpd binary (default: $HOTGPD or target/release)")
    p.add_argument("--zenohd", help="zenohd binary (default: $ZENOHD or .tools/zenohd)")
    p.add_argument("--out", help="write the results as JSON here")
    args = p.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="router-bench-"))
    with Zenohd(args.zenohd) as router:
        port = free_port()
        server_conf = tmp / "hotgpd.json5"
        server_conf.write_text(
            json.dumps(
                {
                    "mode": "peer",
                    "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                    "connect": {"endpoints": [router.endpoint]},
                    "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                }
            )
        )
        with Hotgpd(args.hotgpd, port=port, zenoh_config=server_conf, log="warn") as server:
            paths = {
                "direct": client_conf(tmp / "direct.json5", server.endpoint),
                "router": client_conf(tmp / "router.json5", router.endpoint),
            }
            model = "bench"
            with Client(model, zenoh_config=paths["direct"], timeout=600.0) as c:
                c.create(STATE_DIM, ACTION_DIM, config=MODEL_CONFIG)
                c.push_transitions(*data(1000, 0))
                c.fit()
            results: dict[str, Any] = {"rows_per_call": args.rows, "throughput": {}}
            for w in args.workers:
                rounds: dict[str, list[float]] = {"direct": [], "router": []}
                for r in range(args.rounds):
                    order = ("direct", "router") if r % 2 == 0 else ("router", "direct")
                    for path in order:
                        rounds[path].append(
                            throughput(paths[path], model, w, args.rows, args.seconds)
                        )
                med = {k: statistics.median(v) for k, v in rounds.items()}
                results["throughput"][str(w)] = {
                    "direct_rows_per_s": med["direct"],
                    "router_rows_per_s": med["router"],
                    "router_over_direct": med["router"] / med["direct"],
                    "rounds": rounds,
                }
                print(
                    f"{w} worker(s), {args.rows} rows/call: direct {med['direct']:9.0f} rows/s, "
                    f"router {med['router']:9.0f} rows/s, router/direct "
                    f"{med['router'] / med['direct']:.3f}",
                    flush=True,
                )
            lat: dict[str, list[float]] = {"direct": [], "router": []}
            for half in range(2):  # interleave the two paths in halves
                order = ("direct", "router") if half == 0 else ("router", "direct")
                for path in order:
                    lat[path] += latencies(paths[path], model, args.latency_calls // 2)
            summary = {
                k: {"p50_ms": 1e3 * pct(v, 50), "p99_ms": 1e3 * pct(v, 99)} for k, v in lat.items()
            }
            added = {
                q: summary["router"][f"{q}_ms"] - summary["direct"][f"{q}_ms"]
                for q in ("p50", "p99")
            }
            results["latency_one_row"] = {**summary, "router_added_ms": added}
            print(
                f"one-row rollout latency: direct p50 {summary['direct']['p50_ms']:.3f} ms, "
                f"p99 {summary['direct']['p99_ms']:.3f} ms; router p50 "
                f"{summary['router']['p50_ms']:.3f} ms, p99 {summary['router']['p99_ms']:.3f} ms; "
                f"added p50 {added['p50']:+.3f} ms, p99 {added['p99']:+.3f} ms"
            )
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
