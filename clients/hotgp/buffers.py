"""The training loop's buffers: SB3 replay buffers the loop fills in bulk and
checkpoints, a router that mixes real and imagined rows per batch, and the real data in
arrival order (what the server is sent)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples

Array = NDArray[np.float64]


class ImaginedBuffer(ReplayBuffer):
    """SB3's replay buffer with a vectorized ``extend``, a count of sampled rows and a
    compact state for checkpoints."""

    drawn: int = 0
    """Rows handed to the learner so far (shows which data it actually trained on)."""

    def sample(self, batch_size: int, env: Any = None) -> ReplayBufferSamples:
        self.drawn += batch_size
        return super().sample(batch_size, env)

    def extend(
        self,
        obs: Array,
        next_obs: Array,
        scaled_actions: Array,
        rewards: Array,
        dones: NDArray[np.bool_],
    ) -> None:
        n = len(obs)
        if n == 0:
            return
        if n > self.buffer_size:  # only the newest rows survive a FIFO anyway
            obs, next_obs, scaled_actions, rewards, dones = (
                x[-self.buffer_size :] for x in (obs, next_obs, scaled_actions, rewards, dones)
            )
            n = self.buffer_size
        idx = (self.pos + np.arange(n)) % self.buffer_size
        self.observations[idx, 0] = obs
        self.next_observations[idx, 0] = next_obs
        self.actions[idx, 0] = scaled_actions
        self.rewards[idx, 0] = rewards
        self.dones[idx, 0] = dones
        self.timeouts[idx, 0] = 0.0
        if self.pos + n >= self.buffer_size:
            self.full = True
        self.pos = (self.pos + n) % self.buffer_size

    _ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones")

    def state(self) -> dict[str, Any]:
        """The filled rows, position and counters (what a checkpoint needs)."""
        n = self.size()
        return {
            "pos": self.pos,
            "full": self.full,
            "drawn": self.drawn,
            **{k: getattr(self, k)[:n].copy() for k in self._ARRAYS},
        }

    def load_state(self, st: Mapping[str, Any]) -> None:
        n = len(st["observations"])
        if n > self.buffer_size:
            raise ValueError(f"checkpointed buffer has {n} rows, capacity {self.buffer_size}")
        for k in self._ARRAYS:
            getattr(self, k)[:n] = st[k]
        self.timeouts[:n] = 0.0
        self.pos, self.full, self.drawn = int(st["pos"]), bool(st["full"]), int(st["drawn"])


class MixedBuffer(ReplayBuffer):
    """Samples a fixed share of each batch from real data and the rest from imagination."""

    def __init__(self, imagined: ImaginedBuffer, real: ImaginedBuffer, real_ratio: float):
        # No storage of its own: it only routes ``sample``.
        self.imagined, self.real, self.real_ratio = imagined, real, real_ratio
        self.device = imagined.device

    def size(self) -> int:
        return self.imagined.size()

    def sample(self, batch_size: int, env: Any = None) -> ReplayBufferSamples:
        n_real = round(batch_size * self.real_ratio) if self.real.size() else 0
        parts = []
        if n_real:
            parts.append(self.real.sample(n_real, env))
        if batch_size - n_real:
            parts.append(self.imagined.sample(batch_size - n_real, env))
        if len(parts) == 1:
            return parts[0]
        # Optional fields (e.g. n-step ``discounts``) are None in both parts.
        return ReplayBufferSamples(
            *(
                None if any(x is None for x in xs) else torch.cat(xs)
                for xs in zip(*parts, strict=True)
            )
        )


class RealData:
    """Every real transition in arrival order (the rows the server is sent)."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int) -> None:
        self.s = np.zeros((capacity, obs_dim))
        self.a = np.zeros((capacity, act_dim))
        self.s2 = np.zeros((capacity, obs_dim))
        self.r = np.zeros(capacity)
        self.n = 0

    def add(self, s: Array, a: Array, r: float, s2: Array) -> None:
        if self.n == len(self.s):  # grow: the real data keeps everything
            for name in ("s", "a", "s2", "r"):
                x = getattr(self, name)
                setattr(self, name, np.concatenate([x, np.zeros_like(x)]))
        self.s[self.n], self.a[self.n], self.r[self.n], self.s2[self.n] = s, a, r, s2
        self.n += 1

    def rows(self, start: int) -> tuple[Array, Array, Array, Array]:
        """Copies of the rows from ``start`` on (what the server has not acknowledged)."""
        sl = slice(start, self.n)
        return self.s[sl].copy(), self.a[sl].copy(), self.s2[sl].copy(), self.r[sl].copy()

    def state(self) -> dict[str, Array]:
        return {k: getattr(self, k)[: self.n].copy() for k in ("s", "a", "s2", "r")}

    def load_state(self, st: Mapping[str, Array]) -> None:
        self.n = len(st["r"])
        for k in ("s", "a", "s2", "r"):
            x = np.zeros((max(self.n, len(getattr(self, k))), *st[k].shape[1:]))
            x[: self.n] = st[k]
            setattr(self, k, x)
