"""Prediction and ELBO-step ratios from interleaved rounds (not a test).

The shared 2-core machines here change speed by up to ~1.5x over minutes (measured: the
same ``hotgp-tool bench`` gave 98.8k and 65.2k transitions/s a few minutes apart), so two
benchmarks run one after the other can land in different speed windows. This script
alternates short runs of ``hotgp-tool bench --parts pred,elbo`` and ``gpytorch_bench.py
--parts pred,elbo`` for ``--rounds`` rounds and reports each round's ratio, the median and
the quartiles. The order flips every round (Rust first, then GPyTorch first, ...), so a
steady drift in speed over a pair of rounds favours neither side.

Run from the repo root (``make bench`` does, after the one-shot run):
  .venv/bin/python bench/interleaved.py --rounds 9 --out runs/bench_interleaved.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TOOL = REPO / "target" / "release" / "hotgp-tool"
TORCH_BENCH = REPO / "bench" / "gpytorch_bench.py"


def run_json(cmd: list[str]) -> dict[str, float]:
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        sys.exit(f"{cmd[0]} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    # Both print one JSON object on stdout (hotgp-tool pretty-prints it).
    return json.loads(proc.stdout[proc.stdout.index("{") :])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    if not TOOL.exists():
        sys.exit(f"{TOOL} is missing: run `cargo build --release -p hotgp-tool` first")
    rounds = []
    for k in range(args.rounds):
        rust_cmd = [str(TOOL), "bench", "--parts", "pred,elbo", "--refit-n", "0"]
        torch_cmd = [sys.executable, str(TORCH_BENCH), "--parts", "pred,elbo"]
        if k % 2 == 0:
            rust, torch = run_json(rust_cmd), run_json(torch_cmd)
        else:
            torch, rust = run_json(torch_cmd), run_json(rust_cmd)
        r = {
            "rust_pred_tps": rust["rust_pred_tps"],
            "gpytorch_pred_tps": torch["gpytorch_pred_tps"],
            "rust_elbo_step_ms": rust["rust_elbo_step_ms"],
            "gpytorch_elbo_step_ms": torch["gpytorch_elbo_step_ms"],
        }
        r["pred_ratio"] = r["rust_pred_tps"] / r["gpytorch_pred_tps"]
        r["elbo_ratio"] = r["gpytorch_elbo_step_ms"] / r["rust_elbo_step_ms"]
        rounds.append(r)
        print(
            f"round {k + 1}/{args.rounds}: transitions/s {r['rust_pred_tps']:,.0f} vs "
            f"{r['gpytorch_pred_tps']:,.0f} ({r['pred_ratio']:.2f}x); ELBO step "
            f"{r['rust_elbo_step_ms']:.1f} vs {r['gpytorch_elbo_step_ms']:.1f} ms "
            f"({r['elbo_ratio']:.2f}x)",
            flush=True,
        )
    summary: dict[str, object] = {"rounds": rounds}
    for key in ("pred_ratio", "elbo_ratio"):
        values = [r[key] for r in rounds]
        summary[f"median_{key}"] = statistics.median(values)
        summary[f"quartiles_{key}"] = (
            statistics.quantiles(values, n=4)[::2] if len(values) > 1 else [values[0]] * 2
        )
    q_pred, q_elbo = summary["quartiles_pred_ratio"], summary["quartiles_elbo_ratio"]
    print(
        f"median over {args.rounds} interleaved rounds: HOT-GP transitions/s "
        f"{summary['median_pred_ratio']:.2f}x (quartiles {q_pred[0]:.2f}-{q_pred[1]:.2f}; "
        f"goal >= 3x), ELBO step {summary['median_elbo_ratio']:.2f}x (quartiles "
        f"{q_elbo[0]:.2f}-{q_elbo[1]:.2f}; goal >= 5x)"
    )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
