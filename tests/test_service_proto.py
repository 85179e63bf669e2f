"""The wire layer without a server: generated code, arrays, rules, and the client's errors.

Zenoh peers made here (no hotgpd) check what the client does when nothing answers, when a
queryable never replies, and that local validation raises before anything is sent.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from google.protobuf import __version__ as protobuf_version
from hotgp import Client, NoServerError, ServerReplyError
from hotgp._arrays import decode, encode
from hotgp._gen import GENERATED, OUT_DIR, generate
from hotgp._proto import hotgp_pb2 as pb
from hotgp.rules import RULES, Rule, make_rule
from hotgp.server import free_port


def test_generated_module_is_up_to_date(tmp_path: Path) -> None:
    generate(tmp_path)
    for name in GENERATED:
        fresh = (tmp_path / name).read_text()
        checked_in = (OUT_DIR / name).read_text()
        assert fresh == checked_in, (
            f"clients/hotgp/_proto/{name} is out of date with proto/hotgp.proto: run "
            "`python clients/scripts/gen_proto.py` and commit the result"
        )


def test_protobuf_runtime_matches_generated_code() -> None:
    major, minor = (int(p) for p in protobuf_version.split(".")[:2])
    assert major == 7 and minor >= 35, "grpcio-tools 1.85.4 code needs protobuf>=7.35.1,<8"
    assert pb.ErrorCode.Name(pb.NOT_FITTED) == "NOT_FITTED"


def test_arrays_round_trip_bit_exactly() -> None:
    rng = np.random.default_rng(0)
    special = np.array([0.0, -0.0, 5e-324, -1e308, 1.0 + 2**-52, np.pi, 1e-300])
    for x in (
        rng.standard_normal((7, 5)),
        rng.standard_normal((6, 4))[:, ::2],  # not contiguous
        rng.standard_normal(9).astype(">f8"),  # big-endian
        special.reshape(7, 1),
        rng.standard_normal((3, 4, 4)),
    ):
        msg = pb.Array.FromString(encode(x).SerializeToString())
        assert msg.dtype == pb.FLOAT64 and list(msg.shape) == list(x.shape)
        assert len(msg.data) == x.size * 8
        y = decode(msg, "x")
        assert y.dtype == np.float64 and y.shape == x.shape and y.flags.writeable
        assert y.astype("<f8").tobytes() == np.ascontiguousarray(x, "<f8").tobytes()


def test_decode_rejects_malformed_arrays() -> None:
    good = encode(np.ones((2, 3)))
    with pytest.raises(ValueError, match="bytes"):
        decode(pb.Array(data=good.data[:-1], shape=[2, 3], dtype=pb.FLOAT64), "x")
    with pytest.raises(ValueError, match="FLOAT64"):
        decode(pb.Array(data=good.data, shape=[2, 3], dtype=pb.FLOAT32), "x")


def test_rules_fill_defaults_and_round_trip() -> None:
    assert make_rule("hot_gp") == Rule(
        "hot_gp", {"q_lo": 0.5, "q_hi": 1.0, "sample_state": False, "reward_scale": "std_dev"}
    )
    for name in RULES:
        rule = make_rule(name)
        back = Rule.from_proto(pb.Rule.FromString(rule.to_proto().SerializeToString()))
        assert back == rule
    assert Rule.from_proto(pb.Rule()) is None
    assert make_rule("hucrl_search", clip=float("inf")).params["clip"] == float("inf")


@pytest.mark.parametrize(
    ("name", "params", "match"),
    [
        ("nope", {}, "unknown rule"),
        ("mean", {"q_lo": 0.3}, "takes no parameters"),
        ("hot_gp", {"beta": 1.0}, "takes q_lo"),
        ("hucrl", {"q_lo": 0.5}, "takes beta"),
        ("hot_gp", {"q_lo": 1.0}, "q_lo"),
        ("hot_gp", {"q_lo": 0.6, "q_hi": 0.5}, "q_hi"),
        ("optimistic_independent", {"reward_scale": "var"}, "reward_scale"),
        ("hucrl", {"beta": -1.0}, "beta"),
        ("hucrl_search", {"clip": float("nan")}, "clip"),
        ("hucrl_search", {"num_samples": 2.5}, "num_samples"),
    ],
)
def test_bad_rule_parameters_raise_value_error(name: str, params: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_rule(name, **params)


# ---- a client against Zenoh peers that are not hotgpd ---------------------------------------


def _peer(port: int) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return zenoh.open(conf)


@pytest.fixture
def silent_peer() -> Iterator[tuple[str, list[zenoh.Query]]]:
    """A Zenoh peer with a queryable on hotgp/silent/** that never replies (and nothing
    else); yields its endpoint and the queries it received."""
    port = free_port()
    session = _peer(port)
    received: list[zenoh.Query] = []  # held so the queries stay open until the timeout
    queryable = session.declare_queryable("hotgp/silent/**", received.append)
    yield f"tcp/127.0.0.1:{port}", received
    queryable.undeclare()
    received.clear()
    session.close()


def test_nothing_listening_raises_no_server_error() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(NoServerError, match=endpoint):
        Client("m", endpoint=endpoint)


def test_no_queryable_raises_no_server_error_naming_key_and_endpoint(
    silent_peer: tuple[str, list[zenoh.Query]],
) -> None:
    endpoint, _ = silent_peer
    with Client("other", endpoint=endpoint, timeout=5.0) as client:
        started = time.monotonic()
        with pytest.raises(NoServerError) as info:
            client.status()
        assert time.monotonic() - started < 4.0, "no queryable: the query ends at once"
    assert "hotgp/other/status" in str(info.value) and endpoint in str(info.value)
    assert info.value.code == "NO_SERVER"


def test_a_queryable_that_never_replies_times_out(
    silent_peer: tuple[str, list[zenoh.Query]],
) -> None:
    endpoint, received = silent_peer
    with Client("silent", endpoint=endpoint, timeout=0.5) as client:
        started = time.monotonic()
        with pytest.raises(NoServerError, match="timeout"):
            client.status()
        elapsed = time.monotonic() - started
    assert 0.4 < elapsed < 5.0
    assert len(received) == 1


def test_reply_err_and_garbage_replies_raise_server_reply_error() -> None:
    port = free_port()
    session = _peer(port)

    def answer(query: zenoh.Query) -> None:
        if str(query.key_expr).endswith("/status"):
            query.reply_err(b"not today")
        else:
            query.reply(query.key_expr, b"\xff\xfe garbage")

    queryable = session.declare_queryable("hotgp/odd/**", answer)
    try:
        with Client("odd", endpoint=f"tcp/127.0.0.1:{port}") as client:
            with pytest.raises(ServerReplyError, match="not today"):
                client.status()
            with pytest.raises(ServerReplyError, match="FitResponse"):
                client.fit(timeout=5.0)
    finally:
        queryable.undeclare()
        session.close()


def test_client_validates_locally_before_sending(
    silent_peer: tuple[str, list[zenoh.Query]],
) -> None:
    endpoint, received = silent_peer
    s, a = np.zeros((4, 3)), np.zeros((4, 2))
    with Client("silent", endpoint=endpoint, timeout=0.5) as client:
        bad_calls = [
            lambda: client.push_transitions(s, a, s[:, :2], np.zeros(4)),
            lambda: client.push_transitions(s, a, s, np.zeros(3)),
            lambda: client.push_transitions(s[:0], a[:0], s[:0], np.zeros(0)),
            lambda: client.push_transitions(s, a, s, np.array([0, 1, np.nan, 0])),
            lambda: client.push_transitions(s, a, s, np.zeros((4, 2))),
            lambda: client.push_transitions(s.astype(str), a, s, np.zeros(4)),
            lambda: client.rollout(s, a[:3]),
            lambda: client.rollout(s.ravel(), a),
            lambda: client.rollout(s, a, "mean", q_lo=0.2),
            lambda: client.rollout(s, a, q_lo=0.2),
            lambda: client.rollout(s, a, "hucrl"),
            lambda: client.rollout(s, a, "hucrl", eta=np.full((4, 3), 2.0)),
            lambda: client.rollout(s, a, "hucrl", eta=np.zeros((4, 2))),
            lambda: client.rollout(s, a, "sample", eta=np.zeros((4, 3))),
            lambda: client.rollout(s, a, "hot_gp", seed=-1),
            lambda: client.rollout(np.full((4, 3), np.inf), a),
            lambda: client.create(0, 2),
            lambda: client.create(3, 2, q_lo=0.5),
        ]
        for i, call in enumerate(bad_calls):
            with pytest.raises(ValueError):
                call()
            assert not received, f"bad call {i} reached the network"
    with pytest.raises(ValueError, match="key chunk"):
        Client("a/b", endpoint=endpoint)


def test_client_is_usable_from_threads(silent_peer: tuple[str, list[zenoh.Query]]) -> None:
    endpoint, _ = silent_peer
    errors: list[BaseException] = []
    with Client("none", endpoint=endpoint, timeout=1.0) as client:

        def worker() -> None:
            try:
                client.status()
            except NoServerError:
                pass
            except BaseException as exc:  # noqa: BLE001 (collected and asserted)
                errors.append(exc)

        threads = [threading.Thread(target=worker) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(10)
    assert not errors
