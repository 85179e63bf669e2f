"""What the served model costs the training loop: wall time per real step of HOT-GP vs
model-free SAC with the same number of SAC updates per real step, in one run.

    .venv/bin/python bench/loop_overhead.py               # sparse Reacher, G = 20
    .venv/bin/python bench/loop_overhead.py --steps 500 --updates 10

Both runs use the reference's sparse-Reacher settings (refit every 250 real steps, 100 000
imagined rollouts per refit in batches of 1000, K = 1) apart from the budget, the same seed
and one torch thread for SAC. HOT-GP talks to a hotgpd started here on a free loopback port.
Prints seconds per real step of each, the ratio (goal <= 1.15) and where HOT-GP's time went:
the main thread's env steps, SAC updates, waits for the model, and the model thread's
push / fit / rollout time (overlapped with SAC unless --sync-model).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

from hotgp import Client
from hotgp.config import resolve
from hotgp.server import Hotgpd
from hotgp.train import RunOptions, train


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="sparse-reacher")
    ap.add_argument("--steps", type=int, default=1000, help="real steps after exploration")
    ap.add_argument("--initial", type=int, default=1000, help="initial exploration steps")
    ap.add_argument("--updates", type=int, default=20, help="G: SAC updates per real step")
    ap.add_argument("--rollouts", type=int, default=100_000, help="imagined rollouts per refit")
    ap.add_argument("--sync-model", action="store_true", help="reference order: wait for refits")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("runs/loop_overhead.json"))
    args = ap.parse_args()

    common: dict[str, Any] = {
        "total_steps": args.steps,
        "initial_exploration_steps": args.initial,
        "sac_updates_per_step": args.updates,
        "eval_interval_steps": args.steps,  # evaluate only at the start and the end
        "eval_episodes": 1,
    }
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="loop-overhead-") as tmp:
        # SAC before and after HOT-GP: the baseline is their mean, so drift in the machine's
        # speed during the run shows up as a gap between the two SAC figures.
        for run, method in enumerate(("sac", "hot-gp", "sac")):
            extra = {"rollouts_per_refit": args.rollouts} if method != "sac" else {}
            cfg = resolve(args.task, method, seed=args.seed, **common, **extra)
            opts = RunOptions(
                run_dir=Path(tmp) / f"{run}-{method}",
                async_model=not args.sync_model,
                progress=True,
                tensorboard=False,
            )
            t0 = time.perf_counter()
            if cfg.model_kind is None:
                res = train(cfg, opts)
            else:
                with (
                    Hotgpd(data_dir=Path(tmp) / f"hotgpd-{run}") as server,
                    Client("overhead", endpoint=server.endpoint, timeout=120) as client,
                ):
                    res = train(cfg, opts, client)
            wall = time.perf_counter() - t0
            steps = cfg.total_steps + cfg.initial_exploration_steps
            # Evaluation episodes are the same for both methods and not part of the loop.
            per_step = (wall - res.timings["evaluation"]) / steps
            results.setdefault(method, []).append(
                {
                    "seconds_per_real_step": per_step,
                    "wall_seconds": wall,
                    "steps": steps,
                    "timings": res.timings,
                    "final_return": res.final_return,
                    "model_version": res.model_version,
                }
            )
    sac_runs = [r["seconds_per_real_step"] for r in results["sac"]]
    sac_mean = sum(sac_runs) / len(sac_runs)
    h = results["hot-gp"][0]
    ratio = h["seconds_per_real_step"] / sac_mean
    results["ratio_hotgp_over_sac"] = ratio
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"\n{args.task}, G = {args.updates}, {h['steps']} real steps each (incl. exploration)")
    print(
        f"model-free SAC : {1e3 * sac_mean:7.1f} ms / real step "
        f"(before {1e3 * sac_runs[0]:.1f}, after {1e3 * sac_runs[1]:.1f})"
    )
    print(f"HOT-GP         : {1e3 * h['seconds_per_real_step']:7.1f} ms / real step")
    print(f"ratio          : {ratio:.3f}x  (goal <= 1.15)")
    t = h["timings"]
    n = h["steps"]
    print(
        "HOT-GP, per real step (main thread): "
        + ", ".join(
            f"{k} {1e3 * t[k] / n:.1f} ms"
            for k in ("env", "learner", "model_wait", "imagine_insert")
        )
    )
    print(
        "HOT-GP, per real step (model thread, overlapped): "
        + ", ".join(
            f"{k.removeprefix('model_thread_')} {1e3 * t[k] / n:.1f} ms"
            for k in ("model_thread_push", "model_thread_fit", "model_thread_rollout")
        )
    )
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
