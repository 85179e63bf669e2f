"""A Gymnasium environment whose dynamics and reward are the served model's.

``ModelEnv`` lets any learner train inside the model: ``reset`` draws a real start state,
``step`` sends one ``(state, action)`` row to ``hotgp/<model>/rollout`` and returns the
model's next state and reward. Each request carries a seed drawn from the environment's
own ``np_random``, so the same ``reset(seed=...)`` and actions give the same trajectory for
a fixed model version (the server's rollouts are deterministic given their seed).

Example: train SB3's TD3 in the model (the loop's learner is SAC; any other works)::

    import numpy as np
    from stable_baselines3 import TD3

    from hotgp import Client, tasks
    from hotgp.model_env import ModelEnv

    spec = tasks.TASKS["sparse-reacher"]
    client = Client(model="sparse-reacher-demo")  # a fitted model on a running hotgpd
    start_states = np.load("real_states.npy")    # real states to start from (n x d)
    env = ModelEnv(
        client,
        start_states,
        spec=spec,
        rule="hot_gp",
        rule_params={"q_lo": 0.3, "q_hi": 1.0},
        horizon=10,
        seed=0,
    )
    agent = TD3("MlpPolicy", env, seed=0, learning_starts=100)
    agent.learn(total_timesteps=5_000)

One step is one round trip to the server; for throughput the training loop batches
rollouts itself, ``ModelEnv`` is for learners that need a ``gymnasium.Env``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any, Protocol, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from hotgp.tasks import TaskSpec

Array = NDArray[np.float64]
Action = NDArray[np.floating | np.integer]
"""An action as the action space holds it (the task's, float32 for MuJoCo); ``step`` casts it."""
TerminationFn = Callable[[Array, Array, Array], Any]

_SEED_BOUND = 2**63  # request seeds are uint64 on the wire; stay in int64 for numpy


class RolloutResult(Protocol):
    next_states: Array
    rewards: Array


class RolloutClient(Protocol):
    """What ``ModelEnv`` needs from :class:`hotgp.Client` (any object with these works)."""

    def rollout(
        self,
        states: Array,
        actions: Array,
        *,
        rule: str | None = ...,
        seed: int = ...,
        **rule_params: Any,
    ) -> RolloutResult: ...

    def status(self) -> Any: ...


def _model_version(obj: Any) -> int | None:
    """The model version an object reports (``version`` or ``model_version``), if any."""
    for name in ("model_version", "version"):
        value = getattr(obj, name, None)
        if value is None and isinstance(obj, Mapping):
            value = obj.get(name)
        if value is not None:
            return int(value)
    return None


class ModelEnv(gym.Env[Array, Action]):
    """Imagined environment backed by a served model.

    Args:
        client: has ``rollout(states, actions, rule=..., seed=..., **rule_params)``
            returning an object with ``next_states`` (n × d) and ``rewards`` (n), and
            ``status()``. The model version is read from the rollout result's
            ``version``/``model_version`` if it has one, else from ``status()``.
        start_states: real states (n × d) that ``reset`` draws from, uniformly.
        spec: a :class:`hotgp.tasks.TaskSpec`; gives the spaces and the termination
            function unless they are passed explicitly.
        observation_space, action_space: the spaces (Box); required without ``spec``.
        rule, rule_params: the server sampling rule and its parameters, sent with every
            step (None = the model's default rule).
        horizon: steps until truncation.
        termination_fn: ``(obs, action, next_obs) -> bool`` (batched arrays of one row);
            None = never terminate.
        seed: seeds the first ``reset`` that names no seed.
    """

    # Gymnasium declares metadata an instance attribute, so it cannot be a ClassVar here.
    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012
    observation_space: gym.spaces.Box[np.float64]
    action_space: gym.spaces.Box

    def __init__(
        self,
        client: RolloutClient,
        start_states: Array,
        *,
        spec: TaskSpec | None = None,
        observation_space: gym.spaces.Box | None = None,
        action_space: gym.spaces.Box | None = None,
        rule: str | None = None,
        rule_params: Mapping[str, Any] | None = None,
        horizon: int | None = None,
        termination_fn: TerminationFn | None = None,
        seed: int | None = None,
    ) -> None:
        states = np.array(start_states, dtype=np.float64, copy=True)
        if states.ndim != 2 or states.shape[0] == 0:
            raise ValueError(f"start_states must be a non-empty n x d array, got {states.shape}")
        if not np.all(np.isfinite(states)):
            raise ValueError("start_states contain NaN or Inf")
        d = states.shape[1]

        if observation_space is None:
            if spec is None:
                raise ValueError("pass spec or observation_space")
            observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(spec.obs_dim,))
        if action_space is None:
            if spec is None:
                raise ValueError("pass spec or action_space")
            # The tasks' action spaces are symmetric boxes; build the real one for bounds.
            action_space = _task_action_space(spec)
        if observation_space.shape != (d,):
            raise ValueError(
                f"start_states have dim {d}, observation space is {observation_space.shape}"
            )
        if horizon is None:
            if spec is None:
                raise ValueError("pass spec or horizon")
            horizon = spec.max_episode_steps
        if horizon < 1:
            raise ValueError("horizon must be >= 1")
        if rule == "hucrl":
            # hucrl needs a per-row hallucination input eta that a plain Gymnasium action
            # does not carry; the random-search variant needs none.
            raise ValueError("ModelEnv cannot supply hucrl's eta; use rule='hucrl_search'")
        if termination_fn is None and spec is not None:
            termination_fn = spec.termination_fn

        self.client = client
        self.start_states = states
        self.observation_space = gym.spaces.Box(
            observation_space.low.astype(np.float64),
            observation_space.high.astype(np.float64),
            dtype=np.float64,
        )
        self.action_space = action_space
        self.rule = rule
        self.rule_params: dict[str, Any] = dict(rule_params or {})
        self.horizon = int(horizon)
        self.termination_fn = termination_fn
        self._pending_seed = seed
        self._state: Array | None = None
        self._steps = 0
        self._version: int | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Array, dict[str, Any]]:
        if seed is None:
            seed = self._pending_seed
        self._pending_seed = None
        super().reset(seed=seed)
        index = int(self.np_random.integers(len(self.start_states)))
        self._state = self.start_states[index].copy()
        self._steps = 0
        # One status call per episode (not per step) when rollouts carry no version.
        self._version = _model_version(self.client.status())
        return self._state.copy(), {"start_index": index, "model_version": self._version}

    def step(self, action: Action) -> tuple[Array, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        act = np.asarray(action, dtype=np.float64).reshape(1, -1)
        if act.shape[1] != self.action_space.shape[0]:
            raise ValueError(f"action has dim {act.shape[1]}, expected {self.action_space.shape}")
        # Learners may send actions outside the box (e.g. unsquashed noise); the real
        # environments clip them, so the model sees what the real env would apply.
        act = np.clip(act, self.action_space.low, self.action_space.high)
        request_seed = int(self.np_random.integers(_SEED_BOUND))
        # rule=None is left out so the client (and the model's default rule) decide.
        rule_kw: dict[str, Any] = {} if self.rule is None else {"rule": self.rule}
        result = self.client.rollout(
            self._state.reshape(1, -1), act, seed=request_seed, **rule_kw, **self.rule_params
        )
        next_states = np.asarray(result.next_states, dtype=np.float64)
        rewards = np.asarray(result.rewards, dtype=np.float64).reshape(-1)
        if next_states.shape != (1, self.start_states.shape[1]) or rewards.shape != (1,):
            raise RuntimeError(
                f"rollout returned next_states {next_states.shape} and rewards "
                f"{rewards.shape} for one row"
            )
        next_state = next_states[0]
        terminated = False
        if self.termination_fn is not None:
            done = self.termination_fn(self._state.reshape(1, -1), act, next_states)
            terminated = bool(np.asarray(done).reshape(-1)[0])
        self._state = next_state.copy()
        self._steps += 1
        truncated = self._steps >= self.horizon and not terminated
        version = _model_version(result)
        if version is not None:
            self._version = version
        info = {"model_version": self._version, "seed": request_seed}
        return next_state.copy(), float(rewards[0]), terminated, truncated, info


def _task_action_space(spec: TaskSpec) -> gym.spaces.Box:
    """The real task's action space (bounds differ per task: Pusher's is [-2, 2])."""
    from hotgp.tasks import make

    env = make(spec.name)
    try:
        space = env.action_space
        assert isinstance(space, gym.spaces.Box)
        return gym.spaces.Box(space.low, space.high, dtype=space.dtype)
    finally:
        env.close()
