"""A/B of model variants on the quality benchmark's data, over several model seeds.

Each arm is ``NAME=TOOL`` or ``NAME=TOOL:RULE``: a ``hotgp-tool`` binary and, optionally,
the ``residual_scaling`` rule to pass it (else its default). Every arm is fit by
``compare.fit_rust`` to the same 5000 training transitions per task and model seed, and
scored with ``compare.evaluate`` on the official 1000 held-out points (NLL, coverage,
optimistic-shift ratio) and with ``compare.evaluate_long`` on the 10000-point set (the
conditional slope). Prints one table per task, a per-seed NLL difference against the
first arm, and writes every figure to ``--out`` (JSON). Arms of one seed are fit back to
back, so a slower machine moment hits them alike; fit times are printed, not compared.

  cp target/release/hotgp-tool /tmp/tool-a   # build each variant, copy it aside
  .venv/bin/python bench/quality/scaling_ab.py --arm a=/tmp/tool-a --arm b=/tmp/tool-b \\
      --seeds Reacher-v5=0,1,2,3,4 HalfCheetah-v5=0,1,2 --out runs/ab.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import collect
import compare
import numpy as np


def parse_arm(text: str) -> tuple[str, Path, str | None]:
    name, sep, rest = text.partition("=")
    if not sep or not name or not rest:
        raise argparse.ArgumentTypeError(f"arm {text!r}: expected NAME=TOOL[:RULE]")
    tool, _, rule = rest.partition(":")
    if not Path(tool).is_file():
        raise argparse.ArgumentTypeError(f"arm {name}: no such tool {tool}")
    return name, Path(tool), rule or None


def parse_seeds(text: str) -> tuple[str, list[int]]:
    task, sep, seeds = text.partition("=")
    try:
        values = [int(s) for s in seeds.split(",")]
    except ValueError:
        values = []
    if not sep or task not in collect.DEFAULT_TASKS or not values:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected TASK=SEED[,SEED...] with TASK in {collect.DEFAULT_TASKS}"
        )
    return task, values


def score(y_long: np.ndarray, pred: compare.Prediction) -> dict[str, Any]:
    official = compare.evaluate(y_long[: compare.N_TEST], compare.first_rows(pred, compare.N_TEST))
    long = compare.evaluate_long(y_long, pred)
    report = pred.extra.get("report", {})
    return {
        "nll": official["nll"],
        "cov50": official["cov50"],
        "cov90": official["cov90"],
        "shift": official["shift"]["norm_ratio"],
        "slope": long["conditional"]["slope"],
        "long_nll": long["nll"],
        "fit_seconds": pred.fit_seconds,
        "exponents": report.get("scaling_exponents") if isinstance(report, dict) else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--arm", type=parse_arm, action="append", required=True)
    ap.add_argument("--seeds", type=parse_seeds, nargs="+", required=True)
    ap.add_argument("--data-seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    names = [a[0] for a in args.arm]
    if len(set(names)) != len(names):
        raise SystemExit(f"arm names repeat: {names}")

    results: dict[str, dict[str, dict[str, Any]]] = {}
    for task, seeds in args.seeds:
        data = collect.load_or_collect(task, compare.N_TRAIN + compare.N_LONG_TEST, args.data_seed)
        train, test = compare.split(data, compare.N_LONG_TEST)
        y_long = compare.targets(test)
        results[task] = {}
        for seed in seeds:
            row = results[task][str(seed)] = {}
            for name, tool, rule in args.arm:
                config = {"residual_scaling": rule} if rule else None
                pred, _ = compare.fit_rust(train, test, seed, tool, config)
                row[name] = score(y_long, pred)
                m = row[name]
                print(
                    f"[{task} seed {seed}] {name}: NLL {m['nll']:.3f} cov50 {m['cov50']:.3f}"
                    f" cov90 {m['cov90']:.3f} shift {m['shift']:.2f} slope {m['slope']:.2f}"
                    f" ({m['fit_seconds']:.1f} s)",
                    flush=True,
                )
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(results, indent=1))

    keys = ("nll", "cov50", "cov90", "shift", "slope", "long_nll")
    for task, by_seed in results.items():
        print(f"\n## {task} (seeds {', '.join(by_seed)})\n")
        print("| arm | " + " | ".join(keys) + f" | NLL − {names[0]}, per seed |")
        print("|---" * (len(keys) + 2) + "|")
        for name in names:
            means = [np.mean([r[name][k] for r in by_seed.values()]) for k in keys]
            diffs = [r[name]["nll"] - r[names[0]]["nll"] for r in by_seed.values()]
            cells = " | ".join(f"{v:.3f}" for v in means)
            print(f"| {name} | {cells} | {', '.join(f'{d:+.2f}' for d in diffs)} |")
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
