"""Writes the fuzz seed corpus: the request bytes the Python client really sends, per target.

Each typed client method builds and encodes its request as in a training run; a stub in
place of the Zenoh query records the payload instead of sending it. Run by
``make fuzz-seeds`` (``python fuzz/seeds.py fuzz/corpus``); the output is committed.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from hotgp._arrays import encode
from hotgp.client import Client
from hotgp.rules import RULES, make_rule

# The fixture models' config in fuzz/src/lib.rs (TINY_CONFIG), as a dict.
TINY = {
    "mlp": {"hidden": 8, "layers": 1, "max_epochs": 5, "batch_size": 16},
    "gp": {"num_inducing": 4, "max_epochs": 5, "min_epochs": 1, "batch_size": 16, "noise_rank": 1},
    "gp_subsample": 32,
    "max_transitions": 200,
}


class _Sent(Exception):
    """Raised by the stub once the payload is recorded (no reply to parse)."""


class Recorder(Client):
    """A client with no session: every query records (operation, payload) and stops."""

    def __init__(self, state_dim: int = 3, action_dim: int = 2) -> None:
        self.model = "seed"
        self.key_prefix = "hotgp"
        self.timeout = self.fit_timeout = 1.0
        self._dims = (state_dim, action_dim)
        self.sent: list[tuple[str, bytes]] = []

    def query_raw(self, operation: str, payload: bytes, timeout: float | None = None) -> bytes:
        self.sent.append((operation, payload))
        raise _Sent

    def query_all(self, key: str, payload: bytes, timeout: float | None = None) -> list[bytes]:
        self.sent.append(("list", payload))
        raise _Sent


def record(call: Any, *args: Any, dims: tuple[int, int] = (3, 2), **kwargs: Any) -> bytes:
    """The payload that ``Recorder.<call>(*args, **kwargs)`` sends."""
    c = Recorder(*dims)
    try:
        getattr(c, call)(*args, **kwargs)
    except _Sent:
        pass
    assert len(c.sent) == 1, c.sent
    return c.sent[0][1]


def batch(n: int, d: int = 3, m: int = 2, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, d))
    a = rng.uniform(-1, 1, size=(n, m))
    return {
        "states": s,
        "actions": a,
        "next_states": s + 0.1 * rng.normal(size=(n, d)),
        "rewards": rng.normal(size=n),
    }


def seeds() -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    rng = np.random.default_rng(1)
    out["array"] = [
        encode(np.asarray(x, dtype=np.float64)).SerializeToString()
        for x in (rng.normal(size=(4, 3)), rng.normal(size=5), np.zeros((3, 1)), np.zeros((0, 3)))
    ]
    out["rule"] = [make_rule(name).to_proto().SerializeToString() for name in RULES]
    out["rule"].append(make_rule("hucrl_search", clip=float("inf")).to_proto().SerializeToString())
    out["rule"].append(
        make_rule("hot_gp", q_lo=0.9, sample_state=True, reward_scale="variance")
        .to_proto()
        .SerializeToString()
    )
    configs: list[dict[str, Any]] = [
        {},
        TINY,
        {
            "kind": "ensemble",
            "ensemble": {"members": 3, "elites": 2, "mlp": {"hidden": 8, "layers": 1}},
        },
        {
            "gp": {"mixer": "identity", "optimizer": "lbfgs", "num_latents": 2},
            "residuals": "in_sample",
        },
        {"residual_scaling": "auto", "seed": 7, "max_transitions": 500},
        # The two sizes issue 19 found taking the daemon down.
        {"mlp": {"hidden": 1000000000}},
        {"gp": {"num_inducing": 100000000}},
    ]
    out["model_config"] = [b""] + [json.dumps(c).encode() for c in configs]
    out["create"] = [record("create", 3, 2)]
    out["create"] += [record("create", 3, 2, config=c) for c in configs[1:]]
    out["create"].append(
        record("create", 3, 2, config=TINY, default_rule="hucrl_search", num_samples=3)
    )
    out["create"].append(record("create", 17, 6, config=TINY, default_rule="mean"))
    out["transitions"] = [
        record("push_transitions", **batch(4)),
        record("push_transitions", **batch(1, seed=1)),
        record("push_transitions", **batch(6, d=2, m=1, seed=2), dims=(2, 1)),
    ]
    out["fit"] = [record("fit"), record("fit", from_scratch=True)]
    s, a = rng.normal(size=(4, 3)), rng.uniform(-1, 1, size=(4, 2))
    out["rollout"] = [record("rollout", s, a)]
    for name in RULES:
        eta = rng.uniform(-1, 1, size=(4, 3)) if name == "hucrl" else None
        out["rollout"].append(record("rollout", s, a, name, eta=eta, seed=3))
        out["rollout"].append(
            record(
                "rollout",
                s[:1],
                a[:1],
                name,
                eta=None if eta is None else eta[:1],
                return_prediction=True,
            )
        )
    out["rollout"].append(record("rollout", s, a, "hucrl_search", clip=float("inf"), num_samples=2))
    out["status"] = [record("status")]
    out["delete"] = [record("delete")]
    out["list"] = [record("list_models")]
    return out


def main(root: Path) -> None:
    for target, payloads in seeds().items():
        folder = root / target
        folder.mkdir(parents=True, exist_ok=True)
        for old in folder.glob("seed-*"):
            old.unlink()
        for payload in payloads:
            (folder / f"seed-{hashlib.sha1(payload).hexdigest()[:12]}").write_bytes(payload)
        print(f"{target}: {len(set(payloads))} seeds")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
