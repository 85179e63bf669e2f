"""Models spread over several hotgpd daemons behind one zenohd router (``--own``).

Each daemon answers only for the patterns it owns: a key nobody owns gets no reply, which
the client reports at once as NoServerError naming the key (not a time-out), and every
owned key gets exactly one reply. A daemon takes over another's models by opening its
data directory after it stopped; while the first runs, the directory is locked.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh
from hotgp import Client, HotGpError, NoServerError, ServerReplyError
from hotgp._proto import hotgp_pb2 as pb
from hotgp.deploy import Deployment
from hotgp.server import Hotgpd, Zenohd
from service_helpers import SMALL_CONFIG, fitted_model, hotgpd_binary, synthetic
from zenohd_helpers import all_replies

Started = Callable[..., Hotgpd]


def daemon(
    factory: Started, dep: Deployment, name: str, data_dir: Path, *own: str, **kw: object
) -> Hotgpd:
    """hotgpd ``name`` as a client of the deployment's router, owning ``own``."""
    return factory(
        zenoh_config=dep.hotgpd(name),
        probe_config=dep.worker("1"),
        data_dir=data_dir,
        own=own,
        instance=name,
        **kw,
    )


def worker(dep: Deployment, model: str, **kw: object) -> Client:
    return Client(model, zenoh_config=dep.worker("1"), **kw)


def push(client: Client, n: int = 50, seed: int = 0) -> int:
    return client.push_transitions(*synthetic(n, seed=seed)).num_transitions


def test_two_daemons_split_the_models(
    hotgpd_factory: Started, plain_deployment: tuple[Deployment, Zenohd], tmp_path: Path
) -> None:
    dep, _ = plain_deployment
    a = daemon(hotgpd_factory, dep, "a", tmp_path / "a", "a-$*")
    b = daemon(hotgpd_factory, dep, "b", tmp_path / "b", "hotgp/b-$*")
    with worker(dep, "a-1") as ca, worker(dep, "b-1") as cb:
        assert push(ca) == 50
        assert push(cb, 30) == 30
    assert a.health()["models"] == ["a-1"]
    assert b.health()["models"] == ["b-1"]
    assert a.health()["owns"] == ["hotgp/a-$*"]

    # The listing: each daemon answers with the models it owns; the client merges them.
    listing = pb.ListRequest().SerializeToString()
    assert len(all_replies(dep.worker("1"), "hotgp/list", listing)) == 2
    with worker(dep, "a-1") as ca:
        assert {m.model: m.num_transitions for m in ca.list_models()} == {"a-1": 50, "b-1": 30}

    # Exactly one reply for an owned key, from its owner.
    replies = all_replies(
        dep.worker("1"), "hotgp/b-1/status", pb.StatusRequest().SerializeToString()
    )
    assert len(replies) == 1
    status = pb.StatusResponse.FromString(replies[0].ok.payload.to_bytes())
    assert status.ok.num_transitions == 30

    # A key nobody owns: NoServerError at once, naming the key, and no model appears.
    with worker(dep, "c-1", timeout=10.0) as cc:
        started = time.monotonic()
        with pytest.raises(NoServerError) as info:
            push(cc)
        assert time.monotonic() - started < 5.0, "an unowned key must not wait for the time-out"
        assert "hotgp/c-1/transitions" in str(info.value)
        assert "no hotgpd owns" in str(info.value)
    assert a.health()["models"] == ["a-1"] and b.health()["models"] == ["b-1"]

    # A delete reaches the owner only.
    with worker(dep, "b-1") as cb:
        assert cb.delete() == 30
        assert [m.model for m in cb.list_models()] == ["a-1"]
    assert b.health()["models"] == [] and a.health()["models"] == ["a-1"]


def test_nested_prefixes_do_not_shadow_each_other(
    hotgpd_factory: Started, plain_deployment: tuple[Deployment, Zenohd], tmp_path: Path
) -> None:
    """The issue's case: one daemon on `hotgp`, another on `hotgp/b`. The first's catch-all
    used to answer BAD_KEY for the second's keys (two replies, the client takes either)."""
    dep, _ = plain_deployment
    daemon(hotgpd_factory, dep, "a", tmp_path / "a")  # everything under hotgp
    daemon(hotgpd_factory, dep, "b", tmp_path / "b", key_prefix="hotgp/b")
    status = pb.StatusRequest().SerializeToString()
    with Client("m", zenoh_config=dep.worker("1"), key_prefix="hotgp/b") as deep:
        assert push(deep, 20) == 20
        assert deep.status().num_transitions == 20
    for key, code in [
        ("hotgp/b/m/status", None),  # b's model
        ("hotgp/b/m/explode", "BAD_KEY"),  # b's model, unknown operation: b's catch-all
        ("hotgp/m/status", "UNKNOWN_MODEL"),  # a's namespace, no such model
        ("hotgp/m/explode", "BAD_KEY"),  # a's catch-all
    ]:
        replies = all_replies(dep.worker("1"), key, status)
        assert len(replies) == 1, (key, len(replies))
        response = pb.StatusResponse.FromString(replies[0].ok.payload.to_bytes())
        got = (
            None
            if response.WhichOneof("result") == "ok"
            else pb.ErrorCode.Name(response.error.code)
        )
        assert got == code, (key, got, response.error.message)
    # Each prefix's listing has one answer, its own daemon's: `hotgp/b/list` is not a's
    # model `b` with an unknown operation.
    listing = pb.ListRequest().SerializeToString()
    for key, models in [("hotgp/list", []), ("hotgp/b/list", ["m"])]:
        replies = all_replies(dep.worker("1"), key, listing)
        assert len(replies) == 1, (key, len(replies))
        response = pb.ListResponse.FromString(replies[0].ok.payload.to_bytes())
        assert [m.model for m in response.ok.models] == models, key


def test_one_daemon_several_prefixes(
    hotgpd_factory: Started, plain_deployment: tuple[Deployment, Zenohd], tmp_path: Path
) -> None:
    dep, _ = plain_deployment
    a = daemon(hotgpd_factory, dep, "a", tmp_path / "a", "hotgp/a-$*", "lab/cheetah")
    with Client("cheetah", zenoh_config=dep.worker("1"), key_prefix="lab") as lab:
        assert push(lab, 10) == 10
    with worker(dep, "cheetah", timeout=10.0) as wrong_prefix, pytest.raises(NoServerError):
        wrong_prefix.status()
    assert a.health()["models"] == ["cheetah"]
    # One listing per prefix, each with the models owned under it.
    with Client("x", zenoh_config=dep.worker("1"), key_prefix="lab") as lab:
        assert [m.model for m in lab.list_models()] == ["cheetah"]
    with worker(dep, "a-1") as hot:
        assert hot.list_models() == []


def test_a_second_writer_is_refused_and_a_successor_takes_over(
    hotgpd_factory: Started, plain_deployment: tuple[Deployment, Zenohd], tmp_path: Path
) -> None:
    dep, _ = plain_deployment
    shared = tmp_path / "shared"
    first = daemon(hotgpd_factory, dep, "a", shared, "a-$*")
    with worker(dep, "a-1", timeout=60.0) as client:
        version, (s, a, _, _) = fitted_model(client, n=300, config=SMALL_CONFIG)
        before = client.rollout(s[:10], a[:10], "hot_gp", seed=4)

    # Another daemon on the same data dir: refused at start, saying who holds it.
    second = Hotgpd(
        hotgpd_binary(),
        zenoh_config=dep.hotgpd("b"),
        probe_config=dep.worker("1"),
        data_dir=shared,
        own=["b-$*"],
        instance="b",
        startup_timeout=20.0,
    )
    try:
        with pytest.raises(RuntimeError, match="in use by another hotgpd"):
            second.start()
        assert second.returncode not in (None, 0)
        assert f"pid {first.pid}" in second.log_tail()
    finally:
        second.cleanup()

    # The owner stops: its models are gone from the network (NoServerError, fast) ...
    first.stop()
    with worker(dep, "a-1", timeout=10.0) as client, pytest.raises(NoServerError):
        client.status()
    # ... until a successor opens the same data dir with a pattern that covers them.
    successor = daemon(hotgpd_factory, dep, "c", shared, "a-1")
    with worker(dep, "a-1", timeout=60.0) as client:
        status = client.status()
        after = client.rollout(s[:10], a[:10], "hot_gp", seed=4)
    assert status.version == version and status.num_transitions == 300
    assert np.array_equal(before.next_states, after.next_states)
    assert successor.health()["models"] == ["a-1"]


def test_a_daemon_overlapping_another_refuses_to_start(
    plain_deployment: tuple[Deployment, Zenohd], hotgpd_factory: Started, tmp_path: Path
) -> None:
    dep, _ = plain_deployment
    daemon(hotgpd_factory, dep, "a", tmp_path / "a", "a-$*")
    for own, instance, why in [
        (["*"], "b", "overlaps"),
        (["a-7"], "b", "overlaps"),
        (["z-$*"], "a", "already serves as instance"),
    ]:
        late = Hotgpd(
            hotgpd_binary(),
            zenoh_config=dep.hotgpd("b"),
            probe_config=dep.worker("1"),
            data_dir=tmp_path / f"late-{own[0]}",
            own=own,
            instance=instance,
            startup_timeout=20.0,
        )
        try:
            # The probe may be answered by daemon a (same instance name): wait for the exit.
            with contextlib.suppress(RuntimeError):
                late.start()
            deadline = time.monotonic() + 20.0
            while late.running() and time.monotonic() < deadline:
                time.sleep(0.05)
            assert late.returncode not in (None, 0), f"{own} as {instance} kept running"
            assert why in late.log_tail(), late.log_tail()
        finally:
            late.cleanup()


def test_a_second_answer_to_one_key_is_an_error_not_a_coin_toss(
    hotgpd_factory: Started, plain_deployment: tuple[Deployment, Zenohd], tmp_path: Path
) -> None:
    """Without access control anything may declare a queryable under the prefix. Zenoh's
    default consolidation would keep one of two replies; the client asks for all of them and
    refuses to choose."""
    dep, _ = plain_deployment
    daemon(hotgpd_factory, dep, "a", tmp_path / "a")
    forger = zenoh.open(zenoh.Config.from_file(str(dep.worker("2"))))
    try:
        forger.declare_queryable("hotgp/**", lambda q: q.reply(q.key_expr, b"forged"))
        with (
            worker(dep, "m", timeout=10.0) as client,
            pytest.raises(ServerReplyError, match="more than one reply"),
        ):
            client.status()
    finally:
        forger.close()
    with worker(dep, "m", timeout=10.0) as client, pytest.raises(HotGpError) as info:
        client.status()
    assert info.value.code == "UNKNOWN_MODEL"
