"""Shared pytest fixtures.

``hotgp_tool``: builds ``hotgp-tool`` once per session (``cargo build --release -p
hotgp-tool`` in the repository root) and yields the binary's path. Set ``HOTGP_TOOL`` to an
existing binary to skip the build. ``run_hotgp_tool``: runs a subcommand that reads
``--input`` JSON and writes ``--output`` JSON, returning the parsed output.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def hotgp_tool() -> Iterator[Path]:
    override = os.environ.get("HOTGP_TOOL")
    if override:
        path = Path(override)
        if not path.is_file():
            pytest.fail(f"HOTGP_TOOL={override} is not a file")
        yield path
        return
    cargo = shutil.which("cargo") or str(Path.home() / ".cargo" / "bin" / "cargo")
    if not Path(cargo).is_file():
        pytest.fail("cargo not found; set HOTGP_TOOL to a built hotgp-tool")
    proc = subprocess.run(
        [cargo, "build", "--release", "-p", "hotgp-tool"],
        cwd=REPO_ROOT,
        check=False,
        capture_output=True,
        text=True,
    )
    if proc.returncode != 0:
        pytest.fail(f"cargo build --release -p hotgp-tool failed:\n{proc.stderr[-4000:]}")
    path = REPO_ROOT / "target" / "release" / "hotgp-tool"
    if not path.is_file():
        pytest.fail(f"build succeeded but {path} is missing")
    yield path


def has_subcommand(binary: Path, name: str) -> bool:
    """True when ``binary name --help`` succeeds (clap rejects unknown subcommands)."""
    proc = subprocess.run(
        [str(binary), name, "--help"], check=False, capture_output=True, text=True
    )
    return proc.returncode == 0


@pytest.fixture(scope="session")
def run_hotgp_tool(hotgp_tool: Path) -> Callable[..., Any]:
    """``run_hotgp_tool(subcommand, payload, workdir, *extra_args) -> parsed output JSON``.

    Skips the calling test when the subcommand does not exist (yet).
    """
    known: dict[str, bool] = {}

    def run(subcommand: str, payload: Any, workdir: Path, *extra: str) -> Any:
        if subcommand not in known:
            known[subcommand] = has_subcommand(hotgp_tool, subcommand)
        if not known[subcommand]:
            pytest.fail(f"hotgp-tool has no `{subcommand}` subcommand")
        inp = workdir / f"{subcommand}-in.json"
        out = workdir / f"{subcommand}-out.json"
        inp.write_text(json.dumps(payload))
        proc = subprocess.run(
            [str(hotgp_tool), subcommand, "--input", str(inp), "--output", str(out), *extra],
            check=False,
            capture_output=True,
            text=True,
        )
        if proc.returncode != 0:
            pytest.fail(f"hotgp-tool {subcommand} exited {proc.returncode}:\n{proc.stderr[-4000:]}")
        return json.loads(out.read_text())

    return run


# ---- hotgpd (the model server) ------------------------------------------------------------
# The service tests (tests/test_service_*.py) spawn hotgpd on a free loopback port with a
# temporary data dir. The binary is $HOTGPD or target/release/hotgpd; a missing binary
# fails the test (never skips) and says to run `make setup`. hotgp is imported lazily so
# the other tests do not need the client package.


@pytest.fixture
def hotgpd_factory(tmp_path: Path) -> Iterator[Callable[..., Any]]:
    """``start(**kwargs) -> Hotgpd``, started and serving; every one is stopped at teardown.

    ``data_dir`` defaults to ``tmp_path / "data"`` (shared by restarts in one test).
    """
    from hotgp.server import Hotgpd
    from service_helpers import hotgpd_binary

    binary = hotgpd_binary()
    started: list[Any] = []

    def start(**kwargs: Any) -> Any:
        kwargs.setdefault("data_dir", tmp_path / "data")
        server = Hotgpd(binary, **kwargs)
        started.append(server)
        return server.start()

    yield start
    for server in reversed(started):
        server.cleanup()


@pytest.fixture
def hotgpd(hotgpd_factory: Callable[..., Any]) -> Any:
    """A started hotgpd with a temporary data dir."""
    return hotgpd_factory()


# ---- zenohd (the router) ------------------------------------------------------------------
# The pinned zenohd from `make zenohd` (or $ZENOHD); a missing one fails the test.


@pytest.fixture
def zenohd_router() -> Iterator[Any]:
    """A plain zenohd router on a free 127.0.0.1 port, stopped at teardown."""
    from hotgp.server import Zenohd
    from zenohd_helpers import zenohd_binary

    with Zenohd(zenohd_binary()) as router:
        yield router


@pytest.fixture
def plain_deployment(tmp_path: Path) -> Iterator[Any]:
    """``(deployment, router)``: hotgp.deploy's plain (TCP) configs for daemons a, b, c and
    workers 1, 2 around a router on 127.0.0.1 (prefixes hotgp and lab), and that router."""
    from hotgp.deploy import render
    from hotgp.server import Zenohd, free_port
    from zenohd_helpers import zenohd_binary

    port = free_port()
    dep = render(
        tmp_path / "deploy",
        router_names=["127.0.0.1"],
        router_listen="127.0.0.1",
        hotgpds=["a", "b", "c"],
        workers=["1", "2"],
        prefixes=["hotgp", "lab"],
        plain=True,
        port=port,
    )
    with Zenohd(zenohd_binary(), config=dep.path("router.json5"), port=port) as router:
        yield dep, router
