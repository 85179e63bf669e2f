"""Fits run in the background: rollouts are answered from the old model version while a
fit runs, the new version swaps in when it is done, and a fit requested during a running
fit is answered by the next one."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
from hotgp import FitReport
from hotgp.server import Hotgpd
from service_helpers import ACTION_DIM, SLOW_CONFIG, STATE_DIM, synthetic

ROWS = 2000


def fit_in_thread(server: Hotgpd, model: str, **kwargs: Any) -> tuple[threading.Thread, dict]:
    """Start ``fit`` on its own client in a thread; the dict gets "report" or "error"."""
    result: dict[str, Any] = {}

    def run() -> None:
        try:
            with server.client(model, fit_timeout=300.0) as client:
                result["report"] = client.fit(**kwargs)
                result["done_at"] = time.monotonic()
        except BaseException as exc:  # noqa: BLE001 (re-raised by the test)
            result["error"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, result


def report_of(result: dict[str, Any]) -> FitReport:
    if "error" in result:
        raise result["error"]
    return result["report"]


def test_rollouts_are_served_from_the_old_version_during_a_fit(hotgpd: Hotgpd) -> None:
    with hotgpd.client("slow", timeout=10.0) as client:
        client.create(STATE_DIM, ACTION_DIM, config=SLOW_CONFIG)
        s, a, s2, r = synthetic(ROWS)
        for i in range(0, ROWS, 500):
            client.push_transitions(s[i : i + 500], a[i : i + 500], s2[i : i + 500], r[i : i + 500])
        first = client.fit()
        v1 = first.version
        assert v1 >= 1 and first.seconds > 0
        probe_s, probe_a, _, _ = synthetic(200, seed=50)
        before = client.rollout(probe_s, probe_a, "hot_gp", seed=1)
        assert before.version == v1

        # New data makes the next model differ from this one.
        client.push_transitions(*synthetic(500, seed=2, reward_offset=1.0))
        thread, result = fit_in_thread(hotgpd, "slow")
        deadline = time.monotonic() + 30.0
        while not client.status().fitting:
            assert thread.is_alive() or "report" not in result, "the fit ended before it showed"
            assert time.monotonic() < deadline, "status never showed the fit running"
            time.sleep(0.01)

        during: list[tuple[float, int, bool]] = []
        while thread.is_alive() and len(during) < 200:
            started = time.monotonic()
            out = client.rollout(probe_s, probe_a, "hot_gp", seed=1)
            latency = time.monotonic() - started
            same = np.array_equal(out.next_states, before.next_states)
            during.append((latency, out.version, same))
            status = client.status()
            if not status.fitting:
                break
            assert status.version == v1
        thread.join(120.0)
        second = report_of(result)

    served_while_fitting = [d for d in during if d[1] == v1]
    assert len(served_while_fitting) >= 3, (
        f"only {len(served_while_fitting)} rollouts were answered while the fit ran "
        f"({second.seconds:.2f} s); rollouts must not wait for fits"
    )
    assert all(same for _, v, same in during if v == v1), "old version, old answers"
    slowest = max(lat for lat, _, _ in served_while_fitting)
    assert slowest < max(1.0, 0.5 * second.seconds), (
        f"a rollout during the fit took {slowest:.2f} s of a {second.seconds:.2f} s fit"
    )
    assert second.version == v1 + 1
    with hotgpd.client("slow") as client:
        after = client.rollout(probe_s, probe_a, "hot_gp", seed=1)
        assert after.version == second.version
        assert not np.array_equal(after.next_states, before.next_states)
        status = client.status()
        assert status.version == second.version
        assert status.last_fit is not None and status.last_fit.version == second.version
        assert status.last_fit.num_transitions == ROWS + 500
        assert not status.fitting, "the fit has replied: status must not say it is running"


def test_a_fit_requested_during_a_fit_is_answered_by_the_next_fit(hotgpd: Hotgpd) -> None:
    with hotgpd.client("queued") as client:
        client.create(STATE_DIM, ACTION_DIM, config=SLOW_CONFIG)
        client.push_transitions(*synthetic(1000, seed=3))
        first_thread, first = fit_in_thread(hotgpd, "queued")
        deadline = time.monotonic() + 30.0
        while not client.status().fitting:
            assert time.monotonic() < deadline and first_thread.is_alive()
            time.sleep(0.01)
        time.sleep(0.3)  # let the running fit take its copy of the data first
        client.push_transitions(*synthetic(200, seed=4))  # stored while the fit runs
        second_thread, second = fit_in_thread(hotgpd, "queued")
        first_thread.join(120.0)
        second_thread.join(120.0)
        a, b = report_of(first), report_of(second)
        assert b.version == a.version + 1, "the queued request is answered by the next fit"
        assert a.num_transitions == 1000 and b.num_transitions == 1200
        assert b.seconds_queued > 0.0
        assert second["done_at"] >= first["done_at"]
        status = client.status()
        assert status.version == b.version and status.num_transitions == 1200
