"""Every kind of bad input gets one typed error reply, and the server goes on serving.

Requests are built by hand (``Client.call`` / ``Client.query_raw``) so the server's own
checks are exercised, not the client's local validation. After each bad query a good one
(a status and a rollout of a fitted model) must still succeed.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from typing import Any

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
    raw_array,
    synthetic,
)

MAX_BATCH = 64
D, M = STATE_DIM, ACTION_DIM


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Hotgpd]:
    data_dir = tmp_path_factory.mktemp("errors")
    with Hotgpd(hotgpd_binary(), data_dir=data_dir, max_batch=MAX_BATCH) as server:
        with server.client("good") as client:
            client.create(D, M, config=SMALL_CONFIG)
            s, a, s2, r = synthetic(320)
            for i in range(0, 320, MAX_BATCH):
                client.push_transitions(s[i : i + 64], a[i : i + 64], s2[i : i + 64], r[i : i + 64])
            client.fit()
        yield server


@pytest.fixture(scope="module")
def good(server: Hotgpd) -> Iterator[Client]:
    with server.client("good") as client:
        yield client


@pytest.fixture
def still_serving(good: Client) -> Iterator[Callable[[], None]]:
    """Call after a bad query: a status and a rollout on the fitted model still succeed."""
    s, a, _, _ = synthetic(8, seed=3)
    reference = good.rollout(s, a, "mean")

    def check() -> None:
        status = good.status()
        assert status.num_transitions == 320 and status.version >= 1
        out = good.rollout(s, a, "mean")
        assert np.array_equal(out.next_states, reference.next_states)

    yield check


def transitions(n: int = 4, **override: Any) -> pb.TransitionsRequest:
    s, a, s2, r = synthetic(n, seed=7)
    arrays = {"states": s, "actions": a, "next_states": s2, "rewards": r}
    arrays.update(override)
    return pb.TransitionsRequest(**{k: raw_array(v) for k, v in arrays.items()})


def rollout(n: int = 4, rule: pb.Rule | None = None, **override: Any) -> pb.RolloutRequest:
    s, a, _, _ = synthetic(n, seed=8)
    arrays: dict[str, Any] = {"states": s, "actions": a}
    arrays.update(override)
    request = pb.RolloutRequest(**{k: raw_array(v) for k, v in arrays.items()})
    if rule is not None:
        request.rule.CopyFrom(rule)
    return request


def response_error(client: Client, operation: str, data: bytes) -> HotGpError:
    """Parse a response (as the operation's type) and return its error."""
    from hotgp.client import OPERATIONS

    with pytest.raises(HotGpError) as info:
        client.parse_response(operation, data, OPERATIONS[operation])
    return info.value


# ---- undecodable bytes ------------------------------------------------------------------------


@pytest.mark.parametrize("operation", ["create", "transitions", "fit", "rollout", "status"])
def test_undecodable_payload_is_a_decode_error(
    good: Client, still_serving: Callable[[], None], operation: str
) -> None:
    garbage = b"\xff\xff\xff\xff\x0f this is not protobuf \x00\x01"
    # Fitting needs no payload fields, but garbage is still garbage.
    data = good.query_raw(operation, garbage, timeout=30.0)
    err = response_error(good, operation, data)
    assert err.code == "DECODE", f"{operation}: {err}"
    still_serving()


def test_unknown_enum_number_is_a_decode_error(
    good: Client, still_serving: Callable[[], None]
) -> None:
    rule = pb.Rule(hot_gp=pb.HotGpRule(q_lo=0.5, q_hi=1.0))
    request = rollout(rule=rule)
    request.rule.hot_gp.reward_scale = 7  # type: ignore[assignment]
    expect_error("DECODE", good.call, "rollout", request)
    request = rollout()
    request.states.dtype = 9  # type: ignore[assignment]
    expect_error("DECODE", good.call, "rollout", request)
    still_serving()


# ---- dimensions -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "override",
    [
        {"states": np.zeros((4, D + 1))},
        {"next_states": np.zeros((4, D - 1))},
        {"actions": np.zeros((4, M + 2))},
        {"rewards": np.zeros(3)},
        {"actions": np.zeros((5, M))},
        {"states": np.zeros(4 * D)},
    ],
    ids=["states", "next_states", "actions", "rewards", "rows", "1-d states"],
)
def test_wrong_dims_in_transitions(
    good: Client, still_serving: Callable[[], None], override: dict[str, Any]
) -> None:
    expect_error("DIMENSION", good.call, "transitions", transitions(**override))
    still_serving()


def test_wrong_dims_in_rollout(good: Client, still_serving: Callable[[], None]) -> None:
    expect_error("DIMENSION", good.call, "rollout", rollout(states=np.zeros((4, D + 1))))
    expect_error("DIMENSION", good.call, "rollout", rollout(actions=np.zeros((3, M))))
    hucrl = pb.Rule(hucrl=pb.HucrlRule(beta=1.0))
    expect_error("DIMENSION", good.call, "rollout", rollout(rule=hucrl, eta=np.zeros((4, D - 1))))
    still_serving()


def test_byte_length_or_dtype_disagreeing_with_the_shape(
    good: Client, still_serving: Callable[[], None]
) -> None:
    request = rollout()
    request.states.data = request.states.data[:-8]
    expect_error("DIMENSION", good.call, "rollout", request)
    request = rollout()
    request.states.dtype = pb.FLOAT32
    expect_error("DIMENSION", good.call, "rollout", request)
    request = transitions()
    request.rewards.shape[:] = [2, 2]
    expect_error("DIMENSION", good.call, "transitions", request)
    still_serving()


def test_missing_array_is_an_error(good: Client, still_serving: Callable[[], None]) -> None:
    request = transitions()
    request.ClearField("next_states")
    err = _code(good, "transitions", request)
    assert err in ("DIMENSION", "INVALID_ARGUMENT", "EMPTY_BATCH"), err
    still_serving()


def _code(client: Client, operation: str, request: Any) -> str:
    with pytest.raises(HotGpError) as info:
        client.call(operation, request)
    return info.value.code


def test_create_disagreeing_with_an_existing_model(
    good: Client, still_serving: Callable[[], None]
) -> None:
    expect_error("ALREADY_EXISTS", good.create, D + 1, M, config=SMALL_CONFIG)
    expect_error("ALREADY_EXISTS", good.create, D, M, config={**SMALL_CONFIG, "seed": 5})
    still_serving()


# ---- values -----------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("field", ["states", "actions", "next_states", "rewards"])
def test_non_finite_transitions(
    good: Client, still_serving: Callable[[], None], field: str, bad: float
) -> None:
    request = transitions()
    values = np.frombuffer(getattr(request, field).data, "<f8").copy()
    values[1] = bad
    getattr(request, field).data = values.tobytes()
    expect_error("NON_FINITE", good.call, "transitions", request)
    still_serving()


def test_non_finite_rollout_inputs(good: Client, still_serving: Callable[[], None]) -> None:
    s, a, _, _ = synthetic(4, seed=8)
    s[2, 1] = np.nan
    expect_error("NON_FINITE", good.call, "rollout", rollout(states=s))
    a = a.copy()
    a[0, 0] = np.inf
    expect_error("NON_FINITE", good.call, "rollout", rollout(actions=a))
    hucrl = pb.Rule(hucrl=pb.HucrlRule(beta=1.0))
    eta = np.zeros((4, D))
    eta[3, 0] = np.nan
    code = _code(good, "rollout", rollout(rule=hucrl, eta=eta))
    assert code in ("NON_FINITE", "INVALID_ARGUMENT"), code
    still_serving()


def test_empty_batches(good: Client, still_serving: Callable[[], None]) -> None:
    empty = {
        "states": np.zeros((0, D)),
        "actions": np.zeros((0, M)),
        "next_states": np.zeros((0, D)),
        "rewards": np.zeros(0),
    }
    expect_error("EMPTY_BATCH", good.call, "transitions", transitions(**empty))
    expect_error(
        "EMPTY_BATCH",
        good.call,
        "rollout",
        rollout(states=np.zeros((0, D)), actions=np.zeros((0, M))),
    )
    still_serving()


def test_batches_over_max_batch(good: Client, still_serving: Callable[[], None]) -> None:
    n = MAX_BATCH + 1
    s, a, s2, r = synthetic(n, seed=9)
    err = expect_error("BATCH_TOO_LARGE", good.push_transitions, s, a, s2, r)
    assert str(MAX_BATCH) in err.message
    expect_error("BATCH_TOO_LARGE", good.rollout, s, a, "mean")
    ok = good.rollout(s[:MAX_BATCH], a[:MAX_BATCH], "mean")
    assert ok.next_states.shape == (MAX_BATCH, D)
    still_serving()


# ---- models -----------------------------------------------------------------------------------


def test_unknown_model(server: Hotgpd, still_serving: Callable[[], None]) -> None:
    with server.client("nobody") as client:
        s, a, _, _ = synthetic(4)
        expect_error("UNKNOWN_MODEL", client.status)
        expect_error("UNKNOWN_MODEL", client.rollout, s, a, "mean")
        expect_error("UNKNOWN_MODEL", client.fit, timeout=30.0)
        expect_error("UNKNOWN_MODEL", client.status)  # the fit did not create it
    still_serving()


def test_rollout_before_any_fit_and_fit_without_enough_data(
    server: Hotgpd, still_serving: Callable[[], None]
) -> None:
    with server.client("unfitted") as client:
        s, a, s2, r = synthetic(1, seed=4)
        ack = client.push_transitions(s, a, s2, r)
        assert ack.created and ack.num_transitions == 1 and ack.version == 0
        err = expect_error("NOT_FITTED", client.rollout, s, a, "mean")
        assert err.version == 0
        expect_error("NOT_ENOUGH_DATA", client.fit, timeout=30.0)
        assert client.status().version == 0
        expect_error("NOT_FITTED", client.rollout, s, a, "hot_gp")
    still_serving()


RULE_ERRORS: dict[str, pb.Rule] = {
    "q_lo above 1": pb.Rule(hot_gp=pb.HotGpRule(q_lo=1.5, q_hi=1.0)),
    "q_hi below q_lo": pb.Rule(hot_gp=pb.HotGpRule(q_lo=0.6, q_hi=0.4)),
    "q_lo negative": pb.Rule(
        optimistic_independent=pb.OptimisticIndependentRule(q_lo=-0.1, q_hi=1)
    ),
    "q_lo NaN": pb.Rule(hot_gp=pb.HotGpRule(q_lo=float("nan"), q_hi=1.0)),
    "beta negative": pb.Rule(hucrl_search=pb.HucrlSearchRule(beta=-1.0, num_samples=3, clip=0.1)),
    "clip negative": pb.Rule(hucrl_search=pb.HucrlSearchRule(beta=1.0, num_samples=3, clip=-1)),
    "beta infinite": pb.Rule(hucrl=pb.HucrlRule(beta=float("inf"))),
}


@pytest.mark.parametrize("case", RULE_ERRORS)
def test_bad_rule_parameter(good: Client, still_serving: Callable[[], None], case: str) -> None:
    request = rollout(rule=RULE_ERRORS[case])
    if request.rule.WhichOneof("rule") == "hucrl":
        request.eta.CopyFrom(raw_array(np.zeros((4, D))))
    expect_error("INVALID_ARGUMENT", good.call, "rollout", request)
    still_serving()


def test_hucrl_eta_missing_or_out_of_range(good: Client, still_serving: Callable[[], None]) -> None:
    hucrl = pb.Rule(hucrl=pb.HucrlRule(beta=1.0))
    code = _code(good, "rollout", rollout(rule=hucrl))  # a required array is missing
    assert code in ("INVALID_ARGUMENT", "DIMENSION"), code
    eta = np.zeros((4, D))
    eta[1, 2] = 1.5
    expect_error("INVALID_ARGUMENT", good.call, "rollout", rollout(rule=hucrl, eta=eta))
    still_serving()


@pytest.mark.parametrize(
    "config",
    [
        {"no_such_key": 1},
        {"gp": {"no_such_key": 1}},
        {"mlp": {"no_such_key": 1}},
        {"mlp": {"hidden": "wide"}},
        {"kind": "forest"},
    ],
    ids=["top-level key", "gp key", "mlp key", "mlp type", "enum value"],
)
def test_bad_config(
    server: Hotgpd, still_serving: Callable[[], None], config: dict[str, Any]
) -> None:
    name = "badconfig-" + "-".join(sorted(config))
    for value in config.values():
        if isinstance(value, dict):
            name += "-" + "-".join(sorted(value))
    with server.client(name) as client:
        expect_error("INVALID_ARGUMENT", client.create, D, M, config=config)
        expect_error("UNKNOWN_MODEL", client.status)
    request = pb.CreateRequest(state_dim=D, action_dim=M, config_json="{not json")
    with server.client("badjson") as client:
        code = _code(client, "create", request)
        assert code in ("INVALID_ARGUMENT", "DECODE"), code
    still_serving()


def test_bad_create_dims(server: Hotgpd, still_serving: Callable[[], None]) -> None:
    with server.client("zerodims") as client:
        code = _code(client, "create", pb.CreateRequest(state_dim=0, action_dim=M))
        assert code in ("INVALID_ARGUMENT", "DIMENSION"), code
    still_serving()


# ---- keys -------------------------------------------------------------------------------------


def raw_get(server: Hotgpd, key: str, payload: bytes) -> bytes:
    """One Zenoh get on any key expression; the first reply's payload."""
    import zenoh
    from hotgp.client import client_config

    with zenoh.open(client_config(server.endpoint)) as session:
        reply = session.get(key, payload=payload, timeout=10.0).recv()
        assert reply.ok is not None, reply.err
        return reply.ok.payload.to_bytes()


@pytest.mark.parametrize("model", ["a+b", "caf\u00e9", "sp ace"])
def test_bad_model_name_is_a_bad_key(
    server: Hotgpd, still_serving: Callable[[], None], model: str
) -> None:
    for operation in ("status", "transitions", "rollout", "fit", "create"):
        data = raw_get(server, f"hotgp/{model}/{operation}", b"")
        response = pb.StatusResponse.FromString(data)  # every response decodes as one
        assert response.WhichOneof("result") == "error", (model, operation)
        code = pb.ErrorCode.Name(response.error.code)
        assert code == "BAD_KEY", (model, operation, code, response.error.message)
    still_serving()


def test_unknown_operation_is_a_bad_key(server: Hotgpd, still_serving: Callable[[], None]) -> None:
    with server.client("good") as client:
        data = client.query_raw("explode", pb.StatusRequest().SerializeToString())
    response = pb.StatusResponse.FromString(data)
    assert response.WhichOneof("result") == "error"
    assert pb.ErrorCode.Name(response.error.code) == "BAD_KEY", response.error.message
    still_serving()


def test_config_round_trips_through_status(good: Client) -> None:
    config = good.status().config
    assert json.loads(json.dumps(config)) == config
    for key, value in SMALL_CONFIG["gp"].items():
        assert config["gp"][key] == value
