"""Zenoh configs for a many-host deployment: one zenohd router, hotgpd daemons, workers.

One function, :func:`render`, writes every file a deployment needs into one directory, so
the compose setup (``make docker-deploy``), the network-namespace test and a real cluster
all use the same configs, differing only in host names and addresses:

``router.json5``
    zenohd: listens on ``tls/<listen>``, checks user/password against ``users.txt``, and
    enforces the access-control rules below (``default_permission: deny``).
``hotgpd-<name>.json5``
    a daemon: Zenoh client of the router over TLS, user ``hotgpd-<name>``.
``worker-<name>.json5``
    a worker: Zenoh client of the router over TLS, user ``worker-<name>``.
``viewer.json5``, ``monitor.json5``
    read-only roles: a viewer may call ``status``, ``rollout`` and the listing only; the monitor may
    only ask ``@hotgpd/*/health`` (container health checks).
``ca.pem``, ``router.pem``, ``router-key.pem``, ``users.txt``
    a certificate authority made for this deployment, the router's certificate (its names
    and addresses as subject alternative names) and the user/password dictionary. The CA's
    key is not kept. Keep the directory private: it holds every password.

Access control on the router, per authenticated user (Zenoh's ``access_control``):

* daemons may declare queryables and reply under the key prefixes and ``@hotgpd/**``,
  and receive queries there; they may ask each other's health (the overlap check);
* workers may query ``<prefix>/*/{create,transitions,fit,rollout,status,delete}`` and
  ``<prefix>/list`` and receive the replies, nothing else: a worker that declares a
  queryable under the prefix to impersonate a daemon is never sent a query;
* everything else is denied, and a client without credentials, or with a wrong password,
  cannot open a session with the router at all.

Zenoh drops a denied message: a denied query gets no reply, which the client reports as
:class:`~hotgp.errors.NoServerError` (measured with zenohd 1.10.2: at once, not after the
time-out, since the router does not tell the client about queryables it may not reach).

``plain=True`` renders the same topology over TCP without TLS, authentication or access
control (for a trusted network or a first try).

Run ``python -m hotgp.deploy --help`` for the command-line form.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import secrets
import subprocess
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

OPERATIONS = ("create", "transitions", "fit", "rollout", "status", "delete")
"""Every model operation (``<prefix>/<model>/<op>``)."""
VIEWER_OPERATIONS = ("status", "rollout")
"""What the read-only viewer role may call."""
LISTING = "list"
"""The model listing, ``<prefix>/list``: workers and viewers may read it."""
HEALTH_KEYS = "@hotgpd/*/health"
"""The daemons' health queryables (one per --instance)."""
PORT = 7447
CERT_DAYS = 30


@dataclass
class Deployment:
    """What :func:`render` writes: the router and the users, with their config files."""

    directory: Path
    router_endpoints: list[str]
    """The locators clients connect to, one per router address (``tls/10.0.0.1:7447``)."""
    passwords: dict[str, str] = field(default_factory=dict)
    """user -> password (also in ``users.txt``)."""

    def path(self, name: str) -> Path:
        """The path of ``name`` in the deployment directory."""
        return self.directory / name

    def hotgpd(self, name: str) -> Path:
        return self.path(f"hotgpd-{name}.json5")

    def worker(self, name: str) -> Path:
        return self.path(f"worker-{name}.json5")


def _scouting_off() -> dict[str, Any]:
    return {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def _client_config(
    connect: Sequence[str], *, user: str | None, password: str | None, ca: str | None
) -> dict[str, Any]:
    conf: dict[str, Any] = {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "listen": {"endpoints": []},
        "scouting": _scouting_off(),
    }
    if ca is not None:
        conf["transport"] = {
            "link": {"tls": {"root_ca_certificate": ca, "verify_name_on_connect": True}},
        }
    if user is not None:
        conf.setdefault("transport", {})["auth"] = {"usrpwd": {"user": user, "password": password}}
    return conf


def access_control(
    prefixes: Sequence[str], servers: Sequence[str], workers: Sequence[str]
) -> dict[str, Any]:
    """The router's ``access_control`` block (see the module docs)."""
    served = [f"{p}/**" for p in prefixes] + ["@hotgpd/**"]
    listings = [f"{p}/{LISTING}" for p in prefixes]
    model_ops = [f"{p}/*/{op}" for p in prefixes for op in OPERATIONS] + listings
    viewer_ops = [f"{p}/*/{op}" for p in prefixes for op in VIEWER_OPERATIONS] + listings
    rules = [
        {
            "id": "servers-declare-and-reply",
            "messages": ["declare_queryable", "reply"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": served,
        },
        {
            "id": "servers-receive-queries",
            "messages": ["query"],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": served,
        },
        {
            "id": "servers-ask-health",
            "messages": ["query", "reply"],
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": [HEALTH_KEYS],
        },
        {
            "id": "workers-call-models",
            "messages": ["query", "reply"],
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": model_ops,
        },
        {
            "id": "viewers-read-models",
            "messages": ["query", "reply"],
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": viewer_ops,
        },
        {
            "id": "monitor-asks-health",
            "messages": ["query", "reply"],
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": [HEALTH_KEYS],
        },
    ]
    subjects = [
        {"id": "servers", "usernames": list(servers), "link_protocols": ["tls"]},
        {"id": "workers", "usernames": list(workers), "link_protocols": ["tls"]},
        {"id": "viewers", "usernames": ["viewer"], "link_protocols": ["tls"]},
        {"id": "monitor", "usernames": ["monitor"], "link_protocols": ["tls"]},
    ]
    policies = [
        {
            "id": "servers",
            "rules": ["servers-declare-and-reply", "servers-receive-queries", "servers-ask-health"],
            "subjects": ["servers"],
        },
        {"id": "workers", "rules": ["workers-call-models"], "subjects": ["workers"]},
        {"id": "viewers", "rules": ["viewers-read-models"], "subjects": ["viewers"]},
        {"id": "monitor", "rules": ["monitor-asks-health"], "subjects": ["monitor"]},
    ]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _openssl(*args: str, cwd: Path) -> None:
    proc = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"openssl {' '.join(args)} failed:\n{proc.stderr[-2000:]}")


def make_certificates(directory: Path, router_names: Sequence[str]) -> None:
    """A CA (``ca.pem``) and the router's certificate (``router.pem``, ``router-key.pem``)
    valid for ``router_names`` (DNS names or IP addresses), made with the openssl CLI."""
    sans = []
    for name in router_names:
        try:
            ipaddress.ip_address(name)
            sans.append(f"IP:{name}")
        except ValueError:
            sans.append(f"DNS:{name}")
    with tempfile.TemporaryDirectory(prefix="hotgp-ca-") as tmp:
        work = Path(tmp)
        _openssl(
            "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
            "-nodes", "-keyout", "ca-key.pem", "-out", "ca.pem", "-days", str(CERT_DAYS),
            "-subj", "/CN=hotgp deployment CA",
            "-addext", "basicConstraints=critical,CA:TRUE",
            "-addext", "keyUsage=critical,keyCertSign,cRLSign",
            cwd=work,
        )  # fmt: skip
        _openssl(
            "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
            "-keyout", "router-key.pem", "-out", "router.csr", "-subj", "/CN=router",
            cwd=work,
        )  # fmt: skip
        ext = work / "router.ext"
        ext.write_text(
            "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\n"
            "extendedKeyUsage=serverAuth\n"
            f"subjectAltName={','.join(sans)}\n"
        )
        _openssl(
            "x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem",
            "-CAcreateserial", "-out", "router.pem", "-days", str(CERT_DAYS),
            "-extfile", "router.ext",
            cwd=work,
        )  # fmt: skip
        for name in ("ca.pem", "router.pem", "router-key.pem"):
            (directory / name).write_bytes((work / name).read_bytes())
    (directory / "router-key.pem").chmod(0o600)


def _write(path: Path, conf: dict[str, Any], what: str) -> None:
    header = f"// {what}\n// Written by hotgp.deploy (python -m hotgp.deploy --help).\n"
    path.write_text(header + json.dumps(conf, indent=2) + "\n")


def render(
    directory: str | Path,
    *,
    router_names: Sequence[str],
    router_listen: str = "0.0.0.0",
    hotgpds: Sequence[str] = ("a", "b"),
    workers: Sequence[str] = ("1", "2"),
    prefixes: Sequence[str] = ("hotgp",),
    plain: bool = False,
    file_root: str | None = None,
    port: int = PORT,
) -> Deployment:
    """Write a deployment's files into ``directory``; see the module docs.

    Args:
        router_names: the names or addresses clients use to reach the router; the first
            is in every client's connect list, all are in its certificate.
        router_listen: the address the router listens on.
        hotgpds, workers: the daemons' and workers' names (users ``hotgpd-<name>``,
            ``worker-<name>``).
        prefixes: the key prefixes the daemons serve under (access control is per prefix).
        plain: TCP without TLS, authentication or access control.
        file_root: where the files will be at run time (a container's mount point), if not
            ``directory``; the configs name certificates and the dictionary by that path.
        port: the router's port.
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    out.chmod(0o700)
    root = file_root or str(out.resolve())
    proto = "tcp" if plain else "tls"
    connect = [f"{proto}/{router_names[0]}:{port}"]
    deployment = Deployment(out, [f"{proto}/{n}:{port}" for n in router_names])
    server_users = [f"hotgpd-{n}" for n in hotgpds]
    worker_users = [f"worker-{n}" for n in workers]
    users = [*server_users, *worker_users, "viewer", "monitor"]
    if not plain:
        make_certificates(out, router_names)
        deployment.passwords = {u: secrets.token_urlsafe(18) for u in users}
        dictionary = out / "users.txt"
        dictionary.write_text("".join(f"{u}:{p}\n" for u, p in deployment.passwords.items()))
        dictionary.chmod(0o600)

    router: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": [f"{proto}/{router_listen}:{port}"]},
        "connect": {"endpoints": []},
        "scouting": _scouting_off(),
    }
    if not plain:
        router["transport"] = {
            "link": {
                "tls": {
                    "root_ca_certificate": f"{root}/ca.pem",
                    "listen_certificate": f"{root}/router.pem",
                    "listen_private_key": f"{root}/router-key.pem",
                }
            },
            "auth": {"usrpwd": {"dictionary_file": f"{root}/users.txt"}},
        }
        router["access_control"] = access_control(prefixes, server_users, worker_users)
    _write(out / "router.json5", router, "zenohd, the router every host connects to")

    ca = None if plain else f"{root}/ca.pem"

    def client(user: str) -> dict[str, Any]:
        pw = deployment.passwords.get(user)
        return _client_config(connect, user=None if plain else user, password=pw, ca=ca)

    for name, user in zip(hotgpds, server_users, strict=True):
        _write(deployment.hotgpd(name), client(user), f"hotgpd {name}: a client of the router")
    for name, user in zip(workers, worker_users, strict=True):
        _write(deployment.worker(name), client(user), f"worker {name}: a client of the router")
    _write(out / "viewer.json5", client("viewer"), "read-only: status and rollout")
    _write(out / "monitor.json5", client("monitor"), "health checks only (@hotgpd/*/health)")
    for conf in out.glob("*.json5"):
        conf.chmod(0o600)  # the client configs hold passwords
    return deployment


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hotgp.deploy", description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="directory to write (made private)")
    p.add_argument(
        "--router", nargs="+", required=True, help="the router's names/addresses for clients"
    )
    p.add_argument("--listen", default="0.0.0.0", help="the router's listen address")
    p.add_argument("--hotgpd", nargs="+", default=["a", "b"], help="daemon names")
    p.add_argument("--workers", nargs="+", default=["1", "2"], help="worker names")
    p.add_argument("--prefix", nargs="+", default=["hotgp"], help="key prefixes served")
    p.add_argument("--file-root", help="where the files will be at run time (containers)")
    p.add_argument("--plain", action="store_true", help="TCP, no TLS/auth/access control")
    args = p.parse_args(argv)
    d = render(
        args.out,
        router_names=args.router,
        router_listen=args.listen,
        hotgpds=args.hotgpd,
        workers=args.workers,
        prefixes=args.prefix,
        plain=args.plain,
        file_root=args.file_root,
    )
    print(
        f"wrote {d.directory}: router.json5, hotgpd-*.json5, worker-*.json5 ({d.router_endpoints})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
