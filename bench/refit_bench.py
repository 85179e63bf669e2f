"""Does the served model keep up with the learner as the data grows? (not a test)

    .venv/bin/python bench/refit_bench.py --out runs/bench_refit.json
    .venv/bin/python bench/refit_bench.py --sizes 2500 10000 --learner sb3

The training loop refits every ``refit_every`` real steps while the learner keeps
training, so a refit plus its imagined rollouts has to finish inside the time the learner
takes for ``refit_every`` real steps (``refit_every * G`` gradient steps), or the loop
waits for the model. This bench measures both sides at once, as the loop runs them:

* a hotgpd on a free loopback port holds the task's default model (the configuration
  ``hotgp train`` sends) and real transitions of the task taken with random actions;
* at each stored size N it pushes ``refit_every`` more transitions, requests a warm
  refit and then ``rollouts_per_refit`` one-step rollouts in batches of
  ``rollout_batch_size`` with the method's rule, timing each;
* all the while a learner process (hotgp.learners, one thread, the loop's network and
  batch sizes) trains in 2-second rounds, so the model works beside it on the other core
  exactly as in the loop, and the learner's gradient steps/s are measured under the same
  contention.

Reported per size: fit seconds (and the server's split into NN mean and GP), rollout
seconds, the learner's seconds for ``refit_every`` real steps, and their ratio
``(fit + rollouts) / learner``: at most 1 means the loop never waits for the model.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from hotgp import Client
from hotgp.config import resolve, rollout_requests_per_refit, rule_params
from hotgp.runlog import provenance
from hotgp.server import Hotgpd
from hotgp.tasks import make
from hotgp.train import _model_config

# The learner process of bench/learner_bench.py (this script's directory is on sys.path).
from learner_bench import Worker

REPO = Path(__file__).resolve().parent.parent


def random_transitions(task: str, n: int, seed: int) -> dict[str, np.ndarray]:
    """``n`` real transitions of ``task`` under uniformly random actions."""
    env = make(task, seed=seed)
    rng = np.random.default_rng(seed)
    s, _ = env.reset(seed=seed)
    rows: dict[str, list[Any]] = {"s": [], "a": [], "s2": [], "r": []}
    for _ in range(n):
        a = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
        s2, r, term, trunc, _ = env.step(a)
        for k, v in zip(("s", "a", "s2", "r"), (s, a, s2, r), strict=True):
            rows[k].append(v)
        s = env.reset()[0] if term or trunc else s2
    env.close()
    return {k: np.asarray(v, dtype=np.float64) for k, v in rows.items()}


class Learner:
    """Trains in 2-second rounds on its own process until stopped; keeps each round."""

    def __init__(self, backend: str, size: str) -> None:
        self.worker, self.size = Worker(backend, 1), size
        self.worker.run(size, 2.0)  # compile (sbx) and warm up before anything is timed
        self.rounds: list[float] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self.rounds, self._stop = [], threading.Event()

        def loop() -> None:
            while not self._stop.is_set():
                self.rounds.append(self.worker.run(self.size, 2.0)["steps_per_s"])

        self._thread = threading.Thread(target=loop, daemon=True)
        self._thread.start()

    def stop(self) -> float:
        """Median gradient steps/s of the rounds since ``start``."""
        self._stop.set()
        assert self._thread is not None
        self._thread.join()
        return float(np.median(self.rounds))

    def close(self) -> None:
        self.worker.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="sparse-reacher-c0.1")
    ap.add_argument("--method", default="hot-gp")
    ap.add_argument("--learner", default="sbx", choices=("sb3", "sbx"))
    ap.add_argument(
        "--sizes",
        type=int,
        nargs="+",
        default=[2500, 5000, 10_000, 15_000, 20_000, 25_000],
        help="stored transitions at which a warm refit is timed",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "bench_refit.json")
    args = ap.parse_args(argv)
    sizes = sorted(set(args.sizes))
    if sizes[0] < 1:
        ap.error("--sizes must be positive")

    cfg = resolve(args.task, args.method, seed=args.seed, learner=args.learner)
    if cfg.model_kind is None:
        ap.error(f"--method {args.method} uses no model")
    step = cfg.refit_every
    data = random_transitions(args.task, sizes[-1] + step, args.seed)
    act_dim = data["a"].shape[1]
    obs_dim = data["s"].shape[1]
    learner_size = "reacher" if (obs_dim, act_dim) == (10, 2) else "halfcheetah"
    rng = np.random.default_rng(args.seed)
    rows: list[dict[str, Any]] = []
    print(
        f"{args.task} / {args.method}: refit every {step} real steps, G = "
        f"{cfg.sac_updates_per_step}, {cfg.rollouts_per_refit} rollouts per refit; learner "
        f"{args.learner} (1 thread, {learner_size} sizes)"
    )
    print(f"{'stored':>7} {'fit s':>7} {'(nn':>6} {'gp)':>6} {'roll s':>7} {'learner s':>9} ratio")
    learner = Learner(args.learner, learner_size)
    try:
        with (
            tempfile.TemporaryDirectory(prefix="refit-bench-") as tmp,
            Hotgpd(data_dir=Path(tmp) / "data") as server,
            Client("refit-bench", endpoint=server.endpoint, timeout=600) as client,
        ):
            client.create(obs_dim, act_dim, _model_config(cfg))
            pushed = 0
            params, bs = rule_params(cfg, 0), cfg.rollout_batch_size

            def push_to(n: int) -> None:
                nonlocal pushed
                sl = slice(pushed, n)
                client.push_transitions(data["s"][sl], data["a"][sl], data["s2"][sl], data["r"][sl])
                pushed = n

            for n in sizes:
                push_to(n)
                client.fit()  # the warm state a run has at this size (not timed)
                push_to(n + step)
                learner.start()
                t0 = time.perf_counter()
                report = client.fit()
                t1 = time.perf_counter()
                for _ in range(rollout_requests_per_refit(cfg)):
                    idx = rng.integers(0, pushed, bs)
                    client.rollout(data["s"][idx], data["a"][idx], cfg.rule, **params)
                t2 = time.perf_counter()
                steps_per_s = learner.stop()
                learner_s = step * cfg.sac_updates_per_step / steps_per_s
                row = {
                    "stored": n + step,
                    "fit_s": t1 - t0,
                    "fit_nn_s": report.seconds_mean,
                    "fit_gp_s": report.seconds_gp,
                    "nn_epochs": len(report.mean_train_loss),
                    "rollouts_s": t2 - t1,
                    "learner_steps_per_s": steps_per_s,
                    "learner_s": learner_s,
                    "ratio": (t2 - t0) / learner_s,
                }
                rows.append(row)
                print(
                    f"{row['stored']:7d} {row['fit_s']:7.1f} {row['fit_nn_s']:6.1f} "
                    f"{row['fit_gp_s']:6.1f} {row['rollouts_s']:7.1f} {learner_s:9.1f} "
                    f"{row['ratio']:.2f}",
                    flush=True,
                )
    finally:
        learner.close()
    out = {
        "task": args.task,
        "method": args.method,
        "learner": args.learner,
        "refit_every": step,
        "updates_per_step": cfg.sac_updates_per_step,
        "rollouts_per_refit": cfg.rollouts_per_refit,
        "provenance": provenance(REPO),
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))
    print(f"ratio <= 1: the model keeps up with the learner. Written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
