"""Reward, termination, shape and seeding facts of every task in ``hotgp.tasks``."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hotgp import tasks
from hotgp.tasks.mujoco import SPARSE_REACHER_RADIUS

ALL_TASKS = tasks.task_names()
WITH_REWARD_FN = [n for n in ALL_TASKS if tasks.TASKS[n].reward_fn is not None]
SPARSE_REACHERS = {"sparse-reacher": 0.0, "sparse-reacher-c0.1": 0.1, "sparse-reacher-c0.3": 0.3}


def _random_transitions(name: str, n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """n transitions of random actions, resetting on truncation."""
    env = tasks.make(name, seed=seed)
    obs, _ = env.reset()
    rows: dict[str, list[Any]] = {"obs": [], "act": [], "next": [], "rew": []}
    for _ in range(n):
        act = env.action_space.sample()
        nxt, rew, terminated, truncated, _ = env.step(act)
        for key, val in zip(rows, (obs, act, nxt, rew), strict=True):
            rows[key].append(val)
        obs = env.reset()[0] if terminated or truncated else nxt
    env.close()
    return {k: np.asarray(v, dtype=np.float64) for k, v in rows.items()}


def test_registry_lists_every_task() -> None:
    assert set(ALL_TASKS) == {
        "halfcheetah",
        "pusher",
        "reacher",
        "sparse-reacher",
        "sparse-reacher-c0.1",
        "sparse-reacher-c0.3",
        "pointmaze-u",
        "pointmaze-medium",
        "vmas-coverage",
    }
    for name, spec in tasks.TASKS.items():
        assert spec.name == name


def test_unknown_task_names_the_valid_ones() -> None:
    with pytest.raises(ValueError, match="unknown task 'ant'") as err:
        tasks.make("ant")
    for name in ALL_TASKS:
        assert name in str(err.value)


@pytest.mark.parametrize("name", ALL_TASKS)
def test_shapes_and_episode_length(name: str) -> None:
    """Spaces match the spec; never terminated, truncated exactly at the episode length."""
    spec = tasks.TASKS[name]
    env = tasks.make(name, seed=0)
    assert env.observation_space.shape == (spec.obs_dim,)
    assert env.action_space.shape == (spec.act_dim,)
    obs, _ = env.reset()
    assert obs.shape == (spec.obs_dim,) and obs.dtype == np.float64
    for t in range(1, spec.max_episode_steps + 1):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert obs.shape == (spec.obs_dim,)
        assert isinstance(reward, float)
        assert not terminated, f"{name} terminated at step {t}"
        assert truncated == (t == spec.max_episode_steps), f"{name} truncated={truncated} at {t}"
    env.close()


def test_episode_length_override() -> None:
    env = tasks.make("pointmaze-u", seed=0, max_episode_steps=3)
    env.reset()
    flags = [env.step(env.action_space.sample())[3] for _ in range(3)]
    assert flags == [False, False, True]


@pytest.mark.parametrize("name", ALL_TASKS)
def test_termination_fn_is_all_false_and_batched(name: str) -> None:
    spec = tasks.TASKS[name]
    obs = np.zeros((7, spec.obs_dim))
    act = np.zeros((7, spec.act_dim))
    done = spec.termination_fn(obs, act, obs)
    assert done.shape == (7,) and done.dtype == np.bool_ and not done.any()


@pytest.mark.parametrize("name", ALL_TASKS)
def test_same_seed_same_start_and_trajectory(name: str) -> None:
    def rollout(seed: int) -> np.ndarray:
        env = tasks.make(name, seed=seed)
        first, _ = env.reset()
        out = [first]
        for _ in range(5):
            out.append(env.step(env.action_space.sample())[0])
        env.close()
        return np.stack(out)

    a, b, c = rollout(3), rollout(3), rollout(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a[0], c[0]), "different seeds gave the same first observation"


@pytest.mark.parametrize("name", WITH_REWARD_FN)
def test_reward_fn_matches_env_on_random_transitions(name: str) -> None:
    data = _random_transitions(name, 120)
    predicted = tasks.TASKS[name].reward_fn(data["obs"], data["act"], data["next"])  # type: ignore[misc]
    assert predicted.shape == (120,)
    np.testing.assert_allclose(predicted, data["rew"], rtol=1e-6, atol=1e-12)
    # Rows one at a time give the same numbers as the batch.
    single = [
        tasks.TASKS[name].reward_fn(o, a, n)  # type: ignore[misc]
        for o, a, n in zip(data["obs"][:5], data["act"][:5], data["next"][:5], strict=True)
    ]
    np.testing.assert_allclose(single, predicted[:5])


def test_dense_reward_fns_are_not_constant() -> None:
    """Guards the test above: the transitions really exercise the reward."""
    for name in ("reacher", "pusher"):
        assert np.ptp(_random_transitions(name, 60)["rew"]) > 1e-3


# ---- known states ----------------------------------------------------------------------


def _reacher_at(
    env: gym.Env[Any, Any], offset: tuple[float, float], angles: tuple[float, float] = (0.4, -0.7)
) -> np.ndarray:
    """Arm at rest at ``angles``, target at fingertip + ``offset``; returns the obs."""
    u = env.unwrapped
    qpos = np.zeros(u.model.nq)
    qpos[:2] = angles
    u.set_state(qpos, np.zeros(u.model.nv))
    tip = u.get_body_com("fingertip")[:2].copy()
    # The target's slide joints have ref = their body's default position, so qpos = world xy.
    qpos[2:4] = tip + np.asarray(offset)
    u.set_state(qpos, np.zeros(u.model.nv))
    np.testing.assert_allclose(u.get_body_com("target")[:2], qpos[2:4], atol=1e-12)
    return u._get_obs()


def test_reacher_known_state() -> None:
    env = tasks.make("reacher", seed=0)
    env.reset()
    obs = _reacher_at(env, (0.03, -0.04))
    np.testing.assert_allclose(obs[8:10], [-0.03, 0.04], atol=1e-12)
    action = np.array([0.0, 0.0], dtype=np.float32)
    nxt, reward, *_ = env.step(action)
    # At rest with zero torque nothing moves: reward = -|(0.03, -0.04)| = -0.05.
    assert reward == pytest.approx(-0.05, abs=1e-9)
    assert tasks.TASKS["reacher"].reward_fn(obs, action, nxt) == pytest.approx(reward, rel=1e-9)  # type: ignore[misc]


@pytest.mark.parametrize("name", list(SPARSE_REACHERS))
def test_sparse_reacher_hand_computed(name: str) -> None:
    c = SPARSE_REACHERS[name]
    spec = tasks.TASKS[name]
    assert spec.success_radius == SPARSE_REACHER_RADIUS == 0.05
    r = spec.reward_fn
    assert r is not None
    a = np.array([0.6, -0.8])  # |a|^2 = 1
    obs = np.zeros(10)

    def at(dist: float) -> np.ndarray:
        nxt = np.zeros(10)
        nxt[8:10] = dist * np.array([0.6, 0.8])
        return nxt

    assert r(obs, a, at(0.0)) == pytest.approx(1.0 - c)
    assert r(obs, a, at(1.0)) == pytest.approx(-c)
    nxt_boundary = np.zeros(10)
    nxt_boundary[8] = SPARSE_REACHER_RADIUS  # exactly on the radius counts as success
    assert r(obs, a, nxt_boundary) == pytest.approx(1.0 - c)
    assert r(obs, a, at(SPARSE_REACHER_RADIUS * (1 + 1e-9))) == pytest.approx(-c)
    batch = r(np.zeros((3, 10)), np.stack([a, a, 0 * a]), np.stack([at(0), at(1), at(1)]))
    np.testing.assert_allclose(batch, [1 - c, -c, 0.0])


@pytest.mark.parametrize("name", list(SPARSE_REACHERS))
def test_sparse_reacher_env_on_known_states(name: str) -> None:
    c = SPARSE_REACHERS[name]
    zero = np.zeros(2, dtype=np.float32)
    cases = [
        ((0.0, 0.0), zero, 1.0),  # fingertip exactly on the target
        ((0.3, 0.0), zero, 0.0),  # far away
        ((0.0, SPARSE_REACHER_RADIUS * (1 - 1e-6)), zero, 1.0),  # just inside the radius
        ((0.0, SPARSE_REACHER_RADIUS * (1 + 1e-6)), zero, 0.0),  # just outside
    ]
    for offset, action, success in cases:
        env = tasks.make(name, seed=0)
        env.reset()
        obs = _reacher_at(env, offset)
        nxt, reward, _, _, info = env.step(action)
        assert reward == pytest.approx(success, abs=1e-12), offset
        assert info["success"] is bool(success)
        assert tasks.TASKS[name].reward_fn(obs, action, nxt) == reward  # type: ignore[misc]
    # A nonzero action: the penalty enters; the arm barely moves in one 0.02 s step, so a
    # target on the fingertip is still within the radius afterwards.
    env = tasks.make(name, seed=0)
    env.reset()
    _reacher_at(env, (0.0, 0.0))
    action = np.array([0.5, -0.5], dtype=np.float32)
    nxt, reward, _, _, info = env.step(action)
    assert info["distance"] < SPARSE_REACHER_RADIUS
    assert reward == pytest.approx(1.0 - c * 0.5, abs=1e-7)
    assert info["dense_reward"] == pytest.approx(-info["distance"] - 0.5, abs=1e-6)


def test_sparse_reacher_radius_kwarg() -> None:
    env = tasks.make("sparse-reacher", seed=0, success_radius=0.2)
    env.reset()
    _reacher_at(env, (0.1, 0.0))
    assert env.step(np.zeros(2, dtype=np.float32))[1] == 1.0
    with pytest.raises(ValueError, match="success_radius"):
        tasks.make("sparse-reacher", success_radius=0.0)


def test_pusher_known_state() -> None:
    env = tasks.make("pusher", seed=0)
    env.reset()
    u = env.unwrapped
    qpos = u.init_qpos.copy()
    qpos[-4:-2] = [-0.2, 0.1]  # object (cylinder) offset from its body's origin
    qpos[-2:] = [0.0, 0.0]  # goal
    u.set_state(qpos, np.zeros(u.model.nv))
    obs = u._get_obs()
    action = np.array([0.5, 0, 0, 0, 0, 0, -1.0], dtype=np.float32)
    nxt, reward, _, _, info = env.step(action)
    obj, goal, tip = nxt[17:20], nxt[20:23], nxt[14:17]
    np.testing.assert_allclose(obj, u.get_body_com("object"))
    expected = -np.linalg.norm(obj - goal) - 0.1 * 1.25 - 0.5 * np.linalg.norm(obj - tip)
    assert reward == pytest.approx(expected, rel=1e-6)
    assert info["reward_ctrl"] == pytest.approx(-0.125)
    assert tasks.TASKS["pusher"].reward_fn(obs, action, nxt) == pytest.approx(reward, rel=1e-6)  # type: ignore[misc]


def test_halfcheetah_reward_is_displacement_not_observed() -> None:
    """The reward needs x before and after the step, which the observation lacks."""
    assert tasks.TASKS["halfcheetah"].reward_fn is None
    env = tasks.make("halfcheetah", seed=0)
    env.reset()
    u = env.unwrapped
    qvel = np.zeros(u.model.nv)
    qvel[0] = 1.5
    u.set_state(u.init_qpos.copy(), qvel)
    x0 = float(u.data.qpos[0])
    action = np.full(6, 0.5, dtype=np.float32)
    nxt, reward, _, _, info = env.step(action)
    x1 = float(u.data.qpos[0])
    assert u.dt == pytest.approx(0.05)
    assert reward == pytest.approx((x1 - x0) / 0.05 - 0.1 * 6 * 0.25, rel=1e-6)
    assert info["x_velocity"] == pytest.approx((x1 - x0) / 0.05)
    # The observed end-of-step velocity is a different number: no reward_fn from obs.
    assert abs(nxt[8] - info["x_velocity"]) > 1e-3


def _maze_at(env: gym.Env[Any, Any], pos: tuple[float, float], goal: tuple[float, float]) -> None:
    u = env.unwrapped
    u.goal = np.asarray(goal, dtype=np.float64)
    u.point_env.set_state(np.asarray(pos, dtype=np.float64), np.zeros(2))


@pytest.mark.parametrize("name", ["pointmaze-u", "pointmaze-medium"])
def test_pointmaze_known_states(name: str) -> None:
    spec = tasks.TASKS[name]
    assert spec.success_radius == 0.45
    env = tasks.make(name, seed=0)
    env.reset()
    # Free cells in both mazes: U-maze (0, 1)/(1, 1); Medium-maze row 1, columns 1-2.
    goal = (0.0, 1.0) if name == "pointmaze-u" else (-2.5, 2.5)
    for dx, expected in ((0.0, 1.0), (0.44, 1.0), (0.46, 0.0)):
        _maze_at(env, (goal[0] + dx, goal[1]), goal)
        obs = np.concatenate([env.unwrapped.point_env.data.qpos, np.zeros(2), goal])
        action = np.zeros(2, dtype=np.float32)
        nxt, reward, terminated, _, info = env.step(action)
        np.testing.assert_allclose(nxt, [goal[0] + dx, goal[1], 0, 0, *goal], atol=1e-9)
        assert reward == expected and info["success"] is bool(expected), dx
        assert not terminated  # continuing task: success does not end the episode
        assert spec.reward_fn(obs, action, nxt) == reward  # type: ignore[misc]


def test_pointmaze_flat_observation_layout() -> None:
    env = tasks.make("pointmaze-u", seed=5)
    obs, _ = env.reset()
    u = env.unwrapped
    np.testing.assert_allclose(obs[:2], u.point_env.data.qpos)
    np.testing.assert_allclose(obs[4:], u.goal)
    # The goal stays fixed within an episode.
    for _ in range(20):
        nxt = env.step(env.action_space.sample())[0]
        np.testing.assert_array_equal(nxt[4:], obs[4:])


@pytest.mark.parametrize("name", ["sparse-reacher-c0.1", "pointmaze-u", "vmas-coverage"])
def test_our_wrappers_pass_the_env_checker(name: str) -> None:
    env = tasks.make(name)
    check_env(env.unwrapped if name == "vmas-coverage" else env, skip_render_check=True)


def test_vmas_coverage_reward_is_the_team_reward() -> None:
    env = tasks.make("vmas-coverage", seed=0)
    env.reset()
    rewards, covered = [], []
    for _ in range(100):
        _, reward, _, _, info = env.step(env.action_space.sample())
        rewards.append(reward)
        covered.append(info["targets_covered"])
    rewards_arr, covered_arr = np.asarray(rewards), np.asarray(covered)
    # discovery halves the agents' summed covering reward: with one agent per covered
    # target that is 0.5 per covered target per step.
    assert covered_arr.sum() > 0, "seeded random run covered nothing: test exercises nothing"
    np.testing.assert_allclose(rewards_arr, 0.5 * covered_arr)
