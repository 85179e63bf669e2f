"""Crash safety: kill -9 hotgpd while a client pushes batches, restart it on the same data
dir, and every acknowledged transition and the last fitted model are back."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from hotgp import HotGpError, Rollout
from hotgp.server import Hotgpd
from service_helpers import ACTION_DIM, SMALL_CONFIG, STATE_DIM, fitted_model, synthetic

BATCH = 25
PROBES: dict[str, dict[str, Any]] = {
    "mean": {"return_prediction": True},
    "sample": {"seed": 7},
    "hot_gp": {"seed": 7, "q_lo": 0.7, "sample_state": True, "return_prediction": True},
    "optimistic_independent": {"seed": 8},
    "hucrl_search": {"seed": 9},
}


def probe(server: Hotgpd) -> dict[str, Rollout]:
    s, a, _, _ = synthetic(50, seed=77)
    with server.client("durable") as client:
        return {rule: client.rollout(s, a, rule, **kw) for rule, kw in PROBES.items()}


def assert_bit_identical(a: dict[str, Rollout], b: dict[str, Rollout]) -> None:
    for rule in PROBES:
        x, y = a[rule], b[rule]
        assert x.version == y.version, rule
        for field in ("next_states", "rewards", "mean", "cov"):
            u, v = getattr(x, field), getattr(y, field)
            assert (u is None) == (v is None), (rule, field)
            if u is not None:
                assert u.tobytes() == v.tobytes(), f"{rule}.{field} changed across the restart"


def push_until_killed(server: Hotgpd, base: int, target: int) -> tuple[int, int, BaseException]:
    """Push batches in a thread; kill -9 the server once ``target`` rows were acked.

    Returns (rows acked, rows of the batch in flight at the kill, the pusher's error).
    """
    acked = 0
    in_flight = 0
    stop_reason: list[BaseException] = []
    enough = threading.Event()

    def push_forever() -> None:
        nonlocal acked, in_flight
        with server.client("durable", timeout=5.0) as pusher:
            for i in range(100_000):
                batch = synthetic(BATCH, seed=base * 1000 + i)
                in_flight = BATCH
                try:
                    ack = pusher.push_transitions(*batch)
                except HotGpError as exc:
                    stop_reason.append(exc)
                    return
                in_flight = 0
                if ack.num_transitions != base + acked + ack.accepted:
                    stop_reason.append(AssertionError(f"ack {ack} after {acked} acked"))
                    return
                acked += ack.accepted
                if acked >= target:
                    enough.set()

    thread = threading.Thread(target=push_forever, daemon=True)
    thread.start()
    enough.wait(60.0)
    assert enough.is_set(), f"only {acked} transitions acked in 60 s: {stop_reason}"
    server.kill()
    thread.join(30.0)
    assert not thread.is_alive(), "the pusher must notice the dead server"
    assert stop_reason, "the pusher stopped without an error"
    assert isinstance(stop_reason[0], HotGpError), stop_reason[0]
    return acked, in_flight, stop_reason[0]


def test_kill_9_while_pushing_loses_no_acknowledged_transition(
    hotgpd_factory: Callable[..., Hotgpd],
) -> None:
    server = hotgpd_factory()
    with server.client("durable") as client:
        version, _ = fitted_model(client, n=300)
    before = probe(server)
    stored = 300
    for round_, target in enumerate((40 * BATCH, 7 * BATCH + 3, 1)):
        acked, in_flight, _ = push_until_killed(server, stored, target)
        acked_total = stored + acked
        server = hotgpd_factory(data_dir=server.data_dir)
        with server.client("durable") as client:
            status = client.status()
        assert status.num_transitions >= acked_total, (
            f"round {round_}: {acked_total} transitions were acknowledged, "
            f"{status.num_transitions} restored"
        )
        assert status.num_transitions in (acked_total, acked_total + in_flight), (
            f"round {round_}: restored {status.num_transitions}: neither the {acked_total} "
            f"acked nor that plus the {in_flight} in flight"
        )
        assert (status.state_dim, status.action_dim) == (STATE_DIM, ACTION_DIM)
        assert status.version == version and status.last_fit is not None
        assert status.last_fit.version == version
        assert status.config["gp"]["num_inducing"] == SMALL_CONFIG["gp"]["num_inducing"]
        assert_bit_identical(before, probe(server))
        stored = status.num_transitions


def test_sigterm_restart_restores_every_model(hotgpd_factory: Callable[..., Hotgpd]) -> None:
    server = hotgpd_factory()
    with server.client("durable") as client:
        version, _ = fitted_model(client, n=300)
    with server.client("second") as other:
        other.push_transitions(*synthetic(17, seed=3))
    before = probe(server)
    started = time.monotonic()
    assert server.stop() == 0, f"hotgpd exit status on SIGTERM:\n{server.log_tail()}"
    assert time.monotonic() - started < 10.0

    restarted = hotgpd_factory(data_dir=server.data_dir)
    with restarted.client("second") as other:
        status = other.status()
        assert status.num_transitions == 17 and status.version == 0
    with restarted.client("durable") as client:
        status = client.status()
        assert status.num_transitions == 300 and status.version == version
    assert_bit_identical(before, probe(restarted))
    # The restored model keeps learning: a refit continues the version count.
    with restarted.client("durable") as client:
        client.push_transitions(*synthetic(50, seed=4))
        report = client.fit()
        assert report.version == version + 1 and report.num_transitions == 350
        assert np.all(np.isfinite(report.gp_elbo))
