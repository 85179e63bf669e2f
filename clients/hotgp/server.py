"""``Hotgpd``: run a hotgpd server as a child process (tests, benchmarks, one-machine use).

    with Hotgpd(data_dir="runs/data") as server:
        with server.client("cheetah") as client:
            client.push_transitions(...)

The binary is the ``binary`` argument, else ``$HOTGPD``, else ``target/release/hotgpd`` in
the repository this package lives in (``make setup`` builds it). The server listens on a
free loopback port; startup waits until it answers a status query (``UNKNOWN_MODEL`` for
a model that does not exist means it is serving). Leaving the ``with`` block, also on an
exception, sends SIGTERM and, after ``stop_grace`` seconds, SIGKILL.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Self

from hotgp.client import Client
from hotgp.errors import HotGpError, NoServerError

REPO_ROOT = Path(__file__).resolve().parent.parent.parent
DEFAULT_BINARY = REPO_ROOT / "target" / "release" / "hotgpd"
PROBE_MODEL = "__hotgpd_probe__"
"""A model name that never exists: its status answers UNKNOWN_MODEL once the server serves."""


def find_binary(binary: str | Path | None = None) -> Path:
    """The hotgpd binary to run; FileNotFoundError (saying how to build it) if missing."""
    if binary is not None:
        path, origin = Path(binary), "the binary argument"
    elif os.environ.get("HOTGPD"):
        path, origin = Path(os.environ["HOTGPD"]), "HOTGPD"
    else:
        path, origin = DEFAULT_BINARY, "the default path"
    if not path.is_file():
        raise FileNotFoundError(
            f"hotgpd not found at {path} ({origin}): run `make setup` (or `cargo build "
            f"--release -p hotgpd`), or set HOTGPD to the binary"
        )
    return path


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
        ]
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

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.startup_timeout
        last: Exception | None = None
        while time.monotonic() < deadline:
            if self._proc is not None and self._proc.poll() is not None:
                raise RuntimeError(
                    f"hotgpd exited with {self._proc.returncode} during startup:\n{self.log_tail()}"
                )
            try:
                with self.client(PROBE_MODEL, timeout=2.0) as probe:
                    probe.status()
            except NoServerError as exc:
                last = exc
                time.sleep(0.05)
                continue
            except HotGpError as exc:
                if exc.code == "UNKNOWN_MODEL" and self.running():
                    return
                raise RuntimeError(
                    f"hotgpd answered the readiness probe with {exc}:\n{self.log_tail()}"
                ) from exc
            raise RuntimeError(f"hotgpd reports a status for the probe model {PROBE_MODEL!r}")
        raise RuntimeError(
            f"hotgpd did not answer on {self.endpoint} within {self.startup_timeout} s "
            f"({last}):\n{self.log_tail()}"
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
