"""Router setups: hotgpd and the worker both given Zenoh config files and meeting at a real
zenohd router (the pinned 1.10.2 from ``make zenohd``), never connected to each other."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
from hotgp import Client
from hotgp.server import Hotgpd, Zenohd
from service_helpers import fitted_model, synthetic


def write_config(path: Path, mode: str, router: str) -> Path:
    path.write_text(
        json.dumps(
            {
                "mode": mode,
                "connect": {"endpoints": [router]},
                "listen": {"endpoints": []},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )
    return path


def test_worker_reaches_hotgpd_through_a_router(
    hotgpd_factory: Callable[..., Hotgpd], zenohd_router: Zenohd, tmp_path: Path
) -> None:
    router = zenohd_router.endpoint
    server_conf = write_config(tmp_path / "hotgpd.json5", "client", router)
    worker_conf = write_config(tmp_path / "worker.json5", "client", router)
    # The daemon listens on nothing: the readiness probe goes through the router too.
    hotgpd_factory(zenoh_config=server_conf, probe_config=worker_conf)
    with Client("routed", zenoh_config=worker_conf) as client:
        version, _ = fitted_model(client, n=300)
        s, a, _, _ = synthetic(20, seed=3)
        routed = client.rollout(s, a, "hot_gp", seed=2)
    # A second worker, a peer of the router this time.
    peer_conf = write_config(tmp_path / "peer.json5", "peer", router)
    with Client("routed", zenoh_config=peer_conf) as peer_client:
        again = peer_client.rollout(s, a, "hot_gp", seed=2)
    assert routed.version == again.version == version
    assert np.array_equal(routed.next_states, again.next_states)
    assert np.array_equal(routed.rewards, again.rewards)
