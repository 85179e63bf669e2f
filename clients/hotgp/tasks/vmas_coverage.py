"""A VMAS coverage task as a single-agent Gymnasium environment.

The paper's "VMAS Coverage" task is not in the reference code (no VMAS code, config or
dependency, reference notes §5.6), so this is our own choice, documented here. We use the
VMAS ``discovery`` scenario, the coverage task VMAS ships: agents must bring targets within
their covering range; a covered target scores and respawns elsewhere.

Settings (defaults of :func:`make_vmas_coverage`, each a keyword argument):
2 agents, 4 targets, ``agents_per_target=1`` (one agent suffices to cover), covering range
0.25 in a 2 × 2 arena, shared team reward, 8 target-lidar rays per agent, no collision or
time penalty, targets respawn, 100-step episodes.

Single-agent view (one centralized controller, which is what an MBPO-style loop with one
SAC policy can train): the observation is the agents' observations concatenated
(per agent: position 2, velocity 2, 8 lidar distances; 24 in all), the action is their
actions concatenated (2 per agent, in [−1, 1]), and the reward is the shared team reward
(every agent receives the same one, so agent 0's is taken).

Facts: the reward depends on the target positions, which the observation sees only through
the lidar, so it is not a function of the observations (no ``reward_fn``). With respawning
targets the scenario never terminates; episodes are truncated at ``max_steps``.
Randomness: VMAS keeps its own torch RNG state (its ``local_seed`` context), seeded from
``reset(seed=...)``; the global torch RNG is not touched. VMAS steps torch tensors of batch
size 1 on the CPU, ~5 ms per step with one torch thread on the development machine.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
Action = NDArray[np.floating | np.integer]
"""An action as the task's Box space holds it (float32 here), not necessarily float64."""

DEFAULT_SCENARIO_KWARGS: dict[str, Any] = {
    "n_agents": 2,
    "n_targets": 4,
    "agents_per_target": 1,
    "shared_reward": True,
    "n_lidar_rays_entities": 8,
    "targets_respawn": True,
}
EPISODE_STEPS: int = 100


class VmasCoverage(gym.Env[Array, Action]):
    """Centralized single-agent wrapper of a VMAS scenario with ``num_envs=1``."""

    # Gymnasium declares metadata an instance attribute, so it cannot be a ClassVar here.
    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012
    observation_space: gym.spaces.Box[np.float64]
    action_space: gym.spaces.Box[np.float32]

    def __init__(
        self,
        scenario: str = "discovery",
        max_steps: int = EPISODE_STEPS,
        **scenario_kwargs: Any,
    ) -> None:
        import torch
        import vmas  # optional dependency: imported only for this task

        self._torch = torch
        kwargs = {**DEFAULT_SCENARIO_KWARGS, **scenario_kwargs}
        self._env = vmas.make_env(
            scenario,
            num_envs=1,
            device="cpu",
            continuous_actions=True,
            max_steps=max_steps,
            terminated_truncated=True,
            seed=0,  # replaced by the first reset(seed=...)
            **kwargs,
        )
        self.n_agents: int = self._env.n_agents
        obs_dims = [int(s.shape[0]) for s in self._env.observation_space]
        act_spaces = list(self._env.action_space)
        self._act_dims = [int(s.shape[0]) for s in act_spaces]
        self.observation_space = gym.spaces.Box(
            -np.inf, np.inf, shape=(sum(obs_dims),), dtype=np.float64
        )
        self.action_space = gym.spaces.Box(
            low=np.concatenate([s.low for s in act_spaces]).astype(np.float32),
            high=np.concatenate([s.high for s in act_spaces]).astype(np.float32),
            dtype=np.float32,
        )
        self._needs_seed = True

    def _flat(self, obs: list[Any]) -> Array:
        return np.concatenate([o[0].cpu().numpy() for o in obs]).astype(np.float64)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Array, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is None and self._needs_seed:
            # Unseeded first reset: derive VMAS's seed from Gymnasium's fresh np_random.
            seed = int(self.np_random.integers(2**31))
        self._needs_seed = False
        obs = self._env.reset(seed=seed)
        return self._flat(obs), {}

    def step(self, action: Action) -> tuple[Array, SupportsFloat, bool, bool, dict[str, Any]]:
        a = np.clip(
            np.asarray(action, dtype=np.float32), self.action_space.low, self.action_space.high
        )
        splits = np.split(a, np.cumsum(self._act_dims)[:-1])
        actions = [self._torch.as_tensor(s).reshape(1, -1) for s in splits]
        obs, rews, terminated, truncated, infos = self._env.step(actions)
        info = {k: float(v[0]) for k, v in infos[0].items()}
        return (
            self._flat(obs),
            float(rews[0][0]),
            bool(terminated[0]),
            bool(truncated[0]),
            info,
        )


def make_vmas_coverage(**kwargs: Any) -> gym.Env[Array, Action]:
    """The coverage task; keyword arguments go to the VMAS scenario (or ``max_steps``)."""
    return VmasCoverage(**kwargs)
