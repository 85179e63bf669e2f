"""``hotgp.config``: per-task defaults, method mapping, overrides and the q_lo schedule."""

from __future__ import annotations

import dataclasses
import itertools

import pytest
from hotgp import tasks
from hotgp.config import (
    METHODS,
    TASK_HYPERPARAMS,
    TrainConfig,
    q_lo_at,
    resolve,
    rollout_requests_per_refit,
    rule_params,
)

ALL_METHODS = sorted(METHODS)


def test_every_task_has_a_row_and_the_spec_carries_it() -> None:
    assert set(TASK_HYPERPARAMS) == set(tasks.TASKS)
    for name, spec in tasks.TASKS.items():
        assert spec.hparams is TASK_HYPERPARAMS[name]


@pytest.mark.parametrize("task", sorted(TASK_HYPERPARAMS))
@pytest.mark.parametrize("method", ALL_METHODS)
def test_every_task_method_pair_resolves(task: str, method: str) -> None:
    cfg = resolve(task, method)
    assert (cfg.task, cfg.method) == (task, method)
    assert 0.1 <= q_lo_at(0, cfg) <= q_lo_at(10**9, cfg) < 1.0
    # One evaluation protocol for every method: 20 episodes from the same fixed starts.
    assert cfg.eval_episodes == 20
    if METHODS[method].rule is None:
        assert cfg.model_kind is None
        with pytest.raises(ValueError, match="model-free"):
            rule_params(cfg, 0)
    else:
        assert isinstance(rule_params(cfg, 0), dict)


def test_reference_numbers_per_task() -> None:
    """Spot checks against the reference configs (notes section 6)."""
    hc = resolve("halfcheetah", "hot-gp")
    assert (hc.sac_updates_per_step, hc.gp_epochs, hc.sac_hidden_size) == (10, 100, 512)
    assert (hc.total_steps, hc.epoch_length, hc.q_lo_end) == (250_000, 1000, 0.5)
    assert (hc.sac_target_entropy, hc.sac_target_update_interval) == (-1.0, 1)
    assert (hc.model_weight_decay, hc.sac_buffer_size) == (1e-5, 400_000)
    sr = resolve("sparse-reacher-c0.3", "hot-gp")
    assert (sr.total_steps, sr.sac_updates_per_step, sr.q_lo_start, sr.q_lo_end) == (
        100_000,
        20,
        0.1,
        0.3,
    )
    assert (sr.refit_every, sr.rollouts_per_refit, sr.horizon) == (250, 100_000, 1)
    assert sr.initial_exploration_steps == 5000 and sr.real_data_ratio == 0.0
    assert rollout_requests_per_refit(sr) == 100
    assert resolve("pusher", "hot-gp").total_steps == 20_000
    assert resolve("pointmaze-u", "hot-gp").total_steps == 500_000
    # Task × method differences of the released configs.
    assert resolve("sparse-reacher", "hucrl").total_steps == 37_500
    assert resolve("halfcheetah", "hucrl").q_lo_end == 0.3
    assert resolve("sparse-reacher", "sac").total_steps == 100_000


def test_method_mapping() -> None:
    expected = {
        "hot-gp": ("gp", "hot_gp"),
        "hot-gp-sample-state": ("gp", "hot_gp"),
        "sample": ("gp", "sample"),
        "mean": ("gp", "mean"),
        "mbpo": ("ensemble", "sample"),
        "optimistic-mbpo": ("ensemble", "optimistic_independent"),
        "hucrl": ("gp", "hucrl_search"),
        "sac": (None, None),
        "ppo": (None, None),
    }
    got = {m: (resolve("pusher", m).model_kind, resolve("pusher", m).rule) for m in METHODS}
    assert got == expected
    assert resolve("pusher", "hot-gp").sample_state is False
    assert resolve("pusher", "hot-gp-sample-state").sample_state is True
    assert resolve("pusher", "hucrl", hucrl_mode="eta").rule == "hucrl"
    assert resolve("pusher", "ppo").eval_episodes == resolve("pusher", "mbpo").eval_episodes == 20
    # Model-free SAC explores with its policy's samples; model-based methods act greedily in
    # the real env (the reference), exploring through the model's optimism.
    assert resolve("pusher", "sac").real_actions == "sample"
    assert resolve("pusher", "hot-gp").real_actions == resolve("pusher", "mbpo").real_actions
    assert resolve("pusher", "mbpo").real_actions == "mean"


def test_rule_params_follow_the_schedule() -> None:
    cfg = resolve("sparse-reacher", "hot-gp-sample-state")
    assert rule_params(cfg, 0) == {
        "q_lo": pytest.approx(0.1),
        "q_hi": 1.0,
        "sample_state": True,
        "reward_scale": "std_dev",
    }
    assert rule_params(cfg, 200)["q_lo"] == pytest.approx(0.2)
    opt = rule_params(resolve("pusher", "optimistic-mbpo"), 40)
    assert opt == {"q_lo": pytest.approx(0.3), "q_hi": 1.0, "reward_scale": "std_dev"}
    assert rule_params(resolve("pusher", "hucrl"), 3) == {
        "beta": 0.001,
        "num_samples": 5,
        "clip": 0.025,
    }
    assert rule_params(resolve("pusher", "hucrl", hucrl_mode="eta"), 3) == {"beta": 1.0}
    assert rule_params(resolve("pusher", "mbpo"), 3) == {}


def test_q_lo_schedule_is_linear_over_refits() -> None:
    cfg = resolve("sparse-reacher", "hot-gp")  # 100 000 / 250 = 400 nominal refits
    assert cfg.nominal_refits == 400
    assert q_lo_at(0, cfg) == pytest.approx(0.1)
    assert q_lo_at(100, cfg) == pytest.approx(0.15)
    assert q_lo_at(200, cfg) == pytest.approx(0.2)
    assert q_lo_at(399, cfg) == pytest.approx(0.2995)  # the reference's last value
    assert q_lo_at(400, cfg) == pytest.approx(0.3)
    assert q_lo_at(10_000, cfg) == pytest.approx(0.3)  # held at the end, not extrapolated
    steps = [q_lo_at(k, cfg) for k in range(0, 401, 50)]
    diffs = [b - a for a, b in itertools.pairwise(steps)]
    assert all(d == pytest.approx(diffs[0]) for d in diffs) and diffs[0] > 0
    hc = resolve("halfcheetah", "hot-gp")
    assert q_lo_at(999, hc) == pytest.approx(0.4996)
    # The schedule follows the run's own length: a shorter run rises faster.
    short = resolve("sparse-reacher", "hot-gp", total_steps=2500)
    assert q_lo_at(5, short) == pytest.approx(0.2)
    with pytest.raises(ValueError, match="refit_index"):
        q_lo_at(-1, cfg)


def test_a_falling_schedule_is_allowed() -> None:
    cfg = resolve("pusher", "hot-gp", q_lo_start=0.5, q_lo_end=0.1)
    assert q_lo_at(40, cfg) == pytest.approx(0.3)


def test_overrides_apply_and_unknown_keys_are_rejected() -> None:
    cfg = resolve("pusher", "hot-gp", seed=4, sac_updates_per_step=5, real_data_ratio=0.25)
    assert (cfg.seed, cfg.sac_updates_per_step, cfg.real_data_ratio) == (4, 5, 0.25)
    with pytest.raises(ValueError, match=r"unknown config key\(s\) \['sac_update'\]") as err:
        resolve("pusher", "hot-gp", sac_update=5)
    assert "sac_updates_per_step" in str(err.value)  # the message lists the valid keys


def test_unknown_task_and_method() -> None:
    with pytest.raises(ValueError, match="unknown task 'walker'.*sparse-reacher"):
        resolve("walker", "hot-gp")
    with pytest.raises(ValueError, match="unknown method 'pets'.*hot-gp-sample-state"):
        resolve("pusher", "pets")


@pytest.mark.parametrize(
    "bad",
    [
        {"q_lo_start": -0.1},
        {"q_lo_end": 1.0},
        {"q_hi": 0.4},
        {"real_data_ratio": 1.5},
        {"horizon": 0},
        {"refit_every": 0},
    ],
)
def test_invalid_values_are_rejected(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        resolve("pusher", "hot-gp", **bad)


def test_config_is_frozen_and_serializable() -> None:
    cfg = resolve("reacher", "mbpo")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 1  # type: ignore[misc]
    d = cfg.to_dict()
    assert d["task"] == "reacher" and d["model_kind"] == "ensemble"
    assert TrainConfig(**d) == cfg
    assert cfg.eval_every == 20 * 150
    assert resolve("reacher", "mbpo", eval_interval_steps=500).eval_every == 500


def test_docstring_examples_run() -> None:
    import doctest

    import hotgp.config
    import hotgp.tasks

    for module in (hotgp.config, hotgp.tasks):
        result = doctest.testmod(module)
        assert result.attempted > 0 and result.failed == 0, module.__name__
