"""Separate hosts on this machine: network namespaces joined by veth pairs to a router host.

    worker host w1 ─┐                       ┌─ hotgpd host d1 (owns hotgp/a-$*)
                    ├─ router host (zenohd) ┤
    worker host w2 ─┘                       └─ hotgpd host d2 (owns hotgp/b-$*)

Each host has one link, to the router host, in a /24 of its own, and one route, to the
router's service address (on the router host's loopback); the router host does not forward
IP, so the only way from a worker to a daemon is through zenohd. Every link is
TLS, every session authenticated, the router enforces access control: the configs are
``hotgp.deploy``'s, the ones the compose setup uses. Both workers run a short training
loop (the CLI), each reaches both daemons' models, stopping one daemon turns its models
into NoServerError while the other's keep serving, and restarting it restores them.

Needs root and iproute2. Without them the test is skipped, except under CI (``CI`` set),
where it fails: CI runs as root here and must exercise it. Namespaces and links carry a
per-run tag and are removed at teardown, also when the test fails.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import pytest
from hotgp.deploy import Deployment, render
from hotgp.server import Zenohd
from service_helpers import hotgpd_binary
from zenohd_helpers import zenohd_binary

REPO = Path(__file__).resolve().parent.parent
HOSTS = ("d1", "d2", "w1", "w2")
"""Hosts besides the router, each on its own link (index + 1 is its subnet's third octet)."""

TRAIN_SETS = {
    "initial_exploration_steps": 100,
    "total_steps": 150,
    "refit_every": 50,
    "rollouts_per_refit": 400,
    "rollout_batch_size": 200,
    "sac_updates_per_step": 1,
    "sac_batch_size": 32,
    "sac_hidden_size": 16,
    "eval_interval_steps": 150,
    "eval_episodes": 1,
    "epoch_length": 50,
}
"""A tiny budget for the workers' training loops."""
SMALL_MODEL = {
    "mlp.hidden": 16,
    "mlp.layers": 1,
    "mlp.max_epochs": 10,
    "gp.num_inducing": 8,
    "gp.max_epochs": 10,
    "gp.min_epochs": 2,
    "gp_subsample": 100,
}


def _require_root_and_ip() -> None:
    why = None
    if os.geteuid() != 0:
        why = "needs root (ip netns)"
    elif shutil.which("ip") is None:
        why = "needs iproute2's ip"
    if why is not None:
        if os.environ.get("CI"):
            pytest.fail(f"{why}, and CI must run this test", pytrace=False)
        pytest.skip(why)


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(["ip", *args], capture_output=True, text=True, check=False)
    if check and proc.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {proc.stderr.strip()}")
    return proc


@dataclass
class Proc:
    """A process in a namespace, its output in a log file."""

    name: str
    popen: subprocess.Popen[bytes]
    log: Path
    _file: IO[bytes]

    def stop(self, grace: float = 15.0) -> int:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(grace)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
        self._file.close()
        return self.popen.returncode

    def tail(self, chars: int = 3000) -> str:
        return self.log.read_text(errors="replace")[-chars:]


@dataclass
class Hosts:
    """The namespaces of one run, their addresses and what runs in them."""

    tag: str
    octet: int
    work: Path
    namespaces: dict[str, str] = field(default_factory=dict)
    veths: list[str] = field(default_factory=list)
    procs: list[Proc] = field(default_factory=list)

    def addr(self, host: str) -> str:
        """The host's address (the router's side of host h is ``router_addr(h)``)."""
        return f"10.{self.octet}.{HOSTS.index(host) + 1}.2"

    def router_addr(self, host: str) -> str:
        return f"10.{self.octet}.{HOSTS.index(host) + 1}.1"

    @property
    def service_addr(self) -> str:
        """The router's one address for every host (routed over each host's link)."""
        return f"10.{self.octet}.0.1"

    def prefix(self, host: str) -> list[str]:
        return ["ip", "netns", "exec", self.namespaces[host]]

    def run(
        self, host: str, args: Sequence[str], timeout: float
    ) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [*self.prefix(host), *args],
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )

    def spawn(self, host: str, name: str, args: Sequence[str]) -> Proc:
        log = self.work / f"{name}.log"
        f = open(log, "ab")  # noqa: SIM115 (closed in Proc.stop)
        popen = subprocess.Popen(
            [*self.prefix(host), *args],
            stdout=f,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
        )
        proc = Proc(name, popen, log, f)
        self.procs.append(proc)
        return proc


def _teardown(hosts: Hosts) -> list[str]:
    """Stop every process, delete every namespace and link of this run; what was left."""
    for proc in hosts.procs:
        proc.stop(grace=5.0)
    for ns in hosts.namespaces.values():
        pids = ip("netns", "pids", ns, check=False).stdout.split()
        for pid in pids:
            try:
                os.kill(int(pid), signal.SIGKILL)
            except (ProcessLookupError, ValueError):
                pass
        ip("netns", "del", ns, check=False)
    for veth in hosts.veths:
        ip("link", "del", veth, check=False)  # only if one was left in the root namespace
    left = [ns for ns in ip("netns", "list").stdout.split() if hosts.tag in ns]
    left += [ln for ln in ip("-o", "link").stdout.splitlines() if hosts.tag in ln]
    return left


@pytest.fixture
def hosts(tmp_path: Path) -> Iterator[Hosts]:
    _require_root_and_ip()
    tag = secrets.token_hex(3)
    h = Hosts(tag=f"hg{tag}", octet=100 + secrets.randbelow(150), work=tmp_path)
    try:
        for host in ("r", *HOSTS):
            ns = f"hg{tag}-{host}"
            ip("netns", "add", ns)
            h.namespaces[host] = ns
            ip("-n", ns, "link", "set", "lo", "up")
        router_ns = h.namespaces["r"]
        for i, host in enumerate(HOSTS, start=1):
            r_end, h_end = f"hg{tag}r{i}", f"hg{tag}h{i}"
            h.veths += [r_end, h_end]
            ip("link", "add", r_end, "netns", router_ns, "type", "veth",
               "peer", "name", h_end, "netns", h.namespaces[host])  # fmt: skip
            ip("-n", router_ns, "addr", "add", f"{h.router_addr(host)}/24", "dev", r_end)
            ip("-n", h.namespaces[host], "addr", "add", f"{h.addr(host)}/24", "dev", h_end)
            ip("-n", router_ns, "link", "set", r_end, "up")
            ip("-n", h.namespaces[host], "link", "set", h_end, "up")
            ip("-n", h.namespaces[host], "route", "add", f"{h.service_addr}/32",
               "via", h.router_addr(host))  # fmt: skip
        ip("-n", router_ns, "addr", "add", f"{h.service_addr}/32", "dev", "lo")
        yield h
    finally:
        left = _teardown(h)
        assert not left, f"left behind after teardown: {left}"


def _deployment(h: Hosts) -> Deployment:
    return render(
        h.work / "deploy",
        router_names=[h.service_addr],
        router_listen=h.service_addr,
        hotgpds=["a", "b"],
        workers=["1", "2"],
    )


def _hotgpd(h: Hosts, dep: Deployment, host: str, name: str, own: str) -> Proc:
    proc = h.spawn(
        host,
        f"hotgpd-{name}",
        [str(hotgpd_binary()), "--zenoh-config", str(dep.hotgpd(name)), "--own", own,
         "--instance", name, "--data-dir", str(h.work / f"data-{name}")],
    )  # fmt: skip
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        if proc.popen.poll() is not None:
            pytest.fail(f"hotgpd {name} exited with {proc.popen.returncode}:\n{proc.tail()}")
        # The compose health check, from a worker host, through the router.
        probe = h.run(
            "w1",
            [str(hotgpd_binary()), "health", "--zenoh-config", str(dep.path("monitor.json5")),
             "--instance", name, "--timeout", "2"],
            timeout=20.0,
        )  # fmt: skip
        if probe.returncode == 0:
            assert json.loads(probe.stdout.splitlines()[0])["owns"] == [own]
            return proc
        time.sleep(0.2)
    pytest.fail(f"hotgpd {name} did not become healthy:\n{proc.tail()}")


PROBE = """
import json, sys
from hotgp import Client, HotGpError
out = {}
for model in sys.argv[2:]:
    try:
        with Client(model, zenoh_config=sys.argv[1], timeout=5.0) as c:
            s = c.status()
            out[model] = {"n": s.num_transitions, "version": s.version}
    except HotGpError as e:
        out[model] = {"error": e.code, "message": e.message}
print(json.dumps(out))
"""


def _ask(h: Hosts, host: str, conf: Path, *models: str) -> dict[str, Any]:
    """Each model's status (or error code) as seen from ``host``."""
    done = h.run(host, [sys.executable, "-c", PROBE, str(conf), *models], timeout=60.0)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.splitlines()[-1])


def _train(h: Hosts, dep: Deployment, host: str, worker: str, model: str) -> Proc:
    sets = [f"--set={k}={v}" for k, v in TRAIN_SETS.items()]
    model_sets = [f"--model-set={k}={v}" for k, v in SMALL_MODEL.items()]
    return h.spawn(
        host,
        f"train-{model}",
        [sys.executable, "-m", "hotgp", "train", "--task", "sparse-reacher", "--method", "mean",
         "--zenoh-config", str(dep.worker(worker)), "--model-name", model,
         "--run-dir", str(h.work / f"run-{model}"), "--no-progress", *sets, *model_sets],
    )  # fmt: skip


def test_workers_reach_two_daemons_through_the_router_only(hosts: Hosts) -> None:
    h = hosts
    dep = _deployment(h)
    assert h.run("r", ["sysctl", "-n", "net.ipv4.ip_forward"], 10).stdout.strip() == "0"
    # No direct route from a worker host to a daemon host.
    direct = h.run("w1", ["bash", "-c", f"exec 3<>/dev/tcp/{h.addr('d1')}/7447"], 10)
    assert direct.returncode != 0 and "unreachable" in direct.stderr.lower(), direct.stderr

    router = Zenohd(
        zenohd_binary(),
        config=dep.path("router.json5"),
        host=h.service_addr,
        port=7447,
        command_prefix=h.prefix("r"),
    )
    router.start()
    try:
        _hotgpd(h, dep, "d1", "a", "hotgp/a-$*")
        b = _hotgpd(h, dep, "d2", "b", "hotgp/b-$*")

        # A short training loop on each worker host, one per daemon, at the same time.
        runs = [_train(h, dep, "w1", "1", "a-w1"), _train(h, dep, "w2", "2", "b-w2")]
        for run in runs:
            try:
                rc = run.popen.wait(600)
            except subprocess.TimeoutExpired:
                pytest.fail(f"{run.name} did not finish in 600 s:\n{run.tail()}")
            assert rc == 0, f"{run.name} exited with {rc}:\n{run.tail()}"
            summary = json.loads((h.work / f"run-{run.name[6:]}" / "summary.json").read_text())
            assert summary, run.name

        # Each worker host sees both daemons' models.
        seen = [
            _ask(h, host, dep.worker(w), "a-w1", "b-w2") for host, w in (("w1", "1"), ("w2", "2"))
        ]
        assert seen[0] == seen[1], seen
        for model in ("a-w1", "b-w2"):
            assert seen[0][model].get("n", 0) >= TRAIN_SETS["total_steps"], seen
            assert seen[0][model]["version"] >= 1, seen
        before = seen[0]

        # Daemon b stops: its model answers NO_SERVER, daemon a's keeps serving.
        assert b.stop() == 0, b.tail()
        down = _ask(h, "w1", dep.worker("1"), "a-w1", "b-w2")
        assert down["a-w1"] == before["a-w1"], down
        assert down["b-w2"]["error"] == "NO_SERVER", down
        assert "no hotgpd owns" in down["b-w2"]["message"], down

        # Restarted on its data, b serves its model again, as it was.
        _hotgpd(h, dep, "d2", "b", "hotgp/b-$*")
        assert _ask(h, "w2", dep.worker("2"), "a-w1", "b-w2") == before
    finally:
        router.cleanup()
        for proc in h.procs:
            proc.stop(grace=10.0)
