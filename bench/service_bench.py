"""hotgpd over Zenoh vs the same rollout in-process, at HalfCheetah sizes.

Run it with ``make bench-service`` (builds everything first), or by hand:

    .venv/bin/python bench/service_bench.py [--hotgpd target/release/hotgpd] \
        [--rows 5000] [--n 1000] [--reps 50] [--out runs/bench_service.json]

What it does, in one run (the machine is noisy, so both sides are measured together):

1. starts hotgpd on a free loopback port with a temporary data dir, creates a model with
   d = 17, m = 6 (D = 23, T = 18), M = 100 inducing points per latent, pushes ``--rows``
   synthetic transitions of a smooth system and fits it (short epoch caps: the rollout
   cost depends on the sizes, not on how long the fit trained);
2. times ``--reps`` HOT-GP rollouts of ``--n`` states through ``hotgp.Client`` over Zenoh
   (encode, query, server-side validation and model math, reply, decode): p50, p99, mean;
3. (after the rounds) times 100 calls of 1000 states with fresh states and seeds: the
   "100k imagined transitions per refit" a training loop sees;
4. runs ``hotgpd-inproc-bench --data-dir <dir> --model <name> --n <n> --reps <reps>`` on
   the same stored model (the model library called directly, no Zenoh, no protobuf), which
   prints a JSON line with ``seconds_per_call_p50`` and ``transitions_per_second``; steps
   2 and 4 alternate for ``--rounds`` rounds (these machines are shared and noisy) and the
   median round of each side is reported;
5. prints the ratio Zenoh p50 / in-process p50, per round and its median over rounds
   (goal: <= 1.2, i.e. Zenoh and encoding add at most 20%), and writes everything to
   ``--out`` as JSON.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from hotgp import Client
from hotgp.server import Hotgpd, find_binary

STATE_DIM, ACTION_DIM = 17, 6  # HalfCheetah-v5
NUM_INDUCING = 100
MODEL = "cheetah"
GOAL_RATIO = 1.2
LOOP_CALLS, LOOP_ROWS = 100, 1000  # 100k rollouts per refit


def synthetic(n: int, seed: int) -> tuple[np.ndarray, ...]:
    """Transitions of a smooth random system with HalfCheetah's dims."""
    rng = np.random.default_rng(seed)
    s = rng.normal(0.0, 1.0, (n, STATE_DIM))
    a = rng.uniform(-1.0, 1.0, (n, ACTION_DIM))
    w_s = rng.normal(0.0, 0.3, (STATE_DIM, STATE_DIM))
    w_a = rng.normal(0.0, 0.3, (ACTION_DIM, STATE_DIM))
    delta = 0.1 * np.tanh(s @ w_s + a @ w_a) + 0.01 * rng.standard_normal((n, STATE_DIM))
    r = s[:, 0] - 0.1 * np.sum(a**2, axis=1) + 0.05 * rng.standard_normal(n)
    return s, a, s + delta, r


def percentile(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


def time_rollouts(client: Client, n: int, reps: int, warmup: int) -> dict[str, Any]:
    """Latency of the same 1000-state HOT-GP call, repeated (what inproc-bench times)."""
    s, a, _, _ = synthetic(n, seed=1)
    for i in range(warmup):
        client.rollout(s, a, "hot_gp", seed=i)
    lat = []
    for i in range(reps):
        started = time.perf_counter()
        client.rollout(s, a, "hot_gp", seed=i)
        lat.append(time.perf_counter() - started)
    p50 = percentile(lat, 50)
    return {
        "n": n,
        "reps": reps,
        "seconds_per_call_p50": p50,
        "seconds_per_call_p99": percentile(lat, 99),
        "seconds_per_call_mean": float(np.mean(lat)),
        "transitions_per_second": n / p50,
    }


def time_floor(client: Client, reps: int = 200) -> dict[str, float]:
    """The per-call cost with almost no model math: a status query and a 1-state rollout."""
    s, a, _, _ = synthetic(1, seed=3)
    status, one = [], []
    for i in range(reps):
        started = time.perf_counter()
        client.status()
        status.append(time.perf_counter() - started)
        started = time.perf_counter()
        client.rollout(s, a, "hot_gp", seed=i)
        one.append(time.perf_counter() - started)
    return {
        "status_p50": percentile(status, 50),
        "rollout_1_state_p50": percentile(one, 50),
    }


def time_training_loop(client: Client) -> dict[str, Any]:
    """100 calls of 1000 fresh states: the rollouts a training loop makes per refit."""
    batches = [synthetic(LOOP_ROWS, seed=100 + i)[:2] for i in range(LOOP_CALLS)]
    started = time.perf_counter()
    for i, (s, a) in enumerate(batches):
        client.rollout(s, a, "hot_gp", q_lo=0.5, seed=1000 + i)
    seconds = time.perf_counter() - started
    return {
        "calls": LOOP_CALLS,
        "rows_per_call": LOOP_ROWS,
        "seconds": seconds,
        "transitions_per_second": LOOP_CALLS * LOOP_ROWS / seconds,
    }


def time_encoding(n: int, reps: int = 200) -> float:
    """Seconds per call spent on the client's own encode + decode of one request/reply."""
    from hotgp._arrays import decode, encode
    from hotgp._proto import hotgp_pb2 as pb

    s, a, _, _ = synthetic(n, seed=2)
    reply = pb.RolloutResponse(
        version=1, ok=pb.RolloutResult(next_states=encode(s), rewards=encode(s[:, 0]))
    ).SerializeToString()
    started = time.perf_counter()
    for _ in range(reps):
        pb.RolloutRequest(states=encode(s), actions=encode(a), seed=1).SerializeToString()
        msg = pb.RolloutResponse.FromString(reply)
        decode(msg.ok.next_states, "x")
        decode(msg.ok.rewards, "r")
    return (time.perf_counter() - started) / reps


def median_round(rounds: list[dict[str, Any]]) -> dict[str, Any]:
    """The round with the median p50 (its figures stay consistent with each other)."""
    ordered = sorted(rounds, key=lambda r: r["seconds_per_call_p50"])
    return ordered[len(ordered) // 2]


def inproc_bench(binary: Path, data_dir: Path, n: int, reps: int) -> dict[str, Any]:
    # The baseline's own binary, built beside hotgpd (`cargo build --release -p hotgpd`).
    bench = binary.with_name("hotgpd-inproc-bench")
    cmd = [str(bench), "--data-dir", str(data_dir), "--model", MODEL]
    cmd += ["--n", str(n), "--reps", str(reps)]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=1800)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    for line in reversed(proc.stdout.strip().splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    raise RuntimeError(f"no JSON line in the output of {' '.join(cmd)}:\n{proc.stdout[-3000:]}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hotgpd", type=Path, default=None, help="the hotgpd binary")
    parser.add_argument("--rows", type=int, default=5000, help="transitions to fit on")
    parser.add_argument("--n", type=int, default=1000, help="states per rollout call")
    parser.add_argument("--reps", type=int, default=50, help="timed calls")
    parser.add_argument("--warmup", type=int, default=5, help="untimed calls first")
    parser.add_argument("--rounds", type=int, default=5, help="alternating rounds per side")
    parser.add_argument("--mlp-epochs", type=int, default=30, help="NN epoch cap of the fit")
    parser.add_argument("--gp-epochs", type=int, default=60, help="GP epoch cap of the fit")
    parser.add_argument("--data-dir", type=Path, default=None, help="keep the model here")
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    args = parser.parse_args(argv)

    binary = find_binary(args.hotgpd)
    config = {
        "mlp": {"max_epochs": args.mlp_epochs},
        "gp": {"num_inducing": NUM_INDUCING, "max_epochs": args.gp_epochs},
    }
    results: dict[str, Any] = {
        "sizes": {
            "d": STATE_DIM,
            "m": ACTION_DIM,
            "D": STATE_DIM + ACTION_DIM,
            "T": STATE_DIM + 1,
            "M": NUM_INDUCING,
            "rows": args.rows,
        },
    }
    server = Hotgpd(binary, data_dir=args.data_dir, log="warn", startup_timeout=60.0)
    with server:
        with server.client(MODEL, timeout=120.0) as client:
            client.create(STATE_DIM, ACTION_DIM, config=config)
            s, a, s2, r = synthetic(args.rows, seed=0)
            for i in range(0, args.rows, 500):
                sl = slice(i, i + 500)
                client.push_transitions(s[sl], a[sl], s2[sl], r[sl])
            print(
                f"fitting {args.rows} transitions (d={STATE_DIM}, m={ACTION_DIM}, "
                f"M={NUM_INDUCING}) ...",
                flush=True,
            )
            report = client.fit()
            results["fit_seconds"] = report.seconds
            print(f"fit: {report.seconds:.1f} s (version {report.version})", flush=True)
            # Alternate the two sides so load from other processes hits both alike; the
            # idle server takes no CPU while inproc-bench runs on its (WAL) database.
            zen_rounds, inp_rounds = [], []
            for round_ in range(args.rounds):
                zen_rounds.append(time_rollouts(client, args.n, args.reps, args.warmup))
                inp_rounds.append(inproc_bench(binary, server.data_dir, args.n, args.reps))
                ratio_r = (
                    zen_rounds[-1]["seconds_per_call_p50"] / inp_rounds[-1]["seconds_per_call_p50"]
                )
                print(f"round {round_ + 1}/{args.rounds}: ratio {ratio_r:.3f}", flush=True)
            results["zenoh_rounds"], results["inproc_rounds"] = zen_rounds, inp_rounds
            results["zenoh"] = median_round(zen_rounds)
            results["inproc"] = median_round(inp_rounds)
            results["training_loop"] = time_training_loop(client)
            results["floor"] = time_floor(client)
        results["client_encode_decode_seconds"] = time_encoding(args.n)

    zen, inp = results["zenoh"], results["inproc"]
    per_round = [
        z["seconds_per_call_p50"] / i["seconds_per_call_p50"]
        for z, i in zip(zen_rounds, inp_rounds, strict=True)
    ]
    # Paired by round (adjacent in time, so alike in load), then the median over rounds.
    ratio = float(np.median(per_round))
    results["ratio_p50"] = ratio
    results["ratio_p50_per_round"] = per_round
    results["ratio_of_median_p50s"] = zen["seconds_per_call_p50"] / inp["seconds_per_call_p50"]
    results["goal_ratio"] = GOAL_RATIO
    loop = results["training_loop"]
    ms = 1e3
    print(
        f"\n{args.n}-state HOT-GP rollout, HalfCheetah sizes "
        f"(D={STATE_DIM + ACTION_DIM}, T={STATE_DIM + 1}, M={NUM_INDUCING})"
    )
    print(
        f"  over Zenoh  p50 {zen['seconds_per_call_p50'] * ms:8.2f} ms   "
        f"p99 {zen['seconds_per_call_p99'] * ms:8.2f} ms   "
        f"{zen['transitions_per_second']:10.0f} transitions/s"
    )
    print(
        f"  in-process  p50 {inp['seconds_per_call_p50'] * ms:8.2f} ms   "
        f"{'':19}{inp['transitions_per_second']:10.0f} transitions/s"
    )
    floor = results["floor"]
    print(
        f"  per-call floor: status {floor['status_p50'] * ms:.2f} ms, 1-state rollout "
        f"{floor['rollout_1_state_p50'] * ms:.2f} ms; client encode+decode of 1000 states "
        f"{results['client_encode_decode_seconds'] * ms:.2f} ms"
    )
    print(f"  ratio per round: {', '.join(f'{r:.3f}' for r in results['ratio_p50_per_round'])}")
    verdict = "meets" if ratio <= GOAL_RATIO else "misses"
    print(
        f"  ratio Zenoh / in-process (p50, median over rounds): {ratio:.3f}x  "
        f"({verdict} the goal <= {GOAL_RATIO}x)"
    )
    print(
        f"  training loop: {LOOP_CALLS} x {LOOP_ROWS} rollouts per refit = "
        f"{loop['seconds']:.2f} s ({loop['transitions_per_second']:.0f} transitions/s)"
    )
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2) + "\n")
        print(f"  written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
