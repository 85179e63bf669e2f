"""Every bound of hotgpd, over Zenoh: a request past it gets its typed error quickly, and
the next good request succeeds (the server keeps serving).

Fits and rollouts past their slots (BUSY) are shown deterministically by the Rust tests
(``server/hotgpd/tests/bounds.rs``, which pause a commit with a test hook); here each
remaining bound is exercised end to end with small limits given as flags.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hotgp import Client, HotGpError
from hotgp._proto import hotgp_pb2 as pb
from hotgp.server import Hotgpd
from service_helpers import (
    ACTION_DIM,
    SMALL_CONFIG,
    STATE_DIM,
    expect_error,
    hotgpd_binary,
    synthetic,
)

D, M = STATE_DIM, ACTION_DIM
T = D + 1
LIMITS = {
    "--max-request-bytes": 25_000,
    "--max-reply-bytes": 18_000,
    "--max-models": 4,
    "--max-hucrl-samples": 16,
}
"""Small limits: 400 transitions of D=3, M=2 are 28 800 bytes of arrays; a 100-row rollout
with its prediction replies 19 200 bytes of arrays, without it 3 200."""

FAST = 5.0
"""Client timeout for requests that must be refused at once (nothing allocated)."""


def limit_args(limits: dict[str, int]) -> list[str]:
    return [x for k, v in limits.items() for x in (k, str(v))]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Hotgpd]:
    data_dir = tmp_path_factory.mktemp("bounds")
    with Hotgpd(hotgpd_binary(), data_dir=data_dir, extra_args=limit_args(LIMITS)) as server:
        with server.client("good") as client:
            client.create(D, M, config=SMALL_CONFIG)
            s, a, s2, r = synthetic(300)
            for i in range(0, 300, 100):
                client.push_transitions(
                    s[i : i + 100], a[i : i + 100], s2[i : i + 100], r[i : i + 100]
                )
            client.fit()
        yield server


@pytest.fixture(scope="module")
def good(server: Hotgpd) -> Iterator[Client]:
    with server.client("good", timeout=FAST) as client:
        yield client


def still_serving(good: Client) -> None:
    """The next good request succeeds."""
    s, a, _, _ = synthetic(8, seed=5)
    assert good.status().num_transitions == 300
    assert good.rollout(s, a, "mean").rewards.shape == (8,)


def test_request_bytes_are_checked_before_decoding(good: Client) -> None:
    s, a, s2, r = synthetic(400, seed=1)
    expect_error("REQUEST_TOO_LARGE", good.push_transitions, s, a, s2, r)
    # Garbage of that size is refused on its size, before anyone tries to decode it.
    err = expect_error(
        "REQUEST_TOO_LARGE",
        lambda: good.parse_response(
            "transitions",
            good.query_raw("transitions", b"\xff" * 30_000),
            pb.TransitionsResponse,
        ),
    )
    assert "25000" in err.message
    still_serving(good)


@pytest.mark.parametrize(
    ("config", "field"),
    [
        ({"mlp": {"hidden": 1_000_000_000}}, "mlp.hidden"),
        ({"gp": {"num_inducing": 100_000_000}}, "gp.num_inducing"),
        ({"mlp": {"layers": 10_000}}, "mlp.layers"),
        ({"ensemble": {"members": 100_000, "elites": 5}, "kind": "ensemble"}, "ensemble.members"),
        ({"gp": {"num_latents": 1_000_000}}, "gp.num_latents"),
        ({"gp_subsample": 1_000_000_000}, "gp_subsample"),
        ({"gp": {"max_epochs": 1_000_000_000}}, "gp.max_epochs"),
        ({"max_transitions": 1_000_000_000}, "max_transitions"),
    ],
)
def test_config_sizes_are_refused_fast_naming_the_field(
    server: Hotgpd, good: Client, config: dict[str, object], field: str
) -> None:
    with server.client("huge", timeout=FAST) as client:
        started = time.monotonic()
        err = expect_error("LIMIT_EXCEEDED", client.create, D, M, config=config)
        elapsed = time.monotonic() - started
    # The value and the limit are named, and the refusal came within the short timeout.
    assert err.message.startswith(field), err.message
    assert "limit of" in err.message
    assert elapsed < FAST
    with server.client("huge", timeout=FAST) as client:
        expect_error("UNKNOWN_MODEL", client.status)
    still_serving(good)


def test_dims_past_their_limits_are_refused(server: Hotgpd, good: Client) -> None:
    with server.client("wide", timeout=FAST) as client:
        err = expect_error("LIMIT_EXCEEDED", client.create, 100_000, 1)
        assert err.message.startswith("state_dim = 100000")
        expect_error("LIMIT_EXCEEDED", client.create, 3, 100_000)
    still_serving(good)


def test_rule_cost_knobs_are_bounded_and_clip_inf_means_no_clipping(good: Client) -> None:
    s, a, _, _ = synthetic(10, seed=2)
    err = expect_error("LIMIT_EXCEEDED", good.rollout, s, a, "hucrl_search", num_samples=1_000_000)
    assert "hucrl_search.num_samples" in err.message
    out = good.rollout(s, a, "hucrl_search", num_samples=16, clip=float("inf"), beta=0.5)
    assert out.next_states.shape == (10, D) and np.all(np.isfinite(out.next_states))
    still_serving(good)


def test_replies_past_the_limit_are_an_error_not_silence(good: Client) -> None:
    s, a, _, _ = synthetic(100, seed=3)
    err = expect_error("REPLY_TOO_LARGE", good.rollout, s, a, "sample", return_prediction=True)
    assert "18000" in err.message
    out = good.rollout(s, a, "sample")
    assert out.next_states.shape == (100, D)
    still_serving(good)


def test_reply_limit_follows_the_transport(hotgpd_factory: object, tmp_path: Path) -> None:
    """A reply over the Zenoh config's max_message_size is REPLY_TOO_LARGE: Zenoh would
    drop it on the receiving side without telling anyone."""
    zconf = tmp_path / "zenoh.json5"
    zconf.write_text(json.dumps({"transport": {"link": {"rx": {"max_message_size": 131072}}}}))
    server = hotgpd_factory(zenoh_config=zconf)  # type: ignore[operator]
    with server.client("m", timeout=30.0) as client:
        client.create(D, M, config=SMALL_CONFIG)
        client.push_transitions(*synthetic(200))
        client.fit()
        s, a, _, _ = synthetic(500, seed=4)
        # 500 rows x (4 + 4 + 16) f64 = 96 000 bytes > 131 072 - 65 536.
        err = expect_error("REPLY_TOO_LARGE", client.rollout, s, a, return_prediction=True)
        assert "max_message_size" in err.message
        assert client.rollout(s, a).rewards.shape == (500,)


def test_rows_per_request(hotgpd_factory: object) -> None:
    server = hotgpd_factory(max_batch=50)  # type: ignore[operator]
    with server.client("m", timeout=FAST) as client:
        expect_error("BATCH_TOO_LARGE", client.push_transitions, *synthetic(51))
        assert client.push_transitions(*synthetic(50)).num_transitions == 50


def test_number_of_models(hotgpd_factory: object) -> None:
    server = hotgpd_factory(extra_args=["--max-models", "2"])  # type: ignore[operator]
    with server.client("a", timeout=FAST) as a, server.client("b", timeout=FAST) as b:
        a.create(D, M, config=SMALL_CONFIG)
        b.push_transitions(*synthetic(10))
        with server.client("c", timeout=FAST) as c:
            expect_error("TOO_MANY_MODELS", c.create, D, M)
            expect_error("TOO_MANY_MODELS", c.push_transitions, *synthetic(10))
            assert a.delete() == 0
            assert c.create(D, M).created
        assert sorted(m.model for m in b.list_models()) == ["b", "c"]


def test_fifo_capacity_evicts_durably_and_counts(hotgpd_factory: object) -> None:
    server = hotgpd_factory()  # type: ignore[operator]
    config = {**SMALL_CONFIG, "max_transitions": 100}
    s, a, s2, r = synthetic(130, seed=6)
    with server.client("m") as client:
        client.create(D, M, config=config)
        first = client.push_transitions(s[:60], a[:60], s2[:60], r[:60])
        assert (first.num_transitions, first.num_evicted, first.num_received) == (60, 0, 60)
        second = client.push_transitions(s[60:], a[60:], s2[60:], r[60:])
        assert (second.num_transitions, second.num_evicted, second.num_received) == (100, 30, 130)
        st = client.status()
        assert (st.num_transitions, st.num_evicted, st.num_received) == (100, 30, 130)
        assert st.config["max_transitions"] == 100
        assert client.fit().num_transitions == 100
    server.stop()
    server2 = hotgpd_factory()  # type: ignore[operator]
    with server2.client("m") as client:
        st = client.status()
        assert (st.num_transitions, st.num_evicted, st.num_received) == (100, 30, 130)


def test_a_bound_refusal_leaves_other_clients_served(server: Hotgpd, good: Client) -> None:
    """Interleave refused and good requests from two clients."""
    s, a, _, _ = synthetic(100, seed=7)
    with server.client("good", timeout=FAST) as other:
        for _ in range(3):
            with pytest.raises(HotGpError):
                other.rollout(s, a, "sample", return_prediction=True)
            assert good.rollout(s[:5], a[:5], "mean").rewards.shape == (5,)
    still_serving(good)
