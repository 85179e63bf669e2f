"""The task registry: every environment the loop trains on, with its reward facts.

>>> from hotgp import tasks
>>> env = tasks.make("sparse-reacher-c0.1", seed=0)
>>> spec = tasks.TASKS["sparse-reacher-c0.1"]
>>> (spec.obs_dim, spec.act_dim, spec.max_episode_steps, spec.hparams.q_lo_end)
(10, 2, 50, 0.3)

Facts per task (details and the reasons in :mod:`hotgp.tasks.mujoco`,
:mod:`hotgp.tasks.pointmaze`, :mod:`hotgp.tasks.vmas_coverage`):

================== ===== === ==== ==================================================
name               obs   act  T   reward (on the post-step state)
================== ===== === ==== ==================================================
halfcheetah         17    6  1000 Δx/dt − 0.1‖a‖² (x not observed: no reward_fn)
pusher              23    7   100 −‖obj−goal‖ − 0.1‖a‖² − 0.5‖obj−tip‖
reacher             10    2    50 −‖tip−target‖ − ‖a‖²
sparse-reacher[-cC] 10    2    50 1[‖tip−target‖ ≤ 0.05] − c‖a‖², c ∈ {0, 0.1, 0.3}
pointmaze-u          6    2   150 1[‖xy−goal‖ ≤ 0.45]
pointmaze-medium     6    2   300 1[‖xy−goal‖ ≤ 0.45]
vmas-coverage       24    4   100 shared covering reward (no reward_fn)
================== ===== === ==== ==================================================

No task terminates (all are continuing): ``terminated`` is always False and episodes end
by truncation after T steps. ``termination_fn`` is therefore all-False for imagined
rollouts, as in the reference (``no_termination``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from hotgp.config import TASK_HYPERPARAMS, TaskHyperparams
from hotgp.tasks.mujoco import (
    SPARSE_REACHER_RADIUS,
    SparseReacher,
    never_terminates,
    pusher_reward,
    reacher_reward,
    sparse_reacher_reward,
)
from hotgp.tasks.pointmaze import SUCCESS_RADIUS as POINTMAZE_RADIUS
from hotgp.tasks.pointmaze import make_pointmaze, pointmaze_reward

Array = NDArray[np.float64]
Action = NDArray[np.floating | np.integer]
"""An action as the task's Box space holds it (float32 here), not necessarily float64."""
RewardFn = Callable[[Array, Array, Array], Array]
TerminationFn = Callable[[Array, Array, Array], NDArray[np.bool_]]

__all__ = ["TASKS", "TaskSpec", "make", "task_names"]


@dataclass(frozen=True, kw_only=True)
class TaskSpec:
    """One task: how to build it, its shapes, its reward and termination facts."""

    name: str
    build: Callable[..., gym.Env[Array, Action]]
    """``build(max_episode_steps=..., **kwargs)`` returns the environment."""
    obs_dim: int
    act_dim: int
    max_episode_steps: int
    """Steps until truncation (no task terminates)."""
    reward_fn: RewardFn | None
    """``(obs, action, next_obs) -> reward``, vectorized over leading dimensions; None
    where the reward is not a function of the observations."""
    termination_fn: TerminationFn
    """``(obs, action, next_obs) -> bool`` array for imagined rollouts."""
    hparams: TaskHyperparams
    """The reference configs' per-task loop settings (:mod:`hotgp.config`)."""
    gym_id: str | None = None
    """The underlying Gymnasium id, where there is one."""
    success_radius: float | None = None
    """For the sparse tasks: the success distance of the reward."""
    requires: str | None = None
    """The optional Python package the task needs (see ``clients/requirements-tasks.txt``)."""
    reward_doc: str = ""


def _gym(gym_id: str) -> Callable[..., gym.Env[Array, Action]]:
    def build(max_episode_steps: int, **kwargs: Any) -> gym.Env[Array, Action]:
        return gym.make(gym_id, max_episode_steps=max_episode_steps, **kwargs)

    return build


def _sparse_reacher(action_penalty: float) -> Callable[..., gym.Env[Array, Action]]:
    def build(
        max_episode_steps: int, success_radius: float = SPARSE_REACHER_RADIUS, **kwargs: Any
    ) -> gym.Env[Array, Action]:
        env = gym.make("Reacher-v5", max_episode_steps=max_episode_steps, **kwargs)
        return SparseReacher(env, action_penalty=action_penalty, success_radius=success_radius)

    return build


def _vmas(max_episode_steps: int, **kwargs: Any) -> gym.Env[Array, Action]:
    from hotgp.tasks.vmas_coverage import make_vmas_coverage

    return make_vmas_coverage(max_steps=max_episode_steps, **kwargs)


def _specs() -> dict[str, TaskSpec]:
    specs = [
        TaskSpec(
            name="halfcheetah",
            gym_id="HalfCheetah-v5",
            build=_gym("HalfCheetah-v5"),
            obs_dim=17,
            act_dim=6,
            max_episode_steps=1000,
            reward_fn=None,
            termination_fn=never_terminates,
            hparams=TASK_HYPERPARAMS["halfcheetah"],
            reward_doc="(x_after - x_before)/dt - 0.1|a|^2; x is not in the observation",
        ),
        TaskSpec(
            name="pusher",
            gym_id="Pusher-v5",
            build=_gym("Pusher-v5"),
            obs_dim=23,
            act_dim=7,
            max_episode_steps=100,
            reward_fn=pusher_reward,
            termination_fn=never_terminates,
            hparams=TASK_HYPERPARAMS["pusher"],
            reward_doc="-|obj-goal| - 0.1|a|^2 - 0.5|obj-tips_arm| (post-step)",
        ),
        TaskSpec(
            name="reacher",
            gym_id="Reacher-v5",
            build=_gym("Reacher-v5"),
            obs_dim=10,
            act_dim=2,
            max_episode_steps=50,
            reward_fn=reacher_reward,
            termination_fn=never_terminates,
            hparams=TASK_HYPERPARAMS["reacher"],
            reward_doc="-|fingertip-target| - |a|^2 (post-step)",
        ),
    ]
    for suffix, c in (("", 0.0), ("-c0.1", 0.1), ("-c0.3", 0.3)):
        name = f"sparse-reacher{suffix}"
        specs.append(
            TaskSpec(
                name=name,
                gym_id="Reacher-v5",
                build=_sparse_reacher(c),
                obs_dim=10,
                act_dim=2,
                max_episode_steps=50,
                reward_fn=functools.partial(sparse_reacher_reward, action_penalty=c),
                termination_fn=never_terminates,
                hparams=TASK_HYPERPARAMS[name],
                success_radius=SPARSE_REACHER_RADIUS,
                reward_doc=f"1[|fingertip-target| <= {SPARSE_REACHER_RADIUS}] - {c}|a|^2",
            )
        )
    for name, maze, steps in (("pointmaze-u", "UMaze", 150), ("pointmaze-medium", "Medium", 300)):
        specs.append(
            TaskSpec(
                name=name,
                gym_id=f"PointMaze_{maze}-v3",
                build=functools.partial(make_pointmaze, maze),
                obs_dim=6,
                act_dim=2,
                max_episode_steps=steps,
                reward_fn=pointmaze_reward,
                termination_fn=never_terminates,
                hparams=TASK_HYPERPARAMS[name],
                success_radius=POINTMAZE_RADIUS,
                requires="gymnasium_robotics",
                reward_doc=f"1[|xy-goal| <= {POINTMAZE_RADIUS}] (post-step)",
            )
        )
    specs.append(
        TaskSpec(
            name="vmas-coverage",
            build=_vmas,
            obs_dim=24,
            act_dim=4,
            max_episode_steps=100,
            reward_fn=None,
            termination_fn=never_terminates,
            hparams=TASK_HYPERPARAMS["vmas-coverage"],
            requires="vmas",
            reward_doc="VMAS discovery shared covering reward (targets seen only via lidar)",
        )
    )
    return {s.name: s for s in specs}


TASKS: dict[str, TaskSpec] = _specs()
"""Every task, by name."""


def task_names() -> list[str]:
    """The valid task names, sorted."""
    return sorted(TASKS)


class _SeedFirstReset(gym.Wrapper[Array, Action, Array, Action], gym.utils.RecordConstructorArgs):
    """Applies ``make(..., seed=s)`` to the first ``reset()`` that names no seed.

    Gymnasium seeds an environment at ``reset(seed=...)``; this lets ``make`` take the seed
    once, so ``make(name, seed=s).reset()`` is reproducible. Later resets continue the
    environment's own RNG stream, as usual.
    """

    def __init__(self, env: gym.Env[Array, Action], seed: int) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, seed=seed)
        super().__init__(env)
        self._pending: int | None = seed

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Array, dict[str, Any]]:
        if seed is None:
            seed = self._pending
        self._pending = None
        return self.env.reset(seed=seed, options=options)


def make(name: str, seed: int | None = None, **kwargs: Any) -> gym.Env[Array, Action]:
    """Build task ``name``.

    ``seed`` seeds the first reset (if it names no seed of its own) and the action and
    observation spaces (with ``seed + 1`` and ``seed + 2``, as the reference does).
    ``max_episode_steps`` changes the truncation limit; other keyword arguments go to the
    underlying environment (e.g. ``success_radius`` for the sparse Reacher, Gymnasium's
    reward weights, or VMAS scenario options). Arguments that change the reward or the
    termination (a sparse-Reacher radius, ``continuing_task=False`` on a maze) leave the
    spec's ``reward_fn``/``termination_fn`` describing the defaults.
    """
    spec = TASKS.get(name)
    if spec is None:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(task_names())}")
    max_steps = int(kwargs.pop("max_episode_steps", spec.max_episode_steps))
    env = spec.build(max_episode_steps=max_steps, **kwargs)
    if seed is not None:
        env.action_space.seed(seed + 1)
        env.observation_space.seed(seed + 2)
        env = _SeedFirstReset(env, seed)
    return env
