"""``Client``: one named model on a hotgpd server, reached over Zenoh; numpy in and out.

Every call is one Zenoh query on ``<key_prefix>/<model>/<operation>`` carrying a protobuf
request from ``proto/hotgp.proto`` and answered by exactly one protobuf response. Inputs
are checked locally where that is cheap (shapes, dtypes, finiteness, rule parameters), so
most mistakes raise ``ValueError`` before anything is sent; the server checks everything
again and answers bad input with a typed error, raised here as :class:`HotGpError`.
"""

from __future__ import annotations

import json
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol, Self, TypeVar

import numpy as np
import zenoh
from google.protobuf.message import DecodeError, Message
from numpy.typing import ArrayLike, NDArray

from hotgp._arrays import as_f64, decode, encode
from hotgp._proto import hotgp_pb2 as pb
from hotgp.errors import HotGpError, NoServerError, ServerReplyError
from hotgp.rules import RULES, Rule, make_rule

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where hotgpd listens unless told otherwise."""

MODEL_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")
"""A model name is one key-expression chunk (the server enforces the same pattern)."""


class _Response(Protocol):
    """What every response message has: a ``version`` and a ``result`` oneof of ``ok``
    (the operation's own message) and ``error``."""

    version: int
    error: pb.Error

    @property
    def ok(self) -> Message: ...

    def ParseFromString(self, serialized: bytes) -> int: ...

    def WhichOneof(self, oneof_group: str) -> str | None: ...


OPERATIONS: dict[str, type[_Response]] = {
    "create": pb.CreateResponse,
    "transitions": pb.TransitionsResponse,
    "fit": pb.FitResponse,
    "rollout": pb.RolloutResponse,
    "status": pb.StatusResponse,
    "delete": pb.DeleteResponse,
}
"""Each operation (the last key chunk) with the response message it is answered by."""

ZENOH_MAX_MESSAGE_SIZE = 1 << 30
"""Zenoh's default ``transport/link/rx/max_message_size`` (1 GiB): the receiver drops a
larger message without an error, so the client refuses to send one."""

FloatArray = NDArray[np.float64]
R = TypeVar("R", bound=_Response)


# ---- results ------------------------------------------------------------------------------


@dataclass(frozen=True)
class PushResult:
    """The ack of one transitions batch: every row of it is committed on the server."""

    accepted: int
    """Rows in this batch."""
    num_transitions: int
    """Transitions stored for the model after this batch."""
    created: bool
    """This batch created the model (default config, dims from the shapes)."""
    version: int
    """The model version at the time of the ack."""
    num_evicted: int = 0
    """Oldest transitions dropped so far by the model's FIFO capacity (``max_transitions``)."""
    num_received: int = 0
    """Transitions ever acknowledged for the model (``num_transitions + num_evicted``)."""


@dataclass(frozen=True)
class ModelInfo:
    """One stored model, as :func:`list_models` reports it (without loading it)."""

    model: str
    state_dim: int
    action_dim: int
    num_transitions: int
    version: int
    """0 before the first fit."""
    created: float
    """Seconds since the Unix epoch."""
    last_used: float
    """The last request that named the model, in seconds since the Unix epoch."""
    bytes: int
    """Bytes of its stored transitions and snapshot."""
    loaded: bool
    """In the server's memory now (False: unloaded while idle, loaded on its next request)."""
    num_evicted: int
    num_received: int
    recovery: str = ""
    """What its last load since the server started could not restore ("" when everything
    was, or when it has not been loaded since); :attr:`Status.recovery` says the same."""

    @classmethod
    def from_proto(cls, msg: pb.ModelInfo) -> ModelInfo:
        """Convert the ``hotgp.v1.ModelInfo`` message."""
        return cls(
            model=msg.model,
            state_dim=msg.state_dim,
            action_dim=msg.action_dim,
            num_transitions=msg.num_transitions,
            version=msg.version,
            created=msg.created_unix,
            last_used=msg.last_used_unix,
            bytes=msg.bytes,
            loaded=msg.loaded,
            num_evicted=msg.num_evicted,
            num_received=msg.num_received,
            recovery=msg.recovery,
        )


@dataclass(frozen=True)
class FitReport:
    """Losses per stage, a hyperparameter summary and timings of one fit."""

    version: int
    num_transitions: int
    num_train: int
    num_val: int
    seconds_mean: float
    seconds_gp: float
    seconds: float
    mean_train_loss: FloatArray
    """NN stage: training NLL per epoch (normalized units)."""
    mean_val_mse: FloatArray
    """NN stage: validation MSE per epoch."""
    mean_best_epoch: int
    gp_elbo: FloatArray
    """GP stage: ELBO per data point, per epoch."""
    gp_converged: bool
    noise_std: FloatArray
    kernel_scale: FloatArray
    mean_lengthscale: FloatArray
    jitter: float
    seconds_queued: float
    """Seconds from the request until the fit started (waiting for a running fit)."""
    raw: dict[str, Any] = field(repr=False)
    """The full report (``report_json``) as a dict; empty when the server sent none."""

    @classmethod
    def from_proto(cls, msg: pb.FitReport) -> FitReport:
        """Convert the ``hotgp.v1.FitReport`` message."""
        try:
            raw = json.loads(msg.report_json) if msg.report_json else {}
        except json.JSONDecodeError as exc:
            raise ServerReplyError(f"report_json is not JSON: {exc}") from exc
        return cls(
            version=msg.version,
            num_transitions=msg.num_transitions,
            num_train=msg.num_train,
            num_val=msg.num_val,
            seconds_mean=msg.seconds_mean,
            seconds_gp=msg.seconds_gp,
            seconds=msg.seconds,
            mean_train_loss=np.array(msg.mean_train_loss, dtype=np.float64),
            mean_val_mse=np.array(msg.mean_val_mse, dtype=np.float64),
            mean_best_epoch=msg.mean_best_epoch,
            gp_elbo=np.array(msg.gp_elbo, dtype=np.float64),
            gp_converged=msg.gp_converged,
            noise_std=np.array(msg.noise_std, dtype=np.float64),
            kernel_scale=np.array(msg.kernel_scale, dtype=np.float64),
            mean_lengthscale=np.array(msg.mean_lengthscale, dtype=np.float64),
            jitter=msg.jitter,
            seconds_queued=msg.seconds_queued,
            raw=raw,
        )


@dataclass(frozen=True)
class Rollout:
    """One imagined step per input row, and the model version that produced it."""

    next_states: FloatArray
    """n x d."""
    rewards: FloatArray
    """n."""
    version: int
    mean: FloatArray | None = None
    """n x T predictive mean of y = [s' - s, r] (raw units), if asked for."""
    cov: FloatArray | None = None
    """n x T x T predictive covariance of y, if asked for."""


@dataclass(frozen=True)
class Status:
    """What the server knows about one model."""

    model: str
    state_dim: int
    action_dim: int
    num_transitions: int
    version: int
    """0 before the first fit."""
    fitting: bool
    """A fit is running now."""
    last_fit: FitReport | None
    config: dict[str, Any]
    """The resolved model configuration (every default filled in)."""
    default_rule: Rule | None
    created: bool | None = None
    """Set by :meth:`Client.create` only: False when an identical model already existed."""
    num_evicted: int = 0
    """Oldest transitions dropped so far by the FIFO capacity (config ``max_transitions``)."""
    num_received: int = 0
    """Transitions ever acknowledged (``num_transitions + num_evicted``): what the server
    already has of a training loop's data."""
    server_build: str = ""
    """The daemon's version and commit (``"0.1.0 <sha>"``; empty from a daemon older than
    the field)."""
    recovery: str = ""
    """What the server could not restore of this model from its data dir at load (a
    damaged or undecodable snapshot, unreadable or corrupt batches); empty when everything
    was restored (``docs/service.md``, "Recovery")."""
    acknowledged_version: int = 0
    """The highest version acknowledged for the model: ``version``, or more while a lost
    snapshot's version is not yet superseded by a fit (then ``version`` is 0)."""

    @classmethod
    def from_proto(cls, msg: pb.ModelStatus, created: bool | None = None) -> Status:
        """Convert the ``hotgp.v1.ModelStatus`` message."""
        try:
            config = json.loads(msg.config_json) if msg.config_json else {}
        except json.JSONDecodeError as exc:
            raise ServerReplyError(f"config_json is not JSON: {exc}") from exc
        return cls(
            model=msg.model,
            state_dim=msg.state_dim,
            action_dim=msg.action_dim,
            num_transitions=msg.num_transitions,
            version=msg.version,
            fitting=msg.fitting,
            last_fit=FitReport.from_proto(msg.last_fit) if msg.HasField("last_fit") else None,
            config=config,
            default_rule=Rule.from_proto(msg.default_rule),
            created=created,
            num_evicted=msg.num_evicted,
            num_received=msg.num_received,
            server_build=msg.server_build,
            recovery=msg.recovery,
            acknowledged_version=msg.acknowledged_version,
        )


# ---- the client ---------------------------------------------------------------------------


def client_config(endpoint: str, zenoh_config: str | Path | None = None) -> zenoh.Config:
    """The Zenoh session config of a worker.

    Without a file: client mode connected to ``endpoint`` only, multicast and gossip
    scouting off, listening on nothing. A ``zenoh_config`` file replaces all of that
    (router setups, TLS, authentication come from Zenoh's own config format).
    """
    if zenoh_config is not None:
        return zenoh.Config.from_file(str(zenoh_config))
    conf = zenoh.Config()
    # insert_json5 takes JSON5 literals: strings need their quotes.
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return conf


class Client:
    """A worker's handle on model ``model`` of a hotgpd server.

    Args:
        model: the model name, one key chunk (``[A-Za-z0-9_.-]+``).
        endpoint: the server's Zenoh locator (default ``tcp/127.0.0.1:7447``).
        zenoh_config: a Zenoh config file used instead of the built-in client config.
        timeout: seconds to wait for the reply of every call but ``fit``.
        fit_timeout: seconds to wait for a fit's reply (it comes when the fit is done).
        key_prefix: the first key chunk(s) the server serves under.

    Raises :class:`NoServerError` when the session cannot connect. Thread-safe: one client
    may serve several threads (each call is an independent query).
    """

    def __init__(
        self,
        model: str,
        *,
        endpoint: str = DEFAULT_ENDPOINT,
        zenoh_config: str | Path | None = None,
        timeout: float = 10.0,
        fit_timeout: float = 3600.0,
        key_prefix: str = "hotgp",
    ) -> None:
        if not MODEL_NAME.match(model):
            raise ValueError(f"model name {model!r} is not one key chunk [A-Za-z0-9_.-]+")
        if timeout <= 0 or fit_timeout <= 0:
            raise ValueError("timeouts must be positive")
        self.model = model
        self.endpoint = endpoint
        self.timeout = float(timeout)
        self.fit_timeout = float(fit_timeout)
        self.key_prefix = key_prefix.strip("/")
        self._where = str(zenoh_config) if zenoh_config is not None else endpoint
        self._dims: tuple[int, int] | None = None
        self._lock = threading.Lock()
        try:
            self._session = zenoh.open(client_config(endpoint, zenoh_config))
        except zenoh.ZError as exc:
            raise NoServerError(f"cannot connect to {self._where}: {exc}") from exc

    # -- plumbing ---------------------------------------------------------------------------

    def key(self, operation: str) -> str:
        """The key expression of ``operation`` for this model."""
        return f"{self.key_prefix}/{self.model}/{operation}"

    def query_raw(self, operation: str, payload: bytes, timeout: float | None = None) -> bytes:
        """Send ``payload`` as is to ``operation``; return the first reply's bytes.

        For tests and tools that must send what the typed methods refuse to build.
        Raises NoServerError (no reply) or ServerReplyError (a Zenoh error reply, or a second
        reply: two daemons answering one key, which Zenoh's default consolidation would hide).
        """
        return self.query_key(self.key(operation), payload, timeout)

    def query_key(self, key: str, payload: bytes, timeout: float | None = None) -> bytes:
        """Send ``payload`` to the key expression ``key``; return the first reply's bytes.

        ValueError for a payload over Zenoh's message size limit (the transport would drop
        it without a reply); otherwise as :meth:`query_raw`.
        """
        if len(payload) > ZENOH_MAX_MESSAGE_SIZE:
            raise ValueError(
                f"the request has {len(payload)} bytes, over Zenoh's message size limit "
                f"({ZENOH_MAX_MESSAGE_SIZE}); send fewer rows per request"
            )
        wait = self.timeout if timeout is None else float(timeout)
        started = time.monotonic()
        try:
            replies = self._session.get(
                key, payload=payload, timeout=wait, consolidation=zenoh.ConsolidationMode.NONE
            )
            reply = replies.recv()
        except zenoh.ZError as exc:
            elapsed = time.monotonic() - started
            why = (
                f"nothing answered within the {wait:g} s timeout"
                if elapsed >= 0.95 * wait
                else f"no hotgpd owns this key, or access control keeps it from this user: "
                f"no queryable matched it (the query ended after {elapsed:.3f} s); check which "
                f"daemon serves model {self.model!r} (--own) and the router's rules"
            )
            raise NoServerError(f"no reply to {key} via {self._where}: {why} [{exc}]") from exc
        if reply.err is not None:
            raw = reply.err.payload.to_bytes()
            elapsed = time.monotonic() - started
            if raw == b"Timeout" and elapsed >= 0.9 * wait:
                # Zenoh ends a query that outlives its timeout with this local error reply.
                raise NoServerError(
                    f"no reply to {key} via {self._where}: nothing answered within the "
                    f"{wait:g} s timeout"
                )
            text = raw.decode("utf-8", errors="replace")
            raise ServerReplyError(f"{key} answered with a Zenoh error reply: {text!r}")
        ok = reply.ok
        if ok is None:
            raise ServerReplyError(f"{key} answered with neither a sample nor an error")
        # The query ends right after its one reply (the channel closes); anything else that
        # arrives, but Zenoh's own time-out, is a second answer to one key.
        try:
            extra = replies.recv()
        except zenoh.ZError:
            extra = None
        if extra is not None and not (
            extra.err is not None and extra.err.payload.to_bytes() == b"Timeout"
        ):
            raise ServerReplyError(
                f"{key} got more than one reply: two hotgpd daemons own it (overlapping --own), "
                f"or something else answers under the prefix"
            )
        return ok.payload.to_bytes()

    def query_all(self, key: str, payload: bytes, timeout: float | None = None) -> list[bytes]:
        """Send ``payload`` to ``key``; return every reply's bytes, one per daemon answering.

        For the keys several daemons answer on purpose (``<prefix>/list``: each daemon lists
        the models it owns). Raises NoServerError when nothing answered, or when the query
        timed out before every matching daemon replied (a partial answer would look
        complete); ServerReplyError for a Zenoh error reply.
        """
        if len(payload) > ZENOH_MAX_MESSAGE_SIZE:
            raise ValueError(
                f"the request has {len(payload)} bytes, over Zenoh's message size limit "
                f"({ZENOH_MAX_MESSAGE_SIZE})"
            )
        wait = self.timeout if timeout is None else float(timeout)
        out: list[bytes] = []
        try:
            replies = self._session.get(
                key, payload=payload, timeout=wait, consolidation=zenoh.ConsolidationMode.NONE
            )
        except zenoh.ZError as exc:
            raise NoServerError(f"no reply to {key} via {self._where}: [{exc}]") from exc
        while True:
            try:
                reply = replies.recv()
            except zenoh.ZError:
                break  # the query is final: every matching queryable has answered
            if reply.err is not None:
                raw = reply.err.payload.to_bytes()
                if raw == b"Timeout":
                    raise NoServerError(
                        f"{key} via {self._where}: not every daemon answered within the "
                        f"{wait:g} s timeout ({len(out)} did)"
                    )
                text = raw.decode("utf-8", errors="replace")
                raise ServerReplyError(f"{key} answered with a Zenoh error reply: {text!r}")
            if reply.ok is None:
                raise ServerReplyError(f"{key} answered with neither a sample nor an error")
            out.append(reply.ok.payload.to_bytes())
        if not out:
            raise NoServerError(
                f"no reply to {key} via {self._where}: no hotgpd serves the prefix "
                f"{self.key_prefix!r}, or access control keeps it from this user"
            )
        return out

    def call(
        self, operation: str, request: Message, timeout: float | None = None
    ) -> tuple[Any, int]:
        """Send ``request`` to ``operation``; return the response's ``ok`` part and version.

        Raises :class:`HotGpError` with the server's code for an error response.
        """
        response_type = OPERATIONS[operation]
        data = self.query_raw(operation, request.SerializeToString(), timeout)
        return self.parse_response(operation, data, response_type)

    def parse_response(
        self, operation: str, data: bytes, response_type: type[R]
    ) -> tuple[Any, int]:
        """Decode a response: its ``ok`` part and version, or raise its error as HotGpError."""
        response = response_type()
        try:
            response.ParseFromString(data)
        except DecodeError as exc:
            raise ServerReplyError(
                f"{self.key(operation)}: reply is not a {response_type.__name__} ({exc})"
            ) from exc
        which = response.WhichOneof("result")
        if which == "error":
            err = response.error
            try:
                code = pb.ErrorCode.Name(err.code)
            except ValueError:
                code = f"UNKNOWN_CODE_{err.code}"
            raise HotGpError(code, err.message, response.version)
        if which != "ok":
            raise ServerReplyError(f"{self.key(operation)}: reply has neither ok nor error")
        return response.ok, response.version

    def _check_batch(
        self, arrays: dict[str, ArrayLike], columns: dict[str, int | None]
    ) -> dict[str, FloatArray]:
        """Float64 n x k arrays with one shared n >= 1, all finite; ValueError otherwise.

        ``columns`` maps each name to its expected width (None: any width, fixed on first
        use by the model's dims) — a width of 0 means a 1-D array of n values.
        """
        out: dict[str, FloatArray] = {}
        n: int | None = None
        for name, x in arrays.items():
            arr = as_f64(x, name)
            width = columns[name]
            if width == 0:
                if arr.ndim == 2 and arr.shape[1] == 1:
                    arr = arr[:, 0]
                if arr.ndim != 1:
                    raise ValueError(f"{name}: expected shape (n,), got {arr.shape}")
            else:
                if arr.ndim != 2:
                    raise ValueError(f"{name}: expected a 2-D array (n x k), got {arr.shape}")
                if width is not None and arr.shape[1] != width:
                    raise ValueError(f"{name}: expected {width} columns, got {arr.shape[1]}")
            if n is None:
                n = arr.shape[0]
            elif arr.shape[0] != n:
                raise ValueError(f"{name}: {arr.shape[0]} rows, but the other arrays have {n}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name}: contains NaN or infinity")
            out[name] = arr
        if n == 0:
            raise ValueError("empty batch (0 rows)")
        return out

    def _dims_known(self) -> tuple[int | None, int | None]:
        return self._dims if self._dims is not None else (None, None)

    # -- operations -------------------------------------------------------------------------

    def create(
        self,
        state_dim: int,
        action_dim: int,
        config: dict[str, Any] | None = None,
        default_rule: str | None = None,
        **rule_params: Any,
    ) -> Status:
        """Create the model (idempotent for identical dims and config).

        ``config`` is the model configuration (``hotgp_model::ModelConfig`` as a dict,
        unknown keys rejected by the server); ``default_rule`` and ``rule_params`` set the
        rule used by rollouts that name none (server default: hot_gp, q_lo 0.5, q_hi 1).
        """
        if state_dim < 1 or action_dim < 0:
            raise ValueError(
                f"state_dim >= 1 and action_dim >= 0 needed, got {state_dim}, {action_dim}"
            )
        request = pb.CreateRequest(
            state_dim=int(state_dim),
            action_dim=int(action_dim),
            config_json=json.dumps(config) if config else "",
        )
        if default_rule is not None:
            request.default_rule.CopyFrom(make_rule(default_rule, **rule_params).to_proto())
        elif rule_params:
            raise ValueError("rule parameters given without default_rule")
        ok, _ = self.call("create", request)
        assert isinstance(ok, pb.CreateResult)
        self._dims = (ok.status.state_dim, ok.status.action_dim)
        return Status.from_proto(ok.status, created=ok.created)

    def push_transitions(
        self,
        states: ArrayLike,
        actions: ArrayLike,
        next_states: ArrayLike,
        rewards: ArrayLike,
    ) -> PushResult:
        """Store a batch of real transitions; returns once the server committed them.

        Shapes: states and next_states n x d, actions n x m, rewards n (or n x 1). The
        first batch for an unknown model creates it with the default config.
        """
        d, m = self._dims_known()
        arrays = self._check_batch(
            {"states": states, "actions": actions, "next_states": next_states, "rewards": rewards},
            {"states": d, "actions": m, "next_states": d, "rewards": 0},
        )
        if arrays["states"].shape[1] != arrays["next_states"].shape[1]:
            raise ValueError(
                f"states have {arrays['states'].shape[1]} columns, next_states "
                f"{arrays['next_states'].shape[1]}"
            )
        request = pb.TransitionsRequest(**{k: encode(v) for k, v in arrays.items()})
        ok, version = self.call("transitions", request)
        assert isinstance(ok, pb.TransitionsResult)
        self._dims = (arrays["states"].shape[1], arrays["actions"].shape[1])
        return PushResult(
            ok.accepted,
            ok.num_transitions,
            ok.created,
            version,
            num_evicted=ok.num_evicted,
            num_received=ok.num_received,
        )

    def fit(self, from_scratch: bool = False, timeout: float | None = None) -> FitReport:
        """Refit on every stored transition; returns the report once the new model serves.

        A request while a fit runs is answered by the next fit. ``from_scratch``
        reinitializes every weight instead of warm-starting. ``timeout`` defaults to
        ``fit_timeout``.
        """
        wait = self.fit_timeout if timeout is None else timeout
        ok, _ = self.call("fit", pb.FitRequest(from_scratch=bool(from_scratch)), wait)
        assert isinstance(ok, pb.FitReport)
        return FitReport.from_proto(ok)

    def rollout(
        self,
        states: ArrayLike,
        actions: ArrayLike,
        rule: str | None = None,
        *,
        q_lo: float | None = None,
        q_hi: float | None = None,
        sample_state: bool | None = None,
        reward_scale: str | None = None,
        beta: float | None = None,
        num_samples: int | None = None,
        clip: float | None = None,
        eta: ArrayLike | None = None,
        seed: int = 0,
        return_prediction: bool = False,
    ) -> Rollout:
        """One imagined step from each (state, action) row under ``rule``.

        ``rule`` is one of ``hotgp.rules.RULES`` (None: the model's default rule, and
        then no rule parameters may be given); unset parameters take the defaults listed
        there. ``eta`` (n x d, entries in [-1, 1]) is the hallucination input of
        ``hucrl``. Same seed and model version, same result. ``return_prediction`` also
        returns the predictive mean (n x T) and covariance (n x T x T), T = d + 1.
        """
        params = {
            "q_lo": q_lo,
            "q_hi": q_hi,
            "sample_state": sample_state,
            "reward_scale": reward_scale,
            "beta": beta,
            "num_samples": num_samples,
            "clip": clip,
        }
        given = sorted(k for k, v in params.items() if v is not None)
        chosen: Rule | None = None
        if rule is None:
            if given:
                raise ValueError(f"rule parameters {', '.join(given)} need a rule name")
        else:
            chosen = make_rule(rule, **params)
        if eta is not None and rule is not None and rule != "hucrl":
            raise ValueError(f"eta belongs to rule 'hucrl', not {rule!r}")
        if rule == "hucrl" and eta is None:
            raise ValueError("rule 'hucrl' needs eta (n x d, entries in [-1, 1])")
        if not (0 <= int(seed) < 2**64):
            raise ValueError(f"seed must be in [0, 2^64), got {seed}")
        d, m = self._dims_known()
        batch: dict[str, ArrayLike] = {"states": states, "actions": actions}
        widths: dict[str, int | None] = {"states": d, "actions": m}
        if eta is not None:
            batch["eta"] = eta
            widths["eta"] = d
        arrays = self._check_batch(batch, widths)
        if "eta" in arrays:
            if arrays["eta"].shape != arrays["states"].shape:
                raise ValueError(
                    f"eta: shape {arrays['eta'].shape} must equal the states' "
                    f"{arrays['states'].shape}"
                )
            if np.any(np.abs(arrays["eta"]) > 1.0):
                raise ValueError("eta: entries must lie in [-1, 1]")
        request = pb.RolloutRequest(
            states=encode(arrays["states"]),
            actions=encode(arrays["actions"]),
            seed=int(seed),
            return_prediction=bool(return_prediction),
        )
        if chosen is not None:
            request.rule.CopyFrom(chosen.to_proto())
        if "eta" in arrays:
            request.eta.CopyFrom(encode(arrays["eta"]))
        ok, version = self.call("rollout", request)
        assert isinstance(ok, pb.RolloutResult)
        n, state_dim = arrays["states"].shape
        try:
            result = Rollout(
                next_states=decode(ok.next_states, "next_states"),
                rewards=decode(ok.rewards, "rewards"),
                version=version,
                mean=decode(ok.mean, "mean") if ok.HasField("mean") else None,
                cov=decode(ok.cov, "cov") if ok.HasField("cov") else None,
            )
        except ValueError as exc:
            raise ServerReplyError(f"{self.key('rollout')}: {exc}") from exc
        t = state_dim + 1
        expected = {"next_states": (n, state_dim), "rewards": (n,)}
        if return_prediction:
            expected.update(mean=(n, t), cov=(n, t, t))
        for name, shape in expected.items():
            got = getattr(result, name)
            if got is None or got.shape != shape:
                raise ServerReplyError(
                    f"{self.key('rollout')}: {name} has shape "
                    f"{None if got is None else got.shape}, expected {shape}"
                )
        return result

    def status(self) -> Status:
        """Dims, counts, version, last fit report and config of the model."""
        ok, _ = self.call("status", pb.StatusRequest())
        assert isinstance(ok, pb.ModelStatus)
        self._dims = (ok.state_dim, ok.action_dim)
        return Status.from_proto(ok)

    def delete(self) -> int:
        """Delete the model on the server: its transitions, snapshot and definition, durably.

        Returns the number of transitions removed. Raises HotGpError ``UNKNOWN_MODEL``
        when there is no such model. A later push to the same name creates a new model.
        """
        ok, _ = self.call("delete", pb.DeleteRequest())
        assert isinstance(ok, pb.DeleteResult)
        self._dims = None
        return int(ok.num_transitions)

    def list_models(self) -> list[ModelInfo]:
        """Every model stored under this prefix (see :func:`list_models`), sorted by name.

        Each daemon serving the prefix answers with the models it owns (``--own``); the
        replies are merged. A name listed by two daemons is a ServerReplyError (their
        ``--own`` patterns overlap).
        """
        key = f"{self.key_prefix}/list"
        models: dict[str, ModelInfo] = {}
        for data in self.query_all(key, pb.ListRequest().SerializeToString()):
            ok, _ = self.parse_response("list", data, pb.ListResponse)
            assert isinstance(ok, pb.ModelList)
            for m in ok.models:
                if m.model in models:
                    raise ServerReplyError(
                        f"{key}: model {m.model!r} is listed by two daemons (overlapping --own)"
                    )
                models[m.model] = ModelInfo.from_proto(m)
        return [models[name] for name in sorted(models)]

    # -- lifetime ---------------------------------------------------------------------------

    def close(self) -> None:
        """Close the Zenoh session (idempotent)."""
        with self._lock:
            if not self._session.is_closed():
                # zenoh's stub declares close() without annotations.
                self._session.close()  # type: ignore[no-untyped-call]

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Client(model={self.model!r}, endpoint={self._where!r})"


def list_models(
    *,
    endpoint: str = DEFAULT_ENDPOINT,
    zenoh_config: str | Path | None = None,
    key_prefix: str = "hotgp",
    timeout: float = 10.0,
) -> list[ModelInfo]:
    """Every model the hotgpd daemons serving ``key_prefix`` store: name, dims,
    transitions, version, last use, bytes (each daemon lists the models it owns; merged).

    Reads the servers' indexes only: no model is loaded (or counted as used) by listing.
    """
    with Client(
        "_list",
        endpoint=endpoint,
        zenoh_config=zenoh_config,
        key_prefix=key_prefix,
        timeout=timeout,
    ) as client:
        return client.list_models()


__all__ = [
    "RULES",
    "Client",
    "FitReport",
    "ModelInfo",
    "PushResult",
    "Rollout",
    "Status",
    "client_config",
    "list_models",
]
