"""Collect uniform-random-policy transitions from Gymnasium MuJoCo v5 tasks.

Each task's file ``data/<task>.npz`` holds ``states``, ``actions``, ``next_states`` and
``rewards`` (float64). Episodes are reset on termination or truncation; ``next_states``
is always the observation returned by the step (never the post-reset one). Observations
are kept raw: for Reacher-v5 they include the target position and the
fingertip-minus-target vector.

Usage: ``python bench/quality/collect.py [--tasks Reacher-v5 HalfCheetah-v5] [--n 6000]``
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np

DATA_DIR = Path(__file__).resolve().parent / "data"
DEFAULT_TASKS = ("Reacher-v5", "HalfCheetah-v5")
DEFAULT_N = 6000
DEFAULT_SEED = 0


def data_path(task: str) -> Path:
    return DATA_DIR / f"{task}.npz"


def collect(task: str, n: int, seed: int) -> dict[str, np.ndarray]:
    """Step ``task`` with uniform random actions for ``n`` transitions."""
    env = gym.make(task)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    states, actions, next_states, rewards = [], [], [], []
    for _ in range(n):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        states.append(obs)
        actions.append(action)
        next_states.append(next_obs)
        rewards.append(reward)
        # Later resets continue the seeded RNG of the first one.
        obs = env.reset()[0] if terminated or truncated else next_obs
    env.close()
    return {
        "states": np.asarray(states, dtype=np.float64),
        "actions": np.asarray(actions, dtype=np.float64),
        "next_states": np.asarray(next_states, dtype=np.float64),
        "rewards": np.asarray(rewards, dtype=np.float64),
    }


def load_or_collect(
    task: str, n: int = DEFAULT_N, seed: int = DEFAULT_SEED
) -> dict[str, np.ndarray]:
    """Load ``data/<task>.npz`` if it has at least ``n`` transitions, else collect it."""
    path = data_path(task)
    if path.exists():
        with np.load(path) as f:
            data = {k: f[k] for k in f.files}
        if len(data["rewards"]) >= n and int(data.get("seed", seed)) == seed:
            return {k: v[:n] for k, v in data.items() if k != "seed"}
    data = collect(task, n, seed)
    DATA_DIR.mkdir(parents=True, exist_ok=True)
    np.savez(path, seed=np.int64(seed), **data)
    return data


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    parser.add_argument("--n", type=int, default=DEFAULT_N)
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED)
    args = parser.parse_args()
    for task in args.tasks:
        data = collect(task, args.n, args.seed)
        DATA_DIR.mkdir(parents=True, exist_ok=True)
        np.savez(data_path(task), seed=np.int64(args.seed), **data)
        s, a = data["states"], data["actions"]
        print(f"{task}: {len(s)} transitions, d={s.shape[1]}, m={a.shape[1]} -> {data_path(task)}")


if __name__ == "__main__":
    main()
