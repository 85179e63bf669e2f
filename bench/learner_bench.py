"""SB3 SAC vs SBX SAC as the loop's learner: gradient steps/s, FLOP/s, loop time (not a test).

    .venv/bin/python bench/learner_bench.py --out runs/bench_learner.json       # (a) + (b)
    .venv/bin/python bench/learner_bench.py --rounds 3 --seconds 5              # quicker
    .venv/bin/python bench/learner_bench.py --loop --loop-learners sb3 sbx      # (c) only

(a) Gradient steps/s of both learners (hotgp.learners, hidden 2x256, batch 256, G = 20
    steps per ``train`` call, sparse Reacher's target-update interval 4) at Reacher's sizes
    (obs 10, act 2) and HalfCheetah's (obs 17, act 6), sampling from an SB3 ReplayBuffer
    as the loop does, with 1 and 2 threads. The shared machines here drift in speed by
    ~1.5x over minutes, so the backends alternate in short rounds (the order flips every
    round) and each round's SBX/SB3 ratio is reported with the median and the spread.
    Threads: JAX fixes its CPU thread pool when it is first imported, so every (backend,
    threads) pair is its own worker process started with ``XLA_FLAGS`` from
    :func:`hotgp.learners.xla_cpu_flags` (1 thread: Eigen's multithreading off) and
    ``OMP_NUM_THREADS``/``MKL_NUM_THREADS``, and the worker calls
    ``torch.set_num_threads``. Each round reports the worker's CPU time over wall time, which
    shows how many threads it actually kept busy.
(b) The FLOPs of one SAC update, counted analytically (:func:`sac_update_flops`), turned
    into each learner's achieved GFLOP/s and compared with the rate of a plain float32
    GEMM at the networks' main shape (256x256 by 256x256, numpy, BLAS threads limited with
    threadpoolctl), measured in every round next to the learners.
(c) ``--loop``: seconds per real step of the whole training loop through the CLI
    (``python -m hotgp train ... --set learner=...``) from each run's ``summary.json``, and
    the SBX/SB3 ratio per method. The script checks that hotgp.train builds its learner
    with hotgp.learners.make_learner (so ``learner=sbx`` really trains SBX) and says so.

Everything is reported as ratios between the two learners (and to the GEMM rate) measured
side by side, never as absolute claims about other machines.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
BACKENDS = ("sb3", "sbx")
DIMS = {"reacher": (10, 2), "halfcheetah": (17, 6)}
"""Observation and action dimensions of the two task sizes."""
HIDDEN = 256
BATCH = 256
UPDATES = 20
"""G per train() call: sparse Reacher's sac_updates_per_step."""
BUFFER_ROWS = 20_000


# ---- (b) FLOPs of one update ---------------------------------------------------------------


def _dense_flops(layers: list[tuple[int, int]], batch: int) -> int:
    """Forward GEMM FLOPs of an MLP: 2 * batch * in * out per layer (a multiply-add is 2)."""
    return sum(2 * batch * i * o for i, o in layers)


def sac_update_flops(batch: int, obs: int, act: int, hidden: int) -> dict[str, int]:
    """GEMM FLOPs of one SAC gradient step (two hidden layers, twin critics).

    Actor layers A = [(d, h), (h, h), (h, 2m)] (mean and log-std heads together), one critic
    C = [(d + m, h), (h, h), (h, 1)]. For a dense layer and batch B, the forward pass, the
    weight gradient and the input gradient each cost 2 * B * in * out. fwd(X) sums the
    forward cost of X; hid(X) is the input gradient of all but the first layer (what
    backpropagation needs when X's input is not differentiated).

    * target: actor forward on s' and both target critics on (s', a'):
      fwd(A) + 2 fwd(C)
    * critic loss: both critics on (s, a), their weight gradients and the hidden input
      gradients: 2 fwd(C) + 2 fwd(C) + 2 hid(C)
    * actor loss: actor forward on s, both critics on (s, a~), their input gradients down to
      a~ (all layers), then the actor's weight and hidden input gradients:
      fwd(A) + 2 fwd(C) + 2 fwd(C) + fwd(A) + hid(A)

    Total: 3 fwd(A) + hid(A) + 10 fwd(C) + 2 hid(C). SB3 also computes the critics' weight
    gradients in the actor's backward pass (the critic parameters require grad; those
    gradients are zeroed before use), 2 fwd(C) more, reported as ``sb3_extra``; XLA drops
    them. Not counted: biases, activations, the tanh-Gaussian log-density, Adam and Polyak
    updates (O(parameters), elementwise), and the entropy coefficient's scalar step.
    """
    d, m, h, b = obs, act, hidden, batch
    actor = [(d, h), (h, h), (h, 2 * m)]
    critic = [(d + m, h), (h, h), (h, 1)]
    fwd_a, fwd_c = _dense_flops(actor, b), _dense_flops(critic, b)
    hid_a, hid_c = _dense_flops(actor[1:], b), _dense_flops(critic[1:], b)
    parts = {
        "target": fwd_a + 2 * fwd_c,
        "critic_loss": 4 * fwd_c + 2 * hid_c,
        "actor_loss": 2 * fwd_a + hid_a + 4 * fwd_c,
    }
    return {**parts, "total": sum(parts.values()), "sb3_extra": 2 * fwd_c}


def gemm_gflops(threads: int, seconds: float = 1.0, n: int = 256) -> tuple[float, float]:
    """GFLOP/s of numpy's float32 ``[n, n] @ [n, n]`` with BLAS limited to ``threads``, per
    wall second and per CPU second of this process."""
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    w = rng.standard_normal((n, n), dtype=np.float32)
    out = np.empty((n, n), dtype=np.float32)
    with threadpool_limits(limits=threads):
        for _ in range(20):  # warm-up
            np.matmul(a, w, out=out)
        reps, cpu0, t0 = 0, time.process_time(), time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for _ in range(50):
                np.matmul(a, w, out=out)
            reps += 50
        wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    return 2 * n**3 * reps / wall / 1e9, 2 * n**3 * reps / cpu / 1e9


# ---- (a) worker processes -------------------------------------------------------------------


def worker(backend: str, threads: int) -> None:
    """Serve timing requests (JSON lines on stdin, replies on stdout) for one learner."""
    import gymnasium as gym
    import torch
    from hotgp.config import resolve
    from hotgp.learners import make_learner
    from stable_baselines3.common.buffers import ReplayBuffer

    torch.set_num_threads(threads)
    learners: dict[str, Any] = {}

    def learner(size: str) -> Any:
        if size in learners:
            return learners[size]
        d, m = DIMS[size]
        obs_space = gym.spaces.Box(-np.inf, np.inf, (d,), np.float64)
        act_space = gym.spaces.Box(-1.0, 1.0, (m,), np.float32)
        cfg = resolve(
            "sparse-reacher",
            "sac",
            learner=backend,
            sac_hidden_size=HIDDEN,
            sac_batch_size=BATCH,
            sac_updates_per_step=UPDATES,
        )
        lrn = make_learner(cfg, _spaces_env(obs_space, act_space))
        buf = ReplayBuffer(BUFFER_ROWS, obs_space, act_space, device="cpu")
        rng = np.random.default_rng(0)
        buf.observations[:, 0] = rng.standard_normal((BUFFER_ROWS, d))
        buf.next_observations[:, 0] = rng.standard_normal((BUFFER_ROWS, d))
        buf.actions[:, 0] = rng.uniform(-1, 1, (BUFFER_ROWS, m))
        buf.rewards[:, 0] = rng.standard_normal(BUFFER_ROWS)
        buf.full = True
        lrn.replay_buffer = buf
        for _ in range(3):  # compile (sbx) and warm caches
            lrn.train(UPDATES)
        learners[size] = lrn
        return lrn

    for line in sys.stdin:
        req = json.loads(line)
        lrn = learner(req["size"])
        steps, cpu0, t0 = 0, time.process_time(), time.perf_counter()
        while time.perf_counter() - t0 < req["seconds"]:
            lrn.train(UPDATES)
            steps += UPDATES
        wall = time.perf_counter() - t0
        cpu = time.process_time() - cpu0
        reply = {
            "steps_per_s": steps / wall,
            "cpu_per_wall": cpu / wall,
            "steps_per_cpu_s": steps / cpu,
        }
        print(json.dumps(reply), flush=True)


def _spaces_env(obs_space: Any, act_space: Any) -> Any:
    """An environment with just these spaces (SAC's constructor and SB3's wrappers only
    read the spaces; the learner never steps it)."""
    import gymnasium as gym

    class SpacesOnly(gym.Env):  # type: ignore[type-arg]
        observation_space, action_space = obs_space, act_space

        def reset(self, *, seed: Any = None, options: Any = None) -> Any:
            return np.zeros(obs_space.shape), {}

        def step(self, action: Any) -> Any:
            return np.zeros(obs_space.shape), 0.0, False, False, {}

    return SpacesOnly()


class Worker:
    """A learner process; ``run`` asks it for one timed round."""

    def __init__(self, backend: str, threads: int) -> None:
        from hotgp.learners import xla_cpu_flags

        env = {
            **os.environ,
            "XLA_FLAGS": xla_cpu_flags(threads),
            "OMP_NUM_THREADS": str(threads),
            "MKL_NUM_THREADS": str(threads),
        }
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--worker", backend, "--threads", str(threads)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            env=env,
        )

    def run(self, size: str, seconds: float) -> dict[str, float]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps({"size": size, "seconds": seconds}) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            sys.exit(f"worker {self.proc.args} died (exit {self.proc.wait()})")
        return json.loads(line)

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


def _spread(xs: list[float]) -> dict[str, float]:
    q = statistics.quantiles(xs, n=4) if len(xs) > 1 else [xs[0]] * 3
    return {"median": statistics.median(xs), "q1": q[0], "q3": q[2], "min": min(xs), "max": max(xs)}


def grad_steps(args: argparse.Namespace) -> dict[str, Any]:
    """Parts (a) and (b): interleaved rounds per thread count."""
    flops = {size: sac_update_flops(BATCH, d, m, HIDDEN) for size, (d, m) in DIMS.items()}
    out: dict[str, Any] = {
        "hidden": HIDDEN,
        "batch": BATCH,
        "updates_per_call": UPDATES,
        "seconds_per_run": args.seconds,
        "flops_per_update": flops,
        "threads": {},
    }
    for threads in args.threads:
        workers = {b: Worker(b, threads) for b in BACKENDS}
        for size in args.sizes:  # build, compile and warm up before any timed round
            for w in workers.values():
                w.run(size, 1.0)
        rounds = []
        for k in range(args.rounds):
            order = BACKENDS if k % 2 == 0 else BACKENDS[::-1]
            gemm_wall, gemm_cpu = gemm_gflops(threads)
            row: dict[str, Any] = {
                "round": k,
                "order": list(order),
                "load_avg_1min": os.getloadavg()[0],
                "gemm_gflops": gemm_wall,
                "gemm_gflops_per_cpu_s": gemm_cpu,
            }
            for size in args.sizes:
                res = {b: workers[b].run(size, args.seconds) for b in order}
                row[size] = {
                    **{f"{b}_steps_per_s": res[b]["steps_per_s"] for b in BACKENDS},
                    **{f"{b}_cpu_per_wall": res[b]["cpu_per_wall"] for b in BACKENDS},
                    **{
                        f"{b}_gflops": res[b]["steps_per_s"] * flops[size]["total"] / 1e9
                        for b in BACKENDS
                    },
                    **{
                        f"{b}_gflops_per_cpu_s": res[b]["steps_per_cpu_s"]
                        * flops[size]["total"]
                        / 1e9
                        for b in BACKENDS
                    },
                    "ratio_sbx_over_sb3": res["sbx"]["steps_per_s"] / res["sb3"]["steps_per_s"],
                    # per CPU second: less sensitive to other processes taking the cores
                    "cpu_ratio_sbx_over_sb3": res["sbx"]["steps_per_cpu_s"]
                    / res["sb3"]["steps_per_cpu_s"],
                }
            rounds.append(row)
            print(
                f"threads {threads} round {k} ({'/'.join(order)} first; load "
                f"{row['load_avg_1min']:.1f}; GEMM {row['gemm_gflops']:.0f} GFLOP/s): "
                + "; ".join(
                    f"{size} sb3 {row[size]['sb3_steps_per_s']:.0f}/s "
                    f"(cpu {row[size]['sb3_cpu_per_wall']:.2f}) sbx "
                    f"{row[size]['sbx_steps_per_s']:.0f}/s "
                    f"(cpu {row[size]['sbx_cpu_per_wall']:.2f}) "
                    f"ratio {row[size]['ratio_sbx_over_sb3']:.2f} "
                    f"(per cpu-s {row[size]['cpu_ratio_sbx_over_sb3']:.2f})"
                    for size in args.sizes
                ),
                flush=True,
            )
        for w in workers.values():
            w.close()
        summary = {}
        for size in args.sizes:
            summary[size] = {
                "ratio_sbx_over_sb3": _spread([r[size]["ratio_sbx_over_sb3"] for r in rounds]),
                "cpu_ratio_sbx_over_sb3": _spread(
                    [r[size]["cpu_ratio_sbx_over_sb3"] for r in rounds]
                ),
                **{
                    f"{b}_fraction_of_gemm": _spread(
                        [r[size][f"{b}_gflops"] / r["gemm_gflops"] for r in rounds]
                    )
                    for b in BACKENDS
                },
                # the same per CPU second of each process (other load cancels out)
                **{
                    f"{b}_cpu_fraction_of_gemm": _spread(
                        [
                            r[size][f"{b}_gflops_per_cpu_s"] / r["gemm_gflops_per_cpu_s"]
                            for r in rounds
                        ]
                    )
                    for b in BACKENDS
                },
                **{
                    f"{b}_gflops": _spread([r[size][f"{b}_gflops"] for r in rounds])
                    for b in BACKENDS
                },
            }
        summary["gemm_gflops"] = _spread([r["gemm_gflops"] for r in rounds])
        summary["gemm_gflops_per_cpu_s"] = _spread([r["gemm_gflops_per_cpu_s"] for r in rounds])
        out["threads"][str(threads)] = {"rounds": rounds, "summary": summary}
    return out


def print_grad_table(res: dict[str, Any]) -> None:
    print(
        f"\nSAC updates, hidden 2x{res['hidden']}, batch {res['batch']}, "
        f"{res['updates_per_call']} steps per train() call"
    )
    for size, f in res["flops_per_update"].items():
        print(
            f"  {size}: {f['total'] / 1e6:.0f} MFLOP per update "
            f"(+{f['sb3_extra'] / 1e6:.0f} MFLOP SB3 also spends)"
        )
    head = (
        f"{'threads':>7} {'size':>11} {'SBX/SB3 median [q1, q3] (min-max)':>36} "
        f"{'per cpu-s':>9} {'SB3 %GEMM':>10} {'SBX %GEMM':>10} {'GEMM GFLOP/s':>13}"
    )
    print(head)
    print(f"{'(per wall s / per CPU s)':>{len(head)}}")
    for threads, t in res["threads"].items():
        s = t["summary"]
        for size in (k for k in s if not k.startswith("gemm")):
            r = s[size]["ratio_sbx_over_sb3"]

            def cpu(b: str, size: str = size, s: dict[str, Any] = s) -> float:
                return 100 * s[size][f"{b}_cpu_fraction_of_gemm"]["median"]

            print(
                f"{threads:>7} {size:>11} "
                f"{r['median']:>10.2f} [{r['q1']:.2f}, {r['q3']:.2f}] "
                f"({r['min']:.2f}-{r['max']:.2f})      "
                f"{s[size]['cpu_ratio_sbx_over_sb3']['median']:>9.2f} "
                f"{100 * s[size]['sb3_fraction_of_gemm']['median']:>4.0f}% /{cpu('sb3'):>3.0f}% "
                f"{100 * s[size]['sbx_fraction_of_gemm']['median']:>4.0f}% /{cpu('sbx'):>3.0f}% "
                f"{s['gemm_gflops']['median']:>6.0f} / {s['gemm_gflops_per_cpu_s']['median']:.0f}"
            )


# ---- (c) the whole loop through the CLI -------------------------------------------------------


def loop_uses_learners() -> bool:
    """Whether hotgp.train builds its SAC through hotgp.learners (else learner= is ignored)."""
    import hotgp.train

    return "make_learner" in inspect.getsource(hotgp.train)


def loop_runs(args: argparse.Namespace) -> dict[str, Any]:
    """Part (c): seconds per real step of the CLI's training loop per method and learner."""
    uses = loop_uses_learners()
    if not uses:
        print(
            "note: hotgp.train does not use hotgp.learners yet: learner=sbx runs SB3 SAC, "
            "so its loop numbers are SB3's until the loop is switched over",
            flush=True,
        )
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="learner-loop-") as tmp:
        for k in range(args.loop_rounds):
            for method in args.loop_methods:
                learners = args.loop_learners if k % 2 == 0 else args.loop_learners[::-1]
                for learner in learners:
                    run_dir = Path(tmp) / f"{k}-{method}-{learner}"
                    sets = [
                        f"learner={learner}",
                        f"total_steps={args.loop_steps}",
                        f"initial_exploration_steps={args.loop_initial}",
                        f"eval_interval_steps={args.loop_steps}",
                        "eval_episodes=1",
                        *args.loop_set,
                    ]
                    cmd = [sys.executable, "-m", "hotgp", "train", "--task", args.loop_task]
                    cmd += ["--method", method, "--run-dir", str(run_dir), "--no-progress"]
                    for s in sets:
                        cmd += ["--set", s]
                    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
                    row: dict[str, Any] = {"round": k, "method": method, "learner": learner}
                    summary = run_dir / "summary.json"
                    if proc.returncode != 0 or not summary.exists():
                        row["error"] = proc.stderr[-1500:]
                        print(f"loop {method} {learner}: failed\n{row['error']}", flush=True)
                    else:
                        s = json.loads(summary.read_text())
                        row["seconds_per_real_step"] = s["seconds_per_real_step"]
                        row["timings"] = s["timings"]
                        print(
                            f"loop round {k} {method} learner={learner}: "
                            f"{1e3 * s['seconds_per_real_step']:.1f} ms/real step "
                            f"(learner {s['timings'].get('learner', float('nan')):.1f} s)",
                            flush=True,
                        )
                    runs.append(row)
    ratios: dict[str, Any] = {}
    for method in args.loop_methods:
        per_round = []
        for k in range(args.loop_rounds):
            t = {
                r["learner"]: r.get("seconds_per_real_step")
                for r in runs
                if r["round"] == k and r["method"] == method
            }
            if t.get("sb3") and t.get("sbx"):
                per_round.append(t["sb3"] / t["sbx"])
        if per_round:
            ratios[method] = {"speedup_sbx_over_sb3": _spread(per_round), "rounds": per_round}
    for method, r in ratios.items():
        print(
            f"loop {method}: SB3 time / SBX time per real step, median "
            f"{r['speedup_sbx_over_sb3']['median']:.2f} over {len(r['rounds'])} round(s)"
        )
    return {"loop_uses_learners": uses, "task": args.loop_task, "runs": runs, "ratios": ratios}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--seconds", type=float, default=15.0, help="per backend and size per round")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--sizes", nargs="+", default=list(DIMS), choices=list(DIMS))
    ap.add_argument("--loop", action="store_true", help="only part (c): the CLI training loop")
    ap.add_argument("--loop-task", default="sparse-reacher-c0.1")
    ap.add_argument("--loop-methods", nargs="+", default=["hot-gp", "sac"])
    ap.add_argument("--loop-learners", nargs="+", default=list(BACKENDS), choices=BACKENDS)
    ap.add_argument("--loop-steps", type=int, default=300, help="total_steps per loop run")
    ap.add_argument("--loop-initial", type=int, default=300, help="initial exploration steps")
    ap.add_argument("--loop-rounds", type=int, default=1)
    ap.add_argument("--loop-set", nargs="*", default=[], help="more --set key=value for runs")
    ap.add_argument("--out", type=Path, default=Path("runs/bench_learner.json"))
    ap.add_argument("--worker", choices=BACKENDS, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args.worker, args.threads[0])
        return
    result: dict[str, Any] = {"machine": {"cpus": os.cpu_count(), "load_avg": os.getloadavg()}}
    if args.loop:
        result["loop"] = loop_runs(args)
    else:
        result["grad_steps"] = grad_steps(args)
        print_grad_table(result["grad_steps"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
