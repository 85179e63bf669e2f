"""Recovery (issue 19, item 6): what hotgpd does on restart after a fault in its data dir.

Faults: a kill -9 in the middle of a commit (a large push, a fit's snapshot write), a
truncated, corrupt or garbage snapshot, a damaged page of the SQLite file, a full disk
(a small tmpfs data dir), and twenty kill -9 rounds under mixed load. Each time, on
restart the server must say what it found (a log line), keep serving everything it can,
never serve a model version lower than one it acknowledged without saying so in status
(``Status.recovery``, ``Status.acknowledged_version``), and lose no acknowledged
transition that the fault did not destroy. ``docs/service.md``, "Recovery", lists what the
server does for each.
"""

from __future__ import annotations

import os
import sqlite3
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hotgp import HotGpError, Rollout
from hotgp.server import Hotgpd
from service_helpers import SMALL_CONFIG, expect_error, fitted_model, synthetic

DB = "hotgpd.sqlite3"
PROBE = synthetic(20, seed=4242)[:2]


def db_path(server: Hotgpd) -> Path:
    return server.data_dir / DB


def wal_state(server: Hotgpd) -> tuple[int, int]:
    """(size, mtime_ns) of the WAL file, (0, 0) when there is none."""
    try:
        st = os.stat(str(db_path(server)) + "-wal")
    except FileNotFoundError:
        return 0, 0
    return st.st_size, st.st_mtime_ns


def mean_probe(server: Hotgpd, model: str) -> Rollout:
    with server.client(model) as client:
        return client.rollout(*PROBE, "mean")


def same_rollout(a: Rollout, b: Rollout) -> bool:
    return (
        a.version == b.version
        and a.next_states.tobytes() == b.next_states.tobytes()
        and a.rewards.tobytes() == b.rewards.tobytes()
    )


def kill_when_wal_written(server: Hotgpd, before: tuple[int, int], limit_s: float) -> bool:
    """kill -9 the server as soon as its WAL changes from ``before`` (a commit is being
    written); True if that happened within ``limit_s``, else it is killed anyway."""
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        if wal_state(server) != before:
            server.kill()
            return True
    server.kill()
    return False


def in_thread(fn: Callable[..., Any], *args: Any) -> tuple[threading.Thread, list[Any]]:
    """Start ``fn(*args)`` in a daemon thread; its result (or HotGpError) lands in the list."""
    out: list[Any] = []

    def run() -> None:
        try:
            out.append(fn(*args))
        except HotGpError as exc:
            out.append(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, out


def push_rows(server: Hotgpd, model: str, rows: int, seed: int) -> int:
    with server.client(model, timeout=10.0) as client:
        return client.push_transitions(*synthetic(rows, seed=seed)).accepted


def fit_model(server: Hotgpd, model: str) -> int:
    with server.client(model) as client:
        return client.fit().version


# ---- kill -9 during a commit --------------------------------------------------------------


def test_kill_9_during_a_large_push_commit_keeps_every_ack(
    hotgpd_factory: Callable[..., Hotgpd],
) -> None:
    """Each round sends a 20 000-row push (1.4 MB) and kills the server the moment the WAL
    starts changing: the restart has every earlier ack, and the batch in flight either
    whole or not at all."""
    server = hotgpd_factory()
    rows = 20_000
    acked = 0
    with server.client("big") as client:
        client.create(3, 2, config=SMALL_CONFIG)
        acked += client.push_transitions(*synthetic(rows, seed=1)).accepted
    hit = 0
    for round_ in range(4):
        before = wal_state(server)
        thread, outcome = in_thread(push_rows, server, "big", rows, 100 + round_)
        hit += kill_when_wal_written(server, before, limit_s=20.0)
        thread.join(30.0)
        assert not thread.is_alive()
        server = hotgpd_factory(data_dir=server.data_dir)
        with server.client("big") as client:
            restored = client.status().num_transitions
        acked += sum(x for x in outcome if isinstance(x, int))
        assert restored in (acked, acked + rows), (
            f"round {round_}: {acked} rows acked (+{rows} in flight), {restored} restored"
        )
        acked = restored
        # It says what it found: the model's load logs the transitions it restored.
        assert f"transitions={restored}" in server.log_tail(), server.log_tail()
    assert hit >= 1, "the WAL never changed while a push was in flight"


def test_kill_9_during_a_fit_snapshot_write_serves_a_whole_version(
    hotgpd_factory: Callable[..., Hotgpd],
) -> None:
    """A fit with a multi-megabyte snapshot (a wide MLP), killed when the WAL starts to
    change during the fit (the snapshot's commit, the fit's only write): the restart serves
    the previous version or the new one, whole, never a torn or lower one."""
    config = {
        "mlp": {"hidden": 256, "layers": 3, "max_epochs": 3, "patience": 5},
        "gp": {"num_inducing": 16, "max_epochs": 10, "min_epochs": 3, "noise_rank": 1},
        "gp_subsample": 200,
        "seed": 0,
    }
    server = hotgpd_factory()
    with server.client("wide") as client:
        version, _ = fitted_model(client, n=400, config=config)
    for round_ in range(2):
        before_probe = mean_probe(server, "wide")
        before_wal = wal_state(server)
        thread, _ = in_thread(fit_model, server, "wide")
        wrote = kill_when_wal_written(server, before_wal, limit_s=120.0)
        thread.join(30.0)
        assert wrote, "the fit never wrote its snapshot"
        server = hotgpd_factory(data_dir=server.data_dir)
        with server.client("wide") as client:
            status = client.status()
        assert status.recovery == "", status.recovery
        assert status.version in (version, version + 1), (round_, status.version, version)
        assert status.acknowledged_version == status.version
        assert status.last_fit is not None and status.last_fit.version == status.version
        after = mean_probe(server, "wide")
        if status.version == version:
            assert same_rollout(before_probe, after), "the old version changed"
        assert np.all(np.isfinite(after.next_states))
        version = status.version


# ---- a damaged snapshot -------------------------------------------------------------------


def _damage_snapshot(db: Path, model: str, how: str) -> None:
    con = sqlite3.connect(db)
    try:
        (blob,) = con.execute("SELECT bytes FROM snapshots WHERE model = ?", (model,)).fetchone()
        b = bytearray(blob)
        if how == "truncated":
            b = b[: len(b) // 2]
        elif how == "flipped":
            # One bit in the middle: a weight changes, the snapshot still decodes.
            b[len(b) // 2] ^= 0x10
        elif how == "garbage":
            b = bytearray(np.random.default_rng(0).bytes(len(b)))
        else:
            raise ValueError(how)
        con.execute("UPDATE snapshots SET bytes = ? WHERE model = ?", (bytes(b), model))
        con.commit()
    finally:
        con.close()


@pytest.mark.parametrize("how", ["truncated", "flipped", "garbage"])
def test_damaged_snapshot_is_reported_and_the_rest_served(
    hotgpd_factory: Callable[..., Hotgpd], how: str
) -> None:
    server = hotgpd_factory()
    with server.client("hurt") as client:
        fitted_model(client, n=300)
        client.push_transitions(*synthetic(40, seed=5))
        assert client.fit().version == 2
    with server.client("fine") as client:
        fine_version, _ = fitted_model(client, n=300, seed=9)
    fine_before = mean_probe(server, "fine")
    assert server.stop() == 0
    _damage_snapshot(db_path(server), "hurt", how)

    server = hotgpd_factory(data_dir=server.data_dir)
    # The untouched model: as before, bit for bit.
    assert same_rollout(fine_before, mean_probe(server, "fine"))
    with server.client("fine") as client:
        assert client.status().recovery == ""
    with server.client("hurt") as client:
        status = client.status()
        # Every transition, no fitted model, and the status says which version was lost.
        assert status.num_transitions == 340
        assert status.version == 0 and status.last_fit is None
        assert status.acknowledged_version == 2
        assert "version 2" in status.recovery and "next fit" in status.recovery, status.recovery
        expect_error("NOT_FITTED", client.rollout, *PROBE, "mean")
    log = server.log_tail(20_000)
    assert "hurt" in log and "restored with damage" in log, log
    # The next fit goes on from the acknowledged version, and the note of the loss stays
    # while the unfitted state it described is gone.
    with server.client("hurt") as client:
        assert client.fit().version == 3
        status = client.status()
        assert (status.version, status.acknowledged_version) == (3, 3)
        assert "next fit" not in status.recovery
        assert client.rollout(*PROBE, "mean").version == 3
    server.kill()
    server = hotgpd_factory(data_dir=server.data_dir)
    with server.client("hurt") as client:
        status = client.status()
        assert (status.version, status.recovery, status.num_transitions) == (3, "", 340)
    assert fine_version == 1


# ---- a damaged database page --------------------------------------------------------------


def _pages(db: Path) -> list[tuple[str, int, str]]:
    """(table, page number, page type) of every page (SQLite's dbstat)."""
    con = sqlite3.connect(db)
    try:
        con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        rows = con.execute("SELECT name, pageno, pagetype FROM dbstat ORDER BY pageno").fetchall()
        (page_size,) = con.execute("PRAGMA page_size").fetchone()
    finally:
        con.close()
    assert page_size == 4096
    return [(str(n), int(p), str(t)) for n, p, t in rows]


def _overwrite_page(db: Path, page: int, seed: int, keep: int = 0) -> None:
    """Random bytes over page ``page`` but its first ``keep`` bytes."""
    with open(db, "r+b") as f:
        f.seek((page - 1) * 4096 + keep)
        f.write(np.random.default_rng(seed).bytes(4096 - keep))
        f.flush()
        os.fsync(f.fileno())


@pytest.mark.parametrize("kind", ["leaf", "overflow"])
def test_damaged_database_page_costs_only_its_batch(
    hotgpd_factory: Callable[..., Hotgpd], kind: str
) -> None:
    """Model "many" has 30 batches of 100 rows, each on its own table leaf page plus
    overflow pages (its blobs). One page in the middle is overwritten with random bytes:
    a whole leaf (SQLite finds the page malformed), or an overflow page past its 4-byte
    next-page pointer (only the blob's bytes change, which SQLite cannot see: the batch
    CRC does). The server starts, logs what it found, serves the other model whole and
    "many" without that one batch, and says so in its status."""
    server = hotgpd_factory()
    with server.client("many") as client:
        client.create(3, 2, config=SMALL_CONFIG)
        for i in range(30):
            client.push_transitions(*synthetic(100, seed=i))
        assert client.fit().version == 1
    with server.client("other") as client:
        fitted_model(client, n=300, seed=3)
    other_before = mean_probe(server, "other")
    assert server.stop() == 0
    db = db_path(server)
    pages = [p for name, p, t in _pages(db) if name == "batches" and t == kind]
    assert len(pages) >= 30, pages
    _overwrite_page(db, pages[len(pages) // 3], seed=7, keep=4 if kind == "overflow" else 0)

    server = hotgpd_factory(data_dir=server.data_dir)
    assert same_rollout(other_before, mean_probe(server, "other"))
    with server.client("other") as client:
        status = client.status()
        assert (status.num_transitions, status.recovery) == (300, ""), status.recovery
    with server.client("many") as client:
        status = client.status()
        assert status.num_transitions == 2900, status.num_transitions
        assert "batch" in status.recovery, status.recovery
        # The listing says the same of every model it loaded, without loading the others.
        listed = {m.model: m for m in client.list_models()}
        assert listed["many"].recovery == status.recovery
        assert listed["other"].recovery == ""
        assert status.version == 1, "the snapshot is on other pages"
        assert client.rollout(*PROBE, "mean").version == 1
        # It keeps working: a push and a fit on what is left.
        assert client.push_transitions(*synthetic(10, seed=99)).num_transitions == 2910
        assert client.fit().version == 2
    assert "restored with damage" in server.log_tail(20_000), server.log_tail()


def test_unreadable_models_table_stops_the_start_and_says_why(
    hotgpd_factory: Callable[..., Hotgpd],
) -> None:
    """The one fault with nothing left to serve: the page of the model definitions."""
    server = hotgpd_factory()
    with server.client("gone") as client:
        fitted_model(client, n=100)
    assert server.stop() == 0
    db = db_path(server)
    (page,) = [p for name, p, t in _pages(db) if name == "models" and t == "leaf"]
    _overwrite_page(db, page, seed=3)
    with pytest.raises(RuntimeError) as info:
        hotgpd_factory(data_dir=server.data_dir)
    message = str(info.value)
    assert "exited with 1" in message and "models table is unreadable" in message, message
    assert "restore the data dir" in message


# ---- a full disk --------------------------------------------------------------------------


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 6 MiB tmpfs at tmp_path/disk, unmounted at teardown (after the servers stopped:
    this fixture is set up before ``hotgpd_factory`` and torn down after it)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    proc = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=6m", "tmpfs", str(mount)],
        capture_output=True,
        text=True,
        check=False,
    )
    if proc.returncode != 0:
        pytest.fail(f"cannot mount a tmpfs for the full-disk test: {proc.stderr}")
    try:
        yield mount
    finally:
        umount = subprocess.run(["umount", str(mount)], capture_output=True, text=True, check=False)
        if umount.returncode != 0:
            subprocess.run(["umount", "-l", str(mount)], check=False)


def test_full_disk_refuses_writes_with_storage_and_keeps_serving(
    small_disk: Path, hotgpd_factory: Callable[..., Hotgpd]
) -> None:
    server = hotgpd_factory(data_dir=small_disk / "data")
    with server.client("full") as client:
        version, _ = fitted_model(client, n=300)
        acked = 300
        error: HotGpError | None = None
        for i in range(200):
            try:
                acked += client.push_transitions(*synthetic(2000, seed=i)).accepted
            except HotGpError as exc:
                error = exc
                break
        assert error is not None, "6 MiB never filled up"
        assert error.code == "STORAGE" and "full" in error.message, error
        # Smaller pushes fill what is left, then fail the same way.
        for i in range(200):
            try:
                acked += client.push_transitions(*synthetic(20, seed=1000 + i)).accepted
            except HotGpError as exc:
                assert exc.code == "STORAGE", exc
                break
        else:
            pytest.fail("small pushes never failed on a full disk")
        # Reads and rollouts go on; a fit either commits its snapshot (the WAL may have
        # room) or fails with STORAGE and keeps serving the old version.
        assert client.status().num_transitions == acked
        assert client.rollout(*PROBE, "mean").version == version
        assert [m.num_transitions for m in client.list_models()] == [acked]
        try:
            version = client.fit().version
        except HotGpError as exc:
            assert exc.code == "STORAGE", exc
        assert client.rollout(*PROBE, "mean").version == version
        with server.client("second") as other:
            try:
                other.create(3, 2, config=SMALL_CONFIG)
            except HotGpError as exc:
                assert exc.code == "STORAGE", exc
    assert server.running(), server.log_tail()
    # kill -9 on the full disk, restart on it: every ack is there.
    server.kill()
    server = hotgpd_factory(data_dir=small_disk / "data")
    with server.client("full") as client:
        status = client.status()
        assert (status.num_transitions, status.version) == (acked, version)
        assert client.rollout(*PROBE, "mean").version == version
    # Room again: writes work.
    subprocess.run(["mount", "-o", "remount,size=64m", str(small_disk)], check=True)
    with server.client("full") as client:
        assert client.push_transitions(*synthetic(100, seed=5)).num_transitions == acked + 100
        assert client.fit().version == version + 1


# ---- twenty kill -9 rounds under mixed load ----------------------------------------------


MIXED_CONFIG = {**SMALL_CONFIG, "max_transitions": 2000}
"""Capacity 2000 keeps the fits short however long the pushes go on; the counts checked
are ``num_received`` (kept + evicted: every row ever acknowledged)."""


class _Load:
    """Pushers on two models, a fitter and a roller on the first, a status reader: the
    ack counts (``num_received``) and versions they saw acknowledged, and the rows in
    flight at the kill."""

    def __init__(self, server: Hotgpd, acked: dict[str, int], round_: int) -> None:
        self.server = server
        self.acked = dict(acked)
        self.in_flight = dict.fromkeys(acked, 0)
        self.fit_acked = 0
        self.fit_in_flight = False
        self.problems: list[str] = []
        self.round = round_
        self.stop = threading.Event()
        self.threads = [
            threading.Thread(target=self.push, args=(m, i), daemon=True)
            for i, m in enumerate(acked)
        ]
        self.threads += [
            threading.Thread(target=self.fit, daemon=True),
            threading.Thread(target=self.read, daemon=True),
        ]

    def push(self, model: str, k: int) -> None:
        rng = np.random.default_rng(self.round * 10 + k)
        with self.server.client(model, timeout=5.0) as client:
            while not self.stop.is_set():
                n = int(rng.integers(1, 200))
                self.in_flight[model] = n
                try:
                    ack = client.push_transitions(*synthetic(n, seed=int(rng.integers(1 << 30))))
                except HotGpError:
                    return
                if ack.num_received != self.acked[model] + n:
                    self.problems.append(f"{model}: ack {ack} after {self.acked[model]}")
                self.acked[model] = ack.num_received
                self.in_flight[model] = 0
                time.sleep(0.01)

    def fit(self) -> None:
        with self.server.client("mixed-a", timeout=5.0, fit_timeout=30.0) as client:
            while not self.stop.is_set():
                self.fit_in_flight = True
                try:
                    self.fit_acked = max(self.fit_acked, client.fit().version)
                except HotGpError:
                    return
                self.fit_in_flight = False

    def read(self) -> None:
        with self.server.client("mixed-a", timeout=5.0) as client:
            while not self.stop.is_set():
                try:
                    client.status()
                    # The version acknowledged before the request was sent: one acked
                    # while the rollout is in flight may come after the version it pinned.
                    seen = self.fit_acked
                    if seen:
                        v = client.rollout(*PROBE, "sample", seed=1).version
                        if v < seen:
                            self.problems.append(f"rollout of version {v} after {seen} was acked")
                except HotGpError:
                    return

    def run(self, seconds: float) -> None:
        for t in self.threads:
            t.start()
        time.sleep(seconds)
        self.server.kill()
        self.stop.set()
        for t in self.threads:
            t.join(30.0)
            assert not t.is_alive(), "a load thread did not notice the dead server"


def test_twenty_kill_9_rounds_under_mixed_load_lose_no_ack(
    hotgpd_factory: Callable[..., Hotgpd],
) -> None:
    rng = np.random.default_rng(20)
    server = hotgpd_factory()
    acked = {"mixed-a": 0, "mixed-b": 0}
    for model in acked:
        with server.client(model) as client:
            client.create(3, 2, config=MIXED_CONFIG)
            acked[model] = client.push_transitions(*synthetic(200, seed=len(model))).accepted
    fit_acked = 0
    for round_ in range(20):
        load = _Load(server, acked, round_)
        load.run(float(rng.uniform(0.3, 1.5)))
        assert not load.problems, load.problems
        server = hotgpd_factory(data_dir=server.data_dir)
        fit_acked = max(fit_acked, load.fit_acked)
        for model in acked:
            with server.client(model) as client:
                status = client.status()
            restored = status.num_received
            assert status.num_transitions == min(restored, 2000)
            want = (load.acked[model], load.acked[model] + load.in_flight[model])
            assert restored in want, (
                f"round {round_} {model}: {load.acked[model]} acked, "
                f"+{load.in_flight[model]} in flight, {restored} restored"
            )
            assert status.recovery == "", status.recovery
            acked[model] = restored
            if model == "mixed-a":
                assert status.version >= fit_acked, (round_, status.version, fit_acked)
                assert status.acknowledged_version == status.version
                fit_acked = status.version
                if fit_acked:
                    with server.client(model) as client:
                        assert client.rollout(*PROBE, "mean").version == fit_acked
    assert fit_acked >= 1, "no fit finished in twenty rounds"
