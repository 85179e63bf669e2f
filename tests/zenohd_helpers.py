"""zenohd for the tests: the pinned router (``make zenohd``; ``$ZENOHD`` overrides). The
fixtures (``zenohd_router``, ``plain_deployment``) are in conftest.py.

A missing zenohd fails the test (never skips) and says to run ``make zenohd``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import zenoh
from hotgp.client import client_config
from hotgp.server import ZENOH_VERSION, find_zenohd, zenohd_version


def zenohd_binary() -> Path:
    """The zenohd binary at the pinned version, or fail the test saying how to get it."""
    try:
        path = find_zenohd()
    except FileNotFoundError as exc:
        pytest.fail(str(exc), pytrace=False)
    version = zenohd_version(path)
    if f"v{ZENOH_VERSION}" not in version:
        pytest.fail(f"{path} is {version!r}, not zenohd v{ZENOH_VERSION}: run `make zenohd`")
    return path


def all_replies(via: Path | str, key: str, payload: bytes = b"", timeout: float = 5.0) -> list[Any]:
    """Every reply to one get on ``key`` (ok or error), via a Zenoh config file (a Path) or
    an endpoint (a str)."""
    conf = zenoh.Config.from_file(str(via)) if isinstance(via, Path) else client_config(via)
    with zenoh.open(conf) as session:
        # No consolidation: Zenoh's default keeps one reply per key and would hide a second.
        mode = zenoh.ConsolidationMode.NONE
        return list(session.get(key, payload=payload, timeout=timeout, consolidation=mode))
