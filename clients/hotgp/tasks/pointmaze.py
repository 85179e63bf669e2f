"""Sparse PointMaze (gymnasium-robotics ``PointMaze_UMaze-v3`` / ``PointMaze_Medium-v3``).

The goal-conditioned Dict observation becomes one flat vector
``[x, y, vx, vy, goal_x, goal_y]`` (``observation`` then ``desired_goal``; ``achieved_goal``
is dropped since it repeats ``x, y``), so a model of ``s → s'`` and a plain SAC policy see
the goal.

Facts (gymnasium-robotics 1.4.2, matching the reference's ``sparse_point_robot``):

* Reward, after the step: ``1`` if ``‖(x, y) − goal‖ ≤ 0.45`` else ``0`` (``reward_type =
  "sparse"``). The goal is fixed within an episode (``reset_target=False``), so it is a
  function of ``next_obs`` alone.
* ``continuing_task=True``: reaching the goal does not terminate; ``terminated`` is always
  False and the agent keeps earning 1 per step while it stays within 0.45 of the goal.
* Episodes are truncated at 150 steps on the U-maze (the reference's ``trial_length``) and
  at 300 on the Medium maze, which the reference lacks: 150 scaled by the 2× longer limit
  gymnasium-robotics registers for Medium (600) than for U (300).
* Resets: goal = a random free cell's centre + U(±0.25) per axis; start = a random free
  cell more than 0.5 from the goal + U(±0.25); zero velocity. Physics: a 2-DoF slide-joint
  ball, actions in [−1, 1]², velocities clipped to ±5, dt = 0.01.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

SUCCESS_RADIUS: float = 0.45
"""gymnasium-robotics' (and the reference's) success distance for the sparse reward."""

POSITION = slice(0, 2)
GOAL = slice(4, 6)

Array = NDArray[np.float64]
Action = NDArray[np.floating | np.integer]
"""An action as the task's Box space holds it (float32 here), not necessarily float64."""


def pointmaze_reward(obs: Array, action: Array, next_obs: Array) -> Array:
    """Sparse reward on the post-step flat observation, vectorized over leading dims."""
    nxt = np.asarray(next_obs)
    dist: Array = np.linalg.norm(nxt[..., POSITION] - nxt[..., GOAL], axis=-1)
    return (dist <= SUCCESS_RADIUS).astype(np.float64)


class FlatGoalObservation(
    gym.ObservationWrapper[Array, Action, dict[str, Array]], gym.utils.RecordConstructorArgs
):
    """Flattens a goal Dict observation to ``[observation, desired_goal]``."""

    def __init__(self, env: gym.Env[dict[str, Array], Action]) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)  # lets gym.make(env.spec) rebuild it
        super().__init__(env)
        space = env.observation_space
        assert isinstance(space, gym.spaces.Dict), "expects a goal-conditioned Dict space"
        parts = [space["observation"], space["desired_goal"]]
        assert all(isinstance(p, gym.spaces.Box) for p in parts)
        self.observation_space = gym.spaces.Box(
            low=np.concatenate([p.low for p in parts]),
            high=np.concatenate([p.high for p in parts]),
            dtype=np.float64,
        )

    def observation(self, observation: dict[str, Array]) -> Array:
        return np.concatenate([observation["observation"], observation["desired_goal"]]).astype(
            np.float64
        )

    def step(self, action: Action) -> tuple[Array, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        # gymnasium annotates Wrapper.env with the wrapper's own observation type (Array);
        # it is the inner env, whose observation is the Dict.
        flat = self.observation(obs)  # type: ignore[arg-type]
        # gymnasium-robotics returns the reward as a 0-d numpy array; SB3 and the checker
        # expect a Python float.
        return flat, float(reward), bool(terminated), bool(truncated), info


def make_pointmaze(maze: str, max_episode_steps: int, **kwargs: Any) -> gym.Env[Array, Action]:
    """The flat sparse PointMaze ``maze`` ("UMaze" or "Medium")."""
    import gymnasium_robotics  # optional dependency: imported only for the maze tasks

    gym.register_envs(gymnasium_robotics)
    options: dict[str, Any] = {"continuing_task": True, "reset_target": False}
    options.update(kwargs)
    if options.get("reward_type", "sparse") != "sparse":
        raise ValueError("the pointmaze tasks are sparse; reward_type cannot be changed")
    env = gym.make(f"PointMaze_{maze}-v3", max_episode_steps=max_episode_steps, **options)
    return FlatGoalObservation(env)
