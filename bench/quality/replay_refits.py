"""Diagnostic: replay a training run's refits and score the reward at each version.

It starts its own hotgpd (loopback, free port), creates the model with the run's own
config (its ``config.json``), pushes the run's real transitions in the loop's order (the
exploration steps, then ``refit_every`` per refit), warm-refits after each push as the
training loop does, and at every version predicts the reward at 2000 stored states with
their own, uniform random and saturated (±1) actions. Printed per version: the reward's
scaling exponent, the mean optimistic reward ``mu_r + E[z | z > Phi^-1(q_lo)] sigma_r``
(q_lo on the run's schedule, ``hotgp.config.q_lo_at``) and the 99th percentiles
of mu_r and sigma_r. Unlike ``scaling_probe.py``, which fits from scratch, this reproduces
the warm-started fits a run actually served.

  .venv/bin/python bench/quality/replay_refits.py runs/long20k_s12/hotgpd-data/hotgpd.sqlite3 \\
      --upto 5500 [--hotgpd PATH]

Found on 2026-12-17: on sparse Reacher the served model at 4750 transitions had
alpha_r 1.95, sigma_r p99 34 and mu_r p99 14 for a 0/1 reward (the run's refit log:
imagined reward 1.03 per step).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from hotgp.client import Client
from hotgp.config import q_lo_at
from hotgp.server import Hotgpd
from scaling_probe import load, run_config

from hotgp_bench.metrics import upper_tail_mean


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("db", type=Path, help="a run's hotgpd-data/hotgpd.sqlite3")
    ap.add_argument("--upto", type=int, required=True, help="last refit's transition count")
    ap.add_argument("--hotgpd", type=Path, default=None, help="binary (default: target/release)")
    args = ap.parse_args()
    s, a, s2, r = load(args.db)
    cfg, config = run_config(args.db)
    first = cfg.initial_exploration_steps
    if not first <= args.upto <= len(r):
        raise SystemExit(f"--upto must be in [{first}, {len(r)}]")
    rng = np.random.default_rng(0)
    lo, hi = -np.ones(a.shape[1]), np.ones(a.shape[1])
    with Hotgpd(args.hotgpd, log="warn") as srv:
        client = Client("replay", endpoint=srv.endpoint, timeout=120)
        client.create(s.shape[1], a.shape[1], config)
        n = 0
        stops = range(first, args.upto + 1, cfg.refit_every)
        for refit, stop in enumerate(stops):
            client.push_transitions(s[n:stop], a[n:stop], s2[n:stop], r[n:stop])
            n = stop
            report = client.fit()
            q_lo = q_lo_at(refit, cfg)
            zbar = upper_tail_mean(q_lo)
            idx = rng.choice(n, 2000)
            actions = {
                "own": a[idx],
                "random": rng.uniform(lo, hi, (2000, a.shape[1])),
                "saturated": np.where(rng.uniform(size=(2000, a.shape[1])) < 0.5, lo, hi),
            }
            cells = []
            for name, act in actions.items():
                roll = client.rollout(s[idx], act, "mean", return_prediction=True)
                assert roll.mean is not None and roll.cov is not None
                mu, sd = roll.mean[:, -1], np.sqrt(roll.cov[:, -1, -1])
                cells.append(
                    f"{name} opt {np.mean(mu + zbar * sd):.3f} mu_r p99 {np.quantile(mu, 0.99):.2f}"
                    f" sigma_r p99 {np.quantile(sd, 0.99):.2f}"
                )
            exps = report.raw.get("scaling_exponents") or [float("nan")]
            print(
                f"v{report.version} n={n} alpha_r {exps[-1]:.2f} real r {r[:n].mean():.3f} | "
                + " | ".join(cells),
                flush=True,
            )


if __name__ == "__main__":
    main()
