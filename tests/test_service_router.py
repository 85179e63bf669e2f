"""Router setups: hotgpd and the worker both given Zenoh config files and meeting at a
router (a Python Zenoh session in router mode stands in for zenohd)."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from hotgp import Client
from hotgp.server import Hotgpd, free_port
from service_helpers import fitted_model, synthetic


@pytest.fixture
def router() -> Iterator[str]:
    port = free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    session = zenoh.open(conf)
    yield f"tcp/127.0.0.1:{port}"
    session.close()


def write_config(path: Path, mode: str, router: str) -> Path:
    path.write_text(
        json.dumps(
            {
                "mode": mode,
                "connect": {"endpoints": [router]},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )
    return path


def test_worker_reaches_hotgpd_through_a_router(
    hotgpd_factory: Callable[..., Hotgpd], router: str, tmp_path: Path
) -> None:
    server_conf = write_config(tmp_path / "hotgpd.json5", "peer", router)
    server = hotgpd_factory(zenoh_config=server_conf)
    worker_conf = write_config(tmp_path / "worker.json5", "client", router)
    with Client("routed", zenoh_config=worker_conf) as client:
        version, _ = fitted_model(client, n=300)
        s, a, _, _ = synthetic(20, seed=3)
        routed = client.rollout(s, a, "hot_gp", seed=2)
    with server.client("routed") as direct_client:
        direct = direct_client.rollout(s, a, "hot_gp", seed=2)
    assert routed.version == direct.version == version
    assert np.array_equal(routed.next_states, direct.next_states)
    assert np.array_equal(routed.rewards, direct.rewards)
