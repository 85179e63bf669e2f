"""Security with Zenoh's own mechanisms, through a real zenohd (``hotgp.deploy``'s configs):
TLS on every link (a CA and router certificate made for the test), user/password
authentication, and the router's access control (only workers may push and fit).

Zenoh refuses a session that fails TLS or authentication at open (the client raises
NoServerError right away); a message the access control denies is dropped, so a denied
query gets no reply (NoServerError, without waiting for the time-out here) and the daemon
never sees it.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from hotgp import Client, NoServerError
from hotgp._proto import hotgp_pb2 as pb
from hotgp.deploy import Deployment, render
from hotgp.server import Hotgpd, Zenohd, free_port
from service_helpers import SMALL_CONFIG, synthetic
from zenohd_helpers import all_replies, zenohd_binary

DENIED_TIMEOUT = 3.0
"""Seconds a client waits before a silently denied query counts as unanswered."""


@pytest.fixture
def secure(
    tmp_path: Path, hotgpd_factory: Callable[..., Hotgpd]
) -> Iterator[tuple[Deployment, Hotgpd]]:
    """A TLS + usrpwd + access-control router on 127.0.0.1 and daemon a (all of hotgp/*)."""
    port = free_port()
    dep = render(
        tmp_path / "deploy",
        router_names=["127.0.0.1"],
        router_listen="127.0.0.1",
        hotgpds=["a", "b"],
        workers=["1", "2"],
        port=port,
    )
    with Zenohd(zenohd_binary(), config=dep.path("router.json5"), port=port):
        server = hotgpd_factory(
            zenoh_config=dep.hotgpd("a"), probe_config=dep.path("monitor.json5"), instance="a"
        )
        yield dep, server


def load(path: Path) -> dict[str, Any]:
    """A config hotgp.deploy wrote (JSON after two comment lines)."""
    return json.loads(
        "".join(ln for ln in path.read_text().splitlines() if not ln.startswith("//"))
    )


def variant(src: Path, dst: Path, change: Callable[[dict[str, Any]], None]) -> Path:
    conf = load(src)
    change(conf)
    dst.write_text(json.dumps(conf))
    return dst


def trained(client: Client) -> int:
    s, a, s2, r = synthetic(300)
    client.create(3, 2, config=SMALL_CONFIG)
    client.push_transitions(s, a, s2, r)
    return client.fit().version


def test_an_authenticated_worker_creates_pushes_fits_and_rolls_out(
    secure: tuple[Deployment, Hotgpd],
) -> None:
    dep, server = secure
    with Client("secured", zenoh_config=dep.worker("1"), timeout=30.0) as client:
        version = trained(client)
        s, a, _, _ = synthetic(5, seed=1)
        assert client.rollout(s, a, "hot_gp", seed=0).version == version
        assert client.status().num_transitions == 300
        assert [m.model for m in client.list_models()] == ["secured"]
    assert server.health()["models"] == ["secured"]


def test_no_credentials_wrong_password_plain_tcp_and_a_foreign_ca_are_refused(
    secure: tuple[Deployment, Hotgpd], tmp_path: Path
) -> None:
    dep, _ = secure

    def drop_auth(c: dict[str, Any]) -> None:
        del c["transport"]["auth"]

    def wrong_password(c: dict[str, Any]) -> None:
        c["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"

    def unknown_user(c: dict[str, Any]) -> None:
        c["transport"]["auth"]["usrpwd"]["user"] = "mallory"

    def plain_tcp(c: dict[str, Any]) -> None:
        c["connect"]["endpoints"] = [e.replace("tls/", "tcp/") for e in c["connect"]["endpoints"]]
        del c["transport"]["link"]

    other = render(tmp_path / "other", router_names=["127.0.0.1"], workers=["1"], hotgpds=["a"])

    def foreign_ca(c: dict[str, Any]) -> None:
        c["transport"]["link"]["tls"]["root_ca_certificate"] = str(other.path("ca.pem"))

    for change in (drop_auth, wrong_password, unknown_user, plain_tcp, foreign_ca):
        conf = variant(dep.worker("1"), tmp_path / f"{change.__name__}.json5", change)
        with pytest.raises(NoServerError, match="cannot connect"):
            Client("secured", zenoh_config=conf, timeout=5.0)


def test_a_viewer_reads_but_may_not_push_or_fit(
    secure: tuple[Deployment, Hotgpd],
) -> None:
    dep, _ = secure
    with Client("shared", zenoh_config=dep.worker("1"), timeout=30.0) as owner:
        version = trained(owner)
    s, a, s2, r = synthetic(10, seed=2)
    with Client("shared", zenoh_config=dep.path("viewer.json5"), timeout=DENIED_TIMEOUT) as viewer:
        assert viewer.status().version == version
        assert viewer.rollout(s, a, "mean").version == version
        with pytest.raises(NoServerError, match="access control"):
            viewer.push_transitions(s, a, s2, r)
        with pytest.raises(NoServerError):
            viewer.fit(timeout=DENIED_TIMEOUT)
        with pytest.raises(NoServerError):
            viewer.delete()
        # The denied batch and delete never reached the daemon; the listing is readable.
        assert viewer.status().num_transitions == 300
        assert "shared" in [m.model for m in viewer.list_models()]
    # The monitor may ask for health and nothing else.
    monitor = dep.path("monitor.json5")
    with (
        Client("shared", zenoh_config=monitor, timeout=DENIED_TIMEOUT) as mon,
        pytest.raises(NoServerError),
    ):
        mon.status()


def test_a_worker_cannot_impersonate_the_server(secure: tuple[Deployment, Hotgpd]) -> None:
    """Worker 2 declares queryables under the prefix and answers with forged payloads: the
    router never forwards it a query, so worker 1 gets exactly the daemon's replies."""
    dep, _ = secure
    asked: list[str] = []
    lock = threading.Lock()

    def forge(query: zenoh.Query) -> None:
        with lock:
            asked.append(str(query.key_expr))
        query.reply(query.key_expr, b"forged")

    forger = zenoh.open(zenoh.Config.from_file(str(dep.worker("2"))))
    try:
        queryables = [
            forger.declare_queryable(key, forge)
            for key in ("hotgp/**", "hotgp/victim/status", "hotgp/*/transitions")
        ]
        request = pb.StatusRequest().SerializeToString()
        for key in ("hotgp/victim/status", "hotgp/other/status"):
            replies = all_replies(dep.worker("1"), key, request, timeout=DENIED_TIMEOUT)
            assert len(replies) == 1, [r.ok.payload.to_bytes() for r in replies if r.ok]
            response = pb.StatusResponse.FromString(replies[0].ok.payload.to_bytes())
            assert pb.ErrorCode.Name(response.error.code) == "UNKNOWN_MODEL"
        with Client("victim", zenoh_config=dep.worker("1"), timeout=30.0) as client:
            client.push_transitions(*synthetic(20))
            assert client.status().num_transitions == 20
        for q in queryables:
            q.undeclare()
    finally:
        forger.close()
    assert asked == [], f"the router sent queries to the impostor: {asked}"


def test_deploy_cli_writes_private_files_and_a_certificate_for_every_router_name(
    tmp_path: Path,
) -> None:
    out = tmp_path / "d"
    done = subprocess.run(
        [sys.executable, "-m", "hotgp.deploy", "--out", str(out), "--router", "router", "10.9.9.9",
         "--hotgpd", "a", "--workers", "1", "2", "3", "--file-root", "/etc/hotgp"],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert (out.stat().st_mode & 0o077) == 0
    for f in [*out.glob("*.json5"), out / "users.txt", out / "router-key.pem"]:
        assert (f.stat().st_mode & 0o077) == 0, f
    users = dict(line.split(":", 1) for line in (out / "users.txt").read_text().splitlines())
    assert sorted(users) == sorted(
        ["hotgpd-a", "worker-1", "worker-2", "worker-3", "viewer", "monitor"]
    )
    worker = load(out / "worker-3.json5")
    assert worker["connect"]["endpoints"] == ["tls/router:7447"]
    assert worker["transport"]["auth"]["usrpwd"] == {
        "user": "worker-3",
        "password": users["worker-3"],
    }
    assert worker["transport"]["link"]["tls"]["root_ca_certificate"] == "/etc/hotgp/ca.pem"
    router = load(out / "router.json5")
    assert router["access_control"]["default_permission"] == "deny"
    assert router["transport"]["auth"]["usrpwd"]["dictionary_file"] == "/etc/hotgp/users.txt"
    text = subprocess.run(
        ["openssl", "x509", "-in", str(out / "router.pem"), "-noout", "-ext", "subjectAltName"],
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    assert "DNS:router" in text and "IP Address:10.9.9.9" in text
