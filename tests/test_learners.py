"""The SAC learners (SB3 and SBX) behind one interface: training from a buffer the loop
owns, frozen policy snapshots, exact resume from ``state_dict``, and acting.

Tiny networks (hidden 32, batch 64) on sparse Reacher's spaces, with a buffer of real
random-action transitions. SB3's buffer draws rows from numpy's global RNG, so every test
that compares two runs seeds it (``np.random.seed`` / ``set_state``) after building the
learners (building one reseeds it).
"""

from __future__ import annotations

import dataclasses
import pickle
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from hotgp import tasks
from hotgp.config import TrainConfig, resolve
from hotgp.learners import LOSS_KEYS, Learner, make_learner
from hotgp.train import HallucinatedControl, ImaginedBuffer, MixedBuffer
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples

BACKENDS = ("sb3", "sbx")
G = 10  # gradient steps per train() call (one jit compilation per backend and size)
TASK = "sparse-reacher"


def _cfg(backend: str, **kw: Any) -> TrainConfig:
    # The task row's target_update_interval (4) exercises the skipped soft updates.
    return resolve(TASK, "sac", learner=backend, sac_hidden_size=32, sac_batch_size=64, **kw)


def _fill(buf: ReplayBuffer, env: gym.Env, n: int, seed: int) -> None:
    """``n`` real transitions of uniform random actions (scaled to [-1, 1] as SAC stores)."""
    box = env.action_space
    assert isinstance(box, gym.spaces.Box)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    for _ in range(n):
        a = env.action_space.sample()
        obs2, r, term, trunc, _ = env.step(a)
        scaled = 2.0 * (a - box.low) / (box.high - box.low) - 1.0
        buf.add(obs, obs2, scaled, np.array([r]), np.array([term]), [{}])
        obs = obs2
        if term or trunc:
            obs, _ = env.reset()


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread() -> Iterator[None]:
    # As the loop runs SB3 (RunOptions.torch_threads); tiny nets only lose by threading.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def env() -> gym.Env:
    return tasks.make(TASK, seed=0)


@pytest.fixture(scope="module")
def buffer(env: gym.Env) -> ReplayBuffer:
    buf = ReplayBuffer(2000, env.observation_space, env.action_space, device="cpu")
    _fill(buf, env, 400, seed=1)
    return buf


def _learner(backend: str, env: gym.Env, buffer: Any) -> Learner:
    learner = make_learner(_cfg(backend), env)
    learner.replay_buffer = buffer
    return learner


def _flat(state: dict[str, Any]) -> dict[str, np.ndarray]:
    """Every array in a state dict, by its path."""
    out: dict[str, np.ndarray] = {}

    def walk(x: Any, path: str) -> None:
        if isinstance(x, dict):
            for k, v in x.items():
                walk(v, f"{path}/{k}")
        elif isinstance(x, list | tuple):
            for i, v in enumerate(x):
                walk(v, f"{path}/{i}")
        elif isinstance(x, np.ndarray | np.generic | int | float):
            out[path] = np.asarray(x)

    walk(state, "")
    return out


@pytest.mark.parametrize("backend", BACKENDS)
def test_trains_from_a_replaced_buffer(backend: str, env: gym.Env, buffer: ReplayBuffer) -> None:
    learner = _learner(backend, env, buffer)
    assert learner.backend == backend and learner.n_updates == 0
    before = learner.predict(np.zeros(10), deterministic=True)
    for _ in range(3):
        losses = learner.train(G)
        assert set(losses) == set(LOSS_KEYS)
        assert all(np.isfinite(v) for v in losses.values()), losses
    assert learner.n_updates == 3 * G
    assert 0.0 < losses["ent_coef"] < 0.2  # auto-tuned down from 0.2 (target entropy -0.05)
    assert not np.allclose(learner.predict(np.zeros(10), deterministic=True), before)


class _Recorder(ImaginedBuffer):
    """Records the batch size of every ``sample`` call."""

    def __init__(self, *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.calls: list[int] = []

    def sample(self, batch_size: int, env: Any = None) -> ReplayBufferSamples:
        self.calls.append(batch_size)
        return super().sample(batch_size, env)


@pytest.mark.parametrize("backend", BACKENDS)
def test_every_gradient_step_gets_its_share_of_a_mixed_buffer(
    backend: str, env: gym.Env, buffer: ReplayBuffer
) -> None:
    # MixedBuffer has no storage of its own; SBX's own train() would draw G batches in one
    # call and give the first steps only real rows.
    spaces = (env.observation_space, env.action_space)
    real, imagined = _Recorder(500, *spaces, device="cpu"), _Recorder(500, *spaces, device="cpu")
    for b in (real, imagined):
        b.extend(
            buffer.observations[:300, 0],
            buffer.next_observations[:300, 0],
            buffer.actions[:300, 0],
            buffer.rewards[:300, 0],
            buffer.dones[:300, 0].astype(bool),
        )
    learner = _learner(backend, env, MixedBuffer(imagined, real, real_ratio=0.25))
    losses = learner.train(G)
    assert all(np.isfinite(v) for v in losses.values())
    assert real.calls == [16] * G and imagined.calls == [48] * G
    assert real.drawn == 16 * G and imagined.drawn == 48 * G


class _InOrder(ReplayBuffer):
    """Hands out rows in storage order, so one big sample equals consecutive small ones."""

    next_row = 0

    def sample(self, batch_size: int, env: Any = None) -> ReplayBufferSamples:
        idx = (self.next_row + np.arange(batch_size)) % self.size()
        self.next_row += batch_size
        return self._get_samples(idx, env)


def test_sbx_update_loop_equals_sbx_own_train(env: gym.Env, buffer: ReplayBuffer) -> None:
    # With a soft update every step (SBX's only schedule) and the same rows, the learner's
    # update loop must be SBX's SAC.train step for step.
    def in_order() -> _InOrder:
        buf = _InOrder(2000, env.observation_space, env.action_space, device="cpu")
        _fill(buf, env, 400, seed=1)
        return buf

    cfg = _cfg("sbx", sac_target_update_interval=1)
    ours, theirs = make_learner(cfg, env), make_learner(cfg, env)
    ours.replay_buffer, theirs.replay_buffer = in_order(), in_order()
    for _ in range(3):
        ours.train(G)
        theirs.algorithm.train(G, cfg.sac_batch_size)  # type: ignore[attr-defined]
    fa, fb = _flat(ours.state_dict()), _flat(theirs.state_dict())
    for path in fa:
        np.testing.assert_allclose(fa[path], fb[path], rtol=1e-5, atol=1e-6, err_msg=path)


@pytest.mark.parametrize("backend", BACKENDS)
def test_policy_snapshot_is_frozen_seeded_and_thread_safe(
    backend: str, env: gym.Env, buffer: ReplayBuffer
) -> None:
    learner = _learner(backend, env, buffer)
    learner.train(G)
    saved = learner.state_dict()
    snap = learner.policy_snapshot()
    obs = np.asarray(buffer.observations[:50, 0], dtype=np.float64)
    first = snap(obs)
    assert first.shape == (50, 2) and first.dtype == np.float64
    assert np.all(np.abs(first) <= 1.0)
    assert not np.allclose(snap(obs), first)  # stochastic: fresh noise per call

    # The snapshot keeps acting from another thread while the original trains on.
    with ThreadPoolExecutor(max_workers=1) as pool:
        fut = pool.submit(lambda: [snap(obs) for _ in range(5)])
        learner.train(G)
        later = fut.result()[-1]
    learner.train(G)
    after_training = snap(obs)
    assert not np.allclose(
        learner.policy_snapshot()(obs), learner.policy_snapshot()(obs)
    )  # each new snapshot has its own seed

    # A learner restored to the snapshot's moment gives the same snapshot, draw for draw:
    # so the old one neither moved with training nor shared noise with it.
    twin = _learner(backend, env, buffer)
    twin.load_state_dict(saved)
    twin_snap = twin.policy_snapshot()
    draws = [twin_snap(obs) for _ in range(8)]
    np.testing.assert_array_equal(draws[0], first)
    np.testing.assert_array_equal(draws[6], later)
    np.testing.assert_array_equal(draws[7], after_training)
    # ... while the trained policy itself did move.
    assert not np.allclose(
        learner.predict(obs, deterministic=True), twin.predict(obs, deterministic=True)
    )


@pytest.mark.parametrize("backend", BACKENDS)
def test_resume_from_state_dict_continues_exactly(
    backend: str, env: gym.Env, buffer: ReplayBuffer
) -> None:
    k = 3  # train() calls before and after the save point
    a = _learner(backend, env, buffer)
    b = _learner(backend, env, buffer)  # built before any sampling: construction reseeds numpy
    np.random.seed(123)
    for _ in range(k):
        a.train(G)
    state = pickle.loads(pickle.dumps(a.state_dict()))  # numpy and Python objects only
    np_rng = np.random.get_state()  # the buffer's sampling RNG, saved by the loop
    losses_a = [a.train(G) for _ in range(k)]
    act_a = a.predict(np.zeros((4, 10)), deterministic=False)  # the policy-noise RNG too

    b.load_state_dict(state)
    assert b.n_updates == k * G
    np.random.set_state(np_rng)
    losses_b = [b.train(G) for _ in range(k)]
    act_b = b.predict(np.zeros((4, 10)), deterministic=False)

    for la, lb in zip(losses_a, losses_b, strict=True):
        for key in LOSS_KEYS:
            assert la[key] == pytest.approx(lb[key], rel=1e-6, abs=1e-6)
    np.testing.assert_allclose(act_a, act_b, rtol=1e-6, atol=1e-6)
    fa, fb = _flat(a.state_dict()), _flat(b.state_dict())
    assert fa.keys() == fb.keys()
    for path in fa:
        np.testing.assert_allclose(fa[path], fb[path], rtol=1e-6, atol=1e-6, err_msg=path)
    # ... and the saved state was a copy, not a view of a's live parameters.
    changed = [p for p, x in _flat(state).items() if not np.array_equal(x, fa[p])]
    assert any("actor" in p or "policy" in p for p in changed)


@pytest.mark.parametrize("backend", BACKENDS)
def test_predict_shapes_bounds_and_determinism(backend: str, env: gym.Env) -> None:
    learner = make_learner(_cfg(backend), env)
    obs = np.random.default_rng(0).normal(size=(7, 10))
    one = learner.predict(obs[0], deterministic=True)
    many = learner.predict(obs, deterministic=True)
    assert one.shape == (2,) and many.shape == (7, 2)
    assert one.dtype == np.float64 and many.dtype == np.float64
    np.testing.assert_array_equal(learner.predict(obs, deterministic=True), many)
    np.testing.assert_allclose(many[0], one, rtol=1e-6, atol=1e-6)
    box = env.action_space
    assert isinstance(box, gym.spaces.Box)
    noisy = learner.predict(obs, deterministic=False)
    assert np.all(noisy >= box.low) and np.all(noisy <= box.high)
    assert not np.allclose(noisy, learner.predict(obs, deterministic=False))
    a = np.random.default_rng(1).uniform(box.low, box.high, size=(5, 2))
    np.testing.assert_allclose(learner.unscale_action(learner.scale_action(a)), a, atol=1e-12)
    np.testing.assert_allclose(learner.scale_action(box.high), np.ones(2), atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_hallucinated_control_widens_the_actions(backend: str) -> None:
    wide = HallucinatedControl(tasks.make(TASK, seed=0), state_dim=10)
    learner = make_learner(_cfg(backend), wide)
    assert learner.predict(np.zeros(10), deterministic=True).shape == (12,)
    assert learner.policy_snapshot()(np.zeros((3, 10))).shape == (3, 12)


def test_unknown_backend_and_foreign_state_are_rejected(env: gym.Env) -> None:
    bad: Any = "cleanrl"
    with pytest.raises(ValueError, match="unknown learner"):
        make_learner(dataclasses.replace(_cfg("sb3"), learner=bad), env)
    sb3 = make_learner(_cfg("sb3"), env)
    sbx = make_learner(_cfg("sbx"), env)
    with pytest.raises(ValueError, match="not 'sbx'"):
        sbx.load_state_dict(sb3.state_dict())
