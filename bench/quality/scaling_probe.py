"""Diagnostic: the reward's predicted sd and mean under each residual-scaling rule, on a
training run's own data.

It reads the real transitions from a run's hotgpd database, fits the model with the
run's own model settings (its ``config.json``) to the first ``--n`` of them once per rule (``compare.fit_rust``,
i.e. ``hotgp-tool fit-predict``; ``--tool`` picks another binary), and reports, for the
reward output:

- sigma_r quantiles at 2000 of the training states with their own actions and with
  uniform random actions, next to the NN head's own sd;
- the held-out calibration (coverage, NLL, RMSE of the mean) on the next 2000 real
  transitions;
- the mean optimistic reward ``mu_r + E[z | z > Phi^-1(q_lo)] sigma_r`` that HOT-GP's
  band would put into SAC's buffer.

  .venv/bin/python bench/quality/scaling_probe.py runs/long20k_s11/hotgpd-data/hotgpd.sqlite3 \
      --n 13250 --q-lo 0.222 --rules fitted auto none

Found on 2026-12-17: on sparse Reacher the profile-likelihood exponent for the 0/1
reward was ~1.8, and sigma_r reached 81 (the NN head's sd is at most 0.3). ``fitted`` now
keeps the exponent near the cross-validated one (0.45 there; sigma_r p99 0.34).
"""

from __future__ import annotations

import argparse
import json
import sqlite3
from pathlib import Path
from typing import Any

import compare
import numpy as np
from hotgp.config import TrainConfig, resolve
from hotgp.train import model_config
from scipy.stats import norm

from hotgp_bench.metrics import upper_tail_mean

ROOT = Path(__file__).resolve().parents[2]


def load(db: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All real transitions of the database's one model, in push order."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    dims = con.execute("select state_dim, action_dim from models").fetchall()
    if len(dims) != 1:
        raise SystemExit(f"{db}: expected one model, found {len(dims)}")
    ds, da = dims[0]
    parts: list[list[np.ndarray]] = [[], [], [], []]
    for rows, *blobs in con.execute(
        "select rows, states, actions, next_states, rewards from batches order by id"
    ):
        for k, (blob, width) in enumerate(zip(blobs, (ds, da, ds, 1), strict=True)):
            parts[k].append(np.frombuffer(blob, "<f8").reshape(rows, width))
    s, a, s2, r = (np.concatenate(p) for p in parts)
    return s, a, s2, r[:, 0]


def run_config(db: Path) -> tuple[TrainConfig, dict[str, Any]]:
    """The run's loop config and the model config its loop sent hotgpd, from the
    ``config.json`` beside the run's ``hotgpd-data``."""
    path = db.parent.parent / "config.json"
    try:
        saved = json.loads(path.read_text())
        train = dict(saved["train"])
        cfg = resolve(train.pop("task"), train.pop("method"), **train)
    except (OSError, KeyError, ValueError) as err:
        raise SystemExit(f"{path}: not a training run's config ({err})") from err
    return cfg, model_config(cfg, saved.get("options", {}).get("model_overrides"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("db", type=Path, help="a run's hotgpd-data/hotgpd.sqlite3")
    ap.add_argument("--n", type=int, required=True, help="fit on the first N transitions")
    ap.add_argument("--q-lo", type=float, default=0.2, help="HOT-GP's lower percentile")
    ap.add_argument("--rules", nargs="+", default=["fitted", "auto", "none"])
    ap.add_argument("--tool", type=Path, default=ROOT / "target" / "release" / "hotgp-tool")
    args = ap.parse_args()

    s, a, s2, r = load(args.db)
    if not 2000 <= args.n <= len(r) - 2000:
        raise SystemExit(
            f"--n must be at least 2000 (the states scored) and leave 2000 later transitions"
            f" (the database has {len(r)})"
        )
    rng = np.random.default_rng(0)
    idx = rng.choice(args.n, 2000, replace=False)
    fut = np.arange(args.n, args.n + 2000)
    lo, hi = -np.ones(a.shape[1]), np.ones(a.shape[1])
    sets = {
        "own actions": (s[idx], a[idx]),
        "random actions": (s[idx], rng.uniform(lo, hi, (2000, a.shape[1]))),
        "next 2000": (s[fut], a[fut]),
        # A policy that has learned to spin pushes its torques to the bounds.
        "saturated actions": (s[idx], np.where(rng.uniform(size=(2000, a.shape[1])) < 0.5, lo, hi)),
    }
    test = {
        "states": np.concatenate([v[0] for v in sets.values()]),
        "actions": np.concatenate([v[1] for v in sets.values()]),
    }
    zbar = upper_tail_mean(args.q_lo)
    train = {
        "states": s[: args.n],
        "actions": a[: args.n],
        "next_states": s2[: args.n],
        "rewards": r[: args.n],
    }
    _, loop_model = run_config(args.db)
    for rule in args.rules:
        config = {**loop_model, "residual_scaling": rule}
        full, head = compare.fit_rust(train, test, seed=0, tool=args.tool, config=config)
        mean, cov = full.mean, full.cov
        head_sd = np.sqrt(head.cov[:, -1, -1])
        report = full.extra.get("report")
        exps = report.get("scaling_exponents") if isinstance(report, dict) else None
        print(f"== {rule}: {full.extra['stderr_tail'].strip().splitlines()[-1]}")
        if exps is not None:
            print(f"   exponents (last = reward): {np.round(exps, 2).tolist()}")
        mu, sd = mean[:, -1], np.sqrt(cov[:, -1, -1])
        for k, name in enumerate(sets):
            sl = slice(2000 * k, 2000 * (k + 1))
            q = np.quantile(sd[sl], [0.5, 0.99])
            hq = np.quantile(head_sd[sl], [0.5, 0.99])
            opt = mu[sl] + zbar * sd[sl]
            mq = np.quantile(mu[sl], [0.01, 0.99])
            print(
                f"   {name:17s} sigma_r p50 {q[0]:.3g} p99 {q[1]:.3g} max {sd[sl].max():.3g}"
                f" (NN head p50 {hq[0]:.3g} p99 {hq[1]:.3g}); mu_r mean {mu[sl].mean():.3f}"
                f" p1 {mq[0]:.3f} p99 {mq[1]:.3f} (NN head mean {head.mean[sl, -1].mean():.3f});"
                f" mean optimistic reward {opt.mean():.3f}"
            )
        sl = slice(4000, 6000)
        z = (r[fut] - mu[sl]) / sd[sl]
        nll = float(np.mean(0.5 * z**2 + np.log(sd[sl]) + 0.5 * np.log(2 * np.pi)))
        rmse = float(np.sqrt(np.mean((r[fut] - mu[sl]) ** 2)))
        print(
            f"   next 2000, reward: cov50 {np.mean(np.abs(z) < norm.ppf(0.75)):.3f}"
            f" cov90 {np.mean(np.abs(z) < norm.ppf(0.95)):.3f} NLL {nll:.3f} RMSE {rmse:.3f}"
            f" (real mean {r[fut].mean():.3f})"
        )


if __name__ == "__main__":
    main()
