"""``Hotgpd``: run a hotgpd server as a child process (tests, benchmarks, one-machine use).

    with Hotgpd(data_dir="runs/data") as server:
        with server.client("cheetah") as client:
            client.push_transitions(...)

The binary is the ``binary`` argument, else ``$HOTGPD``, else ``target/release/hotgpd`` in
the repository this package lives in (``make setup`` builds it). The server listens on a
free loopback port; startup waits until it answers its health query
(``@hotgpd/<instance>/health``, declared once the model queryables are). Leaving the
``with`` block, also on an exception, sends SIGTERM and, after ``stop_grace`` seconds,
SIGKILL.

``Zenohd`` does the same for the zenohd router (``make zenohd`` installs the pinned one;
``$ZENOHD`` overrides), on a free loopback port with a config it writes, or one given.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import zenoh

from hotgp.client import Client, client_config

REPO_ROOT = Path(__file__).resolve().parent.parent.parent
DEFAULT_BINARY = REPO_ROOT / "target" / "release" / "hotgpd"
DEFAULT_ZENOHD = REPO_ROOT / ".tools" / "zenohd" / "bin" / "zenohd"
ZENOH_VERSION = "1.10.2"
"""The zenoh version of everything here (workspace, eclipse-zenoh, zenohd)."""


def health_key(instance: str) -> str:
    """The key of a daemon's health queryable (``*``: every daemon)."""
    return f"@hotgpd/{instance}/health"


def ask_health(
    conf: zenoh.Config, instance: str = "*", timeout: float = 2.0
) -> list[dict[str, Any]]:
    """Every health reply to ``@hotgpd/<instance>/health`` within ``timeout`` seconds;
    raises zenoh.ZError when the session cannot open."""
    with zenoh.open(conf) as session:
        replies = session.get(health_key(instance), timeout=timeout)
        return [json.loads(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]


def _find(binary: str | Path | None, env: str, default: Path, how: str) -> Path:
    """``binary``, else ``$env``, else ``default``; FileNotFoundError saying ``how`` to get
    it when the file is missing."""
    if binary is not None:
        path, origin = Path(binary), "the binary argument"
    elif os.environ.get(env):
        path, origin = Path(os.environ[env]), env
    else:
        path, origin = default, "the default path"
    if not path.is_file():
        raise FileNotFoundError(f"{default.name} not found at {path} ({origin}): {how}")
    return path


def find_binary(binary: str | Path | None = None) -> Path:
    """The hotgpd binary to run; FileNotFoundError (saying how to build it) if missing."""
    how = "run `make setup` (or `cargo build --release -p hotgpd`), or set HOTGPD to the binary"
    return _find(binary, "HOTGPD", DEFAULT_BINARY, how)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def port_is_free(port: int, host: str = "127.0.0.1") -> bool:
    """Nothing listens on ``host:port`` now (a bind succeeds)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind((host, port))
        except OSError:
            return False
        return True


class Hotgpd:
    """A hotgpd child process on a free loopback port.

    Args:
        binary: path of hotgpd (default: ``$HOTGPD``, then ``target/release/hotgpd``).
        data_dir: the server's data directory (default: a temporary one, removed on exit).
        port: the TCP port on 127.0.0.1 (default: a free one).
        max_batch: ``--max-batch`` (rows per request), if given.
        key_prefix: ``--key-prefix``.
        zenoh_config: ``--zenoh-config`` file, if given (then ``endpoint`` is only a guess).
        log: ``--log`` level.
        own: ``--own`` patterns (default: none, i.e. everything under ``key_prefix``).
        instance: ``--instance`` (default: a random name, so the readiness probe asks
            this daemon and no other).
        probe_config: a Zenoh config file for the readiness probe (a router setup where
            the daemon does not listen itself); default: straight to ``endpoint``.
        extra_args: more command-line arguments.
        startup_timeout: seconds to wait until the server answers.
        stop_grace: seconds between SIGTERM and SIGKILL on stop.
    """

    def __init__(
        self,
        binary: str | Path | None = None,
        *,
        data_dir: str | Path | None = None,
        port: int | None = None,
        max_batch: int | None = None,
        key_prefix: str = "hotgp",
        zenoh_config: str | Path | None = None,
        log: str = "info",
        own: Sequence[str] = (),
        instance: str | None = None,
        probe_config: str | Path | None = None,
        extra_args: Sequence[str] = (),
        startup_timeout: float = 30.0,
        stop_grace: float = 10.0,
    ) -> None:
        self.binary = find_binary(binary)
        self._tmp = tempfile.TemporaryDirectory(prefix="hotgpd-")
        self.data_dir = Path(data_dir) if data_dir is not None else Path(self._tmp.name) / "data"
        self.port = port if port is not None else free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.key_prefix = key_prefix
        self.log_path = Path(self._tmp.name) / "hotgpd.log"
        self.startup_timeout = startup_timeout
        self.stop_grace = stop_grace
        self.instance = instance or f"t{secrets.token_hex(6)}"
        self.probe_config = probe_config
        self.own = list(own)
        self.args = [
            str(self.binary),
            "--listen",
            self.endpoint,
            "--data-dir",
            str(self.data_dir),
            "--key-prefix",
            key_prefix,
            "--log",
            log,
            "--instance",
            self.instance,
        ]
        for pattern in self.own:
            self.args += ["--own", pattern]
        if max_batch is not None:
            self.args += ["--max-batch", str(max_batch)]
        if zenoh_config is not None:
            self.args += ["--zenoh-config", str(zenoh_config)]
        self.args += list(extra_args)
        self._proc: subprocess.Popen[bytes] | None = None
        self._log_file: Any = None

    # -- lifetime ---------------------------------------------------------------------------

    def start(self) -> Self:
        """Start the process and wait until it serves; RuntimeError if it does not."""
        if self._proc is not None:
            raise RuntimeError("already started")
        if not port_is_free(self.port):
            # Checked first: the readiness probe would be answered by whoever holds it.
            raise RuntimeError(f"cannot start hotgpd: 127.0.0.1:{self.port} is in use")
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self._log_file = open(self.log_path, "ab")  # noqa: SIM115 (closed in stop)
        self._proc = subprocess.Popen(
            self.args, stdout=self._log_file, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL
        )
        try:
            self._wait_ready()
        except BaseException:
            self.stop()
            raise
        return self

    def _probe_conf(self) -> zenoh.Config:
        if self.probe_config is not None:
            return zenoh.Config.from_file(str(self.probe_config))
        return client_config(self.endpoint)

    def health(self, timeout: float = 2.0) -> dict[str, Any] | None:
        """This daemon's health reply (instance, zid, owns, models, version), or None."""
        try:
            replies = ask_health(self._probe_conf(), self.instance, timeout)
        except zenoh.ZError:
            return None
        return replies[0] if replies else None

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.startup_timeout
        while time.monotonic() < deadline:
            if self._proc is not None and self._proc.poll() is not None:
                raise RuntimeError(
                    f"hotgpd exited with {self._proc.returncode} during startup:\n{self.log_tail()}"
                )
            if self.health(timeout=1.0) is not None and self.running():
                return
            time.sleep(0.05)
        raise RuntimeError(
            f"hotgpd (instance {self.instance}) did not answer its health query via "
            f"{self.probe_config or self.endpoint} within {self.startup_timeout} s:\n"
            f"{self.log_tail()}"
        )

    def stop(self) -> int | None:
        """SIGTERM, then SIGKILL after ``stop_grace`` s; returns the exit code (idempotent)."""
        proc = self._proc
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(self.stop_grace)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self._close_log()
        return proc.returncode

    def kill(self) -> None:
        """SIGKILL the server at once (crash tests); the data directory is left as it is."""
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
        self._close_log()

    def _close_log(self) -> None:
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None

    def cleanup(self) -> None:
        """Stop the server and remove the temporary directory (and a temporary data dir)."""
        self.stop()
        self._tmp.cleanup()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.cleanup()

    # -- queries ----------------------------------------------------------------------------

    @property
    def pid(self) -> int | None:
        """The process id, or None before start."""
        return self._proc.pid if self._proc is not None else None

    @property
    def returncode(self) -> int | None:
        """The exit status once the process ended, else None."""
        return self._proc.poll() if self._proc is not None else None

    def running(self) -> bool:
        """The process has started and not exited."""
        return self._proc is not None and self._proc.poll() is None

    def client(self, model: str, **kwargs: Any) -> Client:
        """A :class:`Client` for ``model`` on this server (keyword arguments pass through)."""
        kwargs.setdefault("key_prefix", self.key_prefix)
        return Client(model, endpoint=self.endpoint, **kwargs)

    def log_tail(self, chars: int = 4000) -> str:
        """The end of the server's combined stdout/stderr."""
        try:
            return self.log_path.read_text(errors="replace")[-chars:]
        except OSError:
            return "(no log)"

    def __repr__(self) -> str:
        return (
            f"Hotgpd(endpoint={self.endpoint!r}, data_dir={str(self.data_dir)!r}, pid={self.pid})"
        )


def find_zenohd(binary: str | Path | None = None) -> Path:
    """The zenohd to run: ``binary``, else ``$ZENOHD``, else ``.tools/zenohd/bin/zenohd``
    (``make zenohd``); FileNotFoundError saying how to get it if missing."""
    how = (
        f"run `make zenohd` (zenohd {ZENOH_VERSION} from crates.io into .tools/zenohd), "
        "or set ZENOHD to the binary"
    )
    return _find(binary, "ZENOHD", DEFAULT_ZENOHD, how)


def zenohd_version(binary: Path) -> str:
    """``zenohd --version``'s output (e.g. ``zenohd v1.10.2 built with rustc ...``)."""
    proc = subprocess.run([str(binary), "--version"], capture_output=True, text=True, check=False)
    return (proc.stdout or proc.stderr).strip()


def router_config(port: int, host: str = "127.0.0.1") -> dict[str, Any]:
    """A plain zenohd config: router mode on tcp/``host``:``port``, scouting off."""
    return {
        "mode": "router",
        "listen": {"endpoints": [f"tcp/{host}:{port}"]},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }


class Zenohd:
    """A zenohd router child process.

    Args:
        binary: path of zenohd (default: ``$ZENOHD``, then ``.tools/zenohd/bin/zenohd``).
        config: a config file to run with; default: :func:`router_config` on a free
            loopback port, written to a temporary directory.
        port: the TCP port clients connect to (default: a free one; with ``config``,
            the port that config listens on).
        host: the address the port is checked on.
        command_prefix: prepended to the command line (e.g. ``ip netns exec NS``).
        startup_timeout: seconds to wait until the port accepts connections.
    """

    def __init__(
        self,
        binary: str | Path | None = None,
        *,
        config: str | Path | None = None,
        port: int | None = None,
        host: str = "127.0.0.1",
        command_prefix: Sequence[str] = (),
        startup_timeout: float = 20.0,
    ) -> None:
        self.binary = find_zenohd(binary)
        self._tmp = tempfile.TemporaryDirectory(prefix="zenohd-")
        self.host = host
        self.port = port if port is not None else free_port(host)
        if config is None:
            config = Path(self._tmp.name) / "router.json5"
            config.write_text(json.dumps(router_config(self.port, host), indent=2))
        self.config = Path(config)
        self.endpoint = f"tcp/{host}:{self.port}"
        self.log_path = Path(self._tmp.name) / "zenohd.log"
        self.startup_timeout = startup_timeout
        self.command_prefix = list(command_prefix)
        self.args = [*command_prefix, str(self.binary), "-c", str(self.config)]
        self._proc: subprocess.Popen[bytes] | None = None
        self._log_file: Any = None

    def start(self) -> Self:
        """Start zenohd and wait until its port accepts connections."""
        if self._proc is not None:
            raise RuntimeError("already started")
        self._log_file = open(self.log_path, "ab")  # noqa: SIM115 (closed in stop)
        env = {**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "warn")}
        self._proc = subprocess.Popen(
            self.args,
            stdout=self._log_file,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
        )
        deadline = time.monotonic() + self.startup_timeout
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                tail = self.log_tail()
                self.stop()
                raise RuntimeError(f"zenohd exited with {self._proc.returncode}:\n{tail}")
            if self._accepts():
                return self
            time.sleep(0.05)
        self.stop()
        raise RuntimeError(
            f"zenohd did not listen on {self.host}:{self.port} in {self.startup_timeout} s:\n"
            f"{self.log_tail()}"
        )

    def _accepts(self) -> bool:
        if self.command_prefix:
            # In another network namespace: try the port from there (bash's /dev/tcp).
            probe = f"exec 3<>/dev/tcp/{self.host}/{self.port}"
            done = subprocess.run(
                [*self.command_prefix, "bash", "-c", probe], capture_output=True, check=False
            )
            return done.returncode == 0
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            sock.settimeout(0.5)
            return sock.connect_ex((self.host, self.port)) == 0

    def stop(self) -> int | None:
        """SIGTERM, then SIGKILL after 5 s; the exit code (idempotent)."""
        proc = self._proc
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None
        return proc.returncode

    def cleanup(self) -> None:
        self.stop()
        self._tmp.cleanup()

    def log_tail(self, chars: int = 4000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-chars:]
        except OSError:
            return "(no log)"

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.cleanup()
