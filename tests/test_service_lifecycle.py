"""Model lifecycle over Zenoh: listing, durable deletion (also through ``hotgp models``),
and idle models leaving memory and coming back transparently."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hotgp import HotGpError, list_models
from hotgp.cli import CliError, parse_duration
from hotgp.server import Hotgpd
from service_helpers import SMALL_CONFIG, expect_error, fitted_model, synthetic

CLIENTS = Path(__file__).resolve().parent.parent / "clients"


def wait_until(predicate: Callable[[], bool], what: str, timeout: float = 60.0) -> None:
    """Poll ``predicate`` (a liveness wait, not a speed assertion)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.1)
    pytest.fail(f"{what} did not happen within {timeout} s")


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:

    env = {**os.environ, "PYTHONPATH": str(CLIENTS)}
    return subprocess.run(
        [sys.executable, "-m", "hotgp", *args],
        capture_output=True,
        text=True,
        check=False,
        env=env,
        timeout=120,
    )


def test_list_and_delete_are_durable(hotgpd_factory: Callable[..., Hotgpd]) -> None:
    server = hotgpd_factory()
    with server.client("a") as a, server.client("b") as b:
        version, _ = fitted_model(a, n=200)
        b.create(3, 2, config=SMALL_CONFIG)
        models = {m.model: m for m in a.list_models()}
        assert sorted(models) == ["a", "b"]
        info = models["a"]
        assert (info.state_dim, info.action_dim, info.num_transitions) == (3, 2, 200)
        assert (info.version, info.loaded, info.num_received) == (version, True, 200)
        assert info.bytes > 200 * 8 * 9
        assert info.created <= info.last_used <= time.time() + 1
        assert models["b"].num_transitions == 0 and models["b"].version == 0
        assert list_models(endpoint=server.endpoint) == a.list_models()

        assert a.delete() == 200
        expect_error("UNKNOWN_MODEL", a.status)
        expect_error("UNKNOWN_MODEL", a.delete)
        assert [m.model for m in b.list_models()] == ["b"]
    server.stop()
    # After a restart: still gone; the name starts over as a new model.
    server = hotgpd_factory()
    with server.client("a") as a:
        expect_error("UNKNOWN_MODEL", a.status)
        assert [m.model for m in a.list_models()] == ["b"]
        pushed = a.push_transitions(*synthetic(10))
        assert pushed.created and pushed.num_transitions == 10
        assert a.status().version == 0


def test_idle_models_unload_and_load_back_transparently(
    hotgpd_factory: Callable[..., Hotgpd],
) -> None:
    server = hotgpd_factory(extra_args=["--idle-unload-secs", "1"])
    s, a, _, _ = synthetic(16, seed=9)
    with server.client("m") as client:
        fitted_model(client)
        before = client.rollout(s, a, "sample", seed=3, return_prediction=True)

        def unloaded() -> bool:
            return not any(m.loaded for m in client.list_models())

        # Listing does not count as a use, so the model goes idle and leaves memory.
        wait_until(unloaded, "unloading the idle model")
        after = client.rollout(s, a, "sample", seed=3, return_prediction=True)
        assert after.version == before.version
        np.testing.assert_array_equal(after.next_states, before.next_states)
        np.testing.assert_array_equal(after.cov, before.cov)
        assert client.list_models()[0].loaded
        assert client.status().num_transitions == 400


def test_models_cli_lists_and_deletes(hotgpd_factory: Callable[..., Hotgpd]) -> None:
    server = hotgpd_factory()
    for name in ("run.a", "run.b", "run.c"):
        with server.client(name) as client:
            client.push_transitions(*synthetic(20))
    endpoint = ["--endpoint", server.endpoint]
    listed = run_cli("models", "list", *endpoint)
    assert listed.returncode == 0, listed.stderr
    assert "run.a" in listed.stdout and "3 models" in listed.stdout

    deleted = run_cli("models", "delete", "run.a", *endpoint)
    assert deleted.returncode == 0, deleted.stderr
    assert "deleted run.a (20 transitions)" in deleted.stdout
    missing = run_cli("models", "delete", "run.a", *endpoint)
    assert missing.returncode == 1 and "UNKNOWN_MODEL" in missing.stderr

    # Nothing is a week old; after 2 s everything is older than 1 s.
    kept = run_cli("models", "delete", "--older-than", "7d", *endpoint)
    assert kept.returncode == 0 and "no model matched" in kept.stdout
    time.sleep(2.0)
    dry = run_cli("models", "delete", "--older-than", "1s", "--dry-run", *endpoint)
    assert "would delete run.b" in dry.stdout and "would delete run.c" in dry.stdout
    gone = run_cli("models", "delete", "--older-than", "1s", *endpoint)
    assert gone.returncode == 0, gone.stderr
    assert list_models(endpoint=server.endpoint) == []
    both = run_cli("models", "delete", "x", "--older-than", "1d", *endpoint)
    assert both.returncode == 2


def test_durations_parse() -> None:
    assert parse_duration("7d") == 7 * 86400
    assert parse_duration("1.5h") == 5400
    assert parse_duration("30s") == 30
    assert parse_duration("2w") == 14 * 86400
    for bad in ("7", "d", "-1d", "3y"):
        with pytest.raises(CliError):
            parse_duration(bad)


def test_status_of_a_deleted_model_is_a_typed_error_not_silence(
    hotgpd_factory: Callable[..., Hotgpd],
) -> None:
    server = hotgpd_factory()
    with server.client("m", timeout=5.0) as client:
        client.push_transitions(*synthetic(20))
        client.delete()
        with pytest.raises(HotGpError) as info:
            client.rollout(*synthetic(2)[:2])
        assert info.value.code == "UNKNOWN_MODEL"
