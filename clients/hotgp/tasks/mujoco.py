"""Gymnasium MuJoCo v5 tasks (HalfCheetah, Pusher, Reacher) and the sparse Reacher.

Reward facts (Gymnasium 1.4.0 sources, MuJoCo v5 environments):

* All three compute the reward **after** simulating the action (v5 changed this for
  Reacher and Pusher), so the reward is a function of ``(action, next_obs)``.
* HalfCheetah-v5: ``r = (x_after − x_before) / dt − 0.1·‖a‖²`` with dt = 0.05. The root's
  x position is excluded from the observation, so the reward is *not* a function of the
  observations (``next_obs[8]`` is the end-of-step x velocity, not the displacement over the
  step's 5 substeps): its :attr:`TaskSpec.reward_fn` is None and the model learns it.
* Pusher-v5: ``r = −‖obj − goal‖ − 0.1·‖a‖² − 0.5·‖obj − tips_arm‖`` on the post-step
  positions, which are ``next_obs[17:20]``, ``next_obs[20:23]`` and ``next_obs[14:17]``.
* Reacher-v5: ``r = −‖fingertip − target‖ − ‖a‖²`` on the post-step positions; the
  observation's last two entries are the x, y of ``fingertip − target`` (both bodies sit at
  z = 0.01, so the 2-D norm equals the 3-D one).

Termination facts: none of the three ever terminates (``terminated`` is always False);
episodes end only by Gymnasium's ``TimeLimit`` truncation at 1000 (HalfCheetah), 100
(Pusher) and 50 (Reacher and the sparse Reacher) steps.

Sparse Reacher
--------------
``r = 1[‖fingertip − target‖ ≤ ε] − c·‖a‖²`` on the post-step positions (like the
reference's PETS Reacher, whose reward is computed after stepping), c ∈ {0, 0.1, 0.3}.
Dynamics, observation, resets and the 50-step limit (1 s at dt = 0.02) are Reacher-v5's;
the reference's 150-step trials belong to its PETS 3-D arm (``max_episode_steps=`` changes
it). The loop's 150-step iterations are then exactly three episodes.

The reference has no sparse-Reacher code; its config says ``epsilon: 0.2`` for the PETS
Reacher3D arm, whose links sum to 0.1 + 0.4 + 0.321 + 0.168 ≈ 0.99. Reacher-v5 is a planar
arm of reach 0.1 + 0.11 = 0.21 with the target uniform in a disk of radius 0.2, so 0.2
taken literally would reward most of the workspace. We keep the reference's radius
*relative to the arm's reach*: 0.2 / 0.99 × 0.21 ≈ 0.042, rounded to **ε = 0.05**, the
usual sparse-reaching threshold (Fetch's ``distance_threshold`` and dm_control's easy
reacher target). The boundary counts as success (``≤``). Measured with uniform random
actions (300 episodes of 50 steps): at ε = 0.05, 5% of steps succeed and 49% of episodes
see at least one success (sparse, yet found by exploration); at ε = 0.2, 57% of random
steps would already succeed. Pass ``success_radius=`` to :func:`hotgp.tasks.make` for
another value (``TaskSpec.reward_fn`` uses the default radius; build your own with
:func:`sparse_reacher_reward` for another).
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray

SPARSE_REACHER_RADIUS: float = 0.05
"""Success radius of the sparse Reacher (see the module docstring for why 0.05)."""

HALFCHEETAH_CTRL_WEIGHT: float = 0.1
PUSHER_CTRL_WEIGHT: float = 0.1
PUSHER_NEAR_WEIGHT: float = 0.5
REACHER_CTRL_WEIGHT: float = 1.0

# Observation layouts (Gymnasium v5 ``_get_obs``).
REACHER_DELTA = slice(8, 10)  # fingertip − target, x and y
PUSHER_TIPS = slice(14, 17)
PUSHER_OBJECT = slice(17, 20)
PUSHER_GOAL = slice(20, 23)

Array = NDArray[np.float64]
Action = NDArray[np.floating | np.integer]
"""An action as the task's Box space holds it (float32 here), not necessarily float64."""


def _sq_norm(action: ArrayLike) -> Array:
    sq: Array = np.sum(np.square(np.asarray(action, dtype=np.float64)), axis=-1)
    return sq


def reacher_reward(obs: Array, action: Array, next_obs: Array) -> Array:
    """Reacher-v5 reward, vectorized over leading dimensions."""
    dist: Array = np.linalg.norm(np.asarray(next_obs)[..., REACHER_DELTA], axis=-1)
    return -dist - REACHER_CTRL_WEIGHT * _sq_norm(action)


def pusher_reward(obs: Array, action: Array, next_obs: Array) -> Array:
    """Pusher-v5 reward, vectorized over leading dimensions."""
    nxt = np.asarray(next_obs)
    obj = nxt[..., PUSHER_OBJECT]
    dist: Array = np.linalg.norm(obj - nxt[..., PUSHER_GOAL], axis=-1)
    near: Array = np.linalg.norm(obj - nxt[..., PUSHER_TIPS], axis=-1)
    return -dist - PUSHER_CTRL_WEIGHT * _sq_norm(action) - PUSHER_NEAR_WEIGHT * near


def sparse_reacher_reward(
    obs: Array,
    action: ArrayLike,
    next_obs: Array,
    *,
    action_penalty: float,
    success_radius: float = SPARSE_REACHER_RADIUS,
) -> Array:
    """``1[‖fingertip − target‖ ≤ ε] − c·‖a‖²`` on the post-step observation."""
    dist: Array = np.linalg.norm(np.asarray(next_obs)[..., REACHER_DELTA], axis=-1)
    return (dist <= success_radius).astype(np.float64) - action_penalty * _sq_norm(action)


def never_terminates(obs: Array, action: Array, next_obs: Array) -> NDArray[np.bool_]:
    """Termination function of continuing tasks: all False, shaped like the batch."""
    return np.zeros(np.asarray(next_obs).shape[:-1], dtype=bool)


class SparseReacher(gym.Wrapper[Array, Action, Array, Action], gym.utils.RecordConstructorArgs):
    """Reacher-v5 with the sparse reward above; dynamics, observation and limits unchanged.

    ``info`` keeps Reacher's ``reward_dist``/``reward_ctrl`` and adds ``distance``,
    ``success`` and ``dense_reward`` (Reacher's own reward, for diagnostics).
    """

    def __init__(
        self,
        env: gym.Env[Array, Action],
        action_penalty: float = 0.0,
        success_radius: float = SPARSE_REACHER_RADIUS,
    ) -> None:
        if action_penalty < 0:
            raise ValueError("action_penalty must be >= 0")
        if success_radius <= 0:
            raise ValueError("success_radius must be > 0")
        # Recorded so gym.make(env.spec) (used by Gymnasium's env checker) can rebuild it.
        gym.utils.RecordConstructorArgs.__init__(
            self, action_penalty=action_penalty, success_radius=success_radius
        )
        super().__init__(env)
        self.action_penalty = float(action_penalty)
        self.success_radius = float(success_radius)

    def step(self, action: Action) -> tuple[Array, SupportsFloat, bool, bool, dict[str, Any]]:
        next_obs, dense, terminated, truncated, info = self.env.step(action)
        dist = float(np.linalg.norm(next_obs[REACHER_DELTA]))
        # The penalty uses the action as given, like Reacher's own reward_ctrl (MuJoCo clips
        # out-of-range controls, but the learners here only send in-range actions).
        reward = float(
            sparse_reacher_reward(
                next_obs,  # unused: the reward depends on the post-step state only
                action,
                next_obs,
                action_penalty=self.action_penalty,
                success_radius=self.success_radius,
            )
        )
        info = {
            **info,
            "distance": dist,
            "success": dist <= self.success_radius,
            "dense_reward": float(dense),
        }
        return next_obs, reward, terminated, truncated, info
