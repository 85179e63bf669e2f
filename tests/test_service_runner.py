"""``hotgp.server.Hotgpd``, the child-process runner the other service tests rely on."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest
from hotgp import NoServerError
from hotgp.server import Hotgpd, find_binary
from service_helpers import hotgpd_binary


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_missing_binary_says_how_to_build_it(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="make setup"):
        find_binary(tmp_path / "no-hotgpd")


def test_context_manager_serves_and_stops_on_an_exception() -> None:
    with pytest.raises(KeyError), Hotgpd(hotgpd_binary()) as server:
        assert server.pid is not None and alive(server.pid)
        assert server.endpoint == f"tcp/127.0.0.1:{server.port}"
        assert server.data_dir.is_dir()
        pid, data_dir = server.pid, server.data_dir
        raise KeyError("boom")
    assert not alive(pid), "hotgpd must be stopped when the block raises"
    assert not data_dir.exists(), "a temporary data dir is removed"


def test_kill_leaves_the_data_dir_and_clients_see_no_server(
    hotgpd_factory: Callable[..., Hotgpd],
) -> None:
    server = hotgpd_factory()
    with server.client("k") as client:
        client.create(2, 1)
        server.kill()
        assert server.returncode == -9 and not server.running()
        with pytest.raises(NoServerError, match="hotgp/k/status"):
            client.status()
    assert server.data_dir.is_dir() and any(server.data_dir.iterdir())
    assert server.stop() == -9, "stop after kill is a no-op returning the exit status"


def test_a_busy_port_fails_startup_with_the_log(hotgpd_factory: Callable[..., Hotgpd]) -> None:
    first = hotgpd_factory()
    second = Hotgpd(hotgpd_binary(), port=first.port, startup_timeout=15.0)
    try:
        with pytest.raises(RuntimeError, match="in use"):
            second.start()
        assert not second.running()
    finally:
        second.cleanup()


def test_readme_example_runs(repo_root: Path) -> None:
    """The usage example in clients/README.md, run as written (so it never rots)."""
    import re

    hotgpd_binary()  # fail with the build hint rather than inside the example
    text = (repo_root / "clients" / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.DOTALL)
    assert blocks, "clients/README.md has no python example"
    for block in blocks:
        exec(compile(block, "clients/README.md", "exec"), {})  # noqa: S102
